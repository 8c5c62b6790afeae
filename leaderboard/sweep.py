"""Return tables over a list of agent configurations (Tables 5, 8, 9): shared renderer.

A sweep table has rows (one configuration each) and one or more env columns; each env
column may be paired with a paper column that names the section its values come from.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Sequence

from leaderboard import render as R
from leaderboard.common import (Context, cell_text, describe_cells, dmc_scale, estimate,
                                no_measurements, paper_lookup, read_all)
from leaderboard.grid import Cell


@dataclass(frozen=True)
class Row:
    label: str
    agent: str
    overrides: tuple[tuple[str, Any], ...] = ()
    protocol: str | None = None
    note: str = ""
    paper_row: str | None = None   # the paper's row this one reads (None: the same label)


@dataclass(frozen=True)
class EnvColumn:
    label: str                 # column header (ours)
    env: str
    paper_header: str | None   # header of the paired paper column (None: no paper column)
    paper_match: dict | None   # extra keys to find the paper entry (e.g. {"version": "text"})


def cells(rows: Sequence[Row], columns: Sequence[EnvColumn]) -> list[Cell]:
    return [Cell(r.label, c.label, r.agent, c.env, r.protocol, r.overrides)
            for r in rows for c in columns]


def render(ctx: Context, resolved, *, name: str, title: str, rows: Sequence[Row],
           columns: Sequence[EnvColumn], notes: Sequence[str] = ()) -> R.TableOutput:
    """A paired paper column shows the entry of paper_values.json's table ``name`` whose
    ``row`` is the row's ``paper_row`` (default its label) and that has the column's
    ``paper_match``."""
    results = read_all(ctx, resolved)
    headers = ["configuration"]
    for c in columns:
        headers.append(f"{c.label} (ours)")
        if c.paper_header:
            headers.append(c.paper_header)
    body, fig_ours, fig_labels = [], [], []
    fig_paper = {c.paper_header: [] for c in columns if c.paper_header}   # one series each
    for r in rows:
        line = [r.label + (f" — {r.note}" if r.note else "")]
        for c in columns:
            cr = results[(r.label, c.label)]
            line.append(cell_text(cr, ctx))
            entry = None
            if c.paper_header:
                entry = paper_lookup(name, row=r.paper_row or r.label, **(c.paper_match or {}))
                line.append(R.fmt_paper(entry))
            fig_labels.append(f"{r.label}\n{c.label}" if len(columns) > 1 else r.label)
            fig_ours.append(estimate(cr, ctx))
            for head, vals in fig_paper.items():
                vals.append(entry["value"] if entry and head == c.paper_header else None)
        body.append(line)
    lines = [f"Cells: mean return of the evaluation episodes (DMC scale {dmc_scale(resolved)})."
             f" Grid: " + "; ".join(describe_cells(resolved, ctx.overrides, envs=True)) + "."
             ] + list(notes)
    md = (R.header(title, ctx.budget, ctx.seeds, lines, ctx.overrides) + "\n"
          + R.markdown_table(headers, body))
    fig = R.bar_figure(ctx.fig(f"{name}.png"), f"{title} (budget {ctx.budget})",
                       [s.replace("\n", " · ") for s in fig_labels], fig_ours, fig_paper,
                       ylabel="return", ours_label=R.ours_label(len(ctx.seeds)))
    summary = {f"{r.label} | {c.label}": (lambda e: e.as_dict() if e else None)(
        estimate(results[(r.label, c.label)], ctx)) for r in rows for c in columns}
    return R.TableOutput(name, md + "\n", [fig], summary)


def table(name: str, title: str, rows: Sequence[Row], columns: Sequence[EnvColumn],
          notes: Sequence[str] = (), notes_of: Callable[[Any], Sequence[str]] | None = None):
    """A sweep table module's ``cells``, ``measurements`` and ``render`` (the table
    interface of leaderboard/common.py: ``cells, measurements, render = sweep.table(...)``);
    ``notes_of(resolved)``: notes that depend on the grid's jobs, after ``notes``."""
    def table_cells(ctx: Context) -> list[Cell]:
        return cells(rows, columns)

    def table_render(ctx: Context, resolved, measurements_) -> R.TableOutput:
        return render(ctx, resolved, name=name, title=title, rows=rows, columns=columns,
                      notes=tuple(notes) + tuple(notes_of(resolved) if notes_of else ()))
    return table_cells, no_measurements, table_render
