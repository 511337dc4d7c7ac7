#!/usr/bin/python3
"""rsdctl model improve: the noise-model loop (diagnose -> add the verdict -> refit on the same
split, until the verdict is none, a round does not lower the held-out score, or --max-rounds)
as one command, run as a real rsdctl process against a real rsdd whose simulated truth is the
default model plus a hidden low_albedo_dropout.

Asserted: the --json object's rounds (the held-out score never rises from round to round, every
refit held out the same scenes, the first verdict is the hidden effect, the loop stopped on
"none" or after --max-rounds, exit status 0), the version history matches what it says it did,
the human output (a row per round and the summary line), the report's table of rounds
(reconstructed from the history), and the errors: an unknown model (exit 1 and the daemon's
message), bad options (exit 3) and no daemon (exit 2)."""
import sys

sys.dont_write_bytecode = True
import json
import os
import re
import shutil
import socket
import tempfile
import threading
import unittest

import noiseloop
import rsdtest

HIDDEN = "low_albedo_dropout"
SCENES = 4
FRAMES = 30
MAX_PIXELS = 8000
SAMPLES = 8
SUMMARY_RE = re.compile(r"^Summary: (\d+) rounds?, (\d+) effects? added \((.*)\); held-out score (\S+) -> (\S+) "
                        r"nats per pixel-frame.*; stopped: (none|max rounds)", re.M)


