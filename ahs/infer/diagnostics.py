"""Convergence diagnostics, summaries and ArviZ export for a :class:`SamplerRun`.

* Integrated autocorrelation time tau per parameter: emcee's estimator (the
  walker-averaged autocorrelation function with Sokal's automatic window, c = 5;
  Sokal 1997, "Monte Carlo methods in statistical mechanics", and Goodman & Weare
  2010).  The estimate is only reliable for chains at least ~50 tau long (Sokal's
  rule, ``min_tau_multiple``); shorter chains are flagged, never rejected.
* Burn-in ``ceil(2 tau_max)`` and thinning ``max(1, floor(tau_max / 2))``
  (emcee's documentation, "Autocorrelation analysis & convergence").
* Bulk ESS and rank-normalised split R-hat from ArviZ (Vehtari, Gelman, Simpson,
  Carpenter & Buerkner 2021, Bayesian Analysis 16, 667), treating the walkers as
  chains.  emcee walkers are *not* independent chains (every proposal uses another
  walker), so R-hat here is a heuristic that catches gross non-mixing only.

ArviZ is imported lazily: importing :mod:`ahs.infer` stays cheap.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any, NamedTuple

import emcee
import numpy as np
from numpy.typing import NDArray

from ahs.infer.sampler import SamplerRun

__all__ = [
    "AutocorrTime",
    "Diagnostics",
    "diagnose",
    "integrated_autocorr_time",
    "summary",
    "to_inference_data",
    "Variable",
    "write_netcdf",
]

ACCEPTANCE_LOW = 0.1
#: Vehtari et al. (2021) use 1.01 for independent chains; emcee walkers are short and
#: correlated, so a converged 50-tau run still shows split R-hat ~ 1.02: warn above 1.05.
RHAT_HIGH = 1.05
ESS_LOW = 400.0


def _arviz() -> ModuleType:
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"\s*ArviZ is undergoing", category=FutureWarning)
        import arviz as az
    return az


class AutocorrTime(NamedTuple):
    """tau: (ndim,) steps (NaN where a parameter never moves); long_enough: the chain
    is at least ``min_multiple * max(tau)`` steps long."""

    tau: NDArray[np.float64]
    long_enough: bool


def integrated_autocorr_time(chain: NDArray[np.float64], c: float = 5.0, tol: float = 0.0,
                             min_multiple: float = 50.0) -> AutocorrTime:
    """Per-parameter integrated autocorrelation time of an ensemble chain; never raises.

    chain: (steps, walkers, ndim), or (steps, walkers) for one parameter.
    Uses :func:`emcee.autocorr.integrated_time` with ``quiet=True`` (``tol=0``
    disables emcee's own length check; :attr:`AutocorrTime.long_enough` applies
    ``min_multiple`` instead).  Walkers that never move in a parameter are left out
    of its estimate (their autocorrelation is undefined).
    """
    x = np.asarray(chain, dtype=np.float64)
    if x.ndim == 2:
        x = x[:, :, None]
    if x.ndim != 3:
        raise ValueError(f"chain must be (steps, walkers[, ndim]), got shape {x.shape}")
    n, _, ndim = x.shape
    tau = np.full(ndim, np.nan)
    if n >= 2:
        for d in range(ndim):
            moving = np.ptp(x[:, :, d], axis=0) > 0
            if moving.any():
                with np.errstate(invalid="ignore", divide="ignore"):
                    tau[d] = float(emcee.autocorr.integrated_time(
                        x[:, moving, d], c=c, tol=tol, quiet=True)[0])
    finite = bool(np.all(np.isfinite(tau)))
    long_enough = finite and n >= min_multiple * float(np.max(tau))
    return AutocorrTime(tau, long_enough)


@dataclass(frozen=True, eq=False)
class Diagnostics:
    """Diagnostics of one chain; arrays are (ndim,).

    burn_in/thin are in steps; n_effective is the bulk ESS of the post-burn-in,
    unthinned chain (all walkers together); rhat is split R-hat across walkers (a
    heuristic, see the module docstring).  tau_multiple = iterations / tau_max.
    """

    tau: NDArray[np.float64]
    tau_max: float
    acceptance_mean: float
    acceptance_min: float
    burn_in: int
    thin: int
    n_effective: NDArray[np.float64]
    rhat: NDArray[np.float64]
    long_enough: bool
    warnings: tuple[str, ...]
    iterations: int
    tau_multiple: float


def _ess_rhat(post: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """post: (draws, walkers, ndim) -> bulk ESS (ndim,), rank split R-hat (ndim,)."""
    ndim = post.shape[2]
    ess, rhat = np.full(ndim, np.nan), np.full(ndim, np.nan)
    if post.shape[0] < 4:
        return ess, rhat
    az = _arviz()
    for d in range(ndim):
        x = np.ascontiguousarray(post[:, :, d].T)  # (chain = walker, draw)
        with warnings.catch_warnings(), np.errstate(invalid="ignore", divide="ignore"):
            warnings.simplefilter("ignore")  # short/degenerate chains: NaN is the answer
            try:
                ess[d] = float(az.ess(x, method="bulk"))
                rhat[d] = float(az.rhat(x, method="rank"))
            except (ValueError, FloatingPointError, ZeroDivisionError):
                pass
    return ess, rhat


def diagnose(run: SamplerRun, min_tau_multiple: float = 50.0) -> Diagnostics:
    """tau, burn-in, thinning, ESS, R-hat, acceptance and warnings for ``run``."""
    n = run.iterations
    names = run.names
    tau, long_enough = integrated_autocorr_time(run.chain, min_multiple=min_tau_multiple)
    notes: list[str] = []
    finite = np.isfinite(tau)
    for d in np.flatnonzero(~finite):
        notes.append(f"parameter {names[d]} never moves; its tau is undefined")
    tau_max = float(np.max(tau[finite])) if finite.any() else math.nan
    if math.isfinite(tau_max):
        burn_in, thin = math.ceil(2.0 * tau_max), max(1, math.floor(tau_max / 2.0))
        tau_multiple = n / tau_max
        if not long_enough:
            notes.append(f"chain is {tau_multiple:.1f} tau long; at least {min_tau_multiple:g} tau "
                         "are needed for a reliable tau estimate")
    else:
        burn_in, thin, tau_multiple = n // 2, 1, math.nan
        notes.append("no parameter moves; tau, burn-in and thinning are undefined")
    if burn_in > n // 2:
        notes.append(f"burn-in 2 tau = {burn_in} exceeds half the chain; discarding {n // 2} steps")
        burn_in = n // 2
    thin = min(thin, max(1, n - burn_in))

    acc = np.asarray(run.acceptance_fraction, dtype=np.float64)
    acc_mean, acc_min = float(np.mean(acc)), float(np.min(acc))
    if acc_mean < ACCEPTANCE_LOW:
        notes.append(f"acceptance {acc_mean:.2f} is below {ACCEPTANCE_LOW:g}: the proposal scale is "
                     "off (stretch moves mostly rejected: multimodal, badly scaled or stuck)")
    stuck = int(np.sum(acc < 0.25 * float(np.median(acc))))
    if stuck:
        notes.append(f"{stuck} walker(s) accept less than a quarter of the median "
                     f"({float(np.median(acc)):.2f}); they may be stuck")

    ess, rhat = _ess_rhat(run.chain[burn_in:])
    if np.any(ess < ESS_LOW):
        notes.append(f"bulk ESS {float(np.nanmin(ess)):.0f} is below {ESS_LOW:g}")
    if np.any(rhat > RHAT_HIGH):
        notes.append(f"split R-hat {float(np.nanmax(rhat)):.3f} exceeds {RHAT_HIGH:g} (a heuristic "
                     "across emcee walkers): walkers disagree")
    if run.nan_count:
        notes.append(f"log_prob returned NaN {run.nan_count} times (treated as -inf)")
    return Diagnostics(tau=tau, tau_max=tau_max, acceptance_mean=acc_mean, acceptance_min=acc_min,
                       burn_in=int(burn_in), thin=int(thin), n_effective=ess, rhat=rhat,
                       long_enough=bool(long_enough), warnings=tuple(notes), iterations=n,
                       tau_multiple=float(tau_multiple))


def _num(x: Any) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _names(run: SamplerRun, names: Sequence[str] | None) -> tuple[str, ...]:
    out = tuple(run.names if names is None else names)
    if len(out) != run.ndim:
        raise ValueError(f"{len(out)} names for a chain with ndim={run.ndim}")
    if len(set(out)) != len(out):
        raise ValueError(f"parameter names must be unique, got {list(out)}")
    return out


def posterior_samples(run: SamplerRun, diag: Diagnostics) -> NDArray[np.float64]:
    """The burned-in, thinned, flattened chain: (n_samples, ndim)."""
    return run.chain[diag.burn_in::diag.thin].reshape(-1, run.ndim)


def summary(run: SamplerRun, diag: Diagnostics, names: Sequence[str] | None = None) -> dict[str, Any]:
    """Strict-JSON summary (NaN/inf become None).

    ``parameters[name]``: mean, sd, q05, q50, q95 of :func:`posterior_samples`,
    tau, ess, rhat.  Top level: iterations, walkers, burn_in, thin, n_samples,
    acceptance_mean, acceptance_min, tau_max, long_enough, warnings, nan_count,
    n_log_prob_evals.
    """
    labels = _names(run, names)
    flat = posterior_samples(run, diag)
    params: dict[str, dict[str, float | None]] = {}
    for d, name in enumerate(labels):
        col = flat[:, d]
        q05, q50, q95 = np.quantile(col, [0.05, 0.5, 0.95])
        params[name] = {"mean": _num(np.mean(col)),
                        "sd": _num(np.std(col, ddof=1)) if col.size > 1 else None,
                        "q05": _num(q05), "q50": _num(q50), "q95": _num(q95),
                        "tau": _num(diag.tau[d]), "ess": _num(diag.n_effective[d]),
                        "rhat": _num(diag.rhat[d])}
    return {"parameters": params, "iterations": int(run.iterations), "walkers": int(run.walkers),
            "burn_in": int(diag.burn_in), "thin": int(diag.thin), "n_samples": int(flat.shape[0]),
            "acceptance_mean": _num(diag.acceptance_mean),
            "acceptance_min": _num(diag.acceptance_min), "tau_max": _num(diag.tau_max),
            "long_enough": bool(diag.long_enough), "warnings": list(diag.warnings),
            "nan_count": int(run.nan_count), "n_log_prob_evals": int(run.n_log_prob_evals)}


@dataclass(frozen=True)
class Variable:
    """One variable of :func:`to_inference_data` beyond the sampled parameters.

    Attributes:
        values: (draws, walkers, *extra) over the kept steps
            (``chain[burn_in::thin]``), step first as :attr:`SamplerRun.chain`.
        dims: the names of the extra dimensions (e.g. ``("bone",)``).
        coords: dimension name -> labels, for each extra dimension.
        attrs: netCDF attributes (``units``, ``long_name``, ``description``, CF style).
    """

    values: NDArray[Any]
    dims: tuple[str, ...] = ()
    coords: dict[str, Sequence[Any]] = field(default_factory=dict)
    attrs: dict[str, Any] = field(default_factory=dict)


def to_inference_data(run: SamplerRun, diag: Diagnostics, names: Sequence[str] | None = None, *,
                      parameter_attrs: dict[str, dict[str, Any]] | None = None,
                      derived: dict[str, Variable] | None = None,
                      log_likelihood: dict[str, Variable] | None = None,
                      attrs: dict[str, Any] | None = None) -> Any:
    """ArviZ InferenceData of the draws :func:`posterior_samples` gives (burn-in
    dropped, every ``thin``-th step), walkers as chains: the draws that the summary's
    numbers come from (``chain.h5`` keeps every step).

    posterior: one variable per parameter, (chain=walkers, draw=kept steps),
    with ``parameter_attrs`` (units, description) on each, and the ``derived``
    variables (functions of the parameters, e.g. bone lengths in mm) beside them;
    log_likelihood: the ``log_likelihood`` variables (ArviZ's group for LOO / WAIC),
    when given; sample_stats: ``lp`` (the log posterior density the sampler used) with
    the same shape.  ``draw`` coordinates are the steps' iteration numbers
    (``burn_in``, ``burn_in + thin``, ...).  The posterior group's attrs record the
    sampler, the source file, iterations, burn_in, thin, tau_max, long_enough (0/1),
    seed, and ``attrs``.
    """
    az = _arviz()
    labels = _names(run, names)
    post = run.chain[diag.burn_in::diag.thin]
    n_draws = post.shape[0]
    draws = np.arange(diag.burn_in, run.iterations, diag.thin)
    meta = {"sampler": "emcee.EnsembleSampler (stretch move)", "emcee_version": emcee.__version__,
            "source": str(run.path), "iterations": int(run.iterations),
            "burn_in": int(diag.burn_in), "thin": int(diag.thin),
            "tau_max": float(diag.tau_max), "long_enough": int(diag.long_enough),
            "seed": int(run.seed), "walkers_as_chains": "each emcee walker is one ArviZ chain"}
    meta.update(attrs or {})
    posterior = {name: np.ascontiguousarray(post[:, :, d].T) for d, name in enumerate(labels)}
    dims: dict[str, list[str]] = {}
    coords: dict[str, Any] = {"draw": draws}

    def add(target: dict[str, Any], extra: dict[str, Variable] | None) -> None:
        for name, var in (extra or {}).items():
            v = np.asarray(var.values)
            if v.shape[:2] != (n_draws, run.walkers) or v.ndim != 2 + len(var.dims):
                raise ValueError(f"{name}: shape {v.shape}, expected ({n_draws}, {run.walkers}) + "
                                 f"{len(var.dims)} extra dimensions")
            target[name] = np.ascontiguousarray(np.swapaxes(v, 0, 1))
            if var.dims:
                dims[name] = list(var.dims)
                coords.update({d: list(c) for d, c in var.coords.items()})

    add(posterior, derived)
    ll: dict[str, Any] = {}
    add(ll, log_likelihood)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="More chains")
        idata = az.from_dict(
            posterior=posterior,
            log_likelihood=ll or None,
            sample_stats={"lp": np.ascontiguousarray(run.log_prob[diag.burn_in::diag.thin].T)},
            coords=coords, dims=dims)
    for name, a in (parameter_attrs or {}).items():
        if name in idata.posterior:
            idata.posterior[name].attrs.update(a)
    for group, extra in (("posterior", derived), ("log_likelihood", log_likelihood)):
        for name, var in (extra or {}).items():
            getattr(idata, group)[name].attrs.update(var.attrs)
    idata.sample_stats["lp"].attrs.update(
        {"long_name": "log posterior density", "units": "1",
         "description": "the log density the sampler used (log-likelihood + log prior, up to a constant)"})
    idata.posterior.attrs.update(meta)  # on the group: kept by every ArviZ 0.2x netCDF writer
    return idata


def write_netcdf(idata: Any, path: str | Path) -> Path:
    """Write ``idata`` to ``path`` atomically (temporary sibling, then ``os.replace``)."""
    from ahs.io.atomic import atomic_path

    path = Path(path)
    with atomic_path(path) as tmp:
        idata.to_netcdf(str(tmp))
    return path
