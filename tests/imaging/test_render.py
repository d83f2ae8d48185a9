"""The depth renderer against analytic geometry, an independent Mitsuba render, and FD."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from ahs.imaging.camera import Intrinsics, backproject_depth, ray_directions
from ahs.imaging.presets import ellipsoid_mesh, load_preset, plane_mesh, wall_mesh
from ahs.imaging.render import DepthRenderer, render_depth

mi = pytest.importorskip("mitsuba")
dr = pytest.importorskip("drjit")

SMALL = Intrinsics(96, 72, 80.0, 80.0, 45.3, 37.9, 0.125)


def rot(ax: float, ay: float) -> np.ndarray:
    cx, sx, cy, sy = math.cos(ax), math.sin(ax), math.cos(ay), math.sin(ay)
    return np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]]) @ np.array(
        [[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])


def interior(mesh_id: np.ndarray, mesh: int, width: int = 1) -> np.ndarray:
    """Pixels of `mesh` whose (2 width + 1)^2 neighbourhood hits the same mesh."""
    m = mesh_id == mesh
    return ndimage.binary_erosion(m, structure=np.ones((3, 3)), iterations=width)


@pytest.mark.parametrize("tilt", [(0.0, 0.0), (0.4, -0.6), (-0.7, 0.3)])
def test_plane_matches_analytic_depth(tilt):
    R = rot(*tilt)
    n = R @ np.array([0.0, 0.0, -1.0])
    c = np.array([0.01, -0.02, 0.8])
    V, F = plane_mesh(c, n, (12.0, 12.0), up=R @ np.array([0.0, -1.0, 0.0]))
    out = render_depth(SMALL, {"plane": (V, F)})
    r = ray_directions(SMALL)
    z_true = (n @ c) / (r @ n)
    assert out.mask.all() and (out.mesh_id == 0).all()
    np.testing.assert_allclose(out.depth, z_true, rtol=2e-6)
    # Normals face the camera; barycentrics reproduce the hit point.
    np.testing.assert_allclose(out.normal, np.broadcast_to(n, out.normal.shape), atol=1e-5)
    P = backproject_depth(out.depth, SMALL)
    hit = np.einsum("hwk,hwkc->hwc", out.bary, V[F[out.triangle]])
    np.testing.assert_allclose(hit, P, atol=1e-5)  # float32 barycentrics x 6 m coordinates
    assert np.allclose(out.bary.sum(-1), 1, atol=1e-5) and (out.bary > -1e-5).all()


def test_sphere_matches_analytic_depth():
    c, rad = np.array([0.03, -0.02, 0.5]), 0.08
    V, F = ellipsoid_mesh(c, [rad] * 3, n_lat=64, n_lon=128)
    out = render_depth(SMALL, {"ball": (V, F)})
    r = ray_directions(SMALL)
    # Analytic ray-sphere intersection: z t^2 |r|^2 - 2 t (r . c) + |c|^2 - rad^2 = 0.
    a = (r * r).sum(-1)
    b = r @ c
    disc = b**2 - a * (c @ c - rad**2)
    hit_true = disc > 0
    z_true = np.where(hit_true, (b - np.sqrt(np.maximum(disc, 0))) / a, 0.0)
    # The tessellation lies inside the sphere, within its sagitta rad (1 - cos(max angle)).
    sag = rad * (1 - math.cos(math.pi / 64))
    inner_hit = disc > a * (2 * rad * 0.02) ** 2  # rays clearly inside the silhouette
    assert out.mask[inner_hit].all()
    assert not out.mask[~hit_true].any()
    P = backproject_depth(out.depth, SMALL)[inner_hit]
    dist = np.linalg.norm(P - c, axis=-1)
    assert (dist <= rad + 1e-6).all() and (dist >= rad - sag - 1e-6).all()
    # Depth differs from the true sphere by at most the sagitta seen along the ray.
    err = out.depth[inner_hit] - z_true[inner_hit]
    assert err.min() > -1e-6 and err.max() < 0.01  # 1 cm bound at grazing rays
    assert np.median(err) < sag


def test_stride_is_subsampling_and_meshes_have_ids():
    intr = load_preset("sr300").intrinsics
    hand = ellipsoid_mesh([0.0, 0.0, 0.6], [0.09, 0.05, 0.03], rotation=rot(0.3, 0.5))
    wall = wall_mesh(1.0)
    r1 = DepthRenderer(intr)
    r1.add_mesh("hand", *hand)
    assert r1.add_mesh("wall", *wall) == 1
    full = r1.render()
    r3 = DepthRenderer(intr, stride=3)
    r3.add_mesh("hand", *hand)
    r3.add_mesh("wall", *wall)
    sub = r3.render()
    assert sub.depth.shape == (160, 214) and sub.stride == 3
    np.testing.assert_array_equal(sub.mask, full.mask[::3, ::3])
    np.testing.assert_array_equal(sub.mesh_id, full.mesh_id[::3, ::3])
    np.testing.assert_allclose(sub.depth, full.depth[::3, ::3], rtol=1e-6)
    hand_px = full.mask_of("hand")
    assert 2000 < hand_px.sum() < 60000
    assert full.mask_of("wall").sum() + hand_px.sum() == full.mask.sum()
    assert (full.depth[hand_px] < 0.7).all() and np.allclose(full.depth[full.mask_of("wall")], 1.0,
                                                             atol=1e-5)


@pytest.mark.parametrize("preset", ["sr300", "kinect_v1", "kinect_v2"])
def test_matches_independent_mitsuba_aov_render(preset):
    """Same meshes through Mitsuba's own camera (preset XML) and aov integrator."""
    pr = load_preset(preset)
    intr = pr.intrinsics
    hand = ellipsoid_mesh([0.06, -0.04, 0.75], [0.09, 0.05, 0.03], rotation=rot(0.5, -0.7),
                          n_lat=24, n_lon=48)
    wall = wall_mesh(1.3, tilt_deg=(15.0, -10.0))
    r = DepthRenderer(intr)
    r.add_mesh("hand", *hand)
    r.add_mesh("wall", *wall)
    ours = r.render()

    loaded = mi.load_file(str(pr.path))

    def mesh(V, F, name):
        m = mi.Mesh(name, len(V), len(F))
        p = mi.traverse(m)
        p["vertex_positions"] = mi.Float(V.astype(np.float32).ravel())
        p["faces"] = mi.UInt32(F.astype(np.uint32).ravel())
        p.update()
        return m

    scene = mi.load_dict({"type": "scene", "sensor": loaded.sensors()[0],
                          "integrator": loaded.integrator(),
                          "hand": mesh(*hand, "hand"), "wall": mesh(*wall, "wall")})
    img = np.array(mi.render(scene))
    assert img.shape[:2] == (intr.height, intr.width)
    t = img[..., -1].astype(np.float64)
    # aov depth is the ray distance from the near-clip plane (measured: ray origins sit on
    # the plane z = near_clip), so z = near + t * d_z with d_z of the unit ray direction.
    d = ray_directions(intr)
    dz = 1.0 / np.linalg.norm(d, axis=-1)
    z_aov = np.where(t > 0, pr.depth_min_m + t * dz, 0.0)
    # Mitsuba clips at far_clip = the preset's maximum range; the renderer does not clip.
    in_range = ours.depth < pr.depth_max_m - 1e-3
    assert ((z_aov > 0) == ours.mask)[in_range].mean() > 0.9999
    for k in (0, 1):
        sel = interior(ours.mesh_id, k) & in_range
        assert sel.sum() > 1000
        err = np.abs(z_aov - ours.depth)[sel]
        assert err.max() < 2e-6, (preset, k, err.max())


