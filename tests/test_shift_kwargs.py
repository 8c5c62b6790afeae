"""Every shift kwarg is validated, documented and applies as its row of
``catalog.SHIFT_KWARGS`` says (issue 18). The tests are parametrized from the table: a new
row is tested without a new test. They call ``shifts.resolve_params`` (what ``gym.make``
calls, tests/test_suite_envs.py) and build no env.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from ood_suite import catalog, shifts

ROOT = Path(__file__).resolve().parents[1]
KWARGS = list(catalog.SHIFT_KWARGS.values())
NAMES = [kw.name for kw in KWARGS]


def applies_to(kw: catalog.ShiftKwarg) -> list[str]:
    return list(catalog.TASKS) if kw.tasks is None else list(kw.tasks)


def other_values(kw: catalog.ShiftKwarg) -> list:
    """Valid values other than Train's: the ends (and middle) of the range, each choice."""
    if kw.kind == "choice":
        values = list(kw.valid)
    else:
        lo, hi = kw.valid
        if kw.kind == "pair":
            values = [(lo, hi), (lo, lo), (hi, hi), ((lo + hi) / 2, hi)]
        elif kw.kind == "int":
            values = list(range(lo, hi + 1))[:5] + [hi]
        else:
            values = [lo, hi, (lo + hi) / 2] + ([None] if kw.optional else [])
    return [v for v in values if v != kw.train]


def bad_values(kw: catalog.ShiftKwarg) -> list[tuple[object, str]]:
    """(a value, what the ValueError must say) for each way a value can be wrong."""
    valid = re.escape(kw.valid_text)
    if kw.kind == "choice":
        return [("no-such-value", rf"{kw.name}='no-such-value'; valid: {valid}")]
    lo, hi = kw.valid
    below, above = lo - 1 - abs(lo), hi + 1 + abs(hi)
    if kw.kind == "pair":
        bad = [((lo, above), f"out of range; valid: {valid}"),
               ((below, hi), f"out of range; valid: {valid}"),
               (("a", hi), f"out of range; valid: {valid}"),
               ((True, hi), f"out of range; valid: {valid}"),
               (lo, "must be a pair"), ((lo, lo, hi), "must be a pair")]
        return bad + ([((hi, lo), "must have low <= high")] if lo < hi else [])
    bad = [(below, valid), (above, valid), ("heavy", valid), (True, valid)]
    bad += [(float(hi), valid)] if kw.kind == "int" else [(float("nan"), valid)]
    bad += [] if kw.optional else [(None, valid)]
    return [(v, rf"{kw.name}={re.escape(repr(v))} is out of range; valid: {m}")
            for v, m in bad]


def variant_with(task: str, kw: catalog.ShiftKwarg, value) -> str:
    """The variant of ``task`` that accepts ``value``: Train, or for a kwarg fixed by the ID
    the variant whose own value it is."""
    if not kw.fixed_by_id or value == kw.train:
        return "Train"
    return next(v for v, var in catalog.VARIANTS.items()
                if var.kwargs == {kw.name: value} and catalog.Entry(task, v) in catalog.ENTRIES)


@pytest.mark.parametrize("kw", KWARGS, ids=NAMES)
def test_the_train_value_is_valid_and_is_what_train_gets(kw):
    assert shifts.check_kwarg(kw, kw.train) == kw.train
    assert catalog.TRAIN_DEFAULTS[kw.name] == kw.train
    for task in catalog.TASKS:
        assert shifts.resolve_params(task, "Train", {})[kw.name] == kw.train


@pytest.mark.parametrize("kw", KWARGS, ids=NAMES)
def test_valid_values_are_accepted_where_the_kwarg_applies(kw):
    values = other_values(kw)
    assert values, f"{kw.name}: no valid value other than Train's {kw.train!r}"
    for task in applies_to(kw):
        for value in values:
            p = shifts.resolve_params(task, variant_with(task, kw, value), {kw.name: value})
            canonical = shifts.check_kwarg(kw, value)
            assert p[kw.name] == canonical and type(p[kw.name]) is type(canonical)


@pytest.mark.parametrize("kw", [kw for kw in KWARGS if kw.in_context],
                         ids=[kw.name for kw in KWARGS if kw.in_context])
def test_a_context_kwarg_reaches_the_episode_context_as_given(kw):
    """``in_context`` rows are copied into ``info["context"]`` by name, from the table."""
    task = applies_to(kw)[0]
    value = other_values(kw)[0]
    p = shifts.resolve_params(task, variant_with(task, kw, value), {kw.name: value})
    ctx = shifts.sample_context(p, np.random.default_rng(0))
    assert ctx[kw.name] == p[kw.name] != kw.train


