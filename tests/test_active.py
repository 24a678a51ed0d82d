"""Active collection (paper Section 5.2): the buffer, the actors' use of the learner's
params, equal budgets, resume and NaN handling of a whole run, and the AxEnt objective.

The run tests share one compiled ``axent`` iteration of the ``smoke`` size (one target
class; the MJX closed loop compiles in about a minute on the 2-core CPU).
"""

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from preco_jax import budget, sharding
from preco_jax.active import buffer as buffer_lib
from preco_jax.active import run as run_lib
from preco_jax.active import sizes

# --- buffer -----------------------------------------------------------------------------


def _buf(b=2, e=1, t=6, capacity=6, batch=64, window=6):
    cfg = buffer_lib.BufferConfig(
        num_actors=b,
        episodes_per_add=e,
        episode_length=t,
        capacity=capacity,
        batch_size=batch,
        window=window,
        observation_size=2,
        action_size=1,
    )
    return buffer_lib.make_buffer(cfg)


def _episodes(first_id, b, e, t):
    """Episode ids ``first_id..`` coded in every observation (channel 0: id, 1: time)."""
    ids = first_id + np.arange(b * e).reshape(b, e)
    obs = np.stack(np.broadcast_arrays(ids[..., None], np.arange(t)[None, None]), -1)
    return buffer_lib.Episodes(
        jnp.asarray(obs, jnp.float32),
        jnp.asarray(ids[..., None, None] + 0.5 + np.zeros((b, e, t, 1)), jnp.float32),
    )


def _written_ids(buf, state, rng, draws):
    """Sampled windows' episode ids; asserts each window is one episode, in time order."""
    xs, us = jax.jit(buf.sample)(state, rng)
    xs, us = np.asarray(xs), np.asarray(us)
    ids = xs[:, 0, 0]
    assert np.all(xs[..., 0] == ids[:, None]), "a window mixes episodes"
    assert np.all(np.diff(xs[..., 1], axis=1) == 1), "a window is not consecutive steps"
    assert np.all(us[..., 0] == ids[:, None] + 0.5), "actions do not belong to the episode"
    return ids


def test_buffer_returns_only_written_episodes_uniformly():
    b, t = 2, 6
    buf = _buf(b=b, t=t, capacity=8, batch=4000)
    state = buf.init()
    assert not bool(buf.can_sample(state))
    state = buf.add(state, _episodes(1, b, 1, t))  # ids 1, 2
    state = buf.add(state, _episodes(3, b, 1, t))  # ids 3, 4
    assert int(buf.size(state)) == 4
    ids = _written_ids(buf, state, jax.random.PRNGKey(0), 4000)
    assert set(ids.tolist()) == {1, 2, 3, 4}, "a draw reached an unwritten slot (id 0)"
    counts = np.bincount(ids.astype(int), minlength=5)[1:]
    # Multinomial(4000, 1/4): sd of a count is sqrt(4000 * 1/4 * 3/4) = 27.4; 4.5 sd.
    assert np.all(np.abs(counts - 1000) < 4.5 * 27.4), counts


def test_buffer_ring_overwrites_the_oldest_and_stays_uniform():
    b, t = 2, 6
    buf = _buf(b=b, t=t, capacity=6, batch=6000)
    state = buf.init()
    for k in range(5):  # ids 1..10; capacity 6 keeps the last three adds: 5..10
        state = buf.add(state, _episodes(1 + 2 * k, b, 1, t))
    assert int(buf.size(state)) == 6
    ids = _written_ids(buf, state, jax.random.PRNGKey(1), 6000)
    assert set(ids.tolist()) == set(range(5, 11))
    counts = np.bincount(ids.astype(int), minlength=11)[5:]
    sd = np.sqrt(6000 * (1 / 6) * (5 / 6))
    assert np.all(np.abs(counts - 1000) < 4.5 * sd), counts


def test_buffer_windows_start_uniformly_inside_the_episode():
    t, win = 8, 3
    buf = _buf(b=1, t=t, capacity=2, batch=6000, window=win)
    state = buf.add(buf.init(), _episodes(1, 1, 1, t))
    xs, _ = jax.jit(buf.sample)(state, jax.random.PRNGKey(2))
    starts = np.asarray(xs)[:, 0, 1].astype(int)
    counts = np.bincount(starts, minlength=t)
    assert counts[t - win + 1 :].sum() == 0, "a window runs past the episode's end"
    n = t - win + 1
    assert np.all(np.abs(counts[:n] - 6000 / n) < 4.5 * np.sqrt(6000 * (1 / n) * (1 - 1 / n)))


