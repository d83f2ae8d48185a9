"""From a depth sequence to what a fitter sees (:class:`~ahs.fit.types.FitData`).

Per frame:

1. **Segment** the hand (:func:`ahs.segment.segment_frames`, or masks given by the
   caller).  A frame in which the segmenter finds no hand is skipped, not fatal.
2. **Back-project** every hand pixel with a measurement (camera frame, metres): these
   are ``all_points``, the data of the E_d2m metric.
3. **Normals** from the depth image (:func:`ahs.imaging.camera.normals_from_depth`,
   central differences, facing the camera); hand pixels without a valid normal (at
   silhouettes and depth discontinuities) are left out of the fit's subsample.
4. **Subsample** to ``n_points`` with a seeded voxel grid: the voxel size is found by
   bisection so that about ``n_points`` voxels are occupied, and each voxel keeps the
   point nearest its centre; the grid's origin is offset at random (seeded), so the
   seed changes the sample.  The sample is thus even over the 3D surface (not over pixels,
   which over-represent the parts nearest the camera) and reproducible for the seed.
   When the grid gives more points than asked, a seeded random subset is kept; when
   fewer (small or thin clouds), the remaining places are filled by a seeded draw
   from the unused points.
5. **Degenerate frames** (fewer than ``min_points`` hand points with normals) are
   skipped with a warning and listed in ``FitData.skipped``, as are frames without a
   hand and those the reader left out (no usable depth, :func:`~ahs.io.sequence.read_sequence`).
   No frame is dropped silently.  When no frame is usable, the sequence is one
   ``InputError`` naming its folder (and no per-frame warnings come before it).

Handedness comes from ``intrinsics.json``; if it has none, "left" is assumed with a
warning (``FitData.intrinsics.handedness`` stays ``None``, so writers can say that it
was assumed).  Nothing here reads ``gt/``.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence as Seq
from pathlib import Path

import numpy as np
import numpy.typing as npt

from ahs.errors import InputError
from ahs.fit import forked
from ahs.fit.types import FitData, FrameData
from ahs.io.sequence import Sequence, frame_numbers, natural_sorted, read_sequence
from ahs.imaging.camera import normals_from_depth, points_from_depth

__all__ = ["prepare_data", "select_frames", "voxel_subsample", "data_subset", "keyframe_gaps", "motion_gaps", "hand_steps",
           "flying_pixels", "DEFAULT_HANDEDNESS", "MIN_POINTS", "FRAME_SELECTIONS", "MAX_STEP_M"]

#: Handedness assumed when intrinsics.json says nothing.
DEFAULT_HANDEDNESS = "left"
#: Frames with fewer usable hand points than this are skipped.
MIN_POINTS = 100
#: Which frames of a sequence a fit uses (``data.frames``, :func:`select_frames`).
FRAME_SELECTIONS = ("all", "even", "odd")
#: The most a hand's segmented points may move per video frame (metres, median point)
#: before :func:`motion_gaps` stops the motion term tying the two keyframes together.
MAX_STEP_M = 0.05


def select_frames(seq: Sequence, frames: str = "all") -> tuple[Sequence, np.ndarray]:
    """The frames ``frames`` of ``seq``: ``"all"``, ``"even"`` (the 1st, 3rd, ... frame
    of the folder, positions 0, 2, ...) or ``"odd"`` (the 2nd, 4th, ...).

    Positions count every frame file of the folder in frame order, those the reader
    skipped for holding no usable depth included, so a bad frame never moves the
    others from one half to the other; the skipped frames of the other half are left
    out of ``Sequence.skipped`` too.

    Returns:
        the selected sequence and the indices of its frames in ``seq`` (into
        ``seq.stems`` / ``seq.raw``).
    Raises:
        ValueError: an unknown selection.
        InputError: the selection holds no usable frame.
    """
    import dataclasses

    if frames not in FRAME_SELECTIONS:
        raise ValueError(f"frames must be one of {', '.join(FRAME_SELECTIONS)}, got {frames!r}")
    if frames == "all":
        return seq, np.arange(len(seq.stems))
    order = natural_sorted([*seq.stems, *(st for st, _ in seq.skipped)])
    keep = {st for i, st in enumerate(order) if i % 2 == (0 if frames == "even" else 1)}
    idx = np.array([i for i, st in enumerate(seq.stems) if st in keep], dtype=np.int64)
    if not len(idx):
        raise InputError(f"data.frames = {frames}: no usable {frames} frame (the sequence has {len(order)} "
                         f"frame{'s' if len(order) != 1 else ''}, {len(seq.stems)} usable)", seq.path)
    raw = seq.raw[idx]
    raw.setflags(write=False)
    return dataclasses.replace(seq, stems=tuple(seq.stems[i] for i in idx), raw=raw,
                               skipped=tuple((st, why) for st, why in seq.skipped if st in keep)), idx


def voxel_subsample(points: npt.ArrayLike, n: int, rng: np.random.Generator,
                    iterations: int = 18) -> np.ndarray:
    """Indices of ``n`` points spread evenly over a cloud (seeded voxel grid).

    Args:
        points: (N, 3) points.
        n: how many to keep (all indices, shuffled, if ``N <= n``).
        rng: the random generator (grid offset, ties, the subset and top-up draws).
        iterations: bisection steps on the voxel size.
    Returns:
        (min(n, N),) int64 indices into ``points``, sorted, without repeats.
    """
    P = np.asarray(points, dtype=np.float64)
    N = len(P)
    if n <= 0:
        return np.zeros(0, dtype=np.int64)
    if N <= n:
        return np.arange(N, dtype=np.int64)
    lo_p = P.min(axis=0)
    ext = float(np.max(P.max(axis=0) - lo_p))
    if not ext > 0:
        return np.sort(rng.choice(N, size=n, replace=False)).astype(np.int64)
    order = rng.permutation(N)  # breaks ties and orders the top-up draws
    Q = P[order] - lo_p
    shift = rng.uniform(0.0, 1.0, size=3)  # seeded grid offset, in voxels

    def picks(size: float) -> np.ndarray:
        g = Q / size + shift
        key = np.floor(g).astype(np.int64)
        off = np.sum((g - key - 0.5) ** 2, axis=1)  # distance to the voxel centre
        srt = np.lexsort((off, key[:, 2], key[:, 1], key[:, 0]))
        k = key[srt]
        new = np.ones(len(k), dtype=bool)
        new[1:] = np.any(k[1:] != k[:-1], axis=1)
        return srt[new]  # per occupied voxel, the point nearest its centre

    # Occupied voxels fall as the size grows: bisect for ~n occupied voxels.
    lo, hi = ext / (4.0 * n), ext
    best = picks(hi)
    for _ in range(iterations):
        mid = np.sqrt(lo * hi)
        first = picks(mid)
        if len(first) >= n:
            lo, best = mid, first
        else:
            hi = mid
        if len(first) == n:
            best = first
            break
    if len(best) < n:  # even the smallest size tried gave fewer: take them all
        best = picks(lo)
    chosen = order[best]
    if len(chosen) > n:
        chosen = rng.choice(chosen, size=n, replace=False)
    elif len(chosen) < n:
        rest = np.setdiff1d(np.arange(N), chosen, assume_unique=False)
        chosen = np.concatenate([chosen, rng.choice(rest, size=n - len(chosen), replace=False)])
    return np.sort(chosen).astype(np.int64)


def _normals_at(depth: np.ndarray, intr, ij: np.ndarray, max_angle_deg: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """Normals (N, 3) from the depth image at pixels ``ij`` and whether each is valid.

    Computed on the pixels' bounding box plus a 2-pixel margin (the central differences
    need one neighbour; the crop is an image of its own with the principal point
    shifted), which is exactly the full-image result at those pixels.
    """
    import dataclasses

    if len(ij) == 0:
        return np.zeros((0, 3)), np.zeros(0, dtype=bool)
    h, w = depth.shape
    i0, j0 = np.maximum(ij.min(axis=0) - 2, 0)
    i1, j1 = np.minimum(ij.max(axis=0) + 3, (h, w))
    sub = dataclasses.replace(intr, width=int(j1 - j0), height=int(i1 - i0),
                              cx=intr.cx - j0, cy=intr.cy - i0)
    normals, valid = normals_from_depth(depth[i0:i1, j0:j1], sub, 1, max_angle_deg)
    r, c = ij[:, 0] - i0, ij[:, 1] - j0
    return normals[r, c], valid[r, c]


def _segment(seq: Sequence) -> tuple[np.ndarray, dict[str, str]]:
    """Masks of every frame; frames the segmenter finds no hand in get an empty mask
    and are listed (stem -> why)."""
    from ahs import segment as seg

    masks, _, failed = seg.segment_frames(seq, mapper=forked.split_map)
    return masks, failed


def flying_pixels(depth: npt.ArrayLike, mask: npt.ArrayLike, radius: int = 2, tol_m: float = 0.015
                  ) -> np.ndarray:
    """Hand pixels whose depth disagrees with their neighbourhood (flying pixels).

    At depth discontinuities sensors report mixed depths between the hand and what is
    behind it (Nguyen et al. 2012; the simulator's noise model does the same).  They
    lie in the hand's silhouette but not on its surface, so they would bias the data
    term and E_d2m.  A pixel is flagged when its depth is more than ``tol_m`` from
    the median depth of the valid hand pixels in its ``(2 radius + 1)^2`` window.

    Args:
        depth: (H, W) z-depth in metres, 0 = none.
        mask: (H, W) bool hand mask.
    Returns:
        (H, W) bool, True for flying pixels (always inside ``mask``).
    """
    z = np.asarray(depth, dtype=np.float64)
    m = np.asarray(mask, dtype=bool) & (z > 0)
    out = np.zeros(m.shape, dtype=bool)
    if not m.any():
        return out
    rows, cols = np.nonzero(m)
    r0, r1 = max(rows.min() - radius, 0), min(rows.max() + radius + 1, m.shape[0])
    c0, c1 = max(cols.min() - radius, 0), min(cols.max() + radius + 1, m.shape[1])
    zb = np.where(m[r0:r1, c0:c1], z[r0:r1, c0:c1], np.nan)
    pad = np.pad(zb, radius, constant_values=np.nan)
    h, w = zb.shape
    stack = np.stack([pad[dy:dy + h, dx:dx + w] for dy in range(2 * radius + 1) for dx in range(2 * radius + 1)])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN windows outside the hand
        med = np.nanmedian(stack, axis=0)
    bad = m[r0:r1, c0:c1] & (np.abs(zb - med) > tol_m)
    out[r0:r1, c0:c1] = bad
    return out


def prepare_data(
    seq: Sequence | str | Path,
    n_points: int = 800,
    seed: int = 0,
    masks: npt.ArrayLike | None = None,
    min_points: int = MIN_POINTS,
    max_normal_angle_deg: float = 80.0,
    frames: str = "all",
) -> FitData:
    """Segment, back-project, estimate normals and subsample every frame of a sequence
    (or of the half ``frames`` selects).

    Args:
        seq: a :class:`~ahs.io.sequence.Sequence` or its folder.
        n_points: points per frame in the fit's subsample (``FrameData.points``).
        seed: seed of the subsampling (frame ``i`` uses ``default_rng([seed, i])``).
        masks: optional (N, H, W) bool hand masks (skips segmentation).
        min_points: frames with fewer hand points with a valid normal are skipped.
        max_normal_angle_deg: depth-discontinuity threshold of the normal estimate.
        frames: ``"all"``, ``"even"`` or ``"odd"``: the frames used
            (:func:`select_frames`); ``masks`` are those of the whole sequence.
    Returns:
        :class:`~ahs.fit.types.FitData` with the usable frames in sequence order.
    Raises:
        InputError: unreadable sequence, masks of the wrong shape, or no usable frame.
    """
    if not isinstance(seq, Sequence):
        seq = read_sequence(seq)
    if n_points < 1:
        raise ValueError(f"n_points must be >= 1, got {n_points}")
    intr = seq.intrinsics
    failed: dict[str, str] = {}
    if masks is not None:
        m_all = np.asarray(masks, dtype=bool)
        if m_all.shape != seq.raw.shape:
            raise InputError(f"masks have shape {m_all.shape}, the sequence {seq.raw.shape}", seq.path)
    # The selected frames only, from here on (segmented on their own: the halves of a
    # split-half fit share nothing).
    seq, idx = select_frames(seq, frames)
    if masks is None:
        m_all, failed = _segment(seq)
    else:
        m_all = m_all[idx]
    # Why each left-out frame was left out, by stem; the reader's skipped frames
    # (no usable depth) were warned about there, the others are below.
    skipped: dict[str, str] = dict(seq.skipped)

    def one(i: int) -> FrameData | str:
        """Frame i's data, or why it is left out (frames are independent: half of
        them go to a forked child, :func:`ahs.fit.forked.split_map`)."""
        stem = seq.stems[i]
        depth = seq.depth(i)
        mask = m_all[i] & (depth > 0)
        mask &= ~flying_pixels(depth, mask)
        all_pts, ij = points_from_depth(depth, intr, mask)
        nrm_img, ok = _normals_at(depth, intr, ij, max_normal_angle_deg)
        n_ok = int(ok.sum())
        if n_ok < min_points:
            return (f"degenerate: {len(all_pts)} hand points, {n_ok} with a valid "
                    f"normal (< {min_points})")
        cand = np.flatnonzero(ok)
        sel = cand[voxel_subsample(all_pts[cand], n_points, np.random.default_rng([seed, i]))]
        return FrameData(
            stem=stem,
            points=np.ascontiguousarray(all_pts[sel]),
            normals=np.ascontiguousarray(nrm_img[sel]),
            all_points=all_pts,
            mask=m_all[i].copy(),
            depth=depth,
        )

    for stem in seq.stems:
        if stem in failed:
            skipped[stem] = "segmentation: " + failed[stem]
    todo = [i for i, stem in enumerate(seq.stems) if stem not in failed]
    kept: list[FrameData] = []
    for i, fr in zip(todo, forked.split_map(one, todo)):
        if isinstance(fr, str):
            skipped[seq.stems[i]] = fr
        else:
            kept.append(fr)
    order = natural_sorted(list(skipped))
    if not kept:
        # One error and no warnings before it: the whole sequence is unusable.
        raise InputError(_no_frame_message(seq, skipped, failed, order), seq.path)
    for stem in order:
        if stem in seq.stems:
            warnings.warn(f"{seq.path / (stem + '.png')}: skipped, {skipped[stem]}", stacklevel=2)
    handedness = intr.handedness
    if handedness is None:
        warnings.warn(f"{seq.path / 'intrinsics.json'}: no handedness given; assuming "
                      f"'{DEFAULT_HANDEDNESS}' (add \"handedness\": \"left\" | \"right\")",
                      stacklevel=2)
        handedness = DEFAULT_HANDEDNESS
    return FitData(intrinsics=intr, handedness=handedness, frames=tuple(kept),
                   skipped=tuple((s, skipped[s]) for s in order), source=str(seq.path))


def _no_frame_message(seq: Sequence, skipped: dict[str, str], failed: dict[str, str],
                      order: list[str]) -> str:
    """Why no frame of ``seq`` is usable: "no hand found in any frame" when the
    segmenter found none in every frame with depth, else the first reasons."""
    if seq.stems and all(s in failed for s in seq.stems):
        from ahs.segment import no_hand_summary

        return f"no usable frame: no hand found in any frame ({no_hand_summary(seq, failed)})"
    why = "; ".join(f"{s}: {skipped[s]}" for s in order[:2])
    more = f"; ... ({len(order)} frames)" if len(order) > 2 else ""
    return f"no usable frame ({why}{more})"


def data_subset(data: FitData, stems: Seq[str]) -> FitData:
    """The same data restricted to ``stems`` (in the data's order)."""
    keep = set(stems)
    return FitData(data.intrinsics, data.handedness,
                   tuple(f for f in data.frames if f.stem in keep), data.skipped, data.source)


def keyframe_gaps(stems: Seq[str]) -> np.ndarray:
    """Video frames between consecutive keyframes, (F - 1,), from the frame stems.

    Depth sequences are usually keyframes of a video, named by frame number (the
    real SR305 sequence: ``030``, ``050``, ...; ``frame_0030`` too,
    :func:`ahs.io.sequence.frame_numbers`).  Where the stems give increasing numbers
    the gaps are their differences; otherwise every gap is 1.  The motion term of the
    energy divides by these gaps (see :mod:`ahs.fit.energy`).
    """
    stems = list(stems)
    if len(stems) < 2:
        return np.ones(0)
    n = frame_numbers(stems)
    return np.ones(len(stems) - 1) if n is None else np.diff(n)


def motion_gaps(data: FitData, max_step_m: float = MAX_STEP_M) -> np.ndarray:
    """The motion term's gaps, (F - 1,): :func:`keyframe_gaps`, and ``inf`` (no tie)
    between two keyframes whose segmented hands are too far apart to be one hand's
    motion.

    The supplement's motion term is quadratic and the data term robust, so one frame
    whose segment is not the hand where the others are (the body behind it, a depth
    image in another unit) would drag its neighbours to it: a frame of a 2-frame
    sequence with its depth multiplied by 8 pulled the other frame 2.9 m off its own
    data (E_d2m 2.9 m there, 0.47 mm with no motion term).  A jump of the hands'
    median points of more than ``max_step_m`` per video frame between keyframes (1.5
    m/s at 30 frames per second; a calibration motion is far slower) is taken for such
    a frame; the two frames are then fitted without the tie (their shape is still
    shared), and :func:`ahs.fit.run.run_fit` says so.

    Args:
        data: the fit's frames; the median of each frame's ``points`` is its place.
        max_step_m: metres per video frame.
    Returns:
        (F - 1,) gaps in video frames, ``inf`` where the tie is cut.
    """
    gaps = keyframe_gaps(data.stems)
    return np.where(hand_steps(data) > max_step_m * gaps, np.inf, gaps)


def hand_steps(data: FitData) -> np.ndarray:
    """(F - 1,) metres between the median points of consecutive frames' hands."""
    if data.n_frames < 2:
        return np.zeros(0)
    centre = np.array([np.median(np.asarray(f.points, dtype=np.float64), axis=0) for f in data.frames])
    return np.linalg.norm(np.diff(centre, axis=0), axis=1)
