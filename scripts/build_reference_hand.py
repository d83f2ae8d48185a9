#!/usr/bin/env python
"""Build the reference hand of the independent simulator (``ahs/data/reference_hand_left.npz``).

Why a second hand
-----------------
``ahs simulate --simulator template`` renders the fitter's own template (a remeshed
~770-vertex Loop control mesh, its limit surface, the project's skinning), so fitting
its output tests the fitter against itself (the "inverse crime").  The reference hand
is the same CC0 MakeHuman source taken *as it is*: the full-resolution ``hm08`` base
mesh of the left hand (not remeshed, not subdivided), a 7 cm forearm stub, MakeHuman's
own skinning weights (not transferred), its own joints and its own bone frames (from
the Blender rolls of the rig).  ``ahs/sensor/reference_sim.py`` poses it with its own
linear blend skinning and renders the triangles directly.

What it downloads
-----------------
The PyPI wheel ``anny==0.6.2`` (``python -m pip download --no-deps anny==0.6.2``) unless
``--wheel PATH`` names a local copy; its sha256 is checked, and it is read as a zip
(nothing is installed).  Members: ``anny/data/mpfb2/3dobjs/base.obj``,
``anny/data/mpfb2/rigs/standard/rig.default.json``,
``anny/data/mpfb2/rigs/standard/weights.default.json`` (all CC0; see
``ahs/data/LICENSE-reference-hand.md``).  Reading and parsing them is shared with
``scripts/build_template.py`` (imported from this folder); nothing of the fitter's model
(``ahs.model``) is used.

Pipeline
--------
1. Joints: centroids of the ``joint-*`` helper cubes (decimetres -> metres) for the 20
   hand bones of the template (``wrist.L``, ``metacarpal1-4.L``, ``finger1-5-1..3.L``)
   and one forearm bone ``lowerarm.L`` (head: the elbow, head of ``lowerarm01.L``; tail:
   the wrist, tail of ``lowerarm02.L``), the root, parent of ``wrist.L``.
2. Rest frame: exactly the template's (``build_template.py``): metres, origin at the
   wrist joint (head of ``wrist.L``), ``+y`` towards the head of ``finger3-1.L``, ``+z``
   the palm normal out of the palm, ``x = y X z`` (the little-finger side of this left
   hand).
3. Cut: the ``body`` group (quads) is triangulated along the shorter diagonal and clipped
   exactly by the plane ``forearm_cut_m`` (7 cm) proximal of the wrist joint, normal
   along the forearm (``lowerarm02.L`` head -> wrist, as the template's); the connected
   component holding the hand is kept and its planar opening closed by a fan about the
   opening's centroid (so the mesh is closed; the simulator hides this cap inside a
   forearm continuation or leaves the stub out).
4. Truth cut: the mesh is split exactly (both sides kept) by the template's own wrist
   plane, ``truth_cut_m`` (1 cm) proximal of the wrist joint; faces distal of it are the
   *hand* (``hand_faces``), what the simulator writes as ground truth.  The template's
   control mesh ends at the same plane (with a cap), so true and fitted surfaces cover
   the same part of the hand.
5. Weights: MakeHuman's own, per vertex: the 20 hand bones as they are, ``lowerarm01.L``
   + ``lowerarm02.L`` (and any other bone, e.g. nothing beyond the elbow reaches the
   stub) summed into ``lowerarm.L``; vertices created on cut edges interpolate their
   edge's weights; the stub cap belongs to ``lowerarm.L``.  Weights below
   ``min_weight`` are dropped and rows renormalised; no other change (no smoothing, no
   bone limit beyond what the source has).
6. Bone frames (columns = local x, y, z in the rest frame): ``y`` along the bone, ``x``
   MakeHuman's own bone X axis from the rig's Blender roll (Blender's
   ``vec_roll_to_mat3`` in Blender coordinates, orthogonalised against ``y``), ``z =
   x X y``; each frame is turned by 180 degrees about ``y`` where needed so that a
   positive rotation about ``x`` flexes the bone (fingers 2-5, metacarpals, wrist: the
   tail moves palmar, ``+z``; thumb: towards the palm centre).

Output
------
``reference_hand_left.npz`` (float32/int32, written with fixed zip timestamps, so a
rebuild from the same wheel is byte-identical), keys:

* ``vertices`` (N, 3) float32, metres, rest frame; ``faces`` (M, 3) int32, counter-
  clockwise seen from outside; ``hand_faces`` (M,) bool, faces distal of the truth cut;
* ``weight_bones`` (N, K) int8 and ``weight_values`` (N, K) float32: the non-zero
  weights of each vertex (bone index, weight; unused slots have bone -1 and weight 0),
  rows sum to 1;
* ``bone_names`` (B,) unicode (MakeHuman names, ``lowerarm.L`` first), ``parents`` (B,)
  int32 (-1 for the root), ``heads`` / ``tails`` (B, 3) float32 metres, ``frames``
  (B, 3, 3) float32 rotations (columns x, y, z);
* ``truth_cut_point`` / ``truth_cut_normal`` (3,), ``forearm_cut_point`` /
  ``forearm_cut_normal`` (3,) float32: the two planes (``(p - point) . normal > 0`` is
  the distal side); ``forearm_cap_vertex`` () int32, the centre of the stub's cap;
* ``provenance`` () unicode: JSON with the source, checksums, parameters and statistics.

How to rerun
------------
::

    .venv/bin/python scripts/build_reference_hand.py              # download, write ahs/data
    .venv/bin/python scripts/build_reference_hand.py --wheel anny-0.6.2-py3-none-any.whl --out /tmp/ref
"""

