"""Goals over Zenoh (<ns>/goals/{put,get,list,delete}): one goal store with HTTP, and the same rules."""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from metric.wire import (
    FRAME_MEDIA_TYPE,
    NPY_MEDIA_TYPE,
    decode_frames,
    decode_npy,
    encode_attachment,
    encode_frames,
    encode_npy,
)
from tests.utils.service import (
    SIZE,
    TOKEN,
    Server,
    direct_rewards,
    images,
    make_repo,
    pngs,
    zenoh_service,
)

NS = "test/goals"


@pytest.fixture(scope="module")
def gserver(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Server, Any]]:
    repo = make_repo(tmp_path_factory.mktemp("zgoals"))
    # admin_goal_writes: writes need the token over both transports.
    with zenoh_service(repo, NS, admin_goal_writes=True) as (server, session, _):
        yield server, session


def query(session: Any, op: str, payload: bytes | None = None, meta: dict[str, Any] | None = None) -> Any:
    kwargs: dict[str, Any] = {"timeout": 20}
    if payload is not None:
        kwargs.update(payload=payload, encoding=FRAME_MEDIA_TYPE)
    if meta is not None:
        kwargs["attachment"] = encode_attachment(meta)
    (reply,) = list(session.get(f"{NS}/goals/{op}", **kwargs))
    return reply


def ok_json(reply: Any) -> dict[str, Any]:
    assert reply.err is None, reply.err.payload.to_bytes()
    body: dict[str, Any] = json.loads(reply.ok.payload.to_bytes())
    return body


def err(reply: Any) -> tuple[int, str]:
    assert reply.ok is None, "expected reply_err"
    body = json.loads(reply.err.payload.to_bytes())
    return int(body["status"]), str(body["detail"])