def ad_scene(stride: int = 4):
    intr = load_preset("sr300").intrinsics
    V, F = ellipsoid_mesh([0.02, -0.01, 0.6], [0.08, 0.05, 0.03], rotation=rot(0.5, 0.4),
                          n_lat=12, n_lon=24)
    r = DepthRenderer(intr, stride=stride)
    r.add_mesh("wall", *wall_mesh(0.9))
    r.add_mesh("hand", V, F)
    rng = np.random.default_rng(7)
    delta = rng.standard_normal(V.shape)
    delta /= np.linalg.norm(delta, axis=1, keepdims=True)  # unit displacement per vertex
    return r, V, F, delta


def depth_on_triangles(intr, stride, V, F, tri):
    """float64 depth of the plane of triangle tri[i, j] along pixel (i, j)'s ray."""
    p0, p1, p2 = (V[F[tri, k]] for k in range(3))
    n = np.cross(p1 - p0, p2 - p0)
    r = ray_directions(intr, stride)
    return (n * p0).sum(-1) / (n * r).sum(-1)


def test_forward_and_reverse_ad_match_finite_differences():
    r, V, F, delta = ad_scene()
    base = r.render()
    hand_id = r.mesh_id("hand")
    P = mi.Float(V.astype(np.float32).ravel())
    dr.enable_grad(P)
    res = r.depth_ad({"hand": P})
    dr.set_grad(P, mi.Float(delta.astype(np.float32).ravel()))
    dr.forward_to(res.depth)
    ad = dr.grad(res.depth).numpy().reshape(r.shape).astype(np.float64)

    # (1) central differences of the renderer itself (BVH rebuilt at V +- h delta).
    h = 1e-4
    r.set_vertices("hand", V + h * delta)
    plus = r.render()
    r.set_vertices("hand", V - h * delta)
    minus = r.render()
    r.set_vertices("hand", V)
    fd = (plus.depth - minus.depth) / (2 * h)
    same = ((plus.triangle == base.triangle) & (minus.triangle == base.triangle)
            & (plus.mesh_id == hand_id) & (minus.mesh_id == hand_id))
    sel = same & interior(base.mesh_id, hand_id, 2)
    assert sel.sum() > 150
    err = np.abs(ad - fd)[sel]
    # float32 depth limits FD to ~1e-3 absolute at h = 0.1 mm; O(h^2) near grazing faces.
    assert np.median(err / np.abs(fd[sel]).clip(0.05)) < 2e-3
    assert (err <= 0.02 * np.abs(fd[sel]) + 3e-3).all(), err.max()
    # Pixels on the wall do not depend on the hand.
    assert np.abs(ad[base.mesh_id == r.mesh_id("wall")]).max() == 0.0

    # (2) float64 central differences of the exact intersection with the hit triangle.
    hh = 1e-6
    def exact(Vx):
        return depth_on_triangles(r.intrinsics, r.stride, Vx, F, base.triangle)

    fd64 = (exact(V + hh * delta) - exact(V - hh * delta)) / (2 * hh)
    on_hand = base.mesh_id == hand_id
    rel = np.abs(ad - fd64)[on_hand] / np.abs(fd64[on_hand]).clip(0.05)
    assert rel.max() < 2e-3, rel.max()

    # (3) reverse mode: gradient of a weighted depth sum, checked along delta.
    rng = np.random.default_rng(3)
    w = rng.standard_normal(r.shape) * on_hand
    P2 = mi.Float(V.astype(np.float32).ravel())
    dr.enable_grad(P2)
    res2 = r.depth_ad({"hand": P2})
    loss = dr.sum(res2.depth * mi.Float(w.astype(np.float32).ravel()))
    dr.backward(loss)
    g = dr.grad(P2).numpy().reshape(-1, 3).astype(np.float64)
    np.testing.assert_allclose((g * delta).sum(), (w * fd64).sum(), rtol=2e-3)


