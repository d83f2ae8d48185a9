"""When a fit has stopped moving: the correspondence stages' stopping rule.

An energy that still falls says little about whether the personalised model is still
changing (a robust kernel's tail, a frame sliding a finger), so the correspondence
stages stop when what the user takes away (the core mesh and the rest joints) and the
median frame's posed joints moved less than a tolerance for a few accepted steps in a
row (:func:`ahs.fit.lm.levenberg_marquardt`'s ``converged``).  The render refinement
works on the same state but stops on rejected steps instead: on the bench sequence it
ends with six accepted steps that each still move the model, then four rejections at
growing damping (its energy is piecewise smooth), so this rule would not have fired.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from ahs.fit.energy import State
from ahs.model import kinematics as kin

__all__ = ["stopped_moving"]


def stopped_moving(model: Any, tol_m: float) -> Callable[[State, State], bool] | None:
    """``(a, b) -> bool``: from state a to state b, no core vertex and no rest joint
    moved by ``tol_m`` or more, nor did the posed joints of the median frame (None
    when ``tol_m`` is 0).  The median, not the maximum, over frames: measured, one
    frame of 15 (a side view) kept sliding a finger by 0.1-2.6 mm per step for 20
    steps while the rest model and every other frame had settled."""
    if not tol_m > 0:
        return None
    skel = model.skeleton
    rest_theta = kin.identity_pose(model.n_bones)

    def joints(st: State) -> np.ndarray:
        """(1 + F, 2B, 3): rest joints, then each frame's posed joints."""
        out = []
        for th in (rest_theta, *st.theta):
            h, t = kin.joint_positions(skel, th, st.kappa)
            out.append(np.concatenate([h.points, t.points]))
        return np.stack(out)

    def moved_less(a: State, b: State) -> bool:
        ja, jb = joints(a), joints(b)
        move = np.abs(ja - jb).max(axis=(1, 2))
        core = np.abs(a.core - b.core).max(initial=0.0)
        posed = float(np.median(move[1:])) if len(move) > 1 else 0.0
        return bool(max(core, move[0], posed) < tol_m)

    return moved_less
