"""Loop subdivision surface of a closed triangle control mesh (supplement sec. 4).

The surface is a union of patches, one per control face ``p``, each a map
``S_p(u) = b_p(u)^T V`` from the unit triangle
``Delta = {(u, v): u >= 0, v >= 0, u + v <= 1}``, linear in the control
vertices V (M, 3).  For a flat control mesh ``S_p(u, v) -> (1-u-v) c0 + u c1 +
v c2`` with ``(c0, c1, c2)`` the face's corners in the order of ``faces``.

* Regular faces (three corners of valence 6): Stam's 12 quartic box-spline
  basis functions (Stam 1998, appendix), exactly.
* Irregular faces: a quartic Bézier triangle whose 15 control points are fixed
  linear combinations of the control vertices, fitted by least squares to the
  exact limit surface of the patch (supplement eq. 3, exact evaluation by
  local subdivision; see :mod:`ahs.model.loop_exact`).  Corners are the exact
  limit positions; each edge curve is fitted from samples on that edge only,
  so the surface is C0 across every patch edge; at valence-6 corners the edge
  derivative is the exact one and at valence <= 4 corners the edge tangent is
  the exact limit tangent (no folds where exact derivatives vanish).  The
  supplement accepts the small C1 defects between such patches.

Every patch is therefore a quartic polynomial in (u, v), with bounded
derivatives everywhere, which is what a continuous optimiser over (face, u)
(Taylor et al. 2014, "lifting") needs.

Everything that depends only on topology lives in :class:`Patches`, built once
by :func:`build_patches`; evaluation at N points is vectorised.

Subdivision rules are those of ``igl.loop`` (Warren's beta, see
:mod:`ahs.model.loop_topology`), so :func:`subdivide` reproduces libigl.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from ahs.errors import InputError
from ahs.model import loop_exact as _ex
from ahs.model import loop_tables as _tab
from ahs.model import loop_topology as _topo

IntArray = NDArray[np.int64]
FloatArray = NDArray[np.float64]
Derivative = Literal["u", "v", "uu", "uv", "vv"] | None

#: Grid level (2**level segments per edge) of the exact samples the Bézier
#: patches are fitted to.
DEFAULT_FIT_LEVEL = 5


# --------------------------------------------------------------------------- #
# Results
# --------------------------------------------------------------------------- #


@dataclass(frozen=True, eq=False)
class Patches:
    """Topology-only description of the limit surface of a closed control mesh.

    Attributes
    ----------
    faces : (F, 3) int64 control faces, counter-clockwise seen from outside
    n_vertices : M
    valence : (M,) int64 vertex valences
    corner_valence : (F, 3) int64 valence of each face corner
    is_regular : (F,) bool, all three corners of valence 6
    n_extraordinary : (F,) int64 number of corners of valence != 6
    ev_valence : (F,) int64 valence of the extraordinary corner when there is
        exactly one; 6 on regular faces; -1 when there are several (then see
        ``corner_valence``)
    regular_net : (F, 12) int64 Stam's 12 control vertices (labelling of his
        Figure 1; lattice positions in ``loop_tables.STAM_LATTICE``) on
        regular faces, -1 on irregular ones
    neighbor_face : (F, 3) int64, face across edge j (corner j -> corner j+1)
    neighbor_edge : (F, 3) int64, index of that edge in the neighbour
    bary_map : (F, 3, 3, 3) float64; ``bary_map[f, j] @ (w, u, v)`` are the
        neighbour's barycentrics of a point given in f's barycentrics
        ``(w, u, v) = (1-u-v, u, v)``: the parameter domains unfolded across
        the shared edge (exact continuation of the box-spline parameters on
        the regular lattice).  Its inverse is the map back across the same edge.
    irregular_faces : (F_irr,) int64 faces with a Bézier patch
    irregular_slot : (F,) int64 position of a face in ``irregular_faces``, -1 if regular
    bezier_matrix : csr (15 F_irr, M); row ``15 s + n`` is Bézier control point
        n (``loop_tables.BERNSTEIN_INDICES``) of irregular face
        ``irregular_faces[s]`` as a combination of control vertices
    monomial_matrix : csr (15 F, M); row ``15 f + m`` is the coefficient of
        monomial m (``loop_tables.MONOMIAL_EXPONENTS``) of patch f: Stam's basis
        on regular faces, the Bézier triangle on irregular ones, both rewritten
        exactly in the monomial basis so that evaluation is one code path
    fit_level : grid level of the exact samples behind the Bézier fit
    topology : the validated half-edge connectivity
    """

    faces: IntArray
    n_vertices: int
    valence: IntArray
    corner_valence: IntArray
    is_regular: NDArray[np.bool_]
    n_extraordinary: IntArray
    ev_valence: IntArray
    regular_net: IntArray
    neighbor_face: IntArray
    neighbor_edge: IntArray
    bary_map: FloatArray
    irregular_faces: IntArray
    irregular_slot: IntArray
    bezier_matrix: sp.csr_matrix
    monomial_matrix: sp.csr_matrix
    fit_level: int
    topology: _topo.MeshTopology

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])


@dataclass(frozen=True, eq=False)
class SurfacePoints:
    """Limit-surface points and first derivatives.

    Attributes
    ----------
    positions : (N, 3) S(u)
    du, dv : (N, 3) dS/du and dS/dv in the patch parameters
    normals : (N, 3) unit ``du x dv`` (outward for a counter-clockwise mesh);
        zero where the tangents are degenerate
    """

    positions: FloatArray
    du: FloatArray
    dv: FloatArray
    normals: FloatArray


@dataclass(frozen=True, eq=False)
class WalkResult:
    """Outcome of :func:`walk_transport`.

    Attributes
    ----------
    face_idx : (N,) int64 end face
    uv : (N, 2) end parameters, inside the unit triangle
    delta : (N, 2) the whole requested step carried into the end face's
        parameters (walking ``-delta`` from the end retraces the path)
    n_crossings : (N,) int64 edges crossed
    complete : (N,) bool, False where ``max_crossings`` stopped the walk early
    """

    face_idx: IntArray
    uv: FloatArray
    delta: FloatArray
    n_crossings: IntArray
    complete: NDArray[np.bool_]


@dataclass(frozen=True, eq=False)
class Tessellation:
    """A watertight triangle mesh on the limit surface, linear in V.

    Attributes
    ----------
    level : segments per control edge n
    W, Wu, Wv : csr (P, M); points = W @ V, dS/du and dS/dv = Wu @ V, Wv @ V
        (derivatives in the parameters of the point's stored face)
    triangles : (T, 3) int64, T = n^2 F, counter-clockwise seen from outside
    face_idx : (P,) int64 and uv : (P, 2) the patch coordinates of each point
        (points on control edges/vertices are stored once, with one of their faces)
    """

    level: int
    W: sp.csr_matrix
    Wu: sp.csr_matrix
    Wv: sp.csr_matrix
    triangles: IntArray
    face_idx: IntArray
    uv: FloatArray

    def positions(self, V: FloatArray) -> FloatArray:
        """(P, 3) tessellation points for control vertices V (M, 3)."""
        return np.asarray(self.W @ V)

    def normals(self, V: FloatArray) -> FloatArray:
        """(P, 3) unit limit-surface normals at the tessellation points."""
        return _unit(np.cross(np.asarray(self.Wu @ V), np.asarray(self.Wv @ V)))


# --------------------------------------------------------------------------- #
# Construction
# --------------------------------------------------------------------------- #


def _readonly(*arrays: np.ndarray) -> None:
    for a in arrays:
        a.setflags(write=False)


def _bary_maps(nbr_edge: IntArray) -> FloatArray:
    """(F, 3, 3, 3) unfolding maps across each edge (see ``Patches.bary_map``)."""
    n_f = nbr_edge.shape[0]
    maps = np.zeros((n_f, 3, 3, 3))
    j = np.tile(np.arange(3), n_f)
    jg = nbr_edge.ravel()
    # With A, B the edge's corners j, j+1 and C the opposite corner of f, the
    # neighbour is (B, A, D) with D = A + B - C in the unfolded plane, hence
    # b_g(B) = b + c, b_g(A) = a + c, b_g(D) = -c.
    jp1, jp2 = (j + 1) % 3, (j + 2) % 3
    g0, g1, g2 = jg, (jg + 1) % 3, (jg + 2) % 3
    m = maps.reshape(3 * n_f, 3, 3)
    r = np.arange(3 * n_f)
    m[r, g0, jp1] = 1.0
    m[r, g0, jp2] = 1.0
    m[r, g1, j] = 1.0
    m[r, g1, jp2] = 1.0
    m[r, g2, jp2] = -1.0
    return maps


def build_patches(faces: NDArray, n_vertices: int, fit_level: int = DEFAULT_FIT_LEVEL) -> Patches:
    """Precompute the patch structure of a closed manifold control mesh.

    Parameters
    ----------
    faces : (F, 3) integer array, counter-clockwise seen from outside
    n_vertices : M, number of control vertices (all must be used)
    fit_level : the Bézier patches are fitted to the exact limit surface at a
        grid of ``2**fit_level`` segments per edge (1 <= fit_level <= 8)

    Returns
    -------
    Patches

    Raises
    ------
    InputError
        If the mesh is not a closed, oriented, vertex-manifold triangle mesh.
    """
    if not 1 <= int(fit_level) <= _ex.MAX_EXACT_LEVEL:
        raise InputError(f"fit_level must lie in [1, {_ex.MAX_EXACT_LEVEL}], got {fit_level}")
    topo = _topo.build_topology(faces, int(n_vertices))
    f = topo.faces
    n_f = f.shape[0]
    corner_valence = topo.valence[f]
    is_ev = corner_valence != 6
    n_ev = is_ev.sum(axis=1).astype(np.int64)
    is_regular = n_ev == 0
    ev_valence = np.where(n_ev == 0, 6, -1).astype(np.int64)
    one = n_ev == 1
    ev_valence[one] = corner_valence[one][is_ev[one]]

    twin = topo.twin
    nbr_face = (twin // 3).reshape(n_f, 3).astype(np.int64)
    nbr_edge = (twin % 3).reshape(n_f, 3).astype(np.int64)
    bary_map = _bary_maps(nbr_edge)

    regular_net = np.full((n_f, 12), -1, dtype=np.int64)
    reg = np.flatnonzero(is_regular)
    if len(reg):
        lookup = _topo.half_edge_lookup(topo)

        def opp(x: IntArray, y: IntArray) -> IntArray:
            return _topo.opposite_vertices(topo, lookup, x, y)

        a, b, c = f[reg, 0], f[reg, 1], f[reg, 2]
        d1, d2, d3 = opp(a, b), opp(b, c), opp(c, a)
        regular_net[reg] = np.stack(
            [opp(a, d1), opp(d3, a), d1, a, d3, opp(d1, b), b, c, opp(c, d3), opp(b, d2), d2, opp(d2, c)],
            axis=1,
        )

    irregular = np.flatnonzero(~is_regular).astype(np.int64)
    slot = np.full(n_f, -1, dtype=np.int64)
    slot[irregular] = np.arange(len(irregular))
    rows, cols, vals = [], [], []
    for s_i, face in enumerate(irregular.tolist()):
        net, local_faces = _ex.extract_patch(f, twin, face)
        ctrl = _ex.bezier_for_patch(local_faces, len(net), int(fit_level))  # (15, K)
        rows.append(np.repeat(15 * s_i + np.arange(15), len(net)))
        cols.append(np.tile(net, 15))
        vals.append(ctrl.ravel())
    if rows:
        bez = sp.csr_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
            shape=(15 * len(irregular), topo.n_vertices),
        )
        bez.eliminate_zeros()
    else:
        bez = sp.csr_matrix((0, topo.n_vertices))

    # Patch polynomials in the monomial basis, topology only.
    stam_t = _tab.STAM_MONOMIAL.T  # (15, 12)
    m_rows = [np.repeat(15 * reg[:, None] + np.arange(15)[None, :], 12, axis=1).ravel()]
    m_cols = [np.tile(regular_net[reg], (1, 15)).ravel()]
    m_vals = [np.broadcast_to(stam_t.ravel(), (len(reg), 180)).ravel()]
    mono_reg = sp.csr_matrix(
        (np.concatenate(m_vals), (np.concatenate(m_rows), np.concatenate(m_cols))),
        shape=(15 * n_f, topo.n_vertices),
    )
    if len(irregular):
        to_face = sp.csr_matrix(
            (np.ones(15 * len(irregular)),
             ((15 * irregular[:, None] + np.arange(15)).ravel(), np.arange(15 * len(irregular)))),
            shape=(15 * n_f, 15 * len(irregular)),
        )
        bern_t = sp.kron(sp.identity(len(irregular)), sp.csr_matrix(_tab.BERNSTEIN_MONOMIAL.T))
        monomial_matrix = (mono_reg + to_face @ (bern_t @ bez)).tocsr()
    else:
        monomial_matrix = mono_reg.tocsr()
    monomial_matrix.eliminate_zeros()

    _readonly(corner_valence, is_regular, n_ev, ev_valence, regular_net, nbr_face, nbr_edge,
              bary_map, irregular, slot)
    return Patches(
        faces=f,
        n_vertices=topo.n_vertices,
        valence=topo.valence,
        corner_valence=corner_valence,
        is_regular=is_regular,
        n_extraordinary=n_ev,
        ev_valence=ev_valence,
        regular_net=regular_net,
        neighbor_face=nbr_face,
        neighbor_edge=nbr_edge,
        bary_map=bary_map,
        irregular_faces=irregular,
        irregular_slot=slot,
        bezier_matrix=bez,
        monomial_matrix=monomial_matrix,
        fit_level=int(fit_level),
        topology=topo,
    )


# --------------------------------------------------------------------------- #
# Evaluation
# --------------------------------------------------------------------------- #


def linear_patches(patches: Patches) -> Patches:
    """The piecewise-linear surface of the same control mesh, in the same parameters.

    Face ``f`` becomes the flat triangle ``S(u, v) = (1-u-v) V_a + u V_b + v V_c`` of
    its corners: monomial coefficients ``1 -> V_a``, ``u -> V_b - V_a``,
    ``v -> V_c - V_a``, all higher ones zero.  Everything that works on
    :class:`Patches` (evaluation, basis matrices, the walker, tessellation) then works
    on the control mesh itself.  This is the ablation of Taylor et al. 2014, Sec. 5
    ("subdivision surface against polygon mesh"): the same energy, with normals that
    jump across edges and a surface that is no longer smooth.
    """
    f = patches.faces
    n_f = f.shape[0]
    i1 = _tab.MONOMIAL_EXPONENTS.index((1, 0))
    i2 = _tab.MONOMIAL_EXPONENTS.index((0, 1))
    rows = np.concatenate([15 * np.arange(n_f)] * 1 + [15 * np.arange(n_f) + i1] * 2
                          + [15 * np.arange(n_f) + i2] * 2)
    cols = np.concatenate([f[:, 0], f[:, 1], f[:, 0], f[:, 2], f[:, 0]])
    vals = np.concatenate([np.ones(n_f), np.ones(n_f), -np.ones(n_f), np.ones(n_f), -np.ones(n_f)])
    mono = sp.csr_matrix((vals, (rows, cols)), shape=(15 * n_f, patches.n_vertices))
    return dataclasses.replace(patches, monomial_matrix=mono)


def _check_points(patches: Patches, face_idx: NDArray, uv: NDArray) -> tuple[IntArray, FloatArray]:
    fi = np.asarray(face_idx)
    if fi.ndim != 1 or not np.issubdtype(fi.dtype, np.integer):
        raise InputError(f"face_idx must be a 1-D integer array, got shape {fi.shape} dtype {fi.dtype}")
    fi = fi.astype(np.int64, copy=False)
    u = np.asarray(uv, dtype=np.float64)
    if u.shape != (fi.shape[0], 2):
        raise InputError(f"uv must have shape ({fi.shape[0]}, 2), got {u.shape}")
    if fi.size and (fi.min() < 0 or fi.max() >= patches.n_faces):
        raise InputError(f"face indices must lie in [0, {patches.n_faces})")
    return fi, u


def _check_vertices(patches: Patches, V: NDArray) -> FloatArray:
    v = np.asarray(V, dtype=np.float64)
    if v.ndim != 2 or v.shape[0] != patches.n_vertices:
        raise InputError(f"V must have shape ({patches.n_vertices}, D), got {v.shape}")
    return v


def _unit(x: FloatArray) -> FloatArray:
    n = np.linalg.norm(x, axis=-1, keepdims=True)
    return np.divide(x, n, out=np.zeros_like(x), where=n > 0)


def evaluate(patches: Patches, face_idx: NDArray, uv: NDArray, V: NDArray) -> SurfacePoints:
    """Limit surface, tangents and normals at N patch points.

    Parameters
    ----------
    patches : from :func:`build_patches`
    face_idx : (N,) int patch (control face) of each point
    uv : (N, 2) float patch parameters in the unit triangle
    V : (M, D) control vertices (D = 3 for normals)

    Returns
    -------
    SurfacePoints with (N, D) positions, du, dv and normals; each equal to
    ``basis_matrix(...) @ V`` up to rounding.
    """
    return evaluate_coefficients(patches, face_idx, uv, patch_coefficients(patches, V))


def patch_coefficients(patches: Patches, V: NDArray) -> FloatArray:
    """(F, 15, D) monomial coefficients of every patch for control vertices V (M, D).

    The part of :func:`evaluate` that does not depend on the points (a third of a
    500-point call on the hand): callers that evaluate one surface many times (the
    closest-point projection) compute it once and use :func:`evaluate_coefficients`.
    """
    v = _check_vertices(patches, V)
    return np.asarray(patches.monomial_matrix @ v).reshape(patches.n_faces, 15, v.shape[1])


def evaluate_coefficients(patches: Patches, face_idx: NDArray, uv: NDArray, coef: FloatArray) -> SurfacePoints:
    """:func:`evaluate` from :func:`patch_coefficients` (the same values)."""
    fi, u = _check_points(patches, face_idx, uv)
    d = coef.shape[2]
    # One small gather and a batched (3 x 15) @ (15 x D) product per point.
    out = _tab.monomials_with_derivatives(u) @ coef[fi]  # (N, 3, D)
    pos, du, dv = (np.ascontiguousarray(out[:, k]) for k in range(3))
    normals = _unit(np.cross(du, dv)) if d == 3 else np.zeros_like(du)
    return SurfacePoints(positions=pos, du=du, dv=dv, normals=normals)


def basis_matrix(patches: Patches, face_idx: NDArray, uv: NDArray, derivative: Derivative = None) -> sp.csr_matrix:
    """Sparse map from control vertices to limit points (or their u/v derivatives).

    Parameters
    ----------
    patches : from :func:`build_patches`
    face_idx : (N,) int
    uv : (N, 2) float
    derivative : None (positions), ``'u'`` (dS/du), ``'v'`` (dS/dv), or a
        second derivative ``'uu'``, ``'uv'``, ``'vv'``

    Returns
    -------
    csr_matrix (N, M) W with ``W @ V`` the requested quantity as
    :func:`evaluate` computes it; for ``derivative=None`` every row sums to 1,
    otherwise to 0.
    """
    fi, u = _check_points(patches, face_idx, uv)
    n = fi.shape[0]
    mono = _monomial_rows(u, derivative)  # (N, 15)
    pick = sp.csr_matrix(
        (mono.ravel(), (np.repeat(np.arange(n), 15), (15 * fi[:, None] + np.arange(15)).ravel())),
        shape=(n, 15 * patches.n_faces),
    )
    return (pick @ patches.monomial_matrix).tocsr()


_SECOND = {
    "uu": _tab.D_U @ _tab.D_U,
    "uv": _tab.D_U @ _tab.D_V,
    "vv": _tab.D_V @ _tab.D_V,
}


def _monomial_rows(uv: FloatArray, derivative: str | None) -> FloatArray:
    """(N, 15) monomials or their derivative of the given order at N points."""
    first = {None: 0, "u": 1, "v": 2}
    if derivative in first:
        return _tab.monomials_with_derivatives(uv)[:, first[derivative]]
    if derivative in _SECOND:
        # Monomial basis vector m: d/du m = D_U m, so rows transform by D^T.
        return _tab.monomials(uv) @ _SECOND[derivative].T
    raise InputError(f"derivative must be None, 'u', 'v', 'uu', 'uv' or 'vv', not {derivative!r}")


def second_derivatives(
    patches: Patches, face_idx: NDArray, uv: NDArray, V: NDArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Second parameter derivatives of the limit surface.

    Parameters
    ----------
    face_idx : (N,) int, uv : (N, 2) float, V : (M, D) control vertices

    Returns
    -------
    S_uu, S_uv, S_vv : (N, D) each.
    """
    fi, u = _check_points(patches, face_idx, uv)
    v = _check_vertices(patches, V)
    coef = np.asarray(patches.monomial_matrix @ v).reshape(patches.n_faces, 15, v.shape[1])[fi]
    return tuple(np.einsum("nm,nmd->nd", _monomial_rows(u, k), coef) for k in ("uu", "uv", "vv"))


def exact_grid_matrix(patches: Patches, level: int, faces: NDArray | None = None) -> sp.csr_matrix:
    """Exact limit surface (no Bézier approximation) at a dyadic grid of each face.

    Regular faces use Stam's basis; irregular faces the local-subdivision
    evaluation of supplement eq. (3).  Meant for checks and for building
    data; the Bézier fit of :func:`build_patches` is fitted to exactly these
    samples at ``level = patches.fit_level``.

    Parameters
    ----------
    level : ``2**level`` segments per edge; grid order of
        ``loop_tables.triangle_grid(2**level)``, uv = grid / 2**level
    faces : (K,) face indices, default all

    Returns
    -------
    csr_matrix (K G, M), rows face-major (row ``k G + g`` is grid point g of faces[k]).
    """
    if not 0 <= int(level) <= _ex.MAX_EXACT_LEVEL:
        raise InputError(f"level must lie in [0, {_ex.MAX_EXACT_LEVEL}]")
    fl = np.arange(patches.n_faces) if faces is None else np.asarray(faces, dtype=np.int64)
    n = 2 ** int(level)
    grid = _tab.triangle_grid(n) / n
    g = grid.shape[0]
    rows, cols, vals = [], [], []
    reg_k = np.flatnonzero(patches.is_regular[fl])
    if len(reg_k):
        w = _tab.stam_weights(grid)  # (G, 12)
        net = patches.regular_net[fl[reg_k]]  # (R, 12)
        point_row = reg_k[:, None] * g + np.arange(g)[None, :]  # (R, G)
        rows.append(np.broadcast_to(point_row[:, :, None], (len(reg_k), g, 12)).ravel())
        cols.append(np.broadcast_to(net[:, None, :], (len(reg_k), g, 12)).ravel())
        vals.append(np.broadcast_to(w[None], (len(reg_k), g, 12)).ravel())
    for k in np.flatnonzero(~patches.is_regular[fl]).tolist():
        net, local_faces = _ex.extract_patch(patches.faces, patches.topology.twin, int(fl[k]))
        e = _ex.exact_grid_local(local_faces, len(net), int(level))
        rows.append(np.repeat(k * g + np.arange(g), len(net)))
        cols.append(np.tile(net, g))
        vals.append(e.ravel())
    if not rows:
        return sp.csr_matrix((0, patches.n_vertices))
    return sp.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
        shape=(len(fl) * g, patches.n_vertices),
    )


