"""Canonical evaluation episodes: every agent meets the same test episodes."""
from __future__ import annotations

import zlib

import numpy as np

from ood_suite import catalog

# Changing this changes every published number: it is part of the protocol (v0).
_PROTOCOL_SALT = 20260101


def _check_known(env_id: str) -> None:
    """Seeds of a mistyped ID would be valid-looking seeds of no env: refuse them. An OOD
    ID must be in the catalog; another (a user's own env) must be registered with Gymnasium."""
    if env_id.startswith(catalog.NAMESPACE + "/"):
        catalog.entry(env_id)   # KeyError with the nearest IDs
        return
    import gymnasium as gym
    if env_id not in gym.registry:
        raise KeyError(f"unknown env ID {env_id!r}: neither in the catalog (ood-suite list) "
                       f"nor registered with Gymnasium")


def eval_seeds(env_id: str, n: int = 10) -> list[int]:
    """The first ``n`` evaluation seeds of ``env_id`` (pass each to ``env.reset(seed=...)``).

    Derived from the ID alone, so they are the same on every machine and for every agent,
    and disjoint in practice from the small integers people use for training seeds. A
    module prefix (``ood_suite:OOD/...``, Gymnasium's import-then-make spelling) is dropped
    first, as the evaluator does: both spellings name the same env and get the same seeds.
    An ID neither in the catalog nor registered with Gymnasium raises ``KeyError``.
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    env_id = catalog.bare_id(env_id)
    _check_known(env_id)
    entropy = [_PROTOCOL_SALT, zlib.crc32(env_id.encode())]
    state = np.random.SeedSequence(entropy).generate_state(n, dtype=np.uint32)
    return [int(s) for s in state]
