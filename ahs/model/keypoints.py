"""The 21 hand keypoints of the common layout, from the model's skeleton.

Hand datasets and trackers (the OpenPose hand model, FreiHAND, MediaPipe Hands,
InterHand2.6M's single-hand subset) annotate 21 keypoints in one order: the wrist,
then each digit from its base to its tip, thumb first::

     0  wrist
     1  thumb_cmc    2  thumb_mcp    3  thumb_ip     4  thumb_tip
     5  index_mcp    6  index_pip    7  index_dip    8  index_tip
     9  middle_mcp  10  middle_pip  11  middle_dip  12  middle_tip
    13  ring_mcp    14  ring_pip    15  ring_dip    16  ring_tip
    17  little_mcp  18  little_pip  19  little_dip  20  little_tip

(:data:`KEYPOINTS`; MediaPipe calls the little finger ``pinky``.)  On the template's
skeleton (MakeHuman's hand rig: a ``wrist`` bone, ``metacarpal1-4`` for the index to
the little finger, and three bones ``finger<d>-1..3`` per digit, ``finger1`` the
thumb) a keypoint is a bone's head, and a tip is the tail of the digit's last bone:

- wrist: the head of ``wrist`` (the origin of the rest frame);
- thumb: the heads of ``finger1-1`` (CMC), ``finger1-2`` (MCP), ``finger1-3`` (IP), and
  the tail of ``finger1-3``;
- the fingers ``d`` = 2..5: the heads of ``finger<d>-1`` (MCP), ``-2`` (PIP), ``-3``
  (DIP), and the tail of ``finger<d>-3``.

Where the rig puts a joint is where a fit puts it: joint centres inside the surface, as
the skeleton (:func:`ahs.model.kinematics.joint_positions`) has them, not surface
landmarks; a dataset's annotators may place the fingertip at the nail's end instead.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from ahs.model.template import bone_stem

__all__ = ["KEYPOINTS", "KeypointMap", "keypoint_map", "keypoints"]

_DIGITS = ("thumb", "index", "middle", "ring", "little")
_THUMB_PARTS = ("cmc", "mcp", "ip", "tip")
_FINGER_PARTS = ("mcp", "pip", "dip", "tip")

#: The 21 keypoint names, in the common order (module docstring).
KEYPOINTS: tuple[str, ...] = ("wrist",) + tuple(
    f"{digit}_{part}" for digit in _DIGITS for part in (_THUMB_PARTS if digit == "thumb" else _FINGER_PARTS))


@dataclass(frozen=True)
class KeypointMap:
    """Where each of the 21 keypoints sits on a skeleton.

    Attributes:
        bone: (21,) int bone index per keypoint.
        tail: (21,) bool: the keypoint is that bone's tail (else its head).
    """

    bone: np.ndarray
    tail: np.ndarray


def keypoint_map(bone_names: Any) -> KeypointMap:
    """The :class:`KeypointMap` of a skeleton with MakeHuman's hand bone names.

    Args:
        bone_names: the skeleton's bone names, with or without a side suffix
            (``"finger2-1.L"`` or ``"finger2-1"``).
    Raises:
        ValueError: a bone the layout needs is missing (names it).
    """
    stems = [bone_stem(str(n)) for n in bone_names]
    wanted = [("wrist", False)]
    for d in range(1, 6):
        wanted += [(f"finger{d}-1", False), (f"finger{d}-2", False), (f"finger{d}-3", False), (f"finger{d}-3", True)]
    missing = sorted({name for name, _ in wanted if name not in stems})
    if missing:
        raise ValueError(f"the skeleton has no bone {', '.join(missing)} for the 21-keypoint layout")
    return KeypointMap(np.array([stems.index(name) for name, _ in wanted]),
                       np.array([t for _, t in wanted], dtype=bool))


def keypoints(heads: npt.ArrayLike, tails: npt.ArrayLike, kmap: KeypointMap) -> np.ndarray:
    """The 21 keypoints from a skeleton's bone heads and tails.

    Args:
        heads, tails: (..., B, 3) bone heads and tails (any frame, any unit).
        kmap: :func:`keypoint_map` of the skeleton.
    Returns:
        (..., 21, 3) in the order of :data:`KEYPOINTS`, same frame and unit.
    """
    h = np.asarray(heads, dtype=np.float64)
    t = np.asarray(tails, dtype=np.float64)
    if h.shape != t.shape or h.shape[-1] != 3:
        raise ValueError(f"heads {h.shape} and tails {t.shape} must both be (..., B, 3)")
    return np.where(kmap.tail[:, None], t[..., kmap.bone, :], h[..., kmap.bone, :])
