"""The data check (sim/data_check.py) and `--action-repeat` (sim/episode.py): frames that barely change
are flagged, frames that move pass, and a held action is recorded once with every K-th frame."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import pytest

import sim
from sim.collect import episode_rngs, main
from sim.data_check import check_arrays, check_dataset
from sim.dataset import Dataset, DatasetWriter, write_shard

SIZE, LENGTH, EPISODES = 24, 10, 200  # 1,500 training pairs: enough for the probe's verdict


def blob_episodes(moving: bool, seed: int = 0, signs: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """A 4 px square on grey: moved 3 px per unit of action (moving), or left where it is. `signs`:
    actions of +-1, whose every validation split has the training floor's variance (~1)."""
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1, 1, (EPISODES, LENGTH, 2)).astype(np.float32)
    if signs:
        actions = np.sign(actions)
    images = np.full((EPISODES, LENGTH + 1, SIZE, SIZE, 3), 60, np.uint8)
    for e in range(EPISODES):
        pos = rng.uniform(6, SIZE - 6, 2)
        for t in range(LENGTH + 1):
            y, x = np.clip(np.round(pos).astype(int), 2, SIZE - 6)
            images[e, t, y : y + 4, x : x + 4] = 230
            if moving and t < LENGTH:
                pos = np.clip(pos + 3.0 * actions[e, t], 2, SIZE - 6)
    return images, actions


def write_dataset(out: Path, images: np.ndarray, actions: np.ndarray) -> Path:
    """A dataset folder of these episodes (no states), as `dpn import` would write one."""
    states = np.zeros((*images.shape[:2], 0), np.float32)
    meta = {"env": "synthetic", "length": actions.shape[1], "image_size": images.shape[2],
            "action_dim": actions.shape[2], "state_dim": 0}  # fmt: skip
    with DatasetWriter(out) as writer:
        writer.add(write_shard(writer.staging, 0, {"images": images, "actions": actions, "states": states}))
        writer.commit(meta)
    return out


def test_frames_that_barely_change_are_flagged_with_advice() -> None:
    report = check_arrays(*blob_episodes(moving=False))
    assert report.verdict == "none" and set(report.verdicts) == {"none"}
    assert report.mean_abs_diff == 0 and report.changed_fraction == 0 and report.displacement == 0
    text = "\n".join(report.lines())
    assert "--action-repeat K" in text and "--size" in text and "--horizon" in text and "--force" in text


def test_frames_that_move_with_the_actions_pass() -> None:
    report = check_arrays(*blob_episodes(moving=True))
    assert report.verdict == "ok", report.lines()
    assert min(report.r2) > 0.5 and report.displacement > 1.5 and not report.advice


def test_frames_that_move_without_showing_the_actions_are_not_called_still() -> None:
    # What a torque-driven arm reads as: motion in every frame, none of it the recorded action's.
    images, actions = blob_episodes(moving=True)
    report = check_arrays(images, np.random.default_rng(1).permutation(actions))
    assert report.verdict != "ok" and not report.little_motion and report.displacement > 1.5
    text = "\n".join(report.lines())
    assert "the frames move" in text and "barely show" not in text and "--control joint-velocity" in text
    # Actions that are joint speeds already are not sent to the option that made them so.
    manifest = {"action_scale": {"kind": "joint-velocity", "joint_speed": 2.0}}
    text = "\n".join(check_arrays(images, np.random.default_rng(1).permutation(actions), manifest).lines())
    assert "the frames move" in text and "--control" not in text and "oblique camera" in text


def test_a_small_dataset_gets_no_verdict_and_an_old_one_reads_repeat_1(tmp_path: Path) -> None:
    images, actions = blob_episodes(moving=False)
    out = write_dataset(tmp_path / "few", images[:20], actions[:20])
    report = check_dataset(out)
    assert report.verdict == "unmeasured" and report.action_repeat == 1  # no action_repeat in the manifest
    assert "too few episodes" in report.lines()[-1]


