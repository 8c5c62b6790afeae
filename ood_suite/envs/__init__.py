"""Env construction: one entry point (and one vector entry point) for every registered ID."""
from __future__ import annotations

import functools
from typing import Any

from ood_suite import catalog

# the start methods whose workers begin without the parent's GL state (a fork child of a
# process holding a GPU's EGL context is not known to render; envs/base.py)
SAFE_START_METHODS = ("spawn", "forkserver")


def make_env(env_id: str, **kwargs: Any):
    """Build ``env_id`` (the entry point every ID is registered with)."""
    fixed = sorted({"task", "variant"} & set(kwargs))
    if fixed:
        raise TypeError(f"{', '.join(fixed)} cannot be passed to {env_id}: the ID fixes them "
                        f"(make the ID you want, e.g. gym.make('OOD/WalkerWalk-Train-v0'))")
    e = catalog.entry(env_id)
    if e.task_info.family == "dmc":
        from ood_suite.envs.dmc import DMCEnv
        return DMCEnv(e.task, e.variant, **kwargs)
    from ood_suite.envs.fetch import FetchEnv
    return FetchEnv(e.task, e.variant, **kwargs)


def _make_worker_env(env_id: str, kwargs: dict[str, Any]):
    import gymnasium as gym
    import ood_suite  # noqa: F401  (registers the IDs in a fresh worker)
    return gym.make(env_id, **kwargs)


def make_vector_env(num_envs: int, env_id: str, *, context: str = "spawn", **kwargs: Any):
    """``gym.make_vec(id, n)``: an ``AsyncVectorEnv`` of ``n`` workers started with
    ``context`` ("spawn" or "forkserver": safe whatever GL the process rendered with).

    Gymnasium's own default for ``make_vec`` is a ``SyncVectorEnv``: pixel envs spend their
    time rendering, which parallel workers do at once. ``vectorization_mode="sync"`` or
    ``"async"`` (with ``vector_kwargs``) still gives Gymnasium's constructions.
    """
    import gymnasium as gym
    if context not in SAFE_START_METHODS:
        raise ValueError(f"context={context!r}; valid: {', '.join(SAFE_START_METHODS)}")
    catalog.entry(env_id)
    fn = functools.partial(_make_worker_env, env_id, kwargs)
    return gym.vector.AsyncVectorEnv([fn] * num_envs, context=context)
