"""A generic sparse Levenberg-Marquardt solver with a Schur complement on point blocks.

Minimises ``E(x) = |r(x)|^2`` (the convention of :mod:`ahs.fit.energy`) over a state
that need not be a vector: the caller supplies ``evaluate(state, jacobian)`` and
``retract(state, delta)`` (for the lifted problem the retraction walks the surface
correspondences across patches, :func:`ahs.model.loop.walk`).

Step
----
Damped Gauss-Newton normal equations with Marquardt's scaling::

    (J^T J + mu D) delta = -J^T r,     D = diag(J^T J) (floored at 1e-12 max)

If the last ``n_point_blocks * block`` columns are per-point unknowns (the
correspondences, 2 per point) and the residual rows in which point p's unknowns
appear are ``point_rows[p]`` (disjoint between points), their block of the normal
matrix is block diagonal (2x2 blocks) and is eliminated by a Schur complement.  We
form the reduced matrix without ever forming ``B C^-1 B^T``: per point,
``P_p = I - T_p (T_p^T T_p + mu D_p)^-1 T_p^T`` (k x k, T_p = J[point_rows[p],
its 2 columns]) is PSD, ``P_p = Q_p^T Q_p`` (eigen-decomposition), and::

    S = (Q J1)[point rows]^T (Q J1)[point rows] + J1[other rows]^T J1[other rows] + mu D1

which costs one sparse ``J^T J`` of the remaining columns.  S is solved with SuperLU
(``splu``, symmetric-mode minimum-degree ordering) or with conjugate gradients and a
block-Jacobi preconditioner (``linear_solver="cg"``; the blocks, e.g. one per frame,
are factorised with splu; Jacobi on columns outside every block); the point unknowns
follow by back-substitution.  Measured on the 15-frame x 500-point hand problem
(38k reduced unknowns, 4.9M non-zeros in S, 2 cores): splu > 60 s (fill from the
core and kappa columns that couple every frame), CG with Jacobi 68 iterations /
3.9 s to rtol 1e-3, block-Jacobi (core+kappa, one block per frame) 20 iterations /
4.0 s including 1.3 s of factorisation.  "auto" uses splu up to 8000 reduced unknowns.

Damping and acceptance
----------------------
Nielsen's update (Nielsen 1999; Madsen, Nielsen & Tingleff, "Methods for non-linear
least squares problems", 2004, eq. 3.16): with gain ratio
``rho = (E - E_new) / (predicted decrease)``, an accepted step (rho > 0) sets
``mu *= max(1/3, 1 - (2 rho - 1)^3)``, ``nu = 2``; a rejected one ``mu *= nu``,
``nu *= 2``.  The step is accepted on the *true* energy of the retracted state
(robust kernel, re-solved ARAP rotations, walked correspondences).  A trial with a
non-finite energy or step is rejected and the damping increased.

Stopping: relative energy decrease of an accepted step below ``ftol``; gradient
``|J^T r|_inf`` below ``gtol``; step norm below ``xtol``; ``max_iterations`` (each
trial step, accepted or not, is one iteration); ``time_budget_s``; damping above
``1e16`` (no progress possible).
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

__all__ = ["LMConfig", "LMResult", "levenberg_marquardt", "solve_damped", "solve_damped_operator",
           "print_progress"]


@dataclass(frozen=True)
class LMConfig:
    """Settings of :func:`levenberg_marquardt`.

    Attributes:
        max_iterations: trial steps (accepted or rejected).
        time_budget_s: wall-clock budget; checked before each iteration.
        ftol: stop when an accepted step lowers E by less than ftol * E.
        gtol: stop when |J^T r|_inf < gtol.
        xtol: stop when the step norm < xtol.
        mu0: initial damping (relative to D = diag(J^T J), dimensionless).
        linear_solver: "splu", "cg" or "auto" (splu up to ``auto_direct_max`` reduced
            unknowns, else CG).
        cg_rtol, cg_maxiter: CG settings (an inexact, truncated-Newton step: LM's
            acceptance test guards it).
        max_rejections: stop after this many consecutive rejected steps (0: never); for
            energies that are only piecewise smooth (render-and-compare: visibility),
            where rejections at growing damping mean the noise floor is reached.
    """

    max_iterations: int = 50
    time_budget_s: float = math.inf
    ftol: float = 1e-7
    gtol: float = 1e-10
    xtol: float = 1e-12
    mu0: float = 1e-4
    linear_solver: str = "auto"
    auto_direct_max: int = 8000
    cg_rtol: float = 1e-3
    cg_maxiter: int = 500
    max_rejections: int = 0

    def __post_init__(self) -> None:
        if self.linear_solver not in ("splu", "cg", "auto"):
            raise ValueError("linear_solver must be 'splu', 'cg' or 'auto'")


@dataclass
class LMResult:
    """Attributes: state, energy, terms (last evaluation), iterations, n_accepted,
    reason (why it stopped), history (one dict per iteration), timings."""

    state: Any
    energy: float
    terms: dict[str, float]
    iterations: int
    n_accepted: int
    reason: str
    history: list[dict[str, Any]] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)


def print_progress(entry: dict[str, Any]) -> None:
    """Default progress line on stderr: iteration, energy, terms, damping, time."""
    terms = " ".join(f"{k}={v:.4g}" for k, v in entry.get("terms", {}).items() if v)
    flag = "+" if entry.get("accepted") else "-"
    print(
        f"LM {entry['iteration']:3d}{flag} E={entry['energy']:.6g} mu={entry['mu']:.2e} "
        f"t={entry['time_s']:.2f}s {terms}",
        file=sys.stderr,
        flush=True,
    )


def _point_blocks(J2: sp.csr_matrix, point_rows: np.ndarray, block: int) -> np.ndarray:
    """Dense (N, k, block) blocks T_p = J[point_rows[p], columns of p]."""
    N, k = point_rows.shape
    sub = J2[point_rows.ravel()].tocoo()
    if sub.nnz != J2.nnz:
        raise ValueError("point unknowns appear in rows outside point_rows")
    pr, lr = np.divmod(sub.row, k)
    pc, lc = np.divmod(sub.col, block)
    if np.any(pr != pc):
        raise ValueError("a point's rows depend on another point's unknowns")
    T = np.zeros((N, k, block))
    np.add.at(T, (pr, lr, lc), sub.data)
    return T


def _splu(A: sp.spmatrix):
    return spla.splu(A.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                     options=dict(SymmetricMode=True))


def _solve_sym(S: sp.spmatrix, b: np.ndarray, cfg: LMConfig, blocks: list[np.ndarray] | None = None) -> np.ndarray:
    solver = cfg.linear_solver
    if solver == "auto":
        solver = "splu" if S.shape[0] <= cfg.auto_direct_max else "cg"
    if solver == "cg":
        S = S.tocsr()
        if blocks:
            covered = np.zeros(S.shape[0], dtype=bool)
            facs = []
            for blk in blocks:
                covered[blk] = True
                facs.append(_splu(S[blk][:, blk]))
            rest = np.flatnonzero(~covered)
            drest = S.diagonal()[rest]

            def prec(v):
                out = np.empty_like(v)
                for blk, lu in zip(blocks, facs):
                    out[blk] = lu.solve(v[blk])
                out[rest] = v[rest] / drest
                return out
        else:
            d = S.diagonal()

            def prec(v):
                return v / d
        Minv = spla.LinearOperator(S.shape, matvec=prec)
        x, info = spla.cg(S, b, rtol=cfg.cg_rtol, maxiter=cfg.cg_maxiter, M=Minv)
        return x
    return _splu(S).solve(b)


def solve_damped(
    J: sp.csr_matrix,
    g: np.ndarray,
    mu: float,
    D: np.ndarray,
    cfg: LMConfig,
    n_point_blocks: int = 0,
    point_rows: np.ndarray | None = None,
    block: int = 2,
    precond_blocks: list[np.ndarray] | None = None,
) -> np.ndarray:
    """Solve ``(J^T J + mu diag(D)) delta = -g``, eliminating point blocks if any.

    Args:
        J: csr (R, n); g: (n,) = J^T r; D: (n,) damping scale.
        n_point_blocks, point_rows (N, k), block: see the module docstring.
        precond_blocks: column index sets (of the non-point columns) for CG's
            block-Jacobi preconditioner.
    """
    n = J.shape[1]
    npb = n_point_blocks * block
    if npb == 0:
        S = (J.T @ J).tocsr() + sp.diags(mu * D)
        return _solve_sym(S, -g, cfg, precond_blocks)
    n1 = n - npb
    Jc = J.tocsc()
    J1 = Jc[:, :n1].tocsr()
    J2 = Jc[:, n1:].tocsr()
    N, k = point_rows.shape
    T = _point_blocks(J2, point_rows, block)
    D2 = D[n1:].reshape(N, block)
    C = np.einsum("pki,pkj->pij", T, T) + mu * D2[:, :, None] * np.eye(block)
    Ki = np.linalg.inv(C)
    g1, g2 = g[:n1], g[n1:].reshape(N, block)
    if n1 == 0:
        return np.einsum("pij,pj->pi", Ki, -g2).ravel()
    P = np.eye(k) - np.einsum("pki,pij,plj->pkl", T, Ki, T)
    lam, E = np.linalg.eigh(P)
    Q = np.sqrt(np.clip(lam, 0.0, None))[:, :, None] * np.transpose(E, (0, 2, 1))  # (N, k, k)
    rows_flat = point_rows.ravel()
    J1p = J1[rows_flat]
    rr = (np.arange(N)[:, None, None] * k + np.arange(k)[None, :, None]) * np.ones((1, 1, k), dtype=np.int64)
    cc = (np.arange(N)[:, None, None] * k + np.arange(k)[None, None, :]) * np.ones((1, k, 1), dtype=np.int64)
    Qb = sp.csr_matrix((Q.ravel(), (rr.ravel(), cc.ravel())), shape=(N * k, N * k))
    J1t = (Qb @ J1p).tocsr()
    other = np.ones(J.shape[0], dtype=bool)
    other[rows_flat] = False
    J1o = J1[np.flatnonzero(other)]
    S = (J1t.T @ J1t + J1o.T @ J1o).tocsr() + sp.diags(mu * D[:n1])
    y = np.einsum("pki,pij,pj->pk", T, Ki, g2)
    rhs = -g1 + J1p.T @ y.ravel()
    d1 = _solve_sym(S, rhs, cfg, precond_blocks)
    z = (J1p @ d1).reshape(N, k)
    d2 = np.einsum("pij,pj->pi", Ki, -g2 - np.einsum("pki,pk->pi", T, z))
    return np.concatenate([d1, d2.ravel()])


def solve_damped_operator(J: spla.LinearOperator, g: np.ndarray, mu: float, D: np.ndarray,
                          cfg: LMConfig, preconditioner: Callable[[float, np.ndarray], Any] | None = None
                          ) -> np.ndarray:
    """Matrix-free ``(J^T J + mu diag(D)) delta = -g`` by conjugate gradients.

    ``J`` is a LinearOperator (products only) and ``D`` an estimate of diag(J^T J),
    which also gives the Jacobi preconditioner ``1 / ((1 + mu) D)`` unless
    ``preconditioner(mu, D)`` supplies a better one (e.g. block-Jacobi).  The step is
    inexact (``cg_rtol``); LM's gain-ratio test guards it.
    """
    n = J.shape[1]

    def normal(v):
        return J.rmatvec(J.matvec(v)) + mu * D * v

    A = spla.LinearOperator((n, n), matvec=normal, dtype=np.float64)
    if preconditioner is not None:
        Minv = preconditioner(mu, D)
    else:
        pre = 1.0 / ((1.0 + mu) * D)
        Minv = spla.LinearOperator((n, n), matvec=lambda v: pre * v, dtype=np.float64)
    x, _ = spla.cg(A, -g, rtol=cfg.cg_rtol, maxiter=cfg.cg_maxiter, M=Minv)
    return x


def levenberg_marquardt(
    evaluate: Callable[[Any, bool], dict],
    retract: Callable[[Any, np.ndarray], Any],
    state: Any,
    config: LMConfig = LMConfig(),
    n_point_blocks: int = 0,
    block: int = 2,
    callback: Callable[[dict], None] | None = print_progress,
    iteration_offset: int = 0,
    extra: dict | None = None,
    post_step: Callable[[Any], Any] | None = None,
    precond_blocks: list[np.ndarray] | None = None,
    clip_step: Callable[[np.ndarray], np.ndarray] | None = None,
) -> LMResult:
    """Minimise ``|r|^2`` by Levenberg-Marquardt.

    Args:
        evaluate: ``(state, jacobian) -> dict`` with "r" (R,), optional "terms"
            (name -> energy) and, when jacobian, "J" (csr (R, n), or a
            :class:`scipy.sparse.linalg.LinearOperator` together with "jtj_diag", an
            estimate of diag(J^T J): the step is then solved matrix-free by CG,
            :func:`solve_damped_operator`) and, when
            n_point_blocks > 0, "point_rows" (N, k) int.
        retract: ``(state, delta (n,)) -> state``.
        state: the start.
        config: :class:`LMConfig`.
        n_point_blocks, block: per-point unknowns at the end of the columns.
        callback: called with each history entry (default: a line on stderr).
        iteration_offset: added to the iteration numbers of the history.
        extra: constant fields added to every history entry (e.g. the stage).
        post_step: optional ``state -> state`` applied after each accepted step; it
            must not increase the energy (the lifted fitter uses it to re-project
            correspondences that are far from their points).
        precond_blocks: see :func:`solve_damped`.
        clip_step: optional ``delta -> delta`` applied to the solved step before it is
            tried (e.g. a per-point trust region on the correspondences); the predicted
            decrease is that of the clipped step, so the gain ratio stays exact.

    Returns:
        :class:`LMResult`.
    """
    t0 = time.perf_counter()
    tim = {"evaluate": 0.0, "solve": 0.0}
    ta = time.perf_counter()
    ev = evaluate(state, True)
    tim["evaluate"] += time.perf_counter() - ta
    E = float(ev["r"] @ ev["r"])
    history: list[dict[str, Any]] = []
    mu, nu = config.mu0, 2.0
    reason = "max_iterations"
    n_acc = 0
    n_rej = 0
    it = 0
    if not math.isfinite(E):
        raise FloatingPointError("the starting energy is not finite")
    for it in range(1, config.max_iterations + 1):
        if time.perf_counter() - t0 > config.time_budget_s:
            reason, it = "time_budget", it - 1
            break
        J, r = ev["J"], ev["r"]
        matrix_free = isinstance(J, spla.LinearOperator)
        g = J.rmatvec(r) if matrix_free else J.T @ r
        if np.max(np.abs(g), initial=0.0) < config.gtol:
            reason, it = "gradient", it - 1
            break
        if matrix_free:
            D = np.asarray(ev["jtj_diag"], dtype=np.float64).copy()
        else:
            D = np.asarray(J.multiply(J).sum(axis=0)).ravel()
        D = np.maximum(D, 1e-12 * max(D.max(initial=0.0), 1e-300))
        ts = time.perf_counter()
        try:
            if matrix_free:
                delta = solve_damped_operator(J, g, mu, D, config, ev.get("preconditioner"))
            else:
                delta = solve_damped(J, g, mu, D, config, n_point_blocks, ev.get("point_rows"), block,
                                     precond_blocks)
        except (RuntimeError, np.linalg.LinAlgError, ValueError) as exc:
            if isinstance(exc, ValueError) and "point" in str(exc):
                raise
            delta = np.full(J.shape[1], np.nan)
        tim["solve"] += time.perf_counter() - ts
        accepted = False
        E_new = math.nan
        if clip_step is not None and np.all(np.isfinite(delta)):
            delta = clip_step(delta)
        if np.all(np.isfinite(delta)):
            Jd = J.matvec(delta) if matrix_free else J @ delta
            pred = -2.0 * float(delta @ g) - float(Jd @ Jd)
            ta = time.perf_counter()
            cand = retract(state, delta)
            ev_new = evaluate(cand, False)
            tim["evaluate"] += time.perf_counter() - ta
            E_new = float(ev_new["r"] @ ev_new["r"])
            if math.isfinite(E_new) and pred > 0 and E_new < E:
                rho = (E - E_new) / pred
                accepted = True
        step = float(np.linalg.norm(delta)) if np.all(np.isfinite(delta)) else math.inf
        n_rej = 0 if accepted else n_rej + 1
        if accepted:
            mu *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            nu = 2.0
            dec = E - E_new
            state, E = cand, E_new
            n_acc += 1
            ta = time.perf_counter()
            if post_step is not None:
                state = post_step(state)
            ev = evaluate(state, True)
            E_post = float(ev["r"] @ ev["r"])
            if math.isfinite(E_post) and E_post <= E:
                dec += E - E_post
                E = E_post
            tim["evaluate"] += time.perf_counter() - ta
        else:
            mu *= nu
            nu *= 2.0
        entry = {
            "iteration": it + iteration_offset,
            "energy": E,
            "trial_energy": E_new,
            "accepted": accepted,
            "mu": mu,
            "step_norm": step,
            "time_s": time.perf_counter() - t0,
            "terms": dict(ev.get("terms", {})),
        }
        if extra:
            entry.update(extra)
        history.append(entry)
        if callback is not None:
            callback(entry)
        if accepted and dec < config.ftol * E:
            reason = "ftol"
            break
        if accepted and step < config.xtol:
            reason = "xtol"
            break
        if mu > 1e16:
            reason = "damping"
            break
        if config.max_rejections and n_rej >= config.max_rejections:
            reason = "rejections"
            break
    tim["total"] = time.perf_counter() - t0
    return LMResult(state, E, dict(ev.get("terms", {})), it, n_acc, reason, history, tim)
