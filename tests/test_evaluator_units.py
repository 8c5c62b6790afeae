"""Evaluator pieces, in-process: budgets, protocols, replay, checkpoints, runner, store."""
from __future__ import annotations

import dataclasses
import json
import os
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import ood_suite
from ood_suite.evaluator import budgets, protocols
from ood_suite.evaluator.agent import (ADAPT_A, ADAPT_B, EVAL, EVALUATE, PRETRAIN, SCRATCH,
                                       Agent)
from ood_suite.evaluator.checkpoint import CheckpointError, Checkpoints, verify
from ood_suite.evaluator.protocols import ConfigError, JobRequest, hashed_config, resolve
from ood_suite.evaluator.replay import SequenceReplay
from ood_suite.evaluator.runner import Interrupted, RunOptions, run_job
from ood_suite.evaluator.store import ResultsStore, StoreError
from test_evaluator_helpers import ENV_A, ENV_B, StatelessRandom, comparable, tiny

ROOT = Path(__file__).resolve().parents[1]


def _block(text: str, name: str) -> str:
    m = re.search(rf"<!-- {name}:begin[^>]*-->\n(.*?)\n<!-- {name}:end -->", text, re.S)
    assert m, f"BENCHMARK.md lacks the {name} block"
    return m.group(1)


# -- budgets and protocols ----------------------------------------------------------------
def test_benchmark_md_budget_and_protocol_tables_match_the_data():
    text = (ROOT / "BENCHMARK.md").read_text()
    proto = _block(text, "protocols")
    assert _block(proto, "budgets-table") == budgets.markdown_table()
    table = _block(proto, "protocols-table")
    for name, p in protocols.PROTOCOLS.items():
        stages = " → ".join(f"{ph}({'Train' if w == 'train' else 'target'})" for ph, w in p.stages)
        assert f"| `{name}` | {stages} |" in table, name
    assert len(table.splitlines()) == 2 + len(protocols.PROTOCOLS)
    assert "ood-eval" in proto


def test_paper_budget_is_table7():
    p = budgets.BUDGETS["paper"]
    assert (p["pretrain_steps"], p["adapt_steps"]) == (2_000_000, 500_000)
    assert (p["batch_size"], p["seq_len"]) == (50, 64)
    assert (p["lr_world_model"], p["lr_actor_critic"], p["grad_clip"]) == (1e-4, 3e-5, 100.0)
    assert p["lr_dynamics_finetune"] == 1e-5
    for name, b in budgets.BUDGETS.items():
        assert set(b) == set(budgets.FIELDS), name
        assert budgets.validate(b) == b
    # the side-by-side table: a row per field in FIELDS' order, a value per budget
    assert list(budgets._TABLE) == list(budgets.FIELDS)
    assert {len(row) for row in budgets._TABLE.values()} == {len(budgets.BUDGETS)}


@pytest.mark.parametrize("key,value", [("pretrain_steps", -1), ("pretrain_steps", 1.5),
                                       ("batch_size", 0), ("train_ratio", "fast"),
                                       ("eval_episodes", None), ("lr_world_model", True)])
def test_bad_budget_values_are_refused(key, value):
    with pytest.raises(budgets.BudgetError):
        budgets.coerce(key, value)


def test_protocol_stages_use_the_catalog_train_env():
    cfg = budgets.budget("smoke")
    target = "OOD/ReacherHard-UnseenView-v0"
    train = "OOD/ReacherHard-Train-v0"
    plan = {p: [(s.phase, s.env_id, s.rewarded) for s in protocols.plan(p, target, cfg)]
            for p in protocols.PROTOCOLS}
    assert plan["zeroshot-a"] == [(PRETRAIN, train, False), (ADAPT_A, train, True),
                                  (EVALUATE, target, False)]
    assert plan["zeroshot-b"][1] == (ADAPT_B, train, True)
    assert plan["fewshot-a"][1] == (ADAPT_A, target, True)
    assert plan["fewshot-b"][1] == (ADAPT_B, target, True)
    assert plan["oracle"] == [(SCRATCH, target, True), (EVALUATE, target, False)]
    # the compound-shift split pairs with DistTrain; envs outside the catalog train on themselves
    dist = protocols.plan("zeroshot", "OOD/WalkerWalk-UnseenDist-v0", cfg)
    assert dist[0].env_id == "OOD/WalkerWalk-DistTrain-v0"
    # ... and DistTrain, a training env, with itself: its zero-shot score is the in-
    # distribution reference of UnseenDist's (the same pretraining and adaptation)
    own = protocols.plan("zeroshot", "OOD/WalkerWalk-DistTrain-v0", cfg)
    assert [s.as_dict() for s in own[:2]] == [s.as_dict() for s in dist[:2]]
    assert protocols.plan("fewshot", "Pendulum-v1", cfg)[0].env_id == "Pendulum-v1"
    assert protocols.canonical_protocol("fewshot") == "fewshot-b"
    with pytest.raises(ConfigError, match="unknown protocol"):
        protocols.canonical_protocol("halfshot")


