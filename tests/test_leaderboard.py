"""Leaderboard: aggregation with known answers, rendering every table from a fixture
results store (written through the store's own API), resume (a second run runs no job),
and missing results shown as missing, never as 0."""
from __future__ import annotations

import os
import re

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

pytest.importorskip("rliable")

from ood_suite.evaluator.store import ResultsStore  # noqa: E402

from leaderboard import grid, render as R, stats as S  # noqa: E402
from leaderboard.__main__ import run_table  # noqa: E402
from leaderboard.common import Context, cell_text  # noqa: E402

SEEDS = [0, 1]
REPS = 300


# -- aggregation with known answers ------------------------------------------------------
def test_iqm_of_a_known_matrix():
    m = np.arange(1.0, 9.0).reshape(4, 2)           # scores 1..8: middle half is 3, 4, 5, 6
    assert S.iqm(m) == pytest.approx(4.5)
    m2 = m.copy()
    m2[3, 1] = 1000.0                                # an outlier moves the mean, not the IQM
    assert S.iqm(m2) == pytest.approx(4.5)
    assert m2.mean() > 100


def test_interval_contains_the_true_mean_of_a_synthetic_population():
    rng = np.random.default_rng(123)
    x = rng.normal(5.0, 1.0, size=40)
    est = S.cell_estimate(list(x), reps=1000)
    assert est.n == 40
    assert est.mean == pytest.approx(float(np.mean(x)))
    assert est.lo < 5.0 < est.hi
    assert est.lo < est.mean < est.hi
    assert est.hi - est.lo < 1.2                     # ~ 2 * 1.96 / sqrt(40) = 0.62
    # a population whose mean is far from the sample's is outside the interval
    assert not (est.lo < 6.0 < est.hi)
    # IQM over a runs x tasks matrix of a symmetric population: true value 5
    mat = rng.normal(5.0, 1.0, size=(20, 3))
    iq = S.iqm_estimates({"a": mat}, reps=500)["a"]
    assert iq.lo < 5.0 < iq.hi


def test_single_and_empty_cells():
    assert S.cell_estimate([]) is None
    assert S.cell_estimate([None, None]) is None
    one = S.cell_estimate([7.0])
    assert (one.mean, one.lo, one.hi, one.n) == (7.0, None, None, 1)
    assert "no CI" in R.fmt_est(one)


def test_probability_of_improvement_and_profiles():
    a = np.full((4, 3), 0.9)
    b = np.full((4, 3), 0.1)
    poi = S.probability_of_improvement({"a": a, "b": b}, [("a", "b"), ("b", "a")], reps=200)
    assert poi["a,b"].mean == pytest.approx(1.0)
    assert poi["b,a"].mean == pytest.approx(0.0)
    from rliable import metrics
    rng = np.random.default_rng(0)
    x, y = rng.random((5, 4)), rng.random((3, 4))
    x[0, 0] = y[0, 0]                                # a tie counts half
    assert S.poi_fast(x, y) == pytest.approx(float(metrics.probability_of_improvement(x, y)))
    taus, prof, _ = S.performance_profiles({"a": a, "b": b}, taus=np.array([0.0, 0.5]),
                                           reps=200)
    assert list(prof["a"]) == [1.0, 1.0]
    assert list(prof["b"]) == [1.0, 0.0]


def test_normalisation_and_missing_metric():
    assert S.normalise("OOD/ReacherHard-UnseenView-v0", {"return_mean": 500.0}) == 0.5
    assert S.normalise("OOD/FetchPush-HeavyBlock-v0",
                       {"return_mean": -30.0, "success_rate": 0.25}) == 0.25
    assert S.normalise("OOD/FetchPush-HeavyBlock-v0", {"return_mean": -30.0}) is None
    assert S.normalise("OOD/ReacherHard-UnseenView-v0", {"return_mean": None}) is None
    # the gap table normalises cell values with the same rule
    assert S.normalised("OOD/ReacherHard-UnseenView-v0", 500.0) == 0.5
    assert S.normalised("OOD/FetchPush-HeavyBlock-v0", 0.25) == 0.25


def test_paper_values_name_their_sections_and_both_table9_versions():
    for t in ("table2", "table5", "table8", "table9", "table10", "table11"):
        entries = R.paper_values(t)
        assert entries, t
        assert all(e["section"] for e in entries)
    t9 = R.paper_values("table9")
    assert {e["version"] for e in t9} == {"text", "table"}
    assert sorted(e["value"] for e in t9 if e["version"] == "text") == [152.4, 306.5, 321.9]
    assert any("FetchPush" in e["note"] for e in R.paper_values("table5"))


# -- fixture results store ---------------------------------------------------------------
def _done(store, job, ret, success=None):
    store.mark_running(job.key, job.to_dict())
    store.mark_done(job.key, {"metrics": {"return_mean": ret, "success_rate": success,
                                          "episodes": 2}, "phases": []})


