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


# What mj_setConst derives from the masses (a mass edit changes them with it; stat.meaninertia
# scales the solver's tolerance). light_poscom0 is the offset of a trackcom light (Walker,
# Cheetah) from its subtree's centre of mass; those lights are directional, so it moves no
# pixel (checked on WalkerWalk).
SETCONST = {"body_subtreemass", "body_invweight0", "dof_invweight0", "dof_M0", "actuator_acc0",
            "light_poscom0", "stat.meanmass", "stat.meaninertia"}


def _model_arrays(model) -> dict[str, np.ndarray]:
    """Every array of an MjModel, opt and stat included (``opt.gravity``...)."""
    out = {}
    for prefix, obj in (("", model), ("opt.", model.opt), ("stat.", model.stat)):
        for name in dir(obj):
            if name.startswith("_"):
                continue
            value = getattr(obj, name)
            if isinstance(value, (np.ndarray, float, int)) and not callable(value):
                out[prefix + name] = np.asarray(value)
    return out


def _rows(model, kind, *names) -> set[int]:
    return {mujoco.mj_name2id(model, kind, n) for n in names}


def _claims(e: catalog.Entry, model) -> tuple[set[str], dict[str, set[int]]]:
    """(the model fields the variant says it writes, the rows it may write in some)."""
    info, variant, B = e.task_info, e.variant, mujoco.mjtObj.mjOBJ_BODY
    if variant == "UnseenView":
        if info.family == "fetch":
            return set(), {}              # the free render camera: no model field
        cam = info.camera
        fixed = model.cam_mode[cam] == mujoco.mjtCamLight.mjCAMLIGHT_FIXED
        fields = {"cam_pos", "cam_quat"} if fixed else {"cam_poscom0", "cam_mat0"}
        return fields, {f: {cam} for f in fields}
    if variant == "UnseenGoal":
        if info.family == "fetch":
            return {"site_pos"}, {"site_pos": _rows(model, mujoco.mjtObj.mjOBJ_SITE, "target0")}
        return {"geom_pos"}, {"geom_pos": _rows(model, mujoco.mjtObj.mjOBJ_GEOM, "target")}
    if variant == "UnseenGravity":
        return {"opt.gravity"}, {}
    if variant == "UnseenFriction":
        return {"geom_friction"}, {}
    body = _rows(model, B, "object0" if variant == "HeavyBlock" else info.torso)
    rows = {"body_mass": body, "body_inertia": body}
    if variant == "HeavyBlock":
        return {"body_mass", "body_inertia"} | SETCONST, rows
    assert variant in ("DistTrain", "UnseenDist"), variant
    return {"body_mass", "body_inertia", "dof_damping", "geom_friction"} | SETCONST, rows


@pytest.fixture(scope="module")
def train_envs():
    envs = {}
    yield envs
    for env in envs.values():
        env.close()


SHIFTED = [e for e in catalog.ENTRIES if e.variant != "Train"]


@pytest.mark.parametrize("e", SHIFTED, ids=[e.env_id for e in SHIFTED])
def test_shift_changes_only_its_own_fields(e, train_envs):
    """Under the same seed, the variant's model differs from Train's in the fields (and
    rows) its catalog entry names, and in no other array of the MjModel."""
    if e.task not in train_envs:
        train_envs[e.task] = make(e.task, "Train", obs_mode="state")
        train_envs[e.task].reset(seed=0)
    train = train_envs[e.task]
    shifted = make(e.task, e.variant, obs_mode="state")
    shifted.reset(seed=0)
    a, b = _model_arrays(train.model), _model_arrays(shifted.model)
    assert set(a) == set(b)
    if e.variant == "UnseenObject":
        # a model with object1, object2 appended: Train's bodies, geoms and dofs keep
        # every value the editor writes, and the new blocks copy object0
        m0, m1 = train.model, shifted.model
        for f, n in (("body_mass", m0.nbody), ("body_inertia", m0.nbody),
                     ("geom_friction", m0.ngeom), ("dof_damping", m0.nv)):
            np.testing.assert_array_equal(b[f][:n], a[f], err_msg=f)
        np.testing.assert_array_equal(b["body_subtreemass"][1:m0.nbody],
                                      a["body_subtreemass"][1:], err_msg="body_subtreemass")
        for f in ("opt.gravity", *(f for f in shifts.ModelEditor._FIELDS if f.startswith("cam"))):
            np.testing.assert_array_equal(b[f], a[f], err_msg=f)
        obj = [mujoco.mj_name2id(m1, mujoco.mjtObj.mjOBJ_BODY, f"object{i}") for i in range(3)]
        assert m1.nbody == m0.nbody + 2 and len(set(m1.body_mass[obj])) == 1
        geoms = [mujoco.mj_name2id(m1, mujoco.mjtObj.mjOBJ_GEOM, f"object{i}") for i in range(3)]
        assert (m1.geom_friction[geoms] == m1.geom_friction[geoms[0]]).all()
        shifted.close()
        return
    changed = {f for f in a if not np.array_equal(a[f], b[f], equal_nan=True)}
    claimed, rows = _claims(e, train.model)
    assert changed <= claimed, f"{e.env_id} also changes {sorted(changed - claimed)}"
    assert (changed & claimed) - SETCONST or not claimed, f"{e.env_id} changes nothing it claims"
    for f, allowed in rows.items():
        differ = set(np.flatnonzero((a[f] != b[f]).reshape(len(a[f]), -1).any(axis=1)).tolist())
        assert differ <= allowed, (f, sorted(differ - allowed))
    if "geom_friction" in changed:    # sliding friction only
        np.testing.assert_array_equal(a["geom_friction"][:, 1:], b["geom_friction"][:, 1:])
    if e.variant == "UnseenView" and e.task_info.family == "fetch":
        assert shifted._cam.azimuth != train._cam.azimuth
        assert shifted._cam.elevation == train._cam.elevation
    shifted.close()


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


