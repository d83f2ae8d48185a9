"""Every ``ahs`` command the README prints is a command ``ahs`` takes, as printed: each
parses (placeholders such as SEQ and FIT filled in, optional ``[...]`` parts left out),
every experiment file it names exists, and the quick ones run (model export and check,
simulate, segment).  The Python example is run by tests/test_api.py, the report's
"regenerate with" line by tests/report/test_regenerate.py."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from ahs.cli import _build_parser, main

REPO = Path(__file__).resolve().parents[1]


def _readme_commands() -> list[str]:
    text = (REPO / "README.md").read_text(encoding="utf-8")
    out = []
    for block in re.findall(r"```sh\n(.*?)```", text, flags=re.S):
        for line in block.splitlines():
            for part in line.split("&&"):
                part = part.split(" #")[0].strip()
                if part.startswith(".venv/bin/ahs"):
                    out.append(part)
    return out


def _drop_optional(cmd: str) -> str:
    while True:
        new = re.sub(r"\s*\[[^\[\]]*\]", "", cmd)
        if new == cmd:
            return cmd
        cmd = new


def _argv(cmd: str, paths: dict[str, str]) -> list[str]:
    words = shlex.split(_drop_optional(cmd))[1:]
    return [paths.get(w, w).replace("NAME", "quickstart").replace("HOST", "127.0.0.1") for w in words]


COMMANDS = _readme_commands()


def test_the_readme_prints_commands_of_every_kind():
    kinds = {tuple(shlex.split(c)[1:3]) if shlex.split(c)[1] in ("model", "bench") else shlex.split(c)[1]
             for c in COMMANDS}
    for k in ("simulate", "segment", "fit", "sample", "run", "report", ("model", "export"), ("bench", "fit")):
        assert k in kinds, k


@pytest.mark.parametrize("cmd", COMMANDS)
def test_every_readme_command_parses_as_printed(cmd, tmp_path):
    paths = {w: str(tmp_path / w.lower()) for w in ("OUT", "SEQ", "FIT", "MASKS", "FILE")}
    argv = _argv(cmd, paths)
    args = _build_parser().parse_args(argv)  # SystemExit(2) on anything ahs does not take
    if args.command == "run":
        assert (REPO / args.config).is_file(), args.config


def test_the_quick_readme_commands_run_as_printed(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    paths = {w: w.lower() for w in ("OUT", "SEQ", "MASKS")}
    quick = [c for c in COMMANDS if shlex.split(c)[1] in ("model", "simulate", "segment")]
    assert len(quick) >= 4
    # In the README's order: export before check, simulate before segment.
    for cmd in quick:
        assert main(_argv(cmd, paths) + ["-q"]) == 0, cmd
    assert (tmp_path / "out" / "surface.ply").is_file() and (tmp_path / "seq" / "intrinsics.json").is_file()
    assert any((tmp_path / "masks").glob("*_mask.png"))