def test_config_hash_covers_results_not_runtime_fields():
    base = resolve(JobRequest("random", ENV_A, "zeroshot", "smoke", 0))
    assert base.protocol == "zeroshot-a"
    same = resolve(JobRequest("random", ENV_A, "zeroshot-a", "smoke", 0,
                           (("checkpoint_every", 7), ("log_every", 3))))
    assert same.key == base.key
    other = resolve(JobRequest("random", ENV_A, "zeroshot-a", "smoke", 0, (("batch_size", 3),)))
    assert other.config_hash != base.config_hash
    assert len(set(base.key) | set(other.key)) > len(base.key)
    with pytest.raises(ConfigError, match="unknown setting"):
        resolve(JobRequest("random", ENV_A, "zeroshot", "smoke", 0, (("bach_size", 3),)))


def test_agents_may_not_change_the_protocol_fields():
    class Greedy(StatelessRandom):
        @classmethod
        def default_config(cls, budget):
            return {"eval_episodes": 1}
    with pytest.raises(ConfigError, match="protocol fields"):
        protocols.resolve_config(Greedy, "smoke")


# -- replay --------------------------------------------------------------------------------
def _fill(rb: SequenceReplay, ops: list[tuple[int, bool]], counters: np.ndarray) -> None:
    for stream_mask, end in ops:
        streams = np.flatnonzero([(stream_mask >> s) & 1 for s in range(rb.S)])
        if len(streams) == 0:
            continue
        obs = np.stack([np.full((2,), counters[s] * 10 + s, np.int64) for s in streams])
        rb.add(obs, np.zeros((len(streams), 1)), np.ones(len(streams)), np.zeros(len(streams)),
               np.zeros(len(streams)), np.full(len(streams), end), streams=streams)
        counters[streams] += 1


@settings(max_examples=25, deadline=None)
@given(ops=st.lists(st.tuples(st.integers(0, 7), st.booleans()), min_size=1, max_size=120),
       cap=st.integers(3, 40), T=st.integers(1, 6), chunk=st.integers(1, 9))
def test_replay_chunks_are_consecutive_rows_of_one_stream_and_survive_restore(
        tmp_path_factory, ops, cap, T, chunk):
    d = str(tmp_path_factory.mktemp("rb"))
    rb = SequenceReplay(3, cap, T, chunk=chunk, persist_dir=d)
    counters = np.zeros(3, np.int64)
    _fill(rb, ops, counters)
    if not rb.can_sample():
        assert all(min(n, rb.cap) < T for n in rb.n)
        return
    batch = rb.sample(16, np.random.default_rng(0))
    ids = batch["obs"][:, :, 0]
    assert batch["obs"].shape == (16, T, 2) and batch["reward"].shape == (16, T)
    stream, step = ids % 10, ids // 10
    assert (stream == stream[:, :1]).all()
    assert (np.diff(step, axis=1) == 1).all()
    for row in range(16):  # inside the FIFO window of its stream
        s = stream[row, 0]
        assert step[row, 0] >= max(0, counters[s] - rb.cap)
        assert step[row, -1] < counters[s]
    meta, tails = rb.state()
    meta = json.loads(json.dumps(meta))
    rb2 = SequenceReplay(3, cap, T, chunk=chunk + 1, persist_dir=d)
    rb2.restore(meta, tails)
    b2 = rb2.sample(16, np.random.default_rng(0))
    for k in batch:
        np.testing.assert_array_equal(batch[k], b2[k])


def test_replay_without_reward_in_reward_free_phases():
    rb = SequenceReplay(1, 10, 2, rewarded=False)
    for i in range(3):
        rb.add(np.full((1, 1), i), np.zeros((1, 2)), np.ones(1), [i == 0], [False], [False])
    b = rb.sample(2, np.random.default_rng(1))
    assert "reward" not in b
    assert set(b) == {"obs", "action", "is_first", "is_terminal", "is_last"}
    assert b["action"].dtype == np.float32 and b["is_first"].dtype == bool


