"""``ood-eval``: run agents through the benchmark's protocols and show the results.

    ood-eval --agent random --env OOD/ReacherHard-UnseenView-v0 --budget smoke --seeds 0 1 2
    ood-eval --agent dreamsac --suite reacherhard --protocol zeroshot-a fewshot-b --budget cpu
    ood-eval agents                      # installed agents
    ood-eval results --csv out.csv       # the stored results as a table, and exports
    ood-eval results --export            # add the done jobs to the committed results/
    ood-eval run ... --export            # add each job to results/ as soon as it is done
    ood-eval budgets | protocols | suites

Exit codes: ``EXIT_CODES`` below (``ood-eval --help`` lists them).
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys
from typing import Sequence

from ood_suite.evaluator.store import DEFAULT_RESULTS

EXIT_FAILED, EXIT_USAGE, EXIT_INTERRUPTED = 1, 2, 130
EXIT_CODES = (
    (0, "every job done (now or before)"),
    (EXIT_FAILED, "some job failed (the others ran); an archive conflict (results --export; "
                  "run --export: a done job not archived)"),
    (EXIT_USAGE, "bad input: unknown agent, env, budget, protocol, setting or flag; an "
                 "unusable results file; another ood-eval writing it"),
    (EXIT_INTERRUPTED, "stopped (Ctrl-C, SIGTERM): running jobs checkpointed; the same "
                       "command resumes"),
)
SUBCOMMANDS = ("run", "agents", "results", "budgets", "protocols", "suites")


class UsageError(Exception):
    """Bad input: printed as one line, exit code 2."""


class Parser(argparse.ArgumentParser):
    """argparse whose errors are UsageError (one line, exit code 2; the leaderboard too)."""
    def error(self, message: str) -> None:  # one line, exit code 2
        raise UsageError(f"{message} (see {self.prog} --help)")


def _exit_codes() -> str:
    import textwrap
    return "exit codes:\n" + "\n".join(
        textwrap.fill(what, 88, initial_indent=f"  {code:<5}", subsequent_indent=" " * 7)
        for code, what in EXIT_CODES)


def _parser() -> argparse.ArgumentParser:
    fmt = argparse.RawDescriptionHelpFormatter   # keeps the exit codes' lines
    p = Parser(prog="ood-eval", description="Run agents through the OOD suite's protocols "
                "and store every result (BENCHMARK.md, 'Protocols').", epilog=_exit_codes(),
                formatter_class=fmt)
    sub = p.add_subparsers(dest="cmd", parser_class=Parser)

    r = sub.add_parser("run", help="run a grid of jobs (the default subcommand)",
                       epilog=_exit_codes(), formatter_class=fmt)
    r.add_argument("--agent", nargs="+", required=True, metavar="NAME",
                   help="registered agent name(s) (`ood-eval agents`) or module:Class")
    r.add_argument("--env", nargs="+", default=[], metavar="ID", help="target env ID(s)")
    r.add_argument("--suite", nargs="+", default=[], metavar="NAME",
                   help="named grid(s) of envs and seeds (`ood-eval suites`)")
    r.add_argument("--protocol", nargs="+", default=None, metavar="P",
                   help="protocol(s) (`ood-eval protocols`); default: each agent's own")
    r.add_argument("--budget", default="smoke", help="smoke | cpu | paper (default smoke)")
    r.add_argument("--seeds", nargs="+", type=int, default=None, metavar="S",
                   help="training seeds (default: the suite's, else 0)")
    r.add_argument("--set", action="extend", nargs="+", default=[], metavar="KEY=VALUE",
                   help="override a budget field or agent setting (repeatable)")
    r.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="local: processes on this machine; ray: one Ray task per job, "
                        "asking for num_envs CPUs (on several nodes, --runs-dir must be "
                        "a shared filesystem at the same path on every node)")
    r.add_argument("--ray-address", default=None,
                   help="Ray cluster address (default: start a local instance)")
    r.add_argument("--retries", type=int, default=1,
                   help="times a job whose worker process died (native crash) is started "
                        "again from its last checkpoint (default 1)")
    r.add_argument("--workers", type=int, default=None,
                   help="concurrent jobs (local: processes, default 1, 0 = in this process; "
                        "ray: default all the cluster's CPUs)")
    r.add_argument("--gpus-per-job", type=float, default=None, metavar="G",
                   help="ray: GPUs each task asks for (fractional shares one, e.g. 0.5; "
                        "default 1 on a cluster with GPUs, else 0); local: 0 hides the "
                        "GPUs, otherwise each worker sees one of the visible GPUs, "
                        "round-robin")
    r.add_argument("--results", default=DEFAULT_RESULTS,
                   help=f"results database (default {DEFAULT_RESULTS})")
    r.add_argument("--runs-dir", default=None,
                   help="checkpoints, logs and TensorBoard (default: beside --results)")
    _archive_args(r, "jobs done in it are imported into --results first and skipped")
    r.add_argument("--export", action="store_true",
                   help="add each job to the archive as soon as it is done (as `results "
                        "--export` would), so a finished result outlives this machine's "
                        "store; commit the archive's files")
    r.add_argument("--no-resume", action="store_true",
                   help="start unfinished jobs over: their checkpoints are deleted (done "
                        "jobs are still skipped; learning phases are still taken from the "
                        "stage cache unless --no-stage-cache)")
    r.add_argument("--force", action="store_true",
                   help="recompute every job from scratch, done ones included: checkpoints "
                        "are deleted and the stage cache is neither read nor written "
                        "(implies --no-resume and --no-stage-cache)")
    r.add_argument("--no-stage-cache", action="store_true",
                   help="do not share identical phases (e.g. a pretraining) between jobs")
    r.add_argument("--no-tensorboard", action="store_true")
    r.add_argument("--no-progress", action="store_true",
                   help="no progress bar (also off when stderr is not a terminal)")

    sub.add_parser("agents", help="list the installed agents")

    s = sub.add_parser("results", help="print stored results; export CSV / JSONL; add "
                                       "done jobs to the committed archive")
    s.add_argument("--results", default=DEFAULT_RESULTS)
    _archive_args(s, "its rows are shown beside --results'")
    s.add_argument("--export", nargs="?", const=True, default=None, metavar="DIR",
                   help="add the done jobs of --results (after the filters) to the archive "
                        "(default the --archive folder); exit 1 if a job is archived with "
                        "another value")
    s.add_argument("--command", default=None,
                   help="with --export: the command recorded for jobs whose row has none "
                        "(jobs run before ood-eval recorded its command line)")
    s.add_argument("--csv", metavar="PATH", help="write the rows as CSV ('-' = stdout)")
    s.add_argument("--jsonl", metavar="PATH", help="write the rows as JSONL ('-' = stdout)")
    for col in ("agent", "env", "protocol", "budget", "status"):
        s.add_argument(f"--{col}", nargs="+", default=None)
    s.add_argument("--seeds", nargs="+", type=int, default=None)
    s.add_argument("--aggregate", action="store_true",
                   help="mean and sample std over seeds per agent, env, protocol, budget, "
                        "code version and config (config: the config hash's first 8 "
                        "characters; rows of other versions or --set values are not pooled)")

    sub.add_parser("budgets", help="print the budgets table")
    sub.add_parser("protocols", help="list the protocols")
    sub.add_parser("suites", help="list the named grids")
    return p


def _archive_args(p: argparse.ArgumentParser, what: str) -> None:
    from ood_suite.evaluator.archive import DEFAULT_DIR
    p.add_argument("--archive", default=DEFAULT_DIR, metavar="DIR",
                   help=f"the committed results (default {DEFAULT_DIR}/ of the working "
                        f"directory, if there): {what}")
    p.add_argument("--no-archive", action="store_true", help="ignore the archive")


# -- helpers ---------------------------------------------------------------------------
def command_line(prog: str, argv: Sequence[str]) -> str:
    """``prog`` (as typed, e.g. ``python -m leaderboard``) and its arguments, quoted."""
    import shlex
    return " ".join([prog, shlex.join(argv)]) if argv else prog


def report_conflicts(conflicts) -> None:
    from ood_suite.evaluator.archive import conflict_lines
    for line in conflict_lines(conflicts):
        _err(line)


def _err(msg: str) -> None:
    print(f"ood-eval: error: {msg}", file=sys.stderr, flush=True)


def check_env_id(env_id: str) -> None:
    """UsageError unless ``env_id`` is a registered Gymnasium ID."""
    import gymnasium as gym
    from ood_suite.catalog import split_module   # (importing it registers the suite's IDs)
    module, bare = split_module(env_id)
    if module is not None:
        try:
            importlib.import_module(module)
        except Exception as e:
            raise UsageError(f"unknown env {env_id!r}: cannot import {module!r} ({e})") from None
    try:
        gym.spec(bare)
    except Exception:
        import difflib
        near = difflib.get_close_matches(bare, list(gym.registry), n=3, cutoff=0.6)
        hint = f"; did you mean {', '.join(near)}?" if near else "; see `ood-suite list`"
        raise UsageError(f"unknown env {env_id!r}{hint}") from None


def check_env_kwargs(jobs: list) -> None:
    """UsageError naming the env and the kwarg unless every env of the grid accepts its
    kwargs: each distinct (env, kwargs) is made once and closed, before any job starts
    (a bad kwarg would otherwise fail every job inside gym.make)."""
    import json
    import gymnasium as gym
    from ood_suite.evaluator.vector_envs import env_kwargs_for
    seen = set()
    for job in jobs:
        for env_id in dict.fromkeys(s.env_id for s in job.stages):
            kwargs = env_kwargs_for(env_id, job.config, job.request.env_id)   # as the runner
            user = {k: v for k, v in kwargs.items() if k != "obs_mode"}
            if not user:    # only obs_mode, which resolve_config checked
                continue
            key = (env_id, json.dumps(kwargs, sort_keys=True, default=str))
            if key in seen:
                continue
            seen.add(key)
            try:
                gym.make(env_id, **kwargs).close()
            except (TypeError, ValueError) as e:   # what an env raises for a bad kwarg
                # gymnasium appends the call ("... was raised from the environment creator")
                why = str(e).split(" was raised from the environment creator")[0]
                why = " ".join(why.split())
                raise UsageError(f"env {env_id} refuses the kwargs {user}: {why}") from None


def run_options(a: argparse.Namespace, runs_dir: str) -> dict:
    """RunOptions fields of a run: --force recomputes from scratch, so it neither resumes a
    checkpoint (a done job keeps its final one: resuming would only re-evaluate it) nor
    reads the stage cache."""
    return {"runs_dir": runs_dir, "resume": not (a.no_resume or a.force),
            "tensorboard": not a.no_tensorboard,
            "stage_cache": not (a.no_stage_cache or a.force)}


def _print(text: str) -> None:
    sys.stdout.write(text if text.endswith("\n") else text + "\n")
    sys.stdout.flush()


# -- subcommands ---------------------------------------------------------------------
def cmd_agents(_: argparse.Namespace) -> int:
    from ood_suite.evaluator import registry, store
    infos = registry.describe()
    if not infos:
        _print("no agents installed (entry-point group ood_suite.agents)")
        return 0
    rows = [{"name": i.name, "target": i.target, "protocol": i.default_protocol,
             "description": i.summary} for i in infos]
    _print(store.format_table(rows, ("name", "target", "protocol", "description")))
    return 0


def cmd_budgets(_: argparse.Namespace) -> int:
    from ood_suite.evaluator import budgets
    _print(budgets.markdown_table())
    return 0


def cmd_protocols(_: argparse.Namespace) -> int:
    from ood_suite.evaluator import protocols, store
    rows = [{"protocol": p.name, "stages": " -> ".join(f"{ph}({w})" for ph, w in p.stages),
             "summary": p.summary} for p in protocols.PROTOCOLS.values()]
    rows += [{"protocol": a, "stages": f"= {t}", "summary": "alias"}
             for a, t in protocols.ALIASES.items()]
    _print(store.format_table(rows, ("protocol", "stages", "summary")))
    return 0


def cmd_suites(_: argparse.Namespace) -> int:
    from ood_suite.evaluator import store, suites
    rows = [{"suite": n, "envs": len(s["envs"]), "seeds": " ".join(map(str, s["seeds"])),
             "description": s["doc"]} for n, s in sorted(suites.all_suites().items())]
    _print(store.format_table(rows, ("suite", "envs", "seeds", "description")))
    return 0


def cmd_results(a: argparse.Namespace) -> int:
    from ood_suite.evaluator import archive as A, store as S
    filters = dict(agent=a.agent, env=a.env, protocol=a.protocol, budget=a.budget,
                   status=a.status, seed=a.seeds)
    rows, conflicts = [], []
    have_store = os.path.exists(a.results)
    if have_store or a.no_archive or not os.path.isdir(a.archive):
        db = S.ResultsStore(a.results, create=False, readonly=True)
        try:
            rows = db.rows(**filters)
        finally:
            db.close()
    if a.export:
        if a.csv or a.jsonl or a.aggregate or a.no_archive:
            raise UsageError("--export writes the archive only: give --csv, --jsonl, "
                             "--aggregate and --no-archive without it")
        if not have_store:
            raise UsageError(f"--export: no results file at {a.results}")
        out_dir = a.archive if a.export is True else a.export
        rep = A.export(rows, out_dir, a.command)
        print(f"ood-eval: archive {out_dir}: {rep.added} job(s) added, {rep.unchanged} "
              f"already there, {len(rep.conflicts)} conflicting "
              f"({', '.join(rep.files) or 'no done job'})", file=sys.stderr)
        report_conflicts(rep.conflicts)
        return EXIT_FAILED if rep.conflicts else 0
    if not a.no_archive:
        archived, conflicts = A.read(a.archive)
        wanted = [r for r in archived if _matches(r, filters)]
        rows, clash = A.merge(rows, wanted, a.archive)
        conflicts += clash
        rows.sort(key=lambda r: tuple(str(r[c]) for c in S.KEY_COLUMNS))
    for path, fmt in ((a.csv, S.to_csv), (a.jsonl, S.to_jsonl)):
        if path:
            text = fmt(rows)
            if path == "-":
                sys.stdout.write(text)
            else:
                with open(path, "w", newline="") as f:
                    f.write(text)
                print(f"ood-eval: wrote {len(rows)} rows to {path}", file=sys.stderr)
    report_conflicts(conflicts)
    if a.csv == "-" or a.jsonl == "-":
        return 0
    if a.aggregate:
        _print(S.format_table(S.aggregate(rows), S.AGGREGATE_COLUMNS))
    else:
        from ood_suite.evaluator.progress import job_progress
        shown = [dict(r, progress=job_progress(r.get("job_dir"), r.get("host")))
                 if r["status"] == "running" else r for r in rows]
        _print(S.format_table(shown) if rows else f"no results in {a.results}")
    return 0


def _matches(row, filters) -> bool:
    for col, want in filters.items():
        if want is not None and want != [] and row.get(col) not in (
                want if isinstance(want, (list, tuple)) else [want]):
            return False
    return True


def build_grid(a: argparse.Namespace) -> list:
    """Resolve the run arguments into jobs (UsageError on any bad input)."""
    from ood_suite.evaluator import budgets, protocols, registry, suites
    try:
        budgets.check_name(a.budget)
    except budgets.BudgetError as e:
        raise UsageError(str(e)) from None
    if a.workers is not None and a.workers < 0:
        raise UsageError(f"--workers {a.workers}: must be >= 0")
    if a.retries < 0:
        raise UsageError(f"--retries {a.retries}: must be >= 0")
    classes = {}
    for name in a.agent:
        try:
            classes[name] = registry.load(name)
        except registry.AgentNotFound as e:
            raise UsageError(str(e)) from None
    envs, seeds = list(a.env), None
    for name in a.suite:
        try:
            s = suites.suite(name)
        except KeyError as e:
            raise UsageError(str(e.args[0])) from None
        envs += [e for e in s["envs"] if e not in envs]
        seeds = seeds or list(s["seeds"])
    if not envs:
        raise UsageError("no env: give --env ID [ID ...] or --suite NAME")
    for env_id in envs:
        check_env_id(env_id)
    seeds = a.seeds if a.seeds is not None else (seeds or [0])
    if any(s < 0 for s in seeds):
        raise UsageError(f"--seeds {seeds}: seeds must be >= 0")
    try:
        overrides = protocols.parse_overrides(a.set)
        jobs = []
        for name, cls in classes.items():
            protos = a.protocol or [getattr(cls, "default_protocol", "zeroshot-a")]
            protos = [protocols.canonical_protocol(p) for p in protos]
            for env_id in envs:
                for proto in protos:
                    for seed in seeds:
                        request = protocols.JobRequest(name, env_id, proto, a.budget, int(seed),
                                                 overrides)
                        jobs.append(protocols.resolve(request, cls))
    except protocols.ConfigError as e:
        raise UsageError(str(e)) from None
    check_env_kwargs(jobs)
    return jobs


def cmd_run(a: argparse.Namespace) -> int:
    from ood_suite.evaluator import backends, driver, store as S
    from ood_suite.evaluator.checkpoint import FileLock
    if a.export and a.no_archive:
        raise UsageError("--export adds done jobs to the archive: give it without --no-archive")
    jobs = build_grid(a)
    if a.export:    # refused now, not after hours of computing a result it cannot keep
        from ood_suite.evaluator import archive as A
        for j in jobs:
            try:
                A.check_portable({"agent": j.request.agent, "env": j.request.env_id,
                                  "seed": j.request.seed}, j.config, a.command_line)
            except A.ArchiveError as e:
                raise UsageError(f"--export: {e}") from None
    # absolute: Ray tasks may run in another working directory
    runs_dir = os.path.abspath(a.runs_dir or os.path.dirname(os.path.abspath(a.results)))
    db = S.ResultsStore(a.results, command=a.command_line)
    lock = FileLock(os.path.abspath(a.results) + ".lock")
    if not lock.acquire(timeout=0):
        db.close()
        raise UsageError(f"another ood-eval is running on {a.results} (lock "
                         f"{a.results}.lock); wait for it or use another --results")
    try:
        if not a.no_archive:
            from ood_suite.evaluator import archive
            archive.import_reported(db, a.archive,
                                    lambda m: print(f"ood-eval: {m}", file=sys.stderr))
        opts = run_options(a, runs_dir)
        try:
            gpus = {} if a.gpus_per_job is None else {"gpus_per_job": a.gpus_per_job}
            backend = backends.make_backend(a.backend, a.workers, a.ray_address, opts, **gpus)
        except backends.BackendError as e:
            raise UsageError(str(e)) from None
        if a.export:    # the grid's jobs done before (here, without --export) go in too
            _export_done(db, jobs, a.archive)
        progress = (not a.no_progress) and sys.stderr.isatty()
        out = driver.run_grid(jobs, db, backend, force=a.force, progress=progress,
                              runs_dir=runs_dir, retries=a.retries,
                              on_done=_exporter(db, a.archive) if a.export else None)
        rows = [db.get(j.key) for j in jobs]
        db_rows = {j.key_str: r for j, r in zip(jobs, rows)}
        _print(S.format_table([r for r in rows if r is not None]))
    finally:
        lock.release()
        db.close()
    n_done, n_skip, n_fail = len(out["done"]), len(out["skipped"]), len(out["failed"])
    print(f"ood-eval: {n_done} done, {n_skip} already done (skipped), {n_fail} failed; "
          f"results in {a.results}", file=sys.stderr)
    if out["on_done_errors"]:
        _err(f"{len(out['on_done_errors'])} done job(s) not added to the archive "
             f"{a.archive}/ (above); they are in {a.results}: once the cause is fixed, "
             f"the same command with --export adds them (it runs nothing more for them)")
    if out.get("stop_reason"):
        rows = [db_rows.get(j.key_str) for j in out["failed"]]
        n_stopped = sum(1 for r in rows if r and "Interrupted: stopped by" in (r.get("error") or ""))
        _err(f"stopped by {out['stop_reason']}: {n_stopped} running job(s) stopped at a safe "
             f"point, {n_fail - n_stopped} failed otherwise, {len(out['not_started'])} not "
             f"started; give the same command again to resume")
        return EXIT_INTERRUPTED
    return EXIT_FAILED if n_fail or out["on_done_errors"] else 0


def _export_done(db, jobs, directory: str) -> None:
    """The grid's jobs the store already holds as done, into the archive (idempotent)."""
    from ood_suite.evaluator import archive as A
    rows = [r for r in (db.get(j.key) for j in jobs) if r and r["status"] == "done"]
    if not rows:
        return
    rep = A.export(rows, directory)
    if rep.added:   # (a conflict here was reported by the import, a moment ago)
        print(f"ood-eval: archive {directory}: {rep.added} job(s) done before added "
              f"({', '.join(rep.files)})", file=sys.stderr)