def test_buffer_refuses_bad_settings():
    with pytest.raises(ValueError, match="capacity"):
        _buf(b=2, capacity=5)
    with pytest.raises(ValueError, match="window"):
        _buf(t=6, window=7)


# --- budgets ----------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["smoke", "small", "medium", "paper"])
def test_the_passive_counterpart_has_the_active_run_s_model_and_steps(name):
    """Fig. 6's passive model: the size's model, trained on 3-cycle scripted grasps of the
    awareness test's length, on the run's environment steps (to a whole episode) and for
    its learner steps."""
    from preco_jax.active import awareness, counterpart

    size = sizes.get_size(name)
    test_length = awareness.AWARENESS_SIZES[name].episode_length
    c = counterpart.counterpart(size, test_length)
    assert c.preco == size.preco and c.shape_classes == size.shape_classes
    assert c.episode_length == test_length and c.num_cycles == 3
    spent = size.active_config("axent").env_step_budget
    assert 0 <= c.env_steps - spent < c.episode_length
    assert c.num_steps == size.num_iterations * size.learner_steps
    assert c.test_episodes >= 2


def test_every_strategy_of_a_size_spends_the_same_budget():
    size = sizes.get_size("small")
    infos = [
        run_lib.run_info(size.active_config(s), 0)
        for s in ("indnoise", "cornoise", "axent", "axtask")
    ]
    assert len({i["env_step_budget"] for i in infos}) == 1
    assert all(run_lib.identity(i) == run_lib.identity(infos[0]) for i in infos)
    c = size.active_config("axent")
    assert (
        c.env_step_budget == (1 + c.num_iterations) * c.actors.num_actors * c.actors.episode_length
    )
    longer = dataclasses.replace(size, num_iterations=size.num_iterations + 1).active_config(
        "axent"
    )
    assert run_lib.identity(run_lib.run_info(longer, 0)) != run_lib.identity(infos[0])


# --- whole runs (one compiled smoke iteration) ------------------------------------------


@pytest.fixture(scope="module")
def smoke():
    return sizes.get_size("smoke").active_config("axent")


@pytest.fixture(scope="module")
def full_run(smoke, one_device, tmp_path_factory):
    wd = str(tmp_path_factory.mktemp("active") / "full")
    rec = run_lib.train(smoke, 0, wd, devices=one_device, log=lambda m: None)
    return wd, rec


def _final_state(config, wd, one_device):
    from preco_jax.active.loop import make_program
    from preco_jax.training.checkpoint import make_checkpointer

    prog = make_program(config.make_env(), config, sharding.data_mesh(one_device))
    ckpt = make_checkpointer(os.path.join(wd, "checkpoints"))
    try:
        state, meta = ckpt.restore_latest(prog.template())
    finally:
        ckpt.close()
    return state, meta


def test_run_spends_its_budget_and_fills_the_buffer(smoke, full_run, one_device):
    wd, rec = full_run
    state, meta = _final_state(smoke, wd, one_device)
    assert meta["step"] == smoke.num_iterations
    assert rec["env_steps"] == smoke.env_step_budget == int(state.env_steps)
    assert int(state.learner.step) == smoke.num_iterations * smoke.learner_steps
    assert rec["buffer_episodes"] == min(
        smoke.buffer_capacity, (1 + smoke.num_iterations) * smoke.actors.num_actors
    )
    lines = open(os.path.join(wd, "metrics.jsonl")).read().splitlines()
    assert len(lines) == smoke.num_iterations


def test_resume_after_a_stop_reproduces_the_run_bitwise(smoke, full_run, one_device, tmp_path):
    wd_full, _ = full_run
    wd = str(tmp_path / "resumed")
    with pytest.raises(budget.BudgetExceeded):  # stops after the first iteration's save
        run_lib.train(
            smoke, 0, wd, devices=one_device, log=lambda m: None, deadline=budget.Deadline(at=0.0)
        )
    first, meta = _final_state(smoke, wd, one_device)
    assert meta["step"] == 1
    run_lib.train(smoke, 0, wd, devices=one_device, log=lambda m: None)
    a, _ = _final_state(smoke, wd_full, one_device)
    b, _ = _final_state(smoke, wd, one_device)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))

    def strip(line):
        record = __import__("json").loads(line)
        return {k: v for k, v in record.items() if k not in ("seconds", "env_steps_per_s")}

    full = [strip(x) for x in open(os.path.join(wd_full, "metrics.jsonl"))]
    resumed = [strip(x) for x in open(os.path.join(wd, "metrics.jsonl"))]
    assert full == resumed


