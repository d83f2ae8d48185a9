"""The lifted correspondence fitter on synthetic hands built from the model itself."""

from __future__ import annotations

import json
from dataclasses import dataclass

import igl
import numpy as np
import pytest

from ahs.config import from_dict, to_dict
from ahs.errors import InputError
from ahs.fit import energy as en
from ahs.fit.correspondence import CorrespondenceConfig, CorrespondenceFitter, Stage
from ahs.fit.types import FitData, FitOutcome, FitParams, FrameData
from ahs.model import kinematics as kin
from ahs.model import loop
from ahs.model.closest import closest_correspondences, project_to_surface
from ahs.model.hand import load_hand
from ahs.imaging.camera import Intrinsics

# --------------------------------------------------------------------------- #
# Synthetic problems built from the model itself (no sequence, no fitter init): a true
# user (bone-length scales, core = the retargeted template, poses near the prior mean)
# is posed, points are sampled on the camera-facing side of its limit surface at
# random (face, uv), and the start is the truth perturbed by ~rot_deg and ~trans_m.
# --------------------------------------------------------------------------- #


@dataclass
class Synthetic:
    data: FitData
    truth: FitParams
    init: FitParams
    true_face: np.ndarray
    true_uv: np.ndarray


def make_problem(model, rng, n_frames=2, n_points=300, rot_deg=10.0, trans_m=0.01, noise_m=0.0,
                 normal_noise=0.0, kappa_sd=0.01, pose_sd=0.1, motion_sd_deg=1.0) -> Synthetic:
    kappa = 1.0 + kappa_sd * rng.standard_normal(model.n_shape)
    core = kin.retarget(model.skeleton, model.template.weights, model.template.vertices, kappa).points
    base = np.zeros(model.n_pose)
    sd = model.limits.sd.ravel()
    base[6:] = pose_sd * sd * rng.standard_normal(model.n_pose - 6)
    base[0:3] = [np.pi, 0.0, 0.0]  # palm towards the camera (rest +z palmar -> camera -z)
    base[3:6] = [0.0, 0.0, 0.45]
    thetas = []
    for f in range(n_frames):
        t = base.copy()
        t[6:] += np.minimum(np.radians(motion_sd_deg), 0.2 * sd) * rng.standard_normal(t.size - 6)
        t[6:] = np.clip(t[6:], model.limits.lower.ravel(), model.limits.upper.ravel())
        t[0:3] += np.radians(motion_sd_deg) * rng.standard_normal(3)
        t[3:6] += 0.001 * rng.standard_normal(3)
        thetas.append(t)
    theta = np.array(thetas)
    frames, faces, uvs = [], [], []
    Fc = model.patches.n_faces
    for f in range(n_frames):
        X = kin.pose_vertices(model.skeleton, model.template.weights, core, theta[f], kappa).points
        fi_all, uv_all = [], []
        while sum(len(a) for a in fi_all) < n_points:
            fi = rng.integers(0, Fc, 4 * n_points)
            uv = rng.dirichlet([1.0, 1.0, 1.0], 4 * n_points)[:, 1:]
            s = loop.evaluate(model.patches, fi, uv, X)
            view = s.positions / np.linalg.norm(s.positions, axis=1, keepdims=True)
            keep = np.sum(s.normals * view, axis=1) < -0.3
            fi_all.append(fi[keep])
            uv_all.append(uv[keep])
        fi = np.concatenate(fi_all)[:n_points]
        uv = np.concatenate(uv_all)[:n_points]
        s = loop.evaluate(model.patches, fi, uv, X)
        p = s.positions + noise_m * rng.standard_normal(s.positions.shape)
        n = s.normals + normal_noise * rng.standard_normal(s.normals.shape)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        frames.append(FrameData(f"{f:04d}", p, n, p, np.zeros((2, 2), bool), np.zeros((2, 2))))
        faces.append(fi)
        uvs.append(uv)
    intr = Intrinsics(320, 240, 300.0, 300.0, 159.5, 119.5, 1.0, model.handedness)
    data = FitData(intr, model.handedness, tuple(frames))
    truth = FitParams(core, kappa, theta, np.zeros((n_frames,) + core.shape))
    th0 = theta.copy()
    # Joints: ~rot_deg per joint, but at most half a prior sd per coordinate (metacarpals
    # have ranges of +-5 degrees).
    jsd = np.minimum(np.radians(rot_deg) / np.sqrt(3), 0.5 * model.limits.sd.ravel())
    th0[:, 6:] += jsd * rng.standard_normal(th0[:, 6:].shape)
    th0[:, 0:3] += np.radians(rot_deg) * rng.standard_normal((n_frames, 3)) / np.sqrt(3)
    th0[:, 3:6] += trans_m * rng.standard_normal((n_frames, 3)) / np.sqrt(3)
    k0 = np.ones(model.n_shape)
    core0 = kin.retarget(model.skeleton, model.template.weights, model.template.vertices, k0).points
    init = FitParams(core0, k0, th0, np.zeros((n_frames,) + core.shape))
    return Synthetic(data, truth, init, np.concatenate(faces), np.concatenate(uvs))


