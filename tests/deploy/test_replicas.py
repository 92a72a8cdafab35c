"""Two `dpn serve` replicas on one repository behind a Zenoh router: rollout, rollback, failover.

The router is a Python Zenoh session in router mode loaded from deploy/zenoh-router.json5 (only its
listen endpoint moved to a free loopback port); the replicas are real `dpn serve` subprocesses
connected to it, with HTTP on their own ports. Tests run in file order on one cluster: the
failover test kills a replica, so it comes last.
"""

from __future__ import annotations

import functools
import importlib.util
import signal
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, NamedTuple

import httpx
import numpy as np
import pytest
import zenoh

from clients.http_client import RetryPolicy
from clients.zenoh_client import ZenohRewardClient
from metric.wire import encode_png
from metric.zenoh_config import zenoh_config
from tests.utils.deploy import (
    MODEL,
    ROOT,
    TOKEN,
    Reference,
    Replica,
    add_version,
    free_port,
    images,
    wait_until,
)

pytestmark = pytest.mark.timeout(120)


class Cluster(NamedTuple):
    repo: Path
    endpoint: str
    router: Any
    replicas: list[Replica]
    reference: Reference


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Cluster]:
    root = tmp_path_factory.mktemp("replicas")
    repo = root / "models"
    add_version(repo, MODEL, seed=0)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(
        zenoh_config(
            "router",
            listen=[endpoint],
            multicast_scouting=False,
            config_file=ROOT / "deploy" / "zenoh-router.json5",
        )
    )
    common = [
        "--repo", str(repo), "--model", MODEL, "--goals-db", str(root / "goals.sqlite"),
        "--zenoh-connect", endpoint, "--no-zenoh-scouting", "--poll-interval-s", "0.3",
        "--torch-threads", "1", "--max-delay-ms", "1", "--log-level", "warning",
    ]  # fmt: skip
    replicas = [Replica(common, free_port()) for _ in range(2)]
    try:
        for replica in replicas:
            wait_until(replica.ready, f"replica {replica.url} to be ready", timeout=90)
        wait_until(
            lambda: len(list(router.liveliness().get("dpn/service/*", timeout=2))) == 2,
            "2 tokens",
            timeout=60,
        )
        yield Cluster(repo, endpoint, router, replicas, Reference(repo))
    finally:
        for replica in replicas:
            replica.stop()
        router.close()


@pytest.fixture()
def client(cluster: Cluster) -> Iterator[ZenohRewardClient]:
    retry = RetryPolicy(backoff_s=0.05, max_backoff_s=0.5, deadline_s=30)
    with ZenohRewardClient([cluster.endpoint], model=MODEL, timeout_s=5, retry=retry) as c:
        yield c


def is_active(replica: Replica, version: int) -> bool:
    return replica.active() == version


