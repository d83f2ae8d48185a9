"""Synthetic subjects and calibration motions for simulated sequences.

Subjects
--------
Drawn from a documented distribution of adult hands.  Hand length (distal wrist
crease to the tip of the middle finger) and hand breadth (across the metacarpal
heads) follow the British adult anthropometry of Pheasant & Haslegrave, *Bodyspace*
(3rd ed., 2006, table 10.5): men 189 mm (sd 10), breadth 87 mm (sd 5); women 174 mm
(sd 9), breadth 76 mm (sd 4); the sex is drawn 50/50.  Within a sex, length and
breadth are drawn as correlated normals (r = 0.65; anthropometric surveys report
within-sex correlations of hand length and breadth of about 0.6-0.7).  The global
scale is the ratio of the drawn length to the template's; palm width is the drawn
breadth-to-length ratio over the population mean ratio (sd about 4.5 %), so that it
varies independently of size.
Bone lengths vary about these by a digit-shared and a per-bone term (sd 3 % and
2.5 %: within-population digit-ratio variation, e.g. Manning et al., Hum. Reprod.
1998, report 2D:4D sd of about 3 %); digit thickness by a shared and a per-digit
term (sd 5 % and 3 %).  Every factor is truncated at 3 sd.

Motions
-------
Taylor et al. (2014, sec. 5) record a calibration sequence in which the user turns
the hand in front of the camera while flexing and spreading the fingers.  The
simulated motion does the same over ``n_frames`` frames: the hand starts with the
palm facing the camera and the fingers up, rolls about the forearm axis (pronation /
supination) by up to about +-60 degrees, tilts by up to +-20 degrees, drifts by a few
centimetres, while the fingers flex up to half their range and spread, with phases
and amplitudes drawn from the motion seed.  Poses stay inside the joint limits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ahs.model import kinematics as kin
from ahs.model.hand import HandModel
from ahs.model.pose_prior import clip_to_limits
from ahs.model.shape import N_DIGITS, ShapeParams, digit_of_bone
from ahs.model.template import bone_index

__all__ = ["SUBJECT_DISTRIBUTION", "sample_subject", "calibration_motion", "template_hand_length"]

# Bodyspace (2006) table 10.5, British adults 19-65, millimetres: (mean, sd).
SUBJECT_DISTRIBUTION = {
    "male": {"hand_length_mm": (189.0, 10.0), "hand_breadth_mm": (87.0, 5.0)},
    "female": {"hand_length_mm": (174.0, 9.0), "hand_breadth_mm": (76.0, 4.0)},
    "bone_digit_sd": 0.03,
    "bone_sd": 0.025,
    "thickness_digit_sd": 0.05,
    "thickness_sd": 0.03,
    "truncate_sd": 3.0,
    "length_breadth_correlation": 0.65,
}


def _tn(rng: np.random.Generator, size=None) -> np.ndarray:
    """Standard normal truncated at +-truncate_sd (by resampling)."""
    lim = SUBJECT_DISTRIBUTION["truncate_sd"]
    x = rng.standard_normal(size)
    bad = np.abs(x) > lim
    while np.any(bad):
        x = np.where(bad, rng.standard_normal(np.shape(x)), x)
        bad = np.abs(x) > lim
    return x


def template_hand_length(model: HandModel) -> float:
    """Wrist joint to the tip of the middle finger of the template, metres."""
    tip = bone_index(model.template, "finger3-3")
    return float(np.linalg.norm(model.template.tails[tip] - model.template.heads[0]))


def sample_subject(model: HandModel, seed: int) -> tuple[ShapeParams, dict]:
    """Draw a subject's shape.  Returns the parameters and a description (sex, mm)."""
    rng = np.random.default_rng([seed, 0x5B])
    sex = "male" if rng.random() < 0.5 else "female"
    d = SUBJECT_DISTRIBUTION[sex]
    m_len, s_len = d["hand_length_mm"]
    m_br, s_br = d["hand_breadth_mm"]
    rho = SUBJECT_DISTRIBUTION["length_breadth_correlation"]
    z_len, z_ind = float(_tn(rng)), float(_tn(rng))
    length = m_len + s_len * z_len
    breadth = m_br + s_br * (rho * z_len + np.sqrt(1.0 - rho**2) * z_ind)
    mean_ratio = m_br / m_len
    B = model.n_bones
    digit = digit_of_bone(model.template.bone_names)
    dig = _tn(rng, N_DIGITS) * SUBJECT_DISTRIBUTION["bone_digit_sd"]
    bone = 1.0 + _tn(rng, B) * SUBJECT_DISTRIBUTION["bone_sd"] + np.where(digit >= 0, dig[digit], 0.0)
    th = 1.0 + _tn(rng) * SUBJECT_DISTRIBUTION["thickness_digit_sd"] + _tn(
        rng, N_DIGITS) * SUBJECT_DISTRIBUTION["thickness_sd"]
    shape = ShapeParams(
        scale=length / 1000.0 / template_hand_length(model),
        bone=bone,
        palm_width=(breadth / length) / mean_ratio,
        thickness=th,
    )
    return shape, {"sex": sex, "hand_length_mm": length, "hand_breadth_mm": breadth}


