"""Fit folders: write/read round trip, atomic replacement, strict JSON."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from ahs.errors import InputError
from ahs.fit.result import (FORMAT, compute_metrics, posed_surfaces, read_fit, read_masks, software_versions,
                            strict_json, write_fit)
from ahs.fit.metrics import true_params
from ahs.fit.types import FitData, FitOutcome, FitParams, FrameData
from ahs.io.ply import read_ply
from ahs.model import kinematics as kin
from ahs.model.hand import load_hand
from ahs.imaging.camera import Intrinsics, points_from_depth
from ahs.imaging.render import DepthRenderer
from ahs.model.subjects import facing_camera_rotation

INTR = Intrinsics(width=160, height=120, fx=120.0, fy=120.0, cx=79.5, cy=59.5, depth_unit_mm=1.0,
                  handedness=None)


@pytest.fixture(scope="module")
def fit_case():
    """Two frames of the template rendered where the parameters say: a perfect fit."""
    from scipy.spatial.transform import Rotation

    model = load_hand("right")
    B = model.n_bones
    kappa = kin.identity_shape(B)
    kappa[0] = 1.05
    kappa[5] = 1.1
    core = model.rest_vertices(kappa).points
    theta = np.zeros((2, model.n_pose))
    for f, roll in enumerate((0.0, 0.4)):
        R = facing_camera_rotation() @ kin.exp_map(np.array([0.0, roll, 0.0]))
        theta[f, :3] = Rotation.from_matrix(R).as_rotvec()
        theta[f, 3:6] = [0.0, 0.09, 0.5]
        theta[f, 6 + 3 * 9] = 0.5  # a flexed finger joint
    instance = np.zeros((2,) + core.shape)
    instance[1, :5] = 1e-3
    params = FitParams(core=core, kappa=kappa, theta=theta, instance=instance)
    surfaces = posed_surfaces(model, params, level=2)
    frames = []
    r = DepthRenderer(INTR)
    for f, (V, F) in enumerate(surfaces):
        r.add_mesh("hand", V, F)
        res = r.render()
        pts, _ = points_from_depth(res.depth, INTR, res.mask)
        frames.append(FrameData(f"f{f}", pts[:200], np.tile([0, 0, -1.0], (200, 1)), pts,
                                res.mask, res.depth))
    data = FitData(INTR, "right", tuple(frames), skipped=(("f9", "degenerate: 3 points"),),
                   source="/nonexistent/seq")
    outcome = FitOutcome(
        method="correspondence", params=params,
        energies={"data": 1.5, "prior": float("nan"), "pose": np.float64(0.25)},
        history=[{"iteration": 0, "energy": 2.0, "time_s": 0.1},
                 {"iteration": 1, "energy": float("inf"), "time_s": 0.2}],
        timings={"fit_s": np.float32(1.5)}, config={"n_points": 200, "levels": (1, 2)},
        extra={"init": {"scale": 1.0}, "flag": np.bool_(True), "n": np.int64(3)})
    return model, data, outcome


def test_round_trip(tmp_path, fit_case):
    model, data, outcome = fit_case
    out = write_fit(tmp_path / "fit", outcome, model, data, level=2)
    res = read_fit(out)
    p = outcome.params
    assert res.method == "correspondence" and res.handedness == "right" and res.stems == ("f0", "f1")
    assert np.array_equal(res.params.kappa, p.kappa) and np.array_equal(res.params.theta, p.theta)
    assert np.array_equal(res.params.core, p.core) and np.array_equal(res.params.instance, p.instance)
    assert np.array_equal(res.theta("f1"), p.theta[1])
    # Meshes: control = core with the template faces; rest = its limit surface; frames posed
    # with the instance offsets.
    assert np.array_equal(res.control[1], model.template.faces)
    V, F = model.surface(p.core, 2)
    assert np.allclose(res.rest[0], V) and np.array_equal(res.rest[1], F)
    for (Vf, Ff), stem in zip(posed_surfaces(model, p, 2), res.stems):
        assert np.allclose(res.frames[stem][0], Vf) and np.array_equal(res.frames[stem][1], Ff)
    moved = posed_surfaces(model, FitParams(p.core, p.kappa, p.theta, np.zeros_like(p.instance)), 2)
    assert not np.allclose(moved[1][0], res.frames["f1"][0])
    assert (tmp_path / "fit" / "frames" / "f0.ply").is_file()
    # The masks the fit saw come back exactly; a fit without them reads as None.
    masks = read_masks(out, res.stems)
    assert set(masks) == {"f0", "f1"}
    for fr in data.frames:
        assert masks[fr.stem].dtype == bool and np.array_equal(masks[fr.stem], fr.mask) and fr.mask.any()
    assert read_masks(out, ["f0", "f9"]) is None
    assert read_ply(tmp_path / "fit" / "rest.ply").vertices.shape == V.shape
    # The perfect fit has (almost) zero metrics; they were computed because none were given.
    m = res.metrics
    assert m["E_d2m_mm"] < 0.05 and m["E_m2d_px"] < 0.5 and set(m["per_frame"]) == {"f0", "f1"}
    assert "gt" not in m
    # Contents of result.json.
    raw = res.raw
    assert raw["format"] == FORMAT and raw["skipped"] == [{"stem": "f9", "reason": "degenerate: 3 points"}]
    assert raw["handedness_source"].startswith("assumed")
    assert raw["parameters"]["pose"]["f0"]["instance_offsets_m"] is None
    assert raw["parameters"]["shape"]["bone_scales"][model.template.bone_names[4]] == pytest.approx(1.1)
    assert len(raw["parameters"]["shape"]["bone_lengths_mm"]) == model.n_bones
    assert res.energies["pose"] == 0.25 and res.energies["prior"] is None
    assert res.history[1]["energy"] is None and res.config["levels"] == [1, 2]
    assert res.extra["flag"] is True and res.extra["n"] == 3
    assert raw["nulls"] == {"$.energies.prior": "NaN (undefined)", "$.history[1].energy": "+inf"}
    v = res.versions
    for k in ("ahs", "numpy", "scipy", "mitsuba", "drjit", "igl", "python"):
        assert isinstance(v[k], str) and v[k]
    assert v == software_versions()


def test_json_is_strict(tmp_path, fit_case):
    model, data, outcome = fit_case
    out = write_fit(tmp_path / "fit", outcome, model, data, metrics={"E_d2m_mm": math.nan, "E_m2d_px": 1.0},
                    level=1)
    text = (out / "result.json").read_text()

    def no_constants(name):
        raise AssertionError(f"non-standard JSON constant {name}")

    doc = json.loads(text, parse_constant=no_constants)
    assert doc["metrics"]["E_d2m_mm"] is None and "$.metrics.E_d2m_mm" in doc["nulls"]
    with pytest.raises(TypeError, match="not JSON-serialisable"):
        strict_json({"a": object()})


def test_failing_write_leaves_the_old_folder(tmp_path, fit_case):
    model, data, outcome = fit_case
    out = write_fit(tmp_path / "fit", outcome, model, data, level=1)
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    bad = FitOutcome("correspondence", outcome.params, {}, [], {}, {"x": object()})
    with pytest.raises(TypeError):
        write_fit(out, bad, model, data, metrics={}, level=1)
    # A failure while the files are being written (here: a mesh that cannot be written).
    p = outcome.params
    broken = FitOutcome("correspondence", FitParams(p.core, p.kappa, p.theta, p.instance), {}, [], {}, {})

    import ahs.fit.result as R

    orig = R.write_ply
    calls = {"n": 0}

    def failing(path, *a, **k):
        calls["n"] += 1
        if calls["n"] == 3:
            raise OSError("disk full")
        return orig(path, *a, **k)

    R.write_ply = failing
    try:
        with pytest.raises(OSError, match="disk full"):
            write_fit(out, broken, model, data, metrics={}, level=1)
    finally:
        R.write_ply = orig
    after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before
    assert [q.name for q in tmp_path.iterdir()] == ["fit"]  # no temporary folder left
    with pytest.raises(ValueError, match="fitted frames"):
        write_fit(out, FitOutcome("x", FitParams(p.core, p.kappa, p.theta[:1], p.instance[:1]), {}, [], {}, {}),
                  model, data, metrics={})


def test_read_errors(tmp_path):
    with pytest.raises(InputError, match="no result.json"):
        read_fit(tmp_path)
    (tmp_path / "result.json").write_text("{not json")
    with pytest.raises(InputError, match="malformed"):
        read_fit(tmp_path)
    (tmp_path / "result.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(InputError, match="not an ahs-fit"):
        read_fit(tmp_path)


def test_compute_metrics_with_ground_truth(tmp_path):
    """The true pose and bone scales on a simulated sequence: small errors, and the
    ground-truth block is present (the core is the template's, not the subject's)."""
    from ahs.fit.data import prepare_data
    from ahs.sensor.simulate import SimulationSpec, simulate_sequence

    gt = simulate_sequence(tmp_path / "seq", SimulationSpec(subject_seed=2, motion_seed=3, frames=2,
                                                             noise="none"), quiet=True)
    data = prepare_data(tmp_path / "seq", n_points=300)
    model = load_hand("left")
    params = true_params(model, gt)
    m = compute_metrics(model, params, data)
    assert set(m["per_frame"]) == {"000", "008"} and m["E_d2m_mm"] < 3.0  # stems: video frame numbers
    # Outside pixels: mostly the wrist stub of the model, which the segmenter cuts off.
    assert m["E_m2d_px"] < 10.0
    g = m["gt"]
    assert g["surface"]["fit_to_true"]["mean_mm"] < 5.0 and g["surface"]["true_to_fit"]["mean_mm"] < 5.0
    assert g["surface"]["fit_to_true"]["p95_mm"] >= g["surface"]["fit_to_true"]["mean_mm"]
    assert len(g["bones"]["per_bone_mm"]) == model.n_bones and g["bones"]["mean_abs_mm"] < 5.0
    assert "rest" in g
    print(f"true pose + template core: E_d2m {m['E_d2m_mm']:.2f} mm, E_m2d {m['E_m2d_px']:.2f} px, "
          f"fit->true {g['surface']['fit_to_true']['mean_mm']:.2f} mm, bones {g['bones']['mean_abs_mm']:.2f} mm")


def test_joints_json(tmp_path, fit_case):
    """joints.json: the 21 keypoints of the common layout, posed as fitted (camera frame,
    the frame of frames/<stem>.ply), projected with the sequence's camera, and at rest."""
    from scipy.spatial import cKDTree

    from ahs.model.keypoints import KEYPOINTS

    model, data, outcome = fit_case
    out = write_fit(tmp_path / "fit", outcome, model, data, level=2)
    doc = json.loads((out / "joints.json").read_text())
    raw = json.loads((out / "result.json").read_text())
    assert raw["files"]["joints"] == "joints.json"
    assert doc["layout"] == list(KEYPOINTS) and len(KEYPOINTS) == 21
    assert (KEYPOINTS[0], KEYPOINTS[4], KEYPOINTS[8], KEYPOINTS[20]) == ("wrist", "thumb_tip", "index_tip", "little_tip")
    p = outcome.params
    res = read_fit(out)
    lengths = raw["parameters"]["shape"]["bone_lengths_mm"]
    side = model.template.bone_names[0].rsplit(".", 1)[1]
    for f, stem in enumerate(data.stems):
        K = np.asarray(doc["frames"][stem])
        assert K.shape == (21, 3)
        # The wrist joint is the rigid transform's origin.
        assert np.allclose(K[0], p.theta[f, 3:6])
        # Every joint lies inside the posed hand: within a finger's radius of its surface.
        d, _ = cKDTree(res.frames[stem][0]).query(K)
        assert d.max() < 0.015, d.max()
        # Pixels: the pinhole projection of the camera-frame joints.
        uv = np.asarray(doc["pixels"][stem])
        assert np.allclose(uv[:, 0], INTR.fx * K[:, 0] / K[:, 2] + INTR.cx)
        assert np.allclose(uv[:, 1], INTR.fy * K[:, 1] / K[:, 2] + INTR.cy)
    # At rest: the wrist at the origin; consecutive joints of a digit are its bones' lengths.
    R = np.asarray(doc["rest"])
    assert np.allclose(R[0], 0.0)
    for d_i, digit in enumerate(("thumb", "index", "middle", "ring", "little")):
        k0 = 1 + 4 * d_i
        for j in range(3):
            bone = f"finger{d_i + 1}-{j + 1}.{side}"
            assert np.linalg.norm(R[k0 + j + 1] - R[k0 + j]) * 1e3 == pytest.approx(lengths[bone], rel=1e-9)


