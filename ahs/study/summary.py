"""A study's summary, from its task outputs only: ``outputs/<name>/summary.json``.

One function per study kind (:data:`SUMMARIES`), each reading the fits'
``result.json`` and posteriors' ``summary.json`` that the runner's tasks wrote:

* ``comparison``: one row per fit (sequence, conditions, simulator, sensor, variant,
  method, E_d2m, E_m2d, errors against ground truth, time) and, per variant x method x
  simulator (x sensor x noise x frame count), the mean of each measure with its 95 %
  Student-t interval over subjects; for a ``split_half`` study also, per sequence, how
  far the personalised models of its even and odd frames are apart
  (:func:`split_half_rows`).
* ``calibration``: coverage of the true digit and metacarpal lengths by the shape
  posterior's central intervals (MCMC and Laplace), and a calibration curve; and
  (:func:`calibration_evaluation`) per bone and per derived length, for the posterior's
  own, the calibrated and the conformal intervals: coverage at 50 % and 90 % with
  binomial 95 % intervals, sharpness, interval score, calibration curve and PIT, overall
  and per simulator, frame count, sensor and hand.
* ``convergence``: energy against LM iteration and time, per correspondence solver.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from ahs.version import __version__
from ahs.io.atomic import write_json
from ahs.io.outputs import claim
from ahs.study.config import ExperimentConfig, fit_name, fit_settings

#: The measures of a fit the comparison tables show: key -> (label, unit, where in result.json).
MEASURES: dict[str, tuple[str, str, tuple[str, ...]]] = {
    "E_d2m_mm": ("E_d2m (data to model)", "mm", ("metrics", "E_d2m_mm")),
    "E_m2d_px": ("E_m2d (model to data)", "px", ("metrics", "E_m2d_px")),
    "model_outside_share": ("model pixels outside the observed hand (median over frames)", "share",
                            ("metrics", "model_outside_share")),
    "true_outside_share": ("the true hand's pixels outside the observed hand (the floor)", "share",
                           ("metrics", "gt", "true_outside_share")),
    "surface_mean_mm": ("surface error, mean of both directions", "mm", ("metrics", "gt", "surface_mean_mm")),
    "fit_to_true_p95_mm": ("surface error, fit to true, 95th pct.", "mm", ("metrics", "gt", "fit_to_true_p95_mm")),
    "rest_mean_mm": ("rest model error (rigidly aligned)", "mm", ("metrics", "gt", "rest_mean_mm")),
    "scaled_template_rest_mean_mm": ("best-scaled template's rest error (baseline)", "mm",
                                     ("metrics", "gt", "scaled_template_rest_mean_mm")),
    "template_rest_mean_mm": ("template's rest error (baseline)", "mm", ("metrics", "gt", "template_rest_mean_mm")),
    "bone_length_mae_mm": ("bone-length error, mean absolute", "mm", ("metrics", "gt", "bone_length_mae_mm")),
    "bone_length_signed_mm": ("bone-length error, mean signed", "mm", ("metrics", "gt", "bone_length_signed_mm")),
    "scaled_template_bone_length_mae_mm": ("best-scaled template's bone-length error (baseline)", "mm",
                                           ("metrics", "gt", "scaled_template_bone_length_mae_mm")),
    "proportions_recovered": ("share of the hand's bone proportions recovered (1 all; 0 the best-scaled template)",
                              "share", ("metrics", "gt", "proportions_recovered")),
    "fit_s": ("fit time", "s", ("timings", "fit_s")),
}


def _write_summary(root: Path, summary: dict[str, Any]) -> None:
    write_json(root / "summary.json", summary)
    claim(root, "study", root / "summary.json")


def mean_ci(values: Iterable[float | None], level: float = 0.95) -> dict[str, Any]:
    """Mean of ``values`` (None and NaN left out) with its Student-t interval.

    Returns:
        {"mean", "lo", "hi", "n"}; with one value lo = hi = mean; with none all None.
    """
    from scipy.stats import t

    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level!r}")
    x = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=np.float64)
    n = int(len(x))
    if n == 0:
        return {"mean": None, "lo": None, "hi": None, "n": 0}
    m = float(x.mean())
    if n == 1:
        return {"mean": m, "lo": m, "hi": m, "n": 1}
    h = float(t.ppf(0.5 + level / 2, n - 1) * x.std(ddof=1) / math.sqrt(n))
    return {"mean": m, "lo": m - h, "hi": m + h, "n": n}


def _get(doc: dict[str, Any], path: tuple[str, ...]) -> float | None:
    for k in path:
        if not isinstance(doc, dict) or k not in doc:
            return None
        doc = doc[k]
    return float(doc) if isinstance(doc, (int, float)) and not isinstance(doc, bool) else None


def finished_fits(cfg: ExperimentConfig, root: Path, seqs: list[Any],
                  methods: Iterable[str] | None = None, halves: bool = False) -> Iterator[tuple]:
    """(sequence, variant, method, fit name, result.json) of every finished fit, in task
    order; with ``halves``, (sequence, variant, half, method, fit name, result.json)
    (``half`` is None outside ``split_half`` studies)."""

    for seq in seqs:
        for variant in sorted(cfg.variants) or [None]:
            for half in cfg.halves:
                for m in cfg.methods if methods is None else methods:
                    name = fit_name(cfg, seq.sid, variant, m, half)
                    rj = root / "fits" / name / "result.json"
                    if rj.is_file():
                        doc = json.loads(rj.read_text())
                        yield (seq, variant, half, m, name, doc) if halves else (seq, variant, m, name, doc)


def fit_rows(cfg: ExperimentConfig, root: Path, seqs: list[Any]) -> list[dict[str, Any]]:
    """One row per finished fit of the study, with its sequence's conditions (``frames``:
    the frames fitted, which for a half of a ``split_half`` study is that half's)."""
    rows = []
    for seq, variant, half, m, name, doc in finished_fits(cfg, root, seqs, halves=True):
        n_fitted = len(doc.get("stems", []))
        row: dict[str, Any] = {
            "fit": name, "sequence": seq.sid, "subject": seq.subject, "hand": seq.hand or doc.get("handedness"),
            "noise": seq.noise, "frames": seq.frames if seq.frames is not None and half is None else n_fitted,
            "simulator": seq.simulator, "sensor": seq.sensor, "half": half,
            "variant": variant or "default", "method": m,
            "iterations": sum(1 for h in doc.get("history", []) if "energy" in h),
        }
        row.update({k: _get(doc, where) for k, (_, _, where) in MEASURES.items()})
        # A personalisation worse than not personalising is a defect: every summary flags it.
        beats = ((doc.get("metrics") or {}).get("gt") or {}).get("beats_scaled_template")
        row["beats_scaled_template"] = beats if isinstance(beats, bool) else None
        digits = ((((doc.get("metrics") or {}).get("gt") or {}).get("bones")) or {}).get("digits_mm")
        row["digit_signed_mm"] = dict(digits) if isinstance(digits, dict) else None
        post = root / "fits" / name / "posterior" / "summary.json"
        if post.is_file():
            pd = json.loads(post.read_text())
            sds = [q["mcmc"]["sd"] for q in pd.get("quantities", {}).values()]
            row["posterior_sd_mm"] = float(np.median(sds)) if sds else None
            row["posterior_tau_max"] = pd.get("tau_max")
        rows.append(row)
    return rows


