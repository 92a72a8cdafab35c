"""Any registered gymnasium env as a source of random-interaction episodes (`dpn collect --env gym:<id>`).

`GymSource` wraps an env made with `render_mode="rgb_array"` and a bounded Box action space so that
collection sees what it sees in our own envs: actions in [-1, 1]^A (mapped linearly onto the env's
`[low, high]`, the scale recorded in the manifest), square frames of `--size` pixels, the env's own
observation (flattened) as the state, and, when the user names a function with `--true-pos`, named
true points for evaluation. Frames the renderer cannot produce at that size are centre-cropped to a
square and resized with Pillow.
"""

from __future__ import annotations

import importlib
import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from PIL import Image

from sim.gym_control import JointStartPose, JointVelocityActions, JointVelocityControl
from sim.gym_views import TiledViews, parse_views

PREFIX = "gym:"
MAX_ATTEMPTS = 20
"""Episodes redrawn (with a new seed) when the env ends one early, before collection gives up."""
RESIZE = "Pillow, centre crop to a square then Image.Resampling.BOX (area average)"


class GymEnvError(ValueError):
    """A gym env, option or user function that collection cannot use; the message names the flag."""


def _short(exc: BaseException) -> str:
    """An exception from the user's code as one bounded line (a message never echoes input unbounded)."""
    text = str(exc).splitlines()[0] if str(exc) else ""
    return f"{type(exc).__name__}: {text[:300]}"


@dataclass(frozen=True)
class GymSpec:
    """How to build the env in any process (picklable: spawned collection workers rebuild it)."""

    env_id: str
    env_kwargs_json: str = "{}"
    imports: tuple[str, ...] = ()
    size: int = 64
    camera: str | None = None
    true_pos: str | None = None
    control: str = "env"  # "env": the env's own actions; "joint-velocity": target joint speeds
    joint_speed: float = 2.0  # with control "joint-velocity": the speed of a = 1
    start_pose: str = "env"  # "env": the env's own reset; "joint-uniform": sim.gym_control.JointStartPose
    views: str | None = None  # JSON list of free cameras tiled into one frame (sim/gym_views.py)

    @property
    def env_kwargs(self) -> dict[str, Any]:
        return dict(json.loads(self.env_kwargs_json))


def parse_env_kwargs(text: str) -> str:
    """`--env-kwargs` as canonical JSON of an object; GymEnvError naming the flag otherwise."""
    try:
        value = json.loads(text or "{}")
    except json.JSONDecodeError as exc:
        raise GymEnvError(f"--env-kwargs: not valid JSON ({exc.msg} at character {exc.pos})") from None
    if not isinstance(value, dict):
        raise GymEnvError(f"--env-kwargs: must be a JSON object, got a {type(value).__name__}")
    return json.dumps(value, sort_keys=True)


def import_modules(names: tuple[str, ...] | list[str]) -> None:
    """Import each `--import` module (one that registers the env, say); errors name the module."""
    for name in names:
        try:
            importlib.import_module(name)
        except Exception as exc:  # any failure of the user's module is a usage error, not ours
            raise GymEnvError(f"--import {name[:200]}: cannot be imported ({_short(exc)})") from None


def load_function(ref: str, flag: str) -> Callable[..., Any]:
    """`module:function` -> the function; GymEnvError naming `flag` when it is not one."""
    module_name, sep, attr = ref.partition(":")
    if not sep or not module_name or not attr:
        raise GymEnvError(f"{flag}: must be module:function, got {ref[:200]!r}")
    import_modules([module_name])
    fn = getattr(importlib.import_module(module_name), attr, None)
    if not callable(fn):
        raise GymEnvError(f"{flag}: module {module_name!r} has no function {attr!r}")
    return fn


def _render_kwargs(spec: GymSpec) -> dict[str, Any]:
    kwargs: dict[str, Any] = {"width": spec.size, "height": spec.size}
    if spec.camera is not None:
        if spec.camera.lstrip("-").isdigit():
            kwargs["camera_id"] = int(spec.camera)
        else:
            kwargs["camera_name"] = spec.camera
    return kwargs


