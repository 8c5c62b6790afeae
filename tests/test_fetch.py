"""The Fetch family (ood_suite.envs.fetch): spaces, goals, extra blocks, mass, camera."""
from __future__ import annotations

import math

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import ood_suite
from ood_suite import shifts

FETCH_IDS = [i for i in ood_suite.env_ids() if "/Fetch" in i]
TRAIN_IDS = [f"OOD/{t}-Train-v0" for t in ("FetchReach", "FetchPush", "FetchSlide")]


def make(env_id, **kwargs):
    return gym.make(env_id, **kwargs).unwrapped


def red_pixels(frame):
    f = frame.astype(int)
    return (f[..., 0] > 150) & (f[..., 1] < 80) & (f[..., 2] < 80)


def gl_camera_frame(env, size=64):
    """The camera frame of the last render, read from the renderer's GL scene camera."""
    cam = env._renderers[size].scene.camera[0]
    forward, up = np.array(cam.forward, np.float64), np.array(cam.up, np.float64)
    return np.stack([np.cross(forward, up), up, -forward], axis=1)


@pytest.fixture(scope="module")
def push_state():
    env = make("OOD/FetchPush-Train-v0", obs_mode="state")
    yield env
    env.close()


# ---- the Gymnasium contract ------------------------------------------------------------
def test_fetch_ids_are_the_catalog_ones():
    assert len(FETCH_IDS) == 17
    assert set(i.split("-")[1] for i in FETCH_IDS) == {
        "Train", "UnseenView", "UnseenObject", "UnseenGoal", "UnseenGravity",
        "UnseenFriction", "HeavyBlock"}


@pytest.mark.parametrize("env_id", FETCH_IDS)
@pytest.mark.parametrize("obs_mode", ["both", "state"])
def test_check_env(env_id, obs_mode):
    # The render check runs the same code for every ID: once per task is enough (pixels
    # mode of every ID is checked in test_suite_envs.py).
    render = obs_mode == "both" and env_id.endswith("-Train-v0")
    env = make(env_id, obs_mode=obs_mode, render_mode="rgb_array")
    check_env(env, skip_render_check=not render)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert env.action_space == gym.spaces.Box(-1, 1, (4,), np.float32)
    assert isinstance(env.model, mujoco.MjModel) and isinstance(env.data, mujoco.MjData)
    assert env.model is env.base_env.model and env.data is env.base_env.data
    assert {"elevation", "camera_heading", "goal", "goal_radius", "workspace_radius",
            "masses", "n_objects"} <= set(info["context"])
    if obs_mode == "both":
        assert obs["pixels"].shape == (64, 64, 3) and obs["pixels"].dtype == np.uint8
        np.testing.assert_array_equal(env.render(), obs["pixels"])  # cached, not re-rendered
    env.close()


def test_state_layout_reward_success_and_50_step_episodes(push_state):
    env = push_state
    state, info = env.reset(seed=4)
    assert state.dtype == np.float64 and state.shape == (28,)
    np.testing.assert_array_equal(state[-3:], env.base_env.goal)      # desired goal last
    np.testing.assert_array_equal(state[3:6], env.data.site_xpos[
        mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_SITE, "object0")])
    assert info["is_success"] == 0.0
    rng = np.random.default_rng(0)
    for t in range(1, 50):
        state, reward, terminated, truncated, info = env.step(
            rng.uniform(-1, 1, 4).astype(np.float32))
        dist = np.linalg.norm(state[3:6] - state[-3:])
        assert reward == pytest.approx(-dist, abs=1e-12)
        assert info["is_success"] == float(dist < 0.05)
        assert not terminated and not truncated
    # the reward and success follow our goal: put it on the block (the 50th, last step)
    env.set_goal(env.data.xpos[env._object0].copy())
    _, reward, terminated, truncated, info = env.step(np.zeros(4, np.float32))
    assert reward > -0.01 and info["is_success"] == 1.0
    assert not terminated and truncated


