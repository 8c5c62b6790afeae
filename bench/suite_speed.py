"""Env speed: the suite's wrapper against raw dm_control, and AsyncVectorEnv 2 vs 1 worker.

Pixels: raw dm_control does the same work per agent step as the wrapper: `action_repeat`
control steps and one 64x64 render of the same camera. State (`obs_mode="state"`): raw is
`action_repeat` control steps and the flat float64 vector of the last step's observation
(`np.concatenate`, what a user of dm_control writes); raw and suite alternate in chunks of
100 steps in one process, CPU time pooled (`state_interleaved`), and the ratio is reported. Two raw baselines: `physics.render` (what
most code calls; it builds a camera per call) and a persistent `Camera` (what the wrapper
uses). The overhead is reported against the faster one. Runs are interleaved (A B C A B C
...) and the median is reported, because this machine is shared and noisy.

    MUJOCO_GL=egl python bench/suite_speed.py [--steps 300] [--reps 3] [--state-steps 3000]
        [--no-async] [--json bench/results/suite_speed.json]
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import gymnasium as gym
import numpy as np
from dm_control import suite
from dm_control.mujoco.engine import Camera

import ood_suite  # noqa: F401
from ood_suite import catalog

TASKS = ("ReacherHard", "WalkerWalk", "CheetahRun")
# CPU seconds of this process (the software renderer's threads included) are far less
# disturbed by other load on a shared machine than wall time; --clock wall switches.
clock = time.process_time
WARMUP = 20  # untimed first steps: GL context and scene set-up


def actions(n: int, dim: int) -> np.ndarray:
    return np.random.default_rng(0).uniform(-1, 1, (n, dim)).astype(np.float32)


def raw_loop(task: str, steps: int, persistent: bool) -> float:
    info = catalog.TASKS[task]
    env = suite.load(info.domain, info.dm_task, task_kwargs={"random": 0})
    env.reset()
    acts = actions(steps, env.action_spec().shape[0])
    cam = Camera(env.physics, 64, 64, info.camera) if persistent else None
    t0 = 0.0
    for i, a in enumerate(acts):
        if i == WARMUP:
            t0 = clock()
        for _ in range(2):
            ts = env.step(a)
        if ts.last():
            env.reset()
        if persistent:
            cam.update()
            np.array(cam.render(), copy=True)
        else:
            env.physics.render(64, 64, camera_id=info.camera)
    return (steps - WARMUP) / (clock() - t0)


def state_interleaved(task: str, steps: int, chunk: int = 100) -> dict:
    """Raw dm_control and the suite in state mode, alternating in chunks of ``chunk`` agent
    steps in one process (A B A B ...), CPU time pooled per side: a state step is ~0.2-0.6
    ms, so separate runs seconds apart measured the machine's load more than the wrapper."""
    info = catalog.TASKS[task]
    raw = suite.load(info.domain, info.dm_task, task_kwargs={"random": 0})
    raw.reset()
    env = gym.make(f"OOD/{task}-Train-v0", obs_mode="state")
    env.reset(seed=0)
    acts = actions(steps, env.action_space.shape[0])
    spent = {"raw": 0.0, "suite": 0.0}
    for start in range(0, steps, chunk):
        block = acts[start:start + chunk]
        t0 = clock()
        for a in block:
            for _ in range(2):
                ts = raw.step(a)
            np.concatenate([np.asarray(v, np.float64).ravel() for v in ts.observation.values()])
            if ts.last():
                raw.reset()
        t1 = clock()
        for a in block:
            _, _, term, trunc, _ = env.step(a)
            if term or trunc:
                env.reset()
        spent["raw"] += t1 - t0
        spent["suite"] += clock() - t1
    return {"raw": steps / spent["raw"], "suite": steps / spent["suite"],
            "ratio": spent["raw"] / spent["suite"], "steps": steps, "chunk": chunk}


