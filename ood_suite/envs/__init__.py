"""Env construction: one entry point for every registered ID."""
from __future__ import annotations

from typing import Any

from ood_suite import catalog


def make_env(task: str, variant: str, **kwargs: Any):
    """Build ``OOD/<task>-<variant>-v0`` (the entry point every ID is registered with)."""
    family = catalog.TASKS[task].family
    if family == "dmc":
        from ood_suite.envs.dmc import DMCEnv
        return DMCEnv(task, variant, **kwargs)
    from ood_suite.envs.fetch import FetchEnv
    return FetchEnv(task, variant, **kwargs)
