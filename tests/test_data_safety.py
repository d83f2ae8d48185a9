"""Data safety: files are data.  Nothing in the package unpickles, evaluates or executes
what it reads (configs are TOML through tomllib, arrays never carry objects)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "ahs"
SOURCES = sorted(PACKAGE.rglob("*.py"))

FORBIDDEN = {
    r"^\s*(import|from)\s+(pickle|cPickle|dill|cloudpickle|joblib|shelve|marshal)\b": "a pickle-family module",
    r"\b(pickle|dill|joblib)\.loads?\(": "unpickling",
    # Builtins only: drjit's dr.eval (evaluate a JIT kernel) is not Python's eval.
    r"(?<![\w.])eval\(": "eval",
    r"(?<![\w.])exec\(": "exec",
    r"\byaml\.(load|unsafe_load)\(": "YAML loading",
    r"allow_pickle\s*=\s*True": "allow_pickle=True",
    r"\bpd\.read_pickle\(": "read_pickle",
}


def test_there_are_sources_to_check():
    assert len(SOURCES) > 30


@pytest.mark.parametrize("pattern, what", FORBIDDEN.items(), ids=list(FORBIDDEN.values()))
def test_no_source_file_deserialises_code(pattern, what):
    rx = re.compile(pattern, re.MULTILINE)
    hits = [f"{p.relative_to(PACKAGE.parent)}:{src[:m.start()].count(chr(10)) + 1}"
            for p in SOURCES for src in [p.read_text()] for m in rx.finditer(src)]
    assert not hits, f"{what} in {hits}"


def test_every_numpy_load_refuses_pickles():
    rx = re.compile(r"\bnp\.load\(([^)]*)\)")
    bad = [f"{p.name}: {m.group(0)}" for p in SOURCES for m in rx.finditer(p.read_text())
           if "allow_pickle=False" not in m.group(1)]
    assert not bad, bad


def test_configs_are_read_by_tomllib_only():
    from ahs import config

    src = Path(config.__file__).read_text()
    assert "tomllib.load" in src
    assert not re.search(r"(?<![\w.])(exec|eval|compile|__import__)\(|\bimportlib\b", src)
