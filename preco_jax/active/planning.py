"""What ``evaluate`` and ``behaviours`` share: settings, the closed loop, episode numbers.

``plan_episodes(model, params, env, objective, config)`` plans one objective of
``mpc_run.OBJECTIVES`` by MPC, with no added noise, on the ``config.num_episodes`` targets of
``config.seed`` (``closed_loop.run_episodes``: every model faces the same targets).

One program serves every objective: the planner's cost is

    C(h, u) = w_H sum_i H_2(f_i) - w_tip sum_{i in fingertips} E[f_i]

with ``(w_H, w_tip)`` = (-1, 0) max entropy, (+1, 0) min entropy, (0, 1) max fingertip
pressure (``objectives``' costs, so each equals its own objective exactly), and the
weights travel in the params pytree (``objective_params``; PreCo reads only its own
``net`` and ``normalizer`` entries). Switching objective is then new data for one compiled
closed loop, not a new compile (about a minute per target shape on a 2-core CPU).
``episode_stats`` reduces a Trajectory to per-episode numbers over ``x_1 .. x_{T-1}`` (``x_0``
is the reset state, before any action), the convention of ``mpc_run.scripted_reference``:

    R_n = sum_{t=1}^{T-1} sum_{i in fingertips} x_t[i]     total true fingertip touch
    c_n = (1 / (T-1)) sum_{t=1}^{T-1} 1[contact in x_t]     contact rate

An episode whose simulation went non-finite is marked dropped (NaN), never averaged.
``save_figure`` writes their figures atomically.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from typing import NamedTuple

import chex
import jax.numpy as jnp
import numpy as np

from envs.mpl_hand import fingertip_touch_indices
from preco_jax.control import closed_loop, objectives
from preco_jax.control.planner import Planner, PlannerConfig, make_planner
from preco_jax.model.preco import PreCo


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Closed-loop evaluation settings, shared by ``evaluate`` and ``behaviours``.

    Attributes:
      num_episodes: N held-out targets (every model faces the same ones).
      num_steps: T control steps per episode.
      planner: the MPC planner's settings (its ``action_size`` is the hand's).
      seed: the targets' seed, distinct from any collection seed so no model has seen them.
      num_boot: bootstrap draws of every interval.
    """

    num_episodes: int = 20
    num_steps: int = 150
    planner: PlannerConfig = PlannerConfig()
    seed: int = 1_000_003
    num_boot: int = 2000

    def __post_init__(self):
        if self.num_episodes < 1 or self.num_steps < 2 or self.num_boot < 1:
            raise ValueError(f"need num_episodes >= 1, num_steps >= 2, num_boot >= 1: {self}")


# The one planning cost of every objective, C = w_H sum_i H_2(f_i) - w_tip sum_tips E[f]:
# (w_H, w_tip) per objective, carried in the params (see the module docstring).
OBJECTIVE_WEIGHTS = {
    "max_entropy": (-1.0, 0.0),
    "min_entropy": (1.0, 0.0),
    "max_fingertip": (0.0, 1.0),
}
WEIGHTS_KEY = "objective_weights"


def objective_params(params, objective: str):
    """``params`` (a PreCo params dict) with ``objective``'s weights of ``switchable_cost``."""
    if objective not in OBJECTIVE_WEIGHTS:
        raise ValueError(f"objective must be one of {tuple(OBJECTIVE_WEIGHTS)}, got {objective!r}")
    return {**params, WEIGHTS_KEY: jnp.asarray(OBJECTIVE_WEIGHTS[objective], jnp.float32)}


def switchable_cost(model: PreCo) -> objectives.Cost:
    """``cost(params, h, u)`` of the objective whose weights ``params`` carry: with
    ``objective_params(p, name)`` it equals ``mpc_run._objective(name, model)(p, h, u)``."""
    entropy = objectives.make_min_entropy(model.decode)  # +sum_i H_2(f_i)
    tips = objectives.make_max_fingertip_pressure(model.decode, fingertip_touch_indices())

    def cost(params, h, u):
        w = params[WEIGHTS_KEY]
        chex.assert_shape(w, (2,))
        return w[0] * entropy(params, h, u) + w[1] * tips(params, h, u)

    return cost


class ClosedLoopSetup(NamedTuple):
    """What ``closed_loop.run_episodes`` needs besides the env, model and params."""

    planner: Planner
    planner_config: PlannerConfig
    control_config: closed_loop.ControlConfig


@functools.lru_cache(maxsize=16)
def closed_loop_setup(model: PreCo, pcfg: PlannerConfig, num_steps: int) -> ClosedLoopSetup:
    """The planner (``switchable_cost``) and configs of one closed-loop program.

    Cached: the same planner object for the same model and settings keeps
    ``closed_loop.run_episodes``' compiled controller (cached per planner), so every model
    of one architecture and every objective run one program per target shape.
    """
    # Plan means feed behaviours' planned-vs-realised figures; recorded always, since a
    # second setting would be a second program. They cost N*T*H*D floats.
    ccfg = closed_loop.ControlConfig(num_steps=num_steps, noise=False, record_plan_means=True)
    return ClosedLoopSetup(make_planner(pcfg, model.predict, switchable_cost(model)), pcfg, ccfg)


def plan_episodes(model: PreCo, params, env, objective: str, config: EvalConfig):
    """Plans ``objective`` (``mpc_run.OBJECTIVES``) without noise on the N evaluation targets.

    Returns:
      (targets [N], ``closed_loop.Trajectory`` [N, T, ...] as numpy).
    """
    if config.planner.action_size != env.action_size:
        raise ValueError(
            f"planner.action_size is {config.planner.action_size}; the hand has {env.action_size}"
        )
    s = closed_loop_setup(model, config.planner, config.num_steps)
    return closed_loop.run_episodes(
        env,
        model,
        s.planner,
        s.planner_config,
        s.control_config,
        objective_params(params, objective),
        config.seed,
        config.num_episodes,
    )


class EpisodeStats(NamedTuple):
    """Per episode of a Trajectory, over x_1..x_{T-1} (see the module docstring).

    reward: [N] R, NaN where dropped.
    contact_rate: [N] fraction of x_1..x_{T-1} in contact with the target, NaN where dropped.
    kept: [N] bool, observations and rewards all finite.
    """

    reward: np.ndarray
    contact_rate: np.ndarray
    kept: np.ndarray


def episode_stats(traj) -> EpisodeStats:
    """``EpisodeStats`` of a ``closed_loop.Trajectory`` ([N, T, ...], numpy)."""
    obs, rewards = np.asarray(traj.observations), np.asarray(traj.rewards, np.float64)
    n, t = rewards.shape
    chex.assert_shape(traj.contact, (n, t))
    chex.assert_shape(traj.final_observation, (n, obs.shape[-1]))
    kept = (
        np.isfinite(obs).all((1, 2))
        & np.isfinite(traj.final_observation).all(-1)
        & np.isfinite(rewards).all(1)
    )
    # rewards[:, t] is the fingertip touch of x_{t+1}, so the first T-1 are x_1..x_{T-1};
    # x_0 is the reset state, the same whatever the model plans.
    contact = np.asarray(traj.contact, np.float64)[:, 1:].mean(1)
    return EpisodeStats(
        np.where(kept, rewards[:, : t - 1].sum(1), np.nan), np.where(kept, contact, np.nan), kept
    )


def save_figure(fig, path: str) -> None:
    """Writes a matplotlib figure atomically (a reader never sees half a PNG)."""
    import matplotlib.pyplot as plt

    tmp = f"{path}.{os.getpid()}.tmp.png"
    fig.tight_layout()
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)