def _groups(rows: list[dict[str, Any]], by: tuple[str, ...]) -> list[dict[str, Any]]:
    """Rows grouped by the fields ``by``, in the order the rows (the study's tasks) have
    them (so noise levels and methods keep the config's order), frame counts ascending."""
    keys: dict[tuple, list[dict[str, Any]]] = {}
    first: dict[str, dict[Any, int]] = {b: {} for b in by}
    for r in rows:
        keys.setdefault(tuple(r[b] for b in by), []).append(r)
        for b in by:
            first[b].setdefault(r[b], len(first[b]))

    def order(k: tuple) -> tuple:
        return tuple((v if isinstance(v, int) and b == "frames" else first[b][v]) for b, v in zip(by, k))

    out = []
    for k in sorted(keys, key=order):
        rs = keys[k]
        g = dict(zip(by, k))
        g["n"] = len(rs)
        g["measures"] = {m: mean_ci(r[m] for r in rs) for m in MEASURES}
        g["worse_than_scaled_template"] = sum(1 for r in rs if r.get("beats_scaled_template") is False)
        digs = [r["digit_signed_mm"] for r in rs if r.get("digit_signed_mm")]
        # Signed digit-length error (fitted - true, a digit's bones summed; "palm": the
        # metacarpals' mean), mean over the group's fits: the personalisation issue's
        # per-digit bias target.
        g["digit_signed_mm"] = ({d: mean_ci(x.get(d) for x in digs) for d in digs[0]} if digs else None)
        out.append(g)
    return out


