"""The render-and-compare energy: the hand rendered into depth against the observed depth.

Pipeline of one evaluation, per frame f (all Jacobians exact, checked against finite
differences in ``tests/fit/test_render_energy.py``)::

    (V_c, kappa, theta_f) --LBS--> X_f (M, 3) --W--> q_f (T, 3) limit-surface samples
        --Mitsuba/Embree ray cast + Dr.Jit re-intersection--> z(pixel), d z / d q
        --> residuals against the observed depth D_f

``W`` is the sparse tessellation of the Loop limit surface
(:func:`ahs.model.loop.tessellate`: box splines on regular patches, the quartic
Bezier approximation on irregular ones), so the rendered surface is the model's
limit surface sampled at ``level`` points per patch edge.

Terms
-----
Pixels are those of the (strided) image; ``H`` is the observed hand mask (segmented,
valid depth, flying pixels removed), ``R`` the pixels whose ray hits the model.

depth       ``R & H``: ``e = L c (z_model - z_observed)`` (cm), c = ``|n . d|`` the
            cosine between the observed surface normal and the ray: the depth
            difference turned into a distance along the normal (point-to-plane), which
            is what E_d2m measures, and which keeps grazing pixels (the noisiest, and
            the ones whose depth jumps most for a small motion) from dominating.  Robust kernel ``rho``
            (Cauchy, width ``sigma_depth``, the supplement's sigma_x by default),
            *truncated*: ``rho(min(e^2, tau^2))``.  Past ``tau`` a pixel costs a
            constant and pulls nothing (the two surfaces are not the same surface
            there: a finger in front of the palm in one image and not the other).
points      ``H & ~R`` (the rendering misses observed hand): the observed 3D point
            against its closest point on the posed tessellated surface (3 residuals,
            cm, the same robust kernel, not truncated: a missed finger must pull).
silhouette  ``R & ~H`` where the observed pixel is background (no depth, or farther
            than ``z_model + tau``) and more than ``silhouette_band`` pixels from the
            observed hand (0 by default: see the config): the model point seen there, projected, against
            the nearest observed hand pixel (a distance transform of the observed
            silhouette at full resolution; 2 residuals in units of ``sigma_px``).
            Pixels where the sensor sees something near the model's depth that is
            not labelled hand (the forearm past the segmentation cut) pull nothing.

The terms' arithmetic (residuals and their derivatives with respect to the surface
point seen at each pixel) is in :mod:`ahs.fit.render_terms`; this module renders,
assigns pixels to terms and chains the derivatives to the unknowns.

Why not plain AD, or Mitsuba's projective integrators: the gradient of ray-cast depth
through the triangle hit has no visibility term, so it cannot move a silhouette
(FACTS.md; on a whole-image loss it even had the wrong sign).  Mitsuba's
``direct_projective``/``prb_projective`` integrators add exact boundary terms, but
for radiance only: they have no depth output, and a depth AOV through them is plain
AD again.  The points and silhouette terms above are the 3D and 2D halves of the
silhouette's pull (as in Tkach et al. 2016's data-to-model / model-to-data terms);
they are smooth in the unknowns for fixed assignments, so Gauss-Newton applies.

Data weight (a temperature)
---------------------------
Neighbouring depth pixels are strongly correlated (the sensor's lateral noise, the
smooth surface), so treating thousands of pixels as independent would make the
data overwhelm every prior and report far too much confidence.  Each frame's data
terms are weighted by ``points_equivalent / n_observed`` (``n_observed``: observed
hand pixels at the render stride): a frame counts as much as ``points_equivalent``
independent points whatever the resolution (800: the correspondence fit's points per
frame when this was tuned; it fits 500 by default now, as every study did, and the
studies measured the refinement with 800 here), so the priors keep their supplement
weights.

Priors are the correspondence fitter's (:meth:`ahs.fit.energy.Problem.priors_only`, the
pure terms of :mod:`ahs.fit.priors` and :mod:`ahs.fit.arap`): core ARAP against the retargeted template, skeleton, core L2, pose prior and
joint limits, motion (keyframe-gap aware) and scale.  Per-frame instance meshes are
held at the fitted rest-pose offsets ``V_f - V_c`` (posed, they follow the bones).

Jacobian assembly (why it is fast)
----------------------------------
LBS is linear in the rest mesh: ``X_j = sum_b w_jb M_b(theta, kappa) [v_j; 1]``, so a
surface sample is ``q_t = sum_b M_b A_tb`` with ``A_tb = sum_j W_tj w_jb [v_j; 1]``
(T, B, 4), computed once per rest mesh.  A residual row with derivatives ``g_k`` with
respect to its triangle's vertices ``q_{t_k}`` then has
``d r / d theta = sum_b <sum_k g_k (x) A_{t_k b}, d M_b / d theta>``: one gather and
one small GEMM per frame instead of the (T, 3, n_pose) tessellation Jacobian.  A row
holds its own triangle's support (:class:`Supports`, ragged: 13 control vertices on
average at level 3, the widest 24), the GEMM runs in single precision (the depth
derivatives from Dr.Jit are single precision already), and the exact zeros of the pose
and shape columns (joints that are not ancestors of the row's bones: half the entries)
are dropped before ``J^T J``, which that halves.  Profile at stride 2 (1991 rows, one
frame): 6.2 ms with padded supports, three double GEMMs and the zeros kept; 2.8 ms now.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy import ndimage
from scipy.sparse.linalg import LinearOperator

from ahs.fit import energy as en
from ahs.fit.render_terms import depth_term, points_term, silhouette_term
from ahs.fit.data import flying_pixels
from ahs.fit.types import FitData, FitParams
from ahs.model import kinematics as kin
from ahs.model import nearest
from ahs.imaging.camera import Intrinsics, project, ray_directions

__all__ = ["RenderEnergyConfig", "FrameTarget", "frame_targets", "hand_pixels", "observed_hand", "RenderProblem", "RENDER_TERMS",
           "padded_rows", "triangle_supports", "Supports"]

#: The render-and-compare data terms, in row order (priors follow, as in :data:`ahs.fit.energy.TERMS`).
RENDER_TERMS = ("depth", "points", "silhouette")
_PRIOR_TERMS = ("core", "skeleton", "l2", "prior", "motion", "scale")
#: Rows of a frame used for its preconditioner block (rescaled to all rows).
GRAM_ROWS = 100


@dataclass(frozen=True)
class RenderEnergyConfig:
    """Weights and widths of the render-and-compare energy.

    Attributes:
        stride: render every ``stride``-th pixel (rows and columns); 2 gives 320x240
            rays for a 640x480 sensor.  2, not 4: at the studies' 0.7 m a hand covers
            2300-6000 pixels of a 640x480 or 512x424 frame, so stride 4 left 150-375
            on it, and a finger 2-3 pixels wide.  Measured on the training subjects
            (100-105, 15 frames, 500 points, ``both``, the refinement started from the
            same correspondence fits), stride 4 -> 2: reference simulator rest model
            0.692 -> 0.656 mm, bone MAE 1.566 -> 1.580 mm, posed surfaces 1.415 ->
            1.251 mm (better on all 6), render stage 7.6 -> 8.5 s; template simulator
            rest 0.378 -> 0.373 mm, bone MAE 0.754 -> 0.665 mm, posed 0.773 -> 0.612
            mm, 5.2 -> 9.4 s.  Stride 3 (coarse to fine from 4): reference rest 0.655,
            bone 1.511, posed 1.348 mm; stride 2 coarse to fine from 4: 0.655 / 1.522 /
            1.246 mm in 19.1 s.  A frame-iteration at stride 2 costs about 1.4 BVH
            builds of the mesh against 0.95 at stride 4 (``ahs bench render``): the
            rows, their Jacobian and the closest points grow with the pixels.
        level: limit-surface samples per patch edge of the rendered tessellation
            (3: 13,896 triangles, the level the fit's surfaces are written at).
        sigma_depth: robust kernel width of the depth and points terms, cm.  0.1 cm is
            twice the simulated SR300's axial noise at 0.5 m (0.5 mm, :mod:`ahs.imaging.noise`);
            the supplement's sigma_x = 0.3 cm is the width of correspondence residuals,
            which also carry correspondence and model error.  Measured on simulated
            subjects 5 and 8 (correspondence fit refined): 0.3 cm left the
            fitted-to-true surface error at 1.03 mm (subject 5) and raised E_d2m;
            0.15 cm gave 0.80 / 0.92 mm but raised subject 8's E_d2m by 0.006 mm;
            0.1 cm gave 0.78 / 0.97 mm and lowered E_d2m on both.
        kernel: "cauchy", "geman_mcclure" or "l2".
        truncation: depth residuals beyond this (cm) cost a constant, pull nothing.
        sigma_px: width of the silhouette term, pixels (full resolution).
        silhouette_band: dead zone of the silhouette term, pixels (full resolution):
            model pixels this close to the observed hand pull nothing.  0: none.  A
            dead zone on this side only, while every observed pixel the model misses
            pulls (the points term), lets the model grow into it for free, and it did:
            with 2 px the refinement grew the correspondence fit's hand by 1-3 % on
            every template-simulator subject (similarity scale of the rest surface
            against the truth), and the rest model overshot the truth's size.
            Measured on the training subjects (100-105, 15 frames, 500 points, the
            refinement started from the same correspondence fits), 2 / 1 / 0 px:
            reference simulator rest model 0.731 / 0.719 / 0.676 mm, bone MAE 1.58 /
            1.51 / 1.53 mm (signed +0.69 / +0.65 / +0.55), posed surfaces 1.47 / 1.46
            / 1.38 mm, median model pixels outside the observed hand 8.4 / 7.7 / 6.6 %;
            template simulator rest 0.390 / 0.400 / 0.374 mm (4 / 3 / 3 of 6 below the
            best-scaled template), bone 0.62 / 0.66 / 0.72 mm, posed 0.83 / 0.82 /
            0.79 mm.
        rebuild_px: rebuild a frame's BVH only when a surface vertex moved by more than
            this many (strided) pixels in the image since the last rebuild; otherwise
            the rays keep the triangles they hit and the intersection is recomputed
            exactly on the moved triangles (the depth is exact, only which triangle a
            ray hits is up to rebuild_px old).  0 rebuilds at every evaluation.
            Measured on the training subjects (100-105, 15 frames, stride 2, from the
            same correspondence fits), 0.25 / 0.5 / 1.0 px: reference simulator rest
            model 0.657 / 0.656 / 0.663 mm, bone MAE 1.588 / 1.542 / 1.582 mm, posed
            surfaces 1.258 / 1.251 / 1.266 mm, renders that rebuilt the BVH 60 / 47 /
            29 %, frame-iteration 8.6 / 7.7 / 6.4 ms; template simulator (0.25 / 0.5)
            rest 0.372 / 0.370 mm, bones 0.666 / 0.661 mm, posed 0.611 / 0.614 mm,
            rebuilds 42 / 24 %, frame-iteration 7.4 / 6.2 ms.  Kept at 0.25 all the same:
            on ``ahs bench fit``'s close hand (rendered at stride 3) 0.5 stopped the
            refinement after 5 iterations (four rejections in a row: the kept BVH's
            silhouette is up to 1.5 full-resolution pixels old, and the energy that
            decides a step with it) and left bones 0.96 against 0.86 mm, posed surfaces
            0.87 against 0.80 mm.
        min_cosine: floor of the incidence cosine that turns a depth difference into a
            distance along the observed normal (see the depth term).
        max_data_angle_deg: observed hand pixels whose surface normal (from the
            observed depth) is more than this from the ray are left out of the depth
            and points terms (they still count as hand for the silhouette term); 90
            keeps every one.  See :class:`ahs.fit.run.DataConfig` ``max_normal_angle_deg``
            for why grazing depth is left out.
        lambda_depth, lambda_points, lambda_silhouette: term weights.
        points_equivalent: each frame's data counts as this many independent points
            (see the module docstring); 0 disables the normalisation (weight 1 per pixel).
        priors: the weights of the priors both fitters share
            (:class:`ahs.fit.energy.EnergyConfig`, TOML ``[render.energy.priors]``; its
            data, normal and silhouette weights are not used here).
    """

    stride: int = 2
    level: int = 3
    sigma_depth: float = 0.1
    kernel: str = "cauchy"
    truncation: float = 2.0
    sigma_px: float = 2.0
    silhouette_band: float = 0.0
    rebuild_px: float = 0.25
    cull_back_faces: bool = True
    min_cosine: float = 0.3
    max_data_angle_deg: float = 90.0
    lambda_depth: float = 1.0
    lambda_points: float = 1.0
    lambda_silhouette: float = 1.0
    points_equivalent: float = 800.0
    priors: en.EnergyConfig = field(default_factory=en.EnergyConfig)

    def __post_init__(self) -> None:
        if not 1 <= self.stride <= 64:
            raise ValueError(f"stride must be 1..64, got {self.stride}")
        if not 1 <= self.level <= 8:
            raise ValueError(f"level must be 1..8, got {self.level}")
        if self.kernel not in ("cauchy", "geman_mcclure", "l2"):
            raise ValueError(f"kernel must be 'cauchy', 'geman_mcclure' or 'l2', got {self.kernel!r}")
        if not 0 < self.min_cosine <= 1:
            raise ValueError(f"min_cosine must be in (0, 1], got {self.min_cosine}")
        if not 10.0 <= self.max_data_angle_deg <= 90.0:
            raise ValueError(f"max_data_angle_deg must be between 10 and 90, got {self.max_data_angle_deg}")
        if not self.rebuild_px >= 0:
            raise ValueError(f"rebuild_px must be >= 0, got {self.rebuild_px}")
        for name in ("sigma_depth", "truncation", "sigma_px"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("lambda_depth", "lambda_points", "lambda_silhouette", "points_equivalent"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class FrameTarget:
    """The observed side of one frame at the render stride (fixed during a fit).

    Attributes:
        depth: (H', W') observed z-depth, metres, 0 = none.
        hand: (H', W') bool observed hand pixels (valid depth, no flying pixels).
        points: (H', W', 3) back-projected observed points, metres.
        nearest: (H', W', 2) full-resolution pixel coordinates (u, v) of the nearest
            observed hand pixel (distance transform of the full-resolution mask).
        weight: the frame's data weight (``points_equivalent / n_observed``).
        cosine: (H', W') ``|n . d|`` of the observed surface normal n (from the depth,
            smoothed) and the unit ray d, clipped to [``min_cosine``, 1]; 1 off the hand.
        data: (H', W') bool, the hand pixels of the depth and points terms: ``hand``
            less those steeper than ``max_data_angle_deg``.
    """

    depth: np.ndarray
    hand: np.ndarray
    points: np.ndarray
    nearest: np.ndarray
    weight: float
    cosine: np.ndarray
    data: np.ndarray


def observed_hand(frame: Any) -> np.ndarray:
    """(H, W) bool full-resolution hand pixels of a frame that the data terms use: its
    mask, with valid depth, flying pixels removed."""
    z = np.asarray(frame.depth, dtype=np.float64)
    full = np.asarray(frame.mask, dtype=bool) & (z > 0)
    return full & ~flying_pixels(z, full)


def hand_pixels(data: FitData, stride: int) -> list[int]:
    """Per frame, the observed hand pixels at ``stride`` (the rows of its data terms
    before the steepness cut; as :func:`frame_targets` counts them)."""
    return [int(observed_hand(fr)[::stride, ::stride].sum()) for fr in data.frames]


def frame_targets(data: FitData, cfg: RenderEnergyConfig) -> list[FrameTarget]:
    """Observed depth, hand mask, points and silhouette distance maps of every frame."""
    intr, k = data.intrinsics, cfg.stride
    rays = ray_directions(intr, k)
    steep = float(np.cos(np.radians(cfg.max_data_angle_deg)))
    out = []
    for fr in data.frames:
        z = np.asarray(fr.depth, dtype=np.float64)
        full = observed_hand(fr)
        zs = z[::k, ::k]
        hand = full[::k, ::k]
        cos = _cosines(z, full, intr, k)
        use = hand & (cos >= steep) if cfg.max_data_angle_deg < 90.0 else hand  # NaN: not kept
        n_obs = int(use.sum())
        if full.any():
            _, ind = ndimage.distance_transform_edt(~full, return_indices=True)
            near = np.stack([ind[1][::k, ::k], ind[0][::k, ::k]], axis=-1).astype(np.float64)
        else:
            near = np.zeros(zs.shape + (2,))
        if cfg.points_equivalent > 0:
            w = cfg.points_equivalent / max(n_obs, 1)
        else:
            w = 1.0
        # Contiguous, so that every evaluation's flat views (ravel, reshape) are views,
        # not copies of the strided slices (0.4 ms a frame evaluation at stride 2).
        c = np.ascontiguousarray
        out.append(FrameTarget(c(zs), c(hand), c(rays * zs[..., None]), c(near), float(w),
                               c(np.where(np.isnan(cos), 1.0, np.clip(cos, cfg.min_cosine, 1.0))), c(use)))
    return out


def _cosines(z: np.ndarray, hand: np.ndarray, intr: Intrinsics, k: int) -> np.ndarray:
    """``|n . d|`` per strided pixel from the observed depth (Gaussian-smoothed inside the
    hand, sigma 1.5 px, so that sensor noise does not tilt the normals); 1 off the hand,
    NaN on the hand where no normal is defined (a discontinuity within the hand)."""
    from ahs.imaging.camera import normals_from_depth

    import dataclasses

    if not hand.any():
        return np.ones(z[::k, ::k].shape)
    # Only the hand's box, with a margin past the filter's reach (truncate 4 sigma =
    # 6 px) and the normals' neighbours: outside it both filtered images are 0 and the
    # cosine is 1, and inside every value is the full image's, bit for bit (the shifted
    # principal point is exact: an integer off a double).  The whole image was 1.3 of
    # the 2.0 s a 15-frame 640x480 sequence spent here.
    rows, cols = np.nonzero(hand)
    m_px = 8
    r0, r1 = max(int(rows.min()) - m_px, 0), min(int(rows.max()) + m_px + 1, z.shape[0])
    c0, c1 = max(int(cols.min()) - m_px, 0), min(int(cols.max()) + m_px + 1, z.shape[1])
    hb, zb = hand[r0:r1, c0:c1], z[r0:r1, c0:c1]
    ib = dataclasses.replace(intr, width=c1 - c0, height=r1 - r0, cx=intr.cx - c0, cy=intr.cy - r0)
    m = hb.astype(np.float64)
    zs = ndimage.gaussian_filter(np.where(hb, zb, 0.0), 1.5)
    ws = ndimage.gaussian_filter(m, 1.5)
    zsm = np.where(hb & (ws > 1e-6), zs / np.maximum(ws, 1e-6), 0.0)
    n, valid = normals_from_depth(zsm, ib, 1)
    d = ray_directions(ib, 1)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    cb = np.abs(np.einsum("hwc,hwc->hw", np.nan_to_num(n), d))
    cos = np.ones(z.shape)
    cos[r0:r1, c0:c1] = np.where(valid, cb, np.where(hb, np.nan, 1.0))
    return cos[::k, ::k]


def padded_rows(W: sp.spmatrix) -> tuple[np.ndarray, np.ndarray]:
    """A sparse matrix's rows as fixed-width (cols, vals), padded with (0, 0.0)."""
    W = sp.csr_matrix(W)
    nnz = np.diff(W.indptr)
    K = int(nnz.max(initial=1))
    cols = np.zeros((W.shape[0], K), dtype=np.int64)
    vals = np.zeros((W.shape[0], K))
    r = np.repeat(np.arange(W.shape[0]), nnz)
    s = np.arange(W.nnz) - np.repeat(W.indptr[:-1], nnz)
    cols[r, s] = W.indices
    vals[r, s] = W.data
    return cols, vals


@dataclass
class _Rows:
    """Residual rows of one frame.  Every row depends on the model through one surface
    point ``h = sum_k b_k q_{t_k}`` (the hit, closest or silhouette point of a triangle
    t with barycentrics b held fixed), so its derivative is rank one:
    ``d r / d q_{t_k} = b_k c`` with ``c = d r / d h`` (3,)."""

    r: list = field(default_factory=list)  # (n,) residuals
    tri: list = field(default_factory=list)  # (n,) tessellation triangle
    bary: list = field(default_factory=list)  # (n, 3)
    c: list = field(default_factory=list)  # (n, 3) d r / d h

    def add(self, r, tri, bary, c) -> None:
        self.r.append(np.asarray(r, float))
        self.tri.append(np.asarray(tri, np.int64))
        self.bary.append(np.asarray(bary, float))
        self.c.append(np.asarray(c, float))

    def stack(self):
        if not self.r:
            return np.zeros(0), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3))
        return tuple(np.concatenate(x) for x in (self.r, self.tri, self.bary, self.c))


