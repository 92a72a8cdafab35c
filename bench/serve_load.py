"""Load generators of bench/serve.py: timed calls, a minimal keep-alive HTTP client, concurrent
HTTP and Zenoh clients. Kept apart so serve.py holds only the servers, the rows and the tables."""

from __future__ import annotations

import asyncio
import base64
import json
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from metric.wire import NPY_MEDIA_TYPE, decode_frames, decode_npy, encode_frames, encode_npy, encode_png


@dataclass
class Row:
    path: str
    precision: str
    batch: int
    images_per_s: float
    p50_ms: float
    p99_ms: float
    calls: int
    ratio: float | None = None
    # Interleaved rows: the ceiling measured right before each repeat, and each repeat's ratio.
    ceiling_images_per_s: float | None = None
    ceiling_p50_ms: float | None = None
    ratios: list[float] = field(default_factory=list)
    runtime: str = "torch"  # what ran the forward pass: torch or onnx (ONNX Runtime)


def median_row(rows: list[Row], ceilings: list[Row] | None = None) -> Row:
    """The median over repeats of one row; `ratios` (and the ceiling's figures, if any) kept."""
    first = rows[0]
    med = Row(
        first.path, first.precision, first.batch,
        float(np.median([r.images_per_s for r in rows])), float(np.median([r.p50_ms for r in rows])),
        float(np.median([r.p99_ms for r in rows])), sum(r.calls for r in rows),
    )  # fmt: skip
    med.runtime = first.runtime
    med.ratios = [r.ratio for r in rows if r.ratio is not None]
    if med.ratios:
        med.ratio = float(np.median(med.ratios))
    if ceilings:
        med.ceiling_images_per_s = float(np.median([c.images_per_s for c in ceilings]))
        med.ceiling_p50_ms = float(np.median([c.p50_ms for c in ceilings]))
    return med


def images_of(n: int, size: int, seed: int = 0) -> np.ndarray:
    """`n` random uint8 RGB images of `size` x `size`: the request payloads."""
    return np.random.default_rng(seed).integers(0, 256, (n, size, size, 3), dtype=np.uint8)


def summarize(path: str, precision: str, batch: int, latencies: list[float], elapsed: float) -> Row:
    ms = np.array(latencies) * 1e3
    return Row(
        path, precision, batch, batch * len(ms) / elapsed, float(np.percentile(ms, 50)),
        float(np.percentile(ms, 99)), len(ms),
    )  # fmt: skip


def measure(
    path: str, precision: str, batch: int, call: Callable[[], Any], seconds: float, warmup: int = 3
) -> Row:
    for _ in range(warmup):
        call()
    latencies: list[float] = []
    start = time.perf_counter()
    while (now := time.perf_counter()) - start < seconds or len(latencies) < 5:
        call()
        latencies.append(time.perf_counter() - now)
    return summarize(path, precision, batch, latencies, time.perf_counter() - start)


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


# ---------------------------------------------------------------- a small HTTP/1.1 client


