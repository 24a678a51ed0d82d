"""Passive data-collection policies (paper Section 6.2): pure, open-loop, jit-able.

A policy is ``Policy(init, act)``: ``init(rng) -> pstate`` draws the episode's random
parameters and ``act(pstate, t) -> (pstate, u)`` gives the action at control step ``t``
in the normalised box [-1, 1]^A. They ignore observations, so the same action sequence
can be generated up front for the C MuJoCo fast path (``actions``) or inside a compiled
MJX rollout.

- ``grasp``: the scripted grasp-and-release cycle, ``num_cycles`` times per episode, each
  cycle with its own random timing (open / closing / closed / opening) and amplitude.
- ``indnoise``: i.i.d. normal actions, sd 0.2 (IndNoise).
- ``cornoise``: Ornstein-Uhlenbeck per action dimension,
  ``u_{t+1} = u_t - damping * u_t + sd * eps_t`` with damping 0.2, driving sd 0.2 (CorNoise).
- ``grasp`` on the turntable rig (``ShadowTurntable``): the paper's randomized
  grasp-release cycles (Section 7.2), ``make_shadow_grasp_policy`` below.
All are clipped to the box.

The turntable rig's grasp: an episode is ``num_cycles`` (2) grasp-release cycles. Cycle c
draws a grasped pose g_c and a released pose r_c from hand-crafted distributions over each actuator's control
(``GRASPED``, ``RELEASED``: radians per actuator) and interpolates the position targets
linearly in ``interp_steps`` (20) control steps from the pose before it to g_c, then in 20
more to r_c:

  keyframes  K = (rest, g_1, r_1, g_2, r_2)
  u_t        = K_j + (K_{j+1} - K_j) (t - 20 j + 1) / 20,   j = floor(t / 20),

so u_19 = g_1 and u_79 = r_2; after the last cycle r_2 is held. With the environment's
convention (``obs[t + 1]`` follows ``u_t``) an episode of 1 + 2 * 2 * 20 = 81 frames ends
with the hand at its second released pose.

Each pose is ``lo + (hi - lo) * (c + e_a) / 2`` with one closure level c ~ U(0, 1) shared
by the pose's actuators and e_a ~ U(0, 1) per actuator: a grasp is firm or light as a
whole (the force the turntable's slip responds to), with independent variation on top.
The policy ignores observations, so the whole action sequence is drawn up front.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs.shadow_hand_model import ACTUATORS as SHADOW_ACTUATORS

PHASES = ("open", "closing", "closed", "opening")


class Policy(NamedTuple):
    init: Callable[[jax.Array], Any]
    act: Callable[[Any, jax.Array], tuple[Any, jax.Array]]


@dataclasses.dataclass(frozen=True)
class GraspConfig:
    """Scripted grasp: per-actuator open and closed normalised actions, and timing."""

    episode_length: int = 200
    num_cycles: int = 3
    open_action: tuple[float, ...] = ()  # [A]; filled from the env by ``make_grasp_policy``
    closed_action: tuple[float, ...] = ()
    amplitude: tuple[float, float] = (0.8, 1.0)  # fraction of the open->closed travel
    # Fractions of a cycle spent open, closing, closed (the rest is opening), before jitter.
    # At 200 steps (3 cycles of 1.33 s) that is 30 steps open, enough for the fingers to
    # come fully to rest (~20 steps after the open command) before the next grasp.
    fractions: tuple[float, float, float] = (0.45, 0.15, 0.25)
    jitter: float = 0.06  # uniform jitter of each phase boundary, fraction of a cycle


def _cycle_boundaries(rng, cfg: GraspConfig):
    """Phase boundaries [num_cycles, 4] (open end, closing end, closed end, cycle end)."""
    length = cfg.episode_length / cfg.num_cycles
    fr = jnp.cumsum(jnp.asarray(cfg.fractions + (1.0 - sum(cfg.fractions),)))
    jit = jax.random.uniform(rng, (cfg.num_cycles, 3), minval=-cfg.jitter, maxval=cfg.jitter)
    inner = jnp.sort(jnp.clip(fr[:3] + jit, 0.05, 0.95), axis=-1)
    b = jnp.concatenate([inner, jnp.ones((cfg.num_cycles, 1))], axis=-1) * length
    return b


def make_grasp_policy(cfg: GraspConfig) -> Policy:
    if len(cfg.open_action) != len(cfg.closed_action) or not cfg.open_action:
        raise ValueError("GraspConfig needs open_action and closed_action of the same length")
    u_open = jnp.asarray(cfg.open_action, jnp.float32)
    u_closed = jnp.asarray(cfg.closed_action, jnp.float32)

    def init(rng):
        k_b, k_a = jax.random.split(rng)
        bounds = _cycle_boundaries(k_b, cfg)
        amp = jax.random.uniform(
            k_a, (cfg.num_cycles, u_open.shape[0]), minval=cfg.amplitude[0], maxval=cfg.amplitude[1]
        )
        return {"bounds": bounds, "amp": amp}

    def act(pstate, t):
        c, tc = grasp_cycle(t, cfg)
        b = pstate["bounds"][c]
        g = grasp_closure(tc, b)
        u = u_open + g * pstate["amp"][c] * (u_closed - u_open)
        return pstate, jnp.clip(u, -1.0, 1.0)

    return Policy(init, act)


def grasp_cycle(t, cfg: GraspConfig):
    """(cycle index, step within that cycle) of episode step ``t``."""
    length = cfg.episode_length / cfg.num_cycles
    c = jnp.clip((t // length).astype(jnp.int32), 0, cfg.num_cycles - 1)
    return c, t - c * length


def commanded_phases(cfg: GraspConfig, rng: jax.Array) -> jax.Array:
    """Phase index into ``PHASES`` [T] the grasp policy drawn from ``rng`` commands."""
    bounds = make_grasp_policy(cfg).init(rng)["bounds"]
    c, tc = grasp_cycle(jnp.arange(cfg.episode_length, dtype=jnp.float32), cfg)
    return jax.vmap(grasp_phase)(tc, bounds[c])


def grasp_closure(t, b):
    """Closure in [0, 1] at cycle step ``t`` given boundaries ``b`` = (b1, b2, b3, end)."""
    ramp = lambda x: 0.5 - 0.5 * jnp.cos(jnp.pi * jnp.clip(x, 0.0, 1.0))  # noqa: E731
    closing = ramp((t - b[0]) / jnp.maximum(b[1] - b[0], 1.0))
    opening = 1.0 - ramp((t - b[2]) / jnp.maximum(b[3] - b[2], 1.0))
    return jnp.where(t < b[2], closing, opening)


def grasp_phase(t, b):
    """Phase index into ``PHASES`` at cycle step ``t`` given boundaries ``b``."""
    return jnp.searchsorted(b[:3], t, side="right")


def make_indnoise_policy(action_size: int, sd: float = 0.2) -> Policy:
    def init(rng):
        return rng

    def act(rng, t):
        del t
        rng, k = jax.random.split(rng)
        return rng, jnp.clip(sd * jax.random.normal(k, (action_size,)), -1.0, 1.0)

    return Policy(init, act)


def make_cornoise_policy(action_size: int, damping: float = 0.2, sd: float = 0.2) -> Policy:
    def init(rng):
        return (rng, jnp.zeros(action_size))

    def act(pstate, t):
        del t
        rng, u = pstate
        rng, k = jax.random.split(rng)
        u = u - damping * u + sd * jax.random.normal(k, (action_size,))
        # The OU state itself is unclipped so clipping does not bias its dynamics.
        return (rng, u), jnp.clip(u, -1.0, 1.0)

    return Policy(init, act)


def actions(policy: Policy, rng: jax.Array, episode_length: int) -> jax.Array:
    """The policy's action sequence [T, A] for one episode (one ``lax.scan``)."""
    pstate = policy.init(rng)

    def body(ps, t):
        return policy.act(ps, t)

    _, us = jax.lax.scan(body, pstate, jnp.arange(episode_length, dtype=jnp.float32))
    return us


