"""The MPL hand: layout, target randomisation, touch, and MJX against C MuJoCo."""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs import mpl_hand_model as hm
from envs.mpl_hand import fingertip_touch_indices
from envs.mujoco_backend import MujocoBackend
from envs.target import MODEL_FIELDS, model_fields
from preco_jax.collection import collect, policies, rollout
from preco_jax.collection.grasp_quality import grasp_quality

T_MJX = 30  # control steps of the shared MJX rollout: the grasp closes on the target by then


@pytest.fixture(scope="session")
def mjx_vs_c(env):
    """One compiled MJX rollout (the expensive part) and the C rollout of the same episodes."""
    n = 3
    policy = policies.make_policy("grasp", env, T_MJX)
    targets, acts = collect.draw_episodes(env, policy, 7, 0, n, T_MJX)
    obs_mjx, con_mjx = jax.device_get(rollout.mjx_rollout_jit(env, targets, acts))
    obs_c, con_c = MujocoBackend(env).rollout(targets, np.asarray(acts))
    return targets, np.asarray(acts), obs_mjx, con_mjx, obs_c, con_c


def test_layout(env):
    assert env.observation_size == 132 and env.action_size == 13
    assert len(env.sensor_names) == 132 == len(set(env.sensor_names))
    assert env.mj_model.njnt == 23 and env.mj_model.nu == 13  # 22 hand joints + target
    sizes = {k: s.stop - s.start for k, s in env.sensor_slices.items()}
    assert sizes == {
        "jointpos": 22,
        "jointvel": 22,
        "actuatorpos": 13,
        "actuatorvel": 13,
        "actuatorfrc": 13,
        "accelerometer": 15,
        "gyro": 15,
        "touch": 19,
    }
    assert (
        env.sensor_names[0] == "jointpos_wrist_PRO" and env.sensor_names[-1] == "touch_pinky_distal"
    )
    # The model's own sensor order matches the names we hand out.
    m = env.mj_model
    expanded = []
    for i in range(m.nsensor):
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_SENSOR, i)
        expanded += [f"{name}_{ax}" for ax in "xyz"] if m.sensor_dim[i] == 3 else [name]
    assert tuple(expanded) == env.sensor_names
    assert [env.sensor_names[i] for i in fingertip_touch_indices()] == [
        f"touch_{d}_distal" for d in hm.DIGITS
    ]
    assert env.dt == pytest.approx(0.02)


def test_make_rejects_unknown_keys():
    with pytest.raises(ValueError, match="unknown config key"):
        envs.make("mpl_hand", not_a_field=1)
    with pytest.raises(ValueError, match="unknown environment"):
        envs.make("no_such_env")
    with pytest.raises(ValueError, match="shape_classes"):
        envs.make("mpl_hand", shape_classes=(3,))


def test_coupling_one_motor_flexes_the_finger(env):
    m = env.mj_model
    d = mujoco.MjData(m)
    d.ctrl[:] = env.action_to_ctrl(np, -np.ones(13))
    d.ctrl[list(hm.ACTUATORS).index("index_MCP")] = 1.0
    for _ in range(200):
        mujoco.mj_step(m, d)
    q = {
        j: d.qpos[m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)]]
        for j in hm.JOINTS
    }
    assert q["index_MCP"] == pytest.approx(1.0, abs=0.05)
    assert q["index_PIP"] == pytest.approx(q["index_MCP"], abs=0.03)
    assert q["index_DIP"] == pytest.approx(1.14 * q["index_PIP"], abs=0.03)
    assert abs(q["middle_MCP"]) < 0.01  # other fingers stay put


