"""What the HTTP and the Zenoh client share: `RewardSource`, and `ClientCore`, the one client logic.

`ClientCore` checks inputs, splits batches over the service's `max_batch` (clients/chunking.py), pins
versions, reads models, and retries a request while the service is unreachable or answers 503, logging
each retry and the recovery. A transport subclass (`clients.http_client.RewardClient`,
`clients.zenoh_client.ZenohRewardClient`) supplies one request of each kind and its own goal calls.
"""

from __future__ import annotations

import logging
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, Self, TypeVar, runtime_checkable

import numpy as np

from clients.chunking import BatchLimit, join_embeddings, join_rewards
from clients.results import (
    BadRequest,
    EmbedResult,
    GoalInfo,
    ModelInfo,
    RewardResult,
    Unavailable,
    model_info,
)
from metric.wire import WireError, check_image_batch
from metric.zenoh_config import MULTICAST_SCOUTING, ZenohMode, ZenohTLS

T = TypeVar("T")


@runtime_checkable
class RewardSource(Protocol):
    """A reward service client, over HTTP (`RewardClient`) or Zenoh (`ZenohRewardClient`).

    The wrappers need `reward` and `active_version`; the learner and the sim worker also register
    goals, read manifests and pin."""

    def embed(self, images: Any, *, model: str | None = None, version: int | None = None) -> EmbedResult: ...

    def reward(
        self,
        images: Any,
        *,
        goal_id: str | None = None,
        goal_image: Any = None,
        model: str | None = None,
        version: int | None = None,
        reward_transform: str | None = None,
    ) -> RewardResult: ...

    def put_goal(self, goal_id: str, image: Any) -> GoalInfo: ...

    def goal_image(self, goal_id: str) -> np.ndarray: ...

    def models(self) -> list[ModelInfo]: ...

    def model_info(self, name: str | None = None) -> ModelInfo: ...

    def active_version(self, name: str | None = None) -> int: ...

    def pin(self, version: int | None = None) -> int: ...

    def unpin(self) -> None: ...

    def ready(self) -> bool: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class RetryPolicy:
    """How long a call keeps trying when the service is unreachable or answers 503."""

    attempts: int = 6
    """Tries in all (1: never retry)."""
    backoff_s: float = 0.1
    """Wait before the first retry; doubled after each."""
    max_backoff_s: float = 2.0
    """Cap on one wait."""
    deadline_s: float | None = None
    """If set, keep retrying until this many seconds have passed instead of counting attempts."""

    def waits(self) -> Iterator[float]:
        """Yields the wait before each retry; stops when the policy is spent."""
        start = time.monotonic()
        wait = self.backoff_s
        tries = 1
        while True:
            if self.deadline_s is not None:
                left = self.deadline_s - (time.monotonic() - start)
                if left <= 0:
                    return
                yield min(wait, left)
            else:
                if tries >= self.attempts:
                    return
                yield wait
            tries += 1
            wait = min(wait * 2, self.max_backoff_s)


def as_images(images: Any, what: str = "images") -> np.ndarray:
    """uint8 [N, H, W, 3] (a single [H, W, 3] image becomes N = 1); BadRequest naming the problem."""
    array = np.asarray(images)
    if array.ndim == 3:
        array = array[None]
    try:
        return check_image_batch(np.ascontiguousarray(array), what)
    except WireError as exc:
        raise BadRequest(str(exc)) from exc


def as_image(image: Any, what: str = "goal_image") -> np.ndarray:
    array = np.asarray(image)
    if array.ndim == 4 and len(array) == 1:
        array = array[0]
    if array.dtype != np.uint8 or array.ndim != 3 or array.shape[-1] != 3:
        raise BadRequest(f"{what} must be one uint8 [H, W, 3] image, got {array.dtype} {list(array.shape)}")
    return np.ascontiguousarray(array)


