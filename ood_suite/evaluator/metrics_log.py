"""A job's metrics log: ``metrics.jsonl`` and TensorBoard, cut back to a checkpoint.

On resume the JSONL is truncated to its length at the checkpoint and TensorBoard purges
the events after the checkpoint's step, so a resumed job writes no record twice.
"""
from __future__ import annotations

import json
import math
import os
import shutil
from typing import Any, Callable, Mapping


class MetricsLog:
    """metrics.jsonl (+ TensorBoard) of a job; cut back to a checkpoint on resume."""

    def __init__(self, job_dir: str, tensorboard: bool, resume_offset: int | None,
                 purge_step: int | None, log: Callable[[str], None]):
        self.path = os.path.join(job_dir, "metrics.jsonl")
        tb_dir = os.path.join(job_dir, "tb")
        if resume_offset is None:
            open(self.path, "w").close()
            shutil.rmtree(tb_dir, ignore_errors=True)
        elif os.path.exists(self.path) and os.path.getsize(self.path) > resume_offset:
            with open(self.path, "r+") as f:
                f.truncate(resume_offset)
        self.f = open(self.path, "a")
        self.tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
                self.tb = SummaryWriter(tb_dir, purge_step=purge_step or None)
            except Exception as e:  # tensorboard is a dependency; never fail a job on it
                log(f"TensorBoard disabled: {type(e).__name__}: {e}")

    def write(self, record: dict[str, Any], step: int, scalars: Mapping[str, float]) -> None:
        self.f.write(json.dumps(record, default=float) + "\n")
        self.f.flush()
        if self.tb is not None:
            for k, v in scalars.items():
                if v is not None and math.isfinite(float(v)):
                    self.tb.add_scalar(k, float(v), step)

    def offset(self) -> int:
        """The JSONL's length now (a checkpoint keeps it, to cut back to on resume)."""
        self.f.flush()
        if self.tb is not None:
            self.tb.flush()
        return self.f.tell()

    def close(self) -> None:
        self.f.close()
        if self.tb is not None:
            self.tb.close()
