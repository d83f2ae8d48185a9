"""``ahs bench``: speed measurements (never timed tests).

``ahs bench render`` times one *frame-iteration* of the render-and-compare fitter (what
one LM evaluation with Jacobian costs per frame: pose the control mesh, tessellate
(W), rebuild the BVH, cast the rays, Dr.Jit per-ray derivatives, assign pixels to
terms, residuals and the Jacobian rows of the frame) and, in the same run and on the
same mesh, one BVH build of the whole mesh alone (the unit: the fitter's own BVH
holds only the faces turned to the camera, ``RenderEnergyConfig.cull_back_faces``, and
its build is timed too); it prints their medians and ratio at the fitter's
default resolution (stride 2: 320x240 for 640x480), at stride 4 and at full resolution, for a
frame-iteration that rebuilds the BVH and for one that keeps it (the fitter rebuilds
only when the surface moved by more than ``rebuild_px``), and the mean
frame-iteration of short fits, which mix the two as the fitter does (one frame, from
starts drawn about the truth as far as the refinement moves a correspondence fit's
poses: :data:`SHORT_FIT_START_SD`).

``ahs bench fit`` times a whole personalisation fit, as ``ahs fit`` runs it
(:func:`ahs.fit.run.run_fit`, the fitter's default configuration unless ``--config`` /
``--set`` say otherwise), and the accuracy it reaches.  It simulates a built-in
sequence in a temporary folder (by default with the *reference* simulator,
:mod:`ahs.sensor.reference_sim`, because the template simulator renders the fitter's
own model and a fit of it can be exact by construction; SR300 640x480, subject and
motion seed 900) at each of several frame counts (default 15 and 5, the larger
first), fits each and reads the fit's ``result.json``:

* the wall time of the whole ``run_fit`` call (reading, segmenting, initialising,
  fitting, measuring, writing, evaluating against ``gt/``);
* the time of each stage, from ``timings`` (``prepare_s``, ``init_s``, the
  correspondence stages ``stage_<name>``, the render stage's ``render_setup_s`` and
  ``render_lm_s``, ``metrics_s``, ...), and, timed around the calls, writing the fit
  folder and evaluating it against ``gt/``: a cost a real sequence does not pay
  (measured on 2 CPU cores: about 5 s per evaluation, mostly the rest-pose
  alignments, which do not grow with the frames; ``both`` evaluates twice);
* the LM iterations of each stage (``history`` entries by their ``"stage"``), the
  time per iteration, and what it goes to: ``stage_<name>_evaluate_s`` /
  ``_solve_s`` / ``_reproject_s`` where the fitter records them (``"n/a"`` where it
  does not), ``render_evaluate_s`` / ``render_solve_s``;
* the render stage's frame-iteration in the fit's own LM iterations (its start's
  renders are set-up), in milliseconds and in BVH builds of the whole mesh timed after
  the fit, and the share of its renders that rebuilt the BVH (``ahs bench render``
  measures the same on short one-frame fits from starts drawn like the refinement's,
  :data:`SHORT_FIT_START_SD`);
* the accuracy against the truth (``metrics.gt``): rest-model and posed-surface
  errors, bone lengths, the best-scaled template's rest error and whether the fit
  beats it.

Why: the cost of a fit should grow linearly with the frames (the energy is a sum over
frames and the LM normal equations are block sparse), so it prints wall(larger) /
wall(smaller) beside the ratio of the frame counts (also without the evaluation, and
per LM iteration); and a speed-up is only worth having where the accuracy stays.  The
fits run in one process: Mitsuba is loaded before the first, but the first (the
largest) also fills the process's caches (the hand model, its tessellations) and
compiles the Dr.Jit kernels not yet cached on disk (measured: about 1 s).
"""

from __future__ import annotations

import contextlib
import math
import os
import tempfile
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ahs import progress

__all__ = ["BENCH_FORMAT", "bench_fit", "bench_render", "bench_sample", "fit_table", "write_json"]


def _median_ms(xs: list[float]) -> float:
    return float(np.median(xs) * 1e3)


