"""Shift parameters: validation, per-episode context sampling, and edits of a live MjModel.

Everything here is shared by the DMC and Fetch families, so a shift means the same thing
on every task: a variant is a set of kwargs (catalog.VARIANTS), each checked against its
row of catalog.SHIFT_KWARGS, and these functions turn kwargs into an episode context and
the context into model fields.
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


def _number(value: Any, integer: bool = False) -> bool:
    """A real number (an integer if ``integer``), not a bool: bool is an int subclass, so
    gravity_scale=True would pass as 1.0 and n_objects=2.0 would pass ``in (1, 2, 3)``."""
    kinds = (int, np.integer) if integer else (int, float, np.integer, np.floating)
    return isinstance(value, kinds) and not isinstance(value, (bool, np.bool_))


def check_kwarg(kw: catalog.ShiftKwarg, value: Any) -> Any:
    """``value`` of the shift kwarg ``kw`` checked against its row of catalog.SHIFT_KWARGS
    and in its canonical type (float, int, a pair of floats or the choice itself); a
    ValueError naming the valid values otherwise."""
    name = kw.name
    if kw.kind == "choice":
        if value not in kw.valid:
            raise ValueError(f"{name}={value!r}; valid: {kw.valid_text}")
        return value
    if value is None and kw.optional:
        return None
    lo, hi = kw.valid
    if kw.kind == "pair":
        if not (isinstance(value, (tuple, list)) and len(value) == 2):
            raise ValueError(f"{name} must be a pair (low, high), got {value!r}")
        if not all(_number(v) and lo <= v <= hi for v in value):
            raise ValueError(f"{name}={tuple(value)!r} is out of range; valid: {kw.valid_text}")
        if value[0] > value[1]:
            raise ValueError(f"{name}={tuple(value)} must have low <= high")
        return (float(value[0]), float(value[1]))
    if not (_number(value, integer=kw.kind == "int") and lo <= value <= hi):
        raise ValueError(f"{name}={value!r} is out of range; valid: {kw.valid_text}")
    return int(value) if kw.kind == "int" else float(value)


def resolve_params(task: str, variant: str, overrides: Mapping[str, Any]) -> dict[str, Any]:
    """Train defaults <- variant kwargs <- user overrides, validated (catalog.SHIFT_KWARGS).

    Raises TypeError for an unknown kwarg and ValueError (naming the valid values) for a
    value out of range, a shift that does not apply to the task, or a combination of
    kwargs that contradicts itself or the ID.
    """
    unknown = set(overrides) - set(catalog.SHIFT_KWARGS)
    if unknown:
        valid = ", ".join(sorted(set(catalog.SHIFT_KWARGS) | set(ENV_KWARGS)))
        raise TypeError(f"unknown kwarg(s) {sorted(unknown)} for OOD/{task}-{variant}; "
                        f"valid: {valid}")
    own = catalog.VARIANTS[variant].kwargs
    p = {**catalog.TRAIN_DEFAULTS, **own, **overrides}
    for name, kw in catalog.SHIFT_KWARGS.items():
        p[name] = check_kwarg(kw, p[name])
    if p["camera"] == "paper":
        if p["elevation"] is not None:
            raise ValueError("elevation cannot be set with camera='paper': it fixes the "
                             f"elevation at {catalog.PAPER_ELEVATION:g} deg")
        p["elevation"] = catalog.PAPER_ELEVATION
    for name, kw in catalog.SHIFT_KWARGS.items():
        if kw.tasks is not None and task not in kw.tasks and p[name] != kw.train:
            raise ValueError(f"{name} does not apply to {task}; it applies to "
                             f"{', '.join(kw.tasks)}")
    drawn = [name for name in catalog.DIST_RANGES if name in overrides]
    if p["dist_split"] is not None and drawn:
        raise ValueError(f"{', '.join(drawn)} cannot be set with dist_split: the split "
                         f"samples it")
    for name, kw in catalog.SHIFT_KWARGS.items():
        ours = own.get(name, kw.train)
        if kw.fixed_by_id and p[name] != ours:
            # the value is what the variant is, not a severity: another value would build
            # another ID's env under this one's name (and its eval_seeds)
            other = next((v for v, var in catalog.VARIANTS.items()
                          if var.kwargs == ({} if p[name] == kw.train else {name: p[name]})
                          and catalog.Entry(task, v) in catalog.ENTRIES), None)
            hint = f"; make OOD/{task}-{other}-v0 instead" if other else ""
            raise ValueError(f"{name}={p[name]!r} contradicts OOD/{task}-{variant}-v0 "
                             f"({name}={ours!r}){hint}")
    return p


def dist_interval(name: str, split: str) -> tuple[float, float]:
    """The half-open part [lo, hi) of DIST_RANGES[name] that a split samples from."""
    lo, hi = catalog.DIST_RANGES[name]
    cut = lo + catalog.DIST_TRAIN_FRACTION * (hi - lo)
    return (lo, cut) if split == "train" else (cut, hi)


def sample_context(params: Mapping[str, Any], rng: np.random.Generator) -> dict[str, Any]:
    """The episode's context: every sampled or fixed shift value (no model access)."""
    ctx: dict[str, Any] = {"azimuth": float(rng.uniform(*params["azimuth_range"]))}
    ctx.update({name: params[name] for name, row in catalog.SHIFT_KWARGS.items()
                if row.in_context})
    # the factors a Dist split draws are 1 (Train) on every other env
    ctx.update({name: 1.0 for name in catalog.DIST_RANGES if name not in ctx})
    ctx["split"] = params["dist_split"] or "fixed"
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
        # the rewards) but also stat.extent (changes the image), stat.center and the cam_*0
        # fields: all but the masses put back.
        cams = {f: getattr(self.model, f).copy() for f in ("cam_pos0", "cam_poscom0", "cam_mat0")}
        mujoco.mj_setConst(self.model, self._scratch)
        self.model.stat.extent = self._extent
        self.model.stat.center[:] = self._center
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
