"""The first hour of a researcher with the suite: identity kwargs, ended episodes, pickling,
vector envs, clean exits, the paper camera (issue 19)."""
import copy
import os
import pickle
import subprocess
import sys
import textwrap

import gymnasium as gym
import numpy as np
import pytest

import ood_suite
from ood_suite import catalog


def _actions(env, n, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(-1, 1, (n, *env.action_space.shape)).astype(np.float32)


# ---- identity: the ID says what the env is -------------------------------------------------
@pytest.mark.parametrize("kwargs, message", [
    ({"task": "WalkerWalk"}, "task cannot be passed"),
    ({"variant": "UnseenGoal"}, "variant cannot be passed"),
])
def test_task_and_variant_kwargs_are_refused(kwargs, message):
    with pytest.raises(TypeError, match=message):
        gym.make("OOD/ReacherHard-Train-v0", **kwargs)


def test_an_env_id_override_is_refused_at_reset():
    env = gym.make("OOD/ReacherHard-Train-v0", env_id="OOD/ReacherHard-UnseenGoal-v0",
                   obs_mode="state")
    with pytest.raises(ValueError, match="was made as OOD/ReacherHard-UnseenGoal-v0"):
        env.reset(seed=0)


@pytest.mark.parametrize("env_id, split", [("OOD/WalkerWalk-UnseenDist-v0", None),
                                           ("OOD/WalkerWalk-UnseenDist-v0", "train"),
                                           ("OOD/WalkerWalk-Train-v0", "test")])
def test_dist_split_cannot_change_the_ids_split(env_id, split):
    with pytest.raises(ValueError, match="contradicts"):
        gym.make(env_id, dist_split=split)


def test_the_ids_own_dist_split_is_accepted():
    gym.make("OOD/WalkerWalk-UnseenDist-v0", dist_split="test", obs_mode="state").close()


def test_unknown_task_or_variant_of_the_class_is_a_value_error():
    from ood_suite.envs.dmc import DMCEnv
    with pytest.raises(ValueError, match="variant='Heavy'; valid: Train"):
        DMCEnv("ReacherHard", "Heavy")
    with pytest.raises(ValueError, match="does not exist for ReacherHard"):
        DMCEnv("ReacherHard", "HeavyBlock")


def test_reset_options_are_refused_and_an_empty_dict_is_fine():
    env = gym.make("OOD/WalkerWalk-Train-v0", obs_mode="state")
    with pytest.raises(ValueError, match="takes no reset options"):
        env.reset(seed=0, options={"gravity_scale": 2})
    env.reset(seed=0, options={})   # what a vector env passes once reset_mask is taken out


def test_eval_seeds_refuse_an_unknown_id():
    with pytest.raises(KeyError, match="Did you mean: OOD/ReacherHard-Train-v0"):
        ood_suite.eval_seeds("OOD/ReacherHard-Trian-v0")
    with pytest.raises(KeyError, match="neither in the catalog"):
        ood_suite.eval_seeds("NoSuchEnv-v0")
    assert len(ood_suite.eval_seeds("Pendulum-v1", 2)) == 2   # a registered non-suite env


# ---- an ended episode must be reset ---------------------------------------------------------
@pytest.mark.parametrize("env_id, steps", [("OOD/ReacherHard-Train-v0", 500),
                                           ("OOD/FetchReach-Train-v0", 50)])
def test_step_after_the_episode_ended_raises_reset_needed(env_id, steps):
    env = gym.make(env_id, obs_mode="state")
    env.reset(seed=0)
    for i, a in enumerate(_actions(env, steps)):
        *_, terminated, truncated, _ = env.step(a)
        assert (terminated or truncated) == (i == steps - 1)
    with pytest.raises(gym.error.ResetNeeded, match="episode has ended"):
        env.step(env.action_space.sample())
    env.reset(seed=1)
    env.step(env.action_space.sample())   # a reset makes it steppable again


def test_step_before_the_first_reset_raises_reset_needed():
    env = gym.make("OOD/WalkerWalk-Train-v0", obs_mode="state").unwrapped
    with pytest.raises(gym.error.ResetNeeded, match="before step"):
        env.step(np.zeros(6, np.float32))


def test_the_context_is_read_only_and_shared_by_the_episodes_steps():
    env = gym.make("OOD/WalkerWalk-UnseenDist-v0", obs_mode="state")
    _, info = env.reset(seed=0)
    *_, info1 = env.step(env.action_space.sample())
    assert info1["context"] is info["context"]
    with pytest.raises(TypeError, match="read-only"):
        info["context"]["gravity_scale"] = 3.0
    with pytest.raises(TypeError, match="read-only"):
        info["context"]["masses"]["torso"] = 1.0
    assert pickle.loads(pickle.dumps(info["context"])) == info["context"]
    mutable = dict(info["context"])
    mutable["split"] = "x"   # a copy is the user's own


# ---- pickle and deepcopy: rebuilt from its arguments, state restored, the same continuation ----
@pytest.mark.parametrize("env_id", ["OOD/ReacherHard-UnseenGoal-v0", "OOD/WalkerWalk-UnseenDist-v0",
                                    "OOD/FetchPush-UnseenObject-v0", "OOD/FetchReach-Train-v0"])
@pytest.mark.parametrize("how", ["pickle", "deepcopy"])
def test_a_copied_env_continues_the_episode_bit_for_bit(env_id, how):
    env = gym.make(env_id)
    env.reset(seed=7)
    acts = _actions(env, 12, seed=1)
    for a in acts[:6]:
        env.step(a)
    twin = pickle.loads(pickle.dumps(env)) if how == "pickle" else copy.deepcopy(env)
    assert twin.spec.id == env_id
    for a in acts[6:]:
        o1, r1, te1, tr1, i1 = env.step(a)
        o2, r2, te2, tr2, i2 = twin.step(a)
        np.testing.assert_array_equal(o1, o2)
        assert (r1, te1, tr1) == (r2, te2, tr2) and i1 == i2
    # and the next episode too (the generator travelled with it)
    np.testing.assert_array_equal(env.reset()[0], twin.reset()[0])


def test_an_env_pickles_before_its_first_reset():
    env = gym.make("OOD/FetchSlide-Train-v0", obs_mode="state")
    twin = pickle.loads(pickle.dumps(env))
    np.testing.assert_array_equal(env.reset(seed=3)[0], twin.reset(seed=3)[0])


# ---- vector envs after the parent rendered; a clean exit ------------------------------------
VEC_SCRIPT = textwrap.dedent("""
    import sys, gymnasium as gym, ood_suite
    from ood_suite.envs import base
    if __name__ == "__main__":
        gym.make("OOD/ReacherHard-Train-v0").reset(seed=0)   # the parent holds a GL context
        print("fork-safe GL:", base._GL_FORK_SAFE, flush=True)
        kwargs = {} if sys.argv[1] == "default" else {"vectorization_mode": "async"}
        envs = gym.make_vec("OOD/ReacherHard-UnseenView-v0", 2, **kwargs)
        try:
            obs, info = envs.reset(seed=[1, 2])
            envs.step(envs.action_space.sample())
            print(type(envs).__name__, obs.shape, info["context"]["azimuth"][0] != info["context"]["azimuth"][1])
        finally:
            envs.close()
""")


def _run(code, *args, timeout=120, env=None):
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                          timeout=timeout, env=None if env is None else {**os.environ, **env})


