"""`dpn experiment --backend ray`: the training and SAC jobs as Ray tasks on a cluster.

Each job is the command the local pool would run, started as a subprocess by a Ray task on whichever
node has its CPUs (and GPUs) free, writing its log and outputs under `--out`, which every node
mounts at the same path (docs/deploy.md, "Experiments on a Ray cluster"). Only the exit code, the
run time and the node's name come back through Ray's object store; everything the stages read
(done.json, train.csv, the model repository) is on that shared path, so skipping, resuming and the
report are the local backend's code. This module is the only one that imports ray.
"""

from __future__ import annotations

import ctypes
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import ray

from dpn.experiment_jobs import Job, JobPool, child_env
from dpn.experiment_plan import ExperimentConfig, UsageError

LOST = -1  # the exit code reported for a task whose worker or node was lost (no exit code came back)
NOT_SHARED = 2  # the exit code of a job whose folder its node does not see: --out is not shared
_PR_SET_PDEATHSIG = 1


try:  # looked up here, not in the forked child, where another thread may hold the loader's lock
    _prctl: Any = ctypes.CDLL(None).prctl
except (OSError, AttributeError):  # not Linux: the task's own cleanup still stops the run
    _prctl = None


def _die_with_worker() -> None:
    """In the child, before exec: be killed when the Ray worker dies (a force-cancel, a lost worker),
    so no run goes on unwatched, writing into a folder its retry also writes into."""
    if _prctl is not None:
        _prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)


def run_attempt(
    command: list[str], log: str, cwd: str, driver_python: str, attempt: int
) -> tuple[int, float, str, str]:
    """One attempt of a job, inside its Ray task: (exit code, seconds, node name, what went wrong
    before the command could run, for the driver to log)."""
    node, start = socket.gethostname(), time.monotonic()
    log_path = Path(log)
    if not log_path.parent.is_dir():  # the driver made it: this node does not see the driver's files
        problem = f"node {node} does not see {log_path.parent}: --out must be on a path every node mounts"
        return NOT_SHARED, 0.0, node, problem + " at the same place"
    if command and command[0] == driver_python:
        command = [sys.executable, *command[1:]]  # this node's interpreter, with dpn installed alike
    with open(log_path, "ab") as out:
        out.write(f"\n== attempt {attempt} on {node} (ray worker pid {os.getpid()}) ==\n".encode())
        out.flush()
        process = subprocess.Popen(
            command, stdout=out, stderr=subprocess.STDOUT, env=child_env(),
            cwd=cwd if os.path.isdir(cwd) else None, preexec_fn=_die_with_worker,
        )  # fmt: skip
    pid_file(log_path).write_text(str(process.pid))
    try:
        # Polled, not one blocking wait: Ray delivers a cancel as KeyboardInterrupt between bytecodes.
        while (code := process.poll()) is None:
            time.sleep(0.2)
    finally:  # ... so it lands here, and the run ends with its task
        if process.poll() is None:
            process.terminate()
            try:
                process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                process.kill()
    return code, time.monotonic() - start, node, ""


def pid_file(log: Path) -> Path:
    """Where a job's current subprocess writes its pid (beside its log, on the shared path)."""
    return log.with_name(log.name + ".pid")


_remote_attempt = ray.remote(max_retries=0)(run_attempt)