def summarise_comparison(cfg: ExperimentConfig, root: Path, seqs: list[Any]) -> dict[str, Any]:
    """Accuracy and time per variant x method x simulator, overall and per condition
    (sensor, noise, frame count); for a ``split_half`` study, the agreement of the
    halves (``split_half``: one row per sequence x variant x method, and
    ``split_half_groups``: their means per variant x method x simulator)."""
    rows = fit_rows(cfg, root, seqs)
    simulators = [v for v in cfg.simulate.simulators if any(r["simulator"] == v for r in rows)]
    summary = {
        "experiment": cfg.name, "kind": cfg.kind, "version": __version__, "runs": rows,
        "split": None if cfg.real else cfg.simulate.split,
        "measures": {k: {"label": lab, "unit": u} for k, (lab, u, _) in MEASURES.items()},
        "by_method": _groups(rows, ("variant", "method", "simulator")),
        "by_condition": _groups(rows, ("variant", "method", "simulator", "sensor", "noise", "frames")),
        "conditions": {"noise": sorted({r["noise"] for r in rows if r["noise"]}),
                       "frames": sorted({r["frames"] for r in rows if r["frames"]}),
                       "sensor": sorted({r["sensor"] for r in rows if r["sensor"]}),
                       "simulator": simulators},
        "variants": {v: fit_settings(cfg, v) for v in sorted(cfg.variants)},
    }
    if cfg.split_half:
        halves = split_half_rows(cfg, root, seqs)
        summary["split_half"] = halves
        summary["split_half_measures"] = {k: {"label": lab, "unit": u} for k, (lab, u) in SPLIT_HALF_MEASURES.items()}
        summary["split_half_groups"] = _split_half_groups(halves)
    _write_summary(root, summary)
    return summary


#: What :func:`split_half_rows` reports per pair of halves: key -> (label, unit).
SPLIT_HALF_MEASURES: dict[str, tuple[str, str]] = {
    "rest_distance_mm": ("rest models apart (symmetric mean, rigidly aligned)", "mm"),
    "bone_diff_mean_mm": ("bone lengths apart, mean absolute", "mm"),
    "bone_diff_max_mm": ("bone lengths apart, largest", "mm"),
    "E_d2m_even_mm": ("E_d2m of the even frames' fit", "mm"),
    "E_d2m_odd_mm": ("E_d2m of the odd frames' fit", "mm"),
}


def half_agreement(even: str | Path, odd: str | Path) -> dict[str, Any]:
    """How far apart two fits of the same hand are (the halves of a split-half study).

    The rest models (``rest.ply``, :func:`ahs.fit.result.read_fit`) are compared by
    :func:`ahs.fit.metrics.rest_errors` with the even half's model as "model" and the
    odd half's as "truth": rigid ICP alignment, then the mean distance from each
    surface's vertices to the other surface, both directions and their mean, over the
    hand beyond the even model's wrist cut (its rest wrist joint and middle MCP, as the
    rest-model error against ground truth is measured).  Bone lengths are the fits'
    ``parameters.shape.bone_lengths_mm``; the difference is odd minus even, per bone.

    Returns:
        {"rest_distance_mm", "rest": {"even_to_odd", "odd_to_even": {mean_mm, p95_mm}},
        "bone_diff_mean_mm", "bone_diff_max_mm", "bone_diff_max_bone",
        "bone_diff_mm": {bone: odd - even}, "E_d2m_even_mm", "E_d2m_odd_mm",
        "frames": {"even": [stems], "odd": [stems]}, "handedness"}.
    Raises:
        InputError: a fit folder that cannot be read; fits of different hands.
    """
    from ahs.errors import InputError
    from ahs.fit.metrics import rest_errors
    from ahs.fit.result import read_fit

    a, b = read_fit(even), read_fit(odd)
    if a.handedness != b.handedness:
        raise InputError(f"the halves are fits of a {a.handedness} and a {b.handedness} hand", odd)
    rest = rest_errors(a.rest, _rest_frame(a), b.rest)
    la = a.raw["parameters"]["shape"]["bone_lengths_mm"]
    lb = b.raw["parameters"]["shape"]["bone_lengths_mm"]
    diff = {n: float(lb[n] - la[n]) for n in la if n in lb}
    absd = {n: abs(v) for n, v in diff.items()}
    worst = max(absd, key=absd.get) if absd else None
    return {
        "rest_distance_mm": rest["mean_mm"],
        "rest": {"even_to_odd": rest["model_to_true"], "odd_to_even": rest["true_to_model"]},
        "bone_diff_mean_mm": float(np.mean(list(absd.values()))) if absd else None,
        "bone_diff_max_mm": absd[worst] if worst else None, "bone_diff_max_bone": worst,
        "bone_diff_mm": diff,
        "E_d2m_even_mm": _get(a.raw, ("metrics", "E_d2m_mm")), "E_d2m_odd_mm": _get(b.raw, ("metrics", "E_d2m_mm")),
        "frames": {"even": list(a.stems), "odd": list(b.stems)}, "handedness": a.handedness,
    }


