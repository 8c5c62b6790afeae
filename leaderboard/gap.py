"""The OOD gap of trained agents: each task's Train env and its shifts, per agent.

The benchmark's question in one table: how well does an agent do where it was trained,
and how much of that does it keep when one axis moves? Rows are a task's ``Train`` and
the shifted envs (UnseenView, UnseenGravity, UnseenFriction share one pretraining per
agent and seed), then the Dist axis: DistTrain and UnseenDist, which share their own
pretraining, on DistTrain. Columns:

- the random agent (``evaluate`` protocol: no learning) — the floor;
- DreamerV3+RND and DreamSAC, each under both readings of the paper's protocol:
  zero-shot (``zeroshot-a``: pretraining and Opt A adaptation on Train, the target never
  seen — §8.1–8.2) and Opt B on the target (``fewshot-b``: Algorithm 1 lines 19–21);
- the oracle (DreamerV3 trained from scratch on the target, §8.1) — one seed per target.

Three views: the absolute score (DMC return, Fetch success rate), the *retention* —
score on the env / score on its training env (``catalog.train_id``: the task's Train,
DistTrain for UnseenDist), per training seed, same agent and protocol (how much of its
training-env score an agent keeps; 1 is no gap) — and across envs the IQM (rliable) of the
normalised score (DMC return / 1000, Fetch success) and of the retention.
"""
from __future__ import annotations

import numpy as np

from leaderboard import render as R
from leaderboard import stats as S
from leaderboard.common import (Context, camera_note, cell_text, no_measurements,
                                describe_cells, dmc_scale, missing_reason, read_all,
                                protocol_ambiguity, short_env)
from leaderboard.grid import Cell

NAME = "gap"
TITLE = "The OOD gap — trained agents on Train and its shifts"
DEFAULT_TASKS = ("WalkerWalk", "ReacherHard", "CheetahRun")
VARIANTS = ("Train", "UnseenView", "UnseenGravity", "UnseenFriction", "DistTrain",
            "UnseenDist")
#: (column, agent, protocol, seeds: "all" of the table's or "first" only)
COLUMNS = (("Random", "random", "evaluate", "first"),
           ("DreamerV3+RND zero-shot", "dreamerv3-rnd", "zeroshot-a", "all"),
           ("DreamerV3+RND Opt B", "dreamerv3-rnd", "fewshot-b", "all"),
           ("DreamSAC zero-shot", "dreamsac", "zeroshot-a", "all"),
           ("DreamSAC Opt B", "dreamsac", "fewshot-b", "all"),
           ("Oracle", "oracle", "oracle", "first"))


def envs(tasks) -> list[str]:
    """Each task's envs of :data:`VARIANTS` that the catalog has, task by task."""
    from ood_suite import catalog
    have = {(e.task, e.variant): e.env_id for e in catalog.ENTRIES}
    return [have[(t, v)] for t in tasks for v in VARIANTS if (t, v) in have]


def tasks_of(ctx: Context) -> list[str]:
    return list(ctx.tasks or DEFAULT_TASKS)


def cells(ctx: Context) -> list[Cell]:
    first = tuple(ctx.seeds[:1])
    return [Cell(env, col, agent, env, proto, seeds=first if which == "first" else None)
            for env in envs(tasks_of(ctx)) for col, agent, proto, which in COLUMNS]


def _train_of(env: str) -> str:
    """The env ``env``'s agents trained on (the task's Train; DistTrain for UnseenDist):
    the reference of its retention. A training env is its own."""
    from ood_suite import catalog
    return catalog.train_id(env)


def _retention(results, env: str, col: str) -> list[float | None]:
    """Per training seed: score on ``env`` / score on its training env (None if either is
    missing or the training-env score is not positive)."""
    here, train = results[(env, col)], results[(_train_of(env), col)]
    out = []
    for v, t in zip(here.values, train.values):
        out.append(v / t if v is not None and t is not None and t > 0 else None)
    return out


