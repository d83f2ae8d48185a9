"""The prior terms: residuals as the energy documents them, Jacobians against central differences."""

from __future__ import annotations

import numpy as np
import pytest

from ahs.fit import energy as en
from ahs.fit.priors import motion_term, pose_prior_term, scale_term
from ahs.model.hand import load_hand
from ahs.model.pose_prior import hand_limits, limit_residuals, prior_residuals


def _fd(fn, x, h=1e-6):
    cols = []
    for i in range(x.size):
        e = np.zeros(x.size)
        e[i] = h
        cols.append((fn((x.ravel() + e).reshape(x.shape)) - fn((x.ravel() - e).reshape(x.shape))) / (2 * h))
    return np.stack(cols, axis=1)


@pytest.fixture(scope="module")
def hand():
    return load_hand("left")


def test_pose_prior_term_stacks_each_frames_prior_and_limits(hand, rng):
    limits = hand_limits(hand.template.bone_names, "left")
    theta = 0.6 * rng.standard_normal((3, hand.n_pose))  # beyond some limits: the one-sided rows are active
    r, J = pose_prior_term(limits, theta, 2.0, 10.0)
    want = np.concatenate([np.concatenate([np.sqrt(2.0) * prior_residuals(limits, t)[0],
                                           np.sqrt(10.0) * limit_residuals(limits, t)[0]]) for t in theta])
    np.testing.assert_allclose(r, want)
    assert J.shape == (len(r), theta.size)
    # Limits are piecewise quadratic: differences away from the kinks.
    np.testing.assert_allclose(J.toarray(), _fd(lambda t: pose_prior_term(limits, t, 2.0, 10.0)[0], theta),
                               atol=1e-6)


def test_motion_term_scales_by_the_gap_and_is_exactly_linear(rng):
    theta = rng.standard_normal((4, 9))
    units = np.r_[np.ones(3), np.full(3, 100.0), np.ones(3)]
    gaps = np.array([1.0, 2.0, 4.0])
    r, J = motion_term(theta, units, gaps, 300.0)
    want = np.sqrt(300.0) * units * (theta[1:] - theta[:-1]) / gaps[:, None]
    np.testing.assert_allclose(r, want.ravel())
    np.testing.assert_allclose(J @ theta.ravel(), r)  # linear, no offset
    np.testing.assert_allclose(J.toarray(), _fd(lambda t: motion_term(t, units, gaps, 300.0)[0], theta), atol=1e-6)
    r1, J1 = motion_term(theta[:1], units, np.zeros(0), 300.0)
    assert r1.size == 0 and J1.shape == (0, 9)
    with pytest.raises(ValueError, match="gaps"):
        motion_term(theta, units, np.array([1.0, 0.0, 1.0]), 300.0)


def test_an_infinite_gap_unties_two_frames_and_only_them(rng):
    theta = rng.standard_normal((3, 9))
    units = np.ones(9)
    r, J = motion_term(theta, units, np.array([np.inf, 2.0]), 300.0)
    assert np.all(r[:9] == 0.0) and np.all(J[:9].toarray() == 0.0)
    np.testing.assert_allclose(r[9:], np.sqrt(300.0) * (theta[2] - theta[1]) / 2.0)


def test_scale_term_is_the_documented_gaussian(hand, rng):
    em = en.EnergyModel.from_hand(hand)
    W = en.scale_prior_root(em.bone_digit, 1000.0, 1000.0, 0.59, lambda_width=500.0)
    kappa = 1.0 + 0.05 * rng.standard_normal(em.n_shape)
    r, J = scale_term(kappa, W)
    assert r @ r == pytest.approx((kappa - 1) @ (W.T @ W) @ (kappa - 1))
    np.testing.assert_allclose(J.toarray(), _fd(lambda k: scale_term(k, W)[0], kappa), atol=1e-6)
    assert scale_term(np.ones(em.n_shape), W)[0] @ np.ones(em.n_shape) == 0.0  # the template costs nothing


def test_skeleton_and_l2_terms_match_differences(hand, rng):
    """The shape terms' blocks against central differences of their residuals, through
    the joints' and the retargeted template's own kappa derivatives."""
    from ahs.fit.joints import rest_joints
    from ahs.fit.priors import core_l2_term, instance_l2_term, skeleton_term
    from ahs.model import kinematics as kin

    em = en.EnergyModel.from_hand(hand)
    kappa = 1.0 + 0.04 * rng.standard_normal(em.n_shape)
    core = hand.template.vertices + 1e-3 * rng.standard_normal(hand.template.vertices.shape)
    A, leaves = em.regressor.A, em.regressor.leaves

    def skel(c, k):
        J, dJ = rest_joints(em.skeleton, k, leaves, jacobian=True)
        return skeleton_term(J, dJ, A, c, 7.0)

    r, blocks = skel(core, kappa)
    np.testing.assert_allclose(blocks["core"].toarray(), _fd(lambda c: skel(c, kappa)[0], core), atol=1e-6)
    np.testing.assert_allclose(blocks["kappa"], _fd(lambda k: skel(core, k)[0], kappa), atol=1e-6)

    def l2(c, k):
        T = kin.retarget(em.skeleton, em.weights, em.template, k, jacobian=True)
        return core_l2_term(c, T.points, T.d_kappa, 5.0)

    r, blocks = l2(core, kappa)
    np.testing.assert_allclose(blocks["core"].toarray(), _fd(lambda c: l2(c, kappa)[0], core), atol=1e-6)
    np.testing.assert_allclose(blocks["kappa"], _fd(lambda k: l2(core, k)[0], kappa), atol=1e-6)

    inst = core[None] + 1e-3 * rng.standard_normal((2,) + core.shape)
    r, blocks = instance_l2_term(inst, core, 3.0)
    np.testing.assert_allclose(r, 3.0 * (inst - core[None]).ravel())
    np.testing.assert_allclose(blocks["inst"] @ inst.ravel() + blocks["core"] @ core.ravel(), r, atol=1e-15)
    assert instance_l2_term(np.zeros((0,) + core.shape), core, 3.0)[1]["core"].shape == (0, core.size)