#: the fixture's DMC return per agent: OFFSET + 100 + 100 * seed (dreamsac 300 / 400, ...),
#: plus PROTO_OFFSET under a protocol that has one (Opt B: dreamsac 320 / 420)
OFFSET = {"dreamsac": 200.0, "oracle": 500.0}
PROTO_OFFSET = {"fewshot-b": 20.0}


def _fetch_success(agent, seed):
    return (0.9 + 0.1 * seed) if agent == "oracle" else (0.25 + 0.5 * seed)


@pytest.fixture(scope="module")
def fixture(tmp_path_factory):
    """Every table's grid at the smoke budget, written through ResultsStore's API.

    Values: return 100 for seed 0 and 200 for seed 1 (mean 150), plus OFFSET for dreamsac
    (300 / 400) and the oracle (600 / 700); Fetch success 0.25 / 0.75, the oracle's 0.9 /
    1.0 (above every other agent's on every env). Left out on purpose: Table 2's oracle on
    ReacherHard-UnseenGoal (no row) and Table 5's tau=0.5 (a failed row)."""
    d = tmp_path_factory.mktemp("lb")
    store = ResultsStore(str(d / "results.sqlite"))
    ctx = Context("smoke", SEEDS, store, grid.MeasurementStore(store), str(d / "results.sqlite"),
                  str(d / "runs"), str(d / "figs"), REPS, (), ["ReacherHard", "FetchReach"])
    from leaderboard import table2, table5, table8, table9, table10
    resolved = {}
    for mod in (table2, table5, table8, table9, table10):
        rs = grid.resolve_cells(mod.cells(ctx), "smoke", SEEDS)
        assert not [r.reason for r in rs if r.reason]
        resolved[mod.NAME] = rs
        for rc in rs:
            for job in rc.jobs:
                if store.get(job.key) is not None:
                    continue                          # shared between tables
                if (mod.NAME == "table2" and rc.cell.col == "Oracle"
                        and rc.cell.env == "OOD/ReacherHard-UnseenGoal-v0"):
                    continue
                if mod.NAME == "table5" and rc.cell.row == "tau=0.5":
                    store.mark_running(job.key, job.to_dict())
                    store.mark_failed(job.key, "Traceback ...\nRuntimeError: boom")
                    continue
                fetch = "Fetch" in job.request.env_id
                agent, seed = job.request.agent, job.request.seed
                _done(store, job, OFFSET.get(agent, 0.0) + PROTO_OFFSET.get(job.request.protocol, 0.0)
                      + 100.0 + 100.0 * seed,
                      _fetch_success(agent, seed) if fetch else None)
    # measurement rows (Tables 10 and 11), through the measurement store's API
    for m in table10.measurements(ctx, resolved["table10"]):
        assert m.unavailable() is None
        ctx.mstore.mark_running(m.key, m.config)
        s = m.seed
        curve = {"zero": [1.0, 1.1, 0.9], "random": [1.0, 1.5, 2.0]}
        ctx.mstore.mark_done(m.key, {"euler": {"mse": 0.2 + 0.01 * s, "sigma_h": 0.1},
                                     "leapfrog": {"mse": 0.19, "sigma_h": 0.01 + 0.01 * s},
                                     "energy_curves": {"euler": curve, "leapfrog": curve}})
    from leaderboard import table11
    (m11,) = table11.measurements(ctx, [])
    assert m11.config["agents"] == ["dreamerv3", "dreamsac"]
    ctx.mstore.mark_running(m11.key, m11.config)
    ctx.mstore.mark_done(m11.key, {"machine": "test", "updates": 3, "agents": {
        "dreamerv3": {"s_per_update": 1.0, "s_per_update_all": [1.0] * 3, "peak_mib": 100.0,
                      "memory_kind": "test"},
        "dreamsac": {"s_per_update": 1.5, "s_per_update_all": [1.5] * 3, "peak_mib": 120.0,
                     "memory_kind": "test"}}})
    yield ctx, resolved
    ctx.mstore.close()
    store.close()


class CountingBackend:
    """A backend that fails the test if the driver submits anything."""
    capacity = 1

    def __init__(self):
        self.submitted = []

    def submit(self, key, job):
        self.submitted.append(key)
        raise AssertionError(f"job {key} was submitted although it is done")

    def poll(self, timeout):
        return []

    def shutdown(self, abort=False):
        pass


@pytest.fixture(scope="module")
def rendered(fixture):
    ctx, _ = fixture
    return {name: run_table(name, ctx, run=False)
            for name in ("table2", "table5", "table8", "table9", "table10", "table11")}