def test_reach_state_is_13_and_action_repeat_other_than_1_is_refused():
    env = make("OOD/FetchReach-Train-v0", obs_mode="state")
    assert env.observation_space.shape == (13,)
    assert env.metadata["render_fps"] == 25
    env.close()
    with pytest.raises(ValueError, match="action_repeat"):
        make("OOD/FetchReach-Train-v0", action_repeat=2)


# ---- goals ----------------------------------------------------------------------------
@pytest.mark.parametrize("variant, band", [("UnseenGoal", (0.8, 1.0)), ("Train", (0.0, 0.5))])
def test_reach_goals_lie_in_their_spherical_shell(variant, band):
    env = make(f"OOD/FetchReach-{variant}-v0", obs_mode="state")
    base = env.base_env
    centre, radius = base.initial_gripper_xpos.copy(), 0.15
    us, angles, heights = [], [], []
    for seed in range(1000):
        state, info = env.reset(seed=seed)
        ctx = info["context"]
        goal = state[-3:]
        r = float(np.linalg.norm(goal - centre))                    # measured, in 3-D
        assert r == pytest.approx(ctx["goal_radius"], abs=1e-12)
        assert band[0] * radius - 1e-12 <= r <= band[1] * radius + 1e-12
        np.testing.assert_array_equal(goal, ctx["goal"])
        lo, hi = band[0] * radius, band[1] * radius
        us.append((r ** 3 - lo ** 3) / (hi ** 3 - lo ** 3))
        angles.append(math.atan2(goal[1] - centre[1], goal[0] - centre[0]))
        heights.append((goal[2] - centre[2]) / r)
    assert ctx["workspace_radius"] == 0.15
    np.testing.assert_allclose(ctx["goal_center"], centre)
    assert np.mean(us) == pytest.approx(0.5, abs=0.03)               # uniform in volume
    assert np.histogram(angles, bins=4, range=(-math.pi, math.pi))[0].min() > 200
    # a uniform direction: cos of the polar angle is uniform on [-1, 1]
    assert np.histogram(heights, bins=4, range=(-1, 1))[0].min() > 200
    env.close()


@pytest.mark.parametrize("task, offset, radius", [("FetchPush", 0.0, 0.15),
                                                  ("FetchSlide", 0.4, 0.3)])
def test_push_slide_train_goals_on_the_table_in_the_inner_band(task, offset, radius):
    env = make(f"OOD/{task}-Train-v0", obs_mode="state")
    base = env.base_env
    centre = base.initial_gripper_xpos[:2] + [offset, 0.0]
    for seed in range(200):
        state, info = env.reset(seed=seed)
        assert np.linalg.norm(state[-3:-1] - centre) <= 0.5 * radius + 1e-12
        assert state[-1] == base.height_offset
    env.close()


def test_goal_is_visible_in_the_frame():
    env = make("OOD/FetchPush-Train-v0")
    visible = 0
    for seed in range(10):
        obs, _ = env.reset(seed=seed)
        visible += red_pixels(obs).any()
    assert visible >= 8          # a goal right behind the gripper can be hidden at t=0
    obs, info = env.reset(seed=0)
    qpos = env.data.qpos.copy()
    goal = np.array(info["context"]["goal"])
    env.set_goal(goal + [-0.06, 0.08, 0.0])
    moved = env._render_frame(64)
    np.testing.assert_array_equal(env.data.qpos, qpos)                  # only the goal moved
    assert red_pixels(obs).sum() >= 5 and red_pixels(moved).sum() >= 5
    changed = np.any(moved != obs, axis=-1)
    assert changed.any()
    # every changed pixel is at (or next to, antialiasing) the target in one of the frames
    red = np.pad(red_pixels(obs) | red_pixels(moved), 1)
    near = np.zeros_like(changed)
    for dy in range(3):
        for dx in range(3):
            near |= red[dy:dy + 64, dx:dx + 64]
    assert np.all(near[changed])
    env.close()


# ---- extra blocks ---------------------------------------------------------------------
def drive(env, target, steps=15, tol=0.005):
    """Proportional gripper control towards ``target`` (world xyz)."""
    grip = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_SITE, "robot0:grip")
    for _ in range(steps):
        err = target - env.data.site_xpos[grip]
        if np.linalg.norm(err) < tol:
            break
        env.step(np.r_[np.clip(err / 0.05, -1, 1), 0.0].astype(np.float32))


