"""``ahs report``: a self-contained HTML report from study and fit outputs only.

Inputs are study output folders (``outputs/<name>/`` with ``config.json`` and
``summary.json``, written by ``ahs run``) or single fit folders (``result.json``,
written by ``ahs fit``).  Nothing is recomputed but pictures: the observed depth is
read from the fitted sequence, the model's depth is the fit's posed surface
(``frames/<stem>.ply``) ray-cast with the project's renderer, and the meshes are
rendered with Mitsuba.  The report is one HTML file with every image embedded, so it
can be mailed, committed and opened anywhere.

Sections per study kind: ``comparison`` (summary table with 95 % intervals over
subjects, per simulator where the study has both, accuracy by condition, the
split-half agreement of ``split_half`` studies, timings, per-fit table, an example
sequence with depth residuals, meshes and convergence, posteriors where sampled), ``calibration``
(coverage, calibration curve, bias against posterior width, per-subject table, an
example), ``convergence`` (energy curves); then the configs and versions.
"""

from __future__ import annotations

import functools
import json
import shlex
import subprocess
from pathlib import Path
from typing import Any

import numpy as np

from ahs.errors import InputError
from ahs.report import figures as fg
from ahs.report.html import Report, Section

#: Frames of an example fit shown as depth comparisons.
EXAMPLE_FRAMES = 3
#: Sampled fits whose posterior is shown in full.
EXAMPLE_POSTERIORS = 2
#: Camera of the rest-pose renders: the rest frame has the fingers along +y; looking
#: along +z shows the palm with the fingers up.
REST_VIEW = {"view_dir": (0.0, 0.0, 1.0), "up": (0.0, 1.0, 0.0)}
METHOD_LABELS = {"correspondence": "correspondence (Taylor et al. 2014)", "render": "render-and-compare",
                 "both": "correspondence + render-and-compare", "lifted": "lifted LM", "icp": "ICP alternation"}


# -- inputs --------------------------------------------------------------------------------------
def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"unreadable JSON ({exc})", path) from None


def _classify(path: Path) -> str:
    """"study" or "fit", or a one-line error naming the folder."""
    if not path.exists():
        raise InputError("no such folder", path)
    if not path.is_dir():
        raise InputError("not a folder (expected a study output folder or a fit folder)", path)
    if (path / "summary.json").is_file() and (path / "config.json").is_file():
        return "study"
    if (path / "result.json").is_file():
        return "fit"
    raise InputError("neither a study output folder (config.json, summary.json) nor a fit folder "
                     "(result.json); run 'ahs run' or 'ahs fit' first", path)


def _fmt(v: Any, digits: int = 2) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def _ci(m: dict[str, Any], digits: int = 2) -> str:
    """"mean [lo, hi]" of a :func:`ahs.study.summary.mean_ci` record."""
    if not m or m.get("mean") is None:
        return "–"
    if m.get("n", 0) < 2:
        return f"{m['mean']:.{digits}f}"
    return f"{m['mean']:.{digits}f} [{m['lo']:.{digits}f}, {m['hi']:.{digits}f}]"


def _method(m: str) -> str:
    return METHOD_LABELS.get(m, m)


# -- pictures of one fit -----------------------------------------------------------------------
def _sequence_of(fit_dir: Path, doc: dict[str, Any]) -> Path | None:
    """The fitted sequence: as recorded (:func:`ahs.fit.result.sequence_path`), or beside
    the study (``sequences/<name>``)."""
    from ahs.fit.result import sequence_path

    seq = sequence_path(fit_dir, doc.get("sequence"))
    if seq is None:
        return None
    if seq.is_dir():
        return seq
    cand = fit_dir.parent.parent / "sequences" / seq.name
    return cand if cand.is_dir() else None


@functools.lru_cache(maxsize=4)
def _sequence(seq_path: str) -> Any:
    """A sequence, read once for all its fits' figures."""
    from ahs.io.sequence import read_sequence

    return read_sequence(seq_path)


@functools.lru_cache(maxsize=4)
def _segmented(seq_path: str) -> np.ndarray:
    """The hand masks of a sequence, segmented once (fits without ``masks/``)."""
    from ahs.segment import segment_sequence

    return segment_sequence(_sequence(seq_path))


def _observed(fit_dir: Path, seq_path: Path, stems: list[str]) -> tuple[Any, dict[str, np.ndarray]]:
    """The sequence and the hand masks of ``stems``: those the fit saw (its ``masks/``),
    or, for fits written before they were kept, the sequence segmented again."""
    from ahs.fit.result import read_masks

    key = str(seq_path.resolve())
    seq = _sequence(key)
    masks = read_masks(fit_dir, stems)
    if masks is None:
        seg = _segmented(key)
        masks = {s: seg[seq.stems.index(s)] for s in stems}
    return seq, masks


