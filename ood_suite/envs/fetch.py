"""Gymnasium-Robotics Fetch tasks (Reach, Push, Slide) with the suite's shifts.

The MuJoCo (not mujoco-py) Fetch envs of gymnasium-robotics run underneath, on their own
model and physics (mocap gripper, 20 substeps of 2 ms: 25 Hz control); this layer adds:

* **Episode**: 50 agent steps, truncated inside the env (no TimeLimit wrapper), never
  terminated; action repeat 1 (the native 25 Hz); actions Box[-1, 1]^4 (dx, dy, dz of the
  gripper x 5 cm, gripper command; the gripper is blocked closed in all three tasks).
* **Reward**: dense, minus the distance between achieved and desired goal (the base env's
  ``reward_type="dense"``). ``info["is_success"]`` is the base env's 0/1 (distance < 5 cm),
  as a float, in every step's info and in the reset info.
* **State** (``obs_mode="state"``/``"both"``), float64: the base env's flat
  ``observation`` (Reach 10: gripper pos, finger pos, gripper vel, finger vel;
  Push/Slide 25: gripper pos, object0 pos, object0 - gripper, finger pos, object0 euler,
  object0 vel rel. gripper, object0 ang. vel, gripper vel, finger vel) followed by
  ``desired_goal`` (3). The achieved goal is already in it (gripper or object0 pos). It
  covers object0 only: the extra blocks of UnseenObject are seen in the pixels alone.
* **Camera**: a free ``MjvCamera`` rendered with ``mujoco.Renderer`` on the live model and
  data (one renderer per frame size, one render per step, ``render()`` returns the step's
  frame; frames are copies). The stock view (distance 2.5 m) shows the block as 1-2 px at
  64x64, so each task has a closer view (``CAMERAS``), looking at the workspace centre:
  Reach (1.34, 0.75, 0.50) from 0.75 m (the gripper's start), Push (1.36, 0.75, 0.42) from
  0.70 m (table top under the gripper's start), Slide (1.31, 0.75, 0.42) from 1.10 m
  (between the puck and the Train goals 0.25-0.55 m ahead of it); MuJoCo azimuth 180 deg (the
  camera stands at +x beyond the table, facing the robot), 35 deg below the horizon. At
  64x64 the block is ~5 px wide (Push), the puck ~3.5 px (Slide), the red target ~4 px
  (Reach/Push) and ~3 px (Slide). Train azimuth 0 is that view; the context's azimuth is
  added to it (UnseenView: U[0, 90] about the look-at point, ending in a side view from
  +y); the ``elevation`` kwarg replaces the 35 deg. ``ctx["elevation"]`` and
  ``ctx["camera_heading"]`` are measured on the camera frame (``mjv_cameraFrame``, in
  double; the renderer's ``scene.camera`` holds the same frame in float32, ~2e-6 deg
  off), so the heading difference to Train is the context azimuth. The gripper stands in
  the middle of the workspace and hides what lies right behind it; Reach goals also go
  down to 1.5 cm below the table top. Measured by segmentation renders at 64x64 over 100
  Train first frames (azimuth +0 / +30 / +60 / +90): the target shows (>= 2 px) in
  76/76/74/84 % (Reach), 94/88/89/85 % (Push), 100 % (Slide); the block or puck (>= 3 px)
  in 90/91/95/94 % (Push), 96/89/78/88 % (Slide). Moving the gripper reveals the rest.
  (Elevations 40-50 deg hide more, below the arm; 25-30 deg hide a little less but
  flatten the table.)
* **Goals** (``goal_band``): the base env draws goals in a box of half-width
  ``target_range`` (Reach/Push 0.15 m, Slide 0.3 m) around the gripper's start (plus
  ``target_offset``, 0.4 m in x for Slide). Here, around that same centre (the gripper's
  start, not the object's: with the object's start as centre a Train goal would lie within
  7.5 cm of the block), Push/Slide draw the horizontal offset in the annulus
  ``goal_band * target_range``, uniform in area (``shifts.annulus_radius``) with a uniform
  angle, z on the table; Reach draws the 3-D offset in the spherical shell
  ``goal_band * target_range``, uniform in volume (``shifts.shell_radius``) with a uniform
  direction, so its Train and UnseenGoal distances are disjoint in 3-D too. Train
  (0, 0.5), UnseenGoal (0.8, 1.0). The draw is an override of the base env's
  ``_sample_goal``, so ``desired_goal``, the reward and ``is_success`` all use it; the red
  target site is placed before the first frame. ``ctx``: "goal", "goal_center" (xy; Reach
  xyz), "goal_radius" (the drawn distance: horizontal; Reach 3-D), "workspace_radius"
  (``target_range``).
* **Extra blocks** (UnseenObject, n_objects 3): the model is compiled at run time from the
  installed package's push.xml / slide.xml (``mujoco.MjSpec``, nothing copied into this
  repository) with free bodies object1, object2 appended: the same geom type, size, mass,
  friction and joint damping as object0, coloured blue and yellow (never red, the goal's
  colour). At every reset they are placed, from the base env's generator, uniformly in the
  15 cm box around the gripper's start on the table, at least 10 cm (horizontally) from
  the gripper and 8 cm from object0, each other and the goal (so they never cover the
  target), upright, at rest. They collide with everything and can be pushed. n_objects 1
  uses the stock model.
* **Physics**: gravity and friction through ``OODEnv._apply_physics``; HeavyBlock sets
  object0's mass (inertia scaled, ``mj_setConst``) via ``ModelEditor.set_masses``.
* **Seeding**: ``reset(seed=s)`` reseeds the base env's ``np_random`` (object and goal
  placement) from this env's generator, so context, initial state and frames are fixed.
"""
from __future__ import annotations

