"""As-rigid-as-possible (ARAP) residuals between two meshes of the same topology.

Used by the core term (core mesh against the retargeted template) and the instance
term (each frame's instance mesh against the core) of :mod:`ahs.fit.energy`
(Taylor et al. CVPR 2014, eq. 5-6; Sorkine & Alexa, "As-rigid-as-possible surface
modeling", SGP 2007).

Definition
----------
For a mesh ``X`` (M, 3) and a reference ``Y`` (M, 3) with the same connectivity, every
*spoke* ``(i, j)`` (each undirected edge of the control mesh, once in each direction)
gives the residual::

    r_ij = (x_i - x_j) - R_i (y_i - y_j)          (3,)

with one rotation ``R_i`` per vertex.  ``ARAP(X, Y) = min_R sum_ij |r_ij|^2``.
Weights are uniform (1 per spoke): the cotangent weights of the coarse control mesh
are negative on many of its obtuse triangles, and uniform weights are what a
control-mesh regulariser needs (the limit surface, not the control mesh, carries
the geometry).

Rotations
---------
The rotations are *solved in closed form* (the "local" step of Sorkine & Alexa:
orthogonal Procrustes on ``S_i = sum_j (y_i - y_j)(x_i - x_j)^T``) every time the
residuals are evaluated, and held fixed in the Jacobian.  Because each ``R_i`` is
the minimiser, the gradient of ``min_R E`` equals the gradient with ``R`` fixed
(envelope theorem), so ``J^T r`` is exact; only the Gauss-Newton curvature ignores
how ``R`` would move.  The energy used for step acceptance always re-solves ``R``,
so an accepted step never increases the true ARAP energy.  This is the
"local/global" option of the brief, not rotations as extra LM unknowns.

All functions are pure.  Shapes: ``E`` spokes, ``M`` vertices; Jacobian columns are
the flattened vertex coordinates ``3 m + k`` of an (M, 3) array.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

__all__ = ["Spokes", "spokes_from_faces", "fit_rotations", "arap_residuals", "arap_jacobians", "spoke_gram_blocks",
           "arap_gram_blocks"]


@dataclass(frozen=True)
class Spokes:
    """Directed edges ``(i, j)`` of a mesh, both directions of every edge.

    Attributes:
        i, j: (E,) int64 vertex indices; ``R_i`` is the rotation of vertex ``i``.
        n_vertices: M.
    """

    i: np.ndarray
    j: np.ndarray
    n_vertices: int

    @property
    def n(self) -> int:
        return int(self.i.shape[0])


def spokes_from_faces(faces: np.ndarray, n_vertices: int) -> Spokes:
    """Both directions of every edge of a triangle mesh (F, 3)."""
    f = np.asarray(faces, dtype=np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    i = np.concatenate([e[:, 0], e[:, 1]])
    j = np.concatenate([e[:, 1], e[:, 0]])
    order = np.lexsort((j, i))
    return Spokes(i[order], j[order], int(n_vertices))


def fit_rotations(spokes: Spokes, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """Per-vertex rotations minimising the ARAP energy of ``X`` against ``Y``.

    Args:
        X, Y: (M, 3) current and reference vertices (any common length unit).

    Returns:
        (M, 3, 3) proper rotations ``R_i`` (det +1), argmin of
        ``sum_j |(x_i - x_j) - R_i (y_i - y_j)|^2``.
    """
    ex = X[spokes.i] - X[spokes.j]
    ey = Y[spokes.i] - Y[spokes.j]
    return _rotations(spokes, ex, ey)


def _vertex_sums(spokes: Spokes, A: np.ndarray) -> np.ndarray:
    """(..., M, 3, 3) the sum over the spokes at each vertex i of A (..., E, 3, 3)."""
    E, M = spokes.n, spokes.n_vertices
    i = spokes.i
    counts = np.bincount(i, minlength=M)
    if E and np.all(counts > 0) and np.all(i[1:] >= i[:-1]):
        # Spokes grouped by vertex (spokes_from_faces sorts them): one segmented sum,
        # several times faster than the unbuffered np.add.at.
        return np.add.reduceat(A, np.concatenate([[0], np.cumsum(counts)[:-1]]), axis=-3)
    flat = A.reshape(-1, E, 3, 3)
    out = np.zeros((len(flat), M, 3, 3))
    for o, a in zip(out, flat):
        np.add.at(o, i, a)
    return out.reshape(A.shape[:-3] + (M, 3, 3))


def _rotations(spokes: Spokes, ex: np.ndarray, ey: np.ndarray) -> np.ndarray:
    S = _vertex_sums(spokes, ey[:, :, None] * ex[:, None, :])  # sum of ey ex^T per vertex
    U, _, Vt = np.linalg.svd(S)
    R = np.einsum("mji,mkj->mik", Vt, U)  # V U^T
    neg = np.linalg.det(R) < 0
    if np.any(neg):
        Vt2 = Vt[neg].copy()
        Vt2[:, 2, :] *= -1.0
        R[neg] = np.einsum("mji,mkj->mik", Vt2, U[neg])
    return R


def arap_residuals(
    spokes: Spokes, X: np.ndarray, Y: np.ndarray, R: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """ARAP residuals ``r_ij = (x_i - x_j) - R_i (y_i - y_j)``.

    Args:
        X, Y: (M, 3) mesh and reference.
        R: (M, 3, 3) rotations to use; by default solved in closed form
            (:func:`fit_rotations`).

    Returns:
        r: (E, 3) in the units of X and Y; R: (M, 3, 3) the rotations used.
    """
    ex = X[spokes.i] - X[spokes.j]
    ey = Y[spokes.i] - Y[spokes.j]
    if R is None:
        R = _rotations(spokes, ex, ey)
    r = ex - np.einsum("eab,eb->ea", R[spokes.i], ey)
    return r, R


def arap_jacobians(spokes: Spokes, R: np.ndarray) -> tuple[sp.coo_matrix, sp.coo_matrix]:
    """Jacobians of the flattened residuals (3E,) with respect to X and Y, R fixed.

    Returns:
        J_X: coo (3E, 3M) with ``+I`` at vertex i and ``-I`` at vertex j of each spoke;
        J_Y: coo (3E, 3M) with ``-R_i`` at vertex i and ``+R_i`` at vertex j.
    """
    E, M = spokes.n, spokes.n_vertices
    a = np.arange(3)
    # COO with no duplicate entries (i != j on a spoke): callers add the entries to a
    # larger matrix, so sorting them into csr here was wasted (a third of the call).
    rows = (3 * np.arange(E)[:, None] + a).ravel()
    cx_i = (3 * spokes.i[:, None] + a).ravel()
    cx_j = (3 * spokes.j[:, None] + a).ravel()
    ones = np.ones(3 * E)
    JX = sp.coo_matrix(
        (np.concatenate([ones, -ones]), (np.concatenate([rows, rows]), np.concatenate([cx_i, cx_j]))),
        shape=(3 * E, 3 * M),
    )
    Ri = R[spokes.i]  # (E, 3, 3)
    r3 = np.broadcast_to((3 * np.arange(E)[:, None, None] + a[:, None]), (E, 3, 3)).ravel()
    ci = np.broadcast_to(3 * spokes.i[:, None, None] + a[None, None, :], (E, 3, 3)).ravel()
    cj = np.broadcast_to(3 * spokes.j[:, None, None] + a[None, None, :], (E, 3, 3)).ravel()
    JY = sp.coo_matrix(
        (np.concatenate([-Ri.ravel(), Ri.ravel()]), (np.concatenate([r3, r3]), np.concatenate([ci, cj]))),
        shape=(3 * E, 3 * M),
    )
    return JX, JY


def spoke_reverse(spokes: Spokes) -> np.ndarray:
    """(E,) index of each spoke's reverse (j, i)."""
    key = spokes.i * spokes.n_vertices + spokes.j
    rkey = spokes.j * spokes.n_vertices + spokes.i
    order = np.argsort(key, kind="stable")
    return order[np.searchsorted(key[order], rkey)]


