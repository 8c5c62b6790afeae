"""Where jobs run: in-process, a local pool of ``spawn`` processes, or Ray tasks.

Every backend implements :class:`Backend` and sends the driver three kinds of events —
``progress``, ``result`` and ``error`` — and the driver (:func:`.driver.run_grid`) is the
only process that writes the results store. Workers run
:func:`ood_suite.evaluator.runner.run_job` on a job's ``to_dict()``, so nothing but plain
data crosses process boundaries.

- ``local`` with ``workers >= 1``: one fresh ``spawn`` process per job (a crash or a
  segfault fails that job only; the child gets SIGKILL if the driver dies, so a killed
  evaluator leaves nothing running). ``workers == 0`` runs jobs in the driver (debugging).
- ``ray``: one ``@ray.remote`` task per job, asking for one CPU per env process of the job
  (``num_envs``), and a ``ray.wait`` loop; ``ray.init`` gets
  ``address="local"`` unless an address is given (a stale cluster file otherwise makes
  it fail) and the dashboard off. Ray is the optional extra ``ood-suite[ray]``. Note:
  Ray 2.61 maps a requested node address of 127.0.0.1 to the machine's address and its
  GCS / raylet gRPC servers listen on every interface; ray.init offers no way to confine
  them to loopback, so on an untrusted network firewall the ports (or run ``ray start``
  yourself and pass ``--ray-address``). On a cluster of several nodes every node must see
  ``--runs-dir`` at the same absolute path (a shared filesystem): tasks write checkpoints,
  logs and the stage cache there, and a retried job resumes from whichever node runs it;
  the results store is written by the driver only.

GPUs (``--gpus-per-job G``): a torch agent's ``device="auto"`` takes whatever GPU its
process sees, so the backends decide what each job sees through ``CUDA_VISIBLE_DEVICES``.

- ``local``: every worker sees one GPU of those visible to the driver, round-robin (the
  least loaded first), as ``cuda:0``; more workers than GPUs share them. ``G = 0`` hides
  every GPU (CPU jobs). With no GPU visible nothing is set.
- ``ray``: each task asks for ``num_gpus=G`` (fractional: 0.5 puts two jobs on a GPU) and
  Ray sets its ``CUDA_VISIBLE_DEVICES``; at most ⌊GPUs of the cluster / G⌋ jobs run at
  once. Unset, G is 1 on a cluster with GPUs and 0 on one without (Ray then hides every
  GPU from the task: a task asking for none sees none).
"""
from __future__ import annotations

import collections
import multiprocessing as mp
import os
import queue as queue_mod
import signal
import traceback
from typing import Any, Callable, Protocol, runtime_checkable

from ood_suite.evaluator import PROCESS_ENV, set_process_env
# run_grid and WORKER_DIED lived here before the driver had a module of its own
from ood_suite.evaluator.driver import WORKER_DIED, run_grid  # noqa: F401
from ood_suite.evaluator.protocols import Job
from ood_suite.evaluator.runner import RunOptions, run_job
from ood_suite.evaluator.stopping import install_stop_signal

#: what poll returns: (kind, job key, payload); kind "progress" (payload: the runner's
#: progress dict), "result" (the job's result) or "error" (a traceback or why it died)
Event = tuple[str, str, Any]
ProgressCallback = Callable[[str, dict], None]


@runtime_checkable
class Backend(Protocol):
    """Where run_grid's jobs run. Jobs cross as ``Job.to_dict()`` under their key string."""

    #: how many jobs it runs at once (run_grid submits no more)
    capacity: int

    def submit(self, key: str, job: dict) -> None:
        """Start the job (or queue it: InlineBackend runs it in the next poll)."""

    def poll(self, timeout: float) -> list[Event]:
        """The events since the last poll, waiting up to ``timeout`` s for the first."""

    def report_progress_to(self, callback: ProgressCallback) -> None:
        """A backend whose poll blocks while a job runs calls ``callback(key, progress)``
        meanwhile; the others return progress events from poll and ignore it."""

    def stop(self) -> None:
        """SIGTERM reached the driver: ask the running jobs to checkpoint and stop."""

    def shutdown(self, abort: bool = False) -> None:
        """Release the workers; ``abort``: kill the running jobs first."""


class BackendError(RuntimeError):
    """A backend cannot start (the CLI turns it into exit code 2)."""


