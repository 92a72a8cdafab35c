"""`ZenohRewardClient`: the reward service over Zenoh queries, with `RewardClient`'s interface.

Queries go to `<ns>/embed`, `<ns>/reward`, `<ns>/models` and `<ns>/goals/{put,get,list,delete}`
(docs/wire.md): the payload is DPN tensor frames, model/version/goal_id ride in a JSON attachment, and
a failure comes back as `reply_err` with `{"status", "detail"}`, which becomes the same typed exception
the HTTP client raises. Goals live in the service's goal store, so a goal registered here is usable
over HTTP and the other way round.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import zenoh

from clients.chunking import BatchLimit, join_embeddings, join_rewards
from clients.http_client import RetryPolicy, as_image, as_images
from clients.results import (
    UNNAMED_TRANSFORM,
    BadRequest,
    ClientError,
    EmbedResult,
    GoalInfo,
    ModelInfo,
    RewardResult,
    ServerError,
    Unavailable,
    error_for_status,
    goal_info,
    model_info,
)
from metric.wire import (
    FRAME_MEDIA_TYPE,
    WireError,
    decode_attachment,
    decode_frames,
    encode_attachment,
    encode_frames,
)
from metric.zenoh_config import zenoh_config

log = logging.getLogger("clients.zenoh")


class ZenohRewardClient:
    """Client of the reward service's Zenoh queryables.

    Args:
        connect: Zenoh endpoints to connect to, e.g. ["tcp/127.0.0.1:7447"] (ignored if `session` is given).
        namespace: the service's key prefix.
        model, version: as for `RewardClient`.
        token: the admin token, sent with goal writes (needed where the service sets admin_goal_writes).
        timeout_s: how long one query waits for its reply.
        retry: retries while no service answers (restart, not yet up); 503s are retried too.
        scouting: Zenoh multicast scouting (off unless asked: explicit endpoints are predictable).
        session: an open zenoh.Session to use instead of opening one (it is not closed by `close`).
        max_batch: as for `RewardClient` (split bigger batches; None: learn it from the first 413).
    """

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
        scouting: bool = False,
        session: Any = None,
        max_batch: int | None = None,
    ) -> None:
        self.namespace = namespace
        self.model = model
        self.version = version
        self.token = token
        self.timeout_s = timeout_s
        self.retry = retry or RetryPolicy()
        self.limit = BatchLimit(max_batch)
        self._own_session = session is None
        self.session = session or zenoh.open(
            zenoh_config("peer", connect=connect, multicast_scouting=scouting)
        )
        self.queries = 0

    # ------------------------------------------------------------ inference

    def embed(self, images: Any, *, model: str | None = None, version: int | None = None) -> EmbedResult:
        batch = as_images(images)
        model = model or self.model

        def call(chunk: np.ndarray, version: int | None) -> EmbedResult:
            frames, meta = self._query("embed", encode_frames(chunk), _meta(model, version))
            return EmbedResult(np.array(frames[0], dtype=np.float32), *_served(meta))

        return self.limit.chunked(call, batch, version or self.version, join_embeddings)

    def reward(
        self,
        images: Any,
        *,
        goal_id: str | None = None,
        goal_image: Any = None,
        model: str | None = None,
        version: int | None = None,
        reward_transform: str | None = None,
    ) -> RewardResult:
        """As `RewardClient.reward`: `reward_transform` None takes the model's."""
        if (goal_id is None) == (goal_image is None):
            raise BadRequest("give exactly one of goal_id and goal_image")
        batch = as_images(images)
        goal = None if goal_image is None else as_image(goal_image)
        model = model or self.model

        def call(chunk: np.ndarray, version: int | None) -> RewardResult:
            meta = _meta(model, version)
            if reward_transform is not None:
                meta["reward_transform"] = reward_transform
            if goal is not None:
                payload = encode_frames(chunk, goal)
            else:
                payload, meta["goal_id"] = encode_frames(chunk), goal_id
            frames, reply_meta = self._query("reward", payload, meta)
            if len(frames) != 2:
                raise ServerError(f"reward reply holds {len(frames)} frames, expected 2 (rewards, distances)")
            return RewardResult(
                np.array(frames[0], np.float32),
                np.array(frames[1], np.float32),
                *_served(reply_meta),
                str(reply_meta.get("reward_transform", UNNAMED_TRANSFORM)),
            )

        return self.limit.chunked(call, batch, version or self.version, join_rewards)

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

    def models(self) -> list[ModelInfo]:
        return [model_info(m) for m in self._models(None)["models"]]

    def model_info(self, name: str | None = None) -> ModelInfo:
        name = name or self.model or self._models(None).get("default")
        if name is None:
            raise Unavailable("the service serves no model")
        return model_info(self._models(name))

    def active_version(self, name: str | None = None) -> int:
        info = self.model_info(name)
        if info.active is None:
            raise Unavailable(f"model {info.name!r} has no active version yet")
        return info.active

    def pin(self, version: int | None = None) -> int:
        self.version = version if version is not None else self.active_version()
        return self.version

    def unpin(self) -> None:
        self.version = None

    def ready(self) -> bool:
        """Whether a service's liveliness token is visible under the namespace."""
        return bool(list(self.session.liveliness().get(f"{self.namespace}/service/*", timeout=1.0)))

    def _models(self, name: str | None) -> dict[str, Any]:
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

    def _get(
        self, selector: str, payload: bytes | None, attachment: bytes | None, name: str
    ) -> tuple[bytes, bytes | None]:
        """One query with retries while nobody answers (or 503); (payload, attachment) of the reply."""
        waits = self.retry.waits()
        failures = 0
        first_failure = 0.0
        kwargs: dict[str, Any] = {"timeout": self.timeout_s}
        if payload is not None:
            kwargs.update(payload=payload, encoding=FRAME_MEDIA_TYPE)
        if attachment is not None:
            kwargs["attachment"] = attachment
        while True:
            self.queries += 1
            outcome = self._get_once(selector, kwargs)
            if not isinstance(outcome, ClientError):
                if failures:
                    log.warning(
                        "reward service on zenoh %s is back after %d failed tries (%.1f s); continuing",
                        self.namespace,
                        failures,
                        time.monotonic() - first_failure,
                    )
                return outcome
            error = outcome
            if not isinstance(error, Unavailable):
                raise error
            if not failures:
                first_failure = time.monotonic()
            failures += 1
            wait = next(waits, None)
            if wait is None:
                raise error
            log.warning("zenoh %s: %s; retry %d in %.2f s", name, error.message, failures, wait)
            time.sleep(wait)

    def _get_once(self, selector: str, kwargs: dict[str, Any]) -> tuple[bytes, bytes | None] | ClientError:
        # One replica answers each query (its queryables are complete), so the first reply is the
        # answer: taking it at once, instead of waiting for the end-of-query message that follows,
        # saves 0.03-0.25 ms per call (docs/benchmarks.md).
        try:
            reply = self.session.get(selector, **kwargs).recv()
        except zenoh.ZError:  # the query ended without any reply
            return Unavailable(
                f"no reward service answers on zenoh key {selector!r} (is one running and connected?)"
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

    def __enter__(self) -> ZenohRewardClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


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
