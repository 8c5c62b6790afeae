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
from typing import TYPE_CHECKING, Iterable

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
             progress: bool = False, runs_dir: str = "runs", retries: int = 1
             ) -> dict[str, list[Job]]:
    """Run every job of the grid not yet done; returns {"done", "skipped", "failed"} (and
    ``stop_reason``, ``not_started``: after SIGTERM no job starts, the running ones
    checkpoint and stop — they are stored as failed, and a rerun resumes them).

    A job whose worker process died (a native crash: SIGSEGV in a GL driver, the OOM
    killer) is started again up to ``retries`` times; it resumes from its last checkpoint,
    so its result is the one of an uninterrupted run. A Python exception is not retried:
    it would only repeat. On Ray the same holds: tasks have ``max_retries=0`` and a dead
    worker or node (``WorkerCrashedError``, ``NodeDiedError``, Ray's OOM killer) is
    reported as ``WORKER_DIED`` (see :func:`.backends.ray_task_error`) and retried here."""
    jobs = list(jobs)
    out: dict[str, list[Job]] = {"done": [], "skipped": [], "failed": []}
    todo = []
    seen = set()
    for job in jobs:
        if job.key in seen:
            continue
        seen.add(job.key)
        row = store.get(job.key)
        if row is not None and row["status"] == "done" and not force:
            out["skipped"].append(job)
        else:
            todo.append(job)
    totals = {j.key_str: estimate_total_steps(j) for j in todo}
    bar = ProgressBar(sum(totals.values()), len(todo), progress)
    backend.report_progress_to(bar.update)
    pending = collections.deque(todo)
    running: dict[str, Job] = {}
    retried: collections.Counter = collections.Counter()

    def on_stop(reason: str) -> None:
        # no new job; the running ones checkpoint and stop (inline: this process's STOP)
        backend.stop()
    previous = install_stop_signal(on_stop)
    try:
        while pending or running:
            while pending and len(running) < backend.capacity and STOP.reason is None:
                job = pending.popleft()
                store.mark_running(job.key, job.to_dict(), job_dir(runs_dir, job))
                backend.submit(job.key_str, job.to_dict())
                running[job.key_str] = job
            for kind, key, payload in backend.poll(0.5):
                job = running.get(key)
                if job is None:
                    continue
                if kind == "progress":
                    bar.update(key, payload)
                elif kind == "result":
                    store.mark_done(job.key, payload)
                    out["done"].append(job)
                    del running[key]
                    bar.finish(key, totals[key], failed=False)
                elif (kind == "error" and str(payload).startswith(WORKER_DIED)
                        and retried[key] < retries and STOP.reason is None):
                    retried[key] += 1
                    del running[key]
                    pending.appendleft(job)
                    bar.write(f"ood-eval: {payload} — {job.request.agent} {job.request.env_id} "
                              f"{job.protocol} seed {job.request.seed}; starting it again from "
                              f"its last checkpoint (retry {retried[key]} of {retries})")
                elif kind == "error":
                    store.mark_failed(job.key, str(payload))
                    out["failed"].append(job)
                    del running[key]
                    bar.finish(key, totals[key], failed=True)
                    last = str(payload).strip().splitlines()[-1] if payload else "?"
                    bar.write(f"ood-eval: job failed: {job.request.agent} {job.request.env_id} "
                              f"{job.protocol} seed {job.request.seed}: {last}")
            if STOP.reason is not None and not running:
                break
    except BaseException:
        backend.shutdown(abort=True)
        bar.close()
        raise
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
        out["stop_reason"] = STOP.reason
        STOP.clear()
    backend.shutdown()
    bar.close()
    out["not_started"] = list(pending) if out["stop_reason"] else []
    return out
