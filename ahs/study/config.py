"""Experiment configs: ``experiments/*.toml`` into a typed :class:`ExperimentConfig`.

An experiment file is data (TOML).  It may name a ``parent`` file (relative to
itself) whose tables it extends: the child's keys replace the parent's, table by
table.  ``--set key=value`` overrides apply last.  The ``[smoke]`` table holds
overrides that shrink the study to a size that runs in the test suite
(``ahs run CONFIG --smoke``).

Example::

    name = "convergence"
    kind = "convergence"
    methods = ["lifted", "icp"]
    [simulate]
    subject_seeds = [1]
    frames = 15
    [fit]                      # any FitConfig setting (see ahs.fit.run)
    data = { n_points = 500 }
    [smoke]
    simulate = { frames = 3 }
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ahs.config import apply_overrides, from_dict, read_toml
from ahs.errors import InputError

KINDS = ("convergence", "calibration")


@dataclass(frozen=True)
class SimulateSection:
    """Which simulated sequences the study uses (see :class:`ahs.sensor.simulate.SimulationSpec`)."""

    subject_seeds: tuple[int, ...] = (0,)
    motion_seed: int = 0
    frames: int = 15
    sensor: str = "sr300"
    hands: tuple[str, ...] = ("left",)
    noise: str = "sensor"
    background: str = "wall"


@dataclass(frozen=True)
class ExperimentConfig:
    """A study.

    Attributes:
        name: output folder name under ``outputs/``.
        kind: what the study computes (one of :data:`KINDS`).
        description: one sentence for the report.
        methods: fitting variants compared (for ``convergence``: "lifted", "icp"; for
            ``calibration`` the fit method, e.g. "both").
        simulate: the simulated sequences.
        fit: FitConfig settings as nested tables (validated when the study runs).
        iterations: LM iterations of the compared fits (convergence study).
        sample: PosteriorConfig settings as nested tables (``[sample.sampler]``,
            ``[sample.likelihood]``; calibration study).
        parent: the parent file this one extends (recorded, already applied).
        smoke: overrides for the test-suite size.
    """

    name: str
    kind: str
    description: str = ""
    methods: tuple[str, ...] = ("lifted", "icp")
    simulate: SimulateSection = field(default_factory=SimulateSection)
    fit: dict = field(default_factory=dict)
    iterations: int = 40
    sample: dict = field(default_factory=dict)
    parent: str | None = None
    smoke: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {self.kind!r}")
        if not self.name or "/" in self.name or self.name.startswith("."):
            raise ValueError(f"name must be a plain folder name, got {self.name!r}")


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
    cfg = from_dict(ExperimentConfig, data, where=str(p))
    # Validate the fit settings now, not half-way through a study.
    from ahs.fit.run import FitConfig

    from_dict(FitConfig, cfg.fit, where=str(p), prefix="fit.")
    return cfg
