"""Sim workers over real Zenoh peers and as local subprocesses give the same rollouts as local envs."""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import zenoh

from clients import sac
from clients.envs import make_vec_env, register_goal
from clients.http_client import RewardClient
from clients.sim_worker import Config, SimWorker, serve_zenoh
from clients.worker_vec_env import WorkerError, WorkerVecEnv, local_workers, zenoh_workers
from clients.wrappers import DistanceRewardVecEnv, ServiceRewardVecEnv
from metric.zenoh_config import zenoh_config
from tests.utils.clients import RunningService
from tests.utils.service import MODEL, free_port

SEED, STEPS, TASK = 7, 53, 3  # past the 50-step time limit: one autoreset per env


def rollout(venv: Any, steps: int = STEPS) -> dict[str, np.ndarray]:
    venv.seed(SEED)
    obs = [venv.reset()]
    # Reset infos travel too (a worker's come back from K/reset): the true distance at the start.
    reset_distances = [info["goal_distance"] for info in venv.reset_infos]
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, venv.num_envs, 2)).astype(np.float32)
    rewards, dones, distances, versions, terminal, latent = [], [], [], [], [], []
    for a in actions:
        o, r, d, infos = venv.step(a)
        obs.append(o)
        rewards.append(r)
        dones.append(d)
        distances.append([i["goal_distance"] for i in infos])
        versions.append([i["model_version"] for i in infos])
        latent.append([i["dpn_distance"] for i in infos])
        terminal += [i["terminal_observation"] for i in infos if "terminal_observation" in i]
    return {
        "obs": np.array(obs),
        "rewards": np.array(rewards),
        "dones": np.array(dones),
        "distances": np.array(distances),
        "versions": np.array(versions),
        "terminal": np.array(terminal),
        "dpn_distance": np.array(latent),
        "reset_distances": np.array(reset_distances),
    }


def assert_same(got: dict[str, np.ndarray], want: dict[str, np.ndarray]) -> None:
    for key in want:
        np.testing.assert_allclose(got[key], want[key], rtol=1e-5, atol=1e-6, err_msg=key)


@pytest.fixture(scope="module")
def local(service: RunningService) -> dict[str, np.ndarray]:
    client = RewardClient(service.url, model=MODEL)
    goal_id = register_goal(client, "reacher", TASK, 32)
    venv = ServiceRewardVecEnv(make_vec_env("reacher", TASK, 32, 4), client, goal_id, version=2)
    result = rollout(venv)
    venv.close()
    assert result["dones"].sum() == 4 and len(result["terminal"]) == 4
    assert (result["versions"] == 2).all()
    return result


def peer(listen: list[str] | None = None, connect: list[str] | None = None) -> Any:
    return zenoh.open(zenoh_config("peer", listen or [], connect or [], multicast_scouting=False))


@pytest.fixture()
def zenoh_worker_keys(service: RunningService) -> Iterator[tuple[list[str], str]]:
    """Two `dpn sim-worker`s (in threads), one asking for rewards over HTTP, one over Zenoh."""
    hub = f"tcp/127.0.0.1:{free_port()}"  # worker 0 listens; the learner connects to it
    keys, threads, sessions = ["test/sim/0", "test/sim/1"], [], []
    for index, (key, reward) in enumerate(zip(keys, [service.url, "zenoh"], strict=True)):
        session = peer([hub] if index == 0 else [], [service.endpoint] + ([hub] if index else []))
        config = Config(
            env="reacher",
            task=TASK,
            n_envs=2,
            reward=reward,
            model=MODEL,
            key=key,
            namespace=service.namespace,
            image_size=32,
        )
        worker = SimWorker(config, session)
        ready = threading.Event()

        def serve(
            worker: SimWorker = worker, session: Any = session, key: str = key, ready: Any = ready
        ) -> None:
            serve_zenoh(worker, session, key, ready)
            worker.close()  # in the thread that rendered: GL contexts are bound to it

        thread = threading.Thread(target=serve, daemon=True)
        thread.start()
        assert ready.wait(10)
        threads.append(thread)
        sessions.append(session)
    try:
        yield keys, hub
    finally:
        for thread in threads:
            thread.join(timeout=10)
        for session in sessions:
            session.close()


def test_zenoh_workers_match_local_envs(
    zenoh_worker_keys: tuple[list[str], str], local: dict[str, np.ndarray]
) -> None:
    keys, hub = zenoh_worker_keys
    session = peer(connect=[hub])
    try:
        venv = WorkerVecEnv(zenoh_workers(session, keys, wait_s=10))
        venv.pin(2)
        assert venv.num_envs == 4 and venv.render_mode is None
        got = rollout(venv)
        assert_same(got, local)
        assert venv.version_log == [2] * STEPS
        # A learner whose flags disagree with what the workers run is refused, naming the flag.
        learner = sac.Config(env="reacher", task=TASK, model=MODEL, reward="zenoh", workers="zenoh")
        sac.check_workers(learner, venv)
        with pytest.raises(
            ValueError, match=r"--task: sim worker test/sim/0 runs task 3, this learner task 0"
        ):
            sac.check_workers(dataclasses.replace(learner, task=0), venv)
        with pytest.raises(ValueError, match=r"--model: .* model 'other'"):
            sac.check_workers(dataclasses.replace(learner, model="other"), venv)
        with pytest.raises(ValueError, match=r"--reward: .* reward 'service', this learner reward 'env'"):
            sac.check_workers(dataclasses.replace(learner, reward="env"), venv)
        with pytest.raises(WorkerError, match=r"actions must be \[2, 2\]"):
            venv.links[0].send("step", (np.zeros((3, 2), np.float32),))
            venv.links[0].receive()
        venv.close()  # the workers exit on close
    finally:
        session.close()


def test_subprocess_workers_match_local_envs(service: RunningService, local: dict[str, np.ndarray]) -> None:
    # One subprocess (each costs seconds of imports on 2 cores); the Zenoh test drives two workers.
    config = Config(
        env="reacher", task=TASK, n_envs=4, reward=service.url, model=MODEL, version=2, image_size=32
    )
    venv = WorkerVecEnv(local_workers(config, 1))
    try:
        assert_same(rollout(venv), local)
        # The workers send the model's served reward (-distance for these models).
        np.testing.assert_array_equal(local["rewards"], -local["dpn_distance"])
        # `dpn rl --reward-transform paper` with workers: the learner recomputes the rewards from their
        # replies' distances (the workers keep sending the served reward).
        paper = rollout(DistanceRewardVecEnv(venv, "paper"))
        np.testing.assert_allclose(paper["rewards"], -np.exp(local["dpn_distance"]), rtol=1e-6)
        assert not np.allclose(paper["rewards"], local["rewards"], rtol=1e-3)
    finally:
        venv.close()
    assert all(not link.process.is_alive() for link in venv.links)  # type: ignore[attr-defined]


def test_missing_worker_is_a_clear_error() -> None:
    session = peer()
    try:
        with pytest.raises(WorkerError, match="no sim worker answers at zenoh key 'test/sim/none'"):
            zenoh_workers(session, ["test/sim/none"], wait_s=0.5)
    finally:
        session.close()