def suite_loop(task: str, steps: int, obs_mode: str = "pixels") -> float:
    env = gym.make(f"OOD/{task}-Train-v0", obs_mode=obs_mode)
    env.reset(seed=0)
    acts = actions(steps, env.action_space.shape[0])
    t0 = 0.0
    for i, a in enumerate(acts):
        if i == WARMUP:
            t0 = clock()
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    return (steps - WARMUP) / (clock() - t0)


def vector_loop(num_envs: int, steps: int) -> float:
    """Total env steps/s of an AsyncVectorEnv (spawn workers) with `num_envs` workers.

    Always wall time: the work happens in the worker processes."""
    envs = gym.make_vec("OOD/WalkerWalk-Train-v0", num_envs=num_envs,
                        vectorization_mode="async", vector_kwargs={"context": "spawn"})
    envs.reset(seed=0)
    acts = actions(steps, envs.single_action_space.shape[0])
    for a in acts[:10]:  # warm up the workers' GL contexts
        envs.step(np.repeat(a[None], num_envs, 0))
    t0 = time.perf_counter()
    for a in acts:
        envs.step(np.repeat(a[None], num_envs, 0))
    rate = steps * num_envs / (time.perf_counter() - t0)
    envs.close()
    return rate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--json", default=None)
    ap.add_argument("--clock", choices=("cpu", "wall"), default="cpu")
    ap.add_argument("--state-steps", type=int, default=3000,
                    help="agent steps per state-mode run (cheap: no rendering)")
    ap.add_argument("--no-async", action="store_true", help="skip the AsyncVectorEnv runs")
    ap.add_argument("--no-pixels", action="store_true", help="skip the pixel runs")
    ap.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    args = ap.parse_args()
    global clock
    clock = time.process_time if args.clock == "cpu" else time.perf_counter
    results: dict = {"steps": args.steps, "reps": args.reps, "clock": args.clock, "tasks": {}}
    for task in ([] if args.no_pixels else args.tasks):
        runs = {"raw_render": [], "raw_camera": [], "suite": []}
        for _ in range(args.reps):
            runs["raw_render"].append(raw_loop(task, args.steps, persistent=False))
            runs["raw_camera"].append(raw_loop(task, args.steps, persistent=True))
            runs["suite"].append(suite_loop(task, args.steps))
        med = {k: statistics.median(v) for k, v in runs.items()}
        best_raw = max(med["raw_render"], med["raw_camera"])
        med["overhead_vs_best_raw_pct"] = 100.0 * (best_raw / med["suite"] - 1.0)
        med["suite_over_best_raw"] = med["suite"] / best_raw
        results["tasks"][task] = med
        print(f"{task:12s} raw(physics.render) {med['raw_render']:6.1f}  raw(Camera) "
              f"{med['raw_camera']:6.1f}  suite {med['suite']:6.1f} agent steps/s  "
              f"overhead {med['overhead_vs_best_raw_pct']:+.1f} %  suite/raw "
              f"{med['suite_over_best_raw']:.3f}", flush=True)
    results["state"] = {}
    for task in args.tasks:
        med = state_interleaved(task, args.state_steps * args.reps)
        results["state"][task] = med
        print(f"{task:12s} state: raw {med['raw']:7.1f}  suite {med['suite']:7.1f} agent "
              f"steps/s  suite/raw {med['ratio']:.3f}", flush=True)
    if args.no_async:
        if args.json:
            with open(args.json, "w") as f:
                json.dump(results, f, indent=1)
        return
    one = [vector_loop(1, args.steps) for _ in range(args.reps)]
    two = [vector_loop(2, args.steps) for _ in range(args.reps)]
    results["async"] = {"1_worker": statistics.median(one), "2_workers": statistics.median(two)}
    results["async"]["speedup"] = results["async"]["2_workers"] / results["async"]["1_worker"]
    print(f"AsyncVectorEnv WalkerWalk: 1 worker {results['async']['1_worker']:.1f}, "
          f"2 workers {results['async']['2_workers']:.1f} env steps/s "
          f"(x{results['async']['speedup']:.2f})")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
