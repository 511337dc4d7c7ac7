#!/usr/bin/python3
"""Scripted motion and lighting disturbances (--sim-disturb motion@20+5,lighting@60+4):
the recording completes, the touched frames carry flags bit 0, and frames_flagged counts
at least those."""
import sys

sys.dont_write_bytecode = True
import unittest

import rsdtest
from rsdtest import (RsdTestCase, db_frame_blobs, db_frames, db_scene, decode_color_png,
                     summarize)

DISTURBED = set(range(20, 25)) | set(range(60, 64))
FRAMES = 80


class Disturbance(RsdTestCase):
    def check_scene(self, d, c, sid, got):
        s = c.call("scene.get", {"id": sid})
        self.assertEqual(s["state"], "complete", s)
        self.assertEqual(s["frames"], FRAMES)
        sc = db_scene(d.db, sid)
        self.assertEqual(sc["state"], "complete")
        self.assertEqual(sc["frames_stored"], FRAMES)
        rows = db_frames(d.db, sid)
        self.assertEqual([r["idx"] for r in rows], list(range(FRAMES)))
        flagged = sorted(r["idx"] for r in rows if r["flags"] & 1)
        self.assertEqual(flagged, sorted(DISTURBED), "frames with flags bit 0")
        self.assertGreaterEqual(sc["frames_flagged"], len(DISTURBED), sc)
        self.assertLessEqual(sc["frames_flagged"], FRAMES)
        self.assertEqual(s["frames_flagged"], sc["frames_flagged"])
        last = [m["params"] for m in got if m.get("method") == "scene.progress"][-1]
        self.assertEqual(last["frames"], FRAMES)
        self.assertGreaterEqual(last["flagged"], len(DISTURBED), "live 'flagged' count: %r" % last)
        # scene.frame reports the same flags
        for idx in (0, 19, 20, 24, 25, 60, 63, 64):
            res, _ = c.call_with_attachments("scene.frame", {"id": sid, "index": idx})
            self.assertEqual(res["flags"] & 1, 1 if idx in DISTURBED else 0, "frame %d: %r" % (idx, res))
        return rows

    def color(self, d, sid, idx):
        return decode_color_png(db_frame_blobs(d.db, sid, idx)[1]).astype(rsdtest.np.float64)

    def test_motion_and_lighting(self):
        d = self.start_daemon(extra_args=["--sim-disturb", "motion@20+5,lighting@60+4"])
        c = self.client(d)
        sid, _, _, got = self.record(d, frames=FRAMES, label="disturbed")
        self.check_scene(d, c, sid, got)
        # the disturbances are visible in the colour images
        np = rsdtest.np
        quiet = np.abs(self.color(d, sid, 11) - self.color(d, sid, 10)).mean()
        light = np.abs(self.color(d, sid, 61) - self.color(d, sid, 59)).mean()
        motion = np.abs(self.color(d, sid, 22) - self.color(d, sid, 18)).mean()
        self.assertGreater(light, quiet * 2 + 0.5, "lighting change not visible (%.2f vs %.2f)"
                           % (light, quiet))
        self.assertGreater(motion, quiet * 2 + 0.5, "motion not visible (%.2f vs %.2f)"
                           % (motion, quiet))
        # frame indices count from the start of each recording's stream: a second recording
        # is disturbed at the same frames
        sid2, _, _, got2 = self.record(d, frames=FRAMES, label="disturbed-again")
        self.check_scene(d, c, sid2, got2)

    def test_undisturbed_has_no_flags(self):
        d = self.start_daemon()
        c = self.client(d)
        sid, _, _, got = self.record(d, frames=40)
        rows = db_frames(d.db, sid)
        self.assertEqual([r["idx"] for r in rows if r["flags"] & 1], [])
        self.assertEqual(db_scene(d.db, sid)["frames_flagged"], 0,
                         "a static undisturbed scene with flagged frames")


if __name__ == "__main__":
    rsdtest.main()
