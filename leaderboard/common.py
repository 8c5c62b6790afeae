"""What the table modules share: the run context, the table interface and the return-table
builder.

Every table module (``leaderboard/<name>.py``) has the same three functions, which
``run_table`` calls in this order:

- ``cells(ctx) -> list[Cell]``: the evaluator jobs it reads (``no_cells`` if none);
- ``measurements(ctx, resolved) -> list[Measurement]``: the measurement jobs it reads,
  given its resolved cells (``no_measurements`` if none);
- ``render(ctx, resolved, measurements) -> TableOutput``.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

from leaderboard import render as R
from leaderboard import stats as S
from leaderboard.grid import CellResult, ResolvedCell, read_cell


def no_cells(ctx: "Context") -> list:
    """``cells`` of a table that reads no evaluator jobs."""
    return []


def no_measurements(ctx: "Context", resolved: Sequence[ResolvedCell]) -> list:
    """``measurements`` of a table that reads no measurement jobs."""
    return []


@dataclass
class Context:
    budget: str
    seeds: list[int]
    store: Any                       # ResultsStore
    mstore: Any = None               # MeasurementStore
    results_path: str = ""
    runs_dir: str = "runs"
    out_dir: str = os.path.join("docs", "leaderboard")
    reps: int = S.DEFAULT_REPS
    overrides: tuple = ()            # --set overrides for every job
    tasks: list[str] | None = None   # Table 2: restrict rows to these catalog tasks
    notes: list[str] = field(default_factory=list)

    def fig(self, name: str) -> str:
        return os.path.join(self.out_dir, name)


def estimate(cr: CellResult, ctx: Context) -> S.Estimate | None:
    return S.cell_estimate(cr.done_values, reps=ctx.reps)


#: why a seed has no value, by its status
_WHY = {"missing": "not run yet", "running": "running / interrupted", "failed": "failed",
        "done": "done without the metric"}


def missing_reason(cr: CellResult) -> str:
    """Why seeds are missing, from the seeds without a value only: '1 of 2 seeds not run
    yet', '2 of 2 seeds failed: <error>' (several statuses: joined with '; ')."""
    rc = cr.resolved
    if rc.reason:
        return rc.reason
    n = len(cr.statuses)
    gone = [s for s, v in zip(cr.statuses, cr.values) if v is None]
    parts = []
    for status, why in _WHY.items():
        k = gone.count(status)
        if k:
            parts.append(f"{k} of {n} seed{'s' if n > 1 else ''} {why}"
                         + (f": {cr.errors[0]}" if status == "failed" and cr.errors else ""))
    return "; ".join(parts) or "no missing seed"


def cell_text(cr: CellResult, ctx: Context, digits: int = 1) -> str:
    est = estimate(cr, ctx)
    if est is None:
        return R.fmt_est(None, missing_reason=missing_reason(cr))
    text = R.fmt_est(est, digits, expected_n=len(cr.resolved.jobs))
    if est.n < len(cr.resolved.jobs):
        text += f" — partial: {missing_reason(cr)}"
    return text


def read_all(ctx: Context, resolved: Sequence[ResolvedCell],
             score: Callable = S.raw_score) -> dict[tuple[str, str], CellResult]:
    out = {}
    for rc in resolved:
        if rc.reason:
            out[(rc.cell.row, rc.cell.col)] = CellResult(rc, [], [])
        else:
            out[(rc.cell.row, rc.cell.col)] = read_cell(ctx.store, rc, score)
    return out


def paper_lookup(table: str, **match: Any) -> Mapping[str, Any] | None:
    for e in R.paper_values(table):
        if all(e.get(k) == v for k, v in match.items()):
            return e
    return None


def short_env(env_id: str) -> str:
    return env_id.removeprefix("OOD/").removesuffix("-v0")


def describe_cells(resolved: Sequence[ResolvedCell], overrides: Sequence[tuple[str, Any]] = (),
                   envs: bool = False) -> list[str]:
    """One line per distinct (agent, protocol, overrides) of the grid, for the header;
    ``overrides``: the --set ones (every job); ``envs``: name the envs each runs on (when
    the table's envs are its columns, not its rows)."""
    on: dict[tuple, list[str]] = {}
    for rc in resolved:
        c = rc.cell
        key = (c.agent, rc.protocol or c.protocol, tuple(c.overrides))
        if c.env not in on.setdefault(key, []):
            on[key].append(c.env)
    lines = []
    for (agent, proto, own), env_ids in on.items():
        ov = ", ".join(f"{k}={v}" for k, v in (*overrides, *own)) or "defaults"
        lines.append(f"`{agent}` ({proto or 'its default protocol'}; {ov})"
                     + (f" on {', '.join(map(short_env, env_ids))}" if envs else ""))
    return lines


