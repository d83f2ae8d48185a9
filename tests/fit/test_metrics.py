"""Fit-quality metrics on cases with known answers."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ahs.errors import InputError
from ahs.fit import metrics as M
from ahs.fit.types import FitData, FrameData
from ahs.io.ply import write_ply
from ahs.imaging.camera import Intrinsics, project


def _sphere(radius: float, centre, level: int = 4):
    import igl

    # Icosphere by subdividing an octahedron and projecting to the sphere.
    V = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    F = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4],
                  [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]], np.int64)
    V, F = igl.loop(V, F, level)
    V = V / np.linalg.norm(V, axis=1, keepdims=True)
    return V * radius + np.asarray(centre, float), F


def _plane(z: float, half: float = 0.2, n: int = 10):
    xs = np.linspace(-half, half, n + 1)
    X, Y = np.meshgrid(xs, xs)
    V = np.c_[X.ravel(), Y.ravel(), np.full(X.size, z)]
    idx = np.arange(V.shape[0]).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    F = np.r_[np.c_[a, b, d], np.c_[a, d, c]]
    return V, F


INTR = Intrinsics(width=160, height=120, fx=150.0, fy=150.0, cx=79.5, cy=59.5, depth_unit_mm=1.0,
                  handedness="left")


def _data(points_per_frame, masks=None) -> FitData:
    frames = []
    for i, P in enumerate(points_per_frame):
        m = np.zeros((INTR.height, INTR.width), bool) if masks is None else masks[i]
        frames.append(FrameData(f"{i:03d}", P[:10], np.tile([0, 0, -1.0], (min(10, len(P)), 1)),
                                P, m, np.zeros(m.shape)))
    return FitData(INTR, "left", tuple(frames))


def test_e_d2m_zero_on_the_surface_and_known_offsets():
    rng = np.random.default_rng(0)
    # Plane z = 0.5: points on it, then the plane shifted by 7 mm.
    P = np.c_[rng.uniform(-0.1, 0.1, (500, 2)), np.full(500, 0.5)]
    plane = _plane(0.5)
    mean, per = M.e_d2m([plane], _data([P]))
    assert mean < 1e-9 and len(per) == 1
    mean, per = M.e_d2m([_plane(0.507)], _data([P]))
    assert mean == pytest.approx(7.0, abs=1e-9)
    # Sphere r = 5 cm: points on it (vertices: exact), then points 3 mm outside and the
    # mean over two frames.
    V, F = _sphere(0.05, [0, 0, 0.6])
    d = rng.normal(size=(400, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    on = V[rng.choice(len(V), 400, replace=False)]
    out = d * 0.053 + [0, 0, 0.6]
    mean, per = M.e_d2m([(V, F), (V, F)], _data([on, out]))
    assert per[0] < 1e-9
    # The tessellated sphere lies inside the true one by at most the chord sag.
    sag = 0.05 * (1 - np.cos(np.radians(360 / 4 / 2 ** 4 / 2))) * 1e3 * 2
    assert 3.0 <= per[1] <= 3.0 + sag
    assert mean == pytest.approx(0.5 * (per[0] + per[1]))
    with pytest.raises(ValueError):
        M.e_d2m([(V, F)], _data([on, out]))


def test_silhouette_distance_known_values():
    mask = np.zeros((40, 40), bool)
    mask[10:30, 10:30] = True
    r = np.zeros_like(mask)
    r[12:28, 12:28] = True  # inside: nothing outside
    assert M.silhouette_distance(r, mask) == (0.0, 0)
    r[20, 30:35] = True  # 1..5 px to the right of the square
    mean, n = M.silhouette_distance(r, mask)
    assert n == 5 and mean == pytest.approx(3.0)
    r2 = np.zeros_like(mask)
    r2[5, 5] = True  # diagonal: distance to (10, 10) is 5 sqrt(2)
    assert M.silhouette_distance(r2, mask)[0] == pytest.approx(5 * np.sqrt(2))
    assert M.silhouette_distance(r2, np.zeros_like(mask))[0] == np.inf


def test_e_m2d_renders_the_model_against_the_silhouette():
    # A fronto-parallel square at z = 0.5 covering pixels whose centres lie in it;
    # the observed silhouette is the same square shrunk by 3 px on the right.
    half = 0.05
    V = np.array([[-half, -half, 0.5], [half, -half, 0.5], [half, half, 0.5], [-half, half, 0.5]])
    F = np.array([[0, 1, 2], [0, 2, 3]])
    uv = project(V, INTR)
    u0, v0 = uv[:, 0].min(), uv[:, 1].min()
    u1, v1 = uv[:, 0].max(), uv[:, 1].max()
    cols = np.arange(INTR.width)
    rows = np.arange(INTR.height)
    inside_c = (cols > u0) & (cols < u1)
    inside_r = (rows > v0) & (rows < v1)
    full = inside_r[:, None] & inside_c[None, :]
    c_in = np.flatnonzero(inside_c)
    shrunk = full.copy()
    shrunk[:, c_in[-3:]] = False
    same, per_same = M.e_m2d([(V, F)], _data([V], [full]))
    assert same == 0.0 and per_same == [0.0]
    mean, per = M.e_m2d([(V, F), (V, F)], _data([V, V], [shrunk, full]))
    assert per[0] == pytest.approx(2.0)  # columns 1, 2, 3 px outside
    assert per[1] == 0.0 and mean == pytest.approx(1.0)
    # The share of the model's pixels outside: 3 of its columns.
    _, _, share = M.silhouette_overflow([(V, F), (V, F)], _data([V, V], [shrunk, full]))
    assert share[1] == 0.0 and share[0] == pytest.approx(3 / len(c_in))


def test_the_true_hands_outside_share_is_the_floor_of_the_measure(tmp_path):
    # The true surface of each frame is the square; the observed masks are the square
    # itself and the square less 3 columns (a wrist cut or edge drop-out): the truth's
    # share is then 0 and 3 columns, and the median over the frames is their mean.
    from ahs.fit.result import true_outside_share

    half = 0.05
    V = np.array([[-half, -half, 0.5], [half, -half, 0.5], [half, half, 0.5], [-half, half, 0.5]])
    F = np.array([[0, 1, 2], [0, 2, 3]])
    uv = project(V, INTR)
    cols, rows = np.arange(INTR.width), np.arange(INTR.height)
    in_c = (cols > uv[:, 0].min()) & (cols < uv[:, 0].max())
    full = ((rows > uv[:, 1].min()) & (rows < uv[:, 1].max()))[:, None] & in_c[None, :]
    shrunk = full.copy()
    shrunk[:, np.flatnonzero(in_c)[-3:]] = False
    seq = tmp_path / "seq"
    for stem in ("000", "001"):
        write_ply(seq / "gt" / "frames" / f"{stem}.ply", V, F)
    data = _data([V, V], [full, shrunk])
    assert true_outside_share(data, seq) == pytest.approx(0.5 * 3 / in_c.sum())
    (seq / "gt" / "frames" / "001.ply").unlink()  # best effort: no number, no error
    assert true_outside_share(data, seq) is None


def _gt_folder(tmp_path, frames, rest, bone_lengths, names=None):
    gt = tmp_path / "seq" / "gt"
    for stem, (V, F) in frames.items():
        write_ply(gt / "frames" / f"{stem}.ply", V, F)
    write_ply(gt / "rest.ply", *rest)
    p = {"bone_lengths_mm": list(bone_lengths)}
    if names:
        p["bone_names"] = names
    (gt / "params.json").write_text(json.dumps(p))
    return tmp_path / "seq"


def test_gt_metrics_zero_for_the_truth_and_a_known_scale(tmp_path):
    V, F = _sphere(0.05, [0, 0, 0], level=4)
    frames = {"000": (V + [0, 0, 0.5], F), "001": (V + [0.02, 0, 0.6], F)}
    lengths = np.array([40.0, 30.0, 20.0])
    heads = np.zeros((3, 3))
    tails = np.c_[np.zeros(3), lengths * 1e-3, np.zeros(3)]
    seq = _gt_folder(tmp_path, frames, (V, F), lengths, ["a", "b", "c"])
    out = M.gt_metrics(list(frames.values()), (heads, tails), seq, list(frames), rest=(V, F),
                       bone_names=["a", "b", "c"])
    s = out["surface"]
    for k in ("fit_to_true", "true_to_fit"):
        assert s[k]["mean_mm"] < 1e-6 and s[k]["p95_mm"] < 1e-6
    assert out["bones"]["mean_abs_mm"] < 1e-9 and out["rest"]["fit_to_true"]["mean_mm"] < 1e-6
    # Scaled by 1.1 about each sphere's centre: the vertices are 5 mm off the truth in
    # both directions (up to the chord sag of the tessellation); bones 10 % longer.
    fitted = [((V * 1.1) + [0, 0, 0.5], F), ((V * 1.1) + [0.02, 0, 0.6], F)]
    out = M.gt_metrics(fitted, (heads, tails * 1.1), seq, list(frames), rest=(V * 1.1 + 0.3, F),
                       bone_names=["a", "b", "c"])
    s = out["surface"]
    assert s["fit_to_true"]["mean_mm"] == pytest.approx(5.0, abs=0.01)
    assert 4.5 < s["true_to_fit"]["mean_mm"] <= 5.0 + 1e-6
    assert s["fit_to_true"]["p95_mm"] == pytest.approx(5.0, abs=0.01)
    assert set(s["per_frame"]) == {"000", "001"}
    assert out["bones"]["mean_abs_mm"] == pytest.approx(3.0) == out["bone_length_mae_mm"]
    assert out["fit_to_true_mean_mm"] == s["fit_to_true"]["mean_mm"]
    assert out["surface_mean_mm"] == pytest.approx(0.5 * (s["fit_to_true"]["mean_mm"] + s["true_to_fit"]["mean_mm"]))
    assert out["bones"]["max_abs_mm"] == pytest.approx(4.0)
    assert out["bones"]["per_bone_mm"] == pytest.approx({"a": 4.0, "b": 3.0, "c": 2.0})
    # The rest surface is compared after rigid alignment: the shift does not count.
    assert out["rest"]["fit_to_true"]["mean_mm"] == pytest.approx(5.0, abs=0.01)
    json.dumps(out, allow_nan=False)
    with pytest.raises(InputError, match="no ground truth"):
        M.gt_metrics(fitted, None, tmp_path, ["000", "001"])
    # A frame the truth lacks is left out, with a warning, not an error.
    with pytest.warns(UserWarning, match="nope.ply"):
        part = M.gt_metrics(fitted, None, seq, ["000", "nope"])
    assert set(part["surface"]["per_frame"]) == {"000"} and part["surface_frames_missing"] == ["nope"]
    # Bones the truth does not name are skipped with a warning.
    with pytest.warns(UserWarning, match="no length for bone x"):
        part = M.gt_metrics(fitted, (heads, tails), seq, list(frames), bone_names=["a", "b", "x"])
    assert part["bone_length_mae_mm"] is None and "no length" in part["unavailable"]["bone_length_mae_mm"]


def test_rest_alignment_without_shared_topology(tmp_path):
    import igl

    V, F = _sphere(0.05, [0, 0, 0], level=3)
    Vf, Ff = igl.loop(V, F, 1)
    Vf = Vf / np.linalg.norm(Vf, axis=1, keepdims=True) * 0.05
    R = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    seq = _gt_folder(tmp_path, {}, (V, F), [1.0])
    out = M.gt_metrics([], None, seq, [], rest=(Vf @ R.T + [0.01, 0.0, 0.0], Ff))
    assert out["rest"]["fit_to_true"]["mean_mm"] < 0.5


@pytest.mark.parametrize("params, ok", [
    ({"shape": {"bone_lengths_mm": {"finger2-1.L": 40.0, "metacarpal1": 60.0, "thumb_distal": 25.0}}}, True),
    ({"shape": {"bone_lengths_mm": {"index_proximal": 40.0, "index_metacarpal": 60.0, "Thumb_Distal": 25.0}}}, True),
    ({"bone_names": ["finger2-1.L", "metacarpal1.L", "finger1-3.L"], "bone_lengths_mm": [40.0, 60.0, 25.0]}, True),
    ({"shape": {"bone_lengths_mm": {"index_proximal": 40.0}}}, False),
    ({"shape": {"bone_lengths_mm": {"index_proximal": 40.0, "index_metacarpal": -1, "thumb_distal": 25}}}, False),
    ({"shape": {"bone_lengths_mm": [40.0, 60.0, 25.0]}}, False),
    ([1, 2], False),
])
def test_true_bone_lengths_from_any_simulator(params, ok):
    lengths, why = M.true_bone_lengths(params, ["finger2-1.L", "metacarpal1.L", "finger1-3.L"])
    if ok:
        assert why is None and lengths.tolist() == [40.0, 60.0, 25.0]
    else:
        assert lengths is None and why


# -- the personalised model against the truth and the baselines ---------------------------------
def _template_case(tmp_path, true_rest, true_lengths):
    from ahs.fit.result import template_rest_model
    from ahs.model.hand import load_hand

    model = load_hand("left")
    tmpl = template_rest_model(model, level=2)
    names = list(model.template.bone_names)
    seq = _gt_folder(tmp_path, {}, true_rest, true_lengths, names)
    return model, tmpl, names, seq


def _rot(deg, axis):
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.deg2rad(deg) * np.asarray(axis, float) / np.linalg.norm(axis)).as_matrix()


def test_a_known_rigid_motion_of_the_truth_costs_nothing(tmp_path):
    from ahs.fit.result import template_rest_model
    from ahs.model.hand import load_hand

    tmpl = template_rest_model(load_hand("left"), level=2)
    V, F = tmpl.surface
    R = _rot(12.0, [1, 2, 0.5])
    true = (V @ R.T + [0.004, -0.003, 0.002], F)
    model, tmpl, names, seq = _template_case(tmp_path, true, tmpl.lengths_mm)
    out = M.gt_metrics([], (np.zeros((20, 3)), np.zeros((20, 3))), seq, [], rest=tmpl.surface, bone_names=names,
                       frame=tmpl.frame, template=tmpl)
    assert out["rest_mean_mm"] < 1e-3 and out["template_rest_mean_mm"] < 1e-3
    assert out["scaled_template_scale"] == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(np.asarray(out["rest"]["transform"]["R"]), R, atol=1e-6)


def test_a_known_scale_is_recovered_by_the_scaled_baseline(tmp_path):
    from ahs.fit.result import template_rest_model
    from ahs.model.hand import load_hand

    tmpl = template_rest_model(load_hand("left"), level=2)
    V, F = tmpl.surface
    true = (1.08 * V @ _rot(-7.0, [0, 0, 1]).T + [0.01, 0.0, 0.0], F)
    model, tmpl, names, seq = _template_case(tmp_path, true, 1.08 * tmpl.lengths_mm)
    heads = np.zeros((20, 3))
    tails = np.c_[np.zeros(20), tmpl.lengths_mm * 1e-3, np.zeros(20)]
    out = M.gt_metrics([], (heads, tails), seq, [], rest=tmpl.surface, bone_names=names, frame=tmpl.frame,
                       template=tmpl)
    assert out["scaled_template_scale"] == pytest.approx(1.08, abs=1e-5)
    assert out["scaled_template_rest_mean_mm"] < 1e-3
    assert out["template_rest_mean_mm"] > 1.0 and out["beats_scaled_template"] is False
    assert out["beats_template"] is False  # the "fit" here is the template itself
    assert out["scaled_template_bone_length_mae_mm"] < 1e-4
    # The unscaled template's bones are all 8 % short: the signed error says so.
    assert out["bones"]["mean_signed_mm"] == pytest.approx(-0.08 * tmpl.lengths_mm.mean())
    assert out["rest"]["size_mm"]["true"] > 1.02 * out["rest"]["size_mm"]["model"]


def _changed_bones():
    """The template, and the joints of its skeleton with every bone's length changed by
    its own factor (0.9-1.1)."""
    from ahs.fit.result import template_rest_model
    from ahs.model import kinematics as kin
    from ahs.model.hand import load_hand

    model = load_hand("left")
    tmpl = template_rest_model(model, level=2)
    kappa = kin.identity_shape(model.n_bones)
    kappa[1:-1] = 1.0 + 0.1 * np.sin(np.arange(model.n_bones))
    heads, tails = kin.joint_positions(model.skeleton, kin.identity_pose(model.n_bones), kappa)
    h0, t0 = kin.joint_positions(model.skeleton, kin.identity_pose(model.n_bones), kin.identity_shape(model.n_bones))
    return tmpl, (heads.points, tails.points), (h0.points, t0.points)


def test_a_known_bone_length_change_is_recovered_per_bone_and_digit(tmp_path):
    tmpl, (heads, tails), _ = _changed_bones()
    fitted = M.bone_lengths_mm(heads, tails)
    _, _, names, seq = _template_case(tmp_path, tmpl.surface, tmpl.lengths_mm)
    out = M.gt_metrics([], (heads, tails), seq, [], bone_names=names, template=tmpl)
    expected = fitted - tmpl.lengths_mm
    assert list(out["bones"]["per_bone_mm"].values()) == pytest.approx(expected.tolist(), abs=1e-9)
    index = [i for i, n in enumerate(names) if n.startswith("finger2-")]
    assert out["bones"]["digits_mm"]["index"] == pytest.approx(expected[index].sum(), abs=1e-9)
    assert out["template_bone_length_mae_mm"] == 0.0
    assert "rest" not in out and "rest_mean_mm" not in out  # no rest surface given: not scored


def test_the_template_baselines_are_scored_once_per_true_surface(tmp_path, monkeypatch):
    from ahs.fit.result import template_rest_model
    from ahs.model.hand import load_hand

    tmpl = template_rest_model(load_hand("left"), level=2)
    V, F = tmpl.surface
    true = (1.05 * V + [0.002, 0.0, 0.0], F)
    model, tmpl, names, seq = _template_case(tmp_path, true, 1.05 * tmpl.lengths_mm)
    M._BASELINE_CACHE.clear()
    calls = []
    real = M.rest_errors
    monkeypatch.setattr(M, "rest_errors", lambda *a, **k: calls.append(k.get("scale", False)) or real(*a, **k))
    kw = dict(rest=tmpl.surface, bone_names=names, frame=tmpl.frame, template=tmpl)
    first = M.gt_metrics([], None, seq, [], **kw)
    second = M.gt_metrics([], None, seq, [], rest=(V * 1.01, F), bone_names=names, frame=tmpl.frame, template=tmpl)
    assert calls == [False, False, True, False]  # fit, both baselines; then only the second fit
    assert second["scaled_template_rest_mean_mm"] == first["scaled_template_rest_mean_mm"]
    assert second["rest_mean_mm"] != first["rest_mean_mm"]
    # The cache hands out copies: a caller changing its result cannot change the next one's.
    second["baselines"]["template"]["rest"]["mean_mm"] = -1.0
    third = M.gt_metrics([], None, seq, [], **kw)
    assert third["template_rest_mean_mm"] == first["template_rest_mean_mm"]
    # Another true surface is scored afresh.
    seq2 = _gt_folder(tmp_path / "other", {}, (V * 0.97, F), 0.97 * tmpl.lengths_mm, names)
    M.gt_metrics([], None, seq2, [], **kw)
    assert calls[-2:] == [False, True]


def test_proportions_recovered_known_shares():
    rng = np.random.default_rng(11)
    L0 = rng.uniform(15.0, 80.0, 20)
    d = rng.normal(0.0, 2.0, 20)
    d -= (d @ L0) / (L0 @ L0) * L0  # a departure from the template's proportions, <d, L0> = 0
    L = 1.07 * L0 + d
    full = M.proportions_recovered(L, L, L0)
    assert full["share"] == pytest.approx(1.0, abs=1e-12) and full["correlation"] == pytest.approx(1.0)
    assert full["scale"] == pytest.approx(1.07, abs=1e-12)
    assert full["departure_rms_mm"] == pytest.approx(float(np.sqrt(np.mean(d ** 2))), rel=1e-9)
    # The best-scaled template recovers none of it, and a wrong global scale drops out.
    assert M.proportions_recovered(1.07 * L0, L, L0)["share"] == pytest.approx(0.0, abs=1e-12)
    assert M.proportions_recovered(0.9 * L0 + 0.3 * d, L, L0)["share"] == pytest.approx(0.3, abs=1e-12)
    assert M.proportions_recovered(1.07 * L0 - d, L, L0)["share"] == pytest.approx(-1.0, abs=1e-12)
    # A hand with the template's proportions has nothing to recover; bad lengths give None.
    assert M.proportions_recovered(L, 1.07 * L0, L0) is None
    assert M.proportions_recovered(np.r_[L[:-1], np.nan], L, L0) is None


def test_gt_metrics_report_the_recovered_proportions(tmp_path):
    tmpl, changed, unchanged = _changed_bones()
    _, _, names, seq = _template_case(tmp_path, tmpl.surface, M.bone_lengths_mm(*changed))
    out = M.gt_metrics([], changed, seq, [], bone_names=names, template=tmpl)
    assert out["proportions_recovered"] == pytest.approx(1.0, abs=1e-9)
    # The template's own bones (what the best-scaled template gives) recover nothing.
    out0 = M.gt_metrics([], unchanged, seq, [], bone_names=names, template=tmpl)
    assert out0["proportions_recovered"] == pytest.approx(0.0, abs=1e-9)
    assert out0["bones"]["proportions"]["correlation"] == pytest.approx(0.0, abs=1e-9)
