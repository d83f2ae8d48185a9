"""Tests of the shipped hand template (ahs/data) and of ahs.model.template."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections import Counter
from importlib import resources
from pathlib import Path

import igl
import numpy as np
import pymeshlab
import pytest

from ahs.errors import InputError
from ahs.model.template import (
    FINGERS,
    PALMAR_AXIS,
    Template,
    bone_index,
    bone_stem,
    children,
    finger_bones,
    fingertip_bones,
    fingertips,
    load_template,
    mirror,
)

REPO = Path(__file__).resolve().parents[2]
WHEEL = "anny-0.6.2-py3-none-any.whl"

#: What the shipped build reached (scripts/build_template.py prints these).
VALENCE6_FRACTION_REACHED = 0.75
MIN_ANGLE_DEG = 20.0


@pytest.fixture(scope="module")
def left() -> Template:
    return load_template("left")


@pytest.fixture(scope="module")
def right() -> Template:
    return load_template("right")


# --------------------------------------------------------------------------- helpers
def rot(axis: np.ndarray, angle: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def signed_volume(V: np.ndarray, F: np.ndarray) -> float:
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def undirected_edges(F: np.ndarray) -> np.ndarray:
    return np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)


def valences(F: np.ndarray, n: int) -> np.ndarray:
    return np.bincount(np.unique(undirected_edges(F), axis=0).ravel(), minlength=n)


def n_components(F: np.ndarray, n: int) -> int:
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    e = undirected_edges(F)
    A = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    return int(connected_components(A, directed=False)[0])


def min_angles_deg(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    P = V[F]
    out = []
    for k in range(3):
        u = P[:, (k + 1) % 3] - P[:, k]
        w = P[:, (k + 2) % 3] - P[:, k]
        c = np.einsum("ij,ij->i", u, w) / (np.linalg.norm(u, axis=1) * np.linalg.norm(w, axis=1))
        out.append(np.degrees(np.arccos(np.clip(c, -1, 1))))
    return np.min(out, axis=0)


def section_vertices_around(V: np.ndarray, F: np.ndarray, point: np.ndarray,
                            normal: np.ndarray) -> int:
    """Vertices around the section loop (by the plane through point) nearest ``point``."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    s = (V - point) @ normal
    e = np.unique(undirected_edges(F), axis=0)
    ce = e[(s[e[:, 0]] > 0) != (s[e[:, 1]] > 0)]
    t = s[ce[:, 0]] / (s[ce[:, 0]] - s[ce[:, 1]])
    pts = V[ce[:, 0]] + t[:, None] * (V[ce[:, 1]] - V[ce[:, 0]])
    eid = {(int(a), int(b)): k for k, (a, b) in enumerate(ce)}
    links = []
    for tri in F:
        ks = [eid.get(tuple(sorted((int(tri[i]), int(tri[(i + 1) % 3]))))) for i in range(3)]
        ks = [k for k in ks if k is not None]
        if len(ks) == 2:
            links.append(ks)
    L = np.asarray(links).reshape(-1, 2)
    A = sp.coo_matrix((np.ones(len(L)), (L[:, 0], L[:, 1])), shape=(len(ce),) * 2)
    lab = connected_components(A, directed=False)[1]
    sel = lab == lab[np.argmin(np.linalg.norm(pts - point, axis=1))]
    ends = ce[sel]
    pos = np.where(s[ends[:, 0]] > 0, ends[:, 0], ends[:, 1])
    neg = np.where(s[ends[:, 0]] > 0, ends[:, 1], ends[:, 0])
    return min(len(np.unique(pos)), len(np.unique(neg)))


def limit_points(t: Template) -> np.ndarray:
    from ahs.model.loop import limit_positions

    return limit_positions(t.faces, t.vertices)


# --------------------------------------------------------------------------- loading
def test_loads_immutable_and_cached(left: Template) -> None:
    assert isinstance(left, Template)
    assert left.handedness == "left"
    assert load_template() is left
    assert left.vertices.dtype == np.float64 and left.faces.dtype == np.int64
    assert left.parents.dtype == np.int64 and left.weights.dtype == np.float64
    for name in ("vertices", "faces", "parents", "heads", "tails", "frames", "weights"):
        arr = getattr(left, name)
        assert not arr.flags.writeable, name
    with pytest.raises(ValueError):
        left.vertices[0, 0] = 1.0
    with pytest.raises(AttributeError):
        left.handedness = "right"  # type: ignore[misc]