# --------------------------------------------------------------------------- #
# Walking on the surface
# --------------------------------------------------------------------------- #


def _to_bary(uv: FloatArray) -> FloatArray:
    return np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1)


def _project_to_triangle(b: FloatArray) -> FloatArray:
    b = np.maximum(b, 0.0)
    s = b.sum(axis=1, keepdims=True)
    return np.divide(b, s, out=np.full_like(b, 1.0 / 3.0), where=s > 0)


def walk_transport(
    patches: Patches,
    face_idx: NDArray,
    uv: NDArray,
    delta: NDArray,
    max_crossings: int = 64,
) -> WalkResult:
    """Move points by a parametric step, continuing across patch edges.

    The step is a straight line in the parameter plane of the start face; when
    it leaves the triangle it continues in the neighbouring patch with the
    rest of the step carried through ``Patches.bary_map``.  Points are
    processed together, one vectorised round per edge crossing.

    Parameters
    ----------
    face_idx : (N,) int start faces
    uv : (N, 2) start parameters (projected into the triangle first)
    delta : (N, 2) steps (du, dv) in the start faces' parameters
    max_crossings : bound on edge crossings per point; a walk that needs more
        stops on the edge where the bound was reached (``complete`` False)

    Returns
    -------
    WalkResult
    """
    fi, u = _check_points(patches, face_idx, uv)
    d = np.asarray(delta, dtype=np.float64)
    if d.shape != u.shape:
        raise InputError(f"delta must have shape {u.shape}, got {d.shape}")
    n = fi.shape[0]
    face = fi.copy()
    b = _project_to_triangle(_to_bary(u))
    rem = np.stack([-d[:, 0] - d[:, 1], d[:, 0], d[:, 1]], axis=1)
    total = rem.copy()
    crossings = np.zeros(n, dtype=np.int64)
    complete = np.ones(n, dtype=bool)
    active = np.flatnonzero(np.any(rem != 0.0, axis=1))
    for it in range(max_crossings + 1):
        if len(active) == 0:
            break
        ba, ra = b[active], rem[active]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(ra < 0.0, ba / -ra, np.inf)
        t = np.maximum(t, 0.0)
        i_exit = np.argmin(t, axis=1)
        t_exit = t[np.arange(len(active)), i_exit]
        done = t_exit >= 1.0
        fin = active[done]
        b[fin] = _project_to_triangle(ba[done] + ra[done])
        rem[fin] = 0.0
        go = ~done
        act = active[go]
        if len(act) == 0:
            active = act
            break
        tg = t_exit[go][:, None]
        bb = ba[go] + tg * ra[go]
        ie = i_exit[go]
        bb[np.arange(len(act)), ie] = 0.0
        bb = _project_to_triangle(bb)
        if it == max_crossings:
            b[act] = bb
            rem[act] = 0.0
            complete[act] = False
            break
        # Barycentric i vanishing means leaving through the edge opposite corner i.
        edge = (ie + 1) % 3
        fa = face[act]
        mats = patches.bary_map[fa, edge]  # (K, 3, 3)
        b[act] = _project_to_triangle(np.einsum("kij,kj->ki", mats, bb))
        rem[act] = np.einsum("kij,kj->ki", mats, (1.0 - tg) * ra[go])
        total[act] = np.einsum("kij,kj->ki", mats, total[act])
        face[act] = patches.neighbor_face[fa, edge]
        crossings[act] += 1
        active = act
    uv_out = b[:, 1:3].copy()
    return WalkResult(face_idx=face, uv=uv_out, delta=total[:, 1:3].copy(), n_crossings=crossings, complete=complete)


