"""Bad input: one line naming the file and the problem, never a traceback, no output.

Each case starts from a small valid sequence (three 64x48 16-bit frames of a tilted
surface and a valid ``intrinsics.json``), breaks one thing, and checks that the
reader (or the config loader) raises one :class:`InputError` whose message starts with
the culprit file and names the problem; the CLI tests check that ``ahs segment`` and
``ahs fit`` turn it into exit status 2, one ``ahs: error:`` line on stderr and no
output folder.  Everything is rejected before any fitting starts, so these are fast.
"""

from __future__ import annotations

import json
import struct
import warnings
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from ahs.errors import InputError
from ahs.io.sequence import read_depth_png, read_sequence

W, H = 64, 48
INTR = {"width": W, "height": H, "fx": 60.0, "fy": 60.0, "cx": 31.5, "cy": 23.5,
        "depth_unit_mm": 0.125, "handedness": "right", "sensor": "test rig"}
STEMS = ("0000", "0001", "0002")


def depth_frame(i: int = 0, unit_mm: float = 0.125) -> np.ndarray:
    """A plausible (H, W) uint16 frame: a surface tilted from 0.6 to 0.95 m, dropouts."""
    yy, xx = np.mgrid[0:H, 0:W]
    z = 0.6 + 0.004 * xx + 0.002 * yy + 0.01 * i
    q = np.rint(z / (unit_mm * 1e-3)).astype(np.uint16)
    q[:4] = 0  # no measurement along the top
    return q


def write_seq(path: Path, frames: list[np.ndarray] | None = None, **intr) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    (path / "intrinsics.json").write_text(json.dumps({**INTR, **intr}))
    for i, s in enumerate(STEMS):
        Image.fromarray(depth_frame(i) if frames is None else frames[i]).save(path / f"{s}.png")
    return path


@pytest.fixture
def seq(tmp_path: Path) -> Path:
    return write_seq(tmp_path / "seq")


def png_bytes(width: int, height: int, bit_depth: int, colour: int, idat: bytes | None = None
              ) -> bytes:
    """A PNG with any IHDR (Pillow writes neither 16-bit RGB nor absurd sizes)."""
    channels = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}[colour]
    if idat is None:
        row = 1 + (width * channels * bit_depth + 7) // 8
        idat = zlib.compress(bytes(row * height))

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))

    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, colour, 0, 0, 0)
    plte = chunk(b"PLTE", bytes(3 * 256)) if colour == 3 else b""
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + plte + chunk(b"IDAT", idat)
            + chunk(b"IEND", b""))


# -- the cases --------------------------------------------------------------------------
def set_intr(**change: object) -> Callable[[Path], None]:
    def mutate(p: Path) -> None:
        (p / "intrinsics.json").write_text(json.dumps({**INTR, **change}))
    return mutate


def drop_intr(*keys: str, **add: object) -> Callable[[Path], None]:
    def mutate(p: Path) -> None:
        (p / "intrinsics.json").write_text(json.dumps(
            {**{k: v for k, v in INTR.items() if k not in keys}, **add}))
    return mutate


def intr_text(text: str | bytes) -> Callable[[Path], None]:
    def mutate(p: Path) -> None:
        f = p / "intrinsics.json"
        f.write_bytes(text) if isinstance(text, bytes) else f.write_text(text)
    return mutate


def frame_bytes(data: bytes | Callable[[bytes], bytes], stem: str = "0001"
                ) -> Callable[[Path], None]:
    def mutate(p: Path) -> None:
        f = p / f"{stem}.png"
        f.write_bytes(data(f.read_bytes()) if callable(data) else data)
    return mutate


def frame_image(a: np.ndarray, stem: str = "0001", **save: object) -> Callable[[Path], None]:
    def mutate(p: Path) -> None:
        Image.fromarray(a).save(p / f"{stem}.png", **save)
    return mutate


def all_frames(a: np.ndarray, **intr: object) -> Callable[[Path], None]:
    def mutate(p: Path) -> None:
        write_seq(p, [a] * len(STEMS), **intr)
    return mutate


def intrinsics_dir(p: Path) -> None:
    (p / "intrinsics.json").unlink()
    (p / "intrinsics.json").mkdir()