def test_make_vec_default_runs_async_workers_after_the_parent_rendered():
    out = _run(VEC_SCRIPT, "default")
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "AsyncVectorEnv (2, 64, 64, 3) True"


def test_forked_async_workers_render_after_the_parent_rendered_with_software_mesa():
    # Gymnasium's own AsyncVectorEnv with Linux's default start method, fork: the old code
    # hung here until the timeout (llvmpipe's raster threads do not exist in the child)
    out = _run(VEC_SCRIPT, "async", timeout=90)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines() == ["fork-safe GL: True",
                                               "AsyncVectorEnv (2, 64, 64, 3) True"]


def test_forked_workers_of_a_gl_that_does_not_survive_fork_raise_instead_of_hanging():
    # llvmpipe with raster threads is what hangs in a forked child: a clear error instead
    out = _run(VEC_SCRIPT, "async", timeout=90, env={"LP_NUM_THREADS": "2"})
    assert "fork-safe GL: False" in out.stdout
    assert out.returncode != 0
    assert "forked from one that had already rendered" in out.stderr


def test_frames_are_the_same_whether_llvmpipe_rasterises_on_threads_or_not():
    # LP_NUM_THREADS=0 (the suite's default since it makes fork safe) changes no observation
    code = textwrap.dedent("""
        import hashlib, numpy as np, gymnasium as gym, ood_suite
        h = hashlib.sha256()
        for env_id in ("OOD/WalkerWalk-UnseenView-v0", "OOD/FetchPush-Train-v0"):
            env = gym.make(env_id)
            h.update(env.reset(seed=3)[0].tobytes())
            for a in np.random.default_rng(0).uniform(-1, 1, (10,) + env.action_space.shape):
                h.update(env.step(a.astype(np.float32))[0].tobytes())
        print(h.hexdigest())
    """)
    digests = {_run(code, env={"LP_NUM_THREADS": n}).stdout.strip() for n in ("0", "2")}
    assert len(digests) == 1 and len(digests.pop()) == 64


