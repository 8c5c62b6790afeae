"""A random agent that records which GPUs its process sees (tests of the backends)."""
from __future__ import annotations

import json
import os

from agents.random_agent import RandomAgent


class GpuProbeAgent(RandomAgent):
    """Writes ``CUDA_VISIBLE_DEVICES`` and the device ``auto`` resolves to, one file per
    job (named by seed) in ``$OOD_GPU_PROBE_DIR``, then acts like the random agent."""

    name = "gpu-probe"

    def __init__(self, observation_space, action_space, config=None, seed: int = 0):
        super().__init__(observation_space, action_space, config, seed)
        from agents.dreamer.runtime import resolve_device
        self.device = resolve_device("auto")          # what a torch agent would take
        with open(os.path.join(os.environ["OOD_GPU_PROBE_DIR"], f"{seed}.json"), "w") as f:
            json.dump({"visible": os.environ.get("CUDA_VISIBLE_DEVICES"), "pid": os.getpid(),
                       "auto": str(resolve_device("auto"))}, f)
