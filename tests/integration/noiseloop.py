"""The noise-model loop, shared by the tests that run it: record scenes whose truth is a base
model plus a hidden effect, consolidate them, fit the default model, then diagnose, add the
named effect and refit until the verdict is none (improve()), and, for the library's own
truth, score the true model (the true effects at their true parameters) on the same held-out
scenes.

Two truths (rsdd --sim-truth): "library", sampled from the same effect library the fitter
uses (--sim-effects default,EFFECT with visible parameters), and "alt", the simulator's
independent implementations with other functional forms (daemon/device/sim_truth_alt.h),
where no candidate is exactly right and the base model is slightly wrong everywhere."""
import sys

sys.dont_write_bytecode = True

import rsdtest

DEFAULT_EFFECTS = ["axial_noise", "invalid_band", "occlusion_shadow", "random_dropout"]

# Hidden effects the simulator can produce, each with parameters that give the simulated
# rooms something visible to act on (the library defaults of some are mild by design).
# Left out, with the reason (the note and the test say so too):
#   subpixel_ripple, calibration_warp: static disparity biases; a median proxy GT absorbs
#       them (effects.md §5.1), so frame − GT cannot see them.
#   quantization: a constant disparity variance g²/12, indistinguishable from axial_noise.s.
#   projector_shadow: needs a projector baseline; the recorded features have none.
#   random_dropout, gaussian_noise: the naive baselines.
HIDDEN = {
    "low_albedo_dropout": {"low_albedo_dropout.i50": 0.08},
    "grazing_dropout": {"grazing_dropout.theta0": 1.15, "grazing_dropout.width": 0.06},
    "specular_dropout": {"specular_dropout.h50": 0.2, "specular_dropout.width": 0.05},
    "textureless_dropout": {"textureless_dropout.t0": 0.01, "textureless_dropout.w": 0.3},
    "range_limit": {"range_limit.z50": 3.5, "range_limit.wz": 0.4},
    "incidence_angle": {"incidence_angle.kx": 0.004},
    "edge_flying_pixels": {"edge_flying_pixels.s0": 3.0},
}



def params_arg(params):
    return ",".join("%s=%g" % kv for kv in sorted(params.items()))


def wait_job(c, job_id, timeout=600):
    msgs = c.collect_until(lambda m: m.get("method") == "job.state" and m["params"]["job_id"] == job_id
                           and m["params"]["state"] in ("done", "failed", "cancelled"), timeout)
    return msgs[-1]["params"]


def run_job(tc, c, method, params, timeout=600):
    res = c.call(method, params)
    job = wait_job(c, res["job_id"], timeout)
    tc.assertEqual(job["state"], "done", "%s %r ended %s: %s" % (method, params, job["state"], job.get("error")))
    return job["result"]


def record_scenes(tc, d, n, frames, label=""):
    """n processed scenes (the daemon runs --sim-scene-per-recording)."""
    ids = []
    for _ in range(n):
        sid, _, _, _ = tc.record(d, frames=frames, label=label)
        ids.append(sid)
    with d.client() as c:
        c.call("events.subscribe", {"topics": ["job"]})
        res = c.call("scene.process", {"all": True})
        job = wait_job(c, res["job_id"])
        tc.assertEqual(job["state"], "done", job)
    return ids


# Hidden effects of the alt truth (its own forms; names are the library ids they stand for),
# and the verdicts that count as right for each: the alt grazing effect bundles dropout with
# angle-dependent noise, which the library splits into grazing_dropout and incidence_angle.
ALT_HIDDEN = {
    "low_albedo_dropout": {"low_albedo_dropout"},
    "grazing_dropout": {"grazing_dropout", "incidence_angle"},
    "edge_flying_pixels": {"edge_flying_pixels"},
    "range_limit": {"range_limit"},
    "specular_dropout": {"specular_dropout"},
    "textureless_dropout": {"textureless_dropout"},
}


def sim_args(hidden=None, params=None, truth="library"):
    effects = "default" + ("," + hidden if hidden else "")
    args = ["--sim-scene-per-recording", "--sim-effects", effects]
    if truth == "alt":
        return args + ["--sim-truth", "alt"]
    if params:
        args += ["--sim-effect-params", params_arg(params)]
    return args


