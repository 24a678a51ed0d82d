"""Model predictive control by projected-Adam shooting (paper Section 5, eq. (1)).

Notation: ``T`` planning horizon, ``A`` action size, ``h`` a hidden state (any pytree,
e.g. the PreCo model's flat ``[S]`` vector), ``u_t`` the action at planning step ``t``
(0-based here: ``u[0]`` is the paper's ``u_1``, the action executed next), ``u_prev`` the
last action actually executed on the system.

Each call of ``plan`` solves

    min_{u[0:T]}  sum_{t=0}^{T-1} C(h_{t+1}, u_t)
    s.t.  h_0 = h_init,  h_{t+1} = Pred(h_t, u_t),
          ||u_t||_inf <= box,  ||u_t - u_{t-1}||_inf <= slew,  u_{-1} := u_prev,

by shooting: the predictor is unrolled over the horizon with ``lax.scan``, the total cost is
differentiated w.r.t. the whole control sequence, an optax Adam step is taken and the
result is projected back onto the feasible set (``project``); this repeats for a fixed
number of iterations inside a second ``lax.scan``. The cost of step ``t`` is charged on the
state that action produces, ``C(h_{t+1}, u_t)``: ``h_0`` is the corrected state the latest
observation already explains, so no control can change what the decoder says about it.

Params are explicit: ``dynamics(params, h, u) -> h_next`` and ``cost(params, h, u) ->
scalar`` receive the model weights as an argument of ``plan``, so an actor can swap in new
weights from the learner without recompiling. ``plan`` is unbatched and pure; batch it with
``plan_batch`` (= ``jax.vmap(plan, in_axes=(None, 0, 0))``, weights shared) and compile at the
outermost loop, e.g. ``jax.jit(planner.plan_batch)`` or inside a jitted closed-loop
``lax.scan`` over control steps. The receding-horizon step between two calls is

    state, result = planner.plan(params, state, h)     # solve from the corrected h
    u = result.controls[0]                             # (+ exploration noise, then
    state = planner.shift(state, u)                    #  project(u[None], u_prev)[0])

``shift`` warm-starts the next solve from the previous solution moved one step forward (last
action repeated) and records ``u`` as the executed action. The matching hidden states need
not be stored: the first iteration of the next call re-unrolls them from the new corrected
``h_init`` (if that equals the predicted ``h_1`` they are exactly the old ``h_{2:T}``).

Non-finite input. Inside ``jit`` nothing can raise, and one NaN would spread through the
projection's scan and Adam's moments into the rest of the plan and every later one. So
``plan`` repairs what it can and reports what it did (``PlanResult.repaired``,
``finite_state``, ``skipped``): non-finite entries of the warm start (``controls``,
``u_prev``) are replaced by 0 before projecting, and an Adam step whose gradient is not
finite (always so when ``h_init`` is not finite) is skipped, so the returned controls are
always finite and feasible. With a non-finite ``h_init`` the plan is the repaired warm
start and its ``costs`` are NaN. Python callers refuse non-finite inputs up front with
``check_finite``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax

Array = jax.Array
Params = Any
HiddenState = Any
Dynamics = Callable[[Params, HiddenState, Array], HiddenState]
Cost = Callable[[Params, HiddenState, Array], Array]


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """Static planner settings (hashable: each distinct value compiles its own program).

    Attributes:
      horizon: T, planned steps per solve.
      action_size: A.
      iterations: projected Adam steps per solve.
      learning_rate: Adam step size (controls live in [-box, box]).
      box: bound on ``|u_t|`` per coordinate.
      slew: bound on ``|u_t - u_{t-1}|`` per coordinate, ``u_{-1}`` the executed action.
      reset_optimizer: if True every ``plan`` call starts Adam's moments afresh; if False
        the moments are carried over and shifted with the controls by ``shift``.
    """

    horizon: int = 100
    action_size: int = 13
    iterations: int = 20
    learning_rate: float = 0.1
    box: float = 1.0
    slew: float = 0.1
    reset_optimizer: bool = True

    def __post_init__(self):
        if self.horizon < 1 or self.action_size < 1 or self.iterations < 0:
            raise ValueError(f"need horizon, action_size >= 1 and iterations >= 0: {self}")
        if not (self.learning_rate > 0 and self.box > 0 and self.slew >= 0):
            raise ValueError(f"need learning_rate > 0, box > 0 and slew >= 0: {self}")


class PlannerState(NamedTuple):
    """What one solve hands to the next (per environment).

    controls: [T, A] the current (feasible) nominal plan, warm start of the next solve.
    opt_state: optax Adam state for ``controls`` (moments [T, A], step count).
    u_prev: [A] the last action executed on the system (slew anchor of ``controls[0]``).
    """

    controls: Array
    opt_state: optax.OptState
    u_prev: Array


class PlanResult(NamedTuple):
    """Output of one solve.

    controls: [T, A] the optimised feasible plan; ``controls[0]`` is to be executed.
    hidden_states: pytree of [T, ...], ``h_1 .. h_T`` predicted under ``controls``.
    costs: [T] per-step cost ``C(h_{t+1}, u_t)`` of ``controls``.
    objective: [iterations + 1] total cost of the iterate before each Adam step, then of the
      returned plan (``objective[0]`` is the warm start, ``objective[-1] == costs.sum()``).
    repaired: [] int32, non-finite warm-start entries (``controls`` and ``u_prev``) that
      were replaced by 0 before solving; 0 for finite input.
    finite_state: [] bool, ``h_init`` was finite (if not, the plan is the warm start).
    skipped: [] int32, Adam steps skipped because the gradient was not finite.
    """

    controls: Array
    hidden_states: HiddenState
    costs: Array
    objective: Array
    repaired: Array
    finite_state: Array
    skipped: Array


class Planner(NamedTuple):
    """Pure functions of the planner; see the module docstring for the control loop.

    init(u_prev [A]) -> PlannerState holding still at ``u_prev`` (clipped into the box).
    plan(params, state, h_init) -> (PlannerState, PlanResult), unbatched.
    plan_batch(params, states, h_inits) -> same with a leading batch axis, shared params.
    shift(state, u_executed [A]) -> PlannerState warm start for the next control step.
    rollout(params, h_init, controls [T, A]) -> (hidden_states [T, ...], costs [T]).
    """

    init: Callable[[Array], PlannerState]
    plan: Callable[[Params, PlannerState, HiddenState], tuple[PlannerState, PlanResult]]
    plan_batch: Callable[[Params, PlannerState, HiddenState], tuple[PlannerState, PlanResult]]
    shift: Callable[[PlannerState, Array], PlannerState]
    rollout: Callable[[Params, HiddenState, Array], tuple[HiddenState, Array]]


def project(u: Array, u_prev: Array, box: float = 1.0, slew: float = 0.1) -> Array:
    """Maps a control sequence onto the box and slew-rate constraints of eq. (1).

    Sequential clipping forward in time, ``u_{-1} := clip(u_prev, -box, box)``:

        u_t <- clip(u_t, lo_t, hi_t),  lo_t = max(u_{t-1} - slew, -box),
                                       hi_t = min(u_{t-1} + slew,  box),

    using the already projected ``u_{t-1}``. Always feasible (box, slew >= 0): by induction
    ``|u_{t-1}| <= box``, so ``u_{t-1} - slew <= u_{t-1} <= box`` and ``-box <= u_{t-1} <=
    u_{t-1} + slew``, hence ``lo_t <= hi_t`` and the clip lands in ``[lo_t, hi_t] =
    [u_{t-1} - slew, u_{t-1} + slew] ∩ [-box, box]``, which satisfies both constraints and
    keeps ``|u_t| <= box`` for the next step. A feasible input is returned unchanged, since
    every ``u_t`` already lies in its interval. (In floating point ``u_{t-1} +- slew`` is
    rounded, so the slew bound holds to within one rounding of ``u_{t-1} + slew``.)

    This is not the Euclidean projection onto the feasible set (that is a QP coupling all
    time steps, e.g. a huge first step is clipped at ``t = 0`` and the tail is then dragged
    along instead of meeting halfway). It is used because it is O(T A), exact on feasible
    points, differentiable almost everywhere and a plain ``lax.scan``. If ``u_prev`` itself
    lies outside the box it is clipped into the box first (else no feasible ``u_0`` might
    exist).

    Args:
      u: [T, A] controls.
      u_prev: [A] last executed action.
      box: bound on ``|u_t|`` (scalar or [A]).
      slew: bound on ``|u_t - u_{t-1}|`` (scalar or [A]).

    Returns:
      [T, A] feasible controls.
    """
    chex.assert_rank(u, 2)
    chex.assert_shape(u_prev, u.shape[1:])

    def step(u_tm1, u_t):
        lo = jnp.maximum(u_tm1 - slew, -box)
        hi = jnp.minimum(u_tm1 + slew, box)
        u_t = jnp.clip(u_t, lo, hi)
        return u_t, u_t

    u_m1 = jnp.clip(u_prev.astype(u.dtype), -box, box)
    _, u_proj = jax.lax.scan(step, u_m1, u)
    return u_proj


def check_finite(tree: Any, what: str) -> None:
    """Raises ValueError naming ``what`` (and the leaf) if ``tree`` holds NaN or inf.

    For Python callers of the planner or closed loop (host check, outside ``jit``)."""
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        arr = np.asarray(leaf)
        if np.issubdtype(arr.dtype, np.inexact) and not np.all(np.isfinite(arr)):
            bad = int(arr.size - np.isfinite(arr).sum())
            raise ValueError(
                f"{what}{jax.tree_util.keystr(path)}: {bad} non-finite value(s) of {arr.size}"
            )


def _all_finite(tree: Any) -> Array:
    leaves = jax.tree.leaves(tree)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))


def _repair(x: Array) -> tuple[Array, Array]:
    """``x`` with non-finite entries replaced by 0, and their count."""
    ok = jnp.isfinite(x)
    return jnp.where(ok, x, jnp.zeros_like(x)), jnp.sum(~ok).astype(jnp.int32)


def _shift_time(x: Array) -> Array:
    """[T, ...] -> [T, ...]: drops the first step and repeats the last."""
    return jnp.concatenate([x[1:], x[-1:]], axis=0)


def make_planner(config: PlannerConfig, dynamics: Dynamics, cost: Cost) -> Planner:
    """Builds the projected-Adam shooting MPC solver.

    Args:
      config: static settings.
      dynamics: ``(params, h, u [A]) -> h_next``, the predictor ``Pred``; ``h`` any pytree
        whose structure and shapes are preserved.
      cost: ``(params, h, u [A]) -> scalar`` per-step cost ``C`` (see ``objectives``).

    Returns:
      Planner of pure functions.
    """
    horizon, action_size = config.horizon, config.action_size
    optimizer = optax.adam(config.learning_rate)

    def _project(u, u_prev):
        return project(u, u_prev, config.box, config.slew)

    def rollout(params, h_init, controls):
        chex.assert_shape(controls, (horizon, action_size))

        def step(h_t, u_t):
            h_tp1 = dynamics(params, h_t, u_t)
            return h_tp1, (h_tp1, cost(params, h_tp1, u_t))

        _, (hidden_states, costs) = jax.lax.scan(step, h_init, controls)
        return hidden_states, costs

    def total_cost(controls, params, h_init):
        _, costs = rollout(params, h_init, controls)
        return jnp.sum(costs)

    value_and_grad = jax.value_and_grad(total_cost)

    def init(u_prev):
        chex.assert_shape(u_prev, (action_size,))
        u_prev = jnp.clip(jnp.asarray(u_prev, jnp.float32), -config.box, config.box)
        controls = jnp.broadcast_to(u_prev, (horizon, action_size))
        return PlannerState(controls, optimizer.init(controls), u_prev)

    def plan(params, state, h_init):
        chex.assert_shape(state.controls, (horizon, action_size))
        chex.assert_shape(state.u_prev, (action_size,))
        warm, bad_controls = _repair(state.controls)
        u_prev, bad_prev = _repair(state.u_prev)
        finite_state = _all_finite(h_init)
        controls = _project(warm, u_prev)
        opt_state = optimizer.init(controls) if config.reset_optimizer else state.opt_state
        if not config.reset_optimizer:  # carried moments may hold what the controls held
            opt_state = jax.tree.map(lambda x: _repair(x)[0], opt_state)

        def iteration(carry, _):
            u, opt = carry
            value, grad = value_and_grad(u, params, h_init)
            updates, new_opt = optimizer.update(grad, opt, u)
            new_u = _project(optax.apply_updates(u, updates), u_prev)
            ok = finite_state & jnp.all(jnp.isfinite(grad))
            u, opt = jax.tree.map(lambda a, b: jnp.where(ok, a, b), (new_u, new_opt), (u, opt))
            return (u, opt), (value, ~ok)

        (controls, opt_state), (objective, skipped) = jax.lax.scan(
            iteration, (controls, opt_state), None, length=config.iterations
        )
        hidden_states, costs = rollout(params, h_init, controls)
        objective = jnp.concatenate([objective, jnp.sum(costs)[None]])
        new_state = PlannerState(controls, opt_state, u_prev)
        result = PlanResult(
            controls,
            hidden_states,
            costs,
            objective,
            repaired=bad_controls + bad_prev,
            finite_state=finite_state,
            skipped=jnp.sum(skipped).astype(jnp.int32),
        )
        return new_state, result

    plan_batch = jax.vmap(plan, in_axes=(None, 0, 0))

    def shift(state, u_executed):
        chex.assert_shape(u_executed, (action_size,))

        def shift_leaf(x):
            return _shift_time(x) if x.shape == (horizon, action_size) else x

        opt_state = jax.tree.map(shift_leaf, state.opt_state)
        u_executed = jnp.asarray(u_executed, state.controls.dtype)
        return PlannerState(_shift_time(state.controls), opt_state, u_executed)

    return Planner(init, plan, plan_batch, shift, rollout)
