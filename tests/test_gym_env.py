"""`dpn collect --env gym:<id>` on gymnasium's own Pusher-v5 (tiny sizes), and every bad option."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, ClassVar

import gymnasium
import numpy as np
import pytest

from sim.collect import main
from sim.dataset import Dataset, SegmentSampler
from sim.gym_env import scale_actions, to_square, unscale_actions


class Dots(gymnasium.Env[dict[str, np.ndarray], np.ndarray]):
    """A tiny non-MuJoCo env: its renderer takes no size (30x40 frames), its observation is a Dict, and
    it ends half its episodes after 2 steps (collection redraws those)."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"]}

    def __init__(self, render_mode: str | None = None) -> None:
        self.render_mode = render_mode
        self.action_space = gymnasium.spaces.Box(-3.0, 3.0, (2,), np.float32)
        self.observation_space = gymnasium.spaces.Dict({"pos": gymnasium.spaces.Box(-9, 9, (2,), np.float32)})
        self.pos, self.t = np.zeros(2), 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        super().reset(seed=seed)
        self.pos, self.t = self.np_random.uniform(-1, 1, 2), 0
        return {"pos": self.pos.astype(np.float32)}, {}

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        self.pos, self.t = np.clip(self.pos + 0.1 * action, -9, 9), self.t + 1
        ended = self.t == 2 and bool(self.np_random.random() < 0.5)
        return {"pos": self.pos.astype(np.float32)}, 0.0, ended, False, {}

    def render(self) -> np.ndarray:
        frame = np.zeros((30, 40, 3), np.uint8)
        x = int(np.clip(20 + 5 * self.pos[0], 2, 37))
        frame[10:20, x - 2 : x + 2] = 255
        return frame


if "test/Dots-v0" not in gymnasium.registry:
    gymnasium.register("test/Dots-v0", entry_point=Dots)

PUSHER = [
    "--env",
    "gym:Pusher-v5",
    "--episodes",
    "3",
    "--length",
    "3",
    "--size",
    "24",
    "--shard-episodes",
    "2",
]
POINTS = "sim.gym_points:pusher_v5"


def _collect(out: Path, *extra: str) -> int:
    return main([*PUSHER, "--out", str(out), *extra])


