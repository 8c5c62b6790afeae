"""DreamerV3 learns from pixels on this CPU: a learning curve against the random agent.

Runs two real `ood-eval` jobs on one DMC env of the suite (default
``OOD/WalkerWalk-Train-v0``) at the ``cpu`` budget:

- ``oracle`` (DreamerV3, small preset) under the oracle protocol: trained from scratch
  with the env's reward for the budget's ``scratch_steps`` env steps, then evaluated on
  the env's canonical evaluation seeds (``ood_suite.eval_seeds``);
- ``random`` evaluated on the same seeds (its learning stage is skipped:
  ``scratch_steps=0``; a random agent learns nothing).

The curve is the return of every training episode (explore mode) against env steps,
read from the oracle job's ``metrics.jsonl``, with a running mean; the final evaluation
returns of both agents (deterministic policy, same episodes) are drawn at the end. The
jobs are the evaluator's, so an interrupted run resumes from its last checkpoint when the
same command is given again.

    python bench/dreamer_learning_curve.py                       # the cpu budget (hours)
    python bench/dreamer_learning_curve.py --set scratch_steps=3000 eval_episodes=2 \\
        --tag shakedown                                          # minutes: pipeline check
    python bench/dreamer_learning_curve.py --plot-only           # redraw from stored runs
    python bench/dreamer_learning_curve.py --progress            # a run still going: its
                                                                 # training episodes so far

Writes bench/results/dreamer_learning_curve[_TAG].png and .json.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))


def job_of(agent: str, env: str, budget: str, overrides: list[str], seed: int):
    from ood_suite.evaluator.protocols import JobRequest, parse_overrides, resolve
    return resolve(JobRequest(agent, env, "oracle", budget, seed, parse_overrides(overrides)))


def run(agent: str, env: str, budget: str, overrides: list[str], seed: int, results: str,
        runs_dir: str) -> None:
    from ood_suite.evaluator import cli
    argv = ["run", "--agent", agent, "--env", env, "--protocol", "oracle", "--budget", budget,
            "--seeds", str(seed), "--results", results, "--runs-dir", runs_dir,
            "--workers", "0", "--no-tensorboard"]
    if overrides:
        argv += ["--set", *overrides]
    rc = cli.main(argv)
    if rc != 0:
        raise SystemExit(f"ood-eval failed for {agent} (exit {rc})")


def stored_row(job, results: str) -> dict:
    from ood_suite.evaluator.store import ResultsStore
    db = ResultsStore(results)
    try:
        row = db.get(job.key)
    finally:
        db.close()
    if row is None or row.get("status") != "done":
        raise SystemExit(f"no finished result for {job.request.agent} in {results}")
    return row


def training_curve(job, runs_dir: str) -> list[tuple[int, float]]:
    """(env steps, episode return) of every training episode of the scratch phase."""
    path = os.path.join(runs_dir, "jobs", job.dirname, "metrics.jsonl")
    points, seen = [], 0
    with open(path) as f:
        for line in f:
            rec = json.loads(line)
            if rec.get("phase") != "scratch":
                continue
            # one record per log interval: the last episode's return and the count so far
            if rec.get("episode_return") is not None and rec["episodes"] > seen:
                points.append((int(rec["env_steps"]), float(rec["episode_return"])))
                seen = rec["episodes"]
    return points


def budget_label(budget: str, overrides: list[str]) -> str:
    """``cpu`` or ``cpu with scratch_steps=40000``: the title names what changed results."""
    from ood_suite.evaluator.budgets import RUNTIME_FIELDS
    shown = [s for s in overrides if s.split("=")[0] not in (*RUNTIME_FIELDS, "threads")]
    return budget + (f" with {' '.join(shown)}" if shown else "")


def plot(points, ours: dict, rand: dict, env: str, budget: str, out_png: str,
         meta: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=120)
    if points:
        x, y = np.array(points, dtype=float).T
        ax.plot(x, y, ".", color="tab:blue", alpha=0.35,
                label="DreamerV3 training episodes (the last one of each log record)")
        k = min(len(y), max(3, len(y) // 10))
        smooth = np.convolve(y, np.ones(k) / k, mode="valid")
        ax.plot(x[k - 1:], smooth, color="tab:blue", lw=2, label=f"running mean ({k} episodes)")
    end = points[-1][0] if points else 1
    for row, colour, name in ((ours, "tab:blue", "DreamerV3"), (rand, "tab:red", "random")):
        if row is None:        # in progress: no final evaluation yet
            continue
        m = row["metrics"]
        ax.errorbar([end], [m["return_mean"]], yerr=[m["return_std"]], fmt="D",
                    color=colour, capsize=4,
                    label=f"{name}: eval {m['return_mean']:.1f} ± {m['return_std']:.1f} "
                          f"({m['episodes']} eval episodes, 1 training seed)")
    ax.axhline(rand["metrics"]["return_mean"], color="tab:red", ls="--", lw=1)
    ax.set_xlabel("env steps (agent steps, action repeat 2)")
    ax.set_ylabel("episode return")
    ax.set_title(f"DreamerV3 (small preset) on {env}\nbudget {budget}", fontsize=10)
    ax.legend(fontsize=8, loc="upper left")
    ax.text(0.99, 0.01, meta, transform=ax.transAxes, ha="right", va="bottom", fontsize=6,
            color="gray")
    fig.tight_layout()
    fig.savefig(out_png)
    plt.close(fig)


def progress(ours_job, rand_job, a, results: str, tag: str) -> int:
    """The curve of a run not finished: training episodes so far against random's
    evaluation (``..._progress.png/.json``; the final evaluation is not drawn)."""
    rand = stored_row(rand_job, results)
    points = training_curve(ours_job, a.runs_dir)
    if not points:
        raise SystemExit("no training episode logged yet")
    budget = ours_job.config["scratch_steps"]
    recs = [json.loads(line) for line in open(os.path.join(
        a.runs_dir, "jobs", ours_job.dirname, "metrics.jsonl"))]
    last = [r for r in recs if r.get("phase") == "scratch"][-1]
    out = os.path.join(HERE, "results", f"dreamer_learning_curve{tag}_progress")
    meta = (f"IN PROGRESS: {last['env_steps']} of {budget} env steps, {last['updates']} "
            f"updates; no final evaluation yet; overrides: {' '.join(a.set) or 'none'}")
    plot(points, None, rand, a.env, budget_label(a.budget, a.set), out + ".png", meta)
    returns = [r for _, r in points]
    summary = {"env": a.env, "budget": a.budget, "overrides": a.set, "in_progress": True,
               "env_steps": last["env_steps"], "budget_env_steps": budget,
               "updates": last["updates"], "random_eval": {k: rand["metrics"][k] for k in (
                   "return_mean", "return_std", "returns")},
               "last10_training_return_mean": float(np.mean(returns[-10:])),
               "training_curve": points}
    with open(out + ".json", "w") as f:
        json.dump(summary, f, indent=1)
    print(json.dumps({k: v for k, v in summary.items() if k != "training_curve"}, indent=1))
    print(f"wrote {out}.png and {out}.json")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="OOD/WalkerWalk-Train-v0")
    p.add_argument("--budget", default="cpu")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE",
                   help="budget / agent overrides for the DreamerV3 job")
    p.add_argument("--tag", default="", help="suffix of the output files")
    p.add_argument("--runs-dir", default=os.path.join(os.path.dirname(HERE), "runs",
                                                      "dreamer_curve"),
                   help="results store, checkpoints and replay (git-ignored runs/)")
    p.add_argument("--plot-only", action="store_true")
    p.add_argument("--progress", action="store_true",
                   help="plot the training episodes logged so far (the job may be running "
                        "or interrupted); runs nothing")
    a = p.parse_args(argv)
    os.makedirs(a.runs_dir, exist_ok=True)
    results = os.path.join(a.runs_dir, "results.sqlite")
    ours_job = job_of("oracle", a.env, a.budget, a.set, a.seed)
    # the random agent: same env, budget and evaluation episodes, no training stage
    keep = [s for s in a.set if s.split("=")[0] in ("eval_episodes", "episode_steps")]
    rand_set = keep + ["scratch_steps=0"]
    rand_job = job_of("random", a.env, a.budget, rand_set, a.seed)
    t0 = time.time()
    tag = f"_{a.tag}" if a.tag else ""
    if a.progress:
        return progress(ours_job, rand_job, a, results, tag)
    if not a.plot_only:
        run("random", a.env, a.budget, rand_set, a.seed, results, a.runs_dir)
        run("oracle", a.env, a.budget, a.set, a.seed, results, a.runs_dir)
    ours, rand = stored_row(ours_job, results), stored_row(rand_job, results)
    assert ours["metrics"]["eval_seeds"] == rand["metrics"]["eval_seeds"]
    points = training_curve(ours_job, a.runs_dir)
    scratch = next(ph for ph in ours["phases"] if ph["phase"] == "scratch")
    summary = {
        "env": a.env, "budget": a.budget, "overrides": a.set, "seed": a.seed,
        "dreamerv3_eval": {k: ours["metrics"][k] for k in ("return_mean", "return_std",
                                                           "returns")},
        "random_eval": {k: rand["metrics"][k] for k in ("return_mean", "return_std",
                                                        "returns")},
        "eval_seeds": ours["metrics"]["eval_seeds"],
        "scratch": {k: scratch[k] for k in ("env_steps", "updates", "episodes", "wall_s",
                                            "env_steps_per_s", "updates_per_s",
                                            "return_last10")},
        # relative: no machine path in a committed result
        "training_curve": points, "job_dir": os.path.relpath(
            os.path.join(a.runs_dir, "jobs", ours_job.dirname), os.path.dirname(HERE)),
    }
    if not a.plot_only:        # a redraw measures nothing
        summary["bench_wall_s"] = round(time.time() - t0, 1)
    gap = summary["dreamerv3_eval"]["return_mean"] - summary["random_eval"]["return_mean"]
    summary["dreamerv3_minus_random"] = gap
    out = os.path.join(HERE, "results", f"dreamer_learning_curve{tag}")
    meta = (f"{scratch['env_steps']} env steps, {scratch['updates']} updates, "
            f"{scratch['wall_s'] / 3600:.2f} h; overrides: {' '.join(a.set) or 'none'}")
    plot(points, ours, rand, a.env, budget_label(a.budget, a.set), out + ".png", meta)
    with open(out + ".json", "w") as f:
        json.dump(summary, f, indent=1)
    print(json.dumps({k: v for k, v in summary.items() if k != "training_curve"}, indent=1))
    print(f"wrote {out}.png and {out}.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
