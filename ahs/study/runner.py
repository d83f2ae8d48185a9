"""``ahs run``: one runner for every experiment config.

A study is a list of independent :class:`Task` s (simulate a sequence, fit it, sample
its shape posterior), each writing its own output under ``outputs/<name>/``
atomically.  A task whose output exists is skipped unless ``force``, so a killed
study resumes where it stopped.  Tasks go to a ``concurrent.futures`` executor as soon
as the tasks they need are done: local processes by default
(:class:`~concurrent.futures.ProcessPoolExecutor`), or a Dask distributed cluster
when ``scheduler`` names one (``tcp://host:8786``).  Every task is a plain function of
JSON-able arguments, seeded, and runs single-threaded, so the same study gives the same
numbers on either.  When all tasks are done, the study's summary (tables, figures) is
built from the task outputs only, and then its report.

Output layout::

    outputs/<name>/
      config.json            the resolved config, its source and the versions
      sequences/<seq>/        simulated sequences (CONTRACT.md layout, with gt/), named by
                              :meth:`~ahs.study.config.SimulateSection.sequence_id`
      fits/<fit>/             one fit each (CONTRACT.md), <fit> = <seq>[_<variant>][_<half>][_<method>]
      fits/<fit>/posterior/   shape posteriors (``ahs sample``), where sampled
      summary.json, *.png     the study's summary
      report/index.html       the report (``ahs run`` builds it with ``ahs report``)

The training split of a study (``--set simulate.split=train``) goes to
``outputs/<name>_train/``, never beside the reported subjects.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Executor, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ahs import progress
from ahs.config import to_dict
from ahs.errors import InputError
from ahs.io.atomic import write_json
from ahs.io.outputs import check_output, claim, is_output
from ahs.study.config import (
    ExperimentConfig,
    fit_name,
    fit_settings,
    load_experiment,
    missing_sequence_folders,
    sequences_in_folder,
)


@dataclass(frozen=True)
class Task:
    """One unit of work: ``fn(**kwargs)`` writes ``out`` atomically.

    Attributes:
        key: unique name, e.g. "fit s3_left_both"; ``after`` refers to keys.
        fn: a module-level function (it is sent to worker processes).
        kwargs: JSON-able arguments.
        out: the file or folder whose existence means "done".
        after: keys of the tasks whose outputs this one reads.
        kind: the kind of output folder ``out`` is (:data:`ahs.io.outputs.KINDS`): then
            "done" means an ahs output of that kind is there, and anything else there
            stops the study before any work (:func:`ahs.io.outputs.check_output`).
    """

    key: str
    fn: Callable[..., Any]
    kwargs: dict[str, Any]
    out: Path
    after: tuple[str, ...] = ()
    kind: str | None = None

    def done(self) -> bool:
        """Whether the task's output is there (complete: outputs are written atomically)."""
        return is_output(self.out, self.kind) if self.kind is not None else self.out.exists()


@dataclass(frozen=True)
class SequenceSpec:
    """One sequence of a study: simulated (with its conditions) or real.

    Attributes:
        sid: its name in the study (folder name under ``sequences/`` for simulated ones).
        path: the sequence folder.
        subject: the simulator's subject seed (None for real sequences).
        hand, noise, frames, sensor: the simulated conditions (None for real sequences).
        simulator: "template" or "reference" (None for real sequences).
    """

    sid: str
    path: Path
    subject: int | None = None
    hand: str | None = None
    noise: str | None = None
    frames: int | None = None
    simulator: str | None = None
    sensor: str | None = None


def _log(msg: str) -> None:
    progress.say(f"ahs run: {msg}")


_PREPARED = False


