"""Kinematics: exponential map, bone chain, LBS and retargeting against finite differences."""

from __future__ import annotations

import numpy as np
import pytest

from ahs.model import kinematics as K


def random_skeleton(rng: np.random.Generator, n_bones: int = 7) -> K.Skeleton:
    """A random tree with random orthonormal frames and bone lengths in metres."""
    parents = np.array([-1] + [int(rng.integers(0, b)) for b in range(1, n_bones)])
    heads = np.zeros((n_bones, 3))
    heads[1:] = rng.normal(scale=0.03, size=(n_bones - 1, 3))
    frames = K.exp_map(rng.normal(size=(n_bones, 3)))
    lengths = rng.uniform(0.02, 0.05, n_bones)
    palm = rng.random(n_bones) < 0.5  # the palm width stretches these
    palm[0] = True
    return K.Skeleton(parents, heads, lengths, frames, palm)


def random_mesh(rng, skel, n=40):
    V = rng.normal(scale=0.04, size=(n, 3))
    W = rng.random((n, skel.n_bones)) ** 4
    W /= W.sum(1, keepdims=True)
    return V, W


def random_params(rng, B, scale=0.6):
    theta = rng.normal(scale=scale, size=K.n_pose(B))
    theta[3:6] = rng.normal(scale=0.3, size=3)
    kappa = rng.uniform(0.8, 1.25, size=K.n_shape(B))
    return theta, kappa


def fd(f, x, eps=1e-6):
    """Central differences of f: R^n -> array, stacked on a last axis."""
    cols = []
    for i in range(len(x)):
        e = np.zeros_like(x)
        e[i] = eps
        cols.append((f(x + e) - f(x - e)) / (2 * eps))
    return np.stack(cols, axis=-1)


def test_exp_map_is_rotation(rng):
    r = rng.normal(size=(50, 3)) * 2
    R = K.exp_map(r)
    assert np.allclose(R @ np.swapaxes(R, -1, -2), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)
    # The axis is fixed and the angle is |r|.
    assert np.allclose(np.einsum("nij,nj->ni", R, r), r, atol=1e-12)
    ang = np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1, 1))
    th = np.linalg.norm(r, axis=1)
    assert np.allclose(ang, np.minimum(th % (2 * np.pi), 2 * np.pi - th % (2 * np.pi)), atol=1e-9)


@pytest.mark.parametrize("scale", [1.3, 1e-3, 1e-9, 0.0])
def test_exp_map_derivative_matches_finite_differences(rng, scale):
    for _ in range(5):
        r = rng.normal(size=3) * scale
        _, dR = K.exp_map_derivatives(r)
        num = fd(lambda x: K.exp_map(x), r, eps=1e-6)  # (3,3,3k)
        assert np.allclose(np.moveaxis(dR, 0, -1), num, atol=1e-8)


def test_bone_transforms_identity_at_rest(rng):
    skel = random_skeleton(rng)
    B = skel.n_bones
    G = K.bone_transforms(skel, K.identity_pose(B), K.identity_shape(B))
    assert np.allclose(G[:, :3, :3], skel.frames, atol=1e-12)
    assert np.allclose(G[:, :3, 3], skel.heads, atol=1e-12)


def test_lbs_is_identity_at_rest_and_rigid_for_one_bone(rng):
    skel = random_skeleton(rng)
    B = skel.n_bones
    V, W = random_mesh(rng, skel)
    kappa = rng.uniform(0.8, 1.2, K.n_shape(B))
    out = K.pose_vertices(skel, W, V, K.identity_pose(B), kappa).points
    assert np.allclose(out, V, atol=1e-12)
    # A global rigid motion moves every vertex rigidly, whatever the weights.
    theta = K.identity_pose(B)
    theta[:6] = [0.3, -0.2, 0.5, 0.1, 0.2, 0.3]
    out = K.pose_vertices(skel, W, V, theta, kappa).points
    R = K.exp_map(theta[:3])
    assert np.allclose(out, V @ R.T + theta[3:6], atol=1e-12)


