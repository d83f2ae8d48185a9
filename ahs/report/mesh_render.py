"""Shaded preview renders of a hand mesh with Mitsuba 3, as sRGB PNG bytes.

The camera, lights, integrator and material come from ``scenes/preview.xml``; this
module adds the mesh (an ``mi.Mesh`` built from the arrays) and frames it: the
camera looks at the centre of the mesh's bounding box from a distance set by its
bounding radius and the field of view, so any mesh in metres -- a hand in the
sensor frame at 0.5 m or a template at the origin -- fills the image the same way.

Colour handling: Mitsuba renders in linear RGB.  Per-vertex colours are given in
sRGB (display encoded, as colours are usually stored) and decoded to linear before
rendering; the rendered linear RGBA is composited onto the background in linear
light and then encoded with the sRGB transfer function into an 8-bit PNG.  Writing
the linear film straight to 8 bits would make every preview too dark.
"""

from __future__ import annotations

import io
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from ahs.errors import InputError
from ahs.resources import shipped_dir

__all__ = ["PREVIEW_SCENE", "DEFAULT_COLOR", "preview_scene_path", "render_mesh_png",
           "srgb_to_linear", "linear_to_srgb"]

#: File name of the preview scene in the scenes folder.
PREVIEW_SCENE = "preview.xml"
#: sRGB colour of the mesh when no per-vertex colours are given (a light skin tone).
DEFAULT_COLOR = (0.86, 0.69, 0.58)
#: Object id of the material in the preview scene.
_MATERIAL_ID = "hand_material"
#: Margin around the bounding sphere (1.0: the sphere touches the narrower image side).
_FRAME_MARGIN = 1.12


def preview_scene_path() -> Path:
    """The preview scene: ``$AHS_SCENES/preview.xml`` if that exists, else the shipped
    ``scenes/preview.xml`` (:func:`ahs.resources.shipped_dir`, as the sensor presets).

    Raises:
        InputError: no preview scene in either place.
    """
    candidates = []
    env = os.environ.get("AHS_SCENES")
    if env:
        candidates.append(Path(env) / PREVIEW_SCENE)
    candidates.append(shipped_dir("scenes") / PREVIEW_SCENE)
    for p in candidates:
        if p.is_file():
            return p
    raise InputError("the mesh preview scene is missing; looked for "
                     + ", ".join(str(p) for p in candidates)
                     + " (it ships in the repository's scenes/ folder and in the wheel)")


def srgb_to_linear(c: npt.ArrayLike) -> np.ndarray:
    """sRGB decoding (IEC 61966-2-1): display-encoded values in [0, 1] -> linear."""
    c = np.clip(np.asarray(c, dtype=np.float64), 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(c: npt.ArrayLike) -> np.ndarray:
    """sRGB encoding (IEC 61966-2-1): linear values -> display-encoded, in [0, 1]."""
    c = np.clip(np.asarray(c, dtype=np.float64), 0.0, 1.0)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * c ** (1.0 / 2.4) - 0.055)


def _vec(v: npt.ArrayLike) -> str:
    """A 3-vector as a scene-parameter string "x, y, z"."""
    return ", ".join(repr(float(x)) for x in np.asarray(v, dtype=np.float64))


def _scene_objects(scene: Any) -> dict[str, Any]:
    """Top-level objects of a loaded scene by id (the material is not reachable
    through any accessor of ``mi.Scene``, only through its traversal)."""
    import mitsuba as mi

    class Collect(mi.TraversalCallback):
        def __init__(self) -> None:
            super().__init__()
            self.objects: dict[str, Any] = {}

        def put(self, name: str, value: Any, flags: Any, cpptype: Any = None) -> None:
            if isinstance(value, mi.Object):
                self.objects[name] = value

    cb = Collect()
    scene.traverse(cb)
    return cb.objects


def _check_mesh(vertices: npt.ArrayLike, faces: npt.ArrayLike,
                colors: npt.ArrayLike | None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces)
    if V.ndim != 2 or V.shape[1] != 3 or len(V) < 3:
        raise InputError(f"mesh vertices must be an (N, 3) array with N >= 3, got {V.shape}")
    if not np.isfinite(V).all():
        raise InputError("mesh vertices contain NaN or infinite coordinates")
    if F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
        raise InputError(f"mesh faces must be an (F, 3) array with F >= 1, got {F.shape}")
    if not np.issubdtype(F.dtype, np.integer):
        if not np.array_equal(F, np.round(F)):
            raise InputError("mesh faces must hold integer vertex indices")
        F = F.astype(np.int64)
    if F.min() < 0 or F.max() >= len(V):
        raise InputError(f"mesh faces index vertices outside 0..{len(V) - 1}")
    C = None
    if colors is not None:
        C = np.asarray(colors, dtype=np.float64)
        if C.shape != V.shape:
            raise InputError(f"per-vertex colors must have shape {V.shape}, got {C.shape}")
        if not np.isfinite(C).all() or C.min() < 0.0 or C.max() > 1.0:
            raise InputError("per-vertex colors must be sRGB values in [0, 1]")
    return V, F.astype(np.uint32), C


