"""The Zenoh queryables against a real peer: embed, reward, models, reply_err and the liveliness token."""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from metric.wire import FRAME_MEDIA_TYPE, decode_frames, encode_attachment, encode_frames, encode_png
from tests.utils.service import (
    MODEL,
    Server,
    direct_embeddings,
    direct_rewards,
    images,
    make_repo,
    zenoh_service,
)

NS = "test/dpn"


@pytest.fixture(scope="module")
def zserver(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Server, Any]]:
    repo = make_repo(tmp_path_factory.mktemp("zenoh"))
    with zenoh_service(repo, NS, max_delay_ms=50.0) as (server, session, _):
        yield server, session


def query(session: Any, key: str, payload: bytes | None = None, meta: dict[str, Any] | None = None) -> Any:
    kwargs: dict[str, Any] = {"timeout": 20}
    if payload is not None:
        kwargs["payload"] = payload
        kwargs["encoding"] = FRAME_MEDIA_TYPE
    if meta is not None:
        kwargs["attachment"] = encode_attachment(meta)
    replies = list(session.get(key, **kwargs))
    assert len(replies) == 1, f"{len(replies)} replies to {key}"
    return replies[0]


def ok(reply: Any) -> tuple[list[np.ndarray], dict[str, Any]]:
    assert reply.err is None, reply.err.payload.to_bytes()
    sample = reply.ok
    assert str(sample.encoding) == FRAME_MEDIA_TYPE
    return decode_frames(sample.payload.to_bytes()), json.loads(sample.attachment.to_bytes())


def err(reply: Any) -> dict[str, Any]:
    assert reply.ok is None, "expected reply_err"
    body: dict[str, Any] = json.loads(reply.err.payload.to_bytes())
    return body


def test_liveliness_token_names_the_service(zserver: tuple[Server, Any]) -> None:
    server, session = zserver
    tokens = [str(r.ok.key_expr) for r in session.liveliness().get(f"{NS}/service/*", timeout=5)]
    assert tokens == [server.app.state.zenoh.liveliness_key]


def test_zenoh_embed_matches_http_and_a_direct_pass(zserver: tuple[Server, Any]) -> None:
    server, session = zserver
    batch = images(3, seed=60)
    (embeddings,), meta = ok(query(session, f"{NS}/embed", encode_frames(batch)))
    assert meta == {"model": MODEL, "version": 2}
    assert embeddings.dtype == np.float32 and embeddings.shape == (3, 16)
    np.testing.assert_allclose(embeddings, direct_embeddings(server.settings.repo, 2, batch), atol=1e-5)
    # Pinned to a version present but not loaded: loaded on demand, as over HTTP.
    (embeddings,), meta = ok(query(session, f"{NS}/embed", encode_frames(batch), {"version": 1}))
    assert meta == {"model": MODEL, "version": 1}
    np.testing.assert_allclose(embeddings, direct_embeddings(server.settings.repo, 1, batch), atol=1e-5)


def test_zenoh_reward_with_goal_image_and_goal_id(zserver: tuple[Server, Any]) -> None:
    server, session = zserver
    obs, goal = images(4, seed=61), images(1, seed=62)[0]
    want_r, want_d = direct_rewards(server.settings.repo, 2, obs, goal)
    (rewards, distances), meta = ok(query(session, f"{NS}/reward", encode_frames(obs, goal)))
    assert meta["version"] == 2
    np.testing.assert_allclose(rewards, want_r, rtol=1e-4)
    np.testing.assert_allclose(distances, want_d, rtol=1e-4)
    with server.client() as client:
        assert client.put("/v1/goals/zgoal", json={"image": encode_png(goal)}).status_code == 200
    (rewards_by_id, _), _ = ok(query(session, f"{NS}/reward", encode_frames(obs), {"goal_id": "zgoal"}))
    np.testing.assert_allclose(rewards_by_id, rewards, rtol=1e-5)


