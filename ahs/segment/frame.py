"""Hand segmentation of one depth frame where the body and background are in view.

Per frame (:func:`segment_frame`):

1. **Clean-up.**  A pixel next to a depth jump larger than ``jump_m`` takes the (lower)
   median of the valid depths of its 3x3 neighbourhood: a time-of-flight "flying"
   pixel, a mixture of the hand and the wall behind, joins the side most of its
   neighbours are on, and so does a pixel swapped across the outline by lateral noise.
2. **Large planes** (walls, tables, floors) are set aside: RANSAC planes whose inliers
   (within ``plane_tol_m`` at 1 m, growing with the depth squared) form connected
   pieces of ``plane_min_area_m2 / 4`` or more and cover ``plane_min_area_m2`` in all.
   An arm resting on a table is then its own surface.
3. **Surfaces.**  Pixels next to a jump are set aside and the rest is split into
   4-connected components, tried from the nearest (2nd percentile of the depth) on.
   Each is cut to the band ``[z_near, z_near + band_m]`` (the hand is held towards
   the camera: the far end of the arm and the body fall outside) and each connected
   piece of the band is a candidate, nearest first.
4. **Silhouette.**  The piece, the other surfaces beside it (within 1 cm in the image,
   ``link_m`` in depth, smaller than half the piece: fingers curled in front of the
   palm, parts cut off by grazing-angle dropouts), the set-aside edge pixels along
   them within ``jump_m``, and their enclosed holes up to 2 cm^2 (dropouts; not the
   gaps between fingers that touch).
5. **Where the arm comes from.**  Exits: piece pixels on the image border, on the
   override box, next to the same surface beyond the depth band, or touching a
   set-aside plane.  Geodesic distances (Dijkstra on the 8-neighbour pixel graph of
   the silhouette, edge lengths in metres at the local depth) are taken from the
   exits.  Without exits, from one of the two ends of the silhouette (the two ends of
   its geodesic diameter): the fingertip end is the one with the more concave
   outline (log ratio of the solidities, area / convex hull, of the last 8 cm of each
   end) and the bumpier surface (half the log ratio of the median residuals of a
   Gaussian smoothing: knuckles, fingers, creases against a smooth forearm); if what
   the cut below removes at that end is no forearm (narrower than 3 cm, or in
   several pieces: fingertips), the other end is taken.
6. **Wrist cut.**  If the silhouette reaches ``wrist_search_m[0]`` beyond the root, the
   width profile along the geodesic distance ``d`` (area of each ``bin_m`` level band
   over ``bin_m``; 3-bin average) is searched between ``wrist_search_m[0]`` and
   ``wrist_search_m[1]`` from the fingertips (adult hands: 17-21 cm from the middle
   fingertip to the wrist crease; not within 2 cm of the root, where level curves are
   no cross-sections).  Coming from the fingertips, the first bin within 4 mm of the
   narrowest is where the palm starts to widen (the forearm beyond can be about as
   narrow for centimetres, so "first").  The cut lies ``wrist_offset_m`` (1.5 cm)
   proximal of it, at the wrist joint, where the project's hand model ends; near the
   wrist it is a plane across the 3D axis of the forearm (level curves are slanted
   where the root is off-centre).  A silhouette no longer than ``max_hand_length_m``
   is cut only at a clear neck (the palm 1.3 times as wide within 8 cm).
7. **Plausibility.**  The hand must cover ``min_area_m2 .. max_area_m2`` of surface
   (pixel areas ``(z / fx)(z / fy)``), be at most ``max_length_m`` long and
   ``max_width_m`` wide (principal axes), and end in free space at the fingertips (no
   exits left after the cut, or, uncut, none in its far half: a torso continues at
   both ends), else the next candidate is tried.  Nothing plausible: ``InputError``
   "FILE: no hand found (reasons)".
8. **Outline.**  Measured pixels 4-adjacent to the hand with at least 4 of their 8
   neighbours in it and a depth not on the farther surface around them (mixed pixels
   inside the outline) are added.  The mask holds measured pixels only.

Manual override per sequence: ``SEQ/segment.json`` (all keys optional; the comments
are for illustration, JSON has none)::

    {"depth_range_m": [0.3, 0.8],         # only consider depths in this range
     "box": [x0, y0, x1, y1],             # only pixels x0 <= col < x1, y0 <= row < y1
     "band_m": 0.15, "cut_wrist": true,   # any SegmentParams field
     "frames": {"030": {"box": [...]}}}   # per-stem overrides of the above
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import ConvexHull, QhullError

from ahs.errors import InputError
from ahs.imaging.camera import Intrinsics, pixel_area_m2
from ahs.segment.params import RegionInfo, SegmentParams

__all__ = ["segment_frame"]


def segment_frame(depth: npt.ArrayLike, intr: Intrinsics, params: SegmentParams | None = None,
                  name: str | Path = "frame") -> tuple[np.ndarray, RegionInfo]:
    """Segment the hand in one (H, W) z-depth image (metres).

    Args:
        name: the file (or label) named in the error message.
    Returns:
        mask (H, W) bool and a :class:`RegionInfo`.
    Raises:
        InputError: "<name>: no hand found (...)" when no candidate is plausible.
    """
    p = params or SegmentParams()
    z = np.asarray(depth, dtype=np.float64)
    if z.shape != (intr.height, intr.width):
        raise ValueError(f"depth is {z.shape}, intrinsics say {(intr.height, intr.width)}")
    z = np.where(np.isfinite(z) & (z > 0), z, 0.0)
    measured = z > 0
    allowed = measured.copy()
    if p.depth_range_m is not None:
        allowed &= (z >= p.depth_range_m[0]) & (z <= p.depth_range_m[1])
    box_mask = np.ones_like(allowed)
    if p.box is not None:
        x0, y0, x1, y1 = p.box
        box_mask = np.zeros_like(allowed)
        box_mask[y0:y1, x0:x1] = True
        allowed &= box_mask
    if not allowed.any():
        raise InputError("no hand found (no depth measurements in the allowed range/box)", name)
    # Flying pixels (mixtures of the two sides of a depth edge) join the side most of
    # their neighbours are on.
    zz = _despeckle(np.where(allowed, z, 0.0), p.jump_m)
    area = pixel_area_m2(zz, intr)
    planes = _large_planes(zz, intr, area, p) if p.remove_planes else np.zeros_like(allowed)
    zh = np.where(planes, 0.0, zz)
    edge = _jump_pixels(zh, p.jump_m)
    core = (zh > 0) & ~edge
    labels, n = ndimage.label(core)
    if n == 0:
        raise InputError("no hand found (no surface apart from large planes such as walls "
                         "or tables)", name)
    comp_area = np.bincount(labels.ravel(), weights=area.ravel(), minlength=n + 1)
    comp_area[0] = 0.0
    cand = [lab for lab in range(1, n + 1) if comp_area[lab] >= p.min_area_m2]
    if not cand:
        raise InputError(f"no hand found: the largest surface is {comp_area.max() * 1e4:.1f} cm^2"
                         f" (< {p.min_area_m2 * 1e4:.0f} cm^2)", name)
    objs = ndimage.find_objects(labels)
    near = {}
    for lab in cand:
        sl = objs[lab - 1]
        near[lab] = float(np.percentile(zh[sl][labels[sl] == lab], 2))
    cand.sort(key=lambda lab: near[lab])
    H, W = zz.shape
    tried: list[str] = []
    for lab in cand:
        # Work in a window around the component, wide enough for its neighbours.
        sl0 = objs[lab - 1]
        m = int(np.ceil(0.04 * intr.fx / max(near[lab], 0.1))) + 2
        r0, r1 = max(sl0[0].start - m, 0), min(sl0[0].stop + m, H)
        c0, c1 = max(sl0[1].start - m, 0), min(sl0[1].stop + m, W)
        sl = (slice(r0, r1), slice(c0, c1))
        win = _Window(sl, (H, W), zh[sl], zz[sl], area[sl], labels[sl], edge[sl], planes[sl],
                      box_mask[sl], intr)
        comp = win.labels == lab
        z0 = near[lab]
        band = comp & (win.z <= z0 + p.band_m)
        # Every connected piece of the band is a candidate, nearest first: the body can
        # be as near as the hand (a leaning torso) without touching it inside the band.
        plab, npieces = ndimage.label(band)
        pieces = []
        if npieces:
            parea = ndimage.sum_labels(win.area, plab, index=np.arange(1, npieces + 1))
            for k in range(1, npieces + 1):
                if parea[k - 1] >= p.min_area_m2:
                    pieces.append((float(np.percentile(win.z[plab == k], 2)), k))
        for zk, k in sorted(pieces):
            piece = plab == k
            hard_exits, soft_exits = _exit_pixels(win, piece, comp, p.jump_m)
            region, cut, why = _hand_from_piece(piece, win, hard_exits, soft_exits, lab,
                                                comp_area, p)
            a = float(win.area[region].sum())
            length, width = _extents(win.points(region))
            if why is None and not p.min_area_m2 <= a <= p.max_area_m2:
                why = f"{a * 1e4:.0f} cm^2 is not a hand's area"
            if why is None and length > p.max_length_m:
                why = f"{length * 100:.0f} cm is longer than a hand"
            if why is None and width > p.max_width_m:
                why = f"{width * 100:.0f} cm is wider than a hand"
            if why is not None:
                tried.append(f"surface at {zk:.2f} m: {why}")
                continue
            mask = np.zeros((H, W), bool)
            mask[sl] = _claim_mixed(region, z[sl], p.jump_m)
            mask &= measured
            return mask, RegionInfo(float(area[mask].sum()), length, int(mask.sum()), cut, zk)
    reasons = "; ".join(tried[:3]) or "no surface of hand size"
    raise InputError(f"no hand found ({reasons})", name)


# -- internals -------------------------------------------------------------------------
_FOUR = ndimage.generate_binary_structure(2, 1)
_EIGHT = ndimage.generate_binary_structure(2, 2)


@dataclass
class _Window:
    """A crop of the frame's arrays around one candidate component."""

    sl: tuple[slice, slice]
    shape: tuple[int, int]  # of the full image
    z: np.ndarray  # depth (m), 0 where none or on a large plane
    z_all: np.ndarray  # depth (m) with the large planes
    area: np.ndarray
    labels: np.ndarray
    edge: np.ndarray
    planes: np.ndarray
    box: np.ndarray
    intr: Intrinsics

    def image_border(self) -> np.ndarray:
        b = np.zeros(self.z.shape, bool)
        r0, r1, c0, c1 = self.sl[0].start, self.sl[0].stop, self.sl[1].start, self.sl[1].stop
        if r0 == 0:
            b[0, :] = True
        if r1 == self.shape[0]:
            b[-1, :] = True
        if c0 == 0:
            b[:, 0] = True
        if c1 == self.shape[1]:
            b[:, -1] = True
        return b

    def points(self, mask: np.ndarray) -> np.ndarray:
        """(N, 3) camera-frame points of the ``mask`` pixels (row-major order)."""
        i, j = np.nonzero(mask)
        zv = self.z[i, j]
        return np.stack([(j + self.sl[1].start - self.intr.cx) / self.intr.fx * zv,
                         (i + self.sl[0].start - self.intr.cy) / self.intr.fy * zv, zv], axis=1)

    def px_per_m(self, z: float) -> float:
        return float(self.intr.fx / max(z, 1e-3))


