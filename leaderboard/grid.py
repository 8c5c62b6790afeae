"""A table's job grid -> evaluator jobs; run only the missing ones; read the results.

Two kinds of work feed the tables:

- **Evaluator jobs** (Tables 2, 5, 8, 9): a :class:`Cell` is one agent configuration on
  one env (agent, env, protocol, overrides); over the table's seeds it expands into
  :class:`ood_suite.evaluator.protocols.Job` s, keyed exactly as ``ood-eval`` keys them
  (agent, env, protocol, budget, seed, code version, config hash — overrides such as
  ``tau=0.2`` change the config hash, so each value is its own job). They run through
  the evaluator's own driver (:func:`ood_suite.evaluator.driver.run_grid`, local
  process pool or Ray), which skips every job whose row is ``done``.
- **Measurement jobs** (Tables 10, 11): not a return but a measurement (prediction MSE,
  step time, peak memory). A :class:`Measurement` names a function ``module:function``
  and a config; its key is (table, name, budget, seed, code version, config hash) and its
  row lives in a sibling table ``leaderboard_measurements`` of the same SQLite results
  file, with the same status values and the same resume rule (done rows are skipped).

A cell or measurement that cannot be resolved (its agent is not installed, or does not
accept an override) is *unavailable*: it keeps the reason and its cells render as
missing with that reason — never as a number.
"""
from __future__ import annotations

import json
import multiprocessing as mp
import os
import queue
import socket
import sqlite3
import time
import traceback
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Mapping, Sequence

from ood_suite.evaluator import protocols as P, set_process_env
from ood_suite.evaluator import registry
from ood_suite.evaluator.store import MEASUREMENT_KEY, MEASUREMENT_SCHEMA, ResultsStore

#: bump when a measurement function changes what it computes (part of its code version)
LEADERBOARD_VERSION = "1"

#: training seeds per budget when the command line gives none (Table 5 says 5 seeds)
DEFAULT_SEEDS = {"smoke": [0, 1], "cpu": [0, 1, 2], "paper": [0, 1, 2, 3, 4]}

@dataclass(frozen=True)
class Cell:
    """One agent configuration on one env: a table cell once aggregated over seeds."""
    row: str
    col: str
    agent: str
    env: str
    protocol: str | None = None                 # None: the agent's default protocol
    overrides: tuple[tuple[str, Any], ...] = ()
    seeds: tuple[int, ...] | None = None        # None: the table's seeds


@dataclass
class ResolvedCell:
    cell: Cell
    jobs: list = field(default_factory=list)    # one Job per seed (empty if unavailable)
    reason: str | None = None                   # why it cannot run (agent missing, ...)
    protocol: str | None = None


_CLASS_CACHE: dict[str, Any] = {}


def agent_class(name: str):
    """The agent class, or raise registry.AgentNotFound (cached per process)."""
    if name not in _CLASS_CACHE:
        _CLASS_CACHE[name] = registry.load(name)
    return _CLASS_CACHE[name]


def agent_unavailable(name: str) -> str | None:
    """None when ``name`` loads; else the reason (for 'missing' cells)."""
    try:
        agent_class(name)
        return None
    except registry.AgentNotFound as e:
        return f"agent {name!r} is not available ({e})"


def resolve_cells(cells: Iterable[Cell], budget: str, seeds: Sequence[int],
                  overrides: Sequence[tuple[str, Any]] = ()) -> list[ResolvedCell]:
    """Expand each cell over ``seeds`` into evaluator jobs (``overrides``: --set, for all)."""
    out = []
    for cell in cells:
        why = agent_unavailable(cell.agent)
        if why:
            out.append(ResolvedCell(cell, reason=why))
            continue
        cls = agent_class(cell.agent)
        proto = cell.protocol or getattr(cls, "default_protocol", "zeroshot-a")
        try:
            jobs = [P.resolve(P.JobRequest(cell.agent, cell.env, proto, budget, int(s),
                                        tuple(overrides) + tuple(cell.overrides)), cls)
                    for s in (seeds if cell.seeds is None else cell.seeds)]
        except P.ConfigError as e:
            out.append(ResolvedCell(cell, reason=f"cannot configure {cell.agent}: {e}",
                                    protocol=proto))
            continue
        out.append(ResolvedCell(cell, jobs, None, P.canonical_protocol(proto)))
    return out


def all_jobs(resolved: Iterable[ResolvedCell]) -> list:
    seen, out = set(), []
    for rc in resolved:
        for j in rc.jobs:
            if j.key not in seen:
                seen.add(j.key)
                out.append(j)
    return out


