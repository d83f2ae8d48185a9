"""The independent reference simulator: layout, determinism, subjects, ground truth, mirror,
independence from the fitter's model, CLI errors."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy import ndimage

from ahs.cli import main
from ahs.errors import InputError
from ahs.io.outputs import MARKER, read_marker
from ahs.io.ply import read_ply
from ahs.io.sequence import read_sequence
from ahs.sensor import reference_sim as rs
from ahs.imaging.presets import load_preset

# Kinect v1 at half size: 320x240 with the principal point at the image centre, so a
# mirrored hand is exactly the column-flipped image.
SPEC = rs.ReferenceSpec(subject_seed=3, motion_seed=2, frames=3, sensor="kinect_v1", noise="none",
                        image_scale=0.5)


@pytest.fixture(scope="module")
def left(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "left"
    return out, rs.simulate_reference_sequence(out, SPEC, quiet=True)


@pytest.fixture(scope="module")
def right(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "right"
    return out, rs.simulate_reference_sequence(out, rs.ReferenceSpec(**{**SPEC.__dict__, "hand": "right"}),
                                               quiet=True)


def _template():
    from ahs.model.template import load_template

    return load_template("left")


def _clean(out: Path, stem: str, unit_m: float) -> np.ndarray:
    return np.asarray(Image.open(out / "gt" / "clean" / f"{stem}.png"), dtype=np.float64) * unit_m


def test_layout_and_marker(left):
    out, params = left
    intr = json.loads((out / "intrinsics.json").read_text())
    assert intr["handedness"] == "left" and (intr["width"], intr["height"]) == (320, 240)
    assert intr["cx"] == pytest.approx(159.5) and intr["fx"] == pytest.approx(262.5)
    seq = read_sequence(out)
    assert seq.stems == ("000", "008", "016") and seq.has_gt
    for st in seq.stems:
        for p in (f"{st}.png", f"gt/frames/{st}.ply", f"gt/masks/{st}.png", f"gt/clean/{st}.png"):
            assert (out / p).is_file(), p
    assert (out / "gt" / "rest.ply").is_file()
    on_disk = json.loads((out / "gt" / "params.json").read_text())
    assert on_disk["format"] == "ahs-reference-gt" and on_disk["simulator"] == "reference"
    assert on_disk == json.loads(json.dumps(params))
    assert len(on_disk["frames"]) == 3 and len(on_disk["keypoint_layout"]) == 21
    assert all(len(f["keypoints"]) == 21 for f in on_disk["frames"])
    marker = read_marker(out)
    assert marker is not None and marker.kind == "sequence"
    assert "gt/params.json" in marker.files and "000.png" in marker.files
    assert (out / MARKER).is_file()


def test_same_seeds_give_identical_files(left, tmp_path):
    out, _ = left
    again = tmp_path / "again"
    rs.simulate_reference_sequence(again, SPEC, quiet=True)
    files = sorted(p.relative_to(out) for p in out.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file())
    for f in files:
        assert (out / f).read_bytes() == (again / f).read_bytes(), f


def test_unshaped_reference_has_the_template_joints():
    # Same MakeHuman joints, same rest frame: the bone lengths mean the same thing.
    hand, t = rs.load_reference_hand(), _template()
    for b, name in enumerate(t.bone_names):
        r = hand.bone(name)
        assert np.allclose(hand.heads[r], t.heads[b], atol=1e-6)
        assert np.allclose(hand.tails[r], t.tails[b], atol=1e-6)


def test_bone_lengths_vary_per_bone_within_15_percent(left):
    from ahs.model.template import anatomical_name

    _, params = left
    t = _template()
    template_mm = {anatomical_name(n): float(np.linalg.norm(t.tails[b] - t.heads[b]) * 1e3)
                   for b, n in enumerate(t.bone_names)}
    got = params["shape"]["bone_lengths_mm"]
    assert set(got) == set(template_mm)  # exactly the template's bones, anatomical names
    g = params["subject"]["global_scale"]
    assert 0.85 <= g <= 1.15
    ratio = np.array([got[k] / template_mm[k] for k in template_mm]) / g
    assert np.all((ratio > 0.85 - 1e-6) & (ratio < 1.15 + 1e-6))
    assert np.ptp(ratio) > 0.05  # per bone, not one factor
    assert np.allclose(ratio, [params["subject"]["bone_scale"][k] for k in template_mm], atol=1e-6)
    # another subject differs
    hand = rs.load_reference_hand()
    other = rs.bone_lengths_mm(hand, *rs.shape_rest(hand, rs.sample_reference_subject(hand, 4))[1:])
    assert max(abs(other[k] - got[k]) for k in got) > 1.0


def test_fitter_metrics_read_the_bone_lengths(left):
    from ahs.fit.metrics import true_bone_lengths

    out, params = left
    t = _template()
    on_disk = json.loads((out / "gt" / "params.json").read_text())
    lengths, why = true_bone_lengths(on_disk, t.bone_names)
    assert why is None and lengths.shape == (t.n_bones,)
    assert lengths[t.bone_names.index("finger3-1.L")] == pytest.approx(params["shape"]["bone_lengths_mm"]["middle_proximal"])


def test_anatomical_names_are_the_templates():
    from ahs.model.template import anatomical_name

    for n in _template().bone_names:
        assert rs.anatomical_bone_name(n) == anatomical_name(n)


def test_truth_projects_onto_the_rendered_hand(left):
    out, _ = left
    seq = read_sequence(out)
    K = seq.intrinsics
    for st in seq.stems:
        clean = _clean(out, st, K.depth_unit_m)
        mask = np.asarray(Image.open(out / "gt" / "masks" / f"{st}.png")) > 0
        assert mask.sum() > 200
        V = read_ply(out / "gt" / "frames" / f"{st}.ply").vertices
        u = np.rint(K.fx * V[:, 0] / V[:, 2] + K.cx).astype(int)
        v = np.rint(K.fy * V[:, 1] / V[:, 2] + K.cy).astype(int)
        inside = (u >= 0) & (u < K.width) & (v >= 0) & (v < K.height)
        assert inside.all()
        d = clean[v, u]
        visible = np.abs(V[:, 2] - d) < 0.006  # pixel footprint of a sloped facet at 0.8 m
        assert visible.mean() > 0.2  # about half the surface faces away
        # nothing of the truth lies in front of what was rendered: compared with the
        # nearest surface within a pixel (a vertex on a finger's silhouette rounds to a
        # pixel that may see the palm behind it)
        nearest = ndimage.minimum_filter(np.where(clean > 0, clean, np.inf), size=3)[v, u]
        assert np.mean(V[:, 2] < nearest - 0.01) < 0.01
        rows, cols = np.nonzero(mask)
        box_m = np.array([cols.min(), rows.min(), cols.max(), rows.max()])
        box_v = np.array([u.min(), v.min(), u.max(), v.max()])
        lo, hi = np.maximum(box_m[:2], box_v[:2]), np.minimum(box_m[2:], box_v[2:])
        inter = np.prod(np.clip(hi - lo, 0, None))
        area = lambda b: np.prod(b[2:] - b[:2])
        assert inter / (area(box_m) + area(box_v) - inter) > 0.8


def test_forearm_is_in_view_and_hand_at_distance(left):
    out, params = left
    seq = read_sequence(out)
    for i, st in enumerate(seq.stems):
        clean = _clean(out, st, seq.intrinsics.depth_unit_m)
        mask = np.asarray(Image.open(out / "gt" / "masks" / f"{st}.png")) > 0
        z = np.median(clean[mask])
        assert abs(z - params["distance_m"]) < 0.06
        near = (clean > 0) & (np.abs(clean - z) < 0.2)
        assert (near & ~mask).sum() > 0.3 * mask.sum()  # the forearm, not the wall
        wrist = np.array(params["frames"][i]["keypoints"][0])
        assert abs(wrist[2] - params["distance_m"]) < 0.1


def test_motion_turns_from_palm_to_back():
    hand = rs.load_reference_hand()
    _, h, t = rs.shape_rest(hand, rs.sample_reference_subject(hand, 0))
    poses = rs.reference_motion(hand, h, t, 7, 5, 0.5)
    normal = [p.rotation @ np.array([0.0, 0.0, 1.0]) for p in poses]  # the palm's normal, camera frame
    assert normal[0][2] < -0.7 and normal[-1][2] > 0.7  # facing the camera, then facing away
    assert abs(normal[3][2]) < 0.7  # a side view in between
    for p in poses:
        assert np.all(np.abs(np.degrees(p.angles)) <= 100.0 + 1e-9)


def test_right_hand_is_the_mirror_image(left, right):
    (lo, lp), (ro, rp) = left, right
    assert json.loads((ro / "intrinsics.json").read_text())["handedness"] == "right"
    assert rp["shape"]["bone_lengths_mm"] == lp["shape"]["bone_lengths_mm"]
    unit = load_preset("kinect_v1").intrinsics.depth_unit_m
    for st in ("000", "016"):
        a, b = _clean(lo, st, unit), _clean(ro, st, unit)[:, ::-1]
        both = (a > 0) & (b > 0)
        assert np.mean(np.abs(a[both] - b[both]) < 0.002) > 0.98
        ma = np.asarray(Image.open(lo / "gt" / "masks" / f"{st}.png")) > 0
        mb = (np.asarray(Image.open(ro / "gt" / "masks" / f"{st}.png")) > 0)[:, ::-1]
        assert (ma & mb).sum() / (ma | mb).sum() > 0.95
        L, R = read_ply(lo / "gt" / "frames" / f"{st}.ply"), read_ply(ro / "gt" / "frames" / f"{st}.ply")
        assert np.allclose(R.vertices, L.vertices * [-1, 1, 1], atol=1e-6)
        assert np.array_equal(R.faces, L.faces[:, [0, 2, 1]])  # winding fixed: still outward
    rest_l, rest_r = read_ply(lo / "gt" / "rest.ply"), read_ply(ro / "gt" / "rest.ply")
    assert np.allclose(rest_r.vertices, rest_l.vertices * [-1, 1, 1], atol=1e-6)


def test_truth_normals_point_outwards(left):
    # The truth is open at the wrist; the closed reference mesh's volume is positive and
    # the truth is most of it, so its faces must face outwards too.
    hand = rs.load_reference_hand()
    P = hand.vertices[hand.faces]
    vol = np.einsum("ij,ij->i", P[:, 0], np.cross(P[:, 1], P[:, 2])).sum() / 6
    assert vol > 0
    out, _ = left
    rest = read_ply(out / "gt" / "rest.ply")
    c = rest.vertices.mean(axis=0)
    T = rest.vertices[rest.faces] - c
    assert np.einsum("ij,ij->i", T[:, 0], np.cross(T[:, 1], T[:, 2])).sum() > 0


def test_module_does_not_use_the_fitters_model():
    src = Path(rs.__file__).read_text()
    names = set()
    for node in ast.walk(ast.parse(src)):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    forbidden = ("ahs.model", "ahs.fit", "ahs.infer", "ahs.sensor.simulate")
    assert not [n for n in names if n.startswith(forbidden)], names
    code = ("import sys, ahs.sensor.reference_sim as r; r.load_reference_hand(); "
            "print([m for m in sys.modules if m.startswith(('ahs.model', 'ahs.fit', 'ahs.infer'))])")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert res.stdout.strip() == "[]"


def test_qvga_from_image_scale():
    intr = rs.scaled_intrinsics(load_preset("sr300").intrinsics, 0.5)
    assert (intr.width, intr.height) == (320, 240)
    full = load_preset("sr300").intrinsics
    assert intr.fx == pytest.approx(full.fx / 2) and intr.cx == pytest.approx((full.cx + 0.5) / 2 - 0.5)


@pytest.mark.parametrize("fields, needle", [
    ({"hand": "middle"}, "handedness"),
    ({"frames": 0}, "frames"),
    ({"sensor": "webcam"}, "sensor"),
    ({"noise": "loud"}, "noise"),
    ({"background": "sky"}, "background"),
    ({"image_scale": float("nan")}, "image_scale"),
    ({"distance": 0.2}, "distance"),
    ({"subject_seed": -1}, "subject_seed"),
    ({"subject_factors": {"palm_width": 2.0}}, "between 0.5 and 1.5"),
    ({"subject_factors": {"wrist_width": 1.0}}, "unknown subject factor"),
    ({"subject_factors": {"bone_scale.little_toe": 1.0}}, "unknown bone"),
    ({"subject_factors": {"finger_thickness.pinky": 1.0}}, "unknown finger"),
    ({"subject_factors": {"global_scale.x": 1.0}}, "no parts"),
    ({"subject_factors": {"palm_width": True}}, "palm_width"),
])
def test_bad_specs_are_one_line_errors(fields, needle):
    with pytest.raises(InputError) as exc:
        rs.ReferenceSpec(**fields).validate()
    assert needle in str(exc.value) and "\n" not in str(exc.value)


@pytest.mark.parametrize("extra", [
    ["--simulator", "reference", "--hand", "middle"],
    ["--simulator", "reference", "--density", "3"],
    ["--simulator", "reference", "--image-scale", "0"],
    ["--simulator", "reference", "--distance", "9"],
    ["--simulator", "reference", "--frames", "0"],
    ["--simulator", "template", "--image-scale", "0.5"],
    ["--simulator", "template", "--distance", "0.6"],
    ["--simulator", "template", "--subject-factor", "palm_width=1.1"],
    ["--simulator", "reference", "--subject-factor", "palm_width"],
    ["--simulator", "reference", "--subject-factor", "palm_width=wide"],
    ["--simulator", "reference", "--subject-factor", "palm_width=1.6"],
    ["--simulator", "mine"],
])
def test_cli_rejects_bad_options_with_one_line(extra, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:  # argparse's own errors exit
        raise SystemExit(main(["simulate", "--out", str(tmp_path / "seq"), *extra]))
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ahs: error:")
    assert not (tmp_path / "seq").exists()


def test_cli_runs_the_reference_simulator(tmp_path, capsys):
    out = tmp_path / "seq"
    args = ["simulate", "--out", str(out), "--simulator", "reference", "--frames", "2", "--image-scale", "0.25",
            "--hand", "right", "--subject-seed", "7", "--frame-step", "3"]
    assert main(args) == 0
    assert "reference simulator" in capsys.readouterr().out
    seq = read_sequence(out)
    assert seq.stems == ("000", "003") and seq.intrinsics.width == 160 and seq.intrinsics.handedness == "right"
    assert main(args) == 2  # an earlier sequence: only with --force
    assert main(args + ["--force"]) == 0


def test_fixed_factors_replace_the_draw():
    from ahs.model.template import anatomical_name

    hand, t = rs.load_reference_hand(), _template()
    drawn = rs.sample_reference_subject(hand, 5)
    neutral = rs.fixed_subject(hand, drawn, [("global_scale", 1.0), ("bone_scale", 1.0), ("palm_width", 1.0),
                                             ("finger_thickness", 1.0)])
    V, heads, tails = rs.shape_rest(hand, neutral)
    got = rs.bone_lengths_mm(hand, heads, tails)
    template_mm = {anatomical_name(n): float(np.linalg.norm(t.tails[b] - t.heads[b]) * 1e3)
                   for b, n in enumerate(t.bone_names)}
    assert got == pytest.approx(template_mm, abs=1e-4)  # the template's proportions and size (joints to 1e-6 m)
    np.testing.assert_allclose(V, hand.vertices, atol=1e-12)
    # One bone, in order after the others: only that bone's length moves, by its factor.
    one = rs.fixed_subject(hand, neutral, [("bone_scale.little_proximal", 0.9), ("finger_thickness.little", 0.85)])
    got1 = rs.bone_lengths_mm(hand, *rs.shape_rest(hand, one)[1:])
    assert got1["little_proximal"] == pytest.approx(0.9 * got["little_proximal"], rel=1e-9)
    assert {k: v for k, v in got1.items() if k != "little_proximal"} == pytest.approx(
        {k: v for k, v in template_mm.items() if k != "little_proximal"}, abs=1e-4)
    assert one.finger_thickness.tolist() == [1.0, 1.0, 1.0, 1.0, 0.85]
    # The factors not named keep the draw.
    w_only = rs.fixed_subject(hand, drawn, [("palm_width", 1.15)])
    assert w_only.palm_width == 1.15 and w_only.global_scale == drawn.global_scale
    np.testing.assert_array_equal(w_only.bone_scale, drawn.bone_scale)


def test_cli_records_the_fixed_factors(tmp_path, capsys):
    out = tmp_path / "seq"
    assert main(["simulate", "--out", str(out), "--simulator", "reference", "--frames", "1", "--image-scale",
                 "0.25", "--subject-seed", "7", "--subject-factor", "palm_width=1.15",
                 "--subject-factor", "bone_scale=1"]) == 0
    sub = json.loads((out / "gt" / "params.json").read_text())["subject"]
    assert sub["palm_width"] == 1.15 and sub["fixed_factors"] == {"palm_width": 1.15, "bone_scale": 1.0}
    assert set(sub["bone_scale"].values()) == {1.0}
