"""What `dpn experiment` runs: its configuration, the SAC runs it plans, and a pool of subprocesses.

Every stage's work is a subprocess (`dpn collect`, `dpn train`, `dpn serve`, one SAC run each), so
independent jobs run in parallel on separate cores with one torch thread each, a crash stays in its
own log, and an interrupted experiment leaves per-run files that the next invocation checks.
"""

from __future__ import annotations

import dataclasses
import heapq
import json
import math
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, NamedTuple

from clients.sac_options import SacOptions

ORACLE = "oracle"
DONE = "done.json"
SPEC = "spec.json"
PROGRESS = "progress.txt"

# Dataset defaults per preset (episodes, image side): tiny for tests, cpu for what trains on 2 cores in
# minutes (the trainer's measurements use 1500 episodes at 48 px), paper for the paper's appendix.
PRESET_DATA: dict[str, tuple[int | None, int]] = {"tiny": (16, 32), "cpu": (1500, 48), "paper": (None, 64)}


class UsageError(Exception):
    """Bad input to `dpn experiment`: printed as one line naming the option, exit code 2."""


@dataclass(frozen=True)
class ExperimentConfig(SacOptions):
    """Collect, train every method, serve them, run SAC on the served rewards and report true distances."""

    # learning_starts, train_freq, gradient_steps, eval_every, eval_episodes: SacOptions', the same for
    # every method (each env's defaults: dpn/experiment_defaults.py).

    env: str = "reacher"
    """Environment name (as `dpn collect --env` and `dpn rl --env` take it)."""
    methods: str = "dpn,inverse,vae,pixel"
    """Comma-separated metrics to train, serve and run SAC on (dpn, inverse, vae, pixel)."""
    oracle: bool = True
    """Add the `oracle` row: SAC on the env's own true-distance reward, the ceiling for every metric."""
    tasks: str = "0,1,2"
    """Comma-separated fixed task indices; each task's goal image is registered on the service."""
    seeds: str = "0,1,2"
    """Comma-separated SAC seeds, run for every task and method."""
    preset: Literal["tiny", "cpu", "paper"] = "cpu"
    """Training preset of `dpn train` (and the dataset size unless --episodes/--size are given)."""
    train_steps: int | None = None
    """Optimiser steps per trained method (default: the preset's)."""
    train_seed: int = 0
    """Seed of every `dpn train`."""
    data: Path | None = None
    """Use this existing dataset instead of collecting one under <out>/data."""
    episodes: int | None = None
    """Random-interaction episodes to collect (default: tiny 16, cpu 1500, paper the env's default)."""
    size: int | None = None
    """Image side of the collected frames (default: tiny 32, cpu 48, paper 64)."""
    length: int | None = None
    """Random actions per collected episode (default: the env's)."""
    data_seed: int = 0
    """Seed of the collected dataset."""
    rl_steps: int = 20_000
    """Env steps of every SAC run."""
    transport: Literal["zenoh", "http"] = "zenoh"
    """How SAC runs get their rewards from the service."""
    reward_transform: Literal["paper", "neg-distance"] | None = None
    """SAC's reward for every learned metric: each model's served one (default), or ask for 'paper'
    (-exp(distance)) or 'neg-distance' (-distance); the oracle keeps the env's reward."""
    jobs: int = 0
    """Parallel subprocesses (training and SAC runs), one torch thread each (0: the number of cores)."""
    progress_every_s: float = 30.0
    """Seconds between progress lines (runs done, running, ETA)."""
    out: Path = Path("runs/experiment")
    """Output folder: data/, models/, train/, service/, runs/, results.md, results.json, plots."""


def parse_list(text: str, option: str, cast: Callable[[str], Any] = str) -> list[Any]:
    items = [item.strip() for item in text.split(",") if item.strip()]
    if not items:
        raise UsageError(f"{option}: give at least one comma-separated value, got {text!r}")
    try:
        values = [cast(item) for item in items]
    except ValueError as exc:
        raise UsageError(f"{option}: {text!r} is not a comma-separated list of {cast.__name__}") from exc
    if len(set(values)) != len(values):
        raise UsageError(f"{option}: {text!r} repeats a value")
    return values


class ExperimentPlan(NamedTuple):
    """An ExperimentConfig's lists parsed and its defaults resolved: what the stages iterate over."""

    methods: list[str]  # learned metrics to train and serve
    tasks: list[int]
    seeds: list[int]
    rows: list[str]  # methods plus "oracle": the rows of the results table
    episodes: int | None
    size: int
    jobs: int


def make_plan(cfg: ExperimentConfig) -> ExperimentPlan:
    methods = parse_list(cfg.methods, "--methods")
    from trainer.config import METHOD_NAMES  # the trainer's: one spelling of the method names

    unknown = [m for m in methods if m not in METHOD_NAMES]
    if unknown:
        raise UsageError(f"--methods: unknown {unknown} (choose from {', '.join(METHOD_NAMES)})")
    tasks = parse_list(cfg.tasks, "--tasks", int)
    seeds = parse_list(cfg.seeds, "--seeds", int)
    if any(t < 0 for t in tasks):
        raise UsageError(f"--tasks: task indices are >= 0, got {tasks}")
    if cfg.rl_steps < 1:
        raise UsageError(f"--rl-steps: must be >= 1, got {cfg.rl_steps}")
    if cfg.jobs < 0:
        raise UsageError(f"--jobs: must be >= 0, got {cfg.jobs}")
    try:
        cfg.check()  # dpn rl's (and SB3's) rules for the SAC options
    except ValueError as exc:
        raise UsageError(str(exc)) from exc
    if cfg.train_steps is not None and cfg.train_steps < 1:
        raise UsageError(f"--train-steps: must be >= 1, got {cfg.train_steps}")
    if cfg.data is not None and not cfg.data.is_dir():
        raise UsageError(f"--data: {cfg.data} is not a dataset folder")
    default_episodes, default_size = PRESET_DATA[cfg.preset]
    jobs = cfg.jobs or os.cpu_count() or 1
    rows = [*methods, ORACLE] if cfg.oracle else list(methods)
    return ExperimentPlan(
        methods, tasks, seeds, rows, cfg.episodes or default_episodes, cfg.size or default_size, jobs
    )


