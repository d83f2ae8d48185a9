"""Checks shared by the simulators' specs (:class:`ahs.sensor.simulate.SimulationSpec`,
:class:`ahs.sensor.reference_sim.ReferenceSpec`): one place for what a bad field says.

This module imports only the imaging layer (noise and sensor presets), so the reference
simulator stays free of the fitter's hand model.
"""

from __future__ import annotations

from typing import Any

from ahs.errors import InputError
from ahs.imaging.camera import HANDEDNESS
from ahs.imaging.noise import NOISE_PRESETS
from ahs.imaging.presets import preset_names

#: What may be behind the hand.
BACKGROUNDS = ("wall", "table", "none")
#: Accepted ``noise`` values: ``sensor`` (the sensor preset's own model) or a noise preset.
NOISES = ("sensor", *NOISE_PRESETS)


def check_sequence_spec(spec: Any) -> None:
    """One-line :class:`InputError` for the first bad common field of a simulation spec:
    hand, background, noise, frames, sensor, frame_step, subject_seed, motion_seed."""
    if spec.hand not in HANDEDNESS:
        raise InputError(f"unknown handedness {spec.hand!r} (expected {' or '.join(HANDEDNESS)})")
    if spec.background not in BACKGROUNDS:
        raise InputError(f"unknown background {spec.background!r} (expected {', '.join(BACKGROUNDS)})")
    if spec.noise not in NOISES:
        raise InputError(f"unknown noise model {spec.noise!r} (expected {', '.join(NOISES)})")
    if not 1 <= spec.frames <= 1000:
        raise InputError(f"frames must be between 1 and 1000, got {spec.frames}")
    if spec.sensor not in preset_names():
        raise InputError(f"unknown sensor {spec.sensor!r} (expected {', '.join(preset_names())})")
    if not 1 <= spec.frame_step <= 1000:
        raise InputError(f"frame_step must be between 1 and 1000, got {spec.frame_step}")
    for name in ("subject_seed", "motion_seed"):
        if not 0 <= getattr(spec, name) < 2**63:  # numpy's SeedSequence takes non-negative ints
            raise InputError(f"{name} must be a non-negative integer, got {getattr(spec, name)}")


def keyframe_stems(frames: int, frame_step: int) -> list[str]:
    """The stems of a simulated sequence's frames: the video frame numbers (at 30 fps)
    of its keyframes, zero-padded to at least 3 digits so that their natural order is
    the frame order (``000``, ``008``, ...)."""
    width = max(3, len(str((frames - 1) * frame_step)))
    return [f"{i * frame_step:0{width}d}" for i in range(frames)]
