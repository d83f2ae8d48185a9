"""Calibration of intervals on a case with a known answer.

A linear-Gaussian model with a known misspecification: subject j has a true length
x_j; its data are ``y_jk = x_j + delta_j + eps_jk`` with a per-subject offset
``delta_j ~ N(b, tau^2)`` (what a fit gets wrong the same way in every frame) that the
model leaves out, and sensor noise ``eps ~ N(0, sigma^2)`` that it knows.  The model's
posterior (flat prior) is ``N(mean(y_j), sigma^2 / K)``: its intervals are too narrow and
off-centre by b.  The discrepancy calibration learnt on training subjects must recover
``(b, tau)`` and cover at the nominal rate on other subjects; the split-conformal
multiplier must cover at least at the nominal rate.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import stats

from ahs.infer import calibration as cal

SIGMA, K, B, TAU = 2.0, 25, 0.7, 1.2  # posterior sd sigma / sqrt(K) = 0.4, as a bone's


def _subjects(rng, n):
    x = rng.normal(70.0, 8.0, n)
    delta = rng.normal(B, TAU, n)
    y = x[:, None] + delta[:, None] + rng.normal(0.0, SIGMA, (n, K))
    return y.mean(axis=1), np.full(n, SIGMA / np.sqrt(K)), x


def test_the_raw_posterior_of_a_misspecified_model_under_covers(rng):
    m, s, x = _subjects(rng, 2000)
    z = stats.norm.ppf(0.95)
    c = cal.coverage(m - z * s, m + z * s, x)
    assert c.rate < 0.45  # the known answer: P(|N(b, tau^2 + s^2)| < z s) ~ 0.36


def test_the_discrepancy_fit_recovers_the_left_out_offset(rng):
    m, s, x = _subjects(rng, 4000)
    d = cal.fit_discrepancy(m - x, s)
    beta, sig = d.of("anything")  # unknown group: the pooled values
    assert beta == pytest.approx(B, abs=0.06)
    assert sig == pytest.approx(TAU, rel=0.05)


@pytest.mark.parametrize("level", [0.5, 0.9])
def test_calibrated_intervals_cover_held_out_subjects_at_the_nominal_rate(rng, level):
    m, s, x = _subjects(rng, 300)  # training subjects
    d = cal.fit_discrepancy(m - x, s)
    mt, st, xt = _subjects(rng, 3000)  # held-out subjects
    _, _, lo, hi = cal.discrepancy_interval(mt, st, d, ["all"] * len(mt), level)
    c = cal.coverage(lo, hi, xt)
    # binomial sd at n = 3000 is <= 0.009; the learnt (b, tau) add a little.
    assert abs(c.rate - level) < 0.035
    assert c.lo <= c.rate <= c.hi


def test_groups_are_learnt_on_their_own_and_small_ones_pool(rng):
    m1, s1, x1 = _subjects(rng, 400)
    e2 = rng.normal(-2.0, 0.3, 400)  # another group: biased the other way, sharp
    e = np.concatenate([m1 - x1, e2, rng.normal(0, 1, 3)])
    s = np.concatenate([s1, np.full(400, 0.1), np.full(3, 0.1)])
    g = ["a"] * 400 + ["b"] * 400 + ["tiny"] * 3
    d = cal.fit_discrepancy(e, s, g)
    assert d.of("a")[0] == pytest.approx(B, abs=0.2) and d.of("a")[1] == pytest.approx(TAU, rel=0.12)
    assert d.of("b")[0] == pytest.approx(-2.0, abs=0.05)
    assert d.of("b")[1] == pytest.approx(np.sqrt(0.3**2 - 0.1**2), rel=0.15)
    assert d.of("tiny") == d.of("all") and d.n["tiny"] == 3


def test_a_well_specified_model_learns_no_discrepancy(rng):
    s = np.full(2000, 0.4)
    e = rng.normal(0.0, 0.4, 2000)
    d = cal.fit_discrepancy(e, s, with_bias=False)
    assert d.of("all")[0] == 0.0
    # sigma^2 estimates the excess variance, 0 +- 0.16 sqrt(2 / 2000) = 0.005 here:
    # sigma below 0.12 (3 standard errors), the total sd within 2 % of the truth.
    assert d.of("all")[1] < 0.12
    assert np.hypot(0.4, d.of("all")[1]) == pytest.approx(0.4, rel=0.02)


def test_the_conformal_multiplier_covers_at_least_the_level(rng):
    m, s, x = _subjects(rng, 200)
    q = cal.conformal_factor(np.abs(m - x) / s, 0.9)
    hits = []
    for _ in range(20):
        mt, st, xt = _subjects(rng, 500)
        hits.append(cal.coverage(mt - q * st, mt + q * st, xt).rate)
    assert np.mean(hits) >= 0.9 - 0.01  # marginal guarantee, averaged over test sets
    assert np.mean(hits) <= 0.9 + 1.0 / 201 + 0.02


def test_conformal_needs_enough_cases_for_the_level():
    assert cal.conformal_factor(np.arange(5.0), 0.9) == np.inf  # ceil(6 * 0.9) = 6 > 5
    assert cal.conformal_factor(np.arange(1.0, 11.0), 0.5) == 6.0  # ceil(11 * 0.5) = 6th


def test_coverage_has_an_exact_binomial_interval():
    c = cal.coverage(np.zeros(10), np.ones(10), np.r_[np.full(9, 0.5), 2.0])
    assert (c.hits, c.n, c.rate) == (9, 10, 0.9)
    ci = stats.binomtest(9, 10).proportion_ci(method="exact")
    assert (c.lo, c.hi) == pytest.approx((ci.low, ci.high))


def test_the_interval_score_is_width_plus_the_weighted_miss():
    s = cal.interval_score([0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.5, -1.0, 3.0], 0.9)
    np.testing.assert_allclose(s, [1.0, 1.0 + 20.0, 1.0 + 40.0])


def test_pit_is_uniform_for_calibrated_predictions(rng):
    x = rng.normal(0, 1, 5000)
    c = x + rng.normal(0, 1, 5000)
    u = cal.pit(c, np.ones(5000), x)
    assert stats.kstest(u, "uniform").pvalue > 1e-3 or abs(np.mean(u) - 0.5) < 0.02
    u_over = cal.pit(c, np.full(5000, 0.3), x)  # over-confident: mass at 0 and 1
    assert np.mean((u_over < 0.05) | (u_over > 0.95)) > 0.4


def test_a_discrepancy_round_trips_through_json_and_bad_files_are_refused(rng):
    m, s, x = _subjects(rng, 100)
    d = cal.fit_discrepancy(m - x, s, ["a"] * 50 + ["b"] * 50, note="unit test")
    back = cal.Discrepancy.from_dict(json.loads(json.dumps(d.to_dict())))
    assert back == d
    for bad in ({"method": "other"}, {"method": "discrepancy", "bias": {"all": 0}, "sd": {"all": -1}},
                {"method": "discrepancy", "bias": {"all": 0}, "sd": {"x": 1}},
                {"method": "discrepancy", "bias": {"all": float("nan")}, "sd": {"all": 1}},
                {"method": "discrepancy", "bias": {"a": 0}, "sd": {"a": 1}, "default": "all"}):
        with pytest.raises(ValueError):
            cal.Discrepancy.from_dict(bad)


def test_bad_training_cases_are_refused():
    with pytest.raises(ValueError, match="at least"):
        cal.fit_discrepancy(np.zeros(3), np.ones(3))
    with pytest.raises(ValueError, match="positive"):
        cal.fit_discrepancy(np.zeros(10), np.zeros(10))
    with pytest.raises(ValueError, match="differ"):
        cal.fit_discrepancy(np.zeros(10), np.ones(9))


# -- the posterior's calibration file and the commands ---------------------------------------------
BONES = ("wrist", "metacarpal2", "finger2-1", "finger2-2")


def _fake_fits(root, rng, n_fits, side="L"):
    """Sampled fits as ``ahs sample`` leaves them (posterior/summary.json with the truth),
    their errors from the known-answer model (bias B, discrepancy TAU)."""
    for i in range(n_fits):
        post = root / f"s{i:03d}_{side}" / "posterior"
        post.mkdir(parents=True)
        bones, qs = {}, {}
        for b in BONES:
            t = rng.normal(40.0, 5.0)
            m = t + rng.normal(B, TAU) + rng.normal(0, 0.1)
            e = cal.gaussian_stats(m, 0.1) | {"truth": t}
            bones[f"{b}.{side}"] = e
        t = rng.normal(70.0, 5.0)
        m = t + rng.normal(-B, TAU)
        qs["digit2_mm"] = {"mcmc": cal.gaussian_stats(m, 0.3), "laplace": cal.gaussian_stats(m, 0.3), "truth": t}
        (post / "summary.json").write_text(json.dumps({"bone_lengths_mm": bones, "bone_lengths_mm_laplace": bones,
                                                       "quantities": qs}))
        (post.parent / "result.json").write_text(json.dumps({"method": "both"}))


def test_learn_and_check_through_the_commands(tmp_path, rng, capsys):
    from ahs.cli import main

    _fake_fits(tmp_path / "train", rng, 60)
    _fake_fits(tmp_path / "test", rng, 150, side="R")  # the other hand: groups drop the side
    out = tmp_path / "cal.json"
    assert main(["calibrate", "learn", str(tmp_path / "train"), "--out", str(out), "--note", "unit"]) == 0
    c = cal.read_calibration(out)
    assert c.bones.of("finger2-1")[0] == pytest.approx(B, abs=0.45)
    assert c.quantities.of("digit2_mm")[0] == pytest.approx(-B, abs=0.45)
    assert c.source["note"] == "unit" and len(c.source["fits"]) == 60 and c.source["method"] == "both"
    report = tmp_path / "check.json"
    assert main(["calibrate", "check", str(tmp_path / "test"), "--calibration", str(out), "--json", str(report)]) == 0
    res = json.loads(report.read_text())["results"]
    bones = res["bones"]
    assert bones["n"] == 600 and bones["fits"] == 150
    assert bones["mcmc"]["0.9"]["coverage"]["rate"] < 0.3  # the raw posterior knows only its 0.1 mm
    for meth in ("calibrated", "conformal"):
        for lv in ("0.5", "0.9"):
            assert abs(bones[meth][lv]["coverage"]["rate"] - float(lv)) < 0.08, (meth, lv)
    assert sum(bones["calibrated"]["pit_hist"]) == 600
    # The raw posterior's PIT piles up at the ends (over-confident), the calibrated one is
    # flat; their curves say the same at every level.
    h = bones["mcmc"]["pit_hist"]
    assert sum(h) == 600 and h[0] + h[-1] > 0.5 * 600
    assert max(bones["calibrated"]["pit_hist"]) < 2.0 * 60
    assert bones["calibrated"]["curve"]["levels"] == list(cal.CURVE_LEVELS)
    for lv, got in zip(cal.CURVE_LEVELS, bones["calibrated"]["curve"]["coverage"]):
        assert abs(got - lv) < 0.08, lv
    assert all(got < lv for lv, got in zip(cal.CURVE_LEVELS, bones["mcmc"]["curve"]["coverage"]))
    assert "curve" not in bones["conformal"]  # defined at the learnt levels only
    text = capsys.readouterr().out
    assert "calibrated" in text and "conformal" in text
    # The file is ahs's: replaced only with --force; a foreign file never.
    assert main(["calibrate", "learn", str(tmp_path / "train"), "--out", str(out)]) == 2
    assert main(["calibrate", "learn", str(tmp_path / "train"), "--out", str(out), "--force"]) == 0
    foreign = tmp_path / "notes.json"
    foreign.write_text("{}")
    assert main(["calibrate", "learn", str(tmp_path / "train"), "--out", str(foreign), "--force"]) == 2
    assert foreign.read_text() == "{}"


def test_bad_inputs_are_one_line_errors(tmp_path, capsys):
    from ahs.cli import main

    (tmp_path / "empty").mkdir()
    assert main(["calibrate", "learn", str(tmp_path / "empty"), "--out", str(tmp_path / "c.json")]) == 2
    assert "no sampled fit with ground truth" in capsys.readouterr().err
    assert not (tmp_path / "c.json").exists()
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "ahs-posterior-calibration", "bones": {}}')
    assert main(["calibrate", "check", str(tmp_path), "--calibration", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("ahs: error:") and str(bad) in err and len(err.splitlines()) == 1


def test_the_shipped_calibration_is_valid_and_says_where_it_was_learnt():
    c = cal.read_calibration(cal.default_calibration_path("both"))
    assert c.source.get("note") and c.source.get("fits") and c.source.get("method") == "both"
    assert all(s >= 0 for s in c.bones.sd.values()) and "all" in c.bones.sd and "all" in c.quantities.sd
    assert set(c.conformal) == {"bones", "quantities"}


def test_apply_calibration_keeps_the_posterior_beside_the_calibrated_lengths():
    from ahs.infer.posterior import apply_calibration

    d = cal.Discrepancy({"all": 0.5, "finger2-1": 1.0}, {"all": 2.0, "finger2-1": 1.0})
    q = cal.Discrepancy({"all": -1.0}, {"all": 3.0})
    pc = cal.PosteriorCalibration(d, q, {"bones": {"0.9": 1.7}, "quantities": {"0.9": 1.6}}, {"note": "t"})
    doc = {"bone_lengths_mm": {"finger2-1.R": cal.gaussian_stats(40.0, 0.3) | {"truth": 38.5},
                               "wrist.R": cal.gaussian_stats(30.0, 0.4)},
           "quantities": {"digit2_mm": {"mcmc": cal.gaussian_stats(70.0, 0.4), "truth": 80.0}}}
    raw = json.loads(json.dumps(doc["bone_lengths_mm"]))
    apply_calibration(doc, pc, "here")
    assert doc["bone_lengths_mm_posterior"] == raw
    f = doc["bone_lengths_mm"]["finger2-1.R"]
    assert f["mean"] == pytest.approx(39.0) and f["sd"] == pytest.approx(np.hypot(0.3, 1.0))
    assert f["in90"] and f["truth"] == 38.5
    w = doc["bone_lengths_mm"]["wrist.R"]
    assert w["mean"] == pytest.approx(29.5) and w["sd"] == pytest.approx(np.hypot(0.4, 2.0)) and "truth" not in w
    dq = doc["quantities"]["digit2_mm"]["calibrated"]
    assert dq["mean"] == pytest.approx(71.0) and not dq["in90"]  # 80 is 3 sd off
    assert doc["calibration"]["file"] == "here" and doc["calibration"]["source"] == {"note": "t"}


def test_bone_groups_by_bone_kind_and_all():
    assert cal.bone_group("finger2-1.L") == cal.bone_group("finger2-1.R") == "finger2-1"
    assert cal.bone_group("finger3-2.R", "kind") == "phalanx-2"
    assert cal.bone_group("finger1-3.L", "kind") == "thumb-3"
    assert cal.bone_group("metacarpal4.R", "kind") == "metacarpal"
    assert cal.bone_group("wrist.L", "kind") == "wrist"
    assert cal.bone_group("wrist.L", "all") == "all"
    with pytest.raises(ValueError):
        cal.bone_group("wrist.L", "digit")
