"""`ZenohRewardClient`: the reward service over Zenoh queries, with `RewardClient`'s interface.

Queries go to `<ns>/embed`, `<ns>/reward` and `<ns>/models` (docs/wire.md): the payload is DPN tensor
frames, model/version/goal_id ride in a JSON attachment, and a failure comes back as `reply_err` with
`{"status", "detail"}`, which becomes the same typed exception the HTTP client raises.

The service has no goal queryable, so `put_goal` here keeps the goal image in this client and sends it
as the second frame of each reward query (the service embeds it in the same forward pass); a goal_id
this client does not hold is sent as such and resolved by the service's goal registry.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Sequence
from datetime import UTC, datetime
from typing import Any

import numpy as np

from clients.http_client import RetryPolicy, as_image, as_images
from clients.results import (
    BadRequest,
    ClientError,
    EmbedResult,
    GoalInfo,
    ModelInfo,
    RewardResult,
    ServerError,
    Unavailable,
    error_for_status,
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
        timeout_s: how long one query waits for its reply.
        retry: retries while no service answers (restart, not yet up); 503s are retried too.
        scouting: Zenoh multicast scouting (off unless asked: explicit endpoints are predictable).
        session: an open zenoh.Session to use instead of opening one (it is not closed by `close`).
    """

    def __init__(
        self,
        connect: Sequence[str] = (),
        namespace: str = "dpn",
        model: str | None = None,
        version: int | None = None,
        *,
        timeout_s: float = 10.0,
        retry: RetryPolicy | None = None,
        scouting: bool = False,
        session: Any = None,
    ) -> None:
        import zenoh

        self.namespace = namespace
        self.model = model
        self.version = version
        self.timeout_s = timeout_s
        self.retry = retry or RetryPolicy()
        self._own_session = session is None
        self.session = session or zenoh.open(
            zenoh_config("peer", connect=connect, multicast_scouting=scouting)
        )
        self._goals: dict[str, np.ndarray] = {}
        self.queries = 0

    # ------------------------------------------------------------ inference

    def embed(self, images: Any, *, model: str | None = None, version: int | None = None) -> EmbedResult:
        batch = as_images(images)
        frames, meta = self._query(
            "embed", encode_frames(batch), _meta(model or self.model, version or self.version)
        )
        return EmbedResult(np.array(frames[0], dtype=np.float32), *_served(meta))

    def reward(
        self,
        images: Any,
        *,
        goal_id: str | None = None,
        goal_image: Any = None,
        model: str | None = None,
        version: int | None = None,
    ) -> RewardResult:
        if (goal_id is None) == (goal_image is None):
            raise BadRequest("give exactly one of goal_id and goal_image")
        batch = as_images(images)
        meta = _meta(model or self.model, version or self.version)
        if goal_id is not None and goal_id in self._goals:
            goal_image = self._goals[goal_id]
        if goal_image is not None:
            payload = encode_frames(batch, as_image(goal_image))
        else:
            payload, meta["goal_id"] = encode_frames(batch), goal_id
        frames, reply_meta = self._query("reward", payload, meta)
        if len(frames) != 2:
            raise ServerError(f"reward reply holds {len(frames)} frames, expected 2 (rewards, distances)")
        return RewardResult(
            np.array(frames[0], np.float32), np.array(frames[1], np.float32), *_served(reply_meta)
        )

    # ------------------------------------------------------------ goals (client-side, see the module doc)

    def put_goal(self, goal_id: str, image: Any) -> GoalInfo:
        array = as_image(image, "image")
        self._goals[goal_id] = array.copy()
        now = datetime.now(UTC).isoformat()
        return GoalInfo(goal_id, array.shape[0], array.shape[1], len(self._goals), now)

    def delete_goal(self, goal_id: str) -> None:
        self._goals.pop(goal_id, None)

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
        try:
            body: dict[str, Any] = json.loads(payload)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ServerError(f"models reply is not JSON ({exc})") from exc
        return body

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
        replies = list(self.session.get(selector, **kwargs))
        ok = [r.ok for r in replies if r.ok is not None]
        if ok:
            sample = ok[0]
            return (
                sample.payload.to_bytes(),
                sample.attachment.to_bytes() if sample.attachment is not None else None,
            )
        errors = [r.err for r in replies if r.err is not None]
        if not errors:
            return Unavailable(
                f"no reward service answers on zenoh key {selector!r} (is one running and connected?)"
            )
        raw = errors[0].payload.to_bytes()
        try:
            body = json.loads(raw)
            status, detail = int(body["status"]), str(body["detail"])
        except (ValueError, KeyError, TypeError):
            # Zenoh's own errors (a timeout) are plain strings.
            text = raw.decode("utf-8", "replace")
            return Unavailable(f"zenoh query {selector!r} failed: {text}")
        return error_for_status(status, detail)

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
