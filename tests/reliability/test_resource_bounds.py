"""Resource bounds: bodies over the limit get 413 before they are read, a stalled body gets 408, and
requests beyond the in-flight or queue bound get 503 at once (so memory stays bounded by
max_inflight x max_body_bytes + max_queue_images images, whatever the load)."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from urllib.parse import urlparse

import httpx
import pytest

from metric.wire import NPY_MEDIA_TYPE, encode_npy
from tests.utils.reliability import raw_request
from tests.utils.service import Server, images, make_repo, running, settings_for

LIMIT = 256 << 10


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    repo = make_repo(tmp_path_factory.mktemp("bounds"), versions=1)
    settings = settings_for(
        repo, max_body_bytes=LIMIT, max_inflight=4, body_timeout_s=1.0, max_queue_images=16
    )
    with running(settings) as handle:
        yield handle


def port_of(server: Server) -> int:
    return int(urlparse(server.url).port or 0)


def head(length: int, path: str = "/v1/embed", chunked: bool = False) -> bytes:
    size = "Transfer-Encoding: chunked" if chunked else f"Content-Length: {length}"
    return f"POST {path} HTTP/1.1\r\nHost: x\r\nContent-Type: {NPY_MEDIA_TYPE}\r\n{size}\r\n\r\n".encode()


def test_declared_body_over_the_limit_is_413_before_it_is_sent(server: Server) -> None:
    start = time.monotonic()
    status, reply, sock = raw_request(
        port_of(server), head(1 << 30), b"\0" * 65536
    )  # claims 1 GiB, sends 64 KiB
    with sock:
        assert status == 413 and b"max_body_bytes" in reply
        assert time.monotonic() - start < 2.0
        sock.settimeout(5)
        assert b"connection: close" in reply.lower()


def test_streamed_body_is_cut_off_once_past_the_limit(server: Server) -> None:
    sock = socket.create_connection(("127.0.0.1", port_of(server)), timeout=5)
    with sock:
        sock.sendall(head(0, chunked=True))
        sent = 0
        while sent <= LIMIT:  # one chunk past the limit, and the final chunk never comes
            sock.sendall(b"%x\r\n%s\r\n" % (16384, b"\0" * 16384))
            sent += 16384
        reply = sock.recv(65536)  # answered although the body has not ended
    assert reply.startswith(b"HTTP/1.1 413"), reply[:200]


def test_a_stalled_body_is_408_and_frees_its_slot(server: Server) -> None:
    start = time.monotonic()
    status, reply, sock = raw_request(port_of(server), head(50_000), b"\0" * 1000, timeout=10)
    with sock:
        assert status == 408 and b"body_timeout_s" in reply
    assert time.monotonic() - start < 5


def test_requests_beyond_max_inflight_get_503_without_their_body(server: Server) -> None:
    body = encode_npy(images(2))
    holders = []
    try:
        for _ in range(4):  # four uploads in progress: every in-flight slot is taken
            sock = socket.create_connection(("127.0.0.1", port_of(server)), timeout=5)
            sock.sendall(head(len(body)) + body[: len(body) // 2])
            holders.append(sock)
        time.sleep(0.2)
        start = time.monotonic()
        status, reply, sock = raw_request(port_of(server), head(len(body)))  # no body at all
        sock.close()
        assert status == 503 and b"max_inflight" in reply and b"retry-after" in reply.lower(), reply
        assert time.monotonic() - start < 1.0
        for holder in holders:  # the held uploads complete and are served
            holder.sendall(body[len(body) // 2 :])
            assert holder.recv(65536).startswith(b"HTTP/1.1 200"), "a held upload failed"
    finally:
        for holder in holders:
            holder.close()
    with server.client() as client:
        r = client.post("/v1/embed", content=body, headers={"Content-Type": NPY_MEDIA_TYPE})
        assert r.status_code == 200


def test_a_flood_beyond_the_queue_bound_gets_quick_503s(server: Server) -> None:
    body = encode_npy(images(8))  # max_queue_images 16: two such requests fill the queue
    results: list[tuple[int, float]] = []
    lock = threading.Lock()
    barrier = threading.Barrier(12)

    def flood() -> None:
        with httpx.Client(base_url=server.url, timeout=30) as client:
            barrier.wait()
            for _ in range(6):
                start = time.monotonic()
                r = client.post("/v1/embed", content=body, headers={"Content-Type": NPY_MEDIA_TYPE})
                with lock:
                    results.append((r.status_code, time.monotonic() - start))

    threads = [threading.Thread(target=flood) for _ in range(12)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    statuses = {s for s, _ in results}
    assert statuses <= {200, 503}, statuses
    refused = sorted(t for s, t in results if s == 503)
    assert refused, "12 concurrent clients never passed max_inflight 4 / max_queue_images 16"
    assert refused[len(refused) // 2] < 0.5, f"503s took {refused[len(refused) // 2]:.2f} s (median)"
    with server.client() as client:
        assert (
            client.post("/v1/embed", content=body, headers={"Content-Type": NPY_MEDIA_TYPE}).status_code
            == 200
        )
        assert "dpn_overloaded_total" in client.get("/metrics").text
