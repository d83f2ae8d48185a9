"""``ahs fit``: from a sequence folder to a fit folder (CONTRACT.md).

The stages, each announced on stderr: read the sequence, segment and subsample it
(:mod:`ahs.fit.data`), initialise without ground truth (:mod:`ahs.fit.init`), fit
(:mod:`ahs.fit.correspondence`, :mod:`ahs.fit.render`, or the first then the
second with ``both``), measure (:mod:`ahs.fit.metrics`; ground-truth
metrics only when the sequence has ``gt/``, and only after fitting), write the
fit atomically (:mod:`ahs.fit.result`).
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ahs import progress
from ahs.config import load_config, to_dict
from ahs.errors import InputError
from ahs.fit.correspondence import CorrespondenceConfig, CorrespondenceFitter
from ahs.fit.init import InitConfig, other_hand_message
from ahs.io.outputs import check_output
from ahs.fit.render import RenderConfig, RenderFitter
from ahs.fit.types import METHODS  # defined there (light) for the command line; ahs.fit.run.METHODS stays


@dataclass(frozen=True)
class DataConfig:
    """Data preparation.

    Attributes:
        n_points: hand points per frame used by the fit (spatially even subsample).
            500, the size every shipped study fits at (the held-out accuracy of the
            README is measured there); 800 cost the 15-frame bench fit's shape stage
            7.1 s per LM iteration against 5.6 s, for no accuracy the studies saw.
            1500 on the reference simulator's training subjects 100-105 (15 frames,
            correspondence fits): bone MAE 1.70 -> 1.61 mm, rest model 0.79 -> 0.75
            mm, posed surfaces 1.52 -> 1.44 mm, for 2.2 times the fit time; the fitted
            bones follow their own departures from the template's proportions a little
            more (signed error against departure, mm per mm: slope -0.46 -> -0.37).
            So the phalanges' shrinkage is in part the data's, and points buy it back
            slowly.
        seed: seed of the subsample.
        frames: which of the sequence's frames are fitted: ``"all"``, or ``"even"`` /
            ``"odd"``: the 1st, 3rd, 5th, ... / the 2nd, 4th, ... frame of the folder in
            frame order (positions 0, 2, 4, ... / 1, 3, ...; frames the reader skips
            keep their places, so a bad frame never moves others to the other half).
            The two halves of a sequence give two independent fits of one hand
            (``split_half`` studies, :mod:`ahs.study`); see
            :func:`ahs.fit.data.select_frames`.
        max_normal_angle_deg: a pixel is left out of the fitted points where the depth
            changes towards a neighbour faster than a surface inclined at this angle to
            the ray would make it (:func:`ahs.imaging.camera.normals_from_depth`): a
            discontinuity, or a grazing or very noisy measurement.  Grazing depth is
            biased inwards on convex surfaces by any lateral blur or jitter of the
            sensor (``E[z(u + d)] = z(u) + z'' s^2 / 2``, and ``z''`` grows as
            ``1 / cos^3`` towards a silhouette).  Measured: a correspondence fit
            started at the true parameters of training subject 101 (template
            simulator, Kinect v2) drifted to a rest model 0.9 % too small (0.322 mm)
            at 80; at 70 / 60 it stayed within 0.5 / 0.1 % (0.259 / 0.233 mm).  From
            the automatic initialisation the 60 limit helped that subject (0.344 ->
            0.259 mm) but hurt reference-simulator subjects 103 and 105 (0.618 ->
            0.800, 0.559 -> 0.631 mm), and at 70 subject 103 still lost (0.729 mm,
            worse than its best-scaled template's 0.677): there the fit at 80 is not
            small (global scale 0.960 -> 0.969 at 70, overshooting), so the default
            stays at 80.
    """

    n_points: int = 500
    seed: int = 0
    frames: str = "all"
    max_normal_angle_deg: float = 80.0

    def __post_init__(self) -> None:
        from ahs.fit.data import FRAME_SELECTIONS

        if not 10.0 <= self.max_normal_angle_deg <= 89.0:
            raise ValueError(f"max_normal_angle_deg must be between 10 and 89, got {self.max_normal_angle_deg}")

        if not 50 <= self.n_points <= 20000:
            raise ValueError(f"n_points must be between 50 and 20000, got {self.n_points}")
        if self.frames not in FRAME_SELECTIONS:
            raise ValueError(f"frames must be one of {', '.join(FRAME_SELECTIONS)}, got {self.frames!r}")


@dataclass(frozen=True)
class ModelConfig:
    """The hand model fitted.

    Attributes:
        surface: "loop" (the Loop subdivision limit surface, the paper's model) or
            "linear" (the piecewise-linear control mesh; the ablation of Taylor et al.
            2014, Sec. 5).
    """

    surface: str = "loop"

    def __post_init__(self) -> None:
        from ahs.model.hand import SURFACES

        if self.surface not in SURFACES:
            raise ValueError(f"surface must be one of {', '.join(SURFACES)}, got {self.surface!r}")


@dataclass(frozen=True)
class FitConfig:
    """Everything ``ahs fit`` can be told (TOML sections ``[model]``, ``[data]``, ``[init]``,
    ``[correspondence]``, ``[correspondence.energy]``, ``[render]``, ``[render.energy]``)."""

    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    init: InitConfig = field(default_factory=InitConfig)
    correspondence: CorrespondenceConfig = field(default_factory=CorrespondenceConfig)
    render: RenderConfig = field(default_factory=RenderConfig)


def load_fit_config(path: str | Path | None = None, overrides: tuple[str, ...] | list[str] = ()) -> FitConfig:
    """Defaults, then the TOML file, then ``--set`` overrides (one-line errors)."""
    return load_config(FitConfig, path, overrides)


def _stage(msg: str, quiet: bool) -> None:
    progress.say(f"ahs fit: {msg}", quiet)


def run_fit(
    seq_path: str | Path,
    out: str | Path,
    method: str = "correspondence",
    config: FitConfig | None = None,
    quiet: bool = False,
    start: str | Path | None = None,
    force: bool = False,
) -> dict[str, Any]:
    """Fit the hand model to a sequence and write ``out``; returns the metrics.

    ``out`` follows the output policy (:func:`ahs.io.outputs.check_output`): a new or
    empty folder, or an earlier fit replaced only with ``force``; never the sequence,
    ``start``, or a folder holding or inside either.  The fit is written before it is
    evaluated against ground truth (``gt/``, best effort): an evaluation that cannot
    read the truth is a warning and nulls in ``metrics.gt``, never a lost fit.

    ``start`` is an earlier fit folder of the same sequence: its parameters replace
    the automatic initialisation.  With ``method="both"`` and a correspondence fit as
    ``start``, only the render-and-compare stage runs, and the correspondence stage's
    record (metrics, energies, timings, history) is taken from ``start``; ``fit_s``
    then counts both stages.
    """
    from ahs.fit.data import prepare_data
    from ahs.fit.init import initialise
    from ahs.fit.result import compute_metrics, update_result, write_fit
    from ahs.io.sequence import read_sequence
    from ahs.model.hand import load_hand

    if method not in METHODS:
        raise InputError(f"unknown method {method!r} (expected {', '.join(METHODS)})")
    cfg = config or FitConfig()
    out = Path(out)
    check_output(out, "fit", force, inputs=(seq_path, start))
    if start is not None and not (Path(start) / "result.json").is_file():
        raise InputError("--start: not a fit folder (no result.json)", start)
    t0 = time.perf_counter()
    # Everything about the input is checked before the first progress line, so bad
    # input gives one line only; skipped frames are announced by the readers' warnings.
    seq = read_sequence(seq_path)
    data = prepare_data(seq, n_points=cfg.data.n_points, seed=cfg.data.seed, frames=cfg.data.frames,
                        max_normal_angle_deg=cfg.data.max_normal_angle_deg)
    model = load_hand(data.handedness, cfg.model.surface)
    if method in ("render", "both"):
        from ahs.imaging.variant import ensure_variant

        ensure_variant()  # a Dr.Jit that cannot run (old LLVM, no GPU) is one line before any work
    t1 = time.perf_counter()
    for message in motion_warnings(data):
        warnings.warn(message, stacklevel=2)
    first, record = _start_outcome(start, method, data, model) if start is not None else (None, None)
    which = "" if cfg.data.frames == "all" else f" ({cfg.data.frames} frames only)"
    _stage(f"read {seq.path}: {len(seq.stems)} frames {seq.intrinsics.width}x{seq.intrinsics.height}{which}; "
           f"segmented {data.n_frames} frames ({len(data.skipped)} skipped), {cfg.data.n_points} points each, "
           f"{data.handedness} hand", quiet)
    if first is not None:
        init, info = first.params, {"start": str(start)}
        _stage(f"starting from {start}", quiet)
    else:
        init, info = initialise(model, data, cfg.init, return_info=True)
        if cfg.init.handedness_check_frames > 0:
            message = other_hand_message(data, cfg.init, info, cfg.model.surface, cfg.init.handedness_check_frames)
            if message is not None:
                warnings.warn(message, stacklevel=2)
    t2 = time.perf_counter()
    _stage(f"initialised (scale {init.kappa[0]:.3f}) in {t2 - t1:.1f} s", quiet)
    stages: dict[str, Any] = {}
    stage_params: dict[str, Any] = {}
    timings: dict[str, float] = {"prepare_s": t1 - t0, "init_s": t2 - t1}
    params, outcome = init, first
    start_fit_s = float(first.timings.get("fit_s", 0.0)) if first is not None else 0.0
    plan = METHOD_STAGES[method]
    for i, name in enumerate(plan):
        if i == 0 and record is not None and len(plan) > 1:
            stages[name] = record  # ``start`` is this stage, fitted before
            continue
        before = plan[i - 1] if i > 0 else None
        if before is not None and before not in stages:  # the stage before, fitted here, gets its record
            t_m = time.perf_counter()
            stages[before] = _stage_record(outcome, compute_metrics(model, params, data, truth=False))
            stage_params[before] = params
            timings[f"{before}_metrics_s"] = time.perf_counter() - t_m
            _stage("{}: E_d2m {E_d2m_mm:.2f} mm, E_m2d {E_m2d_px:.2f} px".format(
                before, **stages[before]["metrics"]), quiet)
        cb, close_display = progress.lm_display("ahs fit", quiet)
        fitter = _fitter(name, cfg, quiet, cb)
        try:
            got = fitter.fit(model, data, params)
        finally:
            close_display()
        # A refinement keeps what it refined (a stage before, or ``start``); a
        # correspondence fit from ``start`` replaces it.
        outcome = _merge(outcome, got) if outcome is not None and name == "render" else got
        params = outcome.params
    assert outcome is not None
    t3 = time.perf_counter()
    _stage(f"fitted in {t3 - t2:.1f} s, energy {outcome.energies.get('total', float('nan')):.4g}", quiet)
    metrics = compute_metrics(model, outcome.params, data, truth=False)
    if stages:
        stages[plan[-1]] = _stage_record(outcome, metrics)
        metrics = {**metrics, "stages": stages}
    t4 = time.perf_counter()
    timings = {**outcome.timings, **timings, "fit_s": t3 - t2 + start_fit_s, "metrics_s": t4 - t3}
    if start is not None:
        timings["start_fit_s"] = start_fit_s
    outcome = dataclasses.replace(
        outcome, method=method, timings=timings, config=to_dict(cfg) | {"method": method},
        extra={**outcome.extra, "init": info},
    )
    write_fit(out, outcome, model, data, metrics)
    for message in poor_fit_warnings(data, metrics):
        warnings.warn(message, stacklevel=2)
    _stage(f"E_d2m {metrics['E_d2m_mm']:.2f} mm, E_m2d {metrics['E_m2d_px']:.2f} px; wrote {out}", quiet)
    changes, reasons = _evaluate(model, data, seq.path, outcome.params, stage_params, staged=bool(stages))
    if changes:
        update_result(out, changes, reasons)
        metrics = {**metrics, "gt": changes[("metrics", "gt")]}
    return metrics


def evaluate_fit(fit_dir: str | Path, seq_path: str | Path | None = None, quiet: bool = False) -> dict[str, Any]:
    """Score a written fit against its sequence's ground truth again, with this
    version's metrics, and store them in its ``result.json`` (``metrics.gt``); returns
    them.

    Why: the measures of what a personalisation gives the user grow (a new baseline, a
    new share), and a study's fits should not be refitted to be scored by them.  Only
    the evaluation is redone: the parameters, energies and the other metrics stay as
    the fit wrote them.  For a ``both`` fit the final (render) stage is rescored; the
    correspondence stage's record keeps the metrics it was written with (its
    parameters are not kept; its own ``correspondence`` fit folder has them).

    Args:
        fit_dir: a fit folder written by ``ahs fit``.
        seq_path: the sequence (default: the one ``result.json`` records).
    Raises:
        InputError: not a fit folder, the sequence missing or without ``gt/``, or its
            frames not the fit's.
    """
    from ahs.fit.data import prepare_data
    from ahs.fit.result import read_fit, update_result
    from ahs.io.sequence import read_sequence
    from ahs.model.hand import load_hand

    fit = read_fit(fit_dir)
    src = Path(seq_path) if seq_path is not None else fit.sequence
    if src is None:
        raise InputError("result.json records no sequence; name it with --seq", Path(fit_dir) / "result.json")
    if not src.is_dir():
        raise InputError("no such sequence folder (name it with --seq)", src)
    if not (src / "gt").is_dir():
        raise InputError("no ground truth (gt/) in this sequence", src)
    seq = read_sequence(src)
    missing = [s for s in fit.stems if s not in seq.stems]
    if missing:
        raise InputError(f"the fit's frames {missing[:3]} are not in this sequence", src)
    d = fit.config.get("data", {}) if isinstance(fit.config.get("data"), dict) else {}
    defaults = FitConfig().data
    data = prepare_data(seq, n_points=d.get("n_points", defaults.n_points), seed=d.get("seed", defaults.seed),
                        frames=d.get("frames", defaults.frames),
                        max_normal_angle_deg=d.get("max_normal_angle_deg", defaults.max_normal_angle_deg))
    if tuple(data.stems) != tuple(fit.stems):
        raise InputError(f"the sequence gives frames {list(data.stems)[:3]}..., the fit has "
                         f"{list(fit.stems)[:3]}...", src)
    model = load_hand(fit.handedness, fit.config.get("model", {}).get("surface", "loop"))
    progress.say(f"ahs evaluate: scoring {fit_dir} against {src / 'gt'}", quiet)
    changes, reasons = _evaluate(model, data, seq.path, fit.params, {},
                                 staged="render" in (fit.metrics.get("stages") or {}))
    update_result(fit_dir, changes, reasons)
    return changes[("metrics", "gt")] or {}


#: A frame is reported as poorly fitted (:func:`poor_fit_warnings`) when its E_d2m is
#: above both this (mm) and :data:`POOR_FIT_RATIO` times the median of the other
#: frames'.  Over the 3036 frames of the studies' fits (outputs of fit_comparison,
#: personalisation and uncertainty_study) that names 8: four frames of render-only fits
#: from the automatic start (4.9-6.7 mm against 1.8-2.5 mm) and one side view of
#: reference subject 209 (3.1-3.6 mm against 0.7 mm), each a pose the fit got wrong.
POOR_FIT_MM = 3.0
POOR_FIT_RATIO = 2.5
#: A sequence is also reported when its median frame's E_m2d is above this (px): of the
#: studies' 246 fits the largest is 4.8 px; intrinsics with fx and fy ten times too
#: large gave 13.2 px (and E_d2m only 2.5 mm).
POOR_SILHOUETTE_PX = 8.0


def motion_warnings(data: Any) -> list[str]:
    """One line per pair of keyframes that the motion term does not tie
    (:func:`ahs.fit.data.motion_gaps`: their hands are too far apart)."""
    import numpy as np

    from ahs.fit.data import hand_steps, keyframe_gaps, motion_gaps

    gaps, cut, steps = keyframe_gaps(data.stems), motion_gaps(data), hand_steps(data)
    out = []
    for i in np.flatnonzero(np.isinf(cut)):
        a, b = data.frames[i], data.frames[i + 1]
        d = float(steps[i])
        far = f"{d:.2f} m" if d >= 1 else f"{100 * d:.0f} cm"
        out.append(f"{Path(data.source) / (b.stem + '.png')}: the hand is {far} from where it is in "
                   f"{a.stem}.png, {gaps[i]:g} video frame(s) before: too far for one motion, so the motion term "
                   f"does not tie the two frames (one of them may show something else)")
    return out


def poor_fit_warnings(data: Any, metrics: dict[str, Any]) -> list[str]:
    """One line per frame that the fitted model does not explain: its E_d2m above
    :data:`POOR_FIT_MM` and :data:`POOR_FIT_RATIO` times the other frames' median
    (a pose the fit got wrong, a segment that is not the hand); before them, for the
    sequence, one line when its median frame's E_d2m is above :data:`POOR_FIT_MM` and
    one when its median frame's E_m2d is above :data:`POOR_SILHOUETTE_PX` (measured: depth
    in the wrong unit, 8 or 0.1 times the true one, gave 4.1 and 4.3 mm with a hand of
    normal size fitted to part of the data; of the studies' 246 fits, two render-only
    fits from the automatic start, 3.1 and 3.3 mm)."""
    import numpy as np

    per = {s: float(m["E_d2m_mm"]) for s, m in metrics.get("per_frame", {}).items()
           if m.get("E_d2m_mm") is not None and np.isfinite(m["E_d2m_mm"])}
    out = []
    typical = float(np.median(list(per.values()))) if per else 0.0
    if typical > POOR_FIT_MM:
        out.append(f"{data.source}: the fitted hand is {typical:.1f} mm from the hand points (median over the "
                   f"frames; fits that explain their data: 0.5-2 mm): check depth_unit_mm and the camera in "
                   f"intrinsics.json, the handedness, and the masks in the fit")
    m2d = [float(m["E_m2d_px"]) for m in metrics.get("per_frame", {}).values()
           if m.get("E_m2d_px") is not None and np.isfinite(m["E_m2d_px"])]
    if m2d and float(np.median(m2d)) > POOR_SILHOUETTE_PX:
        out.append(f"{data.source}: the fitted hand's silhouette is {float(np.median(m2d)):.1f} px outside the "
                   f"observed hand (median over the frames; fits that explain their data: 1-5 px): check fx, fy, "
                   f"cx and cy in intrinsics.json, the handedness, and the masks in the fit")
    for stem, e in per.items():
        others = [v for s, v in per.items() if s != stem]
        if not others:  # one frame: the sequence's line says it all
            break
        ref = float(np.median(others))
        if e > POOR_FIT_MM and e > POOR_FIT_RATIO * ref:
            out.append(f"{Path(data.source) / (stem + '.png')}: the fitted hand is {e:.1f} mm from this frame's "
                       f"hand points (the other frames {ref:.2f} mm): its pose may be wrong, or its segment not the "
                       f"hand (masks/{stem}.png in the fit)")
    return out


#: The fitters each method runs, in order; each later one starts from the one before.
METHOD_STAGES: dict[str, tuple[str, ...]] = {
    "correspondence": ("correspondence",), "render": ("render",), "both": ("correspondence", "render")}


def _fitter(name: str, cfg: "FitConfig", quiet: bool, callback: Any) -> Any:
    """The fitter of one stage of :data:`METHOD_STAGES` with its LM ``callback``,
    announced on stderr."""
    if name == "correspondence":
        _stage("correspondence fit (lifted LM)", quiet)
        return CorrespondenceFitter(cfg.correspondence, callback=callback)
    _stage(f"render-and-compare refinement ({cfg.render.energy.stride}x stride, level "
           f"{cfg.render.energy.level} surface)", quiet)
    return RenderFitter(cfg.render, callback=callback)


def _merge(first: Any, second: Any) -> Any:
    """One outcome of two fitted in turn: the second's parameters, both histories and
    timings, the first's energies prefixed with its method."""
    return dataclasses.replace(
        second, history=first.history + second.history,
        timings={**first.timings, **second.timings},
        extra={**first.extra, **second.extra},
        energies={**{f"{first.method}.{k}": v for k, v in first.energies.items()}, **second.energies})


