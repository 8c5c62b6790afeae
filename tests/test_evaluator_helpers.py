"""Shared pieces of the evaluator tests: tiny budgets, misbehaving agents, result views.

The agents here are named ``test_evaluator_helpers:Class`` on the command line (the
tests put this folder on PYTHONPATH), exactly as a third-party ``module:Class`` agent.
"""
from __future__ import annotations

import os
import signal
import sys

from agents.random_agent import RandomAgent
import numpy as np

from ood_suite.evaluator.agent import ADAPT_A, ADAPT_B, Agent

HERE = os.path.dirname(os.path.abspath(__file__))

# Two cheap OOD envs with a dense reward (non-zero returns make result comparisons bite).
ENV_A = "OOD/CheetahRun-Train-v0"
ENV_B = "OOD/CheetahRun-UnseenFriction-v0"

# A whole pretrain -> adapt -> evaluate job in well under a second of env time.
TINY = {"obs_mode": "state", "pretrain_steps": 120, "adapt_steps": 80, "scratch_steps": 120,
        "eval_episodes": 2, "episode_steps": 40, "prefill": 20, "batch_size": 4, "seq_len": 8,
        "train_ratio": 8, "replay_capacity": 100, "checkpoint_every": 40, "replay_chunk": 16,
        "log_every": 40}


def tiny(**more) -> tuple[tuple[str, object], ...]:
    return tuple({**TINY, **more}.items())


def tiny_cli(**more) -> list[str]:
    import json
    return ["--set"] + [f"{k}={json.dumps(v)}" for k, v in {**TINY, **more}.items()]


def cli_env() -> dict[str, str]:
    env = dict(os.environ, MUJOCO_GL="egl", OMP_WAIT_POLICY="PASSIVE")
    env["PYTHONPATH"] = os.pathsep.join(p for p in (HERE, env.get("PYTHONPATH")) if p)
    return env


def comparable(result_or_row: dict) -> dict:
    """A job's result without what legitimately varies between runs (timings, hosts)."""
    phases = result_or_row["phases"]
    drop = {"wall_s", "env_steps_per_s", "updates_per_s", "resumed_at", "cached", "cache_key"}
    return {"metrics": result_or_row["metrics"],
            "phases": [{k: v for k, v in p.items() if k not in drop} for p in phases]}


class FailingAgent(RandomAgent):
    """Raises in its first adaptation update (a buggy learner)."""

    name = "failing"

    def train(self, batch):
        if self.phase in (ADAPT_A, ADAPT_B):
            raise ValueError("boom: deliberate failure in adaptation")
        return super().train(batch)


class CrashingAgent(RandomAgent):
    """Kills its own process with SIGSEGV while pretraining (a native crash)."""

    name = "crashing"

    def train(self, batch):
        sys.stderr.flush()
        os.kill(os.getpid(), signal.SIGSEGV)


class FlakyCrashingAgent(RandomAgent):
    """Kills its own process with SIGSEGV once (the first time, marked by the file named in
    $OOD_TEST_CRASH_MARKER), halfway through pretraining: a crash that a retry survives."""

    name = "flaky"

    def train(self, batch):
        marker = os.environ["OOD_TEST_CRASH_MARKER"]
        self._n = getattr(self, "_n", 0) + 1
        if self._n > 5 and not os.path.exists(marker):
            open(marker, "w").close()
            sys.stderr.flush()
            os.kill(os.getpid(), signal.SIGSEGV)
        return super().train(batch)


class StatelessRandom(RandomAgent):
    """A random agent without save/load: never checkpointed (restarts from scratch)."""

    save = Agent.save   # the base no-op
    load = Agent.load


class BadShape(StatelessRandom):
    """Returns actions of the wrong shape (the runner must refuse them)."""

    def policy(self, obs, is_first, state, mode):
        return np.zeros((len(is_first), 99), np.float32), state


class ForgetfulRandom(RandomAgent):
    """Checkpoints its counters but not its generator: resumed jobs drift."""

    def load(self, path):
        state = self.rng.bit_generator.state
        super().load(path)
        self.rng.bit_generator.state = state