def triangle_supports(W: sp.spmatrix, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per tessellation triangle, the control vertices its three corners depend on.

    Returns:
        cols (T, K) int64 control-vertex ids (padded with repeats of the first, weight
        0) and weights (T, 3, K) with ``q_{t_k} = sum_s weights[t, k, s] X[cols[t, s]]``.
    """
    Wc, Wv = padded_rows(W)
    tri = np.asarray(triangles, dtype=np.int64)
    c3 = Wc[tri].reshape(len(tri), -1)  # (T, 3K) with repeats
    v3 = Wv[tri]  # (T, 3, K)
    c3 = np.where(v3.reshape(len(tri), -1) != 0, c3, -1)
    srt = np.sort(c3, axis=1)
    uniq = np.concatenate([np.ones((len(tri), 1), bool), srt[:, 1:] != srt[:, :-1]], axis=1) & (srt >= 0)
    # Each triangle's sorted unique ids, left-aligned (a stable argsort of ~uniq moves
    # the unique entries first, in order) and padded with the first; each corner's
    # weights are then added at the slot of their id (vectorised: a loop over the
    # triangles was 0.8 s of a fit's set-up at level 4).
    T = len(tri)
    nu = uniq.sum(axis=1)
    K = int(nu.max(initial=1))
    order = np.argsort(~uniq, axis=1, kind="stable")[:, :K]
    cols = np.take_along_axis(srt, order, axis=1)
    valid = np.arange(K)[None, :] < nu[:, None]
    cols = np.where(valid, cols, cols[:, :1])
    wts = np.zeros((T, 3, K))
    c3 = c3.reshape(T, 3, -1)
    live = c3 >= 0
    t_i, k_i, _ = np.nonzero(live)
    ids = c3[live]
    # The slot of each id in its triangle's sorted cols: one searchsorted over all
    # triangles, each triangle's row offset by ``t * stride`` (padding sorts last).
    stride = int(srt.max(initial=0)) + 2
    flat = (np.arange(T)[:, None] * stride + np.where(valid, cols, stride - 1)).ravel()
    pos = np.searchsorted(flat, t_i * stride + ids) - t_i * K
    np.add.at(wts, (t_i, k_i, pos), v3[live])
    return cols, wts


@dataclass(frozen=True)
class FrameLinearisation:
    """One frame's factored Jacobian (see :meth:`RenderProblem.frame_linearisation`)."""

    S: sp.csr_matrix  # (rows, 3 T_u)
    Wu: sp.csr_matrix  # (T_u, M) tessellation rows of the touched vertices
    weights: np.ndarray  # (M, B) skinning weights
    Vh: np.ndarray  # (M, 4) homogeneous rest vertices of the frame's instance mesh
    dM: np.ndarray | None  # (B, P', 12) d M_b / d(theta_f, kappa)
    pk_cols: np.ndarray  # (P',) global columns of dM
    R: np.ndarray | None  # (M, 3, 3) linear part of each vertex's skinning (core columns)
    core_offset: int
    gram: np.ndarray | None = None  # (P', P') J_f^T J_f on pk_cols (from a row subsample)
    diag: np.ndarray | None = None  # (n,) diag(J_f^T J_f) (from the same subsample)

    @property
    def n_rows(self) -> int:
        return self.S.shape[0]

    def matvec(self, x: np.ndarray) -> np.ndarray:
        M_ = self.weights.shape[0]
        dX = np.zeros((M_, 3))
        if self.dM is not None:
            dMx = np.einsum("bpk,p->bk", self.dM, x[self.pk_cols])  # (B, 12)
            A = (self.weights @ dMx).reshape(M_, 3, 4)
            dX += np.einsum("mij,mj->mi", A, self.Vh)
        if self.R is not None:
            o = self.core_offset
            dX += np.einsum("mij,mj->mi", self.R, x[o:o + 3 * M_].reshape(M_, 3))
        return self.S @ (self.Wu @ dX).ravel()

    def rmatvec_into(self, y: np.ndarray, out: np.ndarray) -> None:
        """out += J_f^T y."""
        gX = self.Wu.T @ (self.S.T @ y).reshape(-1, 3)  # (M, 3)
        if self.dM is not None:
            gM = self.weights.T @ (gX[:, :, None] * self.Vh[:, None, :]).reshape(len(gX), 12)  # (B, 12)
            out[self.pk_cols] += np.einsum("bpk,bk->p", self.dM, gM)
        if self.R is not None:
            o = self.core_offset
            out[o:o + gX.size] += np.einsum("mij,mi->mj", self.R, gX).ravel()


class JacobianOperator(LinearOperator):
    """The stacked Jacobian of all frames' render rows and the priors, matrix-free."""

    def __init__(self, frames: list[FrameLinearisation], prior: sp.csr_matrix, n: int,
                 layout: Any = None):
        self.frames = frames
        self.prior = prior
        self.layout = layout
        self.row_counts = [fl.n_rows for fl in frames] + [prior.shape[0]]
        self.offsets = np.concatenate([[0], np.cumsum(self.row_counts)])
        super().__init__(dtype=np.float64, shape=(int(self.offsets[-1]), n))

    def _matvec(self, x):
        x = np.asarray(x, dtype=np.float64).ravel()
        parts = [fl.matvec(x) for fl in self.frames]
        parts.append(self.prior @ x)
        return np.concatenate(parts)

    def _rmatvec(self, y):
        y = np.asarray(y, dtype=np.float64).ravel()
        out = np.asarray(self.prior.T @ y[self.offsets[-2]:], dtype=np.float64).copy()
        for fl, a, b in zip(self.frames, self.offsets[:-2], self.offsets[1:-1]):
            if b > a:
                fl.rmatvec_into(y[a:b], out)
        return out

    def diagonal_estimate(self) -> np.ndarray:
        """diag(J^T J): exact for the priors, from each frame's row subsample (exact
        when it has at most :data:`GRAM_ROWS` rows)."""
        d = np.asarray(self.prior.multiply(self.prior).sum(axis=0)).ravel()
        for fl in self.frames:
            if fl.n_rows and fl.diag is not None:
                d += fl.diag
        return d

    def preconditioner(self, mu: float, D: np.ndarray) -> LinearOperator:
        """Block-Jacobi approximation of ``(J^T J + mu diag(D))^-1``.

        Blocks: the core (the priors' sparse core-core block, whose ARAP part makes it
        stiff, plus the frames' diagonal, factorised with SuperLU), kappa, and each
        frame's pose (the frames' Gram blocks plus the priors'); coupling between
        blocks is left to CG.
        """
        import scipy.sparse.linalg as spla

        lay = self.layout
        n = self.shape[1]
        JtJp = (self.prior.T @ self.prior).tocsr()
        dfr = self.diagonal_estimate() - np.asarray(self.prior.multiply(self.prior).sum(axis=0)).ravel()
        solves = []
        covered = np.zeros(n, bool)
        if "core" in lay.offsets:
            c = np.arange(lay.offsets["core"], lay.offsets["core"] + lay.sizes["core"])
            A = JtJp[c][:, c] + sp.diags(dfr[c] + mu * D[c])
            lu = spla.splu(A.tocsc())
            solves.append((c, lu.solve))
            covered[c] = True
        dense = []
        if "kappa" in lay.offsets:
            dense.append(("kappa", np.arange(lay.offsets["kappa"], lay.offsets["kappa"] + lay.sizes["kappa"])))
        if "theta" in lay.offsets:
            P = lay.per_frame["theta"]
            for f in range(len(self.frames)):
                o = lay.offsets["theta"] + f * P
                dense.append(("theta", np.arange(o, o + P)))
        for _, cols in dense:
            A = JtJp[cols][:, cols].toarray()
            for fl in self.frames:
                if fl.gram is None:
                    continue
                pos = {int(v): i for i, v in enumerate(fl.pk_cols)}
                loc = [pos.get(int(v), -1) for v in cols]
                if min(loc) < 0:
                    continue
                A += fl.gram[np.ix_(loc, loc)]
            A[np.diag_indices_from(A)] += mu * D[cols]
            try:
                cf = np.linalg.cholesky(A)
                solves.append((cols, functools.partial(_chol_solve, cf)))
            except np.linalg.LinAlgError:
                dd = np.maximum(np.diag(A), 1e-300)
                solves.append((cols, lambda v, dd=dd: v / dd))
            covered[cols] = True
        rest = np.flatnonzero(~covered)
        drest = np.maximum(D[rest] * (1 + mu), 1e-300)

        def apply(v):
            out = np.empty_like(v)
            for cols, fn in solves:
                out[cols] = fn(v[cols])
            out[rest] = v[rest] / drest
            return out

        return LinearOperator((n, n), matvec=apply, dtype=np.float64)


class RenderProblem:
    """Render-and-compare residuals and their Jacobian over (core, kappa, theta).

    The same ``evaluate(state, jacobian) / retract(state, delta)`` interface as
    :class:`ahs.fit.energy.Problem`, so :func:`ahs.fit.lm.minimise` runs it (a :class:`ahs.fit.lm.LeastSquaresProblem`).

    Args:
        model: a HandModel.
        data: the frames.
        init: the starting parameters; their rest-pose instance offsets ``V_f - V_c``
            are held fixed.
        cfg: the energy.
        active: unknown blocks, a subset of ("core", "kappa", "theta").
        frame_gaps: video frames between consecutive keyframes (motion term).
    """

    def __init__(self, model: Any, data: FitData, init: FitParams, cfg: RenderEnergyConfig,
                 active: tuple[str, ...] = ("core", "kappa", "theta"),
                 frame_gaps: np.ndarray | None = None):
        from ahs.fit.correspondence import state_from_params

        bad = set(active) - {"core", "kappa", "theta"}
        if bad:
            raise ValueError(f"render refinement unknowns are core, kappa, theta; got {sorted(bad)}")
        self.model, self.cfg, self.data = model, cfg, data
        self.intr: Intrinsics = data.intrinsics
        self.F = data.n_frames
        self.L = cfg.priors.length_unit
        self.prior = en.Problem.priors_only(model, self.F, cfg.priors, active, frame_gaps)
        self.layout = self.prior.layout
        self.tess = model.tessellation(cfg.level)
        self.W = sp.csr_matrix(self.tess.W)
        self.sup = _supports(model.handedness, cfg.level, self.W, self.tess.triangles,
                             getattr(model, "surface_kind", "loop"))
        self.vert_tris = nearest.vertex_triangles(self.tess.triangles, self.W.shape[0])
        st = state_from_params(init, np.zeros(0, np.int64), np.zeros((0, 2)), True, model)
        self.rest_delta = st.inst - st.core[None]  # (F, M, 3), held fixed
        self.targets = frame_targets(data, cfg)
        # One renderer (scene, BVH) per frame, so that a frame whose mesh barely moved
        # keeps its BVH (see render_frame).
        self._renderers: list[Any] = [None] * self.F
        self._rebuilt_uv: list[np.ndarray | None] = [None] * self.F
        self.counters = {"renders": 0, "rebuilds": 0, "frame_evaluations": 0, "frame_s": 0.0}
        self.weights = np.asarray(model.template.weights, dtype=np.float64)  # (M, B)
        self.B = self.weights.shape[1]
        self._cache: dict[int, tuple[bytes, Any]] = {}
        self._rows_cache: dict[int, tuple[bytes, Any]] = {}
        self._obs_index: dict[int, np.ndarray] = {}
        self._skin_cache: dict[int, tuple[Any, Any]] = {}
        self._rest_cache: tuple[bytes, Any] | None = None

    # -- state ------------------------------------------------------------------------
    def initial_state(self, init: FitParams) -> en.State:
        return en.State(np.array(init.core, float), np.array(init.kappa, float), np.array(init.theta, float),
                        None, np.zeros(0, np.int64), np.zeros((0, 2)))

    def params(self, state: en.State) -> FitParams:
        """:class:`FitParams` of a state (instance offsets re-expressed in posed space)."""
        from ahs.fit.correspondence import params_from_state

        inst = state.core[None] + self.rest_delta
        return params_from_state(state.replace(inst=inst), self.model)

    def retract(self, state: en.State, delta: np.ndarray) -> en.State:
        return self.prior.retract(state, delta)

    def renderer(self, f: int) -> Any:
        """Frame f's :class:`~ahs.imaging.render.DepthRenderer` (created on first use)."""
        from ahs.imaging.render import DepthRenderer

        if self._renderers[f] is None:
            self._renderers[f] = DepthRenderer(self.intr, self.cfg.stride)
        return self._renderers[f]

    # -- geometry ---------------------------------------------------------------------
    def skinning(self, state: en.State, f: int):
        """``(M_b, dM/dtheta, dM/dkappa)`` of frame f (cached; the rest chain per kappa)."""
        key = (state.theta[f].tobytes(), state.kappa.tobytes())
        hit = self._skin_cache.get(f)
        if hit is not None and hit[0] == key:
            return hit[1]
        kb = state.kappa.tobytes()
        if self._rest_cache is None or self._rest_cache[0] != kb:
            self._rest_cache = (kb, kin.rest_chain(self.model.skeleton, state.kappa, True))
        out = kin.skinning_transforms(self.model.skeleton, state.theta[f], state.kappa, True,
                                      rest=self._rest_cache[1])
        self._skin_cache[f] = (key, out)
        return out

    def _blend(self, M: np.ndarray) -> np.ndarray:
        """(M, 3, 4) per-vertex LBS transforms ``sum_b w_jb M_b`` from (B, 3, 4) bone ones;
        the linear part ``[:, :, :3]`` is each vertex's d X_j / d v_j."""
        return (self.weights @ M.reshape(self.B, 12)).reshape(-1, 3, 4)

    def frame_mesh(self, state: en.State, f: int) -> tuple[np.ndarray, np.ndarray]:
        """Posed tessellation vertices q_f (T, 3) and the rest mesh V_f (M, 3) of frame f."""
        Vf = state.core + self.rest_delta[f]
        M = self.skinning(state, f)[0]
        A = self._blend(M)
        X = np.einsum("mij,mj->mi", A[:, :, :3], Vf) + A[:, :, 3]
        return np.asarray(self.W @ X), Vf

    @staticmethod
    def _key(state: en.State, f: int) -> bytes:
        return np.concatenate([state.core.ravel(), state.kappa, state.theta[f]]).tobytes()

    def render_frame(self, state: en.State, f: int):
        """Rebuild the BVH for frame f and cast the rays (cached per frame and state)."""
        key = self._key(state, f)
        hit = self._cache.get(f)
        if hit is not None and hit[0] == key:
            return hit[1]
        q, Vf = self.frame_mesh(state, f)
        r = self.renderer(f)
        uv = project(q, self.intr, min_z=1e-6) / self.cfg.stride
        self.counters["renders"] += 1
        if "hand" not in r.names:
            r.add_mesh("hand", q, self.tess.triangles, cull_back_faces=self.cfg.cull_back_faces)
            self._rebuilt_uv[f] = uv
            self.counters["rebuilds"] += 1
        else:
            last = self._rebuilt_uv[f]
            moved = np.inf if last is None else float(np.max(np.abs(uv - last)))
            rebuild = not moved <= self.cfg.rebuild_px
            r.set_vertices("hand", q, rebuild=rebuild)
            if rebuild:
                self._rebuilt_uv[f] = uv
                self.counters["rebuilds"] += 1
        vj = r.vertex_jacobian("hand")
        out = (q, Vf, vj)
        self._cache[f] = (key, out)
        return out

    # -- residuals of one frame ---------------------------------------------------------
    def frame_rows(self, state: en.State, f: int, assignment: dict | None = None):
        """Data residual rows of frame f and their derivatives w.r.t. triangle vertices.

        Args:
            assignment: hold which pixels belong to which term, the triangles they hit
                and the closest points / silhouette targets fixed (for finite-difference
                tests; visibility then is that of the assignment, depth follows the
                current vertices).  None: from a fresh render.
        Returns:
            (rows, terms, assignment): rows = (r (n,), tess vertex ids (n, 3),
            d r / d q (n, 3, 3)), terms = energy per data term, assignment = what was used.
        """
        cfg, L, tg = self.cfg, self.L, self.targets[f]
        fresh = assignment is None
        if fresh:
            key = self._key(state, f)
            hit = self._rows_cache.get(f)
            if hit is not None and hit[0] == key:
                return hit[1]
            q, Vf, vj = self.render_frame(state, f)
            assignment = self._assign(f, q, vj)
            # Dr.Jit's per-vertex derivatives are b_k dz/dh; their sum is dz/dh (sum b_k = 1).
            depth_rows = (assignment["d_ray"], vj.depth[assignment["d_sel"]],
                          vj.d_vertices[assignment["d_sel"]].sum(axis=1), assignment["d_bary"])
        else:
            q, Vf = self.frame_mesh(state, f)
            depth_rows = self._depth_fixed(q, assignment)
        w = tg.weight
        rows = _Rows()
        terms = {}
        # -- depth: truncated robust residuals on pixels both images call hand.
        ray, zm, dzdh, dbary = depth_rows
        if len(ray):
            r, c = depth_term(zm, tg.depth.ravel()[ray], tg.cosine.ravel()[ray], dzdh, length_unit=L,
                              sigma=cfg.sigma_depth, kernel=cfg.kernel, truncation=cfg.truncation,
                              weight=w * cfg.lambda_depth)
            rows.add(r, assignment["d_tri"], dbary, c)
            terms["depth"] = float(r @ r)
        else:
            terms["depth"] = 0.0
        # -- points: observed hand the rendering misses, against the closest surface point.
        pt, ptri, pbary = assignment["p_pts"], assignment["p_tri"], assignment["p_bary"]
        if len(pt):
            tv = self.tess.triangles[ptri]
            r, c = points_term(pt, np.einsum("nk,nkd->nd", pbary, q[tv]), length_unit=L, sigma=cfg.sigma_depth,
                               kernel=cfg.kernel, weight=w * cfg.lambda_points)
            rows.add(r.ravel(), np.repeat(ptri, 3), np.repeat(pbary, 3, axis=0), c.reshape(-1, 3))
            terms["points"] = float(np.sum(r * r))
        else:
            terms["points"] = 0.0
        # -- silhouette: model pixels over observed background, against the nearest hand pixel.
        stri, sbary, starget = assignment["s_tri"], assignment["s_bary"], assignment["s_target"]
        if len(stri):
            tv = self.tess.triangles[stri]
            r, c = silhouette_term(np.einsum("nk,nkd->nd", sbary, q[tv]), starget, self.intr,
                                   sigma_px=cfg.sigma_px, weight=w * cfg.lambda_silhouette)
            rows.add(r.ravel(), np.repeat(stri, 2), np.repeat(sbary, 2, axis=0), c.reshape(-1, 3))
            terms["silhouette"] = float(np.sum(r * r))
        else:
            terms["silhouette"] = 0.0
        out = (rows.stack(), terms, assignment)
        if fresh:
            self._rows_cache[f] = (key, out)
        return out

    def _assign(self, f: int, q: np.ndarray, vj: Any) -> dict:
        """Which pixel feeds which term, from a fresh render of frame f."""
        tg, cfg = self.targets[f], self.cfg
        n_rays = tg.hand.size
        hand = tg.hand.ravel()
        zo = tg.depth.ravel()
        rendered = np.zeros(n_rays, bool)
        rendered[vj.ray] = True
        both = hand[vj.ray]
        d_sel = np.flatnonzero(both & tg.data.ravel()[vj.ray])
        # Points the rendering misses (work on the observed pixels only, not the image).
        obs = self._observed_index(f)
        miss = obs[~rendered[obs]]
        pts = tg.points.reshape(-1, 3)[miss]
        # The triangles around the nearest vertex (k=1): the render tessellation is
        # fine against the distances of the points the rendering misses.
        I, bary, _ = nearest.closest_on_mesh(pts, q, self.tess.triangles, k=1, adjacency=self.vert_tris)
        # Model over observed background (or over something far behind it).
        over = ~both
        zr = vj.depth
        zo_r = zo[vj.ray]
        tau_m = cfg.truncation / self.L
        # With a silhouette_band, model pixels within it of the observed hand pull
        # nothing and the others are pulled to a target that far outside it (a dead
        # zone, continuous at its edge); the default 0 pulls every one to the hand.
        near = tg.nearest.reshape(-1, 2)[vj.ray]
        pix = np.stack(np.unravel_index(vj.ray, tg.hand.shape)[::-1], axis=1).astype(np.float64) * cfg.stride
        off = pix - near
        dist = np.linalg.norm(off, axis=1)
        background = ((zo_r <= 0) | (zo_r > zr + tau_m)) & (dist > cfg.silhouette_band)
        s_sel = np.flatnonzero(over & background)
        target = near[s_sel] + off[s_sel] * (cfg.silhouette_band / np.maximum(dist[s_sel], 1e-9))[:, None]
        return {
            "d_ray": vj.ray[d_sel], "d_sel": d_sel, "d_tri": vj.triangle[d_sel], "d_bary": vj.bary[d_sel],
            "p_pts": pts, "p_tri": I, "p_bary": bary,
            "s_tri": vj.triangle[s_sel], "s_bary": vj.bary[s_sel], "s_target": target,
            "n_rendered": int(len(vj.ray)), "n_observed": int(tg.data.sum()),
        }

    def _observed_index(self, f: int) -> np.ndarray:
        """Flat indices of frame f's observed hand pixels of the data terms (cached)."""
        hit = self._obs_index.get(f)
        if hit is None:
            hit = np.flatnonzero(self.targets[f].data.ravel())
            self._obs_index[f] = hit
        return hit

    def _depth_fixed(self, q: np.ndarray, a: dict):
        """Depth and d depth / d q of the assignment's pixels on their fixed triangles (numpy)."""
        ray, tri = a["d_ray"], a["d_tri"]
        if len(ray) == 0:
            return ray, np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))
        d = ray_directions(self.intr, self.cfg.stride).reshape(-1, 3)[ray]
        p = q[self.tess.triangles[tri]]  # (n, 3, 3)
        nrm = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        nd = np.sum(nrm * d, axis=1)
        t = np.sum(nrm * p[:, 0], axis=1) / nd
        h = t[:, None] * d
        bary = _barycentric(h, p)
        nu = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
        return ray, t, nu / np.sum(nu * d, axis=1, keepdims=True), bary

    # -- the whole energy -----------------------------------------------------------------
    def evaluate(self, state: en.State, jacobian: bool | str = True, assignments: list | None = None) -> dict:
        """Residuals (and Jacobian) of the data terms of every frame and the priors.

        Args:
            jacobian: False; True or "operator": "J" is a matrix-free
                :class:`scipy.sparse.linalg.LinearOperator` with a diagonal estimate
                "jtj_diag" (what the fitter uses: no per-pixel Jacobian rows are
                formed); "explicit": "J" is the csr matrix (tests, small problems).
            assignments: see :meth:`frame_rows`.
        Returns:
            dict with "r" (R,), "terms", "energy", "assignments" (per frame), "stats"
            and, with a Jacobian, "J" (R, n) (and "jtj_diag" (n,) for the operator).
        """
        mode = "operator" if jacobian is True else jacobian
        if mode not in (False, "operator", "explicit"):
            raise ValueError(f"jacobian must be False, True, 'operator' or 'explicit', got {jacobian!r}")
        pe = self.prior.evaluate(state, bool(mode))
        lay = self.layout
        n = lay.n
        rs, blocks, lins = [], [], []
        terms = {t: 0.0 for t in RENDER_TERMS}
        out_assign = []
        stats = {"n_depth": 0, "n_points": 0, "n_silhouette": 0}
        for f in range(self.F):
            t0 = time.perf_counter()
            (r, tri, bary, c), tf, a = self.frame_rows(state, f, None if assignments is None else assignments[f])
            out_assign.append(a)
            for k in RENDER_TERMS:
                terms[k] += tf[k]
            stats["n_depth"] += len(a["d_ray"])
            stats["n_points"] += len(a["p_pts"])
            stats["n_silhouette"] += len(a["s_tri"])
            rs.append(r)
            if mode == "explicit":
                blocks.append(self._frame_jacobian(state, f, tri, bary, c, n))
            elif mode == "operator":
                lins.append(self.frame_linearisation(state, f, tri, bary, c))
            self.counters["frame_evaluations"] += 1
            self.counters["frame_s"] += time.perf_counter() - t0
        prior_terms = {t: pe["terms"][t] for t in _PRIOR_TERMS}
        rs.append(pe["r"])
        r_all = np.concatenate(rs)
        out = {"r": r_all, "terms": {**terms, **prior_terms}, "energy": float(r_all @ r_all),
               "assignments": out_assign, "stats": stats}
        if mode == "explicit":
            blocks.append(pe["J"])
            J = sp.vstack(blocks, format="csr")
            # No row repeats a column (ragged supports), but half the entries are exact
            # zeros: the pose and shape columns of the joints that are not ancestors of
            # the row's bones (a row holds all 85 of them).  Dropped, J^T J costs half
            # (bench fit's 15 frames, stride 3: 300 -> 160 ms per Gram matrix; stride 2:
            # 589 -> 298 ms; the same matrix to the last bit) for 3-5 ms here.
            J.eliminate_zeros()
            out["J"] = J
        elif mode == "operator":
            op = JacobianOperator(lins, sp.csr_matrix(pe["J"]), n, lay)
            out["J"] = op
            out["jtj_diag"] = op.diagonal_estimate()
            out["preconditioner"] = op.preconditioner
        return out

    def frame_linearisation(self, state: en.State, f: int, tri: np.ndarray, bary: np.ndarray,
                            c: np.ndarray) -> "FrameLinearisation":
        """The factored Jacobian of frame f's rows, for matrix-free products.

        ``J_f x = S_f W_u dX(x)``: ``S_f`` (rows x 3 T_u, 9 non-zeros per row,
        ``b_k c``) maps the motion of the T_u tessellation vertices the rows touch to
        the residuals, ``W_u`` the control-vertex motion to theirs, and ``dX(x)``
        follows from LBS at bone level (``dM = dM/d(theta, kappa) x``; ``R_j dv_j`` for
        the core).  ``J_f^T y`` runs the same chain backwards.  Products cost
        O(rows + T_u + M B), never rows x unknowns.  The block-Jacobi Gram block and
        the diagonal come from explicit rows of at most :data:`GRAM_ROWS` rows,
        rescaled (a preconditioner need not be exact).
        """
        lay = self.layout
        nr = len(tri)
        tv = self.tess.triangles[tri]
        mark = np.zeros(self.W.shape[0], dtype=bool)
        mark[tv.ravel()] = True
        uniq = np.flatnonzero(mark)
        remap = np.cumsum(mark) - 1
        local = remap[tv]
        cols = (3 * local[:, :, None] + np.arange(3)).reshape(nr, 9)
        vals = (bary[:, :, None] * c[:, None, :]).reshape(nr, 9)
        S = sp.csr_matrix((vals.ravel(), cols.ravel(), np.arange(nr + 1, dtype=np.int64) * 9),
                          shape=(nr, 3 * len(uniq)))
        Vf = state.core + self.rest_delta[f]
        M, dMt, dMk = self.skinning(state, f)
        dms, cols_pk = [], []
        if "theta" in lay.offsets:
            dms.append(dMt)
            cols_pk.append(lay.offsets["theta"] + f * dMt.shape[1] + np.arange(dMt.shape[1]))
        if "kappa" in lay.offsets:
            dms.append(dMk)
            cols_pk.append(lay.offsets["kappa"] + np.arange(dMk.shape[1]))
        dM = np.concatenate(dms, axis=1).reshape(self.B, -1, 12) if dms else None
        R = self._blend(M)[:, :, :3] if "core" in lay.offsets else None
        pk = np.concatenate(cols_pk) if cols_pk else np.zeros(0, np.int64)
        # Preconditioner pieces from explicit rows of a subsample.
        gram, diag = None, np.zeros(lay.n)
        if nr:
            sub = np.arange(nr) if nr <= GRAM_ROWS else np.linspace(0, nr - 1, GRAM_ROWS).astype(np.int64)
            Js = self._frame_jacobian(state, f, tri[sub], bary[sub], c[sub], lay.n)
            scale = nr / len(sub)
            diag = np.asarray(Js.multiply(Js).sum(axis=0)).ravel() * scale
            if len(pk):
                Jd = Js[:, pk].toarray()
                gram = (Jd.T @ Jd) * scale
        return FrameLinearisation(
            S=S, Wu=self.W[uniq], weights=self.weights, Vh=np.concatenate([Vf, np.ones((len(Vf), 1))], axis=1),
            dM=dM, pk_cols=pk, R=R, core_offset=lay.offsets.get("core", -1), gram=gram, diag=diag)

    def _frame_jacobian(self, state: en.State, f: int, tri: np.ndarray, bary: np.ndarray, c: np.ndarray,
                        n_cols: int) -> sp.csr_matrix:
        """(rows, n) Jacobian of frame f's rows (see the module docstring and :class:`_Rows`).

        A row's surface point is ``h = sum_s u_s X_{j_s}`` over the control vertices of
        its triangle's support (``u = sum_k b_k W[t_k, j_s]``), and
        ``X_j = sum_b w_jb M_b [v_j; 1]``, so ``d r / d theta = <c (x) a, d M / d theta>``
        with ``a_b = sum_s u_s w_{j_s b} [v_{j_s}; 1]``, and ``d r / d v_j = u_j c^T R_j``.

        Each row holds its triangle's own support (:class:`Supports`, 13 control
        vertices on average at level 3, not the 24 of the widest) and all pose and
        shape columns, those of joints that are not ancestors of its bones as zeros
        (:meth:`evaluate` drops them).  No column repeats within a row.
        """
        lay = self.layout
        nr = len(tri)
        if nr == 0:
            return sp.csr_matrix((0, n_cols))
        Vf = state.core + self.rest_delta[f]
        M, dMt, dMk = self.skinning(state, f)
        sup = self.sup
        cnt = sup.count[tri]  # (n,) support size of each row
        tot = int(cnt.sum())
        first = np.cumsum(cnt) - cnt  # each row's first entry among the tot
        row = np.repeat(np.arange(nr), cnt)  # (tot,)
        pos = np.arange(tot) + np.repeat(sup.start[tri] - first, cnt)
        ids = sup.ids[pos]  # (tot,) control vertex of each entry
        # (Coordinates as rows, (3, tot): numpy's gathers and products over contiguous
        # rows cost a quarter of those over (tot, 3) columns here.)
        wt, bt = sup.weights_t, np.ascontiguousarray(bary.T)  # W[t_k, j] of the three corners; b_k
        u = bt[0][row] * wt[0][pos] + bt[1][row] * wt[1][pos] + bt[2][row] * wt[2][pos]  # (tot,) sum_k b_k W[t_k, j]
        pk = [(name, dM) for name, dM in (("theta", dMt), ("kappa", dMk)) if name in lay.offsets]
        P = sum(d.shape[1] for _, d in pk)  # pose and shape columns of every row
        if pk:
            Vh = np.concatenate([Vf, np.ones((len(Vf), 1))], axis=1)
            wv = (self.weights[:, :, None] * Vh[:, None, :]).reshape(len(Vf), -1)  # (M, B*4)
            U = sp.csr_matrix((u, ids, np.concatenate([[0], np.cumsum(cnt)])), shape=(nr, len(Vf)))
            a = np.asarray(U @ wv)  # (n, B*4): sum_s u_s w_sb [v_s; 1]
            # d r / d p = sum_(i,b,j) c_i a_bj dM[b, p, i, j]: one GEMM of (c (x) a) over
            # all pose and shape columns (three per coordinate cost 1.2x more), in single
            # precision: half the time, and c (Dr.Jit's depth derivatives) is single
            # precision already; residuals and steps stay double.
            dM = np.concatenate([d for _, d in pk], axis=1)  # (B, P, 3, 4)
            Dm = dM.transpose(2, 0, 3, 1).reshape(3 * self.B * 4, -1).astype(np.float32)  # ((i, b, j), p)
            ca = (c.astype(np.float32)[:, :, None] * a.astype(np.float32)[:, None, :]).reshape(nr, -1)
            J_pk = ca @ Dm  # (n, P)
            cols_pk = np.concatenate([lay.offsets[name] + (f * d.shape[1] if name == "theta" else 0)
                                      + np.arange(d.shape[1]) for name, d in pk])
        per_row = np.full(nr, P, dtype=np.int64) + (3 * cnt if "core" in lay.offsets else 0)
        indptr = np.concatenate([[0], np.cumsum(per_row)])
        nnz = int(indptr[-1])
        idx_t = np.int32 if max(nnz, n_cols) < 2**31 else np.int64  # scipy's own choice: no conversion
        indptr = indptr.astype(idx_t)
        data = np.empty(nnz)
        indices = np.empty(nnz, dtype=idx_t)
        if P:
            at = (indptr[:-1, None] + np.arange(P)).ravel()
            data[at] = J_pk.ravel()
            indices[at] = np.tile(cols_pk, nr)
        if "core" in lay.offsets:
            Rt = np.ascontiguousarray(self._blend(M)[:, :, :3].reshape(-1, 9).T)  # (9, M): R_j[d, e] at 3 d + e
            ct = np.ascontiguousarray(c.T)
            c0, c1, c2 = ct[0][row] * u, ct[1][row] * u, ct[2][row] * u  # (tot,) u_j c_d
            uc = np.empty((tot, 3))  # u_j c^T R_j
            for e in range(3):
                uc[:, e] = c0 * Rt[e][ids] + c1 * Rt[3 + e][ids] + c2 * Rt[6 + e][ids]
            at = np.arange(3 * tot) + np.repeat(indptr[:-1] + P - 3 * first, 3 * cnt)
            data[at] = uc.ravel()
            indices[at] = (lay.offsets["core"] + 3 * ids[:, None] + np.arange(3)).ravel()
        return sp.csr_matrix((data, indices, indptr), shape=(nr, n_cols))


