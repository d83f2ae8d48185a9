"""Simulated sequences: determinism, round trip, an independent render of gt/, subjects."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image
from scipy import ndimage

from ahs.io.ply import read_ply
from ahs.io.sequence import read_sequence
from ahs.model.hand import load_hand
from ahs.imaging.camera import ray_directions
from ahs.imaging.presets import load_preset, mitsuba_sensor_dict
from ahs.sensor.simulate import SimulationSpec, simulate_sequence
from ahs.model.subjects import calibration_motion, sample_subject, template_hand_length


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "seq"
    params = simulate_sequence(out, SimulationSpec(subject_seed=11, motion_seed=5, frames=4, frame_step=1),
                               quiet=True)
    return out, params


def test_sequence_reads_back_with_ground_truth(seq):
    out, params = seq
    s = read_sequence(out)
    assert s.stems == ("000", "001", "002", "003")
    assert s.has_gt and s.intrinsics.handedness == "left"
    assert s.intrinsics.width == 640 and s.intrinsics.depth_unit_mm == 0.125
    for st in s.stems:
        assert (out / "gt" / "frames" / f"{st}.ply").is_file()
    assert (out / "gt" / "rest.ply").is_file()
    on_disk = json.loads((out / "gt" / "params.json").read_text())
    assert on_disk["subject_seed"] == 11 and len(on_disk["frames"]) == 4
    assert np.allclose(on_disk["frames"][2]["theta"], params["frames"][2]["theta"])
    # Every frame sees a hand of plausible size (SR300 at 0.5 m: thousands of pixels).
    for i, st in enumerate(s.stems):
        m = np.array(Image.open(out / "gt" / "masks" / f"{st}.png")) > 0
        assert 3000 < m.sum() < 60000
        z = s.depth(i)[m & (s.depth(i) > 0)]
        assert 0.35 < np.median(z) < 0.7


def test_noisy_depth_is_close_to_clean_depth_on_the_hand(seq):
    out, _ = seq
    s = read_sequence(out)
    unit = s.intrinsics.depth_unit_m
    m = np.array(Image.open(out / "gt" / "masks" / "001.png")) > 0
    m = ndimage.binary_erosion(m, iterations=3)
    clean = np.array(Image.open(out / "gt" / "clean" / "001.png")).astype(np.float64) * unit
    noisy = s.depth(1)
    ok = m & (noisy > 0)
    diff = noisy[ok] - clean[ok]
    assert ok.mean() > 0.8 * m.mean()  # few dropouts inside the hand
    ad = np.abs(diff)
    # SR300 noise: 0.5 mm axial sd at 0.5 m, plus lateral jitter where fingers cross the palm.
    assert 5e-5 < np.median(ad) < 1e-3
    assert np.quantile(ad, 0.99) < 5e-3
    assert abs(np.median(diff)) < 5e-4


def test_simulation_is_deterministic_for_its_seeds(tmp_path, seq):
    out, params = seq
    again = simulate_sequence(tmp_path / "again", SimulationSpec(subject_seed=11, motion_seed=5, frames=4, frame_step=1),
                              quiet=True)
    assert again == params
    for st in ("000", "003"):
        assert (tmp_path / "again" / f"{st}.png").read_bytes() == (out / f"{st}.png").read_bytes()
    other = simulate_sequence(tmp_path / "other", SimulationSpec(subject_seed=12, motion_seed=5, frames=1),
                              quiet=True)
    assert other["shape"] != params["shape"]


def test_independent_mitsuba_render_of_gt_frames_matches_clean_depth(seq):
    """Mitsuba's own PLY loader + aov depth integrator on gt/frames/*.ply = gt/clean."""
    import mitsuba as mi

    out, _ = seq
    s = read_sequence(out)
    intr = s.intrinsics
    near = 1e-3
    d = ray_directions(intr)
    dz = 1.0 / np.linalg.norm(d, axis=-1)
    for st in ("000", "002"):
        scene = mi.load_dict({
            "type": "scene",
            "sensor": mitsuba_sensor_dict(intr, near_clip=near, far_clip=10.0),
            "integrator": {"type": "aov", "aovs": "dd.y:depth"},
            "hand": {"type": "ply", "filename": str(out / "gt" / "frames" / f"{st}.ply")},
        })
        t = np.array(mi.render(scene))[..., -1].astype(np.float64)
        z = np.where(t > 0, near + t * dz, 0.0)
        mask = np.array(Image.open(out / "gt" / "masks" / f"{st}.png")) > 0
        inner = ndimage.binary_erosion(mask, iterations=2)
        clean = np.array(Image.open(out / "gt" / "clean" / f"{st}.png")).astype(np.float64) * intr.depth_unit_m
        assert inner.sum() > 2000
        err = np.abs(z[inner] - clean[inner])
        # Quantisation to 0.125 mm bounds the error by half a unit (+ float32 ray casting).
        assert err.max() < 0.5 * intr.depth_unit_m + 5e-6, err.max()
        # The rendered hand silhouette is the true mask (the hand is in front of everything).
        hand_hit = (z > 0) & (clean > 0)
        assert (hand_hit[inner]).all()