def spoke_gram_blocks(spokes: Spokes, A: np.ndarray, reverse: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
    """The 3 x 3 blocks of ``K(A) = sum_s (e_i - e_j)(e_i - e_j)^T kron A_s`` (3M, 3M).

    ``K`` is what the Gram matrices of :func:`arap_jacobians` are made of (see
    :func:`arap_gram_blocks`).  Its block ``(i, i)`` is the sum over the spokes at
    ``i`` (either end) of ``A_s``, and block ``(i, j)`` of an edge is ``-(A_(i,j) +
    A_(j,i))``: every spoke's reverse must be a spoke too (as :func:`spokes_from_faces`
    gives them).

    Args:
        A: (..., E, 3, 3) one matrix per spoke (leading dimensions: several meshes of
            the same spokes at once), or (3, 3) for every spoke.
        reverse: :func:`spoke_reverse` of the spokes, if the caller keeps it.
    Returns:
        diag (..., M, 3, 3): block (i, i); off (..., E, 3, 3): block
        ``(spokes.i[s], spokes.j[s])``.
    """
    A = np.asarray(A, dtype=np.float64)
    if A.shape == (3, 3):
        A = np.broadcast_to(A, (spokes.n, 3, 3))
    rev = spoke_reverse(spokes) if reverse is None else reverse
    B = A + A[..., rev, :, :]
    return _vertex_sums(spokes, B), -B


def arap_gram_blocks(spokes: Spokes, R: np.ndarray, reverse: np.ndarray | None = None
                     ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The Gram matrix of the ARAP Jacobians of :func:`arap_jacobians` by blocks.

    With ``J_X`` (``+I`` at i, ``-I`` at j) and ``J_Y`` (``-R_i`` at i, ``+R_i`` at j)
    per spoke: ``J_X^T J_X = K(I)`` (a constant Laplacian), ``J_X^T J_Y = -K(R_i)`` and
    ``J_Y^T J_Y = K(R_i^T R_i)`` (:func:`spoke_gram_blocks`; ``= K(I)`` for rotations).

    Args:
        R: (..., M, 3, 3) the rotations (leading dimensions: several meshes at once).
    Returns:
        {"xx", "xy", "yy"}: (diag, off) blocks as :func:`spoke_gram_blocks` gives them.
    """
    rev = spoke_reverse(spokes) if reverse is None else reverse
    Ri = np.asarray(R)[..., spokes.i, :, :]
    xy = spoke_gram_blocks(spokes, Ri, rev)
    return {"xx": spoke_gram_blocks(spokes, np.eye(3), rev), "xy": (-xy[0], -xy[1]),
            "yy": spoke_gram_blocks(spokes, np.einsum("...eji,...ejk->...eik", Ri, Ri), rev)}
