"""Pinhole depth camera: intrinsics, projection, back-projection, normals from depth.

Conventions (used by every module of the project, the renderer included):

* Camera frame: OpenCV axes, x right, y down, z forward; metres.
* Image coordinates are continuous, with pixel centres on integers: the centre of
  pixel ``(i, j)`` (row ``i``, column ``j``) is ``(u, v) = (j, i)``, as in OpenCV and
  librealsense ("[0,0] refers to the center of the top left pixel",
  librealsense doc/projection.md), so calibrated ``cx, cy`` such as those of the real
  SR305 sequence are used as they are.  A point ``(x, y, z)`` projects to
  ``u = fx x / z + cx``, ``v = fy y / z + cy``.  Mitsuba's film puts pixel centres at
  ``j + 0.5``: its principal point is ``cx + 0.5`` (see
  :func:`ahs.imaging.presets.mitsuba_sensor_dict`).
* Depth images hold z-depth (distance along the optical axis, not along the ray) in
  metres; 0 means "no measurement".

A strided image (``stride = k``) holds every k-th pixel of the full image:
strided pixel ``(a, b)`` is full-resolution pixel ``(k a, k b)`` with centre
``(k b, k a)``, so ``render(stride=k) == render(stride=1)[::k, ::k]``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

#: Largest width or height accepted; real depth sensors stay far below.
MAX_IMAGE_SIDE = 16384

#: Handedness values accepted in intrinsics files.
HANDEDNESS = ("left", "right")


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of a depth camera.

    Attributes:
        width, height: image size in pixels (1 .. MAX_IMAGE_SIDE).
        fx, fy: focal lengths in pixels (finite, > 0).
        cx, cy: principal point in pixels, continuous coordinates (see module doc).
        depth_unit_mm: size of one integer depth step on disk, in millimetres (> 0).
        handedness: "left", "right" or None (unknown).
        sensor: free-text sensor description or None.

    Raises:
        ValueError: on any invalid field (the sequence reader turns it into an
            InputError naming the file).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    depth_unit_mm: float
    handedness: str | None = None
    sensor: str | None = None

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            val = getattr(self, name)
            if isinstance(val, bool) or not isinstance(val, (int, np.integer)):
                if isinstance(val, (float, np.floating)) and float(val).is_integer():
                    object.__setattr__(self, name, int(val))
                else:
                    raise ValueError(f"{name} must be an integer, got {val!r}")
            val = int(getattr(self, name))
            if not 1 <= val <= MAX_IMAGE_SIDE:
                raise ValueError(f"{name} must be in 1..{MAX_IMAGE_SIDE}, got {val}")
            object.__setattr__(self, name, val)
        for name in ("fx", "fy", "cx", "cy", "depth_unit_mm"):
            val = getattr(self, name)
            if isinstance(val, bool) or not isinstance(val, (int, float, np.integer, np.floating)):
                raise ValueError(f"{name} must be a number, got {val!r}")
            val = float(val)
            if not math.isfinite(val):
                raise ValueError(f"{name} must be finite, got {val!r}")
            if name in ("fx", "fy", "depth_unit_mm") and val <= 0:
                raise ValueError(f"{name} must be positive, got {val!r}")
            object.__setattr__(self, name, val)
        if self.handedness is not None and self.handedness not in HANDEDNESS:
            raise ValueError(f"handedness must be one of {HANDEDNESS} or absent, "
                             f"got {self.handedness!r}")
        if self.sensor is not None and not isinstance(self.sensor, str):
            raise ValueError(f"sensor must be a string, got {self.sensor!r}")

    # -- conversions -------------------------------------------------------------------
    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Intrinsics:
        """Build from the ``intrinsics.json`` dictionary of CONTRACT.md.

        Raises:
            ValueError: a required key is missing or a value is invalid.
        """
        if not isinstance(d, dict):
            raise ValueError(f"expected a JSON object, got {type(d).__name__}")
        required = ("width", "height", "fx", "fy", "cx", "cy", "depth_unit_mm")
        missing = [k for k in required if k not in d]
        if missing:
            raise ValueError(f"missing key(s) {', '.join(missing)}")
        return cls(**{k: d[k] for k in required},
                   handedness=d.get("handedness"), sensor=d.get("sensor"))

    def to_dict(self) -> dict[str, Any]:
        """The ``intrinsics.json`` dictionary (optional keys only when set)."""
        d = asdict(self)
        return {k: v for k, v in d.items() if v is not None}

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 camera matrix in this module's pixel convention."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def depth_unit_m(self) -> float:
        """One integer depth step in metres."""
        return self.depth_unit_mm * 1e-3

    def strided_shape(self, stride: int = 1) -> tuple[int, int]:
        """(rows, cols) of the image that keeps every ``stride``-th pixel."""
        _check_stride(stride)
        return (-(-self.height // stride), -(-self.width // stride))


def _check_stride(stride: int) -> None:
    if isinstance(stride, bool) or not isinstance(stride, (int, np.integer)) or stride < 1:
        raise ValueError(f"stride must be a positive integer, got {stride!r}")


# -- pure maths ------------------------------------------------------------------------
def pixel_centers(intr: Intrinsics, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Continuous coordinates of the pixel centres of the (strided) image.

    Returns:
        (u, v): two (H', W') float64 arrays, ``u = k j`` (columns) and
        ``v = k i`` (rows), with ``(H', W') = intr.strided_shape(k)``.
    """
    _check_stride(stride)
    cols = np.arange(0, intr.width, stride, dtype=np.float64)
    rows = np.arange(0, intr.height, stride, dtype=np.float64)
    u, v = np.meshgrid(cols, rows)
    return u, v