def map_across_edge(
    patches: Patches, face_idx: NDArray, edge: NDArray, uv: NDArray
) -> tuple[IntArray, FloatArray]:
    """Express points of a face in the parameters of the neighbour across one edge.

    Parameters
    ----------
    face_idx : (N,) int faces, edge : (N,) int edge index j (corner j -> j+1),
    uv : (N, 2) parameters in ``face_idx`` (any point of the unfolded plane)

    Returns
    -------
    face_idx : (N,) int64 neighbours and uv : (N, 2) the same points in their parameters
    (:attr:`Patches.bary_map`; exact on the shared edge).
    """
    fi, u = _check_points(patches, face_idx, uv)
    e = np.asarray(edge, dtype=np.int64)
    b = np.einsum("nij,nj->ni", patches.bary_map[fi, e], _to_bary(u))
    return patches.neighbor_face[fi, e].astype(np.int64), b[:, 1:3].copy()


def walk(
    patches: Patches, face_idx: NDArray, uv: NDArray, delta: NDArray, max_crossings: int = 64
) -> tuple[IntArray, FloatArray]:
    """Apply parametric steps on the surface (see :func:`walk_transport`).

    Parameters
    ----------
    face_idx : (N,) int, uv : (N, 2), delta : (N, 2) steps in the start faces' parameters

    Returns
    -------
    face_idx : (N,) int64 and uv : (N, 2) float64 end points, uv in the unit triangle.
    """
    r = walk_transport(patches, face_idx, uv, delta, max_crossings)
    return r.face_idx, r.uv


