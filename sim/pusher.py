"""`dpn/Pusher-v0`: a velocity-controlled pusher must push a red cylinder to a goal amid a distractor box.

This is the paper's "Simulated Pushing" domain, seen from straight above. The pusher is a
free-floating end effector (a sphere on two slide joints) rather than an arm: the action is its
velocity, so the displacement between two frames is the action times a constant (recoverable from
images, as DPN's planner needs), and no arm links cover the objects. See docs/envs.md.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar, Literal, NamedTuple

import mujoco
import numpy as np
import numpy.typing as npt

from sim.mujoco_env import Array, MujocoEnv

XML_PATH = Path(__file__).with_name("assets") / "pusher.xml"
VIEW = 0.4  # metres across the image (the orthographic camera's fovy)
PUSHER_RANGE = 0.17  # |x|, |y| limit of the pusher centre (slide joint ranges in the XML)
OBJECT_RANGE = 0.165  # |x|, |y| limit of the object centres
MAX_SPEED = 0.3  # m/s at |action| = 1: motor gear / joint damping, checked against the XML
MAX_OBS_SPEED = 0.5  # m/s, observation bound (a margin above MAX_SPEED for contact transients)
PARK = 0.15  # goal_pose="corner": the pusher waits at one of the corners (+-PARK, +-PARK)
PUSHER_RADIUS, TARGET_RADIUS = 0.018, 0.026  # as in the XML
# goal_pose="push": the pusher ends a straight push touching the target from behind, with the small gap
# that `push_demo` leaves when it stops (measured in tests/test_pusher.py).
PUSH_GAP = 0.002
# The oracle's reward is -(target-to-goal + EFFECTOR_WEIGHT * pusher-to-where-the-goal-image-shows-it):
# both are visible in the goal image, so it is what a perfect image metric would give. The pusher
# term leads the pusher along the push before the target moves; it weighs less than the target so
# that reaching the goal pose without the target never pays.
EFFECTOR_WEIGHT = 0.5
GoalPose = Literal["push", "corner"]


class PusherTask(NamedTuple):
    """One fixed task: start positions (x, y) in metres of everything, and the target's goal."""

    pusher: tuple[float, float]
    target: tuple[float, float]
    distractor: tuple[float, float]
    goal: tuple[float, float]


# Each pushes the target 11 to 15 cm in a different direction, with the distractor beside the path.
TASKS: tuple[PusherTask, ...] = (
    PusherTask(pusher=(-0.13, 0.00), target=(-0.06, 0.00), distractor=(0.02, 0.09), goal=(0.07, -0.02)),
    PusherTask(pusher=(0.02, 0.13), target=(0.00, 0.06), distractor=(-0.09, -0.01), goal=(0.03, -0.07)),
    PusherTask(pusher=(0.13, -0.10), target=(0.07, -0.05), distractor=(0.09, 0.07), goal=(-0.04, 0.03)),
    PusherTask(pusher=(-0.10, -0.13), target=(-0.05, -0.07), distractor=(-0.11, 0.04), goal=(0.07, -0.10)),
)
NUM_TASKS = len(TASKS)
MIN_TASK_DISTANCE = 0.08  # every task's target starts at least this far from its goal

# Random episodes (task=None): the pusher starts near the centre and both objects start within a
# few centimetres of it, so random velocities (a ~7 cm random walk over 15 steps) often push them.
RANDOM_PUSHER_RANGE = 0.10
RANDOM_OBJECT_GAP = ((0.045, 0.07), (0.05, 0.09))  # centre distance to the pusher: target, distractor
RANDOM_OBJECT_RANGE = 0.14
RANDOM_GOAL_RANGE = 0.12
MIN_OBJECT_SEPARATION = 0.065  # centre to centre: the objects never start touching


def _joint_addr(model: mujoco.MjModel, *names: str) -> npt.NDArray[np.intp]:
    return np.array([model.joint(n).qposadr[0] for n in names], dtype=np.intp)


