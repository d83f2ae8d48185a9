"""``ahs model export``: the hand model as PLY files (control mesh and limit surface), and
optionally rigged as binary glTF (``model.glb``, :mod:`ahs.model.rig`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ahs.version import __version__
from ahs.errors import InputError
from ahs.io.atomic import atomic_dir, write_json
from ahs.io.outputs import check_output
from ahs.io.ply import write_ply
from ahs.model import kinematics as kin
from ahs.model.hand import load_hand
from ahs.model.pose_prior import sample_pose

HANDS = ("left", "right")
POSES = ("rest", "random")


def export_model(
    out: str | Path,
    hand: str = "left",
    pose: str = "rest",
    seed: int = 0,
    density: int = 3,
    force: bool = False,
    gltf: bool = False,
) -> dict:
    """Write ``control.ply``, ``surface.ply`` and ``model.json`` into ``out`` (atomically).

    Args:
        out: output folder: new or empty, or an earlier model export, replaced as a
            whole only with ``force`` (:func:`ahs.io.outputs.check_output`).
        hand: "left" or "right".
        pose: "rest" (the template's rest pose) or "random" (a random plausible pose
            inside the joint limits, drawn with ``seed``).
        seed: seed of the random pose.
        density: samples per patch edge of the limit-surface tessellation (1-32);
            the surface has ``density**2`` triangles per control face.
        gltf: also write ``model.glb``: the template rigged (its rest surface at
            ``density``, the skeleton, skin weights) with one keyframe in ``pose``.

    Returns:
        The contents of model.json.
    """
    if hand not in HANDS:
        raise InputError(f"unknown handedness {hand!r} (expected left or right)")
    if pose not in POSES:
        raise InputError(f"unknown pose {pose!r} (expected rest or random)")
    if not 1 <= density <= 32:
        raise InputError(f"density must be between 1 and 32, got {density}")
    out = Path(out)
    check_output(out, "model", force)
    model = load_hand(hand)
    B = model.n_bones
    theta = kin.identity_pose(B)
    if pose == "random":
        theta = sample_pose(model.limits, np.random.default_rng(seed))
    kappa = kin.identity_shape(B)
    ctrl = model.pose(theta, kappa).points
    pts, tris = model.surface(ctrl, density)
    heads, tails = kin.joint_positions(model.skeleton, theta, kappa)
    frame = "rest frame" if pose == "rest" else "rest frame, posed"
    info = {
        "format": "ahs-model-export",
        "version": __version__,
        "hand": hand,
        "pose": pose,
        "seed": seed if pose == "random" else None,
        "units": "metres",
        "frame": frame,
        "density": density,
        "files": ["control.ply", "surface.ply", "model.json"] + (["model.glb"] if gltf else []),
        "control": {"vertices": int(len(ctrl)), "faces": int(len(model.template.faces))},
        "surface": {"vertices": int(len(pts)), "faces": int(len(tris))},
        "theta": theta.tolist(),
        "kappa": kappa.tolist(),
        "bones": [
            {"name": n, "head": h.tolist(), "tail": t.tolist()}
            for n, h, t in zip(model.template.bone_names, heads.points, tails.points)
        ],
    }
    with atomic_dir(out, kind="model") as tmp:
        write_ply(tmp / "control.ply", ctrl, model.template.faces, comment=f"ahs {hand} control mesh, {frame}, metres")
        write_ply(tmp / "surface.ply", pts, tris, comment=f"ahs {hand} Loop limit surface, {frame}, metres")
        if gltf:
            from ahs.io.gltf import write_rig
            from ahs.model.rig import hand_rig

            write_rig(tmp / "model.glb", hand_rig(model, model.template.vertices, kappa, theta[None], (pose,), density),
                      generator=f"ahs {__version__}")
        write_json(tmp / "model.json", info)
    return info