def push_body(env, body, through=0.08):
    """Lift, go behind ``body`` (seen from the gripper), lower, push through it."""
    grip = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_SITE, "robot0:grip")
    start = env.data.site_xpos[grip].copy()
    pos = env.data.xpos[body].copy()
    d = (pos - start)[:2] / np.linalg.norm((pos - start)[:2])
    behind = np.r_[pos[:2] - 0.06 * d, start[2]]
    drive(env, start + [0, 0, 0.08])
    drive(env, behind + [0, 0, 0.08])
    drive(env, behind)
    drive(env, np.r_[pos[:2] + through * d, start[2]], steps=20)


def test_unseen_object_adds_two_pushable_free_blocks():
    train = make("OOD/FetchPush-Train-v0", obs_mode="state")
    env = make("OOD/FetchPush-UnseenObject-v0", obs_mode="state")
    free = mujoco.mjtJoint.mjJNT_FREE
    assert env.model.nbody == train.model.nbody + 2
    assert (env.model.jnt_type == free).sum() == (train.model.jnt_type == free).sum() + 2 == 3
    geoms = [mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_GEOM, f"object{i}")
             for i in range(3)]
    for f in ("geom_type", "geom_size", "geom_friction", "geom_contype", "geom_conaffinity",
              "geom_condim", "geom_solref", "geom_solimp"):
        a = getattr(env.model, f)
        np.testing.assert_array_equal(a[geoms[1]], a[geoms[0]])
        np.testing.assert_array_equal(a[geoms[2]], a[geoms[0]])
    bodies = [env._body(i) for i in range(3)]
    assert np.all(env.model.body_mass[bodies] == 2.0)
    for g in geoms[1:]:
        r, gr, b, _ = env.model.geom_rgba[g]
        assert not (r > 0.6 and gr < 0.3 and b < 0.3)                    # not red
    train.close()

    state, info = env.reset(seed=3)
    assert state.shape == (28,)                                          # object0 only
    xy = np.array([env.data.xpos[b][:2] for b in bodies])
    assert info["context"]["n_objects"] == 3 and len(info["context"]["objects"]) == 3
    for i in range(3):
        for j in range(i + 1, 3):
            assert np.linalg.norm(xy[i] - xy[j]) >= 0.08
    assert np.linalg.norm(xy[1:] - np.array(info["context"]["goal"])[:2], axis=1).min() >= 0.08
    rest = env.data.xpos[bodies].copy()
    for _ in range(5):
        env.step(np.zeros(4, np.float32))
    np.testing.assert_allclose(env.data.xpos[bodies], rest, atol=1e-3)  # at rest on the table
    other = env.reset(seed=4)[1]["context"]["objects"]
    assert other["object1"] != info["context"]["objects"]["object1"]    # placed per reset

    env.reset(seed=3)
    before = env.data.xpos[bodies[1]].copy()
    push_body(env, bodies[1])
    moved = np.linalg.norm(env.data.xpos[bodies[1]][:2] - before[:2])
    assert moved > 0.02, moved
    env.close()


def test_heavy_block_mass_inertia_and_subtree_mass():
    train = make("OOD/FetchPush-Train-v0", obs_mode="state")
    env = make("OOD/FetchPush-HeavyBlock-v0", obs_mode="state")
    _, info = env.reset(seed=0)
    train.reset(seed=0)
    b = env._object0
    assert env.model.body_mass[b] == 10.0 and train.model.body_mass[b] == 2.0
    np.testing.assert_allclose(env.model.body_inertia[b], 5 * train.model.body_inertia[b],
                               rtol=1e-12)
    assert env.model.body_subtreemass[b] == pytest.approx(10.0)
    assert env.model.body_subtreemass[0] == pytest.approx(env.model.body_mass.sum())
    assert info["context"]["masses"] == {"object0": 10.0}
    assert env.model.stat.extent == train.model.stat.extent
    # the same 60 N shove (one 40 ms step) slides the 2 kg block, barely creeps the 10 kg
    # one (its friction limit is mu m g = 98 N)
    moved = []
    for e in (train, env):
        e.reset(seed=0)
        before = e.data.xpos[b].copy()
        e.data.xfrc_applied[b, :3] = (0.0, 60.0, 0.0)
        e.step(np.zeros(4, np.float32))
        e.data.xfrc_applied[b] = 0.0
        for _ in range(5):
            e.step(np.zeros(4, np.float32))
        moved.append(np.linalg.norm(e.data.xpos[b][:2] - before[:2]))
    assert moved[0] > 0.03 and moved[1] < 0.1 * moved[0], moved
    train.close(), env.close()


