"""dpn/Rope-v0: the gripper action and pearl reward, rope physics, visibility, tasks and demonstrations.

What every env shares (registration, env checkers, seeding, goal images, argument checks, the collect
round trip) is in tests/sim/test_envs.py."""

from __future__ import annotations

import numpy as np
import pytest

from sim.collect import collect_episode
from sim.rope import (
    GRIPPER_RANGE,
    MIN_TASK_DISTANCE,
    NUM_PEARLS,
    NUM_TASKS,
    PEARL_RADIUS,
    PEARL_RANGE,
    SPACING,
    TASK_NAMES,
    TASKS,
    VIEW,
    RopeEnv,
    rope_shape,
)


@pytest.fixture
def env():
    env = RopeEnv(image_size=64)
    yield env
    env.close()


def _pixel(xy: np.ndarray, size: int) -> tuple[int, int]:
    """(row, col) of a world point in the top-down image: image up is +y, right is +x."""
    col = int((xy[0] + VIEW / 2) / VIEW * size)
    row = int((VIEW / 2 - xy[1]) / VIEW * size)
    return row, col


def _to_action(xy) -> np.ndarray:
    return (np.asarray(xy, dtype=np.float32) / GRIPPER_RANGE).astype(np.float32)


def test_action_is_where_the_gripper_goes_and_reward_is_the_pearl_distance(env):
    obs, _ = env.reset(seed=3)
    # The policy sees the gripper and every pearl: the same state whichever reward it learns from.
    np.testing.assert_allclose(obs[4:], env.pearls().ravel(), atol=1e-6)
    start = env.gripper()
    obs, reward, terminated, truncated, info = env.step(np.array([0.5, -1.0], dtype=np.float32))
    np.testing.assert_allclose(env.gripper(), [0.5 * GRIPPER_RANGE, -GRIPPER_RANGE], atol=1e-6)
    np.testing.assert_allclose(obs[:4], [*env.gripper(), *((env.gripper() - start) / env.dt)], atol=1e-5)
    np.testing.assert_allclose(obs[4:], env.pearls().ravel(), atol=1e-6)
    expected = np.linalg.norm(env.pearls() - env.goal, axis=1).mean()
    assert info["goal_distance"] == pytest.approx(float(expected), abs=1e-6)
    assert reward == -info["goal_distance"] and not terminated and not truncated
    np.testing.assert_array_equal(env.true_positions(), env.pearls())


def test_random_data_stable_rope_moving_and_gripper_displacement_recoverable(env):
    """As `dpn collect` makes it: the gripper arrives where it is sent, the rope stays a rope (no
    stretched links, no pearls inside each other, all on the table) and is pushed in most episodes."""
    commanded, realised, rope_moved = [], [], []
    for index in range(12):
        ep = collect_episode(env, seed=0, index=index, length=10)
        gripper, pearls = ep["states"][:, :2], ep["true_pos"]
        commanded.append(ep["actions"] * GRIPPER_RANGE - gripper[:-1])
        realised.append(np.diff(gripper, axis=0))
        assert np.isfinite(ep["states"]).all()
        links = np.linalg.norm(np.diff(pearls, axis=1), axis=-1)
        assert links.max() < SPACING + 0.002, f"episode {index}: a link stretched to {links.max():.4f} m"
        gaps = np.linalg.norm(pearls[:, :, None] - pearls[:, None], axis=-1)[
            :, *np.triu_indices(NUM_PEARLS, 1)
        ]
        assert gaps.min() > 2 * PEARL_RADIUS - 0.004, f"episode {index}: pearls overlap ({gaps.min():.4f} m)"
        assert np.abs(pearls).max() <= PEARL_RANGE + 0.002
        assert np.abs(ep["states"][-1, 2 + 2 * NUM_PEARLS :]).max() < 0.05  # settled by the frame
        rope_moved.append(np.linalg.norm(pearls[-1] - pearls[0], axis=-1).mean() > 0.01)
    c, r = np.concatenate(commanded), np.concatenate(realised)
    for axis in range(2):
        corr = np.corrcoef(c[:, axis], r[:, axis])[0, 1]
        assert corr >= 0.9, f"axis {axis}: corr(commanded, realised displacement) = {corr:.3f}"
    assert np.mean(rope_moved) >= 0.5, f"the rope moved in only {np.mean(rope_moved):.0%} of episodes"


