"""Serving benchmark: one encoder, from the in-process forward pass (the ceiling) to every wire path.

    .venv/bin/python bench/serve.py [--seconds 2] [--repeats 3] [--no-inline] [--runtimes torch onnx]
        [--malloc-arenas 0 1] [--out bench/results/serve.json]

Rows, all with the same encoder version (the `cpu` preset architecture, random init) and the same
torch thread count, in one process tree (this process is the client; servers are subprocesses):
- ceiling: `encoder(images)` in this process, as the service calls it (uint8 in, float32 out), per
  runtime: torch, and the same version exported to ONNX and run by ONNX Runtime (`onnx`, fp32 only),
  with the service's session options (metric/onnx_export.py, service/runtime.py);
- http-json (base64 PNG), http-npy (binary body and reply), zenoh (DPN tensor frames): `dpn serve`
  with `--runtime torch` or `--runtime onnx`, each row against the ceiling of its own runtime;
- litserve-png / litserve-npy: the same version behind LitServe (JSON bodies: PNGs, or base64 npy);
- per precision (fp32, bf16 autocast) and batch size (1, 8, 64): images/s, p50 and p99 latency,
  and the ratio of throughput to the ceiling's at the same batch size and precision;
- pipelined (`<path> x2`, largest batch): the same requests with two in flight, so that one
  request's transfer overlaps the other's forward pass (`--inflight`);
- where the time goes (http-npy, zenoh): per call, the client's time against the server's own
  histograms over the same calls (arrival to reply, Zenoh hand-off, batcher wait, forward pass);
- batching: 16 concurrent single-image clients with dynamic batching on (max_batch 64) and off (1),
  next to the in-process forward pass at batch 1 and at batch 16 (what batching could give at most
  if a request cost nothing but its share of the pass).
- zenoh tcp / zenoh tls: the secured path against the plain one, two `dpn serve` side by side
  (fp32), Zenoh over plain tcp/ and over mutual TLS (tls/, certificates made with openssl): latency
  and images/s per batch size, and throughput with `--inflight` calls in flight (`--tls-only`: just
  these rows, a quick check).
The machine is shared, so its load drifts: every server row is measured --repeats times, each time
right after the ceiling at the same batch and precision, and reports the median of those repeats
(its ratio: the median of the repeats' ratios). The batching rows alternate "off" and "on" servers
that run side by side. The load average is printed at the start and at the end.
HTTP rows use a minimal asyncio HTTP/1.1 keep-alive client so that the client's own cost stays small.
Prints tables and writes JSON (rows + machine) to --out.
"""

from __future__ import annotations

import json
import sys
import tempfile
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch
import tyro
from serve_batching import batching_rows
from serve_ceiling import Ceiling
from serve_load import (  # a sibling module: bench/ is on sys.path when run as a script
    Row,
    concurrent_http,
    concurrent_zenoh,
    http_calls,
    images_of,
    measure,
    median_row,
    summarize,
    zenoh_calls,
)
from serve_report import (
    Split,
    Sums,
    accumulate,
    load_avg,
    machine,
    print_splits,
    print_table,
    scrape,
    split_of,
)
from serve_servers import dpn_serve, litserve, tls_pair_rows

from metric.checkpoint import load_version, save_version, version_path
from metric.encoder import EncoderConfig, build_encoder
from metric.malloc import keep_freed_memory


@dataclass
class Config:
    """Benchmark the serving paths against the in-process forward pass and against LitServe."""

    image_size: int = 64
    """Side of the square input images (the `cpu` preset architecture otherwise)."""
    batch_sizes: tuple[int, ...] = (1, 8, 64)
    """Images per request."""
    precisions: tuple[str, ...] = ("fp32", "bf16")
    """Forward precisions to run every row in."""
    seconds: float = 2.0
    """Measuring time per repeat of a row (after warm-up)."""
    repeats: int = 3
    """Repeats of every row (each right after its own ceiling); the median is reported."""
    inline: bool = True
    """Let the server's Zenoh workers run idle-batcher passes themselves (`--no-inline`: the old path)."""
    threads: int = 1
    """torch intra-op threads, the same for the ceiling and every server."""
    keep_freed_memory: bool = True
    """glibc malloc reuse (metric/malloc.py) in this process, the servers and the peer alike."""
    clients: int = 16
    """Concurrent single-image clients in the batching rows."""
    inflight: int = 2
    """Requests in flight in the pipelined rows (`<path> x2`; largest batch only, 1: none).

    Below the servers' max_batch (64) two requests may share one pass; at 64 each is its own."""
    max_delay_ms: float = 2.0
    """The service's batching delay."""
    litserve: bool = True
    """Also run the LitServe peer (needs `pip install litserve`)."""
    tls: bool = True
    """Also run the plain-vs-mutual-TLS Zenoh row pair."""
    tls_only: bool = False
    """Run only that pair (no ceiling, HTTP, LitServe or batching rows)."""
    runtimes: tuple[str, ...] = ("torch", "onnx")
    """Runtimes of the ceiling and the servers (onnx runs fp32 only: bf16 autocast is torch's)."""
    malloc_arenas: tuple[int, ...] = (1,)
    """The servers' --malloc-arenas; several values (e.g. 0 1) run every path once per value, side by
    side, the path named "<path> arenas=<n>" (0: glibc's default, the service before that setting)."""
    out: Path = Path("bench/results/serve.json")
    """Where the JSON results go."""


