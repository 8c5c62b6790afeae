"""The results store's aggregates and reruns, Ray's error mapping and task resources, and
the CLI's run options and env-kwarg checks — in-process, without running a job."""
from __future__ import annotations

import dataclasses
import math

import pytest

from ood_suite.evaluator import backends, cli, driver
from ood_suite.evaluator.protocols import JobRequest, resolve
from ood_suite.evaluator.store import ResultsStore, aggregate
from test_evaluator_helpers import ENV_A, ENV_B, tiny


def _done(store, seed, ret, code="cv1", chash="h" * 16, agent="a"):
    key = (agent, "e", "p", "b", seed, code, chash)
    store.mark_running(key, {})
    store.mark_done(key, {"metrics": {"return_mean": ret}})


# -- aggregate ---------------------------------------------------------------------------
def test_aggregate_keeps_code_versions_and_configs_apart_with_the_sample_std(tmp_path):
    s = ResultsStore(str(tmp_path / "r.sqlite"))
    _done(s, 0, 1.0)
    _done(s, 1, 3.0)
    _done(s, 0, 100.0, code="cv2")                 # another agent version
    _done(s, 0, -5.0, chash="g" * 16)              # another --set
    _done(s, 1, -7.0, chash="g" * 16)
    rows = s.rows()
    s.close()
    groups = {(g["code_version"], g["config"]): g for g in aggregate(rows)}
    assert set(groups) == {("cv1", "hhhhhhhh"), ("cv2", "hhhhhhhh"), ("cv1", "gggggggg")}
    g = groups["cv1", "hhhhhhhh"]
    assert (g["seeds"], g["return_mean"]) == (2, 2.0)
    assert g["return_std"] == pytest.approx(math.sqrt(2))     # ddof=1, not 1.0
    assert groups["cv2", "hhhhhhhh"]["return_std"] is None    # one seed: unknown, not 0
    # a seed seen twice (two stores' rows concatenated) is one seed
    twice = aggregate(rows + [dict(rows[0])])
    assert [g["seeds"] for g in twice if g["code_version"] == "cv1"
            and g["config_hash"] == "h" * 16] == [2]


