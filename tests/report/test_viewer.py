"""ahs.report.viewer and Section.mesh_view: the mesh travels in the page exactly, the
program is there once, and (where Chromium is) the view draws the mesh's colours."""

from __future__ import annotations

import base64
import json
import re

import numpy as np
import pytest

from ahs.report.html import Report
from ahs.report.viewer import colour_bar_css, mesh_view_data, sd_colours


def _sphere(n: int = 24):
    u, v = np.meshgrid(np.linspace(0, np.pi, n), np.linspace(0, 2 * np.pi, 2 * n, endpoint=False), indexing="ij")
    V = np.stack([np.sin(u) * np.cos(v), np.sin(u) * np.sin(v), np.cos(u)], -1).reshape(-1, 3)
    F = []
    for i in range(n - 1):
        for j in range(2 * n):
            a, b = i * 2 * n + j, i * 2 * n + (j + 1) % (2 * n)
            F += [[a, b, a + 2 * n], [b, b + 2 * n, a + 2 * n]]
    return 0.05 * V + [0.1, 0.2, 0.7], np.array(F)


def test_mesh_view_data_round_trips_the_mesh_normalised():
    V, F = _sphere()
    C = np.zeros((len(V), 3), np.uint8)
    C[:, 1] = 200
    d = mesh_view_data(V, F, C)
    json.dumps(d)
    P = np.frombuffer(base64.b64decode(d["positions"]), "<f4").reshape(-1, 3)
    I = np.frombuffer(base64.b64decode(d["indices"]), "<u4").reshape(-1, 3)
    K = np.frombuffer(base64.b64decode(d["colours"]), np.uint8).reshape(-1, 3)
    assert d["n"] == len(V) and np.array_equal(I, F) and np.array_equal(K, C)
    c = V.mean(axis=0)
    r = np.max(np.linalg.norm(V - c, axis=1))
    np.testing.assert_allclose(P, (V - c) / r, atol=1e-6)  # centred, in the unit ball
    with pytest.raises(ValueError, match="out of range"):
        mesh_view_data(V, F + len(V))
    with pytest.raises(ValueError, match="uint8"):
        mesh_view_data(V, F, C.astype(float))
    with pytest.raises(ValueError, match="expected"):
        mesh_view_data(V[:, :2], F)


def test_sd_colours_span_the_colormap_to_the_top():
    rgb, top = sd_colours(np.array([0.0, 0.5, 1.0, 2.0]), top=1.0)
    assert top == 1.0 and rgb.dtype == np.uint8
    assert tuple(rgb[0]) == (68, 1, 84)  # viridis' ends, as sRGB bytes
    assert tuple(rgb[2]) == tuple(rgb[3]) == (253, 231, 37)
    assert colour_bar_css().startswith("linear-gradient(to right, rgb(68,1,84) 0%")


def test_a_report_with_views_numbers_them_and_carries_the_program_once(tmp_path):
    V, F = _sphere()
    rep = Report("views")
    s = rep.section("Hands")
    s.paragraph("two views")
    a = s.mesh_view(mesh_view_data(V, F), caption="first", alt="a sphere")
    b = s.mesh_view(mesh_view_data(V, F), caption="second", alt="a sphere", legend=(colour_bar_css(), "0", "1"))
    html = rep.render()
    assert html.count("function ahsMeshView") == 1
    assert f'id="{a}-canvas"' in html and f'id="{b}-canvas"' in html
    assert "Figure 1." in html and "Figure 2." in html
    assert not re.search(r'(src|href)="(https?:)?//', html)
    assert "ahsMeshView" not in Report("none").render()  # no view, no program


def test_the_view_draws_the_mesh_in_headless_chromium(tmp_path):
    from PIL import Image

    from ahs.report.browser import find_chromium, screenshot

    if find_chromium() is None:
        pytest.skip("no chromium")
    V, F = _sphere()
    C = np.tile(np.array([[220, 40, 40]], np.uint8), (len(V), 1))  # red
    rep = Report("view")
    rep.section("Sphere").mesh_view(mesh_view_data(V, F, C), caption="a red sphere", alt="a red sphere")
    page = rep.write(tmp_path / "index.html")
    png = screenshot(page, tmp_path / "shot.png", width=900, height=1200)
    im = np.asarray(Image.open(png).convert("RGB")).astype(int)
    red = (im[..., 0] > 120) & (im[..., 1] < 90) & (im[..., 2] < 90)
    assert red.sum() > 20000, "the canvas shows no red sphere (WebGL did not draw)"
    # lit: the sphere is brighter at its centre than towards its rim
    ys, xs = np.nonzero(red)
    cy, cx = int(ys.mean()), int(xs.mean())
    rim = im[ys[np.argmax(xs)], xs.max() - 3, 0]
    assert im[cy, cx, 0] > rim
