"""Experiment configs: ``experiments/*.toml`` into a typed :class:`ExperimentConfig`.

An experiment file is data (TOML).  It may name a ``parent`` file (relative to
itself) whose tables it extends: the child's keys replace the parent's, table by
table.  ``--set key=value`` overrides apply last.  The ``[smoke]`` table holds
overrides that shrink the study to a size that runs in the test suite
(``ahs run CONFIG --smoke``).

Example::

    name = "fit_comparison"
    kind = "comparison"
    methods = ["correspondence", "render", "both"]
    [simulate]
    subject_seeds = [201, 202]
    noises = ["none", "sensor"]
    frame_counts = [4, 8]
    [fit]                      # any FitConfig setting (see ahs.fit.run)
    data = { n_points = 500 }
    [variants.control_mesh]    # optional: FitConfig settings merged over [fit]
    model = { surface = "linear" }
    [smoke]
    simulate = { subject_seeds = [201], frame_counts = [3] }
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ahs.config import apply_overrides, from_dict, read_toml
from ahs.errors import InputError

#: What a study summarises (the tasks are the same shape for every kind):
#: ``comparison`` accuracy against ground truth and time per method, variant and
#: condition; ``calibration`` coverage of the truth by the shape posterior;
#: ``convergence`` energy against LM iteration and time.
KINDS = ("comparison", "calibration", "convergence")


@dataclass(frozen=True)
class SimulateSection:
    """Which simulated sequences the study uses (see :class:`ahs.sensor.simulate.SimulationSpec`).

    Every subject seed x hand x noise x frame count is one sequence.  ``noises`` and
    ``frame_counts`` are the study's conditions; left empty, the single ``noise`` and
    ``frames`` are used and the sequence names carry no condition suffix.
    ``distance`` (m) places the hand for every sequence (None: the simulator's default,
    0.3 m beyond the sensor's near limit); a noise model of another sensor needs the
    hand inside that sensor's range too (Kinect v1: 0.5 m and beyond).
    """

    subject_seeds: tuple[int, ...] = (0,)
    motion_seed: int = 0
    frames: int = 15
    sensor: str = "sr300"
    hands: tuple[str, ...] = ("left",)
    noise: str = "sensor"
    background: str = "wall"
    noises: tuple[str, ...] = ()
    frame_counts: tuple[int, ...] = ()
    distance: float | None = None

    def __post_init__(self) -> None:
        if self.distance is not None and not 0.1 <= self.distance <= 5.0:
            raise ValueError(f"distance must be between 0.1 and 5 m, got {self.distance}")
        if any(f < 1 for f in (self.frames, *self.frame_counts)):
            raise ValueError("frames and frame_counts must be >= 1")
        if len(set(self.subject_seeds)) != len(self.subject_seeds):
            raise ValueError("subject_seeds has repeated seeds")


@dataclass(frozen=True)
class ExperimentConfig:
    """A study.

    Attributes:
        name: output folder name under ``outputs/``.
        kind: what the study summarises (one of :data:`KINDS`).
        description: one sentence for the report.
        methods: fit methods ("correspondence", "render", "both"; for ``convergence``
            the correspondence solvers "lifted" and "icp").  Empty: "correspondence",
            or both solvers for ``convergence``.  With both
            "correspondence" and "both", "both" refines the correspondence fit
            instead of repeating it.
        simulate: the simulated sequences (unused when ``sequences`` is given).
        sequences: real sequence folders, relative to the config file; replace the
            simulated ones.
        variants: name -> FitConfig settings (nested tables) merged over ``fit``; each
            variant fits every sequence with every method (ablations).  Empty: one
            variant, ``fit`` itself.
        fit: FitConfig settings as nested tables (validated when the file loads).
        sample: PosteriorConfig settings as nested tables (``[sample.sampler]``,
            ``[sample.likelihood]``).
        sample_methods: the fits whose shape posterior is sampled (empty: none;
            ``calibration`` samples ``methods[0]`` when this is empty).
        report: build the HTML report into ``outputs/<name>/report/`` at the end.
        parent: the parent file this one extends (recorded, already applied).
        smoke: overrides for the test-suite size.
    """

    name: str
    kind: str
    description: str = ""
    methods: tuple[str, ...] = ()
    simulate: SimulateSection = field(default_factory=SimulateSection)
    sequences: tuple[str, ...] = ()
    variants: dict = field(default_factory=dict)
    fit: dict = field(default_factory=dict)
    sample: dict = field(default_factory=dict)
    sample_methods: tuple[str, ...] = ()
    report: bool = True
    parent: str | None = None
    smoke: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {self.kind!r}")
        if not self.name or "/" in self.name or self.name.startswith("."):
            raise ValueError(f"name must be a plain folder name, got {self.name!r}")
        allowed = ("lifted", "icp") if self.kind == "convergence" else ("correspondence", "render", "both")
        if not self.methods:  # the kind's default (frozen: set once, here)
            object.__setattr__(self, "methods", allowed if self.kind == "convergence" else allowed[:1])
        bad = [m for m in self.methods if m not in allowed]
        if bad or not self.methods:
            raise ValueError(f"methods must be among {', '.join(allowed)} for a {self.kind} study, got "
                             f"{list(self.methods)}")
        if len(set(self.methods)) != len(self.methods):
            raise ValueError("methods has repeated entries")
        bad = [m for m in self.sample_methods if m not in self.methods]
        if bad:
            raise ValueError(f"sample_methods {bad} are not among the methods {list(self.methods)}")
        for k, v in self.variants.items():
            if not isinstance(v, dict) or not k or not k.replace("_", "").isalnum():
                raise ValueError(f"variants.{k}: expected a table of fit settings under a plain name")

    @property
    def sampled_methods(self) -> tuple[str, ...]:
        """The methods whose fits get a shape posterior."""
        if self.sample_methods:
            return self.sample_methods
        return self.methods[:1] if self.kind == "calibration" else ()


def _merge(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for k, v in top.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _read_with_parents(path: Path, seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    path = path.resolve()
    if path in seen:
        raise InputError("parent chain loops back to this file", path)
    data = read_toml(path)
    parent = data.get("parent")
    if parent is None:
        return data
    if not isinstance(parent, str):
        raise InputError("parent: expected a file name", path)
    base = _read_with_parents((path.parent / parent), seen + (path,))
    merged = _merge(base, data)
    merged["parent"] = parent
    return merged


def load_experiment(path: str | Path, overrides: list[str] | tuple[str, ...] = (), smoke: bool = False
                    ) -> ExperimentConfig:
    """Read an experiment file with its parents, apply ``--set`` overrides and, with
    ``smoke``, its ``[smoke]`` table; every key and type is checked."""
    p = Path(path)
    data = _read_with_parents(p)
    if smoke:
        sm = data.get("smoke", {})
        if not isinstance(sm, dict):
            raise InputError("smoke: expected a table", p)
        data = _merge(data, sm)
    data = apply_overrides(data, overrides)
    cfg = from_dict(ExperimentConfig, data, where=str(p), overrides=overrides)
    # Validate the fit and sample settings now, not half-way through a study.
    from ahs.fit.run import FitConfig
    from ahs.infer.posterior import PosteriorConfig

    from_dict(FitConfig, cfg.fit, where=str(p), prefix="fit.", overrides=overrides)
    for name, v in cfg.variants.items():
        from_dict(FitConfig, _merge(cfg.fit, v), where=str(p), prefix=f"variants.{name}.", overrides=overrides)
    from_dict(PosteriorConfig, cfg.sample, where=str(p), prefix="sample.", overrides=overrides)
    if not cfg.sequences:
        _check_simulation(cfg, p)
    for s in cfg.sequences:
        if not (p.parent / s).is_dir():
            raise InputError(f"sequences: no sequence folder {s} (resolved to {(p.parent / s).resolve()})", p)
    return cfg


def _check_simulation(cfg: ExperimentConfig, path: Path) -> None:
    """Every simulated sequence's spec is valid (checked now, not when its task runs)."""
    from ahs.sensor.simulate import SimulationSpec

    s = cfg.simulate
    if not s.subject_seeds or not s.hands:
        raise InputError("simulate: subject_seeds and hands must not be empty", path)
    for seed in s.subject_seeds[1:]:
        if not 0 <= seed < 2**63:
            raise InputError(f"simulate: subject_seed must be a non-negative integer, got {seed}", path)
    for hand in s.hands:
        for noise in s.noises or (s.noise,):
            for frames in s.frame_counts or (s.frames,):
                try:
                    SimulationSpec(subject_seed=s.subject_seeds[0], motion_seed=s.motion_seed, frames=frames,
                                   sensor=s.sensor, hand=hand, noise=noise, background=s.background,
                                   distance=s.distance).validate()
                except InputError as exc:
                    raise InputError(f"simulate: {exc}", path) from None


def fit_settings(cfg: ExperimentConfig, variant: str | None) -> dict[str, Any]:
    """The FitConfig settings of one variant (``fit`` with the variant's tables merged over)."""
    return _merge(cfg.fit, cfg.variants[variant]) if variant else copy.deepcopy(cfg.fit)
