"""Crash: `kill -9` of `dpn serve` under load, then a restart on the same ports.

Promises: every goal write that was acknowledged survives, the active version (here a rollback, not
the newest) is active again, the repository is byte for byte unchanged, and a client with retries
rides through the outage without an error, every reply from the version that was active.
"""

from __future__ import annotations

import hashlib
import os
import signal
import threading
import time
from pathlib import Path
from urllib.parse import urlparse

import httpx

from clients.http_client import RetryPolicy, RewardClient
from tests.utils.reliability import start_serve, stop
from tests.utils.service import MODEL, TOKEN, images, make_repo, wait_until


def tree_digest(repo: Path) -> dict[str, str]:
    return {
        str(p.relative_to(repo)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(repo.rglob("*"))
        if p.is_file()
    }


def test_kill_9_under_load_then_restart_keeps_state_and_clients_continue(tmp_path: Path) -> None:
    repo = make_repo(tmp_path, versions=3)
    first = start_serve(repo)
    port, zport = urlparse(first.url).port, int(first.zenoh.rsplit(":", 1)[1])
    headers = {"Authorization": f"Bearer {TOKEN}"}
    with httpx.Client(base_url=first.url, timeout=30) as admin:
        r = admin.post(f"/v1/models/{MODEL}/activate", json={"version": 2}, headers=headers)
        assert r.status_code == 200 and r.json()["active"] == 2  # a rollback from the newest, 3
    obs, goal = images(2, seed=40), images(1, seed=41)[0]
    before = tree_digest(repo)

    acknowledged: list[str] = []
    replies: list[tuple[float, int]] = []
    errors: list[str] = []
    stop_load = threading.Event()
    retry = RetryPolicy(deadline_s=60.0, backoff_s=0.05, max_backoff_s=0.5)

    def load(worker: int) -> None:
        with RewardClient(first.url, retry=retry, timeout_s=10) as client:
            i = 0
            while not stop_load.is_set():
                try:
                    goal_id = f"g{worker}-{i}"
                    client.put_goal(goal_id, goal)
                    acknowledged.append(goal_id)
                    result = client.reward(obs, goal_id=goal_id)
                    replies.append((time.monotonic(), result.version))
                except Exception as exc:  # any error at all is a failed promise
                    errors.append(f"{type(exc).__name__}: {exc}")
                i += 1

    threads = [threading.Thread(target=load, args=(w,)) for w in range(3)]
    for t in threads:
        t.start()
    try:
        wait_until(lambda: len(replies) >= 10, "replies before the crash")
        os.kill(first.proc.pid, signal.SIGKILL)
        first.proc.wait(timeout=10)
        killed_at = time.monotonic()
        acked_before_kill = set(acknowledged)
        time.sleep(0.5)  # clients now fail to connect and retry
        second = start_serve(repo, port=port, zport=zport)
        try:
            wait_until(lambda: any(t > killed_at for t, _ in replies[-5:]), "replies after the restart", 60)
            n = len(replies)
            wait_until(lambda: len(replies) >= n + 10, "more replies after the restart", 60)
        finally:
            stop_load.set()
            for t in threads:
                t.join(timeout=60)
        with httpx.Client(base_url=second.url, timeout=30) as client:
            assert client.get(f"/v1/models/{MODEL}").json()["active"] == 2
            stored = {g["goal_id"] for g in client.get("/v1/goals").json()["goals"]}
            assert acked_before_kill <= stored, sorted(acked_before_kill - stored)[:5]
            r = client.post("/v1/reward", json={"images": [], "goal_id": "g0-0"})
            assert r.status_code == 422  # and still validating
        stop(second.proc)
    finally:
        stop_load.set()
        if first.proc.poll() is None:
            first.proc.kill()
    assert not errors, errors[:5]
    assert {v for _, v in replies} == {2}
    assert tree_digest(repo) == before, "the repository changed across the crash"
