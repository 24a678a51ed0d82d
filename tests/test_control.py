"""Closed-loop MPC on the MJX hand: constraints, noise, filtering order, warm start, replay.

One compiled program serves every test: a random tiny-preset model (D=132, A=13), horizon
3, 2 Adam iterations, 4 control steps with CorNoise, 2 environments of the single-shape
(box) hand. Later runs reuse it with other inputs (same shapes, no recompilation).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.mpl_hand import fingertip_touch_indices
from envs.mujoco_backend import MujocoBackend
from preco_jax import data as data_lib
from preco_jax.collection import collect, policies
from preco_jax.config import get_preset
from preco_jax.control import closed_loop as control
from preco_jax.control import objectives
from preco_jax.control.planner import PlannerConfig, make_planner, project
from preco_jax.model.preco import compute_normalizer, make_preco

T, H, ITERS, N = 4, 3, 2, 2
BOX, SLEW = 1.0, 0.1


@pytest.fixture(scope="session")
def setup():
    env = envs.make("mpl_hand").for_shape(0)
    model = make_preco(get_preset("tiny", observation_size=132, action_size=13))
    rng = np.random.default_rng(0)
    nz = compute_normalizer(
        rng.normal(0, 1, (2, 5, 132)).astype(np.float32) * 0.1,
        rng.normal(0, 0.3, (2, 5, 13)).astype(np.float32),
    )
    params = model.init(jax.random.PRNGKey(0), nz)
    pcfg = PlannerConfig(horizon=H, action_size=13, iterations=ITERS, learning_rate=0.1)
    planner = make_planner(pcfg, model.predict, objectives.make_max_entropy(model.decode))
    cfg = control.ControlConfig(num_steps=T, noise=True)
    ctl = control.make_controller(env, model, planner, pcfg, cfg)
    target_keys, noise_keys = collect.episode_keys(3, 0, 3)
    targets = jax.vmap(env.sample_target)(target_keys)
    first = jax.tree.map(lambda x: x[:2], targets)
    traj = jax.device_get(ctl.run(params, first, noise_keys[:2]))
    # Same compiled program, env 0 moved to slot 1 and a third episode in slot 0.
    order = np.array([2, 0])
    other = jax.device_get(
        ctl.run(params, jax.tree.map(lambda x: x[order], targets), noise_keys[order])
    )
    return dict(
        env=env,
        model=model,
        params=params,
        planner=planner,
        pcfg=pcfg,
        targets=first,
        noise_keys=noise_keys[:2],
        traj=traj,
        other=other,
    )


def test_shapes_and_finite(setup):
    tr = setup["traj"]
    assert tr.observations.shape == (N, T, 132) and tr.actions.shape == (N, T, 13)
    assert tr.contact.shape == (N, T) and tr.final_observation.shape == (N, 132)
    assert tr.plan_controls.shape == (N, T, H, 13) and tr.plan_means.shape == (N, T, H, 132)
    assert tr.objective.shape == (N, T, ITERS + 1) and tr.rewards.shape == (N, T)
    for leaf in jax.tree.leaves(tr):
        assert np.all(np.isfinite(leaf))
    assert tr.plan_input_finite.shape == (N, T) and tr.plan_input_finite.all()


def test_executed_actions_are_feasible_and_follow_plan_plus_cornoise(setup):
    tr, keys = setup["traj"], setup["noise_keys"]
    u = tr.actions.astype(np.float64)
    prev = np.concatenate([-np.ones((N, 1, 13)), u[:, :-1]], axis=1)  # u_{-1} = reset control
    assert np.abs(u).max() <= BOX
    assert np.abs(u - prev).max() <= SLEW + 1e-6
    assert np.abs(u - prev).max() > 0.05  # it does move
    # u_t = clip(plan_t[0] + n_t) to the slew interval around u_{t-1}, n the CorNoise process.
    cornoise = policies.make_cornoise_policy(13)
    noise = np.stack([np.asarray(policies.actions(cornoise, k, T)) for k in keys])
    prev32 = prev.astype(np.float32)
    lo = np.maximum(prev32 - np.float32(SLEW), -BOX)
    hi = np.minimum(prev32 + np.float32(SLEW), BOX)
    expected = np.clip(tr.plan_controls[:, :, 0] + noise, lo, hi)
    np.testing.assert_allclose(tr.actions, expected, atol=1e-6)
    # Planned sequences are feasible too (relative to the executed action before them).
    for n in range(N):
        for t in range(T):
            seq = np.concatenate([prev[n, t][None], tr.plan_controls[n, t]], axis=0)
            assert np.abs(np.diff(seq, axis=0)).max() <= SLEW + 1e-6


def test_batch_entries_are_independent_of_slot_and_neighbours(setup):
    """Env 0 re-run in slot 1 next to a different episode gives the same trajectory."""
    tr, other = setup["traj"], setup["other"]
    for a, b in zip(jax.tree.leaves(tr), jax.tree.leaves(other), strict=True):
        np.testing.assert_allclose(b[1], a[0], rtol=1e-5, atol=1e-5)
    assert not np.allclose(other.actions[0], tr.actions[0])  # the neighbour is another episode


def test_filtering_order_matches_model_filter(setup):
    """h^c_t = Cor(h^p_t, x_t), h^p_{t+1} = Pred(h^c_t, u_t): exactly ``model.filter``."""
    tr, model, params = setup["traj"], setup["model"], setup["params"]
    h_c, h_p = jax.vmap(model.filter, (None, 0, 0))(params, tr.observations, tr.actions)
    np.testing.assert_allclose(tr.hidden, h_c, rtol=1e-5, atol=1e-6)
    mix = jax.vmap(jax.vmap(model.decode, (None, 0)), (None, 0))(params, h_p)
    means = np.sum(jax.nn.softmax(mix.logits, -1) * mix.means, -1)
    np.testing.assert_allclose(tr.predicted_means, means, rtol=1e-4, atol=1e-5)


def test_warm_start_is_the_shifted_previous_plan(setup):
    """objective[t+1, 0] is the cost of plan t shifted (and projected) from h^c_{t+1}."""
    tr, planner, params = setup["traj"], setup["planner"], setup["params"]
    ctrl = tr.plan_controls[:, :-1]
    shifted = np.concatenate([ctrl[:, :, 1:], ctrl[:, :, -1:]], axis=2)
    u_exec = tr.actions[:, :-1]

    @jax.jit
    @jax.vmap
    @jax.vmap
    def warm_and_cold_cost(h, u_shift, u_prev):
        _, c_warm = planner.rollout(params, h, project(u_shift, u_prev, BOX, SLEW))
        _, c_cold = planner.rollout(params, h, planner.init(u_prev).controls)
        return c_warm.sum(), c_cold.sum()

    warm, cold = warm_and_cold_cost(tr.hidden[:, 1:], shifted, u_exec)
    np.testing.assert_allclose(tr.objective[:, 1:, 0], warm, rtol=1e-5, atol=1e-5)
    assert np.abs(tr.objective[:, 1:, 0] - cold).max() > 1e-3  # a cold start would differ


def test_observations_match_c_mujoco_replay_of_executed_actions(setup):
    """x_{t+1} follows u_t: replaying the actions open-loop on C MuJoCo gives the same obs
    within tests/test_mpl_hand.py::test_backends_agree's float32-vs-float64 tolerances."""
    env, tr, targets = setup["env"], setup["traj"], setup["targets"]
    acts = np.concatenate([tr.actions, tr.actions[:, -1:]], axis=1)  # T+1 obs come back
    obs_c, con_c = MujocoBackend(env).rollout(targets, acts)
    obs = np.concatenate([tr.observations, tr.final_observation[:, None]], axis=1)
    np.testing.assert_allclose(obs[:, 0], obs_c[:, 0], atol=1e-5)
    assert not con_c.any()  # 4 slew-limited steps from the open hand: no touch yet
    pos = env.sensor_slices["jointpos"]
    np.testing.assert_allclose(obs[..., pos], obs_c[..., pos], atol=5e-3)
    np.testing.assert_array_equal(tr.contact, con_c[:, :T])
    # Without the replay's actions the hand would sit still: the check has teeth.
    still, _ = MujocoBackend(env).rollout(targets, -np.ones_like(acts))
    assert np.abs(still[:, -1, pos] - obs[:, -1, pos]).max() > 5e-3


