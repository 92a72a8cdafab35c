"""What the client tests share: the real service (HTTP and Zenoh) on a small model repository.

The server, repository and reference computations come from the service tests' helpers, so both
suites exercise one and the same way of running the service. (A module of its own, not conftest:
several test folders have a conftest.py, and `from conftest import` would get whichever loaded last.)
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import httpx

sys.path.insert(0, str(Path(__file__).parents[1] / "service"))

from service_helpers import TOKEN, Server, free_port, running, settings_for

NAMESPACE = "test/clients"


class Service(NamedTuple):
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


__all__ = ["NAMESPACE", "TOKEN", "Service", "start"]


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