def test_results_aggregate_table_shows_the_code_version_and_config(tmp_path, capsys):
    p = tmp_path / "r.sqlite"
    s = ResultsStore(str(p))
    _done(s, 0, 1.0)
    _done(s, 0, 2.0, chash="g" * 16)
    s.close()
    assert cli.main(["results", "--results", str(p), "--aggregate"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["agent", "env", "protocol", "budget", "code_version", "config",
                                "seeds", "return_mean", "return_std", "success_rate"]
    body = [x.split() for x in lines[2:]]
    assert sorted(x[5] for x in body) == ["gggggggg", "hhhhhhhh"]
    assert all(x[6] == "1" and x[8] == "-" for x in body)


def test_a_rerun_clears_the_previous_metrics(tmp_path):
    s = ResultsStore(str(tmp_path / "r.sqlite"))
    _done(s, 0, 5.0)
    key = ("a", "e", "p", "b", 0, "cv1", "h" * 16)
    s.mark_running(key, {})
    s.mark_failed(key, "boom")
    row = s.get(key)
    s.close()
    assert row["status"] == "failed" and row["completions"] == 1
    assert (row["return_mean"], row["episodes"], row["metrics"], row["wall_s"]) == \
        (None, None, None, None)


# -- Ray -------------------------------------------------------------------------------
class RayError(Exception):
    pass


class WorkerCrashedError(RayError):
    pass


class ObjectLostError(RayError):
    pass


class OwnerDiedError(ObjectLostError):   # as in Ray: a lost result, its node died
    pass


class TaskCancelledError(RayError):
    pass


def test_ray_errors_of_a_dead_worker_read_as_worker_died():
    assert backends.ray_task_error(WorkerCrashedError("The worker died\nunexpectedly")) == \
        f"{backends.WORKER_DIED} (Ray WorkerCrashedError: The worker died unexpectedly) " \
        f"without a result"
    assert backends.ray_task_error(OwnerDiedError("x")).startswith(backends.WORKER_DIED)
    assert backends.ray_task_error(TaskCancelledError("x")).startswith("Ray task failed")
    ray_exc = pytest.importorskip("ray.exceptions")
    for e in (ray_exc.WorkerCrashedError(), ray_exc.NodeDiedError("n"),
              ray_exc.OutOfMemoryError("killed by the memory monitor")):
        assert backends.ray_task_error(e).startswith(backends.WORKER_DIED), type(e)


class FakeRay:
    """ray.wait / ray.get over refs that are ready at once; the first get of each job's
    task raises ``crash`` (a dead worker), the next returns a result."""

    def __init__(self, crash: Exception):
        self.crash, self.calls, self.crashed, self.jobs = crash, [], set(), {}

    def wait(self, refs, num_returns, timeout):
        return list(refs)[:num_returns], []

    def get(self, ref):
        job = self.jobs[ref]
        if job["seed"] not in self.crashed:
            self.crashed.add(job["seed"])
            raise self.crash
        return {"result": {"metrics": {"return_mean": 1.0}, "phases": []}}


@dataclasses.dataclass
class FakeRemote:
    ray: FakeRay
    num_cpus: int = 1

    def options(self, num_cpus):
        return FakeRemote(self.ray, num_cpus)

    def remote(self, job, opts, progress):
        self.ray.calls.append((job["seed"], self.num_cpus, opts["runs_dir"]))
        ref = len(self.ray.calls)
        self.ray.jobs[ref] = job
        return ref


class EmptyQueue:
    def get_nowait(self):
        raise Exception("empty")


def _ray_backend(crash, node_cpus=4, runs_dir="runs"):
    b = object.__new__(backends.RayBackend)
    b.ray, b.opts, b.capacity, b.node_cpus = FakeRay(crash), {"runs_dir": runs_dir}, 2, node_cpus
    b.remote, b.progress, b.refs, b.started = FakeRemote(b.ray), EmptyQueue(), {}, False
    return b


def test_every_backend_is_a_backend_the_driver_can_use_without_probing():
    local = backends.LocalBackend(1, {})
    for b in (backends.InlineBackend({}), local, _ray_backend(WorkerCrashedError("x"))):
        assert isinstance(b, backends.Backend), type(b)
    local.shutdown()
    assert backends.run_grid is driver.run_grid     # the old import still works


def test_a_crashed_ray_worker_is_retried_and_tasks_ask_for_num_envs_cpus(tmp_path):
    jobs = [resolve(JobRequest("random", ENV_A, "zeroshot", "smoke", seed, tiny(num_envs=n)))
            for seed, n in ((0, 3), (1, 8))]
    store = ResultsStore(str(tmp_path / "r.sqlite"))
    backend = _ray_backend(WorkerCrashedError("died"))
    out = backends.run_grid(jobs, store, backend, runs_dir=str(tmp_path), retries=1)
    rows = store.rows()
    store.close()
    assert (len(out["done"]), len(out["failed"])) == (2, 0)
    assert [(r["status"], r["attempts"]) for r in rows] == [("done", 2), ("done", 2)]
    # num_envs CPUs per task, at most one node's
    assert sorted(set(c[:2] for c in backend.ray.calls)) == [(0, 3), (1, 4)]
    # and with no retries left the crash is stored as the job's error
    store = ResultsStore(str(tmp_path / "r2.sqlite"))
    out = backends.run_grid(jobs[:1], store, _ray_backend(WorkerCrashedError("died")),
                            runs_dir=str(tmp_path), retries=0)
    assert store.rows()[0]["error"].startswith(backends.WORKER_DIED)
    store.close()


# -- the CLI: run options, runs dir, env kwargs -------------------------------------------------
@pytest.mark.parametrize("flags,resume,stage_cache", [
    ([], True, True), (["--no-resume"], False, True), (["--no-stage-cache"], True, False),
    (["--force"], False, False)])
def test_force_recomputes_from_scratch_and_the_runs_dir_is_absolute(
        flags, resume, stage_cache, tmp_path, monkeypatch):
    seen = {}

    def make_backend(name, workers, address, opts):
        seen.update(opts)
        raise backends.BackendError("stop here")
    monkeypatch.setattr(backends, "make_backend", make_backend)
    monkeypatch.chdir(tmp_path)
    argv = ["--agent", "random", "--env", ENV_A, "--results", "r.sqlite", "--runs-dir", "rd"]
    assert cli.main(argv + flags) == 2
    assert (seen["resume"], seen["stage_cache"]) == (resume, stage_cache)
    assert seen["runs_dir"] == str(tmp_path / "rd")


@pytest.mark.parametrize("kwargs,needle", [('{"gravity_scale": 99}', "gravity_scale=99"),
                                           ('{"gravitee": 1}', "gravitee")])
def test_bad_env_kwargs_are_exit_code_2_before_any_job(kwargs, needle, tmp_path, capsys):
    res = tmp_path / "r.sqlite"
    argv = ["--agent", "random", "--env", ENV_B, "--workers", "0", "--results", str(res),
            "--set", f"env_kwargs={kwargs}"]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ood-eval: error: env ") and needle in err[0]
    assert not res.exists()       # no job was marked running


def test_target_env_kwargs_are_checked_on_the_target_env_only():
    def job(env_kwargs, target_env_kwargs):
        j = resolve(JobRequest("random", ENV_B, "fewshot-b", "smoke", 0,
                            tiny(env_kwargs=env_kwargs)))
        # set in the config directly, however --set comes to spell it
        return dataclasses.replace(j, config={**j.config,
                                              "target_env_kwargs": target_env_kwargs})
    with pytest.raises(cli.UsageError, match=f"env {ENV_B} .*gravity_scale=99"):
        cli.check_env_kwargs([job({}, {"gravity_scale": 99})])
    # fixed for the target, still bad on Train (ENV_A, where fewshot-b pretrains)
    with pytest.raises(cli.UsageError, match=f"env {ENV_A} .*gravity_scale=99"):
        cli.check_env_kwargs([job({"gravity_scale": 99}, {"gravity_scale": 1.0})])
    cli.check_env_kwargs([job({"gravity_scale": 2.0}, {"gravity_scale": 1.0})])
