"""The simulated MPL hand over a random target, in MJX (MuJoCo Playground's contract).

``MplHand`` holds only the static model and a frozen config. ``reset(rng) -> State`` and
``step(state, action) -> State`` are pure and jit/vmap-able; batch them with ``jax.vmap``.

Timing: the physics step is ``config.geometry.timestep`` (5 ms) and one control step runs
``config.substeps`` (4) physics steps with the control held, so the control period is
20 ms (50 Hz). Actions are normalised: ``u`` in [-1, 1]^13 maps affinely onto each
actuator's control range (-1 -> low end, +1 -> high end); values outside are clipped.

Observations are the 132 sensor values in the documented order (``sensor_names``, grouped
by ``sensor_slices``); the target's properties stay in ``state.target`` and never enter
``obs``. ``state.contact`` is true when any touch sensor reads a positive force, i.e. the
hand feels the target (the hand collides with nothing else: no self or table contact).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs import mpl_hand_model as hm
from envs.core import MjxEnv, group_slices, mjx, with_overrides
from envs.core import State as State  # the hand's state: envs.mpl_hand.State
from envs.target import MODEL_FIELDS, Target, TargetRanges, model_fields, sample_target, target_qpos

_GROUPS = (
    ("jointpos", 22),
    ("jointvel", 22),
    ("actuatorpos", 13),
    ("actuatorvel", 13),
    ("actuatorfrc", 13),
    ("accelerometer", 15),
    ("gyro", 15),
    ("touch", 19),
)


@dataclasses.dataclass(frozen=True)
class MplHandConfig:
    geometry: hm.HandGeometry = hm.HandGeometry()
    target: TargetRanges = TargetRanges()
    substeps: int = 4


def default_config() -> MplHandConfig:
    return MplHandConfig()


def sensor_names() -> tuple[str, ...]:
    """The 132 sensor names in observation order."""
    names = [f"jointpos_{j}" for j in hm.JOINTS] + [f"jointvel_{j}" for j in hm.JOINTS]
    for kind in ("actuatorpos", "actuatorvel", "actuatorfrc"):
        names += [f"{kind}_{a}" for a in hm.ACTUATORS]
    for kind in ("accel", "gyro"):
        names += [f"{kind}_{d}_{ax}" for d in hm.DIGITS for ax in "xyz"]
    names += [f"touch_{s}" for s in hm.TOUCH_SITES]
    return tuple(names)


def sensor_slices() -> dict[str, slice]:
    """Observation slice of each sensor group."""
    return group_slices(_GROUPS)


def fingertip_touch_indices() -> np.ndarray:
    """Observation indices of the five distal touch sensors (thumb, index, ..., pinky)."""
    names = sensor_names()
    return np.array([names.index(f"touch_{d}_distal") for d in hm.DIGITS])


def digit_touch_indices() -> dict[str, np.ndarray]:
    """Observation indices of each digit's three touch sensors."""
    names = sensor_names()
    return {
        d: np.array([names.index(f"touch_{d}_{s}") for s in ("proximal", "medial", "distal")])
        for d in hm.DIGITS
    }


