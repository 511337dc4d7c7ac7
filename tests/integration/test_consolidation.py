#!/usr/bin/python3
"""Consolidation end to end on a real daemon: motion rejection on a scripted crossing, the
proxy ground truth against the simulator's truth, the noise representation, the render,
import of an export and of the real D435 .bag, and the job methods."""
import sys

sys.dont_write_bytecode = True
import os
import tempfile
import unittest

import rsdtest
from rsdtest import RsdTestCase, attachment_array, db_frames

NOT_FOUND, INVALID_STATE, INVALID_PARAMS = -32001, -32005, -32602
BAG = os.environ.get("RSD_BAG") or os.path.join(
    os.environ.get("RSD_SOURCE_DIR", os.path.join(os.path.dirname(__file__), "..", "..")),
    "tests", "data", "realsense", "single_depth_color_640x480.bag")


def arrays(atts):
    return {meta["name"]: attachment_array(meta, data) for meta, data in atts}


class Consolidation(RsdTestCase):
    def wait_job(self, c, job_id):
        msgs = c.collect_until(lambda m: m.get("method") == "job.state" and m["params"]["job_id"] == job_id
                               and m["params"]["state"] in ("done", "failed", "cancelled"))
        return msgs[-1]["params"], [m["params"] for m in msgs if m.get("method") == "job.progress"
                                    and m["params"]["job_id"] == job_id]

    def record(self, c, frames):
        sid = c.call("scene.record", {"frames": frames})["scene_id"]
        c.collect_until(lambda m: m.get("method") == "scene.state" and m["params"]["scene_id"] == sid
                        and m["params"]["state"] != "recording")
        self.assertEqual(c.call("scene.get", {"id": sid})["state"], "complete")
        return sid

    def process(self, c, sid, **kw):
        res = c.call("scene.process", dict({"id": sid}, **kw))
        self.assertEqual(res["scenes"], [sid])
        job, progress = self.wait_job(c, res["job_id"])
        self.assertEqual(job["state"], "done", job)
        return job, progress

    def test_crossing_is_rejected_and_gt_is_close_to_truth(self):
        # 30 fps so storage keeps up and every scripted frame is stored
        d = self.start_daemon(fps=30, extra_args=["--sim-disturb", "motion@20+5"])
        c = self.client(d)
        c.call("events.subscribe")
        sid = self.record(c, 80)
        self.assertCallFails = None
        # not processed yet
        for m, p in (("scene.gt", {"id": sid}), ("scene.render", {"id": sid}), ("scene.noise", {"id": sid, "index": 0})):
            with self.assertRaises(rsdtest.RpcError) as e:
                c.call(m, p)
            self.assertEqual(e.exception.code, INVALID_STATE, m)

        job, progress = self.process(c, sid)
        self.assertTrue(progress, "no job.progress notification")
        fr = [p["progress"] for p in progress]
        self.assertEqual(fr, sorted(fr), "progress went backwards")
        summary = job["result"]["scenes"][0]
        self.assertEqual(summary["state"], "complete")

        s = c.call("scene.get", {"id": sid})
        rows = {r["idx"]: r for r in db_frames(d.db, sid)}
        disturbed = {i for i, r in rows.items() if r["flags"] & 1}
        self.assertTrue(disturbed, "the crossing left no stored frame")
        rejected = {f["index"] for f in s["frames"] if f["rejected"]}
        # every disturbed frame is rejected, no undisturbed frame is
        self.assertEqual(rejected, disturbed)
        for f in s["frames"]:
            self.assertIsNotNone(f["motion_score"])
            self.assertEqual(f["reason"], "motion" if f["rejected"] else None)
        p = s["processing"]
        self.assertEqual(p["kept"], len(rows) - len(disturbed))
        self.assertEqual(p["rejected"], len(disturbed))
        self.assertGreater(p["gt_fill"], p["median_fill"] - 1e-9)
        self.assertGreaterEqual(p["median_fill"], p["raw_fill"])
        self.assertEqual(p["measured"] + p["filled"] + p["holes"], rsdtest.W * rsdtest.H)

        res, atts = c.call_with_attachments("scene.gt", {"id": sid})
        a = arrays(atts)
        np = rsdtest.np
        for name in ("proxy_gt", "median", "valid_count", "pixel_class", "color_median", "truth"):
            self.assertIn(name, a)
        gt, truth, cls = a["proxy_gt"], a["truth"], a["pixel_class"]
        self.assertEqual(gt.shape, (rsdtest.H, rsdtest.W))
        self.assertTrue(((gt >= 0) & (gt <= 10)).all())
        self.assertEqual(int((cls == 1).sum()), p["measured"])
        both = (truth > 0) & (cls == 1)
        err = np.abs(gt[both] - truth[both])
        # the median of 75 frames is far closer to the truth than one frame's noise
        one = c.call_with_attachments("scene.frame", {"id": sid, "index": 0})[1]
        raw = attachment_array(*one[0]).astype(np.float64) * 0.001
        valid = both & (raw > 0)
        single = np.abs(raw[valid] - truth[valid])
        self.assertLess(np.median(err), np.median(single) / 3,
                        "median |gt - truth| %.4f vs one frame %.4f" % (np.median(err), np.median(single)))

        # the noise of a kept frame: residual = raw - gt where both are valid
        k = min(set(rows) - disturbed)
        res, atts = c.call_with_attachments("scene.noise", {"id": sid, "index": k})
        n = arrays(atts)
        self.assertFalse(res["rejected"])
        fr = attachment_array(*c.call_with_attachments("scene.frame", {"id": sid, "index": k})[1][0])
        self.assertTrue(((n["dropout"] == 1) == (fr == 0)).all())
        ok = (fr > 0) & (gt > 0)
        self.assertTrue(np.allclose(n["residual"][ok], fr[ok] * 0.001 - gt[ok], atol=1e-4))
        self.assertTrue(np.allclose(n["scaled"], (np.clip(n["residual"], -10, 10) / 10 + 1) / 2, atol=1e-6))

        res, atts = c.call_with_attachments("scene.render", {"id": sid})
        self.assertTrue(atts[0][1].startswith(b"\x89PNG\r\n\x1a\n"))
        img = rsdtest.decode_color_png(atts[0][1])
        self.assertEqual(img.shape[:2], (res["height"], res["width"]))
        self.assertGreater(img.std(), 10, "an empty picture")

    def test_more_frames_better_ground_truth(self):
        d = self.start_daemon(fps=30)
        c = self.client(d)
        c.call("events.subscribe")
        sid = self.record(c, 64)
        np = rsdtest.np
        results = []
        for n in (1, 4, 16, 64):
            self.process(c, sid, max_frames=n, min_kept=0)
            a = arrays(c.call_with_attachments("scene.gt", {"id": sid})[1])
            results.append((a["proxy_gt"].copy(), a["pixel_class"] == 1, a["truth"]))
        # the same pixels for every n: measured at every n (more frames measure more pixels,
        # harder ones among them); the median error, since depth edges are biased by the
        # final 5x5 median whatever n is
        common = results[0][2] > 0
        for gt, measured, _ in results:
            common &= measured
        errors = [float(np.median(np.abs(gt[common] - truth[common]))) for gt, _, truth in results]
        print("GT median |error| on %d common measured pixels for 1, 4, 16, 64 frames: %r"
              % (common.sum(), errors), file=sys.stderr)
        self.assertGreater(common.sum(), 0.5 * common.size)
        self.assertLess(errors[1], errors[0], "4 frames no better than 1: %r" % errors)
        self.assertLess(errors[2], errors[1], "16 frames no better than 4: %r" % errors)
        # beyond that the simulator's 1/32 px disparity grid (the real camera's) is the floor:
        # the median of quantised depths is itself quantised, so 64 frames may only hold level
        self.assertLessEqual(errors[3], errors[2] * 1.02, "64 frames worse than 16: %r" % errors)

    def test_too_few_frames_rejects_the_scene(self):
        # min_kept 200 of a 200-frame reference: a 20-frame scene needs more than 20 kept
        # frames, which it cannot have, so the rule rejects it whatever the simulator did
        d = self.start_daemon(fps=30)
        c = self.client(d)
        c.call("events.subscribe")
        sid = self.record(c, 20)
        job, _ = self.process(c, sid, min_kept=200)
        self.assertEqual(job["result"]["scenes"][0]["state"], "rejected")
        s = c.call("scene.get", {"id": sid})
        self.assertEqual(s["state"], "rejected")
        self.assertRegex(s["reason"], "too few frames")
        self.assertEqual(s["processing"]["verdict"], "too-few-frames")
        self.assertEqual(s["processing"]["kept"] + s["processing"]["rejected"], 20)
        with self.assertRaises(rsdtest.RpcError) as e:   # no ground truth for a rejected scene
            c.call("scene.gt", {"id": sid})
        self.assertEqual(e.exception.code, INVALID_STATE)
        # a rejected scene can be processed again with the default rule
        self.process(c, sid)
        s = c.call("scene.get", {"id": sid})
        self.assertEqual(s["state"], "complete")
        self.assertEqual(s["processing"]["verdict"], "ok")

    def test_process_errors_and_jobs(self):
        d = self.start_daemon()
        c = self.client(d)
        c.call("events.subscribe")
        for params, code in (({"id": 999}, NOT_FOUND), ({}, INVALID_PARAMS), ({"id": 1, "all": True}, INVALID_PARAMS),
                             ({"id": 1, "motion_threshold": 300}, INVALID_PARAMS), ({"all": True}, NOT_FOUND)):
            with self.assertRaises(rsdtest.RpcError) as e:
                c.call("scene.process", params)
            self.assertEqual(e.exception.code, code, params)
        sid = self.record(c, 10)
        res = c.call("scene.process", {"all": True})
        job, _ = self.wait_job(c, res["job_id"])
        self.assertEqual(job["state"], "done")
        j = c.call("job.get", {"id": res["job_id"]})
        self.assertEqual(j["state"], "done")
        self.assertEqual(j["kind"], "process")
        self.assertEqual(j["progress"], 1)
        self.assertEqual(j["result"]["scenes"][0]["scene_id"], sid)
        self.assertIn(res["job_id"], [x["id"] for x in c.call("job.list")["jobs"]])
        self.assertEqual(c.call("job.list", {"state": "failed"})["jobs"], [])
        with self.assertRaises(rsdtest.RpcError) as e:
            c.call("job.cancel", {"id": res["job_id"]})
        self.assertEqual(e.exception.code, INVALID_STATE)
        with self.assertRaises(rsdtest.RpcError) as e:
            c.call("job.get", {"id": 4242})
        self.assertEqual(e.exception.code, NOT_FOUND)

    def test_import_export_and_bag(self):
        d = self.start_daemon(fps=30)
        c = self.client(d)
        c.call("events.subscribe")
        sid = self.record(c, 12)
        self.process(c, sid)
        out = tempfile.mkdtemp(prefix="rsdit-export-", dir=d.dir)
        self.assertCtl(d.rsdctl("scene", "export", sid, out, timeout=120), 0)
        np = rsdtest.np
        gt = np.load(os.path.join(out, "proxy_gt.npy"))
        self.assertEqual(gt.dtype, np.float32)
        self.assertEqual(gt.shape, (rsdtest.H, rsdtest.W))
        for name in ("proxy_gt.png", "proxy_gt_mask.png", "median.png", "color_median.png"):
            self.assertTrue(os.path.exists(os.path.join(out, name)), name)
        kept = [f["index"] for f in c.call("scene.get", {"id": sid})["frames"] if not f["rejected"]]
        for k in kept:
            self.assertTrue(os.path.exists(os.path.join(out, "residual", "%06d.npy" % k)))
            self.assertTrue(os.path.exists(os.path.join(out, "dropout", "%06d.png" % k)))

        # the export imports back, frame for frame
        res = c.call("scene.import", {"path": out, "label": "back"})
        job, _ = self.wait_job(c, res["job_id"])
        self.assertEqual(job["state"], "done", job)
        new = job["result"]["scene_id"]
        self.assertEqual(job["result"]["format"], "export")
        s = c.call("scene.get", {"id": new})
        self.assertEqual((s["frames_stored"], s["source"], s["label"]), (12, "import:export", "back"))
        for i in (0, 11):
            a = c.call_with_attachments("scene.frame", {"id": sid, "index": i})[1]
            b = c.call_with_attachments("scene.frame", {"id": new, "index": i})[1]
            self.assertEqual(a[0][1], b[0][1], "depth of frame %d changed on the way" % i)
            self.assertEqual(a[1][1], b[1][1], "colour of frame %d changed on the way" % i)

        # the real D435 recording
        self.assertTrue(os.path.exists(BAG), BAG)
        res = c.call("scene.import", {"path": os.path.abspath(BAG)})
        job, _ = self.wait_job(c, res["job_id"])
        self.assertEqual(job["state"], "done", job)
        s = c.call("scene.get", {"id": job["result"]["scene_id"]})
        self.assertEqual((s["width"], s["height"], s["frames_stored"]), (640, 480, 2))
        self.assertEqual(s["model"], "D435")
        self.assertAlmostEqual(s["intrinsics"]["fx"], 390.43, places=1)
        self.assertAlmostEqual(s["camera"]["depth_scale"], 0.001, places=6)
        depth = attachment_array(*c.call_with_attachments("scene.frame", {"id": s["id"], "index": 0})[1][0])
        self.assertGreater((depth > 0).mean(), 0.8)
        self.assertTrue(300 < np.median(depth[depth > 0]) < 3000)
        job, _ = self.process(c, s["id"])
        self.assertEqual(job["result"]["scenes"][0]["state"], "complete")

        # bad input: a clear error naming the file, nothing left behind
        bad = os.path.join(d.dir, "bad")
        os.makedirs(os.path.join(bad, "depth"))
        with open(os.path.join(bad, "camera.json"), "w") as f:
            f.write('{"width": 4, "height": 4, "fx": 2, "fy": 2, "cx": 2, "cy": 2, "depth_scale": 0.001,'
                    ' "baseline_m": 0.05}')
        from PIL import Image
        Image.fromarray(np.zeros((4, 4), np.uint8)).save(os.path.join(bad, "depth", "000000.png"))
        before = c.call("scene.list")["total"]
        res = c.call("scene.import", {"path": bad})
        job, _ = self.wait_job(c, res["job_id"])
        self.assertEqual(job["state"], "failed")
        self.assertIn("000000.png", job["error"])
        self.assertIn("16-bit", job["error"])
        self.assertEqual(c.call("scene.list")["total"], before)
        trunc = os.path.join(d.dir, "trunc.bag")
        with open(BAG, "rb") as f, open(trunc, "wb") as g:
            g.write(f.read()[:300000])
        job, _ = self.wait_job(c, c.call("scene.import", {"path": trunc})["job_id"])
        self.assertEqual(job["state"], "failed")
        self.assertIn("trunc.bag", job["error"])
        self.assertEqual(c.call("scene.list")["total"], before)
        for params, code in (({"path": "relative/x"}, INVALID_PARAMS), ({"path": "/nonexistent/x"}, NOT_FOUND),
                             ({"path": out, "format": "tiff"}, INVALID_PARAMS)):
            with self.assertRaises(rsdtest.RpcError) as e:
                c.call("scene.import", params)
            self.assertEqual(e.exception.code, code, params)

    def test_scene_deleted_while_processed(self):
        """Deleting a scene whose processing is queued or running: the job ends failed or, if
        it was quicker, done; either way no result lands on another scene, and ids are never
        reused."""
        d = self.start_daemon(fps=30)
        c = self.client(d)
        c.call("events.subscribe")
        sid = self.record(c, 60)
        job = c.call("scene.process", {"id": sid})["job_id"]
        c.call("scene.delete", {"id": sid})
        st, _ = self.wait_job(c, job)
        self.assertIn(st["state"], ("failed", "done"), st)
        if st["state"] == "failed":
            self.assertRegex(st["error"], "(?i)deleted|no longer exists", st)
        new = self.record(c, 5)
        self.assertGreater(new, sid, "a scene id was reused")
        self.assertIsNone(c.call("scene.get", {"id": new})["processing"])
        with self.assertRaises(rsdtest.RpcError) as e:
            c.call("scene.gt", {"id": new})
        self.assertEqual(e.exception.code, INVALID_STATE)
        self.assertEqual(rsdtest.db_query(d.db, "SELECT count(*) AS n FROM scene_gt")[0]["n"], 0)

    def test_import_thesis_layout(self):
        d = self.start_daemon()
        c = self.client(d)
        c.call("events.subscribe")
        np = rsdtest.np
        from PIL import Image
        root = os.path.join(d.dir, "depths_vid_0001")
        os.makedirs(os.path.join(root, "depths"))
        os.makedirs(os.path.join(root, "images"))
        rng = np.random.default_rng(3)
        for i in range(3):
            depth = (1500 + rng.normal(0, 5, (48, 64))).astype(np.uint16)
            depth[:, :4] = 0
            np.save(os.path.join(root, "depths", "raw_%04d.npy" % i), depth)
            Image.fromarray(np.full((48, 64, 3), 90 + i, np.uint8)).save(os.path.join(root, "images", "color_%04d.jpg" % i))
        job, _ = self.wait_job(c, c.call("scene.import", {"path": root, "label": "thesis"})["job_id"])
        self.assertEqual(job["state"], "done", job)
        self.assertEqual(job["result"]["format"], "thesis")
        s = c.call("scene.get", {"id": job["result"]["scene_id"]})
        self.assertEqual((s["frames_stored"], s["width"], s["height"], s["source"]), (3, 64, 48, "import:thesis"))
        depth = attachment_array(*c.call_with_attachments("scene.frame", {"id": s["id"], "index": 2})[1][0])
        self.assertTrue((depth == np.load(os.path.join(root, "depths", "raw_0002.npy"))).all())
        # a frame of another size is refused, naming it
        np.save(os.path.join(root, "depths", "raw_0003.npy"), np.zeros((10, 10), np.uint16))
        job, _ = self.wait_job(c, c.call("scene.import", {"path": root})["job_id"])
        self.assertEqual(job["state"], "failed")
        self.assertIn("raw_0003.npy", job["error"])
        # 8-bit "depth"
        np.save(os.path.join(root, "depths", "raw_0003.npy"), np.zeros((48, 64), np.uint8))
        job, _ = self.wait_job(c, c.call("scene.import", {"path": root})["job_id"])
        self.assertEqual(job["state"], "failed")
        self.assertIn("uint16", job["error"])

    def assertCtl(self, res, rc):
        self.assertEqual(res.rc, rc, repr(res))
        return res


if __name__ == "__main__":
    rsdtest.main(watchdog_s=float(os.environ.get("RSD_TEST_WATCHDOG_S", "230")))   # meson's timeout less 10 s
