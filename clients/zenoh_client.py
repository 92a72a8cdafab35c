"""`ZenohRewardClient`: the reward service over Zenoh queries, with `RewardClient`'s interface.

Queries go to `<ns>/embed`, `<ns>/reward`, `<ns>/models` and `<ns>/goals/{put,get,list,delete}`
(docs/wire.md): the payload is DPN tensor frames, model/version/goal_id ride in a JSON attachment, and
a failure comes back as `reply_err` with `{"status", "detail"}`, which becomes the same typed exception
the HTTP client raises. Goals live in the service's goal store, so a goal registered here is usable
over HTTP and the other way round. What both transports share (chunking, pins, retries) is in
clients/core.py.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from typing import Any

import numpy as np
import zenoh

from clients.core import ClientCore, RetryPolicy, as_image
from clients.results import (
    UNNAMED_TRANSFORM,
    ClientError,
    EmbedResult,
    GoalInfo,
    RewardResult,
    ServerError,
    Unavailable,
    error_for_status,
    goal_info,
)
from metric.wire import (
    FRAME_MEDIA_TYPE,
    WireError,
    decode_attachment,
    decode_frames,
    encode_attachment,
    encode_frames,
)
from metric.zenoh_config import MULTICAST_SCOUTING, ZenohMode, ZenohTLS, zenoh_config


class ZenohRewardClient(ClientCore):
    """Client of the reward service's Zenoh queryables.

    Args:
        connect: Zenoh endpoints to connect to, e.g. ["tcp/127.0.0.1:7447"] (ignored if `session` is given).
        namespace: the service's key prefix.
        model, version: as for `RewardClient`.
        token: the admin token, sent with goal writes (needed where the service sets admin_goal_writes).
        timeout_s: how long one query waits for its reply.
        retry: retries while no service answers (restart, not yet up); 503s are retried too.
        scouting: Zenoh multicast scouting (metric.zenoh_config's default: off, endpoints are explicit).
        tls: mutual TLS files (`metric.zenoh_config.ZenohTLS`): the endpoints are then tls/<host>:<port>.
        mode: the Zenoh session's mode; "client" talks to its router only, which a router with access
            control needs (deploy/zenoh-router-acl.json5), "peer" may also link to other peers directly.
        session: an open zenoh.Session to use instead of opening one (it is not closed by `close`).
        max_batch: as for `RewardClient` (split bigger batches; None: learn it from the first 413).
    """

    log = logging.getLogger("clients.zenoh")

    def __init__(
        self,
        connect: Sequence[str] = (),
        namespace: str = "dpn",
        model: str | None = None,
        version: int | None = None,
        *,
        token: str | None = None,
        timeout_s: float = 10.0,
        retry: RetryPolicy | None = None,
        scouting: bool = MULTICAST_SCOUTING,
        session: Any = None,
        max_batch: int | None = None,
        tls: ZenohTLS | None = None,
        mode: ZenohMode = "peer",
    ) -> None:
        super().__init__(model, version, retry, max_batch)
        self.namespace = namespace
        self.token = token
        self.timeout_s = timeout_s
        self._own_session = session is None
        self.session = session or zenoh.open(
            zenoh_config(mode, connect=connect, multicast_scouting=scouting, tls=tls)
        )
        self.queries = 0

    # ------------------------------------------------------------ inference

    def _embed_once(self, batch: np.ndarray, model: str | None, version: int | None) -> EmbedResult:
        frames, meta = self._query("embed", encode_frames(batch), _meta(model, version))
        return EmbedResult(np.array(frames[0], dtype=np.float32), *_served(meta))

    def _reward_once(
        self,
        batch: np.ndarray,
        goal_id: str | None,
        goal: np.ndarray | None,
        model: str | None,
        version: int | None,
        transform: str | None,
    ) -> RewardResult:
        meta = _meta(model, version)
        if transform is not None:
            meta["reward_transform"] = transform
        if goal is not None:
            payload = encode_frames(batch, goal)
        else:
            payload, meta["goal_id"] = encode_frames(batch), goal_id
        frames, reply_meta = self._query("reward", payload, meta)
        if len(frames) != 2:
            raise ServerError(f"reward reply holds {len(frames)} frames, expected 2 (rewards, distances)")
        return RewardResult(
            np.array(frames[0], np.float32),
            np.array(frames[1], np.float32),
            *_served(reply_meta),
            str(reply_meta.get("reward_transform", UNNAMED_TRANSFORM)),
        )

    # ------------------------------------------------------------ goals (the service's goal store)

    def put_goal(self, goal_id: str, image: Any) -> GoalInfo:
        """Register (or replace) a goal image under `goal_id`."""
        payload = encode_frames(as_image(image, "image"))
        data, _ = self._get(
            f"{self.namespace}/goals/put", payload, self._goal_meta(goal_id, True), "goals/put"
        )
        return goal_info(_json(data, "goals/put"))

    def goals(self) -> list[GoalInfo]:
        data, _ = self._get(f"{self.namespace}/goals/list", None, None, "goals/list")
        return [goal_info(g) for g in _json(data, "goals/list")["goals"]]

    def goal_image(self, goal_id: str) -> np.ndarray:
        """The stored goal image, uint8 [H, W, 3]."""
        data, _ = self._get(f"{self.namespace}/goals/get", None, self._goal_meta(goal_id, False), "goals/get")
        try:
            (image,) = decode_frames(data)
        except (WireError, ValueError) as exc:
            raise ServerError(f"goals/get reply is not one DPN tensor frame ({exc})") from exc
        return np.array(image)

    def delete_goal(self, goal_id: str) -> GoalInfo:
        """Remove a goal; returns what was removed."""
        data, _ = self._get(
            f"{self.namespace}/goals/delete", None, self._goal_meta(goal_id, True), "goals/delete"
        )
        return goal_info(_json(data, "goals/delete"))

    def _goal_meta(self, goal_id: str, write: bool) -> bytes:
        meta: dict[str, Any] = {"goal_id": goal_id}
        if write and self.token:
            meta["token"] = self.token
        return encode_attachment(meta)

    # ------------------------------------------------------------ models and versions

    def ready(self) -> bool:
        """Whether a service's liveliness token is visible under the namespace."""
        return bool(list(self.session.liveliness().get(f"{self.namespace}/service/*", timeout=1.0)))

    def _models_body(self, name: str | None) -> dict[str, Any]:
        selector = f"{self.namespace}/models" + (f"?name={name}" if name else "")
        payload, _ = self._get(selector, None, None, "models")
        return _json(payload, "models")

    # ------------------------------------------------------------ plumbing

    def _query(
        self, name: str, payload: bytes, meta: dict[str, Any]
    ) -> tuple[list[np.ndarray], dict[str, Any]]:
        data, attachment = self._get(f"{self.namespace}/{name}", payload, encode_attachment(meta), name)
        try:
            return decode_frames(data), decode_attachment(attachment)
        except WireError as exc:
            raise ServerError(f"{name} reply does not follow docs/wire.md: {exc}") from exc

    def _where(self) -> str:
        return f"on zenoh {self.namespace}"

    def _get(
        self, selector: str, payload: bytes | None, attachment: bytes | None, name: str
    ) -> tuple[bytes, bytes | None]:
        """One query with retries while nobody answers (or 503); (payload, attachment) of the reply."""
        kwargs: dict[str, Any] = {"timeout": self.timeout_s}
        if payload is not None:
            kwargs.update(payload=payload, encoding=FRAME_MEDIA_TYPE)
        if attachment is not None:
            kwargs["attachment"] = attachment

        def attempt() -> tuple[bytes, bytes | None]:
            self.queries += 1
            outcome = self._get_once(selector, kwargs)
            if isinstance(outcome, ClientError):
                raise outcome
            return outcome

        return self._retrying(attempt, f"zenoh {name}")

    def _get_once(self, selector: str, kwargs: dict[str, Any]) -> tuple[bytes, bytes | None] | ClientError:
        # One replica answers each query (its queryables are complete), so the first reply is the
        # answer: taking it at once, instead of waiting for the end-of-query message that follows,
        # saves 0.03-0.25 ms per call (docs/benchmarks.md).
        try:
            reply = self.session.get(selector, **kwargs).recv()
        except zenoh.ZError:  # the query ended without any reply
            # A router's access control drops a query it denies just as silently (no reply at all).
            return Unavailable(
                f"no reward service answers on zenoh key {selector!r} (is one running and connected, "
                "and, behind a router with access control, may this identity send it?)"
            )
        if reply.ok is not None:
            sample = reply.ok
            return (
                sample.payload.to_bytes(),
                sample.attachment.to_bytes() if sample.attachment is not None else None,
            )
        raw = reply.err.payload.to_bytes()
        try:
            body = json.loads(raw)
            status, detail = int(body["status"]), str(body["detail"])
        except (ValueError, KeyError, TypeError):
            # Zenoh's own errors (a timeout) are plain strings.
            text = raw.decode("utf-8", "replace")
            return Unavailable(f"zenoh query {selector!r} failed: {text}")
        return error_for_status(status, detail, body)

    def close(self) -> None:
        if self._own_session:
            self.session.close()


def _meta(model: str | None, version: int | None) -> dict[str, Any]:
    meta: dict[str, Any] = {}
    if model is not None:
        meta["model"] = model
    if version is not None:
        meta["version"] = version
    return meta


def _served(meta: dict[str, Any]) -> tuple[str, int]:
    if "model" not in meta or "version" not in meta:
        raise ServerError("the reply's attachment does not name the model version that computed it")
    return str(meta["model"]), int(meta["version"])


def _json(payload: bytes, name: str) -> dict[str, Any]:
    try:
        body = json.loads(payload)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ServerError(f"{name} reply is not JSON ({exc})") from exc
    if not isinstance(body, dict):
        raise ServerError(f"{name} reply is not a JSON object")
    return body
