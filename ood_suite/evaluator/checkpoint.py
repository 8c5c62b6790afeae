"""Atomic, verified checkpoints (temp directory + manifest + rename).

A checkpoint is a directory ``ckpt-<stage>-<env steps>-<end>`` holding the agent's files,
the runner's state (JSON) and the replay tail, plus ``MANIFEST.json`` with the size and
SHA-256 of every file, including the immutable replay chunk files it refers to outside
the directory. It is written under a temporary name and renamed into place only when
complete, so a crash leaves either the old set or the new set. On load a checkpoint whose
manifest does not verify (truncated, missing or altered file) is renamed ``damaged-...``
(kept for inspection, never used) and the previous good one is taken.
"""
from __future__ import annotations

import fcntl
import json
import os
import re
import shutil
import time
from typing import Any, Callable

from ood_suite.evaluator.replay import sha256_file

MANIFEST = "MANIFEST.json"


class CheckpointError(RuntimeError):
    pass


def fsync_dir(path: str) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _files_under(root: str) -> list[str]:
    out = []
    for d, _, files in os.walk(root):
        for f in files:
            out.append(os.path.relpath(os.path.join(d, f), root))
    return sorted(out)


def write_checkpoint_dir(final: str, writer: Callable[[str], None], meta: dict[str, Any],
                         external: dict[str, tuple[int, str]] | None = None) -> None:
    """Create checkpoint directory ``final`` atomically; ``writer(tmpdir)`` fills it."""
    parent = os.path.dirname(final)
    os.makedirs(parent, exist_ok=True)
    tmp = os.path.join(parent, f".tmp-{os.path.basename(final)}-{os.getpid()}")
    if os.path.exists(tmp):
        shutil.rmtree(tmp)
    os.makedirs(tmp)
    writer(tmp)
    files = {}
    for rel in _files_under(tmp):
        p = os.path.join(tmp, rel)
        with open(p, "rb+") as f:
            os.fsync(f.fileno())
        files[rel] = [os.path.getsize(p), sha256_file(p)]
    manifest = {"meta": meta, "files": files,
                "external": {k: list(v) for k, v in (external or {}).items()},
                "created": time.time()}
    with open(os.path.join(tmp, MANIFEST), "w") as f:
        json.dump(manifest, f)
        f.flush()
        os.fsync(f.fileno())
    fsync_dir(tmp)
    if os.path.exists(final):
        shutil.rmtree(final)
    os.rename(tmp, final)
    fsync_dir(parent)


def verify(path: str, external_root: str | None = None) -> dict[str, Any]:
    """The manifest of checkpoint ``path``; CheckpointError saying what is wrong."""
    mpath = os.path.join(path, MANIFEST)
    try:
        with open(mpath) as f:
            manifest = json.load(f)
    except FileNotFoundError:
        raise CheckpointError("no manifest") from None
    except (OSError, ValueError) as e:
        raise CheckpointError(f"unreadable manifest: {e}") from None
    checks = [(os.path.join(path, rel), rel, v) for rel, v in manifest.get("files", {}).items()]
    root = external_root or path
    checks += [(os.path.join(root, rel), rel, v)
               for rel, v in manifest.get("external", {}).items()]
    for full, rel, (size, sha) in checks:
        if not os.path.isfile(full):
            raise CheckpointError(f"missing file {rel}")
        actual = os.path.getsize(full)
        if actual != size:
            raise CheckpointError(f"{rel} has {actual} bytes, expected {size} (truncated?)")
        if sha256_file(full) != sha:
            raise CheckpointError(f"{rel} does not match its SHA-256")
    return manifest


_NAME = re.compile(r"ckpt-(\d+)-(\d+)-([01])")


class Checkpoints:
    """The checkpoints of one job under ``root``; keeps the newest ``keep``."""

    def __init__(self, root: str, external_root: str, keep: int = 2,
                 log: Callable[[str], None] = print):
        self.root = root
        self.external_root = external_root
        self.keep = keep
        self.log = log
        os.makedirs(root, exist_ok=True)

    @staticmethod
    def name(stage: int, env_steps: int, end: bool) -> str:
        return f"ckpt-{stage:02d}-{env_steps:012d}-{int(end)}"

    @staticmethod
    def parse(name: str) -> tuple[int, int, bool] | None:
        """(stage, env steps, end) of a :meth:`name`; None for any other name."""
        m = _NAME.fullmatch(name)
        return (int(m[1]), int(m[2]), m[3] == "1") if m else None

    def names(self) -> list[str]:
        return sorted(n for n in os.listdir(self.root) if n.startswith("ckpt-"))

    def save(self, stage: int, env_steps: int, end: bool, writer: Callable[[str], None],
             meta: dict[str, Any], external: dict[str, tuple[int, str]] | None = None) -> str:
        final = os.path.join(self.root, self.name(stage, env_steps, end))
        write_checkpoint_dir(final, writer, meta, external)
        for old in self.names()[:-self.keep]:
            shutil.rmtree(os.path.join(self.root, old), ignore_errors=True)
        return final

    def manifests(self) -> list[dict[str, Any]]:
        out = []
        for n in self.names():
            try:
                with open(os.path.join(self.root, n, MANIFEST)) as f:
                    out.append(json.load(f))
            except (OSError, ValueError):
                pass
        return out

    def latest_good(self) -> tuple[str, dict[str, Any]] | None:
        """Newest checkpoint that verifies; damaged ones are set aside with a warning."""
        for n in reversed(self.names()):
            path = os.path.join(self.root, n)
            try:
                return path, verify(path, self.external_root)
            except CheckpointError as e:
                aside = os.path.join(self.root, f"damaged-{n}-{int(time.time())}")
                os.rename(path, aside)
                self.log(f"checkpoint {n} is damaged ({e}); set aside as "
                         f"{os.path.basename(aside)}, falling back to the previous one")
        return None

    def clear(self) -> None:
        for n in os.listdir(self.root):
            p = os.path.join(self.root, n)
            shutil.rmtree(p, ignore_errors=True) if os.path.isdir(p) else os.remove(p)


class FileLock:
    """An exclusive ``flock`` on a file (released by the kernel if the holder dies)."""

    def __init__(self, path: str):
        self.path = path
        self.fd: int | None = None

    def acquire(self, timeout: float | None = None, poll: float = 0.2) -> bool:
        os.makedirs(os.path.dirname(os.path.abspath(self.path)), exist_ok=True)
        self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            try:
                fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                os.ftruncate(self.fd, 0)
                os.write(self.fd, f"{os.getpid()}\n".encode())
                return True
            except BlockingIOError:
                if deadline is not None and time.monotonic() >= deadline:
                    os.close(self.fd)
                    self.fd = None
                    return False
                time.sleep(poll)

    @staticmethod
    def held(path: str) -> bool | None:
        """Whether some process holds the lock at ``path`` now (None: no such file); a
        probe that takes nothing and writes nothing."""
        try:
            fd = os.open(path, os.O_RDONLY)
        except FileNotFoundError:
            return None
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        else:
            fcntl.flock(fd, fcntl.LOCK_UN)
            return False
        finally:
            os.close(fd)

    def release(self) -> None:
        if self.fd is not None:
            try:
                fcntl.flock(self.fd, fcntl.LOCK_UN)
            finally:
                os.close(self.fd)
                self.fd = None

    def __enter__(self) -> "FileLock":
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()
