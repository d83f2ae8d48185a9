"""Automatic initialisation of a fit without ground truth: a rigid template per frame.

The articulated refinement is the fitter's job; this module only has to put the
template, at a plausible global scale and with the fingers at rest, in roughly the
right place, orientation and *side* (palm towards or away from the camera) in every
frame.  Per frame (:func:`initialise`):

1. **Principal axes** of the frame's (evenly subsampled) cloud: the centroid ``c``, the
   long axis ``e1`` (largest variance) and the palm normal ``e3`` (smallest variance,
   oriented towards the camera).  The template's rest frame has the long axis ``+y``
   and the palm normal ``+z`` (:mod:`ahs.model.template`).
2. **Global scale** ``s``, first guess: the cloud's robust extent (2nd to 98th
   percentile) along ``e1`` over the template's along ``y`` (above the wrist), per
   frame; flexed fingers only shorten a cloud, so the guess is an upper quantile
   (``scale_quantile``) of the per-frame ratios, clamped to ``scale_clamp`` (adult
   hands, Bodyspace: about +-15 % of the template).  After the hypotheses are chosen
   (step 6) it is refined by maximising the silhouette IoU over ``s * scale_grid``
   (:func:`_search_scale`), since a forearm left in the mask lengthens the cloud.
   ``kappa = [s, 1, ..., 1]``.
3. **Hypotheses**: fingers along ``+e1`` or ``-e1``, palm towards or away from the
   camera, each rolled about the long axis by ``roll_deg`` (0 and +-45 degrees: from 0
   alone ICP fell into a 55 degree error on an edge-on right hand, and on a reference
   simulator sequence turning through the side view two of the three worst frames were
   mis-initialised; with the rolls the posed error there went 2.71 -> 2.25 mm, at 7 ->
   20 s of initialisation for 15 frames), each with the template's fingers at rest and
   half flexed (``finger_flex``; a rest-pose template fits a flexed hand by tilting,
   which cost 30-40 degrees on the flexed frames of the calibration motion).  The
   translation puts the centroid of the template points that face the camera on ``c``.
4. **Rigid ICP** (point-to-plane, Cauchy-weighted, trimmed, with normal compatibility)
   of each hypothesis against the template's limit-surface tessellation; finger points
   weigh ``finger_weight`` of palm points, since the palm moves with the global pose
   and the fingers do not.  The data are mapped into the template's rest frame, so the
   k-d tree and the AABB tree of the template are built once per variant.
5. **Score** = mean Cauchy energy ``log(1 + (d / sigma)^2)`` of the point-to-surface
   distances (``sigma`` = 3 mm) + ``silhouette_weight`` x the fraction of model pixels
   outside the observed hand mask + ``front_weight`` x the fraction of model pixels
   inside the mask but more than ``front_tol_mm`` in front of the observed depth
   (free-space violations: a hand placed inside out).  The model pixels are those of
   the level-``render_level`` surface rendered with
   :class:`~ahs.imaging.render.DepthRenderer` at stride ``render_stride``.
6. **Temporal consistency**: the hypotheses of all frames are chained by dynamic
   programming (Viterbi) with a pairwise cost ``temporal_weight`` x the rotation angle
   (rad) between neighbouring frames' choices, so that where the scores of two
   hypotheses are close the one consistent with the neighbours wins.  The scale is then
   refined (step 2) and the chosen poses re-fitted at it; finally each frame's ICP is
   restarted from its neighbours' choices (``propagate`` passes), the new candidates
   join the pool, and the chain is solved again.

Cost (2 cores): about 1-1.5 s per frame (24 hypotheses x ICP + one stride-4 render
each) plus a fixed 2-3 s for the scale search.

Finger pose: all joint rotations are zero (the template's rest pose; the flexed
variants only steer the rigid fit, unless ``keep_finger_pose``); the instance
offsets are zero; ``core`` is the template retargeted to ``kappa``
(``model.rest_vertices(kappa)``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from ahs.config import from_dict, to_dict
from ahs.fit import forked
from ahs.fit.types import FitData, FitParams, FrameData
from ahs.model import kinematics as kin
from ahs.model.nearest import SurfaceDistance

__all__ = ["InitConfig", "initialise", "other_hand_message", "rigid_icp", "frame_axes", "rotation_angle", "finger_pose"]


@dataclass(frozen=True)
class InitConfig:
    """Parameters of :func:`initialise` (lengths in the units their names say).

    Attributes:
        level: tessellation level of the template surface used by ICP and the score.
        render_level: coarser level rendered for the silhouette terms.
        icp_iterations: rigid ICP iterations per hypothesis.
        sigma_mm: Cauchy scale of the point-to-surface score (3 mm).
        icp_sigma_mm: Cauchy scale of the ICP weights, annealed from first to second.
        trim_mm: ICP pairs farther apart than this are ignored.
        normal_cos: ICP pairs need data and model normals with a cosine above this.
        roll_deg: rolls about the long axis tried per sign hypothesis.
        silhouette_weight: weight of the fraction of model pixels outside the mask.
        front_weight: weight of the fraction of model pixels in front of the data.
        front_tol_mm: how far in front of the observed depth counts as "in front".
        render_stride: pixel stride of the silhouette renders.
        scale_clamp: plausible global scales (relative to the template).
        scale_quantile: quantile of the per-frame extent ratios (first guess).
        scale: fixed global scale (skips both estimates) or None.
        temporal_weight: Viterbi cost per radian of rotation between neighbours.
        propagate: passes restarting ICP from the neighbours' choices.
        finger_flex: template variants tried, each joint flexed by this fraction of
            its upper flexion limit (0 = rest).  They only steer the rigid fit.
        scale_search: refine the scale by the silhouette IoU (see :func:`_search_scale`).
        scale_grid: relative scales tried by the search.
        scale_frames: frames (evenly spaced) used by the search.
        keep_finger_pose: return the chosen variant's finger flexion in ``theta``
            instead of zeros.
        finger_weight: ICP weight of finger points relative to palm points (by the
            template's skinning weights of wrist and metacarpals).
        handedness_check_frames: after the initialisation, ``ahs fit`` initialises the
            other hand on this many frames and warns when it fits them better
            (:func:`other_hand_message`; about a second); 0: no check.
    """

    level: int = 2
    render_level: int = 1
    icp_iterations: int = 15
    sigma_mm: float = 3.0
    icp_sigma_mm: tuple[float, float] = (15.0, 4.0)
    trim_mm: float = 30.0
    normal_cos: float = 0.0
    roll_deg: tuple[float, ...] = (0.0, -45.0, 45.0)
    silhouette_weight: float = 3.0
    front_weight: float = 3.0
    front_tol_mm: float = 15.0
    render_stride: int = 4
    scale_clamp: tuple[float, float] = (0.8, 1.25)
    scale_quantile: float = 0.9
    scale: float | None = None
    temporal_weight: float = 0.3
    propagate: int = 1
    finger_flex: tuple[float, ...] = (0.0, 0.4)
    scale_search: bool = True
    scale_grid: tuple[float, ...] = (0.85, 0.92, 1.0, 1.08, 1.16)
    scale_frames: int = 8
    keep_finger_pose: bool = False
    finger_weight: float = 0.25
    handedness_check_frames: int = 3

    def __post_init__(self) -> None:
        if self.level < 1 or self.render_level < 1:
            raise ValueError("level and render_level must be >= 1")
        if self.icp_iterations < 1:
            raise ValueError(f"icp_iterations must be >= 1, got {self.icp_iterations}")
        if self.handedness_check_frames < 0:
            raise ValueError(f"handedness_check_frames must be >= 0, got {self.handedness_check_frames}")
        if not (self.sigma_mm > 0 and min(self.icp_sigma_mm) > 0 and self.trim_mm > 0):
            raise ValueError("sigma_mm, icp_sigma_mm and trim_mm must be > 0")
        if self.render_stride < 1:
            raise ValueError(f"render_stride must be >= 1, got {self.render_stride}")
        lo, hi = self.scale_clamp
        if not 0 < lo <= hi:
            raise ValueError(f"scale_clamp must be [lo, hi] with 0 < lo <= hi, got {list(self.scale_clamp)}")
        if self.scale is not None and not self.scale > 0:
            raise ValueError(f"scale must be > 0, got {self.scale}")
        if not self.roll_deg:
            raise ValueError("roll_deg needs at least one angle")
        if any(not 0.0 <= f <= 1.0 for f in self.finger_flex):
            raise ValueError("finger_flex values must be fractions in [0, 1]")
        if not 0.0 <= self.scale_quantile <= 1.0:
            raise ValueError("scale_quantile must be in [0, 1]")
        if self.temporal_weight < 0 or self.propagate < 0:
            raise ValueError("temporal_weight and propagate must be >= 0")
        if any(not g > 0 for g in self.scale_grid) or self.scale_frames < 1:
            raise ValueError("scale_grid values must be > 0 and scale_frames >= 1")


# -- small geometry helpers ---------------------------------------------------------------
def rotation_angle(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Geodesic angle (rad) between rotations, broadcasting over leading axes."""
    c = (np.einsum("...ji,...ji->...", Ra, Rb) - 1.0) / 2.0
    return np.arccos(np.clip(c, -1.0, 1.0))


def _axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    return kin.exp_map(np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis) * angle)


