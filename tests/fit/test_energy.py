"""Energy terms and the sparse LM: Jacobians against central differences, LM on toys."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.sparse as sp

from ahs.fit import arap
from ahs.fit import energy as en
from ahs.fit.data_terms import Silhouettes, robust_kernel
from ahs.fit import lm
from ahs.fit.joints import build_regressor, rest_joints
from ahs.model import kinematics as kin
from ahs.model import loop
from ahs.model.hand import load_hand


@pytest.fixture(scope="module")
def hand():
    return load_hand("left")


# --------------------------------------------------------------------------- #
# Pieces
# --------------------------------------------------------------------------- #


@pytest.mark.parametrize("kind", ["cauchy", "geman_mcclure", "l2"])
def test_kernel_consistent(kind):
    s = np.concatenate([[0.0, 1e-9, 1e-6], np.geomspace(1e-4, 30, 40)])
    sigma = 0.3
    rho, g, dg = robust_kernel(s, sigma, kind)
    assert np.allclose(g * g * s, rho, rtol=1e-10, atol=1e-14)
    assert np.allclose(rho[:3], s[:3] / sigma**2, rtol=1e-4)
    h = 1e-7 * np.maximum(s, 1e-3)
    gp = robust_kernel(s + h, sigma, kind)[1]
    gm = robust_kernel(np.maximum(s - h, 0), sigma, kind)[1]
    fd = (gp - gm) / (s + h - np.maximum(s - h, 0))
    assert np.allclose(dg, fd, rtol=1e-5, atol=1e-8)


def test_config_dict_roundtrip():
    from ahs.config import from_dict, to_dict
    from ahs.errors import InputError

    c = en.EnergyConfig(sigma_x=0.5, kernel="geman_mcclure")
    assert from_dict(en.EnergyConfig, to_dict(c)) == c
    assert en.EnergyConfig() .lambda_motion == 300 and en.EnergyConfig().sigma_x == 0.3
    with pytest.raises(InputError, match="did you mean lambda_norm"):
        from_dict(en.EnergyConfig, {"lambda_nrom": 1.0})
    with pytest.raises(ValueError):
        en.EnergyConfig(kernel="huber")


def test_surface_basis_matches_loop(hand, rng):
    em = en.EnergyModel.from_hand(hand)
    fi = rng.integers(0, hand.patches.n_faces, 200)
    uv = rng.dirichlet([1, 1, 1], 200)[:, 1:]
    X = rng.normal(size=(em.n_vertices, 3))
    b = en.surface_basis(em, fi, uv)
    for d, name in [(None, "w"), ("u", "wu"), ("v", "wv"), ("uu", "wuu"), ("uv", "wuv"), ("vv", "wvv")]:
        ref = loop.basis_matrix(hand.patches, fi, uv, d) @ X
        assert np.allclose(b.apply(name, X), ref, atol=1e-12)


def test_arap_rotations_and_jacobians(hand, rng):
    V = hand.template.vertices
    spk = arap.spokes_from_faces(hand.template.faces, len(V))
    Rg = kin.exp_map(np.array([0.3, -0.2, 0.5]))
    X = V @ Rg.T + 0.01
    r, R = arap.arap_residuals(spk, X, V)
    assert np.abs(r).max() < 1e-12  # a rigid copy costs nothing
    assert np.allclose(R, Rg, atol=1e-10)
    X2 = X + 1e-3 * rng.normal(size=X.shape)
    r0, R = arap.arap_residuals(spk, X2, V)
    JX, JY = arap.arap_jacobians(spk, R)
    for J, which in ((JX, 0), (JY, 1)):
        d = rng.normal(size=X.shape)
        eps = 1e-6
        args_p = [X2, V]
        args_m = [X2, V]
        args_p[which] = args_p[which] + eps * d
        args_m[which] = args_m[which] - eps * d
        fd = (arap.arap_residuals(spk, *args_p, R)[0] - arap.arap_residuals(spk, *args_m, R)[0]) / (2 * eps)
        assert np.allclose(J @ d.ravel(), fd.ravel(), atol=1e-8)
    # Closed-form rotations are optimal: perturbing them only increases the energy.
    E0 = np.sum(r0**2)
    for _ in range(5):
        Rp = R @ kin.exp_map(0.01 * rng.normal(size=(len(V), 3)))
        assert np.sum(arap.arap_residuals(spk, X2, V, Rp)[0] ** 2) >= E0


def _blocks_to_csr(spk, diag, off):
    M = spk.n_vertices
    bi = np.concatenate([np.arange(M), spk.i])
    bj = np.concatenate([np.arange(M), spk.j])
    a = np.arange(3)
    rows = (3 * bi[:, None, None] + a[None, :, None]) + 0 * a[None, None, :]
    cols = (3 * bj[:, None, None] + a[None, None, :]) + 0 * a[None, :, None]
    vals = np.concatenate([diag, off])
    return sp.csr_matrix((vals.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * M, 3 * M))


def test_arap_gram_blocks_are_the_jacobians_gram(hand, rng):
    V = hand.template.vertices
    spk = arap.spokes_from_faces(hand.template.faces, len(V))
    # Rotations and, for K itself, any matrices: the blocks hold for both.
    for R in (kin.exp_map(0.3 * rng.normal(size=(len(V), 3))), rng.normal(size=(len(V), 3, 3))):
        JX, JY = (J.tocsr() for J in arap.arap_jacobians(spk, R))
        g = arap.arap_gram_blocks(spk, R)
        for key, (A, B) in {"xx": (JX, JX), "xy": (JX, JY), "yy": (JY, JY)}.items():
            want = (A.T @ B).toarray()
            got = _blocks_to_csr(spk, *g[key]).toarray()
            assert np.abs(got - want).max() <= 1e-12 * max(np.abs(want).max(), 1.0), key


def test_joint_regressor_exact(hand):
    reg = build_regressor(hand.template.vertices, hand.skeleton)
    J, _ = rest_joints(hand.skeleton, kin.identity_shape(hand.n_bones), reg.leaves)
    assert np.allclose(reg.A @ hand.template.vertices, J, atol=1e-12)
    assert np.allclose(np.asarray(reg.A.sum(axis=1)).ravel(), 1.0)
    assert reg.n_joints == hand.n_bones + 5
    # Affine: moves with a rigid motion of the mesh.
    R = kin.exp_map(np.array([0.1, 0.7, -0.3]))
    assert np.allclose(reg.A @ (hand.template.vertices @ R.T + 1.0), J @ R.T + 1.0, atol=1e-12)


# --------------------------------------------------------------------------- #
# The assembled Jacobian of a small synthetic problem
# --------------------------------------------------------------------------- #


def small_problem(hand, rng, use_instances=True, F=2, n=40, kernel="cauchy"):
    em = en.EnergyModel.from_hand(hand)
    M = em.n_vertices
    kappa = 1 + 0.05 * rng.standard_normal(em.n_shape)
    core = kin.retarget(hand.skeleton, hand.template.weights, hand.template.vertices, kappa).points
    core = core + 1e-3 * rng.standard_normal(core.shape)
    theta = np.zeros((F, em.n_pose))
    theta[:, 6:] = 0.3 * rng.standard_normal((F, em.n_pose - 6))  # some joints beyond their limits
    theta[:, 0:3] = [np.pi, 0.1, 0.0]
    theta[:, 3:6] = [0.0, 0.0, 0.4]
    inst = core[None] + 1e-3 * rng.standard_normal((F, M, 3)) if use_instances else None
    fi = rng.integers(0, hand.patches.n_faces, F * n)
    uv = rng.dirichlet([3, 3, 3], F * n)[:, 1:]  # interior points: no edge crossing in differences
    pf = np.repeat(np.arange(F), n)
    pts = np.zeros((F * n, 3))
    nrm = np.zeros((F * n, 3))
    for f in range(F):
        V = inst[f] if use_instances else core
        X = kin.pose_vertices(hand.skeleton, hand.template.weights, V, theta[f], kappa).points
        s = loop.evaluate(hand.patches, fi[pf == f], uv[pf == f], X)
        # Residuals from well inside to well outside the kernel width.
        pts[pf == f] = s.positions + 0.004 * rng.standard_normal((n, 3))
        nrm[pf == f] = s.normals + 0.2 * rng.standard_normal((n, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    st = en.State(core, kappa, theta, inst, fi, uv)
    # Keyframes several video frames apart, so the motion term's gap scaling is exercised too.
    prob = en.Problem(hand, pts, nrm, pf, F, en.EnergyConfig(kernel=kernel), en.BLOCKS, use_instances,
                      frame_gaps=np.linspace(2.0, 5.0, F - 1))
    return prob, st


def fd_check(prob, st, direction, ev, eps=1e-6):
    rot = ev["rotations"]
    rp = prob.evaluate(prob.retract(st, eps * direction), False, rotations=rot)["r"]
    rm = prob.evaluate(prob.retract(st, -eps * direction), False, rotations=rot)["r"]
    return (rp - rm) / (2 * eps), ev["J"] @ direction


@pytest.mark.parametrize("use_instances", [True, False])
def test_jacobian_per_block(hand, rng, use_instances):
    prob, st = small_problem(hand, rng, use_instances)
    ev = prob.evaluate(st, True)
    lay = prob.layout
    # Which terms must depend on which block (non-zero J columns) - and every block's
    # derivative must match central differences, term by term.
    depends = {
        "core": {"core", "skeleton", "l2"} | ({"instance"} if use_instances else {"data", "normals"}),
        "kappa": {"data", "normals", "core", "skeleton", "l2", "scale"},
        "theta": {"data", "normals", "prior", "motion"},
        "inst": {"data", "normals", "instance", "l2"},
        "corr": {"data", "normals"},
    }
    for block in lay.active:
        d = np.zeros(lay.n)
        o, n = lay.offsets[block], lay.sizes[block]
        scale = {"core": 1e-3, "inst": 1e-3, "kappa": 0.05, "theta": 0.1, "corr": 0.01}[block]
        d[o : o + n] = scale * rng.standard_normal(n)
        fd, an = fd_check(prob, st, d, ev)
        for term, sl in ev["term_rows"].items():
            if sl.stop == sl.start:
                continue
            ref = max(np.abs(an[sl]).max(), np.abs(fd[sl]).max(), 1e-12)
            err = np.abs(fd[sl] - an[sl]).max()
            assert err <= 1e-5 * ref + 1e-9, (block, term, err, ref)
            if term in depends[block]:
                assert np.abs(an[sl]).max() > 1e-8, (block, term)
            else:
                assert np.abs(an[sl]).max() == 0.0, (block, term)


@pytest.mark.parametrize("active", [en.BLOCKS, ("theta", "corr", "inst", "kappa"), ("theta", "core", "kappa")])
def test_known_gram_is_the_instance_rows_gram(hand, rng, active):
    prob0, st = small_problem(hand, rng, True)
    prob = en.Problem(hand, prob0.points, prob0.normals, prob0.point_frame, prob0.F, prob0.cfg, active, True,
                      frame_gaps=prob0.frame_gaps)
    for _ in range(2):  # the second evaluation reuses the pattern
        ev = prob.evaluate(st, True)
        rows, G = ev["known_gram"]
        sl = ev["term_rows"]["instance"]
        assert np.array_equal(rows, np.arange(sl.start, sl.stop))
        Jr = ev["J"][rows]
        want = (Jr.T @ Jr).toarray()
        assert np.abs(G.toarray() - want).max() <= 1e-12 * np.abs(want).max()
        st = prob.retract(st, 1e-3 * rng.standard_normal(prob.layout.n))
    # No instances among the unknowns, nor the core: nothing to give.
    pose = en.Problem(hand, prob0.points, prob0.normals, prob0.point_frame, prob0.F, prob0.cfg, ("theta", "corr"),
                      True, frame_gaps=prob0.frame_gaps)
    assert "known_gram" not in pose.evaluate(st, True)


@pytest.mark.parametrize("kernel", ["cauchy", "geman_mcclure"])
def test_jacobian_random_direction_and_gradient(hand, rng, kernel):
    prob, st = small_problem(hand, rng, kernel=kernel)
    ev = prob.evaluate(st, True)
    lay = prob.layout
    scale = np.concatenate([
        np.full(lay.sizes[b], {"core": 1e-3, "inst": 1e-3, "kappa": 0.05, "theta": 0.1, "corr": 0.01}[b])
        for b in lay.active
    ])
    d = scale * rng.standard_normal(lay.n)
    fd, an = fd_check(prob, st, d, ev)
    assert np.abs(fd - an).max() <= 1e-5 * np.abs(an).max()
    # The energy with rotations re-solved has gradient 2 J^T r (envelope theorem).
    eps = 1e-6
    Ep = prob.evaluate(prob.retract(st, eps * d), False)["energy"]
    Em = prob.evaluate(prob.retract(st, -eps * d), False)["energy"]
    g = 2 * ev["r"] @ an
    assert abs((Ep - Em) / (2 * eps) - g) <= 1e-5 * abs(g)
    # Energies per term add up, and equal |r|^2.
    assert np.isclose(sum(ev["terms"].values()), ev["energy"])
    # point_rows: the only rows in which the correspondences appear.
    J2 = ev["J"][:, lay.offsets["corr"]:].tocoo()
    pr = ev["point_rows"]
    owner = np.full(ev["J"].shape[0], -1)
    owner[pr.ravel()] = np.repeat(np.arange(len(pr)), pr.shape[1])
    assert np.all(owner[J2.row] == J2.col // 2)


def test_data_residual_is_robust_energy(hand, rng):
    prob, st = small_problem(hand, rng)
    ev = prob.evaluate(st, False)
    S = prob.surface_points(st)
    e2 = np.sum((100 * (prob.points - S)) ** 2, axis=1)
    rho, _, _ = robust_kernel(e2, 0.3, "cauchy")
    assert np.isclose(ev["terms"]["data"], rho.sum())


# --------------------------------------------------------------------------- #
# LM
# --------------------------------------------------------------------------- #


def _linear_toy(rng, n_pts=60, n_glob=7, k=3):
    """r = A x - b with per-point blocks of 2 unknowns appearing only in their point's k rows."""
    rows, cols, vals = [], [], []
    R = n_pts * k + 2 * n_glob
    n = n_glob + 2 * n_pts
    for p in range(n_pts):
        for j in range(k):
            rr = p * k + j
            for c in rng.choice(n_glob, 3, replace=False):
                rows.append(rr), cols.append(c), vals.append(rng.normal())
            for c in (n_glob + 2 * p, n_glob + 2 * p + 1):
                rows.append(rr), cols.append(c), vals.append(rng.normal())
    for j in range(2 * n_glob):  # a prior on the global unknowns
        rows.append(n_pts * k + j), cols.append(j % n_glob), vals.append(rng.normal())
    A = sp.csr_matrix((vals, (rows, cols)), shape=(R, n))
    b = rng.normal(size=R)
    point_rows = np.arange(n_pts * k).reshape(n_pts, k)
    return A, b, point_rows


