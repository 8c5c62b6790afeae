"""DeepMind Control Suite tasks with the suite's shifts.

The dm_control task runs unchanged (its reward, its initial-state randomisation, its
1000-control-step episodes); this layer applies the episode context to the live model
before the task initialises the episode, repeats actions, and renders the (possibly
re-oriented) standard camera.
"""
from __future__ import annotations

import math
from typing import Any

import mujoco
import numpy as np
from dm_control import suite
from dm_control.mujoco.engine import Camera

from ood_suite import catalog, shifts
from ood_suite.envs.base import OODEnv, gl_made, gl_started

# Reacher: arm 0.12 + hand 0.12 to the finger (reacher.xml), the radius goals live in.
REACHER_WORKSPACE = 0.24
# the smallest |a| of a float32 in [-1, 1] for which a + 1 is exact in a double (its last
# bit is then >= 2**-52): DMCEnv._command's shortcut
_SMALLEST_EXACT = 2.0 ** -29


class DMCEnv(OODEnv):
    """``OOD/<DMC task>-<variant>-v0``; action repeat by default the catalog's (2)."""

    def __init__(self, task: str, variant: str, *, action_repeat: int | None = None,
                 **kwargs: Any):
        if action_repeat is None:
            action_repeat = catalog.TASKS[task].action_repeat
        if not (isinstance(action_repeat, (int, np.integer)) and 1 <= action_repeat <= 8):
            raise ValueError(f"action_repeat={action_repeat!r} is out of range; valid: 1..8")
        self.action_repeat = int(action_repeat)
        self._init_kwargs = {"action_repeat": self.action_repeat}
        self._camera: Camera | None = None
        super().__init__(task, variant, **kwargs)
        self.metadata = {**self.metadata,
                         "render_fps": round(1.0 / (self._dm.control_timestep() * self.action_repeat))}

    def _build(self) -> None:
        info = catalog.TASKS[self.task]
        self._dm = suite.load(info.domain, info.dm_task, task_kwargs={"random": 0})
        self._physics = self._dm.physics
        # the offscreen buffer (640x480 in the models) caps a frame; the render context is
        # made at the first render, so growing it here lets any size up to 1024 render
        vis = self.model.vis.global_
        vis.offwidth, vis.offheight = max(vis.offwidth, self.size), max(vis.offheight, self.size)
        aspec = self._dm.action_spec()
        # Agents act in [-1, 1]; quadruped's actuators have other ranges: map linearly.
        self._act_low = aspec.minimum.astype(np.float64)
        self._act_span = (aspec.maximum - aspec.minimum).astype(np.float64)
        self._act_map = list(zip(self._act_low.tolist(), self._act_span.tolist()))
        self._unit_actuators = all(m == (-1.0, 2.0) for m in self._act_map)
        self.camera_id = info.camera
        self._torso = (mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, info.torso)
                       if info.torso else None)
        # where each observation entry goes in the flat state vector (filled, not concatenated:
        # in a step between two MuJoCo steps the fill costs less CPU time, measured)
        self._obs_slices, start = [], 0
        for key, spec in self._dm.observation_spec().items():
            n = int(np.prod(spec.shape))
            self._obs_slices.append((key, slice(start, start + n), len(spec.shape) > 1))
            start += n
        self._state_len = start

    @property
    def model(self) -> mujoco.MjModel:
        return self._physics.model.ptr

    @property
    def data(self) -> mujoco.MjData:
        return self._physics.data.ptr

    def _action_dim(self) -> int:
        return int(self._dm.action_spec().shape[0])

    def _state_dim(self) -> int:
        return int(sum(int(np.prod(s.shape)) for s in self._dm.observation_spec().values()))

    def _apply_context(self, ctx: dict[str, Any]) -> None:
        masses = {}
        if self._torso is not None:
            masses[self._torso] = self.editor.base_mass(self._torso) * ctx["torso_mass_scale"]
        self._apply_physics(ctx, masses)
        self.editor.orient_camera(self.camera_id, ctx["azimuth"], self.params["elevation"])

    def _reset_sim(self, ctx: dict[str, Any]) -> None:
        # dm_control keeps its own RandomState: reseed it from this env's generator so
        # reset(seed=s) fixes the initial state too.
        self._dm.task._random = np.random.RandomState(self._seed_from_rng())
        self._dm.reset()
        if self.task == "ReacherHard":
            self._place_reacher_target(ctx)
        mujoco.mj_forward(self.model, self.data)
        # observed after the suite's own edits (Reacher's target), as step() observes:
        # dm_control's reset observation predates them
        self._obs = self._dm.task.get_observation(self._physics)
        xmat = self.data.cam_xmat[self.camera_id]
        ctx["elevation"] = shifts.camera_elevation(xmat)
        ctx["camera_heading"] = shifts.camera_heading(xmat)

    def _place_reacher_target(self, ctx: dict[str, Any]) -> None:
        radius = shifts.annulus_radius(self.np_random, ctx["goal_band"], REACHER_WORKSPACE)
        angle = float(self.np_random.uniform(0.0, 2.0 * math.pi))
        named = self._physics.named.model
        named.geom_pos["target", "x"] = radius * math.sin(angle)
        named.geom_pos["target", "y"] = radius * math.cos(angle)
        ctx["goal_radius"] = radius
        ctx["workspace_radius"] = REACHER_WORKSPACE

    def _step_sim(self, action: np.ndarray, values: list[float]):
        # dm_control's Environment.step (dm_control 1.0.44, rl/control.py), control step by
        # control step, less its observation: only the agent step's last control step needs
        # one, so it is computed once per agent step, not `action_repeat` times (tested bit
        # for bit against Environment.step, its step count and episode end included)
        dm, task, physics = self._dm, self._dm.task, self._physics
        command = self._command(action, values)
        reward, discount = 0.0, None
        for _ in range(self.action_repeat):
            task.before_step(command, physics)
            physics.step(dm._n_sub_steps)
            task.after_step(physics)
            reward += float(task.get_reward(physics) or 0.0)   # a float sum, no numpy scalars
            dm._step_count += 1
            discount = (1.0 if dm._step_count >= dm._step_limit
                        else task.get_termination(physics))
            if discount is not None:   # the episode is over: dm_control's LAST step
                dm._reset_next_step = True
                break
        self._obs = task.get_observation(physics)
        over = discount is not None
        terminated = bool(over and discount == 0.0)
        return reward, terminated, over and not terminated, {}

    def _command(self, action: np.ndarray, values: list[float]) -> np.ndarray:
        """The actuator command: low + (a + 1) * 0.5 * span, elementwise in Python floats —
        the same IEEE double operations in the same order as numpy's (bit-identical,
        tested), without the per-call cost of five ufuncs on a tiny array. With every
        actuator in [-1, 1] (all tasks but Quadruped) that is ``a`` itself, exactly, for
        every float32 |a| >= 2**-29 (``a + 1`` is then exact in a double): the float32
        array goes to dm_control as it came (it copies it into the float64 ``ctrl``,
        exactly); smaller ones, 0 included, take the formula."""
        if self._unit_actuators and min(map(abs, values)) >= _SMALLEST_EXACT:
            return action
        return np.array([low + (a + 1.0) * 0.5 * span
                         for a, (low, span) in zip(values, self._act_map)])

    def _render_frame(self, size: int) -> np.ndarray:
        new = self._camera is None or self._camera_size != size
        if new:
            gl_started()
            self._camera = Camera(self._physics, height=size, width=size,
                                  camera_id=self.camera_id)
            self._camera_size = size
        self._camera.update()
        frame = np.array(self._camera.render(), copy=True)  # the buffer is reused
        if new:
            gl_made(self)
        return frame

    def _state(self) -> np.ndarray:
        # the observation of dm_control's reset or of the agent step's last control step
        obs = self._obs
        state = np.empty(self._state_len)
        for key, where, multi_dim in self._obs_slices:
            state[where] = obs[key].reshape(-1) if multi_dim else obs[key]
        return state

    # ---- pickle: what an episode changes beyond the context (see OODEnv.__reduce__) ----
    # model fields a task's episode start writes: Reacher's target (geom_pos, geom_size),
    # Quadruped Escape's terrain (hfield_data) (grep of dm_control 1.0.44 suite/*.py);
    # the context's own fields are re-applied from it
    _EPISODE_MODEL_FIELDS = ("geom_pos", "geom_size", "hfield_data")

    def _sim_snapshot(self) -> dict[str, Any]:
        m, d = self.model, self.data
        state = np.empty(mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_INTEGRATION))
        mujoco.mj_getState(m, d, state, mujoco.mjtState.mjSTATE_INTEGRATION)
        dm = self._dm
        return {"state": state, "observation": self._obs,
                "model": {f: getattr(m, f).copy() for f in self._EPISODE_MODEL_FIELDS},
                "task_random": dm.task._random, "step_count": dm._step_count,
                "reset_next_step": dm._reset_next_step}

    def _sim_restore(self, sim: dict[str, Any]) -> None:
        m, d = self.model, self.data
        for f, v in sim["model"].items():
            getattr(m, f)[:] = v
        mujoco.mj_setState(m, d, sim["state"], mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(m, d)
        dm = self._dm
        dm.task._random = sim["task_random"]
        dm._step_count, dm._reset_next_step = sim["step_count"], sim["reset_next_step"]
        self._obs = sim["observation"]

    def close(self) -> None:
        self._camera = None
        # Free the GL contexts now (they are made again if the env renders again): left to
        # dm_control's exit hook, they outlive the EGL display that mujoco.egl (Fetch's
        # renderer) terminates at exit, and the process ends with EGL_BAD_DISPLAY tracebacks.
        physics = self._physics
        with physics._contexts_lock:   # dm_control 1.0.44 has no public call for this
            if physics._contexts:
                physics._free_rendering_contexts()
        super().close()
