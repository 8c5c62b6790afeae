"""Which stages get which env kwargs, one job per env spelling, TensorBoard after a resume."""
from __future__ import annotations

from pathlib import Path

import pytest

from ood_suite.evaluator.protocols import ConfigError, JobRequest, resolve
from ood_suite.evaluator.runner import Interrupted, RunOptions, env_kwargs_for, run_job
from test_evaluator_helpers import ENV_A, ENV_B, tiny


def _job(env=ENV_B, protocol="fewshot-b", **more):
    return resolve(JobRequest("random", env, protocol, "smoke", 3, tiny(**more)))


def test_target_env_kwargs_reach_the_target_env_only():
    job = _job(env_kwargs={"size": 32}, target_env_kwargs={"gravity_scale": 1.25})
    train, target = (s.env_id for s in job.stages[:2])
    assert train == ENV_A and target == ENV_B
    on_train = env_kwargs_for(train, job.config, job.request.env_id)
    on_target = env_kwargs_for(target, job.config, job.request.env_id)
    assert on_train["size"] == 32 and "gravity_scale" not in on_train
    assert on_target["size"] == 32 and on_target["gravity_scale"] == 1.25


def test_a_phase_run_with_the_target_kwargs_is_not_another_targets_cached_phase():
    from ood_suite.evaluator.runner import JobRunner
    shift = {"gravity_scale": 1.25}

    def keys(env, **more):
        r = JobRunner(_job(env=env, protocol="zeroshot-a", **more), RunOptions(runs_dir="x"))
        return [r._cache_key(k) for k in range(2)]
    # Train as the target trains on itself: its pretraining ran shifted, the other's not
    own, other = keys(ENV_A, target_env_kwargs=shift), keys(ENV_B, target_env_kwargs=shift)
    assert own[0] != other[0] and own[1] != other[1]
    # unshifted, both targets share the two phases
    assert keys(ENV_A) == keys(ENV_B)
    # and so do two shifted targets whose shift does not reach their Train env's phases
    assert keys(ENV_B, target_env_kwargs=shift) == keys(
        "OOD/CheetahRun-UnseenGravity-v0", target_env_kwargs=shift)


def test_target_env_kwargs_leave_other_jobs_keys_unchanged():
    # the key is absent unless set: a job without it hashes as before the key existed
    assert "target_env_kwargs" not in _job().config
    assert _job().config_hash != _job(target_env_kwargs={"gravity_scale": 1.25}).config_hash
    with pytest.raises(ConfigError, match="target_env_kwargs must be a JSON object"):
        _job(target_env_kwargs=[1.25])


def test_both_spellings_of_a_suite_env_are_one_job():
    bare, prefixed = _job(), _job(env=f"ood_suite:{ENV_B}")
    assert prefixed.request.env_id == ENV_B and prefixed.key == bare.key
    assert prefixed.dirname == bare.dirname
    # another module's prefix stays: the job must import that module to make the env
    other = _job(env=f"ood_suite.envs:{ENV_B}", protocol="evaluate")
    assert other.request.env_id == f"ood_suite.envs:{ENV_B}" and other.key != bare.key


def _tensorboard_steps(job_dir: str) -> dict[str, list[int]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    acc = EventAccumulator(str(Path(job_dir, "tb")))
    acc.Reload()
    return {tag: sorted(e.step for e in acc.Scalars(tag)) for tag in acc.Tags()["scalars"]}


def test_tensorboard_after_a_resume_holds_every_record_once(tmp_path):
    job = _job()
    opts = dict(tensorboard=True, stage_cache=False)
    ref = run_job(job, RunOptions(runs_dir=str(tmp_path / "ref"), **opts))
    # stops at the pretraining checkpoint of 80 env steps, where a record is logged too
    with pytest.raises(Interrupted):
        run_job(job, RunOptions(runs_dir=str(tmp_path / "cut"), stop_after_env_steps=100,
                                **opts))
    resumed = run_job(job, RunOptions(runs_dir=str(tmp_path / "cut"), **opts))
    want = _tensorboard_steps(ref["job_dir"])
    assert want and _tensorboard_steps(resumed["job_dir"]) == want
