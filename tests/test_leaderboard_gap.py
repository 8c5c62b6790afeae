"""The OOD-gap table (trained agents on Train and its shifts) and LEADERBOARD.md's
per-budget sections, rendered from a fixture store with known values."""
from __future__ import annotations

import os
import types

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
pytest.importorskip("rliable")

from ood_suite import catalog  # noqa: E402
from ood_suite.evaluator.store import ResultsStore  # noqa: E402

from leaderboard import gap, grid  # noqa: E402
from leaderboard.__main__ import read_sections, run_table, write_leaderboard  # noqa: E402
from leaderboard.common import Context  # noqa: E402

SEEDS = [0, 1]


def train_score(agent: str, seed: int) -> float:
    return {"oracle": 800.0, "random": 30.0}.get(agent, 400.0 + 100.0 * seed)


#: fraction of its Train score each agent keeps on every shifted env
KEEPS = {"dreamerv3-rnd": 0.5, "oracle": 0.75, "random": 1.0}


def fixture_context(d, dreamsac_seeds=()):
    """A store with every gap job but DreamSAC's (except ``dreamsac_seeds`` of its
    zero-shot column) and DreamerV3+RND's Opt B."""
    store = ResultsStore(str(d / "r.sqlite"))
    c = Context("cpu", SEEDS, store, grid.MeasurementStore(store), str(d / "r.sqlite"),
                str(d / "runs"), str(d / "figs"), 200, (), ["WalkerWalk"])
    for rc in grid.resolve_cells(gap.cells(c), "cpu", SEEDS):
        assert rc.reason is None, rc.reason
        for job in rc.jobs:
            agent = job.request.agent
            wanted = agent != "dreamsac" or (rc.protocol == "zeroshot-a"
                                             and job.request.seed in dreamsac_seeds)
            if not wanted or (agent == "dreamerv3-rnd" and rc.protocol == "fewshot-b") \
                    or store.get(job.key) is not None:
                continue                                   # left missing on purpose
            ret = train_score(agent, job.request.seed)
            if catalog.train_id(job.request.env_id) != job.request.env_id:  # a shift
                ret *= KEEPS.get(agent, 0.5)
            store.mark_running(job.key, job.to_dict())
            store.mark_done(job.key, {"metrics": {"return_mean": ret, "episodes": 10},
                                      "phases": []})
    return c


@pytest.fixture(scope="module")
def ctx(tmp_path_factory):
    c = fixture_context(tmp_path_factory.mktemp("gap"))
    yield c
    c.store.close()


def test_random_and_the_oracle_run_one_seed_the_learners_all(ctx):
    rs = grid.resolve_cells(gap.cells(ctx), "cpu", SEEDS)
    seeds = {(r.cell.col, r.cell.env): [j.request.seed for j in r.jobs] for r in rs}
    env = "OOD/WalkerWalk-UnseenView-v0"
    assert seeds[("Random", env)] == [0] and seeds[("Oracle", env)] == [0]
    assert seeds[("DreamSAC Opt B", env)] == [0, 1]
    protos = {r.cell.col: r.protocol for r in rs}
    assert protos["DreamSAC zero-shot"] == "zeroshot-a" and protos["DreamSAC Opt B"] == \
        "fewshot-b" and protos["Random"] == "evaluate"
    assert [e.split("-")[1] for e in gap.envs(["WalkerWalk"])] == list(gap.VARIANTS)


def test_scores_retention_and_aggregates_from_known_values(ctx):
    out, counts = run_table("gap", ctx, run=False)
    md = out.markdown
    assert counts["ran"] == 0 and counts["unavailable_cells"] == 0
    score, retention = md.split("#### Retention")[0], md.split("#### Retention")[1]
    row = next(x for x in score.splitlines() if x.startswith("| WalkerWalk-Train "))
    assert "450.0 [400.0, 500.0] (n=2)" in row            # RND on Train, seeds 400 / 500
    assert "800.0 (no CI, n=1)" in row                    # the oracle's one seed
    view = next(x for x in retention.splitlines()
                if x.startswith("| WalkerWalk-UnseenView / WalkerWalk-Train"))
    assert "0.50 [0.50, 0.50] (n=2)" in view and "0.75 (no CI, n=1)" in view
    # UnseenDist against its own training env, DistTrain (a row of its own, no retention)
    dist = next(x for x in retention.splitlines() if x.startswith("| WalkerWalk-UnseenDist"))
    assert "/ WalkerWalk-DistTrain " in dist and "0.50 [0.50, 0.50] (n=2)" in dist
    assert not any(x.startswith("| WalkerWalk-DistTrain") for x in retention.splitlines())
    assert any(x.startswith("| WalkerWalk-DistTrain |") for x in score.splitlines())
    assert "— missing (2 of 2 seeds not run yet)" in row  # DreamSAC: never a 0
    assert " 0.0 " not in md
    agg = md.split("#### Across the shifted envs")[1]
    assert "**DreamSAC zero-shot**: not in the aggregates" in agg
    iqm = next(x for x in agg.splitlines() if x.startswith("| DreamerV3+RND zero-shot"))
    # 4 envs x seeds 0, 1 at half of 400 / 500: IQM of 200 / 250 (x4 each) is 0.225
    assert "| 0.225 [" in iqm and "| 0.50 [0.50, 0.50]" in iqm and "2 × 4" in iqm
    assert all(os.path.exists(f) for f in out.figures) and len(out.figures) == 2