def render_mesh_png(vertices: npt.ArrayLike, faces: npt.ArrayLike, width: int = 480,
                    height: int = 360, spp: int = 16, colors: npt.ArrayLike | None = None,
                    view_dir: npt.ArrayLike = (0.0, 0.0, 1.0),
                    up: npt.ArrayLike = (0.0, -1.0, 0.0),
                    background: tuple[float, float, float] = (1.0, 1.0, 1.0),
                    seed: int = 0) -> bytes:
    """A shaded render of a triangle mesh as PNG bytes (8-bit sRGB, RGB).

    Args:
        vertices: (N, 3) vertex positions in metres (any frame).
        faces: (F, 3) vertex indices of the triangles (either winding: the material
            is two-sided).
        width, height: image size in pixels.
        spp: samples per pixel (noise falls as 1/sqrt(spp); 4 is enough for tests).
        colors: optional (N, 3) per-vertex colours, sRGB-encoded in [0, 1];
            default one skin tone (:data:`DEFAULT_COLOR`).
        view_dir: direction the camera looks along (world frame, need not be unit).
            The default +z with ``up`` = -y is the project's camera frame (OpenCV: x
            right, y down), i.e. the hand as the depth sensor sees it.
        up: the world direction that appears upwards in the image.
        background: sRGB colour of pixels the mesh does not cover.
        seed: sampler seed (same inputs and seed give the same image).
    Returns:
        PNG file bytes of a (height, width) RGB image.
    Raises:
        InputError: malformed mesh/colours, a degenerate (zero-size) mesh, ``up``
            parallel to ``view_dir``, or a missing preview scene.
    """
    import mitsuba as mi
    from PIL import Image

    from ahs.imaging.variant import ensure_variant

    width, height, spp = int(width), int(height), int(spp)
    if width < 1 or height < 1 or spp < 1:
        raise InputError(f"width, height and spp must be >= 1, got {width}, {height}, {spp}")
    V, F, C = _check_mesh(vertices, faces, colors)

    # Framing: look at the bounding-box centre from the distance at which the
    # bounding sphere (plus a margin) fits the narrower field of view.
    lo, hi = V.min(axis=0), V.max(axis=0)
    centre = 0.5 * (lo + hi)
    radius = float(np.linalg.norm(V - centre, axis=1).max())
    if not radius > 0.0:
        raise InputError("the mesh has zero extent (all vertices coincide)")
    fov_deg = 30.0
    dist = _FRAME_MARGIN * radius / math.sin(math.radians(fov_deg) / 2.0)
    fwd = np.asarray(view_dir, dtype=np.float64)
    if fwd.shape != (3,) or not np.linalg.norm(fwd) > 0:
        raise InputError(f"view_dir must be a non-zero 3-vector, got {view_dir!r}")
    fwd = fwd / np.linalg.norm(fwd)
    up_v = np.asarray(up, dtype=np.float64)
    up_v = up_v - fwd * float(up_v @ fwd)  # orthogonalise: lookat needs up ⟂ view
    if up_v.shape != (3,) or not np.linalg.norm(up_v) > 1e-9:
        raise InputError(f"up {up!r} must be a 3-vector not parallel to view_dir {view_dir!r}")
    up_v = up_v / np.linalg.norm(up_v)
    right = np.cross(fwd, up_v)  # image right for Mitsuba's look-at camera
    origin = centre - dist * fwd
    # Key light from the camera's upper left, about 50 degrees off the view axis so
    # that the shading shows the shape; the direction it travels points away from there.
    towards_light = -0.7 * fwd + 0.7 * up_v - 0.5 * right
    key_direction = -towards_light / np.linalg.norm(towards_light)

    ensure_variant()
    params = {
        "width": str(width), "height": str(height), "spp": str(spp), "fov": repr(fov_deg),
        "origin": _vec(origin), "target": _vec(centre), "up": _vec(up_v),
        "near_clip": repr(max(dist - 1.5 * radius, 1e-3 * dist)),
        "far_clip": repr(dist + 1.5 * radius),
        "key_direction": _vec(key_direction),
    }
    base = mi.load_file(str(preview_scene_path()), **params)
    objects = _scene_objects(base)
    if _MATERIAL_ID not in objects:
        raise InputError(f"{preview_scene_path()}: no BSDF with id {_MATERIAL_ID!r}")

    mesh = mi.Mesh("hand", len(V), len(F), has_vertex_normals=True)
    mp = mi.traverse(mesh)
    mp["vertex_positions"] = mi.Float(V.astype(np.float32).ravel())
    mp["faces"] = mi.UInt32(F.ravel())
    lin = srgb_to_linear(np.broadcast_to(DEFAULT_COLOR, V.shape) if C is None else C)
    mesh.add_attribute("vertex_color", 3, mi.Float(lin.astype(np.float32).ravel()))
    mp.update()  # recomputes the bounding box and the smooth vertex normals
    mesh.set_bsdf(objects[_MATERIAL_ID])

    scene_dict: dict[str, Any] = {"type": "scene", "integrator": base.integrator(),
                                  "camera": base.sensors()[0], "hand": mesh}
    for k, em in enumerate(base.emitters()):
        scene_dict[f"emitter_{k}"] = em
    scene = mi.load_dict(scene_dict)
    rgba = np.asarray(mi.render(scene, spp=spp, seed=seed), dtype=np.float64)  # (H, W, 4)

    # The film's RGB is already weighted by coverage (missed samples add 0), so the
    # "over" composite in linear light is rgb + (1 - alpha) * background.
    alpha = np.clip(rgba[..., 3:4], 0.0, 1.0)
    lin_img = rgba[..., :3] + (1.0 - alpha) * srgb_to_linear(background)
    img8 = np.round(linear_to_srgb(lin_img) * 255.0).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(img8).save(buf, format="PNG")
    return buf.getvalue()