@pytest.mark.parametrize("solver,threads", [("splu", 0), ("cg", 0), ("splu", 2)])
@pytest.mark.parametrize("schur", [True, False])
def test_lm_linear_gaussian_exact(rng, solver, schur, threads):
    A, b, point_rows = _linear_toy(rng)
    x_star = np.linalg.lstsq(A.toarray(), b, rcond=None)[0]
    n_pts = len(point_rows)

    def evaluate(x, jac):
        out = {"r": A @ x - b, "terms": {"ls": float(np.sum((A @ x - b) ** 2))}}
        if jac:
            out["J"] = A
            out["point_rows"] = point_rows
        return out

    res = lm.levenberg_marquardt(
        evaluate, lambda x, d: x + d, np.zeros(A.shape[1]),
        lm.LMConfig(max_iterations=30, linear_solver=solver, cg_rtol=1e-12, cg_maxiter=2000, ftol=1e-15,
                    solve_threads=threads),
        n_point_blocks=n_pts if schur else 0, callback=None,
    )
    assert np.allclose(res.state, x_star, atol=1e-7)
    # Every trial step records the decrease the linear model predicted for it.
    assert all(h["predicted"] > 0 for h in res.history if h["accepted"])
    assert res.iterations <= 30
    assert all(h["energy"] >= res.energy - 1e-12 for h in res.history)


