"""The suite's contract, over every registered ID (issue 2, items 1, 4, 5)."""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import ood_suite
from ood_suite import catalog

ALL_IDS = ood_suite.env_ids()


def test_catalog_registers_every_entry():
    assert len(ALL_IDS) == len(set(ALL_IDS)) >= 55
    for env_id in ALL_IDS:
        assert env_id in gym.registry
    # every task has a Train env and every OOD variant its Train counterpart
    for e in catalog.ENTRIES:
        assert e.train_id in gym.registry


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_check_env_and_rollout(env_id):
    env = gym.make(env_id)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=0)
    assert obs.shape == (64, 64, 3) and obs.dtype == np.uint8
    assert env.action_space == gym.spaces.Box(-1, 1, env.action_space.shape, np.float32)
    assert set(info["context"]) >= {"azimuth", "elevation", "gravity", "friction_scale",
                                    "masses", "damping_scale", "n_objects", "split"}
    for _ in range(20):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert obs.shape == (64, 64, 3) and obs.dtype == np.uint8
        assert np.isfinite(reward) and "context" in info
    env.close()


@pytest.mark.parametrize("env_id", ["OOD/ReacherHard-Train-v0", "OOD/FetchPush-Train-v0"])
@pytest.mark.parametrize("obs_mode", ["state", "both"])
def test_observation_modes(env_id, obs_mode):
    env = gym.make(env_id, obs_mode=obs_mode, size=32)
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=1)
    assert env.observation_space.contains(obs)
    if obs_mode == "both":
        assert obs["pixels"].shape == (32, 32, 3)


def test_dmc_frames_larger_than_the_models_offscreen_buffer_render():
    # DMC models ship a 640x480 offscreen buffer; the documented sizes go up to 1024
    env = gym.make("OOD/AcrobotSwingup-Train-v0", size=512)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (512, 512, 3) and obs.std() > 0
    env.close()


def test_live_model_and_data_are_mujoco_objects():
    import mujoco
    env = gym.make("OOD/WalkerWalk-UnseenGravity-v0")
    env.reset(seed=0)
    assert isinstance(env.unwrapped.model, mujoco.MjModel)
    assert isinstance(env.unwrapped.data, mujoco.MjData)
    np.testing.assert_array_equal(env.unwrapped.model.opt.gravity, [0, 0, -9.81 * 1.5])


def test_dmc_episode_is_1000_control_steps_with_action_repeat_2():
    env = gym.make("OOD/CheetahRun-Train-v0", obs_mode="state")
    env.reset(seed=0)
    n, truncated = 0, False
    while not truncated:
        _, _, terminated, truncated, _ = env.step(np.zeros(6, np.float32))
        assert not terminated
        n += 1
    assert n == 500
    assert env.unwrapped._dm.physics.data.time == pytest.approx(10.0)  # 1000 x 0.01 s


def test_the_catalog_episode_is_the_envs():
    """Task.episode_steps / action_repeat are what the envs do: dm_control's time limit of
    each DMC task, the Fetch env's truncation, and each env's default action repeat."""
    from dm_control import suite
    from ood_suite import catalog
    for name, t in catalog.TASKS.items():
        env = gym.make(f"OOD/{name}-Train-v0", obs_mode="state").unwrapped
        assert env.action_repeat == t.action_repeat, name
        if t.family == "dmc":
            assert suite.load(t.domain, t.dm_task)._step_limit == t.episode_steps, name
        env.close()
    env = gym.make("OOD/FetchReach-Train-v0", obs_mode="state")
    env.reset(seed=0)
    n, truncated = 0, False
    while not truncated:
        truncated = env.step(env.action_space.sample())[3]
        n += 1
    assert n == catalog.TASKS["FetchReach"].agent_steps() == 50
    assert catalog.TASKS["CheetahRun"].agent_steps() == 500
    assert catalog.TASKS["CheetahRun"].agent_steps(3) == 334   # the last step is short


