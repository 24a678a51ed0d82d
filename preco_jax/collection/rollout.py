"""Batched open-loop rollouts of the MJX hand, optionally split over the local devices.

The environment side of collection: ``mjx_rollout`` vmaps one ``lax.scan`` over episodes;
``mjx_rollout_by_shape`` runs each shape class through its single-geom model (fewer contact
slots, faster than the union model); ``sharded_mjx_rollout`` splits a batch of episodes
over a mesh of devices with ``preco_jax.sharding``.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from envs.mpl_hand import MplHand
from envs.target import Target
from preco_jax import sharding


def mjx_rollout(env: MplHand, targets: Target, actions: jax.Array):
    """Open-loop MJX rollout: targets [N], actions [N, T, A] -> (obs [N, T, D], contact [N, T])."""

    def one(target, us):
        state = env.reset_with_target(jax.random.PRNGKey(0), target)

        def body(s, u):
            s2 = env.step(s, u)
            return s2, (s2.obs, s2.contact)

        _, (obs, con) = jax.lax.scan(body, state, us[:-1])
        return (
            jnp.concatenate([state.obs[None], obs]),
            jnp.concatenate([state.contact[None], con]),
        )

    return jax.vmap(one)(targets, actions)


mjx_rollout_jit = jax.jit(mjx_rollout, static_argnums=0)


def mjx_rollout_by_shape(env: MplHand, targets: Target, actions, classes: np.ndarray):
    """``mjx_rollout`` with each class's episodes run through its single-shape model.

    With several local devices each class's episodes are split over them (padded to a
    multiple of the device count, the padding dropped), so the output holds the same
    episodes in the same order whatever the device count. Only this process's devices:
    with several processes each rolls out its own episodes.

    Args:
      targets: ``Target`` pytree, leaves ``[N, ...]``; actions ``[N, T, A]``; classes ``[N]``.

    Returns:
      ``(obs [N, T, D] float32, contact [N, T] bool)`` as numpy.
    """
    devices = jax.local_devices()
    mesh = sharding.data_mesh(devices) if len(devices) > 1 else None
    obs = np.empty(actions.shape[:2] + (env.observation_size,), np.float32)
    con = np.empty(actions.shape[:2], bool)
    for k in np.unique(classes):
        idx = np.flatnonzero(classes == k)
        sub = jax.tree.map(lambda x, idx=idx: x[idx], targets)
        env_k = env.for_shape(int(k))
        if mesh is None:
            o, c = jax.device_get(mjx_rollout_jit(env_k, sub, actions[idx]))
        else:
            o, c = sharded_mjx_rollout(env_k, sub, actions[idx], mesh)
        obs[idx], con[idx] = o, c
    return obs, con


@functools.lru_cache(maxsize=8)
def _sharded_rollout_jit(rollout_fn: Callable, env: Any, mesh: Mesh) -> Callable:
    batch = sharding.batch_sharding(mesh)
    return jax.jit(
        functools.partial(rollout_fn, env), in_shardings=(batch, batch), out_shardings=batch
    )


def sharded_mjx_rollout(
    env: Any,
    targets: Any,
    actions: Any,
    mesh: Mesh | None = None,
    rollout_fn: Callable | None = None,
):
    """``mjx_rollout`` with the episodes split over ``"data"``; results on the host.

    Any ``N`` works: the episodes are padded to a multiple of the mesh's devices in this
    process by repeating the last one (a real episode, so the padding cannot go unstable
    where the data does not), and the padding is dropped from the results.

    Args:
      env: the hand (static, hashable), e.g. ``env.for_shape(k)``.
      targets: ``Target`` pytree, leaves ``[N, ...]``; actions ``[N, T, A]``.
      mesh: from ``data_mesh()`` (default).
      rollout_fn: ``(env, targets, actions) -> outputs`` vmapped over episodes (default
        ``mjx_rollout``; tests pass a cheap stand-in).

    Returns:
      ``rollout_fn``'s outputs as numpy, e.g. ``(obs [N, T, D], contact [N, T])``.
    """
    rollout_fn = mjx_rollout if rollout_fn is None else rollout_fn
    mesh = sharding.data_mesh() if mesh is None else mesh
    n = np.shape(actions)[0]
    n_local = sum(d.process_index == jax.process_index() for d in mesh.devices.flat)
    take = np.minimum(np.arange(n + (-n % n_local)), n - 1)  # 0..n-1, then n-1 repeated
    targets, actions = jax.tree.map(lambda x: x[take], (targets, actions))
    targets, actions = sharding.shard_batch((targets, actions), mesh)
    out = _sharded_rollout_jit(rollout_fn, env, mesh)(targets, actions)
    out = jax.device_get(out)  # multi-host: each process gets its addressable rows only
    return jax.tree.map(lambda x: x[:n], out)
