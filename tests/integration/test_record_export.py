#!/usr/bin/python3
"""Recording, storage, export, listing and deletion of scenes; device and daemon status.

A 200-frame scene is recorded once with rsdctl (class fixture) and checked through
scene.get, the SQLite file, scene.frame, scene.export and `rsdctl scene export`."""
import sys

sys.dont_write_bytecode = True
import io
import json
import math
import os
import re
import tempfile
import unittest

import rsdtest
from rsdtest import (W, H, FPS, NOT_FOUND, INVALID_PARAMS, UNSUPPORTED_MODE, BUSY, ISO8601_RE,
                     Daemon, RsdTestCase, db_frames, db_frame_blobs, db_frame_count, db_query,
                     db_scene, decode_color_png, decode_depth_png, attachment_array)

FRAMES = 200
LABEL = "it-record-200"


def project_version():
    with open(os.path.join(rsdtest.SOURCE_DIR, "meson.build")) as f:
        m = re.search(r"version\s*:\s*'([^']+)'", f.read())
    return m.group(1) if m else None


class RecordedScene(RsdTestCase):
    """One daemon and one 200-frame scene recorded by `rsdctl scene record` for all tests."""

    @classmethod
    def setUpClass(cls):
        cls.daemon = Daemon(model="D435")
        try:
            cls.daemon.start()
            cls.rec = rsdtest.rsdctl(["scene", "record", "--frames", FRAMES, "--label", LABEL],
                                     socket_path=cls.daemon.sock, json_out=True)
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
        j = self.rec.json
        self.assertIsInstance(j, dict, "rsdctl --json scene record printed no JSON object: %r" % self.rec)
        sid = j.get("scene_id", j.get("id"))
        self.assertIsInstance(sid, int, "no scene_id in rsdctl --json scene record output: %r" % self.rec)
        self.sid = sid
        self.c = self.client(self.daemon)

    # ------------------------------------------------------------ scene.get / DB
    def test_scene_get(self):
        s = self.c.call("scene.get", {"id": self.sid})
        self.assertEqual(s["id"], self.sid)
        self.assertEqual(s["label"], LABEL)
        self.assertEqual(s["state"], "complete", s)
        self.assertIsNone(s["reason"], s)
        self.assertEqual(s["frames_stored"], FRAMES, s)
        self.assertEqual(s["frames_requested"], FRAMES, s)
        self.assertIsInstance(s["frames_dropped"], int)
        self.assertGreaterEqual(s["frames_dropped"], 0)
        self.assertIsInstance(s["frames_flagged"], int)
        self.assertEqual((s["width"], s["height"], s["fps"]), (W, H, FPS), s)
        self.assertEqual(s["model"], "D435")
        self.assertTrue(s["serial"])
        self.assertRegex(s["created_at"], ISO8601_RE)
        self.assertRegex(s["finished_at"], ISO8601_RE)
        self.assertLessEqual(s["created_at"], s["finished_at"])
        self.assertEqual(os.path.realpath(s["database"]), os.path.realpath(self.daemon.db))
        cam = s["camera"]
        for k in ("model", "serial", "firmware", "driver", "baseline_m", "depth_scale"):
            self.assertIn(k, cam)
        self.assertEqual(cam["model"], "D435")
        self.assertEqual(cam["driver"], "sim")
        self.assertEqual(cam["serial"], s["serial"])
        self.assertAlmostEqual(cam["depth_scale"], 0.001, places=9)
        self.assertGreater(cam["baseline_m"], 0.01)
        self.assertLess(cam["baseline_m"], 0.2)
        intr = s["intrinsics"]
        self.assertEqual((intr["width"], intr["height"]), (W, H))
        for k in ("fx", "fy", "cx", "cy"):
            self.assertGreater(intr[k], 0)
        ctl = s["controls"]
        for k in ("emitter_on", "laser_power_mw", "exposure_us", "gain"):
            self.assertIn(k, ctl)
        # bytes = the stored PNG bytes (depth, colour and the simulator's IR)
        row = db_query(self.daemon.db, "SELECT sum(length(depth_png)) + sum(length(color_png)) + "
                       "sum(length(ir_png)) AS b "
                       "FROM frames WHERE scene_id = ?", (self.sid,))[0]
        self.assertEqual(s["bytes"], row["b"])

    def test_database_rows(self):
        sc = db_scene(self.daemon.db, self.sid)
        self.assertIsNotNone(sc)
        self.assertEqual(sc["state"], "complete")
        self.assertEqual(sc["frames_requested"], FRAMES)
        self.assertEqual(sc["frames_stored"], FRAMES)
        self.assertEqual((sc["width"], sc["height"], sc["fps"]), (W, H, FPS))
        self.assertEqual(sc["label"], LABEL)
        self.assertIsNotNone(sc["finished_at"])
        cams = db_query(self.daemon.db, "SELECT * FROM cameras WHERE id = ?", (sc["camera_id"],))
        self.assertEqual(len(cams), 1)
        self.assertEqual(cams[0]["model"], "D435")
        rows = db_frames(self.daemon.db, self.sid)
        self.assertEqual(len(rows), FRAMES)
        self.assertEqual([r["idx"] for r in rows], list(range(FRAMES)))
        seq = [r["sequence"] for r in rows]
        ts = [r["timestamp_ms"] for r in rows]
        self.assertTrue(all(a < b for a, b in zip(seq, seq[1:])), "sequence not increasing: %r" % seq[:20])
        self.assertTrue(all(a < b for a, b in zip(ts, ts[1:])), "timestamps not increasing: %r" % ts[:20])
        # no scripted disturbance in this daemon: no frame flagged by the simulator
        self.assertEqual([r["idx"] for r in rows if r["flags"] & 1], [])

    def test_pixels_in_database(self):
        depths = []
        for idx in (0, FRAMES // 2, FRAMES - 1):
            dpng, cpng = db_frame_blobs(self.daemon.db, self.sid, idx)
            d = decode_depth_png(dpng)
            self.assertEqual(d.dtype, rsdtest.np.uint16)
            self.assertEqual(d.shape, (H, W))
            nz = d[d > 0]
            share = nz.size / d.size
            self.assertGreater(share, 0.4, "frame %d: only %.1f%% valid depth" % (idx, 100 * share))
            self.assertLess(share, 1.0, "frame %d: no invalid pixel at all (the simulator has a "
                            "left invalid band and shadows)" % idx)
            self.assertGreaterEqual(int(nz.min()), 300, "frame %d: depth below 0.3 m" % idx)
            self.assertLessEqual(int(nz.max()), 10000, "frame %d: depth beyond 10 m" % idx)
            self.assertGreater(len(rsdtest.np.unique(nz)), 50, "frame %d: depth nearly constant" % idx)
            self.assertGreater(float(nz.std()), 20.0, "frame %d: depth nearly flat" % idx)
            c = decode_color_png(cpng)
            self.assertEqual(c.shape, (H, W, 3))
            self.assertGreater(float(c.std()), 2.0, "frame %d: colour constant" % idx)
            self.assertGreater(len(rsdtest.np.unique(c.reshape(-1, 3), axis=0)), 16)
            depths.append(d)
        # a static scene with sensor noise: frames are not byte-for-byte copies
        self.assertFalse((depths[0] == depths[-1]).all(), "first and last depth frames identical")

    def test_scene_frame_matches_database(self):
        for idx in (0, 1, FRAMES - 1):
            res, atts = self.c.call_with_attachments("scene.frame", {"id": self.sid, "index": idx})
            self.assertEqual(res["scene_id"], self.sid)
            self.assertEqual(res["index"], idx)
            self.assertEqual(len(atts), 3, res)
            (dm, dbytes), (cm, cbytes), (im, ibytes) = atts
            self.assertEqual((im["name"], im["dtype"], im["shape"]), ("ir", "|u1", [H, W]))
            ipng = db_query(self.daemon.db, "SELECT ir_png FROM frames WHERE scene_id = ? AND idx = ?",
                            (self.sid, idx))[0]["ir_png"]
            ir = rsdtest.np.asarray(rsdtest.Image.open(io.BytesIO(bytes(ipng))))
            self.assertTrue((attachment_array(im, ibytes) == ir).all(),
                            "scene.frame IR of frame %d differs from the stored PNG" % idx)
            self.assertEqual(dm["name"], "depth")
            self.assertEqual(dm["dtype"], "<u2")
            self.assertEqual(dm["shape"], [H, W])
            self.assertEqual(dm["nbytes"], 2 * H * W)
            self.assertEqual(cm["name"], "color")
            self.assertEqual(cm["dtype"], "|u1")
            self.assertEqual(cm["shape"], [H, W, 3])
            self.assertEqual(cm["nbytes"], 3 * H * W)
            dpng, cpng = db_frame_blobs(self.daemon.db, self.sid, idx)
            self.assertTrue((attachment_array(dm, dbytes) == decode_depth_png(dpng)).all(),
                            "scene.frame depth of frame %d differs from the stored PNG" % idx)
            self.assertTrue((attachment_array(cm, cbytes) == decode_color_png(cpng)).all(),
                            "scene.frame colour of frame %d differs from the stored PNG" % idx)
            row = db_query(self.daemon.db, "SELECT timestamp_ms, flags FROM frames "
                           "WHERE scene_id = ? AND idx = ?", (self.sid, idx))[0]
            self.assertAlmostEqual(res["timestamp_ms"], row["timestamp_ms"], places=3)
            self.assertEqual(res["flags"], row["flags"])
        # the connection is still in step after the attachments
        self.assertEqual(self.c.call("daemon.status")["pid"], self.daemon.pid)

    def test_scene_frame_errors(self):
        self.assertCallFails(self.c, "scene.frame", {"id": self.sid, "index": FRAMES}, NOT_FOUND)
        self.assertCallFails(self.c, "scene.frame", {"id": 987654, "index": 0}, NOT_FOUND)
        self.assertCallFails(self.c, "scene.frame", {"id": self.sid, "index": "0"}, INVALID_PARAMS,
                             param="index")

    # ------------------------------------------------------------ export
    def test_export_method_pages(self):
        got = {}
        start = 0
        camera_json = None
        while start < FRAMES:
            res, atts = self.c.call_with_attachments("scene.export",
                                                     {"id": self.sid, "start": start, "count": 64})
            self.assertEqual(res["scene_id"], self.sid)
            self.assertEqual(res["total"], FRAMES)
            self.assertEqual(res["start"], start)
            n = len(res["frames"])
            self.assertEqual(n, min(64, FRAMES - start), res["frames"][:3])
            self.assertEqual(len(atts), 3 * n)   # depth, colour, IR
            if camera_json is None:
                camera_json = res["camera_json"]
            else:
                self.assertEqual(res["camera_json"], camera_json)
            for k, fr in enumerate(res["frames"]):
                idx = start + k
                self.assertEqual(fr["index"], idx)
                (dm, db), (cm, cb), (im, ib) = atts[3 * k], atts[3 * k + 1], atts[3 * k + 2]
                self.assertEqual(dm["name"], "depth/%06d.png" % idx)
                self.assertEqual(cm["name"], "color/%06d.png" % idx)
                self.assertEqual(im["name"], "ir/%06d.png" % idx)
                for m, b in ((dm, db), (cm, cb), (im, ib)):
                    self.assertEqual(m["dtype"], "|u1")
                    self.assertEqual(m["encoding"], "png")
                    self.assertEqual(m["shape"], [m["nbytes"]])
                    self.assertEqual(len(b), m["nbytes"])
                got[idx] = (fr["timestamp_ms"], db, cb)
            start += n
        self.assertEqual(sorted(got), list(range(FRAMES)))
        rows = {r["idx"]: r for r in db_frames(self.daemon.db, self.sid, "idx, timestamp_ms")}
        for idx in (0, 77, FRAMES - 1):
            ts, dbytes, cbytes = got[idx]
            dpng, cpng = db_frame_blobs(self.daemon.db, self.sid, idx)
            self.assertEqual(dbytes, dpng, "scene.export depth %d differs from the DB blob" % idx)
            self.assertEqual(cbytes, cpng, "scene.export colour %d differs from the DB blob" % idx)
            self.assertAlmostEqual(ts, rows[idx]["timestamp_ms"], places=3)
        cj = camera_json
        self.assertEqual(cj["scene_id"], self.sid)
        self.assertEqual(cj["frames"], FRAMES)
        self.assertEqual(cj["label"], LABEL)
        self.assertEqual((cj["width"], cj["height"], cj["fps"]), (W, H, FPS))
        # default page and paging errors
        res, atts = self.c.call_with_attachments("scene.export", {"id": self.sid})
        self.assertEqual(res["start"], 0)
        self.assertEqual(len(res["frames"]), 16)
        self.assertEqual(len(atts), 48)
        res, atts = self.c.call_with_attachments("scene.export", {"id": self.sid, "start": FRAMES - 1,
                                                                  "count": 64})
        self.assertEqual(len(res["frames"]), 1)
        self.assertCallFails(self.c, "scene.export", {"id": self.sid, "start": FRAMES}, INVALID_PARAMS,
                             param="start")
        self.assertCallFails(self.c, "scene.export", {"id": self.sid, "count": 65}, INVALID_PARAMS,
                             param="count")
        self.assertCallFails(self.c, "scene.export", {"id": self.sid, "count": 0}, INVALID_PARAMS,
                             param="count")
        self.assertCallFails(self.c, "scene.export", {"id": 987654}, NOT_FOUND)

    def test_rsdctl_export(self):
        out = os.path.join(self.daemon.dir, "export-%d" % os.getpid())
        res = self.daemon.rsdctl("scene", "export", self.sid, out, timeout=120)
        self.assertCtl(res, 0)
        with open(os.path.join(out, "camera.json")) as f:
            cj = json.load(f)
        s = self.c.call("scene.get", {"id": self.sid})
        for k in ("model", "serial", "width", "height", "fx", "fy", "cx", "cy", "depth_scale",
                  "baseline_m"):
            self.assertIn(k, cj, "camera.json lacks %r: %r" % (k, cj))
        self.assertEqual(cj["model"], "D435")
        self.assertEqual(cj["serial"], s["serial"])
        self.assertEqual((cj["width"], cj["height"]), (W, H))
        for k in ("fx", "fy", "cx", "cy"):
            self.assertAlmostEqual(cj[k], s["intrinsics"][k], places=4)
        self.assertAlmostEqual(cj["depth_scale"], 0.001, places=9)
        self.assertAlmostEqual(cj["baseline_m"], s["camera"]["baseline_m"], places=6)
        names = ["%06d.png" % i for i in range(FRAMES)]
        for sub in ("color", "depth", "ir"):
            self.assertEqual(sorted(os.listdir(os.path.join(out, sub))), names,
                             "%s/ does not hold exactly %s..%s" % (sub, names[0], names[-1]))
        blobs = {r["idx"]: r for r in db_query(self.daemon.db, "SELECT idx, depth_png, color_png "
                                               "FROM frames WHERE scene_id = ?", (self.sid,))}
        for i in range(FRAMES):
            with open(os.path.join(out, "depth", names[i]), "rb") as f:
                self.assertEqual(f.read(), bytes(blobs[i]["depth_png"]),
                                 "exported depth/%s differs from the DB blob" % names[i])
            with open(os.path.join(out, "color", names[i]), "rb") as f:
                self.assertEqual(f.read(), bytes(blobs[i]["color_png"]),
                                 "exported color/%s differs from the DB blob" % names[i])
        # exported files decode to the arrays scene.frame serves
        for idx in (0, FRAMES - 1):
            res, atts = self.c.call_with_attachments("scene.frame", {"id": self.sid, "index": idx})
            with open(os.path.join(out, "depth", names[idx]), "rb") as f:
                d = decode_depth_png(f.read())
            with open(os.path.join(out, "color", names[idx]), "rb") as f:
                c = decode_color_png(f.read())
            self.assertTrue((d == attachment_array(*atts[0])).all())
            self.assertTrue((c == attachment_array(*atts[1])).all())

    def test_rsdctl_show_and_list(self):
        res = self.assertCtl(self.daemon.rsdctl("scene", "show", self.sid, json_out=True))
        self.assertIsInstance(res.json, dict, repr(res))
        self.assertEqual(res.json["id"], self.sid)
        self.assertEqual(res.json["state"], "complete")
        self.assertEqual(res.json["frames_stored"], FRAMES)
        self.assertEqual([f["index"] for f in res.json["frames"]], list(range(FRAMES)))
        res = self.assertCtl(self.daemon.rsdctl("scene", "show", self.sid))
        self.assertIn(LABEL, res.stdout)
        res = self.assertCtl(self.daemon.rsdctl("scene", "list", json_out=True))
        self.assertIsInstance(res.json, dict, repr(res))
        self.assertIn(self.sid, [s["id"] for s in res.json["scenes"]])
        res = self.assertCtl(self.daemon.rsdctl("scene", "list"))
        self.assertIn(LABEL, res.stdout)
        res = self.daemon.rsdctl("scene", "show", 987654, json_out=True)
        self.assertEqual(res.rc, 1, repr(res))


class SceneListDelete(RsdTestCase):
    def test_list_filters_and_delete(self):
        d = self.start_daemon()
        c = self.client(d)
        self.assertEqual(c.call("scene.list"), {"scenes": [], "total": 0})
        ids = []
        for label in ("alpha", "beta", "alpha"):
            sid, _, res, _ = self.record(d, frames=3, label=label)
            self.assertEqual(res["state"], "recording")
            self.assertEqual(res["frames"], 3)
            self.assertEqual(res["label"], label)
            self.assertEqual(res["mode"], {"width": W, "height": H, "fps": FPS})
            ids.append(sid)
        self.assertEqual(len(set(ids)), 3)
        lst = c.call("scene.list")
        self.assertEqual(lst["total"], 3)
        self.assertEqual([s["id"] for s in lst["scenes"]], ids[::-1], "not newest first")
        for s in lst["scenes"]:
            for k in ("id", "label", "state", "created_at", "frames", "width", "height", "fps",
                      "model", "serial"):
                self.assertIn(k, s)
            self.assertEqual(s["state"], "complete")
            self.assertEqual(s["frames"], 3)
            self.assertRegex(s["created_at"], ISO8601_RE)
        lst = c.call("scene.list", {"label": "alpha"})
        self.assertEqual(lst["total"], 2)
        self.assertEqual([s["id"] for s in lst["scenes"]], [ids[2], ids[0]])
        self.assertEqual(c.call("scene.list", {"label": "alph"})["total"], 0, "label is an exact match")
        self.assertEqual(c.call("scene.list", {"state": "complete"})["total"], 3)
        self.assertEqual(c.call("scene.list", {"state": "failed"}), {"scenes": [], "total": 0})
        lst = c.call("scene.list", {"limit": 1})
        self.assertEqual(lst["total"], 3)
        self.assertEqual([s["id"] for s in lst["scenes"]], [ids[2]])
        lst = c.call("scene.list", {"limit": 1, "offset": 1})
        self.assertEqual([s["id"] for s in lst["scenes"]], [ids[1]])
        self.assertEqual(c.call("scene.list", {"offset": 3})["scenes"], [])
        self.assertCallFails(c, "scene.list", {"limit": 0}, INVALID_PARAMS, param="limit")
        self.assertCallFails(c, "scene.list", {"limit": 10001}, INVALID_PARAMS, param="limit")
        self.assertCallFails(c, "scene.list", {"label": 5}, INVALID_PARAMS, param="label")

        # delete through rsdctl
        victim = ids[1]
        res = self.assertCtl(d.rsdctl("scene", "delete", victim))
        self.assertCallFails(c, "scene.get", {"id": victim}, NOT_FOUND)
        self.assertIsNone(db_scene(d.db, victim))
        self.assertEqual(db_frame_count(d.db, victim), 0)
        self.assertEqual(db_frame_count(d.db, ids[0]), 3, "deleting one scene touched another")
        self.assertEqual(c.call("scene.list")["total"], 2)
        # deleting it again: exit 1, error not_found
        res = d.rsdctl("scene", "delete", victim, json_out=True)
        self.assertEqual(res.rc, 1, repr(res))
        self.assertIn("not_found", res.stdout + res.stderr, repr(res))
        res = d.rsdctl("scene", "delete", victim)
        self.assertEqual(res.rc, 1, repr(res))
        self.assertTrue(res.stderr.strip(), "no error message on stderr: %r" % res)
        # and through the method
        self.assertEqual(c.call("scene.delete", {"id": ids[0]}), {"deleted": ids[0]})
        self.assertCallFails(c, "scene.delete", {"id": ids[0]}, NOT_FOUND)
        self.assertCallFails(c, "scene.delete", {"id": "x"}, INVALID_PARAMS, param="id")
        self.assertCallFails(c, "scene.get", {"id": 987654}, NOT_FOUND)
        self.assertEqual([s["id"] for s in c.call("scene.list")["scenes"]], [ids[2]])


class Devices(RsdTestCase):
    def check_device(self, model, hfov_deg):
        d = self.start_daemon(model=model)
        c = self.client(d)
        res = self.assertCtl(d.rsdctl("device", "list", json_out=True))
        self.assertIsInstance(res.json, dict, repr(res))
        devs = res.json["devices"]
        self.assertEqual(len(devs), 1, devs)
        dev = devs[0]
        self.assertEqual(dev["model"], model)
        self.assertEqual(dev["driver"], "sim")
        self.assertEqual(dev["port"], "sim")
        self.assertIs(dev["attached"], True)
        self.assertIs(dev["streaming"], False)
        self.assertTrue(dev["serial"])
        self.assertEqual(c.call("device.list"), res.json)
        self.assertCtl(d.rsdctl("device", "list"))

        res = self.assertCtl(d.rsdctl("device", "info", json_out=True))
        info = res.json
        self.assertIsInstance(info, dict, repr(res))
        self.assertEqual(info, c.call("device.info"))
        self.assertEqual(info, c.call("device.info", {"serial": dev["serial"]}))
        for k in ("serial", "model", "firmware", "driver", "port", "usb_bcd", "attached", "streaming",
                  "baseline_m", "depth_scale", "calibration_default", "default_mode", "modes",
                  "intrinsics", "controls"):
            self.assertIn(k, info)
        self.assertEqual(info["serial"], dev["serial"])
        self.assertEqual(info["model"], model)
        self.assertAlmostEqual(info["depth_scale"], 0.001, places=9)
        self.assertIn({"width": W, "height": H, "fps": FPS}, info["modes"])
        self.assertIn(info["default_mode"], info["modes"])
        resolutions = {(m["width"], m["height"]) for m in info["modes"]}
        self.assertEqual({(i["width"], i["height"]) for i in info["intrinsics"]}, resolutions,
                         "one intrinsics entry per declared resolution")
        intr = [i for i in info["intrinsics"] if (i["width"], i["height"]) == (W, H)]
        self.assertEqual(len(intr), 1)
        i = intr[0]
        for k in ("emitter_on", "laser_power_mw", "exposure_us", "gain"):
            self.assertIn(k, info["controls"])
        self.assertCtl(d.rsdctl("device", "info"))
        self.assertCallFails(c, "device.info", {"serial": "NO-SUCH-SERIAL"}, NOT_FOUND)
        self.assertCallFails(c, "device.info", {"serial": 42}, INVALID_PARAMS, param="serial")
        # a mode the camera does not declare
        self.assertCallFails(c, "scene.record", {"frames": 1, "width": 123, "height": 45},
                             UNSUPPORTED_MODE)
        self.assertCallFails(c, "scene.record", {"frames": 1, "width": W, "height": H, "fps": 7},
                             UNSUPPORTED_MODE)
        self.assertEqual(c.call("scene.list")["total"], 0, "a rejected mode left a scene behind")
        self.check_controls(d, c)
        return info, i

    def check_controls(self, d, c):
        """device.set_controls / rsdctl device set: the values read back, recorded with the
        next scene; bad values and a recording in progress refused."""
        res = self.assertCtl(d.rsdctl("device", "set", "--laser-power", 210, "--exposure", 12000, json_out=True))
        self.assertEqual((res.json["controls"]["laser_power_mw"], res.json["controls"]["exposure_us"]), (210, 12000))
        out = self.assertCtl(d.rsdctl("device", "set", "--emitter", "off", "--gain", 32))
        self.assertIn("emitter off, laser power 210 mW, exposure 12000 us, gain 32", out.stdout)
        self.assertEqual(c.call("device.info")["controls"],
                         {"emitter_on": False, "laser_power_mw": 210, "exposure_us": 12000, "gain": 32})
        for bad, param in [({}, None), ({"laser_power_mw": 215}, None), ({"gain": 1}, None),
                           ({"exposure_us": 0}, "exposure_us"), ({"emitter_on": 1}, "emitter_on"), ({"bogus": 1}, "bogus")]:
            self.assertCallFails(c, "device.set_controls", bad, INVALID_PARAMS, param=param)
        bad = d.rsdctl("device", "set")
        self.assertEqual(bad.rc, 3, bad)
        self.assertEqual(d.rsdctl("device", "set", "--emitter", "maybe").rc, 3)
        # recorded with the scene; refused while it records
        c.call("events.subscribe", {"topics": ["scene"]})
        sid = c.call("scene.record", {"frames": 20})["scene_id"]
        self.assertCallFails(c, "device.set_controls", {"gain": 16}, BUSY)
        c.collect_until(lambda m: m.get("method") == "scene.state" and m["params"]["scene_id"] == sid
                        and m["params"]["state"] != "recording", 60)
        self.assertEqual(c.call("scene.get", {"id": sid})["controls"],
                         {"emitter_on": False, "laser_power_mw": 210, "exposure_us": 12000, "gain": 32})
        c.call("scene.delete", {"id": sid})
        c.call("device.set_controls", {"emitter_on": True, "laser_power_mw": 150, "exposure_us": 8500, "gain": 16})

    def test_d435(self):
        info, i = self.check_device("D435", 87.0)
        fx = W / 2 / math.tan(math.radians(87.0 / 2))
        self.assertAlmostEqual(i["fx"] / fx, 1.0, delta=0.015, msg="fx %r, expected ~%.1f" % (i, fx))
        self.assertAlmostEqual(i["fy"] / i["fx"], 1.0, delta=0.02)
        self.assertAlmostEqual(i["cx"], W / 2, delta=0.05 * W)
        self.assertAlmostEqual(i["cy"], H / 2, delta=0.05 * H)
        self.assertAlmostEqual(info["baseline_m"], 0.050, delta=0.005)

    def test_d415(self):
        info, i = self.check_device("D415", 65.0)
        # D415: 65 degrees depth HFOV at 16:9
        fx = W / 2 / math.tan(math.radians(65.0 / 2))
        self.assertAlmostEqual(i["fx"] / fx, 1.0, delta=0.015, msg="fx %r, expected ~%.1f" % (i, fx))
        self.assertAlmostEqual(i["fy"] / i["fx"], 1.0, delta=0.02)
        self.assertAlmostEqual(info["baseline_m"], 0.055, delta=0.005)


class DaemonStatus(RsdTestCase):
    def test_status_fields(self):
        d = self.start_daemon()
        c1 = self.client(d)
        c2 = self.client(d)
        st = c1.call("daemon.status")
        self.assertEqual(st["version"], project_version())
        self.assertEqual(st["protocol"], 1)
        self.assertEqual(st["pid"], d.pid)
        self.assertIsInstance(st["uptime_s"], (int, float))
        self.assertGreaterEqual(st["uptime_s"], 0)
        self.assertRegex(st["started_at"], ISO8601_RE)
        self.assertEqual(os.path.realpath(st["database"]), os.path.realpath(d.db))
        self.assertEqual(os.path.realpath(st["socket"]), os.path.realpath(d.sock))
        cam = st["camera"]
        self.assertEqual(cam["state"], "attached")
        self.assertEqual(cam["model"], "D435")
        self.assertEqual(cam["driver"], "sim")
        self.assertIs(cam["streaming"], False)
        self.assertEqual(cam["serial"], c1.call("device.info")["serial"])
        self.assertEqual(st["scenes"], {"total": 0, "recording": 0, "complete": 0, "failed": 0,
                                        "rejected": 0})
        self.assertIsInstance(st["jobs"]["running"], int)
        self.assertIsInstance(st["jobs"]["queued"], int)
        self.assertIsNone(st["recording"])
        self.assertEqual(st["clients"], 2)
        c2.close()
        poll_clients = lambda: c1.call("daemon.status")["clients"] == 1
        rsdtest.poll_until(poll_clients, what="clients to drop to 1 after a disconnect")
        # uptime advances
        up = st["uptime_s"]
        rsdtest.poll_until(lambda: c1.call("daemon.status")["uptime_s"] > up, what="uptime_s to grow")

        self.record(d, frames=2, label="s")
        st = c1.call("daemon.status")
        self.assertEqual(st["scenes"], {"total": 1, "recording": 0, "complete": 1, "failed": 0,
                                        "rejected": 0})
        self.assertIsNone(st["recording"])

        res = self.assertCtl(d.rsdctl("status", json_out=True))
        self.assertIsInstance(res.json, dict, repr(res))
        self.assertEqual(res.json["pid"], d.pid)
        self.assertEqual(res.json["version"], project_version())
        self.assertCtl(d.rsdctl("status"))


class Determinism(RsdTestCase):
    """rsdd --help: equal --sim-seed values give byte-identical recordings."""

    def frames_of(self, seed):
        d = self.start_daemon(seed=seed)
        sid, _, _, _ = self.record(d, frames=6, label="seed")
        out = {r["sequence"]: (bytes(r["depth_png"]), bytes(r["color_png"]))
               for r in db_query(d.db, "SELECT sequence, depth_png, color_png FROM frames "
                                 "WHERE scene_id = ?", (sid,))}
        d.stop()
        return out

    def test_same_seed_same_bytes(self):
        a, b, c = self.frames_of(7), self.frames_of(7), self.frames_of(8)
        # compare stream frames (sequence): storage may have skipped different ones
        common = sorted(set(a) & set(b))
        self.assertGreaterEqual(len(common), 2, (sorted(a), sorted(b)))
        for q in common:
            self.assertTrue(a[q] == b[q], "two daemons with --sim-seed 7 recorded different "
                            "bytes for stream frame %d" % q)
        q = sorted(set(a) & set(c))[0]
        self.assertNotEqual(a[q][0], c[q][0], "--sim-seed 7 and 8 recorded identical depth")


if __name__ == "__main__":
    rsdtest.main()