def _ignore_sigint() -> None:
    """Worker processes leave Ctrl-C to the runner, which stops them (no tracebacks)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _prepare_worker() -> None:
    """One thread per task for Dr.Jit and BLAS: workers fill the cores themselves
    (FACTS.md), and single-threaded BLAS makes results identical across executors."""
    global _PREPARED
    if _PREPARED:
        return
    import drjit as dr
    from threadpoolctl import threadpool_limits

    dr.set_thread_count(1)
    threadpool_limits(1)
    _PREPARED = True


def _run_task(fn: Callable[..., Any], alone: bool, kwargs: dict[str, Any]) -> Any:
    """Run one task in a worker; ``alone``: no other task runs beside it, so a fit may
    run its second pose hypothesis in a child process (:mod:`ahs.fit.forked`; the
    result is the same either way, BLAS being single-threaded in workers)."""
    from ahs.fit import forked

    with forked.shared_cores(not alone):
        return fn(**kwargs)


def task_simulate(out: str, spec: dict[str, Any], force: bool = False, simulator: str = "template") -> str:
    """Write the simulated sequence ``out`` (``ahs simulate --simulator SIMULATOR``):
    ``spec`` is the keyword arguments of :class:`~ahs.sensor.simulate.SimulationSpec`
    (``template``) or :class:`~ahs.sensor.reference_sim.ReferenceSpec` (``reference``)."""
    _prepare_worker()
    if simulator == "reference":
        from ahs.sensor.reference_sim import ReferenceSpec, simulate_reference_sequence

        simulate_reference_sequence(out, ReferenceSpec(**spec), quiet=True, force=force)
    elif simulator == "template":
        from ahs.sensor.simulate import SimulationSpec, simulate_sequence

        simulate_sequence(out, SimulationSpec(**spec), quiet=True, force=force)
    else:
        raise InputError(f"unknown simulator {simulator!r} (expected template, reference)")
    return out


def task_fit(seq: str, out: str, fit: dict[str, Any], overrides: list[str],
             method: str = "correspondence", start: str | None = None, force: bool = False) -> str:
    """Fit ``seq`` into ``out`` (``ahs fit``), optionally starting from the fit ``start``."""
    _prepare_worker()
    from ahs.config import apply_overrides, from_dict
    from ahs.fit.run import FitConfig, run_fit

    cfg = from_dict(FitConfig, apply_overrides(fit, overrides), where="experiment fit")
    run_fit(seq, out, method, cfg, quiet=True, start=start, force=force)
    return out


def task_sample(fit: str, sample: dict[str, Any], force: bool = False) -> str:
    """Sample the shape posterior of ``fit`` into ``fit/posterior`` (``ahs sample``)."""
    _prepare_worker()
    from ahs.config import from_dict
    from ahs.infer.posterior import PosteriorConfig, run_posterior

    run_posterior(fit, from_dict(PosteriorConfig, sample, where="experiment sample"), quiet=True, force=force)
    return fit


# -- executors --------------------------------------------------------------------------------
def make_executor(scheduler: str | None, n_tasks: int, jobs: int | None = None
                  ) -> tuple[Executor, Callable[[], None]]:
    """The executor for ``scheduler`` and a function that releases it.

    ``None``: local worker processes, ``jobs`` of them (default one per usable core; at
    most ``n_tasks``).  Otherwise the address of a Dask distributed scheduler; its
    workers need ``ahs`` installed (``jobs`` does not apply: the cluster sizes itself).
    """
    if jobs is not None and not (isinstance(jobs, int) and jobs >= 1):
        raise InputError(f"--jobs must be a whole number >= 1, got {jobs!r}")
    if scheduler is None:
        from ahs.fit.forked import usable_cores

        n = usable_cores() if jobs is None else jobs
        ex = ProcessPoolExecutor(max_workers=max(1, min(n_tasks, n)), initializer=_ignore_sigint)

        def close() -> None:
            # Called when every task is done, or on Ctrl-C / an error: then the running
            # tasks are stopped at once (their outputs are atomic, nothing half-written
            # remains) instead of being waited for.
            procs = list((getattr(ex, "_processes", None) or {}).values())
            ex.shutdown(wait=False, cancel_futures=True)
            for p in procs:
                if p.is_alive():
                    p.terminate()
            for p in procs:
                p.join(timeout=10)

        return ex, close
    try:
        from distributed import Client
    except ImportError:  # an optional extra: only --scheduler needs it
        raise InputError("--scheduler needs Dask distributed, which is not installed: "
                         "pip install 'ahs[distributed]' (or 'dask[distributed]')") from None
    try:
        client = Client(scheduler, timeout="20s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise InputError(f"--scheduler: cannot reach a Dask scheduler at {scheduler} ({exc})") from None
    n = len(client.scheduler_info().get("workers", {}))
    _log(f"Dask scheduler {scheduler}: {n} workers")
    ex = client.get_executor(pure=False)
    # Workers that join later still get work: with none yet, no limit.
    ex.ahs_slots = sum(w.get("nthreads", 1) for w in client.scheduler_info().get("workers", {}).values()) or None

    def close() -> None:
        ex.shutdown(wait=False)
        client.close()

    return ex, close


def run_tasks(tasks: list[Task], executor: Executor | None = None, force: bool = False,
              slots: int | None = None) -> None:
    """Run ``tasks``, each as soon as those it needs are done; finished outputs are
    reused unless ``force``.

    At most ``slots`` tasks are handed to the executor at once (default: its worker
    count), so that tasks start in list order and the logged times are run times.  A
    failing task stops new submissions; the running ones finish (their outputs are
    kept for the next run) and the first error is raised.
    """
    keys = {t.key for t in tasks}
    for t in tasks:
        missing = [a for a in t.after if a not in keys]
        if missing:
            raise ValueError(f"task {t.key} needs unknown tasks {missing}")
    done = {t.key for t in tasks if not force and t.done()}
    n_total, n_reused = len(tasks), len(done)
    if n_reused:
        _log(f"{n_reused} of {n_total} tasks done earlier, reused")
    pending = [t for t in tasks if t.key not in done]
    if not pending:
        return
    close = None
    if executor is None:
        executor, close = make_executor(None, len(pending))
    ex = executor
    n_slots = slots or getattr(ex, "_max_workers", None) or getattr(ex, "ahs_slots", None) or len(pending)
    running: dict[Future, tuple[Task, float]] = {}
    error: BaseException | None = None
    # On a terminal: tasks done of all, those running, the time left (tqdm's rate
    # counts the tasks of this run only, not those reused).
    live = progress.bar(n_total, "ahs run", unit="task", initial=n_reused)
    try:
        while pending or running:
            if error is None:
                ready = [t for t in pending if all(a in done for a in t.after)]
                for t in ready:
                    if len(running) >= n_slots:
                        break
                    # A task that runs alone (nothing else running or ready, e.g. the
                    # quickstart's correspondence fit that its "both" fit waits for) may
                    # use a second process of its own (ahs.fit.forked); others leave
                    # the cores to the pool.
                    alone = not running and len(ready) == 1
                    running[ex.submit(_run_task, t.fn, alone, t.kwargs)] = (t, time.perf_counter())
                    pending.remove(t)
                    progress.detail(f"ahs run: {t.key}: started")
                    live.postfix(running=len(running))
            if not running:
                if error is None and pending:
                    raise RuntimeError("task dependencies cannot be met: " + ", ".join(t.key for t in pending))
                break
            # On a terminal the display ticks every second while a long task runs.
            finished, _ = wait(list(running), timeout=1.0 if live.shown else None, return_when=FIRST_COMPLETED)
            if not finished:
                live.refresh()
                continue
            for fut in finished:
                t, t0 = running.pop(fut)
                exc = fut.exception()
                if exc is not None:
                    _log(f"{t.key}: failed ({exc})")
                    error = error or exc
                    continue
                done.add(t.key)
                _log(f"[{len(done)}/{n_total}] {t.key}: finished in {time.perf_counter() - t0:.0f} s")
                live.update(1, running=len(running))
    finally:
        live.close()
        if close is not None:
            close()
    if error is not None:
        raise error


# -- the tasks of a study ------------------------------------------------------------------
def study_sequences(cfg: ExperimentConfig, root: Path, config_dir: Path) -> list[SequenceSpec]:
    """The study's sequences: the real ``sequences`` and those found in ``sequences_in``
    (absent folders give none), or the simulated grid of the split being run."""
    if cfg.real:
        paths = [(config_dir / q).resolve() for q in cfg.sequences]
        for folder in cfg.sequences_in:
            paths += [q.resolve() for q in sequences_in_folder(config_dir / folder)]
        out = [SequenceSpec(q.name, q) for q in paths]
        names = [q.sid for q in out]
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise InputError(f"two sequences are called {twice[0]} (the study names sequences by their folder); "
                             "rename one")
        return out
    s = cfg.simulate
    out = []
    for cond in s.grid():
        sid = s.sequence_id(cond)
        out.append(SequenceSpec(sid, root / "sequences" / sid, cond["subject"], cond["hand"], cond["noise"],
                                cond["frames"], cond["simulator"], cond["sensor"]))
    return out


def study_tasks(cfg: ExperimentConfig, root: Path, config_dir: Path, force: bool = False) -> list[Task]:
    """Per sequence: simulate it (if simulated, with its simulator); fit it with every
    variant and method, and in a ``split_half`` study each half of its frames separately
    ("both" refines the "correspondence" fit of the same variant and half when the study
    has both); sample the posterior of the fits of
    :attr:`ExperimentConfig.sampled_methods`.  ``force``: the tasks replace their earlier
    outputs (ahs's only)."""
    tasks = []
    s = cfg.simulate
    sample = dict(cfg.sample)
    sample["sampler"] = {**sample.get("sampler", {}), "progress": False}
    for seq in study_sequences(cfg, root, config_dir):
        after: tuple[str, ...] = ()
        if seq.subject is not None:
            cond = {"subject": seq.subject, "hand": seq.hand, "noise": seq.noise, "frames": seq.frames,
                    "sensor": seq.sensor, "simulator": seq.simulator}
            tasks.append(Task(f"simulate {seq.sid}", task_simulate,
                              {"out": str(seq.path), "spec": s.spec(cond), "force": force,
                               "simulator": seq.simulator},
                              seq.path, kind="sequence"))
            after = (f"simulate {seq.sid}",)
        for variant in sorted(cfg.variants) or [None]:
            for half in cfg.halves:
                settings = fit_settings(cfg, variant, half)
                for m in cfg.methods:
                    name = fit_name(cfg, seq.sid, variant, m, half)
                    out = root / "fits" / name
                    if cfg.kind == "convergence":
                        kw = {"method": "correspondence", "overrides": [f'correspondence.method="{m}"']}
                        dep = after
                    elif m == "both" and "correspondence" in cfg.methods:
                        corr = fit_name(cfg, seq.sid, variant, "correspondence", half)
                        kw = {"method": "both", "overrides": [], "start": str(root / "fits" / corr)}
                        dep = after + (f"fit {corr}",)
                    else:
                        kw = {"method": m, "overrides": []}
                        dep = after
                    tasks.append(Task(f"fit {name}", task_fit,
                                      {"seq": str(seq.path), "out": str(out), "fit": settings, **kw, "force": force},
                                      out, after=dep, kind="fit"))
                    if m in cfg.sampled_methods:
                        tasks.append(Task(f"sample {name}", task_sample,
                                          {"fit": str(out), "sample": sample, "force": force},
                                          out / "posterior", after=(f"fit {name}",), kind="posterior"))
    return tasks


# -- running a study ---------------------------------------------------------------------------
#: Config keys whose change makes earlier task outputs stale.
_TASK_KEYS = ("kind", "methods", "simulate", "sequences", "sequences_in", "split_half", "variants", "fit", "sample",
              "sample_methods")


def _stale_keys(old: Any, new: Any, prefix: str = "") -> list[str]:
    """Keys (dotted) of ``old`` whose values differ in ``new``; keys ``old`` lacks
    (added to the schema since) count as unchanged."""
    if isinstance(old, dict) and isinstance(new, dict):
        out = []
        for k, v in old.items():
            out += _stale_keys(v, new.get(k), f"{prefix}{k}.")
        return out
    return [] if old == new else [prefix.rstrip(".")]


def study_root(cfg: ExperimentConfig, outputs: str | Path = "outputs", smoke: bool = False) -> Path:
    """``outputs/<name>``: the study's tree; ``<name>_train`` for the training split
    (``simulate.split = "train"``), and ``_smoke`` after either for the smoke size."""
    train = not cfg.real and cfg.simulate.split == "train"
    return Path(outputs) / (cfg.name + ("_train" if train else "") + ("_smoke" if smoke else ""))


def _check_study_root(root: Path) -> None:
    """A study's tree is resumed only where ahs wrote it: a non-empty folder without a
    study marker (or with another kind's) is refused before any work."""
    if root.is_symlink() or (root.exists() and not root.is_dir()):
        raise InputError("the study's outputs folder is not a folder; refusing to touch it", root)
    if root.is_dir() and any(root.iterdir()) and not is_output(root, "study"):
        raise InputError("the study's outputs folder holds files that ahs did not write (no study marker); "
                         "refusing to touch it (use another --outputs)", root)


def _check_outputs_match(root: Path, resolved: dict[str, Any]) -> None:
    f = root / "config.json"
    if not f.is_file():
        return
    try:
        old = json.loads(f.read_text()).get("config", {})
    except (json.JSONDecodeError, UnicodeDecodeError, AttributeError):
        raise InputError("unreadable config.json; remove the folder or run with --force", f) from None
    stale = [k for key in _TASK_KEYS if key in old for k in _stale_keys(old[key], resolved.get(key), key + ".")]
    if stale:
        raise InputError(f"these outputs were made with another config ({', '.join(stale[:4])} differ); "
                         "run with --force to redo them or use another --outputs", f)


def run_experiment(path: str | Path, overrides: list[str] | tuple[str, ...] = (), force: bool = False,
                   smoke: bool = False, outputs: str | Path = "outputs",
                   executor: Executor | None = None, scheduler: str | None = None,
                   jobs: int | None = None) -> dict[str, Any]:
    """Run (or resume) the experiment in ``path``; returns its summary.

    Args:
        path: an ``experiments/*.toml`` file.
        overrides: ``--set key=value`` strings.
        force: redo finished tasks.
        smoke: the config's ``[smoke]`` size; outputs go to ``<name>_smoke``.
        outputs: the outputs root.
        executor: run the tasks here (tests); else :func:`make_executor` (``scheduler``).
        scheduler: address of a Dask distributed scheduler; None: local processes.
        jobs: local worker processes (``--jobs``; default one per usable core).

    A study of given sequences that finds none (its ``sequences_in`` folders are not
    there) is skipped: one line says why, nothing is written, and the returned summary
    has no runs and a ``"skipped"`` reason.

    The report is built downstream, by :func:`ahs.api.run_and_report`.
    """
    cfg = load_experiment(path, overrides, smoke=smoke)
    if Path(outputs).exists() and not Path(outputs).is_dir():
        raise InputError("--outputs: exists and is not a folder", outputs)
    root = study_root(cfg, outputs, smoke)
    _check_study_root(root)
    resolved = to_dict(cfg)
    if not force:
        _check_outputs_match(root, resolved)
    config_dir = Path(path).resolve().parent
    missing = missing_sequence_folders(cfg, config_dir)
    for folder in missing:
        _log(f"{cfg.name}: skipping sequences_in {folder}: not there (resolved to "
             f"{(config_dir / folder).resolve()})")
    seqs = study_sequences(cfg, root, config_dir)
    if not seqs:
        why = (f"no sequences: {', '.join(missing)} not there (the real frames are not beside this checkout)"
               if missing else "no sequences")
        _log(f"{cfg.name}: skipped, {why}; nothing written")
        return {"experiment": cfg.name, "kind": cfg.kind, "runs": [], "skipped": why, "root": str(root),
                "report_wanted": False}
    tasks = study_tasks(cfg, root, config_dir, force=force)
    for t in tasks:
        if t.kind is not None and (force or not t.done()):
            # Before any work: whatever is in the way of a task and is not ahs's earlier
            # output of that task stops the study (a done task is reused, not touched).
            check_output(t.out, t.kind, force=True, option=t.key)
    close = None
    if executor is None and any(force or not t.done() for t in tasks):
        # Before anything is written: an unreachable scheduler leaves no outputs.
        executor, close = make_executor(scheduler, len(tasks), jobs)
    try:
        root.mkdir(parents=True, exist_ok=True)
        write_json(root / "config.json", {"config": resolved, "source": str(path), "smoke": smoke,
                                          "overrides": list(overrides), "versions": _versions()})
        claim(root, "study", root / "config.json")
        _log(f"{cfg.name}: {len(tasks)} tasks -> {root}")
        run_tasks(tasks, executor, force)
    finally:
        if close is not None:
            close()
    from ahs.study.summary import SUMMARIES

    summary = SUMMARIES[cfg.kind](cfg, root, seqs)
    _log(f"{cfg.name}: summary in {root / 'summary.json'}")
    return {**summary, "root": str(root), "report_wanted": cfg.report}


def _versions() -> dict[str, Any]:
    from ahs.fit.result import software_versions

    return {**software_versions(), "ahs_commit": _git_commit()}


def _git_commit() -> str | None:
    """The checkout's commit (None outside a git checkout): which code made the outputs."""
    import subprocess

    try:
        r = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent,
                           capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return r.stdout.strip() or None if r.returncode == 0 else None
