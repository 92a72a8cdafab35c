"""DPN's step-count term (`--temporal-weight`): the object-following property on a small pusher dataset.

Without the term DPN's points move onto the pusher, and its distance ranks the target's below an
untrained encoder's (docs/ablations/manipulation.md); with it, the served distance must rank the
target's distance above the untrained encoder's. One `dpn collect` of 300 random pusher episodes
(32 px) and one 600-step `dpn train` (the tiny preset with the manipulation preset's term) on one
thread: about a minute of one core.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import torch

from dpn.experiment_defaults import parse_experiment
from metric.checkpoint import load_version, version_path
from sim.collect import main as collect
from trainer.config import PRESETS, preset_config
from trainer.evaluate import main as evaluate
from trainer.methods import MethodUnavailable, build_method, to_batch
from trainer.train import main as train


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("dpn-steps")
    data = root / "pusher"
    assert (
        collect(["--env", "pusher", "--episodes", "300", "--size", "32", "--seed", "0", "--out", str(data)])
        == 0
    )
    manipulation = preset_config("manipulation")  # the preset's term on the tiny preset
    term = ["--temporal-weight", str(manipulation.temporal_weight),
            "--temporal-future-goals", str(manipulation.temporal_future_goals)]  # fmt: skip
    argv = ["--data", str(data), "--method", "dpn", "--preset", "tiny", *term, "--steps", "600",
            "--val-every", "600", "--seed", "0", "--repo", str(root / "models"), "--name", "dpn", "--out", str(root / "run")]  # fmt: skip
    assert train(argv) == 0
    out = root / "eval"
    assert evaluate(["--repo", str(root / "models"), "--names", "dpn", "--data", str(data), "--goals", "10",
                     "--true-pos", "target", "--out", str(out)]) == 0  # fmt: skip
    yield {"root": root, "metrics": json.loads((out / "metrics.json").read_text())}
    torch.set_num_threads(before)


def test_the_served_distance_ranks_the_target_above_an_untrained_encoders(evaluated: dict[str, Any]) -> None:
    rows = {row["method"]: row["spearman"] for row in evaluated["metrics"]["rows"]}
    trained, control = rows["dpn"], rows["control"]
    # Measured with the preset's goal mix (0.25): 0.94 / 0.96 (training seed 1: 0.91 / 0.94) against the
    # control's 0.42 / 0.43; with HILP's (0.625) 0.97 / 0.97 and seed 1 0.83 / 0.85; at weight 1, 0.85 / 0.88
    # and seed 1 0.28 / 0.27; without the term (300 steps) 0.07 / 0.18.
    for column in ("pairs", "goals"):
        assert trained[column] > control[column] + 0.15, (column, trained, control)
        assert trained[column] > 0.6, (column, trained)


def test_the_export_serves_the_head_and_the_state_holds_the_target(evaluated: dict[str, Any]) -> None:
    root = evaluated["root"]
    version = load_version(version_path(root / "models", "dpn", 1))
    config = version.manifest.encoder_config()
    assert config.head_dim == PRESETS["tiny"].temporal_head_dim and not config.feature_points
    assert (
        version.manifest.training_config["temporal_weight"] == preset_config("manipulation").temporal_weight
    )
    header = (root / "run" / "val.csv").read_text().splitlines()[0].split(",")
    assert {"steps_loss", "steps_future_goal_spearman", "action_mse_d0"} <= set(header)


def test_the_manipulation_preset_turns_the_term_on_and_bad_settings_are_refused() -> None:
    config = preset_config("manipulation")
    assert config.temporal_weight > 0 and config.point_motion_power == 0
    assert preset_config("cpu").temporal_weight == 0
    # Most goals from other episodes, the only ones whose step counts need the pusher's target
    # (docs/method.md, "Goals from other episodes"); the cpu preset keeps HILP's mix.
    assert config.temporal_future_goals < 0.5 < preset_config("cpu").temporal_future_goals
    for change, message in (
        ({"horizon": 3}, "--horizon 1"),
        ({"point_motion_power": 4.0}, "--point-motion-power 0"),
        ({"temporal_weight": -1.0}, ">= 0"),
        ({"temporal_future_goals": 1.5}, "--temporal-future-goals 1.5 is out of range"),
    ):
        bad = dataclasses.replace(config, state_dim=4, **change)  # type: ignore[arg-type]
        with pytest.raises(MethodUnavailable, match=message):
            build_method("dpn", bad, action_dim=2, horizon=bad.horizon)


def test_the_experiment_trains_pusher_and_rope_with_the_manipulation_preset() -> None:
    for env in ("pusher", "rope"):
        assert parse_experiment(["--env", env]).preset == "manipulation"
        assert parse_experiment(["--env", env, "--preset", "cpu"]).preset == "cpu"
    assert parse_experiment(["--env", "reacher"]).preset == "cpu"


def test_plan_points_and_the_term_train_together_and_move_the_target_encoder() -> None:
    """The manipulation preset keeps cpu's plan_points: the planner draws from the points, not the head."""
    rng = np.random.default_rng(0)
    episodes = {
        "images": rng.integers(0, 255, (6, 5, 16, 16, 3), dtype=np.uint8),
        "actions": rng.normal(size=(6, 4, 2)).astype(np.float32),
        "states": rng.normal(size=(6, 5, 4)).astype(np.float32),
    }
    config = dataclasses.replace(preset_config("manipulation"), state_dim=4)
    config = dataclasses.replace(config, encoder=dataclasses.replace(config.encoder, image_size=16))
    method = build_method("dpn", config, action_dim=2, horizon=1)
    assert config.plan_points and method.encoder_config.latent_dim == config.temporal_head_dim
    method.plan_points_start = 0  # type: ignore[assignment]  # as if the gate had opened
    batch = to_batch(method.segment_sampler(episodes, np.arange(6), 1).sample(8, rng), "cpu")  # type: ignore[operator]
    target_before = [p.clone() for p in method.steps.target.parameters()]  # type: ignore[union-attr]
    for step in (1, 2):
        method.set_step(step)
        loss, logs = method.loss(batch)
        loss.backward()
        with torch.no_grad():
            for p in method.parameters():
                if p.grad is not None:
                    p -= 0.01 * p.grad
                    p.grad = None
    assert np.isfinite(logs["steps_loss"]) and logs["loss"] > logs["steps_loss"] * config.temporal_weight
    moved = [
        not torch.equal(a, b) for a, b in zip(target_before, method.steps.target.parameters(), strict=True)
    ]  # type: ignore[union-attr]
    assert any(moved)
