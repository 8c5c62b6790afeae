"""Statistics of the leaderboard: thin wrappers around rliable (Agarwal et al., 2021).

- :func:`cell_estimate` — one table cell: the mean over seeds and a 95 % stratified
  bootstrap interval (rliable's ``get_interval_estimates`` on a seeds x 1 matrix: with one
  task, the strata are that task and the bootstrap resamples seeds).
- :func:`iqm_estimates` — across tasks: IQM over all (seed, task) scores with stratified
  bootstrap 95 % CIs (seeds resampled within each task).
- :func:`performance_profiles` — fraction of runs above tau, with CIs.
- :func:`probability_of_improvement` — P(X > Y) between agents, with CIs.
- :func:`normalise` — a job's score on a common scale: DMC return / 1000, Fetch success
  rate (a result without that metric is missing, never 0).

A score matrix is ``[runs, tasks]`` (rliable's layout). Missing values are ``nan``;
callers drop tasks that are incomplete for an agent (:func:`complete_tasks`).
"""
from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

CONFIDENCE = 0.95
DEFAULT_REPS = 2000


def _rly():
    try:
        from rliable import library as rly, metrics
    except ImportError as e:  # pragma: no cover - the 'stats' extra
        raise ImportError("the leaderboard needs rliable: pip install 'ood-suite[stats]' "
                          f"(rliable>=1.0, pandas<3): {e}") from None
    return rly, metrics


def _state(seed: int):
    return np.random.RandomState(seed)


@contextlib.contextmanager
def _seeded(seed: int):
    """numpy's global generator seeded for the block, then restored. rliable's bootstraps
    (1.2) draw from it whatever ``random_state`` says, so without this an interval
    depends on what ran before it; restoring leaves the caller's generator untouched."""
    saved = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(saved)


def family_of(env_id: str) -> str:
    from ood_suite import catalog
    try:
        return catalog.entry(env_id).task_info.family
    except KeyError:
        return "fetch" if "Fetch" in env_id else "dmc"


#: the normalised score's DMC divisor: dm_control's most return (1000 control steps of
#: reward <= 1)
DMC_MAX = 1000


def normalise(env_id: str, row: Mapping[str, Any]) -> float | None:
    """DMC: return / 1000; Fetch: success rate. None when the metric is absent."""
    v = raw_score(env_id, row)
    return None if v is None else normalised(env_id, v)


def normalised(env_id: str, score: float) -> float:
    """A cell's number (``raw_score``) on the normalised scale."""
    return score / DMC_MAX if family_of(env_id) == "dmc" else score


def raw_score(env_id: str, row: Mapping[str, Any]) -> float | None:
    """The number a table cell shows: DMC return (0..1000), Fetch success rate (0..1)."""
    key = "success_rate" if family_of(env_id) == "fetch" else "return_mean"
    v = row.get(key)
    return None if v is None else float(v)


@dataclass(frozen=True)
class Estimate:
    mean: float
    lo: float | None      # None: no interval (fewer than 2 seeds)
    hi: float | None
    n: int

    def as_dict(self) -> dict[str, Any]:
        return {"mean": self.mean, "lo": self.lo, "hi": self.hi, "n": self.n}


def cell_estimate(values: Sequence[float], reps: int = DEFAULT_REPS, seed: int = 0
                  ) -> Estimate | None:
    """Mean over seeds with a 95 % stratified bootstrap interval (None if no value)."""
    x = np.asarray([v for v in values if v is not None and not math.isnan(v)], dtype=float)
    if x.size == 0:
        return None
    if x.size == 1:
        return Estimate(float(x[0]), None, None, 1)
    rly, _ = _rly()
    with _seeded(seed):
        point, ci = rly.get_interval_estimates({"a": x.reshape(-1, 1)},
                                               lambda s: np.array([np.mean(s)]), reps=reps,
                                               confidence_interval_size=CONFIDENCE,
                                               random_state=_state(seed))
    return Estimate(float(point["a"][0]), float(ci["a"][0, 0]), float(ci["a"][1, 0]),
                    int(x.size))


def iqm(scores: np.ndarray) -> float:
    """Interquartile mean of every score of a [runs, tasks] matrix (rliable's)."""
    _, metrics = _rly()
    return float(metrics.aggregate_iqm(np.asarray(scores, dtype=float)))


