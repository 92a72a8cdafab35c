"""Dynamic batching: concurrent callers share forward passes and each gets exactly its own rows."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from concurrent.futures import Future
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import torch

from metric.checkpoint import load_version, version_path
from metric.wire import NPY_MEDIA_TYPE, decode_npy, encode_npy
from service.batcher import Batcher
from service.registry import ServedVersion
from service.telemetry import Metrics
from tests.utils.service import MODEL, Server, direct_embeddings, images, pngs, running, settings_for


@pytest.fixture(scope="module")
def slow_server(repo: Path) -> Iterator[Server]:
    # A long max_delay makes coalescing certain on a loaded 2-core machine.
    with running(settings_for(repo, max_delay_ms=80.0)) as handle:
        yield handle


def test_concurrent_http_callers_get_their_own_rows(slow_server: Server) -> None:
    callers = 8
    batches = [images(1 + i % 3, seed=100 + i) for i in range(callers)]
    results: dict[int, np.ndarray] = {}
    errors: list[str] = []
    barrier = threading.Barrier(callers)
    passes_before = slow_server.app.state.batcher.passes

    def call(i: int) -> None:
        with slow_server.client() as client:
            barrier.wait()
            if i % 2:
                r = client.post("/v1/embed", json={"images": pngs(batches[i])})
                ok = r.status_code == 200
                if ok:
                    results[i] = np.array(r.json()["embeddings"], dtype=np.float32)
            else:
                headers = {"Content-Type": NPY_MEDIA_TYPE, "Accept": NPY_MEDIA_TYPE}
                r = client.post("/v1/embed", content=encode_npy(batches[i]), headers=headers)
                ok = r.status_code == 200
                if ok:
                    results[i] = decode_npy(r.content)
            if not ok:
                errors.append(r.text)

    threads = [threading.Thread(target=call, args=(i,)) for i in range(callers)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    passes = slow_server.app.state.batcher.passes - passes_before
    assert passes < callers, (
        f"{callers} concurrent requests took {passes} forward passes: nothing was coalesced"
    )
    everything = direct_embeddings(slow_server.settings.repo, 2, np.concatenate(batches))
    offset = 0
    for i, batch in enumerate(batches):
        np.testing.assert_allclose(results[i], everything[offset : offset + len(batch)], atol=1e-5)
        offset += len(batch)


def served(repo: Path, version: int) -> ServedVersion:
    loaded = load_version(version_path(repo, MODEL, version))
    return ServedVersion(MODEL, version, loaded.encoder, loaded.manifest, torch.device("cpu"))


def test_batcher_splits_rows_carries_overflow_and_keeps_versions_apart(repo: Path) -> None:
    v1, v2 = served(repo, 1), served(repo, 2)
    batcher = Batcher(max_batch=5, max_delay_ms=100.0, metrics=Metrics())
    blocks = [
        (v1, images(2, seed=1)),
        (v2, images(2, seed=2)),
        (v1, images(3, seed=3)),
        (v2, images(1, seed=4)),
    ]
    batcher.start()
    try:
        submit_together(batcher, blocks, repo)
        assert batcher.passes >= 2  # two versions never share a pass
        # One version, 2 + 2 + 3 images at max_batch 5, all queued while the worker is held: one
        # pass takes 2 + 2, and the block that does not fit is carried into exactly one more.
        passes = batcher.passes
        with worker_held(batcher):
            queued = [(v1, images(n, seed=5 + n)) for n in (2, 2, 3)]
            futures = [batcher.submit(version, batch) for version, batch in queued]
        for future, (_, batch) in zip(futures, queued, strict=True):
            np.testing.assert_allclose(
                future.result(timeout=30), direct_embeddings(repo, 1, batch), atol=1e-5
            )
        assert batcher.passes - passes == 2
    finally:
        batcher.stop()


@contextmanager
def worker_held(batcher: Batcher) -> Iterator[None]:
    """The batcher's worker busy (in a `run` call) until the block ends: what is submitted queues."""
    held, gate = threading.Event(), threading.Event()

    def hold() -> None:
        held.set()
        gate.wait(30)

    holder = threading.Thread(target=batcher.run, args=(hold,))
    holder.start()
    assert held.wait(30)
    try:
        yield
    finally:
        gate.set()
        holder.join(30)


def submit_together(batcher: Batcher, blocks: list[tuple[ServedVersion, np.ndarray]], repo: Path) -> None:
    """Submit the blocks from one thread each at once; check every result against a direct pass."""
    barrier = threading.Barrier(len(blocks))
    futures_by_index: dict[int, Future[np.ndarray]] = {}

    def submit(i: int) -> None:
        barrier.wait()
        futures_by_index[i] = batcher.submit(*blocks[i])

    threads = [threading.Thread(target=submit, args=(i,)) for i in range(len(blocks))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for i, (version, batch) in enumerate(blocks):
        got = futures_by_index[i].result(timeout=30)
        np.testing.assert_allclose(got, direct_embeddings(repo, version.version, batch), atol=1e-5)


def test_stop_finishes_what_was_queued_and_refuses_what_comes_after(repo: Path) -> None:
    v1 = served(repo, 1)
    batcher = Batcher(max_batch=4, max_delay_ms=1.0, metrics=Metrics())
    batcher.start()
    with worker_held(batcher):
        kept, dropped = batcher.submit(v1, images(1)), batcher.submit(v1, images(1, seed=1))
        assert dropped.cancel()  # a caller that gave up (asyncio cancels the future it wrapped)
        stopper = threading.Thread(target=batcher.stop)
        stopper.start()
    stopper.join(30)
    assert not stopper.is_alive()
    np.testing.assert_allclose(kept.result(timeout=1), direct_embeddings(repo, 1, images(1)), atol=1e-5)
    with pytest.raises(RuntimeError, match="not running"):
        batcher.submit(v1, images(1)).result(timeout=1)
    assert batcher.run(lambda: 3) == 3  # no worker left: runs in place