class ModelImprove(rsdtest.RsdTestCase):
    def test_improve(self):
        d = self.start_daemon(fps=30, seed=3, extra_args=noiseloop.sim_args(HIDDEN, noiseloop.HIDDEN[HIDDEN]))
        ids = noiseloop.record_scenes(self, d, SCENES, FRAMES)
        scenes = ",".join(map(str, ids))
        self.assertCtl(d.rsdctl("model", "create", "m"))

        # --- the loop, --json: one object on stdout
        r = d.rsdctl("--json", "--no-progress", "model", "improve", "m", "--scenes", scenes, "--max-rounds", "3",
                     "--max-pixels", MAX_PIXELS, "--samples", SAMPLES, timeout=300)
        self.assertEqual(r.rc, 0, r)
        j = r.json
        self.assertIsInstance(j, dict, r)
        self.assertEqual(j["model"], "m")
        self.assertIn(j["stopped"], ("none", "max_rounds"), j)
        rounds = j["rounds"]
        self.assertGreaterEqual(len(rounds), 1, j)
        self.assertLessEqual(len(rounds), 3, j)
        self.assertEqual([x["round"] for x in rounds], list(range(1, len(rounds) + 1)))
        self.assertEqual(rounds[0]["verdict"], HIDDEN, j)
        self.assertEqual(j["fitted_first"], 2, j)          # version 1 was not fitted: fitted first
        self.assertEqual(sorted(j["train_scenes"] + j["val_scenes"]), sorted(ids))
        self.assertGreaterEqual(len(j["val_scenes"]), 1)
        # the scores never rise: each round starts where the last one ended, and falls
        score = j["score_first"]
        self.assertIsInstance(score, float, j)
        for x in rounds:
            self.assertEqual(x["score_before"], score, x)
            for k in ("gain", "gain_lo"):
                self.assertIsInstance(x[k], float, x)
            if x["verdict"] is None:
                self.assertIsNone(x["score_after"], x)
                continue
            self.assertTrue(x["kept"], x)
            self.assertLess(x["score_after"], x["score_before"], x)
            parts = x["parts"]
            for k in ("dropout", "noise", "static"):
                self.assertIsInstance(parts[k], float, (k, x))
            self.assertAlmostEqual(parts["dropout"] + parts["noise"], x["score_after"], delta=1e-6 + 1e-6 * abs(x["score_after"]))
            self.assertGreater(x["gain"], 0, x)
            score = x["score_after"]
        self.assertEqual(j["score_last"], score)
        self.assertLess(j["score_last"], j["score_first"])
        added = [x["verdict"] for x in rounds if x["verdict"]]
        self.assertEqual(j["effects_added"], added)
        self.assertIsNone(j["removed_again"])
        if j["stopped"] == "none":
            self.assertIsNone(rounds[-1]["verdict"])
        else:
            self.assertEqual(len(rounds), 3)
        print("IMPROVE rounds %s, stopped %s, scores %s" % (
            [(x["verdict"], x["gain"], x["gain_lo"], x["score_before"], x["score_after"]) for x in rounds],
            j["stopped"], [j["score_first"]] + [x["score_after"] for x in rounds if x["score_after"] is not None]),
            flush=True)

        # the history is what it says: fit, then add-effect + fit per round, every fit on the same split
        with d.client() as c:
            h = c.call("model.history", {"name": "m"})["versions"]
            newest = c.call("model.get", {"name": "m"})
        self.assertEqual(newest["version"], j["version"])
        self.assertTrue(newest["fitted"])
        self.assertEqual(newest["scores"]["score"], j["score_last"])
        self.assertEqual(sorted(newest["effects"]), sorted(noiseloop.DEFAULT_EFFECTS + added))
        changes = [v["change"] for v in h]
        self.assertEqual(changes, ["create", "fit"] + sum((["add-effect " + e, "fit"] for e in added), []))
        for v in h:
            if v["fitted"]:
                self.assertEqual(v["val_scenes"], j["val_scenes"], v)

        # --- the human output: a row per round and the summary line; a fitted model at "none"
        # (or at the max) runs one diagnosis more and prints it
        r = self.assertCtl(d.rsdctl("--no-progress", "model", "improve", "m", "--max-rounds", "1",
                                    "--max-pixels", MAX_PIXELS, timeout=300))
        self.assertIn("ROUND", r.stdout)
        m = SUMMARY_RE.search(r.stdout)
        self.assertIsNotNone(m, r)
        self.assertEqual(m.group(1), "1")
        self.assertEqual(float(m.group(4)), float("%.4g" % j["score_last"]), r)
        if j["stopped"] == "none":
            self.assertIn("verdict: none", r.stdout)
            self.assertEqual(m.group(6), "none", r)

        # --- the report shows the rounds, reconstructed from the history
        with tempfile.TemporaryDirectory() as tmp:
            out = os.path.join(tmp, "m.html")
            self.assertCtl(d.rsdctl("model", "report", "m", out))
            with open(out, encoding="utf-8") as f:
                page = f.read()
        # (assertTrue: a failing assertIn would print the whole page, maps and all)
        self.assertTrue('<div id="rounds">' in page, "the report has no rounds table")
        rounds = page[page.index('<div id="rounds">'):]
        rounds = rounds[:rounds.index("</section>")]
        self.assertTrue("Rounds of the loop" in rounds, rounds)
        self.assertEqual(rounds.count("<tr><td>"), len(added), rounds)
        if added:
            self.assertTrue("<b>%s</b>" % HIDDEN in rounds, rounds)
            self.assertTrue("did not lower" not in rounds, rounds)

        # --- errors
        r = d.rsdctl("model", "improve", "nope")
        self.assertEqual(r.rc, 1, r)
        self.assertIn("nope", r.stderr)
        self.assertNotIn("Summary", r.stdout)
        r = d.rsdctl("--json", "model", "improve", "nope")
        self.assertEqual(r.rc, 1, r)
        self.assertIn("error", r.json, r)
        self.assertCtl(d.rsdctl("model", "improve", "m", "--max-rounds", "0"), rc=3)
        self.assertCtl(d.rsdctl("model", "improve", "m@2"), rc=3)
        self.assertCtl(d.rsdctl("model", "improve", "m", "--scenes", "1", "--label", "x"), rc=3)
        r = rsdtest.rsdctl(["model", "improve", "m"], socket_path=os.path.join(d.dir, "no-such.sock"))
        self.assertEqual(r.rc, 2, r)
        self.assertIn("cannot connect", r.stderr)
        r = self.assertCtl(d.rsdctl("model", "improve", "--help"))
        for word in ("remove-effect", "--max-rounds", "nats per pixel-frame", "no_improvement"):
            self.assertIn(word, r.stdout)


