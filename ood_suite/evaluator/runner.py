"""The loop that runs one job: vector envs, replay, train ratio, checkpoints, logs.

``run_job(job, options)`` runs the stages of a resolved :class:`~protocols.Job` and returns
its result (metrics, per-phase summaries, timings, versions). It is a pure function of
the job: every env episode is reset with a seed derived from (job seed, stage, env
index, episode number), the replay sampler has its own seeded generator, evaluation uses
``ood_suite.eval_seeds(target, n)``, and the agent is seeded with the job seed.

Crash safety: checkpoints are taken every ``checkpoint_every`` env steps at the next
moment when every env is at an episode boundary (every episode end with one env; always
for the fixed-length DMC and Fetch episodes), and at the end of each learning phase. Env
state is therefore never needed: resuming resets the envs with the seeds they would
have received, so an interrupted job gives the same result as an uninterrupted one
(given an agent whose save/load is exact). The metrics JSONL is cut back to its length at
the checkpoint and TensorBoard is purged past the checkpoint's step, so no record is
written twice.
"""
from __future__ import annotations

import functools
import importlib.metadata as md
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import time
import zlib
from dataclasses import dataclass
from typing import Any, Callable, Mapping

import numpy as np

from ood_suite import catalog
from ood_suite.evaluator import registry
from ood_suite.evaluator.agent import EVAL, EVALUATE, EXPLORE
from ood_suite.evaluator.checkpoint import (Checkpoints, FileLock, verify,
                                            write_checkpoint_dir)
from ood_suite.evaluator.protocols import Job, Stage, digest, hashed_config
from ood_suite.evaluator.replay import SequenceReplay

_SALT = 0x0E7A1  # seed-derivation salt: part of the protocol (changing it changes results)


def derive_seed(*parts: Any) -> int:
    """A 32-bit seed from integers and strings (stable across machines and runs)."""
    ints = [p if isinstance(p, int) else zlib.crc32(str(p).encode()) for p in parts]
    return int(np.random.SeedSequence([_SALT, *ints]).generate_state(1)[0])


class Interrupted(RuntimeError):
    """A job stopped before its end: by a stop request (SIGTERM) after a checkpoint, or by
    the ``stop_after_env_steps`` testing hook (as if the process died)."""


class StopRequest:
    """Process-wide request to stop running jobs at their next safe point.

    Set by SIGTERM (``install_stop_signal``; what a cluster scheduler sends before it
    preempts) or by ``request``: a learning phase then checkpoints at the next moment
    every env is at an episode boundary and raises :class:`Interrupted`; the same command
    resumes from that checkpoint. An evaluation stage (not checkpointed) stops at its
    next episode boundary.
    """

    def __init__(self) -> None:
        self.reason: str | None = None

    def request(self, reason: str) -> None:
        self.reason = self.reason or reason

    def clear(self) -> None:
        self.reason = None


STOP = StopRequest()


def install_stop_signal(on_stop: Callable[[str], None] | None = None) -> Any:
    """SIGTERM → ``STOP.request("SIGTERM")`` (then ``on_stop``), in the main thread only.
    Returns the previous handler (to restore), or None where nothing was installed."""
    import signal
    import threading
    if threading.current_thread() is not threading.main_thread():
        return None

    def handler(signum, frame) -> None:
        STOP.request(signal.Signals(signum).name)
        if on_stop is not None:
            on_stop(STOP.reason)
    return signal.signal(signal.SIGTERM, handler)


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


@dataclass
class RunOptions:
    runs_dir: str = "runs"
    resume: bool = True               # continue from the last good checkpoint
    tensorboard: bool = True
    stage_cache: bool = True          # share identical phases between jobs (BENCHMARK.md,
                                      # "Interaction and training": Sharing)
    progress: Callable[[dict], None] | None = None
    log: Callable[[str], None] = _stderr
    stop_after_env_steps: int | None = None  # testing: stop as if killed after N env steps
    lock_timeout: float = 120.0
    progress_every_s: float = 0.5


# -- envs --------------------------------------------------------------------------
def job_dir(runs_dir: str, job: Job) -> str:
    """Where a job keeps its checkpoints, metrics and TensorBoard logs."""
    return os.path.join(runs_dir, "jobs", job.dirname)


