"""A skinned, animated triangle mesh as binary glTF 2.0 (``.glb``), and back.

What is written (Khronos glTF 2.0, section "Skins"), all in metres:

- one mesh node with POSITION, NORMAL, JOINTS_0 (unsigned short, 4 per vertex) and
  WEIGHTS_0 (float, 4 per vertex, rows summing to one) and uint32 indices; the
  vertices are in the bind (rest) pose;
- a joint node per bone, children of their parent bones, whose rest local transforms
  (translation and rotation) put each joint at its bind-pose world transform; the skin's
  ``inverseBindMatrices`` are the inverses of those world transforms;
- optionally one animation: a keyframe per time, per joint a translation and a
  rotation channel (LINEAR), so that the world transform ``J_b(t)`` of joint ``b``
  times its inverse bind matrix is the skinning transform of the bone at that time.

Plain linear blend skinning of the stored mesh with the stored weights and the
animated joints (:func:`read_rig` and :func:`pose_rig`) is then what a glTF viewer
shows.  pygltflib (a well-kept pure-Python glTF library) builds the document; the
binary buffer is packed here with NumPy.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from ahs.errors import InputError

__all__ = ["Rig", "write_rig", "read_rig", "pose_rig", "top_weights"]


@dataclass(frozen=True)
class Rig:
    """A skinned mesh with a skeleton and an optional animation.

    Attributes:
        vertices: (V, 3) bind-pose vertices, metres.
        faces: (F, 3) triangles.
        joints: (V, 4) bone indices per vertex; weights: (V, 4) their weights (sum 1).
        parents: (B,) parent bone per bone, -1 for a root (parents before children).
        bind: (B, 4, 4) rigid world transforms of the joints in the bind pose.
        names: (B,) joint names.
        times: (K,) keyframe times, seconds (empty: no animation).
        world: (K, B, 4, 4) rigid world transforms of the joints at each keyframe.
        keyframe_names: (K,) a name per keyframe (stored in the animation's extras).
    """

    vertices: np.ndarray
    faces: np.ndarray
    joints: np.ndarray
    weights: np.ndarray
    parents: np.ndarray
    bind: np.ndarray
    names: tuple[str, ...]
    times: np.ndarray
    world: np.ndarray
    keyframe_names: tuple[str, ...] = ()


def top_weights(weights: npt.ArrayLike, k: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` largest skinning weights per vertex, renormalised to sum to one.

    Args:
        weights: (V, B) non-negative weights, rows summing to one.
    Returns:
        (joints (V, k) int, weights (V, k) float64), largest first.
    """
    W = np.asarray(weights, dtype=np.float64)
    k = min(k, W.shape[1])
    idx = np.argsort(-W, axis=1, kind="stable")[:, :k]
    w = np.take_along_axis(W, idx, axis=1).clip(min=0.0)
    s = w.sum(axis=1, keepdims=True)
    if np.any(s <= 0):
        raise ValueError("a vertex has no positive skinning weight")
    # glTF: a joint slot with zero weight names joint 0 (the validator warns otherwise).
    idx = np.where(w > 0, idx, 0)
    return idx, w / s


def _normals(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    n = np.zeros_like(V)
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    for c in range(3):
        np.add.at(n, F[:, c], fn)
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.where(ln > 0, ln, 1.0)


def _local(world: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """(..., B, 4, 4) local transforms (parent^-1 world) from world transforms."""
    loc = world.copy()
    for b, p in enumerate(parents):
        if p >= 0:
            loc[..., b, :, :] = np.linalg.inv(world[..., p, :, :]) @ world[..., b, :, :]
    return loc


def _quat(R: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions (x, y, z, w: glTF's order) of rotation matrices."""
    from scipy.spatial.transform import Rotation

    shape = R.shape[:-2]
    q = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()
    return q.reshape(shape + (4,))


def write_rig(path: str | Path, rig: Rig, name: str = "hand", generator: str = "ahs") -> Path:
    """Write ``rig`` as a binary glTF 2.0 file (module docstring)."""
    import pygltflib as G

    V = np.ascontiguousarray(rig.vertices, dtype=np.float32)
    F = np.ascontiguousarray(rig.faces, dtype=np.uint32)
    N = _normals(np.asarray(rig.vertices, np.float64), np.asarray(rig.faces)).astype(np.float32)
    J = np.ascontiguousarray(rig.joints, dtype=np.uint16)
    W = np.ascontiguousarray(rig.weights, dtype=np.float32)
    B = len(rig.parents)
    ibm = np.linalg.inv(np.asarray(rig.bind, np.float64))
    # glTF matrices are column-major.
    ibm_cm = np.ascontiguousarray(ibm.transpose(0, 2, 1), dtype=np.float32)
    rest_local = _local(np.asarray(rig.bind, np.float64), rig.parents)

    blob = bytearray()
    views: list = []
    accessors: list = []

    def add(arr: np.ndarray, ctype: int, atype: str, target: int | None = None, minmax: bool = False) -> int:
        while len(blob) % 4:
            blob.append(0)
        data = np.ascontiguousarray(arr).tobytes()
        views.append(G.BufferView(buffer=0, byteOffset=len(blob), byteLength=len(data), target=target))
        blob.extend(data)
        count = arr.shape[0]
        acc = G.Accessor(bufferView=len(views) - 1, componentType=ctype, count=count, type=atype)
        if minmax:
            flat = arr.reshape(count, -1)
            acc.min = [float(x) for x in flat.min(axis=0)]
            acc.max = [float(x) for x in flat.max(axis=0)]
        accessors.append(acc)
        return len(accessors) - 1

    a_pos = add(V, G.FLOAT, G.VEC3, G.ARRAY_BUFFER, minmax=True)
    a_nrm = add(N, G.FLOAT, G.VEC3, G.ARRAY_BUFFER)
    a_jnt = add(J, G.UNSIGNED_SHORT, G.VEC4, G.ARRAY_BUFFER)
    a_wgt = add(W, G.FLOAT, G.VEC4, G.ARRAY_BUFFER)
    a_idx = add(F.reshape(-1), G.UNSIGNED_INT, G.SCALAR, G.ELEMENT_ARRAY_BUFFER, minmax=True)
    a_ibm = add(ibm_cm, G.FLOAT, G.MAT4)

    nodes = [G.Node(name=name, mesh=0, skin=0)]
    for b in range(B):
        q = _quat(rest_local[b, :3, :3])
        nodes.append(G.Node(name=rig.names[b], translation=[float(x) for x in rest_local[b, :3, 3]],
                            rotation=[float(x) for x in q]))
    for b, p in enumerate(rig.parents):
        if p >= 0:
            nodes[1 + p].children.append(1 + b)
    roots = [1 + b for b, p in enumerate(rig.parents) if p < 0]

    animations = []
    times = np.asarray(rig.times, np.float64)
    if len(times):
        world = np.asarray(rig.world, np.float64)
        loc = _local(world, rig.parents)  # (K, B, 4, 4)
        a_t = add(times.astype(np.float32), G.FLOAT, G.SCALAR, minmax=True)
        samplers, channels = [], []
        for b in range(B):
            a_tr = add(np.ascontiguousarray(loc[:, b, :3, 3], dtype=np.float32), G.FLOAT, G.VEC3)
            q = _quat(loc[:, b, :3, :3])
            # Shortest arcs between keyframes (q and -q are the same rotation).
            for k in range(1, len(q)):
                if np.dot(q[k], q[k - 1]) < 0:
                    q[k] = -q[k]
            a_rot = add(np.ascontiguousarray(q, dtype=np.float32), G.FLOAT, G.VEC4)
            for path_, acc in (("translation", a_tr), ("rotation", a_rot)):
                samplers.append(G.AnimationSampler(input=a_t, output=acc, interpolation="LINEAR"))
                channels.append(G.AnimationChannel(sampler=len(samplers) - 1,
                                                   target=G.AnimationChannelTarget(node=1 + b, path=path_)))
        animations.append(G.Animation(name="fit", samplers=samplers, channels=channels,
                                      extras={"keyframes": list(rig.keyframe_names)}))

    prim = G.Primitive(attributes=G.Attributes(POSITION=a_pos, NORMAL=a_nrm, JOINTS_0=a_jnt, WEIGHTS_0=a_wgt),
                       indices=a_idx, mode=G.TRIANGLES)
    doc = G.GLTF2(
        asset=G.Asset(version="2.0", generator=generator),
        scene=0,
        scenes=[G.Scene(nodes=[0] + roots)],
        nodes=nodes,
        meshes=[G.Mesh(name=name, primitives=[prim])],
        skins=[G.Skin(name=name, inverseBindMatrices=a_ibm, joints=list(range(1, B + 1)), skeleton=roots[0])],
        animations=animations,
        accessors=accessors,
        bufferViews=views,
        buffers=[G.Buffer(byteLength=len(blob))],
    )
    doc.set_binary_blob(bytes(blob))
    path = Path(path)
    doc.save_binary(str(path))
    return path


def _trs(node) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    if node.matrix is not None:
        return np.asarray(node.matrix, np.float64).reshape(4, 4).T
    if node.rotation is not None:
        T[:3, :3] = Rotation.from_quat(node.rotation).as_matrix()
    if node.scale is not None:
        T[:3, :3] = T[:3, :3] * np.asarray(node.scale)[None, :]
    if node.translation is not None:
        T[:3, 3] = node.translation
    return T


def read_rig(path: str | Path) -> Rig:
    """Read a ``.glb`` written by :func:`write_rig` (one skinned mesh, at most one
    animation with a keyframe per time), for tests and for users who want the arrays.

    Raises:
        InputError: not a readable glb of that shape.
    """
    import pygltflib as G
    from scipy.spatial.transform import Rotation

    path = Path(path)
    try:
        doc = G.GLTF2().load_binary(str(path))
        blob = doc.binary_blob()
    except Exception as exc:  # pygltflib raises many types on a broken file
        raise InputError(f"not a readable binary glTF file ({type(exc).__name__}: {exc})", path) from exc
    if not doc.meshes or not doc.skins or blob is None:
        raise InputError("no skinned mesh in this glTF file", path)
    dtypes = {G.FLOAT: np.float32, G.UNSIGNED_SHORT: np.uint16, G.UNSIGNED_INT: np.uint32, G.UNSIGNED_BYTE: np.uint8}
    widths = {G.SCALAR: 1, G.VEC2: 2, G.VEC3: 3, G.VEC4: 4, G.MAT4: 16}

    def get(i: int) -> np.ndarray:
        acc = doc.accessors[i]
        view = doc.bufferViews[acc.bufferView]
        dt = np.dtype(dtypes[acc.componentType])
        n = widths[acc.type]
        start = (view.byteOffset or 0) + (acc.byteOffset or 0)
        a = np.frombuffer(blob, dtype=dt, count=acc.count * n, offset=start)
        return a.reshape(acc.count, n) if n > 1 else a

    prim = doc.meshes[0].primitives[0]
    skin = doc.skins[0]
    joint_nodes = list(skin.joints)
    B = len(joint_nodes)
    pos = {n: b for b, n in enumerate(joint_nodes)}
    parents = np.full(B, -1)
    for b, n in enumerate(joint_nodes):
        for c in doc.nodes[n].children:
            parents[pos[c]] = b
    ibm = get(skin.inverseBindMatrices).reshape(B, 4, 4).transpose(0, 2, 1).astype(np.float64)
    bind = np.linalg.inv(ibm)
    order = _topological(parents)

    def world_of(local: np.ndarray) -> np.ndarray:
        w = local.copy()
        for b in order:
            if parents[b] >= 0:
                w[b] = w[parents[b]] @ local[b]
        return w

    times = np.zeros(0)
    world = np.zeros((0, B, 4, 4))
    names: tuple[str, ...] = ()
    if doc.animations:
        anim = doc.animations[0]
        rest_local = np.stack([_trs(doc.nodes[n]) for n in joint_nodes])
        times = get(anim.samplers[anim.channels[0].sampler].input).astype(np.float64)
        local = np.repeat(rest_local[None], len(times), axis=0)
        for ch in anim.channels:
            b = pos[ch.target.node]
            out = get(anim.samplers[ch.sampler].output).astype(np.float64)
            if ch.target.path == "translation":
                local[:, b, :3, 3] = out
            elif ch.target.path == "rotation":
                local[:, b, :3, :3] = Rotation.from_quat(out).as_matrix()
        world = np.stack([world_of(local[k]) for k in range(len(times))])
        names = tuple((anim.extras or {}).get("keyframes", ()))
    F = get(prim.indices).reshape(-1, 3).astype(np.int64)
    return Rig(vertices=get(prim.attributes.POSITION).astype(np.float64), faces=F,
               joints=get(prim.attributes.JOINTS_0).astype(np.int64),
               weights=get(prim.attributes.WEIGHTS_0).astype(np.float64), parents=parents, bind=bind,
               names=tuple(doc.nodes[n].name for n in joint_nodes), times=times, world=world,
               keyframe_names=names)


def _topological(parents: np.ndarray) -> list[int]:
    order: list[int] = []
    seen: set[int] = set()

    def visit(b: int) -> None:
        if b in seen:
            return
        if parents[b] >= 0:
            visit(int(parents[b]))
        seen.add(b)
        order.append(b)

    for b in range(len(parents)):
        visit(b)
    return order


def pose_rig(rig: Rig, k: int) -> np.ndarray:
    """The mesh at keyframe ``k`` by plain linear blend skinning: ``sum_j w_j
    J_j(t_k) IBM_j v`` (what a glTF viewer shows).  Returns (V, 3) metres."""
    M = rig.world[k] @ np.linalg.inv(rig.bind)  # (B, 4, 4) skinning transforms
    A = np.einsum("vj,vjab->vab", rig.weights, M[rig.joints])
    return np.einsum("vab,vb->va", A[:, :3, :3], rig.vertices) + A[:, :3, 3]
