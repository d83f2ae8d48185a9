"""PLY round trips and atomic writes."""

from __future__ import annotations

import numpy as np
import pytest

from ahs.errors import InputError
from ahs.io.atomic import atomic_dir, write_json
from ahs.io.ply import read_ply, write_ply


def test_round_trip_with_colours_and_scalars(tmp_path, rng):
    V = rng.normal(size=(30, 3))
    F = rng.integers(0, 30, size=(50, 3))
    C = rng.integers(0, 256, size=(30, 3)).astype(np.uint8)
    s = rng.random(30)
    write_ply(tmp_path / "m.ply", V, F, colors=C, scalars={"std_mm": s}, comment="rest pose")
    m = read_ply(tmp_path / "m.ply")
    assert np.array_equal(m.vertices, V)  # float64 on disk: exact
    assert np.array_equal(m.faces, F)
    assert np.array_equal(m.colors, C)
    assert np.allclose(m.scalars["std_mm"], s, rtol=1e-6)
    assert b"rest pose" in (tmp_path / "m.ply").read_bytes()[:200]


def test_bad_ply_names_the_file(tmp_path):
    p = tmp_path / "bad.ply"
    p.write_bytes(b"not a ply at all")
    with pytest.raises(InputError, match="bad.ply"):
        read_ply(p)
    with pytest.raises(InputError, match="no such file"):
        read_ply(tmp_path / "missing.ply")


def test_atomic_dir_leaves_old_output_on_failure(tmp_path):
    out = tmp_path / "out"
    with atomic_dir(out) as d:
        write_json(d / "result.json", {"a": 1})
    with pytest.raises(RuntimeError):
        with atomic_dir(out) as d:
            write_json(d / "result.json", {"a": 2})
            raise RuntimeError("boom")
    assert (out / "result.json").read_text().strip().endswith("}")
    assert '"a": 1' in (out / "result.json").read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no temporary left behind
    with atomic_dir(out) as d:
        write_json(d / "result.json", {"a": 3})
    assert '"a": 3' in (out / "result.json").read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_write_json_refuses_nan(tmp_path):
    with pytest.raises(ValueError):
        write_json(tmp_path / "x.json", {"a": float("nan")})
    assert not (tmp_path / "x.json").exists()
    assert list(tmp_path.iterdir()) == []


def test_quality_and_face_colours_round_trip_and_open_in_libigl(tmp_path, rng):
    """Float vertex scalars with uint8 face colours: read back by read_ply, and by libigl
    (in a child process: its reader aborts the process on files it rejects)."""
    import subprocess
    import sys

    V = rng.normal(size=(12, 3))
    F = rng.integers(0, 12, size=(20, 3))
    q = rng.random(12)
    FC = rng.integers(0, 256, size=(20, 3)).astype(np.uint8)
    p = tmp_path / "q.ply"
    write_ply(p, V, F, scalars={"quality": q}, face_colors=FC, comment="quality: sd (mm)")
    m = read_ply(p)
    assert np.array_equal(m.vertices, V) and np.array_equal(m.faces, F)
    assert m.colors is None and np.array_equal(m.face_colors, FC)
    assert list(m.scalars) == ["quality"] and np.allclose(m.scalars["quality"], q.astype(np.float32), rtol=0)
    with pytest.raises(ValueError, match="face_colors"):
        write_ply(tmp_path / "bad.ply", V, F, face_colors=FC[:5])
    pytest.importorskip("igl")
    code = "import sys, igl; V, F = igl.read_triangle_mesh(sys.argv[1])[:2]; print(V.shape[0], F.shape[0])"
    r = subprocess.run([sys.executable, "-c", code, str(p)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split() == ["12", "20"]


@pytest.mark.parametrize("kind", ["quads", "mixed", "ascii"])
def test_faces_other_than_binary_triangles(tmp_path, kind):
    # The fast path reads triangle lists as one array; anything else takes the general
    # reader: ASCII triangles read the same, polygons are refused with one line.
    from plyfile import PlyData, PlyElement

    from ahs.errors import InputError
    from ahs.io.ply import read_ply

    V = np.array([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)], dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    faces = {"quads": [[0, 1, 2, 3]], "mixed": [[0, 1, 2], [0, 1, 2, 3]], "ascii": [[0, 1, 2], [0, 2, 3]]}[kind]
    F = np.empty(len(faces), dtype=[("vertex_indices", object)])
    F["vertex_indices"] = [np.array(f, dtype=np.int32) for f in faces]
    p = tmp_path / f"{kind}.ply"
    PlyData([PlyElement.describe(V, "vertex"), PlyElement.describe(F, "face")], text=kind == "ascii").write(str(p))
    if kind == "ascii":
        m = read_ply(p)
        assert m.faces.tolist() == faces and m.vertices.shape == (4, 3)
    else:
        with pytest.raises(InputError, match=str(p.name)):
            read_ply(p)


@pytest.mark.parametrize("kw", ["plain", "colours", "scalars", "face_colours"])
def test_written_bytes_are_those_plyfile_writes(tmp_path, rng, kw):
    """write_ply packs the data itself (plyfile's writer is slow on face lists): the file
    must be byte for byte what plyfile writes for the same elements."""
    from plyfile import PlyData, PlyElement

    V = rng.normal(size=(40, 3))
    F = rng.integers(0, 40, (70, 3))
    col = rng.integers(0, 256, (40, 3)).astype(np.uint8) if kw == "colours" else None
    sc = {"quality": rng.normal(size=40)} if kw == "scalars" else None
    fcol = rng.integers(0, 256, (70, 3)).astype(np.uint8) if kw == "face_colours" else None
    write_ply(tmp_path / "a.ply", V, F, colors=col, scalars=sc, comment="rest pose", face_colors=fcol)
    fields = [("x", "f8"), ("y", "f8"), ("z", "f8")]
    fields += [(c, "u1") for c in ("red", "green", "blue")] if col is not None else []
    fields += [("quality", "f4")] if sc is not None else []
    vert = np.empty(40, dtype=fields)
    vert["x"], vert["y"], vert["z"] = V.T
    if col is not None:
        vert["red"], vert["green"], vert["blue"] = col.T
    if sc is not None:
        vert["quality"] = sc["quality"]
    ff = [("vertex_indices", "i4", (3,))] + ([(c, "u1") for c in ("red", "green", "blue")] if fcol is not None else [])
    face = np.empty(70, dtype=ff)
    face["vertex_indices"] = F
    if fcol is not None:
        face["red"], face["green"], face["blue"] = fcol.T
    PlyData([PlyElement.describe(vert, "vertex"), PlyElement.describe(face, "face")], text=False,
            byte_order="<", comments=["rest pose"]).write(str(tmp_path / "b.ply"))
    assert (tmp_path / "a.ply").read_bytes() == (tmp_path / "b.ply").read_bytes()
