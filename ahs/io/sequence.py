"""The one reader (and writer) of depth sequences, simulated or real (CONTRACT.md).

A sequence is a folder with ``intrinsics.json`` and one 16-bit single-channel PNG per
frame (``0`` = no measurement, value ``v`` = ``v * depth_unit_mm`` millimetres),
frames in natural-sort order of their file names (``2.png`` before ``10.png``), and an
optional ``gt/`` folder that only the simulator writes.

Every problem with the input is an :class:`~ahs.errors.InputError` whose one-line
message names the offending file, raised before anything large is decoded: the
intrinsics are checked first, then every frame's PNG header (format, bit depth,
channels, size against the intrinsics), and only then are the frames decoded.  So a
decompression bomb or an absurd declared size never reaches the decoder.

A frame without usable depth (no measurement at all, or none within
:data:`WORKING_RANGE_M`) is left out with a warning and listed in
:attr:`Sequence.skipped`; when no frame is usable the sequence is an ``InputError``.
"""

from __future__ import annotations

import difflib
import functools
import json
import math
import re
import struct
import warnings
from collections.abc import Callable, Mapping, Sequence as Seq
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from PIL import Image

from ahs.errors import InputError
from ahs.io.atomic import atomic_dir, write_json
from ahs.imaging.camera import HANDEDNESS, MAX_IMAGE_SIDE, Intrinsics

INTRINSICS = "intrinsics.json"
GT_DIR = "gt"
#: Largest frame accepted, in pixels (4096 x 4096: far beyond any depth sensor, and
#: 32 MiB of stored values a frame); a larger declared size is a broken file.
MAX_FRAME_PIXELS = 4096 * 4096
#: Largest sequence accepted, in bytes of stored values (N x W x H x 2): the reader
#: holds every frame in memory, so beyond this it would exhaust the machine.
MAX_SEQUENCE_BYTES = 4 * 2**30
#: Depths (metres) any depth sensor can measure; a frame with no depth within this
#: range holds no usable measurement (often a wrong ``depth_unit_mm``).
WORKING_RANGE_M = (0.05, 10.0)
#: An intrinsics file larger than this is not an intrinsics file (and is not read).
MAX_INTRINSICS_BYTES = 1 << 20

_REQUIRED = ("width", "height", "fx", "fy", "cx", "cy", "depth_unit_mm")
_OPTIONAL = ("handedness", "sensor")
_FRAME_FORMAT = "depth frames must be 16-bit single-channel PNG"
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
#: PNG colour type -> (name, channels) (PNG specification, IHDR).
_PNG_COLOUR = {0: ("greyscale", 1), 2: ("RGB", 3), 3: ("palette", 1),
               4: ("greyscale+alpha", 2), 6: ("RGBA", 4)}
#: Leading bytes of formats often mistaken for PNG, for the error message.
_MAGIC = ((b"\xff\xd8\xff", "JPEG"), (b"GIF8", "GIF"), (b"BM", "BMP"), (b"II*\x00", "TIFF"),
          (b"MM\x00*", "TIFF"), (b"RIFF", "RIFF/WebP"), (b"\x93NUMPY", "NumPy .npy"),
          (b"PK\x03\x04", "ZIP"), (b"P5", "PGM"))


def natural_key(name: str) -> tuple[Any, ...]:
    """Sort key that orders digit runs numerically: ``f2 < f10``, case-insensitive.

    ``re.split`` with a capture group alternates text and digits starting with text, so
    the key alternates ``str`` and ``int`` and any two keys compare position by position
    without type errors; the name itself breaks ties (``01`` vs ``1``).
    """
    parts = re.split(r"(\d+)", name)
    key = tuple(int(p) if i % 2 else p.lower() for i, p in enumerate(parts))
    return key + (name,)


def natural_sorted(names: Seq[str]) -> list[str]:
    """``names`` in natural order (see :func:`natural_key`)."""
    return sorted(names, key=natural_key)


_NUMBERED = re.compile(r"^(.*?)(\d+)$")