def depth_comparisons(sec: Section, fit_dir: Path, doc: dict[str, Any], n: int = EXAMPLE_FRAMES) -> None:
    """Observed against rendered depth, and the residual map, for ``n`` frames."""
    from ahs.io.ply import read_ply
    from ahs.imaging.render import DepthRenderer

    seq_path = _sequence_of(fit_dir, doc)
    if seq_path is None:
        sec.paragraph(f"The fitted sequence {doc.get('sequence')} is not there; no depth comparison.")
        return
    stems = list(doc.get("stems", []))
    pick = sorted({stems[int(round(k))] for k in np.linspace(0, len(stems) - 1, min(n, len(stems)))},
                  key=stems.index) if stems else []
    seq, masks = _observed(fit_dir, seq_path, pick)
    rows = []
    for stem in pick:
        i = seq.stems.index(stem)
        obs = seq.depth(i) * 1000.0 * masks[stem]
        mesh = read_ply(fit_dir / "frames" / f"{stem}.ply")
        r = DepthRenderer(seq.intrinsics)
        r.add_mesh("hand", mesh.vertices, mesh.faces)
        ren = r.render().depth * 1000.0
        st = fg.residual_stats(obs, ren)
        png = fg.depth_comparison_figure(obs, ren, residual_limit_mm=8.0,
                                         title=fit_dir.name, stem=f"frame {stem}")
        sec.figure(png, caption=(
            f"Frame {stem} of {seq_path.name}: the segmented observed depth (left), the fitted model's "
            f"depth ray-cast at the sensor's intrinsics (middle) and rendered minus observed depth where "
            f"both exist (right; blue: model in front, red: model behind, clipped at ±8 mm). "
            f"Median |residual| {st['median_abs_mm']:.2f} mm over {st['n_overlap']} pixels; "
            f"{100 * st['frac_rendered_only']:.1f} % of the model's pixels fall outside the observed hand, "
            f"{100 * st['frac_observed_only']:.1f} % of the observed hand is not covered by the model."),
            alt=f"depth comparison, frame {stem}")
        rows.append([stem, st["n_overlap"], st["median_abs_mm"], 100 * st["frac_rendered_only"],
                     100 * st["frac_observed_only"]])
    if rows:
        sec.table(["frame", "pixels in both", "median |residual| (mm)", "model-only pixels (%)",
                   "data-only pixels (%)"], rows,
                  caption=f"Depth residuals of {fit_dir.name} on the frames shown above.")


def mesh_renders(sec: Section, fits: dict[str, Path], truth: Path | None) -> None:
    """Mitsuba renders of the fitted rest surfaces (and of the true one)."""
    from ahs.io.ply import read_ply
    from ahs.report.mesh_render import render_mesh_png

    items = [(label, d / "rest.ply") for label, d in fits.items()]
    if truth is not None and truth.is_file():
        items.append(("ground truth", truth))
    for label, ply in items:
        if not ply.is_file():
            continue
        m = read_ply(ply)
        sec.figure(render_mesh_png(m.vertices, m.faces, width=420, height=320, **REST_VIEW),
                   caption=(f"The {label} rest-pose surface ({len(m.faces)} triangles of the limit surface), "
                            "rendered with Mitsuba 3 (diffuse, two lights); the same camera framing for "
                            "every mesh of this section, the hand seen from the palm side of the rest frame."),
                   alt=f"render of the {label} surface")


def convergence(sec: Section, fits: dict[str, Path]) -> None:
    """Energy against LM iteration, one curve per fit and stage (energies of different
    stages are in different units, so each stage is its own figure)."""
    by_stage: dict[str, dict[str, list[float]]] = {}
    for label, d in fits.items():
        doc = _read_json(d / "result.json")
        for h in doc.get("history", []):
            if "energy" not in h or h.get("energy") is None:
                continue
            stage = "render-and-compare" if h.get("stage") == "render" else "correspondence"
            by_stage.setdefault(stage, {}).setdefault(label, []).append(float(h["energy"]))
    for stage, hist in by_stage.items():
        # A fit that continued another (``both`` from the study's correspondence fit)
        # carries that fit's history: show each curve once.
        unique: dict[str, list[float]] = {}
        for k, v in hist.items():
            if v not in unique.values():
                unique[k] = v
        hist = unique
        unit = ("supplement weights, cm units" if stage == "correspondence"
                else "render energy, weights of render_energy.py")
        sec.figure(fg.convergence_figure(hist, xlabel="LM iteration", ylabel=f"energy ({unit})",
                                         first_iteration=1),
                   caption=(f"Convergence of the {stage} stage: total energy after each LM iteration "
                            f"(log scale; the stages' energies are not comparable with each other)."),
                   alt=f"{stage} convergence")


