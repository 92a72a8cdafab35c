"""`dpn/Rope-v0`: a gripper pushes a rope of 7 pearls on a table into a target shape.

This is the paper's "Simulated Rope Manipulation" domain, seen from straight above. Each pearl slides
on its own two slide joints (their damping is the table's friction, acting on every pearl), and
consecutive pearls are tied by tendons that cannot stretch beyond the pearl spacing but go slack,
so the rope bends freely and is pulled along when taut. The gripper is a mocap sphere: the action
is the position it goes to during the step (in a straight line at 1 m/s), so random uniform
actions are the appendix's "random gripper position at each step".
See docs/envs.md.
"""

from __future__ import annotations

from typing import Any, ClassVar, NamedTuple

import mujoco
import numpy as np
import numpy.typing as npt

from sim.mujoco_env import Array, MujocoEnv

NUM_PEARLS = 7
PEARL_RADIUS = 0.014
SPACING = 0.03  # tendon length limit: the largest centre distance of consecutive pearls (m)
SHAPE_SPACING = 0.029  # pearl spacing of generated shapes: just slack, so no tendon starts taut
PEARL_RANGE = 0.185  # |x|, |y| limit of every pearl centre (slide joint ranges)
GRIPPER_RADIUS = 0.016
GRIPPER_RANGE = 0.15  # action 1 is this far from the centre; inside PEARL_RANGE by two radii
GRIPPER_SPEED = 1.0  # m/s: fast enough to cross the workspace in one 0.5 s step, slow enough not
# to tunnel through a pearl (5 mm per 5 ms substep against a 30 mm gripper+pearl diameter)
PARK = 0.16  # the gripper waits at a corner (+-PARK, +-PARK) in goal images
MAX_OBS_SPEED = 2 * GRIPPER_RANGE / 0.5  # m/s per axis: the whole workspace in one default step
VIEW = 0.4  # metres across the image (orthographic camera fovy)


def rope_shape(
    turns: npt.ArrayLike, heading: float = 0.0, centre: tuple[float, float] = (0.0, 0.0)
) -> npt.NDArray[np.float64]:
    """Pearl centres [7, 2] of a rope whose segments turn by `turns` (5 angles, rad) one after another,
    the first segment pointing along `heading`, centred (mean of the pearls) on `centre`."""
    turns = np.asarray(turns, dtype=np.float64)
    if turns.shape != (NUM_PEARLS - 2,):
        raise ValueError(f"turns must hold {NUM_PEARLS - 2} angles, got shape {turns.shape}")
    angles = heading + np.concatenate([[0.0], np.cumsum(turns)])
    steps = SHAPE_SPACING * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    pearls = np.concatenate([np.zeros((1, 2)), np.cumsum(steps, axis=0)])
    return pearls - pearls.mean(axis=0) + np.asarray(centre)


class RopeTask(NamedTuple):
    """One fixed task: the rope's start pearl positions [7, 2], the gripper's start, and its goal.

    The goal is either a given shape (`goal`, shown with the gripper parked in a corner) or, when
    `demo` lists gripper positions, wherever that demonstration leaves the rope: the goal shape and
    the goal image are then the last state and frame of the demonstration, the gripper included."""

    name: str
    start: npt.NDArray[np.float64]
    goal: npt.NDArray[np.float64] | None
    gripper: tuple[float, float]
    demo: tuple[tuple[float, float], ...] = ()


def sweep_demo(
    start: tuple[float, float], towards: tuple[float, float], lift: float, sweeps: int = 6
) -> tuple[tuple[float, float], ...]:
    """Gripper positions that carry a straight rope centred on `start` a distance `lift` along the unit
    vector `towards` (across the rope): from one side of the workspace to the other, just behind
    the rope, each sweep a little further, so every pass lifts every pearl it runs under."""
    centre, across = np.asarray(start, dtype=np.float64), np.asarray(towards, dtype=np.float64)
    along = np.array([across[1], -across[0]])
    reach = PEARL_RADIUS + GRIPPER_RADIUS
    behind = [min(-reach - 0.005 + 0.022 * k, lift - reach) for k in range(sweeps + 1)]
    points = [
        centre + across * b + along * GRIPPER_RANGE * 0.93 * (-1) ** (k + 1) for k, b in enumerate(behind)
    ]
    return tuple((float(x), float(y)) for x, y in points)


