"""Tests for preco_jax.control.planner: projection, projected-Adam shooting, warm start, batching."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from preco_jax.control.planner import PlannerConfig, check_finite, make_planner, project

BOX, SLEW = 1.0, 0.1


def _naive_project(u, u_prev, box, slew):
    """The documented sequential clipping as a plain Python loop (float32, like the scan)."""
    u = np.asarray(u, np.float32)
    box, slew = np.float32(box), np.float32(slew)
    out = np.empty_like(u)
    prev = np.clip(np.asarray(u_prev, np.float32), -box, box)
    for t in range(u.shape[0]):
        lo = np.maximum(prev - slew, -box)
        hi = np.minimum(prev + slew, box)
        prev = np.clip(u[t], lo, hi)
        out[t] = prev
    return out


def _assert_feasible(u, u_prev, box=BOX, slew=SLEW, tol=1e-6):
    u = np.asarray(u, np.float64)
    prev = np.clip(np.asarray(u_prev, np.float64), -box, box)
    steps = np.diff(np.concatenate([prev[None], u], axis=0), axis=0)
    assert np.all(np.abs(u) <= box), np.abs(u).max()
    assert np.all(np.abs(steps) <= slew + tol), np.abs(steps).max()


def _random_cases(seed, n, t, a):
    """Raw controls spanning tiny to huge scales, and u_prev inside, on and outside the box."""
    rng = np.random.default_rng(seed)
    scale = 10.0 ** rng.uniform(-2, 3, size=(n, 1, 1))
    u = (rng.standard_normal((n, t, a)) * scale).astype(np.float32)
    u_prev = rng.uniform(-1, 1, size=(n, a)).astype(np.float32)
    edge = rng.choice([-BOX, BOX], size=(n, a)).astype(np.float32)
    kind = rng.integers(0, 3, size=(n, 1))
    u_prev = np.where(kind == 0, u_prev, np.where(kind == 1, edge, 3.0 * edge))
    return u, u_prev.astype(np.float32)


def test_project_is_feasible_and_matches_naive_loop():
    u, u_prev = _random_cases(0, 500, 15, 3)
    out = np.asarray(jax.jit(jax.vmap(project))(u, u_prev))
    for i in range(u.shape[0]):
        _assert_feasible(out[i], u_prev[i])
    for i in range(0, u.shape[0], 25):
        np.testing.assert_array_equal(out[i], _naive_project(u[i], u_prev[i], BOX, SLEW))


def test_project_leaves_feasible_inputs_unchanged():
    rng = np.random.default_rng(1)
    box, slew = np.float32(BOX), np.float32(SLEW)
    for _ in range(50):
        # A random walk with steps in {-slew, 0, +slew} or uniform, computed in float32
        # exactly as the feasibility intervals are, so boundary cases are hit exactly.
        u_prev = rng.choice([-box, box, np.float32(rng.uniform(-1, 1))], size=3)
        u_prev = u_prev.astype(np.float32)
        u, prev = np.empty((20, 3), np.float32), u_prev
        for t in range(20):
            step = np.where(
                rng.random(3) < 0.5,
                rng.choice([-slew, np.float32(0), slew], size=3),
                rng.uniform(-slew, slew, size=3).astype(np.float32),
            ).astype(np.float32)
            cand = prev + step
            prev = np.clip(cand, np.maximum(prev - slew, -box), np.minimum(prev + slew, box))
            u[t] = prev
        np.testing.assert_array_equal(np.asarray(project(u, u_prev)), u)
    # Idempotence on arbitrary inputs: a projected sequence is a fixed point.
    u, u_prev = _random_cases(2, 100, 10, 4)
    once = jax.vmap(project)(u, u_prev)
    np.testing.assert_array_equal(jax.vmap(project)(once, u_prev), once)


def test_project_jit_and_vmap_equal_unbatched():
    u, u_prev = _random_cases(3, 8, 12, 5)
    batched = jax.vmap(lambda a, b: project(a, b, 0.7, 0.05))(u, u_prev)
    jitted = jax.jit(project, static_argnums=(2, 3))
    for i in range(u.shape[0]):
        single = project(u[i], u_prev[i], 0.7, 0.05)
        np.testing.assert_array_equal(batched[i], single)
        np.testing.assert_array_equal(jitted(u[i], u_prev[i], 0.7, 0.05), single)
    # Per-coordinate bounds broadcast over actions.
    box = jnp.linspace(0.2, 1.0, 5)
    out = project(u[0], u_prev[0], box, 0.05)
    assert np.all(np.abs(np.asarray(out)) <= np.asarray(box))


# A linear-quadratic toy: x_{t+1} = A x_t + B u_t, C = |x_{t+1} - target|^2 + r |u_t|^2.
_T, _S, _A = 12, 3, 2
_AM = np.array([[0.9, 0.2, 0.0], [-0.2, 0.9, 0.1], [0.0, 0.0, 0.95]])
_BM = np.array([[0.5, 0.0], [0.0, 0.5], [0.3, -0.3]])
_R = 1.0


def _lin_dynamics(p, x, u):
    return p["A"] @ x + p["B"] @ u


def _quad_cost(p, x, u):
    return jnp.sum((x - p["target"]) ** 2) + _R * jnp.sum(u**2)


def _lq_params(target):
    return {
        "A": jnp.asarray(_AM, jnp.float32),
        "B": jnp.asarray(_BM, jnp.float32),
        "target": jnp.asarray(target, jnp.float32),
    }


def _lq_optimum(x0, target):
    """Unconstrained optimum by least squares on the stacked rollout X = F x0 + G U (float64)."""
    f = np.zeros((_T * _S, _S))
    g = np.zeros((_T * _S, _T * _A))
    for t in range(_T):
        f[t * _S : (t + 1) * _S] = np.linalg.matrix_power(_AM, t + 1)
        for k in range(t + 1):
            g[t * _S : (t + 1) * _S, k * _A : (k + 1) * _A] = (
                np.linalg.matrix_power(_AM, t - k) @ _BM
            )
    y = np.tile(target, _T) - f @ x0
    m = np.vstack([g, np.sqrt(_R) * np.eye(_T * _A)])
    b = np.concatenate([y, np.zeros(_T * _A)])
    u = np.linalg.lstsq(m, b, rcond=None)[0]
    return u.reshape(_T, _A), float(np.sum((g @ u - y) ** 2) + _R * np.sum(u**2))


def test_solver_reaches_known_unconstrained_optimum():
    x0, target = np.array([0.1, 0.0, -0.05]), np.array([0.4, 0.3, -0.2])
    u_star, j_star = _lq_optimum(x0, target)
    # Precondition: the constraints are inactive at the optimum (with u_prev := u_star[0]).
    assert np.abs(u_star).max() < 0.5 * BOX
    assert np.abs(np.diff(u_star, axis=0)).max() < 0.7 * SLEW
    config = PlannerConfig(horizon=_T, action_size=_A, iterations=300, learning_rate=0.05)
    planner = make_planner(config, _lin_dynamics, _quad_cost)
    state = planner.init(jnp.asarray(u_star[0], jnp.float32))
    _, result = jax.jit(planner.plan)(_lq_params(target), state, jnp.asarray(x0, jnp.float32))
    # Measured (CPU, float32): max |u - u*| = 1.0e-7, relative objective gap 4e-8.
    np.testing.assert_allclose(np.asarray(result.controls), u_star, atol=1e-4)
    assert abs(float(result.objective[-1]) - j_star) < 1e-5 * j_star
    obj = np.asarray(result.objective)
    assert obj.shape == (config.iterations + 1,)
    assert obj[-1] < obj[0] - 0.1
    np.testing.assert_allclose(obj[-1], float(result.costs.sum()), rtol=1e-6)
    # Predicted states are the rollout of the returned controls: h_1 .. h_T.
    x = x0
    for t in range(_T):
        x = _AM @ x + _BM @ u_star[t]
        np.testing.assert_allclose(np.asarray(result.hidden_states[t]), x, atol=1e-4)


def test_active_constraints_stay_feasible_and_improve_on_clipped_optimum():
    x0, target = np.array([0.0, 0.0, 0.0]), np.array([3.0, -2.5, 1.0])
    u_star, _ = _lq_optimum(x0, target)
    u_prev = jnp.array([0.8, -1.0], jnp.float32)
    assert np.abs(u_star).max() > BOX  # the box binds
    config = PlannerConfig(horizon=_T, action_size=_A, iterations=200, learning_rate=0.05)
    planner = make_planner(config, _lin_dynamics, _quad_cost)
    params = _lq_params(target)
    _, result = jax.jit(planner.plan)(params, planner.init(u_prev), jnp.zeros(3))
    _assert_feasible(result.controls, u_prev)
    assert np.any(np.isclose(np.abs(np.asarray(result.controls)), BOX))  # box active
    steps = np.abs(np.diff(np.asarray(result.controls), axis=0))
    assert np.any(np.isclose(steps, SLEW, atol=1e-6))  # slew active
    clipped = project(jnp.asarray(u_star, jnp.float32), u_prev)
    _, clipped_costs = planner.rollout(params, jnp.zeros(3), clipped)
    assert float(result.objective[-1]) < float(clipped_costs.sum())
    obj = np.asarray(result.objective)
    # Falls, then settles: projected Adam is not monotone, but ends within 1e-4 of its best.
    assert obj[-1] < 0.7 * obj[0]
    assert obj[-1] <= obj.min() * (1 + 1e-4)
    assert (
        obj[config.iterations // 4] < obj[0]
        and obj[config.iterations // 2] < obj[config.iterations // 4]
    )


# A small nonlinear system for warm-start and batching: h = tanh(W h + V u).
def _tanh_dynamics(p, h, u):
    return jnp.tanh(p["W"] @ h + p["V"] @ u)


def _tanh_cost(p, h, u):
    return jnp.sum((h - p["goal"]) ** 2) + 0.01 * jnp.sum(u**2)


def _tanh_params(seed=0, s=4, a=3):
    k1, k2, k3 = jax.random.split(jax.random.key(seed), 3)
    return {
        "W": 0.5 * jax.random.normal(k1, (s, s)),
        "V": jax.random.normal(k2, (s, a)),
        "goal": 0.5 * jax.random.normal(k3, (s,)),
    }


@pytest.mark.parametrize("reset_optimizer", [True, False])
def test_shift_is_exact_warm_start(reset_optimizer):
    config = PlannerConfig(
        horizon=6, action_size=3, iterations=5, learning_rate=0.1, reset_optimizer=reset_optimizer
    )
    planner = make_planner(config, _tanh_dynamics, _tanh_cost)
    params = _tanh_params()
    h0 = jnp.array([0.1, -0.2, 0.3, 0.0])
    state, result = planner.plan(params, planner.init(jnp.zeros(3)), h0)
    u_exec = result.controls[0]
    shifted = planner.shift(state, u_exec)
    np.testing.assert_array_equal(shifted.controls[:-1], state.controls[1:])
    np.testing.assert_array_equal(shifted.controls[-1], state.controls[-1])
    np.testing.assert_array_equal(shifted.u_prev, u_exec)
    # Adam's moments move with the controls; the step count does not.
    np.testing.assert_array_equal(shifted.opt_state[0].mu[:-1], state.opt_state[0].mu[1:])
    np.testing.assert_array_equal(shifted.opt_state[0].nu[-1], state.opt_state[0].nu[-1])
    assert int(shifted.opt_state[0].count) == config.iterations
    # The warm start is feasible w.r.t. the executed action, so planning starts from it
    # unchanged, and with a perfect model (next h_init = predicted h_1) its rollout
    # reproduces the old predicted states h_2 .. h_T.
    np.testing.assert_array_equal(project(shifted.controls, u_exec), shifted.controls)
    h1 = result.hidden_states[0]
    states, costs = planner.rollout(params, h1, shifted.controls)
    np.testing.assert_allclose(states[:-1], result.hidden_states[1:], atol=1e-6)
    np.testing.assert_allclose(costs[:-1], result.costs[1:], atol=1e-6)
    _, next_result = planner.plan(params, shifted, h1)
    np.testing.assert_allclose(next_result.objective[0], costs.sum(), rtol=1e-6)


def test_plan_batch_equals_per_environment_plans():
    config = PlannerConfig(horizon=8, action_size=3, iterations=10, learning_rate=0.1)
    planner = make_planner(config, _tanh_dynamics, _tanh_cost)
    params = _tanh_params(1)
    n = 4
    h = jax.random.normal(jax.random.key(2), (n, 4))
    u_prev = jax.random.uniform(jax.random.key(3), (n, 3), minval=-1.0, maxval=1.0)
    states = jax.vmap(planner.init)(u_prev)
    b_states, b_result = jax.jit(planner.plan_batch)(params, states, h)
    plan = jax.jit(planner.plan)
    assert b_result.controls.shape == (n, 8, 3)
    assert b_result.objective.shape == (n, 11)
    for i in range(n):
        state_i = jax.tree.map(lambda x, i=i: x[i], states)
        s_i, r_i = plan(params, state_i, h[i])
        np.testing.assert_allclose(b_result.controls[i], r_i.controls, atol=1e-5)
        np.testing.assert_allclose(b_result.objective[i], r_i.objective, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(b_result.hidden_states[i], r_i.hidden_states, atol=1e-5)
        np.testing.assert_allclose(b_states.controls[i], s_i.controls, atol=1e-5)
        _assert_feasible(b_result.controls[i], u_prev[i])
    # Objectives differ across environments: the batch is not one broadcast problem.
    assert np.ptp(np.asarray(b_result.objective[:, -1])) > 1e-3


def test_closed_loop_in_compiled_scan_follows_slew_and_replans():
    """The receding-horizon loop (plan, execute u[0], shift) runs inside jit + lax.scan."""
    config = PlannerConfig(horizon=5, action_size=3, iterations=8, learning_rate=0.1)
    planner = make_planner(config, _tanh_dynamics, _tanh_cost)
    params = _tanh_params(4)

    @jax.jit
    def episode(h0):
        def control_step(carry, _):
            state, h = carry
            state, result = planner.plan(params, state, h)
            u = result.controls[0]
            h = _tanh_dynamics(params, h, u)  # the "real system" is the model here
            return (planner.shift(state, u), h), (u, result.objective)

        init = (planner.init(jnp.zeros(3)), h0)
        _, (us, objectives) = jax.lax.scan(control_step, init, None, length=10)
        return us, objectives

    us, objectives = episode(jnp.zeros(4))
    _assert_feasible(us, jnp.zeros(3))
    assert np.all(np.isfinite(np.asarray(objectives)))
    assert np.abs(np.asarray(us)).max() > 0.05  # it actually moves


def test_non_finite_input_is_repaired_reported_and_refused_at_the_boundary():
    """A NaN in the warm start is replaced by 0 (the plan equals the one from the repaired
    warm start); a NaN state leaves the repaired warm start unoptimised; both stay finite."""
    config = PlannerConfig(horizon=6, action_size=3, iterations=4, learning_rate=0.1)
    planner = make_planner(config, _tanh_dynamics, _tanh_cost)
    params = _tanh_params(5)
    plan = jax.jit(planner.plan)
    h0 = jnp.array([0.1, -0.2, 0.3, 0.0])
    clean = planner.init(jnp.full(3, 0.2))
    poisoned = clean._replace(
        controls=clean.controls.at[2, 1].set(jnp.nan).at[4].set(jnp.inf),
        u_prev=clean.u_prev.at[0].set(jnp.nan),
    )
    repaired = clean._replace(
        controls=clean.controls.at[2, 1].set(0.0).at[4].set(0.0), u_prev=clean.u_prev.at[0].set(0.0)
    )
    s_bad, r_bad = plan(params, poisoned, h0)
    s_ref, r_ref = plan(params, repaired, h0)
    assert int(r_bad.repaired) == 1 + 3 + 1 and int(r_ref.repaired) == 0
    assert bool(r_bad.finite_state) and int(r_bad.skipped) == 0
    np.testing.assert_array_equal(r_bad.controls, r_ref.controls)
    np.testing.assert_array_equal(s_bad.u_prev, s_ref.u_prev)
    _assert_feasible(r_bad.controls, repaired.u_prev)

    s_nan, r_nan = plan(params, clean, h0.at[1].set(jnp.nan))
    assert not bool(r_nan.finite_state) and int(r_nan.skipped) == config.iterations
    np.testing.assert_array_equal(r_nan.controls, project(clean.controls, clean.u_prev))
    assert np.all(np.isfinite(np.asarray(s_nan.controls)))
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(s_nan.opt_state))
    # The next solve from a finite state is the clean one again: nothing NaN was carried.
    _, r_next = plan(params, planner.shift(s_nan, r_nan.controls[0]), h0)
    _, r_want = plan(params, planner.shift(clean, r_nan.controls[0]), h0)
    np.testing.assert_array_equal(r_next.controls, r_want.controls)

    check_finite({"h": h0}, "planner input")  # finite: no error
    with pytest.raises(ValueError, match=r"planner input\['h'\]: 1 non-finite value\(s\) of 4"):
        check_finite({"h": h0.at[1].set(jnp.nan)}, "planner input")
