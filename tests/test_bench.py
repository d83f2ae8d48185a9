"""``ahs bench`` runs and reports what it says (speed itself is not asserted: that is the
benchmark's job, never a test's)."""

from __future__ import annotations

import json


def test_bench_render_reports_frame_iterations_and_bvh_builds(tmp_path):
    from ahs.bench import bench_render

    res = bench_render(strides=(8,), repeats=2, quiet=True)
    row = res["rows"][0]
    assert row["resolution"] == "80x60" and row["jacobian"] == "explicit"
    for key in ("frame_iteration_ms", "frame_iteration_kept_bvh_ms", "bvh_build_ms", "bvh_build_fitter_ms",
                "fit_frame_iteration_ms"):
        assert row[key] > 0, key
    assert row["cull_back_faces"] is True  # the unit is the whole mesh; the fitter's BVH holds half
    assert row["ratio"] == row["frame_iteration_ms"] / row["bvh_build_ms"]
    assert 0 <= row["fit_rebuild_fraction"] <= 1 and row["kept_bvh"] >= 1
    # Several short fits, each of at least one iteration and one evaluation per iteration.
    from ahs.bench import SHORT_FITS

    assert row["fit_runs"] == SHORT_FITS and SHORT_FITS <= row["fit_iterations"] <= row["fit_frame_evaluations"]
    json.dumps(res, allow_nan=False)


def test_bench_sample_reports_evaluations_and_effective_samples(tmp_path, capsys):
    from ahs.cli import main

    out = tmp_path / "b.json"
    assert main(["bench", "sample", "--steps", "60", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["parameters"] == 7 and res["log_prob_evals_per_s"] > 0 and res["ess_per_s"] > 0
    assert "effective samples/s" in capsys.readouterr().out
