"""No command deletes or overwrites what it did not write (CONTRACT.md "Output folders").

For every command with an output folder: a non-empty foreign folder, the input itself,
a folder holding the input, a file, an earlier output with and without ``--force``, and
a foreign file inside an earlier output.  Each case asserts the exact files and bytes
left behind.  Plus: a fit is never lost to its evaluation against ground truth, and a
``kill -9`` during a refit leaves the earlier fit byte for byte.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ahs.cli import main
from ahs.errors import InputError
from ahs.io.outputs import MARKER, read_marker

QUICK_FIT = ["--quiet", "--set", "data.n_points=100",
             "--set", "correspondence.stages=[{name='pose',unknowns=['theta','corr'],max_iterations=2}]"]
QUICK_SAMPLE = ["--quiet", "--steps", "60", "--walkers", "16"]


def snapshot(root: Path) -> dict[str, bytes | None]:
    """Every file and folder under ``root`` (dot-files included) with its bytes."""
    if root.is_file():
        return {".": root.read_bytes()}
    out: dict[str, bytes | None] = {}
    for p in sorted(root.rglob("*")):
        out[p.relative_to(root).as_posix()] = p.read_bytes() if p.is_file() else None
    return out


def one_error(capsys, needle: str) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    errors = [e for e in err if e.startswith("ahs: error:")]
    assert len(errors) == 1 and needle in errors[0], err
    return errors[0]


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """A small simulated sequence and a quick fit of it, made once (copy before use)."""
    root = tmp_path_factory.mktemp("made")
    assert main(["simulate", "--out", str(root / "seq"), "--frames", "2", "--density", "2"]) == 0
    assert main(["fit", str(root / "seq"), "--out", str(root / "fit"), *QUICK_FIT]) == 0
    return root


@pytest.fixture
def work(made, tmp_path):
    shutil.copytree(made / "seq", tmp_path / "seq")
    shutil.copytree(made / "fit", tmp_path / "fit")
    return tmp_path


def _commands(w: Path) -> dict[str, tuple[list[str], str]]:
    """command name -> (argv without --out, the kind its marker says)."""
    return {
        "model export": (["model", "export", "--density", "1"], "model"),
        "simulate": (["simulate", "--frames", "1", "--density", "1"], "sequence"),
        "segment": (["segment", str(w / "seq")], "masks"),
        "fit": (["fit", str(w / "seq"), *QUICK_FIT], "fit"),
        "report": (["report", str(w / "fit")], "report"),
    }


COMMANDS = ["model export", "simulate", "segment", "fit", "report"]


@pytest.mark.parametrize("command", COMMANDS)
def test_a_foreign_folder_is_never_touched(work, capsys, command):
    argv, _ = _commands(work)[command]
    out = work / "thesis"
    out.mkdir()
    (out / "notes.txt").write_text("my notes")
    (out / "thesis.tex").write_bytes(b"\\documentclass{article}")
    before = snapshot(out)
    for force in ([], ["--force"]):
        assert main([*argv, "--out", str(out), *force]) == 2
        one_error(capsys, "ahs did not write")
        assert snapshot(out) == before


@pytest.mark.parametrize("command", COMMANDS)
def test_a_file_is_never_overwritten(work, capsys, command):
    argv, _ = _commands(work)[command]
    out = work / "afile"
    out.write_bytes(b"precious")
    for force in ([], ["--force"]):
        assert main([*argv, "--out", str(out), *force]) == 2
        one_error(capsys, "not a folder")
        assert out.read_bytes() == b"precious"


@pytest.mark.parametrize("command", COMMANDS)
def test_an_earlier_output_is_replaced_only_with_force(work, capsys, command):
    argv, kind = _commands(work)[command]
    out = work / "out"
    assert main([*argv, "--out", str(out)]) == 0
    capsys.readouterr()
    marker = read_marker(out)
    assert marker is not None and marker.kind == kind
    assert set(marker.files) == {k for k, v in snapshot(out).items() if v is not None and k != MARKER}
    before = snapshot(out)
    assert main([*argv, "--out", str(out)]) == 2
    one_error(capsys, "--force")
    assert snapshot(out) == before
    assert main([*argv, "--out", str(out), "--force"]) == 0
    assert set(snapshot(out)) == set(before)  # the same files, written anew
    assert not [p for p in work.iterdir() if p.name.startswith(".out.")]  # no temporaries left
    # A file the user added to the output is not ahs's: even --force leaves it all.
    (out / "notes.txt").write_text("mine")
    before = snapshot(out)
    assert main([*argv, "--out", str(out), "--force"]) == 2
    one_error(capsys, "notes.txt")
    assert snapshot(out) == before


@pytest.mark.parametrize("command", ["model export", "simulate"])
def test_another_kind_of_output_is_not_replaced(work, capsys, command):
    argv, _ = _commands(work)[command]
    before = snapshot(work / "fit")
    assert main([*argv, "--out", str(work / "fit"), "--force"]) == 2
    one_error(capsys, "holds an ahs fit")
    assert snapshot(work / "fit") == before


@pytest.mark.parametrize("command, target, needle", [
    ("segment", "seq", "is the input"),
    ("fit", "seq", "is the input"),
    ("fit", ".", "holds the input"),
    ("fit", "seq/fit", "inside the input"),
    ("segment", "seq/masks", "inside the input"),
    ("report", "fit", "is the input"),
    ("report", "fit/report", "inside the input"),
])
def test_the_input_is_never_written_into(work, capsys, command, target, needle):
    argv, _ = _commands(work)[command]
    before = snapshot(work)
    for force in ([], ["--force"]):
        assert main([*argv, "--out", str(work / target), *force]) == 2
        one_error(capsys, needle)
        assert snapshot(work) == before


def test_fit_start_is_an_input(work, capsys):
    before = snapshot(work)
    assert main(["fit", str(work / "seq"), "--start", str(work / "fit"), "--out", str(work / "fit"), "--force",
                 *QUICK_FIT]) == 2
    one_error(capsys, "is the input")
    assert snapshot(work) == before


def test_sample_replaces_its_posterior_only_with_force(work, capsys):
    fit = work / "fit"
    assert main(["sample", str(fit), *QUICK_SAMPLE]) == 0
    assert read_marker(fit / "posterior").kind == "posterior"
    assert not (fit / ".ahs-posterior.partial").exists()  # the chain moved into posterior/
    capsys.readouterr()
    before = snapshot(fit)
    assert main(["sample", str(fit), *QUICK_SAMPLE]) == 2
    one_error(capsys, "--force")
    assert snapshot(fit) == before
    (fit / "posterior" / "notes.txt").write_text("mine")
    before = snapshot(fit)
    assert main(["sample", str(fit), *QUICK_SAMPLE, "--force"]) == 2
    one_error(capsys, "notes.txt")
    assert snapshot(fit) == before
    (fit / "posterior" / "notes.txt").unlink()
    assert main(["sample", str(fit), *QUICK_SAMPLE, "--force"]) == 0
    # The fit itself is untouched by sampling it.
    after = snapshot(fit)
    assert {k: v for k, v in after.items() if not k.startswith(("posterior", ".ahs-"))} == \
        {k: v for k, v in before.items() if not k.startswith(("posterior", ".ahs-"))}


def test_one_sampler_at_a_time(work, capsys):
    from ahs.io.outputs import exclusive_lock

    fit = work / "fit"
    with exclusive_lock(fit / ".ahs-posterior.lock", "test"):
        assert main(["sample", str(fit), *QUICK_SAMPLE]) == 2
    one_error(capsys, "another ahs process")
    assert not (fit / "posterior").exists()
    assert not (fit / ".ahs-posterior.lock").exists()  # released: no stray file in the fit


def test_a_lock_removed_by_its_last_holder_is_taken_afresh(tmp_path, monkeypatch):
    """The lock-file race: a process that opened the file just before its holder removed
    it must not believe it holds a lock on a file that is gone; it opens it again."""
    from ahs.io import outputs
    from ahs.io.outputs import exclusive_lock

    path = tmp_path / ".ahs-x.lock"
    real_open, calls = os.open, []

    def open_then_lose_it(p, flags, mode=0o777):
        fd = real_open(p, flags, mode)
        calls.append(fd)
        if len(calls) == 1:  # the holder finishes between our open and our flock
            os.unlink(p)
        return fd

    monkeypatch.setattr(outputs.os, "open", open_then_lose_it)
    with exclusive_lock(path, "x"):
        assert len(calls) == 2 and path.exists()
        assert os.stat(path).st_ino == os.fstat(calls[1]).st_ino
        monkeypatch.setattr(outputs.os, "open", real_open)
        with pytest.raises(InputError, match="another ahs process"):
            with exclusive_lock(path, "x"):
                pass
    assert not path.exists()


def test_a_refit_of_a_fit_with_a_posterior_needs_force_and_keeps_nothing_stale(work, capsys):
    fit = work / "fit"
    assert main(["sample", str(fit), *QUICK_SAMPLE]) == 0
    capsys.readouterr()
    assert main(["fit", str(work / "seq"), "--out", str(fit), *QUICK_FIT]) == 2
    one_error(capsys, "--force")
    assert (fit / "posterior" / "summary.json").is_file()
    assert main(["fit", str(work / "seq"), "--out", str(fit), *QUICK_FIT, "--force"]) == 0
    assert not (fit / "posterior").exists()  # ahs's posterior of the replaced fit goes with it


# -- evaluation never costs the result ---------------------------------------------------------
@pytest.mark.parametrize("params", ['{"shape": {"thickness": [1, 2]}, "poses": "theirs"}', "{not json", None])
def test_a_foreign_ground_truth_still_gives_the_fit(work, capsys, params):
    gt = work / "seq" / "gt" / "params.json"
    if params is None:
        gt.unlink()
    else:
        gt.write_text(params)
    out = work / "new"
    assert main(["fit", str(work / "seq"), "--out", str(out), *QUICK_FIT]) == 0
    err = capsys.readouterr().err
    warnings = [line for line in err.splitlines() if line.startswith("ahs: warning:")]
    assert len(warnings) == 1 and "params.json" in warnings[0] and "bone-length" in warnings[0], err
    doc = json.loads((out / "result.json").read_text())
    g = doc["metrics"]["gt"]
    assert g["bone_length_mae_mm"] is None and "bones" not in g
    assert "params.json" in doc["nulls"]["$.metrics.gt.bone_length_mae_mm"]
    # The surface metrics need only the meshes, which any simulator's truth has.
    assert g["surface_mean_mm"] > 0 and g["rest_mean_mm"] > 0
    assert (out / "rest.ply").is_file()


def test_anatomical_bone_names_are_matched(work, capsys):
    from ahs.model.hand import load_hand
    from ahs.model.template import anatomical_name

    gt = work / "seq" / "gt" / "params.json"
    ours = json.loads(gt.read_text())
    names = load_hand("left").template.bone_names
    anat = {anatomical_name(n).replace("little", "pinky"): v for n, v in zip(names, ours["bone_lengths_mm"])}
    gt.write_text(json.dumps({"shape": {"bone_lengths_mm": anat}}))
    out = work / "new"
    assert main(["fit", str(work / "seq"), "--out", str(out), *QUICK_FIT]) == 0
    g = json.loads((out / "result.json").read_text())["metrics"]["gt"]
    ref = json.loads((work / "fit" / "result.json").read_text())["metrics"]["gt"]
    assert g["bone_length_mae_mm"] == pytest.approx(ref["bone_length_mae_mm"])
    assert "unavailable" not in g


def test_missing_meshes_leave_the_fit_and_say_why(work, capsys):
    (work / "seq" / "gt" / "rest.ply").unlink()
    shutil.rmtree(work / "seq" / "gt" / "frames")
    out = work / "new"
    assert main(["fit", str(work / "seq"), "--out", str(out), *QUICK_FIT]) == 0
    doc = json.loads((out / "result.json").read_text())
    g = doc["metrics"]["gt"]
    assert g["rest_mean_mm"] is None and g["surface_mean_mm"] is None
    assert g["bone_length_mae_mm"] is not None
    assert "rest.ply" in doc["nulls"]["$.metrics.gt.rest_mean_mm"]


# -- kill -9 ------------------------------------------------------------------------------------
def test_kill_9_during_a_refit_leaves_the_earlier_fit_whole(work):
    fit = work / "fit"
    before = snapshot(fit)
    slow = ["--set", "data.n_points=300",
            "--set", "correspondence.stages=[{name='pose',unknowns=['theta','corr'],max_iterations=200}]",
            "--set", "correspondence.ftol=0.0"]
    p = subprocess.Popen([sys.executable, "-m", "ahs.cli", "fit", str(work / "seq"), "--out", str(fit), "--force",
                          *slow], stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        assert p.stderr is not None
        for line in p.stderr:
            if "correspondence fit" in line:
                break
        time.sleep(1.0)
        assert p.poll() is None, "the fit ended before it could be killed"
        os.killpg(p.pid, signal.SIGKILL)
        p.wait(timeout=30)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert snapshot(fit) == before
    # The dead writer's temporary is cleared by the next write, and only then.
    assert main(["fit", str(work / "seq"), "--out", str(work / "other"), *QUICK_FIT]) == 0
    assert main(["fit", str(work / "seq"), "--out", str(fit), "--force", *QUICK_FIT]) == 0
    assert not [q for q in work.iterdir() if q.name.startswith(".fit.")]


# -- ahs run ------------------------------------------------------------------------------------
STUDY = """name = "tiny"
kind = "comparison"
methods = ["correspondence"]
report = false
[simulate]
subject_seeds = [1]
frames = 2
[fit]
data = { n_points = 100 }
correspondence = { stages = [{ name = "pose", unknowns = ["theta", "corr"], max_iterations = 2 }] }
"""


def test_run_keeps_to_its_own_tree(tmp_path, capsys):
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(STUDY)
    outputs = tmp_path / "outputs"
    # A folder of the study's name that ahs did not write is refused.
    (outputs / "tiny").mkdir(parents=True)
    (outputs / "tiny" / "notes.txt").write_text("mine")
    before = snapshot(outputs)
    for force in ([], ["--force"]):
        assert main(["run", str(cfg), "--outputs", str(outputs), *force]) == 2
        one_error(capsys, "ahs did not write")
        assert snapshot(outputs) == before
    (outputs / "tiny" / "notes.txt").unlink()
    assert main(["run", str(cfg), "--outputs", str(outputs)]) == 0
    root = outputs / "tiny"
    assert read_marker(root).kind == "study" and {"config.json", "summary.json"} <= read_marker(root).files
    assert read_marker(root / "fits" / "s1_left").kind == "fit"
    capsys.readouterr()
    # Resuming reuses everything; a user's file inside a task's folder stops --force.
    (root / "fits" / "s1_left" / "notes.txt").write_text("mine")
    before = snapshot(root)
    assert main(["run", str(cfg), "--outputs", str(outputs), "--force"]) == 2
    one_error(capsys, "notes.txt")
    assert snapshot(root) == before
    (root / "fits" / "s1_left" / "notes.txt").unlink()
    # A foreign folder where a task would write is refused before any work, force or not.
    shutil.rmtree(root / "fits" / "s1_left")
    (root / "fits" / "s1_left").mkdir()
    (root / "fits" / "s1_left" / "draft.txt").write_text("mine")
    before = snapshot(root)
    assert main(["run", str(cfg), "--outputs", str(outputs)]) == 2
    one_error(capsys, "ahs did not write")
    assert snapshot(root) == before
    # So is a report folder ahs did not write, before any work.
    shutil.rmtree(root / "fits" / "s1_left")
    (root / "report").mkdir()
    (root / "report" / "draft.html").write_text("mine")
    before = snapshot(root)
    assert main(["run", str(cfg), "--outputs", str(outputs), "--set", "report=true"]) == 2
    one_error(capsys, "report folder")
    assert snapshot(root) == before


def test_bench_json_never_overwrites_a_users_file(tmp_path, capsys):
    mine = tmp_path / "results.json"
    mine.write_text('{"my": "numbers"}')
    assert main(["bench", "sample", "--steps", "50", "--json", str(mine), "--force"]) == 2
    one_error(capsys, "not written by ahs")
    assert mine.read_text() == '{"my": "numbers"}'
    ours = tmp_path / "bench.json"
    assert main(["bench", "sample", "--steps", "50", "--json", str(ours)]) == 0
    before = ours.read_bytes()
    assert main(["bench", "sample", "--steps", "50", "--json", str(ours)]) == 2
    one_error(capsys, "--force")
    assert ours.read_bytes() == before
    assert main(["bench", "sample", "--steps", "50", "--json", str(ours), "--force"]) == 0
