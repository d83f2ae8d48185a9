"""``ahs bench``: speed measurements (never timed tests).

``ahs bench render`` times one *frame-iteration* of the render-and-compare fitter (what
one LM evaluation with Jacobian costs per frame: pose the control mesh, tessellate
(W), rebuild the BVH, cast the rays, Dr.Jit per-ray derivatives, assign pixels to
terms, residuals and the Jacobian rows of the frame) and, in the same run and on the
same mesh, one BVH build alone; it prints their medians and ratio at the fitter's
default resolution (stride 4: 160x120 for 640x480) and at full resolution, for a
frame-iteration that rebuilds the BVH and for one that keeps it (the fitter rebuilds
only when the surface moved by more than ``rebuild_px``), and the mean
frame-iteration of a short fit, which mixes the two as the fitter does.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["bench_render"]


def _median_ms(xs: list[float]) -> float:
    return float(np.median(xs) * 1e3)


def bench_render(sensor: str = "sr300", level: int = 3, strides: tuple[int, ...] = (4, 1),
                 repeats: int = 20, threads: int | None = None, quiet: bool = False,
                 jacobian: str = "auto") -> dict[str, Any]:
    """Time a render-and-compare frame-iteration against a BVH build of the same mesh.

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

    from ahs.fit.data import prepare_data
    from ahs.fit.render import jacobian_mode
    from ahs.fit.render_energy import RenderEnergyConfig, RenderProblem
    from ahs.fit.metrics import true_params
    from ahs.model.hand import load_hand
    from ahs.sensor.simulate import SimulationSpec, simulate_sequence
    from ahs.sensor.variant import ensure_variant

    variant = ensure_variant(None)
    if threads is not None:
        dr.set_thread_count(int(threads))
    with tempfile.TemporaryDirectory() as tmp:
        gt = simulate_sequence(Path(tmp) / "seq", SimulationSpec(subject_seed=1, frames=1, sensor=sensor),
                               quiet=True)
        data = prepare_data(Path(tmp) / "seq", n_points=400)
    model = load_hand(gt["handedness"])
    truth = true_params(model, gt)
    rng = np.random.default_rng(0)
    rows = []
    for stride in strides:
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

        for _ in range(2):
            frame_iteration(perturbed(1e-3), True)
        q0 = renderer.vertices("hand")
        t_it, t_keep, t_bvh = [], [], []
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
            renderer.set_vertices("hand", q, rebuild=True)
            t_bvh.append(time.perf_counter() - tb)
        kept = 2 * repeats - (prob.counters["rebuilds"] - r0)
        h, w = renderer.shape
        row = {"stride": stride, "resolution": f"{w}x{h}", "rays": h * w, "jacobian": mode,
               "hand_pixels": int(a["n_rendered"]), "residual_rows": int(n_rows), "jacobian_nnz": int(nnz),
               "frame_iteration_ms": _median_ms(t_it), "frame_iteration_kept_bvh_ms": _median_ms(t_keep),
               "kept_bvh": int(kept), "bvh_build_ms": _median_ms(t_bvh)}
        row["ratio"] = row["frame_iteration_ms"] / row["bvh_build_ms"]
        row["ratio_kept_bvh"] = row["frame_iteration_kept_bvh_ms"] / row["bvh_build_ms"]
        row.update(_in_a_fit(model, data, truth, stride, level, jacobian, rng))
        row["ratio_in_fit"] = row["fit_frame_iteration_ms"] / row["bvh_build_ms"]
        rows.append(row)
        if not quiet:
            print(f"ahs bench render: {row['resolution']:>9} ({row['rays']} rays, {row['hand_pixels']} on the hand, "
                  f"{row['residual_rows']} residual rows, {mode} J): frame-iteration {row['frame_iteration_ms']:.1f} ms "
                  f"with a BVH rebuild ({row['ratio']:.2f} builds), {row['frame_iteration_kept_bvh_ms']:.1f} ms "
                  f"keeping it ({row['ratio_kept_bvh']:.2f} builds); one BVH build {row['bvh_build_ms']:.1f} ms",
                  flush=True)
            print(f"ahs bench render: {row['resolution']:>9} in a fit ({row['fit_iterations']} LM iterations from "
                  f"a perturbed start, {row['fit_frame_evaluations']} frame evaluations, "
                  f"{100 * row['fit_rebuild_fraction']:.0f}% of renders rebuilt the BVH): frame-iteration "
                  f"{row['fit_frame_iteration_ms']:.1f} ms = {row['ratio_in_fit']:.2f} BVH builds", flush=True)
    return {"device": _device(variant), "variant": variant, "threads": int(dr.thread_count()),
            "triangles": int(len(model.tessellation(level).triangles)), "level": level, "sensor": sensor,
            "repeats": repeats, "rows": rows}


def _in_a_fit(model, data, truth, stride, level, jacobian, rng) -> dict[str, Any]:
    """Mean cost per frame-iteration of a short render-and-compare fit (one frame; start:
    the truth with every joint off by ~2 degrees and 3 mm of translation).  Below the
    coarse stride the fitter works coarse to fine: the timed stage is the fine one,
    started where the coarse stage converged (as :meth:`RenderFitter.fit` does)."""
    from ahs.fit.render import RenderConfig, RenderFitter
    from ahs.fit.render_energy import RenderEnergyConfig
    from ahs.fit.types import FitParams

    th = truth.theta.copy()
    th[:, 6:] += rng.normal(0, 0.035, th[:, 6:].shape)
    th[:, 3:6] += rng.normal(0, 0.003, th[:, 3:6].shape)
    start = FitParams(truth.core, truth.kappa, th, truth.instance)
    cfg = RenderConfig(iterations=10, jacobian=jacobian, energy=RenderEnergyConfig(stride=stride, level=level))
    if 0 < cfg.coarse_stride and stride < cfg.coarse_stride:
        import dataclasses

        coarse = dataclasses.replace(cfg, energy=dataclasses.replace(cfg.energy, stride=cfg.coarse_stride))
        start = RenderFitter(coarse).fit(model, data, start).params
    fitter = RenderFitter(cfg)
    prob = fitter.problem(model, data, start)
    # The start's render and BVH build are set-up, not iterations: render it once, then
    # count only what the LM iterations add (the start's Jacobian is recounted).
    prob.evaluate(prob.initial_state(start), False)
    prob.counters.update({k: type(v)(0) for k, v in prob.counters.items()})
    out = fitter.fit_problem(prob, start)
    c = prob.counters
    its = max(int(out.extra["render"]["iterations"]), 1)
    # A frame-iteration: all the work on one frame in one LM iteration (the trial
    # evaluation, and the Jacobian evaluation after an accepted step).
    return {"fit_iterations": its, "fit_frame_evaluations": int(c["frame_evaluations"]),
            "fit_rebuild_fraction": c["rebuilds"] / max(c["renders"], 1),
            "fit_frame_iteration_ms": 1e3 * c["frame_s"] / (its * prob.F)}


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
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):  # as the fitter runs (ahs.fit.render)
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