def _aggregates(ctx: Context, results, ood: list[str]) -> tuple[list[str], list[str], dict]:
    """IQM over (seeds x OOD envs) of the normalised score and of the retention, on the
    envs where every column that has results has all of its seeds. A seed not run on any
    shifted env is left out of its column (which then counts fewer runs), so one agent's
    missing seed does not take every env out of every agent's aggregate."""
    mats, keeps, why, partial = {}, {}, {}, {}
    for col, *_ in COLUMNS:
        n = len(results[(ood[0], col)].values) if ood else 0
        m = np.full((n, len(ood)), np.nan)
        k = np.full((n, len(ood)), np.nan)
        for j, env in enumerate(ood):
            cr = results[(env, col)]
            for i, v in enumerate(cr.values):
                if v is not None:
                    m[i, j] = S.normalised(env, v)
            for i, r in enumerate(_retention(results, env, col)):
                if r is not None:
                    k[i, j] = r
        ran = ~np.isnan(m).all(axis=1)
        if ran.any() and not ran.all():
            partial[col] = f"{int(ran.sum())} of {n} seeds; the others not run yet"
        m, k = m[ran], k[ran]
        if m.size:
            mats[col], keeps[col] = m, k
        else:
            why[col] = missing_reason(results[(ood[0], col)]) if ood else "no env"
    lines = ["#### Across the shifted envs (IQM, rliable)", ""]
    for col, reason in why.items():
        lines.append(f"- **{col}**: not in the aggregates ({reason}).")
    for col, reason in partial.items():
        lines.append(f"- **{col}**: in the aggregates with {reason}.")
    summary: dict = {"excluded": why, "partial": partial}
    mask = S.complete_tasks(mats) if mats else np.zeros(len(ood), bool)
    used = [e for e, u in zip(ood, mask) if u]
    summary["envs_used"] = used
    figs: list[str] = []
    if not used:
        lines.append("- No shifted env has every seed of the columns with results: no "
                     "aggregate yet.")
        return lines, figs, summary
    lines.append(f"- Envs used ({len(used)} of {len(ood)}: those where every column with "
                 f"results has a score for each seed it ran): "
                 f"{', '.join(map(short_env, used))}.")
    score = S.iqm_estimates({c: m[:, mask] for c, m in mats.items()}, reps=ctx.reps)
    kept = {c: k[:, mask] for c, k in keeps.items() if not np.isnan(k[:, mask]).any()}
    retention = S.iqm_estimates(kept, reps=ctx.reps) if kept else {}
    summary["iqm"] = {c: e.as_dict() for c, e in score.items()}
    summary["iqm_retention"] = {c: e.as_dict() for c, e in retention.items()}
    rows = [[c, R.fmt_est(score[c], 3),
             R.fmt_est(retention.get(c), 2, missing_reason="a training-env score is missing or 0"),
             f"{mats[c].shape[0]} × {len(used)}"] for c in score]
    lines += ["", R.markdown_table(["agent", "IQM normalised score [95 % CI]",
                                    "IQM retention [95 % CI]", "runs × envs"], rows)]
    figs.append(R.interval_figure(ctx.fig("gap_iqm.png"),
                                  f"IQM over shifted envs, budget {ctx.budget}", score,
                                  "IQM of normalised score (DMC return / 1000)"))
    return lines, figs, summary


measurements = no_measurements


def render(ctx: Context, resolved, measurements_) -> R.TableOutput:
    from ood_suite import catalog
    all_envs = envs(tasks_of(ctx))
    results = read_all(ctx, resolved)
    ood = [e for e in all_envs if _train_of(e) != e]
    headers = ["env"] + [c for c, *_ in COLUMNS]
    absolute, kept = [], []
    for env in all_envs:
        fetch = S.family_of(env) == "fetch"
        label = short_env(env) + (" (inert)" if catalog.entry(env).inert else "")
        absolute.append([label + (" — success rate" if fetch else "")]
                        + [cell_text(results[(env, c)], ctx, 2 if fetch else 1)
                           for c, *_ in COLUMNS])
        if env in ood:
            row = [f"{short_env(env)} / {short_env(_train_of(env))}"]
            for c, *_ in COLUMNS:
                est = S.cell_estimate([r for r in _retention(results, env, c)
                                       if r is not None], reps=ctx.reps)
                row.append(R.fmt_est(est, 2, missing_reason="needs both scores"))
            kept.append(row)
    notes = [f"Cells: DMC return ({dmc_scale(resolved)}), Fetch success rate (0–1). Tasks: "
             f"{', '.join(tasks_of(ctx))}. Random and the oracle run the first seed only "
             f"(the oracle trains one model per target). Agents: "
             + "; ".join(describe_cells(resolved, ctx.overrides)) + ".",
             protocol_ambiguity(with_paper=False), camera_note(resolved)]
    md = (R.header(TITLE, ctx.budget, ctx.seeds, notes, ctx.overrides, paper=False) + "\n"
          + "#### Score\n\n" + R.markdown_table(headers, absolute)
          + "\n\n#### Retention: score on the shifted env / score on its training env "
            "(Train; DistTrain for UnseenDist — per training seed, same agent and "
            "protocol; 1 = no gap)\n\n" + R.markdown_table(headers, kept) + "\n\n")
    inert = [e for e in ood if catalog.entry(e).inert]
    agg, figs, summary = _aggregates(ctx, results, [e for e in ood if e not in inert])
    if inert:
        agg.insert(2, f"- Inert shifts, in the tables but not in the aggregates "
                      f"(BENCHMARK.md, Inert shifts): {', '.join(map(short_env, inert))}.")
    summary["inert_envs"] = inert
    md += "\n".join(agg) + "\n"
    labels = [short_env(e) for e in all_envs]
    series = {c: [S.cell_estimate(results[(e, c)].done_values, reps=ctx.reps)
                  for e in all_envs] for c, *_ in COLUMNS}
    figs.insert(0, R.grouped_bar_figure(ctx.fig("gap_scores.png"),
                                        f"Score per env, budget {ctx.budget}", labels,
                                        series, "DMC return"))
    return R.TableOutput(NAME, md, figs, summary)