def posterior_section(sec: Section, fit_dir: Path) -> None:
    """The shape posterior of a fit: table, corner plot, surface sd."""
    from ahs.io.ply import read_ply
    from ahs.report.mesh_render import render_mesh_png

    pdir = fit_dir / "posterior"
    doc = _read_json(pdir / "summary.json")
    rows = []
    calibrated = (doc.get("calibration") or {}).get("method") == "discrepancy"
    for name, q in doc.get("quantities", {}).items():
        mc, la = q["mcmc"], q["laplace"]
        iv = q["calibrated"] if calibrated and "calibrated" in q else mc
        rows.append([name, mc["mean"], mc["sd"], iv.get("q05"), iv.get("q95"), la["sd"],
                     q.get("truth"), None if "truth" not in q else ("yes" if iv.get("in90") else "no")])
    sec.paragraph(
        f"emcee: {doc.get('walkers')} walkers × {doc.get('iterations')} steps; integrated autocorrelation "
        f"time τ_max {_fmt(doc.get('tau_max'), 1)} steps ({'long enough' if doc.get('long_enough') else 'shorter than 50 τ'}); "
        f"mean acceptance {_fmt(doc.get('acceptance_mean'), 2)}; likelihood {doc.get('likelihood', {}).get('kind', '?')}.")
    if calibrated:
        cal = doc["calibration"]
        sec.paragraph(
            "The 5 % and 95 % columns are the calibrated interval (ahs.infer.calibration, "
            f"{cal.get('file', '')}): the posterior widened by the bias and the discrepancy learnt on simulated "
            "training subjects, because the posterior alone knows the sensor noise and not the fit's own errors.")
    elif doc.get("calibration"):
        sec.paragraph(f"Not calibrated: {doc['calibration'].get('why', '')}. The intervals are the posterior's own, "
                      "which know only the sensor noise at the fitted poses: expect them to be too narrow.")
    sec.table(["quantity", "mean (mm)", "sd (mm)", "5 % (mm)", "95 % (mm)", "Laplace sd (mm)", "truth (mm)",
               "truth in 90 %"], rows,
              caption=f"Posterior of the derived lengths of {fit_dir.name} (MCMC mean and sd; the 90 % interval "
                      f"{'calibrated' if calibrated else 'of the MCMC draws'}; Laplace sd beside it; the truth "
                      "where the sequence is simulated).")
    if (pdir / "corner.png").is_file():
        sec.figure(pdir / "corner.png", caption=(
            f"Corner plot of the shape posterior of {fit_dir.name}: the derived lengths in mm (five digits, "
            "mean metacarpal); marginal histograms on the diagonal (MCMC blue, Laplace red, the truth black "
            "where simulated), pairwise samples below."), alt="corner plot")
    if (pdir / "surface_sd.ply").is_file():
        m = read_ply(pdir / "surface_sd.ply")
        sd = m.scalars.get("quality", m.scalars.get("sd_mm"))  # "sd_mm" in files of earlier versions
        if sd is not None:
            colours, lo, hi = fg.sequential_colours(np.asarray(sd))
            sec.figure(render_mesh_png(m.vertices, m.faces, width=420, height=320, colors=colours, **REST_VIEW),
                       caption=(f"Posterior sd of the rest surface of {fit_dir.name} per vertex, from "
                                f"{lo:.2f} mm (dark) to {hi:.2f} mm (bright), viridis colour map; "
                                f"mean {float(np.mean(sd)):.2f} mm."), alt="surface sd")
            hand_view(sec, fit_dir, (m.vertices, m.faces), np.asarray(sd))


def fit_section(parent: Report | Section, fit_dir: Path, title: str | None = None,
                truth: Path | None = None) -> None:
    """Everything about one fit folder."""
    doc = _read_json(fit_dir / "result.json")
    sec = parent.section(title or f"Fit {fit_dir.name}")
    m = doc.get("metrics", {})
    gt = m.get("gt") or {}
    rows = [["E_d2m (mm)", m.get("E_d2m_mm")], ["E_m2d (px)", m.get("E_m2d_px")]]
    for k, lab in (("surface_mean_mm", "posed surface error, both directions (mm)"),
                   ("fit_to_true_p95_mm", "posed surface error fit to true, 95th pct. (mm)"),
                   ("rest_mean_mm", "rest model error, both directions (mm)"),
                   ("template_rest_mean_mm", "baseline: template's rest error (mm)"),
                   ("scaled_template_rest_mean_mm", "baseline: best-scaled template's rest error (mm)"),
                   ("bone_length_mae_mm", "bone-length error, mean abs. (mm)"),
                   ("bone_length_signed_mm", "bone-length error, mean signed (mm)"),
                   ("scaled_template_bone_length_mae_mm", "baseline: best-scaled template's bone-length error (mm)"),
                   ("proportions_recovered", "share of the hand's bone proportions recovered (1 all, 0 none)")):
        if gt.get(k) is not None:
            rows.append([lab, gt[k]])
    rows.append(["fit time (s)", doc.get("timings", {}).get("fit_s")])
    sec.table(["measure", "value"], rows,
              caption=f"{_method(doc.get('method', ''))} fit of {len(doc.get('stems', []))} frames.")
    if gt.get("beats_scaled_template") is False:
        sec.paragraph(f"Warning: this personalised model is further from the true hand ({gt['rest_mean_mm']:.2f} mm) "
                      f"than the template with the best single scale ({gt['scaled_template_rest_mean_mm']:.2f} mm): "
                      "the personalisation made the model worse than not personalising.")
    depth_comparisons(sec, fit_dir, doc)
    seq = _sequence_of(fit_dir, doc)
    mesh_renders(sec, {_method(doc.get("method", "")): fit_dir},
                 truth if truth is not None else (seq / "gt" / "rest.ply" if seq else None))
    sampled = (fit_dir / "posterior" / "summary.json").is_file()
    if not sampled:  # with a posterior, its section shows the view coloured by the sd
        hand_view(sec, fit_dir)
    convergence(sec, {fit_dir.name: fit_dir})
    if sampled:
        posterior_section(sec.section(f"Shape posterior of {fit_dir.name}"), fit_dir)


