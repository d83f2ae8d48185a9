"""Fuzzing the sequence reader: whatever is on disk, a valid sequence or an InputError.

The property of every test: the reader returns a result that honours its contract, or
raises :class:`InputError` naming a file, never any other exception.  Derandomised
(``derandomize=True``), so a failure reproduces in CI; each test runs in a few seconds.
"""

from __future__ import annotations

import io
import json
import math
import re
import tempfile
import warnings
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from PIL import Image

from ahs.errors import InputError
from ahs.io.sequence import parse_intrinsics, read_depth_png, read_intrinsics, read_sequence
from ahs.imaging.camera import Intrinsics

FUZZ = settings(max_examples=250, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow])

VALID = {"width": 64, "height": 48, "fx": 60.0, "fy": 60.0, "cx": 31.5, "cy": 23.5,
         "depth_unit_mm": 0.125, "handedness": "left", "sensor": "x"}
KEYS = tuple(VALID)

json_scalars = st.one_of(
    st.none(), st.booleans(), st.integers(), st.integers(-(10**30), 10**30) | st.just(10**400),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=10))
json_values = st.recursive(
    json_scalars,
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner, max_size=3),
    max_leaves=8)


@st.composite
def intrinsics_docs(draw: st.DrawFn) -> object:
    """Mostly objects near a valid one (each key kept, dropped, or replaced by any JSON
    value, plus extra keys); sometimes any JSON value at all."""
    if draw(st.integers(0, 9)) == 0:
        return draw(json_values)
    d: dict[str, object] = {}
    for k in KEYS:
        how = draw(st.sampled_from(["keep"] * 12 + ["drop", "any", "number"]))
        if how == "keep":
            d[k] = VALID[k]
        elif how == "any":
            d[k] = draw(json_values)
        elif how == "number":
            d[k] = draw(st.integers(-(2**40), 2**40) | st.floats(allow_nan=True))
    d.update(draw(st.dictionaries(st.text(max_size=15), json_values, max_size=3)))
    return d


def kind_of(exc: InputError) -> str:
    """The problem of an error, without file names or numbers (hypothesis statistics)."""
    return re.sub(r"\d+", "N", str(exc).split(": ", 1)[-1])[:24]


def check_intrinsics(intr: Intrinsics) -> None:
    """What a returned Intrinsics guarantees."""
    assert isinstance(intr.width, int) and isinstance(intr.height, int)
    assert 1 <= intr.width <= 16384 and 1 <= intr.height <= 16384
    for v in (intr.fx, intr.fy, intr.depth_unit_mm):
        assert math.isfinite(v) and v > 0
    assert -intr.width <= intr.cx <= 2 * intr.width and -intr.height <= intr.cy <= 2 * intr.height
    assert intr.handedness in (None, "left", "right")
    assert intr.sensor is None or isinstance(intr.sensor, str)


@FUZZ
@given(intrinsics_docs())
def test_any_intrinsics_document(doc):
    try:
        intr = parse_intrinsics(doc, "SEQ/intrinsics.json")
    except InputError as exc:
        assert str(exc).startswith("SEQ/intrinsics.json: ") and "\n" not in str(exc)
        event("InputError")
    else:
        check_intrinsics(intr)
        event("valid")


@FUZZ
@given(st.one_of(st.binary(max_size=200),
                 intrinsics_docs().map(lambda d: json.dumps(d).encode()),
                 st.text(max_size=100).map(str.encode)))
def test_any_intrinsics_file(data):
    with tempfile.TemporaryDirectory() as tmp:
        f = Path(tmp) / "intrinsics.json"
        f.write_bytes(data)
        try:
            check_intrinsics(read_intrinsics(f))
        except InputError as exc:
            assert exc.path == f


def valid_png(h: int = 6, w: int = 5) -> bytes:
    b = io.BytesIO()
    Image.fromarray(np.arange(h * w, dtype=np.uint16).reshape(h, w) * 1000).save(b, format="PNG")
    return b.getvalue()


@st.composite
def mutated_pngs(draw: st.DrawFn) -> bytes:
    """A valid 16-bit PNG with some bytes overwritten, cut short, or both (reaches the
    header checks and the decoder rather than stopping at the signature)."""
    data = bytearray(valid_png())
    for _ in range(draw(st.integers(0, 4))):
        i = draw(st.integers(0, len(data) - 1))
        data[i] = draw(st.integers(0, 255))
    cut = draw(st.integers(0, len(data)))
    return bytes(data[:cut]) if draw(st.booleans()) else bytes(data)


