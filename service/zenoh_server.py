"""The Zenoh front end: queryables <ns>/embed, <ns>/reward, <ns>/models, <ns>/goals/{put,get,list,delete}
and a liveliness token.

Payloads follow docs/wire.md (DPN tensor frames, JSON attachments). Zenoh calls the queryable
callbacks on its own threads, which must not block; each query is handed to a small pool whose
threads wait on the shared batcher, so concurrent Zenoh and HTTP requests share forward passes.
When the batcher is idle and no other query is in progress, a worker runs the pass itself
(`inline_forward`, saving two hand-offs); with other queries in flight it leaves the pass to the
batcher, whose batches they join.
Every failure is answered with `reply_err` carrying {"status", "detail"} JSON.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import numpy as np
import torch
import zenoh

from metric.wire import (
    FRAME_MEDIA_TYPE,
    JSON_MEDIA_TYPE,
    WireError,
    decode_attachment,
    decode_frames,
    encode_attachment,
    encode_frames,
)
from metric.zenoh_config import unreachable_warning, zenoh_config
from service import goal_ops
from service.errors import ServiceError
from service.goal_ops import check_token
from service.inference import Inference
from service.registry import Registry
from service.settings import Settings
from service.telemetry import Metrics

log = logging.getLogger("dpn.service")

REPLY_TIMEOUT_S = 30.0


def _result(future: Future[Any]) -> Any:
    """A batch's result; a pass stuck past REPLY_TIMEOUT_S is the server's trouble (503), not a bug (500)."""
    try:
        return future.result(timeout=REPLY_TIMEOUT_S)
    except TimeoutError as exc:
        raise ServiceError(503, f"the forward pass took over {REPLY_TIMEOUT_S:g} s; retry") from exc


# A field of the wrong type is a 422, as the same field in an HTTP JSON body is (docs/wire.md).
def _pin(meta: dict[str, Any]) -> tuple[str | None, int | None]:
    model, version = meta.get("model"), meta.get("version")
    if model is not None and not isinstance(model, str):
        raise ServiceError(422, "attachment field 'model' must be a string")
    # As in an HTTP body (service/api/schemas.py json_number): 2 and 2.0 are version 2, "2" and true
    # are not versions. Beyond 2**63 a float's digits are rounding, and pydantic refuses it too.
    if isinstance(version, float) and version.is_integer() and abs(version) < 2**63:
        version = int(version)
    if version is not None and (isinstance(version, bool) or not isinstance(version, int) or version < 1):
        raise ServiceError(422, "attachment field 'version' must be an integer >= 1")
    return model, version


def _string(meta: dict[str, Any], key: str) -> str | None:
    value = meta.get(key)
    if value is not None and not isinstance(value, str):
        raise ServiceError(422, f"attachment field {key!r} must be a string")
    return value


class ZenohServer:
    """One Zenoh session serving the registry's models."""

    def __init__(
        self, settings: Settings, registry: Registry, inference: Inference, metrics: Metrics
    ) -> None:
        self.settings = settings
        self.registry = registry
        self.inference = inference
        self.metrics = metrics
        self.ns = settings.namespace
        self.session: zenoh.Session | None = None
        self._pool = ThreadPoolExecutor(settings.zenoh_workers, thread_name_prefix="dpn-zenoh")
        self._declared: list[Any] = []
        self._pending = 0  # queries handed to the pool and not yet answered
        self._pending_lock = threading.Lock()
        # With more than one torch thread an inline pass would start an OpenMP team in a Zenoh
        # worker, and teams beyond the batcher's make every pass slower (Batcher.run says why).
        self._inline_forward = settings.inline_forward and torch.get_num_threads() == 1

    def start(self) -> None:
        flags = (
            self.settings.zenoh_listen,
            self.settings.zenoh_connect,
            self.settings.zenoh_scouting,
            self.settings.zenoh_config,
        )
        # Scouting is off by default: a user on a LAN who relied on it must hear why nobody answers.
        warning = unreachable_warning(*flags)
        if warning is not None:
            log.warning("%s (--zenoh-listen, --zenoh-connect, --zenoh-scouting)", warning)
        tls = self.settings.zenoh_tls()
        config = zenoh_config(self.settings.zenoh_mode, *flags, tls)
        self.session = session = zenoh.open(config)
        if tls is not None:
            log.info("zenoh: mutual TLS on every link (certificate %s, CA %s)", tls.cert, tls.ca)
        handlers: dict[str, Callable[[zenoh.Query], tuple[bytes, str, dict[str, Any] | None]]] = {
            "embed": self._embed,
            "reward": self._reward,
            "models": self._models,
            "goals/put": self._goal_put,
            "goals/get": self._goal_get,
            "goals/list": self._goal_list,
            "goals/delete": self._goal_delete,
        }
        for name, handler in handlers.items():
            key = f"{self.ns}/{name}"
            # complete=True lets Zenoh route each query to one replica instead of every one of them.
            self._declared.append(
                session.declare_queryable(key, self._dispatcher(key, name, handler), complete=True)
            )
        self.liveliness_key = f"{self.ns}/service/{session.zid()}"
        self._declared.append(session.liveliness().declare_token(self.liveliness_key))
        log.info("zenoh: serving %s/{embed,reward,models,goals/*} as %s", self.ns, session.zid())

    def stop(self) -> None:
        for entity in reversed(self._declared):
            entity.undeclare()
        self._declared.clear()
        self._pool.shutdown(wait=True, cancel_futures=True)
        if self.session is not None:
            self.session.close()
            self.session = None

    def _dispatcher(
        self, key: str, name: str, handler: Callable[[zenoh.Query], tuple[bytes, str, dict[str, Any] | None]]
    ) -> Callable[[zenoh.Query], None]:
        def on_query(query: zenoh.Query) -> None:
            arrived = time.perf_counter()
            # The pool's queue would hold every payload of a flood: past the bound, refuse at once.
            with self._pending_lock:
                full = self._pending >= self.settings.max_inflight
                if not full:
                    self._pending += 1
            if full:
                self.metrics.overloaded.inc()
                self.metrics.requests.labels("zenoh", name, "503").inc()
                self._reply_err(
                    query,
                    503,
                    f"overloaded: {self.settings.max_inflight} queries in progress (max_inflight); retry later",
                )
                query.drop()
                return
            self._pool.submit(self._answer, key, name, handler, query, arrived)

        return on_query

    def _answer(
        self,
        key: str,
        name: str,
        handler: Callable[[zenoh.Query], tuple[bytes, str, dict[str, Any] | None]],
        query: zenoh.Query,
        arrived: float,
    ) -> None:
        self.metrics.zenoh_queue.labels(name).observe(time.perf_counter() - arrived)
        status = 200
        try:
            payload, encoding, meta = handler(query)
            attachment = encode_attachment(meta) if meta is not None else None
            query.reply(key, payload, encoding=zenoh.Encoding(encoding), attachment=attachment)
        except ServiceError as exc:
            status = exc.status
            self._reply_err(query, status, exc.detail, exc.fields)
        except WireError as exc:
            status = 400
            self._reply_err(query, status, str(exc))
        except Exception as exc:  # a reply must always come back, or the querier waits for its timeout
            status = 500
            log.exception("zenoh %s failed", key)
            self._reply_err(query, 500, f"internal error: {type(exc).__name__}: {exc}")
        finally:
            query.drop()
            with self._pending_lock:
                self._pending -= 1
            self.metrics.requests.labels("zenoh", name, str(status)).inc()
            self.metrics.latency.labels("zenoh", name).observe(time.perf_counter() - arrived)

    def _inline(self) -> bool:
        """Run this query's pass in its worker: only for a lone query (this one is the only one pending),
        and only with one torch thread (see __init__).

        With others in flight, an inline pass of one image runs while they queue, and the passes
        alternate one image, then the rest: 16 concurrent clients got batches of 5 on average instead
        of 7.5 without inline passes (docs/benchmarks.md).
        """
        return self._inline_forward and self._pending <= 1

    @staticmethod
    def _reply_err(
        query: zenoh.Query, status: int, detail: str, fields: dict[str, Any] | None = None
    ) -> None:
        body = json.dumps({**(fields or {}), "status": status, "detail": detail}).encode()
        try:
            query.reply_err(body, encoding=zenoh.Encoding(JSON_MEDIA_TYPE))
        except zenoh.ZError:
            log.warning("zenoh: could not send reply_err (%s)", detail)

    @staticmethod
    def _meta(query: zenoh.Query) -> dict[str, Any]:
        return decode_attachment(query.attachment.to_bytes() if query.attachment is not None else None)

    @staticmethod
    def _request(query: zenoh.Query) -> tuple[list[np.ndarray], dict[str, Any]]:
        if query.payload is None:
            raise ServiceError(400, "the query has no payload: send DPN tensor frames (docs/wire.md)")
        try:
            frames = decode_frames(query.payload.to_bytes())
        except WireError:
            raise
        except (ValueError, OverflowError) as exc:  # dims whose product overflows int64 (metric.wire)
            raise ServiceError(400, f"frame shape is impossibly large ({exc})") from exc
        return frames, ZenohServer._meta(query)

    def _embed(self, query: zenoh.Query) -> tuple[bytes, str, dict[str, Any] | None]:
        frames, meta = self._request(query)
        if len(frames) != 1:
            raise ServiceError(400, f"embed takes one frame (uint8 [N, H, W, 3]), got {len(frames)}")
        model, version = _pin(meta)
        job = self.inference.start_embed(
            frames[0], self.registry.resolve(model, version), inline=self._inline()
        )
        embeddings = job.finish(_result(job.future))
        served = job.served
        return encode_frames(embeddings), FRAME_MEDIA_TYPE, {"model": served.name, "version": served.version}

    def _reward(self, query: zenoh.Query) -> tuple[bytes, str, dict[str, Any] | None]:
        frames, meta = self._request(query)
        if len(frames) not in (1, 2):
            raise ServiceError(
                400, f"reward takes one or two frames (images, then a goal image), got {len(frames)}"
            )
        model, version = _pin(meta)
        goal_id = _string(meta, "goal_id")
        if goal_id is not None:
            goal_ops.goal_id_or_400(goal_id)  # the rule first: only a valid id is looked up (or quoted)
        # Type-checked by start_reward, with the 422 HTTP gives for a wrong reward_transform.
        transform = meta.get("reward_transform")
        goal_image = frames[1] if len(frames) == 2 else None
        served = self.registry.resolve(model, version)
        job = self.inference.start_reward(
            frames[0],
            served,
            goal_id=goal_id,
            goal_image=goal_image,
            inline=self._inline(),
            transform=transform,
        )
        rewards, distances = job.finish(_result(job.future))
        return (
            encode_frames(rewards, distances),
            FRAME_MEDIA_TYPE,
            {"model": served.name, "version": served.version, "reward_transform": job.transform},
        )

    def _models(self, query: zenoh.Query) -> tuple[bytes, str, dict[str, Any] | None]:
        name = query.parameters.get("name")  # describe() quotes an unknown one cut short
        if name:
            body: dict[str, Any] = self.registry.describe(name)
        else:
            names = [n for n in self.registry.names() if self.registry.state(n)]
            body = {
                "default": self.registry.default_name(),
                "models": [self.registry.describe(n) for n in names],
                "max_batch": self.settings.max_batch,
            }
        return json.dumps(body).encode(), JSON_MEDIA_TYPE, None

    # ------------------------------------------------------------ goals (same rules as /v1/goals)

    def _goal_id(self, meta: dict[str, Any], write: bool) -> str:
        goal_id = _string(meta, "goal_id")
        if goal_id is None:
            raise ServiceError(422, "attachment field 'goal_id' (a string) is required")
        if write and self.settings.admin_goal_writes:
            token = meta.get("token")
            check_token(
                self.settings,
                token if isinstance(token, str) else None,
                "attachment field 'token': the server sets admin_goal_writes",
            )
        return goal_id

    def _goal_put(self, query: zenoh.Query) -> tuple[bytes, str, dict[str, Any] | None]:
        frames, meta = self._request(query)
        goal_id = self._goal_id(meta, write=True)
        if len(frames) != 1:
            raise ServiceError(400, f"goals/put takes one frame (uint8 [H, W, 3]), got {len(frames)}")
        goal = goal_ops.put_goal(self.registry, goal_id, frames[0])
        return json.dumps(goal_ops.goal_dict(goal)).encode(), JSON_MEDIA_TYPE, None

    def _goal_get(self, query: zenoh.Query) -> tuple[bytes, str, dict[str, Any] | None]:
        goal = goal_ops.get_goal(self.registry, self._goal_id(self._meta(query), write=False))
        return encode_frames(goal.image), FRAME_MEDIA_TYPE, goal_ops.goal_dict(goal)

    def _goal_list(self, query: zenoh.Query) -> tuple[bytes, str, dict[str, Any] | None]:
        body = {"goals": [goal_ops.goal_dict(g) for g in self.registry.goals.all()]}
        return json.dumps(body).encode(), JSON_MEDIA_TYPE, None

    def _goal_delete(self, query: zenoh.Query) -> tuple[bytes, str, dict[str, Any] | None]:
        goal_id = self._goal_id(self._meta(query), write=True)
        goal = goal_ops.delete_goal(self.registry, goal_id)
        return json.dumps(goal_ops.goal_dict(goal)).encode(), JSON_MEDIA_TYPE, None
