"""The turntable rig (envs/shadow_turntable.py): layout, coupling, orientations, slip, the
grasp policy and collection into the dataset format. C MuJoCo only (no MJX compiles)."""

import dataclasses

import jax
import mujoco
import numpy as np
import pytest

import envs
from envs import shadow_hand_model as hm
from envs import shadow_turntable as st
from envs.mujoco_backend import MujocoBackend
from preco_jax import data as data_lib
from preco_jax.collection import collect, policies, shadow_data
from preco_jax.diagnostics.linear import sensor_groups
from preco_jax.training.model_eval import sensor_group

T = shadow_data.EPISODE_LENGTH


@pytest.fixture(scope="module")
def rig():
    return envs.make("shadow_turntable")


@pytest.fixture(scope="module")
def grasps(rig):
    """Six scripted episodes (seed 0): labels and actions [6, 81, 20] (one jit compile)."""
    policy = policies.make_policy("grasp", rig, T)
    targets, acts = collect.draw_episodes(rig, policy, 0, 0, 6, T)
    return targets, np.asarray(acts)


def _label(env, k: int) -> st.Turntable:
    limit = np.float32(np.mean(env.config.slip_limit)) if env.slip else np.float32(0)
    return st.Turntable(np.int32(k), st.orientation_angle(np, k), limit)


def _simulate(env, target, actions, probe=None):
    """A plain mj_step loop: obs [T, 69], contact [T], table yaw [T] (the truth the labels
    do not carry); with ``probe``, also ``probe(m, d)`` of every frame [T, ...]."""
    m = env.mj_model_for(target)
    d = mujoco.MjData(m)
    d.qpos[:] = env.initial_qpos(np, target)
    d.ctrl[:] = env.action_to_ctrl(np, env.initial_action)
    mujoco.mj_forward(m, d)
    obs, con, yaw, probed = [], [], [], []
    for t in range(len(actions)):
        o, c = env.observe(np, d.ctrl, d.sensordata)
        if probe is not None:
            probed.append(probe(m, d))
        obs.append(o)
        con.append(c)
        yaw.append(env.table_angle(d.xmat[env.table_body]))
        d.ctrl[:] = env.action_to_ctrl(np, actions[t])
        for _ in range(env.config.substeps):
            mujoco.mj_step(m, d)
    out = np.stack(obs), np.array(con), np.array(yaw)
    return out + (np.array(probed),) if probe is not None else out


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def test_layout_four_named_groups(rig):
    assert rig.observation_size == 69 and rig.action_size == 20
    assert len(rig.sensor_names) == 69 and len(set(rig.sensor_names)) == 69
    want = {"actions": 20, "angles": 24, "efforts": 20, "pressures": 5}
    groups = sensor_groups(rig.sensor_names)
    assert {k: len(v) for k, v in groups.items() if k != "all"} == want
    for name, sl in rig.sensor_slices.items():  # slices and names agree
        assert {sensor_group(n) for n in rig.sensor_names[sl]} == {name}
        assert list(range(69))[sl] == groups[name]
    m = rig.mj_model
    assert m.njnt == m.nq == 24 and m.nu == 20
    assert sum(m.actuator_trntype == mujoco.mjtTrn.mjTRN_TENDON) == 4  # the J0 tendons
    assert np.all(m.actuator_forcelimited) and np.all(m.actuator_forcerange[:, 1] > 0)
    assert np.all(m.jnt_limited)
    obs0 = MujocoBackend(rig).reset(jax.tree.map(lambda x: x[None], _label(rig, 3)))[2][0]
    np.testing.assert_allclose(  # at reset the actions group holds the rest pose
        obs0[rig.sensor_slices["actions"]], rig.action_to_ctrl(np, rig.initial_action), atol=1e-6
    )
    np.testing.assert_allclose(
        obs0[rig.sensor_slices["angles"]], rig.initial_qpos(np, None), atol=1e-3
    )


