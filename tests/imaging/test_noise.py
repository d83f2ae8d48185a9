"""Noise models: determinism, the documented laws, quantisation, dropouts, edges."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from ahs.imaging.camera import Intrinsics, ray_directions
from ahs.imaging.noise import NOISE_PRESETS, NoiseModel, add_noise, noise_preset, quantise_depth

INTR = Intrinsics(320, 240, 260.0, 260.0, 160.0, 120.0, 1.0)
FINE = replace(INTR, depth_unit_mm=0.125)


def wall(z: float, tilt_deg: float = 0.0, intr: Intrinsics = INTR) -> tuple[np.ndarray, np.ndarray]:
    """Analytic depth and normals of a plane through (0, 0, z) tilted about the y axis."""
    t = math.radians(tilt_deg)
    n = np.array([math.sin(t), 0.0, -math.cos(t)])
    r = ray_directions(intr)
    depth = (n @ np.array([0.0, 0.0, z])) / (r @ n)
    return depth, np.broadcast_to(n, r.shape).copy()


def test_deterministic_for_a_seed():
    depth, normals = wall(1.0, 30.0)
    m = noise_preset("kinect_v1")
    a = add_noise(depth, INTR, m, 42, normals)
    b = add_noise(depth, INTR, m, np.random.default_rng(42), normals)
    c = add_noise(depth, INTR, m, 43, normals)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 1e-3


def test_none_is_identity():
    depth, normals = wall(1.0, 20.0)
    np.testing.assert_array_equal(add_noise(depth, INTR, NOISE_PRESETS["none"], 0, normals), depth)


@pytest.mark.parametrize("preset,z", [("kinect_v1", 0.6), ("kinect_v1", 1.5), ("kinect_v1", 3.0),
                                      ("kinect_v2", 1.0), ("sr300", 0.4), ("sr300", 1.0)])
def test_axial_statistics_on_a_flat_wall(preset, z):
    m = replace(noise_preset(preset), quantise=False, dropout_base_prob=0.0)
    depth, normals = wall(z)
    noisy = add_noise(depth, INTR, m, 1, normals)
    valid = noisy > 0
    assert valid.mean() > 0.99
    res = (noisy - depth)[valid]
    sigma = float(m.axial_sigma(z, 0.0))
    # Axis-near incidence angles are < 20 deg here; the angle term adds < 1 %.
    tol = 0.05 if m.axial_corr_px else 0.02  # correlated noise: fewer independent samples
    assert abs(res.std() / sigma - 1) < tol, (res.std(), sigma)
    assert abs(res.mean()) < 4 * sigma / math.sqrt(valid.sum() / (1 + 12 * m.axial_corr_px**2))


def test_nguyen_law_values():
    m = noise_preset("kinect_v1")
    # sigma_z(z) = 0.0012 + 0.0019 (z - 0.4)^2 m (Nguyen et al. 2012) at normal incidence.
    np.testing.assert_allclose(m.axial_sigma([0.4, 1.0, 2.0], 0.0),
                               [0.0012, 0.0012 + 0.0019 * 0.36, 0.0012 + 0.0019 * 2.56])
    # The angle term 0.0001/sqrt(z) theta^2/(pi/2-theta)^2 at 60 deg: 4x.
    th = math.radians(60)
    np.testing.assert_allclose(m.axial_sigma(1.0, th),
                               0.0012 + 0.0019 * 0.36 + 0.0001 * th**2 / (math.pi / 2 - th) ** 2)
    np.testing.assert_allclose(m.lateral_sigma_px(th), 0.8 + 0.035 * th / (math.pi / 2 - th))
    # SR300 is smaller at hand distance.
    assert noise_preset("sr300").axial_sigma(0.5) < m.axial_sigma(0.5) / 2


def test_quantisation():
    depth, normals = wall(0.8, 40.0, FINE)
    m = NoiseModel(quantise=True)
    q = add_noise(depth, FINE, m, 0, normals)
    steps = q / FINE.depth_unit_m
    np.testing.assert_allclose(steps, np.rint(steps), atol=1e-6)
    assert np.abs(q - depth).max() <= 0.5 * FINE.depth_unit_m + 1e-12
    # Kinect v1 disparity steps: depth levels f b / (k / 8), error <= half a disparity step.
    fb = 580 * 0.075
    z = np.linspace(0.5, 4.0, 2001)
    zq = quantise_depth(z, 1.0, fb, 0.125)
    half_step = z**2 / fb * 0.0625 * 1.01 + 0.0005
    assert (np.abs(zq - z) <= half_step).all()
    assert len(np.unique(zq[z > 3.5])) < 30  # ~4 cm steps beyond 3.5 m
    assert (quantise_depth(np.zeros(3), 1.0) == 0).all()


def test_dropouts_increase_with_incidence_angle():
    narrow = Intrinsics(320, 240, 600.0, 600.0, 160.0, 120.0, 1.0)  # +-15 deg field of view
    m = NoiseModel(dropout_base_prob=0.01, dropout_angle_deg=70.0, dropout_width_deg=4.0)
    rates = []
    for tilt in (0.0, 40.0, 60.0, 70.0, 72.0):
        depth, normals = wall(1.0, tilt, narrow)
        assert (depth > 0).all()
        out = add_noise(depth, narrow, m, 5, normals)
        rates.append(float((out == 0).mean()))
    assert all(b > a for a, b in zip(rates, rates[1:])), rates
    assert rates[0] < 0.02 and 0.3 < rates[3] < 0.7 and rates[-1] > 0.55
    # Normals estimated from the depth image give the same rate (border pixels aside).
    depth, _ = wall(1.0, 72.0, narrow)
    est = add_noise(depth, narrow, m, 5)
    assert abs((est[1:-1, 1:-1] == 0).mean() - rates[-1]) < 0.02


def step_scene():
    """A near card (0.6 m) in front of a wall (1.2 m); returns depth and card mask."""
    depth = np.full((INTR.height, INTR.width), 1.2)
    card = np.zeros_like(depth, bool)
    card[80:160, 100:220] = True
    depth[card] = 0.6
    return depth, card


def test_flying_pixels_only_at_discontinuities():
    depth, card = step_scene()
    m = NoiseModel(flying_pixel_prob=0.6)
    out = add_noise(depth, INTR, m, 9, np.broadcast_to([0, 0, -1.0], depth.shape + (3,)))
    mixed = out != depth
    assert mixed.sum() > 100 and ((out[mixed] > 0.6) & (out[mixed] < 1.2)).all()
    # Every mixed pixel touches the card's boundary.
    from scipy import ndimage
    boundary = ndimage.binary_dilation(card) & ~ndimage.binary_erosion(card)
    assert boundary[mixed].all()
    assert 0.4 < mixed.sum() / boundary.sum() < 0.8  # ~60 % of the edge pixels


def test_lateral_jitter_moves_edges_only():
    depth, card = step_scene()
    m = NoiseModel(lateral_px=1.0)
    out = add_noise(depth, INTR, m, 2, np.broadcast_to([0, 0, -1.0], depth.shape + (3,)))
    changed = out != depth
    from scipy import ndimage
    near_edge = (ndimage.binary_dilation(card, iterations=5)
                 & ~ndimage.binary_erosion(card, iterations=5))
    assert changed.sum() > 200 and near_edge[changed].all()
    assert set(np.unique(out)) <= {0.6, 1.2}  # nearest-neighbour: no new values


def test_edge_dropout_and_range_clipping():
    depth, card = step_scene()
    m = NoiseModel(edge_dropout_prob=1.0, min_depth_m=0.7, max_depth_m=4.0)
    out = add_noise(depth, INTR, m, 0, np.broadcast_to([0, 0, -1.0], depth.shape + (3,)))
    assert (out[card] == 0).all()  # 0.6 m is below the range
    from scipy import ndimage
    ring = ndimage.binary_dilation(card) & ~card
    assert (out[ring] == 0).all()  # the far side of the discontinuity is shadowed
    assert (out[~ndimage.binary_dilation(card, iterations=2)] == 1.2).all()


def test_model_validation():
    with pytest.raises(ValueError):
        NoiseModel(flying_pixel_prob=1.5)
    with pytest.raises(ValueError):
        NoiseModel(min_depth_m=2.0, max_depth_m=1.0)
    with pytest.raises(ValueError):
        NoiseModel(lateral_px=-1.0)
    with pytest.raises(KeyError, match="known"):
        noise_preset("kinect_v9")
