"""The compiled training program: N overshooting steps of S seeds in one jitted call.

One step (``step_fn``): overshoot loss -> grads -> optional global-norm clip -> Adam.
A chunk (``make_chunk``) is ``lax.scan`` over N steps of that step ``vmap``ped over a
leading seed axis, with the training data resident on the device and each batch drawn
inside the scan from the seed's data key, so the host is not involved between steps:

  TrainState   every leaf has a leading seed axis ``[S, ...]``
  TrainData    observations ``[S, N_max, T, D]`` (per-seed data, padded) or ``[N, T, D]``
               (one dataset for every seed), actions likewise, ``num_episodes [S]``

Data order, per seed: epoch e visits the seed's ``n`` training episodes in the order
``seeds.episode_order(fold_in(rng, e), n, N_max)``, ``batch_size`` at a time (sorted
within a batch), dropping the remainder. It depends on the seed's key and ``n`` only, so a
seed trained beside others follows the order it follows alone, and so do its params
(bitwise on CPU: ``tests/test_train.py``).

Seed batching: ``"vmap"`` (the default: one batched program, S times the work per kernel
launch, which is what makes seeds cheap on a GPU) or ``"map"`` (``lax.map``: seeds one
after another inside the call). Both run the same per-seed step. With ``"map"`` seed s
ends bitwise where it ends alone. With ``"vmap"`` it ends bitwise where it ends beside any
other seeds (S >= 2), but alone (S = 1) XLA compiles the unbatched program, whose
reductions round differently in the last bits (measured: 6e-8 after 8 tiny-model steps).

Data parallel (``sharding.py``): with a mesh of several devices the state and data are
replicated and each drawn batch is split over the ``"data"`` axis; the loss is one mean
over the whole batch, so XLA all-reduces partial sums and the gradient is the global one.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import flax
import jax
import jax.numpy as jnp
import optax
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from preco_jax import sharding
from preco_jax.config import PreCoConfig
from preco_jax.model.overshoot import make_overshoot
from preco_jax.model.preco import Params, PreCo
from preco_jax.training import seeds as seeds_lib


@flax.struct.dataclass
class TrainState:
    """Everything that decides the rest of a run (checkpointed). Unstacked leaves are
    shown; in ``train`` every leaf has a leading seed axis ``[S]``."""

    params: Any
    opt_state: Any
    step: jax.Array  # int32 []
    rng: jax.Array  # uint32 [2], the data-order key
    epoch: jax.Array  # int32 []
    position: jax.Array  # int32 [], next episode index within the epoch's order


class TrainData(NamedTuple):
    """Training episodes on the device; see the module docstring for the shapes."""

    observations: jax.Array
    actions: jax.Array
    num_episodes: jax.Array  # int32 [S]


def make_optimizer(config: PreCoConfig) -> optax.GradientTransformation:
    """Adam at ``adam_learning_rate``, after a global-norm clip if ``grad_clip_norm``."""
    adam = optax.adam(config.adam_learning_rate)
    if config.grad_clip_norm is None:
        return adam
    return optax.chain(optax.clip_by_global_norm(config.grad_clip_norm), adam)


# fold_in constant of the overshoot-subsampling stream of a seed's ``state.rng``; the data
# order folds in the epoch (small integers), so the two streams never share a key.
OVERSHOOT_STREAM = 2**31 - 1


def step_fn(preco: PreCo, loss: Callable | None = None) -> Callable:
    """The unjitted one-seed step ``(state, xs [B,T,D], us [B,T,A]) -> (state, metrics)``;
    metrics: ``loss []``, ``grad_norm []``, ``nll_per_horizon [K]``. ``loss(params, xs, us,
    rng) -> (loss, metrics)``: the overshooting loss (``make_overshoot``) unless given, e.g.
    the naive reference of ``bench_train``.

    With ``config.overshoot_starts`` the loss subsamples starts with the key
    ``fold_in(fold_in(state.rng, OVERSHOOT_STREAM), state.step)``: a fresh draw each step,
    the same draws for every run of one seed. Otherwise no key is made and the step is the
    paper's.
    """
    loss_fn = make_overshoot(preco).loss if loss is None else loss
    optimizer = make_optimizer(preco.config)
    subsample = preco.config.overshoot_starts is not None

    def step(state: TrainState, xs, us):
        rng = None
        if subsample:
            if not hasattr(state, "rng"):  # e.g. the active learner's LearnerState
                raise ValueError(
                    f"overshoot_starts needs a state with an rng key; {type(state).__name__} has none"
                )
            stream = jax.random.fold_in(state.rng, OVERSHOOT_STREAM)
            rng = jax.random.fold_in(stream, state.step)
        (value, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            state.params, xs, us, rng
        )
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        out = {
            "loss": value,
            "grad_norm": optax.tree.norm(grads),
            "nll_per_horizon": metrics["nll_per_horizon"],
        }
        return state.replace(params=params, opt_state=opt_state, step=state.step + 1), out

    return step


def donate_state() -> tuple[int, ...]:
    """Donate the state's buffers except on CPU, where XLA cannot reuse them."""
    return () if jax.default_backend() == "cpu" else (0,)


