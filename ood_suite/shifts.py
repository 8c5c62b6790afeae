"""Shift parameters: validation, per-episode context sampling, and edits of a live MjModel.

Everything here is shared by the DMC and Fetch families, so a shift means the same thing
on every task: a variant is a set of kwargs (catalog.VARIANTS) and these functions turn
kwargs into an episode context and the context into model fields.
"""
from __future__ import annotations

import math
from typing import Any, Mapping

import mujoco
import numpy as np

from ood_suite import catalog

ENV_KWARGS = ("obs_mode", "size", "action_repeat", "render_mode")
OBS_MODES = ("pixels", "state", "both")


class Context(dict):
    """An episode context: a read-only dict (nested dicts too, lists become tuples).

    Every step's ``info["context"]`` is this one object, handed out without a copy (a deep
    copy per step cost a fifth of a state-mode step); a write raises ``TypeError`` instead
    of changing what later steps report. ``dict(ctx)`` gives a mutable shallow copy.
    """

    __slots__ = ()

    def _read_only(self, *args, **kwargs):
        raise TypeError("the episode context is read-only; copy it first (dict(ctx))")

    __setitem__ = __delitem__ = __ior__ = _read_only
    clear = pop = popitem = setdefault = update = _read_only

    def __reduce__(self):   # pickle and copy without __setitem__
        return (Context, (dict(self),))

    def __copy__(self):
        return self

    def __deepcopy__(self, memo):
        return self


def freeze(value: Any) -> Any:
    """``value`` with every dict made a ``Context`` and every list a tuple (recursively)."""
    if isinstance(value, dict):
        return value if isinstance(value, Context) else Context(
            (k, freeze(v)) for k, v in value.items())
    if isinstance(value, (list, tuple)):
        return tuple(freeze(v) for v in value)
    return value


def resolve_params(task: str, variant: str, overrides: Mapping[str, Any]) -> dict[str, Any]:
    """Train defaults <- variant kwargs <- user overrides, validated.

    Raises TypeError for an unknown kwarg and ValueError (naming the valid range) for a
    value out of range or a shift that does not apply to the task.
    """
    unknown = set(overrides) - set(catalog.TRAIN_DEFAULTS)
    if unknown:
        valid = ", ".join(sorted(set(catalog.TRAIN_DEFAULTS) | set(ENV_KWARGS)))
        raise TypeError(f"unknown kwarg(s) {sorted(unknown)} for OOD/{task}-{variant}; "
                        f"valid: {valid}")
    own = catalog.VARIANTS[variant].kwargs
    p = {**catalog.TRAIN_DEFAULTS, **own, **overrides}
    if p["camera"] not in catalog.CAMERA_SETTINGS:
        raise ValueError(f"camera={p['camera']!r}; valid: "
                         f"{', '.join(map(repr, catalog.CAMERA_SETTINGS))}")
    if p["camera"] == "paper":
        if p["elevation"] is not None:
            raise ValueError("elevation cannot be set with camera='paper': it fixes the "
                             f"elevation at {catalog.PAPER_ELEVATION:g} deg")
        p["elevation"] = catalog.PAPER_ELEVATION

    def in_range(name: str, value: float) -> None:
        lo, hi = catalog.KWARG_RANGES[name]
        # bool is an int subclass: gravity_scale=True would pass as 1.0
        if (isinstance(value, (bool, np.bool_))
                or not isinstance(value, (int, float, np.integer, np.floating))
                or not lo <= value <= hi):
            raise ValueError(f"{name}={value!r} is out of range; valid: [{lo}, {hi}]")

    for name in ("azimuth_range", "goal_band"):
        pair = p[name]
        if not (isinstance(pair, (tuple, list)) and len(pair) == 2):
            raise ValueError(f"{name} must be a pair (low, high), got {pair!r}")
        for v in pair:
            in_range(name, v)
        if pair[0] > pair[1]:
            raise ValueError(f"{name}={tuple(pair)} must have low <= high")
        p[name] = (float(pair[0]), float(pair[1]))
    for name in ("gravity_scale", "friction_scale", "block_mass"):
        in_range(name, p[name])
        p[name] = float(p[name])
    if p["elevation"] is not None:
        in_range("elevation", p["elevation"])
        p["elevation"] = float(p["elevation"])
    n = p["n_objects"]    # a count: 2.0 would pass `in (1, 2, 3)`, then break the model
    if isinstance(n, (bool, np.bool_)) or not isinstance(n, (int, np.integer)) \
            or n not in (1, 2, 3):
        raise ValueError(f"n_objects={n!r} is out of range; valid: the integer 1, 2 or 3")
    p["n_objects"] = int(n)

    def only_for(name: str, tasks: tuple[str, ...], changed: bool) -> None:
        if changed and task not in tasks:
            raise ValueError(f"{name} does not apply to {task}; it applies to {', '.join(tasks)}")

    only_for("n_objects", ("FetchPush", "FetchSlide"), p["n_objects"] != 1)
    only_for("block_mass", ("FetchPush", "FetchSlide"),
             p["block_mass"] != catalog.TRAIN_DEFAULTS["block_mass"])
    goal_tasks = tuple(t for t, s in catalog.TASKS.items() if s.goal_task)
    only_for("goal_band", goal_tasks, p["goal_band"] != catalog.TRAIN_DEFAULTS["goal_band"])
    if p["dist_split"] not in (None, "train", "test"):
        raise ValueError(f"dist_split={p['dist_split']!r}; valid: None, 'train', 'test'")
    only_for("dist_split", catalog.DIST_TASKS, p["dist_split"] is not None)
    if p["dist_split"] is not None and "friction_scale" in overrides:
        raise ValueError("friction_scale cannot be set with dist_split: the split samples it")
    if p["dist_split"] != own.get("dist_split"):
        # the split is what DistTrain / UnseenDist are, not a severity: another value would
        # build another ID's env under this one's name (and its eval_seeds)
        other = {None: "Train", "train": "DistTrain", "test": "UnseenDist"}.get(p["dist_split"])
        hint = f"; make OOD/{task}-{other}-v0 instead" if other else ""
        raise ValueError(f"dist_split={p['dist_split']!r} contradicts OOD/{task}-{variant}-v0 "
                         f"(dist_split={own.get('dist_split')!r}){hint}")
    return p


