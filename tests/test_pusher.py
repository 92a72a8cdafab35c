"""dpn/Pusher-v0: observation and oracle reward, random layouts, visibility, pushing physics, tasks and demos.

What every env shares (registration, env checkers, seeding, goal images, argument checks, the collect
round trip) is in tests/sim/test_envs.py."""

from __future__ import annotations

import numpy as np
import pytest

from sim.collect import collect_episode
from sim.pusher import (
    EFFECTOR_WEIGHT,
    MAX_SPEED,
    MIN_OBJECT_SEPARATION,
    MIN_TASK_DISTANCE,
    NUM_TASKS,
    PUSHER_RADIUS,
    PUSHER_RANGE,
    RANDOM_OBJECT_GAP,
    RANDOM_OBJECT_RANGE,
    TARGET_RADIUS,
    TASKS,
    VIEW,
    PusherEnv,
    push_demo,
)


@pytest.fixture
def env():
    env = PusherEnv(image_size=64)
    yield env
    env.close()


def _pixel(xy: np.ndarray, size: int) -> tuple[int, int]:
    """(row, col) of a world point in the top-down image: image up is +y, right is +x."""
    col = int((xy[0] + VIEW / 2) / VIEW * size)
    row = int((VIEW / 2 - xy[1]) / VIEW * size)
    return row, col


