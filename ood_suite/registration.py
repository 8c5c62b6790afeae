"""Registers every catalog entry with Gymnasium (runs on ``import ood_suite``)."""
from __future__ import annotations

import gymnasium as gym

from ood_suite import catalog


def register_all() -> None:
    for e in catalog.ENTRIES:
        if e.env_id in gym.registry:
            continue
        # No TimeLimit: episodes end inside the env (after the catalog's
        # Task.episode_steps control steps), so the length is right whatever the action
        # repeat. The only registered kwarg is the ID itself, so a task= or variant= from
        # the user cannot silently replace it.
        gym.register(id=e.env_id, entry_point="ood_suite.envs:make_env",
                     vector_entry_point="ood_suite.envs:make_vector_env",
                     kwargs={"env_id": e.env_id}, disable_env_checker=False)
