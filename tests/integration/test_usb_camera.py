#!/usr/bin/python3
"""The real rsdd (--camera auto, its libusb driver) on an emulated D435: rsd-usbemu
(tests/usbemu/) serves the camera under umockdev to rsdd as a child process, and the test
drives the daemon with rsdctl and JSON-RPC as the simulator tests do.

- the camera enumerates: device.info / rsdctl device info show the D435, its serial and
  firmware from the HW monitor and its calibration (not the per-model defaults);
- rsdctl scene record stores a scene (424x240@30) whose frames are the emulated scene;
- injected faults (ERR, missing EOF, FID toggle mid-frame, short frame, STALL) are dropped,
  never stored, and the recording completes;
- unplug mid-recording fails the scene with a camera reason, the daemon keeps serving;
  plug brings the camera back without a restart and a recording succeeds;
- a USB 2.1 link with interfaces held by uvcvideo: the reduced mode table, detach, record;
- a D415 with the mainline 'Z16 ' GUID and UVC 1.1;
- frames in several payloads each (ending in a short packet, or exactly filling their
  transfer), with faults;

- --camera auto with no camera connected fails clearly;
- the colour stream failing mid-recording: the recording completes.

Skipped (77) when rsd-usbemu was not built (no umockdev) or when rsdd has no USB driver.
"""
import sys

sys.dont_write_bytecode = True

import os
import re
import socket
import subprocess
import time
import unittest

import rsdtest
from rsdtest import (NO_CAMERA, RsdTestCase, db_frame_count, db_frames,
                     db_scene, decode_color_png, decode_depth_png, poll_until, summarize)

USBEMU = os.path.join(rsdtest.BUILD_DIR, "tests", "usbemu", "rsd-usbemu")
SERIAL = "838212073161"          # tests/usbemu/d435_model.c
FIRMWARE = "5.12.7.100"
BASELINE_MM = 50.17
POISON = 0xFADE                  # RSD_D435_POISON: a faulted frame's marker pixels
W, H, FPS = 424, 240, 30
FX_424 = 0.4972 * 424            # the emulated unit's rect_params entry for 424x240


def usb_driver_missing():
    """Why rsdd cannot drive a USB camera (from its --help), or None."""
    try:
        out = subprocess.run([rsdtest.RSDD, "--help"], capture_output=True, text=True,
                             timeout=20).stdout
    except (OSError, subprocess.TimeoutExpired) as e:
        return "rsdd --help failed: %s" % e
    if "libusb" not in out or re.search(r"(?i)no usb (camera )?driver", out):
        return "rsdd --help shows no USB camera driver"
    return None


class EmuDaemon(rsdtest.Daemon):
    """rsdd --camera auto as the child of rsd-usbemu; emu() sends harness commands."""

    def __init__(self, emu_args=(), **kw):
        super().__init__(model=None, seed=None, width=None, **kw)
        self.control = os.path.join(self.dir, "usbemu.sock")
        self.emu_args = list(emu_args)

    def command(self):
        cmd = [USBEMU, "--control", self.control] + self.emu_args + ["--", rsdtest.RSDD,
               "--socket", self.sock, "--db", self.db, "--camera", "auto"]
        if self.verbose:
            cmd.append("--verbose")
        return cmd + self.extra_args

    def emu(self, *words):
        line = " ".join(str(w) for w in words)
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.settimeout(rsdtest.T_RPC)
        try:
            s.connect(self.control)
            s.sendall(line.encode() + b"\n")
            s.shutdown(socket.SHUT_WR)
            data = b""
            while not data.endswith(b"\n"):
                chunk = s.recv(4096)
                if not chunk:
                    break
                data += chunk
        finally:
            s.close()
        reply = data.decode().strip()
        if not reply.startswith("usbemu: ok"):
            raise AssertionError("rsd-usbemu %r: %r" % (line, reply))
        return reply

    def emu_stats(self, stream="depth"):
        reply = self.emu("stats", stream)
        return {k: int(v) for k, v in re.findall(r"(\w+)=(\d+)", reply)}