@functools.lru_cache(maxsize=8)
def make_train_step(
    preco: PreCo, loss: Callable | None = None
) -> Callable[[TrainState, jax.Array, jax.Array], Any]:
    """The jitted one-seed step ``(state, xs [B,T,D], us [B,T,A]) -> (state, metrics)``
    (``loss``: as ``step_fn``), for benchmarks and checks of the step itself (``train``
    runs ``make_chunk``)."""
    return jax.jit(step_fn(preco, loss), donate_argnums=donate_state())


@functools.lru_cache(maxsize=8)
def make_sharded_train_step(preco: PreCo, mesh: Mesh) -> Callable:
    """``make_train_step(preco)`` with the batch split over ``mesh`` and the state
    replicated (the scaling benchmark's unit of work)."""
    rep, batch = sharding.replicated(mesh), sharding.batch_sharding(mesh)
    return jax.jit(
        step_fn(preco),
        in_shardings=(rep, batch, batch),
        out_shardings=(rep, rep),
        donate_argnums=donate_state(),
    )


@functools.lru_cache(maxsize=8)
def jitted_init(preco: PreCo) -> Callable[..., Params]:
    """``jax.jit(preco.init)``, compiled once per model object."""
    return jax.jit(preco.init)


def init_keys(seed: int) -> tuple[jax.Array, jax.Array]:
    """``(init key, data-order key)`` of a seed: every lane of seed s starts from these."""
    k_init, k_data = jax.random.split(jax.random.PRNGKey(seed))
    return k_init, k_data


def init_state(
    preco: PreCo, seed: int, normalizer: dict[str, Any], params: Params | None = None
) -> TrainState:
    """One seed's state of step 0: params from ``PRNGKey(seed)`` with ``normalizer`` (as
    from ``compute_normalizer`` on that seed's training split), fresh Adam moments, the data
    key and cursor at the start. ``seeds.stack`` a list of these for ``make_chunk``.
    ``params`` replaces the initial params (a lane built from another model's init,
    ``lanes.py``); the data key is still the seed's."""
    k_init, k_data = init_keys(seed)
    if params is None:
        params = jitted_init(preco)(k_init, normalizer)
    zero = jnp.asarray(0, jnp.int32)
    opt_state = make_optimizer(preco.config).init(params)
    return TrainState(
        params=params, opt_state=opt_state, step=zero, rng=k_data, epoch=zero, position=zero
    )


def state_template(preco: PreCo, num_seeds: int) -> TrainState:
    """Shapes and dtypes of an S-seed ``TrainState`` (to restore a checkpoint into)."""
    params = jax.eval_shape(preco.init, jax.random.PRNGKey(0))
    opt_state = jax.eval_shape(make_optimizer(preco.config).init, params)
    one = TrainState(
        params,
        opt_state,
        jax.ShapeDtypeStruct((), jnp.int32),
        jax.ShapeDtypeStruct((2,), jnp.uint32),
        jax.ShapeDtypeStruct((), jnp.int32),
        jax.ShapeDtypeStruct((), jnp.int32),
    )
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct((num_seeds, *x.shape), x.dtype), one)


