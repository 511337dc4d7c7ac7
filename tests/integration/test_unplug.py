#!/usr/bin/python3
"""The simulated camera is unplugged in the middle of a recording and comes back 500 ms
later (--sim-disturb unplug@50 --sim-replug-ms 500)."""
import sys

sys.dont_write_bytecode = True
import unittest

import rsdtest
from rsdtest import (NO_CAMERA, RsdTestCase, db_frame_count, db_frames, db_scene, summarize)


class Unplug(RsdTestCase):
    def test_unplug_mid_recording(self):
        d = self.start_daemon(extra_args=["--sim-disturb", "unplug@50", "--sim-replug-ms", "500"])
        c = self.client(d)          # all topics
        sc_only = self.client(d)    # scene events only
        other = self.client(d)      # not subscribed
        self.assertEqual(set(c.call("events.subscribe")["topics"]), {"scene", "camera", "job"})
        self.assertEqual(sc_only.call("events.subscribe", {"topics": ["scene"]})["topics"], ["scene"])
        serial = other.call("device.info")["serial"]

        sid = c.call("scene.record", {"frames": 200, "label": "unplugged"})["scene_id"]
        got = c.collect_until(lambda m: m.get("method") == "camera.state"
                              and m["params"].get("state") == "detached", rsdtest.T_RECORD)
        # while detached (the replug is 500 ms away): a new recording is refused with
        # no_camera. Requests are pipelined, and status is answered after scene.record, so
        # when status still says 'detached' the record request certainly met no camera.
        rid = c.send_request("scene.record", {"frames": 5})
        lid = c.send_request("device.list")
        tid = c.send_request("daemon.status")
        r_rec, r_list, r_st = c.wait_response(rid), c.wait_response(lid), c.wait_response(tid)
        if r_st["result"]["camera"]["state"] == "detached":
            self.assertRpcError(r_rec, NO_CAMERA, id=rid,
                                msg="scene.record while the camera is unplugged")
            for dev in r_list["result"]["devices"]:
                self.assertIs(dev["attached"], False, r_list)
        else:
            sys.stderr.write("note: the camera came back before the pipelined requests were "
                             "served; no_camera not checked\n")
            self.assertEqual(r_st["result"]["camera"]["state"], "attached", r_st)
            if "result" in r_rec:   # it did start a recording: end it
                other.call("scene.cancel", {"id": r_rec["result"]["scene_id"]})

        got += c.collect_until(lambda m: m.get("method") == "camera.state"
                               and m["params"].get("state") == "attached", rsdtest.T_RECORD)
        cam = [m["params"] for m in got if m.get("method") == "camera.state"]
        self.assertEqual([p["state"] for p in cam], ["detached", "attached"], summarize(got))
        for p in cam:
            self.assertEqual(p["model"], "D435")
            self.assertEqual(p["serial"], serial)
        # the recording failed, with a reason that says what happened
        if not any(m.get("method") == "scene.state" and m["params"].get("scene_id") == sid
                   and m["params"].get("state") == "failed" for m in got):
            got += c.collect_until(lambda m: m.get("method") == "scene.state"
                                   and m["params"].get("scene_id") == sid
                                   and m["params"].get("state") != "recording")
        ends = [m["params"] for m in got if m.get("method") == "scene.state"
                and m["params"].get("scene_id") == sid and m["params"].get("state") != "recording"]
        self.assertEqual(len(ends), 1, summarize(got))
        end = ends[0]
        self.assertEqual(end["state"], "failed", end)
        self.assertRegex(end["reason"] or "", r"(?i)camera|unplug|detach|disconnect", end)
        # progress stopped before the total
        prog = [m["params"]["frames"] for m in got if m.get("method") == "scene.progress"
                and m["params"].get("scene_id") == sid]
        self.assertTrue(all(f < 200 for f in prog), prog)

        s = other.call("scene.get", {"id": sid})
        self.assertEqual(s["state"], "failed")
        self.assertEqual(s["reason"], end["reason"])
        sc = db_scene(d.db, sid)
        self.assertEqual(sc["state"], "failed")
        self.assertEqual(sc["reason"], end["reason"])
        n = db_frame_count(d.db, sid)
        self.assertGreater(n, 0, "frames stored before the unplug were dropped")
        self.assertLessEqual(n, 50, "frames stored after the unplug at frame 50?")
        self.assertEqual(sc["frames_stored"], n)
        self.assertEqual(s["frames_stored"], n)
        self.assertEqual([r["idx"] for r in db_frames(d.db, sid)], list(range(n)))

        # the daemon kept serving, and the camera is back
        st = other.call("daemon.status")
        self.assertEqual(st["camera"]["state"], "attached", st)
        self.assertIsNone(st["recording"])
        self.assertTrue(all(dev["attached"] for dev in other.call("device.list")["devices"]))

        # a client subscribed to "scene" only saw no camera.state
        seen = sc_only.sync()
        self.assertFalse([m for m in seen if m.get("method") == "camera.state"], summarize(seen))
        self.assertTrue([m for m in seen if m.get("method") == "scene.state"
                         and m["params"].get("state") == "failed"], summarize(seen))
        self.assertEqual(other.sync(), [], "an unsubscribed client got notifications")

        # a new recording after the replug works (the unplug fault is spent)
        sid2, final, _, _ = self.record(d, frames=100, label="after-replug")
        self.assertEqual(final["state"], "complete")
        self.assertEqual(db_frame_count(d.db, sid2), 100)

    def test_stored_frames_contiguous_after_unplug(self):
        """Whatever was in flight when the camera went away: the stored frames of a failed
        scene are 0..frames_stored-1 (repeated, since it depends on encoding order)."""
        # unplug faults fire once per camera ("unplug@30,unplug@30" unplugs two recordings)
        n = 12
        d = self.start_daemon(extra_args=["--sim-disturb", ",".join(["unplug@30"] * n),
                                          "--sim-replug-ms", "100"])
        c = self.client(d)
        bad = []
        for i in range(n):
            rsdtest.poll_until(lambda: c.call("daemon.status")["camera"]["state"] == "attached",
                               what="the camera to come back")
            sid, final, _, _ = self.record(d, frames=100, label="unplug-%d" % i, expect="failed")
            rows = [r["idx"] for r in db_frames(d.db, sid)]
            sc = db_scene(d.db, sid)
            if rows != list(range(len(rows))) or sc["frames_stored"] != len(rows):
                top = max(rows) if rows else -1
                missing = [x for x in range(top + 1) if x not in rows]
                bad.append("scene %d: frames_stored %d, %d rows, idx %s missing of 0..%d, reason %r"
                           % (sid, sc["frames_stored"], len(rows), missing, top, sc["reason"]))
        if bad:
            self.fail("%d of %d failed scenes have gaps in their stored frames:\n%s"
                      % (len(bad), n, "\n".join(bad)))

    def test_rsdctl_record_reports_the_failure(self):
        d = self.start_daemon(extra_args=["--sim-disturb", "unplug@20", "--sim-replug-ms", "100"])
        res = d.rsdctl("scene", "record", "--frames", 100, "--label", "ctl-unplug")
        self.assertEqual(res.rc, 1, "a failed recording: %r" % res)
        self.assertRegex(res.stdout + res.stderr, r"(?i)unplug|detach|camera", repr(res))
        with d.client() as c:
            lst = c.call("scene.list", {"label": "ctl-unplug"})
            self.assertEqual([s["state"] for s in lst["scenes"]], ["failed"])


if __name__ == "__main__":
    rsdtest.main(needs_imaging=False)