def test_thumb_opposes_fingers(env):
    """Closed, the thumb tip comes under the palm towards the fingertips, not away."""
    m = env.mj_model
    d = mujoco.MjData(m)
    cfg = policies.hand_grasp_config(env, 150)
    d.ctrl[:] = env.action_to_ctrl(np, np.asarray(cfg.closed_action))
    d.qpos[env.target_qposadr] = 1.0  # target out of the way
    for _ in range(300):
        mujoco.mj_step(m, d)
    site = lambda n: d.site_xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n)]  # noqa: E731
    palm_z = d.xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "palm")][2]
    thumb, index = site("thumb_imu"), site("index_imu")
    assert thumb[2] < palm_z - 0.03  # below the palm, on the palmar side
    assert np.linalg.norm(thumb - index) < 0.08


def test_model_fields_match_mj_setconst(env):
    """Our closed forms for the target's derived constants equal MuJoCo's own."""
    for i in range(6):
        t = jax.tree.map(np.asarray, env.sample_target(jax.random.PRNGKey(i)))
        m = mujoco.MjModel.__copy__(env.mj_model)
        for k, v in model_fields(np, t, env._base_np, *env._target_index).items():
            getattr(m, k)[:] = v
        ref = mujoco.MjModel.__copy__(m)
        mujoco.mj_setConst(ref, mujoco.MjData(ref))
        for k in MODEL_FIELDS:
            np.testing.assert_allclose(
                getattr(m, k), getattr(ref, k), rtol=1e-5, atol=1e-7, err_msg=k
            )


def test_targets_cover_shapes_and_labels_match_geometry(env):
    targets = jax.vmap(env.sample_target)(jax.random.split(jax.random.PRNGKey(0), 60))
    cls = np.asarray(targets.shape_class)
    assert set(cls) == {0, 1, 2}
    for i in range(0, 60, 7):
        t = jax.tree.map(lambda x, i=i: np.asarray(x[i]), targets)
        m = env.mj_model_for(t)
        gid = env.target_geoms[int(t.shape_class)]
        assert (
            m.geom_type[gid]
            == [
                mujoco.mjtGeom.mjGEOM_BOX,
                mujoco.mjtGeom.mjGEOM_CYLINDER,
                mujoco.mjtGeom.mjGEOM_ELLIPSOID,
            ][int(t.shape_class)]
        )
        expect = t.size if t.shape_class != 1 else [t.size[0], t.size[2], 0.0]
        np.testing.assert_allclose(m.geom_size[gid], expect, rtol=1e-6)
        for k, other in env.target_geoms.items():
            if k != t.shape_class:
                assert np.all(m.geom_size[other][: 3 if k != 1 else 2] < 2e-3)
        # It rests on the table: after settling, its centre sits at its half height.
        d = mujoco.MjData(m)
        d.qpos[:] = env.initial_qpos(np, t)
        for _ in range(100):
            mujoco.mj_step(m, d)
        z = d.qpos[env.target_qposadr + 2]
        assert z == pytest.approx(float(t.size[2]), abs=2e-3)


def test_hidden_target_not_in_open_hand_observation(env):
    """With the hand open, different targets give the same observation: y stays hidden."""
    backend = MujocoBackend(env)
    targets = jax.vmap(env.sample_target)(jax.random.split(jax.random.PRNGKey(3), 6))
    acts = -np.ones((6, 5, 13), np.float32)
    obs, contact = backend.rollout(targets, acts)
    assert not contact.any()
    np.testing.assert_allclose(obs, np.broadcast_to(obs[:1], obs.shape), atol=1e-6)


def test_grasp_quality_on_a_small_sample(env, grasp_chunk):
    """At the grasp peak >= 4 of 5 digits touch in >= 80% of grasps; none when fully open."""
    ds = grasp_chunk
    assert ds.num_episodes == 24  # nothing went unstable
    q = grasp_quality(ds)
    assert set(q["cycles"][0]["by_shape"]) == set(hm.SHAPE_NAMES)
    assert q["fraction_ok_all_cycles"] >= 0.8
    assert q["open_steps"] > 0 and q["open_steps_with_touch"] == 0
    assert q["cycles"][0]["fraction_ok"] >= 0.9  # the first grasp, before the target drifts
    touch = ds.observations[..., env.sensor_slices["touch"]]
    assert touch[ds.labels["phase"] == 2].max() > 0.5