def test_collect_prints_the_check_of_a_moving_env(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # 140 reacher episodes at 24 px: the probe has little power at this size, but the frames move, so
    # the verdict is never 'none' (sim/data_check.py, LITTLE_MOTION_PX).
    out = tmp_path / "reacher"
    argv = ["--env", "reacher", "--episodes", "140", "--length", "10", "--size", "24", "--out", str(out)]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "data check (140 episodes of 10 steps, 24 px, action repeat 1)" in printed
    report = check_dataset(out)
    assert report.verdict in ("ok", "weak") and not report.little_motion


def test_action_repeat_holds_each_action_and_keeps_every_kth_frame(tmp_path: Path) -> None:
    out = tmp_path / "held"
    argv = ["--env", "reacher", "--episodes", "2", "--length", "3", "--size", "16", "--seed", "4"]
    assert main([*argv, "--action-repeat", "3", "--out", str(out)]) == 0
    ds = Dataset.open(out)
    assert ds.manifest["action_repeat"] == 3
    eps = ds.load()
    env: Any = gymnasium.make(sim.REACHER_ID, disable_env_checker=True, task=None, image_size=16).unwrapped
    for i in range(2):  # the manual rollout: each action 3 env steps, a frame after each third
        reset_seed, rng = episode_rngs(4, i)
        env.reset(seed=reset_seed)
        actions = rng.uniform(env.action_space.low, env.action_space.high, (3, 2)).astype(np.float32)
        frames, states = [env.render()], [env.state()]
        for action in actions:
            for _ in range(3):
                env.step(action)
            frames.append(env.render())
            states.append(env.state())
        np.testing.assert_array_equal(eps["actions"][i], actions)
        np.testing.assert_array_equal(eps["images"][i], np.stack(frames))
        np.testing.assert_allclose(eps["states"][i], np.stack(states), atol=1e-6)
    env.close()
    once = tmp_path / "once"
    assert main([*argv, "--out", str(once)]) == 0
    plain = Dataset.open(once).load()
    np.testing.assert_array_equal(plain["actions"], eps["actions"])  # the same draws, held longer
    assert not np.array_equal(plain["images"][:, 1:], eps["images"][:, 1:])
    assert main([*argv, "--action-repeat", "0", "--out", str(tmp_path / "bad")]) == 2


def test_action_repeat_on_a_gym_env(tmp_path: Path) -> None:
    # test/Dots-v0 (tests/test_gym_env.py) moves by 0.1 x the env action per step, env action = 3 a.
    out = tmp_path / "dots"
    argv = ["--env", "gym:test/Dots-v0", "--import", "tests.test_gym_env", "--episodes", "4", "--length", "3"]
    assert main([*argv, "--size", "16", "--action-repeat", "2", "--out", str(out)]) == 0
    ds = Dataset.open(out)
    eps = ds.load()
    assert ds.manifest["action_repeat"] == 2
    np.testing.assert_allclose(np.diff(eps["states"], axis=1), 2 * 0.3 * eps["actions"], atol=1e-5)


def test_import_records_the_action_repeat_it_is_given(tmp_path: Path) -> None:
    from sim.importer import main as import_main

    src = tmp_path / "rec"
    rng = np.random.default_rng(0)
    for e in range(2):
        folder = src / f"ep{e}"
        folder.mkdir(parents=True)
        np.savez(folder / "frames.npz", frames=rng.integers(0, 255, (4, 16, 16, 3), np.uint8))
        np.save(folder / "actions.npy", rng.uniform(-1, 1, (3, 2)).astype(np.float32))
    assert import_main([str(src), "--size", "16", "--action-repeat", "5", "--out", str(tmp_path / "a")]) == 0
    assert json.loads((tmp_path / "a" / "dataset.json").read_text())["action_repeat"] == 5
    assert import_main([str(src), "--size", "16", "--out", str(tmp_path / "b")]) == 0
    assert "action_repeat" not in json.loads((tmp_path / "b" / "dataset.json").read_text())