def test_reward_is_fingertip_pressure_of_next_observation(setup):
    tr = setup["traj"]
    nxt = np.concatenate([tr.observations[:, 1:], tr.final_observation[:, None]], axis=1)
    np.testing.assert_allclose(tr.rewards, nxt[..., fingertip_touch_indices()].sum(-1))


def test_dataset_follows_collection_conventions(setup, tmp_path):
    env, tr, targets = setup["env"], setup["traj"], setup["targets"]
    ds = control.to_dataset(env, tr, targets, np.arange(N), {"policy": "mpc:test"})
    path = tmp_path / "ds.npz"
    data_lib.save(path, ds)
    back = data_lib.load(path)
    np.testing.assert_array_equal(back.observations, tr.observations)
    np.testing.assert_array_equal(back.actions, tr.actions)
    assert back.sensor_names == env.sensor_names
    assert set(back.labels) >= {"shape_class", "size", "yaw", "position", "episode_index"}
    np.testing.assert_array_equal(back.labels["shape_class"], [0, 0])
    assert back.meta["num_unstable_dropped"] == 0 and back.meta["policy"] == "mpc:test"


def test_run_episodes_refuses_non_finite_params(setup):
    env, model, params = setup["env"], setup["model"], setup["params"]
    bad = jax.tree.map(lambda x: x, params)
    bad["net"]["predictor"]["hi"]["kernel"] = (
        bad["net"]["predictor"]["hi"]["kernel"].at[0, 0].set(jnp.nan)
    )
    cfg = control.ControlConfig(num_steps=T, noise=True)
    with pytest.raises(ValueError, match=r"model params\['net'\]\['predictor'\]\['hi'\]"):
        control.run_episodes(env, model, setup["planner"], setup["pcfg"], cfg, bad, 0, 1)
    with pytest.raises(ValueError, match="initial_action must be finite"):
        control.ControlConfig(initial_action=float("nan"))


