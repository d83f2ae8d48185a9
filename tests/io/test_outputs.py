"""The output policy's pieces: markers, what counts as ahs's, and the atomic swap's
clean-up of killed writers (which must never take a live writer's or a user's files)."""

from __future__ import annotations

import json
import os

import pytest

from ahs.errors import InputError
from ahs.io.atomic import atomic_dir, write_json
from ahs.io.outputs import MARKER, check_output, claim, foreign_files, is_output, manifest, read_marker


def _fit_like(path, posterior=True):
    with atomic_dir(path, kind="fit") as d:
        (d / "result.json").write_text("{}")
        (d / "frames").mkdir()
        (d / "frames" / "000.ply").write_text("ply")
    if posterior:
        with atomic_dir(path / "posterior", kind="posterior") as d:
            (d / "summary.json").write_text("{}")
    return path


def test_the_marker_lists_every_file_written(tmp_path):
    out = _fit_like(tmp_path / "fit")
    m = read_marker(out)
    assert m.kind == "fit" and m.files == {"result.json", "frames/000.ply"}
    assert read_marker(out / "posterior").files == {"summary.json"}
    assert is_output(out, "fit") and not is_output(out, "report") and not is_output(tmp_path / "nope", "fit")
    # Nested outputs and ahs's own dot-files are not part of the parent's manifest.
    (out / ".ahs-posterior.lock").touch()
    assert manifest(out) == ["frames/000.ply", "result.json"]
    assert foreign_files(out) == []


def test_foreign_files_are_found_at_any_depth(tmp_path):
    out = _fit_like(tmp_path / "fit")
    (out / "frames" / "mine.txt").write_text("x")
    (out / "posterior" / "notes.txt").write_text("x")
    os.symlink(tmp_path, out / "link")
    assert sorted(p.relative_to(out).as_posix() for p in foreign_files(out)) == [
        "frames/mine.txt", "link", "posterior/notes.txt"]


@pytest.mark.parametrize("text", ["not json", '{"format": "ahs-output", "kind": "nope"}',
                                  '{"format": "other", "kind": "fit"}', '{"format": "ahs-output", "kind": "fit", "files": 3}'])
def test_an_unreadable_marker_is_not_ahs_s(tmp_path, text):
    out = tmp_path / "x"
    out.mkdir()
    (out / MARKER).write_text(text)
    (out / "a.txt").write_text("x")
    assert read_marker(out) is None
    with pytest.raises(InputError, match="ahs did not write"):
        check_output(out, "fit", force=True)


def test_check_output_decisions(tmp_path):
    assert check_output(tmp_path / "new", "fit") is False
    (tmp_path / "empty").mkdir()
    assert check_output(tmp_path / "empty", "fit") is False
    out = _fit_like(tmp_path / "fit")
    with pytest.raises(InputError, match="--force"):
        check_output(out, "fit")
    assert check_output(out, "fit", force=True) is True
    with pytest.raises(InputError, match="holds an ahs fit, not a report"):
        check_output(out, "report", force=True)
    os.symlink(out, tmp_path / "link")
    with pytest.raises(InputError, match="symbolic link"):
        check_output(tmp_path / "link", "fit", force=True)
    with pytest.raises(InputError, match="is the input"):
        check_output(tmp_path / "link", "fit", force=True, inputs=[out])  # resolved


def test_claim_grows_a_marker(tmp_path):
    root = tmp_path / "study"
    root.mkdir()
    write_json(root / "config.json", {})
    claim(root, "study", root / "config.json")
    write_json(root / "summary.json", {})
    claim(root, "study", root / "summary.json")
    assert read_marker(root).files == {"config.json", "summary.json"}
    with pytest.raises(ValueError):
        claim(root, "fit", root / "summary.json")


def test_a_killed_writers_temporaries_go_but_nothing_else(tmp_path):
    out = tmp_path / "out"
    # A dead writer's folder (sentinel, no lock held), a user's look-alike, a live writer.
    dead = tmp_path / ".out.abc.tmp"
    dead.mkdir()
    (dead / ".ahs-partial").touch()
    users = tmp_path / ".out.mine.tmp"
    users.mkdir()
    (users / "data.txt").write_text("mine")
    with atomic_dir(out, kind="model") as live:
        with atomic_dir(out, kind="model") as d:  # a second writer cleans up meanwhile
            (d / "a.txt").write_text("second")
        assert live.is_dir()  # the first writer's work survived the second's clean-up
        (live / "a.txt").write_text("first")
    assert not dead.exists() and (users / "data.txt").read_text() == "mine"
    assert (out / "a.txt").read_text() == "first"


def test_a_writer_killed_mid_swap_gets_the_earlier_output_back(tmp_path):
    out = tmp_path / "out"
    with atomic_dir(out, kind="model") as d:
        (d / "a.txt").write_text("earlier")
    # As if killed between moving the earlier output aside and moving the new one in.
    old = tmp_path / ".out.xyz.old"
    old.mkdir()
    os.replace(out, old / "d")
    with pytest.raises(RuntimeError):
        with atomic_dir(out, kind="model") as d:
            raise RuntimeError("the next writer fails too")
    assert (out / "a.txt").read_text() == "earlier" and not old.exists()
    assert json.loads((out / MARKER).read_text())["kind"] == "model"
