"""`dpn rl` beyond reacher: SAC on pusher (oracle) with the update-schedule flags, CSVs written as it
goes, rope's frames and goal, and bad flags as one-line errors."""

from __future__ import annotations

import csv
import socket
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from stable_baselines3.common.callbacks import BaseCallback

from clients import sac
from clients.envs import ENVS, goal_image, make_env


def rows(path: Path) -> list[dict[str, str]]:
    with open(path) as fh:
        return list(csv.DictReader(fh))


class Watch(BaseCallback):
    """At env step `at`, reads what train.csv and eval.csv hold on disk; at the end, SAC's update count."""

    def __init__(self, out: Path, at: int) -> None:
        super().__init__()
        self.out, self.at = out, at
        self.seen: dict[str, int] = {}
        self.updates = -1

    def _on_step(self) -> bool:
        if self.num_timesteps == self.at:
            self.seen = {name: len(rows(self.out / name)) for name in ("train.csv", "eval.csv")}
        return True

    def _on_training_end(self) -> None:
        model: Any = self.model
        self.updates = model._n_updates
        self.schedule = (model.train_freq.frequency, model.gradient_steps)


def test_sac_on_pusher_with_update_schedule_flags(tmp_path: Path) -> None:
    out = tmp_path / "pusher"
    config = sac.Config(
        env="pusher",
        task=0,
        reward="env",
        steps=300,
        learning_starts=100,
        train_freq=4,
        gradient_steps=2,
        buffer_size=1_000,
        eval_every=100,
        eval_episodes=1,
        out=out,
    )
    watch = Watch(out, at=150)
    result = sac.train(config, callbacks=[watch])
    # Pusher episodes are 100 steps: by step 150 one training episode and one evaluation are on disk.
    assert watch.seen == {"train.csv": 1, "eval.csv": 1}
    assert watch.schedule == (4, 2)
    # Updates start after learning_starts, 2 per 4 env steps: (300 - 100) / 4 * 2 = 100 (SB3's
    # default schedule would make ~200).
    assert 90 <= watch.updates <= 104, watch.updates
    assert result["steps"] >= 300 and result["reward_transform"] is None
    assert result["config"]["train_freq"] == 4 and result["config"]["gradient_steps"] == 2
    train = rows(out / "train.csv")
    assert len(train) == 3 and all(0 <= float(r["final_goal_distance"]) < 1.0 for r in train)
    # The oracle's reward is the env's, -goal distance, at every step.
    assert all(-100 * 1.0 < float(r["return"]) < 0 for r in train)
    assert [int(float(r["timesteps"])) for r in rows(out / "eval.csv")] == [100, 200, 300]


def test_rope_and_pusher_render_frames_and_goals() -> None:
    assert set(ENVS) == {"reacher", "pusher", "rope"}
    for name in ("pusher", "rope"):
        env = make_env(name, 0, 32)
        try:
            _, info = env.reset(seed=0)
            _, _, _, _, info = env.step(env.action_space.sample())
            assert info["image"].shape == (32, 32, 3) and info["image"].dtype == np.uint8
            assert info["goal_distance"] >= 0
        finally:
            env.close()
        goal = goal_image(name, 0, 32)
        assert goal.shape == (32, 32, 3) and goal.dtype == np.uint8


@pytest.mark.parametrize(
    ("argv", "flag"),
    [
        (["--env", "cartpole"], "--env"),
        (["--train-freq", "0"], "--train-freq"),
        (["--gradient-steps", "0"], "--gradient-steps"),
    ],
)
def test_bad_flags_are_one_line_errors(
    argv: list[str], flag: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert sac.main([*argv, "--reward", "env", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"dpn rl: error: {flag}") and "Traceback" not in err


@pytest.mark.parametrize(
    ("argv", "flag"),
    [
        (["--reward", "ftp://x"], "--reward"),
        (["--reward", "zenoh"], "--zenoh-connect"),
        (["--reward", "env", "--version", "2", "--follow-active"], "--version"),
    ],
)
def test_bad_reward_settings_are_one_line_errors(
    argv: list[str], flag: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert sac.main([*argv, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"dpn rl: error: {flag}") and "Traceback" not in err


def test_an_unreachable_service_is_a_one_line_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with socket.socket() as sock:  # a port nobody listens on
        sock.bind(("127.0.0.1", 0))
        url = f"http://127.0.0.1:{sock.getsockname()[1]}"
    assert sac.main(["--reward", url, "--retry-s", "0.5", "--steps", "10", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("dpn rl: error: Unavailable") and "Traceback" not in err


def test_unknown_reward_transform_is_refused_by_the_parser(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        sac.main(["--reward-transform", "exp"])
    assert exit_.value.code == 2
    assert "reward-transform" in capsys.readouterr().err