def _die_with_parent(parent_pid: int) -> None:
    """Linux: SIGKILL this process when the driver dies (no orphaned jobs writing on)."""
    try:
        import ctypes
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except Exception:
        pass
    if os.getppid() != parent_pid:  # the driver died before prctl took effect
        os._exit(1)


def _options(opts: dict, progress: Callable | None) -> RunOptions:
    return RunOptions(progress=progress, **opts)


def visible_gpus() -> list[str]:
    """The GPUs this process may hand out: ``CUDA_VISIBLE_DEVICES`` if set (its entries,
    indices or UUIDs), else every GPU torch counts (without initialising CUDA)."""
    env = os.environ.get("CUDA_VISIBLE_DEVICES")
    if env is not None:
        return [d.strip() for d in env.split(",") if d.strip() and d.strip() != "-1"]
    try:
        import torch
    except ImportError:
        return []
    return [str(i) for i in range(torch.cuda.device_count())]


def _gpu_check(gpus_per_job: float | None) -> None:
    if gpus_per_job is not None and gpus_per_job < 0:
        raise BackendError(f"--gpus-per-job {gpus_per_job}: must be >= 0")


def _local_worker(job: dict, opts: dict, events, parent_pid: int) -> None:
    _die_with_parent(parent_pid)
    install_stop_signal()     # SIGTERM: checkpoint at the next episode boundary, then stop
    set_process_env()
    key = _key_of(job)
    try:
        res = run_job(job, _options(opts, lambda d: events.put(("progress", key, d))))
        events.put(("result", key, res))
    except BaseException:
        events.put(("error", key, traceback.format_exc()))


def _key_of(job: dict) -> str:
    return Job.from_dict(job).key_str


class InlineBackend:
    """Runs each job in the driver process, one at a time (``--workers 0``)."""

    capacity = 1

    def __init__(self, opts: dict):
        self.opts = opts
        self.on_progress: ProgressCallback | None = None
        self.todo: collections.deque = collections.deque()

    def submit(self, key: str, job: dict) -> None:
        self.todo.append((key, job))

    def poll(self, timeout: float) -> list[tuple[str, str, Any]]:
        if not self.todo:
            return []
        key, job = self.todo.popleft()
        out: list = []
        try:
            res = run_job(job, _options(self.opts, lambda d: self._live(key, d)))
            out.append(("result", key, res))
        except Exception:
            out.append(("error", key, traceback.format_exc()))
        return out

    def _live(self, key: str, d: dict) -> None:
        if self.on_progress is not None:
            self.on_progress(key, d)

    def report_progress_to(self, callback: ProgressCallback) -> None:
        self.on_progress = callback    # poll runs the whole job: progress cannot wait

    def stop(self) -> None:
        pass    # the job runs in this process: SIGTERM has set its STOP already

    def shutdown(self, abort: bool = False) -> None:
        pass