def test_every_table_renders_from_the_fixture_store(rendered):
    outs = {}
    for name, (out, counts) in rendered.items():
        assert counts["ran"] == 0
        outs[name] = out
        assert "Budget `smoke`" in out.markdown and "seeds 0, 1" in out.markdown or \
            name == "table11"
        for f in out.figures:
            assert os.path.getsize(f) > 1000 and f.endswith(".png")
    t2 = outs["table2"].markdown
    row = next(l for l in t2.splitlines() if l.startswith("| OOD/ReacherHard-UnseenView-v0"))
    # ours: mean of the two seeds, with a CI, per agent
    assert [c.split(" [")[0] for c in row.split(" | ")[1::2]] == ["150.0", "170.0", "350.0",
                                                                  "370.0", "650.0"]
    assert "≈ 954 (§8.1" in row and "≈ 321 (§8.1" in row   # the paper's, in paper columns
    fetch = next(l for l in t2.splitlines() if l.startswith("| OOD/FetchReach-UnseenGoal-v0"))
    assert fetch.count("0.50 [") == 4 and "0.95 [" in fetch and "success rate" in fetch
    # rows come from the catalog
    from leaderboard.table2 import ood_envs
    assert len([l for l in t2.splitlines() if l.startswith("| OOD/")]) == len(
        ood_envs(["ReacherHard", "FetchReach"])) == 8
    assert "IQM" in t2 and "P(X > Y)" in t2
    t5 = outs["table5"].markdown
    assert "| tau=0.2 | 350.0 [" in t5 and "245.3 (Table 5" in t5
    t9 = outs["table9"].markdown
    assert "306.5 (§9.3 text)" in t9 and "967.43 (Table 9)" in t9
    assert "paper version 1" in t9 and "paper version 2" in t9
    t8 = outs["table8"].markdown
    assert "499.91" in t8 and "not the paper's setting" in t8
    t10 = outs["table10"].markdown
    assert "0.205 [" in t10 and "0.215 (Table 10" in t10
    assert "Figure 3b" in t10
    assert [os.path.basename(f) for f in outs["table10"].figures] == ["table10.png",
                                                                     "table10_fig3b.png"]
    assert all(os.path.getsize(f) > 5000 for f in outs["table10"].figures)
    t11 = outs["table11"].markdown
    assert "| DreamSAC | 1.50× |" in t11 and "1.20×" in t11 and "1.35× (Table 11" in t11
    # one measured ratio: no claim of a mean over seeds or an interval
    assert "one side-by-side measurement" in t11 and "mean over seeds and" not in t11
    # 2 seeds: the interval is said to be a range
    for name in ("table2", "table5", "table10"):
        assert "With n < 5 seeds the interval is at most the range" in outs[name].markdown
    assert "With n < 5" not in R.header("t", "smoke", [0, 1, 2, 3, 4])
    # the smoke budget caps episodes at 100 agent steps x action repeat 2
    assert ("DMC return (0–200, not 0–1000: episodes capped at 100 agent steps × action "
            "repeat 2, reward ≤ 1 per control step)") in t2
    assert "normalised DMC scores top out at 0.2, not 1" in t2
    assert "DMC scale 0–200, not 0–1000" in t5


def test_table2_aggregates_a_known_iqm_and_a_separated_probability(rendered):
    """The oracle's normalised scores (fixture): 0.6 / 0.7 on the 1 ReacherHard env used,
    0.9 / 1.0 on the 2 FetchReach ones (the inert envs — gravity and friction of both tasks
    — are left out). Sorted, the 6 scores are 0.6, 0.7, 0.9 x2, 1.0 x2; the IQM drops the
    lowest and the highest (25 % of 6, rounded down) and averages 0.7, 0.9 x2, 1.0:
    3.5 / 4 = 0.875 (the mean would be 5.1 / 6)."""
    out = rendered["table2"][0]
    s = out.summary
    assert len(s["tasks_used"]) == 3
    assert s["inert_envs"] == ["OOD/ReacherHard-UnseenGravity-v0",
                               "OOD/ReacherHard-UnseenFriction-v0",
                               "OOD/FetchReach-UnseenGravity-v0",
                               "OOD/FetchReach-UnseenFriction-v0"]
    assert not set(s["inert_envs"]) & set(s["tasks_used"])
    assert "Inert shifts, in the table but not in the aggregates (4;" in out.markdown
    assert s["iqm"]["Oracle"]["mean"] == pytest.approx(0.875)
    assert f"| Oracle | {s['iqm']['Oracle']['mean']:.3f} [" in out.markdown
    # every oracle run beats every run of the others on every env: P = 1, interval [1, 1]
    for other in ("DreamSAC zero-shot", "DreamSAC Opt B", "DreamerV3+RND zero-shot",
                  "DreamerV3+RND Opt B"):
        assert s["poi"][f"Oracle,{other}"]["mean"] == 1.0
        assert s["poi"][f"{other},Oracle"]["mean"] == 0.0
    assert "| Oracle > DreamSAC zero-shot | 1.000 [1.000, 1.000] (n=2) |" in out.markdown
    assert "| DreamSAC Opt B > Oracle | 0.000 [0.000, 0.000] (n=2) |" in out.markdown
    # DreamSAC vs DreamerV3+RND: 1 on the DMC env (300 / 400 vs 100 / 200), 1/2 on the
    # 2 Fetch envs (both 0.25 / 0.75: one win, one loss, two ties)
    assert s["poi"]["DreamSAC zero-shot,DreamerV3+RND zero-shot"]["mean"] == pytest.approx(2 / 3)