def hand_grasp_config(
    env, episode_length: int, num_cycles: int = 3, mcp: float = 1.3, wrist_flex: float = 0.25
) -> GraspConfig:
    """Grasp poses for the MPL hand, in actuator units mapped to normalised actions."""
    lo, hi = np.asarray(env._ctrl_lo), np.asarray(env._ctrl_hi)
    open_ctrl = np.zeros_like(lo)
    closed_ctrl = np.array(
        [
            0.0,
            0.0,
            wrist_flex,  # wrist: pronation, deviation, slight flexion towards the table
            1.45,
            0.55,
            0.55,
            0.5,  # thumb: abduct under the palm, then flex
            0.05,
            mcp,
            mcp,
            mcp,
            0.1,
            mcp,
        ],  # index abd, index, middle, ring MCP, pinky abd, pinky MCP
        np.float32,
    )
    to_u = lambda c: tuple(float(v) for v in np.clip(2 * (c - lo) / (hi - lo) - 1, -1, 1))  # noqa: E731
    return GraspConfig(
        episode_length=episode_length,
        num_cycles=num_cycles,
        open_action=to_u(open_ctrl),
        closed_action=to_u(closed_ctrl),
    )


@functools.lru_cache(maxsize=32)
def make_policy(name: str, env, episode_length: int, num_cycles: int = 3) -> Policy:
    """``grasp`` | ``indnoise`` | ``cornoise`` for ``env``; ``num_cycles``: grasp-release
    cycles per episode of the MPL hand's grasp (fewer cycles: longer gaps between grasps).

    Cached: the same arguments give the same ``Policy`` object, so the jitted functions that
    take it as a static argument (``collect.draw_episodes``) compile once, not per chunk."""
    if name == "grasp" and env.name == "shadow_turntable":
        return make_shadow_grasp_policy(shadow_grasp_config(env))
    if name == "grasp":
        return make_grasp_policy(hand_grasp_config(env, episode_length, num_cycles))
    if name == "indnoise":
        return make_indnoise_policy(env.action_size)
    if name == "cornoise":
        return make_cornoise_policy(env.action_size)
    raise ValueError(f"unknown policy {name!r}; expected grasp, indnoise or cornoise")