class UsbCamera(RsdTestCase):
    def start_emu(self, emu_args=(), **kw):
        d = EmuDaemon(emu_args=emu_args, **kw)
        self._daemons.append(d)
        self.addCleanup(self._cleanup_daemon, d)
        d.start()
        return d

    def record_with_faults(self, d, frames, label, injected):
        """A recording during which, once it has begun, the camera sends the faults
        {kind: count}; it must complete. Returns the scene id."""
        with d.client() as ev:
            ev.call("events.subscribe", {"topics": ["scene"]})
            sid = ev.call("scene.record", {"frames": frames, "label": label, "width": W, "height": H,
                                           "fps": FPS})["scene_id"]
            got = ev.collect_until(lambda m: m.get("method") == "scene.progress"
                                   and m["params"].get("scene_id") == sid, rsdtest.T_RECORD)
            for kind, n in injected.items():
                d.emu("fault", kind, n)
            got += ev.collect_until(lambda m: m.get("method") == "scene.state"
                                    and m["params"].get("scene_id") == sid
                                    and m["params"].get("state") != "recording", rsdtest.T_RECORD)
        end = [m["params"] for m in got if m.get("method") == "scene.state"][-1]
        self.assertEqual(end["state"], "complete", "%r\n%s" % (end, summarize(got)))
        return sid

    def check_frames(self, d, sid, n, w=W, h=H, min_color=0.5):
        """The stored frames are whole frames of the emulated scene, none from a fault."""
        self.assertEqual(db_frame_count(d.db, sid), n)
        self.assertEqual([r["idx"] for r in db_frames(d.db, sid)], list(range(n)))
        rows = rsdtest.db_query(d.db, "SELECT idx, depth_png, color_png FROM frames "
                                "WHERE scene_id = ? ORDER BY idx", (sid,))
        with_color = sum(1 for r in rows if r["color_png"])
        # colour is paired with depth when both arrive in time; a frame may go without (the
        # first; many on a slow host with frames in many transfers)
        self.assertGreaterEqual(with_color, int(n * min_color), "only %d of %d frames have colour"
                                % (with_color, n))
        for r in rows:
            idx, depth_png, color_png = r["idx"], bytes(r["depth_png"]), r["color_png"]
            z = decode_depth_png(depth_png)
            self.assertEqual(z.shape, (h, w))
            self.assertFalse((z == POISON).any(),
                             "frame %d of scene %d holds a faulted frame's marker pixels" % (idx, sid))
            # the box at 0.9 m in the middle, the plane from ~2.0 m (top) to ~1.2 m (bottom)
            box = z[int(0.45 * h):int(0.65 * h), int(0.45 * w):int(0.55 * w)]
            valid = box[box > 0]
            self.assertGreater(valid.size, box.size // 2, "frame %d: box mostly invalid" % idx)
            self.assertLess(abs(float(rsdtest.np.median(valid)) - 900), 15, "frame %d: box depth" % idx)
            top = z[2:6, w // 2 + 60:w // 2 + 80]
            self.assertLess(abs(float(rsdtest.np.median(top[top > 0])) - 2000), 40, "frame %d: top" % idx)
            # the left invalid band (f*B/z, ~5 px at 2 m)
            self.assertTrue((z[:, 0] == 0).all(), "frame %d: no invalid band at the left edge" % idx)
            if color_png:
                c = decode_color_png(bytes(color_png)).astype(int)
                self.assertEqual(c.shape, (h, w, 3))
                bx = c[int(0.5 * h), int(0.5 * w)]
                bg = c[int(0.1 * h), int(0.1 * w)]
                self.assertGreater(bx[0], bx[1] + 40, "frame %d: the box should be red, %r" % (idx, bx))
                self.assertGreater(bg[2], bg[0], "frame %d: the wall should be bluish, %r" % (idx, bg))

    # ---------------------------------------------------------------------------------

    def test_enumerates_and_records(self):
        d = self.start_emu()
        c = self.client(d)
        st = c.call("daemon.status")
        self.assertEqual(st["camera"]["state"], "attached", st)
        self.assertEqual(st["camera"]["driver"], "usb", st)
        info = c.call("device.info")
        self.assertEqual(info["model"], "D435", info)
        self.assertEqual(info["serial"], SERIAL, info)
        self.assertEqual(info["firmware"], FIRMWARE, info)
        self.assertEqual(info["driver"], "usb", info)
        self.assertEqual(info["usb_bcd"], 0x0320, info)
        self.assertIs(info["attached"], True)
        self.assertIs(info["calibration_default"], False, "calibration not read from the unit: %r" % info)
        self.assertAlmostEqual(info["baseline_m"], BASELINE_MM / 1000, delta=1e-5)
        self.assertAlmostEqual(info["depth_scale"], 0.001, delta=1e-9)
        modes = {(m["width"], m["height"], m["fps"]) for m in info["modes"]}
        for m in [(424, 240, 30), (424, 240, 6), (848, 480, 30), (848, 480, 90), (1280, 720, 30),
                  (640, 480, 15)]:
            self.assertIn(m, modes, "mode %r missing from %r" % (m, sorted(modes)))
        self.assertNotIn((1280, 720, 90), modes)
        dm = info["default_mode"]
        self.assertEqual((dm["width"], dm["height"], dm["fps"]), (848, 480, 30))
        intr = {(i["width"], i["height"]): i for i in info["intrinsics"]}
        self.assertIn((424, 240), intr)
        self.assertAlmostEqual(intr[(424, 240)]["fx"], FX_424, delta=0.05)

        res = d.rsdctl("device", "info")
        self.assertCtl(res)
        self.assertIn("D435", res.stdout)
        self.assertIn(SERIAL, res.stdout)
        self.assertIn(FIRMWARE, res.stdout)

        before = d.emu_stats()
        res = d.rsdctl("scene", "record", "--frames", 20, "--label", "emu", "--width", W,
                       "--height", H, "--fps", FPS)
        self.assertCtl(res)
        lst = c.call("scene.list", {"label": "emu"})["scenes"]
        self.assertEqual(len(lst), 1, lst)
        sid = lst[0]["id"]
        s = c.call("scene.get", {"id": sid})
        self.assertEqual(s["state"], "complete", s)
        self.assertEqual(s["camera"]["serial"], SERIAL)
        self.assertEqual(s["camera"]["driver"], "usb")
        self.assertEqual((s["intrinsics"]["width"], s["intrinsics"]["height"]), (W, H))
        self.assertAlmostEqual(s["intrinsics"]["fx"], FX_424, delta=0.05)
        self.check_frames(d, sid, 20)
        after = d.emu_stats()
        self.assertGreaterEqual(after["frames"] - before["frames"], 20, (before, after))
        self.assertEqual(after["interval_us"], 33333, after)
        # device timestamps (PTS): increasing, 33 ms apart (more where a slow host, e.g. under
        # ASan, had no transfer waiting and the frame was lost)
        ts = [r["timestamp_ms"] for r in db_frames(d.db, sid)]
        gaps = sorted(b - a for a, b in zip(ts, ts[1:]))
        self.assertTrue(all(g > 20 for g in gaps), "frame timestamps %r" % ts)
        self.assertLess(abs(gaps[len(gaps) // 2] - 33.3), 8, "frame timestamps %r" % ts)

        # the daemon is still healthy and the camera idle
        st = c.call("daemon.status")
        self.assertEqual(st["camera"]["state"], "attached")
        self.assertIsNone(st["recording"])

        # controls go to the camera (XU emitter, laser power, exposure; PU gain) and are read back
        res = c.call("device.set_controls", {"emitter_on": True, "laser_power_mw": 210, "exposure_us": 12000,
                                             "gain": 32})
        want = {"emitter_on": True, "laser_power_mw": 210, "exposure_us": 12000, "gain": 32}
        self.assertEqual(res["controls"], want)
        self.assertEqual(c.call("device.info")["controls"], want)
        self.assertCallFails(c, "device.set_controls", {"laser_power_mw": 9999}, rsdtest.INVALID_PARAMS)
        self.assertEqual(c.call("device.info")["controls"], want, "a refused value changed nothing")
        sid3, _, _, _ = self.record(d, frames=5, label="controls", width=W, height=H, fps=FPS)
        self.assertEqual(c.call("scene.get", {"id": sid3})["controls"], want)

    def test_faults_are_dropped(self):
        d = self.start_emu()
        c = self.client(d)
        before = d.emu_stats()
        injected = {"err": 2, "noeof": 1, "fid": 2, "short": 2, "stall": 1}
        sid = self.record_with_faults(d, 60, "faults", injected)
        after = d.emu_stats()
        for kind, n in injected.items():
            self.assertEqual(after[kind] - before[kind], n,
                             "the camera did not send every %s fault during the recording: %r"
                             % (kind, after))
        self.assertGreaterEqual(after["stalled_urbs"] - before["stalled_urbs"], 1)
        # the 7 faulted frames (and the one a missing EOF runs into, which here is itself the
        # next fault's) are never stored: no marker pixels, and the camera sent them all
        self.check_frames(d, sid, 60)
        self.assertGreaterEqual(after["frames"] - before["frames"], 60 + 7, (before, after))

        # counted, by reason, in device.info's "stream" (the driver's counters of the last
        # stream): every faulted frame was dropped for what was wrong with it
        info = c.call("device.info")
        st = info["stream"]["depth"]
        why = st["dropped_by_reason"]
        self.assertGreaterEqual(why["err"], injected["err"], st)
        # a FID toggle mid-frame ends the frame early: counted as fid_toggle, or as short when
        # the frame's EOF came first (the driver's reasons)
        self.assertGreaterEqual(why["fid_toggle"] + why["short"], injected["fid"] + injected["short"], st)
        self.assertGreaterEqual(st["dropped"], sum(v for k, v in injected.items() if k != "stall"), st)
        self.assertEqual(st["dropped"], sum(why.values()), st)
        self.assertGreaterEqual(info["stream"]["stalls"], 1, info["stream"])
        self.assertGreaterEqual(info["stream"]["delivered"], 60, info["stream"])
        # the stall was recovered by clearing the halt (the recording went on)
        self.assertGreater(after["clear_halts"], before["clear_halts"], (before, after))

        # streaming still works afterwards
        sid2, final, _, _ = self.record(d, frames=10, label="after-faults", width=W, height=H, fps=FPS)
        self.check_frames(d, sid2, 10)

    def test_unplug_mid_recording_and_replug(self):
        d = self.start_emu()
        c = self.client(d)
        other = self.client(d)
        c.call("events.subscribe", {"topics": ["scene", "camera"]})
        sid = c.call("scene.record", {"frames": 300, "label": "unplugged", "width": W, "height": H,
                                      "fps": FPS})["scene_id"]
        got = c.collect_until(lambda m: m.get("method") == "scene.progress"
                              and m["params"].get("scene_id") == sid
                              and m["params"].get("frames", 0) >= 10, rsdtest.T_RECORD)
        d.emu("unplug")
        got += c.collect_until(lambda m: m.get("method") == "scene.state"
                               and m["params"].get("scene_id") == sid
                               and m["params"].get("state") != "recording", rsdtest.T_RECORD)
        end = [m["params"] for m in got if m.get("method") == "scene.state"][-1]
        self.assertEqual(end["state"], "failed", "%r\n%s" % (end, summarize(got)))
        self.assertRegex(end["reason"] or "", r"(?i)camera|unplug|detach|disconnect|device", end)
        poll_until(lambda: other.call("daemon.status")["camera"]["state"] == "detached",
                   what="daemon.status to say detached")
        if not any(m.get("method") == "camera.state" and m["params"].get("state") == "detached"
                   for m in got):
            got += c.collect_until(lambda m: m.get("method") == "camera.state"
                                   and m["params"].get("state") == "detached", rsdtest.T_RPC)
        # the daemon keeps serving; no camera to record with
        self.assertCallFails(other, "scene.record", {"frames": 5}, NO_CAMERA)
        n = db_frame_count(d.db, sid)
        self.assertGreater(n, 0)
        self.assertLess(n, 300)
        self.assertEqual(db_scene(d.db, sid)["state"], "failed")
        self.assertEqual([r["idx"] for r in db_frames(d.db, sid)], list(range(n)))
        self.check_frames(d, sid, n)

        d.emu("plug")
        got = c.collect_until(lambda m: m.get("method") == "camera.state"
                              and m["params"].get("state") == "attached", rsdtest.T_RECORD)
        cam = [m["params"] for m in got if m.get("method") == "camera.state"]
        self.assertEqual(cam[-1]["serial"], SERIAL)
        self.assertEqual(cam[-1]["model"], "D435")
        st = other.call("daemon.status")
        self.assertEqual(st["camera"]["state"], "attached", st)
        self.assertEqual(other.call("device.info")["firmware"], FIRMWARE)
        sid2, final, _, _ = self.record(d, frames=20, label="after-replug", width=W, height=H, fps=FPS)
        self.check_frames(d, sid2, 20)
        self.assertTrue(d.alive(), "rsdd exited")

    def test_multi_payload_frames(self):
        """Frames in 16000-byte payloads (each ends with a short packet), faults among them."""
        self.multi_payload(16000)

    def test_multi_payload_frames_packet_multiple(self):
        """Payloads of exactly dwMaxPayloadTransferSize = 16384 = 16 x wMaxPacketSize: each
        fills its transfer with no short packet, which ends the payload all the same (as
        uvcvideo reads it: a payload also ends on reaching dwMaxPayloadTransferSize)."""
        self.multi_payload(16384)

    def multi_payload(self, size):
        d = self.start_emu(emu_args=["--payload-size", str(size)])
        # depth only (every colour frame has ERR): with frames in many transfers a slow host
        # (ASan) pairs colour rarely, and sparse colour trips the recorder bug that
        # test_colour_drops_out shows
        d.emu("fault", "err", 1000000, "color")
        sid, final, _, _ = self.record(d, frames=15, label="multi", width=W, height=H, fps=FPS,
                                       timeout=10)
        self.check_frames(d, sid, 15, min_color=0)
        before = d.emu_stats()
        self.assertGreaterEqual(before["payloads"], 13 * before["frames"] - 13, before)
        injected = {"err": 1, "noeof": 1, "fid": 1, "short": 1}
        sid = self.record_with_faults(d, 30, "multi-faults", injected)
        after = d.emu_stats()
        for kind, n in injected.items():
            self.assertEqual(after[kind] - before[kind], n, after)
        self.check_frames(d, sid, 30, min_color=0)

    def test_colour_drops_out(self):
        """The colour stream fails after its first good frames (every later colour frame has
        ERR, so depth frames arrive without colour): the recording still ends, complete. (It
        found a recorder bug: colour frames held for the motion reference blocked the
        colour-less ones behind them, in index order, until every later frame was dropped.)"""
        d = self.start_emu()
        d.emu("fault", "err", 1000000, "color", "after", 2)
        sid, final, _, _ = self.record(d, frames=30, label="no-colour", width=W, height=H,
                                       fps=FPS, timeout=15, expect=None)
        self.assertEqual(final["state"], "complete", final)
        self.check_frames(d, sid, 30, min_color=0)

    def test_auto_without_a_camera(self):
        """--camera auto with no D4xx connected: rsdd says so and exits non-zero (it never
        falls back to the simulator)."""
        d = EmuDaemon(emu_args=["--unplugged"])
        self._daemons.append(d)
        self.addCleanup(self._cleanup_daemon, d)
        d.start(wait_ready=False)
        rc = d.wait(rsdtest.T_START)
        self.assertNotEqual(rc, 0, d.log())
        self.assertFalse(d.notify.has("READY=1"))
        self.assertRegex(d.log(), r"(?i)no realsense|no .*camera|not found", d.log())

    def test_d415_mainline_guid_uvc11(self):
        """A D415 with the mainline 'Z16 ' depth GUID and UVC 1.1 (34-byte probe control)."""
        d = self.start_emu(emu_args=["--d415", "--z16", "--uvc", "0x0110"])
        c = self.client(d)
        info = c.call("device.info")
        self.assertEqual(info["model"], "D415", info)
        self.assertEqual(info["serial"], "821312060044", info)
        self.assertIs(info["calibration_default"], False, info)
        self.assertAlmostEqual(info["baseline_m"], 0.05493, delta=1e-5)
        dm = info["default_mode"]
        self.assertEqual((dm["width"], dm["height"], dm["fps"]), (1280, 720, 30))
        intr = {(i["width"], i["height"]): i for i in info["intrinsics"]}
        self.assertAlmostEqual(intr[(424, 240)]["fx"], 0.7366 * 424, delta=0.05)
        sid, final, _, _ = self.record(d, frames=10, label="d415", width=W, height=H, fps=FPS)
        self.check_frames(d, sid, 10)

    def test_usb2_link_with_uvcvideo_bound(self):
        d = self.start_emu(emu_args=["--usb2", "--uvcvideo"])
        c = self.client(d)
        info = c.call("device.info")
        self.assertEqual(info["usb_bcd"], 0x0210, info)
        modes = {(m["width"], m["height"], m["fps"]) for m in info["modes"]}
        self.assertNotIn((848, 480, 30), modes, "848x480 on a USB2 link")
        self.assertIn((1280, 720, 6), modes)
        self.assertNotIn((1280, 720, 30), modes)
        self.assertIn((424, 240, 30), modes)
        sid, final, _, _ = self.record(d, frames=10, label="usb2", width=W, height=H, fps=FPS)
        self.check_frames(d, sid, 10)
        # the depth function was taken from uvcvideo (claiming it bound fails with EBUSY)
        st = dict(re.findall(r"(\w+)=(\S+)", d.emu("state")))
        self.assertEqual(int(st["bound"], 16) & 0x3, 0, st)


if __name__ == "__main__":
    if not os.access(USBEMU, os.X_OK):
        print("SKIP: %s not built (needs umockdev: apt-get install umockdev libumockdev-dev "
              "libglib2.0-dev, then reconfigure)" % USBEMU, file=sys.stderr)
        sys.exit(rsdtest.SKIP_EXIT)
    why = usb_driver_missing()
    if why:
        print("SKIP: %s" % why, file=sys.stderr)
        sys.exit(rsdtest.SKIP_EXIT)
    rsdtest.main(needs_imaging=True, watchdog_s=float(os.environ.get("RSD_TEST_WATCHDOG_S", "280")))
