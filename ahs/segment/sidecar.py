"""``SEQ/segment.json``: per-sequence and per-frame overrides of :class:`SegmentParams`
(the format is in :mod:`ahs.segment.frame`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ahs.config import from_dict, to_dict
from ahs.errors import InputError
from ahs.segment.params import SIDECAR, SegmentParams

__all__ = ["load_overrides", "params_for"]


def load_overrides(seq_path: str | Path) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
    """Read ``SEQ/segment.json`` if present: (global overrides, per-stem overrides).

    Raises:
        InputError: not JSON, or not an object of objects (naming the file); keys and
            values are checked when applied (:func:`params_for`).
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
    return d, frames


def params_for(base: SegmentParams, overrides: dict[str, Any], path: str | Path,
               prefix: str = "") -> SegmentParams:
    """``base`` with sidecar ``overrides`` applied, through :func:`ahs.config.from_dict`
    like every other configuration (an InputError naming ``path`` and the key if
    invalid; ``prefix`` dots the key, e.g. ``"frames.a2."``)."""
    return from_dict(SegmentParams, to_dict(base) | dict(overrides), where=str(path), prefix=prefix)