def frame_numbers(stems: Seq[str]) -> np.ndarray | None:
    """The video frame number of each stem, (F,) float, or None when the stems carry none.

    A stem is a frame number (CONTRACT.md's ``000``, ``008``, ...) or ends in one after a
    prefix that every stem shares (``frame_0030``, ``depth-0050``); the numbers must
    increase in the stems' order.  Anything else (``a``, ``b``; numbers that repeat or
    fall) says nothing about the timing: None.
    """
    stems = list(stems)
    if not stems:
        return None
    parts = [_NUMBERED.match(str(s)) for s in stems]
    if any(m is None for m in parts) or len({m.group(1) for m in parts}) != 1:
        return None
    n = np.array([int(m.group(2)) for m in parts], dtype=np.float64)
    return n if np.all(np.diff(n) > 0) else None


@dataclass(frozen=True)
class Sequence:
    """A depth sequence read from disk.

    Attributes:
        path: the sequence folder.
        intrinsics: camera and depth unit.
        stems: names (without ``.png``) of the usable frames, in natural order.
        raw: (N, H, W) uint16 stored values of those frames (0 = no measurement).
        has_gt: True if the folder has a ``gt/`` subfolder (simulated sequences only).
        skipped: (stem, reason) of the frames left out for holding no usable depth.
    """

    path: Path
    intrinsics: Intrinsics
    stems: tuple[str, ...]
    raw: np.ndarray
    has_gt: bool = False
    skipped: tuple[tuple[str, str], ...] = ()

    def __len__(self) -> int:
        return len(self.stems)

    @property
    def depth_unit_mm(self) -> float:
        return self.intrinsics.depth_unit_mm

    @functools.cached_property
    def depth_m(self) -> np.ndarray:
        """(N, H, W) float32 z-depth in metres (0 = no measurement); computed once."""
        return (self.raw.astype(np.float32) * np.float32(self.intrinsics.depth_unit_m))

    def depth(self, i: int) -> np.ndarray:
        """(H, W) float64 z-depth in metres of frame ``i``."""
        return self.raw[i].astype(np.float64) * self.intrinsics.depth_unit_m

    def frame_path(self, i: int) -> Path:
        return self.path / f"{self.stems[i]}.png"

    @property
    def gt_dir(self) -> Path | None:
        """``path / "gt"`` if it exists."""
        return self.path / GT_DIR if self.has_gt else None


# -- intrinsics.json --------------------------------------------------------------------
def _show(value: Any) -> str:
    """A JSON value as the user wrote it, kept short enough for a one-line message."""
    try:
        text = json.dumps(value, allow_nan=True)
    except (TypeError, ValueError, RecursionError):  # ValueError: an int beyond the digit limit
        text = "a huge number" if isinstance(value, int) else type(value).__name__
    kind = {str: " (a string)", bool: " (a boolean)", list: " (a list)", dict: " (an object)",
            type(None): ""}.get(type(value), "")
    return (text if len(text) <= 40 else text[:37] + "...") + kind


def _number(d: Mapping[str, Any], key: str) -> float | None:
    """``d[key]`` as a finite float, or None if it is no finite JSON number."""
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None  # bool is an int in Python, but true is no focal length
    try:
        f = float(v)
    except OverflowError:  # an integer too large for a float
        return None
    return f if math.isfinite(f) else None


def _check_keys(d: Mapping[str, Any], path: Path) -> None:
    """Every required key present; a missing one may be misspelt among the extra keys."""
    missing = [k for k in _REQUIRED if k not in d]
    if not missing:
        return
    extra = [str(k) for k in d if k not in _REQUIRED + _OPTIONAL]
    hints = []
    for k in missing:
        close = difflib.get_close_matches(k, extra, n=1, cutoff=0.6)
        if close:
            hints.append(f"{close[0]!r} for {k!r}?")
    hint = f" (a misspelling: {', '.join(hints)})" if hints else ""
    raise InputError(f"missing key(s) {', '.join(missing)}{hint}; required: "
                     f"{', '.join(_REQUIRED)}", path)


def _check_size(d: Mapping[str, Any], path: Path) -> tuple[int, int]:
    """(width, height): positive integers, not absurd alone or together."""
    size = []
    for key in ("width", "height"):
        v = d[key]
        if isinstance(v, int) and not isinstance(v, bool):
            n = v  # exact, even beyond the range of a float
        else:
            # An integral float (640.0) is what some JSON writers give for an integer.
            f = _number(d, key)
            n = int(f) if f is not None and f.is_integer() else 0
        if n < 1:
            raise InputError(f"{key} must be a positive integer, got {_show(v)}", path)
        if n > MAX_IMAGE_SIDE:
            raise InputError(f"{key} {_show(v)} is absurd: at most {MAX_IMAGE_SIDE} pixels", path)
        size.append(n)
    w, h = size
    if w * h > MAX_FRAME_PIXELS:
        raise InputError(f"a {w}x{h} frame is absurdly large ({w * h} pixels, at most "
                         f"{MAX_FRAME_PIXELS})", path)
    return w, h