def _evaluate(model: Any, data: Any, seq_path: Path, params: Any, stage_params: dict[str, Any],
              staged: bool) -> tuple[dict[tuple[str, ...], Any], dict[tuple[str, ...], str]]:
    """The ground-truth metrics of a written fit, and of the stages of ``both`` (the
    final one is the render stage; ``stage_params`` holds the earlier ones fitted
    here), as :func:`~ahs.fit.result.update_result` changes; empty without ``gt/``.
    Best effort: a failure is one warning and a null with its reason (the second dict,
    for ``result.json``'s ``"nulls"``), never a lost fit."""
    import warnings

    from ahs.fit import forked
    from ahs.fit.result import true_outside_share, truth_metrics

    changes: dict[tuple[str, ...], Any] = {}
    reasons: dict[tuple[str, ...], str] = {}
    if not (seq_path / "gt").is_dir():
        return changes, reasons

    def failed(where: tuple[str, ...], why: str) -> None:
        warnings.warn(f"{seq_path / 'gt'}: evaluation against ground truth failed ({why}); "
                      "metrics.gt is null", stacklevel=4)
        changes[where], reasons[where] = None, f"evaluation against {seq_path / 'gt'} failed: {why}"

    def why_of(exc: BaseException) -> str:
        return " ".join(f"{type(exc).__name__}: {exc}".split())

    def evaluate(p: Any) -> tuple[dict[str, Any] | None, str | None]:
        # NumPy and libigl only (no rendering), so it may run in a forked child.
        try:
            return truth_metrics(model, p, data, seq_path, outside_share=False), None
        except Exception as exc:  # noqa: BLE001 - evaluation never costs the result
            return None, why_of(exc)

    todo = [(("metrics", "gt"), params)]
    todo += [(("metrics", "stages", name, "metrics", "gt"), p) for name, p in stage_params.items()]
    try:
        share, share_why = true_outside_share(data, seq_path), None
    except Exception as exc:  # noqa: BLE001
        share, share_why = None, why_of(exc)
    # The evaluations of the stages of ``both`` are independent: side by side.
    for (where, _), (g, why) in zip(todo, forked.split_map(evaluate, [p for _, p in todo])):
        if why is not None or (g is not None and share_why is not None):
            failed(where, why if why is not None else share_why)
            continue
        changes[where] = g
        if g is not None:
            g["true_outside_share"] = share
        for k, why_k in ((g or {}).get("unavailable") or {}).items():
            reasons[where + (k,)] = why_k
    if staged:
        w = ("metrics", "stages", "render", "metrics", "gt")
        changes[w] = changes[("metrics", "gt")]
        if ("metrics", "gt") in reasons:
            reasons[w] = reasons[("metrics", "gt")]
    return changes, reasons


