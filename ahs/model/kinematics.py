"""Skeleton kinematics and linear blend skinning (supplement section 3), with Jacobians.

Notation follows the supplement.  A skeleton of ``B`` bones is a tree, bone 0 the root
(``wrist``), ``parents[b] < b``.  Each bone has a local frame: its head is the frame
origin, its local ``y`` axis points along the bone, ``x`` is the flexion axis and ``z``
the abduction axis (see :mod:`ahs.model.template`).

Parameters
----------
Pose ``theta`` (``n_pose(B) = 6 + 3 (B - 1)`` values)::

    theta = [r_g (3), t_g (3), phi_1 (3), ..., phi_{B-1} (3)]

``r_g`` is the exponential-map rotation and ``t_g`` the translation (metres) of the
global rigid transform; ``phi_b`` is the exponential-map rotation of bone ``b``
relative to its parent, in the parent-aligned rest frame of ``b``.  The root has no
rotation of its own: the global transform plays that role.

Shape ``kappa`` (``n_shape(B) = 2 + B`` values)::

    kappa = [s, beta_0, ..., beta_{B-1}, w]

``s`` is the global isotropic scale (about the rest-frame origin, the wrist) and
``beta_b`` the length scale of bone ``b``: it stretches the bone along its own axis,
which moves its tail and the heads of its children.  For chain bones, whose child's
head is the parent's tail, this is exactly the supplement's translation
``beta_b(kappa) * t_hat_b``; for the wrist, with five children spread across the palm,
only the proximal-distal component of each offset is scaled, so the palm lengthens
without widening.  ``w`` is the palm width: the palm bones (:attr:`Skeleton.palm`, the
wrist and the metacarpals) stretch across the hand (rest-frame ``x``) by ``w`` about
their heads, which spreads the knuckles and carries each digit sideways with its base
joint, as :func:`ahs.model.shape.apply_shape` widens a simulated hand (the supplement
has no such parameter: without it the joints cannot follow a wide palm, and the
global scale took the width on, lengthening every bone; see :mod:`ahs.fit.energy`).
The template has ``kappa = [1, 1, ..., 1]``.

Transforms
----------
Local transforms (supplement eq. 1-2)::

    T_b(theta, kappa) = [ R_hat_b exp(phi_b) | D(beta_pi(b)) t_hat_b ]
    C_0 = [F_0 | h_0],   C_b = C_pi(b) T_b
    G_b(theta, kappa) = [R_g | t_g] [s I | 0] C_b

with ``R_hat_b = F_pi^T F_b``, ``t_hat_b = F_pi^T (h_b - h_pi)`` and
``D(beta) = diag(1, beta, 1)``.  The palm width replaces ``D(beta_b)`` by the
bone's stretch ``S_b(beta_b, w) = D(beta_b) + (w - 1) X_b`` with
``X_b = F_b^T e_x e_x^T F_b`` for palm bones and 0 for digit bones (linear in both,
so every derivative is exact).  The global transform ``G_glob`` is the isotropic
scale followed by the rigid transform, as the supplement says.

Skinning: a rest-pose mesh ``V`` of the *user* (already at the user's bone lengths)
is posed by linear blend skinning about the user's joints::

    P(V; theta, kappa)_i = sum_b w_ib G_b(theta, kappa) G_b(0, kappa)^-1 v_i

and the template is brought to the user's bone lengths by :func:`retarget`, the same
blend with a per-bone stretch ``D(beta_b)`` about each bone's head.

All functions are pure; Jacobians are dense numpy arrays over the parameters (there
are only ``~84`` of them) and are checked against finite differences in
``tests/model/test_kinematics.py``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "Skeleton",
    "Posed",
    "n_pose",
    "n_shape",
    "identity_pose",
    "identity_shape",
    "skew",
    "exp_map",
    "exp_map_derivatives",
    "bone_transforms",
    "joint_positions",
    "bone_vectors",
    "pose_vertices",
    "skinning_transforms",
    "rest_chain",
    "retarget",
]


@dataclass(frozen=True)
class Skeleton:
    """The rest skeleton of a template.

    Attributes:
        parents: (B,) int, ``-1`` for the root, ``parents[b] < b``.
        heads: (B, 3) joint (bone head) positions in the rest frame, metres.
        lengths: (B,) bone lengths (head to tail), metres.
        frames: (B, 3, 3) rest orientation of each bone frame: columns are the local
            x (flexion), y (along the bone), z (abduction) axes in the rest frame.
        palm: (B,) bool, the bones that stretch across the hand with the palm width
            ``w`` (wrist and metacarpals), or None: ``w`` then moves nothing.
    """

    parents: np.ndarray
    heads: np.ndarray
    lengths: np.ndarray
    frames: np.ndarray
    palm: np.ndarray | None = None

    @property
    def n_bones(self) -> int:
        return len(self.parents)

    @staticmethod
    def from_template(template: Any) -> "Skeleton":
        """Build from anything with ``parents``, ``heads``, ``tails``, ``frames``.

        With ``bone_names``, the palm bones are those not named ``finger*`` (the
        template's wrist and metacarpals, see :mod:`ahs.model.template`).
        """
        heads = np.asarray(template.heads, dtype=np.float64)
        tails = np.asarray(template.tails, dtype=np.float64)
        names = getattr(template, "bone_names", None)
        return Skeleton(
            parents=np.asarray(template.parents, dtype=np.int64),
            heads=heads,
            lengths=np.linalg.norm(tails - heads, axis=1),
            frames=np.asarray(template.frames, dtype=np.float64),
            palm=None if names is None else np.array([not str(n).startswith("finger") for n in names]),
        )

    def width_axes(self) -> np.ndarray:
        """``X_b`` (B, 3, 3): the palm width's stretch of each bone in its own frame,
        ``F_b^T e_x e_x^T F_b`` for palm bones, 0 for the others (and all, without
        :attr:`palm`)."""
        X = np.einsum("bi,bj->bij", self.frames[:, 0, :], self.frames[:, 0, :])
        if self.palm is None:
            return np.zeros_like(X)
        return X * np.asarray(self.palm, dtype=np.float64)[:, None, None]

    def local_rest(self) -> tuple[np.ndarray, np.ndarray]:
        """Rest local rotations ``R_hat`` (B, 3, 3) and offsets ``t_hat`` (B, 3).

        For the root these are its rest frame and head in the rest frame.
        """
        F, h, par = self.frames, self.heads, self.parents
        R_hat = np.empty_like(F)
        t_hat = np.empty_like(h)
        R_hat[0], t_hat[0] = F[0], h[0]
        p = par[1:]
        R_hat[1:] = np.einsum("bji,bjk->bik", F[p], F[1:])
        t_hat[1:] = np.einsum("bji,bj->bi", F[p], h[1:] - h[p])
        return R_hat, t_hat


def n_pose(n_bones: int) -> int:
    """Number of pose parameters: global rotation and translation, 3 per non-root bone."""
    return 6 + 3 * (n_bones - 1)


def n_shape(n_bones: int) -> int:
    """Number of shape parameters: global scale, one length scale per bone, palm width."""
    return 2 + n_bones


def identity_pose(n_bones: int) -> np.ndarray:
    """The rest pose at the rest-frame origin, (n_pose,)."""
    return np.zeros(n_pose(n_bones))


def identity_shape(n_bones: int) -> np.ndarray:
    """The template's shape, (n_shape,) of ones."""
    return np.ones(n_shape(n_bones))


def skew(w: np.ndarray) -> np.ndarray:
    """Cross-product matrices, (..., 3) -> (..., 3, 3), ``skew(a) @ b == a x b``."""
    w = np.asarray(w, dtype=np.float64)
    O = np.zeros(w.shape[:-1] + (3, 3))
    O[..., 0, 1], O[..., 0, 2] = -w[..., 2], w[..., 1]
    O[..., 1, 0], O[..., 1, 2] = w[..., 2], -w[..., 0]
    O[..., 2, 0], O[..., 2, 1] = -w[..., 1], w[..., 0]
    return O


_SMALL = 1e-8


def exp_map(r: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: exponential-map vectors (..., 3) -> rotations (..., 3, 3)."""
    r = np.asarray(r, dtype=np.float64)
    th = np.linalg.norm(r, axis=-1)[..., None, None]
    K = skew(r)
    K2 = K @ K
    small = th < _SMALL
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th**2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(ths)) / ths**2)
    return np.eye(3) + a * K + b * K2


def exp_map_derivatives(r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotations and their derivatives with respect to the exponential-map coordinates.

    Uses the compact formula of Gallego & Yezzi, "A compact formula for the derivative
    of a 3-D rotation in exponential coordinates", JMIV 2015, eq. (9)::

        dR/dr_k = (r_k [r]x + [r x (I - R) e_k]x) R / |r|^2

    and its first-order expansion ``[e_k]x + (e_k r^T + r e_k^T)/2 - ... `` near 0.

    Args:
        r: (..., 3) exponential-map vectors (radians).

    Returns:
        R: (..., 3, 3); dR: (..., 3, 3, 3) with ``dR[..., k, :, :] = dR/dr_k``.
    """
    r = np.asarray(r, dtype=np.float64)
    R = exp_map(r)
    th2 = np.sum(r * r, axis=-1)
    E = np.eye(3)
    dR = np.empty(r.shape[:-1] + (3, 3, 3))
    big = th2 >= _SMALL**2 * 1e4
    # General case.
    th2s = np.where(big, th2, 1.0)[..., None, None]
    IR = np.eye(3) - R
    Kr = skew(r)
    for k in range(3):
        v = np.cross(r, IR[..., :, k])
        dR[..., k, :, :] = (r[..., k, None, None] * Kr + skew(v)) @ R / th2s
    if not np.all(big):
        # Second-order Taylor expansion of exp([r]x) differentiated: [e_k]x + ([e_k]x[r]x + [r]x[e_k]x)/2.
        small = ~big
        rs = r[small]
        Ks = skew(rs)
        for k in range(3):
            Ek = skew(E[k])
            dR[small, k] = Ek + 0.5 * (Ek @ Ks + Ks @ Ek)
    return R, dR


def _chain(
    skel: Skeleton, phi: np.ndarray, q: np.ndarray, with_jac: bool, phi_jac: bool = True
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Chained rest-frame transforms ``C_b`` (B, 4, 4) and their derivatives.

    ``q`` is ``kappa[1:]`` (B + 1,): the bone-length scales ``beta`` then the palm
    width ``w``.  Returns ``C``, ``dC_dphi`` (B, B-1, 3, 4, 4) and ``dC_dq``
    (B, B + 1, 4, 4) (``None`` when ``with_jac`` is false; ``dC_dphi`` also when
    ``phi_jac`` is: the rest chain needs only ``dC_dq``).  ``phi`` is (B-1, 3).
    ``C_b = C_p L_b`` with ``L_b = [R_hat_b exp(phi_b) | S_p(beta_p, w) t_hat_b]``;
    evaluated one tree level at a time (all bones of a level at once).
    """
    B = skel.n_bones
    beta, w = q[:B], q[B]
    R_hat, t_hat = skel.local_rest()
    X = skel.width_axes()
    par = skel.parents
    phi_jac = with_jac and phi_jac
    if phi_jac:
        Rphi, dRphi = exp_map_derivatives(phi)
    else:
        Rphi, dRphi = exp_map(phi), None
    L = np.zeros((B, 4, 4))
    L[:, 3, 3] = 1.0
    L[0, :3, :3], L[0, :3, 3] = R_hat[0], t_hat[0]
    L[1:, :3, :3] = R_hat[1:] @ Rphi
    across = np.einsum("bij,bj->bi", X[par[1:]], t_hat[1:])  # dS_p/dw t_hat_b
    off = t_hat[1:].copy()
    off[:, 1] *= beta[par[1:]]
    off += (w - 1.0) * across
    L[1:, :3, 3] = off
    C = np.zeros((B, 4, 4))
    C[0] = L[0]
    dCp = dCb = None
    if with_jac:
        dCb = np.zeros((B, B + 1, 4, 4))
    if phi_jac:
        dCp = np.zeros((B, B - 1, 3, 4, 4))
        dL = np.zeros((B - 1, 3, 4, 4))
        dL[:, :, :3, :3] = np.einsum("bij,bkjl->bkil", R_hat[1:], dRphi)
    for lv in _levels(par):
        p = par[lv]
        C[lv] = C[p] @ L[lv]
        if phi_jac:
            dCp[lv] = dCp[p] @ L[lv][:, None, None]
            dCp[lv, lv - 1] += C[p][:, None] @ dL[lv - 1]
        if with_jac:
            # d(C_p L) = dC_p L + C_p dL; dL is non-zero for phi_b, beta_p and w only.
            dCb[lv] = dCb[p] @ L[lv][:, None]
            dLb = np.zeros((len(lv), 4, 4))
            dLb[:, 1, 3] = t_hat[lv, 1]
            dCb[lv, p] += C[p] @ dLb
            dLw = np.zeros((len(lv), 4, 4))
            dLw[:, :3, 3] = across[lv - 1]
            dCb[lv, B] += C[p] @ dLw
    return C, dCp, dCb


def _levels(parents: np.ndarray) -> list[np.ndarray]:
    """Non-root bones grouped by depth in the tree, shallowest first."""
    key = parents.tobytes()
    hit = _LEVELS.get(key)
    if hit is None:
        depth = np.zeros(len(parents), dtype=np.int64)
        for b in range(1, len(parents)):
            depth[b] = depth[parents[b]] + 1
        hit = [np.flatnonzero(depth == d) for d in range(1, int(depth.max(initial=0)) + 1)]
        _LEVELS[key] = hit
    return hit


_LEVELS: dict[bytes, list[np.ndarray]] = {}


def _split(skel: Skeleton, theta: np.ndarray, kappa: np.ndarray):
    B = skel.n_bones
    theta = np.asarray(theta, dtype=np.float64)
    kappa = np.asarray(kappa, dtype=np.float64)
    if theta.shape != (n_pose(B),):
        raise ValueError(f"theta must have shape ({n_pose(B)},), got {theta.shape}")
    if kappa.shape != (n_shape(B),):
        raise ValueError(f"kappa must have shape ({n_shape(B)},), got {kappa.shape}")
    # kappa[1:] is q = [beta (B), w]: the chain takes both.
    return theta[:3], theta[3:6], theta[6:].reshape(B - 1, 3), kappa[0], kappa[1:]


def bone_transforms(skel: Skeleton, theta: np.ndarray, kappa: np.ndarray) -> np.ndarray:
    """World transforms ``G_b(theta, kappa)`` (B, 4, 4) of every bone (supplement eq. 1-2).

    The linear part is ``s R``: the global scale is part of ``G_glob``.
    """
    rg, tg, phi, s, beta = _split(skel, theta, kappa)
    C, _, _ = _chain(skel, phi, beta, with_jac=False)
    Q = np.eye(4)
    Q[:3, :3] = s * exp_map(rg)
    Q[:3, 3] = tg
    return Q @ C


@dataclass(frozen=True)
class Posed:
    """Posed points and their Jacobians.

    Attributes:
        points: (N, 3) positions, metres.
        d_theta: (N, 3, n_pose) derivatives with respect to the pose, or None.
        d_kappa: (N, 3, n_shape) derivatives with respect to the shape, or None.
        d_vertices: (N, 3, 3) derivative of point i with respect to rest vertex i
            (the Jacobian with respect to the rest mesh is block diagonal), or None.
    """

    points: np.ndarray
    d_theta: np.ndarray | None = None
    d_kappa: np.ndarray | None = None
    d_vertices: np.ndarray | None = None


def rest_chain(skel: Skeleton, kappa: np.ndarray, jacobian: bool = True):
    """The rest-pose chain ``C_b(0, kappa)`` and its bone-length derivatives, for reuse
    across the frames of one shape (:func:`skinning_transforms` ``rest=``)."""
    _, _, phi, _, beta = _split(skel, identity_pose(skel.n_bones), kappa)
    C0, _, dC0b = _chain(skel, np.zeros_like(phi), beta, jacobian, phi_jac=False)
    return C0, dC0b


_REST_CACHE: list = [None]  # (skeleton, beta, with_jac, (C0, dC0b)) of the last call


def _rest_chain_cached(skel: Skeleton, beta: np.ndarray, with_jac: bool):
    """``C_b(0, beta)`` and its bone-length derivatives, kept for the last (skeleton,
    beta): the fitters pose every frame of a sequence at one shape, and this chain
    (with derivatives) was 2 of the 9 ms of posing a frame with derivatives."""
    c = _REST_CACHE[0]
    if c is not None and c[0] is skel and (c[2] or not with_jac) and np.array_equal(c[1], beta):
        return c[3][0], (c[3][1] if with_jac else None)
    C0, _, dC0b = _chain(skel, np.zeros((skel.n_bones - 1, 3)), beta, with_jac, phi_jac=False)
    for a in (C0, dC0b):
        if a is not None:
            a.setflags(write=False)
    _REST_CACHE[0] = (skel, np.array(beta, dtype=np.float64), with_jac, (C0, dC0b))
    return C0, dC0b


def _skinning(skel: Skeleton, theta, kappa, with_jac: bool, rest=None):
    """Skinning transforms ``M_b = G_b(theta,kappa) G_b(0,kappa)^-1`` (B, 3, 4) + Jacobians.

    ``dM_theta`` is (B, n_pose, 3, 4), ``dM_kappa`` (B, n_shape, 3, 4).  ``rest`` is
    :func:`rest_chain` of the same kappa (computed here when None).
    """
    B = skel.n_bones
    rg, tg, phi, s, beta = _split(skel, theta, kappa)
    C, dCp, dCb = _chain(skel, phi, beta, with_jac)
    if rest is None or (with_jac and rest[1] is None):
        C0, dC0b = _rest_chain_cached(skel, beta, with_jac)
    else:
        C0, dC0b = rest
    C0inv = np.linalg.inv(C0)
    K = C @ C0inv  # rigid: [R_rel | t_rel], rest-frame motion of each bone
    if with_jac:
        Rg, dRg = exp_map_derivatives(rg)
    else:
        Rg, dRg = exp_map(rg), None
    # M = [Rg | tg] [R_rel | s t_rel]
    Rrel, trel = K[:, :3, :3], K[:, :3, 3]
    M = np.empty((B, 3, 4))
    M[:, :, :3] = Rg @ Rrel
    M[:, :, 3] = np.einsum("ij,bj->bi", Rg, s * trel) + tg
    if not with_jac:
        return M, None, None
    P, S = n_pose(B), n_shape(B)
    dMt = np.zeros((B, P, 3, 4))
    dMk = np.zeros((B, S, 3, 4))
    # Global rotation and translation.
    dMt[:, 0:3, :, :3] = np.einsum("kij,bjl->bkil", dRg, Rrel)
    dMt[:, 0:3, :, 3] = np.einsum("kij,bj->bki", dRg, s * trel)
    for k in range(3):
        dMt[:, 3 + k, k, 3] = 1.0
    # Local rotations: dK = dC C0^-1.
    # (matmul, not einsum: these 5-D contractions dominate a frame's skinning cost)
    dK = (dCp.reshape(B, -1, 4, 4) @ C0inv[:, None]).reshape(B, 3 * (B - 1), 4, 4)
    dMt[:, 6:, :, :] = Rg @ dK[:, :, :3, :]
    dMt[:, 6:, :, 3] *= s
    # Bone-length scales: dK = dC C0^-1 - K dC0 C0^-1.
    dKb = dCb @ C0inv[:, None] - K[:, None] @ dC0b @ C0inv[:, None]
    dMk[:, 1:, :, :] = Rg @ dKb[:, :, :3, :]
    dMk[:, 1:, :, 3] *= s
    dMk[:, 0, :, 3] = np.einsum("ij,bj->bi", Rg, trel)
    return M, dMt, dMk


def skinning_transforms(skel: Skeleton, theta: np.ndarray, kappa: np.ndarray, jacobian: bool = False,
                        rest=None):
    """Per-bone skinning transforms ``M_b = G_b(theta, kappa) G_b(0, kappa)^-1`` (B, 3, 4).

    LBS is ``P_i = sum_b w_ib M_b [v_i; 1]`` (:func:`pose_vertices`).  With ``jacobian``
    also ``dM/dtheta`` (B, n_pose, 3, 4) and ``dM/dkappa`` (B, n_shape, 3, 4), else None:
    a fitter that chains many points through LBS contracts these small arrays instead
    of forming per-point Jacobians.  ``rest``: :func:`rest_chain` of ``kappa``, to
    share between frames.
    """
    return _skinning(skel, theta, kappa, jacobian, rest)


def pose_vertices(
    skel: Skeleton,
    weights: np.ndarray,
    vertices: np.ndarray,
    theta: np.ndarray,
    kappa: np.ndarray,
    jacobian: bool = False,
) -> Posed:
    """Linear blend skinning ``P(V; theta, kappa)`` of a rest mesh of the user.

    ``P_i = sum_b w_ib G_b(theta, kappa) G_b(0, kappa)^-1 v_i``: the rest mesh is
    rotated about the user's joints (at bone lengths ``kappa``), then placed by the
    global transform.  Scale enters only through the joint positions, because the
    rest mesh ``V`` is already at the user's scale (see :func:`retarget`).

    Args:
        skel: the rest skeleton.
        weights: (N, B) skinning weights, rows summing to one.
        vertices: (N, 3) rest-pose vertices of the user, metres.
        theta: (n_pose,) pose; kappa: (n_shape,) shape.
        jacobian: also return the derivatives.

    Returns:
        :class:`Posed` with points (N, 3) and, if asked, d_theta (N, 3, n_pose),
        d_kappa (N, 3, n_shape) and d_vertices (N, 3, 3).
    """
    W = np.asarray(weights, dtype=np.float64)
    V = np.asarray(vertices, dtype=np.float64)
    M, dMt, dMk = _skinning(skel, theta, kappa, jacobian)
    B = len(M)
    A = (W @ M.reshape(B, 12)).reshape(-1, 3, 4)  # per-vertex blended 3x4 transform
    pts = np.einsum("nij,nj->ni", A[:, :, :3], V) + A[:, :, 3]
    if not jacobian:
        return Posed(pts)
    return Posed(pts, _blend_apply(W, dMt, V), _blend_apply(W, dMk, V), A[:, :, :3].copy())


def _blend_apply(W: np.ndarray, dM: np.ndarray, V: np.ndarray) -> np.ndarray:
    """``sum_b W_nb dM_bp [v_n; 1]`` as (N, 3, p) for dM (B, p, 3, 4): the blend as one
    BLAS product, then the homogeneous vertex (measured: 3-4x faster than one
    optimised einsum, which dominated a frame's posing with derivatives)."""
    B, p = dM.shape[:2]
    T = (W @ dM.reshape(B, p * 12)).reshape(-1, p, 3, 4)
    out = T[..., 3].copy()
    for j in range(3):
        out += T[..., j] * V[:, None, None, j]
    return out.transpose(0, 2, 1)


def retarget(
    skel: Skeleton,
    weights: np.ndarray,
    vertices: np.ndarray,
    kappa: np.ndarray,
    jacobian: bool = False,
) -> Posed:
    """Bring a rest mesh at template bone lengths to the bone lengths ``kappa``.

    Each bone's vertices are stretched by ``S_b(beta_b, w)`` about its head (along the
    bone by ``beta_b``; palm bones also across the hand by ``w``), carried along by the
    parents' stretches, blended with the skinning weights, and the whole hand is
    scaled by ``s`` about the wrist::

        v'_i = sum_b w_ib  S C_b(0, q) S_b(beta_b, w) C_b(0, 1)^-1  v_i

    With ``kappa = 1`` this is the identity.  The result is the user's rest mesh to
    pose with :func:`pose_vertices` at the same ``kappa``.

    Returns:
        :class:`Posed` with points (N, 3), d_kappa (N, 3, n_shape) and d_vertices
        (N, 3, 3) if ``jacobian``; d_theta is None.
    """
    B = skel.n_bones
    kappa = np.asarray(kappa, dtype=np.float64)
    _, _, phi0, s, q = _split(skel, identity_pose(B), kappa)
    C, _, dCb = _chain(skel, phi0, q, jacobian, phi_jac=False)
    C1, _, _ = _chain(skel, phi0, np.ones(B + 1), False)
    C1inv = np.linalg.inv(C1)
    Xw = skel.width_axes()
    D = np.tile(np.eye(4), (B, 1, 1))
    D[:, 1, 1] = q[:B]
    D[:, :3, :3] += (q[B] - 1.0) * Xw
    X = C @ D @ C1inv  # (B, 4, 4) affine, before the global scale
    W = np.asarray(weights, dtype=np.float64)
    V = np.asarray(vertices, dtype=np.float64)
    Vh = np.concatenate([V, np.ones((len(V), 1))], axis=1)
    A = np.einsum("nb,bij->nij", W, X[:, :3, :])
    base = np.einsum("nij,nj->ni", A, Vh)
    pts = s * base
    if not jacobian:
        return Posed(pts)
    dD = np.zeros((B, B + 1, 4, 4))
    dD[np.arange(B), np.arange(B), 1, 1] = 1.0
    dD[:, B, :3, :3] = Xw
    dX = np.einsum("bpij,bjk,bkl->bpil", dCb, D, C1inv) + np.einsum(
        "bij,bpjk,bkl->bpil", C, dD, C1inv
    )
    d_kappa = np.empty((len(V), 3, n_shape(B)))
    d_kappa[:, :, 0] = base
    # Blend the affine derivatives first (one GEMM, (N, B) @ (B, (B+1)*12)), then apply
    # them to the vertices: einsum's own order for the three-operand product took 78 ms.
    Z = (W @ dX[:, :, :3, :].reshape(B, -1)).reshape(len(V), B + 1, 3, 4)
    d_kappa[:, :, 1:] = s * np.einsum("npij,nj->nip", Z, Vh)
    return Posed(pts, None, d_kappa, s * A[:, :, :3])


def bone_vectors(skel: Skeleton, kappa: np.ndarray) -> np.ndarray:
    """Each bone's rest vector from head to tail in its own frame, before the global
    scale: ``S_b(beta_b, w) (0, l_b, 0)`` (metres).

    ``kappa`` (..., n_shape) may carry leading axes; returns (..., B, 3).  The bone
    lengths of the user are ``s |bone_vectors|`` (the chain's rotations keep norms).
    """
    kappa = np.asarray(kappa, dtype=np.float64)
    B = skel.n_bones
    v = (kappa[..., B + 1, None, None] - 1.0) * (skel.width_axes()[:, :, 1] * skel.lengths[:, None])
    v[..., 1] += kappa[..., 1:B + 1] * skel.lengths
    return v


def joint_positions(
    skel: Skeleton, theta: np.ndarray, kappa: np.ndarray, jacobian: bool = False
) -> tuple[Posed, Posed]:
    """Posed heads and tails of every bone.

    Heads are the origins of ``G_b``; tails are ``G_b`` applied to the stretched bone
    vector ``S_b(beta_b, w) (0, l_b, 0)``.  Rest joints of the user are ``theta = 0``.

    Returns:
        (heads, tails): two :class:`Posed` with points (B, 3) and, if asked,
        d_theta (B, 3, n_pose) and d_kappa (B, 3, n_shape).
    """
    B = skel.n_bones
    rg, tg, phi, s, q = _split(skel, theta, kappa)
    C, dCp, dCb = _chain(skel, phi, q, jacobian)
    if jacobian:
        Rg, dRg = exp_map_derivatives(rg)
    else:
        Rg, dRg = exp_map(rg), None
    across = skel.width_axes()[:, :, 1] * skel.lengths[:, None]  # dS_b/dw (0, l_b, 0)
    tail_local = np.ones((B, 4))
    tail_local[:, :3] = bone_vectors(skel, kappa)
    head_rest = C[:, :3, 3]
    tail_rest = np.einsum("bij,bj->bi", C[:, :3, :], tail_local)
    heads = s * head_rest @ Rg.T + tg
    tails = s * tail_rest @ Rg.T + tg
    if not jacobian:
        return Posed(heads), Posed(tails)
    P, S = n_pose(B), n_shape(B)
    out = []
    for rest, dloc_p, dloc_b in (
        (head_rest, dCp[:, :, :, :3, 3], dCb[:, :, :3, 3]),
        (
            tail_rest,
            np.einsum("bpkij,bj->bpki", dCp[:, :, :, :3, :], tail_local),
            np.einsum("bpij,bj->bpi", dCb[:, :, :3, :], tail_local),
        ),
    ):
        dt = np.zeros((B, 3, P))
        dt[:, :, 0:3] = s * np.einsum("kij,bj->bik", dRg, rest)
        dt[:, :, 3:6] = np.eye(3)
        dt[:, :, 6:] = s * np.einsum("ij,bpkj->bipk", Rg, dloc_p).reshape(B, 3, -1)
        dk = np.zeros((B, 3, S))
        dk[:, :, 0] = rest @ Rg.T
        dk[:, :, 1:] = s * np.einsum("ij,bpj->bip", Rg, dloc_b)
        out.append((dt, dk))
    # The tail also moves with its own beta through the bone vector.
    dtail_own = s * np.einsum("ij,bj->bi", Rg, C[:, :3, 1] * skel.lengths[:, None])
    out[1][1][np.arange(B), :, 1 + np.arange(B)] += dtail_own
    out[1][1][:, :, 1 + B] += s * np.einsum("ij,bj->bi", Rg, np.einsum("bij,bj->bi", C[:, :3, :3], across))
    return (
        Posed(heads, out[0][0], out[0][1]),
        Posed(tails, out[1][0], out[1][1]),
    )
