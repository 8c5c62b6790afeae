"""``python -m leaderboard TABLE --budget B [--results PATH] [--backend local|ray]``

Runs the jobs the table needs that are not done yet (evaluator jobs through the
evaluator's local or Ray backend; measurement jobs in fresh local processes), then writes
``docs/leaderboard/<table>.md`` and its figure(s). ``all`` does every table and writes
``LEADERBOARD.md``. ``--no-run`` renders from what is stored (missing cells say so).

Exit codes: 0 rendered (cells may be missing), 1 some job failed, 2 bad input, 130
stopped by SIGTERM (the running jobs checkpointed; the same command resumes).
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from typing import Sequence

#: the paper's tables (``all``), and ``gap``: trained agents on Train and its shifts
PAPER_TABLES = ("table2", "table5", "table8", "table9", "table10", "table11")
TABLES = PAPER_TABLES + ("gap",)
#: LEADERBOARD.md's sections, one per budget, in this order (trained results first)
SECTION_ORDER = ("cpu", "paper", "smoke")


def _parser() -> argparse.ArgumentParser:
    from ood_suite.evaluator.cli import Parser
    p = Parser(
        prog="python -m leaderboard",
        description="Regenerate the DreamSAC paper's tables from stored results, running "
                    "only the missing jobs (LEADERBOARD.md).")
    p.add_argument("tables", nargs="+", metavar="TABLE",
                   help=f"{', '.join(TABLES)}, or all (the paper's tables)")
    p.add_argument("--budget", required=True, help="smoke | cpu | paper")
    from ood_suite.evaluator.store import DEFAULT_RESULTS
    p.add_argument("--results", default=DEFAULT_RESULTS,
                   help=f"results database (default {DEFAULT_RESULTS}, ood-eval's)")
    p.add_argument("--runs-dir", default=None, help="default: beside --results")
    from ood_suite.evaluator.archive import DEFAULT_DIR
    p.add_argument("--archive", default=DEFAULT_DIR, metavar="DIR",
                   help=f"the committed results (default {DEFAULT_DIR}/): imported into --results "
                        "first, so a job done there is not run again")
    p.add_argument("--no-archive", action="store_true", help="ignore the archive")
    p.add_argument("--backend", choices=("local", "ray"), default="local")
    p.add_argument("--workers", type=int, default=None,
                   help="concurrent jobs (local default 1; ray default all CPUs)")
    p.add_argument("--ray-address", default=None)
    p.add_argument("--seeds", nargs="+", type=int, default=None,
                   help="training seeds (default: smoke 0 1; cpu 0 1 2; paper 0..4)")
    p.add_argument("--set", action="extend", nargs="+", default=[], metavar="KEY=VALUE",
                   help="budget override for every job (changes the job keys)")
    p.add_argument("--tasks", nargs="+", default=None, metavar="TASK",
                   help="Table 2: only these catalog tasks' OOD envs (a subset, flagged)")
    p.add_argument("--no-run", action="store_true", help="render only; run nothing")
    p.add_argument("--plan", action="store_true",
                   help="print the missing jobs as ood-eval commands (grouped where they "
                        "share a pretraining, one seed each) with time estimates from the "
                        "stored jobs; run and write nothing")
    p.add_argument("--render-only", nargs="+", default=[], metavar="TABLE",
                   help="these tables render from what is stored, running none of their "
                        "jobs (LEADERBOARD.md lists them)")
    p.add_argument("--out-dir", default=os.path.join("docs", "leaderboard"))
    p.add_argument("--leaderboard", default=None,
                   help="write this budget's section of the combined Markdown here (default "
                        "with 'all' or 'gap': LEADERBOARD.md; other budgets' sections are kept)")
    p.add_argument("--reps", type=int, default=None, help="bootstrap resamples (default 2000)")
    p.add_argument("--progress", action="store_true", help="the evaluator's progress bar")
    return p


def module(name: str):
    import importlib
    return importlib.import_module(f"leaderboard.{name}")


def run_table(name: str, ctx, *, run: bool, backend_factory=None, executor=None,
              progress: bool = False) -> tuple:
    """Resolve, run what is missing, render one table: (TableOutput, counts)."""
    from leaderboard import grid
    mod = module(name)
    counts = {"jobs": 0, "ran": 0, "skipped": 0, "failed": 0, "measurements": 0,
              "measured": 0, "measurement_failed": 0, "unavailable_cells": 0,
              "code_versions": {}}
    versions = counts["code_versions"]     # agent (or measurement kind) -> code version
    resolved = grid.resolve_cells(mod.cells(ctx), ctx.budget, ctx.seeds, ctx.overrides)
    if resolved:
        counts["unavailable_cells"] = sum(1 for r in resolved if r.reason)
        versions.update((j.request.agent, j.code_version) for j in grid.all_jobs(resolved))
        if run:
            c = grid.run_missing(resolved, ctx.store,
                                 backend_factory() if backend_factory else None,
                                 runs_dir=ctx.runs_dir, progress=progress,
                                 **getattr(ctx, "backend_kw", {}))
        else:
            jobs = grid.all_jobs(resolved)
            miss = grid.missing_jobs(resolved, ctx.store)
            c = {"jobs": len(jobs), "ran": 0, "skipped": len(jobs) - len(miss), "failed": 0}
        counts.update(jobs=c["jobs"], ran=c["ran"], skipped=c["skipped"], failed=c["failed"],
                      stopped=c.get("stopped"))
        run = run and not counts["stopped"]     # SIGTERM: no measurement either
        rows = [ctx.store.get(j.key) for j in grid.all_jobs(resolved)]
        counts["stored_wall_s"] = sum(r["wall_s"] or 0.0 for r in rows
                                      if r is not None and r["status"] == "done")
    meas = mod.measurements(ctx, resolved)
    if meas:
        counts["measurements"] = len(meas)
        versions["measurement jobs"] = f"leaderboard {grid.LEADERBOARD_VERSION}"
        from ood_suite.evaluator import protocols as P
        versions.update((a, P.code_version(grid.agent_class(a))) for m in meas
                        for a in m.requires if grid.agent_unavailable(a) is None)
        if run:
            mc = grid.run_measurements(meas, ctx.mstore, executor=executor)
            counts["measured"], counts["measurement_failed"] = mc["ran"], mc["failed"]
    return mod.render(ctx, resolved, meas), counts


def plan_text(names, budget, seeds, overrides, tasks, store) -> str:
    """``--plan``: the tables' missing evaluator jobs as commands (plan.py)."""
    from leaderboard import grid, plan
    from leaderboard.common import Context
    ctx = Context(budget, list(seeds), store, overrides=overrides, tasks=tasks)
    jobs, missing = {}, {}
    for n in names:
        resolved = grid.resolve_cells(module(n).cells(ctx), budget, ctx.seeds, overrides)
        jobs.update((j.key, j) for j in grid.all_jobs(resolved))
        missing.update((j.key, j) for j in grid.missing_jobs(resolved, store))
    times = plan.phase_times(store.rows(budget=budget))
    commands = plan.plan_commands(list(missing.values()), times)
    return plan.format_plan(commands, len(jobs), len(missing), budget)


