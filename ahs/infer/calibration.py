"""Calibrating the shape posterior's intervals against what it cannot see.

The posterior of :mod:`ahs.infer.posterior` knows the sensor noise at the fitted poses;
it does not know the fit's own error (a finger slid in one frame, the template's
proportions, a simulator or a hand unlike the model).  Measured by the uncertainty
study before this module: 90 % intervals held the true length in 10 % of cases, the
errors being several times the posterior's sd.  Two recalibrations, both learnt on
*training* subjects (simulated, with the truth) and applied unchanged to new fits:

Discrepancy (simulation-based recalibration with a model-discrepancy term)
    The error of a posterior mean ``m`` of quantity ``x`` (a bone length) is modelled as
    ``m - x ~ N(beta_g, s^2 + sigma_g^2)``: ``s`` the posterior sd of that fit,
    ``beta_g`` and ``sigma_g`` a bias and a discrepancy sd shared by the quantities of
    one group ``g`` (e.g. one bone, or one kind of bone).  This is Kennedy & O'Hagan's
    (2001) additive model discrepancy in its simplest Gaussian form.  ``beta_g`` and
    ``sigma_g`` are the maximum-likelihood values over the training errors
    (:func:`fit_discrepancy`); a calibrated interval of level ``1 - alpha`` is
    ``m - beta_g +- z_{1 - alpha/2} sqrt(s^2 + sigma_g^2)``
    (:func:`discrepancy_interval`).

Split conformal (distribution-free comparator)
    The normalised scores ``|m - x| / s`` (or ``|m - x - beta| / s_tot``) of the
    training cases; the multiplier is their ``ceil((n + 1)(1 - alpha)) / n`` empirical
    quantile (Vovk et al. 2005; Lei et al. 2018), so that for an exchangeable new case
    ``m +- q s`` covers with probability at least ``1 - alpha`` (:func:`conformal_factor`).

Evaluation: :func:`coverage` (with Clopper-Pearson 95 % intervals on the rate itself),
:func:`interval_score` (Gneiting & Raftery 2007, eq. 43: width plus ``2 / alpha`` times
the miss), :func:`pit` (the probability integral transform, uniform when calibrated).

All lengths here are in the caller's unit (mm for bones); arrays are flat (n,) over
cases, a case being one quantity of one fit.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy import optimize, stats

__all__ = ["Discrepancy", "fit_discrepancy", "discrepancy_interval", "conformal_factor", "coverage",
           "interval_score", "pit", "Coverage", "PosteriorCalibration", "read_calibration", "bone_group",
           "collect_cases", "Cases", "learn", "evaluate", "gaussian_stats", "default_calibration_path", "LEVELS", "CURVE_LEVELS",
           "GROUPINGS"]


@dataclass(frozen=True)
class Discrepancy:
    """A learnt bias and discrepancy sd per group of quantities.

    Attributes:
        bias: group -> ``beta_g`` (the mean error of the posterior mean, unit of the
            quantities; subtracted from a new fit's mean).
        sd: group -> ``sigma_g`` (>= 0), added in quadrature to a new fit's posterior sd.
        n: group -> number of training cases it was learnt from.
        default: the group used for a quantity whose group was not learnt (the pooled fit).
        note: where it was learnt (free text, kept in outputs).
    """

    bias: dict[str, float]
    sd: dict[str, float]
    n: dict[str, int] = field(default_factory=dict)
    default: str = "all"
    note: str = ""

    def of(self, group: str) -> tuple[float, float]:
        """``(beta, sigma)`` of ``group`` (the default group's where it is unknown)."""
        g = group if group in self.sd else self.default
        return self.bias[g], self.sd[g]

    def to_dict(self) -> dict[str, Any]:
        return {"method": "discrepancy", "bias": dict(self.bias), "sd": dict(self.sd), "n": dict(self.n),
                "default": self.default, "note": self.note}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Discrepancy:
        if not isinstance(d, dict) or d.get("method") != "discrepancy":
            raise ValueError("not a discrepancy calibration (method must be 'discrepancy')")
        bias, sd = d.get("bias"), d.get("sd")
        if not isinstance(bias, dict) or not isinstance(sd, dict) or set(bias) != set(sd) or not sd:
            raise ValueError("bias and sd must be objects over the same, non-empty groups")
        for g in sd:
            for what, v in (("bias", bias[g]), ("sd", sd[g])):
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                    raise ValueError(f"{what} of group {g!r} must be a finite number, got {v!r}")
            if sd[g] < 0:
                raise ValueError(f"sd of group {g!r} must be >= 0, got {sd[g]!r}")
        default = d.get("default", "all")
        if default not in sd:
            raise ValueError(f"the default group {default!r} is not one of the groups")
        return cls({g: float(v) for g, v in bias.items()}, {g: float(v) for g, v in sd.items()},
                   {g: int(v) for g, v in (d.get("n") or {}).items()}, str(default), str(d.get("note", "")))


def _ml_bias_sd(e: np.ndarray, s: np.ndarray, with_bias: bool) -> tuple[float, float]:
    """Maximum-likelihood ``(beta, sigma)`` of ``e_i ~ N(beta, s_i^2 + sigma^2)``.

    Profiled over sigma: for fixed sigma the ML beta is the precision-weighted mean; the
    profile log-likelihood is maximised over ``log sigma`` on a bracket by Brent's method
    (it is smooth and, in the cases here, unimodal; sigma = 0 is checked too).
    """
    s2 = np.square(s)

    def beta_of(sig2: float) -> float:
        if not with_bias:
            return 0.0
        w = 1.0 / (s2 + sig2)
        return float(np.sum(w * e) / np.sum(w))

    def nll_at(sig2: float) -> float:
        v = s2 + sig2
        return float(0.5 * np.sum(np.log(v) + np.square(e - beta_of(sig2)) / v))

    scale = float(np.sqrt(np.mean(np.square(e - (np.mean(e) if with_bias else 0.0))))) + 1e-12
    res = optimize.minimize_scalar(lambda ls: nll_at(math.exp(2.0 * ls)), method="bounded",
                                   bounds=(math.log(scale * 1e-4), math.log(scale * 10.0)),
                                   options={"xatol": 1e-6})
    # sigma = 0 (the posterior alone explains the errors) is the bracket's limit, not in it.
    if nll_at(0.0) <= res.fun:
        return beta_of(0.0), 0.0
    sig2 = math.exp(2.0 * float(res.x))
    return beta_of(sig2), math.sqrt(sig2)


def fit_discrepancy(errors: npt.ArrayLike, sds: npt.ArrayLike, groups: Sequence[str] | None = None,
                    with_bias: bool = True, min_cases: int = 8, note: str = "") -> Discrepancy:
    """Learn :class:`Discrepancy` from training cases.

    Args:
        errors: (n,) posterior mean minus truth of each case.
        sds: (n,) posterior sd of each case (> 0).
        groups: (n,) group of each case (None: one group).  A group with fewer than
            ``min_cases`` cases takes the pooled values (too few to learn an sd from).
        with_bias: learn ``beta`` (else 0).
    Returns:
        the groups' ``(beta, sigma)`` and the pooled group ``"all"`` (the default).
    Raises:
        ValueError: shapes disagree, non-finite values, an sd <= 0, or fewer than
            ``min_cases`` cases in all.
    """
    e = np.asarray(errors, dtype=np.float64).ravel()
    s = np.asarray(sds, dtype=np.float64).ravel()
    if e.shape != s.shape:
        raise ValueError(f"errors {e.shape} and sds {s.shape} differ")
    if not (np.all(np.isfinite(e)) and np.all(np.isfinite(s)) and np.all(s > 0)):
        raise ValueError("errors must be finite and sds finite and positive")
    if len(e) < min_cases:
        raise ValueError(f"{len(e)} training cases: at least {min_cases} are needed")
    g = np.array(["all"] * len(e) if groups is None else [str(x) for x in groups])
    if g.shape != e.shape:
        raise ValueError(f"groups {g.shape} and errors {e.shape} differ")
    bias, sd, n = {}, {}, {}
    bias["all"], sd["all"] = _ml_bias_sd(e, s, with_bias)
    n["all"] = int(len(e))
    for name in sorted(set(g) - {"all"}):
        m = g == name
        n[name] = int(m.sum())
        if m.sum() >= min_cases:
            bias[name], sd[name] = _ml_bias_sd(e[m], s[m], with_bias)
        else:
            bias[name], sd[name] = bias["all"], sd["all"]
    return Discrepancy(bias, sd, n, "all", note)


def discrepancy_interval(mean: npt.ArrayLike, sd: npt.ArrayLike, cal: Discrepancy, groups: Sequence[str],
                         level: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Calibrated central intervals of ``level`` (0 < level < 1).

    Returns:
        (centre, total sd, lower, upper), each (n,): ``centre = mean - beta_g``,
        ``sd_tot = sqrt(sd^2 + sigma_g^2)``, ``centre -+ z sd_tot``.
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    m = np.asarray(mean, dtype=np.float64).ravel()
    s = np.asarray(sd, dtype=np.float64).ravel()
    bs = np.array([cal.of(str(x)) for x in groups], dtype=np.float64).reshape(-1, 2)
    if not (len(m) == len(s) == len(bs)):
        raise ValueError("mean, sd and groups must have one entry per case")
    c = m - bs[:, 0]
    st = np.sqrt(np.square(s) + np.square(bs[:, 1]))
    z = stats.norm.ppf(0.5 + level / 2.0)
    return c, st, c - z * st, c + z * st


def conformal_factor(scores: npt.ArrayLike, level: float) -> float:
    """The split-conformal multiplier of nonconformity ``scores`` (n,) at ``level``:
    their ``ceil((n + 1) level)``-th smallest value (``inf`` when n is too small for
    the level: no finite interval has the guarantee)."""
    sc = np.sort(np.asarray(scores, dtype=np.float64).ravel())
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    if not np.all(np.isfinite(sc)):
        raise ValueError("scores must be finite")
    k = math.ceil((len(sc) + 1) * level)
    return float(sc[k - 1]) if k <= len(sc) else math.inf


@dataclass(frozen=True)
class Coverage:
    """How often intervals held the truth: ``rate = hits / n`` with its Clopper-Pearson
    95 % interval ``(lo, hi)``."""

    hits: int
    n: int
    rate: float
    lo: float
    hi: float

    def to_dict(self) -> dict[str, Any]:
        return {"hits": self.hits, "n": self.n, "rate": self.rate, "ci95": [self.lo, self.hi]}


def coverage(lower: npt.ArrayLike, upper: npt.ArrayLike, truth: npt.ArrayLike) -> Coverage:
    """Share of cases with ``lower <= truth <= upper``, with an exact binomial 95 %
    interval on it."""
    lo, hi, t = (np.asarray(a, dtype=np.float64).ravel() for a in (lower, upper, truth))
    if not (lo.shape == hi.shape == t.shape):
        raise ValueError("lower, upper and truth must have one entry per case")
    n = int(len(t))
    k = int(np.sum((lo <= t) & (t <= hi)))
    if n == 0:
        return Coverage(0, 0, math.nan, math.nan, math.nan)
    ci = stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="exact")
    return Coverage(k, n, k / n, float(ci.low), float(ci.high))


def interval_score(lower: npt.ArrayLike, upper: npt.ArrayLike, truth: npt.ArrayLike, level: float) -> np.ndarray:
    """Gneiting & Raftery's (2007, eq. 43) interval score of central ``level`` intervals,
    (n,), lower is better: ``(u - l) + (2/alpha)(l - x)[x < l] + (2/alpha)(x - u)[x > u]``
    with ``alpha = 1 - level``; it rewards narrow intervals and penalises misses."""
    lo, hi, t = (np.asarray(a, dtype=np.float64).ravel() for a in (lower, upper, truth))
    a = 1.0 - level
    return (hi - lo) + (2.0 / a) * np.maximum(lo - t, 0.0) + (2.0 / a) * np.maximum(t - hi, 0.0)


def pit(centre: npt.ArrayLike, sd: npt.ArrayLike, truth: npt.ArrayLike) -> np.ndarray:
    """The Gaussian probability integral transform ``Phi((x - centre) / sd)`` (n,):
    uniform on [0, 1] for calibrated predictions, U-shaped for over-confident ones."""
    c, s, t = (np.asarray(a, dtype=np.float64).ravel() for a in (centre, sd, truth))
    return stats.norm.cdf((t - c) / s)


# -- the posterior's calibration file ---------------------------------------------------------
#: Levels a calibration file carries conformal multipliers for, and the summary reports.
LEVELS = (0.5, 0.9)
FORMAT = "ahs-posterior-calibration"


GROUPINGS = ("bone", "kind", "all")


def bone_group(name: str, grouping: str = "bone") -> str:
    """The calibration group of a bone, the side left out (one calibration serves both
    hands): ``"bone"`` the bone itself (``finger2-1.L`` -> ``finger2-1``), ``"kind"`` its
    kind (``wrist``, ``metacarpal``, the thumb's ``thumb-1..3``, the fingers'
    ``phalanx-1..3``), ``"all"`` one group."""
    if grouping not in GROUPINGS:
        raise ValueError(f"grouping must be one of {GROUPINGS}, got {grouping!r}")
    b = name[:-2] if name.endswith((".L", ".R")) else name
    if grouping == "all":
        return "all"
    if grouping == "bone":
        return b
    if b.startswith("metacarpal"):
        return "metacarpal"
    if b.startswith("finger") and "-" in b:
        digit, seg = b[len("finger"):].split("-", 1)
        return f"thumb-{seg}" if digit == "1" else f"phalanx-{seg}"
    return b


@dataclass(frozen=True)
class PosteriorCalibration:
    """What ``ahs sample`` adds to a posterior: a :class:`Discrepancy` for the bones
    (grouped by :func:`bone_group`) and one for the derived lengths (by name), and the
    split-conformal multipliers of the normalised scores ``|m - beta - x| / s_tot`` at
    :data:`LEVELS` (the comparator)."""

    bones: Discrepancy
    quantities: Discrepancy
    conformal: dict[str, dict[str, float]] = field(default_factory=dict)  # "bones"/"quantities" -> level -> q
    source: dict[str, Any] = field(default_factory=dict)
    grouping: str = "bone"  # how bones are grouped (:func:`bone_group`)

    def bone(self, name: str) -> tuple[float, float]:
        """``(beta, sigma)`` of the bone ``name`` (either side)."""
        return self.bones.of(bone_group(name, self.grouping))

    def to_dict(self) -> dict[str, Any]:
        return {"format": FORMAT, "version": 1, "grouping": self.grouping, "bones": self.bones.to_dict(),
                "quantities": self.quantities.to_dict(), "conformal": self.conformal, "source": self.source}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PosteriorCalibration:
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise ValueError(f"not a posterior calibration (format must be {FORMAT!r})")
        conf = d.get("conformal", {})
        if not isinstance(conf, dict) or not all(isinstance(v, dict) for v in conf.values()):
            raise ValueError("conformal must map 'bones'/'quantities' to {level: multiplier}")
        out = {}
        for part, qs in conf.items():
            out[str(part)] = {}
            for lv, q in qs.items():
                if isinstance(q, bool) or not isinstance(q, (int, float)) or not q > 0:
                    raise ValueError(f"conformal multiplier {part} {lv} must be a positive number, got {q!r}")
                out[str(part)][str(lv)] = float(q)
        grouping = d.get("grouping", "bone")
        if grouping not in GROUPINGS:
            raise ValueError(f"grouping must be one of {GROUPINGS}, got {grouping!r}")
        return cls(Discrepancy.from_dict(d.get("bones")), Discrepancy.from_dict(d.get("quantities")), out,
                   dict(d.get("source") or {}), grouping)


def read_calibration(path: str | Path) -> PosteriorCalibration:
    """Read a calibration file; :class:`~ahs.errors.InputError` naming it if it is bad."""
    from ahs.errors import InputError

    p = Path(path)
    try:
        return PosteriorCalibration.from_dict(json.loads(p.read_text(encoding="utf-8")))
    except FileNotFoundError:
        raise InputError("no such calibration file", p) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, ValueError, TypeError) as exc:
        raise InputError(f"not a posterior calibration: {exc}", p) from None


def default_calibration_path(method: str) -> Path:
    """The calibration shipped with ahs for fits of ``method`` (learnt on the
    personalisation study's training subjects; its ``source`` says how).  It may not
    exist: no calibration was learnt for that method."""
    return Path(__file__).resolve().parent.parent / "data" / f"posterior_calibration_{method}.json"


def gaussian_stats(centre: float, sd: float) -> dict[str, float]:
    """``{mean, sd, q05, q25, q50, q75, q95}`` of ``N(centre, sd^2)`` (summary.json's
    per-bone fields)."""
    z = stats.norm.ppf([0.05, 0.25, 0.5, 0.75, 0.95])
    q = centre + sd * z
    return {"mean": float(centre), "sd": float(sd), "q05": float(q[0]), "q25": float(q[1]), "q50": float(q[2]),
            "q75": float(q[3]), "q95": float(q[4])}


# -- cases from fits -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Cases:
    """Training or evaluation cases read from sampled fits with ground truth.

    Each array is (n,) over cases (one bone or derived length of one fit): ``kind``
    "bone" or "quantity", ``group``, ``fit`` (the fit folder's name), ``truth``,
    ``method`` (the fit's), and per ``tag`` in ("mcmc", "laplace"): ``mean``, ``sd``,
    ``q05``, ``q25``, ``q75``, ``q95``.
    """

    kind: np.ndarray
    group: np.ndarray
    fit: np.ndarray
    truth: np.ndarray
    post: dict[str, dict[str, np.ndarray]]
    method: np.ndarray  # the fit's --method ("" where result.json is not beside it)

    def select(self, mask: np.ndarray) -> Cases:
        return Cases(self.kind[mask], self.group[mask], self.fit[mask], self.truth[mask],
                     {t: {k: v[mask] for k, v in d.items()} for t, d in self.post.items()}, self.method[mask])

    def __len__(self) -> int:
        return len(self.truth)


def collect_cases(roots: Sequence[str | Path]) -> Cases:
    """Every sampled fit under ``roots`` (folders holding ``result.json`` and a
    ``posterior/summary.json`` with the truth; searched recursively), as :class:`Cases`.

    Raises:
        InputError: a root that is not a folder, or no sampled fit with the truth.
    """
    from ahs.errors import InputError

    rows: list[tuple[str, str, str, float, dict[str, dict[str, float]], str]] = []
    for root in roots:
        r = Path(root)
        if not r.is_dir():
            raise InputError("not a folder", r)
        for s in sorted(r.rglob("posterior/summary.json")):
            try:
                doc = json.loads(s.read_text(encoding="utf-8"))
            except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
                raise InputError(f"unreadable posterior summary ({exc})", s) from None
            fit = s.parent.parent.name
            method = ""
            try:
                method = str(json.loads((s.parent.parent / "result.json").read_text(encoding="utf-8")).get("method", ""))
            except (OSError, UnicodeDecodeError, json.JSONDecodeError, AttributeError):
                pass
            bones, bl = doc.get("bone_lengths_mm_posterior") or doc.get("bone_lengths_mm", {}), \
                doc.get("bone_lengths_mm_laplace", {})
            for name, e in bones.items():
                if "truth" in e and name in bl:
                    rows.append(("bone", bone_group(name), fit, float(e["truth"]), {"mcmc": e, "laplace": bl[name]},
                                 method))
            for name, q in doc.get("quantities", {}).items():
                if "truth" in q:
                    rows.append(("quantity", name, fit, float(q["truth"]), {"mcmc": q["mcmc"], "laplace": q["laplace"]},
                                 method))
    if not rows:
        raise InputError("no sampled fit with ground truth (posterior/summary.json with 'truth') under "
                         + ", ".join(str(r) for r in roots))
    keys = ("mean", "sd", "q05", "q25", "q75", "q95")
    post = {t: {k: np.array([float(r[4][t][k]) for r in rows]) for k in keys} for t in ("mcmc", "laplace")}
    return Cases(np.array([r[0] for r in rows]), np.array([r[1] for r in rows]), np.array([r[2] for r in rows]),
                 np.array([r[3] for r in rows]), post, np.array([r[5] for r in rows]))


def _groups(c: Cases, part: str, grouping: str) -> list[str]:
    return [bone_group(g, grouping) for g in c.group] if part == "bones" else list(c.group)


def learn(cases: Cases, tag: str = "mcmc", source: dict[str, Any] | None = None,
          grouping: str = "bone") -> PosteriorCalibration:
    """A :class:`PosteriorCalibration` from training cases (their ``tag`` posterior):
    the discrepancy per bone group (``grouping``, :func:`bone_group`) and per derived
    length, then the conformal multipliers of the training cases' normalised scores
    under it."""
    parts = {}
    conformal: dict[str, dict[str, float]] = {}
    for part, kind in (("bones", "bone"), ("quantities", "quantity")):
        c = cases.select(cases.kind == kind)
        m, s = c.post[tag]["mean"], np.maximum(c.post[tag]["sd"], 1e-9)
        g = _groups(c, part, grouping)
        d = fit_discrepancy(m - c.truth, s, g, note=f"{len(set(c.fit))} fits, {tag} posterior")
        parts[part] = d
        centre, st, _, _ = discrepancy_interval(m, s, d, g, 0.5)
        scores = np.abs(c.truth - centre) / st
        conformal[part] = {f"{lv:g}": conformal_factor(scores, lv) for lv in LEVELS}
    return PosteriorCalibration(parts["bones"], parts["quantities"], conformal, dict(source or {}), grouping)


#: Nominal levels of the calibration curve :func:`evaluate` gives.
CURVE_LEVELS = tuple(round(0.1 * k, 1) for k in range(1, 10))


def evaluate(cases: Cases, cal: PosteriorCalibration | None) -> dict[str, Any]:
    """Coverage at :data:`LEVELS` (with 95 % intervals on it), sharpness (median
    half-width) and the mean interval score, for the bones and the derived lengths, by
    method: the raw MCMC and Laplace posteriors' own quantiles, and with ``cal`` the
    discrepancy-calibrated and the conformal intervals.

    Each Gaussian method (MCMC and Laplace through their mean and sd, the calibrated
    interval exactly) also gets ``curve`` (coverage of the central ``N(centre, sd^2)``
    interval at :data:`CURVE_LEVELS`) and ``pit_hist`` (10 bins of the PIT over [0, 1]),
    so that a calibration curve and a PIT histogram can be drawn from the output alone.
    """
    out: dict[str, Any] = {}
    for part, kind in (("bones", "bone"), ("quantities", "quantity")):
        c = cases.select(cases.kind == kind)
        if not len(c):
            continue
        res: dict[str, Any] = {}
        methods: dict[str, dict[float, tuple[np.ndarray, np.ndarray]]] = {}
        gauss: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        for tag in ("mcmc", "laplace"):
            p = c.post[tag]
            methods[tag] = {0.5: (p["q25"], p["q75"]), 0.9: (p["q05"], p["q95"])}
            gauss[tag] = (p["mean"], np.maximum(p["sd"], 1e-9))
        if cal is not None:
            d = getattr(cal, part)
            m, s = c.post["mcmc"]["mean"], np.maximum(c.post["mcmc"]["sd"], 1e-9)
            g = _groups(c, part, cal.grouping)
            methods["calibrated"] = {}
            methods["conformal"] = {}
            for lv in LEVELS:
                centre, st, lo, hi = discrepancy_interval(m, s, d, g, lv)
                methods["calibrated"][lv] = (lo, hi)
                q = cal.conformal.get(part, {}).get(f"{lv:g}", math.inf)
                methods["conformal"][lv] = (centre - q * st, centre + q * st)
            gauss["calibrated"] = (centre, st)
        for name, by_level in methods.items():
            row: dict[str, Any] = {}
            for lv, (lo, hi) in by_level.items():
                cv = coverage(lo, hi, c.truth)
                row[f"{lv:g}"] = {"coverage": cv.to_dict(), "median_half_width": float(np.median((hi - lo) / 2)),
                                  "mean_interval_score": float(np.mean(interval_score(lo, hi, c.truth, lv)))}
            if name in gauss:
                centre, st = gauss[name]
                az = np.abs(c.truth - centre) / st
                row["curve"] = {"levels": list(CURVE_LEVELS),
                                "coverage": [float(np.mean(az <= stats.norm.ppf(0.5 + lv / 2))) for lv in CURVE_LEVELS]}
                row["pit_hist"] = np.histogram(pit(centre, st, c.truth), bins=10, range=(0, 1))[0].tolist()
            res[name] = row
        res["n"] = int(len(c))
        res["fits"] = int(len(set(c.fit)))
        out[part] = res
    return out
