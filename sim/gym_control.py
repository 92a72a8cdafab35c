"""Joint-velocity control of a torque-driven MuJoCo arm: the random action is a target joint speed.

A torque sets a joint's acceleration, so one step of a torque-driven arm (gymnasium's Reacher-v5,
Pusher-v5) shows mostly the speed it already had, and the action's own share of the motion is a
second-order term (docs/data.md, "Torque-driven arms"). Our own envs act in velocity (docs/envs.md);
`dpn collect --control joint-velocity` gives a gym MuJoCo env the same: the recorded action
a in [-1, 1] is the target speed `a * joint_speed` (rad/s, or m/s on a slide joint) of each actuated
joint, and before every env step a proportional loop sets the motor's control so that the joint
closes `GAIN` of its speed error within that step:

    ctrl_i = clip(GAIN * M_ii / (gear_i * dt) * (v*_i - v_i), ctrlrange_i)

M_ii is the joint's diagonal of the mass matrix (armature included) at the current pose, dt the
env's step. Joints are coupled, so the loop is approximate; what it guarantees is that the frames
follow the action in the first order, the way DPN's planner reads them.
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium
import numpy as np

GAIN = 0.5  # share of the speed error closed per env step: stable (< 2) with coupling to spare


def motor_joints(model: Any, flag: str) -> np.ndarray:
    """The joint each actuator drives; ValueError naming `flag` unless every actuator drives one."""
    import mujoco

    if any(int(t) != mujoco.mjtTrn.mjTRN_JOINT for t in model.actuator_trntype):
        raise ValueError(f"{flag}: every actuator must drive a joint")
    return np.asarray(model.actuator_trnid[:, 0])


class JointVelocityControl:
    """Turns target joint speeds in [-1, 1] x joint_speed into the motors' controls, one env step at a time."""

    def __init__(self, unwrapped: Any, joint_speed: float) -> None:
        import mujoco

        model = getattr(unwrapped, "model", None)
        if model is None or not hasattr(unwrapped, "data") or model.nu == 0:
            raise ValueError("--control joint-velocity: needs a MuJoCo env with motors (env.unwrapped.model)")
        joints = motor_joints(model, "--control joint-velocity")
        if joint_speed <= 0:
            raise ValueError(f"--joint-speed must be > 0, got {joint_speed}")
        self._mujoco, self.model, self.data = mujoco, model, unwrapped.data
        self.dofs = model.jnt_dofadr[joints]
        self.gear = model.actuator_gear[:, 0].copy()
        self.low, self.high = model.actuator_ctrlrange[:, 0].copy(), model.actuator_ctrlrange[:, 1].copy()
        self.dt = float(unwrapped.dt)
        self.joint_speed = float(joint_speed)
        self._mass = np.zeros((model.nv, model.nv))

    def control(self, action: np.ndarray) -> np.ndarray:
        """The motors' controls that drive each joint toward `action * joint_speed` over one env step."""
        try:
            self._mujoco.mj_fullM(self.model, self.data, self._mass)  # MuJoCo 4: (m, d, dst)
        except TypeError:
            self._mujoco.mj_fullM(self.model, self._mass, self.data.qM)  # MuJoCo 3: (m, dst, qM)
        inertia = np.diag(self._mass)[self.dofs]
        target = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0) * self.joint_speed
        error = target - self.data.qvel[self.dofs]
        ctrl = GAIN * inertia / (self.gear * self.dt) * error
        return np.clip(ctrl, self.low, self.high).astype(np.float32)

    def manifest(self) -> dict[str, Any]:
        return {
            "kind": "joint-velocity",
            "joint_speed": self.joint_speed,
            "gain": GAIN,
            "meaning": "action a in [-1, 1]: target speed a * joint_speed of each actuated joint; "
            "ctrl = clip(gain * M_ii / (gear * dt) * (target - qvel), ctrlrange) before each env step",
        }


class JointVelocityActions(gymnasium.Wrapper[Any, np.ndarray, Any, Any]):
    """The env stepped in target joint speeds in [-1, 1], as `dpn collect --control joint-velocity`
    recorded its random actions: what `dpn rl --control joint-velocity` gives the policy to act in."""

    def __init__(self, env: gymnasium.Env[Any, Any], joint_speed: float) -> None:
        super().__init__(env)
        self.joint_control = JointVelocityControl(env.unwrapped, joint_speed)
        shape = env.action_space.shape
        assert shape is not None  # a motor per actuated joint: a 1-D Box
        self.action_space = gymnasium.spaces.Box(-1.0, 1.0, shape=shape, dtype=np.float32)

    def step(self, action: np.ndarray) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        return self.env.step(self.joint_control.control(action))


START_SHARE = 0.5  # the middle half of each joint's range: off its limits, the arm bent


class JointStartPose:
    """`dpn collect --start-pose joint-uniform`: after the env's own reset, every actuated joint's
    angle is drawn uniformly over the middle START_SHARE of its range, at rest.

    Gymnasium's arms start at one pose (Pusher-v5: straight, with its elbow and wrist at a joint
    limit), so random actions spend steps pushing into a limit, where the frames show nothing, and a
    roll about a straight link moves nothing in view (docs/data.md, "Where the arm starts").
    """

    def __init__(self, unwrapped: Any) -> None:
        model = getattr(unwrapped, "model", None)
        if model is None or not hasattr(unwrapped, "set_state") or not hasattr(unwrapped, "_get_obs"):
            raise ValueError(
                "--start-pose joint-uniform: needs a MuJoCo env with set_state and _get_obs (gymnasium's own)"
            )
        if model.nu == 0:
            raise ValueError("--start-pose joint-uniform: the env has no motors, so no arm to pose")
        joints = motor_joints(model, "--start-pose joint-uniform")
        # A joint without limits turns all the way round: its "range" is one turn.
        limited = model.jnt_limited[joints].astype(bool)
        low = np.where(limited, model.jnt_range[joints, 0], -np.pi)
        high = np.where(limited, model.jnt_range[joints, 1], np.pi)
        margin = (1.0 - START_SHARE) / 2.0 * (high - low)
        self.low, self.high = low + margin, high - margin
        self.qpos_index, self.dof_index = model.jnt_qposadr[joints], model.jnt_dofadr[joints]
        self.unwrapped = unwrapped

    def apply(self) -> Any:
        """Pose the arm from the env's own seeded generator (reset(seed) fixed it); the new observation."""
        env = self.unwrapped
        qpos, qvel = env.data.qpos.copy(), env.data.qvel.copy()
        qpos[self.qpos_index] = env.np_random.uniform(self.low, self.high)
        qvel[self.dof_index] = 0.0
        env.set_state(qpos, qvel)
        return env._get_obs()

    @staticmethod
    def manifest() -> dict[str, Any]:
        return {
            "kind": "joint-uniform",
            "share": START_SHARE,
            "meaning": "after the env's reset, each actuated joint's angle uniform over the middle "
            "share of its range (one turn if unlimited), its speed 0",
        }