def bench_render(sensor: str = "sr300", level: int = 3, strides: tuple[int, ...] = (2, 4, 1),
                 repeats: int = 20, threads: int | None = None, quiet: bool = False,
                 jacobian: str = "auto") -> dict[str, Any]:
    """Time a render-and-compare frame-iteration against a BVH build of the whole mesh.

    Args:
        sensor: sensor preset of the simulated frame.
        level: tessellation level of the rendered limit surface.
        strides: render strides to measure (1 = full resolution).
        repeats: timed repetitions per measurement (after two warm-ups).
        threads: Dr.Jit thread count (None: Dr.Jit's default, all cores).
    Returns:
        {"device", "variant", "threads", "triangles", "rows": [per stride dict]}.
    """
    import drjit as dr
    from threadpoolctl import threadpool_limits

    from ahs.fit.data import prepare_data
    from ahs.fit.render import jacobian_mode
    from ahs.fit.render_energy import RenderEnergyConfig, RenderProblem
    from ahs.fit.metrics import true_params
    from ahs.imaging.render import DepthRenderer
    from ahs.model.hand import load_hand
    from ahs.sensor.simulate import SimulationSpec, simulate_sequence
    from ahs.imaging.variant import ensure_variant

    variant = ensure_variant(None)
    if threads is not None:
        dr.set_thread_count(int(threads))
    with tempfile.TemporaryDirectory() as tmp:
        gt = simulate_sequence(Path(tmp) / "seq", SimulationSpec(subject_seed=1, frames=1, sensor=sensor),
                               quiet=True)
        data = prepare_data(Path(tmp) / "seq", n_points=400)
    model = load_hand(gt["handedness"])
    truth = true_params(model, gt)
    rows = []
    for stride in strides:
        # Each stride its own draws: its numbers do not depend on which others were asked.
        rng = np.random.default_rng([0, stride])
        cfg = RenderEnergyConfig(stride=stride, level=level)
        prob = RenderProblem(model, data, truth, cfg)
        state = prob.initial_state(truth)
        n_cols = prob.layout.n
        renderer = prob.renderer(0)
        mode = jacobian_mode(jacobian, prob)

        def frame_iteration(st, rebuild):
            prob._cache.clear()
            prob._rows_cache.clear()
            if rebuild:
                prob._rebuilt_uv[0] = None
            (r, tri, bary, c), _, a = prob.frame_rows(st, 0)
            if mode == "explicit":
                J = prob._frame_jacobian(st, 0, tri, bary, c, n_cols)
                return len(r), J.nnz, a
            lin = prob.frame_linearisation(st, 0, tri, bary, c)
            return len(r), lin.S.nnz, a

        def perturbed(sd):
            th = state.theta.copy()
            th[0, 6:] += rng.normal(0, sd, th.shape[1] - 6)
            return state.replace(theta=th)

        # One BLAS thread, as the render fitter evaluates (ahs.fit.render); the short
        # fit below sets its own threads, as `ahs fit` runs it.
        with threadpool_limits(limits=1, user_api="blas"):
            for _ in range(2):
                frame_iteration(perturbed(1e-3), True)
            q0 = renderer.vertices("hand")
            # The unit: a BVH of the whole mesh.  The fitter's own BVH holds only the
            # faces turned to the camera (RenderEnergyConfig.cull_back_faces), so its
            # rebuilds cost less than one unit; both are timed.
            full = DepthRenderer(prob.intr, stride)
            full.add_mesh("hand", q0, prob.tess.triangles)
            full.vertex_jacobian("hand")
            t_it, t_keep, t_bvh, t_own = [], [], [], []
            n_rows = nnz = 0
            r0 = prob.counters["rebuilds"]
            for _ in range(repeats):
                ta = time.perf_counter()
                n_rows, nnz, a = frame_iteration(perturbed(1e-3), True)
                t_it.append(time.perf_counter() - ta)
                ta = time.perf_counter()
                frame_iteration(perturbed(1e-6), False)  # a converging step: the BVH is kept
                t_keep.append(time.perf_counter() - ta)
                q = q0 + rng.normal(0, 1e-6, q0.shape)
                tb = time.perf_counter()
                full.set_vertices("hand", q, rebuild=True)
                t_bvh.append(time.perf_counter() - tb)
                tb = time.perf_counter()
                renderer.set_vertices("hand", q, rebuild=True)
                t_own.append(time.perf_counter() - tb)
        kept = 2 * repeats - (prob.counters["rebuilds"] - r0)
        h, w = renderer.shape
        row = {"stride": stride, "resolution": f"{w}x{h}", "rays": h * w, "jacobian": mode,
               "hand_pixels": int(a["n_rendered"]), "residual_rows": int(n_rows), "jacobian_nnz": int(nnz),
               "frame_iteration_ms": _median_ms(t_it), "frame_iteration_kept_bvh_ms": _median_ms(t_keep),
               "kept_bvh": int(kept), "bvh_build_ms": _median_ms(t_bvh), "bvh_build_fitter_ms": _median_ms(t_own),
               "cull_back_faces": bool(prob.cfg.cull_back_faces)}
        row["ratio"] = row["frame_iteration_ms"] / row["bvh_build_ms"]
        row["ratio_kept_bvh"] = row["frame_iteration_kept_bvh_ms"] / row["bvh_build_ms"]
        row.update(_in_a_fit(model, data, truth, stride, level, jacobian, rng))
        row["ratio_in_fit"] = row["fit_frame_iteration_ms"] / row["bvh_build_ms"]
        rows.append(row)
        if not quiet:
            print(f"ahs bench render: {row['resolution']:>9} ({row['rays']} rays, {row['hand_pixels']} on the hand, "
                  f"{row['residual_rows']} residual rows, {mode} J): frame-iteration {row['frame_iteration_ms']:.1f} ms "
                  f"with a BVH rebuild ({row['ratio']:.2f} builds), {row['frame_iteration_kept_bvh_ms']:.1f} ms "
                  f"keeping it ({row['ratio_kept_bvh']:.2f} builds); one BVH build of the whole mesh "
                  f"{row['bvh_build_ms']:.1f} ms (the fitter's, "
                  f"{'the faces turned to the camera' if row['cull_back_faces'] else 'the whole mesh'}: "
                  f"{row['bvh_build_fitter_ms']:.1f} ms)",
                  flush=True)
            print(f"ahs bench render: {row['resolution']:>9} in a fit ({row['fit_runs']} short fits, "
                  f"{row['fit_iterations']} LM iterations from starts like the refinement's, "
                  f"{row['fit_frame_evaluations']} frame evaluations, "
                  f"{100 * row['fit_rebuild_fraction']:.0f}% of renders rebuilt the BVH): frame-iteration "
                  f"{row['fit_frame_iteration_ms']:.1f} ms = {row['ratio_in_fit']:.2f} BVH builds", flush=True)
    return {"device": _device(variant), "variant": variant, "threads": int(dr.thread_count()),
            "triangles": int(len(model.tessellation(level).triangles)), "level": level, "sensor": sensor,
            "repeats": repeats, "rows": rows}