def missing_jobs(resolved: Iterable[ResolvedCell], store: ResultsStore) -> list:
    """The jobs whose row is not ``done`` (what a run would compute)."""
    out = []
    for j in all_jobs(resolved):
        row = store.get(j.key)
        if row is None or row["status"] != "done":
            out.append(j)
    return out


def make_backend(name: str = "local", workers: int | None = None,
                 ray_address: str | None = None, runs_dir: str = "runs",
                 tensorboard: bool = False):
    from ood_suite.evaluator import backends
    opts = {"runs_dir": runs_dir, "resume": True, "tensorboard": tensorboard,
            "stage_cache": True}
    return backends.make_backend(name, workers, ray_address, opts)


def run_missing(resolved: Sequence[ResolvedCell], store: ResultsStore, backend=None, *,
                runs_dir: str = "runs", progress: bool = False,
                backend_name: str = "local", workers: int | None = None,
                ray_address: str | None = None) -> dict[str, int]:
    """Run every job of the grid that is not done; returns counts (ran, skipped, failed).

    ``backend`` may be injected (tests); otherwise one is made from ``backend_name``.
    Nothing is started (not even Ray) when every job is done.
    """
    from ood_suite.evaluator import driver
    jobs = all_jobs(resolved)
    todo = missing_jobs(resolved, store)
    if not todo:
        return {"jobs": len(jobs), "ran": 0, "skipped": len(jobs), "failed": 0}
    if backend is None:
        backend = make_backend(backend_name, workers, ray_address, runs_dir)
    out = driver.run_grid(jobs, store, backend, progress=progress, runs_dir=runs_dir)
    return {"jobs": len(jobs), "ran": len(out["done"]) + len(out["failed"]),
            "skipped": len(out["skipped"]), "failed": len(out["failed"]),
            "stopped": out.get("stop_reason")}


@dataclass
class CellResult:
    resolved: ResolvedCell
    values: list                    # per seed: the score, or None (not done / no metric)
    statuses: list                  # per seed: 'done', 'failed', 'running' or 'missing'
    errors: list = field(default_factory=list)

    @property
    def done_values(self) -> list[float]:
        return [v for v in self.values if v is not None]


def read_cell(store: ResultsStore, rc: ResolvedCell,
              score: Callable[[str, Mapping[str, Any]], float | None]) -> CellResult:
    values, statuses, errors = [], [], []
    for j in rc.jobs:
        row = store.get(j.key)
        if row is None:
            values.append(None)
            statuses.append("missing")
            continue
        statuses.append(row["status"])
        if row["status"] == "done":
            values.append(score(rc.cell.env, row))
        else:
            values.append(None)
            if row["status"] == "failed" and row.get("error"):
                errors.append(str(row["error"]).strip().splitlines()[-1][:160])
    return CellResult(rc, values, statuses, errors)


# -- measurement jobs --------------------------------------------------------------------


@dataclass(frozen=True)
class Measurement:
    """A measurement job: ``func(config) -> dict`` (JSON-able), run in a fresh process."""
    table: str
    name: str
    func: str                                  # "module:function"
    budget: str
    seed: int = 0
    config: Mapping[str, Any] = field(default_factory=dict)
    requires: tuple[str, ...] = ()             # agents that must be installed
    blocked: str | None = None                 # another reason it cannot run yet
    #: passed to ``func`` with ``config`` but not hashed (paths: a moved checkout keeps
    #: its done measurements)
    runtime: Mapping[str, Any] = field(default_factory=dict)

    def unavailable(self) -> str | None:
        if self.blocked:
            return self.blocked
        for a in self.requires:
            why = agent_unavailable(a)
            if why:
                return why
        return None

    @property
    def code_version(self) -> str:
        parts = [f"leaderboard {LEADERBOARD_VERSION}"]
        for a in self.requires:
            parts.append(P.code_version(agent_class(a)))
        return "; ".join(parts)

    @property
    def config_hash(self) -> str:
        return P.digest({"func": self.func, "config": dict(self.config),
                         "requires": list(self.requires)})

    @property
    def key(self) -> tuple:
        return (self.table, self.name, self.budget, int(self.seed), self.code_version,
                self.config_hash)

    @property
    def run_config(self) -> dict[str, Any]:
        """What ``func`` gets: ``config`` and ``runtime``."""
        return {**self.config, **self.runtime}


