"""`RewardClient`: the reward service over HTTP (httpx), with keep-alive, timeouts and retries.

Images go as one npy body (`application/x-npy`, uint8 [N, H, W, 3]) and come back as npy by default;
`encoding="json"` sends base64 PNGs instead, as any other language would. Every call is idempotent
(embed and reward are pure, goal writes are PUTs), so connection errors and 503s are retried with
exponential backoff; each retry is logged, and so is the recovery, which is how a learner's log shows
that it rode out a service restart. What both transports share is in clients/core.py.
"""

from __future__ import annotations

import logging
from typing import Any, Literal
from urllib.parse import quote

import httpx
import numpy as np

from clients.core import ClientCore, RetryPolicy, as_image
from clients.results import (
    UNNAMED_TRANSFORM,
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
from metric.wire import JSON_MEDIA_TYPE, NPY_MEDIA_TYPE, decode_npy, encode_npy, encode_png

Encoding = Literal["npy", "json"]

__all__ = [
    "Encoding",
    "RetryPolicy",
    "RewardClient",
]  # RetryPolicy lives in clients.core; kept importable here


class RewardClient(ClientCore):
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

    log = logging.getLogger("clients.http")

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
        super().__init__(model, version, retry, max_batch)
        self.url = url.rstrip("/")
        self.encoding: Encoding = encoding
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._http = httpx.Client(
            base_url=self.url,
            headers=headers,
            timeout=httpx.Timeout(timeout_s),
            limits=httpx.Limits(max_keepalive_connections=4, keepalive_expiry=30.0),
            transport=transport,
        )

    # ------------------------------------------------------------ inference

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

    def _models_body(self, name: str | None) -> dict[str, Any]:
        path = "/v1/models" if name is None else f"/v1/models/{quote(name, safe='')}"
        body: dict[str, Any] = self._send("GET", path).json()
        return body

    def activate(self, version: int, name: str | None = None) -> ModelInfo:
        """Make `version` active (admin: needs the token). Also how a rollback is done."""
        name = name or self.model or self._default_model()
        return model_info(
            self._send(
                "POST", f"/v1/models/{quote(name, safe='')}/activate", json={"version": version}
            ).json()
        )

    def ready(self) -> bool:
        """Whether /readyz says a model is loaded and warmed (False if unreachable; no retries)."""
        try:
            return self._http.get("/readyz").status_code == 200
        except httpx.TransportError:
            return False

    def metrics_text(self) -> str:
        return self._send("GET", "/metrics").text

    # ------------------------------------------------------------ plumbing

    def _where(self) -> str:
        return f"at {self.url}"

    def _send(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        """One call, retried on connection errors and 503 per the policy; typed errors otherwise."""

        def attempt() -> httpx.Response:
            try:
                response = self._http.request(method, path, **kwargs)
            except httpx.TransportError as exc:
                problem = f"{type(exc).__name__}: {exc}"
                raise Unavailable(f"reward service at {self.url} unreachable ({problem})") from exc
            if response.status_code >= 400:
                raise error_for_status(response.status_code, _detail(response), _json_body(response))
            return response

        return self._retrying(attempt, f"{method} {path}")

    def close(self) -> None:
        self._http.close()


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