def test_make_rejects_bad_config():
    with pytest.raises(ValueError, match="unknown config key 'slipp'"):
        envs.make("shadow_turntable", slipp=True)
    with pytest.raises(ValueError, match="slip_limit"):
        envs.make("shadow_turntable", slip_limit=(0.3, 0.1))


def test_coupled_joints_move_together():
    """J0 drives J1 + J2; in free air (the hand raised off the wedge) the two share it."""
    rig = envs.make("shadow_turntable", palm_height=0.25)
    u = np.tile(rig.initial_action, (T, 1))
    for f in hm.FINGERS:
        a = hm.ACTUATORS.index(f + "J0")
        u[:, a] = rig.ctrl_to_action(np, np.full(20, 1.6))[a]
    obs, con, _ = _simulate(rig, _label(rig, 0), u[:30])
    assert not con.any()  # nothing touched
    angles = dict(zip(hm.JOINTS, obs[-1, rig.sensor_slices["angles"]], strict=True))
    for f in hm.FINGERS:
        j1, j2 = angles[f + "J1"], angles[f + "J2"]
        assert abs(j1 - j2) < 0.02 and abs(j1 + j2 - 1.6) < 0.05, (f, j1, j2)
        assert abs(angles[f + "J3"]) < 0.05  # the knuckle stayed where it was told


def test_fingers_cannot_meet(rig):
    """Anywhere in the joint ranges (J1 = J2, as coupled) neighbouring fingers keep apart."""
    m, d = rig.mj_model, mujoco.MjData(rig.mj_model)
    lo, hi = m.jnt_range[:, 0], m.jnt_range[:, 1]
    rng = np.random.default_rng(0)

    def geoms(f):
        names = [f"{f}_{s}" for s in ("proximal", "middle", "distal")]
        return [m.geom(n).id for n in names + (["LF_metacarpal"] if f == "LF" else [])]

    pairs = [(geoms(a), geoms(b)) for a, b in zip(hm.FINGERS[:-1], hm.FINGERS[1:], strict=True)]
    closest, fromto = np.inf, np.zeros(6)
    for k in range(400):
        u = rng.uniform(size=m.nq)
        q = lo + (np.round(u) if k % 2 else u) * (hi - lo)  # corners and interior
        for f in hm.FINGERS:
            q[m.joint(f + "J1").id] = q[m.joint(f + "J2").id]
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        for ga, gb in pairs:
            for g1 in ga:
                for g2 in gb:
                    closest = min(closest, mujoco.mj_geomDistance(m, d, g1, g2, 0.05, fromto))
    assert closest > 0, closest


def test_thumb_does_not_pass_through_fingers(rig, grasps):
    """The thumb opposes the fingers, so no joint range keeps it apart from them: it must
    collide with them (without the thumb-finger contacts the scripted grasps pushed it up
    to 16 mm deep into a finger, silently). Soft contacts allow a few mm."""
    m = rig.mj_model
    thumb = [m.geom(f"TH_{s}").id for s in ("proximal", "middle", "distal")]
    fingers = [m.geom(f"{f}_{s}").id for f in hm.FINGERS for s in ("proximal", "middle", "distal")]
    fromto = np.zeros(6)

    def gap(m, d):
        return min(mujoco.mj_geomDistance(m, d, a, b, 0.05, fromto) for a in thumb for b in fingers)

    targets, acts = grasps
    gaps = np.stack(
        [
            _simulate(rig, jax.tree.map(lambda x, i=i: np.asarray(x)[i], targets), acts[i], gap)[3]
            for i in range(len(acts))
        ]
    )
    assert gaps.min() > -0.004, gaps.min()
    assert (gaps < 0.002).any()  # the thumb does reach the fingers in these grasps