class PusherEnv(MujocoEnv):
    """Top-down pushing. Observation: the pusher's `[x, y, vx, vy]`, then the target's and the
    distractor's `(x, y)`; action: the pusher's velocity in [-1, 1]²; `state()`: (qpos, qvel), float32
    [16], qpos being the pusher's x, y, then x, y, yaw of the target and of the distractor.

    Args:
        task: index into `TASKS`, or None for random object, pusher and goal positions per reset.
        image_size: side of the square rendered frames, in pixels.
        render_mode: "rgb_array" (frames as uint8 HxWx3) or None.
        frame_skip: physics steps (0.005 s each) per env step.
        goal_pose: where `goal_image()` shows the pusher: "push", where a straight push of the target
            to its goal ends (behind the target, on the side it pushed from); "corner", parked in the
            corner farthest from the goal and the distractor (the first version's goal images).
    """

    TRUE_POS_NAMES: ClassVar[tuple[str, ...]] = ("target", "distractor")
    NUM_TASKS: ClassVar[int] = len(TASKS)
    OBS_HIGH: ClassVar[Array] = np.array(
        [PUSHER_RANGE, PUSHER_RANGE, MAX_OBS_SPEED, MAX_OBS_SPEED, *[OBJECT_RANGE] * 4], dtype=np.float32
    )

    def __init__(
        self,
        task: int | None = None,
        image_size: int = 64,
        render_mode: str | None = "rgb_array",
        frame_skip: int = 20,
        goal_pose: GoalPose = "push",
    ) -> None:
        model = mujoco.MjModel.from_xml_path(str(XML_PATH))
        super().__init__(model, task, image_size, render_mode, frame_skip)
        if goal_pose not in ("push", "corner"):
            raise ValueError(f"goal_pose must be 'push' or 'corner', got {goal_pose!r}")
        self.goal_pose = goal_pose
        m = self.model
        self._pusher = _joint_addr(m, "pusher_x", "pusher_y")
        self._target = _joint_addr(m, "target_x", "target_y")
        self._distractor = _joint_addr(m, "distractor_x", "distractor_y", "distractor_rot")
        self._pusher_dof = np.array([m.joint(n).dofadr[0] for n in ("pusher_x", "pusher_y")])
        speed = m.actuator_gear[:, 0] / m.dof_damping[self._pusher_dof]
        if not np.allclose(speed, MAX_SPEED):
            raise RuntimeError(f"{XML_PATH}: pusher speed gear/damping {speed} differs from MAX_SPEED")
        self._goal = np.zeros(2)
        self._distractor_start = np.zeros(3)
        self._target_start = np.zeros(2)

    @property
    def goal(self) -> Array:
        """Where the target object must go, (x, y) in metres."""
        return self._goal.astype(np.float32)

    def pusher(self) -> Array:
        """Pusher centre (x, y) in metres."""
        return self.data.qpos[self._pusher].astype(np.float32)

    def target_object(self) -> Array:
        """Target object centre (x, y) in metres."""
        return self.data.qpos[self._target].astype(np.float32)

    def distractor(self) -> Array:
        """Distractor centre (x, y) in metres."""
        return self.data.qpos[self._distractor[:2]].astype(np.float32)

    def true_positions(self) -> Array:
        """float32 [2, 2]: the target object's and the distractor's centres (TRUE_POS_NAMES)."""
        return np.stack([self.target_object(), self.distractor()])

    def episode_extras(self) -> dict[str, Array]:
        """Per-episode arrays that `dpn collect` stores besides the frames: the goal position."""
        return {"goal_pos": self.goal}

    def set_positions(
        self,
        pusher: npt.ArrayLike | None = None,
        target: npt.ArrayLike | None = None,
        distractor: npt.ArrayLike | None = None,
    ) -> None:
        """Move the pusher and/or objects (x, y) to given positions, at rest."""
        for addr, xy in ((self._pusher, pusher), (self._target, target), (self._distractor[:2], distractor)):
            if xy is not None:
                self.data.qpos[addr] = np.asarray(xy, dtype=np.float64)[:2]
        self.data.qvel[:] = 0.0
        mujoco.mj_forward(self.model, self.data)

    def _start_episode(self) -> None:
        if self.task is None:
            pusher, target, distractor, yaw, goal = self._random_layout()
        else:
            task = TASKS[self.task]
            pusher, target, distractor, goal = (np.array(v) for v in task)
            yaw = 0.0
        self.data.qpos[self._pusher] = pusher
        self.data.qpos[self._target] = target
        self.data.qpos[self._distractor] = (*distractor, yaw)
        self._goal = np.asarray(goal, dtype=np.float64)
        self._distractor_start = self.data.qpos[self._distractor].copy()
        self._target_start = self.data.qpos[self._target].copy()
        mujoco.mj_forward(self.model, self.data)

    def _reward(self, info: dict[str, Any]) -> float:
        return -(info["goal_distance"] + EFFECTOR_WEIGHT * info["pusher_goal_distance"])

    def _goal_key(self) -> tuple[float, ...]:
        return (*self._goal, *self._distractor_start, *self._target_start)

    def _pose_goal(self, goal: mujoco.MjData) -> None:
        """The goal image: the target object at its goal, the distractor where it started and the pusher
        at `goal_pusher()`, the last frame of a push that reached the goal (or parked in a corner)."""
        goal.qpos[self._pusher] = self.goal_pusher()
        goal.qpos[self._target] = self._goal
        goal.qpos[self._distractor] = self._distractor_start

    def push_direction(self) -> npt.NDArray[np.float64]:
        """The axis (a unit vector along x or y) of the last, longer leg of `push_demo`'s push.

        Table friction acts on each object slide separately, so a push turned less than ~35° from
        an axis moves the target along that axis only: a demonstration pushes along one axis, then
        the other, and ends behind the target on the axis that needed the longer push."""
        push = self._goal - self._target_start
        axis = int(np.argmax(np.abs(push)))
        direction = np.zeros(2)
        direction[axis] = 1.0 if push[axis] >= 0 else -1.0
        return direction

    def goal_pusher(self) -> Array:
        """Where the goal image shows the pusher: touching the target at its goal from the side of
        the straight push from the target's start ("push"), or `park_position()` ("corner")."""
        if self.goal_pose == "corner":
            return self.park_position()
        behind = self._goal - (PUSHER_RADIUS + TARGET_RADIUS + PUSH_GAP) * self.push_direction()
        return np.clip(behind, -PUSHER_RANGE, PUSHER_RANGE).astype(np.float32)

    def park_position(self) -> Array:
        """The corner where the pusher waits in the goal image: farthest from the goal and the distractor."""
        corners = np.array([[sx * PARK, sy * PARK] for sx in (-1, 1) for sy in (-1, 1)])
        clearance = np.minimum(
            np.linalg.norm(corners - self._goal, axis=1),
            np.linalg.norm(corners - self._distractor_start[:2], axis=1),
        )
        return corners[int(np.argmax(clearance))].astype(np.float32)

    def _random_layout(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, np.ndarray]:
        rng = self.np_random
        pusher = rng.uniform(-RANDOM_PUSHER_RANGE, RANDOM_PUSHER_RANGE, size=2)

        def near_pusher(gap: tuple[float, float], avoid: np.ndarray | None) -> np.ndarray:
            # Rejection sampling from self.np_random: deterministic under the reset seed.
            for _ in range(1000):
                angle, radius = rng.uniform(-np.pi, np.pi), rng.uniform(*gap)
                xy = pusher + radius * np.array([np.cos(angle), np.sin(angle)])
                inside = np.all(np.abs(xy) <= RANDOM_OBJECT_RANGE)
                if inside and (avoid is None or np.linalg.norm(xy - avoid) >= MIN_OBJECT_SEPARATION):
                    return xy
            raise RuntimeError("no free object position near the pusher")  # geometrically impossible

        target = near_pusher(RANDOM_OBJECT_GAP[0], None)
        distractor = near_pusher(RANDOM_OBJECT_GAP[1], target)
        yaw = float(rng.uniform(-np.pi / 4, np.pi / 4))
        while True:  # a goal the distractor does not cover, so the goal image shows the target
            goal = rng.uniform(-RANDOM_GOAL_RANGE, RANDOM_GOAL_RANGE, size=2)
            if np.linalg.norm(goal - distractor) >= MIN_OBJECT_SEPARATION:
                return pusher, target, distractor, yaw, goal

    def _obs(self) -> Array:
        xy = np.clip(self.data.qpos[self._pusher], -PUSHER_RANGE, PUSHER_RANGE)
        v = np.clip(self.data.qvel[self._pusher_dof], -MAX_OBS_SPEED, MAX_OBS_SPEED)
        objects = np.clip(self.true_positions().ravel(), -OBJECT_RANGE, OBJECT_RANGE)
        return np.concatenate([xy, v, objects]).astype(np.float32)

    def _info(self) -> dict[str, Any]:
        target = self.data.qpos[self._target]
        moved = self.data.qpos[self._distractor[:2]] - self._distractor_start[:2]
        return {
            "goal_distance": float(np.linalg.norm(target - self._goal)),
            "distractor_displacement": float(np.linalg.norm(moved)),
            "pusher_goal_distance": float(np.linalg.norm(self.data.qpos[self._pusher] - self.goal_pusher())),
            "pusher": self.pusher(),
            "target_object": self.target_object(),
        }


