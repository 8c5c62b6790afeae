"""Table 2 (main paper): every OOD env of the catalog x {DreamerV3+RND, DreamSAC, oracle}.

Rows come from the catalog: every env but the training ones (``Train``, ``DistTrain``:
their ``catalog.train_id`` is themselves). DreamerV3+RND and DreamSAC each have two
columns, one per reading of the seed's ambiguous protocol: zero-shot (``zeroshot-a``;
§8.1: "strict OOD protocols ... never seen the target configuration") and Opt B
(``fewshot-b``; Algorithm 1 lines 19–21); the oracle is DreamerV3 trained from scratch on
the target (§8.1). The main paper's Table 2 is not available; the supplementary
quotes two of its numbers (§8.1: oracle ≈ 954 and DreamSAC ≈ 321 on Reacher Unseen View).

Across tasks (same grid): IQM with stratified-bootstrap CIs, performance profiles and
probability of improvement (rliable) on normalised scores (DMC return / 1000, Fetch
success rate), over the envs where every plotted agent has all its seeds.
"""
from __future__ import annotations

import numpy as np

from leaderboard import render as R
from leaderboard import stats as S
from leaderboard.common import (PROTOCOL_AMBIGUITY, Context, camera_note, no_measurements,
                               capped_normalised_note, cell_text, describe_cells, dmc_scale,
                               paper_lookup, read_all)
from leaderboard.grid import Cell

NAME = "table2"
TITLE = "Table 2 — OOD envs × {DreamerV3+RND, DreamSAC, oracle}"
ZERO_SHOT, OPT_B = "zeroshot-a", "fewshot-b"
COLUMNS = (("DreamerV3+RND zero-shot", "dreamerv3-rnd", ZERO_SHOT),
           ("DreamerV3+RND Opt B", "dreamerv3-rnd", OPT_B),
           ("DreamSAC zero-shot", "dreamsac", ZERO_SHOT),
           ("DreamSAC Opt B", "dreamsac", OPT_B),
           ("Oracle", "oracle", "oracle"))
#: column → the paper's column (paper_values.json): both readings of an agent share it
PAPER_COL = {"DreamerV3+RND zero-shot": "DreamerV3+RND", "DreamerV3+RND Opt B": "DreamerV3+RND",
             "DreamSAC zero-shot": "DreamSAC", "DreamSAC Opt B": "DreamSAC", "Oracle": "Oracle"}


def ood_envs(tasks: list[str] | None = None) -> list[str]:
    """The catalog's OOD envs, grouped by task (the catalog's task order, then its
    variant order), optionally only those of ``tasks``."""
    from ood_suite import catalog
    order = {t: i for i, t in enumerate(catalog.TASKS)}
    return [e.env_id for e in sorted(catalog.ENTRIES, key=lambda e: order[e.task])
            if e.train_id != e.env_id and (not tasks or e.task in tasks)]


def cells(ctx: Context) -> list[Cell]:
    return [Cell(env, col, agent, env, proto) for env in ood_envs(ctx.tasks)
            for col, agent, proto in COLUMNS]


def _matrices(ctx, results, envs):
    mats, why = {}, {}
    for col, _, _ in COLUMNS:
        m = np.full((len(ctx.seeds), len(envs)), np.nan)
        done = 0
        for j, env in enumerate(envs):
            cr = results[(env, col)]
            rows = [ctx.store.get(job.key) for job in cr.resolved.jobs]
            for i, row in enumerate(rows):
                if row is not None and row["status"] == "done":
                    done += 1
                    v = S.normalise(env, row)
                    if v is not None:
                        m[i, j] = v
        if np.isnan(m).all():
            reason = next((results[(e, col)].resolved.reason for e in envs
                           if results[(e, col)].resolved.reason), None)
            why[col] = reason or (f"{done} done job(s), none with its metric" if done
                                  else "no done result")
        else:
            mats[col] = m
    return mats, why