def test_tables_2_and_8_show_both_protocol_readings_each_labelled(rendered):
    """Issue 15: zero-shot (zeroshot-a) and Opt B (fewshot-b) for DreamSAC and the
    exploration baselines, side by side, the seed's ambiguity stated once per header, and
    the camera each table used."""
    from leaderboard.common import PROTOCOL_AMBIGUITY
    t2 = rendered["table2"][0].markdown
    head = next(l for l in t2.splitlines() if l.startswith("| env (from the catalog)"))
    for col in ("DreamerV3+RND zero-shot", "DreamerV3+RND Opt B", "DreamSAC zero-shot",
                "DreamSAC Opt B"):
        assert f"| {col} (ours) | {col} (paper) |" in head + " |"
    assert t2.count(PROTOCOL_AMBIGUITY) == 1 and t2.count("the seed is ambiguous") == 1
    assert "`dreamsac` (fewshot-b; defaults)" in t2 and "`dreamerv3-rnd` (fewshot-b; defaults)" in t2
    # the paper's ~321 for DreamSAC sits beside both readings (its protocol is not stated)
    row = next(l for l in t2.splitlines() if l.startswith("| OOD/ReacherHard-UnseenView-v0"))
    assert row.count("≈ 321 (§8.1") == 2
    assert t2.count("Camera: each task's own (the suite's default)") == 1
    t8 = rendered["table8"][0].markdown
    assert t8.count(PROTOCOL_AMBIGUITY) == 1
    for base in ("ICM", "Plan2Explore", "Symmetry (DreamSAC)",
                 "context: DreamerV3+ICM, plain backbone",
                 "context: DreamerV3+Plan2Explore, plain backbone"):
        for proto in ("zero-shot", "Opt B"):
            assert sum(l.startswith(f"| {base} · {proto}") for l in t8.splitlines()) == 1
    sym_b = next(l for l in t8.splitlines() if l.startswith("| Symmetry (DreamSAC) · Opt B"))
    assert "| 370.0 [" in sym_b and "499.91" in sym_b          # ours (fixture) and the paper's
    sym_a = next(l for l in t8.splitlines() if l.startswith("| Symmetry (DreamSAC) · zero-shot"))
    assert "| 350.0 [" in sym_a
    assert t8.count("Camera: each task's own (the suite's default)") == 1


def test_camera_note_names_the_camera_of_the_jobs():
    from types import SimpleNamespace as NS
    from leaderboard.common import camera_note
    job = lambda **cfg: NS(config=cfg)                          # noqa: E731
    assert "each task's own" in camera_note([NS(jobs=[job()])])
    paper = camera_note([NS(jobs=[job(env_kwargs={"camera": "paper", "image_size": 64})])])
    assert paper == ("Camera: `camera=\"paper\"` (the seed's Train camera: azimuth 0°, "
                     "elevation 15°).")
    assert "`camera=\"side\"`" in camera_note([NS(jobs=[job(target_env_kwargs={"camera": "side"})])])


def test_table9_grid_line_names_each_configuration_once(rendered):
    t9 = rendered["table9"][0].markdown
    line = next(l for l in t9.splitlines() if "Grid: " in l)
    for v in ("0.0", "0.01", "0.1"):
        assert line.count(f"lambda_s={v})") == 1
    assert line.count(" on ReacherHard-UnseenView, WalkerWalk-Train") == 3


