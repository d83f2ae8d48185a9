"""The shape space, the likelihoods, the Laplace comparator and ``ahs sample`` end to end."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ahs.fit.data import prepare_data
from ahs.fit.metrics import true_params
from ahs.fit.types import FitOutcome
from ahs.infer.likelihood import LikelihoodConfig, PointLikelihood
from ahs.infer.posterior import PosteriorConfig, laplace
from ahs.infer.sampler import SamplerConfig
from ahs.infer.shape_space import NAMES, ShapeSpace, group_matrix, quantities_from_lengths
from ahs.model import kinematics as kin
from ahs.model.hand import load_hand
from ahs.sensor.simulate import SimulationSpec, simulate_sequence


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    """A simulated sequence and a 'fit' at the true pose and bone lengths (written as a
    fit folder, so that ``ahs sample`` reads it like any other)."""
    from ahs.fit.result import compute_metrics, write_fit

    root = tmp_path_factory.mktemp("post")
    seq = root / "seq"
    gt = simulate_sequence(seq, SimulationSpec(subject_seed=12, motion_seed=1, frames=4, frame_step=6), quiet=True)
    data = prepare_data(seq, n_points=300)
    model = load_hand("left")
    params = true_params(model, gt)
    outcome = FitOutcome("correspondence", params, {"total": 0.0}, [], {}, {"data": {"n_points": 300, "seed": 0}})
    fit = root / "fit"
    write_fit(fit, outcome, model, data, compute_metrics(model, params, data))
    return seq, fit, model, data, params, gt


def test_shape_space_is_the_fit_at_zero_and_moves_the_groups(case):
    _, _, model, _, params, _ = case
    sp_ = ShapeSpace.around(model, params)
    z0 = np.zeros(len(NAMES))
    assert np.allclose(sp_.kappa(z0), params.kappa) and np.allclose(sp_.core(z0), params.core)
    G = group_matrix(model.template.bone_names)
    assert G[0, 0] == 1 and G[1, :].sum() == 0  # the wrist moves with no group
    assert np.all(G[1:].sum(axis=1) <= 1) and G.sum() == 1 + (model.n_bones - 1)
    z = z0.copy()
    z[3] = 0.05  # digit3 (middle finger) 5 % longer
    q0, q1 = sp_.quantities(z0), sp_.quantities(z)
    assert q1[2] == pytest.approx(q0[2] * np.exp(0.05), rel=1e-6)
    assert np.allclose(np.delete(q1, 2), np.delete(q0, 2))
    h, t = kin.joint_positions(model.skeleton, kin.identity_pose(model.n_bones), params.kappa)
    L = 1e3 * np.linalg.norm(t.points - h.points, axis=1)
    assert np.allclose(quantities_from_lengths(L, model.template.bone_names), q0)


def test_linearised_points_likelihood_matches_the_exact_residuals(case):
    from ahs.model import loop

    _, _, model, data, params, _ = case
    sp_ = ShapeSpace.around(model, params)
    lik = PointLikelihood(sp_, data, LikelihoodConfig())
    z = np.array([0.01, -0.02, 0.015, 0.01, -0.01, 0.02, 0.01])
    # Exact: re-pose at z with the same correspondences (rebuilt here from the basis).
    from ahs.model.closest import closest_correspondences, project_to_surface

    exact = []
    for f in lik.frame_ids:
        X0 = sp_.posed_control(np.zeros(7), f)
        pts = data.frames[f].points
        fi, uv, _ = closest_correspondences(model.patches, model.tessellation(3), X0, pts)
        fi, uv = project_to_surface(model.patches, X0, pts, fi, uv)
        n = loop.evaluate(model.patches, fi, uv, X0).normals
        B = loop.basis_matrix(model.patches, fi, uv)
        exact.append(100.0 * np.sum(n * (pts - B @ sp_.posed_control(z, f)), axis=1))
    exact = np.concatenate(exact)
    lin = lik.residuals(z[None])[0]
    change = np.abs(exact - lik.r0).max()
    assert change > 0.05  # the step matters (cm)
    assert np.abs(lin - exact).max() < 0.02 * change
    assert lik.linearisation_error(z) < 0.05
    ll = lik.log_likelihood(np.stack([np.zeros(7), z]))
    assert ll.shape == (2,) and ll[0] > ll[1]


def test_laplace_recovers_a_gaussian_covariance(rng):
    A = rng.normal(size=(4, 4))
    C = A @ A.T + 0.5 * np.eye(4)
    P = np.linalg.inv(C)
    mu = rng.normal(size=4)

    def log_post(Z):
        D = np.atleast_2d(Z) - mu
        return -0.5 * np.einsum("ni,ij,nj->n", D, P, D)

    m, cov = laplace(log_post, mu, step=1e-3)
    assert np.allclose(cov, C, rtol=1e-5, atol=1e-7)


def test_ahs_sample_writes_the_posterior_and_resumes(case, capsys):
    from ahs.cli import main
    from ahs.io.ply import read_ply

    _, fit, _, _, _, _ = case
    rc = main(["sample", str(fit), "--steps", "150", "--walkers", "16", "--quiet"])
    assert rc == 0
    post = fit / "posterior"
    for name in ("chain.h5", "posterior.nc", "summary.json", "corner.png", "surface_sd.ply"):
        assert (post / name).is_file(), name
    doc = json.loads((post / "summary.json").read_text())
    assert set(doc["parameters"]) == set(NAMES)
    assert doc["iterations"] == 150 and doc["walkers"] == 16
    assert doc["likelihood"]["kind"] == "points" and doc["likelihood"]["poses"] == "fixed"  # what was sampled
    for q in doc["quantities"].values():
        assert q["mcmc"]["q05"] <= q["mcmc"]["q50"] <= q["mcmc"]["q95"]
        assert q["laplace"]["sd"] > 0 and "truth" in q and isinstance(q["mcmc"]["in90"], bool)
    # Every bone of result.json, by the same names (CONTRACT.md), in mm; the digit
    # lengths are sums of the phalanges' draws, so their medians agree within sampling.
    bone_names = json.loads((fit / "result.json").read_text())["parameters"]["shape"]["bone_names"]
    for key in ("bone_lengths_mm", "bone_lengths_mm_posterior", "bone_lengths_mm_laplace"):
        bl = doc[key]
        assert list(bl) == bone_names
        for e in bl.values():
            assert e["q05"] <= e["q25"] <= e["q50"] <= e["q75"] <= e["q95"] and e["sd"] > 0
            assert 5.0 < e["mean"] < 120.0 and isinstance(e["in90"], bool) and e["truth"] > 0
    fit_len = json.loads((fit / "result.json").read_text())["parameters"]["shape"]["bone_lengths_mm"]
    raw = doc["bone_lengths_mm_posterior"]
    for name in bone_names:  # the posterior is centred near the fit (a MAP in its neighbourhood)
        assert abs(raw[name]["q50"] - fit_len[name]) < 5 * raw[name]["sd"] + 0.5
    # This fit is --method correspondence: by default ahs sample applies the calibration
    # shipped for that method (learnt on its training fits), and says which.
    from ahs.infer import calibration as cal

    assert doc["calibration"]["method"] == "discrepancy"
    assert doc["calibration"]["file"] == "default: posterior_calibration_correspondence.json"
    assert doc["calibration"]["source"]["method"] == "correspondence"
    shipped = cal.read_calibration(cal.default_calibration_path("correspondence"))
    for name in bone_names:
        beta, sig = shipped.bone(name)
        assert doc["bone_lengths_mm"][name]["mean"] == pytest.approx(raw[name]["mean"] - beta)
        assert doc["bone_lengths_mm"][name]["sd"] == pytest.approx(np.hypot(raw[name]["sd"], sig))
    ply = read_ply(post / "surface_sd.ply")
    assert ply.face_colors is not None and ply.face_colors.shape == ply.faces.shape
    assert ply.scalars["quality"].shape == (len(ply.vertices),) and np.all(ply.scalars["quality"] >= 0)
    assert np.max(ply.scalars["quality"]) == pytest.approx(doc["surface_sd_mm"]["max"], rel=1e-6)
    import arviz as az

    idata = az.from_netcdf(post / "posterior.nc")
    assert set(NAMES) <= set(idata.posterior.data_vars) or "theta" in idata.posterior.data_vars
    # Asking again needs --force (the posterior is replaced, never silently); for the
    # same length it does no new steps, for a longer one it continues the chain.
    assert main(["sample", str(fit), "--steps", "150", "--walkers", "16", "--quiet"]) == 2
    rc = main(["sample", str(fit), "--steps", "150", "--walkers", "16", "--quiet", "--force"])
    assert rc == 0
    assert json.loads((post / "summary.json").read_text())["n_log_prob_evals"] == doc["n_log_prob_evals"]
    rc = main(["sample", str(fit), "--steps", "180", "--walkers", "16", "--quiet", "--force"])
    assert rc == 0
    longer = json.loads((post / "summary.json").read_text())
    assert longer["iterations"] == 180 and longer["n_log_prob_evals"] < 2 * doc["n_log_prob_evals"]
    # A calibration file (learnt on no method in particular) widens every bone: its bias
    # off the posterior mean, its discrepancy sd added in quadrature (ahs.infer.calibration).
    pc = cal.PosteriorCalibration(cal.Discrepancy({"all": 0.5, "finger2-1": -1.0}, {"all": 1.5, "finger2-1": 2.0}),
                                  cal.Discrepancy({"all": 1.0}, {"all": 3.0}), {}, {"note": "test"})
    cfile = fit.parent / "cal.json"
    cfile.write_text(json.dumps(pc.to_dict()))
    assert main(["sample", str(fit), "--steps", "180", "--walkers", "16", "--quiet", "--force",
                 "--calibration", str(cfile)]) == 0
    done = json.loads((post / "summary.json").read_text())
    assert done["calibration"]["method"] == "discrepancy" and done["calibration"]["file"] == str(cfile)
    raw = done["bone_lengths_mm_posterior"]
    for name in bone_names:
        beta, sig = pc.bone(name)
        assert done["bone_lengths_mm"][name]["mean"] == pytest.approx(raw[name]["mean"] - beta)
        assert done["bone_lengths_mm"][name]["sd"] == pytest.approx(np.hypot(raw[name]["sd"], sig))
    for q in done["quantities"].values():
        assert q["calibrated"]["sd"] >= 3.0 and isinstance(q["calibrated"]["in90"], bool)
    # One learnt on another method's fits is not applied (and says so).
    cfile.write_text(json.dumps(pc.to_dict() | {"source": {"method": "both"}}))
    assert main(["sample", str(fit), "--steps", "180", "--walkers", "16", "--quiet", "--force",
                 "--calibration", str(cfile)]) == 0
    other = json.loads((post / "summary.json").read_text())
    assert other["calibration"]["method"] == "none" and "--method both" in other["calibration"]["why"]
    # "none" keeps the posterior's own intervals.
    assert main(["sample", str(fit), "--steps", "180", "--walkers", "16", "--quiet", "--force",
                 "--calibration", "none"]) == 0
    plain = json.loads((post / "summary.json").read_text())
    assert plain["calibration"]["method"] == "none" and plain["bone_lengths_mm"] == plain["bone_lengths_mm_posterior"]
    # A bad file is refused before any sampling, naming the file.
    cfile.write_text("{}")
    assert main(["sample", str(fit), "--quiet", "--force", "--calibration", str(cfile)]) == 2


def test_ahs_sample_rejects_a_folder_that_is_not_a_fit(tmp_path, capsys):
    from ahs.cli import main

    rc = main(["sample", str(tmp_path)])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("ahs: error:") and len(err.strip().splitlines()) == 1


def test_too_few_walkers_is_a_one_line_error(case, capsys):
    from ahs.cli import main

    rc = main(["sample", str(case[1]), "--walkers", "8"])
    err = capsys.readouterr().err
    assert rc == 2 and "at least 2 * ndim = 14 walkers" in err and len(err.strip().splitlines()) == 1


def test_posterior_config_validates():
    with pytest.raises(ValueError, match="kind"):
        LikelihoodConfig(kind="pixels")
    with pytest.raises(ValueError):
        LikelihoodConfig(temperature=0.0)
    assert PosteriorConfig().sampler.walkers >= 2 * len(NAMES)
    assert isinstance(PosteriorConfig().sampler, SamplerConfig)


def test_bone_length_stats_known_quantiles_and_coverage():
    from ahs.infer.posterior import bone_length_stats

    rng = np.random.default_rng(7)
    L = np.c_[rng.normal(40.0, 2.0, 200_000), rng.normal(20.0, 0.5, 200_000)]
    st = bone_length_stats(L, ["a", "b"], truth_mm=np.array([40.5, 21.0]))
    assert list(st) == ["a", "b"]
    assert st["a"]["mean"] == pytest.approx(40.0, abs=0.02) and st["a"]["sd"] == pytest.approx(2.0, rel=0.01)
    assert st["a"]["q05"] == pytest.approx(40.0 - 1.6449 * 2.0, abs=0.03)
    assert st["a"]["q75"] == pytest.approx(40.0 + 0.6745 * 2.0, abs=0.03)
    assert st["a"]["in50"] and st["a"]["in90"]  # 0.25 sd from the mean
    assert not st["b"]["in50"] and not st["b"]["in90"]  # 2 sd from the mean
    with pytest.raises(ValueError):
        bone_length_stats(L, ["a"])


def test_surface_sd_ply_opens_in_libigl_and_pymeshlab(case, tmp_path):
    """surface_sd.ply: libigl loads it (in a child process: a crash fails the test, not
    pytest); pymeshlab reads the sd as the vertex quality and the face colours."""
    import subprocess
    import sys

    from ahs.infer.posterior import _surface_sd
    from ahs.io.ply import read_ply

    pytest.importorskip("igl")
    pymeshlab = pytest.importorskip("pymeshlab")
    _, _, model, _, params, _ = case
    space = ShapeSpace.around(model, params)
    flat = np.random.default_rng(3).normal(scale=0.02, size=(40, space.ndim))
    p = tmp_path / "surface_sd.ply"
    doc: dict = {}
    _surface_sd(model, space, flat, len(flat), 0, p, doc)  # every draw: the sd is order-free
    tess = model.tessellation(3)
    surf = np.stack([tess.W @ space.core(z) for z in flat])
    sd = 1e3 * np.sqrt(np.mean(np.sum((surf - surf.mean(axis=0)) ** 2, axis=2), axis=0))
    V, F = surf.mean(axis=0), tess.triangles
    assert sd.min() > 0 and doc["surface_sd_mm"]["max"] == pytest.approx(sd.max())

    header = p.read_bytes().split(b"end_header", 1)[0].decode("ascii")
    assert "property float quality" in header and "sd_mm" not in header
    assert "property uchar red" in header.split("element face", 1)[1]  # colours on the faces only

    code = ("import sys, igl\n"
            "V, F = igl.read_triangle_mesh(sys.argv[1])[:2]\n"
            "print(V.shape[0], V.shape[1], F.shape[0], F.shape[1], repr(float(abs(V).max())))\n")
    r = subprocess.run([sys.executable, "-c", code, str(p)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, f"igl.read_triangle_mesh failed ({r.returncode}): {r.stderr[-2000:]}"
    assert "error" not in r.stderr.lower(), r.stderr
    nv, three, nf, three_f, vmax = r.stdout.split()
    assert (int(nv), int(three), int(nf), int(three_f)) == (len(V), 3, len(F), 3)
    assert float(vmax) == pytest.approx(float(np.abs(V).max()), rel=1e-12)

    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(p))
    m = ms.current_mesh()
    assert (m.vertex_number(), m.face_number()) == (len(V), len(F))
    np.testing.assert_allclose(m.vertex_matrix(), V, atol=1e-6)
    np.testing.assert_array_equal(m.face_matrix(), F)
    quality = m.vertex_scalar_array() if hasattr(m, "vertex_scalar_array") else m.vertex_quality_array()
    np.testing.assert_allclose(quality, sd.astype(np.float32), rtol=1e-6)
    assert m.has_face_color() and not m.has_vertex_color()
    ply = read_ply(p)  # ahs's own reader: the same values back
    np.testing.assert_allclose(ply.scalars["quality"], sd, rtol=1e-6)
    np.testing.assert_array_equal(np.round(255 * m.face_color_matrix()[:, :3]), ply.face_colors)
    assert np.all(m.face_color_matrix()[:, 3] == 1.0)
    assert len(np.unique(ply.face_colors, axis=0)) > 10  # the colour map, not one flat colour


def test_result_json_records_the_absolute_sequence_and_sample_runs_from_elsewhere(tmp_path, monkeypatch):
    """``ahs fit seq --out fit`` with relative paths records the sequence's absolute path,
    so ``ahs sample FIT`` works from another folder; a relative path of an earlier
    version is found against the fit folder when it is not there from the current one."""
    from ahs.cli import main
    from ahs.fit.result import read_fit, sequence_path

    proj, elsewhere = tmp_path / "proj", tmp_path / "elsewhere"
    proj.mkdir()
    elsewhere.mkdir()
    monkeypatch.chdir(proj)
    assert main(["simulate", "--out", "seq", "--frames", "2", "--density", "2"]) == 0
    assert main(["fit", "seq", "--out", "fit", "--quiet", "--set", "data.n_points=100", "--set",
                 "correspondence.stages=[{name='pose',unknowns=['theta','corr'],max_iterations=2}]"]) == 0
    rj = proj / "fit" / "result.json"
    recorded = json.loads(rj.read_text())["sequence"]
    assert recorded == str((proj / "seq").resolve()) and Path(recorded).is_absolute()

    monkeypatch.chdir(elsewhere)
    assert read_fit(proj / "fit").sequence == (proj / "seq").resolve()
    assert main(["sample", str(proj / "fit"), "--steps", "30", "--walkers", "16", "--quiet"]) == 0
    assert json.loads((proj / "fit" / "posterior" / "summary.json").read_text())["iterations"] == 30

    # A result of an earlier version: the path as given to ahs fit, relative to its cwd.
    doc = json.loads(rj.read_text())
    doc["sequence"] = "seq"
    rj.write_text(json.dumps(doc))
    assert read_fit(proj / "fit").sequence == (proj / "seq").resolve()  # found beside the fit
    assert main(["sample", str(proj / "fit"), "--steps", "30", "--walkers", "16", "--quiet", "--force"]) == 0
    (elsewhere / "seq").mkdir()  # relative to the current directory, when it is there, first
    assert sequence_path(proj / "fit", "seq") == Path("seq")
    assert sequence_path(proj / "fit", "no/such") == Path("no/such")  # the caller reports it missing
    assert sequence_path(proj / "fit", None) is None and sequence_path(proj / "fit", "") is None
