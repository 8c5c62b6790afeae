"""An evaluation stage: ``n`` episodes on the target env with ``ood_suite.eval_seeds``.

Episodes are handed to the vector env's slots in seed order; once all are handed out, a
slot that frees up runs a filler episode (seeded, ignored) so that the vector env keeps
stepping every env. Evaluation is not checkpointed: a stopped one is run again.
"""
from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import numpy as np

from ood_suite import catalog
from ood_suite.evaluator.agent import EVAL, EVALUATE
from ood_suite.evaluator.metrics_log import MetricsLog
from ood_suite.evaluator.protocols import Stage
from ood_suite.evaluator.seeding import derive_seed
from ood_suite.evaluator.stopping import STOP, Interrupted
from ood_suite.evaluator.vector_envs import copy_obs, episode_success, make_vector_env, put_rows

if TYPE_CHECKING:
    from ood_suite.evaluator.runner import JobRunner


def run_evaluation(runner: "JobRunner", k: int, stage: Stage,
                   metrics: MetricsLog) -> dict[str, Any]:
    """Evaluate ``runner``'s agent in stage ``k``; returns the job's metrics."""
    from ood_suite.seeds import eval_seeds
    n_eps = int(stage.steps)
    seeds = eval_seeds(catalog.bare_id(stage.env_id), n_eps)
    n = min(int(runner.cfg["num_envs"]), n_eps)
    envs = make_vector_env(stage.env_id, n, runner.cfg, runner.job.request.env_id)
    t0 = time.monotonic()
    try:
        agent = runner.ensure_agent(envs.single_observation_space, envs.single_action_space)
        agent.begin_phase(EVALUATE, episodes=n_eps, env_id=stage.env_id, num_envs=n,
                          stage=k, eval_seeds=seeds)
        returns = [None] * n_eps
        lengths = [None] * n_eps
        succ: list[float | None] = [None] * n_eps
        slot = [-1] * n            # the episode each env runs (-1: a filler)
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
            return derive_seed(runner.seed, k, "filler", i, fillers)

        obs, _ = envs.reset(seed=[assign(i) for i in range(n)])
        obs = copy_obs(obs)
        is_first = np.ones(n, bool)
        ep_ret = np.zeros(n, np.float64)
        ep_len = np.zeros(n, np.int64)
        state = agent.initial_state(n)
        finished, steps = 0, 0
        prior = runner.steps_before(k)
        while finished < n_eps:
            action, state = agent.policy(obs, is_first.copy(), state, EVAL)
            action = runner.check_action(action, n)
            nobs, r, te, tr, infos = envs.step(action)
            steps += n
            ep_ret += np.asarray(r, np.float64)
            ep_len += 1
            obs = copy_obs(nobs)
            is_first[:] = False
            done = np.asarray(te, bool) | np.asarray(tr, bool)
            if done.any():
                idx = np.flatnonzero(done)
                for i in idx:
                    j = slot[i]
                    if j >= 0:
                        returns[j], lengths[j] = float(ep_ret[i]), int(ep_len[i])
                        succ[j] = episode_success(infos, i)
                        finished += 1
                        runner.last_return = returns[j]
                if finished >= n_eps:
                    break
                if STOP.reason is not None:     # evaluation is not checkpointed
                    raise Interrupted(f"stopped by {STOP.reason} during evaluation "
                                      f"({finished} of {n_eps} episodes); give the same "
                                      f"command again to rerun the evaluation")
                new_seeds = [assign(i) if done[i] else None for i in range(n)]
                new, _ = envs.reset(seed=new_seeds, options={"reset_mask": done.copy()})
                obs = put_rows(obs, idx, new)
                is_first[idx] = True
                ep_ret[idx] = 0.0
                ep_len[idx] = 0
            runner.report_progress(prior + steps, EVALUATE)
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
    runner.phases.append({"phase": EVALUATE, "env": stage.env_id, "env_steps": steps,
                          "updates": 0, "episodes": n_eps, "wall_s": wall, "cached": False})
    return result