_STRAIGHT = np.zeros(NUM_PEARLS - 2)
_UP = rope_shape(_STRAIGHT, centre=(0, -0.05))
_RIGHT = rope_shape(_STRAIGHT, heading=np.pi / 2, centre=(-0.06, 0))
# Shapes of constant turn (arcs: 5 x 0.6 rad, nearly a half circle) or of opposite turns (the S),
# headed so that they are symmetric about the y axis, like the straight rope along x they start from.
# Tasks 4 and 5 start 8 cm or more from a goal that a scripted demonstration reached.
TASKS: tuple[RopeTask, ...] = (
    RopeTask("straight", rope_shape(np.full(5, -0.6), heading=1.5), rope_shape(_STRAIGHT), (-0.14, -0.14)),
    RopeTask("arc", rope_shape(_STRAIGHT), rope_shape(np.full(5, 0.6), heading=-1.5), (-0.14, -0.14)),
    RopeTask(
        "S", rope_shape(_STRAIGHT), rope_shape([1.0, 1.0, 0.0, -1.0, -1.0], heading=-1.0), (-0.14, -0.14)
    ),
    RopeTask(
        "displaced",
        rope_shape(_STRAIGHT, centre=(0, -0.04)),
        rope_shape(_STRAIGHT, centre=(0, 0.06)),
        (-0.14, -0.14),
    ),
    RopeTask("swept up", _UP, None, (-0.14, -0.14), sweep_demo((0.0, -0.05), (0.0, 1.0), 0.10)),
    RopeTask("swept right", _RIGHT, None, (-0.14, -0.14), sweep_demo((-0.06, 0.0), (1.0, 0.0), 0.10)),
)
NUM_TASKS = len(TASKS)
TASK_NAMES = tuple(t.name for t in TASKS)
MIN_TASK_DISTANCE = 0.08  # tasks 3-5 start at least this far (mean pearl distance) from their goal

# Random shapes (task=None): turns uniform in +-RANDOM_TURN, centre within +-RANDOM_CENTRE.
RANDOM_TURN = 0.6
RANDOM_CENTRE = 0.06
MIN_GRIPPER_CLEARANCE = 0.04  # a random gripper start keeps this far (centres) from every pearl


def _pearl_colour(i: int) -> str:
    """Yellow at pearl 0 to purple at pearl 6: the ends differ, so the pearl order is visible."""
    t = i / (NUM_PEARLS - 1)
    yellow, purple = np.array([0.98, 0.80, 0.10]), np.array([0.55, 0.10, 0.60])
    return " ".join(f"{c:.3f}" for c in (1 - t) * yellow + t * purple) + " 1"


def rope_xml() -> str:
    """The MJCF of the scene; generated so that the pearl count and sizes come from the constants."""
    pearls = "\n".join(
        f"""    <body name="pearl{i}" pos="0 0 {PEARL_RADIUS}">
      <joint name="pearl{i}_x" type="slide" axis="1 0 0"/>
      <joint name="pearl{i}_y" type="slide" axis="0 1 0"/>
      <geom name="pearl{i}" type="sphere" size="{PEARL_RADIUS}" rgba="{_pearl_colour(i)}"/>
      <site name="pearl{i}"/>
    </body>"""
        for i in range(NUM_PEARLS)
    )
    tendons = "\n".join(
        f"""    <spatial name="link{i}" limited="true" range="0 {SPACING}" width="0.005" rgba="0.35 0.25 0.2 1">
      <site site="pearl{i}"/><site site="pearl{i + 1}"/>
    </spatial>"""
        for i in range(NUM_PEARLS - 1)
    )
    half = VIEW / 2
    # Pearls are 4.5 px wide at 64x64: 8-slice spheres look the same as finer ones and render 3x faster
    # under Mesa's software rasterizer. No shadows, no multisampling (see docs/envs.md).
    # No gravity and no table contact: everything moves in the plane, and the pearls' slide joints
    # carry the table friction as viscous damping (a pearl left at 1 m/s stops within ~2 cm and
    # 0.1 s). Frictionless contacts (condim 1): spheres only push along the normal anyway, and it
    # doubles the physics rate; without dry friction nothing but the gripper or a taut link moves
    # a resting pearl.
    return f"""<mujoco model="dpn_rope">
  <option timestep="0.005" integrator="implicitfast" gravity="0 0 0"/>
  <visual>
    <global offwidth="64" offheight="64"/>
    <quality shadowsize="0" offsamples="0" numslices="8" numstacks="4"/>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.35 0.35 0.35" specular="0 0 0"/>
  </visual>
  <default>
    <geom density="1000" condim="1" solref="0.01 1"/>
    <joint damping="0.5" limited="true" range="{-PEARL_RANGE} {PEARL_RANGE}"/>
  </default>
  <worldbody>
    <light pos="0 0 1" dir="0 0 -1" directional="true" castshadow="false" diffuse="0.3 0.3 0.3" specular="0 0 0"/>
    <camera name="top" pos="0 0 0.5" xyaxes="1 0 0 0 1 0" projection="orthographic" fovy="{VIEW}"/>
    <geom name="table" type="plane" size="{half} {half} {half}" rgba="0.80 0.80 0.78 1" contype="0" conaffinity="0"/>
    <body name="gripper" mocap="true" pos="0 0 {PEARL_RADIUS}">
      <geom name="gripper" type="sphere" size="{GRIPPER_RADIUS}" rgba="0.15 0.35 0.85 1"/>
    </body>
{pearls}
  </worldbody>
  <tendon>
{tendons}
  </tendon>
</mujoco>
"""