def test_rebuild_only_when_asked():
    intr = SMALL
    V, F = plane_mesh([0, 0, 1.0], [0, 0, -1.0], (0.4, 0.4))
    r = DepthRenderer(intr)
    r.add_mesh("card", V, F)
    before = r.render()
    # Move the card back by 10 cm without rebuilding: depth follows the vertices, but the
    # rays still find the triangles of the old BVH (same mask).
    r.set_vertices("card", V + [0, 0, 0.1], rebuild=False)
    stale = r.render()
    np.testing.assert_array_equal(stale.mask, before.mask)
    np.testing.assert_allclose(stale.depth[stale.mask], 1.1, rtol=1e-6)
    r.rebuild()
    fresh = r.render()
    assert fresh.mask.sum() < before.mask.sum()  # farther away -> smaller in the image
    np.testing.assert_allclose(fresh.depth[fresh.mask], 1.1, rtol=1e-6)


def test_empty_scene_and_bad_meshes():
    r = DepthRenderer(SMALL, stride=2)
    out = r.render()
    assert not out.mask.any() and (out.depth == 0).all() and (out.mesh_id == -1).all()
    with pytest.raises(ValueError, match="out of range"):
        r.add_mesh("bad", np.zeros((3, 3)), [[0, 1, 3]])
    r.add_mesh("tri", [[0, 0, 1], [0.1, 0, 1], [0, 0.1, 1]], [[0, 1, 2]])
    with pytest.raises(ValueError, match="vertices"):
        r.set_vertices("tri", np.zeros((4, 3)))
    with pytest.raises(KeyError):
        r.depth_ad({"nope": mi.Float([0.0])})