class LocalBackend:
    """A pool of ``workers`` concurrent ``spawn`` processes, one per job; each sees one
    GPU of the driver's, round-robin (see the module docstring)."""

    def __init__(self, workers: int, opts: dict, gpus_per_job: float | None = None):
        _gpu_check(gpus_per_job)
        self.capacity = max(1, int(workers))
        self.opts = opts
        self.ctx = mp.get_context("spawn")
        self.events = self.ctx.Queue()
        self.procs: dict[str, mp.process.BaseProcess] = {}
        self.resolved: set[str] = set()
        self.gpus = [] if gpus_per_job == 0 else visible_gpus()
        self.hide_gpus = gpus_per_job == 0
        self.gpu_of: dict[str, str] = {}

    def _next_gpu(self) -> str | None:
        if not self.gpus:
            return "" if self.hide_gpus else None
        load = collections.Counter(self.gpu_of[k] for k in self.procs if k in self.gpu_of)
        return min(self.gpus, key=lambda g: (load[g], self.gpus.index(g)))

    def submit(self, key: str, job: dict) -> None:
        set_process_env()  # the spawned child inherits the environment before importing torch
        gpu = self._next_gpu()
        p = self.ctx.Process(target=_local_worker, args=(job, self.opts, self.events, os.getpid()),
                             name=f"ood-eval-job-{key[:8]}", daemon=False)
        saved = os.environ.get("CUDA_VISIBLE_DEVICES")
        try:
            if gpu is not None:       # a spawned child copies the environment at start
                os.environ["CUDA_VISIBLE_DEVICES"] = gpu
                self.gpu_of[key] = gpu
            p.start()
        finally:
            if saved is None:
                os.environ.pop("CUDA_VISIBLE_DEVICES", None)
            else:
                os.environ["CUDA_VISIBLE_DEVICES"] = saved
        self.procs[key] = p
        self.resolved.discard(key)      # a job started again (retry) is live again

    def _drain(self, out: list, timeout: float) -> None:
        try:
            ev = self.events.get(timeout=timeout)
        except queue_mod.Empty:
            return
        out.append(ev)
        while True:
            try:
                out.append(self.events.get_nowait())
            except queue_mod.Empty:
                return

    def poll(self, timeout: float) -> list[tuple[str, str, Any]]:
        out: list = []
        self._drain(out, timeout)
        for kind, key, _ in out:
            if kind in ("result", "error"):
                self.resolved.add(key)
        for key, p in list(self.procs.items()):
            if key in self.resolved:
                p.join(timeout=30)
                del self.procs[key]
            elif not p.is_alive():
                p.join()
                more: list = []
                self._drain(more, 1.0)  # a result may still be in the pipe
                out.extend(more)
                if not any(k == key and kind in ("result", "error") for kind, k, _ in more):
                    code = p.exitcode
                    why = (f"signal {signal.Signals(-code).name}" if code and code < 0
                           else f"exit code {code}")
                    out.append(("error", key, f"{WORKER_DIED} ({why}) without a result"))
                self.resolved.add(key)
                del self.procs[key]
        for key in list(self.gpu_of):
            if key not in self.procs:
                del self.gpu_of[key]
        return out

    def report_progress_to(self, callback: ProgressCallback) -> None:
        pass    # progress comes back as events of poll

    def stop(self) -> None:
        """Ask every running job to checkpoint and stop (SIGTERM to its worker)."""
        for p in self.procs.values():
            if p.is_alive() and p.pid is not None:
                try:
                    os.kill(p.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass

    def shutdown(self, abort: bool = False) -> None:
        for p in self.procs.values():
            if abort and p.is_alive():
                p.kill()
            p.join(timeout=10)
        self.procs.clear()


def _ray_job(job: dict, opts: dict, progress_queue) -> dict:
    set_process_env()
    key = _key_of(job)

    def progress(d: dict) -> None:
        try:
            progress_queue.put_nowait((key, d))
        except Exception:
            pass
    try:
        return {"result": run_job(job, _options(opts, progress))}
    except BaseException:
        return {"error": traceback.format_exc()}


#: Ray errors of a task whose process (or node) died under it, not of the job's code:
#: a native crash, Ray's memory monitor, a lost node, or its lost result
_RAY_WORKER_DIED = {"WorkerCrashedError", "NodeDiedError", "LocalRayletDiedError",
                    "OutOfMemoryError", "ObjectLostError"}


def ray_task_error(e: BaseException) -> str:
    """The error text of a Ray task whose ``ray.get`` raised: a dead worker reads like one
    of the local backend (``WORKER_DIED ...``), so run_grid retries it from its checkpoint."""
    if _RAY_WORKER_DIED & {c.__name__ for c in type(e).__mro__}:
        why = " ".join(str(e).split())  # one line, like the local backend's
        return f"{WORKER_DIED} (Ray {type(e).__name__}: {why}) without a result"
    return f"Ray task failed: {type(e).__name__}: {e}"


class RayBackend:
    """One Ray task per job; the driver waits with ``ray.wait`` and writes the results."""

    gpus_per_job: float = 0.0   # __init__ sets it; the default serves a backend built
                                # without __init__ (the tests' fake Ray)

    def __init__(self, workers: int, address: str | None, opts: dict,
                 gpus_per_job: float | None = None):
        _gpu_check(gpus_per_job)
        try:
            import ray
            from ray.util.queue import Queue
        except ImportError:
            raise BackendError("--backend ray needs Ray: pip install 'ood-suite[ray]'") from None
        self.ray = ray
        # a task may run in another working directory (or on another node)
        self.opts = dict(opts, runs_dir=os.path.abspath(opts.get("runs_dir", "runs")))
        set_process_env()
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": True,
                                  "runtime_env": {"env_vars": {
                                      "MUJOCO_GL": os.environ["MUJOCO_GL"], **PROCESS_ENV}}}
        if address:
            kwargs["address"] = address
        else:
            kwargs.update(address="local", num_cpus=max(1, int(workers or os.cpu_count() or 1)))
        self.started = not ray.is_initialized()
        if self.started:
            try:
                ray.init(**kwargs)
            except Exception as e:
                raise BackendError(f"ray.init failed: {type(e).__name__}: {e}") from None
        total = int(ray.cluster_resources().get("CPU", 1))
        self.capacity = max(1, int(workers) if workers else total)
        cluster_gpus = float(ray.cluster_resources().get("GPU", 0))
        self.gpus_per_job = (float(gpus_per_job) if gpus_per_job is not None
                             else (1.0 if cluster_gpus > 0 else 0.0))
        if self.gpus_per_job > 0:
            if self.gpus_per_job > cluster_gpus:
                raise BackendError(f"--gpus-per-job {self.gpus_per_job:g}, but the Ray "
                                   f"cluster has {cluster_gpus:g} GPU(s)")
            if self.gpus_per_job > 1 and not self.gpus_per_job.is_integer():
                raise BackendError("--gpus-per-job above 1 must be a whole number (Ray)")
            self.capacity = min(self.capacity, int(cluster_gpus / self.gpus_per_job + 1e-9))
        # a task never asks for more CPUs than one node has: Ray would never schedule it
        self.node_cpus = max([int(n.get("Resources", {}).get("CPU", 0))
                              for n in ray.nodes() if n.get("Alive")] or [total]) or 1
        self.progress = Queue(actor_options={"num_cpus": 0})
        # no Ray retries: run_grid retries a crashed worker itself (--retries), see poll
        self.remote = ray.remote(num_cpus=1, max_retries=0)(_ray_job)
        self.refs: dict[Any, str] = {}

    def task_cpus(self, job: dict) -> int:
        """A job steps ``num_envs`` env processes at once: one CPU each."""
        return min(max(1, int(job["config"].get("num_envs", 1))), self.node_cpus)

    def submit(self, key: str, job: dict) -> None:
        gpus = self.gpus_per_job
        task = (self.remote.options(num_cpus=self.task_cpus(job), num_gpus=gpus) if gpus
                else self.remote.options(num_cpus=self.task_cpus(job)))
        self.refs[task.remote(job, self.opts, self.progress)] = key

    def poll(self, timeout: float) -> list[tuple[str, str, Any]]:
        out: list = []
        if self.refs:
            ready, _ = self.ray.wait(list(self.refs), num_returns=1, timeout=timeout)
            ready += self.ray.wait([r for r in self.refs if r not in ready],
                                   num_returns=len(self.refs) - len(ready), timeout=0)[0] \
                if len(self.refs) > len(ready) else []
        else:
            ready = []
        try:
            while True:
                key, d = self.progress.get_nowait()
                out.append(("progress", key, d))
        except Exception:
            pass
        for ref in ready:
            key = self.refs.pop(ref)
            try:
                res = self.ray.get(ref)
            except Exception as e:  # worker crashed, task cancelled, ...
                out.append(("error", key, ray_task_error(e)))
                continue
            if "error" in res:
                out.append(("error", key, res["error"]))
            else:
                out.append(("result", key, res["result"]))
        return out

    def report_progress_to(self, callback: ProgressCallback) -> None:
        pass    # progress comes back through a Ray queue, as events of poll

    def stop(self) -> None:
        pass    # tasks are not signalled: run_grid starts no new one and waits for these

    def shutdown(self, abort: bool = False) -> None:
        if abort:
            for ref in self.refs:
                try:
                    self.ray.cancel(ref, force=True)
                except Exception:
                    pass
        if self.started:
            self.ray.shutdown()


#: concurrent jobs when none are asked for (ood-eval and the leaderboard): local one
#: process; ray 0, i.e. all the cluster's CPUs
DEFAULT_WORKERS = {"local": 1, "ray": 0}


def make_backend(name: str, workers: int | None, address: str | None, opts: dict,
                 gpus_per_job: float | None = None) -> Backend:
    if workers is None:
        workers = DEFAULT_WORKERS.get(name, 0)
    if name == "local":
        if int(workers) == 0:     # in the driver: it sees what the driver sees
            _gpu_check(gpus_per_job)
            return InlineBackend(opts)
        return LocalBackend(workers, opts, gpus_per_job)
    if name == "ray":
        return RayBackend(workers, address, opts, gpus_per_job)
    raise BackendError(f"unknown backend {name!r}; available: local, ray")
