"""prepare_data on simulated sequences: counts, geometry (checked against gt/ here, in
the test only), normals, even subsampling, skipped frames, handedness."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest
from PIL import Image
from scipy.spatial import cKDTree

from ahs.errors import InputError
from ahs.fit.data import prepare_data, voxel_subsample
from ahs.fit.metrics import point_surface_distance
from ahs.io.ply import read_ply
from ahs.io.sequence import read_sequence, write_sequence
from ahs.sensor.simulate import SimulationSpec, simulate_sequence


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    out = tmp_path_factory.mktemp("data") / "seq"
    simulate_sequence(out, SimulationSpec(subject_seed=11, motion_seed=5, frames=3, frame_step=1), quiet=True)
    return out


@pytest.fixture(scope="module")
def data(seq):
    return prepare_data(seq, n_points=800, seed=0)


def test_counts_and_types(seq, data):
    assert data.n_frames == 3 and data.stems == ("000", "001", "002")
    assert data.skipped == () and data.handedness == "left" and data.source == str(seq)
    s = read_sequence(seq)
    for i, fr in enumerate(data.frames):
        assert fr.points.shape == (800, 3) and fr.normals.shape == (800, 3)
        assert len(fr.all_points) > 3000  # every hand pixel with depth
        assert fr.mask.shape == (480, 640) and fr.mask.dtype == bool
        assert np.array_equal(fr.depth, s.depth(i))
        from ahs.fit.data import flying_pixels

        valid = fr.mask & (fr.depth > 0)
        assert fr.all_points.shape[0] == int((valid & ~flying_pixels(fr.depth, valid)).sum())
        # The subsample is a subset of all points, without repeats.
        tree = cKDTree(fr.all_points)
        d, idx = tree.query(fr.points)
        assert d.max() == 0.0 and len(np.unique(idx)) == 800


def test_points_lie_on_the_true_surface(seq, data):
    # Evaluation-only use of gt/: the points are the hand, within sensor noise.
    for fr in data.frames:
        true = read_ply(seq / "gt" / "frames" / f"{fr.stem}.ply")
        d = point_surface_distance(fr.points, (true.vertices, true.faces)) * 1e3
        assert np.median(d) < 1.5, np.median(d)
        assert np.mean(d < 5.0) > 0.95
        da = point_surface_distance(fr.all_points, (true.vertices, true.faces)) * 1e3
        assert np.mean(da < 5.0) > 0.9


def test_normals_are_unit_and_face_the_camera(seq, data):
    for fr in data.frames:
        n = fr.normals
        assert np.all(np.isfinite(n))
        assert np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-9)
        assert np.all(np.einsum("ij,ij->i", n, fr.points) < 0)
        # Agree with the true surface normals (igl) for most points.
        import igl

        true = read_ply(seq / "gt" / "frames" / f"{fr.stem}.ply")
        _, tri, _ = igl.point_mesh_squared_distance(fr.points, true.vertices, true.faces)
        fn = igl.per_face_normals(true.vertices, true.faces, np.array([0.0, 0.0, 1.0]))[tri]
        cos = np.abs(np.einsum("ij,ij->i", fn, n))
        assert np.median(cos) > 0.9


def test_subsample_is_even_seeded_and_deterministic(seq, data):
    fr = data.frames[0]
    again = prepare_data(seq, n_points=800, seed=0)
    assert np.array_equal(again.frames[0].points, fr.points)
    other = prepare_data(seq, n_points=800, seed=1)
    assert not np.array_equal(other.frames[0].points, fr.points)
    # More even than a random subset: the closest pair distances are larger.
    rng = np.random.default_rng(0)
    rand = fr.all_points[rng.choice(len(fr.all_points), 800, replace=False)]
    nn_v = cKDTree(fr.points).query(fr.points, k=2)[0][:, 1]
    nn_r = cKDTree(rand).query(rand, k=2)[0][:, 1]
    assert np.percentile(nn_v, 10) > 1.5 * np.percentile(nn_r, 10)
    assert np.std(nn_v) / np.mean(nn_v) < np.std(nn_r) / np.mean(nn_r)


def test_voxel_subsample_edge_cases():
    rng = np.random.default_rng(3)
    P = rng.normal(size=(50, 3))
    assert np.array_equal(voxel_subsample(P, 80, rng), np.arange(50))
    assert len(voxel_subsample(P, 0, rng)) == 0
    same = np.zeros((30, 3))
    idx = voxel_subsample(same, 10, rng)
    assert len(idx) == 10 and len(np.unique(idx)) == 10
    line = np.c_[np.linspace(0, 1, 1000), np.zeros(1000), np.zeros(1000)]
    idx = voxel_subsample(line, 100, rng)
    assert len(idx) == 100 and len(np.unique(idx)) == 100
    assert np.max(np.diff(np.sort(line[idx, 0]))) < 0.05  # spread over the whole line


def test_degenerate_frame_is_skipped_with_a_warning(seq):
    s = read_sequence(seq)
    masks = np.stack([np.array(Image.open(seq / "gt" / "masks" / f"{st}.png")) > 0 for st in s.stems])
    tiny = np.zeros_like(masks[1])
    ii, jj = np.argwhere(masks[1])[len(np.argwhere(masks[1])) // 2]
    tiny[ii - 4:ii + 4, jj - 4:jj + 4] = masks[1][ii - 4:ii + 4, jj - 4:jj + 4]
    masks[1] = tiny
    with pytest.warns(UserWarning, match="skipped"):
        d = prepare_data(s, n_points=500, masks=masks)
    assert d.stems == ("000", "002")
    assert [st for st, _ in d.skipped] == ["001"] and "degenerate" in d.skipped[0][1]
    assert all(len(f.points) == 500 for f in d.frames)
    with pytest.raises(InputError, match="masks have shape"):
        prepare_data(s, masks=masks[:2])
    with pytest.raises(InputError, match="no usable frame"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        prepare_data(s, masks=np.zeros_like(masks))


def test_missing_handedness_defaults_to_left_with_a_warning(seq, tmp_path):
    s = read_sequence(seq)
    intr = dataclasses.replace(s.intrinsics, handedness=None)
    out = write_sequence(tmp_path / "nohand", intr, s.stems[:1], s.depth_m[:1])
    with pytest.warns(UserWarning, match="no handedness"):
        d = prepare_data(out)
    assert d.handedness == "left" and d.intrinsics.handedness is None and d.n_frames == 1


def test_cropped_normals_equal_the_full_image_ones(seq, data):
    from ahs.fit.data import _normals_at
    from ahs.imaging.camera import normals_from_depth, points_from_depth

    s = read_sequence(seq)
    fr = data.frames[0]
    _, ij = points_from_depth(fr.depth, s.intrinsics, fr.mask & (fr.depth > 0))
    N, V = normals_from_depth(fr.depth, s.intrinsics)
    n, v = _normals_at(fr.depth, s.intrinsics, ij, 80.0)
    assert np.array_equal(v, V[ij[:, 0], ij[:, 1]])
    assert np.array_equal(n[v], N[ij[:, 0], ij[:, 1]][v])


def test_frame_without_a_hand_is_skipped(seq, tmp_path):
    s = read_sequence(seq)
    depth = s.depth_m.astype(np.float64).copy()
    depth[1] = 0.0
    depth[1, 200:205, 200:205] = 0.5  # a speck: far too small to be a hand
    out = write_sequence(tmp_path / "nohand", s.intrinsics, s.stems, depth)
    with pytest.warns(UserWarning, match="no hand"):
        d = prepare_data(out, n_points=300)
    assert d.stems == ("000", "002")
    assert d.skipped[0][0] == "001" and "segmentation" in d.skipped[0][1]


def test_keyframe_gaps_from_numeric_stems():
    from ahs.fit.data import keyframe_gaps

    assert np.array_equal(keyframe_gaps(["030", "050", "070", "110"]), [20, 20, 40])
    assert np.array_equal(keyframe_gaps(["a", "b", "c"]), [1, 1])
    assert np.array_equal(keyframe_gaps(["5", "3"]), [1])  # not increasing: no timing known
    assert keyframe_gaps(["000"]).shape == (0,)
    # A shared prefix before the number is a frame number too; mixed prefixes are not.
    assert np.array_equal(keyframe_gaps(["frame_0030", "frame_0050", "frame_0110"]), [20, 60])
    assert np.array_equal(keyframe_gaps(["depth-7", "depth-9"]), [2])
    assert np.array_equal(keyframe_gaps(["cam1_030", "cam2_050"]), [1])
    assert np.array_equal(keyframe_gaps(["a1", "a1b"]), [1])


def _moved(data, offsets):
    frames = tuple(dataclasses.replace(f, points=f.points + np.asarray(o, float)) for f, o in zip(data.frames, offsets))
    return dataclasses.replace(data, frames=frames)


def test_motion_gaps_cut_the_tie_only_where_the_hand_jumps(data):
    from ahs.fit.data import MAX_STEP_M, keyframe_gaps, motion_gaps
    from ahs.fit.run import motion_warnings

    assert np.array_equal(motion_gaps(data), keyframe_gaps(data.stems))  # a simulated motion: no cut
    assert motion_warnings(data) == []
    # Frame 001 1.5 m behind the others: both of its ties are cut, nothing else.
    far = _moved(data, [(0, 0, 0), (0, 0, 1.5), (0, 0, 0)])
    assert np.array_equal(motion_gaps(far), [np.inf, np.inf])
    lines = motion_warnings(far)
    assert len(lines) == 2 and "001.png" in lines[0] and " 1.5" in lines[0] and "002.png" in lines[1]
    # Just under the limit per video frame stays tied; with numeric stems 20 frames apart
    # the same step is 20 times slower.
    step = _moved(data, [(0, 0, 0), (0.95 * MAX_STEP_M, 0, 0), (0.95 * MAX_STEP_M, 0, 0)])
    assert np.all(np.isfinite(motion_gaps(step)))
    jump = _moved(data, [(0, 0, 0), (3 * MAX_STEP_M, 0, 0), (3 * MAX_STEP_M, 0, 0)])
    assert np.isinf(motion_gaps(jump)[0]) and np.isfinite(motion_gaps(jump)[1])
    sparse = dataclasses.replace(jump, frames=tuple(dataclasses.replace(f, stem=s)
                                                    for f, s in zip(jump.frames, ("000", "020", "040"))))
    assert np.array_equal(motion_gaps(sparse), [20, 20])


def test_poorly_fitted_frames_are_named(data):
    from ahs.fit.run import POOR_FIT_MM, poor_fit_warnings

    def metrics(*e):
        return {"per_frame": {s: {"E_d2m_mm": v} for s, v in zip(data.stems, e)}}

    assert poor_fit_warnings(data, metrics(0.5, 0.6, 0.7)) == []
    lines = poor_fit_warnings(data, metrics(0.5, 12.0, 0.7))
    assert len(lines) == 1 and "001.png" in lines[0] and "12.0 mm" in lines[0] and "0.60 mm" in lines[0]
    # Above the others' median but under the floor: not named.
    assert poor_fit_warnings(data, metrics(0.5, 0.9 * POOR_FIT_MM, 0.5)) == []
    lines = poor_fit_warnings(data, metrics(4.0, 5.0, 4.5))  # every frame: the sequence is named once
    assert len(lines) == 1 and lines[0].startswith(data.source) and "4.5 mm" in lines[0] and "depth_unit_mm" in lines[0]
    assert poor_fit_warnings(data, metrics(0.5, float("nan"), None)) == []
    wide = {"per_frame": {s: {"E_d2m_mm": 0.5, "E_m2d_px": v} for s, v in zip(data.stems, (12.0, 14.0, 3.0))}}
    lines = poor_fit_warnings(data, wide)
    assert len(lines) == 1 and "12.0 px" in lines[0] and "fx, fy" in lines[0]
    one = dataclasses.replace(data, frames=data.frames[:1])
    lines = poor_fit_warnings(one, {"per_frame": {"000": {"E_d2m_mm": 5.5}}})
    assert len(lines) == 1 and "5.5 mm" in lines[0] and "000.png" not in lines[0]  # the sequence's line only


def test_flying_pixels_are_flagged_and_the_surface_is_kept(rng):
    from ahs.fit.data import flying_pixels

    z = np.zeros((60, 80))
    mask = np.zeros_like(z, dtype=bool)
    mask[10:50, 20:60] = True
    yy, xx = np.mgrid[0:60, 0:80]
    z[mask] = 0.5 + 0.001 * xx[mask] + 0.0005 * rng.standard_normal(mask.sum())  # a tilted, noisy plane
    fly = [(10, 30), (49, 59), (25, 40)]
    for i, j in fly:
        z[i, j] = 0.9  # mixed with a wall 40 cm behind
    out = flying_pixels(z, mask)
    assert all(out[i, j] for i, j in fly)
    assert out.sum() == len(fly)  # the slope (1 mm per pixel) and the noise are kept
    assert not flying_pixels(z, np.zeros_like(mask)).any()


def test_frame_without_depth_is_listed_as_skipped(seq, tmp_path):
    # The reader leaves out a frame without measurements (with a warning); the data
    # lists it with the others it skipped, so the fit's result.json names it.
    s = read_sequence(seq)
    depth = s.depth_m.astype(np.float64).copy()
    depth[1] = 0.0
    out = write_sequence(tmp_path / "empty1", s.intrinsics, s.stems, depth)
    with pytest.warns(UserWarning, match=r"001\.png: skipped, no depth measurement"):
        d = prepare_data(out, n_points=300)
    assert d.stems == ("000", "002")
    assert d.skipped == (("001", "no depth measurement (all pixels are 0)"),)


def test_max_normal_angle_leaves_out_grazing_points(seq, data):
    """Points where the depth slopes faster (along either image axis) than a surface
    inclined at the limit to the ray would make it are not fitted: every kept normal
    is within the angle that two such slopes give, 1 / sqrt(1 + 2 tan^2), and the
    default limit keeps steeper ones."""
    tight = prepare_data(seq, n_points=800, seed=0, max_normal_angle_deg=60.0)
    bound = 1.0 / np.sqrt(1.0 + 2.0 * np.tan(np.radians(60.0)) ** 2)
    for fr, ft in zip(data.frames, tight.frames):
        d = ft.points / np.linalg.norm(ft.points, axis=1, keepdims=True)  # the rays
        cos = np.abs(np.einsum("ij,ij->i", ft.normals, d))
        assert cos.min() >= bound - 0.02  # (the rays are not quite the optical axis)
        cos_all = np.abs(np.einsum("ij,ij->i", fr.normals, fr.points / np.linalg.norm(fr.points, axis=1)[:, None]))
        assert cos_all.min() < bound - 0.05 and np.median(cos) > np.median(cos_all)
    from ahs.fit.run import DataConfig

    with pytest.raises(ValueError, match="max_normal_angle_deg"):
        DataConfig(max_normal_angle_deg=95.0)