def test_hand_opens_fully_between_grasps(grasp_chunk):
    """After each grasp the fingers come back to the open pose before the next one, so
    "open" steps carry no trace of the shape just held (too weak finger motors once kept
    the fingers bent by 0.1-0.5 rad, shape-dependently, through every open step)."""
    ds = grasp_chunk
    phase, cls = ds.labels["phase"], ds.labels["shape_class"]
    length = 200 // 3
    for c in (1, 2):  # open runs after a grasp
        n_open = (phase[:, c * length : (c + 1) * length] == 0).sum(1)
        assert np.mean(n_open >= 5) >= 0.9, n_open
    after = (phase == 0) & (np.arange(200) >= length)[None]
    names = ds.sensor_names
    digits = [i for i, n in enumerate(names) if n.startswith("jointpos_") and "wrist" not in n]
    q = ds.observations[..., digits]
    means = np.stack([q[after & (cls == k)[:, None]].mean(0) for k in range(3)])  # [3, 19]
    assert np.ptp(means, axis=0).max() < 2 * collect.OPEN_POS_TOL


def test_mjx_reset_matches_c(env, mjx_vs_c):
    """The MJX reset (step 0 of the shared rollout: ``reset_with_target`` under vmap, no
    compile of its own) equals C MuJoCo's reset of the same targets."""
    targets, _, obs_mjx, con_mjx, _, _ = mjx_vs_c
    _, _, obs0 = MujocoBackend(env).reset(targets)
    assert obs_mjx.shape[-1] == 132 and obs0.shape == obs_mjx[:, 0].shape
    np.testing.assert_allclose(obs_mjx[:, 0], obs0, atol=1e-5)
    assert not con_mjx[:, 0].any()


def test_backends_agree(env, mjx_vs_c):
    """Same state and actions -> same sensors: tight before contact, looser after.

    Before any contact the two differ only by float32 (MJX) vs float64 (C) arithmetic;
    once the hand touches the target their contact sets differ (e.g. capsule-box contact
    points), so trajectories drift apart by up to a few 1e-2 rad within 30 steps.
    """
    targets, acts, obs_mjx, con_mjx, obs_c, con_c = mjx_vs_c
    pos = env.sensor_slices["jointpos"]
    np.testing.assert_allclose(obs_mjx[:, 0], obs_c[:, 0], atol=1e-5)  # reset: exact up to float32
    first_touch = int(np.argmax(con_c.any(0))) if con_c.any() else T_MJX
    assert first_touch > 3
    np.testing.assert_allclose(
        obs_mjx[:, :first_touch, pos], obs_c[:, :first_touch, pos], atol=5e-3
    )
    np.testing.assert_allclose(obs_mjx[..., pos], obs_c[..., pos], atol=0.06)
    assert (con_mjx == con_c).mean() >= 0.85
    assert con_c.any() and con_mjx.any()  # the grasp did reach the target in both


def test_mjx_step_vmaps_and_flags_contact(env, mjx_vs_c):
    _, _, obs_mjx, con_mjx, _, _ = mjx_vs_c
    touch = obs_mjx[..., env.sensor_slices["touch"]]
    np.testing.assert_array_equal(con_mjx, touch.max(-1) > 0)
    assert np.all(np.isfinite(obs_mjx))


def test_action_mapping_is_affine_and_clipped(env):
    lo, hi = env._ctrl_lo, env._ctrl_hi
    np.testing.assert_allclose(env.action_to_ctrl(np, -np.ones(13)), lo)
    np.testing.assert_allclose(env.action_to_ctrl(np, np.ones(13)), hi)
    np.testing.assert_allclose(env.action_to_ctrl(np, np.zeros(13)), (lo + hi) / 2, rtol=1e-6)
    np.testing.assert_allclose(env.action_to_ctrl(jnp, 5 * jnp.ones(13)), hi)


def test_config_is_frozen(env):
    with pytest.raises(dataclasses.FrozenInstanceError):
        env.config.substeps = 2