def loop(tc, c, scenes, hidden=None, params=None, name="m", max_pixels=8000, samples=8, gt=None):
    """Fits the default model on scenes, diagnoses, adds the verdict (if any), refits, and
    scores the true model on the same held-out scenes. Returns a dict."""
    gt = gt or "proxy"
    c.call("model.create", {"name": name})
    fit1 = run_job(tc, c, "model.fit", {"name": name, "scenes": scenes, "max_pixels": max_pixels,
                                        "samples": samples, "gt": gt})
    val = fit1["fit"]["val_scenes"]
    diag = run_job(tc, c, "model.diagnose", {"name": name, "max_pixels": max_pixels})
    ranked = [x["effect"] for x in diag["candidates"]]
    out = {"gt": gt, "verdict": diag["verdict"], "ranked": ranked, "diagnosis": diag, "val": val,
           "before": fit1["scores"]["score"], "rank": ranked.index(hidden) + 1 if hidden in ranked else None}
    if diag["verdict"]:
        c.call("model.add_effect", {"name": name, "effect": diag["verdict"]})
        fit2 = run_job(tc, c, "model.fit", {"name": name, "scenes": scenes, "val_scenes": val,
                                            "max_pixels": max_pixels, "samples": samples, "gt": gt})
        out["after"] = fit2["scores"]["score"]
        out["fit_after"] = fit2
    truth = name + "-truth"
    c.call("model.create", {"name": truth, "effects": DEFAULT_EFFECTS + ([hidden] if hidden else []),
                            "params": params or {}})
    cmp = run_job(tc, c, "model.compare", {"name": truth, "scenes": val, "samples": samples, "gt": gt})
    out["true"] = cmp["scores"]["score"]
    return out


def improve(tc, c, scenes, name="m", max_rounds=3, max_pixels=8000, samples=8, gt="proxy"):
    """The loop as a user runs it (rsdctl model improve does the same through rsdctl): fit the
    default model, then diagnose -> add the verdict -> refit on the same split until the
    verdict is none, a round does not lower the held-out score, or max_rounds. Returns
    {"rounds": [{"verdict", "gain", "gain_lo", "before", "after", "parts"}], "stopped",
    "scores": [score after the first fit, after each round], "first_fit", "diagnoses"}."""
    c.call("model.create", {"name": name})
    fit = run_job(tc, c, "model.fit", {"name": name, "scenes": scenes, "max_pixels": max_pixels,
                                       "samples": samples, "gt": gt})
    val = fit["fit"]["val_scenes"]
    out = {"rounds": [], "scores": [fit["scores"]["score"]], "first_fit": fit, "diagnoses": [], "val": val,
           "parts": [parts_of(fit["scores"])], "stopped": "max_rounds"}
    for _ in range(max_rounds):
        diag = run_job(tc, c, "model.diagnose", {"name": name, "max_pixels": max_pixels, "gt": gt})
        out["diagnoses"].append(diag)
        verdict = diag["verdict"]
        if not verdict:
            out["stopped"] = "none"
            break
        top = next(x for x in diag["candidates"] if x["effect"] == verdict)
        c.call("model.add_effect", {"name": name, "effect": verdict})
        fit = run_job(tc, c, "model.fit", {"name": name, "scenes": scenes, "val_scenes": val,
                                           "max_pixels": max_pixels, "samples": samples, "gt": gt})
        before, after = out["scores"][-1], fit["scores"]["score"]
        out["rounds"].append({"verdict": verdict, "gain": top.get("gain"), "gain_lo": top.get("gain_lo"),
                              "before": before, "after": after, "parts": parts_of(fit["scores"])})
        out["scores"].append(after)
        out["parts"].append(parts_of(fit["scores"]))
        if not after < before:
            out["stopped"] = "no_improvement"
            break
    return out


def parts_of(scores):
    return {k: scores.get(k) for k in ("score", "score_dropout", "score_noise", "score_static", "crps_m")}


def top_candidates(diag, n=3):
    return [(x["effect"], round(x.get("gain") or 0, 5), round(x.get("gain_lo") or 0, 5), x["significant"],
             x.get("reason")) for x in diag["candidates"][:n]]