def hand_view(sec: Section, fit_dir: Path, mesh: tuple[np.ndarray, np.ndarray] | None = None,
              sd: np.ndarray | None = None) -> None:
    """The personalised rest surface in an interactive 3D view: ``mesh`` (the posterior
    mean surface of ``posterior/surface_sd.ply``, as :func:`posterior_section` read it)
    coloured by its posterior ``sd`` (mm, per vertex), or without them ``rest.ply`` plain."""
    from ahs.io.ply import read_ply
    from ahs.report.viewer import colour_bar_css, mesh_view_data, sd_colours

    try:
        if mesh is not None and sd is not None:
            colours, top = sd_colours(sd)
            sec.mesh_view(mesh_view_data(*mesh, colours),
                          caption=f"The personalised rest surface of {fit_dir.name} (the posterior mean), coloured "
                                  f"by the posterior standard deviation of each surface point (mm, viridis, "
                                  f"0 to the 99th percentile {top:.2f} mm): where the data leave the shape "
                                  "least certain.",
                          alt="interactive 3D view of the personalised hand coloured by its posterior sd",
                          legend=(colour_bar_css("viridis"), "0 mm", f"{top:.2f} mm"))
        elif (fit_dir / "rest.ply").is_file():
            ply = read_ply(fit_dir / "rest.ply")
            sec.mesh_view(mesh_view_data(ply.vertices, ply.faces),
                          caption=f"The personalised rest surface of {fit_dir.name} (rest.ply); sample the fit "
                                  "(ahs sample) to see its posterior sd on it.",
                          alt="interactive 3D view of the personalised hand")
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read the fitted surface ({exc})", fit_dir) from None


# -- study kinds ---------------------------------------------------------------------------------
def _measure_header(summary: dict[str, Any], keys: list[str]) -> list[str]:
    ms = summary.get("measures", {})
    return [f"{ms.get(k, {}).get('label', k)} ({ms.get(k, {}).get('unit', '')})" for k in keys]


def comparison_sections(sec: Section, root: Path, summary: dict[str, Any]) -> None:
    rows_all = summary.get("runs", [])
    simulated = any(r.get("subject") is not None for r in rows_all)
    keys = [k for k in summary.get("measures", {}) if any(r.get(k) is not None for r in rows_all)]
    multi_variant = len({r["variant"] for r in rows_all}) > 1
    # Older summaries have no simulator or sensor columns: one of each.
    multi_sim = len({r.get("simulator") for r in rows_all}) > 1
    multi_sensor = len({r.get("sensor") for r in rows_all}) > 1
    s = sec.section("Summary")
    if summary.get("split") == "train":
        s.paragraph("These are the study's training subjects (simulate.train_subject_seeds), kept for tuning: "
                    "they are not the held-out subjects the study reports.")
    s.paragraph(("Mean over the study's sequences and, in brackets, the 95 % Student-t interval of the mean "
                 "over subjects" if simulated else "Mean over the sequences") +
                ". E_d2m and E_m2d are the metrics of Tkach et al. 2016/2017 (CONTRACT.md); the surface and "
                "bone-length errors compare with the simulator's ground truth." +
                (" The template simulator renders the fitter's own template (its fits can be exact by "
                 "construction); the reference simulator an independent MakeHuman hand the fitter does not "
                 "share, so its numbers are the ones to expect on real hands." if multi_sim else ""))
    table = []
    for g in summary.get("by_method", []):
        table.append(([g["variant"]] if multi_variant else []) + [_method(g["method"])] +
                     ([g.get("simulator")] if multi_sim else []) + [g["n"]] +
                     [_ci(g["measures"][k]) for k in keys])
    s.table((["variant"] if multi_variant else []) + ["method"] + (["simulator"] if multi_sim else []) +
            ["fits"] + _measure_header(summary, keys), table,
            caption="Accuracy and time per " + ("variant and " if multi_variant else "") + "method" +
                    (" and simulator" if multi_sim else "") + ".")
    dig = [g for g in summary.get("by_method", []) if g.get("digit_signed_mm")]
    if dig:
        names = list(dig[0]["digit_signed_mm"])
        s.table((["variant"] if multi_variant else []) + ["method"] + (["simulator"] if multi_sim else []) + ["fits"]
                + [f"{d} (mm)" for d in names],
                [([g["variant"]] if multi_variant else []) + [_method(g["method"])]
                 + ([g.get("simulator")] if multi_sim else []) + [g["n"]]
                 + [_ci(g["digit_signed_mm"].get(d) or {}) for d in names] for g in dig],
                caption="Signed digit-length error (fitted minus true: a digit's three bones summed; palm: the "
                        "metacarpals' mean), mean [95 % interval over subjects]. A bias shared by the subjects "
                        "shows as an interval that excludes 0.")
    if "proportions_recovered" in keys:
        s.paragraph("The share of the hand's bone proportions recovered is the slope of each fit's departure from "
                    "the template's proportions on the true hand's (per bone, both against the template's lengths "
                    "at the single scale that comes closest to the true ones): 1 means the fitted skeleton has the "
                    "hand's proportions, 0 the template's, which is what the best-scaled template has; the fit's "
                    "global-scale error drops out. A fit that gives back only part of each departure has signed "
                    "digit errors that follow the subjects' draws (their mean departure times one minus the "
                    "share) besides its own bias: with a few subjects drawn with wide proportions, an interval "
                    "that excludes 0 may be the draws'.")
    worse = [r["fit"] for r in rows_all if r.get("beats_scaled_template") is False]
    judged = [r for r in rows_all if isinstance(r.get("beats_scaled_template"), bool)]
    if judged:
        s.paragraph(f"{len(judged) - len(worse)} of {len(judged)} personalised models are closer to the true hand "
                    "than the template with the best single scale (the do-nothing baseline)"
                    + (f"; worse than it: {', '.join(worse)}." if worse else "."))
    conds = summary.get("conditions", {})
    if len(conds.get("noise", [])) > 1 or len(conds.get("frames", [])) > 1 or multi_sim or multi_sensor:
        c = sec.section("Accuracy by condition")
        for k in [k for k in ("rest_mean_mm", "surface_mean_mm", "bone_length_mae_mm", "E_d2m_mm", "fit_s")
                  if k in keys]:
            groups: dict[str, dict[str, tuple[float, float, float]]] = {}
            for g in summary.get("by_condition", []):
                mk = g["measures"][k]
                if mk["mean"] is None:
                    continue
                series = ((f"{g['variant']}: " if multi_variant else "") + _method(g["method"])
                          + (f" ({g.get('simulator')} simulator)" if multi_sim else ""))
                label = (f"{g.get('sensor')}, " if multi_sensor else "") + f"{g['noise']}, {g['frames']} frames"
                groups.setdefault(series, {})[label] = (mk["mean"], mk["lo"], mk["hi"])
            lab, unit = summary["measures"][k]["label"], summary["measures"][k]["unit"]
            what = ("sensor, " if multi_sensor else "") + "noise and frame count"
            c.figure(fg.accuracy_figure(groups, ylabel=f"{lab} ({unit})", title=f"{lab} by {what}"),
                     caption=(f"{lab} ({unit}) per method" + (" and simulator" if multi_sim else "") +
                              f" for each {what}: mean over subjects with its 95 % Student-t interval "
                              "(error bars)."),
                     alt=f"{k} by condition")
        trows = [([g["variant"]] if multi_variant else []) + [_method(g["method"])] +
                 ([g.get("simulator")] if multi_sim else []) + ([g.get("sensor")] if multi_sensor else []) +
                 [g["noise"], g["frames"], g["n"]] + [_ci(g["measures"][k]) for k in keys]
                 for g in summary.get("by_condition", [])]
        c.table((["variant"] if multi_variant else []) + ["method"] + (["simulator"] if multi_sim else []) +
                (["sensor"] if multi_sensor else []) + ["noise", "frames", "fits"] +
                _measure_header(summary, keys), trows,
                caption="Accuracy and time per method and condition, mean [95 % interval over subjects].")
    if summary.get("split_half") is not None:
        split_half_section(sec.section("Split-half consistency"), summary)
    p = sec.section("Every fit")
    posterior = any("posterior_sd_mm" in r for r in rows_all)
    halves = any(r.get("half") for r in rows_all)
    p.table(["fit", "method"] + (["variant"] if multi_variant else []) + (["simulator"] if multi_sim else []) +
            (["sensor"] if multi_sensor else []) + (["frames fitted"] if halves else []) +
            _measure_header(summary, keys) + (["posterior sd (mm)"] if posterior else []),
            [[r["fit"], r["method"]] + ([r["variant"]] if multi_variant else []) +
             ([r.get("simulator")] if multi_sim else []) + ([r.get("sensor")] if multi_sensor else []) +
             ([f"{r.get('half') or 'all'} ({r['frames']})"] if halves else []) +
             [r.get(k) for k in keys] + ([r.get("posterior_sd_mm")] if posterior else [])
             for r in rows_all],
            caption="Every fit of the study (posterior sd: median over the derived lengths, where sampled).")
    _example(sec, root, rows_all)


