"""Fit-quality metrics (CONTRACT.md), independent of the fitting algorithm.

Without ground truth (usable on real data), as in Tkach et al. 2016/2017:

- :func:`e_d2m`: mean over frames of the mean 3D distance (mm) from each segmented
  sensor point (``FrameData.all_points``) to the closest point of the posed model
  surface (exact point-to-triangle distances, ``igl.point_mesh_squared_distance``).
- :func:`e_m2d`: mean over frames of the mean 2D distance (px) from each rendered
  model pixel outside the sensor's hand silhouette to that silhouette (the model is
  rendered at full resolution with :class:`~ahs.sensor.render.DepthRenderer`; the
  distance of a pixel is ``scipy.ndimage.distance_transform_edt`` of the complement of
  the mask, i.e. the Euclidean pixel distance to the nearest silhouette pixel).  The
  mean is over the pixels outside; a frame without rendered pixels outside counts 0.

With ground truth (:func:`gt_metrics`, evaluation only: it reads ``gt/``, which no
fitter does): surface distances between fitted and true posed surfaces in both
directions (mean and 95th percentile, mm, per frame and overall), bone-length errors
(mm) and, optionally, the rest-pose surface distance after rigid alignment.

"Surfaces" are per-frame ``(V, F)`` pairs: posed model surfaces (camera frame,
metres), in the order of ``data.frames``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence as Seq
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from ahs.errors import InputError
from ahs.fit.types import FitData, FitParams

__all__ = ["true_params", "point_surface_distance", "e_d2m", "e_m2d", "silhouette_distance", "gt_metrics",
           "surface_distances", "rigid_align", "bone_lengths_mm", "true_bone_lengths"]

Mesh = tuple[npt.ArrayLike, npt.ArrayLike]


def true_params(model: Any, gt: dict[str, Any]) -> FitParams:
    """The simulator's true parameters (``gt/params.json`` as a dict) as :class:`FitParams`
    of ``model``: the template retargeted to the true bone lengths, the true poses, no
    instance offsets.  Evaluation and benchmarks only; no fitter reads ``gt/``."""
    kappa = np.asarray(gt["kappa"], dtype=np.float64)
    theta = np.asarray([f["theta"] for f in gt["frames"]], dtype=np.float64)
    core = model.rest_vertices(kappa).points
    return FitParams(core, kappa, theta, np.zeros((len(theta),) + core.shape))


def _mesh(m: Mesh) -> tuple[np.ndarray, np.ndarray]:
    V = np.ascontiguousarray(np.asarray(m[0], dtype=np.float64))
    F = np.ascontiguousarray(np.asarray(m[1], dtype=np.int64))
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3:
        raise ValueError(f"a surface is (V (n, 3), F (m, 3)); got {V.shape}, {F.shape}")
    return V, F


def point_surface_distance(points: npt.ArrayLike, surface: Mesh) -> np.ndarray:
    """Distance (m) from each point (N, 3) to the closest point of a triangle mesh."""
    import igl

    P = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
    if len(P) == 0:
        return np.zeros(0)
    V, F = _mesh(surface)
    sq = igl.point_mesh_squared_distance(P, V, F)[0]
    return np.sqrt(np.maximum(np.asarray(sq, dtype=np.float64), 0.0))


def _check_frames(surfaces: Seq[Mesh], data: FitData) -> None:
    if len(surfaces) != data.n_frames:
        raise ValueError(f"{len(surfaces)} surfaces for {data.n_frames} frames")


def e_d2m(surfaces: Seq[Mesh], data: FitData) -> tuple[float, list[float]]:
    """Data-to-model distance: (mean over frames in mm, per-frame means in mm)."""
    _check_frames(surfaces, data)
    per = []
    for surf, fr in zip(surfaces, data.frames):
        d = point_surface_distance(fr.all_points, surf)
        per.append(float(d.mean() * 1e3) if len(d) else 0.0)
    return (float(np.mean(per)) if per else 0.0), per


def silhouette_distance(rendered: npt.ArrayLike, mask: npt.ArrayLike) -> tuple[float, int]:
    """Mean distance (px) of the ``rendered`` pixels outside ``mask`` to ``mask``.

    Returns:
        (mean px, number of pixels outside); (0, 0) when none is outside.  An empty
        ``mask`` with pixels outside gives ``inf`` (no silhouette to measure to).
    """
    r = np.asarray(rendered, dtype=bool)
    m = np.asarray(mask, dtype=bool)
    if r.shape != m.shape:
        raise ValueError(f"rendered {r.shape} and mask {m.shape} differ")
    out = r & ~m
    n = int(out.sum())
    if n == 0:
        return 0.0, 0
    if not m.any():
        return float("inf"), n
    dist = ndimage.distance_transform_edt(~m)
    return float(dist[out].mean()), n


def e_m2d(surfaces: Seq[Mesh], data: FitData) -> tuple[float, list[float]]:
    """Model-to-data silhouette distance: (mean over frames in px, per-frame in px)."""
    from ahs.sensor.render import DepthRenderer

    _check_frames(surfaces, data)
    per: list[float] = []
    renderer = DepthRenderer(data.intrinsics, stride=1)
    topology = None
    for surf, fr in zip(surfaces, data.frames):
        V, F = _mesh(surf)
        if topology is None or topology[0] != len(V) or not np.array_equal(topology[1], F):
            renderer.add_mesh("model", V, F)
            topology = (len(V), F)
        else:
            renderer.set_vertices("model", V)
        res = renderer.render()
        per.append(silhouette_distance(res.mask, fr.mask)[0])
    return (float(np.mean(per)) if per else 0.0), per


# -- ground truth ---------------------------------------------------------------------------
def surface_distances(a: Mesh, b: Mesh) -> tuple[np.ndarray, np.ndarray]:
    """Distances (m) a->b (a's vertices to b's surface) and b->a."""
    Va, _ = _mesh(a)
    Vb, _ = _mesh(b)
    return point_surface_distance(Va, b), point_surface_distance(Vb, a)


def _stats_mm(d: np.ndarray) -> dict[str, float]:
    return {"mean_mm": float(d.mean() * 1e3), "p95_mm": float(np.percentile(d, 95.0) * 1e3)}


def rigid_align(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Kabsch: rotation R and translation t minimising ``|R src + t - dst|`` (rows)."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    H = (src - cs).T @ (dst - cd)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, cd - R @ cs


def _align_surfaces(a: Mesh, b: Mesh, iterations: int = 30) -> np.ndarray:
    """a's vertices rigidly aligned to b: by vertex correspondence when the meshes
    share a topology, else by point-to-point ICP (closest points on b) from the
    centroids."""
    import igl

    Va, Fa = _mesh(a)
    Vb, Fb = _mesh(b)
    if Va.shape == Vb.shape and np.array_equal(Fa, Fb):
        R, t = rigid_align(Va, Vb)
        return Va @ R.T + t
    X = Va - Va.mean(axis=0) + Vb.mean(axis=0)
    for _ in range(iterations):
        C = igl.point_mesh_squared_distance(np.ascontiguousarray(X), Vb, Fb)[2]
        R, t = rigid_align(X, np.asarray(C))
        X = X @ R.T + t
        if np.linalg.norm(R - np.eye(3)) < 1e-7 and np.linalg.norm(t) < 1e-8:
            break
    return X


def bone_lengths_mm(heads: npt.ArrayLike, tails: npt.ArrayLike) -> np.ndarray:
    """(B,) bone lengths head -> tail in mm from (B, 3) joint positions in metres."""
    return np.linalg.norm(np.asarray(tails, float) - np.asarray(heads, float), axis=1) * 1e3


def true_bone_lengths(params: Any, bone_names: Seq[str]) -> tuple[np.ndarray | None, str | None]:
    """The true bone lengths (mm) of ``bone_names`` from a simulator's ``gt/params.json``.

    CONTRACT.md fixes only ``shape.bone_lengths_mm``: bone name -> mm, keyed by the
    template's names (``finger3-1.L`` or ``finger3-1``) or anatomical ones
    (``middle_proximal``, ``pinky`` for ``little``; :func:`ahs.model.template.anatomical_name`).
    ahs's own simulator before that also wrote a top-level ``bone_lengths_mm`` list in
    the order of ``bone_names``, which is read too.

    Returns:
        ((B,) lengths in the order of ``bone_names``, None), or (None, why not).
    """
    from ahs.model.template import anatomical_name, bone_stem

    if not isinstance(params, dict):
        return None, "not a JSON object"
    shape = params.get("shape")
    table = shape.get("bone_lengths_mm") if isinstance(shape, dict) else None
    if table is None and isinstance(params.get("bone_lengths_mm"), list) and isinstance(params.get("bone_names"), list):
        table = dict(zip(params["bone_names"], params["bone_lengths_mm"]))
    if not isinstance(table, dict):
        return None, "no shape.bone_lengths_mm (bone name -> mm)"
    def norm(k: object) -> str:
        return str(k).strip().lower().replace("pinky", "little")

    lookup = {norm(k): v for k, v in table.items()}
    out = []
    for n in bone_names:
        for key in (norm(n), norm(bone_stem(n)), anatomical_name(n)):
            if key in lookup:
                v = lookup[key]
                break
        else:
            return None, f"no length for bone {n} ({anatomical_name(n)}) in shape.bone_lengths_mm"
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            return None, f"bone length of {n} is not a positive number ({v!r})"
        out.append(float(v))
    return np.asarray(out), None


#: The flat summary numbers of each part of :func:`gt_metrics`.
_PART_KEYS = {
    "posed surface": ("surface_mean_mm", "fit_to_true_mean_mm", "fit_to_true_p95_mm", "true_to_fit_mean_mm",
                      "true_to_fit_p95_mm"),
    "bone-length": ("bone_length_mae_mm",),
    "rest-pose surface": ("rest_mean_mm",),
}


def _unavailable(out: dict[str, Any], part: str, where: Path, why: str, keys: bool = True) -> None:
    """Record why the ``part`` metrics could not be computed (per flat key, under
    ``"unavailable"``), and warn once."""
    import warnings

    for k in (_PART_KEYS[part] if keys else ()):
        out.setdefault("unavailable", {})[k] = f"{where}: {why}"
    warnings.warn(f"{where}: {why}; the {part} metrics against ground truth are left out"
                  + (" (null)" if keys else " for those frames"), stacklevel=3)


def gt_metrics(
    surfaces: Seq[Mesh],
    joints: tuple[npt.ArrayLike, npt.ArrayLike] | None,
    seq_path: str | Path,
    stems: Seq[str],
    rest: Mesh | None = None,
    bone_names: Seq[str] | None = None,
) -> dict[str, Any]:
    """Ground-truth metrics of a fit of a simulated sequence (reads ``seq_path/gt``).

    Best effort (CONTRACT.md: evaluation never costs the result): ground truth can come
    from any simulator and only ``gt/frames/<stem>.ply`` and ``gt/rest.ply`` are
    guaranteed.  A part that cannot be computed (a missing or unreadable mesh, a
    ``gt/params.json`` without bone lengths this project can match) is ``None`` in the
    flat summary, its reason is under ``"unavailable"``, and a warning names the file;
    nothing raises for what ``gt/`` holds.

    Args:
        surfaces: fitted posed surfaces ``(V, F)`` per stem (camera frame, metres).
        joints: fitted ``(heads, tails)`` (B, 3) metres in any one pose (lengths are
            pose-invariant), or None to skip the bone-length errors.
        seq_path: the sequence folder (must have ``gt/``).
        stems: the stems of ``surfaces``.
        rest: optional fitted rest-pose surface, compared with ``gt/rest.ply`` after a
            rigid alignment.
        bone_names: (B,) names of the fitted bones (default ``bone0``, ...), matched
            against the true ones by :func:`true_bone_lengths`.
    Returns:
        JSON-serialisable dict: flat summary numbers first (``surface_mean_mm``
        (symmetric), ``fit_to_true_mean_mm``, ``fit_to_true_p95_mm``,
        ``true_to_fit_mean_mm``, ``true_to_fit_p95_mm``, ``bone_length_mae_mm``,
        ``rest_mean_mm``; each None where it could not be computed), then
        ``surface`` {``fit_to_true``, ``true_to_fit``: {mean_mm,
        p95_mm} overall (pooled over all frames' samples), ``symmetric_mean_mm``,
        ``per_frame``: {stem: {...}}}, ``bones`` {``mean_abs_mm``, ``max_abs_mm``,
        ``per_bone_mm``: {name: signed error fitted - true}}, optional ``rest``,
        and ``unavailable`` ({flat key: "file: why"}) for each number left out.
    Raises:
        InputError: the sequence has no ``gt/`` folder at all.
    """
    from ahs.io.ply import read_ply

    seq_path = Path(seq_path)
    gt = seq_path / "gt"
    if not gt.is_dir():
        raise InputError("no ground truth (gt/) in this sequence", seq_path)
    if len(surfaces) != len(stems):
        raise ValueError(f"{len(surfaces)} surfaces for {len(stems)} stems")
    out: dict[str, Any] = {}
    per_frame: dict[str, Any] = {}
    all_ft, all_tf = [], []
    missing = []
    for surf, stem in zip(surfaces, stems):
        path = gt / "frames" / f"{stem}.ply"
        try:
            true = read_ply(path)
        except InputError as exc:
            missing.append((path, str(exc)))
            continue
        ft, tf = surface_distances(surf, (true.vertices, true.faces))
        all_ft.append(ft)
        all_tf.append(tf)
        per_frame[stem] = {"fit_to_true": _stats_mm(ft), "true_to_fit": _stats_mm(tf)}
    if missing:
        why = missing[0][1].split(": ", 1)[-1]
        _unavailable(out, "posed surface", missing[0][0],
                     why + (f" (and {len(missing) - 1} more frames)" if len(missing) > 1 else ""), keys=not per_frame)
        if per_frame:
            out["surface_frames_missing"] = [str(m[0].stem) for m in missing]
    if per_frame:
        ft, tf = np.concatenate(all_ft), np.concatenate(all_tf)
        s_ft, s_tf = _stats_mm(ft), _stats_mm(tf)
        out["surface"] = {
            "sampling": "vertices of each surface to the other's triangles",
            "fit_to_true": s_ft, "true_to_fit": s_tf,
            "symmetric_mean_mm": 0.5 * (s_ft["mean_mm"] + s_tf["mean_mm"]),
            "per_frame": per_frame,
        }
    if joints is not None:
        fit_len = bone_lengths_mm(*joints)
        names = list(bone_names) if bone_names is not None else [f"bone{b}" for b in range(len(fit_len))]
        params_path = gt / "params.json"
        try:
            params = json.loads(params_path.read_text(encoding="utf-8"))
            true_len, why = true_bone_lengths(params, names)
        except FileNotFoundError:
            true_len, why = None, "missing"
        except (OSError, UnicodeDecodeError, ValueError) as exc:
            true_len, why = None, f"unreadable ({type(exc).__name__}: {exc})"
        if true_len is None:
            _unavailable(out, "bone-length", params_path, str(why))
        else:
            err = fit_len - true_len
            out["bones"] = {
                "mean_abs_mm": float(np.mean(np.abs(err))),
                "max_abs_mm": float(np.max(np.abs(err))),
                "per_bone_mm": {n: float(e) for n, e in zip(names, err)},
            }
    if rest is not None:
        path = gt / "rest.ply"
        try:
            true = read_ply(path)
        except InputError as exc:
            _unavailable(out, "rest-pose surface", path, str(exc).split(": ", 1)[-1])
        else:
            X = _align_surfaces(rest, (true.vertices, true.faces))
            _, F = _mesh(rest)
            ft, tf = surface_distances((X, F), (true.vertices, true.faces))
            out["rest"] = {"aligned": "rigid", "fit_to_true": _stats_mm(ft),
                           "true_to_fit": _stats_mm(tf)}
    # Flat numeric summary first (for one-line reports), then the details.
    flat: dict[str, Any] = {k: None for k in ("surface_mean_mm", "fit_to_true_mean_mm", "fit_to_true_p95_mm",
                                               "true_to_fit_mean_mm", "true_to_fit_p95_mm")}
    if "surface" in out:
        su = out["surface"]
        flat["surface_mean_mm"] = su["symmetric_mean_mm"]
        flat["fit_to_true_mean_mm"] = su["fit_to_true"]["mean_mm"]
        flat["fit_to_true_p95_mm"] = su["fit_to_true"]["p95_mm"]
        flat["true_to_fit_mean_mm"] = su["true_to_fit"]["mean_mm"]
        flat["true_to_fit_p95_mm"] = su["true_to_fit"]["p95_mm"]
    if joints is not None:
        flat["bone_length_mae_mm"] = out["bones"]["mean_abs_mm"] if "bones" in out else None
    if rest is not None:
        flat["rest_mean_mm"] = (0.5 * (out["rest"]["fit_to_true"]["mean_mm"] + out["rest"]["true_to_fit"]["mean_mm"])
                                if "rest" in out else None)
    return {**flat, **out}