def test_distance_ignores_the_gripper_alone_and_follows_a_push():
    env = RopeEnv(task=3, image_size=32)  # straight rope along y = -0.04, goal 10 cm above it
    _, info0 = env.reset(seed=0)
    before = env.pearls()
    for xy in ((0.14, -0.14), (0.14, 0.14), (-0.14, 0.14), (-0.14, -0.12)):  # around, never across
        _, _, _, _, info = env.step(_to_action(xy))
    np.testing.assert_allclose(env.pearls(), before, atol=1e-6)
    assert info["goal_distance"] == pytest.approx(info0["goal_distance"], abs=1e-6)
    # From below the rope's middle, straight up through where it lies: it is pushed towards the goal.
    env.set_positions(gripper=(0.0, -0.12))
    _, _, _, _, info = env.step(_to_action((0.0, 0.04)))
    assert info["goal_distance"] < info0["goal_distance"] - 0.03
    env.close()


def test_rope_is_visible_with_distinguishable_ends(env):
    for seed in range(6):
        env.reset(seed=seed)
        frame = env.render().astype(int)
        first, last = env.pearls()[0], env.pearls()[-1]
        red, green, blue = frame[_pixel(first, 64)]
        assert red > blue + 80 and green > blue + 60, f"seed {seed}: pearl 0 {red, green, blue} is not yellow"
        red, green, blue = frame[_pixel(last, 64)]
        assert red > green + 40 and blue > green + 40, (
            f"seed {seed}: pearl 6 {red, green, blue} is not purple"
        )
        red, green, blue = frame[_pixel(env.gripper(), 64)]
        assert blue > red + 60 and blue > green + 40, f"seed {seed}: gripper {red, green, blue} is not blue"


def test_tasks_are_the_shapes_and_goal_images_show_them():
    assert TASK_NAMES == ("straight", "arc", "S", "displaced", "swept up", "swept right") and NUM_TASKS == 6
    env = RopeEnv(task=0, image_size=64)
    for task in range(NUM_TASKS):
        env.task = task
        _, info = env.reset(seed=task)
        np.testing.assert_allclose(env.pearls(), TASKS[task].start, atol=1e-6)
        if TASKS[task].goal is not None:
            np.testing.assert_allclose(env.goal, TASKS[task].goal, atol=1e-6)
        assert info["goal_distance"] > (MIN_TASK_DISTANCE if task >= 3 else 0.02)
        start, goal = env.render(), env.goal_image()
        moved = np.linalg.norm(env.goal - env.pearls(), axis=1) > PEARL_RADIUS
        assert moved.sum() >= 2
        for pearl in np.flatnonzero(moved):  # where a pearl goes, the goal image differs from the start
            r, c = _pixel(env.goal[pearl], 64)
            assert np.any(start[r, c] != goal[r, c]), f"task {task}: pearl {pearl} not seen at its goal"
        red, green, blue = goal[_pixel(env.goal_gripper(), 64)].astype(int)
        assert blue > red + 60 and blue > green + 40, f"task {task}: goal gripper {red, green, blue}"
        if not TASKS[task].demo:
            np.testing.assert_array_equal(env.goal_gripper(), env.park_position())
            assert np.linalg.norm(env.goal - env.park_position(), axis=1).min() > 0.1
    env.close()


@pytest.mark.parametrize("task", [4, 5])
def test_demonstration_tasks_goal_is_the_demonstrations_last_frame(task):
    """Playing the demonstration in the episode ends exactly in the goal state and the goal frame,
    the gripper beside the rope where the last sweep left it."""
    env = RopeEnv(task=task, image_size=64)
    _, info = env.reset(seed=0)
    assert info["goal_distance"] >= MIN_TASK_DISTANCE
    assert len(TASKS[task].demo) <= 10  # fits an episode (the TimeLimit)
    for point in TASKS[task].demo:
        *_, info = env.step(_to_action(point))
    assert info["goal_distance"] < 1e-6
    np.testing.assert_allclose(env.gripper(), env.goal_gripper(), atol=1e-6)
    np.testing.assert_array_equal(env.render(), env.goal_image())
    gap = np.linalg.norm(env.goal - env.gripper(), axis=1).min()
    assert PEARL_RADIUS < gap < 0.1  # beside the rope, not in a corner
    links = np.linalg.norm(np.diff(env.goal, axis=0), axis=1)
    assert links.max() < SPACING + 0.001  # a reachable, physical goal shape
    env.close()


def test_rope_shape_checks_its_input():
    np.testing.assert_allclose(rope_shape(np.zeros(5)).mean(axis=0), 0.0, atol=1e-12)
    with pytest.raises(ValueError, match="turns"):
        rope_shape(np.zeros(6))
