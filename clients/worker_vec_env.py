"""The learner's side of sim workers: one SB3 VecEnv over any number of them.

`WorkerVecEnv` concatenates the workers' envs in order (worker 0's envs first). Each vector step sends
every worker its slice of the actions before waiting on any reply, so workers step in parallel. Seeds
follow DummyVecEnv's rule (env i gets seed + i over the whole vector), so the same seed gives the same
rollouts whether the envs run in the learner, in subprocesses (`local_workers`) or behind Zenoh
(`zenoh_workers`).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import time
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvObs, VecEnvStepReturn

from clients.sim_worker import TERMINAL, Config, box, serve_pipe
from metric.wire import FRAME_MEDIA_TYPE, decode_attachment, decode_frames, encode_attachment, encode_frames


class WorkerError(RuntimeError):
    """A sim worker failed, could not be reached, or answered with an error (its message included)."""


class WorkerLink(Protocol):
    @property
    def spec(self) -> dict[str, Any]: ...

    def send(self, command: str, args: tuple[Any, ...]) -> None: ...

    def receive(self) -> Any: ...

    def shutdown(self) -> None: ...


class PipeLink:
    """A worker in a local subprocess, spoken to over a multiprocessing pipe."""

    def __init__(self, config: Config, start_timeout_s: float = 120.0) -> None:
        context = mp.get_context("spawn")  # no fork: the parent may hold GL contexts and torch threads
        self.connection, child = context.Pipe()
        self.process = context.Process(target=serve_pipe, args=(child, config), daemon=True)
        self.process.start()
        child.close()
        self.start_timeout_s = start_timeout_s
        self._spec: dict[str, Any] | None = None

    @property
    def spec(self) -> dict[str, Any]:
        """The worker's spec, its first message (waited for here, so several workers start in parallel)."""
        if self._spec is None:
            if not self.connection.poll(self.start_timeout_s):
                self.process.terminate()
                raise WorkerError(f"local sim worker did not start within {self.start_timeout_s:.0f} s")
            self._spec = self.receive()
        return self._spec

    def send(self, command: str, args: tuple[Any, ...]) -> None:
        self.connection.send((command, args))

    def receive(self) -> Any:
        try:
            status, value = self.connection.recv()
        except EOFError:
            raise WorkerError(f"local sim worker (pid {self.process.pid}) died") from None
        if status != "ok":
            raise WorkerError(f"local sim worker: {value}")
        return value

    def shutdown(self) -> None:
        self.process.join(timeout=10)
        if self.process.is_alive():
            self.process.terminate()
        self.connection.close()


class ZenohLink:
    """A `dpn sim-worker` reached over Zenoh under its key."""

    def __init__(self, session: Any, key: str, timeout_s: float = 600.0, wait_s: float = 60.0) -> None:
        self.session, self.key, self.timeout_s = session, key, timeout_s
        deadline = time.monotonic() + wait_s
        while not list(session.liveliness().get(key, timeout=2.0)):
            if time.monotonic() > deadline:
                raise WorkerError(
                    f"no sim worker answers at zenoh key {key!r} after {wait_s:.0f} s: is `dpn sim-worker --key {key}` "
                    "running and connected to the same Zenoh network?"
                )
            time.sleep(0.1)
        self._pending: tuple[str, Any] | None = None
        self.send("spec", ())
        self.spec = self.receive()

    def send(self, command: str, args: tuple[Any, ...]) -> None:
        kwargs: dict[str, Any] = {"timeout": self.timeout_s}
        if command == "reset":
            seed, version = args
            kwargs["attachment"] = encode_attachment({"seed": seed, "version": version})
        elif command == "step":
            kwargs.update(
                payload=encode_frames(np.asarray(args[0], dtype=np.float32)), encoding=FRAME_MEDIA_TYPE
            )
        self._pending = (command, self.session.get(f"{self.key}/{command}", **kwargs))

    def receive(self) -> Any:
        assert self._pending is not None, "receive() without send()"
        command, handler = self._pending
        self._pending = None
        replies = list(handler)
        ok = [r.ok for r in replies if r.ok is not None]
        if not ok:
            detail = replies[0].err.payload.to_string() if replies else "no reply (did the worker exit?)"
            raise WorkerError(f"sim worker {self.key} {command}: {detail}")
        sample = ok[0]
        if command in ("spec", "close"):
            return json.loads(sample.payload.to_bytes())
        frames = decode_frames(sample.payload.to_bytes())
        infos = decode_attachment(sample.attachment.to_bytes() if sample.attachment is not None else None)[
            "infos"
        ]
        if command == "reset":
            return frames[0], infos
        obs, rewards, dones, terminal = frames
        return obs, rewards, dones, terminal, infos

    def shutdown(self) -> None:
        pass