def _rel(path: str, start_dir: str) -> str:
    return os.path.relpath(os.path.abspath(path), os.path.abspath(start_dir))


def with_figures(out, md_path: str) -> str:
    imgs = "\n".join(f"![{os.path.basename(f)}]({_rel(f, os.path.dirname(md_path) or '.')})"
                     for f in out.figures)
    return out.markdown + ("\n" + imgs + "\n" if imgs else "")


def git_stamp(exclude: Sequence[str] = ()) -> str:
    """The checkout's commit (short hash), with ' + uncommitted changes' when a tracked file
    differs from it (the generated outputs ``exclude`` aside); 'unknown' without git."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    skip = [f":(exclude){r}" for r in (os.path.relpath(os.path.abspath(p), root)
                                       for p in exclude) if not r.startswith("..")]

    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=root, capture_output=True, text=True,
                              check=True, timeout=60).stdout.strip()
    try:
        head = git("rev-parse", "--short", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no", "--", ".", *skip)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return head + (" + uncommitted changes" if dirty else "")


def banner(budget: str, tasks, seeds, render_only=(), *, overrides=(), commit="unknown",
           versions=None) -> str:
    from leaderboard import render as R
    lines = []
    if budget != "paper":
        lines.append(f"> **Budget `{budget}`: these numbers are NOT comparable with the "
                     f"paper's.** The `{budget}` budget "
                     + ("(1 000 pretraining + 500 adaptation env steps, tiny models, 2 "
                        "evaluation episodes) checks that the pipeline runs end to end; it "
                        "does not train agents to the paper's level." if budget == "smoke"
                        else "is far below the paper's (Table 7: 2·10⁶ + 5·10⁵ steps).")
                     + " Where a table shows the paper's printed values, they sit in their "
                       "own 'paper' columns; they are never ours.")
    if overrides:
        lines.append(f"> **Overrides:** {R.fmt_overrides(overrides)} for every job: not the "
                     f"plain `{budget}` budget (they change the job keys).")
    if tasks:
        lines.append(f"> **Subset:** the tables with task rows (Table 2, gap) and their "
                     f"aggregates cover only the envs of {', '.join(tasks)} — not every env "
                     f"of the catalog.")
    if render_only:
        lines.append(f"> **Not run in this invocation:** {', '.join(render_only)} rendered "
                     f"from what the results store already held (their other cells read "
                     f"'— missing (… not run yet)').")
    caveat = R.interval_caveat(len(seeds))
    lines.append(f"> Seeds: {', '.join(map(str, seeds))}. Intervals: 95 % stratified "
                 f"bootstrap (rliable)" + (f"; {caveat[0].lower()}{caveat[1:]}" if caveat
                                           else ".")
                 + " Missing cells read '— missing (why)', never 0.")
    code = f"> Code: git `{commit}`"
    if versions:
        code += "; code versions: " + ", ".join(f"`{k}` ({v})"
                                                 for k, v in sorted(versions.items()))
    lines.append(code + ".")
    return "\n>\n".join(lines) + "\n"


def _check(a: argparse.Namespace) -> tuple[list[str], tuple, list[int]]:
    """The tables, overrides and seeds of the arguments; UsageError on bad input."""
    from ood_suite.evaluator import budgets, protocols as P
    from ood_suite.evaluator.cli import UsageError
    from leaderboard import grid
    names = list(dict.fromkeys(t for n in a.tables
                               for t in (PAPER_TABLES if n == "all" else (n,))))
    bad = [n for n in names + a.render_only if n not in TABLES]
    if bad:
        raise UsageError(f"unknown table(s) {', '.join(bad)}; available: "
                         f"{', '.join(TABLES)}, all")
    try:
        budgets.check_name(a.budget)
        overrides = P.parse_overrides(a.set)
    except (budgets.BudgetError, P.ConfigError) as e:
        raise UsageError(str(e)) from None
    seeds = a.seeds if a.seeds is not None else grid.DEFAULT_SEEDS.get(a.budget, [0])
    if len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise UsageError(f"--seeds must be distinct and >= 0 (a repeated seed would count "
                         f"one run twice); got {' '.join(map(str, seeds))}")
    if a.tasks:
        from ood_suite import catalog
        known = sorted({e.task for e in catalog.ENTRIES})
        bad = [t for t in a.tasks if t not in known]
        if bad or len(set(a.tasks)) != len(a.tasks):
            raise UsageError(f"--tasks: {'unknown ' + ', '.join(bad) if bad else 'repeated'}"
                             f"; catalog tasks: {', '.join(known)}")
    return names, tuple(overrides), list(seeds)


def main(argv: Sequence[str] | None = None) -> int:
    """Bad input (arguments, an unusable results file, a busy store) goes the way it goes
    in ``ood-eval``: one line on stderr, exit code 2."""
    from ood_suite.evaluator import set_process_env
    from ood_suite.evaluator.cli import EXIT_USAGE, UsageError
    from ood_suite.evaluator.store import StoreError
    set_process_env()
    try:
        return _main(argv)
    except (UsageError, StoreError) as e:
        print(f"leaderboard: {e}", file=sys.stderr)
        return EXIT_USAGE


def _main(argv: Sequence[str] | None) -> int:
    from ood_suite.evaluator.checkpoint import FileLock
    from ood_suite.evaluator.cli import EXIT_FAILED, EXIT_INTERRUPTED, UsageError, command_line
    from ood_suite.evaluator.store import ResultsStore, StoreError
    from leaderboard import grid, stats, render as R
    from leaderboard.common import Context
    a = _parser().parse_args(argv)
    names, overrides, seeds = _check(a)
    results = a.results
    runs_dir = a.runs_dir or os.path.dirname(os.path.abspath(results))
    store = ResultsStore(results, command=command_line(
        "python -m leaderboard", argv if argv is not None else sys.argv[1:]))
    lb = a.leaderboard or ("LEADERBOARD.md" if {"all", "gap"} & set(a.tables) else None)
    commit = git_stamp([a.out_dir] + ([lb] if lb else []))   # before any output is written
    lock = FileLock(os.path.abspath(results) + ".lock")
    locked = lock.acquire(timeout=0)
    if a.plan:
        a.no_run = True
    if not a.no_run and not locked:
        store.close()
        raise UsageError(f"another ood-eval / leaderboard is writing {results}; wait for "
                         f"it or pass --no-run")
    if not a.no_archive:   # the store's single writer: only under its lock
        if locked:
            try:
                from ood_suite.evaluator import archive
                archive.import_reported(store, a.archive,
                                        lambda m: print(f"leaderboard: {m}", file=sys.stderr))
            except StoreError:
                lock.release()
                store.close()
                raise
        else:
            print(f"leaderboard: {results} is being written by another process: the "
                  f"archive {a.archive}/ is not imported, cells it holds may read missing",
                  file=sys.stderr)
    if a.plan:
        try:
            print(plan_text(names, a.budget, seeds, overrides, a.tasks, store))
        finally:
            if locked:
                lock.release()
            store.close()
        return 0
    mstore = grid.MeasurementStore(store)
    ctx = Context(a.budget, list(seeds), store, mstore, results, runs_dir, a.out_dir,
                  a.reps or stats.DEFAULT_REPS, overrides, a.tasks)
    ctx.backend_kw = {"backend_name": a.backend, "workers": a.workers,
                      "ray_address": a.ray_address}
    t0 = time.time()
    outs, log, failed, versions = [], [], 0, {}
    try:
        for n in names:
            t = time.time()
            out, c = run_table(n, ctx, run=not (a.no_run or n in a.render_only),
                               progress=a.progress)
            failed += c["failed"] + c["measurement_failed"]
            versions.update(c["code_versions"])
            md_path = os.path.join(a.out_dir, f"{n}.md")
            os.makedirs(a.out_dir, exist_ok=True)
            with open(md_path, "w") as f:
                f.write(banner(a.budget, a.tasks if n == "table2" else None, seeds,
                               [n] if n in a.render_only else (), overrides=overrides,
                               commit=commit, versions=c["code_versions"]) + "\n"
                        + with_figures(out, md_path))
            line = (f"{n}: {c['jobs']} jobs ({c['ran']} run now, {c['skipped']} already done, "
                    f"{c['failed']} failed, {c['unavailable_cells']} cells unavailable), "
                    f"{c['measurements']} measurements ({c['measured']} run now); "
                    f"{time.time() - t:.0f} s now; stored wall time of its done jobs "
                    f"{c.get('stored_wall_s', 0.0):.0f} s; cells shown missing: "
                    f"{out.markdown.count('| ' + R.MISSING)}")
            print(f"leaderboard: {line} -> {md_path}", file=sys.stderr, flush=True)
            outs.append(out)
            log.append(line)
            if c.get("stopped"):
                print(f"leaderboard: stopped by {c['stopped']}: the running jobs "
                      f"checkpointed; no further table runs; give the same command again "
                      f"to resume", file=sys.stderr)
                return EXIT_INTERRUPTED
    finally:
        if locked:
            lock.release()
        mstore.close()
        store.close()
    if lb:
        write_leaderboard(lb, outs, a, seeds, log, time.time() - t0, argv, overrides=overrides,
                          commit=commit, versions=versions)
        print(f"leaderboard: wrote {lb}", file=sys.stderr)
    return EXIT_FAILED if failed else 0


def write_leaderboard(path: str, outs, a, seeds, log, wall_s: float, argv, *, overrides=(),
                      commit: str = "unknown", versions=None) -> None:
    """Write this budget's section of ``path``, keeping the other budgets' sections."""
    cmd = "python -m leaderboard " + " ".join(argv if argv is not None else sys.argv[1:])
    what = ("trained agents" if a.budget == "cpu" else
            "pipeline check, untrained agents" if a.budget == "smoke" else "the paper's budget")
    parts = [f"## Budget `{a.budget}` — {what}", "",
             banner(a.budget, a.tasks, seeds, a.render_only, overrides=overrides,
                    commit=commit, versions=versions),
             "### How to regenerate", "",
             "This section (exactly as committed; it imports the committed results of "
             "`results/` first and runs only the jobs missing from them — `--no-run` "
             "renders what is there):", "", "```", cmd, "```", ""]
    if a.budget == "smoke":
        parts += ["Other budgets: `python -m leaderboard gap --budget cpu` (trained agents; "
                  "a job is at most 2 h of one core, see BENCHMARK.md, \"Budgets\"), and the "
                  "paper's tables at the paper budget (supplementary Table 7) on a Ray cluster:",
                  "", "```", "ray start --head   # or an existing cluster",
                  "python -m leaderboard all --budget paper --results "
                  "runs/results-paper.sqlite --backend ray --ray-address auto", "```", ""]
    parts += ["### This run", "",
              "Per table: its jobs, how many this invocation ran and how many were already "
              "done (skipped), and the stored wall time of its done jobs (what computing "
              "them took, summed over jobs; shared jobs count in every table using them).",
              ""]
    parts += [f"- {line}" for line in log]
    parts += [f"- total wall time of this invocation: {wall_s:.0f} s", ""]
    for out in outs:
        parts += [with_figures(out, path), ""]
    sections = read_sections(path)
    sections[a.budget] = "\n".join(parts)
    order = [b for b in SECTION_ORDER if b in sections] + sorted(set(sections) -
                                                                 set(SECTION_ORDER))
    head = ["# Leaderboard", "",
            "<!-- generated by `python -m leaderboard` (leaderboard/): each budget's section "
            "by the command it shows; do not edit -->", "",
            "Sections: " + ", ".join(f"[`{b}`](#budget-{b}--"
                                     f"{_anchor(sections[b])})" for b in order) + ".", ""]
    body = [f"<!-- leaderboard:{b}:begin -->\n{sections[b].strip()}\n<!-- leaderboard:{b}:end -->"
            for b in order]
    with open(path, "w") as f:
        f.write("\n".join(head) + "\n" + "\n\n".join(body) + "\n")


def _anchor(section: str) -> str:
    """GitHub's anchor of the section's heading, after '#budget-<name>--'."""
    import re
    title = section.splitlines()[0].split("—", 1)[-1].strip().lower()
    return re.sub(r"[^a-z0-9 -]", "", title).replace(" ", "-")


def read_sections(path: str) -> dict[str, str]:
    """The budget sections of an existing leaderboard file. A file from before sections
    (no markers) is one section: its banner's budget's, so nothing of it is lost."""
    import re
    if not os.path.exists(path):
        return {}
    text = open(path).read()
    found = {m.group(1): m.group(2) for m in re.finditer(
        r"<!-- leaderboard:(\w+):begin -->\n(.*?)\n<!-- leaderboard:\1:end -->", text, re.S)}
    if found or not text.strip():
        return found
    budget = re.search(r"Budget `(\w+)`", text)
    body = re.sub(r"\A# Leaderboard\s*\n(<!--.*?-->\s*\n)?", "", text, flags=re.S)
    name = budget.group(1) if budget else "previous"
    return {name: f"## Budget `{name}` — as generated before sections\n\n{body.strip()}"}


if __name__ == "__main__":
    sys.exit(main())
