"""How much ``ahs`` says while it works, and the live displays of long work.

One setting for a whole command, ``-q/--quiet`` or ``-v/--verbose`` on every command of
the command line (:func:`set_level`):

========  ==========================================================================
QUIET     errors and warnings only.
NORMAL    a line per stage on stderr (``ahs fit: ...``, ``ahs run: ...``); where stderr
          is a terminal, also a live display (tqdm) of the work under way: a fit's stage,
          iteration and energy; a study's tasks done and running with the time left; the
          sampler's steps.  Not a terminal (a log file, CI): the lines only.
VERBOSE   also a line per LM iteration (energy, terms, damping, time) and per sampler
          checkpoint, terminal or not.
========  ==========================================================================

The level is kept in the environment variable ``AHS_VERBOSITY`` (0, 1, 2), so that a
study's worker processes say as much as the command that started them.  The live
displays write through :func:`tqdm.tqdm.write` while a bar is open, so that stage
lines and bars do not tear each other.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Callable, Iterator
from typing import Any, TextIO

QUIET, NORMAL, VERBOSE = 0, 1, 2
_ENV = "AHS_VERBOSITY"

__all__ = ["QUIET", "NORMAL", "VERBOSE", "set_level", "at_level", "level", "say", "detail", "live", "Bar", "bar",
           "lm_display"]


def set_level(value: int) -> None:
    """Set the level (QUIET, NORMAL or VERBOSE) for this process and its children."""
    if value not in (QUIET, NORMAL, VERBOSE):
        raise ValueError(f"verbosity must be 0, 1 or 2, got {value!r}")
    os.environ[_ENV] = str(value)


@contextlib.contextmanager
def at_level(value: int) -> Iterator[None]:
    """:func:`set_level` for the ``with`` block; the level before is restored after it."""
    before = os.environ.get(_ENV)
    set_level(value)
    try:
        yield
    finally:
        if before is None:
            os.environ.pop(_ENV, None)
        else:
            os.environ[_ENV] = before


def level() -> int:
    """The level in force (NORMAL unless set; an unreadable value counts as NORMAL)."""
    try:
        v = int(os.environ.get(_ENV, NORMAL))
    except ValueError:
        return NORMAL
    return min(max(v, QUIET), VERBOSE)


def live(stream: TextIO | None = None) -> bool:
    """Whether live displays are shown: level NORMAL or more and ``stream`` (stderr) a terminal."""
    s = sys.stderr if stream is None else stream
    return level() >= NORMAL and bool(getattr(s, "isatty", lambda: False)())


_OPEN: list[Any] = []  # the open tqdm bars (write through them)
_OWNER = [os.getpid()]  # the process that opened them: a forked worker inherits the list, not the bars


def _open_bars() -> list[Any]:
    """This process's open bars (a study worker forked while a bar was open starts with none)."""
    if _OWNER[0] != os.getpid():
        _OPEN.clear()
        _OWNER[0] = os.getpid()
    return _OPEN


def _write(line: str) -> None:
    if _open_bars():
        from tqdm import tqdm

        tqdm.write(line, file=sys.stderr)
    else:
        print(line, file=sys.stderr, flush=True)


def say(line: str, quiet: bool = False) -> None:
    """A stage line on stderr at level NORMAL or more (``quiet``: never)."""
    if not quiet and level() >= NORMAL:
        _write(line)


def detail(line: str, quiet: bool = False) -> None:
    """A line on stderr at level VERBOSE only."""
    if not quiet and level() >= VERBOSE:
        _write(line)


class Bar:
    """A live display (a tqdm bar) where :func:`live`, else nothing; a context manager.

    Args:
        total: the number of steps, or None for a counter without an end.
        desc: what is counted (shown on the left).
        unit: the unit of a step.
        initial: steps already done (a resumed study), counted in the total but not in
            the rate, so that the time left is that of the remaining steps.
    """

    def __init__(self, total: int | None, desc: str, unit: str = "it", initial: int = 0):
        self._bar = None
        if live():
            from tqdm import tqdm

            self._bar = tqdm(total=total, desc=desc, unit=unit, initial=initial, file=sys.stderr,
                             dynamic_ncols=True, leave=False)
            _open_bars().append(self._bar)

    @property
    def shown(self) -> bool:
        return self._bar is not None

    def update(self, n: int = 1, **postfix: Any) -> None:
        """Advance by ``n`` and show ``postfix`` (name -> value) beside the bar."""
        if self._bar is not None:
            if postfix:
                self._bar.set_postfix(postfix, refresh=False)
            self._bar.update(n)

    def describe(self, desc: str) -> None:
        if self._bar is not None:
            self._bar.set_description_str(desc, refresh=True)

    def refresh(self) -> None:
        """Redraw now (the elapsed time ticks while nothing is counted)."""
        if self._bar is not None:
            self._bar.refresh()

    def postfix(self, **postfix: Any) -> None:
        if self._bar is not None:
            self._bar.set_postfix(postfix)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            if self._bar in _OPEN:
                _OPEN.remove(self._bar)
            self._bar = None

    def __enter__(self) -> "Bar":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def bar(total: int | None, desc: str, unit: str = "it", initial: int = 0) -> Bar:
    """:class:`Bar` (see there)."""
    return Bar(total, desc, unit, initial)


def lm_display(prefix: str = "ahs fit", quiet: bool = False
               ) -> tuple[Callable[[dict], None] | None, Callable[[], None]]:
    """The LM callback of a fit, and the function that closes its display.

    On a terminal (level NORMAL): one live line per fit, ``<prefix> <stage>`` with the
    iteration count and the energy of the last accepted step.  At level VERBOSE, or
    where the display is not shown: a line per iteration at VERBOSE
    (:func:`format_progress`), nothing at NORMAL.  ``quiet``: (None, no-op).
    """
    if quiet or level() == QUIET:
        return None, lambda: None

    verbose = level() >= VERBOSE
    if not verbose and not live():
        return None, lambda: None
    state: dict[str, Any] = {"bar": None, "stage": None}

    def callback(entry: dict) -> None:
        stage = str(entry.get("stage", "LM"))
        b = state["bar"]
        if b is None and not verbose:
            b = state["bar"] = Bar(None, f"{prefix} {stage}", unit="it")
        if b is not None:
            if stage != state["stage"]:
                b.describe(f"{prefix} {stage}")
            b.update(1, E=f"{entry['energy']:.5g}", mu=f"{entry['mu']:.1e}")
        state["stage"] = stage
        if verbose:
            _write(format_progress(entry))

    def close() -> None:
        if state["bar"] is not None:
            state["bar"].close()
        state["bar"] = state["stage"] = None

    return callback, close


def format_progress(entry: dict[str, Any]) -> str:
    """One LM history entry as a line: iteration (+ accepted, - rejected), energy,
    damping, time since the fit began, and the energy terms."""
    terms = " ".join(f"{k}={v:.4g}" for k, v in entry.get("terms", {}).items() if v)
    flag = "+" if entry.get("accepted") else "-"
    stage = f" {entry['stage']}" if "stage" in entry else ""
    return (f"LM{stage} {entry['iteration']:3d}{flag} E={entry['energy']:.6g} mu={entry['mu']:.2e} "
            f"t={entry['time_s']:.2f}s {terms}").rstrip()


def print_progress(entry: dict[str, Any]) -> None:
    """Default progress line on stderr (:func:`format_progress`)."""
    print(format_progress(entry), file=sys.stderr, flush=True)
