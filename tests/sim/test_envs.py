"""What every dpn env promises, checked on each (reacher, pusher, rope): registration, the gym and SB3
env checkers, determinism under a seed, goal images that leave the episode alone and show the goal
state, argument checks, and (pusher, rope) the `dpn collect` round trip.

What is an env's own (its physics, visibility, tasks) stays in tests/test_<env>.py.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
import pytest

import sim
from sim.collect import collect_episode, main
from sim.dataset import Dataset
from sim.mujoco_env import MujocoEnv
from sim.pusher import PusherEnv
from sim.reacher import ReacherEnv
from sim.rope import GRIPPER_RANGE, NUM_PEARLS, RopeEnv


@dataclass(frozen=True)
class EnvCase:
    """One env and what its shared checks expect of it."""

    cls: type[MujocoEnv]
    env_id: str
    max_episode_steps: int
    obs_dim: int
    info_keys: frozenset[str]
    seed: int
    """determinism: the seed of the two identical runs (seed + 1 must give another episode)"""
    steps: int
    """determinism: random actions per run"""
    goal_task: int
    """goal image: the task both the env and its twin run"""
    to_goal: Callable[[Any], None]
    """goal image: put the episode into the state the goal image shows"""
    goal_action: Callable[[Any], np.ndarray]
    """goal image: an action that keeps the episode in the goal state"""
    goal_tolerance: float
    """goal image: the true distance (m) left after `goal_action` from the goal state"""


def _zeros(env: Any) -> np.ndarray:
    return np.zeros(2, dtype=np.float32)


def _reacher_to_goal(env: ReacherEnv) -> None:
    env.set_state(env.goal_qpos(), [0.0, 0.0])


def _pusher_to_goal(env: PusherEnv) -> None:
    env.reset(seed=7)
    env.set_positions(pusher=env.goal_pusher(), target=env.goal)


def _rope_to_goal(env: RopeEnv) -> None:
    env.set_positions(pearls=env.goal, gripper=env.park_position())


def _rope_stay(env: RopeEnv) -> np.ndarray:
    """The gripper's action to stay where it is parked (the action is where the gripper goes)."""
    return (env.park_position().clip(-GRIPPER_RANGE, GRIPPER_RANGE) / GRIPPER_RANGE).astype(np.float32)


CASES = {
    "reacher": EnvCase(
        ReacherEnv,
        sim.REACHER_ID,
        50,
        6,
        frozenset({"goal_distance", "fingertip"}),
        seed=123,
        steps=8,
        goal_task=4,
        to_goal=_reacher_to_goal,
        goal_action=_zeros,
        goal_tolerance=1e-4,
    ),
    "pusher": EnvCase(
        PusherEnv,
        sim.PUSHER_ID,
        100,
        8,
        frozenset(
            {"goal_distance", "distractor_displacement", "pusher", "target_object", "pusher_goal_distance"}
        ),
        seed=11,
        steps=10,
        goal_task=2,
        to_goal=_pusher_to_goal,
        goal_action=_zeros,
        goal_tolerance=1e-6,
    ),
    "rope": EnvCase(
        RopeEnv,
        sim.ROPE_ID,
        10,
        4 + 2 * NUM_PEARLS,
        frozenset({"goal_distance", "gripper", "pearls"}),
        seed=21,
        steps=6,
        goal_task=2,
        to_goal=_rope_to_goal,
        goal_action=_rope_stay,
        goal_tolerance=1e-4,
    ),
}
ENVS = pytest.mark.parametrize("name", list(CASES))


@ENVS
def test_registered_and_made(name: str) -> None:
    case = CASES[name]
    env = gymnasium.make(case.env_id, image_size=32)
    assert env.spec is not None and env.spec.max_episode_steps == case.max_episode_steps
    obs, info = env.reset(seed=0)
    assert obs.shape == (case.obs_dim,) and obs.dtype == np.float32
    assert env.action_space.shape == (2,)
    assert case.info_keys <= set(info)
    frame = env.render()
    assert frame.shape == (32, 32, 3) and frame.dtype == np.uint8
    env.close()


@ENVS
def test_env_checkers_pass_without_warnings(name: str) -> None:
    from gymnasium.utils.env_checker import check_env as gym_check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gymnasium.make(CASES[name].env_id)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gym_check_env(env.unwrapped)
        sb3_check_env(env)
    env.close()


@ENVS
def test_deterministic_under_seed(name: str) -> None:
    """Same seed, same actions: the same observations, frames, true points and goal; the next seed
    starts another episode."""
    case = CASES[name]
    actions = np.random.default_rng(0).uniform(-1, 1, size=(case.steps, 2)).astype(np.float32)
    runs = []
    for _ in range(2):
        env = case.cls(image_size=32)
        obs, _ = env.reset(seed=case.seed)
        observations, frames, points = [obs], [env.render()], [env.true_positions()]
        for a in actions:
            observations.append(env.step(a)[0])
            frames.append(env.render())
            points.append(env.true_positions())
        extras = list(env.episode_extras().values())  # the target (reacher) or the goal
        runs.append((np.stack(observations), np.stack(frames), np.stack(points), *extras))
        env.close()
    for a, b in zip(*runs, strict=True):
        np.testing.assert_array_equal(a, b)
    other = case.cls(image_size=32)
    obs, _ = other.reset(seed=case.seed + 1)
    assert not np.array_equal(obs, runs[0][0][0])
    assert not np.array_equal(other.true_positions(), runs[0][2][0])
    other.close()


