"""`dpn train` on a dataset that cannot teach: the data check refuses it without --force, and fail-fast
stops a run that sits at the mean-action floor, saved, with exit 3, and --resume goes on."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import trainer.fail_fast
from metric.checkpoint import list_versions, load_version, version_path
from tests.test_data_check import blob_episodes, write_dataset
from trainer.fail_fast import FAIL_FAST_EXIT
from trainer.run_state import STATE_JSON
from trainer.train import main


@pytest.fixture(scope="module")
def static(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Frames that never change and actions drawn at random: nothing to learn, 'none' in every dim.
    Actions of +-1: predicting the mean costs 1 on every segment, so validation sits above the floor."""
    return write_dataset(tmp_path_factory.mktemp("static") / "ds", *blob_episodes(moving=False, signs=True))


def job(data: Path, tmp: Path, *extra: str) -> list[str]:
    return ["--data", str(data), "--preset", "tiny", "--no-join-state", "--repo", str(tmp / "models"),
            "--out", str(tmp / "run"), "--steps", "40", "--val-every", "20", "--log-every", "10",
            "--save-every", "100", "--val-segments", "256", "--val-fraction", "0.3", "--batch-size", "16",
            "--encoder.channels", "8", "8", "8", "8", "--threads", "1", *extra]  # fmt: skip


def test_train_refuses_a_dataset_showing_no_action_without_force(
    static: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(job(static, tmp_path)) == 2
    captured = capsys.readouterr()
    assert "-> none" in captured.out and "--action-repeat K" in captured.out
    assert (
        "dpn train: error: --data: the data check sees no action" in captured.err
        and "--force" in captured.err
    )
    assert not (tmp_path / "run").exists()


def test_fail_fast_stops_a_run_at_the_floor_saved_and_resumable(
    static: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(trainer.fail_fast, "FAIL_FAST_MIN_STEPS", 0)  # judge a 40-step run at step 20
    assert main(job(static, tmp_path, "--force", "--fail-fast-fraction", "0.5")) == FAIL_FAST_EXIT
    err = capsys.readouterr().err
    assert "dpn train: stopped: fail-fast at step 20 of 40" in err, err
    assert "every action dim" in err and "try: hold each action" in err and "--fail-fast-fraction 0" in err
    state = json.loads((tmp_path / "run" / STATE_JSON).read_text())
    assert state["step"] == 20 and state["config"]["fail_fast_fraction"] == 0.5
    assert (tmp_path / "run" / "val.csv").read_text().count("\n") == 2  # header + step 20
    assert list_versions(tmp_path / "models", "dpn") == []  # nothing exported
    # --resume continues (the refusal is not asked again); with the check off it runs to the end.
    assert main(job(static, tmp_path, "--resume", "--fail-fast-fraction", "0")) == 0
    manifest = load_version(version_path(tmp_path / "models", "dpn", 1)).manifest
    assert manifest.steps_trained == 40
    assert manifest.validation_metrics["action_mse_d0_over_floor"] > 0.9


def test_a_run_shorter_than_the_minimum_is_never_stopped(static: Path, tmp_path: Path) -> None:
    # FAIL_FAST_MIN_STEPS (1,000) protects short runs, whose validation is still at the floor.
    assert main(job(static, tmp_path, "--force", "--fail-fast-fraction", "0.1")) == 0
    with pytest.raises(SystemExit):
        main(job(static, tmp_path, "--fail-fast-fraction", "x"))
    assert main(job(static, tmp_path, "--force", "--fail-fast-fraction", "1.5")) == 2
