"""The Shadow-like hand over a soft wedge on a turntable (paper Section 7), in MJX.

The same contract as ``envs/mpl_hand.py`` (MuJoCo Playground's): ``ShadowTurntable``
holds only the static model and a frozen config; ``reset(rng) -> State`` and
``step(state, action) -> State`` are pure and jit/vmap-able.

The hidden label y is a ``Turntable``: the orientation index k in 0..254 of the wedge,
drawn uniformly per episode, at the angle ``2 pi k / 255`` about the vertical, and, with
the slip option, the episode's slip limit. With ``slip`` on (off by default) the turntable
sits on a hinge held by friction (``slip_torque``, the motor's holding torque): once the
grasp presses hard enough on the wedge to twist it past that torque, the table turns until
it stops at +-``slip_limit`` (drawn in 10-20 degrees per episode) or the twist falls below
the torque again. Nothing records the turn: the labels keep the drawn orientation.

Timing: physics step ``geometry.timestep`` (5 ms), ``substeps`` (10) per control step, so
the control period is 50 ms and a 20-step interpolation of the grasp takes one second.
Actions are normalised: ``u`` in [-1, 1]^20 maps affinely onto each actuator's control
range (joint angles in radians; for the coupled J0 actuators the sum J1 + J2).

Observations x_t, 69 values in four groups (``sensor_slices``), as the paper's log:
  actions   [20]  desired joint positions in force during the step that ended at x_t
                  (``obs[t + 1]`` carries ``action_to_ctrl(u_t)``; at reset, the rest pose)
  angles    [24]  measured joint positions
  efforts   [20]  signed actuator forces (N m; N m per rad of J1 + J2 for the J0 tendons)
  pressures [5]   normal force on the fingertip pads, thumb first (N)
``state.contact`` is true when any touch sensor of the hand (pads and the hidden ones on
every other segment and the palm) reads a positive force: the hand touches the wedge, or
the thumb touches a finger (the only hand-hand contacts, see ``shadow_hand_model``).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from envs import shadow_hand_model as hm
from envs.core import MjxEnv, group_slices, mjx, with_overrides
from envs.core import State as State  # the rig's state: envs.shadow_turntable.State

NUM_ORIENTATIONS = 255
GROUPS = (("actions", 20), ("angles", 24), ("efforts", 20), ("pressures", 5))
# The open hand the episode starts from, actuator -> control (others 0): the little
# finger's spread range excludes 0.
REST_POSE = {"LFJ4": -0.09}


@struct.dataclass
class Turntable:
    """Hidden label of one episode; leaves gain a leading batch axis when batched."""

    orientation: jax.Array  # int32 [], 0..NUM_ORIENTATIONS - 1
    angle: jax.Array  # float32 [], radians: 2 pi orientation / NUM_ORIENTATIONS
    slip_limit: jax.Array  # float32 [], radians the table may slip either way (0: no slip)


@dataclasses.dataclass(frozen=True)
class ShadowTurntableConfig:
    geometry: hm.ShadowGeometry = hm.ShadowGeometry()
    substeps: int = 10
    slip_limit: tuple[float, float] = (np.deg2rad(10.0), np.deg2rad(20.0))


def default_config() -> ShadowTurntableConfig:
    return ShadowTurntableConfig()


def orientation_angle(xp, orientation):
    """Angle (radians, in [0, 2 pi)) of orientation index ``orientation``."""
    return xp.asarray(orientation, xp.float32) * np.float32(2 * np.pi / NUM_ORIENTATIONS)


def sensor_names() -> tuple[str, ...]:
    """The 69 observation names, ``<group>_<joint or actuator or digit>``."""
    return tuple(
        [f"actions_{a}" for a in hm.ACTUATORS]
        + [f"angles_{j}" for j in hm.JOINTS]
        + [f"efforts_{a}" for a in hm.ACTUATORS]
        + [f"pressures_{d}" for d in hm.DIGITS]
    )


def sensor_slices() -> dict[str, slice]:
    """Observation slice of each of the four groups."""
    return group_slices(GROUPS)


class ShadowTurntable(MjxEnv):
    """The turntable rig: static model and config, pure reset/step (``core.MjxEnv``)."""

    name = "shadow_turntable"
    observation_size = 69
    action_size = 20
    shape_classes = (0,)  # one object, the wedge (the dataset's ``shape_class`` is 0)

    def __init__(self, config: ShadowTurntableConfig = ShadowTurntableConfig()):
        self.config = config
        self.mj_model = mujoco.MjModel.from_xml_string(hm.hand_xml(config.geometry))
        m = self.mj_model
        self._num_sensed = sum(n for _, n in GROUPS) - self.action_size  # 49
        if m.nu != self.action_size or m.nsensordata != self._num_sensed + len(hm.CONTACT_SITES):
            raise ValueError(f"model has {m.nsensordata} sensors / {m.nu} actuators")
        self.mjx_model = mjx.put_model(m, impl="jax")
        self.sensor_names = sensor_names()
        self.sensor_slices = sensor_slices()
        self.ctrl_range = np.asarray(m.actuator_ctrlrange, np.float32)  # [20, 2]
        self.table_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "turntable")
        self._hinge = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "turntable")  # -1: none
        rest = np.array([REST_POSE.get(a, 0.0) for a in hm.ACTUATORS], np.float32)
        self.initial_action = self.ctrl_to_action(np, rest)
        q = {j: 0.0 for j in hm.JOINTS} | {j: REST_POSE[j] for j in REST_POSE if j in hm.JOINTS}
        self._rest_qpos = np.zeros(m.nq, np.float64)
        for j, v in q.items():
            self._rest_qpos[m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)]] = v

    @property
    def dt(self) -> float:
        """Control period, seconds."""
        return self.config.geometry.timestep * self.config.substeps

    @property
    def slip(self) -> bool:
        return self.config.geometry.slip

    def action_to_ctrl(self, xp, action):
        u = xp.clip(action, -1.0, 1.0)
        lo, hi = self.ctrl_range[:, 0], self.ctrl_range[:, 1]
        return lo + (u + 1.0) * 0.5 * (hi - lo)

    def ctrl_to_action(self, xp, ctrl):
        """Inverse of ``action_to_ctrl`` inside the control ranges."""
        lo, hi = self.ctrl_range[:, 0], self.ctrl_range[:, 1]
        return xp.clip(2.0 * (xp.asarray(ctrl) - lo) / (hi - lo) - 1.0, -1.0, 1.0)

    def sample_target(self, rng: jax.Array, shape_class=None) -> Turntable:
        """A uniform orientation (and slip limit); ``shape_class`` is accepted for the
        collection code's signature and must be 0 (there is one object)."""
        del shape_class
        k_o, k_s = jax.random.split(rng)
        k = jax.random.randint(k_o, (), 0, NUM_ORIENTATIONS, jnp.int32)
        lo, hi = self.config.slip_limit
        limit = (
            jax.random.uniform(k_s, (), jnp.float32, lo, hi)
            if self.slip
            else jnp.zeros((), jnp.float32)
        )
        return Turntable(orientation=k, angle=orientation_angle(jnp, k), slip_limit=limit)

    def target_labels(self, targets: Turntable) -> dict[str, np.ndarray]:
        """Dataset labels of a batch of episodes (``shape_class`` 0: the one wedge)."""
        k = np.asarray(targets.orientation, np.int32)
        return {
            "shape_class": np.zeros_like(k),
            "orientation": k,
            "angle": np.asarray(targets.angle, np.float32),
            "slip_limit": np.asarray(targets.slip_limit, np.float32),
        }

    def model_fields(self, xp, target: Turntable, base: dict) -> dict:
        """``base`` (``body_quat``, ``jnt_range``) with the episode's turntable yaw and slip
        stops; nothing MuJoCo derives at compile time depends on them (the table's inertia
        about its axis does not change with yaw)."""
        half = xp.asarray(target.angle, xp.float32) / 2
        quat = xp.stack([xp.cos(half), 0 * half, 0 * half, xp.sin(half)])
        out = dict(base) if xp is not np else {k: v.copy() for k, v in base.items()}
        if xp is np:
            out["body_quat"][self.table_body] = quat
        else:
            out["body_quat"] = out["body_quat"].at[self.table_body].set(quat)
        if self._hinge >= 0:
            s = xp.asarray(target.slip_limit, xp.float32)
            rng = xp.stack([-s, s])
            if xp is np:
                out["jnt_range"][self._hinge] = rng
            else:
                out["jnt_range"] = out["jnt_range"].at[self._hinge].set(rng)
        return out

    def _base(self, xp):
        return {k: xp.asarray(getattr(self.mj_model, k)) for k in ("body_quat", "jnt_range")}

    def model_for(self, target: Turntable) -> mjx.Model:
        """The MJX model with ``target``'s orientation (no recompilation)."""
        base = {k: jnp.asarray(v, jnp.result_type(float)) for k, v in self._base(np).items()}
        return self.mjx_model.tree_replace(self.model_fields(jnp, target, base))

    def mj_model_for(self, target) -> mujoco.MjModel:
        """A C MuJoCo model copy with ``target``'s orientation (numpy leaves, unbatched)."""
        t = jax.tree.map(np.asarray, target)
        m = mujoco.MjModel.__copy__(self.mj_model)
        for k, v in self.model_fields(np, t, self._base(np)).items():
            getattr(m, k)[:] = v
        return m

    def initial_qpos(self, xp, target: Turntable):
        """Joint angles of the rest pose; the turntable hinge (with slip) at 0."""
        del target
        return xp.asarray(self._rest_qpos, xp.result_type(float))

    def observe(self, xp, ctrl, sensordata):
        """(obs [..., 69], contact [...]) from the held controls and the sensor readings."""
        obs = xp.concatenate(
            [
                xp.asarray(ctrl, xp.float32),
                xp.asarray(sensordata[..., : self._num_sensed], xp.float32),
            ],
            -1,
        )
        contact = xp.any(sensordata[..., self._num_sensed - 5 :] > 0, axis=-1)
        return obs, contact

    def table_angle(self, xmat_table):
        """Yaw (radians, in (-pi, pi]) of the turntable from its world rotation [..., 9]."""
        x = np.asarray(xmat_table)
        return np.arctan2(x[..., 3], x[..., 0])

    def for_shape(self, shape_class: int) -> ShadowTurntable:
        """Itself: the rig has one object (the collection code's MJX path asks for it)."""
        if int(shape_class) != 0:
            raise ValueError(f"shadow_turntable has one object (shape class 0), not {shape_class}")
        return self


@functools.cache
def _cached(config: ShadowTurntableConfig) -> ShadowTurntable:
    return ShadowTurntable(config)


def make_shadow_turntable(**overrides) -> ShadowTurntable:
    """``ShadowTurntable`` with ``default_config()`` fields replaced by ``overrides``.

    Keys may name ``ShadowTurntableConfig`` fields (``substeps``, ``slip_limit``) or fields
    of its ``geometry`` (``slip``, ``slip_torque``, ``timestep``, ``wedge_size``, ...).
    """
    cfg = with_overrides("shadow_turntable", default_config(), overrides)
    lo, hi = cfg.slip_limit
    if not 0 < lo <= hi < np.pi:
        raise ValueError(
            f"shadow_turntable: slip_limit must satisfy 0 < lo <= hi < pi, got {cfg.slip_limit}"
        )
    if cfg.substeps < 1:
        raise ValueError(f"shadow_turntable: substeps must be >= 1, got {cfg.substeps}")
    return _cached(cfg)
