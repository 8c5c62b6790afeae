"""One learning stage (pretrain, adapt or scratch): the env-step loop of a job.

Each step of the loop, in this order (:meth:`LearningStage.run`):

1. ``act``: the agent picks actions, the replay gets the transition, the envs step;
2. ``end_episodes``: finished episodes are recorded and their envs reset with the seeds
   they are due (``derive_seed`` of job seed, stage, env index and episode number);
3. ``train_when_due``: updates until ``updates / env steps`` reaches the train ratio;
4. ``log_when_due``: a metrics record every ``log_every`` env steps;
5. ``checkpoint_when_due`` and ``stop_if_asked``: a checkpoint every ``checkpoint_every``
   env steps at the next moment every env is at an episode boundary (so no env state is
   ever saved), and a stop there when SIGTERM asked for one.

All that a resumed stage needs besides the agent and the replay is :class:`StageState`.
"""
from __future__ import annotations

import dataclasses
import os
import shutil
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from ood_suite.evaluator.agent import EXPLORE
from ood_suite.evaluator.metrics_log import MetricsLog
from ood_suite.evaluator.protocols import Stage
from ood_suite.evaluator.replay import SequenceReplay
from ood_suite.evaluator.seeding import derive_seed
from ood_suite.evaluator.stopping import STOP, Interrupted
from ood_suite.evaluator.vector_envs import copy_obs, make_vector_env, put_rows, take_rows

if TYPE_CHECKING:
    from ood_suite.evaluator.runner import JobRunner


@dataclass
class StageState:
    """The stage's own state, checkpointed as ``stage_state`` of runner.json (its fields
    are that JSON object's keys, in its order)."""
    env_steps: int = 0
    updates: int = 0
    ep_count: list[int] = field(default_factory=list)   # episodes begun, per env
    returns: list[float] = field(default_factory=list)  # of every finished episode
    lengths: list[int] = field(default_factory=list)
    rng: dict[str, Any] = field(default_factory=dict)   # the replay sampler's generator
    next_ckpt: int = 0                                  # env steps of the next checkpoint
    next_log: int = 0                                   # ... and of the next log record
    wall_s: float = 0.0                                 # before this process (resumes)
    accum: dict[str, float] = field(default_factory=dict)      # train outputs since the
    accum_n: int = 0                                            # last log record, summed
    accum_all: dict[str, float] = field(default_factory=dict)  # ... over the stage
    accum_all_n: int = 0
    resumed_at: list[int] = field(default_factory=list)        # env steps of each resume

    @classmethod
    def fresh(cls, num_envs: int, rng_state: dict[str, Any], checkpoint_every: int,
              log_every: int) -> "StageState":
        return cls(ep_count=[0] * num_envs, rng=rng_state, next_ckpt=checkpoint_every,
                   next_log=log_every)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "StageState":
        return cls(**d)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def add_train_outputs(self, out: dict[str, Any]) -> None:
        """Sum one update's numeric outputs (the others, e.g. strings, are not logged)."""
        for key, v in out.items():
            try:
                v = float(v)
            except (TypeError, ValueError):
                continue
            self.accum[key] = self.accum.get(key, 0.0) + v
            self.accum_all[key] = self.accum_all.get(key, 0.0) + v
        self.accum_n += 1
        self.accum_all_n += 1


