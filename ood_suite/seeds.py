"""Canonical evaluation episodes: every agent meets the same test episodes."""
from __future__ import annotations

import zlib

import numpy as np

# Changing this changes every published number: it is part of the protocol (v0).
_PROTOCOL_SALT = 20260101


def eval_seeds(env_id: str, n: int = 10) -> list[int]:
    """The first ``n`` evaluation seeds of ``env_id`` (pass each to ``env.reset(seed=...)``).

    Derived from the ID alone, so they are the same on every machine and for every agent,
    and disjoint in practice from the small integers people use for training seeds. A
    module prefix (``ood_suite:OOD/...``, Gymnasium's import-then-make spelling) is dropped
    first, as the evaluator does: both spellings name the same env and get the same seeds.
    """
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    env_id = env_id.split(":", 1)[-1]
    entropy = [_PROTOCOL_SALT, zlib.crc32(env_id.encode())]
    state = np.random.SeedSequence(entropy).generate_state(n, dtype=np.uint32)
    return [int(s) for s in state]
