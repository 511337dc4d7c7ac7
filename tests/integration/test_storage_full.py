#!/usr/bin/python3
"""A full disk during a recording: the recording fails with a clear reason, nothing already
stored is lost, the database stays consistent and the daemon keeps serving. The disk is
made "full" by --db-max-bytes, which caps the database the way a full filesystem does
(SQLite reports SQLITE_FULL either way)."""
import sys

sys.dont_write_bytecode = True
import unittest

import rsdtest
from rsdtest import RsdTestCase, db_frames, db_integrity, db_scene


class StorageFull(RsdTestCase):
    def test_recording_into_a_full_database(self):
        d = self.start_daemon(extra_args=["--db-max-bytes", "3000000"])
        c = self.client(d)
        c.call("events.subscribe", {"topics": ["scene"]})
        sid = c.call("scene.record", {"frames": 200, "label": "full"})["scene_id"]
        msgs = c.collect_until(lambda m: m.get("method") == "scene.state"
                               and m["params"]["scene_id"] == sid and m["params"]["state"] != "recording")
        final = msgs[-1]["params"]
        self.assertEqual(final["state"], "failed", final)
        self.assertRegex(final["reason"], r"(?i)storage.*full", final)

        # the daemon keeps serving, and says the same thing through scene.get
        st = c.call("daemon.status")
        self.assertIsNone(st["recording"])
        s = c.call("scene.get", {"id": sid})
        self.assertEqual(s["state"], "failed")
        self.assertEqual(s["reason"], final["reason"])
        self.assertGreater(s["frames_stored"], 0, "no frame fitted at all: the cap is too small for this test")
        self.assertLess(s["frames_stored"], 200)

        # what was stored is intact and consistent with the counters
        self.assertEqual(db_integrity(d.db), ["ok"])
        rows = db_frames(d.db, sid)
        self.assertEqual(len(rows), s["frames_stored"])
        self.assertEqual([r["idx"] for r in rows], list(range(len(rows))))
        self.assertEqual(db_scene(d.db, sid)["state"], "failed")
        res, atts = c.call_with_attachments("scene.frame", {"id": sid, "index": len(rows) - 1})
        self.assertEqual(res["index"], len(rows) - 1)
        self.assertEqual(len(atts), 3)   # depth, colour, IR
        self.assertEqual(len(atts[0][1]), rsdtest.H * rsdtest.W * 2)

        # freeing space makes recording possible again
        c.call("scene.delete", {"id": sid})
        sid2 = c.call("scene.record", {"frames": 3})["scene_id"]
        c.collect_until(lambda m: m.get("method") == "scene.state"
                        and m["params"]["scene_id"] == sid2 and m["params"]["state"] == "complete")
        self.assertEqual(c.call("scene.get", {"id": sid2})["frames_stored"], 3)


if __name__ == "__main__":
    rsdtest.main(needs_imaging=False)