# -- checkpoints ----------------------------------------------------------------------------
def test_checkpoint_is_verified_and_damage_falls_back(tmp_path):
    logs: list[str] = []
    ck = Checkpoints(str(tmp_path / "ckpt"), str(tmp_path), keep=3, log=logs.append)
    for steps in (10, 20):
        ck.save(0, steps, False, lambda d, s=steps: Path(d, "agent").write_text("x" * s),
                {"steps": steps})
    newest = tmp_path / "ckpt" / Checkpoints.name(0, 20, False)
    with open(newest / "agent", "r+") as f:
        f.truncate(5)
    with pytest.raises(CheckpointError, match="truncated"):
        verify(str(newest))
    path, manifest = ck.latest_good()
    assert manifest["meta"]["steps"] == 10
    assert any("damaged" in m for m in logs)
    assert not newest.exists() and any(p.name.startswith("damaged-") for p in newest.parent.iterdir())
    # a crash before the rename leaves only a temp dir, which is never taken for a checkpoint
    (tmp_path / "ckpt" / ".tmp-ckpt-00-000000000030-0-1").mkdir()
    assert ck.latest_good()[1]["meta"]["steps"] == 10


# -- the runner ---------------------------------------------------------------------------------
def _job(env=ENV_B, protocol="fewshot-b", seed=3, agent="random", **more):
    return resolve(JobRequest(agent, env, protocol, "smoke", seed, tiny(**more)))


def _opts(tmp, **kw):
    return RunOptions(runs_dir=str(tmp), tensorboard=False, **kw)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    job = _job()
    return job, run_job(job, RunOptions(runs_dir=str(tmp_path_factory.mktemp("ref")),
                                        tensorboard=True, stage_cache=False))


def test_job_runs_the_protocol_with_the_canonical_eval_episodes(reference):
    job, res = reference
    phases = [(p["phase"], p["env"]) for p in res["phases"]]
    assert phases == [(PRETRAIN, ENV_A), (ADAPT_B, ENV_B), (EVALUATE, ENV_B)]
    m = res["metrics"]
    assert m["eval_seeds"] == ood_suite.eval_seeds(ENV_B, 2)
    assert m["episodes"] == 2 and m["lengths"] == [40, 40]
    assert m["return_mean"] == pytest.approx(np.mean(m["returns"])) and m["return_mean"] > 0
    assert res["phases"][0]["updates"] > 0 and res["phases"][1]["updates"] > 0
    assert "batch_reward_mean" not in res["phases"][0]["train_mean"]   # reward-free
    assert "batch_reward_mean" in res["phases"][1]["train_mean"]
    lines = [json.loads(x) for x in Path(res["job_dir"], "metrics.jsonl").read_text().splitlines()]
    assert [x["phase"] for x in lines][-1] == EVALUATE and lines[0]["phase"] == PRETRAIN
    events = list(Path(res["job_dir"], "tb").glob("events.out.tfevents.*"))
    assert events and sum(e.stat().st_size for e in events) > 500


def test_job_result_is_a_pure_function_of_the_job(tmp_path, reference):
    job, res = reference
    again = run_job(job, _opts(tmp_path, stage_cache=False))
    assert comparable(again) == comparable(res)
    other = run_job(_job(seed=4), _opts(tmp_path, stage_cache=False))
    assert other["metrics"]["returns"] != res["metrics"]["returns"]


@pytest.mark.parametrize("stops", [(30, 70), (100,), (150, 30), (190,)])
def test_interrupted_job_resumes_to_the_same_result(tmp_path, reference, stops):
    job, res = reference
    for stop in stops:
        with pytest.raises(Interrupted):
            run_job(job, _opts(tmp_path, stage_cache=False, stop_after_env_steps=stop))
    resumed = run_job(job, _opts(tmp_path, stage_cache=False))
    assert comparable(resumed) == comparable(res)
    # the JSONL has no record twice
    lines = Path(resumed["job_dir"], "metrics.jsonl").read_text().splitlines()
    keys = [(json.loads(x)["phase"], json.loads(x).get("env_steps")) for x in lines]
    assert len(keys) == len(set(keys))


