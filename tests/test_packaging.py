"""pyproject.toml's licence metadata (PEP 639), checked without building a wheel."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_the_licence_is_an_spdx_expression_and_its_files_exist():
    doc = tomllib.loads((REPO / "pyproject.toml").read_text())
    project = doc["project"]
    assert project["license"] == "MIT"  # a string (SPDX expression), not the deprecated table
    assert not any(c.startswith("License ::") for c in project.get("classifiers", []))  # PEP 639: not both
    globs = project["license-files"]
    assert "LICENSE" in globs
    for pattern in globs:
        assert sorted(REPO.glob(pattern)), f"license-files glob {pattern!r} matches no file"
    assert "CC0" in (REPO / "LICENSE").read_text() and "MIT License" in (REPO / "LICENSE").read_text()
    # PEP 639's license-files needs setuptools >= 77 as the build backend.
    req = next(r for r in doc["build-system"]["requires"] if r.startswith("setuptools"))
    assert int(re.search(r">=\s*(\d+)", req).group(1)) >= 77
