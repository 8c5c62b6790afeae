"""Every variant changes what it claims and nothing else (issue 2, items 2 and 3).

Each check compares a variant with Train under the same seed, reading the model fields
and the simulation itself, not the context the env reports about itself.
"""
from __future__ import annotations

import math

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from ood_suite import catalog, shifts


def make(task, variant, **kw):
    return gym.make(f"OOD/{task}-{variant}-v0", **kw).unwrapped


def rollout(env, seed, n=30):
    """qpos trajectory under a fixed action sequence."""
    env.reset(seed=seed)
    rng = np.random.default_rng(7)
    traj = []
    for _ in range(n):
        env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        traj.append(env.data.qpos.copy())
    return np.array(traj)


DMC = list(catalog.DMC_TASKS)


@pytest.mark.parametrize("task", DMC)
def test_gravity_is_exactly_scaled_and_changes_the_trajectory(task):
    train, shifted = make(task, "Train", obs_mode="state"), make(task, "UnseenGravity", obs_mode="state")
    shifted.reset(seed=0)
    train.reset(seed=0)
    np.testing.assert_array_equal(shifted.model.opt.gravity, train.model.opt.gravity * 1.5)
    assert shifted.model.opt.gravity[2] < 0  # still pulls down
    differs = not np.allclose(rollout(train, 1), rollout(shifted, 1))
    assert differs == (catalog.VARIANTS["UnseenGravity"].inert.get(task) is None)


@pytest.mark.parametrize("task", DMC)
def test_friction_is_exactly_scaled(task):
    train, shifted = make(task, "Train", obs_mode="state"), make(task, "UnseenFriction", obs_mode="state")
    train.reset(seed=0)
    shifted.reset(seed=0)
    f0, f1 = train.model.geom_friction, shifted.model.geom_friction
    np.testing.assert_array_equal(f1[:, 0], f0[:, 0] * 2.0)
    np.testing.assert_array_equal(f1[:, 1:], f0[:, 1:])  # torsional/rolling untouched
    differs = not np.allclose(rollout(train, 1), rollout(shifted, 1))
    assert differs == (catalog.VARIANTS["UnseenFriction"].inert.get(task) is None)


def test_shift_changes_only_its_own_fields():
    train, shifted = make("WalkerWalk", "UnseenGravity"), make("WalkerWalk", "Train")
    train.reset(seed=0)
    shifted.reset(seed=0)
    for field in ("body_mass", "body_inertia", "geom_friction", "dof_damping", "cam_poscom0",
                  "cam_mat0", "body_subtreemass"):
        np.testing.assert_array_equal(getattr(train.model, field), getattr(shifted.model, field))


@pytest.mark.parametrize("task", catalog.DIST_TASKS)
def test_dist_splits_set_mass_inertia_damping_friction_inside_their_split(task):
    train = make(task, "Train", obs_mode="state")
    train.reset(seed=0)
    torso = mujoco.mj_name2id(train.model, mujoco.mjtObj.mjOBJ_BODY, "torso")
    m0 = train.model.body_mass[torso]
    for variant, split in (("DistTrain", "train"), ("UnseenDist", "test")):
        env = make(task, variant, obs_mode="state")
        for seed in range(5):
            _, info = env.reset(seed=seed)
            ratio = env.model.body_mass[torso] / m0
            lo, hi = shifts.dist_interval("torso_mass_scale", split)
            assert lo <= ratio < hi
            np.testing.assert_allclose(env.model.body_inertia[torso],
                                       train.model.body_inertia[torso] * ratio, rtol=1e-12)
            # mj_setConst ran: the subtree mass (read by the reward sensors) is current
            total = train.model.body_subtreemass[1] + m0 * (ratio - 1)
            assert env.model.body_subtreemass[1] == pytest.approx(total, rel=1e-12)
            assert env.model.stat.extent == train.model.stat.extent
            d = env.model.dof_damping[train.model.dof_damping > 0] / \
                train.model.dof_damping[train.model.dof_damping > 0]
            assert np.allclose(d, d[0]) and shifts.dist_interval("damping_scale", split)[0] <= d[0]
            assert d[0] < shifts.dist_interval("damping_scale", split)[1]
            f = env.model.geom_friction[:, 0] / train.model.geom_friction[:, 0]
            lo, hi = shifts.dist_interval("friction_scale", split)
            assert np.allclose(f, f[0]) and lo <= f[0] < hi
            assert info["context"]["split"] == split
    assert not np.allclose(rollout(train, 2), rollout(make(task, "UnseenDist", obs_mode="state"), 2))


