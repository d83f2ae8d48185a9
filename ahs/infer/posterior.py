"""``ahs sample FIT``: the posterior over the shape of a fit, written to ``FIT/posterior/``.

Stages (each announced on stderr):

1. read the fit and its sequence, rebuild the fitted data (same subsample);
2. the likelihood (:mod:`ahs.infer.likelihood`) in the shape space around the fit
   (:mod:`ahs.infer.shape_space`), with its prior;
3. the maximum a posteriori shape and a **Laplace** approximation there (the inverse
   Hessian of ``-log p`` by central differences; Tkach et al. 2017's fast comparator);
4. emcee from a ball around the MAP scaled by the Laplace sd
   (:func:`ahs.infer.sampler.run_sampler`; the HDF5 chain resumes a killed run);
5. diagnostics (tau, acceptance, ESS, split R-hat), burn-in and thinning from tau, and
   the outputs:

``posterior/chain.h5`` (the chain, emcee's HDF5 layout in its default group ``mcmc``),
``posterior.nc`` (ArviZ InferenceData of the summary's draws: the log-factors, every
bone's length and the derived lengths in mm, with units and descriptions; with the
points likelihood a ``log_likelihood`` group, one value per frame),
``summary.json`` (per parameter and per derived quantity: mean, sd, 5/50/95 %
quantiles, tau, ESS, R-hat; ``bone_lengths_mm``: every bone of ``result.json`` with
mean, sd and its 5/25/50/75/95 % quantiles in mm (CONTRACT.md), and
``bone_lengths_mm_laplace`` the same from the Laplace comparator; against the ground
truth when the sequence has ``gt/``), ``corner.png`` (the derived quantities, mm) and
``surface_sd.ply`` (the rest limit surface, metres, with the per-vertex posterior
standard deviation in mm as the float32 vertex property ``quality``, which MeshLab and
pymeshlab read as the vertex quality, and uchar ``red green blue`` per face: viridis of
the mean sd of the face's vertices; libigl reads the file too).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ahs.errors import InputError
from ahs.infer.likelihood import LikelihoodConfig, make_likelihood
from ahs.infer.sampler import SamplerConfig
from ahs.infer.shape_space import NAMES, QUANTITY_NAMES, ShapeSpace, quantities_from_lengths

__all__ = ["PosteriorConfig", "run_posterior", "laplace", "find_map", "resolve_calibration", "apply_calibration"]


@dataclass(frozen=True)
class PosteriorConfig:
    """Settings of ``ahs sample`` (TOML sections ``[sampler]``, ``[likelihood]``).

    Attributes:
        sampler: walkers, steps, seed, ...
        likelihood: kind, temperature, ...
        surface_samples: posterior draws used for the surface standard deviation.
        calibration: how summary.json's ``bone_lengths_mm`` and each derived length's
            ``calibrated`` entry widen the posterior for what it cannot see
            (:mod:`ahs.infer.calibration`): ``"default"`` (the calibration shipped with
            ahs, learnt on simulated training subjects), a calibration file's path, or
            ``"none"`` (the posterior's own quantiles, as ``bone_lengths_mm_posterior``
            always holds them).
    """

    sampler: SamplerConfig = field(default_factory=lambda: SamplerConfig(walkers=32, steps=4000))
    likelihood: LikelihoodConfig = field(default_factory=LikelihoodConfig)
    surface_samples: int = 200
    calibration: str = "default"


def _log(msg: str, quiet: bool) -> None:
    from ahs import progress

    progress.say(f"ahs sample: {msg}", quiet)


#: What each sampled parameter is (posterior.nc attributes; ahs.infer.shape_space).
PARAMETER_MEANING = {
    "scale": "the global isotropic scale kappa_0",
    "digit1": "the length scales of the thumb's three bones, together",
    "digit2": "the length scales of the index finger's phalanges, together",
    "digit3": "the length scales of the middle finger's phalanges, together",
    "digit4": "the length scales of the ring finger's phalanges, together",
    "digit5": "the length scales of the little finger's phalanges, together",
    "palm": "the length scales of the four metacarpals, together",
}
#: The derived lengths of summary.json's ``quantities`` (posterior.nc ``length``).
QUANTITY_MEANING = {
    "digit1_mm": "thumb length: the sum of its bones' lengths",
    "digit2_mm": "index finger length: the sum of its phalanges' lengths",
    "digit3_mm": "middle finger length: the sum of its phalanges' lengths",
    "digit4_mm": "ring finger length: the sum of its phalanges' lengths",
    "digit5_mm": "little finger length: the sum of its phalanges' lengths",
    "palm_mm": "palm length: the mean length of the four metacarpals",
}


def _inference_data(run: Any, diag: Any, flat: np.ndarray, lengths: np.ndarray, quantities: np.ndarray,
                    lik: Any, bone_names: list[str], fit: Any, cfg: PosteriorConfig) -> Any:
    """posterior.nc: the sampled log-factors, every bone's length and the derived lengths
    in mm for every draw, and (points likelihood) each frame's log-likelihood.

    ``flat`` (n, 7) are the summary's draws (:func:`ahs.infer.diagnostics.posterior_samples`,
    step-major: ``chain[burn_in::thin]`` flattened), ``lengths`` (n, B) and
    ``quantities`` (n, 6) their bone and derived lengths in mm."""
    from ahs.version import __version__
    from ahs.infer.diagnostics import Variable, to_inference_data

    shape = (len(flat) // run.walkers, run.walkers)  # (draws, walkers)
    stems = [fit.stems[f] for f in lik.frame_ids]
    derived = {
        "bone_length": Variable(
            lengths.reshape(shape + (len(bone_names),)).astype(np.float32), ("bone",), {"bone": bone_names},
            {"units": "mm", "long_name": "bone length",
             "description": "each bone of result.json (same names): the rest skeleton's joint-to-joint length "
                            "for the draw's shape"}),
        "length": Variable(
            quantities.reshape(shape + (len(QUANTITY_NAMES),)).astype(np.float32),
            ("quantity",), {"quantity": list(QUANTITY_NAMES)},
            {"units": "mm", "long_name": "digit and palm lengths",
             "description": "; ".join(f"{k}: {v}" for k, v in QUANTITY_MEANING.items())}),
    }
    ll = None
    if hasattr(lik, "log_likelihood_frames"):
        ll = {"depth": Variable(
            lik.log_likelihood_frames(flat).reshape(shape + (len(stems),)).astype(np.float32), ("frame",),
            {"frame": stems},
            {"units": "1", "long_name": "log-likelihood of each frame's depth points",
             "description": f"{cfg.likelihood.kind} likelihood at temperature {cfg.likelihood.temperature:g}, "
                            "up to a constant per frame (the Cauchy kernel's normalisation); summed over the "
                            "frames it is the log-likelihood the sampler used (ahs.infer.likelihood)"})}
    meaning = {name: {"units": "1", "long_name": f"log-factor: {PARAMETER_MEANING[name]}",
                      "description": f"natural log of the factor on {PARAMETER_MEANING[name]}, relative to the "
                                     "fit (0 is the fitted hand)"} for name in NAMES}
    attrs = {"created_by": f"ahs {__version__}", "fit": str(fit.path), "likelihood": cfg.likelihood.kind,
             "temperature": float(cfg.likelihood.temperature), "poses": cfg.likelihood.poses,
             "prior": "independent Gaussians on the group log-factors (ahs.infer.shape_space)",
             "frames": json.dumps(stems)}
    return to_inference_data(run, diag, NAMES, parameter_attrs=meaning, derived=derived, log_likelihood=ll,
                             attrs=attrs)


def find_map(log_post, ndim: int) -> np.ndarray:
    """The maximum of ``log_post`` ((n, d) -> (n,)) from z = 0 (L-BFGS, numerical gradient)."""
    from scipy.optimize import minimize

    res = minimize(lambda z: -float(log_post(z[None])[0]), np.zeros(ndim), method="L-BFGS-B",
                   options={"maxiter": 200})
    return np.asarray(res.x, dtype=np.float64)


def laplace(log_post, z: np.ndarray, step: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Laplace approximation at z: (mean z, covariance = inverse Hessian of -log p).

    The Hessian is from central differences (all (d+1)(d+2)/2 stencils in one batched
    call); a non-positive-definite Hessian raises FloatingPointError.
    """
    d = len(z)
    pts = [z]
    E = np.eye(d) * step
    for i in range(d):
        pts += [z + E[i], z - E[i]]
        for j in range(i + 1, d):
            pts += [z + E[i] + E[j], z + E[i] - E[j], z - E[i] + E[j], z - E[i] - E[j]]
    f = -np.asarray(log_post(np.array(pts)), dtype=np.float64)
    H = np.zeros((d, d))
    f0, k = f[0], 1
    idx = {}
    for i in range(d):
        idx[(i, "+")], idx[(i, "-")] = k, k + 1
        k += 2
        for j in range(i + 1, d):
            idx[(i, j)] = k
            k += 4
    for i in range(d):
        H[i, i] = (f[idx[(i, "+")]] - 2 * f0 + f[idx[(i, "-")]]) / step ** 2
        for j in range(i + 1, d):
            a = idx[(i, j)]
            H[i, j] = H[j, i] = (f[a] - f[a + 1] - f[a + 2] + f[a + 3]) / (4 * step ** 2)
    try:
        L = np.linalg.cholesky(H)
    except np.linalg.LinAlgError:
        raise FloatingPointError("the Hessian of -log p at the MAP is not positive definite") from None
    Li = np.linalg.inv(L)
    return z.copy(), Li.T @ Li


