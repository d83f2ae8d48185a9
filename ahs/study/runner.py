"""``ahs run``: one runner for every experiment config.

A study is a list of independent tasks (simulate a sequence, fit it), each writing
its own folder under ``outputs/<name>/`` atomically; a task whose output exists is
skipped unless ``force``, so a killed study resumes where it stopped.  Tasks run in
a ``concurrent.futures`` executor (local processes by default).  When all tasks are
done, the study's summary (tables, figures) is built from the task outputs only.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable
from concurrent.futures import Executor, ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ahs import __version__
from ahs.config import to_dict
from ahs.io.atomic import write_json
from ahs.study.config import ExperimentConfig, load_experiment


@dataclass(frozen=True)
class Task:
    """One unit of work: ``fn(**kwargs)`` writes ``out`` (a folder) atomically."""

    key: str
    fn: Callable[..., Any]
    kwargs: dict[str, Any]
    out: Path
    after: tuple[str, ...] = ()


def _log(msg: str) -> None:
    print(f"ahs run: {msg}", file=sys.stderr, flush=True)


def _worker_init() -> None:
    # Workers fill the cores themselves: one Dr.Jit thread each (FACTS.md).
    import drjit as dr

    dr.set_thread_count(1)


def task_simulate(out: str, spec: dict[str, Any]) -> str:
    from ahs.sensor.simulate import SimulationSpec, simulate_sequence

    simulate_sequence(out, SimulationSpec(**spec), quiet=True)
    return out


def task_fit(seq: str, out: str, fit: dict[str, Any], overrides: list[str],
             method: str = "correspondence") -> str:
    from ahs.config import apply_overrides, from_dict
    from ahs.fit.run import FitConfig, run_fit

    cfg = from_dict(FitConfig, apply_overrides(fit, overrides), where="experiment fit")
    run_fit(seq, out, method, cfg, quiet=True)
    return out


def task_sample(fit: str, sample: dict[str, Any]) -> str:
    from ahs.config import from_dict
    from ahs.infer.posterior import PosteriorConfig, run_posterior

    run_posterior(fit, from_dict(PosteriorConfig, sample, where="experiment sample"), quiet=True)
    return fit


def run_tasks(tasks: list[Task], executor: Executor | None = None, force: bool = False) -> None:
    """Run ``tasks`` in dependency waves; finished outputs are reused unless ``force``."""
    done = {t.key for t in tasks if not force and t.out.exists()}
    for t in tasks:
        if t.key in done:
            _log(f"{t.key}: done earlier, reused ({t.out})")
    pending = [t for t in tasks if t.key not in done]
    own = executor is None
    ex = executor or ProcessPoolExecutor(max_workers=max(1, min(len(pending), os.cpu_count() or 1)),
                                         initializer=_worker_init)
    try:
        while pending:
            ready = [t for t in pending if all(a in done for a in t.after)]
            if not ready:
                raise RuntimeError("task dependencies cannot be met: " + ", ".join(t.key for t in pending))
            futures = {t.key: ex.submit(t.fn, **t.kwargs) for t in ready}
            for t in ready:
                t0 = time.perf_counter()
                futures[t.key].result()
                done.add(t.key)
                _log(f"{t.key}: finished in {time.perf_counter() - t0:.0f} s")
            pending = [t for t in pending if t.key not in done]
    finally:
        if own:
            ex.shutdown()


def _simulate_task(s: Any, seed: int, hand: str, seq: Path) -> Task:
    """The task that writes the simulated sequence ``seq`` of one subject and hand."""
    return Task(f"simulate s{seed}_{hand}", task_simulate, {
        "out": str(seq),
        "spec": {"subject_seed": seed, "motion_seed": s.motion_seed, "frames": s.frames,
                 "sensor": s.sensor, "hand": hand, "noise": s.noise, "background": s.background},
    }, seq)


def convergence_tasks(cfg: ExperimentConfig, root: Path) -> list[Task]:
    """Simulate each sequence once; fit it with every method (same initialisation)."""
    tasks = []
    s = cfg.simulate
    for seed in s.subject_seeds:
        for hand in s.hands:
            sid = f"s{seed}_{hand}"
            seq = root / "sequences" / sid
            tasks.append(_simulate_task(s, seed, hand, seq))
            for m in cfg.methods:
                out = root / "fits" / f"{sid}_{m}"
                overrides = [f'correspondence.method="{m}"']
                tasks.append(Task(f"fit {sid} {m}", task_fit, {
                    "seq": str(seq), "out": str(out), "fit": cfg.fit, "overrides": overrides,
                }, out, after=(f"simulate {sid}",)))
    return tasks


def summarise_convergence(cfg: ExperimentConfig, root: Path) -> dict[str, Any]:
    """Energy per iteration and per second of each method, from the fits' result.json."""
    from ahs.study.figures import convergence_figure

    curves: dict[str, list[dict[str, Any]]] = {}
    rows = []
    for fit_dir in sorted((root / "fits").iterdir()):
        res = json.loads((fit_dir / "result.json").read_text())
        method = res["config"]["correspondence"]["method"]
        hist = [h for h in res.get("history", []) if "energy" in h]
        curves.setdefault(method, []).append({"run": fit_dir.name, "history": hist})
        rows.append({"run": fit_dir.name, "method": method, "iterations": len(hist),
                     "final_energy": hist[-1]["energy"] if hist else None,
                     "E_d2m_mm": res["metrics"]["E_d2m_mm"], "E_m2d_px": res["metrics"]["E_m2d_px"],
                     "fit_s": res["timings"].get("fit_s")})
    fig = convergence_figure(curves, root / "convergence.png")
    summary = {"experiment": cfg.name, "version": __version__, "runs": rows, "figure": fig.name}
    write_json(root / "summary.json", summary)
    return summary


