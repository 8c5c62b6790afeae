"""State-mode cost per agent step in instructions: the suite against raw dm_control.

A state step is ~0.2 ms, so on a shared machine its wall or CPU time measures the load as
much as the wrapper (bench/suite_speed.py: ±5 % between runs under load, the goal's
margin). Instructions executed do not depend on the load. Each figure is the difference of
two `valgrind --tool=callgrind` runs of a child process that builds both envs and then
steps one of them 0 or ``--steps`` times, divided by ``--steps``: the imports and the set-up
cancel. Raw is `action_repeat` control steps of the same dm_control env and the flat float64
vector of the last observation (`np.concatenate`, what a user of dm_control writes), as in
bench/suite_speed.py; the suite is `gym.make("OOD/<Task>-Train-v0", obs_mode="state")`,
wrappers included. Instructions measure the work, not the time: the wrapper's few dozen
numpy and Python calls between two MuJoCo steps run at a lower rate of instructions per
second than MuJoCo itself, so the CPU-time ratio of bench/suite_speed.py is lower (bench/
README.md, "State mode in instructions").

    MUJOCO_GL=egl python bench/suite_instructions.py [--tasks ReacherHard CheetahRun]
        [--steps 1000] [--json bench/results/suite_instructions.json]

Each valgrind run takes 1-2 minutes (the imports run ~50x slower under valgrind).
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys

TASKS = ("ReacherHard", "WalkerWalk", "CheetahRun")


def child(side: str, task: str, steps: int) -> None:
    """What valgrind runs: both envs built (the same set-up whatever ``side``), then
    ``steps`` agent steps of one of them with the same actions."""
    import gymnasium as gym
    import numpy as np
    from dm_control import suite

    import ood_suite  # noqa: F401
    from ood_suite import catalog
    info = catalog.TASKS[task]
    raw = suite.load(info.domain, info.dm_task, task_kwargs={"random": 0})
    raw.reset()
    env = gym.make(f"OOD/{task}-Train-v0", obs_mode="state")
    env.reset(seed=0)
    repeat = env.unwrapped.action_repeat
    acts = np.random.default_rng(0).uniform(
        -1, 1, (max(steps, 1), *env.action_space.shape)).astype(np.float32)[:steps]
    if side == "raw":
        for a in acts:
            for _ in range(repeat):
                ts = raw.step(a)
            np.concatenate([np.asarray(v, np.float64).ravel() for v in ts.observation.values()])
            if ts.last():
                raw.reset()
    else:
        for a in acts:
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                env.reset()


def instructions(side: str, task: str, steps: int) -> int:
    cmd = ["valgrind", "--tool=callgrind", "--callgrind-out-file=/dev/null",
           sys.executable, __file__, "--child", side, task, str(steps)]
    p = subprocess.run(cmd, capture_output=True, text=True,
                       env={**os.environ, "OMP_NUM_THREADS": "1"})
    m = re.search(r"Collected\s*:\s*(\d+)", p.stderr)
    if p.returncode != 0 or m is None:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{p.stderr[-2000:]}")
    return int(m.group(1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", nargs="+", default=list(TASKS))
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--json", default=None)
    ap.add_argument("--child", nargs=3, metavar=("SIDE", "TASK", "STEPS"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        side, task, steps = a.child
        return child(side, task, int(steps))
    if shutil.which("valgrind") is None:
        sys.exit("bench/suite_instructions.py needs valgrind (apt install valgrind)")
    rows = []
    for task in a.tasks:
        base = instructions("suite", task, 0)
        per = {s: (instructions(s, task, a.steps) - base) / a.steps for s in ("raw", "suite")}
        row = {"task": task, "steps": a.steps, "raw_instructions_per_step": round(per["raw"]),
               "suite_instructions_per_step": round(per["suite"]),
               "ratio": per["raw"] / per["suite"]}
        rows.append(row)
        print(f"{task:12s} raw {per['raw']:9.0f}  suite {per['suite']:9.0f} instructions/step"
              f"  raw / suite {row['ratio']:.3f} (goal >= 0.95)", flush=True)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
