"""Fixtures of the client tests: the real service (HTTP and Zenoh) on a small model repository.

The server, repository and reference computations come from the service tests' helpers, so both
suites exercise one and the same way of running the service.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any, NamedTuple

import httpx
import pytest

sys.path.insert(0, str(Path(__file__).parents[1] / "service"))

from service_helpers import TOKEN, Server, free_port, make_repo, running, settings_for, wait_until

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


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    repo = make_repo(tmp_path_factory.mktemp("clients"))
    context, endpoint = start(repo)
    with context as server:
        # Load version 1 too (the service starts with only the newest), then make 2 active again.
        for version in (1, 2):
            httpx.post(
                f"{server.url}/v1/models/reacher/activate", json={"version": version}, headers=server.admin()
            )
        yield Service(server, repo, endpoint, NAMESPACE)


@pytest.fixture(scope="module")
def zclient(service: Service) -> Iterator[Any]:
    from clients.zenoh_client import ZenohRewardClient

    client = ZenohRewardClient([service.endpoint], namespace=service.namespace, model="reacher")
    try:
        wait_until(client.ready, "the service's liveliness token")
        yield client
    finally:
        client.close()


__all__ = ["TOKEN", "Service"]
