#!/usr/bin/python3
"""events.subscribe, scene.progress/scene.state notifications, cancelling, busy, and a
subscriber that never reads (bounded output queue)."""
import sys

sys.dont_write_bytecode = True
import json
import os
import re
import signal
import subprocess
import time
import unittest

import rsdtest
from rsdtest import (BUSY, INVALID_PARAMS, INVALID_STATE, NOT_FOUND, RsdTestCase, RpcClient,
                     db_frame_count, db_frames, db_scene, summarize)

PROGRESS_FIELDS = ("scene_id", "frames", "total", "dropped", "flagged", "elapsed_s", "eta_s", "fps")


class Events(RsdTestCase):
    def test_progress_and_state(self):
        d = self.start_daemon()
        c = self.client(d)
        other = self.client(d)
        cam_only = self.client(d)
        r = c.call("events.subscribe", {"topics": ["scene"]})
        self.assertEqual(r["topics"], ["scene"])
        self.assertEqual(r["queue_limit"], 64 * 1024 * 1024, "default --client-queue-limit")
        self.assertEqual(cam_only.call("events.subscribe", {"topics": ["camera"]})["topics"], ["camera"])

        res = c.call("scene.record", {"frames": 200, "label": "events"})
        sid = res["scene_id"]
        self.assertEqual(res["state"], "recording")
        self.assertEqual(res["frames"], 200)
        self.assertEqual(res["label"], "events")

        # while it records: busy, status, can't delete it
        first = c.collect_until(lambda m: m.get("method") == "scene.progress")
        self.assertCallFails(other, "scene.record", {"frames": 5}, BUSY)
        self.assertCallFails(other, "scene.delete", {"id": sid}, INVALID_STATE)
        st = other.call("daemon.status")
        self.assertEqual(st["recording"]["scene_id"], sid, st)
        self.assertEqual(st["recording"]["total"], 200, st)
        self.assertIsInstance(st["recording"]["frames"], int)
        self.assertIs(st["camera"]["streaming"], True, st)
        self.assertEqual(st["scenes"]["recording"], 1, st)
        self.assertEqual(other.call("scene.get", {"id": sid})["state"], "recording")
        self.assertIs(other.call("device.list")["devices"][0]["streaming"], True)

        got = first + c.collect_until(lambda m: m.get("method") == "scene.state"
                                      and m["params"].get("state") != "recording")
        end = got[-1]["params"]
        self.assertEqual((end["scene_id"], end["state"], end["reason"]), (sid, "complete", None),
                         summarize(got))
        progress = [m["params"] for m in got if m.get("method") == "scene.progress"]
        self.assertTrue(progress, summarize(got))
        for p in progress:
            for k in PROGRESS_FIELDS:
                self.assertIn(k, p, p)
            self.assertEqual(p["scene_id"], sid)
            self.assertEqual(p["total"], 200)
            self.assertLessEqual(p["frames"], 200)
        frames = [p["frames"] for p in progress]
        self.assertEqual(frames, sorted(frames), "progress went backwards: %r" % frames)
        self.assertEqual(frames[-1], 200, "no final progress at the total: %r" % frames)
        self.assertGreater(len(set(frames)), 1, frames)
        for m in got:
            self.assertIn(m.get("method"), ("scene.progress", "scene.state"), m)
            if m.get("method") == "scene.state":
                self.assertEqual(m["params"]["scene_id"], sid)
        # nothing after the end
        self.assertEqual([m for m in c.sync() if m["params"].get("scene_id") == sid], [])
        # not subscribed, or to the other topic: nothing at all
        self.assertEqual(other.sync(), [])
        self.assertEqual(cam_only.sync(), [])
        self.assertCallFails(other, "scene.cancel", {"id": sid}, INVALID_STATE)
        self.assertCallFails(other, "scene.cancel", {"id": 987654}, NOT_FOUND)

        # deleting a scene is a state change too
        self.assertEqual(other.call("scene.delete", {"id": sid}), {"deleted": sid})
        got = c.collect_until(lambda m: m.get("method") == "scene.state")
        self.assertEqual((got[-1]["params"]["scene_id"], got[-1]["params"]["state"]), (sid, "deleted"),
                         summarize(got))

        # subscribing again replaces the topic set
        self.assertEqual(c.call("events.subscribe", {"topics": ["camera"]})["topics"], ["camera"])
        self.record(d, frames=5)
        self.assertEqual(c.sync(), [], "still got scene events after re-subscribing to camera only")

    def test_cancel(self):
        d = self.start_daemon()
        c = self.client(d)
        c.call("events.subscribe")
        sid = c.call("scene.record", {"frames": 3000, "label": "to-cancel"})["scene_id"]
        c.collect_until(lambda m: m.get("method") == "scene.progress" and m["params"]["frames"] >= 5)
        other = self.client(d)
        self.assertEqual(other.call("scene.cancel", {"id": sid}), {"scene_id": sid, "state": "failed"})
        got = c.collect_until(lambda m: m.get("method") == "scene.state"
                              and m["params"].get("state") != "recording")
        end = got[-1]["params"]
        self.assertEqual((end["scene_id"], end["state"], end["reason"]), (sid, "failed", "cancelled"),
                         summarize(got))
        s = other.call("scene.get", {"id": sid})
        self.assertEqual(s["state"], "failed")
        self.assertEqual(s["reason"], "cancelled")
        n = db_frame_count(d.db, sid)
        self.assertGreaterEqual(n, 5)
        self.assertEqual(db_scene(d.db, sid)["frames_stored"], n)
        self.assertEqual(s["frames_stored"], n)
        self.assertEqual([r["idx"] for r in db_frames(d.db, sid)], list(range(n)),
                         "gaps in the stored frames of the cancelled scene")
        self.assertIsNone(other.call("daemon.status")["recording"])
        # the camera is free again
        self.record(d, frames=5)

    def test_unknown_topic(self):
        d = self.start_daemon()
        c = self.client(d)
        self.assertCallFails(c, "events.subscribe", {"topics": ["scenes"]}, INVALID_PARAMS,
                             param="topic")
        self.assertCallFails(c, "events.subscribe", {"topics": ["scene", "nope"]}, INVALID_PARAMS,
                             param="topic")
        # a failed subscribe does not subscribe
        self.record(d, frames=3)
        self.assertEqual(c.sync(), [])

    def test_rsdctl_monitor_and_no_wait(self):
        d = self.start_daemon()
        mon = subprocess.Popen([rsdtest.RSDCTL, "--socket", d.sock, "monitor"],
                               stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, preexec_fn=rsdtest._child_setup)
        self.addCleanup(lambda: mon.poll() is None and (mon.kill(), mon.wait()))
        # --no-wait returns while recording; cancel through rsdctl
        res = self.assertCtl(d.rsdctl("scene", "record", "--frames", 3000, "--label", "nw",
                                      "--no-wait", json_out=True))
        self.assertIsInstance(res.json, dict, repr(res))
        sid = res.json["scene_id"]
        self.assertEqual(res.json["state"], "recording")
        c = self.client(d)
        self.assertEqual(c.call("scene.get", {"id": sid})["state"], "recording")
        rsdtest.poll_until(lambda: c.call("scene.get", {"id": sid})["frames_stored"] >= 30,
                           timeout=rsdtest.T_RECORD, what="30 frames stored")
        self.assertCtl(d.rsdctl("scene", "cancel", sid))
        s = c.call("scene.get", {"id": sid})
        self.assertEqual((s["state"], s["reason"]), ("failed", "cancelled"))
        res = d.rsdctl("scene", "cancel", sid)
        self.assertEqual(res.rc, 1, repr(res))
        # a waited-for recording that the monitor sees
        res = self.assertCtl(d.rsdctl("scene", "record", "--frames", 20, "--label", "mon",
                                      json_out=True))
        sid2 = res.json.get("scene_id", res.json.get("id"))
        self.assertEqual(c.call("scene.get", {"id": sid2})["state"], "complete")
        mon.send_signal(signal.SIGINT)
        try:
            out, err = mon.communicate(timeout=rsdtest.T_RPC)
        except subprocess.TimeoutExpired:
            mon.kill()
            out, err = mon.communicate()
            self.fail("rsdctl monitor did not exit on SIGINT")
        self.assertIn("complete", out, "monitor output:\n%s\nstderr:\n%s" % (out, err))
        self.assertIn("cancelled", out, "monitor output:\n%s\nstderr:\n%s" % (out, err))


