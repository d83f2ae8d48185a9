"""Sensor presets (``scenes/*.xml``) and simple scene geometry (wall, table, forearm stub).

Each preset is a Mitsuba 3 scene file with one ``perspective`` sensor; Mitsuba loads it
as is (``mi.load_file``), and :func:`load_preset` parses the same file with
``xml.etree`` into :class:`Intrinsics` plus the working range.  Metadata Mitsuba does
not know (depth unit, range, name, noise model) are scene ``<default>`` parameters,
because Mitsuba rejects unknown plugin properties ("unreferenced property").  The
intrinsics are derived from the sensor the way Mitsuba's perspective camera uses them
(measured with ``sensor.sample_ray`` on this machine):

    fx = fy = W / (2 tan(fov / 2))             (fov_axis "x"; "y": H / (2 tan(fov / 2)))
    cx = W / 2 - principal_point_offset_x * W
    cy = H / 2 - principal_point_offset_y * H

with the sensor rotated 180 degrees about z (``to_world = scale(-1, -1, 1)``) so that
Mitsuba's camera frame is the project's OpenCV frame.

Mesh helpers return ``(V (N, 3) float64 metres, F (M, 3) int64)`` in the camera frame,
wound counter-clockwise seen from outside (planes: seen from the camera side).
"""

from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from ahs.errors import InputError
from ahs.resources import shipped_dir
from ahs.imaging.camera import Intrinsics

#: Preset name -> file in the scenes folder.
PRESET_FILES = {
    "kinect_v1": "kinect_v1.xml",
    "kinect_v2": "kinect_v2.xml",
    "sr300": "realsense_sr300.xml",
    "sr305": "realsense_sr300.xml",
}


def scenes_dir() -> Path:
    """The folder of the preset XMLs: ``$AHS_SCENES``, else the shipped scenes
    (:func:`ahs.resources.shipped_dir`: the checkout's ``scenes/`` or the wheel's copy)."""
    env = os.environ.get("AHS_SCENES")
    return Path(env) if env else shipped_dir("scenes")


@dataclass(frozen=True)
class SensorPreset:
    """A depth sensor described by a preset XML.

    Attributes:
        name: preset name (e.g. "kinect_v1").
        intrinsics: pinhole intrinsics, depth unit and sensor description.
        depth_min_m, depth_max_m: working range in metres (z-depth).
        noise_model: name of the matching :mod:`ahs.imaging.noise` preset.
        path: the XML file.
    """

    name: str
    intrinsics: Intrinsics
    depth_min_m: float
    depth_max_m: float
    noise_model: str
    path: Path


def preset_names() -> tuple[str, ...]:
    """Names accepted by :func:`load_preset`."""
    return tuple(PRESET_FILES)