# ---- seeding and camera ---------------------------------------------------------------
def test_same_seed_same_context_state_and_frames():
    a = make("OOD/FetchPush-UnseenObject-v0", obs_mode="both")
    b = make("OOD/FetchPush-UnseenObject-v0", obs_mode="both")
    oa, ia = a.reset(seed=11)
    for _ in range(3):
        a.step(a.action_space.sample())
    ob, ib = b.reset(seed=11)
    oa2, ia2 = a.reset(seed=11)
    for o, i in ((ob, ib), (oa2, ia2)):
        np.testing.assert_array_equal(o["pixels"], oa["pixels"])
        np.testing.assert_array_equal(o["state"], oa["state"])
        assert i == ia
    act = np.array([0.5, -0.3, 0.1, 0.0], np.float32)
    np.testing.assert_array_equal(a.step(act)[0]["pixels"], b.step(act)[0]["pixels"])
    oc, _ = a.reset(seed=12)
    assert not np.array_equal(oc["pixels"], oa["pixels"])
    a.close(), b.close()


def test_rendering_does_not_change_the_physics():
    a = make("OOD/FetchPush-UnseenObject-v0", obs_mode="both")
    b = make("OOD/FetchPush-UnseenObject-v0", obs_mode="state")
    a.reset(seed=3), b.reset(seed=3)
    for act in np.random.default_rng(0).uniform(-1, 1, (30, 4)).astype(np.float32):
        a.step(act), b.step(act)
    np.testing.assert_array_equal(a.data.qpos, b.data.qpos)
    np.testing.assert_array_equal(a.data.qvel, b.data.qvel)
    a.close(), b.close()


def test_unseen_view_turns_the_camera_by_the_context_azimuth():
    train, view = make("OOD/FetchPush-Train-v0"), make("OOD/FetchPush-UnseenView-v0")
    f0, i0 = train.reset(seed=5)
    h0 = shifts.camera_heading(gl_camera_frame(train))
    assert i0["context"]["azimuth"] == 0.0
    assert i0["context"]["elevation"] == pytest.approx(35.0, abs=1e-9)
    assert i0["context"]["camera_heading"] == pytest.approx(h0, abs=1e-5)
    for seed in (5, 6, 7):
        f1, i1 = view.reset(seed=seed)
        ctx = i1["context"]
        assert 0.0 <= ctx["azimuth"] <= 90.0
        if seed == 5:      # same seed: same state and goal, another view
            np.testing.assert_array_equal(view.data.qpos, train.data.qpos)
            assert ctx["goal"] == i0["context"]["goal"]
            assert not np.array_equal(f0, f1)
        measured = shifts.camera_heading(gl_camera_frame(view)) - h0   # GL frame: float32
        assert (measured - ctx["azimuth"] + 180) % 360 - 180 == pytest.approx(0, abs=1e-5)
        exact = ctx["camera_heading"] - i0["context"]["camera_heading"]
        assert exact == pytest.approx(ctx["azimuth"], abs=1e-9)
        assert shifts.camera_elevation(gl_camera_frame(view)) == pytest.approx(35.0, abs=1e-4)
    train.close(), view.close()


def test_elevation_kwarg_sets_the_camera_pitch():
    env = make("OOD/FetchReach-Train-v0", elevation=60.0)
    _, info = env.reset(seed=0)
    assert info["context"]["elevation"] == pytest.approx(60.0, abs=1e-9)
    assert shifts.camera_elevation(gl_camera_frame(env)) == pytest.approx(60.0, abs=1e-4)
    env.close()
