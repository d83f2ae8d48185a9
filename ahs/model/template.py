"""The shipped hand template: Loop control mesh, skeleton, bone frames, skinning weights.

The template is MakeHuman's hand (CC0, see ``ahs/data/LICENSE-template.md``), built by
``scripts/build_template.py``.  Only the left hand is stored; the right hand is its
mirror image (:func:`mirror`).

Rest frame (metres, right-handed, "rest pose")
----------------------------------------------
* origin at the wrist joint (head of the root bone ``wrist``);
* ``+y`` from the wrist towards the middle-finger MCP joint (head of ``finger3-1``);
* ``+z`` the palm normal pointing out of the palm (palmar side), orthogonal to ``y``;
* ``x = y X z``: towards the little-finger side of the left hand and towards the thumb
  side of the right hand.

Mesh
----
``vertices``/``faces`` are the *control mesh* of a Loop subdivision surface: closed,
manifold, genus 0, one component, counter-clockwise seen from outside, a cap closing
the wrist.  Its limit surface approximates the MakeHuman surface in least squares
(``scripts/build_template.py``: 0.19 mm mean, 1.4 mm at most, the fingertips within
0.6 mm); an interpolating mesh, through points of that surface, cut corners between them.

Skeleton
--------
20 bones in topological order (parents before children)::

    0  wrist                      root
    1-4  metacarpal1..4           children of wrist (metacarpal k carries finger k+1)
    5-7  finger1-1..3             thumb, finger1-1 hangs from the wrist
    8-19 fingerN-1..3, N = 2..5   index, middle, ring, little; fingerN-1 hangs from
                                  metacarpal(N-1)

MakeHuman's names carry the side: ``wrist.L`` ... for the left hand, ``wrist.R`` ... for
the right; :func:`bone_index` accepts either full name or the side-free stem
(``"finger3-1"``).  ``frames[b]`` holds bone ``b``'s local axes as columns, in the rest
frame: ``y`` from head to tail, ``x`` the flexion axis (a positive rotation about ``x``
curls the bone towards the palm, in both hands), ``z = x X y`` the abduction axis.

Mirroring
---------
:func:`mirror` reflects ``x -> -x`` (mesh, heads, tails), reverses the triangle winding so
normals still point outwards, and maps each frame ``(x_b, y_b, z_b)`` to
``(-M x_b, M y_b, M z_b)`` with ``M = diag(-1, 1, 1)``, which keeps it a rotation
(det +1) and keeps positive rotation about ``x`` = flexion.  A mirrored pose is
therefore ``exp`` map ``(phi_x, phi_y, phi_z) -> (phi_x, -phi_y, -phi_z)`` in the bone's
local frame: flexion angles are shared, twist (``y``) and abduction (``z``) angles
change sign.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ahs.errors import InputError
from ahs.io.ply import read_ply

__all__ = [
    "Template",
    "HANDS",
    "FINGERS",
    "PALMAR_AXIS",
    "load_template",
    "mirror",
    "bone_index",
    "anatomical_name",
    "bone_stem",
    "finger_bones",
    "fingertip_bones",
    "fingertips",
    "children",
    "parse_template",
]

#: Handedness values.
HANDS: tuple[str, str] = ("left", "right")

#: Finger names, in MakeHuman's numbering order (finger1 = thumb ... finger5 = little).
FINGERS: tuple[str, ...] = ("thumb", "index", "middle", "ring", "little")

#: The palmar direction in the rest frame (the same for both hands).
PALMAR_AXIS = np.array([0.0, 0.0, 1.0])
PALMAR_AXIS.flags.writeable = False

RIG_FORMAT = "ahs-template"
RIG_VERSION = 1
_SUFFIX = {"left": ".L", "right": ".R"}
_DATA_PLY = "template_left.ply"
_DATA_RIG = "template_left_rig.json"


def _frozen(a: Any, dtype: type, shape: tuple[int | None, ...], name: str) -> np.ndarray:
    arr = np.array(a, dtype=dtype, copy=True)
    if arr.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, arr.shape)):
        raise ValueError(f"Template.{name} must have shape {shape}, got {arr.shape}")
    arr.flags.writeable = False
    return arr


@dataclass(frozen=True, eq=False)
class Template:
    """An immutable rigged hand template (all arrays read-only, rest frame, metres).

    Attributes:
        vertices: (M, 3) float64, control-mesh vertex positions, metres.
        faces: (F, 3) int64, triangles, counter-clockwise seen from outside.
        bone_names: (B,) names, e.g. ``"finger3-1.L"``; parents come before children.
        parents: (B,) int64, index of each bone's parent, -1 for the root;
            ``parents[b] < b``.
        heads: (B, 3) float64, joint at the start of each bone, metres.
        tails: (B, 3) float64, joint at the end of each bone, metres (a chain bone's
            tail is its child's head; the distal phalanges' tails are the fingertips).
        frames: (B, 3, 3) float64 rotations; ``frames[b][:, k]`` is bone ``b``'s local
            axis ``k`` (x flexion, y along the bone, z abduction) in the rest frame.
        weights: (M, B) float64, linear-blend-skinning weights; every row is
            non-negative, has at most 4 non-zeros and sums to 1.
        handedness: ``"left"`` or ``"right"``.

    Two templates compare equal when all fields are exactly equal.
    """

    vertices: np.ndarray
    faces: np.ndarray
    bone_names: tuple[str, ...]
    parents: np.ndarray
    heads: np.ndarray
    tails: np.ndarray
    frames: np.ndarray
    weights: np.ndarray
    handedness: str

    def __post_init__(self) -> None:
        if self.handedness not in HANDS:
            raise ValueError(f"handedness must be 'left' or 'right', got {self.handedness!r}")
        names = tuple(str(n) for n in self.bone_names)
        B = len(names)
        setf = object.__setattr__
        setf(self, "bone_names", names)
        setf(self, "vertices", _frozen(self.vertices, np.float64, (None, 3), "vertices"))
        M = self.vertices.shape[0]
        setf(self, "faces", _frozen(self.faces, np.int64, (None, 3), "faces"))
        setf(self, "parents", _frozen(self.parents, np.int64, (B,), "parents"))
        setf(self, "heads", _frozen(self.heads, np.float64, (B, 3), "heads"))
        setf(self, "tails", _frozen(self.tails, np.float64, (B, 3), "tails"))
        setf(self, "frames", _frozen(self.frames, np.float64, (B, 3, 3), "frames"))
        setf(self, "weights", _frozen(self.weights, np.float64, (M, B), "weights"))
        if B and (self.parents[0] != -1 or np.any(self.parents[1:] >= np.arange(1, B))
                  or np.any(self.parents[1:] < 0)):
            raise ValueError("parents must satisfy parents[0] == -1 and 0 <= parents[b] < b")
        if self.faces.size and (self.faces.min() < 0 or self.faces.max() >= M):
            raise ValueError("faces index vertices out of range")

    @property
    def n_vertices(self) -> int:
        """Number of control vertices M."""
        return int(self.vertices.shape[0])

    @property
    def n_bones(self) -> int:
        """Number of bones B."""
        return len(self.bone_names)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Template):
            return NotImplemented
        return (self.handedness == other.handedness
                and self.bone_names == other.bone_names
                and all(np.array_equal(getattr(self, k), getattr(other, k))
                        for k in ("vertices", "faces", "parents", "heads", "tails",
                                  "frames", "weights")))

    __hash__ = None  # type: ignore[assignment]  # equal templates need not be identical


# --------------------------------------------------------------------------- loading
def load_template(hand: str = "left") -> Template:
    """The shipped template for ``hand`` ("left" or "right"), cached and immutable.

    The left hand is read from ``ahs/data`` (``template_left.ply`` and
    ``template_left_rig.json``); the right hand is ``mirror(load_template("left"))``.

    Raises:
        InputError: ``hand`` is not "left" or "right", or the shipped files are damaged.
    """
    if not isinstance(hand, str) or hand not in HANDS:
        raise InputError(f"unknown handedness {hand!r}: expected 'left' or 'right'")
    return _load_cached(hand)


@functools.lru_cache(maxsize=None)
def _load_cached(hand: str) -> Template:
    if hand == "right":
        return mirror(_load_cached("left"))
    data = resources.files("ahs") / "data"
    with resources.as_file(data / _DATA_PLY) as ply_path:
        mesh = read_ply(ply_path)
    rig_res = data / _DATA_RIG
    try:
        rig = json.loads(rig_res.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read the template rig ({exc})", str(rig_res)) from None
    return parse_template(mesh.vertices, mesh.faces, rig, path=str(rig_res))


def parse_template(vertices: np.ndarray, faces: np.ndarray, rig: dict,
                   path: str | Path | None = None) -> Template:
    """Build a :class:`Template` from a control mesh and a parsed rig JSON document.

    ``rig`` follows the ``ahs-template`` version-1 schema written by
    ``scripts/build_template.py``: ``bones`` (name, parent, head, tail, frame as a
    row-major 3x3 whose columns are the local axes) and ``weights``
    (bone name -> ``[[vertex, weight], ...]``).  Frames are re-orthonormalised (the file
    rounds them to 1e-9) keeping ``y``; weight rows are renormalised to sum to 1.

    Raises:
        InputError: the document does not follow the schema.
    """
    try:
        if rig.get("format") != RIG_FORMAT or rig.get("version") != RIG_VERSION:
            raise ValueError(f"not an {RIG_FORMAT} version {RIG_VERSION} document")
        if rig.get("units") != "metres":
            raise ValueError("units must be metres")
        hand = rig["handedness"]
        if hand not in HANDS:
            raise ValueError(f"handedness {hand!r}")
        bones = rig["bones"]
        names = tuple(str(b["name"]) for b in bones)
        index = {n: i for i, n in enumerate(names)}
        if len(index) != len(names):
            raise ValueError("duplicate bone names")
        parents = np.array([-1 if b["parent"] is None else index[b["parent"]] for b in bones],
                           dtype=np.int64)
        heads = np.array([b["head"] for b in bones], dtype=np.float64).reshape(len(names), 3)
        tails = np.array([b["tail"] for b in bones], dtype=np.float64).reshape(len(names), 3)
        frames = np.array([_orthonormalise(np.asarray(b["frame"], dtype=np.float64))
                           for b in bones]).reshape(len(names), 3, 3)
        M = int(np.asarray(vertices).shape[0])
        W = np.zeros((M, len(names)))
        for name, lst in rig["weights"].items():
            arr = np.asarray(lst, dtype=np.float64).reshape(-1, 2)
            vid = arr[:, 0].astype(np.int64)
            if np.any(vid < 0) or np.any(vid >= M) or np.any(arr[:, 1] < 0):
                raise ValueError(f"bad weights for bone {name}")
            W[vid, index[name]] = arr[:, 1]
        sums = W.sum(axis=1)
        if np.any(sums <= 0):
            raise ValueError("some vertices have no skinning weight")
        W /= sums[:, None]
        return Template(vertices=vertices, faces=faces, bone_names=names, parents=parents,
                        heads=heads, tails=tails, frames=frames, weights=W, handedness=hand)
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise InputError(f"malformed template rig ({exc})", path) from None


def _orthonormalise(F: np.ndarray) -> np.ndarray:
    """Nearest right-handed frame keeping the y column's direction."""
    if F.shape != (3, 3):
        raise ValueError(f"frame must be 3x3, got {F.shape}")
    y = F[:, 1] / np.linalg.norm(F[:, 1])
    x = F[:, 0] - (F[:, 0] @ y) * y
    x /= np.linalg.norm(x)
    z = np.cross(x, y)
    if z @ F[:, 2] <= 0:
        raise ValueError("frame is not right-handed")
    return np.stack([x, y, z], axis=1)


