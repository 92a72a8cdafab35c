"""`dpn serve` as a subprocess (what crash tests kill), and a few raw-socket and load helpers."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import NamedTuple

import httpx

from tests.utils.service import TOKEN, free_port, wait_until


class Proc(NamedTuple):
    proc: subprocess.Popen[str]
    url: str
    zenoh: str


def serve_args(repo: Path, port: int, zport: int, *extra: str) -> list[str]:
    return [
        sys.executable, "-m", "dpn", "serve", "--repo", str(repo), "--port", str(port),
        "--goals-db", str(repo.parent / "goals.sqlite"), "--zenoh-listen", f"tcp/127.0.0.1:{zport}",
        "--no-zenoh-scouting", "--log-level", "warning", "--torch-threads", "1", "--poll-interval-s", "0.2",
        *extra,
    ]  # fmt: skip


def start_serve(repo: Path, *extra: str, port: int | None = None, zport: int | None = None) -> Proc:
    port, zport = port or free_port(), zport or free_port()
    env = {**os.environ, "DPN_ADMIN_TOKEN": TOKEN}
    proc = subprocess.Popen(
        serve_args(repo, port, zport, *extra),
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    url = f"http://127.0.0.1:{port}"

    def ready() -> bool:
        assert proc.poll() is None, proc.stdout.read() if proc.stdout else ""
        try:
            return httpx.get(f"{url}/readyz", timeout=2).status_code == 200
        except httpx.TransportError:
            return False

    wait_until(ready, "dpn serve to be ready", timeout=60)
    return Proc(proc, url, f"tcp/127.0.0.1:{zport}")


def stop(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@contextmanager
def serving(repo: Path, *extra: str) -> Iterator[Proc]:
    handle = start_serve(repo, *extra)
    try:
        yield handle
    finally:
        stop(handle.proc)


def raw_request(
    port: int, head: bytes, body: bytes = b"", timeout: float = 5.0
) -> tuple[int, bytes, socket.socket]:
    """Send a request head (and part of a body) on a raw socket; (status, reply bytes, socket)."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=timeout)
    sock.sendall(head + body)
    reply = b""
    while b"\r\n\r\n" not in reply:
        chunk = sock.recv(65536)
        if not chunk:
            break
        reply += chunk
    # The head and the body may arrive in separate segments: read the body to its stated length.
    head_end = reply.find(b"\r\n\r\n")
    match = re.search(rb"(?im)^content-length:\s*(\d+)", reply[:head_end]) if head_end >= 0 else None
    if match:
        while len(reply) - (head_end + 4) < int(match.group(1)):
            chunk = sock.recv(65536)
            if not chunk:
                break
            reply += chunk
    status = int(reply.split(b" ", 2)[1]) if reply else 0
    return status, reply, sock