class Run(NamedTuple):
    """One SAC run: a row of the table (a method or the oracle) on one task with one seed."""

    method: str
    task: int
    seed: int

    @property
    def key(self) -> str:
        return f"{self.method}/task{self.task}/seed{self.seed}"

    def folder(self, out: Path) -> Path:
        return out / "runs" / self.method / f"task{self.task}" / f"seed{self.seed}"


def planned_runs(plan: ExperimentPlan) -> list[Run]:
    """Seeds outermost, methods innermost: partial results compare every method on the same runs."""
    return [Run(m, t, s) for s in plan.seeds for t in plan.tasks for m in plan.rows]


def write_json(path: Path, value: Any) -> None:
    """Write JSON atomically, so an interrupted experiment never leaves half a file behind."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(value, indent=2, allow_nan=False) + "\n")
    os.replace(tmp, path)


def last_csv_value(path: Path, column: str) -> float:
    """The `column` of the last row of a CSV that is being appended to (0 when there is none yet)."""
    try:
        lines = path.read_text().splitlines()
    except OSError:
        return 0.0
    if len(lines) < 2:
        return 0.0
    header = lines[0].split(",")
    for line in reversed(lines[1:]):
        cells = line.split(",")
        if len(cells) == len(header):
            try:
                return float(cells[header.index(column)])
            except ValueError:
                return 0.0
    return 0.0


def read_progress(path: Path) -> float:
    """Env steps a running SAC run has done, from the file its Progress callback rewrites."""
    try:
        return float(path.read_text())
    except (OSError, ValueError):
        return 0.0


def child_env() -> dict[str, str]:
    """Environment of every subprocess: one BLAS/OpenMP thread, since each owns at most one core."""
    env = dict(os.environ)
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    return env


def dpn_command(*args: str) -> list[str]:
    return [sys.executable, "-m", "dpn", *args]


@dataclass
class Job:
    """One subprocess of a stage; `progress` says how many of its `total` units (steps) are done.

    `progress` is None for a job that reports none (`dpn collect`): the status line then shows its name
    alone rather than a 0/total that never moves. `kind` groups jobs that go at one pace (a SAC run's
    method), so a waiting job's duration is guessed from its own kind's, not from a quicker kind's.
    """

    name: str
    command: list[str]
    log: Path
    total: float
    progress: Callable[[], float] | None
    kind: str = ""
    started: float = 0.0
    seconds: float = 0.0
    returncode: int | None = None
    process: subprocess.Popen[bytes] | None = dataclasses.field(default=None, repr=False)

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
    """Runs jobs `width` at a time and prints which started, which ended and the stage's ETA."""

    def __init__(self, stage: str, width: int, progress_every_s: float, say: Callable[[str], None] = print):
        self.stage, self.width, self.every, self.say = stage, max(1, width), progress_every_s, say

    def run(self, jobs: Sequence[Job], on_done: Callable[[Job], str] | None = None) -> list[Job]:
        """Run every job; returns them with return codes. On Ctrl-C the running ones are terminated."""
        waiting, running, finished = list(jobs), [], []  # type: ignore[var-annotated]
        started = time.monotonic()
        last_report = started
        try:
            while waiting or running:
                while waiting and len(running) < self.width:
                    job = waiting.pop(0)
                    job.log.parent.mkdir(parents=True, exist_ok=True)
                    with open(job.log, "ab") as log:
                        job.process = subprocess.Popen(
                            job.command, stdout=log, stderr=subprocess.STDOUT, env=child_env()
                        )
                    job.started = time.monotonic()
                    running.append(job)
                    self.say(f"[{self.stage}] start {job.name} (log: {job.log})")
                time.sleep(0.2)
                for job in [j for j in running if j.process is not None and j.process.poll() is not None]:
                    assert job.process is not None
                    job.returncode, job.seconds = job.process.returncode, time.monotonic() - job.started
                    running.remove(job)
                    finished.append(job)
                    note = on_done(job) if (on_done and job.returncode == 0) else ""
                    status = (
                        "done" if job.returncode == 0 else f"FAILED (exit {job.returncode}; see {job.log})"
                    )
                    self.say(
                        f"[{self.stage}] {status} {job.name} in {_duration(job.seconds)} {note}".rstrip()
                        + f" ({len(finished)}/{len(jobs)})"
                    )
                now = time.monotonic()
                if running and now - last_report >= self.every:
                    last_report = now
                    self.say(self._status(finished, running, waiting, now, now - started))
        except BaseException:
            for job in running:
                if job.process is not None and job.process.poll() is None:
                    job.process.terminate()
            for job in running:
                if job.process is not None:
                    try:
                        job.process.wait(timeout=10)
                    except subprocess.TimeoutExpired:
                        job.process.kill()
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
