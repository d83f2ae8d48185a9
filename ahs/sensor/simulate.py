"""Simulated depth sequences: a synthetic subject performing a calibration motion.

``simulate_sequence`` draws a subject (:func:`ahs.model.subjects.sample_subject`),
poses its Loop limit surface along a calibration motion, renders it with the
project's depth renderer (plus an optional wall or table and a forearm stub), applies
the sensor's noise model and writes the sequence exactly as CONTRACT.md says, with
the ground truth under ``gt/``:

- ``gt/frames/<stem>.ply``: the true posed limit surface (camera frame, metres);
- ``gt/rest.ply``: the true limit surface in the rest pose; ``gt/rest_control.ply``
  its control mesh;
- ``gt/params.json``: the true shape and per-frame pose, bone lengths, seeds;
- ``gt/masks/<stem>.png``: the true hand mask (pixels where the hand is the first hit);
- ``gt/clean/<stem>.png``: the noiseless depth, in the sequence's depth unit.

Everything is deterministic for the seeds.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from ahs.version import __version__
from ahs.errors import InputError
from ahs.io.ply import write_ply
from ahs.io.sequence import GroundTruth, write_sequence
from ahs.model import kinematics as kin
from ahs.model.hand import load_hand
from ahs.model.shape import apply_shape
from ahs.imaging.noise import add_noise, noise_preset
from ahs.imaging.presets import forearm_mesh, load_preset, table_mesh, wall_mesh
from ahs.imaging.render import DepthRenderer
from ahs.sensor.spec_checks import BACKGROUNDS, check_sequence_spec, keyframe_stems  # noqa: F401 (BACKGROUNDS: re-exported)
from ahs.model.subjects import calibration_motion, sample_subject



@dataclass(frozen=True)
class SimulationSpec:
    """What to simulate.

    Attributes:
        subject_seed: seed of the subject's shape.
        motion_seed: seed of the calibration motion.
        frames: number of frames.
        sensor: sensor preset name (see :func:`ahs.imaging.presets.preset_names`).
        hand: "left" or "right".
        noise: noise preset name, "sensor" for the sensor's own model, or "none".
        background: "wall", "table" or "none".
        forearm: add a forearm stub continuing from the wrist.
        density: limit-surface samples per patch edge for rendering.
        frame_step: video frames (at 30 fps) between the simulated keyframes; the
            frame stems are the video frame numbers (``000``, ``008``, ...), as in a
            real capture from which keyframes were kept.  The default spreads 15
            keyframes over 3.7 s, the few seconds of the paper's calibration motion.
        distance: distance of the hand from the camera (m); None: 0.3 m beyond the
            sensor's near limit.
    """

    subject_seed: int = 0
    motion_seed: int = 0
    frames: int = 15
    sensor: str = "sr300"
    hand: str = "left"
    noise: str = "sensor"
    background: str = "wall"
    forearm: bool = True
    density: int = 3
    distance: float | None = None
    frame_step: int = 8

    def validate(self) -> None:
        check_sequence_spec(self)
        if not 1 <= self.density <= 16:
            raise InputError(f"density must be between 1 and 16, got {self.density}")


def _log(msg: str, quiet: bool) -> None:
    from ahs import progress

    progress.say(f"ahs simulate: {msg}", quiet)


def simulate_sequence(out: str | Path, spec: SimulationSpec = SimulationSpec(), quiet: bool = False,
                      force: bool = False) -> dict:
    """Simulate and write a sequence (atomically).  Returns gt/params.json's content.

    ``out`` must be new or empty, or an earlier simulated sequence (replaced only with
    ``force``): :func:`ahs.io.outputs.check_output`.
    """
    from ahs.io.outputs import check_output

    spec.validate()
    out = Path(out)
    check_output(out, "sequence", force)
    preset = load_preset(spec.sensor)
    intr = preset.intrinsics
    intr = dataclasses.replace(intr, handedness=spec.hand)
    noise = noise_preset(preset.noise_model if spec.noise == "sensor" else spec.noise)
    model = load_hand(spec.hand)
    t = model.template
    shape, subject = sample_subject(model, spec.subject_seed)
    shaped = apply_shape(model.skeleton, t.weights, t.vertices, t.bone_names, shape)
    distance = spec.distance if spec.distance is not None else preset.depth_min_m + 0.3
    poses = calibration_motion(model, spec.frames, spec.motion_seed, distance, kappa=shaped.kappa,
                               skeleton=shaped.skeleton)
    tess = model.tessellation(spec.density)
    renderer = DepthRenderer(intr)  # first: a Dr.Jit that cannot run is one line, before any progress
    _log(f"subject {spec.subject_seed} ({subject['sex']}, hand length {subject['hand_length_mm']:.0f} mm), "
         f"{spec.frames} frames, {preset.name} {intr.width}x{intr.height}, noise {noise.name}", quiet)

    first = kin.pose_vertices(shaped.skeleton, t.weights, shaped.vertices, poses[0], shaped.kappa).points
    renderer.add_mesh("hand", tess.W @ first, tess.triangles)
    if spec.background == "wall":
        renderer.add_mesh("wall", *wall_mesh(distance + 0.45))
    elif spec.background == "table":
        # Below the hand and the forearm stub (which hangs down by up to its 25 cm).
        renderer.add_mesh("table", *table_mesh(0.3))

    stems = keyframe_stems(spec.frames, spec.frame_step)
    depth = np.zeros((spec.frames, intr.height, intr.width))
    clean = np.zeros_like(depth)
    masks = np.zeros(depth.shape, dtype=bool)
    gt_frames: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    frame_params = []
    for i, (stem, theta) in enumerate(zip(stems, poses)):
        ctrl = kin.pose_vertices(shaped.skeleton, t.weights, shaped.vertices, theta, shaped.kappa).points
        surf = tess.W @ ctrl
        renderer.set_vertices("hand", surf, rebuild=False)
        G = kin.bone_transforms(shaped.skeleton, theta, shaped.kappa)
        if spec.forearm:
            # The rest frame's y is the hand's long axis (wrist to middle MCP); the
            # wrist bone itself points towards the index metacarpal.
            R = kin.exp_map(theta[:3])
            fa = forearm_mesh(
                G[0, :3, 3], -R[:, 1], length_m=0.25 * shape.scale,
                wrist_radii_m=(0.029 * shape.scale * shape.palm_width, 0.019 * shape.scale),
                elbow_radii_m=(0.040 * shape.scale, 0.034 * shape.scale), width_axis=R[:, 0])
            if "forearm" in renderer.names:
                renderer.set_vertices("forearm", fa[0], rebuild=False)
            else:
                renderer.add_mesh("forearm", *fa)
        renderer.rebuild()
        res = renderer.render()
        clean[i] = np.where((res.depth >= preset.depth_min_m) & (res.depth <= preset.depth_max_m), res.depth, 0.0)
        masks[i] = res.mask_of("hand") & (clean[i] > 0)
        depth[i] = add_noise(clean[i], intr, noise, np.random.default_rng([spec.subject_seed, spec.motion_seed, i]),
                             normals=res.normal)
        depth[i][(depth[i] < preset.depth_min_m) | (depth[i] > preset.depth_max_m)] = 0.0
        gt_frames[stem] = (surf, tess.triangles)
        heads, tails = kin.joint_positions(shaped.skeleton, theta, shaped.kappa)
        frame_params.append({"stem": stem, "theta": theta.tolist(),
                             "heads": heads.points.tolist(), "tails": tails.points.tolist()})
        _log(f"frame {i + 1}/{spec.frames}: {int(masks[i].sum())} hand pixels", quiet)

    heads0, tails0 = kin.joint_positions(shaped.skeleton, kin.identity_pose(model.n_bones), shaped.kappa)
    params = {
        "format": "ahs-gt",
        "version": __version__,
        "handedness": spec.hand,
        "sensor": preset.name,
        "noise": noise.name,
        "background": spec.background,
        "forearm": spec.forearm,
        "subject_seed": spec.subject_seed,
        "motion_seed": spec.motion_seed,
        "density": spec.density,
        "frame_step": spec.frame_step,
        "subject": subject,
        # CONTRACT.md: shape.bone_lengths_mm (bone name -> mm) is what any simulator's
        # ground truth may carry; the rest is this simulator's own.
        "shape": {**shape.to_json(), "bone_lengths_mm": {
            n: float(v) for n, v in zip(t.bone_names, np.linalg.norm(tails0.points - heads0.points, axis=1) * 1e3)}},
        "kappa": shaped.kappa.tolist(),
        "bone_names": list(t.bone_names),
        "bone_lengths_mm": (np.linalg.norm(tails0.points - heads0.points, axis=1) * 1e3).tolist(),
        "rest_heads": heads0.points.tolist(),
        "rest_tails": tails0.points.tolist(),
        "frames": frame_params,
    }
    rest_surface = tess.W @ shaped.vertices
    unit = intr.depth_unit_m

    def extra(tmp: Path) -> None:
        write_ply(tmp / "gt" / "rest_control.ply", shaped.vertices, t.faces, comment="rest pose control mesh")
        (tmp / "gt" / "masks").mkdir(parents=True, exist_ok=True)
        (tmp / "gt" / "clean").mkdir(parents=True, exist_ok=True)
        for stem, m, c in zip(stems, masks, clean):
            Image.fromarray((m * 255).astype(np.uint8)).save(tmp / "gt" / "masks" / f"{stem}.png")
            Image.fromarray(np.rint(c / unit).astype(np.uint16)).save(tmp / "gt" / "clean" / f"{stem}.png")

    write_sequence(out, intr, stems, depth, GroundTruth(gt_frames, (rest_surface, tess.triangles), params), extra)
    _log(f"wrote {out}", quiet)
    return params
