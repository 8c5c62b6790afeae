"""`ood-eval` end to end: grids, the results table and exports, crash safety, Ray, bad input."""
from __future__ import annotations

import csv
import io
import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

import ood_suite
from ood_suite.evaluator import cli
from ood_suite.evaluator.protocols import JobRequest, resolve
from ood_suite.evaluator.runner import RunOptions, run_job
from test_evaluator_helpers import ENV_A, ENV_B, cli_env, comparable, tiny, tiny_cli

SCRIPT = Path(sys.executable).with_name("ood-eval")


def ood_eval(*args: str, timeout: float = 240, script: bool = False, **kw
             ) -> subprocess.CompletedProcess:
    cmd = [str(SCRIPT)] if script else [sys.executable, "-m", "ood_suite.evaluator.cli"]
    return subprocess.run(cmd + list(args), env=cli_env(), capture_output=True, text=True,
                          timeout=timeout, **kw)


def rows_of(path: Path) -> list[dict]:
    db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    db.row_factory = sqlite3.Row
    out = []
    for r in db.execute("SELECT * FROM jobs ORDER BY env, seed, agent"):
        d = dict(r)
        for c in ("metrics", "phases", "config", "versions"):
            d[c] = json.loads(d[c]) if d[c] else None
        out.append(d)
    db.close()
    return out


GRID = ["--agent", "random", "--env", ENV_A, ENV_B, "--budget", "smoke", "--seeds", "0", "1",
        "--no-tensorboard", *tiny_cli()]


@pytest.fixture(scope="module")
def local_grid(tmp_path_factory):
    d = tmp_path_factory.mktemp("local")
    res = d / "results.sqlite"
    p = ood_eval(*GRID, "--workers", "2", "--results", str(res), script=True)
    assert p.returncode == 0, p.stderr
    return d, res, p


# -- requirement 1: a 2-env x 2-seed grid through pretrain -> adapt -> evaluate ---------------
def test_grid_runs_pretrain_adapt_evaluate_and_is_stored(local_grid):
    d, res, p = local_grid
    rows = rows_of(res)
    assert [(r["env"], r["seed"], r["status"]) for r in rows] == \
        [(e, s, "done") for e in (ENV_A, ENV_B) for s in (0, 1)]
    for r in rows:
        assert [ph["phase"] for ph in r["phases"]] == ["pretrain", "adapt_a", "evaluate"]
        assert r["phases"][0]["env"] == ENV_A and r["phases"][2]["env"] == r["env"]
        assert r["metrics"]["eval_seeds"] == ood_suite.eval_seeds(r["env"], 2)
        assert r["episodes"] == 2 and r["return_mean"] == r["metrics"]["return_mean"]
        assert (r["protocol"], r["budget"], r["completions"]) == ("zeroshot-a", "smoke", 1)
        assert r["versions"]["mujoco"] == "3.11.0" and r["code_version"].startswith("ood_suite")
        assert (Path(r["job_dir"]) / "metrics.jsonl").stat().st_size > 0
    assert "4 done" in p.stderr
    # zero-shot: both targets of a seed share pretraining and adaptation (stage cache)
    by = {(r["env"], r["seed"]): r for r in rows}
    for s in (0, 1):
        a, b = by[(ENV_A, s)], by[(ENV_B, s)]
        assert comparable(a)["phases"][:2] == comparable(b)["phases"][:2]
        assert a["phases"][0]["cached"] + b["phases"][0]["cached"] == 1
    assert by[(ENV_A, 0)]["phases"][0] != by[(ENV_A, 1)]["phases"][0]