def tangent_to_uv(du: NDArray, dv: NDArray, step: NDArray) -> FloatArray:
    """Parametric step whose tangent image best matches a 3D step.

    Solves ``[du dv] x = step`` in the least-squares sense (pseudo-inverse,
    so a degenerate tangent frame gives the minimum-norm step).

    Parameters
    ----------
    du, dv : (N, 3) surface derivatives at the points
    step : (N, 3) desired displacements

    Returns
    -------
    (N, 2) float64 (du, dv) parameter steps.
    """
    j = np.stack([np.asarray(du, float), np.asarray(dv, float)], axis=2)  # (N, 3, 2)
    s = np.asarray(step, dtype=np.float64)
    a = np.einsum("nki,nkj->nij", j, j)
    rhs = np.einsum("nki,nk->ni", j, s)
    det = a[:, 0, 0] * a[:, 1, 1] - a[:, 0, 1] ** 2
    scale = (a[:, 0, 0] + a[:, 1, 1]) ** 2
    good = det > 1e-12 * scale
    out = np.zeros((s.shape[0], 2))
    g = np.flatnonzero(good)
    out[g, 0] = (a[g, 1, 1] * rhs[g, 0] - a[g, 0, 1] * rhs[g, 1]) / det[g]
    out[g, 1] = (a[g, 0, 0] * rhs[g, 1] - a[g, 0, 1] * rhs[g, 0]) / det[g]
    bad = np.flatnonzero(~good)
    if len(bad):
        out[bad] = np.einsum("nij,nj->ni", np.linalg.pinv(j[bad]), s[bad])
    return out