def test_a_process_using_dmc_and_fetch_envs_exits_without_tracebacks():
    code = textwrap.dedent("""
        import gymnasium as gym, ood_suite
        from gymnasium.utils.env_checker import check_env
        for env_id in ("OOD/ReacherHard-Train-v0", "OOD/FetchReach-Train-v0"):
            env = gym.make(env_id)
            check_env(env.unwrapped, skip_render_check=True)
            env.close()
        gym.make("OOD/WalkerWalk-Train-v0").reset(seed=0)   # and one left open
        print("ok")
    """)
    out = _run(code)
    assert out.returncode == 0 and out.stdout.strip() == "ok"
    assert "Traceback" not in out.stderr and "Exception ignored" not in out.stderr, out.stderr


# ---- camera="paper": the supplementary's Train camera, measured on the live model -----------
@pytest.mark.parametrize("task", list(catalog.TASKS))
def test_paper_camera_is_azimuth_0_elevation_15_on_the_live_model(task):
    own = gym.make(f"OOD/{task}-Train-v0", obs_mode="state")
    paper = gym.make(f"OOD/{task}-Train-v0", obs_mode="state", camera="paper")
    _, i_own = own.reset(seed=0)
    _, i_paper = paper.reset(seed=0)
    # measured from the camera frame MuJoCo renders with (DMC cam_xmat, Fetch mjv_cameraFrame)
    assert i_paper["context"]["elevation"] == pytest.approx(15.0, abs=1e-6)
    assert i_paper["context"]["azimuth"] == 0.0
    # pitched about the horizontal right axis only: the heading of the view is unchanged
    assert i_paper["context"]["camera_heading"] == pytest.approx(
        i_own["context"]["camera_heading"], abs=1e-6)


def test_paper_camera_refuses_an_elevation_and_unknown_settings():
    with pytest.raises(ValueError, match="elevation cannot be set with camera='paper'"):
        gym.make("OOD/WalkerWalk-Train-v0", camera="paper", elevation=20)
    with pytest.raises(ValueError, match="camera='side'; valid: 'task', 'paper'"):
        gym.make("OOD/WalkerWalk-Train-v0", camera="side")


# ---- an env-only install: no torch ----------------------------------------------------------
def test_the_core_install_has_no_torch_and_the_agents_extra_has_it():
    import tomllib
    from pathlib import Path
    meta = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())["project"]
    names = {d.split("=")[0].split(">")[0].split("<")[0].strip() for d in meta["dependencies"]}
    assert not names & {"torch", "kornia", "tensorboard"}
    assert any(d.startswith("torch") for d in meta["optional-dependencies"]["agents"])


