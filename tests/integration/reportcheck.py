"""Checks that a noise-model report (client/report.c) renders: what the page says should be
visible shows up in a real browser's screenshot.

    check_report(html_path, out_png) -> dict

renders html_path with headless Chromium (scripts/report-screenshot) into out_png and
checks, raising AssertionError with a message saying what is wrong:
  1. the DOM after load has the sections summary, history, diagnosis, params, calibration,
     tables and maps and the SVG history-chart;
  2. the screenshot is not blank: many colours, enough pixels off the background;
  3. colours where they belong, by counting pixels with PIL inside the boxes the browser laid
     out (measured by a script in a copy of the page):
       - the history chart: pixels of its line colour #d62728 in proportion to the length of
         the line and the number of points the chart draws in that colour (none expected when
         it draws none: no scored version);
       - each error map <img>: the share of red and of blue pixels of the decoded PNG (its
         data: URI) and of the same box in the screenshot agree.
The returned dict has the numbers behind each decision.
"""
import sys

sys.dont_write_bytecode = True

import base64
import importlib.machinery
import importlib.util
import io
import os
import re

from PIL import Image, ImageChops

SECTION_IDS = ("summary", "history", "diagnosis", "params", "calibration", "tables", "maps")
HISTORY_RGB = (0xd6, 0x27, 0x28)
COLOUR_TOLERANCE = 40

SCREENSHOT_SCRIPT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "scripts",
                                 "report-screenshot")

# Evaluated in the page after load: the boxes to count pixels in.
PROBE_JS = r"""(function () {
  function box(e) {
    var b = e.getBoundingClientRect();
    return {x: b.left + window.scrollX, y: b.top + window.scrollY, w: b.width, h: b.height};
  }
  var out = {chart: null, maps: []};
  var chart = document.getElementById('history-chart');
  if (chart) {
    var vb = chart.viewBox && chart.viewBox.baseVal, b = box(chart);
    var line = 0, points = 0, marks = 0;
    chart.querySelectorAll('*').forEach(function (e) {
      var s = getComputedStyle(e), red = 'rgb(214, 39, 40)';
      if (s.stroke !== red && s.fill !== red) return;
      marks++;
      if (e.tagName === 'polyline' || e.tagName === 'path') line += e.getTotalLength();
      if (e.tagName === 'circle') points++;
    });
    out.chart = {box: b, scale: vb && vb.width ? b.w / vb.width : 1, line: line, points: points, marks: marks};
  }
  document.querySelectorAll('#maps img').forEach(function (e) {
    out.maps.push({box: box(e), natural: [e.naturalWidth, e.naturalHeight],
                   src: (e.getAttribute('src') || '').slice(0, 64)});
  });
  return out;
})()"""


def _screenshot_module():
    loader = importlib.machinery.SourceFileLoader("report_screenshot", SCREENSHOT_SCRIPT)
    spec = importlib.util.spec_from_loader(loader.name, loader)
    mod = importlib.util.module_from_spec(spec)
    loader.exec_module(mod)
    return mod


def _count(mask):
    """Pixels set in an 'L' mask of 0/255."""
    return mask.histogram()[255]


def _red_blue(im):
    """(red, blue) pixel counts of an RGB image: the two ends of the error maps' colour ramp
    (ColorBrewer RdBu, compare.c), well clear of its near-white middle and the grey of
    unscored pixels."""
    r, g, b = im.split()
    red = ImageChops.multiply(ImageChops.subtract(r, b).point(lambda v: 255 if v > 60 else 0),
                              ImageChops.subtract(r, g).point(lambda v: 255 if v > 40 else 0))
    blue = ImageChops.multiply(ImageChops.subtract(b, r).point(lambda v: 255 if v > 60 else 0),
                               ImageChops.subtract(b, g).point(lambda v: 255 if v > 0 else 0))
    return _count(red), _count(blue)


def _near(im, rgb, tol=COLOUR_TOLERANCE):
    """Pixels of im within tol of rgb in every channel."""
    d = ImageChops.difference(im, Image.new("RGB", im.size, rgb))
    r, g, b = d.split()
    worst = ImageChops.lighter(ImageChops.lighter(r, g), b)
    return _count(worst.point(lambda v: 255 if v <= tol else 0))


def _crop(shot, box, inset):
    x0, y0 = int(round(box["x"])) + inset, int(round(box["y"])) + inset
    x1, y1 = int(round(box["x"] + box["w"])) - inset, int(round(box["y"] + box["h"])) - inset
    assert x1 > x0 and y1 > y0, "empty box %r" % (box,)
    assert x1 <= shot.size[0] and y1 <= shot.size[1], \
        "box %r lies outside the %dx%d screenshot" % (box, shot.size[0], shot.size[1])
    return shot.crop((x0, y0, x1, y1))


def _check_sections(dom):
    missing = [s for s in SECTION_IDS if not re.search(r'<section\b[^>]*\bid="%s"' % s, dom)]
    assert not missing, "sections missing from the rendered DOM: %s" % ", ".join(missing)
    assert re.search(r'<svg\b[^>]*\bid="history-chart"', dom), "no <svg id=\"history-chart\"> in the rendered DOM"


