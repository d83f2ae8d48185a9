"""Render-and-compare refinement: Levenberg-Marquardt on rendered depth.

The energy is :mod:`ahs.fit.render_energy` (depth, points and silhouette terms plus the
correspondence fitter's priors).  The optimiser is the project's sparse
Levenberg-Marquardt (:func:`ahs.fit.lm.minimise`), because the residual
Jacobian is at hand: Dr.Jit gives each ray's derivative with respect to the vertices
of the triangle it hit, and the chain through the tessellation W and the skinning is
assembled in closed form.  Gauss-Newton steps converge in tens of iterations where
first-order methods (Adam) needed hundreds of renders per frame in our trials and
stalled on the stiff ARAP core term.

Visibility changes between iterations.  Each frame has its own Mitsuba scene; an
evaluation (trial steps included) rebuilds a frame's BVH only when its surface moved
by more than ``rebuild_px`` pixels in the image since the last rebuild (BVH builds
are most of the cost on the CPU, FACTS.md); otherwise rays keep their triangles and
the depth is recomputed exactly on the moved triangles.  Large early steps rebuild,
the small steps of convergence mostly do not.  An evaluation of an unchanged state
reuses the last render.  The Jacobian is explicit (csr, SuperLU steps) at the default
stride and matrix-free (factored products, CG steps) at full resolution, where
per-pixel Jacobian rows would cost more than the rendering.

Unknowns: the core mesh, kappa (scale and bone lengths) and every frame's pose
(``unknowns`` selects a subset); instance meshes keep their rest-pose offsets from the
start (the correspondence fit's, or none).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

from ahs.fit.data import motion_gaps
from ahs.fit.lm import LMConfig, minimise
from ahs.fit.render_energy import RenderEnergyConfig, RenderProblem
from ahs.fit.types import JACOBIANS, FitData, FitOutcome, FitParams

__all__ = ["RenderConfig", "RenderFitter", "adapted_stride", "jacobian_mode"]


def jacobian_mode(requested: str, prob: RenderProblem, max_rows: int = 3000) -> str:
    """The Jacobian form for a problem: ``requested`` unless "auto" (see :class:`RenderConfig`)."""
    if requested != "auto":
        return requested
    rows = max((int(t.hand.sum()) for t in prob.targets), default=0)
    return "explicit" if rows <= max_rows else "operator"


def adapted_stride(cfg: "RenderConfig", data: FitData) -> int:
    """The stride the fit renders at: ``cfg.energy.stride``, or with ``jacobian`` "auto"
    the finest coarser one, up to ``cfg.max_stride``, at which no frame's hand has more
    than ``cfg.explicit_max_rows`` pixels (see :class:`RenderConfig` ``max_stride``)."""
    from ahs.fit.render_energy import observed_hand

    s = cfg.energy.stride
    if cfg.jacobian != "auto" or cfg.max_stride <= s or not data.frames:
        return s
    masks = [observed_hand(fr) for fr in data.frames]  # once, for every stride tried
    while s < cfg.max_stride and max(int(m[::s, ::s].sum()) for m in masks) > cfg.explicit_max_rows:
        s += 1
    return s


@dataclass(frozen=True)
class RenderConfig:
    """Settings of the render-and-compare refinement (TOML section ``[render]``).

    Attributes:
        iterations: LM trial steps.
        jacobian: "explicit" (csr Jacobian, SuperLU steps), "operator" (matrix-free
            products, CG steps) or "auto": explicit while the rows of the largest
            frame stay under ``explicit_max_rows``, the operator above (full
            resolution), where forming per-pixel Jacobian rows would cost more than
            rendering.
        time_budget_s: wall-clock budget of the LM loop, seconds (inf, the default: none;
            as the correspondence fit's, null in result.json).
        unknowns: which blocks move: any of "core", "kappa", "theta".  All three by
            default: on the training subjects 100-105 (15 frames, 500 points, from the
            same correspondence fits), the refinement with ``kappa`` fixed gave
            reference-simulator rest model / bone MAE 0.78 / 1.76 mm and template 0.39 /
            0.84 mm, against 0.66 / 1.59 and 0.37 / 0.67 mm with it free; holding only
            the bone scales (``priors.lambda_scale`` 1e4, the global scale at 1000)
            gave 0.73 / 1.84 and 0.38 / 0.82 mm.  On one reference subject with the
            template's proportions the free refinement moves the middle, ring and
            little fingers' knuckles 0.5-1.1 mm towards the wrist (README), but over
            subjects its bone updates are what recovers their proportions (share 0.57
            against 0.46 and 0.37).
        mu0: initial LM damping (relative to diag(J^T J)).
        ftol: stop when an accepted step lowers the energy by less than ftol * E.
        coarse_stride: when the energy's stride is finer than this, converge at this
            stride first (coarse to fine); 0 disables.  2: the default stride (2) fits
            directly (from 4 first, on the training subjects, it reached the same
            accuracy in twice the time: see ``RenderEnergyConfig.stride``), full
            resolution converges at 2 first.
        max_stride: with ``jacobian`` "auto", a stride at which the largest frame's hand
            has more than ``explicit_max_rows`` pixels is made coarser, up to this, so
            that the fit keeps the explicit Gauss-Newton step: at the default stride 2
            a hand of more than about 12000 pixels (closer than about 0.45 m to a
            640x480 camera) would take the matrix-free CG step, and on ``ahs bench
            fit``'s sequence that step reached its 500-iteration limit at 4 s a step
            (the fit took 122 s; the studies' hands, at 0.7 m, have at most about 1500
            pixels at stride 2 and are not affected).  A stride coarser than the
            configured one is recorded in ``extra["render"]["stride"]``.  0 (or any
            value not above the stride): never coarsen.
        max_rejections: stop after this many consecutive rejected steps (visibility
            makes the energy piecewise smooth: near the optimum, steps keep failing at
            ever larger damping).
        energy: the energy (:class:`ahs.fit.render_energy.RenderEnergyConfig`,
            TOML ``[render.energy]`` and ``[render.energy.priors]`` for the priors).
    """

    iterations: int = 25
    jacobian: str = "auto"
    explicit_max_rows: int = 3000
    time_budget_s: float = math.inf
    unknowns: tuple[str, ...] = ("core", "kappa", "theta")
    mu0: float = 1e-3
    ftol: float = 1e-5
    max_rejections: int = 4
    coarse_stride: int = 2
    max_stride: int = 4
    energy: RenderEnergyConfig = field(default_factory=RenderEnergyConfig)

    def __post_init__(self) -> None:
        if self.jacobian not in JACOBIANS:
            raise ValueError(f"jacobian must be one of {', '.join(JACOBIANS)}, got {self.jacobian!r}")
        if not 0 <= self.iterations <= 10000:
            raise ValueError(f"iterations must be 0..10000, got {self.iterations}")
        bad = set(self.unknowns) - {"core", "kappa", "theta"}
        if bad or not self.unknowns:
            raise ValueError(f"unknowns must be a non-empty subset of core, kappa, theta; got {list(self.unknowns)}")
        if self.coarse_stride < 0:
            raise ValueError(f"coarse_stride must be >= 0, got {self.coarse_stride}")
        if not 0 <= self.max_stride <= 64:
            raise ValueError(f"max_stride must be 0..64, got {self.max_stride}")
        if not self.time_budget_s > 0 or not self.mu0 > 0 or not self.ftol >= 0:
            raise ValueError("time_budget_s and mu0 must be > 0 (leave time_budget_s out for no budget), "
                             "ftol >= 0")


class RenderFitter:
    """The render-and-compare fitter (the :class:`ahs.fit.types.Fitter` shape).

    Args:
        config: :class:`RenderConfig`.
        callback: called with each LM history entry (e.g. :func:`ahs.progress.print_progress`).
    """

    name = "render"

    def __init__(self, config: RenderConfig = RenderConfig(), callback: Callable[[dict], None] | None = None):
        self.config = config
        self.callback = callback

    def problem(self, model: Any, data: FitData, init: FitParams) -> RenderProblem:
        """The :class:`RenderProblem` this fitter minimises."""
        cfg = self.config
        return RenderProblem(model, data, init, cfg.energy, active=tuple(cfg.unknowns),
                             frame_gaps=motion_gaps(data))

    def fit(self, model: Any, data: FitData, init: FitParams) -> FitOutcome:
        """Refine ``init`` against the depth maps of ``data``.

        Below ``coarse_stride`` (e.g. at full resolution) the fit is coarse to fine: it
        first converges at ``coarse_stride``, then refines at the requested stride from
        there, where steps are small and most BVHs are kept.
        """
        import dataclasses

        t0 = time.perf_counter()
        cfg = self.config
        stride = adapted_stride(cfg, data)
        if stride != cfg.energy.stride:
            fine = dataclasses.replace(cfg, max_stride=0, energy=dataclasses.replace(cfg.energy, stride=stride))
            out = RenderFitter(fine, self.callback).fit(model, data, init)
            return dataclasses.replace(out, extra={**out.extra, "render": {
                **out.extra["render"], "stride": {"configured": cfg.energy.stride, "used": stride}}})
        coarse = None
        if 0 < cfg.coarse_stride and cfg.energy.stride < cfg.coarse_stride:
            ccfg = dataclasses.replace(cfg, energy=dataclasses.replace(cfg.energy, stride=cfg.coarse_stride),
                                       coarse_stride=0)
            coarse = RenderFitter(ccfg, self.callback).fit(model, data, init)
            init = coarse.params
        prob = self.problem(model, data, init)
        out = self.fit_problem(prob, init, t0)
        if coarse is not None:
            out = dataclasses.replace(
                out, history=coarse.history + out.history,
                extra={**out.extra, "render_coarse": coarse.extra["render"]},
                timings={**out.timings, "render_coarse_s": coarse.timings["render_lm_s"]})
        return out

    def fit_problem(self, prob: RenderProblem, init: FitParams, t0: float | None = None) -> FitOutcome:
        """:meth:`fit` on a prepared :meth:`problem` (its counters then tell the cost)."""
        from ahs.config import to_dict
        from threadpoolctl import threadpool_info, threadpool_limits

        t0 = time.perf_counter() if t0 is None else t0
        # The linear solve gets the BLAS threads the caller allows (a study worker
        # allows one); the rest runs on one.
        solve_threads = max((int(i["num_threads"]) for i in threadpool_info() if i["user_api"] == "blas"),
                            default=1)
        # One BLAS thread: OpenBLAS threads spin after each call and take the cores
        # from Embree's BVH build (measured: a build 15 -> 30 ms on 2 cores).  The
        # solve's threads spin too, unless OpenBLAS was loaded with a short
        # OPENBLAS_THREAD_TIMEOUT (``import ahs`` sets it; see ahs/__init__.py).
        with threadpool_limits(limits=1, user_api="blas"):
            return self._fit(prob, init, t0, to_dict, solve_threads)

    def _fit(self, prob: RenderProblem, init: FitParams, t0: float, to_dict, solve_threads: int = 0) -> FitOutcome:
        cfg = self.config
        state = prob.initial_state(init)
        t1 = time.perf_counter()
        ev0 = prob.evaluate(state, False)
        lm_cfg = LMConfig(max_iterations=cfg.iterations, mu0=cfg.mu0, ftol=cfg.ftol,
                          max_rejections=cfg.max_rejections, solve_threads=solve_threads,
                          time_budget_s=cfg.time_budget_s)
        mode = jacobian_mode(cfg.jacobian, prob, cfg.explicit_max_rows)

        def evaluate(st, jac):
            return prob.evaluate(st, mode if jac else False)

        # The LM iterations' share of the per-frame counters (the start's render and BVH
        # build are set-up, as in ``ahs bench render``).
        before = dict(prob.counters)
        res = minimise(prob, state, lm_cfg, callback=self.callback, extra={"stage": "render"}, evaluate=evaluate)
        in_lm = {k: prob.counters[k] - before[k] for k in prob.counters}
        t2 = time.perf_counter()
        ev = prob.evaluate(res.state, False)
        params = prob.params(res.state)
        energies = {**ev["terms"], "total": ev["energy"]}
        timings = {"render_setup_s": t1 - t0, "render_lm_s": t2 - t1,
                   "render_evaluate_s": res.timings.get("evaluate", 0.0),
                   "render_solve_s": res.timings.get("solve", 0.0)}
        extra = {"render": {"start_energy": ev0["energy"], "start_terms": ev0["terms"],
                            "iterations": res.iterations, "accepted": res.n_accepted,
                            "stopped": res.reason, "pixels": ev["stats"], "jacobian": mode,
                            "resolution": list(prob.renderer(0).shape),
                            "renders": prob.counters["renders"], "bvh_rebuilds": prob.counters["rebuilds"],
                            "lm_renders": in_lm["renders"], "lm_bvh_rebuilds": in_lm["rebuilds"],
                            "lm_frame_evaluations": in_lm["frame_evaluations"], "lm_frame_s": in_lm["frame_s"],
                            "triangles": int(len(prob.tess.triangles))}}
        return FitOutcome(method="render", params=params, energies=energies, history=res.history,
                          timings=timings, config={"render": to_dict(cfg)}, extra=extra)
