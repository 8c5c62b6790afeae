"""Markdown and PNG output of the tables; the paper's printed values (paper_values.json).

Rules every table follows:

- our numbers and the paper's numbers are in separate columns; a paper column's header
  says it is the paper's and which section the value comes from; where the paper prints
  nothing the cell says so;
- a cell with no done result says ``missing`` and why — never 0;
- the header of every table gives the budget, its ``--set`` overrides, the seeds and what
  the interval is (and what it is worth with few seeds).
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping, Sequence

from leaderboard.stats import Estimate

MISSING = "— missing"
NOT_IN_PAPER = "not printed in the paper"
_PAPER_FILE = os.path.join(os.path.dirname(__file__), "paper_values.json")


def paper_values(table: str) -> list[dict[str, Any]]:
    with open(_PAPER_FILE) as f:
        return json.load(f).get(table, [])


def fmt_est(est: Estimate | None, digits: int | str = 1, missing_reason: str | None = None,
            expected_n: int | None = None) -> str:
    """``mean [lo, hi] (n=k)``; ``— missing (why)`` when there is no value.

    ``digits``: decimals, or a format spec such as ``".3g"`` (small measured values)."""
    if isinstance(digits, str):
        fmt = digits
    else:
        fmt = f".{digits}f"
    if est is None:
        return MISSING + (f" ({missing_reason})" if missing_reason else "")
    n = f"n={est.n}" + (f" of {expected_n}" if expected_n and est.n < expected_n else "")
    if est.lo is None:
        return f"{est.mean:{fmt}} (no CI, {n})"
    return f"{est.mean:{fmt}} [{est.lo:{fmt}}, {est.hi:{fmt}}] ({n})"


def fmt_paper(entry: Mapping[str, Any] | None, digits: int | None = None, unit: str = "") -> str:
    """A paper value with its unit (e.g. '×') and the section it comes from."""
    if entry is None:
        return NOT_IN_PAPER
    v = entry["value"]
    s = f"{v:.{digits}f}" if digits is not None else f"{v:g}"
    return ("≈ " if entry.get("approx") else "") + s + unit + f" ({entry['section']})"


def md_escape(s: str) -> str:
    return str(s).replace("|", "\\|").replace("\n", " ")


def markdown_table(headers: Sequence[str], rows: Iterable[Sequence[str]]) -> str:
    out = ["| " + " | ".join(md_escape(h) for h in headers) + " |",
           "| " + " | ".join("---" for _ in headers) + " |"]
    for r in rows:
        out.append("| " + " | ".join(md_escape(c) for c in r) + " |")
    return "\n".join(out)


#: below this many seeds the bootstrap interval is read as a range, not a 95 % CI
FEW_SEEDS = 5


def interval_caveat(n: int) -> str:
    """What the interval is worth at ``n`` seeds ('' from :data:`FEW_SEEDS` on)."""
    if n >= FEW_SEEDS or n < 2:
        return ""
    return (f"With n < {FEW_SEEDS} seeds the interval is at most the range of the seeds "
            f"(with 2 seeds exactly [min, max]) and under-covers: read it as a range, not "
            f"as a 95 % confidence interval.")


def fmt_overrides(overrides: Sequence[tuple[str, Any]]) -> str:
    """``--set`` overrides as the headers show them ('' when there are none)."""
    return " ".join(f"`--set {k}={v if isinstance(v, str) else json.dumps(v)}`"
                    for k, v in overrides)


def header(title: str, budget: str, seeds: Sequence[int], notes: Sequence[str] = (),
           overrides: Sequence[tuple[str, Any]] = (), ours: str | None = None,
           paper: bool = True) -> str:
    """``overrides``: the ``--set`` ones (every job); ``ours``: what our numbers are, when
    they are not a mean over ``seeds`` with an interval."""
    ov = fmt_overrides(overrides)
    head = f"**Budget `{budget}`" + (f" with {ov} for every job" if ov else "")
    if ours is None:
        head += (f", seeds {', '.join(map(str, seeds))} (n = {len(seeds)} per cell).** Ours: "
                 f"mean over seeds and a 95 % stratified-bootstrap interval (rliable) in "
                 f"brackets; \"no CI\" with one seed. ")
        head += (interval_caveat(len(seeds)) + " ") if interval_caveat(len(seeds)) else ""
    else:
        head += f".** Ours: {ours} "
    if paper:
        head += ("Paper columns: the values the DreamSAC supplementary prints "
                 "(leaderboard/paper_values.json), never ours.")
    return "\n".join([f"### {title}", "", head, *notes]) + "\n"


@dataclass
class TableOutput:
    name: str
    markdown: str
    figures: list[str] = field(default_factory=list)   # paths written
    summary: dict[str, Any] = field(default_factory=dict)


# -- figures -------------------------------------------------------------------------
def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def save_figure(fig, path: str, *, tight: bool = True, dpi: int = 110) -> str:
    """Lay ``fig`` out (unless ``tight`` is False), write it to ``path`` (making its folder),
    close it; returns ``path``."""
    if tight:
        fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=dpi)
    _plt().close(fig)
    return path


def ours_label(n: int) -> str:
    """Legend of our bars: what the error bar is worth at ``n`` seeds."""
    if n < 2:
        return "ours (no interval)"
    if n < FEW_SEEDS:
        return f"ours (mean; bar ≈ range of the {n} seeds)"
    return "ours (mean, 95 % CI)"


def bar_figure(path: str, title: str, labels: Sequence[str],
               ours: Sequence[Estimate | None],
               paper: Sequence[float | None] | Mapping[str, Sequence[float | None]] | None = None,
               ylabel: str = "score", paper_label: str = "paper (its printed value)",
               ours_label: str = "ours (mean, 95 % CI)") -> str:
    """Our means with their intervals as bars; the paper's values as separate markers (one
    labelled series per mapping entry when ``paper`` is a mapping: e.g. the two versions of
    Table 9); missing cells as empty slots labelled 'missing'."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(max(4.0, 0.9 * len(labels) + 2), 3.6))
    xs = list(range(len(labels)))
    for x, est in zip(xs, ours):
        if est is None:
            ax.bar(x, 0, color="none")
            ax.text(x, 0, "missing", ha="center", va="bottom", rotation=90, fontsize=8,
                    color="grey")
            continue
        err = None
        if est.lo is not None:
            err = [[est.mean - est.lo], [est.hi - est.mean]]
        ax.bar(x, est.mean, yerr=err, color="#4c72b0", capsize=3,
               label=ours_label if x == next(
                   i for i, e in enumerate(ours) if e is not None) else None)
    series = (dict(paper) if isinstance(paper, Mapping) else
              {paper_label: paper} if paper is not None else {})
    styles = (("D", "#dd8452"), ("s", "#55a868"), ("^", "#c44e52"), ("v", "#8172b3"))
    for k, (lab, vals) in enumerate(series.items()):
        px = [x for x, p in zip(xs, vals) if p is not None]
        if px:
            marker, color = styles[k % len(styles)]
            ax.scatter(px, [p for p in vals if p is not None], marker=marker, color=color,
                       zorder=3, label=lab)
    ax.set_xticks(xs)
    ax.set_xticklabels(labels, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)
    return save_figure(fig, path)


