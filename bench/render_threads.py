"""Pixel env steps with software Mesa rasterising on the calling thread (LP_NUM_THREADS=0,
the suite's default since it makes forked workers safe) against llvmpipe's own default
(one raster thread per CPU).

Each measurement is a fresh process (Mesa reads the variable once), alternating A B A B;
per agent step it reports wall time and CPU time of the whole process (the raster threads
included), median over the rounds.

    MUJOCO_GL=egl python bench/render_threads.py [--rounds 4] [--steps 300]
        [--task WalkerWalk] [--json bench/results/render_threads.json]
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

CHILD = """
import sys, time, numpy as np, gymnasium as gym, ood_suite
env = gym.make(f"OOD/{sys.argv[1]}-Train-v0")
env.reset(seed=0)
acts = np.random.default_rng(0).uniform(-1, 1, (int(sys.argv[2]),) + env.action_space.shape)
for a in acts[:20]:
    env.step(a.astype(np.float32))          # untimed: GL context and scene set-up
t, c = time.perf_counter(), time.process_time()
for a in acts:
    env.step(a.astype(np.float32))
print((time.perf_counter() - t) / len(acts), (time.process_time() - c) / len(acts))
"""


def measure(lp_threads: str, task: str, steps: int) -> tuple[float, float]:
    env = {**os.environ, "LP_NUM_THREADS": lp_threads}
    out = subprocess.run([sys.executable, "-c", CHILD, task, str(steps)], env=env,
                         capture_output=True, text=True, check=True)
    wall, cpu = map(float, out.stdout.split()[-2:])
    return wall, cpu


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--task", default="WalkerWalk")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    settings = {"calling thread (LP_NUM_THREADS=0)": "0",
                f"llvmpipe default ({os.cpu_count()} threads)": str(os.cpu_count())}
    runs: dict[str, list[tuple[float, float]]] = {name: [] for name in settings}
    for r in range(args.rounds):
        for name, value in settings.items():
            runs[name].append(measure(value, args.task, args.steps))
            print(f"round {r + 1}/{args.rounds} {name}: wall {runs[name][-1][0] * 1e3:.2f} "
                  f"ms, cpu {runs[name][-1][1] * 1e3:.2f} ms per step", flush=True)
    summary = {name: {"wall_ms": 1e3 * statistics.median(w for w, _ in rs),
                      "cpu_ms": 1e3 * statistics.median(c for _, c in rs)}
               for name, rs in runs.items()}
    sa, sb = summary.values()
    summary["ratio_wall"] = sa["wall_ms"] / sb["wall_ms"]
    summary["ratio_cpu"] = sa["cpu_ms"] / sb["cpu_ms"]
    for name, s in summary.items():
        print(name, s if isinstance(s, dict) else f"{s:.3f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"task": args.task, "steps": args.steps, "rounds": args.rounds,
                       "load": os.getloadavg(), **summary}, f, indent=1)


if __name__ == "__main__":
    main()
