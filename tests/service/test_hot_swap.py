"""Hot-swap under load: clients hammer /v1/reward while versions are activated and rolled back."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from metric.wire import NPY_MEDIA_TYPE, decode_npy, encode_npy, encode_png
from tests.utils.service import (
    MODEL,
    Server,
    add_version,
    direct_embeddings,
    direct_rewards,
    images,
    make_repo,
    pngs,
    running,
    settings_for,
    wait_until,
)


@pytest.fixture(scope="module")
def swap_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    repo = make_repo(tmp_path_factory.mktemp("swap"), versions=3)
    with running(settings_for(repo, poll_interval_s=0.1, max_delay_ms=1.0)) as handle:
        yield handle


def expected(repo: Path, version: int, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
    return direct_rewards(repo, version, obs, goal)[0]


def test_swaps_under_load_fail_no_request(swap_server: Server) -> None:
    repo = swap_server.settings.repo
    obs, goal = images(3, seed=20), images(1, seed=21)[0]
    want = {v: expected(repo, v, obs, goal) for v in (1, 2, 3)}
    with swap_server.client() as client:
        assert client.get("/readyz").json()["active"] == {MODEL: 3}
        client.put("/v1/goals/target", json={"image": encode_png(goal)})

    # (call start, call end, version) of every activation; the initial version counts from -inf.
    activations: list[tuple[float, float, int]] = [(-1.0, -1.0, 3)]
    replies: list[tuple[float, float, int, np.ndarray]] = []
    failures: list[str] = []
    stop = threading.Event()

    def hammer(i: int) -> None:
        with swap_server.client() as client:
            while not stop.is_set():
                start = time.monotonic()
                if i % 2:
                    r = client.post(
                        "/v1/reward", json={"images": [encode_png(x) for x in obs], "goal_id": "target"}
                    )
                else:
                    r = client.post(
                        "/v1/reward",
                        content=encode_npy(np.concatenate([obs, goal[None]])),
                        params={"goal_in_batch": "true"},
                        headers={"Content-Type": NPY_MEDIA_TYPE, "Accept": NPY_MEDIA_TYPE},
                    )
                end = time.monotonic()
                if r.status_code != 200:
                    failures.append(f"{r.status_code} {r.text}")
                    continue
                version = int(r.headers["X-Model-Version"])
                rewards = np.array(r.json()["rewards"]) if i % 2 else decode_npy(r.content)[:, 0]
                if i % 2:
                    assert r.json()["version"] == version
                replies.append((start, end, version, rewards))

    threads = [threading.Thread(target=hammer, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    # 1 and 2 are on disk but not loaded at first (keep_versions=2 holds 3 and one more at most).
    with swap_server.client() as admin:
        for version in (1, 2, 3, 2, 1, 3, 1):
            time.sleep(0.15)
            start = time.monotonic()
            r = admin.post(
                f"/v1/models/{MODEL}/activate", json={"version": version}, headers=swap_server.admin()
            )
            assert r.status_code == 200, r.text
            activations.append((start, time.monotonic(), version))
    time.sleep(0.15)
    stop.set()
    for t in threads:
        t.join()

    assert not failures, failures[:3]
    assert len(replies) > 20
    for start, end, version, rewards in replies:
        # Version k may answer from its activation call's start until the next activation call ends.
        windows = [
            (a_start, activations[k + 1][1] if k + 1 < len(activations) else float("inf"))
            for k, (a_start, _, v) in enumerate(activations)
            if v == version
        ]
        assert any(w_start <= end and start <= w_end for w_start, w_end in windows), (start, end, version)
        # The label is the version that computed the values, not merely the one active at reply time.
        np.testing.assert_allclose(rewards, want[version], rtol=1e-4)
    assert {v for _, _, v, _ in replies} == {1, 2, 3}


def test_kept_versions_and_eviction(swap_server: Server) -> None:
    with swap_server.client() as client:
        info = client.get(f"/v1/models/{MODEL}").json()
        loaded = [v["version"] for v in info["versions"] if v["loaded"]]
        assert info["active"] == 1 and sorted(loaded) == [1, 3]  # keep_versions=2: active + the previous
        # A pin to the unloaded 2 loads it into the slot of 3 (no request pinned 3); 1 stays active.
        batch = images(1)
        r = client.post("/v1/embed", json={"images": pngs(batch), "version": 2})
        assert r.status_code == 200 and r.json()["version"] == 2, r.text
        np.testing.assert_allclose(
            r.json()["embeddings"], direct_embeddings(swap_server.settings.repo, 2, batch), atol=1e-5
        )
        info = client.get(f"/v1/models/{MODEL}").json()
        assert info["active"] == 1 and sorted(v["version"] for v in info["versions"] if v["loaded"]) == [1, 2]


def test_a_new_version_in_the_repository_is_polled_and_activated(swap_server: Server) -> None:
    repo = swap_server.settings.repo
    with swap_server.client() as client:
        client.put("/v1/goals/polled", json={"image": encode_png(images(1, seed=30)[0])})
        new = add_version(repo, seed=40)
        wait_until(
            lambda: client.get("/readyz").json()["active"] == {MODEL: new}, "the new version to be active"
        )
        service = swap_server.app.state.service
        served = service.registry.state(MODEL).active
        # Goals were embedded before the switch.
        assert served.goal_embedding(service.goals.get("polled")) is not None
        assert 'dpn_version_swaps_total{model="reacher"}' in client.get("/metrics").text
        r = client.post("/v1/embed", json={"images": [encode_png(images(1)[0])]})
        assert r.json()["version"] == new
