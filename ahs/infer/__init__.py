"""MCMC over the shape posterior: emcee ensemble sampling into a resumable HDF5 chain
(:mod:`ahs.infer.sampler`) and its diagnostics, summary and ArviZ export
(:mod:`ahs.infer.diagnostics`).

References: Foreman-Mackey et al. 2013 (emcee), Goodman & Weare 2010 (affine-invariant
ensemble sampler), Sokal 1997 (integrated autocorrelation time, the 50 tau rule),
Vehtari et al. 2021 (rank-normalised split R-hat and ESS).
"""

from __future__ import annotations

from ahs.infer.diagnostics import (
    AutocorrTime,
    Diagnostics,
    diagnose,
    integrated_autocorr_time,
    posterior_samples,
    summary,
    to_inference_data,
    write_netcdf,
)
from ahs.infer.sampler import ChainFileError, SamplerConfig, SamplerRun, load_chain, run_sampler

__all__ = [
    "AutocorrTime",
    "ChainFileError",
    "Diagnostics",
    "SamplerConfig",
    "SamplerRun",
    "diagnose",
    "integrated_autocorr_time",
    "load_chain",
    "posterior_samples",
    "run_sampler",
    "summary",
    "to_inference_data",
    "write_netcdf",
]
