"""CPU seconds of one DreamSAC pretraining update (small preset, w = 1) for the code tree
given, to compare two versions side by side in alternating fresh processes.

    git archive <old-commit> agents ood_suite | tar -x -C /tmp/old
    for r in 1 2; do for d in /tmp/old .; do MUJOCO_GL=egl python bench/dreamsac_update_cost.py $d; done; done

Prints the tree, DreamSAC's version and the median of 3 timed updates (after one warm-up)
on a fixed synthetic batch, one torch thread.
"""
import os
import sys
import time

root = os.path.abspath(sys.argv[1] if len(sys.argv) > 1 else ".")
sys.path.insert(0, root)
os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)
from agents.dreamsac.agent import DreamSAC  # noqa: E402
from ood_suite.evaluator.agent import PRETRAIN  # noqa: E402

assert os.path.abspath(sys.modules["agents"].__file__).startswith(root), "wrong tree imported"
obs = gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)
act = gym.spaces.Box(-1.0, 1.0, (6,), np.float32)          # walker-sized action
agent = DreamSAC(obs, act, {"preset": "small"}, seed=0)
agent.begin_phase(PRETRAIN)
agent.env_steps = 10 ** 9                                   # w = 1: |ΔH| only, on any version
rng = np.random.default_rng(0)
b, t = agent.cfg["batch_size"], agent.cfg["seq_len"]
batch = {"obs": rng.integers(0, 256, (b, t, 64, 64, 3), dtype=np.uint8),
         "action": rng.uniform(-1, 1, (b, t, 6)).astype(np.float32),
         "is_first": np.zeros((b, t), bool), "is_terminal": np.zeros((b, t), bool)}
batch["is_first"][:, 0] = True
agent.train(batch)
times = []
for _ in range(3):
    t0 = time.process_time()
    agent.train(batch)
    times.append(time.process_time() - t0)
print(root, "version", DreamSAC.version, "median s/update", round(sorted(times)[1], 2),
      [round(x, 2) for x in times])
