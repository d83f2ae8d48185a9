"""Depth sensor noise models, deterministic for a seed.

A :class:`NoiseModel` turns a noiseless z-depth image (from :mod:`ahs.imaging.render`)
into a plausible sensor frame.  Steps, in this order (each one optional):

1. **Lateral noise / edge jitter**: every pixel takes its depth from a pixel displaced
   by Gaussian offsets of ``sigma_L(theta)`` pixels (nearest neighbour, so no new depth
   values appear; the shifts of the ICL-NUIM simulator, Handa et al. ICRA 2014, without
   its bilinear blending).  With Nguyen, Izadi & Lovell (3DIMPVT 2012, "Modeling Kinect
   Sensor Noise for Improved 3D Reconstruction and Tracking"):
   ``sigma_L(theta) = 0.8 + 0.035 theta / (pi/2 - theta)`` px for the Kinect v1.
2. **Flying pixels**: a pixel next to a depth discontinuity becomes, with probability
   ``flying_pixel_prob``, a mixture ``a z_near + (1 - a) z_far``, ``a ~ U(0, 1)``
   (time-of-flight sensors integrate light from both surfaces).
3. **Edge dropouts**: a pixel on the far side of a discontinuity is lost with
   probability ``edge_dropout_prob`` (proxy for the projector shadow of structured light).
4. **Grazing-angle dropouts**: probability
   ``p(theta) = p0 + (1 - p0) / (1 + exp(-(theta - theta_50) / width))`` that rises
   with the incidence angle between the ray and the surface normal.
5. **Axial noise**: ``z += sigma_z(z, theta) n``, ``n ~ N(0, 1)`` (optionally spatially
   correlated, see ``axial_corr_px``) with
   ``sigma_z = a0 + a1 z + a2 (z - z0)^2 + k z^p theta^2 / (pi/2 - theta)^2`` metres.
   Kinect v1 (Nguyen et al. 2012): ``0.0012 + 0.0019 (z - 0.4)^2 + 0.0001 / sqrt(z)
   theta^2 / (pi/2 - theta)^2``.
6. **Range clipping** to ``[min_depth_m, max_depth_m]`` (0 outside).
7. **Quantisation**: optional disparity quantisation of triangulation sensors (the Kinect
   v1 reports disparity in 1/8 px steps: ``z = f b / (round(8 f b / z) / 8)``,
   Khoshelham & Elberink, Sensors 2012; f b = 580 px x 0.075 m), then rounding to the
   depth unit of the intrinsics (what the 16-bit PNG stores).

Incidence angles come from the renderer's exact normals when given, else from normals
estimated on the depth image (:func:`ahs.imaging.camera.normals_from_depth`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from ahs.imaging.camera import Intrinsics, incidence_angle, normals_from_depth


@dataclass(frozen=True)
class NoiseModel:
    """Parameters of the noise pipeline (module docstring); all lengths in metres.

    The default instance is the identity (no noise, no clipping, no quantisation).
    """

    name: str = "none"
    # axial: sigma_z = a0 + a1 z + a2 (z - z0)^2 + angle_k z^angle_p theta^2/(pi/2-theta)^2
    axial_a0_m: float = 0.0
    axial_a1: float = 0.0
    axial_a2_per_m: float = 0.0
    axial_z0_m: float = 0.0
    axial_angle_k_m: float = 0.0
    axial_angle_p: float = 0.0
    #: Gaussian correlation length (px) of the axial noise field; 0 = white noise.
    axial_corr_px: float = 0.0
    # lateral: sigma_L = lateral_px + lateral_angle_px theta / (pi/2 - theta), pixels
    lateral_px: float = 0.0
    lateral_angle_px: float = 0.0
    # grazing-angle dropouts
    dropout_base_prob: float = 0.0
    dropout_angle_deg: float = 90.0
    dropout_width_deg: float = 3.0
    # depth discontinuities
    discontinuity_m: float = 0.02
    flying_pixel_prob: float = 0.0
    edge_dropout_prob: float = 0.0
    # range and quantisation
    min_depth_m: float = 0.0
    max_depth_m: float = math.inf
    disparity_fb_px_m: float = 0.0
    disparity_step_px: float = 0.125
    quantise: bool = False

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ("name", "quantise"):
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v):
                raise ValueError(f"{f.name} must be a number, got {v!r}")
            if f.name not in ("axial_a1", "axial_z0_m", "axial_angle_p", "max_depth_m") and v < 0:
                raise ValueError(f"{f.name} must be >= 0, got {v!r}")
        for p in ("dropout_base_prob", "flying_pixel_prob", "edge_dropout_prob"):
            if getattr(self, p) > 1:
                raise ValueError(f"{p} must be a probability, got {getattr(self, p)!r}")
        if not self.max_depth_m > self.min_depth_m:
            raise ValueError("max_depth_m must exceed min_depth_m")
        if self.dropout_width_deg <= 0 or self.disparity_step_px <= 0:
            raise ValueError("dropout_width_deg and disparity_step_px must be > 0")

    # -- the laws ------------------------------------------------------------------
    def axial_sigma(self, z: npt.ArrayLike, theta: npt.ArrayLike | float = 0.0) -> np.ndarray:
        """sigma_z(z, theta) in metres for z-depth ``z`` (m) and incidence ``theta`` (rad)."""
        z = np.asarray(z, dtype=np.float64)
        th = np.clip(np.asarray(theta, dtype=np.float64), 0.0, np.pi / 2 - 1e-3)
        s = self.axial_a0_m + self.axial_a1 * z + self.axial_a2_per_m * (z - self.axial_z0_m) ** 2
        if self.axial_angle_k_m:
            with np.errstate(divide="ignore", invalid="ignore"):
                zp = np.where(z > 0, np.abs(z) ** self.axial_angle_p, 0.0)
            s = s + self.axial_angle_k_m * zp * th**2 / (np.pi / 2 - th) ** 2
        return np.maximum(s, 0.0)

    def lateral_sigma_px(self, theta: npt.ArrayLike | float = 0.0) -> np.ndarray:
        """sigma_L(theta) in full-resolution pixels."""
        th = np.clip(np.asarray(theta, dtype=np.float64), 0.0, np.pi / 2 - 1e-3)
        return self.lateral_px + self.lateral_angle_px * th / (np.pi / 2 - th)

    def dropout_prob(self, theta: npt.ArrayLike | float) -> np.ndarray:
        """Probability that a pixel seen at incidence ``theta`` (rad) is lost."""
        th = np.degrees(np.asarray(theta, dtype=np.float64))
        if self.dropout_angle_deg >= 90 and self.dropout_base_prob == 0:
            return np.zeros_like(th)
        logistic = 1.0 / (1.0 + np.exp(-(th - self.dropout_angle_deg) / self.dropout_width_deg))
        return self.dropout_base_prob + (1 - self.dropout_base_prob) * logistic


#: Named noise presets.  Values without a citation are this project's choices.
NOISE_PRESETS: dict[str, NoiseModel] = {
    "none": NoiseModel(),
    # Nguyen, Izadi & Lovell 2012 (axial, lateral); Khoshelham & Elberink 2012
    # (disparity quantisation, f = 580 px, b = 7.5 cm); dropouts/edges: our choice.
    "kinect_v1": NoiseModel(
        name="kinect_v1", axial_a0_m=0.0012, axial_a2_per_m=0.0019, axial_z0_m=0.4,
        axial_angle_k_m=0.0001, axial_angle_p=-0.5, lateral_px=0.8, lateral_angle_px=0.035,
        dropout_base_prob=0.002, dropout_angle_deg=78.0, dropout_width_deg=3.0,
        flying_pixel_prob=0.05, edge_dropout_prob=0.5, min_depth_m=0.5, max_depth_m=4.0,
        disparity_fb_px_m=580.0 * 0.075, quantise=True),
    # Fankhauser et al., ICAR 2015 ("Kinect v2 for mobile robot navigation: evaluation
    # and modeling"): axial 1.5 - 0.5 z + 0.3 z^2 + 0.1 z^1.5 theta^2/(pi/2-theta)^2 mm.
    # Time of flight: frequent mixed ("flying") pixels at edges.  Lateral, dropouts: ours.
    "kinect_v2": NoiseModel(
        name="kinect_v2", axial_a0_m=0.0015, axial_a1=-0.0005, axial_a2_per_m=0.0003,
        axial_angle_k_m=0.0001, axial_angle_p=1.5, lateral_px=0.5,
        dropout_base_prob=0.001, dropout_angle_deg=80.0, dropout_width_deg=3.0,
        flying_pixel_prob=0.5, edge_dropout_prob=0.1, min_depth_m=0.5, max_depth_m=4.5,
        quantise=True),
    # SR300/SR305 (coded light, triangulation): sigma_z grows with z^2 (triangulation,
    # Khoshelham & Elberink 2012; Chatterjee & Govindu 2015), scaled to 0.5 mm at 0.5 m,
    # the sub-millimetre order reported for the SR300 at close range (Carfagni et al.,
    # IEEE Sensors J. 2017); the exact constant is our choice.  The SR305 frames in
    # shared/data/real are smoothed on the chip: the residual of 5x5 quadric fits there is
    # only 0.05-0.07 mm at 0.45-0.95 m (measured for this module), so the noise field is
    # spatially correlated (axial_corr_px).  No flying pixels (filtered out on the chip);
    # ragged, shadowed edges (edge_dropout_prob).
    "sr300": NoiseModel(
        name="sr300", axial_a2_per_m=0.002, axial_corr_px=2.0, lateral_px=0.5,
        dropout_base_prob=0.001, dropout_angle_deg=75.0, dropout_width_deg=4.0,
        flying_pixel_prob=0.0, edge_dropout_prob=0.4, min_depth_m=0.2, max_depth_m=1.5,
        quantise=True),
}
NOISE_PRESETS["sr305"] = replace(NOISE_PRESETS["sr300"], name="sr305")


def noise_preset(name: str) -> NoiseModel:
    """The preset called ``name`` (KeyError lists the known ones)."""
    try:
        return NOISE_PRESETS[name]
    except KeyError:
        raise KeyError(f"unknown noise model {name!r}; known: {', '.join(NOISE_PRESETS)}") from None


def add_noise(
    depth: npt.ArrayLike,
    intr: Intrinsics,
    model: NoiseModel,
    rng: np.random.Generator | int,
    normals: npt.ArrayLike | None = None,
    stride: int = 1,
) -> np.ndarray:
    """Apply ``model`` to a noiseless z-depth image.

    Args:
        depth: (H', W') z-depth in metres, 0 = no surface.
        intr: intrinsics (full resolution); its ``depth_unit_mm`` sets the quantisation.
        model: the noise model.
        rng: a numpy Generator, or an int seed (same seed -> same output).
        normals: optional (H', W', 3) exact unit normals (e.g. ``DepthRender.normal``);
            rows of zeros/NaN mean unknown.
        stride: the stride the image was rendered with (lateral sigma is in
            full-resolution pixels).
    Returns:
        (H', W') float64 noisy z-depth in metres, 0 where there is no measurement.
    """
    gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    z = np.asarray(depth, dtype=np.float64).copy()
    z[~np.isfinite(z) | (z < 0)] = 0.0
    h, w = z.shape
    if normals is None:
        # A permissive jump test: steep surfaces must keep their (large) angle here;
        # true discontinuities are handled by the edge steps below.
        n, _ = normals_from_depth(z, intr, stride, max_angle_deg=89.5)
    else:
        n = np.asarray(normals, dtype=np.float64)
        if n.shape != (h, w, 3):
            raise ValueError(f"normals must be {(h, w, 3)}, got {n.shape}")
        n = np.where(np.linalg.norm(n, axis=-1, keepdims=True) > 0.5, n, np.nan)
    theta = incidence_angle(n, intr, stride)
    theta = np.where(np.isfinite(theta), theta, 0.0)

    # Every step draws its random numbers whether or not it is active, so that changing
    # one parameter does not reshuffle the noise of the others (seeded comparisons).
    # 1. lateral jitter (nearest neighbour)
    sig_l = model.lateral_sigma_px(theta) / stride
    du = gen.standard_normal((h, w)) * sig_l
    dv = gen.standard_normal((h, w)) * sig_l
    if model.lateral_px or model.lateral_angle_px:
        ii, jj = np.mgrid[0:h, 0:w]
        si = np.clip(np.rint(ii + dv), 0, h - 1).astype(np.intp)
        sj = np.clip(np.rint(jj + du), 0, w - 1).astype(np.intp)
        z = z[si, sj]
        theta = theta[si, sj]

    # 2./3. discontinuities: compare with the 4-neighbours
    near, far = _discontinuity_sides(z, model.discontinuity_m)
    u_fly = gen.random((h, w))
    alpha = gen.random((h, w))
    u_edge = gen.random((h, w))
    if model.flying_pixel_prob > 0:
        zn_min, zn_max = _neighbour_extremes(z)
        at_edge = near | far
        fly = at_edge & (u_fly < model.flying_pixel_prob)
        mixed = alpha * zn_min + (1 - alpha) * zn_max
        z = np.where(fly, mixed, z)
    if model.edge_dropout_prob > 0:
        z = np.where(far & (u_edge < model.edge_dropout_prob), 0.0, z)

    # 4. grazing-angle dropouts
    u_drop = gen.random((h, w))
    if model.dropout_base_prob > 0 or model.dropout_angle_deg < 90:
        z = np.where(u_drop < model.dropout_prob(theta), 0.0, z)

    # 5. axial noise
    g = gen.standard_normal((h, w))
    if model.axial_corr_px > 0:
        s = model.axial_corr_px / stride
        g = ndimage.gaussian_filter(g, s, mode="reflect")
        # Back to unit variance, so sigma_z keeps its meaning per pixel.
        g /= _filtered_std(s)
    valid = z > 0
    z = np.where(valid, z + model.axial_sigma(z, theta) * g, 0.0)
    z[z < 0] = 0.0

    # 6. range
    z[(z < model.min_depth_m) | (z > model.max_depth_m)] = 0.0

    # 7. quantisation
    if model.quantise:
        z = quantise_depth(z, intr.depth_unit_mm, model.disparity_fb_px_m, model.disparity_step_px)
    return z


def quantise_depth(z: npt.ArrayLike, depth_unit_mm: float, disparity_fb_px_m: float = 0.0,
                   disparity_step_px: float = 0.125) -> np.ndarray:
    """Round z-depth (m) to what the sensor can report; 0 stays 0.

    With ``disparity_fb_px_m > 0`` the depth is first snapped to the depths of integer
    multiples of ``disparity_step_px`` of disparity ``f b / z``; then to multiples of
    ``depth_unit_mm``.
    """
    z = np.asarray(z, dtype=np.float64)
    out = z.copy()
    valid = z > 0
    if disparity_fb_px_m > 0:
        d = disparity_fb_px_m / z[valid]
        dq = np.maximum(np.rint(d / disparity_step_px), 1) * disparity_step_px
        out[valid] = disparity_fb_px_m / dq
    unit = depth_unit_mm * 1e-3
    out[valid] = np.rint(out[valid] / unit) * unit
    out[~valid] = 0.0
    return out


def _discontinuity_sides(z: np.ndarray, jump: float) -> tuple[np.ndarray, np.ndarray]:
    """Pixels on the near / far side of a 4-neighbour depth jump larger than ``jump``."""
    near = np.zeros(z.shape, bool)
    far = np.zeros(z.shape, bool)
    for a, b in (((slice(None), slice(1, None)), (slice(None), slice(None, -1))),
                 ((slice(1, None), slice(None)), (slice(None, -1), slice(None)))):
        za, zb = z[a], z[b]
        both = (za > 0) & (zb > 0)
        a_far = both & (za - zb > jump)
        b_far = both & (zb - za > jump)
        far[a] |= a_far
        near[b] |= a_far
        far[b] |= b_far
        near[a] |= b_far
    return near, far


def _neighbour_extremes(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Min and max valid depth over each pixel and its 4-neighbours."""
    big = np.where(z > 0, z, np.inf)
    small = np.where(z > 0, z, -np.inf)
    fp = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], bool)
    zmin = ndimage.minimum_filter(big, footprint=fp, mode="nearest")
    zmax = ndimage.maximum_filter(small, footprint=fp, mode="nearest")
    zmin = np.where(np.isfinite(zmin), zmin, z)
    zmax = np.where(np.isfinite(zmax), zmax, z)
    return zmin, zmax


_STD_CACHE: dict[float, float] = {}


def _filtered_std(s: float) -> float:
    """Standard deviation of unit white noise after ``gaussian_filter(., s)`` in 2-D.

    The filter is separable with 1-D kernel k, so the variance is (sum k^2)^2 and the
    standard deviation sum k^2 (scipy's default truncation at 4 sigma; borders ignored).
    """
    if s not in _STD_CACHE:
        r = int(4.0 * s + 0.5)
        x = np.arange(-r, r + 1, dtype=np.float64)
        k = np.exp(-0.5 * (x / s) ** 2)
        k /= k.sum()
        _STD_CACHE[s] = float(np.sum(k**2))
    return _STD_CACHE[s]
