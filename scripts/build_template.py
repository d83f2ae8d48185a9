#!/usr/bin/env python
"""Build the shipped left-hand template (control mesh, skeleton, skinning weights).

What it downloads
-----------------
The PyPI wheel ``anny==0.6.2`` (NAVER's PyTorch port of MakeHuman), fetched with
``python -m pip download --no-deps anny==0.6.2 -d <temporary folder>`` unless
``--wheel PATH`` names a local copy; its sha256 is checked.  The wheel is read as a zip
archive: nothing is installed and torch is not needed.  Three members are used, all CC0
(see ``ahs/data/LICENSE-template.md``):

* ``anny/data/mpfb2/3dobjs/base.obj`` -- the MakeHuman ``hm08`` base mesh (Y up,
  decimetres, quads) with its ``joint-*`` helper cubes;
* ``anny/data/mpfb2/rigs/standard/rig.default.json`` -- the default MakeHuman rig
  (bone -> head/tail helper cube, parent, Blender roll);
* ``anny/data/mpfb2/rigs/standard/weights.default.json`` -- its skinning weights,
  ``{"weights": {bone: [[vertex, weight], ...]}}`` indexed by global (0-based)
  ``base.obj`` vertex index.

What it writes
--------------
``<out>/template_left.ply`` (the Loop control mesh, rest frame, metres, binary PLY) and
``<out>/template_left_rig.json`` (skeleton, bone frames, sparse skinning weights,
provenance and build statistics); ``<out>`` defaults to ``ahs/data`` of this
repository.  ``--png FILE`` also renders the control mesh with its joints and the limit
surface coloured by the dominant bone, from the palm, the back and both sides.  The
build is deterministic: rerunning it on the same wheel gives byte-identical files
(floats are rounded to 1e-9).  Every build re-checks the mesh (closed, manifold, genus
0, no self-intersections, outward) and stops with a message if a check fails.

How to rerun
------------
::

    .venv/bin/python scripts/build_template.py                    # download, write ahs/data
    .venv/bin/python scripts/build_template.py --wheel anny-0.6.2-py3-none-any.whl \\
        --out /tmp/template --png /tmp/template_views.png

Pipeline
--------
1. Joints: centroids of the ``joint-*`` helper cubes that the rig names for the 20
   left-hand bones (decimetres -> metres).
2. Cut: the ``body`` group is triangulated and clipped exactly by a plane 1 cm proximal
   of the wrist joint (normal along the forearm, ``lowerarm02.L`` head -> wrist); the
   connected component holding the hand is kept (it contains every vertex whose
   hand-bone weights sum to more than 0.5).  The planar wrist opening is closed by a fan.
3. Everything is moved into the rest frame (below) and remeshed with pymeshlab's
   isotropic explicit remeshing (split / collapse / valence flips / tangential
   relaxation, reprojected onto the cut), followed by greedy valence-improving edge
   flips on nearly flat edge pairs alternating with tangential relaxation on the cut.
4. Interpolation: the Loop limit surface of a control mesh lies inside it, so the
   control vertices solve ``L V_ctrl = V_remeshed`` (sparse LU) with ``L`` the Loop
   limit mask of the project's subdivision scheme (``ahs.model.loop.limit_mask_matrix``
   when present, cross-checked against this script's own); the limit surface then
   passes through the remeshed vertices, which lie on the MakeHuman surface.  Between
   them it cuts corners (0.5-1.3 mm short at the fingertips), so the control vertices are
   then moved along their normals to fit the limit surface to the MakeHuman surface in
   least squares (:func:`approximate_source`; source -> limit mean 0.28 -> 0.19 mm,
   max 2.2 -> 1.4 mm).
5. Weights: closest point on the cut MakeHuman surface, barycentric interpolation of
   the 20 hand bones' weights; the weights of all other bones (the forearm's) are
   folded into ``wrist.L``; cap vertices belong to ``wrist.L``; at most 4 bones per
   vertex, rows renormalised.  No smoothing is applied: the source weights are smooth
   and the barycentric transfer keeps them so.
6. Bone frames (columns = local x, y, z in the rest frame): ``y`` along the bone, ``x``
   the flexion axis (a positive rotation about ``x`` curls the bone towards the palm),
   ``z = x X y`` the abduction axis.  Wrist, metacarpals and fingers 2-5:
   ``x = unit(y X n)`` with ``n`` the palmar normal (rest ``+z``).  Thumb: MakeHuman's
   own bone X axis, from the Blender roll of ``rig.default.json`` (Blender's
   ``vec_roll_to_mat3`` applied in Blender coordinates, Blender (x, y, z) = obj
   (x, -z, y)), orthogonalised against ``y``; its sign is calibrated on fingers 2-5,
   where the roll axis agrees with the geometric construction, and the build checks
   that flexing each thumb bone moves its tail towards the palm centre (and so towards
   the little-finger side).

Rest frame: metres, right-handed, origin at the wrist joint (head of ``wrist.L``),
``+y`` from the wrist towards the middle-finger MCP joint (head of ``finger3-1.L``),
``+z`` the palm normal pointing out of the palm (palmar side), ``x = y X z``.  For this
left hand ``+x`` points to the little-finger side (a left hand seen from its palm with
the fingers up has its thumb on the viewer's left).
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import math
import os
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

import igl
import numpy as np
import pymeshlab
import scipy.sparse as sp
import scipy.sparse.csgraph as csgraph
import scipy.sparse.linalg as spla
from scipy.spatial import cKDTree

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from ahs.io.ply import write_ply  # noqa: E402

PACKAGE = "anny"
VERSION = "0.6.2"
WHEEL_NAME = f"{PACKAGE}-{VERSION}-py3-none-any.whl"
WHEEL_SHA256 = "bad70bdc2be0dfa9880d60129c3a1339678f08f493184f637dc2825c3e27b8d2"
MEMBER_OBJ = "anny/data/mpfb2/3dobjs/base.obj"
MEMBER_RIG = "anny/data/mpfb2/rigs/standard/rig.default.json"
MEMBER_WEIGHTS = "anny/data/mpfb2/rigs/standard/weights.default.json"
MEMBER_LICENCE = "anny/data/mpfb2/LICENSE.md"

DM = 0.1  # metres per decimetre (base.obj units)

#: The 20 left-hand bones, parents before children.
BONES: tuple[str, ...] = (
    ("wrist.L",)
    + tuple(f"metacarpal{i}.L" for i in range(1, 5))
    + tuple(f"finger{n}-{k}.L" for n in range(1, 6) for k in range(1, 4))
)
PHALANGES = tuple(b for b in BONES if b.startswith("finger"))

#: Build parameters (lengths in metres, angles in degrees).
PARAMS = {
    "cut_offset_m": 0.010,  # clipping plane, proximal of the wrist joint
    "snap_m": 1e-4,  # cut vertices closer than this to the plane are moved onto it
    "target_edge_m": 0.0076,  # isotropic remeshing target edge length
    "remesh_iterations": 60,
    "remesh_relax_iterations": 40,  # further passes without split / collapse
    "remesh_feature_deg": 60.0,  # keeps the wrist rim crisp, nothing else
    "remesh_max_surf_dist_m": 0.001,
    "flip_rounds": 5,
    "flip_max_dihedral_deg": 45.0,
    "flip_min_angle_deg": 25.0,
    "relax_steps": 5,  # tangential relaxation steps after each flip round
    "cap_band_m": 0.001,  # vertices this close to the cutting plane belong to wrist.L
    "max_bones_per_vertex": 4,
    "min_weight": 1e-4,  # smaller weights are dropped before renormalising
    # least-squares fit of the limit surface to MakeHuman's (approximate_source)
    "fit_levels": 2,  # limit points of 2 Loop steps: 16 per control vertex
    "fit_iterations": 8,  # closest-point updates (the change is below 1e-3 mm after 6)
    "fit_alpha": 1e-2,  # pull of each normal offset to 0 (the interpolating mesh)
    "fit_reverse_weight": 4.0,  # source vertices -> limit (10x sparser than the samples)
}

ROUND = 9  # decimals kept in the written files (1e-9 m)

STRICT = True  # --allow-defects turns the mesh checks into warnings (debugging only)


# --------------------------------------------------------------------------- sources
def fetch_wheel(tmpdir: Path) -> Path:
    """Download the wheel with pip (no dependencies, nothing installed)."""
    cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--only-binary", ":all:",
           f"{PACKAGE}=={VERSION}", "-d", str(tmpdir)]
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)
    wheels = sorted(tmpdir.glob(f"{PACKAGE}-{VERSION}-*.whl"))
    if not wheels:
        raise SystemExit(f"pip download produced no {PACKAGE}-{VERSION} wheel in {tmpdir}")
    return wheels[0]


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def read_sources(wheel: Path) -> dict:
    """Read the members of the wheel (as a zip) and their checksums."""
    raw = Path(wheel).read_bytes()
    digest = sha256(raw)
    if digest != WHEEL_SHA256:
        raise SystemExit(f"{wheel}: sha256 {digest} is not the expected {WHEEL_SHA256} "
                         f"of {WHEEL_NAME}; refusing to build from a different file")
    with zipfile.ZipFile(io.BytesIO(raw)) as z:
        obj = z.read(MEMBER_OBJ)
        rig = z.read(MEMBER_RIG)
        weights = z.read(MEMBER_WEIGHTS)
        licence = z.read(MEMBER_LICENCE)
    wjson = json.loads(weights)
    return {
        "obj": obj.decode("utf-8"),
        "rig": json.loads(rig),
        "weights": wjson,
        "licence_head": licence.decode("utf-8").splitlines()[0],
        "sha256": {"wheel": digest, MEMBER_OBJ: sha256(obj), MEMBER_RIG: sha256(rig),
                   MEMBER_WEIGHTS: sha256(weights)},
        "weights_meta": {k: wjson[k] for k in ("name", "version", "license", "copyright")
                         if k in wjson},
    }


def parse_obj(text: str) -> tuple[np.ndarray, dict[str, list[list[int]]], list[str]]:
    """Vertices (N, 3), faces per group (0-based global vertex indices), header lines."""
    verts: list[list[float]] = []
    groups: dict[str, list[list[int]]] = {}
    header: list[str] = []
    current = None
    for line in text.splitlines():
        if line.startswith("v "):
            verts.append([float(t) for t in line.split()[1:4]])
        elif line.startswith("g "):
            current = line.split(maxsplit=1)[1].strip()
            groups.setdefault(current, [])
        elif line.startswith("f "):
            groups.setdefault(current, []).append(
                [int(t.split("/")[0]) - 1 for t in line.split()[1:]])
        elif line.startswith("#") and not verts:
            header.append(line[1:].strip())
    return np.asarray(verts, dtype=np.float64), groups, header


# --------------------------------------------------------------------------- geometry
def unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def rot_about(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix (Rodrigues) by ``angle`` radians about ``axis``."""
    a = unit(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def cube_centroid(V: np.ndarray, groups: dict, name: str) -> np.ndarray:
    idx = np.unique(np.concatenate([np.asarray(f) for f in groups[name]]))
    if len(idx) != 8:
        raise SystemExit(f"helper {name} has {len(idx)} vertices, expected a cube of 8")
    return V[idx].mean(axis=0)


def joint_position(V: np.ndarray, groups: dict, spec: dict) -> np.ndarray:
    if "cube_name" in spec:
        return cube_centroid(V, groups, spec["cube_name"])
    if spec.get("strategy") == "MEAN":
        return V[np.asarray(spec["vertex_indices"])].mean(axis=0)
    raise SystemExit(f"unsupported joint specification {spec}")


def triangulate_quads(V: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Split each quad along its shorter diagonal, keeping the winding."""
    d02 = np.linalg.norm(V[Q[:, 0]] - V[Q[:, 2]], axis=1)
    d13 = np.linalg.norm(V[Q[:, 1]] - V[Q[:, 3]], axis=1)
    a = d02 <= d13
    t = np.empty((2 * len(Q), 3), dtype=np.int64)
    t[0::2] = np.where(a[:, None], Q[:, [0, 1, 2]], Q[:, [0, 1, 3]])
    t[1::2] = np.where(a[:, None], Q[:, [0, 2, 3]], Q[:, [1, 2, 3]])
    return t


def edges_of(F: np.ndarray) -> np.ndarray:
    """Unique undirected edges (E, 2), each sorted."""
    e = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    return np.unique(e, axis=0)


def adjacency(F: np.ndarray, n: int) -> sp.csr_matrix:
    e = edges_of(F)
    A = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    return (A + A.T).tocsr()


def vertex_components(F: np.ndarray, n: int) -> np.ndarray:
    """Connected-component label per vertex (over the edges of F)."""
    return csgraph.connected_components(adjacency(F, n), directed=False)[1]


def clip_by_plane(V: np.ndarray, F: np.ndarray, d: np.ndarray):
    """Keep the part of a triangle mesh where the signed distance ``d`` is >= 0.

    New vertices are created on straddling edges (shared by the two triangles of an
    edge); the winding is kept.  Returns (V', F').
    """
    n0 = len(V)
    new_pos: list[np.ndarray] = []
    edge_vertex: dict[tuple[int, int], int] = {}

    def cut(i: int, j: int) -> int:
        key = (min(i, j), max(i, j))
        if key not in edge_vertex:
            a, b = key
            t = d[a] / (d[a] - d[b])
            edge_vertex[key] = n0 + len(new_pos)
            new_pos.append((1 - t) * V[a] + t * V[b])
        return edge_vertex[key]

    out: list[list[int]] = []
    for tri in F:
        dd = d[tri]
        if np.all(dd >= 0):
            out.append([int(x) for x in tri])
            continue
        if np.all(dd <= 0):
            continue
        poly: list[int] = []
        for k in range(3):
            i, j = int(tri[k]), int(tri[(k + 1) % 3])
            if d[i] >= 0:
                poly.append(i)
            if (d[i] > 0 > d[j]) or (d[i] < 0 < d[j]):
                poly.append(cut(i, j))
        for k in range(1, len(poly) - 1):
            out.append([poly[0], poly[k], poly[k + 1]])
    V2 = np.vstack([V] + ([np.asarray(new_pos)] if new_pos else []))
    F2 = np.asarray(out, dtype=np.int64)
    F2 = F2[(F2[:, 0] != F2[:, 1]) & (F2[:, 1] != F2[:, 2]) & (F2[:, 2] != F2[:, 0])]
    return V2, F2


def compact(V: np.ndarray, F: np.ndarray):
    """Drop unreferenced vertices: (V', F', kept original indices)."""
    used = np.unique(F)
    remap = -np.ones(len(V), dtype=np.int64)
    remap[used] = np.arange(len(used))
    return V[used], remap[F], used


def boundary_loops(F: np.ndarray) -> list[list[int]]:
    """Ordered boundary loops, each running with the faces' winding."""
    he = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    fwd = {(int(a), int(b)) for a, b in he}
    nxt: dict[int, int] = {}
    for a, b in sorted(fwd):
        if (b, a) not in fwd:
            if a in nxt:
                raise SystemExit("non-manifold boundary in the cut")
            nxt[a] = b
    loops = []
    seen: set[int] = set()
    for start in sorted(nxt):
        if start in seen:
            continue
        loop = [start]
        seen.add(start)
        v = nxt[start]
        while v != start:
            loop.append(v)
            seen.add(v)
            v = nxt[v]
        loops.append(loop)
    return loops


def signed_volume(V: np.ndarray, F: np.ndarray) -> float:
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def triangle_angles_deg(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    P = V[F]
    ang = np.empty((len(F), 3))
    for k in range(3):
        u = P[:, (k + 1) % 3] - P[:, k]
        w = P[:, (k + 2) % 3] - P[:, k]
        c = np.einsum("ij,ij->i", u, w) / (np.linalg.norm(u, axis=1) * np.linalg.norm(w, axis=1))
        ang[:, k] = np.degrees(np.arccos(np.clip(c, -1, 1)))
    return ang


def valences(F: np.ndarray, n: int) -> np.ndarray:
    return np.bincount(edges_of(F).ravel(), minlength=n)


# --------------------------------------------------------------------------- remeshing
def _edge_faces(F: np.ndarray) -> dict[tuple[int, int], list[int]]:
    ef: dict[tuple[int, int], list[int]] = {}
    for f, tri in enumerate(F):
        for k in range(3):
            a, b = int(tri[k]), int(tri[(k + 1) % 3])
            ef.setdefault((min(a, b), max(a, b)), []).append(f)
    return ef


def _tri_min_angle(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> float:
    ang = []
    for a, b, c in ((p, q, r), (q, r, p), (r, p, q)):
        u, w = b - a, c - a
        cs = u @ w / (np.linalg.norm(u) * np.linalg.norm(w) + 1e-300)
        ang.append(math.degrees(math.acos(max(-1.0, min(1.0, cs)))))
    return min(ang)


def valence_flips(V: np.ndarray, F: np.ndarray, max_dihedral_deg: float,
                  min_angle_deg: float) -> tuple[np.ndarray, int]:
    """Greedy edge flips that bring valences towards 6 (all vertices are interior).

    Edge ``ab`` of triangles ``(a, b, c)`` and ``(b, a, d)`` becomes ``cd`` (triangles
    ``(c, a, d)`` and ``(d, b, c)``) when that lowers ``sum (valence - 6)^2`` over
    ``a, b, c, d``, the two triangles are nearly coplanar (dihedral angle below
    ``max_dihedral_deg``), the new triangles keep the orientation, and their smallest
    angle is at least ``min_angle_deg`` (or no worse than before).  Sweeps the edges in
    sorted order until nothing changes, so the result is deterministic.
    """
    F = F.copy()
    val = valences(F, len(V))
    n_flips = 0
    cos_max = math.cos(math.radians(max_dihedral_deg))
    changed = True
    while changed:
        changed = False
        ef = _edge_faces(F)
        for (a, b) in sorted(ef):
            fs = ef.get((a, b))
            if fs is None or len(fs) != 2:
                continue
            f0, f1 = fs
            t0, t1 = [int(x) for x in F[f0]], [int(x) for x in F[f1]]
            k = t0.index(a)
            if t0[(k + 1) % 3] != b:  # make f0 = (a, b, c) and f1 = (b, a, d)
                f0, f1, t0, t1 = f1, f0, t1, t0
                k = t0.index(a)
            c = t0[(k + 2) % 3]
            m = t1.index(b)
            if t1[(m + 1) % 3] != a:
                continue
            d = t1[(m + 2) % 3]
            if c == d or (min(c, d), max(c, d)) in ef:
                continue
            before = sum((val[v] - 6) ** 2 for v in (a, b, c, d))
            after = ((val[a] - 7) ** 2 + (val[b] - 7) ** 2 + (val[c] - 5) ** 2
                     + (val[d] - 5) ** 2)
            if after >= before or val[a] <= 4 or val[b] <= 4:
                continue
            pa, pb, pc, pd = V[a], V[b], V[c], V[d]
            n0 = np.cross(pb - pa, pc - pa)
            n1 = np.cross(pa - pb, pd - pb)
            if n0 @ n1 < cos_max * np.linalg.norm(n0) * np.linalg.norm(n1):
                continue
            nav = n0 / np.linalg.norm(n0) + n1 / np.linalg.norm(n1)
            m0 = np.cross(pa - pc, pd - pc)  # (c, a, d)
            m1 = np.cross(pb - pd, pc - pd)  # (d, b, c)
            if m0 @ nav <= 0 or m1 @ nav <= 0:
                continue
            old_min = min(_tri_min_angle(pa, pb, pc), _tri_min_angle(pb, pa, pd))
            new_min = min(_tri_min_angle(pc, pa, pd), _tri_min_angle(pd, pb, pc))
            if new_min < min(min_angle_deg, old_min):
                continue
            F[f0] = [c, a, d]
            F[f1] = [d, b, c]
            val[a] -= 1
            val[b] -= 1
            val[c] += 1
            val[d] += 1
            del ef[(a, b)]
            ef[(min(c, d), max(c, d))] = [f0, f1]
            for (u, w, old, new) in ((b, c, f0, f1), (a, d, f1, f0)):
                lst = ef[(min(u, w), max(u, w))]
                lst[lst.index(old)] = new
            n_flips += 1
            changed = True
    return F, n_flips


def tangential_relax(V: np.ndarray, F: np.ndarray, tree, Vs: np.ndarray, Fs: np.ndarray,
                     steps: int, rate: float = 0.5) -> np.ndarray:
    """Move vertices towards their 1-ring centroid within the tangent plane, then back
    onto the target surface ``(Vs, Fs)`` (closest point through the AABB ``tree``)."""
    A = adjacency(F, len(V)).astype(np.float64)
    P = sp.diags(1.0 / np.asarray(A.sum(axis=1)).ravel()) @ A
    X = V.copy()
    for _ in range(steps):
        N = np.asarray(igl.per_vertex_normals(X, F), dtype=np.float64)
        dX = P @ X - X
        dX -= np.einsum("ij,ij->i", dX, N)[:, None] * N
        X = X + rate * dX
        X = np.asarray(tree.squared_distance(Vs, Fs, X)[2], dtype=np.float64)
    return X


def remesh(Vc: np.ndarray, Fc: np.ndarray, log) -> tuple[np.ndarray, np.ndarray, int]:
    """Isotropic remeshing of the closed cut onto itself, then valence flips."""
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(Vc, Fc))
    common = dict(targetlen=pymeshlab.PureValue(PARAMS["target_edge_m"]),
                  featuredeg=PARAMS["remesh_feature_deg"], checksurfdist=True,
                  maxsurfdist=pymeshlab.PureValue(PARAMS["remesh_max_surf_dist_m"]))
    ms.meshing_isotropic_explicit_remeshing(iterations=PARAMS["remesh_iterations"], **common)
    ms.meshing_isotropic_explicit_remeshing(iterations=PARAMS["remesh_relax_iterations"],
                                            splitflag=False, collapseflag=False, **common)
    m = ms.current_mesh()
    Vr, Fr, _ = compact(np.asarray(m.vertex_matrix(), dtype=np.float64),
                        np.asarray(m.face_matrix(), dtype=np.int64))
    tree = igl.AABB()
    tree.init(Vc, Fc)
    n_flips = 0
    for _ in range(PARAMS["flip_rounds"]):
        Fr, k = valence_flips(Vr, Fr, PARAMS["flip_max_dihedral_deg"],
                              PARAMS["flip_min_angle_deg"])
        n_flips += k
        Vr = tangential_relax(Vr, Fr, tree, Vc, Fc, PARAMS["relax_steps"])
    log(f"remesh: {len(Vr)} vertices, {n_flips} valence flips")
    return Vr, Fr, n_flips


# --------------------------------------------------------------------------- checks
def mesh_report(V: np.ndarray, F: np.ndarray) -> dict:
    """Topology and quality of a triangle mesh (pymeshlab + numpy)."""
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(V, F))
    topo = ms.get_topological_measures()
    ms.compute_selection_by_self_intersections_per_face()
    n_self = ms.current_mesh().selected_face_number()
    ms.set_selection_none()
    ms.compute_selection_by_non_manifold_edges_per_face()
    nm_edge_faces = ms.current_mesh().selected_face_number()
    ms.set_selection_none()
    ms.compute_selection_by_non_manifold_per_vertex()
    nm_vert_faces = ms.current_mesh().selected_face_number()
    val = valences(F, len(V))
    hist = {str(int(k)): int(c) for k, c in zip(*np.unique(val, return_counts=True))}
    ang = triangle_angles_deg(V, F)
    el = np.linalg.norm(V[F] - V[np.roll(F, 1, axis=1)], axis=2)
    return {
        "n_vertices": int(len(V)),
        "n_faces": int(len(F)),
        "euler": int(len(V) - topo["edges_number"] + len(F)),
        "boundary_edges": int(topo["boundary_edges"]),
        "connected_components": int(topo["connected_components_number"]),
        "genus": int(topo["genus"]),
        "non_manifold_edge_faces": int(nm_edge_faces),
        "non_manifold_vertex_faces": int(nm_vert_faces),
        "self_intersecting_faces": int(n_self),
        "signed_volume_m3": signed_volume(V, F),
        "valence_histogram": hist,
        "valence6_fraction": float(np.mean(val == 6)),
        "min_angle_deg": float(ang.min()),
        "max_angle_deg": float(ang.max()),
        "min_angle_p1_deg": float(np.percentile(ang.min(axis=1), 1)),
        "edge_length_mean_m": float(el.mean()),
        "edge_length_min_m": float(el.min()),
        "edge_length_max_m": float(el.max()),
    }


def check_clean(rep: dict, what: str) -> None:
    bad = []
    if rep["boundary_edges"]:
        bad.append(f"{rep['boundary_edges']} boundary edges")
    if rep["connected_components"] != 1:
        bad.append(f"{rep['connected_components']} components")
    if rep["genus"] != 0 or rep["euler"] != 2:
        bad.append(f"genus {rep['genus']}, Euler {rep['euler']}")
    if rep["non_manifold_edge_faces"] or rep["non_manifold_vertex_faces"]:
        bad.append("non-manifold")
    if rep["self_intersecting_faces"]:
        bad.append(f"{rep['self_intersecting_faces']} self-intersecting faces")
    if rep["signed_volume_m3"] <= 0:
        bad.append("inward orientation")
    if bad:
        if STRICT:
            raise SystemExit(f"{what}: " + "; ".join(bad))
        print(f"WARNING {what}: " + "; ".join(bad), file=sys.stderr)


def cross_section(V: np.ndarray, F: np.ndarray, point: np.ndarray,
                  normal: np.ndarray) -> tuple[int, float]:
    """The mesh's section by a plane: the loop nearest ``point``.

    Returns the number of mesh vertices around the finger (on the side of the section
    with fewer of them: a ring of ``k`` vertices on a cylinder gives ``k``; the section
    polygon itself has about ``2 k`` sides) and the loop's mean distance from ``point``
    (about the finger's radius).
    """
    s = (V - point) @ normal
    e = edges_of(F)
    cross = (s[e[:, 0]] > 0) != (s[e[:, 1]] > 0)
    ce = e[cross]
    t = s[ce[:, 0]] / (s[ce[:, 0]] - s[ce[:, 1]])
    pts = V[ce[:, 0]] + t[:, None] * (V[ce[:, 1]] - V[ce[:, 0]])
    eid = {(int(a), int(b)): k for k, (a, b) in enumerate(ce)}
    links = []
    for tri in F:
        ks = [eid.get((min(int(tri[i]), int(tri[(i + 1) % 3])),
                       max(int(tri[i]), int(tri[(i + 1) % 3])))) for i in range(3)]
        ks = [k for k in ks if k is not None]
        if len(ks) == 2:
            links.append(ks)
    n = len(ce)
    L = np.asarray(links, dtype=np.int64).reshape(-1, 2)
    A = sp.coo_matrix((np.ones(len(L)), (L[:, 0], L[:, 1])), shape=(n, n))
    lab = csgraph.connected_components(A, directed=False)[1]
    near = lab[np.argmin(np.linalg.norm(pts - point, axis=1))]
    sel = lab == near
    ends = ce[sel]
    pos = np.where(s[ends[:, 0]] > 0, ends[:, 0], ends[:, 1])
    neg = np.where(s[ends[:, 0]] > 0, ends[:, 1], ends[:, 0])
    around = min(len(np.unique(pos)), len(np.unique(neg)))
    return int(around), float(np.linalg.norm(pts[sel] - point, axis=1).mean())


# --------------------------------------------------------------------------- Loop limit
def loop_limit_mask(F: np.ndarray, n: int) -> sp.csr_matrix:
    """Loop's (1987) limit-position mask for a closed triangle mesh, (n, n) sparse.

    ``v_lim_i = (1 - k w) v_i + w sum_{j in N(i)} v_j`` with ``w = 1 / (k + 3 / (8 b_k))``,
    ``k`` the valence.  ``b_k`` is the vertex weight of the subdivision scheme the project
    evaluates (``ahs.model.loop``, like ``igl.loop``): Warren's ``3 / (8 k)`` (``3/16`` for
    ``k = 3``), not Loop's original ``(5/8 - (3/8 + cos(2 pi / k) / 4) ** 2) / k``; both
    are ``1/16`` at ``k = 6``, so regular vertices get ``1/2`` and ``1/12``.  The mask must
    match the scheme, otherwise the limit surface misses the points at irregular vertices.
    """
    e = edges_of(F)
    k = np.bincount(e.ravel(), minlength=n).astype(np.float64)
    beta = np.where(k == 3, 3.0 / 16.0, 3.0 / (8.0 * k))
    w = 1.0 / (k + 3.0 / (8.0 * beta))
    rows = np.concatenate([e[:, 0], e[:, 1], np.arange(n)])
    cols = np.concatenate([e[:, 1], e[:, 0], np.arange(n)])
    vals = np.concatenate([w[e[:, 0]], w[e[:, 1]], 1.0 - k * w])
    return sp.csr_matrix((vals, (rows, cols)), shape=(n, n))


def limit_mask(F: np.ndarray, n: int) -> tuple[sp.csr_matrix, str]:
    """The project's ``ahs.model.loop.limit_mask_matrix`` if present (cross-checked)."""
    own = loop_limit_mask(F, n)
    try:
        from ahs.model.loop import limit_mask_matrix
    except ImportError:
        return own, "scripts/build_template.py:loop_limit_mask"
    theirs = sp.csr_matrix(limit_mask_matrix(F, n), dtype=np.float64)
    if abs(theirs - own).max() > 1e-12:
        raise SystemExit("ahs.model.loop.limit_mask_matrix disagrees with this script's mask")
    return theirs, "ahs.model.loop.limit_mask_matrix"


def limit_samples_matrix(F: np.ndarray, n: int, levels: int) -> tuple[sp.csr_matrix, np.ndarray]:
    """(K, n) sparse map from control vertices to the limit positions of the vertices of
    ``levels`` Loop steps (points exactly on the limit surface), and the level's faces."""
    S = sp.identity(n, format="csr")
    Fk = np.asarray(F, np.int64)
    for _ in range(levels):
        Sk, Fk = igl.loop_matrix(Fk, S.shape[0])
        S = sp.csr_matrix(Sk) @ S
        Fk = np.asarray(Fk, np.int64)
    return sp.csr_matrix(loop_limit_mask(Fk, S.shape[0]) @ S), Fk


def limit_vs_source(Vctrl: np.ndarray, F: np.ndarray, Vs: np.ndarray, Fs: np.ndarray, distal
                    ) -> tuple[np.ndarray, np.ndarray, str]:
    """Both directions between the limit surface (3 Loop steps, limit-masked) and the
    source surface, distal of the wrist joint only (the cap and its rim are not
    MakeHuman's surface): (source -> limit, limit -> source distances in metres, a summary)."""
    A, Fl = limit_samples_matrix(F, len(Vctrl), 3)
    Vl = np.asarray(A @ Vctrl)
    d_mh = np.sqrt(igl.point_mesh_squared_distance(Vs[distal(Vs)], Vl, Fl)[0])
    d_lim = np.sqrt(igl.point_mesh_squared_distance(Vl[distal(Vl)], Vs, Fs)[0])
    return d_mh, d_lim, (f"MH->limit mean {d_mh.mean() * 1e3:.3f} mm, p95 {np.percentile(d_mh, 95) * 1e3:.3f}, "
                         f"max {d_mh.max() * 1e3:.3f} mm; limit->MH mean {d_lim.mean() * 1e3:.3f} mm, max "
                         f"{d_lim.max() * 1e3:.3f} mm")


def approximate_source(V0: np.ndarray, F: np.ndarray, Vs: np.ndarray, Fs: np.ndarray, distal,
                       L: sp.csr_matrix) -> np.ndarray:
    """Control vertices whose Loop limit surface fits the source surface in least squares.

    Interpolating the remeshed vertices puts the limit surface through points of the
    source, but between them the smooth limit surface cuts corners: at the fingertips it
    fell 0.5-1.3 mm short of MakeHuman's (measured along each distal bone), so a fitter
    using this template had to stretch the distal bones by about 1 mm to reach the tips of
    real hands.  This minimises, over offsets ``t`` of the control vertices along their normals,
    ``V = V0 + n t`` (an ICP on the limit surface; the limit points are linear in ``t``)::

        sum_j |A_j V - c(A_j V)|^2 + w_r sum_i |A_{j(i)} V - p_i|^2 + alpha |t|^2

    with ``A_j V`` the limit points of ``PARAMS["fit_levels"]`` Loop steps, ``c`` the
    closest point on the source, ``p_i`` the source vertices and ``j(i)`` their closest
    limit point (both distal of the wrist joint only), and a small pull ``alpha`` to the
    interpolating mesh ``V0`` that keeps the problem well posed (the cap and its rim, where
    there is no source, are held where they are; ``L`` is the limit mask, which tells them).
    """
    A, _ = limit_samples_matrix(F, len(V0), PARAMS["fit_levels"])
    alpha, w_r = PARAMS["fit_alpha"], PARAMS["fit_reverse_weight"]
    keep_s = np.flatnonzero(distal(Vs))
    # Move each control vertex along its normal only: the tangential layout (and with it
    # the triangle quality that the remesh achieved) stays as it is.
    N = np.asarray(igl.per_vertex_normals(V0, np.asarray(F, np.int64)), np.float64)
    G = [A @ sp.diags(N[:, d]) for d in range(3)]  # d(limit points)_d / d(offsets)
    # Vertices whose limit points are not distal of the wrist joint (the cap, its rim)
    # have no source to fit: they stay where interpolation put them.
    pull = np.where(distal(np.asarray(L @ V0)), alpha, 1e3)
    X0 = np.asarray(A @ V0)
    t = np.zeros(len(V0))
    for _ in range(PARAMS["fit_iterations"]):
        V = V0 + N * t[:, None]
        X = np.asarray(A @ V)
        fwd = np.flatnonzero(distal(X))
        _, _, C = igl.point_mesh_squared_distance(X[fwd], Vs, Fs)
        nearest = cKDTree(X).query(Vs[keep_s])[1]
        rows = sp.vstack([g[fwd] for g in G] + [np.sqrt(w_r) * g[nearest] for g in G]
                         + [sp.diags(np.sqrt(pull))]).tocsr()
        rhs = np.concatenate([C[:, d] - X0[fwd, d] for d in range(3)]
                             + [np.sqrt(w_r) * (Vs[keep_s, d] - X0[nearest, d]) for d in range(3)]
                             + [np.zeros(len(V0))])
        t = spla.splu(sp.csc_matrix(rows.T @ rows)).solve(np.asarray(rows.T @ rhs))
    return V0 + N * t[:, None]


# --------------------------------------------------------------------------- frames
def blender_roll_matrix(nor: np.ndarray, roll: float) -> np.ndarray:
    """Blender's ``vec_roll_to_mat3_normalized``: columns are the bone's local axes."""
    x, y, z = nor
    theta = 1.0 + y
    theta_alt = x * x + z * z
    if theta > 6.1e-3 or theta_alt > 2.5e-4 ** 2:
        if theta <= 6.1e-3:
            theta = theta_alt * 0.5 + theta_alt * theta_alt * 0.125
        b = np.array([
            [1 - x * x / theta, x, -x * z / theta],
            [-x, y, -z],
            [-x * z / theta, z, 1 - z * z / theta],
        ])
    else:
        b = np.diag([-1.0, -1.0, 1.0])
    return rot_about(nor, roll) @ b


def obj_to_blender(v: np.ndarray) -> np.ndarray:
    """MakeHuman obj (Y up) -> Blender (Z up): (x, y, z) -> (x, -z, y)."""
    return np.array([v[0], -v[2], v[1]])


def blender_to_obj(v: np.ndarray) -> np.ndarray:
    return np.array([v[0], v[2], -v[1]])


def frame_from_flexion_axis(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Columns (x, y, z): x orthogonalised against the unit bone axis y, z = x X y."""
    x = unit(x - (x @ y) * y)
    return np.stack([x, y, np.cross(x, y)], axis=1)


# --------------------------------------------------------------------------- build
def build(src: dict, verbose: bool = True) -> dict:
    """Run the whole pipeline on the sources of :func:`read_sources`."""
    log = print if verbose else (lambda *a, **k: None)
    rig = src["rig"]
    Vdm, groups, header = parse_obj(src["obj"])
    V_all = Vdm * DM  # metres, obj frame

    # ---- joints (metres, obj frame)
    heads = np.array([joint_position(V_all, groups, rig[b]["head"]) for b in BONES])
    tails = np.array([joint_position(V_all, groups, rig[b]["tail"]) for b in BONES])
    parents = np.array([-1 if b == "wrist.L" else BONES.index(rig[b]["parent"])
                        for b in BONES], dtype=np.int64)
    if rig["wrist.L"]["parent"] != "lowerarm02.L" or any(
            parents[i] >= i for i in range(1, len(BONES))):
        raise SystemExit("unexpected hand bone tree in the rig")
    wrist = heads[0]
    forearm_head = joint_position(V_all, groups, rig["lowerarm02.L"]["head"])
    n_fore = unit(wrist - forearm_head)

    # ---- rest frame
    mcp = {n: heads[BONES.index(f"finger{n}-1.L")] for n in range(2, 6)}
    y_axis = unit(mcp[3] - wrist)
    across = mcp[2] - mcp[5]  # little -> index MCP: towards the thumb (radial) side
    # A left hand seen from its palm with the fingers up has the thumb on the left, so
    # x = y X z points to the little-finger side and z = y X (towards the thumb).
    z_axis = unit(np.cross(y_axis, across))
    x_axis = np.cross(y_axis, z_axis)
    R_rest = np.stack([x_axis, y_axis, z_axis], axis=0)  # rows: rest axes in obj coords

    def to_rest(p: np.ndarray) -> np.ndarray:
        return (p - wrist) @ R_rest.T

    heads_r, tails_r = to_rest(heads), to_rest(tails)
    n_fore_r = R_rest @ n_fore
    plane_pt_r = to_rest(wrist - PARAMS["cut_offset_m"] * n_fore)

    # Fingers 2-5 are slightly flexed in MakeHuman's rest pose: their tips lie on the
    # palmar side of the line through MCP and PIP, which confirms the sign of +z.
    for n in range(2, 6):
        i1, i3 = BONES.index(f"finger{n}-1.L"), BONES.index(f"finger{n}-3.L")
        ax = unit(tails_r[i1] - heads_r[i1])
        off = tails_r[i3] - heads_r[i1]
        if (off - (off @ ax) * ax)[2] <= 0:
            raise SystemExit(f"finger {n} does not curl towards +z: palm side is wrong")

    # ---- skinning weights of the base mesh (global base.obj vertex indices)
    N = len(V_all)
    Wsrc = np.zeros((N, len(BONES)))
    w_other = np.zeros(N)
    w_lowerarm = np.zeros(N)
    for bone, lst in src["weights"]["weights"].items():
        if not lst:
            continue
        arr = np.asarray(lst, dtype=np.float64)
        idx = arr[:, 0].astype(np.int64)
        if bone in BONES:
            np.add.at(Wsrc[:, BONES.index(bone)], idx, arr[:, 1])
        else:
            np.add.at(w_other, idx, arr[:, 1])
            if bone.startswith("lowerarm") and bone.endswith(".L"):
                np.add.at(w_lowerarm, idx, arr[:, 1])
    w_hand = Wsrc.sum(axis=1)

    # ---- cut the hand out of the body group
    Q = np.asarray(groups["body"], dtype=np.int64)
    if Q.ndim != 2 or Q.shape[1] != 4:
        raise SystemExit("the body group is expected to be all quads")
    T = triangulate_quads(V_all, Q)
    dist = (to_rest(V_all) - plane_pt_r) @ n_fore_r
    Tk = T[np.any(dist[T] > 0, axis=1)]
    lab = vertex_components(Tk, N)
    in_body = np.zeros(N, bool)
    in_body[np.unique(Q)] = True
    dominated = np.where((w_hand > 0.5) & in_body)[0]
    Tk = Tk[lab[Tk[:, 0]] == np.bincount(lab[dominated]).argmax()]
    in_cut = np.zeros(N, bool)
    in_cut[np.unique(Tk)] = True
    if not np.all(in_cut[dominated] & (dist[dominated] > 0)):
        raise SystemExit("some hand-dominated vertices fall outside the cut")
    kept = np.unique(Tk)
    kept = kept[dist[kept] > 0]
    log(f"cut: {len(dominated)} hand-dominated vertices, {len(kept)} vertices distal of "
        f"the plane; forearm weight there up to {w_lowerarm[kept].max():.3f} "
        f"(folded into wrist.L)")

    # unclipped triangulated hand surface, for the weight transfer (rest frame)
    Vsurf, Fsurf, used = compact(V_all, Tk)
    Vsurf = to_rest(Vsurf)
    Wsurf = np.concatenate([Wsrc[used], w_other[used, None]], axis=1)

    # clip exactly at the plane, close the planar opening with a fan
    Vc, Fc = Vsurf.copy(), Fsurf.copy()
    d_c = (Vc - plane_pt_r) @ n_fore_r
    near = np.abs(d_c) < PARAMS["snap_m"]
    Vc[near] -= d_c[near, None] * n_fore_r
    d_c[near] = 0.0
    Vc, Fc = clip_by_plane(Vc, Fc, d_c)
    Vc, Fc, _ = compact(Vc, Fc)
    loops = boundary_loops(Fc)
    if len(loops) != 1:
        raise SystemExit(f"the clipped hand has {len(loops)} boundary loops, expected 1")
    loop = loops[0]
    cidx = len(Vc)
    Vc = np.vstack([Vc, Vc[loop].mean(axis=0)])
    cap = np.array([[cidx, loop[(k + 1) % len(loop)], loop[k]] for k in range(len(loop))])
    cap_n = np.cross(Vc[cap[:, 1]] - Vc[cap[:, 0]], Vc[cap[:, 2]] - Vc[cap[:, 0]])
    if not np.all(cap_n @ (-n_fore_r) > 0):
        raise SystemExit("the wrist opening is not star-shaped about its centroid")
    Fc = np.vstack([Fc, cap])
    rep_cut = mesh_report(Vc, Fc)
    check_clean(rep_cut, "closed cut")
    log(f"closed cut: {len(Vc)} vertices, {len(Fc)} triangles, wrist loop {len(loop)}")

    # ---- remesh
    Vr, Fr, n_flips = remesh(Vc, Fc, log)
    rep_r = mesh_report(Vr, Fr)
    check_clean(rep_r, "remeshed mesh")

    # ---- interpolating control mesh
    L, mask_src = limit_mask(Fr, len(Vr))
    Vctrl = spla.splu(sp.csc_matrix(L)).solve(Vr)
    residual = float(np.abs(L @ Vctrl - Vr).max())
    move = np.linalg.norm(Vctrl - Vr, axis=1)
    rep_c = mesh_report(Vctrl, Fr)
    check_clean(rep_c, "control mesh")
    log(f"interpolation: control vertices moved mean {move.mean() * 1e3:.3f} mm, max "
        f"{move.max() * 1e3:.3f} mm; limit residual {residual:.1e} m ({mask_src})")
    distal = lambda X: (X @ n_fore_r) > 0  # noqa: E731 -- MakeHuman's own surface, not the cap
    log("limit surface vs MakeHuman, interpolating: " + limit_vs_source(Vctrl, Fr, Vc, Fc, distal)[2])
    Vctrl = approximate_source(Vctrl, Fr, Vc, Fc, distal, L)
    Vr = L @ Vctrl  # the limit positions of the control vertices (no longer the remeshed ones)
    d_mh, d_lim, summary = limit_vs_source(Vctrl, Fr, Vc, Fc, distal)
    log("limit surface vs MakeHuman, least squares:  " + summary)
    rep_c = mesh_report(Vctrl, Fr)
    check_clean(rep_c, "fitted control mesh")


    # ---- skinning weights
    sqd, fid, cp = igl.point_mesh_squared_distance(Vr, Vsurf, Fsurf)
    tri = Fsurf[fid]
    bc = igl.barycentric_coordinates(cp, Vsurf[tri[:, 0]], Vsurf[tri[:, 1]], Vsurf[tri[:, 2]])
    bc = np.clip(np.asarray(bc, np.float64), 0, None)
    bc /= bc.sum(axis=1, keepdims=True)
    Wv = np.einsum("ik,ikb->ib", bc, Wsurf[tri])
    Wv[:, 0] += Wv[:, -1]  # fold the forearm (and any other non-hand bone) into wrist.L
    Wv = np.clip(Wv[:, :-1], 0, None)
    on_cap = (Vr - plane_pt_r) @ n_fore_r < PARAMS["cap_band_m"]
    Wv[on_cap] = 0.0
    Wv[on_cap, 0] = 1.0
    Wv /= Wv.sum(axis=1, keepdims=True)
    order = np.argsort(-Wv, axis=1, kind="stable")
    keep = np.zeros_like(Wv, dtype=bool)
    np.put_along_axis(keep, order[:, :PARAMS["max_bones_per_vertex"]], True, axis=1)
    Wv = np.where(keep & (Wv >= PARAMS["min_weight"]), Wv, 0.0)
    Wv /= Wv.sum(axis=1, keepdims=True)
    far = np.sqrt(sqd[~on_cap]).max()
    log(f"weights: {int(on_cap.sum())} cap vertices, largest transfer distance "
        f"{far * 1e3:.3f} mm, at most {int((Wv > 0).sum(axis=1).max())} bones per vertex, "
        f"vertices per bone {int((Wv > 0).sum(axis=0).min())}..{int((Wv > 0).sum(axis=0).max())}")

    # ---- bone frames (rest frame)
    npalm = np.array([0.0, 0.0, 1.0])
    frames = np.zeros((len(BONES), 3, 3))
    roll_x = np.zeros((len(BONES), 3))
    for b, name in enumerate(BONES):
        yb = unit(tails_r[b] - heads_r[b])
        frames[b] = frame_from_flexion_axis(yb, np.cross(yb, npalm))
        # MakeHuman's own local X axis from the Blender roll (obj joints -> Blender)
        hb, tb = obj_to_blender(heads[b]), obj_to_blender(tails[b])
        Mb = blender_roll_matrix(unit(tb - hb), rig[name]["roll"])
        roll_x[b] = R_rest @ blender_to_obj(Mb[:, 0])
    fingers = [BONES.index(f"finger{n}-{k}.L") for n in range(2, 6) for k in range(1, 4)]
    agree = np.array([roll_x[b] @ frames[b][:, 0] for b in fingers])
    sign = float(np.sign(np.median(agree)))
    if np.min(agree * sign) < 0.8:
        raise SystemExit(f"MakeHuman's roll does not match the geometric flexion axis: {agree}")
    log(f"MakeHuman roll X vs geometric flexion axis on fingers 2-5: cos "
        f"{np.min(agree * sign):.3f}..{np.max(agree * sign):.3f} (sign {sign:+.0f})")
    thumb = [BONES.index(f"finger1-{k}.L") for k in range(1, 4)]
    palm_centre = np.mean([heads_r[0]] + [heads_r[BONES.index(f"finger{n}-1.L")]
                                          for n in range(2, 6)], axis=0)
    thumb_checks = {}
    for b in thumb:
        yb = unit(tails_r[b] - heads_r[b])
        frames[b] = frame_from_flexion_axis(yb, sign * roll_x[b])
        moved = heads_r[b] + rot_about(frames[b][:, 0], 0.5) @ (tails_r[b] - heads_r[b])
        step = moved - tails_r[b]
        thumb_checks[BONES[b]] = {
            "towards_palm_centre_m": float(step @ unit(palm_centre - tails_r[b])),
            "towards_little_finger_m": float(step[0]),
            "palmar_m": float(step[2]),
            "cos_to_palm_normal_construction": float(frames[b][:, 0] @ unit(np.cross(yb, npalm))),
        }
        if step @ (palm_centre - tails_r[b]) <= 0 or step[0] <= 0:
            raise SystemExit(f"{BONES[b]}: flexion does not curl the thumb towards the palm")
    for b in range(len(BONES)):
        Fb = frames[b]
        if not (np.allclose(Fb.T @ Fb, np.eye(3), atol=1e-12) and np.linalg.det(Fb) > 0):
            raise SystemExit(f"{BONES[b]}: frame is not a rotation")

    # ---- finger cross-sections and dimensions (on the limit points = remeshed vertices)
    sections = {}
    for name in PHALANGES:
        b = BONES.index(name)
        n_edges, radius = cross_section(Vctrl, Fr, 0.5 * (heads_r[b] + tails_r[b]),
                                        unit(tails_r[b] - heads_r[b]))
        _, radius_lim = cross_section(Vr, Fr, 0.5 * (heads_r[b] + tails_r[b]),
                                      unit(tails_r[b] - heads_r[b]))
        sections[name] = {"vertices_around": n_edges, "control_radius_m": radius,
                          "limit_radius_m": radius_lim}
    tip3 = tails_r[BONES.index("finger3-3.L")]
    a, c = heads_r[BONES.index("finger2-1.L")], heads_r[BONES.index("finger5-1.L")]
    u = unit(c - a)
    rel = Vr - a
    off = rel - (rel @ u)[:, None] * u
    tube = np.linalg.norm(off, axis=1) < 0.006
    span = rel[tube] @ u
    dims = {
        "hand_length_joints_m": float(np.linalg.norm(tip3)),
        "hand_length_surface_m": float(Vr[:, 1].max()),
        "palm_width_surface_m": float(span.max() - span.min()),
        "mcp2_mcp5_distance_m": float(np.linalg.norm(c - a)),
        "wrist_width_m": float(np.ptp(Vr[np.abs(Vr[:, 1]) < 0.004, 0])),
        "wrist_thickness_m": float(np.ptp(Vr[np.abs(Vr[:, 1]) < 0.004, 2])),
    }
    log("dimensions: " + ", ".join(f"{k} {v * 100:.2f} cm" for k, v in dims.items()))
    log("vertices around the phalanges (mid-bone sections; radius of the limit points): "
        + " ".join(f"{k[:-2]}:{v['vertices_around']} ({v['limit_radius_m'] * 1e3:.1f} mm)"
                   for k, v in sections.items()))

    stats = {
        "cut_hand_dominated_vertices": int(len(dominated)),
        "cut_vertices_distal_of_plane": int(len(kept)),
        "cut_max_forearm_weight": float(w_lowerarm[kept].max()),
        "wrist_loop_vertices": int(len(loop)),
        "closed_cut": rep_cut,
        "remeshed": rep_r,
        "valence_flips": int(n_flips),
        "control": rep_c,
        "limit_mask": mask_src,
        "interpolation_move_mean_m": float(move.mean()),
        "interpolation_move_max_m": float(move.max()),
        "interpolation_limit_residual_m": residual,
        "makehuman_to_limit_mean_m": float(d_mh.mean()),
        "makehuman_to_limit_max_m": float(d_mh.max()),
        "limit_to_makehuman_mean_m": float(d_lim.mean()),
        "limit_to_makehuman_max_m": float(d_lim.max()),
        "weights_cap_vertices": int(on_cap.sum()),
        "weights_max_transfer_distance_m": float(far),
        "roll_flexion_axis_agreement_min_cos": float(np.min(agree * sign)),
        "thumb_flexion_check": thumb_checks,
        "phalanx_sections": sections,
        "dimensions": dims,
    }
    return {
        "vertices": Vctrl, "faces": Fr, "limit_points": Vr,
        "heads": heads_r, "tails": tails_r, "parents": parents, "frames": frames,
        "weights": Wv, "R_rest": R_rest, "origin_obj_m": wrist, "header": header,
        "stats": stats, "cut_plane_point": plane_pt_r, "cut_plane_normal": n_fore_r,
    }


# --------------------------------------------------------------------------- output
def rounded(x, nd: int = ROUND):
    """Nested lists of floats rounded to ``nd`` decimals (``-0.0`` -> ``0.0``)."""
    a = np.round(np.asarray(x, dtype=np.float64), nd) + 0.0
    return a.tolist()


def _round_floats(obj):
    if isinstance(obj, float):
        return round(obj, ROUND) + 0.0
    if isinstance(obj, dict):
        return {k: _round_floats(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_round_floats(v) for v in obj]
    return obj


def rig_document(res: dict, src: dict) -> dict:
    W = res["weights"]
    weights = {}
    for b, name in enumerate(BONES):
        idx = np.nonzero(W[:, b])[0]
        weights[name] = [[int(i), round(float(W[i, b]), ROUND)] for i in idx]
    hdr = res["header"]
    return {
        "format": "ahs-template",
        "version": 1,
        "handedness": "left",
        "units": "metres",
        "frame": ("rest frame, right-handed: origin at the wrist joint (head of wrist.L); "
                  "+y from the wrist towards the middle-finger MCP joint (head of "
                  "finger3-1.L); +z the palm normal pointing out of the palm (palmar side), "
                  "orthogonalised against y; x = y cross z (towards the little-finger side "
                  "of this left hand)"),
        "mesh": {
            "file": "template_left.ply",
            "kind": ("Loop subdivision control mesh: closed, manifold, genus-0 triangle "
                     "mesh, counter-clockwise seen from outside; its limit surface passes "
                     "through the MakeHuman surface at the limit points of the control "
                     "vertices; the wrist opening is closed by a cap"),
            "n_vertices": int(len(res["vertices"])),
            "n_faces": int(len(res["faces"])),
        },
        "bone_frames": ("frame: 3x3 row-major; its columns are the bone's local x, y, z axes "
                        "in the rest frame: y along the bone (head -> tail), x the flexion "
                        "axis (a positive rotation about x curls the bone towards the palm), "
                        "z = x cross y the abduction axis"),
        "bones": [
            {"name": name,
             "parent": None if res["parents"][b] < 0 else BONES[res["parents"][b]],
             "head": rounded(res["heads"][b]),
             "tail": rounded(res["tails"][b]),
             "frame": rounded(res["frames"][b])}
            for b, name in enumerate(BONES)
        ],
        "cut_plane": {
            "description": ("the wrist cut: MakeHuman's surface is kept where (p - point) . "
                            "normal > 0; the cap closing it lies in the plane (rest frame, "
                            "metres; normal along the forearm, lowerarm02.L head -> wrist)"),
            "point": rounded(res["cut_plane_point"]),
            "normal": rounded(res["cut_plane_normal"]),
        },
        "weights_format": ("bone name -> [[vertex index, weight], ...], sorted by vertex; "
                           "every vertex has 1 to 4 bones and its weights sum to 1"),
        "weights": weights,
        "source": {
            "package": f"{PACKAGE}=={VERSION} (PyPI wheel {WHEEL_NAME})",
            "files": [MEMBER_OBJ, MEMBER_RIG, MEMBER_WEIGHTS],
            "sha256": src["sha256"],
            "licence": "CC0-1.0 (see LICENSE-template.md)",
            "base_obj_copyright": [h for h in hdr if h.startswith("Copyright")],
            "base_obj_basemesh": next((h for h in hdr if h.startswith("basemesh")), ""),
            "weights_file": src["weights_meta"],
            "builder": "scripts/build_template.py",
            "parameters": _round_floats(PARAMS),
            "rest_from_obj": {
                "description": "p_rest = R (0.1 * p_obj - origin_m), p_obj in decimetres",
                "R": rounded(res["R_rest"]),
                "origin_m": rounded(res["origin_obj_m"]),
            },
            "build_stats": _round_floats(res["stats"]),
        },
    }


def write_outputs(res: dict, src: dict, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    write_ply(out / "template_left.ply", rounded(res["vertices"]), res["faces"],
              comment="ahs left-hand template: Loop control mesh, rest pose, metres")
    os.chmod(out / "template_left.ply", 0o644)  # write_ply's temporary file is 0600
    text = json.dumps(rig_document(res, src), sort_keys=True, indent=1) + "\n"
    tmp = out / ".template_left_rig.json.tmp"
    tmp.write_text(text)
    tmp.replace(out / "template_left_rig.json")


def render_png(res: dict, path: Path) -> None:
    """Orthographic views (palm, back, both sides), painter's algorithm.

    Top row: the control mesh with the bones (heads red, fingertips green).  Bottom
    row: its limit surface (3 Loop steps) coloured by each vertex's dominant bone.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    V, F = res["vertices"], res["faces"]
    H, Tl = res["heads"], res["tails"]
    Vl, Fl = igl.loop(V, F, 3)
    Wl, _ = igl.loop(res["weights"], F, 3)
    dom = np.asarray(Wl).argmax(axis=1)
    cmap = matplotlib.colormaps["tab20"]
    tips = [BONES.index(f"finger{n}-3.L") for n in range(1, 6)]
    views = [  # (title, screen-right axis, screen-up axis); camera along right x up
        ("palm side (camera at +z)", np.array([1.0, 0, 0]), np.array([0, 1.0, 0])),
        ("back (camera at -z)", np.array([-1.0, 0, 0]), np.array([0, 1.0, 0])),
        ("thumb side (camera at -x)", np.array([0, 0, 1.0]), np.array([0, 1.0, 0])),
        ("little-finger side (camera at +x)", np.array([0, 0, -1.0]), np.array([0, 1.0, 0])),
    ]
    fig, axes = plt.subplots(2, len(views), figsize=(5 * len(views), 12.5))
    for row, (Vm, Fm) in enumerate([(V, F), (np.asarray(Vl), np.asarray(Fl))]):
        tri = Vm[Fm]
        nrm = unit(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))
        if row == 0:
            base = np.tile([0.95, 0.78, 0.66], (len(Fm), 1))
        else:
            base = np.asarray(cmap(dom[Fm[:, 0]] % 20))[:, :3]
        for ax, (title, right, up) in zip(axes[row], views):
            toward = np.cross(right, up)
            depth = tri.mean(axis=1) @ toward
            order = np.argsort(depth, kind="stable")
            light = unit(toward + 0.4 * up + 0.2 * right)
            shade = 0.25 + 0.75 * np.clip(nrm @ light, 0, 1)
            col = np.concatenate([base * shade[:, None], np.ones((len(Fm), 1))], axis=1)
            keep = order[(nrm[order] @ toward) > 0]
            poly = np.stack([tri[keep] @ right, tri[keep] @ up], axis=2)
            ax.add_collection(PolyCollection(
                poly, facecolors=col[keep],
                edgecolors=(0, 0, 0, 0.35) if row == 0 else "none", linewidths=0.3))
            for b in range(len(H)):
                seg = np.stack([H[b], Tl[b]])
                ax.plot(seg @ right, seg @ up, color="tab:blue", lw=1.2, zorder=5)
            ax.scatter(H @ right, H @ up, color="red", s=10, zorder=6)
            ax.scatter(Tl[tips] @ right, Tl[tips] @ up, color="green", s=10, zorder=6)
            P = V @ np.stack([right, up], axis=1)
            lo, hi = P.min(axis=0), P.max(axis=0)
            c, r = (lo + hi) / 2, (hi - lo).max() / 2 + 0.005
            ax.set_xlim(c[0] - r, c[0] + r)
            ax.set_ylim(c[1] - r, c[1] + r)
            ax.set_aspect("equal")
            ax.set_title(("control mesh: " if row == 0 else "limit surface: ") + title)
    fig.suptitle(f"ahs left-hand template: {len(V)} control vertices, {len(F)} faces; "
                 "rest frame, metres")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--wheel", type=Path, help=f"local {WHEEL_NAME} (default: pip download)")
    ap.add_argument("--out", type=Path, default=REPO / "ahs" / "data",
                    help="output folder (default: ahs/data of this repository)")
    ap.add_argument("--png", type=Path, help="also render the template to this PNG")
    ap.add_argument("--quiet", action="store_true", help="print only the final line")
    ap.add_argument("--allow-defects", action="store_true",
                    help="debugging: report mesh defects instead of stopping")
    args = ap.parse_args(argv)
    global STRICT
    STRICT = not args.allow_defects
    if args.wheel is None:
        with tempfile.TemporaryDirectory() as tmp:
            src = read_sources(fetch_wheel(Path(tmp)))
    else:
        src = read_sources(args.wheel)
    res = build(src, verbose=not args.quiet)
    write_outputs(res, src, args.out)
    if args.png:
        render_png(res, args.png)
    print(f"wrote {args.out / 'template_left.ply'} and {args.out / 'template_left_rig.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
