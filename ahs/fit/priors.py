"""The pose and shape priors of the energy as pure terms: ``r, J = term(unknowns, ...)``.

Taylor et al. CVPR 2014, supplement sec. 2: ``E_prior`` (a Gaussian pose prior and the
joint limits), ``E_motion`` (temporal smoothness of the poses), ``E_scale`` (the
bone-length scales' pull to the template), ``E_skeleton`` (the joints against the core
mesh) and ``E_L2`` (small instance offsets, a small core deviation).  Each term is a
function of its own unknowns only and returns its residuals, already multiplied by the
square root of its weight (the convention of :mod:`ahs.fit.energy`: ``E_t = |r_t|^2``),
and their Jacobian over those unknowns, in the order the unknowns are given: the poses
``theta`` (F, P) frame-major (column ``f * P + j``), the shape ``kappa`` (S,), a mesh
(M, 3) by its flattened coordinates ``3 m + k``, the instance meshes (F, M, 3)
frame-major.  A term of one block returns one matrix; a term of several returns a dict
block name -> matrix.  A fitter places the columns in its own layout.  The ARAP terms
are pure functions of :mod:`ahs.fit.arap`.  The weights, their units and the
measurements behind them are documented with :class:`ahs.fit.energy.EnergyConfig`.

The data terms (point to surface, normals, model to data) are pure terms of
:mod:`ahs.fit.data_terms`.  Both fitters use these terms: the correspondence fit in
:class:`ahs.fit.energy.Problem`,
the render refinement through the same problem's prior rows.  Each Jacobian is checked
against central differences in ``tests/fit/test_priors.py``.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ahs.model.pose_prior import PoseLimits, limit_residuals, prior_residuals

__all__ = ["pose_prior_term", "motion_term", "scale_term", "skeleton_term", "core_l2_term", "instance_l2_term"]


def pose_prior_term(limits: PoseLimits, theta: np.ndarray, lambda_prior: float,
                    lambda_limits: float) -> tuple[np.ndarray, sp.csr_matrix]:
    """``E_prior``: per frame, the Gaussian prior's then the limits' residuals.

    ``[sqrt(lambda_prior) prior_residuals(theta_f); sqrt(lambda_limits)
    limit_residuals(theta_f)]`` for f = 0 .. F-1 (:mod:`ahs.model.pose_prior`).

    Args:
        limits: the joint limits and prior of the hand.
        theta: (F, P) poses (radians, metres).
        lambda_prior, lambda_limits: the weights.

    Returns:
        r (R,), J csr (R, F * P).
    """
    theta = np.atleast_2d(np.asarray(theta, dtype=np.float64))
    F, P = theta.shape
    sp_p, sp_l = np.sqrt(lambda_prior), np.sqrt(lambda_limits)
    rs, rows, cols, vals, o = [], [], [], [], 0
    for f in range(F):
        for w, fn in ((sp_p, prior_residuals), (sp_l, limit_residuals)):
            r, Jp = fn(limits, theta[f])
            Jp = Jp.tocoo()
            rs.append(w * r)
            rows.append(o + Jp.row)
            cols.append(f * P + Jp.col)
            vals.append(w * Jp.data)
            o += len(r)
    r = np.concatenate(rs) if rs else np.zeros(0)
    J = sp.csr_matrix((np.concatenate(vals) if vals else np.zeros(0),
                       (np.concatenate(rows) if rows else np.zeros(0, np.int64),
                        np.concatenate(cols) if cols else np.zeros(0, np.int64))), shape=(o, F * P))
    return r, J


def motion_term(theta: np.ndarray, units: np.ndarray, gaps: np.ndarray,
                lambda_motion: float) -> tuple[np.ndarray, sp.csr_matrix]:
    """``E_motion``: ``sqrt(lambda_motion) U (theta_f - theta_{f-1}) / g_f``, f >= 1.

    Args:
        theta: (F, P) poses.
        units: (P,) residual units per pose unknown (1 for angles, the length unit for
            the global translation).
        gaps: (F - 1,) video frames between consecutive keyframes (> 0): the
            supplement's weight is per video frame, so sparse keyframes are not pinned
            together (:func:`ahs.fit.data.keyframe_gaps`); ``inf`` ties the two frames
            not at all (:func:`ahs.fit.data.motion_gaps`).
        lambda_motion: the weight.

    Returns:
        r ((F - 1) * P,), J csr ((F - 1) * P, F * P).
    """
    theta = np.atleast_2d(np.asarray(theta, dtype=np.float64))
    F, P = theta.shape
    n = max(F - 1, 0)
    gaps = np.asarray(gaps, dtype=np.float64)
    if gaps.shape != (n,) or np.any(gaps <= 0):
        raise ValueError(f"gaps must be {n} positive numbers")
    sg = np.sqrt(lambda_motion) * np.asarray(units, dtype=np.float64)[None, :] / gaps[:, None]  # (F-1, P)
    r = (sg * (theta[1:] - theta[:-1])).ravel()
    rows = np.arange(n * P)
    J = sp.csr_matrix((np.concatenate([sg.ravel(), -sg.ravel()]),
                       (np.concatenate([rows, rows]), np.concatenate([rows + P, rows]))), shape=(n * P, F * P))
    return r, J


def scale_term(kappa: np.ndarray, root: np.ndarray) -> tuple[np.ndarray, sp.csr_matrix]:
    """``E_scale``: ``W (kappa - 1)``, a Gaussian prior on the shape about the template.

    Args:
        kappa: (S,) global scale, bone-length scales and palm width.
        root: (S, S) the square root ``W`` of the prior's information matrix
            (:func:`ahs.fit.energy.scale_prior_root`).

    Returns:
        r (S,), J csr (S, S) (= W).
    """
    W = np.asarray(root, dtype=np.float64)
    return W @ (np.asarray(kappa, dtype=np.float64) - 1.0), sp.csr_matrix(W)


def skeleton_term(joints: np.ndarray, d_joints: np.ndarray, regressor: sp.spmatrix, core: np.ndarray,
                  weight: float) -> tuple[np.ndarray, dict[str, sp.spmatrix | np.ndarray]]:
    """``E_skeleton``: ``weight (J(kappa) - A V_c)``, the user's rest joints against the
    joints the sparse regressor ``A`` reads off the core (:mod:`ahs.fit.joints`).

    Args:
        joints: (J, 3) rest joints ``J(kappa)``; d_joints: (J, 3, S) their derivatives.
        regressor: ``A`` (J, M).
        core: (M, 3) core control mesh.
        weight: ``sqrt(lambda_skeleton) L`` (residual length units per metre included).

    Returns:
        r (3J,), {"kappa": (3J, S) dense, "core": csr (3J, 3M)}.
    """
    A = sp.csr_matrix(regressor)
    r = weight * (np.asarray(joints) - A @ np.asarray(core)).ravel()
    return r, {"kappa": weight * np.asarray(d_joints).reshape(len(r), -1),
               "core": -weight * sp.kron(A, sp.identity(3), format="csr")}


def core_l2_term(core: np.ndarray, reference: np.ndarray, d_reference: np.ndarray,
                 weight: float) -> tuple[np.ndarray, dict[str, sp.spmatrix | np.ndarray]]:
    """The core half of ``E_L2``: ``weight (V_c - T(kappa))``, the core's deviation from
    the template retargeted to kappa (which fixes ARAP's gauge).

    Args:
        core: (M, 3); reference: (M, 3) ``T(kappa)``; d_reference: (M, 3, S) its derivatives.
        weight: ``sqrt(lambda_core_l2) L``.

    Returns:
        r (3M,), {"core": csr (3M, 3M) = weight I, "kappa": (3M, S) dense}.
    """
    n = np.asarray(core).size
    r = weight * (np.asarray(core) - np.asarray(reference)).ravel()
    return r, {"core": weight * sp.identity(n, format="csr"),
               "kappa": -weight * np.asarray(d_reference).reshape(n, -1)}


def instance_l2_term(inst: np.ndarray, core: np.ndarray,
                     weight: float) -> tuple[np.ndarray, dict[str, sp.spmatrix]]:
    """The instance half of ``E_L2``: ``weight (V_f - V_c)`` for every frame f.

    Args:
        inst: (F, M, 3) rest-pose instance meshes; core: (M, 3).
        weight: ``sqrt(lambda_L2) L``.

    Returns:
        r (F * 3M,), {"inst": csr (F 3M, F 3M) = weight I, "core": csr (F 3M, 3M)}.
    """
    inst = np.asarray(inst, dtype=np.float64)
    F, n = inst.shape[0], np.asarray(core).size
    r = weight * (inst - np.asarray(core)[None]).ravel()
    return r, {"inst": weight * sp.identity(F * n, format="csr"),
               "core": -weight * sp.vstack([sp.identity(n, format="csr")] * F, format="csr")
               if F else sp.csr_matrix((0, n))}