def test_actors_plan_with_the_newest_params(smoke, full_run, one_device):
    """From iteration 1's checkpoint, iteration 2 run twice with the same params and rng but
    a perturbed buffer: its learner then produces other params, and if the actors plan with
    them (the newest) the episodes they add differ; with the params from before the update
    they would be identical (same rng, same env)."""
    from preco_jax.active.loop import make_program
    from preco_jax.training.checkpoint import make_checkpointer

    wd, _ = full_run
    prog = make_program(smoke.make_env(), smoke, sharding.data_mesh(one_device))
    ckpt = make_checkpointer(os.path.join(wd, "checkpoints"))
    assert 1 in ckpt.steps()
    s1 = _restore_step(ckpt, prog.template(), 1)
    ckpt.close()
    exp = s1.buffer.experience
    other = s1.replace(
        buffer=s1.buffer.replace(experience={**exp, "observations": exp["observations"] * 1.05})
    )
    mesh = sharding.data_mesh(one_device)
    # Placed as ``run.train`` places it, so the compiled iteration is reused, not retraced.
    copy = lambda s: sharding.replicate(jax.tree.map(np.array, s), mesh)  # noqa: E731
    a, _ = prog.iteration(copy(s1))
    b, _ = prog.iteration(copy(other))
    t = smoke.actors.episode_length

    def new(s):
        actions = np.asarray(s.buffer.experience["actions"])
        return actions[:, (int(s.buffer.current_index) - t) % actions.shape[1] :][:, :t]

    assert np.max(np.abs(tree_diff(a.learner.params, b.learner.params))) > 0
    assert np.max(np.abs(new(a) - new(b))) > 1e-3
    # The passive part of the state is untouched by the params: same targets, same rng.
    np.testing.assert_array_equal(np.asarray(a.rng), np.asarray(b.rng))


def tree_diff(x, y):
    return np.concatenate(
        [
            np.ravel(np.asarray(p) - np.asarray(q))
            for p, q in zip(jax.tree.leaves(x), jax.tree.leaves(y), strict=True)
        ]
    )


def _restore_step(ckpt, template, step):
    """State of checkpoint ``step`` (the checkpointer restores only the newest)."""
    import orbax.checkpoint as ocp

    mgr = ocp.CheckpointManager(ckpt.directory)
    try:
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, template)
        out = mgr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))
    finally:
        mgr.close()
    return jax.tree.unflatten(jax.tree.structure(template), jax.tree.leaves(out.state))


def test_a_nan_stops_the_run_and_keeps_the_last_good_checkpoint(smoke, one_device, tmp_path):
    from preco_jax.training.train import NonFiniteError

    wd = str(tmp_path / "nan")

    def corrupt(it, state):
        if it == 1:  # before iteration 2: poison the params
            p = jax.tree.map(lambda x: x * jnp.nan, state.learner.params)
            return state.replace(learner=state.learner.replace(params=p))
        return state

    with pytest.raises(NonFiniteError, match=r"iteration 2.*Last good checkpoint: .*checkpoints/1"):
        run_lib.train(smoke, 0, wd, devices=one_device, log=lambda m: None, corrupt=corrupt)
    _, meta = _final_state(smoke, wd, one_device)
    assert meta["step"] == 1
    assert len(open(os.path.join(wd, "metrics.jsonl")).read().splitlines()) == 1


def test_a_workdir_of_another_run_is_refused(smoke, full_run, one_device):
    wd, _ = full_run
    other = dataclasses.replace(smoke, actors=dataclasses.replace(smoke.actors, strategy="axtask"))
    with pytest.raises(ValueError, match="different run.*strategy"):
        run_lib.train(other, 0, wd, devices=one_device, log=lambda m: None)


