"""The data terms of the correspondence energy as pure terms over the posed surface.

Taylor et al. CVPR 2014, supplement sec. 2: ``E_data`` (each observed point against
its surface correspondence, under a robust kernel) and ``E_norm`` (the observed normal
against the surface normal there); and a model-to-data term that the supplement does
not have (Tkach et al. 2016's, in 2D): surface samples that project outside the
observed silhouette are pulled back to it.  :mod:`ahs.fit.energy` documents each
term's residual, its weight and the measurements behind it; this module holds their
arithmetic.

Each term is a function of the surface it sees, not of the fitter's unknowns: the
posed control vertices ``X`` of one frame enter only through a point's support
(``Xc = X[cols]``, (n, K, 3), K control vertices per patch) and its basis weights, so a
term returns its residuals (already multiplied by the square root of its weight:
``E_t = |r_t|^2``) and their derivatives with respect to

* ``Xc``: ``JX`` (n, R, K, 3), R residual rows per point, and
* the point's patch coordinates (u, v) where it has them: ``Juv`` (n, R, 2).

The fitter chains ``JX`` through the skinning to the rest meshes, the poses and the
shape (:meth:`ahs.fit.energy.Problem._surface_columns`).  Lengths are in the energy's
length unit (``length_unit`` x metres: centimetres), the model-to-data term in pixels.
``tests/fit/test_data_terms.py`` checks every derivative against central differences.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ahs.imaging.camera import project, project_jacobian
from ahs.model import kinematics as kin

__all__ = ["robust_kernel", "robust_jacobian", "SurfaceSample", "sample_surface", "data_term", "normal_term",
           "Silhouettes", "model_to_data_term"]


def robust_kernel(s: np.ndarray, sigma: float, kind: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """rho(s), g(s) = sqrt(rho(s)/s) and g'(s) for squared residual norms s >= 0.

    The kernels are negative log-likelihoods of the noise in units of sigma
    (``x = s / sigma^2``): Cauchy ``log(1 + x)``, Geman-McClure ``x / (1 + x)``,
    L2 ``x``; all ``~ s / sigma^2`` for ``s << sigma^2``.

    Args:
        s: (N,) squared residual norms (cm^2).
        sigma: kernel width (cm).
        kind: "cauchy", "geman_mcclure" or "l2".

    Returns:
        rho, g, dg: (N,) each.
    """
    s = np.asarray(s, dtype=np.float64)
    s2 = sigma * sigma
    x = s / s2
    if kind == "l2":
        h = np.ones_like(s)
        dh = np.zeros_like(s)
    elif kind == "geman_mcclure":
        h = 1.0 / (1.0 + x)
        dh = -h * h
    elif kind == "cauchy":
        small = x < 1e-4
        xs = np.where(small, 1.0, x)
        lg = np.log1p(xs)
        h = np.where(small, 1.0 - x / 2 + x * x / 3 - x**3 / 4, lg / xs)
        dh = np.where(small, -0.5 + 2 * x / 3 - 0.75 * x * x, (xs / (1.0 + xs) - lg) / (xs * xs))
    else:
        raise ValueError(f"unknown kernel {kind!r}")
    # rho = x h(x); g = sqrt(rho / s) = sqrt(h) / sigma; dg/ds = h'(x) / (2 sigma^3 sqrt(h)).
    g = np.sqrt(h) / sigma
    dg = dh / (2.0 * s2 * sigma * np.sqrt(h))
    return x * h, g, dg


def robust_jacobian(g: np.ndarray, dg: np.ndarray, e: np.ndarray) -> np.ndarray:
    """(n, d, d) ``g I + 2 g'(s) e e^T``: the derivative of the robust residual
    ``g(s) e`` (``s = |e|^2``, :func:`robust_kernel`) with respect to ``e`` (n, d)."""
    d = e.shape[1]
    return g[:, None, None] * np.eye(d) + 2.0 * dg[:, None, None] * e[:, :, None] * e[:, None, :]


@dataclass(frozen=True)
class SurfaceSample:
    """The limit surface at n correspondences of one frame.

    Attributes:
        basis: the points' :class:`ahs.fit.energy.SurfaceBasis` (the weights ``w``,
            ``wu``, ``wv`` (n, K) of the position and its u, v derivatives on each
            point's support: how the terms' derivatives reach the control vertices).
        S, Su, Sv: (n, 3) position and tangents (metres, metres per unit of u / v).
        Suu, Suv, Svv: (n, 3) second derivatives, or None when not asked for.
    """

    basis: Any
    S: np.ndarray
    Su: np.ndarray
    Sv: np.ndarray
    Suu: np.ndarray | None = None
    Suv: np.ndarray | None = None
    Svv: np.ndarray | None = None


def sample_surface(basis: Any, Xc: np.ndarray, second: bool = False) -> SurfaceSample:
    """The surface of posed control vertices at n points.

    Args:
        basis: the points' :class:`ahs.fit.energy.SurfaceBasis` (weights (n, K); the
            second-derivative weights are needed when ``second``).
        Xc: (n, K, 3) each point's support of posed control vertices (metres).
        second: also the second derivatives (the normal term's Jacobian needs them).
    """
    S = np.einsum("nk,nkd->nd", basis.w, Xc)
    Su = np.einsum("nk,nkd->nd", basis.wu, Xc)
    Sv = np.einsum("nk,nkd->nd", basis.wv, Xc)
    if not second:
        return SurfaceSample(basis, S, Su, Sv)
    Suu = np.einsum("nk,nkd->nd", basis.wuu, Xc)
    Suv = np.einsum("nk,nkd->nd", basis.wuv, Xc)
    Svv = np.einsum("nk,nkd->nd", basis.wvv, Xc)
    return SurfaceSample(basis, S, Su, Sv, Suu, Suv, Svv)


def data_term(points: np.ndarray, surf: SurfaceSample, *, length_unit: float, sigma: float, kernel: str,
              weight: float, jacobian: bool = True
              ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """``E_data`` (supplement sec. 2): ``r_n = sqrt(weight) g(s_n) e_n``,
    ``e_n = L (x_n - S(u_n))``, ``s_n = |e_n|^2``, so ``|r_n|^2 = weight rho(s_n)``
    (:func:`robust_kernel`, width ``sigma`` in the length unit).

    Args:
        points: (n, 3) observed points x_n (metres, camera frame).
        surf: the surface at their correspondences.
        length_unit: L, the residual's unit per metre (100: centimetres).
        sigma, kernel: the robust kernel.
        weight: lambda_data.
    Returns:
        r (n, 3); with ``jacobian`` JX (n, 3, K, 3) and Juv (n, 3, 2), else None, None.
    """
    L = length_unit
    sd = np.sqrt(weight)
    e = L * (points - surf.S)
    s = np.sum(e * e, axis=1)
    rho, g, dg = robust_kernel(s, sigma, kernel)
    r = sd * g[:, None] * e
    if not jacobian:
        return r, None, None
    # The exact derivative of the square-rooted robust residual (Triggs et al. 1999).
    Mrob = sd * robust_jacobian(g, dg, e)
    JX = -L * Mrob[:, :, None, :] * surf.basis.w[:, None, :, None]  # (n, 3, K, 3)
    Juv = -L * np.einsum("nrc,ncj->nrj", Mrob, np.stack([surf.Su, surf.Sv], axis=2))
    return r, JX, Juv


def normal_term(normals: np.ndarray, surf: SurfaceSample, *, weight: float, jacobian: bool = True
                ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """``E_norm`` (supplement sec. 2): ``r_n = sqrt(weight) (n_n - N(u_n))``,
    ``N = S_u x S_v / |S_u x S_v|`` (unit-free).

    ``dN/du`` runs through the second derivatives (``surf`` must have them when
    ``jacobian``), ``dN/dX`` through the tangents' basis weights.

    Args:
        normals: (n, 3) observed unit normals.
        surf: the surface at the correspondences.
        weight: lambda_norm.
    Returns:
        r (n, 3); with ``jacobian`` JX (n, 3, K, 3) and Juv (n, 3, 2), else None, None.
    """
    sn = np.sqrt(weight)
    c = np.cross(surf.Su, surf.Sv)
    cn = np.maximum(np.linalg.norm(c, axis=1), 1e-300)
    Nrm = c / cn[:, None]
    r = sn * (normals - Nrm)
    if not jacobian:
        return r, None, None
    if surf.Suu is None:
        raise ValueError("normal_term's Jacobian needs the second derivatives (sample_surface(second=True))")
    # d(c / |c|) = (I - N N^T) dc / |c|.
    Pn = (np.eye(3) - Nrm[:, :, None] * Nrm[:, None, :]) / cn[:, None, None]
    dcu = np.cross(surf.Suu, surf.Sv) + np.cross(surf.Su, surf.Suv)
    dcv = np.cross(surf.Suv, surf.Sv) + np.cross(surf.Su, surf.Svv)
    Juv = -sn * np.einsum("nrc,ncj->nrj", Pn, np.stack([dcu, dcv], axis=2))
    Gu = -Pn @ kin.skew(surf.Sv)
    Gv = Pn @ kin.skew(surf.Su)
    b = surf.basis
    JX = -sn * (Gu[:, :, None, :] * b.wu[:, None, :, None] + Gv[:, :, None, :] * b.wv[:, None, :, None])
    return r, JX, Juv


@dataclass(frozen=True)
class Silhouettes:
    """The observed hand silhouettes, for the model-to-data term.

    Attributes:
        fx, fy, cx, cy: the camera (pixels).
        inside: (F, H, W) bool, each frame's hand mask dilated by ``m2d_dilate_px``.
        nearest: (F, H, W, 2) int16 (row, column) of the nearest inside pixel
            (``scipy.ndimage.distance_transform_edt`` indices).
        usable: (F,) bool, frames with a non-empty mask.
        depth: (F, H, W) float32 observed z-depth (metres, 0 = none), for
            ``m2d_occupied_m``; None: the masks alone.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    inside: np.ndarray
    nearest: np.ndarray
    usable: np.ndarray
    depth: np.ndarray | None = None

    @staticmethod
    def from_data(data: Any, dilate_px: int = 2) -> "Silhouettes":
        """From :class:`ahs.fit.types.FitData` (its frames' masks and intrinsics)."""
        from scipy import ndimage

        intr = data.intrinsics
        masks = np.stack([np.asarray(fr.mask, dtype=bool) for fr in data.frames])
        if dilate_px > 0:
            st = ndimage.generate_binary_structure(2, 1)
            masks = np.stack([ndimage.binary_dilation(m, st, iterations=dilate_px) for m in masks])
        nearest = np.zeros(masks.shape + (2,), dtype=np.int16)
        usable = masks.reshape(len(masks), -1).any(axis=1)
        for f, m in enumerate(masks):
            if usable[f]:
                idx = ndimage.distance_transform_edt(~m, return_distances=False, return_indices=True)
                nearest[f] = np.moveaxis(idx, 0, -1)
        depth = None
        if all(getattr(fr, "depth", None) is not None for fr in data.frames):
            depth = np.stack([np.asarray(fr.depth, dtype=np.float32) for fr in data.frames])
        return Silhouettes(float(intr.fx), float(intr.fy), float(intr.cx), float(intr.cy), masks, nearest,
                           usable, depth)


def model_to_data_term(x: np.ndarray, w: np.ndarray, sil: Silhouettes, f: int, *, weight: float,
                       occupied_m: float = 0.0, sigma_px: float = 0.0, jacobian: bool = True
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The model-to-data term of frame f: the surface samples outside the silhouette.

    For every sample that projects outside frame f's (dilated) mask,
    ``sqrt(weight / S) (pi(x_s) - q_s)`` in pixels, q_s the centre of the nearest mask
    pixel (held fixed, as a closest point in ICP), S the number of samples; so the
    frame's energy is ``weight`` times the mean squared pixel distance of its samples
    outside the silhouette.  A sample over an observed surface no more than
    ``occupied_m`` behind it is not outside (the pixel is not free space).  With
    ``sigma_px`` > 0 the residual is ``sigma g(s) e`` (``s = |e|^2``, Cauchy,
    :func:`robust_kernel`), with the exact Jacobian ``sigma (g I + 2 g'(s) e e^T) de``.
    Samples behind the camera (z <= 1 mm) are never outside.

    Args:
        x: (S, 3) the posed surface samples (metres, camera frame).
        w: (S, K) their basis weights on their supports.
        sil: the observed silhouettes; f the frame.
        weight: lambda_m2d.
    Returns:
        k (n,) the samples outside, r (n, 2), and with ``jacobian`` JX (n, 2, K, 3) (else None).
    """
    n_s = len(x)
    z = x[:, 2]
    ok = z > 1e-3
    zs = np.where(ok, z, 1.0)
    xs = np.column_stack([x[:, :2], zs])  # points behind the camera project from z = 1
    u, v = project(xs, sil).T
    H, W = sil.inside.shape[1:]
    ci = np.clip(np.floor(u).astype(np.int64), 0, W - 1)
    ri = np.clip(np.floor(v).astype(np.int64), 0, H - 1)
    out = ok & ~sil.inside[f, ri, ci]
    if sil.depth is not None and occupied_m > 0:
        zo = sil.depth[f, ri, ci]
        out &= ~((zo > 0) & (zo < z + occupied_m))
    k = np.flatnonzero(out)
    if len(k) == 0:
        return k, np.zeros((0, 2)), (np.zeros((0, 2) + w.shape[1:] + (3,)) if jacobian else None)
    q = sil.nearest[f, ri[k], ci[k]].astype(np.float64)  # (n, 2) row, col
    sw = np.sqrt(weight / n_s)
    e = np.stack([u[k] - (q[:, 1] + 0.5), v[k] - (q[:, 0] + 0.5)], axis=1)  # (n, 2) px
    if sigma_px > 0:
        _, g, dg = robust_kernel(np.sum(e * e, axis=1), sigma_px, "cauchy")
        sg, sdg = sigma_px * g, sigma_px * dg
        r = sw * sg[:, None] * e
    else:
        r = sw * e
    if not jacobian:
        return k, r, None
    Jp = project_jacobian(xs[k], sil)
    if sigma_px > 0:
        Jp = np.matmul(robust_jacobian(sg, sdg, e), Jp)
    JX = sw * Jp[:, :, None, :] * w[k][:, None, :, None]  # (n, 2, K, 3)
    return k, r, JX