def test_lm_rejects_non_finite_and_rosenbrock(rng):
    # Rosenbrock as least squares; the residual is NaN outside |x| < 3 (a "bad region").
    def evaluate(x, jac):
        r = np.array([10 * (x[1] - x[0] ** 2), 1 - x[0]])
        if np.any(np.abs(x) > 3):
            r = np.full(2, np.nan)
        out = {"r": r}
        if jac:
            out["J"] = sp.csr_matrix(np.array([[-20 * x[0], 10.0], [-1.0, 0.0]]))
        return out

    seen = []
    res = lm.levenberg_marquardt(evaluate, lambda x, d: x + d, np.array([-1.2, 1.0]),
                                 lm.LMConfig(max_iterations=200, mu0=1e-8), callback=seen.append)
    assert np.allclose(res.state, [1.0, 1.0], atol=1e-6)
    assert len(seen) == len(res.history) and res.n_accepted < len(seen)  # some steps were rejected
    assert all(np.isfinite(h["energy"]) for h in res.history)


def test_lm_time_budget():
    calls = []

    def evaluate(x, jac):
        calls.append(1)
        out = {"r": np.array([np.exp(x[0]) - 2.0])}
        if jac:
            out["J"] = sp.csr_matrix(np.array([[np.exp(x[0])]]))
        return out

    res = lm.levenberg_marquardt(evaluate, lambda x, d: x + d, np.array([0.0]),
                                 lm.LMConfig(time_budget_s=0.0), callback=None)
    assert res.reason == "time_budget" and res.iterations == 0


