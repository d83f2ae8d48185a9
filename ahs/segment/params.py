"""The parameters of the segmentation and what it reports of a frame."""

from __future__ import annotations

from dataclasses import dataclass

#: The per-sequence overrides file (:mod:`ahs.segment.sidecar`).
SIDECAR = "segment.json"


@dataclass(frozen=True)
class SegmentParams:
    """Parameters of :func:`segment_frame` (metres unless stated).

    Attributes:
        depth_range_m: (min, max) depths considered, or None for all.
        box: (x0, y0, x1, y1) pixel box considered (columns x, rows y, half-open), or None.
        jump_m: neighbour depth difference that separates surfaces.
        band_m: depth band behind the nearest point of a component.
        min_area_m2, max_area_m2: plausible visible hand surface (20-400 cm^2).
        max_length_m: plausible hand length along its principal axis.
        max_width_m: plausible hand width across it (spread fingers: ~20 cm).
        cut_wrist: cut a forearm off (step 6).
        max_hand_length_m: a silhouette reaching farther from the arm's root includes a
            forearm; a shorter one is cut only at a clear neck.
        wrist_search_m: distances from the fingertip end searched for the wrist.
        bin_m: bin size of the width profile.
        remove_planes: set large planar surfaces (walls, tables, floors) aside first.
        plane_min_area_m2: a plane must cover this much surface to be set aside.
        plane_tol_m: distance of a plane's points from it, up to 1 m depth (beyond:
            times the depth in metres squared, for the sensor's noise).
        link_m: depth gap across which pieces beside the hand (fingers in front of the
            palm, parts cut off by dropouts) still join it.
        wrist_offset_m: the cut lies this far proximal (towards the elbow) of where the
            palm starts to widen (step 6).
    """

    depth_range_m: tuple[float, float] | None = None
    box: tuple[int, int, int, int] | None = None
    jump_m: float = 0.02
    band_m: float = 0.15
    min_area_m2: float = 0.002
    max_area_m2: float = 0.04
    max_length_m: float = 0.30
    max_width_m: float = 0.25
    cut_wrist: bool = True
    max_hand_length_m: float = 0.21
    wrist_search_m: tuple[float, float] = (0.10, 0.23)
    bin_m: float = 0.005
    remove_planes: bool = True
    plane_min_area_m2: float = 0.1
    plane_tol_m: float = 0.01
    link_m: float = 0.08
    wrist_offset_m: float = 0.015

    def __post_init__(self) -> None:
        if self.depth_range_m is not None:
            lo, hi = self.depth_range_m
            if not 0 <= lo < hi:
                raise ValueError(f"depth_range_m must be [min, max] with 0 <= min < max, "
                                 f"got {list(self.depth_range_m)}")
        if self.box is not None:
            x0, y0, x1, y1 = self.box
            if not (0 <= x0 < x1 and 0 <= y0 < y1):
                raise ValueError(f"box must be [x0, y0, x1, y1] with x0 < x1, y0 < y1, "
                                 f"got {list(self.box)}")
        for name in ("jump_m", "band_m", "min_area_m2", "max_area_m2", "max_length_m",
                     "max_width_m", "max_hand_length_m", "bin_m", "plane_min_area_m2",
                     "plane_tol_m", "link_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0")
        if not 0 <= self.wrist_offset_m < 0.05:
            raise ValueError("wrist_offset_m must be in [0, 0.05)")
        if self.min_area_m2 >= self.max_area_m2:
            raise ValueError("min_area_m2 must be < max_area_m2")
        a, b = self.wrist_search_m
        if not 0 < a < b:
            raise ValueError("wrist_search_m must be (a, b) with 0 < a < b")


@dataclass(frozen=True)
class RegionInfo:
    """What :func:`segment_frame` found (for reports and tests).

    Attributes:
        area_m2: visible surface of the mask.
        length_m: extent along the principal axis.
        n_pixels: pixels in the mask.
        wrist_cut: whether a forearm was cut off.
        z_near_m: robust nearest depth of the chosen component.
    """

    area_m2: float
    length_m: float
    n_pixels: int
    wrist_cut: bool
    z_near_m: float
