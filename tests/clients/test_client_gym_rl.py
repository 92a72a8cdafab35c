"""`dpn rl --env gym:<id>`: SAC on gymnasium's Reacher-v5, its own observation, the service's reward for
a goal image the user gives, judged by the user's goal-distance function; and the flags it needs."""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from clients import sac
from sim.dataset import Dataset
from tests.utils.clients import start
from tests.utils.service import MODEL, SIZE, free_port, make_repo

GOAL_DISTANCE = "sim.gym_points:reacher_v5_goal_distance"


def test_sac_on_a_gym_env_with_a_goal_image(tmp_path: Path) -> None:
    repo, port = make_repo(tmp_path), free_port()
    goal = tmp_path / "goal.png"
    Image.fromarray(np.random.default_rng(0).integers(0, 256, (60, 80, 3), dtype=np.uint8)).save(goal)
    out = tmp_path / "run"
    config = sac.Config(
        env="gym:Reacher-v5",
        reward=f"http://127.0.0.1:{port}",
        model=MODEL,
        goal_image=goal,
        goal_distance=GOAL_DISTANCE,
        steps=110,
        learning_starts=50,
        buffer_size=1_000,
        eval_every=10_000,
        eval_episodes=1,
        out=out,
    )
    with start(repo, zenoh=False, port=port)[0]:
        result = sac.train(config)
    assert result["steps"] == 110 and result["model_version"] == 2
    assert result["reward_transform"] == "neg-distance"  # the model's served reward
    assert 0 < result["final_goal_distance"] < 0.5  # metres, from the user's function
    with open(out / "train.csv") as fh:
        train = list(csv.DictReader(fh))
    assert len(train) == 2  # Reacher-v5 episodes are 50 steps
    # Returns are sums of service rewards (-distance in latent space), not the env's own reward.
    assert all(float(r["return"]) < -1.0 and float(r["final_goal_distance"]) > 0 for r in train)
    saved = json.loads((out / "result.json").read_text())["config"]
    assert saved["env"] == "gym:Reacher-v5" and saved["goal_image"] == str(goal)
    assert SIZE == 32  # the goal and the frames were resized to the model's 32 px


def test_a_model_trained_on_imported_episodes_serves_rewards(tmp_path: Path) -> None:
    """dpn import -> dpn train -> the service's /v1/reward, with nothing specific to imported data."""
    from clients.http_client import RewardClient
    from sim.importer import main as import_main
    from trainer.train import main as train_main

    rng = np.random.default_rng(0)
    for e in range(4):
        folder = tmp_path / "rec" / f"ep{e}"
        (folder / "frames").mkdir(parents=True)
        for t in range(4):
            image = rng.integers(0, 256, (20, 30, 3), dtype=np.uint8)
            Image.fromarray(image).save(folder / "frames" / f"{t:02d}.png")
        np.save(folder / "actions.npy", rng.uniform(-1, 1, (3, 2)))
    data, repo = tmp_path / "ds", tmp_path / "models"
    assert import_main([str(tmp_path / "rec"), "--out", str(data), "--size", "32"]) == 0
    args = ["--preset", "tiny", "--no-join-state", "--steps", "2", "--data", str(data), "--repo", str(repo)]
    assert train_main([*args, "--name", MODEL, "--out", str(tmp_path / "run")]) == 0
    frames = Dataset.open(data).load()["images"][0]
    port = free_port()
    with start(repo, zenoh=False, port=port)[0]:
        client = RewardClient(f"http://127.0.0.1:{port}", MODEL)
        result = client.reward(frames, goal_image=frames[0])
        client.close()
    assert len(result.rewards) == 4 and result.version == 1
    assert result.distances[0] == pytest.approx(0.0, abs=1e-5) and min(result.distances[1:]) > 0


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"goal_distance": None}, "--goal-distance: required with gym:<id>"),
        ({"goal_image": None}, "--goal-image: required with gym:<id>"),
        ({"workers": "local"}, "--workers: gym:<id> envs run in the learner"),
        ({"env_kwargs": "[1]"}, "--env-kwargs: must be a JSON object"),
        ({"goal_image": Path("/no/such.png")}, "--goal-image: /no/such.png: no such file"),
        ({"env": "reacher"}, "--goal-distance: only for --env gym:<id>"),
        (
            {"env": "reacher", "goal_distance": None, "control": "joint-velocity"},
            "--control: only for --env gym:<id>",
        ),
        ({"control": "joint-velocity", "joint_speed": 0.0}, "--joint-speed must be > 0"),
        ({"views": "[]"}, "--views: must be a JSON list"),
        ({"views": "/no/such/views.json"}, "--views /no/such/views.json: cannot be read"),
        ({"env": "reacher", "goal_distance": None, "views": "[]"}, "--views: only for --env gym:<id>"),
    ],
)
def test_gym_flags_are_checked(changes: dict[str, object], message: str, tmp_path: Path) -> None:
    goal = tmp_path / "goal.png"
    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(goal)
    values: dict[str, object] = {"env": "gym:Reacher-v5", "goal_image": goal, "goal_distance": GOAL_DISTANCE}
    values.update(changes)
    with pytest.raises(ValueError, match="^" + re.escape(message)):
        sac.check_config(sac.Config(**values))  # type: ignore[arg-type]


def test_the_policy_acts_in_joint_speeds_as_the_dataset_was_collected() -> None:
    """--control joint-velocity: the env SAC steps takes target joint speeds in [-1, 1] (sim/gym_control.py)."""
    from clients.envs import GymOptions, make_gym, set_gym_options

    set_gym_options(
        "gym:Reacher-v5", GymOptions(goal_distance=GOAL_DISTANCE, control="joint-velocity", joint_speed=3.0)
    )
    try:
        env = make_gym("gym:Reacher-v5", 16, render=False)
        assert (env.action_space.low == -1).all() and (env.action_space.high == 1).all()
        env.reset(seed=0)
        action = np.array([0.5, -0.8], np.float32)
        for _ in range(4):
            obs, _, _, _, info = env.step(action)
        np.testing.assert_allclose(obs[6:8], 3.0 * action, rtol=0.2)  # Reacher-v5's qvel
        assert info["goal_distance"] > 0
        env.close()
    finally:
        set_gym_options("gym:Reacher-v5", GymOptions())


def test_sac_renders_the_views_the_dataset_was_collected_with() -> None:
    """--views: the frames the reward is asked for are the tiles `dpn collect --views` recorded."""
    from clients.envs import GymOptions, make_gym, set_gym_options
    from sim.gym_env import GymSource, GymSpec

    views = json.dumps([
        {"distance": 0.6, "elevation": -90, "azimuth": 90, "lookat": [0, 0, 0]},
        {"distance": 0.5, "elevation": -30, "azimuth": 0, "lookat": [0, 0, 0]},
    ])  # fmt: skip
    set_gym_options("gym:Reacher-v5", GymOptions(goal_distance=GOAL_DISTANCE, views=views))
    source = GymSource(GymSpec("Reacher-v5", size=16, views=views))
    try:
        env = make_gym("gym:Reacher-v5", 16, render=True)
        env.reset(seed=3)
        source.reset(seed=3)
        frame = np.asarray(env.render())
        assert frame.shape == (16, 16, 3)
        np.testing.assert_array_equal(frame, source.render())
        assert not np.array_equal(frame[:, :8], frame[:, 8:])
        env.close()
    finally:
        source.close()
        set_gym_options("gym:Reacher-v5", GymOptions())
