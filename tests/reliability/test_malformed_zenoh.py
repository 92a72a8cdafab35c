"""Malformed Zenoh payloads: each gets `reply_err` with a 4xx status naming the problem; service serves on."""

from __future__ import annotations

import json
import struct
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from metric.wire import FRAME_HEADER, FRAME_MAGIC, decode_frames, encode_frames
from tests.utils.service import SIZE, free_port, images, make_repo, running, settings_for, zenoh_peer


def header(
    magic: bytes = FRAME_MAGIC, version: int = 1, code: int = 1, ndim: int = 4, reserved: int = 0
) -> bytes:
    return FRAME_HEADER.pack(magic, version, code, ndim, reserved)


GOOD = encode_frames(images(2))
rng = np.random.default_rng(5)
PAYLOADS: dict[str, tuple[str, bytes | None, bytes | None]] = {
    # name: (key, payload, attachment)
    "no payload": ("embed", None, None),
    "empty": ("embed", b"", None),
    "truncated header": ("embed", GOOD[:5], None),
    "truncated dims": ("embed", GOOD[: 8 + 6], None),
    "truncated data": ("embed", GOOD[:-100], None),
    "bad magic": ("embed", b"NOPE" + GOOD[4:], None),
    "bad version": ("embed", header(version=9) + GOOD[8:], None),
    "unknown dtype code": ("embed", header(code=7) + GOOD[8:], None),
    "ndim zero": ("embed", header(ndim=0) + GOOD[8:], None),
    "ndim nine": ("embed", header(ndim=9) + GOOD[8:], None),
    "reserved byte set": ("embed", header(reserved=1) + GOOD[8:], None),
    "dims overflow int64": ("embed", header() + struct.pack("<4I", *(2**32 - 1,) * 4) + b"x" * 64, None),
    "huge dims, few bytes": ("embed", header() + struct.pack("<4I", 65536, 65536, 1, 1) + b"x" * 64, None),
    "trailing garbage": ("embed", GOOD + b"\x01\x02\x03", None),
    "five frames": ("embed", GOOD * 5, None),
    "two frames to embed": ("embed", GOOD * 2, None),
    "float32 images": ("embed", encode_frames(images(1).astype(np.float32)), None),
    "wrong image size": ("embed", encode_frames(images(1, size=SIZE + 4)), None),
    "three channels missing": ("embed", encode_frames(images(1)[..., 0]), None),
    "random bytes": ("embed", rng.integers(0, 256, 4096, dtype=np.uint8).tobytes(), None),
    "attachment not JSON": ("embed", GOOD, b"\xff\xfe{"),
    "attachment a list": ("embed", GOOD, b"[1, 2]"),
    "version a string": ("embed", GOOD, json.dumps({"version": "two"}).encode()),
    "version a bool": ("embed", GOOD, json.dumps({"version": True}).encode()),
    "unknown model": ("embed", GOOD, json.dumps({"model": "nope"}).encode()),
    "reward without goal": ("reward", GOOD, None),
    "reward goal_id a number": ("reward", GOOD, json.dumps({"goal_id": 3}).encode()),
    "reward unknown goal": ("reward", GOOD, json.dumps({"goal_id": "nope"}).encode()),
    "reward goal of two images": ("reward", encode_frames(images(1), images(2)), None),
    "reward goal wrong size": ("reward", encode_frames(images(1), images(1, size=SIZE * 2)[0]), None),
}


@pytest.fixture(scope="module")
def zenoh_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Any, Any]]:
    repo = make_repo(tmp_path_factory.mktemp("malformed"), versions=1)
    zport = free_port()
    settings = settings_for(repo, zenoh=True, zenoh_listen=[f"tcp/127.0.0.1:{zport}"])
    with running(settings) as server:
        session = zenoh_peer(f"tcp/127.0.0.1:{zport}")
        try:
            yield server, session
        finally:
            session.close()


def query(session: Any, key: str, payload: bytes | None, attachment: bytes | None) -> list[Any]:
    kwargs: dict[str, Any] = {"timeout": 20}
    if payload is not None:
        kwargs["payload"] = payload
    if attachment is not None:
        kwargs["attachment"] = attachment
    for _ in range(50):  # the first query may precede route discovery
        replies = list(session.get(f"dpn/{key}", **kwargs))
        if replies:
            return replies
    return []


@pytest.mark.parametrize("case", list(PAYLOADS))
def test_malformed_payload_gets_reply_err_and_service_serves_on(
    zenoh_server: tuple[Any, Any], case: str
) -> None:
    server, session = zenoh_server
    key, payload, attachment = PAYLOADS[case]
    (reply,) = query(session, key, payload, attachment)
    assert reply.ok is None, f"{case}: answered as if valid"
    body = json.loads(reply.err.payload.to_bytes())
    assert 400 <= body["status"] < 500, body
    assert body["detail"], body
    (good,) = query(session, "embed", GOOD, None)
    assert good.ok is not None and decode_frames(good.ok.payload.to_bytes())[0].shape == (2, 16)
    with server.client() as client:
        assert client.get("/readyz").status_code == 200
