"""The damped linear solve of LM: change of variables, block preconditioner, stopping rules.

Every fast path is checked against a dense solve of the same normal equations.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from ahs.fit import correspondence as corr
from ahs.fit import energy as en
from ahs.fit import lm
from ahs.fit.stopping import stopped_moving
from ahs.model.hand import load_hand

from test_energy import small_problem  # noqa: E402 - tests/fit is on the path (rootdir conftest)


@pytest.fixture(scope="module")
def hand():
    return load_hand("left")


def _direct_step(J: sp.csr_matrix, g: np.ndarray, mu: float, D: np.ndarray) -> np.ndarray:
    """The damped step by one sparse LU of the whole normal matrix (no elimination)."""
    import scipy.sparse.linalg as spla

    A = (J.T @ J + sp.diags(mu * D)).tocsc()
    return spla.splu(A).solve(-g)


def _problem_system(hand, rng):
    prob, st = small_problem(hand, rng, use_instances=True, F=2, n=30)
    ev = prob.evaluate(st, True)
    return prob, st, ev


def test_the_column_map_turns_instances_into_offsets_of_the_core(hand, rng):
    prob, st, ev = _problem_system(hand, rng)
    T = ev["column_map"]
    lay = prob.layout
    # Moving the core alone in the new coordinates moves every instance with it.
    d = np.zeros(lay.n)
    o = lay.offsets["core"]
    d[o : o + lay.sizes["core"]] = rng.standard_normal(lay.sizes["core"])
    x = T @ d
    new = prob.retract(st, 1e-4 * x)
    np.testing.assert_allclose(new.inst - st.inst, (new.core - st.core)[None].repeat(prob.F, 0), atol=1e-15)
    # ... so the L2 rows (V_f - V_c) do not depend on the core there.
    Jw = (ev["J"] @ T).tocsc()
    l2 = ev["term_rows"]["l2"]
    n_inst_rows = prob.F * 3 * prob.M
    core_cols = Jw[:, o : o + lay.sizes["core"]].tocsr()[l2.start : l2.start + n_inst_rows]
    assert core_cols.nnz == 0 or np.abs(core_cols.data).max() < 1e-9
    # Without instances there is nothing to map.
    p2, _ = small_problem(hand, rng, use_instances=False, F=2, n=30)
    assert p2.column_map() is None


def test_the_step_in_offset_coordinates_solves_the_same_normal_equations(hand, rng):
    prob, st, ev = _problem_system(hand, rng)
    J, r, T = ev["J"], ev["r"], ev["column_map"]
    Jw = (J @ T).tocsr()
    g = Jw.T @ r
    D = np.asarray(Jw.multiply(Jw).sum(axis=0)).ravel() + 1e-9
    mu = 1e-3
    ref = _direct_step(Jw, g, mu, D)
    npb, rows, spec = prob.layout.n_point_blocks, ev["point_rows"], prob.precond_blocks()
    for solver in ("splu", "cg"):
        cfg = lm.LMConfig(linear_solver=solver, cg_rtol=1e-12, cg_maxiter=5000)
        got = lm.solve_damped(J, g, mu, D, cfg, npb, rows, 2, spec, T)
        np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-7 * np.abs(ref).max(), err_msg=solver)
    # Nearly undamped, the model's change J delta of the original unknowns is the same
    # in either coordinates (only Marquardt's scaling differs).
    D0 = np.asarray(J.multiply(J).sum(axis=0)).ravel() + 1e-9
    direct = lm.LMConfig(linear_solver="splu")
    a = T @ lm.solve_damped(J, g, 1e-10, D, direct, npb, rows, 2, spec, T)
    b = lm.solve_damped(J, J.T @ r, 1e-10, D0, direct, npb, rows, 2, spec)
    np.testing.assert_allclose(J @ a, J @ b, rtol=1e-4, atol=1e-4 * np.abs(J @ b).max())


def test_a_known_gram_gives_the_same_step(hand, rng):
    """The problem's Gram of its instance rows (``known_gram``) in place of their sparse
    product: the same step with the point blocks eliminated and, with no point blocks,
    on a plain system whose known rows are any rows."""
    prob, st, ev = _problem_system(hand, rng)
    J, r, T = ev["J"], ev["r"], ev["column_map"]
    Jw = (J @ T).tocsr()
    g = Jw.T @ r
    D = np.asarray(Jw.multiply(Jw).sum(axis=0)).ravel() + 1e-9
    npb, rows, spec = prob.layout.n_point_blocks, ev["point_rows"], prob.precond_blocks()
    assert "known_gram" in ev
    direct = lm.LMConfig(linear_solver="splu")
    ref = lm.solve_damped(J, g, 1e-3, D, direct, npb, rows, 2, spec, T)
    got = lm.solve_damped(J, g, 1e-3, D, direct, npb, rows, 2, spec, T, known_gram=ev["known_gram"])
    np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-12 * np.abs(ref).max())
    with pytest.raises(ValueError, match="point rows"):
        lm.solve_damped(J, g, 1e-3, D, direct, npb, rows, 2, spec, T, known_gram=(rows[:, 0], ev["known_gram"][1]))
    A = sp.random(300, 80, density=0.1, random_state=np.random.default_rng(5), format="csr")
    sub = np.arange(40, 200)
    G = (A[sub].T @ A[sub]).tocsr()
    g2, D2 = A.T @ rng.standard_normal(300), np.ones(80)
    np.testing.assert_allclose(lm.solve_damped(A, g2, 1e-2, D2, direct, known_gram=(sub, G)),
                               lm.solve_damped(A, g2, 1e-2, D2, direct), rtol=1e-9, atol=1e-13)


def test_the_block_preconditioner_is_the_inverse_of_its_blocks(rng):
    n = 20
    A = rng.standard_normal((40, n))
    S = sp.csr_matrix(A.T @ A + np.eye(n))
    spec = lm.BlockPreconditioner(sparse=(np.array([0, 1, 2, 3, 4]),),
                                  dense=(np.array([[5, 6, 7], [8, 9, 10]]), np.array([[11, 12], [13, 14]])))
    prec = lm._preconditioner(S, spec)
    Sd = S.toarray()
    Minv = np.zeros((n, n))
    for blk in [np.arange(5), np.arange(5, 8), np.arange(8, 11), np.array([11, 12]), np.array([13, 14])]:
        Minv[np.ix_(blk, blk)] = np.linalg.inv(Sd[np.ix_(blk, blk)])
    for i in range(15, n):  # in no block: Jacobi
        Minv[i, i] = 1.0 / Sd[i, i]
    v = rng.standard_normal(n)
    np.testing.assert_allclose(prec(v), Minv @ v, rtol=1e-10)


def _mixing_map(n: int, core: np.ndarray, copies: list[np.ndarray]) -> sp.csr_matrix:
    """T = I except that each column ``core[j]`` also has a 1 in rows ``copy[j]``
    (the correspondence fitter's core -> instance map, in miniature)."""
    rows = [np.arange(n)] + copies
    cols = [np.arange(n)] + [core] * len(copies)
    r, c = np.concatenate(rows), np.concatenate(cols)
    return sp.csr_matrix((np.ones(len(r)), (r, c)), shape=(n, n))


def test_the_preconditioner_of_the_mapped_system_is_that_of_the_formed_matrix(rng):
    n = 24
    A = rng.standard_normal((60, n))
    S = sp.csr_matrix(A.T @ A)
    T = _mixing_map(n, np.arange(4), [np.arange(8, 12), np.arange(12, 16)])
    damp = rng.uniform(0.1, 1.0, n)
    spec = lm.BlockPreconditioner(sparse=(np.arange(6),),  # the mixed "core" columns and two more
                                  dense=(np.arange(8, 20).reshape(4, 3), np.array([[6, 7]])))
    formed = (T.T @ S @ T + sp.diags(damp)).tocsr()
    mapped = lm._Mapped(S, T, damp)
    v = rng.standard_normal(n)
    np.testing.assert_allclose(mapped.matvec(v), formed @ v, rtol=1e-12)
    np.testing.assert_allclose(lm._preconditioner(mapped, spec)(v), lm._preconditioner(formed, spec)(v), rtol=1e-10)
    # A dense block on columns that T mixes cannot be read from S: the solve forms T^T S T.
    bad = lm.BlockPreconditioner(dense=(np.array([[0, 1], [2, 3]]),))
    with pytest.raises(lm._NotUnit):
        lm._preconditioner(mapped, bad)
    cfg = lm.LMConfig(linear_solver="cg", cg_rtol=1e-13, cg_maxiter=1000)
    ref = np.linalg.solve(formed.toarray(), v)
    for s_ in (spec, bad, None):
        np.testing.assert_allclose(lm._solve_sym(S, v, cfg, s_, T, damp), ref, rtol=1e-8, atol=1e-10)


def test_column_norms_of_a_mapped_jacobian_are_those_of_the_product(rng):
    J = sp.random(80, 24, density=0.3, random_state=np.random.RandomState(3), format="csr")
    T = _mixing_map(24, np.arange(4), [np.arange(8, 12), np.arange(12, 16)])
    JT = (J @ T).toarray()
    np.testing.assert_allclose(lm.column_norms2(J, T), np.sum(JT ** 2, axis=0), rtol=1e-13)
    np.testing.assert_allclose(lm.column_norms2(J), np.sum(J.toarray() ** 2, axis=0), rtol=1e-13)
    # a unit column that is not in place (T e_1 = e_2) counts as mixed
    P = sp.identity(24, format="csr")[:, [0, 2, 1] + list(range(3, 24))]
    np.testing.assert_allclose(lm.column_norms2(J, P), np.sum((J @ P).toarray() ** 2, axis=0), rtol=1e-13)


def test_the_damping_floor_holds_after_good_steps():
    # A linear problem: every step is perfect (rho = 1), so Nielsen's rule divides mu by 3 each time.
    A = sp.csr_matrix(np.array([[2.0, 0.0], [0.0, 1.0], [1.0, 1.0]]))
    b = np.array([1.0, 2.0, 3.0])

    def evaluate(x, jac):
        out = {"r": A @ x - b}
        if jac:
            out["J"] = A
        return out

    res = lm.levenberg_marquardt(evaluate, lambda x, d: x + d, np.array([50.0, -40.0]),
                                 lm.LMConfig(max_iterations=12, ftol=0, mu0=1e-2, mu_min=1e-4), callback=None)
    assert min(h["mu"] for h in res.history) == pytest.approx(1e-4)


def test_converged_stops_after_patience_accepted_steps_in_a_row():
    A = sp.csr_matrix(np.eye(2))
    b = np.array([1.0, 2.0])

    def evaluate(x, jac):
        out = {"r": A @ x - b}
        if jac:
            out["J"] = A
        return out

    calls = []

    def converged(a, b_):
        calls.append(np.abs(a - b_).max())
        return np.abs(a - b_).max() < 1e-3

    res = lm.levenberg_marquardt(evaluate, lambda x, d: x + d, np.array([5.0, 5.0]),
                                 lm.LMConfig(max_iterations=100, ftol=0, mu0=1.0, patience=3), callback=None,
                                 converged=converged)
    assert res.reason == "converged"
    moves = np.array(calls)
    # It stopped exactly at the third small move in a row.
    assert np.all(moves[-3:] < 1e-3) and (len(moves) == 3 or moves[-4] >= 1e-3)


def test_stopped_moving_uses_the_rest_model_and_the_median_frame(hand, rng):
    prob, st = small_problem(hand, rng, use_instances=True, F=3, n=10)
    rule = stopped_moving(hand, 1e-4)
    assert stopped_moving(hand, 0.0) is None
    assert rule(st, st)
    # One frame's pose sliding does not keep the stage running; the median frame's does.
    th = st.theta.copy()
    th[0, 3] += 1e-2
    assert rule(st, st.replace(theta=th))
    th[1, 3] += 1e-2
    assert not rule(st, st.replace(theta=th))
    # A core vertex or a bone length moving does.
    core = st.core.copy()
    core[5, 1] += 2e-4
    assert not rule(st, st.replace(core=core))
    kappa = st.kappa.copy()
    kappa[3] *= 1.01
    assert not rule(st, st.replace(kappa=kappa))


def test_point_columns_of_a_column_map_must_be_the_identity(rng):
    A = sp.csr_matrix(rng.standard_normal((6, 4)))
    T = sp.csr_matrix(np.array([[1.0, 0, 0, 0], [1, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]]))
    with pytest.raises(ValueError, match="identity on the point columns"):
        lm.solve_damped(A, np.ones(4), 1e-3, np.ones(4), lm.LMConfig(), 1, np.arange(6).reshape(1, 6), 2,
                        None, T)
    assert en.BLOCKS[-1] == "corr"  # the point unknowns are the last columns


def test_stage_points_are_an_evenly_spread_subset_of_each_kept_frame():
    frame_of = np.repeat(np.arange(3), [10, 4, 7])
    keep = np.array([True, True, False])
    idx = corr.stage_points(frame_of, keep, 5)
    assert set(frame_of[idx]) == {0, 1}
    first = idx[frame_of[idx] == 0]
    np.testing.assert_array_equal(first, [0, 2, 4, 7, 9])  # spread from the first to the last
    np.testing.assert_array_equal(idx[frame_of[idx] == 1], np.arange(10, 14))  # fewer than 5: all
    np.testing.assert_array_equal(corr.stage_points(frame_of, keep, 0), np.arange(14))


def test_a_stage_point_count_survives_the_config_round_trip():
    cfg = corr.CorrespondenceConfig(stages=(corr.Stage("pose", ("theta", "corr"), 5, points=123),))
    from ahs.config import from_dict, to_dict

    back = from_dict(corr.CorrespondenceConfig, to_dict(cfg))
    assert back.stages[0].points == 123 and back == cfg
    old = {"stages": [{"name": "pose", "unknowns": ["theta", "corr"], "max_iterations": 5}]}
    assert from_dict(corr.CorrespondenceConfig, old).stages[0].points == 0  # configs written before it


def test_a_small_dense_system_is_solved_by_dense_cholesky_with_the_same_step(rng, monkeypatch):
    """Below ``dense_max`` unknowns and above ``dense_fill``, the direct solve is dense
    Cholesky; its step is SuperLU's, and a matrix Cholesky refuses falls back to LU."""
    import scipy.linalg as sla

    J = sp.random(400, 120, density=0.2, random_state=np.random.default_rng(3), format="csr")
    r = rng.standard_normal(400)
    g, D = J.T @ r, np.asarray(J.multiply(J).sum(axis=0)).ravel() + 1e-3
    calls = []
    real = sla.cho_factor
    monkeypatch.setattr(lm.sla, "cho_factor", lambda *a, **k: calls.append(1) or real(*a, **k))
    dense = lm.solve_damped(J, g, 1e-3, D, lm.LMConfig())
    assert calls, "the dense path was not taken"
    sparse = lm.solve_damped(J, g, 1e-3, D, lm.LMConfig(dense_max=0))
    assert len(calls) == 1  # dense_max=0: SuperLU
    np.testing.assert_allclose(dense, _direct_step(J, g, 1e-3, D), rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(dense, sparse, rtol=1e-8, atol=1e-12)

    def refuse(*a, **k):
        raise np.linalg.LinAlgError("not positive definite")

    monkeypatch.setattr(lm.sla, "cho_factor", refuse)
    np.testing.assert_allclose(lm.solve_damped(J, g, 1e-3, D, lm.LMConfig()), sparse, rtol=1e-10, atol=1e-14)


def test_rejected_steps_reuse_the_gram_matrix(rng, monkeypatch):
    """LM's rejected steps re-solve with the same J: J^T J is formed once per J (the
    cache), and the steps are the ones an uncached solve gives."""
    J = sp.random(60, 12, density=0.3, random_state=1, format="csr") + sp.eye(60, 12, format="csr")
    g = rng.normal(size=12)
    D = lm.column_norms2(J)
    cfg = lm.LMConfig()
    cache: dict = {}
    a = lm.solve_damped(J, g, 1e-3, D, cfg, cache=cache)
    gram = cache["gram"]
    b = lm.solve_damped(J, g, 1e-1, D, cfg, cache=cache)
    assert cache["gram"] is gram
    np.testing.assert_allclose(a, lm.solve_damped(J, g, 1e-3, D, cfg), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(b, lm.solve_damped(J, g, 1e-1, D, cfg), rtol=1e-12, atol=1e-14)
    assert not np.allclose(a, b)

    # In the loop: a mildly nonlinear problem from far off rejects steps; each
    # Jacobian's J^T J is formed once, however many solves use it.
    formed: list = []  # the Jacobians themselves: alive, their ids are not reused
    real_gram = lm.gram

    def counting_gram(J, *args):
        formed.append(J)
        return real_gram(J, *args)

    target = np.array([1.0, -2.0])

    def evaluate(x, jac):
        out = {"r": np.array([x[0], 10 * x[1]]) - target + 2.0 * np.sin(3 * x)}
        if jac:
            out["J"] = sp.csr_matrix(sp.diags([1.0, 10.0]) + sp.diags(6.0 * np.cos(3 * x)))
        return out

    monkeypatch.setattr(lm, "gram", counting_gram)
    res = lm.levenberg_marquardt(evaluate, lambda x, d: x + d, np.array([8.0, 8.0]),
                                 lm.LMConfig(max_iterations=40, mu0=1e-8, ftol=0.0), callback=None)
    assert sum(not h["accepted"] for h in res.history) > 0
    from collections import Counter

    counts = Counter(id(J) for J in formed)
    assert max(counts.values()) == 1 and len(counts) == res.n_accepted + 1


@pytest.mark.parametrize("shape,blocks", [((61, 38), (3, 3)), ((60, 39), (6, 3)), ((7, 5), (3, 3)),
                                          ((45, 30), (1, 3)), ((0, 4), (3, 3))])
def test_the_blocked_gram_matrix_is_the_product(rng, shape, blocks):
    # Shapes that are not whole blocks (padding cropped), a J with rows in dense groups
    # and scattered entries, and an empty J.
    R, n = shape
    J = sp.random(R, n, density=0.15, random_state=np.random.default_rng(rng.integers(1 << 30)), format="lil")
    if R >= 6 and n >= 9:
        J[:6, 3:9] = rng.normal(size=(6, 6))
    J = J.tocsr()
    S = lm.gram(J, *blocks)
    assert isinstance(S, sp.csr_matrix) and S.shape == (n, n)
    np.testing.assert_allclose(S.toarray(), (J.T @ J).toarray(), rtol=1e-12, atol=1e-12)
    assert not np.any(S.data == 0.0)  # zeros stored inside blocks are dropped


def test_minimise_reads_the_problems_point_blocks_preconditioner_and_clip(rng):
    """:func:`lm.minimise` on a :class:`lm.LeastSquaresProblem` is
    :func:`lm.levenberg_marquardt` with the problem's own hooks: the same iterates, and
    the hooks it declares are the ones used."""
    from test_energy import _linear_toy

    A, b, point_rows = _linear_toy(rng)
    used = {"clip": 0, "pre": 0}

    class Toy:
        point_blocks = (len(point_rows), 2)

        def evaluate(self, x, jac):
            out = {"r": A @ x - b}
            if jac:
                out["J"], out["point_rows"] = A, point_rows
            return out

        def retract(self, x, d):
            return x + d

        def precond_blocks(self):
            used["pre"] += 1
            return None

        def clip_step(self, d):
            used["clip"] += 1
            return 0.5 * d  # a trust region that halves every step

    toy = Toy()
    assert isinstance(toy, lm.LeastSquaresProblem)
    cfg = lm.LMConfig(max_iterations=8, ftol=0.0)
    got = lm.minimise(toy, np.zeros(A.shape[1]), cfg, callback=None)
    want = lm.levenberg_marquardt(toy.evaluate, toy.retract, np.zeros(A.shape[1]), cfg, n_point_blocks=len(point_rows),
                                  clip_step=toy.clip_step, callback=None)
    np.testing.assert_array_equal(got.state, want.state)
    assert used["pre"] == 1 and used["clip"] == 2 * got.iterations
    plain = lm.minimise(type("Plain", (), {"evaluate": Toy.evaluate, "retract": Toy.retract})(),
                        np.zeros(A.shape[1]), cfg, callback=None)
    assert plain.energy < got.energy  # no clipping: full steps, further in as many iterations


def test_both_fitters_problems_are_least_squares_problems(hand, rng):
    prob, st = small_problem(hand, rng)
    assert isinstance(prob, lm.LeastSquaresProblem)
    d = np.zeros(prob.layout.n)
    d[prob.layout.offsets["corr"]:] = 5.0
    assert np.abs(prob.clip_step(d)).max() == 5.0  # no trust region by default
    clipped = en.Problem(hand, prob.points, prob.normals, prob.point_frame, prob.F, prob.cfg, max_uv_step=0.1)
    assert np.linalg.norm(clipped.clip_step(d)[prob.layout.offsets["corr"]:].reshape(-1, 2), axis=1).max() \
        == pytest.approx(0.1)
    assert prob.point_blocks == (prob.layout.n_point_blocks, 2)
    from ahs.fit.render_energy import RenderProblem

    assert issubclass(RenderProblem, lm.LeastSquaresProblem)


def test_a_large_gram_matrix_split_between_two_threads_is_the_product(rng, monkeypatch):
    """Above PARALLEL_GRAM_MIN_BLOCK_ROWS block rows the product runs on two halves in
    two threads (where the BLAS limit allows two): the same matrix up to rounding, no
    stored zeros; under threadpool_limits(1), as ahs run's tasks set, one thread."""
    from threadpoolctl import threadpool_limits

    monkeypatch.setattr(lm, "PARALLEL_GRAM_MIN_BLOCK_ROWS", 10)
    R, n = 301, 40  # 101 block rows of 3, the last one padded
    J = sp.random(R, n, density=0.1, random_state=np.random.default_rng(rng.integers(1 << 30)), format="csr")
    calls = []
    real = lm._gram_product

    def spy(B):
        calls.append(lm.product_threads())
        return real(B)

    monkeypatch.setattr(lm, "_gram_product", spy)
    monkeypatch.setattr(lm, "product_threads", lambda: 2)
    S2 = lm.gram(J)
    np.testing.assert_allclose(S2.toarray(), (J.T @ J).toarray(), rtol=1e-12, atol=1e-12)
    assert not np.any(S2.data == 0.0) and calls == [2]
    monkeypatch.undo()
    with threadpool_limits(limits=1, user_api="blas"):
        assert lm.product_threads() == 1