def env_kwargs_for(env_id: str, config: Mapping[str, Any],
                   target_env_id: str | None = None) -> dict[str, Any]:
    """gym.make kwargs of a stage's env: ``env_kwargs`` (every stage: image size, action
    repeat), then ``target_env_kwargs`` if ``env_id`` is the job's target env (a shift's
    severity, not applied to the Train env of pretraining), plus obs_mode for the suite."""
    import gymnasium as gym
    import ood_suite  # noqa: F401  (registers the IDs)
    kwargs = dict(config.get("env_kwargs") or {})
    if target_env_id is not None and catalog.bare_id(env_id) == catalog.bare_id(target_env_id):
        kwargs.update(config.get("target_env_kwargs") or {})
    if gym.spec(catalog.bare_id(env_id)).namespace == "OOD":
        kwargs.setdefault("obs_mode", config.get("obs_mode", "pixels"))
    return kwargs


def _make_env(env_id: str, kwargs: dict, max_episode_steps: int | None,
              runner_pid: int | None = None):
    if runner_pid is not None and os.getpid() != runner_pid:
        # an env subprocess of the runner (AsyncVectorEnv also builds one env in the runner
        # itself, to read the spaces): SIGTERM is for the runner, which checkpoints and then
        # closes its envs; a worker dying first would break the pipe mid-episode
        import signal
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
    import gymnasium as gym
    import ood_suite  # noqa: F401
    if max_episode_steps is not None:
        kwargs = dict(kwargs, max_episode_steps=max_episode_steps)
    return gym.make(env_id, **kwargs)


def make_vector_env(env_id: str, num_envs: int, config: Mapping[str, Any],
                    target_env_id: str | None = None):
    """A Gymnasium vector env with autoreset disabled (the runner resets with its seeds).

    One env runs in-process; several run in ``spawn`` subprocesses (a ``fork`` child of a
    process holding a GPU's EGL context is not known to render).
    """
    import gymnasium as gym
    from gymnasium.vector import AutoresetMode
    fn = functools.partial(_make_env, env_id, env_kwargs_for(env_id, config, target_env_id),
                           config.get("episode_steps"))
    # copy=False: the runner copies what it keeps (one copy per step, not two)
    if num_envs == 1:
        return gym.vector.SyncVectorEnv([fn], copy=False, autoreset_mode=AutoresetMode.DISABLED)
    worker_fn = functools.partial(fn, runner_pid=os.getpid())
    return gym.vector.AsyncVectorEnv([worker_fn] * num_envs, context="spawn",
                                     shared_memory=True, copy=False,
                                     autoreset_mode=AutoresetMode.DISABLED)


def episode_length_hint(env_id: str, config: Mapping[str, Any]) -> int:
    """Expected episode length in agent steps (progress ETA only)."""
    if config.get("episode_steps"):
        return int(config["episode_steps"])
    try:
        task = catalog.entry(env_id).spec
    except KeyError:
        task = None
    try:
        if task is not None:
            return task.agent_steps((config.get("env_kwargs") or {}).get("action_repeat"))
        import gymnasium as gym
        steps = gym.spec(catalog.bare_id(env_id)).max_episode_steps   # another env: its TimeLimit
        if steps:
            return int(steps)
    except Exception:
        pass
    return 500


def estimate_total_steps(job: Job) -> int:
    total = 0
    for s in job.stages:
        total += s.steps * episode_length_hint(s.env_id, job.config) if s.phase == EVALUATE \
            else s.steps
    return total


def _take(obs: Any, idx: np.ndarray) -> Any:
    if isinstance(obs, Mapping):
        return {k: np.asarray(v)[idx] for k, v in obs.items()}
    return np.asarray(obs)[idx]


def _put(obs: Any, idx: np.ndarray, new: Any) -> Any:
    if isinstance(obs, Mapping):
        for k in obs:
            obs[k][idx] = np.asarray(new[k])[idx]
        return obs
    obs[idx] = np.asarray(new)[idx]
    return obs


def _copy_obs(obs: Any) -> Any:
    if isinstance(obs, Mapping):
        return {k: np.array(v) for k, v in obs.items()}
    return np.array(obs)


def _success(infos: Mapping[str, Any], i: int) -> float | None:
    if "is_success" in infos and infos.get("_is_success", np.ones(i + 1, bool))[i]:
        return float(np.asarray(infos["is_success"])[i])
    return None


