"""Output folders that never destroy what ahs did not write (CONTRACT.md "Output folders").

Every folder a command writes as a whole (a fit, a sequence, a model export, masks, a
report, a posterior, a study's tree) carries a marker, ``.ahs-output.json``::

    {"format": "ahs-output", "kind": "fit", "ahs": "0.1.0",
     "files": ["result.json", "rest.ply", "frames/000.ply", ...]}

``files`` lists every file ahs wrote there (paths relative to the folder).  A folder is
recognised as an earlier output by its marker, never by guessing from its contents, and
it counts as ahs's only if everything in it is accounted for: listed in the marker,
inside a nested output with a marker of its own (a fit's ``posterior/``, a study's
``fits/<name>/``), or one of ahs's own dot-files (``.ahs-*``: markers, locks, the
work folder of an interrupted sampler).

:func:`check_output` applies the policy that every command shares:

====================================================  ===================================
``--out`` is ...                                      then
====================================================  ===================================
missing, or an empty folder                           created
an earlier output of the same kind, all ahs's         replaced atomically with ``--force``;
                                                      without it a one-line error
anything else: a folder ahs did not write, one that   refused with one line (exit 2),
holds a file ahs did not write, another kind of       nothing touched, with or without
output, a file, a link, the input itself, a folder    ``--force``
holding the input, a folder inside the input
====================================================  ===================================

The replacement itself is :func:`ahs.io.atomic.atomic_dir` (``kind=`` writes the
marker): the earlier output stays whole until the new one is complete.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

from ahs.errors import InputError

__all__ = ["MARKER", "KINDS", "Marker", "read_marker", "is_output", "foreign_files", "check_output",
           "manifest", "write_marker", "claim", "exclusive_lock", "check_file_output"]

MARKER = ".ahs-output.json"
FORMAT = "ahs-output"
#: Names that are ahs's own bookkeeping wherever they appear (markers, locks, work folders).
OWN_PREFIX = ".ahs-"

#: The kinds of output, and how a message names them.
KINDS: dict[str, str] = {
    "fit": "fit",
    "sequence": "simulated sequence",
    "model": "model export",
    "masks": "mask folder",
    "report": "report",
    "posterior": "posterior",
    "study": "study output tree",
}


@dataclass(frozen=True)
class Marker:
    """The marker of an output folder.

    Attributes:
        kind: one of :data:`KINDS`.
        files: the files ahs wrote there, relative POSIX paths.
    """

    kind: str
    files: frozenset[str]


def read_marker(folder: str | Path) -> Marker | None:
    """The marker of ``folder``; None when it has none or an unreadable one (then the
    folder is not recognised as ahs's)."""
    p = Path(folder) / MARKER
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT or doc.get("kind") not in KINDS:
        return None
    files = doc.get("files", [])
    if not isinstance(files, list) or not all(isinstance(f, str) for f in files):
        return None
    return Marker(doc["kind"], frozenset(files))


def is_output(folder: str | Path, kind: str) -> bool:
    """Whether ``folder`` is a (complete) output of ``kind`` written by ahs."""
    folder = Path(folder)
    m = read_marker(folder) if folder.is_dir() and not folder.is_symlink() else None
    return m is not None and m.kind == kind


def _walk(root: Path) -> tuple[list[Path], list[Path]]:
    """The files and links under ``root`` (sorted), leaving out ahs's own dot-files and
    the contents of nested outputs (folders with a readable marker of their own), and
    those nested output folders."""
    files: list[Path] = []
    nested: list[Path] = []

    def walk(d: Path) -> None:
        for e in sorted(d.iterdir()):
            if e.name.startswith(OWN_PREFIX):
                continue
            if e.is_dir() and not e.is_symlink():
                if read_marker(e) is not None:
                    nested.append(e)
                else:
                    walk(e)
            else:
                files.append(e)

    walk(root)
    return files, nested


def manifest(folder: str | Path) -> list[str]:
    """Every file under ``folder`` (relative POSIX paths, sorted), leaving out ahs's own
    dot-files and nested outputs (folders with a marker of their own)."""
    root = Path(folder)
    return [f.relative_to(root).as_posix() for f in _walk(root)[0]]


def write_marker(folder: str | Path, kind: str, files: Iterable[str] | None = None) -> None:
    """Write ``folder``'s marker (atomically), listing ``files`` (default: its
    :func:`manifest`)."""
    from ahs.version import __version__
    from ahs.io.atomic import write_json

    if kind not in KINDS:
        raise ValueError(f"unknown output kind {kind!r}")
    names = sorted(set(manifest(folder) if files is None else files))
    write_json(Path(folder) / MARKER, {"format": FORMAT, "kind": kind, "ahs": __version__, "files": names})


def claim(folder: str | Path, kind: str, *paths: str | Path) -> None:
    """Add ``paths`` (files in ``folder``, written by ahs) to ``folder``'s marker,
    creating the marker if needed: for outputs that grow file by file (a study's tree)."""
    folder = Path(folder)
    m = read_marker(folder)
    if m is not None and m.kind != kind:
        raise ValueError(f"{folder} is a {m.kind} output, not a {kind}")
    rel = {Path(p).resolve().relative_to(folder.resolve()).as_posix() for p in paths}
    write_marker(folder, kind, (m.files if m is not None else frozenset()) | rel)


def foreign_files(folder: str | Path) -> list[Path]:
    """Files and links under ``folder`` that ahs did not write (see the module's
    docstring); all of them when the folder has no marker."""
    root = Path(folder)
    m = read_marker(root)
    listed = m.files if m is not None else frozenset()
    files, nested = _walk(root)
    out = [f for f in files if f.relative_to(root).as_posix() not in listed]
    for n in nested:
        out.extend(foreign_files(n))
    return sorted(out)


def _inside(a: Path, b: Path) -> bool:
    """Whether ``a`` is ``b`` or lies under it (both resolved)."""
    return a == b or b in a.parents


def check_output(out: str | Path, kind: str, force: bool = False, inputs: Iterable[str | Path | None] = (),
                 option: str = "--out") -> bool:
    """Apply the output policy (module docstring) to ``out`` before any work is done.

    Args:
        out: the folder the command is about to write.
        kind: the kind of output it writes (:data:`KINDS`).
        force: the user asked to replace an earlier output of the same kind.
        inputs: folders the command reads (None entries are ignored): ``out`` may not be
            one of them, hold one, or lie inside one.
        option: how the command line names ``out`` (for the messages).
    Returns:
        True when ``out`` holds an earlier output that will be replaced; False when it
        is new (missing or empty).
    Raises:
        InputError: ``out`` must not be written (one line naming it and saying why).
    """
    if kind not in KINDS:
        raise ValueError(f"unknown output kind {kind!r}")
    out = Path(out)
    what = KINDS[kind]
    r = out.resolve()
    for i in inputs:
        if i is None:
            continue
        ri = Path(i).resolve()
        if r == ri:
            raise InputError(f"{option} is the input {i}; write to another folder", out)
        if _inside(ri, r):
            raise InputError(f"{option} holds the input {i}; write to another folder", out)
        if _inside(r, ri):
            raise InputError(f"{option} lies inside the input {i}, which ahs never writes into; "
                             "write to another folder", out)
    if out.is_symlink():
        raise InputError(f"{option} is a symbolic link; refusing to replace it", out)
    if not out.exists():
        return False
    if not out.is_dir():
        raise InputError(f"{option} exists and is not a folder; refusing to overwrite it", out)
    try:
        empty = not any(out.iterdir())
    except OSError as exc:
        raise InputError(f"{option} cannot be read ({exc.strerror})", out) from None
    if empty:
        return False
    m = read_marker(out)
    if m is None:
        raise InputError(f"{option} is a non-empty folder that ahs did not write; refusing to touch it "
                         "(choose a new or empty folder)", out)
    if m.kind != kind:
        raise InputError(f"{option} holds an ahs {KINDS[m.kind]}, not a {what}; refusing to replace it", out)
    foreign = foreign_files(out)
    if foreign:
        names = ", ".join(p.relative_to(out).as_posix() for p in foreign[:3]) + (" ..." if len(foreign) > 3 else "")
        raise InputError(f"{option} holds files ahs did not write ({names}); refusing to replace it "
                         "(move them away or choose another folder)", out)
    if not force:
        raise InputError(f"{option} holds an earlier {what}; rerun with --force to replace it", out)
    return True


def check_file_output(path: str | Path, fmt: str, force: bool = False, option: str = "--json") -> None:
    """The output policy for a single JSON file that ahs writes (a benchmark's numbers):
    a missing file is written; an existing one only if it is ahs's (its ``"format"`` is
    ``fmt``) and ``force``; anything else is refused with one line."""
    path = Path(path)
    if path.is_symlink() or (path.exists() and not path.is_file()):
        raise InputError(f"{option} exists and is not a plain file; refusing to replace it", path)
    if not path.exists():
        return
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        doc = None
    if not isinstance(doc, dict) or doc.get("format") != fmt:
        raise InputError(f"{option} exists and was not written by ahs; refusing to overwrite it", path)
    if not force:
        raise InputError(f"{option} holds earlier results; rerun with --force to replace them", path)


@contextlib.contextmanager
def exclusive_lock(path: str | Path, what: str) -> Iterator[None]:
    """Hold an exclusive advisory lock on the file ``path`` (created if missing) for the
    block; another holder makes it a one-line error instead of two writers racing.

    The file is removed when the block ends (no stray file is left in an output
    folder).  Removing a lock file races with a process that opened it just before:
    it would then hold a lock on a file no longer there.  So a lock is only taken as
    held once ``path`` still names the locked file; otherwise the open is retried.
    """
    import fcntl

    path = Path(path)
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise InputError(f"another ahs process is writing {what}; wait for it to finish", path.parent) from None
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)  # the holder before us removed it: lock the new one
    try:
        yield
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)
        os.close(fd)