def test_gt_rest_surface_is_the_shaped_model(seq):
    out, params = seq
    rest = read_ply(out / "gt" / "rest.ply")
    hand = load_hand("left")
    length = np.linalg.norm(np.array(params["rest_tails"])[params["bone_names"].index("finger3-3.L")]
                            - np.array(params["rest_heads"])[0])
    assert abs(length * 1e3 - params["subject"]["hand_length_mm"]) < 0.5 * params["subject"]["hand_length_mm"] * 0.1
    ext = rest.vertices.max(0) - rest.vertices.min(0)
    assert 0.14 < ext[1] < 0.24
    assert len(rest.faces) == 9 * len(hand.template.faces)


def test_subject_distribution_matches_its_documented_moments():
    hand = load_hand("left")
    L0 = template_hand_length(hand)
    draws = [sample_subject(hand, s) for s in range(400)]
    lengths = np.array([d["hand_length_mm"] for _, d in draws])
    male = np.array([d["sex"] == "male" for _, d in draws])
    assert 0.4 < male.mean() < 0.6
    assert abs(lengths[male].mean() - 189) < 2.5 and abs(lengths[~male].mean() - 174) < 2.5
    assert 7 < lengths[male].std() < 13
    scales = np.array([p.scale for p, _ in draws])
    assert np.allclose(scales * L0 * 1e3, lengths)
    bones = np.stack([p.bone for p, _ in draws])
    assert abs(bones.mean() - 1) < 0.01 and 0.025 < bones.std() < 0.06
    assert np.all(bones > 0.8) and np.all(bones < 1.2)  # truncated at 3 sd
    assert np.all([0.8 < p.palm_width < 1.2 for p, _ in draws])


def test_calibration_motion_stays_in_limits_and_turns_the_hand():
    hand = load_hand("right")
    poses = calibration_motion(hand, 15, seed=3, distance=0.5)
    loc = poses[:, 6:].reshape(15, -1, 3)
    assert np.all(loc >= hand.limits.lower - 1e-12) and np.all(loc <= hand.limits.upper + 1e-12)
    from scipy.spatial.transform import Rotation

    R = Rotation.from_rotvec(poses[:, :3])
    angles = (R[0].inv() * R).magnitude()
    assert angles.max() > np.radians(30)  # the hand turns in front of the camera
    assert np.ptp(loc[:, :, 0]) > 0.3  # fingers flex


def test_cli_simulate_and_bad_options(tmp_path):
    out = tmp_path / "s"
    p = subprocess.run([sys.executable, "-m", "ahs.cli", "simulate", "--out", str(out), "--frames", "2",
                        "--hand", "right", "--sensor", "kinect_v2", "--background", "none", "--no-forearm"],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    s = read_sequence(out)
    assert s.intrinsics.width == 512 and s.intrinsics.handedness == "right" and len(s.stems) == 2
    for args, needle in [(["--hand", "both"], "--hand"), (["--sensor", "kinect9"], "sensor"),
                         (["--noise", "loud"], "noise"), (["--frames", "0"], "frames"),
                         (["--background", "sea"], "background")]:
        q = subprocess.run([sys.executable, "-m", "ahs.cli", "simulate", "--out", str(tmp_path / "bad"), *args],
                           capture_output=True, text=True)
        assert q.returncode == 2 and needle in q.stderr and len(q.stderr.strip().splitlines()) == 1, q.stderr
        assert not (tmp_path / "bad").exists()


def test_stems_are_video_frame_numbers_of_the_keyframes(tmp_path):
    from ahs.fit.data import keyframe_gaps

    simulate_sequence(tmp_path / "k", SimulationSpec(frames=3, background="none", forearm=False), quiet=True)
    s = read_sequence(tmp_path / "k")
    assert s.stems == ("000", "008", "016")
    assert np.array_equal(keyframe_gaps(s.stems), [8, 8])
