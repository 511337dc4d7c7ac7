#!/usr/bin/python3
"""The left infrared image end to end: the simulator records one per frame (also on the
frames a moving object crosses), the consolidation stores the per-pixel median IR of the kept
frames, the RPCs return both, and a database made before the IR migration upgrades and keeps
working without IR."""
import sys

sys.dont_write_bytecode = True
import io
import os
import shutil
import sqlite3
import tempfile
import unittest

import rsdtest
from rsdtest import RsdTestCase, attachment_array, db_query


def decode_y8(png):
    img = rsdtest.Image.open(io.BytesIO(bytes(png)))
    if img.mode != "L":
        raise AssertionError("IR PNG is %s, not 8-bit grey" % img.mode)
    return rsdtest.np.asarray(img)


def arrays(atts):
    return {meta["name"]: attachment_array(meta, data) for meta, data in atts}


class Ir(RsdTestCase):
    def record_and_process(self, c, frames):
        sid = c.call("scene.record", {"frames": frames})["scene_id"]
        c.collect_until(lambda m: m.get("method") == "scene.state" and m["params"]["scene_id"] == sid
                        and m["params"]["state"] != "recording")
        self.assertEqual(c.call("scene.get", {"id": sid})["state"], "complete")
        job = c.call("scene.process", {"id": sid})["job_id"]
        msgs = c.collect_until(lambda m: m.get("method") == "job.state" and m["params"]["job_id"] == job
                               and m["params"]["state"] in ("done", "failed", "cancelled"))
        self.assertEqual(msgs[-1]["params"]["state"], "done", msgs[-1])
        return sid

    def test_recorded_processed_and_served(self):
        np = rsdtest.np
        W, H = rsdtest.W, rsdtest.H
        d = self.start_daemon(fps=30, extra_args=["--sim-disturb", "motion@20+5"])
        c = self.client(d)
        c.call("events.subscribe")
        sid = self.record_and_process(c, 60)

        rows = db_query(d.db, "SELECT idx, flags, rejected, ir_png FROM frames WHERE scene_id = ? ORDER BY idx",
                        (sid,))
        self.assertEqual(len(rows), 60)
        irs = {}
        for r in rows:
            self.assertIsNotNone(r["ir_png"], "frame %d has no IR" % r["idx"])
            a = decode_y8(r["ir_png"])
            self.assertEqual(a.shape, (H, W))
            irs[r["idx"]] = a
        kept = [r["idx"] for r in rows if not r["rejected"]]
        crossed = [r["idx"] for r in rows if r["flags"] & 1]
        self.assertTrue(crossed and len(kept) >= 50, (len(kept), crossed))
        # the frames differ by their noise, not more
        self.assertFalse((irs[kept[0]] == irs[kept[1]]).all())

        gt = db_query(d.db, "SELECT ir_median FROM scene_gt WHERE scene_id = ?", (sid,))
        self.assertEqual(len(gt), 1)
        self.assertIsNotNone(gt[0]["ir_median"], "no IR median")
        med = decode_y8(gt[0]["ir_median"])
        self.assertEqual(med.shape, (H, W))
        want = np.floor(np.median(np.stack([irs[i] for i in kept]).astype(np.float64), axis=0) + 0.5)
        self.assertTrue((med == want).all(), "the IR median is not the median of the kept frames")
        # a physical picture: matte surfaces mid-range, glossy ones facing the camera at full scale
        sat = float((med >= 250).mean())
        self.assertGreater(sat, 0.001, "nothing saturated (no glossy surface facing the camera?)")
        self.assertLess(sat, 0.2)
        self.assertTrue(40 < float(np.median(med)) < 200, float(np.median(med)))
        # the moving sphere shows in the IR of the frames it crosses (the overlay path)
        dev = lambda i: float(np.abs(irs[i].astype(int) - med.astype(int)).mean())
        self.assertGreater(max(dev(i) for i in crossed), 2 * max(dev(i) for i in kept[:5]))

        # scene.frame: depth, colour and the IR as arrays
        _, atts = c.call_with_attachments("scene.frame", {"id": sid, "index": kept[0]})
        a = arrays(atts)
        self.assertEqual([m["name"] for m, _ in atts], ["depth", "color", "ir"])
        self.assertEqual(a["ir"].dtype, np.uint8)
        self.assertTrue((a["ir"] == irs[kept[0]]).all())
        # scene.gt: the IR median
        _, atts = c.call_with_attachments("scene.gt", {"id": sid})
        a = arrays(atts)
        self.assertIn("ir_median", a)
        self.assertEqual(a["ir_median"].shape, (H, W))
        self.assertTrue((a["ir_median"] == med).all())
        # scene.export: ir/NNNNNN.png per frame and ir_median.png
        _, atts = c.call_with_attachments("scene.export", {"id": sid, "start": 0, "count": 2, "noise": False})
        names = {m["name"]: data for m, data in atts}
        for n in ("ir/000000.png", "ir/000001.png", "ir_median.png"):
            self.assertIn(n, names)
        self.assertTrue((decode_y8(names["ir/000001.png"]) == irs[1]).all())
        self.assertTrue((decode_y8(names["ir_median.png"]) == med).all())
        # rsdctl scene export, then scene.import of that directory: the IR comes back
        with tempfile.TemporaryDirectory() as tmp:
            out = os.path.join(tmp, "scene")
            self.assertCtl(d.rsdctl("scene", "export", sid, out, "--no-noise"))
            self.assertEqual(len(os.listdir(os.path.join(out, "ir"))), len(rows))
            job = c.call("scene.import", {"path": out})["job_id"]
            msgs = c.collect_until(lambda m: m.get("method") == "job.state" and m["params"]["job_id"] == job
                                   and m["params"]["state"] in ("done", "failed", "cancelled"))
            st = msgs[-1]["params"]
            self.assertEqual(st["state"], "done", st)
            back = db_query(d.db, "SELECT idx, ir_png FROM frames WHERE scene_id = ? ORDER BY idx",
                            (st["result"]["scene_id"],))
            self.assertEqual(len(back), len(rows))
            for r in back:
                self.assertTrue((decode_y8(r["ir_png"]) == irs[r["idx"]]).all(), "frame %d" % r["idx"])

    def test_database_from_before_the_migration(self):
        np = rsdtest.np
        d = self.start_daemon(fps=30)
        c = self.client(d)
        c.call("events.subscribe")
        sid = self.record_and_process(c, 55)
        c.close()
        d.stop()
        # the same database as the previous schema would have it: no IR columns, version 5
        old_dir = os.path.join(d.dir, "old")
        os.mkdir(old_dir)
        old = os.path.join(old_dir, "rsd.db")
        src = sqlite3.connect("file:%s?mode=ro" % d.db, uri=True)
        dst = sqlite3.connect(old)
        src.backup(dst)
        src.close()
        version = dst.execute("PRAGMA user_version").fetchone()[0]
        self.assertEqual(version, 6)
        dst.executescript("ALTER TABLE frames DROP COLUMN ir_png; ALTER TABLE scene_gt DROP COLUMN ir_median; "
                          "PRAGMA user_version = 5;")
        dst.close()

        d2 = self.start_daemon(fps=30, workdir=old_dir)
        self.assertEqual(db_query(d2.db, "PRAGMA user_version")[0]["user_version"], 6)
        c2 = self.client(d2)
        c2.call("events.subscribe")
        self.assertEqual(c2.call("scene.get", {"id": sid})["state"], "complete")
        _, atts = c2.call_with_attachments("scene.frame", {"id": sid, "index": 0})
        self.assertEqual([m["name"] for m, _ in atts], ["depth", "color"])
        _, atts = c2.call_with_attachments("scene.gt", {"id": sid})
        self.assertNotIn("ir_median", [m["name"] for m, _ in atts])
        # processed again: the GT as before, still without an IR median
        job = c2.call("scene.process", {"id": sid})["job_id"]
        msgs = c2.collect_until(lambda m: m.get("method") == "job.state" and m["params"]["job_id"] == job
                                and m["params"]["state"] in ("done", "failed", "cancelled"))
        self.assertEqual(msgs[-1]["params"]["state"], "done", msgs[-1])
        self.assertEqual(db_query(d2.db, "SELECT count(*) AS n FROM scene_gt WHERE scene_id = ? AND "
                                  "ir_median IS NULL", (sid,))[0]["n"], 1)
        self.assertEqual(db_query(d2.db, "SELECT count(*) AS n FROM frames WHERE ir_png IS NOT NULL")[0]["n"], 0)
        # and a new recording in the upgraded database has its IR
        sid2 = self.record_and_process(c2, 55)
        self.assertEqual(db_query(d2.db, "SELECT count(*) AS n FROM frames WHERE scene_id = ? AND ir_png IS NULL",
                                  (sid2,))[0]["n"], 0)
        self.assertIsNotNone(db_query(d2.db, "SELECT ir_median FROM scene_gt WHERE scene_id = ?",
                                      (sid2,))[0]["ir_median"])


if __name__ == "__main__":
    rsdtest.main(watchdog_s=float(os.environ.get("RSD_TEST_WATCHDOG_S", "170")))   # meson's timeout less 10 s
