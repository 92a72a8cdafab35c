"""SAC's update schedule and evaluation options, declared once for every config that runs SAC.

`dpn rl` (clients.sac.Config), `dpn experiment` (ExperimentConfig), `dpn demo` (DemoConfig), the SAC run
an experiment hands to its subprocess (dpn.sac_run_spec.SacRunSpec) and bench/rl.py inherit these
fields, so each is one flag of the same name everywhere (`--learning-starts`, `--train-freq`, ...) and
one attribute (`config.learning_starts`), with one check. Inherited rather than nested: a nested
dataclass would move the fields under `config.sac` and into a sub-dict of every result.json's config.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TypeVar

Options = TypeVar("Options", bound="SacSchedule")


@dataclass(frozen=True)
class SacSchedule:
    """When SAC updates (SB3's names and defaults)."""

    learning_starts: int = 100
    """Random steps before SAC's first update (SB3's default: 100)."""
    train_freq: int = 1
    """SAC updates every this many env steps (per env; SB3's default: 1)."""
    gradient_steps: int = 1
    """Gradient steps per SAC update (SB3's default: 1; -1: as many as env steps collected)."""

    def check(self) -> None:
        """Bad values as one ValueError naming the flag (SB3's own rules)."""
        if self.learning_starts < 0:
            raise ValueError(f"--learning-starts: must be >= 0, got {self.learning_starts}")
        if self.train_freq < 1:
            raise ValueError(f"--train-freq: must be >= 1, got {self.train_freq}")
        if self.gradient_steps == 0 or self.gradient_steps < -1:
            raise ValueError(f"--gradient-steps: must be >= 1 or -1, got {self.gradient_steps}")

    @classmethod
    def of(cls: type[Options], config: SacSchedule) -> Options:
        """This class's fields of `config` (any config that inherits them), e.g. to hand them on."""
        return cls(**{f.name: getattr(config, f.name) for f in dataclasses.fields(cls)})


@dataclass(frozen=True)
class SacOptions(SacSchedule):
    """SAC's update schedule and its periodic deterministic evaluation (which judges the true distance)."""

    eval_every: int = 1000
    """Env steps between evaluations (and at the end): the points of the distance-vs-steps curves."""
    eval_episodes: int = 4
    """Deterministic evaluation episodes per evaluation (their final true distance is averaged)."""

    def check(self) -> None:
        super().check()
        for flag, value in (("--eval-every", self.eval_every), ("--eval-episodes", self.eval_episodes)):
            if value < 1:
                raise ValueError(f"{flag}: must be >= 1, got {value}")