def calibration_tasks(cfg: ExperimentConfig, root: Path) -> list[Task]:
    """Per subject: simulate, fit (``methods[0]``), sample the shape posterior."""
    tasks = []
    s = cfg.simulate
    method = cfg.methods[0] if cfg.methods else "both"
    sample = dict(cfg.sample)
    sample.setdefault("sampler", {})
    sample["sampler"] = {**sample["sampler"], "progress": False}
    for seed in s.subject_seeds:
        for hand in s.hands:
            sid = f"s{seed}_{hand}"
            seq = root / "sequences" / sid
            fit = root / "fits" / sid
            tasks.append(_simulate_task(s, seed, hand, seq))
            tasks.append(Task(f"fit {sid}", task_fit, {"seq": str(seq), "out": str(fit), "fit": cfg.fit,
                                                      "overrides": [], "method": method},
                              fit, after=(f"simulate {sid}",)))
            tasks.append(Task(f"sample {sid}", task_sample, {"fit": str(fit), "sample": sample},
                              fit / "posterior" / "summary.json", after=(f"fit {sid}",)))
    return tasks


def summarise_calibration(cfg: ExperimentConfig, root: Path) -> dict[str, Any]:
    """Coverage of the true derived quantities by the posterior's central intervals
    (MCMC and Laplace), per quantity and pooled, and a calibration curve."""
    from ahs.study.figures import calibration_figure

    levels = np.round(np.arange(0.1, 1.0, 0.1), 2)
    per: dict[str, dict[str, list[float]]] = {}
    runs = []
    for fit_dir in sorted((root / "fits").iterdir()):
        sfile = fit_dir / "posterior" / "summary.json"
        if not sfile.is_file():
            continue
        doc = json.loads(sfile.read_text())
        row = {"run": fit_dir.name, "tau_max": doc.get("tau_max"), "long_enough": doc.get("long_enough"),
               "quantities": {}}
        for name, q in doc["quantities"].items():
            if "truth" not in q:
                continue
            for tag in ("mcmc", "laplace"):
                st = q[tag]
                # Gaussian level of the truth under each summary (mean, sd): z-score.
                per.setdefault(tag, {}).setdefault(name, []).append((q["truth"] - st["mean"]) / max(st["sd"], 1e-12))
            row["quantities"][name] = {"truth": q["truth"], "mcmc": q["mcmc"], "laplace": q["laplace"]}
        runs.append(row)
    from scipy.stats import norm

    coverage: dict[str, Any] = {}
    for tag, qs in per.items():
        allz = np.concatenate([np.asarray(v) for v in qs.values()]) if qs else np.zeros(0)
        curve = [float(np.mean(np.abs(allz) <= norm.ppf(0.5 + lv / 2))) for lv in levels] if len(allz) else []
        coverage[tag] = {
            "n": int(len(allz)),
            "in50": float(np.mean(np.abs(allz) <= norm.ppf(0.75))) if len(allz) else None,
            "in90": float(np.mean(np.abs(allz) <= norm.ppf(0.95))) if len(allz) else None,
            "curve": {"levels": levels.tolist(), "coverage": curve},
            "per_quantity_in90": {k: float(np.mean(np.abs(np.asarray(v)) <= norm.ppf(0.95))) for k, v in qs.items()},
            "median_abs_z": float(np.median(np.abs(allz))) if len(allz) else None,
            # How much wider (sd factor) the posterior would have to be for 90 % coverage;
            # a tempered likelihood with T = 1 / factor^2 would give about that.
            "sd_factor_for_90": float(np.quantile(np.abs(allz), 0.9) / norm.ppf(0.95)) if len(allz) else None,
            "mean_z": float(np.mean(allz)) if len(allz) else None,
        }
    # Interval coverage as the samplers reported it (empirical quantiles, not Gaussian).
    emp = {}
    for tag in ("mcmc", "laplace"):
        flags50 = [r["quantities"][k][tag]["in50"] for r in runs for k in r["quantities"]]
        flags90 = [r["quantities"][k][tag]["in90"] for r in runs for k in r["quantities"]]
        emp[tag] = {"in50": float(np.mean(flags50)) if flags50 else None,
                    "in90": float(np.mean(flags90)) if flags90 else None}
    fig = calibration_figure(coverage, root / "calibration.png")
    summary = {"experiment": cfg.name, "version": __version__, "subjects": len(runs),
               "coverage_gaussian": coverage, "coverage_quantile": emp, "runs": runs, "figure": fig.name}
    write_json(root / "summary.json", summary)
    return summary


KIND_TASKS = {"convergence": (convergence_tasks, summarise_convergence),
              "calibration": (calibration_tasks, summarise_calibration)}


def run_experiment(path: str | Path, overrides: list[str] | tuple[str, ...] = (), force: bool = False,
                   smoke: bool = False, outputs: str | Path = "outputs",
                   executor: Executor | None = None) -> dict[str, Any]:
    """Run (or resume) the experiment in ``path``; returns its summary."""
    cfg = load_experiment(path, overrides, smoke=smoke)
    root = Path(outputs) / (cfg.name + ("_smoke" if smoke else ""))
    root.mkdir(parents=True, exist_ok=True)
    write_json(root / "config.json", {"config": to_dict(cfg), "source": str(path), "smoke": smoke,
                                      "versions": _versions()})
    make_tasks, summarise = KIND_TASKS[cfg.kind]
    tasks = make_tasks(cfg, root)
    _log(f"{cfg.name}: {len(tasks)} tasks -> {root}")
    run_tasks(tasks, executor, force)
    summary = summarise(cfg, root)
    _log(f"{cfg.name}: summary in {root / 'summary.json'}")
    return summary


def _versions() -> dict[str, Any]:
    from ahs.fit.result import software_versions

    return software_versions()