def test_train_after_a_shifted_episode_is_bit_identical():
    """The editor restores the pristine model: no shift leaks into the next episode."""
    env = make("WalkerWalk", "UnseenDist")
    fresh = make("WalkerWalk", "UnseenDist")
    env.reset(seed=5)
    env.reset(seed=9)
    a, _ = env.reset(seed=5)
    b, _ = fresh.reset(seed=5)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(env.model.body_subtreemass, fresh.model.body_subtreemass)


@pytest.mark.parametrize("task", DMC)
def test_unseen_view_frames_differ_and_measured_azimuth_matches_context(task):
    train, view = make(task, "Train"), make(task, "UnseenView")
    cam = catalog.TASKS[task].camera
    f_train, _ = train.reset(seed=4)
    f_view, info = view.reset(seed=4)
    azimuth = info["context"]["azimuth"]
    assert 0.0 <= azimuth <= 90.0
    assert not np.array_equal(f_train, f_view)
    # measured from the camera frame MuJoCo actually rendered with
    h_train = shifts.camera_heading(train.data.cam_xmat[cam])
    h_view = shifts.camera_heading(view.data.cam_xmat[cam])
    measured = (h_view - h_train + 180.0) % 360.0 - 180.0
    assert measured == pytest.approx(azimuth, abs=1e-6)
    # the elevation is the Train camera's: only the azimuth moved
    assert shifts.camera_elevation(view.data.cam_xmat[cam]) == pytest.approx(
        shifts.camera_elevation(train.data.cam_xmat[cam]), abs=1e-9)
    # and the physics is untouched
    np.testing.assert_array_equal(train.data.qpos, view.data.qpos)


def test_unseen_view_azimuths_cover_the_range():
    env = make("CheetahRun", "UnseenView", obs_mode="state")
    az = [env.reset(seed=s)[1]["context"]["azimuth"] for s in range(200)]
    assert min(az) >= 0 and max(az) <= 90 and min(az) < 5 and max(az) > 85


def test_elevation_kwarg_sets_the_measured_elevation():
    env = make("WalkerWalk", "Train", elevation=15.0)
    env.reset(seed=0)
    assert shifts.camera_elevation(env.data.cam_xmat[0]) == pytest.approx(15.0, abs=1e-9)


def _reacher_target_radius(env):
    return float(np.hypot(*env.model.geom_pos[env._physics.model.name2id("target", "geom")][:2]))


def test_reacher_goals_train_inner_half_unseen_goal_outer_fifth():
    train, goal = make("ReacherHard", "Train", obs_mode="state"), make("ReacherHard", "UnseenGoal", obs_mode="state")
    r_train, r_goal = [], []
    for seed in range(1000):
        train.reset(seed=seed)
        goal.reset(seed=seed)
        r_train.append(_reacher_target_radius(train))
        r_goal.append(_reacher_target_radius(goal))
    w = 0.24
    assert max(r_train) <= 0.5 * w + 1e-12
    assert min(r_goal) >= 0.8 * w - 1e-12 and max(r_goal) <= w + 1e-12
    # uniform in area: the median radius of the outer band is sqrt((lo^2 + hi^2) / 2)
    assert np.median(r_goal) == pytest.approx(w * math.sqrt((0.64 + 1.0) / 2), rel=0.01)
    # and the reward really uses the moved target
    goal.reset(seed=0)
    assert goal._physics.finger_to_target_dist() > 0


# ---- split integrity: property tests ---------------------------------------------------
@settings(max_examples=300, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), task=st.sampled_from(catalog.DIST_TASKS))
def test_dist_contexts_always_fall_in_their_own_part(seed, task):
    rng = np.random.default_rng(seed)
    train = shifts.sample_context(shifts.resolve_params(task, "DistTrain", {}), rng)
    test = shifts.sample_context(shifts.resolve_params(task, "UnseenDist", {}), rng)
    for name, (lo, hi) in catalog.DIST_RANGES.items():
        cut = lo + catalog.DIST_TRAIN_FRACTION * (hi - lo)
        assert lo <= train[name] < cut <= test[name] <= hi


@given(name=st.sampled_from(sorted(catalog.DIST_RANGES)))
def test_dist_intervals_partition_the_range(name):
    (a, b), (c, d) = shifts.dist_interval(name, "train"), shifts.dist_interval(name, "test")
    lo, hi = catalog.DIST_RANGES[name]
    assert a == lo and b == c and d == hi
    assert (b - a) == pytest.approx(0.8 * (hi - lo))


@settings(max_examples=200, deadline=None)
@given(lo=st.floats(0, 1), hi=st.floats(0, 1), seed=st.integers(0, 2**32 - 1))
def test_annulus_radius_stays_in_band(lo, hi, seed):
    lo, hi = min(lo, hi), max(lo, hi)
    r = shifts.annulus_radius(np.random.default_rng(seed), (lo, hi), 2.0)
    assert 2 * lo - 1e-12 <= r <= 2 * hi + 1e-12