def _check_camera(d: Mapping[str, Any], w: int, h: int, path: Path) -> tuple[float, ...]:
    """(fx, fy, cx, cy, depth_unit_mm): finite numbers, the focal lengths and the depth
    unit positive, the principal point at most one image size outside the image (a
    cropped sensor image moves it off-centre, never that far)."""
    out = []
    for key in ("fx", "fy", "depth_unit_mm"):
        f = _number(d, key)
        if f is None or f <= 0:
            what = " of millimetres per stored depth step" if key == "depth_unit_mm" else ""
            raise InputError(f"{key} must be a positive number{what}, got {_show(d[key])}",
                             path)
        out.append(f)
    for key, size in (("cx", w), ("cy", h)):
        f = _number(d, key)
        if f is None:
            raise InputError(f"{key} must be a number, got {_show(d[key])}", path)
        if not -size <= f <= 2 * size:
            raise InputError(f"principal point {key} = {_show(d[key])} is far outside the "
                             f"{w}x{h} image (expected within {-size}..{2 * size})", path)
        out.append(f)
    fx, fy, unit, cx, cy = out
    return fx, fy, cx, cy, unit


def _check_optional(d: Mapping[str, Any], path: Path) -> tuple[str | None, str | None]:
    """(handedness, sensor); ``null`` is the same as leaving a key out."""
    hand, sensor = d.get("handedness"), d.get("sensor")
    if hand is not None and hand not in HANDEDNESS:
        raise InputError(f"handedness must be {' or '.join(map(json.dumps, HANDEDNESS))} "
                         f"(or absent), got {_show(hand)}", path)
    if sensor is not None and not isinstance(sensor, str):
        raise InputError(f"sensor must be a string (free text), got {_show(sensor)}", path)
    return hand, sensor


def parse_intrinsics(d: Any, path: str | Path) -> Intrinsics:
    """Validate an ``intrinsics.json`` document (already parsed) into :class:`Intrinsics`.

    Extra keys are allowed (CONTRACT.md extends by adding); known keys must have
    the right type.

    Raises:
        InputError: naming ``path``, for the first problem found.
    """
    path = Path(path)
    if not isinstance(d, dict):
        raise InputError(f"expected a JSON object {{\"width\": .., \"height\": .., \"fx\": .., "
                         f"...}}, got {_show(d)}", path)
    _check_keys(d, path)
    w, h = _check_size(d, path)
    fx, fy, cx, cy, unit = _check_camera(d, w, h, path)
    hand, sensor = _check_optional(d, path)
    try:  # Intrinsics checks again; should it ever be stricter, still one line
        return Intrinsics(w, h, fx, fy, cx, cy, unit, handedness=hand, sensor=sensor)
    except (TypeError, ValueError) as exc:
        raise InputError(f"invalid intrinsics: {exc}", path) from None


def read_intrinsics(path: str | Path) -> Intrinsics:
    """Read and validate an ``intrinsics.json`` file (see :func:`parse_intrinsics`).

    Raises:
        InputError: missing, unreadable, too large, not JSON, not an object, missing
            keys, values of the wrong type or out of range.
    """
    path = Path(path)
    if not path.exists():
        raise InputError("no intrinsics file (expected intrinsics.json, see CONTRACT.md)", path)
    if not path.is_file():
        raise InputError("is not a file (expected the intrinsics JSON file)", path)
    try:
        if path.stat().st_size > MAX_INTRINSICS_BYTES:
            raise InputError(f"{path.stat().st_size} bytes is far too large for an "
                             f"intrinsics file", path)
        text = path.read_bytes().decode("utf-8-sig")  # -sig: tolerate a byte-order mark
    except UnicodeDecodeError:
        raise InputError("not a UTF-8 JSON file", path) from None
    except OSError as exc:
        raise InputError(f"cannot read ({exc.strerror or exc})", path) from None
    try:
        d = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"not valid JSON ({exc.msg} at line {exc.lineno}, column "
                         f"{exc.colno})", path) from None
    except RecursionError:
        raise InputError("not valid JSON (nested too deeply)", path) from None
    except ValueError as exc:  # e.g. an integer beyond Python's digit limit
        raise InputError(f"not valid JSON ({str(exc).split(':', 1)[0]})", path) from None
    return parse_intrinsics(d, path)