#: The start of ``ahs bench render``'s short fits: the truth with every joint angle and
#: the global translation perturbed by normal draws of these sds (radians, metres).
#: Their medians (0.87 degrees, 0.70 mm) are the median changes that the refinement made
#: to the correspondence fit's joint angles and translations on ``ahs bench fit``'s 15
#: frames: what the render stage starts from in a ``both`` fit.
SHORT_FIT_START_SD = (0.0225, 0.00104)
#: Short fits averaged (each from its own draw of the start): one draw's rebuild share
#: ranged 0.55-1.0 over four draws of the same size.
SHORT_FITS = 3


def _in_a_fit(model, data, truth, stride, level, jacobian, rng) -> dict[str, Any]:
    """Mean cost per frame-iteration of short render-and-compare fits (one frame, 10 LM
    iterations; :data:`SHORT_FITS` starts drawn about the truth with
    :data:`SHORT_FIT_START_SD`).  Below the coarse stride the fitter works coarse to
    fine: the timed stage is the fine one, started where the coarse stage converged (as
    :meth:`RenderFitter.fit` does)."""
    import dataclasses

    from ahs.fit.render import RenderConfig, RenderFitter
    from ahs.fit.render_energy import RenderEnergyConfig
    from ahs.fit.types import FitParams

    cfg = RenderConfig(iterations=10, jacobian=jacobian, energy=RenderEnergyConfig(stride=stride, level=level))
    its = frame_its = evaluations = renders = rebuilds = 0
    frame_s = 0.0
    for _ in range(SHORT_FITS):
        th = truth.theta.copy()
        th[:, 6:] += rng.normal(0, SHORT_FIT_START_SD[0], th[:, 6:].shape)
        th[:, 3:6] += rng.normal(0, SHORT_FIT_START_SD[1], th[:, 3:6].shape)
        start = FitParams(truth.core, truth.kappa, th, truth.instance)
        if 0 < cfg.coarse_stride and stride < cfg.coarse_stride:
            coarse = dataclasses.replace(cfg, energy=dataclasses.replace(cfg.energy, stride=cfg.coarse_stride))
            start = RenderFitter(coarse).fit(model, data, start).params
        fitter = RenderFitter(cfg)
        prob = fitter.problem(model, data, start)
        # The start's render and BVH build are set-up, not iterations: render it once,
        # then count only what the LM iterations add (the start's Jacobian is recounted).
        prob.evaluate(prob.initial_state(start), False)
        prob.counters.update({k: type(v)(0) for k, v in prob.counters.items()})
        out = fitter.fit_problem(prob, start)
        c = prob.counters
        n = max(int(out.extra["render"]["iterations"]), 1)
        its += n
        frame_its += n * prob.F
        evaluations += int(c["frame_evaluations"])
        renders += int(c["renders"])
        rebuilds += int(c["rebuilds"])
        frame_s += float(c["frame_s"])
    # A frame-iteration: all the work on one frame in one LM iteration (the trial
    # evaluation, and the Jacobian evaluation after an accepted step).
    return {"fit_iterations": its, "fit_runs": SHORT_FITS, "fit_frame_evaluations": evaluations,
            "fit_rebuild_fraction": rebuilds / max(renders, 1), "fit_frame_iteration_ms": 1e3 * frame_s / frame_its}


def _device(variant: str) -> str:
    if variant.startswith("cuda"):
        try:
            import subprocess

            out = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"],
                                 capture_output=True, text=True, timeout=10)
            return out.stdout.strip().splitlines()[0]
        except Exception:  # noqa: BLE001 - the name is informative only
            return "CUDA GPU"
    return f"CPU, {os.cpu_count()} cores"


BENCH_FORMAT = "ahs-bench"


def write_json(result: dict[str, Any], path: str | Path | None) -> None:
    """Write a bench result as JSON (atomically), or nothing when ``path`` is None.
    Whether ``path`` may be written is checked before the benchmark runs
    (:func:`ahs.io.outputs.check_file_output`)."""
    if path is None:
        return
    from ahs.io.atomic import write_json as _w

    _w(Path(path), {"format": BENCH_FORMAT, **result})