def test_missing_results_show_as_missing_never_zero(fixture, rendered):
    ctx, _ = fixture
    out = rendered["table2"][0]
    row = next(l for l in out.markdown.splitlines()
               if l.startswith("| OOD/ReacherHard-UnseenGoal-v0"))
    oracle_ours = row.split(" | ")[9]
    assert oracle_ours.startswith("— missing") and "not run yet" in oracle_ours
    assert not re.search(r"(^|\s)0(\.0+)?(\s|$)", oracle_ours)
    # the env with a missing oracle is left out of the aggregates, and said to be
    assert "OOD/ReacherHard-UnseenGoal-v0" not in out.summary["tasks_used"]
    assert "Envs used (3 of 4" in out.markdown
    t5 = rendered["table5"][0]
    line = next(l for l in t5.markdown.splitlines() if l.startswith("| tau=0.5"))
    assert "— missing (2 of 2 seeds failed: RuntimeError: boom)" in line
    # a done row without the metric is missing too (Fetch without a success rate)
    store = ctx.store
    job = grid.resolve_cells([grid.Cell("r", "c", "random", "OOD/FetchPush-HeavyBlock-v0",
                                        "zeroshot-a")], "smoke", [0])[0]
    store.mark_running(job.jobs[0].key, job.jobs[0].to_dict())
    store.mark_done(job.jobs[0].key, {"metrics": {"return_mean": -40.0}, "phases": []})
    cr = grid.read_cell(store, job, S.raw_score)
    assert cr.values == [None]
    assert cell_text(cr, ctx) == "— missing (1 of 1 seed done without the metric)"


def test_a_partial_cell_names_only_its_missing_seeds(fixture):
    ctx, _ = fixture
    rc = grid.resolve_cells([grid.Cell("r", "c", "random", "OOD/ReacherHard-UnseenView-v0",
                                       "zeroshot-a")], "smoke", SEEDS)[0]
    _done(ctx.store, rc.jobs[0], 120.0)
    cr = grid.read_cell(ctx.store, rc, S.raw_score)
    assert cr.statuses == ["done", "missing"]
    assert cell_text(cr, ctx) == "120.0 (no CI, n=1 of 2) — partial: 1 of 2 seeds not run yet"
    ctx.store.mark_running(rc.jobs[1].key, rc.jobs[1].to_dict())
    ctx.store.mark_failed(rc.jobs[1].key, "Traceback ...\nValueError: nan")
    cr = grid.read_cell(ctx.store, rc, S.raw_score)
    assert cell_text(cr, ctx).endswith("— partial: 1 of 2 seeds failed: ValueError: nan")


def test_set_overrides_appear_in_the_headers_and_the_banner(fixture, tmp_path):
    import dataclasses
    from leaderboard.__main__ import banner
    from leaderboard.common import dmc_caps
    ctx, resolved = fixture
    ctx2 = dataclasses.replace(ctx, overrides=(("pretrain_steps", 0),), out_dir=str(tmp_path))
    for name in ("table2", "table9", "table10"):
        md = run_table(name, ctx2, run=False)[0].markdown
        assert "**Budget `smoke` with `--set pretrain_steps=0` for every job, seeds 0, 1" in md
    t9 = run_table("table9", ctx2, run=False)[0].markdown
    assert "`dreamsac` (zeroshot-a; pretrain_steps=0, lambda_s=0.0) on" in t9
    t11 = run_table("table11", ctx2, run=False)[0].markdown
    assert "(`--set pretrain_steps=0`) do not reach this measurement" in t11
    b = banner("smoke", None, SEEDS, overrides=ctx2.overrides)
    assert "**Overrides:** `--set pretrain_steps=0` for every job" in b
    assert "**Not run in this invocation:** table9" in banner("smoke", None, SEEDS, ["table9"])
    # the episode cap comes from the config: without one, DMC's own 0-1000
    assert dmc_caps(resolved["table9"]) == [(200, 100, 2)]
    ctx3 = dataclasses.replace(ctx2, overrides=(("episode_steps", None),))
    t9 = run_table("table9", ctx3, run=False)[0].markdown
    assert "DMC scale 0–1000)" in t9 and "`--set episode_steps=null`" in t9


def test_banner_carries_the_commit_and_the_code_versions(rendered, monkeypatch):
    from ood_suite.evaluator import protocols as P
    from leaderboard.__main__ import banner, git_stamp
    stamp = git_stamp()
    assert re.fullmatch(r"[0-9a-f]{4,40}( \+ uncommitted changes)?", stamp)
    assert git_stamp() == stamp                       # no timestamp in it
    versions = rendered["table10"][1]["code_versions"]
    assert versions == {"dreamsac": P.code_version(grid.agent_class("dreamsac")),
                        "measurement jobs": f"leaderboard {grid.LEADERBOARD_VERSION}"}
    b = banner("smoke", None, SEEDS, commit=stamp, versions=versions)
    assert f"Code: git `{stamp}`" in b and f"`dreamsac` ({versions['dreamsac']})" in b
    assert "with n < 5 seeds the interval is at most the range" in b
    monkeypatch.setenv("PATH", "")
    assert git_stamp() == "unknown"


