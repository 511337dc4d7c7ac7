#!/usr/bin/python3
"""The downstream experiment (scripts/eval/downstream) end to end at its --quick size: it
starts its own rsdd, records, consolidates, fits and trains the generators, trains the U-Net
once per condition and writes JSON and a PNG chart. Checks the plumbing, not the numbers:
every condition is there with a finite MSE, the frames per scene are what the condition
says (baseline F, +generator 2F, real 2F), every condition ran the same optimiser steps, and
the chart is a valid PNG. Skips without PyTorch."""
import sys

sys.dont_write_bytecode = True
import json
import math
import os
import subprocess
import tempfile
import unittest

import rsdtest

SCRIPT = os.path.join(rsdtest.SOURCE_DIR, "scripts", "eval", "downstream")
GENERATORS = ["random", "physical", "vae"]

try:
    import torch  # noqa: F401
    TORCH_ERROR = None
except Exception as e:   # not installed (or broken)
    TORCH_ERROR = "PyTorch cannot be imported (%s); install python3-torch" % e


class Downstream(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        if TORCH_ERROR:
            raise unittest.SkipTest(TORCH_ERROR)
        if os.environ.get("RSD_SANITIZED") == "1":
            # the daemon paths it drives (record, process, fit, train, augment) run under the
            # sanitizers in test_augment and test_vae_train; this checks the experiment's plumbing
            raise unittest.SkipTest("the downstream experiment runs in the plain build only")
        cls.tmp = tempfile.TemporaryDirectory(prefix="rsdit-downstream-")
        cls.png = os.path.join(cls.tmp.name, "downstream.png")
        env = dict(os.environ, RSD_BUILD_DIR=rsdtest.BUILD_DIR)
        env.pop("NOTIFY_SOCKET", None)
        cmd = [sys.executable, SCRIPT, "--quick", "--json", "--build", rsdtest.BUILD_DIR,
               "--generators", ",".join(GENERATORS), "--png", cls.png]
        cls.proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env,
                                  stdin=subprocess.DEVNULL)
        cls.out = "command: %s\nexit %d\nstderr:\n%s\nstdout:\n%s" % (
            " ".join(cmd), cls.proc.returncode, cls.proc.stderr[-6000:], cls.proc.stdout[-3000:])
        cls.result = None
        if cls.proc.returncode == 0:
            try:
                cls.result = json.loads(cls.proc.stdout)
            except ValueError:
                pass

    @classmethod
    def tearDownClass(cls):
        cls.tmp.cleanup()

    def setUp(self):
        self.assertEqual(self.proc.returncode, 0, self.out)
        self.assertIsNotNone(self.result, "stdout is not JSON\n" + self.out)

    def conditions(self):
        return {c["condition"]: c for c in self.result["conditions"]}

    def test_conditions_and_frames(self):
        conds = self.conditions()
        F = self.result["config"]["frames"]
        want = {"baseline": (F, F, 0), "real 2F": (2 * F, 2 * F, 0)}
        want.update({"+" + g: (2 * F, F, F) for g in GENERATORS})
        self.assertEqual(sorted(conds), sorted(want), self.out)
        for name, (frames, real, synthetic) in want.items():
            c = conds[name]
            self.assertEqual((c["frames_per_scene"], c["real_frames_per_scene"], c["synthetic_frames_per_scene"]),
                             (frames, real, synthetic), name)
            self.assertTrue(c["runs"], name)
            for key in ("mse_mean", "mae_mean"):
                self.assertTrue(math.isfinite(c[key]) and c[key] > 0, "%s %s = %r" % (name, key, c[key]))
            for run in c["runs"]:
                self.assertTrue(math.isfinite(run["mse"]) and run["mse"] > 0, "%s %r" % (name, run))
            self.assertTrue(math.isfinite(c["delta_pct"]), name)
        self.assertEqual(conds["baseline"]["delta_pct"], 0.0)
        # the truth comes from the daemon (scene.gt), and held-out scenes are not trained on
        self.assertIn("truth", self.result["truth_source"])
        self.assertFalse(set(self.result["train_scenes"]) & set(self.result["test_scenes"]))

    def test_same_steps_everywhere(self):
        steps = {run["steps"] for c in self.result["conditions"] for run in c["runs"]}
        steps |= {c["steps"] for c in self.result["conditions"]}
        self.assertEqual(steps, {self.result["config"]["steps"]})
        seeds = {tuple(r["seed"] for r in c["runs"]) for c in self.result["conditions"]}
        self.assertEqual(len(seeds), 1, "every condition runs the same seeds: %r" % seeds)

    def test_generators_ran_through_the_daemon(self):
        notes = self.result["generators"]
        for g in GENERATORS:
            self.assertIn(g, notes)
        self.assertGreater(notes["random"]["dropout_rate"], 0)
        self.assertIn("version", notes["physical"])
        self.assertIsNotNone(notes["vae"]["epochs"])

    def test_png(self):
        self.assertEqual(self.result["png"], self.png)
        with open(self.png, "rb") as f:
            data = f.read()
        w, h, bit_depth, color_type = rsdtest.png_header(data)
        self.assertGreater(w, 100)
        self.assertGreater(h, 100)
        self.assertTrue(data.endswith(b"IEND\xaeB`\x82"), "the PNG ends with its IEND chunk")
        if rsdtest.HAVE_IMAGING:
            im = rsdtest.Image.open(self.png)
            im.load()
            self.assertEqual(im.size, (w, h))

    def test_table_on_stderr(self):
        # with --json the table goes to stderr, stdout stays machine-readable
        self.assertIn("condition", self.proc.stderr)
        self.assertIn("frames/scene", self.proc.stderr)
        for name in self.conditions():
            self.assertIn(name, self.proc.stderr)


if __name__ == "__main__":
    rsdtest.main(needs_imaging=False, watchdog_s=float(os.environ.get("RSD_TEST_WATCHDOG_S", "590")))