def test_results_prints_the_table_and_exports(local_grid, tmp_path):
    d, res, _ = local_grid
    p = ood_eval("results", "--results", str(res))
    assert p.returncode == 0, p.stderr
    lines = p.stdout.strip().splitlines()
    assert lines[0].split()[:6] == ["agent", "env", "protocol", "budget", "seed", "status"]
    body = [x for x in lines[2:] if x.startswith("random")]
    assert len(body) == 4 and all(" done " in x for x in body)
    assert sum(ENV_B in x for x in body) == 2
    out_csv, out_jsonl = tmp_path / "r.csv", tmp_path / "r.jsonl"
    p = ood_eval("results", "--results", str(res), "--csv", str(out_csv), "--jsonl",
                 str(out_jsonl))
    assert p.returncode == 0, p.stderr
    table = list(csv.DictReader(io.StringIO(out_csv.read_text())))
    assert len(table) == 4 and {r["status"] for r in table} == {"done"}
    recs = [json.loads(x) for x in out_jsonl.read_text().splitlines()]
    assert sorted(r["metrics"]["return_mean"] for r in recs) == \
        sorted(float(r["return_mean"]) for r in table)
    agg = ood_eval("results", "--results", str(res), "--aggregate")
    assert agg.returncode == 0 and len([x for x in agg.stdout.splitlines()
                                        if x.startswith("random")]) == 2


def test_rerunning_a_grid_skips_done_jobs(local_grid):
    d, res, _ = local_grid
    before = rows_of(res)
    p = ood_eval(*GRID, "--results", str(res), "--no-progress")
    assert p.returncode == 0, p.stderr
    assert "0 done, 4 already done" in p.stderr
    assert rows_of(res) == before


# -- requirement 3: Ray gives the same results ------------------------------------------------
def test_ray_backend_gives_the_same_results_as_local(local_grid, tmp_path):
    pytest.importorskip("ray")
    _, res_local, _ = local_grid
    res = tmp_path / "ray.sqlite"
    p = ood_eval(*GRID, "--backend", "ray", "--workers", "2", "--results", str(res),
                 timeout=400)
    assert p.returncode == 0, p.stderr
    local, ray_rows = rows_of(res_local), rows_of(res)
    assert len(ray_rows) == 4 and {r["status"] for r in ray_rows} == {"done"}
    key = lambda r: tuple(r[c] for c in ("agent", "env", "protocol", "budget", "seed",  # noqa
                                         "code_version", "config_hash"))
    assert [key(r) for r in ray_rows] == [key(r) for r in local]
    assert [comparable(r) for r in ray_rows] == [comparable(r) for r in local]


# -- requirement 2: crash safety ----------------------------------------------------------------
def test_sigkill_mid_grid_then_rerun_finishes_every_job_exactly_once(tmp_path):
    res = tmp_path / "results.sqlite"
    slow = {"pretrain_steps": 320, "adapt_steps": 160, "update_cost_s": 0.01}
    args = ["--agent", "random", "--env", ENV_A, "--seeds", "0", "1", "2", "--workers", "1",
            "--results", str(res), "--no-tensorboard", *tiny_cli(**slow)]
    cmd = [sys.executable, "-m", "ood_suite.evaluator.cli", *args]
    proc = subprocess.Popen(cmd, env=cli_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, start_new_session=True)
    victim = None
    deadline = time.monotonic() + 180
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.1)
            if not res.exists():
                continue
            try:
                rows = rows_of(res)
            except sqlite3.Error:
                continue
            running = [r for r in rows if r["status"] == "running"]
            if any(r["status"] == "done" for r in rows) and running:
                ck = Path(running[0]["job_dir"], "ckpt")
                if ck.is_dir() and any(n.name.endswith("-0") for n in ck.iterdir()):
                    victim = running[0]
                    break
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the whole evaluator: driver and its workers
        proc.wait(timeout=30)
    assert victim is not None, "the grid finished before it could be killed: " + \
        proc.stderr.read().decode()[-2000:]
    done_before = {r["seed"]: r for r in rows_of(res) if r["status"] == "done"}
    assert 0 < len(done_before) < 3
    # the killed job's row still reads `running`; its progress line says no process holds
    # it, where it stopped and where the same command resumes it
    shown = ood_eval("results", "--results", str(res), "--no-archive").stdout
    line = next(x for x in shown.splitlines() if x.startswith("    progress:"))
    assert "not running (stopped, or its process died)" in line, shown
    assert "stage 1/" in line and "last checkpoint: stage 1 at " in line, shown

    p = ood_eval(*args, "--no-progress")
    assert p.returncode == 0, p.stderr
    after = {r["seed"]: r for r in rows_of(res)}
    assert sorted(after) == [0, 1, 2]
    assert all(r["status"] == "done" and r["completions"] == 1 for r in after.values())
    for seed, r in done_before.items():           # finished jobs untouched
        assert after[seed] == r
    killed = after[victim["seed"]]
    assert killed["attempts"] == 2 and "resuming from ckpt-" in p.stderr
    assert any(ph.get("resumed_at") for ph in killed["phases"])
    # and its result is the one of an uninterrupted run
    job = resolve(JobRequest("random", ENV_A, "zeroshot-a", "smoke", victim["seed"],
                          tiny(**slow)))
    assert job.config_hash == killed["config_hash"]
    ref = run_job(job, RunOptions(runs_dir=str(tmp_path / "ref"), tensorboard=False,
                                  stage_cache=False))
    assert comparable(killed) == comparable(ref)


