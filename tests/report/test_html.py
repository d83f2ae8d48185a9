"""The self-contained HTML builder: one file, no external references, escaping,
required captions, numbering, resolvable contents links, atomic writes."""

from __future__ import annotations

import base64
import io
import os
import re

import numpy as np
import pytest
from PIL import Image

from ahs.report import html as report_html
from ahs.report.html import Report


def _png(rng: np.random.Generator, w: int = 40, h: int = 30) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


def _full_report(rng: np.random.Generator) -> tuple[Report, list[bytes]]:
    pngs = [_png(rng), _png(rng, 64, 16)]
    rep = Report("Evaluation <draft>", subtitle="subject 3 & 4")
    a = rep.section("Depth residuals")
    a.paragraph("Rendered minus observed, see http://example.org for nothing.")
    a.figure(pngs[0], caption="Residual of frame 12.", alt="residual map")
    sub = a.section("Per frame")
    sub.table(["frame", "median (mm)"], [[1, 2.5], [2, 3.25]], caption="Medians.")
    b = rep.section("Timings", anchor="timings")
    b.figure(pngs[1], caption="Stage timings.", alt="bar chart of timings")
    b.details("Configuration", {"seed": 1, "noise": "kinect_v1"})
    return rep, pngs


def test_one_file_with_no_external_references(tmp_path, rng):
    rep, pngs = _full_report(rng)
    out = rep.write(tmp_path / "report.html")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.html"]
    doc = out.read_text(encoding="utf-8")
    for pattern in (r'src="http', r'href="http', r"<link\b", r"<script\b", r"url\(",
                    r"@import", r'src="(?!data:)', r'href="(?!#)'):
        assert not re.search(pattern, doc, re.I), pattern
    srcs = re.findall(r'<img src="data:image/png;base64,([^"]+)"', doc)
    assert [base64.b64decode(s) for s in srcs] == pngs
    # Plain-text URLs stay text.
    assert "http://example.org" in doc


def test_every_anchor_link_points_to_an_id_and_toc_lists_sections(rng):
    rep, _ = _full_report(rng)
    doc = rep.render()
    ids = re.findall(r'\sid="([^"]+)"', doc)
    assert len(ids) == len(set(ids)), "duplicate ids"
    hrefs = re.findall(r'href="#([^"]*)"', doc)
    assert hrefs and set(hrefs) <= set(ids)
    toc = re.search(r'<nav id="contents".*?</nav>', doc, re.S).group(0)
    assert re.findall(r'href="#([^"]+)"', toc) == ["depth-residuals", "per-frame", "timings"]
    assert '<span class="secnum">1.1</span>Per frame' in toc
    assert "<h3><span" in doc  # the subsection is one level deeper


