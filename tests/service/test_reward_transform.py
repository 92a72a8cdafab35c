"""The reward transform over HTTP and Zenoh: each model's manifest names its default, a request may ask
for the other one, every reply says which it got, and a wrong name is a bounded 422 naming the field."""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest

from metric.reward import RewardTransform
from metric.wire import (
    FRAME_MEDIA_TYPE,
    NPY_MEDIA_TYPE,
    decode_frames,
    decode_npy,
    encode_attachment,
    encode_frames,
    encode_npy,
    encode_png,
)
from tests.utils.service import MODEL, Server, add_version, direct_rewards, images, pngs, zenoh_service

NS = "test/transform"
# Version 1 as exported before the field existed would be served: the paper's -exp(d); version 2
# as save_version writes one today: -d.
MANIFEST: dict[int, RewardTransform] = {1: "paper", 2: "neg-distance"}
OTHER: dict[RewardTransform, RewardTransform] = {"paper": "neg-distance", "neg-distance": "paper"}
OBS, GOAL = images(3, seed=80), images(1, seed=81)[0]


@pytest.fixture(scope="module")
def tserver(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Server, Any]]:
    repo = tmp_path_factory.mktemp("transform") / "models"
    add_version(repo, seed=0, reward_transform="paper")
    add_version(repo, seed=1)
    with zenoh_service(repo, NS) as (server, session, _):
        with server.client() as client:
            assert client.put("/v1/goals/t-goal", json={"image": encode_png(GOAL)}).status_code == 200
        yield server, session


def check(rewards: Any, distances: Any, transform: str, want: tuple[np.ndarray, np.ndarray]) -> None:
    rewards, distances = np.asarray(rewards, np.float32), np.asarray(distances, np.float32)
    np.testing.assert_allclose(distances, want[1], rtol=1e-4)
    np.testing.assert_allclose(rewards, want[0], rtol=1e-4)
    if transform == "neg-distance":
        np.testing.assert_array_equal(rewards, -distances)  # exactly: no exp anywhere
    else:
        np.testing.assert_allclose(rewards, -np.exp(distances), rtol=1e-6)
        assert (rewards <= -1).all()


def zenoh_reward(session: Any, meta: dict[str, Any]) -> Any:
    (reply,) = list(
        session.get(
            f"{NS}/reward",
            payload=encode_frames(OBS),
            encoding=FRAME_MEDIA_TYPE,
            attachment=encode_attachment({"goal_id": "t-goal", **meta}),
            timeout=20,
        )
    )
    return reply


def test_models_show_each_manifests_transform(tserver: tuple[Server, Any]) -> None:
    server, _ = tserver
    with server.client() as client:
        versions = client.get(f"/v1/models/{MODEL}").json()["versions"]
    assert {v["version"]: v["manifest"]["reward_transform"] for v in versions} == MANIFEST


@pytest.mark.parametrize("version", [1, 2])
@pytest.mark.parametrize("asked", [None, "same", "other"])
def test_http_serves_the_manifests_transform_unless_asked(
    tserver: tuple[Server, Any], version: int, asked: str | None
) -> None:
    server, _ = tserver
    transform = OTHER[MANIFEST[version]] if asked == "other" else MANIFEST[version]
    want = direct_rewards(server.settings.repo, version, OBS, GOAL, transform)
    extra = {} if asked is None else {"reward_transform": transform}
    with server.client() as client:
        r = client.post(
            "/v1/reward", json={"images": pngs(OBS), "goal_id": "t-goal", "version": version, **extra}
        )
        assert r.status_code == 200, r.text
        body = r.json()
        assert (body["version"], body["reward_transform"]) == (version, transform)
        assert r.headers["X-Reward-Transform"] == transform
        check(body["rewards"], body["distances"], transform, want)
        # npy in and out: the transform is a query parameter, and the header says what was used.
        r = client.post(
            "/v1/reward",
            content=encode_npy(np.concatenate([OBS, GOAL[None]])),
            params={"goal_in_batch": "true", "version": version, **extra},
            headers={"Content-Type": NPY_MEDIA_TYPE, "Accept": NPY_MEDIA_TYPE},
        )
        assert r.status_code == 200, r.text
        assert r.headers["X-Reward-Transform"] == transform
        table = decode_npy(r.content)
        check(table[:, 0], table[:, 1], transform, want)


@pytest.mark.parametrize("version", [1, 2])
@pytest.mark.parametrize("asked", [None, "other"])
def test_zenoh_serves_the_manifests_transform_unless_asked(
    tserver: tuple[Server, Any], version: int, asked: str | None
) -> None:
    server, session = tserver
    transform = MANIFEST[version] if asked is None else OTHER[MANIFEST[version]]
    meta: dict[str, Any] = {"version": version}
    if asked is not None:
        meta["reward_transform"] = transform
    reply = zenoh_reward(session, meta)
    assert reply.err is None, reply.err.payload.to_bytes()
    rewards, distances = decode_frames(reply.ok.payload.to_bytes())
    assert json.loads(reply.ok.attachment.to_bytes()) == {
        "model": MODEL,
        "version": version,
        "reward_transform": transform,
    }
    check(rewards, distances, transform, direct_rewards(server.settings.repo, version, OBS, GOAL, transform))


WRONG: dict[str, object] = {"unknown name": "exp", "10^5 characters": "p" * 100_000, "a number": 3}


@pytest.mark.parametrize("case", list(WRONG))
def test_a_wrong_transform_is_a_bounded_422_naming_it(tserver: tuple[Server, Any], case: str) -> None:
    server, session = tserver
    value = WRONG[case]
    with server.client() as client:
        r = client.post(
            "/v1/reward", json={"images": pngs(OBS), "goal_id": "t-goal", "reward_transform": value}
        )
        assert r.status_code == 422 and "'reward_transform'" in r.json()["detail"], r.text
        assert len(r.content) < 500, len(r.content)
        if isinstance(value, str) and len(value) < 5000:  # a URL is not the place for 100 kB
            r = npy_reward(client, {"goal_id": "t-goal", "reward_transform": value})
            assert r.status_code == 422 and "query parameter 'reward_transform'" in r.json()["detail"], r.text
    reply = zenoh_reward(session, {"reward_transform": value})
    assert reply.ok is None, "answered as if valid"
    body = json.loads(reply.err.payload.to_bytes())
    assert body["status"] == 422 and "reward_transform" in body["detail"], body
    assert len(reply.err.payload.to_bytes()) < 500


def npy_reward(client: httpx.Client, params: dict[str, Any]) -> httpx.Response:
    return client.post(
        "/v1/reward", content=encode_npy(OBS), params=params, headers={"Content-Type": NPY_MEDIA_TYPE}
    )
