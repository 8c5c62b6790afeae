"""The Gymnasium layer shared by every family of the suite.

A subclass provides the simulator (`_build`), the episode start (`_reset_sim`), one agent
step (`_step_sim`), a camera frame (`_render_frame`) and the state vector (`_state`); this
class owns everything users rely on being the same everywhere: spaces, kwargs validation,
one seeded ``np.random.Generator`` per env, the episode context, action checks and
``info["context"]``.
"""
from __future__ import annotations

import atexit
import copy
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
        self.task, self.variant = task, variant
        self.spec_entry = catalog.Entry(task, variant)
        self.params = shifts.resolve_params(task, variant, shift_kwargs)
        self.obs_mode, self.size, self.render_mode = obs_mode, int(size), render_mode
        self._build()
        self.editor = shifts.ModelEditor(self.model)
        self.context: dict[str, Any] = {}

        n_act = self._action_dim()
        self.action_space = gym.spaces.Box(-1.0, 1.0, (n_act,), np.float32)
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

    def _step_sim(self, action: np.ndarray) -> tuple[float, bool, bool, dict[str, Any]]:
        raise NotImplementedError

    def _render_frame(self, size: int) -> np.ndarray:
        raise NotImplementedError

    def _state(self) -> np.ndarray:
        raise NotImplementedError

    def _reset_info(self) -> dict[str, Any]:
        return {}

    # ---- Gymnasium API -----------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        ctx = shifts.sample_context(self.params, self.np_random)
        self.editor.restore()
        self._apply_context(ctx)
        self._reset_sim(ctx)
        self.context = ctx
        obs = self._observation()
        if self not in _OPEN_ENVS:
            _OPEN_ENVS.add(self)
            _rearm_exit_hook()
        return obs, {"context": copy.deepcopy(ctx), **self._reset_info()}

    def step(self, action):
        if not self.context:
            raise RuntimeError("call reset() before step()")
        action = self._check_action(action)
        reward, terminated, truncated, info = self._step_sim(action)
        info["context"] = copy.deepcopy(self.context)
        return self._observation(), float(reward), terminated, truncated, info

    def close(self) -> None:
        _OPEN_ENVS.discard(self)
        super().close()

    def render(self):
        if self.render_mode != "rgb_array":
            raise ValueError("render() needs render_mode='rgb_array' (pass it to gym.make)")
        return self._render_frame(self.size)

    def _check_action(self, action) -> np.ndarray:
        a = np.asarray(action, dtype=np.float32)
        if a.shape != self.action_space.shape:
            raise ValueError(f"action has shape {a.shape}; expected {self.action_space.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action contains NaN or inf: {a}")
        # Out-of-range actions are clipped, as the actuators would saturate anyway.
        return np.clip(a, -1.0, 1.0)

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