def _rest_frame(fit: Any) -> Any:
    """The wrist cut of a fit's rest model (:class:`ahs.fit.metrics.HandFrame`): its rest
    joints from the fitted shape (``kappa``) on the template's skeleton."""
    from ahs.fit.metrics import HandFrame
    from ahs.model import kinematics as kin
    from ahs.model.hand import load_hand
    from ahs.model.template import bone_index

    model = load_hand(fit.handedness, fit.config.get("model", {}).get("surface", "loop"))
    heads, _ = kin.joint_positions(model.skeleton, kin.identity_pose(model.n_bones), fit.kappa)
    return HandFrame.of_joints(heads.points, bone_index(model.template, "finger3-1"))


def split_half_rows(cfg: ExperimentConfig, root: Path, seqs: list[Any]) -> list[dict[str, Any]]:
    """Per sequence x variant x method of a ``split_half`` study whose two halves are
    both fitted: the sequence's conditions and :func:`half_agreement` of the even
    and the odd half's fits."""

    rows = []
    for seq in seqs:
        for variant in sorted(cfg.variants) or [None]:
            for m in cfg.methods:
                names = {h: fit_name(cfg, seq.sid, variant, m, h) for h in ("even", "odd")}
                if not all((root / "fits" / n / "result.json").is_file() for n in names.values()):
                    continue
                agree = half_agreement(root / "fits" / names["even"], root / "fits" / names["odd"])
                rows.append({"sequence": seq.sid, "subject": seq.subject, "hand": seq.hand or agree["handedness"],
                             "simulator": seq.simulator, "sensor": seq.sensor, "noise": seq.noise,
                             "variant": variant or "default", "method": m,
                             "fits": names, **agree})
    return rows


def _split_half_groups(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """:func:`split_half_rows` per variant x method x simulator: the mean of each of
    :data:`SPLIT_HALF_MEASURES` with its 95 % Student-t interval over sequences."""
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["variant"], r["method"], r["simulator"]), []).append(r)
    return [{"variant": v, "method": m, "simulator": sim, "n": len(rs),
             "measures": {k: mean_ci(r[k] for r in rs) for k in SPLIT_HALF_MEASURES}}
            for (v, m, sim), rs in groups.items()]


def summarise_convergence(cfg: ExperimentConfig, root: Path, seqs: list[Any]) -> dict[str, Any]:
    """Energy per iteration and per second of each correspondence solver."""
    from ahs.study.figures import convergence_figure

    curves: dict[str, list[dict[str, Any]]] = {}
    rows = []
    for _, _, m, name, res in finished_fits(cfg, root, seqs):
        hist = [h for h in res.get("history", []) if "energy" in h]
        curves.setdefault(m, []).append({"run": name, "history": hist})
        rows.append({"run": name, "method": m, "iterations": len(hist),
                     "final_energy": hist[-1]["energy"] if hist else None,
                     "E_d2m_mm": res["metrics"]["E_d2m_mm"], "E_m2d_px": res["metrics"]["E_m2d_px"],
                     "fit_s": res["timings"].get("fit_s")})
    fig = convergence_figure(curves, root / "convergence.png")
    claim(root, "study", root / "convergence.png")
    summary = {"experiment": cfg.name, "kind": cfg.kind, "version": __version__, "runs": rows,
               "figure": fig.name}
    _write_summary(root, summary)
    return summary


