"""``ahs bench fit`` runs real fits and reports what their ``result.json`` says (speed
itself is not asserted: that is the benchmark's job, never a test's).  Kept small: two
short reference sequences (2 and 1 frames), 100 points per frame, 2 + 2 LM iterations."""

from __future__ import annotations

import json
import math
from collections import Counter

import pytest

TINY = ["--set", "data.n_points=100",
        "--set", ("correspondence.stages=[{name='pose',unknowns=['theta','corr'],max_iterations=2},"
                  "{name='shape',unknowns=['core','kappa','theta','inst','corr'],max_iterations=2}]")]


def test_bench_fit_reports_wall_stages_iterations_and_accuracy(tmp_path, capsys):
    from ahs.bench import BENCH_FORMAT, FIT_ACCURACY
    from ahs.cli import main

    out, keep = tmp_path / "bench.json", tmp_path / "work"
    rc = main(["bench", "fit", "--frames", "1", "2", "--method", "correspondence", *TINY,
               "--keep", str(keep), "--json", str(out)])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    res = json.loads(out.read_text())
    assert res["format"] == BENCH_FORMAT and res["method"] == "correspondence"
    assert res["simulator"] == "reference" and res["resolution"] == "640x480" and res["sensor"] == "sr300"
    assert res["frames"] == [2, 1] and [r["frames"] for r in res["runs"]] == [2, 1]  # the larger first
    assert res["cores"] >= 1 and res["variant"] and res["device"]

    for run in res["runs"]:
        n = run["frames"]
        params = json.loads((keep / f"seq_{n}" / "gt" / "params.json").read_text())
        assert params["simulator"] == "reference"
        doc = json.loads((keep / f"fit_{n}" / "result.json").read_text())
        assert doc["stems"] and len(doc["stems"]) == n
        assert run["wall_s"] > 0 and run["simulate_s"] > 0
        assert run["fit_s"] == doc["timings"]["fit_s"] > 0
        # Stages: the plain stage totals and the run's own timings, nothing invented.
        assert {"prepare_s", "init_s", "stage_pose", "stage_shape", "metrics_s"} <= set(run["stages"])
        assert not any(k.startswith("render") for k in run["stages"])
        for k, v in run["stages"].items():
            assert v == doc["timings"][k] and v >= 0
        assert run["write_s"] > 0 and run["gt_evaluation_s"] > 0
        assert run["other_s"] >= 0  # the stages, writing and evaluation are disjoint parts of the wall time
        # Iterations: the history's entries by stage; time per iteration from the stage's total.
        # A stage's second run ("pose:no_silhouette", the pose hypotheses) counts as its own.
        assert "pose:no_silhouette" in {h["stage"] for h in doc["history"]}
        counts = Counter(h["stage"].split(":", 1)[0] for h in doc["history"])
        assert run["iterations"] == dict(counts) and set(counts) == {"pose", "shape"}
        assert sum(run["iterations"].values()) == len(doc["history"])
        for stage, k in counts.items():
            assert run["per_iteration_ms"][stage] == pytest.approx(1e3 * doc["timings"][f"stage_{stage}"] / k)
        # The breakdown is whatever the fitter recorded (None where it records nothing).
        assert set(run["breakdown"]) == {"pose", "shape"}
        for stage, parts in run["breakdown"].items():
            assert set(parts) == {"evaluate", "solve", "reproject"}
            for part, v in parts.items():
                assert v == doc["timings"].get(f"stage_{stage}_{part}_s")
        # Accuracy: present, finite, and what metrics.gt says.
        gt = doc["metrics"]["gt"]
        assert set(run["accuracy"]) == set(FIT_ACCURACY)
        for k, v in run["accuracy"].items():
            assert v == gt[k], k
            if k == "beats_scaled_template":
                assert isinstance(v, bool)
            else:
                assert isinstance(v, float) and math.isfinite(v), k
        for k in ("rest_mean_mm", "scaled_template_rest_mean_mm", "bone_length_mae_mm", "surface_mean_mm"):
            assert run["accuracy"][k] > 0, k

    a, b = res["runs"]
    assert res["ratio"] == a["wall_s"] / b["wall_s"]
    assert res["ratio_frames"] == [2, 1] and res["frame_ratio"] == 2.0
    assert res["fit_ratio"] == a["fit_s"] / b["fit_s"]
    assert set(res["per_iteration_ratio"]) == {"pose", "shape"}

    assert "ahs bench fit: simulating 2 frames" in cap.err and "ahs bench fit: fitting 1 frame (correspondence)" in cap.err
    table = cap.out
    for text in ("whole fit (wall)", "2 frames", "1 frame", "stage_pose", "stage_shape", "LM iterations",
                 "stage_pose_evaluate_s", "rest_mean_mm", "surface_mean_mm", "beats_scaled_template",
                 "wall(2 frames) / wall(1 frame) = "):
        assert text in table, text
    assert f"{res['ratio']:.2f} (frames 2.00)" in table


def test_the_render_frame_iteration_comes_from_the_fits_lm_counters():
    from ahs.bench import _render_frames

    doc = {"stems": ["a", "b"], "extra": {"render": {
        "iterations": 4, "lm_frame_s": 0.2, "lm_renders": 8, "lm_bvh_rebuilds": 2, "renders": 10,
        "bvh_rebuilds": 4, "triangles": 100, "resolution": [120, 160]}}}
    rf = _render_frames(doc)
    assert rf["frame_iteration_ms"] == pytest.approx(25.0)  # 0.2 s over 4 iterations x 2 frames
    assert rf["rebuild_fraction"] == 0.25  # of the LM's renders, not the start's
    # A fit without a render stage, or written before the counters: nothing invented.
    assert _render_frames({"stems": ["a"], "extra": {}}) is None
    assert _render_frames({"stems": ["a"], "extra": {"render": {"iterations": 3, "renders": 5}}}) is None


def test_bench_fit_refuses_before_any_work(tmp_path, capsys):
    from ahs.cli import main

    mine = tmp_path / "notes.json"
    mine.write_text('{"my": "numbers"}')
    for force in ([], ["--force"]):
        assert main(["bench", "fit", "--frames", "1", "--json", str(mine), *force]) == 2
        err = capsys.readouterr().err
        assert "was not written by ahs" in err and "ahs bench fit:" not in err
    assert mine.read_text() == '{"my": "numbers"}'

    full = tmp_path / "full"
    full.mkdir()
    (full / "x.txt").write_text("x")
    for argv, says in ((["--frames", "0"], "--frames"),
                       (["--set", "data.n_points=3"], "data.n_points"),
                       (["--subject-seed", "-1"], "subject_seed"),
                       (["--keep", str(full)], "--keep")):
        assert main(["bench", "fit", *argv]) == 2, argv
        err = capsys.readouterr().err
        assert says in err and "ahs bench fit:" not in err, err
    assert (full / "x.txt").read_text() == "x" and sorted(p.name for p in full.iterdir()) == ["x.txt"]
