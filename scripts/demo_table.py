"""The demo's summary: return per agent (rows) and env (columns) from a results store.

    python scripts/demo_table.py runs/demo/results.sqlite [--weights agents/weights/X.pt]

Each cell is the mean ± std over the job's evaluation episodes (one seed: the spread is
over episodes, not seeds); the last column of a shifted env is its return as a fraction
of Train's, the OOD gap. With --weights, the file's provenance is printed first.
"""
from __future__ import annotations

import argparse
import sys

from ood_suite.evaluator.store import ResultsStore, format_table

from leaderboard.common import short_env


def table(rows: list[dict]) -> str:
    done = [r for r in rows if r["status"] == "done" and r["protocol"] == "evaluate"]
    envs = list(dict.fromkeys(r["env"] for r in sorted(done, key=lambda r: r["env"])))
    train = [e for e in envs if e.endswith("-Train-v0")]
    envs = train + [e for e in envs if e not in train]     # Train first
    out = []
    for agent in dict.fromkeys(r["agent"] for r in done):
        # the newest row of each env (a store may hold older code versions too)
        cell = {r["env"]: r for r in done if r["agent"] == agent}
        line = {"agent": agent}
        base = cell[train[0]]["return_mean"] if train and train[0] in cell else None
        for env in envs:
            r = cell.get(env)
            if r is None:
                line[short_env(env)] = "-"
                continue
            text = f"{r['return_mean']:.1f} ± {r['return_std']:.1f} ({r['episodes']} ep)"
            if base and env not in train:
                text += f"  {r['return_mean'] / base:.0%} of Train"
            line[short_env(env)] = text
        out.append(line)
    return format_table(out, ["agent"] + [short_env(e) for e in envs])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("results")
    p.add_argument("--weights", default=None)
    a = p.parse_args(argv)
    if a.weights:
        from agents.dreamer.weights import load_policy
        prov = load_policy(a.weights)[1]["provenance"]
        print(f"pretrained = {a.weights}: {prov['agent']} (version {prov['agent_version']}), "
              f"{prov['env_steps']} env steps on {prov['env']}, budget {prov['budget']}, "
              f"seed {prov['seed']}, commit {str(prov['commit'])[:12]}")
    db = ResultsStore(a.results, create=False, readonly=True)
    try:
        print(table(db.rows()))
    finally:
        db.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
