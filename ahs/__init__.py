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

from ahs.version import __version__

__all__ = ["__version__", "fit_sequence", "fit_depth", "read_fit", "read_sequence", "sample_posterior",
           "simulate_sequence", "run_and_report", "load_hand", "FitResult", "Sequence", "HandModel", "Intrinsics"]


def __getattr__(name: str):
    if name in __all__ and name != "__version__":
        from ahs import api

        return getattr(api, name)
    raise AttributeError(f"module 'ahs' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