def check_reward(cluster: Cluster, client: ZenohRewardClient, seed: int, version: int) -> None:
    frames, goal = images(3, seed), images(1, seed + 10_000)[0]
    result = client.reward(frames, goal_image=goal)
    assert result.version == version
    want_rewards, want_distances = cluster.reference.reward(version, frames, goal)
    np.testing.assert_allclose(result.distances, want_distances, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(result.rewards, want_rewards, rtol=1e-4, atol=1e-6)


def test_a_version_dropped_into_the_shared_repository_reaches_every_replica(
    cluster: Cluster, client: ZenohRewardClient
) -> None:
    check_reward(cluster, client, seed=1, version=1)
    assert add_version(cluster.repo, MODEL, seed=1) == 2  # what `dpn train --repo` does at its end
    for replica in cluster.replicas:
        wait_until(functools.partial(is_active, replica, 2), f"{replica.url} to activate 2", timeout=30)
    for seed in range(2, 6):
        check_reward(cluster, client, seed=seed, version=2)


def test_rollout_script_switches_every_replica(cluster: Cluster, client: ZenohRewardClient) -> None:
    urls = [replica.url for replica in cluster.replicas]
    script = str(ROOT / "deploy" / "rollout.sh")
    done = subprocess.run(
        [script, MODEL, "1", *urls], env={"DPN_ADMIN_TOKEN": TOKEN, "PATH": "/usr/bin:/bin"},
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert done.stdout.count("version 1 active") == 2
    assert [replica.active() for replica in cluster.replicas] == [1, 1]
    for seed in range(6, 9):
        check_reward(cluster, client, seed=seed, version=1)
    # A version no replica has: every replica is tried, and the exit status counts the failures.
    missing = subprocess.run(
        [script, MODEL, "9", *urls], env={"DPN_ADMIN_TOKEN": TOKEN, "PATH": "/usr/bin:/bin"},
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert missing.returncode == 2 and missing.stderr.count("FAILED (404)") == 2, missing.stderr
    assert [replica.active() for replica in cluster.replicas] == [1, 1]


def test_each_zenoh_query_is_computed_by_one_replica(cluster: Cluster, client: ZenohRewardClient) -> None:
    before = sum(replica.zenoh_answered("reward") for replica in cluster.replicas)
    for seed in range(20, 30):
        check_reward(cluster, client, seed=seed, version=1)
    time.sleep(0.5)  # a duplicate answer may land after the first one was consumed
    assert sum(replica.zenoh_answered("reward") for replica in cluster.replicas) - before == 10


def test_a_goal_registered_on_one_replica_resolves_on_another(cluster: Cluster) -> None:
    first, second = cluster.replicas
    put = httpx.put(f"{first.url}/v1/goals/shared-goal", json={"image": encode_png(images(1, 77)[0])})
    assert put.status_code == 200, put.text
    assert goals_gauge(second) == 1  # the other replica's write, counted from the shared file
    body = {"images": [encode_png(images(1, 78)[0])], "goal_id": "shared-goal"}
    before = httpx.post(f"{first.url}/v1/reward", json=body)
    assert before.status_code == 200
    assert httpx.post(f"{second.url}/v1/reward", json=body).json()["rewards"] == before.json()["rewards"]
    # Replaced on the second, then deleted on the first: each replica serves what the other wrote.
    replaced = httpx.put(f"{second.url}/v1/goals/shared-goal", json={"image": encode_png(images(1, 79)[0])})
    assert replaced.status_code == 200
    after = httpx.post(f"{first.url}/v1/reward", json=body).json()["rewards"]
    assert after != before.json()["rewards"]
    assert httpx.post(f"{second.url}/v1/reward", json=body).json()["rewards"] == after
    assert goals_gauge(first) == goals_gauge(second) == 1
    assert httpx.delete(f"{first.url}/v1/goals/shared-goal").status_code == 200
    assert httpx.post(f"{second.url}/v1/reward", json=body).status_code == 404
    assert goals_gauge(first) == goals_gauge(second) == 0


def goals_gauge(replica: Replica) -> float:
    text = httpx.get(f"{replica.url}/metrics").text
    return next(float(line.split()[1]) for line in text.splitlines() if line.startswith("dpn_goals "))


def test_find_workers_lists_the_live_sim_workers(cluster: Cluster) -> None:
    spec = importlib.util.spec_from_file_location("find_workers", ROOT / "deploy" / "find_workers.py")
    assert spec is not None and spec.loader is not None
    find_workers = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(find_workers)
    config = zenoh_config("peer", connect=[cluster.endpoint], multicast_scouting=False)
    with zenoh.open(config) as workers, zenoh.open(config) as learner:
        tokens = [workers.liveliness().declare_token(f"dpn/sim/{name}") for name in ("w2", "w1")]
        try:
            # The service's own token (dpn/service/...) is not a worker.
            found = find_workers.wait_for_workers(learner, "dpn/sim", expect=2, wait_s=20, settle_s=0.3)
            assert found == ["dpn/sim/w1", "dpn/sim/w2"]
            # A few seconds, not fractions: under load one liveliness query can come back empty, and
            # the last read before the deadline is what the error reports.
            with pytest.raises(TimeoutError, match="2 sim worker"):
                find_workers.wait_for_workers(learner, "dpn/sim", expect=3, wait_s=3.0, settle_s=0.1)
        finally:
            for token in tokens:
                token.undeclare()


def test_killing_a_replica_under_load_loses_no_request(cluster: Cluster, client: ZenohRewardClient) -> None:
    n_threads, per_thread = 3, 24
    results: dict[int, tuple[int, np.ndarray, np.ndarray]] = {}
    errors: list[BaseException] = []
    done = threading.Semaphore(0)

    def load(thread: int) -> None:
        for i in range(per_thread):
            seed = 1000 + thread * per_thread + i
            frames, goal = images(2, seed), images(1, seed + 10_000)[0]
            try:
                result = client.reward(frames, goal_image=goal)
            except BaseException as exc:  # collected and reported by the main thread
                errors.append(exc)
                return
            results[seed] = (result.version, result.rewards, result.distances)
            done.release()

    threads = [threading.Thread(target=load, args=(t,)) for t in range(n_threads)]
    queries_before = client.queries
    for thread in threads:
        thread.start()
    for _ in range(n_threads * per_thread // 3):  # a third of the load is answered: kill one mid-flight
        assert done.acquire(timeout=60), f"load stalled before the kill: {errors}"
    busiest = max(cluster.replicas, key=lambda r: r.zenoh_answered("reward"))
    survivor = next(r for r in cluster.replicas if r is not busiest)
    busiest.proc.send_signal(signal.SIGKILL)
    busiest.proc.wait(timeout=10)
    for thread in threads:
        thread.join(timeout=90)
    assert not errors, errors
    assert len(results) == n_threads * per_thread  # nothing lost
    for seed, (version, rewards, distances) in results.items():
        assert version == 1
        want_rewards, want_distances = cluster.reference.reward(
            1, images(2, seed), images(1, seed + 10_000)[0]
        )
        np.testing.assert_allclose(distances, want_distances, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(rewards, want_rewards, rtol=1e-4, atol=1e-6)
    # The survivor carries on alone, and its liveliness token is the only one left.
    wait_until(
        lambda: len(list(cluster.router.liveliness().get("dpn/service/*", timeout=2))) == 1,
        "1 token",
        timeout=60,
    )
    check_reward(cluster, client, seed=5000, version=1)
    assert survivor.ready()
    print(f"retried queries: {client.queries - queries_before - len(results) - 1}")
