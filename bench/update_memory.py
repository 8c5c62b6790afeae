"""Peak memory of one update at the ``paper`` preset, on the CPU, at a scaled batch.

    python bench/update_memory.py dreamsac 1 32 imag_chunk=16 checkpoint_encoder=1

runs, in a fresh process: build the agent (paper preset, batch B × T given), one warm-up
update (optimiser states, one-time allocations), then resets the kernel's peak-RSS mark
(``/proc/self/clear_refs`` ← 5) and runs one more update: the update's peak working
memory is VmHWM − VmRSS before it. glibc is told to give every block of 64 KiB or more
straight back to the kernel (``MALLOC_MMAP_THRESHOLD_``, ``MALLOC_TRIM_THRESHOLD_``, set
by re-executing this script), so the RSS follows live tensor memory as a GPU's
``max_memory_allocated`` does, instead of glibc's cached heap. The phase is ``scratch``
(world model with reward head, imagination from all B × T posterior states).

What scales with the batch: the world model's graph ∝ B·T steps, imagination ∝ start
states (B·T, or ``imag_starts``) — or, with ``imag_chunk`` C, ∝ C plus a small no-graph
part ∝ B·T. bench/README.md ("Memory at the paper preset") fits those slopes and
extrapolates to the paper's 50 × 64.
"""
from __future__ import annotations

import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_ENV = {"MALLOC_MMAP_THRESHOLD_": "65536", "MALLOC_TRIM_THRESHOLD_": "0"}


def _rss(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field):
                return int(line.split()[1]) * 1024
    raise RuntimeError(field)


def _value(v: str):
    for cast in (int, float):
        try:
            return cast(v)
        except ValueError:
            pass
    return {"none": None, "true": True, "false": False}.get(v.lower(), v)


def main(argv: list[str]) -> None:
    if any(os.environ.get(k) != v for k, v in _ENV.items()):
        os.execve(sys.executable, [sys.executable, *sys.argv], {**os.environ, **_ENV})
    sys.path.insert(0, ROOT)
    import gymnasium as gym
    import numpy as np
    import torch
    from ood_suite.evaluator import registry
    from ood_suite.evaluator.agent import SCRATCH
    torch.set_num_threads(1)
    name, b, t = argv[0], int(argv[1]), int(argv[2])
    extra = {k: _value(v) for k, v in (a.split("=", 1) for a in argv[3:])}
    obs = gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)
    act = gym.spaces.Box(-1, 1, (6,), np.float32)
    agent = registry.load(name)(obs, act, {"preset": "paper", "batch_size": b, "seq_len": t,
                                           "device": "cpu", **extra}, seed=0)
    agent.begin_phase(SCRATCH)
    rng = np.random.default_rng(0)
    batch = {"obs": rng.integers(0, 256, (b, t, 64, 64, 3), dtype=np.uint8),
             "action": rng.uniform(-1, 1, (b, t, 6)).astype(np.float32),
             "reward": rng.normal(size=(b, t)).astype(np.float32),
             "is_first": np.zeros((b, t), bool), "is_terminal": np.zeros((b, t), bool)}
    batch["is_first"][:, 0] = True
    agent.train(batch)
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
    base = _rss("VmRSS:")
    t0 = time.perf_counter()
    agent.train(batch)
    wall = time.perf_counter() - t0
    peak = _rss("VmHWM:") - base
    print(f"{name} B={b} T={t} {extra}: update peak {peak / 2**20:.0f} MiB, "
          f"{wall:.1f} s (RSS before {base / 2**20:.0f} MiB)")


if __name__ == "__main__":
    main(sys.argv[1:])
