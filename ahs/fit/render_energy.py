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

depth       ``R & H``: ``e = L (z_model - z_observed)`` (cm), robust kernel ``rho``
            (Cauchy, width ``sigma_depth``, the supplement's sigma_x by default),
            *truncated*: ``rho(min(e^2, tau^2))``.  Past ``tau`` a pixel costs a
            constant and pulls nothing (the two surfaces are not the same surface
            there: a finger in front of the palm in one image and not the other).
points      ``H & ~R`` (the rendering misses observed hand): the observed 3D point
            against its closest point on the posed tessellated surface (3 residuals,
            cm, the same robust kernel, not truncated: a missed finger must pull).
silhouette  ``R & ~H`` where the observed pixel is background (no depth, or farther
            than ``z_model + tau``): the model point seen there, projected, against
            the nearest observed hand pixel (a distance transform of the observed
            silhouette at full resolution; 2 residuals in units of ``sigma_px``).
            Pixels where the sensor sees something near the model's depth that is
            not labelled hand (the forearm past the segmentation cut) pull nothing.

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
independent points whatever the resolution, the same as the correspondence fit's
800 points per frame, so the priors keep their supplement weights.

Priors are the correspondence fitter's (:class:`ahs.fit.energy.Problem` with no data
points): core ARAP against the retargeted template, skeleton, core L2, pose prior and
joint limits, motion (keyframe-gap aware) and scale.  Per-frame instance meshes are
held at the fitted rest-pose offsets ``V_f - V_c`` (posed, they follow the bones).

Jacobian assembly (why it is fast)
----------------------------------
LBS is linear in the rest mesh: ``X_j = sum_b w_jb M_b(theta, kappa) [v_j; 1]``, so a
surface sample is ``q_t = sum_b M_b A_tb`` with ``A_tb = sum_j W_tj w_jb [v_j; 1]``
(T, B, 4), computed once per rest mesh.  A residual row with derivatives ``g_k`` with
respect to its triangle's vertices ``q_{t_k}`` then has
``d r / d theta = sum_b <sum_k g_k (x) A_{t_k b}, d M_b / d theta>``: one gather and
one small GEMM per frame instead of the (T, 3, n_pose) tessellation Jacobian.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy import ndimage

from ahs.fit import energy as en
from ahs.fit.data import flying_pixels
from ahs.fit.types import FitData, FitParams
from ahs.model import kinematics as kin
from ahs.sensor.camera import Intrinsics, ray_directions

__all__ = ["RenderEnergyConfig", "FrameTarget", "frame_targets", "RenderProblem", "RENDER_TERMS",
           "padded_rows"]

#: The render-and-compare data terms, in row order (priors follow, as in :data:`ahs.fit.energy.TERMS`).
RENDER_TERMS = ("depth", "points", "silhouette")
_PRIOR_TERMS = ("core", "skeleton", "l2", "prior", "motion", "scale")