@dataclass(frozen=True)
class MotionSpec:
    """Amplitudes of the calibration motion (radians, metres)."""

    roll: float = np.radians(60.0)
    tilt: float = np.radians(20.0)
    drift: float = 0.02
    flex: float = 0.5
    spread: float = 0.6


def facing_camera_rotation() -> np.ndarray:
    """Rest frame -> camera frame with the palm towards the camera and fingers up.

    Rest ``+z`` (out of the palm) maps to camera ``-z`` (towards the camera) and
    rest ``+y`` (towards the fingers) to camera ``-y`` (up in the image).
    """
    return np.diag([1.0, -1.0, -1.0])


def _rotvec(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_rotvec()


def calibration_motion(
    model: HandModel,
    n_frames: int,
    seed: int,
    distance: float,
    spec: MotionSpec = MotionSpec(),
    kappa: np.ndarray | None = None,
    skeleton: kin.Skeleton | None = None,
) -> np.ndarray:
    """Per-frame poses of a calibration motion in the camera frame.

    Args:
        model: the hand (its limits and frames are used).
        n_frames: number of frames.
        seed: motion seed.
        distance: distance of the hand's centre from the camera along z, metres.
        spec: amplitudes.
        kappa: the subject's kinematic shape (to centre the hand); template if None.
        skeleton: the subject's rest skeleton (:class:`ahs.model.shape.ShapedHand`);
            the template's if None.

    Returns:
        (n_frames, n_pose) poses: global rotation/translation in the camera frame.
    """
    if n_frames < 1:
        raise ValueError("n_frames must be at least 1")
    rng = np.random.default_rng([seed, 0x4D])
    B = model.n_bones
    k = kin.identity_shape(B) if kappa is None else np.asarray(kappa)
    skel = model.skeleton if skeleton is None else skeleton
    heads, tails = kin.joint_positions(skel, kin.identity_pose(B), k)
    mid = bone_index(model.template, "finger3-1")
    centre = 0.5 * (heads.points[0] + tails.points[mid])
    lim = model.limits
    names = model.template.bone_names
    digit = digit_of_bone(names)
    # Spread direction per bone: rotation about +z_b moves the tip towards -x_b, so
    # "away from the middle finger" has the sign of -(x_b . offset from the middle).
    sgn = np.zeros(B)
    for b in range(1, B):
        if digit[b] >= 0 and names[b].split("-")[1].startswith("1") and digit[b] != 2:
            off = skel.heads[b] - skel.heads[mid]
            sgn[b] = -np.sign(skel.frames[b][:, 0] @ off)
    ph = rng.uniform(0, 2 * np.pi, size=4)
    amp = rng.uniform(0.6, 1.0, size=4)
    R0 = facing_camera_rotation()
    t = np.linspace(0.0, 1.0, n_frames) if n_frames > 1 else np.zeros(1)
    poses = np.zeros((n_frames, kin.n_pose(B)))
    upper_x = lim.upper[:, 0]
    for f, u in enumerate(t):
        roll = spec.roll * amp[0] * np.sin(2 * np.pi * u + ph[0])
        tilt = spec.tilt * amp[1] * np.sin(4 * np.pi * u + ph[1])
        Rl = kin.exp_map(np.array([0.0, roll, 0.0])) @ kin.exp_map(np.array([tilt, 0.0, 0.0]))
        R = R0 @ Rl
        drift = spec.drift * amp[2] * np.array([np.sin(2 * np.pi * u + ph[2]), np.cos(2 * np.pi * u + ph[3]), 0.0])
        trans = np.array([0.0, 0.0, distance]) - R @ centre + drift
        flex = spec.flex * 0.5 * (1 - np.cos(2 * np.pi * u * (1 + amp[3]) + ph[3]))
        spread = spec.spread * np.sin(2 * np.pi * u + ph[1])
        local = np.zeros((B - 1, 3))
        local[:, 0] = flex * np.maximum(upper_x, 0.0)
        local[:, 2] = spread * sgn[1:] * np.where(sgn[1:] > 0, lim.upper[:, 2], -lim.lower[:, 2])
        theta = np.concatenate([_rotvec(R), trans, local.ravel()])
        poses[f] = clip_to_limits(lim, theta)
    return poses
