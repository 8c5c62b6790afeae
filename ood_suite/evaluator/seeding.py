"""Seeds derived from a job's seed, so that a job is a pure function of its request."""
from __future__ import annotations

import zlib
from typing import Any

import numpy as np

_SALT = 0x0E7A1  # seed-derivation salt: part of the protocol (changing it changes results)


def derive_seed(*parts: Any) -> int:
    """A 32-bit seed from integers and strings (stable across machines and runs)."""
    ints = [p if isinstance(p, int) else zlib.crc32(str(p).encode()) for p in parts]
    return int(np.random.SeedSequence([_SALT, *ints]).generate_state(1)[0])
