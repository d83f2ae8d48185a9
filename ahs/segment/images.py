"""Masks and overlays as images (``ahs segment --out``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt
from PIL import Image

from ahs.io.sequence import Sequence

__all__ = ["save_masks", "overlay_image"]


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
            Image.fromarray((m[i] * 255).astype(np.uint8)).save(tmp / f"{stem}_mask.png", format="PNG")
            Image.fromarray(overlay_image(seq.depth(i), m[i])).save(tmp / f"{stem}_overlay.png", format="PNG")
            names.append(out / f"{stem}_overlay.png")
    return names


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
