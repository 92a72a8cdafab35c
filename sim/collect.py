"""`dpn collect`: random-interaction episodes into a dataset folder (see sim/dataset.py).

Each episode resets the env to a random layout (reacher: block and arm pose; pusher: pusher, target
object, distractor and goal; rope: rope shape, goal shape and gripper) and applies T uniformly random
actions, keeping the T+1 frames around them. Uniform actions are each env's random policy of the
paper's appendix: random torques (reacher), random end-effector velocities (pusher), a random gripper
position at each step (rope: the action is where the gripper goes). Episode i is generated from
`SeedSequence([seed, i])` alone, so a dataset is the same whatever the number of workers.
`--action-repeat K` holds each action for K env steps and records it once (sim/episode.py); at the
end the data check (sim/data_check.py) says whether the frames show the actions.

`--env gym:<id>` collects from any registered gymnasium env instead, through `sim.gym_env.GymSource`
(uniform actions over its Box action space, stored scaled to [-1, 1]; its observation as the state;
true points only from a `--true-pos` function of the user's).
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import sys
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, NamedTuple

import gymnasium
import numpy as np
import tyro
from tqdm import tqdm

import sim  # registers the envs
from sim.dataset import (
    DatasetError,
    DatasetWriter,
    ShardInfo,
    check_overwrite,
    check_size_flag,
    write_shard,
)
from sim.episode import collect_episode, episode_rngs
from sim.gym_env import PREFIX, GymSource, GymSpec, parse_env_kwargs
from sim.gym_views import parse_views, views_json

__all__ = ["CollectConfig", "collect", "collect_episode", "episode_rngs", "main"]

SEEDING = "episode i: SeedSequence([seed, i]).spawn(2) -> (reset seed, action generator)"

# Name on the command line -> (gymnasium id, constructor kwargs that collection always passes).
# task=None: a new random layout every episode.
ENVS: dict[str, tuple[str, dict[str, Any]]] = {
    "reacher": (sim.REACHER_ID, {"task": None}),
    "pusher": (sim.PUSHER_ID, {"task": None}),
    "rope": (sim.ROPE_ID, {"task": None}),
}


class EnvDefaults(NamedTuple):
    """What an env's collection uses unless the command line says otherwise (the paper's appendix)."""

    episodes: int
    length: int
    policy: str


DEFAULTS: dict[str, EnvDefaults] = {
    "reacher": EnvDefaults(30000, 10, "uniform random actions in the action space"),
    "pusher": EnvDefaults(3000, 15, "uniform random pusher velocities in the action space"),
    "rope": EnvDefaults(
        20000, 10, "uniform random gripper positions: the gripper goes to a new random position each step"
    ),
}
GYM_DEFAULTS = EnvDefaults(
    1000, 15, "uniform random actions over the env's Box action space, stored scaled to [-1, 1]"
)


@dataclass
class CollectConfig:
    """Collect random-interaction episodes into a dataset folder."""

    env: str = "reacher"
    """environment to collect from: reacher, pusher, rope, or gym:<id> for any registered gymnasium env"""
    episodes: int | None = None
    """number of episodes; None: the paper's for the env (reacher 30000, pusher 3000, rope 20000; gym 1000)"""
    length: int | None = None
    """random actions per episode, T (T+1 frames); None: the env's (reacher 10, pusher 15, rope 10; gym 15)"""
    size: int = 64
    """side of the square frames, in pixels (16..128)"""
    env_kwargs: str = "{}"
    """gym:<id> only: constructor arguments as a JSON object, e.g. '{"frame_skip": 5}'"""
    imports: Annotated[tuple[str, ...], tyro.conf.arg(name="import")] = ()
    """gym:<id> only: modules to import first (ones that register the env)"""
    camera: str | None = None
    """gym:<id> only: the renderer's camera, by name or integer id (MuJoCo envs)"""
    views: str | None = None
    """gym:<id> only: a JSON list of free cameras ({"distance", "elevation", "azimuth", "lookat"}), or a
    .json file of one, tiled into one frame in place of --camera (MuJoCo envs; sim/gym_views.py)"""
    true_pos: str | None = None
    """gym:<id> only: module:function of the unwrapped env returning {name: 2-D or 3-D point}, for eval"""
    action_repeat: int = 1
    """hold each random action for this many env steps, recorded once (frames: every K-th; docs/data.md)"""
    control: Literal["env", "joint-velocity"] = "env"
    """gym:<id> only: the env's own actions, or target joint speeds held by a P loop on its motors
    (torque-driven MuJoCo arms; sim/gym_control.py)"""
    joint_speed: float = 2.0
    """gym:<id> with --control joint-velocity: the joint speed of action 1 (rad/s)"""
    start_pose: Literal["env", "joint-uniform"] = "env"
    """gym:<id> only: the env's own start, or each actuated joint at a random angle in the middle half of
    its range (MuJoCo arms that start straight, at a limit; sim/gym_control.py)"""
    seed: int = 0
    """base seed; episode i depends only on (seed, i)"""
    workers: int = 1
    """worker processes, each rendering its own env"""
    out: Path | None = None
    """dataset folder to create; None: data/<env>"""
    overwrite: bool = False
    """replace `out` if it already holds a dataset"""
    shard_episodes: int = 250
    """episodes per shard file"""