def test_joint_rotation_rotates_about_joint(rng):
    """Rotating one bone moves the vertices bound to it about its head only."""
    skel = random_skeleton(rng)
    B = skel.n_bones
    b = B - 1  # a leaf (no children), so only its own vertices move
    assert b not in skel.parents
    V = rng.normal(scale=0.04, size=(10, 3))
    W = np.zeros((10, B))
    W[:, b] = 1
    theta = K.identity_pose(B)
    theta[6 + 3 * (b - 1) : 9 + 3 * (b - 1)] = [0.4, 0.0, 0.0]
    out = K.pose_vertices(skel, W, V, theta, K.identity_shape(B)).points
    h = skel.heads[b]
    # Distances to the head are preserved; the rotation axis is the bone's local x.
    assert np.allclose(np.linalg.norm(out - h, axis=1), np.linalg.norm(V - h, axis=1))
    ax = skel.frames[b][:, 0]
    assert np.allclose((out - h) @ ax, (V - h) @ ax)


def test_pose_jacobians_match_finite_differences(rng):
    skel = random_skeleton(rng)
    B = skel.n_bones
    V, W = random_mesh(rng, skel)
    theta, kappa = random_params(rng, B)
    res = K.pose_vertices(skel, W, V, theta, kappa, jacobian=True)
    num_t = fd(lambda t: K.pose_vertices(skel, W, V, t, kappa).points, theta)
    num_k = fd(lambda k: K.pose_vertices(skel, W, V, theta, k).points, kappa)
    assert np.abs(num_t).max() > 1e-3 and np.abs(num_k).max() > 1e-3
    assert np.allclose(res.d_theta, num_t, atol=1e-8)
    assert np.allclose(res.d_kappa, num_k, atol=1e-8)
    # Vertices: P is affine in each v_i with the per-vertex 3x3 block.
    dv = rng.normal(size=V.shape) * 1e-3
    moved = K.pose_vertices(skel, W, V + dv, theta, kappa).points
    assert np.allclose(moved - res.points, np.einsum("nij,nj->ni", res.d_vertices, dv), atol=1e-12)


def test_the_rest_chain_cache_never_serves_another_shape_or_skeleton(rng):
    """Posing reuses the rest chain of the last (skeleton, bone lengths); interleaved
    calls with other lengths, another skeleton and with or without derivatives must
    match the transforms computed from an explicit rest chain."""
    a, b = random_skeleton(rng), random_skeleton(rng)
    B = a.n_bones
    theta, k1 = random_params(rng, B)
    k2 = k1.copy()
    k2[3] *= 1.1
    for skel, kappa, jac in [(a, k1, True), (a, k2, True), (b, k2, True), (a, k2, False), (a, k2, True),
                             (a, k1, False), (a, k1, True), (b, k1, True)]:
        got = K.skinning_transforms(skel, theta, kappa, jac)
        ref = K.skinning_transforms(skel, theta, kappa, jac, rest=K.rest_chain(skel, kappa, jac))
        for x, y in zip(got, ref):
            assert (x is None and y is None) or np.array_equal(x, y)


def test_retarget_identity_and_jacobian(rng):
    skel = random_skeleton(rng)
    B = skel.n_bones
    V, W = random_mesh(rng, skel)
    assert np.allclose(K.retarget(skel, W, V, K.identity_shape(B)).points, V, atol=1e-12)
    _, kappa = random_params(rng, B)
    res = K.retarget(skel, W, V, kappa, jacobian=True)
    num = fd(lambda k: K.retarget(skel, W, V, k).points, kappa)
    assert np.allclose(res.d_kappa, num, atol=1e-8)
    dv = rng.normal(size=V.shape) * 1e-3
    moved = K.retarget(skel, W, V + dv, kappa).points
    assert np.allclose(moved - res.points, np.einsum("nij,nj->ni", res.d_vertices, dv), atol=1e-12)


