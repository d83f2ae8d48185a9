"""Choose the Mitsuba variant once per process.

Mitsuba's variant is process-global and every Dr.Jit array type depends on it, so the
project picks it in one place: ``llvm_ad_rgb`` (CPU, differentiable) by default,
``cuda_ad_rgb`` when asked for (argument, or the environment variable ``AHS_VARIANT``)
and a CUDA device is present.  Asking for a different variant after one was chosen is
an error rather than a silent switch, because arrays created under the first variant
would no longer be valid.

Dr.Jit 1.5's CPU backend needs LLVM >= 16 (see FACTS.md); on Debian 12 install
``libllvm19`` (or point ``DRJIT_LIBLLVM_PATH`` at a recent ``libLLVM.so``).
"""

from __future__ import annotations

import os
import threading

from ahs.errors import InputError

ENV_VAR = "AHS_VARIANT"
DEFAULT = "llvm_ad_rgb"
#: Accepted spellings -> Mitsuba variant.
ALIASES = {
    "llvm": "llvm_ad_rgb", "cpu": "llvm_ad_rgb", "llvm_ad_rgb": "llvm_ad_rgb",
    "cuda": "cuda_ad_rgb", "gpu": "cuda_ad_rgb", "cuda_ad_rgb": "cuda_ad_rgb",
}

_lock = threading.Lock()
_chosen: str | None = None


def resolve_variant_name(requested: str | None = None) -> str:
    """Map an argument / ``$AHS_VARIANT`` / the default to a Mitsuba variant name.

    Raises:
        InputError: an unknown name.
    """
    source = "argument"
    if requested is None:
        requested = os.environ.get(ENV_VAR) or None
        source = f"${ENV_VAR}"
    if requested is None:
        return DEFAULT
    key = requested.strip().lower()
    if key not in ALIASES:
        raise InputError(f"unknown Mitsuba variant {requested!r} (from {source}); "
                         f"use one of: llvm (CPU, default), cuda (GPU)")
    return ALIASES[key]


def ensure_variant(requested: str | None = None) -> str:
    """Set the Mitsuba variant on first call; later calls check for agreement.

    Args:
        requested: "llvm" / "cuda" / a full variant name, or None for ``$AHS_VARIANT``
            or the default ``llvm_ad_rgb``.  After the first call, None means "whatever
            was chosen".
    Returns:
        the active variant name.
    Raises:
        InputError: unknown name, CUDA asked for without a usable GPU, or a request
            that contradicts the variant already chosen in this process.
    """
    global _chosen
    with _lock:
        if _chosen is not None:
            if requested is not None and resolve_variant_name(requested) != _chosen:
                raise InputError(f"Mitsuba variant {_chosen!r} is already active in this "
                                 f"process; cannot switch to {requested!r}")
            return _chosen
        name = resolve_variant_name(requested)
        import drjit as dr
        import mitsuba as mi

        if name not in mi.variants():
            raise InputError(f"Mitsuba variant {name!r} is not compiled into this "
                             f"Mitsuba build (available: {', '.join(mi.variants())})")
        backend = dr.JitBackend.CUDA if name.startswith("cuda") else dr.JitBackend.LLVM
        if not dr.has_backend(backend):
            what = ("no CUDA GPU/driver is available" if backend == dr.JitBackend.CUDA
                    else "Dr.Jit found no usable LLVM (install libllvm19 or set "
                         "DRJIT_LIBLLVM_PATH)")
            raise InputError(f"Mitsuba variant {name!r} was requested but {what}; "
                             f"unset {ENV_VAR} or set it to 'llvm' to use the CPU")
        if backend == dr.JitBackend.LLVM:
            check_llvm(tuple(dr.detail.llvm_version()))
        current = mi.variant()
        if current is not None and current != name:
            # Someone set a variant outside this module (e.g. a notebook); respect it
            # only if it is the one we would choose.
            raise InputError(f"Mitsuba variant {current!r} was set outside ahs; "
                             f"ahs needs {name!r} (set {ENV_VAR} accordingly)")
        mi.set_variant(name)
        _chosen = name
        return name


#: The oldest LLVM Dr.Jit 1.5's CPU backend works with (FACTS.md: with 15, every kernel
#: with a min or max aborts the whole process, with no Python exception to catch).
MIN_LLVM = 16


def check_llvm(version: tuple[int, ...]) -> None:
    """One line (InputError) when the LLVM that Dr.Jit loaded is older than
    :data:`MIN_LLVM`, saying how to get a newer one, before any kernel can abort."""
    if version and version[0] < MIN_LLVM:
        raise InputError(
            f"Dr.Jit loaded LLVM {'.'.join(map(str, version))}, and its CPU backend needs LLVM >= {MIN_LLVM} "
            "(older ones abort the process): install a newer one (Debian: apt-get install libllvm19; "
            "scripts/setup.sh does it) or set DRJIT_LIBLLVM_PATH to its libLLVM.so")


def active_variant() -> str | None:
    """The variant chosen by :func:`ensure_variant`, or None before the first call."""
    return _chosen
