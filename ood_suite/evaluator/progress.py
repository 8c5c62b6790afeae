"""Where an unfinished job stands, read from its directory: for ``ood-eval results``.

A ``running`` row says only that a job started: its driver may be working on it, or may
have been stopped or killed hours ago (a row stays ``running`` until the job ends). A
multi-hour job run with ``--no-progress``, or in the background, needs more than that,
so for each row that is not done the table shows one line from the job's directory:

- whether a process holds it: the job's ``.lock`` (an ``flock`` the kernel releases
  when its holder dies) — only on the host that runs it;
- its stage (``job.json``) and, from the last record of ``metrics.jsonl``, its env steps
  in that stage, their rate and the time left of the stage at that rate;
- how long ago that record was written, and the last checkpoint (where the same command
  resumes a stopped job).
"""
from __future__ import annotations

import json
import os
import socket
import time
from typing import Any, Mapping

from ood_suite.evaluator.checkpoint import Checkpoints, FileLock

__all__ = ["job_progress", "describe_age"]

_TAIL_BYTES = 1 << 16      # a metrics record is a few kB: the last one is in the tail


def describe_age(seconds: float) -> str:
    s = max(0.0, seconds)
    if s < 90:
        return f"{s:.0f} s"
    if s < 90 * 60:
        return f"{s / 60:.0f} min"
    if s < 48 * 3600:
        return f"{s / 3600:.1f} h"
    return f"{s / 86400:.1f} days"


def _last_record(path: str) -> dict[str, Any] | None:
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - _TAIL_BYTES))
            lines = f.read().splitlines()
    except FileNotFoundError:
        return None
    for line in reversed(lines):
        try:
            rec = json.loads(line)
        except ValueError:        # a partial line being written, or the tail's first
            continue
        if isinstance(rec, dict):
            return rec
    return None


def _last_checkpoint(ckpt_dir: str) -> str | None:
    try:
        found = sorted(filter(None, map(Checkpoints.parse, os.listdir(ckpt_dir))))
    except FileNotFoundError:
        return None
    if not found:
        return None
    stage, steps, end = found[-1]
    return f"end of stage {stage + 1}" if end else f"stage {stage + 1} at {steps} env steps"


def job_progress(job_dir: str | None, host: str | None = None,
                 now: float | None = None) -> str:
    """One line on an unfinished job (``job_dir`` and ``host`` as its store row has them)."""
    if not job_dir:
        return "no job directory recorded"
    here = socket.gethostname()
    if not os.path.isdir(job_dir):
        where = f" (it ran on {host})" if host and host != here else ""
        return f"its job directory is not on this machine{where}: {job_dir}"
    now = time.time() if now is None else now
    parts = []
    held = FileLock.held(os.path.join(job_dir, ".lock")) if host in (None, here) else None
    if held:
        parts.append("running")
    elif held is False:
        parts.append("not running (stopped, or its process died): the same command "
                     "resumes it")
    else:
        parts.append(f"on host {host}" if host and host != here else "state unknown")
    try:
        with open(os.path.join(job_dir, "job.json")) as f:
            stages = json.load(f).get("stages") or []
    except (OSError, ValueError):
        stages = []
    metrics = os.path.join(job_dir, "metrics.jsonl")
    rec = _last_record(metrics)
    if rec is None:
        parts.append("no metrics record yet")
    else:
        k = int(rec.get("stage", 0))
        stage: Mapping[str, Any] = stages[k] if k < len(stages) else {}
        of = f" {k + 1}/{len(stages)}" if stages else f" {k + 1}"
        where = f"stage{of} {rec.get('phase', '?')}"
        if rec.get("phase") == "evaluate":
            parts.append(f"{where}: {rec.get('episodes')} episodes done")
        else:
            steps, total = rec.get("env_steps"), stage.get("steps")
            where += f": {steps}" + (f"/{total}" if total else "") + " env steps"
            rate = rec.get("env_steps_per_s")
            if rate:
                where += f", {rate:.3g}/s"
                if total and steps is not None and total > steps:
                    where += f", ~{describe_age((total - steps) / rate)} left in the stage at that rate"
            parts.append(where)
        parts.append(f"last record {describe_age(now - os.path.getmtime(metrics))} ago")
    ckpt = _last_checkpoint(os.path.join(job_dir, "ckpt"))
    if ckpt:
        parts.append(f"last checkpoint: {ckpt}")
    return " · ".join(parts)