def _stats(x: np.ndarray) -> dict[str, float]:
    q05, q25, q50, q75, q95 = np.quantile(x, [0.05, 0.25, 0.5, 0.75, 0.95])
    return {"mean": float(np.mean(x)), "sd": float(np.std(x, ddof=1)), "q05": float(q05), "q25": float(q25),
            "q50": float(q50), "q75": float(q75), "q95": float(q95)}


def _truth(seq_path: Path, bone_names) -> np.ndarray | None:
    """The true bone lengths (B,) mm from the sequence's ``gt/params.json`` (evaluation
    only; best effort: a simulator's truth this project cannot read is a warning and None)."""
    import warnings

    from ahs.fit.metrics import true_bone_lengths

    p = seq_path / "gt" / "params.json"
    if not p.is_file():
        return None
    try:
        lengths, why = true_bone_lengths(json.loads(p.read_text(encoding="utf-8")), bone_names)
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        lengths, why = None, f"unreadable ({type(exc).__name__}: {exc})"
    if lengths is None:
        warnings.warn(f"{p}: {why}; the posterior is not compared with the truth", stacklevel=2)
        return None
    return lengths


def _with_truth(e: dict[str, Any], truth: float | None) -> dict[str, Any]:
    """``e`` (mean, sd, q05 ... q95) with, when ``truth`` is given, ``truth`` and whether
    the central 50 % and 90 % intervals hold it (``in50``, ``in90``)."""
    if truth is not None:
        e["truth"] = truth
        e["in50"] = bool(e["q25"] <= truth <= e["q75"])
        e["in90"] = bool(e["q05"] <= truth <= e["q95"])
    return e


