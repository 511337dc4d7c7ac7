#!/usr/bin/python3
"""The conditional VAE as a daemon job (issue 5): train.start and its errors, progress with
epochs and losses, a kill -9 mid-training and the job resuming from its checkpoint, the
trained model listed as kind vae, scored by model.compare like a physical model (scores,
tables, error maps), refused by fit/diagnose/add-effect, rsdctl train start; the loop keeps
answering and a recording made during training loses no frame."""
import sys

sys.dont_write_bytecode = True
import glob
import json
import os

import noiseloop
import rsdtest
from rsdtest import INVALID_PARAMS, INVALID_STATE

# A tiny network: the test is about the job, not the model's quality (tests/unit/test_vae.c
# and test_vae_torch.c check the network itself).
TINY = {"enc": [4, 8, 8, 16, 16], "up": [16, 8, 8], "head": 4, "z_dim": 8}
SIZE = 32


class VaeTrain(rsdtest.RsdTestCase):
    def daemon(self, **kw):
        return self.start_daemon(fps=30, extra_args=["--sim-scene-per-recording"], **kw)

    def progress_until(self, c, job, pred, timeout=300):
        msgs = c.collect_until(lambda m: m.get("method") == "job.progress" and m["params"]["job_id"] == job
                               and pred(m["params"]) or (m.get("method") == "job.state" and m["params"]["job_id"] == job
                                                         and m["params"]["state"] in ("done", "failed", "cancelled")),
                               timeout)
        last = msgs[-1]
        self.assertEqual(last["method"], "job.progress", "the job ended first: %r" % (last["params"],))
        return [m["params"] for m in msgs if m.get("method") == "job.progress"]

    def test_train_kill_resume_compare(self):
        d = self.daemon()
        ids = noiseloop.record_scenes(self, d, 3, 20, label="vae")
        c = self.client(d)
        c.call("events.subscribe", {"topics": ["job"]})

        base = {"kind": "vae", "label": "vae", "size": SIZE, "config": TINY}
        for bad, param in [({}, "kind"), ({"kind": "gan"}, None), (dict(base, size=48), None),
                           (dict(base, config={"enc": [0, 1, 1, 1, 1]}), None),
                           (dict(base, config={"nope": 1}), None), (dict(base, config=[1]), None),
                           (dict(base, name="-x"), None), (dict(base, epochs=0), "epochs"),
                           (dict(base, scenes=[1], label="vae"), None), (dict(base, gt="best"), None),
                           (dict(base, unknown=1), None)]:
            self.assertCallFails(c, "train.start", bad, INVALID_PARAMS, param)

        epochs = 8
        job = c.call("train.start", dict(base, name="v", epochs=epochs, batch=8, seed=3))["job_id"]
        # progress: epoch, batch, losses and an ETA while it trains; checkpoints per epoch
        seen = self.progress_until(c, job, lambda p: p.get("checkpoint") and p["epoch"] >= 2)
        batch_msgs = [p for p in seen if "batch" in p and "eta_s" in p]
        self.assertTrue(batch_msgs, seen[-5:])
        for p in batch_msgs:
            self.assertGreaterEqual(p["train_loss"], 0)
            self.assertLessEqual(p["batch"], p["batches"])
            self.assertEqual(p["epochs"], epochs)
        self.assertRegex(seen[-1]["stage"], r"epoch \d+/%d done: loss [0-9.]+, val [0-9.]+" % epochs)
        self.assertGreaterEqual(seen[-1]["val_loss"], 0)
        # the loop keeps answering while the worker trains
        self.assertEqual(c.call("job.get", {"id": job})["state"], "running")
        ckpt = glob.glob(os.path.join(os.path.dirname(d.db), "vae-checkpoints", "job-%d.ckpt" % job))
        self.assertEqual(len(ckpt), 1, os.listdir(os.path.dirname(d.db)))
        c.close()

        d.kill()        # mid-training, after at least two checkpoints
        d.start()
        c = self.client(d)
        c.call("events.subscribe", {"topics": ["job"]})
        self.assertIn(c.call("job.get", {"id": job})["state"], ("queued", "running", "done"))
        end = noiseloop.wait_job(c, job, timeout=600)
        self.assertEqual(end["state"], "done", end)
        res = end["result"]
        fit = res["fit"]
        self.assertEqual((res["model"], res["kind"], res["version"]), ("v", "vae", 1))
        self.assertGreaterEqual(fit["resumed_from_epoch"], 2, fit)
        self.assertLess(fit["resumed_from_epoch"], epochs)
        self.assertEqual(fit["epochs"], epochs)
        self.assertEqual(fit["stopped"], "max_epochs")
        self.assertEqual(fit["train_frames"] + fit["val_frames"], 60)
        self.assertEqual(sorted(fit["train_scenes"] + fit["val_scenes"]), sorted(ids))
        self.assertEqual(fit["config"]["size"], SIZE)
        self.assertEqual(fit["config"]["enc"], TINY["enc"])
        self.assertFalse(os.path.exists(ckpt[0]), "the checkpoint is removed once the model is stored")

        # the losses fell over the run (the history spans both processes)
        m = c.call("model.get", {"name": "v"})
        self.assertEqual((m["kind"], m["version"], m["change"], m["fitted"]), ("vae", 1, "train", True))
        hist = m["fit"]["history"]
        self.assertEqual([h["epoch"] for h in hist], list(range(1, epochs + 1)))
        self.assertLess(hist[-1]["train"]["total"], hist[0]["train"]["total"], hist)
        self.assertLess(min(h["val"]["total"] for h in hist[1:]), hist[0]["val"]["total"], hist)
        self.assertEqual(fit["best_val_loss"], min(h["val"]["total"] for h in hist))
        # held-out scores were computed at the end, as for a physical fit
        s = res["scores"]
        self.assertGreater(s["score"], 0)
        self.assertTrue(0 <= s["pred_dropout"] <= 1, s)
        self.assertEqual(m["scores"]["score"], s["score"])

        models = {e["name"]: e for e in c.call("model.list", {})["models"]}
        self.assertEqual(models["v"]["kind"], "vae")
        self.assertEqual(models["v"]["score"], s["score"])

        # compare scores it like any generator: the same metrics, strata and error maps
        cmp = noiseloop.run_job(self, c, "model.compare", {"name": "v", "scenes": ids, "samples": 8})
        self.assertEqual(len(cmp["per_scene"]), 3)
        self.assertEqual(len(cmp["maps"]), 6)
        for key in ("score", "logloss", "brier", "ece", "nll", "z_std", "obs_dropout", "pred_dropout"):
            self.assertIn(key, cmp["scores"])
        full = c.call_with_attachments("model.result", {"name": "v", "kind": "comparison", "maps": True})
        self.assertEqual(full[0]["version"], 1)
        self.assertTrue(full[0]["result"]["tables"], "stratified tables")
        self.assertEqual(len(full[1]), 6)
        for meta, data in full[1]:
            self.assertEqual(data[:8], b"\x89PNG\r\n\x1a\n")
        # a physical model and the VAE, side by side on the same scenes
        c.call("model.create", {"name": "p"})
        noiseloop.run_job(self, c, "model.fit", {"name": "p", "scenes": ids, "max_pixels": 4000, "samples": 8})
        pc = noiseloop.run_job(self, c, "model.compare", {"name": "p", "scenes": ids, "samples": 8})
        self.assertEqual(set(pc["scores"]), set(cmp["scores"]))

        # what a VAE is not
        self.assertCallFails(c, "model.fit", {"name": "v"}, INVALID_STATE)
        self.assertCallFails(c, "model.diagnose", {"name": "v"}, INVALID_STATE)
        self.assertCallFails(c, "model.add_effect", {"name": "v", "effect": "range_limit"}, INVALID_STATE)
        self.assertCallFails(c, "train.start", dict(base, name="v"), INVALID_STATE)

        # the weights leave as a safetensors file, in chunks (as a full-size model needs)
        w1 = c.call_with_attachments("model.weights", {"name": "v", "max_bytes": 1000})
        self.assertEqual((w1[0]["offset"], w1[0]["bytes"], w1[0]["format"]), (0, 1000, "safetensors"))
        self.assertEqual(len(w1[1][0][1]), 1000)
        total = w1[0]["total_bytes"]
        self.assertGreater(total, 1000)
        self.assertCallFails(c, "model.weights", {"name": "p"}, INVALID_STATE)
        path = os.path.join(d.dir, "v.safetensors")
        self.assertCtl(d.rsdctl("model", "export", "v", path))
        with open(path, "rb") as f:
            blob = f.read()
        self.assertEqual(len(blob), total)
        self.assertEqual(blob[:1000], w1[1][0][1])
        n = int.from_bytes(blob[:8], "little")
        header = json.loads(blob[8:8 + n])
        meta = header.pop("__metadata__")
        self.assertEqual(meta["format"], "rsd-vae/1")
        self.assertEqual(json.loads(meta["config"])["enc"], TINY["enc"])
        for name in ("enc.0.conv.weight", "enc_mu.weight", "enc_logvar.bias", "zup.bn.running_var",
                     "cond.4.bn.weight", "up.2.conv.weight", "res.1.conv.bias", "drop.0.bn.num_batches_tracked"):
            self.assertIn(name, header)
        self.assertEqual(header["enc.0.conv.weight"]["shape"], [TINY["enc"][0], 2, 8, 8])
        self.assertEqual(header["up.0.conv.weight"]["shape"], [2 * TINY["enc"][4], TINY["up"][0], 8, 8])
        self.assertFalse(any(k.startswith("adam.") for k in header), "an export has no optimizer state")
        self.assertEqual(max(t["data_offsets"][1] for t in header.values()), total - 8 - n)
        try:        # with Debian's python3-torch (scripts/bench/vae installs it): a strict load
            sys.path.insert(0, os.path.join(rsdtest.SOURCE_DIR, "scripts", "torch"))
            import rsd_vae
        except ImportError:
            rsd_vae = None
        if rsd_vae:
            m_t, meta_t = rsd_vae.load_model(path)
            self.assertEqual(meta_t["format"], "rsd-vae/1")
        out = d.rsdctl("model", "export", "p", path + ".p")
        self.assertEqual(out.rc, 1, out)
        self.assertFalse(os.path.exists(path + ".p") or os.path.exists(path + ".p.tmp"))

        out = d.rsdctl("model", "list")
        self.assertCtl(out)
        self.assertRegex(out.stdout, r"(?m)^v\s+vae\s+D435")
        out = d.rsdctl("model", "show", "v")
        self.assertCtl(out)
        self.assertIn("vae (a learned generator)", out.stdout)
        report = os.path.join(d.dir, "v.html")
        self.assertCtl(d.rsdctl("model", "report", "v", report))
        with open(report, encoding="utf-8") as f:
            html = f.read()
        self.assertIn("data:image/png;base64,", html)   # its error maps
        self.assertIn("<dt>Kind</dt><dd>vae <span", html)
        c.call("model.delete", {"name": "v"})
        self.assertEqual(rsdtest.db_query(d.db, "SELECT count(*) AS n FROM vae_weights"), [{"n": 0}])

    def test_clean_stop_resumes(self):
        """SIGTERM mid-training: the job goes back to the queue with its checkpoint and the next
        rsdd runs it on from there; a cancel then removes the checkpoint."""
        d = self.daemon()
        noiseloop.record_scenes(self, d, 2, 12, label="s")
        c = self.client(d)
        c.call("events.subscribe", {"topics": ["job"]})
        job = c.call("train.start", {"kind": "vae", "label": "s", "size": SIZE, "config": TINY, "epochs": 100000,
                                     "batch": 4, "name": "s1"})["job_id"]
        self.progress_until(c, job, lambda p: p.get("checkpoint") and p["epoch"] >= 1)
        c.close()
        d.stop()
        rows = rsdtest.db_query(d.db, "SELECT state, stage FROM jobs WHERE id = ?", (job,))
        self.assertEqual(rows[0]["state"], "queued", rows)
        self.assertRegex(rows[0]["stage"], "resumes from its checkpoint")
        d.start()
        c = self.client(d)
        c.call("events.subscribe", {"topics": ["job"]})
        seen = self.progress_until(c, job, lambda p: p.get("checkpoint"))
        self.assertGreaterEqual(seen[-1]["epoch"], 2, "the epochs go on from the checkpoint")
        self.assertIn("resuming from the checkpoint of epoch", d.log())
        c.call("job.cancel", {"id": job})
        self.assertEqual(noiseloop.wait_job(c, job)["state"], "cancelled")
        self.assertEqual(glob.glob(os.path.join(os.path.dirname(d.db), "vae-checkpoints", "*")), [])

    def test_rsdctl_train_and_recording_during_training(self):
        d = self.daemon()
        noiseloop.record_scenes(self, d, 2, 20, label="r")
        c = self.client(d)
        c.call("events.subscribe", {"topics": ["job"]})
        out = d.rsdctl("train", "start", "--label", "r")
        self.assertEqual(out.rc, 3, out)   # usage
        self.assertIn("--kind", out.stderr)
        out = d.rsdctl("train", "start", "--kind", "vae", "--size", "40")
        self.assertEqual(out.rc, 3, out)   # usage
        out = d.rsdctl("train", "start", "--kind", "vae", "--config", "{nope")
        self.assertEqual(out.rc, 3, out)   # usage

        # a long job; a recording made meanwhile keeps every frame (training waits)
        job = c.call("train.start", {"kind": "vae", "label": "r", "size": SIZE, "config": TINY, "epochs": 1000,
                                     "name": "long"})["job_id"]
        self.progress_until(c, job, lambda p: p.get("batch", 0) >= 1)
        sid, state, _, _ = self.record(d, frames=30, label="during")
        scene = c.call("scene.get", {"id": sid})
        self.assertEqual(scene["state"], "complete")
        self.assertEqual(scene["frames_stored"], 30, scene)
        # the mechanism: the job said it paused for the recording (it waits between batches)
        stages = [m["params"]["stage"] for m in c.collect_until(
            lambda m: m.get("method") == "job.progress" and m["params"]["job_id"] == job
            and "paused" in m["params"]["stage"], 10) if m.get("method") == "job.progress"]
        self.assertIn("paused while a recording runs", stages)
        # and its log says so
        self.assertIn("paused while a recording runs",
                      [l["message"] for l in c.call("job.log", {"id": job})["lines"]])
        # the outcome; under the sanitizers the recorder alone is several times slower and
        # drops frames whenever the machine is busy, training or not (no other test asks 0 there)
        if os.environ.get("RSD_SANITIZED") != "1":
            self.assertEqual(scene["frames_dropped"], 0, scene)
        self.assertIn(c.call("job.get", {"id": job})["state"], ("running",))
        # the scheduler: a second training waits for the first (one at a time by default),
        # while consolidation runs next to it on the other worker
        job2 = c.call("train.start", {"kind": "vae", "label": "r", "size": SIZE, "config": TINY, "epochs": 1,
                                      "name": "second"})["job_id"]
        proc = c.call("scene.process", {"id": sid})["job_id"]
        end = noiseloop.wait_job(c, proc)
        self.assertEqual(end["state"], "done", end)
        self.assertEqual(c.call("job.get", {"id": job})["state"], "running")
        self.assertEqual(c.call("job.get", {"id": job2})["state"], "queued")
        self.assertCtl(d.rsdctl("job", "cancel", str(job2)))
        self.assertCtl(d.rsdctl("job", "cancel", str(job)))
        end = noiseloop.wait_job(c, job)
        self.assertEqual(end["state"], "cancelled", end)
        self.assertEqual(glob.glob(os.path.join(os.path.dirname(d.db), "vae-checkpoints", "*")), [])
        self.assertCallFails(c, "model.get", {"name": "long"}, rsdtest.NOT_FOUND)

        out = d.rsdctl("train", "start", "--kind", "vae", "--label", "r", "--size", str(SIZE), "--epochs", "2",
                       "--config", json.dumps(TINY), "--name", "w", "--no-progress", "--samples", "4")
        self.assertCtl(out)
        self.assertRegex(out.stdout, r"Model w \(kind vae, D435\) version 1")
        self.assertIn("Held-out scores", out.stdout)
        out = d.rsdctl("--json", "model", "show", "w")
        self.assertCtl(out)
        self.assertEqual(json.loads(out.stdout)["kind"], "vae")
        out = d.rsdctl("job", "list")
        self.assertCtl(out)
        self.assertIn("vae_train", out.stdout)


if __name__ == "__main__":
    rsdtest.main(watchdog_s=float(os.environ.get("RSD_TEST_WATCHDOG_S", "390")))   # meson's timeout less 10 s
