"""Passive policies: box constraint, noise statistics, the grasp cycle's shape."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from preco_jax.collection import policies


def _batch(policy, n, t, seed=0):
    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    return np.asarray(jax.jit(jax.vmap(lambda k: policies.actions(policy, k, t)))(keys))


@pytest.mark.parametrize("name", ["grasp", "indnoise", "cornoise"])
def test_actions_stay_in_box(env, name):
    us = _batch(policies.make_policy(name, env, 150), 64, 150)
    assert us.shape == (64, 150, 13)
    assert np.all(np.abs(us) <= 1.0)


def test_big_noise_is_clipped_not_wrapped():
    us = _batch(policies.make_indnoise_policy(4, sd=5.0), 16, 50)
    assert np.all(np.abs(us) <= 1.0) and np.mean(np.abs(us) == 1.0) > 0.5


def test_indnoise_statistics():
    us = _batch(policies.make_indnoise_policy(13), 200, 100)
    assert us.std() == pytest.approx(0.2, rel=0.03)
    lag1 = np.mean(us[:, 1:] * us[:, :-1]) / us.var()
    assert abs(lag1) < 0.02


def test_cornoise_autocorrelation():
    """OU: u_{t+1} = (1 - 0.2) u_t + 0.2 eps -> lag-k autocorrelation 0.8^k, sd 0.2/sqrt(1-0.64)."""
    us = _batch(policies.make_cornoise_policy(13), 200, 400)[:, 100:]  # past the transient
    sd = 0.2 / np.sqrt(1 - 0.8**2)
    assert us.std() == pytest.approx(sd, rel=0.05)
    for k in (1, 2, 5):
        rho = np.mean(us[:, k:] * us[:, :-k]) / np.mean(us * us)
        assert rho == pytest.approx(0.8**k, abs=0.03)


def test_grasp_cycles(env):
    """Three cycles per episode; each one opens, closes to its amplitude and reopens."""
    t = 150
    cfg = policies.hand_grasp_config(env, t)
    policy = policies.make_grasp_policy(cfg)
    us = _batch(policy, 8, t)
    u_open, u_closed = np.asarray(cfg.open_action), np.asarray(cfg.closed_action)
    mcp = list(envs.mpl_hand_model.ACTUATORS).index("index_MCP")
    travel = (us[..., mcp] - u_open[mcp]) / (u_closed[mcp] - u_open[mcp])
    for c in range(3):
        seg = travel[:, 50 * c : 50 * (c + 1)]
        assert np.all(seg[:, 0] == 0.0)  # each cycle starts open
        assert np.all(seg.max(1) >= cfg.amplitude[0] - 1e-6) and np.all(
            seg.max(1) <= cfg.amplitude[1] + 1e-6
        )
    # Timing and amplitude differ between episodes.
    assert len({tuple(np.round(x, 4)) for x in travel}) == 8


def test_grasp_phase_order():
    b = jnp.array([10.0, 20.0, 35.0, 50.0])
    phases = np.asarray(jax.vmap(lambda t: policies.grasp_phase(t, b))(jnp.arange(50.0)))
    assert list(np.unique(phases)) == [0, 1, 2, 3]
    assert np.all(np.diff(phases) >= 0)
    closure = np.asarray(jax.vmap(lambda t: policies.grasp_closure(t, b))(jnp.arange(50.0)))
    assert np.all(closure[phases == 0] == 0) and np.all(closure[phases == 2] == 1)
    assert np.all((closure >= 0) & (closure <= 1))


def test_unknown_policy(env):
    with pytest.raises(ValueError, match="unknown policy"):
        policies.make_policy("random_walk", env, 10)