def bone_length_stats(lengths_mm: np.ndarray, names: Sequence[str], truth_mm: np.ndarray | None = None
                      ) -> dict[str, dict[str, Any]]:
    """``{bone: {mean, sd, q05, q25, q50, q75, q95}}`` (mm, CONTRACT.md) of posterior
    draws ``lengths_mm`` (n, B), one entry per name of ``names`` (B,) in that order;
    with ``truth_mm`` (B,) also ``truth`` and whether the central 50 % / 90 % intervals
    hold it (``in50``, ``in90``)."""
    L = np.asarray(lengths_mm, dtype=np.float64)
    if L.ndim != 2 or L.shape[1] != len(names):
        raise ValueError(f"lengths {L.shape} do not match {len(names)} bone names")
    out: dict[str, dict[str, Any]] = {}
    for b, name in enumerate(names):
        out[str(name)] = _with_truth(_stats(L[:, b]), None if truth_mm is None else float(truth_mm[b]))
    return out


def resolve_calibration(setting: str, method: str) -> tuple[Any, str] | str:
    """The calibration ``setting`` names for a fit of ``method`` and where it came from,
    or why there is none ("default" for a method no calibration was learnt for, a file
    learnt on another method's fits, or "none")."""
    from ahs.infer.calibration import default_calibration_path, read_calibration

    if setting == "none":
        return "not asked for (calibration = none)"
    if setting == "default":
        path = default_calibration_path(method)
        if not path.is_file():
            return f"ahs ships no calibration for --method {method} fits"
        return read_calibration(path), f"default: {path.name}"
    cal = read_calibration(Path(setting))
    learnt_on = cal.source.get("method")
    if learnt_on not in (None, method):
        # Another fitter makes other errors: a calibration says nothing about them.
        return f"{setting} was learnt on --method {learnt_on} fits; this fit is --method {method}"
    return cal, str(setting)


