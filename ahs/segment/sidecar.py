"""``SEQ/segment.json``: per-sequence and per-frame overrides of :class:`SegmentParams`
(the format is in :mod:`ahs.segment.frame`)."""

from __future__ import annotations

import json
from dataclasses import fields, replace
from pathlib import Path
from typing import Any

from ahs.errors import InputError
from ahs.segment.params import SIDECAR, SegmentParams

__all__ = ["load_overrides", "params_for"]


def load_overrides(seq_path: str | Path) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
    """Read ``SEQ/segment.json`` if present: (global overrides, per-stem overrides).

    Raises:
        InputError: not JSON, unknown keys, or invalid values (naming the file).
    """
    path = Path(seq_path) / SIDECAR
    if not path.exists():
        return {}, {}
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"not valid JSON ({exc})", path) from None
    if not isinstance(d, dict):
        raise InputError("expected a JSON object", path)
    frames = d.pop("frames", {})
    if not isinstance(frames, dict) or not all(isinstance(v, dict) for v in frames.values()):
        raise InputError("'frames' must map frame stems to objects", path)
    _check_override_keys(d, path)
    for stem, o in frames.items():
        _check_override_keys(o, path, stem)
    return d, frames


_BOOL_KEYS = ("cut_wrist", "remove_planes")


def params_for(base: SegmentParams, overrides: dict[str, Any], path: str | Path) -> SegmentParams:
    """``base`` with sidecar ``overrides`` applied (InputError naming ``path`` if invalid)."""
    kw = {}
    for k, v in overrides.items():
        if k in ("depth_range_m", "wrist_search_m"):
            v = _num_list(v, 2, k, path)
        elif k == "box":
            v = tuple(int(x) for x in _num_list(v, 4, k, path))
        elif k in _BOOL_KEYS:
            if not isinstance(v, bool):
                raise InputError(f"{k} must be true or false", path)
        else:
            v = _num_list([v], 1, k, path)[0]
        kw[k] = v
    try:
        return replace(base, **kw)
    except ValueError as exc:
        raise InputError(str(exc), path) from None




def _check_override_keys(d: dict[str, Any], path: Path, stem: str | None = None) -> None:
    allowed = {f.name for f in fields(SegmentParams)}
    bad = sorted(set(d) - allowed)
    if bad:
        where = f" for frame {stem!r}" if stem else ""
        raise InputError(f"unknown key(s) {bad}{where}; allowed: {sorted(allowed)}", path)


def _num_list(v: Any, n: int, key: str, path: str | Path) -> tuple[float, ...]:
    if not isinstance(v, (list, tuple)) or len(v) != n or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
        raise InputError(f"{key} must be {'a number' if n == 1 else f'a list of {n} numbers'}, "
                         f"got {v!r}", path)
    return tuple(float(x) for x in v)