def main_render(args: Any) -> int:
    res = bench_render(sensor=args.sensor, level=args.level, strides=tuple(args.strides),
                       repeats=args.repeats, threads=args.threads, jacobian=args.jacobian)
    print(f"ahs bench render: {res['device']}, {res['variant']}, {res['threads']} threads, "
          f"{res['triangles']} triangles (level {res['level']})")
    write_json(res, args.json)
    return 0


def bench_sample(steps: int = 600, walkers: int = 32, frames: int = 15, quiet: bool = False) -> dict[str, Any]:
    """Log-probability evaluations per second and effective samples per second of the
    default posterior (points likelihood, 7 shape parameters) on a simulated sequence
    at its true parameters (a fit's cost is not part of sampling)."""
    from ahs.fit.data import prepare_data
    from ahs.fit.metrics import true_params
    from ahs.infer.diagnostics import diagnose
    from ahs.infer.likelihood import LikelihoodConfig, make_likelihood
    from ahs.infer.posterior import find_map, laplace
    from ahs.infer.sampler import SamplerConfig, run_sampler
    from ahs.infer.shape_space import NAMES, ShapeSpace
    from ahs.model.hand import load_hand
    from ahs.sensor.simulate import SimulationSpec, simulate_sequence

    with tempfile.TemporaryDirectory() as tmp:
        gt = simulate_sequence(Path(tmp) / "seq", SimulationSpec(subject_seed=2, frames=frames), quiet=True)
        data = prepare_data(Path(tmp) / "seq", n_points=800)
        model = load_hand(gt["handedness"])
        truth = true_params(model, gt)
        space = ShapeSpace.around(model, truth)
        t0 = time.perf_counter()
        lik = make_likelihood(space, data, LikelihoodConfig())
        setup = time.perf_counter() - t0

        def log_post(Z):
            Z = np.atleast_2d(Z)
            return lik.log_likelihood(Z) + space.log_prior(Z)

        z = find_map(log_post, space.ndim)
        _, cov = laplace(log_post, z)
        rng = np.random.default_rng(0)
        Z = z + rng.normal(size=(walkers // 2, space.ndim)) * np.sqrt(np.diag(cov))
        n_calls = 0
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < 1.0:
            log_post(Z)
            n_calls += 1
        evals_per_s = n_calls * len(Z) / (time.perf_counter() - t0)
        cfg = SamplerConfig(walkers=walkers, steps=steps, seed=0, progress=False)
        t0 = time.perf_counter()
        run = run_sampler(log_post, z, np.sqrt(np.diag(cov)), cfg, Path(tmp) / "chain.h5", names=NAMES)
        wall = time.perf_counter() - t0
        diag = diagnose(run)
    ess = float(np.min(diag.n_effective))
    res = {"parameters": len(NAMES), "data_points": int(lik.n_data), "walkers": walkers, "steps": steps,
           "likelihood_setup_s": setup, "log_prob_evals_per_s": evals_per_s,
           "sampling_s": wall, "log_prob_evals_per_s_in_run": run.n_log_prob_evals / wall,
           "min_ess": ess, "ess_per_s": ess / wall, "tau_max": float(diag.tau_max),
           "acceptance": float(diag.acceptance_mean)}
    if not quiet:
        print(f"ahs bench sample: {res['parameters']} shape parameters, {res['data_points']} data points, "
              f"points likelihood: {evals_per_s:,.0f} log-probability evaluations/s (batches of {walkers // 2}); "
              f"a run of {walkers} walkers x {steps} steps: {wall:.1f} s "
              f"({res['log_prob_evals_per_s_in_run']:,.0f} evaluations/s with emcee and HDF5), "
              f"min ESS {ess:.0f} = {res['ess_per_s']:.1f} effective samples/s, tau_max {diag.tau_max:.1f}",
              flush=True)
    return res


def main_sample(args: Any) -> int:
    res = bench_sample(steps=args.steps)
    write_json(res, args.json)
    return 0


#: The simulators ``ahs bench fit`` can draw its sequence from.
FIT_SIMULATORS = ("reference", "template")
#: The fit's timings reported as its stages, in the order a fit runs them
#: (``"stage_*"``: the correspondence stages ``stage_<name>``, in the fit's order).
_FIT_STAGE_ORDER = ("prepare_s", "init_s", "correspondence_init", "stage_*", "correspondence_metrics_s",
                    "render_setup_s", "render_coarse_s", "render_lm_s", "metrics_s")
#: What a correspondence stage's LM iteration time is broken into (``stage_<name>_<part>_s``).
_FIT_BREAKDOWN = ("evaluate", "solve", "reproject")
#: What a render stage's LM iteration time is broken into (``render_<part>_s``).
_RENDER_BREAKDOWN = ("evaluate", "solve")
#: The accuracy reported, from ``result.json``'s ``metrics.gt`` (:func:`ahs.fit.metrics.gt_metrics`).
FIT_ACCURACY = ("rest_mean_mm", "scaled_template_rest_mean_mm", "bone_length_mae_mm", "bone_length_signed_mm",
                "surface_mean_mm", "beats_scaled_template")


@contextlib.contextmanager
def _timed_calls(module: Any, names: Sequence[str]) -> Iterator[dict[str, float]]:
    """Seconds spent in the functions ``names`` of ``module`` while the block runs (each
    is wrapped for the block; :func:`ahs.fit.run.run_fit` imports them at call time).
    A function never called stays out of the result, so a fit that no longer goes
    through it reads "n/a" rather than 0."""
    import functools

    spent: dict[str, float] = {}
    originals = {name: getattr(module, name) for name in names}

    def wrap(name: str, fn: Any) -> Any:
        @functools.wraps(fn)
        def timed(*args: Any, **kwargs: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                spent[name] = spent.get(name, 0.0) + time.perf_counter() - t0
        return timed

    try:
        for name, fn in originals.items():
            setattr(module, name, wrap(name, fn))
        yield spent
    finally:
        for name, fn in originals.items():
            setattr(module, name, fn)


def _is_stage_total(key: str) -> bool:
    """``stage_<name>``, a correspondence stage's total (its parts end in ``_s``)."""
    return key.startswith("stage_") and not key.endswith("_s")


def _float_or_none(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        return None
    return float(v)


def fit_row(frames: int, wall_s: float, doc: dict[str, Any], write_s: float | None = None,
            gt_evaluation_s: float | None = None) -> dict[str, Any]:
    """What ``ahs bench fit`` reports of one fit, from its ``result.json`` (``doc``), the
    measured wall time of the whole ``run_fit`` call and, where measured, the time spent
    writing the fit folder and evaluating it against ``gt/``.

    Returns:
        {"frames", "wall_s", "fit_s", "stages": {timing key: s}, "write_s",
        "gt_evaluation_s", "other_s" (the rest of the wall time), "iterations": {stage:
        LM iterations in the history}, "per_iteration_ms": {stage: ms or None},
        "breakdown": {stage: {part: s or None}}, "accuracy": {key: value or None},
        "stage_accuracy": {earlier stage of ``both``: {key: value or None}},
        "stop_reasons", "timings" (all of them, as written)}.
    """
    timings = {k: float(v) for k, v in (doc.get("timings") or {}).items() if _float_or_none(v) is not None}
    order: list[str] = []
    for key in _FIT_STAGE_ORDER:
        if key == "stage_*":
            order += [k for k in timings if _is_stage_total(k)]
        elif key in timings:
            order.append(key)
    stages = {k: timings[k] for k in order}
    # render_setup_s counts the coarse render stage, when there is one (ahs.fit.render).
    other_s = wall_s - sum(v for k, v in stages.items() if k != "render_coarse_s") - (write_s or 0.0) \
        - (gt_evaluation_s or 0.0)
    iterations: dict[str, int] = {}
    for entry in doc.get("history") or []:
        name = str(entry.get("stage", "?")) if isinstance(entry, dict) else "?"
        # "pose:no_silhouette" is a second run of stage "pose", timed within it.
        name = name.split(":", 1)[0]
        iterations[name] = iterations.get(name, 0) + 1
    corr_names = [k[len("stage_"):] for k in order if _is_stage_total(k)]
    corr_names += [n for n in iterations if n != "render" and n not in corr_names]
    has_render = "render" in iterations or "render_lm_s" in timings
    per_it: dict[str, float | None] = {}
    for name, n in iterations.items():
        if name == "render":
            t = timings.get("render_lm_s")
            t = None if t is None else t + timings.get("render_coarse_s", 0.0)  # the history holds both
        else:
            t = timings.get(f"stage_{name}")
        per_it[name] = 1e3 * t / n if (t is not None and n > 0) else None
    breakdown: dict[str, dict[str, float | None]] = {
        name: {part: timings.get(f"stage_{name}_{part}_s") for part in _FIT_BREAKDOWN} for name in corr_names}
    if has_render:
        breakdown["render"] = {part: timings.get(f"render_{part}_s") for part in _RENDER_BREAKDOWN}
    metrics = doc.get("metrics") or {}
    stage_accuracy = {name: _accuracy((st.get("metrics") or {}).get("gt"))
                      for name, st in (metrics.get("stages") or {}).items()
                      if name != "render" and isinstance(st, dict)}
    extra = doc.get("extra") or {}
    stops = dict(extra.get("stop_reasons") or {})
    if isinstance(extra.get("render"), dict) and "stopped" in extra["render"]:
        stops["render"] = extra["render"]["stopped"]
    return {"frames": int(frames), "wall_s": float(wall_s), "fit_s": timings.get("fit_s"), "stages": stages,
            "write_s": write_s, "gt_evaluation_s": gt_evaluation_s, "other_s": other_s,
            "iterations": iterations, "per_iteration_ms": per_it, "breakdown": breakdown,
            "accuracy": _accuracy(metrics.get("gt")), "stage_accuracy": stage_accuracy,
            "stop_reasons": stops, "timings": timings, "render_frames": _render_frames(doc)}


def _render_frames(doc: dict[str, Any]) -> dict[str, Any] | None:
    """The render stage's per-frame cost in its LM iterations (``extra.render``, the
    ``lm_*`` counters; the start's renders are set-up): the mean frame-iteration (all
    the work on one frame in one LM iteration: the trial's render, rows and Jacobian,
    rejected steps included) and the share of those renders that rebuilt the BVH; None
    without a render stage or for fits written before these counters."""
    r = (doc.get("extra") or {}).get("render")
    if not isinstance(r, dict) or _float_or_none(r.get("lm_frame_s")) is None:
        return None
    its, n_frames = int(r.get("iterations") or 0), len(doc.get("stems") or [])
    if its <= 0 or n_frames <= 0:
        return None
    return {"frame_iteration_ms": 1e3 * float(r["lm_frame_s"]) / (its * n_frames),
            "rebuild_fraction": int(r.get("lm_bvh_rebuilds", 0)) / max(int(r.get("lm_renders", 0)), 1),
            "triangles": r.get("triangles"), "resolution": r.get("resolution")}


def _bvh_build_ms(handedness: str, level: int, repeats: int = 15) -> float:
    """Median time of one BVH build of the rendered hand (the level-``level``
    tessellation of the template, as the render fitter builds it: positions pushed to
    Mitsuba and the scene rebuilt; one BLAS thread, as the fitter evaluates)."""
    from threadpoolctl import threadpool_limits

    from ahs.imaging.presets import load_preset
    from ahs.imaging.render import DepthRenderer
    from ahs.model.hand import load_hand

    model = load_hand(handedness)
    tess = model.tessellation(level)
    q = np.asarray(tess.W @ model.template.vertices) + np.array([0.0, 0.0, 0.45])
    r = DepthRenderer(load_preset("sr300").intrinsics, stride=4)
    r.add_mesh("hand", q, tess.triangles)
    rng = np.random.default_rng(0)
    out = []
    with threadpool_limits(limits=1, user_api="blas"):
        for i in range(repeats + 2):
            t = time.perf_counter()
            r.set_vertices("hand", q + rng.normal(0, 1e-6, q.shape), rebuild=True)
            if i >= 2:
                out.append(time.perf_counter() - t)
    return _median_ms(out)


def _accuracy(gt: Any) -> dict[str, Any]:
    """The :data:`FIT_ACCURACY` numbers of a ``metrics.gt`` (None where missing or null)."""
    gt = gt if isinstance(gt, dict) else {}
    return {k: gt.get(k) if isinstance(gt.get(k), bool) else _float_or_none(gt.get(k)) for k in FIT_ACCURACY}


def bench_fit(frames: Sequence[int] = (15, 5), method: str = "both", simulator: str = "reference",
              subject_seed: int = 900, motion_seed: int = 900, sensor: str = "sr300",
              overrides: Sequence[str] = (), config: str | Path | None = None,
              workdir: str | Path | None = None, quiet: bool = False) -> dict[str, Any]:
    """Time whole fits of a simulated sequence at several frame counts, and their accuracy.

    Each frame count gets its own sequence (same subject and motion seeds), simulated
    and then fitted by :func:`ahs.fit.run.run_fit` (quiet) as ``ahs fit`` does; the
    larger counts first.  Everything is checked before the first simulation.

    Args:
        frames: frame counts (1..1000 each; duplicates count once).
        method: "correspondence", "render" or "both" (:data:`ahs.fit.run.METHODS`).
        simulator: "reference" (:mod:`ahs.sensor.reference_sim`, an independent hand)
            or "template" (:mod:`ahs.sensor.simulate`, the fitter's own model).
        subject_seed, motion_seed: the simulated subject and motion.
        sensor: sensor preset of the sequence.
        overrides: ``--set`` overrides of the fit's settings (``KEY=VALUE``, as ``ahs fit``).
        config: a TOML file of fit settings (as ``ahs fit --config``).
        workdir: a new or empty folder to keep the sequences (``seq_<frames>``) and fits
            (``fit_<frames>``) in (``--keep``); None: a temporary folder, removed afterwards.
        quiet: no progress lines on stderr.
    Returns:
        {"device", "cores", "variant", "simulator", "sensor", "resolution",
        "subject_seed", "motion_seed", "method", "overrides", "config", "frames",
        "runs": [:func:`fit_row` plus "simulate_s", per frame count, larger first],
        "ratio" (wall time of the largest over the smallest count, None for one count),
        "ratio_frames" (those two counts), "frame_ratio", "ratio_without_gt_evaluation",
        "fit_ratio" (of ``timings.fit_s``), "per_iteration_ratio" ({stage: ratio of the
        ms per LM iteration})}.
    Raises:
        InputError: a bad argument or setting (one line).
    """
    import json

    from ahs.errors import InputError
    from ahs.fit import result as fit_result
    from ahs.fit.run import METHODS, load_fit_config, run_fit
    from ahs.imaging.presets import load_preset
    from ahs.imaging.variant import ensure_variant

    if method not in METHODS:
        raise InputError(f"unknown method {method!r} (expected {', '.join(METHODS)})")
    if simulator not in FIT_SIMULATORS:
        raise InputError(f"unknown simulator {simulator!r} (expected {', '.join(FIT_SIMULATORS)})")
    counts = sorted({int(n) for n in frames}, reverse=True)
    if not counts or any(not 1 <= n <= 1000 for n in counts):
        raise InputError(f"--frames: each frame count must be between 1 and 1000, got {list(frames)}")
    cfg = load_fit_config(config, list(overrides))
    if workdir is not None:
        w = Path(workdir)
        if w.is_symlink() or (w.exists() and (not w.is_dir() or any(w.iterdir()))):
            raise InputError("--keep must be a new or empty folder", w)
    specs = {n: _fit_spec(simulator, n, subject_seed, motion_seed, sensor) for n in counts}
    for spec in specs.values():
        spec.validate()
    intr = load_preset(sensor).intrinsics
    variant = ensure_variant(None)  # Mitsuba and Dr.Jit are loaded before the first timed fit

    def say(msg: str) -> None:
        progress.say(f"ahs bench fit: {msg}", quiet)

    runs: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="ahs-bench-fit-") as tmp:
        root = Path(tmp) if workdir is None else Path(workdir)
        root.mkdir(parents=True, exist_ok=True)
        for n in counts:
            seq, out = root / f"seq_{n}", root / f"fit_{n}"
            say(f"simulating {_frames(n)} ({simulator} simulator, {sensor} {intr.width}x{intr.height}, "
                f"subject {subject_seed}, motion {motion_seed})")
            t0 = time.perf_counter()
            _simulate_for_fit(seq, specs[n])
            sim_s = time.perf_counter() - t0
            say(f"fitting {_frames(n)} ({method})")
            with _timed_calls(fit_result, ("write_fit", "truth_metrics")) as spent:
                t0 = time.perf_counter()
                run_fit(seq, out, method, cfg, quiet=True)
                wall = time.perf_counter() - t0
            doc = json.loads((out / "result.json").read_text(encoding="utf-8"))
            row = {**fit_row(n, wall, doc, spent.get("write_fit"), spent.get("truth_metrics")),
                   "simulate_s": sim_s}
            if row["render_frames"] is not None:  # a BVH build of the whole mesh, timed after the fit
                level = int(((doc.get("config") or {}).get("render") or {}).get("energy", {}).get("level", 3))
                rf = row["render_frames"]
                rf["bvh_build_ms"] = _bvh_build_ms(doc.get("handedness") or "left", level)
                rf["builds"] = rf["frame_iteration_ms"] / rf["bvh_build_ms"]
            runs.append(row)
            its = sum(row["iterations"].values())
            say(f"{_frames(n)}: fitted in {wall:.1f} s ({its} LM iterations)")
    res: dict[str, Any] = {
        "device": _device(variant), "cores": os.cpu_count(), "variant": variant, "simulator": simulator,
        "sensor": sensor, "resolution": f"{intr.width}x{intr.height}", "subject_seed": subject_seed,
        "motion_seed": motion_seed, "method": method, "overrides": list(overrides),
        "config": None if config is None else str(config), "frames": counts, "runs": runs,
        "ratio": None, "ratio_frames": None, "frame_ratio": None, "ratio_without_gt_evaluation": None,
        "fit_ratio": None, "per_iteration_ratio": None,
    }
    if len(runs) >= 2:
        a, b = runs[0], runs[-1]
        res["ratio"] = a["wall_s"] / b["wall_s"]
        res["ratio_frames"] = [a["frames"], b["frames"]]
        res["frame_ratio"] = a["frames"] / b["frames"]
        if a["fit_s"] and b["fit_s"]:
            res["fit_ratio"] = a["fit_s"] / b["fit_s"]
        if a["gt_evaluation_s"] is not None and b["gt_evaluation_s"] is not None:
            res["ratio_without_gt_evaluation"] = ((a["wall_s"] - a["gt_evaluation_s"])
                                                  / (b["wall_s"] - b["gt_evaluation_s"]))
        res["per_iteration_ratio"] = {
            k: a["per_iteration_ms"][k] / v for k, v in b["per_iteration_ms"].items()
            if v and a["per_iteration_ms"].get(k) is not None}
    return res


def _fit_spec(simulator: str, frames: int, subject_seed: int, motion_seed: int, sensor: str) -> Any:
    if simulator == "reference":
        from ahs.sensor.reference_sim import ReferenceSpec

        return ReferenceSpec(subject_seed=subject_seed, motion_seed=motion_seed, frames=frames, sensor=sensor)
    from ahs.sensor.simulate import SimulationSpec

    return SimulationSpec(subject_seed=subject_seed, motion_seed=motion_seed, frames=frames, sensor=sensor)


def _simulate_for_fit(out: Path, spec: Any) -> None:
    from ahs.sensor.reference_sim import ReferenceSpec

    if isinstance(spec, ReferenceSpec):
        from ahs.sensor.reference_sim import simulate_reference_sequence

        simulate_reference_sequence(out, spec, quiet=True)
    else:
        from ahs.sensor.simulate import simulate_sequence

        simulate_sequence(out, spec, quiet=True)


def _frames(n: int) -> str:
    return f"{n} frame" + ("" if n == 1 else "s")


def fit_table(res: dict[str, Any]) -> str:
    """The readable table of a :func:`bench_fit` result (one column per frame count)."""
    runs = res["runs"]
    lw, cw = 44, 22

    def line(label: str, cells: Sequence[str]) -> str:
        return f"{label:<{lw}}" + "".join(f"{c:>{cw}}" for c in cells)

    def sec(v: float | None) -> str:
        return "n/a" if v is None else f"{v:.2f} s"

    def union(get: Any) -> list[str]:
        keys: list[str] = []
        for r in runs:
            keys += [k for k in get(r) if k not in keys]
        return keys

    given = ([f"--config {res['config']}"] if res["config"] else []) + [f"--set {o}" for o in res["overrides"]]
    setup = "fit settings: " + " ".join(given) if given else "default fit settings"
    head = (f"ahs bench fit: {res['simulator']} simulator, {res['sensor']} {res['resolution']}, subject "
            f"{res['subject_seed']}, motion {res['motion_seed']}, method {res['method']}, {setup}; "
            f"{res['device']}, {res['variant']}")
    out = [head, ""]
    out.append(line("", [_frames(r["frames"]) for r in runs]))
    out.append(line("simulation (outside the fit)", [sec(r["simulate_s"]) for r in runs]))
    out.append(line("whole fit (wall)", [sec(r["wall_s"]) for r in runs]))
    out.append(line("  of which fit_s (initialised to fitted)", [sec(r["fit_s"]) for r in runs]))
    out.append("time per stage")
    for k in union(lambda r: r["stages"]):
        note = " (in render_setup_s)" if k == "render_coarse_s" else ""
        out.append(line(f"  {k}{note}", [sec(r["stages"].get(k)) for r in runs]))
    out.append(line("  writing the fit folder (write_fit)", [sec(r["write_s"]) for r in runs]))
    out.append(line("  evaluation against gt/ (truth_metrics)", [sec(r["gt_evaluation_s"]) for r in runs]))
    out.append(line("  other", [sec(r["other_s"]) for r in runs]))
    out.append("LM iterations (stage time per iteration, its set-up included)")
    for k in union(lambda r: r["iterations"]):
        cells = []
        for r in runs:
            n, ms = r["iterations"].get(k), r["per_iteration_ms"].get(k)
            cells.append("n/a" if n is None else f"{n} ({'n/a' if ms is None else f'{ms:.0f} ms'})")
        out.append(line(f"  {k}", cells))
    out.append("LM iteration breakdown (s, ms per iteration)")
    for name in union(lambda r: r["breakdown"]):
        for part in union(lambda r, name=name: r["breakdown"].get(name, {})):
            cells = []
            for r in runs:
                v = r["breakdown"].get(name, {}).get(part)
                n = r["iterations"].get(name, 0)
                cells.append("n/a" if v is None else f"{v:.2f} s" + (f" = {1e3 * v / n:.0f} ms" if n else ""))
            key = f"render_{part}_s" if name == "render" else f"stage_{name}_{part}_s"
            out.append(line(f"  {name} {part} ({key})", cells))
    if any(r.get("render_frames") for r in runs):
        cells = []
        for r in runs:
            rf = r.get("render_frames")
            cells.append("n/a" if not rf or "builds" not in rf else
                         f"{rf['frame_iteration_ms']:.1f} ms = {rf['builds']:.2f} builds")
        out.append(line("  render frame-iteration (in BVH builds of the whole mesh, timed after the fit)", cells))
        out.append(line("  render: share of renders that rebuilt the BVH",
                        ["n/a" if not r.get("render_frames") else f"{100 * r['render_frames']['rebuild_fraction']:.0f} %"
                         for r in runs]))
    out.append("accuracy against ground truth (metrics.gt)")
    for k in FIT_ACCURACY:
        cells = []
        for r in runs:
            v = r["accuracy"].get(k)
            cells.append("n/a" if v is None else ("yes" if v else "NO") if isinstance(v, bool) else f"{v:.3f} mm")
        out.append(line(f"  {k}", cells))
    for name in union(lambda r: r["stage_accuracy"]):
        for k in ("rest_mean_mm", "surface_mean_mm"):
            cells = []
            for r in runs:
                v = r["stage_accuracy"].get(name, {}).get(k)
                cells.append("n/a" if v is None else f"{v:.3f} mm")
            out.append(line(f"  after the {name} stage: {k}", cells))
    if res["ratio"] is not None:
        a, b = res["ratio_frames"]
        parts = [f"wall({_frames(a)}) / wall({_frames(b)}) = {res['ratio']:.2f} (frames {res['frame_ratio']:.2f})"]
        if res["ratio_without_gt_evaluation"] is not None:
            parts.append(f"without the evaluation against gt/ {res['ratio_without_gt_evaluation']:.2f}")
        if res["fit_ratio"] is not None:
            parts.append(f"fit_s {res['fit_ratio']:.2f}")
        if res["per_iteration_ratio"]:
            parts.append("ms per LM iteration " + ", ".join(f"{k} {v:.2f}" for k, v in res["per_iteration_ratio"].items()))
        out += ["", "; ".join(parts)]
    return "\n".join(out)


def main_fit(args: Any) -> int:
    res = bench_fit(frames=tuple(args.frames), method=args.method, simulator=args.simulator,
                    subject_seed=args.subject_seed, motion_seed=args.motion_seed,
                    overrides=tuple(args.overrides), config=args.config, workdir=args.keep)
    print(fit_table(res), flush=True)
    write_json(res, args.json)
    return 0
