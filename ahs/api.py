"""The Python API: what the command line does, as functions.

Everything here is also importable from the package itself (``ahs.fit_depth`` ...)::

    import ahs

    seq = ahs.simulate_sequence("seq", subject_seed=3, frames=10)     # or a real folder
    fit = ahs.fit_sequence("seq", "fit", method="correspondence")
    fit.params.kappa, fit.rest, fit.raw["parameters"]["shape"]["bone_lengths_mm"]

    # Arrays in, a fit out, no folder of one's own (a notebook, a tracker's calibration):
    frames = ahs.read_sequence("seq")                                 # or your own arrays
    fit = ahs.fit_depth(frames.depth_m, frames.intrinsics, stems=frames.stems)   # (N, H, W) metres

    post = ahs.sample_posterior("fit", steps=2000)                   # writes fit/posterior/
    hand = ahs.load_hand("left")                                      # the template model

Each function is the command of the same job (``ahs simulate``, ``ahs fit``, ``ahs
sample``) without its printing: the same checks, the same files, the same errors
(:class:`ahs.errors.InputError` names the file and the problem).
"""

from __future__ import annotations

import dataclasses
import tempfile
from collections.abc import Sequence as Seq
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from ahs.errors import InputError
from ahs.fit.result import FitResult, read_fit
from ahs.io.sequence import Sequence, read_sequence
from ahs.model.hand import HandModel, load_hand
from ahs.imaging.camera import Intrinsics

__all__ = ["fit_sequence", "fit_depth", "read_fit", "read_sequence", "sample_posterior", "simulate_sequence",
           "run_and_report", "load_hand", "FitResult", "Sequence", "HandModel", "Intrinsics"]


def fit_sequence(seq: str | Path, out: str | Path, method: str = "both", config: str | Path | None = None,
                 overrides: Seq[str] = (), start: str | Path | None = None, force: bool = False,
                 quiet: bool = True) -> FitResult:
    """Fit the hand model to a sequence folder and write the fit folder ``out``
    (``ahs fit``; CONTRACT.md "A fit").

    Args:
        seq: the sequence folder (``intrinsics.json`` and 16-bit depth PNGs).
        out: the fit folder to write (new, or an earlier fit replaced with ``force``).
        method: "correspondence" (the paper's), "render" or "both" (the default of
            ``ahs fit``: the correspondence fit refined by render-and-compare).
        config: a TOML file of fit settings; overrides: ``"key=value"`` strings, as
            ``--set`` (e.g. ``"data.n_points=300"``).
        start: an earlier fit of the same sequence to start from.
        quiet: no progress lines on stderr.
    Returns:
        the fit, read back (:func:`ahs.fit.result.read_fit`): parameters, surfaces,
        metrics (with ground truth, ``metrics["gt"]``).
    """
    from ahs.fit.run import load_fit_config, run_fit

    cfg = load_fit_config(config, tuple(overrides))
    run_fit(seq, out, method, cfg, quiet=quiet, start=start, force=force)
    return read_fit(out)


def fit_depth(depth_m: npt.ArrayLike, intrinsics: Intrinsics, handedness: str | None = None,
              method: str = "both", stems: Seq[str] | None = None, config: str | Path | None = None,
              overrides: Seq[str] = (), out: str | Path | None = None, quiet: bool = True) -> FitResult:
    """Fit the hand model to depth images given as an array.

    The images go through the same path as a folder would (they are written as a
    sequence to a temporary folder, quantised to ``intrinsics.depth_unit_mm``, and
    :func:`fit_sequence` fits them), so a fit from arrays is the fit ``ahs fit`` would
    make of the same frames.

    Args:
        depth_m: (N, H, W) z-depth in metres, 0 (or NaN) where there is no measurement;
            H, W those of ``intrinsics``.
        intrinsics: the camera (:class:`ahs.imaging.camera.Intrinsics`).
        handedness: "left" or "right"; None: the intrinsics' (and "left" with a warning
            where it has none).
        method, config, overrides, quiet: as :func:`fit_sequence`.
        stems: a name per frame (default ``000, 001, ...``).  Numbers are frame
            numbers: the motion prior reads the gaps between keyframes from them, and
            ``model.glb``'s animation its times (30 fps), so pass the sequence's own.
        out: also keep the fit folder there; None: the result only.
    Returns:
        the fit (:class:`ahs.fit.result.FitResult`); with ``out`` None its ``path`` and
        ``sequence`` are None (the temporary folders are gone).
    Raises:
        InputError: depth of the wrong shape or with negative values, a bad handedness.
    """
    from ahs.io.sequence import write_sequence

    d = np.array(depth_m, dtype=np.float64)
    if d.ndim == 2:
        d = d[None]
    if d.ndim != 3 or d.shape[1:] != (intrinsics.height, intrinsics.width):
        raise InputError(f"depth has shape {d.shape}, expected (N, {intrinsics.height}, {intrinsics.width}) "
                         "for these intrinsics", "depth_m")
    d[~np.isfinite(d)] = 0.0
    if (d < 0).any():
        raise InputError("depth has negative values (metres, 0 = no measurement)", "depth_m")
    if handedness is not None:
        if handedness not in ("left", "right"):
            raise InputError(f"handedness must be 'left' or 'right', got {handedness!r}", "handedness")
        intrinsics = dataclasses.replace(intrinsics, handedness=handedness)
    names = [f"{i:03d}" for i in range(len(d))] if stems is None else [str(s) for s in stems]
    if len(names) != len(d) or len(set(names)) != len(names):
        raise InputError(f"{len(names)} stems for {len(d)} frames (one distinct name per frame)", "stems")
    with tempfile.TemporaryDirectory(prefix="ahs-fit-depth-") as tmp:
        seq = write_sequence(Path(tmp) / "seq", intrinsics, names, d)
        target = Path(out) if out is not None else Path(tmp) / "fit"
        fit = fit_sequence(seq, target, method=method, config=config, overrides=overrides, quiet=quiet)
    if out is None:
        fit = dataclasses.replace(fit, path=None, sequence=None)
    return fit


