"""The servers `bench/serve.py` measures, each a subprocess on free loopback ports: `dpn serve`
(HTTP and Zenoh, plain or over mutual TLS) and the same encoder version behind LitServe
(`bench/serve_litserve.py`); and the plain-vs-TLS row pair, two `dpn serve` side by side."""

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
from serve_load import (  # a sibling module: bench/ is on sys.path when run as a script
    Row,
    concurrent_zenoh,
    free_port,
    images_of,
    measure,
    median_row,
    summarize,
    zenoh_calls,
)

from metric.checkpoint import version_path
from metric.zenoh_config import ZenohTLS

ROOT = Path(__file__).resolve().parent.parent


class ServerSettings(Protocol):
    """What of bench/serve.py's Config the servers are started with."""

    threads: int
    max_delay_ms: float
    inline: bool
    keep_freed_memory: bool
    image_size: int
    batch_sizes: tuple[int, ...]
    seconds: float
    repeats: int
    inflight: int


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


TLSPair = tuple[ZenohTLS, ZenohTLS]  # (the service's files, the client's)


def certificates(folder: Path) -> TLSPair:
    """A CA and two certificates signed by it (the service's, naming 127.0.0.1, and a client's),
    made with the openssl command: EC P-256, valid for a day."""
    folder.mkdir(parents=True, exist_ok=True)

    def openssl(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=folder, check=True, capture_output=True)

    openssl("ecparam", "-name", "prime256v1", "-genkey", "-noout", "-out", "ca.key")
    openssl("req", "-x509", "-new", "-key", "ca.key", "-subj", "/CN=bench CA", "-days", "1", "-out", "ca.pem")
    pair = []
    for name in ("dpn-service", "dpn-learner"):
        openssl("ecparam", "-name", "prime256v1", "-genkey", "-noout", "-out", f"{name}.ec.key")
        openssl("pkcs8", "-topk8", "-nocrypt", "-in", f"{name}.ec.key", "-out", f"{name}.key")
        openssl("req", "-new", "-key", f"{name}.key", "-subj", f"/CN={name}", "-out", f"{name}.csr")
        (folder / f"{name}.ext").write_text(
            "subjectAltName=IP:127.0.0.1,DNS:localhost\nextendedKeyUsage=serverAuth,clientAuth\n"
        )
        openssl(
            "x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
            "-days", "1", "-extfile", f"{name}.ext", "-out", f"{name}.pem",
        )  # fmt: skip
        pair.append(ZenohTLS(folder / "ca.pem", folder / f"{name}.pem", folder / f"{name}.key"))
    return pair[0], pair[1]


@contextmanager
def dpn_serve(
    repo: Path,
    cfg: ServerSettings,
    precision: str,
    max_batch: int,
    tls: TLSPair | None = None,
    runtime: str = "torch",
    arenas: int = 1,
) -> Iterator[tuple[int, Any]]:
    """`dpn serve` with HTTP and Zenoh on free ports (Zenoh over mutual TLS with `tls`), its pass run
    by `runtime` (checked in /v1/models: a row must not be labelled with a runtime it did not use),
    at most `arenas` malloc arenas (0: glibc's default); yields (http port, client Zenoh session)."""
    import zenoh

    from metric.zenoh_config import zenoh_config

    port, zport = free_port(), free_port()
    scheme = "tls" if tls else "tcp"
    secure = [] if tls is None else [
        "--zenoh-tls-ca", str(tls[0].ca), "--zenoh-tls-cert", str(tls[0].cert), "--zenoh-tls-key", str(tls[0].key),
    ]  # fmt: skip
    args = [
        sys.executable, "-m", "dpn", "serve", "--repo", str(repo), "--port", str(port), *secure,
        "--goals-db", str(repo.parent / "goals.sqlite"), "--zenoh-listen", f"{scheme}/127.0.0.1:{zport}",
        "--no-zenoh-scouting", "--namespace", "bench", "--log-level", "warning", "--precision", precision,
        "--bf16-tolerance", "1",  # a random-init encoder's flat maps exceed the default (docs/benchmarks.md)
        "--bf16-min-speedup", "0",  # the bf16 rows measure bf16, even on a CPU where it is the slower
        "--max-batch", str(max_batch), "--max-delay-ms", str(cfg.max_delay_ms),
        "--torch-threads", str(cfg.threads), "--poll-interval-s", "0",
        "--inline-forward" if cfg.inline else "--no-inline-forward",
        "--keep-freed-memory" if cfg.keep_freed_memory else "--no-keep-freed-memory",
        "--runtime", runtime, "--onnx-cache", str(repo.parent / "onnx"), "--malloc-arenas", str(arenas),
    ]  # fmt: skip
    with subprocess_server(args, f"http://127.0.0.1:{port}/readyz", {}):
        (served,) = httpx.get(f"http://127.0.0.1:{port}/v1/models/bench", timeout=10).json()["versions"]
        if served["runtime"] != runtime:
            raise RuntimeError(
                f"asked for runtime {runtime}, served by {served['runtime']}: {served['runtime_reason']}"
            )
        connect = [f"{scheme}/127.0.0.1:{zport}"]
        session = zenoh.open(zenoh_config("peer", connect=connect, tls=None if tls is None else tls[1]))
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


def tls_pair_rows(repo: Path, cfg: ServerSettings, folder: Path) -> list[Row]:
    """Zenoh embed over plain tcp/ against mutual-TLS tls/, fp32: two servers side by side, repeats
    alternating tcp then tls, per batch size sequential calls (latency) and, at the largest batch,
    `inflight` calls in flight (throughput). A "tls" row's ratio is over the "tcp" repeat just before it."""
    tls = certificates(folder)
    runs: dict[str, list[Row]] = {}
    with (
        dpn_serve(repo, cfg, "fp32", 64) as (_, plain),
        dpn_serve(repo, cfg, "fp32", 64, tls) as (_, secured),
    ):
        for _ in range(cfg.repeats):
            for batch in cfg.batch_sizes:
                images = images_of(batch, cfg.image_size)
                for label, session in (("tcp", plain), ("tls", secured)):
                    call, _close = zenoh_calls(session, images)
                    name = f"zenoh {label}"
                    runs.setdefault(f"{name}/{batch}", []).append(
                        measure(name, "fp32", batch, call, cfg.seconds)
                    )
                    if batch == max(cfg.batch_sizes) and cfg.inflight > 1:
                        name = f"zenoh {label} x{cfg.inflight}"
                        lat, elapsed = concurrent_zenoh(session, images, cfg.inflight, cfg.seconds)
                        runs.setdefault(f"{name}/{batch}", []).append(
                            summarize(name, "fp32", batch, lat, elapsed)
                        )
    rows = []
    for key, reps in runs.items():
        if " tls" in key:
            for rep, plain_rep in zip(reps, runs[key.replace(" tls", " tcp")], strict=True):
                rep.ratio = rep.images_per_s / plain_rep.images_per_s
        rows.append(median_row(reps))
    return sorted(rows, key=lambda r: (r.batch, "x" in r.path, r.path))