def test_all_orientations_reachable_and_table_at_angle(rig):
    keys = jax.random.split(jax.random.PRNGKey(0), 6000)
    drawn = jax.jit(jax.vmap(rig.sample_target))(keys)
    k = np.asarray(drawn.orientation)
    assert set(k.tolist()) == set(range(st.NUM_ORIENTATIONS))
    np.testing.assert_allclose(np.asarray(drawn.angle), 2 * np.pi * k / 255, atol=1e-6)
    angles = st.orientation_angle(np, np.arange(255))
    assert np.min(np.diff(angles)) > 0.9 * 2 * np.pi / 255 and angles[-1] < 2 * np.pi
    assert not np.any(np.asarray(drawn.slip_limit))  # no slip by default
    tall = hm.wedge_vertices(rig.config.geometry.wedge_size)[4:6].mean(0)  # tall end, table frame
    for i in (0, 1, 100, 254):
        m = rig.mj_model_for(_label(rig, i))
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        want = 2 * np.pi * i / 255
        assert abs(_wrap(rig.table_angle(d.xmat[rig.table_body]) - want)) < 1e-5
        tip = d.xpos[rig.table_body] + d.xmat[rig.table_body].reshape(3, 3) @ tall
        centre = np.asarray(rig.config.geometry.turntable_centre)
        assert abs(_wrap(np.arctan2(*(tip[:2] - centre)[::-1]) - want)) < 1e-5


def test_orientation_changes_contact_at_grasp_peak(rig, grasps):
    acts = grasps[1][0]
    peak = 20  # u_19 is the first grasped pose
    sl = rig.sensor_slices
    runs = [_simulate(rig, _label(rig, k), acts)[:2] for k in (0, 64)]  # 0 and 90 degrees
    (obs_a, con_a), (obs_b, con_b) = runs
    assert con_a[peak] and con_b[peak]
    dp = np.abs(obs_a[peak, sl["pressures"]] - obs_b[peak, sl["pressures"]]).max()
    de = np.abs(obs_a[peak, sl["efforts"]] - obs_b[peak, sl["efforts"]]).max()
    assert dp > 1.0 and de > 0.05, (dp, de)  # N, N m
    # Same commands, so the actions group is the same: the difference is the wedge's.
    np.testing.assert_array_equal(obs_a[:, sl["actions"]], obs_b[:, sl["actions"]])


def test_episode_has_two_grasp_release_cycles(rig, grasps):
    targets, acts = grasps
    assert acts.shape == (6, T, 20) and np.all(np.abs(acts) <= 1)
    # Linear between keyframes, 20 steps each: second differences vanish inside segments.
    second = np.abs(np.diff(acts, 2, axis=1))  # [N, T-2, A]
    inside = np.ones(T - 2, bool)
    inside[[18, 38, 58, 78]] = False  # the kinks at u_19, u_39, u_59, u_79
    assert second[:, inside].max() < 1e-5 and second[:, ~inside].max() > 1e-2
    step0 = acts[:, 0] - rig.initial_action  # the first step is 1/20 of the way to g_1
    np.testing.assert_allclose(20 * step0, acts[:, 19] - rig.initial_action, atol=1e-5)
    np.testing.assert_array_equal(acts[:, 79], acts[:, 80])  # r_2 held
    obs, con = MujocoBackend(rig).rollout(targets, acts)
    assert obs.shape == (6, T, 69)
    pressure = obs[..., rig.sensor_slices["pressures"]].sum(-1)
    assert con[:, [20, 60]].all() and not con[:, [0, 40, 80]].any()
    assert np.all(pressure[:, 20] > 5) and np.all(pressure[:, 60] > 5)
    # obs[t + 1] carries the command u_t.
    np.testing.assert_allclose(
        obs[:, 1:, rig.sensor_slices["actions"]], rig.action_to_ctrl(np, acts[:, :-1]), atol=1e-6
    )
    # The backend is the plain stepping loop, batched.
    one = jax.tree.map(lambda x: np.asarray(x)[2], targets)
    obs_loop, con_loop, _ = _simulate(rig, one, acts[2])
    np.testing.assert_allclose(obs[2], obs_loop, atol=1e-5)
    np.testing.assert_array_equal(con[2], con_loop)


