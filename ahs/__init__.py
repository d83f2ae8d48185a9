"""ahs: analysis-by-synthesis hand modelling from monocular depth sequences.

Reproduces and extends Taylor et al., "User-Specific Hand Modeling from Monocular
Depth Sequences" (CVPR 2014): a rigged Loop-subdivision hand model, fitted to depth
by correspondence-based Levenberg-Marquardt and by differentiable render-and-compare,
with a posterior over the shape.

The Python API (:mod:`ahs.api`) is importable from here: :func:`fit_sequence`,
:func:`fit_depth` (arrays in), :func:`read_fit`, :func:`read_sequence`,
:func:`sample_posterior`, :func:`simulate_sequence`, :func:`run_and_report` (``ahs
run``), :func:`load_hand`.  They load on first use, so ``import ahs`` stays light.
"""

import os as _os

# OpenBLAS's idle worker threads spin for about 2^28 cycles (~0.1 s) after each
# threaded call before they sleep.  On two cores that spin takes a core from the next
# parallel step: measured in the render refinement, a BVH build right after the
# solve's two-thread Cholesky took 24-33 ms against 12 ms; with a short timeout
# (2^4 cycles) it is 12 ms and the Cholesky keeps its two threads.  OpenBLAS reads
# the variable when it loads, so this acts when ``ahs`` is imported before numpy (the
# CLI, and the processes it starts, which inherit it); a value the user set is kept.
_os.environ.setdefault("OPENBLAS_THREAD_TIMEOUT", "4")
del _os

from ahs.version import __version__  # noqa: E402

__all__ = ["__version__", "fit_sequence", "fit_depth", "read_fit", "read_sequence", "sample_posterior",
           "simulate_sequence", "run_and_report", "load_hand", "FitResult", "Sequence", "HandModel", "Intrinsics"]


def __getattr__(name: str):
    if name in __all__ and name != "__version__":
        from ahs import api

        return getattr(api, name)
    raise AttributeError(f"module 'ahs' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
