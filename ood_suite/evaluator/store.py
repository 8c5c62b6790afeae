"""The results store: one SQLite file (WAL), one row per job.

The key is (agent, env, protocol, budget, seed, code version, config hash) — UNIQUE in
the table. A row's status is ``running`` (started, or its driver died), ``done`` (with
metrics) or ``failed`` (with the error text). Only the driver writes (a single writer,
also with Ray); readers such as ``ood-eval results`` may read at any time (WAL).

Opening never creates over or repairs an existing file: a file that is not a results
database (not SQLite, damaged, empty, or from a newer schema) raises :class:`StoreError`
with the path and the reason, and is left untouched.
"""
from __future__ import annotations

import csv
import io
import json
import os
import socket
import sqlite3
import time
from typing import Any, Iterable, Mapping

SCHEMA_VERSION = 1
_MAGIC = b"SQLite format 3\x00"

#: the results file ood-eval and the leaderboard use unless given --results
DEFAULT_RESULTS = os.path.join("runs", "results.sqlite")

#: the end of every job key in a results file, and a job's state: the columns the jobs
#: table and the leaderboard's measurements table share
_KEY_TAIL = ("budget", "seed", "code_version", "config_hash")
_KEY_TAIL_AND_STATE = """
    budget        TEXT    NOT NULL,
    seed          INTEGER NOT NULL,
    code_version  TEXT    NOT NULL,
    config_hash   TEXT    NOT NULL,
    status        TEXT    NOT NULL CHECK (status IN ('running', 'done', 'failed')),
    error         TEXT,"""

KEY_COLUMNS = ("agent", "env", "protocol", *_KEY_TAIL)

_SCHEMA = f"""
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE jobs (
    id            INTEGER PRIMARY KEY,
    agent         TEXT    NOT NULL,
    env           TEXT    NOT NULL,
    protocol      TEXT    NOT NULL,{_KEY_TAIL_AND_STATE}
    return_mean   REAL,
    return_std    REAL,
    success_rate  REAL,
    episodes      INTEGER,
    env_steps     INTEGER,
    updates       INTEGER,
    wall_s        REAL,
    metrics       TEXT,      -- JSON: evaluation metrics (per-episode returns, seeds, ...)
    phases        TEXT,      -- JSON: per-phase summaries (steps, updates, timings)
    config        TEXT,      -- JSON: the resolved job (config, stages, overrides)
    versions      TEXT,      -- JSON: library versions of the worker that ran it
    job_dir       TEXT,
    host          TEXT,
    attempts      INTEGER NOT NULL DEFAULT 0,
    completions   INTEGER NOT NULL DEFAULT 0,
    created_at    REAL    NOT NULL,
    started_at    REAL,
    finished_at   REAL,
    UNIQUE ({', '.join(KEY_COLUMNS)})
);
CREATE INDEX jobs_status ON jobs (status);
"""

#: the leaderboard's measurement jobs (leaderboard.grid.MeasurementStore), in the same file
MEASUREMENT_KEY = ("tbl", "name", *_KEY_TAIL)
MEASUREMENT_SCHEMA = f"""
CREATE TABLE IF NOT EXISTS leaderboard_measurements (
    id            INTEGER PRIMARY KEY,
    tbl           TEXT    NOT NULL,
    name          TEXT    NOT NULL,{_KEY_TAIL_AND_STATE}
    result        TEXT,
    config        TEXT,
    host          TEXT,
    attempts      INTEGER NOT NULL DEFAULT 0,
    started_at    REAL,
    finished_at   REAL,
    UNIQUE ({', '.join(MEASUREMENT_KEY)})
);
"""

#: what mark_done writes: a restarted job has none of it until it is done again
RESULT_COLUMNS = ("return_mean", "return_std", "success_rate", "episodes", "env_steps",
                  "updates", "wall_s", "metrics", "phases", "versions")
_RESULT_NULLS = ", ".join(f"{c} = NULL" for c in RESULT_COLUMNS)

TABLE_COLUMNS = ("agent", "env", "protocol", "budget", "seed", "status", "return_mean",
                 "success_rate", "episodes", "env_steps", "wall_s")


class StoreError(RuntimeError):
    """The results file cannot be used (the CLI prints it and exits with code 2)."""


def _check_file(path: str) -> None:
    if not os.path.exists(path):
        return
    if os.path.isdir(path):
        raise StoreError(f"results path {path} is a directory, not a results database")
    size = os.path.getsize(path)
    if size == 0:
        raise StoreError(f"results file {path} is empty (0 bytes): not a results database; "
                         f"it was left untouched — remove it or choose another --results")
    with open(path, "rb") as f:
        head = f.read(len(_MAGIC))
    if head != _MAGIC:
        raise StoreError(f"results file {path} is not an SQLite database (corrupt or "
                         f"another file); it was left untouched — restore it from a backup "
                         f"or choose another --results")