def test_concurrent_zenoh_queries_are_batched_and_each_gets_its_rows(zserver: tuple[Server, Any]) -> None:
    server, session = zserver
    batches = [images(2, seed=70 + i) for i in range(6)]
    results: dict[int, np.ndarray] = {}
    passes = server.app.state.batcher.passes
    barrier = threading.Barrier(len(batches))

    def call(i: int) -> None:
        barrier.wait()
        (results[i],), _ = ok(query(session, f"{NS}/embed", encode_frames(batches[i])))

    threads = [threading.Thread(target=call, args=(i,)) for i in range(len(batches))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert server.app.state.batcher.passes - passes < len(batches)
    want = direct_embeddings(server.settings.repo, 2, np.concatenate(batches))
    for i in range(len(batches)):
        np.testing.assert_allclose(results[i], want[2 * i : 2 * i + 2], atol=1e-5)


def test_zenoh_models(zserver: tuple[Server, Any]) -> None:
    _, session = zserver
    reply = query(session, f"{NS}/models")
    body = json.loads(reply.ok.payload.to_bytes())
    assert body["default"] == MODEL and body["models"][0]["active"] == 2
    one = json.loads(query(session, f"{NS}/models?name={MODEL}").ok.payload.to_bytes())
    assert one["name"] == MODEL
    assert err(query(session, f"{NS}/models?name=nope"))["status"] == 404


BAD = {
    "no payload": (None, None, 400, "no payload"),
    "garbage payload": (b"garbage!", None, 400, "bad magic"),
    "truncated frame": (encode_frames(images(2))[:-10], None, 400, "data bytes"),
    "float images": (encode_frames(np.full((1, 32, 32, 3), np.nan, np.float32)), None, 400, "must be uint8"),
    "wrong size": (encode_frames(images(1, size=16)), None, 400, "16x16"),
    "over max_batch": (encode_frames(images(17)), None, 413, "max_batch"),
    "two frames to embed": (encode_frames(images(1), images(1)), None, 400, "one frame"),
    "attachment not json": (encode_frames(images(1)), b"\xff{", 400, "attachment is not UTF-8 JSON"),
    "attachment int over 4300 digits": (
        encode_frames(images(1)),
        b'{"v": ' + b"1" * 5000 + b"}",
        400,
        "not UTF-8 JSON",
    ),
    "attachment nested too deep": (
        encode_frames(images(1)),
        b"[" * 100_000 + b"]" * 100_000,
        400,
        "not UTF-8 JSON",
    ),
    # A field of the wrong type is a 422, as in an HTTP JSON body.
    "version a string": (encode_frames(images(1)), b'{"version": "2"}', 422, "'version' must be an integer"),
    "version a bool": (encode_frames(images(1)), b'{"version": true}', 422, "'version' must be an integer"),
    "version a fraction": (
        encode_frames(images(1)),
        b'{"version": 1.5}',
        422,
        "'version' must be an integer",
    ),
    "version zero": (encode_frames(images(1)), b'{"version": 0}', 422, "'version' must be an integer >= 1"),
    "model a number": (encode_frames(images(1)), b'{"model": 3}', 422, "'model' must be a string"),
    "unknown model": (encode_frames(images(1)), b'{"model": "nope"}', 404, "unknown model 'nope'"),
    "unknown model of 10^6 characters": (
        encode_frames(images(1)),
        encode_attachment({"model": "m" * 1_000_000}),
        404,
        "characters)",
    ),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_zenoh_embed_gets_reply_err(zserver: tuple[Server, Any], case: str) -> None:
    _, session = zserver
    payload, attachment, status, message = BAD[case]
    kwargs: dict[str, Any] = {"timeout": 20}
    if payload is not None:
        kwargs["payload"] = payload
    if attachment is not None:
        kwargs["attachment"] = attachment
    (reply,) = list(session.get(f"{NS}/embed", **kwargs))
    body = err(reply)
    assert body["status"] == status and message in body["detail"], body
    assert len(reply.err.payload.to_bytes()) < 1000  # what the client sent is quoted cut short


def test_bad_zenoh_reward_gets_reply_err(zserver: tuple[Server, Any]) -> None:
    _, session = zserver
    assert err(query(session, f"{NS}/reward", encode_frames(images(1))))["status"] == 400  # no goal
    missing = err(query(session, f"{NS}/reward", encode_frames(images(1)), {"goal_id": "absent"}))
    assert missing["status"] == 404 and "'absent'" in missing["detail"]
    two = err(query(session, f"{NS}/reward", encode_frames(images(1), images(2))))
    assert two["status"] == 400 and "must be one image" in two["detail"]
    # ... and it still serves.
    ok(query(session, f"{NS}/embed", encode_frames(images(1))))


def test_a_whole_number_written_with_a_fraction_is_that_version(zserver: tuple[Server, Any]) -> None:
    """As over HTTP (JSON has one number type): 1.0 pins version 1."""
    _, session = zserver
    _, meta = ok(query(session, f"{NS}/embed", encode_frames(images(1)), {"version": 1.0}))
    assert meta["version"] == 1


BAD_GOAL_IDS = {
    "path traversal": "../../etc/passwd",
    "SQL": "x' OR '1'='1",
    "a newline after a good id": "zgoal\n",
    "10^7 characters": "g" * 10_000_000,
}


@pytest.mark.parametrize("case", list(BAD_GOAL_IDS))
def test_a_reward_goal_id_breaking_the_rule_is_a_bounded_400(zserver: tuple[Server, Any], case: str) -> None:
    """The id rule first, as over HTTP: before, these were 404s quoting the id twice (20 MB for this one)."""
    _, session = zserver
    reply = query(session, f"{NS}/reward", encode_frames(images(1)), {"goal_id": BAD_GOAL_IDS[case]})
    body = err(reply)
    assert body["status"] == 400 and "is invalid" in body["detail"], body["detail"][:300]
    assert len(reply.err.payload.to_bytes()) < 500


def test_two_frames_and_a_goal_id_is_a_400(zserver: tuple[Server, Any]) -> None:
    server, session = zserver
    with server.client() as client:
        assert client.put("/v1/goals/zgoal2", json={"image": encode_png(images(1)[0])}).status_code == 200
    reply = query(session, f"{NS}/reward", encode_frames(images(2), images(1)[0]), {"goal_id": "zgoal2"})
    body = err(reply)
    assert body["status"] == 400 and "exactly one of goal_id and goal_image" in body["detail"], body


def test_a_client_mode_session_with_raw_config_keys_is_served(
    tmp_path_factory: pytest.TempPathFactory,
) -> None:
    """What docs/wire.md tells a non-Python client to set: mode client, connect/endpoints, no scouting."""
    import zenoh

    repo = make_repo(tmp_path_factory.mktemp("client-mode"), versions=1)
    with zenoh_service(repo, NS + "/client") as (_, _, endpoint):
        config = zenoh.Config()
        config.insert_json5("mode", '"client"')
        config.insert_json5("connect/endpoints", json.dumps([endpoint]))
        config.insert_json5("scouting/multicast/enabled", "false")
        with zenoh.open(config) as session:
            (embeddings,), meta = ok(query(session, f"{NS}/client/embed", encode_frames(images(2))))
    assert embeddings.shape == (2, 16) and meta == {"model": MODEL, "version": 1}
