"""ahs.infer.diagnostics on chains with a known autocorrelation time (AR(1))."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.signal import lfilter

from ahs.infer import (
    SamplerRun,
    diagnose,
    integrated_autocorr_time,
    posterior_samples,
    summary,
    to_inference_data,
    write_netcdf,
)


def ar1(phis: list[float], steps: int, walkers: int, seed: int) -> np.ndarray:
    """(steps, walkers, len(phis)) stationary AR(1) x_t = phi x_{t-1} + e_t, e ~ N(0, 1).

    Integrated autocorrelation time tau = 1 + 2 sum_k phi^k = (1 + phi) / (1 - phi).
    """
    rng = np.random.default_rng(seed)
    out = np.empty((steps, walkers, len(phis)))
    for d, phi in enumerate(phis):
        e = rng.standard_normal((steps, walkers))
        e[0] /= np.sqrt(1.0 - phi**2)  # start in the stationary distribution
        out[:, :, d] = lfilter([1.0], [1.0, -phi], e, axis=0)
    return out


def fake_run(chain: np.ndarray, acceptance: float = 0.3, names: tuple[str, ...] | None = None,
             path: Path = Path("synthetic.h5")) -> SamplerRun:
    steps, walkers, ndim = chain.shape
    lp = -0.5 * np.sum(chain**2, axis=2)
    return SamplerRun(path=path, names=names or tuple(f"p{i}" for i in range(ndim)), chain=chain,
                      log_prob=lp, acceptance_fraction=np.full(walkers, acceptance), iterations=steps,
                      resumed_from=0, elapsed_s=0.0, n_log_prob_evals=steps * walkers, nan_count=0)


def test_tau_of_ar1() -> None:
    phis = [0.9, 0.5]
    expected = np.array([(1 + p) / (1 - p) for p in phis])  # 19, 3
    tau, long_enough = integrated_autocorr_time(ar1(phis, 20000, 32, seed=0))
    np.testing.assert_allclose(tau, expected, rtol=0.10)
    assert long_enough  # 20000 steps > 50 * 19


def test_tau_never_raises() -> None:
    tau, ok = integrated_autocorr_time(ar1([0.99], 100, 4, seed=1))  # tau = 199 > length
    assert np.isfinite(tau).all() and not ok
    still = np.zeros((50, 4, 1))
    tau, ok = integrated_autocorr_time(still)
    assert np.isnan(tau[0]) and not ok


def test_long_chain_has_no_length_warning() -> None:
    diag = diagnose(fake_run(ar1([0.9, 0.5], 20000, 32, seed=2)))
    assert diag.long_enough and diag.tau_multiple > 50
    assert diag.burn_in == int(np.ceil(2 * diag.tau_max))
    assert diag.thin == max(1, int(np.floor(diag.tau_max / 2)))
    assert not any("tau long" in w for w in diag.warnings), diag.warnings
    # Independent AR(1) walkers: ESS ~ N / tau and R-hat ~ 1.
    n = (20000 - diag.burn_in) * 32
    np.testing.assert_allclose(diag.n_effective, n / np.array([19.0, 3.0]), rtol=0.15)
    assert np.all(np.abs(diag.rhat - 1.0) < 0.01)


def test_short_chain_is_flagged() -> None:
    diag = diagnose(fake_run(ar1([0.9], 300, 32, seed=3), acceptance=0.05))
    assert not diag.long_enough and diag.tau_multiple < 50
    assert any("tau long; at least 50 tau" in w for w in diag.warnings), diag.warnings
    assert any("below 0.1" in w for w in diag.warnings), diag.warnings


def test_summary_is_strict_json_with_ordered_quantiles() -> None:
    chain = ar1([0.9, 0.5], 2000, 16, seed=4)
    chain[:, :, 1] += 3.0
    out = summary(fake_run(chain), diag := diagnose(fake_run(chain)), names=("a", "b"))
    json.dumps(out, allow_nan=False)
    assert out["walkers"] == 16 and out["iterations"] == 2000
    assert out["n_samples"] == len(range(diag.burn_in, 2000, diag.thin)) * 16
    for p in out["parameters"].values():
        assert p["q05"] < p["q50"] < p["q95"]
        assert p["sd"] > 0 and p["ess"] > 0 and p["tau"] > 0
    assert abs(out["parameters"]["b"]["mean"] - 3.0) < 0.3
    # A parameter that never moves: undefined numbers become null, not NaN.
    chain[:, :, 0] = 1.0
    run = fake_run(chain)
    out = summary(run, diagnose(run))
    json.dumps(out, allow_nan=False)
    assert out["parameters"]["p0"]["tau"] is None
    assert any("never moves" in w for w in out["warnings"])


def test_inference_data_netcdf_round_trip(tmp_path: Path) -> None:
    az = pytest.importorskip("arviz")
    run = fake_run(ar1([0.9, 0.5, 0.0], 400, 8, seed=5), names=("kappa", "scale", "z"))
    diag = diagnose(run)
    idata = to_inference_data(run, diag, names=run.names)
    kept = run.chain[diag.burn_in::diag.thin]
    draws = len(kept)
    assert diag.thin > 1 and draws == len(posterior_samples(run, diag)) // 8  # the summary's draws
    assert idata.posterior["kappa"].shape == (8, draws)
    assert idata.sample_stats["lp"].shape == (8, draws)
    out = write_netcdf(idata, tmp_path / "posterior.nc")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["posterior.nc"]  # no temp left over
    back = az.from_netcdf(out)
    for d, name in enumerate(run.names):
        assert back.posterior[name].shape == (8, draws)
        np.testing.assert_array_equal(back.posterior[name].values, kept[:, :, d].T)
    assert int(back.posterior["draw"][0]) == diag.burn_in
    assert int(back.posterior["draw"][1]) == diag.burn_in + diag.thin
    assert back.posterior.attrs["burn_in"] == diag.burn_in and back.posterior.attrs["thin"] == diag.thin
