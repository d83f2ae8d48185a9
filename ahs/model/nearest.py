"""Closest points on a triangle mesh that moves every step: a k-d tree of its vertices.

The fitters re-project every data point onto the tessellated limit surface of each
frame's posed mesh after every accepted LM step (:mod:`ahs.fit.correspondence`).  An
AABB tree (libigl ``point_mesh_squared_distance``) must be rebuilt for every new
mesh, and the rebuild dominates: measured on the level-4 hand tessellation (12354
vertices, 24704 triangles), 32 ms to build against 4 ms to query 500 points.  A k-d
tree of the vertices (``scipy.spatial.cKDTree``) builds in about 3 ms; the closest
triangle of a point is then searched among the triangles incident to its ``k``
nearest vertices, with the exact point-triangle distance (Ericson, "Real-Time
Collision Detection", 2005, sec. 5.1.5).

For evaluation, where exactness matters more than a rebuild, :class:`SurfaceDistance`
(an AABB tree built once, for a mesh queried many times) and
:func:`point_surface_distance` (one query) give the exact distance with libigl; the
metrics and the initialisation's template scoring use them.

The k-d tree search is exact whenever the closest triangle touches one of those ``k`` vertices,
which holds for points near a fine, even tessellation (the closest point of a
triangle whose corners are all farther than the point's ``k`` nearest vertices lies
in its interior, far from every corner).  Callers refine on the limit surface
anyway (:func:`ahs.model.closest.project_to_surface`); the test suite checks
agreement with libigl on posed hands with noise and outliers.  The render energy uses it
with ``k=1`` for the observed points its rendering misses
(:class:`ahs.fit.render_energy.RenderProblem`).
"""

from __future__ import annotations

import weakref

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["vertex_triangles", "closest_point_triangles", "closest_on_mesh", "as_mesh", "SurfaceDistance",
           "point_surface_distance"]

_ADJ: "weakref.WeakKeyDictionary[object, np.ndarray]" = weakref.WeakKeyDictionary()


def vertex_triangles(triangles: np.ndarray, n_vertices: int) -> np.ndarray:
    """(n_vertices, d) int64: the triangles incident to each vertex, d the largest
    valence; short rows repeat their first triangle (a vertex in no triangle gets
    triangle 0, so every entry is a valid index)."""
    tri = np.asarray(triangles, dtype=np.int64)
    v = tri.ravel()
    t = np.repeat(np.arange(len(tri)), 3)
    order = np.argsort(v, kind="stable")
    v, t = v[order], t[order]
    count = np.bincount(v, minlength=n_vertices)
    start = np.concatenate([[0], np.cumsum(count)[:-1]])
    d = max(int(count.max()) if len(count) else 1, 1)
    slot = np.arange(len(v)) - start[v]
    out = np.zeros((n_vertices, d), dtype=np.int64)
    has = count > 0
    out[has] = t[start[has]][:, None]
    out[v, slot] = t
    return out


def closest_point_triangles(P: np.ndarray, A: np.ndarray, B: np.ndarray, C: np.ndarray
                            ) -> tuple[np.ndarray, np.ndarray]:
    """Closest points of triangles (A, B, C) to points P, all (..., 3) broadcast.

    Returns:
        squared distances (...,) and barycentric coordinates (..., 3) of the
        closest points (weights of A, B, C; on the boundary where it is closest).
    """
    P, A, B, C = np.broadcast_arrays(*(np.asarray(x, dtype=np.float64) for x in (P, A, B, C)))
    # Coordinates as separate arrays: dot products of length-3 rows through einsum or
    # sum(axis=-1) cost several times more than three multiplies and two adds.
    a = [A[..., i] for i in range(3)]
    ab = [B[..., i] - a[i] for i in range(3)]
    ac = [C[..., i] - a[i] for i in range(3)]
    ap = [P[..., i] - a[i] for i in range(3)]
    bp = [P[..., i] - B[..., i] for i in range(3)]
    cp = [P[..., i] - C[..., i] for i in range(3)]

    def dot(x, y):
        return x[0] * y[0] + x[1] * y[1] + x[2] * y[2]

    d1, d2 = dot(ab, ap), dot(ac, ap)
    d3, d4 = dot(ab, bp), dot(ac, bp)
    d5, d6 = dot(ab, cp), dot(ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        den = va + vb + vc
        v = np.where(den != 0, vb / den, 0.0)
        w = np.where(den != 0, vc / den, 0.0)
        e_bc = (d4 - d3) + (d5 - d6)
        t_bc = np.where(e_bc != 0, (d4 - d3) / e_bc, 0.0)
        t_ac = np.where(d2 - d6 != 0, d2 / (d2 - d6), 0.0)
        t_ab = np.where(d1 - d3 != 0, d1 / (d1 - d3), 0.0)
    # Ericson's regions in his order, the first that holds wins: apply them last to first.
    regions = [
        ((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), 1.0 - t_bc, t_bc),  # edge BC
        ((d6 >= 0) & (d5 <= d6), 0.0, 1.0),  # vertex C
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0), 0.0, t_ac),  # edge AC
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0), t_ab, 0.0),  # edge AB
        ((d3 >= 0) & (d4 <= d3), 1.0, 0.0),  # vertex B
        ((d1 <= 0) & (d2 <= 0), 0.0, 0.0),  # vertex A
    ]
    for cond, vv, ww in regions:
        v = np.where(cond, vv, v)
        w = np.where(cond, ww, w)
    # P - Q = AP - v AB - w AC
    d2_out = sum((ap[i] - v * ab[i] - w * ac[i]) ** 2 for i in range(3))
    return d2_out, np.stack([1.0 - v - w, v, w], axis=-1)


