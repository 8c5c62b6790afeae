"""`ood-eval results`' line on an unfinished job: read from its directory, never guessed."""
from __future__ import annotations

import json
import os
import socket

from ood_suite.evaluator import store as S
from ood_suite.evaluator.checkpoint import FileLock
from ood_suite.evaluator.progress import describe_age, job_progress

HERE = socket.gethostname()
STAGES = [{"phase": "pretrain", "env": "E", "steps": 10000, "rewarded": False},
          {"phase": "adapt_a", "env": "E", "steps": 10000, "rewarded": True},
          {"phase": "evaluate", "env": "E", "steps": 10, "rewarded": False}]


def make_job(tmp_path, records, ckpts=(), partial=""):
    d = tmp_path / "job"
    (d / "ckpt").mkdir(parents=True)
    (d / "job.json").write_text(json.dumps({"stages": STAGES}))
    (d / ".lock").write_text("")
    with open(d / "metrics.jsonl", "w") as f:
        f.writelines(json.dumps(r) + "\n" for r in records)
        f.write(partial)
    for name in ckpts:
        (d / "ckpt" / name).mkdir()
    return d


def test_a_live_job_shows_its_stage_steps_rate_and_time_left(tmp_path):
    d = make_job(tmp_path, [
        {"phase": "pretrain", "stage": 0, "env_steps": 3000, "env_steps_per_s": 3.0},
        {"phase": "adapt_a", "stage": 1, "env_steps": 4000, "env_steps_per_s": 2.0}],
        ckpts=["ckpt-00-000000010000-1", "ckpt-01-000000003000-0"],
        partial='{"phase": "adapt_a", "sta')          # a record being written
    mtime = os.path.getmtime(d / "metrics.jsonl")
    with FileLock(str(d / ".lock")):
        line = job_progress(str(d), HERE, now=mtime + 150)
    assert line == ("running · stage 2/3 adapt_a: 4000/10000 env steps, 2/s, ~50 min left "
                    "in the stage at that rate · last record 2 min ago · last checkpoint: "
                    "stage 2 at 3000 env steps")


def test_a_job_nobody_holds_reads_as_stopped_with_where_it_resumes(tmp_path):
    d = make_job(tmp_path, [{"phase": "pretrain", "stage": 0, "env_steps": 7000,
                             "env_steps_per_s": 2.5}],
                 ckpts=["ckpt-00-000000005000-0", "ckpt-00-000000007000-0"])
    mtime = os.path.getmtime(d / "metrics.jsonl")
    line = job_progress(str(d), HERE, now=mtime + 3 * 3600)
    assert line.startswith("not running (stopped, or its process died): the same command "
                           "resumes it · stage 1/3 pretrain: 7000/10000 env steps")
    assert "last record 3.0 h ago" in line
    assert line.endswith("last checkpoint: stage 1 at 7000 env steps")


def test_evaluation_records_and_stage_end_checkpoints(tmp_path):
    d = make_job(tmp_path, [{"phase": "evaluate", "stage": 2, "episodes": 10}],
                 ckpts=["ckpt-01-000000010000-1"])
    line = job_progress(str(d), HERE)
    assert "stage 3/3 evaluate: 10 episodes done" in line
    assert line.endswith("last checkpoint: end of stage 2")


def test_a_job_before_its_first_record_and_jobs_elsewhere(tmp_path):
    d = make_job(tmp_path, [])
    assert "no metrics record yet" in job_progress(str(d), HERE)
    # another host's job: its lock says nothing here
    assert job_progress(str(d), "elsewhere").startswith("on host elsewhere · ")
    gone = str(tmp_path / "absent")
    assert job_progress(gone, "elsewhere") == (
        f"its job directory is not on this machine (it ran on elsewhere): {gone}")
    assert job_progress(None, HERE) == "no job directory recorded"


def test_the_table_shows_the_line_under_running_rows_only():
    rows = [{"agent": "a", "status": "running", "progress": "running · stage 1/3"},
            {"agent": "b", "status": "done", "progress": "ignored"}]
    out = S.format_table(rows, ("agent", "status")).splitlines()
    assert out[2:] == ["a      running", "    progress: running · stage 1/3", "b      done"]


def test_ages_read_in_the_unit_a_person_would_use():
    assert [describe_age(s) for s in (5, 600, 3 * 3600, 3 * 86400, -1)] == [
        "5 s", "10 min", "3.0 h", "3.0 days", "0 s"]
