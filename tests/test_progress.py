"""ahs.progress: the -q / -v levels, the live displays (terminal only) and every command's flags."""

from __future__ import annotations

import argparse
import io
import subprocess
import sys

import pytest

from ahs import progress


class _Terminal(io.StringIO):
    """A stderr that says it is a terminal (tqdm also needs a width: COLUMNS)."""

    def isatty(self) -> bool:
        return True


@pytest.fixture
def level(monkeypatch):
    monkeypatch.delenv("AHS_VERBOSITY", raising=False)
    monkeypatch.setenv("COLUMNS", "100")
    yield progress.set_level
    # monkeypatch restores AHS_VERBOSITY (set_level writes os.environ)


def test_levels_round_trip_through_the_environment(level, monkeypatch):
    assert progress.level() == progress.NORMAL  # unset
    for v in (progress.QUIET, progress.NORMAL, progress.VERBOSE):
        level(v)
        assert progress.level() == v
    monkeypatch.setenv("AHS_VERBOSITY", "loud")
    assert progress.level() == progress.NORMAL
    monkeypatch.setenv("AHS_VERBOSITY", "7")
    assert progress.level() == progress.VERBOSE
    with pytest.raises(ValueError, match="0, 1 or 2"):
        progress.set_level(3)
    monkeypatch.delenv("AHS_VERBOSITY")
    with progress.at_level(progress.QUIET):
        assert progress.level() == progress.QUIET
    assert "AHS_VERBOSITY" not in __import__("os").environ  # restored as it was: unset


def test_a_command_run_in_process_leaves_the_level_as_it_was(level, tmp_path, capsys):
    from ahs.cli import main

    level(progress.VERBOSE)
    assert main(["model", "export", "--out", str(tmp_path / "m"), "-q"]) == 0
    assert progress.level() == progress.VERBOSE


def test_say_and_detail_follow_the_level(level, capsys):
    for v, said, detailed in ((progress.QUIET, False, False), (progress.NORMAL, True, False),
                              (progress.VERBOSE, True, True)):
        level(v)
        progress.say("stage line")
        progress.detail("iteration line")
        progress.say("never", quiet=True)
        err = capsys.readouterr().err
        assert ("stage line" in err) is said and ("iteration line" in err) is detailed
        assert "never" not in err


def test_the_live_bar_shows_only_on_a_terminal(level, monkeypatch):
    level(progress.NORMAL)
    monkeypatch.setattr(sys, "stderr", io.StringIO())
    with progress.bar(10, "ahs run", unit="task") as b:
        b.update(3, running=2)
        assert not b.shown
    assert sys.stderr.getvalue() == ""

    tty = _Terminal()
    monkeypatch.setattr(sys, "stderr", tty)
    with progress.bar(10, "ahs run", unit="task", initial=4) as b:
        assert b.shown
        b.update(3)
        b.postfix(running=2)  # draws now (tqdm draws updates at most every 0.1 s)
        progress.say("a stage line")  # written above the bar, not into it
    out = tty.getvalue()
    assert "ahs run" in out and "7/10" in out and "running=2" in out
    assert "a stage line\n" in out
    assert progress._OPEN == []
    level(progress.QUIET)
    assert not progress.bar(10, "x").shown  # a terminal, but -q


def test_lm_display_per_level(level, monkeypatch):
    entry = dict(stage="shape", iteration=3, energy=12.5, mu=1e-4, time_s=0.5, accepted=True,
                 terms={"data": 10.0, "m2d": 2.5})
    level(progress.QUIET)
    assert progress.lm_display()[0] is None
    level(progress.NORMAL)
    monkeypatch.setattr(sys, "stderr", io.StringIO())
    assert progress.lm_display()[0] is None  # no terminal: the stage lines are enough
    assert progress.lm_display(quiet=True)[0] is None

    tty = _Terminal()
    monkeypatch.setattr(sys, "stderr", tty)
    cb, close = progress.lm_display("ahs fit")
    cb(entry)
    cb({**entry, "stage": "render", "iteration": 4, "energy": 11.0})
    close()
    out = tty.getvalue()
    # The new stage is drawn at once, with the energy so far (updates: every 0.1 s at most).
    assert "ahs fit render" in out and "E=12.5" in out
    assert "LM shape" not in out  # no per-iteration lines at NORMAL

    level(progress.VERBOSE)
    log = io.StringIO()
    monkeypatch.setattr(sys, "stderr", log)
    cb, close = progress.lm_display("ahs fit")
    cb(entry)
    close()
    assert log.getvalue().strip() == "LM shape   3+ E=12.5 mu=1.00e-04 t=0.50s data=10 m2d=2.5"


def _leaf_commands(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield path, parser
        return
    for name, sub in subs[0].choices.items():
        yield from _leaf_commands(sub, path + (name,))


def test_every_command_takes_quiet_and_verbose():
    from ahs.cli import _build_parser

    leaves = list(_leaf_commands(_build_parser()))
    assert len(leaves) >= 12
    for path, parser in leaves:
        opts = {s for a in parser._actions for s in a.option_strings}
        assert {"-q", "--quiet", "-v", "--verbose"} <= opts, path


def test_quiet_and_verbose_together_is_one_line_error(tmp_path):
    r = subprocess.run([sys.executable, "-m", "ahs.cli", "simulate", "--out", str(tmp_path / "s"), "-q", "-v"],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "not allowed with argument" in r.stderr
    assert not (tmp_path / "s").exists()


def test_quiet_simulate_says_nothing_on_stderr(tmp_path):
    r = subprocess.run([sys.executable, "-m", "ahs.cli", "simulate", "--out", str(tmp_path / "s"), "--frames", "1",
                        "-q"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stderr == ""
    assert r.stdout.startswith("ahs: wrote ")  # the result line stays
    r = subprocess.run([sys.executable, "-m", "ahs.cli", "simulate", "--out", str(tmp_path / "t"), "--frames", "1"],
                       capture_output=True, text=True)
    assert "ahs simulate: frame 1/1" in r.stderr


def test_a_forked_worker_does_not_draw_its_parents_bar(level, monkeypatch, capsys):
    """A study worker forked while the runner's bar is open inherits the list of open
    bars but not the bar: its lines go straight to stderr."""
    level(progress.NORMAL)
    monkeypatch.setattr(progress, "_OPEN", [object()])  # the parent's bar, as a forked child sees it
    monkeypatch.setattr(progress, "_OWNER", [-1])  # opened by another process
    progress.say("ahs sample: warning: short chain")
    assert capsys.readouterr().err == "ahs sample: warning: short chain\n"
    assert progress._OPEN == []
