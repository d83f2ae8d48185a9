"""Fit-quality metrics (CONTRACT.md), independent of the fitting algorithm.

Without ground truth (usable on real data), as in Tkach et al. 2016/2017:

- :func:`e_d2m`: mean over frames of the mean 3D distance (mm) from each segmented
  sensor point (``FrameData.all_points``) to the closest point of the posed model
  surface (exact point-to-triangle distances, ``igl.point_mesh_squared_distance``).
- :func:`e_m2d`: mean over frames of the mean 2D distance (px) from each rendered
  model pixel outside the sensor's hand silhouette to that silhouette (the model is
  rendered at full resolution with :class:`~ahs.imaging.render.DepthRenderer`; the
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

import copy
import json
import math
from collections.abc import Sequence as Seq
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from ahs.errors import InputError
from ahs.fit.types import FitData, FitParams
from ahs.model.nearest import as_mesh as _mesh
from ahs.model.nearest import point_surface_distance

__all__ = ["true_params", "point_surface_distance", "e_d2m", "e_m2d", "silhouette_overflow", "silhouette_distance", "gt_metrics",
           "surface_distances", "similarity_align", "align_rest", "rest_errors", "HandFrame", "bone_errors",
           "bone_lengths_mm", "true_bone_lengths", "WRIST_MARGIN_MM"]

Mesh = tuple[npt.ArrayLike, npt.ArrayLike]


def true_params(model: Any, gt: dict[str, Any]) -> FitParams:
    """The simulator's true parameters (``gt/params.json`` as a dict) as :class:`FitParams`
    of ``model``: the template retargeted to the true bone lengths, the true poses, no
    instance offsets.  Evaluation and benchmarks only; no fitter reads ``gt/``.

    The palm width is the simulated subject's (``shape.palm_width``; the simulator's
    own ``kappa`` poses a skeleton already widened, so its last entry is 1)."""
    B = model.n_bones
    kappa = np.asarray(gt["kappa"], dtype=np.float64)[:1 + B]
    kappa = np.append(kappa, float((gt.get("shape") or {}).get("palm_width", 1.0)))
    theta = np.asarray([f["theta"] for f in gt["frames"]], dtype=np.float64)
    core = model.rest_vertices(kappa).points
    return FitParams(core, kappa, theta, np.zeros((len(theta),) + core.shape))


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
    mean, per, _ = silhouette_overflow(surfaces, data)
    return mean, per


def silhouette_overflow(surfaces: Seq[Mesh], data: FitData) -> tuple[float, list[float], list[float]]:
    """E_m2d (mean over frames, px), its per-frame values (px), and per frame the share
    of the model's rendered pixels that fall outside the observed hand mask (0..1; 0
    for a frame where nothing of the model is rendered)."""
    from ahs.imaging.render import DepthRenderer

    _check_frames(surfaces, data)
    per: list[float] = []
    share: list[float] = []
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
        d, n_out = silhouette_distance(res.mask, fr.mask)
        per.append(d)
        n_model = int(np.asarray(res.mask, dtype=bool).sum())
        share.append(n_out / n_model if n_model else 0.0)
    return (float(np.mean(per)) if per else 0.0), per, share


# -- ground truth ---------------------------------------------------------------------------
def surface_distances(a: Mesh, b: Mesh) -> tuple[np.ndarray, np.ndarray]:
    """Distances (m) a->b (a's vertices to b's surface) and b->a."""
    Va, _ = _mesh(a)
    Vb, _ = _mesh(b)
    return point_surface_distance(Va, b), point_surface_distance(Vb, a)


def _stats_mm(d: np.ndarray) -> dict[str, float]:
    return {"mean_mm": float(d.mean() * 1e3), "p95_mm": float(np.percentile(d, 95.0) * 1e3)}


# -- the personalised model against the truth and the do-nothing baselines ---------------------
#: Left out of rest-pose comparisons: everything proximal of this distance (mm) beyond the
#: wrist joint along the hand's long axis, where simulators (and the template) cut the
#: forearm in different places and the cap or the forearm stub would dominate the error.
WRIST_MARGIN_MM = 10.0


@dataclass(frozen=True)
class HandFrame:
    """Where a rest-pose hand model has its wrist: the cut of rest-pose comparisons.

    Attributes:
        wrist: (3,) the wrist joint (metres, the model's rest frame).
        axis: (3,) unit vector from the wrist towards the middle finger's MCP joint.
    """

    wrist: np.ndarray
    axis: np.ndarray

    def beyond(self, X: np.ndarray, margin_mm: float = WRIST_MARGIN_MM) -> np.ndarray:
        """(N,) bool: points of X (N, 3) more than ``margin_mm`` distal of the wrist."""
        return (np.asarray(X) - self.wrist) @ self.axis > margin_mm * 1e-3

    def mapped(self, s: float, R: np.ndarray, t: np.ndarray) -> "HandFrame":
        """The frame after ``x -> s R x + t``."""
        return HandFrame(s * R @ self.wrist + t, R @ self.axis)

    @staticmethod
    def of_joints(heads: npt.ArrayLike, middle_mcp: int) -> "HandFrame":
        """From rest bone heads (B, 3): the root bone's head is the wrist, ``middle_mcp``
        the bone whose head is the middle finger's MCP joint."""
        H = np.asarray(heads, dtype=np.float64)
        a = H[middle_mcp] - H[0]
        return HandFrame(H[0].copy(), a / np.linalg.norm(a))


def similarity_align(src: np.ndarray, dst: np.ndarray, scale: bool) -> tuple[float, np.ndarray, np.ndarray]:
    """Umeyama (1991): s, R, t minimising ``|s R src + t - dst|^2`` over rows (s = 1
    unless ``scale``)."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    A, B = src - cs, dst - cd
    U, S, Vt = np.linalg.svd(A.T @ B / len(src))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    s = float(np.trace(np.diag(S) @ D) / (A * A).sum(axis=1).mean()) if scale else 1.0
    return s, R, cd - s * R @ cs


def _beyond(frame: HandFrame | None, X: np.ndarray, margin_mm: float) -> np.ndarray:
    """Points past the wrist cut; every point when there is no wrist (``frame`` None)."""
    return np.ones(len(X), dtype=bool) if frame is None else frame.beyond(X, margin_mm)


def align_rest(model: Mesh, frame: HandFrame | None, true: Mesh, scale: bool = False, iterations: int = 60,
               margin_mm: float = WRIST_MARGIN_MM, max_points: int | None = 5000
               ) -> tuple[float, np.ndarray, np.ndarray]:
    """Rigid (or, with ``scale``, similarity) alignment ``x -> s R x + t`` of a rest-pose
    model onto the true rest surface, by symmetric ICP with the wrist region left out.

    Both surfaces are in hand frames (wrist near the origin, fingers along one axis), so
    the ICP starts from the identity.  Each iteration pairs the model's vertices beyond
    its wrist cut with their closest points on the truth, and the truth's vertices
    beyond the (mapped) cut with their closest points on the mapped model, and solves
    for the transform in closed form (:func:`similarity_align`); it stops when the
    transform stops moving (1e-9).  Surfaces of one topology start from the transform
    of their corresponding vertices.  Each side's pairs are every k-th vertex, at most
    ``max_points`` of them (None: all): the transform is fixed by a few thousand pairs,
    and the errors are then measured on every vertex (:func:`rest_errors`).  Measured
    on a template-simulator fit (6950 vertices a side; with each tree built once): 1.7
    s against 3.5 s with every vertex, the symmetric error within 0.001 mm (0.004 mm
    with 3000 pairs).

    Returns:
        s, R (3, 3), t (3,) mapping the model's frame onto the truth's.
    """
    import igl

    Vm, Fm = _mesh(model)
    Vt, Ft = _mesh(true)
    keep = _beyond(frame, Vm, margin_mm)
    A = Vm[keep]
    s, R, t = 1.0, np.eye(3), np.zeros(3)

    def every_kth(X: np.ndarray) -> np.ndarray:
        return X if max_points is None or len(X) <= max_points else X[:: -(-len(X) // max_points)]

    if Vm.shape == Vt.shape and np.array_equal(Fm, Ft):
        # One topology (the same subdivision of one control mesh): the vertices correspond,
        # which gives the ICP its start (and the answer, where only a motion separates them).
        s, R, t = similarity_align(A, Vt[keep], scale)
    # Both surfaces stay where they are and the query points move: a similarity maps
    # closest points to closest points, so each AABB tree is built once (a rebuild per
    # call was 90 % of the time: 1.8 s for a full-resolution truth).
    Vt, Vm = np.ascontiguousarray(Vt, dtype=np.float64), np.ascontiguousarray(Vm, dtype=np.float64)
    Ft, Fm = np.ascontiguousarray(Ft, dtype=np.int64), np.ascontiguousarray(Fm, dtype=np.int64)
    tree_t, tree_m = igl.AABB(), igl.AABB()
    tree_t.init(Vt, Ft)
    tree_m.init(Vm, Fm)
    A = every_kth(A)
    for _ in range(iterations):
        X = s * A @ R.T + t
        C1 = np.asarray(tree_t.squared_distance(Vt, Ft, np.ascontiguousarray(X))[2])
        Q = every_kth(Vt[_beyond(None if frame is None else frame.mapped(s, R, t), Vt, margin_mm)])
        Qm = np.ascontiguousarray(((Q - t) @ R) / s)  # the truth's points in the model's frame
        back = np.asarray(tree_m.squared_distance(Vm, Fm, Qm)[2])  # the model-side points, model frame
        s1, R1, t1 = similarity_align(np.vstack([A, back]), np.vstack([C1, Q]), scale)
        moved = abs(s1 - s) + np.linalg.norm(R1 - R) + np.linalg.norm(t1 - t)
        s, R, t = s1, R1, t1
        if moved < 1e-9:
            break
    return s, R, t


def rest_errors(model: Mesh, frame: HandFrame | None, true: Mesh, scale: bool = False,
                margin_mm: float = WRIST_MARGIN_MM) -> dict[str, Any]:
    """A rest-pose model against the true rest surface after :func:`align_rest`.

    Returns:
        {"model_to_true": {mean_mm, p95_mm}, "true_to_model": {...}, "mean_mm" (the
        symmetric mean), "scale" (1 unless ``scale``), "size_mm": {"model", "true"}
        (largest distance of the surface beyond the cut from the model's wrist joint),
        "transform": {"s", "R", "t"}}; distances are over vertices beyond the wrist cut
        of each surface, to the other's triangles (mm).
    """
    s, R, t = align_rest(model, frame, true, scale, margin_mm=margin_mm)
    Vm, Fm = _mesh(model)
    Vt, Ft = _mesh(true)
    X = s * Vm @ R.T + t
    fr = None if frame is None else frame.mapped(s, R, t)
    a = X[_beyond(frame, Vm, margin_mm)]
    b = Vt[_beyond(fr, Vt, margin_mm)]
    d_mt = point_surface_distance(a, (Vt, Ft))
    d_tm = point_surface_distance(b, (X, Fm))
    mt, tm = _stats_mm(d_mt), _stats_mm(d_tm)
    out = {"model_to_true": mt, "true_to_model": tm, "mean_mm": 0.5 * (mt["mean_mm"] + tm["mean_mm"]),
           "scale": s, "transform": {"s": s, "R": R.tolist(), "t": t.tolist()}}
    if fr is not None:
        out["size_mm"] = {"model": float(np.linalg.norm(a - fr.wrist, axis=1).max() * 1e3),
                          "true": float(np.linalg.norm(b - fr.wrist, axis=1).max() * 1e3)}
    return out


def bone_errors(fitted_mm: npt.ArrayLike, true_mm: npt.ArrayLike, names: Seq[str]) -> dict[str, Any]:
    """Signed (fitted - true) and absolute bone-length errors, per bone and per digit.

    A digit's length is the sum of its three template bones (the thumb's include its
    metacarpal, ``finger1-1``); the palm is the mean of the four metacarpals of fingers
    2-5.  The signed means are the finding that matters (a bias), not noise.

    Returns:
        {"mean_abs_mm", "max_abs_mm", "mean_signed_mm", "per_bone_mm" {name: signed},
        "digits_mm" {thumb .. little, palm: signed}} (mm).
    """
    from ahs.model.template import FINGERS, bone_stem

    fit = np.asarray(fitted_mm, dtype=np.float64)
    true = np.asarray(true_mm, dtype=np.float64)
    err = fit - true
    stems = [bone_stem(n) for n in names]
    digits: dict[str, float] = {}
    for k, finger in enumerate(FINGERS, start=1):
        idx = [i for i, st in enumerate(stems) if st.startswith(f"finger{k}-")]
        if idx:
            digits[finger] = float(err[idx].sum())
    meta = [i for i, st in enumerate(stems) if st.startswith("metacarpal")]
    if meta:
        digits["palm"] = float(err[meta].mean())
    return {"mean_abs_mm": float(np.mean(np.abs(err))), "max_abs_mm": float(np.max(np.abs(err))),
            "mean_signed_mm": float(np.mean(err)),
            "per_bone_mm": {n: float(e) for n, e in zip(names, err)}, "digits_mm": digits}


def proportions_recovered(fitted_mm: npt.ArrayLike, true_mm: npt.ArrayLike,
                          template_mm: npt.ArrayLike) -> dict[str, float] | None:
    """How much of the hand's own proportions the fitted skeleton recovers.

    A hand departs from the template's proportions by ``d = L - c L0`` (per bone, mm),
    ``c = <L, L0> / <L0, L0>`` the single scale that brings the template's bone lengths
    ``L0`` closest to the true ``L`` (least squares); the fit's departure is
    ``d_hat = L_hat - c L0``.  The recovered share is the regression slope of ``d_hat``
    on ``d`` through the origin, ``<d_hat, d> / <d, d>``: 1 when the fit has the hand's
    proportions, 0 when it has the template's (the best-scaled template's share is 0
    by definition), and the fit's own global-scale error drops out (``<L0, d> = 0``).
    Why: a bone-length error mixes the subject's departure from the template with
    how much of it the fit gives back; over subjects drawn with wide proportions a fit
    that keeps the template's proportions has a bone-length error that only measures
    the draw, and its mean signed error per digit is the draws' mean.

    Args:
        fitted_mm, true_mm, template_mm: (B,) bone lengths, mm, in the same order.
    Returns:
        {"share": slope, "correlation": ``<d_hat, d> / (|d_hat| |d|)`` (uncentred, as the
        slope is: 1 when ``d_hat`` is a positive multiple of ``d``),
        "departure_rms_mm": rms of ``d``, "scale": ``c``}, or None where the hand has
        the template's proportions (``d`` = 0) or a length is not finite.
    """
    Lh, L, L0 = (np.asarray(a, dtype=np.float64) for a in (fitted_mm, true_mm, template_mm))
    if not (Lh.shape == L.shape == L0.shape) or not np.all(np.isfinite(np.concatenate([Lh, L, L0]))):
        return None
    c = float(L @ L0 / (L0 @ L0))
    d, dh = L - c * L0, Lh - c * L0
    dd = float(d @ d)
    if dd <= 1e-12 * float(L @ L):
        return None
    dhd, nh = float(dh @ d), float(np.linalg.norm(dh))
    r = dhd / (nh * math.sqrt(dd)) if nh > 0 else 0.0
    return {"share": dhd / dd, "correlation": r, "departure_rms_mm": math.sqrt(dd / len(d)), "scale": c}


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
    "bone-length": ("bone_length_mae_mm", "bone_length_signed_mm", "template_bone_length_mae_mm",
                    "scaled_template_bone_length_mae_mm", "proportions_recovered"),
    "rest-pose surface": ("rest_mean_mm", "rest_p95_mm", "template_rest_mean_mm", "scaled_template_rest_mean_mm",
                          "scaled_template_scale", "beats_template", "beats_scaled_template"),
}


@dataclass(frozen=True)
class RestModel:
    """A rest-pose hand model to score against the truth (the fit or a baseline).

    Attributes:
        surface: (V, F) rest-pose surface, metres, in the model's rest frame.
        frame: its wrist (:class:`HandFrame`), or None for surfaces without one.
        lengths_mm: (B,) its bone lengths, or None.
    """

    surface: Mesh
    frame: HandFrame | None = None
    lengths_mm: np.ndarray | None = None


def _unavailable(out: dict[str, Any], part: str, where: Path, why: str, keys: bool = True) -> None:
    """Record why the ``part`` metrics could not be computed (per flat key, under
    ``"unavailable"``), and warn once."""
    import warnings

    for k in (_PART_KEYS[part] if keys else ()):
        out.setdefault("unavailable", {})[k] = f"{where}: {why}"
    warnings.warn(f"{where}: {why}; the {part} metrics against ground truth are left out"
                  + (" (null)" if keys else " for those frames"), stacklevel=3)


_BASELINE_CACHE: dict[tuple[str, str], tuple[dict[str, Any], dict[str, Any]]] = {}


def _baseline_rest_errors(template: RestModel, true: tuple[np.ndarray, np.ndarray]
                          ) -> tuple[dict[str, Any], dict[str, Any]]:
    """:func:`rest_errors` of the template, rigidly and with the best scale, against the
    true rest surface; remembered by content (``both`` and studies score several fits
    of one sequence against the same baselines: two ICP runs of ~2.5 s each saved)."""
    import hashlib

    def digest(*arrays: np.ndarray) -> str:
        h = hashlib.sha1()
        for a in arrays:
            h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()

    tv, tf = template.surface
    fr = [] if template.frame is None else [np.asarray(template.frame.wrist), np.asarray(template.frame.axis)]
    key = (digest(tv, tf, *fr), digest(*true))
    if key not in _BASELINE_CACHE:
        if len(_BASELINE_CACHE) >= 8:
            _BASELINE_CACHE.pop(next(iter(_BASELINE_CACHE)))
        _BASELINE_CACHE[key] = (rest_errors(template.surface, template.frame, true),
                                rest_errors(template.surface, template.frame, true, scale=True))
    plain, scaled = _BASELINE_CACHE[key]
    return copy.deepcopy(plain), copy.deepcopy(scaled)


def gt_metrics(
    surfaces: Seq[Mesh],
    joints: tuple[npt.ArrayLike, npt.ArrayLike] | None,
    seq_path: str | Path,
    stems: Seq[str],
    rest: Mesh | None = None,
    bone_names: Seq[str] | None = None,
    frame: HandFrame | None = None,
    template: RestModel | None = None,
) -> dict[str, Any]:
    """Ground-truth metrics of a fit of a simulated sequence (reads ``seq_path/gt``).

    What the user takes away is the personalised model, so beside the posed surfaces
    this scores the rest model (``rest`` against ``gt/rest.ply``) and the bone lengths,
    each against the do-nothing baselines built from ``template``: the template
    rigidly aligned, and the template with the best single scale (similarity ICP,
    :func:`rest_errors`).  Rest-pose comparisons leave out the wrist region
    (:data:`WRIST_MARGIN_MM` beyond each model's wrist joint, ``frame``), where
    simulators cut the forearm differently.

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
        rest: optional fitted rest-pose surface, compared with ``gt/rest.ply``.
        bone_names: (B,) names of the fitted bones (default ``bone0``, ...), matched
            against the true ones by :func:`true_bone_lengths`.
        frame: the fitted rest model's wrist (None: no wrist cut).
        template: the unpersonalised template, for the baselines (None: none).
    Returns:
        JSON-serialisable dict: flat summary numbers first (``surface_mean_mm``
        (symmetric), ``fit_to_true_mean_mm``, ``fit_to_true_p95_mm``,
        ``true_to_fit_mean_mm``, ``true_to_fit_p95_mm``; ``bone_length_mae_mm``,
        ``bone_length_signed_mm``, ``proportions_recovered`` (with ``template``: the
        share of the hand's departure from the template's proportions that the fitted
        bones recover, :func:`proportions_recovered`); ``rest_mean_mm`` (symmetric), ``rest_p95_mm``;
        with ``template`` also ``template_rest_mean_mm``,
        ``scaled_template_rest_mean_mm``, ``scaled_template_scale``,
        ``template_bone_length_mae_mm``, ``scaled_template_bone_length_mae_mm``, and
        ``beats_template`` / ``beats_scaled_template`` (the fit's rest error is below
        the baseline's); each None where it could not be computed), then ``surface``
        {``fit_to_true``, ``true_to_fit``: {mean_mm, p95_mm} overall (pooled over all
        frames' samples), ``symmetric_mean_mm``, ``per_frame``: {stem: {...}}},
        ``bones`` (:func:`bone_errors`), ``rest`` (:func:`rest_errors`, with
        ``fit_to_true`` / ``true_to_fit``), ``baselines`` {``template``,
        ``scaled_template``: {``rest``, ``bones``}}, and ``unavailable`` ({flat key:
        "file: why"}) for each number left out.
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
    baselines: dict[str, dict[str, Any]] = {}
    if rest is not None:
        path = gt / "rest.ply"
        try:
            true = read_ply(path)
        except InputError as exc:
            _unavailable(out, "rest-pose surface", path, str(exc).split(": ", 1)[-1])
        else:
            tm = (true.vertices, true.faces)
            r = rest_errors(rest, frame, tm)
            out["rest"] = {"aligned": f"rigid symmetric ICP, {WRIST_MARGIN_MM:g} mm beyond the wrist joint and on",
                           "fit_to_true": r["model_to_true"], "true_to_fit": r["true_to_model"],
                           **{k: r[k] for k in ("mean_mm", "size_mm", "transform") if k in r}}
            if template is not None:
                plain, scaled = _baseline_rest_errors(template, tm)
                baselines["template"] = {"rest": plain}
                baselines["scaled_template"] = {"scale": scaled["scale"], "rest": scaled}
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
            out["bones"] = bone_errors(fit_len, true_len, names)
            if template is not None and template.lengths_mm is not None:
                baselines.setdefault("template", {})["bones"] = bone_errors(template.lengths_mm, true_len, names)
                if "scaled_template" in baselines:
                    baselines["scaled_template"]["bones"] = bone_errors(
                        baselines["scaled_template"]["scale"] * np.asarray(template.lengths_mm), true_len, names)
                prop = proportions_recovered(fit_len, true_len, template.lengths_mm)
                if prop is not None:
                    out["bones"]["proportions"] = prop
    if baselines:
        out["baselines"] = baselines
    # Flat summary first (for one-line reports and study tables), then the details.
    flat: dict[str, Any] = {k: None for k in _PART_KEYS["posed surface"]}
    if "surface" in out:
        su = out["surface"]
        flat["surface_mean_mm"] = su["symmetric_mean_mm"]
        flat["fit_to_true_mean_mm"] = su["fit_to_true"]["mean_mm"]
        flat["fit_to_true_p95_mm"] = su["fit_to_true"]["p95_mm"]
        flat["true_to_fit_mean_mm"] = su["true_to_fit"]["mean_mm"]
        flat["true_to_fit_p95_mm"] = su["true_to_fit"]["p95_mm"]
    if joints is not None:
        b = out.get("bones")
        flat["bone_length_mae_mm"] = b["mean_abs_mm"] if b else None
        flat["bone_length_signed_mm"] = b["mean_signed_mm"] if b else None
        flat["proportions_recovered"] = b["proportions"]["share"] if b and "proportions" in b else None
        if template is not None:
            for name in ("template", "scaled_template"):
                bb = baselines.get(name, {}).get("bones")
                flat[f"{name}_bone_length_mae_mm"] = bb["mean_abs_mm"] if bb else None
    if rest is not None:
        r = out.get("rest")
        flat["rest_mean_mm"] = r["mean_mm"] if r else None
        flat["rest_p95_mm"] = max(r["fit_to_true"]["p95_mm"], r["true_to_fit"]["p95_mm"]) if r else None
        if template is not None:
            for name in ("template", "scaled_template"):
                br = baselines.get(name, {}).get("rest")
                flat[f"{name}_rest_mean_mm"] = br["mean_mm"] if br else None
                flat[f"beats_{name}"] = bool(r["mean_mm"] < br["mean_mm"]) if (r and br) else None
            flat["scaled_template_scale"] = baselines["scaled_template"]["scale"] if "scaled_template" in baselines else None
    return {**flat, **out}