def test_a_column_missing_a_seed_does_not_take_the_others_out_of_the_aggregates(tmp_path):
    c = fixture_context(tmp_path, dreamsac_seeds=(0,))
    try:
        out, _ = run_table("gap", c, run=False)
    finally:
        c.store.close()
    agg = out.markdown.split("#### Across the shifted envs")[1]
    assert "**DreamSAC zero-shot**: in the aggregates with 1 of 2 seeds" in agg
    rows = {x.split(" |")[0].strip("| "): x for x in agg.splitlines() if x.startswith("| ")}
    assert "2 × 4" in rows["DreamerV3+RND zero-shot"] and "| 0.225 [" in rows[
        "DreamerV3+RND zero-shot"]                      # as without DreamSAC's one seed
    assert "1 × 4" in rows["DreamSAC zero-shot"] and "| 0.200 (no CI" in rows[
        "DreamSAC zero-shot"]                           # seed 0: 400 x 0.5 on every env


def test_leaderboard_sections_keep_the_other_budgets(ctx, tmp_path):
    path = str(tmp_path / "LEADERBOARD.md")
    out, _ = run_table("gap", ctx, run=False)

    def write(budget, text):
        a = types.SimpleNamespace(budget=budget, tasks=None, render_only=[])
        out.markdown = text
        write_leaderboard(path, [out], a, SEEDS, ["a line"], 1.0, ["gap", "--budget", budget])
    write("smoke", "SMOKE TABLES")
    write("cpu", "CPU TABLES v1")
    write("cpu", "CPU TABLES v2")
    text = open(path).read()
    assert text.count("# Leaderboard") == 1
    sections = read_sections(path)
    assert list(sections) == ["cpu", "smoke"]                 # trained results first
    assert "CPU TABLES v2" in sections["cpu"] and "v1" not in text
    assert "SMOKE TABLES" in sections["smoke"]
    assert "](#budget-cpu--trained-agents)" in text
    assert "python -m leaderboard gap --budget cpu" in sections["cpu"]


def test_a_leaderboard_file_from_before_sections_is_kept(ctx, tmp_path):
    path = tmp_path / "LEADERBOARD.md"
    path.write_text("# Leaderboard\n\n<!-- generated -->\n\n> **Budget `smoke`: these "
                    "numbers are NOT comparable.**\n\n### Table 2\n\nOLD SMOKE CELLS\n")
    out, _ = run_table("gap", ctx, run=False)
    a = types.SimpleNamespace(budget="cpu", tasks=None, render_only=[])
    write_leaderboard(str(path), [out], a, SEEDS, [], 1.0, ["gap", "--budget", "cpu"])
    sections = read_sections(str(path))
    assert list(sections) == ["cpu", "smoke"] and "OLD SMOKE CELLS" in sections["smoke"]


def test_inert_shifts_are_shown_but_not_aggregated(ctx):
    import dataclasses
    reacher = dataclasses.replace(ctx, tasks=["ReacherHard"])
    out, _ = run_table("gap", reacher, run=False)
    assert out.summary["inert_envs"] == ["OOD/ReacherHard-UnseenGravity-v0",
                                         "OOD/ReacherHard-UnseenFriction-v0"]
    assert "| ReacherHard-UnseenGravity (inert) |" in out.markdown
    assert "Inert shifts, in the tables but not in the aggregates" in out.markdown


def test_unseen_dist_keeps_its_score_against_dist_train_not_train():
    cell = types.SimpleNamespace
    env = {v: f"OOD/WalkerWalk-{v}-v0" for v in ("Train", "DistTrain", "UnseenDist")}
    results = {(env["Train"], "c"): cell(values=[400.0, None]),
               (env["DistTrain"], "c"): cell(values=[100.0, 0.0]),
               (env["UnseenDist"], "c"): cell(values=[50.0, 20.0])}
    # the same model's in-distribution score is the reference; a zero one gives none
    assert gap._retention(results, env["UnseenDist"], "c") == [0.5, None]
