"""The render-and-compare fitter: it converges towards the truth, keeps BVHs when the
surface barely moves, and ``ahs fit --method render|both`` writes what CONTRACT.md says."""

from __future__ import annotations

import json

import igl
import numpy as np
import pytest

from ahs.config import from_dict, to_dict
from ahs.fit.data import prepare_data
from ahs.fit.render import RenderConfig, RenderFitter
from ahs.fit.render_energy import RenderEnergyConfig, RenderProblem, triangle_supports
from ahs.fit.metrics import true_params
from ahs.fit.types import FitParams
from ahs.model.hand import load_hand
from ahs.sensor.simulate import SimulationSpec, simulate_sequence


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    out = tmp_path_factory.mktemp("rfit") / "seq"
    gt = simulate_sequence(out, SimulationSpec(subject_seed=9, motion_seed=4, frames=3, frame_step=4), quiet=True)
    data = prepare_data(out, n_points=300)
    model = load_hand("left")
    truth = true_params(model, gt)
    return out, model, data, truth


def _perturbed(truth, seed=3):
    rng = np.random.default_rng(seed)
    th = truth.theta.copy()
    th[:, 6:] += rng.normal(0, np.radians(3.0), th[:, 6:].shape)
    th[:, 0:3] += rng.normal(0, np.radians(2.0), th[:, 0:3].shape)
    th[:, 3:6] += rng.normal(0, 0.004, th[:, 3:6].shape)
    return FitParams(truth.core, truth.kappa * (1 + rng.normal(0, 0.01, truth.kappa.shape)), th, truth.instance)


def _posed(model, p, f, level=3):
    tess = model.tessellation(level)
    return tess.W @ model.pose(p.theta[f], p.kappa, p.core).points


def test_refinement_moves_a_perturbed_pose_back_towards_the_truth(sim):
    _, model, data, truth = sim
    start = _perturbed(truth)
    cfg = RenderConfig(iterations=12, unknowns=("kappa", "theta"))
    out = RenderFitter(cfg).fit(model, data, start)
    err = [np.mean(np.linalg.norm(_posed(model, p, f) - _posed(model, truth, f), axis=1))
           for p in (start, out.params) for f in range(data.n_frames)]
    before, after = np.mean(err[:3]), np.mean(err[3:])
    print(f"render refinement: mean vertex error {1e3 * before:.2f} -> {1e3 * after:.2f} mm")
    assert after < 0.5 * before
    assert out.energies["total"] < out.extra["render"]["start_energy"]
    assert out.method == "render" and out.params.theta.shape == truth.theta.shape
    assert out.history and all(h["stage"] == "render" for h in out.history)
    r = out.extra["render"]
    assert r["renders"] >= data.n_frames and 0 < r["bvh_rebuilds"] <= r["renders"]
    # The LM iterations' share: one trial render per frame and iteration (the start's
    # renders are set-up, not counted), at least one frame evaluation each.
    assert r["lm_renders"] == r["renders"] - data.n_frames == r["iterations"] * data.n_frames
    assert 0 <= r["lm_bvh_rebuilds"] <= r["lm_renders"] and r["lm_frame_evaluations"] >= r["lm_renders"]
    assert 0 < r["lm_frame_s"] < out.timings["render_lm_s"]


def test_a_tiny_motion_keeps_the_bvh_and_the_depth_is_still_exact(sim):
    """Below rebuild_px the BVH is kept; the kept-BVH depth equals a fresh render's on
    the rays that keep their triangle."""
    _, model, data, truth = sim
    prob = RenderProblem(model, data, truth, RenderEnergyConfig())
    st = prob.initial_state(truth)
    prob.frame_rows(st, 0)
    th = st.theta.copy()
    th[0, 6:] += 1e-5
    st2 = st.replace(theta=th)
    n0 = prob.counters["rebuilds"]
    kept = prob.render_frame(st2, 0)[2]
    assert prob.counters["rebuilds"] == n0
    prob._cache.clear()
    prob._rebuilt_uv[0] = None  # force a rebuild
    fresh = prob.render_frame(st2, 0)[2]
    assert prob.counters["rebuilds"] == n0 + 1
    common, ik, jf = np.intersect1d(kept.ray, fresh.ray, return_indices=True)
    same = kept.triangle[ik] == fresh.triangle[jf]
    assert same.mean() > 0.95
    assert np.allclose(kept.depth[ik][same], fresh.depth[jf][same], atol=2e-6)


def test_closest_points_around_the_nearest_vertex_agree_with_libigl(sim, rng):
    """The render energy's closest points (k=1 nearest vertex, on its tessellation at
    level 3) for points 3 mm off a posed fitted hand."""
    from ahs.model import nearest

    _, model, data, truth = sim
    q = _posed(model, truth, 0)
    tris = model.tessellation(3).triangles
    vt = nearest.vertex_triangles(tris, len(q))
    pts = q[rng.choice(len(q), 300)] + rng.normal(0, 0.003, (300, 3))
    tri, bary, d2 = nearest.closest_on_mesh(pts, q, tris, k=1, adjacency=vt)
    d2_igl, _, _ = igl.point_mesh_squared_distance(pts, q, tris.astype(np.int64))
    assert np.allclose(np.sqrt(d2), np.sqrt(d2_igl), atol=1e-9)
    c = np.einsum("nk,nkd->nd", bary, q[tris[tri]])
    assert np.allclose(np.sum((c - pts) ** 2, axis=1), d2, atol=1e-12)
    assert np.all(bary >= -1e-12) and np.allclose(bary.sum(axis=1), 1.0)