@dataclass(frozen=True)
class RenderEnergyConfig:
    """Weights and widths of the render-and-compare energy.

    Attributes:
        stride: render every ``stride``-th pixel (rows and columns); 4 gives 160x120
            rays for a 640x480 sensor.
        level: limit-surface samples per patch edge of the rendered tessellation
            (3: 13,896 triangles, the level the fit's surfaces are written at).
        sigma_depth: robust kernel width of the depth and points terms, cm.
        kernel: "cauchy", "geman_mcclure" or "l2".
        truncation: depth residuals beyond this (cm) cost a constant, pull nothing.
        sigma_px: width of the silhouette term, pixels (full resolution).
        lambda_depth, lambda_points, lambda_silhouette: term weights.
        points_equivalent: each frame's data counts as this many independent points
            (see the module docstring); 0 disables the normalisation (weight 1 per pixel).
        energy: the shared priors' weights (:class:`ahs.fit.energy.EnergyConfig`; its
            data and normal weights are not used here).
    """

    stride: int = 4
    level: int = 3
    sigma_depth: float = 0.3
    kernel: str = "cauchy"
    truncation: float = 2.0
    sigma_px: float = 2.0
    lambda_depth: float = 1.0
    lambda_points: float = 1.0
    lambda_silhouette: float = 1.0
    points_equivalent: float = 800.0
    energy: en.EnergyConfig = field(default_factory=en.EnergyConfig)

    def __post_init__(self) -> None:
        if not 1 <= self.stride <= 64:
            raise ValueError(f"stride must be 1..64, got {self.stride}")
        if not 1 <= self.level <= 8:
            raise ValueError(f"level must be 1..8, got {self.level}")
        if self.kernel not in ("cauchy", "geman_mcclure", "l2"):
            raise ValueError(f"kernel must be 'cauchy', 'geman_mcclure' or 'l2', got {self.kernel!r}")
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
    """

    depth: np.ndarray
    hand: np.ndarray
    points: np.ndarray
    nearest: np.ndarray
    weight: float


def frame_targets(data: FitData, cfg: RenderEnergyConfig) -> list[FrameTarget]:
    """Observed depth, hand mask, points and silhouette distance maps of every frame."""
    intr, k = data.intrinsics, cfg.stride
    rays = ray_directions(intr, k)
    out = []
    for fr in data.frames:
        z = np.asarray(fr.depth, dtype=np.float64)
        full = np.asarray(fr.mask, dtype=bool) & (z > 0)
        full &= ~flying_pixels(z, full)
        zs = z[::k, ::k]
        hand = full[::k, ::k]
        n_obs = int(hand.sum())
        if full.any():
            _, ind = ndimage.distance_transform_edt(~full, return_indices=True)
            near = np.stack([ind[1][::k, ::k], ind[0][::k, ::k]], axis=-1).astype(np.float64)
        else:
            near = np.zeros(zs.shape + (2,))
        if cfg.points_equivalent > 0:
            w = cfg.points_equivalent / max(n_obs, 1)
        else:
            w = 1.0
        out.append(FrameTarget(zs, hand, rays * zs[..., None], near, float(w)))
    return out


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
    """Residual rows of one frame with their derivatives w.r.t. triangle vertices."""

    r: list = field(default_factory=list)  # (n,) residuals
    tv: list = field(default_factory=list)  # (n, 3) tessellation vertex ids
    g: list = field(default_factory=list)  # (n, 3, 3) d r / d q_k

    def add(self, r, tv, g) -> None:
        self.r.append(np.asarray(r, float))
        self.tv.append(np.asarray(tv, np.int64))
        self.g.append(np.asarray(g, float))

    def stack(self):
        if not self.r:
            return np.zeros(0), np.zeros((0, 3), np.int64), np.zeros((0, 3, 3))
        return np.concatenate(self.r), np.concatenate(self.tv), np.concatenate(self.g)


class RenderProblem:
    """Render-and-compare residuals and their Jacobian over (core, kappa, theta).

    The same ``evaluate(state, jacobian) / retract(state, delta)`` interface as
    :class:`ahs.fit.energy.Problem`, so :func:`ahs.fit.lm.levenberg_marquardt` runs it.

    Args:
        model: a HandModel.
        data: the frames.
        init: the starting parameters; their rest-pose instance offsets ``V_f - V_c``
            are held fixed.
        cfg: the energy.
        active: unknown blocks, a subset of ("core", "kappa", "theta").
        frame_gaps: video frames between consecutive keyframes (motion term).
        renderer: optional :class:`ahs.sensor.render.DepthRenderer` to reuse (its
            intrinsics and stride must match).
    """

    def __init__(self, model: Any, data: FitData, init: FitParams, cfg: RenderEnergyConfig,
                 active: tuple[str, ...] = ("core", "kappa", "theta"),
                 frame_gaps: np.ndarray | None = None, renderer: Any = None):
        from ahs.fit.correspondence import state_from_params
        from ahs.sensor.render import DepthRenderer

        bad = set(active) - {"core", "kappa", "theta"}
        if bad:
            raise ValueError(f"render refinement unknowns are core, kappa, theta; got {sorted(bad)}")
        self.model, self.cfg, self.data = model, cfg, data
        self.intr: Intrinsics = data.intrinsics
        self.F = data.n_frames
        self.L = cfg.energy.length_unit
        self.prior = en.Problem(model, np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int64), self.F,
                                cfg.energy, active=tuple(active), use_instances=False, frame_gaps=frame_gaps)
        self.layout = self.prior.layout
        self.tess = model.tessellation(cfg.level)
        self.Wc, self.Wv = padded_rows(self.tess.W)
        self.W = sp.csr_matrix(self.tess.W)
        st = state_from_params(init, np.zeros(0, np.int64), np.zeros((0, 2)), True, model)
        self.rest_delta = st.inst - st.core[None]  # (F, M, 3), held fixed
        self.targets = frame_targets(data, cfg)
        if renderer is None:
            renderer = DepthRenderer(self.intr, cfg.stride)
        self.renderer = renderer
        if tuple(renderer.shape) != self.intr.strided_shape(cfg.stride):
            raise ValueError("renderer resolution does not match the stride")
        self.weights = np.asarray(model.template.weights, dtype=np.float64)  # (M, B)
        self.B = self.weights.shape[1]
        self._cache: dict[int, tuple[bytes, Any]] = {}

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

    # -- geometry ---------------------------------------------------------------------
    def frame_mesh(self, state: en.State, f: int) -> tuple[np.ndarray, np.ndarray]:
        """Posed tessellation vertices q_f (T, 3) and the rest mesh V_f (M, 3) of frame f."""
        Vf = state.core + self.rest_delta[f]
        X = kin.pose_vertices(self.model.skeleton, self.weights, Vf, state.theta[f], state.kappa).points
        return np.asarray(self.W @ X), Vf

    def render_frame(self, state: en.State, f: int):
        """Rebuild the BVH for frame f and cast the rays (cached per frame and state)."""
        key = np.concatenate([state.core.ravel(), state.kappa, state.theta[f]]).tobytes()
        hit = self._cache.get(f)
        if hit is not None and hit[0] == key:
            return hit[1]
        q, Vf = self.frame_mesh(state, f)
        r = self.renderer
        if "hand" not in r.names:
            r.add_mesh("hand", q, self.tess.triangles)
        else:
            r.set_vertices("hand", q, rebuild=True)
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
        if assignment is None:
            q, Vf, vj = self.render_frame(state, f)
            assignment = self._assign(f, q, vj)
            depth_rows = (assignment["d_ray"], vj.depth[assignment["d_sel"]],
                          vj.d_vertices[assignment["d_sel"]])
        else:
            q, Vf = self.frame_mesh(state, f)
            depth_rows = self._depth_fixed(q, assignment)
        w = tg.weight
        rows = _Rows()
        terms = {}
        # -- depth: truncated robust residuals on pixels both images call hand.
        ray, zm, dz = depth_rows
        if len(ray):
            zo = tg.depth.ravel()[ray]
            e = L * (zm - zo)
            s = e * e
            tau2 = cfg.truncation ** 2
            inside = s < tau2
            rho, g, dg = en.robust_kernel(np.minimum(s, tau2), cfg.sigma_depth, cfg.kernel)
            sw = np.sqrt(w * cfg.lambda_depth)
            r = np.where(inside, sw * g * e, sw * np.sqrt(rho))
            dr_de = np.where(inside, sw * (g + 2.0 * dg * s), 0.0)
            rows.add(r, self.tess.triangles[assignment["d_tri"]], (dr_de * L)[:, None, None] * dz)
            terms["depth"] = float(r @ r)
        else:
            terms["depth"] = 0.0
        # -- points: observed hand the rendering misses, against the closest surface point.
        pt, ptri, pbary = assignment["p_pts"], assignment["p_tri"], assignment["p_bary"]
        if len(pt):
            tv = self.tess.triangles[ptri]
            c = np.einsum("nk,nkd->nd", pbary, q[tv])
            e = L * (pt - c)
            s = np.sum(e * e, axis=1)
            rho, g, dg = en.robust_kernel(s, cfg.sigma_depth, cfg.kernel)
            sw = np.sqrt(w * cfg.lambda_points)
            r = sw * g[:, None] * e  # (n, 3)
            Mrob = sw * (g[:, None, None] * np.eye(3) + 2.0 * dg[:, None, None] * e[:, :, None] * e[:, None, :])
            # d r_i / d q_k = -L Mrob[i, :] b_k
            G = -L * Mrob[:, :, None, :] * pbary[:, None, :, None]  # (n, 3 rows, 3 verts, 3)
            rows.add(r.ravel(), np.repeat(tv, 3, axis=0), G.reshape(-1, 3, 3))
            terms["points"] = float(np.sum(r * r))
        else:
            terms["points"] = 0.0
        # -- silhouette: model pixels over observed background, against the nearest hand pixel.
        stri, sbary, starget = assignment["s_tri"], assignment["s_bary"], assignment["s_target"]
        if len(stri):
            tv = self.tess.triangles[stri]
            h = np.einsum("nk,nkd->nd", sbary, q[tv])
            z = h[:, 2]
            fx, fy = self.intr.fx, self.intr.fy
            uv = np.stack([fx * h[:, 0] / z + self.intr.cx, fy * h[:, 1] / z + self.intr.cy], axis=1)
            sw = np.sqrt(w * cfg.lambda_silhouette) / cfg.sigma_px
            r = sw * (uv - starget)
            P = np.zeros((len(z), 2, 3))
            P[:, 0, 0] = fx / z
            P[:, 0, 2] = -fx * h[:, 0] / (z * z)
            P[:, 1, 1] = fy / z
            P[:, 1, 2] = -fy * h[:, 1] / (z * z)
            G = sw * P[:, :, None, :] * sbary[:, None, :, None]  # (n, 2, 3, 3)
            rows.add(r.ravel(), np.repeat(tv, 2, axis=0), G.reshape(-1, 3, 3))
            terms["silhouette"] = float(np.sum(r * r))
        else:
            terms["silhouette"] = 0.0
        return rows.stack(), terms, assignment

    def _assign(self, f: int, q: np.ndarray, vj: Any) -> dict:
        """Which pixel feeds which term, from a fresh render of frame f."""
        import igl

        tg, cfg = self.targets[f], self.cfg
        n_rays = tg.hand.size
        hand = tg.hand.ravel()
        zo = tg.depth.ravel()
        rendered = np.zeros(n_rays, bool)
        rendered[vj.ray] = True
        both = hand[vj.ray]
        d_sel = np.flatnonzero(both)
        # Points the rendering misses.
        miss = np.flatnonzero(hand & ~rendered)
        pts = tg.points.reshape(-1, 3)[miss]
        if len(pts):
            _, I, C = igl.point_mesh_squared_distance(pts, q, self.tess.triangles.astype(np.int64))
            I = np.asarray(I, dtype=np.int64).ravel()
            tv = self.tess.triangles[I]
            bary = _barycentric(np.asarray(C), q[tv])
        else:
            I = np.zeros(0, np.int64)
            bary = np.zeros((0, 3))
        # Model over observed background (or over something far behind it).
        over = ~both
        zr = vj.depth
        zo_r = zo[vj.ray]
        tau_m = cfg.truncation / self.L
        background = (zo_r <= 0) | (zo_r > zr + tau_m)
        s_sel = np.flatnonzero(over & background)
        target = tg.nearest.reshape(-1, 2)[vj.ray[s_sel]]
        return {
            "d_ray": vj.ray[d_sel], "d_sel": d_sel, "d_tri": vj.triangle[d_sel],
            "p_pts": pts, "p_tri": I, "p_bary": bary,
            "s_tri": vj.triangle[s_sel], "s_bary": vj.bary[s_sel], "s_target": target,
            "n_rendered": int(len(vj.ray)), "n_observed": int(hand.sum()),
        }

    def _depth_fixed(self, q: np.ndarray, a: dict):
        """Depth and d depth / d q of the assignment's pixels on their fixed triangles (numpy)."""
        ray, tri = a["d_ray"], a["d_tri"]
        if len(ray) == 0:
            return ray, np.zeros(0), np.zeros((0, 3, 3))
        d = ray_directions(self.intr, self.cfg.stride).reshape(-1, 3)[ray]
        p = q[self.tess.triangles[tri]]  # (n, 3, 3)
        nrm = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        nd = np.sum(nrm * d, axis=1)
        t = np.sum(nrm * p[:, 0], axis=1) / nd
        h = t[:, None] * d
        bary = _barycentric(h, p)
        nu = nrm / np.linalg.norm(nrm, axis=1, keepdims=True)
        g = bary[:, :, None] * (nu / np.sum(nu * d, axis=1, keepdims=True))[:, None, :]
        return ray, t, g

    # -- the whole energy -----------------------------------------------------------------
    def evaluate(self, state: en.State, jacobian: bool = True, assignments: list | None = None) -> dict:
        """Residuals (and Jacobian) of the data terms of every frame and the priors.

        Returns:
            dict with "r" (R,), "terms", "energy", "assignments" (per frame), "stats"
            and, with ``jacobian``, "J" (csr (R, n)).
        """
        pe = self.prior.evaluate(state, jacobian)
        lay = self.layout
        n = lay.n
        rs, blocks = [], []
        terms = {t: 0.0 for t in RENDER_TERMS}
        out_assign = []
        stats = {"n_depth": 0, "n_points": 0, "n_silhouette": 0}
        for f in range(self.F):
            (r, tv, g), tf, a = self.frame_rows(state, f, None if assignments is None else assignments[f])
            out_assign.append(a)
            for k in RENDER_TERMS:
                terms[k] += tf[k]
            stats["n_depth"] += len(a["d_ray"])
            stats["n_points"] += len(a["p_pts"])
            stats["n_silhouette"] += len(a["s_tri"])
            rs.append(r)
            if jacobian:
                blocks.append(self._frame_jacobian(state, f, tv, g, n))
        prior_terms = {t: pe["terms"][t] for t in _PRIOR_TERMS}
        rs.append(pe["r"])
        r_all = np.concatenate(rs)
        out = {"r": r_all, "terms": {**terms, **prior_terms}, "energy": float(r_all @ r_all),
               "assignments": out_assign, "stats": stats}
        if jacobian:
            blocks.append(pe["J"])
            out["J"] = sp.vstack(blocks, format="csr")
        return out

    def _frame_jacobian(self, state: en.State, f: int, tv: np.ndarray, g: np.ndarray, n_cols: int) -> sp.csr_matrix:
        """(rows, n) Jacobian of frame f's rows from their d r / d q (see the module docstring)."""
        lay = self.layout
        nr = len(tv)
        if nr == 0:
            return sp.csr_matrix((0, n_cols))
        Vf = state.core + self.rest_delta[f]
        M, dMt, dMk = kin._skinning(self.model.skeleton, state.theta[f], state.kappa, True)
        cols, vals = [], []
        need_A = "theta" in lay.offsets or "kappa" in lay.offsets
        if need_A:
            # E[n, b, i, j] = sum_k g[n, k, i] A[t_k, b, j]; A_tb = sum_j W_tj w_jb [v_j; 1].
            E = np.zeros((nr, self.B, 3, 4))
            Vh = np.concatenate([Vf, np.ones((len(Vf), 1))], axis=1)
            for k in range(3):
                Ak = self._rows_A(tv[:, k], Vh)  # (n, B, 4)
                E += g[:, k, None, :, None] * Ak[:, :, None, :]
            Ef = E.reshape(nr, -1)
            if "theta" in lay.offsets:
                P = dMt.shape[1]
                cols.append(np.broadcast_to(lay.offsets["theta"] + f * P + np.arange(P), (nr, P)))
                vals.append(Ef @ dMt.transpose(0, 2, 3, 1).reshape(-1, P))
            if "kappa" in lay.offsets:
                S = dMk.shape[1]
                cols.append(np.broadcast_to(lay.offsets["kappa"] + np.arange(S), (nr, S)))
                vals.append(Ef @ dMk.transpose(0, 2, 3, 1).reshape(-1, S))
        if "core" in lay.offsets:
            # d r / d v_j = sum_k g_k^T W[t_k, j] R_j, R_j = sum_b w_jb M_b[:, :3].
            R = np.einsum("mb,bij->mij", self.weights, M[:, :, :3])
            K = self.Wc.shape[1]
            c = self.Wc[tv]  # (n, 3, K)
            wv = self.Wv[tv]  # (n, 3, K)
            gR = np.einsum("nki,nksij->nksj", g, R[c])  # (n, 3, K, 3)
            v = (wv[..., None] * gR).reshape(nr, 3 * K * 3)
            cc = (lay.offsets["core"] + 3 * c[..., None] + np.arange(3)).reshape(nr, 3 * K * 3)
            cols.append(cc)
            vals.append(v)
        cc = np.concatenate(cols, axis=1)
        vv = np.concatenate(vals, axis=1)
        width = cc.shape[1]
        return sp.csr_matrix((vv.ravel(), cc.ravel(), np.arange(nr + 1, dtype=np.int64) * width),
                             shape=(nr, n_cols))

    def _rows_A(self, t: np.ndarray, Vh: np.ndarray) -> np.ndarray:
        """A_tb (n, B, 4) for tessellation vertices t, from the padded rows of W."""
        c = self.Wc[t]  # (n, K)
        wv = self.Wv[t]
        # sum_s W[t, s] w[c_s, b] Vh[c_s, j]
        return np.einsum("ns,nsb,nsj->nbj", wv, self.weights[c], Vh[c], optimize=True)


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