# --------------------------------------------------------------------------- mirroring
def mirror(t: Template) -> Template:
    """The other hand: reflection ``x -> -x`` of the template.

    Vertices, heads and tails are reflected; every triangle's winding is reversed so
    normals still point outwards; frames become ``(-M x_b, M y_b, M z_b)`` with
    ``M = diag(-1, 1, 1)`` (rotations again; flexion stays positive about ``x``, twist
    and abduction angles change sign); bone names swap ``.L`` and ``.R``; parents and
    weights are unchanged.  ``mirror(mirror(t)) == t``.
    """
    S = np.array([-1.0, 1.0, 1.0])
    other = "right" if t.handedness == "left" else "left"
    return Template(
        vertices=t.vertices * S,
        faces=t.faces[:, [0, 2, 1]],
        bone_names=tuple(_swap_side(n, t.handedness, other) for n in t.bone_names),
        parents=t.parents,
        heads=t.heads * S,
        tails=t.tails * S,
        # M F diag(-1, 1, 1): rows scaled by M, then the x column negated
        frames=S[None, :, None] * t.frames * S[None, None, :],
        weights=t.weights,
        handedness=other,
    )


def _swap_side(name: str, side: str, other: str) -> str:
    suffix = _SUFFIX[side]
    return name[: -len(suffix)] + _SUFFIX[other] if name.endswith(suffix) else name