def test_table10_measurements_survive_a_moved_checkout(fixture):
    import dataclasses
    from leaderboard import table10
    ctx, resolved = fixture
    here = table10.measurements(ctx, resolved["table10"])
    moved = table10.measurements(dataclasses.replace(ctx, runs_dir="/elsewhere/runs"),
                                 resolved["table10"])
    assert [m.key for m in moved] == [m.key for m in here]
    assert moved[0].run_config["job_dir"].startswith("/elsewhere/runs/jobs/")
    assert "job_dir" not in moved[0].config


def test_unavailable_agent_renders_missing_with_its_reason(fixture):
    ctx, _ = fixture
    rs = grid.resolve_cells([grid.Cell("r", "c", "no-such-agent", "OOD/ReacherHard-UnseenView-v0"),
                             grid.Cell("r2", "c", "random", "OOD/ReacherHard-UnseenView-v0",
                                       "zeroshot-a", (("tau", 0.1),))], "smoke", SEEDS)
    assert rs[0].jobs == [] and "not available" in rs[0].reason
    assert "cannot configure random" in rs[1].reason and "tau" in rs[1].reason
    cr = grid.CellResult(rs[0], [], [])
    assert cell_text(cr, ctx).startswith("— missing (agent 'no-such-agent' is not available")


def test_a_second_run_of_a_done_table_runs_no_job(fixture):
    ctx, resolved = fixture
    before = {tuple(r[c] for c in ("agent", "env", "seed", "config_hash")): r["completions"]
              for r in ctx.store.rows()}
    backend = CountingBackend()
    out, counts = run_table("table9", ctx, run=True, backend_factory=lambda: backend)
    assert counts["ran"] == 0 and counts["skipped"] == counts["jobs"] == 12
    assert backend.submitted == []
    calls = []
    mc = grid.run_measurements(
        __import__("leaderboard.table11", fromlist=["x"]).measurements(ctx, []), ctx.mstore,
        executor=lambda f, c: calls.append(f) or {})
    assert mc["ran"] == 0 and mc["skipped"] == 1 and calls == []
    after = {tuple(r[c] for c in ("agent", "env", "seed", "config_hash")): r["completions"]
             for r in ctx.store.rows()}
    assert after == before


def test_missing_jobs_run_once_then_are_skipped(tmp_path):
    """A real (tiny) grid through the evaluator's in-process backend: the first run runs
    its job, the second none; a measurement likewise."""
    store = ResultsStore(str(tmp_path / "r.sqlite"))
    extra = (("pretrain_steps", 0), ("adapt_steps", 0), ("eval_episodes", 1),
             ("episode_steps", 5))
    cells = [grid.Cell("r", "c", "random", "OOD/ReacherHard-UnseenView-v0", "zeroshot-a")]
    rs = grid.resolve_cells(cells, "smoke", [0], extra)
    runs = str(tmp_path / "runs")
    first = grid.run_missing(rs, store, grid.make_backend("local", 0, None, runs),
                             runs_dir=runs)
    assert first["ran"] == 1 and first["failed"] == 0
    row = store.get(rs[0].jobs[0].key)
    assert row["status"] == "done" and row["episodes"] == 1
    second = grid.run_missing(rs, store, CountingBackend(), runs_dir=runs)
    assert second == {"jobs": 1, "ran": 0, "skipped": 1, "failed": 0}
    assert store.get(rs[0].jobs[0].key)["completions"] == 1
    ms = grid.MeasurementStore(store)
    m = grid.Measurement("t", "m", "x:y", "smoke", 0, {"a": 1}, runtime={"path": "/here"})
    calls = []
    ex = lambda f, c: calls.append(c) or {"v": 3.0}  # noqa: E731
    assert grid.run_measurements([m], ms, executor=ex)["ran"] == 1
    # a runtime value (a path) is passed on but not hashed: moved, the job is still done
    moved = grid.Measurement("t", "m", "x:y", "smoke", 0, {"a": 1}, runtime={"path": "/there"})
    assert moved.key == m.key
    assert grid.run_measurements([moved], ms, executor=ex)["ran"] == 0
    assert calls == [{"a": 1, "path": "/here"}] and ms.get(m.key)["result"] == {"v": 3.0}
    ms.close()
    store.close()


def test_config_overrides_are_distinct_jobs():
    rs = grid.resolve_cells([grid.Cell(f"tau={t}", "c", "dreamsac",
                                       "OOD/ReacherHard-UnseenView-v0", "zeroshot-a",
                                       (("tau", t),)) for t in (0.05, 0.07, 0.2)], "smoke", [0])
    hashes = [r.jobs[0].config_hash for r in rs]
    assert len(set(hashes)) == 3
    default = grid.resolve_cells([grid.Cell("d", "c", "dreamsac", "OOD/ReacherHard-UnseenView-v0",
                                            "zeroshot-a")], "smoke", [0])[0]
    assert default.jobs[0].key == rs[1].jobs[0].key     # tau=0.07 is DreamSAC's default


