"""ASGI middleware: the body-size limit and in-flight bound (both answered before any parsing), and
per-route request metrics."""

from __future__ import annotations

import asyncio
import json
import time

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.telemetry import Metrics

# A declared body this far past the limit is not worth receiving: the 413 closes the connection.
# Below it, the server discards the rest as it arrives (holding none of it), so the client can
# finish sending and read the 413 on a connection it keeps.
CLOSE_BEYOND = 8 << 20

# Requests that queue for a forward pass: bounded in number, so a flood costs refusals, not memory.
INFERENCE_PATHS = frozenset({"/v1/embed", "/v1/reward", "/v1/points"})


async def _send_json(
    send: Send, status: int, detail: str, extra: list[tuple[bytes, bytes]] | None = None
) -> None:
    body = json.dumps({"detail": detail}).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    await send({"type": "http.response.start", "status": status, "headers": headers + (extra or [])})
    await send({"type": "http.response.body", "body": body})


class BodyLimit:
    """Bounds each request body (413) and the inference requests in progress (503).

    A Content-Length over `max_bytes` is answered from the headers alone; a body without one is
    counted as it streams in and refused the moment it passes the limit. Only bodies within the
    limit are held (whole, as FastAPI would), and at most `max_inflight` inference requests are.
    """

    def __init__(
        self, app: ASGIApp, max_bytes: int, max_inflight: int, metrics: Metrics, body_timeout_s: float = 30.0
    ) -> None:
        self.app = app
        self.body_timeout_s = body_timeout_s
        self.max_bytes = max_bytes
        self.max_inflight = max_inflight
        self.metrics = metrics
        self.inflight = 0  # only touched on the event loop: no lock needed

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        counted = scope["path"] in INFERENCE_PATHS
        if counted and self.inflight >= self.max_inflight:
            self.metrics.overloaded.inc()
            detail = f"overloaded: {self.inflight} requests in progress (max_inflight {self.max_inflight}); retry later"
            await _send_json(send, 503, detail, [(b"retry-after", b"1")])
            return
        if counted:
            self.inflight += 1
        try:
            await self._limited(scope, receive, send)
        finally:
            if counted:
                self.inflight -= 1

    async def _limited(self, scope: Scope, receive: Receive, send: Send) -> None:
        too_large = f"request body is over max_body_bytes ({self.max_bytes} bytes)"
        for name, value in scope["headers"]:
            if name == b"content-length" and value.isdigit() and int(value) > self.max_bytes:
                close = int(value) - self.max_bytes > CLOSE_BEYOND
                await _send_json(send, 413, too_large, [(b"connection", b"close")] if close else None)
                return
        chunks: list[bytes] = []
        total = 0
        more = True
        while more:
            try:
                message = await asyncio.wait_for(receive(), self.body_timeout_s)
            except TimeoutError:
                detail = f"request body stalled for over body_timeout_s ({self.body_timeout_s} s)"
                await _send_json(send, 408, detail, [(b"connection", b"close")])
                return
            if message["type"] == "http.disconnect":
                return
            chunk = message.get("body", b"")
            total += len(chunk)
            more = message.get("more_body", False)
            if total > self.max_bytes:
                await _send_json(send, 413, too_large, [(b"connection", b"close")] if more else None)
                return
            chunks.append(chunk)
        body = b"".join(chunks)
        del chunks
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)


FIXED_PATHS = {
    "/v1/embed",
    "/v1/reward",
    "/v1/goals",
    "/v1/models",
    "/v1/points",
    "/v1/frames",
    "/healthz",
    "/readyz",
    "/metrics",
    "/docs",
    "/openapi.json",
}


def endpoint_label(path: str) -> str:
    """A route template for a raw path (ids folded in, so label cardinality stays fixed)."""
    if path in FIXED_PATHS:
        return path
    parts = path.strip("/").split("/")
    if len(parts) == 3 and parts[:2] == ["v1", "goals"]:
        return "/v1/goals/{goal_id}"
    if len(parts) == 3 and parts[:2] == ["v1", "models"]:
        return "/v1/models/{name}"
    if len(parts) == 4 and parts[:2] == ["v1", "models"] and parts[3] == "activate":
        return "/v1/models/{name}/activate"
    if len(parts) == 3 and parts[:2] == ["v1", "frames"]:
        return "/v1/frames/{index}"
    if parts[0] == "ui":  # the console's pages and assets: one label, whatever the page
        return "/ui"
    return "unmatched"


class RequestMetrics:
    """Counts and times every HTTP request by route template (not raw path: goal ids would explode it)."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        status = 500
        start = time.perf_counter()

        async def send_and_record(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_and_record)
        finally:
            endpoint = endpoint_label(scope["path"])
            self.metrics.requests.labels("http", endpoint, str(status)).inc()
            self.metrics.latency.labels("http", endpoint).observe(time.perf_counter() - start)