# ---------------------------------------------------------------- the benchmark


def interleaved(
    ceiling: Ceiling,
    precision: str,
    batch: int,
    repeat: Callable[[], Row],
    cfg: Config,
    runtime: str = "torch",
) -> tuple[list[Row], list[Row]]:
    """`repeats` x (the ceiling, then one `repeat` of the row): (the row's repeats, the ceilings).

    Each repeat's ratio is over the ceiling measured just before it, at the same batch, precision
    and runtime.
    """
    rows, ceilings = [], []
    for _ in range(cfg.repeats):
        ceilings.append(ceiling.measure(precision, batch, runtime))
        row = repeat()
        row.runtime = runtime
        row.ratio = row.images_per_s / ceilings[-1].images_per_s
        rows.append(row)
    return rows, ceilings


def scraped(
    path: str, precision: str, batch: int, call: Callable[[], Any], cfg: Config, port: int, server: Sums
) -> Callable[[], Row]:
    """One repeat of sequential calls with the server's /metrics scraped around the timed ones
    (after their warm-up); the change is added to `server`, for the split of where the time goes."""

    def repeat() -> Row:
        for _ in range(3):
            call()
        before = scrape(port)
        row = measure(path, precision, batch, call, cfg.seconds, warmup=0)
        accumulate(server, before, scrape(port))
        return row

    return repeat


def bf16_error(repo: Path, cfg: Config) -> dict[str, float]:
    """|bf16 - fp32| of embeddings (feature points in [-1, 1]) on random and structured images."""
    from service.registry import bf16_probe_images  # the probe set the service checks at load

    encoder = load_version(version_path(repo, "bench", 1)).encoder
    images = np.concatenate([images_of(64, cfg.image_size, seed=1), bf16_probe_images(cfg.image_size, 64, 1)])
    with torch.inference_mode():
        fp32 = encoder(torch.from_numpy(images)).numpy()
        with torch.autocast("cpu", dtype=torch.bfloat16):
            bf16 = encoder(torch.from_numpy(images)).float().numpy()
    err = np.abs(bf16 - fp32)
    return {
        "max_abs": float(err.max()),
        "mean_abs": float(err.mean()),
        "p99_abs": float(np.percentile(err, 99)),
    }


def path_rows(
    ceiling: Ceiling,
    port: int,
    session: Any,
    cfg: Config,
    precision: str,
    paths: list[str],
    splits: list[Split] | None = None,
    runtime: str = "torch",
    suffix: str = "",
) -> list[Row]:
    """Rows of `paths` at every batch size; with `splits`, also where the time of ours goes.
    `suffix` is added to each path's name (a server variant, e.g. " arenas=0")."""
    rows = []
    for batch in cfg.batch_sizes:
        images = images_of(batch, cfg.image_size)
        for path in paths:
            call, close = zenoh_calls(session, images) if path == "zenoh" else http_calls(port, path, images)
            try:
                server: Sums = {}
                split = splits is not None and path in ("zenoh", "http-npy")
                name = path + suffix
                repeat = (
                    scraped(name, precision, batch, call, cfg, port, server)
                    if split
                    else partial(measure, name, precision, batch, call, cfg.seconds)
                )
                reps, ceilings = interleaved(ceiling, precision, batch, repeat, cfg, runtime)
                if splits is not None and split:
                    splits.append(split_of(path, precision, batch, server, reps, ceilings, "bench", runtime))
                    splits[-1].path = name
                rows.append(median_row(reps, ceilings))
            finally:
                close()
            # Binary bodies only: the concurrent load generators send npy (LitServe's wrapped in JSON).
            if batch == max(cfg.batch_sizes) and cfg.inflight > 1 and path in PIPELINED:
                rows.append(pipelined(ceiling, port, session, cfg, precision, path, images, runtime, suffix))
    return rows


PIPELINED = ("http-npy", "zenoh", "litserve-npy")


def pipelined(
    ceiling: Ceiling,
    port: int,
    session: Any,
    cfg: Config,
    precision: str,
    path: str,
    images: np.ndarray,
    runtime: str = "torch",
    suffix: str = "",
) -> Row:
    """`path` with `cfg.inflight` requests in flight (one connection or thread each), so that one
    request's transfer overlaps another's forward pass, as a client feeding batches would."""
    name, batch = f"{path}{suffix} x{cfg.inflight}", len(images)

    def repeat() -> Row:
        if path == "zenoh":
            lat, elapsed = concurrent_zenoh(session, images, cfg.inflight, cfg.seconds)
        else:
            lat, elapsed = concurrent_http(port, path, images, cfg.inflight, cfg.seconds)
        return summarize(name, precision, batch, lat, elapsed)

    return median_row(*interleaved(ceiling, precision, batch, repeat, cfg, runtime))


