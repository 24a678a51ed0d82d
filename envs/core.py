"""What every MJX environment here shares (MuJoCo Playground's ``MjxEnv`` / ``State``
split): the state pytree, pure ``reset`` / ``step`` with the control held over
``config.substeps`` physics steps, and config overrides routed into nested dataclasses.

An environment subclasses ``MjxEnv`` and supplies its model and hidden label: ``config``
(a frozen dataclass with ``substeps``), ``action_size``, ``initial_action``,
``sample_target(rng)``, ``model_for(target) -> mjx.Model``, ``initial_qpos(xp, target)``,
``action_to_ctrl(xp, action)`` and ``observe(xp, ctrl, sensordata) -> (obs, contact)``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

with contextlib.redirect_stdout(io.StringIO()):
    # MJX prints the absence of its optional Warp backend on stdout, which would corrupt
    # the JSON that binaries print there.
    from mujoco import mjx


@struct.dataclass
class State:
    data: mjx.Data
    obs: jax.Array  # [observation_size]
    target: Any  # the environment's hidden label (a pytree: Target, Turntable)
    contact: jax.Array  # bool []
    rng: jax.Array
    step_count: jax.Array  # int32 []


class MjxEnv:
    """Pure ``reset`` / ``step`` over the hooks a subclass supplies (module docstring)."""

    def reset(self, rng: jax.Array) -> State:
        rng, k_target = jax.random.split(rng)
        return self.reset_with_target(rng, self.sample_target(k_target))

    def reset_with_target(self, rng: jax.Array, target) -> State:
        """Reset with a given (unbatched) label: the hand at rest under ``initial_action``."""
        model = self.model_for(target)
        data = mjx.make_data(model).replace(qpos=self.initial_qpos(jnp, target))
        ctrl = self.action_to_ctrl(jnp, jnp.asarray(self.initial_action))
        data = mjx.forward(model, data.replace(ctrl=ctrl.astype(data.ctrl.dtype)))
        return self._state(data, target, rng, jnp.zeros((), jnp.int32))

    def step(self, state: State, action: jax.Array) -> State:
        """One control step: ``action`` held for ``config.substeps`` physics steps."""
        model = self.model_for(state.target)
        ctrl = self.action_to_ctrl(jnp, action).astype(state.data.ctrl.dtype)

        def substep(d, _):
            return mjx.step(model, d), None

        data, _ = jax.lax.scan(
            substep, state.data.replace(ctrl=ctrl), None, length=self.config.substeps
        )
        return self._state(data, state.target, state.rng, state.step_count + 1)

    def _state(self, data, target, rng, step_count) -> State:
        obs, contact = self.observe(jnp, data.ctrl, data.sensordata)
        return State(
            data=data, obs=obs, target=target, contact=contact, rng=rng, step_count=step_count
        )


def group_slices(groups: tuple[tuple[str, int], ...]) -> dict[str, slice]:
    """``{group: slice}`` of an observation laid out as ``groups`` (name, size) in order."""
    out, start = {}, 0
    for name, n in groups:
        out[name] = slice(start, start + n)
        start += n
    return out


def with_overrides(name: str, config, overrides: dict[str, Any]):
    """``config`` (a frozen dataclass) with ``overrides`` applied: a key names a field of
    the config itself or of one of its dataclass-valued fields (``geometry``, ``target``);
    lists become tuples (frozen configs hash). An unknown key is a ValueError naming it."""
    nested = {
        f.name: getattr(config, f.name)
        for f in dataclasses.fields(config)
        if dataclasses.is_dataclass(getattr(config, f.name))
    }
    owner = {f.name: part for part, sub in nested.items() for f in dataclasses.fields(sub)}
    top_fields = {f.name for f in dataclasses.fields(config)} - set(nested)
    changes: dict[str, dict[str, Any]] = {part: {} for part in nested}
    top = {}
    for k, v in overrides.items():
        v = tuple(v) if isinstance(v, list) else v
        if k in owner:
            changes[owner[k]][k] = v
        elif k in top_fields:
            top[k] = v
        else:
            raise ValueError(f"{name}: unknown config key {k!r}")
    parts = {part: dataclasses.replace(nested[part], **c) for part, c in changes.items()}
    return dataclasses.replace(config, **parts, **top)
