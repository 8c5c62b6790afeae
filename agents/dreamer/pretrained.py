"""``--agent pretrained``: a trained DreamerV3-family policy from a weights file, frozen.

    ood-eval --agent pretrained --set weights=agents/weights/NAME.pt \\
        --env OOD/WalkerWalk-UnseenView-v0 --budget cpu          # protocol: evaluate

The file is an export of :mod:`agents.dreamer.weights` (encoder, RSSM, actor), read with
``torch.load(..., weights_only=True)``. ``weights`` is a path, or the bare name of a file
shipped in the package's ``agents/weights/``. The agent acts as the full DreamerV3 agent
acts in ``eval`` mode (posterior mode, actor mode), in every mode, and never learns: its
default protocol is ``evaluate`` (no learning stage), and under any other protocol the
evaluator keeps no replay for it and never calls ``train``. Results key on the file's
content: the job config carries its SHA-256 (``weights_sha256``).
"""
from __future__ import annotations

import os
from importlib import resources
from typing import Any, Mapping

import gymnasium as gym
import numpy as np
import torch

from ood_suite.evaluator.agent import Agent
from ood_suite.evaluator.replay import sha256_file

from .runtime import resolve_device
from .weights import WeightsError, load_policy

__all__ = ["Pretrained", "resolve_weights", "packaged_weights_dir"]


def packaged_weights_dir() -> str:
    """``agents/weights/`` of the installed package (package data)."""
    return str(resources.files("agents") / "weights")


def resolve_weights(value: Any) -> str:
    """The weights file a ``weights`` setting names (WeightsError if none)."""
    if not value or not isinstance(value, str):
        raise WeightsError("the pretrained agent needs a weights file: --set "
                           "weights=PATH (an export of agents.dreamer.weights)")
    if os.path.isfile(value):
        return value
    packaged = os.path.join(packaged_weights_dir(), value)
    if os.sep not in value and os.path.isfile(packaged):
        return packaged
    raise WeightsError(f"weights file {value!r} not found (neither a path nor a file in "
                       f"the package's agents/weights/)")


class Pretrained(Agent):
    """A frozen DreamerV3-family policy loaded from a weights file (--set weights=PATH)."""

    name = "pretrained"
    obs_mode = "pixels"
    needs_replay = False
    default_protocol = "evaluate"
    version = "1"

    @classmethod
    def default_config(cls, budget: str) -> dict[str, Any]:
        return {"weights": None, "device": "auto"}

    @classmethod
    def prepare_config(cls, config: Mapping[str, Any]) -> dict[str, Any]:
        """A usage error before any job runs if the file is missing or unusable; the
        config then carries the file's SHA-256, so results key on its content."""
        path = resolve_weights(config.get("weights"))
        load_policy(path)
        return {**config, "weights_sha256": sha256_file(path)}

    def __init__(self, observation_space: gym.Space, action_space: gym.spaces.Box,
                 config: Mapping[str, Any] | None = None, seed: int = 0):
        super().__init__(observation_space, action_space, config, seed)
        self.device = resolve_device(self.config.get("device"))
        path = resolve_weights(self.config.get("weights"))
        sha = self.config.get("weights_sha256")
        if sha is not None and sha256_file(path) != sha:
            raise WeightsError(f"{path} changed since the job was planned (SHA-256 "
                               f"differs from the job config's)")
        self.net, self.header = load_policy(path, self.device)
        space = observation_space
        if isinstance(space, gym.spaces.Dict):
            space = space.spaces.get("pixels", space.spaces.get("image"))
        image_shape = tuple(getattr(space, "shape", ()) or ())
        spec = self.header["spec"]
        if image_shape != tuple(spec["image_shape"]):
            raise WeightsError(f"{path} was trained on images {tuple(spec['image_shape'])}, "
                               f"the env gives {observation_space}")
        if int(np.prod(action_space.shape)) != int(np.prod(spec["action_shape"])):
            raise WeightsError(f"{path} acts with {spec['action_shape']} actions, the env "
                               f"takes {action_space.shape}")

    @property
    def provenance(self) -> dict[str, Any]:
        return dict(self.header["provenance"])

    def initial_state(self, batch_size: int) -> Any:
        return self.net.initial_state(batch_size)

    def policy(self, obs: Any, is_first: np.ndarray, state: Any, mode: str
               ) -> tuple[np.ndarray, Any]:
        # deterministic in every mode: a frozen policy has nothing to explore for
        pixels = obs.get("pixels", obs.get("image")) if isinstance(obs, Mapping) else obs
        pixels = np.asarray(pixels)
        if pixels.ndim == 3:
            pixels = pixels[None]
        b = pixels.shape[0]
        if state is None:
            state = self.initial_state(b)
        first = torch.as_tensor(np.asarray(is_first, dtype=bool).reshape(b),
                                device=self.device)
        action, state = self.net.act(torch.as_tensor(pixels, device=self.device), first, state)
        out = action.cpu().numpy().astype(np.float32).reshape(b, *self.action_space.shape)
        return out, state

    def train(self, batch: Mapping[str, np.ndarray]) -> dict[str, float]:
        return {}
