"""The training loop's callbacks: each event at its cadence, the rank rule, and pieces that stand alone."""

from __future__ import annotations

from pathlib import Path

import pytest

import sim.collect
from trainer.callbacks import (
    CallbackList,
    Checkpoint,
    Export,
    Logs,
    RanksAgree,
    TrainCallback,
    TrainRun,
    Validation,
    default_callbacks,
)
from trainer.distributed import Rank
from trainer.run_state import RANKS_JSON, STATE_JSON, STATE_TENSORS
from trainer.train import check_config, parse_config, train_rank


@pytest.fixture(scope="module")
def reacher(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("data") / "reacher"
    assert sim.collect.main(["--env", "reacher", "--episodes", "40", "--size", "32", "--out", str(out)]) == 0
    return out


def job(data: Path, tmp: Path, steps: int = 12) -> list[str]:
    return ["--data", str(data), "--preset", "tiny", "--repo", str(tmp / "models"), "--out", str(tmp / "run"),
            "--steps", str(steps), "--log-every", "5", "--val-every", "10", "--save-every", "10",
            "--val-segments", "32"]  # fmt: skip


class Recorder(TrainCallback):
    def __init__(self) -> None:
        self.events: list[tuple[str, int]] = []

    def on_start(self, run: TrainRun) -> None:
        self.events.append(("start", run.step))

    def on_log(self, run: TrainRun) -> None:
        self.events.append(("log", run.step))

    def on_validation(self, run: TrainRun) -> None:
        assert run.val, "Validation, before it in the list, filled run.val"
        self.events.append(("validation", run.step))

    def on_save(self, run: TrainRun) -> None:
        self.events.append(("save", run.step))

    def on_end(self, run: TrainRun) -> None:
        self.events.append(("end", run.step))


def test_each_event_comes_at_its_cadence_and_the_files_are_written(reacher: Path, tmp_path: Path) -> None:
    config = parse_config(job(reacher, tmp_path))
    check_config(config)
    recorder = Recorder()
    manifest = train_rank(config, log=lambda *_: None, callbacks=[*default_callbacks(), recorder])
    assert manifest is not None and manifest.steps_trained == 12
    assert recorder.events == [
        ("start", 0),
        *[("log", 5), ("log", 10), ("validation", 10), ("save", 10)],
        *[("log", 12), ("validation", 12), ("save", 12), ("end", 12)],
    ]
    run = tmp_path / "run"
    for name in ("train.csv", "val.csv", "tb", STATE_JSON, STATE_TENSORS, RANKS_JSON):
        assert (run / name).exists(), name
    assert (run / "val.csv").read_text().count("\n") == 3  # header + steps 10 and 12


def test_the_pieces_stand_alone(reacher: Path, tmp_path: Path) -> None:
    # No logs and no state: only validation and the export (what a later fail-fast callback builds on).
    config = parse_config(job(reacher, tmp_path, steps=3))
    manifest = train_rank(config, log=lambda *_: None, callbacks=[Validation(), RanksAgree(), Export()])
    assert manifest is not None and "action_mse_d0_over_floor" in manifest.validation_metrics
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == [RANKS_JSON]


def test_ranks_other_than_0_run_only_what_every_rank_must() -> None:
    callbacks = default_callbacks()
    second = CallbackList(callbacks, Rank(1, 2, 1, 2)).callbacks
    assert [type(c) for c in second] == [RanksAgree]
    assert CallbackList(callbacks, Rank(0, 2, 0, 2)).callbacks == callbacks
    assert {Logs, Checkpoint, Export, Validation} <= {type(c) for c in callbacks}


def test_predicting_the_training_mean_reads_the_floor_exactly() -> None:
    """The floor is what the mean action scores on the validation segments themselves: a model that
    learned nothing reads 1.00 of it, whatever those segments' own variance (once 0.88 on one dim,
    under the floor warning's bar)."""
    import numpy as np

    from trainer.train import action_floors

    rng = np.random.default_rng(0)
    train = rng.uniform(-1, 1, (200, 15, 3))
    val = rng.uniform(-1, 1, (40, 2, 3)) * np.array([0.8, 1.0, 1.1])  # segments of H = 2
    per_step, summed = action_floors(train, val, 2)
    mean = train.reshape(-1, 3).mean(axis=0)
    np.testing.assert_allclose(((val - mean) ** 2).mean(axis=(0, 1)) / per_step, 1.0)
    np.testing.assert_allclose(((val.sum(axis=1) - 2 * mean) ** 2).mean(axis=0) / summed, 1.0, rtol=1e-2)
    assert abs(per_step[0] / train.reshape(-1, 3).var(axis=0)[0] - 0.64) < 0.1  # not the training variance