def _adjacency(key: object, triangles: np.ndarray, n_vertices: int) -> np.ndarray:
    try:
        adj = _ADJ.get(key)
    except TypeError:  # not weak-referenceable: no cache
        return vertex_triangles(triangles, n_vertices)
    if adj is None or len(adj) != n_vertices:
        adj = vertex_triangles(triangles, n_vertices)
        _ADJ[key] = adj
    return adj


def closest_on_mesh(points: np.ndarray, V: np.ndarray, triangles: np.ndarray, k: int = 3,
                    cache_key: object | None = None, adjacency: np.ndarray | None = None,
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest triangle and point of a mesh for every point (see the module docstring).

    Args:
        points: (N, 3); V: (n, 3) mesh vertices; triangles: (T, 3) int.
        k: nearest vertices whose incident triangles are searched.
        cache_key: an object that owns ``triangles`` (e.g. the tessellation), under
            which the vertex-triangle adjacency is kept while it lives.
        adjacency: :func:`vertex_triangles` of the mesh, if the caller keeps it.

    Returns:
        triangle index (N,) int64, barycentrics (N, 3), squared distances (N,).
    """
    P = np.asarray(points, dtype=np.float64)
    V = np.asarray(V, dtype=np.float64)
    tri = np.asarray(triangles, dtype=np.int64)
    if len(P) == 0:
        return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0)
    if adjacency is not None:
        adj = np.asarray(adjacency, dtype=np.int64)
    elif cache_key is not None:
        adj = _adjacency(cache_key, tri, len(V))
    else:
        adj = vertex_triangles(tri, len(V))
    k = max(1, min(int(k), len(V)))
    # An unbalanced tree without compacted nodes builds in 1.9 ms against 3.9 ms for
    # the defaults on the hand's 12354 vertices, and queries as fast.
    _, near = cKDTree(V, balanced_tree=False, compact_nodes=False).query(P, k=k)
    near = np.asarray(near).reshape(len(P), k)
    cand = adj[near].reshape(len(P), -1)  # (N, k d)
    t = tri[cand]  # (N, c, 3)
    d2, bary = closest_point_triangles(P[:, None, :], V[t[..., 0]], V[t[..., 1]], V[t[..., 2]])
    # Ties are common (a point closest to a vertex or an edge is as close to every
    # triangle around it) and rounding decides them; so that the same surface point
    # gets the same triangle whatever the last bits of the input, the first candidate
    # (nearest vertex first, its triangles in order) within a relative 1e-11 of the
    # least squared distance is taken.
    dmin = d2.min(axis=1, keepdims=True)
    best = np.argmax(d2 <= dmin * (1.0 + 1e-11) + 1e-300, axis=1)
    rows = np.arange(len(P))
    return cand[rows, best], bary[rows, best], d2[rows, best]


def as_mesh(surface: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """``(V (n, 3) float64, F (m, 3) int64)``, contiguous, of a surface ``(V, F)``
    (ValueError naming the shapes otherwise)."""
    V = np.ascontiguousarray(np.asarray(surface[0], dtype=np.float64))
    F = np.ascontiguousarray(np.asarray(surface[1], dtype=np.int64))
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3:
        raise ValueError(f"a surface is (V (n, 3), F (m, 3)); got {V.shape}, {F.shape}")
    return V, F


class SurfaceDistance:
    """Exact distance from points to one triangle mesh, its AABB tree built once
    (libigl ``AABB``).

    Args:
        V: (n, 3) vertices, metres; F: (m, 3) triangles.
    """

    def __init__(self, V: np.ndarray, F: np.ndarray) -> None:
        import igl

        self.V, self.F = as_mesh((V, F))
        self._tree = igl.AABB()
        self._tree.init(self.V, self.F)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """(N,) distances (m) from points (N, 3) to the mesh."""
        P = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        if len(P) == 0:
            return np.zeros(0)
        sq = self._tree.squared_distance(self.V, self.F, P)[0]
        return np.sqrt(np.maximum(np.asarray(sq, dtype=np.float64), 0.0))


def point_surface_distance(points: np.ndarray, surface: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Exact distance (m) from each point (N, 3) to the closest point of a triangle
    mesh ``surface = (V (n, 3), F (m, 3))``, for one query (no tree kept)."""
    if np.asarray(points).size == 0:
        return np.zeros(0)
    return SurfaceDistance(*surface)(points)