def split_half_section(sec: Section, summary: dict[str, Any]) -> None:
    """The split-half table: per sequence and method, how far the personalised models
    fitted to its even and its odd frames are apart (a repeatability measure that
    needs no ground truth), and each half's E_d2m."""
    rows = summary.get("split_half", [])
    sec.paragraph(
        "Each sequence's even frames (1st, 3rd, ...) and odd frames (2nd, 4th, ...) were fitted separately. "
        "Two fits of one hand should give one personalised model: the rest models are compared after a rigid "
        "alignment (symmetric mean surface distance over the hand beyond the wrist), the bone lengths bone by "
        "bone (mean and largest absolute difference). No ground truth is needed, so this measures real "
        "sequences too; E_d2m says how well each half's model explains its own frames.")
    if not rows:
        sec.paragraph("No sequence has both halves fitted yet.")
        return
    multi_variant = len({r["variant"] for r in rows}) > 1
    multi_sim = len({r.get("simulator") for r in rows}) > 1
    sec.table(["sequence"] + (["variant"] if multi_variant else []) + ["method"] +
              (["simulator"] if multi_sim else []) +
              ["frames (even / odd)", "rest models apart (mm)", "bone lengths apart, mean (mm)",
               "bone lengths apart, max (mm)", "bone of the max", "E_d2m even (mm)", "E_d2m odd (mm)"],
              [[r["sequence"]] + ([r["variant"]] if multi_variant else []) + [_method(r["method"])] +
               ([r.get("simulator")] if multi_sim else []) +
               [f"{len(r['frames']['even'])} / {len(r['frames']['odd'])}", r["rest_distance_mm"],
                r["bone_diff_mean_mm"], r["bone_diff_max_mm"], r["bone_diff_max_bone"], r["E_d2m_even_mm"],
                r["E_d2m_odd_mm"]] for r in rows],
              caption="Split-half agreement per sequence: the personalised models of the even and of the odd frames "
                      "against each other (mm), and the E_d2m of each half's fit.")
    groups = summary.get("split_half_groups", [])
    if len(rows) > len(groups):
        ms = summary.get("split_half_measures", {})
        ks = list(ms)
        sec.table((["variant"] if multi_variant else []) + ["method"] + (["simulator"] if multi_sim else []) +
                  ["sequences"] + [f"{ms[k]['label']} ({ms[k]['unit']})" for k in ks],
                  [([g["variant"]] if multi_variant else []) + [_method(g["method"])] +
                   ([g.get("simulator")] if multi_sim else []) + [g["n"]] + [_ci(g["measures"][k]) for k in ks]
                   for g in groups],
                  caption="Split-half agreement per method: mean over sequences [95 % Student-t interval].")