class RopeEnv(MujocoEnv):
    """Top-down rope pushing. Observation: the gripper's `[x, y, vx, vy]`, then the 7 pearls' `(x, y)`;
    action: where the gripper goes, in [-1, 1]²; `state()`: float32 [30], the gripper's x, y, then the
    pearls' (x, y) positions and (vx, vy) velocities.

    Args:
        task: index into `TASKS`, or None for a random start shape, goal shape and gripper start.
        image_size: side of the square rendered frames, in pixels.
        render_mode: "rgb_array" (frames as uint8 HxWx3) or None.
        frame_skip: physics steps (0.005 s each) per env step; the gripper moves, then the rope settles.
    """

    TRUE_POS_NAMES: ClassVar[tuple[str, ...]] = tuple(f"pearl{i}" for i in range(NUM_PEARLS))
    NUM_TASKS: ClassVar[int] = len(TASKS)
    OBS_HIGH: ClassVar[Array] = np.array(
        [GRIPPER_RANGE, GRIPPER_RANGE, MAX_OBS_SPEED, MAX_OBS_SPEED, *[PEARL_RANGE] * (2 * NUM_PEARLS)],
        dtype=np.float32,
    )

    def __init__(
        self,
        task: int | None = None,
        image_size: int = 64,
        render_mode: str | None = "rgb_array",
        frame_skip: int = 100,
    ) -> None:
        model = mujoco.MjModel.from_xml_string(rope_xml())
        super().__init__(model, task, image_size, render_mode, frame_skip)
        self._xy = np.array(
            [[self.model.joint(f"pearl{i}_{a}").qposadr[0] for a in "xy"] for i in range(NUM_PEARLS)]
        )
        self._goal = np.zeros((NUM_PEARLS, 2))
        self._gripper_velocity = np.zeros(2)
        self._demo_gripper = np.zeros(2)

    @property
    def goal(self) -> Array:
        """The goal shape: pearl centres float32 [7, 2] in metres."""
        return self._goal.astype(np.float32)

    def pearls(self) -> Array:
        """Pearl centres float32 [7, 2] in metres, pearl 0 (yellow) first."""
        return self.data.qpos[self._xy].astype(np.float32)

    def gripper(self) -> Array:
        """Gripper centre (x, y) in metres."""
        return self.data.mocap_pos[0, :2].astype(np.float32)

    def state(self) -> Array:
        """float32 [30]: the gripper's x, y, then the pearls' (x, y) positions and (vx, vy) velocities."""
        return np.concatenate([self.data.mocap_pos[0, :2], self.data.qpos, self.data.qvel]).astype(np.float32)

    def true_positions(self) -> Array:
        """float32 [7, 2]: the pearl centres (TRUE_POS_NAMES)."""
        return self.pearls()

    def episode_extras(self) -> dict[str, Array]:
        """Per-episode arrays that `dpn collect` stores besides the frames: the goal shape."""
        return {"goal_pearls": self.goal}

    def set_positions(
        self, pearls: npt.ArrayLike | None = None, gripper: npt.ArrayLike | None = None
    ) -> None:
        """Put the pearls [7, 2] and/or the gripper (x, y) somewhere, at rest."""
        if pearls is not None:
            self.data.qpos[self._xy] = np.asarray(pearls, dtype=np.float64).reshape(NUM_PEARLS, 2)
        if gripper is not None:
            self.data.mocap_pos[0, :2] = np.asarray(gripper, dtype=np.float64)[:2]
        self.data.qvel[:] = 0.0
        self._gripper_velocity[:] = 0.0
        mujoco.mj_forward(self.model, self.data)

    def _start_episode(self) -> None:
        if self.task is None:
            start, goal = self._random_shape(), self._random_shape()
            gripper = self._random_gripper(start)
        else:
            task = TASKS[self.task]
            start, gripper = task.start, np.array(task.gripper)
            goal = task.goal if task.goal is not None else self._demo_goal(task)
        self._goal = goal.copy()
        self.set_positions(start, gripper)

    def _demo_goal(self, task: RopeTask) -> npt.NDArray[np.float64]:
        """Play the task's demonstration in `goal_data`; its last state is the goal and its last frame
        the goal image (rendered by `goal_image()` from that same state)."""
        goal = self.goal_data
        mujoco.mj_resetData(self.model, goal)
        goal.qpos[self._xy] = task.start
        goal.mocap_pos[0, :2] = task.gripper
        mujoco.mj_forward(self.model, goal)
        for point in task.demo:
            self._move(goal, np.asarray(point, dtype=np.float64))
        self._demo_gripper = goal.mocap_pos[0, :2].copy()
        self._goal_cache = None
        return goal.qpos[self._xy].copy()

    def _act(self, action: npt.NDArray[Any]) -> None:
        start = self._move(self.data, action.astype(np.float64) * GRIPPER_RANGE)
        self._gripper_velocity = (self.data.mocap_pos[0, :2] - start) / self.dt

    def _move(self, data: mujoco.MjData, end: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """One step of `data`: the gripper goes to `end`; returns where it started."""
        start = data.mocap_pos[0, :2].copy()
        # A straight line at GRIPPER_SPEED (faster if a short frame_skip demands it: the gripper always
        # arrives), then it waits while the rope settles.
        moving = min(float(np.linalg.norm(end - start)) / (GRIPPER_SPEED * self.dt), 1.0)
        substeps = int(np.ceil(moving * self.frame_skip))
        for k in range(1, substeps + 1):
            data.mocap_pos[0, :2] = start + (k / substeps) * (end - start)
            mujoco.mj_step(self.model, data)
        if substeps < self.frame_skip:
            mujoco.mj_step(self.model, data, nstep=self.frame_skip - substeps)
        mujoco.mj_forward(self.model, data)  # positions-derived quantities describe this state
        return start

    def _goal_key(self) -> bytes:
        return self._goal.tobytes()

    def _pose_goal(self, goal: mujoco.MjData) -> None:
        """The goal image: the rope in the goal shape, at rest, with the gripper at `goal_gripper()`: where
        the task's demonstration left it (the demonstration's last frame), else waiting in a corner."""
        goal.qpos[self._xy] = self._goal
        goal.mocap_pos[0, :2] = self.goal_gripper()

    def goal_gripper(self) -> Array:
        """Where the goal image shows the gripper: where the demonstration ended, or `park_position()`."""
        demo = self.task is not None and bool(TASKS[self.task].demo)
        return self._demo_gripper.astype(np.float32) if demo else self.park_position()

    def park_position(self) -> Array:
        """The corner where the gripper waits in the goal image: the one farthest from the goal shape."""
        corners = np.array([[PARK, PARK], [PARK, -PARK], [-PARK, PARK], [-PARK, -PARK]])
        gaps = np.linalg.norm(corners[:, None] - self._goal[None], axis=-1).min(axis=1)
        return corners[int(np.argmax(gaps))].astype(np.float32)

    def _random_shape(self) -> npt.NDArray[np.float64]:
        rng = self.np_random
        for _ in range(1000):  # rejection sampling from self.np_random: deterministic under the seed
            shape = rope_shape(
                rng.uniform(-RANDOM_TURN, RANDOM_TURN, size=NUM_PEARLS - 2),
                heading=float(rng.uniform(-np.pi, np.pi)),
                centre=tuple(rng.uniform(-RANDOM_CENTRE, RANDOM_CENTRE, size=2)),
            )
            gaps = np.linalg.norm(shape[:, None] - shape[None], axis=-1)[np.triu_indices(NUM_PEARLS, 2)]
            if gaps.min() > 2.2 * PEARL_RADIUS:  # no pearls overlapping where the rope curls
                return shape
        raise RuntimeError("no random rope shape without overlapping pearls")  # practically impossible

    def _random_gripper(self, pearls: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        for _ in range(1000):
            gripper = self.np_random.uniform(-GRIPPER_RANGE, GRIPPER_RANGE, size=2)
            if np.linalg.norm(pearls - gripper, axis=1).min() >= MIN_GRIPPER_CLEARANCE:
                return gripper
        raise RuntimeError("no free gripper start")  # the rope covers a small part of the workspace

    def _obs(self) -> Array:
        xy = np.clip(self.data.mocap_pos[0, :2], -GRIPPER_RANGE, GRIPPER_RANGE)
        v = np.clip(self._gripper_velocity, -MAX_OBS_SPEED, MAX_OBS_SPEED)
        pearls = np.clip(self.data.qpos[self._xy].ravel(), -PEARL_RANGE, PEARL_RANGE)
        return np.concatenate([xy, v, pearls]).astype(np.float32)

    def _info(self) -> dict[str, Any]:
        distance = float(np.linalg.norm(self.data.qpos[self._xy] - self._goal, axis=1).mean())
        return {"goal_distance": distance, "gripper": self.gripper(), "pearls": self.pearls()}