def test_captions_and_alt_text_are_required(rng):
    sec = Report("r").section("s")
    png = _png(rng)
    for bad in ("", "   ", None):
        with pytest.raises(ValueError):
            sec.figure(png, caption=bad, alt="x")  # type: ignore[arg-type]
        with pytest.raises(ValueError):
            sec.table(["a"], [[1]], caption=bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        sec.figure(png, caption="c", alt=" ")
    with pytest.raises(ValueError):
        sec.figure(b"GIF89a not a png", caption="c", alt="a")


def test_figure_from_path(tmp_path, rng):
    png = _png(rng)
    (tmp_path / "f.png").write_bytes(png)
    rep = Report("r")
    rep.section("s").figure(tmp_path / "f.png", caption="From a file.", alt="noise")
    doc = rep.render()
    assert base64.b64encode(png).decode() in doc
    assert 'width="40" height="30"' in doc


def test_table_escapes_formats_and_aligns():
    rep = Report("r")
    rep.section("s").table(
        ["name", "error (mm)", "n", "ratio"],
        [["<script>alert(1)</script>", 4.12345, 8, 0.123456],
         ["b & c", float("nan"), 10, None]],
        caption="Errors < 5 mm.", formats={"error (mm)": ".2f"}, float_format=".3g")
    doc = rep.render()
    assert "<script>" not in doc
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in doc
    assert "b &amp; c" in doc and "Errors &lt; 5 mm." in doc
    assert '<td class="num">4.12</td>' in doc  # column format
    assert '<td class="num">0.123</td>' in doc  # default format
    assert '<td class="num">8</td>' in doc  # ints as they are
    assert '<td class="num na">\u2014</td>' in doc  # NaN
    assert '<th scope="col" class="num">error (mm)</th>' in doc
    assert '<th scope="col">name</th>' in doc  # text column stays left-aligned


@pytest.mark.parametrize("kwargs", [
    {"rows": [[1, 2], [3]]},  # ragged
    {"rows": [[1, 2]], "formats": {"nope": ".2f"}},  # unknown column
    {"rows": [[1, 2]], "formats": {1: ".2q"}},  # bad spec
    {"rows": [[1, 2]], "float_format": "%d"},
])
def test_table_rejects_bad_input(kwargs):
    sec = Report("r").section("s")
    with pytest.raises(ValueError):
        sec.table(["a", "b"], caption="c", **kwargs)


def test_paragraph_and_details_are_escaped():
    rep = Report("r")
    sec = rep.section("s")
    sec.paragraph("<b>bold</b> & more\n\nnext")
    sec.details("versions <x>", "numpy <2 & scipy")
    sec.details("config", {"b": [1, 2], "a": "<v>"})
    doc = rep.render()
    assert "<b>bold</b>" not in doc
    assert "<p>&lt;b&gt;bold&lt;/b&gt; &amp; more</p>\n<p>next</p>" in doc
    assert "<summary>versions &lt;x&gt;</summary><pre>numpy &lt;2 &amp; scipy</pre>" in doc
    # JSON: indented, keys sorted, escaped.
    assert '{\n  &quot;a&quot;: &quot;&lt;v&gt;&quot;,\n  &quot;b&quot;: [' in doc


def test_figures_and_tables_numbered_in_document_order(rng):
    rep = Report("r")
    first, second = rep.section("First"), rep.section("Second")
    # Content added to the later section first must still number after.
    second.figure(_png(rng), caption="Later figure.", alt="b")
    second.table(["x"], [[1]], caption="Later table.")
    first.figure(_png(rng), caption="Earlier figure.", alt="a")
    first.table(["x"], [[1]], caption="Earlier table.")
    doc = rep.render()
    assert doc.index("Figure 1.</span> Earlier figure.") < doc.index("Figure 2.</span> Later figure.")
    assert "Table 1.</span> Earlier table." in doc and "Table 2.</span> Later table." in doc


def test_anchors_are_unique_and_validated():
    rep = Report("r")
    a, b = rep.section("Results"), rep.section("Results")
    assert a.anchor == "results" and b.anchor == "results-2"
    rep.section("Custom", anchor="my-anchor")
    with pytest.raises(ValueError):
        rep.section("Again", anchor="my-anchor")
    with pytest.raises(ValueError):
        rep.section("Bad", anchor="1 has spaces")
    with pytest.raises(ValueError):
        rep.section("Reserved", anchor="contents")
    with pytest.raises(ValueError):
        rep.section("   ")
    assert rep.section("2024 results").anchor[0].isalpha()


def test_atomic_write_leaves_no_temp_files(tmp_path, rng, monkeypatch):
    rep, _ = _full_report(rng)
    target = tmp_path / "report.html"
    rep.write(target)
    rep.write(target)  # overwrite in place
    assert [p.name for p in tmp_path.iterdir()] == ["report.html"]
    mask = os.umask(0o022)
    os.umask(mask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~mask
    before = target.read_bytes()

    def boom(path):
        raise OSError("disk full")

    # A failure half-way through the write keeps the old report and cleans up.
    monkeypatch.setattr(report_html, "set_default_mode", boom)
    rep.section("More").paragraph("x")
    with pytest.raises(OSError, match="disk full"):
        rep.write(target)
    assert [p.name for p in tmp_path.iterdir()] == ["report.html"]
    assert target.read_bytes() == before


def test_broken_internal_link_is_caught():
    # The builder cannot produce one, so poke a dangling anchor into a section's TOC.
    rep = Report("r")
    sec = rep.section("s")
    sec.anchor = "elsewhere"  # the TOC would link to #elsewhere ...
    orig = sec._render

    def render_with_old_id(out, number, counters):
        orig(out, number, counters)
        out[:] = [line.replace('id="elsewhere"', 'id="s"') for line in out]  # ... but no such id

    sec._render = render_with_old_id  # type: ignore[method-assign]
    with pytest.raises(RuntimeError, match="elsewhere"):
        rep.render()


def test_the_posterior_table_shows_the_calibrated_interval_and_says_so(tmp_path):
    import json

    from ahs.infer.calibration import gaussian_stats
    from ahs.report.build import posterior_section
    from ahs.report.html import Report

    fit = tmp_path / "fit"
    (fit / "posterior").mkdir(parents=True)
    raw = gaussian_stats(70.0, 0.3) | {"in90": False}
    wide = gaussian_stats(70.5, 2.0) | {"in90": True}
    doc = {"walkers": 32, "iterations": 100, "tau_max": 10.0, "long_enough": True,
           "quantities": {"digit2_mm": {"mcmc": raw, "laplace": raw, "calibrated": wide, "truth": 72.0}},
           "calibration": {"method": "discrepancy", "file": "default: posterior_calibration_both.json"}}
    (fit / "posterior" / "summary.json").write_text(json.dumps(doc))
    rep = Report("t")
    posterior_section(rep.section("p"), fit)
    html = rep.render()
    assert f"{wide['q95']:.4g}" in html and f"{raw['q95']:.4g}" not in html
    assert "calibrated interval" in html and "posterior_calibration_both.json" in html
    doc["calibration"] = {"method": "none", "why": "ahs ships no calibration for --method render fits"}
    (fit / "posterior" / "summary.json").write_text(json.dumps(doc))
    rep = Report("t")
    posterior_section(rep.section("p"), fit)
    html = rep.render()
    assert f"{raw['q95']:.4g}" in html and "Not calibrated" in html and "--method render" in html