@pytest.mark.parametrize("bad", ["Left", "both", "", "l", None, 0])
def test_unknown_handedness(bad) -> None:
    with pytest.raises(InputError, match="handedness"):
        load_template(bad)


def test_rig_file_is_canonical() -> None:
    text = (resources.files("ahs") / "data" / "template_left_rig.json").read_text()
    doc = json.loads(text)
    assert json.dumps(doc, sort_keys=True, indent=1) + "\n" == text
    assert doc["format"] == "ahs-template" and doc["version"] == 1
    assert doc["handedness"] == "left" and doc["units"] == "metres"
    assert {"package", "files", "sha256", "licence"} <= set(doc["source"])
    assert len(doc["bones"]) == 20
    for b in doc["bones"]:
        assert set(b) == {"name", "parent", "head", "tail", "frame"}
        for v in b["head"] + b["tail"] + sum(b["frame"], []):
            assert round(v, 9) == v
    assert (resources.files("ahs") / "data" / "LICENSE-template.md").is_file()


# --------------------------------------------------------------------------- the mesh
def test_size_and_triangles(left: Template) -> None:
    assert 400 <= left.n_vertices <= 900
    assert left.faces.ndim == 2 and left.faces.shape[1] == 3
    assert len(np.unique(left.faces)) == left.n_vertices  # no unreferenced vertices


def test_closed_manifold_genus0(left: Template) -> None:
    V, F = left.vertices, left.faces
    # every directed half-edge once and its twin once: closed, edge-manifold, oriented
    half = Counter(map(tuple, np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])))
    assert max(half.values()) == 1
    assert all((b, a) in half for (a, b) in half)
    # vertex-manifold: the link of every vertex is a single cycle
    links: dict[int, dict[int, int]] = {}
    for a, b, c in F:
        links.setdefault(int(a), {})[int(b)] = int(c)
        links.setdefault(int(b), {})[int(c)] = int(a)
        links.setdefault(int(c), {})[int(a)] = int(b)
    for v, nxt in links.items():
        start = next(iter(nxt))
        u, steps = nxt[start], 1
        while u != start:
            u, steps = nxt[u], steps + 1
            assert steps <= len(nxt)
        assert steps == len(nxt), f"vertex {v} is not manifold"
    assert n_components(F, len(V)) == 1
    n_edges = len(np.unique(undirected_edges(F), axis=0))
    assert len(V) - n_edges + len(F) == 2


def test_no_self_intersections(left: Template) -> None:
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(np.asarray(left.vertices), np.asarray(left.faces)))
    ms.compute_selection_by_self_intersections_per_face()
    assert ms.current_mesh().selected_face_number() == 0
    topo = ms.get_topological_measures()
    assert topo["genus"] == 0 and topo["boundary_edges"] == 0


def test_valence_mostly_six(left: Template) -> None:
    val = valences(left.faces, left.n_vertices)
    assert np.mean(val == 6) >= VALENCE6_FRACTION_REACHED
    assert val.min() >= 4 and val.max() <= 8


def test_no_slivers(left: Template) -> None:
    assert min_angles_deg(left.vertices, left.faces).min() >= MIN_ANGLE_DEG


def test_outward_orientation(left: Template) -> None:
    V, F = left.vertices, left.faces
    assert signed_volume(V, F) > 0
    # the face normal at the middle fingertip's farthest vertex points distally (+y)
    i = int(np.argmax(V[:, 1]))
    f = np.where((F == i).any(axis=1))[0]
    n = np.cross(V[F[f, 1]] - V[F[f, 0]], V[F[f, 2]] - V[F[f, 0]]).sum(axis=0)
    assert n[1] > 0