class RawHTTP:
    """One keep-alive HTTP/1.1 connection over asyncio streams: a few tens of µs per request."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None

    async def post(self, path: str, body: bytes, content_type: str, accept: str) -> bytes:
        if self.writer is None:
            self.reader, self.writer = await asyncio.open_connection("127.0.0.1", self.port)
        assert self.reader is not None
        head = (
            f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: {content_type}\r\n"
            f"Accept: {accept}\r\nContent-Length: {len(body)}\r\n\r\n"
        )
        self.writer.writelines([head.encode(), body])
        await self.writer.drain()
        lines = (await self.reader.readuntil(b"\r\n\r\n")).decode("latin1").split("\r\n")
        status = int(lines[0].split()[1])
        length = next(
            int(v) for k, _, v in (h.partition(":") for h in lines[1:]) if k.lower() == "content-length"
        )
        data = await self.reader.readexactly(length)
        if status != 200:
            raise RuntimeError(f"{path}: HTTP {status}: {data[:300]!r}")
        return data


def http_calls(port: int, kind: str, images: np.ndarray) -> tuple[Callable[[], Any], Callable[[], None]]:
    """A blocking call (run on a private event loop) of one embed request of `kind` with `images`."""
    loop = asyncio.new_event_loop()
    conn = RawHTTP(port)
    if kind == "http-npy":
        body, ctype, accept, path = encode_npy(images), NPY_MEDIA_TYPE, NPY_MEDIA_TYPE, "/v1/embed"
        decode: Callable[[bytes], Any] = decode_npy
    elif kind == "http-json":
        body = json.dumps({"images": [encode_png(i) for i in images]}).encode()
        ctype, accept, path = "application/json", "application/json", "/v1/embed"
        decode = json.loads
    else:  # litserve-npy / litserve-png
        field = {"npy": base64.b64encode(encode_npy(images)).decode()}
        if kind == "litserve-png":
            field = {"images": [encode_png(i) for i in images]}  # type: ignore[dict-item]
        body, ctype, accept, path = (
            json.dumps(field).encode(),
            "application/json",
            "application/json",
            "/predict",
        )
        decode = json.loads

    def call() -> Any:
        return decode(loop.run_until_complete(conn.post(path, body, ctype, accept)))

    def close() -> None:
        if conn.writer is not None:
            conn.writer.close()
        loop.close()

    return call, close


def concurrent_http(
    port: int, kind: str, images: np.ndarray, clients: int, seconds: float
) -> tuple[list[float], float]:
    """`clients` connections each sending requests of `images` back to back; their latencies."""
    body = encode_npy(images)
    path, ctype = "/v1/embed", NPY_MEDIA_TYPE
    if kind.startswith("litserve"):
        body = json.dumps({"npy": base64.b64encode(body).decode()}).encode()
        path, ctype = "/predict", "application/json"
    latencies: list[float] = []

    async def one(conn: RawHTTP, until: float) -> None:
        while time.perf_counter() < until:
            start = time.perf_counter()
            await conn.post(path, body, ctype, NPY_MEDIA_TYPE)
            latencies.append(time.perf_counter() - start)

    async def run() -> None:
        conns = [RawHTTP(port) for _ in range(clients)]
        await asyncio.gather(*(one(c, time.perf_counter() + 0.5) for c in conns))  # warm-up
        latencies.clear()
        start = time.perf_counter()
        await asyncio.gather(*(one(c, start + seconds) for c in conns))
        elapsed.append(time.perf_counter() - start)
        for c in conns:
            if c.writer is not None:
                c.writer.close()

    elapsed: list[float] = []
    asyncio.run(run())
    return latencies, elapsed[0]


def concurrent_zenoh(
    session: Any, images: np.ndarray, clients: int, seconds: float
) -> tuple[list[float], float]:
    """`clients` threads on one session each sending queries of `images` back to back."""
    payload = encode_frames(images)
    latencies: list[float] = []
    lock = threading.Lock()

    def one(until: float) -> None:
        mine = []
        while time.perf_counter() < until:
            start = time.perf_counter()
            zenoh_embed(session, payload)
            mine.append(time.perf_counter() - start)
        with lock:
            latencies.extend(mine)

    for span in (0.5, seconds):
        latencies.clear()
        start = time.perf_counter()
        threads = [threading.Thread(target=one, args=(start + span,)) for _ in range(clients)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        elapsed = time.perf_counter() - start
    return latencies, elapsed


def zenoh_calls(session: Any, images: np.ndarray) -> tuple[Callable[[], Any], Callable[[], None]]:
    """(call, close) for sequential Zenoh embed queries of `images`, like `http_calls`."""
    payload = encode_frames(images)
    return (lambda: zenoh_embed(session, payload)), (lambda: None)


def zenoh_embed(session: Any, payload: bytes) -> np.ndarray:
    # The first reply, as clients/zenoh_client.py takes it (not waiting for the end-of-query message).
    reply = session.get("bench/embed", payload=payload, timeout=30).recv()
    if reply.ok is None:
        raise RuntimeError(reply.err.payload.to_bytes().decode())
    return decode_frames(reply.ok.payload.to_bytes())[0]


# ---------------------------------------------------------------- servers
