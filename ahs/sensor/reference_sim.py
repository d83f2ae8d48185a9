"""An independent simulator: MakeHuman's full-resolution hand, its own skinning, no Loop surface.

Why
---
``ahs simulate`` (:mod:`ahs.sensor.simulate`) renders the fitter's own template: the same
control mesh, Loop limit surface and skinning the fitter optimises, so a fit of its
output can be exact by construction (the "inverse crime").  This module shares none of
that.  It renders the *reference hand* (``ahs/data/reference_hand_left.npz``, built by
``scripts/build_reference_hand.py``): MakeHuman's ``hm08`` base mesh of the left hand
as it is (about 1.8k vertices, not remeshed, not subdivided) with a 7 cm forearm stub,
MakeHuman's own skinning weights (up to 6 bones per vertex, the forearm's included),
its own joints and bone frames; it poses it with the linear blend skinning written
here (plain numpy and :class:`scipy.spatial.transform.Rotation`) and renders the
triangles directly.  Only the imaging layer (:mod:`ahs.imaging.render`,
:mod:`ahs.imaging.noise`, :mod:`ahs.imaging.presets`, :mod:`ahs.imaging.camera`) and the
writers of :mod:`ahs.io` are shared with the rest of ahs; nothing of
``ahs.model``/``ahs.fit``/``ahs.infer`` is imported (a test checks this).

Subjects (``subject_seed``)
---------------------------
A global size ``g ~ U(0.85, 1.15)``; every bone's length an independent factor
``s_b ~ U(0.85, 1.15)`` (the 20 hand bones; the forearm keeps its length); a palm
width factor ``w ~ U(0.85, 1.15)`` (the wrist's and the metacarpals' extent along the
rest frame's x, across the hand); a thickness factor per digit ``t_f ~ U(0.85, 1.15)``
(the phalanges' extent perpendicular to their bone).  These are deliberately wider
than the template simulator's anthropometric prior (:mod:`ahs.model.subjects`) and are
applied by a shape model the fitter does not have: each bone ``b`` carries an affine map
of the rest mesh, ``A_b(x) = h'_b + g M_b (x - h_b)`` with
``M_b = s_b u u^T + P_b S_b P_b`` (``u`` the unit bone axis, ``P_b = I - u u^T``,
``S_b = t_f I`` for a phalanx, ``diag(w, 1, 1)`` for the wrist and the metacarpals),
``h'_b = A_parent(h_b)`` (the forearm root: ``A(x) = g x`` about the wrist joint), and
a vertex moves by the blend ``sum_b w_b A_b(x)`` of its skinning weights.  Every bone
keeps its direction and becomes exactly ``g s_b`` times as long; joints stay connected.
Any of these factors can be set instead of drawn (``ReferenceSpec.subject_factors``,
``ahs simulate --subject-factor``, a study's ``simulate.reference_subject``): a
controlled study varies one of them with the others at the template's proportions.

Motion (``motion_seed``)
------------------------
The hand turns about the forearm's axis (pronation/supination) from the palm facing
the camera (start within +-10 degrees), through a side view, to the back of the hand
facing the camera (end at 170-190 degrees), along an eased monotonic curve, the
direction (thumb side or little-finger side first) drawn from the seed; the forearm
tilts by up to +-10 degrees and rolls in the image plane by up to +-12 degrees, and the
hand drifts by up to 2 cm around a point ``distance`` in front of the camera.  The
fingers flex and spread smoothly (one flexion level per digit, a raised cosine of a
drawn amplitude, frequency and phase; a shared spread), within these ranges (degrees;
all well inside the normal active ranges of motion, e.g. the AAOS values, *Joint Motion:
Method of Measuring and Recording*, 1965: MCP 0-90, PIP 0-100, DIP 0-90, thumb MCP 0-50,
IP 0-80, wrist flexion 80 / extension 70, radial 20 / ulnar 30 deviation):

* wrist: flexion -25 .. +5 (extension < 0), radial/ulnar deviation -8 .. +8;
* ring / little CMC (palm arching): flexion 0 .. 8 / 0 .. 15, following the digit's level;
* finger MCP: flexion ``-10 + 90 level``; spread (away from the middle finger) up to
  index 12, middle 4, ring 8, little 15 (closing: 40 % of that);
* finger PIP / DIP: flexion ``100 level`` / ``70 level``;
* thumb CMC: flexion ``35 level``, abduction -12 .. +12; thumb MCP / IP: flexion
  ``-5 + 55 level`` / ``-10 + 80 level``;

where ``level`` (0 .. 0.25-0.5, drawn per digit; each joint takes 80-100 % of it) is the
digit's flexion level: the hand opens and half closes.
The MakeHuman rest pose has the hand palmar-flexed by about 16 degrees against the
forearm; the wrist's mean extension of about 10 degrees straightens it.

Output (CONTRACT.md)
--------------------
Through :func:`ahs.io.sequence.write_sequence` (so the folder gets its ``.ahs-output.json``
marker of kind ``sequence``): ``intrinsics.json`` (with ``handedness``), one 16-bit PNG
per frame (stems are video frame numbers, ``000``, ``008``, ...), and ``gt/``:

* ``gt/frames/<stem>.ply``: the true posed surface, camera frame, metres: the reference
  mesh's *hand part*, the faces distal of the template's own wrist plane (1 cm proximal
  of the wrist joint, normal along the forearm; the mesh is split exactly there), so
  the forearm does not dominate surface errors.  It is open at that cut (no cap);
* ``gt/rest.ply``: the same hand part in the subject's rest pose, hand frame (the
  template's rest frame, mirrored in x for a right hand);
* ``gt/params.json``: ``{"format": "ahs-reference-gt", "simulator": "reference",
  "shape": {"bone_lengths_mm": {anatomical name: mm}}, ...}`` with the subject's
  factors, rest joints, the 21 keypoints per frame, the per-frame root transform and
  joint angles;
* ``gt/masks/<stem>.png`` (pixels whose first hit is the hand part) and
  ``gt/clean/<stem>.png`` (the noiseless depth, in the sequence's depth unit).

Bone lengths are ``|tail - head|`` of each bone in the subject's rest pose, with
MakeHuman's joints (the centroids of its ``joint-*`` helper cubes) as heads and tails,
the same joints the template's skeleton was built from, so they mean the same thing as
the template's bone lengths.

A right hand is the left one mirrored in the camera's x (winding reversed): the same
subject and motion seen in a mirror.  Everything is deterministic for the seeds.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from PIL import Image
from scipy.spatial.transform import Rotation

from ahs.version import __version__
from ahs.errors import InputError
from ahs.io.sequence import GroundTruth, write_sequence
from ahs.imaging.camera import Intrinsics
from ahs.imaging.noise import add_noise, noise_preset
from ahs.imaging.presets import (
    forearm_mesh,
    load_preset,
    table_mesh,
    wall_mesh,
)
from ahs.imaging.render import DepthRenderer
from ahs.sensor.spec_checks import BACKGROUNDS, check_sequence_spec, keyframe_stems

__all__ = [
    "BACKGROUNDS",
    "KEYPOINT_LAYOUT",
    "ReferenceHand",
    "ReferencePose",
    "ReferenceSpec",
    "ReferenceSubject",
    "anatomical_bone_name",
    "bone_lengths_mm",
    "bone_transforms",
    "keypoints",
    "load_reference_hand",
    "pose_reference",
    "reference_motion",
    "sample_reference_subject",
    "scaled_intrinsics",
    "shape_rest",
    "simulate_reference_sequence",
]

DATA_FILE = "reference_hand_left.npz"
FOREARM_BONE = "lowerarm.L"
FINGERS = ("thumb", "index", "middle", "ring", "little")

#: Subject factors: each uniform on [1 - SPREAD, 1 + SPREAD].
SUBJECT_SPREAD = {"global_scale": 0.15, "bone": 0.15, "palm_width": 0.15, "finger_thickness": 0.15}

#: The 21 keypoints written per frame: (name, bone, "head" or "tail").
KEYPOINT_LAYOUT: tuple[tuple[str, str, str], ...] = (
    ("wrist", "wrist.L", "head"),
    ("thumb_cmc", "finger1-1.L", "head"), ("thumb_mcp", "finger1-2.L", "head"),
    ("thumb_ip", "finger1-3.L", "head"), ("thumb_tip", "finger1-3.L", "tail"),
) + tuple(
    (f"{FINGERS[n - 1]}_{j}", f"finger{n}-{k}.L", "tail" if j == "tip" else "head")
    for n in range(2, 6) for j, k in (("mcp", 1), ("pip", 2), ("dip", 3), ("tip", 3))
)


def anatomical_bone_name(name: str) -> str:
    """MakeHuman bone name -> anatomical name, the convention of the template's bones.

    ``wrist.L`` -> ``wrist``; ``metacarpalK.L`` -> the metacarpal of finger K+1
    (``metacarpal1.L`` -> ``index_metacarpal``); ``finger1-1..3.L`` -> ``thumb_metacarpal``,
    ``thumb_proximal``, ``thumb_distal`` (MakeHuman's first thumb bone is the metacarpal);
    ``fingerN-1..3.L`` -> ``<finger>_proximal``, ``_middle``, ``_distal``;
    ``lowerarm.L`` -> ``forearm``.  The side suffix (``.L``/``.R``) is ignored.
    """
    stem = name[:-2] if name.endswith((".L", ".R")) else name
    if stem == "lowerarm":
        return "forearm"
    if stem.startswith("metacarpal") and stem[10:] in ("1", "2", "3", "4"):
        return f"{FINGERS[int(stem[10:])]}_metacarpal"
    if len(stem) == 9 and stem.startswith("finger") and stem[7] == "-" and stem[6] in "12345" and stem[8] in "123":
        n, k = int(stem[6]), int(stem[8])
        parts = ("metacarpal", "proximal", "distal") if n == 1 else ("proximal", "middle", "distal")
        return f"{FINGERS[n - 1]}_{parts[k - 1]}"
    return stem


# --------------------------------------------------------------------------- the mesh
@dataclass(frozen=True, eq=False)
class ReferenceHand:
    """The reference left hand in its rest pose (the template's rest frame, metres).

    Attributes:
        vertices: (N, 3) float64 positions, metres.
        faces: (M, 3) int64 triangles, counter-clockwise seen from outside (closed mesh:
            hand, forearm stub, a cap on the stub).
        hand_faces: (M,) bool, faces distal of the wrist plane (the ground truth's part).
        weights: (N, B) float64 skinning weights, rows sum to 1 (bone 0 is the forearm).
        bone_names: (B,) MakeHuman names, ``lowerarm.L`` first, then the template's 20.
        parents: (B,) int64, -1 for the root; ``parents[b] < b``.
        heads, tails: (B, 3) float64 joints, metres.
        frames: (B, 3, 3) float64 rotations, columns = the bone's local x (flexion: a
            positive rotation curls the bone palmar), y (head -> tail), z = x X y.
        truth_cut: (point (3,), normal (3,)) of the wrist plane; distal where
            ``(p - point) . normal > 0``.
        stub_cut: (point, normal) of the plane that ends the forearm stub.
        provenance: the builder's JSON document (source, checksums, statistics).
    """

    vertices: np.ndarray
    faces: np.ndarray
    hand_faces: np.ndarray
    weights: np.ndarray
    bone_names: tuple[str, ...]
    parents: np.ndarray
    heads: np.ndarray
    tails: np.ndarray
    frames: np.ndarray
    truth_cut: tuple[np.ndarray, np.ndarray]
    stub_cut: tuple[np.ndarray, np.ndarray]
    provenance: dict

    @property
    def n_bones(self) -> int:
        return len(self.bone_names)

    def bone(self, name: str) -> int:
        """Index of bone ``name`` (MakeHuman name, e.g. ``"finger3-1.L"``)."""
        return self.bone_names.index(name)


@functools.lru_cache(maxsize=1)
def load_reference_hand() -> ReferenceHand:
    """The shipped reference hand (cached; its arrays are read-only).

    Raises:
        InputError: the shipped file is missing or damaged (rebuild it with
            ``scripts/build_reference_hand.py``).
    """
    res = resources.files("ahs") / "data" / DATA_FILE
    try:
        with resources.as_file(res) as path, np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
        N = len(d["vertices"])
        B = len(d["bone_names"])
        W = np.zeros((N, B))
        wb, wv = d["weight_bones"].astype(np.int64), d["weight_values"].astype(np.float64)
        rows = np.repeat(np.arange(N), wb.shape[1])
        ok = wb.ravel() >= 0
        np.add.at(W, (rows[ok], wb.ravel()[ok]), wv.ravel()[ok])
        W /= W.sum(axis=1, keepdims=True)  # float32 storage: rows sum to 1 again
        f64 = lambda k: d[k].astype(np.float64)
        hand = ReferenceHand(
            vertices=f64("vertices"), faces=d["faces"].astype(np.int64), hand_faces=d["hand_faces"].astype(bool),
            weights=W, bone_names=tuple(str(n) for n in d["bone_names"]), parents=d["parents"].astype(np.int64),
            heads=f64("heads"), tails=f64("tails"), frames=_orthonormal(f64("frames")),
            truth_cut=(f64("truth_cut_point"), f64("truth_cut_normal")),
            stub_cut=(f64("forearm_cut_point"), f64("forearm_cut_normal")),
            provenance=json.loads(str(d["provenance"])))
        for f in dataclasses.fields(hand):  # cached and shared: read-only
            for a in (getattr(hand, f.name) if f.name.endswith("_cut") else (getattr(hand, f.name),)):
                if isinstance(a, np.ndarray):
                    a.flags.writeable = False
        return hand
    except (OSError, KeyError, ValueError) as exc:
        raise InputError(f"cannot read the reference hand ({exc}); rebuild it with "
                         "scripts/build_reference_hand.py", str(res)) from None


def _orthonormal(F: np.ndarray) -> np.ndarray:
    """(B, 3, 3) frames stored as float32, made exact rotations again (SVD polar part)."""
    U, _, Vt = np.linalg.svd(F)
    return U @ Vt


# --------------------------------------------------------------------------- subjects
@dataclass(frozen=True)
class ReferenceSubject:
    """A subject's shape factors (dimensionless).

    Attributes:
        global_scale: ``g``, isotropic size about the wrist joint.
        bone_scale: (B,) ``s_b`` per bone, in the order of ``ReferenceHand.bone_names``
            (the forearm's is 1).
        palm_width: ``w``, the wrist's and metacarpals' extent across the hand (rest x).
        finger_thickness: (5,) ``t_f`` thumb ... little, perpendicular to the phalanges.
    """

    global_scale: float
    bone_scale: np.ndarray
    palm_width: float
    finger_thickness: np.ndarray


def sample_reference_subject(hand: ReferenceHand, seed: int) -> ReferenceSubject:
    """Draw a subject (module docstring); deterministic for ``seed``."""
    rng = np.random.default_rng([int(seed), 0x5EF, 0])
    sp = SUBJECT_SPREAD
    g = rng.uniform(1 - sp["global_scale"], 1 + sp["global_scale"])
    s = rng.uniform(1 - sp["bone"], 1 + sp["bone"], size=hand.n_bones)
    s[hand.bone(FOREARM_BONE)] = 1.0  # not a hand bone; only its thickness follows g
    w = rng.uniform(1 - sp["palm_width"], 1 + sp["palm_width"])
    t = rng.uniform(1 - sp["finger_thickness"], 1 + sp["finger_thickness"], size=5)
    return ReferenceSubject(float(g), s, float(w), t)


#: The factors :func:`fixed_subject` can set, besides the per-bone and per-finger forms
#: ``bone_scale.<anatomical bone>`` and ``finger_thickness.<finger>``.
SUBJECT_FACTORS = ("global_scale", "bone_scale", "palm_width", "finger_thickness")
#: The range a fixed factor may take (the draws' is 0.85-1.15).
FACTOR_RANGE = (0.5, 1.5)


def _check_factors(hand: ReferenceHand, factors: Sequence[tuple[str, float]]) -> None:
    """Raises :class:`InputError` (one line) for the first pair of ``factors`` that is
    not a subject factor and value (:func:`fixed_subject`)."""
    bones = [anatomical_bone_name(n) for n in hand.bone_names if n != FOREARM_BONE]
    for key, value in factors:
        why = _factor_error(key, value, bones)
        if why is not None:
            raise InputError(why)


def _factor_error(key: str, value: Any, hand_bones: Sequence[str]) -> str | None:
    """Why ``key = value`` is not a subject factor (None if it is one)."""
    head, _, part = str(key).partition(".")
    if head not in SUBJECT_FACTORS:
        return f"unknown subject factor {key!r} (expected {', '.join(SUBJECT_FACTORS)}, or bone_scale.<bone>, " \
               "finger_thickness.<finger>)"
    if part and head in ("global_scale", "palm_width"):
        return f"subject factor {head} has no parts (got {key!r})"
    if part and head == "bone_scale" and part not in hand_bones:
        return f"unknown bone {part!r} in {key!r} (expected one of {', '.join(hand_bones)})"
    if part and head == "finger_thickness" and part not in FINGERS:
        return f"unknown finger {part!r} in {key!r} (expected one of {', '.join(FINGERS)})"
    lo, hi = FACTOR_RANGE
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
            or not lo <= value <= hi:
        return f"subject factor {key} must be a number between {lo} and {hi}, got {value!r}"
    return None


def fixed_subject(hand: ReferenceHand, subject: ReferenceSubject,
                  factors: Sequence[tuple[str, float]]) -> ReferenceSubject:
    """``subject`` with some of its factors set instead of drawn (a controlled study:
    one factor varied, the others at the template's proportions or at a draw).

    ``factors`` are ``(key, value)`` pairs applied in order: ``global_scale``,
    ``palm_width``; ``bone_scale`` (every hand bone) or ``bone_scale.<anatomical
    bone>`` (e.g. ``bone_scale.little_proximal``); ``finger_thickness`` (every digit)
    or ``finger_thickness.<finger>``.  Values in :data:`FACTOR_RANGE`.

    Raises:
        InputError: an unknown key or a value out of range (one line).
    """
    _check_factors(hand, factors)
    names = [anatomical_bone_name(n) for n in hand.bone_names]
    g, w = subject.global_scale, subject.palm_width
    s, t = subject.bone_scale.copy(), subject.finger_thickness.copy()
    for key, value in factors:
        head, _, part = key.partition(".")
        v = float(value)
        if head == "global_scale":
            g = v
        elif head == "palm_width":
            w = v
        elif head == "bone_scale":
            for b, n in enumerate(names):
                if hand.bone_names[b] != FOREARM_BONE and (not part or n == part):
                    s[b] = v
        else:
            t[[FINGERS.index(part)] if part else slice(None)] = v
    return ReferenceSubject(float(g), s, float(w), t)


def _digit(name: str) -> int:
    """0..4 for the phalanges of thumb ... little, -1 otherwise."""
    return int(name[6]) - 1 if name.startswith("finger") else -1


def shape_rest(hand: ReferenceHand, subject: ReferenceSubject) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The subject in the rest pose (module docstring, "Subjects").

    Returns:
        (vertices (N, 3), heads (B, 3), tails (B, 3)), metres, rest frame.
    """
    B = hand.n_bones
    g = subject.global_scale
    A = np.zeros((B, 3, 4))  # per-bone affine map of the rest mesh, [M | c]: x -> M x + c
    heads = np.zeros((B, 3))
    tails = np.zeros((B, 3))
    Dw = np.diag([subject.palm_width, 1.0, 1.0])
    for b, name in enumerate(hand.bone_names):
        d = hand.tails[b] - hand.heads[b]
        u = d / np.linalg.norm(d)
        P = np.eye(3) - np.outer(u, u)
        p = hand.parents[b]
        if p < 0:  # the forearm: size only, about the wrist joint (the rest origin)
            M = g * np.eye(3)
            heads[b] = g * hand.heads[b]
        else:
            k = _digit(name)
            S = subject.finger_thickness[k] * np.eye(3) if k >= 0 else Dw
            M = g * (subject.bone_scale[b] * np.outer(u, u) + P @ S @ P)
            heads[b] = A[p, :, :3] @ hand.heads[b] + A[p, :, 3]  # carried by the parent: joints stay joined
        A[b, :, :3] = M
        A[b, :, 3] = heads[b] - M @ hand.heads[b]
        tails[b] = M @ hand.tails[b] + A[b, :, 3]
    X = np.einsum("bij,nj->nbi", A[:, :, :3], hand.vertices) + A[None, :, :, 3]
    V = np.einsum("nb,nbi->ni", hand.weights, X)
    return V, heads, tails


def bone_lengths_mm(hand: ReferenceHand, heads: np.ndarray, tails: np.ndarray) -> dict[str, float]:
    """``{anatomical name: |tail - head| mm}`` of the 20 hand bones (the forearm left out)."""
    return {anatomical_bone_name(n): float(np.linalg.norm(tails[b] - heads[b]) * 1e3)
            for b, n in enumerate(hand.bone_names) if n != FOREARM_BONE}


# --------------------------------------------------------------------------- motion
@dataclass(frozen=True)
class ReferencePose:
    """One frame's pose.

    Attributes:
        rotation: (3, 3) rest frame -> camera rotation of the forearm bone.
        translation: (3,) metres: a rest point ``x`` on the forearm goes to
            ``rotation @ x + translation`` (camera frame).
        angles: (B, 3) radians per bone: (flexion about local x, abduction about local z,
            twist about local y), applied as the intrinsic rotation z, then x, then y
            (abduction first, then flexion about the abducted axis); row 0 (forearm) is 0.
    """

    rotation: np.ndarray
    translation: np.ndarray
    angles: np.ndarray


def _raised(t: np.ndarray, freq: float, phase: float) -> np.ndarray:
    """0..1 raised cosine, smooth in ``t``."""
    return 0.5 * (1.0 - np.cos(2 * np.pi * freq * t + phase))


def reference_motion(hand: ReferenceHand, heads: np.ndarray, tails: np.ndarray, n_frames: int, seed: int,
                     distance: float) -> list[ReferencePose]:
    """The calibration motion (module docstring, "Motion") of a shaped left hand.

    Args:
        hand: the reference hand (frames and tree).
        heads, tails: (B, 3) the subject's rest joints (:func:`shape_rest`), metres.
        n_frames: number of frames (>= 1).
        seed: the motion seed.
        distance: z of the hand's centre (midway between the wrist and the middle
            finger's MCP joint) in the camera frame, metres.
    Returns:
        one :class:`ReferencePose` per frame.
    """
    rng = np.random.default_rng([int(seed), 0x5EF, 1])
    B = hand.n_bones
    deg = np.pi / 180.0
    t = np.linspace(0.0, 1.0, n_frames) if n_frames > 1 else np.zeros(1)

    # Root: the forearm axis vertical in the image (fingers up), the palm's normal
    # (perpendicular to that axis) towards the camera.
    axis = hand.heads[hand.bone("wrist.L")] - hand.heads[0]
    axis /= np.linalg.norm(axis)  # elbow -> wrist, rest frame
    palm = np.array([0.0, 0.0, 1.0]) - axis[2] * axis
    palm /= np.linalg.norm(palm)
    side = np.cross(axis, palm)
    # rest (side, axis, palm) -> camera (side', up = -y, towards the camera = -z)
    R_face = np.stack([np.cross([0.0, -1.0, 0.0], [0.0, 0.0, -1.0]), [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]], axis=1) \
        @ np.stack([side, axis, palm], axis=0)
    direction = rng.choice([-1.0, 1.0])
    turn0 = rng.uniform(-10, 10) * deg
    turn1 = rng.uniform(170, 190) * deg
    ease_mix = rng.uniform(0.0, 1.0)
    ease = (1 - ease_mix) * t + ease_mix * 0.5 * (1 - np.cos(np.pi * t))  # monotonic 0 -> 1
    turn = direction * (turn0 + (turn1 - turn0) * ease)
    tilt = rng.uniform(4, 10) * deg * np.sin(2 * np.pi * rng.uniform(0.5, 1.0) * t + rng.uniform(0, 2 * np.pi))
    roll = rng.uniform(5, 12) * deg * np.sin(2 * np.pi * rng.uniform(0.3, 0.8) * t + rng.uniform(0, 2 * np.pi))
    drift_amp = rng.uniform(0.005, 0.02, size=2)
    drift_ph = rng.uniform(0, 2 * np.pi, size=2)
    centre = 0.5 * (heads[hand.bone("wrist.L")] + heads[hand.bone("finger3-1.L")])

    # Joint angles (degrees in the tables, radians in the pose).
    level_max = rng.uniform(0.25, 0.5, size=5)
    level_f = rng.uniform(0.6, 1.4, size=5)
    level_ph = rng.uniform(0, 2 * np.pi, size=5)
    spread_amp = rng.uniform(0.5, 1.0)
    spread = spread_amp * np.sin(2 * np.pi * rng.uniform(0.5, 1.2) * t + rng.uniform(0, 2 * np.pi))
    joint_k = rng.uniform(0.8, 1.0, size=B)  # per-joint share of the digit's level
    wrist_flex = -10.0 + rng.uniform(5, 12) * np.sin(2 * np.pi * rng.uniform(0.4, 1.0) * t + rng.uniform(0, 2 * np.pi))
    wrist_dev = rng.uniform(3, 8) * np.sin(2 * np.pi * rng.uniform(0.4, 1.0) * t + rng.uniform(0, 2 * np.pi))
    thumb_abd = rng.uniform(6, 12) * np.sin(2 * np.pi * rng.uniform(0.4, 1.0) * t + rng.uniform(0, 2 * np.pi))
    flex_range = {1: (-10.0, 80.0), 2: (0.0, 100.0), 3: (0.0, 70.0)}
    thumb_range = {1: (0.0, 35.0), 2: (-5.0, 50.0), 3: (-10.0, 70.0)}
    spread_max = {2: 12.0, 3: 4.0, 4: 8.0, 5: 15.0}
    cmc_max = {"metacarpal3.L": (4, 8.0), "metacarpal4.L": (5, 15.0)}  # ring, little: palm arching

    # Spread sign per proximal phalanx: a +z rotation moves its tail by z x d; the index
    # spreads towards the thumb (rest -x), the ring and little fingers away from it.
    spread_sign = {}
    for n in range(2, 6):
        b = hand.bone(f"finger{n}-1.L")
        towards_thumb = np.cross(hand.frames[b][:, 2], tails[b] - heads[b]) @ np.array([-1.0, 0.0, 0.0])
        spread_sign[n] = np.sign(towards_thumb) * (1.0 if n <= 3 else -1.0)

    poses = []
    for f, u in enumerate(t):
        level = level_max * _raised(np.array(u), level_f, level_ph)  # (5,) per digit
        ang = np.zeros((B, 3))  # degrees: flexion, abduction, twist
        ang[hand.bone("wrist.L")] = [np.clip(wrist_flex[f], -25, 5), np.clip(wrist_dev[f], -8, 8), 0.0]
        for name, (n, hi) in cmc_max.items():
            ang[hand.bone(name), 0] = hi * level[n - 1] / max(level_max[n - 1], 1e-9)
        for n in range(1, 6):
            for k in (1, 2, 3):
                b = hand.bone(f"finger{n}-{k}.L")
                lo, hi = (thumb_range if n == 1 else flex_range)[k]
                ang[b, 0] = lo + (hi - lo) * level[n - 1] * joint_k[b]
        for n in range(2, 6):
            s = spread[f] if spread[f] > 0 else 0.4 * spread[f]  # fingers close less than they spread
            ang[hand.bone(f"finger{n}-1.L"), 1] = spread_max[n] * s * spread_sign[n]
        ang[hand.bone("finger1-1.L"), 1] = thumb_abd[f]
        # Camera-frame turns about the hand's centre: turn about the image's vertical
        # (the forearm's axis after R_face), then tilt (about x) and roll (about z).
        Rc = Rotation.from_euler("ZXY", [roll[f], tilt[f], turn[f]]).as_matrix()
        R = Rc @ R_face
        drift = np.array([drift_amp[0] * np.sin(2 * np.pi * u + drift_ph[0]),
                          drift_amp[1] * np.sin(2 * np.pi * u + drift_ph[1]), 0.0])
        trans = np.array([0.0, 0.0, distance]) + drift - R @ centre
        poses.append(ReferencePose(R, trans, ang * deg))
    return poses


# --------------------------------------------------------------------------- skinning
def bone_transforms(hand: ReferenceHand, heads: np.ndarray, pose: ReferencePose) -> np.ndarray:
    """(B, 3, 4) rest -> camera rigid transforms ``[R | c]`` of every bone.

    A bone rotates about its own head, in its own frame, relative to its parent:
    ``T_b(x) = T_parent(h_b + F_b L_b F_b^T (x - h_b))`` with ``F_b`` the bone's frame and
    ``L_b`` its local rotation; the root (forearm) is ``T_0(x) = R x + t``.

    Args:
        heads: (B, 3) the subject's rest heads (metres), the rotation centres.
    """
    B = hand.n_bones
    L = Rotation.from_euler("ZXY", pose.angles[:, [1, 0, 2]]).as_matrix()  # intrinsic: abduct, flex, twist
    T = np.zeros((B, 3, 4))
    for b in range(B):
        p = hand.parents[b]
        if p < 0:
            T[b, :, :3], T[b, :, 3] = pose.rotation, pose.translation
            continue
        Rl = hand.frames[b] @ L[b] @ hand.frames[b].T
        R = T[p, :, :3] @ Rl
        T[b, :, :3] = R
        T[b, :, 3] = T[p, :, :3] @ heads[b] + T[p, :, 3] - R @ heads[b]
    return T


def pose_reference(hand: ReferenceHand, rest_vertices: np.ndarray, heads: np.ndarray, tails: np.ndarray,
                   pose: ReferencePose) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Linear blend skinning of the shaped rest mesh.

    Args:
        rest_vertices: (N, 3) the subject's rest mesh (:func:`shape_rest`), metres.
        heads, tails: (B, 3) its rest joints.
    Returns:
        (vertices (N, 3), heads (B, 3), tails (B, 3)) posed, camera frame, metres.
    """
    T = bone_transforms(hand, heads, pose)
    X = np.einsum("bij,nj->nbi", T[:, :, :3], rest_vertices) + T[None, :, :, 3]
    V = np.einsum("nb,nbi->ni", hand.weights, X)
    h = np.einsum("bij,bj->bi", T[:, :, :3], heads) + T[:, :, 3]
    tl = np.einsum("bij,bj->bi", T[:, :, :3], tails) + T[:, :, 3]
    return V, h, tl


def keypoints(hand: ReferenceHand, heads: np.ndarray, tails: np.ndarray) -> np.ndarray:
    """(21, 3) keypoints of :data:`KEYPOINT_LAYOUT` from (B, 3) heads and tails."""
    return np.array([(heads if end == "head" else tails)[hand.bone(b)] for _, b, end in KEYPOINT_LAYOUT])


# --------------------------------------------------------------------------- spec
@dataclass(frozen=True)
class ReferenceSpec:
    """What to simulate with the reference hand.

    Attributes:
        subject_seed: seed of the subject's shape.
        motion_seed: seed of the motion.
        frames: number of frames (1..1000).
        sensor: sensor preset name (:func:`ahs.imaging.presets.preset_names`).
        hand: "left" or "right".
        noise: noise preset name, "sensor" for the sensor's own model, or "none".
        background: "wall", "table" or "none".
        distance: z of the hand's centre in metres; None: 0.3 m beyond the sensor's
            near limit (0.5 m for the SR300, 0.8 m for the Kinects).
        frame_step: video frames (at 30 fps) between keyframes; stems are the video frame
            numbers (``000``, ``008``, ...).
        forearm: True: the MakeHuman forearm stub and, from its end, a frustum
            (:func:`ahs.imaging.presets.forearm_mesh`) that leaves the image as a real
            forearm does; False: the hand part alone (open at the wrist plane).
        image_scale: image size factor applied to the preset (focal lengths and principal
            point follow): 0.5 gives QVGA 320x240 from the 640x480 presets.
        subject_factors: ``(factor, value)`` pairs (or a mapping) that replace the
            subject's draws (:func:`fixed_subject`): e.g. ``(("bone_scale", 1.0),
            ("finger_thickness", 1.0), ("global_scale", 1.0), ("palm_width", 1.15))``
            is the template's proportions with a wide palm.  Recorded in
            ``gt/params.json`` (``subject.fixed_factors``).
    """

    subject_seed: int = 0
    motion_seed: int = 0
    frames: int = 15
    sensor: str = "sr300"
    hand: str = "left"
    noise: str = "sensor"
    background: str = "wall"
    distance: float | None = None
    frame_step: int = 8
    forearm: bool = True
    image_scale: float = 1.0
    subject_factors: tuple[tuple[str, float], ...] = ()

    def __post_init__(self) -> None:
        # From a study's task (JSON: lists of pairs) or a mapping: kept as pairs, hashable.
        f = self.subject_factors
        pairs = f.items() if isinstance(f, Mapping) else f
        try:
            norm = tuple((str(k), v) for k, v in pairs)
        except (TypeError, ValueError):
            raise InputError(f"subject_factors must be pairs of a factor and a number, got {f!r}") from None
        object.__setattr__(self, "subject_factors", norm)

    def validate(self) -> None:
        """Raises :class:`InputError` (one line) for the first bad field."""
        check_sequence_spec(self)
        if self.subject_factors:
            _check_factors(load_reference_hand(), self.subject_factors)
        s = self.image_scale
        if isinstance(s, bool) or not isinstance(s, (int, float)) or not math.isfinite(s) or not 0.1 <= s <= 2.0:
            raise InputError(f"image_scale must be a number between 0.1 and 2, got {s!r}")
        if self.distance is not None:
            preset = load_preset(self.sensor)
            lo, hi = preset.depth_min_m + 0.15, preset.depth_max_m - 0.15  # the hand is ~25 cm deep when turned
            z = self.distance
            if isinstance(z, bool) or not isinstance(z, (int, float)) or not math.isfinite(z) or not lo <= z <= hi:
                raise InputError(f"distance must be between {lo:.2f} and {hi:.2f} m for the {self.sensor} "
                                 f"(its range {preset.depth_min_m}..{preset.depth_max_m} m), got {z!r}")


def scaled_intrinsics(intr: Intrinsics, scale: float) -> Intrinsics:
    """``intr`` for an image ``scale`` times as large (pixel centres on integers:
    ``c' = (c + 0.5) s - 0.5``)."""
    if scale == 1.0:
        return intr
    w, h = max(1, round(intr.width * scale)), max(1, round(intr.height * scale))
    sx, sy = w / intr.width, h / intr.height
    return dataclasses.replace(intr, width=w, height=h, fx=intr.fx * sx, fy=intr.fy * sy,
                               cx=(intr.cx + 0.5) * sx - 0.5, cy=(intr.cy + 0.5) * sy - 0.5)


def _log(msg: str, quiet: bool) -> None:
    from ahs import progress

    progress.say(f"ahs simulate: {msg}", quiet)


def _stub_ring(hand: ReferenceHand, rest: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[float, float]]:
    """The end of the forearm stub in the subject's rest pose: (centre, direction towards
    the elbow, width axis, (semi-axis along it, across)), for the forearm continuation."""
    pt, n = hand.stub_cut
    on = np.abs((hand.vertices - pt) @ n) < 1e-6
    ring = rest[on]
    across = np.array([1.0, 0.0, 0.0]) - n[0] * n
    across /= np.linalg.norm(across)
    other = np.cross(n, across)
    a, c = ring @ across, ring @ other
    # the middle of the ring's extent in the plane, at the ring's mean height along n
    centre = ((ring.mean(axis=0) @ n) * n + 0.5 * (a.max() + a.min()) * across
              + 0.5 * (c.max() + c.min()) * other)
    return centre, -n, across, (0.5 * float(np.ptp(a)), 0.5 * float(np.ptp(c)))


# --------------------------------------------------------------------------- the simulation
def simulate_reference_sequence(out: str | Path, spec: ReferenceSpec = ReferenceSpec(), quiet: bool = False,
                                force: bool = False) -> dict:
    """Simulate and write a sequence with the reference hand (atomically).

    ``out`` must be new or empty, or an earlier simulated sequence (replaced only with
    ``force``): :func:`ahs.io.outputs.check_output`.

    Returns:
        the content of ``gt/params.json``.
    Raises:
        InputError: a bad spec or ``out`` (one line).
    """
    from ahs.io.outputs import check_output

    spec.validate()
    out = Path(out)
    check_output(out, "sequence", force)
    preset = load_preset(spec.sensor)
    intr = dataclasses.replace(scaled_intrinsics(preset.intrinsics, float(spec.image_scale)), handedness=spec.hand)
    noise = noise_preset(preset.noise_model if spec.noise == "sensor" else spec.noise)
    distance = spec.distance if spec.distance is not None else preset.depth_min_m + 0.3
    hand = load_reference_hand()
    subject = sample_reference_subject(hand, spec.subject_seed)
    if spec.subject_factors:
        subject = fixed_subject(hand, subject, spec.subject_factors)
    rest, heads0, tails0 = shape_rest(hand, subject)
    poses = reference_motion(hand, heads0, tails0, spec.frames, spec.motion_seed, distance)
    lengths = bone_lengths_mm(hand, heads0, tails0)
    mirror = spec.hand == "right"
    S = np.array([-1.0, 1.0, 1.0]) if mirror else np.ones(3)

    # The truth: the hand part (faces distal of the wrist plane), compacted.
    used = np.unique(hand.faces[hand.hand_faces])
    remap = -np.ones(len(hand.vertices), dtype=np.int64)
    remap[used] = np.arange(len(used))
    truth_faces = remap[hand.faces[hand.hand_faces]]
    if spec.forearm:
        render_faces, render_sel = hand.faces, slice(None)
    else:
        render_faces, render_sel = truth_faces, used
    if mirror:  # a reflection turns the winding inside out
        truth_faces = truth_faces[:, [0, 2, 1]]
        render_faces = render_faces[:, [0, 2, 1]]
    hand_tri = hand.hand_faces if spec.forearm else np.ones(len(truth_faces), dtype=bool)
    ring_c, ring_dir, ring_w, ring_r = _stub_ring(hand, rest)

    hand_mm = np.linalg.norm(tails0[hand.bone("finger3-3.L")] - heads0[hand.bone("wrist.L")]) * 1e3
    renderer = DepthRenderer(intr)  # first: a Dr.Jit that cannot run is one line, before any progress
    _log(f"reference hand, subject {spec.subject_seed} (size {subject.global_scale:.2f}, wrist to middle tip "
         f"{hand_mm:.0f} mm), {spec.frames} frames, {preset.name} {intr.width}x{intr.height}, noise {noise.name}",
         quiet)

    stems = keyframe_stems(spec.frames, spec.frame_step)
    depth = np.zeros((spec.frames, intr.height, intr.width))
    clean = np.zeros_like(depth)
    masks = np.zeros(depth.shape, dtype=bool)
    gt_frames: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    frame_params = []
    for i, (stem, pose) in enumerate(zip(stems, poses)):
        V, h, tl = pose_reference(hand, rest, heads0, tails0, pose)
        V, h, tl = V * S, h * S, tl * S
        if i == 0:
            renderer.add_mesh("hand", V[render_sel], render_faces)
            if spec.background == "wall":
                renderer.add_mesh("wall", *wall_mesh(distance + 0.45))
            elif spec.background == "table":
                # Below the hand and the forearm (which points down, up to ~35 cm).
                renderer.add_mesh("table", *table_mesh(0.4))
        else:
            renderer.set_vertices("hand", V[render_sel], rebuild=False)
        if spec.forearm:
            # The forearm beyond the stub, posed with the forearm bone; it starts 5 mm
            # inside the stub so that neither cap shows.
            R, c = pose.rotation, pose.translation
            fa_v, fa_f = forearm_mesh(
                (R @ (ring_c - 0.005 * ring_dir) + c) * S, (R @ ring_dir) * S, length_m=0.22 * subject.global_scale,
                wrist_radii_m=ring_r, elbow_radii_m=(1.3 * ring_r[0], 1.45 * ring_r[1]), width_axis=(R @ ring_w) * S)
            if mirror:
                fa_f = fa_f[:, [0, 2, 1]]
            if "forearm" in renderer.names:
                renderer.set_vertices("forearm", fa_v, rebuild=False)
            else:
                renderer.add_mesh("forearm", fa_v, fa_f)
        renderer.rebuild()
        res = renderer.render()
        clean[i] = np.where((res.depth >= preset.depth_min_m) & (res.depth <= preset.depth_max_m), res.depth, 0.0)
        tri = res.triangle
        on_hand = res.mask_of("hand") & (tri >= 0)
        on_hand[on_hand] = hand_tri[tri[on_hand]]
        masks[i] = on_hand & (clean[i] > 0)
        depth[i] = add_noise(clean[i], intr, noise, np.random.default_rng([spec.subject_seed, spec.motion_seed, i, 0x5EF]),
                             normals=res.normal)
        depth[i][(depth[i] < preset.depth_min_m) | (depth[i] > preset.depth_max_m)] = 0.0
        gt_frames[stem] = (V[used], truth_faces)
        frame_params.append({
            "stem": stem,
            "root_rotation": pose.rotation.tolist(), "root_translation_m": pose.translation.tolist(),
            "joint_angles_deg": {anatomical_bone_name(n): (np.degrees(pose.angles[b])).round(6).tolist()
                                 for b, n in enumerate(hand.bone_names) if b > 0},
            # 1e-7 m (0.1 micrometre) keeps the JSON small and loses nothing measurable
            "keypoints": np.round(keypoints(hand, h, tl), 7).tolist(),
            "heads": {anatomical_bone_name(n): np.round(h[b], 7).tolist() for b, n in enumerate(hand.bone_names)},
            "tails": {anatomical_bone_name(n): np.round(tl[b], 7).tolist() for b, n in enumerate(hand.bone_names)},
        })
        _log(f"frame {i + 1}/{spec.frames}: {int(masks[i].sum())} hand pixels", quiet)

    names = [n for n in hand.bone_names]
    params: dict[str, Any] = {
        "format": "ahs-reference-gt",
        "simulator": "reference",
        "version": __version__,
        "handedness": spec.hand,
        "sensor": preset.name,
        "image_size": [intr.width, intr.height],
        "image_scale": float(spec.image_scale),
        "noise": noise.name,
        "background": spec.background,
        "forearm": spec.forearm,
        "distance_m": float(distance),
        "subject_seed": spec.subject_seed,
        "motion_seed": spec.motion_seed,
        "frame_step": spec.frame_step,
        "mesh": {
            "source": "MakeHuman hm08 base mesh (anny==0.6.2, CC0), full resolution, "
                      "ahs/data/reference_hand_left.npz (scripts/build_reference_hand.py)",
            "n_vertices": len(hand.vertices), "n_faces": len(hand.faces),
            "truth_vertices": len(used), "truth_faces": len(truth_faces),
        },
        "truth_cut": {
            "description": ("gt/frames and gt/rest hold the faces distal of the template's wrist plane (1 cm "
                            "proximal of the wrist joint, normal along the forearm towards the hand), split exactly "
                            "there in the unshaped rest mesh and carried along by the skinning; open at the cut"),
            "point": (hand.truth_cut[0] * S).tolist(), "normal": (hand.truth_cut[1] * S).tolist(),
        },
        "subject": {
            "global_scale": subject.global_scale,
            "bone_scale": {anatomical_bone_name(n): float(subject.bone_scale[b])
                           for b, n in enumerate(names) if n != FOREARM_BONE},
            "palm_width": subject.palm_width,
            "finger_thickness": dict(zip(FINGERS, map(float, subject.finger_thickness))),
            "wrist_to_middle_tip_mm": float(hand_mm),  # joints: wrist head to finger3-3 tail
            "distribution": {k: f"U({1 - v:.2f}, {1 + v:.2f})" for k, v in SUBJECT_SPREAD.items()},
            "fixed_factors": {k: float(v) for k, v in spec.subject_factors},
        },
        # CONTRACT.md: shape.bone_lengths_mm (bone name -> mm) is what any simulator's
        # ground truth may carry; names are anatomical (ahs.model.template.anatomical_name).
        "shape": {"bone_lengths_mm": lengths},
        "bones": [{"name": anatomical_bone_name(n), "makehuman": n,
                   "parent": None if hand.parents[b] < 0 else anatomical_bone_name(names[hand.parents[b]]),
                   "rest_head_m": (heads0[b] * S).tolist(), "rest_tail_m": (tails0[b] * S).tolist()}
                  for b, n in enumerate(names)],
        "keypoint_layout": [k for k, _, _ in KEYPOINT_LAYOUT],
        "rest_keypoints": (keypoints(hand, heads0, tails0) * S).tolist(),
        "frames": frame_params,
    }
    rest_truth = rest[used] * S
    unit = intr.depth_unit_m

    def extra(tmp: Path) -> None:
        (tmp / "gt" / "masks").mkdir(parents=True, exist_ok=True)
        (tmp / "gt" / "clean").mkdir(parents=True, exist_ok=True)
        for stem, m, c in zip(stems, masks, clean):
            Image.fromarray((m * 255).astype(np.uint8)).save(tmp / "gt" / "masks" / f"{stem}.png")
            Image.fromarray(np.rint(c / unit).astype(np.uint16)).save(tmp / "gt" / "clean" / f"{stem}.png")

    write_sequence(out, intr, stems, depth, GroundTruth(gt_frames, (rest_truth, truth_faces), params), extra)
    _log(f"wrote {out}", quiet)
    return params

