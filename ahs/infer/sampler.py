"""Affine-invariant ensemble MCMC with a resumable HDF5 chain.

The sampler is emcee's :class:`emcee.EnsembleSampler` (Foreman-Mackey et al. 2013,
PASP 125, 306) with its default stretch move (Goodman & Weare 2010, CAMCoS 5, 65).
Every step is written to an HDF5 file by :class:`emcee.backends.HDFBackend`
(group ``"mcmc"``, emcee's default name, so ``emcee.backends.HDFBackend(path,
read_only=True)`` opens the file as it is), so a killed run loses at most the step in
flight and :func:`run_sampler` called again with the same arguments continues it.
Files of earlier versions keep the chain in a group ``"chain"``: :func:`load_chain`
reads them, and :func:`run_sampler` resumes them after renaming that group to
``"mcmc"`` (the data are kept as they are).

Reproducibility: the initial Gaussian ball and the sampler's random stream are both
derived from ``SamplerConfig.seed`` (two children of one ``numpy.random.SeedSequence``).
emcee saves the generator state with every step and hands it back with
``backend.get_last_sample()``, so a run killed at any step and resumed yields the
*same* chain, bit for bit, as an uninterrupted run.

File layout (``backend_path``)::

    /                 attrs: ahs_infer_format=1, walkers, ndim, seed, names (JSON list),
                             steps (last request), init_scale, centre (ndim,), scale (ndim,),
                             config (JSON), emcee_version, resumed_from (start iteration of
                             the latest call), n_log_prob_evals, nan_count, elapsed_s
                             (cumulative, flushed at every ~10 % checkpoint and at the end)
    /mcmc             emcee's group: chain (iterations, walkers, ndim),
                      log_prob (iterations, walkers), accepted (walkers,), attrs
                      iteration, random_state_*

Cost: emcee's HDF5 backend opens the file several times per step (about 4-6 ms per
step on a laptop-class CPU); negligible next to a render-based log-probability, but it
bounds small test runs.
"""

from __future__ import annotations

import json
import math
import os
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import emcee
import h5py
import numpy as np
from numpy.typing import ArrayLike, NDArray

from ahs import progress
from ahs.errors import InputError

__all__ = [
    "ChainFileError",
    "SamplerConfig",
    "SamplerRun",
    "load_chain",
    "run_sampler",
]

GROUP = "mcmc"  # emcee's default HDFBackend name
LEGACY_GROUPS = ("chain",)  # the group's name in files of earlier versions
FORMAT_VERSION = 1
THIN_RULES = ("half_tau",)
_MAX_INIT_REDRAWS = 100

#: ``log_prob(x)``: with ``vectorize=True`` ``x`` is (n, ndim) and the result (n,);
#: otherwise ``x`` is (ndim,) and the result a float.  ``-inf`` means outside the
#: prior's support; NaN is counted and treated as ``-inf``.
LogProb = Callable[[NDArray[np.float64]], Any]
#: ``progress_callback(iteration, total)``, called at every ~10 % checkpoint.
ProgressCallback = Callable[[int, int], None]


class ChainFileError(InputError, ValueError):
    """A chain file that cannot be used as asked; the message names the file."""