def _start_outcome(start: str | Path, method: str, data: Any, model: Any) -> tuple[Any, dict[str, Any]]:
    """An earlier fit of the same frames as a :class:`FitOutcome` to continue from, and
    its record as a stage of ``both`` (metrics, energies, timings)."""
    from ahs.fit.result import read_fit
    from ahs.fit.types import FitOutcome

    fit = read_fit(start)
    if fit.stems != data.stems:
        raise InputError(f"--start: the fit's frames {list(fit.stems)} are not the sequence's "
                         f"{list(data.stems)}", Path(start) / "result.json")
    if fit.handedness != data.handedness:
        raise InputError(f"--start: a {fit.handedness} hand fit for a {data.handedness} hand sequence",
                         Path(start) / "result.json")
    surface = fit.config.get("model", {}).get("surface", "loop")
    if surface != model.surface_kind:
        raise InputError(f"--start: fitted with the {surface} surface, this fit uses {model.surface_kind}",
                         Path(start) / "result.json")
    if method == "both" and fit.method != "correspondence":
        raise InputError(f"--start: --method both continues a correspondence fit, this is a "
                         f"{fit.method!r} fit", Path(start) / "result.json")
    record = {"metrics": {k: v for k, v in fit.metrics.items() if k not in ("per_frame", "stages")},
              "energies": dict(fit.energies), "timings": dict(fit.timings)}
    return FitOutcome(params=fit.params, energies=dict(fit.energies), history=list(fit.history),
                      timings=dict(fit.timings), method=fit.method, config=fit.config,
                      extra={k: v for k, v in fit.extra.items() if k != "init"}), record


def _stage_record(outcome: Any, metrics: dict[str, Any]) -> dict[str, Any]:
    """Metrics (without the per-frame table), energies and timings of one stage of ``both``."""
    return {"metrics": {k: v for k, v in metrics.items() if k != "per_frame"},
            "energies": dict(outcome.energies), "timings": dict(outcome.timings)}
