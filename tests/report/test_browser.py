"""Headless-Chromium checks of written reports (skipped where there is no Chromium)."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from ahs.report.browser import check_html, find_chromium, print_pdf, screenshot
from ahs.report.html import Report

pytestmark = pytest.mark.skipif(find_chromium() is None,
                                reason="no chromium / chromium-browser / google-chrome on PATH")


def _png(rng: np.random.Generator, w: int, h: int) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


@pytest.fixture
def report_file(tmp_path, rng):
    rep = Report("Browser check")
    a = rep.section("Figures")
    a.paragraph("Two embedded figures.")
    a.figure(_png(rng, 120, 80), caption="Noise, 120 x 80 px.", alt="noise image one")
    sub = a.section("More figures")
    sub.figure(_png(rng, 60, 60), caption="Noise, 60 x 60 px.", alt="noise image two")
    rep.section("Tables").table(["k", "v"], [["a", 1.5]], caption="A table.")
    return rep.write(tmp_path / "report.html")


def test_written_report_passes(report_file):
    res = check_html(report_file)
    assert res.images_total == 2 and res.images_loaded == 2
    assert res.links_total == 3  # the contents: Figures, More figures, Tables
    assert res.broken_images == [] and res.broken_links == [] and res.external_resources == []
    assert res.ok


def test_broken_page_is_reported(tmp_path):
    # present.png exists beside the page, but a self-contained report must not need it.
    Image.new("RGB", (8, 8), "red").save(tmp_path / "present.png")
    page = tmp_path / "broken.html"
    page.write_text(
        '<!DOCTYPE html><html><head><meta charset="utf-8"><title>b</title></head><body>'
        '<h1 id="real">x</h1><img src="missing.png" alt="a"><img src="present.png" alt="b">'
        '<a href="#real">ok</a><a href="#nowhere">dangling</a>'
        '<a href="https://example.org/">external</a></body></html>', encoding="utf-8")
    res = check_html(page)
    assert not res.ok
    assert res.images_total == 2 and res.images_loaded == 0
    assert res.broken_images == ["missing.png", "present.png"]
    assert res.links_total == 3
    assert res.broken_links == ["#nowhere", "https://example.org/"]


def test_screenshot_and_pdf(report_file, tmp_path):
    png = screenshot(report_file, tmp_path / "shot.png", width=800, height=600)
    with Image.open(png) as im:
        assert im.size == (800, 600)
        # Not a blank page: the heading and figures put dark pixels on it.
        assert np.asarray(im.convert("L")).min() < 100
    pdf = print_pdf(report_file, tmp_path / "report.pdf")
    assert pdf.read_bytes()[:5] == b"%PDF-"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.html", "report.pdf", "shot.png"]
