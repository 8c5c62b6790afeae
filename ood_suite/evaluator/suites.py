"""Named grids for ``ood-eval --suite NAME``.

Fixed suites are data (``SUITES``); the catalog adds one suite per task (its Train env
and every variant: ``reacherhard``), one per variant (every task that has it:
``unseenview``), one per family (``dmc``, ``fetch``) and ``all``. A suite gives the envs
and, unless ``--seeds`` is given, the seeds; the protocols default to each agent's.
"""
from __future__ import annotations

from typing import Any

SUITES: dict[str, dict[str, Any]] = {
    "ci": {"envs": ["OOD/ReacherHard-Train-v0", "OOD/ReacherHard-UnseenView-v0"],
           "seeds": [0, 1],
           "doc": "two cheap Reacher envs x two seeds: the CI grid"},
    "reacher-view": {"envs": ["OOD/ReacherHard-Train-v0", "OOD/ReacherHard-UnseenView-v0"],
                     "seeds": [0, 1, 2],
                     "doc": "Reacher Hard, Train and Unseen View, three seeds (Table 2 row)"},
}
DEFAULT_SEEDS = [0, 1, 2]


def _catalog_suites() -> dict[str, dict[str, Any]]:
    from ood_suite import catalog
    out: dict[str, dict[str, Any]] = {}
    tasks = sorted({e.task for e in catalog.ENTRIES})
    variants = sorted({e.variant for e in catalog.ENTRIES})
    for t in tasks:
        out[t.lower()] = {"envs": catalog.env_ids(task=t), "seeds": DEFAULT_SEEDS,
                          "doc": f"every variant of {t}"}
    for v in variants:
        out.setdefault(v.lower(), {"envs": catalog.env_ids(variant=v), "seeds": DEFAULT_SEEDS,
                                   "doc": f"every task's {v} env"})
    for fam in ("dmc", "fetch"):
        out[fam] = {"envs": [e.env_id for e in catalog.ENTRIES
                             if catalog.TASKS[e.task].family == fam],
                    "seeds": DEFAULT_SEEDS, "doc": f"every {fam} env"}
    out["all"] = {"envs": [e.env_id for e in catalog.ENTRIES], "seeds": DEFAULT_SEEDS,
                  "doc": "every registered env"}
    return out


def all_suites() -> dict[str, dict[str, Any]]:
    return {**_catalog_suites(), **SUITES}


def suite(name: str) -> dict[str, Any]:
    suites = all_suites()
    key = name.lower()
    if key not in suites:
        raise KeyError(f"unknown suite {name!r}; available: {', '.join(sorted(suites))}")
    return suites[key]
