"""The low-dimensional shape space the posterior is sampled in.

Seven parameters ``z`` (:data:`NAMES`), log-factors relative to a fit:

- ``scale``: the global isotropic scale ``kappa_0``;
- ``digit1`` .. ``digit5``: the length scales ``beta_b`` of every phalanx of a digit
  (thumb first), together;
- ``palm``: the length scales of the four metacarpals, together.

They map to the fitters' own unknowns exactly: ``kappa(z) = kappa_fit * exp(G z)``
(``G`` the 0/1 group matrix), and the core mesh keeps its non-skeletal detail while
the bones stretch, ``core(z) = core_fit + T(kappa(z)) - T(kappa_fit)`` with ``T`` the
template retargeted to a kappa (:func:`ahs.model.kinematics.retarget`, the same
reference the fitters' core ARAP term uses).  Posed with the fitted poses this is the
fitted model at ``z = 0``.

Why these: bone lengths are what a tracker calibrates and what the data constrain
best (Taylor et al. 2014 report them), the groups follow the simulator's subject
model (a per-digit factor plus per-bone scatter, :mod:`ahs.model.subjects`), and
seven dimensions keep an ensemble sampler's autocorrelation time short.  Derived,
measurable quantities (digit lengths, palm length in mm, :meth:`ShapeSpace.quantities`)
are what the calibration study checks against the ground truth.

Prior: independent Gaussians on the *absolute* group log-factors (the fit's group
mean plus ``z``) from the subject distribution of :mod:`ahs.model.subjects`
(Bodyspace 2006): the hand length's sd over its mean for ``scale`` (the heavier, male
one, 10/189), ``sqrt(bone_digit_sd^2 + bone_sd^2 / 3)`` for a digit and
``bone_sd / 2`` for the palm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ahs.fit.types import FitParams
from ahs.model import kinematics as kin
from ahs.model.shape import digit_of_bone
from ahs.model.subjects import SUBJECT_DISTRIBUTION

__all__ = ["NAMES", "QUANTITY_NAMES", "ShapeSpace", "group_matrix", "prior_sd"]

NAMES = ("scale", "digit1", "digit2", "digit3", "digit4", "digit5", "palm")
QUANTITY_NAMES = ("digit1_mm", "digit2_mm", "digit3_mm", "digit4_mm", "digit5_mm", "palm_mm")


def group_matrix(bone_names: tuple[str, ...] | list[str]) -> np.ndarray:
    """(2 + B, 7) 0/1 matrix: which z moves which kappa entry (the wrist and the palm
    width: none; the palm width stays at the fit)."""
    digit = digit_of_bone(bone_names)
    B = len(bone_names)
    G = np.zeros((2 + B, len(NAMES)))
    G[0, 0] = 1.0
    for b in range(B):
        if digit[b] >= 0:
            G[1 + b, 1 + digit[b]] = 1.0
        elif b > 0:  # metacarpals; bone 0 is the wrist
            G[1 + b, 6] = 1.0
    return G


def prior_sd() -> np.ndarray:
    """(7,) prior standard deviations of the absolute group log-factors."""
    d = SUBJECT_DISTRIBUTION
    male = d["male"]["hand_length_mm"]
    sd_digit = float(np.hypot(d["bone_digit_sd"], d["bone_sd"] / np.sqrt(3.0)))
    return np.array([male[1] / male[0]] + [sd_digit] * 5 + [d["bone_sd"] / 2.0])


@dataclass(frozen=True, eq=False)
class ShapeSpace:
    """``z`` (7,) -> the fitters' shape unknowns, around a fit.

    Attributes:
        model: the HandModel.
        fit: the fitted parameters (z = 0).
        G: (2 + B, 7) group matrix.
        prior_mean: (7,) prior mean of ``z`` (``-`` the fit's group log-factors).
        prior_sd: (7,) prior standard deviations.
    """

    model: object
    fit: FitParams
    G: np.ndarray
    prior_mean: np.ndarray
    prior_sd: np.ndarray
    _T_fit: np.ndarray

    @staticmethod
    def around(model, fit: FitParams) -> "ShapeSpace":
        G = group_matrix(model.template.bone_names)
        logk = np.log(np.asarray(fit.kappa, dtype=np.float64))
        counts = np.maximum(G.sum(axis=0), 1.0)
        group_log = (G.T @ logk) / counts  # the fit's mean log-factor per group
        T_fit = kin.retarget(model.skeleton, model.template.weights, model.template.vertices, fit.kappa).points
        return ShapeSpace(model, fit, G, -group_log, prior_sd(), T_fit)

    @property
    def names(self) -> tuple[str, ...]:
        return NAMES

    @property
    def ndim(self) -> int:
        return len(NAMES)

    def kappa(self, z: np.ndarray) -> np.ndarray:
        """(2 + B,) kappa for z (7,)."""
        return np.asarray(self.fit.kappa) * np.exp(self.G @ np.asarray(z, dtype=np.float64))

    def core(self, z: np.ndarray) -> np.ndarray:
        """(M, 3) rest core mesh for z, metres."""
        k = self.kappa(z)
        T = kin.retarget(self.model.skeleton, self.model.template.weights, self.model.template.vertices, k).points
        return np.asarray(self.fit.core) + T - self._T_fit

    def posed_control(self, z: np.ndarray, f: int) -> np.ndarray:
        """(M, 3) frame f's posed control mesh (fitted pose and instance offsets)."""
        k = self.kappa(z)
        X = kin.pose_vertices(self.model.skeleton, self.model.template.weights, self.core(z),
                              self.fit.theta[f], k).points
        return X + self.fit.instance[f]

    def bone_lengths_mm(self, z: np.ndarray) -> np.ndarray:
        """(B,) bone lengths for z (7,), mm; for z (n, 7): (n, B).

        One z: the rest skeleton's joints (:func:`ahs.model.kinematics.joint_positions`).
        Many: bone b's length is the global scale times the norm of its rest vector
        (:func:`ahs.model.kinematics.bone_vectors`; the chain's rotations keep norms),
        exactly, for all bones and samples at once (tests check it against the joints).
        """
        z = np.asarray(z, dtype=np.float64)
        if z.ndim == 2:
            K = np.asarray(self.fit.kappa)[None, :] * np.exp(z @ self.G.T)  # (n, 2 + B)
            return 1e3 * K[:, :1] * np.linalg.norm(kin.bone_vectors(self.model.skeleton, K), axis=2)
        h, t = kin.joint_positions(self.model.skeleton, kin.identity_pose(self.model.n_bones), self.kappa(z))
        return 1e3 * np.linalg.norm(t.points - h.points, axis=1)

    def quantities(self, z: np.ndarray) -> np.ndarray:
        """(6,) derived quantities (mm): each digit's length (sum of its phalanges'), and
        the mean metacarpal length.  ``z`` may also be (n, 7): then (n, 6)."""
        return quantities_from_lengths(self.bone_lengths_mm(z), self.model.template.bone_names)

    def log_prior(self, Z: np.ndarray) -> np.ndarray:
        """(n,) log prior density (up to a constant) of Z (n, 7)."""
        x = (np.atleast_2d(Z) - self.prior_mean) / self.prior_sd
        return -0.5 * np.sum(x * x, axis=1)


def quantities_from_lengths(lengths_mm: np.ndarray, bone_names: tuple[str, ...] | list[str]) -> np.ndarray:
    """Digit lengths and mean metacarpal length (mm) from bone lengths (mm): (B,) -> (6,),
    or (n, B) -> (n, 6)."""
    digit = digit_of_bone(bone_names)
    L = np.asarray(lengths_mm, dtype=np.float64)
    d = [L[..., digit == k].sum(axis=-1) for k in range(5)]
    meta = np.array([b for b in range(1, L.shape[-1]) if digit[b] < 0])
    return np.stack(d + [L[..., meta].mean(axis=-1)], axis=-1)