class ResultsStore:
    """``command``: the command line recorded with every job this writer starts (the
    archive keeps it beside the job's result)."""

    def __init__(self, path: str, create: bool = True, readonly: bool = False,
                 command: str | None = None):
        self.path = path
        self.command = command
        _check_file(path)
        exists = os.path.exists(path)
        if not exists and not create:
            raise StoreError(f"no results file at {path} (run ood-eval first, or pass "
                             f"--results)")
        if not exists:
            self._create(path)
        try:
            self.db = sqlite3.connect(path, timeout=30.0, isolation_level=None)
            self.db.row_factory = sqlite3.Row
            self.db.execute("PRAGMA busy_timeout = 30000")
            self._check(readonly)
            if not readonly:
                self.db.execute("PRAGMA journal_mode = WAL")
                self.db.execute("PRAGMA synchronous = FULL")
        except sqlite3.DatabaseError as e:
            raise StoreError(f"results file {path} is damaged ({e}); it was left untouched "
                             f"— restore it from a backup or choose another --results") from None

    @staticmethod
    def _create(path: str) -> None:
        """Create the database beside its final name, then link it into place: a crash
        never leaves a half-made file under ``path``."""
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        tmp = f"{path}.creating-{os.getpid()}"
        db = sqlite3.connect(tmp, isolation_level=None)
        try:
            db.executescript("BEGIN;" + _SCHEMA +
                             f"INSERT INTO meta VALUES ('schema_version', '{SCHEMA_VERSION}');"
                             f"INSERT INTO meta VALUES ('created_at', '{time.time()}');"
                             "COMMIT;")
        finally:
            db.close()
        try:
            os.link(tmp, path)       # fails if another process created it meanwhile
        except FileExistsError:
            pass
        finally:
            os.unlink(tmp)
        _check_file(path)

    def _check(self, readonly: bool) -> None:
        ok = self.db.execute("PRAGMA quick_check").fetchone()[0]
        if ok != "ok":
            raise StoreError(f"results file {self.path} failed SQLite's integrity check "
                             f"({ok}); it was left untouched — restore it from a backup")
        tables = {r[0] for r in self.db.execute(
            "SELECT name FROM sqlite_master WHERE type = 'table'")}
        if not {"meta", "jobs"} <= tables:
            raise StoreError(f"{self.path} is an SQLite file but not an ood-eval results "
                             f"database (tables: {', '.join(sorted(tables)) or 'none'})")
        row = self.db.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
        version = int(row[0]) if row else -1
        if version > SCHEMA_VERSION:
            raise StoreError(f"{self.path} has schema version {version}, newer than this "
                             f"ood-eval's {SCHEMA_VERSION}: upgrade ood-suite")
        if version < 1:
            raise StoreError(f"{self.path} has no valid schema version")

    def close(self) -> None:
        self.db.close()

    # -- writes (driver only) -----------------------------------------------------------
    def _key_params(self, key: Iterable[Any]) -> tuple:
        key = tuple(key)
        if len(key) != len(KEY_COLUMNS):
            raise ValueError(f"a job key has {len(KEY_COLUMNS)} fields, got {key!r}")
        return key

    def mark_running(self, key: Iterable[Any], config: Mapping[str, Any],
                     job_dir: str | None = None) -> None:
        """Insert the row, or restart it: a rerun's old metrics are cleared, so a rerun that
        fails never shows the previous run's numbers beside its error."""
        k = self._key_params(key)
        now = time.time()
        self.db.execute(
            f"""INSERT INTO jobs ({', '.join(KEY_COLUMNS)}, status, config, job_dir, host,
                                  attempts, created_at, started_at)
                VALUES ({', '.join('?' * len(KEY_COLUMNS))}, 'running', ?, ?, ?, 1, ?, ?)
                ON CONFLICT ({', '.join(KEY_COLUMNS)}) DO UPDATE SET
                    status = 'running', error = NULL, config = excluded.config,
                    job_dir = excluded.job_dir, host = excluded.host,
                    attempts = attempts + 1, started_at = excluded.started_at,
                    finished_at = NULL, {_RESULT_NULLS}""",
            (*k, json.dumps({**config, "command": self.command} if self.command else config,
                            default=str), job_dir, socket.gethostname(), now, now))

    def mark_done(self, key: Iterable[Any], result: Mapping[str, Any]) -> None:
        k = self._key_params(key)
        m = result.get("metrics", {}) or {}
        phases = result.get("phases", []) or []
        learn = [p for p in phases if p.get("phase") != "evaluate"]
        cur = self.db.execute(
            f"""UPDATE jobs SET status = 'done', error = NULL, return_mean = ?, return_std = ?,
                    success_rate = ?, episodes = ?, env_steps = ?, updates = ?, wall_s = ?,
                    metrics = ?, phases = ?, versions = ?, host = ?,
                    job_dir = COALESCE(?, job_dir),
                    completions = completions + 1, finished_at = ?
                WHERE {' AND '.join(f'{c} = ?' for c in KEY_COLUMNS)}""",
            (m.get("return_mean"), m.get("return_std"), m.get("success_rate"), m.get("episodes"),
             sum(int(p.get("env_steps", 0)) for p in learn),
             sum(int(p.get("updates", 0)) for p in learn),
             (result.get("timings") or {}).get("wall_s"),
             json.dumps(m, default=float), json.dumps(phases, default=float),
             json.dumps(result.get("versions", {})), result.get("host") or socket.gethostname(),
             result.get("job_dir"), time.time(), *k))
        if cur.rowcount != 1:
            raise StoreError(f"job {k} was never marked running in {self.path}")

    def put_done(self, row: Mapping[str, Any]) -> None:
        """Store a done result made elsewhere (an archived row, see ``archive``): inserted,
        or replacing this key's running or failed row; a done row is never overwritten."""
        k = self._key_params(tuple(row[c] for c in KEY_COLUMNS))
        cols = tuple(c for c in RESULT_COLUMNS if c not in _JSON_COLUMNS)
        blobs = {c: json.dumps(row.get(c), default=float) if row.get(c) is not None else None
                 for c in RESULT_COLUMNS if c in _JSON_COLUMNS}
        config = dict(row.get("config") or {})
        if row.get("command"):
            config["command"] = row["command"]
        now = time.time()
        self.db.execute(
            f"""INSERT INTO jobs ({', '.join(KEY_COLUMNS)}, status, {', '.join(cols)},
                                  metrics, phases, versions, config, completions,
                                  created_at, finished_at)
                VALUES ({', '.join('?' * len(KEY_COLUMNS))}, 'done',
                        {', '.join('?' * len(cols))}, ?, ?, ?, ?, 1, ?, ?)
                ON CONFLICT ({', '.join(KEY_COLUMNS)}) DO UPDATE SET
                    status = 'done', error = NULL,
                    {', '.join(f'{c} = excluded.{c}' for c in cols)},
                    metrics = excluded.metrics, phases = excluded.phases,
                    versions = excluded.versions, config = excluded.config,
                    job_dir = NULL, host = NULL, completions = completions + 1,
                    finished_at = excluded.finished_at
                WHERE jobs.status != 'done'""",
            (*k, *(row.get(c) for c in cols), blobs["metrics"], blobs["phases"],
             blobs["versions"], json.dumps(config, default=str), now,
             row.get("finished_at") or now))

    def mark_failed(self, key: Iterable[Any], error: str) -> None:
        k = self._key_params(key)
        self.db.execute(
            f"""UPDATE jobs SET status = 'failed', error = ?, finished_at = ?
                WHERE {' AND '.join(f'{c} = ?' for c in KEY_COLUMNS)}""",
            (error, time.time(), *k))

    # -- reads ----------------------------------------------------------------------------
    def get(self, key: Iterable[Any]) -> dict[str, Any] | None:
        k = self._key_params(key)
        row = self.db.execute(
            f"SELECT * FROM jobs WHERE {' AND '.join(f'{c} = ?' for c in KEY_COLUMNS)}",
            k).fetchone()
        return _row(row) if row else None

    def rows(self, **filters: Any) -> list[dict[str, Any]]:
        """All rows, optionally filtered by column values (a list means any of them)."""
        where, params = [], []
        for col, val in filters.items():
            if val is None or val == []:
                continue
            if col not in _ALL_COLUMNS:
                raise ValueError(f"unknown column {col!r}")
            vals = val if isinstance(val, (list, tuple)) else [val]
            where.append(f"{col} IN ({', '.join('?' * len(vals))})")
            params.extend(vals)
        sql = "SELECT * FROM jobs" + (f" WHERE {' AND '.join(where)}" if where else "")
        sql += " ORDER BY agent, env, protocol, budget, seed, id"
        return [_row(r) for r in self.db.execute(sql, params)]

    def schema_version(self) -> int:
        return int(self.db.execute(
            "SELECT value FROM meta WHERE key = 'schema_version'").fetchone()[0])