class FreesRendererOnClose(gymnasium.Wrapper[Any, Any, Any, Any]):
    """close() that frees gymnasium's MuJoCo renderer in its own GL context.

    gymnasium's offscreen viewer destroys its GL context on close and leaves its `MjrContext` to the
    garbage collector, and `mjr_freeContext` deletes framebuffers and textures by id in whichever
    context is current when it runs: another env's, made since. That env then renders black frames
    for good (two envs made and closed in one process, then a third: tests/test_gym_env.py).
    mujoco.Renderer, which our own envs use, frees in its own context already.
    """

    def close(self) -> None:
        renderer = getattr(self.env.unwrapped, "mujoco_renderer", None)
        for viewer in list(getattr(renderer, "_viewers", {}).values()):
            context = getattr(viewer, "con", None)
            if context is not None and hasattr(viewer, "make_context_current"):
                viewer.make_context_current()
                context.free()
        super().close()


def make_gym_env(spec: GymSpec) -> tuple[gymnasium.Env[Any, Any], dict[str, Any]]:
    """The env rendering rgb_array frames, and the keyword arguments it was made with.

    The frame size and camera go to the constructor when it takes them (gymnasium's MuJoCo envs
    do); an env that refuses them is made without the size, and frames are resized instead.
    """
    import_modules(spec.imports)
    views = parse_views(spec.views) if spec.views is not None else None
    if views is not None and spec.camera is not None:
        raise GymEnvError("--views: renders its own cameras; give --views or --camera, not both")
    if spec.env_id not in gymnasium.registry:
        close = [k for k in gymnasium.registry if k.lower().startswith(spec.env_id.lower()[:4])][:8]
        hint = f" (similar: {', '.join(close)})" if close else ""
        raise GymEnvError(
            f"--env gym:{spec.env_id[:200]}: not a registered gymnasium id{hint}; "
            "--import the module that registers it"
        )
    base = {**spec.env_kwargs, "render_mode": "rgb_array"}
    render = _render_kwargs(spec)
    without_size = {k: v for k, v in render.items() if k not in ("width", "height")}
    # A size in --env-kwargs is the user's choice of renderer size: frames are then resized.
    attempts = [without_size] if {"width", "height"} & set(spec.env_kwargs) else [render, without_size]
    errors = []
    for extra in attempts:
        kwargs = {**base, **extra}
        try:
            env = gymnasium.make(spec.env_id, disable_env_checker=True, **kwargs)
        except TypeError as exc:  # the constructor does not take one of the render arguments
            errors.append(str(exc))
            continue
        except Exception as exc:
            raise GymEnvError(f"--env gym:{spec.env_id}: gymnasium.make failed ({_short(exc)})") from None
        try:
            _check_spaces(spec, env)
            _check_camera(spec, env)
        except GymEnvError:
            env.close()
            raise
        # gymnasium's MuJoCo renderer aims its free camera at the median of the geoms as they stand at
        # its first render: one render at a fixed reset gives every process (and dpn rl) one camera.
        env = FreesRendererOnClose(env)
        if views is not None:
            try:
                env = TiledViews(env, spec.size, views)
            except ValueError as exc:
                env.close()
                raise GymEnvError(f"{exc} (gym:{spec.env_id})") from None
        env.reset(seed=0)
        env.render()
        return env, {k: v for k, v in kwargs.items() if k != "render_mode"}
    flag = "--camera" if spec.camera is not None else "--env-kwargs"
    raise GymEnvError(f"{flag}: gym:{spec.env_id} refuses these arguments ({errors[-1][:300]})")


def _check_spaces(spec: GymSpec, env: gymnasium.Env[Any, Any]) -> None:
    modes = env.metadata.get("render_modes") or []
    if "rgb_array" not in modes:
        raise GymEnvError(
            f"--env gym:{spec.env_id}: does not render rgb_array frames (render modes: {modes})"
        )
    space = env.action_space
    if not isinstance(space, spaces.Box) or len(space.shape) != 1:
        raise GymEnvError(f"--env gym:{spec.env_id}: needs a 1-D Box action space, has {space}")
    if not (np.isfinite(space.low).all() and np.isfinite(space.high).all()):
        raise GymEnvError(
            f"--env gym:{spec.env_id}: its action space is unbounded, uniform actions need bounds"
        )