import contextlib
import io
import math
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np
# gymnasium_robotics prints a notice about its Adroit envs to stderr on import; it does
# not concern Fetch, so keep it out of our users' logs.
with contextlib.redirect_stderr(io.StringIO()):
    from gymnasium_robotics.envs.fetch.push import MujocoFetchPushEnv
    from gymnasium_robotics.envs.fetch.reach import MujocoFetchReachEnv
    from gymnasium_robotics.envs.fetch.slide import MujocoFetchSlideEnv

from ood_suite import catalog, shifts
from ood_suite.envs.base import OODEnv, gl_made, gl_started

CONTROL_HZ = 25  # 20 substeps x 2 ms

# Extra blocks: colours (blue, yellow), resting places in the XML (on the table, out of
# the way; every reset moves them), and the placement rule.
EXTRA_COLOURS = ((0.15, 0.35, 0.95, 1.0), (0.95, 0.8, 0.1, 1.0))
EXTRA_XML_XY = ((1.45, 1.0), (1.45, 0.5))
TABLE_TOP = 0.4           # both tables: body z 0.2 + half-height 0.2
EXTRA_RANGE = 0.15        # half-width of the placement box around the gripper's start
MIN_GRIPPER_DIST = 0.10   # the base env keeps object0 this far from the gripper too
MIN_SEPARATION = 0.08     # > the 7.1 cm two 5 cm boxes need at any yaw


@dataclass(frozen=True)
class CameraSpec:
    lookat: tuple[float, float, float]
    distance: float
    azimuth: float        # MuJoCo free-camera azimuth (deg) of the Train view
    elevation: float      # degrees below the horizon (MuJoCo's elevation is minus this)


CAMERAS: dict[str, CameraSpec] = {
    "FetchReach": CameraSpec((1.34, 0.75, 0.50), 0.75, 180.0, 35.0),
    "FetchPush": CameraSpec((1.36, 0.75, 0.42), 0.70, 180.0, 35.0),
    "FetchSlide": CameraSpec((1.31, 0.75, 0.42), 1.10, 180.0, 35.0),
}

_BASE_ENVS = {"FetchReach": MujocoFetchReachEnv, "FetchPush": MujocoFetchPushEnv,
              "FetchSlide": MujocoFetchSlideEnv}


