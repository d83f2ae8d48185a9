"""Every shipped experiment at its smoke size, end to end (simulate, fit, sample,
summary, report); the same study through a Dask LocalCluster; resuming."""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from ahs.study.config import load_experiment
from ahs.api import run_and_report
from ahs.study.runner import run_experiment, study_tasks

REPO = Path(__file__).resolve().parents[2]
SHIPPED = sorted((REPO / "experiments").glob("*.toml"))
EXPECTED = {"quickstart", "fit_comparison", "uncertainty_study", "ablations", "real_sr305", "convergence",
            "personalisation", "real_split_half"}


def _missing_real(path: Path) -> bool:
    """The config names real sequences or folders of them (the keys, not the words in a
    comment) that are not here."""
    doc = tomllib.loads(path.read_text())
    return any(not (path.parent / q).is_dir() for q in (*doc.get("sequences", []), *doc.get("sequences_in", [])))


def _ids(p: Path) -> str:
    return p.stem


def test_the_issue_s_experiments_are_shipped():
    assert EXPECTED <= {p.stem for p in SHIPPED}


@pytest.fixture(scope="module")
def smoke_root(tmp_path_factory):
    return tmp_path_factory.mktemp("smoke")


_RUNS: dict[str, dict] = {}


def _smoke(path: Path, root: Path) -> dict:
    if path.stem not in _RUNS:
        if _missing_real(path):
            pytest.skip("the real frames (../shared/data/real) are not beside this checkout")
        _RUNS[path.stem] = run_and_report(path, smoke=True, outputs=root)
    return _RUNS[path.stem]


@pytest.mark.parametrize("path", SHIPPED, ids=_ids)
def test_every_shipped_experiment_runs_at_its_smoke_size(path, smoke_root):
    cfg = None if _missing_real(path) else load_experiment(path, smoke=True)
    summary = _smoke(path, smoke_root)
    root = smoke_root / f"{path.stem}_smoke"
    assert (root / "config.json").is_file() and (root / "summary.json").is_file()
    cfg_doc = json.loads((root / "config.json").read_text())
    assert cfg_doc["config"]["name"] == path.stem and cfg_doc["versions"]["ahs"]
    assert summary["runs"], "the smoke study summarised no run"
    if cfg.kind == "comparison":
        # Every fit of every method and variant is in the summary, with finite metrics.
        n_fits = sum(1 for t in study_tasks(cfg, root, path.parent) if t.key.startswith("fit "))
        assert len(summary["runs"]) == n_fits
        for r in summary["runs"]:
            assert math.isfinite(r["E_d2m_mm"]) and r["E_d2m_mm"] < 30, r
            assert r["fit_s"] > 0
        methods = {g["method"] for g in summary["by_method"]}
        assert methods == set(cfg.methods)
    index = Path(summary["report"])
    assert index == root / "report" / "index.html" and index.stat().st_size > 10_000


def test_quickstart_samples_and_refines(smoke_root):
    summary = _smoke(REPO / "experiments" / "quickstart.toml", smoke_root)
    root = smoke_root / "quickstart_smoke"
    both = root / "fits" / "s3_left_both"
    res = json.loads((both / "result.json").read_text())
    # "both" refined the study's correspondence fit instead of repeating it.
    assert res["extra"]["init"]["start"].endswith("s3_left_correspondence")
    corr = json.loads((root / "fits" / "s3_left_correspondence" / "result.json").read_text())
    assert res["metrics"]["stages"]["correspondence"]["metrics"]["E_d2m_mm"] == corr["metrics"]["E_d2m_mm"]
    assert (both / "posterior" / "summary.json").is_file()
    assert [r for r in summary["runs"] if r["method"] == "both"][0]["posterior_sd_mm"] > 0


def test_ablation_variants_fit_different_surfaces(smoke_root):
    summary = _smoke(REPO / "experiments" / "ablations.toml", smoke_root)
    root = smoke_root / "ablations_smoke"
    variants = {r["variant"] for r in summary["runs"]}
    assert variants == {"subdivision", "control_mesh", "no_arap", "control_mesh_no_arap"}
    lin = json.loads((root / "fits" / "s301_left_control_mesh" / "result.json").read_text())
    assert lin["config"]["model"]["surface"] == "linear"
    noarap = json.loads((root / "fits" / "s301_left_no_arap" / "result.json").read_text())
    assert noarap["config"]["correspondence"]["energy"]["lambda_core"] == 0.0
    # The control mesh's rest surface is its own triangles: as many as the control mesh
    # times the tessellation's level squared, like the Loop surface, but a different shape.
    a = (root / "fits" / "s301_left_subdivision" / "rest.ply").read_bytes()
    b = (root / "fits" / "s301_left_control_mesh" / "rest.ply").read_bytes()
    assert a != b