def _example(sec: Section, root: Path, rows: list[dict[str, Any]]) -> None:
    """The first sequence's fits in detail, and the sampled posteriors."""
    if not rows:
        return
    first = rows[0]["sequence"]
    fits = {(f"{r['variant']}: " if r["variant"] != "default" else "") + _method(r["method"])
            + (f", {r['half']} frames" if r.get("half") else ""): root / "fits" / r["fit"]
            for r in rows if r["sequence"] == first}
    ex = sec.section(f"Example: sequence {first}")
    ex.paragraph(f"The fits of sequence {first} in detail; every other sequence has the same outputs under "
                 f"{root.name}/fits/.")
    for label, d in fits.items():
        depth_comparisons(ex.section(f"Depth residuals: {label}"), d, _read_json(d / "result.json"), n=EXAMPLE_FRAMES)
    seq_gt = root / "sequences" / first / "gt" / "rest.ply"
    mesh_renders(ex.section("Fitted surfaces"), fits, seq_gt if seq_gt.is_file() else None)
    convergence(ex.section("Convergence"), fits)
    sampled = [root / "fits" / r["fit"] for r in rows if (root / "fits" / r["fit"] / "posterior" / "summary.json").is_file()]
    for d in sampled[:EXAMPLE_POSTERIORS]:
        posterior_section(sec.section(f"Shape posterior: {d.name}"), d)


#: The interval kinds of a held-out calibration evaluation, in the report's order.
INTERVALS = (("calibrated", "calibrated (ahs sample's default)"), ("mcmc", "MCMC (emcee), its own quantiles"),
             ("laplace", "Laplace, its own quantiles"), ("conformal", "split conformal"))


def _rate(cv: dict[str, Any] | None) -> str:
    """"hits / n = rate [lo, hi]" of a coverage record (:class:`ahs.infer.calibration.Coverage`)."""
    if not cv or not cv.get("n"):
        return "–"
    lo, hi = cv["ci95"]
    return f"{cv['hits']}/{cv['n']} = {cv['rate']:.0%} [{lo:.0%}, {hi:.0%}]"


def _interval_rows(ev: dict[str, Any]) -> list[list[Any]]:
    rows = []
    for tag, label in INTERVALS:
        r = ev.get(tag)
        if not isinstance(r, dict) or "0.9" not in r:
            continue
        rows.append([label, _rate(r["0.5"]["coverage"]), _rate(r["0.9"]["coverage"]), r["0.9"]["median_half_width"],
                     r["0.9"]["mean_interval_score"]])
    return rows


def held_out_sections(sec: Section, root: Path, method: str, ev: dict[str, Any]) -> None:
    """Coverage of every bone and derived length of one method's fits on the study's
    subjects, per interval kind, overall and by condition
    (:func:`ahs.study.summary.calibration_evaluation`)."""
    s = sec.section(f"Coverage per bone and per derived length: {_method(method)}")
    allv = ev.get("all", {})
    bones = allv.get("bones", {})
    cal = bones.get("calibrated", {}).get("0.9", {})
    lead = (f"{bones.get('fits', 0)} sampled fits. For each, the 50 % and 90 % central intervals of every bone length "
            "of result.json and of the six derived lengths are checked against the simulator's truth; the brackets "
            "are the exact binomial (Clopper-Pearson) 95 % interval of the coverage itself. Calibration applied: "
            f"{ev.get('calibration', 'none')}.")
    if cal:
        lead += (f" The default of ahs sample (calibrated) holds the true bone length in "
                 f"{_rate(cal['coverage'])} of cases at 90 % (target 85-95 %) and "
                 f"{_rate(bones['calibrated']['0.5']['coverage'])} at 50 % (target 40-60 %), with a median 90 % "
                 f"half-width of {cal['median_half_width']:.2f} mm (target at most 2.5 mm).")
    s.paragraph(lead)
    header = ["interval", "holds the truth at 50 %", "holds the truth at 90 %", "median 90 % half-width (mm)",
              "mean 90 % interval score (mm)"]
    fm = [None, None, None, ".2f", ".2f"]
    for part, label in (("bones", "every bone length"), ("quantities", "digit and palm lengths")):
        if part in allv:
            s.table(header, _interval_rows(allv[part]), formats=fm, caption=(
                f"Coverage and sharpness, {label} ({allv[part]['n']} cases). The interval score (Gneiting & Raftery "
                "2007) is the width plus 20 times the miss: lower is better, and it cannot be gamed by width alone."))
    png = root / f"held_out_calibration_{method}.png"
    if png.is_file():
        s.figure(png, alt="held-out calibration curves and PIT histograms", caption=(
            "Top: coverage against the nominal level (lines: the central Gaussian interval of each method's mean and "
            "sd; points with 95 % intervals: the 50 % and 90 % intervals as reported). Bottom: PIT histograms of the "
            "true bone lengths; flat is calibrated, U-shaped over-confident, a hump under-confident."))
    by = ev.get("by", {})
    rows = []
    for factor, levels in by.items():
        for lv, e in levels.items():
            for part in ("bones", "quantities"):
                r = e.get(part, {}).get("calibrated")
                if isinstance(r, dict):
                    rows.append([factor, lv, "bones" if part == "bones" else "derived", e[part]["fits"],
                                 _rate(r["0.5"]["coverage"]), _rate(r["0.9"]["coverage"]), r["0.9"]["median_half_width"]])
    if rows:
        s.table(["condition", "level", "lengths", "fits", "holds the truth at 50 %", "holds the truth at 90 %",
                 "median 90 % half-width (mm)"], rows, formats=[None, None, None, ".0f", None, None, ".2f"],
                caption="The calibrated intervals by condition (simulator, frame count, sensor, hand of the "
                        "study's sequences): whether one calibration serves them all.")
    per = ev.get("per_bone", {})
    if per:
        s.table(["bone", "cases", "mean error (mm)", "mean |error| (mm)", "calibrated: in 90 %",
                 "calibrated: 90 % half-width (mm)", "MCMC: in 90 %"],
                [[b, r["n"], r["mean_error_mm"], r["mean_abs_error_mm"], r.get("calibrated_in90"),
                  r.get("calibrated_half_width90_mm"), r.get("mcmc_in90")] for b, r in per.items()],
                formats=[None, ".0f", "+.2f", ".2f", ".0%", ".2f", ".0%"],
                caption="Per bone (both hands together): the fit's error (posterior mean minus truth) and the 90 % "
                        "coverage of the calibrated and the raw MCMC intervals.")


