#!/usr/bin/python3
"""The noise-model report (client/report.c) in a real browser: tests/unit/test_report writes
its sample page, headless Chromium renders it, and reportcheck.check_report() verifies that
the sections, the history line and the error maps show up in the screenshot. Then the same
page, broken on purpose, must fail those checks, so they are known to bite.

    test_report_render.py [PATH/TO/test_report]    (default $RSD_BUILD_DIR/tests/unit/test_report)

Skipped (exit 77) without /usr/bin/chromium (Debian package chromium) or python3-pil.
RSD_TEST_KEEP=1 keeps the page and the screenshots.
"""
import sys

sys.dont_write_bytecode = True

import os
import shutil
import subprocess
import tempfile
import unittest

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

CHROMIUM = "/usr/bin/chromium"
SKIP_EXIT = 77
SOURCE_DIR = os.path.abspath(os.environ.get("RSD_SOURCE_DIR") or os.path.join(HERE, "..", ".."))
BUILD_DIR = os.path.abspath(os.environ.get("RSD_BUILD_DIR") or os.path.join(SOURCE_DIR, "build"))
GENERATOR = os.path.join(BUILD_DIR, "tests", "unit", "test_report")
KEEP = os.environ.get("RSD_TEST_KEEP") == "1"


class ReportRender(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.mkdtemp(prefix="rsd-report-")
        cls.html = os.path.join(cls.tmp, "report.html")
        p = subprocess.run([GENERATOR, cls.html], stdout=subprocess.PIPE, stderr=subprocess.PIPE, timeout=120)
        if p.returncode != 0 or not os.path.isfile(cls.html):
            raise AssertionError("%s %s failed (%d):\n%s" % (GENERATOR, cls.html, p.returncode,
                                                              p.stderr.decode("utf-8", "replace")[-3000:]))
        with open(cls.html, encoding="utf-8") as f:
            cls.page = f.read()

    @classmethod
    def tearDownClass(cls):
        if KEEP:
            print("kept %s" % cls.tmp, file=sys.stderr)
        else:
            shutil.rmtree(cls.tmp, ignore_errors=True)

    def variant(self, name, page):
        path = os.path.join(self.tmp, name + ".html")
        with open(path, "w", encoding="utf-8") as f:
            f.write(page)
        return path

    def with_css(self, css):
        return self.page.replace("</style>", css + "\n</style>", 1)

    def test_sample_report_renders(self):
        info = reportcheck.check_report(self.html, os.path.join(self.tmp, "report.png"))
        self.assertGreater(info["size"][1], 2000, "a report with every section is long")
        self.assertEqual(len(info["maps"]), 2)
        self.assertGreater(info["history"]["expected"], 0)
        # The sample maps have both ends of the colour ramp.
        for m in info["maps"]:
            self.assertGreater(m["screen"]["red"], 0.02, m)
        self.assertGreater(info["maps"][0]["screen"]["blue"], 0.02, info["maps"][0])
        self.assertGreater(info["maps"][1]["screen"]["blue"], 0.05, info["maps"][1])

    def test_screenshot_command(self):
        out = os.path.join(self.tmp, "cli.png")
        p = subprocess.run([os.path.join(SOURCE_DIR, "scripts", "report-screenshot"), self.html, out,
                            "--width", "1000"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, timeout=300)
        self.assertEqual(p.returncode, 0, p.stderr.decode("utf-8", "replace"))
        from PIL import Image
        with Image.open(out) as im:
            self.assertEqual(im.size[0], 1000)
            self.assertGreater(im.size[1], 2000)
        self.assertIn(b"1000x", p.stdout)
        p = subprocess.run([os.path.join(SOURCE_DIR, "scripts", "report-screenshot"),
                            os.path.join(self.tmp, "no-such.html"), out],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, timeout=60)
        self.assertEqual(p.returncode, 1)
        self.assertIn(b"no such file", p.stderr)

    # The checks must fail on pages that do not show what they should.

    def test_hidden_maps_are_caught(self):
        path = self.variant("hidden-maps", self.with_css("#maps img{visibility:hidden}"))
        with self.assertRaisesRegex(AssertionError, r"map 0: .* pixels on screen"):
            reportcheck.check_report(path, os.path.join(self.tmp, "hidden-maps.png"))

    def test_hidden_history_line_is_caught(self):
        path = self.variant("hidden-line", self.with_css("#history-chart polyline,#history-chart circle"
                                                         "{visibility:hidden}"))
        with self.assertRaisesRegex(AssertionError, r"history chart: \d+ pixels of its line colour"):
            reportcheck.check_report(path, os.path.join(self.tmp, "hidden-line.png"))

    def test_missing_section_is_caught(self):
        path = self.variant("no-tables", self.page.replace('<section id="tables">', '<section id="tabels">'))
        with self.assertRaisesRegex(AssertionError, r"sections missing .*tables"):
            reportcheck.check_report(path, os.path.join(self.tmp, "no-tables.png"))

    def test_blank_page_is_caught(self):
        # Every section still in the DOM, nothing drawn.
        path = self.variant("blank", self.with_css("body{visibility:hidden}"))
        with self.assertRaisesRegex(AssertionError, r"screenshot looks blank"):
            reportcheck.check_report(path, os.path.join(self.tmp, "blank.png"))

if __name__ == "__main__":
    args = sys.argv[1:]
    if args and not args[0].startswith("-"):
        GENERATOR = os.path.abspath(args.pop(0))
    if not os.access(CHROMIUM, os.X_OK):
        print("SKIP: %s is not installed (Debian package chromium; scripts/setup installs it)" % CHROMIUM,
              file=sys.stderr)
        sys.exit(SKIP_EXIT)
    try:
        import reportcheck
    except ImportError as e:
        print("SKIP: cannot import reportcheck (python3-pil missing?): %s" % e, file=sys.stderr)
        sys.exit(SKIP_EXIT)
    if not os.access(GENERATOR, os.X_OK):
        print("FAIL: not built: %s" % GENERATOR, file=sys.stderr)
        sys.exit(1)
    unittest.main(argv=[sys.argv[0]] + args, verbosity=2)