def test_calibration_smoke_reports_coverage(smoke_root):
    summary = _smoke(REPO / "experiments" / "uncertainty_study.toml", smoke_root)
    root = smoke_root / "uncertainty_study_smoke"
    assert summary["subjects"] == 1 and (root / "calibration.png").is_file()
    cov = summary["coverage_gaussian"]
    # The smoke fits --method both, which ahs sample calibrates by default.
    assert set(cov) == {"mcmc", "laplace", "calibrated"}
    assert summary["coverage_quantile"]["calibrated"]["in90"] is not None
    for tag in ("mcmc", "laplace", "calibrated"):
        assert cov[tag]["n"] == 6 and 0.0 <= cov[tag]["in90"] <= 1.0
        assert len(cov[tag]["curve"]["coverage"]) == 9 and cov[tag]["sd_factor_for_90"] > 0
    assert summary["bias"]["median_posterior_sd_mm"] > 0
    # Every bone and derived length, scored for each interval kind (held-out protocol).
    assert set(summary["evaluation"]) == {"both"}
    ev = summary["evaluation"]["both"]
    assert ev["calibration"].startswith("default: posterior_calibration_both.json")
    bones = ev["all"]["bones"]
    assert bones["fits"] == 1 and bones["n"] == 20 and ev["all"]["quantities"]["n"] == 6
    for tag in ("mcmc", "laplace", "calibrated", "conformal"):
        cv = bones[tag]["0.9"]["coverage"]
        assert cv["n"] == 20 and 0 <= cv["ci95"][0] <= cv["rate"] <= cv["ci95"][1] <= 1
        assert bones[tag]["0.9"]["median_half_width"] > bones[tag]["0.5"]["median_half_width"] > 0
    assert len(ev["per_bone"]) == 20 and ev["by"] == {}  # one subject, one condition
    assert (root / "held_out_calibration_both.png").is_file()
    html = Path(summary["report"]).read_text()
    assert "Coverage per bone and per derived length" in html and "Clopper-Pearson" in html


def test_personalisation_smoke_fits_held_out_subjects_with_both_simulators(smoke_root):
    summary = _smoke(REPO / "experiments" / "personalisation.toml", smoke_root)
    assert {(r["sequence"], r["simulator"]) for r in summary["runs"]} == {
        ("s200_left_sr300", "template"), ("s200_left_sr300_ref", "reference")}
    assert [(g["method"], g["simulator"]) for g in summary["by_method"]] == [
        ("correspondence", "template"), ("correspondence", "reference")]
    assert all(r["rest_mean_mm"] is not None and isinstance(r["beats_scaled_template"], bool) for r in summary["runs"])
    assert summary["split"] == "test" and 100 not in {r["subject"] for r in summary["runs"]}
    # The per-digit bias: each group's signed digit-length errors, the mean of its fits'.
    for g in summary["by_method"]:
        runs = [r for r in summary["runs"] if (r["method"], r["simulator"]) == (g["method"], g["simulator"])]
        assert list(g["digit_signed_mm"]) == ["thumb", "index", "middle", "ring", "little", "palm"]
        for d, m in g["digit_signed_mm"].items():
            assert m["mean"] == pytest.approx(np.mean([r["digit_signed_mm"][d] for r in runs]))
    html = Path(summary["report"]).read_text()
    assert "Signed digit-length error" in html
    # The share of the proportions recovered: every fit has it (the subjects are drawn), the
    # groups average it, and the report says what it means.
    assert all(r["proportions_recovered"] is not None for r in summary["runs"])
    for g in summary["by_method"]:
        runs = [r for r in summary["runs"] if (r["method"], r["simulator"]) == (g["method"], g["simulator"])]
        assert g["measures"]["proportions_recovered"]["mean"] == pytest.approx(
            np.mean([r["proportions_recovered"] for r in runs]))
    assert "bone proportions recovered" in html and "one minus the share" in html


def test_real_split_half_smoke_compares_the_halves_of_every_real_sequence(smoke_root):
    summary = _smoke(REPO / "experiments" / "real_split_half.toml", smoke_root)
    assert {r["half"] for r in summary["runs"]} == {"even", "odd"}
    assert summary["split_half"] and all(r["rest_distance_mm"] >= 0 and r["bone_diff_max_mm"] >= 0
                                         for r in summary["split_half"])
    html = Path(summary["report"]).read_text()
    assert "Split-half consistency" in html


def test_a_rerun_reuses_every_task_and_gives_the_same_summary(smoke_root, capsys):
    path = REPO / "experiments" / "fit_comparison.toml"
    first = _smoke(path, smoke_root)
    capsys.readouterr()
    again = run_experiment(path, smoke=True, outputs=smoke_root)
    err = capsys.readouterr().err
    assert "tasks done earlier, reused" in err and "finished in" not in err
    assert again["runs"] == first["runs"]