#: The intervals a calibration study scores: the posterior's own (MCMC, Laplace) and,
#: where ``ahs sample`` applied one, the calibrated ones (:mod:`ahs.infer.calibration`).
CALIBRATION_TAGS = ("mcmc", "laplace", "calibrated")


def summarise_calibration(cfg: ExperimentConfig, root: Path, seqs: list[Any]) -> dict[str, Any]:
    """Coverage of the true derived quantities by the posterior's central intervals
    (MCMC, Laplace and, where applied, calibrated), per quantity and pooled, and a
    calibration curve."""
    from scipy.stats import norm

    from ahs.study.figures import calibration_figure, held_out_calibration_figure

    levels = np.round(np.arange(0.1, 1.0, 0.1), 2)
    per: dict[str, dict[str, list[float]]] = {}
    runs = []
    for _, _, _, name, _ in finished_fits(cfg, root, seqs, cfg.sampled_methods):
        sfile = root / "fits" / name / "posterior" / "summary.json"
        if not sfile.is_file():
            continue
        doc = json.loads(sfile.read_text())
        row = {"run": name, "tau_max": doc.get("tau_max"), "long_enough": doc.get("long_enough"),
               "quantities": {}}
        for qname, q in doc["quantities"].items():
            if "truth" not in q:
                continue
            for tag in (t for t in CALIBRATION_TAGS if t in q):
                st = q[tag]
                # Gaussian level of the truth under each summary (mean, sd): z-score.
                per.setdefault(tag, {}).setdefault(qname, []).append(
                    (q["truth"] - st["mean"]) / max(st["sd"], 1e-12))
            row["quantities"][qname] = {"truth": q["truth"], **{t: q[t] for t in CALIBRATION_TAGS if t in q}}
        runs.append(row)
    coverage: dict[str, Any] = {}
    for tag, qs in per.items():
        allz = np.concatenate([np.asarray(v) for v in qs.values()]) if qs else np.zeros(0)
        if not len(allz):
            continue
        coverage[tag] = {
            "n": int(len(allz)),
            "in50": float(np.mean(np.abs(allz) <= norm.ppf(0.75))),
            "in90": float(np.mean(np.abs(allz) <= norm.ppf(0.95))),
            "curve": {"levels": levels.tolist(),
                      "coverage": [float(np.mean(np.abs(allz) <= norm.ppf(0.5 + lv / 2))) for lv in levels]},
            "per_quantity_in90": {k: float(np.mean(np.abs(np.asarray(v)) <= norm.ppf(0.95))) for k, v in qs.items()},
            "median_abs_z": float(np.median(np.abs(allz))),
            # How much wider (sd factor) the posterior would have to be for 90 % coverage;
            # a tempered likelihood with T = 1 / factor^2 would give about that.
            "sd_factor_for_90": float(np.quantile(np.abs(allz), 0.9) / norm.ppf(0.95)),
            "mean_z": float(np.mean(allz)),
        }
    # Interval coverage as the samplers reported it (empirical quantiles, not Gaussian).
    emp = {}
    for tag in CALIBRATION_TAGS:
        flags50 = [r["quantities"][k][tag]["in50"] for r in runs for k in r["quantities"] if tag in r["quantities"][k]]
        flags90 = [r["quantities"][k][tag]["in90"] for r in runs for k in r["quantities"] if tag in r["quantities"][k]]
        if tag == "calibrated" and not flags90:
            continue
        emp[tag] = {"in50": float(np.mean(flags50)) if flags50 else None,
                    "in90": float(np.mean(flags90)) if flags90 else None}
    # Where the truth lies: the fitted lengths' error against the posterior's width.
    err = [q["mcmc"]["mean"] - q["truth"] for r in runs for q in r["quantities"].values()]
    sd = [q["mcmc"]["sd"] for r in runs for q in r["quantities"].values()]
    bias = {"mean_error_mm": mean_ci(err), "mean_abs_error_mm": float(np.mean(np.abs(err))) if err else None,
            "error_sd_mm": float(np.std(err, ddof=1)) if len(err) > 1 else None,
            "median_posterior_sd_mm": float(np.median(sd)) if sd else None}
    fig = calibration_figure(coverage, root / "calibration.png")
    claim(root, "study", root / "calibration.png")
    fits = fit_rows(cfg, root, seqs)
    evaluation = calibration_evaluation(cfg, root, fits)
    for method, ev in (evaluation or {}).items():
        png = root / f"held_out_calibration_{method}.png"
        held_out_calibration_figure(ev["all"], png, title=f"--method {method} fits")
        claim(root, "study", png)
    summary = {"experiment": cfg.name, "kind": cfg.kind, "version": __version__, "subjects": len(runs),
               "coverage_gaussian": coverage, "coverage_quantile": emp, "bias": bias, "runs": runs,
               "fits": fits, "figure": fig.name, "evaluation": evaluation}
    _write_summary(root, summary)
    return summary


