"""Masks and overlays as images (``ahs segment --out``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt
from PIL import Image

from ahs.io.sequence import Sequence

__all__ = ["save_masks", "overlay_image", "write_mask", "read_mask"]


def save_masks(seq: Sequence, masks: npt.ArrayLike, out_dir: str | Path, force: bool = False) -> list[Path]:
    """Write ``<stem>_mask.png`` (8-bit, 255 = hand) and ``<stem>_overlay.png`` (depth in
    grey, near = bright, hand tinted red) for each frame; returns the overlay paths.

    ``out_dir`` is written as a whole, atomically: it must be new or empty, or an
    earlier mask folder (replaced only with ``force``), and never the sequence or a
    folder holding or inside it (:func:`ahs.io.outputs.check_output`).
    """
    from ahs.io.atomic import atomic_dir
    from ahs.io.outputs import check_output

    m = np.asarray(masks, dtype=bool)
    if m.shape != seq.raw.shape:
        raise ValueError(f"masks {m.shape} do not match the sequence {seq.raw.shape}")
    out = Path(out_dir)
    check_output(out, "masks", force, inputs=(seq.path,))
    names = []
    with atomic_dir(out, kind="masks") as tmp:
        for i, stem in enumerate(seq.stems):
            write_mask(tmp / f"{stem}_mask.png", m[i])
            Image.fromarray(overlay_image(seq.depth(i), m[i])).save(tmp / f"{stem}_overlay.png", format="PNG")
            names.append(out / f"{stem}_overlay.png")
    return names


def write_mask(path: str | Path, mask: npt.ArrayLike) -> None:
    """A hand mask (H, W) bool as an 8-bit PNG, 255 = hand (``ahs segment``'s and a fit's
    ``masks/``)."""
    Image.fromarray(np.asarray(mask, dtype=bool).astype(np.uint8) * 255).save(path, format="PNG")


def read_mask(path: str | Path) -> np.ndarray:
    """(H, W) bool: a mask written by :func:`write_mask` (any grey PNG: >= 128 is hand)."""
    with Image.open(path) as im:
        return np.asarray(im.convert("L")) >= 128


def overlay_image(depth: npt.ArrayLike, mask: npt.ArrayLike) -> np.ndarray:
    """(H, W, 3) uint8: depth as grey (near bright, no measurement black), mask in red."""
    z = np.asarray(depth, dtype=np.float64)
    m = np.asarray(mask, dtype=bool)
    valid = z > 0
    g = np.zeros(z.shape)
    if valid.any():
        lo, hi = np.percentile(z[valid], [1, 99])
        g = np.clip(1 - (z - lo) / max(hi - lo, 1e-6), 0, 1) * 0.8 + 0.2
        g[~valid] = 0
    rgb = np.repeat((g * 255)[..., None], 3, axis=-1)
    rgb[m] = rgb[m] * np.array([0.4, 0.15, 0.15]) + np.array([153.0, 0.0, 0.0])
    return rgb.astype(np.uint8)
