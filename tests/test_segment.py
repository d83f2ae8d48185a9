"""Hand segmentation on rendered scenes (hand proxy + forearm + wall), on simulated
sequences of the real hand model (against their true hand masks) and on real frames."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy import ndimage

from ahs.errors import InputError
from ahs.io.sequence import read_sequence, write_sequence
from ahs.segment import SegmentParams, save_masks, segment_frame, segment_sequence
from ahs.imaging.noise import add_noise, noise_preset
from ahs.imaging.presets import box_mesh, forearm_mesh, load_preset, wall_mesh
from ahs.imaging.render import DepthRenderer
from ahs.sensor.simulate import SimulationSpec, simulate_sequence

pytest.importorskip("mitsuba")

INTR = load_preset("sr300").intrinsics
REAL = Path(os.environ.get("AHS_REAL_DATA",
                           Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "real"))


def rot_z(phi: float) -> np.ndarray:
    c, s = math.cos(phi), math.sin(phi)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def hand_proxy(center, phi_deg: float, tilt_deg: float = 0.0):
    """Boxes for palm, wrist, four fingers and thumb; fingers point along local +y rotated
    by phi in the image plane, then tilted about the local x axis.  Returns (V, F, wrist,
    dir).  The wrist box (1.5 cm long, a little thicker than the forearm so that it shows)
    is part of the hand, as in the project's hand model, which ends at the wrist joint
    about 1.5 cm proximal of the heel of the palm: that is where the segmentation cuts."""
    t = math.radians(tilt_deg)
    R = rot_z(math.radians(phi_deg)) @ np.array(
        [[1, 0, 0], [0, math.cos(t), -math.sin(t)], [0, math.sin(t), math.cos(t)]])
    c = np.asarray(center, float)
    parts = [((0.0, 0.0, 0.0), (0.085, 0.095, 0.025), 0.0),  # palm, local coordinates
             ((0.0, -0.055, 0.0), (0.060, 0.015, 0.042), 0.0)]  # wrist
    for x, length, ang in ((-0.032, 0.065, 10), (-0.011, 0.078, 3), (0.011, 0.074, -3),
                           (0.032, 0.060, -10)):
        a = math.radians(ang)
        base = np.array([x, 0.0475, 0.0])
        mid = base + 0.5 * length * np.array([-math.sin(a), math.cos(a), 0])
        parts.append((tuple(mid), (0.017, length, 0.017), ang))
    a = math.radians(50)
    thumb = np.array([-0.042, -0.02, 0.0]) + 0.03 * np.array([-math.sin(a), math.cos(a), 0])
    parts.append((tuple(thumb), (0.022, 0.06, 0.02), 50))
    Vs, Fs, off = [], [], 0
    for mid, size, ang in parts:
        V, F = box_mesh((0, 0, 0), size, rotation=rot_z(math.radians(ang)))
        V = (V + np.asarray(mid)) @ R.T + c
        Vs.append(V)
        Fs.append(F + off)
        off += len(V)
    wrist = c + R @ np.array([0.0, -0.0625, 0.0])
    return np.concatenate(Vs), np.concatenate(Fs), wrist, R @ np.array([0.0, -1.0, 0.0])


def render_scene(phi_deg: float, z: float = 0.5, tilt_deg: float = 0.0, extra=()):
    V, F, wrist, down = hand_proxy([0.0, -0.02, z], phi_deg, tilt_deg)
    # The arm goes down and away from the camera, long enough to leave the image or the
    # depth band like a real arm; it starts 1 cm inside the wrist box (no gap).
    arm_dir = down + np.array([0.0, 0.0, 0.45])
    r = DepthRenderer(INTR)
    r.add_mesh("hand", V, F)
    r.add_mesh("forearm", *forearm_mesh(wrist - 0.01 * down, arm_dir, length_m=0.45))
    r.add_mesh("wall", *wall_mesh(1.1, tilt_deg=(10.0, 5.0)))
    for i, (v, f) in enumerate(extra):
        r.add_mesh(f"extra{i}", v, f)
    return r.render()


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


@pytest.mark.parametrize("phi,tilt", [(0.0, 0.0), (55.0, 20.0), (140.0, -25.0), (-100.0, 0.0)])
def test_synthetic_hand_with_forearm_and_wall(phi, tilt):
    out = render_scene(phi, tilt_deg=tilt)
    truth = out.mask_of("hand")
    assert out.mask_of("forearm").sum() > 2000  # the forearm is really in view
    mask, info = segment_frame(out.depth, INTR, name="synthetic")
    assert iou(mask, truth) >= 0.9, (iou(mask, truth), info)
    assert info.wrist_cut
    # With SR300 noise (edges, dropouts, axial noise) the result holds.
    noisy = add_noise(out.depth, INTR, noise_preset("sr300"), 11, out.normal)
    mask_n, _ = segment_frame(noisy, INTR, name="synthetic noisy")
    assert iou(mask_n, truth & (noisy > 0)) >= 0.9


# (sensor, background, hand, seed): the arm leaves the image (SR300 at 0.5 m), rests on
# a table (Kinect v2 at 0.8 m, flying pixels), ends in free space in front of a wall
# (Kinect v1 at 0.8 m: the fingertip end is told by its shape).
SIM_CASES = [("sr300", "wall", "left", 1), ("kinect_v2", "table", "right", 1),
             ("kinect_v1", "wall", "right", 1)]


@pytest.fixture(scope="module", params=SIM_CASES, ids=lambda c: f"{c[0]}-{c[1]}")
def simulated(request, tmp_path_factory):
    sensor, background, hand, seed = request.param
    out = tmp_path_factory.mktemp(f"{sensor}_{background}") / "seq"
    simulate_sequence(out, SimulationSpec(subject_seed=seed, motion_seed=seed, frames=4,
                                          sensor=sensor, background=background, hand=hand),
                      quiet=True)
    return out


def test_simulated_hand_matches_the_true_mask(simulated):
    """The real hand model rolled, tilted, flexed and spread, with a forearm stub."""
    seq = read_sequence(simulated)
    masks, infos = segment_sequence(seq, return_info=True)
    for i, stem in enumerate(seq.stems):
        # The true mask: pixels where the hand is the first surface and depth was measured.
        truth = (np.array(Image.open(simulated / "gt" / "masks" / f"{stem}.png")) > 0) & \
            (seq.depth(i) > 0)
        assert iou(masks[i], truth) >= 0.9, (stem, iou(masks[i], truth), infos[i])
        assert infos[i].wrist_cut, stem
        lab, _ = ndimage.label(masks[i], structure=np.ones((3, 3)))
        sizes = np.bincount(lab.ravel())[1:]
        assert sizes.max() >= 0.99 * sizes.sum(), stem  # one hand (and single-pixel specks)


def test_no_hand_names_the_file(tmp_path):
    r = DepthRenderer(INTR)
    r.add_mesh("wall", *wall_mesh(0.9))
    depth = np.stack([r.render().depth] * 2)
    seq_path = write_sequence(tmp_path / "walls", INTR, ["1", "2"], depth)
    with pytest.raises(InputError, match="no hand found in any frame") as exc:
        segment_sequence(read_sequence(seq_path))
    assert exc.value.path == seq_path and "1.png: " in str(exc.value)
    # Only one frame without a hand: that frame is named.
    out = render_scene(0.0)
    seq_path = write_sequence(tmp_path / "one", INTR, ["1", "2"], np.stack([out.depth, depth[1]]))
    with pytest.raises(InputError, match="no hand found") as exc:
        segment_sequence(read_sequence(seq_path))
    assert exc.value.path == seq_path / "2.png"


def test_sidecar_overrides_and_saved_masks(tmp_path):
    # A second hand (no forearm) farther away on the right: the default picks the nearer.
    V2, F2, _, _ = hand_proxy([0.17, 0.0, 0.75], 20.0)
    out = render_scene(0.0, z=0.5, extra=[(V2, F2)])
    near_truth, far_truth = out.mask_of("hand"), out.mask_of("extra0")
    stems = ["a1", "a2"]
    path = write_sequence(tmp_path / "two", INTR, stems, np.stack([out.depth] * 2))
    seq = read_sequence(path)
    masks = segment_sequence(seq)
    assert all(iou(m, near_truth) > 0.9 for m in masks)
    # A box around the far hand for one frame only.
    ys, xs = np.nonzero(far_truth)
    box = [int(xs.min()) - 10, int(ys.min()) - 10, int(xs.max()) + 10, int(ys.max()) + 10]
    (path / "segment.json").write_text(json.dumps({"frames": {"a2": {"box": box}}}))
    masks = segment_sequence(read_sequence(path))
    assert iou(masks[0], near_truth) > 0.9 and iou(masks[1], far_truth) > 0.9
    # A depth range applied to all frames does the same.
    (path / "segment.json").write_text(json.dumps({"depth_range_m": [0.65, 0.9]}))
    masks = segment_sequence(read_sequence(path))
    assert all(iou(m, far_truth) > 0.9 for m in masks)
    saved = save_masks(seq, masks, tmp_path / "masks")
    assert len(saved) == 2 and all(p.is_file() for p in saved)
    back = np.array(Image.open(tmp_path / "masks" / "a1_mask.png")) > 127
    np.testing.assert_array_equal(back, masks[0])


@pytest.mark.parametrize("content,match", [
    ("{not json", "not valid JSON"),
    ('{"band": 0.1}', "unknown key"),
    ('{"box": [1, 2, 3]}', "box: expected a list of 4 values"),
    ('{"depth_range_m": [0.9, 0.1]}', "depth_range_m"),
    ('{"frames": {"zz": {"band_m": 0.1}}}', "not in the sequence"),
    ('{"cut_wrist": "yes"}', "true or false"),
])
def test_malformed_sidecar_names_the_file(tmp_path, content, match):
    out = render_scene(0.0)
    path = write_sequence(tmp_path / "s", INTR, ["1"], out.depth[None])
    (path / "segment.json").write_text(content)
    with pytest.raises(InputError, match=match) as exc:
        segment_sequence(read_sequence(path))
    assert str(path / "segment.json") in str(exc.value)


def test_params_validation():
    with pytest.raises(ValueError):
        SegmentParams(min_area_m2=0.1, max_area_m2=0.01)
    with pytest.raises(ValueError):
        SegmentParams(wrist_search_m=(0.2, 0.1))


@pytest.mark.skipif(not (REAL / "sr305_subject0_open_palm").is_dir(), reason="no real data")
def test_real_frames_give_one_hand_sized_region(tmp_path):
    seq = read_sequence(REAL / "sr305_subject0_open_palm")
    masks, infos = segment_sequence(seq, return_info=True)
    # AHS_REAL_MASKS names a folder to keep the masks in for inspection (an earlier mask
    # folder there is replaced; anything else is refused, as with ahs segment --force).
    out = Path(os.environ["AHS_REAL_MASKS"]) if os.environ.get("AHS_REAL_MASKS") else tmp_path / "real_masks"
    save_masks(seq, masks, out, force=True)
    for stem, m, info in zip(seq.stems, masks, infos):
        _, n = ndimage.label(m)
        assert n == 1, stem
        # An open adult hand seen from the front: 100-250 cm^2 of surface, <= 25 cm long.
        assert 0.010 <= info.area_m2 <= 0.025, (stem, info)
        assert info.length_m <= 0.25, (stem, info)
        assert info.wrist_cut, stem  # the forearm is in view in every frame
        z = seq.depth(int(seq.stems.index(stem)))[m]
        assert np.percentile(z, 95) - np.percentile(z, 5) < 0.12  # the hand, not hand + body