def grouped_bar_figure(path: str, title: str, groups: Sequence[str],
                       series: Mapping[str, Sequence[Estimate | None]],
                       ylabel: str = "score") -> str:
    """One group of bars per label, one bar per series (mean, interval as error bar);
    a series without a value in a group leaves its slot empty."""
    plt = _plt()
    from matplotlib.patches import Patch
    names = list(series)
    width = 0.8 / max(len(names), 1)
    fig, ax = plt.subplots(figsize=(max(5.0, 0.25 * len(groups) * len(names) + 2.5), 3.8))
    handles = []
    for k, name in enumerate(names):
        color = plt.get_cmap("tab10")(k % 10)
        xs, ys, err = [], [], [[], []]
        for x, est in enumerate(series[name]):
            if est is None:
                continue
            xs.append(x - 0.4 + width * (k + 0.5))
            ys.append(est.mean)
            err[0].append(est.mean - est.lo if est.lo is not None else 0.0)
            err[1].append(est.hi - est.mean if est.hi is not None else 0.0)
        if xs:
            ax.bar(xs, ys, width, yerr=err, capsize=2, color=color)
        handles.append(Patch(color=color, alpha=1.0 if xs else 0.25,
                             label=name + ("" if xs else " (no result yet)")))
    ax.set_xticks(range(len(groups)))
    ax.set_xticklabels(groups, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    ax.legend(handles=handles, fontsize=7, ncol=2)
    return save_figure(fig, path)


def interval_figure(path: str, title: str, ests: Mapping[str, Estimate], xlabel: str) -> str:
    plt = _plt()
    names = list(ests)
    fig, ax = plt.subplots(figsize=(5, 0.5 * max(len(names), 1) + 1.2))
    for i, n in enumerate(names):
        e = ests[n]
        if e.lo is not None:
            ax.plot([e.lo, e.hi], [i, i], color="#4c72b0", lw=6, alpha=0.5)
        ax.plot([e.mean], [i], "k|", ms=14)
    ax.set_yticks(range(len(names)))
    ax.set_yticklabels(names)
    ax.set_xlabel(xlabel)
    ax.set_title(title, fontsize=9)
    return save_figure(fig, path)


def profile_figure(path: str, title: str, taus, profiles: Mapping[str, Any],
                   cis: Mapping[str, Any] | None) -> str:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5, 3.4))
    for name, prof in profiles.items():
        line, = ax.plot(taus, prof, label=name)
        if cis is not None and name in cis:
            ax.fill_between(taus, cis[name][0], cis[name][1], color=line.get_color(),
                            alpha=0.15)
    ax.set_xlabel("normalised score τ (DMC return / 1000, Fetch success)")
    ax.set_ylabel("fraction of runs with score > τ")
    ax.set_title(title, fontsize=9)
    ax.set_ylim(-0.02, 1.02)
    if profiles:
        ax.legend(fontsize=7)
    return save_figure(fig, path)


def note_figure(path: str, title: str, text: str) -> str:
    """A figure that says why there is nothing to plot (instead of an empty plot)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5, 1.8))
    ax.axis("off")
    ax.set_title(title, fontsize=9)
    ax.text(0.5, 0.45, text, ha="center", va="center", wrap=True, fontsize=8)
    return save_figure(fig, path, tight=False)
