"""ahs.infer.sampler: correctness against an analytic posterior, kill/resume, guards."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest

from ahs.infer import (
    ChainFileError,
    SamplerConfig,
    diagnose,
    load_chain,
    run_sampler,
)

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]


class LinearGaussian:
    """y = A x + N(0, sigma^2), prior x ~ N(0, tau0^2 I); 3 correlated parameters.

    Posterior: precision P = A^T A / sigma^2 + I / tau0^2, cov = P^-1,
    mean = cov A^T y / sigma^2.  ``delay`` (s) slows every call (kill tests).
    """

    def __init__(self, delay: float = 0.0, seed: int = 1) -> None:
        rng = np.random.default_rng(seed)
        a = rng.normal(size=(20, 3))
        a[:, 1] += 0.8 * a[:, 0]  # correlated posterior
        a[:, 2] *= 0.3  # and badly scaled: exercises affine invariance
        self.a, self.sigma, self.tau0, self.delay = a, 0.5, 2.0, delay
        self.y = a @ np.array([1.0, -0.5, 2.0]) + self.sigma * rng.normal(size=20)
        prec = a.T @ a / self.sigma**2 + np.eye(3) / self.tau0**2
        self.cov = np.linalg.inv(prec)
        self.mean = self.cov @ a.T @ self.y / self.sigma**2
        self.sd = np.sqrt(np.diag(self.cov))

    def __call__(self, x: np.ndarray) -> np.ndarray:  # (n, 3) -> (n,)
        if self.delay:
            time.sleep(self.delay)
        r = self.y - x @ self.a.T
        return -0.5 * np.sum(r**2, axis=1) / self.sigma**2 - 0.5 * np.sum(x**2, axis=1) / self.tau0**2


def quiet(**kw: object) -> SamplerConfig:
    return SamplerConfig(progress=False, **kw)  # type: ignore[arg-type]


# Shared with the child process of the kill test.
KILL_CONFIG = dict(walkers=8, steps=150, seed=11)
KILL_NAMES = ("a", "b", "c")


def test_matches_analytic_posterior(tmp_path: Path) -> None:
    model = LinearGaussian()
    run = run_sampler(model, model.mean + 0.5 * model.sd, model.sd,
                      quiet(walkers=64, steps=1200, seed=3), tmp_path / "chain.h5")
    diag = diagnose(run)
    assert run.iterations == 1200 and run.chain.shape == (1200, 64, 3)
    assert run.log_prob.shape == (1200, 64) and run.acceptance_fraction.shape == (64,)
    assert 0.2 < diag.acceptance_mean < 0.9
    post = run.chain[diag.burn_in:].reshape(-1, 3)
    mcse = model.sd / np.sqrt(diag.n_effective)
    z = (post.mean(axis=0) - model.mean) / mcse
    assert np.all(np.abs(z) < 4.0), z
    # Covariance in correlation units: sampling error ~ sqrt((1 + rho^2) / ESS) ~ 0.03.
    norm = np.sqrt(np.outer(np.diag(model.cov), np.diag(model.cov)))
    err = np.abs(np.cov(post.T) - model.cov) / norm
    assert err.max() < 0.12, err
    # The stored log-probabilities are those of the stored positions.
    np.testing.assert_allclose(run.log_prob[-1], model(run.chain[-1]), rtol=1e-12)
    assert run.n_log_prob_evals == 64 + 1200 * 64  # initial ball + one proposal per walker-step


def test_resume_after_sigkill(tmp_path: Path) -> None:
    path = tmp_path / "killed.h5"
    child = (
        "import sys; sys.path.insert(0, sys.argv[2])\n"
        "from test_sampler import LinearGaussian, KILL_CONFIG, KILL_NAMES\n"
        "from ahs.infer import SamplerConfig, run_sampler\n"
        "m = LinearGaussian(delay=0.02)\n"
        "run_sampler(m, m.mean, m.sd, SamplerConfig(progress=False, **KILL_CONFIG), sys.argv[1],"
        " names=KILL_NAMES)\n"
    )
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-c", child, str(path), str(HERE)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)

    def stored() -> int:  # without HDF5 file locking, so the writer never fails to open it
        try:
            with h5py.File(path, "r", locking=False) as f:
                return int(f["mcmc"].attrs["iteration"])
        except (OSError, KeyError):
            return -1

    try:
        deadline = time.monotonic() + 60.0
        seen = stored()
        while proc.poll() is None and time.monotonic() < deadline and seen < 20:
            time.sleep(0.005)
            seen = stored()
        # Kill right after a step was saved (the child is then asleep in log_prob).
        while proc.poll() is None and time.monotonic() < deadline and stored() == seen:
            time.sleep(0.001)
        assert proc.poll() is None, f"child ended early: {proc.stderr.read().decode()[-2000:]}"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
        proc.stderr.close()
    before = load_chain(path)
    k = before.iterations
    assert 20 <= k < KILL_CONFIG["steps"]

    model = LinearGaussian()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        run = run_sampler(model, model.mean, model.sd, quiet(**KILL_CONFIG), path, names=KILL_NAMES)
    # Resumed where it was killed; or, where the kill landed inside a step's write and
    # left HDF5's metadata unreadable (seen on a loaded machine), restarted from the
    # seed with the damaged file kept beside (test_a_damaged_chain_restarts_...).
    if run.resumed_from == 0:
        assert path.with_name(path.name + ".damaged").is_file()
        assert any("cannot be read back" in str(w.message) for w in caught)
    else:
        assert run.resumed_from == k
    assert run.iterations == KILL_CONFIG["steps"]
    np.testing.assert_array_equal(run.chain[:k], before.chain)
    np.testing.assert_array_equal(run.log_prob[:k], before.log_prob)
    # The random state is restored too: the resumed chain is the uninterrupted one.
    ref = run_sampler(model, model.mean, model.sd, quiet(**KILL_CONFIG), tmp_path / "ref.h5",
                      names=KILL_NAMES)
    np.testing.assert_array_equal(run.chain, ref.chain)
    # A finished file is left alone.
    again = run_sampler(model, model.mean, model.sd, quiet(**KILL_CONFIG), path, names=KILL_NAMES)
    assert again.resumed_from == again.iterations == KILL_CONFIG["steps"]


def test_a_damaged_chain_restarts_from_its_seed_and_is_kept(tmp_path: Path, monkeypatch) -> None:
    # A kill inside emcee's write of a step can leave an attribute unreadable ("Expected
    # global heap object size does not match"): such a file is kept as *.damaged and
    # sampling starts again from the same seed, which gives the same steps.
    import ahs.infer.sampler as S

    model = LinearGaussian()
    cfg = quiet(walkers=8, steps=40, seed=5)
    path = tmp_path / "chain.h5"
    ref = run_sampler(model, model.mean, model.sd, cfg, tmp_path / "ref.h5")
    run_sampler(model, model.mean, model.sd, quiet(walkers=8, steps=20, seed=5), path)
    assert S._damage(path) is None  # an intact file reads back whole
    stored = path.read_bytes()
    monkeypatch.setattr(S, "_damage", lambda p: "OSError: Can't synchronously read data (simulated)")
    with pytest.warns(UserWarning, match="cannot be read back.*kept as chain.h5.damaged"):
        run = run_sampler(model, model.mean, model.sd, cfg, path)
    assert run.resumed_from == 0 and run.iterations == 40
    np.testing.assert_array_equal(run.chain, ref.chain)
    assert (tmp_path / "chain.h5.damaged").read_bytes() == stored  # kept as it was


def test_extend_equals_one_long_run(tmp_path: Path) -> None:
    model = LinearGaussian()
    first = run_sampler(model, model.mean, model.sd, quiet(walkers=8, steps=30, seed=5), tmp_path / "x.h5")
    longer = run_sampler(model, model.mean, model.sd, quiet(walkers=8, steps=60, seed=5), tmp_path / "x.h5")
    straight = run_sampler(model, model.mean, model.sd, quiet(walkers=8, steps=60, seed=5),
                           tmp_path / "y.h5")
    assert first.iterations == 30 and longer.resumed_from == 30 and longer.iterations == 60
    np.testing.assert_array_equal(longer.chain, straight.chain)
    assert longer.n_log_prob_evals == straight.n_log_prob_evals == 8 + 60 * 8


@pytest.mark.parametrize("change", [dict(walkers=10), dict(seed=1)])
def test_refuses_mismatched_resume(tmp_path: Path, change: dict) -> None:
    model = LinearGaussian()
    path = tmp_path / "mismatch.h5"
    base = dict(walkers=8, steps=20, seed=0)
    run_sampler(model, model.mean, model.sd, quiet(**base), path)
    with pytest.raises(ValueError, match="mismatch.h5") as err:
        run_sampler(model, model.mean, model.sd, quiet(**{**base, "steps": 40, **change}), path)
    assert next(iter(change)) in str(err.value)
    with pytest.raises(ValueError, match="mismatch.h5.*names"):
        run_sampler(model, model.mean, model.sd, quiet(**{**base, "steps": 40}), path,
                    names=("p", "q", "r"))
    with pytest.raises(ValueError, match="mismatch.h5.*ndim"):
        run_sampler(lambda x: -0.5 * np.sum(x**2, axis=1), np.zeros(2), 1.0,
                    quiet(**{**base, "steps": 40}), path)
    assert load_chain(path).iterations == 20  # untouched


def test_refuses_non_hdf5_file(tmp_path: Path) -> None:
    path = tmp_path / "notes.h5"
    path.write_text("not a chain")
    with pytest.raises(ChainFileError, match="notes.h5"):
        run_sampler(lambda x: -0.5 * np.sum(x**2, axis=1), np.zeros(2), 1.0, quiet(walkers=4, steps=5), path)
    assert path.read_text() == "not a chain"


def test_nan_is_minus_inf_and_counted(tmp_path: Path) -> None:
    seen = {"nan": 0}

    def log_prob(x: np.ndarray) -> np.ndarray:  # unit Gaussian, NaN outside x0 < 0.8
        lp = -0.5 * np.sum(x**2, axis=1)
        bad = x[:, 0] > 0.8
        seen["nan"] += int(bad.sum())
        return np.where(bad, np.nan, lp)

    with pytest.warns(RuntimeWarning, match="NaN"):
        run = run_sampler(log_prob, np.zeros(2), np.ones(2), quiet(walkers=8, steps=200, seed=2),
                          tmp_path / "nan.h5")
    assert run.nan_count == seen["nan"] > 0
    assert np.all(run.chain[..., 0] <= 0.8)
    assert np.all(np.isfinite(run.log_prob))
    assert load_chain(tmp_path / "nan.h5").nan_count == run.nan_count
    assert any("NaN" in w for w in diagnose(run).warnings)


def test_scalar_log_prob_and_plus_inf(tmp_path: Path) -> None:
    run = run_sampler(lambda x: -0.5 * float(x @ x), np.zeros(2), 1.0, quiet(walkers=4, steps=10),
                      tmp_path / "scalar.h5", vectorize=False)
    assert run.chain.shape == (10, 4, 2) and run.n_log_prob_evals == 4 + 10 * 4
    with pytest.raises(ValueError, match=r"\+inf"):
        run_sampler(lambda x: np.full(len(x), np.inf), np.zeros(2), 1.0, quiet(walkers=4, steps=10),
                    tmp_path / "inf.h5")


def test_reproducible(tmp_path: Path) -> None:
    model = LinearGaussian()
    cfg = quiet(walkers=8, steps=40, seed=7)
    a = run_sampler(model, model.mean, model.sd, cfg, tmp_path / "a.h5")
    b = run_sampler(model, model.mean, model.sd, cfg, tmp_path / "b.h5")
    c = run_sampler(model, model.mean, model.sd, quiet(walkers=8, steps=40, seed=8), tmp_path / "c.h5")
    np.testing.assert_array_equal(a.chain, b.chain)
    np.testing.assert_array_equal(a.log_prob, b.log_prob)
    assert not np.array_equal(a.chain, c.chain)
    with h5py.File(tmp_path / "a.h5", "r") as f:
        assert (f.attrs["walkers"], f.attrs["ndim"], f.attrs["seed"]) == (8, 3, 7)
        assert f.attrs["names"] == '["theta_0", "theta_1", "theta_2"]'


def test_progress(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = lambda x: -0.5 * np.sum(x**2, axis=1)  # noqa: E731
    run_sampler(f, np.zeros(2), 1.0, SamplerConfig(walkers=4, steps=20), tmp_path / "p.h5")
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 10 and "20/20" in lines[-1]
    calls: list[tuple[int, int]] = []
    run_sampler(f, np.zeros(2), 1.0, SamplerConfig(walkers=4, steps=25), tmp_path / "p.h5",
                progress_callback=lambda i, n: calls.append((i, n)))
    assert calls == [(21, 25), (24, 25), (25, 25)]  # every ceil(25 / 10) = 3 steps, from 20
    run_sampler(f, np.zeros(2), 1.0, quiet(walkers=4, steps=20), tmp_path / "q.h5")
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize("kw", [dict(walkers=7), dict(walkers=0), dict(steps=0), dict(seed=-1),
                                dict(init_scale=0.0), dict(init_scale=float("nan")),
                                dict(min_tau_multiple=-1.0), dict(thin_rule="sqrt"),
                                dict(walkers=8.0), dict(progress=1)])
def test_config_validation(kw: dict) -> None:
    with pytest.raises(ValueError, match="SamplerConfig"):
        SamplerConfig(**kw)


def test_walkers_vs_ndim(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="2 \\* ndim = 8"):
        run_sampler(lambda x: -0.5 * np.sum(x**2, axis=1), np.zeros(4), 1.0, quiet(walkers=6, steps=5),
                    tmp_path / "w.h5")
    assert not (tmp_path / "w.h5").exists()


def test_chain_file_opens_with_emcee_defaults(tmp_path: Path) -> None:
    """emcee's own reader, with its default group name, opens the chain file as it is."""
    import emcee

    model = LinearGaussian()
    p = tmp_path / "chain.h5"
    run = run_sampler(model, model.mean, model.sd, quiet(walkers=8, steps=30, seed=5), p)
    be = emcee.backends.HDFBackend(str(p), read_only=True)  # name="mcmc", emcee's default
    assert be.iteration == 30
    assert be.get_chain().shape == (30, 8, 3)
    np.testing.assert_array_equal(be.get_chain(), run.chain)
    np.testing.assert_array_equal(be.get_log_prob(), run.log_prob)
    np.testing.assert_allclose(be.accepted / be.iteration, run.acceptance_fraction)


