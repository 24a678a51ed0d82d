"""The hidden target: its random draw and the model fields it sets.

The unobserved state y of the paper is a ``Target``: shape class (0 box, 1 cylinder,
2 ellipsoid), half-extents ``size`` [3], yaw about the vertical axis, and the centre's
table position. ``size`` reads per class as
  box:       (half x, half y, half z)
  cylinder:  (radius, radius, half height)   upright, so yaw is a symmetry
  ellipsoid: (semi-axis x, y, z)              z is the shortest, so it rests stably

Functions here are written once over an array namespace ``xp`` (``numpy`` for the C
MuJoCo path, ``jax.numpy`` inside compiled MJX code) so both backends build bitwise the
same model fields from the same target.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.mpl_hand_model import SHAPE_NAMES

_TINY = 1e-3  # half-size of the geoms of the classes not drawn


@struct.dataclass
class Target:
    """Hidden target properties; leaves gain a leading batch axis when batched."""

    shape_class: jax.Array  # int32 []
    size: jax.Array  # float32 [3]
    yaw: jax.Array  # float32 [], radians in [-pi/2, pi/2)
    position: jax.Array  # float32 [2], table (x, y) of the centre


@dataclasses.dataclass(frozen=True)
class TargetRanges:
    """Uniform ranges of the target draw, metres; chosen so the closed hand meets it."""

    half_xy: tuple[float, float] = (0.03, 0.04)
    half_z: tuple[float, float] = (0.02, 0.028)
    ellipsoid_xy: tuple[float, float] = (0.034, 0.044)
    centre_x: tuple[float, float] = (0.084, 0.094)
    centre_y: tuple[float, float] = (-0.004, 0.008)
    density: float = 5000.0  # heavy; lighter targets drift out of later grasps (BUILD_NOTES)


def sample_target(
    rng: jax.Array, shape_classes: tuple[int, ...], ranges: TargetRanges, shape_class=None
) -> Target:
    """Draws one target of a class in ``shape_classes`` (or of ``shape_class`` if given)."""
    k_cls, k_xy, k_z, k_exy, k_yaw, k_pos = jax.random.split(rng, 6)
    classes = jnp.asarray(shape_classes, jnp.int32)
    cls = classes[jax.random.randint(k_cls, (), 0, len(shape_classes))]
    if shape_class is not None:
        cls = jnp.asarray(shape_class, jnp.int32)
    u = lambda k, shape, lo_hi: jax.random.uniform(k, shape, jnp.float32, *lo_hi)  # noqa: E731
    xy = u(k_xy, (2,), ranges.half_xy)
    z = u(k_z, (), ranges.half_z)
    exy = u(k_exy, (2,), ranges.ellipsoid_xy)
    box = jnp.array([xy[0], xy[1], z])
    cyl = jnp.array([xy[0], xy[0], z])
    ell = jnp.array([exy[0], exy[1], jnp.minimum(z, jnp.min(exy))])
    size = jnp.select([cls == 0, cls == 1], [box, cyl], ell)
    yaw = u(k_yaw, (), (-np.pi / 2, np.pi / 2))
    pos = jnp.stack(
        [u(k_pos, (), ranges.centre_x), u(jax.random.fold_in(k_pos, 1), (), ranges.centre_y)]
    )
    return Target(shape_class=cls, size=size, yaw=yaw, position=pos)


def _per_class(xp, size):
    """(geom_size [3], rbound, aabb half [3], volume, inertia/m [3]) of each class."""
    a, b, c = size[0], size[1], size[2]
    box = (
        xp.stack([a, b, c]),
        xp.sqrt(a * a + b * b + c * c),
        xp.stack([a, b, c]),
        8 * a * b * c,
        xp.stack([b * b + c * c, a * a + c * c, a * a + b * b]) / 3,
    )
    cyl_i = (3 * a * a + 4 * c * c) / 12
    cyl = (
        xp.stack([a, c, 0 * a]),
        xp.sqrt(a * a + c * c),
        xp.stack([a, a, c]),
        2 * np.pi * a * a * c,
        xp.stack([cyl_i, cyl_i, a * a / 2]),
    )
    ell = (
        xp.stack([a, b, c]),
        xp.maximum(xp.maximum(a, b), c),
        xp.stack([a, b, c]),
        4 / 3 * np.pi * a * b * c,
        xp.stack([b * b + c * c, a * a + c * c, a * a + b * b]) / 5,
    )
    return box, cyl, ell


def model_fields(
    xp, target: Target, base: dict, geom_ids: dict, body_id: int, dof_adr: int, density: float
) -> dict:
    """Model arrays for ``target``: the base arrays with the target's rows replaced.

    Besides geometry and inertia this sets the constants MuJoCo derives from them at
    compile time (``mj_setConst``): inverse weights, ``dof_M0`` and subtree masses. Left
    stale, they mis-scale the contact solver and boxes become unstable when squeezed.
    For a free body with its inertial frame at the body frame these are closed forms.

    Args:
      xp: ``numpy`` or ``jax.numpy``.
      target: one (unbatched) target.
      base: the compiled model's arrays of every key returned here.
      geom_ids: shape class -> geom id of that class's target geom.
      body_id: the target body; ``dof_adr``: first dof of its free joint.
    Returns:
      dict with the same keys and shapes as ``base``.
    """
    per = _per_class(xp, xp.asarray(target.size, xp.float32))
    out = dict(base) if xp is not np else {k: v.copy() for k, v in base.items()}

    def put(key, index, value):
        if xp is np:
            out[key][index] = value
        else:
            out[key] = out[key].at[index].set(value)

    cls = target.shape_class
    tiny = xp.full((3,), _TINY, xp.float32)
    per_tiny = _per_class(xp, tiny)
    for k, gid in geom_ids.items():
        on = cls == k
        put("geom_size", gid, xp.where(on, per[k][0], tiny))
        put("geom_rbound", gid, xp.where(on, per[k][1], per_tiny[k][1]))
        put(
            "geom_aabb",
            gid,
            xp.concatenate([xp.zeros(3, xp.float32), xp.where(on, per[k][2], tiny)]),
        )
    vol = xp.select([cls == 0, cls == 1], [per[0][3], per[1][3]], per[2][3])
    inertia = density * vol * xp.select([cls == 0, cls == 1], [per[0][4], per[1][4]], per[2][4])
    mass = density * vol
    inv_rot = xp.mean(1.0 / inertia)
    put("body_subtreemass", 0, base["body_subtreemass"][0] - base["body_mass"][body_id] + mass)
    put("body_subtreemass", body_id, mass)
    put("body_mass", body_id, mass)
    put("body_inertia", body_id, inertia)
    put("body_invweight0", body_id, xp.stack([1.0 / mass, inv_rot]))
    put("dof_M0", slice(dof_adr, dof_adr + 6), xp.concatenate([xp.stack([mass] * 3), inertia]))
    put("dof_invweight0", slice(dof_adr, dof_adr + 6), xp.stack([1.0 / mass] * 3 + [inv_rot] * 3))
    return out


MODEL_FIELDS = (
    "geom_size",
    "geom_rbound",
    "geom_aabb",
    "body_mass",
    "body_inertia",
    "body_subtreemass",
    "body_invweight0",
    "dof_M0",
    "dof_invweight0",
)


def target_qpos(xp, target: Target):
    """Free-joint qpos [7] that rests the target on the table at its yaw."""
    half_height = target.size[2]
    half_yaw = target.yaw / 2
    return xp.stack(
        [
            target.position[0],
            target.position[1],
            half_height + 1e-4,
            xp.cos(half_yaw),
            0 * half_yaw,
            0 * half_yaw,
            xp.sin(half_yaw),
        ]
    )


__all__ = [
    "MODEL_FIELDS",
    "SHAPE_NAMES",
    "Target",
    "TargetRanges",
    "model_fields",
    "sample_target",
    "target_qpos",
]