# -- PNG frames -------------------------------------------------------------------------
@dataclass(frozen=True)
class PngHeader:
    """What a PNG's IHDR chunk declares (read without decoding the image)."""

    width: int
    height: int
    bit_depth: int
    colour_type: int


def read_png_header(path: str | Path) -> PngHeader:
    """The IHDR header of a 16-bit single-channel PNG depth frame.

    Raises:
        InputError: unreadable, empty, not a PNG (with the format found), a corrupt
            header, or not 16-bit single-channel.
    """
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(33)  # signature (8) + IHDR length, type, data (4 + 4 + 13)
    except OSError as exc:
        raise InputError(f"cannot read ({exc.strerror or exc})", path) from None
    if not head:
        raise InputError(f"empty file; {_FRAME_FORMAT}", path)
    if not head.startswith(_PNG_SIGNATURE):
        found = next((name for magic, name in _MAGIC if head.startswith(magic)), None)
        what = f"{found} data" if found else "unrecognised data"
        raise InputError(f"not a PNG file ({what}); {_FRAME_FORMAT}", path)
    if len(head) < 33 or head[12:16] != b"IHDR":
        raise InputError("truncated or corrupt PNG (no IHDR header)", path)
    w, h, depth, colour = struct.unpack(">IIBB", head[16:26])
    if w == 0 or h == 0 or colour not in _PNG_COLOUR:
        raise InputError(f"corrupt PNG header ({w}x{h}, colour type {colour})", path)
    name, channels = _PNG_COLOUR[colour]
    if (depth, colour) != (16, 0):
        chan = f", {channels} channels" if channels > 1 else ""
        raise InputError(f"{depth}-bit {name} image{chan}; {_FRAME_FORMAT}", path)
    return PngHeader(w, h, depth, colour)


def _decode_png(path: Path, hdr: PngHeader) -> np.ndarray:
    """Decode a frame whose header was checked: (H, W) uint16."""
    try:
        # Pillow's decompression-bomb guard only warns below 2 * MAX_IMAGE_PIXELS: make
        # it an error (the size was bounded already, this is a second line of defence).
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            with Image.open(path, formats=["PNG"]) as im:
                im.load()
                a = np.asarray(im)
    except Exception as exc:  # noqa: BLE001
        # Pillow reports corrupt data with many types (OSError, SyntaxError, ValueError,
        # struct.error, EOFError, zlib.error, DecompressionBombError...): each is a
        # broken file here, the user's to fix, not a bug.
        reason = (str(exc).splitlines() or [type(exc).__name__])[0][:120]
        raise InputError(f"unreadable or truncated PNG ({reason})", path) from None
    if a.shape != (hdr.height, hdr.width):
        raise InputError(f"decoded as {a.shape}, not one {hdr.width}x{hdr.height} channel; "
                         f"{_FRAME_FORMAT}", path)
    if a.dtype != np.uint16:  # "I;16B" (big-endian) or "I" (int32) from other Pillows
        if a.size and (a.min() < 0 or a.max() > 65535):
            raise InputError("values outside the 16-bit range", path)
        a = a.astype(np.uint16)
    return a