def combinations(cfg: Config) -> list[tuple[str, str]]:
    """(runtime, precision) pairs to run: every precision on torch, fp32 on ONNX Runtime."""
    return [(r, p) for r in cfg.runtimes for p in cfg.precisions if r == "torch" or p == "fp32"]


def run(cfg: Config) -> dict[str, Any]:
    torch.set_num_threads(cfg.threads)
    if cfg.keep_freed_memory:
        keep_freed_memory()
    info = machine()
    print(f"load average at start: {info['load_avg_at_start']}", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        repo = Path(tmp) / "models"
        config = EncoderConfig(image_size=cfg.image_size, channels=(32, 32, 32, 32), strides=(2, 2, 1, 1))
        torch.manual_seed(0)
        save_version(repo, "bench", build_encoder(config), config, method="dpn")
        secured = tls_pair_rows(repo, cfg, Path(tmp) / "tls") if cfg.tls or cfg.tls_only else []
        if cfg.tls_only:
            print_tls(secured, cfg)
            return {"config": _jsonable(cfg), "machine": info, "tls": [asdict(r) for r in secured]}
        ceiling = Ceiling(repo, cfg)
        served: list[Row] = []
        splits: list[Split] = []
        max_batch = max(64, max(cfg.batch_sizes))
        for runtime, precision in combinations(cfg):
            with ExitStack() as stack:
                servers = [
                    (
                        arenas,
                        stack.enter_context(
                            dpn_serve(repo, cfg, precision, max_batch, None, runtime, arenas)
                        ),
                    )
                    for arenas in cfg.malloc_arenas
                ]
                for arenas, (port, session) in servers:
                    suffix = f" arenas={arenas}" if len(cfg.malloc_arenas) > 1 else ""
                    served += path_rows(
                        ceiling, port, session, cfg, precision, ["http-json", "http-npy", "zenoh"],
                        splits, runtime, suffix,
                    )  # fmt: skip
            if cfg.litserve and runtime == "torch":
                with litserve(repo, cfg, precision, 1) as port:
                    served += path_rows(ceiling, port, None, cfg, precision, ["litserve-png", "litserve-npy"])
        combos = combinations(cfg)
        order = {
            (r, p, b): i for i, (r, p, b) in enumerate((r, p, b) for r, p in combos for b in cfg.batch_sizes)
        }
        rows = sorted(ceiling.rows() + served, key=lambda r: order[(r.runtime, r.precision, r.batch)])
        batching = batching_rows(repo, cfg, ceiling, combinations(cfg))
        error = bf16_error(repo, cfg)
    info["load_avg_at_end"] = load_avg()
    print(f"machine: {info}")
    print_table(
        f"paths (ratio = images/s over the in-process ceiling measured just before, at the same batch "
        f"and precision; median of {cfg.repeats} repeats, each repeat's ratio listed)",
        rows,
    )
    print_splits(splits)
    print_table(
        f"dynamic batching, {cfg.clients} concurrent single-image clients (ratio = over 'off', "
        f"median of {cfg.repeats} alternating repeats)",
        batching,
    )
    print_tls(secured, cfg)
    print(f"\nbf16 autocast vs fp32 embeddings: {error}")
    print(f"load average: {info['load_avg_at_start']} at start, {info['load_avg_at_end']} at end")
    return {
        "config": _jsonable(cfg), "tls": [asdict(r) for r in secured],
        "machine": info, "rows": [asdict(r) for r in rows], "batching": [asdict(r) for r in batching],
        "splits": [{**asdict(s), "outside_ms": s.outside_ms, "server_other_ms": s.server_other_ms} for s in splits],
        "bf16_error": error,
    }  # fmt: skip


def _jsonable(cfg: Config) -> dict[str, Any]:
    return {k: str(v) if isinstance(v, Path) else v for k, v in asdict(cfg).items()}


def print_tls(rows: list[Row], cfg: Config) -> None:
    if rows:
        print_table(
            f"zenoh over mutual TLS against plain tcp (ratio = tls images/s over the tcp repeat just "
            f"before; median of {cfg.repeats} alternating repeats)",
            rows,
        )


def main(argv: list[str] | None = None) -> int:
    cfg = tyro.cli(Config, args=argv, prog="bench/serve.py")
    results = run(cfg)
    cfg.out.parent.mkdir(parents=True, exist_ok=True)
    cfg.out.write_text(json.dumps(results, indent=2))
    print(f"\nwrote {cfg.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