def calibration_sections(sec: Section, root: Path, summary: dict[str, Any]) -> None:
    for method, ev in (summary.get("evaluation") or {}).items():
        held_out_sections(sec, root, method, ev)
    cov, emp, bias = summary.get("coverage_gaussian", {}), summary.get("coverage_quantile", {}), summary.get("bias", {})
    s = sec.section("Coverage of the derived lengths (Gaussian summaries)")
    s.paragraph(
        f"{summary.get('subjects', 0)} simulated subjects; for each, the shape posterior's central intervals of the "
        "six derived lengths (five digits, mean metacarpal) are checked against the simulator's truth. A calibrated "
        "posterior contains the truth in 50 % of the cases at the 50 % level and in 90 % at the 90 % level.")
    rows = []
    for tag, label in (("mcmc", "MCMC (emcee)"), ("laplace", "Laplace"),
                       ("calibrated", "calibrated (ahs sample's default)")):
        if tag == "calibrated" and tag not in cov:
            continue
        c, e = cov.get(tag, {}), emp.get(tag, {})
        rows.append([label, c.get("n"), e.get("in50"), e.get("in90"), c.get("in50"), c.get("in90"),
                     c.get("median_abs_z"), c.get("sd_factor_for_90")])
    s.table(["posterior", "cases", "in 50 % (quantiles)", "in 90 % (quantiles)", "in 50 % (Gaussian)",
             "in 90 % (Gaussian)", "median |z|", "sd factor for 90 %"], rows,
            caption="Fraction of true lengths inside the posterior's central intervals (empirical quantiles of the "
                    "chain, and mean ± z sd), the median |z-score| of the truth, and how much wider the posterior "
                    "would have to be for 90 % coverage.",
            formats=[None, ".0f", ".1%", ".1%", ".1%", ".1%", ".2f", ".1f"])
    if (root / "calibration.png").is_file():
        s.figure(root / "calibration.png", caption=(
            "Calibration curve: the fraction of true lengths inside the central interval against the interval's "
            "nominal level (Gaussian intervals from each posterior's mean and sd); the diagonal is perfect "
            "calibration, below it the posterior is over-confident."), alt="calibration curve")
    me = bias.get("mean_error_mm", {})
    if me:
        s.paragraph(
            f"Why: the fitted lengths are off by {_ci(me)} mm on average (posterior mean minus truth, mean "
            f"[95 % interval]; sd {_fmt(bias.get('error_sd_mm'))} mm, mean |error| "
            f"{_fmt(bias.get('mean_abs_error_mm'))} mm), while the posterior sd is "
            f"{_fmt(bias.get('median_posterior_sd_mm'))} mm (median). The likelihood knows the sensor noise only; "
            "the fit's systematic error (fixed poses, model error) is not in it.")
    per = cov.get("mcmc", {}).get("per_quantity_in90", {})
    if per:
        has_cal = "calibrated" in cov
        s.table(["quantity", "in 90 % (MCMC, Gaussian)", "in 90 % (Laplace, Gaussian)"]
                + (["in 90 % (calibrated)"] if has_cal else []),
                [[k, v, cov.get("laplace", {}).get("per_quantity_in90", {}).get(k)]
                 + ([cov["calibrated"].get("per_quantity_in90", {}).get(k)] if has_cal else []) for k, v in per.items()],
                caption="Coverage at the 90 % level per derived length.",
                formats=[None, ".0%", ".0%"] + ([".0%"] if has_cal else []))
    runs = summary.get("runs", [])
    rows = []
    for r in runs:
        for q, v in r["quantities"].items():
            mc = v["mcmc"]
            rows.append([r["run"], q, v["truth"], mc["mean"], mc["sd"], (v["truth"] - mc["mean"]) / max(mc["sd"], 1e-12),
                         v["laplace"]["sd"]])
    p = sec.section("Per subject")
    p.table(["fit", "quantity", "truth (mm)", "posterior mean (mm)", "posterior sd (mm)", "z of the truth",
             "Laplace sd (mm)"], rows, caption="Every subject and derived length.",
            formats=[None, None, ".2f", ".2f", ".3f", ".2f", ".3f"])
    fits = summary.get("fits", [])
    if fits:
        from ahs.study.summary import MEASURES, mean_ci

        keys = [k for k in MEASURES if any(r.get(k) is not None for r in fits)]
        a = sec.section("Fit accuracy")
        a.table(["fits"] + [f"{MEASURES[k][0]} ({MEASURES[k][1]})" for k in keys],
                [[len(fits)] + [_ci(mean_ci(r.get(k) for r in fits)) for k in keys]],
                caption="Accuracy of the fits the posteriors are built on: mean [95 % interval over subjects].")
        _example(sec, root, fits[:1])


