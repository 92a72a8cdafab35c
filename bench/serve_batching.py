"""bench/serve.py's batching sweep: the same model served with batching off and on, side by side.

`batching_rows` runs, per (runtime, precision), a server that batches at most 1 request ("off") beside
one that coalesces up to 64 ("on"), loads both with `clients` concurrent single-image callers, and
reports each "on" repeat over the "off" repeat just before it (docs/benchmarks.md).
"""

from __future__ import annotations

from contextlib import ExitStack
from pathlib import Path
from typing import Protocol

from serve_ceiling import Ceiling
from serve_load import Row, concurrent_http, concurrent_zenoh, images_of, median_row, summarize
from serve_servers import ServerSettings, dpn_serve, litserve


class BatchingSettings(ServerSettings, Protocol):
    """What of bench/serve.py's Config the batching sweep reads besides the servers' settings."""

    clients: int
    litserve: bool


def batching_rows(
    repo: Path, cfg: BatchingSettings, ceiling: Ceiling, combinations: list[tuple[str, str]]
) -> list[Row]:
    """Per precision, the "off" and "on" servers run side by side; repeats alternate off, on.

    The "forward" rows are the in-process forward pass at batch 1 ("off") and at batch `clients`
    ("on"): what batching could give if a request cost nothing but its share of the pass.
    """
    image = images_of(1, cfg.image_size)[0]
    rows: list[Row] = []
    for runtime, precision in combinations:
        with ExitStack() as stack:
            dpn = {
                label: stack.enter_context(dpn_serve(repo, cfg, precision, max_batch, None, runtime))
                for label, max_batch in (("off", 1), ("on", 64))
            }
            lit = {}
            if cfg.litserve and runtime == "torch":
                lit = {
                    label: stack.enter_context(litserve(repo, cfg, precision, max_batch))
                    for label, max_batch in (("off", 1), ("on", 16))
                }
            runs: dict[str, list[Row]] = {}
            for _ in range(cfg.repeats):
                for label, batch in (("off", 1), ("on", cfg.clients)):
                    forward = ceiling.measure(precision, batch, runtime)
                    name = f"forward {label}"
                    runs.setdefault(name, []).append(
                        Row(
                            name,
                            precision,
                            batch,
                            forward.images_per_s,
                            forward.p50_ms,
                            forward.p99_ms,
                            forward.calls,
                        )
                    )
                for label, (port, session) in dpn.items():
                    for path in ("http-npy", "zenoh"):
                        if path == "zenoh":
                            lat, elapsed = concurrent_zenoh(session, image[None], cfg.clients, cfg.seconds)
                        else:
                            lat, elapsed = concurrent_http(port, path, image[None], cfg.clients, cfg.seconds)
                        name = f"{path} {label}"
                        runs.setdefault(name, []).append(summarize(name, precision, 1, lat, elapsed))
                for label, port in lit.items():
                    lat, elapsed = concurrent_http(
                        port, "litserve-npy", image[None], cfg.clients, cfg.seconds
                    )
                    name = f"litserve {label}"
                    runs.setdefault(name, []).append(summarize(name, precision, 1, lat, elapsed))
            for name, reps in runs.items():
                # Each "on" repeat over the "off" repeat run just before it.
                off = runs[name.replace(" on", " off")]
                for on_rep, off_rep in zip(reps, off, strict=True):
                    on_rep.ratio = on_rep.images_per_s / off_rep.images_per_s
                for rep in reps:
                    rep.runtime = runtime
                rows.append(median_row(reps))
    return rows