def test_motion_residual_is_divided_by_the_keyframe_gap(hand, rng):
    prob, st = small_problem(hand, rng)
    ev = prob.evaluate(st, False)
    m = ev["r"][ev["term_rows"]["motion"]]
    d = (st.theta[1] - st.theta[0]) * np.sqrt(prob.cfg.lambda_motion) * prob.motion_units
    assert prob.frame_gaps[0] == 2.0
    assert np.allclose(m, d / 2.0)


# --------------------------------------------------------------------------- #
# The model-to-data silhouette term
# --------------------------------------------------------------------------- #


def _silhouettes(F, H=120, W=160, pixels=((60, 80),)):
    """Masks of a few pixels: every surface sample elsewhere is outside and pulled
    towards the nearest of them, so the residuals are smooth for differences."""
    from types import SimpleNamespace

    from ahs.imaging.camera import Intrinsics

    masks = np.zeros((H, W), dtype=bool)
    for r, c in pixels:
        masks[r, c] = True
    frames = [SimpleNamespace(mask=masks) for _ in range(F)]
    intr = Intrinsics(width=W, height=H, fx=120.0, fy=120.0, cx=80.0, cy=60.0, depth_unit_mm=1.0)
    return Silhouettes.from_data(SimpleNamespace(intrinsics=intr, frames=frames), dilate_px=0)