@pytest.mark.parametrize("workers", ["1", "0"])      # a worker process; in the driver
def test_sigterm_checkpoints_and_stops_then_the_same_command_resumes(tmp_path, workers):
    """What a cluster scheduler does before preempting: SIGTERM to every process of the
    job. The running job checkpoints at its next episode boundary and stops, no new job
    starts, the exit code says interrupted; the same command resumes from that point."""
    res = tmp_path / "results.sqlite"
    slow = {"pretrain_steps": 4000, "adapt_steps": 80, "update_cost_s": 0.01,
            "checkpoint_every": 10 ** 6,          # the only mid-phase checkpoint: the stop's
            "num_envs": 2}                        # env subprocesses get the signal too
    args = ["--agent", "random", "--env", ENV_A, "--seeds", "0", "1", "--workers", workers,
            "--results", str(res), "--no-tensorboard", *tiny_cli(**slow)]
    cmd = [sys.executable, "-m", "ood_suite.evaluator.cli", *args]
    proc = subprocess.Popen(cmd, env=cli_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.monotonic() + 120
    job_dir = None
    try:
        while time.monotonic() < deadline and proc.poll() is None and job_dir is None:
            time.sleep(0.1)
            try:
                rows = rows_of(res) if res.exists() else []
            except sqlite3.Error:
                continue
            for r in rows:
                m = Path(r["job_dir"], "metrics.jsonl")
                if r["status"] == "running" and m.exists() and m.stat().st_size > 0:
                    job_dir = Path(r["job_dir"])
        assert job_dir is not None, "the job never got going: " + proc.stderr.read().decode()
        os.killpg(proc.pid, signal.SIGTERM)
        rc = proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    err = proc.stderr.read().decode()
    assert rc == cli.EXIT_INTERRUPTED, err[-2000:]
    assert "stopped by SIGTERM: 1 running job(s) stopped at a safe point, 0 failed" in err
    assert "give the same command again" in err
    (row,) = rows_of(res)                         # seed 1 never started
    assert row["status"] == "failed" and "stopped by SIGTERM in pretrain" in row["error"]
    ckpts = [n.name for n in (job_dir / "ckpt").iterdir()]
    assert any(n.startswith("ckpt-00-") and n.endswith("-0") for n in ckpts), ckpts

    p = ood_eval(*args, "--no-progress")
    assert p.returncode == 0, p.stderr
    after = rows_of(res)
    assert [r["status"] for r in after] == ["done", "done"]
    stopped = next(r for r in after if r["seed"] == row["seed"])
    assert stopped["attempts"] == 2 and "resuming from ckpt-00-" in p.stderr
    assert any(ph.get("resumed_at") for ph in stopped["phases"])


def test_corrupt_results_file_is_a_clear_error(tmp_path, capsys):
    bad = tmp_path / "results.sqlite"
    bad.write_bytes(b"\x00garbage" * 512)
    for argv in (["results", "--results", str(bad)],
                 ["--agent", "random", "--env", ENV_A, "--results", str(bad)]):
        assert cli.main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("ood-eval: error: ") and str(bad) in err[0]
    assert bad.read_bytes() == b"\x00garbage" * 512


# -- requirement 4: bad input and failing jobs ---------------------------------------------------
@pytest.mark.parametrize("argv,needle", [
    (["--agent", "nosuch", "--env", ENV_A], "available: "),
    (["--agent", "os.path:join", "--env", ENV_A], "not a subclass"),
    (["--agent", "random", "--env", "OOD/CheetahRun-UnseenFrcition-v0"], "did you mean"),
    (["--agent", "random", "--env", "Nope-v9"], "unknown env"),
    (["--agent", "random", "--env", ENV_A, "--budget", "huge"], "unknown budget"),
    (["--agent", "random", "--env", ENV_A, "--frobnicate"], "unrecognized arguments"),
    (["--agent", "random", "--env", ENV_A, "--set", "bach_size=4"], "unknown setting"),
    (["--agent", "random", "--env", ENV_A, "--set", "batch_size=-1"], "batch_size"),
    (["--agent", "random", "--env", ENV_A, "--set", "nonsense"], "KEY=VALUE"),
    (["--agent", "random", "--env", ENV_A, "--protocol", "halfshot"], "unknown protocol"),
    (["--agent", "random", "--env", ENV_A, "--seeds", "x"], "invalid int"),
    (["--agent", "random", "--env", ENV_A, "--seeds", "-1"], "seeds"),
    (["--agent", "random", "--env", ENV_A, "--backend", "slurm"], "invalid choice"),
    (["--agent", "random"], "no env"),
    (["--agent", "random", "--suite", "nosuch"], "unknown suite"),
    (["results", "--results", "/nonexistent/r.sqlite"], "no results file"),
    # an agent's own value checks, at planning time (prepare_config), not as a failed job
    (["--agent", "dreamerv3", "--env", ENV_A, "--set", 'deter="256"'], "'deter' must be"),
    (["--agent", "dreamsac", "--env", ENV_A, "--set", "max_std=0.05"], "max_std must be"),
])
def test_bad_input_is_one_line_and_exit_code_2(argv, needle, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert cli.main(argv) == 2
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ood-eval: error: "), captured.err
    assert needle in err[0]
    assert not (tmp_path / "runs").exists()     # nothing was created
    if argv[:2] == ["--agent", "nosuch"]:
        assert "random" in err[0]


@pytest.mark.parametrize("argv", [["--help"], ["run", "--help"], ["--agent", "x", "--help"]])
def test_help_lists_the_exit_codes(argv, capsys, tmp_path, monkeypatch):
    with pytest.raises(SystemExit) as e:
        cli.main(argv)
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert [c for c, _ in cli.EXIT_CODES] == [0, 1, 2, 130]
    listed = out[out.index("exit codes:"):].splitlines()[1:]
    assert [int(line.split()[0]) for line in listed if not line.startswith(" " * 7)] == \
        [0, 1, 2, 130]
    assert "bad input" in out and "stopped" in out and "failed" in out
    # what the help says bad input gets, it gets
    monkeypatch.chdir(tmp_path)
    assert cli.main(["--agent", "random", "--env", ENV_A, "--budget", "huge"]) == 2


def test_suite_expands_into_a_grid():
    a = cli._parser().parse_args(["run", "--agent", "random", "--suite", "ci"])
    jobs = cli.build_grid(a)
    assert [(j.request.env_id, j.request.seed) for j in jobs] == [
        (e, s) for e in ("OOD/ReacherHard-Train-v0", "OOD/ReacherHard-UnseenView-v0")
        for s in (0, 1)]
    a = cli._parser().parse_args(["run", "--agent", "random", "--suite", "reacherhard",
                                  "--seeds", "5", "--protocol", "oracle", "fewshot"])
    jobs = cli.build_grid(a)
    assert {j.request.seed for j in jobs} == {5} and {j.protocol for j in jobs} == {"oracle",
                                                                                 "fewshot-b"}
    assert len(jobs) == 2 * len(ood_suite.env_ids(task="ReacherHard"))


def test_a_missing_submodule_names_where_its_package_resolves(capsys):
    # how a shadowing top-level package (e.g. another `agents`) shows up: the error says
    # which file the package name resolved to
    assert cli.main(["--agent", "json.nosuch:Agent", "--env", ENV_A]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    import json as j
    assert len(err) == 1 and "resolves to" in err[0] and os.path.dirname(j.__file__) in err[0]


def test_console_script_exit_code_and_agents_listing():
    p = ood_eval("--agent", "nosuch", "--env", ENV_A, script=True)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1
    p = ood_eval("agents", script=True)
    assert p.returncode == 0
    assert any(line.split()[:2] == ["random", "agents.random_agent:RandomAgent"]
               for line in p.stdout.splitlines())


def test_every_installed_agent_loads_and_describes_itself():
    # `ood-eval agents` prints each one's first docstring line: none may be blank
    from ood_suite.evaluator import registry
    infos = registry.describe()
    assert {"dreamsac", "dreamerv3-rnd", "random"} <= {i.name for i in infos}
    assert [i.name for i in infos if not (i.ok and i.summary)] == []


def test_failing_jobs_are_stored_and_the_grid_goes_on(tmp_path):
    res = tmp_path / "results.sqlite"
    p = ood_eval("--agent", "test_evaluator_helpers:FailingAgent",
                 "test_evaluator_helpers:CrashingAgent", "random", "--env", ENV_A,
                 "--seeds", "0", "--workers", "2", "--results", str(res), "--no-tensorboard",
                 *tiny_cli())
    assert p.returncode == 1, p.stderr
    rows = {r["agent"].split(":")[-1]: r for r in rows_of(res)}
    assert rows["random"]["status"] == "done"
    assert rows["FailingAgent"]["status"] == "failed"
    assert "ValueError: boom: deliberate failure" in rows["FailingAgent"]["error"]
    assert rows["CrashingAgent"]["status"] == "failed"
    assert "SIGSEGV" in rows["CrashingAgent"]["error"]
    assert p.stderr.count("job failed") == 2 and "1 done" in p.stderr and "2 failed" in p.stderr
    shown = ood_eval("results", "--results", str(res)).stdout
    assert "error: ValueError: boom" in shown


def test_a_job_whose_worker_crashed_is_started_again_from_its_checkpoint(tmp_path):
    res, marker = tmp_path / "results.sqlite", tmp_path / "crashed-once"
    env = dict(cli_env(), OOD_TEST_CRASH_MARKER=str(marker))
    base = ["--agent", "test_evaluator_helpers:FlakyCrashingAgent", "--env", ENV_A,
            "--seeds", "0", "--workers", "1", "--no-tensorboard", "--no-progress", *tiny_cli()]
    p = subprocess.run([sys.executable, "-m", "ood_suite.evaluator.cli", *base,
                        "--results", str(res)], env=env, capture_output=True, text=True,
                       timeout=240)
    assert p.returncode == 0, p.stderr
    assert marker.exists() and "SIGSEGV" in p.stderr and "retry 1 of 1" in p.stderr
    (row,) = rows_of(res)
    assert row["status"] == "done" and row["attempts"] == 2
    assert "resuming from ckpt-" in p.stderr and any(ph.get("resumed_at") for ph in row["phases"])
    # with --retries 0 the same crash is a failed job
    marker.unlink()
    res0 = tmp_path / "results0.sqlite"
    p = subprocess.run([sys.executable, "-m", "ood_suite.evaluator.cli", *base, "--retries",
                        "0", "--results", str(res0), "--runs-dir", str(tmp_path / "runs0")],
                       env=env, capture_output=True, text=True, timeout=240)
    assert p.returncode == 1 and "job failed" in p.stderr
    assert rows_of(res0)[0]["status"] == "failed"


# -- the progress bar ----------------------------------------------------------------------------
@pytest.mark.parametrize("flag", [[], ["--no-progress", "--workers", "0"]])
def test_progress_bar_only_on_a_terminal(tmp_path, flag):
    import fcntl
    import pty
    import struct
    import termios
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 120, 0, 0))
    try:
        p = subprocess.run([sys.executable, "-m", "ood_suite.evaluator.cli", "--agent", "random",
                            "--env", ENV_A, "--results", str(tmp_path / "r.sqlite"),
                            "--no-tensorboard", *flag, *tiny_cli(update_cost_s=0.002)],
                           env=cli_env(), stdout=subprocess.DEVNULL, stderr=slave, timeout=120)
        os.close(slave)
        out = b""
        while True:
            try:
                chunk = os.read(master, 65536)
            except OSError:
                break
            if not chunk:
                break
            out += chunk
    finally:
        os.close(master)
    assert p.returncode == 0
    text = out.decode(errors="replace")
    if flag:
        assert "step/s" not in text and "upd/s" not in text
    else:
        assert "ood-eval" in text and "upd/s" in text and "return" in text and "jobs 1/1" in text