def local_workers(config: Config, n_workers: int) -> list[WorkerLink]:
    """`n_workers` subprocess workers, each running `config.n_envs` envs."""
    return [PipeLink(config) for _ in range(n_workers)]


def zenoh_workers(
    session: Any, keys: Sequence[str], timeout_s: float = 600.0, wait_s: float = 60.0
) -> list[WorkerLink]:
    """Links to running `dpn sim-worker`s under `keys` (waits up to `wait_s` for each to appear)."""
    return [ZenohLink(session, key, timeout_s, wait_s) for key in keys]


class WorkerVecEnv(VecEnv):
    """An SB3 VecEnv whose envs live in sim workers (rewards already computed there)."""

    def __init__(self, links: Sequence[WorkerLink]) -> None:
        if not links:
            raise ValueError("a WorkerVecEnv needs at least one worker")
        self.links = list(links)
        self.counts = [int(link.spec["n_envs"]) for link in self.links]
        first = self.links[0].spec
        for link in self.links[1:]:
            if (link.spec["observation_space"], link.spec["action_space"]) != (
                first["observation_space"],
                first["action_space"],
            ):
                raise ValueError("sim workers disagree on the observation or action space")
        self.offsets = np.cumsum([0, *self.counts]).tolist()
        super().__init__(sum(self.counts), box(first["observation_space"]), box(first["action_space"]))
        self.version: int | None = None  # handed to the workers at reset: the learner's pin
        self.version_log: list[int] = []
        self._actions: np.ndarray | None = None
        self._closed = False

    def pin(self, version: int | None) -> None:
        """Pin the workers' reward version from the next reset on."""
        self.version = version

    def reset(self) -> VecEnvObs:
        for link, offset in zip(self.links, self.offsets, strict=False):
            link.send("reset", (self._seeds[offset], self.version))
        parts = [link.receive() for link in self.links]
        self.reset_infos = [info for _, infos in parts for info in infos]
        self._reset_seeds()
        return np.concatenate([obs for obs, _ in parts])

    def step_async(self, actions: np.ndarray) -> None:
        actions = np.asarray(actions, dtype=np.float32).reshape(self.num_envs, -1)
        for link, start, end in zip(self.links, self.offsets, self.offsets[1:], strict=False):
            link.send("step", (actions[start:end],))

    def step_wait(self) -> VecEnvStepReturn:
        parts = [link.receive() for link in self.links]
        obs = np.concatenate([p[0] for p in parts])
        rewards = np.concatenate([p[1] for p in parts]).astype(np.float32)
        dones = np.concatenate([p[2] for p in parts]).astype(bool)
        terminal = np.concatenate([p[3] for p in parts])
        infos: list[dict[str, Any]] = [info for p in parts for info in p[4]]
        for i in np.flatnonzero(dones):
            infos[i][TERMINAL] = terminal[i]
        if infos and "model_version" in infos[0]:
            self.version_log.append(int(infos[0]["model_version"]))
        return obs, rewards, dones, infos

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for link in self.links:
            try:
                link.send("close", ())
                link.receive()
            except (WorkerError, OSError, BrokenPipeError):
                pass
            link.shutdown()

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        if attr_name == "render_mode":
            return [None] * len(list(self._get_indices(indices)))  # frames stay in the workers
        raise AttributeError(f"{attr_name!r} lives in the sim workers and is not served")

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        raise AttributeError(f"cannot set {attr_name!r}: the envs live in the sim workers")

    def env_method(
        self, method_name: str, *args: Any, indices: VecEnvIndices = None, **kwargs: Any
    ) -> list[Any]:
        raise AttributeError(f"cannot call {method_name!r}: the envs live in the sim workers")

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        return [False] * len(list(self._get_indices(indices)))
