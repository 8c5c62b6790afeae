"""The runner of one job: ``run_job(job, options)`` runs its stages and returns its result.

The result holds the metrics, per-phase summaries, timings and library versions. A job
is a pure function of its request: every env episode is reset with a seed derived from (job
seed, stage, env index, episode number), the replay sampler has its own seeded generator,
evaluation uses ``ood_suite.eval_seeds(target, n)``, and the agent is seeded with the job
seed.

The pieces, in the order a job meets them:

- this module: the job directory and its lock, resuming from the last good checkpoint,
  the stage cache (identical phases shared between jobs), checkpoints, the result;
- :mod:`.learning`: a learning stage, the env-step loop (act, end episodes, train when
  due, log, checkpoint) and :class:`~.learning.StageState`, what it checkpoints;
- :mod:`.evaluation`: an evaluation stage;
- :mod:`.vector_envs`: the envs of a stage; :mod:`.metrics_log`: metrics.jsonl and
  TensorBoard; :mod:`.stopping`: SIGTERM and ``Interrupted``; :mod:`.seeding`.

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

import importlib.metadata as md
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from typing import Any, Callable, Mapping

import numpy as np

from ood_suite.evaluator import registry
from ood_suite.evaluator.agent import EVALUATE
from ood_suite.evaluator.checkpoint import (Checkpoints, FileLock, verify,
                                            write_checkpoint_dir)
from ood_suite.evaluator.evaluation import run_evaluation
from ood_suite.evaluator.learning import LearningStage, StageState
from ood_suite.evaluator.metrics_log import MetricsLog
from ood_suite.evaluator.protocols import Job, Stage, digest, hashed_config
from ood_suite.evaluator.replay import SequenceReplay
# imported from here by the leaderboard, bench and tests, as before the split
from ood_suite.evaluator.stopping import STOP, Interrupted, install_stop_signal  # noqa: F401
from ood_suite.evaluator.vector_envs import (env_kwargs_for, episode_length_hint,  # noqa: F401
                                             estimate_total_steps, make_stage_env,
                                             target_kwargs_for)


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


def job_dir(runs_dir: str, job: Job) -> str:
    """Where a job keeps its checkpoints, metrics and TensorBoard logs."""
    return os.path.join(runs_dir, "jobs", job.dirname)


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



# -- the job -----------------------------------------------------------------------
class JobRunner:
    """Runs the stages of one job; what the stages share (the agent, the phases so far,
    counters, the checkpoints) lives here."""

    def __init__(self, job: Job, options: RunOptions):
        self.job = job
        self.opts = options
        self.cfg = dict(job.config)
        self.seed = int(job.request.seed)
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
        self.opts.log(f"[{self.job.request.agent} {self.job.request.env_id} {self.job.protocol} "
                      f"s{self.seed}] {msg}")

    def report_progress(self, done_steps: int, phase: str, force: bool = False) -> None:
        """Tell ``options.progress`` (at most every ``progress_every_s``, unless forced)."""
        if self.opts.progress is None:
            return
        now = time.monotonic()
        if force or now - self._last_progress >= self.opts.progress_every_s:
            self._last_progress = now
            self.opts.progress({"key": self.job.key_str, "steps": int(done_steps),
                                "total": self.total_estimate, "updates": self.total_updates,
                                "last_return": self.last_return, "phase": phase})

    def steps_before(self, k: int) -> int:
        """Env steps of the stages before stage ``k``."""
        return sum(p["env_steps"] for p in self.phases[:k])

    # agent
    def ensure_agent(self, obs_space, act_space):
        """The job's agent, made on first use; later stages must have the same spaces."""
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
        env = make_stage_env(env_id, self.cfg, self.job.request.env_id)
        try:
            return env.observation_space, env.action_space
        finally:
            env.close()

    def check_action(self, action: Any, n: int) -> np.ndarray:
        """The agent's actions as float32 in [-1, 1]; a wrong shape or a NaN is an error."""
        a = np.asarray(action, dtype=np.float32)
        shape = (n,) + tuple(self.act_space.shape)
        if a.shape != shape:
            raise ValueError(f"agent.policy returned actions of shape {a.shape}; expected {shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError("agent.policy returned non-finite actions")
        return np.clip(a, -1.0, 1.0)

    # checkpoints
    def save_checkpoint(self, k: int, stage: Stage, end: bool, st: StageState | None,
                        replay: SequenceReplay | None, metrics: MetricsLog,
                        target: str | None = None) -> str | None:
        """Checkpoint stage ``k``: mid-stage (``st`` and the replay) or at its ``end``;
        with ``target``, a stage-cache entry there instead."""
        if not self.checkpointable:
            return None
        runner_state = {"job": self.job.key_str, "stage": k, "end": end,
                        "phases": self.phases, "stage_state": st.to_dict() if st else None,
                        "jsonl_offset": metrics.offset() if metrics else None,
                        # the TensorBoard step of the last record kept (a stage's end:
                        # all of its steps)
                        "global_step": (self.steps_before(k + 1) if end else
                                        self.steps_before(k) + (st.env_steps if st else 0))}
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
                "env_steps": st.env_steps if st else stage.steps}
        if target is not None:  # a stage-cache entry
            write_checkpoint_dir(target, writer, meta, None)
            return target
        path = self.ckpts.save(k, meta["env_steps"], end, writer, meta, external)
        if replay is not None:      # drop the replay chunks no checkpoint lists any more
            prefix = os.path.relpath(replay.persist_dir, self.dir) + os.sep
            needed = {os.path.basename(r) for m in self.ckpts.manifests()
                      for r in m.get("external", {}) if r.startswith(prefix)}
            replay.prune(needed)
        return path

    # stage cache
    def _cache_key(self, k: int) -> str:
        stages = [s.as_dict() for s in self.job.stages[:k + 1]]
        for d in stages:
            # a stage that got the target's kwargs (a pretraining too, where the target is
            # its own Train env) is not the phase another target's job runs on that env;
            # keyed only where given, so other keys, and the caches they name, stay
            shift = target_kwargs_for(d["env"], self.cfg, self.job.request.env_id)
            if shift:
                d["target_env_kwargs"] = shift
        return digest({"agent": self.job.agent_target, "code": self.job.code_version,
                       "seed": self.seed, "config": hashed_config(self.cfg),
                       "stages": stages}, 24)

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
                        self.ensure_agent(obs_space, act_space)
                    if self.agent_loaded_from is not None:
                        self.agent.load(self.agent_loaded_from)
                        self.agent_loaded_from = None
                    evaluation = run_evaluation(self, k, stage, metrics)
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
                        self.ensure_agent(*self._spaces_of(stage.env_id))
                    self.agent.load(os.path.join(entry, "agent"))
                    self.agent_loaded_from = None
                    summary["cached"] = True
                    summary["cache_key"] = key
                    del self.phases[k:]
                    self.phases.append(summary)
                    self.log(f"{stage.phase} on {stage.env_id}: reused from the stage cache")
                    self.save_checkpoint(k, stage, True, None, None, metrics)
                    self.report_progress(self.steps_before(k + 1), stage.phase, force=True)
                    return
            summary = LearningStage(self, k, stage, resume, metrics).run()
            del self.phases[k:]
            self.phases.append(summary)
            self.save_checkpoint(k, stage, True, None, None, metrics)
            if use_cache:
                self.save_checkpoint(k, stage, True, None, None, metrics, target=entry)
        finally:
            if lock is not None:
                lock.release()


def run_job(job: Job | Mapping[str, Any], options: RunOptions | None = None) -> dict[str, Any]:
    """Run one resolved job (or its ``to_dict()``) and return its result."""
    if not isinstance(job, Job):
        job = Job.from_dict(job)
    return JobRunner(job, options or RunOptions()).run()
