"""`dpn rl`: SB3 SAC on an env's state observation, rewarded by the reward service (or the env: oracle).

The policy sees the env's own observation (joint angles and speeds); only the reward comes from the
metric, computed on rendered frames against the task's goal image. Progress is judged by the env's
*true* `goal_distance`, never by the learned reward: every finished training episode goes to
`train.csv`, periodic deterministic evaluation episodes (local envs, no service calls) to `eval.csv`
and TensorBoard (both CSVs are flushed row by row, for whoever watches a run), and the final
evaluation to `result.json`.

`--reward-transform`: by default SAC trains on the reward as the model serves it (-distance for
models exported today; docs/service.md, "The served reward"); `paper` (-exp(Huber distance)) or
`neg-distance` asks the service for that one instead. The oracle ignores it.

`--env gym:<id>`: any registered gymnasium env, built as `dpn collect` built it (`--env-kwargs`,
`--import`, `--camera` or `--views`); the policy sees its own observation, the goal is `--goal-image`, and
progress is judged by the user's `--goal-distance` function, since such an env knows no goal.
"""

from __future__ import annotations

import csv
import json
import logging
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.vec_env import VecEnv

from clients.core import open_reward_source
from clients.envs import (
    GYM_PREFIX,
    GymOptions,
    check_gym_flags,
    make_vec_env,
    model_image_size,
    register_goal_image,
    served_transform,
    set_gym_options,
)
from clients.relabel import ReplayRelabeler
from clients.results import ClientError
from clients.sac_callbacks import DISTRACTOR, EpisodeLog, Evaluation
from clients.sac_options import SacOptions
from clients.sim_worker import Config as WorkerConfig
from clients.sim_worker import ensure_goal
from clients.worker_vec_env import WorkerError, WorkerVecEnv, local_workers, zenoh_workers
from clients.wrappers import DistanceRewardVecEnv, EnvRewardVecEnv, RewardSource, ServiceRewardVecEnv
from metric.reward import RewardTransform
from metric.zenoh_config import ZenohMode, ZenohTLS

log = logging.getLogger("clients.sac")


@dataclass(frozen=True)
class Config(SacOptions):
    """Train SB3 SAC with rewards from the DPN reward service and log the true goal distance."""

    # learning_starts, train_freq, gradient_steps, eval_every, eval_episodes: from SacOptions.

    env: str = "reacher"
    """Environment: reacher, pusher, rope (see clients.envs.ENVS), or gym:<id> (any registered gymnasium env)."""
    task: int = 0
    """Fixed task (target) index; its goal image is registered on the service (unless --goal-image)."""
    goal_image: Path | None = None
    """Goal image file (PNG, JPEG) to reward against instead of the task's; required for gym:<id>."""
    env_kwargs: str = "{}"
    """gym:<id> only: constructor arguments as a JSON object (those the dataset was collected with)."""
    imports: Annotated[tuple[str, ...], tyro.conf.arg(name="import")] = ()
    """gym:<id> only: modules to import first (ones that register the env)."""
    camera: str | None = None
    """gym:<id> only: the renderer's camera, by name or integer id (as collected)."""
    views: str | None = None
    """gym:<id> only: the free cameras tiled into one frame, the JSON list (or .json file) `dpn collect --views` took."""
    goal_distance: str | None = None
    """gym:<id> only, required: module:function of the unwrapped env -> true distance to the goal (m)."""
    control: Literal["env", "joint-velocity"] = "env"
    """gym:<id> only: act in the env's own actions, or in target joint speeds (as `dpn collect --control`)."""
    joint_speed: float = 2.0
    """gym:<id> with --control joint-velocity: the joint speed of action 1 (rad/s), as collected."""
    reward: str = "http://127.0.0.1:8000"
    """Reward source: the service's URL, 'zenoh' (its queryables, see --zenoh-connect), or 'env' (oracle)."""
    model: str | None = None
    """Model name on the service (default: the service's default model)."""
    version: int | None = None
    """Pin this version (default: pin the version active at start)."""
    follow_active: bool = False
    """Follow the active version instead; on a change, relabel the replay buffer (in-learner envs only)."""
    reward_transform: RewardTransform | None = None
    """SAC's reward: the model's served one (default), or ask for 'paper' (-exp(distance)) or 'neg-distance' (-distance)."""
    steps: int = 20_000
    """Env steps to train for (summed over envs)."""
    n_envs: int = 1
    """Envs per VecEnv (per worker with --workers local; with --workers zenoh each worker's own --n-envs)."""
    workers: Literal["none", "local", "zenoh"] = "none"
    """Where envs run: in the learner, in local subprocess workers, or in `dpn sim-worker`s over Zenoh."""
    n_workers: int = 1
    """Local subprocess workers (with --workers local)."""
    worker_keys: list[str] = field(default_factory=lambda: ["dpn/sim/0"])
    """Zenoh keys of running `dpn sim-worker`s (with --workers zenoh)."""
    zenoh_connect: list[str] = field(default_factory=list)
    """Zenoh endpoints (reward service and/or sim workers)."""
    zenoh_mode: ZenohMode = "peer"
    """Zenoh session mode: client talks to its router only (what a router with access control needs)."""
    zenoh_tls_ca: Path | None = None
    """CA certificate (PEM) for mutual TLS: with the two below, every endpoint is tls/<host>:<port>."""
    zenoh_tls_cert: Path | None = None
    """The learner's certificate (PEM), signed by that CA (CN dpn-learner in deploy/zenoh-router-acl.json5)."""
    zenoh_tls_key: Path | None = None
    """The private key (PEM) of --zenoh-tls-cert."""
    namespace: str = "dpn"
    """The reward service's Zenoh namespace."""
    seed: int = 0
    """Seed of SAC and the envs."""
    buffer_size: int = 1_000_000
    """Replay buffer transitions (SB3's default; with --follow-active each also keeps a frame)."""
    retry_s: float = 120.0
    """How long a reward request keeps retrying while the service is down (e.g. a restart)."""
    torch_threads: int = 1
    """torch threads of the learner."""
    out: Path = Path("runs/rl")
    """Output folder: train.csv, eval.csv, result.json, rl.log, tb/ (TensorBoard)."""


