"""`python -m leaderboard … --plan`: the missing jobs as ood-eval commands that share their
first stages, one seed each, timed from the stored jobs' own phases; nothing run or written."""
from __future__ import annotations

import os
import shlex

os.environ.setdefault("MUJOCO_GL", "egl")

from ood_suite.evaluator import protocols as P  # noqa: E402
from ood_suite.evaluator.store import ResultsStore  # noqa: E402

from leaderboard import grid, plan  # noqa: E402

TRAIN, VIEW, DIST_TRAIN, DIST = ("OOD/WalkerWalk-Train-v0", "OOD/WalkerWalk-UnseenView-v0",
                                 "OOD/WalkerWalk-DistTrain-v0", "OOD/WalkerWalk-UnseenDist-v0")


def jobs(envs, seeds, protocol="zeroshot-a", overrides=()):
    cells = [grid.Cell(e, "c", "random", e, protocol, tuple(overrides)) for e in envs]
    return grid.all_jobs(grid.resolve_cells(cells, "smoke", seeds))


def done_row(agent, budget, phases):
    return {"agent": agent, "budget": budget, "status": "done",
            "phases": [{"phase": p, "wall_s": w, "cached": c} for p, w, c in phases]}


def test_jobs_sharing_their_first_stages_share_a_command_one_seed_each():
    cmds = plan.plan_commands(jobs([TRAIN, VIEW, DIST_TRAIN, DIST], [0, 1]), {})
    assert [c["jobs"] for c in cmds] == [2, 2, 2, 2]
    argv = shlex.split(cmds[0]["command"])
    assert argv[:6] == ["ood-eval", "run", "--agent", "random", "--protocol", "zeroshot-a"]
    assert argv[argv.index("--env") + 1:argv.index("--budget")] == [TRAIN, VIEW]
    assert argv[argv.index("--seeds") + 1:] == ["0", "--export"]
    from ood_suite.evaluator.cli import _parser           # what ood-eval itself reads
    a = _parser().parse_args(argv[1:])
    assert a.export and a.env == [TRAIN, VIEW] and a.seeds == [0]
    # the Dist axis pretrains on DistTrain: a command of its own per seed
    assert [shlex.split(c["command"])[7:9] for c in cmds[2:]] == [[DIST_TRAIN, DIST]] * 2
    assert all(c["seconds"] is None for c in cmds)          # nothing stored: no estimate


def test_a_command_costs_its_shared_stages_once():
    rows = [done_row("random", "smoke", [("pretrain", 100.0, False), ("adapt_a", 40.0, False),
                                         ("evaluate", 10.0, False)]),
            done_row("random", "smoke", [("pretrain", 300.0, True),     # cached: not a time
                                         ("adapt_a", 60.0, False), ("evaluate", 12.0, False)]),
            done_row("random", "cpu", [("pretrain", 9e9, False)]),       # another budget
            {"agent": "random", "budget": "smoke", "status": "failed",
             "phases": [{"phase": "pretrain", "wall_s": 9e9}]}]
    times = plan.phase_times(rows)
    assert times == {("random", "smoke", "pretrain"): 100.0, ("random", "smoke", "adapt_a"): 50.0,
                     ("random", "smoke", "evaluate"): 11.0, ("random", "cpu", "pretrain"): 9e9}
    (cmd,) = plan.plan_commands(jobs([TRAIN, VIEW], [0]), times)
    # one pretraining, one Opt A, an evaluation per target
    assert cmd["seconds"] == 100.0 + 50.0 + 2 * 11.0
    text = plan.format_plan([cmd], 5, 2, "smoke")
    assert text.splitlines()[0] == ("# budget smoke: 2 of 5 jobs missing, in 1 command(s); "
                                    "~3 min one after the other at the stored phase times")
    assert text.splitlines()[2].endswith("# 2 job(s), ~3 min")


def test_overrides_round_trip_through_the_command_line():
    overrides = (("target_env_kwargs", {"gravity_scale": 1.25}), ("eval_episodes", 3))
    (cmd,) = plan.plan_commands(jobs([VIEW], [2], overrides=overrides), {})
    argv = shlex.split(cmd["command"])
    assert P.parse_overrides(argv[argv.index("--set") + 1:]) == overrides
    # strings too, also those that would read as another JSON literal
    odd = (("a", "two words"), ("b", "0.5"), ("c", "true"), ("d", [1, "x"]), ("e", None))
    argv = shlex.split(shlex.join([plan._set_arg(k, v) for k, v in odd]))
    assert P.parse_overrides(argv) == odd


def test_the_cli_prints_the_plan_and_writes_nothing(tmp_path, capsys, monkeypatch):
    from leaderboard.__main__ import main
    monkeypatch.chdir(tmp_path)
    res = tmp_path / "r.sqlite"
    rc = main(["gap", "--budget", "smoke", "--tasks", "WalkerWalk", "--seeds", "0",
               "--plan", "--no-archive", "--results", str(res)])
    out = capsys.readouterr().out
    assert rc == 0
    head, export, *lines = out.strip().splitlines()
    # WalkerWalk's 6 envs x 6 columns, one seed: 36 jobs, none done
    assert head.startswith("# budget smoke: 36 of 36 jobs missing, in ")
    assert export.startswith("# --export: each job goes into the archive")
    assert all(x.startswith("ood-eval run --agent ") and "no estimate" in x for x in lines)
    # the store and its lock only: no LEADERBOARD.md, no docs/
    assert sorted(os.listdir(tmp_path)) == ["r.sqlite", "r.sqlite.lock"]
    store = ResultsStore(str(res))
    assert store.rows() == []
    store.close()
