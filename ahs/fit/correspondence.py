"""The paper's fitter: lifted Levenberg-Marquardt over shape, pose and correspondences.

Taylor et al. CVPR 2014 (sec. 4) optimise the core mesh, the bone-length scales, the
per-frame poses, the per-frame instance meshes *and* a continuous surface
correspondence ``(face, u, v)`` for every data point jointly, with LM on the
energy of :mod:`ahs.fit.energy`.  The correspondences are "lifted" unknowns: they
move inside each LM step (their 2 columns per point are eliminated by a Schur
complement, :mod:`ahs.fit.lm`) and the step is applied by walking on the limit
surface across patch edges (:func:`ahs.model.loop.walk`) - no ICP alternation
(also Taylor et al. CVPR 2016; Cashman & Fitzgibbon, PAMI 2013).

Schedule (:class:`CorrespondenceConfig.stages`): stage "pose" moves only the poses
and the correspondences (the shape is far from identifiable while the pose is
wrong); stage "shape" moves everything.  kappa is not in the default first stage:
with the core mesh held fixed, changing kappa moves the joints inside the mesh
instead of scaling it (the core is the user's rest mesh, already at the user's
bone lengths), so the global scale is only fitted together with the core; a stage
may still list "kappa".

Correspondences start at the closest point of the tessellated limit surface of the
initial posed instance mesh (:func:`ahs.model.closest.closest_correspondences` on
:func:`ahs.model.loop.tessellate`), mapped back to (face, uv) exactly: triangle
``t`` of a tessellation at level ``n`` lies in face ``t // n^2`` and its corners are
grid points of that face, so the barycentrics of the closest point give its (u, v)
in that face.  A few Gauss-Newton projection steps on the true limit surface
(``tangent_to_uv`` + ``walk``) then remove the tessellation error.

Optional trust region (``max_uv_step``, off by default): each point's (du, dv) step
is scaled to at most that many patch-parameter units before it is tried (LM's gain
ratio uses the clipped step).  Measured: it slowed convergence on every synthetic
problem we tried, so it is off.

Re-projection: the walk moves a correspondence continuously, so a point whose
initial correspondence landed on the wrong finger cannot jump the gap and, under
the saturating Cauchy kernel, stops pulling; and the linearised slide of a point
beyond the model's silhouette is poor.  After every accepted LM step the points
whose data residual exceeds ``reproject_sigmas * sigma_x`` (default 0: every point)
are projected again to the closest point of the current surface, and the new
correspondence is kept only where it lowers that point's own data + normal energy
(no other term depends on it), so the energy still decreases monotonically.
``reproject_sigmas = inf`` switches this off (pure lifting).  Measured on 2-frame
x 200-point synthetic problems (10 degrees, 1 cm), energy after 12 LM iterations,
seeds 3 / 7 / 11: lifting + re-projection of every point (the default) 8.5 / 1.8 /
15.2; ICP 93.0 / 145.1 / 9.5; lifting with re-projection only above 3 sigma and a
0.25 trust region 29.2 / 119.0 / 89.1.  Pure lifting (no re-projection) was far
slower still on seed 11 (pose stage: 608 after 7 iterations, ICP 46 after 6).

Baseline (``method="icp"``): the same energy and stages, but the correspondences are
fixed during LM: closest points (as above) -> ``icp_inner_iterations`` LM
iterations on the other unknowns -> closest points again, until the stage's
iteration budget is used.  Both record the energy per term and the wall time of every
LM iteration in :attr:`FitOutcome.history`.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from ahs.config import to_dict
from ahs.fit import energy as en
from ahs.fit.data_terms import Silhouettes, robust_kernel
from ahs.fit import forked
from ahs.fit.lm import LMConfig, minimise
from ahs.fit.stopping import stopped_moving
from ahs.fit.types import FitData, FitOutcome, FitParams
from ahs.model import kinematics as kin
from ahs.model import loop
from ahs.model.closest import closest_correspondences, project_to_surface
from ahs.progress import print_progress

__all__ = ["Stage", "CorrespondenceConfig", "CorrespondenceFitter", "state_from_params", "params_from_state"]


@dataclass(frozen=True)
class Stage:
    """One stage of the schedule: which unknown blocks move, for how many LM iterations,
    on how many points per frame (``points``, an evenly spread subset of each
    frame's points; 0 = all of them), and whether the model-to-data silhouette term
    (``EnergyConfig.lambda_m2d``) is on in it (``silhouette``)."""

    name: str
    unknowns: tuple[str, ...]
    max_iterations: int
    points: int = 0
    silhouette: bool = True


#: The pose stage fits 200 points per frame: a pose has 63 unknowns per frame, and a
#: quarter of the points costs a quarter of the time.  Measured on the 15-frame,
#: 800-point fit of template-simulator subject 104 (see :class:`CorrespondenceConfig`).
_DEFAULT_STAGES = (
    Stage("pose", ("theta", "corr"), 20, points=200),
    Stage("shape", ("core", "kappa", "theta", "inst", "corr"), 60),
)


@dataclass(frozen=True)
class CorrespondenceConfig:
    """Settings of :class:`CorrespondenceFitter`.

    Attributes:
        energy: the energy.
        stages: the schedule (``corr`` in ``unknowns`` is ignored by the ICP baseline,
            which never moves correspondences inside LM).
        method: "lifted" (the paper) or "icp" (closest-point alternation baseline).
        use_instances: per-frame instance meshes (else every frame uses the core).
        time_budget_s: wall-clock budget of the whole fit.
        tessellation_level: segments per control edge of the closest-point mesh.
        projection_steps: Gauss-Newton refinements of each closest point on the limit surface.
        icp_inner_iterations: LM iterations between closest-point updates (ICP only).
        linear_solver: "auto", "splu" or "cg" (see :mod:`ahs.fit.lm`).
        ftol: relative-decrease stopping tolerance of each stage.
        max_uv_step: per-point trust region of the correspondence step, in patch
            parameters (a patch is the unit triangle); inf = none.
        reproject_sigmas: re-project correspondences whose data residual exceeds this
            many sigma_x after each accepted step (lifted only; inf = never).
        screen_factor: before the first stage that moves the shape (core, kappa or
            inst), frames that the pose stage left badly posed are set aside: a frame
            whose mean point-to-model distance exceeds ``screen_factor`` times the
            median over frames (or, with the silhouette term on, whose model overflows
            the observed mask by more than ``screen_factor**2`` times the median mean
            squared pixel distance) fits no shape.  One mis-posed frame otherwise pulls
            the shape towards whatever explains it (a side view with a finger on the
            wrong side, measured: 5 of 10 quickstart frames 3-4 mm off after the pose
            stage).  At most ``screen_max_fraction`` of the frames, the worst, are set
            aside; 0 = off (the paper), the default: measured on the training subjects
            at 2 it set aside no frame of one (half its frames were off, which lifts the
            median) and 3 of 10 of the other, whose rest error rose from 0.68 to 0.75 mm.
        repose_iterations: after the shape stages, LM iterations of a last pose stage
            (theta, corr) over every frame with the shape fixed, when frames were set
            aside, so that their poses are fitted to the final shape.
        pose_hypotheses: with the silhouette term on (``EnergyConfig.lambda_m2d``),
            the first stage that moves only poses runs twice from the same start,
            with and without the silhouette term, and each frame keeps the result
            whose own energy (:meth:`ahs.fit.energy.Problem.frame_energies`, the
            silhouette term on) is lower.  The silhouette pulls a finger that lies
            outside the mask towards the nearest mask pixel, which is right for a
            side view (it keeps the little finger from lying over the ring finger's
            points) and wrong for a curled finger that starts outside a fist (it is
            dragged onto the palm): measured on training subjects, the silhouette
            in the pose stage took reference subject 105's little finger from +11.7
            to +3.5 mm but template-simulator subject 100's posed error from 0.47 to
            1.20 mm (one fist frame 5 mm off); without it in the pose stage, and
            with it only in a second pose stage after the first, the little finger
            stayed at +11.5 mm.  Each hypothesis is a local minimum of the same
            objective, so the lower energy chooses.  Costs a second pose stage.
        parallel_hypotheses: run the second pose hypothesis in a forked child process
            while the first runs here, one core each (:mod:`ahs.fit.forked`; where fork
            is unavailable or one core is usable, one after the other).  The result
            is the same either way.
        stop_move_mm: a stage stops when, for ``stop_patience`` accepted LM steps in a
            row, no core vertex or rest joint moved by this much, nor the posed
            joints of the median frame (mm; 0 = off): what the user takes away
            stopped changing.  Measured on a 15-frame, 800-point fit (template
            simulator, subject 104): the rest model was within 0.003 mm of its final
            error after 8 of 28 accepted shape steps, later steps moving it by
            0.01-0.2 mm each; ``ftol`` alone ran the stage on for 20 more steps.
        stop_patience: see ``stop_move_mm``.
        mu_min: LM's damping floor (:class:`ahs.fit.lm.LMConfig`).  Without one, a
            long run of good steps drove mu to 1e-13, and the first rejected step cost
            up to 9 wasted iterations of doubling.
    """

    energy: en.EnergyConfig = en.EnergyConfig()
    stages: tuple[Stage, ...] = _DEFAULT_STAGES
    method: str = "lifted"
    use_instances: bool = True
    time_budget_s: float = math.inf
    tessellation_level: int = 4
    projection_steps: int = 3
    icp_inner_iterations: int = 1
    linear_solver: str = "auto"
    ftol: float = 1e-5
    reproject_sigmas: float = 0.0
    max_uv_step: float = math.inf
    screen_factor: float = 0.0
    screen_max_fraction: float = 0.5
    repose_iterations: int = 15
    pose_hypotheses: bool = True
    parallel_hypotheses: bool = True
    stop_move_mm: float = 0.1
    stop_patience: int = 2
    mu_min: float = 1e-6

    def __post_init__(self) -> None:
        if self.method not in ("lifted", "icp"):
            raise ValueError("method must be 'lifted' or 'icp'")
        if not self.screen_factor >= 0 or not 0 <= self.screen_max_fraction < 1 or self.repose_iterations < 0:
            raise ValueError("screen_factor must be >= 0, screen_max_fraction in [0, 1), repose_iterations >= 0")
        for s in self.stages:
            bad = set(s.unknowns) - set(en.BLOCKS)
            if bad:
                raise ValueError(f"stage {s.name!r}: unknown blocks {sorted(bad)}")


# --------------------------------------------------------------------------- #
# Fitter
# --------------------------------------------------------------------------- #


def _blend(model: Any, core: np.ndarray, theta: np.ndarray, kappa: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Posed core (M, 3) and the per-vertex linear part A_i (M, 3, 3) of the skinning."""
    p = kin.pose_vertices(model.skeleton, model.template.weights, core, theta, kappa, jacobian=True)
    return p.points, p.d_vertices


def state_from_params(params: FitParams, face_idx: np.ndarray, uv: np.ndarray, use_instances: bool,
                      model: Any = None) -> en.State:
    """The LM state of :class:`FitParams`.

    ``FitParams.instance`` holds posed-space offsets (:mod:`ahs.fit.types`: posed
    instance = P(core) + offset); the state holds rest-pose instance meshes V_f with
    P(V_f) = P(core) + offset.  LBS is affine per vertex (P_i(v) = A_i v + b_i), so
    V_f = core + A_i^-1 offset_i exactly.  ``model`` is needed when offsets are non-zero.
    """
    core = np.array(params.core, dtype=np.float64)
    kappa = np.array(params.kappa, float)
    theta = np.array(params.theta, float)
    inst = None
    if use_instances:
        off = np.asarray(params.instance, dtype=np.float64)
        inst = np.repeat(core[None], len(theta), axis=0)
        for f in range(len(theta)):
            if np.any(off[f]):
                if model is None:
                    raise ValueError("model is needed to convert non-zero instance offsets")
                _, A = _blend(model, core, theta[f], kappa)
                inst[f] += np.linalg.solve(A, off[f][:, :, None])[:, :, 0]
    return en.State(core, kappa, theta, inst, np.asarray(face_idx, np.int64), np.asarray(uv, float))


def params_from_state(state: en.State, model: Any = None) -> FitParams:
    """:class:`FitParams` of a state (instance offsets in posed space, see :func:`state_from_params`)."""
    F = len(state.theta)
    inst = np.zeros((F,) + state.core.shape)
    if state.inst is not None:
        for f in range(F):
            d = state.inst[f] - state.core
            if np.any(d):
                if model is None:
                    raise ValueError("model is needed to convert instance meshes")
                _, A = _blend(model, state.core, state.theta[f], state.kappa)
                inst[f] = np.einsum("mij,mj->mi", A, d)
    return FitParams(core=state.core.copy(), kappa=state.kappa.copy(), theta=state.theta.copy(), instance=inst)


def stage_points(frame_of: np.ndarray, keep: np.ndarray, points: int) -> np.ndarray:
    """Indices of the points a stage fits: those of the frames in ``keep`` (F,) bool,
    at most ``points`` per frame (0: all), evenly spread over each frame's list.

    Args:
        frame_of: (N,) frame of each point, grouped by frame.
    """
    idx = np.flatnonzero(keep[frame_of])
    if points <= 0:
        return idx
    out = []
    for f in np.unique(frame_of[idx]):
        fi = idx[frame_of[idx] == f]
        if len(fi) > points:
            fi = fi[np.unique(np.round(np.linspace(0, len(fi) - 1, points)).astype(np.int64))]
        out.append(fi)
    return np.concatenate(out) if out else idx


def _add_lm_timings(timings: dict[str, float], stage: str, res: Any) -> None:
    """A stage's LM time split: ``stage_<name>_evaluate_s`` (residuals and Jacobians),
    ``_solve_s`` (the damped system), ``_reproject_s`` (closest-point re-projection
    after accepted steps); the iterations are the stage's entries of the history."""
    for key, part in (("evaluate", "evaluate"), ("solve", "solve"), ("reproject", "post_step")):
        timings[f"stage_{stage}_{key}_s"] = float(res.timings.get(part, 0.0))


def _jsonable(entry: dict) -> dict:
    out = {}
    for k, v in entry.items():
        if isinstance(v, dict):
            out[k] = {kk: float(vv) for kk, vv in v.items()}
        elif isinstance(v, (bool, np.bool_)):
            out[k] = bool(v)
        elif isinstance(v, (int, np.integer)):
            out[k] = int(v)
        elif isinstance(v, (float, np.floating)):
            out[k] = float(v) if math.isfinite(v) else None
        else:
            out[k] = v
    return out


class CorrespondenceFitter:
    """Lifted LM (the paper) or its ICP baseline; implements :class:`ahs.fit.types.Fitter`.

    Args:
        config: the settings.
        callback: called with each LM history entry (default: one line on stderr;
            None for silence).
    """

    name = "correspondence"

    def __init__(self, config: CorrespondenceConfig = CorrespondenceConfig(),
                 callback: Callable[[dict], None] | None = print_progress):
        self.config = config
        self.callback = callback

    def _correspondences(self, model, prob_points, frame_of, F, state: en.State):
        cfg = self.config
        tess = model.tessellation(cfg.tessellation_level)
        fi = np.zeros(len(prob_points), np.int64)
        uv = np.zeros((len(prob_points), 2))
        for f in range(F):
            idx = np.flatnonzero(frame_of == f)
            if len(idx) == 0:
                continue
            X = kin.pose_vertices(model.skeleton, model.template.weights, state.instance_mesh(f),
                                  state.theta[f], state.kappa).points
            a, b, _ = closest_correspondences(model.patches, tess, X, prob_points[idx])
            fi[idx], uv[idx] = project_to_surface(model.patches, X, prob_points[idx], a, b, cfg.projection_steps)
        return fi, uv

    def _refresh(self, model, state: en.State, stale: np.ndarray, pts, frame_of, F) -> en.State:
        """``state`` with the points ``stale`` (indices) started afresh from closest
        points on its surface."""
        if not len(stale):
            return state
        fi_s, uv_s = self._correspondences(model, pts[stale], frame_of[stale], F, state)
        fi, uv = state.face_idx.copy(), state.uv.copy()
        fi[stale], uv[stale] = fi_s, uv_s
        return state.replace(face_idx=fi, uv=uv)

    def _reprojector(self, model, prob: en.Problem, pts, nrm, frame_of, F):
        cfg = self.config
        ecfg = cfg.energy
        thr = (cfg.reproject_sigmas * ecfg.sigma_x) ** 2
        if not math.isfinite(thr):
            return None
        tess = model.tessellation(cfg.tessellation_level)
        L = ecfg.length_unit

        def point_energy(S: loop.SurfacePoints, idx):
            e2 = np.sum((L * (pts[idx] - S.positions)) ** 2, axis=1)
            rho, _, _ = robust_kernel(e2, ecfg.sigma_x, ecfg.kernel)
            return ecfg.lambda_data * rho + ecfg.lambda_norm * np.sum((nrm[idx] - S.normals) ** 2, axis=1), e2

        def post(state: en.State) -> en.State:
            fi, uv = state.face_idx.copy(), state.uv.copy()
            changed = 0
            for f in range(F):
                idx = prob.frame_slices[f]
                if len(idx) == 0:
                    continue
                X = kin.pose_vertices(model.skeleton, model.template.weights, state.instance_mesh(f),
                                      state.theta[f], state.kappa).points
                coef = loop.patch_coefficients(model.patches, X)
                E_old, e2 = point_energy(loop.evaluate_coefficients(model.patches, fi[idx], uv[idx], coef), idx)
                bad = idx[e2 > thr]
                if len(bad) == 0:
                    continue
                a, b, _ = closest_correspondences(model.patches, tess, X, pts[bad])
                a, b, S_new = project_to_surface(model.patches, X, pts[bad], a, b, cfg.projection_steps,
                                                 coef=coef, surface=True)
                E_new, _ = point_energy(S_new, bad)
                better = E_new < E_old[e2 > thr]
                fi[bad[better]] = a[better]
                uv[bad[better]] = b[better]
                changed += int(better.sum())
            self._n_reprojected += changed
            return state.replace(face_idx=fi, uv=uv) if changed else state

        return post

    def _lifted_stage(self, model: Any, stage: Stage, state: en.State, pts: np.ndarray, nrm: np.ndarray,
                      frame_of: np.ndarray, keep: np.ndarray, F: int, gaps: np.ndarray,
                      sil: Silhouettes | None, left: float, cb: Callable, it0: int) -> tuple[en.State, Any]:
        """One lifted LM stage on the points of the frames in ``keep`` (F,) bool (at most
        ``stage.points`` per frame); the correspondences of the other points are carried
        through unchanged, and marked stale in ``self._fresh``: a later stage that uses
        them starts them from closest points on the surface it starts from."""
        cfg = self.config
        idx = stage_points(frame_of, keep, stage.points)
        state = self._refresh(model, state, idx[~self._fresh[idx]], pts, frame_of, F)
        self._fresh[:] = False
        self._fresh[idx] = True
        sub = state.replace(face_idx=state.face_idx[idx], uv=state.uv[idx])
        s_sil = None if sil is None else dataclasses.replace(sil, usable=sil.usable & keep)
        prob = en.Problem(model, pts[idx], nrm[idx], frame_of[idx], F, cfg.energy, stage.unknowns, cfg.use_instances,
                          gaps, s_sil, max_uv_step=cfg.max_uv_step)
        lm_cfg = LMConfig(max_iterations=stage.max_iterations, time_budget_s=left, ftol=cfg.ftol,
                          linear_solver=cfg.linear_solver, mu_min=cfg.mu_min, patience=cfg.stop_patience)
        post = self._reprojector(model, prob, pts[idx], nrm[idx], frame_of[idx], F)
        res = minimise(prob, sub, lm_cfg, callback=cb, iteration_offset=it0,
                       extra={"stage": stage.name, "method": "lifted"}, post_step=post,
                       converged=stopped_moving(model, cfg.stop_move_mm * 1e-3))
        fi, uv = state.face_idx.copy(), state.uv.copy()
        fi[idx], uv[idx] = res.state.face_idx, res.state.uv
        return res.state.replace(face_idx=fi, uv=uv), res

    def _pose_hypotheses(self, model: Any, stage: Stage, state: en.State, pts: np.ndarray, nrm: np.ndarray,
                         frame_of: np.ndarray, keep: np.ndarray, F: int, gaps: np.ndarray, sil: Silhouettes,
                         left: float, cb: Callable, it0: int) -> tuple[en.State, Any, np.ndarray]:
        """A pose-only stage run with and without the silhouette term from ``state``;
        each frame keeps the poses and correspondences of the run with the lower
        :meth:`ahs.fit.energy.Problem.frame_energies` (silhouette on)
        (:attr:`CorrespondenceConfig.pose_hypotheses`).  Returns (state, the LM
        result of the silhouette run with both runs' iterations, (F,) bool: frames
        that kept the silhouette run)."""
        cfg = self.config
        t = time.perf_counter()
        fresh0 = self._fresh.copy()
        # Its own stage name in the history: its energies leave the silhouette out.
        stage_b = dataclasses.replace(stage, name=stage.name + ":no_silhouette")

        def run_b(left_b: float, it_b: int, cb_b: Callable) -> tuple[en.State, Any, int]:
            n0 = self._n_reprojected
            b, res_b = self._lifted_stage(model, stage_b, state, pts, nrm, frame_of, keep, F, gaps, None, left_b,
                                          cb_b, it_b)
            return b, res_b, self._n_reprojected - n0

        def run_a() -> tuple[en.State, Any]:
            return self._lifted_stage(model, stage, state, pts, nrm, frame_of, keep, F, gaps, sil, left, cb, it0)

        if cfg.parallel_hypotheses:
            (a, res_a), out_b, ok = forked.side_by_side(run_a, run_b, left, it0, lambda e: None)
        else:
            (a, res_a), out_b, ok = run_a(), None, False
        if not ok:
            self._fresh[:] = fresh0  # b starts where a started; it leaves the marks a left
            b, res_b, _ = run_b(left - (time.perf_counter() - t), it0 + res_a.iterations, cb)
        else:  # the child's marks were its own: a's (the same points) stand
            b, res_b, n_b = out_b
            self._n_reprojected += n_b
            for e in res_b.history:  # the child's iterations, numbered after the first run's
                cb({**e, "iteration": e["iteration"] + res_a.iterations})
        idx = stage_points(frame_of, keep, stage.points)
        prob = en.Problem(model, pts[idx], nrm[idx], frame_of[idx], F, cfg.energy, (), cfg.use_instances, gaps, sil)

        def sub(s: en.State) -> en.State:
            return s.replace(face_idx=s.face_idx[idx], uv=s.uv[idx])

        ea, eb = prob.frame_energies(sub(a)), prob.frame_energies(sub(b))
        use_a = ea <= eb
        theta = np.where(use_a[:, None], a.theta, b.theta)
        pa = use_a[frame_of]
        fi = np.where(pa, a.face_idx, b.face_idx)
        uv = np.where(pa[:, None], a.uv, b.uv)
        tm = {k: res_a.timings.get(k, 0.0) + res_b.timings.get(k, 0.0) for k in {*res_a.timings, *res_b.timings}}
        res = dataclasses.replace(res_a, iterations=res_a.iterations + res_b.iterations,
                                  n_accepted=res_a.n_accepted + res_b.n_accepted, timings=tm)
        return a.replace(theta=theta, face_idx=fi, uv=uv), res, use_a

    def _screen(self, model: Any, pts: np.ndarray, nrm: np.ndarray, frame_of: np.ndarray, F: int,
                gaps: np.ndarray, state: en.State, sil: Silhouettes | None) -> tuple[np.ndarray, dict[str, Any]]:
        """Which frames may fit the shape (:attr:`CorrespondenceConfig.screen_factor`):
        (F,) bool, and what was measured (per-frame mean point-to-model distance in mm,
        and mean squared silhouette overflow in px^2 where the silhouettes are on)."""
        cfg = self.config
        prob = en.Problem(model, pts, nrm, frame_of, F, cfg.energy, (), cfg.use_instances, gaps, sil)
        d = np.linalg.norm(pts - prob.surface_points(state), axis=1) * 1e3
        d_f = np.array([d[frame_of == f].mean() if np.any(frame_of == f) else 0.0 for f in range(F)])
        score = d_f / max(float(np.median(d_f)), 1e-9)
        info: dict[str, Any] = {"point_distance_mm": d_f.tolist()}
        if sil is not None and cfg.energy.lambda_m2d > 0:
            ev = prob.evaluate(state, False)
            r = ev["r"][ev["term_rows"]["m2d"]].reshape(F, -1)
            o_f = (r * r).sum(axis=1) / cfg.energy.lambda_m2d
            info["overflow_px2"] = o_f.tolist()
            score = np.maximum(score, np.sqrt(o_f / max(float(np.median(o_f)), 1.0)))
        bad = score > cfg.screen_factor
        n_max = int(cfg.screen_max_fraction * F)
        if bad.sum() > n_max:
            bad = np.zeros(F, bool)
            bad[np.argsort(-score)[:n_max]] = True
        info["score"] = score.tolist()
        return ~bad, info

    def fit(self, model: Any, data: FitData, init: FitParams) -> FitOutcome:
        cfg = self.config
        t0 = time.perf_counter()
        pts = np.concatenate([fr.points for fr in data.frames]).astype(np.float64)
        nrm = np.concatenate([fr.normals for fr in data.frames]).astype(np.float64)
        frame_of = np.concatenate([np.full(len(fr.points), f) for f, fr in enumerate(data.frames)]).astype(np.int64)
        F = data.n_frames
        from ahs.fit.data import motion_gaps

        gaps = motion_gaps(data)
        if init.theta.shape[0] != F:
            raise ValueError(f"init has {init.theta.shape[0]} poses for {F} frames")
        state = state_from_params(init, np.zeros(len(pts), np.int64), np.zeros((len(pts), 2)), cfg.use_instances,
                                  model)
        ta = time.perf_counter()
        fi, uv = self._correspondences(model, pts, frame_of, F, state)
        state = state.replace(face_idx=fi, uv=uv)
        timings = {"correspondence_init": time.perf_counter() - ta}
        history: list[dict] = []
        reasons = {}
        it_total = 0
        self._n_reprojected = 0
        self._fresh = np.ones(len(pts), bool)
        t_fit = time.perf_counter()

        def cb(entry):
            entry["time_s"] = time.perf_counter() - t_fit
            history.append(_jsonable(entry))
            if self.callback is not None:
                self.callback(entry)

        sil = Silhouettes.from_data(data, cfg.energy.m2d_dilate_px) if cfg.energy.lambda_m2d > 0 else None
        if sil is not None and not sil.usable.any():
            sil = None  # no frame has a mask: the term is off, and there is nothing to choose
        active = np.ones(F, bool)
        screen: dict[str, Any] | None = None
        hypotheses_done = False
        pose_choice: dict[str, Any] | None = None
        for stage in cfg.stages:
            ts = time.perf_counter()
            left = cfg.time_budget_s - (time.perf_counter() - t0)
            if left <= 0:
                reasons[stage.name] = "time_budget"
                break
            if cfg.method == "lifted":
                shape_stage = bool({"core", "kappa", "inst"} & set(stage.unknowns))
                if shape_stage and cfg.screen_factor > 0 and screen is None:
                    active, screen = self._screen(model, pts, nrm, frame_of, F, gaps, state, sil)
                    screen["stems"] = [data.stems[f] for f in np.flatnonzero(~active)]
                keep = active if shape_stage else np.ones(F, bool)
                s_sil = sil if stage.silhouette else None
                if (cfg.pose_hypotheses and s_sil is not None and not shape_stage and not hypotheses_done):
                    hypotheses_done = True
                    state, res, choice = self._pose_hypotheses(model, stage, state, pts, nrm, frame_of, keep, F,
                                                               gaps, s_sil, left, cb, it_total)
                    pose_choice = {"stage": stage.name, "silhouette_frames": [data.stems[f] for f in
                                                                              np.flatnonzero(choice)]}
                else:
                    state, res = self._lifted_stage(model, stage, state, pts, nrm, frame_of, keep, F, gaps,
                                                    s_sil, left, cb, it_total)
                it_total += res.iterations
                reasons[stage.name] = res.reason
                _add_lm_timings(timings, stage.name, res)
            else:
                unknowns = tuple(u for u in stage.unknowns if u != "corr")
                prob = en.Problem(model, pts, nrm, frame_of, F, cfg.energy, unknowns, cfg.use_instances, gaps,
                                  sil if stage.silhouette else None)
                done = 0
                reason = "max_iterations"
                while done < stage.max_iterations:
                    left = cfg.time_budget_s - (time.perf_counter() - t0)
                    if left <= 0:
                        reason = "time_budget"
                        break
                    fi, uv = self._correspondences(model, pts, frame_of, F, state)
                    state = state.replace(face_idx=fi, uv=uv)
                    n_in = min(cfg.icp_inner_iterations, stage.max_iterations - done)
                    lm_cfg = LMConfig(max_iterations=n_in, time_budget_s=left, ftol=0.0,
                                      linear_solver=cfg.linear_solver)
                    res = minimise(prob, state, lm_cfg, callback=cb, iteration_offset=it_total + done,
                                   extra={"stage": stage.name, "method": "icp"})
                    state = res.state
                    done += max(res.iterations, 1)
                    if res.reason in ("gradient", "damping"):
                        reason = res.reason
                        break
                it_total += done
                reasons[stage.name] = reason
            timings[f"stage_{stage.name}"] = time.perf_counter() - ts
        if screen is not None and not active.all() and cfg.repose_iterations > 0:
            # The frames set aside get their poses fitted to the final shape, from fresh
            # closest points (their correspondences were left behind while the shape
            # moved, so they are stale and the stage restarts them).
            ts = time.perf_counter()
            left = cfg.time_budget_s - (time.perf_counter() - t0)
            if left > 0:
                repose = Stage("repose", ("theta", "corr"), cfg.repose_iterations)
                state, res = self._lifted_stage(model, repose, state, pts, nrm, frame_of, np.ones(F, bool), F, gaps,
                                                sil, left, cb, it_total)
                it_total += res.iterations
                reasons["repose"] = res.reason
                _add_lm_timings(timings, "repose", res)
            timings["stage_repose"] = time.perf_counter() - ts
        if cfg.method == "lifted":
            # Points a last stage left out get closest points on the final surface.
            state = self._refresh(model, state, np.flatnonzero(~self._fresh), pts, frame_of, F)
        # Final energy with every block (the same energy for both methods).
        final = en.Problem(model, pts, nrm, frame_of, F, cfg.energy, (), cfg.use_instances, gaps,
                           sil).evaluate(state, False)
        energies = dict(final["terms"])
        energies["total"] = final["energy"]
        timings["total"] = time.perf_counter() - t0
        return FitOutcome(
            method="correspondence",
            params=params_from_state(state, model),
            energies=energies,
            history=history,
            timings=timings,
            config=to_dict(cfg),
            extra={
                "variant": cfg.method,
                "iterations": it_total,
                "stop_reasons": reasons,
                "n_points": int(len(pts)),
                "n_reprojected": int(self._n_reprojected),
                "screened": screen,
                "pose_hypotheses": pose_choice,
                "face_idx": state.face_idx.tolist(),
                "uv": state.uv.tolist(),
            },
        )