def test_intervals_are_reproducible_whatever_the_global_rng():
    """Rendering a table twice from the same store must print the same intervals."""
    rng = np.random.default_rng(0)
    m = {"a": rng.random((5, 4)), "b": rng.random((5, 4))}     # 5 seeds: intervals are not
    calls = {                                                   # just the [min, max] of 2
        "poi": lambda: S.probability_of_improvement(m, [("a", "b")], reps=300),
        "iqm": lambda: S.iqm_estimates(m, reps=300),
        "cell": lambda: S.cell_estimate([1.0, 2.0, 4.0, 8.0, 3.0], reps=300),
        "profiles": lambda: S.performance_profiles(m, reps=300)[2]["a"].tolist(),
    }
    for name, call in calls.items():      # each on its own: none may rely on another's seeding
        outs = []
        for disturb in (1, 7):
            np.random.seed(disturb)
            outs.append(call())
            # and the caller's generator is left as it was
            after = np.random.random()
            np.random.seed(disturb)
            assert after == np.random.random(), name
        assert outs[0] == outs[1], name


def test_integrator_report_on_a_separable_model():
    """Table 10's numbers on the cpu preset's separable H_phi (whose leapfrog steps return
    a cache beside the tensors): σ_H is the std over time of H_phi along a rollout, the
    MSE the decoded open-loop prediction's error, and the two integrators start from the
    same state and then part."""
    import gymnasium as gym
    import torch
    from agents.dreamer.world_model import model_image
    from agents.dreamsac.agent import DreamSAC
    from leaderboard.table10 import integrator_report
    obs = gym.spaces.Box(0, 255, (64, 64, 3), np.uint8)
    act = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    agent = DreamSAC(obs, act, {"preset": "tiny", "ham_separable": True, "device": "cpu"},
                     seed=0)
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (1, 6, 64, 64, 3), dtype=np.uint8)
    actions = rng.uniform(-1, 1, (1, 5, 1)).astype(np.float32)
    reps = {i: integrator_report(agent, frames, actions, integrator=i, horizon=5)
            for i in ("euler", "leapfrog")}
    for r in reps.values():
        assert len(r["energy"]) == 6
        # one rollout: σ_H is the std of its energy over time (torch's, Bessel-corrected)
        assert r["sigma_h"] == pytest.approx(np.std(r["energy"], ddof=1), rel=1e-5)
    # the same start state (the posterior mean) for both integrators, then different flows
    assert reps["euler"]["energy"][0] == reps["leapfrog"]["energy"][0]
    assert reps["euler"]["energy"][1] != reps["leapfrog"]["energy"][1]
    # one step: the MSE of the decoded prediction of frame 1 from frame 0's posterior mean
    wm = agent.wm
    with torch.no_grad():
        img = model_image(torch.as_tensor(frames))
        state = wm.dynamics.obs_step(wm.dynamics.initial(1), torch.zeros(1, 1),
                                     wm.embed(img[:, 0]), torch.ones(1, dtype=torch.bool),
                                     sample=False)
        state = wm.dynamics.img_step(state, torch.as_tensor(actions[:, 0]), "leapfrog")
        want = ((wm.decoder(wm.dynamics.feat(state)) - img[:, 1]) ** 2).mean().item()
    one = integrator_report(agent, frames, actions, integrator="leapfrog", horizon=1)
    assert one["mse"] == pytest.approx(want, rel=1e-5)


# -- review fixes: unlike measurements, a dead child, bad seeds and tasks ----------------
def test_table11_shows_missing_rather_than_dividing_unlike_measurements(tmp_path):
    from leaderboard import table11
    store = ResultsStore(str(tmp_path / "r.sqlite"))
    ctx = Context("smoke", [0], store, grid.MeasurementStore(store), str(tmp_path / "r.sqlite"),
                  str(tmp_path / "runs"), str(tmp_path / "figs"), REPS, (), None)
    (m,) = table11.measurements(ctx, [])
    assert m.config["device"] == "auto"       # the GPU of the measuring machine, if any

    def table(ref, other):
        ctx.mstore.mark_running(m.key, m.config)
        ctx.mstore.mark_done(m.key, {"machine": "test", "updates": 3, "agents": {
            "dreamerv3": {"s_per_update": 1.0, "s_per_update_all": [1.0], "batch": [4, 16], **ref},
            "dreamsac": {"s_per_update": 1.5, "s_per_update_all": [1.5], "batch": [4, 16],
                         **other}}})
        return table11.render(ctx, [], [m]).markdown

    row = lambda md: next(l for l in md.splitlines() if l.startswith("| DreamSAC"))  # noqa: E731
    ok = table({"peak_mib": 100.0, "memory_kind": "rss"}, {"peak_mib": 120.0, "memory_kind": "rss"})
    assert "| 1.50× |" in row(ok) and "| 1.20× |" in row(ok)
    zero = table({"peak_mib": 0.0, "memory_kind": "rss"}, {"peak_mib": 120.0, "memory_kind": "rss"})
    assert "nan" not in zero and "— missing (dreamerv3's peak memory" in row(zero)
    unlike = table({"peak_mib": 100.0, "memory_kind": "rss"},
                   {"peak_mib": 120.0, "memory_kind": "cuda"})
    assert "×" not in row(unlike).split("|")[2] and "measured unlike dreamerv3" in row(unlike)
    ctx.mstore.close()
    store.close()


