"""The shared evaluator: agent plug-ins, the protocols, the runner, the results store.

Public API (lazily imported)::

    from ood_suite.evaluator import Agent, JobRequest, resolve, run_job, RunOptions
    job = resolve(JobRequest("random", "OOD/ReacherHard-UnseenView-v0", "zeroshot-a", "smoke", 0))
    result = run_job(job, RunOptions(runs_dir="runs"))     # metrics, phases, timings

The command line is ``ood-eval`` (:mod:`ood_suite.evaluator.cli`).
"""
from __future__ import annotations

import importlib
import os

from ood_suite.evaluator.agent import (ADAPT_A, ADAPT_B, EVAL, EVALUATE, EXPLORE,  # noqa: F401
                                       LEARNING_PHASES, PHASES, PRETRAIN, SCRATCH, Agent)

_LAZY = {
    "BUDGETS": "budgets", "budget": "budgets",
    "PROTOCOLS": "protocols", "JobRequest": "protocols", "Job": "protocols",
    "resolve": "protocols", "Stage": "protocols",
    "run_job": "runner", "RunOptions": "runner",
    "ResultsStore": "store", "StoreError": "store",
    "SequenceReplay": "replay",
    "load_agent": ("registry", "load"), "available_agents": ("registry", "available"),
}

__all__ = ["Agent", "PHASES", "PRETRAIN", "ADAPT_A", "ADAPT_B", "SCRATCH", "EVALUATE",
           "EXPLORE", "EVAL", "LEARNING_PHASES", *_LAZY]


def __getattr__(name: str):
    if name not in _LAZY:
        raise AttributeError(f"module 'ood_suite.evaluator' has no attribute {name!r}")
    mod, attr = (_LAZY[name], name) if isinstance(_LAZY[name], str) else _LAZY[name]
    return getattr(importlib.import_module(f"ood_suite.evaluator.{mod}"), attr)


#: set (unless already set) in every process that runs jobs: the driver, its workers and
#: the leaderboard's measurement children; before torch is imported, idle OpenMP threads
#: would otherwise spin. (MUJOCO_GL is set by ``import ood_suite``, before any of this.)
PROCESS_ENV = {"OMP_WAIT_POLICY": "PASSIVE"}


def set_process_env() -> None:
    for k, v in PROCESS_ENV.items():
        os.environ.setdefault(k, v)
