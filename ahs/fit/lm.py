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
block-Jacobi preconditioner (``linear_solver="cg"``, :class:`BlockPreconditioner`:
large blocks factorised with splu, small ones inverted densely in batches, Jacobi on
columns outside every block); the point unknowns follow by back-substitution.
"auto" uses splu up to 8000 reduced unknowns.

Change of variables: ``evaluate`` may return a "column_map" T (identity on the point
columns); LM then solves for ``delta'`` with ``delta = T delta'``, Marquardt's scaling
taken in those coordinates.  S is formed in J's own coordinates (sparser rows); a
direct solve forms ``T^T S T``, CG never does: it runs on ``T^T (S (T v))`` and reads
its preconditioner's blocks from S and T (:class:`_Mapped`; on the 15-frame x
500-point bench system the product had 9.3M non-zeros against S's 5.0M, and the
solve went 2.96 -> 1.82 s with the same step to 2e-13).  The correspondence fitter uses it to solve for instance
offsets instead of instance meshes (:meth:`ahs.fit.energy.Problem.column_map`).
Measured on one shape-stage system of the 15-frame x 800-point hand problem (38k
reduced unknowns, 4.8M non-zeros in S, 2 cores): splu > 60 s (fill from the core and
kappa columns that couple every frame); instance meshes, block-Jacobi (core+kappa,
one block per frame) 130 CG iterations to rtol 1e-3, 4.5 s for the whole solve;
instance offsets with the fitter's preconditioner (core+kappa sparse, each frame's
pose dense, each instance vertex 3 x 3) 31 iterations, 1.8 s (of it 0.9 s forming S).

Damping and acceptance
----------------------
Nielsen's update (Nielsen 1999; Madsen, Nielsen & Tingleff, "Methods for non-linear
least squares problems", 2004, eq. 3.16): with gain ratio
``rho = (E - E_new) / (predicted decrease)``, an accepted step (rho > 0) sets
``mu *= max(1/3, 1 - (2 rho - 1)^3)``, ``nu = 2``; a rejected one ``mu *= nu``,
``nu *= 2``.  The step is accepted on the *true* energy of the retracted state
(robust kernel, re-solved ARAP rotations, walked correspondences).  A trial with a
non-finite energy or step is rejected and the damping increased.

Stopping: relative energy decrease of an accepted step below ``ftol``; the unknowns
that matter stopped moving (``converged``, ``patience`` accepted steps in a row); gradient
``|J^T r|_inf`` below ``gtol``; step norm below ``xtol``; ``max_iterations`` (each
trial step, accepted or not, is one iteration); ``time_budget_s``; damping above
``1e16`` (no progress possible).
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol, runtime_checkable

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ahs.progress import print_progress

