"""Where the files that ship with ahs are: the sensor and preview scenes, the experiment
configs.

The repository's top-level ``scenes/`` and ``experiments/`` are the source.  A wheel
(``pip install .``) carries copies inside the package (``ahs/scenes``, ``ahs/experiments``;
pyproject.toml maps them), so an installed ahs finds them from any working directory.
In a checkout (the package beside a ``pyproject.toml``) the repository's own folders win,
so an edited scene is used at once.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["shipped_dir", "SHIPPED"]

#: The shipped folders.
SHIPPED = ("scenes", "experiments")

_PACKAGE = Path(__file__).resolve().parent


def shipped_dir(name: str) -> Path:
    """The folder ``name`` ("scenes" or "experiments"): the checkout's top-level folder
    when ahs runs from a checkout, else the copy inside the installed package.

    Returns the first that exists (the package copy's path when neither does, for the
    caller's error message).
    """
    if name not in SHIPPED:
        raise ValueError(f"unknown shipped folder {name!r} (expected one of {', '.join(SHIPPED)})")
    repo = _PACKAGE.parent
    if (repo / "pyproject.toml").is_file() and (repo / name).is_dir():
        return repo / name
    return _PACKAGE / name
