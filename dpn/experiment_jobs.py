"""The job pool of `dpn experiment`: runs a stage's subprocesses and prints their progress and ETA.

`JobPool` runs them on this machine; dpn/experiment_ray.py's subclass runs the same commands as Ray
tasks. Both keep the logs and progress files where the local pool would, so the stages around them
(done.json, the result layout, the tables) do not depend on where a job ran.
"""

from __future__ import annotations

import dataclasses
import heapq
import math
import os
import statistics
import subprocess
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple


def child_env() -> dict[str, str]:
    """Environment of every subprocess: one BLAS/OpenMP thread, since each owns at most one core."""
    env = dict(os.environ)
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    return env


@dataclass
class Job:
    """One subprocess of a stage; `progress` says how many of its `total` units (steps) are done.

    `progress` is None for a job that reports none (`dpn collect`): the status line then shows its name
    alone rather than a 0/total that never moves. `kind` groups jobs that go at one pace (a SAC run's
    method), so a waiting job's duration is guessed from its own kind's, not from a quicker kind's.
    `cpus`, `gpus` and `before_retry` matter to a pool that places and retries jobs (the Ray backend).
    """

    name: str
    command: list[str]
    log: Path
    total: float
    progress: Callable[[], float] | None
    kind: str = ""
    cpus: float = 1.0
    gpus: float = 0.0
    before_retry: Callable[[], None] | None = dataclasses.field(default=None, repr=False)
    started: float = 0.0
    seconds: float = 0.0
    returncode: int | None = None
    attempts: int = 0
    where: str = ""  # the node that ran it, where the pool knows it
    process: subprocess.Popen[bytes] | None = dataclasses.field(default=None, repr=False)
    handle: Any = dataclasses.field(default=None, repr=False)  # a pool's own reference to the running job

    def __post_init__(self) -> None:
        self.kind = self.kind or self.name

    def done_units(self) -> float | None:
        return None if self.progress is None else min(max(self.progress(), 0.0), self.total)


class JobState(NamedTuple):
    """A job as the ETA sees it: plain numbers, so the estimate is tested without processes or sleeps."""

    kind: str
    total: float
    progress: float  # units done
    elapsed: float | None  # seconds since it started (its whole run once finished); None: still waiting
    finished: bool = False


def stage_eta(jobs: Sequence[JobState], width: int) -> float:
    """Seconds until the stage's last job ends, or inf while nothing has been measured to go on.

    Jobs of one stage go at very different paces (the pixel baseline "trains" at once beside dpn; an
    oracle SAC run makes no service calls), so one stage-wide rate lets the quick jobs promise the slow
    ones' time away. A running job is extrapolated at its own pace, a waiting one at the median pace of
    its kind (else of every measured job), and the work left is list-scheduled on `width` slots the way
    JobPool starts it: running jobs first, then the waiting ones in order, each on the first free slot.
    """
    paces: dict[str, list[float]] = {}
    for job in jobs:
        if job.elapsed is not None and job.progress > 0:
            paces.setdefault(job.kind, []).append(job.elapsed / job.progress)
    measured = [p for kind in paces.values() for p in kind]
    fallback = statistics.median(measured) if measured else math.inf

    def seconds(units: float, pace: float) -> float:
        return 0.0 if units <= 0 else units * pace  # 0 * inf is nan: nothing left costs 0 at any pace

    slots: list[float] = []
    waiting: list[float] = []
    for job in jobs:
        if job.finished:
            continue
        pace = statistics.median(paces[job.kind]) if job.kind in paces else fallback
        if job.elapsed is None:
            waiting.append(seconds(job.total, pace))
        else:
            own = job.elapsed / job.progress if job.progress > 0 else pace
            slots.append(seconds(job.total - job.progress, own))
    slots += [0.0] * (max(1, width) - len(slots))
    heapq.heapify(slots)
    for duration in waiting:
        heapq.heappush(slots, heapq.heappop(slots) + duration)
    return max(slots)


def _duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    seconds = round(seconds)  # to the nearest: 125.99999 s of float pace reads 2m06s, not 2m05s
    return (
        f"{seconds // 3600}h{seconds % 3600 // 60:02d}m"
        if seconds >= 3600
        else f"{seconds // 60}m{seconds % 60:02d}s"
    )


