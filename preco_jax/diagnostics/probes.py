"""Diagnostic models and sensor baselines (paper Sections 3 and 6.2, Fig. 4).

Notation: an episode is ``xs [T, D]`` raw sensors, ``us [T, A]`` actions; ``y`` are the
hidden target properties, fixed per episode: ``shape_class`` (int, C classes), ``size
[3]`` (half extents) and ``yaw`` (radians in [-pi/2, pi/2), regressed as the continuous
``(cos 2 yaw, sin 2 yaw)`` because box and ellipsoid are symmetric under yaw + pi; the
cylinder has no yaw, so its yaw error is masked out).

Every probe maps an episode to per-timestep predictions ``logits [T, C]``, ``size [T, 3]``,
``yaw [T, 2]`` from features ``f_t`` and a per-timestep MLP head:

    diagnostic  f_t = stop_gradient(h^c_t)   frozen PreCo corrector states (filter)
                                              (``ProbeConfig.state`` may pick another part
                                              of the state, for the ablations)
    mlp         f_t = x_t                     no memory: the lower bound
    lstm        f_t = LSTM(x_{0:t})           trained end to end: the upper bound
    randlstm    f_t = LSTM(x_{0:t})           input/recurrent weights frozen at init

Params are ``{"trainable": ..., "frozen": ...}``; only ``trainable`` gets gradients and
optimizer updates, and ``frozen`` additionally passes through ``stop_gradient``. The loss
at step t is ``CE(logits_t, class) + size_weight * |size_t - size|^2 / 3 + yaw_weight *
|yaw_t - yaw|^2 / 2`` in standardised size units, but only the shape CE trains the probe's
features (its LSTM, its head's hidden layers): the size and yaw outputs are linear readouts
of those features behind a ``stop_gradient``, so with plain Adam (per-parameter, no clip)
the shape part of every probe is exactly a shape-only probe, as the paper's diagnostic is.
All probes share the optimiser (Adam, ``learning_rate``), batch size and number of steps.

Standardisation. The inputs (sensors, or the PreCo state) are standardised with a mean and
std per step group (``windows.GROUPS``: the release, rest and closed windows and the other
steps), from the training split, when the statistics given to ``init`` are ``[G, F]``
(``group_statistics``); ``[F]`` statistics standardise every step alike. Per group, a trace
that is 1e-3 of a signal's spread over the episode but all of its spread at rest reaches
the head at unit scale on the steps the probe is judged on, where a global scale would
hand Adam a feature three orders of magnitude below the rest. The group of a step comes
from the phase labels, which the hand's own commands and joints define (``windows.py``).

Training them (S seeds as one program, checkpointed) is ``probe_training.py``.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from preco_jax import data as data_lib
from preco_jax.diagnostics.windows import GROUPS, step_groups
from preco_jax.model.preco import PreCo

KINDS = ("diagnostic", "mlp", "lstm", "randlstm")
# Which PreCo state the diagnostic reads: the corrected h^c_t (the paper's) or the predicted
# h^p_t (before x_t is seen), whole ``[c, o]`` or only the LSTM cell c or output o.
PROBED_STATES = (
    "corrected",
    "predicted",
    "corrected_cell",
    "corrected_output",
    "predicted_cell",
    "predicted_output",
)


def state_dim(state_size: int, state: str) -> int:
    """Width of the probed ``state`` of a PreCo whose flat state is ``state_size``."""
    return state_size if state in ("corrected", "predicted") else state_size // 2


def select_state(h_c: jax.Array, h_p: jax.Array, state: str) -> jax.Array:
    """The probed ``state`` (``PROBED_STATES``) from ``preco.filter``'s ``(h_c, h_p)``, each
    ``[..., S]`` with ``S = 2 * hidden`` laid out ``[c, o]``; returns ``[..., state_dim]``."""
    if state not in PROBED_STATES:
        raise ValueError(f"probed state {state!r} is not one of {', '.join(PROBED_STATES)}")
    h = h_c if state.startswith("corrected") else h_p
    half = h.shape[-1] // 2
    if state.endswith("_cell"):
        return h[..., :half]
    if state.endswith("_output"):
        return h[..., half:]
    return h


@dataclasses.dataclass(frozen=True)
class ProbeConfig:
    """Static settings shared by the diagnostic and the baselines."""

    num_classes: int = 3
    hidden_size: int = 64  # LSTM size of the baselines and width of every head
    head_depth: int = 1  # hidden layers of the per-timestep head
    learning_rate: float = 1e-3
    batch_size: int = 16
    size_weight: float = 1.0
    yaw_weight: float = 1.0
    no_yaw_class: int = 1  # the cylinder: yaw is a symmetry
    scan_unroll: int = 1  # LSTM time steps per scan iteration: speed only (see PreCoConfig)
    state: str = "corrected"  # the diagnostic's PreCo state (PROBED_STATES)

    def __post_init__(self):
        if self.state not in PROBED_STATES:
            raise ValueError(f"probe state {self.state!r} is not one of {', '.join(PROBED_STATES)}")


class Probe(NamedTuple):
    """Pure functions of one probe; ``apply`` and ``loss`` are unbatched over episodes."""

    init: Callable[..., Any]
    apply: Callable[..., dict[str, jax.Array]]
    loss: Callable[..., tuple[jax.Array, dict[str, jax.Array]]]
    kind: str
    config: ProbeConfig


class _Head(nn.Module):
    hidden_size: int
    depth: int
    num_classes: int

    @nn.compact
    def __call__(self, f):
        for _ in range(self.depth):
            f = nn.relu(nn.Dense(self.hidden_size)(f))
        # Size and yaw are read off the shape's features without training them: the
        # probe's trunk and hidden layers learn from the shape CE alone (the paper's
        # diagnostic classifies the shape), and the two linear readouts are reported apart.
        g = jax.lax.stop_gradient(f)
        return {
            "logits": nn.Dense(self.num_classes)(f),
            "size": nn.Dense(3)(g),
            "yaw": nn.Dense(2)(g),
        }


class Lstm(nn.Module):
    """An LSTM over time: ``xs [T, D]`` -> hidden states ``[T, hidden_size]``."""

    hidden_size: int
    unroll: int = 1

    @nn.compact
    def __call__(self, xs):
        cell = nn.OptimizedLSTMCell(self.hidden_size)
        scan = nn.scan(
            lambda c, carry, x: c(carry, x),
            variable_broadcast="params",
            split_rngs={"params": False},
            unroll=self.unroll,
        )
        carry = cell.initialize_carry(jax.random.PRNGKey(0), xs[:1].shape)
        carry = jax.tree.map(lambda a: a[0], carry)
        _, ys = scan(cell, carry, xs)
        return ys


def standardise(f: jax.Array, mean: jax.Array, std: jax.Array, group: jax.Array | None):
    """``f [T, F]`` standardised by ``mean``, ``std``: ``[F]`` for every step, or ``[G, F]``
    per step group, indexed by ``group [T]`` (int)."""
    if mean.ndim == 1:
        return (f - mean) / std
    if group is None:
        raise ValueError("per-group standardisation needs the steps' group [T]")
    chex.assert_shape(group, f.shape[:1])
    return (f - mean[group]) / std[group]


def with_plant(params, offsets, group: int):
    """``params`` whose probe reads its input (the sensors, or the diagnostic's PreCo state)
    with ``offsets[c]`` added at the steps of step group ``group`` of every episode of class
    c (``offsets [C, F]``, raw input units): the positive control of ``sensitivity.py``."""
    plant = {"offsets": jnp.asarray(offsets, jnp.float32), "group": jnp.asarray(group, jnp.int32)}
    return {**params, "frozen": {**params["frozen"], "plant": plant}}


def planted(f: jax.Array, frozen, group, shape_class) -> jax.Array:
    """``f [T, F]`` with the planted code of ``with_plant`` added (unchanged without one)."""
    if "plant" not in frozen:
        return f
    if group is None or shape_class is None:
        raise ValueError("a planted code needs the steps' group and the episode's shape_class")
    on = (group == frozen["plant"]["group"]).astype(f.dtype)[:, None]
    return f + on * frozen["plant"]["offsets"][shape_class]


def group_statistics(values, groups, num_groups: int, chunk: int = 256):
    """Per-group mean and std ``[G, F]`` of ``values [N, T, F]`` over the steps of each group
    ``groups [N, T]`` (int in ``[0, G)``), accumulated over ``chunk`` episodes at a time in
    float64. A group without steps takes the statistics of all steps; a std below 1e-6
    becomes 1."""
    n, t, f = np.shape(values)
    if np.shape(groups) != (n, t):
        raise ValueError(
            f"group_statistics: values {np.shape(values)} and groups "
            f"{np.shape(groups)} must be [N, T, F] and [N, T]"
        )
    count = np.zeros(num_groups)
    s1, s2 = np.zeros((num_groups, f)), np.zeros((num_groups, f))
    for i in range(0, n, chunk):
        v = np.asarray(values[i : i + chunk], np.float64).reshape(-1, f)
        g = np.asarray(groups[i : i + chunk]).reshape(-1)
        count += np.bincount(g, minlength=num_groups)[:num_groups]
        for k in np.unique(g):
            s1[k] += v[g == k].sum(0)
            s2[k] += (v[g == k] ** 2).sum(0)
    total = count.sum()
    all_mean, all_sq = s1.sum(0) / total, s2.sum(0) / total
    empty = count == 0
    mean = np.where(empty[:, None], all_mean, s1 / np.maximum(count, 1)[:, None])
    sq = np.where(empty[:, None], all_sq, s2 / np.maximum(count, 1)[:, None])
    sd = np.sqrt(np.maximum(sq - mean**2, 0.0))
    return mean.astype(np.float32), np.where(sd < 1e-6, 1.0, sd).astype(np.float32)


@functools.cache
def probe_features(kind: str, preco, lstm: Lstm, state: str = "corrected"):
    """``features(frozen, trainable, xs [T,D], us [T,A], group [T] | None) -> [T, F]`` of a
    probe ``kind``: the standardised PreCo ``state`` (diagnostic; ``PROBED_STATES``), the
    standardised sensors (mlp), or an LSTM over them, trained (lstm) or frozen at its init
    (randlstm); ``group`` picks per-group statistics (``standardise``). Nothing in
    ``frozen`` receives a gradient."""

    def features(frozen, trainable, xs, us, group=None, shape_class=None):
        frozen = jax.tree.map(jax.lax.stop_gradient, frozen)
        if kind == "diagnostic":
            h = select_state(*preco.filter(frozen["preco"], xs, us), state)
            h = planted(jax.lax.stop_gradient(h), frozen, group, shape_class)
            return standardise(h, frozen["feat_mean"], frozen["feat_std"], group)
        z = standardise(
            planted(xs, frozen, group, shape_class), frozen["obs_mean"], frozen["obs_std"], group
        )
        if kind == "mlp":
            return z
        lstm_params = trainable["lstm"] if kind == "lstm" else frozen["lstm"]
        return lstm.apply({"params": lstm_params}, z)

    return features


@functools.lru_cache(maxsize=64)
def make_probe(kind: str, config: ProbeConfig, preco: PreCo | None = None) -> Probe:
    """Builds probe ``kind`` (one of ``KINDS``); ``diagnostic`` needs the ``preco`` model.

    Equal arguments give the same object, on which the compiled training and evaluation
    functions are cached."""
    if kind not in KINDS:
        raise ValueError(f"unknown probe {kind!r}; expected one of {', '.join(KINDS)}")
    if kind == "diagnostic" and preco is None:
        raise ValueError("the diagnostic probe needs a PreCo model")
    head = _Head(config.hidden_size, config.head_depth, config.num_classes)
    lstm = Lstm(config.hidden_size, config.scan_unroll)

    features = probe_features(kind, preco, lstm, config.state)

    def init(
        rng,
        obs_mean=None,
        obs_std=None,
        preco_params=None,
        size_mean=None,
        size_std=None,
        feat_mean=None,
        feat_std=None,
    ):
        """Params for sensor statistics ``[D]`` or ``[G, D]`` (baselines) or ``preco_params``
        (diagnostic).

        ``size_mean``, ``size_std`` ``[3]`` standardise the size target (default 0, 1);
        ``feat_mean``, ``feat_std`` ``[F]`` or ``[G, F]`` standardise the diagnostic's PreCo
        states, as the baselines' sensors are standardised (default 0, 1; see
        ``state_statistics``). ``[G, ...]`` statistics standardise per step group (module
        docstring); ``apply`` then needs each step's group.
        """
        k_lstm, k_head = jax.random.split(rng)
        frozen: dict[str, Any] = {
            "size_mean": jnp.zeros(3) if size_mean is None else jnp.asarray(size_mean),
            "size_std": jnp.ones(3) if size_std is None else jnp.asarray(size_std),
        }
        trainable: dict[str, Any] = {}
        if kind == "diagnostic":
            frozen["preco"] = preco_params
            feat = state_dim(preco.config.state_size, config.state)
            frozen["feat_mean"] = jnp.zeros(feat) if feat_mean is None else jnp.asarray(feat_mean)
            frozen["feat_std"] = jnp.ones(feat) if feat_std is None else jnp.asarray(feat_std)
        else:
            frozen["obs_mean"] = jnp.asarray(obs_mean, jnp.float32)
            frozen["obs_std"] = jnp.asarray(obs_std, jnp.float32)
            if frozen["obs_mean"].shape != frozen["obs_std"].shape or frozen["obs_mean"].ndim > 2:
                raise ValueError(
                    f"obs_mean {frozen['obs_mean'].shape} and obs_std "
                    f"{frozen['obs_std'].shape} must both be [D] or [G, D]"
                )
            feat = int(frozen["obs_mean"].shape[-1])
            if kind in ("lstm", "randlstm"):
                p = lstm.init(k_lstm, jnp.zeros((2, feat)))["params"]
                (trainable if kind == "lstm" else frozen)["lstm"] = p
                feat = config.hidden_size
        trainable["head"] = head.init(k_head, jnp.zeros(feat))["params"]
        return {"trainable": trainable, "frozen": frozen}

    def apply(params, xs, us, group=None, shape_class=None):
        """Predictions for one episode: ``xs [T, D]``, ``us [T, A]`` (each step's group
        ``[T]`` for per-group statistics, and the class for a planted code) -> dict of
        ``[T, ...]``."""
        chex.assert_rank([xs, us], 2)
        f = features(params["frozen"], params["trainable"], xs, us, group, shape_class)
        return jax.vmap(lambda ft: head.apply({"params": params["trainable"]["head"]}, ft))(f)

    def loss(params, xs, us, y):
        """Per-timestep losses for one episode with per-episode targets ``y``.

        Returns ``(total [T], parts)`` with ``parts`` = ``ce, size_se, yaw_se, correct``, each ``[T]``.
        """
        out = apply(params, xs, us, y.get("group"), y["shape_class"])
        fr = params["frozen"]
        size_t = (y["size"] - jax.lax.stop_gradient(fr["size_mean"])) / jax.lax.stop_gradient(
            fr["size_std"]
        )
        logp = jax.nn.log_softmax(out["logits"])
        ce = -logp[:, y["shape_class"]]
        size_se = jnp.mean((out["size"] - size_t) ** 2, -1)
        yaw_on = (y["shape_class"] != config.no_yaw_class).astype(jnp.float32)
        yaw_se = yaw_on * jnp.mean((out["yaw"] - y["yaw"]) ** 2, -1)
        total = ce + config.size_weight * size_se + config.yaw_weight * yaw_se
        correct = (jnp.argmax(out["logits"], -1) == y["shape_class"]).astype(jnp.float32)
        return total, {"ce": ce, "size_se": size_se, "yaw_se": yaw_se, "correct": correct}

    return Probe(init, apply, loss, kind, config)


def read_state(params, config: ProbeConfig, h: jax.Array, group: jax.Array | None = None):
    """A trained diagnostic's outputs for one flat PreCo state ``h [S]`` (e.g. a state the
    planner predicts), as ``apply`` computes them at a step whose state is ``h``: the probed
    part of ``h`` (``config.state``; the same ``h`` stands for the corrected or the
    predicted state), standardised (``group``: the step's group, [] int, for ``[G, F]``
    statistics), through the head. Returns ``{"logits": [C], "size": [3], "yaw": [2]}``."""
    frozen = params["frozen"]
    if "plant" in frozen:
        raise ValueError("read_state: the params carry a planted code (a positive control)")
    chex.assert_rank(h, 1)
    f = select_state(h, h, config.state)[None]
    g = None if group is None else jnp.reshape(group, (1,))
    z = standardise(f, frozen["feat_mean"], frozen["feat_std"], g)[0]
    head = _Head(config.hidden_size, config.head_depth, config.num_classes)
    return head.apply({"params": params["trainable"]["head"]}, z)


@functools.cache
def batched_filter(preco: PreCo):
    """Jitted ``(params, xs [N, T, D], us [N, T, A]) -> (h_c, h_p) [N, T, S]``, compiled once
    per model object (a rerun in one process reuses it)."""
    return jax.jit(jax.vmap(preco.filter, in_axes=(None, 0, 0)))


def state_statistics(
    preco: PreCo,
    preco_params,
    ds: data_lib.Dataset,
    max_episodes: int = 256,
    state: str = "corrected",
    per_group: bool = False,
):
    """Per-dimension mean and std ``[F]`` of the probed ``state`` (the corrector states h^c_t
    by default) over ``ds``'s first ``max_episodes`` episodes (std below 1e-6 becomes 1);
    ``[G, F]``, one row per step group (``group_statistics``), with ``per_group``."""
    h = probed_states(preco, preco_params, ds, max_episodes, state)
    groups = step_groups_of(ds)[: len(h)] if per_group else np.zeros(h.shape[:2], np.int32)
    mean, std = group_statistics(h, groups, len(GROUPS) if per_group else 1)
    return (mean, std) if per_group else (mean[0], std[0])


def probed_states(
    preco: PreCo, preco_params, ds: data_lib.Dataset, max_episodes: int, state: str
) -> np.ndarray:
    """``[n, T, F]`` float64 probed ``state`` of ``ds``'s first ``n = min(N,
    max_episodes)`` episodes."""
    n = min(ds.num_episodes, max_episodes)
    h_c, h_p = batched_filter(preco)(
        preco_params, jnp.asarray(ds.observations[:n]), jnp.asarray(ds.actions[:n])
    )
    return np.asarray(select_state(h_c, h_p, state), np.float64)


def step_groups_of(ds: data_lib.Dataset) -> np.ndarray:
    """``[N, T]`` int32 step groups (``windows.step_groups``) of ``ds``; all 0 without phase
    labels (every step in one group)."""
    if "phase" not in ds.labels:
        return np.zeros(ds.observations.shape[:2], np.int32)
    return step_groups(np.asarray(ds.labels["phase"]))


def episode_targets(ds: data_lib.Dataset) -> dict[str, np.ndarray]:
    """Raw per-episode targets of ``ds``: shape_class [N], size [N, 3], yaw as (cos, sin) of
    2 yaw; and each step's group [N, T] (``step_groups_of``) for per-group statistics."""
    yaw = np.asarray(ds.labels["yaw"], np.float32)
    return {
        "group": step_groups_of(ds),
        "shape_class": np.asarray(ds.labels["shape_class"], np.int32),
        "size": np.asarray(ds.labels["size"], np.float32),
        "yaw": np.stack([np.cos(2 * yaw), np.sin(2 * yaw)], -1).astype(np.float32),
    }


@functools.lru_cache(maxsize=16)
def make_eval_fn(probe: Probe, batch_size: int = 64, targets=episode_targets):
    """``(params, ds) -> dict of [N, T] numpy arrays``: ``total`` and the parts of
    ``probe.loss`` (the shape probes': ce, size_se, yaw_se, correct) on the targets
    ``targets(ds)`` (default ``episode_targets``)."""
    fn = jax.jit(jax.vmap(probe.loss, in_axes=(None, 0, 0, 0)))

    def evaluate(params, ds: data_lib.Dataset):
        y = targets(ds)
        outs = []
        for s in range(0, ds.num_episodes, batch_size):
            sl = slice(s, s + batch_size)
            total, parts = fn(
                params,
                jnp.asarray(ds.observations[sl]),
                jnp.asarray(ds.actions[sl]),
                {k: jnp.asarray(v[sl]) for k, v in y.items()},
            )
            outs.append({"total": total, **parts})
        return {k: np.concatenate([np.asarray(o[k]) for o in outs]) for k in outs[0]}

    return evaluate