@dataclass(frozen=True)
class _ShardJob:
    """Everything a worker needs to write one shard; picklable for spawned processes."""

    env_id: str
    env_kwargs: tuple[tuple[str, Any], ...]
    gym: GymSpec | None
    seed: int
    length: int
    action_repeat: int
    start: int
    stop: int
    index: int
    staging: Path


_ENV_CACHE: dict[tuple[str, tuple[tuple[str, Any], ...], GymSpec | None], Any] = {}


def _env(env_id: str, env_kwargs: tuple[tuple[str, Any], ...], gym: GymSpec | None = None) -> Any:
    """One env per process and configuration: building it (and its GL context) is the slow part."""
    key = (env_id, env_kwargs, gym)
    if key not in _ENV_CACHE:
        _ENV_CACHE[key] = (
            GymSource(gym)
            if gym is not None
            else gymnasium.make(env_id, disable_env_checker=True, **dict(env_kwargs)).unwrapped
        )
    return _ENV_CACHE[key]


def _close_envs() -> None:
    while _ENV_CACHE:
        _ENV_CACHE.popitem()[1].close()


def _collect_shard(job: _ShardJob, progress: Callable[[int], None] | None = None) -> ShardInfo:
    env = _env(job.env_id, job.env_kwargs, job.gym)
    episodes = []
    for index in range(job.start, job.stop):
        episodes.append(collect_episode(env, job.seed, index, job.length, job.action_repeat))
        if progress is not None:
            progress(1)
    arrays = {name: np.stack([ep[name] for ep in episodes]) for name in episodes[0]}
    return write_shard(job.staging, job.index, arrays)


def _resolve(cfg: CollectConfig) -> CollectConfig:
    """`cfg` with the env's defaults filled in; an unknown --env is an error naming the choices."""
    gym_id = cfg.env.removeprefix(PREFIX) if cfg.env.startswith(PREFIX) else None
    if gym_id is None and cfg.env not in ENVS:
        raise ValueError(f"--env must be one of {sorted(ENVS)} or gym:<id>, got {cfg.env[:200]!r}")
    if gym_id == "":
        raise ValueError("--env gym:<id>: give the gymnasium id, e.g. gym:Pusher-v5")
    if gym_id is None:
        given = [
            flag
            for flag, value in (
                ("--env-kwargs", cfg.env_kwargs not in ("", "{}")),
                ("--import", bool(cfg.imports)),
                ("--camera", cfg.camera is not None),
                ("--views", cfg.views is not None),
                ("--true-pos", cfg.true_pos is not None),
                ("--control", cfg.control != "env"),
                ("--start-pose", cfg.start_pose != "env"),
            )
            if value
        ]
        if given:
            raise ValueError(f"{given[0]}: only for --env gym:<id> (the {cfg.env} env has its own)")
    defaults = DEFAULTS[cfg.env] if gym_id is None else GYM_DEFAULTS
    folder = cfg.env if gym_id is None else "gym-" + gym_id.replace("/", "-")
    return dataclasses.replace(
        cfg,
        episodes=defaults.episodes if cfg.episodes is None else cfg.episodes,
        length=defaults.length if cfg.length is None else cfg.length,
        out=Path("data") / folder if cfg.out is None else cfg.out,
        env_kwargs=cfg.env_kwargs if gym_id is None else parse_env_kwargs(cfg.env_kwargs),
    )