def _restorable(env) -> dict[str, np.ndarray]:
    """Every model field the editor writes (and mj_setConst derives from the masses),
    gravity, the model's extent, and Fetch's free render camera."""
    a = _model_arrays(env.model)
    out = {f: a[f] for f in (*shifts.ModelEditor._FIELDS, *SETCONST, "opt.gravity",
                             "stat.extent")}
    if hasattr(env, "_cam"):
        cam = env._cam
        out["free camera"] = np.array([cam.azimuth, cam.elevation, cam.distance, *cam.lookat])
    return {f: np.array(v, copy=True) for f, v in out.items()}


@pytest.mark.parametrize("env_id, kwargs, writes", [
    # the Dist split (torso mass and inertia, damping, friction) plus gravity and the camera
    ("OOD/WalkerWalk-UnseenDist-v0", {"gravity_scale": 1.5, "azimuth_range": (30.0, 60.0)},
     {"body_mass", "body_inertia", "body_subtreemass", "dof_damping", "geom_friction",
      "opt.gravity", "cam_poscom0", "cam_mat0"}),
    ("OOD/FetchPush-HeavyBlock-v0",
     {"gravity_scale": 1.5, "friction_scale": 2.0, "azimuth_range": (30.0, 60.0)},
     {"body_mass", "body_inertia", "body_subtreemass", "geom_friction", "opt.gravity",
      "free camera"}),
])
def test_train_after_a_shifted_episode_is_bit_identical(env_id, kwargs, writes):
    """The editor restores the pristine model: no shift leaks into the next episode.

    One env runs shifted episodes (every field the editor writes); then (1) its editor's
    restore() gives back the pristine value of each, and (2) a Train episode of that same
    env (its params set to Train's, then its own reset) is a never-shifted Train env's
    episode bit for bit: model fields, qpos trajectory and frame."""
    e = catalog.entry(env_id)
    train = make(e.task, "Train", obs_mode="state", render_mode="rgb_array")
    env = gym.make(env_id, obs_mode="state", render_mode="rgb_array", **kwargs).unwrapped
    train.reset(seed=1)
    pristine = _restorable(train)
    rng = np.random.default_rng(3)
    for seed in (5, 9):
        env.reset(seed=seed)
        for _ in range(10):
            env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        now = _restorable(env)
        changed = {f for f in pristine if not np.array_equal(now[f], pristine[f])}
        assert changed >= writes, sorted(writes - changed)   # else this test proves nothing
        if seed == 5:
            env.editor.restore()
            now = _restorable(env)
            for f in pristine:
                if f != "free camera":    # the env's, not the editor's: set at each reset
                    np.testing.assert_array_equal(now[f], pristine[f], err_msg=f)
    env.params = shifts.resolve_params(e.task, "Train", {})
    np.testing.assert_array_equal(rollout(env, 1), rollout(train, 1))
    now = _restorable(env)
    for f in pristine:
        np.testing.assert_array_equal(now[f], pristine[f], err_msg=f)
    np.testing.assert_array_equal(env.render(), train.render())
    env.close()
    train.close()


def test_a_mass_edit_keeps_stat_center():
    # mj_setConst overwrites a model's <statistic center> (Walker: 0 0 1 -> 136.3 0 0); the
    # editor puts it back with stat.extent (it moved no pixel, but the model was not
    # pristine after a mass edit)
    train = make("WalkerWalk", "Train", obs_mode="state")
    env = make("WalkerWalk", "UnseenDist", obs_mode="state")
    train.reset(seed=0)
    env.reset(seed=0)
    env.editor.restore()
    np.testing.assert_array_equal(env.model.stat.center, train.model.stat.center)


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


def test_reacher_reward_and_observation_use_the_moved_target():
    from dm_control.utils import rewards
    train = make("ReacherHard", "Train", obs_mode="state", action_repeat=1)
    goal = make("ReacherHard", "UnseenGoal", obs_mode="state", action_repeat=1)
    target = goal._physics.model.name2id("target", "geom")
    finger = goal._physics.model.name2id("finger", "geom")
    radii = goal.model.geom_size[[target, finger], 0].sum()
    for env in (train, goal):
        obs, info = env.reset(seed=0)
        # the target geom sits where the env moved it (a world geom: geom_pos is its place)
        assert _reacher_target_radius(env) == pytest.approx(info["context"]["goal_radius"],
                                                            abs=1e-12)
        to_target = env.model.geom_pos[target][:2] - env.data.geom_xpos[finger][:2]
        assert env._physics.finger_to_target_dist() == pytest.approx(
            np.linalg.norm(to_target), abs=1e-12)
        np.testing.assert_allclose(obs[2:4], to_target, atol=1e-12)   # obs["to_target"]
        _, reward, *_ = env.step(np.array([0.2, -0.4], np.float32))
        to_target = env.model.geom_pos[target][:2] - env.data.geom_xpos[finger][:2]
        assert reward == pytest.approx(rewards.tolerance(np.linalg.norm(to_target), (0, radii)),
                                       abs=1e-12)
    # the same seed, the same arm: only the target moved, so the distance differs
    train.reset(seed=0)
    goal.reset(seed=0)
    np.testing.assert_array_equal(train.data.qpos, goal.data.qpos)
    assert _reacher_target_radius(goal) >= 0.8 * 0.24 - 1e-12
    assert abs(goal._physics.finger_to_target_dist()
               - train._physics.finger_to_target_dist()) > 1e-3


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