def other_files_only(p: Path) -> None:
    for f in p.glob("*.png"):
        f.unlink()
    (p / "notes.txt").write_text("hello")
    Image.fromarray(np.zeros((H, W), np.uint8)).save(p / "0000.jpg")


def corrupt_idat(data: bytes) -> bytes:
    i = data.index(b"IDAT") + 4
    return data[:i] + bytes(b ^ 0x5A for b in data[i:i + 40]) + data[i + 40:]


def frames_only(p: Path) -> None:
    (p / "intrinsics.json").unlink()


_G8 = np.full((H, W), 7, np.uint8)
BIG = png_bytes(100_000, 100_000, 16, 0, idat=zlib.compress(b""))

#: id -> (mutate the valid sequence, culprit relative to it ("" = the folder), keyword).
SEQUENCE_CASES: dict[str, tuple[Callable[[Path], None], str, str]] = {
    # intrinsics.json: the file
    "intrinsics_missing": (lambda p: (p / "intrinsics.json").unlink(), "intrinsics.json",
                           "no intrinsics file"),
    "intrinsics_is_a_folder": (intrinsics_dir, "intrinsics.json", "not a file"),
    "intrinsics_empty": (intr_text(""), "intrinsics.json", "not valid JSON"),
    "intrinsics_not_json": (intr_text("{width: 64,"), "intrinsics.json", "not valid JSON"),
    "intrinsics_not_utf8": (intr_text(b"\xff\xfe{\x00"), "intrinsics.json", "UTF-8"),
    "intrinsics_list": (intr_text("[64, 48]"), "intrinsics.json", "expected a JSON object"),
    "intrinsics_null": (intr_text("null"), "intrinsics.json", "expected a JSON object"),
    "intrinsics_string": (intr_text('"fx=60"'), "intrinsics.json", "expected a JSON object"),
    "intrinsics_deep": (intr_text("[" * 100_000 + "]" * 100_000), "intrinsics.json",
                        "not valid JSON"),
    "intrinsics_huge_file": (intr_text(" " * (2 << 20) + "{}"), "intrinsics.json",
                             "too large"),
    "intrinsics_huge_int_literal": (intr_text('{"width": ' + "9" * 5000 + "}"),
                                    "intrinsics.json", "not valid JSON"),
    # keys
    "missing_fy": (drop_intr("fy"), "intrinsics.json", "missing key(s) fy"),
    "missing_several": (drop_intr("fx", "cx", "depth_unit_mm"), "intrinsics.json",
                        "missing key(s) fx, cx, depth_unit_mm"),
    "misspelt_key": (drop_intr("depth_unit_mm", depth_units_mm=0.125), "intrinsics.json",
                     "'depth_units_mm' for 'depth_unit_mm'"),
    # value types
    "fx_string": (set_intr(fx="60"), "intrinsics.json", 'fx must be a positive number'),
    "fx_bool": (set_intr(fx=True), "intrinsics.json", "fx must be a positive number"),
    "fx_null": (set_intr(fx=None), "intrinsics.json", "fx must be a positive number"),
    "fx_list": (set_intr(fx=[60.0]), "intrinsics.json", "fx must be a positive number"),
    "fy_object": (set_intr(fy={"v": 60}), "intrinsics.json", "fy must be a positive number"),
    "cx_string": (set_intr(cx="centre"), "intrinsics.json", "cx must be a number"),
    "cy_bool": (set_intr(cy=False), "intrinsics.json", "cy must be a number"),
    "width_string": (set_intr(width="64"), "intrinsics.json", "width must be a positive integer"),
    "height_null": (set_intr(height=None), "intrinsics.json", "height must be a positive integer"),
    "unit_bool": (set_intr(depth_unit_mm=True), "intrinsics.json", "depth_unit_mm must be a positive"),
    "handedness_number": (set_intr(handedness=1), "intrinsics.json", "handedness must be"),
    "sensor_number": (set_intr(sensor=305), "intrinsics.json", "sensor must be a string"),
    # non-finite (json writes NaN / Infinity, which Python's json reads)
    "fx_nan": (set_intr(fx=float("nan")), "intrinsics.json", "fx must be a positive number, got NaN"),
    "fy_inf": (set_intr(fy=float("inf")), "intrinsics.json", "fy must be a positive number"),
    "cx_nan": (set_intr(cx=float("nan")), "intrinsics.json", "cx must be a number"),
    "unit_minus_inf": (set_intr(depth_unit_mm=float("-inf")), "intrinsics.json", "depth_unit_mm"),
    # ranges
    "fx_zero": (set_intr(fx=0), "intrinsics.json", "fx must be a positive number, got 0"),
    "fx_negative": (set_intr(fx=-3), "intrinsics.json", "fx must be a positive number, got -3"),
    "fy_negative": (set_intr(fy=-1e-9), "intrinsics.json", "fy must be a positive number"),
    "cx_far_right": (set_intr(cx=1000.0), "intrinsics.json", "far outside"),
    "cy_far_above": (set_intr(cy=-500), "intrinsics.json", "far outside"),
    "unit_zero": (set_intr(depth_unit_mm=0), "intrinsics.json", "depth_unit_mm must be a positive"),
    "unit_negative": (set_intr(depth_unit_mm=-0.125), "intrinsics.json", "depth_unit_mm must be"),
    "width_zero": (set_intr(width=0), "intrinsics.json", "width must be a positive integer"),
    "width_negative": (set_intr(width=-64), "intrinsics.json", "width must be a positive integer"),
    "height_fraction": (set_intr(height=47.5), "intrinsics.json", "height must be a positive integer"),
    "width_absurd": (set_intr(width=10**6), "intrinsics.json", "absurd"),
    "width_beyond_float": (set_intr(width=10**400), "intrinsics.json", "absurd"),
    "pixels_absurd": (set_intr(width=16384, height=16384), "intrinsics.json", "absurdly large"),
    "handedness_unknown": (set_intr(handedness="ambidextrous"), "intrinsics.json",
                           "handedness must be"),
    "size_disagrees": (set_intr(width=65), "0000.png", "frame is 64x48 but intrinsics.json declares 65x48"),
    "size_swapped": (set_intr(width=48, height=64), "0000.png", "declares 48x64"),
    # PNG frames
    "frame_8bit": (frame_image(_G8), "0001.png", "8-bit greyscale image"),
    "frame_1bit": (frame_image(_G8 > 3), "0001.png", "1-bit greyscale image"),
    "frame_rgb": (frame_image(np.zeros((H, W, 3), np.uint8)), "0001.png", "8-bit RGB image, 3 channels"),
    "frame_rgba": (frame_image(np.zeros((H, W, 4), np.uint8)), "0001.png", "RGBA image"),
    "frame_grey_alpha": (frame_image(np.zeros((H, W, 2), np.uint8)), "0001.png", "greyscale+alpha"),
    "frame_palette": (lambda p: Image.fromarray(_G8).convert("P").save(p / "0001.png"),
                      "0001.png", "palette image"),
    "frame_16bit_rgb": (frame_bytes(png_bytes(W, H, 16, 2)), "0001.png", "16-bit RGB image, 3 channels"),
    "frame_16bit_grey_alpha": (frame_bytes(png_bytes(W, H, 16, 4)), "0001.png",
                               "16-bit greyscale+alpha image, 2 channels"),
    "frame_truncated": (frame_bytes(lambda b: b[: len(b) // 2]), "0001.png", "truncated"),
    "frame_header_only": (frame_bytes(lambda b: b[:20]), "0001.png", "truncated"),
    "frame_corrupt_data": (frame_bytes(corrupt_idat), "0001.png", "unreadable"),
    "frame_random_bytes": (frame_bytes(np.random.default_rng(0).bytes(500)), "0001.png",
                           "not a PNG file"),
    "frame_text": (frame_bytes(b"this is not an image"), "0001.png", "not a PNG file"),
    "frame_jpeg": (frame_image(_G8, format="JPEG"), "0001.png", "not a PNG file (JPEG data)"),
    "frame_empty": (frame_bytes(b""), "0001.png", "empty file"),
    "frame_other_size": (frame_image(np.full((H - 1, W), 5000, np.uint16), stem="0002"),
                         "0002.png", "frame is 64x47 but intrinsics.json declares 64x48 (as 0000.png is)"),
    "frame_bomb": (frame_bytes(BIG), "0001.png", "frame is 100000x100000"),
    # the folder
    "no_frames": (lambda p: [f.unlink() for f in p.glob("*.png")], "", "no depth frames (*.png)"),
    "other_files_only": (other_files_only, "", "found only 0000.jpg, notes.txt"),
    "frames_without_intrinsics": (frames_only, "intrinsics.json", "no intrinsics file"),
    # frame contents
    "all_frames_zero": (all_frames(np.zeros((H, W), np.uint16)), "",
                        "no frame has usable depth (0000.png: no depth measurement"),
    "all_frames_beyond_10m": (all_frames(np.full((H, W), 20000, np.uint16), depth_unit_mm=1.0), "",
                              "working range"),
    "all_frames_nearer_5cm": (all_frames(np.full((H, W), 100, np.uint16)), "", "working range"),
}


@pytest.mark.parametrize("mutate, culprit, keyword", SEQUENCE_CASES.values(), ids=SEQUENCE_CASES.keys())
def test_bad_sequence_is_one_input_error(seq, mutate, culprit, keyword):
    mutate(seq)
    target = seq / culprit if culprit else seq
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning comes before the error
        with pytest.raises(InputError) as exc:
            read_sequence(seq)
    msg = str(exc.value)
    assert msg.startswith(f"{target}: ") and keyword in msg, msg
    assert "\n" not in msg and len(msg) < 400, msg
    assert exc.value.path == target


@pytest.mark.parametrize("make, keyword", [
    (lambda t: t / "nope", "no such sequence folder"),
    (lambda t: (t / "file.txt").write_text("x") and t / "file.txt", "is a file"),
    (lambda t: (t / "empty").mkdir() or t / "empty", "empty folder"),
], ids=["missing", "a_file", "empty"])
def test_bad_sequence_folder(tmp_path, make, keyword):
    path = make(tmp_path)
    with pytest.raises(InputError, match=keyword) as exc:
        read_sequence(path)
    assert exc.value.path == path and str(exc.value).startswith(f"{path}: ")


def test_valid_sequence_with_extra_keys_and_integral_floats(seq):
    set_intr(width=64.0, calibrated_on="2024-01-01", sensor=None)(seq)
    s = read_sequence(seq)
    assert s.stems == STEMS and s.intrinsics.width == 64 and s.intrinsics.sensor is None
    assert s.skipped == () and s.raw.shape == (3, H, W)


def test_frames_without_usable_depth_are_skipped_with_a_warning(seq):
    Image.fromarray(np.zeros((H, W), np.uint16)).save(seq / "0001.png")
    Image.fromarray(np.full((H, W), 200, np.uint16)).save(seq / "0002.png")  # 2.5 cm
    with pytest.warns(UserWarning) as rec:
        s = read_sequence(seq)
    assert s.stems == ("0000",)
    assert [st for st, _ in s.skipped] == ["0001", "0002"]
    msgs = [str(w.message) for w in rec]
    assert any(m.startswith(f"{seq / '0001.png'}: skipped, no depth measurement") for m in msgs)
    assert any(m.startswith(f"{seq / '0002.png'}: skipped, no depth within") for m in msgs)


def test_pillow_decompression_bomb_guard_is_an_input_error(seq, monkeypatch):
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 1000)  # 64x48 is then a "bomb"
    with pytest.raises(InputError, match="unreadable") as exc:
        read_sequence(seq)
    assert exc.value.path == seq / "0000.png"


def test_sequence_too_large_for_memory(seq, monkeypatch):
    import ahs.io.sequence as sequence

    monkeypatch.setattr(sequence, "MAX_SEQUENCE_BYTES", 10_000)  # 3 x 64 x 48 x 2 = 18 kB
    with pytest.raises(InputError, match="3 frames of 64x48 would need") as exc:
        read_sequence(seq)
    assert exc.value.path == seq


def test_read_depth_png_checks_the_header_before_decoding(tmp_path):
    f = tmp_path / "bomb.png"
    f.write_bytes(BIG)
    with pytest.raises(InputError, match="absurdly large") as exc:
        read_depth_png(f)
    assert exc.value.path == f
    with pytest.raises(InputError, match="no such file"):
        read_depth_png(tmp_path / "none.png")


def wall_frames() -> list[np.ndarray]:
    """Frames of a flat wall at 0.9 m: depth everywhere, no hand anywhere."""
    return [np.full((H, W), 7200, np.uint16)] * len(STEMS)


def test_no_hand_in_any_frame_names_the_sequence(tmp_path):
    from ahs.fit.data import prepare_data
    from ahs.segment import segment_sequence

    path = write_seq(tmp_path / "walls", wall_frames())
    s = read_sequence(path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # one error, no per-frame warnings before it
        with pytest.raises(InputError, match="no hand found in any frame") as exc:
            prepare_data(s)
        assert exc.value.path == path and "0000.png: no surface" in str(exc.value)
        with pytest.raises(InputError, match="no hand found in any frame") as exc:
            segment_sequence(s)
        assert exc.value.path == path and "0000.png: no surface" in str(exc.value)


# -- config files -----------------------------------------------------------------------
CONFIG_CASES = {
    "syntax": ("[data]\nn_points = = 3\n", "not valid TOML at line 2"),
    "unclosed_table": ("[data\nseed = 1\n", "not valid TOML at line 1"),
    "unknown_key": ("[correspondence.energy]\nsigmax = 0.3\n",
                    "unknown key correspondence.energy.sigmax; did you mean "
                    "correspondence.energy.sigma_x?"),
    "unknown_table": ("[dat]\nseed = 1\n", "unknown key dat; did you mean data?"),
    "key_in_wrong_table": ("sigma_x = 0.3\n", "sigma_x is a key of correspondence.energy"),
    "string_for_float": ('[correspondence.energy]\nsigma_x = "big"\n',
                         "correspondence.energy.sigma_x: expected a number, got 'big'"),
    "float_for_int": ("[data]\nn_points = 800.5\n", "data.n_points: expected an integer"),
    "bool_for_int": ("[data]\nseed = true\n", "data.seed: expected an integer, got true"),
    "bool_for_float": ("[correspondence.energy]\nsigma_x = false\n",
                       "correspondence.energy.sigma_x: expected a number"),
    "table_for_scalar": ("[data.seed]\nx = 1\n", "data.seed: expected an integer, got a table"),
    "scalar_for_table": ("data = 3\n", "data: expected a table"),
    "list_for_scalar": ("[data]\nseed = [1, 2]\n", "data.seed: expected an integer"),
    "wrong_list_item": ('[init]\nicp_sigma_mm = [15.0, "a"]\n', "init.icp_sigma_mm[1]"),
    "wrong_list_length": ("[init]\nicp_sigma_mm = [15.0]\n", "a list of 2 values"),
    "nan": ("[correspondence.energy]\nsigma_x = nan\n", "not nan"),
    "out_of_range": ("[data]\nn_points = 10\n", "data.n_points must be between 50 and 20000"),
    "not_utf8": (b"seed = '\xff'\n", "not UTF-8"),
}


@pytest.mark.parametrize("text, keyword", CONFIG_CASES.values(), ids=CONFIG_CASES.keys())
def test_bad_config_file_names_the_file_and_key(tmp_path, text, keyword):
    from ahs.fit.run import load_fit_config

    p = tmp_path / "fit.toml"
    p.write_bytes(text) if isinstance(text, bytes) else p.write_text(text)
    with pytest.raises(InputError) as exc:
        load_fit_config(p)
    msg = str(exc.value)
    assert msg.startswith(f"{p}: ") and keyword in msg and "\n" not in msg, msg


OVERRIDE_CASES = {
    "no_equals": (["data.seed"], "--set expects key=value"),
    "empty_key": (["=3"], "empty key"),
    "empty_part": (["data..seed=3"], "empty key"),
    "bad_key": (["data.se ed=3"], "not a dotted key"),
    "no_value": (["data.seed="], "no value"),
    "two_lines": (["data.seed=1\nother = 2"], "one line"),
    "unparseable_list": (["init.roll_deg=[1,"], "not a valid TOML value"),
    "unparseable_string": (['correspondence.method="lifted'], "not a valid TOML value"),
    "unknown_key": (["correspondence.energy.sigmax=0.2"],
                    "--set: unknown key correspondence.energy.sigmax; did you mean"),
    "bare_word_for_int": (["data.seed=abc"], "--set: data.seed: expected an integer, got 'abc'"),
    "through_a_scalar": (["data.seed=1", "data.seed.x=2"], "data.seed is not a table"),
    "out_of_range": (["data.n_points=3"], "--set: data.n_points must be between"),
}


@pytest.mark.parametrize("overrides, keyword", OVERRIDE_CASES.values(), ids=OVERRIDE_CASES.keys())
def test_bad_overrides(tmp_path, overrides, keyword):
    from ahs.fit.run import load_fit_config

    p = tmp_path / "fit.toml"
    p.write_text("[data]\nseed = 1\n")
    with pytest.raises(InputError) as exc:
        load_fit_config(p, overrides)
    msg = str(exc.value)
    assert keyword in msg and "\n" not in msg, msg
    assert "fit.toml" not in msg, msg  # the override is at fault, not the file


def test_override_fixes_a_file_value(tmp_path):
    from ahs.fit.run import load_fit_config

    p = tmp_path / "fit.toml"
    p.write_text("[data]\nn_points = 10\n")
    assert load_fit_config(p, ["data.n_points=100"]).data.n_points == 100


# -- the command line -------------------------------------------------------------------
CLI_SEQUENCE_CASES = ["intrinsics_missing", "intrinsics_not_json", "missing_fy", "fx_negative",
                      "size_disagrees", "frame_8bit", "frame_jpeg", "frame_truncated",
                      "frame_bomb", "no_frames", "all_frames_zero"]


def run_cli(argv: list[str], capsys) -> tuple[int, str]:
    from ahs.cli import main

    code = main(argv)
    out = capsys.readouterr()
    return code, out.err


def assert_one_error_line(code: int, err: str, culprit: Path | str) -> None:
    assert code == 2, err
    assert "Traceback" not in err
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("ahs: error: "), err
    assert str(culprit) in lines[0], err


@pytest.mark.parametrize("command", ["segment", "fit"])
@pytest.mark.parametrize("case", CLI_SEQUENCE_CASES)
def test_cli_bad_sequence(seq, tmp_path, capsys, command, case):
    mutate, culprit, _ = SEQUENCE_CASES[case]
    mutate(seq)
    out = tmp_path / "out"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        code, err = run_cli([command, str(seq), "--out", str(out)], capsys)
    assert_one_error_line(code, err, seq / culprit if culprit else seq)
    assert not out.exists()


@pytest.mark.parametrize("command", ["segment", "fit"])
def test_cli_no_hand_in_any_frame(tmp_path, capsys, command):
    path = write_seq(tmp_path / "walls", wall_frames())
    out = tmp_path / "out"
    quiet = ["--quiet"] if command == "fit" else []  # fit announces "read SEQ" first
    code, err = run_cli([command, str(path), "--out", str(out), *quiet], capsys)
    assert_one_error_line(code, err, path)
    assert "no hand found in any frame" in err and not out.exists()


@pytest.mark.parametrize("args, culprit", [
    (["--config", "{cfg}"], "{cfg}"),
    (["--set", "correspondence.energy.sigmax=1"], "--set"),
    (["--set", "data.seed"], "--set"),
])
def test_cli_bad_fit_config(seq, tmp_path, capsys, args, culprit):
    cfg = tmp_path / "fit.toml"
    cfg.write_text("[correspondence.energy]\nsigma_x = 'big'\n")
    out = tmp_path / "out"
    args = [a.format(cfg=cfg) for a in args]
    code, err = run_cli(["fit", str(seq), "--out", str(out), *args], capsys)
    assert_one_error_line(code, err, culprit.format(cfg=cfg))
    assert not out.exists()


def test_cli_bad_sample_config(tmp_path, capsys):
    cfg = tmp_path / "sample.toml"
    cfg.write_text("[sampler]\nwalkers = 'many'\n")
    code, err = run_cli(["sample", str(tmp_path / "fit"), "--config", str(cfg)], capsys)
    assert_one_error_line(code, err, cfg)
    assert "sampler.walkers: expected an integer" in err
    assert not (tmp_path / "fit").exists()