def _add_extra_blocks(spec: mujoco.MjSpec, n: int) -> None:
    """Append free bodies object1..object<n> shaped, weighted and damped like object0."""
    geom0, joint0 = spec.geom("object0"), spec.joint("object0:joint")
    half_height = geom0.size[2] if geom0.type == mujoco.mjtGeom.mjGEOM_BOX else geom0.size[1]
    for i in range(1, n + 1):
        x, y = EXTRA_XML_XY[i - 1]
        body = spec.worldbody.add_body(name=f"object{i}", pos=[x, y, TABLE_TOP + half_height])
        body.add_joint(name=f"object{i}:joint", type=mujoco.mjtJoint.mjJNT_FREE,
                       damping=joint0.damping)
        body.add_geom(name=f"object{i}", type=geom0.type, size=geom0.size, mass=geom0.mass,
                      friction=geom0.friction, condim=geom0.condim,
                      rgba=EXTRA_COLOURS[i - 1])


class _SuiteFetchMixin:
    """Overrides of the gymnasium-robotics Fetch env (put before it in the MRO).

    ``n_extra`` (class attribute) extra blocks are compiled into the model;
    ``goal_band`` (set before each reset) is the annulus goals are drawn in.
    """

    n_extra = 0
    goal_band = (0.0, 0.5)

    def _initialize_simulation(self):
        if not self.n_extra:
            return super()._initialize_simulation()
        # MujocoRobotEnv._initialize_simulation (gymnasium-robotics 1.4.2), on a model
        # compiled from the package's own XML plus the extra bodies.
        spec = mujoco.MjSpec.from_file(self.fullpath)
        _add_extra_blocks(spec, self.n_extra)
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self._model_names = self._utils.MujocoModelNames(self.model)
        self.model.vis.global_.offwidth = self.width
        self.model.vis.global_.offheight = self.height
        self._env_setup(initial_qpos=self.initial_qpos)
        self.initial_time = self.data.time
        self.initial_qpos = np.copy(self.data.qpos)
        self.initial_qvel = np.copy(self.data.qvel)

    def goal_center(self) -> np.ndarray:
        """Where goal distances are measured from: xy for Push/Slide (goals on the table),
        xyz for Reach (goals in the air)."""
        c = self.initial_gripper_xpos + np.broadcast_to(
            np.asarray(self.target_offset, np.float64), (3,))
        return c[:2] if self.has_object else c

    def _sample_goal(self):
        rng = self.np_random
        goal = np.empty(3)
        if self.has_object:    # on the table: the band bounds the horizontal distance
            radius = shifts.annulus_radius(rng, self.goal_band, self.target_range)
            angle = float(rng.uniform(0.0, 2.0 * math.pi))
            goal[:2] = self.goal_center() + radius * np.array([math.cos(angle),
                                                                math.sin(angle)])
            goal[2] = self.height_offset
            if self.target_in_the_air and rng.uniform() < 0.5:  # not the case in Push/Slide
                goal[2] += rng.uniform(0, 0.45)
        else:   # Reach: the band bounds the 3-D distance, so no test goal is as near as a
            # Train goal (an xy band with a free z would let them overlap)
            radius = shifts.shell_radius(rng, self.goal_band, self.target_range)
            direction = rng.normal(size=3)
            goal[:] = self.goal_center() + radius * direction / np.linalg.norm(direction)
        self.goal_radius = radius
        if self.n_extra:
            self._place_extra_blocks(goal)
        return goal

    def _place_extra_blocks(self, goal: np.ndarray) -> None:
        rng, m, d = self.np_random, self.model, self.data
        grip = self.initial_gripper_xpos[:2]
        taken = [self._utils.get_joint_qpos(m, d, "object0:joint")[:2].copy(), goal[:2]]
        for i in range(1, self.n_extra + 1):
            for _ in range(10_000):
                xy = grip + rng.uniform(-EXTRA_RANGE, EXTRA_RANGE, size=2)
                if (np.linalg.norm(xy - grip) >= MIN_GRIPPER_DIST
                        and all(np.linalg.norm(xy - t) >= MIN_SEPARATION for t in taken)):
                    break
            else:  # pragma: no cover - the free area is far larger than the blocks
                raise RuntimeError("could not place the extra blocks")
            taken.append(xy)
            joint = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"object{i}:joint")
            qadr, vadr = m.jnt_qposadr[joint], m.jnt_dofadr[joint]
            d.qpos[qadr:qadr + 2] = xy
            d.qpos[qadr + 2] = self.initial_qpos[qadr + 2]   # resting height
            d.qpos[qadr + 3:qadr + 7] = (1.0, 0.0, 0.0, 0.0)
            d.qvel[vadr:vadr + 6] = 0.0
        mujoco.mj_forward(m, d)


