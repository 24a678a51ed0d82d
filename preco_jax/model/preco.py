"""The Predictor-Corrector (PreCo) dynamics model (paper Section 4, Fig. 2).

Notation (dataset indexing, see ``preco_jax.data``): ``x_t = observations[t]`` is the
sensor reading at step t, ``u_t = actions[t]`` the action applied after observing x_t, so
x_{t+1} is its consequence. ``h`` is one flat float32 state vector of size
``S = 2 * preco_hidden_size``: the LSTM cell and output concatenated, ``h = [c, o]``.

Three deterministic components share that state:

    Pred(h, u) -> h     predictor LSTM step on the embedded action,
    Cor(h, x)  -> h     corrector LSTM step on the embedded observation,
    Dec(h)     -> p(x)  independent K-component Gaussian mixtures per sensor, read from o.

Filtering order. The paper writes h^p_{t,0} = Pred(h^c_{t-1}, u_t) with u_t the action that
leads to x_t; in dataset indexing that action is u_{t-1}. ``filter`` runs

    h^p_0 = h0 (initial_state, no action precedes x_0)
    h^c_t = Cor(h^p_t, x_t)                      -> h_corrected[t]
    h^p_{t+1} = Pred(h^c_t, u_t)                 (h_predicted[t] = h^p_t)

so **Dec(h_predicted[t]) predicts x_t before seeing it** (the paper's Dec(h^p_{t,0})), and
h_corrected[t] summarises x_{0:t}, u_{0:t-1}. Multi-step prediction from any state:
``rollout(params, h, us)[i] = Pred(...Pred(h, us[0])..., us[i])``; from
``h = h_corrected[t]`` with ``us = actions[t:t+k]`` entry i predicts x_{t+1+i}, and entry 0
equals ``h_predicted[t+1]`` (the paper's h^p_{t+1,i}).

Normalisation. ``params["normalizer"]`` holds per-dimension mean/std of the training
sensors and actions. Inputs are standardised inside ``predict``/``correct`` and ``decode``
maps the mixture back (means ``m + s * mu``, stddevs ``s * sigma``), so callers pass raw
sensors and get raw-unit predictions. The statistics are constants: gradients through them
are stopped, so training never changes them.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from preco_jax.config import PreCoConfig
from preco_jax.model import mdn
from preco_jax.model.networks import PreCoNet

Params = dict[str, Any]
_MIN_STD = 1e-6  # statistics below this (constant channels) are replaced by 1


class PreCo(NamedTuple):
    """Pure functions of the PreCo model. All are unbatched; callers vmap."""

    init: Callable[..., Params]
    set_normalizer: Callable[..., Params]
    initial_state: Callable[[Params], jax.Array]
    predict: Callable[[Params, jax.Array, jax.Array], jax.Array]
    correct: Callable[[Params, jax.Array, jax.Array], jax.Array]
    decode: Callable[[Params, jax.Array], mdn.Mixture]
    log_prob: Callable[[Params, jax.Array, jax.Array], jax.Array]
    filter: Callable[[Params, jax.Array, jax.Array], tuple[jax.Array, jax.Array]]
    rollout: Callable[[Params, jax.Array, jax.Array], jax.Array]
    embed_actions: Callable[[Params, jax.Array], jax.Array]
    predict_embedded: Callable[[Params, jax.Array, jax.Array], jax.Array]
    config: PreCoConfig


def compute_normalizer(observations: np.ndarray, actions: np.ndarray) -> dict[str, np.ndarray]:
    """Per-dimension mean/std over all episodes and steps.

    Args:
      observations: ``[N, T, D]``; actions: ``[N, T, A]``.
    Returns:
      dict of float32 ``obs_mean, obs_std: [D]``, ``act_mean, act_std: [A]``; a std below
      1e-6 (a constant channel) becomes 1 so standardising never divides by ~0.
    """
    obs = np.asarray(observations, np.float64).reshape(-1, observations.shape[-1])
    act = np.asarray(actions, np.float64).reshape(-1, actions.shape[-1])

    def stats(a):
        s = a.std(0)
        return a.mean(0).astype(np.float32), np.where(s < _MIN_STD, 1.0, s).astype(np.float32)

    om, os_ = stats(obs)
    am, as_ = stats(act)
    return {"obs_mean": om, "obs_std": os_, "act_mean": am, "act_std": as_}


@functools.cache
def make_preco(config: PreCoConfig) -> PreCo:
    """Builds the PreCo model functions for ``config`` (``.config`` of the result).

    Build it once at the top of a program and pass the ``PreCo`` down: training, evaluation
    and control take the model, not its config, and cache their compiled functions on it.
    Equal configs give the same object, so a rerun in one process (a resumed budgeted run,
    the tests) reuses those compiled functions.
    """
    d, a, hs = config.observation_size, config.action_size, config.preco_hidden_size
    s_size = config.state_size
    net = PreCoNet(config)

    def _split(h):
        return h[:hs], h[hs:]

    def _norm(params):
        return jax.tree.map(jax.lax.stop_gradient, params["normalizer"])

    def set_normalizer(params, obs_mean, obs_std, act_mean=None, act_std=None) -> Params:
        """Returns ``params`` with new statistics (``[D]``, ``[D]``, optionally ``[A]``, ``[A]``)."""
        new = dict(params["normalizer"])
        pairs = [("obs", obs_mean, obs_std, d)]
        if act_mean is not None or act_std is not None:
            pairs.append(("act", act_mean, act_std, a))
        for prefix, m, s, size in pairs:
            m = jnp.asarray(m, jnp.float32)
            s = jnp.asarray(s, jnp.float32)
            chex.assert_shape([m, s], (size,))
            new[f"{prefix}_mean"], new[f"{prefix}_std"] = m, s
        return {**params, "normalizer": new}

    def init(rng: jax.Array, normalizer: dict[str, Any] | None = None) -> Params:
        """Fresh parameters; ``normalizer`` as from ``compute_normalizer`` (default identity)."""
        carry = (jnp.zeros(hs), jnp.zeros(hs))
        net_params = net.init(rng, carry, jnp.zeros(a), jnp.zeros(d))["params"]
        params = {
            "net": net_params,
            "normalizer": {
                "obs_mean": jnp.zeros(d),
                "obs_std": jnp.ones(d),
                "act_mean": jnp.zeros(a),
                "act_std": jnp.ones(a),
            },
        }
        if normalizer is not None:
            params = set_normalizer(params, **normalizer)
        return params

    def initial_state(params: Params) -> jax.Array:
        """h0: ``[S]`` zeros (the LSTM's usual zero carry) in the params' dtype; Dec(h0) is the
        prior of x_0."""
        return jnp.zeros(s_size, jnp.result_type(*jax.tree.leaves(params["net"])))

    def embed_actions(params: Params, us: jax.Array) -> jax.Array:
        """Raw actions ``[..., A]`` -> their embeddings ``[..., control_embed_size]``, what
        ``predict_embedded`` takes: a sequence's in one batched call outside a scan."""
        chex.assert_axis_dimension(us, -1, a)
        nz = _norm(params)
        u = (us - nz["act_mean"]) / nz["act_std"]
        return net.apply({"params": params["net"]}, u, method=PreCoNet.embed_control)

    def embed_observations(params: Params, xs: jax.Array) -> jax.Array:
        """Raw observations ``[..., D]`` -> ``[..., sensor_embed_size]``."""
        chex.assert_axis_dimension(xs, -1, d)
        nz = _norm(params)
        x = (xs - nz["obs_mean"]) / nz["obs_std"]
        return net.apply({"params": params["net"]}, x, method=PreCoNet.embed_sensor)

    def predict_embedded(params: Params, h: jax.Array, e_u: jax.Array) -> jax.Array:
        """Pred on an embedded action: ``h [S]``, ``e_u [control_embed_size]`` -> ``[S]``."""
        chex.assert_shape(h, (s_size,))
        c, o = net.apply(
            {"params": params["net"]}, _split(h), e_u, method=PreCoNet.predict_embedded
        )
        return jnp.concatenate([c, o])

    def correct_embedded(params: Params, h: jax.Array, e_x: jax.Array) -> jax.Array:
        chex.assert_shape(h, (s_size,))
        c, o = net.apply(
            {"params": params["net"]}, _split(h), e_x, method=PreCoNet.correct_embedded
        )
        return jnp.concatenate([c, o])

    def predict(params: Params, h: jax.Array, u: jax.Array) -> jax.Array:
        """Pred: ``h [S]``, raw action ``u [A]`` -> ``[S]``."""
        chex.assert_shape(u, (a,))
        return predict_embedded(params, h, embed_actions(params, u))

    def correct(params: Params, h: jax.Array, x: jax.Array) -> jax.Array:
        """Cor: ``h [S]``, raw observation ``x [D]`` -> ``[S]``."""
        chex.assert_shape(x, (d,))
        return correct_embedded(params, h, embed_observations(params, x))

    def _decode_normalised(params, h):
        chex.assert_shape(h, (s_size,))
        return net.apply({"params": params["net"]}, _split(h)[1], method=PreCoNet.decode)

    def decode(params: Params, h: jax.Array) -> mdn.Mixture:
        """Dec: ``h [S]`` -> Mixture of ``[D, K]`` arrays in raw sensor units."""
        logits, means, stddevs = _decode_normalised(params, h)
        nz = _norm(params)
        m, s = nz["obs_mean"][:, None], nz["obs_std"][:, None]
        return mdn.Mixture(logits, m + s * means, s * stddevs)

    def log_prob(params: Params, h: jax.Array, x: jax.Array) -> jax.Array:
        """log p(x | Dec(h)) per sensor in raw units: ``h [S]``, ``x [D]`` -> ``[D]``.

        Evaluated in normalised units minus log std (same value, better conditioned).
        """
        chex.assert_shape(x, (d,))
        logits, means, stddevs = _decode_normalised(params, h)
        nz = _norm(params)
        z = (x - nz["obs_mean"]) / nz["obs_std"]
        return mdn.log_prob(logits, means, stddevs, z) - jnp.log(nz["obs_std"])

    def filter_(params: Params, xs: jax.Array, us: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Runs the filter over one episode (module docstring gives the order).

        Args:
          xs: ``[T, D]`` raw observations; us: ``[T, A]`` raw actions (us[T-1] is unused).
        Returns:
          ``(h_corrected, h_predicted)``, each ``[T, S]``; Dec(h_predicted[t]) predicts x_t.
        """
        chex.assert_rank([xs, us], 2)
        chex.assert_shape(xs, (None, d))
        chex.assert_shape(us, (xs.shape[0], a))

        def step(h_p_t, e):  # carry h^p_t, embedded (x_t, u_t) -> h^p_{t+1}, (h^c_t, h^p_t)
            h_c_t = correct_embedded(params, h_p_t, e[0])
            return predict_embedded(params, h_c_t, e[1]), (h_c_t, h_p_t)

        embedded = (embed_observations(params, xs), embed_actions(params, us))
        _, (h_c, h_p) = jax.lax.scan(
            step, initial_state(params), embedded, unroll=config.scan_unroll
        )
        return h_c, h_p

    def rollout(params: Params, h: jax.Array, us: jax.Array) -> jax.Array:
        """Open-loop prediction: ``h [S]``, ``us [k, A]`` -> ``[k, S]`` (entry i after us[i])."""
        chex.assert_shape(h, (s_size,))
        chex.assert_shape(us, (None, a))

        def step(h, e_u):
            h_next = predict_embedded(params, h, e_u)
            return h_next, h_next

        _, hs_ = jax.lax.scan(step, h, embed_actions(params, us), unroll=config.scan_unroll)
        return hs_

    return PreCo(
        init=init,
        set_normalizer=set_normalizer,
        initial_state=initial_state,
        predict=predict,
        correct=correct,
        decode=decode,
        log_prob=log_prob,
        filter=filter_,
        rollout=rollout,
        embed_actions=embed_actions,
        predict_embedded=predict_embedded,
        config=config,
    )