class FakeRsdd:
    """A scripted stand-in for rsdd on a Unix socket (the protocol's framing and the model.*
    methods the loop calls), for what a real daemon does not do on demand: a verdict whose
    refit scores worse, a job that fails. fits: the held-out score of each fit in turn (None:
    the job fails); verdicts: each diagnosis's verdict in turn. Records every request."""

    def __init__(self, path, fits, verdicts):
        self.fits, self.verdicts = list(fits), list(verdicts)
        self.requests = []
        self.versions = [{"version": 1, "parent": None, "change": "create", "effects": list(noiseloop.DEFAULT_EFFECTS),
                          "fitted": False, "fit": None, "scores": None}]
        self.job = 0
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.bind(path)
        self.sock.listen(4)
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def close(self):
        self.sock.close()

    def _serve(self):
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            threading.Thread(target=self._client, args=(conn,), daemon=True).start()

    def _client(self, conn):
        f = conn.makefile("rwb")
        for line in f:
            req = json.loads(line)
            self.requests.append((req["method"], req.get("params") or {}))
            try:
                res, notes = self._answer(req["method"], req.get("params") or {})
                out = [{"jsonrpc": "2.0", "id": req["id"], "result": res}] + notes
            except KeyError as e:
                out = [{"jsonrpc": "2.0", "id": req["id"], "error": {"code": rsdtest.NOT_FOUND, "message": str(e.args[0]),
                                                                     "data": {"name": "not_found"}}}]
            for o in out:
                f.write(json.dumps(o).encode() + b"\n")
            f.flush()
        conn.close()

    def _version(self, params):
        if params.get("name") != "m":
            raise KeyError('no model named "%s"' % params.get("name"))
        v = params.get("version") or len(self.versions)
        return self.versions[v - 1]

    def _new(self, parent, change, effects, fit=None, scores=None):
        v = {"version": len(self.versions) + 1, "parent": parent["version"], "change": change, "effects": effects,
             "fitted": fit is not None, "fit": fit, "scores": scores}
        self.versions.append(v)
        return dict(v, name="m", kind="physical", camera="D435")

    def _job(self, kind, result, error=None):
        self.job += 1
        state = {"job_id": self.job, "kind": kind, "state": "failed" if error else "done", "error": error,
                 "result": None if error else result}
        return {"job_id": self.job, "state": "queued"}, [{"jsonrpc": "2.0", "method": "job.state", "params": state}]

    def _answer(self, method, p):
        if method == "events.subscribe":
            return {"topics": p["topics"]}, []
        if method == "model.get":
            return dict(self._version(p), name="m", kind="physical", camera="D435"), []
        if method in ("model.add_effect", "model.remove_effect"):
            v = self._version({"name": p["name"]})
            eff = v["effects"] + [p["effect"]] if method == "model.add_effect" else \
                [e for e in v["effects"] if e != p["effect"]]
            return self._new(v, method[6:].replace("_", "-") + " " + p["effect"], eff), []
        if method == "model.fit":
            v = self._version(p)
            score = self.fits.pop(0)
            if score is None:
                return self._job("model_fit", None, "the fit failed: scene 2 is not processed")
            scenes, val = p.get("scenes", [1, 2, 3, 4]), p.get("val_scenes", [4])
            fit = {"train_scenes": [x for x in scenes if x not in val], "val_scenes": val, "gt": p.get("gt", "proxy"),
                   "max_pixels_per_scene": p.get("max_pixels", 40000)}
            scores = {"score": score, "score_dropout": 0.7 * score, "score_noise": 0.3 * score, "score_static": 0.01,
                      "crps_m": 0.02}
            nv = self._new(v, "fit", v["effects"], fit, scores)
            return self._job("model_fit", {"model": "m", "version": nv["version"], "from_version": v["version"],
                                           "params": [], "fit": fit, "scores": scores})
        if method == "model.diagnose":
            v = self._version(p)
            verdict = self.verdicts.pop(0)
            cand = {"effect": verdict or "grazing_dropout", "gain": 0.05 if verdict else 1e-5,
                    "gain_lo": 0.04 if verdict else -1e-5, "significant": bool(verdict),
                    "reason": None if verdict else "its lower bound is not above 0"}
            return self._job("model_diagnose", {"model": "m", "version": v["version"], "verdict": verdict,
                                                "candidates": [cand], "significance": "scripted"})
        raise KeyError("no method " + method)


