#!/usr/bin/python3
"""rsdctl and background jobs: scene process / show / render / export / import, job verbs.

One daemon with a scripted motion disturbance (--sim-disturb motion@20+5) records a 60-frame
scene with `rsdctl scene record` and processes it with `rsdctl scene process` (class
fixture); the tests check what rsdctl prints and writes, and that the consolidation
rejected exactly the disturbed frames. Imports: the scene's own export, the RealSense .bag
sample ($RSD_BAG, default <RSD_SOURCE_DIR>/tests/data/realsense/...), and a directory
whose depth PNG is 8-bit (must fail, naming the file)."""
import sys

sys.dont_write_bytecode = True
import array
import ast
import io
import json
import os
import shutil
import signal
import struct
import subprocess
import threading
import time
import unittest
import zlib

import rsdtest
from rsdtest import W, H, Daemon, RsdTestCase, png_header, PNG_SIG

FRAMES = 60
DISTURB = "motion@20+5"
DISTURBED = set(range(20, 25))
LABEL = "it-jobs"
BAG_NAME = "single_depth_color_640x480.bag"
# the real D435 sample travels with the tests (tests/data/realsense, Apache-2.0)
BAG = os.environ.get("RSD_BAG") or os.path.join(rsdtest.SOURCE_DIR, "tests", "data", "realsense", BAG_NAME)
FINISHED = ("done", "failed", "cancelled")


def load_npy(path):
    """(dtype string, shape, flat values) of a .npy file; numpy when available, else a
    minimal reader of version 1.x/2.x files of little-endian f4/u2/u1."""
    if rsdtest.np is not None:
        a = rsdtest.np.load(path)
        return a.dtype.str, a.shape, a
    with open(path, "rb") as f:
        data = f.read()
    if data[:6] != b"\x93NUMPY":
        raise AssertionError("%s: not a .npy file (starts with %r)" % (path, data[:6]))
    major = data[6]
    if major == 1:
        hlen, off = struct.unpack("<H", data[8:10])[0], 10
    else:
        hlen, off = struct.unpack("<I", data[8:12])[0], 12
    hdr = ast.literal_eval(data[off:off + hlen].decode("latin1"))
    codes = {"<f4": "f", "<u2": "H", "|u1": "B"}
    if hdr["descr"] not in codes or hdr["fortran_order"]:
        raise AssertionError("%s: header %r not understood by the fallback reader" % (path, hdr))
    vals = array.array(codes[hdr["descr"]])
    vals.frombytes(data[off + hlen:])
    n = 1
    for d in hdr["shape"]:
        n *= d
    if len(vals) != n:
        raise AssertionError("%s: %d values for shape %r" % (path, len(vals), hdr["shape"]))
    return hdr["descr"], tuple(hdr["shape"]), vals


def values_range(vals):
    if rsdtest.np is not None and hasattr(vals, "min"):
        return float(vals.min()), float(vals.max())
    return min(vals), max(vals)


