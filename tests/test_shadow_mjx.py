"""The turntable rig under MJX against C MuJoCo: the same scripted grasps, the same sensors.

One MJX compile of the rig (about a minute on a 2-core CPU), shared by the module. The
dataset is collected on C MuJoCo, while MJX runs the hands on accelerators, so the two must
describe one physical system.
"""

import jax
import numpy as np
import pytest

import envs
from envs.mujoco_backend import MujocoBackend
from preco_jax.collection import collect, policies, rollout, shadow_data

T = shadow_data.EPISODE_LENGTH


@pytest.fixture(scope="module")
def rig():
    return envs.make("shadow_turntable")


@pytest.fixture(scope="module")
def both(rig):
    """Three scripted episodes (seed 0) rolled out on each backend: obs [3, 81, 69], contact [3, 81]."""
    policy = policies.make_policy("grasp", rig, T)
    targets, acts = collect.draw_episodes(rig, policy, 0, 0, 3, T)
    obs_m, con_m = jax.device_get(rollout.mjx_rollout_jit(rig, targets, acts))
    obs_c, con_c = MujocoBackend(rig).rollout(targets, np.asarray(acts))
    return obs_m, con_m, obs_c, con_c


def test_rig_backends_agree(rig, both):
    """Exact up to float32 until the first touch (measured: 6e-8 rad); then soft contacts
    with the wedge and between thumb and fingers let the two drift apart (up to 0.28 rad
    in the first grasp), and the position servos bring them back together at the release."""
    obs_m, con_m, obs_c, con_c = both
    sl = rig.sensor_slices
    assert np.all(np.isfinite(obs_m))
    first = [int(np.argmax(c)) for c in con_c]
    assert all(c.any() for c in con_c) and min(first) > 3
    np.testing.assert_array_equal([int(np.argmax(c)) for c in con_m], first)
    for i, t in enumerate(first):
        for group in ("actions", "angles", "efforts"):
            np.testing.assert_allclose(obs_m[i, :t, sl[group]], obs_c[i, :t, sl[group]], atol=1e-5)
    assert (con_m == con_c).mean() >= 0.95
    np.testing.assert_allclose(obs_m[:, -1, sl["angles"]], obs_c[:, -1, sl["angles"]], atol=0.02)
    p_m, p_c = obs_m[..., sl["pressures"]].mean(), obs_c[..., sl["pressures"]].mean()
    assert abs(p_m - p_c) < 0.05 * p_c, (p_m, p_c)
