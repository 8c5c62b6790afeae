"""Committed results: done jobs as JSON lines in the repository, merged with local stores.

A results store (``runs/*.sqlite``) is local state: it lives as long as the machine. The
archive is data kept with the code — ``results/<budget>/<agent>.jsonl``, one line per done
job with its full key, its metrics and per-phase summaries, its resolved config, the
library versions that ran it and the command that made it (without the options that
name this machine's files) — so results made on other
machines and days combine with the local ones:

- ``ood-eval results --export`` adds a store's done jobs to the archive, ``ood-eval run
  --export`` each job as soon as it is done;
- ``ood-eval run`` and ``python -m leaderboard`` first import the archive into their
  store, so a job done anywhere is skipped (the key decides), and ``ood-eval results``
  shows the archive beside the store.

A row's key is derived from what it holds (its config, stages and agent), not taken as
written: reading re-keys it with the evaluator's current rule (:func:`rekeyed`), so a
change of that rule never strands a committed result.

One key, one value: a key met twice with equal values is one row; met with different
values (a job recomputed elsewhere, which float arithmetic need not reproduce bit for
bit) it is a :class:`Conflict` — reported, never silently resolved. The row already
held (in the archive when exporting, in the store when importing) is the one kept.

Files are sorted by key and written whole (to a temporary file, then renamed), so an
export is a reviewable diff and an interrupted export leaves the old file.
"""
from __future__ import annotations

import json
import math
import os
import shlex
from dataclasses import dataclass
from typing import Any, Iterable, Mapping

from ood_suite.evaluator.store import KEY_COLUMNS, StoreError

#: the archive's folder, relative to the working directory; $OOD_RESULTS_ARCHIVE moves it
DEFAULT_DIR = os.environ.get("OOD_RESULTS_ARCHIVE", "results")

#: what an archived row holds (no machine-local fields: no job dir, no host)
ROW_FIELDS = (*KEY_COLUMNS, "status", "return_mean", "return_std", "success_rate",
              "episodes", "env_steps", "updates", "wall_s", "metrics", "phases", "config",
              "versions", "finished_at", "command")
#: what two rows of one key must agree on to be the same result
VALUE_FIELDS = ("return_mean", "return_std", "success_rate", "episodes", "env_steps",
                "updates", "metrics")


class ArchiveError(StoreError):
    """A malformed archive file (the CLI prints it and exits with code 2)."""


@dataclass(frozen=True)
class Conflict:
    key: tuple
    kept: Mapping[str, Any]      # the row that stays
    other: Mapping[str, Any]     # the row with the same key and another value
    where: str                   # where ``other`` came from

    def describe(self) -> str:
        agent, env, protocol, budget, seed = self.key[:5]
        def val(r):
            return r.get("return_mean") if r.get("return_mean") is not None \
                else r.get("success_rate")
        return (f"{agent} {env} {protocol} {budget} seed {seed} "
                f"({self.key[5]}; config {self.key[6][:8]}): kept {val(self.kept)!r}, "
                f"{self.where} has {val(self.other)!r}")


def key_of(row: Mapping[str, Any]) -> tuple:
    return tuple(row[c] for c in KEY_COLUMNS)


