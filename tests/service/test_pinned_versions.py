"""Pinned versions present in the repository but not loaded are loaded on demand, within keep_versions."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import httpx
import numpy as np
import pytest

from metric.checkpoint import version_path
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

PIN_IDLE_S = 2.0  # long enough that a loaded machine's pauses don't free 1's slot mid-test


def truncate_weights(repo: object, version: int) -> None:
    weights = version_path(repo, MODEL, version) / "encoder.safetensors"  # type: ignore[arg-type]
    weights.write_bytes(weights.read_bytes()[:100])


# Either runtime (docs/service.md, "Runtime"): a pinned load chooses its runtime like any load.
@pytest.fixture(scope="module", params=["torch", "onnx"])
def pin_server(tmp_path_factory: pytest.TempPathFactory, request: pytest.FixtureRequest) -> Iterator[Server]:
    root = tmp_path_factory.mktemp("pins")
    repo = make_repo(root, versions=3)
    truncate_weights(repo, add_version(repo, seed=3))  # version 4: refused at the first scan
    settings = settings_for(repo, keep_versions=2, pin_idle_s=PIN_IDLE_S, runtime=request.param)
    with running(settings) as handle:
        yield handle


def loaded(client: httpx.Client) -> list[int]:
    return sorted(v["version"] for v in client.get(f"/v1/models/{MODEL}").json()["versions"] if v["loaded"])


def embed(client: httpx.Client, version: int, batch: np.ndarray) -> httpx.Response:
    return client.post("/v1/embed", json={"images": pngs(batch), "version": version})


def test_refused_absent_and_unverifiable_pins(pin_server: Server) -> None:
    with pin_server.client() as client:
        assert client.get("/readyz").json()["active"] == {MODEL: 3} and loaded(client) == [3]
        r = embed(client, 4, images(1))
        assert r.status_code == 409 and "refused" in r.json()["detail"], r.text
        r = embed(client, 99, images(1))
        assert r.status_code == 404 and "no version 99" in r.json()["detail"]
        # A version written after the start (the poller is off) is verified at its pinned load.
        bad = add_version(pin_server.settings.repo, seed=5)
        truncate_weights(pin_server.settings.repo, bad)
        r = embed(client, bad, images(1))
        assert r.status_code == 409 and "refused" in r.json()["detail"], r.text
        assert loaded(client) == [3]


def test_a_pinned_present_version_is_loaded_and_a_flood_of_pins_is_bounded(pin_server: Server) -> None:
    repo = pin_server.settings.repo
    obs, goal = images(3, seed=1), images(1, seed=2)[0]
    with pin_server.client() as client:
        assert client.put("/v1/goals/pinned", json={"image": pngs(goal[None])[0]}).status_code == 200
        r = embed(client, 1, obs)
        assert r.status_code == 200 and r.json()["version"] == 1, r.text
        np.testing.assert_allclose(r.json()["embeddings"], direct_embeddings(repo, 1, obs), atol=1e-5)
        want, _ = direct_rewards(repo, 1, obs, goal)
        r = client.post("/v1/reward", json={"images": pngs(obs), "goal_id": "pinned", "version": 1})
        np.testing.assert_allclose(r.json()["rewards"], want, rtol=1e-4)
        assert loaded(client) == [1, 3] and client.get("/readyz").json()["active"] == {MODEL: 3}
        versions = client.get(f"/v1/models/{MODEL}").json()["versions"]
        runtime = pin_server.settings.runtime
        assert {v["version"]: v["runtime"] for v in versions if v["loaded"]} == {1: runtime, 3: runtime}

    # 1 was pinned just now, so pins to other versions find no slot: quick 503s, no loads, while the
    # run pinned to 1 goes on.
    statuses: list[int] = []
    details: list[str] = []
    pinned_ok: list[bool] = []

    def flood(i: int) -> None:
        with pin_server.client() as c:
            for _ in range(5):
                r = embed(c, 2, images(1))
                statuses.append(r.status_code)
                details.append(r.json()["detail"] if r.status_code != 200 else "")
                pinned_ok.append(embed(c, 1, images(1)).status_code == 200)

    with pin_server.client() as client:
        assert embed(client, 1, images(1)).status_code == 200
    start = time.monotonic()
    threads = [threading.Thread(target=flood, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert time.monotonic() - start < 10
    assert set(statuses) == {503} and all(pinned_ok)
    assert "keep_versions=2" in details[0] and "pin_idle_s" in details[0]
    state = pin_server.app.state.service.registry.state(MODEL)
    assert sorted(state.loaded) == [1, 3]

    # Once nobody pinned 1 for pin_idle_s, its slot goes to the next pinned version.
    time.sleep(PIN_IDLE_S + 0.2)
    with pin_server.client() as client:
        batch = images(2, seed=9)
        r = embed(client, 2, batch)
        assert r.status_code == 200 and r.json()["version"] == 2, r.text
        np.testing.assert_allclose(r.json()["embeddings"], direct_embeddings(repo, 2, batch), atol=1e-5)
        assert loaded(client) == [2, 3]


def test_keep_versions_1_leaves_no_slot_for_pins(tmp_path_factory: pytest.TempPathFactory) -> None:
    repo = make_repo(tmp_path_factory.mktemp("keep1"), versions=2)
    with running(settings_for(repo, keep_versions=1)) as server, server.client() as client:
        r = embed(client, 1, images(1))
        assert r.status_code == 409 and "keep_versions=1" in r.json()["detail"], r.text
        assert embed(client, 2, images(1)).status_code == 200  # the active one, pinned


def test_a_new_version_pinned_before_the_poller_saw_it_is_still_activated(
    tmp_path_factory: pytest.TempPathFactory,
) -> None:
    repo = make_repo(tmp_path_factory.mktemp("early-pin"), versions=1)
    with running(settings_for(repo, poll_interval_s=1.0)) as server, server.client() as client:
        new = add_version(repo, seed=11)
        assert embed(client, new, images(1)).json()["version"] == new  # loaded for the pin, not active
        wait_until(
            lambda: client.get("/readyz").json()["active"] == {MODEL: new}, "the poller to activate it"
        )