def gray8_png(w, h, value):
    """An 8-bit greyscale PNG (what must not be accepted as depth)."""
    def chunk(t, d):
        return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d) & 0xffffffff)
    raw = b"".join(b"\0" + bytes([value]) * w for _ in range(h))
    return (PNG_SIG + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


def table_rows(stdout):
    """(header, rows) of the table rsdctl printed: the lines up to the first blank line
    (the legend follows it), split at whitespace."""
    lines = stdout.splitlines()
    end = lines.index("") if "" in lines else len(lines)
    rows = [l.split() for l in lines[:end]]
    return (rows[0], rows[1:]) if rows else ([], [])


class Jobs(RsdTestCase):
    @classmethod
    def setUpClass(cls):
        # 30 fps: storage keeps up even on a loaded machine, so the disturbed frames are stored
        cls.daemon = Daemon(fps=30, extra_args=["--sim-disturb", DISTURB])
        cls._export_dir = None
        try:
            cls.daemon.start()
            cls.rec = rsdtest.rsdctl(["scene", "record", "--frames", FRAMES, "--label", LABEL],
                                     socket_path=cls.daemon.sock, json_out=True)
            sid = cls.rec.json.get("id") if isinstance(cls.rec.json, dict) else None
            cls.sid = sid
            cls.proc = rsdtest.rsdctl(["scene", "process", sid], socket_path=cls.daemon.sock,
                                      timeout=120) if sid else None
        except Exception:
            sys.stderr.write(cls.daemon.log())
            cls.daemon.close()
            cls.daemon.remove()
            raise

    @classmethod
    def tearDownClass(cls):
        cls.daemon.close()
        if rsdtest.VERBOSE:
            sys.stderr.write(cls.daemon.log())
        cls.daemon.remove()

    def _cleanup_print(self):
        if self._failed():
            sys.stderr.write("\n----- rsdd log (%s) -----\n%s\n" % (self.id(), self.daemon.log()))

    def setUp(self):
        super().setUp()
        self.addCleanup(self._cleanup_print)
        self.assertEqual(self.rec.rc, 0, "rsdctl scene record failed: %r" % self.rec)
        self.assertIsInstance(self.sid, int, "no scene id in rsdctl --json scene record: %r" % self.rec)
        self.assertIsNotNone(self.proc)
        self.assertEqual(self.proc.rc, 0, "rsdctl scene process failed: %r" % self.proc)
        self.c = self.client(self.daemon)

    def ctl(self, *args, **kw):
        kw.setdefault("timeout", 120)
        return self.daemon.rsdctl(*args, **kw)

    def scene(self, sid=None):
        return self.c.call("scene.get", {"id": self.sid if sid is None else sid})

    def export_dir(self):
        """The scene exported once by `rsdctl scene export` (shared by the tests that need it)."""
        cls = type(self)
        if cls._export_dir is None:
            out = os.path.join(self.daemon.dir, "export")
            shutil.rmtree(out, ignore_errors=True)
            res = self.ctl("scene", "export", self.sid, out)
            self.assertCtl(res, 0)
            cls._export_dir = out
        return cls._export_dir

    # ------------------------------------------------------------ scene process
    def test_process_prints_the_table(self):
        header, rows = table_rows(self.proc.stdout)
        self.assertEqual(header, ["ID", "STATE", "KEPT", "REJECTED", "GT_FILL"], repr(self.proc))
        rows = [r for r in rows if r[0] == str(self.sid)]
        self.assertEqual(len(rows), 1, "no row for scene %d: %r" % (self.sid, self.proc))
        row = rows[0]
        pr = self.scene()["processing"]
        self.assertIsInstance(pr, dict, "scene.get has no processing after scene process")
        self.assertEqual(row[1], "complete", repr(self.proc))
        self.assertEqual(int(row[2]), pr["kept"], repr(self.proc))
        self.assertEqual(int(row[3]), pr["rejected"], repr(self.proc))
        self.assertTrue(row[4].endswith("%"), repr(self.proc))
        self.assertAlmostEqual(float(row[4].rstrip("%")), pr["gt_fill"] * 100, delta=0.051)
        self.assertEqual(pr["kept"] + pr["rejected"], FRAMES)
        # --json prints the job's result
        res = self.assertCtl(self.ctl("scene", "process", self.sid, json_out=True))
        self.assertIsInstance(res.json, dict, repr(res))
        self.assertEqual([s["scene_id"] for s in res.json["scenes"]], [self.sid], repr(res))
        self.assertEqual(res.json["scenes"][0]["state"], "complete", repr(res))
        self.assertEqual(res.json["scenes"][0]["rejected"], pr["rejected"], repr(res))

    def test_process_errors(self):
        res = self.ctl("scene", "process", 987654)
        self.assertEqual(res.rc, 1, repr(res))
        self.assertTrue(res.stderr.strip(), repr(res))
        for args in (["scene", "process"], ["scene", "process", self.sid, "--all"],
                     ["scene", "process", "abc"], ["scene", "process", self.sid, "--close-diameter", 500],
                     ["scene", "process", self.sid, "--motion-max-fraction", 2]):
            res = self.ctl(*args)
            self.assertEqual(res.rc, 3, repr(res))

    # ------------------------------------------------------------ scene show
    def test_show_json_rejects_the_disturbed_frames(self):
        res = self.assertCtl(self.ctl("scene", "show", self.sid, json_out=True))
        s = res.json
        self.assertIsInstance(s, dict, repr(res))
        self.assertEqual(s["frames_stored"], FRAMES)
        frames = s["frames"]
        self.assertIsInstance(frames, list, "scene.get's frames is not an array: %r" % frames)
        self.assertEqual([f["index"] for f in frames], list(range(FRAMES)))
        # Bit 0 of flags: the simulator's disturbance touched the frame (ground truth). When
        # storage fell behind, stored indices are no longer stream indices: rely on the flags.
        disturbed = {f["index"] for f in frames if f["flags"] & 1}
        rejected = {f["index"] for f in frames if f["rejected"]}
        self.assertTrue(disturbed, "no disturbed frame was stored")
        if s["frames_dropped"] == 0:
            self.assertEqual(disturbed, DISTURBED, "frames with flags bit 0")
        self.assertEqual(rejected - disturbed, set(), "undisturbed frames rejected")
        self.assertEqual(disturbed - rejected, set(), "disturbed frames kept")
        for f in frames:
            self.assertIsInstance(f["rejected"], bool, f)
            self.assertIsInstance(f["motion_score"], (int, float), f)
            self.assertEqual(f["reason"], "motion" if f["rejected"] else None, f)
        pr = s["processing"]
        self.assertEqual(pr["rejected"], len(rejected))
        self.assertEqual(pr["kept"], FRAMES - len(rejected))

    def test_show_human(self):
        s = self.scene()
        res = self.assertCtl(self.ctl("scene", "show", self.sid))
        out = res.stdout
        self.assertIn(LABEL, out)
        self.assertIn("Consolidation", out)
        pr = s["processing"]
        self.assertIn("%d kept, %d rejected" % (pr["kept"], pr["rejected"]), out)
        rejected = sorted(f["index"] for f in s["frames"] if f["rejected"])
        if rejected == list(range(rejected[0], rejected[-1] + 1)):
            self.assertIn("%d-%d" % (rejected[0], rejected[-1]), out)
        self.assertIn("Noise RMS", out)
        self.assertIn("mm", out)
        self.assertIn("Fill rate", out)
        # not the whole frames array as key: value lines
        self.assertLess(len(out.splitlines()), 80, out)
        self.assertNotIn("timestamp_ms", out)
        # --frames: one table row per frame
        res = self.assertCtl(self.ctl("scene", "show", self.sid, "--frames"))
        lines = res.stdout.splitlines()
        header = [i for i, l in enumerate(lines) if l.split()[:2] == ["FRAME", "TIME_MS"]]
        self.assertEqual(len(header), 1, res.stdout)
        rows = [l.split() for l in lines[header[0] + 1:] if l.strip()]
        self.assertEqual([int(r[0]) for r in rows], list(range(FRAMES)), res.stdout)
        for r in rows:
            self.assertEqual(r[3], "yes" if int(r[0]) in rejected else "no", r)

    # ------------------------------------------------------------ scene render
    def test_render(self):
        out = os.path.join(self.daemon.dir, "render.png")
        res = self.assertCtl(self.ctl("scene", "render", self.sid, out))
        self.assertEqual(res.stdout.strip(), out)
        with open(out, "rb") as f:
            data = f.read()
        self.assertEqual(data[:8], PNG_SIG)
        w, h, _, _ = png_header(data)
        self.assertGreater(w * h, 0)
        if rsdtest.Image is not None:
            im = rsdtest.Image.open(io.BytesIO(data))
            im.load()
            self.assertEqual(im.size, (w, h))
        res = self.assertCtl(self.ctl("scene", "render", self.sid, out, "--frame", 3, json_out=True))
        self.assertEqual(res.json, {"path": out, "bytes": os.path.getsize(out)}, repr(res))
        self.assertEqual([n for n in os.listdir(self.daemon.dir) if ".tmp." in n], [],
                         "temporary files left behind")
        # an unprocessed scene cannot be rendered
        sid2 = self.record(self.daemon, frames=3)[0]
        res = self.ctl("scene", "render", sid2, os.path.join(self.daemon.dir, "x.png"))
        self.assertEqual(res.rc, 1, repr(res))
        self.assertFalse(os.path.exists(os.path.join(self.daemon.dir, "x.png")))

    # ------------------------------------------------------------ scene export
    def test_export(self):
        out = self.export_dir()
        s = self.scene()
        kept = [f["index"] for f in s["frames"] if not f["rejected"]]
        names = ["%06d" % i for i in range(FRAMES)]
        for sub in ("color", "depth"):
            self.assertEqual(sorted(os.listdir(os.path.join(out, sub))), [n + ".png" for n in names])
        for name in ("camera.json", "proxy_gt.png", "proxy_gt.npy", "proxy_gt_mask.png", "median.png",
                     "color_median.png"):
            self.assertTrue(os.path.isfile(os.path.join(out, name)), "%s missing in %s: %s"
                            % (name, out, sorted(os.listdir(out))))
        with open(os.path.join(out, "proxy_gt.png"), "rb") as f:
            self.assertEqual(png_header(f.read()), (W, H, 16, 0), "proxy_gt.png: 16-bit grey WxH")
        dtype, shape, vals = load_npy(os.path.join(out, "proxy_gt.npy"))
        self.assertEqual(dtype, "<f4")
        self.assertEqual(shape, (H, W))
        lo, hi = values_range(vals)
        self.assertGreaterEqual(lo, 0.0)
        self.assertLessEqual(hi, 10.0)
        self.assertGreater(hi, 0.0, "proxy_gt.npy is all holes")
        # the noise of the kept frames
        for sub, ext in (("residual", ".npy"), ("dropout", ".png")):
            self.assertTrue(os.path.isdir(os.path.join(out, sub)), "%s/ missing in %s" % (sub, out))
            have = set(os.listdir(os.path.join(out, sub)))
            missing = [i for i in kept if "%06d%s" % (i, ext) not in have]
            self.assertEqual(missing, [], "%s/ lacks kept frames" % sub)
        for i in (kept[0], kept[-1]):
            dtype, shape, _ = load_npy(os.path.join(out, "residual", "%06d.npy" % i))
            self.assertEqual((dtype, shape), ("<f4", (H, W)))
            with open(os.path.join(out, "dropout", "%06d.png" % i), "rb") as f:
                w, h, bd, _ = png_header(f.read())
            self.assertEqual((w, h, bd), (W, H, 8))
        # --no-noise leaves the per-frame noise out
        out2 = os.path.join(self.daemon.dir, "export-nonoise")
        self.assertCtl(self.ctl("scene", "export", self.sid, out2, "--no-noise"))
        self.assertTrue(os.path.isfile(os.path.join(out2, "proxy_gt.npy")))
        for sub in ("residual", "dropout", "noise"):
            self.assertFalse(os.path.exists(os.path.join(out2, sub)) and os.listdir(os.path.join(out2, sub)),
                             "%s/ written with --no-noise" % sub)
        res = self.ctl("scene", "export", self.sid, out2, "--no-noise", "--noise-png")
        self.assertEqual(res.rc, 3, repr(res))
        # --noise-png adds the thesis's 8-bit noise images
        out3 = os.path.join(self.daemon.dir, "export-noisepng")
        res = self.assertCtl(self.ctl("scene", "export", self.sid, out3, "--noise-png", json_out=True))
        self.assertEqual((res.json["dir"], res.json["frames"]), (out3, FRAMES), repr(res))
        have = set(os.listdir(os.path.join(out3, "noise")))
        self.assertEqual([i for i in kept if "%06d.png" % i not in have], [], "noise/ lacks kept frames")
        with open(os.path.join(out3, "noise", "%06d.png" % kept[0]), "rb") as f:
            self.assertEqual(png_header(f.read())[:3], (W, H, 8))
        shutil.rmtree(out3, ignore_errors=True)
        shutil.rmtree(out2, ignore_errors=True)

    # ------------------------------------------------------------ scene import
    def import_scene(self, path, *extra):
        res = self.ctl("scene", "import", path, *extra, json_out=True)
        self.assertCtl(res, 0)
        self.assertIsInstance(res.json, dict, repr(res))
        return res.json

    def test_import_export(self):
        out = self.export_dir()
        orig = self.scene()
        # a relative path: rsdctl makes it absolute
        rel = os.path.relpath(out)
        s = self.import_scene(rel, "--label", "reimported")
        self.assertNotEqual(s["id"], self.sid)
        self.assertEqual(s["state"], "complete", s)
        self.assertEqual(s["label"], "reimported")
        self.assertEqual(s["source"], "import:export")
        self.assertEqual(s["frames_stored"], orig["frames_stored"])
        self.assertEqual(len(s["frames"]), len(orig["frames"]))
        self.assertEqual((s["width"], s["height"]), (orig["width"], orig["height"]))
        self.assertEqual(self.scene(s["id"])["frames_stored"], FRAMES)

    def test_import_bag(self):
        self.assertTrue(os.path.isfile(BAG), "the .bag sample is missing: %s (set RSD_BAG)" % BAG)
        s = self.import_scene(BAG)
        self.assertEqual(s["state"], "complete", s)
        self.assertEqual(s["source"], "import:bag")
        self.assertEqual(s["frames_stored"], 2)
        self.assertEqual(len(s["frames"]), 2)
        self.assertEqual((s["width"], s["height"]), (640, 480))
        self.assertEqual((s["intrinsics"]["width"], s["intrinsics"]["height"]), (640, 480))
        # the human output too
        res = self.assertCtl(self.ctl("scene", "show", s["id"]))
        self.assertIn("import:bag", res.stdout)

    def test_import_failure_names_the_file(self):
        bad = os.path.join(self.daemon.dir, "bad-import")
        os.makedirs(os.path.join(bad, "depth"), exist_ok=True)
        os.makedirs(os.path.join(bad, "color"), exist_ok=True)
        out = self.export_dir()
        shutil.copy(os.path.join(out, "camera.json"), bad)
        shutil.copy(os.path.join(out, "color", "000000.png"), os.path.join(bad, "color"))
        with open(os.path.join(bad, "depth", "000000.png"), "wb") as f:
            f.write(gray8_png(W, H, 100))
        before = self.c.call("scene.list")["total"]
        res = self.ctl("scene", "import", bad)
        self.assertEqual(res.rc, 1, repr(res))
        self.assertIn("import failed", res.stderr, repr(res))
        self.assertIn(os.path.join("depth", "000000.png"), res.stderr, "the message does not name the file")
        self.assertEqual(self.c.call("scene.list")["total"], before, "a failed import left a scene")
        # --json: the failed job on stdout
        res = self.ctl("scene", "import", bad, json_out=True)
        self.assertEqual(res.rc, 1, repr(res))
        self.assertIsInstance(res.json, dict, repr(res))
        self.assertEqual(res.json.get("state"), "failed", repr(res))
        self.assertIn("000000.png", res.json.get("error") or "", repr(res))
        # and it is listed as failed
        res = self.assertCtl(self.ctl("job", "list", "--state", "failed", json_out=True))
        self.assertTrue(res.json["jobs"], repr(res))
        self.assertTrue(all(j["state"] == "failed" for j in res.json["jobs"]), repr(res))
        self.assertTrue(any("000000.png" in (j["error"] or "") for j in res.json["jobs"]), repr(res))
        # paths that do not exist: exit 1 (the daemon's not_found, or rsdctl's realpath)
        res = self.ctl("scene", "import", os.path.join(self.daemon.dir, "does-not-exist"))
        self.assertEqual(res.rc, 1, repr(res))
        res = self.ctl("scene", "import", bad, "--format", "bogus")
        self.assertEqual(res.rc, 3, repr(res))

    # ------------------------------------------------------------ job verbs
    def test_jobs(self):
        jobs = self.c.call("job.list")["jobs"]
        proc = [j for j in jobs if j["kind"] == "process" and j["state"] == "done"]
        self.assertTrue(proc, "no finished process job in %r" % jobs)
        res = self.assertCtl(self.ctl("job", "list"))
        header, rows = table_rows(res.stdout)
        self.assertEqual(header[:3], ["ID", "KIND", "STATE"], res.stdout)
        listed = {r[0]: r for r in rows}
        for j in jobs:
            self.assertIn(str(j["id"]), listed, res.stdout)
            self.assertEqual(listed[str(j["id"])][1:3], [j["kind"], j["state"]], res.stdout)
        res = self.assertCtl(self.ctl("job", "list", json_out=True))
        self.assertEqual([j["id"] for j in res.json["jobs"]], [j["id"] for j in jobs])
        res = self.assertCtl(self.ctl("job", "list", "--state", "done", "--no-legend"))
        self.assertTrue(all(l.split()[2] == "done" for l in res.stdout.splitlines() if l.strip()), res.stdout)
        jid = proc[0]["id"]
        res = self.assertCtl(self.ctl("job", "show", jid))
        self.assertIn("process", res.stdout)
        self.assertIn("done", res.stdout)
        res = self.assertCtl(self.ctl("job", "show", jid, json_out=True))
        self.assertEqual((res.json["id"], res.json["state"]), (jid, "done"))
        # waiting for a job that has ended returns at once
        res = self.assertCtl(self.ctl("job", "wait", jid, json_out=True))
        self.assertEqual(res.json["state"], "done")
        # cancelling a finished job: invalid_state, exit 1
        res = self.ctl("job", "cancel", jid)
        self.assertEqual(res.rc, 1, repr(res))
        self.assertTrue(res.stderr.strip(), repr(res))
        res = self.ctl("job", "cancel", jid, json_out=True)
        self.assertEqual(res.rc, 1, repr(res))
        self.assertEqual(res.json["error"]["name"], "invalid_state", repr(res))
        for args in (["job", "show", 987654], ["job", "cancel", 987654], ["job", "wait", 987654]):
            res = self.ctl(*args)
            self.assertEqual(res.rc, 1, repr(res))
        for args in (["job", "show"], ["job", "cancel", "abc"], ["job", "list", "--state", "bogus"], ["job"]):
            res = self.ctl(*args)
            self.assertEqual(res.rc, 3, repr(res))

    def test_job_log(self):
        jobs = self.c.call("job.list")["jobs"]
        jid = [j for j in jobs if j["kind"] == "process" and j["state"] == "done"][0]["id"]
        # the log: its start with the parameters, its stages, its end; oldest first
        res = self.assertCtl(self.ctl("job", "log", jid))
        lines = res.stdout.splitlines()
        self.assertRegex(lines[0], r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z  info     started: process ", res.stdout)
        self.assertTrue(lines[-1].endswith("info     done"), res.stdout)
        self.assertTrue(any("decoding" in l for l in lines), res.stdout)
        self.assertEqual(sum(l.endswith("info     done") for l in lines), 1, "one end line: %s" % res.stdout)
        res = self.assertCtl(self.ctl("job", "log", jid, json_out=True))
        self.assertEqual((res.json["job_id"], res.json["state"]), (jid, "done"))
        seqs = [l["seq"] for l in res.json["lines"]]
        self.assertEqual(seqs, list(range(1, len(lines) + 1)))
        self.assertEqual([l["message"] for l in res.json["lines"]], [l.split("  ", 2)[2].strip() for l in lines])
        # job.log pages by seq
        page = self.c.call("job.log", {"id": jid, "after": 1, "limit": 1})
        self.assertEqual([l["seq"] for l in page["lines"]], [2])
        self.assertEqual(self.c.call("job.log", {"id": jid, "after": seqs[-1]})["lines"], [])
        # a job that fails says why, at level error; --follow of an ended job prints and exits 1
        bad = os.path.join(self.daemon.dir, "not-a-recording")
        os.makedirs(bad, exist_ok=True)
        res = self.ctl("scene", "import", bad, "--format", "export", json_out=True)
        self.assertEqual(res.rc, 1, repr(res))
        fid = res.json["job_id"]
        res = self.ctl("job", "log", fid, "--follow")
        self.assertEqual(res.rc, 1, repr(res))
        self.assertRegex(res.stdout.splitlines()[-1], r"  error    failed: ", res.stdout)
        # a running job followed: its lines as they come, exit 0 when it is done; the same
        # lines arrive as job.log notifications
        ev = self.client(self.daemon)
        ev.call("events.subscribe", {"topics": ["job"]})
        started = self.assertCtl(self.ctl("scene", "process", self.sid, "--no-wait", json_out=True))
        nid = started.json["job_id"]
        res = self.assertCtl(self.ctl("job", "log", nid, "--follow"))
        self.assertTrue(res.stdout.splitlines()[-1].endswith("info     done"), res.stdout)
        got = ev.collect_until(lambda m: m.get("method") == "job.state" and m["params"]["job_id"] == nid
                               and m["params"]["state"] == "done", 60)
        logs = [m["params"] for m in got if m.get("method") == "job.log" and m["params"]["job_id"] == nid]
        self.assertEqual([l["message"] for l in logs],
                         [l["message"] for l in self.c.call("job.log", {"id": nid})["lines"]])
        self.assertEqual(set(logs[0]) >= {"job_id", "kind", "seq", "time", "level", "message"}, True, logs[0])
        # errors
        for args, rc in ((["job", "log", 987654], 1), (["job", "log"], 3), (["job", "log", "x"], 3),
                         (["job", "log", jid, "--follow", "--json"], 3)):
            res = self.ctl(*args)
            self.assertEqual(res.rc, rc, repr(res))
        self.assertCallFails(self.c, "job.log", {"id": jid, "after": -1}, rsdtest.INVALID_PARAMS, "after")
        self.assertCallFails(self.c, "job.log", {"id": 987654}, rsdtest.NOT_FOUND)

    def test_recording_is_a_job(self):
        ev = self.client(self.daemon)
        ev.call("events.subscribe", {"topics": ["job", "scene"]})
        sid = self.c.call("scene.record", {"frames": 45, "label": "as-job"})["scene_id"]
        running = [j for j in self.c.call("job.list", {"state": "running"})["jobs"] if j["kind"] == "record"]
        self.assertEqual(len(running), 1, running)
        jid = running[0]["id"]
        self.assertEqual(running[0]["scene_id"], sid)
        got = ev.collect_until(lambda m: m.get("method") == "job.state" and m["params"]["job_id"] == jid
                               and m["params"]["state"] != "running", 60)
        job = self.c.call("job.get", {"id": jid})
        self.assertEqual((job["state"], job["result"]["scene_id"], job["result"]["frames"]), ("done", sid, 45), job)
        self.assertEqual(job["result"]["dropped"], self.c.call("scene.get", {"id": sid})["frames_dropped"])
        self.assertTrue(any(m.get("method") == "job.progress" and m["params"]["job_id"] == jid for m in got))
        res = self.assertCtl(self.ctl("job", "log", jid))
        self.assertIn("started: record", res.stdout)
        self.assertIn("recording: ", res.stdout)
        self.assertTrue(res.stdout.splitlines()[-1].endswith("info     done"), res.stdout)
        res = self.assertCtl(self.ctl("job", "list"))
        self.assertRegex(res.stdout, r"\n *%d +record +done" % jid)
        # job cancel stops a recording as scene cancel does
        sid2 = self.c.call("scene.record", {"frames": 3000})["scene_id"]
        jid2 = [j for j in self.c.call("job.list", {"state": "running"})["jobs"] if j["kind"] == "record"][0]["id"]
        self.assertCtl(self.ctl("job", "cancel", jid2))
        ev.collect_until(lambda m: m.get("method") == "job.state" and m["params"]["job_id"] == jid2
                         and m["params"]["state"] != "running", 60)
        self.assertEqual(self.c.call("job.get", {"id": jid2})["state"], "cancelled")
        scene = self.c.call("scene.get", {"id": sid2})
        self.assertEqual((scene["state"], scene["reason"]), ("failed", "cancelled"))

    def test_no_wait_and_job_wait(self):
        res = self.assertCtl(self.ctl("scene", "process", self.sid, "--no-wait"))
        jid = int(res.stdout.strip())
        res = self.assertCtl(self.ctl("job", "wait", jid))
        self.assertIn("done", res.stdout)
        self.assertEqual(self.c.call("job.get", {"id": jid})["state"], "done")
        res = self.assertCtl(self.ctl("scene", "process", self.sid, "--no-wait", json_out=True))
        self.assertIsInstance(res.json.get("job_id"), int, repr(res))
        self.assertEqual(res.json.get("scenes"), [self.sid], repr(res))
        self.assertCtl(self.ctl("job", "wait", res.json["job_id"]))

    def test_monitor_shows_job_events(self):
        mon = subprocess.Popen([rsdtest.RSDCTL, "--socket", self.daemon.sock, "monitor", "job"],
                               stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                               text=True, preexec_fn=rsdtest._child_setup)
        self.addCleanup(mon.stdout.close)
        self.addCleanup(lambda: mon.poll() is None and (mon.kill(), mon.wait()))
        lines = []
        reader = threading.Thread(target=lambda: lines.extend(mon.stdout), daemon=True)
        reader.start()
        # the monitor subscribes right after connecting; a job that starts before it did
        # would still end after it (processing takes longer than a round trip), but wait
        # until it is connected anyway
        rsdtest.poll_until(lambda: self.c.call("daemon.status")["clients"] >= 2, what="the monitor connected")
        time.sleep(0.2)
        res = self.assertCtl(self.ctl("scene", "process", self.sid, "--no-wait", json_out=True))
        jid = res.json["job_id"]
        self.assertCtl(self.ctl("job", "wait", jid))

        def done_lines():
            return [l for l in list(lines) if "job.state" in l and ("job %d " % jid) in l and "done" in l]
        rsdtest.poll_until(done_lines, what="the monitor's job.state line for job %d (got %r)" % (jid, lines))
        mon.send_signal(signal.SIGINT)
        try:
            mon.wait(rsdtest.T_RPC)
        except subprocess.TimeoutExpired:
            mon.kill()
            mon.wait()
            self.fail("rsdctl monitor did not exit on SIGINT")
        reader.join(5)
        out = "".join(lines)
        self.assertTrue([l for l in lines if "job.progress" in l and ("job %d " % jid) in l], out)
        self.assertNotIn('{"job_id"', out, "job events printed as raw JSON:\n%s" % out)


if __name__ == "__main__":
    rsdtest.main(needs_imaging=False, watchdog_s=float(os.environ.get("RSD_TEST_WATCHDOG_S", "140")))