def load_preset(name_or_path: str | Path) -> SensorPreset:
    """Load a preset by name (see :data:`PRESET_FILES`) or from an XML path.

    Raises:
        InputError: unknown name, missing/unparsable file, or a sensor this loader
            cannot express as pinhole intrinsics.
    """
    key = str(name_or_path)
    if key in PRESET_FILES:
        path = scenes_dir() / PRESET_FILES[key]
        name = key
    else:
        path = Path(name_or_path)
        name = path.stem
        if path.suffix.lower() != ".xml":
            raise InputError(f"unknown sensor preset {key!r}; known: "
                             f"{', '.join(PRESET_FILES)} (or a path to a scene XML)")
    if not path.is_file():
        raise InputError("no such sensor preset file", path)
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise InputError(f"not valid XML ({exc})", path) from None
    defaults = {d.get("name"): d.get("value") for d in root.iter("default")}

    def resolve(val: str | None, what: str) -> str:
        if val is None:
            raise InputError(f"missing {what}", path)
        if val.startswith("$"):
            if val[1:] not in defaults:
                raise InputError(f"{what} refers to undefined parameter {val}", path)
            return str(defaults[val[1:]])
        return val

    def num(val: str | None, what: str) -> float:
        s = resolve(val, what)
        try:
            x = float(s)
        except ValueError:
            raise InputError(f"{what} is not a number: {s!r}", path) from None
        if not math.isfinite(x):
            raise InputError(f"{what} is not finite: {s!r}", path)
        return x

    sensors = [s for s in root.iter("sensor")]
    if len(sensors) != 1 or sensors[0].get("type") != "perspective":
        raise InputError("expected exactly one <sensor type=\"perspective\">", path)
    sensor = sensors[0]
    props = {c.get("name"): c.get("value") for c in sensor if c.get("name") is not None}
    film = sensor.find("film")
    if film is None:
        raise InputError("the sensor has no <film>", path)
    fprops = {c.get("name"): c.get("value") for c in film if c.get("name") is not None}
    width = int(num(fprops.get("width"), "film width"))
    height = int(num(fprops.get("height"), "film height"))
    fov = num(props.get("fov"), "sensor fov")
    axis = resolve(props.get("fov_axis", "x"), "fov_axis")
    if axis not in ("x", "y"):
        raise InputError(f"fov_axis {axis!r} is not supported (use x or y)", path)
    half = math.tan(math.radians(fov) / 2)
    f = width / (2 * half) if axis == "x" else height / (2 * half)
    ppx = num(props.get("principal_point_offset_x", "0"), "principal_point_offset_x")
    ppy = num(props.get("principal_point_offset_y", "0"), "principal_point_offset_y")
    try:
        # Mitsuba's film centres pixels at j + 0.5; ours at j (camera.py).
        intr = Intrinsics(width, height, f, f, width / 2 - ppx * width - 0.5,
                          height / 2 - ppy * height - 0.5,
                          num(defaults.get("depth_unit_mm"), "<default name=\"depth_unit_mm\">"),
                          sensor=defaults.get("sensor_name"))
    except ValueError as exc:
        raise InputError(str(exc), path) from None
    dmin = num(defaults.get("depth_min_m"), "<default name=\"depth_min_m\">")
    dmax = num(defaults.get("depth_max_m"), "<default name=\"depth_max_m\">")
    if not 0 <= dmin < dmax:
        raise InputError(f"depth range {dmin}..{dmax} m is empty", path)
    return SensorPreset(name, intr, dmin, dmax, defaults.get("noise_model", "none"), path)


def mitsuba_sensor_dict(intr: Intrinsics, near_clip: float = 1e-3, far_clip: float = 1e4,
                        integrator_film: bool = True) -> dict[str, Any]:
    """A Mitsuba ``perspective`` sensor dict equivalent to ``intr`` (for figures/previews).

    Mitsuba's perspective camera has square pixels, so ``fx`` must equal ``fy``.  The
    film has a box filter and the sampler one unjittered sample per pixel, so each pixel
    sees exactly the ray through its centre.

    Raises:
        ValueError: fx != fy (relative difference above 1e-9).
    """
    if abs(intr.fx - intr.fy) > 1e-9 * intr.fx:
        raise ValueError(f"Mitsuba's perspective sensor needs fx == fy, got {intr.fx}, {intr.fy}")
    from ahs.imaging.variant import ensure_variant

    ensure_variant()
    import mitsuba as mi

    d: dict[str, Any] = {
        "type": "perspective",
        "fov": math.degrees(2 * math.atan(intr.width / (2 * intr.fx))),
        "fov_axis": "x",
        "principal_point_offset_x": (intr.width / 2 - intr.cx - 0.5) / intr.width,
        "principal_point_offset_y": (intr.height / 2 - intr.cy - 0.5) / intr.height,
        "near_clip": near_clip,
        "far_clip": far_clip,
        "to_world": mi.ScalarTransform4f().scale([-1.0, -1.0, 1.0]),
        "sampler": {"type": "stratified", "sample_count": 1, "jitter": False},
    }
    if integrator_film:
        d["film"] = {"type": "hdrfilm", "width": intr.width, "height": intr.height,
                     "rfilter": {"type": "box"}, "pixel_format": "luminance"}
    return d


# -- scene geometry --------------------------------------------------------------------
def plane_mesh(center: npt.ArrayLike, normal: npt.ArrayLike, size: tuple[float, float],
               up: npt.ArrayLike = (0.0, -1.0, 0.0), divisions: int = 1
               ) -> tuple[np.ndarray, np.ndarray]:
    """A rectangle of ``size = (width, height)`` metres centred at ``center``.

    Args:
        normal: the side the rectangle faces (its front); need not be unit length.
        up: a direction in the plane for the "height" side (projected onto the plane).
        divisions: quads per side (a tessellated plane renders the same; more vertices
            help a simulator that deforms or textures it).
    Returns:
        (V, F): ((d+1)^2, 3) metres and (2 d^2, 3) faces, counter-clockwise seen from
        the front.
    """
    n = _unit(normal)
    u_up = np.asarray(up, dtype=np.float64)
    u_up = u_up - n * (u_up @ n)
    if np.linalg.norm(u_up) < 1e-9:
        raise ValueError("'up' must not be parallel to the normal")
    u_up = _unit(u_up)
    right = np.cross(u_up, n)  # (right, up, n) right-handed: CCW seen from the front
    d = int(divisions)
    if d < 1:
        raise ValueError("divisions must be >= 1")
    s = np.linspace(-0.5, 0.5, d + 1)
    a, b = np.meshgrid(s * size[0], s * size[1])
    V = np.asarray(center, dtype=np.float64) + a.reshape(-1, 1) * right + b.reshape(-1, 1) * u_up
    idx = np.arange((d + 1) ** 2).reshape(d + 1, d + 1)
    q0, q1 = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    q2, q3 = idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    F = np.concatenate([np.stack([q0, q1, q2], 1), np.stack([q0, q2, q3], 1)])
    return V, F.astype(np.int64)


