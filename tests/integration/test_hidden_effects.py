#!/usr/bin/python3
"""Hidden effect, through live recordings, the loop run as a user runs it: the simulator's truth
is a base model plus one hidden effect; starting from the default model, diagnose -> add the
verdict -> refit until the verdict is none (noiseloop.improve). Asserted:
  - the first verdict names the hidden effect (for the alt truth's bundled grazing effect,
    grazing_dropout or incidence_angle);
  - the loop ends with "none" after at most 2 additions;
  - the held-out score never rises from one round to the next and falls by >= 20% overall;
  - the control (EFFECT "none") ends with "none" at once.
For the library's own truth (--truth library, the default: rsdd --sim-effects default,EFFECT with
visible parameters) the true model is also scored on the same held-out scenes, and the first
addition must close at least half the gap between the default and the true model. The alt
truth (--truth alt: rsdd --sim-truth alt, the simulator's independent forms) has no true model
in the library: that is the point.

Usage: test_hidden_effects.py [--truth library|alt] [--seed N] EFFECT|none
Prints one line HIDDEN-EFFECT-ROW {json} for the sweep table."""
import sys

sys.dont_write_bytecode = True
import json
import os

import noiseloop
import rsdtest

SCENES = 4
FRAMES = 30
EFFECT = None
TRUTH = "library"
SEED = 3
# Under ASan+UBSan (build-asan/) every effect runs the same C code with other parameters; the
# sweep of all effects runs in build/, and the sanitized build runs one effect per code path
# (a dropout effect, an edge effect, the control) of each truth. (It is 3x slower there.)
SANITIZED_SUBSET = {("library", "low_albedo_dropout"), ("library", "none"), ("alt", "edge_flying_pixels")}


class HiddenEffect(rsdtest.RsdTestCase):
    def test_loop(self):
        hidden = None if EFFECT == "none" else EFFECT
        if TRUTH == "alt":
            right = noiseloop.ALT_HIDDEN[hidden] if hidden else set()
            params = None
        else:
            right = {hidden} if hidden else set()
            params = noiseloop.HIDDEN[hidden] if hidden else None
        scenes = SCENES + (2 if TRUTH == "alt" else 0)
        d = self.start_daemon(fps=30, seed=SEED, extra_args=noiseloop.sim_args(hidden, params, TRUTH))
        ids = noiseloop.record_scenes(self, d, scenes, FRAMES)
        c = self.client(d, timeout=600)
        c.call("events.subscribe", {"topics": ["job"]})
        out = noiseloop.improve(self, c, ids, max_rounds=3)
        verdicts = [r["verdict"] for r in out["rounds"]]
        first = out["diagnoses"][0]
        ranked = [x["effect"] for x in first["candidates"]]
        row = {"effect": EFFECT, "truth": TRUTH, "seed": SEED, "verdicts": verdicts, "stopped": out["stopped"],
               "scores": out["scores"], "parts": out["parts"],
               "rank": min([ranked.index(e) + 1 for e in right if e in ranked], default=None),
               "first_candidates": noiseloop.top_candidates(first, 4),
               "last_candidates": noiseloop.top_candidates(out["diagnoses"][-1], 3),
               "first_params": [(p["name"], round(p["value"], 5), p["at_bound"]) for p in first["candidates"][0].get("params", [])
                                if p["name"].startswith(first["candidates"][0]["effect"] + ".")]}
        if TRUTH == "library" and hidden:
            truth = "m-truth"
            c.call("model.create", {"name": truth, "effects": noiseloop.DEFAULT_EFFECTS + [hidden],
                                    "params": params})
            cmp = noiseloop.run_job(self, c, "model.compare", {"name": truth, "scenes": out["val"], "samples": 8})
            row["true"] = cmp["scores"]["score"]
        print("HIDDEN-EFFECT-ROW " + json.dumps(row), flush=True)
        what = "%s truth, hidden %s: verdicts %s, stopped %s, scores %s; first diagnosis %s; last %s" % (
            TRUTH, EFFECT, verdicts, out["stopped"], ["%.4g" % s for s in out["scores"]],
            row["first_candidates"], row["last_candidates"])
        if hidden is None:
            self.assertEqual(verdicts, [], "control: nothing is hidden, yet the loop adds effects: " + what)
            self.assertEqual(out["stopped"], "none", what)
            return
        self.assertTrue(verdicts and verdicts[0] in right, "the first verdict is not %s: %s" % (sorted(right), what))
        self.assertEqual(out["stopped"], "none", "the loop does not end with none: " + what)
        self.assertLessEqual(len(verdicts), 2, "more than 2 additions: " + what)
        for a, b in zip(out["scores"], out["scores"][1:]):
            self.assertLess(b, a, "the held-out score rose: " + what)
        self.assertLessEqual(out["scores"][-1], 0.8 * out["scores"][0], "the score fell by less than 20%: " + what)
        if "true" in row:
            gap = out["scores"][0] - row["true"]
            self.assertGreater(gap, 0, "the true model does not score better than the default one: " + what)
            self.assertLessEqual(out["scores"][1], out["scores"][0] - 0.5 * gap,
                                 "adding %s closed less than half the gap to the true model (%.4g): %s"
                                 % (hidden, row["true"], what))


if __name__ == "__main__":
    args = sys.argv[1:]
    while args and args[0].startswith("--"):
        opt = args.pop(0)
        if opt == "--truth" and args:
            TRUTH = args.pop(0)
        elif opt == "--seed" and args:
            SEED = int(args.pop(0))
        else:
            args = []
            break
    known = noiseloop.ALT_HIDDEN if TRUTH == "alt" else noiseloop.HIDDEN
    if TRUTH not in ("library", "alt") or len(args) != 1 or (args[0] != "none" and args[0] not in known):
        print("usage: test_hidden_effects.py [--truth library|alt] [--seed N] EFFECT|none, EFFECT one of %s"
              % ", ".join(known), file=sys.stderr)
        sys.exit(2)
    EFFECT = args[0]
    sys.argv[1:] = []
    if os.environ.get("RSD_SANITIZED") == "1" and (TRUTH, EFFECT) not in SANITIZED_SUBSET:
        print("SKIP: %s truth %s runs in the unsanitized build; under the sanitizers only %s"
              % (TRUTH, EFFECT, ", ".join("%s/%s" % x for x in sorted(SANITIZED_SUBSET))), file=sys.stderr)
        sys.exit(rsdtest.SKIP_EXIT)
    rsdtest.main()
