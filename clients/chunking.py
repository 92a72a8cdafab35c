"""Batches over the service's `max_batch` go as several requests whose replies are joined.

The limit is the client's `max_batch` if given, else learned from the service's first 413 for too
many images (its body carries `max_batch`, docs/wire.md §4), after which the call is split and sent
again. Every chunk after the first is pinned to the version that computed the first, so a result
never mixes two metrics even if the active version changes mid-batch.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import TypeVar

import numpy as np

from clients.results import BadRequest, EmbedResult, RewardResult, ServerError

log = logging.getLogger("clients.chunking")

Result = TypeVar("Result", EmbedResult, RewardResult)


class BatchLimit:
    """The most images one request may carry: given, or learned from a 413 (None: not known yet)."""

    def __init__(self, max_batch: int | None = None) -> None:
        if max_batch is not None and max_batch < 1:
            raise ValueError(f"max_batch must be >= 1, got {max_batch}")
        self.max_batch = max_batch

    def chunked(
        self,
        call: Callable[[np.ndarray, int | None], Result],
        batch: np.ndarray,
        version: int | None,
        join: Callable[[list[Result]], Result],
    ) -> Result:
        """`call(chunk, version)` over chunks of at most `max_batch` images; the replies joined."""
        size = self.max_batch
        if size is None or len(batch) <= size:
            try:
                return call(batch, version)
            except BadRequest as exc:
                if exc.max_batch is None or len(batch) <= exc.max_batch:
                    raise
                self.max_batch = size = exc.max_batch
                log.info("the service takes at most %d images per request: splitting batches", size)
        parts = [call(batch[:size], version)]
        pinned = version if version is not None else parts[0].version
        parts += [call(batch[i : i + size], pinned) for i in range(size, len(batch), size)]
        if any((p.model, p.version) != (parts[0].model, parts[0].version) for p in parts):
            raise ServerError(
                f"chunks of one batch came from {sorted({(p.model, p.version) for p in parts})}"
            )
        return join(parts)


def join_embeddings(parts: list[EmbedResult]) -> EmbedResult:
    return EmbedResult(np.concatenate([p.embeddings for p in parts]), parts[0].model, parts[0].version)


def join_rewards(parts: list[RewardResult]) -> RewardResult:
    return RewardResult(
        np.concatenate([p.rewards for p in parts]),
        np.concatenate([p.distances for p in parts]),
        parts[0].model,
        parts[0].version,
        parts[0].transform,
    )
