#!/usr/bin/python3
"""Hidden effect, through live recordings: the simulator's truth is the default model plus
one effect (rsdd --sim-effects default,EFFECT with visible parameters); starting from the
default model, `model diagnose` must name EFFECT first and significantly, and after adding it
and refitting, the held-out score must fall by at least half of the gap between the starting
model and the true model (the true effects at their true parameters), on the same held-out
scenes. With the argument "none" it is the control: truth = the default model, and the
verdict must be null.

Usage: test_hidden_effects.py EFFECT|none   (meson runs one test per effect)
Prints one line of the hidden-effect table: effect, rank, score before, after, true."""
import sys

sys.dont_write_bytecode = True
import json
import os

import noiseloop
import rsdtest

SCENES = 4
FRAMES = 30
EFFECT = None
# Under ASan+UBSan (build-asan/) every effect runs the same C code with other parameters; the
# sweep of all effects runs in build/, and the sanitized build runs one effect per code path:
# a proxy-GT loop, the truth-GT loop and the control. (It is 3x slower there; the whole sweep
# would add ~5 minutes to the suite.)
SANITIZED_SUBSET = {"low_albedo_dropout", "edge_flying_pixels", "none"}


class HiddenEffect(rsdtest.RsdTestCase):
    def test_loop(self):
        hidden = None if EFFECT == "none" else EFFECT
        params = noiseloop.HIDDEN[hidden] if hidden else None
        d = self.start_daemon(fps=30, seed=3, extra_args=noiseloop.sim_args(hidden, params))
        ids = noiseloop.record_scenes(self, d, SCENES, FRAMES)
        c = self.client(d, timeout=600)
        c.call("events.subscribe", {"topics": ["job"]})
        out = noiseloop.loop(self, c, ids, hidden, params)
        diag = out["diagnosis"]
        table = [(x["effect"], round(x.get("gain") or 0, 5), round(x.get("gain_lo") or 0, 5), x["significant"])
                 for x in diag["candidates"]]
        row = {"effect": EFFECT, "gt": out["gt"], "rank": out["rank"], "verdict": out["verdict"], "before": out["before"],
               "after": out.get("after"), "true": out["true"], "candidates": table}
        print("HIDDEN-EFFECT-ROW " + json.dumps(row), flush=True)
        if hidden is None:
            self.assertIsNone(out["verdict"], "control: no effect is hidden, yet the diagnosis names %s; "
                              "candidates %s" % (out["verdict"], table))
            return
        self.assertEqual(out["rank"], 1, "diagnose ranks %s at %s; candidates %s" % (hidden, out["rank"], table))
        self.assertEqual(out["verdict"], hidden, "no significant verdict; candidates %s" % table)
        gap = out["before"] - out["true"]
        self.assertGreater(gap, 0, "the true model does not score better than the default one: %r" % row)
        self.assertLessEqual(out["after"], out["before"] - 0.5 * gap,
                             "adding %s closed less than half the gap: before %.6g, after %.6g, true %.6g"
                             % (hidden, out["before"], out["after"], out["true"]))


if __name__ == "__main__":
    if len(sys.argv) < 2 or (sys.argv[1] != "none" and sys.argv[1] not in noiseloop.HIDDEN):
        print("usage: test_hidden_effects.py EFFECT|none, EFFECT one of %s" % ", ".join(noiseloop.HIDDEN),
              file=sys.stderr)
        sys.exit(2)
    EFFECT = sys.argv.pop(1)
    if os.environ.get("RSD_SANITIZED") == "1" and EFFECT not in SANITIZED_SUBSET:
        print("SKIP: %s runs in the unsanitized build; under the sanitizers only %s"
              % (EFFECT, ", ".join(sorted(SANITIZED_SUBSET))), file=sys.stderr)
        sys.exit(rsdtest.SKIP_EXIT)
    rsdtest.main()