def _die(config):
    os._exit(3)      # what the OOM killer leaves: no result, no traceback


def test_a_measurement_child_that_dies_fails_instead_of_hanging():
    with pytest.raises(RuntimeError, match="exit code 3"):
        grid.run_in_fresh_process(f"{__name__}:_die", {})


@pytest.mark.parametrize("argv, message", [
    (["--seeds", "0", "0"], "distinct"),
    (["--tasks", "ReacherHrad"], "unknown ReacherHrad"),
])
def test_repeated_seeds_and_unknown_tasks_exit_2(tmp_path, capsys, argv, message):
    from leaderboard.__main__ import main
    rc = main(["table2", "--budget", "smoke", "--no-run", "--results",
               str(tmp_path / "r.sqlite"), "--out-dir", str(tmp_path / "out"), *argv])
    assert rc == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("argv", [["--bogus"], ["--seeds", "x"], []])
def test_a_bad_flag_exits_2_with_one_line_as_in_ood_eval(tmp_path, capsys, argv):
    from leaderboard.__main__ import main
    base = ["table2", "--budget", "smoke"] if argv else []   # []: required arguments missing
    rc = main([*base, "--no-run", "--results", str(tmp_path / "r.sqlite"), *argv])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("leaderboard: ") and err.count("\n") == 1, err
    assert "(see python -m leaderboard --help)" in err


def test_an_unknown_budget_exits_2_with_the_evaluators_message(tmp_path, capsys):
    from ood_suite.evaluator import budgets
    from leaderboard.__main__ import main
    with pytest.raises(budgets.BudgetError) as e:
        budgets.check_name("huge")
    rc = main(["table2", "--budget", "huge", "--no-run", "--results",
               str(tmp_path / "r.sqlite"), "--out-dir", str(tmp_path / "out")])
    assert rc == 2 and capsys.readouterr().err == f"leaderboard: {e.value}\n"
    assert not (tmp_path / "r.sqlite").exists()


def test_the_results_file_and_the_workers_default_as_ood_evals():
    from ood_suite.evaluator import backends, cli
    from leaderboard.__main__ import _parser
    ours = _parser().parse_args(["table2", "--budget", "smoke"])
    theirs = cli._parser().parse_args(["run", "--agent", "random"])
    assert ours.results == theirs.results == os.path.join("runs", "results.sqlite")
    assert ours.workers is None and theirs.workers is None    # both: make_backend's default
    b = grid.make_backend("local")
    assert isinstance(b, backends.LocalBackend) and b.capacity == 1
    assert backends.DEFAULT_WORKERS == {"local": 1, "ray": 0}
    b.shutdown()


def test_table11_alternates_agents_and_pools_their_rounds(monkeypatch):
    from leaderboard import table11
    calls = []

    def fake(func, config):
        calls.append(config["agent"])
        k = calls.count(config["agent"])          # this agent's round: 1, 2
        return {"s_per_update_all": [0.1 * k, 0.3 * k], "s_per_update": 0.2 * k,
                "peak_mib": 10.0 * k, "memory_kind": "rss", "batch": [4, 16]}
    monkeypatch.setattr(table11, "run_in_fresh_process", fake)
    out = table11.measure({"agents": ["dreamerv3", "dreamsac"], "rounds": 2, "updates": 2})
    assert calls == ["dreamerv3", "dreamsac", "dreamerv3", "dreamsac"]
    d = out["agents"]["dreamsac"]
    assert d["s_per_update_all"] == pytest.approx([0.1, 0.3, 0.2, 0.6])
    assert d["s_per_update"] == pytest.approx(0.25) and d["peak_mib"] == 20.0


@pytest.mark.parametrize("name", __import__("leaderboard.__main__", fromlist=["x"]).TABLES)
def test_every_table_module_has_the_one_table_interface(name):
    import inspect
    mod = __import__(f"leaderboard.{name}", fromlist=["x"])
    arity = {"cells": 1, "measurements": 2, "render": 3}
    for fn, n in arity.items():
        params = inspect.signature(getattr(mod, fn)).parameters.values()
        assert len([p for p in params if p.default is p.empty and p.kind != p.KEYWORD_ONLY]) == n, fn
