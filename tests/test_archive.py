"""The committed results archive: export, merge across stores, conflicts, import, CLI."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from ood_suite.evaluator import archive as A
from ood_suite.evaluator.protocols import JobRequest, resolve
from ood_suite.evaluator.store import ResultsStore
from test_evaluator_helpers import ENV_A, ENV_B, cli_env, tiny, tiny_cli


def store_with(path, results, command="ood-eval run --agent random"):
    """A store holding done jobs: results = {(env, seed): return_mean}."""
    db = ResultsStore(str(path), command=command)
    for (env, seed), ret in results.items():
        job = resolve(JobRequest("random", env, "zeroshot-a", "smoke", seed, tiny()))
        db.mark_running(job.key, job.to_dict(), job_dir="/somewhere/local/jobs/x")
        db.mark_done(job.key, {"metrics": {"return_mean": ret, "episodes": 2,
                                           "returns": [ret, ret]},
                               "phases": [{"phase": "pretrain", "env_steps": 120}]})
    return db


def test_export_keeps_done_jobs_without_machine_fields_and_with_their_command(tmp_path):
    db = store_with(tmp_path / "a.sqlite", {(ENV_A, 0): 1.5, (ENV_B, 0): 2.5})
    job = resolve(JobRequest("random", ENV_A, "zeroshot-a", "smoke", 7, tiny()))
    db.mark_running(job.key, job.to_dict())          # running: not archived
    rep = A.export(db.rows(), str(tmp_path / "results"))
    assert (rep.added, rep.unchanged, rep.conflicts) == (2, 0, [])
    [path] = rep.files
    assert path.endswith("results/smoke/random.jsonl")
    rows = [json.loads(x) for x in open(path)]
    assert [r["seed"] for r in rows] == [0, 0] and {r["status"] for r in rows} == {"done"}
    assert all("job_dir" not in r and "host" not in r for r in rows)
    assert {r["command"] for r in rows} == {"ood-eval run --agent random"}
    assert all("command" not in r["config"] for r in rows)
    assert A.export(db.rows(), str(tmp_path / "results")).added == 0   # idempotent


def test_two_machines_combine_without_loss_or_duplicates(tmp_path):
    arch = str(tmp_path / "results")
    a = store_with(tmp_path / "a.sqlite", {(ENV_A, 0): 1.0, (ENV_A, 1): 2.0})
    b = store_with(tmp_path / "b.sqlite", {(ENV_A, 1): 2.0, (ENV_B, 0): 3.0})
    A.export(a.rows(), arch)
    rep = A.export(b.rows(), arch)
    assert (rep.added, rep.unchanged, rep.conflicts) == (1, 1, [])
    rows, conflicts = A.read(arch)
    assert conflicts == [] and len(rows) == 3
    assert len({A.key_of(r) for r in rows}) == 3
    # a third machine imports everything and then holds exactly the union
    c = ResultsStore(str(tmp_path / "c.sqlite"))
    assert A.import_into(c, arch) == (3, [])
    assert sorted(r["return_mean"] for r in c.rows()) == [1.0, 2.0, 3.0]
    assert A.import_into(c, arch) == (0, [])


def test_a_conflicting_duplicate_is_reported_and_not_kept(tmp_path):
    arch = str(tmp_path / "results")
    A.export(store_with(tmp_path / "a.sqlite", {(ENV_A, 0): 1.0}).rows(), arch)
    before = open(tmp_path / "results" / "smoke" / "random.jsonl").read()
    other = store_with(tmp_path / "b.sqlite", {(ENV_A, 0): 9.0})
    rep = A.export(other.rows(), arch)
    assert rep.added == 0 and len(rep.conflicts) == 1
    assert "kept 1.0" in rep.conflicts[0].describe() and "9.0" in rep.conflicts[0].describe()
    assert open(tmp_path / "results" / "smoke" / "random.jsonl").read() == before
    # importing into the store that disagrees reports it too, and keeps the store's row
    n, conflicts = A.import_into(other, arch)
    assert n == 0 and len(conflicts) == 1
    assert other.rows()[0]["return_mean"] == 9.0


def test_an_archived_row_fills_a_failed_or_running_job_but_never_a_done_one(tmp_path):
    arch = str(tmp_path / "results")
    A.export(store_with(tmp_path / "a.sqlite", {(ENV_A, 0): 1.0}).rows(), arch)
    db = ResultsStore(str(tmp_path / "b.sqlite"))
    job = resolve(JobRequest("random", ENV_A, "zeroshot-a", "smoke", 0, tiny()))
    db.mark_running(job.key, job.to_dict())
    db.mark_failed(job.key, "killed")
    assert A.import_into(db, arch)[0] == 1
    row = db.get(job.key)
    assert row["status"] == "done" and row["return_mean"] == 1.0 and row["error"] is None
    assert row["config"]["command"] == "ood-eval run --agent random"


def test_malformed_archive_lines_are_one_clear_error(tmp_path):
    d = tmp_path / "results" / "smoke"
    d.mkdir(parents=True)
    (d / "x.jsonl").write_text('{"agent": "random"}\n')
    with pytest.raises(A.ArchiveError, match=r"x.jsonl:1: not an archived result"):
        A.read(str(tmp_path / "results"))
    (d / "x.jsonl").write_text("not json\n")
    with pytest.raises(A.ArchiveError, match=r"x.jsonl:1: not a JSON line"):
        A.read(str(tmp_path / "results"))


def ood_eval(*args, cwd):
    return subprocess.run([sys.executable, "-m", "ood_suite.evaluator.cli", *args],
                          env=cli_env(), capture_output=True, text=True, timeout=240, cwd=cwd)


def test_cli_run_skips_archived_jobs_and_results_shows_the_archive(tmp_path):
    grid = ["--agent", "random", "--env", ENV_A, "--budget", "smoke", "--seeds", "0",
            "--no-tensorboard", "--no-progress", *tiny_cli()]
    here = tmp_path / "machine1"
    here.mkdir()
    p = ood_eval(*grid, "--results", "runs/r.sqlite", "--archive", "results", cwd=here)
    assert p.returncode == 0, p.stderr
    p = ood_eval("results", "--results", "runs/r.sqlite", "--archive", "results",
                 "--export", cwd=here)
    assert p.returncode == 0 and "1 job(s) added" in p.stderr, p.stderr
    [row] = [json.loads(x) for x in open(here / "results" / "smoke" / "random.jsonl")]
    assert row["command"].startswith("ood-eval run --agent random --env")
    # a second machine with only the archive (e.g. a fresh clone) runs nothing
    there = tmp_path / "machine2"
    (there / "results").mkdir(parents=True)
    (there / "results" / "smoke").mkdir()
    (there / "results" / "smoke" / "random.jsonl").write_text(
        open(here / "results" / "smoke" / "random.jsonl").read())
    shown = ood_eval("results", "--archive", "results", cwd=there)
    assert shown.returncode == 0 and "random" in shown.stdout and "done" in shown.stdout
    p = ood_eval(*grid, "--results", "runs/r.sqlite", "--archive", "results", cwd=there)
    assert p.returncode == 0, p.stderr
    assert "1 done job(s) imported" in p.stderr and "0 done, 1 already done" in p.stderr
    # a conflicting export exits 1 and says which job
    (here / "results" / "smoke" / "random.jsonl").write_text(
        json.dumps({**row, "return_mean": -1.0}) + "\n")
    p = ood_eval("results", "--results", "runs/r.sqlite", "--archive", "results",
                 "--export", cwd=here)
    assert p.returncode == 1 and "conflicting results for one job key" in p.stderr


def test_run_export_archives_each_job_as_it_is_done(tmp_path):
    grid = ["--agent", "random", "--env", ENV_A, "--budget", "smoke", "--no-tensorboard",
            "--no-progress", *tiny_cli()]
    where = ["--results", "runs/r.sqlite", "--archive", "results"]
    # seed 0 done without --export: in the store only
    assert ood_eval(*grid, "--seeds", "0", *where, cwd=tmp_path).returncode == 0
    assert not (tmp_path / "results").exists()
    # with --export: seed 0 goes in at the start, seed 1 the moment it is done
    p = ood_eval(*grid, "--seeds", "0", "1", *where, "--export", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert "1 job(s) done before added (results/smoke/random.jsonl)" in p.stderr, p.stderr
    assert p.stderr.count("added to the archive (results/smoke/random.jsonl)") == 1, p.stderr
    rows = [json.loads(x) for x in open(tmp_path / "results" / "smoke" / "random.jsonl")]
    assert sorted(r["seed"] for r in rows) == [0, 1]
    assert all(r["command"].startswith("ood-eval run --agent random") for r in rows)
    # the rows `results --export` would add: none left
    p = ood_eval("results", "--results", "runs/r.sqlite", "--archive", "results",
                 "--export", cwd=tmp_path)
    assert p.returncode == 0 and "0 job(s) added, 2 already there" in p.stderr, p.stderr
    p = ood_eval(*grid, "--results", "runs/r.sqlite", "--no-archive", "--export",
                 cwd=tmp_path)
    assert p.returncode == 2 and "without --no-archive" in p.stderr
    # a setting the archive would refuse is refused before anything runs
    weights = Path(__file__).resolve().parents[1] / "agents" / "weights" / \
        "walkerwalk-oracle-cpu-s0.pt"
    p = ood_eval("--agent", "pretrained", "--protocol", "evaluate", "--env", ENV_A,
                 "--seeds", "5", *where, "--export", "--set", f"weights={weights}",
                 cwd=tmp_path)
    assert p.returncode == 2 and "absolute path" in p.stderr, p.stderr
    assert "pretrained" in p.stderr and "seed 5" in p.stderr and p.stdout == ""


def test_the_done_hook_runs_as_each_job_finishes_and_its_failure_stops_nothing(tmp_path):
    from ood_suite.evaluator import backends, driver
    jobs = [resolve(JobRequest("random", ENV_A, "zeroshot-a", "smoke", s, tiny()))
            for s in (0, 1)]
    store = ResultsStore(str(tmp_path / "r.sqlite"))
    seen = []

    def hook(job):
        seen.append((job.request.seed, store.get(job.key)["status"], len(store.rows())))
        if job.request.seed == 0:
            raise A.ArchiveError("the archive's disk is full")
        return None

    runs = str(tmp_path / "runs")
    out = driver.run_grid(jobs, store, backends.InlineBackend(
        {"runs_dir": runs, "tensorboard": False}), runs_dir=runs, on_done=hook)
    statuses = [r["status"] for r in store.rows()]
    store.close()
    # seed 0's hook ran before seed 1 was started; seed 1 ran all the same
    assert seen == [(0, "done", 1), (1, "done", 2)]
    assert len(out["done"]) == 2 and statuses == ["done", "done"]
    assert [(j.request.seed, e) for j, e in out["on_done_errors"]] == [
        (0, "the archive's disk is full")]


def test_archived_rows_are_portable_strict_json(tmp_path):
    db = store_with(tmp_path / "a.sqlite", {(ENV_A, 0): 1.0},
                    command="ood-eval run --agent random --results /home/me/r.sqlite "
                            "--runs-dir=/scratch/runs --seeds 0")
    job = resolve(JobRequest("random", ENV_B, "zeroshot-a", "smoke", 0, tiny()))
    db.mark_running(job.key, job.to_dict())
    db.mark_done(job.key, {"metrics": {"return_mean": 2.0},
                           "phases": [{"phase": "pretrain", "loss": float("nan")}]})
    A.export(db.rows(), str(tmp_path / "results"))
    text = open(tmp_path / "results" / "smoke" / "random.jsonl").read()
    assert "NaN" not in text and "/home/me" not in text and "/scratch" not in text
    rows = [json.loads(x) for x in text.splitlines()]
    assert rows[0]["command"] == "ood-eval run --agent random --seeds 0"
    assert [r["phases"][0].get("loss", "absent") for r in rows if r["env"] == ENV_B] == [None]
    # the store still holds its NaN: the same result, not a conflict
    assert A.export(db.rows(), str(tmp_path / "results")).conflicts == []
    # a setting naming this machine's file is refused, not archived
    job = resolve(JobRequest("random", ENV_A, "zeroshot-a", "smoke", 3,
                          tiny(env_kwargs={"asset": "/home/me/x.xml"})))
    db.mark_running(job.key, job.to_dict())
    db.mark_done(job.key, {"metrics": {"return_mean": 1.0}, "phases": []})
    with pytest.raises(A.ArchiveError, match="absolute path"):
        A.export(db.rows(), str(tmp_path / "results"))


def test_only_budget_folders_are_the_archive(tmp_path):
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "dump.jsonl").write_text('{"status": "running"}\n')
    assert A.read(str(tmp_path / "results")) == ([], [])


def test_a_row_written_under_an_older_key_rule_is_found_under_the_current_key(tmp_path):
    # the key is derived from what a row holds: a committed result survives a change of
    # the key rule (this hash is what an earlier rule, or a hand edit, left in the file)
    arch = tmp_path / "results"
    A.export(store_with(tmp_path / "a.sqlite", {(ENV_A, 0): 1.5}).rows(), str(arch))
    [path] = list(arch.rglob("*.jsonl"))
    row = json.loads(path.read_text())
    job = resolve(JobRequest("random", ENV_A, "zeroshot-a", "smoke", 0, tiny()))
    assert row["config_hash"] == job.config_hash
    row["config_hash"] = row["config"]["config_hash"] = "0" * 16
    path.write_text(json.dumps(row) + "\n")
    [back], conflicts = A.read(str(arch))
    assert conflicts == [] and back["config_hash"] == job.config_hash
    assert back["config"]["config_hash"] == job.config_hash
    db = ResultsStore(str(tmp_path / "b.sqlite"))
    assert A.import_into(db, str(arch)) == (1, [])
    assert db.get(job.key)["return_mean"] == 1.5
    # a store of that older rule exports under the current key, not as a second row
    old = ResultsStore(str(tmp_path / "old.sqlite"))
    stale = {**job.to_dict(), "config_hash": "0" * 16}
    old.mark_running(tuple(stale[c] for c in A.KEY_COLUMNS), stale)
    old.mark_done(tuple(stale[c] for c in A.KEY_COLUMNS),
                  {"metrics": {"return_mean": 1.5, "episodes": 2, "returns": [1.5, 1.5]},
                   "phases": [{"phase": "pretrain", "env_steps": 120}]})
    rep = A.export(old.rows(), str(arch))
    assert (rep.added, rep.unchanged, rep.conflicts) == (0, 1, [])
    assert [r["config_hash"] for r in A.read(str(arch))[0]] == [job.config_hash]
