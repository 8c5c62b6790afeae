"""The agent contract: what the evaluator needs from any learner.

The evaluator owns the loop (interaction, replay, train ratio, checkpoints, logging);
an agent only acts, learns from replayed batches, and is told which phase it is in.
Third-party agents subclass :class:`Agent` and register under the entry-point group
``ood_suite.agents`` (or are named ``module:Class`` on the command line).

Array conventions (B = number of parallel envs or batch rows, T = sequence length):
- ``obs``: the env's observation batched over B; for the default pixel envs a uint8
  array ``[B, H, W, 3]``; for ``obs_mode="both"`` a dict of such arrays.
- replay batches (``train``): a dict of arrays ``[B, T, ...]`` with keys ``obs``,
  ``action`` (float32, in [-1, 1]), ``is_first``, ``is_terminal`` (bool) and, except
  in reward-free phases, ``reward`` (float32). The reward of index t is the one
  received on arriving at ``obs[t]``; ``action[t]`` is the action taken at ``obs[t]``.
  The evaluator adds ``is_last`` (bool: the episode ended at ``obs[t]``, by termination
  or time limit; its ``action`` is all zeros, as no action was taken there). Chunks are
  drawn uniformly from each env's continuous stream, so a chunk may cross an episode
  boundary: the row after an ``is_last`` row has ``is_first`` set and reward 0.

How the evaluator drives an agent (``ood_suite.evaluator.runner``; BENCHMARK.md,
"Protocols")::

    agent = AgentClass(observation_space, action_space, config, seed)
    for stage in job.stages:                      # e.g. pretrain -> adapt_b -> evaluate
        agent.begin_phase(stage.phase, total_steps=..., env_id=..., ...)
        state = agent.initial_state(num_envs)
        loop:  action, state = agent.policy(obs, is_first, state, "explore" | "eval")
               env step, replay add
               agent.train(batch)  # learning phases only, train_ratio replayed steps per env step
               agent.save(path)    # every checkpoint_every env steps (at episode boundaries)
        agent.end_phase(stage.phase, ...)

- ``config`` is the job's resolved configuration: the budget's numbers (``batch_size``,
  ``seq_len``, ``lr_world_model``, ``lr_actor_critic``, ``lr_dynamics_finetune``,
  ``grad_clip``, the phase lengths, ...) merged with :meth:`default_config` and the
  command line's ``--set`` overrides. An agent reads its hyperparameters from it.
- In ``PRETRAIN`` batches carry no ``reward``: the agent learns from its own intrinsic
  reward only. ``ADAPT_A`` / ``ADAPT_B`` / ``SCRATCH`` batches carry the env's reward.
- ``EVALUATE`` calls only :meth:`policy` with ``mode="eval"`` (deterministic policy).
- Resume: after a crash the evaluator builds a fresh agent, calls :meth:`load` on the
  last good checkpoint and then :meth:`resume_phase` (not :meth:`begin_phase`, which may
  re-initialise networks). ``save`` must therefore capture *everything* that influences
  later behaviour, random generators included: a job's result must be the same whether
  or not it was interrupted. The same checkpoint is used to share an identical phase
  between jobs (a pretraining reused by several targets), so the same rule makes that
  sharing exact. An agent that does not override :meth:`save` is not checkpointed (its
  jobs restart from scratch after a crash and share nothing).
- Determinism: draw randomness only from generators seeded from ``seed``.

Declared needs (class attributes): ``obs_mode`` (what the env should emit),
``needs_replay`` (False: the evaluator keeps no replay and never calls ``train``),
``default_protocol`` (the protocol used when the command line names none, e.g. an oracle
agent sets ``"oracle"``), and ``version`` (part of the results' code version: bump it
when the agent's behaviour changes, so old results are not mistaken for new ones). A
job's key hashes only the settings that depart from the agent's ``default_config``
(and the budget's fields): the defaults are the agent's code, so changing one is a
change of behaviour and needs a version bump; adding a setting whose default keeps the
behaviour needs none.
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
LEARNING_PHASES = (PRETRAIN, ADAPT_A, ADAPT_B, SCRATCH)

# ``mode`` argument of :meth:`Agent.policy`.
EXPLORE = "explore"
EVAL = "eval"


def job_config_keys() -> frozenset[str]:
    """Every key the evaluator itself puts in a job's config (the budget's fields, the
    observation mode, the env kwargs of every stage and of the target's stages only): an
    agent that refuses unknown config keys accepts these (its own keys come on top)."""
    from ood_suite.evaluator.budgets import FIELDS
    return frozenset(FIELDS) | {"obs_mode", "env_kwargs", "target_env_kwargs"}


class Agent(abc.ABC):
    """Base class of every agent the evaluator can score."""

    #: short registry name, e.g. "dreamsac"
    name: str = "agent"
    #: observation mode the agent wants from the env ("pixels", "state" or "both")
    obs_mode: str = "pixels"
    #: False: the evaluator keeps no replay buffer and never calls :meth:`train`
    needs_replay: bool = True
    #: protocol run when the command line gives none (see ``protocols.PROTOCOLS``)
    default_protocol: str = "zeroshot-a"
    #: the agent's own version; part of the results store's code version
    version: str = "0"

    def __init__(self, observation_space: gym.Space, action_space: gym.spaces.Box,
                 config: Mapping[str, Any] | None = None, seed: int = 0):
        self.observation_space = observation_space
        self.action_space = action_space
        self.config = dict(config or {})
        self.seed = seed
        self.phase: str | None = None

    @classmethod
    def default_config(cls, budget: str) -> dict[str, Any]:
        """Agent hyperparameters for a budget name ("smoke", "cpu", "paper").

        Keys that are budget fields (``batch_size``, ``train_ratio``, ...) override the
        budget's value for this agent; the phase lengths and evaluation episodes of a
        budget cannot be overridden here (they are the protocol).
        """
        return {}

    @classmethod
    def prepare_config(cls, config: Mapping[str, Any]) -> dict[str, Any]:
        """Check and complete a job's resolved config while the grid is planned, before
        any job runs. A ``ValueError`` is a usage error (the CLI exits 2 and starts
        nothing); the returned dict is the job's config (hashed into the result key).
        Default: unchanged.
        """
        return dict(config)

    def begin_phase(self, phase: str, **info: Any) -> None:
        """Called before each phase; ``info`` carries e.g. ``total_steps``."""
        if phase not in PHASES:
            raise ValueError(f"unknown phase {phase!r}; expected one of {PHASES}")
        self.phase = phase

    def resume_phase(self, phase: str, **info: Any) -> None:
        """Called instead of :meth:`begin_phase` after :meth:`load` of a mid-phase
        checkpoint; the loaded state is kept (``info`` as for ``begin_phase``)."""
        if phase not in PHASES:
            raise ValueError(f"unknown phase {phase!r}; expected one of {PHASES}")
        self.phase = phase

    def end_phase(self, phase: str, **info: Any) -> None:
        """Called when a phase has run its steps (``info``: ``env_steps``, ``updates``)."""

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

    def save(self, path: str) -> None:
        """Write everything needed to resume (weights, optimiser, normalisers, RNGs).

        ``path`` does not exist yet; write one file there or create a directory there.
        """

    def load(self, path: str) -> None:
        """Inverse of :meth:`save`."""

    @classmethod
    def supports_checkpoints(cls) -> bool:
        """True when the class overrides :meth:`save` (so the evaluator checkpoints it)."""
        return cls.save is not Agent.save
