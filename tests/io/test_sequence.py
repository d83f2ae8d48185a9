"""Sequence reader/writer: round trip, natural order, and one InputError per malformation."""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from ahs.errors import InputError
from ahs.io.ply import read_ply
from ahs.io.sequence import GroundTruth, natural_sorted, read_sequence, write_sequence
from ahs.imaging.camera import Intrinsics

INTR = Intrinsics(40, 30, 35.0, 35.0, 20.0, 15.0, 0.125, handedness="right", sensor="test")
REAL = Path(os.environ.get("AHS_REAL_DATA",
                           Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "real"))


def frames(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = rng.uniform(0.2, 1.5, size=(n, INTR.height, INTR.width))
    d[:, :3, :] = 0.0  # some missing measurements
    return d


def make_seq(tmp_path: Path, n: int = 3, name: str = "seq") -> Path:
    return write_sequence(tmp_path / name, INTR, [f"f{i}" for i in range(n)], frames(n))


def test_round_trip_within_half_a_depth_unit(tmp_path):
    d = frames(4)
    stems = ["2", "9", "10", "100"]
    tri = (np.array([[0, 0, 0.5], [0.1, 0, 0.5], [0, 0.1, 0.5]]), np.array([[0, 1, 2]]))
    gt = GroundTruth({s: tri for s in stems}, tri, {"shape": [1.0, 2.0]})
    path = write_sequence(tmp_path / "s", INTR, stems, d, gt=gt)
    seq = read_sequence(path)
    assert seq.stems == tuple(stems) and seq.intrinsics == INTR and seq.has_gt
    assert seq.raw.dtype == np.uint16 and seq.raw.shape == (4, 30, 40)
    err = np.abs(np.stack([seq.depth(i) for i in range(4)]) - d)
    assert err.max() <= 0.5 * INTR.depth_unit_m * (1 + 1e-9)
    assert np.abs(seq.depth_m - d).max() <= 0.5 * INTR.depth_unit_m + 2e-7  # float32
    assert (seq.depth(2)[:3] == 0).all() and seq.depth(1).dtype == np.float64
    assert read_ply(path / "gt" / "frames" / "10.ply").faces.shape == (1, 3)
    assert json.loads((path / "gt" / "params.json").read_text())["shape"] == [1.0, 2.0]
    # Writing again replaces the folder atomically; a failing write leaves it untouched.
    write_sequence(path, INTR, ["a", "b"], d[:2])
    assert read_sequence(path).stems == ("a", "b") and not read_sequence(path).has_gt
    with pytest.raises(ValueError, match="ground truth"):
        write_sequence(path, INTR, ["x", "y"], d[:2], gt=GroundTruth({}, tri, {}))
    assert read_sequence(path).stems == ("a", "b")
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_natural_sort():
    assert natural_sorted(["10.png", "2.png", "1.png"]) == ["1.png", "2.png", "10.png"]
    assert natural_sorted(["f10", "f9", "F1", "g0"]) == ["F1", "f9", "f10", "g0"]
    assert natural_sorted(["010", "9", "1a", "1"]) == ["1", "1a", "9", "010"]


def test_reader_sorts_naturally(tmp_path):
    path = make_seq(tmp_path)
    for i, s in enumerate(["10", "2", "1"]):
        Image.open(path / "f0.png").save(path / f"{s}.png")
    for p in path.glob("f*.png"):
        p.unlink()
    assert read_sequence(path).stems == ("1", "2", "10")


def test_writer_rejects_bad_arguments(tmp_path):
    d = frames(2)
    with pytest.raises(ValueError, match="natural"):
        write_sequence(tmp_path / "s", INTR, ["10", "9"], d)
    with pytest.raises(ValueError, match="stems"):
        write_sequence(tmp_path / "s", INTR, ["a"], d)
    with pytest.raises(ValueError, match="plain file name"):
        write_sequence(tmp_path / "s", INTR, ["../a", "b"], d)
    with pytest.raises(ValueError, match="16-bit"):
        write_sequence(tmp_path / "s", INTR, ["a", "b"], d * 10)  # 15 m > 8.19 m at 1/8 mm
    with pytest.raises(ValueError, match="depth must be"):
        write_sequence(tmp_path / "s", INTR, ["a", "b"], d[:, :10])
    assert not (tmp_path / "s").exists()


def write_intr(path: Path, **change) -> None:
    d = INTR.to_dict()
    d.update(change)
    (path / "intrinsics.json").write_text(json.dumps({k: v for k, v in d.items() if v is not None}))


def bad_cases():
    """(name, mutate(path) -> file that must be named in the message)."""

    def missing_intrinsics(p):
        (p / "intrinsics.json").unlink()
        return p / "intrinsics.json"

    def not_json(p):
        (p / "intrinsics.json").write_text("{width: 40,")
        return p / "intrinsics.json"

    def not_object(p):
        (p / "intrinsics.json").write_text("[1, 2]")
        return p / "intrinsics.json"

    def incomplete(p):
        d = INTR.to_dict()
        del d["fy"]
        (p / "intrinsics.json").write_text(json.dumps(d))
        return p / "intrinsics.json"

    def fx_zero(p):
        write_intr(p, fx=0)
        return p / "intrinsics.json"

    def fx_negative(p):
        write_intr(p, fx=-35.0)
        return p / "intrinsics.json"

    def fx_string(p):
        write_intr(p, fx="35")
        return p / "intrinsics.json"

    def fy_bool(p):
        write_intr(p, fy=True)
        return p / "intrinsics.json"

    def absurd_size(p):
        write_intr(p, width=10**6)
        return p / "intrinsics.json"

    def fractional_size(p):
        write_intr(p, height=30.5)
        return p / "intrinsics.json"

    def unknown_handedness(p):
        write_intr(p, handedness="ambidextrous")
        return p / "intrinsics.json"

    def size_mismatch(p):
        write_intr(p, width=41)
        return p / "f0.png"

    def eight_bit(p):
        Image.fromarray(np.full((30, 40), 7, np.uint8)).save(p / "f1.png")
        return p / "f1.png"

    def rgb(p):
        Image.fromarray(np.full((30, 40, 3), 7, np.uint8)).save(p / "f1.png")
        return p / "f1.png"

    def truncated(p):
        data = (p / "f2.png").read_bytes()
        (p / "f2.png").write_bytes(data[: len(data) // 2])
        return p / "f2.png"

    def not_png(p):
        Image.fromarray(np.full((30, 40), 7, np.uint8)).save(p / "f1.png", format="JPEG")
        return p / "f1.png"

    def garbage(p):
        (p / "f1.png").write_bytes(b"this is not an image")
        return p / "f1.png"

    def other_size(p):
        Image.fromarray(np.full((31, 40), 7, np.uint16)).save(p / "f2.png")
        return p / "f2.png"

    def no_frames(p):
        for f in p.glob("*.png"):
            f.unlink()
        return p

    return [missing_intrinsics, not_json, not_object, incomplete, fx_zero, fx_negative, fx_string,
            fy_bool, absurd_size, fractional_size, unknown_handedness, size_mismatch, eight_bit,
            rgb, truncated, not_png, garbage, other_size, no_frames]


@pytest.mark.parametrize("mutate", bad_cases(), ids=lambda f: f.__name__)
def test_each_malformation_is_one_input_error_naming_the_file(tmp_path, mutate):
    path = make_seq(tmp_path)
    culprit = mutate(path)
    with pytest.raises(InputError) as exc:
        read_sequence(path)
    msg = str(exc.value)
    assert str(culprit) in msg and "\n" not in msg, msg
    assert exc.value.path == culprit


def test_frames_without_usable_depth_are_skipped_with_a_warning(tmp_path):
    path = make_seq(tmp_path)
    Image.fromarray(np.zeros((30, 40), np.uint16)).save(path / "f1.png")
    with pytest.warns(UserWarning, match=r"f1\.png: skipped, no depth measurement"):
        seq = read_sequence(path)
    assert seq.stems == ("f0", "f2") and seq.raw.shape == (2, 30, 40)
    assert [s for s, _ in seq.skipped] == ["f1"]
    # No frame usable: one error naming the folder, and no warning before it.
    for f in ("f0", "f2"):
        Image.fromarray(np.full((30, 40), 65535, np.uint16)).save(path / f"{f}.png")
    write_intr(path, depth_unit_mm=1.0)  # 65.5 m: beyond any sensor
    with pytest.raises(InputError, match="no frame has usable depth") as exc, \
            warnings.catch_warnings():
        warnings.simplefilter("error")
        read_sequence(path)
    assert exc.value.path == path and "working range" in str(exc.value)


def test_missing_path_and_file_path(tmp_path):
    with pytest.raises(InputError, match="no such"):
        read_sequence(tmp_path / "nope")
    f = tmp_path / "file.png"
    f.write_bytes(b"x")
    with pytest.raises(InputError, match="is a file") as exc:
        read_sequence(f)
    assert str(f) in str(exc.value)


def test_hidden_and_foreign_files_are_ignored(tmp_path):
    path = make_seq(tmp_path)
    (path / ".f9.png.tmp.png").write_bytes(b"partial")
    (path / "notes.txt").write_text("hello")
    (path / "gt").mkdir()
    seq = read_sequence(path)
    assert seq.stems == ("f0", "f1", "f2") and seq.has_gt


@pytest.mark.skipif(not (REAL / "sr305_subject0_open_palm").is_dir(), reason="no real data")
def test_reads_the_real_sequence():
    seq = read_sequence(REAL / "sr305_subject0_open_palm")
    assert len(seq) == 8 and seq.stems[0] == "030" and seq.stems[-1] == "170"
    assert seq.intrinsics.depth_unit_mm == 0.125 and seq.intrinsics.handedness == "right"
    z = seq.depth_m[seq.raw > 0]
    assert 0.3 < np.median(z) < 1.2 and not seq.has_gt
