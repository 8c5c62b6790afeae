"""The agent contract: what the evaluator needs from any learner.

The evaluator owns the loop (interaction, replay, train ratio, checkpoints, logging);
an agent only acts, learns from replayed batches, and is told which phase it is in.
Third-party agents subclass :class:`Agent` and register under the entry-point group
``ood_suite.agents`` (or are named ``module:Class`` on the command line).

Array conventions (B = number of parallel envs or batch rows, T = sequence length):
- ``obs``: the env's observation batched over B; for the default pixel envs a uint8
  array ``[B, H, W, 3]``.
- replay batches (``train``): a dict of arrays ``[B, T, ...]`` with keys ``obs``,
  ``action`` (float32, in [-1, 1]), ``is_first``, ``is_terminal`` (bool) and, except
  in reward-free phases, ``reward`` (float32). The reward of index t is the one
  received on arriving at ``obs[t]``; ``action[t]`` is the action taken at ``obs[t]``.
"""
from __future__ import annotations

import abc
from typing import Any, Mapping

import gymnasium as gym
import numpy as np

# Phases of the protocols (BENCHMARK.md, "Protocols").
PRETRAIN = "pretrain"   # reward-free: batches carry no "reward"
ADAPT_A = "adapt_a"     # in-distribution adaptation: world model frozen, actor re-initialised
ADAPT_B = "adapt_b"     # OOD adaptation: encoder frozen, dynamics fine-tuned, actor trained
SCRATCH = "scratch"     # oracle: trained from scratch on the target env's reward
EVALUATE = "evaluate"   # no learning; deterministic policy
PHASES = (PRETRAIN, ADAPT_A, ADAPT_B, SCRATCH, EVALUATE)


class Agent(abc.ABC):
    """Base class of every agent the evaluator can score."""

    #: short registry name, e.g. "dreamsac"
    name: str = "agent"
    #: observation mode the agent wants from the env ("pixels", "state" or "both")
    obs_mode: str = "pixels"

    def __init__(self, observation_space: gym.Space, action_space: gym.spaces.Box,
                 config: Mapping[str, Any] | None = None, seed: int = 0):
        self.observation_space = observation_space
        self.action_space = action_space
        self.config = dict(config or {})
        self.seed = seed
        self.phase: str | None = None

    @classmethod
    def default_config(cls, budget: str) -> dict[str, Any]:
        """Agent hyperparameters for a budget name ("smoke", "cpu", "paper")."""
        return {}

    def begin_phase(self, phase: str, **info: Any) -> None:
        """Called before each phase; ``info`` carries e.g. ``total_steps``."""
        if phase not in PHASES:
            raise ValueError(f"unknown phase {phase!r}; expected one of {PHASES}")
        self.phase = phase

    def initial_state(self, batch_size: int) -> Any:
        """Recurrent state for ``batch_size`` fresh episodes (None if stateless)."""
        return None

    @abc.abstractmethod
    def policy(self, obs: Any, is_first: np.ndarray, state: Any, mode: str
               ) -> tuple[np.ndarray, Any]:
        """Actions ``[B, A]`` in [-1, 1] and the next state.

        ``is_first[b]`` marks the first observation of an episode (reset the state of
        row b); ``mode`` is "explore" (stochastic, while collecting) or "eval"
        (deterministic).
        """

    def train(self, batch: Mapping[str, np.ndarray]) -> dict[str, float]:
        """One update on a replayed batch; returns scalar metrics."""
        return {}

    def intrinsic_reward_name(self) -> str | None:
        """Name of the exploration bonus used in reward-free phases (for logs)."""
        return None

    def save(self, path: str) -> None:
        """Write everything needed to resume (weights, optimiser, normalisers)."""

    def load(self, path: str) -> None:
        """Inverse of :meth:`save`."""
