"""Checks an agent author can run in their own tests.

    from ood_suite.evaluator.testing import check_agent
    check_agent("mypkg.agent:MyAgent", tmp_path)        # raises AssertionError on a problem

:func:`check_agent` runs a tiny job through pretrain -> adapt -> evaluate twice — once
straight through, once stopped every few dozen env steps (as if killed) and resumed from
its checkpoints until it ends — and asserts that both give the same result. That holds only if the
agent follows the contract (agent.py): actions of the right shape in [-1, 1], no reward
expected while pretraining, and a ``save``/``load`` that captures every state that
matters (weights, optimisers, normalisers, random generators).
"""
from __future__ import annotations

import os
from typing import Any, Mapping

from ood_suite.evaluator.protocols import JobRequest, resolve
from ood_suite.evaluator.runner import Interrupted, RunOptions, run_job

TINY: dict[str, Any] = {
    "obs_mode": "state", "pretrain_steps": 120, "adapt_steps": 80, "scratch_steps": 120,
    "eval_episodes": 2, "episode_steps": 40, "prefill": 20, "batch_size": 4, "seq_len": 8,
    "train_ratio": 8, "replay_capacity": 100, "checkpoint_every": 40, "replay_chunk": 16,
    "log_every": 40,
}
_VARYING = {"wall_s", "env_steps_per_s", "updates_per_s", "resumed_at", "cached", "cache_key"}


def comparable(result: Mapping[str, Any]) -> dict[str, Any]:
    """A result without what legitimately varies between runs (timings, resume points)."""
    return {"metrics": result["metrics"],
            "phases": [{k: v for k, v in p.items() if k not in _VARYING}
                       for p in result["phases"]]}


def check_agent(agent: str, workdir: str | os.PathLike, env_id: str = "OOD/CheetahRun-Train-v0",
                protocol: str = "fewshot-b", **overrides: Any) -> dict[str, Any]:
    """Assert that ``agent`` runs a tiny job and resumes it exactly; returns the result."""
    settings = {**TINY, **overrides}
    if "obs_mode" not in overrides:
        from ood_suite.evaluator import registry
        settings["obs_mode"] = getattr(registry.load(agent), "obs_mode", "state")
    job = resolve(JobRequest(agent, env_id, protocol, "smoke", 0, tuple(settings.items())))
    workdir = os.fspath(workdir)
    quiet = lambda m: None  # noqa: E731
    ref = run_job(job, RunOptions(runs_dir=os.path.join(workdir, "straight"), tensorboard=False,
                                  stage_cache=False, log=quiet))
    # run again, stopping (as if killed) every K env steps and resuming, until it ends
    k = int(settings["checkpoint_every"]) + int(settings["episode_steps"]) // 2
    resumed_dir = os.path.join(workdir, "resumed")
    stops = 0
    while True:
        try:
            again = run_job(job, RunOptions(runs_dir=resumed_dir, tensorboard=False,
                                            stage_cache=False, stop_after_env_steps=k, log=quiet))
            break
        except Interrupted:
            stops += 1
            if stops > 1000:
                raise AssertionError("the resumed job makes no progress") from None
    assert again["checkpointable"], f"{agent} does not override save(): it is never checkpointed"
    a, b = comparable(ref), comparable(again)
    assert a == b, (f"{agent}: the resumed job differs from the uninterrupted one — save/load "
                    f"misses some state.\nstraight: {a}\nresumed:  {b}")
    return ref