def walk_tangent(
    patches: Patches, V: NDArray, face_idx: NDArray, uv: NDArray, step: NDArray, max_crossings: int = 64
) -> tuple[IntArray, FloatArray]:
    """Move surface points by 3D tangent steps: :func:`tangent_to_uv` then :func:`walk`.

    Parameters
    ----------
    V : (M, 3) control vertices; face_idx (N,), uv (N, 2); step : (N, 3)

    Returns
    -------
    face_idx (N,) int64, uv (N, 2) float64
    """
    sp_ = evaluate(patches, face_idx, uv, V)
    return walk(patches, face_idx, uv, tangent_to_uv(sp_.du, sp_.dv, step), max_crossings)


# --------------------------------------------------------------------------- #
# Tessellation
# --------------------------------------------------------------------------- #


def grid_triangles(n: int) -> IntArray:
    """(n^2, 3) the triangles of a patch's level-``n`` grid, as indices into
    :func:`ahs.model.loop_tables.triangle_grid` (the order of a tessellation's triangles
    within each face)."""
    idx = _tab.triangle_grid_index(n)
    tris = []
    for b in range(n):
        for a in range(n - b):
            tris.append((idx[a, b], idx[a + 1, b], idx[a, b + 1]))
            if a + b <= n - 2:
                tris.append((idx[a + 1, b], idx[a + 1, b + 1], idx[a, b + 1]))
    return np.asarray(tris, dtype=np.int64)


