"""The render-and-compare energy's data terms as pure functions of the pixels they see.

:mod:`ahs.fit.render_energy` renders each frame, assigns its pixels to the terms and
documents the terms (their residuals, weights and why); this module holds their
arithmetic.  Each term takes, per residual, the model's surface point ``h`` seen at that
pixel (or its depth and that depth's derivative with respect to ``h``) and what it is
compared with, and returns the residuals (already multiplied by the square root of
their weight: ``E_t = |r_t|^2``) and their derivatives with respect to ``h``:

* ``depth_term``: one residual per pixel, ``c`` (n, 3);
* ``points_term``: three per observed point, ``c`` (n, 3, 3);
* ``silhouette_term``: two per pixel, ``c`` (n, 2, 3).

The fitter chains ``c`` through the triangle's barycentrics to the tessellation
vertices and from there to the unknowns.  Lengths are in the energy's length unit
(``length_unit`` x metres: centimetres), the silhouette in units of ``sigma_px``
pixels.  ``tests/fit/test_render_terms.py`` checks every derivative against central
differences.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ahs.fit.data_terms import robust_jacobian, robust_kernel
from ahs.imaging.camera import project, project_jacobian

__all__ = ["depth_term", "points_term", "silhouette_term"]


def depth_term(z_model: np.ndarray, z_obs: np.ndarray, cosine: np.ndarray, dz_dh: np.ndarray, *,
               length_unit: float, sigma: float, kernel: str, truncation: float, weight: float
               ) -> tuple[np.ndarray, np.ndarray]:
    """Truncated robust depth residuals along the observed normal.

    ``e = L c (z_model - z_obs)``, ``s = e^2``; inside the truncation (``s < tau^2``)
    ``r = sqrt(weight) g(s) e`` (:func:`ahs.fit.data_terms.robust_kernel`), beyond it
    the constant ``sqrt(weight rho(tau^2))`` that pulls nothing.

    Args:
        z_model, z_obs: (n,) model and observed z-depth (metres).
        cosine: (n,) the incidence cosine c (floored by the caller).
        dz_dh: (n, 3) derivative of the model depth with respect to the surface point.
        length_unit: L; sigma, kernel: the robust kernel; truncation: tau (length unit).
        weight: the term weight (times the frame's data weight).
    Returns:
        r (n,), c = d r / d h (n, 3).
    """
    L = length_unit
    e = L * cosine * (z_model - z_obs)
    s = e * e
    tau2 = truncation ** 2
    inside = s < tau2
    rho, g, dg = robust_kernel(np.minimum(s, tau2), sigma, kernel)
    sw = np.sqrt(weight)
    r = np.where(inside, sw * g * e, sw * np.sqrt(rho))
    dr_de = np.where(inside, sw * (g + 2.0 * dg * s), 0.0)
    return r, (dr_de * L * cosine)[:, None] * dz_dh


def points_term(points: np.ndarray, surface: np.ndarray, *, length_unit: float, sigma: float, kernel: str,
                weight: float) -> tuple[np.ndarray, np.ndarray]:
    """Observed points the rendering misses against their closest surface points.

    ``e = L (x - h)``, ``r = sqrt(weight) g(|e|^2) e`` (not truncated: a missed finger
    must pull), with the exact derivative of the square-rooted robust residual.

    Args:
        points: (n, 3) observed points x (metres, camera frame).
        surface: (n, 3) their closest points h on the posed surface.
    Returns:
        r (n, 3), c = d r / d h (n, 3, 3).
    """
    L = length_unit
    e = L * (points - surface)
    s = np.sum(e * e, axis=1)
    rho, g, dg = robust_kernel(s, sigma, kernel)
    sw = np.sqrt(weight)
    r = sw * g[:, None] * e
    return r, -L * (sw * robust_jacobian(g, dg, e))


def silhouette_term(surface: np.ndarray, target_px: np.ndarray, intrinsics: Any, *, sigma_px: float,
                    weight: float) -> tuple[np.ndarray, np.ndarray]:
    """Model pixels over observed background against their targets by the observed hand.

    ``r = sqrt(weight) (pi(h) - t) / sigma_px``, ``pi`` the camera projection (pixels).

    Args:
        surface: (n, 3) the surface points h seen at those pixels (metres, camera frame).
        target_px: (n, 2) the targets t (pixels, full resolution).
        intrinsics: the camera (fx, fy, cx, cy).
    Returns:
        r (n, 2), c = d r / d h (n, 2, 3).
    """
    sw = np.sqrt(weight) / sigma_px
    r = sw * (project(surface, intrinsics) - target_px)
    return r, sw * project_jacobian(surface, intrinsics)