def test_import_and_make_work_with_torch_absent():
    code = textwrap.dedent("""
        import sys
        class NoTorch:   # an install without torch: importing it fails as it would there
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in ("torch", "kornia", "tensorboard"):
                    raise ModuleNotFoundError(f"No module named {name!r}")
        sys.meta_path.insert(0, NoTorch())
        import gymnasium as gym
        import ood_suite, ood_suite.evaluator
        for env_id in ("OOD/ReacherHard-UnseenView-v0", "OOD/FetchPush-Train-v0"):
            env = gym.make(env_id)
            obs, info = env.reset(seed=0)
            env.step(env.action_space.sample())
            env.close()
        print(obs.shape, "torch" in sys.modules)
    """)
    out = _run(code)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "(64, 64, 3) False"


# ---- inert shifts: the catalog's labels agree with the measurement -----------------------------
def test_measured_inert_labels_agree_with_the_measurement():
    from ood_suite import inertness
    labelled = sorted(catalog.PRACTICALLY_INERT)
    assert labelled, "no measured-inert env: the FetchReach-UnseenGravity finding is lost"
    for env_id in labelled:
        effect = inertness.measure(env_id, seeds=(0,))
        assert inertness.is_inert(effect), (env_id, effect)
        assert effect["state"] > 0.0   # it acts, just below the tolerance (not exact)


@pytest.mark.parametrize("env_id", ["OOD/FetchPush-UnseenGravity-v0",
                                    "OOD/FetchSlide-HeavyBlock-v0"])
def test_acting_fetch_shifts_are_measured_as_acting(env_id):
    from ood_suite import inertness
    assert catalog.entry(env_id).inert is None
    assert not inertness.is_inert(inertness.measure(env_id, seeds=(0,)))


def test_inert_envs_are_kept_out_of_the_table2_aggregates():
    from leaderboard import table2
    envs = table2.ood_envs(["ReacherHard", "FetchReach"])
    inert = [e for e in envs if catalog.entry(e).inert]
    assert "OOD/ReacherHard-UnseenGravity-v0" in inert
    assert "OOD/FetchReach-UnseenGravity-v0" in inert
    assert "OOD/FetchReach-UnseenFriction-v0" in inert


# ---- the faster state path computes exactly what the old one did ------------------------------
@pytest.mark.parametrize("task", list(catalog.DMC_TASKS))
def test_dmc_state_and_action_mapping_are_bit_identical_to_the_plain_formulas(task):
    env = gym.make(f"OOD/{task}-Train-v0", obs_mode="state").unwrapped
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(3):
        state, *_ = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        obs = env._dm.task.get_observation(env._physics)   # what the old code recomputed
        ref = np.concatenate([np.asarray(obs[k], np.float64).ravel() for k in obs])
        assert state.tobytes() == ref.tobytes()
    shape = env.action_space.shape
    edges = np.array([0.0, -0.0, 1.0, -1.0, 2.0 ** -29, -(2.0 ** -30), 1e-45, -1 + 2.0 ** -24,
                      1 - 2.0 ** -24, 3.0, -7.5, 1e30])
    acts = np.concatenate([rng.uniform(-1, 1, (200, *shape)),
                           rng.normal(0, 1e-30, (20, *shape)),   # where a + 1 - 1 != a
                           rng.uniform(-3, 3, (20, *shape)),     # clipped
                           rng.choice(edges, (40, *shape))]).astype(np.float32)
    env.reset(seed=1)
    for a in acts:   # the command the actuators got is the old numpy formula's, bit for bit
        env.step(a)
        old = env._act_low + (np.clip(a, -1, 1).astype(np.float64) + 1.0) * 0.5 * env._act_span
        assert env.data.ctrl.tobytes() == old.tobytes()
        if env._needs_reset:
            env.reset(seed=2)