class _EmptyNpz(dict):
    """Stands for replay_tail.npz where a checkpoint has none (nothing was buffered)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


class LearningStage:
    """Stage ``k`` of ``runner``'s job, a learning phase; ``run`` returns its summary."""

    def __init__(self, runner: "JobRunner", k: int, stage: Stage, resume: dict | None,
                 metrics: MetricsLog):
        self.runner, self.k, self.stage, self.metrics = runner, k, stage, metrics
        self.resume = resume            # runner.json of a mid-stage checkpoint, or None
        self.cfg = runner.cfg
        self.n = int(self.cfg["num_envs"])

    def run(self) -> dict[str, Any]:
        self.envs = make_vector_env(self.stage.env_id, self.n, self.cfg,
                                    self.runner.job.request.env_id)
        try:
            self._begin()
            while self.st.env_steps < self.stage.steps:
                reward, terminated, done = self._act()
                if done.any():
                    self._end_episodes(done, reward, terminated)
                self._train_when_due()
                self._log_when_due()
                self.runner.report_progress(self._global_step(), self.stage.phase)
                stopping = STOP.reason is not None and done.all()
                self._warn_if_checkpoint_overdue(done)
                self._checkpoint_when_due(done, stopping)
                self._stop_if_asked(stopping)
            return self._finish()
        finally:
            self.envs.close()

    # -- setup -------------------------------------------------------------------------
    def _begin(self) -> None:
        """The agent, the replay and the stage state: fresh, or as at the checkpoint."""
        runner, cfg, n, k, stage = self.runner, self.cfg, self.n, self.k, self.stage
        agent = self.agent = runner.ensure_agent(self.envs.single_observation_space,
                                                 self.envs.single_action_space)
        if runner.agent_loaded_from is not None:  # resuming: the checkpointed agent
            agent.load(runner.agent_loaded_from)
            runner.agent_loaded_from = None
        replay_dir = os.path.join(runner.dir, "replay", f"stage{k:02d}")
        self.replay = None
        if agent.needs_replay:
            self.replay = SequenceReplay(
                n, cfg["replay_capacity"], cfg["seq_len"], rewarded=stage.rewarded,
                chunk=int(cfg["replay_chunk"]),
                persist_dir=replay_dir if runner.checkpointable else None)
        info = {"total_steps": stage.steps, "env_id": stage.env_id, "num_envs": n,
                "stage": k, "rewarded": stage.rewarded}
        if self.resume is not None:
            st = StageState.from_dict(self.resume["stage_state"])
            if self.replay is not None:
                self._restore_replay()
            agent.resume_phase(stage.phase, **info)
            runner.log(f"{stage.phase}: resumed at env step {st.env_steps}")
            st.resumed_at = st.resumed_at + [st.env_steps]
        else:
            shutil.rmtree(replay_dir, ignore_errors=True)
            if self.replay is not None and self.replay.persist_dir:
                os.makedirs(replay_dir, exist_ok=True)
            rng0 = np.random.default_rng(derive_seed(runner.seed, k, "replay"))
            st = StageState.fresh(n, rng0.bit_generator.state, int(cfg["checkpoint_every"]),
                                  int(cfg["log_every"]))
            agent.begin_phase(stage.phase, **info)
        self.st = st
        self.rng = np.random.default_rng()      # the replay sampler's, as checkpointed
        self.rng.bit_generator.state = st.rng
        runner.report_progress(self._global_step(), stage.phase, force=True)

        obs, _ = self.envs.reset(seed=[self._episode_seed(i) for i in range(n)])
        self.obs = copy_obs(obs)
        self.act_dim = int(np.prod(runner.act_space.shape))
        # what the replay stores with each observation: the reward and flags that led to it
        self.is_first = np.ones(n, bool)
        self.reward = np.zeros(n, np.float32)
        self.term = np.zeros(n, bool)
        self.no_last = np.zeros(n, bool)
        self.ep_ret = np.zeros(n, np.float64)
        self.ep_len = np.zeros(n, np.int64)
        self.policy_state = agent.initial_state(n)
        self.batch_steps = int(cfg["batch_size"]) * int(cfg["seq_len"])
        self.ratio, self.prefill = float(cfg["train_ratio"]), int(cfg["prefill"])
        self.t_start = time.monotonic()
        self.steps_start, self.updates_start = st.env_steps, st.updates
        self.last_log = (self.t_start, st.env_steps, st.updates)   # time, steps, updates
        self.wall0 = st.wall_s
        self.overdue_logged = False

    def _restore_replay(self) -> None:
        tail_path = os.path.join(self.runner.resume_path, "replay_tail.npz")
        with (np.load(tail_path) if os.path.exists(tail_path) else _EmptyNpz()) as tails:
            self.replay.restore(self.resume["replay"], tails)

    def _episode_seed(self, i: int) -> int:
        st, stage = self.st, self.stage
        return derive_seed(self.runner.seed, self.k, stage.phase, stage.env_id, i,
                           st.ep_count[i])

    def _global_step(self) -> int:
        """Env steps of the job so far (the TensorBoard step and the progress)."""
        return self.runner.steps_before(self.k) + self.st.env_steps

    # -- the steps of the loop ---------------------------------------------------------
    def _act(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One env step of every env; returns its reward, terminated and done flags."""
        action, self.policy_state = self.agent.policy(self.obs, self.is_first.copy(),
                                                      self.policy_state, EXPLORE)
        action = self.runner.check_action(action, self.n)
        if self.replay is not None:
            self.replay.add(self.obs, action, self.reward, self.is_first, self.term,
                            self.no_last)
        nobs, r, te, tr, _ = self.envs.step(action)
        r = np.asarray(r, np.float32)
        te, tr = np.asarray(te, bool), np.asarray(tr, bool)
        self.st.env_steps += self.n
        self.runner.run_steps += self.n
        self.ep_ret += r
        self.ep_len += 1
        self.obs = copy_obs(nobs)
        self.reward, self.term = r, te.copy()
        self.is_first[:] = False
        return r, te, te | tr

    def _end_episodes(self, done: np.ndarray, reward: np.ndarray,
                      terminated: np.ndarray) -> None:
        """Record the finished episodes and reset their envs with their next seeds."""
        st, n = self.st, self.n
        idx = np.flatnonzero(done)
        if self.replay is not None:     # the last observation closes each sequence
            self.replay.add(take_rows(self.obs, idx),
                            np.zeros((len(idx), self.act_dim), np.float32), reward[idx],
                            np.zeros(len(idx), bool), terminated[idx],
                            np.ones(len(idx), bool), streams=idx)
        for i in idx:
            st.returns.append(float(self.ep_ret[i]))
            st.lengths.append(int(self.ep_len[i]))
            st.ep_count[i] += 1
            self.runner.last_return = float(self.ep_ret[i])
        seeds = [self._episode_seed(i) if done[i] else None for i in range(n)]
        new, _ = self.envs.reset(seed=seeds, options={"reset_mask": done.copy()})
        self.obs = put_rows(self.obs, idx, new)
        self.is_first[idx] = True
        self.reward = self.reward.copy()    # the step's reward array went to the replay
        self.reward[idx] = 0.0
        self.term[idx] = False
        self.ep_ret[idx] = 0.0
        self.ep_len[idx] = 0

    def _train_when_due(self) -> None:
        """Updates until ``(env steps - prefill) * train_ratio`` replayed steps are due."""
        st, replay = self.st, self.replay
        if not (replay is not None and st.env_steps >= self.prefill and self.ratio > 0):
            return
        due = int((st.env_steps - self.prefill) * self.ratio // self.batch_steps)
        while st.updates < due and replay.can_sample():
            out = self.agent.train(replay.sample(int(self.cfg["batch_size"]), self.rng)) or {}
            st.updates += 1
            self.runner.total_updates += 1
            st.add_train_outputs(out)

    def _log_when_due(self) -> None:
        """A metrics record every ``log_every`` env steps and at the stage's end."""
        st, stage = self.st, self.stage
        if st.env_steps < st.next_log and st.env_steps < stage.steps:
            return
        st.next_log = st.env_steps + int(self.cfg["log_every"])
        now = time.monotonic()
        t_log, steps_log, updates_log = self.last_log
        dt = max(now - t_log, 1e-9)
        rec = {"phase": stage.phase, "stage": self.k, "env": stage.env_id,
               "env_steps": st.env_steps, "updates": st.updates,
               "episodes": len(st.returns),
               "episode_return": st.returns[-1] if st.returns else None,
               "env_steps_per_s": (st.env_steps - steps_log) / dt,
               "updates_per_s": (st.updates - updates_log) / dt}
        if st.accum_n:
            rec["train"] = {key: v / st.accum_n for key, v in st.accum.items()}
        scalars = {f"{stage.phase}/{key}": rec[key] for key in
                   ("episode_return", "env_steps_per_s", "updates_per_s")}
        scalars.update({f"{stage.phase}/train/{key}": v
                        for key, v in rec.get("train", {}).items()})
        self.metrics.write(rec, self._global_step(), scalars)
        st.accum, st.accum_n = {}, 0
        self.last_log = (now, st.env_steps, st.updates)

    def _warn_if_checkpoint_overdue(self, done: np.ndarray) -> None:
        st = self.st
        if (self.runner.checkpointable and not self.overdue_logged and not done.all()
                and st.env_steps >= st.next_ckpt + int(self.cfg["checkpoint_every"])):
            # episodes of different lengths never end together: no checkpoint
            self.overdue_logged = True
            self.runner.log(f"{self.stage.phase}: a checkpoint is overdue at {st.env_steps} "
                            f"env steps: checkpoints wait until every env's episode has "
                            f"ended at once, which these envs' episodes rarely do")

    def _checkpoint_when_due(self, done: np.ndarray, stopping: bool) -> None:
        """Checkpoint when due (or stopping) and every env is at an episode boundary."""
        st = self.st
        if (self.runner.checkpointable and done.all() and st.env_steps < self.stage.steps
                and (st.env_steps >= st.next_ckpt or stopping)):
            st.next_ckpt = st.env_steps + int(self.cfg["checkpoint_every"])
            st.rng = self.rng.bit_generator.state
            st.wall_s = self.wall0 + time.monotonic() - self.t_start
            self.runner.save_checkpoint(self.k, self.stage, False, st, self.replay,
                                        self.metrics)

    def _stop_if_asked(self, stopping: bool) -> None:
        st, runner = self.st, self.runner
        if stopping and st.env_steps < self.stage.steps:
            saved = ("checkpoint" if runner.checkpointable else
                     "no checkpoint (the agent cannot save)")
            raise Interrupted(f"stopped by {STOP.reason} in {self.stage.phase} at "
                              f"{st.env_steps} env steps; {saved}; give the "
                              f"same command again to resume")
        if (runner.opts.stop_after_env_steps is not None
                and runner.run_steps >= runner.opts.stop_after_env_steps):
            raise Interrupted(f"stopped after {runner.run_steps} env steps (testing hook)")

    # -- the end -----------------------------------------------------------------------
    def _finish(self) -> dict[str, Any]:
        """End the agent's phase; the stage's summary (a row of the job's ``phases``)."""
        st, stage = self.st, self.stage
        wall = self.wall0 + time.monotonic() - self.t_start
        self.agent.end_phase(stage.phase, env_steps=st.env_steps, updates=st.updates)
        rets = st.returns
        seg = max(time.monotonic() - self.t_start, 1e-9)
        return {"phase": stage.phase, "env": stage.env_id, "env_steps": st.env_steps,
                "updates": st.updates, "episodes": len(rets),
                "return_mean": float(np.mean(rets)) if rets else None,
                "return_last10": float(np.mean(rets[-10:])) if rets else None,
                "train_mean": {key: v / st.accum_all_n
                               for key, v in sorted(st.accum_all.items())},
                "wall_s": wall, "cached": False,
                "env_steps_per_s": (st.env_steps - self.steps_start) / seg,
                "updates_per_s": (st.updates - self.updates_start) / seg,
                "resumed_at": st.resumed_at}