__all__ = ["LMConfig", "LMResult", "LeastSquaresProblem", "column_norms2", "gram", "levenberg_marquardt",
           "minimise", "solve_damped", "solve_damped_operator"]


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
        linear_solver: "splu", "cg" or "auto" (a direct solve up to ``auto_direct_max``
            reduced unknowns, else CG).  A direct solve of a system of at most
            ``dense_max`` unknowns whose matrix is at least ``dense_fill`` full uses
            dense Cholesky (LAPACK, every core) instead of SuperLU: measured on the
            render refinement's 3288-unknown system (14 % full, 15 frames, 2 cores),
            SuperLU 0.95 s, dense Cholesky 0.3 s with the same step to 1e-13.
        cg_rtol, cg_maxiter: CG settings (an inexact, truncated-Newton step: LM's
            acceptance test guards it).
        max_rejections: stop after this many consecutive rejected steps (0: never); for
            energies that are only piecewise smooth (render-and-compare: visibility),
            where rejections at growing damping mean the noise floor is reached.
        patience: accepted steps in a row that must satisfy ``converged`` (see
            :func:`levenberg_marquardt`) before it stops.
        solve_threads: BLAS threads of the linear solve (0: whatever the caller set).
            The render fit runs with one BLAS thread so that OpenBLAS's idle threads
            do not take the cores from Embree's BVH builds, but its dense Cholesky is
            the largest single cost of its iteration: measured on the bench's 3288
            unknowns, 345 ms at one thread, 225 ms at two.  After a threaded call the
            idle OpenBLAS threads spin (about 0.1 s by default) and slow the next BVH
            build two to three times, unless OpenBLAS loaded with a short
            ``OPENBLAS_THREAD_TIMEOUT``, which ``import ahs`` sets (ahs/__init__.py).
        mu_min: floor of the damping after an accepted step.  After a long run of
            good steps Nielsen's rule drives mu to ~1e-13; the first rejected step
            then costs many doublings (each one a wasted iteration) before the damping
            means anything again.
    """

    max_iterations: int = 50
    time_budget_s: float = math.inf
    ftol: float = 1e-7
    gtol: float = 1e-10
    xtol: float = 1e-12
    mu0: float = 1e-4
    linear_solver: str = "auto"
    auto_direct_max: int = 8000
    dense_max: int = 6000
    dense_fill: float = 0.02
    cg_rtol: float = 1e-3
    cg_maxiter: int = 500
    max_rejections: int = 0
    mu_min: float = 0.0
    patience: int = 2
    solve_threads: int = 0

    def __post_init__(self) -> None:
        if self.solve_threads < 0:
            raise ValueError(f"solve_threads must be >= 0, got {self.solve_threads}")
        if self.linear_solver not in ("splu", "cg", "auto"):
            raise ValueError("linear_solver must be 'splu', 'cg' or 'auto'")


@dataclass
class LMResult:
    """Attributes: state, energy, terms (last evaluation), iterations, n_accepted,
    reason (why it stopped), history (one dict per iteration), timings (s: "evaluate"
    (residuals and Jacobians), "solve" (the damped linear system, change of variables
    and damping scale included), "post_step", "total")."""

    state: Any
    energy: float
    terms: dict[str, float]
    iterations: int
    n_accepted: int
    reason: str
    history: list[dict[str, Any]] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)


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


@dataclass(frozen=True)
class BlockPreconditioner:
    """Where a block-Jacobi preconditioner of the reduced system puts its blocks.

    Attributes:
        sparse: column sets whose diagonal block is factorised with sparse LU (large,
            coupled blocks: the shared shape).
        dense: (G, b) arrays of column groups, each group's b x b diagonal block
            inverted densely, all G of an array in one batch (small blocks: a frame's
            pose, one vertex's 3 coordinates).
    Columns in no block get Jacobi (the inverse diagonal).
    """

    sparse: tuple[np.ndarray, ...] = ()
    dense: tuple[np.ndarray, ...] = ()


def _dense_blocks(S: sp.csr_matrix, G: np.ndarray) -> np.ndarray:
    """(g, b, b) diagonal blocks of S on the column groups G (g, b)."""
    g, b = G.shape
    r = np.broadcast_to(G[:, :, None], (g, b, b)).ravel()
    c = np.broadcast_to(G[:, None, :], (g, b, b)).ravel()
    return np.asarray(S[r, c]).reshape(g, b, b)


class _Explicit:
    """The blocks a preconditioner needs, read from an explicit matrix A."""

    def __init__(self, A: sp.spmatrix):
        self.A = A.tocsr()
        self.shape = self.A.shape

    def sparse_block(self, blk: np.ndarray) -> sp.spmatrix:
        return self.A[blk][:, blk]

    def dense_blocks(self, G: np.ndarray) -> np.ndarray:
        return _dense_blocks(self.A, G)

    def diagonal(self, idx: np.ndarray) -> np.ndarray:
        return self.A.diagonal()[idx]


def _unit_columns(Tc: sp.csc_matrix) -> np.ndarray:
    """(n',) bool: the columns of a column map that are unit vectors in place, ``T e_j = e_j``."""
    unit = np.diff(Tc.indptr) == 1
    j = np.flatnonzero(unit)
    first = Tc.indptr[j]
    unit[j] = (Tc.indices[first] == j) & (Tc.data[first] == 1.0)
    return unit


class _Mapped:
    """``A' = T^T S T + diag(damp)`` without forming the product.

    Forming ``T^T S T`` doubled the non-zeros of the correspondence fitter's reduced
    matrix (4.97M -> 9.32M on the 15-frame, 500-point bench system) and cost 0.61 s
    of a 2.96 s solve; CG needs only products, and the preconditioner only the
    blocks of A' on its column groups.  On columns of T that are unit vectors
    (``T e_j = e_j``: the instance offsets and the poses) A' and S agree, so the
    dense blocks and the diagonal there are read from S; a sparse block or diagonal
    entries on other columns (the core) come from ``T_b^T S T_b`` with
    ``T_b = T[:, cols]``, a product with a thin matrix.
    """

    def __init__(self, S: sp.spmatrix, T: sp.spmatrix, damp: np.ndarray):
        self.S = S.tocsr()
        self.T = T.tocsr()
        self.Tt = self.T.T.tocsr()
        self.Tc = self.T.tocsc()
        self.damp = damp
        self.shape = (T.shape[1], T.shape[1])
        self.unit = _unit_columns(self.Tc)

    def matvec(self, v: np.ndarray) -> np.ndarray:
        return self.Tt @ (self.S @ (self.T @ v)) + self.damp * v

    def _require_unit(self, cols: np.ndarray) -> None:
        if not np.all(self.unit[cols]):
            raise _NotUnit

    def sparse_block(self, blk: np.ndarray) -> sp.spmatrix:
        Tb = self.Tc[:, blk]
        return (Tb.T @ (self.S @ Tb)).tocsr() + sp.diags(self.damp[blk])

    def dense_blocks(self, G: np.ndarray) -> np.ndarray:
        self._require_unit(G.ravel())
        return _dense_blocks(self.S, G) + self.damp[G][:, :, None] * np.eye(G.shape[1])

    def diagonal(self, idx: np.ndarray) -> np.ndarray:
        idx = np.asarray(idx, dtype=np.int64)
        d = self.damp[idx].copy()
        u = self.unit[idx]
        d[u] += self.S.diagonal()[idx[u]]
        mixed = idx[~u]
        if len(mixed):
            Tm = self.Tc[:, mixed]
            d[~u] += np.asarray((self.S @ Tm).multiply(Tm).sum(axis=0)).ravel()
        return d


class _NotUnit(Exception):
    """A preconditioner block of a :class:`_Mapped` system lies on columns that T mixes."""


def _preconditioner(S: "sp.spmatrix | _Explicit | _Mapped", spec: BlockPreconditioner
                    ) -> Callable[[np.ndarray], np.ndarray]:
    src = S if isinstance(S, (_Explicit, _Mapped)) else _Explicit(S)
    n = src.shape[0]
    covered = np.zeros(n, dtype=bool)
    facs = []
    for blk in spec.sparse:
        covered[blk] = True
        facs.append(_splu(src.sparse_block(blk)))
    invs = []
    for G in spec.dense:
        covered[G.ravel()] = True
        B = src.dense_blocks(G)
        # A damped normal-matrix block is SPD; pinv guards a (numerically) singular one.
        try:
            invs.append(np.linalg.inv(B))
        except np.linalg.LinAlgError:
            invs.append(np.linalg.pinv(B))
    rest = np.flatnonzero(~covered)
    drest = src.diagonal(rest)

    def prec(v: np.ndarray) -> np.ndarray:
        out = np.empty_like(v)
        for blk, lu in zip(spec.sparse, facs):
            out[blk] = lu.solve(v[blk])
        for G, Bi in zip(spec.dense, invs):
            out[G] = np.einsum("gij,gj->gi", Bi, v[G])
        out[rest] = v[rest] / drest
        return out

    return prec


def _as_spec(blocks: "list[np.ndarray] | BlockPreconditioner | None") -> BlockPreconditioner | None:
    if blocks is None or isinstance(blocks, BlockPreconditioner):
        return blocks
    return BlockPreconditioner(sparse=tuple(blocks)) if len(blocks) else None


def _solve_sym(S: sp.spmatrix, b: np.ndarray, cfg: LMConfig,
               blocks: "list[np.ndarray] | BlockPreconditioner | None" = None,
               column_map: sp.spmatrix | None = None, damp: np.ndarray | None = None) -> np.ndarray:
    """Solve ``A x = b`` with ``A = S + diag(damp)``, or with a ``column_map`` T,
    ``A = T^T S T + diag(damp)`` (formed only where a direct solve needs it)."""
    n = S.shape[0] if column_map is None else column_map.shape[1]
    damp = np.zeros(n) if damp is None else damp
    solver = cfg.linear_solver
    if solver == "auto":
        solver = "splu" if n <= cfg.auto_direct_max else "cg"
    if solver == "cg" and column_map is not None:
        spec = _as_spec(blocks) or BlockPreconditioner()  # no blocks: Jacobi
        op = _Mapped(S, column_map, damp)
        try:
            prec = _preconditioner(op, spec)
        except _NotUnit:  # T mixes a dense block's columns: form A' after all
            prec = None
        if prec is not None:
            A = spla.LinearOperator((n, n), matvec=op.matvec, dtype=np.float64)
            Minv = spla.LinearOperator((n, n), matvec=prec, dtype=np.float64)
            x, info = spla.cg(A, b, rtol=cfg.cg_rtol, maxiter=cfg.cg_maxiter, M=Minv)
            return x
    if column_map is not None:
        S = (column_map.T @ S @ column_map).tocsr()
    S = (S + sp.diags(damp)).tocsr()
    if solver == "cg":
        spec = _as_spec(blocks)
        if spec is not None:
            prec = _preconditioner(S, spec)
        else:
            d = S.diagonal()

            def prec(v):
                return v / d
        Minv = spla.LinearOperator(S.shape, matvec=prec)
        x, info = spla.cg(S, b, rtol=cfg.cg_rtol, maxiter=cfg.cg_maxiter, M=Minv)
        return x
    if n <= cfg.dense_max and S.nnz >= cfg.dense_fill * n * n:
        try:
            c = sla.cho_factor(S.toarray(), overwrite_a=True, check_finite=False)
            return sla.cho_solve(c, b, check_finite=False)
        except np.linalg.LinAlgError:  # not numerically positive definite: pivoted LU
            pass
    return _splu(S).solve(b)


def gram(J: sp.spmatrix, row_block: int = 3, col_block: int = 3) -> sp.csr_matrix:
    """``J^T J`` (csr, (n, n)) of a sparse J (R, n), formed through small dense blocks.

    SciPy's csr product visits entry by entry; the fitters' Jacobians come in small
    dense blocks (a vertex's x, y, z columns, a residual's 3 rows, a point's k rows
    sharing one patch), and SciPy's BSR product multiplies whole blocks.  J is read as
    ``row_block x col_block`` blocks (zero rows and columns padded to whole blocks,
    the padding cropped from the result; stored zeros inside blocks removed).  The
    result is the csr product's up to the order of floating-point sums.  Measured on
    the bench's 15-frame systems (2 cores): the shape stage's point rows (45k x 38k,
    k = 6 rows per point, blocks 6 x 3) 0.52 -> 0.22 s, its prior rows (302k rows,
    3 x 3) 0.28 -> 0.19 s; the render refinement's J (31k x 3.3k, 3 x 3) 0.60 -> 0.39 s.
    """
    J = sp.csr_matrix(J)
    n = J.shape[1]
    if J.shape[0] == 0 or J.nnz == 0:
        return sp.csr_matrix((n, n))
    return _bsr_gram(_as_bsr(J, row_block, col_block), n)


def _as_bsr(J: sp.csr_matrix, row_block: int, col_block: int) -> sp.bsr_matrix:
    """J as a BSR matrix of ``row_block x col_block`` blocks, zero rows and columns
    padded to whole blocks."""
    R, n = J.shape
    pr, pc = -R % row_block, -n % col_block
    if pr or pc:
        J = sp.csr_matrix((J.data, J.indices, np.concatenate([J.indptr, np.full(pr, J.indptr[-1])])),
                          shape=(R + pr, n + pc))
    return J.tobsr(blocksize=(row_block, col_block))


def _bsr_gram(B: sp.bsr_matrix, n: int) -> sp.csr_matrix:
    """``B^T B`` as csr, cropped to (n, n), without the zeros stored inside blocks.

    The crop: SciPy's ``S[:n][:, :n]`` goes through its general column indexing, which
    measured 216 ms per call on the bench's 15-frame shape stage, half of forming the
    reduced system (6.5 of 12.4 s in a fit).  Here the rows are cut by their pointers
    and the few entries in padding columns are made zeros in column 0, which the
    ``eliminate_zeros`` that every Gram matrix gets removes (so no copy of S is made):
    the same entries in the same order.
    """
    S = _gram_product(B)
    if S.shape[0] != n:
        end = S.indptr[n]
        idx, data = S.indices[:end], S.data[:end]
        pad = idx >= n
        idx[pad] = 0
        data[pad] = 0.0
        S = sp.csr_matrix((data, idx, S.indptr[:n + 1]), shape=(n, n))
    S.eliminate_zeros()
    return S


#: Block rows below which a Gram product stays on one thread (small products are not
#: worth a thread; 20000 left the bench fit's shape-stage point rows, 7500 block rows of
#: 6 x 3, on one thread and its solve at 9.5 s, 2000 splits them: 7.9 s).
PARALLEL_GRAM_MIN_BLOCK_ROWS = 2000


_CONTROLLER: Any = None


def product_threads() -> int:
    """Threads a Gram product may use: the BLAS thread limit in force (so that
    ``threadpoolctl.threadpool_limits(1)``, as each task of ``ahs run`` sets, keeps it
    on one core), at most 2 halves.  (One controller for the process, its libraries'
    thread counts read live: ``threadpool_info()`` costs 2 ms a call.)"""
    global _CONTROLLER
    if _CONTROLLER is None:
        from threadpoolctl import ThreadpoolController

        _CONTROLLER = ThreadpoolController()
    n = [int(c.num_threads) for c in _CONTROLLER.lib_controllers if c.user_api == "blas"]
    return max(1, min(2, min(n) if n else 1))


def _gram_product(B: sp.bsr_matrix) -> sp.csr_matrix:
    """``B^T B`` (csr) of a BSR matrix, its block rows split in two halves whose products
    run in two threads where :func:`product_threads` allows: SciPy's sparsetools release
    the GIL (scipy PR 3477), so the halves run on two cores.  The sum of the halves
    equals the whole product up to the order of floating-point sums."""
    nb = B.indptr.size - 1
    if nb < PARALLEL_GRAM_MIN_BLOCK_ROWS or product_threads() < 2:
        return (B.T @ B).tocsr()
    from concurrent.futures import ThreadPoolExecutor

    r, _ = B.blocksize
    mid = nb // 2
    halves = []
    for a, b in ((0, mid), (mid, nb)):
        lo, hi = B.indptr[a], B.indptr[b]
        halves.append(sp.bsr_matrix((B.data[lo:hi], B.indices[lo:hi], B.indptr[a:b + 1] - lo),
                                    shape=((b - a) * r, B.shape[1])))

    def half_gram(P: sp.bsr_matrix) -> sp.csr_matrix:
        G = (P.T @ P).tocsr()
        G.eliminate_zeros()  # the zeros inside blocks, before the sum copies them
        return G

    with ThreadPoolExecutor(2) as ex:
        parts = list(ex.map(half_gram, halves))
    return (parts[0] + parts[1]).tocsr()


def _crop(G: sp.spmatrix, n: int) -> sp.csr_matrix:
    """The leading (n, n) block of a csr G that has no entries in its later columns
    (its rows are cut by their pointers; see :func:`_bsr_gram`)."""
    G = sp.csr_matrix(G)
    if G.shape == (n, n):
        return G
    end = G.indptr[n]
    if end and G.indices[:end].max() >= n:
        raise ValueError("known_gram has entries in the point columns")
    return sp.csr_matrix((G.data[:end], G.indices[:end], G.indptr[:n + 1]), shape=(n, n))


def _split_columns(J: sp.csr_matrix, n1: int) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """``J[:, :n1], J[:, n1:]`` of a csr matrix in one pass over its entries (slicing
    columns of a csr matrix through csc costs two conversions of all of J)."""
    keep = J.indices < n1
    cs = np.concatenate([[0], np.cumsum(keep)])
    ip1 = cs[J.indptr]
    ip2 = J.indptr - ip1
    J1 = sp.csr_matrix((J.data[keep], J.indices[keep], ip1), shape=(J.shape[0], n1))
    drop = ~keep
    J2 = sp.csr_matrix((J.data[drop], J.indices[drop] - n1, ip2), shape=(J.shape[0], J.shape[1] - n1))
    return J1, J2


def _blas_threads(n: int) -> Any:
    """A context with ``n`` BLAS threads (``n = 0``: no change)."""
    if n <= 0:
        return contextlib.nullcontext()
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=n, user_api="blas")


def solve_damped(
    J: sp.csr_matrix,
    g: np.ndarray,
    mu: float,
    D: np.ndarray,
    cfg: LMConfig,
    n_point_blocks: int = 0,
    point_rows: np.ndarray | None = None,
    block: int = 2,
    precond_blocks: "list[np.ndarray] | BlockPreconditioner | None" = None,
    column_map: sp.csr_matrix | None = None,
    cache: dict | None = None,
    known_gram: tuple[np.ndarray, sp.spmatrix] | None = None,
) -> np.ndarray:
    """Solve ``(J^T J + mu diag(D)) delta = -g``, eliminating point blocks if any.

    Args:
        J: csr (R, n); g: (n,) = J^T r; D: (n,) damping scale.
        n_point_blocks, point_rows (N, k), block: see the module docstring.
        precond_blocks: CG's block-Jacobi preconditioner on the non-point columns: a
            :class:`BlockPreconditioner`, or a list of column sets (sparse blocks).
        column_map: optional (n, n) T, identity on the point columns: solve in the
            coordinates ``delta = T delta'`` instead, i.e. ``(T^T J^T J T + mu diag(D))
            delta' = -g`` with g and D given in those coordinates (``T^T J^T r`` and the
            column norms of ``J T``); returns delta'.  The reduced matrix is formed in
            J's own coordinates (its rows are sparser there) and then transformed.
        cache: a dict kept by the caller for as long as ``J`` is the same (LM's
            rejected steps re-solve with the same J and a larger mu): without point
            blocks ``J^T J`` is kept in it and formed once per J.  Measured on the
            bench's render refinement: ``J^T J`` 0.68 s of a 1.34 s solve, and 6 of its
            12 iterations rejected.
        known_gram: ``(rows, G)``: rows of J (no point rows among them) whose Gram
            matrix ``G = J[rows]^T J[rows]`` (csr (n, n), nothing in the point columns)
            the problem formed from their structure; they are left out of the sparse
            product (the instance term's ARAP rows: :meth:`ahs.fit.energy.Problem.evaluate`;
            measured on the bench's 15-frame shape stage: 212k of its 302k non-point rows).
    """
    n = J.shape[1]
    npb = n_point_blocks * block
    if npb == 0:
        S = None if cache is None else cache.get("gram")
        if S is None:
            if known_gram is None:
                S = gram(J)
            else:
                keep = np.ones(J.shape[0], dtype=bool)
                keep[known_gram[0]] = False
                S = (gram(J.tocsr()[np.flatnonzero(keep)]) + _crop(known_gram[1], n)).tocsr()
            if cache is not None:
                cache["gram"] = S
        return _solve_sym(S, -g, cfg, precond_blocks, column_map, mu * D)
    n1 = n - npb
    T1 = None
    if column_map is not None:
        T1 = column_map[:n1][:, :n1].tocsr()
        if column_map[n1:].nnz != npb:
            raise ValueError("column_map must be the identity on the point columns")
    J1, J2 = _split_columns(J.tocsr(), n1)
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
    # (Q J1)[point rows]: point p's k rows are one block row of k x 3 blocks, each
    # block multiplied by Q_p in place (the block-diagonal product, without forming it).
    Bp = _as_bsr(J1p, k, 3)
    brow = np.repeat(np.arange(N), np.diff(Bp.indptr))
    J1t = sp.bsr_matrix((np.matmul(Q[brow], Bp.data), Bp.indices, Bp.indptr), shape=Bp.shape)
    other = np.ones(J.shape[0], dtype=bool)
    other[rows_flat] = False
    if known_gram is not None:
        if not np.all(other[known_gram[0]]):
            raise ValueError("known_gram rows include point rows")
        other[known_gram[0]] = False
    J1o = J1[np.flatnonzero(other)]
    S = _bsr_gram(J1t, n1) + gram(J1o)
    if known_gram is not None:
        S = S + _crop(known_gram[1], n1)
    S = S.tocsr()
    y = np.einsum("pki,pij,pj->pk", T, Ki, g2)
    By = J1p.T @ y.ravel()
    if T1 is not None:
        By = T1.T @ By
    d1 = _solve_sym(S, -g1 + By, cfg, precond_blocks, T1, mu * D[:n1])
    z = (J1p @ (d1 if T1 is None else T1 @ d1)).reshape(N, k)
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


def column_norms2(J: sp.spmatrix, T: sp.spmatrix | None = None) -> np.ndarray:
    """(n,) squared column norms of ``J`` (R, n), or of ``J T`` with a column map T (n, n').

    Columns of T that are unit vectors (``T e_j = e_j``) keep J's own column norm; only
    the others are multiplied out (``J T[:, mixed]``, a thin product).  Forming all of
    ``J T`` for Marquardt's scaling took 0.36 s per LM iteration of the bench's shape
    stage (J: 4.7M non-zeros).
    """
    J = J.tocsr()
    n = J.shape[1]
    own = np.bincount(J.indices, weights=J.data * J.data, minlength=n)
    if T is None:
        return own
    Tc = T.tocsc()
    unit = _unit_columns(Tc)
    out = np.zeros(T.shape[1])
    out[unit] = own[unit]
    mixed = np.flatnonzero(~unit)
    if len(mixed):
        Jm = (J @ Tc[:, mixed]).tocsr()
        out[mixed] = np.bincount(Jm.indices, weights=Jm.data * Jm.data, minlength=len(mixed))
    return out


def levenberg_marquardt(
    evaluate: Callable[[Any, bool], dict],
    retract: Callable[[Any, np.ndarray], Any],
    state: Any,
    config: LMConfig = LMConfig(),
    *,
    n_point_blocks: int = 0,
    block: int = 2,
    callback: Callable[[dict], None] | None = print_progress,
    iteration_offset: int = 0,
    extra: dict | None = None,
    post_step: Callable[[Any], Any] | None = None,
    precond_blocks: "list[np.ndarray] | BlockPreconditioner | None" = None,
    clip_step: Callable[[np.ndarray], np.ndarray] | None = None,
    converged: Callable[[Any, Any], bool] | None = None,
) -> LMResult:
    """Minimise ``|r|^2`` by Levenberg-Marquardt.

    Args:
        evaluate: ``(state, jacobian) -> dict`` with "r" (R,), optional "terms"
            (name -> energy) and, when jacobian, "J" (csr (R, n), or a
            :class:`scipy.sparse.linalg.LinearOperator` together with "jtj_diag", an
            estimate of diag(J^T J): the step is then solved matrix-free by CG,
            :func:`solve_damped_operator`) and, when
            n_point_blocks > 0, "point_rows" (N, k) int; optionally "known_gram"
            (:func:`solve_damped`).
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
        converged: optional ``(previous state, new state) -> bool`` after each
            accepted step: the unknowns that matter stopped moving.  LM stops
            ("converged") after ``config.patience`` accepted steps in a row for which
            it holds (rejected steps neither count nor break the run).

    Returns:
        :class:`LMResult`.

    The fitters call :func:`minimise` with a :class:`LeastSquaresProblem` instead.
    """
    t0 = time.perf_counter()
    tim = {"evaluate": 0.0, "solve": 0.0, "post_step": 0.0}
    ta = time.perf_counter()
    ev = evaluate(state, True)
    tim["evaluate"] += time.perf_counter() - ta
    E = float(ev["r"] @ ev["r"])
    history: list[dict[str, Any]] = []
    mu, nu = config.mu0, 2.0
    reason = "max_iterations"
    n_acc = 0
    n_rej = 0
    streak = 0
    fresh = True  # g, D and the solve's cache are those of the current J
    it = 0
    if not math.isfinite(E):
        raise FloatingPointError("the starting energy is not finite")
    for it in range(1, config.max_iterations + 1):
        if time.perf_counter() - t0 > config.time_budget_s:
            reason, it = "time_budget", it - 1
            break
        ts = time.perf_counter()
        J, r = ev["J"], ev["r"]
        matrix_free = isinstance(J, spla.LinearOperator)
        Tm = None if matrix_free else ev.get("column_map")
        if fresh:
            # What depends on J and r only, kept over rejected steps (same J, larger mu).
            fresh, cache = False, {}
            g = J.rmatvec(r) if matrix_free else J.T @ r
            if Tm is not None:
                g = Tm.T @ g
            if np.max(np.abs(g), initial=0.0) < config.gtol:
                reason, it = "gradient", it - 1
                break
            if matrix_free:
                D = np.asarray(ev["jtj_diag"], dtype=np.float64).copy()
            else:
                D = column_norms2(J, Tm)
            D = np.maximum(D, 1e-12 * max(D.max(initial=0.0), 1e-300))
        try:
            with _blas_threads(config.solve_threads):
                if matrix_free:
                    delta = solve_damped_operator(J, g, mu, D, config, ev.get("preconditioner"))
                else:
                    delta = solve_damped(J, g, mu, D, config, n_point_blocks, ev.get("point_rows"), block,
                                         precond_blocks, Tm, cache, ev.get("known_gram"))
        except (RuntimeError, np.linalg.LinAlgError, ValueError) as exc:
            if isinstance(exc, ValueError) and "point" in str(exc):
                raise
            delta = np.full(J.shape[1], np.nan)
        tim["solve"] += time.perf_counter() - ts
        accepted = False
        E_new = pred = math.nan
        if Tm is not None:
            delta = Tm @ delta
        if clip_step is not None and np.all(np.isfinite(delta)):
            delta = clip_step(delta)
        if np.all(np.isfinite(delta)):
            Jd = J.matvec(delta) if matrix_free else J @ delta
            pred = -2.0 * float(Jd @ r) - float(Jd @ Jd)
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
            mu = max(mu * max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3), config.mu_min)
            nu = 2.0
            dec = E - E_new
            prev_state = state
            state, E = cand, E_new
            n_acc += 1
            ta = time.perf_counter()
            if post_step is not None:
                state = post_step(state)
                tp = time.perf_counter()
                tim["post_step"] += tp - ta
                ta = tp
            ev = evaluate(state, True)
            fresh = True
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
            "predicted": pred,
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
        if accepted and converged is not None:
            streak = streak + 1 if converged(prev_state, state) else 0
            if streak >= config.patience:
                reason = "converged"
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