def across_tasks(ctx: Context, results, envs, resolved=()) -> tuple[str, list[str], dict]:
    # Inert shifts (catalog: exact or measured) measure nothing OOD: shown in the table,
    # kept out of every aggregate.
    from ood_suite import catalog
    inert = [e for e in envs if catalog.entry(e).inert]
    envs = [e for e in envs if e not in inert]
    mats, why = _matrices(ctx, results, envs)
    lines = ["#### Across tasks (normalised: DMC return / 1000, Fetch success rate)", ""]
    if inert:
        lines.append(f"- Inert shifts, in the table but not in the aggregates "
                     f"({len(inert)}; BENCHMARK.md, Inert shifts): {', '.join(inert)}.")
    cap = capped_normalised_note(resolved)
    if cap:
        lines.append(f"- {cap}")
    figs: list[str] = []
    summary: dict = {"excluded_agents": why, "inert_envs": inert}
    for col, reason in why.items():
        lines.append(f"- **{col}**: missing from the aggregates ({reason}).")
    mask = S.complete_tasks(mats) if mats else np.zeros(len(envs), bool)
    used = [e for e, k in zip(envs, mask) if k]
    summary["tasks_used"] = used
    if not mats or not used:
        lines.append("- No env has every seed of the plotted agents: no aggregate.")
        figs.append(R.note_figure(ctx.fig("table2_aggregates.png"), "Table 2 aggregates",
                                  "no complete results yet: nothing to aggregate"))
        return "\n".join(lines) + "\n", figs, summary
    sub = {k: m[:, mask] for k, m in mats.items()}
    lines.append(f"- Envs used ({len(used)} of {len(envs)}, those where every plotted agent "
                 f"has all {len(ctx.seeds)} seeds): {', '.join(used)}.")
    iqms = S.iqm_estimates(sub, reps=ctx.reps)
    summary["iqm"] = {k: v.as_dict() for k, v in iqms.items()}
    lines += ["", R.markdown_table(["agent", "IQM [95 % CI] (ours)", "runs × tasks"],
                                   [[k, R.fmt_est(v, 3), f"{sub[k].shape[0]} × {sub[k].shape[1]}"]
                                    for k, v in iqms.items()])]
    names = list(sub)
    pairs = [(x, y) for x in names for y in names if x != y]
    poi = S.probability_of_improvement(sub, pairs, reps=ctx.reps)
    summary["poi"] = {k: v.as_dict() for k, v in poi.items()}
    if poi:
        lines += ["", R.markdown_table(["P(X > Y)", "estimate [95 % CI] (ours)"],
                                       [[k.replace(",", " > "), R.fmt_est(v, 3)]
                                        for k, v in poi.items()])]
    taus, prof, cis = S.performance_profiles(sub, reps=ctx.reps)
    figs.append(R.interval_figure(ctx.fig("table2_iqm.png"),
                                  f"IQM, budget {ctx.budget} (95 % stratified bootstrap CI)",
                                  iqms, "IQM of normalised score"))
    figs.append(R.profile_figure(ctx.fig("table2_profiles.png"),
                                 f"Performance profiles, budget {ctx.budget}", taus, prof, cis))
    if poi:
        figs.append(R.interval_figure(ctx.fig("table2_poi.png"),
                                      f"Probability of improvement, budget {ctx.budget}",
                                      {k.replace(",", " > "): v for k, v in poi.items()},
                                      "P(X > Y)"))
    return "\n".join(lines) + "\n", figs, summary


measurements = no_measurements


def render(ctx: Context, resolved, measurements_) -> R.TableOutput:
    envs = ood_envs(ctx.tasks)
    results = read_all(ctx, resolved)
    headers = ["env (from the catalog)"]
    for col, _, _ in COLUMNS:
        headers += [f"{col} (ours)", f"{col} (paper)"]
    rows = []
    for env in envs:
        fetch = S.family_of(env) == "fetch"
        r = [env + (" — success rate" if fetch else "")]
        for col, _, _ in COLUMNS:
            r.append(cell_text(results[(env, col)], ctx, 2 if fetch else 1))
            r.append(R.fmt_paper(paper_lookup(NAME, row=env, col=PAPER_COL[col])).replace(
                R.NOT_IN_PAPER, "not in paper"))
        rows.append(r)
    scope = (f"Rows restricted to the task(s) {', '.join(ctx.tasks)} of the catalog "
             f"({len(envs)} of {len(ood_envs())} OOD envs)." if ctx.tasks else
             f"All {len(envs)} OOD envs of the catalog.")
    notes = [f"Cells: DMC return ({dmc_scale(resolved)}), Fetch success rate (0–1). {scope} "
             f"Agents: " + "; ".join(describe_cells(resolved, ctx.overrides)) + ".",
             PROTOCOL_AMBIGUITY, camera_note(resolved)]
    md = (R.header(TITLE, ctx.budget, ctx.seeds, notes, ctx.overrides) + "\n"
          + R.markdown_table(headers, rows))
    agg, figs, summary = across_tasks(ctx, results, envs, resolved)
    md += "\n\n" + agg
    return R.TableOutput(NAME, md, figs, summary)
