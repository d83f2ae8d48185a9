"""Atomic file and folder writes: a crash or kill never leaves a half-written file.

Everything is written to a temporary sibling and renamed into place; ``os.replace``
is atomic on POSIX when source and target are on the same file system, which a
sibling guarantees.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any


def _default_mode(directory: bool) -> int:
    """The mode a plain ``open``/``mkdir`` would give: 0o666 / 0o777 less the umask
    (``mkstemp``/``mkdtemp`` make owner-only temporaries, which must not leak into
    the outputs)."""
    mask = os.umask(0)
    os.umask(mask)
    return (0o777 if directory else 0o666) & ~mask


#: Put in every temporary folder at its creation: only folders that carry it (or the
#: moved-aside ``d`` of a replacement) are ever removed as stale temporaries.
_PARTIAL = ".ahs-partial"


def _remove_stale(path: Path) -> None:
    """Temporary folders of ``path`` left by a writer that was killed (``kill -9``):
    ``.<name>.*.tmp`` holding ahs's sentinel, or ``.<name>.*.old`` holding only the
    moved-aside earlier output."""
    for p in path.parent.glob(f".{path.name}.*"):
        if not p.is_dir() or p.is_symlink():
            continue
        if p.name.endswith(".tmp") and (p / _PARTIAL).is_file():
            if not _in_use(p / _PARTIAL):
                shutil.rmtree(p, ignore_errors=True)
        elif p.name.endswith(".old") and {e.name for e in p.iterdir()} <= {"d"}:
            if (p / "d").exists() and not path.exists():
                # Killed between moving the earlier output aside and moving the new one
                # in: the earlier output goes back, whole.
                os.replace(p / "d", path)
            shutil.rmtree(p, ignore_errors=True)


def _in_use(sentinel: Path) -> bool:
    """Whether a live writer holds the lock on a temporary folder's sentinel."""
    try:
        fd = os.open(sentinel, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return False
    except BlockingIOError:
        return True
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` on success.

    On an exception the temporary file is removed and ``path`` is left as it was.
    The temporary name keeps the suffix of ``path`` so that writers that pick the
    format from the suffix (PNG, PLY) keep working.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix + ".tmp" + path.suffix,
                               dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        if tmp_path.exists():
            os.chmod(tmp_path, _default_mode(False))
        os.replace(tmp_path, path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


def write_text(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically (UTF-8)."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_json(path: str | Path, obj: Any) -> None:
    """Write ``obj`` as indented JSON to ``path`` atomically."""
    write_text(path, json.dumps(obj, indent=2, sort_keys=False, allow_nan=False) + "\n")


@contextlib.contextmanager
def atomic_dir(path: str | Path, kind: str | None = None) -> Iterator[Path]:
    """Yield a temporary folder beside ``path``; it replaces ``path`` on success.

    Used for outputs made of several files (a fit, a sequence): readers see either
    the old folder or the complete new one.  An existing ``path`` is moved aside and
    deleted only after the new folder is in place.  Temporaries of ``path`` that a
    killed writer left behind are removed first.

    ``kind`` (see :mod:`ahs.io.outputs`) writes the output's marker, listing every file
    written, so that a later command recognises the folder as ahs's.  Whether ``path``
    may be replaced at all is decided before, by :func:`ahs.io.outputs.check_output`.
    """
    from ahs.io.outputs import write_marker

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale(path)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    # The writer holds a lock on the sentinel while it works, so that a second writer's
    # clean-up never takes this folder for a dead writer's leftover.
    lock = os.open(tmp / _PARTIAL, os.O_RDWR | os.O_CREAT, 0o600)
    fcntl.flock(lock, fcntl.LOCK_EX)
    try:
        yield tmp
        (tmp / _PARTIAL).unlink()
        if kind is not None:
            write_marker(tmp, kind)
        os.chmod(tmp, _default_mode(True))
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".old", dir=path.parent))
            os.replace(path, old / "d")
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        os.close(lock)
