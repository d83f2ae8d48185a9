"""The report prints the command that rebuilds it, and that command works."""

from __future__ import annotations

import html
import json
import re
import shlex

import pytest

from ahs.cli import main
from ahs.report.build import build_report


def _tiny_study(root):
    """The smallest study output folder a report accepts: a convergence study without runs."""
    root.mkdir(parents=True)
    (root / "config.json").write_text(json.dumps(
        {"config": {"name": "tiny", "kind": "convergence", "description": "A tiny study."},
         "source": "experiments/tiny.toml", "smoke": False}))
    (root / "summary.json").write_text(json.dumps({"kind": "convergence", "runs": []}))
    return root


@pytest.mark.parametrize("title", [None, "a title with spaces"])
def test_the_printed_report_command_rebuilds_the_report(tmp_path, capsys, title):
    study = _tiny_study(tmp_path / "out dir" / "tiny")
    index = build_report([study], tmp_path / "rep", title=title)
    text = html.unescape(index.read_text())
    cmds = re.findall(r"then (ahs report .*? --force)\.", text)
    assert cmds, "no regenerate line in the report"
    cmd = cmds[0]
    assert re.search(r"rebuild it with: " + re.escape(cmd), text)
    argv = shlex.split(cmd)
    assert argv[:2] == ["ahs", "report"] and "--out" in argv and argv[argv.index("--out") + 1] == str(tmp_path / "rep")
    assert ("--title" in argv) == (title is not None)
    capsys.readouterr()
    assert main(argv[1:]) == 0
    assert "ahs: wrote" in capsys.readouterr().out
    again = html.unescape(index.read_text())  # the same report, printing the same command
    assert re.findall(r"then (ahs report .*? --force)\.", again) == cmds
    assert "Study tiny" in again and (title is None or f"<title>{title}</title>" in again)
