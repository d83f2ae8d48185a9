"""A fit on disk (CONTRACT.md "A fit (output)") and back.

:func:`write_fit` writes, atomically (:func:`ahs.io.atomic.atomic_dir`: readers see the
old folder or the complete new one)::

    OUT/
      result.json       see below
      rest.ply          personalised limit surface, rest pose (metres)
      control.ply       personalised control mesh (the core), rest pose
      frames/<stem>.ply posed limit surface per frame (camera frame, metres), with the
                        frame's instance offsets
      model.glb         the personalised hand rigged (:func:`ahs.model.rig.hand_rig`, :mod:`ahs.io.gltf`):
                        rest surface, skeleton, skin weights, a keyframe per frame
      joints.json       the 21 keypoints of the common hand layout
                        (:mod:`ahs.model.keypoints`) per frame, camera frame (metres)
                        and projected (pixels), and in the rest pose (:func:`joints_document`)

``result.json`` (strict JSON: a value that is not finite is written as ``null`` and
its JSON path is listed with the reason under ``"nulls"``)::

    {"format": "ahs-fit", "format_version": 1, "method": ..., "sequence": <absolute path>,
     "handedness": ..., "handedness_source": "intrinsics" | "assumed ...",
     "stems": [...], "skipped": [{"stem", "reason"}],
     "surface_level": n,
     "parameters": {"shape": {"kappa", "global_scale", "bone_names", "bone_scales",
                              "bone_lengths_mm", "core": "control.ply"},
                    "pose": {stem: {"theta", "global_rotation_rotvec",
                                    "global_translation_m", "instance_offsets_m"}}},
     "energies": {...}, "metrics": {"E_d2m_mm", "E_m2d_px", "per_frame", "gt"?},
     "timings": {...}, "versions": {...}, "config": {...}, "history": [...],
     "extra": {...}, "files": {...}, "nulls": {path: reason}}

``sequence`` is the fitted sequence folder, absolute and resolved, so that the fit can
be used from any working directory (:func:`sequence_path`; results of earlier versions
hold the path as it was given, relative to the working directory of the fit).
``instance_offsets_m`` is ``null`` for a frame whose offsets are all zero (the usual
case), else the (M, 3) offsets, so :func:`read_fit` restores the parameters exactly.
"""

from __future__ import annotations

import json
import math
import platform
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from ahs.version import __version__
from ahs.errors import InputError
from ahs.fit.types import FitData, FitOutcome, FitParams
from ahs.io.atomic import atomic_dir
from ahs.io.gltf import write_rig
from ahs.io.ply import read_ply, write_ply
from ahs.model import kinematics as kin
from ahs.model.rig import hand_rig

__all__ = ["FitResult", "write_fit", "read_fit", "posed_surfaces", "compute_metrics",
           "software_versions", "strict_json", "truth_metrics", "update_result", "FORMAT", "FORMAT_VERSION", "SURFACE_LEVEL"]

FORMAT = "ahs-fit"
FORMAT_VERSION = 1
#: Limit-surface samples per control edge of the written surfaces (as the simulator's
#: default ground truth, so fitted and true surfaces are equally fine).
SURFACE_LEVEL = 3

Mesh = tuple[np.ndarray, np.ndarray]


@dataclass(frozen=True)
class FitResult:
    """A fit read back from disk (:func:`read_fit`).

    Attributes:
        path: the fit folder (None for a fit kept in memory only, :func:`ahs.api.fit_depth`).
        method: "correspondence", "render" or "both".
        handedness: "left" or "right".
        stems: fitted frames, in order.
        params: the fitted unknowns (core from control.ply, kappa, theta, instance).
        energies, metrics, timings, versions, config, extra: as in result.json.
        history: per-iteration records.
        rest: (V, F) rest-pose limit surface; control: (V, F) control mesh.
        frames: stem -> (V, F) posed limit surface (camera frame).
        raw: the whole parsed result.json.
        sequence: the fitted sequence folder (:func:`sequence_path`), None if not recorded.
    """

    path: Path | None
    method: str
    handedness: str
    stems: tuple[str, ...]
    params: FitParams
    energies: dict[str, Any]
    metrics: dict[str, Any]
    timings: dict[str, Any]
    versions: dict[str, Any]
    config: dict[str, Any]
    history: list[dict[str, Any]]
    extra: dict[str, Any]
    rest: Mesh
    control: Mesh
    frames: dict[str, Mesh] = field(default_factory=dict)
    raw: dict[str, Any] = field(default_factory=dict)
    sequence: Path | None = None

    @property
    def kappa(self) -> np.ndarray:
        return self.params.kappa

    def theta(self, stem: str) -> np.ndarray:
        return self.params.theta[self.stems.index(stem)]


