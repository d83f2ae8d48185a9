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


def test_the_package_list_names_every_subpackage():
    """pyproject.toml lists the packages (scenes/ and experiments/ are mapped into the
    wheel), so a new subpackage must be added there: this catches a forgotten one."""
    doc = tomllib.loads((REPO / "pyproject.toml").read_text())
    listed = set(doc["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(REPO).parts) for p in (REPO / "ahs").rglob("__init__.py")}
    assert found <= listed, found - listed
    mapped = doc["tool"]["setuptools"]["package-dir"]
    assert mapped == {"ahs.scenes": "scenes", "ahs.experiments": "experiments"}


def test_a_checkout_uses_its_own_folders():
    from ahs.resources import shipped_dir
    from ahs.sensor.presets import scenes_dir

    assert shipped_dir("scenes") == REPO / "scenes" == scenes_dir()
    assert shipped_dir("experiments") == REPO / "experiments"


def test_the_wheel_ships_scenes_and_experiments_and_finds_them(tmp_path):
    """A plain (non-editable) wheel carries scenes/ and experiments/ inside the package,
    and an installed ahs run from an unrelated folder finds them there."""
    import subprocess
    import sys
    import zipfile

    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(wheels), str(REPO)],
                   check=True, capture_output=True)
    (whl,) = wheels.glob("ahs-*.whl")
    names = set(zipfile.ZipFile(whl).namelist())
    for folder in ("scenes", "experiments"):
        for f in (REPO / folder).iterdir():
            if f.suffix in (".xml", ".toml"):
                assert f"ahs/{folder}/{f.name}" in names, f
    site = tmp_path / "site"
    zipfile.ZipFile(whl).extractall(site)
    work = tmp_path / "elsewhere"
    work.mkdir()
    code = ("import ahs, ahs.resources as r; from ahs.sensor.presets import load_preset; "
            "from ahs.report.mesh_render import preview_scene_path; "
            "print(ahs.__file__); print(r.shipped_dir('experiments') / 'quickstart.toml'); "
            "print(load_preset('kinect_v2').intrinsics.width); print(preview_scene_path())")
    env = {k: v for k, v in __import__("os").environ.items() if k != "AHS_SCENES"} | {"PYTHONPATH": str(site)}
    out = subprocess.run([sys.executable, "-c", code], cwd=work, env=env, capture_output=True, text=True,
                         check=True).stdout.split("\n")
    assert out[0].startswith(str(site)) and Path(out[1]).is_file() and str(site) in out[1]
    assert out[2] == "512" and out[3].startswith(str(site))