@pytest.mark.parametrize("sigma_px", [0.0, 3.0])
def test_m2d_jacobian_matches_differences(hand, rng, sigma_px):
    prob0, st = small_problem(hand, rng)
    cfg = en.EnergyConfig(lambda_m2d=5.0, m2d_sigma_px=sigma_px)
    prob = en.Problem(hand, prob0.points, prob0.normals, prob0.point_frame, prob0.F, cfg, en.BLOCKS, True,
                      frame_gaps=prob0.frame_gaps, silhouettes=_silhouettes(prob0.F))
    ev = prob.evaluate(st, True)
    sl = ev["term_rows"]["m2d"]
    assert ev["terms"]["m2d"] > 0
    for block, scale in (("core", 1e-3), ("inst", 1e-3), ("kappa", 0.05), ("theta", 0.1)):
        d = np.zeros(prob.layout.n)
        o, n = prob.layout.offsets[block], prob.layout.sizes[block]
        d[o: o + n] = scale * rng.standard_normal(n)
        fd, an = fd_check(prob, st, d, ev, eps=1e-7)
        ref = np.abs(an[sl]).max()
        assert np.abs(fd[sl] - an[sl]).max() <= 1e-5 * ref, block
        if block == "core":  # with instances, the surface follows the instance meshes only
            assert ref == 0.0
        else:
            assert ref > 0, block