def _check_camera(spec: GymSpec, env: gymnasium.Env[Any, Any]) -> None:
    """A MuJoCo env's renderer falls back to its free camera on an unknown name and aborts the
    process on an id out of range: check the camera against the model first."""
    model = getattr(env.unwrapped, "model", None)
    if spec.camera is None or not hasattr(model, "ncam"):
        return
    import mujoco

    assert model is not None
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
    by_id = spec.camera.lstrip("-").isdigit()
    if not (-1 <= int(spec.camera) < model.ncam if by_id else spec.camera in names):
        have = f"cameras {names} (ids 0..{model.ncam - 1})" if names else "no cameras of its own"
        raise GymEnvError(
            f"--camera {spec.camera[:100]}: gym:{spec.env_id} has {have}; -1 is the free camera"
        )


def to_square(frame: np.ndarray, size: int) -> np.ndarray:
    """A uint8 RGB frame as [size, size, 3]: centre-cropped to a square, resized with Pillow if needed."""
    if frame.ndim == 2:
        frame = np.repeat(frame[..., None], 3, axis=-1)
    frame = frame[..., :3]
    h, w = frame.shape[:2]
    if (h, w) == (size, size):
        return np.ascontiguousarray(frame)
    side = min(h, w)
    top, left = (h - side) // 2, (w - side) // 2
    image = Image.fromarray(np.ascontiguousarray(frame[top : top + side, left : left + side]))
    return np.asarray(image.resize((size, size), Image.Resampling.BOX), dtype=np.uint8)