class RayJobPool(JobPool):
    """JobPool whose jobs run as Ray tasks: `width` in flight, each asking for its cpus and gpus.

    Retries are the pool's (a non-zero exit, or a lost worker or node, counts as one failed attempt),
    not Ray's: one bound for both, and each attempt is announced and logged."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.in_flight: set[Any] = set()  # the running tasks' ObjectRefs
        self.ready: set[Any] = set()
        self.checked = 0.0

    def launch(self, job: Job) -> None:
        job.log.parent.mkdir(parents=True, exist_ok=True)
        pid_file(job.log).unlink(missing_ok=True)
        task = _remote_attempt.options(num_cpus=job.cpus, num_gpus=job.gpus, name=job.name)
        job.handle = task.remote(job.command, str(job.log), os.getcwd(), sys.executable, job.attempts)
        self.in_flight.add(job.handle)

    def poll(self, job: Job) -> int | None:
        now = time.monotonic()
        if now - self.checked > 0.1:  # one ray.wait per round of the pool's loop, not one per task
            self.checked = now
            self.ready, _ = map(
                set, ray.wait(list(self.in_flight), num_returns=len(self.in_flight), timeout=0)
            )
        if job.handle not in self.ready:
            return None
        self.in_flight.discard(job.handle)
        try:
            code, seconds, job.where, problem = ray.get(job.handle)
        except ray.exceptions.RayError as exc:  # worker crashed, node died, task cancelled
            code, seconds, problem = LOST, 0.0, f"the Ray task was lost: {exc}"
        if problem:  # the worker could not write it into the log itself
            with open(job.log, "a") as log:
                log.write(f"\n== attempt {job.attempts}: {problem}\n")
        job.seconds = seconds
        return int(code)

    def stop(self, running: Sequence[Job]) -> None:
        # A plain cancel raises KeyboardInterrupt in the task, which stops its subprocess; force
        # (killing the worker, and with it the subprocess) only for tasks that did not end by then.
        handles = [job.handle for job in running if job.handle is not None]
        for handle in handles:
            ray.cancel(handle)
        _, left = ray.wait(handles, num_returns=len(handles), timeout=15) if handles else ([], [])
        for handle in left:
            ray.cancel(handle, force=True)


def pool(stage: str, cfg: ExperimentConfig, say: Any) -> RayJobPool:
    """The stage's pool on the connected cluster: --jobs tasks in flight, or as many as it has CPUs."""
    width = cfg.jobs or max(1, int(ray.cluster_resources().get("CPU", 1)))
    return RayJobPool(stage, width, cfg.progress_every_s, say, retries=cfg.retries)


@contextmanager
def connected(cfg: ExperimentConfig, say: Any) -> Iterator[None]:
    """Joined to the cluster (--ray-address) or to a private instance on this machine, for the block.

    A caller that is connected already (a test, a notebook) stays connected afterwards."""
    if ray.is_initialized():
        yield
        return
    # ray.init makes SIGTERM exit at once; the experiment's own handler (stop the tasks, say how to
    # resume, exit 130) is put back.
    in_main_thread = threading.current_thread() is threading.main_thread()
    on_sigterm = signal.getsignal(signal.SIGTERM) if in_main_thread else None
    try:
        _init(cfg)
    finally:
        if on_sigterm is not None:
            signal.signal(signal.SIGTERM, on_sigterm)
    try:
        check_reachable(cfg)
        resources = ray.cluster_resources()
        say(
            f"ray: {len(alive_nodes())} node(s), {resources.get('CPU', 0):g} CPUs, "
            f"{resources.get('GPU', 0):g} GPUs ({cfg.ray_address or 'a private instance on this machine'})"
        )
        yield
    finally:
        ray.shutdown()


def _check_listening(address: str) -> None:
    """A host:port address answers a TCP connect: ray.init waits on one that does not for many minutes."""
    host, _, port = address.rpartition(":")
    if "://" in address or not host or not port.isdigit():
        return  # `auto`, ray://...: Ray resolves those itself
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=10).close()
    except OSError as exc:
        raise UsageError(f"--ray-address: cannot join the Ray cluster at {address}: {exc}") from exc


def _init(cfg: ExperimentConfig) -> None:
    if cfg.ray_address is not None:
        _check_listening(cfg.ray_address)
        try:
            ray.init(address=cfg.ray_address, log_to_driver=False, configure_logging=False)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise UsageError(
                f"--ray-address: cannot join the Ray cluster at {cfg.ray_address}: {exc}"
            ) from exc
    else:
        # Nothing to report home from a throwaway instance (the user's setting wins if set).
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        # "local": always a new instance; without it ray.init joins one it finds (even one that
        # /tmp/ray says ran here earlier and is gone).
        ray.init(
            address="local", num_cpus=cfg.jobs or os.cpu_count() or 1, include_dashboard=False,
            log_to_driver=False, configure_logging=False,
        )  # fmt: skip


def alive_nodes() -> list[dict[str, Any]]:
    return [n for n in ray.nodes() if n.get("Alive")]


def check_reachable(cfg: ExperimentConfig) -> None:
    """On several nodes the runs reach the service only through a router: its endpoints are loopback."""
    nodes = len(alive_nodes())
    if nodes > 1 and cfg.zenoh_router is None:
        raise UsageError(
            f"--zenoh-router: the Ray cluster has {nodes} nodes, and SAC runs on the others reach the "
            "experiment's service only through a Zenoh router (with --transport zenoh)"
        )