def test_the_episode_context_has_a_value_for_every_context_row_and_dist_factor():
    ctx = shifts.sample_context(shifts.resolve_params("WalkerWalk", "Train", {}),
                                np.random.default_rng(0))
    names = {kw.name for kw in KWARGS if kw.in_context} | set(catalog.DIST_RANGES)
    assert names <= set(ctx) and all(ctx[n] == 1.0 for n in catalog.DIST_RANGES)
    assert ctx["split"] == "fixed" and ctx["azimuth"] == 0.0


@pytest.mark.parametrize("kw, value, message",
                         [(kw, v, m) for kw in KWARGS for v, m in bad_values(kw)],
                         ids=[f"{kw.name}={v!r}" for kw in KWARGS for v, _ in bad_values(kw)])
def test_a_bad_value_raises_naming_the_valid_values(kw, value, message):
    with pytest.raises(ValueError, match=message):
        shifts.check_kwarg(kw, value)
    with pytest.raises(ValueError, match=message):
        shifts.resolve_params(applies_to(kw)[0], "Train", {kw.name: value})


@pytest.mark.parametrize("kw", [kw for kw in KWARGS if kw.tasks is not None],
                         ids=[kw.name for kw in KWARGS if kw.tasks is not None])
def test_a_shift_is_refused_on_the_tasks_it_does_not_apply_to(kw):
    others = [t for t in catalog.TASKS if t not in kw.tasks]
    assert others, f"{kw.name} applies to every task: its row should say tasks=None"
    for task in others:
        resolve = shifts.resolve_params(task, "Train", {kw.name: kw.train})   # Train's: fine
        assert resolve[kw.name] == kw.train
        for value in other_values(kw):
            with pytest.raises(ValueError, match=re.escape(
                    f"{kw.name} does not apply to {task}; it applies to {', '.join(kw.tasks)}")):
                shifts.resolve_params(task, "Train", {kw.name: value})


@pytest.mark.parametrize("kw", [kw for kw in KWARGS if kw.fixed_by_id],
                         ids=[kw.name for kw in KWARGS if kw.fixed_by_id])
def test_a_kwarg_fixed_by_the_id_cannot_make_another_ids_env(kw):
    for e in catalog.ENTRIES:
        if e.task not in applies_to(kw):
            continue
        ours = catalog.VARIANTS[e.variant].kwargs.get(kw.name, kw.train)
        assert shifts.resolve_params(e.task, e.variant, {kw.name: ours})[kw.name] == ours
        for value in [kw.train, *other_values(kw)]:
            if value == ours:
                continue
            other = variant_with(e.task, kw, value)
            with pytest.raises(ValueError, match=re.escape(
                    f"contradicts OOD/{e.task}-{e.variant}-v0 ({kw.name}={ours!r}); "
                    f"make OOD/{e.task}-{other}-v0 instead")):
                shifts.resolve_params(e.task, e.variant, {kw.name: value})


def test_an_unknown_kwarg_is_a_type_error_listing_every_kwarg():
    with pytest.raises(TypeError, match="unknown kwarg") as err:
        shifts.resolve_params("WalkerWalk", "Train", {"gravity_scal": 1.2})
    valid = str(err.value).split("valid: ")[1].split(", ")
    assert set(catalog.SHIFT_KWARGS) | set(shifts.ENV_KWARGS) == set(valid)


@pytest.mark.parametrize("variant", [v for v in catalog.VARIANTS if v != "Train"])
def test_every_variant_shifts_table_kwargs_on_tasks_they_apply_to(variant):
    var = catalog.VARIANTS[variant]
    assert var.kwargs, f"{variant} shifts nothing"
    for name, value in var.kwargs.items():
        kw = catalog.SHIFT_KWARGS[name]
        assert shifts.check_kwarg(kw, value) == value and value != kw.train
        tasks = [e.task for e in catalog.ENTRIES if e.variant == variant]
        assert set(tasks) <= set(applies_to(kw)), (variant, name)


@pytest.mark.parametrize("kw", KWARGS, ids=NAMES)
def test_benchmark_md_documents_the_kwarg(kw):
    text = (ROOT / "BENCHMARK.md").read_text()
    tasks = "all" if kw.tasks is None else ", ".join(kw.tasks)
    row = next(line for line in text.splitlines() if line.startswith(f"| `{kw.name}` |"))
    assert kw.doc in row and kw.valid_text in row and f"| `{kw.train!r}` | {tasks} |" in row