def scale_actions(actions: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Env actions in [low, high] -> [-1, 1]; a dimension with low == high maps to 0."""
    span = np.where(high > low, high - low, 1.0)
    return np.where(high > low, 2.0 * (actions - low) / span - 1.0, 0.0).astype(np.float32)


def unscale_actions(scaled: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """[-1, 1] -> the env's [low, high]: env action = low + (a + 1) / 2 * (high - low)."""
    return (low + (np.asarray(scaled, dtype=np.float64) + 1.0) / 2.0 * (high - low)).astype(np.float32)


class EpisodeEnded(Exception):
    """The env terminated or truncated before the episode's last action."""


class GymSource:
    """A gym env with the interface `sim.collect.collect_episode` uses for our own envs."""

    def __init__(self, spec: GymSpec) -> None:
        self.spec = spec
        self.true_pos_fn = load_function(spec.true_pos, "--true-pos") if spec.true_pos else None
        self.env, self.make_kwargs = make_gym_env(spec)
        self.joint_control: JointVelocityControl | None = None
        self.start_pose: JointStartPose | None = None
        try:
            if spec.control == "joint-velocity":
                # The wrapper `dpn rl` steps too: its actions are the target speeds in [-1, 1] themselves.
                self.env = JointVelocityActions(self.env, spec.joint_speed)
                self.joint_control = self.env.joint_control
            if spec.start_pose == "joint-uniform":
                self.start_pose = JointStartPose(self.env.unwrapped)
        except ValueError as exc:
            self.env.close()
            raise GymEnvError(f"{exc} (gym:{spec.env_id})") from None
        box = self.env.action_space
        assert isinstance(box, spaces.Box)  # make_gym_env checked it
        self.low, self.high = box.low.astype(np.float64), box.high.astype(np.float64)
        self.action_space = spaces.Box(-1.0, 1.0, shape=box.shape, dtype=np.float32)
        self._obs: Any = None
        self._ended = False
        self.TRUE_POS_NAMES: list[str] = []
        self.true_pos_dim: int | None = None
        unwrapped = self.env.unwrapped
        dt = getattr(unwrapped, "dt", None)  # MuJoCo envs have one; JSON has no NaN for the others
        self.dt = float(dt) if isinstance(dt, int | float) else None

    def reset(self, seed: int | None = None) -> None:
        self._obs, _ = self.env.reset(seed=seed)
        if self.start_pose is not None:
            self._obs = self.start_pose.apply()
        self._ended = False

    def step(self, action: np.ndarray) -> None:
        # An episode may end on its last action; only an action after the end spoils it.
        if self._ended:
            raise EpisodeEnded
        self._obs, _, terminated, truncated, _ = self.env.step(unscale_actions(action, self.low, self.high))
        self._ended = bool(terminated or truncated)

    def render(self) -> np.ndarray:
        frame = self.env.render()
        if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8 or frame.ndim not in (2, 3):
            raise GymEnvError(
                f"--env gym:{self.spec.env_id}: render() gave {type(frame).__name__}, not a uint8 image"
            )
        return to_square(frame, self.spec.size)

    def state(self) -> np.ndarray:
        space = self.env.observation_space
        flat = spaces.flatten(space, self._obs) if isinstance(space, spaces.Space) else self._obs
        return np.asarray(flat, dtype=np.float32).ravel()

    def true_positions(self) -> np.ndarray | None:
        """[K, 2 or 3] from the `--true-pos` function of the unwrapped env; None without one."""
        if self.true_pos_fn is None:
            return None
        try:
            points = self.true_pos_fn(self.env.unwrapped)
        except Exception as exc:
            raise GymEnvError(f"--true-pos {self.spec.true_pos}: raised {_short(exc)}") from None
        return self._check_points(points)

    def _check_points(self, points: Any) -> np.ndarray:
        flag = f"--true-pos {self.spec.true_pos}"
        if not isinstance(points, Mapping) or not points:
            raise GymEnvError(f"{flag}: must return a non-empty dict of name -> 2-D or 3-D point")
        names = [str(n) for n in points]
        array = np.stack([np.asarray(p, dtype=np.float64).ravel() for p in points.values()])
        if array.shape[1] not in (2, 3) or len({np.asarray(p).size for p in points.values()}) != 1:
            raise GymEnvError(f"{flag}: every point must have 2 or 3 coordinates, one count for all")
        if not np.isfinite(array).all():
            raise GymEnvError(f"{flag}: returned a non-finite point")
        if not self.TRUE_POS_NAMES:
            self.TRUE_POS_NAMES, self.true_pos_dim = names, int(array.shape[1])
        elif names != self.TRUE_POS_NAMES or array.shape[1] != self.true_pos_dim:
            raise GymEnvError(f"{flag}: returned other points than before ({names} vs {self.TRUE_POS_NAMES})")
        return array.astype(np.float32)

    def episode_extras(self) -> dict[str, np.ndarray]:
        return {}

    def close(self) -> None:
        self.env.close()

    @property
    def time_limit(self) -> int | None:
        """The env steps gymnasium's TimeLimit allows an episode (None: no limit)."""
        spec = getattr(self.env, "spec", None)
        limit = getattr(spec, "max_episode_steps", None)
        return int(limit) if isinstance(limit, int) else None

    def manifest_fields(self) -> dict[str, Any]:
        """What the manifest records about the env, its actions and its frames."""
        self.reset(seed=0)
        frame = self.env.render()
        assert isinstance(frame, np.ndarray)
        self.true_positions()  # fixes TRUE_POS_NAMES and the point dimension
        return {
            "env_kwargs": self.make_kwargs,
            "env_render_mode": "rgb_array",
            "imports": list(self.spec.imports),
            "camera": self.spec.camera,
            "views": None if self.spec.views is None else json.loads(self.spec.views),
            "rendered_size": list(frame.shape[:2]),
            "resize": None if frame.shape[:2] == (self.spec.size, self.spec.size) else RESIZE,
            "action_dim": int(self.low.shape[0]),
            "state_dim": int(self.state().shape[0]),
            "state": "the env's observation, flattened (gymnasium.spaces.flatten)",
            "action_scale": {
                "low": self.low.tolist(),
                "high": self.high.tolist(),
                "to_env": "env action = low + (a + 1) / 2 * (high - low)",
            }
            if self.joint_control is None
            else self.joint_control.manifest(),
            "start_pose": None if self.start_pose is None else self.start_pose.manifest(),
            "true_pos_fn": self.spec.true_pos,
            "true_pos_names": list(self.TRUE_POS_NAMES),
            "true_pos_dim": self.true_pos_dim,
            "dt": self.dt,
        }