def dmc_caps(resolved: Sequence[ResolvedCell]) -> list[tuple[int, int, int]]:
    """(largest return, episode_steps, action_repeat) of the DMC jobs whose episodes are
    capped below the task's episode (dm_control's 1000 control steps; at most 1 reward per
    control step; ``episode_steps`` counts agent steps of ``action_repeat`` control steps),
    sorted."""
    from ood_suite import catalog
    out = set()
    for rc in resolved:
        for j in rc.jobs:
            steps = j.config.get("episode_steps")
            try:
                task = catalog.entry(j.request.env_id).task_info
            except KeyError:      # not a suite env: its episode is not known here
                continue
            if not steps or task.family == "fetch":
                continue
            ar = int((j.config.get("env_kwargs") or {}).get("action_repeat",
                                                           task.action_repeat))
            if int(steps) * ar < task.episode_steps:
                out.add((int(steps) * ar, int(steps), ar))
    return sorted(out)


def dmc_scale(resolved: Sequence[ResolvedCell]) -> str:
    """The range of a DMC return cell: '0–1000', or the real maximum under a cap."""
    caps = dmc_caps(resolved)
    if not caps:
        return f"0–{S.DMC_MAX}"
    return (" / ".join(f"0–{m}" for m, _, _ in caps) + f", not 0–{S.DMC_MAX}: episodes "
            "capped at " + " / ".join(f"{s} agent steps × action repeat {ar}"
                                      for _, s, ar in caps)
            + ", reward ≤ 1 per control step")


def capped_normalised_note(resolved: Sequence[ResolvedCell]) -> str | None:
    """For the across-task text: normalise() still divides by 1000 under a cap."""
    caps = dmc_caps(resolved)
    if not caps:
        return None
    return (f"DMC returns are {dmc_scale(resolved)}; normalisation still divides by "
            f"{S.DMC_MAX}, so normalised DMC scores top out at "
            + " / ".join(f"{m / S.DMC_MAX:g}" for m, _, _ in caps) + ", not 1.")


#: the seed's Train camera (supplementary: azimuth 0°, elevation 15°), a named env setting
PAPER_CAMERA = "paper"


def camera_note(resolved: Sequence[ResolvedCell]) -> str:
    """Which camera the table's jobs rendered with, from their ``env_kwargs`` /
    ``target_env_kwargs`` (``camera``): by default each task's own camera (the suite's),
    not the seed's fixed Train camera (``camera="paper"``)."""
    used = set()
    for rc in resolved:
        for j in rc.jobs:
            for key in ("env_kwargs", "target_env_kwargs"):
                cam = (j.config.get(key) or {}).get("camera")
                if cam is not None:
                    used.add(str(cam))
    if not used:
        return ("Camera: each task's own (the suite's default), not the seed's Train camera "
                f"(azimuth 0°, elevation 15°; `camera=\"{PAPER_CAMERA}\"`).")
    names = ", ".join(f"`camera=\"{c}\"`" for c in sorted(used))
    what = (" (the seed's Train camera: azimuth 0°, elevation 15°)"
            if used == {PAPER_CAMERA} else "")
    return f"Camera: {names}{what}."


def protocol_ambiguity(with_paper: bool = True) -> str:
    """The seed's ambiguity about the adaptation protocol, stated once in the header of each
    table that shows both readings (Tables 2 and 8, and the gap table without paper
    values)."""
    return ("Protocol — the seed is ambiguous, so both readings are shown, each labelled: "
            "**zero-shot** (`zeroshot-a`: pretrain on Train, Opt A on Train, evaluate on "
            "the target; §8.1–8.2's \"strict\" OOD protocols, the target never seen) and "
            "**Opt B** (`fewshot-b`: pretrain on Train, then on the target freeze q_φ, "
            "fine-tune H_φ at 1e-5 and train π; Algorithm 1 lines 19–21, and §9's t-SNE of "
            "models \"fine-tuned on downstream\" OOD tasks). The paper does not say which "
            "one its numbers use" + (": a paper value is shown beside both." if with_paper
                                     else "."))


PROTOCOL_AMBIGUITY = protocol_ambiguity()
