"""The data terms: residuals as documented, every derivative against central differences."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from ahs.fit import energy as en
from ahs.fit.data_terms import (Silhouettes, data_term, model_to_data_term, normal_term, robust_kernel,
                                sample_surface)
from ahs.model.hand import load_hand


def _fd(fn, x, h):
    """Central differences of fn (array out) over every entry of x: (out.size, x.size)."""
    cols = []
    for i in range(x.size):
        e = np.zeros(x.size)
        e[i] = h
        cols.append(((fn((x.ravel() + e).reshape(x.shape)) - fn((x.ravel() - e).reshape(x.shape))) / (2 * h)).ravel())
    return np.stack(cols, axis=1)


@pytest.fixture(scope="module")
def surface():
    """Six correspondences on the left template's limit surface, posed by a random
    perturbation of the control mesh (metres)."""
    hand = load_hand("left")
    em = en.EnergyModel.from_hand(hand)
    rng = np.random.default_rng(5)
    n = 6
    face = rng.integers(0, len(em.support), n)
    uv = rng.uniform(0.15, 0.35, (n, 2))  # inside the patch: u, v, 1 - u - v > 0
    X = hand.template.vertices + rng.normal(0, 1e-3, hand.template.vertices.shape)
    return em, face, uv, X


def _by_point(J, R):
    """Per-point blocks J (n, R, K, 3) (of one point's rows on its own support) or
    (n, R, 2) (on its own patch coordinates) laid out as the dense (n R, n K 3) or
    (n R, n 2) matrix that differences over all the supports' entries give."""
    n, w = J.shape[0], int(np.prod(J.shape[2:]))
    out = np.zeros((n * R, n * w))
    for p in range(n):
        out[R * p:R * (p + 1), w * p:w * (p + 1)] = J[p].reshape(R, w)
    return out


def _at(em, face, uv, X, second=True):
    b = en.surface_basis(em, face, uv, second=True)
    return b, sample_surface(b, X[b.cols], second=second)


@pytest.mark.parametrize("kernel", ["cauchy", "geman_mcclure", "l2"])
def test_data_term_is_the_robust_point_residual_with_exact_derivatives(surface, kernel):
    em, face, uv, X = surface
    b, s = _at(em, face, uv, X)
    rng = np.random.default_rng(1)
    pts = s.S + rng.normal(0, 4e-3, s.S.shape)  # some beyond the 3 mm kernel width
    kw = dict(length_unit=100.0, sigma=0.3, kernel=kernel, weight=2.0)
    r, JX, Juv = data_term(pts, s, **kw)
    e = 100.0 * (pts - s.S)
    rho, _, _ = robust_kernel(np.sum(e * e, axis=1), 0.3, kernel)
    np.testing.assert_allclose(np.sum(r * r, axis=1), 2.0 * rho, rtol=1e-12)  # |r_n|^2 = lambda rho(s_n)
    Xc = X[b.cols]

    def of_x(xc):
        return data_term(pts, sample_surface(b, xc), **kw)[0]

    num = _fd(of_x, Xc, 1e-7)  # (n*3, n*K*3): each row depends on its own support only
    np.testing.assert_allclose(_by_point(JX, 3), num, atol=1e-6 * np.abs(num).max())

    def of_uv(u):
        return data_term(pts, _at(em, face, u, X)[1], **kw)[0]

    num = _fd(of_uv, uv, 1e-7)
    np.testing.assert_allclose(_by_point(Juv, 3), num, atol=1e-6 * np.abs(num).max())


def test_normal_term_is_the_unit_normal_residual_with_exact_derivatives(surface):
    em, face, uv, X = surface
    b, s = _at(em, face, uv, X)
    rng = np.random.default_rng(2)
    obs = rng.normal(size=(len(face), 3))
    obs /= np.linalg.norm(obs, axis=1, keepdims=True)
    r, JX, Juv = normal_term(obs, s, weight=0.1)
    c = np.cross(s.Su, s.Sv)
    np.testing.assert_allclose(r, np.sqrt(0.1) * (obs - c / np.linalg.norm(c, axis=1, keepdims=True)), rtol=1e-12)

    def of_x(xc):
        return normal_term(obs, sample_surface(b, xc, second=True), weight=0.1, jacobian=False)[0]

    num = _fd(of_x, X[b.cols], 1e-7)
    np.testing.assert_allclose(_by_point(JX, 3), num, atol=1e-6 * np.abs(num).max())

    def of_uv(u):
        return normal_term(obs, _at(em, face, u, X)[1], weight=0.1, jacobian=False)[0]

    num = _fd(of_uv, uv, 1e-7)
    np.testing.assert_allclose(_by_point(Juv, 3), num, atol=1e-6 * np.abs(num).max())
    # Without second derivatives there is no Jacobian to give.
    with pytest.raises(ValueError, match="second derivatives"):
        normal_term(obs, sample_surface(b, X[b.cols], second=False), weight=0.1)


def _silhouettes(H=40, W=50):
    inside = np.zeros((1, H, W), bool)
    inside[0, 10:30, 15:35] = True
    idx = ndimage.distance_transform_edt(~inside[0], return_distances=False, return_indices=True)
    nearest = np.moveaxis(idx, 0, -1)[None].astype(np.int16)
    depth = np.zeros((1, H, W), np.float32)
    depth[0, :, :8] = 0.45  # an observed surface on the left: occupied, not free space
    return Silhouettes(60.0, 60.0, 25.0, 20.0, inside, nearest, np.array([True]), depth)


@pytest.mark.parametrize("sigma_px", [0.0, 3.0])
def test_model_to_data_term_pulls_outside_samples_to_the_mask(sigma_px):
    sil = _silhouettes()
    rng = np.random.default_rng(3)
    n, K = 40, 4
    Xc = np.column_stack([rng.uniform(-0.15, 0.15, n * K), rng.uniform(-0.12, 0.12, n * K),
                          rng.uniform(0.35, 0.5, n * K)]).reshape(n, K, 3)
    w = rng.dirichlet(np.ones(K), n)
    x = np.einsum("nk,nkd->nd", w, Xc)
    kw = dict(weight=10.0, occupied_m=0.02, sigma_px=sigma_px)
    k, r, JX = model_to_data_term(x, w, sil, 0, **kw)
    u, v = 60.0 * x[:, 0] / x[:, 2] + 25.0, 60.0 * x[:, 1] / x[:, 2] + 20.0
    ci, ri = np.clip(np.floor(u).astype(int), 0, 49), np.clip(np.floor(v).astype(int), 0, 39)
    outside = ~sil.inside[0, ri, ci]
    # Over the observed surface at 0.45 m: outside only well in front of it (free space).
    outside &= ~((sil.depth[0, ri, ci] > 0) & (sil.depth[0, ri, ci] < x[:, 2] + 0.02))
    np.testing.assert_array_equal(k, np.flatnonzero(outside))
    assert 5 < len(k) < n
    if sigma_px == 0:  # plain: the pixel offset to the nearest mask pixel's centre
        q = sil.nearest[0, ri[k], ci[k]]
        want = np.sqrt(10.0 / n) * np.stack([u[k] - q[:, 1] - 0.5, v[k] - q[:, 0] - 0.5], axis=1)
        np.testing.assert_allclose(r, want, rtol=1e-12)

    def of_x(xc):
        kk, rr, _ = model_to_data_term(np.einsum("nk,nkd->nd", w, xc), w, sil, 0, jacobian=False, **kw)
        assert np.array_equal(kk, k)  # the differences stay inside the same pixels
        return rr

    num = _fd(of_x, Xc, 1e-8)
    ana = np.zeros_like(num)
    for i, p in enumerate(k):
        for rr in range(2):
            ana[2 * i + rr, (p * K * 3):((p + 1) * K * 3)] = JX[i, rr].ravel()
    np.testing.assert_allclose(ana, num, atol=1e-6 * np.abs(num).max())


def test_model_to_data_term_with_every_sample_inside_has_no_rows():
    sil = _silhouettes()
    x = np.array([[0.0, 0.0, 0.4], [0.01, 0.0, 0.4]])  # project to the centre of the mask
    k, r, JX = model_to_data_term(x, np.ones((2, 1)), sil, 0, weight=10.0)
    assert len(k) == 0 and r.shape == (0, 2) and JX.shape == (0, 2, 1, 3)