def _base_class(task: str, n_extra: int) -> type:
    base = _BASE_ENVS[task]
    return type(f"_Suite{base.__name__}", (_SuiteFetchMixin, base), {"n_extra": n_extra})


class FetchEnv(OODEnv):
    """``OOD/Fetch<Reach|Push|Slide>-<variant>-v0`` (see the module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    def __init__(self, task: str, variant: str, *, action_repeat: int | None = None,
                 **kwargs: Any):
        info = catalog.TASKS[task]
        if action_repeat not in (None, info.action_repeat):
            raise ValueError(f"action_repeat={action_repeat!r}; valid: {info.action_repeat} "
                             f"(Fetch runs at its native {CONTROL_HZ} Hz control, "
                             f"{info.episode_steps} steps per episode)")
        self.action_repeat = info.action_repeat
        self.episode_steps = info.episode_steps
        self._init_kwargs = {"action_repeat": self.action_repeat}
        self._renderers: dict[int, mujoco.Renderer] = {}
        self._frame_cache: tuple[int, int, np.ndarray] | None = None
        self._version = 0   # bumped whenever the simulation state changes
        super().__init__(task, variant, **kwargs)

    # ---- construction --------------------------------------------------------------
    def _build(self) -> None:
        n_extra = self.params["n_objects"] - 1
        self._base = _base_class(self.task, n_extra)(
            reward_type="dense", width=self.size, height=self.size)
        self._camera_spec = CAMERAS[self.task]
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        self._cam.lookat[:] = self._camera_spec.lookat
        self._cam.distance = self._camera_spec.distance
        self._object0 = (mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "object0")
                         if self._base.has_object else None)
        self._obs: dict[str, np.ndarray] = self._base._get_obs()
        self._steps = 0

    @property
    def model(self) -> mujoco.MjModel:
        return self._base.model

    @property
    def data(self) -> mujoco.MjData:
        return self._base.data

    @property
    def base_env(self):
        """The gymnasium-robotics env underneath (its goal, np_random, target_range...)."""
        return self._base

    def _action_dim(self) -> int:
        return 4

    def _state_dim(self) -> int:
        return int(self._obs["observation"].shape[0] + 3)

    # ---- episode -------------------------------------------------------------------
    def _apply_context(self, ctx: dict[str, Any]) -> None:
        masses = {} if self._object0 is None else {self._object0: ctx["block_mass"]}
        self._apply_physics(ctx, masses)
        elevation = self.params["elevation"]
        elevation = self._camera_spec.elevation if elevation is None else elevation
        self._cam.azimuth = self._camera_spec.azimuth + ctx["azimuth"]
        self._cam.elevation = -elevation

    def _reset_sim(self, ctx: dict[str, Any]) -> None:
        base = self._base
        base.goal_band = ctx["goal_band"]
        self._obs, _ = base.reset(seed=self._seed_from_rng())
        self._steps = 0
        self._place_target()
        ctx["goal"] = [float(g) for g in base.goal]
        ctx["goal_center"] = [float(c) for c in base.goal_center()]
        ctx["goal_radius"] = float(base.goal_radius)
        ctx["workspace_radius"] = float(base.target_range)
        ctx["objects"] = {f"object{i}": [float(v) for v in self.data.xpos[self._body(i)]]
                          for i in range(ctx["n_objects"]) if base.has_object}
        ctx.update(self._camera_context())

    def _body(self, i: int) -> int:
        return mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, f"object{i}")

    def _place_target(self) -> None:
        # The base env places the red target site only in its own render(): do it here,
        # once per goal (the goal is fixed within an episode).
        self._base._render_callback()
        self._version += 1

    def _camera_context(self) -> dict[str, Any]:
        pos, forward, up, right = (np.zeros(3) for _ in range(4))
        mujoco.mjv_cameraFrame(pos, forward, up, right, self.data, self._cam)
        frame = np.stack([right, up, -forward], axis=1)  # camera x, y, z axes (columns)
        return {"elevation": shifts.camera_elevation(frame),
                "camera_heading": shifts.camera_heading(frame),
                "camera": {"lookat": [float(v) for v in self._cam.lookat],
                           "distance": float(self._cam.distance),
                           "mjv_azimuth": float(self._cam.azimuth),
                           "mjv_elevation": float(self._cam.elevation)}}

    def set_goal(self, goal) -> None:
        """Move the goal of the current episode: reward, ``is_success``, ``desired_goal``, the
        target site in the frames and ``context["goal"]``/``["goal_radius"]`` follow."""
        self._base.goal = np.asarray(goal, np.float64).copy()
        self._obs = self._base._get_obs()
        self._place_target()
        centre = self._base.goal_center()
        self.context = shifts.freeze({
            **self.context, "goal": [float(g) for g in self._base.goal],
            "goal_radius": float(np.linalg.norm(self._base.goal[:len(centre)] - centre))})
        self._base.goal_radius = self.context["goal_radius"]

    def _step_sim(self, action: np.ndarray, values: list[float]):
        self._obs, reward, _, _, base_info = self._base.step(action.astype(np.float64))
        self._steps += 1
        self._version += 1
        info = {"is_success": float(base_info["is_success"])}
        return float(reward), False, self._steps >= self.episode_steps, info

    # ---- pickle (see OODEnv.__reduce__): the base env is rebuilt, its episode restored ----
    def _sim_snapshot(self) -> dict[str, Any]:
        m, d, base = self.model, self.data, self._base
        state = np.empty(mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_INTEGRATION))
        mujoco.mj_getState(m, d, state, mujoco.mjtState.mjSTATE_INTEGRATION)
        return {"state": state, "goal": base.goal.copy(), "goal_radius": base.goal_radius,
                "base_np_random": base.np_random, "obs": self._obs, "steps": self._steps}

    def _sim_restore(self, sim: dict[str, Any]) -> None:
        m, d, base = self.model, self.data, self._base
        mujoco.mj_setState(m, d, sim["state"], mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(m, d)
        base.goal_band = self.context["goal_band"]
        base.goal, base.goal_radius = sim["goal"].copy(), sim["goal_radius"]
        base._np_random = sim["base_np_random"]
        self._obs, self._steps = sim["obs"], sim["steps"]
        self._place_target()

    def _reset_info(self) -> dict[str, Any]:
        return {"is_success": float(self._base._is_success(self._obs["achieved_goal"],
                                                           self._base.goal))}

    # ---- observations --------------------------------------------------------------
    def _state(self) -> np.ndarray:
        return np.concatenate([self._obs["observation"],
                               self._obs["desired_goal"]]).astype(np.float64)

    def _render_frame(self, size: int) -> np.ndarray:
        cache = self._frame_cache
        if cache is not None and cache[0] == self._version and cache[1] == size:
            return cache[2].copy()   # render() after the step's observation: no re-render
        renderer = self._renderers.get(size)
        if renderer is None:
            gl_started()
            self.model.vis.global_.offwidth = max(self.model.vis.global_.offwidth, size)
            self.model.vis.global_.offheight = max(self.model.vis.global_.offheight, size)
            renderer = self._renderers[size] = mujoco.Renderer(self.model, size, size)
            gl_made(self)
        renderer.update_scene(self.data, camera=self._cam)
        frame = np.array(renderer.render(), copy=True)
        self._frame_cache = (self._version, size, frame)
        return frame.copy()

    def close(self) -> None:
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()
        self._frame_cache = None
        self._base.close()
        super().close()