# --------------------------------------------------------------------------- bones
def bone_stem(name: str) -> str:
    """The side-free bone name: ``"finger3-1.L"`` -> ``"finger3-1"``."""
    for suffix in _SUFFIX.values():
        if name.endswith(suffix):
            return name[: -len(suffix)]
    return name


_PHALANGES = ("proximal", "middle", "distal")
_THUMB = ("metacarpal", "proximal", "distal")


def anatomical_name(name: str) -> str:
    """The anatomical name of a template bone: ``"finger3-1.L"`` -> ``"middle_proximal"``,
    ``"metacarpal1"`` -> ``"index_metacarpal"``, ``"finger1-1"`` -> ``"thumb_metacarpal"``
    (the thumb's first template bone is its metacarpal), ``"wrist"`` -> ``"wrist"``.
    Names that are not template bones come back unchanged."""
    stem = bone_stem(name)
    if stem.startswith("metacarpal") and stem[10:].isdigit() and 1 <= int(stem[10:]) <= 4:
        return f"{FINGERS[int(stem[10:])]}_metacarpal"
    if stem.startswith("finger") and len(stem) == 9 and stem[6].isdigit() and stem[7] == "-" and stem[8].isdigit():
        n, k = int(stem[6]), int(stem[8])
        if 1 <= n <= 5 and 1 <= k <= 3:
            return f"thumb_{_THUMB[k - 1]}" if n == 1 else f"{FINGERS[n - 1]}_{_PHALANGES[k - 1]}"
    return stem