# Control ranges (lo, hi) per actuator group, radians; J0 is J1 + J2 of a finger.
_FINGER_GRASPED = {"J3": (0.85, 1.35), "J0": (1.1, 2.3)}
_FINGER_RELEASED = {"J3": (0.0, 0.4), "J0": (0.0, 0.6)}
GRASPED = {
    "WRJ2": (-0.1, 0.1),
    "WRJ1": (0.0, 0.3),
    "THJ5": (0.3, 0.7),
    "THJ4": (0.8, 1.2),
    "THJ3": (-0.1, 0.1),
    "THJ2": (0.2, 0.6),
    "THJ1": (0.4, 0.9),
    "FFJ4": (0.0, 0.15),
    "MFJ4": (-0.02, 0.02),
    "RFJ4": (-0.08, 0.0),
    "LFJ5": (0.0, 0.12),
    "LFJ4": (-0.12, -0.06),
}
RELEASED = {
    "WRJ2": (-0.1, 0.1),
    "WRJ1": (-0.1, 0.1),
    "THJ5": (-0.3, 0.1),
    "THJ4": (0.0, 0.3),
    "THJ3": (-0.1, 0.1),
    "THJ2": (-0.2, 0.2),
    "THJ1": (0.0, 0.3),
    "FFJ4": (0.0, 0.15),
    "MFJ4": (-0.02, 0.02),
    "RFJ4": (-0.08, 0.0),
    "LFJ5": (0.0, 0.06),
    "LFJ4": (-0.12, -0.06),
}
for _f in ("FF", "MF", "RF", "LF"):
    for _j in ("J3", "J0"):
        GRASPED[_f + _j] = _FINGER_GRASPED[_j]
        RELEASED[_f + _j] = _FINGER_RELEASED[_j]


@dataclasses.dataclass(frozen=True)
class ShadowGraspConfig:
    """Normalised pose bounds [A] and timing of the rig's grasps."""

    rest_action: tuple[float, ...]
    grasped_lo: tuple[float, ...]
    grasped_hi: tuple[float, ...]
    released_lo: tuple[float, ...]
    released_hi: tuple[float, ...]
    num_cycles: int = 2
    interp_steps: int = 20

    @property
    def episode_length(self) -> int:
        """Frames that hold every cycle: the reset frame plus 2 interpolations per cycle."""
        return 1 + 2 * self.num_cycles * self.interp_steps


def shadow_grasp_config(env, num_cycles: int = 2, interp_steps: int = 20) -> ShadowGraspConfig:
    """The grasp distributions of ``GRASPED`` and ``RELEASED`` in ``env``'s normalised actions."""

    def bounds(table):
        lo = np.array([table[a][0] for a in SHADOW_ACTUATORS], np.float32)
        hi = np.array([table[a][1] for a in SHADOW_ACTUATORS], np.float32)
        return _tup(env.ctrl_to_action(np, lo)), _tup(env.ctrl_to_action(np, hi))

    (g_lo, g_hi), (r_lo, r_hi) = bounds(GRASPED), bounds(RELEASED)
    if num_cycles < 1 or interp_steps < 1:
        raise ValueError(
            f"shadow grasp: num_cycles and interp_steps must be >= 1, got {num_cycles}, {interp_steps}"
        )
    return ShadowGraspConfig(
        _tup(env.initial_action), g_lo, g_hi, r_lo, r_hi, num_cycles, interp_steps
    )


def _tup(x) -> tuple[float, ...]:
    return tuple(float(v) for v in np.asarray(x))


def make_shadow_grasp_policy(cfg: ShadowGraspConfig) -> Policy:
    rest = jnp.asarray(cfg.rest_action, jnp.float32)
    g_lo, g_hi = jnp.asarray(cfg.grasped_lo), jnp.asarray(cfg.grasped_hi)
    r_lo, r_hi = jnp.asarray(cfg.released_lo), jnp.asarray(cfg.released_hi)
    n, steps = cfg.num_cycles, cfg.interp_steps

    def draw(rng, lo, hi):
        k_c, k_e = jax.random.split(rng)
        c = jax.random.uniform(k_c, (n, 1))
        e = jax.random.uniform(k_e, (n, lo.shape[0]))
        return lo + (hi - lo) * (c + e) / 2

    def init(rng):
        """Keyframes [2 * num_cycles + 1, A]: rest, then (grasped, released) per cycle."""
        k_g, k_r = jax.random.split(rng)
        grasped, released = draw(k_g, g_lo, g_hi), draw(k_r, r_lo, r_hi)
        cycles = jnp.stack([grasped, released], 1).reshape(2 * n, -1)
        return jnp.concatenate([rest[None], cycles])

    def act(keys, t):
        j = jnp.clip((t // steps).astype(jnp.int32), 0, 2 * n - 1)
        frac = jnp.clip((t - j * steps + 1) / steps, 0.0, 1.0)
        return keys, jnp.clip(keys[j] + frac * (keys[j + 1] - keys[j]), -1.0, 1.0)

    return Policy(init, act)