def _validate(cfg: CollectConfig) -> None:
    assert cfg.episodes is not None and cfg.length is not None and cfg.out is not None  # _resolve
    for flag, value, low in (
        ("--episodes", cfg.episodes, 1),
        ("--length", cfg.length, 1),
        ("--action-repeat", cfg.action_repeat, 1),
        ("--workers", cfg.workers, 1),
        ("--shard-episodes", cfg.shard_episodes, 1),
        ("--seed", cfg.seed, 0),
    ):
        if value < low:
            raise ValueError(f"{flag} must be >= {low}, got {value}")
    check_size_flag(cfg.size)
    check_overwrite(cfg.out.resolve(), cfg.overwrite)


def collect(cfg: CollectConfig) -> dict[str, Any]:
    """Write the dataset described by `cfg`; returns a summary (path, counts, bytes, seconds)."""
    cfg = _resolve(cfg)
    _validate(cfg)
    assert cfg.episodes is not None and cfg.length is not None and cfg.out is not None  # _resolve
    started = time.perf_counter()
    if cfg.env.startswith(PREFIX):
        gym = GymSpec(
            cfg.env.removeprefix(PREFIX),
            cfg.env_kwargs,
            tuple(cfg.imports),
            cfg.size,
            cfg.camera,
            cfg.true_pos,
            cfg.control,
            cfg.joint_speed,
            cfg.start_pose,
            None if cfg.views is None else views_json(parse_views(cfg.views)),
        )
        meta, env_id, env_kwargs = _gym_meta(cfg, gym)
    else:
        gym = None
        meta, env_id, env_kwargs = _own_meta(cfg)
    # A gym env is rebuilt from its GymSpec; its kwargs (JSON, maybe nested) need not be hashable here.
    frozen_kwargs = () if gym is not None else tuple(sorted(env_kwargs.items()))
    bounds = range(0, cfg.episodes, cfg.shard_episodes)
    with DatasetWriter(cfg.out.resolve(), overwrite=cfg.overwrite) as writer:
        jobs = [
            _ShardJob(
                env_id,
                frozen_kwargs,
                gym,
                cfg.seed,
                cfg.length,
                cfg.action_repeat,
                start,
                min(start + cfg.shard_episodes, cfg.episodes),
                i,
                writer.staging,
            )
            for i, start in enumerate(bounds)
        ]
        bar = tqdm(total=cfg.episodes, unit="ep", desc=f"collect {cfg.env}", mininterval=0.5, file=sys.stderr)
        with bar:
            workers = min(cfg.workers, len(jobs))
            if workers == 1:
                try:
                    for job in jobs:
                        writer.add(_collect_shard(job, progress=bar.update))
                finally:
                    _close_envs()
            else:
                # spawn: a forked child would inherit the parent's GL/EGL state, which is not fork-safe.
                context = multiprocessing.get_context("spawn")
                with ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
                    futures = {pool.submit(_collect_shard, job): job for job in jobs}
                    try:
                        for future in as_completed(futures):
                            writer.add(future.result())
                            bar.update(futures[future].stop - futures[future].start)
                    except BaseException:
                        pool.shutdown(wait=True, cancel_futures=True)
                        raise
        path = writer.commit(meta)
    size_bytes = sum(f.stat().st_size for f in path.iterdir() if f.is_file())
    return {
        "path": str(path),
        "episodes": cfg.episodes,
        "frames": cfg.episodes * (cfg.length + 1),
        "image_size": cfg.size,
        "shards": len(jobs),
        "bytes": size_bytes,
        "seconds": time.perf_counter() - started,
    }


