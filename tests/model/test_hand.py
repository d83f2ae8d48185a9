"""The assembled hand model: posing, mirroring, shape parameterisation, limit surface."""

from __future__ import annotations

import numpy as np
import pytest

from ahs.model import kinematics as kin
from ahs.model import loop
from ahs.model.hand import load_hand
from ahs.model.pose_prior import sample_pose
from ahs.model.shape import ShapeParams, apply_shape

M = np.diag([-1.0, 1.0, 1.0])


def mirror_pose(theta: np.ndarray) -> np.ndarray:
    """The pose of the mirrored hand that mirrors the motion.

    ``M R(r) M = R(-M r)`` for the reflection ``M``; local coordinates keep flexion and
    flip twist and abduction (the mirrored bone frames are (-Mx, My, Mz)).
    """
    out = theta.copy()
    out[:3] = -M @ theta[:3]
    out[3:6] = M @ theta[3:6]
    loc = out[6:].reshape(-1, 3)
    loc[:, 1:] *= -1
    return out


def test_right_hand_is_the_mirror_of_the_left_in_any_pose(rng):
    L, R = load_hand("left"), load_hand("right")
    assert L.handedness == "left" and R.handedness == "right"
    for _ in range(3):
        theta = sample_pose(L.limits, rng, spread=0.9)
        theta[:3] = rng.normal(size=3)
        theta[3:6] = rng.normal(size=3) * 0.1
        kappa = rng.uniform(0.9, 1.1, L.n_shape)
        pl = L.pose(theta, kappa).points
        pr = R.pose(mirror_pose(theta), kappa).points
        assert np.allclose(pr, pl @ M, atol=1e-12)


def test_mirrored_pose_stays_inside_mirrored_limits(rng):
    L, R = load_hand("left"), load_hand("right")
    theta = sample_pose(L.limits, rng)
    loc = mirror_pose(theta)[6:].reshape(-1, 3)
    assert np.all(loc >= R.limits.lower - 1e-12) and np.all(loc <= R.limits.upper + 1e-12)


def test_posed_control_mesh_jacobians_match_finite_differences(rng):
    hand = load_hand("left")
    theta = sample_pose(hand.limits, rng)
    theta[:6] = rng.normal(size=6) * 0.3
    kappa = rng.uniform(0.9, 1.1, hand.n_shape)
    res = hand.pose(theta, kappa, vertices=hand.template.vertices, jacobian=True)
    idx = rng.choice(hand.n_pose, 8, replace=False)
    eps = 1e-6
    for j in idx:
        e = np.zeros(hand.n_pose)
        e[j] = eps
        num = (hand.pose(theta + e, kappa, hand.template.vertices).points
               - hand.pose(theta - e, kappa, hand.template.vertices).points) / (2 * eps)
        assert np.allclose(res.d_theta[:, :, j], num, atol=1e-8)
    for j in rng.choice(hand.n_shape, 5, replace=False):
        e = np.zeros(hand.n_shape)
        e[j] = eps
        num = (hand.pose(theta, kappa + e, hand.template.vertices).points
               - hand.pose(theta, kappa - e, hand.template.vertices).points) / (2 * eps)
        assert np.allclose(res.d_kappa[:, :, j], num, atol=1e-8)


def test_flexing_fingers_moves_tips_towards_the_palm():
    hand = load_hand("left")
    B = hand.n_bones
    theta = kin.identity_pose(B)
    names = hand.template.bone_names
    for b, n in enumerate(names):
        if n.startswith("finger") and not n.startswith("finger1"):
            theta[6 + 3 * (b - 1)] = 0.6
    _, tails0 = kin.joint_positions(hand.skeleton, kin.identity_pose(B), kin.identity_shape(B))
    _, tails1 = kin.joint_positions(hand.skeleton, theta, kin.identity_shape(B))
    tips = [b for b, n in enumerate(names) if n.endswith("-3.L") and not n.startswith("finger1")]
    dz = tails1.points[tips, 2] - tails0.points[tips, 2]
    assert np.all(dz > 0.02), dz  # +z is out of the palm


