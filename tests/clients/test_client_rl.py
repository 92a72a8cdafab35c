"""`dpn rl` end to end: SAC with remote rewards (surviving a service restart), and the env-reward oracle."""

from __future__ import annotations

import csv
import json
import threading
import time
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import pytest
from stable_baselines3.common.callbacks import BaseCallback

from clients import sac
from tests.utils.clients import start
from tests.utils.service import MODEL, free_port, make_repo


class RestartService(BaseCallback):
    """At env step `at`, stops the service and starts it again (same port, repo, goals) a second later."""

    def __init__(self, stack: ExitStack, repo: Path, port: int, at: int) -> None:
        super().__init__()
        self.stack, self.repo, self.port, self.at = stack, repo, port, at
        self.restarted = threading.Event()

    def _on_step(self) -> bool:
        if self.num_timesteps == self.at:
            self.stack.close()

            def again() -> None:
                time.sleep(1.0)
                context, _ = start(self.repo, zenoh=False, port=self.port)
                self.stack.enter_context(context)
                self.restarted.set()

            threading.Thread(target=again, daemon=True).start()
        return True


def rows(path: Path) -> list[dict[str, str]]:
    with open(path) as fh:
        return list(csv.DictReader(fh))


def test_sac_with_remote_rewards_survives_a_restart(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    repo, port = make_repo(tmp_path), free_port()
    out = tmp_path / "run"
    config = sac.Config(
        task=2,
        reward=f"http://127.0.0.1:{port}",
        model=MODEL,
        steps=300,
        n_envs=2,
        seed=1,
        buffer_size=1_000,
        eval_every=200,
        eval_episodes=2,
        retry_s=30,
        out=out,
    )
    with ExitStack() as stack:
        stack.enter_context(start(repo, zenoh=False, port=port)[0])
        restart = RestartService(stack, repo, port, at=160)
        with caplog.at_level("WARNING", logger="clients.http"):
            result = sac.train(config, callbacks=[restart])
        assert restart.restarted.is_set()
    assert any("is back after" in r.getMessage() for r in caplog.records)

    assert result["steps"] == 300 and result["model_version"] == 2
    assert (
        json.loads((out / "result.json").read_text())["final_goal_distance"] == result["final_goal_distance"]
    )
    assert 0 < result["final_goal_distance"] < 0.5
    train = rows(out / "train.csv")  # 150 steps per env, 50-step episodes: 3 episodes for each of 2 envs
    assert len(train) == 6 and {r["model_version"] for r in train} == {"2"}
    assert all(0 <= float(r["final_goal_distance"]) < 0.5 for r in train)
    evals = rows(out / "eval.csv")
    assert [int(float(r["timesteps"])) for r in evals] == [200, 300]
    assert list((out / "tb").iterdir())  # TensorBoard events


def test_oracle_run_from_the_command_line(tmp_path: Path, capsys: Any) -> None:
    out = tmp_path / "oracle"
    argv = [
        "--reward",
        "env",
        "--steps",
        "100",
        "--eval-episodes",
        "1",
        "--eval-every",
        "100",
        "--buffer-size",
        "500",
        "--out",
        str(out),
    ]
    assert sac.main(argv) == 0
    assert "final true goal distance" in capsys.readouterr().out
    result = json.loads((out / "result.json").read_text())
    assert result["steps"] == 100 and result["model_version"] is None
    assert len(rows(out / "train.csv")) == 2  # two 50-step episodes


@pytest.mark.parametrize(("env", "has_distractor"), [("pusher", True), ("reacher", False)])
def test_evaluation_reports_the_distractor_where_the_env_has_one(
    tmp_path: Path, env: str, has_distractor: bool
) -> None:
    """Pusher's evaluations say how far the distractor moved (the paper's claim is about it); others say None."""
    out = tmp_path / env
    argv = ["--env", env, "--reward", "env", "--steps", "100", "--learning-starts", "100"]
    argv += ["--eval-episodes", "2", "--eval-every", "100", "--buffer-size", "500", "--out", str(out)]
    assert sac.main(argv) == 0
    moved = json.loads((out / "result.json").read_text())["final_distractor_displacement"]
    column = [r["final_distractor_displacement"] for r in rows(out / "eval.csv")]
    if has_distractor:
        assert isinstance(moved, float) and moved >= 0.0
        assert float(column[-1]) == pytest.approx(moved)
    else:
        assert moved is None and set(column) == {""}


@pytest.mark.parametrize(
    ("changes", "flag"),
    [
        ({"train_freq": 0}, "--train-freq"),
        ({"gradient_steps": -2}, "--gradient-steps"),
        ({"learning_starts": -1}, "--learning-starts"),
        ({"eval_episodes": 0}, "--eval-episodes"),
    ],
)
def test_the_sac_options_are_checked_as_flags(changes: dict[str, int], flag: str) -> None:
    """`dpn rl` and `dpn experiment` share SacOptions' rules, each error naming its flag."""
    from dpn.experiment_plan import ExperimentConfig, UsageError, make_plan

    with pytest.raises(ValueError, match=f"^{flag}: must be"):
        sac.check_config(sac.Config(reward="env", **changes))  # type: ignore[arg-type]
    with pytest.raises(UsageError, match=f"^{flag}: must be"):
        make_plan(ExperimentConfig(**changes))  # type: ignore[arg-type]
