#!/usr/bin/python3
"""The physical noise model through the daemon: the model.* methods and their errors, fit
with confidence intervals and a held-out split, compare with tables and error maps, and the
whole loop — diagnose names the hidden effect, adding it closes the gap to the true model —
on live recordings, on imported ones (the export/import layout), and the control (no hidden
effect: no verdict)."""
import sys

sys.dont_write_bytecode = True
import json
import os
import tempfile

import noiseloop
import rsdtest
from rsdtest import INVALID_PARAMS, INVALID_STATE, NOT_FOUND

FRAMES = 30
BAG = os.path.join(rsdtest.SOURCE_DIR, "tests", "data", "realsense", "single_depth_color_640x480.bag")
# Intel's typical subpixel RMS for the D4xx (effects.md §1.2): 0.08 px, 0.05 to 0.2 px
INTEL_SUBPIXEL = (0.05, 0.2)


class NoiseModel(rsdtest.RsdTestCase):
    def daemon(self, hidden=None, params=None, **kw):
        return self.start_daemon(fps=30, extra_args=noiseloop.sim_args(hidden, params), **kw)

    def test_methods_and_errors(self):
        d = self.daemon("low_albedo_dropout", noiseloop.HIDDEN["low_albedo_dropout"])
        ids = noiseloop.record_scenes(self, d, 3, 20)
        c = self.client(d)
        c.call("events.subscribe", {"topics": ["job"]})

        lib = c.call("model.effects", {})
        names = [e["id"] for e in lib["effects"]]
        for e in ["axial_noise", "invalid_band", "occlusion_shadow", "low_albedo_dropout", "incidence_angle",
                  "range_limit", "edge_flying_pixels", "specular_dropout", "textureless_dropout",
                  "random_dropout", "gaussian_noise", "projector_shadow", "subpixel_ripple", "quantization"]:
            self.assertIn(e, names)
        self.assertEqual(lib["default_effects"], noiseloop.DEFAULT_EFFECTS)
        for e in lib["effects"]:
            self.assertTrue(e["cause"].endswith("."), e)
            for p in e["params"]:
                self.assertLessEqual(p["lo"], p["default"], p)
                self.assertLessEqual(p["default"], p["hi"], p)
        d415 = {e["id"]: e for e in c.call("model.effects", {"camera": "D415"})["effects"]}
        self.assertIn("axial_noise", d415)

        v1 = c.call("model.create", {"name": "m"})
        self.assertEqual((v1["version"], v1["change"], v1["fitted"], v1["camera"]), (1, "create", False, "D435"))
        self.assertEqual(v1["effects"], noiseloop.DEFAULT_EFFECTS)
        self.assertCallFails(c, "model.create", {"name": "m"}, INVALID_STATE)
        self.assertCallFails(c, "model.create", {"name": "-x"}, INVALID_PARAMS)
        self.assertCallFails(c, "model.create", {"name": "x", "effects": ["no_such_effect"]}, INVALID_PARAMS)
        self.assertCallFails(c, "model.create", {"name": "x", "effects": ["axial_noise", "axial_noise"]},
                             INVALID_PARAMS)
        self.assertCallFails(c, "model.create", {"name": "x", "camera": "D455"}, INVALID_PARAMS, "camera")
        self.assertCallFails(c, "model.create", {"name": "x", "params": {"axial_noise.s": 99}}, INVALID_PARAMS)
        self.assertCallFails(c, "model.create", {"name": "x", "params": {"nope.s": 1}}, INVALID_PARAMS)
        self.assertCallFails(c, "model.get", {"name": "nope"}, NOT_FOUND)
        self.assertCallFails(c, "model.get", {"name": "m", "version": 7}, NOT_FOUND)
        self.assertCallFails(c, "model.fit", {"name": "nope"}, NOT_FOUND)
        self.assertCallFails(c, "model.fit", {"name": "m", "scenes": []}, INVALID_PARAMS, "scenes")
        self.assertCallFails(c, "model.fit", {"name": "m", "bogus": 1}, INVALID_PARAMS, "bogus")
        self.assertCallFails(c, "model.diagnose", {"name": "m"}, INVALID_STATE)
        self.assertCallFails(c, "model.fit", {"name": "m", "gt": "median"}, INVALID_PARAMS, "gt")
        self.assertCallFails(c, "model.add_effect", {"name": "m", "effect": "axial_noise"}, INVALID_STATE)
        self.assertCallFails(c, "model.add_effect", {"name": "m", "effect": "nope"}, INVALID_PARAMS)
        self.assertCallFails(c, "model.remove_effect", {"name": "m", "effect": "range_limit"}, INVALID_STATE)
        self.assertCallFails(c, "model.result", {"name": "m", "kind": "comparison"}, NOT_FOUND)
        self.assertCallFails(c, "model.result", {"name": "m", "kind": "other"}, INVALID_PARAMS, "kind")

        # a fit job on a scene that is not processed fails with a clear error, the daemon serves on
        unprocessed, _, _, _ = self.record(d, frames=5)
        res = c.call("model.fit", {"name": "m", "scenes": [ids[0], unprocessed]})
        job = noiseloop.wait_job(c, res["job_id"])
        self.assertEqual(job["state"], "failed")
        self.assertIn("not processed", job["error"])

        fit = noiseloop.run_job(self, c, "model.fit", {"name": "m", "scenes": ids, "val_scenes": [ids[2]],
                                                        "max_pixels": 5000, "samples": 8})
        self.assertEqual(fit["version"], 2)
        self.assertEqual(fit["fit"]["train_scenes"], ids[:2])
        self.assertEqual(fit["fit"]["val_scenes"], [ids[2]])
        self.assertLess(fit["fit"]["nll_best"], fit["fit"]["nll_start"])
        for p in fit["params"]:
            self.assertLessEqual(p["ci_lo"], p["value"], p)
            self.assertLessEqual(p["value"], p["ci_hi"], p)
        s = {p["name"]: p for p in fit["params"]}
        self.assertLess(s["axial_noise.s"]["ci_hi"] - s["axial_noise.s"]["ci_lo"], 0.2 * s["axial_noise.s"]["value"])
        sc = fit["scores"]
        for k in ("score", "score_dropout", "score_noise", "score_static", "crps_m", "logloss", "brier", "ece",
                  "nll", "z_mean", "z_std", "median_abs_log_sigma_ratio"):
            self.assertIsInstance(sc[k], float, k)
        # the score is the excess over what the data allow, its two parts add up to it; no
        # model explains the frames better than they allow (the built-in simulator's noise is
        # not the default model's, so something is left)
        self.assertAlmostEqual(sc["score"], sc["score_dropout"] + sc["score_noise"], places=9)
        self.assertGreater(sc["score"], 0.01, sc)
        self.assertGreater(sc["crps_m"], 0)

        # the default split is deterministic: the same scenes give the same validation scenes
        fa = noiseloop.run_job(self, c, "model.fit", {"name": "m", "version": 1, "scenes": ids, "max_pixels": 2000,
                                                       "samples": 4})
        fb = noiseloop.run_job(self, c, "model.fit", {"name": "m", "version": 1, "scenes": list(reversed(ids)),
                                                       "max_pixels": 2000, "samples": 4})
        self.assertEqual(fa["fit"]["val_scenes"], fb["fit"]["val_scenes"])
        self.assertEqual(len(fa["fit"]["val_scenes"]), 2)   # half of 3, and at least 2

        got = c.call("model.get", {"name": "m", "version": 2})
        self.assertTrue(got["fitted"])
        self.assertEqual(got["scores"]["score"], sc["score"])
        cmp, atts = c.call_with_attachments("model.result", {"name": "m", "kind": "comparison", "version": 2,
                                                             "maps": True})
        r = cmp["result"]
        self.assertEqual(r["scenes"], [ids[2]])
        self.assertEqual(len(atts), len(r["maps"]))
        self.assertEqual({m["kind"] for m in r["maps"]}, {"dropout", "noise"})
        for meta, data in atts:
            self.assertEqual(data[:8], b"\x89PNG\r\n\x1a\n")
        feats = {t["feature"] for t in r["tables"]}
        for f in ("z", "theta", "theta_x", "edge_dist", "edge_offset", "visible", "luma", "texture", "highlight",
                  "column", "row", "border_dist", "gt_class"):
            self.assertIn(f, feats)
        for t in r["tables"]:
            total = sum(b["share"] or 0 for b in t["bins"]) + (t["undefined_share"] or 0)
            self.assertAlmostEqual(total, 1.0, delta=0.02, msg=t["feature"])
        self.assertEqual(sum(b["frames"] for b in r["calibration"]), r["scores"]["frames"])

        cmpj = noiseloop.run_job(self, c, "model.compare", {"name": "m", "version": 2, "samples": 8})
        self.assertEqual(cmpj["scenes"], [ids[2]])
        self.assertAlmostEqual(cmpj["scores"]["score"], sc["score"], places=9)   # seeded: reproducible

        # a fit against the simulator's truth; compare and diagnose follow it, also for the
        # unfitted version add-effect makes from it
        ft = noiseloop.run_job(self, c, "model.fit", {"name": "m", "version": 2, "scenes": ids, "val_scenes": [ids[2]],
                                                       "max_pixels": 2000, "samples": 4, "gt": "truth"})
        self.assertEqual(ft["fit"]["gt"], "truth")
        ct = noiseloop.run_job(self, c, "model.compare", {"name": "m", "version": ft["version"], "samples": 4})
        self.assertEqual(ct["gt"], "truth")

        v = c.call("model.add_effect", {"name": "m", "effect": "low_albedo_dropout"})
        cu = noiseloop.run_job(self, c, "model.compare", {"name": "m", "samples": 4})
        self.assertEqual((cu["version"], cu["gt"], cu["scenes"]), (v["version"], "truth", [ids[2]]))
        self.assertEqual((v["change"], v["fitted"]), ("add-effect low_albedo_dropout", False))
        old = {p["name"]: p["value"] for p in c.call("model.get", {"name": "m", "version": v["parent"]})["params"]}
        new = {p["name"]: p["value"] for p in v["params"]}
        self.assertEqual(new["axial_noise.s"], old["axial_noise.s"])
        v = c.call("model.remove_effect", {"name": "m", "effect": "low_albedo_dropout"})
        self.assertEqual(v["effects"], noiseloop.DEFAULT_EFFECTS)
        h = c.call("model.history", {"name": "m"})
        self.assertEqual([x["version"] for x in h["versions"]], list(range(1, v["version"] + 1)))
        self.assertEqual(h["versions"][1]["scores"]["score"], sc["score"])
        lst = c.call("model.list")["models"]
        self.assertEqual([(x["name"], x["version"], x["fitted_version"]) for x in lst],
                         [("m", v["version"], ft["version"])])
        self.assertTrue(c.call("model.delete", {"name": "m"})["deleted"])
        self.assertCallFails(c, "model.delete", {"name": "m"}, NOT_FOUND)
        self.assertEqual(c.call("model.list")["models"], [])

    def test_sim_effects_bad_input(self):
        """rsdd refuses a bad --sim-effects at start-up with a sentence, not a failed recording."""
        import subprocess
        cases = [(["--sim-effects", "default,no_such_effect"], "unknown effect"),
                 (["--sim-effects", "axial_noise,axial_noise"], "listed twice"),
                 (["--sim-effects", "default", "--sim-effect-params", "axial_noise.s=9"], "bounds"),
                 (["--sim-effects", "default", "--sim-effect-params", "nope.x=1"], "parameter"),
                 (["--sim-effect-params", "axial_noise.s=0.1"], "needs --sim-effects")]
        for args, msg in cases:
            p = subprocess.run([rsdtest.RSDD, "--camera", "sim"] + args, capture_output=True, text=True,
                               timeout=rsdtest.T_START)
            self.assertNotEqual(p.returncode, 0, args)
            self.assertIn(msg, p.stderr, args)
        p = subprocess.run([rsdtest.RSDD, "--list-effects"], capture_output=True, text=True, timeout=rsdtest.T_START)
        self.assertEqual(p.returncode, 0)
        self.assertIn("low_albedo_dropout.i50", p.stdout)

    def test_fit_reads_the_frames_processing_kept(self):
        """scene.process max_frames N: the fit reads those N frames' kept ones, not the
        frames past N, which processing never considered."""
        d = self.daemon()
        sid, _, _, _ = self.record(d, frames=20)
        c = self.client(d, timeout=600)
        c.call("events.subscribe", {"topics": ["job"]})
        noiseloop.run_job(self, c, "scene.process", {"id": sid, "max_frames": 8})
        c.call("model.create", {"name": "m"})
        fit = noiseloop.run_job(self, c, "model.fit", {"name": "m", "scenes": [sid], "max_pixels": 2000})
        f = fit["fit"]
        self.assertGreater(f["pixels"], 0)
        self.assertLessEqual(f["pixel_frames"], 8 * f["pixels"], f)
        self.assertGreater(f["pixel_frames"], 4 * f["pixels"], f)

    def test_rsdctl_model(self):
        d = self.daemon()
        ids = noiseloop.record_scenes(self, d, 2, 15)
        r = self.assertCtl(d.rsdctl("model", "effects"))
        self.assertIn("low_albedo_dropout", r.stdout)
        self.assertIn("Default model: axial_noise, invalid_band, occlusion_shadow, random_dropout", r.stdout)
        self.assertCtl(d.rsdctl("model", "create", "rig", "--effects", "axial_noise,random_dropout"))
        r = self.assertCtl(d.rsdctl("--json", "model", "fit", "rig", "--scenes", ",".join(map(str, ids)),
                                    "--max-pixels", "2000", "--samples", "4"))
        j = json.loads(r.stdout)
        self.assertEqual(j["version"], 2)
        r = self.assertCtl(d.rsdctl("model", "show", "rig"))
        self.assertIn("axial_noise.s", r.stdout)
        # the split, by scene id (train and held-out together are the scenes of the fit)
        fit = j["fit"]
        split = sorted(fit["train_scenes"] + fit["val_scenes"])
        self.assertEqual(split, sorted(ids))
        self.assertRegex(r.stdout, r"trained on: scenes %s\b" % ",".join(map(str, fit["train_scenes"])))
        self.assertIn("95% CI", r.stdout)
        r = self.assertCtl(d.rsdctl("model", "history", "rig"))
        self.assertIn("Held-out score", r.stdout)
        r = self.assertCtl(d.rsdctl("model", "compare", "rig", "--samples", "4"))
        self.assertIn("Where the loss concentrates", r.stdout)
        self.assertCtl(d.rsdctl("model", "create", "rig"), rc=1)
        self.assertCtl(d.rsdctl("model", "fit", "rig", "--scenes", "x"), rc=3)
        self.assertCtl(d.rsdctl("model", "show", "nope"), rc=1)
        with tempfile.TemporaryDirectory() as tmp:
            out = os.path.join(tmp, "r.html")
            self.assertCtl(d.rsdctl("model", "report", "rig", out))
            with open(out, encoding="utf-8") as f:
                page = f.read()
            for sec in ('id="history-chart"', 'id="params"', 'id="maps"', "data:image/png;base64,"):
                self.assertIn(sec, page)

    def test_real_d435_axial_noise(self):
        """The real D435 recording (2 frames, 640x480): axial_noise fits, its subpixel value
        is printed next to Intel's typical range. Two frames give one degree of freedom of
        temporal variance per pixel: ~300k pixels pin s well, but the value describes this one
        recording."""
        d = self.daemon()
        c = self.client(d, timeout=300)
        c.call("events.subscribe", {"topics": ["job"]})
        r = noiseloop.run_job(self, c, "scene.import", {"path": BAG})
        sid = r["scene_id"]
        noiseloop.run_job(self, c, "scene.process", {"id": sid})
        c.call("model.create", {"name": "d435", "camera": "D435", "effects": ["axial_noise", "invalid_band",
                                                                            "random_dropout"]})
        fit = noiseloop.run_job(self, c, "model.fit", {"name": "d435", "scenes": [sid], "max_pixels": 200000})
        self.assertEqual(fit["fit"]["val_scenes"], [])
        self.assertIsNone(fit["scores"])
        p = {x["name"]: x for x in fit["params"]}
        s = p["axial_noise.s"]
        print("REAL-D435 axial_noise.s = %.4f px (95%% CI %.4f-%.4f), floor %.3g m; Intel typical %.2f-%.2f px"
              % (s["value"], s["ci_lo"], s["ci_hi"], p["axial_noise.floor"]["value"], *INTEL_SUBPIXEL), flush=True)
        self.assertFalse(s["at_bound"], s)
        self.assertGreater(s["value"], 0.01)
        self.assertLess(s["ci_hi"] - s["ci_lo"], 0.5 * s["value"], s)

    def test_loop_through_imported_recordings(self):
        """The same loop on scenes that arrive through the export/import layout: recorded by
        one daemon whose truth hides low_albedo_dropout, exported with rsdctl, imported into a
        second daemon, processed there and diagnosed."""
        hidden = "low_albedo_dropout"
        params = noiseloop.HIDDEN[hidden]
        src = self.daemon(hidden, params)
        ids = noiseloop.record_scenes(self, src, 4, FRAMES)
        dst = self.start_daemon(fps=30, seed=9)
        c = self.client(dst, timeout=600)
        c.call("events.subscribe", {"topics": ["job"]})
        with tempfile.TemporaryDirectory() as tmp:
            imported = []
            for sid in ids:
                out = os.path.join(tmp, "scene-%d" % sid)
                self.assertCtl(src.rsdctl("scene", "export", sid, out, "--no-noise"))
                r = noiseloop.run_job(self, c, "scene.import", {"path": out, "label": "imported"})
                imported.append(r["scene_id"])
        job = noiseloop.run_job(self, c, "scene.process", {"all": True})
        self.assertEqual(len(job["scenes"]), 4)
        out = noiseloop.loop(self, c, imported, hidden, params)
        print("IMPORTED hidden %s: rank %s, verdict %s, score before %.6g after %.6g true %.6g"
              % (hidden, out["rank"], out["verdict"], out["before"], out.get("after", float("nan")), out["true"]))
        self.assertEqual(out["verdict"], hidden, out["diagnosis"]["candidates"])
        gap = out["before"] - out["true"]
        self.assertGreater(gap, 0)
        self.assertLessEqual(out["after"], out["before"] - 0.5 * gap)


if __name__ == "__main__":
    rsdtest.main(watchdog_s=float(os.environ.get("RSD_TEST_WATCHDOG_S", "390")))   # meson's timeout less 10 s
