"""`dpn sim-worker`: environments in their own process, serving reset/step to a learner over Zenoh.

The worker renders its envs and asks the reward service itself (one batched request per step for all
its envs), so frames never travel to the learner: only actions go in, and observations, rewards,
dones and JSON infos come back. `clients.worker_vec_env.WorkerVecEnv` is the learner's side; locally
the same worker runs in a subprocess behind a pipe, with no Zenoh at all.

Zenoh protocol under the worker's key `K` (default dpn/sim/0; a liveliness token on `K` says it is up):

    K/spec   -> JSON {"n_envs", "observation_space", "action_space"} (Box: shape, low, high, dtype)
    K/reset  attachment {"seed": int|null, "version": int|null}
             -> frames [obs float32 [N, D]], attachment {"infos": [...]}
    K/step   frames [actions float32 [N, A]]
             -> frames [obs [N, D], rewards float32 [N], dones uint8 [N], terminal obs [N, D]],
                attachment {"infos": [...]}  (terminal obs rows are meaningful where done)
    K/close  -> {} and the worker exits

Frames and attachments follow docs/wire.md; errors are `reply_err` {"status", "detail"}.
"""

from __future__ import annotations

import json
import logging
import signal
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv

from clients.core import RewardSource, open_reward_source
from clients.envs import goal_id_for, goal_image, make_vec_env, model_image_size
from clients.results import NotFound
from clients.wrappers import EnvRewardVecEnv, ServiceRewardVecEnv
from metric.zenoh_config import MULTICAST_SCOUTING, ZenohMode, ZenohTLS

log = logging.getLogger("clients.sim_worker")

TERMINAL = "terminal_observation"


@dataclass
class Config:
    """Run environments in this process and serve reset/step to a learner over Zenoh."""

    env: str = "reacher"
    """Environment: reacher."""
    task: int = 0
    """Fixed task (target) index; every env of the worker gets it, so one goal serves all."""
    n_envs: int = 1
    """Environments stepped together (one reward request per step for all of them)."""
    reward: str = "http://127.0.0.1:8000"
    """Where rewards come from: the service's URL, 'zenoh' (its queryables), or 'env' (the env's own)."""
    model: str | None = None
    """Model name on the service (default: the service's default model)."""
    version: int | None = None
    """Pin this version (default: the learner's pin at reset, else the version active at start)."""
    follow_active: bool = False
    """Follow the active version instead of pinning one."""
    image_size: int | None = None
    """Frame side in pixels (default: what the model takes; 64 with --reward env)."""
    key: str = "dpn/sim/0"
    """Zenoh key this worker serves under."""
    namespace: str = "dpn"
    """The reward service's Zenoh namespace (with --reward zenoh)."""
    zenoh_connect: list[str] = field(default_factory=list)
    """Zenoh endpoints to connect to, e.g. tcp/10.0.0.5:7447."""
    zenoh_listen: list[str] = field(default_factory=list)
    """Zenoh endpoints to listen on (so that learners can connect to this worker)."""
    zenoh_scouting: bool = MULTICAST_SCOUTING
    """Zenoh multicast scouting (off: talk to the endpoints named; on: find peers on a LAN)."""
    zenoh_mode: ZenohMode = "peer"
    """Zenoh session mode: client talks to its router only (what a router with access control needs)."""
    zenoh_tls_ca: Path | None = None
    """CA certificate (PEM) for mutual TLS: with the two below, every endpoint is tls/<host>:<port>."""
    zenoh_tls_cert: Path | None = None
    """This worker's certificate (PEM), signed by that CA (CN dpn-sim-worker in deploy/zenoh-router-acl.json5)."""
    zenoh_tls_key: Path | None = None
    """The private key (PEM) of --zenoh-tls-cert."""
    retry_s: float = 120.0
    """How long a reward request keeps retrying while the service is down (restarts)."""

    def tls(self) -> ZenohTLS | None:
        return ZenohTLS.from_flags(self.zenoh_tls_ca, self.zenoh_tls_cert, self.zenoh_tls_key)


def _space(space: spaces.Space[Any]) -> dict[str, Any]:
    if not isinstance(space, spaces.Box):
        raise ValueError(f"only Box spaces can be served, got {space}")
    return {
        "shape": list(space.shape),
        "low": space.low.tolist(),
        "high": space.high.tolist(),
        "dtype": str(space.dtype),
    }