def convergence_sections(sec: Section, root: Path, summary: dict[str, Any]) -> None:
    s = sec.section("Convergence")
    if (root / summary.get("figure", "convergence.png")).is_file():
        s.figure(root / summary.get("figure", "convergence.png"), caption=(
            "Total energy against LM iteration (left) and wall-clock time (right) for each sequence, lifted "
            "correspondences (blue) against the ICP alternation (orange); log scale."), alt="convergence")
    s.table(["fit", "solver", "iterations", "final energy", "E_d2m (mm)", "E_m2d (px)", "fit time (s)"],
            [[r["run"], _method(r["method"]), r["iterations"], r["final_energy"], r["E_d2m_mm"], r["E_m2d_px"],
              r["fit_s"]] for r in summary.get("runs", [])],
            caption="Final energies, metrics and time per fit.")


KIND_SECTIONS = {"comparison": comparison_sections, "calibration": calibration_sections,
                 "convergence": convergence_sections}


def report_command(inputs: list[Path], out: Path, title: str | None = None) -> str:
    """The shell command that rebuilds the report of ``inputs`` in ``out`` (with ``--force``,
    since ``out`` then holds the report)."""
    args = ["ahs", "report", *map(str, inputs), "--out", str(out)] + (["--title", title] if title else [])
    return shlex.join([*args, "--force"])


def study_section(rep: Report, root: Path, report_cmd: str | None = None) -> dict[str, Any]:
    config = _read_json(root / "config.json")
    summary = _read_json(root / "summary.json")
    cfg = config.get("config", {})
    kind = cfg.get("kind", summary.get("kind"))
    if kind not in KIND_SECTIONS:
        raise InputError(f"unknown study kind {kind!r}", root / "config.json")
    sec = rep.section(f"Study {cfg.get('name', root.name)}")
    src = config.get("source", "")
    sec.paragraph(f"{cfg.get('description', '')} Kind: {kind}. Regenerate with: ahs run {src}"
                  + (" --smoke" if config.get("smoke") else "")
                  + f"; then {report_cmd or report_command([root], root / 'report')}.")
    KIND_SECTIONS[kind](sec, root, summary)
    return config


def _git(args: list[str]) -> str | None:
    try:
        r = subprocess.run(["git", *args], cwd=Path(__file__).resolve().parent, capture_output=True, text=True,
                           timeout=5)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return r.stdout.strip() if r.returncode == 0 else None


def build_report(inputs: list[str | Path] | tuple[str | Path, ...], out: str | Path, title: str | None = None,
                 pdf: bool = False, force: bool = False) -> Path:
    """Write ``out/index.html`` (and ``out/report.pdf`` with ``pdf``) for the given study
    or fit folders; returns the HTML's path.  Bad inputs fail before anything is written.

    ``out`` is written as a whole, atomically: new or empty, or an earlier report
    replaced only with ``force`` (:func:`ahs.io.outputs.check_output`); never an input
    or a folder holding or inside one, except a study's own ``report/`` folder (where
    ``ahs run`` builds it)."""
    from ahs.io.atomic import atomic_dir
    from ahs.io.outputs import check_output

    paths = [Path(p) for p in inputs]
    if not paths:
        raise InputError("no outputs to report on")
    kinds = [_classify(p) for p in paths]
    out = Path(out)
    guarded = [p for p, k in zip(paths, kinds) if not (k == "study" and out.resolve() == (p / "report").resolve())]
    check_output(out, "report", force, inputs=guarded)
    names = [p.name for p in paths]
    rep = Report(title or ("ahs report: " + ", ".join(names)))
    cmd = report_command(paths, out, title)
    provenance = []
    for p, k in zip(paths, kinds):
        # Outputs are ours, but may be edited or truncated by hand: a missing or
        # mistyped field is a one-line error naming the file, not a traceback.
        where = p / ("summary.json" if k == "study" else "result.json")
        try:
            if k == "study":
                provenance.append((p.name, study_section(rep, p, cmd)))
            else:
                fit_section(rep, p)
                doc = _read_json(p / "result.json")
                provenance.append((p.name, {"config": doc.get("config"), "versions": doc.get("versions")}))
        except (KeyError, IndexError, TypeError, AttributeError, ValueError) as exc:
            raise InputError(f"malformed outputs ({type(exc).__name__}: {exc}); rerun the study or fit", where) from None
    prov = rep.section("Configurations and versions")
    prov.paragraph("The resolved configuration and the software versions that made each input "
                   f"(report built by ahs {_git(['describe', '--always', '--dirty']) or 'outside a git checkout'}; "
                   f"rebuild it with: {cmd}).")
    for name, doc in provenance:
        prov.details(f"{name}: configuration and versions", json.dumps(doc, indent=2, sort_keys=True))
    with atomic_dir(out, kind="report") as tmp:
        rep.write(tmp / "index.html")
        if pdf:
            from ahs.report.browser import print_pdf

            print_pdf(tmp / "index.html", tmp / "report.pdf")
    return out / "index.html"
