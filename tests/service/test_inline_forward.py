"""Inline forward: an idle batcher lets a Zenoh worker run the pass itself, with the same results,
correct metrics, batching under concurrency, and hot-swaps that never relabel a request."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from metric.checkpoint import load_version, version_path
from metric.wire import FRAME_MEDIA_TYPE, decode_attachment, decode_frames, encode_frames
from service.batcher import Batcher
from service.registry import ServedVersion
from service.telemetry import Metrics
from tests.utils.service import (
    MODEL,
    Server,
    cycle_versions,
    direct_embeddings,
    images,
    make_repo,
    possible_versions,
    zenoh_peer,
    zenoh_service,
)

NS = "test/inline"


def served(repo: Path, version: int) -> ServedVersion:
    loaded = load_version(version_path(repo, MODEL, version))
    return ServedVersion(MODEL, version, loaded.encoder, loaded.manifest, torch.device("cpu"))


def histogram(metrics: Metrics, name: str) -> tuple[float, float]:
    """(count, sum) of a per-model histogram."""
    count = metrics.registry.get_sample_value(f"{name}_count", {"model": MODEL})
    total = metrics.registry.get_sample_value(f"{name}_sum", {"model": MODEL})
    return count or 0.0, total or 0.0


def test_idle_batcher_runs_inline_with_the_batched_results_and_metrics(repo: Path) -> None:
    version = served(repo, 2)
    metrics = Metrics()
    batcher = Batcher(max_batch=16, max_delay_ms=0.0, metrics=metrics)
    batcher.start()
    try:
        batch = images(3, seed=5)
        queued = batcher.submit(version, batch).result(timeout=30)
        assert (batcher.passes, batcher.inline_passes) == (1, 0)
        future = batcher.submit(version, batch, inline=True)
        assert future.done(), "an idle batcher should have answered in the caller's thread"
        inline = future.result()
        assert (batcher.passes, batcher.inline_passes) == (2, 1)
    finally:
        batcher.stop()
    np.testing.assert_allclose(inline, queued, rtol=0, atol=1e-6)
    np.testing.assert_allclose(inline, direct_embeddings(repo, 2, batch), atol=1e-5)
    # Both passes are in the histograms: 2 passes, 3 images and 1 request each.
    assert histogram(metrics, "dpn_batch_images") == (2.0, 6.0)
    assert histogram(metrics, "dpn_batch_requests") == (2.0, 2.0)
    assert histogram(metrics, "dpn_forward_seconds")[0] == 2.0
    # Neither block waited for a batch: no delay (max_delay_ms 0), and the second ran inline.
    count, waited = histogram(metrics, "dpn_batch_wait_seconds")
    assert count == 2.0 and waited < 0.1


def test_inline_caller_joins_a_waiting_batch_instead_of_running_alone(repo: Path) -> None:
    version = served(repo, 1)
    # The first burst is assumed concurrent, so the batcher holds the first block for the delay.
    metrics = Metrics()
    batcher = Batcher(max_batch=16, max_delay_ms=500.0, metrics=metrics)
    batcher.start()
    try:
        first, second = images(2, seed=6), images(1, seed=7)
        waiting = batcher.submit(version, first)
        joined = batcher.submit(version, second, inline=True)
        assert not joined.done(), "the batcher was busy: the inline caller must queue"
        got = np.concatenate([waiting.result(timeout=30), joined.result(timeout=30)])
        assert (batcher.passes, batcher.inline_passes) == (1, 0)
    finally:
        batcher.stop()
    np.testing.assert_allclose(got, direct_embeddings(repo, 1, np.concatenate([first, second])), atol=1e-5)
    # The first block waited out the 500 ms batching delay, and the histogram saw both blocks.
    count, waited = histogram(metrics, "dpn_batch_wait_seconds")
    assert count == 2.0 and waited >= 0.45


def test_inline_forward_errors_reach_the_caller(repo: Path) -> None:
    batcher = Batcher(max_batch=16, max_delay_ms=0.0, metrics=Metrics())
    batcher.start()
    try:
        wrong = np.zeros((1, 32, 32, 4), np.uint8)  # four channels: the first conv raises
        future = batcher.submit(served(repo, 1), wrong, inline=True)
        assert future.done() and future.exception() is not None
        assert batcher.passes == 0
        # The lock was released: the next call still runs.
        assert batcher.submit(served(repo, 1), images(1), inline=True).result().shape == (1, 16)
    finally:
        batcher.stop()


@pytest.fixture(scope="module")
def zserver(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Server, Any, str]]:
    repo = make_repo(tmp_path_factory.mktemp("inline"), versions=3)
    with zenoh_service(repo, NS, zenoh_workers=16) as handle:
        yield handle


def embed(session: Any, batch: np.ndarray) -> tuple[np.ndarray, int]:
    (reply,) = list(
        session.get(f"{NS}/embed", payload=encode_frames(batch), encoding=FRAME_MEDIA_TYPE, timeout=20)
    )
    assert reply.err is None, reply.err.payload.to_bytes()
    meta = decode_attachment(reply.ok.attachment.to_bytes())
    return decode_frames(reply.ok.payload.to_bytes())[0], int(meta["version"])


def zenoh_timings(server: Server) -> dict[str, float]:
    """Counts and sums of the histograms that split a Zenoh embed call's time on the server."""
    registry = server.app.state.service.metrics.registry
    labels = {
        "dpn_zenoh_queue_seconds": {"endpoint": "embed"},
        "dpn_request_latency_seconds": {"transport": "zenoh", "endpoint": "embed"},
        "dpn_forward_seconds": {"model": MODEL},
    }
    return {
        f"{name}_{part}": registry.get_sample_value(f"{name}_{part}", label) or 0.0
        for name, label in labels.items()
        for part in ("count", "sum")
    }