def next_batch(rng, epoch, position, num_episodes, num_max: int, batch_size: int):
    """One seed's next batch: ``(idx [batch_size] int32, epoch, position)`` after it.

    Traceable (``num_episodes``, the cursor and ``rng`` may be traced); ``num_max`` is the
    padded episode axis. Needs ``num_episodes >= batch_size`` (``train`` checks it).
    """
    wrap = position + batch_size > num_episodes
    epoch = jnp.where(wrap, epoch + 1, epoch)
    position = jnp.where(wrap, 0, position)
    order = seeds_lib.episode_order(jax.random.fold_in(rng, epoch), num_episodes, num_max)
    idx = jnp.sort(jax.lax.dynamic_slice(order, (position,), (batch_size,)))
    return idx, epoch, position + batch_size


SEED_BATCHING = ("vmap", "map")

BatchTransform = Callable[[jax.Array, jax.Array, jax.Array], tuple[jax.Array, jax.Array]]


@functools.lru_cache(maxsize=16)
def make_chunk(
    preco: PreCo,
    num_steps: int,
    shared_data: bool,
    mesh: Mesh,
    batch_transform: BatchTransform | None = None,
    seed_batching: str = "vmap",
) -> Callable[[TrainState, TrainData], tuple[TrainState, dict[str, jax.Array]]]:
    """The jitted ``chunk(state, data) -> (state, metrics)``: ``num_steps`` steps of every seed.

    ``state``: a ``TrainState`` stacked ``[S, ...]``; ``data``: ``TrainData`` (per-seed or
    ``shared_data``). Metrics per step and seed: ``loss [N, S]``, ``grad_norm [N, S]``,
    ``nll_per_horizon [N, S, K]``. State and data are replicated over ``mesh``; each batch
    is split over its devices (``batch_size`` must divide their count).
    ``batch_transform(step [], xs, us) -> (xs, us)``, traced, alters a seed's batch before
    its step (fault injection in tests). ``seed_batching``: one of ``SEED_BATCHING``.
    Cached per arguments: each chunk length compiles once.
    """
    if seed_batching not in SEED_BATCHING:
        raise ValueError(f"seed_batching must be one of {SEED_BATCHING}, got {seed_batching!r}")
    one_step = step_fn(preco)
    batch_size = preco.config.batch_size
    batch_split = NamedSharding(mesh, P(sharding.AXIS))

    def seed_step(state: TrainState, obs, act, num_episodes):
        idx, epoch, position = next_batch(
            state.rng, state.epoch, state.position, num_episodes, obs.shape[0], batch_size
        )
        xs = jax.lax.with_sharding_constraint(obs[idx], batch_split)
        us = jax.lax.with_sharding_constraint(act[idx], batch_split)
        if batch_transform is not None:
            xs, us = batch_transform(state.step, xs, us)
        state, out = one_step(state, xs, us)
        return state.replace(epoch=epoch, position=position), out

    def all_seeds(state: TrainState, data: TrainData):
        if seed_batching == "vmap":
            axes = None if shared_data else 0
            return jax.vmap(seed_step, in_axes=(0, axes, axes, 0))(
                state, data.observations, data.actions, data.num_episodes
            )
        if shared_data:
            return jax.lax.map(
                lambda a: seed_step(a[0], data.observations, data.actions, a[1]),
                (state, data.num_episodes),
            )
        return jax.lax.map(lambda a: seed_step(*a), (state, *data))

    def chunk(state: TrainState, data: TrainData):
        def body(st, _):
            return all_seeds(st, data)

        return jax.lax.scan(body, state, None, length=num_steps)

    rep = sharding.replicated(mesh)
    return jax.jit(
        chunk, in_shardings=(rep, rep), out_shardings=(rep, rep), donate_argnums=donate_state()
    )
