"""The Python API (ahs.api, importable from ahs): the README's example runs, a fit
from arrays is the fit of the same frames from a folder, and bad input is one InputError."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

import ahs
from ahs.errors import InputError

QUICK = ["data.n_points=100", "correspondence.stages=[{name='pose',unknowns=['theta','corr'],max_iterations=2}]"]


def test_every_name_resolves_and_import_stays_light():
    for name in ahs.__all__:
        assert getattr(ahs, name) is not None, name
    with pytest.raises(AttributeError):
        ahs.no_such_function  # noqa: B018
    # `import ahs` loads neither the fitters nor Mitsuba until a function is used.
    code = "import sys, ahs; print(any(m.startswith(('ahs.fit', 'mitsuba')) for m in sys.modules))"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip() == "False"


def test_import_shortens_openblas_spin_and_keeps_a_users_value():
    """``import ahs`` before numpy sets OpenBLAS's idle-thread timeout (see ahs/__init__),
    and never replaces a value the user set."""
    import os

    code = "import os, ahs, numpy; print(os.environ.get('OPENBLAS_THREAD_TIMEOUT'))"
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_THREAD_TIMEOUT"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert out.stdout.strip() == "4", out.stderr
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={**env, "OPENBLAS_THREAD_TIMEOUT": "20"})
    assert out.stdout.strip() == "20", out.stderr
    assert "_os" not in dir(ahs)


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    root = tmp_path_factory.mktemp("api")
    return ahs.simulate_sequence(root / "seq", subject_seed=3, frames=2, density=2)


# QUICK's few iterations do not explain the data (the poor-fit warning says so, rightly);
# what is tested is that both paths give the same fit.
@pytest.mark.filterwarnings("ignore:.*the fitted hand is .* from the hand points:UserWarning")
def test_fit_from_arrays_is_the_fit_from_the_folder(seq, tmp_path):
    a = ahs.fit_sequence(seq, tmp_path / "fit", method="correspondence", overrides=QUICK)
    s = ahs.read_sequence(seq)
    b = ahs.fit_depth(s.depth_m, s.intrinsics, method="correspondence", stems=s.stems, overrides=QUICK)
    assert b.path is None and b.sequence is None and b.stems == a.stems
    assert np.array_equal(a.params.kappa, b.params.kappa) and np.array_equal(a.params.theta, b.params.theta)
    assert np.array_equal(a.rest[0], b.rest[0])
    assert a.metrics["E_d2m_mm"] == b.metrics["E_d2m_mm"] and "gt" in a.metrics and "gt" not in b.metrics
    # Kept where asked, with the contract's files.
    c = ahs.fit_depth(s.depth_m[:1], s.intrinsics, method="correspondence", overrides=QUICK, out=tmp_path / "kept")
    assert c.path == tmp_path / "kept" and c.stems == ("000",)
    assert {"result.json", "rest.ply", "control.ply", "model.glb", "joints.json"} <= {p.name for p in c.path.iterdir()}


def test_bad_arrays_are_one_input_error(seq):
    s = ahs.read_sequence(seq)
    with pytest.raises(InputError, match="expected"):
        ahs.fit_depth(s.depth_m[:, :10], s.intrinsics)
    with pytest.raises(InputError, match="negative"):
        ahs.fit_depth(-s.depth_m, s.intrinsics)
    with pytest.raises(InputError, match="handedness"):
        ahs.fit_depth(s.depth_m, s.intrinsics, handedness="middle")
    with pytest.raises(InputError, match="stems"):
        ahs.fit_depth(s.depth_m, s.intrinsics, stems=["a"])
    with pytest.raises(InputError, match="unknown template-simulator setting colour"):
        ahs.simulate_sequence(seq.parent / "x", colour="red")


def test_readme_example_runs(tmp_path, monkeypatch):
    """The README's Python API example runs as printed (in an empty folder)."""
    import re
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    section = text[text.index("## Python API"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)
    assert scope["fit"].path is None and len(scope["rest_vertices"]) > 1000