@pytest.fixture(scope="module")
def hand():
    return load_hand("left")


def test_closest_correspondences_map_back(hand, rng):
    X = hand.pose(np.zeros(hand.n_pose)).points
    tess = hand.tessellation(4)
    # Tessellation vertices map back to themselves.
    Vt = tess.W @ X
    pick = rng.choice(len(Vt), 300, replace=False)
    fi, uv, d2 = closest_correspondences(hand.patches, tess, X, Vt[pick])
    s = loop.evaluate(hand.patches, fi, uv, X)
    assert np.abs(s.positions - Vt[pick]).max() < 1e-9
    # Random points off the surface: the (face, uv) reproduces the tessellation's closest point
    # up to the tessellation error, and the refinement brings them onto the true closest point.
    f0 = rng.integers(0, hand.patches.n_faces, 300)
    u0 = rng.dirichlet([1, 1, 1], 300)[:, 1:]
    s0 = loop.evaluate(hand.patches, f0, u0, X)
    P = s0.positions + 0.002 * s0.normals
    fi, uv, d2 = closest_correspondences(hand.patches, tess, X, P)
    s = loop.evaluate(hand.patches, fi, uv, X)
    assert np.abs(np.linalg.norm(P - s.positions, axis=1) - np.sqrt(d2)).max() < 3e-4
    fi, uv, s_end = project_to_surface(hand.patches, X, P, fi, uv, 4, surface=True)
    s = loop.evaluate(hand.patches, fi, uv, X)
    for a, b in ((s_end.positions, s.positions), (s_end.du, s.du), (s_end.dv, s.dv), (s_end.normals, s.normals)):
        np.testing.assert_array_equal(a, b)  # the surface it carried is the one at its result
    dist = np.linalg.norm(P - s.positions, axis=1)
    assert np.median(np.abs(dist - 0.002)) < 1e-5
    # ... and the residual is along the surface normal (first-order optimality).
    tang = np.abs(np.einsum("nd,nd->n", P - s.positions, s.du)) / np.linalg.norm(s.du, axis=1)
    assert np.median(tang) < 1e-6


def test_instance_offsets_roundtrip(hand, rng):
    """FitParams.instance (posed-space offsets) <-> rest-pose instance meshes, exactly."""
    from ahs.fit.correspondence import params_from_state, state_from_params

    F, M = 2, len(hand.template.vertices)
    theta = np.zeros((F, hand.n_pose))
    theta[:, 6:] = 0.2 * rng.standard_normal((F, hand.n_pose - 6))
    kappa = 1 + 0.03 * rng.standard_normal(hand.n_shape)
    core = hand.rest_vertices(kappa).points
    st = en.State(core, kappa, theta, core[None] + 1e-3 * rng.standard_normal((F, M, 3)),
                  np.zeros(1, np.int64), np.zeros((1, 2)))
    p = params_from_state(st, hand)
    for f in range(F):
        posed = kin.pose_vertices(hand.skeleton, hand.template.weights, st.inst[f], theta[f], kappa).points
        assert np.allclose(en.posed_instance(hand, core, kappa, theta[f], p.instance[f]), posed, atol=1e-12)
    back = state_from_params(p, st.face_idx, st.uv, True, hand)
    assert np.allclose(back.inst, st.inst, atol=1e-12)


