"""The driver of a grid of jobs: ``run_grid`` and its progress bar.

The driver hands jobs to a :class:`~.backends.Backend` as it has room, reads back the
backends' events (``progress``, ``result``, ``error``) and is the only process that
writes the results store. A job whose worker process died is started again from its
last checkpoint (``retries``); SIGTERM starts no new job and asks the running ones to
checkpoint and stop.
"""
from __future__ import annotations

import collections
import os
import signal
import sys
import time
from typing import TYPE_CHECKING, Callable, Iterable

from ood_suite.evaluator.protocols import Job
from ood_suite.evaluator.runner import job_dir
from ood_suite.evaluator.stopping import STOP, install_stop_signal
from ood_suite.evaluator.vector_envs import estimate_total_steps

if TYPE_CHECKING:
    from ood_suite.evaluator.backends import Backend

#: how a backend reports a job whose worker process died (not the job's own error), so
#: that run_grid starts it again (LocalBackend.poll, backends.ray_task_error)
WORKER_DIED = "worker process died"


class ProgressBar:
    """The driver's bar: env steps over the grid, steps/s, updates/s, ETA, last return."""

    def __init__(self, total: int, jobs: int, enabled: bool):
        self.enabled = enabled
        self.jobs, self.done, self.failed = jobs, 0, 0
        self.seen: dict[str, int] = {}
        self.updates: dict[str, int] = {}
        self.last_return: float | None = None
        self.t0 = time.monotonic()
        self.bar = None
        if enabled:
            from tqdm import tqdm
            try:
                cols = os.get_terminal_size(sys.stderr.fileno()).columns
            except OSError:
                cols = 0
            width = {"dynamic_ncols": True} if cols > 0 else {"ncols": 120}  # 0: a bare pty
            self.bar = tqdm(total=max(total, 1), unit="step", unit_scale=True,
                            file=sys.stderr, smoothing=0.1, desc="ood-eval", **width)
            self._postfix()

    def _postfix(self) -> None:
        if self.bar is None:
            return
        dt = max(time.monotonic() - self.t0, 1e-9)
        upd = sum(self.updates.values()) / dt
        ret = "-" if self.last_return is None else f"{self.last_return:.4g}"
        self.bar.set_postfix_str(f"jobs {self.done + self.failed}/{self.jobs}"
                                 f"{f' ({self.failed} failed)' if self.failed else ''}, "
                                 f"{upd:.3g} upd/s, return {ret}", refresh=False)

    def update(self, key: str, d: dict) -> None:
        steps = int(d.get("steps", 0))
        delta = steps - self.seen.get(key, 0)
        self.seen[key] = steps
        self.updates[key] = int(d.get("updates", 0))
        if d.get("last_return") is not None:
            self.last_return = float(d["last_return"])
        if self.bar is not None:
            if delta > 0:
                self.bar.update(delta)
            self._postfix()
            self.bar.refresh()

    def finish(self, key: str, total: int, failed: bool) -> None:
        self.failed += failed
        self.done += not failed
        if not failed:
            self.update(key, {"steps": max(total, self.seen.get(key, 0)),
                              "updates": self.updates.get(key, 0)})
        elif self.bar is not None:
            self._postfix()
            self.bar.refresh()

    def write(self, msg: str) -> None:
        if self.bar is not None:
            self.bar.write(msg, file=sys.stderr)
        else:
            print(msg, file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run_grid(jobs: Iterable[Job], store, backend: "Backend", *, force: bool = False,
             progress: bool = False, runs_dir: str = "runs", retries: int = 1,
             on_done: Callable[[Job], str | None] | None = None) -> dict[str, list]:
    """Run every job of the grid not yet done; returns {"done", "skipped", "failed"} (and
    ``stop_reason``, ``not_started``: after SIGTERM no job starts, the running ones
    checkpoint and stop — they are stored as failed, and a rerun resumes them).

    A job whose worker process died (a native crash: SIGSEGV in a GL driver, the OOM
    killer) is started again up to ``retries`` times; it resumes from its last checkpoint,
    so its result is the one of an uninterrupted run. A Python exception is not retried:
    it would only repeat. On Ray the same holds: tasks have ``max_retries=0`` and a dead
    worker or node (``WorkerCrashedError``, ``NodeDiedError``, Ray's OOM killer) is
    reported as ``WORKER_DIED`` (see :func:`.backends.ray_task_error`) and retried here.

    ``on_done(job)`` is called as soon as a job's done row is stored (``ood-eval run
    --export``: into the archive); a line it returns is shown, and an exception it raises
    is shown and kept in ``out["on_done_errors"]`` — the result stays in the store and the
    grid goes on."""
    return _GridRun(store, backend, runs_dir, retries, on_done).run(list(jobs), force,
                                                                    progress)


class _GridRun:
    """One call of :func:`run_grid`, as named steps: sort out the jobs already done, then
    loop — submit while the backend has room, handle each event (progress, a result, a
    worker that died, a failure) — until the grid is through or a stop was asked for."""

    def __init__(self, store, backend: "Backend", runs_dir: str, retries: int,
                 on_done: Callable[[Job], str | None] | None = None):
        self.store, self.backend = store, backend
        self.runs_dir, self.retries, self.on_done = runs_dir, retries, on_done
        self.out: dict[str, list] = {"done": [], "skipped": [], "failed": [],
                                     "on_done_errors": []}
        self.pending: collections.deque[Job] = collections.deque()
        self.running: dict[str, Job] = {}
        self.retried: collections.Counter = collections.Counter()
        self.totals: dict[str, int] = {}
        self.bar: ProgressBar | None = None

    def run(self, jobs: list[Job], force: bool, progress: bool) -> dict[str, list[Job]]:
        self.pending.extend(self._not_done(jobs, force))
        self.totals = {j.key_str: estimate_total_steps(j) for j in self.pending}
        self.bar = ProgressBar(sum(self.totals.values()), len(self.pending), progress)
        self.backend.report_progress_to(self.bar.update)
        # on SIGTERM: no new job; the running ones checkpoint and stop
        previous = install_stop_signal(lambda reason: self.backend.stop())
        try:
            while self.pending or self.running:
                self._submit_while_room()
                for kind, key, payload in self.backend.poll(0.5):
                    if key in self.running:
                        self._handle(kind, key, payload)
                if STOP.reason is not None and not self.running:
                    break
        except BaseException:
            self.backend.shutdown(abort=True)
            self.bar.close()
            raise
        finally:
            if previous is not None:
                signal.signal(signal.SIGTERM, previous)
            self.out["stop_reason"] = STOP.reason
            STOP.clear()
        self.backend.shutdown()
        self.bar.close()
        self.out["not_started"] = list(self.pending) if self.out["stop_reason"] else []
        return self.out

    def _not_done(self, jobs: list[Job], force: bool) -> list[Job]:
        """The grid's distinct jobs without a done row (all of them with ``force``)."""
        todo, seen = [], set()
        for job in jobs:
            if job.key in seen:
                continue
            seen.add(job.key)
            row = self.store.get(job.key)
            if row is not None and row["status"] == "done" and not force:
                self.out["skipped"].append(job)
            else:
                todo.append(job)
        return todo

    def _submit_while_room(self) -> None:
        while (self.pending and len(self.running) < self.backend.capacity
               and STOP.reason is None):
            job = self.pending.popleft()
            self.store.mark_running(job.key, job.to_dict(), job_dir(self.runs_dir, job))
            self.backend.submit(job.key_str, job.to_dict())
            self.running[job.key_str] = job

    def _handle(self, kind: str, key: str, payload) -> None:
        if kind == "progress":
            self.bar.update(key, payload)
        elif kind == "result":
            self._finished(key, payload)
        elif kind == "error" and self._may_retry(key, payload):
            self._retry(key, payload)
        elif kind == "error":
            self._failed(key, payload)

    def _finished(self, key: str, metrics: dict) -> None:
        job = self.running.pop(key)
        self.store.mark_done(job.key, metrics)
        self.out["done"].append(job)
        self.bar.finish(key, self.totals[key], failed=False)
        if self.on_done is not None:
            try:
                said = self.on_done(job)
            except Exception as e:  # noqa: BLE001 — the result is stored; tell, go on
                said = f"ood-eval: {_describe(job)}: done, but {type(e).__name__}: {e}"
                self.out["on_done_errors"].append((job, str(e)))
            if said:
                self.bar.write(said)

    def _may_retry(self, key: str, error) -> bool:
        return (str(error).startswith(WORKER_DIED) and self.retried[key] < self.retries
                and STOP.reason is None)

    def _retry(self, key: str, error) -> None:
        job = self.running.pop(key)
        self.retried[key] += 1
        self.pending.appendleft(job)
        self.bar.write(f"ood-eval: {error} — {_describe(job)}; starting it again from its "
                       f"last checkpoint (retry {self.retried[key]} of {self.retries})")

    def _failed(self, key: str, error) -> None:
        job = self.running.pop(key)
        self.store.mark_failed(job.key, str(error))
        self.out["failed"].append(job)
        self.bar.finish(key, self.totals[key], failed=True)
        last = str(error).strip().splitlines()[-1] if error else "?"
        self.bar.write(f"ood-eval: job failed: {_describe(job)}: {last}")


def _describe(job: Job) -> str:
    r = job.request
    return f"{r.agent} {r.env_id} {job.protocol} seed {r.seed}"
