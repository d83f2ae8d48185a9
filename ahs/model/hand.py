"""The hand model: template + skeleton + Loop subdivision surface, as one object.

A thin, immutable wrapper around the pure functions of :mod:`ahs.model.kinematics`
and :mod:`ahs.model.loop`.  Everything that depends only on the topology (patch
structure, tessellation matrices) is computed once per handedness and cached.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import numpy as np

from ahs.model import kinematics as kin
from ahs.model import loop
from ahs.model.pose_prior import PoseLimits, hand_limits
from ahs.model.template import Template, load_template


@dataclass(frozen=True)
class HandModel:
    """A rigged Loop-subdivision hand.

    Attributes:
        template: control mesh, bones and skinning weights (rest frame, metres).
        skeleton: the rest skeleton derived from the template.
        patches: Loop patch structure of the control mesh.
        limits: joint limits and pose prior.
        surface_kind: "loop" (the Loop limit surface, the model of the paper) or "linear"
            (the control mesh's own flat triangles, :func:`ahs.model.loop.linear_patches`;
            the ablation of Taylor et al. 2014, Sec. 5).
    """

    template: Template
    skeleton: kin.Skeleton
    patches: loop.Patches
    limits: PoseLimits
    surface_kind: str = "loop"

    @property
    def handedness(self) -> str:
        return self.template.handedness

    @property
    def n_bones(self) -> int:
        return self.skeleton.n_bones

    @property
    def n_pose(self) -> int:
        return kin.n_pose(self.n_bones)

    @property
    def n_shape(self) -> int:
        return kin.n_shape(self.n_bones)

    def rest_vertices(self, kappa: np.ndarray | None = None, jacobian: bool = False) -> kin.Posed:
        """Control vertices of the template retargeted to bone lengths ``kappa``, (M, 3) m."""
        k = kin.identity_shape(self.n_bones) if kappa is None else kappa
        return kin.retarget(self.skeleton, self.template.weights, self.template.vertices, k, jacobian)

    def pose(
        self,
        theta: np.ndarray,
        kappa: np.ndarray | None = None,
        vertices: np.ndarray | None = None,
        jacobian: bool = False,
    ) -> kin.Posed:
        """Posed control vertices ``P(V; theta, kappa)``, (M, 3) metres.

        ``vertices`` is the user's rest control mesh; by default the template
        retargeted to ``kappa``.
        """
        k = kin.identity_shape(self.n_bones) if kappa is None else np.asarray(kappa)
        V = self.rest_vertices(k).points if vertices is None else vertices
        return kin.pose_vertices(self.skeleton, self.template.weights, V, theta, k, jacobian)

    def tessellation(self, level: int) -> loop.Tessellation:
        """The limit-surface tessellation at ``level`` samples per patch edge (cached)."""
        return _tessellation(self.handedness, level, self.surface_kind)

    def surface(self, control_vertices: np.ndarray, level: int) -> tuple[np.ndarray, np.ndarray]:
        """Points (P, 3) and triangles (T, 3) of the limit surface of a control mesh."""
        tess = self.tessellation(level)
        return tess.W @ np.asarray(control_vertices), tess.triangles


#: The surfaces a :class:`HandModel` can have.
SURFACES = ("loop", "linear")


@functools.lru_cache(maxsize=8)
def load_hand(hand: str = "left", surface: str = "loop") -> HandModel:
    """The shipped hand model for ``hand`` ("left" or "right") with the given
    ``surface`` (one of :data:`SURFACES`), cached."""
    if surface not in SURFACES:
        raise ValueError(f"surface must be one of {', '.join(SURFACES)}, got {surface!r}")
    if surface == "linear":
        return dataclasses.replace(load_hand(hand), patches=loop.linear_patches(load_hand(hand).patches),
                                   surface_kind="linear")
    t = load_template(hand)
    return HandModel(
        template=t,
        skeleton=kin.Skeleton.from_template(t),
        patches=loop.build_patches(t.faces, len(t.vertices)),
        limits=hand_limits(t.bone_names, t.handedness),
    )


@functools.lru_cache(maxsize=16)
def _tessellation(hand: str, level: int, surface: str = "loop") -> loop.Tessellation:
    return loop.tessellate(load_hand(hand, surface).patches, level)