def test_mpc_report_holds_each_episode_and_the_figure(tmp_path):
    from PIL import Image

    from preco_jax.control import mpc_run

    Image.new("RGB", (40, 30), (200, 10, 10)).save(tmp_path / "planned_vs_realised.png")
    summary = {
        "objective": "fingertip",
        "checkpoint": "runs/p",
        "checkpoint_step": 10,
        "num_episodes": 2,
        "num_steps": 5,
        "horizon": 3,
        "iterations": 2,
        "noise": "none",
        "reward": "sum of the 5 distal touch sensors",
        "reward_per_episode": [1.5, None],
        "mean_reward_per_episode": 1.5,
        "contact_fraction": 0.25,
        "shape_class": [0, 2],
        "scripted_reward_per_episode": [3.0, 2.0],
        "mean_mpc_over_scripted": 0.5,
        "identification": {
            "diagnostic": "runs/d",
            "uniform_ce": 1.0986,
            "num_episodes": 2,
            "by_step": [
                {
                    "step": 4,
                    "plan_accuracy": 1.0,
                    "reference_accuracy": 0.5,
                    "plan_ce": 0.25,
                    "reference_ce": 0.75,
                    "plan_lower_ce": 1.0,
                }
            ],
        },
    }
    md, html = mpc_run.write_report(str(tmp_path), summary)
    text = open(md).read()
    assert "| 0 | 1.50 | 3.00 | 0 |" in text and "| 1 | n/a | 2.00 | 2 |" in text
    assert "| 4 | 1.00 | 0.50 | 0.250 | 0.750 | 1.00 |" in text and "runs/d" in text
    with pytest.raises(ValueError, match="min_shape_entropy needs diagnostic="):
        mpc_run.MpcRunConfig(objective="min_shape_entropy")
    assert "MPC / scripted grasp on the same targets: 0.50" in text
    page = open(html).read()
    assert page.count("data:image/png;base64,") == 1 and "episode0.gif" not in page


def test_reward_ratio_uses_stable_pairs_and_is_undefined_without_scripted_touch():
    from preco_jax.control.mpc_run import reward_ratio

    nan = np.nan
    assert reward_ratio(np.array([2.0, nan, 4.0]), np.array([1.0, 5.0, nan])) == 2.0
    assert reward_ratio(np.array([3.0, 1.0]), np.array([0.0, 0.0])) is None
    assert reward_ratio(np.array([nan, 1.0]), np.array([1.0, nan])) is None
