"""``python -m leaderboard … --plan``: the missing jobs as ``ood-eval`` commands, with times.

A leaderboard section is filled by jobs of hours each, on whatever machines people have.
The plan is what to hand them: one command per group of missing jobs that share their
first stages (a pretraining, an adaptation — the stage cache then computes those once),
one seed per command, so commands run on different machines in any order; and for each an
estimate from the done jobs' own stored phase times (the median uncached wall time of the
agent's phase at this budget; "no estimate" where none is stored). Each command carries
``--export``, so its jobs go into the committed results as each is done, and the next plan
no longer lists them. Nothing is run or written.
"""
from __future__ import annotations

import json
import shlex
import statistics
from collections import defaultdict
from typing import Any, Iterable, Mapping, Sequence

from ood_suite.evaluator.archive import DEFAULT_DIR
from ood_suite.evaluator.protocols import parse_value

__all__ = ["phase_times", "plan_commands", "format_plan"]


def phase_times(rows: Iterable[Mapping[str, Any]]) -> dict[tuple[str, str, str], float]:
    """Median uncached wall time of each (agent, budget, phase) over done rows' phases."""
    walls: dict[tuple[str, str, str], list[float]] = defaultdict(list)
    for r in rows:
        if r.get("status") != "done":
            continue
        for ph in r.get("phases") or []:
            if not ph.get("cached") and ph.get("wall_s") is not None:
                walls[(r["agent"], r["budget"], ph["phase"])].append(float(ph["wall_s"]))
    return {k: statistics.median(v) for k, v in walls.items()}


def _set_arg(key: str, value: Any) -> str:
    text = value if isinstance(value, str) and parse_value(value) == value else \
        json.dumps(value, separators=(",", ":"))
    return f"{key}={text}"


def plan_commands(jobs: Sequence, times: Mapping[tuple[str, str, str], float]
                  ) -> list[dict[str, Any]]:
    """Group ``jobs`` (evaluator Jobs, all missing) into commands.

    Jobs of one agent, protocol, budget, seed and overrides whose first stage is the same
    share a command; each job adds the wall time of its stages that no earlier job of the
    command has (the stage cache serves those). Returns dicts: command, jobs, seconds
    (None where a stage has no stored time)."""
    groups: dict[tuple, list] = {}
    for j in jobs:
        r = j.request
        first = j.stages[0].as_dict() if j.stages else None
        key = (r.agent, j.protocol, r.budget, r.seed, json.dumps(r.overrides),
               json.dumps(first, sort_keys=True) if first and first["phase"] != "evaluate"
               else None)
        groups.setdefault(key, []).append(j)
    out = []
    for (agent, protocol, budget, seed, _, _), members in groups.items():
        overrides = members[0].request.overrides
        seen: set[tuple] = set()
        seconds: float | None = 0.0
        for j in members:
            for k in range(len(j.stages)):
                prefix = tuple(json.dumps(s.as_dict(), sort_keys=True)
                               for s in j.stages[:k + 1])
                if prefix in seen:
                    continue
                seen.add(prefix)
                t = times.get((agent, budget, j.stages[k].phase))
                seconds = None if t is None or seconds is None else seconds + t
        argv = ["run", "--agent", agent, "--protocol", protocol,
                "--env", *[j.request.env_id for j in members], "--budget", budget,
                "--seeds", str(seed), "--export"]
        if overrides:
            argv += ["--set", *[_set_arg(k, v) for k, v in overrides]]
        out.append({"command": "ood-eval " + shlex.join(argv), "jobs": len(members),
                    "seconds": seconds})
    return out


def _hours(s: float) -> str:
    return f"{s / 3600:.1f} h" if s >= 3600 else f"{s / 60:.0f} min"


def format_plan(commands: Sequence[Mapping[str, Any]], n_jobs: int, n_missing: int,
                budget: str) -> str:
    known = [c["seconds"] for c in commands if c["seconds"] is not None]
    head = (f"# budget {budget}: {n_missing} of {n_jobs} jobs missing, in {len(commands)} "
            f"command(s)")
    if commands:
        head += (f"; ~{_hours(sum(known))} one after the other at the stored phase times"
                 + (f" ({len(commands) - len(known)} command(s) without an estimate)"
                    if len(known) < len(commands) else ""))
    lines = [head, f"# --export: each job goes into the archive ({DEFAULT_DIR}/) as soon as "
                   f"it is done; commit {DEFAULT_DIR}/"]
    for c in commands:
        est = "no estimate" if c["seconds"] is None else "~" + _hours(c["seconds"])
        lines.append(f"{c['command']}    # {c['jobs']} job(s), {est}")
    return "\n".join(lines)
