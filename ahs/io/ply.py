"""PLY meshes on disk: binary little-endian, readable by libigl, pymeshlab and MeshLab.

Vertices are stored as float64 ``x y z`` (metres, see CONTRACT.md), faces as an
int32 ``vertex_indices`` list; optional per-vertex ``red green blue`` (uint8), any
number of extra float32 per-vertex scalar properties (``quality`` is the one MeshLab
and pymeshlab read as the vertex quality; others, for example ``std_mm``, they drop),
and optional per-face ``red green blue`` (uint8) after ``vertex_indices``.

libigl (``igl.read_triangle_mesh``, libigl 2.6) reads every vertex property other than
``x y z``, ``nx ny nz`` and texture coordinates as one block, which tinyply allows only
if they share one type: a file with uint8 vertex colours *and* float32 vertex scalars
makes it fail, and its error path then frees a file twice (the process aborts).  For a
file that libigl must open, give float scalars with face colours, or vertex colours
without scalars, never both in the vertex element.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt
from plyfile import PlyData, PlyElement, PlyElementParseError, PlyParseError

from ahs.errors import InputError
from ahs.io.atomic import atomic_path


@dataclass(frozen=True)
class PlyMesh:
    """A triangle mesh read from or written to PLY.

    Attributes:
        vertices: (V, 3) float64, metres.
        faces: (F, 3) int64, counter-clockwise seen from outside.
        colors: optional (V, 3) uint8 sRGB vertex colours.
        scalars: extra per-vertex float arrays of shape (V,), by property name
            (``quality``: MeshLab's vertex quality).
        face_colors: optional (F, 3) uint8 sRGB face colours.
    """

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None = None
    scalars: dict[str, np.ndarray] = field(default_factory=dict)
    face_colors: np.ndarray | None = None


def write_ply(
    path: str | Path,
    vertices: npt.ArrayLike,
    faces: npt.ArrayLike,
    colors: npt.ArrayLike | None = None,
    scalars: dict[str, npt.ArrayLike] | None = None,
    comment: str | None = None,
    face_colors: npt.ArrayLike | None = None,
) -> None:
    """Write a triangle mesh atomically.

    Args:
        path: target file.
        vertices: (V, 3) positions in metres.
        faces: (F, 3) vertex indices.
        colors: optional (V, 3) uint8 vertex colours.
        scalars: optional per-vertex scalars, each (V,), stored as float32 in this
            order after the colours; name one ``quality`` for MeshLab's vertex quality.
            With ``colors`` as well, libigl cannot read the file (module docstring).
        comment: optional header comment (e.g. "rest pose").
        face_colors: optional (F, 3) uint8 face colours.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must be (V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must be (F, 3), got {f.shape}")
    fcols = None if face_colors is None else np.asarray(face_colors, dtype=np.uint8)
    if fcols is not None and fcols.shape != (len(f), 3):
        raise ValueError(f"face_colors must be (F, 3) = {(len(f), 3)}, got {fcols.shape}")
    fields = [("x", "f8"), ("y", "f8"), ("z", "f8")]
    cols = None if colors is None else np.asarray(colors, dtype=np.uint8)
    if cols is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    extra = {k: np.asarray(s, dtype=np.float32) for k, s in (scalars or {}).items()}
    fields += [(k, "f4") for k in extra]
    vert = np.empty(len(v), dtype=fields)
    vert["x"], vert["y"], vert["z"] = v[:, 0], v[:, 1], v[:, 2]
    if cols is not None:
        vert["red"], vert["green"], vert["blue"] = cols[:, 0], cols[:, 1], cols[:, 2]
    for k, s in extra.items():
        vert[k] = s
    face_fields = [("vertex_indices", "i4", (3,))]
    if fcols is not None:
        face_fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    face = np.empty(len(f), dtype=face_fields)
    face["vertex_indices"] = f.astype(np.int32)
    if fcols is not None:
        face["red"], face["green"], face["blue"] = fcols[:, 0], fcols[:, 1], fcols[:, 2]
    ply = PlyData(
        [PlyElement.describe(vert, "vertex"), PlyElement.describe(face, "face")],
        text=False,
        byte_order="<",
        comments=[comment] if comment else [],
    )
    # plyfile's header, then the same bytes plyfile writes, from NumPy: its writer
    # packs list properties row by row in Python (130 ms for a fit's 50k-face surface,
    # 17 of them per fit folder).  The face rows are (uchar 3, int32 x 3[, colour]).
    packed = [("n", "u1"), ("vertex_indices", "<i4", (3,))]
    if fcols is not None:
        packed += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    frows = np.empty(len(f), dtype=np.dtype(packed, align=False))
    frows["n"] = 3
    frows["vertex_indices"] = face["vertex_indices"]
    if fcols is not None:
        for k in ("red", "green", "blue"):
            frows[k] = face[k]
    vbytes = vert.astype(vert.dtype.newbyteorder("<"), copy=False).tobytes()
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(ply.header.encode("ascii") + b"\n")
            fh.write(vbytes)
            fh.write(frows.tobytes())


#: The face-list properties read as fixed-length (3) arrays when every face is a triangle.
_TRIANGLE_LISTS = {"face": {"vertex_indices": 3, "vertex_index": 3}}


def read_ply(path: str | Path) -> PlyMesh:
    """Read a triangle mesh written by :func:`write_ply` (or any triangle PLY).

    Raises:
        InputError: the file is missing, not a PLY, or not a triangle mesh.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("no such file", path)
    try:
        try:
            # Triangles: plyfile reads the faces as one array (it checks every list's
            # length); face by face in Python it took about 30 ms per 3,300-triangle hand.
            ply = PlyData.read(str(path), known_list_len=_TRIANGLE_LISTS)
        except PlyElementParseError:
            ply = PlyData.read(str(path))  # not all triangles, or not binary: said below
        vert = ply["vertex"].data
        v = np.stack([vert["x"], vert["y"], vert["z"]], axis=1).astype(np.float64)
        fdata = ply["face"].data
        fnames = fdata.dtype.names
        face_prop = next((n for n in ("vertex_indices", "vertex_index") if n in fnames), fnames[0])
        col = fdata[face_prop]
        if not len(fdata):
            f = np.zeros((0, 3), np.int64)
        elif col.dtype != object and col.ndim == 2:
            f = np.array(col, dtype=np.int64)
        else:
            f = np.stack([np.asarray(x) for x in col])
    except (PlyParseError, KeyError, ValueError, IndexError, OSError) as exc:
        raise InputError(f"not a readable triangle PLY ({exc})", path) from None
    if f.ndim != 2 or f.shape[1] != 3:
        raise InputError("faces are not all triangles", path)
    names = vert.dtype.names
    colors = None
    if all(c in names for c in ("red", "green", "blue")):
        colors = np.stack([vert["red"], vert["green"], vert["blue"]], axis=1).astype(np.uint8)
    face_colors = None
    if all(c in fnames for c in ("red", "green", "blue")):
        face_colors = np.stack([fdata["red"], fdata["green"], fdata["blue"]], axis=1).astype(np.uint8)
    skip = {"x", "y", "z", "red", "green", "blue"}
    scalars = {k: np.asarray(vert[k], dtype=np.float64) for k in names if k not in skip}
    return PlyMesh(v, f.astype(np.int64), colors, scalars, face_colors)