def finite(obj: Any) -> Any:
    """``obj`` with every non-finite float as None: the archive is strict JSON (a NaN
    loss in a phase summary would make the file unreadable to jq, pandas or JS)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite(v) for v in obj]
    return obj


def same_result(a: Mapping[str, Any], b: Mapping[str, Any]) -> bool:
    return all(finite(a.get(f)) == finite(b.get(f)) for f in VALUE_FIELDS)


#: command-line options whose values are this machine's places, not part of a result
_LOCAL_OPTIONS = ("--results", "--runs-dir", "--archive", "--ray-address", "--out-dir",
                  "--leaderboard")


def portable_command(command: str | None) -> str | None:
    """``command`` without the options that name this machine's files (the store, the
    runs dir, the archive, the cluster): what to type elsewhere to make the same jobs."""
    if not command:
        return command
    words, out, skip = shlex.split(command), [], False
    for w in words:
        if skip:
            skip = False
            continue
        if w in _LOCAL_OPTIONS:
            skip = True
            continue
        if w.split("=", 1)[0] in _LOCAL_OPTIONS:
            continue
        out.append(w)
    return shlex.join(out)


def _absolute_paths(obj: Any, where: str = "") -> list[str]:
    if isinstance(obj, str):
        return [f"{where}={obj!r}"] if os.path.isabs(obj) and len(obj) > 1 else []
    if isinstance(obj, Mapping):
        return [p for k, v in obj.items() for p in _absolute_paths(v, f"{where}.{k}")]
    if isinstance(obj, (list, tuple)):
        return [p for i, v in enumerate(obj) for p in _absolute_paths(v, f"{where}[{i}]")]
    return []


def check_portable(job: Mapping[str, Any], config: Any, command: str | None,
                   metrics: Any = None) -> None:
    """ArchiveError if what the archive would keep of ``job`` (an agent, env, seed) names
    a file of this machine: the archive is read on other machines."""
    words = [w.split("=", 1)[-1] for w in shlex.split(portable_command(command) or "")]
    bad = _absolute_paths({"config": config, "metrics": metrics, "command": words})
    if bad:
        raise ArchiveError(f"{job['agent']} {job['env']} seed {job['seed']}: refusing "
                           f"to archive this machine's absolute path(s) "
                           f"{', '.join(bad[:3])} — rerun with relative paths")


def archived(row: Mapping[str, Any], command: str | None = None) -> dict[str, Any]:
    """A store row as the archive keeps it: the row's own recorded command, else
    ``command``."""
    out = {f: row.get(f) for f in ROW_FIELDS}
    recorded = (row.get("config") or {}).get("command") if isinstance(row.get("config"),
                                                                      Mapping) else None
    out["command"] = portable_command(row.get("command") or recorded or command)
    if isinstance(out["config"], Mapping):
        out["config"] = {k: v for k, v in out["config"].items() if k != "command"}
    return finite(rekeyed(out))     # a store written under an older key rule exports as now


def path_for(directory: str, row: Mapping[str, Any]) -> str:
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in row["agent"])
    return os.path.join(directory, str(row["budget"]), f"{safe}.jsonl")


def _files(directory: str) -> list[str]:
    """The archive's files: ``<budget>/*.jsonl`` for the known budgets (other files in
    the folder, e.g. a JSONL dump of a store, are not the archive's)."""
    from ood_suite.evaluator.budgets import BUDGETS
    out = []
    for budget in BUDGETS:
        d = os.path.join(directory, budget)
        if os.path.isdir(d):
            out += [os.path.join(d, n) for n in os.listdir(d) if n.endswith(".jsonl")]
    return sorted(out)


def _read_file(path: str) -> list[dict[str, Any]]:
    rows = []
    with open(path) as f:
        for n, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except ValueError as e:
                raise ArchiveError(f"{path}:{n}: not a JSON line ({e})") from None
            missing = [c for c in (*KEY_COLUMNS, "status") if c not in row] \
                if isinstance(row, dict) else list(KEY_COLUMNS)
            if missing:
                raise ArchiveError(f"{path}:{n}: not an archived result (missing "
                                   f"{', '.join(missing)})")
            if row["status"] != "done":
                raise ArchiveError(f"{path}:{n}: status {row['status']!r}; the archive "
                                   f"holds done jobs only")
            rows.append(rekeyed(row))
    return rows


def rekeyed(row: dict[str, Any]) -> dict[str, Any]:
    """``row`` with the config hash the current key rule gives what it holds; as stored
    where the row lacks the job's config or its agent cannot be loaded here."""
    from ood_suite.evaluator import protocols, registry
    job = row.get("config")
    if not isinstance(job, Mapping) or not all(k in job for k in ("config", "stages",
                                                                    "agent_target")):
        return row
    try:
        cls = registry.load(job["agent_target"])
        chash = protocols.config_hash(cls, row["budget"], job["config"], job["stages"],
                                      job["agent_target"])
    except (registry.AgentNotFound, ValueError):     # ConfigError is a ValueError
        return row
    return {**row, "config_hash": chash, "config": {**job, "config_hash": chash}}


def read(directory: str = DEFAULT_DIR) -> tuple[list[dict[str, Any]], list[Conflict]]:
    """Every archived row (one per key) and the conflicts between files; no directory
    is an empty archive."""
    if not os.path.isdir(directory):
        return [], []
    rows: dict[tuple, dict] = {}
    conflicts = []
    for path in _files(directory):
        for row in _read_file(path):
            k = key_of(row)
            if k not in rows:
                rows[k] = row
            elif not same_result(rows[k], row):
                conflicts.append(Conflict(k, rows[k], row, path))
    return list(rows.values()), conflicts