def test_axent_plans_raise_the_predicted_entropy_over_cornoise(smoke, full_run, one_device):
    """From the same filtered states of stored episodes, the AxEnt planner's controls give
    the trained model a higher predicted Renyi entropy over the horizon than CorNoise
    action sequences do (both feasible: projected from the last executed action)."""
    from preco_jax.active.actors import planner_cost
    from preco_jax.collection import policies
    from preco_jax.control.planner import PlannerConfig, make_planner, project

    wd, _ = full_run
    state, _ = _final_state(smoke, wd, one_device)
    params = state.learner.params
    model = run_lib.model_of(run_lib.run_info(smoke, 0))
    h_len, a = 8, smoke.model.action_size
    planner = make_planner(
        PlannerConfig(horizon=h_len, action_size=a, iterations=20),
        model.predict,
        planner_cost("axent", model),
    )
    noise = policies.make_cornoise_policy(a)
    xs = np.asarray(state.buffer.experience["observations"])[:, : smoke.actors.episode_length]
    us = np.asarray(state.buffer.experience["actions"])[:, : smoke.actors.episode_length]

    @jax.jit
    def compare(x, u, t, key):
        h_c, _ = model.filter(params, x, u)
        h, u_prev = h_c[t], u[t - 1]
        _, res = planner.plan(params, planner.init(u_prev), h)
        planned = -planner.rollout(params, h, res.controls)[1].sum()

        def noisy(k):
            seq = project(policies.actions(noise, k, h_len), u_prev)
            return -planner.rollout(params, h, seq)[1].sum()

        return planned, jax.vmap(noisy)(jax.random.split(key, 16))

    wins = []
    for i in range(xs.shape[0]):
        for t in (3, 6):
            planned, noisy = compare(xs[i], us[i], t, jax.random.PRNGKey(10 * i + t))
            assert float(planned) > float(np.mean(noisy)), (i, t, float(planned), np.asarray(noisy))
            wins.append(float(planned) > float(np.max(noisy)))
    assert np.mean(wins) >= 0.8, wins


def test_compare_evaluates_the_finished_runs_of_a_workdir(smoke, full_run, tmp_path):
    """``experiment.compare`` loads each finished run's params and writes the Fig. 5 and
    behaviours report; runs of another size are refused."""
    import shutil

    from preco_jax import io
    from preco_jax.active import experiment

    wd, rec = full_run
    root = tmp_path / "active"
    shutil.copytree(wd, experiment.run_dir(str(root), "axent", 0))
    with pytest.raises(ValueError, match="no finished"):
        experiment.compare("smoke", str(root), log=lambda m: None)
    io.write_json(os.path.join(experiment.run_dir(str(root), "axent", 0), "done.json"), rec)
    with pytest.raises(ValueError, match="not run at size 'small'"):
        experiment.compare("small", str(root), log=lambda m: None)
    result = experiment.compare("smoke", str(root), log=lambda m: None)
    out = root / "comparison"
    assert (out / "report.html").exists() and (out / "comparison.json").exists()
    saved = io.read_json(out / "comparison.json")
    n = sizes.get_size("smoke").eval_episodes
    assert len(saved["strategies"]["AxEnt"]["per_seed"][0]["reward_per_episode"]) == n
    assert set(result["behaviours"]["objectives"]) == {
        "max_entropy",
        "min_entropy",
        "max_fingertip",
    }
    # Fig. 6 against the passive counterpart: as many environment steps (to one episode)
    # and learner steps as the AxEnt run, on 3-cycle grasps of the test's length.
    from preco_jax.active import awareness

    passive = saved["awareness"]["counterpart"]
    test_length = awareness.AWARENESS_SIZES["smoke"].episode_length
    assert passive["episode_length"] == test_length and passive["num_cycles"] == 3
    assert 0 <= passive["env_steps"] - rec["env_steps"] < test_length
    assert passive["learner_steps"] == rec["learner_step"]
    assert "passive counterpart" in open(out / "report.md").read()


@pytest.mark.skipif(
    os.environ.get("PRECO_TEST_ACTIVE_SHARDING") != "1",
    reason="two more smoke-loop compiles, one over 2 devices (~10 min on a 2-core CPU); "
    "set PRECO_TEST_ACTIVE_SHARDING=1",
)
def test_loop_over_two_devices_matches_one_and_compiles_once(smoke, tmp_path):
    """The actors' and the learner's batches split over 2 devices give the one-device run
    (measured: params within 2.3e-7) and the iteration compiles once: a state leaving in
    other layouts than it came in would compile it again at the second call."""
    from preco_jax.active.loop import make_program

    cfg = dataclasses.replace(
        smoke,
        actors=dataclasses.replace(smoke.actors, num_actors=4),
        buffer_capacity=16,
        num_iterations=3,
    )
    runs = {}
    for n in (1, 2):
        wd = str(tmp_path / f"dev{n}")
        rec = run_lib.train(cfg, 0, wd, devices=jax.devices()[:n], log=lambda m: None)
        runs[n] = rec, run_lib.load_params(wd)[0]
        mesh = sharding.data_mesh(jax.devices()[:n])
        assert make_program(cfg.make_env(), cfg, mesh).iteration._cache_size() == 1, n
    (rec1, p1), (rec2, p2) = runs[1], runs[2]
    for k in ("env_steps", "buffer_episodes", "learner_step", "contact", "unstable_episodes"):
        assert rec1[k] == rec2[k], k
    np.testing.assert_allclose(rec1["learner_nll"], rec2["learner_nll"], rtol=1e-5)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, atol=1e-5), p1, p2)
