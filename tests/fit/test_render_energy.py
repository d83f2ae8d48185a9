"""Render-and-compare energy: Dr.Jit per-ray derivatives and the whole Jacobian against
finite differences, and the terms' behaviour at the truth."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ahs.fit.data import prepare_data
from ahs.fit.render_energy import RenderEnergyConfig, RenderProblem, padded_rows
from ahs.fit.metrics import true_params
from ahs.fit.types import FitParams
from ahs.model.hand import load_hand
from ahs.imaging.camera import ray_directions
from ahs.imaging.render import DepthRenderer
from ahs.sensor.simulate import SimulationSpec, simulate_sequence


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    """Two noiseless simulated frames, the true parameters and a perturbed start."""
    out = tmp_path_factory.mktemp("render") / "seq"
    gt = simulate_sequence(out, SimulationSpec(subject_seed=4, motion_seed=2, frames=2, noise="none",
                                               frame_step=4), quiet=True)
    data = prepare_data(out, n_points=300)
    model = load_hand("left")
    truth = true_params(model, gt)
    rng = np.random.default_rng(7)
    core, kappa, th = truth.core, truth.kappa, truth.theta.copy()
    th[:, 6:] += rng.normal(0, 0.03, th[:, 6:].shape)
    th[:, 3:6] += rng.normal(0, 0.003, th[:, 3:6].shape)
    k2 = kappa * (1 + rng.normal(0, 0.01, kappa.shape))
    start = FitParams(core + rng.normal(0, 5e-4, core.shape), k2, th, truth.instance)
    return model, data, truth, start


def test_padded_rows_reproduce_the_matrix(rng):
    import scipy.sparse as sp

    A = sp.random(30, 20, density=0.2, random_state=3, format="csr")
    c, v = padded_rows(A)
    x = rng.normal(size=20)
    assert np.allclose(np.sum(v * x[c], axis=1), A @ x, atol=1e-14)


def test_ragged_supports_reproduce_every_triangle_corner(rng):
    """Supports.of: each triangle's entries (unique control vertices, the corners'
    weights) give its three tessellation vertices ``W X`` exactly, for any X."""
    from ahs.fit.render_energy import Supports

    tess = load_hand("left").tessellation(2)
    sup = Supports.of(tess.W, tess.triangles)
    X = rng.normal(size=(tess.W.shape[1], 3))
    Q = np.asarray(tess.W @ X)
    T = len(tess.triangles)
    assert sup.count.min() >= 3 and sup.start[-1] + sup.count[-1] == len(sup.ids)
    t = rng.integers(0, T, 200)
    for ti in t:
        a, b = sup.start[ti], sup.start[ti] + sup.count[ti]
        ids = sup.ids[a:b]
        assert len(set(ids)) == len(ids)
        corners = sup.weights_t[:, a:b] @ X[ids]  # (3, 3): the triangle's corners
        assert np.allclose(corners, Q[tess.triangles[ti]], atol=1e-12)


def test_per_ray_vertex_derivatives_match_the_analytic_form_and_differences(case):
    """Dr.Jit AD of each ray's depth w.r.t. its triangle's vertices: b_k n / (n . d),
    and central differences of the re-rendered depth away from silhouettes."""
    model, data, truth, _ = case
    tess = model.tessellation(2)
    q = tess.W @ model.pose(truth.theta[0], truth.kappa, truth.core).points
    r = DepthRenderer(data.intrinsics, 4)
    r.add_mesh("hand", q, tess.triangles)
    vj = r.vertex_jacobian("hand")
    assert len(vj) > 300
    d = ray_directions(data.intrinsics, 4).reshape(-1, 3)[vj.ray]
    cos = np.sum(vj.normal * d, 1, keepdims=True)
    analytic = vj.bary[:, :, None] * (vj.normal / cos)[:, None, :]
    # Dr.Jit works in float32: at grazing incidence (|n . d| = 0.05 makes the derivative
    # 20 times its head-on size) the AD value keeps fewer digits, so those rays are
    # compared with a tolerance scaled by 1 / |n . d|.
    tol = 2e-4 * np.abs(analytic).max() * np.maximum(1.0, 0.1 / np.abs(cos))[:, :, None]
    assert np.all(np.abs(vj.d_vertices - analytic) <= tol)
    # The depth itself is the renderer's.
    assert np.allclose(r.render().depth.ravel()[vj.ray], vj.depth, atol=1e-6)
    # Finite differences along a random affine displacement of the whole mesh (float32
    # depth: h = 0.05 mm), on rays that keep their triangle at both ends.
    rng = np.random.default_rng(1)
    v = rng.normal(size=3) + (q - q.mean(0)) @ (10.0 * rng.normal(size=(3, 3)))
    h = 5e-5
    outs = []
    for s in (+1, -1):
        r.set_vertices("hand", q + s * h * v, rebuild=True)
        outs.append(r.render())
    r.set_vertices("hand", q, rebuild=True)
    tri_p = outs[0].triangle.ravel()[vj.ray]
    tri_m = outs[1].triangle.ravel()[vj.ray]
    keep = (tri_p == vj.triangle) & (tri_m == vj.triangle)
    assert keep.mean() > 0.9  # most rays are away from silhouettes and patch edges
    fd = (outs[0].depth.ravel()[vj.ray] - outs[1].depth.ravel()[vj.ray]) / (2 * h)
    ad = np.einsum("nkd,nkd->n", vj.d_vertices, v[vj.vertex_ids])
    err = np.abs(fd - ad)[keep]
    assert np.median(err) < 2e-3 * np.abs(ad[keep]).mean() + 1e-6
    assert np.percentile(err, 95) < 2e-2 * np.abs(ad[keep]).mean() + 1e-5


@pytest.fixture(scope="module")
def problem(case):
    model, data, _, start = case
    cfg = RenderEnergyConfig(level=2)
    return RenderProblem(model, data, start, cfg), start


def _fd_check(prob, state, v, assignments, h=1e-4):
    Ep = prob.evaluate(prob.retract(state, h * v), False, assignments)["energy"]
    Em = prob.evaluate(prob.retract(state, -h * v), False, assignments)["energy"]
    return (Ep - Em) / (2 * h)


@pytest.mark.parametrize("block", ["theta", "kappa", "core", "all"])
def test_energy_gradient_matches_finite_differences(problem, block):
    """J^T r (Dr.Jit per-ray derivatives chained through W and LBS) against central
    differences of the whole energy along random directions, with the assignment of
    pixels to terms held fixed (visibility is piecewise constant)."""
    prob, start = problem
    state = prob.initial_state(start)
    ev = prob.evaluate(state, True)
    A = ev["assignments"]
    assert ev["stats"]["n_depth"] > 300 and ev["stats"]["n_points"] > 0 and ev["stats"]["n_silhouette"] > 0
    fixed = prob.evaluate(state, True, A)
    assert abs(fixed["energy"] - ev["energy"]) < 1e-3 * ev["energy"]  # float32 depth vs float64
    rng = np.random.default_rng({"theta": 1, "kappa": 2, "core": 3, "all": 4}[block])
    lay = prob.layout
    for _ in range(3):
        v = np.zeros(lay.n)
        sl = slice(0, lay.n) if block == "all" else slice(lay.offsets[block], lay.offsets[block] + lay.sizes[block])
        v[sl] = rng.normal(size=sl.stop - sl.start)
        v *= 1e-2 / np.linalg.norm(v) * np.sqrt(sl.stop - sl.start)
        fd = _fd_check(prob, state, v, A)
        exact = 2 * (fixed["J"].T @ fixed["r"]) @ v  # float64 depth derivatives
        drjit = 2 * (ev["J"].T @ ev["r"]) @ v  # Dr.Jit AD (float32) depth derivatives
        assert abs(exact - fd) <= 1e-4 * abs(fd) + 1e-6, (block, exact, fd)
        assert abs(drjit - fd) <= 2e-3 * abs(fd) + 1e-4, (block, drjit, fd)


def test_residual_jacobian_columns_match_differences(problem):
    """Per-residual check (not only the energy): J v against differences of r, on the
    render rows (the priors' rows re-solve their ARAP rotations, so only their energy
    gradient is exact; tests/fit/test_energy.py checks them with rotations held)."""
    prob, start = problem
    state = prob.initial_state(start)
    A = prob.evaluate(state, False)["assignments"]
    ev = prob.evaluate(state, True, A)
    rng = np.random.default_rng(5)
    v = rng.normal(size=prob.layout.n) * 1e-2
    h = 3e-5  # central differences' own error is O(h^2) (the ARAP core's curvature: 7e-5 at 1e-4)
    rp = prob.evaluate(prob.retract(state, h * v), False, A)["r"]
    rm = prob.evaluate(prob.retract(state, -h * v), False, A)["r"]
    n_render = len(ev["r"]) - len(prob.prior.evaluate(state, False)["r"])
    fd = ((rp - rm) / (2 * h))[:n_render]
    Jv = (ev["J"] @ v)[:n_render]
    assert n_render > 1000
    assert np.linalg.norm(Jv - fd) <= 1e-4 * np.linalg.norm(fd)


def test_truth_has_small_data_terms_and_a_perturbation_raises_them(case):
    model, data, truth, start = case
    cfg = RenderEnergyConfig(level=3)
    prob = RenderProblem(model, data, truth, cfg)
    et = prob.evaluate(prob.initial_state(truth), False)
    es = prob.evaluate(prob.initial_state(start), False)
    for term in ("depth", "points", "silhouette"):
        assert et["terms"][term] < es["terms"][term], term
    # Noiseless data, true surface at the written density: depth residuals tiny, except
    # where the true template core differs from the subject's (palm width, thickness).
    n = et["stats"]["n_depth"]
    assert et["terms"]["depth"] / n < 1.0


def test_config_validates():
    with pytest.raises(ValueError, match="stride"):
        RenderEnergyConfig(stride=0)
    with pytest.raises(ValueError, match="kernel"):
        RenderEnergyConfig(kernel="huber")
    with pytest.raises(ValueError, match="truncation"):
        RenderEnergyConfig(truncation=0)
    assert dataclasses.replace(RenderEnergyConfig(), stride=2).stride == 2


def test_matrix_free_operator_equals_the_explicit_jacobian(problem, monkeypatch):
    """J x and J^T y of the factored operator against the explicit csr Jacobian, and
    its diagonal (from all rows when a frame has at most GRAM_ROWS) exact."""
    from ahs.fit import render_energy as re_

    monkeypatch.setattr(re_, "GRAM_ROWS", 100000)
    prob, start = problem
    state = prob.initial_state(start)
    A = prob.evaluate(state, False)["assignments"]
    ex = prob.evaluate(state, "explicit", A)
    op = prob.evaluate(state, "operator", A)
    J, Op = ex["J"], op["J"]
    assert Op.shape == J.shape and np.array_equal(ex["r"], op["r"])
    rng = np.random.default_rng(11)
    # The explicit rows' pose and shape columns come from a single-precision product
    # (RenderProblem._frame_jacobian), the operator's are double: they agree to float32's
    # precision (an error in either formulation is of the order of the values).
    for _ in range(3):
        x = rng.normal(size=J.shape[1])
        y = rng.normal(size=J.shape[0])
        assert np.allclose(Op.matvec(x), J @ x, rtol=1e-5, atol=1e-5 * np.abs(J @ x).max())
        assert np.allclose(Op.rmatvec(y), J.T @ y, rtol=1e-5, atol=1e-5 * np.abs(J.T @ y).max())
    exact = np.asarray(J.multiply(J).sum(axis=0)).ravel()
    est = op["jtj_diag"]
    assert np.allclose(est, exact, rtol=1e-9, atol=1e-12 * exact.max())  # small frames: exact


@pytest.mark.parametrize("active", [("theta",), ("theta", "kappa"), ("core",), ("core", "theta")])
def test_explicit_jacobian_of_a_subset_of_unknowns_matches_differences(case, active):
    """The explicit csr rows (ragged supports, one single-precision product for the pose
    and shape columns) of a problem with only some unknown blocks, against central
    differences of the render residuals; no stored zeros, no repeated column in a row."""
    model, data, _, start = case
    prob = RenderProblem(model, data, start, RenderEnergyConfig(level=2), active=active)
    state = prob.initial_state(start)
    A = prob.evaluate(state, False)["assignments"]
    ev = prob.evaluate(state, "explicit", A)
    J = ev["J"]
    assert J.shape[1] == prob.layout.n and not np.any(J.data == 0)
    assert all(len(set(J.indices[a:b])) == b - a for a, b in zip(J.indptr[:-1], J.indptr[1:]))
    n_render = len(ev["r"]) - len(prob.prior.evaluate(state, False)["r"])
    rng = np.random.default_rng(len(active))
    v = rng.normal(size=prob.layout.n) * 1e-2
    h = 3e-5
    rp = prob.evaluate(prob.retract(state, h * v), False, A)["r"][:n_render]
    rm = prob.evaluate(prob.retract(state, -h * v), False, A)["r"][:n_render]
    fd = (rp - rm) / (2 * h)
    Jv = (J @ v)[:n_render]
    assert n_render > 500
    # With the assignment held, the depth derivatives are double; the product's single
    # precision leaves 1e-7 - 6e-7 of |J v| (measured), differences' own error less.
    assert np.linalg.norm(Jv - fd) <= 1e-5 * np.linalg.norm(fd), active


def test_max_data_angle_leaves_grazing_pixels_out_of_the_data_terms(case):
    """With max_data_angle_deg the depth and points terms see only the observed hand
    pixels that face the camera closely enough; the silhouette term's hand is unchanged."""
    from ahs.fit.render_energy import frame_targets

    data = case[1]
    every = frame_targets(data, RenderEnergyConfig())
    facing = frame_targets(data, RenderEnergyConfig(max_data_angle_deg=60.0))
    for a, b in zip(every, facing):
        assert np.array_equal(a.data, a.hand) and np.array_equal(b.hand, a.hand)
        assert np.all(b.data <= b.hand) and b.data.sum() < a.data.sum()
        assert np.all(b.cosine[b.data] >= 0.5)  # cos 60
        assert b.weight > a.weight  # a frame still counts as points_equivalent points
    with pytest.raises(ValueError, match="max_data_angle_deg"):
        RenderEnergyConfig(max_data_angle_deg=5.0)