def frame_axes(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centroid, principal axes (columns e1, e2, e3 by decreasing variance, e3 towards the
    camera) and standard deviations of a cloud."""
    c = points.mean(axis=0)
    X = points - c
    w, V = np.linalg.eigh(X.T @ X / max(len(X) - 1, 1))
    order = np.argsort(w)[::-1]
    V, w = V[:, order], w[order]
    if V[:, 2] @ c > 0:  # e3 towards the camera (camera at the origin)
        V[:, 2] *= -1
    V[:, 1] = np.cross(V[:, 2], V[:, 0])
    return c, V, np.sqrt(np.maximum(w, 0.0))


def _robust_extent(x: np.ndarray) -> float:
    lo, hi = np.percentile(x, [2.0, 98.0])
    return float(hi - lo)


# -- the template in its rest frame ---------------------------------------------------------
@dataclass
class _Template:
    S: np.ndarray  # (P, 3) limit-surface points, rest frame, at the scale s
    N: np.ndarray  # (P, 3) outward unit normals
    F: np.ndarray  # (T, 3) triangles
    tree: cKDTree
    aabb: SurfaceDistance
    rigid: np.ndarray  # (P,) skinning weight of the palm bones (wrist, metacarpals)
    S_render: np.ndarray  # coarser surface for the silhouette renders
    F_render: np.ndarray


def finger_pose(model: Any, flex: float) -> np.ndarray:
    """Pose (n_pose,) at the rest-frame origin with every joint flexed by ``flex`` times its
    upper flexion limit (0 = the template's rest pose)."""
    theta = kin.identity_pose(model.n_bones)
    if flex:
        local = theta[6:].reshape(model.n_bones - 1, 3)
        local[:, 0] = flex * np.maximum(model.limits.upper[:, 0], 0.0)
    return theta


def _template(model: Any, kappa: np.ndarray, level: int, render_level: int = 1,
              flex: float = 0.0) -> _Template:
    Vc = model.pose(finger_pose(model, flex), kappa).points if flex else model.rest_vertices(kappa).points
    tess = model.tessellation(level)
    S = np.ascontiguousarray(tess.positions(Vc), dtype=np.float64)
    N = tess.normals(Vc)
    F = np.ascontiguousarray(tess.triangles, dtype=np.int64)
    aabb = SurfaceDistance(S, F)
    names = model.template.bone_names
    palm = [b for b, n in enumerate(names) if n.startswith(("wrist", "metacarpal"))]
    w = np.asarray(model.template.weights)
    w = w.toarray() if hasattr(w, "toarray") else w
    rigid = np.clip(np.asarray(tess.W @ w[:, palm].sum(axis=1)).ravel(), 0.0, 1.0)
    # Silhouettes at stride 4 need no finer surface than level 1 (BVH rebuilds are the
    # cost of a render, FACTS.md).
    t1 = model.tessellation(min(level, render_level))
    return _Template(S, N, F, cKDTree(S), aabb, rigid, np.asarray(t1.positions(Vc)),
                     np.asarray(t1.triangles, dtype=np.int64))


def _point_surface_distance(tpl: _Template, Q: np.ndarray) -> np.ndarray:
    """Distances (m) from rest-frame points to the template surface (exact, AABB)."""
    return tpl.aabb(Q)


# -- rigid ICP ---------------------------------------------------------------------------------
def rigid_icp(
    tpl: _Template,
    P: np.ndarray,
    Nd: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    iterations: int,
    sigma_m: tuple[float, float],
    trim_m: float,
    normal_cos: float,
    finger_weight: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Point-to-plane rigid ICP of the template (pose ``x = R v + t``) to data ``P``.

    Each iteration maps the data into the rest frame (``q = R^T (p - t)``), takes the
    nearest template point whose normal agrees with the data normal (``n_d . n_m >
    normal_cos``, from the 4 nearest), weights the pairs by a Cauchy kernel whose
    scale shrinks geometrically from ``sigma_m[0]`` to ``sigma_m[1]``, drops pairs beyond
    ``trim_m``, and solves the linearised point-to-plane problem for a small rigid
    update.  Returns the refined ``(R, t)``.
    """
    R = R.copy()
    t = t.copy()
    k = min(4, len(tpl.S))
    for it in range(iterations):
        frac = it / max(iterations - 1, 1)
        sig = sigma_m[0] * (sigma_m[1] / sigma_m[0]) ** frac
        Q = (P - t) @ R  # R^T (p - t) row-wise
        M = Nd @ R
        d, idx = tpl.tree.query(Q, k=k)
        d = d.reshape(len(Q), k)
        idx = idx.reshape(len(Q), k)
        comp = np.einsum("nkj,nj->nk", tpl.N[idx], M) > normal_cos
        dd = np.where(comp, d, np.inf)
        j = np.argmin(dd, axis=1)
        rows = np.arange(len(Q))
        dmin = dd[rows, j]
        ok = np.isfinite(dmin) & (dmin < trim_m)
        if ok.sum() < 6:
            break
        q = Q[ok]
        s = tpl.S[idx[rows, j]][ok]
        n = tpl.N[idx[rows, j]][ok]
        r = np.einsum("ij,ij->i", n, s - q)
        w = 1.0 / (1.0 + (dmin[ok] / sig) ** 2)
        if finger_weight != 1.0:  # the palm is rigid with the global pose, fingers are not
            w = w * (finger_weight + (1.0 - finger_weight) * tpl.rigid[idx[rows, j]][ok])
        A = np.concatenate([np.cross(q, n), n], axis=1)
        H = (A * w[:, None]).T @ A + 1e-9 * np.eye(6)
        g = (A * w[:, None]).T @ r
        x = np.linalg.solve(H, g)
        Rd = kin.exp_map(x[:3])
        # q' = Rd q + td with q = R^T (p - t)  =>  R' = R Rd^T, t' = t - R' td
        R = R @ Rd.T
        t = t - R @ x[3:]
        if np.linalg.norm(x[:3]) < 1e-5 and np.linalg.norm(x[3:]) < 1e-6:
            break
    # Re-orthonormalise (accumulated rounding).
    U, _, Vt = np.linalg.svd(R)
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    return R, t


# -- scoring -----------------------------------------------------------------------------------
class _Scorer:
    """Point-to-surface Cauchy energy plus silhouette and free-space penalties."""

    def __init__(self, tpl: _Template, data: FitData, cfg: InitConfig):
        from ahs.imaging.render import DepthRenderer

        self.cfg = cfg
        self.stride = cfg.render_stride
        self.renderer = DepthRenderer(data.intrinsics, stride=self.stride)
        self.renderer.add_mesh("hand", tpl.S_render, tpl.F_render)

    def __call__(self, tpl: _Template, frame: FrameData, R: np.ndarray, t: np.ndarray) -> dict[str, float]:
        cfg = self.cfg
        Q = (frame.points - t) @ R
        d = _point_surface_distance(tpl, Q)
        sig = cfg.sigma_mm * 1e-3
        e_data = float(np.mean(np.log1p((d / sig) ** 2)))
        self.renderer.set_vertices("hand", tpl.S_render @ R.T + t)
        res = self.renderer.render()
        k = self.stride
        obs_mask = frame.mask[::k, ::k]
        obs_depth = frame.depth[::k, ::k]
        n_model = int(res.mask.sum())
        if n_model == 0:
            return {"score": math.inf, "data": e_data, "outside": 1.0, "front": 1.0,
                    "median_mm": float(np.median(d) * 1e3)}
        outside = float((res.mask & ~obs_mask).sum()) / n_model
        seen = res.mask & obs_mask & (obs_depth > 0)
        front = float((seen & (res.depth < obs_depth - cfg.front_tol_mm * 1e-3)).sum()) / n_model
        score = e_data + cfg.silhouette_weight * outside + cfg.front_weight * front
        return {"score": score, "data": e_data, "outside": outside, "front": front,
                "median_mm": float(np.median(d) * 1e3)}


# -- hypotheses ---------------------------------------------------------------------------------
def _hypotheses(tpl: _Template, frame: FrameData, cfg: InitConfig) -> list[tuple[str, np.ndarray, np.ndarray]]:
    c, E, _ = frame_axes(frame.points)
    e1, e3 = E[:, 0], E[:, 2]
    view = -c / np.linalg.norm(c)  # towards the camera
    out = []
    for sy in (1, -1):
        y = sy * e1
        for side, sz in (("palm", 1), ("back", -1)):
            z = sz * e3
            z = z - (z @ y) * y
            z /= np.linalg.norm(z)
            x = np.cross(y, z)
            R0 = np.stack([x, y, z], axis=1)
            for roll in cfg.roll_deg:
                R = _axis_rotation(y, math.radians(roll)) @ R0
                vis = (tpl.N @ R.T) @ view > 0.2
                ref = tpl.S[vis].mean(axis=0) if vis.sum() > 10 else tpl.S.mean(axis=0)
                t = c - R @ ref
                out.append((f"{'up' if sy > 0 else 'down'}-{side}-roll{roll:+.0f}", R, t))
    return out


def _estimate_scale(model: Any, data: FitData, cfg: InitConfig) -> tuple[float, list[float]]:
    tpl1 = model.tessellation(cfg.level).positions(model.rest_vertices(None).points)
    # The segmenter cuts the hand at the wrist: compare with the template above it.
    ext_t = _robust_extent(tpl1[tpl1[:, 1] > 0, 1])
    ratios = []
    for fr in data.frames:
        _, E, _ = frame_axes(fr.points)
        ratios.append(_robust_extent(fr.points @ E[:, 0]) / ext_t)
    s = float(np.quantile(ratios, cfg.scale_quantile))
    lo, hi = cfg.scale_clamp
    return float(np.clip(s, lo, hi)), ratios


def _search_scale(model: Any, data: FitData, chosen: list[dict[str, Any]], s0: float,
                  flexes: tuple[float, ...], scorer: "_Scorer", cfg: InitConfig,
                  sig: tuple[float, float]) -> tuple[float, list[tuple[float, float]]]:
    """Global scale maximising the mean silhouette IoU (rendered model vs observed mask,
    stride ``render_stride``) over up to ``scale_frames`` evenly spaced frames, each
    frame's chosen hypothesis re-fitted by ICP at every scale of ``s0 * scale_grid``;
    a parabola through the best grid point and its neighbours gives the optimum,
    clamped to the grid and to ``scale_clamp``.  The extent-based estimate is fooled
    by forearm left in the mask; the IoU balances model outside the mask (too big)
    against mask not covered (too small)."""
    lo, hi = cfg.scale_clamp
    n = len(chosen)
    pick = np.unique(np.linspace(0, n - 1, min(n, cfg.scale_frames)).round().astype(int))
    grid = np.clip(s0 * np.asarray(sorted(cfg.scale_grid), dtype=np.float64), lo, hi)
    grid = np.unique(grid)
    k = cfg.render_stride
    ious = []
    B = model.n_bones
    for sc in grid:
        kap = kin.identity_shape(B)
        kap[0] = sc
        tps = {}
        vals = []
        for f in pick:
            c = chosen[f]
            v = c["variant"]
            if v not in tps:
                tps[v] = _template(model, kap, cfg.level, cfg.render_level, flexes[v])
            tp = tps[v]
            fr = data.frames[f]
            R, t = rigid_icp(tp, fr.points, fr.normals, c["R"], c["t"], cfg.icp_iterations, sig,
                             cfg.trim_mm * 1e-3, cfg.normal_cos, cfg.finger_weight)
            scorer.renderer.set_vertices("hand", tp.S_render @ R.T + t)
            m = scorer.renderer.render().mask
            om = fr.mask[::k, ::k]
            vals.append((m & om).sum() / max((m | om).sum(), 1))
        ious.append(float(np.mean(vals)))
    ious_a = np.asarray(ious)
    i = int(np.argmax(ious_a))
    best = float(grid[i])
    if 0 < i < len(grid) - 1:
        x, y = grid[i - 1:i + 2], ious_a[i - 1:i + 2]
        a, b, _ = np.polyfit(x, y, 2)
        if a < 0:
            best = float(np.clip(-b / (2 * a), x[0], x[2]))
    return float(np.clip(best, lo, hi)), [(float(a), b) for a, b in zip(grid, ious)]


# -- temporal chain ----------------------------------------------------------------------------
def _viterbi(cands: list[list[dict[str, Any]]], weight: float) -> list[int]:
    """Index of the chosen candidate per frame minimising unary + weight * angle."""
    n = len(cands)
    if n == 0:
        return []
    cost = np.array([c["score"] for c in cands[0]], dtype=np.float64)
    back: list[np.ndarray] = []
    for f in range(1, n):
        Ra = np.stack([c["R"] for c in cands[f - 1]])
        Rb = np.stack([c["R"] for c in cands[f]])
        ang = rotation_angle(Ra[:, None], Rb[None, :])  # (A, B)
        tot = cost[:, None] + weight * ang
        arg = np.argmin(tot, axis=0)
        back.append(arg)
        cost = tot[arg, np.arange(len(cands[f]))] + np.array([c["score"] for c in cands[f]])
    path = [int(np.argmin(cost))]
    for arg in reversed(back):
        path.append(int(arg[path[-1]]))
    return path[::-1]


# -- the initialiser ------------------------------------------------------------------------------
def initialise(model: Any, data: FitData, config: dict[str, Any] | InitConfig | None = None,
               return_info: bool = False) -> FitParams | tuple[FitParams, dict[str, Any]]:
    """Rigid per-frame initialisation of the hand ``model`` to ``data`` (no ground truth).

    Args:
        model: :class:`~ahs.model.hand.HandModel` of ``data.handedness``.
        data: the prepared sequence.
        config: :class:`InitConfig` or a dict of its fields (None: defaults).
        return_info: also return a JSON-serialisable info dict (scale estimate,
            per-frame chosen hypothesis, scores, timings, the resolved config).
    Returns:
        :class:`~ahs.fit.types.FitParams` (core = template at ``kappa``, ``kappa = [s, 1..]``,
        ``theta`` rigid per frame with zero joint rotations, zero instance offsets),
        or ``(params, info)``.
    """
    if config is None:
        cfg = InitConfig()
    elif isinstance(config, InitConfig):
        cfg = config
    else:
        cfg = from_dict(InitConfig, config, prefix="init.")
    if data.n_frames == 0:
        raise ValueError("no frames to initialise")
    if getattr(model, "handedness", data.handedness) != data.handedness:
        raise ValueError(f"model is a {model.handedness} hand, the data are {data.handedness}")
    t0 = time.perf_counter()
    B = model.n_bones
    ratios: list[float] = []
    if cfg.scale is not None:
        s = float(cfg.scale)
    else:
        s, ratios = _estimate_scale(model, data, cfg)
    kappa = kin.identity_shape(B)
    kappa[0] = s
    flexes = tuple(cfg.finger_flex) or (0.0,)
    tpls = [_template(model, kappa, cfg.level, cfg.render_level, fl) for fl in flexes]
    scorer = _Scorer(tpls[0], data, cfg)
    t_setup = time.perf_counter() - t0
    sig = (cfg.icp_sigma_mm[0] * 1e-3, cfg.icp_sigma_mm[1] * 1e-3)

    def icp(fr: FrameData, v: int, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return rigid_icp(tpls[v], fr.points, fr.normals, R, t, cfg.icp_iterations, sig,
                         cfg.trim_mm * 1e-3, cfg.normal_cos, cfg.finger_weight)

    def scored(fr: FrameData, v: int, name: str, R: np.ndarray, t: np.ndarray) -> dict[str, Any]:
        return {"name": name, "variant": v, "R": R, "t": t, **scorer(tpls[v], fr, R, t)}

    def refine(fr: FrameData, v: int, name: str, R: np.ndarray, t: np.ndarray) -> dict[str, Any]:
        return scored(fr, v, name, *icp(fr, v, R, t))

    t1 = time.perf_counter()
    jobs = [(f, v, f"{nm}-flex{flexes[v]:g}", R, t) for f, fr in enumerate(data.frames)
            for v, tp in enumerate(tpls) for nm, R, t in _hypotheses(tp, fr, cfg)]
    # The ICPs (pure NumPy: 14.4 of the 15-frame bench's 21.5 s of initialisation) are
    # split with a forked child; the scoring renders, so it stays in this process.
    poses = forked.split_map(lambda j: icp(data.frames[j[0]], j[1], j[3], j[4]), jobs)
    cands: list[list[dict[str, Any]]] = [[] for _ in data.frames]
    for (f, v, name, _, _), (R, t) in zip(jobs, poses):
        cands[f].append(scored(data.frames[f], v, name, R, t))
    t_frames = time.perf_counter() - t1
    path = _viterbi(cands, cfg.temporal_weight)
    t2 = time.perf_counter()
    s_extent = s
    scale_curve: list[tuple[float, float]] = []
    if cfg.scale is None and cfg.scale_search and len(cfg.scale_grid) >= 3:
        chosen = [cands[f][path[f]] for f in range(len(cands))]
        s, scale_curve = _search_scale(model, data, chosen, s, flexes, scorer, cfg, sig)
        if s != s_extent:
            kappa[0] = s
            tpls[:] = [_template(model, kappa, cfg.level, cfg.render_level, fl) for fl in flexes]
            # The choices stand; their poses are refined at the new scale.
            cands = [[refine(fr, c["variant"], c["name"], c["R"], c["t"])]
                     for fr, c in zip(data.frames, chosen)]
            path = [0] * len(cands)
    t_scale = time.perf_counter() - t2
    t2 = time.perf_counter()
    for _ in range(cfg.propagate):
        chosen = [cands[f][path[f]] for f in range(len(cands))]
        for f, fr in enumerate(data.frames):
            for g in (f - 1, f + 1):
                if 0 <= g < len(cands) and chosen[g]["name"].split("<")[0] != chosen[f]["name"]:
                    src = chosen[g]
                    cands[f].append(refine(fr, src["variant"],
                                           f"{src['name'].split('<')[0]}<{data.frames[g].stem}",
                                           src["R"], src["t"]))
        path = _viterbi(cands, cfg.temporal_weight)
    t_prop = time.perf_counter() - t2
    theta = np.zeros((data.n_frames, model.n_pose))
    per_frame = []
    for f, fr in enumerate(data.frames):
        c = cands[f][path[f]]
        best = min(cands[f], key=lambda x: x["score"])
        theta[f, :3] = Rotation.from_matrix(c["R"]).as_rotvec()
        theta[f, 3:6] = c["t"]
        if cfg.keep_finger_pose:
            theta[f, 6:] = finger_pose(model, flexes[c["variant"]])[6:]
        per_frame.append({
            "stem": fr.stem, "hypothesis": c["name"], "score": c["score"], "data": c["data"],
            "outside": c["outside"], "front": c["front"], "median_mm": c["median_mm"],
            "best_single_frame": best["name"], "best_single_score": best["score"],
            "n_candidates": len(cands[f]),
        })
    core = model.rest_vertices(kappa).points.copy()
    params = FitParams(core=core, kappa=kappa, theta=theta,
                       instance=np.zeros((data.n_frames,) + core.shape))
    if not return_info:
        return params
    total = time.perf_counter() - t0
    info = {
        "scale": s,
        "scale_from_extent": s_extent,
        "scale_ratios": [float(r) for r in ratios],
        "scale_search": [{"scale": a, "iou": b} for a, b in scale_curve],
        "frames": per_frame,
        "timings": {"setup_s": t_setup, "hypotheses_s": t_frames, "scale_search_s": t_scale,
                    "propagate_s": t_prop,
                    "total_s": total, "per_frame_s": total / data.n_frames},
        "config": to_dict(cfg),
    }
    return params, info


def other_hand_message(data: FitData, config: "InitConfig | dict[str, Any] | None", info: dict[str, Any],
                       surface: str = "loop", n_frames: int = 3) -> str | None:
    """A warning when the other hand fits the frames better than ``data.handedness``.

    The hand's side is the one thing about the subject that the fit takes as given
    (from ``intrinsics.json``, or assumed).  The other hand is initialised on
    ``n_frames`` evenly spaced frames and its best single-frame initialisation scores
    compared, by their median, with those the fit's own initialisation (``info``, from
    :func:`initialise`) found on the same frames.  Measured with whole initialisations
    of both hands on the personalisation study's 24 held-out sequences (both hands, both
    simulators): the true hand's median score was the lower on every one, by a factor
    1.31-1.72; on the real SR305 sequence by 1.11.  A left hand fitted as a right one
    gave E_d2m 2.5 mm against 0.5 mm.

    Returns:
        the message, or None when the fit's hand scores as well or better.
    """
    import dataclasses

    from ahs.fit.data import data_subset
    from ahs.model.hand import load_hand

    idx = np.unique(np.linspace(0, data.n_frames - 1, min(n_frames, data.n_frames)).round().astype(int))
    own = float(np.median([info["frames"][i]["best_single_score"] for i in idx]))
    other = "right" if data.handedness == "left" else "left"
    sub = dataclasses.replace(data_subset(data, [data.frames[i].stem for i in idx]), handedness=other)
    _, theirs_info = initialise(load_hand(other, surface), sub, config, return_info=True)
    theirs = float(np.median([f["best_single_score"] for f in theirs_info["frames"]]))
    if not theirs < own:
        return None
    given = "given" if data.intrinsics.handedness is not None else "assumed"
    return (f"{data.source}/intrinsics.json: the fit takes a {data.handedness} hand ({given}), but a {other} hand "
            f"fits these frames better (initialisation score {theirs:.2f} against {own:.2f}, median of "
            f"{len(idx)} frames): if it is a {other} hand, set \"handedness\": \"{other}\"")