def _check_not_blank(shot):
    w, h = shot.size
    # Trailing background rows are cropped, so a page that drew nothing ends up tiny.
    assert w >= 600 and h >= 600, "screenshot looks blank: only %dx%d px after cropping the background" % (w, h)
    colours = shot.getcolors(maxcolors=1 << 20)
    n_colours = len(colours) if colours is not None else 1 << 20
    bg = shot.getpixel((0, h - 1))
    fg = _count(ImageChops.difference(shot, Image.new("RGB", shot.size, bg)).convert("L")
                .point(lambda v: 255 if v > 24 else 0))
    share = fg / float(w * h)
    assert n_colours >= 64, "screenshot looks blank: only %d colours" % n_colours
    assert share >= 0.01, "screenshot looks blank: %.2f%% of pixels differ from the background" % (100 * share)
    return {"colours": n_colours, "foreground": share}


def _check_history(shot, chart):
    assert chart is not None, "the history chart was not laid out"
    if chart["marks"] == 0:
        # Nothing drawn in the line colour (no scored version): nothing to find.
        return {"expected": 0, "pixels": _near(_crop(shot, chart["box"], 1), HISTORY_RGB)}
    s = chart["scale"]
    # The stroke is 2.5 wide, the points have radius 5 (in the SVG's units); edges blend with
    # the background, so only part of that is within the tolerance of the exact colour.
    expected = chart["line"] * s * 2.5 + chart["points"] * 3.14159 * (5 * s) ** 2
    pixels = _near(_crop(shot, chart["box"], 1), HISTORY_RGB)
    assert pixels >= max(40, 0.35 * expected), \
        "history chart: %d pixels of its line colour #d62728, expected about %.0f (line %.0f px, %d points)" % (
            pixels, expected, chart["line"] * s, chart["points"])
    assert pixels <= 3 * expected + 1000, \
        "history chart: %d pixels of #d62728, far more than the line and points (about %.0f) explain" % (
            pixels, expected)
    return {"expected": expected, "pixels": pixels}


def _decode_data_uri(page, index):
    uris = re.findall(r'<img\b[^>]*\bsrc="data:image/png;base64,([^"]*)"', page)
    assert index < len(uris), "map image %d has no data: URI in the page" % index
    return Image.open(io.BytesIO(base64.b64decode(uris[index]))).convert("RGB")


def _check_maps(shot, page, maps):
    # Only the maps section's images, in page order (the probe's order).
    start = page.find('<section id="maps"')
    section = page[start:] if start >= 0 else ""
    n_uris = len(re.findall(r'<img\b[^>]*\bsrc="data:image/png;base64,', section))
    assert n_uris == len(maps), "%d map images in the page, %d laid out" % (n_uris, len(maps))
    results = []
    for i, m in enumerate(maps):
        assert m["natural"][0] > 0 and m["natural"][1] > 0, "map image %d was not decoded by the browser" % i
        src = _decode_data_uri(section, i)
        sr, sb = _red_blue(src)
        n_src = float(src.size[0] * src.size[1])
        crop = _crop(shot, m["box"], 2)     # inside the 1 px border
        cr, cb = _red_blue(crop)
        n_crop = float(crop.size[0] * crop.size[1])
        got = {"red": cr / n_crop, "blue": cb / n_crop}
        want = {"red": sr / n_src, "blue": sb / n_src}
        for colour in ("red", "blue"):
            w_, g_ = want[colour], got[colour]
            if w_ >= 0.02:
                assert g_ >= 0.5 * w_, "map %d: %.1f%% %s pixels on screen, the image has %.1f%%" % (
                    i, 100 * g_, colour, 100 * w_)
            assert abs(g_ - w_) <= 0.05 + 0.3 * w_, \
                "map %d: %.1f%% %s pixels on screen, the image has %.1f%%" % (i, 100 * g_, colour, 100 * w_)
        results.append({"box": m["box"], "image": want, "screen": got, "red_pixels": cr, "blue_pixels": cb})
    return results


def check_report(html_path, out_png, width=1280):
    shot_mod = _screenshot_module()
    try:
        r = shot_mod.render(html_path, out_png, width=width, probe_js=PROBE_JS)
    except shot_mod.RenderError as e:
        raise AssertionError("rendering %s failed: %s" % (html_path, e))
    layout = r["layout"]
    assert "probe_error" not in layout, "the layout probe failed in the page: %s" % layout.get("probe_error")
    probe = layout.get("probe") or {}
    _check_sections(r["dom"])
    with Image.open(out_png) as im:
        shot = im.convert("RGB")
    info = {"png": out_png, "size": shot.size, "page_height": layout.get("height"), "sections": list(SECTION_IDS)}
    info.update(_check_not_blank(shot))
    info["history"] = _check_history(shot, probe.get("chart"))
    with open(html_path, encoding="utf-8", errors="replace") as f:
        page = f.read()
    info["maps"] = _check_maps(shot, page, probe.get("maps") or [])
    return info


if __name__ == "__main__":
    import json
    if len(sys.argv) != 3:
        print("usage: reportcheck.py IN.html OUT.png", file=sys.stderr)
        sys.exit(2)
    print(json.dumps(check_report(sys.argv[1], sys.argv[2]), indent=2, default=str))