def _chol_solve(L: np.ndarray, b: np.ndarray) -> np.ndarray:
    from scipy.linalg import solve_triangular

    return solve_triangular(L.T, solve_triangular(L, b, lower=True), lower=False)


def _barycentric(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Barycentric coordinates (n, 3) of points p (n, 3) in triangles tri (n, 3, 3)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    v0, v1, v2 = b - a, c - a, p - a
    d00 = np.sum(v0 * v0, 1)
    d01 = np.sum(v0 * v1, 1)
    d11 = np.sum(v1 * v1, 1)
    d20 = np.sum(v2 * v0, 1)
    d21 = np.sum(v2 * v1, 1)
    den = d00 * d11 - d01 * d01
    den = np.where(np.abs(den) > 1e-300, den, 1e-300)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    return np.stack([1.0 - v - w, v, w], axis=1)


@dataclass(frozen=True)
class Supports:
    """Per tessellation triangle, the control vertices its three corners depend on,
    ragged (a triangle's entries are ``start[t] : start[t] + count[t]``).

    Attributes:
        start: (T,) int64 first entry of each triangle.
        count: (T,) int64 its number of control vertices.
        ids: (E,) int64 control-vertex id of each entry (unique within a triangle).
        weights_t: (3, E) float64 ``W[corner, id]`` of the triangle's three corners.
    """

    start: np.ndarray
    count: np.ndarray
    ids: np.ndarray
    weights_t: np.ndarray

    @classmethod
    def of(cls, W: sp.spmatrix, triangles: np.ndarray) -> "Supports":
        cols, wts = triangle_supports(W, triangles)
        live = np.any(wts != 0, axis=1)  # (T, K): the padding has weight 0 at every corner
        count = live.sum(axis=1).astype(np.int64)
        out = cls(np.cumsum(count) - count, count, cols[live].astype(np.int64),
                  np.ascontiguousarray(np.transpose(wts, (0, 2, 1))[live].T))
        for a in (out.start, out.count, out.ids, out.weights_t):
            a.setflags(write=False)
        return out


@functools.lru_cache(maxsize=8)
def _supports_cached(hand: str, level: int, surface: str = "loop") -> Supports:
    from ahs.model.hand import load_hand

    tess = load_hand(hand, surface).tessellation(level)
    return Supports.of(tess.W, tess.triangles)


def _supports(hand: str, level: int, W: sp.spmatrix, triangles: np.ndarray, surface: str = "loop") -> Supports:
    try:
        return _supports_cached(hand, level, surface)
    except Exception:  # noqa: BLE001 - a model not from load_hand: compute directly
        return Supports.of(W, triangles)