def dist_interval(name: str, split: str) -> tuple[float, float]:
    """The half-open part [lo, hi) of DIST_RANGES[name] that a split samples from."""
    lo, hi = catalog.DIST_RANGES[name]
    cut = lo + catalog.DIST_TRAIN_FRACTION * (hi - lo)
    return (lo, cut) if split == "train" else (cut, hi)


def sample_context(params: Mapping[str, Any], rng: np.random.Generator) -> dict[str, Any]:
    """The episode's context: every sampled or fixed shift value (no model access)."""
    ctx: dict[str, Any] = {
        "azimuth": float(rng.uniform(*params["azimuth_range"])),
        "gravity_scale": params["gravity_scale"],
        "friction_scale": params["friction_scale"],
        "torso_mass_scale": 1.0,
        "damping_scale": 1.0,
        "n_objects": params["n_objects"],
        "goal_band": params["goal_band"],
        "block_mass": params["block_mass"],
        "split": params["dist_split"] or "fixed",
    }
    if params["dist_split"] is not None:
        for name in catalog.DIST_RANGES:
            ctx[name] = float(rng.uniform(*dist_interval(name, params["dist_split"])))
    return ctx


def annulus_radius(rng: np.random.Generator, band: tuple[float, float], radius: float) -> float:
    """A radius uniform in the area of the annulus band*radius: r = R sqrt(U(lo^2, hi^2))."""
    lo, hi = band
    return radius * math.sqrt(rng.uniform(lo * lo, hi * hi))


def shell_radius(rng: np.random.Generator, band: tuple[float, float], radius: float) -> float:
    """A radius uniform in the volume of the spherical shell band*radius:
    r = R cbrt(U(lo^3, hi^3))."""
    lo, hi = band
    return radius * float(np.cbrt(rng.uniform(lo ** 3, hi ** 3)))


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix about a unit axis (Rodrigues)."""
    x, y, z = axis / np.linalg.norm(axis)
    k = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)


def camera_elevation(xmat: np.ndarray) -> float:
    """Degrees the camera's view direction points below the horizon."""
    forward = -np.asarray(xmat).reshape(3, 3)[:, 2]
    return math.degrees(math.asin(float(np.clip(-forward[2], -1.0, 1.0))))


def camera_heading(xmat: np.ndarray) -> float:
    """Heading (deg) of the camera's right axis in the horizontal plane.

    The right axis stays horizontal for roll-free cameras, even a top-down one, so the
    difference of two headings is the azimuth between the two views.
    """
    right = np.asarray(xmat).reshape(3, 3)[:, 0]
    return math.degrees(math.atan2(right[1], right[0]))