class MplHand(MjxEnv):
    """The MPL hand environment: static model and config, pure reset/step (``core.MjxEnv``)."""

    name = "mpl_hand"
    observation_size = 132
    action_size = 13

    def __init__(self, config: MplHandConfig = MplHandConfig()):
        self.config = config
        self.mj_model = mujoco.MjModel.from_xml_string(hm.hand_xml(config.geometry))
        m = self.mj_model
        if m.nsensordata != self.observation_size or m.nu != self.action_size:
            raise ValueError(f"model has {m.nsensordata} sensors / {m.nu} actuators")
        self.mjx_model = mjx.put_model(m, impl="jax")
        self.sensor_names = sensor_names()
        self.sensor_slices = sensor_slices()
        ctrl = np.asarray(m.actuator_ctrlrange, np.float32)
        self._ctrl_lo, self._ctrl_hi = ctrl[:, 0], ctrl[:, 1]
        self.target_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "target")
        self.target_geoms = {
            k: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"target_{hm.SHAPE_NAMES[k]}")
            for k in config.geometry.shape_classes
        }
        self.target_qposadr = int(
            m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "target")]
        )
        self.target_dofadr = int(
            m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "target")]
        )
        self._base_np = {k: np.array(getattr(m, k)) for k in MODEL_FIELDS}

    @property
    def shape_classes(self) -> tuple[int, ...]:
        """The target classes this model holds."""
        return self.config.geometry.shape_classes

    @property
    def initial_action(self) -> np.ndarray:
        """The action held at reset: every actuator at the low end (the hand open)."""
        return -np.ones(self.action_size, np.float32)

    def observe(self, xp, ctrl, sensordata):
        """(obs [..., 132], contact [...]): the sensors, and whether any touch sensor reads."""
        del ctrl
        return sensordata, xp.any(sensordata[..., self.sensor_slices["touch"]] > 0, axis=-1)

    def target_labels(self, targets: Target) -> dict[str, np.ndarray]:
        """Dataset labels of a batch of targets."""
        return {
            "shape_class": np.asarray(targets.shape_class, np.int32),
            "size": np.asarray(targets.size, np.float32),
            "yaw": np.asarray(targets.yaw, np.float32),
            "position": np.asarray(targets.position, np.float32),
        }

    @property
    def dt(self) -> float:
        """Control period, seconds."""
        return self.config.geometry.timestep * self.config.substeps

    def action_to_ctrl(self, xp, action):
        u = xp.clip(action, -1.0, 1.0)
        return self._ctrl_lo + (u + 1.0) * 0.5 * (self._ctrl_hi - self._ctrl_lo)

    def sample_target(self, rng: jax.Array, shape_class=None) -> Target:
        """A random target; ``shape_class`` (a class this model holds) fixes its class."""
        return sample_target(
            rng, self.config.geometry.shape_classes, self.config.target, shape_class
        )

    def for_shape(self, shape_class: int) -> MplHand:
        """The same hand whose model holds only ``shape_class``'s target geom.

        Same sensors, dynamics and target draw; MJX collides fewer geom pairs (measured
        ~3x faster on CPU), so batches of one class should run through it.
        """
        geometry = dataclasses.replace(self.config.geometry, shape_classes=(int(shape_class),))
        return _cached(dataclasses.replace(self.config, geometry=geometry))

    def model_for(self, target: Target) -> mjx.Model:
        """The MJX model with ``target``'s geometry and inertia (no recompilation)."""
        base = {k: jnp.asarray(v, jnp.result_type(float)) for k, v in self._base_np.items()}
        fields = model_fields(jnp, target, base, *self._target_index)
        return self.mjx_model.tree_replace(fields)

    def mj_model_for(self, target) -> mujoco.MjModel:
        """A C MuJoCo model copy with ``target``'s geometry (numpy leaves, unbatched)."""
        t = jax.tree.map(np.asarray, target)
        fields = model_fields(np, t, self._base_np, *self._target_index)
        m = mujoco.MjModel.__copy__(self.mj_model)
        for k, v in fields.items():
            getattr(m, k)[:] = v
        # Also refreshes what MJX does not use (the collision BVH of the target body).
        mujoco.mj_setConst(m, mujoco.MjData(m))
        return m

    @property
    def _target_index(self):
        return (self.target_geoms, self.target_body, self.target_dofadr, self.config.target.density)

    def initial_qpos(self, xp, target: Target):
        qpos = xp.zeros(self.mj_model.nq, xp.result_type(float))
        a = self.target_qposadr
        q = target_qpos(xp, target)
        if xp is np:
            qpos[a : a + 7] = q
            return qpos
        return qpos.at[a : a + 7].set(q)


@functools.cache
def _cached(config: MplHandConfig) -> MplHand:
    return MplHand(config)


def make_mpl_hand(**overrides) -> MplHand:
    """``MplHand`` with ``default_config()`` fields replaced by ``overrides``.

    Keys may name ``MplHandConfig`` fields (``substeps``) or fields of its ``geometry``
    (``timestep``, ``shape_classes``, ...) and ``target`` ranges (``centre_x``, ...).
    """
    cfg = with_overrides("mpl_hand", default_config(), overrides)
    bad = set(cfg.geometry.shape_classes) - {0, 1, 2}
    if bad or not cfg.geometry.shape_classes:
        raise ValueError(
            f"mpl_hand: shape_classes must be a non-empty subset of (0, 1, 2), got {cfg.geometry.shape_classes}"
        )
    return _cached(cfg)