def reward_client(config: Config, session: Any = None) -> RewardSource:
    """The service's client over the transport `--reward` names (HTTP or Zenoh)."""
    return open_reward_source(
        config.reward, config.model, retry_s=config.retry_s, connect=config.zenoh_connect,
        namespace=config.namespace, session=session, mode=config.zenoh_mode, tls=zenoh_tls(config),
    )  # fmt: skip


def zenoh_tls(config: Config) -> ZenohTLS | None:
    return ZenohTLS.from_flags(config.zenoh_tls_ca, config.zenoh_tls_cert, config.zenoh_tls_key)


def build_env(
    config: Config, client: RewardSource | None, session: Any
) -> tuple[VecEnv, ServiceRewardVecEnv | None]:
    """The training VecEnv, and the reward wrapper when it lives in the learner (no client: the oracle)."""
    pinned = None if (client is None or config.follow_active) else (config.version or client.active_version())
    if config.workers != "none":
        worker = WorkerConfig(
            env=config.env,
            task=config.task,
            n_envs=config.n_envs,
            reward=config.reward,
            model=config.model,
            version=pinned,
            namespace=config.namespace,
            zenoh_connect=config.zenoh_connect,
            zenoh_mode=config.zenoh_mode,
            zenoh_tls_ca=config.zenoh_tls_ca,
            zenoh_tls_cert=config.zenoh_tls_cert,
            zenoh_tls_key=config.zenoh_tls_key,
            retry_s=config.retry_s,
        )
        links = (
            local_workers(worker, config.n_workers)
            if config.workers == "local"
            else zenoh_workers(session, config.worker_keys)
        )
        venv = WorkerVecEnv(links)
        try:
            check_workers(config, venv)
        except SetupError:
            venv.close()  # the workers exit on close
            raise
        venv.pin(pinned)
        if config.reward != "env" and config.reward_transform is not None:
            # The workers send the model's served reward and the distance; the learner picks.
            return DistanceRewardVecEnv(venv, config.reward_transform), None
        return venv, None
    if client is None:
        return EnvRewardVecEnv(make_vec_env(config.env, config.task, 64, config.n_envs, render=False)), None
    size = model_image_size(client, config.model, pinned)
    if config.goal_image is not None:
        goal_id = register_goal_image(client, config.goal_image, size)
    else:
        goal_id = ensure_goal(client, config.env, config.task, size)  # no write where the goal is there
    wrapper = ServiceRewardVecEnv(
        make_vec_env(config.env, config.task, size, config.n_envs),
        client,
        goal_id,
        version=pinned,
        follow_active=config.follow_active,
        transform=config.reward_transform,
    )
    return wrapper, wrapper