class MeasurementStore:
    """The ``leaderboard_measurements`` table beside the evaluator's ``jobs`` table (its
    schema and key: the evaluator store's MEASUREMENT_SCHEMA, MEASUREMENT_KEY)."""

    def __init__(self, results: ResultsStore):
        self.path = results.path
        self.db = sqlite3.connect(results.path, timeout=30.0, isolation_level=None)
        self.db.row_factory = sqlite3.Row
        self.db.execute("PRAGMA busy_timeout = 30000")
        self.db.executescript(MEASUREMENT_SCHEMA)

    def close(self) -> None:
        self.db.close()

    def _where(self) -> str:
        return " AND ".join(f"{c} = ?" for c in MEASUREMENT_KEY)

    def get(self, key: Sequence[Any]) -> dict[str, Any] | None:
        row = self.db.execute(f"SELECT * FROM leaderboard_measurements WHERE {self._where()}",
                              tuple(key)).fetchone()
        if row is None:
            return None
        d = dict(row)
        for c in ("result", "config"):
            if d.get(c):
                d[c] = json.loads(d[c])
        return d

    def mark_running(self, key: Sequence[Any], config: Mapping[str, Any]) -> None:
        now = time.time()
        self.db.execute(
            f"""INSERT INTO leaderboard_measurements ({', '.join(MEASUREMENT_KEY)}, status,
                    config, host, attempts, started_at)
                VALUES ({', '.join('?' * len(MEASUREMENT_KEY))}, 'running', ?, ?, 1, ?)
                ON CONFLICT ({', '.join(MEASUREMENT_KEY)}) DO UPDATE SET status = 'running',
                    error = NULL, attempts = attempts + 1, started_at = excluded.started_at,
                    finished_at = NULL""",
            (*key, json.dumps(dict(config), default=str), socket.gethostname(), now))

    def mark_done(self, key: Sequence[Any], result: Mapping[str, Any]) -> None:
        self.db.execute(f"""UPDATE leaderboard_measurements SET status = 'done', error = NULL,
                    result = ?, finished_at = ? WHERE {self._where()}""",
                        (json.dumps(dict(result), default=float), time.time(), *key))

    def mark_failed(self, key: Sequence[Any], error: str) -> None:
        self.db.execute(f"""UPDATE leaderboard_measurements SET status = 'failed', error = ?,
                    finished_at = ? WHERE {self._where()}""", (error, time.time(), *key))


def _call(func: str, config: Mapping[str, Any]) -> dict[str, Any]:
    import importlib
    mod, _, name = func.partition(":")
    return getattr(importlib.import_module(mod), name)(dict(config))


def _child(func: str, config: dict, q) -> None:
    set_process_env()
    try:
        q.put(("result", _call(func, config)))
    except BaseException:
        q.put(("error", traceback.format_exc()))


def run_in_fresh_process(func: str, config: Mapping[str, Any]) -> dict[str, Any]:
    """Run ``func(config)`` in a new ``spawn`` process (clean memory accounting)."""
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_child, args=(func, dict(config), q), daemon=False)
    p.start()
    try:
        while True:   # a child killed by the OOM killer or a signal puts nothing: notice it
            try:
                kind, payload = q.get(timeout=5.0)
                break
            except queue.Empty:
                if not p.is_alive() and q.empty():
                    raise RuntimeError(f"{func} died (exit code {p.exitcode}) before "
                                       f"returning a result") from None
    finally:
        p.join()
    if kind == "error":
        raise RuntimeError(payload)
    return payload


def run_measurements(measurements: Sequence[Measurement], mstore: MeasurementStore, *,
                     executor: Callable[[str, Mapping[str, Any]], dict] | None = None,
                     force: bool = False) -> dict[str, int]:
    """Run the measurements whose row is not done (unavailable ones are not run)."""
    executor = executor or run_in_fresh_process
    ran = skipped = failed = unavailable = 0
    for m in measurements:
        if m.unavailable():
            unavailable += 1
            continue
        row = mstore.get(m.key)
        if row is not None and row["status"] == "done" and not force:
            skipped += 1
            continue
        mstore.mark_running(m.key, m.run_config)
        ran += 1
        try:
            mstore.mark_done(m.key, executor(m.func, m.run_config))
        except Exception as e:
            failed += 1
            mstore.mark_failed(m.key, str(e))
    return {"jobs": len(measurements), "ran": ran, "skipped": skipped, "failed": failed,
            "unavailable": unavailable}