def _patch(frame: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Mean colour of the 3x3 pixels around a world point."""
    r, c = _pixel(xy, frame.shape[0])
    return frame[r - 1 : r + 2, c - 1 : c + 2].reshape(-1, 3).astype(float).mean(axis=0)


def test_observation_reward_and_info(env):
    env.reset(seed=3)
    obs, reward, terminated, truncated, info = env.step(np.array([0.5, -1.0], dtype=np.float32))
    np.testing.assert_allclose(obs[:2], env.pusher(), atol=1e-6)
    np.testing.assert_allclose(obs[2:4], [0.5 * MAX_SPEED, -MAX_SPEED], atol=0.02)  # velocity follows
    # The policy also sees both objects: every reward's policy gets the same state.
    np.testing.assert_allclose(obs[4:], env.true_positions().ravel(), atol=1e-6)
    assert info["goal_distance"] == pytest.approx(
        float(np.linalg.norm(env.target_object() - env.goal)), abs=1e-6
    )
    # The oracle: the target's distance plus the pusher's to where the goal image shows it, weighted.
    pusher_gap = float(np.linalg.norm(env.pusher() - env.goal_pusher()))
    assert info["pusher_goal_distance"] == pytest.approx(pusher_gap, abs=1e-6)
    assert reward == pytest.approx(-(info["goal_distance"] + EFFECTOR_WEIGHT * pusher_gap), abs=1e-6)
    assert not terminated and not truncated
    np.testing.assert_array_equal(env.true_positions(), np.stack([env.target_object(), env.distractor()]))


def test_random_layouts_put_objects_near_the_pusher(env):
    for seed in range(30):
        env.reset(seed=seed)
        pusher, target, distractor = env.pusher(), env.target_object(), env.distractor()
        (low, high), (_, far) = RANDOM_OBJECT_GAP
        assert low - 1e-6 <= np.linalg.norm(target - pusher) <= high + 1e-6 and high < 0.08
        assert np.linalg.norm(distractor - pusher) <= far + 1e-6
        assert np.linalg.norm(distractor - target) >= MIN_OBJECT_SEPARATION - 1e-6
        assert np.abs(np.stack([target, distractor])).max() <= RANDOM_OBJECT_RANGE + 1e-6


def test_random_pushing_moves_objects_and_the_action_is_recoverable(env):
    """Random data (as `dpn collect` makes it): the pusher's displacement is the action times ~3 cm,
    and the target moves more than 1 cm in a good share of episodes."""
    actions, moves, target_moved = [], [], []
    for index in range(50):
        ep = collect_episode(env, seed=0, index=index, length=15)
        pusher = ep["states"][:, :2]
        actions.append(ep["actions"])
        moves.append(np.diff(pusher, axis=0))
        target_moved.append(np.linalg.norm(ep["true_pos"][-1, 0] - ep["true_pos"][0, 0]) > 0.01)
    a, d = np.concatenate(actions), np.concatenate(moves)
    for axis in range(2):
        corr = np.corrcoef(a[:, axis], d[:, axis])[0, 1]
        assert corr >= 0.9, f"axis {axis}: corr(commanded, realised displacement) = {corr:.3f}"
    assert 0.025 < np.abs(d).max() < 0.035  # ~MAX_SPEED x dt at full speed
    assert np.mean(target_moved) >= 0.25, f"target moved in only {np.mean(target_moved):.0%} of episodes"


def test_distance_ignores_the_pusher_alone_and_follows_a_push():
    env = PusherEnv(task=0, image_size=32)
    _, info0 = env.reset(seed=0)
    # Pusher alone, far from both objects: nothing but the pusher moves.
    env.set_positions(pusher=(0.0, -0.15))
    before = env.true_positions()
    for a in ([1.0, 0.0], [-1.0, 0.3], [0.0, 0.0]):
        _, _, _, _, info = env.step(np.array(a, dtype=np.float32))
    np.testing.assert_allclose(env.true_positions(), before, atol=1e-6)
    assert info["goal_distance"] == pytest.approx(info0["goal_distance"], abs=1e-6)
    assert info["distractor_displacement"] < 1e-6
    # Pusher behind the target, pushing it towards the goal: the distance falls, the distractor stays.
    target, goal = env.target_object(), env.goal
    direction = (goal - target) / np.linalg.norm(goal - target)
    env.set_positions(pusher=target - 0.05 * direction)
    for _ in range(5):
        _, _, _, _, info = env.step(direction.astype(np.float32))
    assert info["goal_distance"] < info0["goal_distance"] - 0.05
    assert info["distractor_displacement"] < 1e-6
    env.close()


def test_objects_and_pusher_are_visible_where_they_are(env):
    for seed in range(8):
        env.reset(seed=seed)
        frame = env.render()
        red, green, blue = _patch(frame, env.target_object())
        assert red > green + 80 and red > blue + 80, f"seed {seed}: target {red, green, blue}"
        red, green, blue = _patch(frame, env.distractor())  # blue-and-white checks
        assert blue > red + 40 and blue > green + 20, f"seed {seed}: distractor {red, green, blue}"
        red, green, blue = frame[_pixel(env.pusher(), 64)].astype(int)
        assert green > red + 60 and green > blue + 60, f"seed {seed}: pusher {red, green, blue}"


def test_tasks_are_fixed_and_goal_images_show_the_target_at_its_goal():
    env = PusherEnv(task=0, image_size=64)
    assert NUM_TASKS >= 4
    for task in range(NUM_TASKS):
        env.task = task
        env.reset(seed=task)
        spec = TASKS[task]
        np.testing.assert_allclose(env.pusher(), spec.pusher, atol=1e-6)
        np.testing.assert_allclose(env.true_positions(), [spec.target, spec.distractor], atol=1e-6)
        start, goal = env.render(), env.goal_image()
        assert np.linalg.norm(np.subtract(spec.goal, spec.target)) >= MIN_TASK_DISTANCE >= 0.08
        # The target left its start and appears at its goal; the distractor is in both images.
        assert not np.array_equal(_patch(start, env.target_object()), _patch(goal, env.target_object()))
        red, green, blue = _patch(goal, env.goal)
        assert red > green + 80 and red > blue + 80, f"task {task}: goal pixel {red, green, blue}"
        np.testing.assert_array_equal(_patch(start, env.distractor()), _patch(goal, env.distractor()))
        # The pusher is drawn beside the target, touching it from the side the push came from.
        behind = env.goal_pusher()
        red, green, blue = goal[_pixel(behind, 64)].astype(int)
        assert green > red + 60 and green > blue + 60, f"task {task}: goal pusher {red, green, blue}"
        assert np.linalg.norm(behind - env.goal) == pytest.approx(PUSHER_RADIUS + TARGET_RADIUS, abs=0.003)
        assert float((behind - env.goal) @ (env.goal - env.target_object())) < 0
    env.close()


@pytest.mark.parametrize("task", range(NUM_TASKS))
def test_goal_image_is_the_last_frame_of_a_demonstration(task):
    """The scripted push reaches the goal; where it leaves the pusher is where the goal image shows it."""
    env = PusherEnv(task=task, image_size=64)
    env.reset(seed=0)
    steps = push_demo(env, max_steps=60)
    assert steps < 60 and env._info()["goal_distance"] < 0.005
    assert np.linalg.norm(env.pusher() - env.goal_pusher()) < 0.01
    assert env._info()["distractor_displacement"] < 0.005
    env.close()


def test_corner_goal_pose_is_an_option():
    env = PusherEnv(task=0, image_size=48, goal_pose="corner")
    env.reset(seed=0)
    np.testing.assert_array_equal(env.goal_pusher(), env.park_position())
    assert np.linalg.norm(env.park_position() - env.goal) > 0.1
    with pytest.raises(ValueError, match="goal_pose"):
        PusherEnv(goal_pose="side")  # type: ignore[arg-type]
    env.close()


def test_pusher_stays_in_its_range(env):
    env.reset(seed=0)
    for _ in range(20):
        obs = env.step(np.array([1.0, -1.0], dtype=np.float32))[0]
    assert env.observation_space.contains(obs)
    np.testing.assert_allclose(env.pusher(), [PUSHER_RANGE, -PUSHER_RANGE], atol=0.005)


def test_dpn_experiment_runs_the_oracle_tuned_setup_per_env():
    """`dpn experiment --env pusher|rope` defaults to the tasks and SAC settings tuned on the oracle;
    reacher's stay ExperimentConfig's own, and flags still win."""
    import tyro

    from dpn.experiment_defaults import ENV_SAC, env_defaults
    from dpn.experiment_plan import ExperimentConfig

    def parse(*argv: str) -> ExperimentConfig:
        return tyro.cli(ExperimentConfig, args=list(argv), default=env_defaults(argv))

    assert parse() == parse("--env", "reacher") == ExperimentConfig()
    pusher = parse("--env", "pusher")
    assert (pusher.tasks, pusher.rl_steps, pusher.learning_starts) == (
        ENV_SAC["pusher"].tasks,
        ENV_SAC["pusher"].rl_steps,
        ENV_SAC["pusher"].learning_starts,
    )
    assert all(
        np.linalg.norm(np.subtract(TASKS[int(t)].goal, TASKS[int(t)].target)) >= 0.08
        for t in pusher.tasks.split(",")
    )
    rope = parse("--env=rope", "--rl-steps", "7")
    assert rope.tasks == ENV_SAC["rope"].tasks and rope.rl_steps == 7
