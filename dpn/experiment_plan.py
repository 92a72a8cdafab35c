"""What `dpn experiment` runs: its configuration and the SAC runs it plans (the pool: experiment_jobs).

Every stage's work is a subprocess (`dpn collect`, `dpn train`, `dpn serve`, one SAC run each), so
independent jobs run in parallel on separate cores with one torch thread each, a crash stays in its
own log, and an interrupted experiment leaves per-run files that the next invocation checks.
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, NamedTuple

from clients.sac_options import SacOptions

# The pool lived here first: importers of these names from this module keep working.
from dpn.experiment_jobs import Job, JobPool, JobState, _duration, child_env, stage_eta  # noqa: F401

ORACLE = "oracle"
DONE = "done.json"
SPEC = "spec.json"
PROGRESS = "progress.txt"

# Dataset defaults per preset (episodes, image side): tiny for tests, cpu for what trains on 2 cores in
# minutes (the trainer's measurements use 1500 episodes at 48 px), paper for the paper's appendix.
PRESET_DATA: dict[str, tuple[int | None, int]] = {
    "tiny": (16, 32), "cpu": (1500, 48), "manipulation": (1500, 48), "paper": (None, 64),
}  # fmt: skip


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
    preset: Literal["tiny", "cpu", "manipulation", "paper"] = "cpu"
    """Training preset of `dpn train` (and the dataset size unless --episodes/--size are given); pusher and rope: manipulation."""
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
    backend: Literal["local", "ray"] = "local"
    """Where training and SAC runs go: subprocesses on this machine, or Ray tasks on a cluster
    (`pip install '.[ray]'`; docs/deploy.md, "Experiments on a Ray cluster")."""
    ray_address: str | None = None
    """With --backend ray: the cluster to join (`auto`: the one `ray start` runs here, or the head
    node's host:port); default: a private Ray instance on this machine, started and stopped with it."""
    retries: int = 2
    """With --backend ray: times a failed task (non-zero exit, or its worker or node lost) is run
    again before it is reported as failed (the local backend runs each job once: rerun to retry)."""
    train_gpus: float = 0.0
    """With --backend ray: GPUs each training task asks for (0: CPU; the trainer's device auto then
    sees the GPUs Ray assigns it)."""
    zenoh_router: str | None = None
    """A Zenoh router endpoint (e.g. tcp/10.0.0.5:7447) the service connects to and the SAC runs reach
    it through, from any node (with --transport zenoh); default: the service's loopback endpoint."""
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
    check_backend(cfg)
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


def check_backend(cfg: ExperimentConfig) -> None:
    """The backend's options: each named in its own error, before anything runs."""
    if cfg.retries < 0:
        raise UsageError(f"--retries: must be >= 0, got {cfg.retries}")
    if cfg.train_gpus < 0:
        raise UsageError(f"--train-gpus: must be >= 0, got {cfg.train_gpus}")
    if cfg.backend != "ray":
        for flag, value, default in [
            ("--ray-address", cfg.ray_address, None), ("--train-gpus", cfg.train_gpus, 0.0),
        ]:  # fmt: skip
            if value != default:
                raise UsageError(f"{flag}: only with --backend ray (got --backend {cfg.backend})")
    if cfg.zenoh_router is not None:
        if cfg.transport != "zenoh":
            raise UsageError(f"--zenoh-router: only with --transport zenoh (got {cfg.transport})")
        proto, _, where = cfg.zenoh_router.partition("/")
        if not proto or ":" not in where:
            raise UsageError(
                f"--zenoh-router: {cfg.zenoh_router!r} is not an endpoint like tcp/10.0.0.5:7447"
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


def dpn_command(*args: str) -> list[str]:
    return [sys.executable, "-m", "dpn", *args]
