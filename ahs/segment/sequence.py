"""Every frame of a sequence segmented, with its sidecar's overrides applied."""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

from ahs.errors import InputError
from ahs.io.sequence import Sequence
from ahs.segment.frame import segment_frame
from ahs.segment.params import SIDECAR, RegionInfo, SegmentParams
from ahs.segment.sidecar import load_overrides, params_for

__all__ = ["segment_frames", "segment_sequence", "no_hand_summary"]


def segment_frames(seq: Sequence, params: SegmentParams | None = None,
                   mapper: Callable[[Callable[[int], Any], list[int]], list[Any]] | None = None,
                   ) -> tuple[np.ndarray, list[RegionInfo | None], dict[str, str]]:
    """Segment every frame of ``seq`` (with ``SEQ/segment.json`` overrides applied),
    going on past frames without a hand.

    ``mapper(fn, indices)`` runs the per-frame work (frames are independent), e.g.
    :func:`ahs.fit.forked.split_map`; by default one after the other.

    Returns:
        masks (N, H, W) bool (empty for a frame without a hand), the
        :class:`RegionInfo` of each frame (None without a hand), and per stem of a
        frame without a hand, why (the message without the file name).
    Raises:
        InputError: a malformed sidecar (naming ``segment.json``).
    """
    base = params or SegmentParams()
    glob_o, per_frame = load_overrides(seq.path)
    sidecar = seq.path / SIDECAR
    unknown = sorted(set(per_frame) - set(seq.stems) - {s for s, _ in seq.skipped})
    if unknown:
        raise InputError(f"'frames' names stems that are not in the sequence: {unknown[:5]}",
                         sidecar)
    p_all = params_for(base, glob_o, sidecar)
    ps = [params_for(p_all, per_frame[stem], sidecar, f"frames.{stem}.") if stem in per_frame else p_all
          for stem in seq.stems]

    def one(i: int) -> tuple[np.ndarray | None, RegionInfo | None, str | None]:
        try:
            m, info = segment_frame(seq.depth(i), seq.intrinsics, ps[i], seq.frame_path(i))
            return m, info, None
        except InputError as exc:  # segment_frame's only InputError: no hand found
            return None, None, str(exc).removeprefix(f"{exc.path}: ")

    run = mapper or (lambda fn, items: [fn(x) for x in items])
    masks = np.zeros((len(seq),) + seq.raw.shape[1:], dtype=bool)
    infos: list[RegionInfo | None] = []
    failed: dict[str, str] = {}
    for i, (m, info, why) in enumerate(run(one, list(range(len(seq))))):
        if why is None:
            masks[i] = m
        else:
            failed[seq.stems[i]] = why
        infos.append(info)
    return masks, infos, failed


def segment_sequence(seq: Sequence, params: SegmentParams | None = None,
                     return_info: bool = False) -> Any:
    """Segment every frame of ``seq`` (with ``SEQ/segment.json`` overrides applied).

    Every frame must have a hand (the masks are of all frames); use
    :func:`segment_frames` to go on past frames without one.

    Returns:
        masks (N, H, W) bool, or (masks, [RegionInfo] * N) with ``return_info``.
    Raises:
        InputError: "SEQ: no hand found in any frame (...)" when no frame has a hand,
            "<frame file>: no hand found (...)" for the first frame without one when
            others have one, or a malformed sidecar (naming ``segment.json``).
    """
    masks, infos, failed = segment_frames(seq, params)
    if failed and len(failed) == len(seq):
        raise InputError(f"no hand found in any frame ({no_hand_summary(seq, failed)})",
                         seq.path)
    for i, stem in enumerate(seq.stems):
        if stem in failed:
            raise InputError(failed[stem], seq.frame_path(i))
    return (masks, infos) if return_info else masks


def no_hand_summary(seq: Sequence, failed: dict[str, str], n: int = 2) -> str:
    """``"1.png: <why>; 2.png: <why>; ... (N frames)"`` for the first ``n`` frames of
    ``failed`` (stem -> "no hand found (why)", as from :func:`segment_frames`)."""
    def why(reason: str) -> str:
        r = reason.removeprefix("no hand found").lstrip(": ")
        return (r[1:-1] if r.startswith("(") and r.endswith(")") else r) or reason

    items = [f"{seq.frame_path(i).name}: {why(failed[s])}" for i, s in enumerate(seq.stems)
             if s in failed]
    more = f"; ... ({len(items)} frames)" if len(items) > n else ""
    return "; ".join(items[:n]) + more