def simulate_sequence(out: str | Path, force: bool = False, quiet: bool = True, **spec: Any) -> Path:
    """Simulate a depth sequence of a random subject (``ahs simulate``) into ``out``.

    Args:
        out: the sequence folder to write.
        **spec: fields of :class:`ahs.sensor.simulate.SimulationSpec`: ``subject_seed``,
            ``motion_seed``, ``frames``, ``sensor``, ``hand``, ``noise``, ``background``,
            ``forearm``, ``distance``, ...; ``simulator="reference"`` renders the
            independent full-resolution hand (:mod:`ahs.sensor.reference_sim`).
    Returns:
        ``out`` (with ``gt/``: the true meshes and parameters).
    """
    from ahs.sensor import reference_sim as ref
    from ahs.sensor import simulate as sim

    simulator = spec.pop("simulator", "template")
    if simulator not in ("template", "reference"):
        raise InputError(f"unknown simulator {simulator!r} (expected template or reference)", "simulate_sequence")
    cls = sim.SimulationSpec if simulator == "template" else ref.ReferenceSpec
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(spec) - fields)
    if unknown:
        raise InputError(f"unknown {simulator}-simulator setting {', '.join(unknown)} "
                         f"(known: {', '.join(sorted(fields))})", "simulate_sequence")
    try:
        s = cls(**spec)
    except (TypeError, ValueError) as exc:
        raise InputError(str(exc), "simulate_sequence") from None
    if simulator == "template":
        sim.simulate_sequence(out, s, quiet=quiet, force=force)
    else:
        ref.simulate_reference_sequence(out, s, quiet=quiet, force=force)
    return Path(out)


def sample_posterior(fit: str | Path, config: str | Path | None = None, overrides: Seq[str] = (),
                     steps: int | None = None, walkers: int | None = None, seed: int | None = None,
                     likelihood: str | None = None, temperature: float | None = None,
                     seq: str | Path | None = None, force: bool = False, quiet: bool = True,
                     calibration: str | Path | None = None) -> dict[str, Any]:
    """Sample the shape posterior of a fit with emcee (``ahs sample``) into
    ``fit/posterior/``.  ``steps`` ... ``temperature`` and ``calibration`` ("default",
    "none" or a file, :mod:`ahs.infer.calibration`) override the config (``None``: as
    configured), as the command's options do.

    Returns:
        the content of ``posterior/summary.json`` (digit, palm and per-bone lengths in
        mm with their quantiles; CONTRACT.md).
    """
    from ahs.config import load_config
    from ahs.infer.posterior import PosteriorConfig, run_posterior

    sets = list(overrides)
    for key, v in (("sampler.steps", steps), ("sampler.walkers", walkers), ("sampler.seed", seed),
                   ("likelihood.kind", likelihood), ("likelihood.temperature", temperature),
                   ("calibration", None if calibration is None else str(calibration))):
        if v is not None:
            sets.append(f"{key}={v!r}" if isinstance(v, str) else f"{key}={v}")
    cfg = load_config(PosteriorConfig, config, sets)
    return run_posterior(fit, cfg, quiet=quiet, seq_path=seq, force=force)


def run_and_report(path: str | Path, overrides: list[str] | tuple[str, ...] = (), report: bool | None = None,
                   **kwargs: Any) -> dict[str, Any]:
    """``ahs run``: run (or resume) the experiment, then build its report
    (:func:`ahs.report.build.build_report`) into
    ``outputs/<name>/report/`` unless ``report`` (default: the config's ``report``) is
    false.  Keyword arguments go to :func:`ahs.study.runner.run_experiment`; the
    returned summary gets ``"report"``, the HTML's path, when one was built."""
    from ahs import progress
    from ahs.io.outputs import check_output
    from ahs.report.build import build_report
    from ahs.study.config import load_experiment
    from ahs.study.runner import run_experiment, study_root

    if report is not False:
        # Before any work: a report folder in the way that ahs did not write stops the run.
        cfg = load_experiment(path, overrides, smoke=kwargs.get("smoke", False))
        if report or cfg.report:
            root = study_root(cfg, kwargs.get("outputs", "outputs"), kwargs.get("smoke", False))
            check_output(root / "report", "report", force=True, option="the study's report folder")
    summary = run_experiment(path, overrides, **kwargs)
    if summary.pop("report_wanted") if report is None else report:
        root = Path(summary["root"])
        # The study's own report folder, rebuilt on every run of its tree.
        index = build_report([root], root / "report", force=True)
        progress.say(f"ahs run: {root.name}: report in {index}")
        summary = {**summary, "report": str(index)}
    summary.pop("report_wanted", None)
    return summary
