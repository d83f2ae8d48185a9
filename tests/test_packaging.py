"""pyproject.toml's licence metadata (PEP 639), checked without building a wheel."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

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
    from ahs.imaging.presets import scenes_dir

    assert shipped_dir("scenes") == REPO / "scenes" == scenes_dir()
    assert shipped_dir("experiments") == REPO / "experiments"


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The project's wheel, built as ``pip install .`` builds it (isolated build)."""
    wheels = tmp_path_factory.mktemp("wheels")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(wheels), str(REPO)],
                   check=True, capture_output=True)
    (whl,) = wheels.glob("ahs-*.whl")
    return whl


def _clean_env(**extra: str) -> dict[str, str]:
    drop = ("AHS_SCENES", "PYTHONPATH", "VIRTUAL_ENV", "AHS_VERBOSITY")
    return {k: v for k, v in os.environ.items() if k not in drop} | extra


def test_the_wheel_ships_scenes_and_experiments_and_finds_them(wheel, tmp_path):
    """A plain (non-editable) wheel carries scenes/ and experiments/ inside the package,
    and an installed ahs run from an unrelated folder finds them there."""
    names = set(zipfile.ZipFile(wheel).namelist())
    for folder in ("scenes", "experiments"):
        for f in (REPO / folder).iterdir():
            if f.suffix in (".xml", ".toml"):
                assert f"ahs/{folder}/{f.name}" in names, f
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    work = tmp_path / "elsewhere"
    work.mkdir()
    code = ("import ahs, ahs.resources as r; from ahs.imaging.presets import load_preset; "
            "from ahs.report.mesh_render import preview_scene_path; "
            "print(ahs.__file__); print(r.shipped_dir('experiments') / 'quickstart.toml'); "
            "print(load_preset('kinect_v2').intrinsics.width); print(preview_scene_path())")
    out = subprocess.run([sys.executable, "-c", code], cwd=work, env=_clean_env(PYTHONPATH=str(site)),
                         capture_output=True, text=True, check=True).stdout.split("\n")
    assert out[0].startswith(str(site)) and Path(out[1]).is_file() and str(site) in out[1]
    assert out[2] == "512" and out[3].startswith(str(site))


def test_a_fresh_virtual_environment_runs_every_command_from_an_unrelated_folder(wheel, tmp_path):
    """The issue's check: a new venv with the wheel installed (its console script, no
    checkout on the path) simulates, fits, samples and reports from a folder that is not
    the repository.  The dependencies come from this environment's site-packages (a
    .pth file; no package index is reached), the ahs package only from the wheel."""
    import sysconfig
    import venv

    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=False).create(env_dir)
    py = env_dir / "bin" / "python"
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True).stdout.strip()
    (Path(site) / "ahs-deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    # --ignore-installed: this environment's own (editable) ahs is visible through the
    # .pth, and must be neither used nor touched.
    subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-index", "--no-deps", "--ignore-installed",
                    str(wheel)], check=True, capture_output=True, env=_clean_env())
    ahs = env_dir / "bin" / "ahs"
    assert ahs.is_file()
    work = tmp_path / "elsewhere"
    work.mkdir()

    def run(*argv: str) -> str:
        r = subprocess.run([str(ahs), *argv, "-q"], cwd=work, env=_clean_env(), capture_output=True, text=True,
                           timeout=600)
        assert r.returncode == 0, (argv, r.stderr[-2000:])
        return r.stdout

    where = subprocess.run([str(py), "-c", "import ahs; print(ahs.__file__)"], cwd=work, env=_clean_env(),
                           capture_output=True, text=True, check=True).stdout.strip()
    assert where.startswith(site), where  # the wheel's ahs, not the checkout's
    run("simulate", "--out", "seq", "--frames", "2", "--sensor", "kinect_v2")
    run("fit", "seq", "--out", "fit", "--set", "data.n_points=80", "--set",
        "correspondence.stages=[{name='pose', unknowns=['theta', 'corr'], max_iterations=2}]")
    run("sample", "fit", "--steps", "60", "--walkers", "16")
    out = run("report", "fit", "--out", "report")
    for f in ("seq/intrinsics.json", "fit/result.json", "fit/model.glb", "fit/posterior/summary.json",
              "report/index.html"):
        assert (work / f).is_file(), f
    assert "index.html" in out
    assert "data:image/png" in (work / "report" / "index.html").read_text()
