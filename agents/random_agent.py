"""The random agent: uniform actions, no learning — the floor of every table.

It also exercises the whole pipeline before any learner exists: it checks that each
replayed batch has the contract's keys and shapes (no ``reward`` while pretraining), and
folds a checksum of every batch into its ``train`` metrics, so a job's stored result
depends on exactly which data the replay served (the determinism and resume tests rely
on that). Its state (generator, counters) is checkpointed, so interrupted jobs resume
exactly.
"""
from __future__ import annotations

import json
import time
import zlib
from typing import Any, Mapping

import numpy as np

from ood_suite.evaluator.agent import PRETRAIN, Agent


class RandomAgent(Agent):
    """Uniform random actions in [-1, 1] from a seeded generator; learns nothing."""

    name = "random"
    obs_mode = "pixels"
    version = "1"

    def __init__(self, observation_space, action_space, config=None, seed: int = 0):
        super().__init__(observation_space, action_space, config, seed)
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5A4D]))
        self.updates = 0
        self.update_cost_s = float(self.config.get("update_cost_s", 0.0))

    @classmethod
    def default_config(cls, budget: str) -> dict[str, Any]:
        # update_cost_s: seconds each update sleeps, to emulate an expensive learner in
        # crash tests and benchmarks (0 = as fast as the replay can serve batches).
        return {"update_cost_s": 0.0}

    def policy(self, obs, is_first, state, mode):
        n = len(is_first)
        shape = (n,) + tuple(self.action_space.shape)
        return self.rng.uniform(-1.0, 1.0, size=shape).astype(np.float32), state

    def train(self, batch: Mapping[str, Any]) -> dict[str, float]:
        keys = {"obs", "action", "is_first", "is_terminal", "is_last"}
        missing = keys - set(batch)
        if missing:
            raise KeyError(f"replay batch lacks {sorted(missing)}")
        if (self.phase == PRETRAIN) == ("reward" in batch):
            raise AssertionError(f"phase {self.phase}: batch {'has' if 'reward' in batch else 'lacks'}"
                                 f" a reward")
        b, t = batch["action"].shape[:2]
        if batch["action"].shape[2:] != self.action_space.shape:
            raise AssertionError(f"batch actions have shape {batch['action'].shape}")
        crc = 0
        for k in sorted(batch):
            v = batch[k]
            leaves = [v[name] for name in sorted(v)] if isinstance(v, Mapping) else [v]
            for leaf in leaves:
                if leaf.shape[:2] != (b, t):
                    raise AssertionError(f"batch[{k!r}] has shape {leaf.shape}")
                crc = zlib.crc32(np.ascontiguousarray(leaf).tobytes(), crc)
        if self.update_cost_s:
            time.sleep(self.update_cost_s)
        self.updates += 1
        out = {"batch_checksum": crc / 2**32}
        if "reward" in batch:
            out["batch_reward_mean"] = float(np.mean(batch["reward"]))
        return out

    def save(self, path: str) -> None:
        with open(path, "w") as f:
            json.dump({"rng": self.rng.bit_generator.state, "updates": self.updates,
                       "phase": self.phase}, f)

    def load(self, path: str) -> None:
        with open(path) as f:
            d = json.load(f)
        self.rng.bit_generator.state = d["rng"]
        self.updates = int(d["updates"])
        self.phase = d["phase"]
