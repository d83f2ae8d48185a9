"""The command line: model export/check, and one-line errors for bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import igl
import numpy as np
import pytest

from ahs.cli import main
from ahs.io.ply import read_ply

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("hand", ["left", "right"])
@pytest.mark.parametrize("pose", ["rest", "random"])
def test_model_export_writes_readable_plys(tmp_path, hand, pose, capsys):
    out = tmp_path / f"{hand}_{pose}"
    assert main(["model", "export", "--out", str(out), "--hand", hand, "--pose", pose, "--seed", "4",
                 "--density", "2"]) == 0
    ctrl, surf = read_ply(out / "control.ply"), read_ply(out / "surface.ply")
    info = json.loads((out / "model.json").read_text())
    assert info["hand"] == hand and info["units"] == "metres"
    assert len(surf.faces) == 4 * len(ctrl.faces)
    # libigl and pymeshlab read them too.
    V, F = igl.read_triangle_mesh(str(out / "surface.ply"))
    assert np.allclose(V, surf.vertices) and np.array_equal(F, surf.faces)
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(out / "control.ply"))
    assert ms.current_mesh().vertex_number() == len(ctrl.vertices)
    # Hand-sized, in metres.
    ext = surf.vertices.max(0) - surf.vertices.min(0)
    assert 0.12 < ext.max() < 0.25
    assert "wrote" in capsys.readouterr().out


@pytest.mark.parametrize("pose", ["rest", "random"])
def test_model_export_gltf(tmp_path, pose, capsys):
    """--gltf: the template rigged; its one keyframe, posed by plain LBS, is surface.ply."""
    import pygltflib

    from ahs.io.gltf import pose_rig, read_rig

    out = tmp_path / pose
    assert main(["model", "export", "--out", str(out), "--pose", pose, "--seed", "3", "--density", "2",
                 "--gltf"]) == 0
    assert "model.glb" in capsys.readouterr().out
    assert pygltflib.GLTF2().load_binary(str(out / "model.glb")).asset.version == "2.0"
    rig = read_rig(out / "model.glb")
    surf = read_ply(out / "surface.ply")
    assert np.array_equal(rig.faces, surf.faces) and rig.keyframe_names == (pose,)
    d = np.linalg.norm(pose_rig(rig, 0) - surf.vertices, axis=1) * 1e3
    assert d.mean() < (1e-3 if pose == "rest" else 0.5), d.mean()
    assert "model.glb" in json.loads((out / "model.json").read_text())["files"]


def test_random_pose_depends_on_seed(tmp_path):
    for s in (1, 2):
        assert main(["model", "export", "--out", str(tmp_path / str(s)), "--pose", "random", "--seed", str(s),
                     "--density", "1"]) == 0
    a = read_ply(tmp_path / "1" / "control.ply").vertices
    b = read_ply(tmp_path / "2" / "control.ply").vertices
    assert not np.allclose(a, b)


def test_model_check_reports_micrometres(tmp_path, capsys):
    out = tmp_path / "m"
    main(["model", "export", "--out", str(out), "--density", "2"])
    assert main(["model", "check", str(out)]) == 0
    assert " um" in capsys.readouterr().out


@pytest.mark.parametrize(
    "args, needle",
    [
        (["model", "export", "--out", "X", "--hand", "middle"], "argument --hand: invalid choice"),
        (["model", "export", "--out", "X", "--pose", "dance"], "pose"),
        (["model", "export", "--out", "X", "--density", "0"], "density"),
        (["model", "check", "NOPE"], "no such file"),
        (["model", "export"], "--out"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path, args, needle):
    args = [a.replace("X", str(tmp_path / "x")).replace("NOPE", str(tmp_path / "nope")) for a in args]
    p = subprocess.run([sys.executable, "-m", "ahs.cli", *args], capture_output=True, text=True)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ahs: error:") and needle in lines[0], p.stderr
    assert "Traceback" not in p.stderr
    assert not (tmp_path / "x").exists()


def test_output_path_that_is_a_file(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    p = subprocess.run([sys.executable, "-m", "ahs.cli", "model", "export", "--out", str(f)],
                       capture_output=True, text=True)
    assert p.returncode == 2 and str(f) in p.stderr and f.read_text() == "x"


@pytest.mark.parametrize("argv, needle", [
    (["simulate", "--out", "{tmp}/s", "--frames", "0"], "frames must be between"),
    (["run", "{tmp}/nowhere.toml"], "no such experiment file"),
    (["run", "{repo}/experiments/quickstart.toml", "--smoke", "--outputs", "{tmp}/afile"], "--outputs"),
    (["run", "{repo}/experiments/quickstart.toml", "--smoke", "--outputs", "{tmp}/o", "--set", "fit.data.n_pointz=3"],
     "--set: unknown key fit.data.n_pointz"),
    (["run", "{repo}/experiments/quickstart.toml", "--smoke", "--outputs", "{tmp}/o", "--scheduler", "nowhere"],
     "cannot reach a Dask scheduler"),
    (["report", "{tmp}/afile", "--out", "{tmp}/r"], "not a folder"),
    (["sample", "{tmp}/nowhere"], "not a fit folder"),
    (["segment", "{tmp}/afile", "--out", "{tmp}/m"], "is a file"),
])
def test_bad_command_lines_give_one_line_and_exit_2(tmp_path, capsys, argv, needle):
    # (bad values of enumerated options: argparse's choices, test_an_enumerated_option_lists_its_values_in_one_line)
    from ahs.cli import main

    (tmp_path / "afile").write_text("x")
    args = [a.format(tmp=tmp_path, repo=REPO) for a in argv]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ahs: error:") and needle in err[0], err
    assert not (tmp_path / "o").exists() and not (tmp_path / "r").exists() and not (tmp_path / "s").exists()


def test_bare_ahs_prints_the_help_and_exits_0(capsys):
    assert main([]) == 0
    out, err = capsys.readouterr()
    assert out.startswith("usage: ahs") and err == ""
    for command in ("model", "simulate", "fit", "sample", "run", "report", "bench", "demo"):
        assert command in out
    p = subprocess.run([sys.executable, "-m", "ahs.cli"], capture_output=True, text=True, cwd=REPO)
    assert p.returncode == 0 and p.stdout.startswith("usage: ahs") and p.stderr == "", p.stderr


@pytest.mark.parametrize("argv, option", [
    (["simulate", "--out", "x", "--sensor", "sr999"], "--sensor"),
    (["simulate", "--out", "x", "--noise", "loud"], "--noise"),
    (["simulate", "--out", "x", "--background", "sky"], "--background"),
    (["model", "export", "--out", "x", "--hand", "middle"], "--hand"),
    (["fit", "seq", "--out", "x", "--method", "guess"], "--method"),
    (["sample", "fit", "--likelihood", "vibes"], "--likelihood"),
])
def test_an_enumerated_option_lists_its_values_in_one_line(argv, option, capsys):
    from ahs.fit.types import LIKELIHOOD_KINDS, METHODS
    from ahs.export import HANDS
    from ahs.imaging.presets import preset_names
    from ahs.sensor.spec_checks import BACKGROUNDS, NOISES

    allowed = {"--sensor": preset_names(), "--noise": NOISES, "--background": BACKGROUNDS, "--hand": HANDS,
               "--method": METHODS, "--likelihood": LIKELIHOOD_KINDS}[option]
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"ahs: error: argument {option}: invalid choice")
    assert all(repr(v) in err for v in allowed)


def test_every_enumerated_value_parses():
    from ahs.cli import _build_parser
    from ahs.imaging.presets import preset_names
    from ahs.sensor.spec_checks import BACKGROUNDS, NOISES

    p = _build_parser()
    for sensor in preset_names():
        for noise in NOISES:
            for bg in BACKGROUNDS:
                a = p.parse_args(["simulate", "--out", "x", "--sensor", sensor, "--noise", noise, "--background", bg])
                assert (a.sensor, a.noise, a.background) == (sensor, noise, bg)
    a = p.parse_args(["simulate", "--out", "x"])
    assert (a.sensor, a.hand, a.noise, a.background, a.simulator) == ("sr300", "left", "sensor", "wall", "template")


@pytest.mark.parametrize("value", ["0", "-2", "two"])
def test_jobs_must_be_a_whole_number_of_at_least_one(value, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["run", str(REPO / "experiments" / "quickstart.toml"), "--smoke", "--outputs", str(tmp_path / "o"),
              "--jobs", value])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("ahs: error: argument --jobs: expected a whole number >= 1")
    assert not (tmp_path / "o").exists()
