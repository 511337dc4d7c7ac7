#!/usr/bin/python3
"""SIGKILL in the middle of a recording, then a restart on the same database."""
import sys

sys.dont_write_bytecode = True
import os
import signal
import unittest

import rsdtest
from rsdtest import (RsdTestCase, db_frame_count, db_frames, db_integrity, db_query, db_scene)


class CrashRecovery(RsdTestCase):
    def test_sigkill_mid_recording(self):
        d = self.start_daemon()
        c = d.client()
        c.call("events.subscribe", {"topics": ["scene"]})
        res = c.call("scene.record", {"frames": 3000, "label": "killed"})
        sid = res["scene_id"]
        c.collect_until(lambda m: m.get("method") == "scene.progress"
                        and m["params"].get("scene_id") == sid and m["params"]["frames"] >= 30)
        d.kill()
        c.close()
        self.assertEqual(d.returncode, -signal.SIGKILL)

        # the file the killed daemon left behind is consistent
        self.assertEqual(db_integrity(d.db), ["ok"])
        sc = db_scene(d.db, sid)
        self.assertIsNotNone(sc, "the scene row is gone")
        self.assertEqual(sc["state"], "recording", "nobody could have finished it: %r" % sc)
        left = db_frame_count(d.db, sid)
        self.assertLess(left, 3000)

        d.start()
        c = self.client(d)
        self.assertEqual(db_integrity(d.db), ["ok"])
        sc = db_scene(d.db, sid)
        self.assertEqual(sc["state"], "failed", sc)
        self.assertRegex(sc["reason"] or "", r"(?i)interrupt", sc)
        rows = db_frames(d.db, sid)
        self.assertEqual(len(rows), left, "frames were lost or invented across the restart")
        self.assertEqual(sc["frames_stored"], len(rows), "frames_stored does not match the rows")
        self.assertEqual([r["idx"] for r in rows], list(range(len(rows))), "gaps in the stored frames")
        self.assertIsNotNone(sc["finished_at"])

        s = c.call("scene.get", {"id": sid})
        self.assertEqual(s["state"], "failed")
        self.assertEqual(s["reason"], sc["reason"])
        self.assertRegex(s["reason"], r"(?i)interrupt")
        self.assertEqual(s["frames_stored"], len(rows))
        self.assertEqual(s["frames_requested"], 3000)
        st = c.call("daemon.status")
        self.assertEqual(st["scenes"]["failed"], 1, st)
        self.assertEqual(st["scenes"]["recording"], 0, st)
        self.assertIsNone(st["recording"])
        # the stored frames can still be read
        if rows:
            res, atts = c.call_with_attachments("scene.frame", {"id": sid, "index": len(rows) - 1})
            self.assertEqual(len(atts), 3)   # depth, colour, IR

        # a new recording works, and the failed scene is untouched by it
        sid2, final, _, _ = self.record(d, frames=20, label="after-crash")
        self.assertNotEqual(sid2, sid)
        self.assertEqual(db_frame_count(d.db, sid2), 20)
        self.assertEqual(db_scene(d.db, sid2)["state"], "complete")
        self.assertEqual(db_scene(d.db, sid)["state"], "failed")
        self.assertEqual(db_frame_count(d.db, sid), left)

        # a clean restart leaves everything as it is
        self.assertEqual(d.stop(), 0)
        d.start()
        self.assertEqual(db_integrity(d.db), ["ok"])
        self.assertEqual(db_scene(d.db, sid)["reason"], sc["reason"])
        self.assertEqual(db_scene(d.db, sid2)["state"], "complete")

    def test_sigkill_idle_and_stale_socket(self):
        d = self.start_daemon()
        sid, _, _, _ = self.record(d, frames=5, label="before")
        d.kill()
        # the killed daemon left its socket file behind; a new one must still start
        self.assertTrue(os.path.exists(d.sock))
        d.start(remove_stale_socket=False)
        c = self.client(d)
        self.assertEqual(c.call("scene.get", {"id": sid})["state"], "complete")
        self.assertEqual(db_integrity(d.db), ["ok"])

    def test_sigkill_with_jobs(self):
        """Jobs survive a crash as records: a running one is marked failed (interrupted), a
        queued one runs after the restart; none stays 'running', nothing half-written."""
        d = self.start_daemon()
        sid, _, _, _ = self.record(d, frames=40, label="jobs")
        c = d.client()
        jobs = [c.call("scene.process", {"id": sid})["job_id"] for _ in range(3)]
        d.kill()
        c.close()
        self.assertEqual(db_integrity(d.db), ["ok"])
        d.start()
        c = self.client(d)
        c.call("events.subscribe", {"topics": ["job"]})

        def settled():
            states = [c.call("job.get", {"id": j}) for j in jobs]
            return states if all(s["state"] in ("done", "failed") for s in states) else None
        states = rsdtest.poll_until(settled, what="the jobs to settle after the restart")
        for s in states:
            if s["state"] == "failed":
                self.assertRegex(s["error"], r"(?i)interrupted", s)
        self.assertEqual(c.call("job.list", {"state": "running"})["jobs"], [])
        self.assertIn(c.call("scene.get", {"id": sid})["state"], ("complete", "rejected"))
        self.assertEqual(db_integrity(d.db), ["ok"])

    def test_interrupted_import_is_removed(self):
        """An import is all or nothing: one a crash interrupted (its scene still 'recording'
        with an import: source) is deleted at the next start, a recording is marked failed."""
        d = self.start_daemon()
        sid, _, _, _ = self.record(d, frames=3, label="kept")
        d.stop()
        import sqlite3
        db = sqlite3.connect(d.db)
        db.execute("UPDATE scenes SET state = 'recording', source = 'import:export' WHERE id = ?", (sid,))
        cam = db.execute("SELECT camera_id FROM scenes WHERE id = ?", (sid,)).fetchone()[0]
        db.execute("INSERT INTO scenes (label, camera_id, width, height, fps, fx, fy, cx, cy, baseline_m, "
                   "depth_scale, state, frames_requested, created_at) VALUES ('rec', ?, 4, 4, 30, 1, 1, 1, 1, "
                   "0.05, 0.001, 'recording', 10, '2026-01-01T00:00:00.000Z')", (cam,))
        rec = db.execute("SELECT max(id) FROM scenes").fetchone()[0]
        db.commit()
        db.close()
        d.start()
        self.assertIsNone(db_scene(d.db, sid), "the interrupted import is still there")
        self.assertEqual(db_frame_count(d.db, sid), 0)
        self.assertEqual(db_scene(d.db, rec)["state"], "failed")
        self.assertEqual(db_integrity(d.db), ["ok"])


if __name__ == "__main__":
    rsdtest.main(needs_imaging=False)