def apply_calibration(doc: dict[str, Any], cal: Any, where: str) -> None:
    """Turn a summary's per-bone and derived lengths into calibrated ones, in place.

    ``bone_lengths_mm`` becomes the calibrated ``N(mean - beta, sd^2 + sigma^2)`` of each
    bone (:mod:`ahs.infer.calibration`, its quantiles Gaussian), the posterior's own
    moving to ``bone_lengths_mm_posterior``; each derived length gains ``calibrated``;
    ``calibration`` records the method and its source.  With the truth, each calibrated
    entry says whether its 50 % and 90 % intervals hold it.
    """
    from ahs.infer.calibration import gaussian_stats

    def calibrated(e: dict[str, Any], beta: float, sig: float, truth: float | None) -> dict[str, Any]:
        return _with_truth(gaussian_stats(e["mean"] - beta, math.hypot(e["sd"], sig)), truth)

    raw = doc.get("bone_lengths_mm_posterior") or doc["bone_lengths_mm"]
    doc["bone_lengths_mm_posterior"] = raw
    doc["bone_lengths_mm"] = {name: calibrated(e, *cal.bone(name), e.get("truth"))
                              for name, e in raw.items()}
    for name, q in doc.get("quantities", {}).items():
        q["calibrated"] = calibrated(q["mcmc"], *cal.quantities.of(name), q.get("truth"))
    doc["calibration"] = {
        "method": "discrepancy",
        "grouping": cal.grouping,
        "file": where,
        "source": cal.source,
        "meaning": "each length's error beyond the posterior, learnt on simulated training subjects: "
                   "centre = posterior mean - bias, sd = sqrt(posterior sd^2 + discrepancy sd^2)",
    }