def test_sequential_zenoh_queries_run_inline(zserver: tuple[Server, Any, str]) -> None:
    server, session, _ = zserver
    batcher = server.app.state.batcher
    before, timings = batcher.inline_passes, zenoh_timings(server)
    batch = images(1, seed=9)
    for _ in range(5):
        got, version = embed(session, batch)
        np.testing.assert_allclose(got, direct_embeddings(server.settings.repo, version, batch), atol=1e-5)
    assert batcher.inline_passes - before >= 3, "a lone sequential caller should mostly run inline"
    after = zenoh_timings(server)
    delta = {k: after[k] - timings[k] for k in after}
    assert delta["dpn_zenoh_queue_seconds_count"] == 5 == delta["dpn_request_latency_seconds_count"]
    # One caller at a time: each query's hand-off and forward pass lie inside its arrival-to-reply time.
    assert delta["dpn_request_latency_seconds_sum"] >= (
        delta["dpn_zenoh_queue_seconds_sum"] + delta["dpn_forward_seconds_sum"]
    )


def test_only_a_lone_zenoh_query_runs_inline(zserver: tuple[Server, Any, str]) -> None:
    """With other queries in flight a worker leaves the pass to the batcher, whose batch they join."""
    from service.zenoh_server import ZenohServer

    server, _, _ = zserver
    service = server.app.state.service
    for inline_forward in (True, False):
        settings = server.settings.model_copy(update={"inline_forward": inline_forward})
        zenoh_server = ZenohServer(settings, service.registry, service.inference, service.metrics)
        try:
            got = []
            for pending in (1, 2, 16):
                zenoh_server._pending = pending
                got.append(zenoh_server._inline())
        finally:
            zenoh_server.stop()
        assert got == ([True, False, False] if inline_forward else [False, False, False])


def test_sixteen_concurrent_zenoh_clients_still_share_passes(zserver: tuple[Server, Any, str]) -> None:
    server, session, _ = zserver
    batcher = server.app.state.batcher
    clients, calls = 16, 6
    batches = [images(1, seed=200 + i) for i in range(clients)]
    results: dict[int, list[tuple[np.ndarray, int]]] = {i: [] for i in range(clients)}
    barrier = threading.Barrier(clients)
    passes = batcher.passes

    def client(i: int) -> None:
        barrier.wait()
        for _ in range(calls):
            results[i].append(embed(session, batches[i]))

    threads = [threading.Thread(target=client, args=(i,)) for i in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    passes = batcher.passes - passes
    assert passes < clients * calls, f"{clients * calls} concurrent queries took {passes} passes"
    want = {v: direct_embeddings(server.settings.repo, v, np.concatenate(batches)) for v in (1, 2, 3)}
    for i in range(clients):
        assert len(results[i]) == calls
        for got, version in results[i]:
            np.testing.assert_allclose(got, want[version][i : i + 1], atol=1e-5)


def test_swaps_under_zenoh_load_answer_with_an_active_version(zserver: tuple[Server, Any, str]) -> None:
    server, _, endpoint = zserver
    repo = server.settings.repo
    batch = images(2, seed=300)
    want = {v: direct_embeddings(repo, v, batch) for v in (1, 2, 3)}
    activations: list[tuple[float, float, int]] = [(-1.0, -1.0, 3)]
    replies: list[tuple[float, float, int, np.ndarray]] = []
    failures: list[str] = []
    stop = threading.Event()
    lock = threading.Lock()

    def client() -> None:
        session = zenoh_peer(endpoint)
        try:
            while not stop.is_set():
                start = time.monotonic()
                try:
                    got, version = embed(session, batch)
                except AssertionError as exc:
                    failures.append(str(exc))
                    continue
                with lock:
                    replies.append((start, time.monotonic(), version, got))
        finally:
            session.close()

    threads = [threading.Thread(target=client) for _ in range(4)]
    inline_before = server.app.state.batcher.inline_passes
    for t in threads:
        t.start()
    try:
        time.sleep(0.5)
        cycle_versions(server, 9, activations)
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=30)
    assert not failures, failures[:3]
    assert len({v for _, _, v, _ in replies}) >= 2, "no swap was seen under load"
    assert server.app.state.batcher.inline_passes > inline_before, "no query ran inline during the swaps"
    for start, end, version, got in replies:
        assert version in possible_versions(activations, start, end), (start, end, version)
        np.testing.assert_allclose(got, want[version], atol=1e-5)
