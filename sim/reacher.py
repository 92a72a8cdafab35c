"""`dpn/Reacher-v0`: a planar 2-link arm, seen from above, that must reach a coloured block.

This is the paper's "Simulated Reaching" domain. Two properties matter more than realism:
the action must be recoverable from the two frames around it (the DPN planner is trained to
recover actions from images), and everything that defines the state must be visible at 64x64.
See docs/envs.md for the geometry, the tasks and measured numbers.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

import mujoco
import numpy as np
import numpy.typing as npt

from sim.mujoco_env import Array, MujocoEnv

XML_PATH = Path(__file__).with_name("assets") / "reacher.xml"
UPPER_ARM = 0.08  # shoulder -> elbow (m); must match the XML, checked at construction
FOREARM = 0.12  # elbow -> fingertip centre (m)
REACH = UPPER_ARM + FOREARM
MAX_JOINT_SPEED = 10.0  # rad/s, observation bound

# Fixed evaluation targets (x, y) in metres: 12 angles, radii cycling 0.15/0.10/0.18 so that
# both near and far targets are covered. All lie inside the reachable annulus [0.04, 0.20].
TASK_TARGETS: Array = np.array(
    [
        [0.150, 0.000],
        [0.087, 0.050],
        [0.090, 0.156],
        [0.000, 0.150],
        [-0.050, 0.087],
        [-0.156, 0.090],
        [-0.150, 0.000],
        [-0.087, -0.050],
        [-0.090, -0.156],
        [0.000, -0.150],
        [0.050, -0.087],
        [0.156, -0.090],
    ],
    dtype=np.float32,
)
NUM_TASKS = len(TASK_TARGETS)
# Random targets (task=None) are uniform over this annulus: away from the unreachable centre and
# the singular fully-stretched rim, and covering the fixed targets' radii.
RANDOM_TARGET_RADII = (0.06, 0.18)


def arm_points(qpos: npt.ArrayLike, per_link: int = 8) -> npt.NDArray[np.float64]:
    """Points spread evenly along the upper arm and the forearm: [..., 2 * per_link, 2] in metres.

    From the joint angles `qpos` [..., 2] (shoulder, elbow); point `per_link - 1` is the elbow and
    the last one the fingertip. Their mean distance between two poses is how far the whole arm is
    from where a goal image of it shows it (`dpn eval-metric --truth arm-pose`).
    """
    q = np.asarray(qpos, dtype=np.float64)
    elbow = UPPER_ARM * np.stack([np.cos(q[..., 0]), np.sin(q[..., 0])], axis=-1)
    reach = q[..., 0] + q[..., 1]
    tip = elbow + FOREARM * np.stack([np.cos(reach), np.sin(reach)], axis=-1)
    s = np.linspace(1 / per_link, 1, per_link)[:, None]
    return np.concatenate(
        [elbow[..., None, :] * s, elbow[..., None, :] + (tip - elbow)[..., None, :] * s], axis=-2
    )


def inverse_kinematics(target: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Joint angles (shoulder, elbow) that put the fingertip at `target` (elbow-positive branch).

    Targets outside the reachable annulus get the closest pose on its boundary."""
    x, y = (float(v) for v in np.asarray(target, dtype=np.float64)[:2])
    cos_elbow = (x * x + y * y - UPPER_ARM**2 - FOREARM**2) / (2 * UPPER_ARM * FOREARM)
    elbow = float(np.arccos(np.clip(cos_elbow, -1.0, 1.0)))
    shoulder = np.arctan2(y, x) - np.arctan2(FOREARM * np.sin(elbow), UPPER_ARM + FOREARM * np.cos(elbow))
    # Wrapped so that goal poses stay in the same [-pi, pi] range as reset poses.
    return np.array([(shoulder + np.pi) % (2 * np.pi) - np.pi, elbow])


