#!/usr/bin/python3
"""Scripted motion and lighting disturbances (--sim-disturb motion@20+5,lighting@60+4):
the recording completes, the touched frames carry flags bit 0, and frames_flagged counts
at least those."""
import os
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
        self.assertEqual(s["frames_stored"], FRAMES)
        sc = db_scene(d.db, sid)
        self.assertEqual(sc["state"], "complete")
        self.assertEqual(sc["frames_stored"], FRAMES)
        rows = db_frames(d.db, sid)
        self.assertEqual([r["idx"] for r in rows], list(range(FRAMES)))
        # The script counts camera frames from the start of the recording's stream, i.e.
        # frames.sequence. When storage fell behind, frames were skipped (frames_dropped) and
        # stored indices no longer equal stream indices; then only stored frames can be checked.
        by_seq = sorted(r["sequence"] for r in rows if r["flags"] & 1)
        expected_seq = sorted(r["sequence"] for r in rows if r["sequence"] in DISTURBED)
        self.assertEqual(by_seq, expected_seq, "stream frames (sequence) with flags bit 0")
        seqs = [r["sequence"] for r in rows]
        camera_skipped = seqs != list(range(seqs[0], seqs[0] + len(seqs)))
        if camera_skipped and os.environ.get("RSD_SANITIZED") == "1":
            # under ASan+UBSan the simulator itself falls behind 30 fps and skips stream frames
            # (as a camera does on a slow host; seen: sequence 42 -> 49, and 21 -> 26 at 15 fps);
            # the flags were checked by sequence above
            sys.stderr.write("note: scene %d: the sanitized simulator skipped stream frames %r\n" % (sid, seqs))
        elif sc["frames_dropped"] == 0:
            self.assertEqual(seqs, list(range(FRAMES)))
            flagged = sorted(r["idx"] for r in rows if r["flags"] & 1)
            self.assertEqual(flagged, sorted(DISTURBED), "frames with flags bit 0")
        else:
            sys.stderr.write("note: scene %d dropped %d frames (storage behind); flags checked "
                             "by stream sequence only\n" % (sid, sc["frames_dropped"]))
        self.assertGreaterEqual(len(expected_seq), 1, "no disturbed frame was stored at all")
        self.assertGreaterEqual(sc["frames_flagged"], len(expected_seq),
                                "frames_flagged %d < %d disturbed frames stored (sequences %r)"
                                % (sc["frames_flagged"], len(expected_seq), expected_seq))
        self.assertLessEqual(sc["frames_flagged"], FRAMES)
        self.assertEqual(s["frames_flagged"], sc["frames_flagged"])
        last = [m["params"] for m in got if m.get("method") == "scene.progress"][-1]
        self.assertEqual(last["frames"], FRAMES)
        self.assertEqual(last["flagged"], sc["frames_flagged"], "final progress vs frames_flagged")
        # scene.frame reports the same flags as the database
        seq_of = {r["idx"]: r for r in rows}
        for idx in sorted({0, 19, 20, 24, 25, 60, 63, 64} | {r["idx"] for r in rows if r["flags"] & 1}):
            res, _ = c.call_with_attachments("scene.frame", {"id": sid, "index": idx})
            self.assertEqual(res["flags"], seq_of[idx]["flags"], "frame %d: %r" % (idx, res))
        return rows

    def color(self, d, sid, idx):
        return decode_color_png(db_frame_blobs(d.db, sid, idx)[1]).astype(rsdtest.np.float64)

    def test_motion_and_lighting(self):
        # 30 fps: storage keeps up even on a loaded machine, so the disturbed frames are stored
        d = self.start_daemon(fps=30, extra_args=["--sim-disturb", "motion@20+5,lighting@60+4"])
        c = self.client(d)
        sid, _, _, got = self.record(d, frames=FRAMES, label="disturbed")
        self.check_scene(d, c, sid, got)
        # the disturbances are visible in the colour images
        np = rsdtest.np
        rows = db_frames(d.db, sid)
        idx_of = {r["sequence"]: r["idx"] for r in rows}
        calm = [r["idx"] for r in rows if r["sequence"] < 20 and r["idx"] > 0]
        quiet = np.abs(self.color(d, sid, calm[-1]) - self.color(d, sid, calm[-2])).mean()
        for name, window in (("motion", range(20, 25)), ("lighting", range(60, 64))):
            hit = [idx_of[q] for q in window if q in idx_of]
            if not hit:
                continue
            ref = max(r["idx"] for r in rows if r["sequence"] < window[0])
            # the most changed of the stored frames: the object may be at the border in some
            diff = max(np.abs(self.color(d, sid, h) - self.color(d, sid, ref)).mean() for h in hit)
            self.assertGreater(diff, quiet * 2 + 0.5, "%s not visible in colour (%.2f vs %.2f)"
                               % (name, diff, quiet))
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