_ALL_COLUMNS = {"id", *KEY_COLUMNS, "status", "error", "return_mean", "return_std",
                "success_rate", "episodes", "env_steps", "updates", "wall_s", "metrics",
                "phases", "config", "versions", "job_dir", "host", "attempts", "completions",
                "created_at", "started_at", "finished_at"}
_JSON_COLUMNS = ("metrics", "phases", "config", "versions")


def _row(row: sqlite3.Row) -> dict[str, Any]:
    d = dict(row)
    for c in _JSON_COLUMNS:
        if d.get(c):
            d[c] = json.loads(d[c])
    return d


# -- presentation ---------------------------------------------------------------------
def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}" if abs(v) < 1e4 else f"{v:.0f}"
    return str(v)


def format_table(rows: list[Mapping[str, Any]], columns: Iterable[str] = TABLE_COLUMNS) -> str:
    """A plain-text table (failed rows get their error's last line under them, rows with a
    ``progress`` entry — the unfinished jobs of ``ood-eval results`` — that line)."""
    cols = list(columns)
    cells = [[_fmt(r.get(c)) for c in cols] for r in rows]
    widths = [max([len(c)] + [len(row[i]) for row in cells]) for i, c in enumerate(cols)]
    line = lambda vals: "  ".join(v.ljust(w) for v, w in zip(vals, widths)).rstrip()  # noqa
    out = [line(cols), line(["-" * w for w in widths])]
    for r, row in zip(rows, cells):
        out.append(line(row))
        if r.get("status") == "failed" and r.get("error"):
            out.append(f"    error: {str(r['error']).strip().splitlines()[-1][:200]}")
        elif r.get("status") == "running" and r.get("progress"):
            out.append(f"    progress: {r['progress']}")
    return "\n".join(out)