def run_posterior(fit_dir: str | Path, cfg: PosteriorConfig = PosteriorConfig(), quiet: bool = False,
                  seq_path: str | Path | None = None, force: bool = False) -> dict[str, Any]:
    """Sample the shape posterior of the fit in ``fit_dir``; returns summary.json's content.

    ``fit_dir/posterior/`` is written as a whole, atomically, when sampling is done; an
    earlier one is replaced only with ``force`` (:func:`ahs.io.outputs.check_output`).
    The chain grows in ``fit_dir/.ahs-posterior.partial/chain.h5`` meanwhile, so a run
    that is stopped resumes where it was; with ``force`` an earlier posterior's chain
    is continued where the settings allow, else sampling starts afresh.  One sampler at
    a time per fit (a lock); the fit must not change while it is sampled.
    """
    from ahs.fit.result import read_fit
    from ahs.io.outputs import check_output, exclusive_lock

    t0 = time.perf_counter()
    try:
        cfg.sampler.validate_for(len(NAMES))
    except ValueError as exc:
        raise InputError(f"--walkers: {exc}") from None
    fit = read_fit(fit_dir)
    cal_src = resolve_calibration(cfg.calibration, fit.method)  # a bad file is refused before any work
    # result.json holds the sequence's absolute path; a relative one (earlier versions)
    # is found against the working directory, then the fit folder (read_fit).
    seq = Path(seq_path) if seq_path is not None else fit.sequence
    if seq is None:
        raise InputError("the fit records no sequence (pass --seq)", Path(fit_dir) / "result.json")
    if not seq.is_dir():
        raise InputError(f"the fitted sequence {seq} is not there (pass --seq)", Path(fit_dir) / "result.json")
    out = Path(fit_dir) / "posterior"
    check_output(out, "posterior", force, inputs=(seq,), option="the posterior folder")
    with exclusive_lock(Path(fit_dir) / ".ahs-posterior.lock", f"the posterior of {fit_dir}"):
        return _run_posterior(fit, seq, out, cfg, quiet, force, t0, cal_src)


