#!/usr/bin/python3
"""Online augmentation (augment.open, augment.next, augment.close) through the Python client
rsd: batches from the naive baselines and from a fitted physical model (shapes and dtypes,
masks, the clean depth equal to the scene's proxy GT, noise present and bounded, one stream
per seed), the errors, consumers that vanish mid-stream, ranks that never share a sample, the
PyTorch dataset over DataLoader workers, and the example training script end to end. The
torch parts skip without PyTorch."""
import sys

sys.dont_write_bytecode = True
import os
import json
import pickle
import signal
import socket
import subprocess
import time
import unittest

import noiseloop
import rsdtest
from rsdtest import INVALID_PARAMS, INVALID_STATE, NOT_FOUND, H, W

sys.path.insert(0, os.path.join(rsdtest.SOURCE_DIR, "scripts"))
import rsd  # noqa: E402

np = rsdtest.np
try:
    import torch
    import torch.utils.data
    import rsd.torch
    HAVE_TORCH = True
except Exception:   # not installed (or broken): the torch tests skip
    HAVE_TORCH = False
NO_TORCH = "PyTorch is not installed (python3-torch)"
EXAMPLE = os.path.join(rsdtest.SOURCE_DIR, "scripts", "examples", "train_denoiser.py")
FRAMES = 12
ARRAYS = [("depth", "<f4", 3), ("clean", "<f4", 3), ("color", "|u1", 4), ("valid", "|u1", 3)]


