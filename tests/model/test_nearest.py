"""Closest points on a moving mesh (ahs.model.nearest) against libigl and brute force."""

import igl
import numpy as np
import pytest

from ahs.model import kinematics as kin
from ahs.model import nearest
from ahs.model.hand import load_hand


@pytest.fixture(scope="module")
def hand():
    return load_hand("left")


def _brute(P, V, tri):
    """Exact closest triangle by testing every triangle."""
    A, B, C = V[tri[:, 0]], V[tri[:, 1]], V[tri[:, 2]]
    d2, bary = nearest.closest_point_triangles(P[:, None], A[None], B[None], C[None])
    best = np.argmin(d2, axis=1)
    return d2[np.arange(len(P)), best]


def test_point_triangle_regions_match_a_dense_sampling(rng):
    # Every Voronoi region of the triangle (3 vertices, 3 edges, the face) is hit by
    # some of these points; the closest point must beat a dense sampling of the triangle.
    A, B, C = np.array([0.0, 0, 0]), np.array([1.0, 0, 0]), np.array([0.2, 0.9, 0])
    P = rng.uniform(-1.0, 2.0, (400, 3))
    d2, bary = nearest.closest_point_triangles(P, A, B, C)
    assert np.all(bary >= -1e-12) and np.allclose(bary.sum(1), 1.0)
    Q = bary[:, :1] * A + bary[:, 1:2] * B + bary[:, 2:] * C
    assert np.allclose(np.sum((P - Q) ** 2, 1), d2)
    s = np.linspace(0, 1, 201)
    u, v = np.meshgrid(s, s)
    keep = u + v <= 1
    S = A + u[keep, None] * (B - A) + v[keep, None] * (C - A)
    dense = np.min(np.sum((P[:, None] - S[None]) ** 2, -1), axis=1)
    assert np.all(d2 <= dense + 1e-12)
    assert np.all(d2 >= dense - 2e-5)  # the sampling's own resolution


def test_degenerate_triangle_gives_a_finite_answer():
    A = np.array([0.0, 0, 0]); B = np.array([1.0, 0, 0])
    d2, bary = nearest.closest_point_triangles(np.array([[0.5, 1.0, 0.0]]), A, B, B)
    assert np.all(np.isfinite(bary)) and d2[0] == pytest.approx(1.0)


def test_vertex_triangles_lists_every_incidence():
    tri = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4]])
    adj = nearest.vertex_triangles(tri, 6)
    for v in range(5):
        assert set(adj[v]) == set(np.flatnonzero((tri == v).any(1)))
    assert adj.shape == (6, 3) and np.all(adj[5] == 0)


def test_closest_on_posed_hand_matches_libigl(hand, rng):
    """Points near a posed hand's tessellation (4 mm noise) and 3 % outliers (3 cm):
    the same squared distance as libigl's AABB search, to rounding."""
    tess = hand.tessellation(4)
    theta = kin.identity_pose(hand.skeleton.n_bones)
    theta[6:] += rng.normal(0.0, 0.3, len(theta) - 6)
    X = kin.pose_vertices(hand.skeleton, hand.template.weights, hand.template.vertices, theta,
                          kin.identity_shape(hand.skeleton.n_bones)).points
    V = np.ascontiguousarray(tess.W @ X)
    tri = np.ascontiguousarray(tess.triangles, dtype=np.int64)
    P = V[rng.choice(len(V), 1500)] + rng.normal(0.0, 0.004, (1500, 3))
    P[:50] += rng.normal(0.0, 0.03, (50, 3))
    P = np.ascontiguousarray(P)
    ti, bary, d2 = nearest.closest_on_mesh(P, V, tri, cache_key=tess)
    ref = np.asarray(igl.point_mesh_squared_distance(P, V, tri)[0]).ravel()
    assert np.allclose(np.sqrt(d2), np.sqrt(ref), atol=1e-12, rtol=0)
    Q = np.einsum("nk,nkd->nd", bary, V[tri[ti]])
    assert np.allclose(np.sum((P - Q) ** 2, 1), d2)
    # the cached adjacency is the one for this tessellation, and k=1 is measurably worse
    _, _, d2_1 = nearest.closest_on_mesh(P, V, tri, k=1)
    assert np.all(d2_1 >= d2 - 1e-15)


def test_closest_on_small_mesh_matches_brute_force(rng):
    V = rng.normal(size=(30, 3))
    tri = np.array([rng.choice(30, 3, replace=False) for _ in range(40)])
    P = rng.normal(size=(200, 3))
    _, _, d2 = nearest.closest_on_mesh(P, V, tri, k=30)  # every vertex: exact by construction
    assert np.allclose(d2, _brute(P, V, tri))


def test_no_points():
    ti, bary, d2 = nearest.closest_on_mesh(np.zeros((0, 3)), np.eye(3), np.array([[0, 1, 2]]))
    assert ti.shape == (0,) and bary.shape == (0, 3) and d2.shape == (0,)


def test_ties_go_to_the_same_triangle_whatever_the_rounding(rng):
    """A point over a vertex is equally close to every triangle around it: the answer
    must not depend on the last bits of the input (two runs that differ by rounding
    elsewhere must pick the same triangle)."""
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]])
    tri = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 1]])
    P = np.array([[0.0, 0.0, 0.3]])
    picks = set()
    for eps in (0.0, 1e-17, -1e-17, 3e-16, -2e-16):
        ti, _, d2 = nearest.closest_on_mesh(P + eps, V + eps * rng.standard_normal(V.shape), tri, k=5)
        picks.add(int(ti[0]))
        assert d2[0] == pytest.approx(0.09)
    assert len(picks) == 1


def test_exact_distances_agree_with_the_closest_points_and_each_other(rng):
    """The evaluation's exact distances (a kept AABB tree and a one-shot query) against
    the brute-force closest points of a small mesh."""
    V = rng.normal(size=(30, 3))
    F = np.array([rng.choice(30, 3, replace=False) for _ in range(40)])
    P = rng.normal(size=(200, 3)) * 1.5
    best = np.sqrt(_brute(P, V, F))
    tree = nearest.SurfaceDistance(V, F)
    np.testing.assert_allclose(tree(P), best, atol=1e-12)
    np.testing.assert_allclose(nearest.point_surface_distance(P, (V, F)), best, atol=1e-12)
    assert tree(np.zeros((0, 3))).shape == (0,)
    with pytest.raises(ValueError, match="a surface is"):
        nearest.SurfaceDistance(V[:, :2], F)