def test_m2d_is_zero_inside_the_silhouette_and_the_mean_squared_pixel_distance_outside(hand, rng):
    prob0, st = small_problem(hand, rng, F=1)
    full = _silhouettes(1, pixels=[(r, c) for r in range(120) for c in range(160)])
    cfg = en.EnergyConfig(lambda_m2d=2.0)
    prob = en.Problem(hand, prob0.points, prob0.normals, prob0.point_frame, 1, cfg, en.BLOCKS, True, silhouettes=full)
    assert prob.evaluate(st, False)["terms"]["m2d"] == 0.0
    one = _silhouettes(1)
    prob = en.Problem(hand, prob0.points, prob0.normals, prob0.point_frame, 1, cfg, en.BLOCKS, True, silhouettes=one)
    em = prob.em
    X = kin.pose_vertices(hand.skeleton, hand.template.weights, st.inst[0], st.theta[0], st.kappa).points
    x = np.einsum("nk,nkd->nd", em.m2d_w, X[em.m2d_cols])
    u = 120.0 * x[:, 0] / x[:, 2] + 80.0
    v = 120.0 * x[:, 1] / x[:, 2] + 60.0
    d2 = (u - 80.5) ** 2 + (v - 60.5) ** 2
    inside = (np.floor(u) == 80) & (np.floor(v) == 60)
    assert prob.evaluate(st, False)["terms"]["m2d"] == pytest.approx(2.0 * np.mean(np.where(inside, 0.0, d2)))
    # With the kernel each sample costs sigma^2 log(1 + d^2 / sigma^2): near d^2 close
    # in, far less for a sample far outside.
    for sig in (4.0, 40.0):
        robust = en.Problem(hand, prob0.points, prob0.normals, prob0.point_frame, 1,
                            en.EnergyConfig(lambda_m2d=2.0, m2d_sigma_px=sig), en.BLOCKS, True, silhouettes=one)
        want = 2.0 * np.mean(np.where(inside, 0.0, sig**2 * np.log1p(d2 / sig**2)))
        assert robust.evaluate(st, False)["terms"]["m2d"] == pytest.approx(want, rel=1e-9)
    assert want < 2.0 * np.mean(np.where(inside, 0.0, d2))
    with pytest.raises(ValueError):
        en.EnergyConfig(m2d_sigma_px=-1.0)
    # Off at weight 0 (the paper's energy); on by default.
    assert en.Problem(hand, prob0.points, prob0.normals, prob0.point_frame, 1, en.EnergyConfig(lambda_m2d=0.0),
                      en.BLOCKS, True, silhouettes=one).evaluate(st, False)["terms"]["m2d"] == 0.0
    assert en.EnergyConfig().lambda_m2d == 10.0