def merge(held: Iterable[Mapping[str, Any]], incoming: Iterable[Mapping[str, Any]],
          where: str) -> tuple[list[dict[str, Any]], list[Conflict]]:
    """``held`` with the rows of ``incoming`` it lacks; a done row of ``held`` wins over an
    incoming one with another value (a conflict), an incoming done row fills a key that
    ``held`` has only as running or failed."""
    out = {key_of(r): dict(r) for r in held}
    conflicts = []
    for row in incoming:
        k = key_of(row)
        mine = out.get(k)
        if mine is None or mine.get("status") != "done":
            out[k] = dict(row)
        elif not same_result(mine, row):
            conflicts.append(Conflict(k, mine, row, where))
    return list(out.values()), conflicts


@dataclass
class ExportReport:
    added: int
    unchanged: int
    conflicts: list[Conflict]
    files: list[str]


def export(rows: Iterable[Mapping[str, Any]], directory: str = DEFAULT_DIR,
           command: str | None = None) -> ExportReport:
    """Add the done rows of ``rows`` to the archive in ``directory`` (under a lock, so
    concurrent exports lose nothing). A row holding an absolute path (e.g.
    ``--set weights=/home/...``) is refused: the archive is read on other machines."""
    from ood_suite.evaluator.checkpoint import FileLock
    done = [archived(r, command) for r in rows if r.get("status") == "done"]
    for row in done:
        check_portable(row, row["config"], row["command"], row["metrics"])
    lock = FileLock(os.path.join(directory, ".lock"))
    lock.acquire()
    try:
        return _export(done, directory)
    finally:
        lock.release()


def _export(done: list[dict[str, Any]], directory: str) -> ExportReport:
    by_file: dict[str, list[dict]] = {}
    for row in done:
        by_file.setdefault(path_for(directory, row), []).append(row)
    added = unchanged = 0
    conflicts: list[Conflict] = []
    for path, new in sorted(by_file.items()):
        old = _read_file(path) if os.path.exists(path) else []
        merged, clash = merge(old, new, "the store")
        conflicts += clash
        old_keys = {key_of(r) for r in old}
        fresh = sum(1 for r in new if key_of(r) not in old_keys)
        added += fresh
        unchanged += len(new) - fresh - len(clash)
        if fresh:
            _write(path, merged)
    return ExportReport(added, unchanged, conflicts, sorted(by_file))


def _write(path: str, rows: list[dict[str, Any]]) -> None:
    os.makedirs(os.path.dirname(path), exist_ok=True)
    rows = sorted(rows, key=lambda r: json.dumps(key_of(r)))
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w") as f:
        for r in rows:
            f.write(json.dumps(finite(r), sort_keys=True, default=float, allow_nan=False)
                    + "\n")
    os.replace(tmp, path)


def import_into(store, directory: str = DEFAULT_DIR) -> tuple[int, list[Conflict]]:
    """Insert the archive's rows that ``store`` does not hold as done; returns how many
    were inserted and the conflicts (archive and store disagree, or two files do)."""
    rows, conflicts = read(directory)
    inserted = 0
    for row in rows:
        mine = store.get(key_of(row))
        if mine is not None and mine["status"] == "done":
            if not same_result(mine, row):
                conflicts.append(Conflict(key_of(row), mine, row, directory))
            continue
        store.put_done(row)
        inserted += 1
    return inserted, conflicts


def conflict_lines(conflicts: list[Conflict]) -> list[str]:
    """What to tell the user about ``conflicts``: one line each, then what to do."""
    if not conflicts:
        return []
    return ([f"conflicting results for one job key — {c.describe()}" for c in conflicts]
            + [f"{len(conflicts)} conflicting result(s): the same job computed twice with "
               f"different values; the first one was kept — delete the wrong one from the "
               f"archive or the store"])


def import_reported(store, directory: str, say) -> None:
    """:func:`import_into`, telling ``say`` (a one-line printer) what it imported and
    every conflict it met."""
    n, conflicts = import_into(store, directory)
    if n:
        say(f"{n} done job(s) imported from the archive {directory}/")
    for line in conflict_lines(conflicts):
        say(line)