def test_config_roundtrip():
    c = CorrespondenceConfig(method="icp", energy=en.EnergyConfig(sigma_x=0.5), time_budget_s=10.0)
    d = json.loads(json.dumps(to_dict(c)))
    assert from_dict(CorrespondenceConfig, d) == c
    assert from_dict(CorrespondenceConfig, to_dict(CorrespondenceConfig())) == CorrespondenceConfig()
    with pytest.raises(InputError, match="did you mean correspondence.method"):
        from_dict(CorrespondenceConfig, {"metod": "icp"}, prefix="correspondence.")
    with pytest.raises(ValueError):
        CorrespondenceConfig(stages=(Stage("x", ("pose",), 3),))


def _surface_error(hand, truth, params, frame, level=3):
    """Mean symmetric distance (m) between the fitted and true posed limit surfaces of one frame."""
    tess = hand.tessellation(level)
    Xt = en.posed_instance(hand, truth.core, truth.kappa, truth.theta[frame], truth.instance[frame])
    Xf = en.posed_instance(hand, params.core, params.kappa, params.theta[frame], params.instance[frame])
    Pt, Pf = tess.W @ Xt, tess.W @ Xf
    T = np.ascontiguousarray(tess.triangles)
    d1 = np.sqrt(igl.point_mesh_squared_distance(Pt, Pf, T)[0])
    d2 = np.sqrt(igl.point_mesh_squared_distance(Pf, Pt, T)[0])
    return 0.5 * (d1.mean() + d2.mean())


def _point_to_surface(hand, data, params, level=6):
    out = []
    tess = hand.tessellation(level)
    for f, fr in enumerate(data.frames):
        X = en.posed_instance(hand, params.core, params.kappa, params.theta[f], params.instance[f])
        d2 = igl.point_mesh_squared_distance(fr.points, tess.W @ X, np.ascontiguousarray(tess.triangles))[0]
        out.append(np.sqrt(d2))
    return np.concatenate(out)


def test_synthetic_recovery(hand):
    """2 frames x 250 noiseless points; truth perturbed by ~10 degrees and ~1 cm."""
    rng = np.random.default_rng(7)
    syn = make_problem(hand, rng, n_frames=2, n_points=250, rot_deg=10.0, trans_m=0.01)
    cfg = CorrespondenceConfig(
        stages=(Stage("pose", ("theta", "corr"), 10), Stage("shape", en.BLOCKS, 25)),
    )
    lines = []
    out = CorrespondenceFitter(cfg, callback=lines.append).fit(hand, syn.data, syn.init)
    assert isinstance(out, FitOutcome) and out.method == "correspondence"
    json.dumps(out.history), json.dumps(out.config), json.dumps(out.extra)
    assert len(lines) == len(out.history) >= 10
    assert all({"iteration", "energy", "time_s", "terms", "stage"} <= set(h) for h in out.history)
    E = [h["energy"] for h in out.history]
    assert all(b <= a + 1e-9 for a, b in zip(E, E[1:]))  # monotone
    # Before: far off.  After: on the data, and on the true surface.
    before = _point_to_surface(hand, syn.data, syn.init)
    after = _point_to_surface(hand, syn.data, out.params)
    assert before.mean() > 3e-3
    assert after.mean() < 3e-4, after.mean()
    for f in range(2):
        assert _surface_error(hand, syn.truth, syn.init, f) > 3e-3
        # The whole closed surface, its unobserved back half included (held by ARAP only).
        assert _surface_error(hand, syn.truth, out.params, f) < 5e-4
    # Global pose recovered to a fraction of the perturbation.
    assert np.abs(out.params.theta[:, 3:6] - syn.truth.theta[:, 3:6]).max() < 3e-3
    assert np.abs(out.params.kappa[0] - syn.truth.kappa[0]) < 0.02