def _run_posterior(fit: Any, seq: Path, out: Path, cfg: PosteriorConfig, quiet: bool, force: bool,
                   t0: float, cal_src: tuple[Any, str] | str = "not asked for") -> dict[str, Any]:
    import shutil

    from ahs.fit.data import prepare_data
    from ahs.fit.run import DataConfig
    from ahs.infer.diagnostics import diagnose, posterior_samples, summary, write_netcdf
    from ahs.infer.sampler import ChainFileError, run_sampler
    from ahs.io.atomic import atomic_dir, write_json
    from ahs.model.hand import load_hand

    result_bytes = (fit.path / "result.json").read_bytes()
    work = fit.path / ".ahs-posterior.partial"
    dcfg = fit.config.get("data", {})
    n_points = int(dcfg.get("n_points", DataConfig().n_points))  # every fit records its own
    data = prepare_data(seq, n_points=n_points, seed=int(dcfg.get("seed", 0)), frames=str(dcfg.get("frames", "all")),
                        max_normal_angle_deg=float(dcfg.get("max_normal_angle_deg", DataConfig().max_normal_angle_deg)))
    if data.stems != fit.stems:
        raise InputError(f"the sequence's frames {list(data.stems)} are not the fitted ones {list(fit.stems)}",
                         seq)
    model = load_hand(fit.handedness, fit.config.get("model", {}).get("surface", "loop"))
    space = ShapeSpace.around(model, fit.params)
    _log(f"{fit.path}: {data.n_frames} frames, {len(NAMES)} shape parameters, {cfg.likelihood.kind} likelihood, "
         f"temperature {cfg.likelihood.temperature:g}, {cfg.likelihood.poses} poses", quiet)
    lik = make_likelihood(space, data, cfg.likelihood)

    def log_post(Z: np.ndarray) -> np.ndarray:
        Z = np.atleast_2d(Z)
        return lik.log_likelihood(Z) + space.log_prior(Z)

    t1 = time.perf_counter()
    z_map = find_map(log_post, space.ndim)
    mean_l, cov_l = laplace(log_post, z_map)
    sd_l = np.sqrt(np.diag(cov_l))
    t2 = time.perf_counter()
    _log(f"MAP and Laplace in {t2 - t1:.1f} s; Laplace sd {np.array2string(sd_l, precision=4)}", quiet)
    scfg = dataclasses.replace(cfg.sampler, progress=False) if quiet else cfg.sampler
    work.mkdir(exist_ok=True)
    chain = work / "chain.h5"
    if force and not chain.exists() and (out / "chain.h5").is_file():
        # Replacing a posterior continues its chain where the settings allow (a longer
        # --steps adds steps); the earlier posterior stays whole until the new one is.
        shutil.copy2(out / "chain.h5", chain)
    try:
        run = run_sampler(log_post, z_map, sd_l, scfg, chain, names=NAMES, vectorize=True)
    except ChainFileError as exc:
        if not force:
            raise InputError(f"an interrupted sampling with other settings is waiting in {work} ({exc}); "
                             "rerun with its settings to resume it, or with --force to start afresh",
                             fit.path) from None
        chain.unlink(missing_ok=True)
        run = run_sampler(log_post, z_map, sd_l, scfg, chain, names=NAMES, vectorize=True)
    t3 = time.perf_counter()
    diag = diagnose(run, scfg.min_tau_multiple)
    for w in diag.warnings:
        _log(f"warning: {w}", False)
    flat = posterior_samples(run, diag)
    doc = summary(run, diag, NAMES)
    bone_names = list(model.template.bone_names)
    # Bone lengths once per draw; the digit and palm lengths are sums and means of them.
    len_mcmc = space.bone_lengths_mm(flat)
    q_mcmc = quantities_from_lengths(len_mcmc, bone_names)
    rng = np.random.default_rng(scfg.seed)
    draws_l = rng.multivariate_normal(mean_l, cov_l, size=min(4000, max(len(flat), 500)))
    len_lap = space.bone_lengths_mm(draws_l)
    q_lap = quantities_from_lengths(len_lap, bone_names)
    truth_len = _truth(seq, bone_names)
    truth = quantities_from_lengths(truth_len, bone_names) if truth_len is not None else None
    # Every bone of result.json (same names, CONTRACT.md), from the MCMC draws; the
    # Laplace approximation's beside it.
    doc["bone_lengths_mm"] = bone_length_stats(len_mcmc, bone_names, truth_len)
    doc["bone_lengths_mm_laplace"] = bone_length_stats(len_lap, bone_names, truth_len)
    doc["quantities"] = {}
    q_fit = space.quantities(np.zeros(space.ndim))
    for k, name in enumerate(QUANTITY_NAMES):
        entry = {"mcmc": _stats(q_mcmc[:, k]), "laplace": _stats(q_lap[:, k]), "fit": float(q_fit[k])}
        if truth is not None:
            entry["truth"] = float(truth[k])
            for tag in ("mcmc", "laplace"):  # the intervals of the quantiles _stats took
                st = entry[tag]
                st["in50"] = bool(st["q25"] <= truth[k] <= st["q75"])
                st["in90"] = bool(st["q05"] <= truth[k] <= st["q95"])
        doc["quantities"][name] = entry
    doc["bone_lengths_mm_posterior"] = doc["bone_lengths_mm"]
    if isinstance(cal_src, tuple):
        apply_calibration(doc, *cal_src)
    else:
        doc["calibration"] = {"method": "none", "why": cal_src}
        if not cal_src.startswith("not asked"):
            _log(f"warning: {cal_src}: the intervals are the posterior's own, which know only the sensor "
                 "noise at the fitted poses", False)
    doc["laplace"] = {"mean": mean_l.tolist(), "sd": sd_l.tolist(), "cov": cov_l.tolist()}
    doc["map"] = z_map.tolist()
    doc["names"] = list(NAMES)
    doc["likelihood"] = {"kind": cfg.likelihood.kind, "temperature": cfg.likelihood.temperature,
                         "poses": cfg.likelihood.poses, "frames": [fit.stems[f] for f in lik.frame_ids]}
    if hasattr(lik, "linearisation_error"):
        doc["likelihood"]["linearisation_error_at_3sd"] = lik.linearisation_error(3 * sd_l)
    doc["timings"] = {"setup_s": t1 - t0, "map_laplace_s": t2 - t1, "sampling_s": t3 - t2}
    idata = _inference_data(run, diag, flat, len_mcmc, q_mcmc, lik, bone_names, fit, cfg)
    if (fit.path / "result.json").read_bytes() != result_bytes:
        raise InputError("the fit changed while its posterior was sampled; sample it again",
                         fit.path / "result.json")
    with atomic_dir(out, kind="posterior") as tmp:
        write_netcdf(idata, tmp / "posterior.nc")
        _corner(q_mcmc, q_lap, truth, tmp / "corner.png")
        _surface_sd(model, space, flat, cfg.surface_samples, scfg.seed, tmp / "surface_sd.ply", doc)
        write_json(tmp / "summary.json", doc)
        os.replace(work / "chain.h5", tmp / "chain.h5")  # last: a failure above keeps it for a resume
    shutil.rmtree(work, ignore_errors=True)
    _log(f"{run.iterations} steps x {run.walkers} walkers, tau_max {diag.tau_max:.1f}, acceptance "
         f"{diag.acceptance_mean:.2f}; wrote {out}", quiet)
    return doc


