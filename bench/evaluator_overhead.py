"""The evaluator's own cost: a random-agent job against a bare env loop, side by side.

Both sides make the same envs the same number of times (a job's stages: pretrain and
adapt on the Train env, evaluation on the target), step them for the same number of env
steps with uniform random actions, and reset them with seeds. The evaluator side is a
real job (``run_job``, in-process): vector env, replay writes, batches sampled at the
train ratio and handed to the agent, checkpoints, metrics JSONL and TensorBoard. The
bare side is ``gym.make`` + ``reset`` + ``step``. Repetitions alternate the two sides.

    python bench/evaluator_overhead.py                       # pixels, smoke budget
    python bench/evaluator_overhead.py --obs-mode state      # the overhead with no rendering
    python bench/evaluator_overhead.py --cli                 # also: one `ood-eval` smoke job

Goal (issue 3): the evaluator within 10 % of the bare loop with the random agent.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import ood_suite  # noqa: E402,F401
from ood_suite.evaluator.protocols import JobRequest, resolve  # noqa: E402
from ood_suite.evaluator.runner import RunOptions, env_kwargs_for, run_job  # noqa: E402


def bare_loop(job) -> tuple[float, float, int]:
    """Wall seconds, CPU seconds and env steps of the same stages without the evaluator."""
    cfg = job.config
    rng = np.random.default_rng(0)
    t0, c0 = time.perf_counter(), time.process_time()
    steps = 0
    for stage in job.stages:
        kwargs = env_kwargs_for(stage.env_id, cfg)
        if cfg.get("episode_steps"):
            kwargs["max_episode_steps"] = cfg["episode_steps"]
        env = gym.make(stage.env_id, **kwargs)
        shape = env.action_space.shape
        episode = 0
        env.reset(seed=episode)
        done_eps = 0
        stage_steps = 0
        while True:
            _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, shape).astype(np.float32))
            stage_steps += 1
            if term or trunc:
                done_eps += 1
                if stage.phase == "evaluate" and done_eps >= stage.steps:
                    break
                episode += 1
                env.reset(seed=episode)
            if stage.phase != "evaluate" and stage_steps >= stage.steps:
                break
        steps += stage_steps
        env.close()
    return time.perf_counter() - t0, time.process_time() - c0, steps


def evaluator(job, tensorboard: bool) -> tuple[float, float, int, int]:
    d = tempfile.mkdtemp(prefix="ood-bench-")
    try:
        t0, c0 = time.perf_counter(), time.process_time()
        res = run_job(job, RunOptions(runs_dir=d, tensorboard=tensorboard, stage_cache=False,
                                      resume=False, log=lambda m: None))
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
    finally:
        shutil.rmtree(d, ignore_errors=True)
    steps = sum(p["env_steps"] for p in res["phases"])
    updates = sum(p["updates"] for p in res["phases"])
    return dt, dc, steps, updates


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="OOD/ReacherHard-UnseenView-v0")
    ap.add_argument("--budget", default="smoke")
    ap.add_argument("--obs-mode", default="pixels")
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--no-tensorboard", action="store_true")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    ap.add_argument("--cli", action="store_true", help="also time one `ood-eval` job")
    a = ap.parse_args()
    from ood_suite.evaluator.protocols import parse_overrides
    over = (("obs_mode", a.obs_mode),) + parse_overrides(a.set)
    job = resolve(JobRequest("random", a.env, "zeroshot-a", a.budget, 0, over))
    print(f"job: {a.env} {a.budget} obs_mode={a.obs_mode}: "
          + ", ".join(f"{s.phase} {s.steps} on {s.env_id}" for s in job.stages))
    print(f"train: batch {job.config['batch_size']} x {job.config['seq_len']}, ratio "
          f"{job.config['train_ratio']:g}, checkpoint every {job.config['checkpoint_every']}, "
          f"TensorBoard {'off' if a.no_tensorboard else 'on'}")
    evaluator(job, not a.no_tensorboard)  # warm-up: imports, first EGL context
    bare_t, ev_t, bare_c, ev_c = [], [], [], []
    for _ in range(a.reps):   # alternate the two sides
        t, c, bare_steps = bare_loop(job)
        bare_t.append(t)
        bare_c.append(c)
        t, c, ev_steps, updates = evaluator(job, not a.no_tensorboard)
        ev_t.append(t)
        ev_c.append(c)
    fmt = lambda xs: ", ".join(f"{x:.2f}" for x in xs)  # noqa: E731
    med = statistics.median
    b, e, bc, ec = med(bare_t), med(ev_t), med(bare_c), med(ev_c)
    print(f"bare loop : wall {b:7.2f} s ({bare_steps / b:7.1f} env steps/s)  CPU {bc:7.2f} s"
          f"   (wall runs: {fmt(bare_t)}; CPU runs: {fmt(bare_c)})")
    print(f"evaluator : wall {e:7.2f} s ({ev_steps / e:7.1f} env steps/s)  CPU {ec:7.2f} s"
          f"   (wall runs: {fmt(ev_t)}; CPU runs: {fmt(ev_c)}); {updates} updates")
    print(f"overhead  : wall {100 * (e / b - 1):+.1f} %, CPU {100 * (ec / bc - 1):+.1f} %  "
          f"(medians of {a.reps}; the same {bare_steps} vs {ev_steps} env steps; CPU time is "
          f"the process's, rendering threads included, and barely moves with other load)")
    if a.cli:
        d = tempfile.mkdtemp(prefix="ood-bench-cli-")
        cmd = [os.path.join(os.path.dirname(sys.executable), "ood-eval"), "--agent", "random",
               "--env", a.env, "--budget", a.budget, "--results", os.path.join(d, "r.sqlite"),
               "--no-progress"]
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True)
        dt = time.perf_counter() - t0
        shutil.rmtree(d, ignore_errors=True)
        print(f"ood-eval  : {dt:7.2f} s for one {a.budget} job, pixels, end to end "
              f"(process start, imports, worker spawn, store)")
    print(json.dumps({"bare_s": b, "evaluator_s": e, "bare_cpu_s": bc, "evaluator_cpu_s": ec,
                      "overhead_wall_pct": 100 * (e / b - 1),
                      "overhead_cpu_pct": 100 * (ec / bc - 1)}))


if __name__ == "__main__":
    main()
