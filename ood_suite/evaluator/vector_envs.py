"""The envs of a stage: gym.make kwargs, vector envs, expected lengths, batched obs.

The runner resets every env itself, with seeds of its own (autoreset is off), and copies
the observations it keeps; the helpers at the end edit a batch of observations (an array,
or a dict of arrays for ``Dict`` spaces) row by row.
"""
from __future__ import annotations

import functools
import os
from typing import Any, Mapping

import numpy as np

from ood_suite import catalog
from ood_suite.evaluator.agent import EVALUATE
from ood_suite.evaluator.protocols import Job


def target_kwargs_for(env_id: str, config: Mapping[str, Any],
                      target_env_id: str | None) -> dict[str, Any]:
    """The ``target_env_kwargs`` a stage on ``env_id`` gets: all of them on the job's
    target env (a shift's severity, not applied to the Train env of pretraining — but to
    every stage of a target that is its own Train env), none elsewhere."""
    if target_env_id is None or catalog.bare_id(env_id) != catalog.bare_id(target_env_id):
        return {}
    return dict(config.get("target_env_kwargs") or {})


def env_kwargs_for(env_id: str, config: Mapping[str, Any],
                   target_env_id: str | None = None) -> dict[str, Any]:
    """gym.make kwargs of a stage's env: ``env_kwargs`` (every stage: image size, action
    repeat), then :func:`target_kwargs_for`, plus obs_mode for the suite."""
    import gymnasium as gym
    import ood_suite  # noqa: F401  (registers the IDs)
    kwargs = dict(config.get("env_kwargs") or {})
    kwargs.update(target_kwargs_for(env_id, config, target_env_id))
    if gym.spec(catalog.bare_id(env_id)).namespace == "OOD":
        kwargs.setdefault("obs_mode", config.get("obs_mode", "pixels"))
    return kwargs


def make_env(env_id: str, kwargs: dict, max_episode_steps: int | None,
             runner_pid: int | None = None):
    """One env; ``runner_pid`` is given to the env subprocesses of a vector env."""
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


def make_stage_env(env_id: str, config: Mapping[str, Any], target_env_id: str | None = None):
    """The single env a stage would step (to read its spaces without a vector env)."""
    return make_env(env_id, env_kwargs_for(env_id, config, target_env_id),
                    config.get("episode_steps"))


def make_vector_env(env_id: str, num_envs: int, config: Mapping[str, Any],
                    target_env_id: str | None = None):
    """A Gymnasium vector env with autoreset disabled (the runner resets with its seeds).

    One env runs in-process; several run in ``spawn`` subprocesses (a ``fork`` child of a
    process holding a GPU's EGL context is not known to render).
    """
    import gymnasium as gym
    from gymnasium.vector import AutoresetMode
    fn = functools.partial(make_env, env_id, env_kwargs_for(env_id, config, target_env_id),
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
        task = catalog.entry(env_id).task_info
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
    """Env steps of the whole job (an evaluation stage counts episodes: times their length)."""
    total = 0
    for s in job.stages:
        total += s.steps * episode_length_hint(s.env_id, job.config) if s.phase == EVALUATE \
            else s.steps
    return total


def take_rows(obs: Any, idx: np.ndarray) -> Any:
    """The observations of the envs ``idx``."""
    if isinstance(obs, Mapping):
        return {k: np.asarray(v)[idx] for k, v in obs.items()}
    return np.asarray(obs)[idx]


def put_rows(obs: Any, idx: np.ndarray, new: Any) -> Any:
    """``obs`` with the rows ``idx`` replaced by those of ``new`` (in place)."""
    if isinstance(obs, Mapping):
        for k in obs:
            obs[k][idx] = np.asarray(new[k])[idx]
        return obs
    obs[idx] = np.asarray(new)[idx]
    return obs


def copy_obs(obs: Any) -> Any:
    """A copy the runner owns (the vector env reuses its buffers: copy=False)."""
    if isinstance(obs, Mapping):
        return {k: np.array(v) for k, v in obs.items()}
    return np.array(obs)


def episode_success(infos: Mapping[str, Any], i: int) -> float | None:
    """Env ``i``'s ``is_success`` at its episode's end, or None where the env has none."""
    if "is_success" in infos and infos.get("_is_success", np.ones(i + 1, bool))[i]:
        return float(np.asarray(infos["is_success"])[i])
    return None
