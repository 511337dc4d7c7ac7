#!/usr/bin/python3
"""The PyTorch peer of tests/bench/bench_vae.c: the same network (scripts/torch/rsd_vae.py at
the default widths for size S), batch, threads (torch.set_num_threads, one inter-op thread),
Adam, float32; training samples/s after warm-up, generation frames/s in eval mode under
no_grad at batch 1 and B, the process peak RSS. One JSON line with --json, as bench_vae's.

Usage: bench_vae.py [--size S] [--batch B] [--threads T] [--steps N] [--gen N] [--warmup N] [--json]"""
import sys

sys.dont_write_bytecode = True
import argparse
import json
import os
import resource
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import rsd_vae as R  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--batch", type=int, default=20)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--gen", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--variant", default="calibrated", choices=("calibrated", "thesis"))
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:
        pass
    torch.manual_seed(1)
    cfg = R.default_config(a.size, a.variant)
    m = R.RsdVae(cfg).init_dcgan()
    opt = m.optimizer()
    s, b, zd = a.size, a.batch, cfg["z_dim"]
    cond = torch.rand(b, 4, s, s) * 2 - 1
    target = torch.rand(b, 2, s, s) * 2 - 1

    t0 = time.perf_counter()
    for _ in range(a.warmup):
        L = m.train_step(opt, cond, target, torch.randn(b, zd))
    t_warm = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(a.steps):
        L = m.train_step(opt, cond, target, torch.randn(b, zd))
    t_train = time.perf_counter() - t0

    t_gen = []
    for n in (1, b):
        m.generate(cond[:n], torch.randn(n, zd))      # warm
        t0 = time.perf_counter()
        for _ in range(a.gen):
            m.generate(cond[:n], torch.randn(n, zd))
        t_gen.append(time.perf_counter() - t0)

    r = {
        "impl": "torch", "torch": torch.__version__, "mkldnn": torch.backends.mkldnn.is_available(), "size": s, "batch": b, "threads": torch.get_num_threads(),
        "steps": a.steps, "warmup": a.warmup, "gen": a.gen,
        "openblas_coretype": os.environ.get("OPENBLAS_CORETYPE") or "(unset)",
        "params": sum(p.numel() for p in m.parameters()),
        "train_samples_per_s": a.steps * b / t_train, "step_s": t_train / a.steps, "warmup_s": t_warm,
        "loss": L["total"], "gen1_frames_per_s": a.gen / t_gen[0], "genb_frames_per_s": a.gen * b / t_gen[1],
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    }
    if a.json:
        print(json.dumps(r))
    else:
        print("== PyTorch %s VAE, size %d, batch %d, %d threads, %d parameters" % (r["torch"], s, b, r["threads"],
                                                                             r["params"]))
        print("train: %.2f samples/s (%.3f s per step), loss %.4g" % (r["train_samples_per_s"], r["step_s"],
                                                                     r["loss"]))
        print("generate: %.2f frames/s at batch 1, %.2f at batch %d" % (r["gen1_frames_per_s"],
                                                                        r["genb_frames_per_s"], b))
        print("process peak RSS %.1f MB" % r["peak_rss_mb"])


if __name__ == "__main__":
    main()
