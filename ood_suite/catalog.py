"""The task x variant table: the one source of truth of the suite.

Registration (`ood_suite.registration`), `ood-suite list`, BENCHMARK.md's tables (checked
by a test) and the test suite are all derived from the data below. Adding a task or a
variant is one entry here; a shift kwarg is one row of SHIFT_KWARGS (its validation, its
docs and its tests follow from the row) plus the code that applies it to the model.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Mapping

ENV_VERSION = "v0"
NAMESPACE = "OOD"


@dataclass(frozen=True)
class Task:
    family: str               # "dmc" or "fetch"
    domain: str               # dm_control domain, or the Fetch task name
    dm_task: str              # dm_control task name ("" for Fetch)
    camera: int | None        # dm_control camera id rendered by default (Fetch: own camera)
    torso: str | None = None  # body whose mass the Dist splits perturb
    goal_task: bool = False   # has a sampled target (goal_band applies: GOAL_TASKS)
    notes: str = ""
    # control steps per episode (DMC: dm_control's time limit; Fetch: the suite's own
    # truncation), and the action repeat the env uses unless given one
    episode_steps: int = field(kw_only=True)
    action_repeat: int = field(kw_only=True)

    def agent_steps(self, action_repeat: int | None = None) -> int:
        """Agent steps per episode at ``action_repeat`` (default: the task's own)."""
        return -(-self.episode_steps // (action_repeat or self.action_repeat))


@dataclass(frozen=True)
class Variant:
    axis: str                          # the one axis it shifts relative to Train
    kwargs: Mapping[str, Any]          # shift magnitudes, as env kwargs
    tasks: tuple[str, ...] | None      # None: every task
    description: str
    fields: str = ""                   # the model fields it writes (BENCHMARK.md)
    # (task, reason) pairs where the shift provably changes nothing; tests check they are inert
    inert: Mapping[str, str] = field(default_factory=dict)


DMC_TASKS = ("AcrobotSwingup", "ReacherHard", "HopperHop", "WalkerWalk", "WalkerRun",
             "CheetahRun", "QuadrupedRun", "QuadrupedEscape", "HumanoidWalk")
FETCH_TASKS = ("FetchReach", "FetchPush", "FetchSlide")

# The episode of each family: DMC 1000 control steps, action repeat 2 (DreamerV3, 2023);
# Fetch 50 steps at its native 25 Hz control (the gymnasium-robotics TimeLimit's length).
_DMC = {"episode_steps": 1000, "action_repeat": 2}
_FETCH = {"episode_steps": 50, "action_repeat": 1}

TASKS: dict[str, Task] = {
    "AcrobotSwingup": Task("dmc", "acrobot", "swingup", 0, **_DMC),
    "ReacherHard": Task("dmc", "reacher", "hard", 0, goal_task=True, **_DMC),
    "HopperHop": Task("dmc", "hopper", "hop", 0, torso="torso", **_DMC),
    "WalkerWalk": Task("dmc", "walker", "walk", 0, torso="torso", **_DMC),
    "WalkerRun": Task("dmc", "walker", "run", 0, torso="torso", **_DMC),
    "CheetahRun": Task("dmc", "cheetah", "run", 0, torso="torso", **_DMC),
    "QuadrupedRun": Task("dmc", "quadruped", "run", 2, torso="torso", **_DMC),
    "QuadrupedEscape": Task("dmc", "quadruped", "escape", 2, torso="torso", **_DMC),
    "HumanoidWalk": Task("dmc", "humanoid", "walk", 0, torso="torso", **_DMC),
    "FetchReach": Task("fetch", "reach", "", None, goal_task=True, **_FETCH),
    "FetchPush": Task("fetch", "push", "", None, goal_task=True, **_FETCH),
    "FetchSlide": Task("fetch", "slide", "", None, goal_task=True, **_FETCH),
}

# Named camera settings (the `camera` kwarg). "task": the task's own camera (DMC: the
# camera DreamerV3 renders; Fetch: the suite's view), its own elevation. "paper": the
# supplementary's Train camera (§8.2): azimuth 0 deg, elevation PAPER_ELEVATION deg below
# the horizon, i.e. the task's camera pitched about its look-at point (BENCHMARK.md says
# what that shows per task). UnseenView turns either about the vertical axis.
CAMERA_SETTINGS = ("task", "paper")
PAPER_ELEVATION = 15.0

# Distribution-extrapolation splits (DistTrain / UnseenDist): each factor multiplies its
# nominal model value. DistTrain draws every factor from the lower TRAIN_FRACTION of its
# range, UnseenDist from the rest. Ranges are symmetric in log-scale around the nominal
# model (x0.5 .. x2), so DistTrain contains the nominal model and UnseenDist is a pure
# extrapolation towards a heavier, more damped, grippier robot (BENCHMARK.md).
DIST_RANGES: dict[str, tuple[float, float]] = {
    "torso_mass_scale": (0.5, 2.0),
    "damping_scale": (0.5, 2.0),
    "friction_scale": (0.5, 2.0),
}
DIST_TRAIN_FRACTION = 0.8
DIST_TASKS = ("WalkerWalk", "WalkerRun", "CheetahRun")
BLOCK_TASKS = ("FetchPush", "FetchSlide")                          # a Fetch block to shift
GOAL_TASKS = tuple(t for t, s in TASKS.items() if s.goal_task)     # a sampled target


@dataclass(frozen=True)
class ShiftKwarg:
    """One shift kwarg of ``gym.make``: what ``shifts.resolve_params`` validates, what
    BENCHMARK.md's kwarg table says and what the tests try, from this row alone."""
    name: str
    kind: str                # "float", "int", "pair" (low <= high floats) or "choice"
    valid: tuple             # closed interval (lo, hi); the choices for "choice"
    train: Any               # the Train value
    tasks: tuple[str, ...] | None   # the tasks a non-Train value applies to (None: all)
    doc: str                 # its meaning, one line of BENCHMARK.md
    optional: bool = False   # None is valid too ("not set")
    # the variant's own value only: it says which env this is, not a severity
    fixed_by_id: bool = False
    # copied into every episode's context under its own name (shifts.sample_context);
    # the other rows enter it as what they produce (the sampled azimuth, the split)
    in_context: bool = False

    @property
    def valid_text(self) -> str:
        """The valid values in words (error messages and BENCHMARK.md)."""
        if self.kind == "choice":
            return ", ".join(map(repr, self.valid))
        lo, hi = self.valid
        if self.kind == "int":
            ints = [str(i) for i in range(lo, hi + 1)]
            if len(ints) > 5:
                return f"an integer in [{lo}, {hi}]"
            return "the integer " + (ints[0] if len(ints) == 1 else
                                     f"{', '.join(ints[:-1])} or {ints[-1]}")
        if self.kind == "pair":
            return f"a pair (low, high) in [{lo}, {hi}], low <= high"
        return f"[{lo}, {hi}]" + (" or None" if self.optional else "")


# The shift kwargs: Train is every row's `train` value; each variant sets exactly one axis
# to another value (VARIANTS). A new kwarg is a row here and the code that applies it.
SHIFT_KWARGS: dict[str, ShiftKwarg] = {k.name: k for k in (
    ShiftKwarg("azimuth_range", "pair", (-180.0, 180.0), (0.0, 0.0), None,
               "camera azimuth shift ~ U[low, high] deg per episode, about the look-at point"),
    ShiftKwarg("elevation", "float", (-89.0, 90.0), None, None,
               "camera elevation (deg below the horizon); `None` = the task's camera",
               optional=True),
    ShiftKwarg("gravity_scale", "float", (0.1, 3.0), 1.0, None, "multiplies `opt.gravity`",
               in_context=True),
    ShiftKwarg("friction_scale", "float", (0.05, 5.0), 1.0, None,
               "multiplies the sliding friction of every geom", in_context=True),
    ShiftKwarg("n_objects", "int", (1, 3), 1, BLOCK_TASKS,
               "dynamic blocks: the goal block `object0` and pushable distractors",
               in_context=True),
    ShiftKwarg("goal_band", "pair", (0.0, 1.0), (0.0, 0.5), GOAL_TASKS,
               "goals drawn between these fractions of the workspace radius, uniformly in "
               "area (FetchReach: in volume, 3-D)", in_context=True),
    ShiftKwarg("block_mass", "float", (0.1, 50.0), 2.0, BLOCK_TASKS,
               "kg, Fetch block `object0`, inertia scaled with it", in_context=True),
    ShiftKwarg("dist_split", "choice", (None, "train", "test"), None, DIST_TASKS,
               '`"train"` (lower 80 %) or `"test"` (upper 20 %) of the Dist ranges; another '
               "value than the ID's raises `ValueError`, and so does passing a factor the "
               "split draws (`friction_scale`)", fixed_by_id=True),
    ShiftKwarg("camera", "choice", CAMERA_SETTINGS, "task", None,
               "`\"task\"`: the task's own camera and elevation; `\"paper\"`: the "
               f"supplementary's Train camera, azimuth 0°, elevation {PAPER_ELEVATION:g}° (see "
               "Train configuration); `elevation` cannot be passed with `\"paper\"`"),
)}

# A view of SHIFT_KWARGS (read-only; edit the table): the Train value of each kwarg.
TRAIN_DEFAULTS: Mapping[str, Any] = MappingProxyType(
    {k: r.train for k, r in SHIFT_KWARGS.items()})

_NO_CONTACT = "nothing touches anything: contact friction never acts"
_DIST_FIELDS = ("body_mass, body_inertia of the torso; mj_setConst; dof_damping (all dofs); "
                "geom_friction[:, 0]")

VARIANTS: dict[str, Variant] = {
    "Train": Variant("none", {}, None, "the training configuration"),
    "UnseenView": Variant(
        "camera", {"azimuth_range": (0.0, 90.0)}, None,
        "camera azimuth ~ U[0, 90] deg per episode about the look-at point",
        fields="DMC: cam_poscom0 + cam_mat0 (tracking cameras) or cam_pos + cam_quat "
               "(fixed); Fetch: the free render camera's azimuth"),
    "UnseenObject": Variant(
        "objects", {"n_objects": 3}, BLOCK_TASKS,
        "3 dynamic blocks instead of 1 (the goal block and two pushable distractors)",
        fields="model built with free bodies object1, object2 (placed at reset)"),
    "UnseenGoal": Variant(
        "goal", {"goal_band": (0.8, 1.0)}, ("FetchReach", "ReacherHard"),
        "goals in the outer 20 % of the workspace radius (Train: inner 50 %)",
        fields="Reacher: geom_pos['target']; Fetch: the env's goal (and target site)"),
    "UnseenGravity": Variant(
        "gravity", {"gravity_scale": 1.5}, None, "gravity x1.5", fields="opt.gravity",
        inert={"ReacherHard": "the arm moves in the horizontal plane, gravity is along its "
                              "hinge axes"}),
    "UnseenFriction": Variant(
        "friction", {"friction_scale": 2.0}, None, "sliding friction of every geom x2",
        fields="geom_friction[:, 0]",
        # not FetchReach here: its goals reach 1.5 cm below the table top, so the gripper
        # can touch the table (measured practically inert: PRACTICALLY_INERT)
        inert={"ReacherHard": _NO_CONTACT, "AcrobotSwingup": _NO_CONTACT}),
    "HeavyBlock": Variant(
        "block_mass", {"block_mass": 10.0}, BLOCK_TASKS,
        "block mass 2 kg -> 10 kg (inertia scaled with it)",
        fields="body_mass, body_inertia of object0; mj_setConst"),
    "DistTrain": Variant(
        "dist", {"dist_split": "train"}, DIST_TASKS,
        "torso mass, joint damping, contact friction ~ lower 80 % of their ranges",
        fields=_DIST_FIELDS),
    "UnseenDist": Variant(
        "dist", {"dist_split": "test"}, DIST_TASKS,
        "torso mass, joint damping, contact friction ~ upper 20 % of their ranges",
        fields=_DIST_FIELDS),
}


# ---- what is the paper's and what is this suite's ---------------------------------------
# The supplementary (§6.3, §8.1, §8.2, Tables 5, 6, 8) names these task x variant pairs;
# the reference is where. Train of every task: Table 6 lists the twelve tasks.
_DIST_REF = "§8.2: 'Walker and Cheetah Unseen Dist.'"
PAPER_PAIRS: dict[tuple[str, str], str] = {
    **{(t, "Train"): "Table 6 (the task list)" for t in TASKS},
    ("ReacherHard", "UnseenView"): "§8.1 (oracle ~954, DreamSAC ~321), Table 5",
    ("FetchPush", "UnseenView"): "§6.3: 'FetchPush New View'",
    ("ReacherHard", "UnseenGoal"): "§8.2: 'the Unseen Goal task (in FetchReach and Reacher)'",
    ("FetchReach", "UnseenGoal"): "§8.2: 'the Unseen Goal task (in FetchReach and Reacher)'",
    ("WalkerWalk", "UnseenGravity"): "Table 8: Walker-walk, gravity 1x -> 1.5x",
    **{(t, v): _DIST_REF + ("" if t == "CheetahRun" else " (which Walker task: not said)")
       for t in DIST_TASKS for v in ("DistTrain", "UnseenDist")},
}
# Variants the supplementary defines without naming a task for them: the tasks are ours.
PAPER_VARIANTS_WITHOUT_TASKS = {
    "UnseenObject": "§8.2: 'increase the number of dynamic objects from 1 to 3'",
    "UnseenFriction": "§8.2: 'friction by 2.0x'",
    "HeavyBlock": "§8.2: 'GymFetch Heavy Block', 'mass to 10kg'",
}


def source(task: str, variant: str) -> tuple[str, str]:
    """("paper" | "paper-variant" | "suite", why): does the supplementary name this pair
    ("paper"), define the variant but name no task for it ("paper-variant": the task choice
    is ours), or name the variant on other tasks only ("suite": our extension)?"""
    if (task, variant) in PAPER_PAIRS:
        return "paper", PAPER_PAIRS[(task, variant)]
    if variant in PAPER_VARIANTS_WITHOUT_TASKS:
        return "paper-variant", PAPER_VARIANTS_WITHOUT_TASKS[variant] + "; no task named"
    named = sorted(t for t, v in PAPER_PAIRS if v == variant)
    return "suite", f"the supplementary names {variant} on {', '.join(named)} only"


# Settings: the supplementary's, and this suite's own choices or extensions.
SETTINGS: tuple[tuple[str, str, str], ...] = (
    ("Train camera azimuth 0 deg, elevation 15 deg", "paper",
     "§8.2; the suite's default keeps each task's own elevation, camera='paper' gives 15 deg"),
    ("each task's own camera and elevation (the default), Fetch's close free camera", "suite",
     "BENCHMARK.md, Train configuration and Fetch notes"),
    ("UnseenView: azimuth ~ U[0, 90] deg", "paper", "§8.2"),
    ("UnseenObject: 3 dynamic objects (Train 1)", "paper", "§8.2"),
    ("n_objects=2", "suite", "a severity between Train and UnseenObject"),
    ("ReacherHard, FetchReach: Train goals in the inner 50 %, UnseenGoal in the outer 20 % "
     "of the workspace radius", "paper", "§8.2"),
    ("FetchPush, FetchSlide Train goals in the inner-50 % annulus (not the base env's box)",
     "suite", "the §8.2 rule carried over to the tasks it does not name"),
    ("gravity x1.5, friction x2, block 2 -> 10 kg", "paper", "§8.2"),
    ("Dist: torso mass, joint damping and contact friction together; DistTrain the lower "
     "80 %, UnseenDist the upper 20 % of the range", "paper", "§8.2"),
    ("Dist range x[0.5, 2] for each factor", "suite", "the supplementary gives no range"),
)


# Shifts that act on the model but, measured by `python -m ood_suite.inertness` (states,
# rewards and first frames of fixed action sequences against Train, the same seeds), stay
# below its tolerance: registered, labelled, and kept out of the OOD aggregates.
PRACTICALLY_INERT: dict[str, str] = {
    "OOD/FetchReach-UnseenGravity-v0":
        "the gripper is a mocap body (gravity does not move it) and there is no block: "
        "measured over 3 seeds x (random, scripted reach), the state moves by 2.3 mm at most "
        "and the reward by 2.3e-3 m (tolerance 1e-2)",
    "OOD/FetchReach-UnseenFriction-v0":
        "the gripper touches the table only for the goals below its top (down to 1.5 cm): "
        "measured over 3 seeds x (random, scripted reach), the state moves by 0.63 mm at "
        "most and the reward by 3.7e-4 m (tolerance 1e-2)",
}


@dataclass(frozen=True)
class Entry:
    task: str
    variant: str

    @property
    def env_id(self) -> str:
        return f"{NAMESPACE}/{self.task}-{self.variant}-{ENV_VERSION}"

    @property
    def task_info(self) -> Task:
        return TASKS[self.task]

    @property
    def kwargs(self) -> dict[str, Any]:
        """Shift kwargs of this entry (on top of TRAIN_DEFAULTS)."""
        return dict(VARIANTS[self.variant].kwargs)

    @property
    def train_id(self) -> str:
        """The env an agent trains on before facing this one: DistTrain for both envs of the
        Dist axis (DistTrain is a training env, its own counterpart, as Train is), else Train."""
        base = "DistTrain" if VARIANTS[self.variant].axis == "dist" else "Train"
        return Entry(self.task, base).env_id

    @property
    def inert(self) -> str | None:
        """Why the shift changes (practically) nothing here; None where it acts."""
        return VARIANTS[self.variant].inert.get(self.task) or PRACTICALLY_INERT.get(self.env_id)

    @property
    def source(self) -> str:
        """"paper", "paper-variant" or "suite" (see ``catalog.source``)."""
        return source(self.task, self.variant)[0]

    @property
    def inert_kind(self) -> str | None:
        """"exact" (provably no effect), "measured" (below the tolerance of
        ood_suite.inertness) or None."""
        if VARIANTS[self.variant].inert.get(self.task):
            return "exact"
        return "measured" if self.env_id in PRACTICALLY_INERT else None


ENTRIES: tuple[Entry, ...] = tuple(
    Entry(t, v) for v, var in VARIANTS.items() for t in TASKS
    if var.tasks is None or t in var.tasks)
_BY_ID = {e.env_id: e for e in ENTRIES}


def env_ids(task: str | None = None, variant: str | None = None) -> list[str]:
    """Registered IDs, optionally filtered by task and/or variant."""
    return [e.env_id for e in ENTRIES
            if (task is None or e.task == task) and (variant is None or e.variant == variant)]


def split_module(env_id: str) -> tuple[str | None, str]:
    """(module, ID) of Gymnasium's ``module:ID`` spelling (``gym.make("ood_suite:OOD/...")``
    imports the module, then makes the ID); (None, ID) for a bare ID."""
    module, sep, bare = env_id.partition(":")
    return (module, bare) if sep else (None, env_id)


def bare_id(env_id: str) -> str:
    """``env_id`` without a module prefix: ``ood_suite:OOD/X`` and ``OOD/X`` are one env."""
    return split_module(env_id)[1]


def entry(env_id: str) -> Entry:
    """Catalog entry of an ID (``ood_suite:`` prefix allowed); KeyError with suggestions."""
    env_id = bare_id(env_id)
    try:
        return _BY_ID[env_id]
    except KeyError:
        import difflib
        near = difflib.get_close_matches(env_id, _BY_ID, n=3, cutoff=0.6)
        hint = f" Did you mean: {', '.join(near)}?" if near else " See `ood-suite list`."
        raise KeyError(f"unknown env ID {env_id!r}.{hint}") from None


def train_id(env_id: str) -> str:
    return entry(env_id).train_id