def _own_meta(cfg: CollectConfig) -> tuple[dict[str, Any], str, dict[str, Any]]:
    env_id, fixed_kwargs = ENVS[cfg.env]
    env_kwargs = {**fixed_kwargs, "image_size": cfg.size}
    probe: Any = gymnasium.make(env_id, disable_env_checker=True, **env_kwargs).unwrapped  # never renders
    meta: dict[str, Any] = {
        "env": cfg.env,  # the --env name
        "env_id": env_id,  # gymnasium.make(meta["env_id"], **meta["env_kwargs"]) rebuilds the env
        "env_kwargs": env_kwargs,
        "episodes": cfg.episodes,
        "length": cfg.length,
        "image_size": cfg.size,
        "action_dim": int(probe.action_space.shape[0]),
        "state_dim": int(probe.state().shape[0]),
        "true_pos_names": list(probe.TRUE_POS_NAMES),
        "dt": float(probe.dt),
        "seed": cfg.seed,
        "action_repeat": cfg.action_repeat,  # env steps per recorded step; a dataset without it: 1
        "shard_episodes": cfg.shard_episodes,
        "policy": DEFAULTS[cfg.env].policy,
        "seeding": SEEDING,
    }
    probe.close()
    return meta, env_id, env_kwargs


def _gym_meta(cfg: CollectConfig, gym: GymSpec) -> tuple[dict[str, Any], str, dict[str, Any]]:
    probe = GymSource(gym)  # renders one frame: the manifest says whether frames are resized
    try:
        fields = probe.manifest_fields()
        limit = probe.time_limit
    finally:
        probe.close()
    assert cfg.length is not None  # _resolve
    if limit is not None and cfg.length * cfg.action_repeat > limit:
        # Every episode would be cut short and redrawn until MAX_ATTEMPTS: say why before any work.
        raise ValueError(
            f"--length {cfg.length} x --action-repeat {cfg.action_repeat} = "
            f"{cfg.length * cfg.action_repeat} env steps, past gym:{gym.env_id}'s time limit of {limit}; "
            f"raise it with --env-kwargs '{{\"max_episode_steps\": {cfg.length * cfg.action_repeat}}}' "
            "or collect shorter episodes"
        )
    meta = {
        "env": cfg.env,
        "env_id": gym.env_id,  # gymnasium.make(env_id, render_mode="rgb_array", **env_kwargs) rebuilds it
        **fields,
        "episodes": cfg.episodes,
        "length": cfg.length,
        "image_size": cfg.size,
        "seed": cfg.seed,
        "action_repeat": cfg.action_repeat,  # env steps per recorded step; a dataset without it: 1
        "shard_episodes": cfg.shard_episodes,
        "policy": GYM_DEFAULTS.policy,
        "seeding": SEEDING
        + "; an episode the env ends early is redrawn from SeedSequence([seed, i, attempt])",
    }
    return meta, gym.env_id, fields["env_kwargs"]


def _human_bytes(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    raise AssertionError("unreachable")


def main(argv: list[str]) -> int:
    try:
        cfg = tyro.cli(CollectConfig, args=argv, prog="dpn collect", description=__doc__)
    except SystemExit as exc:  # --help (0) or a usage error (2), already printed by tyro
        return exc.code if isinstance(exc.code, int) else 2
    try:
        summary = collect(cfg)
    except (DatasetError, ValueError) as exc:
        print(f"dpn collect: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("dpn collect: interrupted; nothing was written to --out", file=sys.stderr)
        return 130
    s = summary
    print(
        f"wrote {s['path']}: {s['episodes']} episodes, {s['frames']} frames of "
        f"{s['image_size']}x{s['image_size']} in {s['shards']} shards, "
        f"{_human_bytes(s['bytes'])} on disk, {s['seconds']:.1f} s "
        f"({s['frames'] / s['seconds']:.0f} frames/s)"
    )
    from sim.data_check import print_check

    print_check(Path(s["path"]))
    return 0
