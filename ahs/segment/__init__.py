"""Hand segmentation of depth frames where the body and background are in view.

- :func:`segment_frame` (:mod:`.frame`, where the algorithm is described): one frame;
- :func:`segment_sequence`, :func:`segment_frames` (:mod:`.sequence`): every frame of a
  sequence, with the overrides of its ``segment.json`` (:mod:`.sidecar`) applied;
- :class:`SegmentParams`, :class:`RegionInfo` (:mod:`.params`);
- :func:`save_masks`, :func:`overlay_image` (:mod:`.images`): ``ahs segment --out``.
"""

from ahs.segment.frame import segment_frame
from ahs.segment.images import overlay_image, save_masks
from ahs.segment.params import SIDECAR, RegionInfo, SegmentParams
from ahs.segment.sequence import no_hand_summary, segment_frames, segment_sequence
from ahs.segment.sidecar import load_overrides, params_for

__all__ = ["SIDECAR", "RegionInfo", "SegmentParams", "load_overrides", "no_hand_summary", "overlay_image",
           "params_for", "save_masks", "segment_frame", "segment_frames", "segment_sequence"]
