"""Sequence replay: one continuous stream per env, uniform chunks of length T.

Each env of a phase writes its rows (``obs``, ``action``, ``reward``, ``is_first``,
``is_terminal``, ``is_last``; see agent.py for their meaning) into its own FIFO ring.
A batch is ``B`` chunks of ``T`` consecutive rows, each drawn uniformly among every
valid start of every stream (a chunk may cross an episode boundary; ``is_first`` marks
it), as DreamerV3 trains.

Persistence for checkpoints is incremental: every ``chunk`` rows of a stream are written
once to an immutable file (atomic rename, SHA-256 recorded); a checkpoint stores only the
rows since the last full chunk and the list of chunk files it needs.
"""
from __future__ import annotations

import hashlib
import io
import os
from typing import Any, Mapping

import numpy as np

FLAG_KEYS = ("is_first", "is_terminal", "is_last")


def _flatten_obs(obs: Any) -> dict[str, np.ndarray]:
    if isinstance(obs, Mapping):
        return {f"obs/{k}": np.asarray(v) for k, v in obs.items()}
    return {"obs": np.asarray(obs)}


def sha256_file(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_npz_atomic(path: str, arrays: Mapping[str, np.ndarray]) -> tuple[int, str]:
    """Write ``arrays`` to ``path`` via temp file + fsync + rename; (size, sha256)."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    data = buf.getvalue()
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return len(data), hashlib.sha256(data).hexdigest()


class SequenceReplay:
    """FIFO sequence replay over ``num_streams`` env streams."""

    def __init__(self, num_streams: int, capacity: int, seq_len: int, *, rewarded: bool = True,
                 chunk: int = 1024, persist_dir: str | None = None):
        self.S = int(num_streams)
        self.T = int(seq_len)
        self.chunk = int(chunk)
        # ring size per stream (room for at least one sequence); independent of the chunk
        # size, which only sets how persistence is cut into files
        self.cap = max(-(-int(capacity) // self.S), self.T)
        self.rewarded = rewarded
        self.persist_dir = persist_dir
        self.n = np.zeros(self.S, dtype=np.int64)       # rows ever written per stream
        self._all = np.arange(self.S)
        self.data: dict[str, np.ndarray] | None = None
        self.chunks: list[dict[int, tuple[str, int, str]]] = [dict() for _ in range(self.S)]
        if persist_dir:
            os.makedirs(persist_dir, exist_ok=True)

    # -- writing ------------------------------------------------------------------
    def _row_arrays(self, obs, action, reward, is_first, is_terminal, is_last
                    ) -> dict[str, np.ndarray]:
        rows = _flatten_obs(obs)
        rows["action"] = np.asarray(action, dtype=np.float32)
        if self.rewarded:
            rows["reward"] = np.asarray(reward, dtype=np.float32)
        rows["is_first"] = np.asarray(is_first, dtype=bool)
        rows["is_terminal"] = np.asarray(is_terminal, dtype=bool)
        rows["is_last"] = np.asarray(is_last, dtype=bool)
        return rows

    def _allocate(self, rows: Mapping[str, np.ndarray], batched: bool) -> None:
        self.data = {}
        for k, v in rows.items():
            shape = v.shape[1:] if batched else v.shape
            self.data[k] = np.zeros((self.S, self.cap) + tuple(shape), dtype=v.dtype)

    def add(self, obs, action, reward, is_first, is_terminal, is_last,
            streams: np.ndarray | None = None) -> None:
        """Append one row to each stream in ``streams`` (default: all); leading axis = streams."""
        rows = self._row_arrays(obs, action, reward, is_first, is_terminal, is_last)
        if self.data is None:
            self._allocate(rows, batched=True)
        idx = self._all if streams is None else np.asarray(streams)
        if len(idx) == 1:            # one env: plain indexing is several times cheaper
            s = int(idx[0])
            slot = int(self.n[s] % self.cap)
            for k, v in rows.items():
                self.data[k][s, slot] = v[0]
            self.n[s] += 1
            if self.persist_dir and self.n[s] % self.chunk == 0:
                self._write_chunk(s, int(self.n[s] // self.chunk) - 1)
            return
        slots = self.n[idx] % self.cap
        for k, v in rows.items():
            self.data[k][idx, slots] = v
        self.n[idx] += 1
        if self.persist_dir:
            for s in idx[self.n[idx] % self.chunk == 0]:
                self._write_chunk(int(s), int(self.n[s] // self.chunk) - 1)

    def _chunk_arrays(self, s: int, start: int, stop: int) -> dict[str, np.ndarray]:
        slots = np.arange(start, stop) % self.cap
        return {k: v[s, slots] for k, v in self.data.items()}

    def _write_chunk(self, s: int, c: int) -> None:
        name = f"s{s:03d}-c{c:08d}.npz"
        size, sha = write_npz_atomic(os.path.join(self.persist_dir, name),
                                     self._chunk_arrays(s, c * self.chunk, (c + 1) * self.chunk))
        self.chunks[s][c] = (name, size, sha)

    # -- sampling -----------------------------------------------------------------
    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo = np.maximum(0, self.n - self.cap)
        starts = np.maximum(0, self.n - lo - self.T + 1)
        return lo, starts

    def can_sample(self) -> bool:
        return self.data is not None and int(self._bounds()[1].sum()) > 0

    def __len__(self) -> int:
        return int(np.minimum(self.n, self.cap).sum())

    def sample(self, batch_size: int, rng: np.random.Generator) -> dict[str, Any]:
        lo, counts = self._bounds()
        total = int(counts.sum())
        if total <= 0:
            raise RuntimeError("replay has no full sequence yet")
        u = rng.integers(0, total, size=batch_size)
        cum = np.cumsum(counts)
        stream = np.searchsorted(cum, u, side="right")
        start = lo[stream] + u - (cum[stream] - counts[stream])
        slots = (start[:, None] + np.arange(self.T)[None, :]) % self.cap
        rows = stream[:, None]
        batch: dict[str, Any] = {}
        obs: dict[str, np.ndarray] = {}
        for k, v in self.data.items():
            if k.startswith("obs/"):
                obs[k[4:]] = v[rows, slots]
            else:
                batch[k] = v[rows, slots]
        if obs:
            batch["obs"] = obs
        return batch

    # -- checkpoints ---------------------------------------------------------------
    def state(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """(metadata, tail arrays) for a checkpoint; chunk files are referenced, not copied."""
        meta: dict[str, Any] = {"n": self.n.tolist(), "cap": self.cap, "chunk": self.chunk,
                                "T": self.T, "S": self.S, "rewarded": self.rewarded,
                                "chunks": [], "layout": None}
        tails: dict[str, np.ndarray] = {}
        if self.data is None:
            return meta, tails
        meta["layout"] = {k: [list(v.shape[2:]), v.dtype.str] for k, v in self.data.items()}
        for s in range(self.S):
            n = int(self.n[s])
            lo = max(0, n - self.cap)
            full = n // self.chunk
            refs = []
            for c in range(lo // self.chunk, full):
                if c not in self.chunks[s]:
                    raise RuntimeError(f"replay chunk {c} of stream {s} was never written")
                refs.append([c, *self.chunks[s][c]])
            meta["chunks"].append(refs)
            tail_start = max(full * self.chunk, lo)
            for k, v in self._chunk_arrays(s, tail_start, n).items():
                tails[f"{s}/{k}"] = v
        return meta, tails

    def external_files(self, meta: Mapping[str, Any]) -> dict[str, tuple[int, str]]:
        """Chunk files (relative to persist_dir) that a checkpoint's metadata needs."""
        return {name: (size, sha) for refs in meta.get("chunks", [])
                for _, name, size, sha in refs}

    def restore(self, meta: Mapping[str, Any], tails: Mapping[str, np.ndarray]) -> None:
        if (meta["cap"], meta["S"]) != (self.cap, self.S):
            raise RuntimeError("checkpointed replay has another shape than the configured one")
        self.chunk = int(meta["chunk"])  # the files' cut, whatever the configured one
        self.n = np.asarray(meta["n"], dtype=np.int64)
        self.chunks = [dict() for _ in range(self.S)]
        if meta["layout"] is None:
            self.data = None
            return
        self.data = {k: np.zeros((self.S, self.cap) + tuple(shape), dtype=np.dtype(dt))
                     for k, (shape, dt) in meta["layout"].items()}
        for s in range(self.S):
            n = int(self.n[s])
            lo = max(0, n - self.cap)
            for c, name, size, sha in meta["chunks"][s]:
                with np.load(os.path.join(self.persist_dir, name)) as z:
                    slots = np.arange(c * self.chunk, (c + 1) * self.chunk) % self.cap
                    for k in self.data:
                        self.data[k][s, slots] = z[k]
                self.chunks[s][c] = (name, size, sha)
            tail_start = max((n // self.chunk) * self.chunk, lo)
            slots = np.arange(tail_start, n) % self.cap
            for k in self.data:
                if n > tail_start:
                    self.data[k][s, slots] = tails[f"{s}/{k}"]

    def prune(self, needed: set[str]) -> None:
        """Delete chunk files older than every file in ``needed`` (no checkpoint uses them)."""
        if not self.persist_dir:
            return
        oldest: dict[int, int] = {}
        for name in needed:
            s, c = int(name[1:4]), int(name[6:14])
            oldest[s] = min(c, oldest.get(s, c))
        for name in os.listdir(self.persist_dir):
            if not (name.endswith(".npz") and name.startswith("s")) or name in needed:
                continue
            try:
                s, c = int(name[1:4]), int(name[6:14])
            except ValueError:
                continue
            # files newer than the checkpoints' are still being filled toward the next one
            limit = oldest.get(s, int(max(0, self.n[s] - self.cap) // self.chunk))
            if c < limit:
                os.remove(os.path.join(self.persist_dir, name))
                self.chunks[s].pop(c, None)
