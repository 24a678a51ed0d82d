"""A small synthetic "touch" dataset with a hidden object, in the ``preco_jax.data`` format.

A unit point mass in the plane, held by a spring-damper to the origin and pushed by the
action force, explores towards a wall at x-position ``w``. The wall position is hidden and
set by the label ``shape_class`` in {0, 1, 2} (w = 0.3, 0.6, 0.9): the mass only learns
where the wall is by touching it, like the hand learning the block's size (paper
Section 6). Semi-implicit Euler with step ``dt``:

    f_wall = -k_wall * max(0, p_x - w)            (a stiff one-sided spring)
    v' = v + dt * (-k p - c v + gain * u + [f_wall, 0]),   p' = p + dt * v'

Observations (D = 5): ``[p_x, p_y, v_x, v_y, touch]`` with ``touch = -f_wall >= 0`` plus
small Gaussian sensor noise (so likelihoods are finite). Actions (A = 2) are smooth random
forces in [-1, 1] (an AR(1) process clipped to the box) biased towards +x so that most
episodes reach the wall. ``observations[t]`` is read before ``actions[t]`` is applied, as
the dataset convention requires.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from preco_jax import data

WALL_POSITIONS = (0.3, 0.6, 0.9)
SENSOR_NAMES = ("pos_x", "pos_y", "vel_x", "vel_y", "touch")


@dataclasses.dataclass(frozen=True)
class SyntheticConfig:
    num_episodes: int = 64
    episode_length: int = 40
    dt: float = 0.1
    stiffness: float = 1.0
    damping: float = 0.6
    gain: float = 1.5
    wall_stiffness: float = 20.0
    action_smoothness: float = 0.8  # AR(1) coefficient of the action process
    action_bias: float = 0.4  # mean push towards +x
    sensor_noise: float = 0.01


def generate(config: SyntheticConfig = SyntheticConfig(), seed: int = 0) -> data.Dataset:
    """Simulates ``config.num_episodes`` episodes; deterministic in ``seed``.

    Returns:
      A validated ``Dataset`` with observations ``[N, T, 5]``, actions ``[N, T, 2]``,
      contact ``[N, T]`` and labels ``shape_class [N]`` (int32), ``wall_position [N]``.
    """
    c = config
    rng = np.random.default_rng(seed)
    n, t = c.num_episodes, c.episode_length
    cls = rng.integers(0, len(WALL_POSITIONS), size=n).astype(np.int32)
    wall = np.asarray(WALL_POSITIONS)[cls]

    p = rng.normal(0.0, 0.05, size=(n, 2))
    v = np.zeros((n, 2))
    u = np.zeros((n, 2))
    bias = np.array([c.action_bias, 0.0])
    obs = np.zeros((n, t, 5))
    act = np.zeros((n, t, 2))
    contact = np.zeros((n, t), bool)
    rho = c.action_smoothness
    for step in range(t):
        pen = np.maximum(0.0, p[:, 0] - wall)
        touch = c.wall_stiffness * pen
        obs[:, step, :2], obs[:, step, 2:4], obs[:, step, 4] = p, v, touch
        contact[:, step] = pen > 0
        u = rho * u + (1 - rho) * bias + np.sqrt(1 - rho**2) * rng.normal(0.0, 0.6, size=(n, 2))
        u = np.clip(u, -1.0, 1.0)
        act[:, step] = u
        force = -c.stiffness * p - c.damping * v + c.gain * u
        force[:, 0] -= touch
        v = v + c.dt * force
        p = p + c.dt * v
    obs += rng.normal(0.0, c.sensor_noise, size=obs.shape)
    ds = data.Dataset(
        observations=obs.astype(np.float32),
        actions=act.astype(np.float32),
        contact=contact,
        labels={"shape_class": cls, "wall_position": wall.astype(np.float32)},
        sensor_names=SENSOR_NAMES,
        meta={
            "format_version": data.FORMAT_VERSION,
            "env": "preco_jax.synthetic",
            "env_config": dataclasses.asdict(c),
            "policy": "ar1_random_force",
            "seed": seed,
        },
    )
    return data.validate(ds, where="synthetic")
