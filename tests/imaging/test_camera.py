"""Camera maths against known geometry (no renderer involved)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ahs.imaging.camera import (
    Intrinsics,
    backproject_depth,
    incidence_angle,
    normals_from_depth,
    pixel_area_m2,
    pixel_centers,
    points_from_depth,
    project,
    project_jacobian,
    ray_directions,
    unproject,
)

INTR = Intrinsics(64, 48, 52.0, 55.0, 30.3, 25.1, 1.0)


def plane_depth(intr: Intrinsics, n: np.ndarray, d: float, stride: int = 1) -> np.ndarray:
    """Analytic z-depth of the plane n . X = d on every pixel ray (0 if behind)."""
    r = ray_directions(intr, stride)
    denom = r @ n
    ok = np.abs(denom) > 1e-12
    z = np.where(ok, d / np.where(ok, denom, 1.0), 0.0)
    return np.where(z > 0, z, 0.0)


def test_intrinsics_validation():
    with pytest.raises(ValueError, match="fx"):
        Intrinsics(64, 48, 0.0, 50.0, 32, 24, 1.0)
    with pytest.raises(ValueError, match="fy"):
        Intrinsics(64, 48, 50.0, float("nan"), 32, 24, 1.0)
    with pytest.raises(ValueError, match="width"):
        Intrinsics(0, 48, 50.0, 50.0, 32, 24, 1.0)
    with pytest.raises(ValueError, match="height"):
        Intrinsics(64, 10**7, 50.0, 50.0, 32, 24, 1.0)
    with pytest.raises(ValueError, match="number"):
        Intrinsics(64, 48, "50", 50.0, 32, 24, 1.0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="handedness"):
        Intrinsics(64, 48, 50.0, 50.0, 32, 24, 1.0, handedness="both")
    with pytest.raises(ValueError, match="depth_unit_mm"):
        Intrinsics(64, 48, 50.0, 50.0, 32, 24, -1.0)
    a = Intrinsics(64, 48, 50, 51, 32, 24, 0.125, handedness="right", sensor="x")
    assert Intrinsics.from_dict(a.to_dict()) == a
    assert isinstance(a.fx, float) and a.fx == 50.0
    with pytest.raises(ValueError, match="missing"):
        Intrinsics.from_dict({"width": 1})


def test_pixel_centre_convention():
    # The centre of pixel (i, j) is (j, i) (OpenCV, librealsense): its back-projection projects there.
    u, v = pixel_centers(INTR)
    assert u[0, 0] == 0 and v[0, 0] == 0 and u[3, 7] == 7 and v[3, 7] == 3
    P = backproject_depth(np.full((48, 64), 0.8), INTR)
    uv = project(P, INTR)
    np.testing.assert_allclose(uv[..., 0], u, atol=1e-9)
    np.testing.assert_allclose(uv[..., 1], v, atol=1e-9)
    # The principal point's ray is the optical axis.
    p = unproject(np.array([INTR.cx, INTR.cy]), 2.0, INTR)
    np.testing.assert_allclose(p, [0, 0, 2.0], atol=1e-12)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(st.floats(-2, 2), st.floats(-2, 2), st.floats(0.05, 10)),
                min_size=1, max_size=20))
def test_project_unproject_round_trip(pts):
    P = np.array(pts)
    uv = project(P, INTR)
    np.testing.assert_allclose(unproject(uv, P[:, 2], INTR), P, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("tilt_deg", [0.0, 25.0, 45.0])
def test_backprojected_plane_and_normals(tilt_deg):
    t = math.radians(tilt_deg)
    n = np.array([math.sin(t) * 0.6, math.sin(t) * 0.8, -math.cos(t)])  # faces the camera
    d = -0.9  # n . X = d  with n_z < 0 -> plane at z ~ 0.9 on the axis
    z = plane_depth(INTR, n, d)
    assert (z > 0).all()
    P = backproject_depth(z, INTR).reshape(-1, 3)
    # Recovered plane: least-squares fit through the points.
    c = P.mean(axis=0)
    _, _, vt = np.linalg.svd(P - c)
    n_fit = vt[-1] * np.sign(vt[-1] @ n)
    np.testing.assert_allclose(n_fit, n, atol=1e-9)
    np.testing.assert_allclose(P @ n, d, atol=1e-12)
    normals, valid = normals_from_depth(z, INTR)
    # Everything but the 1-pixel border is valid on a smooth plane.
    assert valid[1:-1, 1:-1].all() and not valid[0].any() and not valid[:, -1].any()
    np.testing.assert_allclose(normals[valid], np.broadcast_to(n, normals[valid].shape), atol=1e-9)
    # Incidence angle = angle between the ray and the normal.
    theta = incidence_angle(normals, INTR)
    r = ray_directions(INTR)
    r /= np.linalg.norm(r, axis=-1, keepdims=True)
    np.testing.assert_allclose(theta[valid], np.arccos(np.abs(r @ n))[valid], atol=1e-9)


def test_normals_invalid_at_discontinuities_and_holes():
    z = np.full((48, 64), 1.0)
    z[:, 30:] = 0.7  # a step of 30 cm
    z[10, 10] = 0.0  # a hole
    normals, valid = normals_from_depth(z, INTR)
    assert not valid[1:-1, 29:31].any()
    assert valid[1:-1, 1:28].sum() == 46 * 27 - 5  # all but the hole and its 4 neighbours
    assert valid[1:-1, 32:-1].all()
    np.testing.assert_allclose(normals[5, 40], [0, 0, -1], atol=1e-12)
    assert np.isnan(normals[10, 10]).all()


def test_stride_consistency():
    n = np.array([0.2, -0.1, -1.0])
    n /= np.linalg.norm(n)
    z = plane_depth(INTR, n, -1.0)
    for k in (2, 3):
        zk = plane_depth(INTR, n, -1.0, stride=k)
        np.testing.assert_allclose(zk, z[::k, ::k], rtol=1e-12)
        np.testing.assert_allclose(backproject_depth(zk, INTR, k),
                                   backproject_depth(z, INTR)[::k, ::k])
        pts, ij = points_from_depth(zk, INTR, stride=k)
        np.testing.assert_allclose(pts, backproject_depth(z, INTR)[::k, ::k][ij[:, 0], ij[:, 1]])
    with pytest.raises(ValueError, match="stride"):
        backproject_depth(z, INTR, stride=2)


def test_points_and_pixel_area():
    z = np.full((48, 64), 2.0)
    z[0, 0] = 0
    mask = np.zeros_like(z, bool)
    mask[5:10, 5:10] = True
    pts, ij = points_from_depth(z, INTR, mask)
    assert pts.shape == (25, 3) and (ij[:, 0] >= 5).all()
    pts_all, _ = points_from_depth(z, INTR)
    assert len(pts_all) == 48 * 64 - 1
    # The pixel areas of a fronto-parallel plane add up to the visible rectangle.
    a = pixel_area_m2(np.full((48, 64), 2.0), INTR)
    np.testing.assert_allclose(a.sum(), (64 * 2.0 / INTR.fx) * (48 * 2.0 / INTR.fy), rtol=1e-12)


def test_project_jacobian_matches_central_differences_and_min_z_clamps():
    rng = np.random.default_rng(5)
    P = np.column_stack([rng.uniform(-0.2, 0.2, (20, 2)), rng.uniform(0.3, 1.2, 20)])
    J = project_jacobian(P, INTR)
    eps = 1e-7
    for a in range(3):
        d = np.zeros(3)
        d[a] = eps
        fd = (project(P + d, INTR) - project(P - d, INTR)) / (2 * eps)
        assert np.allclose(J[:, :, a], fd, rtol=1e-6, atol=1e-6), a
    behind = np.array([[0.1, -0.1, -0.5], [0.1, -0.1, 0.0]])
    assert np.all(np.isnan(project(behind, INTR)))
    clamped = project(behind, INTR, min_z=1e-3)
    assert np.allclose(clamped, project(behind * [1, 1, 0] + [0, 0, 1e-3], INTR))
