"""Automatic initialisation on simulated sequences (ground truth read only by the test)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from ahs.fit.data import prepare_data
from ahs.fit.init import InitConfig, initialise, rigid_icp, rotation_angle
from ahs.io.sequence import write_sequence
from ahs.model import kinematics as kin
from ahs.model.hand import load_hand
from ahs.imaging.presets import load_preset
from ahs.imaging.render import DepthRenderer
from ahs.sensor.simulate import SimulationSpec, simulate_sequence
from ahs.model.subjects import facing_camera_rotation

CASES = [("left", 21, 1), ("left", 22, 2), ("right", 23, 3), ("right", 24, 4)]


def _errors(params, data, gt_frames):
    """Per frame: rotation error (deg), wrist translation error (cm), palm side right."""
    out = []
    for f, fr in enumerate(data.frames):
        th = np.asarray(gt_frames[fr.stem])
        Rg, tg = kin.exp_map(th[:3]), th[3:6]
        R, t = kin.exp_map(params.theta[f, :3]), params.theta[f, 3:6]
        out.append((np.degrees(rotation_angle(R, Rg)), np.linalg.norm(t - tg) * 100,
                    float(R[:, 2] @ Rg[:, 2]) > 0))
    return np.array(out)


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    root = tmp_path_factory.mktemp("init")
    runs = []
    for hand, ss, ms in CASES:
        out = root / f"{hand}_{ss}"
        simulate_sequence(out, SimulationSpec(subject_seed=ss, motion_seed=ms, frames=5, hand=hand),
                          quiet=True)
        gt = json.loads((out / "gt" / "params.json").read_text())
        data = prepare_data(out, n_points=500)
        model = load_hand(data.handedness)
        params, info = initialise(model, data, return_info=True)
        runs.append((hand, data, model, params, info, gt))
    return runs


def test_the_other_hand_is_named_only_when_it_fits_better(simulated):
    from ahs.fit.init import other_hand_message

    for hand, data, model, params, info, gt in simulated:
        assert other_hand_message(data, None, info) is None  # the true hand
        other = "right" if hand == "left" else "left"
        wrong = dataclasses.replace(data, handedness=other)
        _, winfo = initialise(load_hand(other), wrong, return_info=True)
        message = other_hand_message(wrong, None, winfo)
        assert message is not None and f'"handedness": "{hand}"' in message and "intrinsics.json" in message


def test_parameters_have_the_documented_form(simulated):
    for hand, data, model, params, info, gt in simulated:
        assert data.handedness == hand
        F = data.n_frames
        assert params.theta.shape == (F, model.n_pose) and params.kappa.shape == (model.n_shape,)
        assert np.all(params.theta[:, 6:] == 0.0)  # fingers at rest
        assert np.all(params.kappa[1:] == 1.0) and 0.8 <= params.kappa[0] <= 1.25
        assert np.allclose(params.core, model.rest_vertices(params.kappa).points)
        assert params.instance.shape == (F,) + params.core.shape and not params.instance.any()
        assert len(info["frames"]) == F and info["config"]["sigma_mm"] == 3.0
        json.dumps(info, allow_nan=False)
        # The true global scale is within about 10 % (flexed fingers shorten the cloud).
        assert abs(params.kappa[0] / gt["kappa"][0] - 1.0) < 0.15


def test_rigid_pose_is_close_to_the_truth_for_most_frames(simulated):
    errs = np.concatenate([_errors(p, d, {g["stem"]: g["theta"] for g in gt["frames"]})
                           for _, d, _, p, _, gt in simulated])
    rot_ok = np.mean(errs[:, 0] < 30.0)
    t_ok = np.mean(errs[:, 1] < 3.0)
    palm_ok = np.mean(errs[:, 2])
    print(f"init on {len(errs)} simulated frames: rotation < 30 deg {rot_ok:.2f}, "
          f"translation < 3 cm {t_ok:.2f}, palm side {palm_ok:.2f}, "
          f"median rotation {np.median(errs[:, 0]):.1f} deg, median translation "
          f"{np.median(errs[:, 1]):.2f} cm")
    assert rot_ok >= 0.85 and t_ok >= 0.9 and palm_ok == 1.0
    assert np.median(errs[:, 0]) < 15.0 and np.median(errs[:, 1]) < 1.5


def _render_sequence(path, hand, rotations, distance=0.55):
    """Noise-free depth of the template posed rigidly (no background)."""
    model = load_hand(hand)
    intr = dataclasses.replace(load_preset("sr300").intrinsics, handedness=hand)
    tess = model.tessellation(3)
    V0 = model.rest_vertices().points
    centre = tess.W @ V0
    centre = 0.5 * (centre.min(axis=0) + centre.max(axis=0))
    r = DepthRenderer(intr)
    depth, thetas = [], []
    for R in rotations:
        t = np.array([0.0, 0.0, distance]) - R @ centre
        th = kin.identity_pose(model.n_bones)
        th[:3] = kin_rotvec(R)
        th[3:6] = t
        S = tess.W @ model.pose(th).points
        if "hand" in r.names:
            r.set_vertices("hand", S)
        else:
            r.add_mesh("hand", S, tess.triangles)
        depth.append(r.render().depth)
        thetas.append(th)
    stems = [f"{i:03d}" for i in range(len(rotations))]
    write_sequence(path, intr, stems, np.stack(depth))
    masks = np.stack(depth) > 0
    return prepare_data(path, n_points=600, masks=masks), dict(zip(stems, thetas)), model


def kin_rotvec(R):
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_rotvec()


@pytest.mark.parametrize("hand", ["left", "right"])
def test_palm_towards_away_rolled_and_turned_are_not_flipped(tmp_path, hand):
    R0 = facing_camera_rotation()
    roty = lambda a: kin.exp_map(np.array([0.0, np.radians(a), 0.0]))  # noqa: E731
    rotz = lambda a: kin.exp_map(np.array([0.0, 0.0, np.radians(a)]))  # noqa: E731
    rots = [R0, R0 @ roty(180.0), R0 @ roty(60.0), R0 @ roty(-85.0), R0 @ rotz(90.0),
            R0 @ roty(180.0) @ rotz(-45.0)]
    data, thetas, model = _render_sequence(tmp_path / hand, hand, rots)
    # Independent poses, not a motion: no temporal coupling.
    params = initialise(model, data, {"temporal_weight": 0.0, "propagate": 0})
    errs = _errors(params, data, thetas)
    assert np.all(errs[:, 2]), errs  # the palm side is right in every frame
    assert np.all(errs[:, 0] < 20.0), errs
    assert np.all(errs[:, 1] < 2.0), errs
    # The template itself: the scale is found within 10 %.
    assert abs(params.kappa[0] - 1.0) < 0.1


def test_config_and_icp():
    from ahs.config import from_dict, to_dict
    from ahs.errors import InputError

    with pytest.raises(InputError, match="unknown key init.nope"):
        from_dict(InitConfig, {"nope": 1}, prefix="init.")
    for bad in ({"sigma_mm": 0.0}, {"scale_clamp": [1.2, 0.9]}, {"finger_flex": [1.5]},
                {"render_stride": 0}, {"roll_deg": []}):
        with pytest.raises(InputError):
            from_dict(InitConfig, bad)
    c = from_dict(InitConfig, {"roll_deg": [0.0], "scale": 1.1})
    assert c.roll_deg == (0.0,) and to_dict(c)["roll_deg"] == [0.0]
    # ICP recovers a small rigid offset of the template from its own surface points.
    from ahs.fit.init import _template

    model = load_hand("left")
    kappa = kin.identity_shape(model.n_bones)
    tpl = _template(model, kappa, 2)
    rng = np.random.default_rng(0)
    idx = rng.choice(len(tpl.S), 800, replace=False)
    Rt = kin.exp_map(np.array([0.1, -0.05, 0.08]))
    tt = np.array([0.01, -0.005, 0.5])
    P = tpl.S[idx] @ Rt.T + tt
    N = tpl.N[idx] @ Rt.T
    R, t = rigid_icp(tpl, P, N, np.eye(3), np.array([0.0, 0.0, 0.5]), 30, (0.02, 0.004), 0.05, 0.0)
    assert np.degrees(rotation_angle(R, Rt)) < 0.5 and np.linalg.norm(t - tt) < 5e-4


def test_the_hypotheses_icps_in_a_child_process_give_the_same_start(simulated):
    """The hypotheses' rigid ICPs run half in a forked child (ahs.fit.forked); the
    initialisation is that of one process, with BLAS on one thread in both."""
    from threadpoolctl import threadpool_limits

    from ahs.fit import forked

    if forked.usable_cores() < 2:
        pytest.skip("one usable core: no child")
    hand, data, model, params, info, gt = simulated[0]
    with threadpool_limits(1):
        par, pinfo = initialise(model, data, return_info=True)
        with forked.shared_cores():  # no child
            ser, sinfo = initialise(model, data, return_info=True)
    np.testing.assert_allclose(par.theta, ser.theta, rtol=0, atol=1e-12)
    assert par.kappa[0] == ser.kappa[0]
    assert [f["hypothesis"] for f in pinfo["frames"]] == [f["hypothesis"] for f in sinfo["frames"]]
    assert [f["n_candidates"] for f in pinfo["frames"]] == [f["n_candidates"] for f in sinfo["frames"]]