class ClientCore(ABC):
    """The client logic both transports share; see the module docstring for what a transport adds."""

    log: logging.Logger
    """The transport's logger (clients.http, clients.zenoh): retries and recoveries go there."""

    def __init__(
        self, model: str | None, version: int | None, retry: RetryPolicy | None, max_batch: int | None
    ) -> None:
        self.model = model
        self.version = version
        self.retry = retry or RetryPolicy()
        self.limit = BatchLimit(max_batch)

    # ------------------------------------------------------------ what a transport supplies

    @abstractmethod
    def _embed_once(self, batch: np.ndarray, model: str | None, version: int | None) -> EmbedResult:
        """One embed request of at most max_batch images."""

    @abstractmethod
    def _reward_once(
        self,
        batch: np.ndarray,
        goal_id: str | None,
        goal: np.ndarray | None,
        model: str | None,
        version: int | None,
        transform: str | None,
    ) -> RewardResult:
        """One reward request of at most max_batch images, against `goal_id` or the image `goal`."""

    @abstractmethod
    def _models_body(self, name: str | None) -> dict[str, Any]:
        """The JSON object of GET /v1/models (name None) or GET /v1/models/{name}."""

    @abstractmethod
    def _where(self) -> str:
        """Where the service is, for log lines: "at <url>", "on zenoh <namespace>"."""

    @abstractmethod
    def close(self) -> None: ...

    # ------------------------------------------------------------ inference

    def embed(self, images: Any, *, model: str | None = None, version: int | None = None) -> EmbedResult:
        """Embeddings float32 [N, D] of uint8 [N, H, W, 3] images (split by max_batch, see chunking)."""
        batch = as_images(images)
        model = model or self.model

        def call(chunk: np.ndarray, version: int | None) -> EmbedResult:
            return self._embed_once(chunk, model, version)

        return self.limit.chunked(call, batch, version or self.version, join_embeddings)

    def reward(
        self,
        images: Any,
        *,
        goal_id: str | None = None,
        goal_image: Any = None,
        model: str | None = None,
        version: int | None = None,
        reward_transform: str | None = None,
    ) -> RewardResult:
        """DPN rewards and distances of images against a registered goal or a goal image.

        `reward_transform`: "neg-distance" or "paper"; None takes the model's (docs/wire.md)."""
        if (goal_id is None) == (goal_image is None):
            raise BadRequest("give exactly one of goal_id and goal_image")
        batch = as_images(images)
        goal = None if goal_image is None else as_image(goal_image)
        model = model or self.model

        def call(chunk: np.ndarray, version: int | None) -> RewardResult:
            return self._reward_once(chunk, goal_id, goal, model, version, reward_transform)

        return self.limit.chunked(call, batch, version or self.version, join_rewards)

    # ------------------------------------------------------------ models and versions

    def models(self) -> list[ModelInfo]:
        """Every served model with its versions (present, loaded, active, manifests)."""
        return [model_info(m) for m in self._models_body(None)["models"]]

    def model_info(self, name: str | None = None) -> ModelInfo:
        return model_info(self._models_body(name or self.model or self._default_model()))

    def active_version(self, name: str | None = None) -> int:
        info = self.model_info(name)
        if info.active is None:
            raise Unavailable(f"model {info.name!r} has no active version yet")
        return info.active

    def pin(self, version: int | None = None) -> int:
        """Pin every later call to `version` (default: the version active now); returns it."""
        self.version = version if version is not None else self.active_version()
        return self.version

    def unpin(self) -> None:
        self.version = None

    def _default_model(self) -> str:
        default = self._models_body(None).get("default")
        if default is None:
            raise Unavailable("the service serves no model")
        return str(default)

    # ------------------------------------------------------------ retries

    def _retrying(self, attempt: Callable[[], T], what: str) -> T:
        """`attempt()`, tried again per the policy while it raises `Unavailable` (unreachable, 503)."""
        waits = self.retry.waits()
        failures = 0
        first_failure = 0.0
        while True:
            try:
                result = attempt()
            except Unavailable as error:
                if not failures:
                    first_failure = time.monotonic()
                failures += 1
                wait = next(waits, None)
                if wait is None:
                    raise
                self.log.warning("%s: %s; retry %d in %.2f s", what, error, failures, wait)
                time.sleep(wait)
                continue
            if failures:
                self.log.warning(
                    "reward service %s is back after %d failed tries (%.1f s); continuing",
                    self._where(),
                    failures,
                    time.monotonic() - first_failure,
                )
            return result

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_reward_source(
    reward: str,
    model: str | None = None,
    *,
    retry_s: float = 120.0,
    connect: Sequence[str] = (),
    namespace: str = "dpn",
    scouting: bool = MULTICAST_SCOUTING,
    session: Any = None,
    tls: ZenohTLS | None = None,
    mode: ZenohMode = "peer",
) -> RewardSource:
    """The client a `--reward` flag names: an http(s) URL, or 'zenoh' (the service's queryables,
    through `session` or one opened to `connect`, with `tls` and `mode` as for `ZenohRewardClient`);
    retrying for `retry_s` while the service is down."""
    retry = RetryPolicy(deadline_s=retry_s, max_backoff_s=2.0)
    if reward == "zenoh":
        from clients.zenoh_client import ZenohRewardClient

        return ZenohRewardClient(
            connect, namespace, model, retry=retry, session=session, scouting=scouting, tls=tls, mode=mode
        )
    if not reward.startswith(("http://", "https://")):
        raise ValueError(f"--reward must be an http(s) URL, 'zenoh' or 'env', got {reward!r}")
    from clients.http_client import RewardClient

    return RewardClient(reward, model, retry=retry)


if TYPE_CHECKING:  # mypy checks that both transports are RewardSources
    from clients.http_client import RewardClient
    from clients.zenoh_client import ZenohRewardClient

    _TRANSPORTS: tuple[type[RewardSource], ...] = (RewardClient, ZenohRewardClient)