class ModelImproveScripted(unittest.TestCase):
    """The paths a real daemon does not take on demand, against FakeRsdd."""

    def setUp(self):
        self.tmp = tempfile.mkdtemp(prefix="rsdit-improve-")
        self.sock = os.path.join(self.tmp, "rsd.sock")

    def tearDown(self):
        shutil.rmtree(self.tmp, ignore_errors=True)

    def fake(self, fits, verdicts):
        f = FakeRsdd(self.sock, fits, verdicts)
        self.addCleanup(f.close)
        return f

    def test_no_improvement_is_undone(self):
        f = self.fake([0.30, 0.10, 0.12, 0.1001], ["low_albedo_dropout", "range_limit"])
        r = rsdtest.rsdctl(["--json", "model", "improve", "m", "--scenes", "1,2,3,4", "--val-scenes", "4",
                            "--gt", "truth", "--max-pixels", "5000"], socket_path=self.sock)
        self.assertEqual(r.rc, 1, r)                    # documented: the verdict did not help
        j = r.json
        self.assertEqual(j["stopped"], "no_improvement", j)
        self.assertEqual(j["effects_added"], ["low_albedo_dropout"])
        self.assertEqual(j["removed_again"], "range_limit")
        self.assertEqual([x["score_after"] for x in j["rounds"]], [0.10, 0.12])
        self.assertEqual(j["rounds"][1]["score_before"], 0.10)
        self.assertFalse(j["rounds"][1]["kept"])
        self.assertIn("adding range_limit did not lower the held-out score: 0.1000 -> 0.1200", j["reason"])
        self.assertEqual((j["version"], j["score_last"]), (8, 0.1001), j)
        # v1 create, v2 fit, v3 add, v4 fit, v5 add, v6 fit, v7 remove, v8 fit
        self.assertEqual([v["change"] for v in f.versions],
                         ["create", "fit", "add-effect low_albedo_dropout", "fit", "add-effect range_limit", "fit",
                          "remove-effect range_limit", "fit"])
        self.assertEqual(f.versions[-1]["effects"], noiseloop.DEFAULT_EFFECTS + ["low_albedo_dropout"])
        # every refit: the version made just before, the first fit's scenes and held-out scenes, gt, pixels
        fits = [p for m, p in f.requests if m == "model.fit"]
        self.assertEqual(fits[0]["scenes"], [1, 2, 3, 4])
        self.assertEqual(fits[0]["val_scenes"], [4])
        for p, version in zip(fits[1:], (3, 5, 7)):
            self.assertEqual((p["version"], sorted(p["scenes"]), p["val_scenes"], p["gt"], p["max_pixels"]),
                             (version, [1, 2, 3, 4], [4], "truth", 5000), p)
        diags = [p for m, p in f.requests if m == "model.diagnose"]
        self.assertEqual([p["version"] for p in diags], [2, 4])

    def test_human_output_says_why(self):
        self.fake([0.30, 0.10, 0.12, 0.1001], ["low_albedo_dropout", "range_limit"])
        r = rsdtest.rsdctl(["--no-progress", "model", "improve", "m"], socket_path=self.sock)
        self.assertEqual(r.rc, 1, r)
        self.assertIn("adding range_limit did not lower the held-out score: 0.1000 -> 0.1200", r.stdout)
        self.assertRegex(r.stdout, r"(?m)^Summary: 2 rounds, 1 effect added \(low_albedo_dropout\); held-out score "
                                   r"0\.3000 -> 0\.1001 nats per pixel-frame \(-66\.6%\); stopped: no improvement")

    def test_max_rounds(self):
        self.fake([0.30, 0.10], ["low_albedo_dropout"])
        r = rsdtest.rsdctl(["--json", "model", "improve", "m", "--max-rounds", "1"], socket_path=self.sock)
        self.assertEqual((r.rc, r.json["stopped"], len(r.json["rounds"])), (0, "max_rounds", 1), r)

    def test_verdict_none(self):
        self.fake([0.30], [None])
        r = rsdtest.rsdctl(["model", "improve", "m"], socket_path=self.sock)
        self.assertEqual(r.rc, 0, r)
        self.assertIn("verdict: none: no candidate effect lowers the held-out score significantly (the best, "
                      "grazing_dropout", r.stdout)
        self.assertIn("its lower bound is not above 0", r.stdout)
        self.assertRegex(r.stdout, r"(?m)^Summary: 1 round, 0 effects added \(none\);.*stopped: none$")

    def test_failed_job(self):
        self.fake([0.30, None], ["low_albedo_dropout"])
        r = rsdtest.rsdctl(["--json", "model", "improve", "m"], socket_path=self.sock)
        self.assertEqual(r.rc, 1, r)
        self.assertEqual(r.json["stopped"], "failed", r)
        self.assertIn("scene 2 is not processed", r.json["error"])
        self.assertIn("fit job 3 failed: the fit failed: scene 2 is not processed", r.stderr)


if __name__ == "__main__":
    rsdtest.main(watchdog_s=float(os.environ.get("RSD_TEST_WATCHDOG_S", "170")))   # meson's timeout less 10 s
