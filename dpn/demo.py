"""`dpn demo`: the whole job end to end on a small embedded configuration (`make demo`).

It is `dpn experiment` on reacher with two metrics (DPN and pixel distance), the `cpu` training
preset at a small budget, two tasks and one seed, and the oracle reference: collect -> train ->
serve on loopback -> SAC with rewards from the service over Zenoh -> the results table. Unlike
`dpn experiment`, whose default is the paper's reward, the demo trains SAC on -distance (see below). Sized to
finish in well under 20 minutes on 2 cores; every stage is skipped when its output is already
there, so an interrupted demo resumes where it stopped.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Literal

import tyro

from clients.sac_options import SacOptions
from dpn.experiment_defaults import command_line, defaults_for
from dpn.experiment_plan import ExperimentConfig


@dataclasses.dataclass(frozen=True)
class DemoConfig(SacOptions):
    """Run a small reacher experiment end to end (DPN vs pixel distance) and print its table."""

    # The SAC options (learning_starts, ..., eval_every: SacOptions') are reacher's experiment defaults.

    out: Path = Path("demo")
    """Folder for everything the demo writes (dataset, models, service, runs, results)."""
    methods: str = "dpn,pixel"
    """Comma-separated metrics (dpn, inverse, vae, pixel)."""
    tasks: str = "0,3"
    """Comma-separated reacher tasks."""
    seeds: str = "0"
    """Comma-separated SAC seeds."""
    # 1,500 episodes and 3,000 steps: with 500 episodes the elbow was still at 0.83 of its floor
    # after 3,000 steps; on the 1,500-episode set 5 of 9 preset seeds had learned it by then and none
    # by 1,500 steps (docs/results.md, "Reacher at the demo's scale"). Collecting costs seconds.
    episodes: int = 1500
    """Random-interaction episodes to collect."""
    size: int = 48
    """Image size of the collected frames."""
    train_steps: int = 3000
    """Optimiser steps of the DPN training (cpu preset)."""
    rl_steps: int = 5000
    """Env steps per SAC run."""
    transport: Literal["zenoh", "http"] = "zenoh"
    """How SAC runs get their rewards from the service."""
    reward_transform: Literal["paper", "neg-distance"] | None = None
    """SAC's reward: each model's served one (default: -distance, docs/service.md), or ask for 'paper' or 'neg-distance'."""
    jobs: int = 0
    """Parallel subprocesses (0: the number of cores)."""


def demo_experiment(cfg: DemoConfig) -> ExperimentConfig:
    """The `dpn experiment` the demo runs: reacher's defaults, the cpu preset, and the demo's settings."""
    return dataclasses.replace(
        defaults_for("reacher"), methods=cfg.methods, tasks=cfg.tasks, seeds=cfg.seeds, preset="cpu",
        episodes=cfg.episodes, size=cfg.size, train_steps=cfg.train_steps, rl_steps=cfg.rl_steps,
        transport=cfg.transport, reward_transform=cfg.reward_transform, jobs=cfg.jobs, out=cfg.out,
        **dataclasses.asdict(SacOptions.of(cfg)),
    )  # fmt: skip


def main(argv: list[str]) -> int:
    cfg = tyro.cli(DemoConfig, args=argv, prog="dpn demo")
    from dpn.experiment import run_experiment

    experiment = demo_experiment(cfg)
    print(f"dpn demo = {command_line(experiment)}", flush=True)
    start = time.perf_counter()
    code = run_experiment(experiment)
    if code == 0:
        print(
            f"demo finished in {(time.perf_counter() - start) / 60:.1f} min; table: {cfg.out / 'results.md'}, "
            f"plots: {cfg.out / 'distance_vs_steps.png'}, {cfg.out / 'metric_along_trajectory.png'}"
        )
    return code
