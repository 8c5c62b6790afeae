"""Env steps per second of a `cpu`-budget job inside `ood-eval`: learner and envs together.

One real job per agent (`ood-eval run --workers 0`, the `cpu` budget's batch, train ratio,
preset and 2 envs), shortened to a pretraining of ``--steps`` env steps after a prefill of
``--prefill`` (no adaptation, one evaluation episode), so a measurement takes minutes, not
hours. The figure is the steady state: env steps over wall time between the job's metric
records after the prefill (acting, env stepping with 64x64 rendering, replay sampling
and the updates due at the train ratio), which is what bounds a full job's length.

Run it on two checkouts (``--code DIR``, e.g. a git worktree of an earlier commit) to
compare code versions; agents and checkouts alternate, so load drifts hit all alike:

    python bench/cpu_budget_throughput.py --agents dreamerv3-rnd dreamsac --code . /tmp/wt-before

Prints a table and writes bench/results/cpu_budget_throughput.json.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def git_rev(code: Path) -> str:
    out = subprocess.run(["git", "-C", str(code), "rev-parse", "--short", "HEAD"],
                         capture_output=True, text=True)
    return out.stdout.strip() or "?"


def one_job(code: Path, agent: str, env_id: str, steps: int, prefill: int,
            log_every: int, threads: int) -> dict:
    """Run one shortened job in ``code`` and read its steady-state throughput."""
    with tempfile.TemporaryDirectory(prefix="ood-throughput-") as tmp:
        cmd = [sys.executable, "-m", "ood_suite.evaluator.cli", "run", "--agent", agent,
               "--env", env_id, "--budget", "cpu", "--seeds", "0", "--workers", "0",
               "--results", f"{tmp}/results.sqlite", "--no-archive", "--no-tensorboard",
               "--no-progress", "--no-stage-cache", "--protocol", "zeroshot-a",
               "--set", f"pretrain_steps={prefill + steps}", f"prefill={prefill}",
               "adapt_steps=0", "eval_episodes=1", f"log_every={log_every}",
               f"checkpoint_every={10 * (prefill + steps)}"]
        env = dict(os.environ, PYTHONPATH=str(code), OMP_NUM_THREADS=str(threads),
                   MKL_NUM_THREADS=str(threads), MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
        t0 = time.monotonic()
        out = subprocess.run(cmd, cwd=code, env=env, capture_output=True, text=True)
        wall = time.monotonic() - t0
        if out.returncode != 0:
            raise RuntimeError(f"{agent} in {code} failed:\n{out.stderr[-3000:]}")
        logs = list(Path(tmp).rglob("metrics.jsonl"))
        recs = [json.loads(line) for f in logs for line in f.read_text().splitlines()]
        recs = [r for r in recs if r.get("phase") == "pretrain" and "env_steps_per_s" in r]
        steady = [r for r in recs if r["env_steps"] > prefill + log_every]
        if not steady:
            raise RuntimeError(f"no metric records after the prefill in {logs}")
        # each record's rate covers log_every env steps: the harmonic mean is the
        # steps over the total time of those intervals
        rate = len(steady) / sum(1.0 / r["env_steps_per_s"] for r in steady)
        upd = statistics.mean(r["updates_per_s"] for r in steady)
        return {"env_steps_per_s": rate, "updates_per_s": upd, "intervals": len(steady),
                "job_wall_s": wall}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--agents", nargs="+", default=["dreamerv3-rnd", "dreamsac"])
    ap.add_argument("--code", nargs="+", default=["."],
                    help="checkouts to measure (the first is the reference of the ratios)")
    ap.add_argument("--env", default="OOD/WalkerWalk-Train-v0")
    ap.add_argument("--steps", type=int, default=1000, help="env steps timed after the prefill")
    ap.add_argument("--prefill", type=int, default=500)
    ap.add_argument("--log-every", type=int, default=250)
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=str(HERE / "results" / "cpu_budget_throughput.json"))
    args = ap.parse_args(argv)
    codes = [Path(c).resolve() for c in args.code]
    revs = {str(c): git_rev(c) for c in codes}
    runs: dict[str, list[dict]] = {}
    for r in range(args.rounds):
        for agent in args.agents:
            for code in codes:
                key = f"{agent}@{revs[str(code)]}"
                res = one_job(code, agent, args.env, args.steps, args.prefill,
                              args.log_every, args.threads)
                runs.setdefault(key, []).append(res)
                print(f"round {r} {key}: {res['env_steps_per_s']:.2f} env steps/s, "
                      f"{res['updates_per_s']:.3f} updates/s (job {res['job_wall_s']:.0f} s)",
                      flush=True)
    print(f"\n| agent | code | env steps/s | updates/s | vs {revs[str(codes[0])]} |")
    print("|---|---|---|---|---|")
    summary = {}
    for agent in args.agents:
        ref = None
        for code in codes:
            key = f"{agent}@{revs[str(code)]}"
            rate = statistics.median(x["env_steps_per_s"] for x in runs[key])
            upd = statistics.median(x["updates_per_s"] for x in runs[key])
            ref = ref or rate
            summary[key] = {"env_steps_per_s": rate, "updates_per_s": upd}
            print(f"| {agent} | {revs[str(code)]} | {rate:.2f} | {upd:.3f} | {rate / ref:.2f}× |")
    # the checkouts by commit, not by this machine's paths
    saved = {k: v for k, v in vars(args).items() if k != "json"}
    saved["code"] = [revs[str(c)] for c in codes]
    Path(args.json).write_text(json.dumps({"args": saved, "runs": runs, "summary": summary},
                                          indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