def test_kernels_are_cached_across_iterations():
    """From the second iteration on (new vertex values, BVH rebuilt) nothing recompiles."""
    r, V, F, _ = ad_scene()
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        for it in range(3):
            dr.kernel_history()  # reading clears it
            Vi = V + 1e-3 * it
            r.set_vertices("hand", Vi)
            P = mi.Float(Vi.astype(np.float32).ravel())
            dr.enable_grad(P)
            res = r.depth_ad({"hand": P})
            dr.backward(dr.sum(dr.square(res.depth - 0.5)))
            dr.eval(dr.grad(P))
            r.render()
            kernels = [k for k in dr.kernel_history() if k.get("type") == dr.KernelType.JIT]
            assert kernels
            if it > 0:
                assert all(k["cache_hit"] for k in kernels), it
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)


def run_python(code: str, **env):
    import os
    import subprocess
    import sys

    e = dict(os.environ, **env)
    root = str(Path(__file__).resolve().parents[2])
    e["PYTHONPATH"] = root + os.pathsep + e.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=e,
                          timeout=120)


def test_variant_choice():
    from ahs.errors import InputError
    from ahs.imaging.variant import active_variant, ensure_variant

    v = ensure_variant()
    assert v == active_variant() == mi.variant() and ensure_variant(v) == v
    with pytest.raises(InputError, match="already active"):
        ensure_variant("cuda" if v.startswith("llvm") else "llvm")
    code = ("from ahs.imaging.variant import ensure_variant\n"
            "from ahs.errors import InputError\n"
            "try:\n    print('OK', ensure_variant())\n"
            "except InputError as e:\n    print('ERR', e)\n")
    bad = run_python(code, AHS_VARIANT="vulkan")
    assert "ERR unknown Mitsuba variant 'vulkan'" in bad.stdout, bad.stdout + bad.stderr
    cuda = run_python(code, AHS_VARIANT="cuda")
    if dr.has_backend(dr.JitBackend.CUDA):
        assert "OK cuda_ad_rgb" in cuda.stdout
    else:
        assert "ERR" in cuda.stdout and "no CUDA GPU" in cuda.stdout, cuda.stdout + cuda.stderr


@pytest.mark.parametrize("name,size,f,c,unit,rng", [
    ("kinect_v1", (640, 480), 525.0, (319.5, 239.5), 1.0, (0.5, 4.0)),
    ("kinect_v2", (512, 424), 365.0, (255.5, 211.5), 1.0, (0.5, 4.5)),
    ("sr300", (640, 480), 476.007, (313.683, 242.755), 0.125, (0.2, 1.5)),
])
def test_presets_parse_and_load_in_mitsuba(name, size, f, c, unit, rng):
    pr = load_preset(name)
    i = pr.intrinsics
    assert (i.width, i.height, i.depth_unit_mm) == (*size, unit)
    np.testing.assert_allclose([i.fx, i.fy, i.cx, i.cy], [f, f, *c], rtol=1e-9)
    assert (pr.depth_min_m, pr.depth_max_m) == rng and pr.noise_model in (name, "sr300")
    sensor = mi.load_file(str(pr.path)).sensors()[0]
    assert tuple(sensor.film().size()) == size
    # Mitsuba's own rays through a few pixel centres = our ray directions.
    ij = np.array([[0, 0], [10, 300], [size[1] - 1, size[0] - 1], [200, 17]])
    pos = mi.Point2f(mi.Float((ij[:, 1] + 0.5) / size[0]), mi.Float((ij[:, 0] + 0.5) / size[1]))
    ray, _ = sensor.sample_ray(0.0, 0.5, pos, mi.Point2f(0.5, 0.5))
    d = np.array(ray.d).T
    ours = ray_directions(i)[ij[:, 0], ij[:, 1]]
    np.testing.assert_allclose(d, ours / np.linalg.norm(ours, axis=1, keepdims=True), atol=2e-6)


