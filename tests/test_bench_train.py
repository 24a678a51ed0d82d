"""The benchmark's naive per-start loss equals the vectorised overshooting loss."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from preco_jax.config import get_preset
from preco_jax.model.overshoot import make_overshoot, naive_overshoot_loss
from preco_jax.model.preco import compute_normalizer, make_preco


@pytest.mark.parametrize("k", [6])  # 6 > T - 1: horizons 1-4 have pairs, 5 and 6 none
def test_naive_loss_and_gradient_equal_vectorised(k):
    cfg = get_preset("tiny", num_overshoot_steps=k)
    preco = make_preco(cfg)
    rng = np.random.default_rng(0)
    xs = rng.normal(0.3, 2.0, (2, 5, cfg.observation_size)).astype(np.float32)
    us = rng.uniform(-1, 1, (2, 5, cfg.action_size)).astype(np.float32)
    params = preco.init(jax.random.PRNGKey(1), compute_normalizer(xs, us))
    xs, us = jnp.asarray(xs), jnp.asarray(us)
    (l_v, m_v), g_v = jax.jit(jax.value_and_grad(make_overshoot(preco).loss, has_aux=True))(
        params, xs, us
    )
    (l_n, m_n), g_n = jax.jit(jax.value_and_grad(naive_overshoot_loss(preco, k), has_aux=True))(
        params, xs, us
    )
    np.testing.assert_allclose(l_n, l_v, rtol=1e-5)
    np.testing.assert_allclose(m_n["nll_per_horizon"], m_v["nll_per_horizon"], rtol=1e-5)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6), g_n, g_v)