def test_legacy_chain_group_is_read_and_resumed(tmp_path: Path) -> None:
    """A file of an earlier version (the group named "chain") is read as it is and, when
    resumed, continues the same chain in the group "mcmc"; no step is lost."""
    import emcee

    model = LinearGaussian()
    cfg20, cfg40 = quiet(walkers=8, steps=20, seed=9), quiet(walkers=8, steps=40, seed=9)
    p = tmp_path / "old.h5"
    run_sampler(model, model.mean, model.sd, cfg20, p)
    with h5py.File(p, "a") as f:  # the layout written before: group "chain"
        f.move("mcmc", "chain")
    old = load_chain(p)
    assert old.iterations == 20 and old.chain.shape == (20, 8, 3)
    run = run_sampler(model, model.mean, model.sd, cfg40, p)
    assert run.resumed_from == 20 and run.iterations == 40
    np.testing.assert_array_equal(run.chain[:20], old.chain)
    ref = run_sampler(model, model.mean, model.sd, cfg40, tmp_path / "ref.h5")
    np.testing.assert_array_equal(run.chain, ref.chain)  # the resumed chain is the uninterrupted one
    with h5py.File(p, "r") as f:
        assert "mcmc" in f and "chain" not in f
    be = emcee.backends.HDFBackend(str(p), read_only=True)
    assert be.iteration == 40 and be.get_chain().shape == (40, 8, 3)