#: The conditions (:func:`fit_rows` keys) a calibration study's coverage is broken down by,
#: where the study has more than one level of them.
CALIBRATION_FACTORS = ("simulator", "frames", "sensor", "hand")


def calibration_evaluation(cfg: ExperimentConfig, root: Path, fits: list[dict[str, Any]]) -> dict[str, Any] | None:
    """Per fit method, the coverage, sharpness and interval score of every bone and
    derived length of the study's sampled fits (:func:`ahs.infer.calibration.evaluate`):
    overall, per :data:`CALIBRATION_FACTORS` level, and per bone (sides merged).

    The calibrated and conformal intervals are those of the calibration ``ahs sample``
    applied under the study's ``[sample]`` settings (``calibration``, by default the one
    shipped for the fit's method), so the study scores exactly what its users got.

    Returns:
        {method: {"calibration": where it came from (or why there is none), "all",
        "by": {factor: {level: ...}}, "per_bone": {bone: ...}}}, or None when no sampled
        fit has the truth.
    """
    from ahs.config import from_dict
    from ahs.errors import InputError
    from ahs.infer import calibration as C
    from ahs.infer.posterior import PosteriorConfig, resolve_calibration

    setting = from_dict(PosteriorConfig, cfg.sample).calibration
    out: dict[str, Any] = {}
    for method in cfg.sampled_methods:
        rows = {r["fit"]: r for r in fits if r["method"] == method}
        dirs = [root / "fits" / n for n in rows if (root / "fits" / n / "posterior" / "summary.json").is_file()]
        if not dirs:
            continue
        try:
            cases = C.collect_cases(dirs)
        except InputError:  # sampled, but without ground truth
            continue
        got = resolve_calibration(setting, method)
        cal, where = got if isinstance(got, tuple) else (None, got)
        res: dict[str, Any] = {"calibration": where, "all": C.evaluate(cases, cal), "by": {}, "per_bone": {}}
        for factor in CALIBRATION_FACTORS:
            values = np.array([str(rows[f][factor]) for f in cases.fit])
            levels = sorted(set(values), key=lambda v: (len(v), v))
            if len(levels) > 1:
                res["by"][factor] = {lv: C.evaluate(cases.select(values == lv), cal) for lv in levels}
        bones = cases.select(cases.kind == "bone")
        names = np.array([C.bone_group(g, "bone") for g in bones.group])
        for name in dict.fromkeys(names):
            sel = bones.select(names == name)
            ev = {k: v for k, v in C.evaluate(sel, cal)["bones"].items() if isinstance(v, dict)}
            err = sel.post["mcmc"]["mean"] - sel.truth
            res["per_bone"][name] = {"n": int(len(sel)), "mean_error_mm": float(np.mean(err)),
                                     "mean_abs_error_mm": float(np.mean(np.abs(err))),
                                     **{f"{m}_in90": r["0.9"]["coverage"]["rate"] for m, r in ev.items()},
                                     **{f"{m}_half_width90_mm": r["0.9"]["median_half_width"] for m, r in ev.items()}}
        out[method] = res
    return out or None


SUMMARIES: dict[str, Callable[[ExperimentConfig, Path, list[Any]], dict[str, Any]]] = {
    "comparison": summarise_comparison,
    "calibration": summarise_calibration,
    "convergence": summarise_convergence,
}