@pytest.mark.parametrize("seed", [3, 7, 11])
def test_lifted_beats_icp(hand, seed, _icp_results):
    """Same problem, same start, same number of LM iterations (12): lifted vs ICP."""
    rng = np.random.default_rng(seed)
    syn = make_problem(hand, rng, n_frames=2, n_points=200, rot_deg=10.0, trans_m=0.01)
    stages = (Stage("pose", ("theta", "corr"), 6), Stage("shape", en.BLOCKS, 6))
    res = {}
    for method in ("lifted", "icp"):
        cfg = CorrespondenceConfig(method=method, stages=stages)
        res[method] = CorrespondenceFitter(cfg, callback=None).fit(hand, syn.data, syn.init)
    lif, icp = res["lifted"], res["icp"]
    assert lif.extra["variant"] == "lifted" and icp.extra["variant"] == "icp"
    assert len(lif.history) == len(icp.history) == 12
    _icp_results[seed] = (lif.energies["total"], icp.energies["total"])
    if len(_icp_results) == 3:
        # Over the three problems: lifting wins on most and in total (it lost seed 11 when
        # measured: 15.2 against 9.5; it won 8.5 / 93.0 and 1.8 / 145.1).
        wins = sum(a < b for a, b in _icp_results.values())
        assert wins >= 2, _icp_results
        assert sum(a for a, _ in _icp_results.values()) < 0.5 * sum(b for _, b in _icp_results.values())


@pytest.fixture(scope="module")
def _icp_results():
    return {}


def _masks_from_truth(hand, syn, intr, keep_fraction):
    """Each frame's hand mask from dense truth surface samples; frame f keeps only the
    samples with image column below the ``keep_fraction[f]`` quantile (a cropped mask
    makes the silhouette term matter)."""
    from scipy import ndimage

    out = []
    rng = np.random.default_rng(0)
    for f, fr in enumerate(syn.data.frames):
        X = kin.pose_vertices(hand.skeleton, hand.template.weights, syn.truth.core, syn.truth.theta[f],
                              syn.truth.kappa).points
        fi = rng.integers(0, hand.patches.n_faces, 20000)
        uv = rng.dirichlet([1.0, 1.0, 1.0], 20000)[:, 1:]
        p = loop.evaluate(hand.patches, fi, uv, X).positions
        u = intr.fx * p[:, 0] / p[:, 2] + intr.cx
        v = intr.fy * p[:, 1] / p[:, 2] + intr.cy
        ok = u < np.quantile(u, keep_fraction[f])
        m = np.zeros((intr.height, intr.width), bool)
        m[np.clip(v[ok].astype(int), 0, intr.height - 1), np.clip(u[ok].astype(int), 0, intr.width - 1)] = True
        out.append(ndimage.binary_closing(m, iterations=2))
    return out


def test_pose_hypotheses_keep_each_frames_lower_energy_run(hand, monkeypatch):
    """With the silhouette term on, the pose stage runs with and without it; every
    frame ends with the poses of the run whose own energy (silhouette on) is lower."""
    from dataclasses import replace

    rng = np.random.default_rng(5)
    syn = make_problem(hand, rng, n_frames=2, n_points=150, rot_deg=10.0, trans_m=0.01)
    intr = syn.data.intrinsics
    masks = _masks_from_truth(hand, syn, intr, [1.0, 0.6])
    data = replace(syn.data, frames=tuple(replace(fr, mask=m, depth=np.zeros(m.shape))
                                          for fr, m in zip(syn.data.frames, masks)))
    runs = []
    orig = CorrespondenceFitter._lifted_stage

    def spy(self, model, stage, state, pts, nrm, frame_of, keep, F, gaps, sil, *rest):
        st, res = orig(self, model, stage, state, pts, nrm, frame_of, keep, F, gaps, sil, *rest)
        runs.append((stage.name, sil, st))
        return st, res

    monkeypatch.setattr(CorrespondenceFitter, "_lifted_stage", spy)
    ecfg = en.EnergyConfig(lambda_m2d=5.0)
    # In one process, so that the spy sees both runs (the parallel path: next test).
    cfg = CorrespondenceConfig(energy=ecfg, stages=(Stage("pose", ("theta", "corr"), 4),),
                               parallel_hypotheses=False)
    out = CorrespondenceFitter(cfg).fit(hand, data, syn.init)
    assert [r[0] for r in runs] == ["pose", "pose:no_silhouette"]
    for name in ("pose", "pose:no_silhouette"):  # each run's own history descends
        E = [h["energy"] for h in out.history if h["stage"] == name]
        assert len(E) >= 2 and all(b <= a + 1e-9 for a, b in zip(E, E[1:]))
    (_, sil, with_sil), (_, none, without) = runs
    assert sil is not None and none is None
    pts = np.concatenate([fr.points for fr in data.frames])
    frame_of = np.repeat([0, 1], 150)
    prob = en.Problem(hand, pts, np.concatenate([fr.normals for fr in data.frames]), frame_of, 2, ecfg, (), True,
                      np.ones(1), sil)
    ea, eb = prob.frame_energies(with_sil), prob.frame_energies(without)
    assert not np.allclose(with_sil.theta, without.theta)
    for f in range(2):
        want = with_sil.theta[f] if ea[f] <= eb[f] else without.theta[f]
        np.testing.assert_array_equal(out.params.theta[f], want)
    kept = out.extra["pose_hypotheses"]["silhouette_frames"]
    assert kept == [fr.stem for f, fr in enumerate(data.frames) if ea[f] <= eb[f]]
    # Off: one run, with the silhouette.
    runs.clear()
    CorrespondenceFitter(replace(cfg, pose_hypotheses=False)).fit(hand, data, syn.init)
    assert len(runs) == 1 and runs[0][1] is not None