def box(spec: dict[str, Any]) -> spaces.Box:
    dtype = np.dtype(spec["dtype"])
    low = np.asarray(spec["low"], dtype=dtype).reshape(spec["shape"])
    return spaces.Box(low, np.asarray(spec["high"], dtype=dtype).reshape(spec["shape"]), dtype=dtype)


def jsonable(value: Any) -> Any:
    """Infos as JSON: arrays become lists, numpy scalars Python numbers."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def ensure_goal(client: RewardSource, name: str, task: int, image_size: int) -> str:
    """The task's goal on the service: written only where the service lacks it or holds another image.

    Behind a router with access control only an ops identity writes goals
    (deploy/zenoh-router-acl.json5): a worker then finds the goal an operator registered, and
    writes nothing. Elsewhere the first worker registers it, as before."""
    goal_id = goal_id_for(name, task, image_size)
    image = goal_image(name, task, image_size)
    try:
        if np.array_equal(client.goal_image(goal_id), image):
            return goal_id
    except NotFound:
        pass
    client.put_goal(goal_id, image)
    return goal_id


class SimWorker:
    """A VecEnv with service rewards, driven by reset/step messages (transport-free)."""

    def __init__(self, config: Config, zenoh_session: Any = None) -> None:
        self.config = config
        self.client: RewardSource | None = None
        if config.reward == "env":
            venv: VecEnv = EnvRewardVecEnv(
                make_vec_env(config.env, config.task, config.image_size or 64, config.n_envs, render=False)
            )
        else:
            self.client = open_reward_source(
                config.reward,
                config.model,
                retry_s=config.retry_s,
                connect=config.zenoh_connect,
                namespace=config.namespace,
                scouting=config.zenoh_scouting,
                session=zenoh_session,
                tls=config.tls(),
                mode=config.zenoh_mode,
            )
            try:
                venv = self._service_env(config, self.client)
            except BaseException:
                self.client.close()  # its Zenoh session would outlive a worker that never started
                raise
        self.venv = venv

    @staticmethod
    def _service_env(config: Config, client: RewardSource) -> VecEnv:
        size = config.image_size or model_image_size(client, config.model, config.version)
        goal_id = ensure_goal(client, config.env, config.task, size)
        pinned = None if config.follow_active else config.version
        return ServiceRewardVecEnv(
            make_vec_env(config.env, config.task, size, config.n_envs),
            client,
            goal_id,
            version=pinned,
            follow_active=config.follow_active,
        )

    def spec(self) -> dict[str, Any]:
        # What a learner checks against its own flags: a worker on another task or model would
        # train a policy on one goal while the learner evaluates it on another.
        return {
            "env": self.config.env,
            "task": self.config.task,
            "model": self.config.model,
            "reward": "env" if self.config.reward == "env" else "service",
            "n_envs": self.venv.num_envs,
            "observation_space": _space(self.venv.observation_space),
            "action_space": _space(self.venv.action_space),
        }

    def reset(
        self, seed: int | None = None, version: int | None = None
    ) -> tuple[np.ndarray, list[dict[str, Any]]]:
        if (
            version is not None
            and isinstance(self.venv, ServiceRewardVecEnv)
            and not self.config.follow_active
        ):
            self.venv.pin(version)
        if seed is not None:
            self.venv.seed(seed)
        obs = np.asarray(self.venv.reset(), dtype=np.float32)
        return obs, [jsonable(i) for i in self.venv.reset_infos]

    def step(
        self, actions: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        """(obs, rewards, dones, terminal obs, infos without terminal_observation)."""
        want = (self.venv.num_envs, *(self.venv.action_space.shape or ()))
        if actions.shape != want:
            raise ValueError(f"actions must be {list(want)}, got {list(actions.shape)}")
        obs, rewards, dones, infos = self.venv.step(np.array(actions))
        obs = np.asarray(obs, dtype=np.float32)
        terminal = obs.copy()
        for i, info in enumerate(infos):
            if TERMINAL in info:
                terminal[i] = info.pop(TERMINAL)
        return obs, rewards.astype(np.float32), dones.astype(np.uint8), terminal, [jsonable(i) for i in infos]

    def close(self) -> None:
        self.venv.close()
        if self.client is not None:
            self.client.close()


# ---------------------------------------------------------------- serving over Zenoh


def serve_zenoh(worker: SimWorker, session: Any, key: str, ready: threading.Event | None = None) -> None:
    """Answer K/spec, K/reset, K/step until K/close (one query at a time, in this thread)."""
    import zenoh

    from metric.wire import (
        FRAME_MEDIA_TYPE,
        decode_attachment,
        decode_frames,
        encode_attachment,
        encode_frames,
    )

    queryable = session.declare_queryable(f"{key}/*")
    token = session.liveliness().declare_token(key)
    log.info("sim worker serving %s/{spec,reset,step,close} with %d envs", key, worker.venv.num_envs)
    if ready is not None:
        ready.set()
    running = True
    try:
        while running:
            with queryable.recv() as query:
                command = str(query.key_expr).rsplit("/", 1)[-1]
                try:
                    meta = decode_attachment(
                        query.attachment.to_bytes() if query.attachment is not None else None
                    )
                    if command == "spec":
                        query.reply(query.key_expr, json.dumps(worker.spec()).encode())
                    elif command == "reset":
                        obs, infos = worker.reset(meta.get("seed"), meta.get("version"))
                        query.reply(
                            query.key_expr,
                            encode_frames(obs),
                            encoding=zenoh.Encoding(FRAME_MEDIA_TYPE),
                            attachment=encode_attachment({"infos": infos}),
                        )
                    elif command == "step":
                        if query.payload is None:
                            raise ValueError("step needs the actions as a float32 [N, A] frame")
                        (actions,) = decode_frames(query.payload.to_bytes(), max_frames=1)
                        obs, rewards, dones, terminal, infos = worker.step(actions)
                        query.reply(
                            query.key_expr,
                            encode_frames(obs, rewards, dones, terminal),
                            encoding=zenoh.Encoding(FRAME_MEDIA_TYPE),
                            attachment=encode_attachment({"infos": infos}),
                        )
                    elif command == "close":
                        query.reply(query.key_expr, b"{}")
                        running = False
                    else:
                        raise LookupError(f"unknown command {command!r}: use spec, reset, step or close")
                except Exception as exc:  # every query gets an answer; the worker keeps serving
                    status = 400 if isinstance(exc, ValueError | LookupError) else 500
                    if status == 500:
                        log.exception("sim worker %s failed", command)
                    query.reply_err(
                        json.dumps({"status": status, "detail": f"{type(exc).__name__}: {exc}"}).encode()
                    )
    finally:
        token.undeclare()
        queryable.undeclare()


# ---------------------------------------------------------------- serving over a pipe (local subprocesses)


def serve_pipe(connection: Any, config: Config) -> None:
    """Subprocess entry point: build the worker, then answer (command, args) messages until close."""
    worker = SimWorker(config)
    connection.send(("ok", worker.spec()))
    try:
        while True:
            command, args = connection.recv()
            if command == "close":
                connection.send(("ok", None))
                return
            try:
                result = worker.reset(*args) if command == "reset" else worker.step(*args)
            except Exception as exc:
                connection.send(("error", f"{type(exc).__name__}: {exc}"))
            else:
                connection.send(("ok", result))
    finally:
        worker.close()


def main(argv: list[str]) -> int:
    import tyro
    import zenoh

    from metric.zenoh_config import unreachable_warning, zenoh_config

    config = tyro.cli(Config, args=argv, prog="dpn sim-worker")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    import torch

    torch.set_num_threads(1)
    flags = (config.zenoh_listen, config.zenoh_connect, config.zenoh_scouting)
    warning = unreachable_warning(*flags, None)
    if warning is not None:
        log.warning("%s (--zenoh-listen, --zenoh-connect, --zenoh-scouting)", warning)
    try:
        conf = zenoh_config(config.zenoh_mode, *flags, tls=config.tls())
        session = zenoh.open(conf)
    except Exception as exc:  # a bad endpoint or TLS file, an unreachable router (client mode)
        print(f"dpn sim-worker: {exc}", file=sys.stderr)
        return 1
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    worker = SimWorker(config, session)
    try:
        serve_zenoh(worker, session, config.key)
    finally:
        worker.close()
        session.close()
    return 0
