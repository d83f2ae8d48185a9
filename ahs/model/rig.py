"""A hand model as a rig: skeleton, skin weights on the limit surface, and keyframes.

The bridge from the model (:mod:`ahs.model.kinematics`, :mod:`ahs.model.loop`) to the
file format (:mod:`ahs.io.gltf`): a fit's ``model.glb`` and ``ahs model export --gltf``.
"""

from __future__ import annotations

from collections.abc import Sequence as Seq
from typing import Any

import numpy as np
import numpy.typing as npt

from ahs.io.gltf import Rig, top_weights
from ahs.io.sequence import frame_numbers
from ahs.model import kinematics as kin

__all__ = ["hand_rig", "keyframe_times"]


def keyframe_times(stems: Seq[str], fps: float = 30.0) -> np.ndarray:
    """Animation times (s) of the fitted frames: the stems are video frame numbers
    (CONTRACT.md's ``000.png, 008.png, ...``, :func:`ahs.io.sequence.frame_numbers`) at
    ``fps``; stems that are not increasing numbers are spaced one frame apart."""
    n = frame_numbers(stems)
    if n is None:
        n = np.arange(len(stems), dtype=np.float64)
    return (n - (n[0] if len(n) else 0.0)) / fps


def hand_rig(model: Any, core: npt.ArrayLike, kappa: npt.ArrayLike, theta: npt.ArrayLike, stems: Seq[str],
             level: int = 3) -> Rig:
    """A hand model as a rig (:class:`ahs.io.gltf.Rig`): a fit's ``model.glb``, or the
    template's (``ahs model export --gltf``).

    Args:
        model: the :class:`~ahs.model.hand.HandModel`.
        core: (M, 3) the user's rest control mesh V_c, metres.
        kappa: (n_shape,) the user's shape; theta: (K, n_pose) a pose per keyframe.
        stems: (K,) keyframe names (frame stems: their numbers give the times).
        level: tessellation level of the rest surface.

    The bind pose is the user's rest pose: the rest limit surface ``W V_c`` with the
    joints at the user's bone lengths ``kappa``; each surface vertex takes the control
    vertices' skinning weights through the same limit-surface map (``W w``), cut to the
    4 largest (glTF's JOINTS_0 / WEIGHTS_0) and renormalised.  Each frame is a keyframe
    whose joint transforms are the fitted skinning transforms (:func:`ahs.model.kinematics.skinning_transforms`,
    camera frame).  A rig has no per-frame instance offsets, and blending weights on the
    limit surface is not blending the control mesh's posed vertices, so the posed rig
    differs from ``frames/<stem>.ply`` by those two (a test measures it).
    """
    core = np.asarray(core, dtype=np.float64)
    kappa = np.asarray(kappa, dtype=np.float64)
    theta = np.asarray(theta, dtype=np.float64).reshape(len(stems), -1)
    tess = model.tessellation(level)
    V = np.asarray(tess.W @ core)
    Ws = np.asarray(tess.W @ model.template.weights)
    joints, weights = top_weights(Ws, 4)
    skel = model.skeleton
    B = model.n_bones
    C0, _ = kin.rest_chain(skel, kappa, jacobian=False)
    bind = np.array(C0, dtype=np.float64)
    bind[:, :3, 3] *= kappa[0]  # the joints of the rest mesh at the user's scale
    world = np.zeros((len(stems), B, 4, 4))
    for f in range(len(stems)):
        M, _, _ = kin.skinning_transforms(skel, theta[f], kappa)
        world[f, :, :3, :] = M
        world[f, :, 3, 3] = 1.0
        world[f] = world[f] @ bind
    return Rig(vertices=V, faces=np.asarray(tess.triangles), joints=joints, weights=weights,
               parents=np.asarray(skel.parents), bind=bind, names=tuple(model.template.bone_names),
               times=keyframe_times(stems), world=world, keyframe_names=tuple(stems))
