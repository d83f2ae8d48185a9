"""The points likelihood with profiled poses: its pose Jacobian against differences, its
Hessian the Schur complement of the joint (shape, pose) Gauss-Newton Hessian."""

from __future__ import annotations

import numpy as np
import pytest

from ahs.fit.data import prepare_data
from ahs.fit.energy import EnergyConfig
from ahs.fit.metrics import true_params
from ahs.fit.priors import pose_prior_term
from ahs.infer.likelihood import LikelihoodConfig, PointLikelihood
from ahs.infer.shape_space import ShapeSpace
from ahs.model import kinematics as kin
from ahs.model import loop
from ahs.model.closest import closest_correspondences, project_to_surface
from ahs.model.hand import load_hand
from ahs.model.pose_prior import hand_limits
from ahs.sensor.simulate import SimulationSpec, simulate_sequence


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    seq = tmp_path_factory.mktemp("pose_profile") / "seq"
    gt = simulate_sequence(seq, SimulationSpec(subject_seed=21, motion_seed=3, frames=3, frame_step=6), quiet=True)
    data = prepare_data(seq, n_points=200)
    model = load_hand("left")
    space = ShapeSpace.around(model, true_params(model, gt))
    fixed = PointLikelihood(space, data, LikelihoodConfig())
    profiled = PointLikelihood(space, data, LikelihoodConfig(poses="profiled"))
    return model, data, space, fixed, profiled


def _frame_geometry(space, data, f):
    """Frame f's correspondences, basis and normals at the fit (as the likelihood takes them)."""
    model = space.model
    X = space.posed_control(np.zeros(space.ndim), f)
    pts = data.frames[f].points
    fi, uv, _ = closest_correspondences(model.patches, model.tessellation(3), X, pts)
    fi, uv = project_to_surface(model.patches, X, pts, fi, uv)
    B = loop.basis_matrix(model.patches, fi, uv)
    return pts, B, loop.evaluate(model.patches, fi, uv, X).normals


def test_pose_jacobian_matches_differences_of_the_posed_residuals(case):
    model, data, space, _, profiled = case
    f = 1
    pts, B, n = _frame_geometry(space, data, f)
    Jt = profiled.pose_jacobian(f, B, n)
    z0 = np.zeros(space.ndim)

    def residuals(theta):
        X = kin.pose_vertices(model.skeleton, model.template.weights, space.core(z0), theta,
                              space.kappa(z0)).points + space.fit.instance[f]
        return np.sum(n * (pts - B @ X), axis=1)

    h = 1e-6
    for k in (0, 4, 6, 20, 40, space.fit.theta.shape[1] - 1):  # global rotation, translation, joints
        e = np.zeros(space.fit.theta.shape[1])
        e[k] = h
        num = (residuals(space.fit.theta[f] + e) - residuals(space.fit.theta[f] - e)) / (2 * h)
        np.testing.assert_allclose(Jt[:, k], num, rtol=1e-5, atol=1e-7 * max(np.abs(num).max(), 1e-3))


def test_profiled_hessian_is_the_schur_complement_of_the_joint_one(case):
    """Integrating the poses out of the linearised Gaussian model: the shape's precision
    is the joint Gauss-Newton Hessian's Schur complement on the pose blocks (each frame's
    pose prior and limits included), and the profiled likelihood's Hessian is exactly that."""
    model, data, space, fixed, profiled = case
    ecfg = EnergyConfig()
    limits = hand_limits(model.template.bone_names, model.handedness)
    cfg = fixed.cfg
    schur = np.zeros((space.ndim, space.ndim))
    for i, f in enumerate(fixed.frame_ids):
        a, b = fixed.frame_starts[i], fixed.frame_starts[i + 1]
        J, r0, w = fixed.J[a:b], fixed.r0[a:b], fixed.w[a:b]
        W = cfg.temperature * w * 2.0 / (cfg.sigma ** 2 + r0 * r0)
        _, B, n = _frame_geometry(space, data, f)
        Jt = 100.0 * profiled.pose_jacobian(f, B, n)
        Jp = pose_prior_term(limits, space.fit.theta[f][None], ecfg.lambda_prior, ecfg.limits_weight)[1].toarray()
        Hzz, Hzt = (J * W[:, None]).T @ J, (J * W[:, None]).T @ Jt
        Htt = (Jt * W[:, None]).T @ Jt + 2.0 * Jp.T @ Jp
        schur += Hzz - Hzt @ np.linalg.solve(Htt, Hzt.T)
    H = profiled.gauss_newton(np.zeros(space.ndim))
    np.testing.assert_allclose(H, schur, rtol=1e-8, atol=1e-8 * np.abs(schur).max())
    # The poses take up part of what the shape alone had to explain: every shape
    # direction is less certain, none more.
    lam = np.linalg.eigvalsh(fixed.gauss_newton(np.zeros(space.ndim)) - H)
    assert lam.min() > -1e-8 * np.abs(lam).max() and lam.max() > 0
    sd_fixed = np.sqrt(np.diag(np.linalg.inv(fixed.gauss_newton(np.zeros(space.ndim)))))
    sd_prof = np.sqrt(np.diag(np.linalg.inv(H)))
    assert np.all(sd_prof >= sd_fixed)


def test_profiled_likelihood_is_the_fixed_one_at_the_fit_and_its_frames_sum(case, rng):
    _, _, space, fixed, profiled = case
    z0 = np.zeros((1, space.ndim))
    assert profiled.log_likelihood(z0)[0] == pytest.approx(fixed.log_likelihood(z0)[0], rel=1e-12)
    Z = rng.normal(0, 0.01, (5, space.ndim))
    np.testing.assert_allclose(profiled.log_likelihood_frames(Z).sum(axis=1), profiled.log_likelihood(Z),
                               rtol=1e-10)
    assert np.all(profiled.log_likelihood(Z) > fixed.log_likelihood(Z))  # the poses absorb part of the change


def test_pose_treatment_is_validated():
    with pytest.raises(ValueError, match="poses must be one of"):
        LikelihoodConfig(poses="free")
    with pytest.raises(ValueError, match="needs kind = 'points'"):
        LikelihoodConfig(kind="render", poses="profiled")
