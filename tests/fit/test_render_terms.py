"""The render energy's pixel terms: residuals as documented, derivatives against central differences."""

from __future__ import annotations

import numpy as np
import pytest

from ahs.fit.data_terms import robust_kernel
from ahs.fit.render_terms import depth_term, points_term, silhouette_term
from ahs.imaging.camera import Intrinsics


def _fd_rows(fn, h, step):
    """d fn / d h row by row: fn maps (n, 3) to (n, R); returns (n, R, 3)."""
    n = len(h)
    out = np.zeros(fn(h).reshape(n, -1).shape + (3,))
    for k in range(3):
        e = np.zeros_like(h)
        e[:, k] = step
        out[:, :, k] = ((fn(h + e) - fn(h - e)) / (2 * step)).reshape(n, -1)
    return out


@pytest.mark.parametrize("kernel", ["cauchy", "l2"])
def test_depth_term_is_truncated_and_its_derivative_is_exact(kernel):
    rng = np.random.default_rng(0)
    n = 30
    h = np.column_stack([rng.normal(0, 0.05, (n, 2)), rng.uniform(0.4, 0.6, n)])
    a = rng.normal(0, 0.3, (n, 3)) + np.array([0.0, 0.0, 1.0])  # depth linear in h: z = a . h
    z_obs = np.sum(a * h, axis=1) + rng.normal(0, 0.03, n)  # a few beyond the 2 cm truncation
    cos = rng.uniform(0.3, 1.0, n)
    kw = dict(length_unit=100.0, sigma=0.1, kernel=kernel, truncation=2.0, weight=0.7)

    def res(hh):
        return depth_term(np.sum(a * hh, axis=1), z_obs, cos, a, **kw)[0]

    r, c = depth_term(np.sum(a * h, axis=1), z_obs, cos, a, **kw)
    e = 100.0 * cos * (np.sum(a * h, axis=1) - z_obs)
    beyond = e * e >= 4.0
    assert 0 < beyond.sum() < n
    rho_tau = robust_kernel(np.array([4.0]), 0.1, kernel)[0][0]
    np.testing.assert_allclose(r[beyond] ** 2, 0.7 * rho_tau, rtol=1e-12)  # a constant: pulls nothing
    np.testing.assert_array_equal(c[beyond], 0.0)
    inside = ~beyond
    rho = robust_kernel(e[inside] ** 2, 0.1, kernel)[0]
    np.testing.assert_allclose(r[inside] ** 2, 0.7 * rho, rtol=1e-12)
    num = _fd_rows(res, h, 1e-9)[:, 0]
    np.testing.assert_allclose(c[inside], num[inside], rtol=1e-5, atol=1e-6 * np.abs(num).max())


def test_points_term_is_the_robust_point_residual_with_an_exact_derivative():
    rng = np.random.default_rng(1)
    x = rng.normal(0, 0.05, (25, 3))
    h = x + rng.normal(0, 3e-3, x.shape)
    kw = dict(length_unit=100.0, sigma=0.1, kernel="cauchy", weight=2.0)
    r, c = points_term(x, h, **kw)
    e = 100.0 * (x - h)
    np.testing.assert_allclose(np.sum(r * r, axis=1), 2.0 * robust_kernel(np.sum(e * e, axis=1), 0.1, "cauchy")[0],
                               rtol=1e-12)
    num = _fd_rows(lambda hh: points_term(x, hh, **kw)[0], h, 1e-8)
    np.testing.assert_allclose(c, num, rtol=1e-6, atol=1e-6 * np.abs(num).max())


def test_silhouette_term_is_the_projected_offset_in_sigma_units():
    intr = Intrinsics(width=640, height=480, fx=475.0, fy=476.0, cx=320.0, cy=240.0, depth_unit_mm=1.0)
    rng = np.random.default_rng(2)
    h = np.column_stack([rng.normal(0, 0.05, (20, 2)), rng.uniform(0.4, 0.6, 20)])
    t = rng.uniform(0, 400, (20, 2))
    r, c = silhouette_term(h, t, intr, sigma_px=2.0, weight=3.0)
    uv = np.column_stack([475.0 * h[:, 0] / h[:, 2] + 320.0, 476.0 * h[:, 1] / h[:, 2] + 240.0])
    np.testing.assert_allclose(r, np.sqrt(3.0) * (uv - t) / 2.0, rtol=1e-12)
    num = _fd_rows(lambda hh: silhouette_term(hh, t, intr, sigma_px=2.0, weight=3.0)[0], h, 1e-8)
    np.testing.assert_allclose(c, num, rtol=1e-6, atol=1e-6 * np.abs(num).max())