class JobPool:
    """Runs jobs `width` at a time and prints which started, which ended and the stage's ETA.

    A job that fails is run again up to `retries` times (0 here: `dpn experiment` reruns it), then
    reported. Subclasses place jobs elsewhere by overriding `launch`, `poll` and `stop`."""

    def __init__(
        self,
        stage: str,
        width: int,
        progress_every_s: float,
        say: Callable[[str], None] = print,
        retries: int = 0,
    ):
        self.stage, self.width, self.every, self.say = stage, max(1, width), progress_every_s, say
        self.retries = retries

    def launch(self, job: Job) -> None:
        """Start `job` (its log is opened for appending)."""
        job.log.parent.mkdir(parents=True, exist_ok=True)
        with open(job.log, "ab") as log:
            job.process = subprocess.Popen(job.command, stdout=log, stderr=subprocess.STDOUT, env=child_env())

    def poll(self, job: Job) -> int | None:
        """The exit code of a job that ended (setting `job.seconds` if the pool measured it), else None."""
        assert job.process is not None
        return job.process.poll()

    def stop(self, running: Sequence[Job]) -> None:
        """Stop the running jobs (Ctrl-C, SIGTERM or an error), waiting for them to end."""
        for job in running:
            if job.process is not None and job.process.poll() is None:
                job.process.terminate()
        for job in running:
            if job.process is not None:
                try:
                    job.process.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    job.process.kill()

    def run(self, jobs: Sequence[Job], on_done: Callable[[Job], str] | None = None) -> list[Job]:
        """Run every job; returns them with return codes. On Ctrl-C the running ones are stopped."""
        waiting, running, finished = list(jobs), [], []  # type: ignore[var-annotated]
        started = time.monotonic()
        last_report = started
        try:
            while waiting or running:
                while waiting and len(running) < self.width:
                    job = waiting.pop(0)
                    job.attempts += 1
                    job.started, job.seconds = time.monotonic(), 0.0
                    self.launch(job)
                    running.append(job)
                    again = f" (attempt {job.attempts} of {self.retries + 1})" if job.attempts > 1 else ""
                    self.say(f"[{self.stage}] start {job.name}{again} (log: {job.log})")
                time.sleep(0.2)
                for job in list(running):
                    code = self.poll(job)
                    if code is None:
                        continue
                    job.returncode = code
                    job.seconds = job.seconds or time.monotonic() - job.started
                    running.remove(job)
                    on = f" on {job.where}" if job.where else ""
                    if code != 0 and job.attempts <= self.retries:
                        self.say(
                            f"[{self.stage}] failed {job.name}{on} (exit {code}; see {job.log}); "
                            f"retrying ({job.attempts} of {self.retries + 1} attempts made)"
                        )
                        if job.before_retry is not None:
                            job.before_retry()
                        waiting.insert(0, job)
                        continue
                    finished.append(job)
                    note = on_done(job) if (on_done and code == 0) else ""
                    status = "done" if code == 0 else f"FAILED (exit {code}; see {job.log})"
                    self.say(
                        f"[{self.stage}] {status} {job.name}{on} in {_duration(job.seconds)} {note}".rstrip()
                        + f" ({len(finished)}/{len(jobs)})"
                    )
                now = time.monotonic()
                if running and now - last_report >= self.every:
                    last_report = now
                    self.say(self._status(finished, running, waiting, now, now - started))
        except BaseException:
            self.stop(running)
            raise
        return finished

    def _status(
        self, finished: list[Job], running: list[Job], waiting: list[Job], now: float, elapsed: float
    ) -> str:
        states, parts = [], []
        for job in finished:
            # A job that ended well did all its units, whatever its last progress report said.
            did = job.total if job.returncode == 0 else (job.done_units() or 0.0)
            states.append(JobState(job.kind, job.total, did, job.seconds, finished=True))
        for job in running:
            units = job.done_units()  # read once: the line and the estimate see the same number
            states.append(JobState(job.kind, job.total, units or 0.0, now - job.started))
            parts.append(job.name if units is None else f"{job.name} {units:.0f}/{job.total:.0f}")
        states += [JobState(job.kind, job.total, 0.0, None) for job in waiting]
        eta = stage_eta(states, self.width)
        return (
            f"[{self.stage}] {len(finished)} done, {len(running)} running ({', '.join(parts)}), "
            f"{len(waiting)} waiting; elapsed {_duration(elapsed)}, ETA {_duration(eta)}"
        )
