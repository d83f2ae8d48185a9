"""Log-likelihoods of the shape ``z`` (:mod:`ahs.infer.shape_space`) given the depth data.

Poses are held at the fitted values (the posterior is over the shape).  Two
likelihoods, both robust (Cauchy, the fitters' kernel: ``rho(x) = log(1 + x)`` is the
negative log-density of a Student-t with one degree of freedom, so ``log L = -T sum
rho`` is a proper robust likelihood) and both tempered by ``T`` (below):

``points`` (default, cheap)
    the correspondence fitter's data term, point-to-plane: each data point x_n
    against its closest point on the fitted surface, ``r_n = n_n . (x_n - S(u_n; X_f(z)))``
    (cm), with the correspondence (face, uv) and normal fixed at the fit.  ``S`` is
    linear in the control mesh, and ``X_f(z)`` is linearised in ``z`` about the fit
    (the posterior is about 1 % wide; :meth:`PointLikelihood.linearisation_error`
    reports the second-order residual, tests bound it), so an evaluation is one small
    matrix product and walkers are batched for free.
``render``
    the render-and-compare data terms (:mod:`ahs.fit.render_energy`: truncated depth,
    missed points, silhouette) of the shape posed at the fitted poses, rendered for
    every evaluation (exact, far slower: one BVH build per frame per evaluation).

Poses: fixed or profiled
------------------------
By default (``poses = "fixed"``) the poses are held at the fit, so the posterior
knows nothing of how a pose could have taken up a change of shape (a longer finger
seen as a more bent one).  ``poses = "profiled"`` (points likelihood only) lets every
frame's pose ``theta_f`` follow the shape: linearised about the fit, with the
residuals' pose Jacobian ``J_theta`` (analytic, through the skinning) and the
Gauss-Newton weights ``W`` of the robust kernel at the fit, the best pose change for
``z`` is ``d theta = -K^-1 J_theta^T W J z`` with ``K = J_theta^T W J_theta + Lambda``,
``Lambda = 2 J_p^T J_p`` the fitter's pose prior and limits at the fit
(:func:`ahs.fit.priors.pose_prior_term`, the supplement's weights as the fitter has
them; the motion term, which couples frames, is left out).  The likelihood is then
``-T sum w rho(r0 + P J z) - |J_p d theta|^2`` with ``P = I - J_theta K^-1 J_theta^T W``:
the profile likelihood over the poses.  For a Gaussian kernel it is exactly the
Laplace marginal (its Hessian is the Schur complement of the pose blocks of the joint
(z, theta) Gauss-Newton Hessian; tests check it).  The fit stays its mode: the
profile's own shift of r0 (the likelihood's data term is not the fitter's, so the fit
is not exactly its optimum over the poses) is left out.

Measured by the uncertainty study (``experiments/uncertainty_study.toml``, its 12
held-out subjects, 48 MCMC posteriors; run again with ``--set
sample.likelihood.poses=profiled``; evaluation only, nothing tuned on it): for the
``both`` fits the median 90 % half-width of the bone lengths goes from 0.24 to 0.47 mm,
and the posterior's own 90 % intervals hold 34 % of the true lengths instead of 15 %
(reference simulator 12 -> 22 %, template 18 -> 45 %; the derived digit and palm
lengths 35 -> 58 %).  The rest of the gap to 90 % is the fit's error that no pose
explains (the discrepancy that :mod:`ahs.infer.calibration` learns).  With the shipped
calibration the two treatments differ little, since the discrepancy sd (about 1.9 mm)
dominates either posterior sd: 90 % coverage 94 % both ways, 50 % coverage 60 -> 59 %
(reference 43 -> 47 %, template 77 -> 70 %), median half-width 3.10 -> 3.12 mm, the
derived lengths' interval score 10.3 -> 9.4.  ``fixed`` stays the default, because
the shipped calibrations were learnt on fixed-pose posteriors.

Temperature (correlated pixels)
-------------------------------
Depth pixels are not independent: the sensor's lateral noise and the smooth surface
correlate neighbours, and model error is correlated over whole regions, so a product
over thousands of pixels is far too confident.  Both likelihoods use the fitters'
per-frame data weight (a frame counts as ``points_equivalent`` points) times a
temperature ``T``: ``log L = -T sum_frames w_f sum_n rho``.  ``T = 1`` treats those
points as independent; the calibration study (``experiments/uncertainty_study.toml``)
measures the coverage this gives.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ahs.fit.types import LIKELIHOOD_KINDS, FitData
from ahs.infer.shape_space import ShapeSpace
from ahs.model import kinematics as kin
from ahs.model import loop

__all__ = ["LikelihoodConfig", "PointLikelihood", "RenderLikelihood", "make_likelihood", "POSE_TREATMENTS"]

#: How the likelihood treats the poses (:attr:`LikelihoodConfig.poses`).
POSE_TREATMENTS = ("fixed", "profiled")


@dataclass(frozen=True)
class LikelihoodConfig:
    """Settings of the likelihood.

    Attributes:
        kind: "points" or "render".
        sigma: Cauchy width, cm (points: the supplement's sigma_x 0.3; render: the
            render fitter's sigma_depth is used instead).
        temperature: T (see the module docstring).
        points_equivalent: each frame counts as this many independent points.
        frames: use at most this many frames (evenly spaced; 0 = all); the render
            likelihood's cost is proportional.
        render_stride: pixel stride of the render likelihood.
        fd_step: step of the finite differences that linearise the points likelihood.
        poses: "fixed" (the fitted poses) or "profiled" (each frame's pose follows
            the shape; points likelihood only; see the module docstring).
    """

    kind: str = "points"
    sigma: float = 0.3
    temperature: float = 1.0
    points_equivalent: float = 800.0
    frames: int = 0
    render_stride: int = 8
    fd_step: float = 1e-4
    poses: str = "fixed"

    def __post_init__(self) -> None:
        if self.kind not in LIKELIHOOD_KINDS:
            raise ValueError(f"likelihood kind must be one of {', '.join(LIKELIHOOD_KINDS)}, got {self.kind!r}")
        if self.poses not in POSE_TREATMENTS:
            raise ValueError(f"likelihood poses must be one of {', '.join(POSE_TREATMENTS)}, got {self.poses!r}")
        if self.poses == "profiled" and self.kind != "points":
            raise ValueError("likelihood poses = 'profiled' needs kind = 'points'")
        if not (self.sigma > 0 and self.temperature > 0 and self.points_equivalent > 0 and self.fd_step > 0):
            raise ValueError("sigma, temperature, points_equivalent and fd_step must be positive")
        if self.frames < 0 or self.render_stride < 1:
            raise ValueError("frames must be >= 0 and render_stride >= 1")


def _frames(n: int, k: int) -> np.ndarray:
    if k <= 0 or k >= n:
        return np.arange(n)
    return np.unique(np.round(np.linspace(0, n - 1, k)).astype(np.int64))


class PointLikelihood:
    """The linearised point-to-plane likelihood (see the module docstring).

    Args:
        space: the shape space around the fit.
        data: the fitted frames (their subsampled points are the data).
        cfg: settings.
    """

    def __init__(self, space: ShapeSpace, data: FitData, cfg: LikelihoodConfig = LikelihoodConfig()):
        from ahs.model.closest import closest_correspondences, project_to_surface

        self.space, self.cfg = space, cfg
        model = space.model
        patches = model.patches
        tess = model.tessellation(3)
        L = 100.0  # cm per metre, as the fitters' residuals
        z0 = np.zeros(space.ndim)
        h = cfg.fd_step
        r0, J, H2, wts, quads = [], [], [], [], []
        self.frame_ids = _frames(data.n_frames, cfg.frames)
        profiled = cfg.poses == "profiled"
        if profiled:
            from ahs.fit.energy import EnergyConfig
            from ahs.fit.priors import pose_prior_term
            from ahs.model.pose_prior import hand_limits

            ecfg = EnergyConfig()
            limits = hand_limits(model.template.bone_names, model.handedness)
        for f in self.frame_ids:
            fr = data.frames[f]
            X = space.posed_control(z0, f)
            fi, uv, _ = closest_correspondences(patches, tess, X, fr.points)
            fi, uv = project_to_surface(patches, X, fr.points, fi, uv)
            B = loop.basis_matrix(patches, fi, uv)  # (N, M)
            s = loop.evaluate(patches, fi, uv, X)
            n = s.normals
            base = L * np.sum(n * (fr.points - B @ X), axis=1)
            cols, second = [], []
            for k in range(space.ndim):
                e = np.zeros(space.ndim)
                e[k] = h
                Sp = B @ space.posed_control(e, f)
                Sm = B @ space.posed_control(-e, f)
                rp = L * np.sum(n * (fr.points - Sp), axis=1)
                rm = L * np.sum(n * (fr.points - Sm), axis=1)
                cols.append((rp - rm) / (2 * h))
                second.append((rp - 2 * base + rm) / (h * h))
            Jf = np.stack(cols, axis=1)
            wf = np.full(len(base), cfg.points_equivalent / max(len(base), 1))
            quad = np.zeros((space.ndim, space.ndim))
            if profiled:
                Jt = L * self.pose_jacobian(f, B, n)  # (N_f, P): d r / d theta_f
                wgn = cfg.temperature * wf * 2.0 / (cfg.sigma ** 2 + base * base)
                _, Jp = pose_prior_term(limits, space.fit.theta[f][None], ecfg.lambda_prior, ecfg.limits_weight)
                Jp = Jp.toarray()
                K = (Jt * wgn[:, None]).T @ Jt + 2.0 * Jp.T @ Jp
                D = -np.linalg.solve(K, (Jt * wgn[:, None]).T @ Jf)  # (P, d): d theta per unit z
                Jf = Jf + Jt @ D  # P J
                JpD = Jp @ D
                quad = JpD.T @ JpD  # the pose prior's share: |J_p d theta|^2 = z^T quad z
            r0.append(base)
            J.append(Jf)
            H2.append(np.stack(second, axis=1))
            wts.append(wf)
            quads.append(quad)
        self.r0 = np.concatenate(r0)  # (N,)
        self.J = np.concatenate(J)  # (N, d)
        #: (F', d, d) per likelihood frame, the pose prior's quadratic (zeros with fixed poses).
        self.pose_quad = np.stack(quads)
        self._quad = self.pose_quad.sum(axis=0)
        self.second = np.concatenate(H2)  # (N, d) diagonal second derivatives (for the error check)
        self.w = np.concatenate(wts)  # (N,)
        #: (F' + 1,) where each likelihood frame's rows start in r0 / J / w (its points).
        self.frame_starts = np.cumsum([0] + [len(w) for w in wts])

    @property
    def n_data(self) -> int:
        return len(self.r0)

    def residuals(self, Z: np.ndarray) -> np.ndarray:
        """(n, N) residuals (cm) for Z (n, d)."""
        return self.r0[None, :] + np.atleast_2d(Z) @ self.J.T

    def pose_jacobian(self, f: int, B, normals: np.ndarray) -> np.ndarray:
        """(N_f, P) derivative of frame f's point-to-plane residuals (metres) with respect
        to its pose ``theta_f``, at the fit: ``-n_n^T B_n dX/dtheta`` through the
        skinning (the instance offsets do not move with the pose)."""
        space = self.space
        z0 = np.zeros(space.ndim)
        pv = kin.pose_vertices(space.model.skeleton, space.model.template.weights, space.core(z0),
                               space.fit.theta[f], space.kappa(z0), jacobian=True)
        M, _, P = pv.d_theta.shape
        BX = np.asarray(B @ pv.d_theta.reshape(M, 3 * P)).reshape(-1, 3, P)
        return -np.einsum("nd,ndp->np", normals, BX)

    def log_likelihood(self, Z: np.ndarray) -> np.ndarray:
        """(n,) log-likelihood of Z (n, d)."""
        Z = np.atleast_2d(Z)
        R = self.residuals(Z)
        x = (R / self.cfg.sigma) ** 2
        out = -self.cfg.temperature * (np.log1p(x) @ self.w)
        if self.cfg.poses == "profiled":
            out = out - np.einsum("nd,de,ne->n", Z, self._quad, Z)
        return out

    def log_likelihood_frames(self, Z: np.ndarray, chunk: int = 2048) -> np.ndarray:
        """(n, F') each likelihood frame's share of :meth:`log_likelihood` (they sum to
        it), for Z (n, d); in chunks of ``chunk`` rows of Z, so that a whole chain fits
        in memory (n x points per chunk)."""
        Z = np.atleast_2d(np.asarray(Z, dtype=np.float64))
        out = np.empty((len(Z), len(self.frame_starts) - 1))
        for a in range(0, len(Z), chunk):
            x = (self.residuals(Z[a:a + chunk]) / self.cfg.sigma) ** 2
            per_point = np.log1p(x) * self.w
            out[a:a + chunk] = -self.cfg.temperature * np.add.reduceat(per_point, self.frame_starts[:-1], axis=1)
            if self.cfg.poses == "profiled":
                Zc = Z[a:a + chunk]
                out[a:a + chunk] -= np.einsum("nd,fde,ne->nf", Zc, self.pose_quad, Zc)
        return out

    def gauss_newton(self, z: np.ndarray) -> np.ndarray:
        """(d, d) Gauss-Newton Hessian of ``-log L`` at z (Cauchy IRLS weights)."""
        r = self.residuals(z)[0]
        s2 = self.cfg.sigma ** 2
        wt = self.cfg.temperature * self.w * 2.0 / (s2 + r * r)  # d2/dr2 of log(1 + r^2/s2), GN part
        return (self.J * wt[:, None]).T @ self.J + 2.0 * self._quad

    def linearisation_error(self, z: np.ndarray) -> float:
        """Largest second-order residual change at z relative to the first-order one."""
        z = np.asarray(z, dtype=np.float64)
        first = np.abs(self.J @ z)
        second = 0.5 * np.abs(self.second @ (z * z))
        return float(np.max(second) / max(np.max(first), 1e-300))


class RenderLikelihood:
    """The render-and-compare data terms at fixed poses (exact, one render per frame)."""

    def __init__(self, space: ShapeSpace, data: FitData, cfg: LikelihoodConfig = LikelihoodConfig()):
        import dataclasses

        from ahs.fit.render_energy import RenderEnergyConfig, RenderProblem
        from ahs.fit.types import FitData as _FD

        self.space, self.cfg = space, cfg
        self.frame_ids = _frames(data.n_frames, cfg.frames)
        sub = _FD(data.intrinsics, data.handedness, tuple(data.frames[f] for f in self.frame_ids),
                  data.skipped, data.source)
        fit = space.fit
        init = dataclasses.replace(fit, theta=fit.theta[self.frame_ids], instance=fit.instance[self.frame_ids])
        ecfg = RenderEnergyConfig(stride=cfg.render_stride, points_equivalent=cfg.points_equivalent,
                                  rebuild_px=0.0)
        self.problem = RenderProblem(space.model, sub, init, ecfg, active=("kappa", "theta"))
        self.theta = init.theta

    def log_likelihood(self, Z: np.ndarray) -> np.ndarray:
        from ahs.fit.energy import State

        out = []
        for z in np.atleast_2d(Z):
            st = State(self.space.core(z), self.space.kappa(z), self.theta, None,
                       np.zeros(0, np.int64), np.zeros((0, 2)))
            ev = self.problem.evaluate(st, False)
            data = sum(ev["terms"][t] for t in ("depth", "points", "silhouette"))
            out.append(-self.cfg.temperature * data)
        return np.asarray(out)


def make_likelihood(space: ShapeSpace, data: FitData, cfg: LikelihoodConfig):
    """The likelihood of ``cfg.kind``."""
    return PointLikelihood(space, data, cfg) if cfg.kind == "points" else RenderLikelihood(space, data, cfg)
