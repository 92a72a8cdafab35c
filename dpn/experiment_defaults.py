"""Per-env defaults of `dpn experiment` (the table ENV_SAC), its parser, and its command line from a config.

Reacher keeps ExperimentConfig's own defaults. Pusher's and rope's were tuned on the oracle alone,
then frozen for every method (docs/results.md, the pusher and rope sections): the tasks whose target or rope starts
>= 8 cm from its goal, and 1,000 random steps first, since before the policy has touched the object
nothing but the oracle's shaping term rewards it.
"""

from __future__ import annotations

import dataclasses
import shlex
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import tyro

from dpn.experiment_plan import ExperimentConfig


class EnvSac(NamedTuple):
    """An env's default tasks, SAC settings (the same for every method) and training preset in `dpn experiment`."""

    tasks: str
    rl_steps: int
    learning_starts: int
    train_freq: int
    gradient_steps: int
    preset: str = "cpu"


ENV_SAC: dict[str, EnvSac] = {
    "reacher": EnvSac(tasks="0,1,2", rl_steps=20_000, learning_starts=100, train_freq=1, gradient_steps=1),
    # manipulation: DPN with the step-count term (docs/method.md, "A step-count term for manipulation").
    "pusher": EnvSac(
        "0,1", 10_000, learning_starts=1_000, train_freq=1, gradient_steps=1, preset="manipulation"
    ),
    "rope": EnvSac(
        "4,5", 10_000, learning_starts=1_000, train_freq=1, gradient_steps=1, preset="manipulation"
    ),
}


def defaults_for(env: str) -> ExperimentConfig:
    """ExperimentConfig with `env`'s row of ENV_SAC (an env without one, e.g. gym:<id>: reacher's)."""
    sac = ENV_SAC.get(env.removeprefix("dpn/").split("-")[0].lower(), ENV_SAC["reacher"])
    return ExperimentConfig(env=env, **sac._asdict())


@dataclass(frozen=True)
class _EnvFlag:
    env: str = ExperimentConfig.env


def env_defaults(argv: Sequence[str]) -> ExperimentConfig:
    """What `dpn experiment ARGV` starts from before its flags: the --env's row of ENV_SAC.

    The one pre-scan of the command line: a value's defaults cannot depend on another flag in one
    tyro parse, so tyro reads --env alone first (ignoring every other flag; on a malformed line, the
    default env, and the full parse then reports the error)."""
    try:
        found, _ = tyro.cli(
            _EnvFlag, args=list(argv), add_help=False, return_unknown_args=True, console_outputs=False
        )
    except SystemExit:
        found = _EnvFlag()
    return defaults_for(found.env)


def parse_experiment(argv: Sequence[str]) -> ExperimentConfig:
    """`dpn experiment ARGV`'s config: the --env's defaults, then the flags."""
    return tyro.cli(ExperimentConfig, args=list(argv), prog="dpn experiment", default=env_defaults(argv))


def experiment_argv(cfg: ExperimentConfig) -> list[str]:
    """The flags that make `dpn experiment` run `cfg` (--env, then those away from its env's defaults).

    For display (`dpn demo` prints it); parse_experiment(experiment_argv(cfg)) == cfg."""
    defaults = defaults_for(cfg.env)
    argv = ["--env", cfg.env]
    for field in dataclasses.fields(cfg):
        value, flag = getattr(cfg, field.name), "--" + field.name.replace("_", "-")
        if field.name == "env" or value == getattr(defaults, field.name):
            continue
        if isinstance(value, bool):
            argv.append(flag if value else "--no-" + flag[2:])
        else:
            argv += [flag, str(value)]  # None reads as None, a Path as its text
    return argv


def command_line(cfg: ExperimentConfig) -> str:
    """`dpn experiment ...` for `cfg`, quoted for a shell."""
    return "dpn experiment " + shlex.join(experiment_argv(cfg))