@ENVS
def test_goal_image_leaves_the_episode_alone_and_shows_the_goal_state(name: str) -> None:
    case = CASES[name]
    env, twin = case.cls(task=case.goal_task, image_size=48), case.cls(task=case.goal_task, image_size=48)
    for e in (env, twin):
        e.reset(seed=7)
        e.step(np.array([0.3, -0.8], dtype=np.float32))
    state, frame = env.state(), env.render()
    goal = env.goal_image()
    assert goal.shape == (48, 48, 3) and goal.dtype == np.uint8
    # The episode is untouched: same state, same frame, and the next step matches a twin's.
    np.testing.assert_array_equal(env.state(), state)
    np.testing.assert_array_equal(env.render(), frame)
    action = np.array([-0.5, 0.5], dtype=np.float32)
    np.testing.assert_array_equal(env.step(action)[0], twin.step(action)[0])
    # In the goal state, at rest, the frame is the goal image and the true distance is ~0.
    case.to_goal(env)
    np.testing.assert_array_equal(env.render(), goal)
    _, reward, *_, info = env.step(case.goal_action(env))
    assert info["goal_distance"] < case.goal_tolerance
    assert reward > -1e-3  # the goal state is the oracle's optimum
    assert not np.array_equal(goal, frame)
    env.close()
    twin.close()


BAD_ARGS = [
    ({"task": -1}, "task"),
    ({"task": "NUM_TASKS"}, "task"),  # replaced by the env's task count: one past the last task
    ({"task": 0.5}, "task"),
    ({"task": 1.5}, "task"),
    ({"task": True}, "task"),
    ({"task": "S"}, "task"),
    ({"image_size": 8}, "image_size"),
    ({"image_size": 15}, "image_size"),
    ({"image_size": 129}, "image_size"),
    ({"image_size": 200}, "image_size"),
    ({"image_size": "64"}, "image_size"),
    ({"render_mode": "human"}, "render_mode"),
    ({"frame_skip": 0}, "frame_skip"),
]


@ENVS
@pytest.mark.parametrize(("kwargs", "arg"), BAD_ARGS, ids=[str(kwargs) for kwargs, _ in BAD_ARGS])
def test_bad_constructor_args(name: str, kwargs: dict[str, Any], arg: str) -> None:
    cls = CASES[name].cls
    if kwargs.get("task") == "NUM_TASKS":
        kwargs = {"task": cls.NUM_TASKS}
    with pytest.raises(ValueError, match=arg):
        cls(**kwargs)


@ENVS
def test_bad_task_message_names_the_range(name: str) -> None:
    case = CASES[name]
    with pytest.raises(ValueError, match=rf"\[0, {case.cls.NUM_TASKS - 1}\]"):
        gymnasium.make(case.env_id, task=case.cls.NUM_TASKS)


@dataclass(frozen=True)
class CollectCase:
    """A tiny `dpn collect` of an env and what its dataset must hold."""

    episodes: int
    seed: int
    length: int
    state_dim: int
    true_pos_names: list[str]
    policy_word: str
    extra: str
    extra_shape: tuple[int, ...]


COLLECT = {
    "pusher": CollectCase(3, 2, 15, 16, ["target", "distractor"], "velocities", "goal_pos", (2,)),
    "rope": CollectCase(
        2, 4, 10, 30, [f"pearl{i}" for i in range(NUM_PEARLS)], "position", "goal_pearls", (NUM_PEARLS, 2)
    ),
}


@pytest.mark.parametrize("name", list(COLLECT))
def test_collect_round_trip(name: str, tmp_path: Path) -> None:
    """The dataset holds what the env shows, and episode i is exactly what (seed, i) generates."""
    case, c = CASES[name], COLLECT[name]
    out = tmp_path / name
    args = ["--env", name, "--episodes", str(c.episodes), "--size", "32", "--seed", str(c.seed)]
    assert main([*args, "--out", str(out)]) == 0
    ds = Dataset.open(out)
    meta = ds.manifest
    assert (meta["env_id"], meta["length"], meta["true_pos_names"]) == (
        case.env_id,
        c.length,
        c.true_pos_names,
    )
    assert (meta["action_dim"], meta["state_dim"]) == (2, c.state_dim) and c.policy_word in meta["policy"]
    eps = ds.load()
    n, k = c.episodes, len(c.true_pos_names)
    assert eps["images"].shape == (n, c.length + 1, 32, 32, 3)
    assert eps["true_pos"].shape == (n, c.length + 1, k, 2)
    assert eps["actions"].shape == (n, c.length, 2) and eps[c.extra].shape == (n, *c.extra_shape)
    env = case.cls(image_size=32)
    again = collect_episode(env, seed=c.seed, index=1, length=c.length)
    env.close()
    assert set(again) == set(eps)
    for array_name, array in again.items():
        np.testing.assert_array_equal(eps[array_name][1], array)