def _exporter(db, directory: str):
    """``run --export``'s per-job hook: the job's done row into the archive at once."""
    from ood_suite.evaluator import archive as A

    def export(job) -> str:
        rep = A.export([db.get(job.key)], directory)
        if rep.conflicts:
            raise A.ArchiveError("; ".join(A.conflict_lines(rep.conflicts)))
        what = "added to" if rep.added else "already in"
        return f"ood-eval: {job.request.agent} {job.request.env_id} seed " \
               f"{job.request.seed}: {what} the archive ({', '.join(rep.files)})"
    return export


COMMANDS = {"run": cmd_run, "agents": cmd_agents, "results": cmd_results,
            "budgets": cmd_budgets, "protocols": cmd_protocols, "suites": cmd_suites}


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in SUBCOMMANDS + ("-h", "--help"):
        argv = ["run"] + argv
    from ood_suite.evaluator import set_process_env
    set_process_env()
    from ood_suite.evaluator.store import StoreError
    try:
        a = _parser().parse_args(argv)
        a.command_line = command_line("ood-eval", argv)
        if a.cmd is None:
            _parser().print_help()
            return EXIT_USAGE
        return COMMANDS[a.cmd](a)
    except UsageError as e:
        _err(str(e))
        return EXIT_USAGE
    except StoreError as e:
        _err(str(e))
        return EXIT_USAGE
    except KeyboardInterrupt:
        _err("interrupted; unfinished jobs resume from their checkpoints on the next run")
        return EXIT_INTERRUPTED


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