def test_m2d_leaves_samples_over_an_observed_surface_at_or_in_front_of_them_alone(hand, rng):
    """A pixel where the sensor saw something (the forearm past the wrist cut, an
    occluder) less than ``m2d_occupied_m`` behind the model is not free space: samples
    there cost nothing.  A surface further back (the body behind the hand) or no
    measurement at all leaves the sample's full cost."""
    import dataclasses

    prob0, st = small_problem(hand, rng, F=1)
    one = _silhouettes(1)
    X = kin.pose_vertices(hand.skeleton, hand.template.weights, st.inst[0], st.theta[0], st.kappa).points

    def m2d(depth, occupied_m=0.02):
        sil = dataclasses.replace(one, depth=None if depth is None else depth[None].astype(np.float32))
        cfg = en.EnergyConfig(lambda_m2d=2.0, m2d_occupied_m=occupied_m)
        p = en.Problem(hand, prob0.points, prob0.normals, prob0.point_frame, 1, cfg, en.BLOCKS, True, silhouettes=sil)
        return p.evaluate(st, False)["terms"]["m2d"]

    em = en.EnergyModel.from_hand(hand)
    zmin = np.einsum("nk,nkd->nd", em.m2d_w, X[em.m2d_cols])[:, 2].min()
    zmax = np.einsum("nk,nkd->nd", em.m2d_w, X[em.m2d_cols])[:, 2].max()
    base = m2d(None)
    assert base > 0
    assert m2d(np.zeros((120, 160))) == base                      # no measurement: free
    assert m2d(np.full((120, 160), zmax + 0.5)) == base           # far behind: free
    assert m2d(np.full((120, 160), zmin - 0.01)) == 0.0           # in front: occluded
    tol = zmax - zmin + 0.02
    assert m2d(np.full((120, 160), zmax + 0.01), tol) == 0.0      # just behind: occupied
    assert 0 < m2d(np.full((120, 160), zmax + 0.01)) < base       # the nearest samples only
    assert m2d(np.full((120, 160), zmin - 0.01), occupied_m=0.0) == base  # rule off
    with pytest.raises(ValueError):
        en.EnergyConfig(m2d_occupied_m=-0.1)


def test_frame_energies_split_the_per_frame_terms_by_frame(hand, rng):
    """Summed over frames they are the data, normal, silhouette and prior terms; each
    frame's share depends on that frame's pose alone."""
    prob0, st = small_problem(hand, rng, F=3)
    cfg = en.EnergyConfig(lambda_m2d=5.0)
    prob = en.Problem(hand, prob0.points, prob0.normals, prob0.point_frame, 3, cfg, en.BLOCKS, True,
                      frame_gaps=prob0.frame_gaps, silhouettes=_silhouettes(3))
    e = prob.frame_energies(st)
    t = prob.evaluate(st, False)["terms"]
    assert t["m2d"] > 0 and t["prior"] > 0
    assert e.sum() == pytest.approx(t["data"] + t["normals"] + t["m2d"] + t["prior"], rel=1e-12)
    theta = st.theta.copy()
    theta[1, 6:] += 0.2
    e2 = prob.frame_energies(st.replace(theta=theta))
    assert e2[0] == pytest.approx(e[0], rel=1e-12) and e2[2] == pytest.approx(e[2], rel=1e-12)
    assert e2[1] != pytest.approx(e[1], rel=1e-6)


def test_a_pose_only_problem_reuses_its_shape_terms_exactly(hand, rng):
    """With no shape block among the unknowns the shape terms are computed once and
    reused; residuals and Jacobians equal those of a fresh problem, and a state with
    another core is recomputed."""
    prob0, st = small_problem(hand, rng)
    args = (hand, prob0.points, prob0.normals, prob0.point_frame, prob0.F, prob0.cfg, ("theta", "corr"), True,
            prob0.frame_gaps)
    cached = en.Problem(*args)
    for k in range(3):
        theta = st.theta + 0.01 * k * rng.standard_normal(st.theta.shape)
        core = st.core if k < 2 else st.core + 1e-3
        s = st.replace(theta=theta, core=core)
        a, b = cached.evaluate(s, True), en.Problem(*args).evaluate(s, True)
        np.testing.assert_array_equal(a["r"], b["r"])
        assert (a["J"] != b["J"]).nnz == 0
        assert a["terms"] == b["terms"]
    assert cached._shape_cache is not None
    moving = en.Problem(*args[:6], en.BLOCKS, *args[7:])
    moving.evaluate(st, True)
    assert moving._shape_cache is None  # a problem that moves the shape never caches