class SetupError(ValueError):
    """Settings that do not fit together, or with the workers found: one line, exit code 2."""


def check_workers(config: Config, venv: WorkerVecEnv) -> None:
    """Refuse workers that run another env, task, model or reward source than the learner's flags."""
    from clients.envs import env_id

    want = {
        "env": env_id(config.env),
        "task": config.task,
        "reward": "env" if config.reward == "env" else "service",
    }
    for link in venv.links:
        spec = link.spec
        if "env" not in spec:
            continue  # a worker older than these fields
        have = {
            "env": env_id(spec["env"]),
            "task": spec["task"],
            "reward": spec.get("reward", want["reward"]),
        }
        if config.model is not None and spec.get("model") not in (None, config.model):
            have["model"], want["model"] = spec["model"], config.model
        wrong = [k for k in have if have[k] != want[k]]
        if wrong:
            flag = "--" + wrong[0]
            raise SetupError(
                f"{flag}: sim worker {getattr(link, 'key', 'local')} runs "
                f"{', '.join(f'{k} {have[k]!r}' for k in wrong)}, this learner {', '.join(f'{k} {want[k]!r}' for k in wrong)}"
            )


def check_config(config: Config) -> None:
    """Bad settings as one ValueError naming the flag (before anything starts)."""
    from clients.envs import ENVS

    gym_env = config.env.startswith(GYM_PREFIX)
    if not gym_env and config.env not in ENVS and config.env not in ENVS.values():
        raise ValueError(f"--env: {config.env[:200]!r} is unknown; use one of {', '.join(ENVS)} or gym:<id>")
    check_gym_flags(config, gym_env)
    for flag, value, low in (
        ("--steps", config.steps, 1),
        ("--n-envs", config.n_envs, 1),
    ):
        if value < low:
            raise ValueError(f"{flag}: must be >= {low}, got {value}")
    config.check()  # the SAC options' own rules
    if config.reward not in ("zenoh", "env") and not config.reward.startswith(("http://", "https://")):
        raise ValueError(f"--reward: must be an http(s) URL, 'zenoh' or 'env', got {config.reward!r}")
    if (config.reward == "zenoh" or config.workers == "zenoh") and not config.zenoh_connect:
        # Scouting is off by default (metric.zenoh_config.MULTICAST_SCOUTING): without an endpoint
        # nothing would ever answer.
        raise ValueError("--zenoh-connect: required with --reward zenoh or --workers zenoh")
    if config.follow_active and config.workers != "none":
        raise ValueError("--follow-active relabels from frames kept in the learner: use --workers none")
    if config.version is not None and config.follow_active:
        raise ValueError("--version: pins one version; --follow-active follows the active one: pick one")