# -- helpers --------------------------------------------------------------------------------
def software_versions() -> dict[str, str | None]:
    """Versions of ahs, Python and the libraries a fit depends on (None if absent)."""
    out: dict[str, str | None] = {"ahs": __version__, "python": platform.python_version()}
    for key, dist in (("numpy", "numpy"), ("scipy", "scipy"), ("mitsuba", "mitsuba"),
                      ("drjit", "drjit"), ("igl", "libigl"), ("pymeshlab", "pymeshlab")):
        try:
            out[key] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[key] = None
    return out


def strict_json(obj: Any, nulls: dict[str, str] | None = None, path: str = "$") -> Any:
    """``obj`` with numpy types converted and non-finite floats replaced by None.

    Every replacement is recorded in ``nulls`` as ``{json path: reason}``.
    """
    if nulls is None:
        nulls = {}
    if isinstance(obj, Mapping):
        return {str(k): strict_json(v, nulls, f"{path}.{k}") for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict_json(v, nulls, f"{path}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, np.ndarray):
        return strict_json(obj.tolist(), nulls, path)
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        if math.isfinite(v):
            return v
        nulls[path] = "NaN (undefined)" if math.isnan(v) else ("+inf" if v > 0 else "-inf")
        return None
    if obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{path}: not JSON-serialisable ({type(obj).__name__})")


def posed_surfaces(model: Any, params: FitParams, level: int = SURFACE_LEVEL) -> list[Mesh]:
    """Posed limit surfaces (camera frame) of every frame: ``pose(core) + instance``."""
    tess = model.tessellation(level)
    out = []
    for f in range(params.n_frames):
        ctrl = model.pose(params.theta[f], params.kappa, params.core).points + params.instance[f]
        out.append((np.asarray(tess.W @ ctrl), tess.triangles))
    return out


def compute_metrics(model: Any, params: FitParams, data: FitData, level: int = SURFACE_LEVEL,
                    seq_path: str | Path | None = None, truth: bool = True) -> dict[str, Any]:
    """E_d2m, E_m2d and, with ``truth`` and where the sequence has ``gt/``, the
    ground-truth metrics (:func:`truth_metrics`) under ``"gt"``."""
    from ahs.fit import metrics as M

    surfaces = posed_surfaces(model, params, level)
    d2m, d2m_f = M.e_d2m(surfaces, data)
    m2d, m2d_f, outside = M.silhouette_overflow(surfaces, data)
    out: dict[str, Any] = {
        "E_d2m_mm": d2m, "E_m2d_px": m2d,
        # The share of the model's pixels where the observed hand is not (median over frames).
        "model_outside_share": float(np.median(outside)) if outside else 0.0,
        "per_frame": {fr.stem: {"E_d2m_mm": a, "E_m2d_px": b, "model_outside_share": c}
                      for fr, a, b, c in zip(data.frames, d2m_f, m2d_f, outside)},
    }
    if truth:
        gt = truth_metrics(model, params, data, seq_path, level, surfaces=surfaces)
        if gt is not None:
            out["gt"] = gt
    return out


def truth_metrics(model: Any, params: FitParams, data: FitData, seq_path: str | Path | None = None,
                  level: int = SURFACE_LEVEL, surfaces: list[Mesh] | None = None,
                  outside_share: bool = True) -> dict[str, Any] | None:
    """Metrics against the sequence's ground truth (:func:`ahs.fit.metrics.gt_metrics`,
    best effort), or None when the sequence has no ``gt/``.

    ``outside_share=False`` leaves out ``true_outside_share`` (:func:`true_outside_share`:
    it renders, and it is the same for every fit of the data), for a caller that
    computes it once."""
    from ahs.fit import metrics as M

    src = Path(seq_path if seq_path is not None else data.source) if (seq_path or data.source) else None
    if src is None or not (src / "gt").is_dir():
        return None
    if surfaces is None:
        surfaces = posed_surfaces(model, params, level)
    heads, tails = kin.joint_positions(model.skeleton, kin.identity_pose(model.n_bones), params.kappa)
    rest = model.surface(params.core, level)
    out = M.gt_metrics(surfaces, (heads.points, tails.points), src, data.stems, rest=rest,
                       bone_names=model.template.bone_names, frame=_hand_frame(model, heads.points),
                       template=template_rest_model(model, level))
    if outside_share:
        out["true_outside_share"] = true_outside_share(data, src)
    return out


def true_outside_share(data: FitData, seq_path: str | Path) -> float | None:
    """The floor of ``model_outside_share``: the same measure for the true posed
    surfaces (``gt/frames/<stem>.ply``), median over frames.

    The true hand also has pixels outside the observed hand mask: where the sensor
    drops depth at the silhouette, and beyond the segmentation's wrist cut, so a fit
    is judged against this number rather than against 0.  None when a frame's true
    mesh cannot be read (best effort, as the other ground-truth metrics).
    """
    from ahs.fit import metrics as M

    meshes = []
    for stem in data.stems:
        try:
            m = read_ply(Path(seq_path) / "gt" / "frames" / f"{stem}.ply")
        except InputError:
            return None
        meshes.append((m.vertices, m.faces))
    _, _, share = M.silhouette_overflow(meshes, data)
    return float(np.median(share)) if share else None


def _hand_frame(model: Any, heads: np.ndarray) -> Any:
    from ahs.fit.metrics import HandFrame
    from ahs.model.template import bone_index

    return HandFrame.of_joints(heads, bone_index(model.template, "finger3-1"))


def template_rest_model(model: Any, level: int = SURFACE_LEVEL) -> Any:
    """The unpersonalised template as a :class:`ahs.fit.metrics.RestModel`: the
    do-nothing baseline every personalisation is scored against."""
    from ahs.fit.metrics import RestModel, bone_lengths_mm

    B = model.n_bones
    heads, tails = kin.joint_positions(model.skeleton, kin.identity_pose(B), kin.identity_shape(B))
    return RestModel(model.surface(model.template.vertices, level), _hand_frame(model, heads.points),
                     bone_lengths_mm(heads.points, tails.points))


def update_result(out: str | Path, changes: Mapping[tuple[str, ...], Any],
                  reasons: Mapping[tuple[str, ...], str] | None = None) -> None:
    """Set values of a written fit's ``result.json`` (atomically): ``changes`` maps key
    paths, e.g. ``("metrics", "gt")``, to JSON-able values; non-finite numbers become
    null with their reason under ``"nulls"``, as in :func:`write_fit`, and so do the
    paths of ``reasons`` (path -> why the value is null)."""
    from ahs.io.atomic import write_text

    rj = Path(out) / "result.json"
    doc = json.loads(rj.read_text(encoding="utf-8"))
    nulls = dict(doc.get("nulls") or {})
    for path, value in changes.items():
        node = doc
        for k in path[:-1]:
            node = node.setdefault(k, {})
        node[path[-1]] = strict_json(value, nulls, "$." + ".".join(path))
    for path, why in (reasons or {}).items():
        nulls["$." + ".".join(path)] = why
    doc["nulls"] = nulls
    write_text(rj, json.dumps(doc, indent=2, allow_nan=False) + "\n")


# -- writing ----------------------------------------------------------------------------------
def joints_document(model: Any, params: FitParams, stems: Any, intrinsics: Any) -> dict[str, Any]:
    """``joints.json`` of a fit (CONTRACT.md): the 21 keypoints of the skeleton.

    The keypoints are the fitted skeleton's joints (:func:`ahs.model.kinematics.joint_positions`
    at each frame's pose and the user's ``kappa``), so they carry no instance offsets:
    they are what a tracker posing the personalised rig would see.

    Returns:
        ``{"layout": [21 names], "units": {...}, "frames": {stem: (21, 3) camera frame,
        metres}, "pixels": {stem: (21, 2) (u, v) as :func:`ahs.imaging.camera.project`},
        "rest": (21, 3) rest frame (wrist joint at the origin), metres}``.
    """
    from ahs.model.keypoints import KEYPOINTS, keypoint_map, keypoints
    from ahs.imaging.camera import project

    kmap = keypoint_map(model.template.bone_names)
    frames, pixels = {}, {}
    for f, stem in enumerate(stems):
        h, t = kin.joint_positions(model.skeleton, params.theta[f], params.kappa)
        k = keypoints(h.points, t.points, kmap)
        frames[stem] = k
        pixels[stem] = project(k, intrinsics)
    h, t = kin.joint_positions(model.skeleton, kin.identity_pose(model.n_bones), params.kappa)
    return {"layout": list(KEYPOINTS),
            "units": {"frames": "m, camera frame", "pixels": "px, (u, v)", "rest": "m, rest frame"},
            "frames": frames, "pixels": pixels, "rest": keypoints(h.points, t.points, kmap)}


def write_fit(
    out: str | Path,
    outcome: FitOutcome,
    model: Any,
    data: FitData,
    metrics: dict[str, Any] | None = None,
    versions: dict[str, Any] | None = None,
    level: int = SURFACE_LEVEL,
) -> Path:
    """Write a fit folder (CONTRACT.md) atomically.

    Args:
        out: the fit folder (replaced as a whole if it exists).
        outcome: what the fitter returned.
        model: the :class:`~ahs.model.hand.HandModel` that was fitted.
        data: the data it was fitted to (stems, handedness, skipped frames).
        metrics: precomputed metrics (e.g. :func:`compute_metrics`); None computes them.
        versions: software versions; None: :func:`software_versions`.
        level: tessellation level of the written surfaces.
    Returns:
        the folder.
    """
    p = outcome.params
    F_ = p.n_frames
    if F_ != data.n_frames:
        raise ValueError(f"{F_} fitted frames for {data.n_frames} data frames")
    M = len(p.core)
    if p.instance.shape != (F_, M, 3):
        raise ValueError(f"instance offsets {p.instance.shape}, expected {(F_, M, 3)}")
    if metrics is None:
        metrics = compute_metrics(model, p, data, level)
    surfaces = posed_surfaces(model, p, level)
    tess = model.tessellation(level)
    names = list(model.template.bone_names)
    heads, tails = kin.joint_positions(model.skeleton, kin.identity_pose(model.n_bones), p.kappa)
    pose = {}
    for f, stem in enumerate(data.stems):
        inst = p.instance[f]
        pose[stem] = {
            "theta": p.theta[f],
            "global_rotation_rotvec": p.theta[f, :3],
            "global_translation_m": p.theta[f, 3:6],
            "instance_offsets_m": inst if np.any(inst) else None,
        }
    hand_src = ("intrinsics" if data.intrinsics.handedness is not None
                else f"assumed '{data.handedness}' (intrinsics.json has no handedness)")
    doc = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "method": outcome.method,
        "sequence": str(Path(data.source).resolve()) if data.source else data.source,
        "handedness": data.handedness,
        "handedness_source": hand_src,
        "stems": list(data.stems),
        "skipped": [{"stem": s, "reason": r} for s, r in data.skipped],
        "surface_level": int(level),
        "parameters": {
            "shape": {
                "kappa": p.kappa,
                "global_scale": p.kappa[0],
                "bone_names": names,
                "bone_scales": {n: v for n, v in zip(names, p.kappa[1:1 + len(names)])},
                "palm_width": p.kappa[1 + len(names)],
                "bone_lengths_mm": {n: float(v) for n, v in
                                    zip(names, np.linalg.norm(tails.points - heads.points, axis=1) * 1e3)},
                "core": "control.ply",
            },
            "pose": pose,
        },
        "energies": outcome.energies,
        "metrics": metrics,
        "timings": outcome.timings,
        "versions": versions if versions is not None else software_versions(),
        "config": outcome.config,
        "history": outcome.history,
        "extra": outcome.extra,
        "files": {"rest": "rest.ply", "control": "control.ply", "joints": "joints.json", "model": "model.glb",
                  "frames": {s: f"frames/{s}.ply" for s in data.stems},
                  "masks": {s: f"masks/{s}.png" for s in data.stems}},
    }
    nulls: dict[str, str] = {}
    doc = strict_json(doc, nulls)
    doc["nulls"] = nulls
    text = json.dumps(doc, indent=2, allow_nan=False)  # fail before anything is written
    joints_text = json.dumps(strict_json(joints_document(model, p, data.stems, data.intrinsics)),
                             allow_nan=False)
    out = Path(out)
    rest_V = np.asarray(tess.W @ p.core)
    with atomic_dir(out, kind="fit") as tmp:
        write_ply(tmp / "control.ply", p.core, model.template.faces, comment="rest pose control mesh")
        write_ply(tmp / "rest.ply", rest_V, tess.triangles, comment="rest pose")
        for stem, (V, F) in zip(data.stems, surfaces):
            write_ply(tmp / "frames" / f"{stem}.ply", V, F)
        # The hand masks the fit saw, so that what is drawn from the fit (ahs report)
        # shows its data without segmenting the sequence again.
        from ahs.segment.images import write_mask

        (tmp / "masks").mkdir()
        for fr in data.frames:
            write_mask(tmp / "masks" / f"{fr.stem}.png", fr.mask)
        (tmp / "joints.json").write_text(joints_text + "\n", encoding="utf-8")
        write_rig(tmp / "model.glb", hand_rig(model, p.core, p.kappa, p.theta, data.stems, level),
                  generator=f"ahs {__version__}")
        (tmp / "result.json").write_text(text + "\n", encoding="utf-8")
    return out


# -- reading ------------------------------------------------------------------------------------
def read_masks(fit_dir: str | Path, stems: Any) -> dict[str, np.ndarray] | None:
    """The hand masks a fit was fitted to, ``{stem: (H, W) bool}``, from its
    ``masks/<stem>.png``; None when the fit has none for some of ``stems`` (fits of
    earlier versions)."""
    from ahs.segment.images import read_mask

    out = {}
    for stem in stems:
        f = Path(fit_dir) / "masks" / f"{stem}.png"
        if not f.is_file():
            return None
        out[stem] = read_mask(f)
    return out


def sequence_path(fit_dir: str | Path, recorded: Any) -> Path | None:
    """The sequence folder recorded in a fit's result.json (``"sequence"``), or None.

    An absolute path (what :func:`write_fit` stores) is returned as it is.  A relative
    one (results of earlier versions: relative to the working directory of the fit) is
    taken relative to the current directory if it is a folder there, else against the
    fit folder and each folder above it (the fit's working directory usually held
    the fit), the first that is a folder; an absolute path that is no longer a folder
    (a study moved or copied elsewhere) is looked for the same way by its last two
    parts (``sequences/<name>``); failing all, as recorded (the caller reports it
    missing).
    """
    if not isinstance(recorded, str) or not recorded:
        return None
    rec = Path(recorded)
    if rec.is_dir():
        return rec
    here = Path(fit_dir).resolve()
    # An absolute path that is gone (a study folder moved or copied): its last two
    # parts (``sequences/<name>`` in a study) against the fit folder's parents.
    tail = Path(*rec.parts[-2:]) if rec.is_absolute() else rec
    if not (rec.is_absolute() and len(rec.parts) <= 2):  # "/name" alone says nowhere to look
        for base in (here, *here.parents):
            if (base / tail).is_dir():
                return base / tail
    return rec


def read_fit(out: str | Path) -> FitResult:
    """Read a fit folder written by :func:`write_fit`.

    Raises:
        InputError: missing folder or files, not a fit, malformed result.json.
    """
    out = Path(out)
    rj = out / "result.json"
    if not rj.is_file():
        raise InputError("not a fit folder (no result.json)", out)
    try:
        doc = json.loads(rj.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"malformed result.json ({exc})", rj) from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise InputError(f"not an {FORMAT} result (format={doc.get('format') if isinstance(doc, dict) else None!r})", rj)
    try:
        stems = tuple(doc["stems"])
        shape = doc["parameters"]["shape"]
        pose = doc["parameters"]["pose"]
        kappa = np.asarray(shape["kappa"], dtype=np.float64)
        if kappa.ndim == 1 and len(kappa) == 1 + len(shape["bone_names"]):
            kappa = np.append(kappa, 1.0)  # written before the palm width was a shape parameter
        theta = np.asarray([pose[s]["theta"] for s in stems], dtype=np.float64)
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(f"malformed result.json (missing or bad {exc})", rj) from None
    control = read_ply(out / "control.ply")
    rest = read_ply(out / "rest.ply")
    core = control.vertices
    instance = np.zeros((len(stems),) + core.shape)
    for f, s in enumerate(stems):
        off = pose[s].get("instance_offsets_m")
        if off is not None:
            instance[f] = np.asarray(off, dtype=np.float64)
    frames = {}
    for s in stems:
        m = read_ply(out / "frames" / f"{s}.ply")
        frames[s] = (m.vertices, m.faces)
    if theta.size == 0:
        theta = theta.reshape(0, 0)
    params = FitParams(core=core, kappa=kappa, theta=theta, instance=instance)
    return FitResult(
        path=out, method=doc.get("method", ""), handedness=doc.get("handedness", ""),
        stems=stems, params=params, energies=doc.get("energies", {}),
        metrics=doc.get("metrics", {}), timings=doc.get("timings", {}),
        versions=doc.get("versions", {}), config=doc.get("config", {}),
        history=doc.get("history", []), extra=doc.get("extra", {}),
        rest=(rest.vertices, rest.faces), control=(control.vertices, control.faces),
        frames=frames, raw=doc, sequence=sequence_path(out, doc.get("sequence")),
    )