def bone_index(t: Template, name: str) -> int:
    """Index of the bone called ``name`` (full name like ``"finger3-1.L"`` or its stem
    ``"finger3-1"``).

    Raises:
        InputError: no such bone.
    """
    if name in t.bone_names:
        return t.bone_names.index(name)
    stems = [bone_stem(n) for n in t.bone_names]
    if bone_stem(name) == name and name in stems:
        return stems.index(name)
    raise InputError(f"no bone {name!r} in the {t.handedness} template; bones are: "
                     + ", ".join(stems))


def finger_bones(t: Template, finger: str | int, with_metacarpal: bool = False
                 ) -> tuple[int, ...]:
    """Bone indices of one finger, proximal to distal.

    Args:
        finger: a name of :data:`FINGERS` or its number 1..5 (1 = thumb).
        with_metacarpal: prepend the metacarpal bone (fingers 2-5 only; the thumb's
            first bone ``finger1-1`` already hangs from the wrist).

    Raises:
        InputError: unknown finger.
    """
    if isinstance(finger, str):
        if finger not in FINGERS:
            raise InputError(f"unknown finger {finger!r}: expected one of {', '.join(FINGERS)}")
        n = FINGERS.index(finger) + 1
    else:
        n = int(finger)
        if not 1 <= n <= 5:
            raise InputError(f"finger number must be 1..5, got {finger}")
    chain = tuple(bone_index(t, f"finger{n}-{k}") for k in (1, 2, 3))
    if with_metacarpal and n > 1:
        chain = (bone_index(t, f"metacarpal{n - 1}"),) + chain
    return chain


def fingertip_bones(t: Template) -> tuple[int, ...]:
    """The 5 distal phalanges (thumb ... little); their tails are the fingertips."""
    return tuple(finger_bones(t, n)[-1] for n in range(1, 6))


def fingertips(t: Template) -> np.ndarray:
    """(5, 3) fingertip positions (tails of the distal phalanges), thumb ... little, metres."""
    tips = t.tails[list(fingertip_bones(t))].copy()
    tips.flags.writeable = False
    return tips


def children(t: Template) -> tuple[tuple[int, ...], ...]:
    """For every bone, the indices of its children (empty for the distal phalanges)."""
    kids: list[list[int]] = [[] for _ in range(t.n_bones)]
    for b, p in enumerate(t.parents):
        if p >= 0:
            kids[int(p)].append(b)
    return tuple(tuple(k) for k in kids)
