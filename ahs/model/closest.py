"""Closest points on the Loop limit surface, as surface coordinates (face, uv).

Two steps, as the correspondence fit starts its correspondences (supplement, "Lifted
optimisation": each data point starts at its closest model point): the nearest point
of a tessellation of the limit surface (:func:`ahs.model.nearest.closest_on_mesh`),
mapped back to the patch parameters of that tessellation triangle
(:func:`closest_correspondences`), then Gauss-Newton on uv with walks across patch
edges towards the limit surface itself (:func:`project_to_surface`).  Used by the
correspondence fitter, by the point likelihood of the posterior and by the tests.
"""

from __future__ import annotations

import numpy as np

from ahs.model import loop
from ahs.model import loop_tables as tab
from ahs.model import nearest

__all__ = ["closest_correspondences", "project_to_surface"]


def closest_correspondences(
    patches: loop.Patches, tess: loop.Tessellation, X: np.ndarray, points: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest points of the tessellated limit surface of control mesh X, as (face, uv).

    Args:
        patches, tess: the surface and its tessellation (level n).
        X: (M, 3) control vertices; points: (N, 3).

    Returns:
        face_idx (N,) int64, uv (N, 2), squared distances (N,) to the tessellation.
    """
    n = tess.level
    Vt = np.asarray(tess.W @ X, dtype=np.float64)
    I, bary, d2 = nearest.closest_on_mesh(points, Vt, tess.triangles, cache_key=tess)
    face = I // (n * n)
    local = loop.grid_triangles(n)[I % (n * n)]  # (N, 3) grid indices of the corners in that face
    grid = tab.triangle_grid(n) / n
    bary = np.clip(bary, 0.0, None)
    bary /= np.maximum(bary.sum(axis=1, keepdims=True), 1e-300)
    uv = np.einsum("nk,nkd->nd", bary, grid[local])
    return face.astype(np.int64), uv, d2


def project_to_surface(
    patches: loop.Patches, X: np.ndarray, points: np.ndarray, face_idx: np.ndarray, uv: np.ndarray, steps: int = 3,
    coef: np.ndarray | None = None, surface: bool = False,
):
    """Refine correspondences towards the closest limit-surface points (Gauss-Newton on uv + walk).

    Each step moves a point by the tangent-plane projection of its residual and keeps
    the move where it brings the surface point closer.

    Args:
        patches, X: the surface (control vertices (M, 3)); points (N, 3).
        face_idx (N,), uv (N, 2): the start.
        coef: :func:`ahs.model.loop.patch_coefficients` of X, if the caller has them.
        surface: also return the :class:`ahs.model.loop.SurfacePoints` at the result.

    Returns:
        face_idx (N,), uv (N, 2) [, SurfacePoints].
    """
    coef = loop.patch_coefficients(patches, X) if coef is None else coef
    fi, u = np.asarray(face_idx), np.asarray(uv)
    s = loop.evaluate_coefficients(patches, fi, u, coef)
    for _ in range(int(steps)):
        d = loop.tangent_to_uv(s.du, s.dv, points - s.positions)
        fi2, u2 = loop.walk(patches, fi, u, d)
        s2 = loop.evaluate_coefficients(patches, fi2, u2, coef)
        better = np.sum((points - s2.positions) ** 2, 1) < np.sum((points - s.positions) ** 2, 1)
        fi = np.where(better, fi2, fi)
        u = np.where(better[:, None], u2, u)
        b = better[:, None]
        s = loop.SurfacePoints(*(np.where(b, x2, x1) for x1, x2 in
                                 ((s.positions, s2.positions), (s.du, s2.du), (s.dv, s2.dv),
                                  (s.normals, s2.normals))))
    return (fi, u, s) if surface else (fi, u)
