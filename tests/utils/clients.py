"""What the client tests share: the real service (HTTP and Zenoh) on a small model repository.

The server, repository and reference computations come from tests.utils.service, so the service and
the client tests exercise one and the same way of running the service.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import httpx
from stable_baselines3.common.callbacks import BaseCallback

from clients.http_client import RewardClient
from tests.utils.service import TOKEN, Server, free_port, running, settings_for

NAMESPACE = "test/clients"


class RunningService(NamedTuple):
    """A service started for the client tests: its server, repository and Zenoh endpoint."""

    server: Server
    repo: Path
    endpoint: str  # the service's Zenoh listen endpoint
    namespace: str

    @property
    def url(self) -> str:
        return self.server.url


def start(repo: Path, **overrides: Any) -> Any:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    values: dict[str, Any] = {"zenoh": True, "zenoh_listen": [endpoint], "namespace": NAMESPACE}
    values.update(overrides)
    return running(settings_for(repo, **values)), endpoint


__all__ = ["NAMESPACE", "TOKEN", "ActivateAt", "CountingTransport", "RunningService", "start"]


class CountingTransport(httpx.HTTPTransport):
    """An httpx transport that counts the requests it sends by path (and calls `on_request`)."""

    def __init__(self, on_request: Callable[[httpx.Request], None] | None = None, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.counts: dict[str, int] = {}
        self.on_request = on_request

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        self.counts[request.url.path] = self.counts.get(request.url.path, 0) + 1
        if self.on_request is not None:
            self.on_request(request)
        return super().handle_request(request)


class ActivateAt(BaseCallback):
    """Makes `version` active on the service once the learner has taken `at` env steps."""

    def __init__(self, client: RewardClient, at: int, version: int) -> None:
        super().__init__()
        self.client, self.at, self.version = client, at, version

    def _on_step(self) -> bool:
        if self.num_timesteps == self.at:
            self.client.activate(self.version)
        return True