def test_stage_state_keeps_the_checkpointed_json_of_a_stage():
    """runner.json's ``stage_state`` is the same object, key for key, as before it was a
    dataclass: a checkpoint written by either resumes with the other."""
    from ood_suite.evaluator.learning import StageState
    st = StageState.fresh(2, {"bit_generator": "PCG64"}, checkpoint_every=10, log_every=5)
    d = st.to_dict()
    assert list(d) == ["env_steps", "updates", "ep_count", "returns", "lengths", "rng",
                       "next_ckpt", "next_log", "wall_s", "accum", "accum_n", "accum_all",
                       "accum_all_n", "resumed_at"]
    assert (d["ep_count"], d["next_ckpt"], d["next_log"]) == ([0, 0], 10, 5)
    st.add_train_outputs({"loss": 2, "note": "text"})
    assert (st.accum, st.accum_n, st.accum_all, st.accum_all_n) == ({"loss": 2.0}, 1,
                                                                     {"loss": 2.0}, 1)
    assert StageState.from_dict(json.loads(json.dumps(st.to_dict()))) == st
    old = {k: v for k, v in d.items() if k != "resumed_at"}     # from before resumed_at
    assert StageState.from_dict(old).resumed_at == []


@pytest.mark.parametrize("victim", ["agent", "runner.json", "replay chunk"])
def test_truncated_checkpoint_restarts_from_the_last_good_one(tmp_path, reference, victim):
    job, res = reference
    with pytest.raises(Interrupted):   # pretrain checkpoints at 40 and 80 env steps
        run_job(job, _opts(tmp_path, stage_cache=False, stop_after_env_steps=100))
    ckdir = Path(tmp_path, "jobs", job.dirname, "ckpt")
    newest = sorted(ckdir.iterdir())[-1]
    assert newest.name == "ckpt-00-000000000080-0"
    if victim == "replay chunk":
        manifest = json.loads((newest / "MANIFEST.json").read_text())
        rel = sorted(manifest["external"])[-1]
        target = Path(tmp_path, "jobs", job.dirname, rel)
    else:
        target = newest / victim
    with open(target, "r+b") as f:
        f.truncate(max(1, os.path.getsize(target) // 2))
    logs: list[str] = []
    resumed = run_job(job, _opts(tmp_path, stage_cache=False, log=logs.append))
    assert any("ckpt-00-000000000080-0 is damaged" in m for m in logs), logs
    assert resumed["phases"][0]["resumed_at"] == [40]
    assert comparable(resumed) == comparable(res)


def test_stage_cache_shares_pretraining_exactly(tmp_path, reference):
    job, res = reference
    first = run_job(_job(env=ENV_A, protocol="fewshot-b"), _opts(tmp_path))
    logs: list[str] = []
    shared = run_job(job, _opts(tmp_path, log=logs.append))
    assert shared["phases"][0]["cached"] and not shared["phases"][1]["cached"]
    assert any("reused from the stage cache" in m for m in logs)
    assert comparable(shared) == comparable(res)
    assert first["phases"][0]["train_mean"] == res["phases"][0]["train_mean"]


def test_agent_without_save_is_never_checkpointed(tmp_path):
    job = _job(agent="test_evaluator_helpers:StatelessRandom")
    with pytest.raises(Interrupted):
        run_job(job, _opts(tmp_path, stop_after_env_steps=100))
    assert not list(Path(tmp_path, "jobs", job.dirname, "ckpt").iterdir())
    res = run_job(job, _opts(tmp_path))
    assert res["checkpointable"] is False and res["metrics"]["episodes"] == 2


def test_parallel_envs_and_pixels(tmp_path):
    """Two spawn-started env workers, default pixel observations, the oracle protocol."""
    job = _job(env="OOD/ReacherHard-UnseenView-v0", protocol="oracle", obs_mode="pixels",
               num_envs=2, scratch_steps=24, episode_steps=6, eval_episodes=3, prefill=8,
               seq_len=4, checkpoint_every=12)
    res = run_job(job, _opts(tmp_path))
    assert [p["phase"] for p in res["phases"]] == [SCRATCH, EVALUATE]
    assert res["phases"][0]["env_steps"] == 24 and res["phases"][0]["updates"] > 0
    assert res["metrics"]["episodes"] == 3 and res["metrics"]["lengths"] == [6, 6, 6]
    assert res["metrics"]["eval_seeds"] == ood_suite.eval_seeds("OOD/ReacherHard-UnseenView-v0", 3)


class ReachingAgent(StatelessRandom):
    """FetchReach on state observations: in evaluation it drives the gripper straight at
    the goal (``obs[:3]`` is the gripper's position, ``obs[-3:]`` the desired goal; an action
    of 1 moves it 5 cm), except in the evaluation episodes listed in ``idle``, where it
    holds still: the gripper then stays at its start, and every UnseenGoal goal lies
    0.12-0.15 m from it (goal_band 0.8-1.0 of the 0.15 m range), beyond the 5 cm of
    ``is_success``. One env, so the episodes come in eval-seed order."""

    idle: tuple[int, ...] = (1,)

    def begin_phase(self, phase, **info):
        super().begin_phase(phase, **info)
        self.episode = -1

    def policy(self, obs, is_first, state, mode):
        if mode != EVAL:
            return super().policy(obs, is_first, state, mode)
        assert len(is_first) == 1
        self.episode += int(is_first[0])
        obs = np.asarray(obs)
        action = np.zeros((1, 4), np.float32)
        if self.episode not in self.idle:
            action[:, :3] = np.clip((obs[:, -3:] - obs[:, :3]) / 0.05, -1.0, 1.0)
        return action, state


def test_fetch_success_rate_is_reported(tmp_path):
    job = _job(env="OOD/FetchReach-UnseenGoal-v0", protocol="oracle", scratch_steps=20,
               episode_steps=10, eval_episodes=2)
    m = run_job(job, _opts(tmp_path))["metrics"]
    assert len(m["successes"]) == 2 and set(m["successes"]) <= {0.0, 1.0}
    assert m["success_rate"] == np.mean(m["successes"])


def test_fetch_success_rate_is_the_fraction_of_episodes_that_reach_the_goal(tmp_path):
    """A scripted reacher succeeds in episodes 0 and 2 and idles in 1: exactly 2/3."""
    job = _job(env="OOD/FetchReach-UnseenGoal-v0", protocol="oracle", scratch_steps=20,
               episode_steps=10, eval_episodes=3, num_envs=1,
               agent="test_evaluator_units:ReachingAgent")
    m = run_job(job, _opts(tmp_path))["metrics"]
    assert m["successes"] == [1.0, 0.0, 1.0]
    assert m["success_rate"] == pytest.approx(2 / 3, abs=1e-12)
    # the reaching episodes end at the goal (dense reward: minus the distance to it), the
    # idle one 0.12-0.15 m from it
    assert m["returns"][0] > m["returns"][1] and m["returns"][2] > m["returns"][1]


def test_progress_episode_length_comes_from_the_catalog():
    from ood_suite.evaluator.runner import episode_length_hint
    assert episode_length_hint("OOD/WalkerWalk-Train-v0", {}) == 500
    assert episode_length_hint("ood_suite:OOD/WalkerWalk-Train-v0", {}) == 500
    assert episode_length_hint("OOD/WalkerWalk-Train-v0",
                               {"env_kwargs": {"action_repeat": 4}}) == 250
    assert episode_length_hint("OOD/FetchPush-Train-v0", {}) == 50
    assert episode_length_hint("OOD/FetchPush-Train-v0", {"episode_steps": 7}) == 7
    assert episode_length_hint("Pendulum-v1", {}) == 200      # its TimeLimit


def test_non_suite_env_ids_work(tmp_path):
    job = resolve(JobRequest("random", "Pendulum-v1", "zeroshot", "smoke", 0,
                          tiny(obs_mode="pixels", episode_steps=30)))
    res = run_job(job, _opts(tmp_path))
    assert res["phases"][0]["env"] == "Pendulum-v1" and res["metrics"]["return_mean"] < 0


def test_check_agent_passes_the_random_agent_and_catches_a_leaky_save(tmp_path):
    from ood_suite.evaluator.testing import check_agent
    res = check_agent("random", tmp_path / "ok", obs_mode="state")
    assert res["metrics"]["episodes"] == 2
    with pytest.raises(AssertionError, match="save/load misses some state"):
        check_agent("test_evaluator_helpers:ForgetfulRandom", tmp_path / "bad", obs_mode="state")


def test_agent_contract_is_checked(tmp_path):
    from test_evaluator_helpers import BadShape
    with pytest.raises(ValueError, match="shape"):
        run_job(_job(agent="test_evaluator_helpers:BadShape"), _opts(tmp_path))
    assert issubclass(BadShape, Agent) and not BadShape.supports_checkpoints()


# -- the results store -----------------------------------------------------------------------------
KEY = ("a", "e", "p", "b", 0, "cv", "h")


def test_store_rows_key_and_schema(tmp_path):
    p = str(tmp_path / "r.sqlite")
    s = ResultsStore(p)
    s.mark_running(KEY, {"x": 1})
    s.mark_running(KEY, {"x": 1})
    s.mark_done(KEY, {"metrics": {"return_mean": 2.0, "episodes": 3},
                      "phases": [{"phase": "pretrain", "env_steps": 5, "updates": 1}]})
    (row,) = s.rows()
    assert (row["status"], row["attempts"], row["completions"], row["return_mean"]) == \
        ("done", 2, 1, 2.0)
    assert s.db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert s.schema_version() == 1
    s.db.execute("UPDATE meta SET value = '99' WHERE key = 'schema_version'")
    s.close()
    with pytest.raises(StoreError, match="newer"):
        ResultsStore(p)


@pytest.mark.parametrize("damage", ["garbage", "empty", "truncated", "scribbled", "foreign"])
def test_corrupt_results_file_is_a_clear_error_and_left_alone(tmp_path, damage):
    p = tmp_path / "r.sqlite"
    s = ResultsStore(str(p))
    for seed in range(30):
        k = KEY[:4] + (seed,) + KEY[5:]
        s.mark_running(k, {"pad": "x" * 500})
        s.mark_done(k, {"metrics": {"return_mean": 1.0}})
    s.db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    s.close()
    data = bytearray(p.read_bytes())
    if damage == "garbage":
        data = bytearray(b"not a database " * 100)
    elif damage == "empty":
        data = bytearray()
    elif damage == "truncated":
        data = data[: len(data) // 2]
    elif damage == "scribbled":
        data[4096:8192] = b"\xab" * 4096
    else:
        import sqlite3
        p.unlink()
        sqlite3.connect(str(p)).execute("CREATE TABLE other (x)").connection.commit()
        data = bytearray(p.read_bytes())
    p.write_bytes(bytes(data))
    with pytest.raises(StoreError) as e:
        ResultsStore(str(p))
    assert str(p) in str(e.value) and "\n" not in str(e.value)
    assert p.read_bytes() == bytes(data)


def test_a_job_key_moves_with_the_stages_it_runs_not_with_the_others():
    # resizing the budget's pretraining must not strand the oracle's or random's results
    def key(protocol, *over):
        return resolve(JobRequest("random", ENV_A, protocol, "smoke", 0, tuple(over))).config_hash
    resized = (("pretrain_steps", 2000), ("adapt_steps", 700))
    assert key("oracle", *resized) == key("oracle")
    assert key("evaluate", *resized, ("scratch_steps", 9)) == key("evaluate")
    assert key("zeroshot-a", *resized) != key("zeroshot-a")
    assert key("oracle", ("scratch_steps", 9)) != key("oracle")
    assert key("evaluate", ("eval_episodes", 3)) != key("evaluate")


def test_a_job_that_learns_nothing_is_keyed_without_the_learning_fields():
    # a new train ratio or learning rate must not re-key the random floor's scores; what
    # its evaluation reads (episodes, their cap, the envs run at once) still does
    def key(protocol, *over):
        return resolve(JobRequest("random", ENV_A, protocol, "smoke", 0, tuple(over))).config_hash
    learning = (("train_ratio", 64.0), ("lr_world_model", 1e-3), ("batch_size", 3),
                ("prefill", 7), ("grad_clip", 5.0))
    assert key("evaluate", *learning) == key("evaluate")
    for read in (("eval_episodes", 3), ("episode_steps", 50), ("num_envs", 2)):
        assert key("evaluate", read) != key("evaluate"), read
    for field in learning:
        assert key("oracle", field) != key("oracle"), field


def test_config_hash_ignores_new_defaults_and_where_a_job_runs():
    # a key hashes departures from the agent's defaults: an agent that gains a setting
    # whose default keeps its behaviour (or device="auto") keeps its stored results' keys
    class Plain(StatelessRandom):
        @classmethod
        def default_config(cls, budget):
            return {"width": 8, "device": "cpu"}

    class Grown(Plain):
        @classmethod
        def default_config(cls, budget):
            return {"width": 8, "device": "auto", "precision": "fp32"}

    request = JobRequest("random", ENV_A, "zeroshot-a", "smoke", 0)
    base = resolve(request, Plain)
    assert resolve(request, Grown).config_hash == base.config_hash
    moved = dataclasses.replace(request, overrides=(("device", "cuda:1"),))
    assert resolve(moved, Plain).config_hash == base.config_hash
    for changed in ((("width", 16),), (("batch_size", 3),)):
        assert resolve(dataclasses.replace(request, overrides=changed), Plain).config_hash \
            != base.config_hash
    # the budget's numbers are always part of the key, even where the agent sets them
    assert "batch_size" in hashed_config(base.config, base.config)