def _jump_pixels(z: np.ndarray, jump: float) -> np.ndarray:
    """Valid pixels with a valid 4-neighbour more than ``jump`` away in depth."""
    e = np.zeros(z.shape, bool)
    for a, b in (((slice(None), slice(1, None)), (slice(None), slice(None, -1))),
                 ((slice(1, None), slice(None)), (slice(None, -1), slice(None)))):
        za, zb = z[a], z[b]
        j = (za > 0) & (zb > 0) & (np.abs(za - zb) > jump)
        e[a] |= j
        e[b] |= j
    return e


def _despeckle(z: np.ndarray, jump: float) -> np.ndarray:
    """Pixels at depth edges take the (lower) median of the valid depths around them.

    A mixed ("flying") pixel between a hand and the wall behind has most of its 3x3
    neighbours on the side it belongs to; a pixel swapped across the silhouette by
    lateral noise too.  Valid pixels stay valid, invalid ones stay invalid.
    """
    e = _jump_pixels(z, jump)
    ii, jj = np.nonzero(e)
    if len(ii) == 0:
        return z
    zp = np.pad(z, 1)
    nb = np.stack([zp[ii + 1 + di, jj + 1 + dj] for di in (-1, 0, 1) for dj in (-1, 0, 1)], 1)
    nb = np.where(nb > 0, nb, np.inf)
    nb.sort(axis=1)
    cnt = np.isfinite(nb).sum(axis=1)
    out = z.copy()
    out[ii, jj] = nb[np.arange(len(ii)), (cnt - 1) // 2]
    return out


def _large_planes(z: np.ndarray, intr: Intrinsics, area: np.ndarray, p: SegmentParams,
                  max_planes: int = 3, n_sample: int = 2000, n_hyp: int = 200) -> np.ndarray:
    """Pixels on large planes (walls, tables, floors): RANSAC, at most ``max_planes``.

    A plane is set aside where its inliers (within ``plane_tol_m`` times the squared
    depth in metres, at least ``plane_tol_m``) form connected pieces of at least a
    quarter of ``plane_min_area_m2`` that together cover ``plane_min_area_m2``.
    """
    H, W = z.shape
    out = np.zeros(z.shape, bool)
    rng = np.random.default_rng(0)
    xr = (np.arange(W) - intr.cx) / intr.fx
    yr = (np.arange(H) - intr.cy) / intr.fy
    tol_img = p.plane_tol_m * np.maximum(z, 1.0) ** 2
    flat_a = area.ravel()
    for _ in range(max_planes):
        idx = np.flatnonzero((z > 0) & ~out)
        total = float(flat_a[idx].sum())
        if total < p.plane_min_area_m2 or len(idx) < 100:
            break
        s = idx[rng.integers(0, len(idx), size=n_sample)]
        zq = z.ravel()[s]
        Q = np.stack([xr[s % W] * zq, yr[s // W] * zq, zq], axis=1)
        wa = flat_a[s] * (total / flat_a[s].sum())
        tol = tol_img.ravel()[s]
        i, j, k = rng.integers(0, n_sample, size=(3, n_hyp))
        nrm = np.cross(Q[j] - Q[i], Q[k] - Q[i])
        ln = np.linalg.norm(nrm, axis=1)
        ok = ln > 1e-9
        if not ok.any():
            break
        nrm = nrm[ok] / ln[ok, None]
        off = np.einsum("ij,ij->i", nrm, Q[i[ok]])
        # Score every hypothesis on a tenth of the sample, the best few on all of it.
        m = n_sample // 10
        pre = (np.abs(Q[:m] @ nrm.T - off) < tol[:m, None]).astype(np.float64)
        top = np.argsort(wa[:m] @ pre)[-8:]
        inl = np.abs(Q @ nrm[top].T - off[top]) < tol[:, None]
        score = wa @ inl.astype(np.float64)
        b = int(np.argmax(score))
        if score[b] < p.plane_min_area_m2:
            break
        q = Q[inl[:, b]]
        c = q.mean(axis=0)
        n = np.linalg.svd(q - c, full_matrices=False)[2][2]
        dist = np.abs(z * (n[0] * xr[None, :] + n[1] * yr[:, None] + n[2]) - n @ c)
        inl_img = (z > 0) & ~out & (dist < tol_img)
        lab, nl = ndimage.label(inl_img, structure=_EIGHT)
        if nl == 0:
            break
        sizes = np.bincount(lab.ravel(), weights=area.ravel(), minlength=nl + 1)
        sizes[0] = 0
        big = sizes >= p.plane_min_area_m2 / 4
        if sizes[big].sum() < p.plane_min_area_m2:
            break
        out |= big[lab]
    return out


def _exit_pixels(win: _Window, piece: np.ndarray, comp: np.ndarray, jump: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Where the arm can leave the piece: (hard, soft) exit pixels of the piece.

    Hard: on the image border or the override box, or 4-adjacent to the same surface
    beyond the depth band.  Soft: touching (within ``jump`` in depth, 2 px in the
    image) a large plane that was set aside (an arm resting on a table).
    """
    beyond = (comp & ~piece) | ~win.box
    hard = piece & (win.image_border() | ndimage.binary_dilation(beyond, structure=_FOUR))
    soft = np.zeros_like(piece)
    near = ndimage.binary_dilation(piece, structure=_EIGHT, iterations=2) & win.planes
    if near.any():
        zmax = ndimage.maximum_filter(np.where(piece, win.z, -np.inf), size=5)
        zmin = ndimage.minimum_filter(np.where(piece, win.z, np.inf), size=5)
        touch = near & (win.z_all >= zmin - jump) & (win.z_all <= zmax + jump)
        if touch.any():
            soft = piece & ndimage.binary_dilation(touch, structure=_EIGHT, iterations=2)
    return hard, soft


def _silhouette(piece: np.ndarray, win: _Window, own: int, comp_area: np.ndarray,
                p: SegmentParams) -> tuple[np.ndarray, np.ndarray]:
    """The piece with what belongs to it: (members, members with their small holes).

    Members: the piece, the surfaces next to it that are small and near in depth
    (fingers in front of the palm, parts cut off by dropouts: within 1 cm in the image,
    ``link_m`` in depth, smaller than half the piece), and the set-aside edge pixels
    along them within ``jump_m`` in depth.  Holes: regions without measurement (or with
    another surface) enclosed by the members, up to 2 cm^2 (dropouts; not the gaps
    between fingers that touch).
    """
    mem = piece.copy()
    z_med = float(np.median(win.z[piece]))
    ppm = win.px_per_m(z_med)
    r = max(2.0, 0.01 * ppm)
    border = np.zeros_like(piece)
    border[0, :] = border[-1, :] = border[:, 0] = border[:, -1] = True
    border &= ~win.image_border()
    limit = 0.5 * float(win.area[piece].sum())
    nl = int(comp_area.shape[0])
    # Surfaces that reach the window's edge (not the image's) are not small pieces.
    rejected = np.zeros(nl, bool)
    rejected[np.unique(win.labels[border])] = True
    rejected[comp_area > limit] = True
    rejected[[0, own]] = True
    for _ in range(3):
        dist, (ii, jj) = ndimage.distance_transform_edt(~mem, return_indices=True)
        ring = (dist <= r) & ~mem
        lr = win.labels[ring]
        keep = ~rejected[lr]
        if not keep.any():
            break
        lr = lr[keep]
        gap = np.abs(win.z[ring][keep] - win.z[ii[ring][keep], jj[ring][keep]])
        # a tenth of the piece's pixels next to the members is within link_m in depth
        n_all = np.bincount(lr, minlength=nl)
        n_ok = np.bincount(lr[gap <= p.link_m], minlength=nl)
        join = (n_all > 0) & (n_ok >= 0.1 * n_all)
        if not join.any():
            break
        mem |= join[win.labels]
        rejected |= join
    mem = _add_back_edges(mem, win.z, win.edge & ~win.planes, p.jump_m)
    filled = ndimage.binary_fill_holes(mem)
    holes = filled & ~mem
    if holes.any():
        hl, nh = ndimage.label(holes)
        sizes = np.bincount(hl.ravel(), minlength=nh + 1)
        small = sizes <= 0.0002 * ppm * ppm
        small[0] = False
        filled = mem | small[hl]
    return mem, filled


def _grid_graph(mask: np.ndarray, step_m: np.ndarray) -> csr_matrix:
    """Undirected 8-neighbour graph on the ``mask`` pixels; an edge is as long as the
    pixel steps (``step_m``: metres per pixel at each pixel) it spans, in the image."""
    H, W = mask.shape
    n = int(mask.sum())
    idx = np.full((H, W), -1, np.int64)
    idx[mask] = np.arange(n)
    rows, cols, wts = [], [], []
    for di, dj in ((0, 1), (1, 0), (1, 1), (1, -1)):
        ja = slice(max(0, -dj), W - max(0, dj))
        jb = slice(max(0, dj), W + min(0, dj))
        a, b = idx[: H - di, ja], idx[di:, jb]
        ok = (a >= 0) & (b >= 0)
        d = 0.5 * (step_m[: H - di, ja][ok] + step_m[di:, jb][ok]) * np.hypot(di, dj)
        rows.append(a[ok])
        cols.append(b[ok])
        wts.append(d + 1e-9)
    r, c, w = np.concatenate(rows), np.concatenate(cols), np.concatenate(wts)
    return csr_matrix((np.concatenate([w, w]), (np.concatenate([r, c]), np.concatenate([c, r]))),
                      shape=(n, n))


def _geodesic(G: csr_matrix, sources: np.ndarray) -> np.ndarray:
    d = dijkstra(G, directed=True, indices=np.asarray(sources, dtype=np.int64), min_only=True)
    return np.where(np.isfinite(d), d, np.nan)


def _fill_unreached(d: np.ndarray, sil: np.ndarray) -> np.ndarray:
    """Distances for the silhouette pixels the graph does not reach (joined pieces
    apart from the piece by a gap): those of the nearest reached pixel."""
    bad = np.isnan(d)
    if not bad.any() or bad.all():
        return d
    reached = np.zeros_like(sil)
    reached[sil] = ~bad
    _, (ii, jj) = ndimage.distance_transform_edt(~reached, return_indices=True)
    full = np.full(sil.shape, np.nan)
    full[sil] = d
    return np.where(bad, full[ii, jj][sil], d)


def _profile(d: np.ndarray, a_px: np.ndarray, bin_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Visible width (m) of the level bands of ``d``: band area / band thickness."""
    ok = np.isfinite(d)
    k = np.floor(d[ok] / bin_m).astype(np.int64)
    nb = int(k.max()) + 1 if len(k) else 0
    width = np.bincount(k, weights=a_px[ok], minlength=nb) / bin_m
    centres = (np.arange(nb) + 0.5) * bin_m
    return centres, width


def _hand_from_piece(piece: np.ndarray, win: _Window, hard: np.ndarray, soft: np.ndarray,
                     own: int, comp_area: np.ndarray, p: SegmentParams
                     ) -> tuple[np.ndarray, bool, str | None]:
    """The hand in a candidate piece: its silhouette with the forearm cut off, tested.

    Returns (hand mask, whether a forearm was cut, None or why the piece is not a hand).
    """
    if int(piece.sum()) < 10:
        return piece, False, "too few pixels"
    mem, sil = _silhouette(piece, win, own, comp_area, p)
    # Local depth over the silhouette (holes included): pixel sizes and 3D points.
    zs = ndimage.gaussian_filter(np.where(mem, win.z, 0.0), 2.0)
    ws = ndimage.gaussian_filter(mem.astype(np.float64), 2.0)
    zloc = np.where(sil, zs / np.maximum(ws, 1e-12), 0.0)
    zloc = np.where(sil & (zloc <= 0), float(np.median(win.z[piece])), zloc)
    step = zloc / win.intr.fx
    G = _grid_graph(sil, step)
    a_px = (step * (zloc / win.intr.fy))[sil]
    ii, jj = np.nonzero(sil)
    zv = zloc[sil]
    P3 = np.stack([(jj + win.sl[1].start - win.intr.cx) / win.intr.fx * zv,
                   (ii + win.sl[0].start - win.intr.cy) / win.intr.fy * zv, zv], axis=1)
    ex = (hard | soft)[sil]
    if ex.sum() >= 3:
        roots = [np.flatnonzero(ex)]  # the arm leaves the view there
    else:
        # No exit: the two ends of the piece (a double sweep of geodesic distances).
        on_piece = piece[sil]  # connected: the start of the sweep
        c0 = int(np.argmin(np.where(on_piece, (ii - ii[on_piece].mean()) ** 2
                                    + (jj - jj[on_piece].mean()) ** 2, np.inf)))
        A = int(np.nanargmax(_geodesic(G, [c0])))
        dA = _fill_unreached(_geodesic(G, [A]), sil)
        B = int(np.nanargmax(dA))
        dB = _fill_unreached(_geodesic(G, [B]), sil)
        # Evidence that A rather than B is the fingertip end: the hand has concave
        # outlines (gaps between the fingers, the thumb) and is bumpier than a forearm
        # (knuckles, fingers, creases; weighted half: a flat open palm is smooth, a
        # sleeve is not); log ratios of both, each end over its last 8 cm.
        ell = min(0.08, 0.3 * float(np.nanmax(dA)))
        sigma = float(np.clip(0.005 * win.px_per_m(float(np.median(zv))), 2.0, 4.0))
        zb = ndimage.gaussian_filter(np.where(mem, win.z, 0.0), sigma)
        zb /= np.maximum(ndimage.gaussian_filter(mem.astype(np.float64), sigma), 1e-12)
        bA, sA = _end_shape(win, sil, mem, zb, dB, ell)
        bB, sB = _end_shape(win, sil, mem, zb, dA, ell)
        score = 0.5 * np.log(bA / bB) + np.log(sB / sA)
        # The arm's end: the last centimetre at the other end (ends[0]: at B, far from A).
        ends = [_end_region(sil, dt) for dt in (dA, dB)]
        roots = ends if score >= 0 else ends[::-1]
    for root in roots:
        d = _fill_unreached(_geodesic(G, root), sil)
        keep, cut, removed_width = _cut_wrist(d, a_px, P3, p)
        if not cut or len(roots) == 1 or _forearm_like(sil, ~keep, removed_width):
            break
        # What was cut off is not a forearm (fingertips): the other end is the arm's.
    hand_s = np.zeros_like(sil)
    hand_s[sil] = keep
    hand_s = _largest_piece(hand_s)
    hand = hand_s & mem
    # A hand ends in free space at its fingertips; a surface that still continues (into
    # the body, out of the image) at both ends is not a hand.
    hk = hard & hand
    if hk.sum() >= 3:
        if cut:
            return hand, cut, "continues beyond both ends (body or image border)"
        dk = d[hand_s[sil]]
        if np.mean(dk[hard[sil][hand_s[sil]]] > 0.5 * np.nanmax(d)) > 0.05:
            return hand, cut, "continues beyond both ends (body or image border)"
    return hand, cut, None


def _cut_wrist(d: np.ndarray, a_px: np.ndarray, P3: np.ndarray, p: SegmentParams
               ) -> tuple[np.ndarray, bool, float]:
    """Which silhouette pixels to keep given ``d``, the distance from the arm's root.

    Returns (keep, whether a forearm is cut off, median width of the part cut off).
    """
    dmax = float(np.nanmax(d))
    centres, width = _profile(d, a_px, p.bin_m)
    keep = np.ones(len(d), bool)
    if not p.cut_wrist or dmax <= p.wrist_search_m[0]:
        return keep, False, 0.0
    d_cut = _wrist_cut(centres, width, dmax, p)
    if d_cut is None:
        return keep, False, 0.0
    below = width[centres < d_cut]
    removed_width = float(np.median(below)) if len(below) else 0.0
    keep = d > d_cut
    # Near the wrist, a straight cut across the forearm's axis (the level curves of d
    # are slanted where the root is off-centre, e.g. one corner of an arm's end).
    fore = (d <= d_cut) & (d > d_cut - 0.08)
    distal = (d > d_cut) & (d < d_cut + 0.03)
    at = np.abs(d - d_cut) <= p.bin_m
    if fore.sum() >= 20 and distal.sum() >= 5 and at.sum() >= 5 and \
            d_cut - float(d[fore].min()) >= 0.04:
        Q = P3[fore]
        cf = Q.mean(axis=0)
        _, sv, vt = np.linalg.svd(Q - cf, full_matrices=False)
        if sv[0] >= 1.5 * sv[1]:  # an elongated forearm: its axis is clear
            axis = vt[0] if vt[0] @ (P3[distal].mean(axis=0) - cf) > 0 else -vt[0]
            s = (P3 - P3[at].mean(axis=0)) @ axis
            near = (np.abs(d - d_cut) <= 0.04) & (d > 0.01)
            keep = np.where(near, s > 0, keep)
    return keep, True, removed_width


def _end_region(sil: np.ndarray, dt: np.ndarray, depth_m: float = 0.01) -> np.ndarray:
    """Indices (in ``sil`` order) of the last ``depth_m`` of the end farthest along ``dt``:
    the connected part of ``dt >= max - depth_m`` that holds the farthest pixel."""
    m = np.zeros_like(sil)
    m[sil] = dt >= np.nanmax(dt) - depth_m
    lab, _ = ndimage.label(m, structure=_EIGHT)
    far = np.zeros_like(sil)
    far[sil] = np.arange(int(sil.sum())) == int(np.nanargmax(dt))
    return np.flatnonzero((lab == lab[far][0])[sil])


def _forearm_like(sil: np.ndarray, removed: np.ndarray, removed_width: float) -> bool:
    """Whether the part cut off looks like a forearm: about as wide as a wrist (median
    width 3 cm or more) and one piece (no two pieces of 15 % of it or more)."""
    if removed_width < 0.03:
        return False
    m = np.zeros_like(sil)
    m[sil] = removed
    lab, n = ndimage.label(m, structure=_EIGHT)
    if n <= 1:
        return True
    sizes = np.bincount(lab.ravel())[1:]
    return int((sizes >= 0.15 * sizes.sum()).sum()) <= 1


def _end_shape(win: _Window, sil: np.ndarray, mem: np.ndarray, zsmooth: np.ndarray,
               d_far: np.ndarray, length_m: float = 0.08) -> tuple[float, float]:
    """(bumpiness, solidity) of the last ``length_m`` of the silhouette along ``d_far``
    (the geodesic distance from the other end).

    Bumpiness: median |depth - ``zsmooth``| over the inner pixels (away from the outline
    and from depth edges), in metres.  Solidity: area / convex-hull area.
    """
    reg = np.zeros_like(sil)
    reg[sil] = d_far >= np.nanmax(d_far) - length_m
    inner = ndimage.binary_erosion(reg, iterations=2) & mem & ~win.edge
    bump = float(np.median(np.abs(win.z[inner] - zsmooth[inner]))) if inner.sum() >= 20 else 0.0
    ij = np.argwhere(reg & ~ndimage.binary_erosion(reg))
    sol = 1.0
    if len(ij) >= 10:
        try:
            hull = ConvexHull(ij.astype(np.float64))
            sol = float(min(reg.sum() / max(hull.volume, 1.0), 1.0))
        except QhullError:
            pass
    return max(bump, 1e-5), max(sol, 1e-3)


_WRIST_TOL_M = 0.004  # the knee: within this of the narrowest width
_ROOT_M = 0.02  # no wrist this near the root


def _wrist_cut(centres: np.ndarray, width: np.ndarray, dmax: float, p: SegmentParams
               ) -> float | None:
    """Distance from the root of the wrist cut, or None (module docstring, step 6)."""
    sm = width.copy()
    if len(sm) >= 3:
        sm[1:-1] = (width[:-2] + width[1:-1] + width[2:]) / 3
    a, b = p.wrist_search_m
    u = dmax - centres
    # Not within _ROOT_M of the root: level curves there are not cross-sections (where
    # the depth band or the image border cuts the arm obliquely, an arm's end).
    sel = np.flatnonzero((u >= a) & (u <= b) & (centres > _ROOT_M))
    if len(sel) == 0:
        return None
    w_min = float(sm[sel].min())
    # The knee: coming from the fingertips, the first bin within tolerance of the
    # narrowest (the forearm beyond can be as narrow for centimetres).
    k = int(sel[sm[sel] <= w_min + _WRIST_TOL_M].max())
    if dmax <= p.max_hand_length_m:
        # Short enough to be a hand alone: cut only at a clear neck.
        distal = sm[k + 1: k + 1 + int(0.08 / p.bin_m)]
        if len(distal) == 0 or distal.max() < 1.3 * sm[k]:
            return None
    return float(centres[k]) - p.wrist_offset_m


def _claim_mixed(mask: np.ndarray, z: np.ndarray, jump: float) -> np.ndarray:
    """Add the mixed pixels along the outline that lie inside it.

    A time-of-flight pixel on a silhouette mixes the hand with the background behind
    and may take any depth between: whether it was a hand pixel shows only in where it
    lies.  A pixel 4-adjacent to the mask, with 4 or more of its 8 neighbours in the
    mask and a depth (as measured) not on the farther surface around it, is taken.
    """
    valid = z > 0
    ring = valid & ~mask & ndimage.binary_dilation(mask, structure=_FOUR)
    if not ring.any():
        return mask
    n_in = ndimage.correlate(mask.astype(np.int32), np.ones((3, 3), np.int32), mode="constant")
    zfar = ndimage.maximum_filter(np.where(valid, z, 0.0), size=3)
    return mask | (ring & (n_in >= 4) & (z < zfar - jump))


def _largest_piece(mask: np.ndarray) -> np.ndarray:
    lab, n = ndimage.label(mask)
    if n <= 1:
        return mask
    sizes = np.bincount(lab.ravel())[1:]
    return lab == (int(np.argmax(sizes)) + 1)


def _extents(P: np.ndarray) -> tuple[float, float]:
    """Extents (0.5-99.5 percentile spans) along the first two principal axes."""
    if len(P) < 3:
        return 0.0, 0.0
    c = P.mean(axis=0)
    vt = np.linalg.svd(P - c, full_matrices=False)[2]
    st = (P - c) @ vt[:2].T
    lo, hi = np.percentile(st, [0.5, 99.5], axis=0)
    return float(hi[0] - lo[0]), float(hi[1] - lo[1])


def _add_back_edges(mask: np.ndarray, z: np.ndarray, edge: np.ndarray, jump: float,
                    rounds: int = 2) -> np.ndarray:
    """Add set-aside edge pixels 4-adjacent to the mask and within ``jump`` of a mask pixel."""
    h, w = z.shape
    cand = edge & (z > 0) & ~mask
    out = mask.copy()
    for _ in range(rounds):
        zp = np.pad(np.where(out, z, np.nan), 1, constant_values=np.nan)
        new = np.zeros_like(out)
        for di, dj in ((0, 1), (0, -1), (1, 0), (-1, 0)):
            nb = zp[1 + di:1 + di + h, 1 + dj:1 + dj + w]
            with np.errstate(invalid="ignore"):
                new |= cand & ~out & (np.abs(z - nb) <= jump)
        if not new.any():
            break
        out |= new
    return out
