"""The Gymnasium layer shared by every family of the suite.

A subclass provides the simulator (`_build`), the episode start (`_reset_sim`), one agent
step (`_step_sim`), a camera frame (`_render_frame`) and the state vector (`_state`); this
class owns everything users rely on being the same everywhere: spaces, kwargs validation,
one seeded ``np.random.Generator`` per env, the episode context, action checks and
``info["context"]``.
"""
from __future__ import annotations

import atexit
import math
import os
import pathlib
import weakref
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from ood_suite import catalog, shifts


# Envs still open at interpreter exit are closed while EGL is alive: a renderer freed
# later by the garbage collector (after dm_control's exit hook terminated the shared EGL
# display) makes EGL raise noisy errors. atexit runs hooks last-in first-out, so the hook
# is re-armed after each env's first render, i.e. after any GL library's own hook.
_OPEN_ENVS: "weakref.WeakSet[OODEnv]" = weakref.WeakSet()


def _close_open_envs() -> None:
    for env in list(_OPEN_ENVS):
        env.close()


def _rearm_exit_hook() -> None:
    atexit.unregister(_close_open_envs)
    atexit.register(_close_open_envs)


# Forking after GL: software Mesa (llvmpipe) rasterises on worker threads, which a forked
# child does not inherit; its first render then waits for them forever. With
# LP_NUM_THREADS=0 (``import ood_suite`` sets it unless the user did) llvmpipe rasterises on
# the calling thread and a forked child renders like any process, for the same CPU time
# per step (a lone env with a spare core loses up to 1.24x wall: bench/render_threads.py).
# Any other GL (a GPU driver, llvmpipe with threads) is not known to survive a fork: a
# child forked after it refuses to render with a clear error instead of hanging. spawn /
# forkserver children start clean either way.
_GL_FORK_SAFE: bool | None = None  # None before the first context; then: survives a fork?
_FORKED_AFTER_GL = False           # this is a child forked after a GL that does not


def _after_fork_in_child() -> None:
    global _FORKED_AFTER_GL
    _FORKED_AFTER_GL = _FORKED_AFTER_GL or _GL_FORK_SAFE is False


os.register_at_fork(after_in_child=_after_fork_in_child)


def _gl_survives_fork() -> bool:
    """Whether the current GL context's driver is llvmpipe without raster threads (the one
    GL measured to survive a fork). Called with the process's first context current."""
    try:
        from OpenGL import GL
        renderer = GL.glGetString(GL.GL_RENDERER) or b""
        threads = [pathlib.Path(f"/proc/self/task/{t}/comm").read_text()
                   for t in os.listdir("/proc/self/task")]
    except Exception:           # no current context, no PyOpenGL, no /proc: not known safe
        return False
    return b"llvmpipe" in renderer and not any(t.startswith("llvmpipe") for t in threads)


FORK_ERROR = ("this process was forked from one that had already rendered with a GL that "
              "does not survive a fork (a GPU driver, or llvmpipe with LP_NUM_THREADS other "
              "than 0), so rendering here would hang; start workers with 'spawn' or "
              "'forkserver': gym.make_vec(id, n) (the suite's vector entry point does), or "
              "gym.make_vec(id, n, vectorization_mode='async', vector_kwargs={'context': "
              "'spawn'}), or multiprocessing.set_start_method('spawn')")


def gl_started() -> None:
    """Called by a family just before it makes a GL context (first render of an env)."""
    if _FORKED_AFTER_GL:
        raise RuntimeError(FORK_ERROR)


def gl_made(env: "OODEnv") -> None:
    """Called by a family right after it made a GL context (still current). The first one
    tells whether this GL survives a fork; and the GL libraries have just registered their
    exit hooks (mujoco.egl's eglTerminate among them), so ours goes after them and runs
    first."""
    global _GL_FORK_SAFE
    if _GL_FORK_SAFE is None:
        _GL_FORK_SAFE = _gl_survives_fork()
    _OPEN_ENVS.add(env)
    _rearm_exit_hook()


def _rebuild(cls, task: str, variant: str, kwargs: dict, snapshot: dict) -> "OODEnv":
    env = cls(task, variant, **kwargs)
    env._restore(snapshot)
    return env


class OODEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(self, task: str, variant: str, *, obs_mode: str = "pixels", size: int = 64,
                 render_mode: str | None = None, **shift_kwargs: Any):
        if obs_mode not in shifts.OBS_MODES:
            raise ValueError(f"obs_mode={obs_mode!r}; valid: {', '.join(shifts.OBS_MODES)}")
        if not (isinstance(size, (int, np.integer)) and 16 <= size <= 1024):
            raise ValueError(f"size={size!r} is out of range; valid: integers in [16, 1024]")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r}; valid: None, 'rgb_array'")
        if task not in catalog.TASKS:
            raise ValueError(f"task={task!r}; valid: {', '.join(catalog.TASKS)}")
        if variant not in catalog.VARIANTS:
            raise ValueError(f"variant={variant!r}; valid: {', '.join(catalog.VARIANTS)}")
        if catalog.Entry(task, variant) not in catalog.ENTRIES:
            raise ValueError(f"{variant} does not exist for {task}: "
                             f"OOD/{task}-{variant}-v0 is not in the catalog (ood-suite list)")
        if _FORKED_AFTER_GL and (obs_mode != "state" or render_mode is not None):
            raise RuntimeError(FORK_ERROR)
        self.task, self.variant = task, variant
        # what pickle rebuilds the env from (see __reduce__); families add theirs first
        self._init_kwargs = {**getattr(self, "_init_kwargs", {}), "obs_mode": obs_mode,
                             "size": size, "render_mode": render_mode, **shift_kwargs}
        self.spec_entry = catalog.Entry(task, variant)
        self.params = shifts.resolve_params(task, variant, shift_kwargs)
        self.obs_mode, self.size, self.render_mode = obs_mode, int(size), render_mode
        self._build()
        self.editor = shifts.ModelEditor(self.model)
        self.context: shifts.Context = shifts.Context()
        self._needs_reset = True

        n_act = self._action_dim()
        self.action_space = gym.spaces.Box(-1.0, 1.0, (n_act,), np.float32)
        self._action_shape = self.action_space.shape   # read every step: no property call
        pixels = gym.spaces.Box(0, 255, (self.size, self.size, 3), np.uint8)
        state = gym.spaces.Box(-np.inf, np.inf, (self._state_dim(),), np.float64)
        self.observation_space = {"pixels": pixels, "state": state,
                                  "both": gym.spaces.Dict(pixels=pixels, state=state)}[obs_mode]

    # ---- the live model, the Gymnasium MuJoCo convention ------------------------------
    @property
    def model(self) -> mujoco.MjModel:
        raise NotImplementedError

    @property
    def data(self) -> mujoco.MjData:
        raise NotImplementedError

    # ---- family hooks ------------------------------------------------------------------
    def _build(self) -> None:
        raise NotImplementedError

    def _action_dim(self) -> int:
        raise NotImplementedError

    def _state_dim(self) -> int:
        raise NotImplementedError

    def _apply_context(self, ctx: dict[str, Any]) -> None:
        """Write the context into the model (after ``editor.restore()``); may add to ctx."""
        raise NotImplementedError

    def _reset_sim(self, ctx: dict[str, Any]) -> None:
        raise NotImplementedError

    def _step_sim(self, action: np.ndarray, values: list[float]
                  ) -> tuple[float, bool, bool, dict[str, Any]]:
        """One agent step of the checked ``action`` (float32, in [-1, 1]); ``values`` is
        the same action as Python floats."""
        raise NotImplementedError

    def _render_frame(self, size: int) -> np.ndarray:
        raise NotImplementedError

    def _state(self) -> np.ndarray:
        raise NotImplementedError

    def _reset_info(self) -> dict[str, Any]:
        return {}

    # ---- Gymnasium API -----------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if options:  # a vector env passes {} once it has taken its reset_mask out
            raise ValueError(
                f"reset(options={options!r}): this env takes no reset options; a shift "
                f"is set when the env is made (gym.make(id, gravity_scale=2.0)), so that "
                f"the ID and its kwargs say what an episode was")
        if self.spec is not None and self.spec.id != self.spec_entry.env_id \
                and self.spec.namespace == catalog.NAMESPACE:
            raise ValueError(f"{self.spec.id} was made as {self.spec_entry.env_id} (an env_id= "
                             f"kwarg?): make {self.spec_entry.env_id} by its own ID")
        super().reset(seed=seed)
        ctx = shifts.sample_context(self.params, self.np_random)
        self.editor.restore()
        self._apply_context(ctx)
        self._reset_sim(ctx)
        self.context = shifts.freeze(ctx)
        self._needs_reset = False
        return self._observation(), {"context": self.context, **self._reset_info()}

    def step(self, action):
        if self._needs_reset:
            raise gym.error.ResetNeeded(
                "call reset() before step()" if not self.context else
                "the episode has ended (terminated or truncated): call reset() before "
                "step()")
        action, values = self._check_action(action)
        reward, terminated, truncated, info = self._step_sim(action, values)
        self._needs_reset = terminated or truncated
        info["context"] = self.context
        return self._observation(), float(reward), terminated, truncated, info

    def close(self) -> None:
        _OPEN_ENVS.discard(self)
        super().close()

    # ---- pickle / copy: rebuilt from the constructor's arguments, then the state restored
    def __reduce__(self):
        return (_rebuild, (type(self), self.task, self.variant, dict(self._init_kwargs),
                           self._snapshot()))

    def _snapshot(self) -> dict[str, Any]:
        snap = {"spec": self.spec, "np_random": self._np_random,
                "np_random_seed": self._np_random_seed, "needs_reset": self._needs_reset,
                "context": self.context, "sim": None}
        if self.context:   # reset at least once: the episode's simulation state too
            snap["sim"] = self._sim_snapshot()
        return snap

    def _restore(self, snap: dict[str, Any]) -> None:
        self.spec = snap["spec"]
        self._np_random, self._np_random_seed = snap["np_random"], snap["np_random_seed"]
        self._needs_reset = snap["needs_reset"]
        if snap["sim"] is not None:
            self.editor.restore()
            self._apply_context(dict(snap["context"]))  # fills in what it has already
            self.context = snap["context"]
            self._sim_restore(snap["sim"])

    def _sim_snapshot(self) -> dict[str, Any]:
        raise NotImplementedError

    def _sim_restore(self, sim: dict[str, Any]) -> None:
        raise NotImplementedError

    def render(self):
        if self.render_mode != "rgb_array":
            raise ValueError("render() needs render_mode='rgb_array' (pass it to gym.make)")
        return self._render_frame(self.size)

    def _check_action(self, action) -> tuple[np.ndarray, list[float]]:
        """The action as a float32 array and as Python floats (the same values), clipped
        to [-1, 1]; a wrong shape, a NaN or an inf raises ``ValueError``."""
        a = np.asarray(action, dtype=np.float32)
        if a.shape != self._action_shape:
            raise ValueError(f"action has shape {a.shape}; expected {self._action_shape}")
        # Python floats: on a handful of them, builtins are several times faster than numpy's
        # reductions on a tiny array (this runs every step). A sum of float32 values cannot
        # overflow a double, so it is finite exactly when every element is.
        values = a.tolist()
        if not math.isfinite(sum(values)):
            raise ValueError(f"action contains NaN or inf: {a}")
        if -1.0 <= min(values) and max(values) <= 1.0:
            return a, values
        # Out-of-range actions are clipped, as the actuators would saturate anyway.
        a = np.clip(a, -1.0, 1.0)
        return a, a.tolist()

    def _observation(self):
        if self.obs_mode == "state":
            return self._state()
        frame = self._render_frame(self.size)
        if self.obs_mode == "pixels":
            return frame
        return {"pixels": frame, "state": self._state()}

    # ---- helpers for subclasses ----------------------------------------------------------
    def _seed_from_rng(self) -> int:
        """A child seed for a simulator that keeps its own RandomState (drawn from ours)."""
        return int(self.np_random.integers(0, 2**31 - 1))

    def _apply_physics(self, ctx: dict[str, Any], masses: dict[int, float]) -> None:
        """Gravity, friction, damping and masses, in the one order every family uses."""
        self.editor.scale_gravity(ctx["gravity_scale"])
        self.editor.scale_friction(ctx["friction_scale"])
        self.editor.scale_damping(ctx["damping_scale"])
        self.editor.set_masses(masses)
        ctx["gravity"] = [float(g) for g in self.model.opt.gravity]
        ctx["masses"] = {mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_BODY, b): float(m)
                         for b, m in masses.items()}
