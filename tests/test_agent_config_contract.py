"""Every reference agent accepts every key the evaluator puts in a job's config."""
from __future__ import annotations

import gymnasium as gym
import pytest

import ood_suite  # noqa: F401  (registers the IDs)
from ood_suite.evaluator.agent import job_config_keys
from ood_suite.evaluator.protocols import JobRequest, resolve

REFERENCE = ("random", "dreamerv3", "oracle", "dreamerv3-rnd", "dreamerv3-icm",
             "dreamerv3-p2e", "dreamsac")
ENV = "OOD/ReacherHard-UnseenGravity-v0"


@pytest.fixture(scope="module")
def spaces():
    env = gym.make(ENV)
    yield env.observation_space, env.action_space
    env.close()


@pytest.mark.parametrize("agent", REFERENCE)
def test_reference_agents_take_a_target_severity_override(agent, spaces):
    # the README's severity sweep: --set 'target_env_kwargs={"gravity_scale": 1.25}'
    job = resolve(JobRequest(agent, ENV, "oracle" if agent == "oracle" else "zeroshot-a",
                          "smoke", 0, (("target_env_kwargs", {"gravity_scale": 1.25}),)))
    assert job.config["target_env_kwargs"] == {"gravity_scale": 1.25}
    from ood_suite.evaluator import registry
    registry.load(agent)(*spaces, job.config, 0)      # the old resolver raised here


def test_the_contract_names_what_the_evaluator_adds():
    keys = job_config_keys()
    assert {"obs_mode", "env_kwargs", "target_env_kwargs", "batch_size"} <= keys
    assert "budget" not in keys                         # never put in a job's config


@pytest.mark.parametrize("agent", REFERENCE[1:])
def test_the_budgets_learning_rates_and_clip_reach_every_reference_agent(agent, spaces):
    # the cpu budget's rates differ from the agents' own defaults (Table 7's); the agent's
    # default_config used to override them silently
    from ood_suite.evaluator import budgets, registry
    job = resolve(JobRequest(agent, ENV, "oracle" if agent == "oracle" else "zeroshot-a",
                          "cpu", 0, ()))
    want = {k: budgets.BUDGETS["cpu"][k] for k in budgets.AGENT_FIELDS}
    assert {k: job.config[k] for k in want} == want
    assert want["lr_world_model"] != 1e-4           # the case that shows it
    agent_ = registry.load(agent)(*spaces, dict(job.config, preset="tiny"), 0)
    assert agent_.cfg["lr_world_model"] == want["lr_world_model"]


@pytest.mark.parametrize("agent", REFERENCE[1:] + ("pretrained",))
def test_every_torch_agent_takes_the_gpu_when_there_is_one(agent):
    # README, "GPUs": the torch agents default to device=auto (CUDA when torch sees a GPU);
    # `pretrained` used to default to the CPU
    from ood_suite.evaluator import registry
    assert registry.load(agent).default_config("cpu")["device"] == "auto"