def _corner(q: np.ndarray, ql: np.ndarray, truth: np.ndarray | None, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ahs.io.atomic import atomic_path

    d = q.shape[1]
    fig, axes = plt.subplots(d, d, figsize=(2.0 * d, 2.0 * d), squeeze=False)
    for i in range(d):
        for j in range(d):
            ax = axes[i, j]
            if j > i:
                ax.axis("off")
                continue
            if i == j:
                ax.hist(q[:, i], bins=40, density=True, color="#4477aa", alpha=0.8, label="MCMC")
                ax.hist(ql[:, i], bins=40, density=True, histtype="step", color="#ee6677", label="Laplace")
                if truth is not None:
                    ax.axvline(truth[i], color="k", lw=1, label="truth")
                ax.set_yticks([])
            else:
                ax.plot(q[:, j], q[:, i], ",", color="#4477aa", alpha=0.3)
                if truth is not None:
                    ax.plot(truth[j], truth[i], "k+", ms=8)
            if i == d - 1:
                ax.set_xlabel(QUANTITY_NAMES[j].replace("_mm", " (mm)"), fontsize=7)
            if j == 0 and i > 0:
                ax.set_ylabel(QUANTITY_NAMES[i].replace("_mm", " (mm)"), fontsize=7)
            ax.tick_params(labelsize=6)
    axes[0, 0].legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.05, 1.0))
    fig.suptitle("Shape posterior: digit lengths and mean metacarpal length (mm); blue MCMC, red Laplace"
                 + (", black the truth" if truth is not None else ""), fontsize=9)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def _surface_sd(model, space: ShapeSpace, flat: np.ndarray, n: int, seed: int, path: Path, doc: dict) -> None:
    import matplotlib

    from ahs.io.ply import write_ply

    tess = model.tessellation(3)
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(flat), size=min(n, len(flat)), replace=False)
    surf = np.stack([tess.W @ space.core(flat[i]) for i in pick])  # (n, P, 3)
    sd_mm = 1e3 * np.sqrt(np.mean(np.sum((surf - surf.mean(axis=0)) ** 2, axis=2), axis=0))
    mean = surf.mean(axis=0)
    # The sd is the vertex ``quality`` (float32: MeshLab's and pymeshlab's vertex quality);
    # the colours go on the faces (the mean sd of their vertices), because libigl cannot
    # read uint8 vertex colours beside a float vertex property (ahs.io.ply).
    # matplotlib's colormaps are defined in sRGB: the bytes are display values.
    top = max(float(np.percentile(sd_mm, 99)), 1e-9)
    sd_face = sd_mm[tess.triangles].mean(axis=1)
    rgb = matplotlib.colormaps["viridis"](np.clip(sd_face / top, 0, 1))[:, :3]
    write_ply(path, mean, tess.triangles, scalars={"quality": sd_mm},
              face_colors=np.round(255 * rgb).astype(np.uint8),
              comment=f"rest pose; vertex quality: posterior sd (mm); face colour: the mean sd of its "
                      f"vertices, 0..{top:.3f} mm (viridis)")
    doc["surface_sd_mm"] = {"mean": float(sd_mm.mean()), "p95": float(np.percentile(sd_mm, 95)),
                            "max": float(sd_mm.max()), "samples": int(len(pick))}