# -- versions ----------------------------------------------------------------------
def library_versions() -> dict[str, str]:
    out = {"python": platform.python_version(), "platform": platform.platform()}
    for dist in ("ood-suite", "numpy", "gymnasium", "mujoco", "dm-control",
                 "gymnasium-robotics", "torch", "ray"):
        try:
            out[dist] = md.version(dist)
        except md.PackageNotFoundError:
            pass
    try:
        here = os.path.dirname(os.path.abspath(__file__))
        out["git"] = subprocess.run(["git", "-C", here, "rev-parse", "--short=12", "HEAD"],
                                    capture_output=True, text=True, timeout=5
                                    ).stdout.strip() or "none"
    except Exception:
        pass
    return out


# -- metrics -----------------------------------------------------------------------
class MetricsLog:
    """metrics.jsonl (+ TensorBoard) of a job; cut back to a checkpoint on resume."""

    def __init__(self, job_dir: str, tensorboard: bool, resume_offset: int | None,
                 purge_step: int | None, log: Callable[[str], None]):
        self.path = os.path.join(job_dir, "metrics.jsonl")
        tb_dir = os.path.join(job_dir, "tb")
        if resume_offset is None:
            open(self.path, "w").close()
            shutil.rmtree(tb_dir, ignore_errors=True)
        elif os.path.exists(self.path) and os.path.getsize(self.path) > resume_offset:
            with open(self.path, "r+") as f:
                f.truncate(resume_offset)
        self.f = open(self.path, "a")
        self.tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
                self.tb = SummaryWriter(tb_dir, purge_step=purge_step or None)
            except Exception as e:  # tensorboard is a dependency; never fail a job on it
                log(f"TensorBoard disabled: {type(e).__name__}: {e}")

    def write(self, record: dict[str, Any], step: int, scalars: Mapping[str, float]) -> None:
        self.f.write(json.dumps(record, default=float) + "\n")
        self.f.flush()
        if self.tb is not None:
            for k, v in scalars.items():
                if v is not None and math.isfinite(float(v)):
                    self.tb.add_scalar(k, float(v), step)

    def offset(self) -> int:
        self.f.flush()
        if self.tb is not None:
            self.tb.flush()
        return self.f.tell()

    def close(self) -> None:
        self.f.close()
        if self.tb is not None:
            self.tb.close()


