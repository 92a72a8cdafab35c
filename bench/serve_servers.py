"""The servers `bench/serve.py` measures, each a subprocess on free loopback ports: `dpn serve`
(HTTP and Zenoh) and the same encoder version behind LitServe (`bench/serve_litserve.py`)."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Protocol

import httpx
from serve_load import free_port  # a sibling module: bench/ is on sys.path when run as a script

from metric.checkpoint import version_path

ROOT = Path(__file__).resolve().parent.parent


class ServerSettings(Protocol):
    """What of bench/serve.py's Config the servers are started with."""

    threads: int
    max_delay_ms: float
    inline: bool
    keep_freed_memory: bool


def wait_http(url: str, proc: subprocess.Popen[bytes], timeout: float = 90) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode}")
        try:
            if httpx.get(url, timeout=2).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    raise RuntimeError(f"{url} not ready after {timeout} s")


@contextmanager
def subprocess_server(args: list[str], ready_url: str, env: dict[str, str]) -> Iterator[None]:
    proc = subprocess.Popen(args, env={**os.environ, **env}, cwd=ROOT, start_new_session=True)
    try:
        wait_http(ready_url, proc)
        yield
    finally:
        # The whole session: LitServe's API server and inference workers are its children.
        os.killpg(proc.pid, signal.SIGTERM)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=20)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


@contextmanager
def dpn_serve(repo: Path, cfg: ServerSettings, precision: str, max_batch: int) -> Iterator[tuple[int, Any]]:
    """`dpn serve` with HTTP and Zenoh on free ports; yields (http port, client Zenoh session)."""
    import zenoh

    from metric.zenoh_config import zenoh_config

    port, zport = free_port(), free_port()
    args = [
        sys.executable, "-m", "dpn", "serve", "--repo", str(repo), "--port", str(port),
        "--goals-db", str(repo.parent / "goals.sqlite"), "--zenoh-listen", f"tcp/127.0.0.1:{zport}",
        "--no-zenoh-scouting", "--namespace", "bench", "--log-level", "warning", "--precision", precision,
        "--bf16-tolerance", "1",  # a random-init encoder's flat maps exceed the default (docs/benchmarks.md)
        "--bf16-min-speedup", "0",  # the bf16 rows measure bf16, even on a CPU where it is the slower
        "--max-batch", str(max_batch), "--max-delay-ms", str(cfg.max_delay_ms),
        "--torch-threads", str(cfg.threads), "--poll-interval-s", "0",
        "--inline-forward" if cfg.inline else "--no-inline-forward",
        "--keep-freed-memory" if cfg.keep_freed_memory else "--no-keep-freed-memory",
    ]  # fmt: skip
    with subprocess_server(args, f"http://127.0.0.1:{port}/readyz", {}):
        session = zenoh.open(
            zenoh_config("peer", connect=[f"tcp/127.0.0.1:{zport}"], multicast_scouting=False)
        )
        try:
            deadline = time.monotonic() + 20
            while not list(session.liveliness().get("bench/service/*", timeout=1)):
                if time.monotonic() > deadline:
                    raise RuntimeError("the service's Zenoh token did not appear")
            yield port, session
        finally:
            session.close()


@contextmanager
def litserve(repo: Path, cfg: ServerSettings, precision: str, max_batch: int) -> Iterator[int]:
    port = free_port()
    args = [
        sys.executable, str(ROOT / "bench" / "serve_litserve.py"), str(version_path(repo, "bench", 1)),
        str(port), precision, str(cfg.threads), str(max_batch),
        "keep-freed" if cfg.keep_freed_memory else "glibc-default",
    ]  # fmt: skip
    with subprocess_server(args, f"http://127.0.0.1:{port}/health", {"PYTHONPATH": str(ROOT)}):
        yield port