def test_the_point_rows_of_the_jacobian_store_no_explicit_zeros(hand, rng):
    """The patch supports are padded to one width with zero weights; those entries are
    dropped when the data and normal rows are assembled (the Schur complement and J^T J
    would pay for them), and what remains is the same matrix."""
    prob, st = small_problem(hand, rng, F=2, n=30)
    ev = prob.evaluate(st, True)
    J = ev["J"].tocsr()
    rows = ev["point_rows"].ravel()
    sub = J[rows]
    assert sub.nnz > 0 and np.all(sub.data != 0.0)
    # Dense columns through the point rows agree with a central difference of the residuals.
    d = rng.standard_normal(J.shape[1]) * 1e-7
    lay = prob.layout
    o, n_corr = lay.offsets["corr"], lay.sizes["corr"]
    d[o : o + n_corr] = 0.0  # the correspondences move by walking, checked elsewhere
    r_plus = prob.evaluate(prob.retract(st, d), False)["r"]
    r_minus = prob.evaluate(prob.retract(st, -d), False)["r"]
    fd = (r_plus - r_minus)[rows] / 2.0
    np.testing.assert_allclose(sub @ d, fd, rtol=1e-4, atol=1e-9 * np.abs(fd).max() + 1e-12)



def test_scale_prior_root_is_the_supplements_prior_at_no_share_and_the_digit_covariance_otherwise(hand, rng):
    em = en.EnergyModel.from_hand(hand)
    d = em.bone_digit
    W0 = en.scale_prior_root(d, 1000.0, 50.0, 0.0)
    assert np.array_equal(W0, np.diag(np.r_[np.sqrt(50.0), np.full(len(d) + 1, np.sqrt(1000.0))]))
    Ww = en.scale_prior_root(d, 1000.0, 50.0, 0.0, lambda_width=500.0)
    assert Ww[-1, -1] == pytest.approx(np.sqrt(500.0)) and np.array_equal(Ww[:-1, :-1], W0[:-1, :-1])
    rho = 0.59
    W = en.scale_prior_root(d, 1000.0, 50.0, rho)
    cov = np.linalg.inv(W.T @ W)
    # The covariance the docstring promises: variance 1/lambda per bone, rho/lambda between
    # two bones of one digit, 0 across digits and for the wrist and metacarpals.
    same = (d[:, None] == d[None, :]) & (d[:, None] >= 0)
    want = np.where(same, rho / 1000.0, 0.0)
    np.fill_diagonal(want, 1.0 / 1000.0)
    assert np.allclose(cov[1:-1, 1:-1], want, rtol=1e-9, atol=1e-15)
    assert cov[0, 0] == pytest.approx(1.0 / 50.0) and np.all(cov[0, 1:] == 0)
    assert cov[-1, -1] == pytest.approx(1.0 / 1000.0) and np.all(cov[-1, :-1] == 0)
    assert sorted(set(d[d >= 0])) == [0, 1, 2, 3, 4] and np.sum(d < 0) == 5  # wrist, 4 metacarpals
    # A whole digit longer costs less than one of its phalanges alone, per unit of length.
    k = np.zeros(len(d) + 2)
    k[1 + np.flatnonzero(d == 2)] = 0.05
    one = np.zeros(len(d) + 2)
    one[1 + np.flatnonzero(d == 2)[0]] = 0.05 * np.sqrt(3.0)
    assert np.sum((W @ k) ** 2) < 0.5 * np.sum((W @ one) ** 2)
    # In the problem: the term's residual is W (kappa - 1) and its Jacobian W.
    prob, st = small_problem(hand, rng)
    cfg = dataclasses.replace(prob.cfg, scale_digit_share=rho)
    prob2 = en.Problem(hand, prob.points, prob.normals, prob.point_frame, prob.F, cfg, en.BLOCKS, True,
                       frame_gaps=prob.frame_gaps)
    ev = prob2.evaluate(st, True)
    sl = ev["term_rows"]["scale"]
    assert np.allclose(ev["r"][sl], prob2.scale_root @ (st.kappa - 1.0))
    lay = prob2.layout
    kc = slice(lay.offsets["kappa"], lay.offsets["kappa"] + lay.sizes["kappa"])
    assert np.allclose(ev["J"][sl][:, kc].toarray(), prob2.scale_root)
    d_ = np.zeros(lay.n)
    d_[kc] = 0.05 * rng.standard_normal(lay.sizes["kappa"])
    fd, an = fd_check(prob2, st, d_, ev)
    assert np.allclose(fd[sl], an[sl], atol=1e-7)
    with pytest.raises(ValueError, match="scale_digit_share"):
        en.EnergyConfig(scale_digit_share=1.0)