# -- the job -----------------------------------------------------------------------
class JobRunner:
    def __init__(self, job: Job, options: RunOptions):
        self.job = job
        self.opts = options
        self.cfg = dict(job.config)
        self.seed = int(job.spec.seed)
        self.dir = job_dir(options.runs_dir, job)
        self.agent_cls = registry.load(job.agent_target)
        self.checkpointable = bool(self.agent_cls.supports_checkpoints())
        self.agent = None
        self.phases: list[dict[str, Any]] = []
        self.run_steps = 0              # env steps done by this process (testing hook)
        self.total_updates = 0
        self.last_return: float | None = None
        self._last_progress = 0.0
        self.total_estimate = estimate_total_steps(job)

    # logging / progress
    def log(self, msg: str) -> None:
        self.opts.log(f"[{self.job.spec.agent} {self.job.spec.env_id} {self.job.protocol} "
                      f"s{self.seed}] {msg}")

    def _progress(self, done_steps: int, phase: str, force: bool = False) -> None:
        if self.opts.progress is None:
            return
        now = time.monotonic()
        if force or now - self._last_progress >= self.opts.progress_every_s:
            self._last_progress = now
            self.opts.progress({"key": self.job.key_str, "steps": int(done_steps),
                                "total": self.total_estimate, "updates": self.total_updates,
                                "last_return": self.last_return, "phase": phase})

    def _prior_steps(self, k: int) -> int:
        return sum(p["env_steps"] for p in self.phases[:k])

    # agent
    def _ensure_agent(self, obs_space, act_space):
        if self.agent is None:
            self.agent = self.agent_cls(obs_space, act_space, dict(self.cfg), self.seed)
            self.obs_space, self.act_space = obs_space, act_space
            self._log_device()
        elif obs_space != self.obs_space or act_space != self.act_space:
            raise RuntimeError(f"env spaces changed between phases ({obs_space}, {act_space} "
                               f"vs {self.obs_space}, {self.act_space}); the agent cannot "
                               f"carry over")
        return self.agent

    def _log_device(self) -> None:
        """Say where a torch agent runs (its ``device`` attribute; others have none)."""
        dev = getattr(self.agent, "device", None)
        if dev is None:
            return
        what = str(dev)
        if what.startswith("cuda"):
            import torch
            what += f" ({torch.cuda.get_device_name(dev)})"
        seen = os.environ.get("CUDA_VISIBLE_DEVICES")
        self.log(f"agent on {what}" + ("" if seen is None else f", CUDA_VISIBLE_DEVICES={seen!r}"))

    def _spaces_of(self, env_id: str):
        env = _make_env(env_id, env_kwargs_for(env_id, self.cfg, self.job.spec.env_id),
                        self.cfg.get("episode_steps"))
        try:
            return env.observation_space, env.action_space
        finally:
            env.close()

    def _check_action(self, action: Any, n: int) -> np.ndarray:
        a = np.asarray(action, dtype=np.float32)
        shape = (n,) + tuple(self.act_space.shape)
        if a.shape != shape:
            raise ValueError(f"agent.policy returned actions of shape {a.shape}; expected {shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError("agent.policy returned non-finite actions")
        return np.clip(a, -1.0, 1.0)

    # checkpoints
    def _save(self, k: int, stage: Stage, end: bool, st: dict | None,
              replay: SequenceReplay | None, metrics: MetricsLog, target: str | None = None
              ) -> str | None:
        if not self.checkpointable:
            return None
        runner_state = {"job": self.job.key_str, "stage": k, "end": end,
                        "phases": self.phases, "stage_state": st,
                        "jsonl_offset": metrics.offset() if metrics else None,
                        # the TensorBoard step of the last record kept (a stage's end:
                        # all of its steps)
                        "global_step": (self._prior_steps(k + 1) if end else
                                        self._prior_steps(k) + (st["env_steps"] if st else 0))}
        external: dict[str, tuple[int, str]] = {}
        tails: dict[str, np.ndarray] = {}
        if replay is not None and not end:
            rmeta, tails = replay.state()
            runner_state["replay"] = rmeta
            rel = os.path.relpath(replay.persist_dir, self.dir)
            external = {os.path.join(rel, n): v for n, v in replay.external_files(rmeta).items()}

        def writer(tmp: str) -> None:
            self.agent.save(os.path.join(tmp, "agent"))
            if tails:
                np.savez(os.path.join(tmp, "replay_tail.npz"), **tails)
            with open(os.path.join(tmp, "runner.json"), "w") as f:
                json.dump(runner_state, f)

        meta = {"stage": k, "phase": stage.phase, "end": end,
                "env_steps": st["env_steps"] if st else stage.steps}
        if target is not None:  # a stage-cache entry
            write_checkpoint_dir(target, writer, meta, None)
            return target
        path = self.ckpts.save(k, meta["env_steps"], end, writer, meta, external)
        if replay is not None:
            prefix = os.path.relpath(replay.persist_dir, self.dir) + os.sep
            needed = {os.path.basename(r) for m in self.ckpts.manifests()
                      for r in m.get("external", {}) if r.startswith(prefix)}
            replay.prune(needed)
        return path

    # stage cache
    def _cache_key(self, k: int) -> str:
        return digest({"agent": self.job.agent_target, "code": self.job.code_version,
                       "seed": self.seed, "config": hashed_config(self.cfg),
                       "stages": [s.as_dict() for s in self.job.stages[:k + 1]]}, 24)

    # one learning stage
    def _learning_stage(self, k: int, stage: Stage, resume: dict | None,
                        metrics: MetricsLog) -> dict[str, Any]:
        cfg = self.cfg
        n = int(cfg["num_envs"])
        envs = make_vector_env(stage.env_id, n, cfg, self.job.spec.env_id)
        try:
            agent = self._ensure_agent(envs.single_observation_space, envs.single_action_space)
            if self.agent_loaded_from is not None:  # resuming: the checkpointed agent
                agent.load(self.agent_loaded_from)
                self.agent_loaded_from = None
            replay_dir = os.path.join(self.dir, "replay", f"stage{k:02d}")
            replay = None
            if agent.needs_replay:
                replay = SequenceReplay(n, cfg["replay_capacity"], cfg["seq_len"],
                                        rewarded=stage.rewarded, chunk=int(cfg["replay_chunk"]),
                                        persist_dir=replay_dir if self.checkpointable else None)
            info = {"total_steps": stage.steps, "env_id": stage.env_id, "num_envs": n,
                    "stage": k, "rewarded": stage.rewarded}
            if resume is not None:
                st = resume["stage_state"]
                if replay is not None:
                    with np.load(os.path.join(self.resume_path, "replay_tail.npz")) \
                            if os.path.exists(os.path.join(self.resume_path, "replay_tail.npz")) \
                            else _EmptyNpz() as tails:
                        replay.restore(resume["replay"], tails)
                agent.resume_phase(stage.phase, **info)
                self.log(f"{stage.phase}: resumed at env step {st['env_steps']}")
                st["resumed_at"] = st.get("resumed_at", []) + [st["env_steps"]]
            else:
                shutil.rmtree(replay_dir, ignore_errors=True)
                if replay is not None and replay.persist_dir:
                    os.makedirs(replay_dir, exist_ok=True)
                rng0 = np.random.default_rng(derive_seed(self.seed, k, "replay"))
                st = {"env_steps": 0, "updates": 0, "ep_count": [0] * n, "returns": [],
                      "lengths": [], "rng": rng0.bit_generator.state,
                      "next_ckpt": int(cfg["checkpoint_every"]), "next_log": int(cfg["log_every"]),
                      "wall_s": 0.0, "accum": {}, "accum_n": 0, "accum_all": {},
                      "accum_all_n": 0, "resumed_at": []}
                agent.begin_phase(stage.phase, **info)
            rng = np.random.default_rng()
            rng.bit_generator.state = st["rng"]
            self._progress(self._prior_steps(k) + st["env_steps"], stage.phase, force=True)

            def ep_seed(i: int) -> int:
                return derive_seed(self.seed, k, stage.phase, stage.env_id, i, st["ep_count"][i])

            obs, _ = envs.reset(seed=[ep_seed(i) for i in range(n)])
            obs = _copy_obs(obs)
            act_dim = int(np.prod(self.act_space.shape))
            is_first = np.ones(n, bool)
            reward = np.zeros(n, np.float32)
            term = np.zeros(n, bool)
            no_last = np.zeros(n, bool)
            ep_ret = np.zeros(n, np.float64)
            ep_len = np.zeros(n, np.int64)
            state = agent.initial_state(n)
            bt = int(cfg["batch_size"]) * int(cfg["seq_len"])
            ratio, prefill = float(cfg["train_ratio"]), int(cfg["prefill"])
            t_start, steps_start, upd_start = time.monotonic(), st["env_steps"], st["updates"]
            t_log, steps_log, upd_log = t_start, st["env_steps"], st["updates"]
            wall0 = st["wall_s"]
            overdue_logged = False
            while st["env_steps"] < stage.steps:
                action, state = agent.policy(obs, is_first.copy(), state, EXPLORE)
                action = self._check_action(action, n)
                if replay is not None:
                    replay.add(obs, action, reward, is_first, term, no_last)
                nobs, r, te, tr, _ = envs.step(action)
                r = np.asarray(r, np.float32)
                te, tr = np.asarray(te, bool), np.asarray(tr, bool)
                st["env_steps"] += n
                self.run_steps += n
                ep_ret += r
                ep_len += 1
                obs = _copy_obs(nobs)
                reward, term = r, te.copy()
                is_first[:] = False
                done = te | tr
                if done.any():
                    idx = np.flatnonzero(done)
                    if replay is not None:
                        replay.add(_take(obs, idx), np.zeros((len(idx), act_dim), np.float32),
                                   r[idx], np.zeros(len(idx), bool), te[idx],
                                   np.ones(len(idx), bool), streams=idx)
                    for i in idx:
                        st["returns"].append(float(ep_ret[i]))
                        st["lengths"].append(int(ep_len[i]))
                        st["ep_count"][i] += 1
                        self.last_return = float(ep_ret[i])
                    seeds = [ep_seed(i) if done[i] else None for i in range(n)]
                    new, _ = envs.reset(seed=seeds, options={"reset_mask": done.copy()})
                    obs = _put(obs, idx, new)
                    is_first[idx] = True
                    reward = reward.copy()
                    reward[idx] = 0.0
                    term[idx] = False
                    ep_ret[idx] = 0.0
                    ep_len[idx] = 0
                if replay is not None and st["env_steps"] >= prefill and ratio > 0:
                    due = int((st["env_steps"] - prefill) * ratio // bt)
                    while st["updates"] < due and replay.can_sample():
                        out = agent.train(replay.sample(int(cfg["batch_size"]), rng)) or {}
                        st["updates"] += 1
                        self.total_updates += 1
                        for key, v in out.items():
                            try:
                                v = float(v)
                            except (TypeError, ValueError):
                                continue
                            st["accum"][key] = st["accum"].get(key, 0.0) + v
                            st["accum_all"][key] = st["accum_all"].get(key, 0.0) + v
                        st["accum_n"] += 1
                        st["accum_all_n"] += 1
                if st["env_steps"] >= st["next_log"] or st["env_steps"] >= stage.steps:
                    st["next_log"] = st["env_steps"] + int(cfg["log_every"])
                    now = time.monotonic()
                    dt = max(now - t_log, 1e-9)
                    rec = {"phase": stage.phase, "stage": k, "env": stage.env_id,
                           "env_steps": st["env_steps"], "updates": st["updates"],
                           "episodes": len(st["returns"]),
                           "episode_return": st["returns"][-1] if st["returns"] else None,
                           "env_steps_per_s": (st["env_steps"] - steps_log) / dt,
                           "updates_per_s": (st["updates"] - upd_log) / dt}
                    if st["accum_n"]:
                        rec["train"] = {key: v / st["accum_n"] for key, v in st["accum"].items()}
                    scalars = {f"{stage.phase}/{key}": rec[key] for key in
                               ("episode_return", "env_steps_per_s", "updates_per_s")}
                    scalars.update({f"{stage.phase}/train/{key}": v
                                    for key, v in rec.get("train", {}).items()})
                    metrics.write(rec, self._prior_steps(k) + st["env_steps"], scalars)
                    st["accum"], st["accum_n"] = {}, 0
                    t_log, steps_log, upd_log = now, st["env_steps"], st["updates"]
                self._progress(self._prior_steps(k) + st["env_steps"], stage.phase)
                stopping = STOP.reason is not None and done.all()
                if (self.checkpointable and not overdue_logged and not done.all()
                        and st["env_steps"] >= st["next_ckpt"] + int(cfg["checkpoint_every"])):
                    # episodes of different lengths never end together: no checkpoint
                    overdue_logged = True
                    self.log(f"{stage.phase}: a checkpoint is overdue at {st['env_steps']} "
                             f"env steps: checkpoints wait until every env's episode has "
                             f"ended at once, which these envs' episodes rarely do")
                if (self.checkpointable and done.all() and st["env_steps"] < stage.steps
                        and (st["env_steps"] >= st["next_ckpt"] or stopping)):
                    st["next_ckpt"] = st["env_steps"] + int(cfg["checkpoint_every"])
                    st["rng"] = rng.bit_generator.state
                    st["wall_s"] = wall0 + time.monotonic() - t_start
                    self._save(k, stage, False, st, replay, metrics)
                if stopping and st["env_steps"] < stage.steps:
                    saved = ("checkpoint" if self.checkpointable else
                             "no checkpoint (the agent cannot save)")
                    raise Interrupted(f"stopped by {STOP.reason} in {stage.phase} at "
                                      f"{st['env_steps']} env steps; {saved}; give the "
                                      f"same command again to resume")
                if (self.opts.stop_after_env_steps is not None
                        and self.run_steps >= self.opts.stop_after_env_steps):
                    raise Interrupted(f"stopped after {self.run_steps} env steps (testing hook)")
            wall = wall0 + time.monotonic() - t_start
            agent.end_phase(stage.phase, env_steps=st["env_steps"], updates=st["updates"])
            rets = st["returns"]
            seg = max(time.monotonic() - t_start, 1e-9)
            summary = {"phase": stage.phase, "env": stage.env_id, "env_steps": st["env_steps"],
                       "updates": st["updates"], "episodes": len(rets),
                       "return_mean": float(np.mean(rets)) if rets else None,
                       "return_last10": float(np.mean(rets[-10:])) if rets else None,
                       "train_mean": {key: v / st["accum_all_n"]
                                      for key, v in sorted(st["accum_all"].items())},
                       "wall_s": wall, "cached": False,
                       "env_steps_per_s": (st["env_steps"] - steps_start) / seg,
                       "updates_per_s": (st["updates"] - upd_start) / seg,
                       "resumed_at": st["resumed_at"]}
            return summary
        finally:
            envs.close()

    def _eval_stage(self, k: int, stage: Stage, metrics: MetricsLog) -> dict[str, Any]:
        from ood_suite.seeds import eval_seeds
        n_eps = int(stage.steps)
        seeds = eval_seeds(catalog.bare_id(stage.env_id), n_eps)
        n = min(int(self.cfg["num_envs"]), n_eps)
        envs = make_vector_env(stage.env_id, n, self.cfg, self.job.spec.env_id)
        t0 = time.monotonic()
        try:
            agent = self._ensure_agent(envs.single_observation_space, envs.single_action_space)
            agent.begin_phase(EVALUATE, episodes=n_eps, env_id=stage.env_id, num_envs=n,
                              stage=k, eval_seeds=seeds)
            returns = [None] * n_eps
            lengths = [None] * n_eps
            succ: list[float | None] = [None] * n_eps
            slot = [-1] * n
            nxt = 0
            fillers = 0

            def assign(i: int) -> int:
                nonlocal nxt, fillers
                if nxt < n_eps:
                    slot[i] = nxt
                    nxt += 1
                    return seeds[slot[i]]
                slot[i] = -1  # all episodes handed out: keep the env busy, ignore it
                fillers += 1
                return derive_seed(self.seed, k, "filler", i, fillers)

            obs, _ = envs.reset(seed=[assign(i) for i in range(n)])
            obs = _copy_obs(obs)
            is_first = np.ones(n, bool)
            ep_ret = np.zeros(n, np.float64)
            ep_len = np.zeros(n, np.int64)
            state = agent.initial_state(n)
            finished, steps = 0, 0
            prior = self._prior_steps(k)
            while finished < n_eps:
                action, state = agent.policy(obs, is_first.copy(), state, EVAL)
                action = self._check_action(action, n)
                nobs, r, te, tr, infos = envs.step(action)
                steps += n
                ep_ret += np.asarray(r, np.float64)
                ep_len += 1
                obs = _copy_obs(nobs)
                is_first[:] = False
                done = np.asarray(te, bool) | np.asarray(tr, bool)
                if done.any():
                    idx = np.flatnonzero(done)
                    for i in idx:
                        j = slot[i]
                        if j >= 0:
                            returns[j], lengths[j] = float(ep_ret[i]), int(ep_len[i])
                            succ[j] = _success(infos, i)
                            finished += 1
                            self.last_return = returns[j]
                    if finished >= n_eps:
                        break
                    if STOP.reason is not None:     # evaluation is not checkpointed
                        raise Interrupted(f"stopped by {STOP.reason} during evaluation "
                                          f"({finished} of {n_eps} episodes); give the same "
                                          f"command again to rerun the evaluation")
                    new_seeds = [assign(i) if done[i] else None for i in range(n)]
                    new, _ = envs.reset(seed=new_seeds, options={"reset_mask": done.copy()})
                    obs = _put(obs, idx, new)
                    is_first[idx] = True
                    ep_ret[idx] = 0.0
                    ep_len[idx] = 0
                self._progress(prior + steps, EVALUATE)
            agent.end_phase(EVALUATE, episodes=n_eps)
        finally:
            envs.close()
        rets = np.asarray(returns, np.float64)
        has_succ = any(s is not None for s in succ)
        result = {"env": stage.env_id, "episodes": n_eps,
                  "return_mean": float(rets.mean()), "return_std": float(rets.std()),
                  "return_min": float(rets.min()), "return_max": float(rets.max()),
                  "success_rate": (float(np.mean([s or 0.0 for s in succ])) if has_succ
                                   else None),
                  "returns": [float(x) for x in rets], "lengths": lengths,
                  "successes": succ if has_succ else None, "eval_seeds": seeds}
        wall = time.monotonic() - t0
        rec = {"phase": EVALUATE, "stage": k, **{k2: v for k2, v in result.items()
                                                 if k2 not in ("eval_seeds",)}, "wall_s": wall}
        metrics.write(rec, prior + steps, {"evaluate/return_mean": result["return_mean"],
                                          "evaluate/success_rate": result["success_rate"]})
        self.phases.append({"phase": EVALUATE, "env": stage.env_id, "env_steps": steps,
                            "updates": 0, "episodes": n_eps, "wall_s": wall, "cached": False})
        return result

    # the whole job
    def run(self) -> dict[str, Any]:
        t0 = time.time()
        os.makedirs(self.dir, exist_ok=True)
        lock = FileLock(os.path.join(self.dir, ".lock"))
        if not lock.acquire(timeout=self.opts.lock_timeout):
            raise RuntimeError(f"job directory {self.dir} is locked by another process")
        try:
            return self._run(t0)
        finally:
            lock.release()

    def _run(self, t0: float) -> dict[str, Any]:
        with open(os.path.join(self.dir, "job.json"), "w") as f:
            json.dump(self.job.to_dict(), f, indent=1, default=str)
        self.ckpts = Checkpoints(os.path.join(self.dir, "ckpt"), external_root=self.dir,
                                 log=self.log)
        if not self.opts.resume:
            self.ckpts.clear()
            shutil.rmtree(os.path.join(self.dir, "replay"), ignore_errors=True)
        found = self.ckpts.latest_good() if (self.checkpointable and self.opts.resume) else None
        start, resume, self.resume_path, self.agent_loaded_from = 0, None, None, None
        offset = purge = None
        if found is not None:
            path, _ = found
            with open(os.path.join(path, "runner.json")) as f:
                rs = json.load(f)
            if rs.get("job") != self.job.key_str:
                raise RuntimeError(f"checkpoint {path} belongs to another job")
            self.phases = rs["phases"]
            self.resume_path = path
            self.agent_loaded_from = os.path.join(path, "agent")
            # purge TensorBoard events after the last kept record (the JSONL keeps it)
            offset, purge = rs["jsonl_offset"], rs["global_step"] + 1
            start = rs["stage"] + (1 if rs["end"] else 0)
            resume = None if rs["end"] else rs
            self.log(f"resuming from {os.path.basename(path)}")
        metrics = MetricsLog(self.dir, self.opts.tensorboard, offset, purge, self.log)
        evaluation = None
        try:
            for k in range(start, len(self.job.stages)):
                stage = self.job.stages[k]
                if stage.phase == EVALUATE:
                    if self.agent is None:
                        obs_space, act_space = self._spaces_of(stage.env_id)
                        self._ensure_agent(obs_space, act_space)
                    if self.agent_loaded_from is not None:
                        self.agent.load(self.agent_loaded_from)
                        self.agent_loaded_from = None
                    evaluation = self._eval_stage(k, stage, metrics)
                    continue
                self._run_learning(k, stage, resume if k == start else None, metrics)
        finally:
            metrics.close()
        shutil.rmtree(os.path.join(self.dir, "replay"), ignore_errors=True)
        result = {"metrics": evaluation or {}, "phases": self.phases,
                  "timings": {"wall_s": time.time() - t0,
                              "phases_wall_s": sum(p.get("wall_s", 0.0) for p in self.phases)},
                  "versions": library_versions(), "job_dir": self.dir,
                  "checkpointable": self.checkpointable}
        with open(os.path.join(self.dir, "result.json"), "w") as f:
            json.dump(result, f, indent=1, default=float)
        return result

    def _run_learning(self, k: int, stage: Stage, resume: dict | None,
                      metrics: MetricsLog) -> None:
        use_cache = self.checkpointable and self.opts.stage_cache
        lock = None
        if use_cache:
            key = self._cache_key(k)
            cdir = os.path.join(self.opts.runs_dir, "cache")
            entry = os.path.join(cdir, key)
            lock = FileLock(os.path.join(cdir, f"{key}.lock"))
            if not lock.acquire(timeout=0):
                self.log(f"{stage.phase}: waiting for another job that computes the same phase")
                lock.acquire()
        try:
            if use_cache and os.path.isdir(entry):
                try:
                    verify(entry)
                    with open(os.path.join(entry, "runner.json")) as f:
                        summary = dict(json.load(f)["phases"][k])
                except Exception as e:  # a damaged cache entry is recomputed
                    self.log(f"stage cache entry {key} unusable ({e}); recomputing")
                    shutil.rmtree(entry, ignore_errors=True)
                else:
                    if self.agent is None:
                        self._ensure_agent(*self._spaces_of(stage.env_id))
                    self.agent.load(os.path.join(entry, "agent"))
                    self.agent_loaded_from = None
                    summary["cached"] = True
                    summary["cache_key"] = key
                    del self.phases[k:]
                    self.phases.append(summary)
                    self.log(f"{stage.phase} on {stage.env_id}: reused from the stage cache")
                    self._save(k, stage, True, None, None, metrics)
                    self._progress(self._prior_steps(k + 1), stage.phase, force=True)
                    return
            summary = self._learning_stage(k, stage, resume, metrics)
            del self.phases[k:]
            self.phases.append(summary)
            self._save(k, stage, True, None, None, metrics)
            if use_cache:
                self._save(k, stage, True, None, None, metrics, target=entry)
        finally:
            if lock is not None:
                lock.release()


class _EmptyNpz(dict):
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def run_job(job: Job | Mapping[str, Any], options: RunOptions | None = None) -> dict[str, Any]:
    """Run one resolved job (or its ``to_dict()``) and return its result."""
    if not isinstance(job, Job):
        job = Job.from_dict(job)
    return JobRunner(job, options or RunOptions()).run()