@pytest.mark.parametrize("task", ["ReacherHard", "QuadrupedRun",   # [-1, 1] and mapped actuators
                                  "HumanoidWalk"])   # the richest observation
def test_dmc_rewards_and_episode_end_are_the_plain_loops_bit_for_bit(task):
    """Steps through the env against a second env's dm_control stepped by the plain loop:
    the old formula's command, numpy-scalar reward sums, ``last()`` and ``discount``."""
    env = gym.make(f"OOD/{task}-Train-v0", obs_mode="state").unwrapped
    ref = gym.make(f"OOD/{task}-Train-v0", obs_mode="state").unwrapped
    env.reset(seed=3)
    ref.reset(seed=3)
    rng = np.random.default_rng(1)
    agent_steps = catalog.TASKS[task].agent_steps(env.action_repeat)
    for t in range(agent_steps + 1):
        a = rng.uniform(-1.2, 1.2, env.action_space.shape).astype(np.float32)
        state, reward, terminated, truncated, _ = env.step(a)
        command = ref._act_low + (np.clip(a, -1, 1).astype(np.float64) + 1) * 0.5 * ref._act_span
        want = 0.0
        for _ in range(ref.action_repeat):
            ts = ref._dm.step(command)
            want += ts.reward or 0.0
            if ts.last():
                break
        assert reward == float(want) and type(reward) is float
        assert (terminated, truncated) == (ts.last() and ts.discount == 0.0,
                                           ts.last() and ts.discount != 0.0)
        # the state is the plain loop's last observation, and dm_control's own bookkeeping
        # (which its reset, a pickle and a direct user of env._dm see) is the plain loop's
        flat = np.concatenate([np.asarray(v, np.float64).ravel() for v in ts.observation.values()])
        assert state.tobytes() == flat.tobytes()
        assert (env._dm._step_count, env._dm._reset_next_step) == \
            (ref._dm._step_count, ref._dm._reset_next_step)
        if terminated or truncated:
            break
    assert truncated and t == agent_steps - 1


def test_dmc_computes_one_observation_per_agent_step(monkeypatch):
    """dm_control's Environment.step computes the observation at every control step; the
    env needs it only at the last of an agent step's `action_repeat` ones."""
    env = gym.make("OOD/CheetahRun-Train-v0", obs_mode="state").unwrapped
    env.reset(seed=0)
    assert env.action_repeat == 2
    task = env._dm.task
    calls = []
    real = task.get_observation
    monkeypatch.setattr(task, "get_observation", lambda physics: calls.append(1) or real(physics))
    for _ in range(5):
        env.step(np.zeros(env.action_space.shape, np.float32))
    assert len(calls) == 5


# ---- what is the paper's and what is the suite's ---------------------------------------------
def test_list_marks_the_papers_pairs_and_the_suites_extensions(capsys):
    import json
    from ood_suite.cli import main
    assert main(["list", "--json"]) == 0
    rows = {r["id"]: r for r in json.loads(capsys.readouterr().out)}
    assert rows["OOD/ReacherHard-UnseenView-v0"]["source"] == "paper"
    assert rows["OOD/FetchPush-UnseenView-v0"]["source"] == "paper"
    assert rows["OOD/WalkerWalk-UnseenGravity-v0"]["source"] == "paper"
    assert rows["OOD/WalkerRun-UnseenView-v0"]["source"] == "suite"
    assert rows["OOD/HopperHop-UnseenGravity-v0"]["source"] == "suite"
    assert rows["OOD/FetchSlide-HeavyBlock-v0"]["source"] == "paper-variant"
    assert rows["OOD/FetchReach-UnseenGravity-v0"]["inert_kind"] == "measured"
    assert sum(r["source"] == "suite" for r in rows.values()) == 21   # View 10, Gravity 11
    assert main(["list"]) == 0
    table = capsys.readouterr().out
    assert "[suite] n_objects=2" in table and "[suite] Dist range x[0.5, 2]" in table
    assert "[suite] FetchPush, FetchSlide Train goals in the inner-50 % annulus" in table
