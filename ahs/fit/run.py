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
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ahs.config import load_config, to_dict
from ahs.errors import InputError
from ahs.fit.correspondence import CorrespondenceConfig, CorrespondenceFitter
from ahs.fit.init import InitConfig
from ahs.fit.lm import print_progress
from ahs.fit.render import RenderConfig, RenderFitter

#: ``correspondence``: the paper's fit; ``render``: render-and-compare from the automatic
#: initialisation; ``both``: the correspondence fit refined by render-and-compare.
METHODS = ("correspondence", "render", "both")


@dataclass(frozen=True)
class DataConfig:
    """Data preparation.

    Attributes:
        n_points: hand points per frame used by the fit (spatially even subsample).
        seed: seed of the subsample.
    """

    n_points: int = 800
    seed: int = 0

    def __post_init__(self) -> None:
        if not 50 <= self.n_points <= 20000:
            raise ValueError(f"n_points must be between 50 and 20000, got {self.n_points}")


@dataclass(frozen=True)
class FitConfig:
    """Everything ``ahs fit`` can be told (TOML sections ``[data]``, ``[init]``,
    ``[correspondence]``, ``[correspondence.energy]``, ``[render]``, ``[render.energy]``)."""

    data: DataConfig = field(default_factory=DataConfig)
    init: InitConfig = field(default_factory=InitConfig)
    correspondence: CorrespondenceConfig = field(default_factory=CorrespondenceConfig)
    render: RenderConfig = field(default_factory=RenderConfig)


def load_fit_config(path: str | Path | None = None, overrides: tuple[str, ...] | list[str] = ()) -> FitConfig:
    """Defaults, then the TOML file, then ``--set`` overrides (one-line errors)."""
    return load_config(FitConfig, path, overrides)


def _stage(msg: str, quiet: bool) -> None:
    if not quiet:
        print(f"ahs fit: {msg}", file=sys.stderr, flush=True)


def run_fit(
    seq_path: str | Path,
    out: str | Path,
    method: str = "correspondence",
    config: FitConfig | None = None,
    quiet: bool = False,
) -> dict[str, Any]:
    """Fit the hand model to a sequence and write ``out``; returns the metrics."""
    from ahs.fit.data import prepare_data
    from ahs.fit.init import initialise
    from ahs.fit.result import compute_metrics, write_fit
    from ahs.io.sequence import read_sequence
    from ahs.model.hand import load_hand

    if method not in METHODS:
        raise InputError(f"unknown method {method!r} (expected {', '.join(METHODS)})")
    cfg = config or FitConfig()
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError("output path exists and is not a folder", out)
    t0 = time.perf_counter()
    seq = read_sequence(seq_path)
    _stage(f"read {seq.path}: {len(seq.stems)} frames {seq.intrinsics.width}x{seq.intrinsics.height}", quiet)
    data = prepare_data(seq, n_points=cfg.data.n_points, seed=cfg.data.seed)
    for stem, why in data.skipped:
        _stage(f"warning: frame {stem} skipped ({why})", False)
    if data.n_frames == 0:
        raise InputError("no usable frame (no hand found in any frame)", seq.path)
    _stage(f"segmented {data.n_frames} frames, {cfg.data.n_points} points each, {data.handedness} hand", quiet)
    model = load_hand(data.handedness)
    t1 = time.perf_counter()
    init, info = initialise(model, data, cfg.init, return_info=True)
    t2 = time.perf_counter()
    _stage(f"initialised (scale {init.kappa[0]:.3f}) in {t2 - t1:.1f} s", quiet)
    cb = None if quiet else print_progress
    stages: dict[str, Any] = {}
    timings: dict[str, float] = {"prepare_s": t1 - t0, "init_s": t2 - t1}
    params, outcome = init, None
    if method in ("correspondence", "both"):
        _stage("correspondence fit (lifted LM)", quiet)
        outcome = CorrespondenceFitter(cfg.correspondence, callback=cb).fit(model, data, params)
        params = outcome.params
    if method == "both":
        t_m = time.perf_counter()
        stages["correspondence"] = _stage_record(outcome, compute_metrics(model, params, data, seq_path=seq.path))
        timings["correspondence_metrics_s"] = time.perf_counter() - t_m
        _stage("correspondence: E_d2m {E_d2m_mm:.2f} mm, E_m2d {E_m2d_px:.2f} px".format(
            **stages["correspondence"]["metrics"]), quiet)
    if method in ("render", "both"):
        _stage(f"render-and-compare refinement ({cfg.render.energy.stride}x stride, level "
               f"{cfg.render.energy.level} surface)", quiet)
        first = outcome
        outcome = RenderFitter(cfg.render, callback=cb).fit(model, data, params)
        if first is not None:
            outcome = dataclasses.replace(
                outcome, history=first.history + outcome.history,
                timings={**first.timings, **outcome.timings},
                extra={**first.extra, **outcome.extra},
                energies={**{f"correspondence.{k}": v for k, v in first.energies.items()},
                          **outcome.energies})
    assert outcome is not None
    t3 = time.perf_counter()
    _stage(f"fitted in {t3 - t2:.1f} s, energy {outcome.energies.get('total', float('nan')):.4g}", quiet)
    metrics = compute_metrics(model, outcome.params, data, seq_path=seq.path)
    if stages:
        stages["render"] = _stage_record(outcome, metrics)
        metrics = {**metrics, "stages": stages}
    t4 = time.perf_counter()
    timings = {**outcome.timings, **timings, "fit_s": t3 - t2, "metrics_s": t4 - t3}
    outcome = dataclasses.replace(
        outcome, method=method, timings=timings, config=to_dict(cfg) | {"method": method},
        extra={**outcome.extra, "init": info},
    )
    write_fit(out, outcome, model, data, metrics)
    _stage(f"E_d2m {metrics['E_d2m_mm']:.2f} mm, E_m2d {metrics['E_m2d_px']:.2f} px; wrote {out}", quiet)
    return metrics



def _stage_record(outcome: Any, metrics: dict[str, Any]) -> dict[str, Any]:
    """Metrics (without the per-frame table), energies and timings of one stage of ``both``."""
    return {"metrics": {k: v for k, v in metrics.items() if k != "per_frame"},
            "energies": dict(outcome.energies), "timings": dict(outcome.timings)}
