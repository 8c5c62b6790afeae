"""Opt A alone, from a stored pretraining, with settings changed for Opt A only (issue 17).

A DreamSAC `zeroshot-a` job on the `cpu` budget is ≈ 4 900 s of reward-free pretraining
and ≈ 2 300 s of Opt A (mode-A adaptation on Train's reward) before its evaluation. To ask
whether a setting of the behaviour learner (the actor's entropy weight, say) is why Opt A
does not learn, this reruns only Opt A and the evaluation, from the pretraining that the
real job left in its stage cache, with ``--set`` applied to the job's config:

1. resolve the job as the leaderboard runs it (``--agent``, ``--env``, ``--seed``, the
   `cpu` budget) and find its pretraining in ``<runs>/cache`` under the key the runner
   gives it (the job itself must have run there: its command is printed otherwise);
2. resolve the same job with the overrides, and put a copy of that pretraining under the
   overridden job's pretraining key in a scratch runs directory — so the stage is reused
   and only Opt A and the evaluation run, with the overridden config. The copy is a
   deliberate mislabel (its pretraining ran without the overrides), which is why it lives
   in a scratch directory that nothing else reads and its result goes to a bench JSON,
   never into a results store;
3. run that job (`ood-eval`'s own runner: the same env loop, replay, train ratio and
   evaluation seeds) and write the Train score beside the stored score of the unmodified
   job (``results/<budget>/<agent>.jsonl``) and the Opt A phase's training means.

    OMP_NUM_THREADS=1 MUJOCO_GL=egl python bench/dreamsac_adapt_ablation.py --seed 1 \\
        --runs runs --set actent=3e-4 --out bench/results/dreamsac_adapt_actent3e-4_s1.json

(The unmodified job is the agent's current version — at DreamSAC version 12 its
``actent`` is 0.01, so the version-11 question, "does 0.01 help?", is asked from 12's
side as ``--set actent=3e-4``. A pretraining stored by an earlier version has another
key and is not found.)

The overrides must leave the pretraining as it was for the comparison to mean something:
keys that only the behaviour learner reads in Opt A (``actent``, ``lr_actor_critic``,
...). A key the pretraining also reads changes what a full job would compute there too;
this bench says what it would do to Opt A alone.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)


def stored_result(budget: str, agent: str, env: str, protocol: str, seed: int,
                  code_version: str) -> dict | None:
    """The committed result of the unmodified job (same key fields, no overrides)."""
    path = os.path.join(REPO, "results", budget, f"{agent}.jsonl")
    if not os.path.exists(path):
        return None
    with open(path) as f:
        for line in f:
            row = json.loads(line)
            if (row["env"], row["protocol"], row["seed"], row["code_version"]) == \
                    (env, protocol, seed, code_version) and not row["config"]["overrides"]:
                return row
    return None


def phase_means(result: dict, phase: str) -> dict:
    for p in result["phases"]:
        if p["phase"] == phase:
            keep = ("env_steps", "updates", "wall_s", "return_mean", "return_last10")
            return {**{k: p.get(k) for k in keep}, "train_mean": p.get("train_mean", {})}
    return {}


def run_from_pretraining(base, variant, runs: str, scratch: str | None = None
                         ) -> tuple[dict, str]:
    """Run ``variant`` (a resolved Job) with ``base``'s stored first stage as its own.

    ``base``'s first stage must be in ``<runs>/cache`` (FileNotFoundError otherwise); it is
    copied under ``variant``'s key into ``scratch`` (a temporary directory, removed at the
    end, when None), never into ``runs``. Returns the variant's result and the key of the
    stage it started from."""
    from ood_suite.evaluator.runner import JobRunner, RunOptions, run_job
    key = JobRunner(base, RunOptions(runs_dir=runs))._cache_key(0)
    src = os.path.join(runs, "cache", key)
    if not os.path.isdir(src):
        raise FileNotFoundError(f"no stored {base.stages[0].phase} of the unmodified job "
                                f"in {os.path.join(runs, 'cache')} (key {key})")
    own = scratch or tempfile.mkdtemp(prefix="adapt-ablation-")
    try:
        opts = RunOptions(runs_dir=own, tensorboard=False)
        dst = os.path.join(own, "cache", JobRunner(variant, opts)._cache_key(0))
        if not os.path.isdir(dst):
            shutil.copytree(src, dst)
        return run_job(variant, opts), key
    finally:
        if scratch is None:
            shutil.rmtree(own, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--agent", default="dreamsac")
    ap.add_argument("--env", default="OOD/WalkerWalk-Train-v0")
    ap.add_argument("--protocol", default="zeroshot-a")
    ap.add_argument("--budget", default="cpu")
    ap.add_argument("--seed", type=int, required=True)
    ap.add_argument("--runs", default="runs",
                    help="runs directory whose cache holds the unmodified job's pretraining")
    ap.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE", required=True)
    ap.add_argument("--scratch", default=None,
                    help="scratch runs directory (default: a fresh temporary one, removed)")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()

    from ood_suite.evaluator.protocols import JobRequest, parse_overrides, resolve

    overrides = parse_overrides(args.set)
    base = resolve(JobRequest(args.agent, args.env, args.protocol, args.budget, args.seed))
    if base.stages[0].phase != "pretrain":
        sys.exit(f"protocol {args.protocol} has no pretraining stage to start from")
    variant = resolve(JobRequest(args.agent, args.env, args.protocol, args.budget, args.seed,
                                 overrides))
    try:
        result, src = run_from_pretraining(base, variant, args.runs, args.scratch)
    except FileNotFoundError as e:
        sys.exit(f"{e}; run it first:\n"
                 f"  ood-eval run --agent {args.agent} --protocol {args.protocol} "
                 f"--env {args.env} --budget {args.budget} --seeds {args.seed} "
                 f"--runs {args.runs}")
    wall = sum(p.get("wall_s", 0.0) for p in result["phases"] if not p.get("cached"))
    adapt = variant.stages[1].phase
    stored = stored_result(args.budget, args.agent, args.env, base.protocol, args.seed,
                           base.code_version)
    m = result["metrics"]
    out = {
        "command": "python bench/dreamsac_adapt_ablation.py " + " ".join(sys.argv[1:]),
        "job": {"agent": args.agent, "env": args.env, "protocol": base.protocol,
                "budget": args.budget, "seed": args.seed, "code_version": base.code_version},
        "overrides": dict(overrides), "pretraining_from": src,
        "wall_s": wall,
        "variant": {"return_mean": m.get("return_mean"), "return_std": m.get("return_std"),
                    "returns": m.get("returns"), "adapt": phase_means(result, adapt)},
        "unmodified": None if stored is None else {
            "return_mean": stored["return_mean"], "return_std": stored["return_std"],
            "returns": stored["metrics"].get("returns"),
            "adapt": phase_means(stored, adapt)},
        "versions": result.get("versions"),
    }
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1, default=float)
    if stored is None:
        base_score = "—"
        print(f"note: no stored result of the unmodified job at {base.code_version} in "
              f"results/{args.budget}/{args.agent}.jsonl: the JSON's \"unmodified\" is null "
              f"(export the job's result to compare)", file=sys.stderr)
    else:
        base_score = f"{stored['return_mean']:.1f}"
    ent = out["variant"]["adapt"].get("train_mean", {}).get("actor_entropy")
    print(f"{args.agent} {args.env} seed {args.seed} {dict(overrides)}: "
          f"Train {m.get('return_mean'):.1f} ± {m.get('return_std'):.1f} "
          f"(unmodified {base_score}); Opt A actor entropy {ent}; {wall:.0f} s → {args.out}")


if __name__ == "__main__":
    main()