def complete_tasks(matrices: Mapping[str, np.ndarray]) -> np.ndarray:
    """Boolean mask of the task columns where no agent has a missing (nan) run."""
    masks = [~np.isnan(m).any(axis=0) for m in matrices.values()]
    return np.logical_and.reduce(masks) if masks else np.zeros(0, bool)


def iqm_estimates(matrices: Mapping[str, np.ndarray], reps: int = DEFAULT_REPS, seed: int = 0
                  ) -> dict[str, Estimate]:
    """IQM with stratified bootstrap CIs per agent ([runs, tasks] each, no nan)."""
    rly, metrics = _rly()
    mats = {k: np.asarray(v, dtype=float) for k, v in matrices.items()}
    out = {}
    for name, m in mats.items():
        if m.size == 0:
            continue
        if m.shape[0] < 2:
            out[name] = Estimate(iqm(m), None, None, m.shape[0])
            continue
        with _seeded(seed):
            point, ci = rly.get_interval_estimates(
                {name: m}, lambda s: np.array([metrics.aggregate_iqm(s)]), reps=reps,
                confidence_interval_size=CONFIDENCE, random_state=_state(seed))
        out[name] = Estimate(float(point[name][0]), float(ci[name][0, 0]),
                             float(ci[name][1, 0]), m.shape[0])
    return out


def performance_profiles(matrices: Mapping[str, np.ndarray], taus: np.ndarray | None = None,
                         reps: int = DEFAULT_REPS, seed: int = 0):
    """(taus, profiles, cis): fraction of runs with normalised score > tau."""
    rly, _ = _rly()
    taus = np.linspace(0.0, 1.0, 41) if taus is None else np.asarray(taus)
    mats = {k: np.asarray(v, dtype=float) for k, v in matrices.items() if np.size(v)}
    if not mats:
        return taus, {}, {}
    if min(m.shape[0] for m in mats.values()) < 2:
        prof = {k: np.array([np.mean(m > t) for t in taus]) for k, m in mats.items()}
        return taus, prof, None
    with _seeded(seed):   # the profile bootstrap has no random_state argument
        prof, cis = rly.create_performance_profile(mats, taus, reps=reps,
                                                   confidence_interval_size=CONFIDENCE)
    return taus, prof, cis


def poi_fast(x: np.ndarray, y: np.ndarray) -> float:
    """rliable's probability of improvement, vectorised: per task the Mann-Whitney
    statistic U / (n m) (ties count half), averaged over tasks. Equal to
    ``rliable.metrics.probability_of_improvement`` (a test checks it) and much faster,
    which matters inside the bootstrap."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    gt = (x[:, None, :] > y[None, :, :]).mean(axis=(0, 1))
    eq = (x[:, None, :] == y[None, :, :]).mean(axis=(0, 1))
    return float(np.mean(gt + 0.5 * eq))


def probability_of_improvement(matrices: Mapping[str, np.ndarray], pairs: Sequence[tuple[str, str]],
                               reps: int = DEFAULT_REPS, seed: int = 0
                               ) -> dict[str, Estimate]:
    """P(X > Y) for each (X, Y) pair (same tasks, any run counts), keyed 'X,Y'."""
    rly, metrics = _rly()
    out = {}
    for x, y in pairs:
        mx, my = np.asarray(matrices[x], float), np.asarray(matrices[y], float)
        if mx.size == 0 or my.size == 0:
            continue
        p = poi_fast(mx, my)
        key = f"{x},{y}"
        if min(mx.shape[0], my.shape[0]) < 2:
            out[key] = Estimate(p, None, None, min(mx.shape[0], my.shape[0]))
            continue
        with _seeded(seed):
            point, ci = rly.get_interval_estimates(
                {key: [mx, my]}, lambda a, b: np.array([poi_fast(a, b)]),
                reps=reps, confidence_interval_size=CONFIDENCE, random_state=_state(seed))
        out[key] = Estimate(float(point[key][0]), float(ci[key][0, 0]), float(ci[key][1, 0]),
                            min(mx.shape[0], my.shape[0]))
    return out