def test_retarget_moves_vertices_with_the_joints(rng):
    """A vertex rigidly bound to a bone follows that bone's head when lengths change."""
    skel = random_skeleton(rng)
    B = skel.n_bones
    _, kappa = random_params(rng, B)
    heads, _ = K.joint_positions(skel, K.identity_pose(B), kappa)
    W = np.eye(B)
    out = K.retarget(skel, W, skel.heads, kappa).points
    assert np.allclose(out, heads.points, atol=1e-12)


def test_joint_jacobians_match_finite_differences(rng):
    skel = random_skeleton(rng)
    B = skel.n_bones
    theta, kappa = random_params(rng, B)
    heads, tails = K.joint_positions(skel, theta, kappa, jacobian=True)
    for i, res in enumerate((heads, tails)):
        num_t = fd(lambda t: K.joint_positions(skel, t, kappa)[i].points, theta)
        num_k = fd(lambda k: K.joint_positions(skel, theta, k)[i].points, kappa)
        assert np.allclose(res.d_theta, num_t, atol=1e-8)
        assert np.allclose(res.d_kappa, num_k, atol=1e-8)


def test_bone_lengths_follow_beta(rng):
    skel = random_skeleton(rng)
    B = skel.n_bones
    theta, kappa = random_params(rng, B)
    kappa[-1] = 1.0  # the palm width also lengthens palm bones that lie across the hand
    heads, tails = K.joint_positions(skel, theta, kappa)
    L = np.linalg.norm(tails.points - heads.points, axis=1)
    assert np.allclose(L, kappa[0] * kappa[1:-1] * skel.lengths)


@pytest.mark.parametrize("hand", ["left", "right"])
def test_palm_width_moves_the_joints_as_the_shape_model_does(hand):
    """At template bone lengths, the kinematic palm width ``w`` puts every joint where
    :func:`ahs.model.shape.apply_shape` moves it (palm joints' x times w, digits
    shifted with their base), and leaves y and z alone; the mesh follows."""
    from ahs.model.hand import load_hand
    from ahs.model.shape import ShapeParams, apply_shape

    m = load_hand(hand)
    skel, t = m.skeleton, m.template
    assert np.allclose(skel.heads[0], 0.0)
    kappa = K.identity_shape(skel.n_bones)
    kappa[-1] = 1.12
    heads, tails = K.joint_positions(skel, K.identity_pose(skel.n_bones), kappa)
    shaped = apply_shape(skel, t.weights, t.vertices, t.bone_names, ShapeParams(palm_width=1.12))
    want_tails = shaped.skeleton.heads + shaped.skeleton.lengths[:, None] * shaped.skeleton.frames[:, :, 1]
    assert np.allclose(heads.points, shaped.skeleton.heads, atol=1e-12)
    assert np.allclose(tails.points, want_tails, atol=1e-12)
    assert np.ptp(heads.points[:, 0]) > 1.05 * np.ptp(skel.heads[:, 0])  # the fingers spread
    V = K.retarget(skel, t.weights, t.vertices, kappa).points
    assert np.allclose(V, shaped.vertices, atol=1e-12)


def test_lbs_heads_follow_joint_positions(rng):
    """Vertices at the rest joints, rigidly skinned to their bone, land on the posed joints."""
    skel = random_skeleton(rng)
    B = skel.n_bones
    theta, kappa = random_params(rng, B)
    rest_heads, _ = K.joint_positions(skel, K.identity_pose(B), kappa)
    posed_heads, _ = K.joint_positions(skel, theta, kappa)
    out = K.pose_vertices(skel, np.eye(B), rest_heads.points, theta, kappa).points
    assert np.allclose(out, posed_heads.points, atol=1e-12)


def test_bad_parameter_shapes_raise(rng):
    skel = random_skeleton(rng)
    with pytest.raises(ValueError, match="theta"):
        K.bone_transforms(skel, np.zeros(3), K.identity_shape(skel.n_bones))