@dataclass(frozen=True)
class SamplerConfig:
    """Settings of one ensemble run.

    walkers:           ensemble size; even and at least ``2 * ndim``
                       (checked by :meth:`validate_for`, which knows ``ndim``).
    steps:             total iterations wanted in the file (a resumed run only adds
                       the missing ones; a file is never truncated).
    seed:              seeds the initial ball and the sampler's random stream.
    init_scale:        walkers start at ``centre + init_scale * scale * N(0, I)``.
    min_tau_multiple:  the run-length rule: a chain shorter than this many
                       autocorrelation times is flagged (Sokal 1997 suggests ~50).
    thin_rule:         ``"half_tau"``: keep every ``max(1, floor(tau_max / 2))``-th step.
    progress:          print a line per ~10 % on stderr.
    """

    walkers: int = 32
    steps: int = 2000
    seed: int = 0
    init_scale: float = 1e-3
    min_tau_multiple: float = 50.0
    thin_rule: str = "half_tau"
    progress: bool = True

    def __post_init__(self) -> None:
        for name in ("walkers", "steps", "seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise ValueError(f"SamplerConfig.{name} must be an int, got {v!r}")
        if self.walkers < 2 or self.walkers % 2:
            raise ValueError(f"SamplerConfig.walkers must be an even number >= 2, got {self.walkers}")
        if self.steps < 1:
            raise ValueError(f"SamplerConfig.steps must be >= 1, got {self.steps}")
        if self.seed < 0:
            raise ValueError(f"SamplerConfig.seed must be >= 0, got {self.seed}")
        for name in ("init_scale", "min_tau_multiple"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) \
                    or not math.isfinite(v) or v <= 0:
                raise ValueError(f"SamplerConfig.{name} must be a finite number > 0, got {v!r}")
        if self.thin_rule not in THIN_RULES:
            raise ValueError(f"SamplerConfig.thin_rule must be one of {THIN_RULES}, got {self.thin_rule!r}")
        if not isinstance(self.progress, bool):
            raise ValueError(f"SamplerConfig.progress must be a bool, got {self.progress!r}")

    def validate_for(self, ndim: int) -> None:
        """Raise ValueError unless this ensemble suits an ``ndim``-dimensional target."""
        if ndim < 1:
            raise ValueError(f"the target needs at least one dimension, got ndim={ndim}")
        if self.walkers < 2 * ndim:
            raise ValueError(
                f"SamplerConfig.walkers={self.walkers} is too small for ndim={ndim}: "
                f"the stretch move needs at least 2 * ndim = {2 * ndim} walkers")


@dataclass(frozen=True, eq=False)
class SamplerRun:
    """A chain as stored in its HDF5 file (arrays are read-only).

    chain:               (iterations, walkers, ndim) positions.
    log_prob:            (iterations, walkers) log-probabilities of ``chain``.
    acceptance_fraction: (walkers,) accepted proposals / iterations.
    resumed_from:        iteration the latest call started at (0: a fresh run;
                         ``== iterations`` when there was nothing left to do).
    elapsed_s, n_log_prob_evals, nan_count: cumulative over all calls that wrote the
                         file, as flushed at their last checkpoint (a killed call
                         loses what it counted since its last ~10 % checkpoint).
                         ``n_log_prob_evals`` counts points, not calls.
    """

    path: Path
    names: tuple[str, ...]
    chain: NDArray[np.float64]
    log_prob: NDArray[np.float64]
    acceptance_fraction: NDArray[np.float64]
    iterations: int
    resumed_from: int
    elapsed_s: float
    n_log_prob_evals: int
    nan_count: int
    seed: int = 0

    @property
    def walkers(self) -> int:
        return int(self.chain.shape[1])

    @property
    def ndim(self) -> int:
        return int(self.chain.shape[2])


class _CountingLogProb:
    """Wraps the user's log-probability: NaN -> -inf (counted), +inf and bad shapes raise."""

    def __init__(self, fn: LogProb, vectorize: bool, ndim: int) -> None:
        self.fn = fn
        self.vectorize = vectorize
        self.ndim = ndim
        self.n_evals = 0
        self.nan_count = 0

    def _clean(self, lp: NDArray[np.float64]) -> NDArray[np.float64]:
        nan = np.isnan(lp)
        if nan.any():
            self.nan_count += int(nan.sum())
            lp = np.where(nan, -np.inf, lp)
        if np.any(lp == np.inf):
            raise ValueError("log_prob returned +inf; a log-probability must be finite or -inf")
        return lp

    def __call__(self, x: NDArray[np.float64]) -> NDArray[np.float64] | float:
        if self.vectorize:
            n = x.shape[0]
            lp = np.asarray(self.fn(x), dtype=np.float64)
            if lp.shape != (n,):
                raise ValueError(f"log_prob with vectorize=True must map ({n}, {self.ndim}) "
                                 f"to ({n},), got shape {lp.shape}")
            self.n_evals += n
            return self._clean(lp)
        lp = np.asarray(self.fn(x), dtype=np.float64)
        if lp.shape not in ((), (1,)):
            raise ValueError(f"log_prob with vectorize=False must return a float, got shape {lp.shape}")
        self.n_evals += 1
        return float(self._clean(lp.reshape(1))[0])

    def batch(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """(n, ndim) -> (n,), whatever ``vectorize`` is."""
        if self.vectorize:
            return np.asarray(self(x), dtype=np.float64)
        return np.array([self(row) for row in x], dtype=np.float64)


def _resolve_names(names: Sequence[str] | None, ndim: int) -> tuple[str, ...]:
    if names is None:
        return tuple(f"theta_{i}" for i in range(ndim))
    out = tuple(names)
    if len(out) != ndim:
        raise ValueError(f"names has {len(out)} entries but the target has ndim={ndim}")
    for n in out:
        if not isinstance(n, str) or not n or "/" in n:
            raise ValueError(f"parameter names must be non-empty strings without '/', got {n!r}")
    if len(set(out)) != len(out):
        raise ValueError(f"parameter names must be unique, got {list(out)}")
    return out


def _vector(x: ArrayLike, ndim: int | None, what: str) -> NDArray[np.float64]:
    a = np.asarray(x, dtype=np.float64)
    if ndim is not None:
        a = np.broadcast_to(a, (ndim,)).copy()
    if a.ndim != 1 or a.size == 0:
        raise ValueError(f"{what} must be a non-empty 1-D vector, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what} must be finite")
    return a


def _read_state(path: Path) -> tuple[int, dict[str, Any]]:
    """(stored iterations, root attrs) of an existing chain file; (0, {}) if absent."""
    if not path.exists():
        return 0, {}
    if not h5py.is_hdf5(path):
        raise ChainFileError("exists and is not an HDF5 file; refusing to overwrite it", path)
    try:
        with h5py.File(path, "r") as f:
            attrs = dict(f.attrs)
            g = _chain_group(f)
            it = int(f[g].attrs.get("iteration", 0)) if g is not None else 0
    except (OSError, KeyError) as e:
        raise ChainFileError(f"cannot read the chain file ({e}); move it away to start over", path) from e
    return it, attrs


def _damage(path: Path) -> str | None:
    """Why the stored chain of an existing ahs chain file cannot be read back, or None.

    A kill during a step's write (emcee rewrites the random state's attributes every
    step) can leave HDF5's metadata inconsistent, e.g. "Expected global heap object
    size does not match" on reading an attribute; the root attributes usually survive.
    Reads every attribute of the chain's group, the last stored row and ``accepted``.
    """
    try:
        with h5py.File(path, "r") as f:
            g = _chain_group(f)
            if g is None:
                return None
            grp = f[g]
            for k in list(grp.attrs):
                grp.attrs[k]
            it = int(grp.attrs.get("iteration", 0))
            if it > 0:
                np.asarray(grp["chain"][it - 1])
                np.asarray(grp["log_prob"][it - 1])
            np.asarray(grp["accepted"][...])
    except (OSError, KeyError, ValueError, RuntimeError) as e:
        return f"{type(e).__name__}: {e}"
    return None


def _chain_group(f: h5py.File) -> str | None:
    """The name of the group holding the chain in an open file (``"mcmc"``, or the
    legacy ``"chain"``), or None if it has neither."""
    for name in (GROUP, *LEGACY_GROUPS):
        if isinstance(f.get(name), h5py.Group):
            return name
    return None


def _migrate_legacy_group(path: Path) -> None:
    """Rename an earlier version's ``"chain"`` group to ``"mcmc"`` before writing to it
    (an HDF5 link rename: the datasets and emcee's attributes are kept as they are)."""
    if not path.exists():
        return
    with h5py.File(path, "r") as f:
        g = _chain_group(f)
    if g is not None and g != GROUP:
        with h5py.File(path, "a") as f:
            f.move(g, GROUP)


def _check_resumable(path: Path, attrs: dict[str, Any], want: dict[str, Any]) -> None:
    if int(attrs.get("ahs_infer_format", 0)) != FORMAT_VERSION:
        raise ChainFileError("holds a chain that was not written by ahs.infer.run_sampler "
                             f"(format {FORMAT_VERSION}); refusing to resume it", path)
    stored = {"walkers": int(attrs["walkers"]), "ndim": int(attrs["ndim"]),
              "names": tuple(json.loads(str(attrs["names"]))), "seed": int(attrs["seed"])}
    diff = [f"{k}: stored {stored[k]!r}, requested {want[k]!r}" for k in stored if stored[k] != want[k]]
    if diff:
        raise ChainFileError("cannot resume: the stored chain differs from the request ("
                             + "; ".join(diff) + "); use another backend_path or delete the file",
                             path)


def _initial_state(wrapped: _CountingLogProb, centre: NDArray[np.float64],
                   scale: NDArray[np.float64], config: SamplerConfig) -> emcee.State:
    ball_ss, move_ss = np.random.SeedSequence(config.seed).spawn(2)
    rng = np.random.default_rng(ball_ss)
    spread = config.init_scale * scale
    coords = centre + spread * rng.standard_normal((config.walkers, centre.size))
    lp = wrapped.batch(coords)
    for _ in range(_MAX_INIT_REDRAWS):
        bad = ~np.isfinite(lp)
        if not bad.any():
            break
        coords[bad] = centre + spread * rng.standard_normal((int(bad.sum()), centre.size))
        lp[bad] = wrapped.batch(coords[bad])
    else:
        raise ValueError(f"log_prob is -inf (or NaN) at {int((~np.isfinite(lp)).sum())} of "
                         f"{config.walkers} initial walkers after {_MAX_INIT_REDRAWS} redraws; "
                         "put the centre inside the prior's support or lower init_scale")
    mover = np.random.RandomState(np.random.MT19937(move_ss))
    return emcee.State(coords, log_prob=lp, random_state=mover.get_state())


def run_sampler(
    log_prob: LogProb,
    centre: ArrayLike,
    scale: ArrayLike,
    config: SamplerConfig,
    backend_path: str | Path,
    names: Sequence[str] | None = None,
    vectorize: bool = True,
    progress_callback: ProgressCallback | None = None,
) -> SamplerRun:
    """Run (or resume) an ensemble chain of ``config.steps`` iterations into ``backend_path``.

    log_prob: see :data:`LogProb`; with ``vectorize=True`` it gets (n, ndim) and
        returns (n,).  NaN is treated as ``-inf`` and counted (``SamplerRun.nan_count``,
        plus a RuntimeWarning); ``+inf`` raises.
    centre: (ndim,) centre of the initial ball (e.g. the MAP / LM fit).
    scale: (ndim,) or scalar per-dimension scale (e.g. Laplace standard deviations);
        the ball's standard deviation is ``config.init_scale * scale``.
    backend_path: HDF5 file.  If it already holds iterations the run is resumed from
        the last stored sample (``centre``/``scale`` are then unused), running only
        ``config.steps - iterations`` more steps (none if already complete).  A file
        whose walkers, ndim, names or seed differ is refused with a ChainFileError
        (a ValueError) naming the file.
    progress_callback: called as ``(iteration, config.steps)`` at every ~10 %
        checkpoint; when given it replaces the stderr lines.  Nothing is printed when
        ``config.progress`` is False.

    Returns the whole stored chain (:func:`load_chain`) with ``resumed_from`` set.
    """
    centre_v = _vector(centre, None, "centre")
    ndim = centre_v.size
    scale_v = _vector(scale, ndim, "scale")
    if np.any(scale_v <= 0):
        raise ValueError("scale must be > 0 in every dimension")
    config.validate_for(ndim)
    names_t = _resolve_names(names, ndim)
    path = Path(backend_path)
    path.parent.mkdir(parents=True, exist_ok=True)

    start, attrs = _read_state(path)
    want = {"walkers": config.walkers, "ndim": ndim, "names": names_t, "seed": config.seed}
    if start > 0:
        _check_resumable(path, attrs, want)
        why = _damage(path)
        if why is not None:
            # Our own chain (the checks above read its root attributes), damaged by a
            # kill mid-write: kept beside, and sampling starts again from the same seed,
            # which gives the same steps (the initial ball and the moves derive from it).
            kept = path.with_name(path.name + ".damaged")
            os.replace(path, kept)
            warnings.warn(f"{path}: the stored chain cannot be read back ({why}), probably after a kill "
                          f"during a step's write; kept as {kept.name}, sampling starts again from seed "
                          f"{config.seed} (the same steps)", stacklevel=2)
            start, attrs = 0, {}
    _migrate_legacy_group(path)  # after the checks: a refused file is left untouched
    backend = emcee.backends.HDFBackend(str(path), name=GROUP)
    if start > 0:
        prior = (float(attrs.get("elapsed_s", 0.0)), int(attrs.get("n_log_prob_evals", 0)),
                 int(attrs.get("nan_count", 0)))
    else:
        backend.reset(config.walkers, ndim)
        prior = (0.0, 0, 0)
        with h5py.File(path, "a") as f:
            f.attrs.update({
                "ahs_infer_format": FORMAT_VERSION, "walkers": config.walkers, "ndim": ndim,
                "seed": config.seed, "names": json.dumps(list(names_t)),
                "init_scale": float(config.init_scale), "centre": centre_v, "scale": scale_v,
                "emcee_version": emcee.__version__})
    with h5py.File(path, "a") as f:
        f.attrs.update({"steps": config.steps, "config": json.dumps(asdict(config)),
                        "resumed_from": start})

    remaining = config.steps - start
    if remaining <= 0:
        return load_chain(path)

    wrapped = _CountingLogProb(log_prob, vectorize, ndim)
    t0 = time.perf_counter()

    def flush() -> None:
        with h5py.File(path, "a") as f:
            f.attrs.update({"elapsed_s": prior[0] + time.perf_counter() - t0,
                            "n_log_prob_evals": prior[1] + wrapped.n_evals,
                            "nan_count": prior[2] + wrapped.nan_count})

    sampler = emcee.EnsembleSampler(config.walkers, ndim, wrapped, vectorize=vectorize,
                                    backend=backend)
    if start > 0:
        initial = backend.get_last_sample()  # coords, log_prob and the saved random state
        if config.progress and progress_callback is None:
            progress.say(f"[ahs.infer] {path.name}: resuming at iteration {start}/{config.steps}")
    else:
        initial = _initial_state(wrapped, centre_v, scale_v, config)

    every = max(1, math.ceil(config.steps / 10))
    # On a terminal a live bar (steps, acceptance, time left); the ~10 % checkpoint
    # lines where there is none (a log file), or at -v.
    live = progress.bar(config.steps, f"ahs sample {path.parent.name}", unit="step", initial=start) \
        if config.progress and progress_callback is None else None
    say = progress.detail if live is not None and live.shown else progress.say
    try:
        for i, _state in enumerate(sampler.sample(initial, iterations=remaining, progress=False,
                                                  skip_initial_state_check=start > 0), 1):
            it = start + i
            if live is not None and (i % 10 == 0 or it == config.steps):
                live.update(10 if i % 10 == 0 else i % 10,
                            acceptance=f"{float(np.mean(sampler.acceptance_fraction)):.2f}")
            if it % every == 0 or it == config.steps:
                flush()
                if progress_callback is not None:
                    progress_callback(it, config.steps)
                elif config.progress:
                    dt = time.perf_counter() - t0
                    say(f"[ahs.infer] {path.name}: iteration {it}/{config.steps} "
                        f"({100 * it / config.steps:.0f}%), acceptance "
                        f"{float(np.mean(sampler.acceptance_fraction)):.2f}, "
                        f"{i / dt if dt > 0 else float('inf'):.1f} it/s")
    finally:
        flush()
        if live is not None:
            live.close()
    if wrapped.nan_count:
        warnings.warn(f"log_prob returned NaN at {wrapped.nan_count} of {wrapped.n_evals} points "
                      f"in this run of {path}; they were treated as -inf", RuntimeWarning,
                      stacklevel=2)
    return load_chain(path)


def _readonly(a: NDArray[Any]) -> NDArray[Any]:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


def load_chain(path: str | Path) -> SamplerRun:
    """Read a chain file written by :func:`run_sampler` (read-only; the group
    ``"mcmc"``, or ``"chain"`` in files of earlier versions).

    Raises ChainFileError (a ValueError) if the file is missing, unreadable or holds
    no iterations.
    """
    path = Path(path)
    it, attrs = _read_state(path)
    if not path.exists():
        raise ChainFileError("no such chain file", path)
    if it <= 0:
        raise ChainFileError("holds no stored iterations", path)
    with h5py.File(path, "r") as f:
        g = f[_chain_group(f)]
        chain = np.asarray(g["chain"][:it], dtype=np.float64)
        lp = np.asarray(g["log_prob"][:it], dtype=np.float64)
        accepted = np.asarray(g["accepted"][...], dtype=np.float64)
    ndim = chain.shape[2]
    names = (tuple(json.loads(str(attrs["names"]))) if "names" in attrs
             else _resolve_names(None, ndim))
    return SamplerRun(
        path=path, names=names, chain=_readonly(chain), log_prob=_readonly(lp),
        acceptance_fraction=_readonly(accepted / it), iterations=it,
        resumed_from=int(attrs.get("resumed_from", 0)),
        elapsed_s=float(attrs.get("elapsed_s", 0.0)),
        n_log_prob_evals=int(attrs.get("n_log_prob_evals", 0)),
        nan_count=int(attrs.get("nan_count", 0)), seed=int(attrs.get("seed", 0)))