@runtime_checkable
class LeastSquaresProblem(Protocol):
    """What :func:`minimise` needs of a problem: the residuals and the retraction.

    ``evaluate(state, jacobian)`` returns the dict :func:`levenberg_marquardt`
    describes; ``retract(state, delta)`` the moved state.  Optional, read when present
    (a problem without them gets the plain solver):

    - ``point_blocks`` -> ``(n, block)``: the last ``n * block`` columns are per-point
      unknowns, eliminated by the Schur complement (the lifted correspondences);
    - ``precond_blocks()``: the CG preconditioner's blocks (:class:`BlockPreconditioner`);
    - ``clip_step(delta)``: a trust region on parts of the step.

    Both fitters' problems (:class:`ahs.fit.energy.Problem`,
    :class:`ahs.fit.render_energy.RenderProblem`) implement it.
    """

    def evaluate(self, state: Any, jacobian: Any) -> dict: ...

    def retract(self, state: Any, delta: np.ndarray) -> Any: ...


def minimise(
    problem: LeastSquaresProblem,
    state: Any,
    config: LMConfig = LMConfig(),
    *,
    callback: Callable[[dict], None] | None = print_progress,
    iteration_offset: int = 0,
    extra: dict | None = None,
    post_step: Callable[[Any], Any] | None = None,
    converged: Callable[[Any, Any], bool] | None = None,
    evaluate: Callable[[Any, bool], dict] | None = None,
) -> LMResult:
    """Minimise ``problem``'s ``|r|^2`` from ``state`` by :func:`levenberg_marquardt`,
    with the problem's own point blocks, preconditioner and step clipping.

    Args:
        problem: a :class:`LeastSquaresProblem`.
        state: the start.
        config, callback, iteration_offset, extra, post_step, converged: as
            :func:`levenberg_marquardt`.
        evaluate: replaces ``problem.evaluate`` (e.g. to choose how the Jacobian is
            represented); None: the problem's.
    """
    n_pts, block = getattr(problem, "point_blocks", (0, 2))
    pre = getattr(problem, "precond_blocks", None)
    return levenberg_marquardt(
        evaluate or problem.evaluate, problem.retract, state, config,
        n_point_blocks=n_pts, block=block, callback=callback, iteration_offset=iteration_offset,
        extra=extra, post_step=post_step, precond_blocks=pre() if pre is not None else None,
        clip_step=getattr(problem, "clip_step", None), converged=converged)