class BoundedQueues(RsdTestCase):
    def test_never_reading_client_is_disconnected(self):
        limit = 4096
        d = self.start_daemon(extra_args=["--client-queue-limit", str(limit)])
        slow = self.client(d)
        r = slow.call("events.subscribe")
        self.assertEqual(r["queue_limit"], limit)
        # Fill the kernel's socket buffer (~200 KB, which rsdd cannot see) with answers the
        # slow client never reads; from then on everything for it piles up in rsdd's queue.
        reqs = b"".join(json.dumps({"jsonrpc": "2.0", "id": 1000 + i, "method": "daemon.status"})
                        .encode() + b"\n" for i in range(600))
        slow.send_raw(reqs)

        good = self.client(d)
        good.call("events.subscribe", {"topics": ["scene"]})
        sid = good.call("scene.record", {"frames": 200, "label": "slow"})["scene_id"]
        got = good.collect_until(lambda m: m.get("method") == "scene.state"
                                 and m["params"].get("state") != "recording")
        self.assertEqual(got[-1]["params"]["state"], "complete", summarize(got))
        self.assertEqual(good.call("daemon.status")["pid"], d.pid)
        self.assertEqual(db_frame_count(d.db, sid), 200)

        # the slow client was disconnected, and what it did get is an in-order prefix
        data = slow.read_until_closed()
        lines = data.split(b"\n")
        complete = lines[:-1]  # the last piece may be cut off
        ids, progress = [], []
        for line in complete:
            if not line.strip():
                continue
            m = json.loads(line)
            if "id" in m:
                ids.append(m["id"])
            elif m.get("method") == "scene.progress":
                progress.append(m["params"]["frames"])
        self.assertEqual(ids, list(range(1000, 1000 + len(ids))), "answers out of order")
        good_progress = [m["params"]["frames"] for m in got if m.get("method") == "scene.progress"]
        self.assertEqual(progress, good_progress[:len(progress)],
                         "the slow client's events are not a prefix of the full sequence")
        rsdtest.poll_until(lambda: good.call("daemon.status")["clients"] == 1,
                           what="the disconnected slow client to stop counting in daemon.status")
        # "(logged)": a warning or worse about it
        self.assertTrue([l for l in d.log().splitlines() if re.match(r"^<[0-4]>", l)
                         and re.search(r"(?i)client", l)],
                        "the disconnection of the slow client was not logged as a warning")
        # and a new client is fine
        with d.client() as k:
            self.assertEqual(k.call("daemon.status")["pid"], d.pid)

    def test_pipelining_client_does_not_grow_the_daemon(self):
        """A client that pipelines requests for big answers and does not read them must not
        make rsdd queue them all: it is paused (backpressure) or disconnected."""
        limit = 1 << 20
        d = self.start_daemon(extra_args=["--client-queue-limit", str(limit)])
        sid, _, _, _ = self.record(d, frames=2, label="hog")
        other = self.client(d)
        hog = self.client(d)
        self.assertEqual(hog.call("scene.frame", {"id": sid, "index": 0})["index"], 0)
        base = vm_kib(d.pid, "VmRSS")
        n = 300   # 300 answers of 424*240*5 bytes = 150 MB if all were queued
        hog.send_raw(b"".join(json.dumps({"jsonrpc": "2.0", "id": 10 + i, "method": "scene.frame",
                                          "params": {"id": sid, "index": i % 2}}).encode() + b"\n"
                              for i in range(n)))
        # let rsdd do all it will with them: until its memory stops changing (or clearly
        # runs away)
        grow_limit = 64 * 1024   # KiB
        last, stable_since = None, None
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            other.call("daemon.status")
            rss = vm_kib(d.pid, "VmRSS")
            if rss - base > grow_limit:
                break
            if rss != last:
                last, stable_since = rss, time.monotonic()
            elif time.monotonic() - stable_since > 1.0:
                break
            time.sleep(0.1)
        peak = vm_kib(d.pid, "VmHWM")
        self.assertLess(peak - base, grow_limit,
                        "rsdd grew by %d MiB queueing answers for a client that does not read "
                        "(--client-queue-limit %d)" % ((peak - base) // 1024, limit))
        # if it was only paused, it still answers everything, in order
        try:
            for i in range(n):
                r = hog.read_message()
                self.assertEqual(r.get("id"), 10 + i)
                self.assertEqual(len(r["_attachments"]), 3)   # depth, colour, IR
        except rsdtest.ConnectionClosed:
            pass   # disconnected instead: fine
        self.assertEqual(other.call("daemon.status")["pid"], d.pid)


def vm_kib(pid, field):
    with open("/proc/%d/status" % pid) as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise AssertionError("no %s in /proc/%d/status" % (field, pid))


if __name__ == "__main__":
    rsdtest.main(needs_imaging=False)
