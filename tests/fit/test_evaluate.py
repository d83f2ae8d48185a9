"""``ahs evaluate``: a written fit rescored against its sequence's truth gives what the
fit itself wrote, adds the measures it lacked, and refuses what it cannot score."""

from __future__ import annotations

import json
import shutil

import pytest

from ahs.cli import main
from ahs.fit.run import evaluate_fit, load_fit_config, run_fit
from ahs.sensor.simulate import SimulationSpec, simulate_sequence

QUICK = ["data.n_points=120",
         "correspondence.stages=[{name='pose',unknowns=['theta','corr'],max_iterations=2}]"]


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    root = tmp_path_factory.mktemp("evaluate")
    seq = root / "seq"
    simulate_sequence(seq, SimulationSpec(subject_seed=4, frames=2), quiet=True)
    run_fit(seq, root / "fit", "correspondence", load_fit_config(None, QUICK), quiet=True)
    return seq, root / "fit"


def _gt(fit):
    return json.loads((fit / "result.json").read_text())["metrics"]["gt"]


def test_rescoring_reproduces_the_fits_own_metrics_and_adds_missing_ones(fitted, tmp_path, capsys):
    seq, fit = fitted
    copy = tmp_path / "fit"
    shutil.copytree(fit, copy)
    before = _gt(fit)
    # A fit written before a measure existed: drop it, as an older version wrote it.
    doc = json.loads((copy / "result.json").read_text())
    del doc["metrics"]["gt"]["proportions_recovered"]
    del doc["metrics"]["gt"]["bones"]["proportions"]
    (copy / "result.json").write_text(json.dumps(doc))
    assert main(["evaluate", str(copy), "-q"]) == 0
    after = _gt(copy)
    for k in ("rest_mean_mm", "surface_mean_mm", "bone_length_mae_mm", "scaled_template_rest_mean_mm"):
        assert after[k] == pytest.approx(before[k], rel=1e-9), k
    assert after["proportions_recovered"] == pytest.approx(before["proportions_recovered"], rel=1e-9)
    assert "proportions recovered" in capsys.readouterr().out
    # Everything else is as the fit wrote it.
    doc2 = json.loads((copy / "result.json").read_text())
    assert doc2["parameters"] == doc["parameters"] and doc2["energies"] == doc["energies"]


def test_rescoring_refuses_a_sequence_without_truth_or_with_other_frames(fitted, tmp_path, capsys):
    seq, fit = fitted
    bare = tmp_path / "bare"
    shutil.copytree(seq, bare, ignore=shutil.ignore_patterns("gt"))
    assert main(["evaluate", str(fit), "--seq", str(bare)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "no ground truth" in err and str(bare) in err
    other = tmp_path / "other"
    simulate_sequence(other, SimulationSpec(subject_seed=4, frames=1, frame_step=5), quiet=True)
    with pytest.raises(Exception, match="not in this sequence"):
        evaluate_fit(fit, other, quiet=True)
    assert main(["evaluate", str(tmp_path)]) == 2
    assert "not a fit folder" in capsys.readouterr().err


def test_a_moved_study_finds_its_sequences_and_a_batch_goes_on_past_a_bad_fit(fitted, tmp_path, capsys):
    seq, fit = fitted
    study = tmp_path / "moved_study"
    shutil.copytree(seq, study / "sequences" / "seq")
    shutil.copytree(fit, study / "fits" / "fit")
    doc = json.loads((study / "fits" / "fit" / "result.json").read_text())
    doc["sequence"] = str(tmp_path / "gone" / "sequences" / "seq")  # where the study ran, since moved
    (study / "fits" / "fit" / "result.json").write_text(json.dumps(doc))
    not_a_fit = tmp_path / "empty"
    not_a_fit.mkdir()
    assert main(["evaluate", str(not_a_fit), str(study / "fits" / "fit"), "-q"]) == 2
    cap = capsys.readouterr()
    assert "not a fit folder" in cap.err and cap.err.count("\n") == 1
    assert f"scored {study / 'fits' / 'fit'}" in cap.out
    assert _gt(study / "fits" / "fit")["rest_mean_mm"] == pytest.approx(_gt(fit)["rest_mean_mm"], rel=1e-9)


def test_a_refined_fit_rescores_its_final_stage_and_keeps_the_first(fitted, tmp_path):
    seq, fit = fitted
    both = tmp_path / "both"
    run_fit(seq, both, "both", load_fit_config(None, QUICK + ["render.iterations=1"]), quiet=True, start=fit)
    doc = json.loads((both / "result.json").read_text())
    stages = doc["metrics"]["stages"]
    first = stages["correspondence"]["metrics"]["gt"]
    for where in (doc["metrics"]["gt"], stages["render"]["metrics"]["gt"]):
        del where["proportions_recovered"]
    (both / "result.json").write_text(json.dumps(doc))
    evaluate_fit(both, quiet=True)
    after = json.loads((both / "result.json").read_text())["metrics"]
    assert after["gt"]["proportions_recovered"] is not None
    assert after["stages"]["render"]["metrics"]["gt"] == after["gt"]
    assert after["stages"]["correspondence"]["metrics"]["gt"] == first  # its parameters are not kept
