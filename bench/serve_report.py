"""What bench/serve.py prints besides its rows: the machine, the tables, and where a call's time goes.

Where the time goes comes from the server's own histograms (`/metrics`), scraped around a row.

The client sees one number per call; the server's histograms split it: arrival to reply, of which
the Zenoh hand-off (callback to worker), the wait in the batcher and the forward pass. What the
client sees beyond arrival-to-reply is the wire, both client and server libraries, and the client
itself. Kept apart from serve.py, which holds the servers and the rows.
"""

from __future__ import annotations

import os
import platform
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import torch
from prometheus_client.parser import text_string_to_metric_families
from serve_load import Row

Sums = dict[tuple[str, tuple[tuple[str, str], ...]], float]


@dataclass
class Split:
    """Mean milliseconds per call of one path, client side and server side."""

    path: str
    precision: str
    batch: int
    client_ms: float  # per call, as the client timed it
    server_ms: float  # arrival to reply, in the server
    queue_ms: float  # Zenoh: callback to worker (0 over HTTP)
    batch_wait_ms: float  # submitted to the batcher until the pass started
    forward_ms: float  # the server's forward pass
    ceiling_ms: float  # the same forward pass in the benchmark process, measured alongside
    runtime: str = "torch"  # torch or onnx, in the server and the ceiling alike

    @property
    def outside_ms(self) -> float:
        """Wire, Zenoh/HTTP libraries on both ends, and the client's own work."""
        return self.client_ms - self.server_ms

    @property
    def server_other_ms(self) -> float:
        """Decoding, checks, encoding the reply, metrics: the server's work around the forward pass."""
        return self.server_ms - self.queue_ms - self.batch_wait_ms - self.forward_ms


def scrape(port: int) -> Sums:
    """Every `_count` and `_sum` sample of the server's histograms, by (name, labels)."""
    text = httpx.get(f"http://127.0.0.1:{port}/metrics", timeout=10).text
    out: Sums = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            if sample.name.endswith(("_count", "_sum")):
                out[(sample.name, tuple(sorted(sample.labels.items())))] = sample.value
    return out


def accumulate(into: Sums, before: Sums, after: Sums) -> None:
    """Add the change between two scrapes to `into`."""
    for key, value in after.items():
        into[key] = into.get(key, 0.0) + value - before.get(key, 0.0)


def _mean_ms(sums: Sums, name: str, **labels: str) -> float:
    key = tuple(sorted(labels.items()))
    count = sums.get((f"{name}_count", key), 0.0)
    return 1e3 * sums.get((f"{name}_sum", key), 0.0) / count if count else 0.0


def _per_call_ms(rows: list[Row]) -> float:
    """Mean time per call over every call of every repeat (images/s = batch x calls / elapsed)."""
    elapsed = sum(r.batch * r.calls / r.images_per_s for r in rows)
    return 1e3 * elapsed / sum(r.calls for r in rows)


def split_of(
    path: str,
    precision: str,
    batch: int,
    server: Sums,
    rows: list[Row],
    ceilings: list[Row],
    model: str,
    runtime: str = "torch",
) -> Split:
    """The split of one row's timed calls: `server` holds the /metrics change over exactly those calls."""
    zenoh = path == "zenoh"
    transport, endpoint = ("zenoh", "embed") if zenoh else ("http", "/v1/embed")
    return Split(
        path, precision, batch, _per_call_ms(rows),
        _mean_ms(server, "dpn_request_latency_seconds", transport=transport, endpoint=endpoint),
        _mean_ms(server, "dpn_zenoh_queue_seconds", endpoint="embed") if zenoh else 0.0,
        _mean_ms(server, "dpn_batch_wait_seconds", model=model),
        _mean_ms(server, "dpn_forward_seconds", model=model),
        _per_call_ms(ceilings), runtime,
    )  # fmt: skip


def print_splits(splits: list[Split]) -> None:
    print(
        "\nwhere a call's time goes (means in ms per call; server figures from its /metrics over the same "
        "repeats)\n"
        f"{'path':<16} {'run':<5} {'prec':<5} {'batch':>5} {'client':>7} {'outside':>8} {'server':>7} {'queue':>6} "
        f"{'wait':>6} {'forward':>8} {'other':>6} {'ceiling fwd':>11}"
    )
    for s in splits:
        print(
            f"{s.path:<16} {s.runtime:<5} {s.precision:<5} {s.batch:>5} {s.client_ms:>7.3f} {s.outside_ms:>8.3f} "
            f"{s.server_ms:>7.3f} {s.queue_ms:>6.3f} {s.batch_wait_ms:>6.3f} {s.forward_ms:>8.3f} "
            f"{s.server_other_ms:>6.3f} {s.ceiling_ms:>11.3f}"
        )


def machine() -> dict[str, Any]:
    cpuinfo = Path("/proc/cpuinfo").read_text().splitlines()
    cpu = next((ln.split(":", 1)[1].strip() for ln in cpuinfo if ln.startswith("model name")), "?")
    flags = next((ln for ln in cpuinfo if ln.startswith("flags")), "")
    return {
        "cpu": cpu, "cores": os.cpu_count(), "amx": "amx_bf16" in flags, "torch": torch.__version__,
        "python": platform.python_version(), "load_avg_at_start": load_avg(),
    }  # fmt: skip


def load_avg() -> tuple[float, float, float]:
    one, five, fifteen = os.getloadavg()
    return round(one, 2), round(five, 2), round(fifteen, 2)


def print_table(title: str, rows: list[Row], ceiling_label: str = "ceil p50") -> None:
    print(
        f"\n{title}\n{'path':<22} {'run':<5} {'prec':<5} {'batch':>5} {'img/s':>9} {'p50 ms':>8} {'p99 ms':>8} "
        f"{'ratio':>6} {'repeats':<17} {ceiling_label:>8}"
    )
    for r in rows:
        ratio = f"{r.ratio:.2f}" if r.ratio is not None else ""
        spread = "/".join(f"{x:.2f}" for x in r.ratios)
        ceil = f"{r.ceiling_p50_ms:.2f}" if r.ceiling_p50_ms is not None else ""
        print(
            f"{r.path:<22} {r.runtime:<5} {r.precision:<5} {r.batch:>5} {r.images_per_s:>9.0f} {r.p50_ms:>8.2f} "
            f"{r.p99_ms:>8.2f} {ratio:>6} {spread:<17} {ceil:>8}"
        )
