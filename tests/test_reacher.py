"""dpn/Reacher-v0: the arm's kinematics, observation and reward, visibility, tasks and action recoverability.

What every env shares (registration, env checkers, seeding, goal images, argument checks) is in
tests/sim/test_envs.py."""

from __future__ import annotations

import numpy as np
import pytest

from sim.reacher import (
    FOREARM,
    NUM_TASKS,
    RANDOM_TARGET_RADII,
    TASK_TARGETS,
    UPPER_ARM,
    ReacherEnv,
    arm_points,
    inverse_kinematics,
)

VIEW = 0.5  # metres across the image (orthographic camera fovy in the XML)


@pytest.fixture
def env():
    env = ReacherEnv(image_size=64)
    yield env
    env.close()


def _pixel(xy: np.ndarray, size: int) -> tuple[int, int]:
    """(row, col) of a world point in the top-down image: image up is +y, right is +x."""
    col = int((xy[0] + VIEW / 2) / VIEW * size)
    row = int((VIEW / 2 - xy[1]) / VIEW * size)
    return row, col


def test_arm_points_lie_on_the_simulated_arm(env):
    """`arm_points` (the arm-pose truth of `dpn eval-metric`) against MuJoCo's own kinematics."""
    rng = np.random.default_rng(3)
    qpos = rng.uniform(-np.pi, np.pi, size=(20, 2))
    points = arm_points(qpos)
    assert points.shape == (20, 16, 2)
    elbow_body = env.model.body("forearm").id
    for q, pts in zip(qpos, points, strict=True):
        env.set_state(q, np.zeros(2))
        np.testing.assert_allclose(pts[-1], env.fingertip(), atol=1e-5)
        np.testing.assert_allclose(pts[7], env.data.xpos[elbow_body, :2], atol=1e-5)
    # Evenly spread: every step along a link is that link's length / 8.
    steps = np.linalg.norm(np.diff(points, axis=1), axis=-1)
    np.testing.assert_allclose(steps[:, :7], UPPER_ARM / 8, atol=1e-9)
    np.testing.assert_allclose(steps[:, 8:], FOREARM / 8, atol=1e-9)


def test_the_arm_moves_most_at_the_elbow_or_the_fingertip():
    """docs/method.md, finding 15: a point's displacement is convex along each link, so between two
    poses no point of the arm moves farther than the elbow or the fingertip does."""
    rng = np.random.default_rng(4)
    a, b = (
        arm_points(rng.uniform(-np.pi, np.pi, (500, 2)), 32),
        arm_points(rng.uniform(-np.pi, np.pi, (500, 2)), 32),
    )
    moved = np.linalg.norm(a - b, axis=-1)  # [500, 64]
    ends = np.maximum(moved[:, 31], moved[:, 63])
    np.testing.assert_allclose(moved.max(axis=1), ends, rtol=1e-12)
    assert (moved[:, 63] < moved[:, 31]).any()  # the elbow is sometimes the farthest: not the tip alone


def test_observation_layout_reward_and_info(env):
    env.reset(seed=3)
    obs, reward, terminated, truncated, info = env.step(np.array([0.5, -0.5], dtype=np.float32))
    qpos, qvel = env.state()[:2], env.state()[2:]
    np.testing.assert_allclose(obs, np.concatenate([np.cos(qpos), np.sin(qpos), qvel]), atol=1e-6)
    np.testing.assert_allclose(info["fingertip"], env.fingertip())
    assert info["goal_distance"] == pytest.approx(
        float(np.linalg.norm(env.fingertip() - env.target)), abs=1e-6
    )
    assert reward == -info["goal_distance"]
    assert not terminated and not truncated


def test_reset_distribution(env):
    targets, qpos = [], []
    for seed in range(40):
        env.reset(seed=seed)
        targets.append(env.target)
        qpos.append(env.state()[:2])
        np.testing.assert_array_equal(env.state()[2:], 0.0)
    radii = np.linalg.norm(np.array(targets), axis=1)
    low, high = RANDOM_TARGET_RADII
    assert np.all((radii >= low - 1e-6) & (radii <= high + 1e-6))
    assert len({tuple(t) for t in targets}) == 40  # a new target every episode
    q = np.array(qpos)
    assert q.min() >= -np.pi and q.max() <= np.pi and q.std() > 1.0


def test_image_changes_when_arm_moves(env):
    env.reset(seed=1)
    before = env.render()
    env.step(np.array([1.0, 1.0], dtype=np.float32))
    after = env.render()
    assert before.shape == (64, 64, 3) and before.dtype == np.uint8
    assert np.count_nonzero(np.any(before != after, axis=-1)) > 20


def test_fingertip_and_block_are_visible_where_they_are(env):
    """The camera frames the workspace: the fingertip's and the block's colours sit at their positions."""
    for seed in range(10):
        env.reset(seed=seed)
        frame = env.render().astype(int)
        r, c = _pixel(env.fingertip(), 64)
        red, green, blue = frame[r, c]
        assert green > red + 60 and green > blue + 60, f"seed {seed}: fingertip pixel {frame[r, c]}"
    # Block alone: move the arm so that it points away from the target.
    env.reset(seed=0)
    away = np.arctan2(env.target[1], env.target[0]) + np.pi
    env.set_state([away, 0.0], [0.0, 0.0])
    frame = env.render().astype(int)
    r, c = _pixel(env.target, 64)
    red, green, blue = frame[r, c]
    assert red > green + 80 and red > blue + 80, f"block pixel {frame[r, c]}"


def test_tasks_are_fixed_and_reachable():
    assert NUM_TASKS >= 10 and len({tuple(t) for t in TASK_TARGETS}) == NUM_TASKS
    radii = np.linalg.norm(TASK_TARGETS, axis=1)
    assert np.all(radii > abs(FOREARM - UPPER_ARM) + 0.01) and np.all(radii < UPPER_ARM + FOREARM - 0.01)
    env = ReacherEnv(task=0, image_size=16)
    for task in range(NUM_TASKS):
        env.task = task
        env.reset(seed=task)
        np.testing.assert_allclose(env.target, TASK_TARGETS[task], atol=1e-6)
        env.set_state(inverse_kinematics(env.target), [0.0, 0.0])
        assert np.linalg.norm(env.fingertip() - env.target) < 1e-5
    env.close()


def test_action_recoverable_from_two_frames(env):
    """Overdamped joints: the displacement in one step follows that step's torque almost exactly."""
    rng = np.random.default_rng(0)
    actions, moves = [], []
    for seed in range(30):
        env.reset(seed=seed)
        for _ in range(10):
            action = rng.uniform(-1, 1, size=2).astype(np.float32)
            q0 = env.state()[:2]
            env.step(action)
            actions.append(action)
            moves.append(env.state()[:2] - q0)
    a, d = np.array(actions), np.array(moves)
    for joint in range(2):
        corr = np.corrcoef(a[:, joint], d[:, joint])[0, 1]
        assert corr >= 0.9, f"joint {joint}: corr(action, displacement) = {corr:.3f}"
    assert 0.2 < np.abs(d).max() < 0.6  # visible (about 0.4 rad at full torque), not wild