def wall_mesh(distance_m: float, size: tuple[float, float] = (4.0, 3.0),
              center_xy: tuple[float, float] = (0.0, 0.0),
              tilt_deg: tuple[float, float] = (0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """A wall facing the camera at z-depth ``distance_m`` (its centre), for a background.

    Args:
        size: (width, height) in metres; the default covers the field of view of every
            preset at 1.5 m.
        tilt_deg: rotation of the wall about the camera's y axis then x axis, degrees
            (0, 0 = fronto-parallel).
    """
    ay, ax = (math.radians(t) for t in tilt_deg)
    n = np.array([0.0, 0.0, -1.0])
    ry = np.array([[math.cos(ay), 0, math.sin(ay)], [0, 1, 0], [-math.sin(ay), 0, math.cos(ay)]])
    rx = np.array([[1, 0, 0], [0, math.cos(ax), -math.sin(ax)], [0, math.sin(ax), math.cos(ax)]])
    R = rx @ ry
    c = np.array([center_xy[0], center_xy[1], distance_m], dtype=np.float64)
    return plane_mesh(c, R @ n, size, up=R @ np.array([0.0, -1.0, 0.0]))


def table_mesh(height_below_camera_m: float, z_range_m: tuple[float, float] = (0.2, 2.0),
               width_m: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """A horizontal table top ``height_below_camera_m`` below the optical centre.

    The camera frame's y axis points down, so the table is the plane
    ``y = height_below_camera_m``, facing up (normal -y), spanning ``z_range_m``.
    """
    z0, z1 = z_range_m
    c = np.array([0.0, height_below_camera_m, 0.5 * (z0 + z1)])
    return plane_mesh(c, (0.0, -1.0, 0.0), (width_m, z1 - z0), up=(0.0, 0.0, 1.0))


def forearm_mesh(
    wrist: npt.ArrayLike,
    direction: npt.ArrayLike,
    length_m: float = 0.25,
    wrist_radii_m: tuple[float, float] = (0.029, 0.019),
    elbow_radii_m: tuple[float, float] = (0.040, 0.034),
    width_axis: npt.ArrayLike | None = None,
    segments: int = 32,
    rings: int = 8,
) -> tuple[np.ndarray, np.ndarray]:
    """A capped elliptical frustum continuing the hand from the wrist towards the elbow.

    The default size is a plausible adult forearm: wrist breadth 5.8 cm and thickness
    3.8 cm, 8 x 6.8 cm below the elbow, 25 cm long (cf. the ANSUR II survey, Gordon et
    al. 2014: wrist breadth ~5.5-6.5 cm, forearm circumference ~25-30 cm).

    Args:
        wrist: (3,) centre of the wrist cross-section, metres, camera frame.
        direction: (3,) from the wrist towards the elbow (normalised here).
        wrist_radii_m, elbow_radii_m: (semi-axis along ``width_axis``, semi-axis across).
        width_axis: the direction of the first semi-axis (the palm's side-to-side axis);
            default: perpendicular to ``direction`` and as close as possible to the
            image plane, so that the wide side faces the camera.
        segments: vertices around each ring; rings: rings along the length (>= 2).
    Returns:
        (V, F) closed, outward-facing triangle mesh.
    """
    c0 = np.asarray(wrist, dtype=np.float64)
    a = _unit(direction)
    if width_axis is None:
        # The camera's z axis projected out: the width axis then lies in the plane
        # spanned by `a` and the image plane, perpendicular to a.
        w = np.cross(a, np.array([0.0, 0.0, 1.0]))
        if np.linalg.norm(w) < 1e-6:
            w = np.array([1.0, 0.0, 0.0])
    else:
        w = np.asarray(width_axis, dtype=np.float64)
    w = w - a * (w @ a)
    if np.linalg.norm(w) < 1e-9:
        raise ValueError("width_axis must not be parallel to direction")
    w = _unit(w)
    t = np.cross(a, w)
    if segments < 3 or rings < 2:
        raise ValueError("need segments >= 3 and rings >= 2")
    phi = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    s = np.linspace(0.0, 1.0, rings)
    ra = (1 - s)[:, None] * wrist_radii_m[0] + s[:, None] * elbow_radii_m[0]
    rb = (1 - s)[:, None] * wrist_radii_m[1] + s[:, None] * elbow_radii_m[1]
    ring_pts = (c0 + (s * length_m)[:, None, None] * a
                + (ra * np.cos(phi))[..., None] * w + (rb * np.sin(phi))[..., None] * t)
    V = [ring_pts.reshape(-1, 3), c0[None], (c0 + length_m * a)[None]]
    V = np.concatenate(V)
    n_ring = rings * segments
    wrist_c, elbow_c = n_ring, n_ring + 1
    F = []
    for r in range(rings - 1):
        for k in range(segments):
            i0 = r * segments + k
            i1 = r * segments + (k + 1) % segments
            j0, j1 = i0 + segments, i1 + segments
            # (w, t, a) is right-handed, phi runs w -> t; outward CCW: i0, j0, j1 / i0, j1, i1
            F.append((i0, i1, j1))
            F.append((i0, j1, j0))
    for k in range(segments):
        F.append((wrist_c, (k + 1) % segments, k))  # cap facing -a
        base = (rings - 1) * segments
        F.append((elbow_c, base + k, base + (k + 1) % segments))  # cap facing +a
    F = np.asarray(F, dtype=np.int64)
    return V, _orient_outward(V, F)


def ellipsoid_mesh(center: npt.ArrayLike, radii: npt.ArrayLike,
                   rotation: npt.ArrayLike | None = None, n_lat: int = 24, n_lon: int = 48) -> tuple[np.ndarray, np.ndarray]:
    """A UV-tessellated ellipsoid (outward faces), e.g. a simple hand proxy or a ball.

    Args:
        radii: (3,) semi-axes along the columns of ``rotation`` (default: camera axes).
        rotation: optional (3, 3) rotation matrix.
    """
    c = np.asarray(center, dtype=np.float64)
    r = np.asarray(radii, dtype=np.float64)
    R = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
    theta = np.linspace(0, np.pi, n_lat + 1)[1:-1]
    phi = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    unit = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1)
    unit = unit.reshape(-1, 3)
    unit = np.concatenate([unit, [[0, 0, 1.0]], [[0, 0, -1.0]]])
    V = c + (unit * r) @ R.T
    top, bot = len(unit) - 2, len(unit) - 1
    F = []
    for i in range(n_lat - 2):
        for j in range(n_lon):
            a0, a1 = i * n_lon + j, i * n_lon + (j + 1) % n_lon
            b0, b1 = a0 + n_lon, a1 + n_lon
            F += [(a0, b0, b1), (a0, b1, a1)]
    last = (n_lat - 2) * n_lon
    for j in range(n_lon):
        F.append((top, j, (j + 1) % n_lon))
        F.append((bot, last + (j + 1) % n_lon, last + j))
    F = np.asarray(F, dtype=np.int64)
    return V, _orient_outward(V, F)


def box_mesh(center: npt.ArrayLike, size: npt.ArrayLike, rotation: npt.ArrayLike | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
    """An axis-aligned (then rotated) box of ``size = (sx, sy, sz)`` metres, outward faces."""
    c = np.asarray(center, dtype=np.float64)
    h = 0.5 * np.asarray(size, dtype=np.float64)
    R = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
    V = c + (corners * h) @ R.T
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    F = np.array([t for q in quads for t in ((q[0], q[1], q[2]), (q[0], q[2], q[3]))], np.int64)
    return V, _orient_outward(V, F)


def _unit(v: npt.ArrayLike) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v)
    if not n > 0:
        raise ValueError("zero-length direction")
    return v / n


def _orient_outward(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Flip faces whose normal points towards the centroid (valid for star-shaped meshes)."""
    c = V.mean(axis=0)
    p = V[F]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    out = np.einsum("ij,ij->i", n, p.mean(axis=1) - c) < 0
    F = F.copy()
    F[out] = F[out][:, ::-1]
    return F