class Augment(rsdtest.RsdTestCase):
    def daemon(self):
        """A daemon with two processed scenes (self.ids)."""
        d = self.start_daemon(fps=30, extra_args=["--sim-scene-per-recording"])
        self.ids = noiseloop.record_scenes(self, d, 2, FRAMES)
        return d

    def fitted(self, d):
        """A subscribed connection and the fit of physical model "m" on the two scenes."""
        c = self.client(d)
        c.call("events.subscribe", {"topics": ["job"]})
        c.call("model.create", {"name": "m"})
        fit = noiseloop.run_job(self, c, "model.fit", {"name": "m", "scenes": self.ids, "max_pixels": 4000,
                                                       "samples": 4})
        return c, fit

    def rsd_client(self, d):
        c = rsd.Client(d.sock, timeout=rsdtest.T_RPC)
        self.addCleanup(c.close)
        return c

    def first(self, c, generator, **kw):
        """The first batch of a new stream (closed again)."""
        it = rsd.augment_batches(c, generator, max_batches=1, **kw)
        try:
            return next(it)
        finally:
            it.close()

    def batches(self, c, generator, n, **kw):
        return list(rsd.augment_batches(c, generator, max_batches=n, **kw))

    def read_responses(self, c, n):
        out = []
        while len(out) < n:
            msg = c.read_message()
            if not c.is_notification(msg):
                out.append(msg)
        return out

    def check_batch(self, b, batch, height, width, gts=None, gt_key="proxy_gt", ctx=""):
        """The documented shapes and dtypes, the masks, noise present and bounded; with gts
        (scene.gt arrays by scene id), clean and color equal to the sample's scene's."""
        depth, clean, color, valid = b["depth"], b["clean"], b["color"], b["valid"]
        for name, a, dt, shape in [("depth", depth, np.float32, (batch, height, width)),
                                   ("clean", clean, np.float32, (batch, height, width)),
                                   ("color", color, np.uint8, (batch, height, width, 3)),
                                   ("valid", valid, np.uint8, (batch, height, width))]:
            self.assertEqual((a.dtype, a.shape), (np.dtype(dt), shape), "%s %s" % (name, ctx))
        self.assertEqual(len(b["samples"]), batch, ctx)
        self.assertTrue(np.isfinite(depth).all() and np.isfinite(clean).all(), ctx)
        self.assertGreaterEqual(depth.min(), 0, ctx)
        self.assertTrue(np.isin(valid, [0, 1]).all(), ctx)
        np.testing.assert_array_equal(valid != 0, depth > 0, "valid == (depth > 0) " + ctx)
        self.assertFalse(depth[clean == 0].any(), "depth where clean is a hole " + ctx)
        self.assertTrue(((clean > 0) & (depth == 0)).any(), "no dropout in a whole batch " + ctx)
        for j, s in enumerate(b["samples"]):
            self.assertIn(s["scene"], self.ids, ctx)
            m = (valid[j] != 0) & (clean[j] > 0)
            self.assertTrue(m.any(), "sample %d has no valid pixel %s" % (j, ctx))
            err = np.abs(depth[j] - clean[j])[m]
            self.assertTrue((err > 0).any(), "sample %d has no noise %s" % (j, ctx))
            self.assertLess(float(np.median(err)), 0.5, "sample %d: median |depth - clean| %s" % (j, ctx))
            if gts is None:
                continue
            gt = gts[s["scene"]]
            if (height, width) == gt[gt_key].shape:
                np.testing.assert_array_equal(clean[j], gt[gt_key], "sample %d clean %s" % (j, ctx))
                np.testing.assert_array_equal(color[j], gt["color_median"], "sample %d color %s" % (j, ctx))
            else:   # resized nearest: every clean value is one of the scene's
                self.assertTrue(np.isin(clean[j], gt[gt_key]).all(), "sample %d clean %s" % (j, ctx))

    # -- (a) streams from the naive baselines and a fitted model; (d) ranks
    def test_streams(self):
        d = self.daemon()
        c, fit = self.fitted(d)
        rc = self.rsd_client(d)
        gts = {}
        for sid in self.ids:
            res, arrays = rc.call_arrays("scene.gt", id=sid)
            self.assertEqual(arrays["proxy_gt"].shape, (H, W))
            gts[sid] = arrays

        for gen, kind, version in [("naive", None, None), ("m", "physical", fit["version"])]:
            with self.subTest(generator=gen):
                res = c.call("augment.open", {"generator": gen, "batch": 4, "seed": 5})
                self.assertEqual((res["batch"], res["width"], res["height"]), (4, W, H))
                self.assertEqual(sorted(res["scenes"]), sorted(self.ids))
                self.assertEqual(res["generator"]["name"], gen)
                if kind:
                    self.assertEqual((res["generator"]["kind"], res["generator"]["version"]), (kind, version))
                self.assertEqual([(a["name"], a["dtype"], len(a["shape"])) for a in res["arrays"]], ARRAYS)
                self.assertEqual(c.call("augment.close", {"stream": res["stream"]}),
                                 {"stream": res["stream"], "batches": 0})

                b = self.first(rc, gen, batch=4, seed=5)
                self.assertEqual(b["index"], 0)
                self.assertEqual([s["index"] for s in b["samples"]], [0, 1, 2, 3])
                self.check_batch(b, 4, H, W, gts, ctx="(%s)" % gen)
                # one stream per seed
                again = self.first(rc, gen, batch=4, seed=5)
                self.assertEqual(again["samples"], b["samples"])
                for name, _, _ in ARRAYS:
                    np.testing.assert_array_equal(again[name], b[name], "seed 5 twice: %s (%s)" % (name, gen))
                other = self.first(rc, gen, batch=4, seed=6)
                self.assertFalse(np.array_equal(other["depth"], b["depth"]), "seeds 5 and 6 gave the same depth")
                # resized, and against the simulator's truth
                small = self.first(rc, gen, batch=3, seed=5, width=128, height=96)
                self.check_batch(small, 3, 96, 128, gts, ctx="(%s, 128x96)" % gen)
                truth = self.first(rc, gen, batch=2, gt="truth", scenes=[self.ids[1]])
                self.check_batch(truth, 2, H, W, gts, gt_key="truth", ctx="(%s, gt truth)" % gen)

        # later batches: numbered on, the samples' indices go on; the arrays are the receive
        # buffers themselves (writable views, no copy); the shared connection serves other
        # calls between batches, while the generator's read-ahead augment.next is outstanding
        bs = []
        for b in rsd.augment_batches(rc, "naive", batch=2, seed=9, width=64, height=48, max_batches=3):
            self.assertIn("version", rc.call("daemon.status"))
            bs.append(b)
        self.assertEqual([b["index"] for b in bs], [0, 1, 2])
        self.assertEqual([s["index"] for b in bs for s in b["samples"]], list(range(6)))
        for name, _, _ in ARRAYS:
            a = bs[0][name]
            self.assertTrue(a.flags.writeable and not a.flags.owndata and a.flags.c_contiguous, name)

        # (d) two consumers, rank 0 and 1 of world 2, on connections of their own: disjoint
        # samples, g = (batch index * batch + j) * world + rank, and sample g is the same
        # sample as in the whole stream (world 1) of that seed
        kw = dict(batch=4, seed=11, width=64, height=48)
        ranks = [self.batches(d.sock, "naive", 3, rank=r, world=2, **kw) for r in (0, 1)]
        got = {r: [s["index"] for b in ranks[r] for s in b["samples"]] for r in (0, 1)}
        for r in (0, 1):
            self.assertEqual(got[r], [(k * 4 + j) * 2 + r for k in range(3) for j in range(4)])
        self.assertFalse(set(got[0]) & set(got[1]))
        whole = self.batches(d.sock, "naive", 6, **kw)
        by_g = {s["index"]: (b, j) for b in whole for j, s in enumerate(b["samples"])}
        for r in (0, 1):
            for b in ranks[r]:
                for j, s in enumerate(b["samples"]):
                    wb, wj = by_g[s["index"]]
                    self.assertEqual(wb["samples"][wj]["scene"], s["scene"], s)
                    np.testing.assert_array_equal(wb["depth"][wj], b["depth"][j], "sample %r" % s)

    # -- (b) errors
    def test_errors(self):
        d = self.daemon()
        unprocessed = self.record(d, frames=5)[0]
        c = self.client(d)
        naive = {"generator": "naive"}
        self.assertCallFails(c, "augment.open", {"generator": "nope"}, NOT_FOUND)
        self.assertCallFails(c, "augment.open", {"generator": "nope@2"}, NOT_FOUND)
        self.assertCallFails(c, "augment.open", {}, INVALID_PARAMS, "generator")
        for bad, param in [({"batch": 0}, "batch"), ({"batch": 65}, "batch"), ({"batch": "8"}, "batch"),
                           ({"lookahead": 0}, "lookahead"), ({"lookahead": 17}, "lookahead"),
                           ({"width": 64}, None), ({"height": 48}, None), ({"width": 0, "height": 48}, "width"),
                           ({"gt": "median"}, "gt"), ({"world": 0}, "world"), ({"rank": 2, "world": 2}, "rank"),
                           ({"rank": -1}, "rank"), ({"scenes": "1"}, "scenes"), ({"bogus": 1}, "bogus"),
                           ({"batch": 64}, None)]:   # 64 x 424x240 x 13 bytes: above the 64 MiB a batch may have
            self.assertCallFails(c, "augment.open", dict(naive, **bad), INVALID_PARAMS, param)
        self.assertCallFails(c, "augment.open", dict(naive, scenes=[9999]), NOT_FOUND)
        self.assertCallFails(c, "augment.open", dict(naive, scenes=[unprocessed]), INVALID_STATE)
        self.assertCallFails(c, "augment.open", dict(naive, scenes=[self.ids[0], unprocessed]), INVALID_STATE)
        # the client raises them as RpcError, on the first next()
        rc = self.rsd_client(d)
        it = rsd.augment_batches(rc, "nope")
        with self.assertRaises(rsd.RpcError) as e:
            next(it)
        self.assertEqual((e.exception.code, e.exception.name), (NOT_FOUND, "not_found"))
        with self.assertRaises(rsd.RpcError) as e:
            next(rsd.augment_batches(d.sock, "naive", batch=0))
        self.assertEqual(e.exception.code, INVALID_PARAMS)

        self.assertCallFails(c, "augment.next", {}, INVALID_PARAMS, "stream")
        self.assertCallFails(c, "augment.next", {"stream": 9999}, NOT_FOUND)
        self.assertCallFails(c, "augment.close", {"stream": 9999}, NOT_FOUND)
        # closed, and another connection's
        s = c.call("augment.open", dict(naive, batch=2, width=64, height=48))["stream"]
        for _ in range(2):
            res, atts = c.call_with_attachments("augment.next", {"stream": s})
            self.assertEqual([m["name"] for m, _ in atts], [n for n, _, _ in ARRAYS])
        self.assertEqual(c.call("augment.close", {"stream": s}), {"stream": s, "batches": 2})
        self.assertCallFails(c, "augment.next", {"stream": s}, NOT_FOUND)
        self.assertCallFails(c, "augment.close", {"stream": s}, NOT_FOUND)
        other = self.client(d)
        s2 = other.call("augment.open", dict(naive, batch=2, width=64, height=48))["stream"]
        self.assertCallFails(c, "augment.next", {"stream": s2}, NOT_FOUND)
        self.assertCallFails(c, "augment.close", {"stream": s2}, NOT_FOUND)
        self.assertEqual(other.call_with_attachments("augment.next", {"stream": s2})[0]["index"], 0)
        # a generator that is closed early closes its stream, with its read-ahead request
        # outstanding; the shared connection goes on
        it = rsd.augment_batches(rc, "naive", batch=2, width=64, height=48)
        sid = next(it)["stream"]
        it.close()
        with self.assertRaises(rsd.RpcError) as e:
            rc.call("augment.next", stream=sid)
        self.assertEqual(e.exception.code, NOT_FOUND)
        self.assertIn("version", rc.call("daemon.status"))

        # a second augment.next while one is pending: sent together right after the open,
        # before the producer can have the first batch, then both answers read (matched by
        # id: rsdd answers the second before the first, which waits for its batch)
        outcomes = []
        for attempt in range(5):
            s = c.call("augment.open", dict(naive, batch=16, lookahead=1))["stream"]
            ids = [c.new_id(), c.new_id()]
            c.send_raw(b"".join(b'{"jsonrpc":"2.0","id":%d,"method":"augment.next","params":{"stream":%d}}\n'
                                % (i, s) for i in ids))
            by_id = {r.get("id"): r for r in self.read_responses(c, 2)}
            self.assertEqual(sorted(by_id), ids, by_id)
            r1, r2 = by_id[ids[0]], by_id[ids[1]]
            self.assertIn("result", r1, r1)
            self.assertEqual(r1["result"]["index"], 0)
            outcomes.append("error" in r2)
            if "error" in r2:
                self.assertRpcError(r2, INVALID_STATE, id=ids[1])
            else:
                self.assertEqual(r2["result"]["index"], 1)
            # the stream goes on
            self.assertEqual(c.call_with_attachments("augment.next", {"stream": s})[0]["index"],
                             1 if "error" in r2 else 2)
            c.call("augment.close", {"stream": s})
            if outcomes[-1]:
                break
        self.assertTrue(any(outcomes), "never -32005 for a second pending augment.next in %d tries" % len(outcomes))
        c.call("daemon.status")

    # -- (c) consumers that disconnect mid-stream
    # -- (e) offline augmentation: rsdctl augment run
    def read_png(self, path):
        """The pixels; 16-bit greyscale PNGs (IHDR bit depth 16, colour type 0) as uint16."""
        from PIL import Image
        with open(path, "rb") as f:
            head = f.read(26)
        with Image.open(path) as im:
            a = np.array(im)
        return a.astype(np.uint16) if head[24:26] == bytes([16, 0]) else a

    def test_offline(self):
        d = self.daemon()
        c, fit = self.fitted(d)
        rc = self.rsd_client(d)
        gts = {sid: rc.call_arrays("scene.gt", id=sid)[1] for sid in self.ids}
        out = os.path.join(d.dir, "aug")
        res = self.assertCtl(d.rsdctl("augment", "run", "--generator", "m", "--per-scene", 7, "--out", out,
                                      "--batch", 3, json_out=True))
        j = res.json
        self.assertEqual((j["total"], j["resumed_from"], j["files"], j["seed"]), (14, 0, "png", 1), res)
        self.assertEqual((j["generator"]["name"], j["generator"]["version"], j["generator"]["kind"]),
                         ("m", fit["version"], "physical"))
        with open(os.path.join(out, "manifest.json")) as f:
            man = json.load(f)
        self.assertTrue(man["complete"])
        self.assertEqual((man["format"], man["written"], man["per_scene"], man["scenes"]),
                         ("rsd-augment/1", 14, 7, self.ids))
        self.assertEqual(len(man["frames"]), 14)
        self.assertEqual([(f["scene"], f["frame"]) for f in man["frames"]],
                         [(s, k) for s in self.ids for k in range(7)])
        for sid in self.ids:
            sdir = os.path.join(out, "scene_%06d" % sid)
            with open(os.path.join(sdir, "camera.json")) as f:
                cam = json.load(f)
            self.assertEqual((cam["width"], cam["height"], cam["scene_id"], cam["synthetic"]), (W, H, sid, True))
            gt = gts[sid]["proxy_gt"]
            np.testing.assert_array_equal(np.load(os.path.join(sdir, "proxy_gt.npy")), np.where(gt > 0, gt, 0))
            scale = cam["depth_scale"]
            for fr in [f for f in man["frames"] if f["scene"] == sid]:
                depth = self.read_png(os.path.join(out, fr["depth"]))
                color = self.read_png(os.path.join(out, fr["color"]))
                self.assertEqual((depth.dtype, depth.shape), (np.dtype(np.uint16), (H, W)), fr)
                np.testing.assert_array_equal(color, gts[sid]["color_median"], fr["color"])
                self.assertFalse(depth[gt == 0].any(), "depth where the clean depth is a hole: %s" % fr["depth"])
                m = (depth > 0) & (gt > 0)
                self.assertTrue(((gt > 0) & (depth == 0)).any(), "no dropout in %s" % fr["depth"])
                err = np.abs(depth[m] * scale - gt[m])
                self.assertTrue((err > 0).any() and float(np.median(err)) < 0.5, fr["depth"])
        # the frames differ from each other (one seed per frame), and the same command again
        # is a complete run that leaves them alone
        a0 = self.read_png(os.path.join(out, man["frames"][0]["depth"]))
        a1 = self.read_png(os.path.join(out, man["frames"][1]["depth"]))
        self.assertFalse(np.array_equal(a0, a1))
        again = self.assertCtl(d.rsdctl("augment", "run", "--generator", "m", "--per-scene", 7, "--out", out))
        self.assertIn("complete run", again.stdout)
        # other settings into the same directory are refused; bad usage
        for args, rc_want, msg in [(["--generator", "m", "--per-scene", 8], 3, "--per-scene"),
                                   (["--generator", "m", "--per-scene", 7, "--seed", 2], 3, "--seed"),
                                   (["--generator", "naive", "--per-scene", 7], 3, "--generator"),
                                   (["--generator", "m", "--per-scene", 7, "--scenes", self.ids[0]], 3, "scenes")]:
            bad = d.rsdctl("augment", "run", "--out", out, *args)
            self.assertEqual(bad.rc, rc_want, bad)
            self.assertIn(msg, bad.stderr, bad)
        for args, rc_want, msg in [(["--per-scene", 2], 3, "--generator"), (["--generator", "m"], 3, "--per-scene"),
                                   (["--generator", "m", "--per-scene", 0], 3, "--per-scene"),
                                   (["--generator", "m", "--per-scene", 2, "--format", "jpg"], 3, "--format"),
                                   (["--generator", "nope", "--per-scene", 2], 1, "nope")]:
            bad = d.rsdctl("augment", "run", "--out", os.path.join(d.dir, "bad"), *args)
            self.assertEqual(bad.rc, rc_want, bad)
            self.assertIn(msg, bad.stderr, bad)
        self.assertFalse(os.path.exists(os.path.join(d.dir, "bad", "manifest.json")))

        # reproducible for a seed, whatever the batch size, and across an interruption: a run
        # stopped by Ctrl-C and run again writes byte for byte what an uninterrupted one does
        per = 300 if os.environ.get("RSD_SANITIZED") == "1" else 1500   # long enough to interrupt
        common = ["--generator", "m", "--per-scene", per, "--format", "npy", "--width", 32, "--height", 24,
                  "--seed", 4]
        whole = os.path.join(d.dir, "whole")
        self.assertCtl(d.rsdctl("augment", "run", "--out", whole, "--batch", 16, *common))
        part = os.path.join(d.dir, "part")
        proc = subprocess.Popen([rsdtest.RSDCTL, "--socket", d.sock, "augment", "run", "--out", part,
                                 "--batch", "1"] + [str(a) for a in common],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 60
        written = 0
        while time.monotonic() < deadline and proc.poll() is None and written < 20:
            try:
                with open(os.path.join(part, "manifest.json")) as f:
                    written = json.load(f)["written"]
            except (OSError, ValueError):
                pass
            time.sleep(0.01)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
        with open(os.path.join(part, "manifest.json")) as f:
            stopped = json.load(f)
        self.assertEqual(proc.returncode, -signal.SIGINT, err)
        self.assertIn("run the same command again", err)
        self.assertFalse(stopped["complete"])
        self.assertTrue(0 < stopped["written"] < 2 * per, stopped["written"])
        res = self.assertCtl(d.rsdctl("augment", "run", "--out", part, "--batch", 7, *common, json_out=True))
        self.assertEqual(res.json["resumed_from"], stopped["written"])
        names = sorted(os.path.relpath(os.path.join(r, f), whole) for r, _, fs in os.walk(whole) for f in fs)
        self.assertEqual(len(names), 2 * per * 2 + 2 * 3 + 1)
        for name in names:
            with open(os.path.join(whole, name), "rb") as f1, open(os.path.join(part, name), "rb") as f2:
                self.assertEqual(f1.read(), f2.read(), name)
        z = np.load(os.path.join(whole, "scene_%06d" % self.ids[0], "depth", "000042.npy"))
        self.assertEqual((z.dtype, z.shape), (np.dtype(np.float32), (24, 32)))

        # a scene directory imports as an export
        before = {s["id"] for s in c.call("scene.list")["scenes"]}
        self.assertCtl(d.rsdctl("scene", "import", os.path.join(out, "scene_%06d" % self.ids[1])))
        new = [s["id"] for s in c.call("scene.list")["scenes"] if s["id"] not in before]
        self.assertEqual(len(new), 1)
        scene = c.call("scene.get", {"id": new[0]})
        self.assertEqual((scene["frames_stored"], scene["width"], scene["height"]), (7, W, H))

    # -- (f) the shared-memory transport and its credits
    def test_shared_memory(self):
        d = self.daemon()
        rc = self.rsd_client(d)
        # the same batches as over the socket (copied: a slot's views last until the next batch)
        for kw in [{}, {"width": 128, "height": 96}]:
            shm = [{k: (v.copy() if k in rsd.AUGMENT_ARRAYS else v) for k, v in b.items()}
                   for b in rsd.augment_batches(d.sock, "naive", batch=3, seed=8, max_batches=7, lookahead=2,
                                                transport="shm", **kw)]
            sock = list(rsd.augment_batches(d.sock, "naive", batch=3, seed=8, max_batches=7, **kw))
            self.assertEqual(len(shm), 7)
            for a, b in zip(shm, sock):
                self.assertEqual(a["samples"], b["samples"])
                for name, _, _ in ARRAYS:
                    np.testing.assert_array_equal(a[name], b[name], "%s of batch %d %r" % (name, a["index"], kw))

        # by hand: four slots at lookahead 1; a consumer that holds them all gets nothing more
        # (the producer waits, the daemon serves on) until it gives one back
        opened = rc.call("augment.open", generator="naive", batch=2, lookahead=1, transport="shm", seed=2)
        stream, info = opened["stream"], opened["shm"]
        self.assertEqual(info["slots"], 4)
        self.assertGreaterEqual(info["slot_bytes"], 2 * H * W * 13 - 2 * H * W)
        self.assertEqual([(a["name"], a["offset"]) for a in opened["arrays"]],
                         [("depth", 0), ("clean", 2 * H * W * 4), ("color", 2 * H * W * 8),
                          ("valid", 2 * H * W * 11)])
        fd = rc.take_fd()
        self.addCleanup(os.close, fd)
        self.assertEqual(os.fstat(fd).st_size, info["bytes"])
        with self.assertRaises(OSError, msg="the memory must be sealed against shrinking"):
            os.ftruncate(fd, 0)
        slots = [rc.call("augment.next", stream=stream)["slot"] for _ in range(4)]
        self.assertEqual(sorted(slots), [0, 1, 2, 3])
        rid = rc.send_request("augment.next", {"stream": stream})
        with self.assertRaises(OSError):      # socket.timeout: no free slot, no batch
            rc.wait_response(rid, timeout=1.0)
        c = self.client(d)
        self.assertEqual(c.call("daemon.status")["camera"]["state"], "attached")
        self.assertEqual(rc.call("augment.release", stream=stream, release=[slots[1]]),
                         {"stream": stream, "released": 1})
        res, atts = rc.wait_response(rid)
        self.assertEqual((res["slot"], res["index"], atts), (slots[1], 4, []))
        # the batch in the slot is the stream's batch 4: the arrays match the socket's
        import mmap
        mm = mmap.mmap(fd, info["bytes"])
        view = np.frombuffer(mm, dtype="<f4", count=2 * H * W, offset=res["slot"] * info["slot_bytes"])
        ref = list(rsd.augment_batches(d.sock, "naive", batch=2, seed=2, max_batches=5))[4]
        np.testing.assert_array_equal(view.reshape(2, H, W), ref["depth"])
        del view
        mm.close()
        # release errors: a slot not held, twice, not a slot; a stream without shared memory
        def fails(method, params, code, param=None):
            with self.assertRaises(rsd.RpcError, msg="%s %r" % (method, params)) as e:
                rc.call(method, **params)
            self.assertEqual(e.exception.code, code, "%s %r: %s" % (method, params, e.exception))
            if param:
                self.assertIn(param, str(e.exception))
        for bad in [[slots[1], slots[1]], [9], [-1], ["0"], 0]:
            fails("augment.release", {"stream": stream, "release": bad}, INVALID_PARAMS, "release")
        fails("augment.release", {"stream": stream}, INVALID_PARAMS, "release")
        fails("augment.next", {"stream": stream, "release": [99]}, INVALID_PARAMS, "release")
        plain = rc.call("augment.open", generator="naive", batch=1)["stream"]
        fails("augment.release", {"stream": plain, "release": [0]}, INVALID_PARAMS, "release")
        fails("augment.release", {"stream": 999, "release": [0]}, NOT_FOUND)
        for bad, param in [({"transport": "tcp"}, "transport"),
                           ({"transport": "shm", "files": "png", "per_scene": 1}, "files")]:
            fails("augment.open", dict({"generator": "naive"}, **bad), INVALID_PARAMS, param)
        # next with release in one request
        rc.call("augment.release", stream=stream, release=[slots[0], slots[2], slots[3]])
        r2 = rc.call("augment.next", stream=stream, release=[res["slot"]])
        self.assertEqual(r2["index"], 5)

    # -- (g) the production case: a training script pulls batches while the daemon records
    # a scene and trains a VAE; the recording keeps every frame, the batches are right
    def test_augment_while_recording_and_training(self):
        d = self.daemon()
        c = self.client(d)
        c.call("events.subscribe", {"topics": ["job"]})
        job = c.call("train.start", {"kind": "vae", "scenes": self.ids, "size": 32, "epochs": 1000, "name": "bg",
                                     "config": {"enc": [4, 8, 8, 16, 16], "up": [16, 8, 8], "head": 4,
                                                "z_dim": 8}})["job_id"]
        c.collect_until(lambda m: m.get("method") == "job.progress" and m["params"]["job_id"] == job
                        and m["params"].get("batch", 0) >= 1, 120)
        rc = self.rsd_client(d)
        gts = {sid: rc.call_arrays("scene.gt", id=sid)[1] for sid in self.ids}
        result = {}

        def consume():
            n = 0
            for b in rsd.augment_batches(d.sock, "naive", batch=4, seed=11, transport="shm"):
                self.check_batch(b, 4, H, W, gts if n == 0 else None,
                                 ctx="(batch %d, during a recording)" % b["index"])
                n += 1
                if result.get("stop"):
                    break
            result["batches"] = n

        import threading
        t = threading.Thread(target=consume)
        t.start()
        try:
            sid, state, _, _ = self.record(d, frames=90, label="during")
        finally:
            result["stop"] = True
            t.join(60)
        self.assertFalse(t.is_alive())
        self.assertGreaterEqual(result.get("batches", 0), 2, "the consumer got too few batches: %r" % result)
        scene = c.call("scene.get", {"id": sid})
        self.assertEqual((scene["state"], scene["frames_stored"]), ("complete", 90), scene)
        if os.environ.get("RSD_SANITIZED") != "1":   # the sanitized recorder drops on a busy machine anyway
            self.assertEqual(scene["frames_dropped"], 0, scene)
        self.assertEqual(c.call("job.get", {"id": job})["state"], "running")
        c.call("job.cancel", {"id": job})

    # -- (h) the client's own clean RGB-D as the source; attachments on requests
    def test_images_from_the_client(self):
        d = self.start_daemon(fps=30)
        rc = self.rsd_client(d)
        h, w = 96, 128
        rng = np.random.default_rng(4)
        depth = np.full((3, h, w), 1.2, np.float32)
        depth[1] += np.linspace(0, 1.5, w, dtype=np.float32)     # a slanted wall
        depth[2, :, 40:80] = 0.7                                  # a box in front
        depth[:, :10, :] = 0                                      # holes stay holes
        color = rng.integers(0, 256, (3, h, w, 3), dtype=np.uint8)
        cam = {"camera": "D415", "fx": 110.0, "fy": 110.0, "cx": 64.0, "cy": 48.0, "baseline_m": 0.055}
        for transport in ("socket", "shm"):
            got = [{k: (v.copy() if k in rsd.AUGMENT_ARRAYS else v) for k, v in b.items()}
                   for b in rsd.augment_batches(rc, "naive", batch=5, seed=3, max_batches=3, images=(depth, color),
                                                camera=cam, transport=transport)]
            seen = set()
            for b in got:
                self.assertEqual(b["depth"].shape, (5, h, w))
                for j, smp in enumerate(b["samples"]):
                    i = smp["image"]
                    seen.add(i)
                    self.assertNotIn("scene", smp)
                    np.testing.assert_array_equal(b["clean"][j], depth[i], "clean of image %d" % i)
                    np.testing.assert_array_equal(b["color"][j], color[i], "color of image %d" % i)
                    self.assertFalse(b["depth"][j][depth[i] == 0].any(), "depth in a hole")
                    m = b["valid"][j] != 0
                    err = np.abs(b["depth"][j] - depth[i])[m]
                    self.assertTrue((err > 0).any() and float(np.median(err)) < 0.1, "noise of image %d" % i)
            self.assertEqual(seen, {0, 1, 2}, transport)
            if transport == "socket":
                first = got
            else:
                for a, b in zip(first, got):
                    np.testing.assert_array_equal(a["depth"], b["depth"])
        # without colour, and resized
        b = next(rsd.augment_batches(rc, "naive", batch=2, seed=3, images=(depth[:1], None), width=64, height=48))
        self.assertEqual((b["depth"].shape, int(b["color"].max())), ((2, 48, 64), 0))

        def fails(params, arrays, code, msg):
            with self.assertRaises(rsd.RpcError, msg=repr(params)) as e:
                rc.wait_response(rc.send_request("augment.open", dict({"generator": "naive"}, **params), arrays=arrays))
            self.assertEqual(e.exception.code, code, str(e.exception))
            self.assertIn(msg, str(e.exception))
        fails({"image": {}}, None, INVALID_PARAMS, "depth")
        fails({"image": {}}, {"depth": depth.astype(np.float64)}, INVALID_PARAMS, "<f4")
        fails({"image": {}}, {"depth": depth, "color": color[:2]}, INVALID_PARAMS, "color")
        fails({"image": {}}, {"depth": depth, "mask": color}, INVALID_PARAMS, "mask")
        fails({"image": {"camera": "D455"}}, {"depth": depth}, INVALID_PARAMS, "camera")
        fails({"image": {"baseline_m": -1}}, {"depth": depth}, INVALID_PARAMS, "baseline_m")
        fails({"image": {}, "label": "x"}, {"depth": depth}, INVALID_PARAMS, "instead of")
        fails({"image": 3}, {"depth": depth}, INVALID_PARAMS, "object")
        # attachments where a method takes none; the connection serves on
        with self.assertRaises(rsd.RpcError) as e:
            rc.wait_response(rc.send_request("daemon.status", {}, arrays={"depth": depth}))
        self.assertEqual(e.exception.code, INVALID_PARAMS)
        self.assertIn("takes no attachments", str(e.exception))
        self.assertEqual(rc.call("daemon.status")["camera"]["state"], "attached")
        # a malformed attachments list cannot be skipped: the answer says so, the connection closes
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.settimeout(10)
        s.connect(d.sock)
        s.sendall(b'{"jsonrpc":"2.0","id":7,"method":"augment.open","params":{"generator":"naive",'
                  b'"attachments":[{"name":"depth"}]}}\n')
        data = b""
        while True:
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
        s.close()
        resp = json.loads(data.splitlines()[0])
        self.assertEqual((resp["id"], resp["error"]["code"]), (7, -32600), resp)
        self.assertIn("attachments", resp["error"]["message"])
        c = self.client(d)
        self.assertEqual(c.call("daemon.status")["camera"]["state"], "attached")

    def test_consumers_that_vanish(self):
        d = self.daemon()
        status = self.client(d)
        extra = self.client(d)
        naive = {"generator": "naive", "batch": 8, "lookahead": 2}
        conns = []
        for i in range(8):
            k = rsdtest.RpcClient(d.sock)
            self.addCleanup(k.close)
            conns.append((k, k.call("augment.open", naive)["stream"]))
        self.assertCallFails(extra, "augment.open", naive, INVALID_STATE)   # at most 8

        def opens():
            resp = extra.request("augment.open", naive)
            if "error" in resp:
                self.assertRpcError(resp, INVALID_STATE)
                return None
            return resp["result"]["stream"]

        for i, (k, s) in enumerate(conns):
            way = i % 4
            if way == 1:      # with a request outstanding
                k.send_request("augment.next", {"stream": s})
            elif way == 2:    # inside an answer's attachments
                k.send_request("augment.next", {"stream": s})
                k.read_line()
                k.sock.recv(1000)
            elif way == 3:    # after a batch, with the next one asked for
                k.call_with_attachments("augment.next", {"stream": s})
                k.send_request("augment.next", {"stream": s})
            k.sock.shutdown(socket.SHUT_RDWR)
            k.close()
            self.assertIn("version", status.call("daemon.status"))
            # its stream is gone: a slot is free again
            s_new = rsdtest.poll_until(opens, what="a free stream after consumer %d disconnected" % i)
            extra.call("augment.close", {"stream": s_new})

        fresh = rsd.Client(d.sock, timeout=rsdtest.T_RPC)
        self.addCleanup(fresh.close)
        b = self.first(fresh, "naive", batch=2, width=64, height=48)
        self.check_batch(b, 2, 48, 64)
        self.assertIn("version", status.call("daemon.status"))

    # -- (e) the PyTorch dataset
    @unittest.skipUnless(HAVE_TORCH, NO_TORCH)
    def test_torch_dataset(self):
        d = self.daemon()
        ds = rsd.torch.AugmentDataset(d.sock, "naive", batch=4, width=64, height=48, seed=2, max_batches=3)
        ds = pickle.loads(pickle.dumps(ds))   # no connection before __iter__
        loader = torch.utils.data.DataLoader(ds, batch_size=4, num_workers=2)
        seen = []
        for item in loader:
            self.assertEqual((item["depth"].dtype, tuple(item["depth"].shape)), (torch.float32, (4, 1, 48, 64)))
            self.assertEqual((item["clean"].dtype, tuple(item["clean"].shape)), (torch.float32, (4, 1, 48, 64)))
            self.assertEqual((item["color"].dtype, tuple(item["color"].shape)), (torch.float32, (4, 3, 48, 64)))
            self.assertEqual((item["valid"].dtype, tuple(item["valid"].shape)), (torch.bool, (4, 1, 48, 64)))
            self.assertGreaterEqual(float(item["color"].min()), 0.0)
            self.assertLessEqual(float(item["color"].max()), 1.0)
            self.assertTrue(torch.equal(item["valid"], item["depth"] > 0))
            self.assertFalse(bool(item["depth"][item["clean"] == 0].any()))
            for sid in item["scene"].tolist():
                self.assertIn(sid, self.ids)
            seen.append(item["index"].tolist())
        flat = [g for b in seen for g in b]
        self.assertEqual(len(seen), 6)                      # 2 workers x 3 transfers of 4
        self.assertEqual(len(flat), len(set(flat)), seen)   # the workers never share a sample
        self.assertEqual(sorted(flat), list(range(24)))     # worker w: g = 2k + w
        for b in seen:
            self.assertEqual(len({g % 2 for g in b}), 1, seen)   # each batch from one worker
        # in the main process, as rank 1 of 2: the odd samples
        it = iter(rsd.torch.AugmentDataset(d.sock, "naive", batch=2, width=32, height=24, seed=2,
                                           rank=1, world=2))
        items = [next(it) for _ in range(5)]
        it.close()
        self.assertEqual([x["index"] for x in items], [1, 3, 5, 7, 9])

    # -- (f) the example training script
    @unittest.skipUnless(HAVE_TORCH, NO_TORCH)
    def test_example_script(self):
        d = self.daemon()
        env = dict(os.environ)
        env.pop("RSD_SOCKET", None)
        h = subprocess.run([sys.executable, EXAMPLE, "--help"], capture_output=True, text=True, timeout=60)
        self.assertEqual(h.returncode, 0, h.stderr)
        for word in ("--socket", "--generator", "--size", "--steps", "exit status"):
            self.assertIn(word, h.stdout)
        p = subprocess.run([sys.executable, EXAMPLE, "--socket", d.sock, "--steps", "30", "--size", "64x48",
                            "--log-every", "10"], capture_output=True, text=True, timeout=120, env=env)
        out = "exit %d\nstdout:\n%s\nstderr:\n%s" % (p.returncode, p.stdout, p.stderr)
        self.assertEqual(p.returncode, 0, out)
        self.assertEqual(len([l for l in p.stdout.splitlines() if l.startswith("step ")]), 3, out)
        self.assertIn("the network beats its noisy input", p.stdout, out)
        bad = subprocess.run([sys.executable, EXAMPLE, "--socket", d.sock, "--generator", "nope", "--steps", "1"],
                             capture_output=True, text=True, timeout=60, env=env)
        self.assertEqual(bad.returncode, 1, bad.stderr)
        self.assertIn("-32001", bad.stderr)


if __name__ == "__main__":
    rsdtest.main(watchdog_s=float(os.environ.get("RSD_TEST_WATCHDOG_S", "230")))   # meson's timeout less 10 s