def test_triangle_supports_reproduce_the_tessellation(rng):
    model = load_hand("right")
    tess = model.tessellation(2)
    cols, w = triangle_supports(tess.W, tess.triangles)
    X = rng.normal(size=(len(model.template.vertices), 3))
    q = tess.W @ X
    got = np.einsum("tks,tsd->tkd", w, X[cols])
    assert np.allclose(got, q[tess.triangles], atol=1e-12)


def test_config_round_trips_and_rejects_bad_values():
    cfg = RenderConfig(iterations=5, energy=RenderEnergyConfig(stride=2, sigma_px=3.0))
    assert from_dict(RenderConfig, to_dict(cfg)) == cfg
    with pytest.raises(ValueError, match="unknowns"):
        RenderConfig(unknowns=("core", "instance"))
    with pytest.raises(ValueError, match="jacobian"):
        RenderConfig(jacobian="dense")


@pytest.mark.parametrize("method", ["render", "both"])
def test_fit_cli_methods_write_the_contract_outputs(sim, tmp_path, method):
    from ahs.cli import main

    seq = sim[0]
    out = tmp_path / method
    sets = ["--set", "data.n_points=200", "--set", "render.iterations=3",
            "--set", "correspondence.stages=[{name='pose',unknowns=['theta','corr'],max_iterations=3}]"]
    rc = main(["fit", str(seq), "--out", str(out), "--method", method, "--quiet", *sets])
    assert rc == 0
    doc = json.loads((out / "result.json").read_text())
    assert doc["method"] == method
    assert {"E_d2m_mm", "E_m2d_px", "gt"} <= set(doc["metrics"])
    assert (out / "rest.ply").is_file() and (out / "control.ply").is_file()
    assert sorted(p.stem for p in (out / "frames").glob("*.ply")) == list(doc["stems"])
    assert doc["config"]["render"]["energy"]["stride"] == 2
    if method == "both":
        st = doc["metrics"]["stages"]
        assert set(st) == {"correspondence", "render"}
        assert st["render"]["metrics"]["E_d2m_mm"] == doc["metrics"]["E_d2m_mm"]
        assert {h.get("stage") for h in doc["history"]} >= {"render"}


def test_fine_strides_run_coarse_to_fine(sim):
    _, model, data, truth = sim
    start = _perturbed(truth, seed=5)
    cfg = RenderConfig(iterations=3, unknowns=("theta",), coarse_stride=4, energy=RenderEnergyConfig(stride=2))
    out = RenderFitter(cfg).fit(model, data, start)
    assert "render_coarse" in out.extra and out.extra["render"]["resolution"] == [240, 320]
    assert out.extra["render_coarse"]["resolution"] == [120, 160]
    assert len(out.history) == out.extra["render_coarse"]["iterations"] + out.extra["render"]["iterations"]
    # The default stride (2) is the default coarse stride: it fits directly.
    out = RenderFitter(RenderConfig(iterations=2, unknowns=("theta",))).fit(model, data, start)
    assert "render_coarse" not in out.extra and out.extra["render"]["resolution"] == [240, 320]


def test_a_hand_too_big_for_the_explicit_step_is_rendered_coarser(sim):
    """adapted_stride keeps the explicit Gauss-Newton step: the finest stride from the
    configured one up to max_stride at which no frame's hand exceeds explicit_max_rows
    pixels; unchanged with a forced Jacobian form or max_stride 0; and the fit records
    the stride it used."""
    import dataclasses

    from ahs.fit.render import adapted_stride
    from ahs.fit.render_energy import hand_pixels
    from ahs.fit.types import FitData, FrameData

    _, model, data, truth = sim
    h, w = data.intrinsics.height, data.intrinsics.width
    mask = np.zeros((h, w), bool)
    mask[h // 2 - 60:h // 2 + 60, w // 2 - 100:w // 2 + 100] = True  # 24000 pixels
    depth = np.where(mask, 0.45, 0.0)
    big = FitData(data.intrinsics, data.handedness,
                  (FrameData("000", np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)), mask, depth),))
    counts = {s: hand_pixels(big, s)[0] for s in (2, 3, 4)}
    assert counts[2] > 3000 and counts[3] <= 3000  # 6000, 2680
    cfg = RenderConfig()
    assert cfg.energy.stride == 2 and adapted_stride(cfg, big) == 3
    assert adapted_stride(dataclasses.replace(cfg, explicit_max_rows=2000), big) == 4
    assert adapted_stride(dataclasses.replace(cfg, explicit_max_rows=100), big) == 4  # no coarser than max_stride
    assert adapted_stride(dataclasses.replace(cfg, jacobian="operator"), big) == 2
    assert adapted_stride(dataclasses.replace(cfg, max_stride=0), big) == 2
    assert max(hand_pixels(data, 2)) <= 3000 and adapted_stride(cfg, data) == 2  # the test hand: as configured
    # A fit whose hand is over the row budget at stride 2 renders at the next stride and says so.
    small = dataclasses.replace(cfg, iterations=1, unknowns=("theta",), explicit_max_rows=max(hand_pixels(data, 2)) - 1)
    out = RenderFitter(small).fit(model, data, truth)
    assert out.extra["render"]["stride"] == {"configured": 2, "used": 3}
    assert out.extra["render"]["resolution"] == list(data.intrinsics.strided_shape(3))