def test_fingers_have_enough_vertices_around(left: Template) -> None:
    # Mid-bone sections of the phalanges; finger1-1 and finger5-1 are left out: their
    # mid-planes also cut the palm / the web next to the little finger.
    for n in range(1, 6):
        for k in (1, 2, 3):
            if (n, k) in ((1, 1), (5, 1)):
                continue
            b = bone_index(left, f"finger{n}-{k}")
            h, t = left.heads[b], left.tails[b]
            around = section_vertices_around(left.vertices, left.faces, 0.5 * (h + t),
                                             (t - h) / np.linalg.norm(t - h))
            assert around >= 6, (left.bone_names[b], around)


# --------------------------------------------------------------------------- weights
def test_weights(left: Template) -> None:
    W = left.weights
    assert W.shape == (left.n_vertices, 20)
    assert np.all(W >= 0)
    np.testing.assert_allclose(W.sum(axis=1), 1.0, atol=1e-12)
    assert (W > 0).sum(axis=1).max() <= 4
    assert np.all((W > 0).sum(axis=0) > 0), "every bone influences some vertices"
    assert np.all((W > 0.5).sum(axis=0) > 0), "every bone dominates some vertices"
    # the cap closing the wrist belongs to the wrist bone
    rig = json.loads((resources.files("ahs") / "data" / "template_left_rig.json").read_text())
    plane = rig["cut_plane"]
    d = (left.vertices - np.asarray(plane["point"])) @ np.asarray(plane["normal"])
    limit_d = (limit_points(left) - np.asarray(plane["point"])) @ np.asarray(plane["normal"])
    cap = limit_d < 0.001
    assert cap.sum() > 10 and np.all(d[cap] < 0.005)
    np.testing.assert_array_equal(W[cap, 0], 1.0)
    # fingertip vertices follow the distal phalanx
    for b in fingertip_bones(left):
        tip = left.tails[b]
        near = np.linalg.norm(left.vertices - tip, axis=1) < 0.008
        assert near.any() and np.all(W[near].argmax(axis=1) == b), left.bone_names[b]


# --------------------------------------------------------------------------- skeleton
def test_bone_tree(left: Template) -> None:
    assert left.n_bones == 20 and len(set(left.bone_names)) == 20
    assert left.parents[0] == -1
    assert np.all(left.parents[1:] >= 0) and np.all(left.parents[1:] < np.arange(1, 20))
    assert left.bone_names[0] == "wrist.L"
    par = {left.bone_names[b]: left.bone_names[p] for b, p in enumerate(left.parents) if p >= 0}
    assert par["finger1-1.L"] == "wrist.L"
    for i in range(1, 5):
        assert par[f"metacarpal{i}.L"] == "wrist.L"
        assert par[f"finger{i + 1}-1.L"] == f"metacarpal{i}.L"
    for n in range(1, 6):
        assert par[f"finger{n}-2.L"] == f"finger{n}-1.L"
        assert par[f"finger{n}-3.L"] == f"finger{n}-2.L"
        # chains are connected: a phalanx's tail is its child's head
        for k in (1, 2):
            a, b = bone_index(left, f"finger{n}-{k}"), bone_index(left, f"finger{n}-{k + 1}")
            np.testing.assert_allclose(left.tails[a], left.heads[b], atol=1e-8)
    np.testing.assert_allclose(left.heads[0], 0.0, atol=1e-12)  # origin at the wrist
    assert children(left)[0] == (1, 2, 3, 4, 5)
    assert all(children(left)[b] == () for b in fingertip_bones(left))


def test_rest_frame_axes(left: Template) -> None:
    mcp3 = left.heads[bone_index(left, "finger3-1")]
    assert abs(mcp3[0]) < 1e-8 and abs(mcp3[2]) < 1e-8 and mcp3[1] > 0.05
    # left hand: thumb on the -x side, little finger on the +x side
    assert left.heads[bone_index(left, "finger1-2"), 0] < 0
    assert left.heads[bone_index(left, "finger5-1"), 0] > 0
    assert left.heads[bone_index(left, "finger2-1"), 0] < 0


def test_frames_are_rotations_along_bones(left: Template, right: Template) -> None:
    for t in (left, right):
        for b in range(t.n_bones):
            R = t.frames[b]
            np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
            assert np.linalg.det(R) > 0.999999
            d = t.tails[b] - t.heads[b]
            np.testing.assert_allclose(R[:, 1], d / np.linalg.norm(d), atol=1e-7)


