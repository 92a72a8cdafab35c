"""`RewardClient`: the reward service over HTTP (httpx), with keep-alive, timeouts and retries.

Images go as one npy body (`application/x-npy`, uint8 [N, H, W, 3]) and come back as npy by default;
`encoding="json"` sends base64 PNGs instead, as any other language would. Every call is idempotent
(embed and reward are pure, goal writes are PUTs), so connection errors and 503s are retried with
exponential backoff; each retry is logged, and so is the recovery, which is how a learner's log shows
that it rode out a service restart.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any, Literal
from urllib.parse import quote

import httpx
import numpy as np

from clients.chunking import BatchLimit, join_embeddings, join_rewards
from clients.results import (
    UNNAMED_TRANSFORM,
    BadRequest,
    ClientError,
    EmbedResult,
    GoalInfo,
    ModelInfo,
    RewardResult,
    Unavailable,
    error_for_status,
    goal_info,
    model_info,
)
from metric.wire import (
    JSON_MEDIA_TYPE,
    NPY_MEDIA_TYPE,
    WireError,
    check_image_batch,
    decode_npy,
    encode_npy,
    encode_png,
)

log = logging.getLogger("clients.http")

Encoding = Literal["npy", "json"]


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

    def waits(self) -> Any:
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


class RewardClient:
    """Client of one reward service over HTTP.

    Args:
        url: base URL of the service, e.g. http://127.0.0.1:8000 (the /v1 prefix is added here).
        model: model name to ask for (None: the server's default model).
        version: version to pin (None: whatever is active; see `pin`).
        encoding: "npy" (binary, the default) or "json" (base64 PNG) for images.
        token: bearer token for admin calls (activate; goal writes where the server requires it).
        timeout_s: connect/read timeout of one try.
        retry: what to do when the service is down or busy.
        transport: an httpx transport to send through (for example one that counts requests).
        max_batch: most images per request; bigger batches are split and the replies joined (None:
            send whole, and learn the service's max_batch from its first 413 for too many images).
    """

    def __init__(
        self,
        url: str = "http://127.0.0.1:8000",
        model: str | None = None,
        version: int | None = None,
        *,
        encoding: Encoding = "npy",
        token: str | None = None,
        timeout_s: float = 10.0,
        retry: RetryPolicy | None = None,
        transport: httpx.BaseTransport | None = None,
        max_batch: int | None = None,
    ) -> None:
        if encoding not in ("npy", "json"):
            raise ValueError(f"encoding must be 'npy' or 'json', got {encoding!r}")
        self.url = url.rstrip("/")
        self.model = model
        self.version = version
        self.encoding: Encoding = encoding
        self.retry = retry or RetryPolicy()
        self.limit = BatchLimit(max_batch)
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._http = httpx.Client(
            base_url=self.url,
            headers=headers,
            timeout=httpx.Timeout(timeout_s),
            limits=httpx.Limits(max_keepalive_connections=4, keepalive_expiry=30.0),
            transport=transport,
        )

    # ------------------------------------------------------------ inference

    def embed(self, images: Any, *, model: str | None = None, version: int | None = None) -> EmbedResult:
        """Embeddings float32 [N, D] of uint8 [N, H, W, 3] images (split by max_batch, see chunking)."""
        batch = as_images(images)
        model = model or self.model

        def call(chunk: np.ndarray, version: int | None) -> EmbedResult:
            return self._embed_once(chunk, model, version)

        return self.limit.chunked(call, batch, version or self.version, join_embeddings)

    def _embed_once(self, batch: np.ndarray, model: str | None, version: int | None) -> EmbedResult:
        if self.encoding == "npy":
            response = self._send(
                "POST",
                "/v1/embed",
                content=encode_npy(batch),
                params=_params(model=model, version=version),
                headers=_npy_headers(),
            )
            embeddings = _npy_reply(response)
        else:
            body = {"images": [encode_png(i) for i in batch], **_params(model=model, version=version)}
            response = self._send("POST", "/v1/embed", json=body)
            embeddings = np.asarray(response.json()["embeddings"], dtype=np.float32)
        name, served = _served(response)
        return EmbedResult(embeddings, name, served)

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

    def _reward_once(
        self,
        batch: np.ndarray,
        goal_id: str | None,
        goal: np.ndarray | None,
        model: str | None,
        version: int | None,
        transform: str | None,
    ) -> RewardResult:
        if self.encoding == "npy":
            params = _params(model=model, version=version, goal_id=goal_id, reward_transform=transform)
            if goal is not None:
                # The goal rides as the last row (the server's goal_in_batch form).
                batch = np.concatenate([batch, goal[None]])
                params["goal_in_batch"] = "true"
            response = self._send(
                "POST", "/v1/reward", content=encode_npy(batch), params=params, headers=_npy_headers()
            )
            rows = _npy_reply(response)
            rewards, distances = rows[:, 0].copy(), rows[:, 1].copy()
            served_transform = response.headers.get("x-reward-transform", UNNAMED_TRANSFORM)
        else:
            body: dict[str, Any] = {
                "images": [encode_png(i) for i in batch],
                **_params(model=model, version=version, reward_transform=transform),
            }
            if goal is None:
                body["goal_id"] = goal_id
            else:
                body["goal_image"] = encode_png(goal)
            response = self._send("POST", "/v1/reward", json=body)
            data = response.json()
            rewards = np.asarray(data["rewards"], dtype=np.float32)
            distances = np.asarray(data["distances"], dtype=np.float32)
            served_transform = str(data.get("reward_transform", UNNAMED_TRANSFORM))
        name, served = _served(response)
        return RewardResult(rewards, distances, name, served, served_transform)

    # ------------------------------------------------------------ goals

    def put_goal(self, goal_id: str, image: Any) -> GoalInfo:
        """Register (or replace) a goal image under `goal_id`."""
        array = as_image(image, "image")
        path = f"/v1/goals/{quote(goal_id, safe='')}"
        if self.encoding == "npy":
            response = self._send(
                "PUT", path, content=encode_npy(array), headers={"Content-Type": NPY_MEDIA_TYPE}
            )
        else:
            response = self._send("PUT", path, json={"image": encode_png(array)})
        return goal_info(response.json())

    def goals(self) -> list[GoalInfo]:
        return [goal_info(g) for g in self._send("GET", "/v1/goals").json()["goals"]]

    def goal_image(self, goal_id: str) -> np.ndarray:
        """The stored goal image, uint8 [H, W, 3]."""
        return _npy_reply(
            self._send("GET", f"/v1/goals/{quote(goal_id, safe='')}", headers={"Accept": NPY_MEDIA_TYPE})
        )

    def delete_goal(self, goal_id: str) -> GoalInfo:
        return goal_info(self._send("DELETE", f"/v1/goals/{quote(goal_id, safe='')}").json())

    # ------------------------------------------------------------ models and versions

    def models(self) -> list[ModelInfo]:
        """Every served model with its versions (present, loaded, active, manifests)."""
        return [model_info(m) for m in self._send("GET", "/v1/models").json()["models"]]

    def model_info(self, name: str | None = None) -> ModelInfo:
        name = name or self.model or self._default_model()
        return model_info(self._send("GET", f"/v1/models/{quote(name, safe='')}").json())

    def active_version(self, name: str | None = None) -> int:
        info = self.model_info(name)
        if info.active is None:
            raise Unavailable(f"model {info.name!r} has no active version yet")
        return info.active

    def activate(self, version: int, name: str | None = None) -> ModelInfo:
        """Make `version` active (admin: needs the token). Also how a rollback is done."""
        name = name or self.model or self._default_model()
        return model_info(
            self._send(
                "POST", f"/v1/models/{quote(name, safe='')}/activate", json={"version": version}
            ).json()
        )

    def pin(self, version: int | None = None) -> int:
        """Pin every later call to `version` (default: the version active now); returns it."""
        self.version = version if version is not None else self.active_version()
        return self.version

    def unpin(self) -> None:
        self.version = None

    def ready(self) -> bool:
        """Whether /readyz says a model is loaded and warmed (False if unreachable; no retries)."""
        try:
            return self._http.get("/readyz").status_code == 200
        except httpx.TransportError:
            return False

    def metrics_text(self) -> str:
        return self._send("GET", "/metrics").text

    def _default_model(self) -> str:
        default = self._send("GET", "/v1/models").json().get("default")
        if default is None:
            raise Unavailable("the service serves no model")
        return str(default)

    # ------------------------------------------------------------ plumbing

    def _send(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        """One call, retried on connection errors and 503 per the policy; typed errors otherwise."""
        waits = self.retry.waits()
        failures = 0
        first_failure = 0.0
        while True:
            try:
                response = self._http.request(method, path, **kwargs)
            except httpx.TransportError as exc:
                problem: str = f"{type(exc).__name__}: {exc}"
                error: ClientError = Unavailable(f"reward service at {self.url} unreachable ({problem})")
            else:
                if response.status_code < 400:
                    if failures:
                        log.warning(
                            "reward service at %s is back after %d failed tries (%.1f s); continuing",
                            self.url,
                            failures,
                            time.monotonic() - first_failure,
                        )
                    return response
                error = error_for_status(response.status_code, _detail(response), _json_body(response))
                if response.status_code != 503:
                    raise error
                problem = f"503 {error.message}"
            if not failures:
                first_failure = time.monotonic()
            failures += 1
            wait = next(waits, None)
            if wait is None:
                raise error
            log.warning("%s %s: %s; retry %d in %.2f s", method, path, problem, failures, wait)
            time.sleep(wait)

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> RewardClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _params(**fields: Any) -> dict[str, Any]:
    return {k: v for k, v in fields.items() if v is not None}


def _npy_headers() -> dict[str, str]:
    return {"Content-Type": NPY_MEDIA_TYPE, "Accept": NPY_MEDIA_TYPE}


def _npy_reply(response: httpx.Response) -> np.ndarray:
    if not response.headers.get("content-type", "").startswith(NPY_MEDIA_TYPE):
        raise ClientError(f"expected an npy reply, got Content-Type {response.headers.get('content-type')!r}")
    return np.array(decode_npy(response.content))  # a writable copy


def _served(response: httpx.Response) -> tuple[str, int]:
    """(model name, version) that computed a reply, from its headers (or its JSON body)."""
    name, version = response.headers.get("x-model-name"), response.headers.get("x-model-version")
    if (name is None or version is None) and response.headers.get("content-type", "").startswith(
        JSON_MEDIA_TYPE
    ):
        body = response.json()
        name, version = body.get("model", name), body.get("version", version)
    if name is None or version is None:
        raise ClientError("the reply does not name the model version that computed it")
    return str(name), int(version)


def _json_body(response: httpx.Response) -> Any:
    try:
        return response.json()
    except ValueError:
        return None


def _detail(response: httpx.Response) -> str:
    body = _json_body(response)
    detail = body.get("detail") if isinstance(body, dict) else None
    if isinstance(detail, list):  # FastAPI's own validation errors
        detail = "; ".join(str(d.get("msg", d)) for d in detail)
    return str(detail) if detail else (response.text[:500] or response.reason_phrase)