def expected_rewards(server: Server, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
    return direct_rewards(server.settings.repo, 2, obs, goal)[0]


def test_registered_over_zenoh_used_over_http(gserver: tuple[Server, Any]) -> None:
    server, session = gserver
    obs, goal = images(3, seed=1), images(1, seed=2)[0]
    info = ok_json(query(session, "put", encode_frames(goal), {"goal_id": "z-goal", "token": TOKEN}))
    assert info["goal_id"] == "z-goal" and (info["height"], info["width"]) == (SIZE, SIZE)
    with server.client() as client:
        r = client.post("/v1/reward", json={"images": pngs(obs), "goal_id": "z-goal"})
        assert r.status_code == 200, r.text
        np.testing.assert_allclose(r.json()["rewards"], expected_rewards(server, obs, goal), rtol=1e-4)
        stored = decode_npy(client.get("/v1/goals/z-goal", headers={"Accept": NPY_MEDIA_TYPE}).content)
        np.testing.assert_array_equal(stored, goal)
        # Replaced over Zenoh: HTTP sees the new image (a new revision, no stale embedding).
        new_goal = images(1, seed=3)[0]
        again = ok_json(
            query(session, "put", encode_frames(new_goal[None]), {"goal_id": "z-goal", "token": TOKEN})
        )
        assert again["revision"] > info["revision"]
        r = client.post("/v1/reward", json={"images": pngs(obs), "goal_id": "z-goal"})
        np.testing.assert_allclose(r.json()["rewards"], expected_rewards(server, obs, new_goal), rtol=1e-4)
        # Deleted over Zenoh: gone for HTTP too.
        assert (
            ok_json(query(session, "delete", None, {"goal_id": "z-goal", "token": TOKEN}))["goal_id"]
            == "z-goal"
        )
        assert client.get("/v1/goals/z-goal").status_code == 404
    assert err(query(session, "delete", None, {"goal_id": "z-goal", "token": TOKEN}))[0] == 404


def test_registered_over_http_used_over_zenoh(gserver: tuple[Server, Any]) -> None:
    server, session = gserver
    obs, goal = images(2, seed=4), images(1, seed=5)[0]
    with server.client() as client:
        r = client.put(
            "/v1/goals/h-goal",
            content=encode_npy(goal),
            headers={"Content-Type": NPY_MEDIA_TYPE, **server.admin()},
        )
        assert r.status_code == 200, r.text
    reply = query(session, "get", None, {"goal_id": "h-goal"})
    assert reply.err is None
    (image,) = decode_frames(reply.ok.payload.to_bytes())
    np.testing.assert_array_equal(image, goal)
    assert json.loads(reply.ok.attachment.to_bytes())["goal_id"] == "h-goal"
    listed = ok_json(query(session, "list"))["goals"]
    assert "h-goal" in [g["goal_id"] for g in listed] and all("image" not in g for g in listed)
    (reply,) = list(
        session.get(
            f"{NS}/reward",
            payload=encode_frames(obs),
            encoding=FRAME_MEDIA_TYPE,
            attachment=encode_attachment({"goal_id": "h-goal"}),
            timeout=20,
        )
    )
    rewards, _ = decode_frames(reply.ok.payload.to_bytes())
    np.testing.assert_allclose(rewards, expected_rewards(server, obs, goal), rtol=1e-4)


BAD: dict[str, tuple[str, bytes | None, dict[str, Any], int, str]] = {
    "no token": ("put", encode_frames(images(1)[0]), {"goal_id": "g"}, 401, "token"),
    "wrong token": ("put", encode_frames(images(1)[0]), {"goal_id": "g", "token": "nope"}, 401, "wrong"),
    "delete without token": ("delete", None, {"goal_id": "g"}, 401, "token"),
    # Missing or of the wrong type: 422, as a JSON field over HTTP.
    "no goal_id": ("put", encode_frames(images(1)[0]), {"token": TOKEN}, 422, "'goal_id'"),
    "goal_id not a string": ("get", None, {"goal_id": 7}, 422, "'goal_id' must be a string"),
    "goal_id of 10^7 characters": ("get", None, {"goal_id": "g" * 10_000_000}, 400, "characters)"),
    "bad goal id": (
        "put",
        encode_frames(images(1)[0]),
        {"goal_id": "bad id!", "token": TOKEN},
        400,
        "invalid",
    ),
    "float image": (
        "put",
        encode_frames(np.zeros((SIZE, SIZE, 3), np.float32)),
        {"goal_id": "g", "token": TOKEN},
        400,
        "uint8",
    ),
    "wrong size": (
        "put",
        encode_frames(images(1, size=16)[0]),
        {"goal_id": "g", "token": TOKEN},
        400,
        "[32]",
    ),
    "two frames": (
        "put",
        encode_frames(images(1)[0], images(1)[0]),
        {"goal_id": "g", "token": TOKEN},
        400,
        "one frame",
    ),
    "no payload": ("put", None, {"goal_id": "g", "token": TOKEN}, 400, "no payload"),
    "garbage payload": ("put", b"not a frame at all", {"goal_id": "g", "token": TOKEN}, 400, "magic"),
    "unknown goal": ("get", None, {"goal_id": "never-put"}, 404, "unknown goal_id 'never-put'"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_goal_queries_get_reply_err_naming_the_problem(gserver: tuple[Server, Any], case: str) -> None:
    server, session = gserver
    op, payload, meta, status, words = BAD[case]
    got_status, detail = err(query(session, op, payload, meta))
    assert (got_status, words in detail) == (status, True), detail[:300]
    assert len(detail) < 500
    with server.client() as client:
        assert client.get("/v1/goals/g").status_code == 404  # nothing was stored
        assert client.get("/readyz").status_code == 200


def test_the_zenoh_client_sends_its_token_with_goal_writes(gserver: tuple[Server, Any]) -> None:
    from clients.results import Unauthorized
    from clients.zenoh_client import ZenohRewardClient

    _, session = gserver
    goal = images(1, seed=8)[0]
    with ZenohRewardClient(namespace=NS, session=session) as anonymous:
        with pytest.raises(Unauthorized, match="token"):
            anonymous.put_goal("c-goal", goal)
        assert "c-goal" not in [g.goal_id for g in anonymous.goals()]
    with ZenohRewardClient(namespace=NS, session=session, token=TOKEN) as admin:
        assert admin.put_goal("c-goal", goal).goal_id == "c-goal"
        np.testing.assert_array_equal(admin.goal_image("c-goal"), goal)
        assert admin.delete_goal("c-goal").goal_id == "c-goal"
