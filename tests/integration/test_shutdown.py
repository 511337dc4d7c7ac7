#!/usr/bin/python3
"""SIGTERM/SIGINT: a clean shutdown with exit status 0 and STOPPING=1; a recording in
progress ends 'failed' with its frames kept."""
import sys

sys.dont_write_bytecode = True
import re
import signal
import unittest

import rsdtest
from rsdtest import (RsdTestCase, ConnectionClosed, db_frame_count, db_frames, db_integrity,
                     db_scene)


class Shutdown(RsdTestCase):
    def check_notify(self, d):
        lines = d.notify_lines()
        self.assertIn("READY=1", lines)
        self.assertIn("STOPPING=1", lines, "no STOPPING=1 on $NOTIFY_SOCKET: %r" % lines)
        self.assertLess(lines.index("READY=1"), lines.index("STOPPING=1"), lines)

    def test_sigterm_idle(self):
        d = self.start_daemon()
        c = self.client(d)
        self.assertEqual(c.call("daemon.status")["pid"], d.pid)
        self.assertEqual(d.stop(signal.SIGTERM), 0, "exit status after SIGTERM")
        self.check_notify(d)
        self.assertTrue([l for l in d.notify_lines() if l.startswith("STATUS=")],
                        "no STATUS= on $NOTIFY_SOCKET: %r" % d.notify_lines())
        # connected clients see the connection end
        c.read_until_closed()
        # every log line carries a syslog priority prefix
        lines = [l for l in d.log().splitlines() if l and not l.startswith("=== start")]
        self.assertTrue(lines, "rsdd logged nothing")
        bad = [l for l in lines if not re.match(r"^<[0-7]>", l)]
        self.assertEqual(bad, [], "log lines without a <N> prefix")

    def test_sigint_idle(self):
        d = self.start_daemon()
        sid, _, _, _ = self.record(d, frames=3)
        self.assertEqual(d.stop(signal.SIGINT), 0, "exit status after SIGINT")
        self.check_notify(d)
        self.assertEqual(db_integrity(d.db), ["ok"])
        self.assertEqual(db_scene(d.db, sid)["state"], "complete")

    def test_sigterm_mid_recording(self):
        d = self.start_daemon()
        c = self.client(d)
        c.call("events.subscribe", {"topics": ["scene"]})
        sid = c.call("scene.record", {"frames": 3000, "label": "terminated"})["scene_id"]
        c.collect_until(lambda m: m.get("method") == "scene.progress"
                        and m["params"].get("scene_id") == sid and m["params"]["frames"] >= 20)
        self.assertEqual(d.stop(signal.SIGTERM), 0, "exit status after SIGTERM during a recording")
        self.check_notify(d)
        # whatever the subscriber got before the connection ended is well-formed
        got = []
        try:
            while True:
                got.append(c.next_notification(timeout=rsdtest.T_RPC))
        except ConnectionClosed:
            pass
        states = [m["params"] for m in got if m.get("method") == "scene.state"]
        for p in states:
            self.assertEqual(p["scene_id"], sid)
            self.assertEqual(p["state"], "failed", p)

        self.assertEqual(db_integrity(d.db), ["ok"])
        sc = db_scene(d.db, sid)
        self.assertEqual(sc["state"], "failed", sc)
        self.assertTrue(sc["reason"], "a failed scene without a reason: %r" % sc)
        rows = db_frames(d.db, sid)
        self.assertGreaterEqual(len(rows), 20, "frames stored before the stop were lost")
        self.assertLess(len(rows), 3000)
        self.assertEqual(sc["frames_stored"], len(rows))
        self.assertEqual([r["idx"] for r in rows], list(range(len(rows))))
        self.assertIsNotNone(sc["finished_at"])

        # a restart does not touch the scene (it was not left 'recording')
        d.start()
        c2 = self.client(d)
        s = c2.call("scene.get", {"id": sid})
        self.assertEqual(s["state"], "failed")
        self.assertEqual(s["reason"], sc["reason"])
        self.assertEqual(s["frames_stored"], len(rows))
        self.assertEqual(db_frame_count(d.db, sid), len(rows))
        sid2, _, _, _ = self.record(d, frames=5)
        self.assertEqual(d.stop(signal.SIGTERM), 0)
        self.assertEqual(db_scene(d.db, sid2)["state"], "complete")


if __name__ == "__main__":
    rsdtest.main(needs_imaging=False)