def train(config: Config, callbacks: Sequence[BaseCallback] = ()) -> dict[str, Any]:
    """Run SAC per `config`; returns (and writes to out/result.json) the final evaluation."""
    import torch

    check_config(config)
    if config.env.startswith(GYM_PREFIX):
        from sim.gym_env import parse_env_kwargs
        from sim.gym_views import parse_views, views_json

        views = None if config.views is None else views_json(parse_views(config.views))
        options = GymOptions(
            parse_env_kwargs(config.env_kwargs), config.imports, config.camera, config.goal_distance,
            config.control, config.joint_speed, views,
        )  # fmt: skip
        set_gym_options(config.env, options)

    torch.set_num_threads(config.torch_threads)
    config.out.mkdir(parents=True, exist_ok=True)
    session = None
    if config.zenoh_connect or config.workers == "zenoh" or config.reward == "zenoh":
        import zenoh

        from metric.zenoh_config import zenoh_config

        session = zenoh.open(
            zenoh_config(config.zenoh_mode, connect=config.zenoh_connect, tls=zenoh_tls(config))
        )
    client = None if config.reward == "env" else reward_client(config, session)
    venv, wrapper = build_env(config, client, session)
    # What SAC's reward is, for result.json: the env's (None), the one asked for, or the model's.
    transform: str | None = None if client is None else config.reward_transform
    if client is not None and transform is None:
        transform = served_transform(client, config.model, config.version or client.active_version())
    started = time.monotonic()
    with (
        open(config.out / "train.csv", "w", newline="") as train_file,
        open(config.out / "eval.csv", "w", newline="") as eval_file,
    ):
        train_writer = csv.DictWriter(
            train_file,
            ["timesteps", "env", "final_goal_distance", "return", "env_return_last", "model_version"],
        )
        eval_writer = csv.DictWriter(
            eval_file,
            [
                "timesteps",
                "final_goal_distance",
                "final_goal_distance_std",
                f"final_{DISTRACTOR}",
                "model_version",
            ],
        )
        train_writer.writeheader()
        eval_writer.writeheader()

        def version() -> int | None:
            if wrapper is not None:
                return wrapper.versions.current
            log_ = getattr(venv, "version_log", None)
            return log_[-1] if log_ else None

        evaluation = Evaluation(
            config.eval_every, config.env, config.task, config.eval_episodes, config.seed,
            eval_writer, version, eval_file.flush,
        )  # fmt: skip
        relabeler = ReplayRelabeler(wrapper) if (wrapper is not None and config.follow_active) else None
        extra = [relabeler] if relabeler is not None else []
        model = SAC(
            "MlpPolicy",
            venv,
            seed=config.seed,
            learning_starts=config.learning_starts,
            train_freq=config.train_freq,
            gradient_steps=config.gradient_steps,
            buffer_size=config.buffer_size,
            tensorboard_log=str(config.out / "tb"),
            verbose=0,
        )
        log.info(
            "SAC on %s task %d, rewards from %s (%s), %d env steps",
            config.env,
            config.task,
            config.reward,
            transform or "env reward",
            config.steps,
        )
        episodes = EpisodeLog(train_writer, train_file.flush)
        model.learn(config.steps, callback=CallbackList([episodes, evaluation, *extra, *callbacks]))
        # The last scheduled evaluation may already be at the final step: not twice in eval.csv.
        last = evaluation.results[-1] if evaluation.results else None
        at_end = last is not None and last["timesteps"] == model.num_timesteps
        final = last if at_end and last is not None else evaluation.evaluate()
    venv.close()
    evaluation.envs.close()
    result = {
        "final_goal_distance": final["final_goal_distance"],
        "final_goal_distance_std": final["final_goal_distance_std"],
        f"final_{DISTRACTOR}": final[f"final_{DISTRACTOR}"],
        "steps": int(model.num_timesteps),
        "seconds": round(time.monotonic() - started, 1),
        "model_version": version(),
        # None for the oracle: the env's own reward, no transform.
        "reward_transform": transform,
        "reward_transform_asked": config.reward_transform,
        "relabels": [r._asdict() for r in relabeler.relabels] if relabeler else [],
        "config": {k: str(v) if isinstance(v, Path) else v for k, v in asdict(config).items()},
    }
    (config.out / "result.json").write_text(json.dumps(result, indent=2) + "\n")
    if client is not None:
        client.close()
    if session is not None:
        session.close()
    return result


def main(argv: list[str]) -> int:
    config = tyro.cli(Config, args=argv, prog="dpn rl")
    try:
        check_config(config)
    except ValueError as exc:
        print(f"dpn rl: error: {exc}", file=sys.stderr)
        return 2
    config.out.mkdir(parents=True, exist_ok=True)
    logging.basicConfig(
        level=logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        handlers=[logging.StreamHandler(), logging.FileHandler(config.out / "rl.log")],
    )
    try:
        result = train(config)
    except (ClientError, WorkerError, SetupError) as exc:  # the service or a worker said no, or is down
        log.error("%s: %s", type(exc).__name__, exc)  # rl.log keeps it too
        print(f"dpn rl: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2
    print(
        f"final true goal distance: {result['final_goal_distance']:.4f} m after {result['steps']} steps "
        f"(reward model version {result['model_version']}, reward {result['reward_transform'] or 'env'}); "
        f"{config.out / 'result.json'}"
    )
    return 0