def test_unknown_preset_and_bad_xml(tmp_path):
    from ahs.errors import InputError

    with pytest.raises(InputError, match="unknown sensor preset"):
        load_preset("kinect_v7")
    bad = tmp_path / "bad.xml"
    bad.write_text("<scene><sensor type='perspective'>")
    with pytest.raises(InputError, match="not valid XML") as exc:
        load_preset(bad)
    assert str(bad) in str(exc.value)


def closed_and_outward(V, F):
    """Each edge in two faces with opposite orientation, and positive signed volume."""
    edges = {}
    for f in F:
        for a, b in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0])):
            edges[(a, b)] = edges.get((a, b), 0) + 1
    closed = all(edges.get((b, a), 0) == 1 and n == 1 for (a, b), n in edges.items())
    p = V[F]
    vol = np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6
    return closed, vol


def test_forearm_and_background_meshes():
    from ahs.imaging.presets import forearm_mesh, table_mesh

    wrist = np.array([0.05, 0.1, 0.6])
    V, F = forearm_mesh(wrist, [0.0, 1.0, 0.5], length_m=0.25)
    closed, vol = closed_and_outward(V, F)
    # Elliptical frustum volume pi L / 3 (a0 b0 + a1 b1 + sqrt(a0 b0 a1 b1)) (approx. ring).
    a0b0, a1b1 = 0.029 * 0.019, 0.040 * 0.034
    expect = math.pi * 0.25 / 3 * (a0b0 + a1b1 + math.sqrt(a0b0 * a1b1))
    assert closed and 0.97 * expect < vol < expect
    axis = np.array([0.0, 1.0, 0.5]) / np.linalg.norm([0.0, 1.0, 0.5])
    s = (V - wrist) @ axis
    assert abs(s.min()) < 1e-12 and abs(s.max() - 0.25) < 1e-12
    # The wide side faces the camera: the width axis lies in the image plane.
    near_wrist = V[np.abs(s) < 1e-9]
    assert np.ptp(near_wrist[:, 0]) == pytest.approx(0.058, abs=1e-3)
    for mesh in (ellipsoid_mesh([0, 0, 1], [0.1, 0.05, 0.02]),):
        closed, vol = closed_and_outward(*mesh)
        assert closed and vol > 0
    # The table seen from a camera 0.3 m above it fills the lower half of the image.
    out = render_depth(SMALL, {"table": table_mesh(0.3), "wall": wall_mesh(2.0)})
    table = out.mask_of("table")
    assert table[-1].all() and not table[0].any()
    up = np.broadcast_to([0.0, -1.0, 0.0], out.normal[table].shape)
    np.testing.assert_allclose(out.normal[table], up, atol=1e-5)