def ray_directions(intr: Intrinsics, stride: int = 1) -> np.ndarray:
    """Unnormalised ray directions through the pixel centres, with z = 1.

    Returns:
        (H', W', 3) float64; a point at z-depth ``z`` on pixel ``(i, j)``'s ray is
        ``z * d[i, j]``.
    """
    u, v = pixel_centers(intr, stride)
    return np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], axis=-1)


def project(points: npt.ArrayLike, intr: Intrinsics, min_z: float | None = None) -> np.ndarray:
    """Project camera-frame points to continuous pixel coordinates.

    Args:
        points: (..., 3) metres, camera frame; z must be > 0 for a meaningful result
            (points with z <= 0 give NaN).
        intr: the camera (anything with ``fx, fy, cx, cy``).
        min_z: if given, z is clamped to at least this (metres) instead: a finite
            result everywhere, for energies that must stay evaluable.
    Returns:
        (..., 2) float64 ``(u, v)``; the pixel containing it is ``(floor(v), floor(u))``.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., 3), got {p.shape}")
    z = p[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        zs = np.where(z > 0, z, np.nan) if min_z is None else np.maximum(z, min_z)
        u = intr.fx * p[..., 0] / zs + intr.cx
        v = intr.fy * p[..., 1] / zs + intr.cy
    return np.stack([u, v], axis=-1)


def project_jacobian(points: npt.ArrayLike, intr: Intrinsics) -> np.ndarray:
    """(N, 2, 3) derivative of :func:`project`'s ``(u, v)`` (pixels) with respect to the
    camera-frame point (metres) at points (N, 3) with z > 0."""
    p = np.asarray(points, dtype=np.float64)
    z = p[:, 2]
    J = np.zeros((len(p), 2, 3))
    J[:, 0, 0] = intr.fx / z
    J[:, 0, 2] = -intr.fx * p[:, 0] / (z * z)
    J[:, 1, 1] = intr.fy / z
    J[:, 1, 2] = -intr.fy * p[:, 1] / (z * z)
    return J


def unproject(uv: npt.ArrayLike, z: npt.ArrayLike, intr: Intrinsics) -> np.ndarray:
    """Inverse of :func:`project`: pixel coordinates and z-depth to camera-frame points.

    Args:
        uv: (..., 2) continuous pixel coordinates.
        z: (...) z-depth in metres.
    Returns:
        (..., 3) float64 points in metres.
    """
    uv = np.asarray(uv, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    x = (uv[..., 0] - intr.cx) / intr.fx * z
    y = (uv[..., 1] - intr.cy) / intr.fy * z
    return np.stack([x, y, np.broadcast_to(z, x.shape)], axis=-1)


def backproject_depth(depth: npt.ArrayLike, intr: Intrinsics, stride: int = 1) -> np.ndarray:
    """Back-project a z-depth image to a point image.

    Args:
        depth: (H', W') z-depth in metres (0, negative or non-finite = no measurement),
            either full resolution (stride 1) or the strided image of ``stride``.
        intr: intrinsics of the full-resolution image.
        stride: pixel stride the depth image was taken with.
    Returns:
        (H', W', 3) float64 camera-frame points in metres; NaN where there is no
        measurement.
    """
    z = _check_depth(depth, intr, stride)
    pts = ray_directions(intr, stride) * z[..., None]
    pts[~(z > 0)] = np.nan
    return pts


def points_from_depth(
    depth: npt.ArrayLike, intr: Intrinsics, mask: npt.ArrayLike | None = None, stride: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """The valid measurements of a depth image as a point list.

    Args:
        depth: (H', W') z-depth in metres.
        mask: optional (H', W') bool; only these pixels are kept.
    Returns:
        points (N, 3) float64 metres and pixel indices ``ij`` (N, 2) int64 (row, col)
        of the strided image, in row-major order.
    """
    z = _check_depth(depth, intr, stride)
    keep = z > 0
    if mask is not None:
        m = np.asarray(mask, dtype=bool)
        if m.shape != z.shape:
            raise ValueError(f"mask shape {m.shape} != depth shape {z.shape}")
        keep &= m
    ij = np.argwhere(keep)
    d = ray_directions(intr, stride)[keep]
    return d * z[keep][:, None], ij.astype(np.int64)


def normals_from_depth(
    depth: npt.ArrayLike, intr: Intrinsics, stride: int = 1, max_angle_deg: float = 80.0
) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel surface normals from central differences of the back-projected image.

    ``n = (P[i, j+1] - P[i, j-1]) x (P[i+1, j] - P[i-1, j])``, normalised and flipped
    to face the camera (``n . P < 0``).  A pixel is invalid when it or one of its four
    neighbours has no measurement, on the image border, and at depth discontinuities:
    a neighbour whose depth differs by more than a surface inclined at
    ``max_angle_deg`` to the ray could produce, ``|dz| > tan(max_angle) * z * k / f``
    (k = stride), is taken to lie on another surface.  The test is per side, so a
    pixel next to a silhouette is invalid even if the central difference looks smooth.

    Returns:
        normals (H', W', 3) float64 unit vectors (NaN where invalid) and valid (H', W') bool.
    """
    z = _check_depth(depth, intr, stride)
    P = backproject_depth(z, intr, stride)
    h, w = z.shape
    valid = np.zeros((h, w), dtype=bool)
    normals = np.full((h, w, 3), np.nan)
    if h < 3 or w < 3:
        return normals, valid
    zc = z[1:-1, 1:-1]
    tan_max = math.tan(math.radians(max_angle_deg))
    ok = zc > 0
    for dz_n, f in ((z[1:-1, 2:], intr.fx), (z[1:-1, :-2], intr.fx),
                    (z[2:, 1:-1], intr.fy), (z[:-2, 1:-1], intr.fy)):
        ok &= dz_n > 0
        with np.errstate(invalid="ignore"):
            ok &= np.abs(dz_n - zc) <= tan_max * zc * stride / f
    du = P[1:-1, 2:] - P[1:-1, :-2]
    dv = P[2:, 1:-1] - P[:-2, 1:-1]
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1)
    with np.errstate(invalid="ignore"):
        ok &= norm > 0
    n_ok = n[ok] / norm[ok][:, None]
    # Orient towards the camera: the camera sits at the origin, so the vector from the
    # surface to it is -P.
    flip = np.einsum("ij,ij->i", n_ok, P[1:-1, 1:-1][ok]) > 0
    n_ok[flip] *= -1.0
    inner = normals[1:-1, 1:-1]
    inner[ok] = n_ok
    valid[1:-1, 1:-1] = ok
    return normals, valid