def test_slip_rotates_the_table_only_when_on(rig, grasps):
    acts = grasps[1]  # the slip option leaves the control ranges, so the same grasps apply
    for i in range(4):  # default: the table stays at the drawn angle
        _, _, yaw = _simulate(rig, _label(rig, 40 * i), acts[i])
        assert np.ptp(yaw) == 0 and abs(_wrap(yaw[0] - 2 * np.pi * 40 * i / 255)) < 1e-6
    slippy = envs.make("shadow_turntable", slip=True)
    assert slippy.mj_model.nq == 25  # the hinge; still 24 angles observed
    targets = jax.vmap(slippy.sample_target)(jax.random.split(jax.random.PRNGKey(3), 6))
    limits = np.asarray(targets.slip_limit)
    assert np.all((limits >= np.deg2rad(10)) & (limits <= np.deg2rad(20)))
    np.testing.assert_array_equal(slippy.ctrl_range, rig.ctrl_range)
    slips = []
    for i in range(6):
        target = jax.tree.map(lambda x, i=i: np.asarray(x)[i], targets)
        obs, _, yaw = _simulate(slippy, target, acts[i])
        assert obs.shape == (T, 69)
        slip = _wrap(yaw - float(target.angle))
        assert np.abs(slip).max() <= limits[i] + np.deg2rad(0.5)  # stopped at the limit
        slips.append(abs(slip[-1]))
    assert max(slips) > np.deg2rad(5), np.rad2deg(slips)  # some firm grasp turned it
    assert min(slips) < np.deg2rad(1), np.rad2deg(slips)  # and a light one did not


def test_model_fields_need_no_set_const():
    """The per-episode fields (table yaw, slip stops) leave compile-time constants as they
    are, so the MJX path, which cannot rerun mj_setConst, sees the right model."""
    env = envs.make("shadow_turntable", slip=True)
    for k in (0, 77, 200):
        m = env.mj_model_for(_label(env, k))
        fresh = mujoco.MjModel.__copy__(m)
        mujoco.mj_setConst(fresh, mujoco.MjData(fresh))
        for f in (
            "body_invweight0",
            "dof_invweight0",
            "dof_M0",
            "body_subtreemass",
            "tendon_invweight0",
        ):
            np.testing.assert_allclose(
                getattr(m, f), getattr(fresh, f), rtol=1e-6, atol=1e-9, err_msg=f
            )


def test_collected_splits_validate(rig, tmp_path):
    size = shadow_data.get_size("tiny")
    logs = []
    train, test = shadow_data.collect_splits(rig, size, 0, str(tmp_path), log=logs.append)
    for name, n, part in (("train", 6, train), ("test", 3, test)):
        ds = data_lib.load(tmp_path / f"{name}.npz")  # validates
        assert ds.num_episodes == n and ds.episode_length == T
        assert ds.sensor_names == rig.sensor_names and ds.actions.shape == (n, T, 20)
        assert ds.meta["env"] == "shadow_turntable" and ds.meta["split"] == name
        np.testing.assert_array_equal(ds.observations, part.observations)
        k = ds.labels["orientation"]
        np.testing.assert_allclose(ds.labels["angle"], 2 * np.pi * k / 255, atol=1e-6)
        assert np.all(ds.labels["shape_class"] == 0) and "phase" not in ds.labels
    np.testing.assert_array_equal(test.labels["episode_index"], [0, 1, 2])
    assert len(set(train.labels["orientation"]) | set(test.labels["orientation"])) > 5
    assert not (tmp_path / "episodes.npz.parts").exists()  # chunks assembled and removed
    with pytest.raises(ValueError, match="unknown shadow data size 'huge'"):
        shadow_data.get_size("huge")
    with pytest.raises(ValueError, match="needs the shadow_turntable env"):
        shadow_data.collect_splits(envs.make("mpl_hand"), size, 0, str(tmp_path))
    bad = dataclasses.replace(size, num_test=0)
    with pytest.raises(ValueError, match="num_test must be >= 1"):
        shadow_data.collect_splits(rig, bad, 0, str(tmp_path))