@pytest.fixture(scope="module")
def pusher(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("gym") / "pusher"
    assert _collect(out, "--true-pos", POINTS) == 0
    return out


def test_pusher_dataset_round_trip(pusher: Path) -> None:
    ds = Dataset.open(pusher)
    meta = ds.manifest
    assert (meta["env"], meta["env_id"], meta["episodes"], meta["length"]) == (
        "gym:Pusher-v5",
        "Pusher-v5",
        3,
        3,
    )
    assert meta["env_kwargs"] == {"width": 24, "height": 24} and meta["resize"] is None
    assert (meta["action_dim"], meta["state_dim"]) == (7, 23)  # Pusher-v5's action and observation sizes
    assert meta["action_scale"]["low"] == [-2.0] * 7 and meta["action_scale"]["high"] == [2.0] * 7
    assert (meta["true_pos_names"], meta["true_pos_dim"]) == (["object", "fingertip"], 3)
    eps = ds.load()
    assert eps["images"].shape == (3, 4, 24, 24, 3) and eps["images"].dtype == np.uint8
    assert eps["true_pos"].shape == (3, 4, 2, 3)
    assert np.abs(eps["actions"]).max() <= 1.0 and np.abs(eps["actions"]).max() > 0.5
    # Each episode's layout is random (the object moves between resets), and the arm moves within one.
    assert np.ptp(eps["true_pos"][:, 0, 0, :2], axis=0).max() > 0.01
    assert np.abs(eps["true_pos"][:, -1, 1] - eps["true_pos"][:, 0, 1]).max() > 1e-4
    assert np.abs(np.diff(eps["images"].astype(int), axis=1)).max() > 0


def test_states_are_the_env_observation_replayed(pusher: Path) -> None:
    """Replaying the stored actions (unscaled) from the same reset gives the stored observations."""
    from sim.collect import episode_rngs

    eps = Dataset.open(pusher).load()
    env = gymnasium.make("Pusher-v5")
    reset_seed, _ = episode_rngs(0, 1)
    obs, _ = env.reset(seed=reset_seed)
    np.testing.assert_allclose(obs, eps["states"][1, 0], rtol=1e-5, atol=1e-6)
    low, high = env.action_space.low, env.action_space.high
    for t, action in enumerate(eps["actions"][1]):
        obs, *_ = env.step(unscale_actions(action, low, high))
        np.testing.assert_allclose(obs, eps["states"][1, t + 1], rtol=1e-4, atol=1e-5)
    env.close()


def test_same_seed_same_bytes_whatever_the_workers(pusher: Path, tmp_path: Path) -> None:
    # Two workers render the second shard in a fresh env: the camera must not depend on history.
    assert _collect(tmp_path / "again", "--true-pos", POINTS, "--workers", "2") == 0
    shards = json.loads((pusher / "dataset.json").read_text())["shards"]
    again = json.loads((tmp_path / "again" / "dataset.json").read_text())["shards"]
    assert [s["sha256"] for s in shards] == [s["sha256"] for s in again]


def test_frames_the_renderer_cannot_size_are_resized(tmp_path: Path) -> None:
    out = tmp_path / "wide"
    assert _collect(out, "--env-kwargs", '{"width": 40, "height": 30}', "--episodes", "1") == 0
    meta = Dataset.open(out).manifest
    assert meta["rendered_size"] == [30, 40] and meta["resize"].startswith("Pillow")
    assert Dataset.open(out).load()["images"].shape[2:] == (24, 24, 3)


def test_any_gym_env_registered_by_an_imported_module(tmp_path: Path) -> None:
    from sim.collect import episode_rngs

    out = tmp_path / "dots"
    # This module registers the env; its name is what pytest imported it as (tests.test_gym_env).
    args = ["--env", "gym:test/Dots-v0", "--import", __name__, "--episodes", "6", "--length", "3"]
    assert main([*args, "--size", "16", "--out", str(out)]) == 0
    meta = Dataset.open(out).manifest
    assert (meta["env_kwargs"], meta["rendered_size"], meta["resize"] is not None) == ({}, [30, 40], True)
    assert (meta["state_dim"], meta["action_dim"], meta["dt"], meta["imports"]) == (
        2,
        2,
        None,
        [__name__],
    )
    assert meta["action_scale"]["low"] == [-3.0, -3.0] and "true_pos" not in meta["arrays"]
    eps = Dataset.open(out).load()
    assert eps["images"].shape == (6, 4, 16, 16, 3) and eps["states"].shape == (6, 4, 2)
    # Episodes the env ended early were redrawn from another seed: their first state is not attempt 0's.
    env = Dots()
    first = [env.reset(seed=episode_rngs(0, i)[0])[0]["pos"] for i in range(6)]
    redrawn = [not np.allclose(first[i], eps["states"][i, 0]) for i in range(6)]
    assert 0 < sum(redrawn) < 6


def test_an_episode_may_end_on_its_last_action(tmp_path: Path) -> None:
    """TimeLimit truncating at the T-th step leaves a whole episode; one step earlier is refused (below)."""
    assert _collect(tmp_path / "limit", "--env-kwargs", '{"max_episode_steps": 3}', "--episodes", "1") == 0
    assert Dataset.open(tmp_path / "limit").load()["images"].shape[:2] == (1, 4)


def test_without_true_pos_training_data_but_no_eval(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from trainer.evaluate import main as eval_main
    from trainer.train import main as train_main

    out = tmp_path / "plain"
    assert _collect(out, "--episodes", "2") == 0
    ds = Dataset.open(out)
    assert ds.manifest["true_pos_names"] == [] and "true_pos" not in ds.manifest["arrays"]
    eps = ds.load()
    batch = SegmentSampler(eps, np.arange(2), horizon=2).sample(4, np.random.default_rng(0))
    assert batch.actions.shape == (4, 2, 7) and batch.true_start.shape == (4, 0, 2)
    repo = tmp_path / "models"
    assert train_main(["--method", "pixel", "--data", str(out), "--repo", str(repo)]) == 0
    capsys.readouterr()
    code = eval_main(
        ["--names", "pixel", "--repo", str(repo), "--data", str(out), "--out", str(tmp_path / "e")]
    )
    assert code == 2
    err = capsys.readouterr().err
    assert "has no true_pos" in err and "--true-pos module:function" in err


def bad_points(env: object) -> dict[str, list[float]]:
    return {"a": [0.0, 1.0, 2.0, 3.0]}


def raising_points(env: object) -> dict[str, list[float]]:
    raise RuntimeError("no points here\n" + "x" * 10_000)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--env", "gym:NoSuchEnv-v0"], "not a registered gymnasium id"),
        (["--env", "gym:"], "give the gymnasium id"),
        (["--env", "gym:CartPole-v1"], "needs a 1-D Box action space"),
        (["--env-kwargs", "{not json"], "--env-kwargs: not valid JSON"),
        (["--env-kwargs", "[1, 2]"], "--env-kwargs: must be a JSON object"),
        (["--env-kwargs", '{"no_such_argument": 1}'], "refuses these arguments"),
        (["--import", "no_such_module_xyz"], "--import no_such_module_xyz: cannot be imported"),
        (["--true-pos", "sim.gym_points"], "--true-pos: must be module:function"),
        (["--true-pos", "sim.gym_points:nothing"], "has no function 'nothing'"),
        (["--true-pos", f"{__name__}:bad_points"], "2 or 3 coordinates"),
        (["--true-pos", f"{__name__}:raising_points"], "raised RuntimeError: no points here"),
        (["--env-kwargs", '{"max_episode_steps": 2}'], "past gym:Pusher-v5's time limit of 2"),
        (
            ["--env-kwargs", '{"max_episode_steps": 5}', "--action-repeat", "2"],
            """= 6 env steps, past gym:Pusher-v5's time limit of 5; raise it with --env-kwargs '{"max_episode_steps": 6}'""",
        ),
        (["--env", "reacher", "--true-pos", POINTS], "--true-pos: only for --env gym:<id>"),
        (["--camera", "overhead"], "--camera overhead: gym:Pusher-v5 has no cameras of its own"),
        (["--camera", "3"], "--camera 3: gym:Pusher-v5 has no cameras of its own"),
    ],
)
def test_bad_options(
    args: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "bad"
    assert main([*PUSHER, "--out", str(out), *args]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.splitlines()[-1]) < 600
    assert not out.exists() and not list(tmp_path.glob(".bad.staging-*"))


def test_resize_and_action_scale() -> None:
    frame = np.zeros((30, 50, 3), np.uint8)
    frame[:, 10:40] = 200  # the centre square, which the crop keeps
    square = to_square(frame, 16)
    assert square.shape == (16, 16, 3) and square.min() == 200
    low, high = np.array([-2.0, 0.0, 1.0]), np.array([2.0, 1.0, 1.0])
    env_actions = np.array([[-2.0, 0.25, 1.0], [1.0, 1.0, 1.0]])
    scaled = scale_actions(env_actions, low, high)
    np.testing.assert_allclose(scaled, [[-1.0, -0.5, 0.0], [0.5, 1.0, 0.0]])
    np.testing.assert_allclose(unscale_actions(scaled, low, high), env_actions, atol=1e-6)


def test_joint_velocity_control_makes_the_joints_follow_the_action(tmp_path: Path) -> None:
    """A torque-driven arm collected with --control joint-velocity: each recorded action is the speed
    its joints reach (sim/gym_control.py), so qvel in the next state tracks action * joint_speed."""
    out = tmp_path / "reacher"
    argv = ["--env", "gym:Reacher-v5", "--episodes", "3", "--length", "6", "--size", "16"]
    control = ["--control", "joint-velocity", "--joint-speed", "3", "--action-repeat", "3"]
    assert main([*argv, *control, "--out", str(out)]) == 0
    ds = Dataset.open(out)
    assert ds.manifest["action_scale"]["kind"] == "joint-velocity"
    assert ds.manifest["action_scale"]["joint_speed"] == 3.0
    eps = ds.load()
    qvel = eps["states"][:, 1:, 6:8]  # Reacher-v5's observation: cos, sin, target, qvel, tip - target
    target = 3.0 * eps["actions"]
    # A P loop closing half the error per env step: within ~15 % after 3 steps, the coupling aside.
    assert np.abs(qvel - target).mean() < 0.25 * np.abs(target).mean()
    # The env's own torques, the same draws: the joints' speeds are anything but the actions'.
    assert main([*argv, "--action-repeat", "3", "--out", str(tmp_path / "torque")]) == 0
    torque = Dataset.open(tmp_path / "torque").load()["states"][:, 1:, 6:8]
    assert np.abs(torque - target).mean() > 0.5 * np.abs(target).mean()


JOINT_VELOCITY = ["--control", "joint-velocity"]
START_POSE = ["--start-pose", "joint-uniform"]


@pytest.mark.parametrize(
    ("option", "args", "message"),
    [
        (
            JOINT_VELOCITY,
            ["--env", "gym:test/Dots-v0", "--import", __name__],
            "needs a MuJoCo env with motors",
        ),
        (JOINT_VELOCITY, ["--env", "reacher"], "--control: only for --env gym:<id>"),
        (JOINT_VELOCITY, ["--env", "gym:Reacher-v5", "--joint-speed", "0"], "--joint-speed must be > 0"),
        (
            START_POSE,
            ["--env", "gym:test/Dots-v0", "--import", __name__],
            "needs a MuJoCo env with set_state",
        ),
        (START_POSE, ["--env", "pusher"], "--start-pose: only for --env gym:<id>"),
    ],
)
def test_arm_options_refuse_what_they_cannot_drive(
    option: list[str], args: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = [*args, *option, "--episodes", "2", "--length", "2", "--size", "16"]
    assert main([*argv, "--out", str(tmp_path / "bad")]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_start_pose_draws_each_episode_a_pose_inside_the_joint_ranges(tmp_path: Path) -> None:
    """--start-pose joint-uniform: Pusher-v5 starts straight (every joint at 0, elbow and wrist at a
    limit); each episode then starts at its own pose in the middle half of the ranges, at rest, and
    the recorded first state and frame are that pose's."""
    import mujoco

    from sim.gym_control import START_SHARE

    argv = ["--env", "gym:Pusher-v5", "--episodes", "4", "--length", "2", "--size", "16"]
    assert main([*argv, "--start-pose", "joint-uniform", "--out", str(tmp_path / "posed")]) == 0
    assert main([*argv, "--out", str(tmp_path / "own")]) == 0
    posed, own = Dataset.open(tmp_path / "posed"), Dataset.open(tmp_path / "own")
    assert posed.manifest["start_pose"]["kind"] == "joint-uniform" and own.manifest["start_pose"] is None
    start = posed.load()["states"][:, 0]  # Pusher-v5's observation: qpos[:7], qvel[:7], points
    assert np.abs(own.load()["states"][:, 0, :7]).max() < 0.02  # the env's own start: all but straight
    model = mujoco.MjModel.from_xml_path(
        str(Path(gymnasium.__file__).parent / "envs/mujoco/assets/pusher_v5.xml")
    )
    joints = model.actuator_trnid[:, 0]
    low, high = model.jnt_range[joints, 0], model.jnt_range[joints, 1]
    margin = (1 - START_SHARE) / 2 * (high - low)
    assert ((start[:, :7] >= low + margin - 1e-6) & (start[:, :7] <= high - margin + 1e-6)).all()
    assert np.abs(start[:, 7:14]).max() < 1e-6  # at rest
    assert len({tuple(np.round(q, 4)) for q in start[:, :7]}) == 4  # a pose per episode
    frames = posed.load()["images"][:, 0]
    assert not np.array_equal(frames[0], frames[1])


def test_a_closed_env_collected_later_leaves_the_next_ones_frames_alone() -> None:
    """gymnasium's viewer frees its MuJoCo render context only when collected, and that free deleted
    whatever env's framebuffer was current then (FreesRendererOnClose): frames stayed black after."""
    import gc

    from sim.gym_env import GymSource, GymSpec

    spec = GymSpec("Reacher-v5", size=24)
    closed = []
    for _ in range(2):
        source = GymSource(spec)
        source.reset(seed=0)
        source.render()
        source.close()
        closed.append(source)
    source = GymSource(spec)
    source.reset(seed=0)
    first = source.render()
    closed.clear()
    gc.collect()  # the closed envs' render contexts go now, while the new env's is current
    again = source.render()
    source.close()
    assert first.mean() > 10, "a Reacher-v5 frame is not black"
    np.testing.assert_array_equal(again, first)