def test_keypoint_map_names_missing_bones():
    from ahs.model.keypoints import keypoint_map

    names = load_hand("left").template.bone_names
    km = keypoint_map(names)
    assert km.bone.shape == (21,) and km.tail.sum() == 5
    assert keypoint_map([n.rsplit(".", 1)[0] for n in names]).bone.tolist() == km.bone.tolist()
    with pytest.raises(ValueError, match="finger5-3"):
        keypoint_map([n for n in names if not n.startswith("finger5-3")])


def test_model_glb_round_trip(tmp_path, fit_case):
    """model.glb: the personalised rest surface, skeleton and weights, a keyframe per
    frame; plain LBS of the stored mesh with the animated joints gives the posed fit
    (instance offsets are not part of a rig: frame f0 has none, f1 has some)."""
    import pygltflib

    from ahs.model.rig import keyframe_times
    from ahs.fit.metrics import point_surface_distance
    from ahs.io.gltf import pose_rig, read_rig

    model, data, outcome = fit_case
    out = write_fit(tmp_path / "fit", outcome, model, data, level=2)
    assert json.loads((out / "result.json").read_text())["files"]["model"] == "model.glb"
    doc = pygltflib.GLTF2().load_binary(str(out / "model.glb"))
    assert doc.asset.version == "2.0" and len(doc.skins[0].joints) == model.n_bones
    assert {"POSITION", "NORMAL", "JOINTS_0", "WEIGHTS_0"} <= {k for k, v in vars(doc.meshes[0].primitives[0].attributes).items() if v is not None}
    rig = read_rig(out / "model.glb")
    res = read_fit(out)
    assert np.allclose(rig.vertices, res.rest[0], atol=1e-6) and np.array_equal(rig.faces, res.rest[1])
    assert np.allclose(rig.weights.sum(axis=1), 1.0, atol=1e-6) and rig.joints.max() < model.n_bones
    assert rig.names == tuple(model.template.bone_names) and rig.keyframe_names == data.stems
    assert np.array_equal(rig.parents, model.skeleton.parents)
    # The bind pose is the rest pose: the joints at the user's rest joint positions.
    heads, _ = kin.joint_positions(model.skeleton, kin.identity_pose(model.n_bones), outcome.params.kappa)
    assert np.allclose(rig.bind[:, :3, 3], heads.points, atol=1e-6)
    assert np.allclose(rig.times, keyframe_times(data.stems))
    for f, stem in enumerate(data.stems):
        V = pose_rig(rig, f)
        # The animated joints are the fitted skeleton, posed.
        h, _ = kin.joint_positions(model.skeleton, outcome.params.theta[f], outcome.params.kappa)
        assert np.allclose(rig.world[f][:, :3, 3], h.points, atol=1e-5)
        d = np.linalg.norm(V - res.frames[stem][0], axis=1) * 1e3
        assert d.mean() < (0.5 if f == 0 else 1.0), (stem, d.mean())
        # And it is a hand in the camera frame where the depth saw it.
        dd = point_surface_distance(data.frames[f].all_points, (V, rig.faces))
        assert np.median(dd) < 0.5e-3, np.median(dd)


def test_keyframe_times():
    from ahs.model.rig import keyframe_times

    assert np.allclose(keyframe_times(["000", "008", "016"]), [0.0, 8 / 30, 16 / 30])
    assert np.allclose(keyframe_times(["a", "b"]), [0.0, 1 / 30])
    assert np.allclose(keyframe_times(["010", "002"]), [0.0, 1 / 30])