def test_reward_is_summed_over_repeats():
    """Reward of one agent step == the sum of the dm_control rewards of its repeats."""
    from dm_control import suite
    env = gym.make("OOD/ReacherHard-Train-v0", obs_mode="state", action_repeat=2).unwrapped
    env.reset(seed=3)
    raw = suite.load("reacher", "hard")
    raw.reset()
    with raw.physics.reset_context():
        raw.physics.data.qpos[:] = env.data.qpos
        raw.physics.data.qvel[:] = env.data.qvel
        raw.physics.model.geom_pos[:] = env.model.geom_pos
    a = np.array([0.3, -0.7], np.float32)
    _, reward, *_ = env.step(a)
    expected = sum(raw.step(a).reward for _ in range(2))
    assert reward == pytest.approx(expected, abs=1e-12)


def test_train_frame_is_the_standard_dm_control_frame():
    """Train re-orients nothing: its frame equals dm_control's own render, bit for bit."""
    env = gym.make("OOD/WalkerWalk-Train-v0").unwrapped
    obs, _ = env.reset(seed=0)
    ref = env._physics.render(64, 64, camera_id=0)
    np.testing.assert_array_equal(obs, ref)


def test_make_with_module_prefix_in_a_fresh_process():
    code = ("import gymnasium as gym; e = gym.make('ood_suite:OOD/ReacherHard-UnseenView-v0');"
            "o, _ = e.reset(seed=0); print(o.shape)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "(64, 64, 3)"


@pytest.mark.parametrize("vectorization_mode", ["sync", "async"])
def test_make_vec_gives_each_sub_env_its_own_context(vectorization_mode):
    kwargs = {"context": "spawn"} if vectorization_mode == "async" else {}
    envs = gym.make_vec("OOD/ReacherHard-UnseenView-v0", num_envs=2,
                        vectorization_mode=vectorization_mode, vector_kwargs=kwargs)
    obs, info = envs.reset(seed=[10, 11])
    assert obs.shape == (2, 64, 64, 3)
    azimuths = info["context"]["azimuth"]
    assert azimuths[0] != azimuths[1]
    obs, *_ = envs.step(envs.action_space.sample())
    assert obs.shape == (2, 64, 64, 3)
    envs.close()


DETERMINISM_SCRIPT = textwrap.dedent("""
    import hashlib, json, sys
    import gymnasium as gym, numpy as np
    import ood_suite
    env = gym.make(sys.argv[1])
    obs, info = env.reset(seed=123)
    rng = np.random.default_rng(0)
    h, rewards, distinct = hashlib.sha256(obs.tobytes()), [], set()
    for _ in range(50):
        obs, r, *_ = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        h.update(obs.tobytes()); rewards.append(r); distinct.add(obs.tobytes())
    print(json.dumps({"frames": h.hexdigest(), "rewards": rewards, "n_distinct": len(distinct),
                      "context": json.dumps(info["context"], default=str)}))
""")


@pytest.mark.parametrize("env_id", ["OOD/WalkerWalk-UnseenDist-v0",
                                    "OOD/ReacherHard-UnseenView-v0",
                                    "OOD/FetchPush-UnseenObject-v0"])
def test_same_seed_same_episode_in_two_processes(env_id):
    runs = [json.loads(subprocess.run([sys.executable, "-c", DETERMINISM_SCRIPT, env_id],
                                      capture_output=True, text=True, check=True).stdout)
            for _ in range(2)]
    assert runs[0] == runs[1]
    assert runs[0]["n_distinct"] > 40  # the episode really moved


def test_different_seeds_give_different_episodes():
    env = gym.make("OOD/ReacherHard-UnseenView-v0")
    a, ia = env.reset(seed=1)
    b, ib = env.reset(seed=2)
    assert ia["context"]["azimuth"] != ib["context"]["azimuth"]
    assert not np.array_equal(a, b)


def test_eval_seeds_are_canonical():
    s = ood_suite.eval_seeds("OOD/ReacherHard-UnseenView-v0", 10)
    assert s == ood_suite.eval_seeds("OOD/ReacherHard-UnseenView-v0", 10)
    assert s[:3] == ood_suite.eval_seeds("OOD/ReacherHard-UnseenView-v0", 3)
    assert len(set(s)) == 10
    assert s != ood_suite.eval_seeds("OOD/ReacherHard-Train-v0", 10)
    with pytest.raises(ValueError):
        ood_suite.eval_seeds("OOD/ReacherHard-Train-v0", 0)


def test_eval_seeds_ignore_the_module_prefix():
    # gym.make("ood_suite:OOD/...") is the same env: the same seeds, derived as BENCHMARK.md says
    import zlib
    bare = "OOD/ReacherHard-UnseenView-v0"
    s = ood_suite.eval_seeds(bare, 10)
    assert ood_suite.eval_seeds(f"ood_suite:{bare}", 10) == s
    state = np.random.SeedSequence([20260101, zlib.crc32(bare.encode())]).generate_state(10)
    assert s == [int(v) for v in state]


def test_the_module_prefix_is_split_at_its_first_colon():
    from ood_suite.catalog import bare_id, split_module
    assert split_module("ood_suite:OOD/WalkerWalk-Train-v0") == ("ood_suite",
                                                                 "OOD/WalkerWalk-Train-v0")
    assert split_module("OOD/WalkerWalk-Train-v0") == (None, "OOD/WalkerWalk-Train-v0")
    assert split_module("pkg.mod:Env-v0") == ("pkg.mod", "Env-v0")
    assert bare_id("ood_suite:OOD/WalkerWalk-Train-v0") == bare_id("OOD/WalkerWalk-Train-v0")


# ---- bad input: a clear error, never a silent wrong env -------------------------------
def test_unknown_id_suggests_near_ones():
    with pytest.raises(gym.error.NameNotFound, match="ReacherHard-Train"):
        gym.make("OOD/ReacherHrd-Train-v0")
    with pytest.raises(KeyError, match="ReacherHard-UnseenView"):
        catalog.entry("OOD/ReacherHard-UnseenVeiw-v0")


def test_variant_that_does_not_exist_for_a_task_is_not_registered():
    assert "OOD/ReacherHard-HeavyBlock-v0" not in gym.registry
    with pytest.raises(gym.error.Error):
        gym.make("OOD/ReacherHard-HeavyBlock-v0")


@pytest.mark.parametrize("kwargs, error, message", [
    ({"gravity_scal": 1.2}, TypeError, "unknown kwarg"),
    ({"gravity_scale": 7.0}, ValueError, r"valid: \[0.1, 3.0\]"),
    ({"gravity_scale": "heavy"}, ValueError, "out of range"),
    ({"azimuth_range": (10, 0)}, ValueError, "low <= high"),
    ({"azimuth_range": 45}, ValueError, "pair"),
    ({"friction_scale": -1}, ValueError, "valid"),
    ({"n_objects": 3}, ValueError, "does not apply to WalkerWalk"),
    ({"n_objects": 2.0}, ValueError, "the integer 1, 2 or 3"),
    ({"n_objects": True}, ValueError, "the integer 1, 2 or 3"),
    ({"gravity_scale": True}, ValueError, "out of range"),
    ({"block_mass": 5.0}, ValueError, "does not apply"),
    ({"goal_band": (0.5, 0.9)}, ValueError, "does not apply"),
    ({"obs_mode": "rgb"}, ValueError, "valid: pixels, state, both"),
    ({"size": 3}, ValueError, "valid"),
    ({"action_repeat": 0}, ValueError, "valid"),
])
def test_bad_kwargs_raise_with_the_valid_range(kwargs, error, message):
    with pytest.raises(error, match=message):
        gym.make("OOD/WalkerWalk-Train-v0", **kwargs)


def test_dist_split_cannot_be_combined_with_a_friction_override():
    with pytest.raises(ValueError, match="friction_scale cannot be set"):
        gym.make("OOD/WalkerWalk-DistTrain-v0", friction_scale=1.5)


@pytest.mark.parametrize("action", [np.zeros(5, np.float32), np.zeros((1, 6), np.float32),
                                    np.array([np.nan, 0, 0, 0, 0, 0], np.float32),
                                    np.array([np.inf, 0, 0, 0, 0, 0], np.float32),
                                    np.array([0, 0, 0, 0, 0, np.nan], np.float32),
                                    np.array([1, -np.inf, 0, 0, 0, 0], np.float32),
                                    np.array([np.inf, -np.inf, 0, 0, 0, 0], np.float32)])
def test_bad_actions_raise(action):
    env = gym.make("OOD/WalkerWalk-Train-v0", obs_mode="state").unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(action)


def _listed(capsys, *args: str) -> list[dict]:
    from ood_suite.cli import main
    capsys.readouterr()
    assert main(["list", "--json", *args]) == 0
    return json.loads(capsys.readouterr().out)


@pytest.mark.parametrize("args, keep", [
    ((), lambda e: True),
    (("--variant", "UnseenView"), lambda e: e.variant == "UnseenView"),
    (("--variant", "HeavyBlock"), lambda e: e.variant == "HeavyBlock"),
    (("--task", "FetchPush"), lambda e: e.task == "FetchPush"),
    (("--task", "WalkerWalk", "--variant", "UnseenDist"),
     lambda e: (e.task, e.variant) == ("WalkerWalk", "UnseenDist")),
])
def test_cli_list_filters_by_task_and_variant(capsys, args, keep):
    from ood_suite.cli import main
    expected = [e for e in catalog.ENTRIES if keep(e)]
    rows = _listed(capsys, *args)
    assert [r["id"] for r in rows] == [e.env_id for e in expected]
    assert [(r["task"], r["variant"]) for r in rows] == [(e.task, e.variant) for e in expected]
    # the table lists the same IDs, and only them
    assert main(["list", *args]) == 0
    out = capsys.readouterr().out
    assert f"\n{len(expected)} environments." in out
    listed = {line.split()[0] for line in out.splitlines() if line.startswith("OOD/")}
    assert listed == {e.env_id for e in expected}


def test_cli_list_rows_are_the_catalog_facts(capsys):
    (row,) = _listed(capsys, "--task", "WalkerWalk", "--variant", "UnseenGravity")
    assert row["shift"] == {"gravity_scale": 1.5} and row["axis"] == "gravity"
    assert row["train_id"] == "OOD/WalkerWalk-Train-v0" and row["source"] == "paper"
    (row,) = _listed(capsys, "--task", "CheetahRun", "--variant", "UnseenDist")
    assert row["train_id"] == "OOD/CheetahRun-DistTrain-v0"
    # DistTrain is a training env: its own counterpart, as Train is
    (row,) = _listed(capsys, "--task", "CheetahRun", "--variant", "DistTrain")
    assert row["train_id"] == "OOD/CheetahRun-DistTrain-v0"


@pytest.mark.parametrize("args", [("--variant", "Nope"), ("--task", "Walker")])
def test_cli_list_refuses_an_unknown_task_or_variant(capsys, args):
    from ood_suite.cli import main
    with pytest.raises(SystemExit) as exc:
        main(["list", *args])
    assert exc.value.code == 2
    assert repr(args[1]) in capsys.readouterr().err


def test_cli_show_prints_the_episode_context_of_that_env(capsys):
    from ood_suite.cli import main
    capsys.readouterr()
    assert main(["show", "OOD/WalkerWalk-UnseenGravity-v0", "--seed", "3"]) == 0
    ctx = json.loads(capsys.readouterr().out)
    assert ctx["gravity_scale"] == 1.5 and ctx["split"] == "fixed"
    np.testing.assert_array_equal(ctx["gravity"], [0.0, 0.0, -9.81 * 1.5])
    # every other shift at its Train value
    for name in ("friction_scale", "damping_scale", "torso_mass_scale", "azimuth"):
        assert ctx[name] == (0.0 if name == "azimuth" else 1.0), name
    # and it is the env's own reset context under that seed
    env = gym.make("OOD/WalkerWalk-UnseenGravity-v0", obs_mode="state")
    _, info = env.reset(seed=3)
    assert ctx == json.loads(json.dumps(info["context"], default=str))
    env.close()


def test_cli_show_refuses_an_unknown_id_by_name(capsys):
    from ood_suite.cli import main
    with pytest.raises(SystemExit) as exc:
        main(["show", "OOD/WalkerWalk-UnseenGravty-v0"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "unknown env ID 'OOD/WalkerWalk-UnseenGravty-v0'" in err
    assert "OOD/WalkerWalk-UnseenGravity-v0" in err     # the suggestion