def tessellate(patches: Patches, level: int) -> Tessellation:
    """Sample every patch on a barycentric grid and stitch a watertight mesh.

    Parameters
    ----------
    level : n >= 1 segments per control edge; (n+1)(n+2)/2 samples and n^2
        triangles per face, samples on shared edges and vertices merged

    Returns
    -------
    Tessellation with P = M + E (n-1) + F (n-1)(n-2)/2 points and n^2 F triangles.
    """
    n = int(level)
    if n < 1:
        raise InputError(f"tessellation level must be >= 1, got {level}")
    topo = patches.topology
    f = patches.faces
    n_f = f.shape[0]
    m = patches.n_vertices
    n_e = topo.edges.shape[0]
    grid = _tab.triangle_grid(n)
    a, b = grid[:, 0], grid[:, 1]
    g = grid.shape[0]
    n_int = (n - 1) * (n - 2) // 2

    gid = np.empty((n_f, g), dtype=np.int64)
    corner = [(a == 0) & (b == 0), (a == n) & (b == 0), (a == 0) & (b == n)]
    for c in range(3):
        gid[:, np.flatnonzero(corner[c])[0]] = f[:, c]
    # Position along edge j counted from corner j (edge j: corner j -> j+1).
    edge_pts = [
        ((b == 0) & (a > 0) & (a < n), a),
        ((a + b == n) & (b > 0) & (b < n), b),
        ((a == 0) & (b > 0) & (b < n), n - b),
    ]
    he_edge = topo.he_edge.reshape(n_f, 3)
    edges = topo.edges
    for j, (mask, pos) in enumerate(edge_pts):
        cols = np.flatnonzero(mask)
        if len(cols) == 0:
            continue
        e = he_edge[:, j]
        forward = edges[e, 0] == f[:, j]
        p = np.where(forward[:, None], pos[cols][None, :], n - pos[cols][None, :])
        gid[:, cols] = m + e[:, None] * (n - 1) + (p - 1)
    inner = np.flatnonzero((a > 0) & (b > 0) & (a + b < n))
    gid[:, inner] = m + n_e * (n - 1) + np.arange(n_f)[:, None] * n_int + np.arange(len(inner))[None, :]
    n_pts = m + n_e * (n - 1) + n_f * n_int

    # Each shared point is stored with the first face (in face order) that has it.
    uniq, first = np.unique(gid.ravel(), return_index=True)
    if len(uniq) != n_pts:
        raise AssertionError("tessellation numbering left gaps")
    face_of = (first // g).astype(np.int64)
    uv_of = grid[first % g] / n

    local = grid_triangles(n)
    tris = gid[:, local].reshape(-1, 3)
    w = basis_matrix(patches, face_of, uv_of)
    wu = basis_matrix(patches, face_of, uv_of, "u")
    wv = basis_matrix(patches, face_of, uv_of, "v")
    _readonly(tris, face_of, uv_of)
    return Tessellation(level=n, W=w, Wu=wu, Wv=wv, triangles=tris, face_idx=face_of, uv=uv_of)


# --------------------------------------------------------------------------- #
# Control-mesh operators
# --------------------------------------------------------------------------- #


def limit_mask_matrix(faces: NDArray, n_vertices: int) -> sp.csr_matrix:
    """Loop's limit-position mask L (M, M): limit points at the control vertices = L @ V.

    Row v: ``1 - n chi(n)`` at v and ``chi(n) = 1 / (n + 3 / (8 beta(n)))`` at
    each of its n neighbours (beta as in igl.loop).  Rows sum to 1.
    """
    return _topo.limit_mask_from_topology(_topo.build_topology(faces, int(n_vertices)))


def limit_positions(faces: NDArray, V: NDArray) -> FloatArray:
    """(M, 3) limit-surface points at the control vertices of a closed mesh."""
    v = np.asarray(V, dtype=np.float64)
    return np.asarray(limit_mask_matrix(faces, v.shape[0]) @ v)


def subdivision_matrix(faces: NDArray, n_vertices: int) -> tuple[sp.csr_matrix, IntArray]:
    """One Loop step as a matrix, numbered like ``igl.loop``.

    Returns
    -------
    S : csr (M + E, M), new vertices = S @ V
    new_faces : (4F, 3) int64
    """
    return _topo.subdivision_from_topology(_topo.build_topology(faces, int(n_vertices)))


def subdivision_matrices(faces: NDArray, n_vertices: int, levels: int) -> tuple[sp.csr_matrix, IntArray]:
    """``levels`` Loop steps composed: (S (M_levels, M), faces at that level)."""
    f = np.asarray(faces, dtype=np.int64)
    total = sp.identity(int(n_vertices), format="csr")
    m = int(n_vertices)
    for _ in range(int(levels)):
        s, f = subdivision_matrix(f, m)
        total = (s @ total).tocsr()
        m = s.shape[0]
    return total, f


def subdivide(faces: NDArray, V: NDArray, levels: int = 1) -> tuple[FloatArray, IntArray]:
    """Loop-subdivide a closed mesh ``levels`` times (same result as ``igl.loop``).

    Parameters
    ----------
    faces : (F, 3) int; V : (M, D) float; levels >= 0

    Returns
    -------
    V' : (M', D) float64 and F' : (4^levels F, 3) int64
    """
    v = np.asarray(V, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    for _ in range(int(levels)):
        s, f = subdivision_matrix(f, v.shape[0])
        v = np.asarray(s @ v)
    return v, f


__all__ = [
    "DEFAULT_FIT_LEVEL",
    "Patches",
    "SurfacePoints",
    "Tessellation",
    "WalkResult",
    "basis_matrix",
    "build_patches",
    "evaluate",
    "exact_grid_matrix",
    "limit_mask_matrix",
    "limit_positions",
    "map_across_edge",
    "second_derivatives",
    "subdivide",
    "subdivision_matrices",
    "subdivision_matrix",
    "tangent_to_uv",
    "tessellate",
    "walk",
    "walk_tangent",
    "walk_transport",
]