def push_action(env: PusherEnv, tolerance: float = 0.005) -> Array:
    """A scripted pusher: push the target along the shorter axis of its way to the goal, then along the
    longer one (`push_direction()`), going round the target to get behind it for each leg."""
    pusher, target = env.pusher().astype(np.float64), env.target_object().astype(np.float64)
    left = env.goal - target
    major = int(np.argmax(np.abs(env.push_direction())))
    axis = 1 - major if abs(left[1 - major]) > tolerance else major
    direction = np.zeros(2)
    direction[axis] = np.sign(left[axis]) or 1.0
    reach = PUSHER_RADIUS + TARGET_RADIUS
    offset = pusher - target
    along = float(offset @ direction)
    side = offset - along * direction
    step = MAX_SPEED * env.dt  # metres per step at |action| = 1
    if along < -0.5 * reach and np.linalg.norm(side) < 0.25 * reach:  # behind it: push
        # Half speed: a cylinder pushed at full speed runs ahead of the sphere and overshoots.
        forward = direction * 0.5 * min(1.0, abs(left[axis]) / step)
        action = (target - direction * reach - pusher) / step + forward
    else:  # go behind it, round its side if the way there would run into it
        aim = target - direction * (reach + 0.03)
        gap = float(np.linalg.norm(side))
        if along > -reach and gap < reach + 0.01:  # beside or ahead of it: first step out sideways
            normal = side / gap if gap > 1e-6 else direction[::-1]
            aim = target + normal * (reach + 0.02) + direction * along
        action = (aim - pusher) / step
    return np.clip(action, -1.0, 1.0).astype(np.float32)


def push_demo(env: PusherEnv, max_steps: int = 100, tolerance: float = 0.005) -> int:
    """Run `push_action` from the env's current state until the target is within `tolerance` of its
    goal (or `max_steps`); returns the steps taken. The state it ends in is what `goal_image()` shows."""
    for steps in range(max_steps):
        if env._info()["goal_distance"] < tolerance:
            return steps
        env.step(push_action(env))
    return max_steps
