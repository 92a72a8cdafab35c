"""A dynamic batcher in the manner of Triton's: concurrent requests share one forward pass.

Callers (the HTTP event loop, Zenoh worker threads) `submit` a block of images for a
`ServedVersion` and get a `concurrent.futures.Future` of exactly their rows. One worker thread
takes the first waiting block, gathers more for up to `max_delay_ms` or until `max_batch` images,
and runs one forward pass per version among them (a block is computed by the version it was
submitted with, so a swap never moves a request to another version). The event loop only awaits.

The wait is adaptive: it is only spent when there is evidence of concurrent callers (the last pass
was shared, or more blocks are already queued). A lone sequential caller would otherwise pay
`max_delay_ms` on every request for nothing; under load, passes are shared and the wait fills them.
At most `max_queue_images` images wait at any time: beyond that `submit` answers 503 at once, so a
flood costs a refusal, not memory.

Inline forward (`submit(..., inline=True)`, for callers that own a thread and block on the result:
the Zenoh workers, when the `inline_forward` setting is on): when nothing is queued and no pass is
running, the caller runs the pass itself, saving two thread hand-offs (caller -> batcher -> caller)
on a lone request. Every pass, inline or not, holds `_model_lock`, so passes never overlap; anything
that arrives meanwhile queues and is batched as before. The event loop must never pass `inline=True`: the pass would block it.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any, NamedTuple, TypeVar

import numpy as np

from service.errors import ServiceError
from service.registry import ServedVersion
from service.telemetry import Metrics

log = logging.getLogger("dpn.service")

T = TypeVar("T")


class Block(NamedTuple):
    served: ServedVersion
    images: np.ndarray  # uint8 [n, S, S, 3]
    future: Future[np.ndarray]
    submitted: float  # time.perf_counter() at submit


class Call(NamedTuple):
    """Other model work for the worker thread (a version's warm-up and checks), between passes."""

    fn: Callable[[], Any]
    future: Future[Any]


class Batcher:
    """One worker thread that coalesces submitted blocks into forward passes."""

    def __init__(
        self, max_batch: int, max_delay_ms: float, metrics: Metrics, max_queue_images: int = 1 << 30
    ) -> None:
        self.max_batch = max_batch
        self.max_delay = max_delay_ms / 1000.0
        self.metrics = metrics
        self.max_queue_images = max_queue_images
        self._queue: queue.Queue[Block | Call | None] = queue.Queue()
        self._carry: Block | Call | None = None
        self._queued = 0  # images submitted and not yet taken into a pass
        self._queued_lock = threading.Lock()
        self._model_lock = threading.Lock()  # held by every forward pass: passes never overlap
        self._last_shared = True  # the first burst is assumed concurrent
        self._stopped = False
        self._thread = threading.Thread(target=self._run, name="dpn-batcher", daemon=True)
        self.passes = 0  # forward passes run (tests compare it with the number of requests)
        self.inline_passes = 0  # of which run in the caller's thread

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        with self._queued_lock:
            self._stopped = True  # from here on submit and run refuse instead of queueing
        self._queue.put(None)
        self._thread.join(timeout=30)
        if self._thread.is_alive():
            log.warning("the batcher's worker did not stop within 30 s")
            return
        # Whatever was queued behind the stop gets an answer, not a wait forever.
        left: list[Block | Call | None] = [self._carry]
        while True:
            try:
                left.append(self._queue.get_nowait())
            except queue.Empty:
                break
        for item in left:
            if item is not None and item.future.set_running_or_notify_cancel():  # not cancelled
                item.future.set_exception(RuntimeError("the batcher stopped"))

    def submit(self, served: ServedVersion, images: np.ndarray, inline: bool = False) -> Future[np.ndarray]:
        """Queue `images` for `served`; the future resolves to their float32 embeddings [n, D].

        With `inline`, an idle batcher lets this thread run the pass at once, and the future comes
        back done. Only for threads that may block for a pass (never the event loop).
        """
        future: Future[np.ndarray] = Future()
        if self._stopped or not self._thread.is_alive():
            future.set_exception(RuntimeError("the batcher is not running"))
            return future
        n = len(images)
        block = Block(served, images, future, time.perf_counter())
        with self._queued_lock:
            # Idle: nothing waits (carried and in-pass blocks count until taken) and no pass runs.
            # The lock is only tried, never waited for, under _queued_lock.
            idle = inline and self._queued == 0 and self._model_lock.acquire(blocking=False)
        if idle:
            try:
                self._forward_locked([block], inline=True)
            finally:
                self._model_lock.release()
            return future
        with self._queued_lock:
            if self._queued + n > self.max_queue_images:
                self.metrics.overloaded.inc()
                raise ServiceError(
                    503,
                    f"overloaded: {self._queued} images are waiting (max_queue_images "
                    f"{self.max_queue_images}); retry later",
                )
            if self._stopped:  # stop() came between the check above and here
                future.set_exception(RuntimeError("the batcher is not running"))
                return future
            self._queued += n
            self._queue.put(block)
        return future

    def run(self, fn: Callable[[], T]) -> T:
        """Run `fn` on the worker thread between passes and return its result (blocking).

        Model work outside the passes (a version's warm-up, bf16 check and goal embeddings) goes
        here so that one thread runs every forward: OpenMP gives each thread that starts a parallel
        region a team of its own, and once there are more team threads than cores libgomp stops
        spinning between regions, so every region waits for its workers to wake (docs/benchmarks.md,
        "One model thread"). Runs `fn` in place where there is no worker to hand it to.
        """
        if threading.current_thread() is self._thread or not self._thread.is_alive():
            return fn()
        future: Future[T] = Future()
        with self._queued_lock:
            if self._stopped:
                raise RuntimeError("the batcher stopped")
            self._queue.put(Call(fn, future))
        return future.result()

    def _taken(self, block: Block) -> None:
        with self._queued_lock:
            self._queued -= len(block.images)

    def _gather(self) -> list[Block] | Call | None:
        first = self._carry if self._carry is not None else self._queue.get()
        self._carry = None
        if first is None or isinstance(first, Call):
            return first
        blocks, total = [first], len(first.images)
        wait = self._last_shared or not self._queue.empty()
        deadline = time.monotonic() + (self.max_delay if wait else 0.0)
        while total < self.max_batch:
            timeout = deadline - time.monotonic()
            try:
                block = self._queue.get(timeout=timeout) if timeout > 0 else self._queue.get_nowait()
            except queue.Empty:
                break
            if block is None:
                self._queue.put(None)  # finish this batch, then stop
                break
            if isinstance(block, Call) or total + len(block.images) > self.max_batch:
                self._carry = block  # it starts the next batch
                break
            blocks.append(block)
            total += len(block.images)
        return blocks

    def _run(self) -> None:
        while (blocks := self._gather()) is not None:
            if isinstance(blocks, Call):
                self._call(blocks)
                continue
            self._last_shared = len(blocks) > 1
            groups: dict[int, list[Block]] = {}
            for block in blocks:
                groups.setdefault(id(block.served), []).append(block)
            for group in groups.values():
                try:
                    self._forward(group)
                finally:
                    for block in group:
                        self._taken(block)

    def _call(self, call: Call) -> None:
        if not call.future.set_running_or_notify_cancel():
            return
        try:
            with self._model_lock:
                result = call.fn()
        except BaseException as exc:  # the caller gets it; the worker goes on
            call.future.set_exception(exc)
        else:
            call.future.set_result(result)

    def _forward(self, group: list[Block]) -> None:
        with self._model_lock:
            self._forward_locked(group)

    def _forward_locked(self, group: list[Block], inline: bool = False) -> None:
        served = group[0].served
        live = [b for b in group if b.future.set_running_or_notify_cancel()]
        if not live:
            return
        start = time.perf_counter()
        wait = self.metrics.batch_wait.labels(served.name)
        for block in live:
            wait.observe(start - block.submitted)
        try:
            images = live[0].images if len(live) == 1 else np.concatenate([b.images for b in live])
            embeddings = served.forward(images)
        except Exception as exc:  # handed to every caller of the pass; the worker goes on
            log.exception("forward pass of %s version %d failed", served.name, served.version)
            for block in live:
                block.future.set_exception(exc)
            return
        self.passes += 1
        self.inline_passes += inline
        label = served.name
        self.metrics.forward_latency.labels(label).observe(time.perf_counter() - start)
        self.metrics.batch_images.labels(label).observe(len(images))
        self.metrics.batch_requests.labels(label).observe(len(live))
        offset = 0
        for block in live:
            n = len(block.images)
            block.future.set_result(embeddings[offset : offset + n])
            offset += n