def incidence_angle(normals: npt.ArrayLike, intr: Intrinsics, stride: int = 1) -> np.ndarray:
    """Angle between each pixel's viewing ray and the surface normal.

    Args:
        normals: (H', W', 3) unit normals (NaN where unknown).
    Returns:
        (H', W') float64 radians in [0, pi/2] (0 = facing the camera; NaN where unknown).
    """
    n = np.asarray(normals, dtype=np.float64)
    d = ray_directions(intr, stride)
    if n.shape != d.shape:
        raise ValueError(f"normals shape {n.shape} != image shape {d.shape}")
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    c = np.abs(np.einsum("...k,...k->...", n, d))
    return np.arccos(np.clip(c, 0.0, 1.0))


def pixel_area_m2(depth: npt.ArrayLike, intr: Intrinsics, stride: int = 1) -> np.ndarray:
    """Area (m^2) that each pixel covers on a fronto-parallel surface at its depth.

    ``(k z / fx) (k z / fy)``; 0 where there is no measurement.  Used for metric
    region sizes in segmentation.
    """
    z = _check_depth(depth, intr, stride)
    zz = np.where(z > 0, z, 0.0)
    return (stride * zz / intr.fx) * (stride * zz / intr.fy)


def _check_depth(depth: npt.ArrayLike, intr: Intrinsics, stride: int) -> np.ndarray:
    z = np.asarray(depth, dtype=np.float64)
    exp = intr.strided_shape(stride)
    if z.shape != exp:
        raise ValueError(f"depth image has shape {z.shape}, expected {exp} for "
                         f"{intr.width}x{intr.height} at stride {stride}")
    return np.where(np.isfinite(z), z, 0.0)