def test_fingers_2_to_5_frames_use_palm_normal(left: Template) -> None:
    for n in range(2, 6):
        for b in finger_bones(left, n, with_metacarpal=True):
            x, y, z = left.frames[b].T
            assert abs(x @ PALMAR_AXIS) < 1e-7  # x = unit(y X n) is orthogonal to n
            assert z @ PALMAR_AXIS > 0.5  # z = x X y points to the palm side


def test_phalanx_heads_inside_mesh(left: Template, right: Template) -> None:
    for t in (left, right):
        idx = [b for b in range(t.n_bones) if bone_stem(t.bone_names[b]).startswith("finger")]
        w = igl.winding_number(np.asarray(t.vertices), np.asarray(t.faces),
                               np.ascontiguousarray(t.heads[idx]))
        assert np.all(w > 0.5), w


def test_hand_dimensions(left: Template) -> None:
    # MakeHuman hm08 (default shape) gives 0.177 m and 0.079 m (scripts/build_template.py)
    tip = left.tails[bone_index(left, "finger3-3")]
    length = float(np.linalg.norm(tip - left.heads[0]))
    assert 0.15 <= length <= 0.21
    # palm breadth across the metacarpal heads (MCP 2 -> MCP 5 line), on the limit surface
    P = limit_points(left)
    a = left.heads[bone_index(left, "finger2-1")]
    c = left.heads[bone_index(left, "finger5-1")]
    u = (c - a) / np.linalg.norm(c - a)
    rel = P - a
    tube = np.linalg.norm(rel - np.outer(rel @ u, u), axis=1) < 0.006
    span = rel[tube] @ u
    width = float(span.max() - span.min())
    assert 0.07 <= width <= 0.10
    assert np.linalg.norm(c - a) < width  # the joints lie inside the palm


def test_limit_surface_reaches_the_makehuman_surface() -> None:
    # The control mesh is fitted so that its Loop limit surface approximates MakeHuman's
    # full-resolution hand (shipped as the reference simulator's hand, the same hm08 mesh
    # and joints); the interpolating mesh it replaced cut corners: 0.25 mm inside on
    # average, and 0.5-1.3 mm short at the fingertips, which the fitter paid for with
    # distal bones stretched by about 1 mm on any hand that is not its own template.
    from ahs.model.hand import load_hand
    from ahs.sensor.reference_sim import load_reference_hand

    model, ref = load_hand("left"), load_reference_hand()
    V, F = (np.asarray(a) for a in model.surface(np.asarray(model.template.vertices), 3))
    R = np.asarray(ref.vertices, np.float64)
    R = R[R[:, 1] > 0.01]  # distal of the wrist (the template's cap is not MakeHuman's)
    signed = igl.signed_distance(R, np.ascontiguousarray(V, np.float64),
                                 np.ascontiguousarray(F, np.int64))[0]
    assert abs(np.mean(signed)) < 0.2e-3 and np.percentile(np.abs(signed), 95) < 0.7e-3
    t = model.template
    for b in fingertip_bones(t):
        u = t.tails[b] - t.heads[b]
        length = np.linalg.norm(u)
        u = u / length

        def reach(X: np.ndarray) -> float:
            rel = X - t.heads[b]
            a = rel @ u
            near_axis = np.linalg.norm(rel - np.outer(a, u), axis=1) < 0.5 * length
            return float(a[(a > 0) & near_axis].max())

        assert abs(reach(V) - reach(np.asarray(ref.vertices))) < 0.7e-3, t.bone_names[b]


# --------------------------------------------------------------------------- mirroring
def test_mirror(left: Template, right: Template) -> None:
    assert right.handedness == "right"
    assert right == mirror(left)
    assert right.bone_names[0] == "wrist.R" and right.bone_names[-1] == "finger5-3.R"
    S = np.array([-1.0, 1.0, 1.0])
    np.testing.assert_array_equal(right.vertices, left.vertices * S)
    np.testing.assert_array_equal(right.heads, left.heads * S)
    np.testing.assert_array_equal(right.tails, left.tails * S)
    np.testing.assert_array_equal(right.faces, left.faces[:, [0, 2, 1]])
    np.testing.assert_array_equal(right.weights, left.weights)
    np.testing.assert_array_equal(right.parents, left.parents)
    assert signed_volume(right.vertices, right.faces) > 0
    assert np.all(np.linalg.det(right.frames) > 0.999999)
    M = np.diag(S)
    for b in range(20):
        x, y, z = left.frames[b].T
        np.testing.assert_allclose(right.frames[b], np.stack([-M @ x, M @ y, M @ z], axis=1))
    assert mirror(mirror(left)) == left
    assert mirror(right) == left
    assert right != left
    # the right hand's thumb is on the +x side
    assert right.heads[bone_index(right, "finger1-2"), 0] > 0


