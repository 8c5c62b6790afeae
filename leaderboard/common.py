"""What the table modules share: the run context and the return-table builder."""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

from leaderboard import render as R
from leaderboard import stats as S
from leaderboard.grid import CellResult, ResolvedCell, read_cell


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
    extra: tuple = ()                # --set overrides for every job
    tasks: list[str] | None = None   # Table 2: restrict rows to these catalog tasks
    notes: list[str] = field(default_factory=list)

    def fig(self, name: str) -> str:
        return os.path.join(self.out_dir, name)


def estimate(cr: CellResult, ctx: Context) -> S.Estimate | None:
    return S.cell_estimate(cr.done_values, reps=ctx.reps)


def missing_reason(cr: CellResult) -> str:
    rc = cr.resolved
    if rc.reason:
        return rc.reason
    st = cr.statuses
    if any(s == "failed" for s in st):
        return f"{st.count('failed')} failed: {cr.errors[0] if cr.errors else '?'}"
    if all(s == "missing" for s in st):
        return "not run yet"
    if any(s == "running" for s in st):
        return "running / interrupted"
    return "no metric in the stored result"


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


def describe_cells(resolved: Sequence[ResolvedCell]) -> list[str]:
    """One line per distinct (agent, protocol, overrides) of the grid, for the header."""
    seen, lines = set(), []
    for rc in resolved:
        c = rc.cell
        key = (c.col, c.agent, rc.protocol or c.protocol, repr(c.overrides))
        if key in seen:
            continue
        seen.add(key)
        ov = ", ".join(f"{k}={v}" for k, v in c.overrides) or "defaults"
        lines.append(f"`{c.agent}` ({rc.protocol or c.protocol or 'its default protocol'}; "
                     f"{ov})")
    return lines
