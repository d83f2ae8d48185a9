"""``kill -9`` during a study and during its sampling, then a rerun: finished tasks are
not redone and the chain continues where it stopped."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np

REPO = Path(__file__).resolve().parents[2]
STEPS = 1500


def _config(tmp: Path) -> Path:
    p = tmp / "interrupt.toml"
    p.write_text(f"""
name = "interrupt"
kind = "comparison"
methods = ["correspondence", "both"]
sample_methods = ["both"]
report = false
[simulate]
subject_seeds = [3]
motion_seed = 3
frames = 3
[fit]
data = {{ n_points = 150 }}
render = {{ iterations = 2 }}
correspondence = {{ stages = [{{ name = "pose", unknowns = ["theta", "corr"], max_iterations = 3 }}] }}
[sample]
sampler = {{ walkers = 16, steps = {STEPS} }}
""")
    return p


def _default_sigint() -> None:
    # A runner that starts the suite in the background (a shell without job control)
    # leaves SIGINT ignored, and an ignored signal stays ignored across exec: the study
    # would never see the Ctrl-C this file sends.  A user's terminal delivers it.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _start(cfg: Path, out: Path) -> subprocess.Popen:
    # A session of its own, so that kill -9 reaches the worker processes too.
    return subprocess.Popen([sys.executable, "-m", "ahs.cli", "run", str(cfg), "--outputs", str(out)],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=_default_sigint)


def _iterations(chain: Path) -> int:
    try:
        with h5py.File(chain, "r", locking=False) as f:
            return int(f["mcmc"].attrs["iteration"])
    except (OSError, KeyError):
        return 0


def _wait(cond, proc: subprocess.Popen, timeout: float = 300.0) -> None:
    t0 = time.monotonic()
    while not cond():
        assert proc.poll() is None, "the study ended before it could be interrupted:\n" + proc.stderr.read()
        assert time.monotonic() - t0 < timeout, "timed out waiting for the study"
        time.sleep(0.1)


def test_kill_9_during_a_study_and_its_sampling_then_resume(tmp_path):
    cfg = _config(tmp_path)
    root = tmp_path / "interrupt"
    corr = root / "fits" / "s3_left_correspondence" / "result.json"
    # The chain grows in the fit's work folder; posterior/ appears, whole, when it is done.
    chain = root / "fits" / "s3_left_both" / ".ahs-posterior.partial" / "chain.h5"
    final = root / "fits" / "s3_left_both" / "posterior" / "chain.h5"

    # 1. Killed after the first fit: the rerun keeps it.
    proc = _start(cfg, tmp_path)
    _wait(corr.is_file, proc)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    stamp = corr.stat().st_mtime_ns

    # 2. Killed in the middle of the chain.
    proc = _start(cfg, tmp_path)
    _wait(lambda: _iterations(chain) >= 200, proc)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert corr.stat().st_mtime_ns == stamp, "the finished correspondence fit was redone"
    n_killed = _iterations(chain)
    assert 200 <= n_killed < STEPS
    assert not final.parent.exists(), "a posterior/ folder before the chain was done"
    with h5py.File(chain, "r", locking=False) as f:
        before = np.array(f["mcmc"]["chain"][:n_killed])

    # 3. The rerun finishes: nothing finished is redone, the chain continues.
    proc = _start(cfg, tmp_path)
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err
    assert "tasks done earlier, reused" in err
    assert "simulate" not in err.split("reused", 1)[1] and "fit s3_left" not in err.split("reused", 1)[1]
    assert corr.stat().st_mtime_ns == stamp
    assert not chain.parent.exists()
    with h5py.File(final, "r") as f:
        assert int(f["mcmc"].attrs["iteration"]) == STEPS
        after = np.array(f["mcmc"]["chain"][:n_killed])
    np.testing.assert_array_equal(after, before)
    assert (root / "fits" / "s3_left_both" / "posterior" / "summary.json").is_file()
    # No temporaries of killed writers are left in the outputs.
    assert not [p for p in root.rglob(".*") if p.name.endswith((".tmp", ".old"))]


def test_ctrl_c_stops_a_study_at_once_with_one_line(tmp_path):
    cfg = _config(tmp_path)
    corr = tmp_path / "interrupt" / "fits" / "s3_left_correspondence" / "result.json"
    proc = _start(cfg, tmp_path)
    _wait(corr.is_file, proc)
    os.killpg(proc.pid, signal.SIGINT)
    t0 = time.monotonic()
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130
    assert time.monotonic() - t0 < 20, "the running tasks were waited for"
    assert "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith("ahs: interrupted")
    assert corr.is_file()
