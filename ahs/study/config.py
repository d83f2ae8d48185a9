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

A study over both simulators and several sensors, with held-out subjects (see
:class:`SimulateSection`)::

    [simulate]
    train_subject_seeds = [100, 101]     # for tuning; run with --set simulate.split=train
    subject_seeds = [200, 201, 202]      # reported (the default split, "test")
    simulators = ["template", "reference"]
    sensors = ["sr300", "kinect_v2", "kinect_v1"]
    cycle = ["sensors"]                  # each subject gets one sensor, in turn
    distance = 0.7

Fitting each half of every sequence (even and odd frames) and comparing the two
personalised models::

    sequences_in = ["../../shared/data/real"]   # every sequence folder found in there
    split_half = true
"""

from __future__ import annotations

import copy
import itertools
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

#: The halves of a ``split_half`` study (``data.frames`` of :class:`ahs.fit.run.DataConfig`).
HALVES = ("even", "odd")


#: The simulators a study can use: ``template`` (:mod:`ahs.sensor.simulate`, the fitter's
#: own template and Loop surface) and ``reference`` (:mod:`ahs.sensor.reference_sim`, an
#: independent MakeHuman hand the fitter does not share).
SIMULATORS = ("template", "reference")

#: The lists of :class:`SimulateSection` that span the grid of simulated sequences, in
#: the order they nest (the first outermost); ``cycle`` names some of them.
FACTORS = ("hands", "noises", "frame_counts", "sensors", "simulators")

#: The subject splits: ``test`` runs ``subject_seeds`` (the reported, held-out subjects),
#: ``train`` runs ``train_subject_seeds`` (for tuning; never reported with the others).
SPLITS = ("test", "train")


@dataclass(frozen=True)
class SimulateSection:
    """Which simulated sequences the study uses (see :class:`ahs.sensor.simulate.SimulationSpec`
    and :class:`ahs.sensor.reference_sim.ReferenceSpec`).

    Every subject seed x hand x noise x frame count x sensor x simulator is one
    sequence (:meth:`grid`).  ``noises``, ``frame_counts``, ``sensors`` and
    ``simulators`` are the study's conditions; ``noises`` and ``frame_counts`` left
    empty, the single ``noise`` and ``frames`` are used and the sequence names carry
    no condition suffix; ``sensors`` left empty means ``[sensor]``.  Sequence names are
    ``s<seed>_<hand>[_<noise>][_f<frames>][_<sensor>][_ref]``: the noise and frame
    suffixes where ``noises`` / ``frame_counts`` are given, the sensor's where the study
    has several sensors, ``_ref`` for the reference simulator where the study has both
    (template sequences keep their plain names).

    Attributes:
        subject_seeds: the subjects that are run and reported (the ``test`` split).
        train_subject_seeds: subjects kept for tuning (the ``train`` split); disjoint
            from ``subject_seeds``.
        split: ``"test"`` (default) runs ``subject_seeds``; ``"train"`` runs
            ``train_subject_seeds`` instead, into ``outputs/<name>_train`` so that the
            two never mix (``--set simulate.split=train``).
        motion_seed: seed of the calibration motion (both simulators).
        frames: frames per sequence (when ``frame_counts`` is empty).
        sensor: sensor preset (when ``sensors`` is empty): ``sr300``, ``sr305``,
            ``kinect_v1``, ``kinect_v2``; the sensor gives the camera (resolution,
            intrinsics, range) and, with noise ``"sensor"``, the noise model.
        sensors: several sensor presets (a condition of the study).
        hands: ``"left"`` and/or ``"right"``.
        noise: noise preset, ``"sensor"`` for each sensor's own model, or ``"none"``.
        noises: several noise presets (a condition of the study).
        frame_counts: several frame counts (a condition of the study).
        simulators: :data:`SIMULATORS` to simulate every sequence with (default: the
            template simulator only).
        cycle: lists of :data:`FACTORS` that are *not* crossed with the subjects but
            assigned to them in turn: subject ``i`` (in the order of the split's seeds) gets
            the ``i``-th combination (mod their number) of the named lists' values, in
            :data:`FACTORS` order.  With as many subjects as a multiple of the number of
            combinations, every combination gets the same number of subjects.  Empty:
            the full grid.
        background: ``"wall"``, ``"table"`` or ``"none"`` (both simulators).
        distance: z of the hand's centre (m) in every sequence (None: 0.3 m beyond the
            sensor's near limit, per sensor), for both simulators; the reference
            simulator requires it at least 0.15 m inside the sensor's range.  A noise model of another sensor needs the
            hand inside that sensor's range too (Kinect v1: 0.5 m and beyond).
        frame_step: video frames (at 30 fps) between keyframes (both simulators; the
            stems are the video frame numbers).
        density: limit-surface samples per patch edge of the rendered surface (template
            simulator only; the reference hand is rendered as its own triangles).
        reference_subject: factors of the reference simulator's subjects set instead of
            drawn, for every reference sequence of the study (factor -> value, e.g.
            ``{ palm_width = 1.15, bone_scale = 1.0 }``; ``"bone_scale.little_proximal"``
            for one bone; :func:`ahs.sensor.reference_sim.fixed_subject`).
    """

    subject_seeds: tuple[int, ...] = (0,)
    train_subject_seeds: tuple[int, ...] = ()
    split: str = "test"
    motion_seed: int = 0
    frames: int = 15
    sensor: str = "sr300"
    sensors: tuple[str, ...] = ()
    hands: tuple[str, ...] = ("left",)
    noise: str = "sensor"
    background: str = "wall"
    noises: tuple[str, ...] = ()
    frame_counts: tuple[int, ...] = ()
    simulators: tuple[str, ...] = ("template",)
    cycle: tuple[str, ...] = ()
    distance: float | None = None
    frame_step: int = 8
    density: int = 3
    reference_subject: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.distance is not None and not 0.1 <= self.distance <= 5.0:
            raise ValueError(f"distance must be between 0.1 and 5 m, got {self.distance}")
        if any(f < 1 for f in (self.frames, *self.frame_counts)):
            raise ValueError("frames and frame_counts must be >= 1")
        if len(set(self.subject_seeds)) != len(self.subject_seeds):
            raise ValueError("subject_seeds has repeated seeds")
        if len(set(self.train_subject_seeds)) != len(self.train_subject_seeds):
            raise ValueError("train_subject_seeds has repeated seeds")
        shared = sorted(set(self.subject_seeds) & set(self.train_subject_seeds))
        if shared:
            raise ValueError(f"train_subject_seeds and subject_seeds must be disjoint (training subjects are "
                             f"never reported), both have {shared}")
        if self.split not in SPLITS:
            raise ValueError(f"split must be one of {', '.join(SPLITS)}, got {self.split!r}")
        if self.split == "train" and not self.train_subject_seeds:
            raise ValueError('split = "train" needs train_subject_seeds')
        bad = [v for v in self.simulators if v not in SIMULATORS]
        if bad:
            raise ValueError(f"simulators: unknown simulator {bad[0]!r} (expected {', '.join(SIMULATORS)})")
        if not self.simulators:
            raise ValueError(f"simulators must not be empty (expected some of {', '.join(SIMULATORS)})")
        if self.reference_subject and "reference" not in self.simulators:
            raise ValueError("reference_subject sets the reference simulator's subjects: add \"reference\" to "
                             "simulators")
        for name in ("simulators", "sensors", "noises", "frame_counts", "hands"):
            values = getattr(self, name)
            if len(set(values)) != len(values):
                raise ValueError(f"{name} has repeated entries")
        bad = [c for c in self.cycle if c not in FACTORS]
        if bad:
            raise ValueError(f"cycle: unknown list {bad[0]!r} (expected some of {', '.join(FACTORS)})")
        if len(set(self.cycle)) != len(self.cycle):
            raise ValueError("cycle has repeated entries")

    @property
    def seeds(self) -> tuple[int, ...]:
        """The subject seeds of the split being run (``subject_seeds`` or, for
        ``split = "train"``, ``train_subject_seeds``)."""
        return self.train_subject_seeds if self.split == "train" else self.subject_seeds

    def levels(self) -> dict[str, tuple[Any, ...]]:
        """The values of each of :data:`FACTORS` (the single ``noise``, ``frames`` and
        ``sensor`` where the lists are empty)."""
        return {"hands": self.hands, "noises": self.noises or (self.noise,),
                "frame_counts": self.frame_counts or (self.frames,), "sensors": self.sensors or (self.sensor,),
                "simulators": self.simulators}

    def grid(self) -> list[dict[str, Any]]:
        """The simulated sequences of the split being run, in task order: one dict each
        with ``subject``, ``hand``, ``noise``, ``frames``, ``sensor``, ``simulator``
        (see ``cycle`` for which combinations each subject gets)."""
        lv = self.levels()
        cycled = [f for f in FACTORS if f in self.cycle]
        crossed = [f for f in FACTORS if f not in self.cycle]
        turns = list(itertools.product(*(lv[f] for f in cycled)))
        keys = {"hands": "hand", "noises": "noise", "frame_counts": "frames", "sensors": "sensor",
                "simulators": "simulator"}
        out = []
        for i, seed in enumerate(self.seeds):
            fixed = dict(zip(cycled, turns[i % len(turns)])) if turns else {}
            for values in itertools.product(*(lv[f] for f in crossed)):
                cond = {**fixed, **dict(zip(crossed, values))}
                out.append({"subject": seed, **{keys[f]: cond[f] for f in FACTORS}})
        return out

    def sequence_id(self, cond: dict[str, Any]) -> str:
        """The name of the sequence of one :meth:`grid` entry (see the class doc)."""
        return (f"s{cond['subject']}_{cond['hand']}" + (f"_{cond['noise']}" if self.noises else "")
                + (f"_f{cond['frames']}" if self.frame_counts else "")
                + (f"_{cond['sensor']}" if len(self.levels()["sensors"]) > 1 else "")
                + ("_ref" if cond["simulator"] == "reference" and len(self.simulators) > 1 else ""))

    def spec(self, cond: dict[str, Any]) -> dict[str, Any]:
        """The simulator's spec (JSON-able keyword arguments of
        :class:`~ahs.sensor.simulate.SimulationSpec` or
        :class:`~ahs.sensor.reference_sim.ReferenceSpec`) of one :meth:`grid` entry; the
        options that do not apply to a simulator are left out for it."""
        out = {"subject_seed": cond["subject"], "motion_seed": self.motion_seed, "frames": cond["frames"],
               "sensor": cond["sensor"], "hand": cond["hand"], "noise": cond["noise"],
               "background": self.background, "distance": self.distance, "frame_step": self.frame_step}
        if cond["simulator"] == "template":
            out["density"] = self.density
        elif self.reference_subject:
            out["subject_factors"] = tuple(sorted(self.reference_subject.items()))
        return out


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
        simulate: the simulated sequences (unused when ``sequences`` or ``sequences_in``
            is given).
        sequences: real sequence folders, relative to the config file; replace the
            simulated ones.
        sequences_in: folders (relative to the config file) whose sequence folders
            (sub-folders with ``intrinsics.json``, in natural order) the study uses,
            after ``sequences``; replace the simulated ones.  A folder that is not there
            (the real frames of ``../shared/data/real`` are not shipped with the
            project) is skipped with one line, and a study left without sequences is
            skipped as a whole (nothing is written).
        split_half: fit the even and the odd frames of every sequence separately
            (``data.frames``, see :class:`ahs.fit.run.DataConfig`), each with every
            variant and method, and summarise how far the two halves' personalised
            models are apart (``comparison`` studies; see
            :func:`ahs.study.summary.split_half_rows`).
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
    sequences_in: tuple[str, ...] = ()
    split_half: bool = False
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
        if self.split_half and self.kind != "comparison":
            raise ValueError(f"split_half applies to comparison studies, not to a {self.kind} study")
        if self.real and self.simulate.split == "train":
            raise ValueError('simulate: split = "train" selects simulated training subjects; a study of '
                             "real sequences has none")

    @property
    def real(self) -> bool:
        """Whether the study's sequences are given (``sequences``, ``sequences_in``)
        rather than simulated."""
        return bool(self.sequences or self.sequences_in)

    @property
    def halves(self) -> tuple[str | None, ...]:
        """The frame selections each sequence is fitted with: ``("even", "odd")`` for a
        ``split_half`` study, else ``(None,)`` (every frame)."""
        return HALVES if self.split_half else (None,)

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
    if cfg.split_half:
        for name in [None, *cfg.variants]:
            frames = fit_settings(cfg, name).get("data", {}).get("frames", "all")
            if frames != "all":
                where = f"variants.{name}.data.frames" if name else "fit.data.frames"
                raise InputError(f"{where}: split_half selects the even and the odd frames itself; leave it "
                                 f'at "all" (got {frames!r})', p)
    if not cfg.real:
        _check_simulation(cfg, p)
    for s in cfg.sequences:
        if not (p.parent / s).is_dir():
            raise InputError(f"sequences: no sequence folder {s} (resolved to {(p.parent / s).resolve()})", p)
    for s in cfg.sequences_in:
        folder = p.parent / s
        if folder.exists() and not folder.is_dir():
            raise InputError(f"sequences_in: {s} is not a folder (resolved to {folder.resolve()})", p)
        if folder.is_dir() and not sequences_in_folder(folder):
            raise InputError(f"sequences_in: no sequence folder (with intrinsics.json) in {s} "
                             f"(resolved to {folder.resolve()})", p)
    return cfg


def sequences_in_folder(folder: Path) -> list[Path]:
    """The sequence folders (sub-folders holding ``intrinsics.json``) of ``folder``, in
    natural order of their names; none when ``folder`` is not there."""
    from ahs.io.sequence import natural_key

    if not folder.is_dir():
        return []
    found = [q for q in folder.iterdir() if not q.name.startswith(".") and (q / "intrinsics.json").is_file()]
    return sorted(found, key=lambda q: natural_key(q.name))


def missing_sequence_folders(cfg: ExperimentConfig, config_dir: Path) -> list[str]:
    """The entries of ``sequences_in`` whose folder is not there (skipped by the runner)."""
    return [s for s in cfg.sequences_in if not (config_dir / s).is_dir()]


def _check_simulation(cfg: ExperimentConfig, path: Path) -> None:
    """Every simulated sequence's spec is valid (checked now, not when its task runs):
    every combination of hand, noise, frame count, sensor and simulator, and every
    subject seed of both splits."""
    from ahs.sensor.reference_sim import ReferenceSpec
    from ahs.sensor.simulate import SimulationSpec

    s = cfg.simulate
    if not s.seeds or not s.hands:
        which = "train_subject_seeds" if s.split == "train" else "subject_seeds"
        raise InputError(f"simulate: {which} and hands must not be empty", path)
    for seed in (*s.subject_seeds, *s.train_subject_seeds):
        if not 0 <= seed < 2**63:
            raise InputError(f"simulate: subject_seed must be a non-negative integer, got {seed}", path)
    lv = s.levels()
    specs = {"template": SimulationSpec, "reference": ReferenceSpec}
    seen = set()
    for combo in itertools.product(*(lv[f] for f in FACTORS)):
        cond = dict(zip(("hand", "noise", "frames", "sensor", "simulator"), combo), subject=s.seeds[0])
        spec = s.spec(cond)
        key = (cond["simulator"], tuple(sorted(spec.items())))
        if key in seen:
            continue
        seen.add(key)
        try:
            specs[cond["simulator"]](**spec).validate()
        except InputError as exc:
            who = f" ({cond['simulator']} simulator)" if len(s.simulators) > 1 else ""
            raise InputError(f"simulate: {exc}{who}", path) from None


def fit_settings(cfg: ExperimentConfig, variant: str | None, half: str | None = None) -> dict[str, Any]:
    """The FitConfig settings of one variant (``fit`` with the variant's tables merged
    over), for one half (``data.frames``) of a ``split_half`` study."""
    out = _merge(cfg.fit, cfg.variants[variant]) if variant else copy.deepcopy(cfg.fit)
    if half is not None:
        out = _merge(out, {"data": {"frames": half}})
    return out


def fit_name(cfg: ExperimentConfig, sid: str, variant: str | None, method: str, half: str | None = None) -> str:
    """``<seq>[_<variant>][_<half>][_<method>]``: suffixes only where the study has several
    (``half`` is "even" or "odd" in a ``split_half`` study)."""
    return (sid + (f"_{variant}" if variant else "") + (f"_{half}" if half else "")
            + (f"_{method}" if len(cfg.methods) > 1 else ""))
