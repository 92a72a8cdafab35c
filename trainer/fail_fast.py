"""Fail fast: a run that has learned nothing by `--fail-fast-fraction` of its steps stops, saved.

A run whose validation action MSE sits above 0.9 x the mean-action floor in every action dim is
predicting the mean action: the planner carries nothing from the goal image to the action. On our
envs every cpu-preset run was below that in some dim at its first validation (step 500; runs/*/val.csv),
while the gym Pusher-v5 dataset sat at 0.93-1.19 of the floor in all 7 dims for all 10,000 steps
(issue 29). So at the first validation past the fraction (and past `FAIL_FAST_MIN_STEPS`, so that a
short run is never judged) such a run saves its training state, says what to try, and exits with
`FAIL_FAST_EXIT`. `--resume` continues from the saved step; `--resume --fail-fast-fraction 0` goes on
past the check.
"""

from __future__ import annotations

from trainer.callbacks import FLOOR_RATIO_WARN, TrainCallback, TrainRun, floor_dims
from trainer.run_state import save_state

FAIL_FAST_EXIT = 3
"""`dpn train`'s exit status when fail-fast stopped the run (2: bad input, 130: interrupted)."""
FAIL_FAST_MIN_STEPS = 1000
"""No run is stopped before this step: twice the step by which our envs' runs have left the floor."""


class FailedFast(Exception):
    """Raised by FailFast after the state is saved; `dpn train` prints it and exits FAIL_FAST_EXIT."""


class FailFast(TrainCallback):
    """Stops the run (state saved first) when, past `fail_fast_fraction` of the steps, validation action
    MSE is above FLOOR_RATIO_WARN x the mean-action floor in every action dim. Rank 0 alone: the
    launcher (`--nproc`, torchrun) ends the other ranks when it exits."""

    def on_validation(self, run: TrainRun) -> None:
        config = run.config
        if config.fail_fast_fraction <= 0 or run.step >= config.steps:  # a finished run exports instead
            return
        if run.step < max(config.fail_fast_fraction * config.steps, FAIL_FAST_MIN_STEPS):
            return
        dims = len(run.floors[0])
        if len(floor_dims(run.val)) < dims:
            return
        save_state(
            run.run_dir, run.method, run.optimizer, run.step, run.rng, run.config,
            run.rank.world_size, run.dataset.fingerprint,
        )  # fmt: skip
        raise FailedFast(message(run))


def message(run: TrainRun) -> str:
    """What happened, what the data check advises, and how to go on."""
    from sim.data_check import print_check

    ratios = ", ".join(
        f"{run.val.get(f'action_mse_d{d}_over_floor', float('nan')):.2f}" for d in range(len(run.floors[0]))
    )
    advice: list[str] = []
    report = print_check(run.dataset.path, write=lambda _line: None)
    if report is not None:
        # The run was forced or its data looked fine: the advice to force it would go round in a circle.
        visible = (
            f"the data check finds the actions visible ({report.verdict}): try --horizon, --lr or more steps"
        )
        advice = [a for a in report.advice if "--force" not in a] or [visible]
    lines = [
        f"fail-fast at step {run.step} of {run.config.steps} (--fail-fast-fraction "
        f"{run.config.fail_fast_fraction}): validation action MSE / floor is {ratios}, above "
        f"{FLOOR_RATIO_WARN} in every action dim: the model predicts the mean action, nothing is learned",
        *[f"  try: {a}" for a in advice],
        f"  the training state is saved in {run.run_dir}: the same command with --resume continues from "
        f"step {run.step}; add --fail-fast-fraction 0 to go on past this check",
    ]
    return "\n".join(lines)