def test_an_old_llvm_is_one_line_saying_how_to_fix_it(tmp_path):
    """Dr.Jit on LLVM < 16 aborts the process at the first min/max kernel; ahs stops
    before that with one line (here with the machine's own LLVM 15, where it has one)."""
    from ahs.errors import InputError
    from ahs.imaging.variant import check_llvm

    check_llvm((19, 1, 7))
    check_llvm(())  # unknown: Dr.Jit decides
    with pytest.raises(InputError, match=r"LLVM 15\.0\.7.*needs LLVM >= 16.*libllvm19.*DRJIT_LIBLLVM_PATH"):
        check_llvm((15, 0, 7))
    old = [p for p in ("/lib/x86_64-linux-gnu/libLLVM-15.so.1", "/usr/lib/x86_64-linux-gnu/libLLVM-15.so.1")
           if os.path.exists(p)]
    if not old:
        pytest.skip("no LLVM 15 on this machine to load")
    e = {k: v for k, v in os.environ.items() if k != "AHS_VARIANT"} | {"DRJIT_LIBLLVM_PATH": old[0]}
    r = subprocess.run([sys.executable, "-m", "ahs.cli", "simulate", "--out", str(tmp_path / "s"), "--frames", "1"],
                       capture_output=True, text=True, env=e, timeout=120)
    assert r.returncode == 2, r.stderr
    assert r.stderr.count("\n") == 1 and "Dr.Jit loaded LLVM 15" in r.stderr
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize("hand", ["left", "right"])
def test_back_face_culling_keeps_every_hit_of_a_posed_hand(hand, rng):
    """A BVH of only the faces turned to the camera (about half) finds the same first
    hit, triangle and depth for every ray as the full BVH, in poses seen from the palm,
    the side and the back; and the hand's faces are wound outwards (the culling's
    premise), for both hands."""
    from ahs.model.hand import load_hand
    from ahs.model.pose_prior import sample_pose

    model = load_hand(hand)
    tess = model.tessellation(3)
    q0 = tess.W @ model.template.vertices
    p = q0[tess.triangles]
    volume = np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6
    assert volume > 0  # outward normals by the right-hand rule
    intr = load_preset("sr300").intrinsics
    culled = 0.0
    for k in range(3):
        theta = sample_pose(model.limits, rng, spread=0.8)
        theta[:3] = rng.normal(size=3) * 1.5
        X = model.pose(theta).points
        q = tess.W @ X
        q = q - q.mean(axis=0) + [0.01, -0.02, 0.45]
        full, half = DepthRenderer(intr, stride=2), DepthRenderer(intr, stride=2)
        full.add_mesh("hand", q, tess.triangles)
        half.add_mesh("hand", q, tess.triangles, cull_back_faces=True)
        a, b = full.render(), half.render()
        assert a.mask.sum() > 500
        np.testing.assert_array_equal(b.mask, a.mask)
        np.testing.assert_array_equal(b.triangle, a.triangle)
        np.testing.assert_array_equal(b.depth, a.depth)
        ja, jb = full.vertex_jacobian("hand"), half.vertex_jacobian("hand")
        np.testing.assert_array_equal(jb.ray, ja.ray)
        np.testing.assert_array_equal(jb.d_vertices, ja.d_vertices)
        # A moved surface without a rebuild: the depth follows it on the same faces.
        half.set_vertices("hand", q + [0, 0, 0.01], rebuild=False)
        full.set_vertices("hand", q + [0, 0, 0.01], rebuild=False)
        np.testing.assert_array_equal(half.render().depth, full.render().depth)
        culled += np.isnan(half._scene_vertices()).reshape(-1, 9)[:, 0].mean() / 3
    assert 0.35 < culled < 0.65  # about half the faces left out of the BVH


def test_back_face_culling_sees_a_mesh_behind_and_rebuilds(rng):
    """Culled and full BVHs agree with another (unculled) mesh behind the culled one,
    after a rebuild that turns the culled mesh round."""
    V, F = ellipsoid_mesh([0.0, 0.0, 0.8], [0.08, 0.05, 0.04])
    W_, WF = wall_mesh(1.0)
    out = []
    for cull in (False, True):
        r = DepthRenderer(SMALL)
        r.add_mesh("ball", V, F, cull_back_faces=cull)
        r.add_mesh("wall", W_, WF)
        first = r.render()
        R = rot(0.3, 2.0)
        r.set_vertices("ball", (V - [0, 0, 0.8]) @ R.T + [0.02, 0, 0.8])
        out.append((first, r.render()))
    for a, b in zip(*out):
        np.testing.assert_array_equal(b.mesh_id, a.mesh_id)
        np.testing.assert_array_equal(b.triangle, a.triangle)
        np.testing.assert_allclose(b.depth, a.depth, rtol=0, atol=1e-7)
    assert (out[0][1].mesh_id == 0).sum() > 50 and (out[0][1].mesh_id == 1).sum() > 100
