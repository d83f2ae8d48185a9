"""A low-dimensional hand-shape parameterisation and the map to a control mesh.

The parameters (:class:`ShapeParams`) say what a person would measure on a hand:

- ``scale`` ``s``: global isotropic scale (hand size);
- ``bone`` ``beta`` (B,): length scale of every bone (finger proportions);
- ``palm_width`` ``w``: scale of the palm across the hand (rest-frame ``x``), which
  moves the fingers apart without thickening them;
- ``thickness`` ``t`` (5,): radial scale of each digit about its bones' axes
  (thumb first).

All are 1 for the template.  The map to the user's rest control mesh applies, in the
template's rest frame,

1. finger thickness: ``v += sum_{b in digit f} w_ib (t_f - 1) (I - y_b y_b^T)(v - h_b)``
   (radial offset from the axis of bone ``b``, blended by the skinning weights);
2. palm width: ``v_x += (w - 1) sum_b w_ib a_b(v)`` with ``a_b(v) = v_x`` for the wrist
   and metacarpals (the palm stretches across) and ``a_b = x`` of the digit's base
   joint for phalanges (each digit moves sideways rigidly).  The joints move the same
   way, and the bone frames are re-orthogonalised to the moved joints;
3. bone lengths and global scale: :func:`ahs.model.kinematics.retarget` with
   ``kappa = [s, beta]``.

Every step is linear in the control vertices, so the fitters' sparse Jacobians with
respect to the control mesh still apply.  The same function is used by the
simulator (true subjects), the sampler (posterior over these parameters) and the
fitters' low-dimensional initialisation.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ahs.model import kinematics as kin

__all__ = ["ShapeParams", "ShapedHand", "apply_shape", "digit_of_bone", "N_DIGITS"]

N_DIGITS = 5


def digit_of_bone(bone_names: tuple[str, ...] | list[str]) -> np.ndarray:
    """Digit index (0 = thumb .. 4 = little) of each bone, ``-1`` for wrist and metacarpals."""
    out = np.full(len(bone_names), -1, dtype=np.int64)
    for b, name in enumerate(bone_names):
        if name.startswith("finger"):
            out[b] = int(name[len("finger")]) - 1
    return out


@dataclass(frozen=True)
class ShapeParams:
    """Low-dimensional hand shape (all ones for the template).

    Attributes:
        scale: global isotropic scale.
        bone: (B,) bone length scales.
        palm_width: scale of the palm across the hand.
        thickness: (5,) radial scale of each digit, thumb first.
    """

    scale: float = 1.0
    bone: np.ndarray = field(default_factory=lambda: np.ones(20))
    palm_width: float = 1.0
    thickness: np.ndarray = field(default_factory=lambda: np.ones(N_DIGITS))

    @property
    def kappa(self) -> np.ndarray:
        """The kinematic shape vector ``[s, beta_0..beta_{B-1}, 1]`` for posing
        :attr:`ShapedHand.skeleton`, which already has the palm width (its ``w`` is 1)."""
        return np.concatenate([[self.scale], np.asarray(self.bone, dtype=np.float64), [1.0]])

    def to_vector(self) -> np.ndarray:
        """``[scale, bone (B), palm_width, thickness (5)]``."""
        return np.concatenate(
            [[self.scale], self.bone, [self.palm_width], self.thickness]
        ).astype(np.float64)

    @staticmethod
    def from_vector(x: np.ndarray, n_bones: int = 20) -> "ShapeParams":
        x = np.asarray(x, dtype=np.float64)
        if x.shape != (n_bones + 2 + N_DIGITS,):
            raise ValueError(f"shape vector must have {n_bones + 2 + N_DIGITS} values, got {x.shape}")
        return ShapeParams(
            float(x[0]), x[1 : 1 + n_bones].copy(), float(x[1 + n_bones]), x[2 + n_bones :].copy()
        )

    @staticmethod
    def names(bone_names: tuple[str, ...] | list[str]) -> list[str]:
        """Parameter names in :meth:`to_vector` order."""
        return (
            ["scale"]
            + [f"length:{b}" for b in bone_names]
            + ["palm_width"]
            + [f"thickness:digit{f + 1}" for f in range(N_DIGITS)]
        )

    def to_json(self) -> dict:
        return {
            "scale": self.scale,
            "bone": np.asarray(self.bone).tolist(),
            "palm_width": self.palm_width,
            "thickness": np.asarray(self.thickness).tolist(),
        }

    @staticmethod
    def from_json(d: dict) -> "ShapeParams":
        return ShapeParams(
            float(d["scale"]), np.asarray(d["bone"], float), float(d["palm_width"]),
            np.asarray(d["thickness"], float),
        )


@dataclass(frozen=True)
class ShapedHand:
    """A hand at a given shape, in the rest frame (metres).

    Attributes:
        skeleton: the rest skeleton after palm width (before bone lengths; pose with
            ``kappa`` as usual).
        vertices: (M, 3) the user's rest control mesh (all steps applied).
        kappa: (2 + B,) the kinematic shape to pose ``vertices`` with.
    """

    skeleton: kin.Skeleton
    vertices: np.ndarray
    kappa: np.ndarray


def _reframe(frames: np.ndarray, heads: np.ndarray, tails: np.ndarray) -> np.ndarray:
    """Re-orthogonalise bone frames so that ``y`` points from head to tail again."""
    y = tails - heads
    y /= np.linalg.norm(y, axis=1, keepdims=True)
    x = frames[:, :, 0] - np.sum(frames[:, :, 0] * y, axis=1, keepdims=True) * y
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    z = np.cross(x, y)
    return np.stack([x, y, z], axis=2)


def apply_shape(
    skeleton: kin.Skeleton,
    weights: np.ndarray,
    vertices: np.ndarray,
    bone_names: tuple[str, ...] | list[str],
    shape: ShapeParams,
) -> ShapedHand:
    """The user's rest control mesh and skeleton for low-dimensional shape ``shape``.

    Args:
        skeleton: the template's rest skeleton.
        weights: (M, B) skinning weights.
        vertices: (M, 3) template rest control mesh, metres.
        bone_names: (B,) bone names (to find the digits).
        shape: the parameters.

    Returns:
        :class:`ShapedHand`.
    """
    W = np.asarray(weights, dtype=np.float64)
    V = np.array(vertices, dtype=np.float64)
    B = skeleton.n_bones
    if np.asarray(shape.bone).shape != (B,):
        raise ValueError(f"shape.bone must have {B} values")
    digit = digit_of_bone(bone_names)
    heads = skeleton.heads
    y = skeleton.frames[:, :, 1]
    tails = heads + skeleton.lengths[:, None] * y

    # 1. Digit thickness: radial offsets from each phalanx axis.
    t = np.asarray(shape.thickness, dtype=np.float64)
    fb = np.nonzero(digit >= 0)[0]
    rel = V[:, None, :] - heads[None, fb, :]  # (M, nf, 3)
    radial = rel - np.einsum("mbk,bk->mb", rel, y[fb])[:, :, None] * y[None, fb, :]
    V = V + np.einsum("mb,b,mbk->mk", W[:, fb], t[digit[fb]] - 1.0, radial)

    # 2. Palm width: the palm stretches across, each digit shifts with its base joint.
    base_x = np.zeros(B)
    for b in fb:
        a = b
        while digit[skeleton.parents[a]] == digit[b] and skeleton.parents[a] >= 0:
            a = skeleton.parents[a]
        base_x[b] = heads[a, 0]
    dw = shape.palm_width - 1.0
    palm = digit < 0
    shift = W[:, palm].sum(axis=1) * V[:, 0] + W[:, ~palm] @ base_x[~palm]
    V[:, 0] += dw * shift

    def move_joints(P: np.ndarray, owner: np.ndarray) -> np.ndarray:
        P = P.copy()
        P[:, 0] += dw * np.where(palm[owner], P[:, 0], base_x[owner])
        return P

    idx = np.arange(B)
    # A head belongs to the bone it starts, except digit bases, which sit on the palm
    # side (the metacarpal's tail) and shift with their digit: both give the same x.
    new_heads = move_joints(heads, idx)
    new_tails = move_joints(tails, idx)
    frames = _reframe(skeleton.frames, new_heads, new_tails)
    skel = kin.Skeleton(
        parents=skeleton.parents,
        heads=new_heads,
        lengths=np.linalg.norm(new_tails - new_heads, axis=1),
        frames=frames,
    )

    # 3. Bone lengths and global scale.
    kappa = shape.kappa
    Vr = kin.retarget(skel, W, V, kappa).points
    return ShapedHand(skel, Vr, kappa)
