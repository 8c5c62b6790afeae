"""DreamerV3 backbone (2023 version, arXiv:2301.04104 v1) in PyTorch.

Modules: :mod:`.dists` (symlog, two-hot, unimix categoricals, bounded Normal),
:mod:`.nets` (MLP, CNN encoder/decoder; LayerNorm + SiLU), :mod:`.rssm` (the RSSM and the
dynamics protocol), :mod:`.world_model`, :mod:`.behavior` (actor, critics, λ-returns,
return normalisation), :mod:`.streams` (the reward-stream plug interface),
:mod:`.config` (presets and budgets as data), :mod:`.agent` (the registered agents).

The agent classes are imported lazily (``from agents.dreamer import DreamerV3``) so the
exploration plugs in :mod:`agents.explore` can import the backbone pieces freely.
"""
from __future__ import annotations

from typing import Any

_AGENT_NAMES = {"DreamerAgent", "DreamerV3", "DreamerV3RND", "DreamerV3ICM", "DreamerV3P2E",
                "Oracle", "STREAMS", "register_stream"}


def __getattr__(name: str) -> Any:
    if name in _AGENT_NAMES:
        from . import agent
        return getattr(agent, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