def test_a_changed_config_does_not_reuse_stale_outputs(smoke_root):
    from ahs.errors import InputError

    path = REPO / "experiments" / "fit_comparison.toml"
    _smoke(path, smoke_root)
    with pytest.raises(InputError, match="another config.*fit.data.n_points"):
        run_experiment(path, ["fit.data.n_points=160"], smoke=True, outputs=smoke_root)


def test_the_same_study_through_a_dask_local_cluster_gives_the_same_results(smoke_root, tmp_path):
    distributed = pytest.importorskip("distributed")
    path = REPO / "experiments" / "fit_comparison.toml"
    local = _smoke(path, smoke_root)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        dask = run_experiment(path, smoke=True, outputs=tmp_path, scheduler=cluster.scheduler_address)
    assert len(dask["runs"]) == len(local["runs"]) == 3
    for a, b in zip(local["runs"], dask["runs"]):
        assert (a["fit"], a["method"]) == (b["fit"], b["method"])
        for k in ("E_d2m_mm", "E_m2d_px", "surface_mean_mm", "bone_length_mae_mm", "iterations"):
            assert b[k] == pytest.approx(a[k], rel=1e-9, abs=1e-12), (a["fit"], k)


def test_scheduler_without_dask_is_one_line_naming_the_extra(monkeypatch):
    """Dask is an optional extra (only --scheduler needs it): without it, one line."""
    import sys

    from ahs.errors import InputError
    from ahs.study.runner import make_executor

    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    with pytest.raises(InputError, match=r"--scheduler needs Dask distributed.*ahs\[distributed\]"):
        make_executor("tcp://127.0.0.1:8786", 3)
    ex, close = make_executor(None, 3, jobs=1)  # local studies do not need it
    close()


def test_the_quickstart_report_renders_in_headless_chromium(smoke_root):
    from ahs.report.browser import check_html, find_chromium

    if find_chromium() is None:
        pytest.skip("no chromium (scripts/setup.sh installs Debian's package where it can)")
    summary = _smoke(REPO / "experiments" / "quickstart.toml", smoke_root)
    res = check_html(summary["report"])
    assert res.ok, res
    # Depth comparisons, mesh renders, convergence, the corner plot and the surface sd.
    assert res.images_total >= 10 and res.images_loaded == res.images_total
    assert res.links_total > 5 and not res.broken_links and not res.external_resources


def test_ahs_report_on_bad_inputs_is_one_line_and_writes_nothing(tmp_path, capsys):
    from ahs.cli import main

    (tmp_path / "empty").mkdir()
    (tmp_path / "file.txt").write_text("x")
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "result.json").write_text("{not json")
    for bad, needle in (("missing", "no such folder"), ("empty", "neither a study"),
                        ("file.txt", "not a folder"), ("broken", "unreadable JSON")):
        out = tmp_path / f"rep_{bad}"
        assert main(["report", str(tmp_path / bad), "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("ahs: error:") and needle in err[0], err
        assert bad.split(".")[0] in err[0]
        assert not out.exists()


def test_a_report_combines_a_study_and_a_single_fit(smoke_root, tmp_path):
    from ahs.report.build import build_report

    _smoke(REPO / "experiments" / "fit_comparison.toml", smoke_root)
    root = smoke_root / "fit_comparison_smoke"
    index = build_report([root, root / "fits" / "s201_left_sensor_f3_render"], tmp_path / "r", title="two inputs")
    html = index.read_text()
    assert "Study fit_comparison" in html and "Fit s201_left_sensor_f3_render" in html
    assert html.count("<figure") >= 8 and "Configurations and versions" in html
    # The fit (not sampled) shows its rest surface in the 3D view, plain.
    assert html.count("ahsMeshView(\"") == 1 and "to see its posterior sd on it" in html


def test_the_quickstart_report_shows_the_sampled_hand_in_3d(smoke_root):
    _smoke(REPO / "experiments" / "quickstart.toml", smoke_root)
    html = (smoke_root / "quickstart_smoke" / "report" / "index.html").read_text()
    assert html.count("function ahsMeshView") == 1
    assert html.count("ahsMeshView(\"") >= 1 and "coloured by the posterior standard deviation" in html


def test_fit_start_refuses_a_fit_it_cannot_continue(smoke_root, tmp_path, capsys):
    from ahs.cli import main

    _smoke(REPO / "experiments" / "fit_comparison.toml", smoke_root)
    root = smoke_root / "fit_comparison_smoke"
    seq = root / "sequences" / "s201_left_sensor_f3"
    args = ["fit", str(seq), "--out", str(tmp_path / "f"), "--method", "both",
            "--start", str(root / "fits" / "s201_left_sensor_f3_render")]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "continues a correspondence fit" in err[0], err
    assert not (tmp_path / "f").exists()