class ReacherEnv(MujocoEnv):
    """Planar reacher. Observation `[cos q0, cos q1, sin q0, sin q1, qd0, qd1]`, action: torques in [-1, 1],
    `state()`: (qpos, qvel), float32 [4].

    Args:
        task: index of a fixed target in `TASK_TARGETS`, or None for a new random target per reset.
        image_size: side of the square rendered frames, in pixels.
        render_mode: "rgb_array" (frames as uint8 HxWx3) or None.
        frame_skip: physics steps (0.01 s each) per env step.
    """

    TRUE_POS_NAMES: ClassVar[tuple[str, ...]] = ("fingertip",)
    NUM_TASKS: ClassVar[int] = len(TASK_TARGETS)
    # Damping caps joint speed at gear/damping = 4 rad/s under full torque; the bound leaves
    # margin for coupling transients, and observations are clipped to it so they always lie in it.
    OBS_HIGH: ClassVar[Array] = np.array([1, 1, 1, 1, MAX_JOINT_SPEED, MAX_JOINT_SPEED], dtype=np.float32)

    def __init__(
        self,
        task: int | None = None,
        image_size: int = 64,
        render_mode: str | None = "rgb_array",
        frame_skip: int = 10,
    ) -> None:
        model = mujoco.MjModel.from_xml_path(str(XML_PATH))
        super().__init__(model, task, image_size, render_mode, frame_skip)
        self._fingertip_site = self.model.site("fingertip").id
        links = (self.model.body("forearm").pos[0], self.model.body("fingertip").pos[0])
        if not np.allclose(links, (UPPER_ARM, FOREARM)):
            raise RuntimeError(f"{XML_PATH} link lengths {links} differ from UPPER_ARM/FOREARM")

    @property
    def target(self) -> Array:
        """Current target (block centre) position (x, y) in metres."""
        return self.data.mocap_pos[0, :2].astype(np.float32)

    def fingertip(self) -> Array:
        """Fingertip centre position (x, y) in metres."""
        return self.data.site_xpos[self._fingertip_site, :2].astype(np.float32)

    def true_positions(self) -> Array:
        """Ground-truth points for evaluation, float32 [K, 2] in the order of TRUE_POS_NAMES."""
        return self.fingertip()[None]

    def episode_extras(self) -> dict[str, Array]:
        """Per-episode arrays that `dpn collect` stores besides the frames: the block's position."""
        return {"target_pos": self.target}

    def goal_qpos(self) -> npt.NDArray[np.float64]:
        """Joint angles that put the fingertip on the current target."""
        return inverse_kinematics(self.data.mocap_pos[0])

    def set_state(self, qpos: npt.ArrayLike, qvel: npt.ArrayLike) -> None:
        """Overwrite joint positions and velocities (e.g. to move the arm to the goal pose)."""
        self.data.qpos[:] = qpos
        self.data.qvel[:] = qvel
        mujoco.mj_forward(self.model, self.data)

    def _start_episode(self) -> None:
        if self.task is None:
            low, high = RANDOM_TARGET_RADII
            radius = np.sqrt(self.np_random.uniform(low**2, high**2))  # uniform over the annulus' area
            angle = self.np_random.uniform(-np.pi, np.pi)
            target = radius * np.array([np.cos(angle), np.sin(angle)])
        else:
            target = TASK_TARGETS[self.task].astype(np.float64)
        self.data.mocap_pos[0, :2] = target
        self.data.qpos[:] = self.np_random.uniform(-np.pi, np.pi, size=self.model.nq)
        mujoco.mj_forward(self.model, self.data)

    def _goal_key(self) -> tuple[float, float]:
        return (float(self.data.mocap_pos[0, 0]), float(self.data.mocap_pos[0, 1]))

    def _pose_goal(self, goal: mujoco.MjData) -> None:
        """The goal image: the current target with the fingertip on it and the arm at rest."""
        goal.mocap_pos[:] = self.data.mocap_pos
        goal.qpos[:] = self.goal_qpos()

    def _obs(self) -> Array:
        q, qd = self.data.qpos, self.data.qvel
        qd = np.clip(qd, -MAX_JOINT_SPEED, MAX_JOINT_SPEED)
        return np.concatenate([np.cos(q), np.sin(q), qd]).astype(np.float32)

    def _info(self) -> dict[str, Any]:
        fingertip = self.fingertip()
        distance = float(
            np.linalg.norm(self.data.site_xpos[self._fingertip_site, :2] - self.data.mocap_pos[0, :2])
        )
        return {"goal_distance": distance, "fingertip": fingertip}
