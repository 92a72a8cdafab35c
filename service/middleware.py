"""ASGI middleware: the body-size limit (413 before any parsing) and per-route request metrics."""

from __future__ import annotations

import json
import time

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.metrics import Metrics

# A client that sends far past the limit is cut off instead of drained to the end.
DRAIN_LIMIT = 64 << 20


async def _send_json(send: Send, status: int, detail: str) -> None:
    body = json.dumps({"detail": detail}).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


class BodyLimit:
    """Reads the whole body (as FastAPI would), answering 413 once it passes `max_bytes`."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        too_large = f"request body is over max_body_bytes ({self.max_bytes} bytes)"
        for name, value in scope["headers"]:
            if name == b"content-length" and value.isdigit() and int(value) > self.max_bytes:
                await self._drain(receive, int(value))
                await _send_json(send, 413, too_large)
                return
        chunks: list[bytes] = []
        total = 0
        more = True
        while more:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            chunk = message.get("body", b"")
            total += len(chunk)
            more = message.get("more_body", False)
            if total > self.max_bytes:
                if more:
                    await self._drain(receive, DRAIN_LIMIT)
                await _send_json(send, 413, too_large)
                return
            chunks.append(chunk)
        body = b"".join(chunks)
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    @staticmethod
    async def _drain(receive: Receive, limit: int) -> None:
        # Reading the rest lets the client finish sending and read the 413 instead of a reset.
        seen = 0
        while seen <= min(limit, DRAIN_LIMIT):
            message = await receive()
            if message["type"] != "http.request":
                return
            seen += len(message.get("body", b""))
            if not message.get("more_body", False):
                return


FIXED_PATHS = {
    "/v1/embed",
    "/v1/reward",
    "/v1/goals",
    "/v1/models",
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
