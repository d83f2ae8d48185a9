"""Data types shared by both fitters (correspondence-based and render-and-compare).

The data flow is one-way: a sequence is read and segmented into :class:`FitData`;
an initialiser produces :class:`FitParams`; a fitter refines them and returns a
:class:`FitOutcome`; :mod:`ahs.fit.result` turns that into the files of
CONTRACT.md.  No fitter ever reads ``gt/``.

Units: metres and radians inside the package; energies are reported in the units
of :mod:`ahs.fit.energy` (centimetres for lengths, following the supplement's
weights).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from ahs.imaging.camera import Intrinsics

#: The fit methods (:func:`ahs.fit.run.run_fit`): ``correspondence``: the paper's fit;
#: ``render``: render-and-compare from the automatic initialisation; ``both``: the
#: correspondence fit refined by render-and-compare.  Here, not in :mod:`ahs.fit.run`,
#: so that the command line can name them without importing the fitters.
METHODS = ("correspondence", "render", "both")
#: Jacobian forms of the render fit (:class:`ahs.fit.render.RenderConfig`).
JACOBIANS = ("auto", "explicit", "operator")
#: Likelihood kinds of the shape posterior (:class:`ahs.infer.likelihood.LikelihoodConfig`).
LIKELIHOOD_KINDS = ("points", "render")


@dataclass(frozen=True)
class FrameData:
    """One segmented depth frame.

    Attributes:
        stem: frame name (file stem of the depth PNG).
        points: (N, 3) subsampled hand points, camera frame, metres (the fit's data).
        normals: (N, 3) unit normals estimated from the depth image, facing the camera.
        all_points: (K, 3) every segmented hand point with valid depth, flying pixels
            removed (:func:`ahs.fit.data.flying_pixels`) (for E_d2m).
        mask: (H, W) bool hand mask of the frame (for E_m2d).
        depth: (H, W) float64 observed z-depth in metres, 0 = no measurement.
    """

    stem: str
    points: np.ndarray
    normals: np.ndarray
    all_points: np.ndarray
    mask: np.ndarray
    depth: np.ndarray


@dataclass(frozen=True)
class FitData:
    """What a fitter sees of a sequence.

    Attributes:
        intrinsics: the camera.
        handedness: "left" or "right".
        frames: the usable frames, in sequence order (degenerate frames are skipped).
        skipped: stems of frames left out, with the reason.
        source: the sequence folder.
    """

    intrinsics: Intrinsics
    handedness: str
    frames: tuple[FrameData, ...]
    skipped: tuple[tuple[str, str], ...] = ()
    source: str = ""

    @property
    def n_frames(self) -> int:
        return len(self.frames)

    @property
    def stems(self) -> tuple[str, ...]:
        return tuple(f.stem for f in self.frames)


@dataclass(frozen=True)
class FitParams:
    """Every unknown of a fit except the per-point correspondences.

    Attributes:
        core: (M, 3) the user's core control mesh in the rest pose, metres.
        kappa: (2 + B,) global scale, bone length scales and palm width
            (:mod:`ahs.model.kinematics`).
        theta: (F, n_pose) per-frame pose (global rigid transform in the camera frame
            and joint rotations).
        instance: (F, M, 3) per-frame instance offsets of the control mesh from the
            posed core, metres (non-skeletal deformation; zeros when unused).
    """

    core: np.ndarray
    kappa: np.ndarray
    theta: np.ndarray
    instance: np.ndarray

    @property
    def n_frames(self) -> int:
        return len(self.theta)


@dataclass(frozen=True)
class FitOutcome:
    """What a fitter returns.

    Attributes:
        method: "correspondence", "render" or "both".
        params: the fitted unknowns.
        energies: final energy per term (name -> value), in the energy's units.
        history: one dict per iteration: {"iteration", "energy", terms..., "time_s", ...}.
        timings: seconds per stage (name -> seconds).
        config: the resolved configuration (JSON-serialisable).
        extra: anything method-specific worth recording (JSON-serialisable).
    """

    method: str
    params: FitParams
    energies: dict[str, float]
    history: list[dict[str, Any]]
    timings: dict[str, float]
    config: dict[str, Any]
    extra: dict[str, Any] = field(default_factory=dict)


class Fitter(Protocol):
    """The one shape of both fitters."""

    name: str

    def fit(self, model: Any, data: FitData, init: FitParams) -> FitOutcome:
        """Refine ``init`` against ``data`` with the hand ``model``."""
        ...