def test_the_second_pose_hypothesis_in_a_child_process_gives_the_same_fit(hand):
    """parallel_hypotheses runs the no-silhouette run in a forked child: the poses,
    correspondences, history (stage names, iteration numbers, energies) and the next
    stage are those of the run in one process."""
    from dataclasses import replace

    from threadpoolctl import threadpool_limits

    from ahs.fit import forked

    if forked.usable_cores() < 2:
        pytest.skip("one usable core: the hypotheses run one after the other anyway")
    rng = np.random.default_rng(5)
    syn = make_problem(hand, rng, n_frames=2, n_points=150, rot_deg=10.0, trans_m=0.01)
    masks = _masks_from_truth(hand, syn, syn.data.intrinsics, [1.0, 0.6])
    data = replace(syn.data, frames=tuple(replace(fr, mask=m, depth=np.zeros(m.shape))
                                          for fr, m in zip(syn.data.frames, masks)))
    # A pose stage on a subset of the points, then one with them all: the second
    # re-projects the points the first left out, wherever the first left the poses.
    cfg = CorrespondenceConfig(energy=en.EnergyConfig(lambda_m2d=5.0),
                               stages=(Stage("pose", ("theta", "corr"), 4, points=60),
                                       Stage("shape", ("core", "kappa", "theta", "inst", "corr"), 2)))
    seen = []
    par = CorrespondenceFitter(cfg, callback=seen.append).fit(hand, data, syn.init)
    with threadpool_limits(1):  # as both runs are in the parallel path (BLAS sums in another order with 2)
        ser = CorrespondenceFitter(replace(cfg, parallel_hypotheses=False)).fit(hand, data, syn.init)
    # (The shape stage after it runs BLAS on two threads: sums in another order.)
    np.testing.assert_allclose(par.params.theta, ser.params.theta, rtol=0, atol=1e-8)
    assert par.extra["face_idx"] == ser.extra["face_idx"]
    np.testing.assert_allclose(par.extra["uv"], ser.extra["uv"], rtol=0, atol=1e-6)
    assert par.extra["n_reprojected"] == ser.extra["n_reprojected"]
    key = [(h["stage"], h["iteration"]) for h in par.history]
    assert key == [(h["stage"], h["iteration"]) for h in ser.history]
    assert {k[0] for k in key} == {"pose", "pose:no_silhouette", "shape"}
    np.testing.assert_allclose([h["energy"] for h in par.history], [h["energy"] for h in ser.history],
                               rtol=1e-9)
    assert [e["iteration"] for e in seen] == [k[1] for k in key]  # the callback saw the child's too
    assert par.extra["pose_hypotheses"] == ser.extra["pose_hypotheses"]
