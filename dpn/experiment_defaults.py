"""Per-env defaults of `dpn experiment`: the tasks and SAC settings each env's experiment runs.

Reacher keeps ExperimentConfig's own defaults. Pusher's and rope's were tuned on the oracle alone,
then frozen for every method (docs/results.md, the pusher and rope sections): the tasks whose target or rope starts
>= 8 cm from its goal, and 1,000 random steps first, since before the policy has touched the object
nothing but the oracle's shaping term rewards it.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

from dpn.experiment_plan import ExperimentConfig


class EnvSac(NamedTuple):
    """An env's default tasks and SAC settings in `dpn experiment` (the same for every method)."""

    tasks: str
    rl_steps: int
    learning_starts: int
    train_freq: int
    gradient_steps: int


ENV_SAC: dict[str, EnvSac] = {
    "reacher": EnvSac(tasks="0,1,2", rl_steps=20_000, learning_starts=100, train_freq=1, gradient_steps=1),
    "pusher": EnvSac(tasks="0,1", rl_steps=10_000, learning_starts=1_000, train_freq=1, gradient_steps=1),
    "rope": EnvSac(tasks="4,5", rl_steps=10_000, learning_starts=1_000, train_freq=1, gradient_steps=1),
}


def env_defaults(argv: Sequence[str]) -> ExperimentConfig:
    """What `dpn experiment ARGV` starts from before its flags: the --env's tasks and SAC settings."""
    env = ExperimentConfig.env
    for i, arg in enumerate(argv):
        if arg == "--env" and i + 1 < len(argv):
            env = argv[i + 1]
        elif arg.startswith("--env="):
            env = arg.split("=", 1)[1]
    sac = ENV_SAC.get(env.removeprefix("dpn/").split("-")[0].lower(), ENV_SAC["reacher"])
    return ExperimentConfig(env=env, **sac._asdict())