@FUZZ
@given(st.one_of(st.binary(max_size=300), mutated_pngs(),
                 st.binary(max_size=100).map(lambda b: b"\x89PNG\r\n\x1a\n" + b)))
def test_any_bytes_as_a_png(data):
    with tempfile.TemporaryDirectory() as tmp:
        f = Path(tmp) / "0000.png"
        f.write_bytes(data)
        try:
            a = read_depth_png(f)
        except InputError as exc:
            assert exc.path == f and "\n" not in str(exc)
            event(kind_of(exc))
        else:
            assert a.dtype == np.uint16 and a.ndim == 2
            event("valid")


# (dtype, channels) Pillow can build an image from, and the PNG mode it becomes.
IMAGE_KINDS = [(np.uint8, 0), (np.uint8, 3), (np.uint8, 4), (np.uint8, 2), (np.uint16, 0),
               (np.bool_, 0), (np.int32, 0), (np.float32, 0), (np.uint8, 1)]


@st.composite
def images(draw: st.DrawFn, size: tuple[int, int]) -> tuple[bytes, tuple[int, int], bool]:
    """(file bytes, (w, h), is a 16-bit grey PNG) of a small random image: mostly a
    16-bit PNG of ``size`` (all zero, out of range or plausible depth), else any kind,
    size and format."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    if draw(st.integers(0, 2)) > 0:
        w, h = size
        depth = draw(st.sampled_from(["zero", "far", "plausible", "plausible", "random"]))
        hi = {"zero": 0, "far": 65535, "plausible": 8000, "random": 65535}[depth]
        lo = {"zero": 0, "far": 60000, "plausible": 0, "random": 0}[depth]
        a = rng.integers(lo, hi, (h, w), endpoint=True).astype(np.uint16)
        b = io.BytesIO()
        Image.fromarray(a).save(b, format="PNG")
        return b.getvalue(), (w, h), True
    dtype, ch = draw(st.sampled_from(IMAGE_KINDS))
    h, w = draw(st.integers(1, 12)), draw(st.integers(1, 12))
    shape = (h, w) if ch == 0 else (h, w, ch)
    if dtype is np.bool_:
        a = rng.random(shape) > 0.5
    elif dtype is np.float32:
        a = rng.uniform(-1, 1, shape).astype(np.float32)
    else:
        info = np.iinfo(dtype)
        a = rng.integers(max(info.min, -(2**31)), min(info.max, 2**31 - 1), shape,
                         endpoint=True).astype(dtype)
    fmt = draw(st.sampled_from(["PNG", "PNG", "PNG", "TIFF", "BMP", "JPEG"]))
    im = Image.fromarray(a[..., 0] if ch == 1 else a)
    b = io.BytesIO()
    try:
        im.save(b, format=fmt)
    except (OSError, ValueError, KeyError):  # Pillow cannot write that mode in that format
        im.convert("RGB").save(b, format=fmt)
        return b.getvalue(), (w, h), False
    return b.getvalue(), (w, h), fmt == "PNG" and dtype is np.uint16 and ch == 0


@st.composite
def image_lists(draw: st.DrawFn) -> tuple[tuple[int, int], list[tuple[bytes, tuple[int, int], bool]]]:
    size = (draw(st.integers(1, 12)), draw(st.integers(1, 12)))
    return size, draw(st.lists(images(size), min_size=1, max_size=3))


@settings(FUZZ, max_examples=150)
@given(image_lists(), st.sampled_from([True, True, True, False]))
def test_any_small_images_as_a_sequence(sized_frames, declare_right_size):
    size, frames = sized_frames
    with tempfile.TemporaryDirectory() as tmp:
        seq = Path(tmp) / "seq"
        seq.mkdir()
        w, h = size if declare_right_size else (13, 5)
        (seq / "intrinsics.json").write_text(json.dumps(
            {**VALID, "width": w, "height": h, "cx": w / 2, "cy": h / 2}))
        for i, (data, _, _) in enumerate(frames):
            (seq / f"{i:03d}.png").write_bytes(data)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # frames without usable depth are skipped
                s = read_sequence(seq)
        except InputError as exc:
            assert str(exc).startswith(str(seq)) and "\n" not in str(exc)
            event(kind_of(exc))
        else:
            event(f"valid, {len(s.skipped)} skipped")
            # Only 16-bit grey PNGs of the declared size get through.
            assert all(ok and fsize == (w, h) for _, fsize, ok in frames)
            assert s.raw.shape == (len(s.stems), h, w) and s.raw.dtype == np.uint16
            assert len(s.stems) + len(s.skipped) == len(frames) and len(s.stems) >= 1
