"""The reward-stream plug interface of the backbone (exploration bonuses and friends).

A reward stream is an ``nn.Module`` with a ``name`` that

- learns from real replay data: ``update(ctx: ReplayContext) -> metrics`` (it owns its
  parameters and optimiser; the backbone never steps them), and
- scores imagined transitions: ``reward(traj: Imagined) -> [H, N]``, the reward for
  arriving at ``traj.feat[t + 1]`` from ``traj.feat[t]`` with ``traj.action[t]``. It must
  be differentiable with respect to the trajectory (the actor learns by backpropagating
  through it) and must not be trained by that gradient (the backbone only steps the actor).

The backbone gives every stream its own critic (slow EMA critic included) and its own
return normaliser, and mixes the normalised advantages with per-phase weights (see
:class:`agents.dreamer.agent.DreamerAgent.stream_weights`). The extrinsic stream ``extr``
is built in (the world model's reward head). Streams defined on observations rather than
latents (RND on pixels) fit the same interface by distilling their reward into a latent
head in ``update`` and reading that head in ``reward``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
import torch.nn as nn

from .rssm import State

__all__ = ["ReplayContext", "Imagined", "RewardStream"]


@dataclass
class ReplayContext:
    """A replayed batch after the world model's update (everything detached)."""
    image: torch.Tensor          # [B, T, H, W, C] float, obs/255 - 0.5
    action: torch.Tensor         # [B, T, A], action[t] taken at obs[t]
    is_first: torch.Tensor       # [B, T] bool
    post: State                  # posterior states [B, T, ...]
    feat: torch.Tensor           # [B, T, F]
    dynamics: nn.Module          # to read deter/stoch parts: dynamics.deter(post) ...
    step: int = 0                # the agent's update counter


@dataclass
class Imagined:
    """An imagined trajectory (differentiable with respect to the actor)."""
    state: State                 # [H+1, N, ...]
    feat: torch.Tensor           # [H+1, N, F]
    action: torch.Tensor         # [H+1, N, A] (the last one is not used)
    dynamics: nn.Module


class RewardStream(nn.Module):
    """Base class of the pluggable reward streams (see the module docstring)."""

    name: str = "stream"

    def update(self, ctx: ReplayContext) -> dict[str, float]:
        return {}

    def reward(self, traj: Imagined) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        """Optimisers to checkpoint (name → optimiser)."""
        opt = getattr(self, "opt", None)
        return {} if opt is None else {"opt": opt}

    def extra_state(self) -> dict[str, Any]:
        return {}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        pass