def read_depth_png(path: str | Path) -> np.ndarray:
    """Read one 16-bit single-channel PNG as (H, W) uint16.

    Raises:
        InputError: missing, not a PNG, truncated/unreadable, or not 16-bit grey.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("no such file", path)
    hdr = read_png_header(path)
    if hdr.width * hdr.height > MAX_FRAME_PIXELS:
        raise InputError(f"declares {hdr.width}x{hdr.height} pixels, absurdly large for a "
                         f"depth frame (at most {MAX_FRAME_PIXELS})", path)
    return _decode_png(path, hdr)


def _frame_problem(a: np.ndarray, unit_mm: float) -> str | None:
    """Why frame ``a`` (stored values) holds no usable depth, or None if it does."""
    measured = a[a > 0]
    if measured.size == 0:
        return "no depth measurement (all pixels are 0)"
    lo, hi = (z * 1e3 / unit_mm for z in WORKING_RANGE_M)  # in stored steps
    if np.any((measured >= lo) & (measured <= hi)):
        return None
    zmin, zmax = (f"{float(v) * unit_mm * 1e-3:.3g}" for v in (measured.min(), measured.max()))
    got = zmin if zmin == zmax else f"{zmin}-{zmax}"
    return (f"no depth within the working range {WORKING_RANGE_M[0]:g}-"
            f"{WORKING_RANGE_M[1]:g} m (measured {got} m; is depth_unit_mm = {unit_mm:g} right?)")


def _list_frames(path: Path) -> dict[str, Path]:
    """Frame files by stem: visible ``*.png`` files (any case) of the folder.

    Raises:
        InputError: the folder cannot be listed, is empty, has no PNG, or two frames
            share a stem.
    """
    try:
        entries = sorted(path.iterdir())
    except OSError as exc:
        raise InputError(f"cannot list the folder ({exc.strerror or exc})", path) from None
    visible = [p for p in entries if not p.name.startswith(".")]
    if not visible:
        raise InputError("empty folder; a sequence folder holds intrinsics.json and 16-bit "
                         "PNG depth frames (CONTRACT.md)", path)
    by_stem: dict[str, Path] = {}
    for p in visible:
        if p.suffix.lower() != ".png" or not p.is_file():
            continue
        if p.stem in by_stem:
            raise InputError(f"two frames with the stem {p.stem!r} ({by_stem[p.stem].name}, "
                             f"{p.name})", p)
        by_stem[p.stem] = p
    if not by_stem:
        others = [p.name for p in visible if p.name != INTRINSICS]
        found = (f"; found only {', '.join(others[:3])}{', ...' if len(others) > 3 else ''}"
                 if others else "")
        raise InputError(f"no depth frames (*.png) in the sequence folder{found}", path)
    return by_stem


def read_sequence(path: str | Path) -> Sequence:
    """Read and validate a sequence folder (CONTRACT.md).

    Frames without usable depth are left out with a warning (see the module doc).

    Raises:
        InputError: naming the file, for: a missing path or a path that is a file; an
            empty folder or one without PNG frames; missing/malformed intrinsics;
            unreadable, truncated, non-PNG, 8-bit, multi-channel or palette frames;
            frames whose size differs from the declared one; a sequence too large to
            hold in memory; no frame with usable depth.
    """
    path = Path(path)
    if not path.exists():
        raise InputError("no such sequence folder", path)
    if not path.is_dir():
        raise InputError("is a file, expected a sequence folder (intrinsics.json + *.png)", path)
    by_stem = _list_frames(path)
    intr = read_intrinsics(path / INTRINSICS)
    stems = natural_sorted(list(by_stem))
    size = len(stems) * intr.width * intr.height * 2
    if size > MAX_SEQUENCE_BYTES:
        raise InputError(f"{len(stems)} frames of {intr.width}x{intr.height} would need "
                         f"{size / 2**30:.1f} GiB (at most {MAX_SEQUENCE_BYTES / 2**30:.0f}); "
                         f"split the sequence", path)
    # Every header first (cheap): a bad frame late in the sequence fails before any
    # frame is decoded, and no declared size reaches the decoder unchecked.
    headers = []
    for i, s in enumerate(stems):
        hdr = read_png_header(by_stem[s])
        if (hdr.width, hdr.height) != (intr.width, intr.height):
            also = f" (as {by_stem[stems[0]].name} is)" if i else ""
            raise InputError(f"frame is {hdr.width}x{hdr.height} but {INTRINSICS} declares "
                             f"{intr.width}x{intr.height}{also}", by_stem[s])
        headers.append(hdr)
    raw = np.empty((len(stems), intr.height, intr.width), dtype=np.uint16)
    problems: dict[str, str] = {}
    for i, (s, hdr) in enumerate(zip(stems, headers)):
        raw[i] = _decode_png(by_stem[s], hdr)
        why = _frame_problem(raw[i], intr.depth_unit_mm)
        if why is not None:
            problems[s] = why
    if len(problems) == len(stems):
        names = [by_stem[s].name for s in stems]
        also = (f"; likewise {', '.join(names[1:4])}{', ...' if len(names) > 4 else ''}"
                if len(names) > 1 else "")
        raise InputError(f"no frame has usable depth ({names[0]}: {problems[stems[0]]}{also})",
                         path)
    for s, why in problems.items():
        warnings.warn(f"{by_stem[s]}: skipped, {why}", stacklevel=2)
    keep = [i for i, s in enumerate(stems) if s not in problems]
    if problems:
        raw = raw[keep]
    raw.setflags(write=False)
    return Sequence(path, intr, tuple(stems[i] for i in keep), raw, (path / GT_DIR).is_dir(),
                    tuple((s, problems[s]) for s in stems if s in problems))


@dataclass(frozen=True)
class GroundTruth:
    """What the simulator writes under ``gt/`` (CONTRACT.md).

    Attributes:
        frames: per stem, the true posed surface (V (n, 3) metres camera frame, F (m, 3)).
        rest: the true surface in the rest pose (V, F).
        params: the true shape and pose parameters (JSON-serialisable).
    """

    frames: Mapping[str, tuple[npt.ArrayLike, npt.ArrayLike]]
    rest: tuple[npt.ArrayLike, npt.ArrayLike]
    params: Mapping[str, Any]


_STEM_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")


def write_sequence(
    path: str | Path,
    intrinsics: Intrinsics,
    stems: Seq[str],
    depth_m: npt.ArrayLike,
    gt: GroundTruth | None = None,
    extra: Callable[[Path], None] | None = None,
) -> Path:
    """Write a sequence folder atomically (readers see the old folder or the new one).

    Args:
        path: target folder (replaced if it exists).
        intrinsics: written as ``intrinsics.json``.
        stems: frame names without extension; their natural order must be the order
            given (it defines the frame order on reading).
        depth_m: (N, H, W) z-depth in metres; 0, negative or non-finite = no measurement.
            Quantised to ``round(z / depth_unit)``.
        gt: optional ground truth, written to ``gt/frames/<stem>.ply``, ``gt/rest.ply``,
            ``gt/params.json``.
        extra: optional callback receiving the temporary folder, to add more files that
            become visible atomically with the rest.
    Returns:
        the folder path.
    Raises:
        ValueError: inconsistent arguments (shapes, stems, depth beyond the 16-bit range).
    """
    from ahs.io.ply import write_ply

    d = np.asarray(depth_m, dtype=np.float64)
    stems = list(stems)
    if d.ndim != 3 or d.shape[1:] != (intrinsics.height, intrinsics.width):
        raise ValueError(f"depth must be (N, {intrinsics.height}, {intrinsics.width}), "
                         f"got {d.shape}")
    if len(stems) != d.shape[0]:
        raise ValueError(f"{len(stems)} stems for {d.shape[0]} frames")
    if len(set(stems)) != len(stems):
        raise ValueError("stems must be unique")
    for s in stems:
        if not _STEM_RE.match(s) or s.lower().endswith(".png"):
            raise ValueError(f"stem {s!r} is not a plain file name (letters, digits, _ . -)")
    if natural_sorted(stems) != stems:
        raise ValueError("stems are not in natural-sort order, so the frame order would "
                         f"change on reading (e.g. use zero-padded numbers): {stems[:5]}...")
    unit_m = intrinsics.depth_unit_m
    valid = np.isfinite(d) & (d > 0)
    q = np.zeros(d.shape, dtype=np.float64)
    q[valid] = np.rint(d[valid] / unit_m)
    if q.max(initial=0) > 65535:
        zmax = float(d[valid].max())
        raise ValueError(f"depth {zmax:.3f} m exceeds the 16-bit range of depth unit "
                         f"{intrinsics.depth_unit_mm} mm ({65535 * unit_m:.3f} m)")
    q16 = q.astype(np.uint16)
    path = Path(path)
    with atomic_dir(path, kind="sequence") as tmp:
        write_json(tmp / INTRINSICS, intrinsics.to_dict())
        for s, frame in zip(stems, q16):
            Image.fromarray(frame).save(tmp / f"{s}.png", format="PNG")
        if gt is not None:
            missing = [s for s in stems if s not in gt.frames]
            if missing:
                raise ValueError(f"ground truth lacks frames {missing[:5]}")
            for s in stems:
                v, f = gt.frames[s]
                write_ply(tmp / GT_DIR / "frames" / f"{s}.ply", v, f)
            write_ply(tmp / GT_DIR / "rest.ply", *gt.rest, comment="rest pose")
            write_json(tmp / GT_DIR / "params.json", dict(gt.params))
        if extra is not None:
            extra(tmp)
    return path

