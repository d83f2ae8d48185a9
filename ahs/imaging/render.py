"""The project's one depth renderer: Mitsuba ray casting, differentiable in Dr.Jit.

One ray per pixel centre of a pinhole camera (conventions in :mod:`ahs.imaging.camera`:
OpenCV camera frame, pixel ``(i, j)`` centred at ``(j, i)``), optionally
only every k-th pixel (``stride``).  Output is z-depth in metres (0 where no hit), plus
which mesh, which triangle and which barycentric point each ray hit.

Design (measurements in FACTS.md):

* All meshes of a scene (hand, forearm stub, wall, table ...) are packed into ONE
  ``mi.Mesh`` with per-mesh vertex and face offsets; the mesh a ray hit follows from
  the global triangle index.  One ``params.update()`` then rebuilds one BVH, and mesh
  ids are plain integers (the order of :meth:`DepthRenderer.add_mesh`).
* Visibility comes from Embree/OptiX via ``ray_intersect_preliminary`` (triangle index
  only).  The depth, barycentrics and normal are then recomputed in Dr.Jit from the
  vertex array (Moeller-Trumbore), so that they are differentiable with respect to the
  vertex positions.  FACTS.md: this gives correct gradients where ``@dr.freeze`` and
  the built-in re-intersection did not.  The forward :meth:`DepthRenderer.render` uses
  the same code path, so the depth a fitter differentiates is exactly the depth a
  simulator writes.
* The BVH is rebuilt only in :meth:`DepthRenderer.rebuild` (or ``set_vertices(...,
  rebuild=True)``, the default), because a rebuild costs 70-90 % of an iteration.  A
  fitter may take several small steps between rebuilds: the triangle each ray hits is
  then that of the last rebuild, while depth follows the current vertices.
* A mesh added with ``cull_back_faces`` goes to the BVH with only its faces turned
  towards the camera (the others' vertices not a number, which Embree and OptiX leave
  out of a build): for a closed surface wound outwards the first hit is always such a
  face, and the build costs about half.  The render fitter's hand does this; the
  simulator's scenes (open walls, any winding) do not.
* Plain AD misses the visibility (silhouette) term: gradients are those of the depth
  of the triangle hit, valid away from silhouettes.  A fitter needs an extra term for
  silhouettes (FACTS.md).
* Ray directions are uploaded once per renderer and nothing that changes between
  iterations is a Python scalar, so Dr.Jit's kernel cache is hit from the second
  call on.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from ahs.imaging.camera import Intrinsics, ray_directions
from ahs.imaging.variant import ensure_variant


@dataclass(frozen=True)
class DepthRender:
    """A rendered (strided) depth image and what each pixel hit.

    Attributes:
        depth: (H', W') float64 z-depth in metres, 0 where the ray hit nothing.
        mask: (H', W') bool, True where the ray hit a mesh.
        mesh_id: (H', W') int32 index into ``names``, -1 where no hit.
        triangle: (H', W') int64 face index within its own mesh, -1 where no hit.
        bary: (H', W', 3) float64 barycentric weights of the triangle's three vertices
            (in face order), zeros where no hit; the hit point is
            ``sum_k bary[..., k] * V[F[triangle, k]]``.
        normal: (H', W', 3) float64 unit geometric normal of the hit triangle, flipped
            to face the camera; zeros where no hit.
        names: mesh names, indexed by ``mesh_id``.
        stride: the pixel stride k; the image is pixels ``[::k, ::k]`` of the full one.
    """

    depth: np.ndarray
    mask: np.ndarray
    mesh_id: np.ndarray
    triangle: np.ndarray
    bary: np.ndarray
    normal: np.ndarray
    names: tuple[str, ...]
    stride: int

    def mask_of(self, name: str) -> np.ndarray:
        """(H', W') bool: pixels whose ray hit mesh ``name`` first."""
        if name not in self.names:
            raise KeyError(f"no mesh named {name!r} (have {self.names})")
        return self.mesh_id == self.names.index(name)


class ADDepth(NamedTuple):
    """Differentiable per-ray result of :meth:`DepthRenderer.depth_ad` (flat, H'*W')."""

    depth: Any  # mi.Float z-depth in metres, 0 where no hit; carries AD
    hit: Any  # mi.Bool
    mesh_id: Any  # mi.Int32, -1 where no hit
    triangle: Any  # mi.Int32 face index within its own mesh, -1 where no hit
    bary: Any  # mi.Vector3f barycentric weights; carries AD
    normal: Any  # mi.Vector3f unit normal facing the camera; carries AD


@dataclass(frozen=True)
class VertexJacobian:
    """Per-ray depth derivatives of one mesh, compact (only rays that hit it), numpy.

    Attributes:
        ray: (n,) int64 flat ray index into the (H', W') image, row-major.
        depth: (n,) z-depth, metres.
        triangle: (n,) face index within the mesh.
        vertex_ids: (n, 3) the face's vertex indices, face order.
        bary: (n, 3) barycentric weights of those vertices at the hit point.
        normal: (n, 3) unit normal facing the camera.
        d_vertices: (n, 3, 3) ``[n, k, :] = d depth_n / d p_k`` (metres per metre).
        n_rays: H' * W'.
    """

    ray: np.ndarray
    depth: np.ndarray
    triangle: np.ndarray
    vertex_ids: np.ndarray
    bary: np.ndarray
    normal: np.ndarray
    d_vertices: np.ndarray
    n_rays: int = 0

    @staticmethod
    def empty() -> "VertexJacobian":
        z = np.zeros(0, dtype=np.int64)
        f = np.zeros((0, 3))
        return VertexJacobian(z, np.zeros(0), z, np.zeros((0, 3), np.int64), f, f,
                              np.zeros((0, 3, 3)))

    def __len__(self) -> int:
        return len(self.ray)


@dataclass
class _MeshEntry:
    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int64
    cull_back_faces: bool = False


#: :meth:`DepthRenderer.add_mesh` ``cull_back_faces``: a face stays in the BVH unless its
#: unit outward normal n and the unit direction c from the camera to its centre have
#: ``n . c > BACK_FACE_COSINE``: faces within about 6 degrees of edge-on are kept, so
#: that a face turning towards the camera between two rebuilds (the fitter keeps a BVH
#: while the surface moves by less than a quarter pixel) is already there.
BACK_FACE_COSINE = 0.1


class DepthRenderer:
    """Holds a Mitsuba scene of triangle meshes seen by one pinhole depth camera.

    Typical use (simulator)::

        r = DepthRenderer(intr)
        r.add_mesh("hand", V, F); r.add_mesh("wall", *wall_mesh(0.9))
        out = r.render()                    # numpy DepthRender
        r.set_vertices("hand", V2)          # next frame: rebuilds the BVH

    Typical use (render-and-compare fitter)::

        P = mi.Float(V.ravel()); dr.enable_grad(P)
        res = r.depth_ad({"hand": P})       # mi.Float per ray, differentiable
        loss = dr.sum(dr.select(res.hit & valid, dr.square(res.depth - observed), 0))
        dr.backward(loss); g = dr.grad(P)   # (3V,) flat, x y z per vertex

    Args:
        intrinsics: camera (full resolution).
        stride: render every ``stride``-th pixel (rows and columns).
        variant: Mitsuba variant request, see :func:`ahs.imaging.variant.ensure_variant`.
    """

    _SCENE_MESH = "ahs_meshes"

    def __init__(self, intrinsics: Intrinsics, stride: int = 1, variant: str | None = None):
        ensure_variant(variant)
        import drjit as dr
        import mitsuba as mi

        self._mi, self._dr = mi, dr
        self.intrinsics = intrinsics
        self.shape = intrinsics.strided_shape(stride)
        self.stride = int(stride)
        d = ray_directions(intrinsics, stride).reshape(-1, 3)
        # z = 1 directions: the re-intersection's t is z-depth directly.
        self._dir = mi.Vector3f(*[mi.Float(np.ascontiguousarray(d[:, k], dtype=np.float32))
                                  for k in range(3)])
        dn = d / np.linalg.norm(d, axis=1, keepdims=True)
        self._ray = mi.Ray3f(mi.Point3f(0.0, 0.0, 0.0),
                             mi.Vector3f(*[mi.Float(np.ascontiguousarray(dn[:, k],
                                                                         dtype=np.float32))
                                           for k in range(3)]))
        dr.eval(self._dir, self._ray)
        self._dir_np: np.ndarray | None = None
        self._win_cache: tuple | None = None
        self._meshes: dict[str, _MeshEntry] = {}
        self._scene: Any = None
        self._params: Any = None
        self._faces_local: dict[str, Any] = {}  # per-mesh faces, flat UInt32
        self._pos_dr: dict[str, Any] = {}  # per-mesh positions at the last rebuild
        self._topology_dirty = True
        self._positions_dirty = True

    # -- scene content ----------------------------------------------------------------
    @property
    def names(self) -> tuple[str, ...]:
        """Mesh names in id order."""
        return tuple(self._meshes)

    def mesh_id(self, name: str) -> int:
        """The integer id of mesh ``name`` in :attr:`DepthRender.mesh_id`."""
        return self.names.index(name)

    def vertices(self, name: str) -> np.ndarray:
        """(V, 3) float64 stored positions of mesh ``name`` (a copy)."""
        return self._meshes[name].vertices.copy()

    def faces(self, name: str) -> np.ndarray:
        """(F, 3) int64 faces of mesh ``name`` (a copy)."""
        return self._meshes[name].faces.copy()

    def add_mesh(self, name: str, vertices: npt.ArrayLike, faces: npt.ArrayLike,
                 cull_back_faces: bool = False) -> int:
        """Add (or replace) a mesh; returns its id.  The BVH is rebuilt at the next render.

        Args:
            vertices: (V, 3) metres, camera frame.
            faces: (F, 3) vertex indices (any winding; normals are flipped to the camera).
            cull_back_faces: leave the faces turned away from the camera out of the BVH
                at each rebuild (see :data:`BACK_FACE_COSINE`).  Only for a closed
                surface seen from outside whose faces are wound counter-clockwise seen
                from outside (outward normals by the right-hand rule): a ray then meets
                a face turned towards it first, so every hit is unchanged, and the BVH
                holds about half the faces (measured on the hand's level-3
                tessellation, 13896 faces, 2 threads: 10.0 -> 5.2 ms per build, the
                same hits, triangles and depths).  The mesh goes to the BVH with its
                own three vertices per face, those of a left-out face not a number
                (Embree and OptiX drop such faces when they build).
        """
        v, f = _check_mesh(vertices, faces)
        self._meshes[name] = _MeshEntry(v, f, bool(cull_back_faces))
        self._topology_dirty = True
        return self.mesh_id(name)

    def remove_mesh(self, name: str) -> None:
        """Remove mesh ``name``; ids of the meshes added after it shift down by one."""
        del self._meshes[name]
        self._topology_dirty = True

    def set_vertices(self, name: str, vertices: Any, rebuild: bool = True) -> None:
        """Replace the positions of mesh ``name`` (same vertex count).

        Args:
            vertices: (V, 3) numpy array, or a flat Dr.Jit ``Float`` of length 3V
                (x y z per vertex; detached here, the BVH has no gradients).
            rebuild: rebuild the BVH now (default).  With False the new positions are
                used for depth (both paths) but rays still find the triangles of the
                last rebuild, until :meth:`rebuild`.
        """
        entry = self._meshes[name]
        if isinstance(vertices, np.ndarray) or not hasattr(vertices, "numpy"):
            v = np.asarray(vertices, dtype=np.float64)
        else:
            v = np.asarray(self._dr.detach(vertices).numpy(), dtype=np.float64).reshape(-1, 3)
        if v.shape != entry.vertices.shape:
            raise ValueError(f"mesh {name!r} has {entry.vertices.shape} vertices, got {v.shape}")
        if not np.all(np.isfinite(v)):
            raise ValueError(f"mesh {name!r}: non-finite vertex positions")
        entry.vertices = v
        self._positions_dirty = True
        if rebuild:
            self.rebuild()
        elif not self._topology_dirty:
            self._pos_dr[name] = self._mi.Float(v.astype(np.float32).ravel())

    def rebuild(self) -> None:
        """Push all stored positions to Mitsuba and rebuild the BVH (FACTS.md: ~5 ms at 2k
        triangles, ~50 ms at 40k, on 2 threads)."""
        mi = self._mi
        if self._topology_dirty:
            self._build_scene()
        elif self._positions_dirty and self._scene is not None:
            self._params[f"{self._SCENE_MESH}.vertex_positions"] = mi.Float(self._scene_vertices())
            self._params.update()
            self._pos_dr = {n: mi.Float(e.vertices.astype(np.float32).ravel())
                            for n, e in self._meshes.items()}
        self._positions_dirty = False

    def _build_scene(self) -> None:
        mi = self._mi
        self._topology_dirty = False
        self._positions_dirty = False
        self._pos_dr = {n: mi.Float(e.vertices.astype(np.float32).ravel())
                        for n, e in self._meshes.items()}
        nf = [len(e.faces) for e in self._meshes.values()]
        self._foff = np.concatenate([[0], np.cumsum(nf)]).astype(np.int64)
        if self._foff[-1] == 0:
            self._scene = self._params = None
            return
        # The BVH's own vertex buffer: a culled mesh has three vertices per face.
        sv = [3 * len(e.faces) if e.cull_back_faces else len(e.vertices) for e in self._meshes.values()]
        soff = np.concatenate([[0], np.cumsum(sv)]).astype(np.int64)
        allf = np.concatenate([(np.arange(3 * len(e.faces)).reshape(-1, 3) if e.cull_back_faces else e.faces) + o
                               for e, o in zip(self._meshes.values(), soff)])
        allv = self._scene_vertices()
        mesh = mi.Mesh(self._SCENE_MESH, len(allv) // 3, len(allf))
        p = mi.traverse(mesh)
        p["vertex_positions"] = mi.Float(allv)
        p["faces"] = mi.UInt32(allf.astype(np.uint32).ravel())
        p.update()
        self._scene = mi.load_dict({"type": "scene", self._SCENE_MESH: mesh})
        self._params = mi.traverse(self._scene)
        # Local (per-mesh) faces for gathering from per-mesh position arrays.
        self._faces_local = {n: mi.UInt32(e.faces.astype(np.uint32).ravel())
                             for n, e in self._meshes.items()}

    def _scene_vertices(self) -> np.ndarray:
        """The BVH's vertex buffer, flat float32 (x y z per vertex): each mesh's stored
        positions, or for a mesh with ``cull_back_faces`` three per face, those of the
        faces turned away from the camera not a number."""
        parts = []
        for e in self._meshes.values():
            if not e.cull_back_faces:
                parts.append(e.vertices.astype(np.float32).ravel())
                continue
            # float32 and a hand-written cross product: 0.8 ms for 13896 faces
            # (np.cross in float64: 2.0 ms), paid at every rebuild.
            v = e.vertices.astype(np.float32)
            p = v[e.faces]  # (F, 3, 3): one gather, the buffer itself
            p0, p1, p2 = p[:, 0], p[:, 1], p[:, 2]
            e1, e2 = p1 - p0, p2 - p0
            n = np.empty_like(e1)
            n[:, 0] = e1[:, 1] * e2[:, 2] - e1[:, 2] * e2[:, 1]
            n[:, 1] = e1[:, 2] * e2[:, 0] - e1[:, 0] * e2[:, 2]
            n[:, 2] = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
            c = p0 + p1 + p2  # 3 x the centre: the direction from the camera (origin)
            nc = np.einsum("ij,ij->i", n, c)
            away = (nc > 0) & (nc * nc > BACK_FACE_COSINE ** 2 * np.einsum("ij,ij->i", n, n)
                               * np.einsum("ij,ij->i", c, c))
            p[away] = np.nan
            parts.append(p.ravel())
        return np.concatenate(parts) if parts else np.zeros(0, np.float32)

    # -- rendering --------------------------------------------------------------------
    def depth_ad(self, vertices: Mapping[str, Any] | None = None) -> ADDepth:
        """Differentiable depth for every ray (flat, row-major (H', W')).

        Args:
            vertices: optional per-mesh flat Dr.Jit ``Float`` arrays (3V, x y z per
                vertex) that replace the stored positions in the re-intersection; put
                the arrays you want gradients for here (``dr.enable_grad`` them first).
                Visibility (which triangle) always comes from the last BVH rebuild.
        Returns:
            :class:`ADDepth` of Dr.Jit arrays of length H' * W'.
        """
        mi, dr = self._mi, self._dr
        vertices = dict(vertices or {})
        for n, arr in vertices.items():
            if n not in self._meshes:
                raise KeyError(f"no mesh named {n!r} (have {self.names})")
            expect = 3 * len(self._meshes[n].vertices)
            if dr.width(arr) != expect:
                raise ValueError(f"mesh {n!r}: expected a flat array of {expect} floats "
                                 f"(x y z per vertex), got width {dr.width(arr)}")
        if self._topology_dirty:
            self.rebuild()
        n_rays = self.shape[0] * self.shape[1]
        if self._scene is None:
            zero = dr.zeros(mi.Float, n_rays)
            return ADDepth(zero, dr.full(mi.Bool, False, n_rays), dr.full(mi.Int32, -1, n_rays),
                           dr.full(mi.Int32, -1, n_rays), dr.zeros(mi.Vector3f, n_rays),
                           dr.zeros(mi.Vector3f, n_rays))
        pi = self._scene.ray_intersect_preliminary(self._ray, coherent=True)
        hit = pi.is_valid()
        prim = mi.Int32(pi.prim_index)
        p0 = dr.zeros(mi.Point3f, n_rays)
        p1 = dr.zeros(mi.Point3f, n_rays)
        p2 = dr.zeros(mi.Point3f, n_rays)
        mesh_id = dr.full(mi.Int32, -1, n_rays)
        local_tri = dr.full(mi.Int32, -1, n_rays)
        for k, name in enumerate(self._meshes):
            lo, hi = int(self._foff[k]), int(self._foff[k + 1])
            if hi == lo:
                continue
            # Offsets as opaque arrays: the kernel is the same for every scene layout.
            lo_d = dr.opaque(mi.Int32, lo)
            act = hit & (prim >= lo_d) & (prim < dr.opaque(mi.Int32, hi))
            tri = prim - lo_d
            faces = self._faces_local[name]
            pos = vertices.get(name, self._pos_dr[name])
            idx = [dr.gather(mi.UInt32, faces, mi.UInt32(tri) * 3 + c, act) for c in range(3)]
            p0 = dr.select(act, dr.gather(mi.Point3f, pos, idx[0], act), p0)
            p1 = dr.select(act, dr.gather(mi.Point3f, pos, idx[1], act), p1)
            p2 = dr.select(act, dr.gather(mi.Point3f, pos, idx[2], act), p2)
            mesh_id = dr.select(act, k, mesh_id)
            local_tri = dr.select(act, tri, local_tri)
        t, bary, normal = _moller_trumbore(mi, dr, self._dir, p0, p1, p2)
        # A degenerate re-intersection (det = 0) or a hit behind the camera is a miss.
        ok = hit & dr.isfinite(t) & (t > 0)
        depth = dr.select(ok, t, 0.0)
        bary = dr.select(ok, bary, 0.0)
        normal = dr.select(ok, normal, 0.0)
        mesh_id = dr.select(ok, mesh_id, -1)
        local_tri = dr.select(ok, local_tri, -1)
        return ADDepth(depth, ok, mesh_id, local_tri, bary, normal)

    def vertex_jacobian(self, name: str, window: bool | None = None) -> VertexJacobian:
        """Depth of the rays that hit mesh ``name`` and its derivatives (numpy, compact).

        The derivative of ray n's z-depth with respect to the three vertices of the
        triangle it hit, ``d z_n / d p_k`` (k = 0, 1, 2), comes from Dr.Jit reverse-mode
        AD through the Moeller-Trumbore re-intersection: the three vertices are
        gathered per ray and made AD leaves, so one backward pass over ``sum_n z_n``
        gives every ray's own 3 x 3 block (each ray's depth depends only on its own
        gathered vertices).  Analytically the block is ``b_k n / (n . d)`` (plane
        through the hit point, barycentrics held fixed); tests check both and finite
        differences.  Visibility (which triangle) is that of the last rebuild.

        Args:
            window: cast only the rays of the pixels inside the projected bounding box of
                the mesh (plus a pixel): the same hits, and at full resolution a hand
                covers a few percent of the image.  Other meshes in front of it are
                still found (the scene is the same).  None (default): only above 64k
                rays, where it pays for uploading the window's rays (measured: 57 ->
                33 ms per rebuild + cast at 640x480, 0.8 -> 3.2 ms at 160x120).
        Returns:
            :class:`VertexJacobian` with one row per ray that hit ``name``.
        """
        mi, dr = self._mi, self._dr
        if self._topology_dirty:
            self.rebuild()
        k = self.mesh_id(name)
        lo, hi = int(self._foff[k]), int(self._foff[k + 1])
        n_rays = self.shape[0] * self.shape[1]
        if self._scene is None or hi == lo:
            return VertexJacobian.empty()
        rays, dirs, index = self._ray, self._dir, None
        if window is None:
            window = self.shape[0] * self.shape[1] > 65536
        if window:
            win = self._window(self._meshes[name].vertices)
            if win is None:
                return VertexJacobian.empty()
            if win != (0, self.shape[0], 0, self.shape[1]):
                rays, dirs, index = self._window_rays(win)
        with dr.suspend_grad():
            pi = self._scene.ray_intersect_preliminary(rays, coherent=True)
            prim = mi.Int32(pi.prim_index)
            lo_d = dr.opaque(mi.Int32, lo)
            act = pi.is_valid() & (prim >= lo_d) & (prim < dr.opaque(mi.Int32, hi))
            ray = dr.compress(act)  # UInt32 indices of the rays that hit this mesh
        if dr.width(ray) == 0:
            return VertexJacobian.empty()
        tri = mi.UInt32(dr.gather(mi.Int32, prim, ray) - lo_d)
        faces = self._faces_local[name]
        pos = self._pos_dr[name]
        idx = [dr.gather(mi.UInt32, faces, tri * 3 + c) for c in range(3)]
        d = dr.gather(mi.Vector3f, dirs, ray)
        ps = [mi.Point3f(dr.detach(dr.gather(mi.Point3f, pos, i))) for i in idx]
        for p in ps:
            dr.enable_grad(p)
        t, bary, normal = _moller_trumbore(mi, dr, d, *ps)
        dr.backward(t)
        grads = [dr.grad(p) for p in ps]
        t, bary, normal = dr.detach(t), dr.detach(bary), dr.detach(normal)
        dr.eval(t, bary, normal, ray, tri, *idx, *grads)
        tn = t.numpy()
        ok = np.isfinite(tn) & (tn > 0)
        def v3(a):
            return _as_n3(np.asarray(a.numpy(), dtype=np.float64))[ok]
        g = np.stack([v3(x) for x in grads], axis=1)  # (n, 3 vertices, 3 coords)
        ray_np = np.asarray(ray.numpy(), dtype=np.int64)[ok]
        if index is not None:
            ray_np = index[ray_np]
        return VertexJacobian(
            ray=ray_np,
            depth=np.asarray(tn, dtype=np.float64)[ok],
            triangle=np.asarray(tri.numpy(), dtype=np.int64)[ok],
            vertex_ids=np.stack([np.asarray(i.numpy(), dtype=np.int64)[ok] for i in idx], axis=1),
            bary=v3(bary), normal=v3(normal), d_vertices=g, n_rays=n_rays)

    def _window(self, V: np.ndarray) -> tuple[int, int, int, int] | None:
        """Strided pixel window (i0, i1, j0, j1) holding the projection of V, or the
        whole image when V reaches behind the camera; None when it is off-image."""
        h, w = self.shape
        if len(V) == 0:
            return None
        if np.any(V[:, 2] <= 1e-6):
            return (0, h, 0, w)
        intr, k = self.intrinsics, self.stride
        u = intr.fx * V[:, 0] / V[:, 2] + intr.cx
        v = intr.fy * V[:, 1] / V[:, 2] + intr.cy
        j0 = max(int(np.floor(u.min() / k)) - 1, 0)
        j1 = min(int(np.ceil(u.max() / k)) + 2, w)
        i0 = max(int(np.floor(v.min() / k)) - 1, 0)
        i1 = min(int(np.ceil(v.max() / k)) + 2, h)
        if i1 <= i0 or j1 <= j0:
            return None
        return (i0, i1, j0, j1)

    def _window_rays(self, win: tuple[int, int, int, int]):
        if self._win_cache is not None and self._win_cache[0] == win:
            return self._win_cache[1]
        out = self._make_window_rays(win)
        self._win_cache = (win, out)
        return out

    def _make_window_rays(self, win: tuple[int, int, int, int]):
        mi = self._mi
        i0, i1, j0, j1 = win
        if self._dir_np is None:
            self._dir_np = ray_directions(self.intrinsics, self.stride)
        d = self._dir_np[i0:i1, j0:j1].reshape(-1, 3)
        ii, jj = np.mgrid[i0:i1, j0:j1]
        index = (ii * self.shape[1] + jj).ravel().astype(np.int64)
        dn = d / np.linalg.norm(d, axis=1, keepdims=True)
        f32 = lambda a: mi.Float(np.ascontiguousarray(a, dtype=np.float32))  # noqa: E731
        dirs = mi.Vector3f(f32(d[:, 0]), f32(d[:, 1]), f32(d[:, 2]))
        rays = mi.Ray3f(mi.Point3f(0.0, 0.0, 0.0), mi.Vector3f(f32(dn[:, 0]), f32(dn[:, 1]), f32(dn[:, 2])))
        return rays, dirs, index

    def render(self) -> DepthRender:
        """Render the stored meshes (no AD) into numpy arrays, see :class:`DepthRender`."""
        dr = self._dr
        with dr.suspend_grad():
            res = self.depth_ad()
            dr.eval(res.depth, res.hit, res.mesh_id, res.triangle, res.bary, res.normal)
        h, w = self.shape
        depth = res.depth.numpy().astype(np.float64).reshape(h, w)
        mask = res.hit.numpy().reshape(h, w).astype(bool)
        mesh_id = res.mesh_id.numpy().astype(np.int32).reshape(h, w)
        tri = res.triangle.numpy().astype(np.int64).reshape(h, w)
        bary = np.asarray(res.bary.numpy() if hasattr(res.bary, "numpy") else res.bary,
                          dtype=np.float64)
        normal = np.asarray(res.normal.numpy() if hasattr(res.normal, "numpy") else res.normal,
                            dtype=np.float64)
        bary = _to_hw3(bary, h, w)
        normal = _to_hw3(normal, h, w)
        return DepthRender(depth, mask, mesh_id, tri, bary, normal, self.names, self.stride)


def _as_n3(a: np.ndarray) -> np.ndarray:
    # Dr.Jit's Vector3f.numpy() is (3, N) in Dr.Jit 1.x.
    return np.ascontiguousarray(a.T if a.ndim == 2 and a.shape[0] == 3 else a.reshape(-1, 3))


def _to_hw3(a: np.ndarray, h: int, w: int) -> np.ndarray:
    # Dr.Jit's Vector3f.numpy() is (3, N) in Dr.Jit 1.x.
    if a.shape == (3, h * w):
        a = a.T
    return np.ascontiguousarray(a.reshape(h, w, 3))


def _moller_trumbore(mi: Any, dr: Any, d: Any, p0: Any, p1: Any, p2: Any) -> tuple[Any, Any, Any]:
    """Ray (origin 0, direction d with d.z = 1) against triangles (p0, p1, p2), in Dr.Jit.

    Returns t (= z-depth, since d.z = 1), barycentrics (1-u-v, u, v) and the unit
    normal facing the ray origin.  Written with plain arithmetic so that forward and
    reverse AD go through it.
    """
    e1 = p1 - p0
    e2 = p2 - p0
    pvec = dr.cross(d, e2)
    det = dr.dot(e1, pvec)
    inv = dr.rcp(det)
    tvec = -p0  # origin - p0, origin = 0
    u = dr.dot(tvec, pvec) * inv
    qvec = dr.cross(tvec, e1)
    v = dr.dot(d, qvec) * inv
    t = dr.dot(e2, qvec) * inv
    n = dr.normalize(dr.cross(e1, e2))
    n = dr.select(dr.dot(n, d) > 0, -n, n)
    bary = mi.Vector3f(1.0 - u - v, u, v)
    return t, bary, n


def _check_mesh(vertices: npt.ArrayLike, faces: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must be (V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must be (F, 3), got {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        if f.size and not np.all(np.equal(np.mod(f, 1), 0)):
            raise ValueError("faces must hold integer vertex indices")
    f = f.astype(np.int64)
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"face index out of range 0..{len(v) - 1}")
    if not np.all(np.isfinite(v)):
        raise ValueError("non-finite vertex positions")
    return v, f


def render_depth(
    intrinsics: Intrinsics,
    meshes: Mapping[str, tuple[npt.ArrayLike, npt.ArrayLike]],
    stride: int = 1,
) -> DepthRender:
    """One-shot render of named meshes ``{name: (V, F)}`` (builds a throw-away renderer)."""
    r = DepthRenderer(intrinsics, stride)
    for name, (v, f) in meshes.items():
        r.add_mesh(name, v, f)
    return r.render()
