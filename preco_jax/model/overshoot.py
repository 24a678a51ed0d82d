"""The overshooting maximum-likelihood objective (paper Section 4, Fig. 2 right).

Notation as in ``preco.py``: ``h^c_s = h_corrected[s]`` summarises x_{0:s}; ``K`` =
``num_overshoot_steps``. From EVERY start s the predictor is unrolled open-loop on the
recorded actions, and the prediction k steps ahead is scored against the recorded sensor:

    h_{s,1} = Pred(h^c_s, u_s),  h_{s,k} = Pred(h_{s,k-1}, u_{s+k-1}),
    nll[s, k-1] = -(1/D) sum_d log p(x_{s+k, d} | Dec(h_{s,k})),      k = 1..K,

masked where s + k > T - 1 (past the end of the episode). Horizon 1 is the single-step
prediction Dec(h^p_{s+1,0}) of the filter. The prior term -(1/D) log p(x_0 | Dec(h0))
scores the first observation, which no action precedes. The loss is the mean over all
valid predictions (each prediction of a D-vector counts once; units: nats per sensor).

All starts run in parallel: one ``lax.scan`` over the K horizons, ``vmap``ped over the T
starts. With ``config.remat`` each scan step is ``jax.checkpoint``ed, so the backward pass
stores only the carried states (``T * K * S`` floats per episode) and recomputes the
decoder, whose ``[T, K, D, components]`` activations dominate memory otherwise.

Subsampled starts (a deviation from the paper, off by default). The paper's loss scores
every start; on a small CPU the K-step rollouts from all T starts are most of a train
step's cost. With ``config.overshoot_starts = M`` and a key passed to ``loss``, each
episode rolls out from only M of its T - 1 starts s = 0..T-2 (start T-1 has no recorded
future), drawn by ``draw_starts``: one start uniformly from each of M contiguous strata of
n_i starts, its sums weighted by n_i (= (T-1)/M when M divides T-1). Every start of a
stratum is drawn with probability 1/n_i, so the weighted sum has expectation the full sum
over starts (Horvitz-Thompson); the normaliser stays the full, deterministic count of
valid predictions and prior terms, so E[loss] and E[grad] are exactly the full loss and
its gradient, with less variance than M starts drawn without strata when neighbouring
starts score alike. The filter still runs over all T steps; the rollout part costs M/T of
the full one. Without a key (evaluation) or with ``overshoot_starts=None`` the loss is the
paper's.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from preco_jax.model.preco import Params, PreCo


class SequenceNLL(NamedTuple):
    """Per-episode terms. ``nll, valid: [T, K]`` (``[M, K]`` for M given starts);
    ``prior_nll: []``."""

    nll: jax.Array
    valid: jax.Array
    prior_nll: jax.Array


class Overshoot(NamedTuple):
    """``sequence_nll(params, xs [T,D], us [T,A], starts [M] | None) -> SequenceNLL``
    (unbatched) and ``loss(params, xs [B,T,D], us [B,T,A], rng | None) -> (loss [],
    metrics)`` (batched; ``rng`` subsamples starts if ``config.overshoot_starts``)."""

    sequence_nll: Callable[..., SequenceNLL]
    loss: Callable[..., tuple[jax.Array, dict[str, jax.Array]]]


def summarize(terms: SequenceNLL) -> dict[str, jax.Array]:
    """Sums for exact aggregation over many batches; leaves may have leading batch axes.

    Returns ``nll_sum [K]``, ``count [K]`` (valid predictions per horizon), ``prior_sum []``,
    ``prior_count []``.
    """
    k = terms.nll.shape[-1]
    nll = jnp.where(terms.valid, terms.nll, 0.0).reshape(-1, k)
    return {
        "nll_sum": nll.sum(0),
        "count": terms.valid.reshape(-1, k).sum(0).astype(jnp.float32),
        "prior_sum": terms.prior_nll.sum(),
        "prior_count": jnp.asarray(terms.prior_nll.size, jnp.float32),
    }


def finalize(sums: dict[str, jax.Array]) -> dict[str, jax.Array]:
    """From ``summarize`` sums: ``loss`` (all predictions), ``nll_per_horizon [K]``, ``nll_prior``."""
    total = sums["nll_sum"].sum() + sums["prior_sum"]
    count = sums["count"].sum() + sums["prior_count"]
    return {
        "loss": total / count,
        # NaN marks a horizon with no valid pair (episodes too short for it).
        "nll_per_horizon": jnp.where(
            sums["count"] > 0, sums["nll_sum"] / jnp.maximum(sums["count"], 1.0), jnp.nan
        ),
        "nll_prior": sums["prior_sum"] / jnp.maximum(sums["prior_count"], 1.0),
    }


def future_windows(xs: jax.Array, us: jax.Array, k: int, starts: jax.Array | None = None):
    """What each start's K-step rollout consumes and scores, in one gather.

    Args:
      xs: ``[T, D]``; us: ``[T, A]`` (or any per-step action features, e.g. their
        embeddings ``[T, E]``); starts: ``[M]`` int start indices in 0..T-1, or None for
        every start (M = T, in order).
    Returns:
      ``(us_k [M, K, A], xs_k [M, K, D], valid [M, K])``: from start s, horizon k (index
      k-1) applies ``us[s+k-1]`` and predicts ``xs[s+k]``; past the episode's end the
      entries are zeros and ``valid`` is False.
    """
    t = xs.shape[0]
    xs_pad = jnp.concatenate([xs, jnp.zeros((k + 1, xs.shape[1]), xs.dtype)])
    us_pad = jnp.concatenate([us, jnp.zeros((k, us.shape[1]), us.dtype)])
    s = jnp.arange(t) if starts is None else starts
    idx = s[:, None] + jnp.arange(k)[None, :]  # [M, K]: index of u_{s+k-1}
    return us_pad[idx], xs_pad[idx + 1], idx + 1 <= t - 1


def draw_starts(key: jax.Array, num_starts: int, m: int) -> tuple[jax.Array, np.ndarray]:
    """M of the starts 0..num_starts-1, one uniformly from each of M contiguous strata.

    Stratum i holds the starts ``[floor(i n / M), floor((i+1) n / M))``, n_i >= 1 of them
    (n = ``num_starts``, needs 1 <= M <= n). Each start of stratum i is drawn with
    probability 1/n_i, so with its weight n_i the estimate ``sum_i n_i f(starts[i])`` has
    expectation ``sum_s f(s)`` for any f: exactly unbiased.

    Returns:
      ``(starts [M] int32, weights [M] float32 = n_i)``; the weights are static.
    """
    if not 1 <= m <= num_starts:
        raise ValueError(f"draw_starts: need 1 <= M <= {num_starts} starts, got M = {m}")
    bounds = np.arange(m + 1) * num_starts // m
    lo, hi = bounds[:-1], bounds[1:]
    starts = jax.random.randint(key, (m,), lo, hi, dtype=jnp.int32)
    return starts, (hi - lo).astype(np.float32)


def full_counts(t: int, k: int) -> np.ndarray:
    """``[K]`` float32: valid predictions per horizon of one episode of T steps, all starts
    (horizon k is valid from starts s <= T-1-k)."""
    return np.maximum(t - 1 - np.arange(k), 0).astype(np.float32)


def make_overshoot(preco: PreCo, num_overshoot_steps: int | None = None) -> Overshoot:
    """The overshooting objective of ``preco`` with K = ``num_overshoot_steps`` (default: config)."""
    config = preco.config
    k = config.num_overshoot_steps if num_overshoot_steps is None else num_overshoot_steps
    d, a = config.observation_size, config.action_size

    def _horizon_step(params, h, inputs):
        e_u, x = inputs  # the action embedded (once per step, shared by every start)
        h = preco.predict_embedded(params, h, e_u)
        return h, -jnp.mean(preco.log_prob(params, h, x))

    step = jax.checkpoint(_horizon_step) if config.remat else _horizon_step

    def _one_start(params, h_c, us_k, xs_k):
        _, nll = jax.lax.scan(
            lambda h, inp: step(params, h, inp), h_c, (us_k, xs_k), unroll=config.scan_unroll
        )
        return nll

    def sequence_nll(
        params: Params, xs: jax.Array, us: jax.Array, starts: jax.Array | None = None
    ) -> SequenceNLL:
        """Overshoot terms of one episode; ``xs [T, D]``, ``us [T, A]`` raw.

        ``starts [M]``: roll out from these starts only (rows of ``nll``, ``valid``), the
        filter still over all T steps; None: every start (rows 0..T-1).
        """
        chex.assert_shape(xs, (None, d))
        t = xs.shape[0]
        chex.assert_shape(us, (t, a))
        h_c, h_p = preco.filter(params, xs, us)
        us_k, xs_k, valid = future_windows(xs, preco.embed_actions(params, us), k, starts)
        h_start = h_c if starts is None else h_c[starts]
        nll = jax.vmap(_one_start, in_axes=(None, 0, 0, 0))(params, h_start, us_k, xs_k)
        prior = -jnp.mean(preco.log_prob(params, h_p[0], xs[0]))
        return SequenceNLL(nll=nll, valid=valid, prior_nll=prior)

    def _subsampled_sums(params, xs, us, rng, m):
        """``summarize``'s sums, the rollout part estimated from M drawn starts per episode
        (``xs [B,T,D]``, ``us [B,T,A]``): ``nll_sum`` unbiased, counts the full ones."""
        b, t = xs.shape[:2]

        def episode(xs, us, key):
            starts, weights = draw_starts(key, t - 1, m)
            terms = sequence_nll(params, xs, us, starts)
            # Elementwise, not a matmul: f32 dots may run at reduced precision on GPUs.
            nll_sum = (weights[:, None] * jnp.where(terms.valid, terms.nll, 0.0)).sum(0)
            return nll_sum, terms.prior_nll

        # fold_in of the batch index: an episode's draw does not depend on the batch size.
        keys = jax.vmap(lambda i: jax.random.fold_in(rng, i))(jnp.arange(b))
        nll_sum, prior = jax.vmap(episode)(xs, us, keys)
        return {
            "nll_sum": nll_sum.sum(0),
            "count": jnp.asarray(b * full_counts(t, k)),
            "prior_sum": prior.sum(),
            "prior_count": jnp.asarray(b, jnp.float32),
        }

    def loss(params: Params, xs: jax.Array, us: jax.Array, rng: jax.Array | None = None):
        """Mean NLL over the batch's valid predictions; ``xs [B,T,D]``, ``us [B,T,A]``.

        ``rng``: with ``config.overshoot_starts = M < T``, each episode's rollouts run from
        M drawn starts only (module docstring) and the loss is an unbiased estimate of the
        full one; None (or ``overshoot_starts=None``, or M >= T): the full loss.
        Returns ``(loss, metrics)`` with metrics from ``finalize`` plus the raw sums
        (``nll_sum [K]`` then an unbiased estimate, ``count [K]`` the full counts).
        """
        chex.assert_rank([xs, us], 3)
        m, t = config.overshoot_starts, xs.shape[1]
        if rng is None or m is None or m >= t:
            sums = summarize(jax.vmap(sequence_nll, in_axes=(None, 0, 0))(params, xs, us))
        else:
            sums = _subsampled_sums(params, xs, us, rng, m)
        metrics = finalize(sums)
        return metrics["loss"], {**metrics, **sums}

    return Overshoot(sequence_nll=sequence_nll, loss=loss)


def naive_overshoot_loss(preco, num_overshoot_steps):
    """The overshooting loss written the naive way: a Python loop over start times.

    ``loss(params, xs [B,T,D], us [B,T,A]) -> (loss, metrics)``, equal to ``make_overshoot``'s
    loss; a reference for tests and the baseline of ``experiments/bench_train.py``. Jitting
    it unrolls T-1 rollouts, so compile time grows with T.
    """

    k = num_overshoot_steps

    def episode_sums(params, xs, us):
        t = xs.shape[0]
        h_c, h_p = preco.filter(params, xs, us)

        def nll(h, x):
            return -jnp.mean(preco.log_prob(params, h, x))

        prior = nll(h_p[0], xs[0])
        per_h = jnp.zeros(k)
        for s in range(t - 1):  # start T-1 has no recorded future
            n = min(k, t - 1 - s)
            hs = preco.rollout(params, h_c[s], us[s : s + n])  # hs[i] predicts x_{s+1+i}
            per_h = per_h.at[:n].add(jax.vmap(nll)(hs, xs[s + 1 : s + 1 + n]))
        counts = jnp.asarray([max(0, t - 1 - j) for j in range(k)], jnp.float32)
        return per_h, counts, prior

    def loss(params, xs, us):
        per_h, counts, prior = jax.vmap(episode_sums, in_axes=(None, 0, 0))(params, xs, us)
        nll_sum, count = per_h.sum(0), counts.sum(0)
        total = (nll_sum.sum() + prior.sum()) / (count.sum() + prior.shape[0])
        per_horizon = jnp.where(count > 0, nll_sum / jnp.maximum(count, 1.0), jnp.nan)
        return total, {"loss": total, "nll_per_horizon": per_horizon}

    return loss