@pytest.mark.parametrize("hand", ["left", "right"])
def test_flexion_curls_towards_palm(hand: str) -> None:
    t = load_template(hand)
    palm_centre = np.mean([t.heads[0]] + [t.heads[bone_index(t, f"finger{n}-1")]
                                          for n in range(2, 6)], axis=0)
    ulnar = t.heads[bone_index(t, "finger5-1")] - t.heads[bone_index(t, "finger2-1")]
    for b in range(t.n_bones):
        stem = bone_stem(t.bone_names[b])
        h, tl = t.heads[b], t.tails[b]
        moved = h + rot(t.frames[b][:, 0], 0.5) @ (tl - h)
        step = moved - tl
        if stem.startswith("finger1-"):
            assert step @ (palm_centre - tl) > 0, stem
            assert step @ ulnar > 0, stem  # towards the little-finger side
        elif stem.startswith("finger"):
            assert step @ PALMAR_AXIS > 0, stem
        # a negative rotation extends: the opposite direction
        back = h + rot(t.frames[b][:, 0], -0.5) @ (tl - h) - tl
        if stem.startswith("finger") and not stem.startswith("finger1-"):
            assert back @ PALMAR_AXIS < 0, stem


# --------------------------------------------------------------------------- helpers API
def test_bone_lookup_and_fingers(left: Template, right: Template) -> None:
    assert bone_index(left, "finger3-1.L") == bone_index(left, "finger3-1") == 11
    assert bone_index(right, "finger3-1.R") == 11
    with pytest.raises(InputError):
        bone_index(left, "finger3-1.R")
    with pytest.raises(InputError):
        bone_index(left, "finger6-1")
    assert finger_bones(left, "thumb") == (5, 6, 7)
    assert finger_bones(left, "index", with_metacarpal=True) == (1, 8, 9, 10)
    assert finger_bones(left, 5) == (17, 18, 19)
    with pytest.raises(InputError):
        finger_bones(left, "pinky")
    assert len(FINGERS) == 5
    assert fingertip_bones(left) == (7, 10, 13, 16, 19)
    tips = fingertips(left)
    assert tips.shape == (5, 3)
    assert int(np.argmax(tips[:, 1])) == 2  # the middle finger is the longest


def test_template_validates() -> None:
    t = load_template()
    bad = np.array(t.parents)
    bad[3] = 7
    with pytest.raises(ValueError):
        Template(t.vertices, t.faces, t.bone_names, bad, t.heads, t.tails, t.frames,
                 t.weights, "left")
    with pytest.raises(ValueError):
        Template(t.vertices, t.faces, t.bone_names, t.parents, t.heads, t.tails, t.frames,
                 t.weights, "ambidextrous")


# --------------------------------------------------------------------------- rebuild
def _local_wheel() -> Path | None:
    candidates = [os.environ.get("AHS_ANNY_WHEEL"), REPO / ".whl" / WHEEL,
                  Path("/tmp/anny") / WHEEL]
    for c in candidates:
        if c and Path(c).is_file():
            return Path(c)
    return None


@pytest.mark.slow
def test_rebuild_is_byte_identical(tmp_path: Path) -> None:
    wheel = _local_wheel()
    if wheel is None:
        pytest.skip(f"no local {WHEEL} (set AHS_ANNY_WHEEL)")
    subprocess.run([sys.executable, str(REPO / "scripts" / "build_template.py"), "--wheel",
                    str(wheel), "--out", str(tmp_path), "--quiet"], check=True)
    data = resources.files("ahs") / "data"
    for name in ("template_left.ply", "template_left_rig.json"):
        assert (tmp_path / name).read_bytes() == (data / name).read_bytes(), name