#: the key of an aggregate: the result key minus the seed (rows from another code version
#: or another --set are other results, never pooled)
GROUP_COLUMNS = tuple(c for c in KEY_COLUMNS if c != "seed")
AGGREGATE_COLUMNS = ("agent", "env", "protocol", "budget", "code_version", "config", "seeds",
                     "return_mean", "return_std", "success_rate")


def _mean_std(values: list[float]) -> tuple[float | None, float | None]:
    """Mean and sample std (ddof=1); the std of a single value is unknown (None), not 0."""
    import numpy as np
    if not values:
        return None, None
    return float(np.mean(values)), (float(np.std(values, ddof=1)) if len(values) > 1 else None)


def aggregate(rows: list[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Mean and sample std over seeds of done rows, per result key minus the seed.

    ``seeds`` counts distinct seeds; rows repeating a seed (e.g. exports of two stores
    concatenated) are averaged into that seed's one value first, so no seed weighs twice.
    ``config`` is the config hash cut short, to tell groups apart in a table.
    """
    import numpy as np
    groups: dict[tuple, dict[int, list]] = {}
    for r in rows:
        if r.get("status") == "done":
            key = tuple(r[c] for c in GROUP_COLUMNS)
            groups.setdefault(key, {}).setdefault(r["seed"], []).append(r)

    def per_seed(by_seed: dict[int, list], col: str) -> list[float]:
        vals = ([x[col] for x in rs if x.get(col) is not None] for rs in by_seed.values())
        return [float(np.mean(v)) for v in vals if v]
    out = []
    for key, by_seed in sorted(groups.items()):
        ret_mean, ret_std = _mean_std(per_seed(by_seed, "return_mean"))
        succ, _ = _mean_std(per_seed(by_seed, "success_rate"))
        g = dict(zip(GROUP_COLUMNS, key))
        out.append({**g, "config": g["config_hash"][:8], "seeds": len(by_seed),
                    "return_mean": ret_mean, "return_std": ret_std, "success_rate": succ})
    return out


EXPORT_COLUMNS = ("id", *KEY_COLUMNS, "status", "error", "return_mean", "return_std",
                  "success_rate", "episodes", "env_steps", "updates", "wall_s", "attempts",
                  "completions", "host", "started_at", "finished_at", "job_dir")


def to_csv(rows: list[Mapping[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(EXPORT_COLUMNS + ("metrics",))
    for r in rows:
        w.writerow([r.get(c) for c in EXPORT_COLUMNS] +
                   [json.dumps(r.get("metrics"), default=float)])
    return buf.getvalue()


def to_jsonl(rows: list[Mapping[str, Any]]) -> str:
    return "".join(json.dumps(dict(r), default=float) + "\n" for r in rows)