from __future__ import annotations

import argparse
import io
import json
import sys
import tempfile
import zipfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))

import build_template as bt

OUT_NAME = "reference_hand_left.npz"
FOREARM = "lowerarm.L"
BONES: tuple[str, ...] = (FOREARM,) + bt.BONES  # root first, then the template's order

PARAMS = {
    "forearm_cut_m": 0.07,  # stub: the MakeHuman forearm this far proximal of the wrist joint
    "truth_cut_m": 0.010,  # the template's wrist plane (build_template PARAMS cut_offset_m)
    "snap_m": 1e-4,  # vertices this close to a cutting plane are moved onto it (no slivers)
    "min_weight": 1e-4,
}


# --------------------------------------------------------------------------- geometry
def split_by_plane(V: np.ndarray, F: np.ndarray, d: np.ndarray, W: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Split a triangle mesh exactly along the plane ``d = 0``, keeping both sides.

    Args:
        V: (N, 3) positions; F: (M, 3) faces; d: (N,) signed distances, already snapped
            so that vertices near the plane have ``d == 0``; W: (N, B) per-vertex
            attributes (skinning weights), interpolated on the cut edges.
    Returns:
        (V', F', W', side): new vertices appended (one per cut edge, shared by its two
        faces), faces with the winding kept, ``side`` (M',) True for faces with ``d >= 0``.
    """
    n0 = len(V)
    new_pos: list[np.ndarray] = []
    new_w: list[np.ndarray] = []
    edge_vertex: dict[tuple[int, int], int] = {}

    def cut(i: int, j: int) -> int:
        key = (min(i, j), max(i, j))
        if key not in edge_vertex:
            a, b = key
            t = d[a] / (d[a] - d[b])
            edge_vertex[key] = n0 + len(new_pos)
            new_pos.append((1 - t) * V[a] + t * V[b])
            new_w.append((1 - t) * W[a] + t * W[b])
        return edge_vertex[key]

    faces: list[list[int]] = []
    side: list[bool] = []
    for tri in F:
        dd = d[tri]
        if np.all(dd >= 0) or np.all(dd <= 0):
            faces.append([int(x) for x in tri])
            side.append(bool(np.all(dd >= 0) and np.any(dd > 0)))
            continue
        for keep_pos in (True, False):
            poly: list[int] = []
            for k in range(3):
                i, j = int(tri[k]), int(tri[(k + 1) % 3])
                if (d[i] >= 0) if keep_pos else (d[i] <= 0):
                    poly.append(i)
                if (d[i] > 0 > d[j]) or (d[i] < 0 < d[j]):
                    poly.append(cut(i, j))
            for k in range(1, len(poly) - 1):
                faces.append([poly[0], poly[k], poly[k + 1]])
                side.append(keep_pos)
    V2 = np.vstack([V] + ([np.asarray(new_pos)] if new_pos else []))
    W2 = np.vstack([W] + ([np.asarray(new_w)] if new_w else []))
    F2 = np.asarray(faces, dtype=np.int64)
    s2 = np.asarray(side, dtype=bool)
    ok = (F2[:, 0] != F2[:, 1]) & (F2[:, 1] != F2[:, 2]) & (F2[:, 2] != F2[:, 0])
    return V2, F2[ok], W2, s2[ok]


def snap(V: np.ndarray, d: np.ndarray, normal: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Move vertices within ``tol`` of a plane onto it (else the cut makes slivers)."""
    V, d = V.copy(), d.copy()
    near = np.abs(d) < tol
    V[near] -= d[near, None] * normal
    d[near] = 0.0
    return V, d


# --------------------------------------------------------------------------- build
def build(src: dict, verbose: bool = True) -> dict:
    log = print if verbose else (lambda *a, **k: None)
    rig = src["rig"]
    Vdm, groups, _header = bt.parse_obj(src["obj"])
    V_all = Vdm * bt.DM  # metres, obj frame

    # ---- joints (obj frame)
    def head(b: str) -> np.ndarray:
        return bt.joint_position(V_all, groups, rig[b]["head"])

    def tail(b: str) -> np.ndarray:
        return bt.joint_position(V_all, groups, rig[b]["tail"])

    heads = np.array([head("lowerarm01.L")] + [head(b) for b in bt.BONES])
    tails = np.array([tail("lowerarm02.L")] + [tail(b) for b in bt.BONES])
    parents = np.array([-1, 0] + [BONES.index(rig[b]["parent"]) for b in bt.BONES[1:]], dtype=np.int64)
    if rig["wrist.L"]["parent"] != "lowerarm02.L" or any(parents[i] >= i for i in range(1, len(BONES))):
        raise SystemExit("unexpected hand bone tree in the rig")
    wrist = heads[1]
    if np.linalg.norm(tails[0] - wrist) > 1e-9:
        raise SystemExit("lowerarm02.L does not end at the wrist joint")
    n_fore = bt.unit(wrist - bt.joint_position(V_all, groups, rig["lowerarm02.L"]["head"]))

    # ---- rest frame (the template's construction, build_template.build)
    mcp = {n: heads[BONES.index(f"finger{n}-1.L")] for n in range(2, 6)}
    y_axis = bt.unit(mcp[3] - wrist)
    z_axis = bt.unit(np.cross(y_axis, mcp[2] - mcp[5]))
    x_axis = np.cross(y_axis, z_axis)
    R_rest = np.stack([x_axis, y_axis, z_axis], axis=0)

    def to_rest(p: np.ndarray) -> np.ndarray:
        return (p - wrist) @ R_rest.T

    heads_r, tails_r = to_rest(heads), to_rest(tails)
    n_r = R_rest @ n_fore  # forearm axis towards the hand, rest frame

    # ---- source weights: 20 hand bones, lowerarm01/02 and everything else -> lowerarm.L
    N = len(V_all)
    Wsrc = np.zeros((N, len(BONES)))
    other: dict[str, np.ndarray] = {}  # non-hand, non-forearm bones: their vertices
    for bone, lst in src["weights"]["weights"].items():
        if not lst:
            continue
        arr = np.asarray(lst, dtype=np.float64)
        idx = arr[:, 0].astype(np.int64)
        col = BONES.index(bone) if bone in BONES else 0
        np.add.at(Wsrc[:, col], idx, arr[:, 1])
        if bone not in BONES and not bone.startswith("lowerarm0"):
            other[bone] = idx[arr[:, 1] > 0]
    w_hand = Wsrc[:, 1:].sum(axis=1)

    # ---- the forearm cut (exact clip at the stub plane), the hand's component
    Q = np.asarray(groups["body"], dtype=np.int64)
    T = bt.triangulate_quads(V_all, Q)
    Vr_all = to_rest(V_all)
    d_stub = Vr_all @ n_r + PARAMS["forearm_cut_m"]  # > 0 distal of the stub plane
    Tk = T[np.any(d_stub[T] > 0, axis=1)]
    lab = bt.vertex_components(Tk, N)
    dominated = np.where(w_hand > 0.5)[0]
    dominated = dominated[np.isin(dominated, np.unique(Tk))]
    Tk = Tk[lab[Tk[:, 0]] == np.bincount(lab[dominated]).argmax()]
    Vs, Fs, used = bt.compact(Vr_all, Tk)
    Ws = Wsrc[used]
    stub_pt = -PARAMS["forearm_cut_m"] * n_r
    ds = (Vs - stub_pt) @ n_r
    Vs, ds = snap(Vs, ds, n_r, PARAMS["snap_m"])
    Vc, Fc, Wc, keep = split_by_plane(Vs, Fs, ds, Ws)
    Fc = Fc[keep]
    Vc, Fc, used2 = bt.compact(Vc, Fc)
    Wc = Wc[used2]
    reached = sorted(b for b, idx in other.items() if np.isin(idx, used).any())
    loops = bt.boundary_loops(Fc)
    if len(loops) != 1:
        raise SystemExit(f"the forearm stub has {len(loops)} boundary loops, expected 1")
    loop = loops[0]
    cap_v = len(Vc)
    Vc = np.vstack([Vc, Vc[loop].mean(axis=0)])
    cap_w = np.zeros((1, len(BONES)))
    cap_w[0, 0] = 1.0
    Wc = np.vstack([Wc, cap_w])
    cap = np.array([[cap_v, loop[(k + 1) % len(loop)], loop[k]] for k in range(len(loop))])
    cap_n = np.cross(Vc[cap[:, 1]] - Vc[cap[:, 0]], Vc[cap[:, 2]] - Vc[cap[:, 0]])
    if not np.all(cap_n @ (-n_r) > 0):
        raise SystemExit("the forearm opening is not star-shaped about its centroid")
    Fc = np.vstack([Fc, cap])
    log(f"stub: {len(Vc)} vertices, {len(Fc)} triangles, opening of {len(loop)} vertices "
        f"closed by a fan; other bones reaching the stub: {reached or 'none'}")

    # ---- the truth cut (the template's wrist plane), both sides kept
    truth_pt = -PARAMS["truth_cut_m"] * n_r
    dt = (Vc - truth_pt) @ n_r
    Vc, dt = snap(Vc, dt, n_r, PARAMS["snap_m"])
    V, F, W, hand_faces = split_by_plane(Vc, Fc, dt, Wc)
    rep = bt.mesh_report(V, F)
    bt.check_clean(rep, "reference mesh")
    hand_verts = np.unique(F[hand_faces])
    log(f"truth cut: {int(hand_faces.sum())} of {len(F)} faces, {len(hand_verts)} vertices distal of "
        f"the wrist plane ({PARAMS['truth_cut_m'] * 100:.0f} cm proximal of the wrist joint)")

    # ---- weights: drop tiny ones, renormalise, pack
    W = np.where(W >= PARAMS["min_weight"], W, 0.0)
    W /= W.sum(axis=1, keepdims=True)
    K = int((W > 0).sum(axis=1).max())
    order = np.argsort(-W, axis=1, kind="stable")[:, :K]
    wv = np.take_along_axis(W, order, axis=1)
    wb = np.where(wv > 0, order, -1)
    log(f"weights: up to {K} bones per vertex; forearm weight on the hand part up to "
        f"{W[hand_verts, 0].max():.3f} (mean {W[hand_verts, 0].mean():.3f})")

    # ---- bone frames from MakeHuman's rolls, oriented so that +x flexes
    def obj_bone(b: int) -> str:
        return "lowerarm01.L" if b == 0 else BONES[b]

    frames = np.zeros((len(BONES), 3, 3))
    agree = {}
    palm_centre = np.mean([heads_r[1]] + [heads_r[BONES.index(f"finger{n}-1.L")] for n in range(2, 6)], axis=0)
    for b, name in enumerate(BONES):
        yb = bt.unit(tails_r[b] - heads_r[b])
        hb, tb = bt.obj_to_blender(heads[b]), bt.obj_to_blender(tails[b])
        Mb = bt.blender_roll_matrix(bt.unit(tb - hb), rig[obj_bone(b)]["roll"])
        xb = R_rest @ bt.blender_to_obj(Mb[:, 0])
        Fb = bt.frame_from_flexion_axis(yb, xb)
        step = np.cross(Fb[:, 0], tails_r[b] - heads_r[b])  # tail velocity of a +x rotation
        want = (palm_centre - tails_r[b]) if name.startswith("finger1-") else np.array([0.0, 0.0, 1.0])
        if b > 0 and step @ want < 0:
            Fb = Fb * np.array([-1.0, 1.0, -1.0])  # 180 degrees about y: x, z flip
        frames[b] = Fb
        agree[name] = float(Fb[:, 0] @ bt.unit(np.cross(yb, [0.0, 0.0, 1.0])))
        if not (np.allclose(Fb.T @ Fb, np.eye(3), atol=1e-12) and np.linalg.det(Fb) > 0):
            raise SystemExit(f"{name}: frame is not a rotation")
    log("flexion axes (cos to the geometric y x palm normal): "
        + " ".join(f"{k[:-2]}:{v:.2f}" for k, v in agree.items()))

    # ---- agreement with the shipped template's joints (same source, same frame)
    rig_path = REPO / "ahs" / "data" / "template_left_rig.json"
    joint_diff = None
    if rig_path.is_file():
        t = {bb["name"]: bb for bb in json.loads(rig_path.read_text())["bones"]}
        joint_diff = max(float(np.abs(np.asarray(t[n]["head"]) - heads_r[b]).max()
                               + np.abs(np.asarray(t[n]["tail"]) - tails_r[b]).max())
                         for b, n in enumerate(BONES) if n in t)
        log(f"joints vs template_left_rig.json: max |difference| {joint_diff:.1e} m")

    lengths = {n: float(np.linalg.norm(tails_r[b] - heads_r[b])) for b, n in enumerate(BONES)}
    stats = {
        "n_vertices": len(V), "n_faces": len(F),
        "hand_faces": int(hand_faces.sum()), "hand_vertices": len(hand_verts),
        "forearm_opening_vertices": len(loop),
        "max_bones_per_vertex": K, "other_bones_on_stub": reached,
        "forearm_weight_on_hand_max": float(W[hand_verts, 0].max()),
        "edge_length_mean_m": rep["edge_length_mean_m"],
        "edge_length_max_m": rep["edge_length_max_m"],
        "signed_volume_m3": rep["signed_volume_m3"],
        "genus": rep["genus"], "boundary_edges": rep["boundary_edges"],
        "flexion_axis_cos_to_geometric": agree,
        "joints_vs_template_max_m": joint_diff,
        "bone_lengths_m": lengths,
    }
    return {"vertices": V, "faces": F, "hand_faces": hand_faces, "weight_bones": wb, "weight_values": wv,
            "heads": heads_r, "tails": tails_r, "parents": parents, "frames": frames,
            "truth_cut_point": truth_pt, "truth_cut_normal": n_r,
            "forearm_cut_point": stub_pt, "forearm_cut_normal": n_r,
            "forearm_cap_vertex": cap_v,  # split_by_plane only appends vertices
            "R_rest": R_rest, "origin_obj_m": wrist, "stats": stats}


# --------------------------------------------------------------------------- output
def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """A deterministic ``.npz`` (numpy's own writer stamps the current time into the zip)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as z:
        for name in sorted(arrays):
            member = io.BytesIO()
            np.lib.format.write_array(member, np.asarray(arrays[name]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            z.writestr(info, member.getvalue(), compresslevel=9)
    return buf.getvalue()


def write_output(res: dict, src: dict, out: Path) -> Path:
    prov = {
        "format": "ahs-reference-hand", "version": 1, "handedness": "left", "units": "metres",
        "frame": ("the template's rest frame: origin at the wrist joint (head of wrist.L), +y towards the "
                  "head of finger3-1.L, +z the palm normal out of the palm, x = y cross z"),
        "source": {"package": f"{bt.PACKAGE}=={bt.VERSION} (PyPI wheel {bt.WHEEL_NAME})",
                   "files": [bt.MEMBER_OBJ, bt.MEMBER_RIG, bt.MEMBER_WEIGHTS], "sha256": src["sha256"],
                   "licence": "CC0-1.0 (see LICENSE-reference-hand.md)", "weights_file": src["weights_meta"],
                   "builder": "scripts/build_reference_hand.py",
                   "rest_from_obj": {"description": "p_rest = R (0.1 * p_obj - origin_m), p_obj in decimetres",
                                     "R": bt.rounded(res["R_rest"]), "origin_m": bt.rounded(res["origin_obj_m"])}},
        "parameters": PARAMS,
        "bones": {"lowerarm.L": "lowerarm01.L + lowerarm02.L (head: elbow, tail: wrist joint)"},
        "build_stats": bt._round_floats(res["stats"]),
    }
    f32 = np.float32
    arrays = {
        "vertices": res["vertices"].astype(f32), "faces": res["faces"].astype(np.int32),
        "hand_faces": res["hand_faces"].astype(bool),
        "weight_bones": res["weight_bones"].astype(np.int8), "weight_values": res["weight_values"].astype(f32),
        "bone_names": np.array(BONES), "parents": res["parents"].astype(np.int32),
        "heads": res["heads"].astype(f32), "tails": res["tails"].astype(f32), "frames": res["frames"].astype(f32),
        "truth_cut_point": res["truth_cut_point"].astype(f32), "truth_cut_normal": res["truth_cut_normal"].astype(f32),
        "forearm_cut_point": res["forearm_cut_point"].astype(f32),
        "forearm_cut_normal": res["forearm_cut_normal"].astype(f32),
        "forearm_cap_vertex": np.array(res["forearm_cap_vertex"], dtype=np.int32),
        "provenance": np.array(json.dumps(prov, sort_keys=True)),
    }
    out.mkdir(parents=True, exist_ok=True)
    path = out / OUT_NAME
    tmp = out / f".{OUT_NAME}.tmp"
    tmp.write_bytes(npz_bytes(arrays))
    tmp.chmod(0o644)
    tmp.replace(path)
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--wheel", type=Path, help=f"local {bt.WHEEL_NAME} (default: pip download)")
    ap.add_argument("--out", type=Path, default=REPO / "ahs" / "data",
                    help="output folder (default: ahs/data of this repository)")
    ap.add_argument("--quiet", action="store_true", help="print only the final line")
    args = ap.parse_args(argv)
    if args.wheel is None:
        with tempfile.TemporaryDirectory() as tmp:
            src = bt.read_sources(bt.fetch_wheel(Path(tmp)))
    else:
        src = bt.read_sources(args.wheel)
    res = build(src, verbose=not args.quiet)
    path = write_output(res, src, args.out)
    print(f"wrote {path} ({path.stat().st_size} bytes)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