class ModelEditor:
    """Applies a context to a live MjModel and restores the pristine model between episodes.

    The pristine values of every field a shift writes are kept, so a Train episode after an
    UnseenGravity one is bit-identical to the first Train episode.
    """

    _FIELDS = ("body_mass", "body_inertia", "geom_friction", "dof_damping",
               "cam_pos", "cam_quat", "cam_pos0", "cam_poscom0", "cam_mat0")

    def __init__(self, model: mujoco.MjModel):
        self.model = model
        self._base = {f: getattr(model, f).copy() for f in self._FIELDS}
        self._gravity = model.opt.gravity.copy()
        self._extent = float(model.stat.extent)
        self._center = model.stat.center.copy()
        self._scratch = mujoco.MjData(model)  # mj_setConst resets the data it is given
        self._masses_edited = False

    def restore(self) -> None:
        for f, v in self._base.items():
            getattr(self.model, f)[:] = v
        self.model.opt.gravity[:] = self._gravity
        if self._masses_edited:
            self._set_const()
            self._masses_edited = False

    def _set_const(self) -> None:
        # mj_setConst recomputes body_subtreemass (read by the subtreelinvel sensors of
        # the rewards) but also stat.extent (changes the image) and the cam_*0 fields.
        cams = {f: getattr(self.model, f).copy() for f in ("cam_pos0", "cam_poscom0", "cam_mat0")}
        mujoco.mj_setConst(self.model, self._scratch)
        self.model.stat.extent = self._extent
        for f, v in cams.items():
            getattr(self.model, f)[:] = v

    def scale_gravity(self, scale: float) -> None:
        self.model.opt.gravity[:] = self._gravity * scale

    def scale_friction(self, scale: float) -> None:
        # MuJoCo takes the max of the pair's frictions: scaling every geom scales each pair.
        self.model.geom_friction[:, 0] = self._base["geom_friction"][:, 0] * scale

    def scale_damping(self, scale: float) -> None:
        self.model.dof_damping[:] = self._base["dof_damping"] * scale

    def set_masses(self, masses: Mapping[int, float]) -> None:
        """Set body masses (by body id), scaling each body's inertia by the same ratio."""
        changed = False
        for body, mass in masses.items():
            ratio = mass / self._base["body_mass"][body]
            if ratio != 1.0:
                self.model.body_mass[body] = mass
                self.model.body_inertia[body] = self._base["body_inertia"][body] * ratio
                changed = True
        if changed:
            self._set_const()
            self._masses_edited = True

    def base_mass(self, body: int) -> float:
        return float(self._base["body_mass"][body])

    def orient_camera(self, cam: int, azimuth: float, elevation: float | None) -> None:
        """Turn camera ``cam`` by ``azimuth`` deg about the vertical axis through its look-at
        point, after pitching it to ``elevation`` deg (None: keep its own).

        The look-at point is the point of the view ray nearest the camera's reference (the
        tracked subtree's centre of mass, or the model centre for a fixed world camera), so
        the subject stays in the middle of the frame. With azimuth 0 and elevation None the
        model is untouched: the standard frame is reproduced bit for bit.
        """
        m = self.model
        mode = int(m.cam_mode[cam])
        if mode == mujoco.mjtCamLight.mjCAMLIGHT_TRACKCOM:
            offset, rot = m.cam_poscom0[cam].copy(), m.cam_mat0[cam].reshape(3, 3).copy()
        elif mode == mujoco.mjtCamLight.mjCAMLIGHT_TRACK:
            offset, rot = m.cam_pos0[cam].copy(), m.cam_mat0[cam].reshape(3, 3).copy()
        elif mode == mujoco.mjtCamLight.mjCAMLIGHT_FIXED and m.cam_bodyid[cam] == 0:
            rot = np.zeros(9)
            mujoco.mju_quat2Mat(rot, m.cam_quat[cam])
            rot = rot.reshape(3, 3)
            offset = m.cam_pos[cam] - self._center
        else:
            raise NotImplementedError(f"camera {cam} has mode {mode}; cannot re-orient it")
        if azimuth == 0.0 and elevation is None:
            return
        forward = -rot[:, 2]
        pivot = offset + max(0.0, -float(offset @ forward)) * forward
        turn = np.eye(3)
        if elevation is not None:
            delta = math.radians(elevation - camera_elevation(rot))
            # pitching about the right axis by -delta lowers the view direction by delta
            turn = _rotation(rot[:, 0], -delta)
        turn = _rotation(np.array([0.0, 0.0, 1.0]), math.radians(azimuth)) @ turn
        new_offset, new_rot = pivot + turn @ (offset - pivot), turn @ rot
        if mode == mujoco.mjtCamLight.mjCAMLIGHT_FIXED:
            m.cam_pos[cam] = new_offset + self._center
            quat = np.zeros(4)
            mujoco.mju_mat2Quat(quat, new_rot.reshape(-1))
            m.cam_quat[cam] = quat
        else:
            if mode == mujoco.mjtCamLight.mjCAMLIGHT_TRACKCOM:
                m.cam_poscom0[cam] = new_offset
            else:
                m.cam_pos0[cam] = new_offset
            m.cam_mat0[cam] = new_rot.reshape(-1)