def test_shape_identity_and_effects():
    hand = load_hand("left")
    t = hand.template
    same = apply_shape(hand.skeleton, t.weights, t.vertices, t.bone_names, ShapeParams())
    assert np.allclose(same.vertices, t.vertices, atol=1e-12)
    assert np.allclose(same.skeleton.heads, hand.skeleton.heads, atol=1e-12)
    big = apply_shape(hand.skeleton, t.weights, t.vertices, t.bone_names, ShapeParams(scale=1.1))
    assert np.allclose(big.vertices, 1.1 * t.vertices, atol=1e-12)
    wide = apply_shape(hand.skeleton, t.weights, t.vertices, t.bone_names, ShapeParams(palm_width=1.2))
    palm_bones = [b for b, n in enumerate(t.bone_names) if not n.startswith("finger")]
    palm = t.weights[:, palm_bones].sum(axis=1) > 1 - 1e-9
    assert palm.sum() > 50
    assert np.allclose(wide.vertices[palm, 0], 1.2 * t.vertices[palm, 0])  # the palm stretches across
    assert np.allclose(wide.vertices[:, 1:], t.vertices[:, 1:])  # only across the palm
    # Each digit moves sideways rigidly with its base joint: finger shapes are kept.
    tip = [b for b, n in enumerate(t.bone_names) if n.startswith("finger5-3")][0]
    on = t.weights[:, tip] > 1 - 1e-9
    d0, d1 = t.vertices[on] - t.vertices[on].mean(0), wide.vertices[on] - wide.vertices[on].mean(0)
    assert np.allclose(d0, d1, atol=1e-12)
    # Heads of the digit bases stay on the mesh's palm: the skeleton moves with the mesh.
    th = ShapeParams(thickness=np.full(5, 1.3))
    thick = apply_shape(hand.skeleton, t.weights, t.vertices, t.bone_names, th)
    assert np.allclose(thick.skeleton.heads, hand.skeleton.heads)
    finger = [b for b, n in enumerate(t.bone_names) if n.startswith("finger3-3")][0]
    on = t.weights[:, finger] > 1 - 1e-9
    assert on.sum() >= 3
    r0 = np.linalg.norm(np.cross(t.vertices[on] - t.heads[finger], hand.skeleton.frames[finger][:, 1]), axis=1)
    r1 = np.linalg.norm(np.cross(thick.vertices[on] - t.heads[finger], hand.skeleton.frames[finger][:, 1]), axis=1)
    assert np.allclose(r1, 1.3 * r0, rtol=1e-9)


def test_shape_vector_round_trip(rng):
    hand = load_hand("left")
    x = rng.uniform(0.8, 1.2, 1 + hand.n_bones + 1 + 5)
    s = ShapeParams.from_vector(x)
    assert np.array_equal(s.to_vector(), x)
    assert np.array_equal(ShapeParams.from_json(s.to_json()).to_vector(), x)
    assert len(ShapeParams.names(hand.template.bone_names)) == len(x)
    with pytest.raises(ValueError):
        ShapeParams.from_vector(x[:-1])


def test_limit_surface_lies_on_independent_subdivision():
    """surface = W V is on the limit surface of igl.loop (5 levels + limit mask)."""
    from ahs.model.limit_check import check_on_limit_surface

    hand = load_hand("right")
    pts, _ = hand.surface(hand.template.vertices, 2)
    res = check_on_limit_surface(hand.template.vertices, hand.template.faces, pts, levels=5)
    edge = np.mean(np.linalg.norm(
        hand.template.vertices[hand.template.faces[:, 0]] - hand.template.vertices[hand.template.faces[:, 1]], axis=1))
    # Regular points: exact up to the level-5 interpolation error; Bezier patches: < 0.5 % of an edge.
    assert res.max < 0.005 * edge, res.line()
    assert res.p95 < 5e-6, res.line()


def test_linear_surface_is_the_control_mesh(rng):
    """The ablation's piecewise-linear surface: points are barycentric combinations of
    the face corners, tangents are the edge vectors, and its tessellation lies on the
    control triangles (so the walker and every basis matrix see the control mesh)."""
    lin = load_hand("left", "linear")
    assert lin.surface_kind == "linear" and load_hand("left").surface_kind == "loop"
    V = lin.template.vertices + 1e-3 * rng.standard_normal(lin.template.vertices.shape)
    F = lin.patches.faces
    n = 200
    fi = rng.integers(0, len(F), n)
    uv = rng.dirichlet([1, 1, 1], n)[:, 1:]
    S = loop.evaluate(lin.patches, fi, uv, V)
    a, b, c = V[F[fi, 0]], V[F[fi, 1]], V[F[fi, 2]]
    w = 1 - uv.sum(1, keepdims=True)
    np.testing.assert_allclose(S.positions, w * a + uv[:, :1] * b + uv[:, 1:] * c, atol=1e-12)
    np.testing.assert_allclose(S.du, b - a, atol=1e-12)
    np.testing.assert_allclose(S.dv, c - a, atol=1e-12)
    # The Loop surface differs from the control mesh (it shrinks towards the inside).
    S_loop = loop.evaluate(load_hand("left").patches, fi, uv, V)
    assert np.median(np.linalg.norm(S_loop.positions - S.positions, axis=1)) > 1e-4
    # Walking across an edge keeps the point on the flat surface (same parameters).
    fi2, uv2 = loop.walk(lin.patches, fi, uv, 0.7 * rng.standard_normal((n, 2)))
    P2 = loop.evaluate(lin.patches, fi2, uv2, V).positions
    tri = V[F[fi2]]
    bary = np.stack([1 - uv2.sum(1), uv2[:, 0], uv2[:, 1]], 1)
    np.testing.assert_allclose(P2, np.einsum("nk,nkd->nd", bary, tri), atol=1e-12)
    # Its tessellation: every point on a control triangle.
    pts, _ = lin.surface(V, 2)
    tess = lin.tessellation(2)
    tri = V[F[tess.face_idx]]
    bary = np.stack([1 - tess.uv.sum(1), tess.uv[:, 0], tess.uv[:, 1]], 1)
    np.testing.assert_allclose(pts, np.einsum("nk,nkd->nd", bary, tri), atol=1e-12)
