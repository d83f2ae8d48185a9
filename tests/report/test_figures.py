"""Report figures: the diverging colour map's perceptual properties and encoding,
PNGs that decode at sensible sizes, residual statistics and the t interval."""

from __future__ import annotations

import io
import math

import colour
import numpy as np
import pytest
from PIL import Image

from ahs.report import figures as F
from ahs.study.summary import mean_ci

D65 = colour.CCS_ILLUMINANTS["CIE 1931 2 Degree Standard Observer"]["D65"]


def _lab(rgb: np.ndarray) -> np.ndarray:
    """sRGB (display encoded) -> Lab with colour-science directly, not via the module."""
    return colour.XYZ_to_Lab(colour.sRGB_to_XYZ(rgb, illuminant=D65), illuminant=D65)


def _decode(png: bytes) -> Image.Image:
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    im = Image.open(io.BytesIO(png))
    im.load()
    return im


@pytest.mark.parametrize("n", [256, 255, 11])
def test_diverging_map_is_symmetric_in_lightness(n):
    cmap = F.diverging_colormap(n)
    rgb = np.asarray(cmap.colors)
    assert rgb.shape == (n, 3)
    assert rgb.min() >= 0.0 and rgb.max() <= 1.0
    L = _lab(rgb)[:, 0]
    np.testing.assert_allclose(L, L[::-1], atol=1.0)
    mid = {n // 2, (n - 1) // 2}
    assert int(np.argmax(L)) in mid
    # Lightness rises strictly towards the middle on both sides.
    assert np.all(np.diff(L[: (n + 1) // 2]) > 0) and np.all(np.diff(L[n // 2:]) < 0)
    # The ends are a blue and a red.
    assert rgb[0, 2] > rgb[0, 0] and rgb[-1, 0] > rgb[-1, 2]


def test_diverging_map_is_srgb_encoded():
    rgb = np.asarray(F.diverging_colormap(255).colors)
    lab0 = _lab(rgb[0])
    assert lab0[0] == pytest.approx(F.DIVERGING_L_END, abs=0.5)
    mid = _lab(rgb[127])
    assert mid[0] == pytest.approx(F.DIVERGING_L_MID, abs=0.5)
    assert abs(mid[1]) < 0.5 and abs(mid[2]) < 0.5  # neutral middle
    # Had the map stored linear RGB, reading it as sRGB would give a much darker end.
    xyz = colour.Lab_to_XYZ(lab0, illuminant=D65)
    linear = colour.XYZ_to_sRGB(xyz, illuminant=D65, apply_cctf_encoding=False)
    assert not np.allclose(linear, rgb[0], atol=0.02)
    assert _lab(np.clip(linear, 0, 1))[0] < F.DIVERGING_L_END - 10
    # The module's own inverse agrees with colour-science.
    np.testing.assert_allclose(F.srgb_to_lab(rgb[:3]), _lab(rgb[:3]), atol=1e-9)


def test_residual_stats_counts():
    obs = np.zeros((4, 5))
    ren = np.zeros((4, 5))
    obs[0, :] = 500.0  # 5 observed
    ren[0, :3] = [502.0, 497.0, 510.0]  # 3 overlapping: residuals +2, -3, +10
    ren[1, :2] = 600.0  # 2 rendered only
    obs[2, 0] = np.nan  # NaN counts as no measurement
    s = F.residual_stats(obs, ren)
    assert (s["n_overlap"], s["n_observed"], s["n_rendered"]) == (3, 5, 5)
    assert s["median_abs_mm"] == pytest.approx(3.0)
    assert s["mean_residual_mm"] == pytest.approx(3.0)
    assert s["frac_rendered_only"] == pytest.approx(2 / 5)  # of the model's pixels
    assert s["frac_observed_only"] == pytest.approx(2 / 5)  # of the measured pixels
    ren[1, :2] = 0.0
    assert F.residual_stats(obs, ren)["frac_rendered_only"] == 0.0
    empty = F.residual_stats(np.zeros((2, 2)), np.zeros((2, 2)))
    assert empty["n_overlap"] == 0 and math.isnan(empty["median_abs_mm"])
    assert empty["frac_rendered_only"] == 0.0 and empty["frac_observed_only"] == 0.0
    with pytest.raises(ValueError):
        F.residual_stats(np.zeros((2, 2)), np.zeros((2, 3)))


def _depth_pair(rng: np.random.Generator, h: int = 48, w: int = 64) -> tuple[np.ndarray, np.ndarray]:
    yy, xx = np.mgrid[:h, :w]
    disc = (xx - w / 2) ** 2 + (yy - h / 2) ** 2 < (h / 3) ** 2
    obs = np.where(disc, 500.0 + rng.normal(0.0, 3.0, (h, w)), 0.0)
    ren = np.where(np.roll(disc, 3, axis=1), 503.0, 0.0)
    return obs, ren


def test_depth_comparison_figure_decodes_and_is_reproducible(rng):
    obs, ren = _depth_pair(rng)
    png = F.depth_comparison_figure(obs, ren, residual_limit_mm=5.0, stem="frame_0001")
    im = _decode(png)
    w, h = im.size
    assert 800 <= w <= 2500 and 250 <= h <= 1200
    assert w > 2 * h  # three panels side by side
    assert F.depth_comparison_figure(obs, ren, residual_limit_mm=5.0, stem="frame_0001") == png
    # Nothing valid at all still draws (empty scale, "no overlap").
    _decode(F.depth_comparison_figure(np.zeros((10, 12)), np.zeros((10, 12))))
    with pytest.raises(ValueError):
        F.depth_comparison_figure(obs, ren, residual_limit_mm=0.0)
    with pytest.raises(ValueError):
        F.depth_comparison_figure(obs, ren[:, :-1])


def test_curve_estimate_and_bar_figures_decode(rng):
    hist = {"lifted": list(100.0 * 0.5 ** np.arange(8)),
            "icp": [100.0, 80.0, 0.0, 60.0, float("nan"), 50.0]}  # 0 / NaN are skipped
    pngs = [F.convergence_figure(hist, ylabel="energy (mm\u00b2)")]
    groups = {m: {f"{s} mm": _ci(rng.normal(5 + s + k, 1.0, 6))
                  for s in (0, 2, 5)} for k, m in enumerate(("lifted", "icp", "linear"))}
    groups["icp"].pop("5 mm")  # a method may miss a category
    pngs.append(F.accuracy_figure(groups, ylabel="joint error (mm)",
                                  title="95 % CI over 6 subjects", xlabel="noise (mm)"))
    pngs.append(F.bar_figure({"segment": 0.2, "fit": 3.5, "posterior": float("nan")},
                             ylabel="wall-clock time (s)", title="Timings",
                             errors={"fit": (3.0, 4.1)}))
    for png in pngs:
        w, h = _decode(png).size
        assert 400 <= w <= 2000 and 300 <= h <= 1200
    with pytest.raises(ValueError):
        F.convergence_figure({})
    with pytest.raises(ValueError):
        F.accuracy_figure({"m": {"a": (5.0, 6.0, 7.0)}}, ylabel="y", title="mean outside")


def test_sequential_colours():
    v = np.array([2.0, 4.0, np.nan, 3.0])
    cols, lo, hi = F.sequential_colours(v)
    assert cols.shape == (4, 3) and (lo, hi) == (2.0, 4.0)
    assert cols.min() >= 0.0 and cols.max() <= 1.0
    L = _lab(cols)[:, 0]
    assert L[0] < L[3] < L[1]  # viridis: lightness rises with the value
    np.testing.assert_allclose(cols[2], cols[0])  # NaN gets the lowest colour
    cols2, lo2, hi2 = F.sequential_colours(v, limits=(0.0, 2.0))
    assert (lo2, hi2) == (0.0, 2.0)
    np.testing.assert_allclose(cols2[0], cols2[1])  # both at or above the top


def _ci(x):
    c = mean_ci(x)
    return c["mean"], c["lo"], c["hi"]
