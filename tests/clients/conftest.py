"""Fixtures of the client tests: the real service (HTTP and Zenoh) on a small model repository."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import httpx
import pytest

from tests.utils.clients import NAMESPACE, RunningService, start
from tests.utils.service import make_repo, wait_until


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RunningService]:
    repo = make_repo(tmp_path_factory.mktemp("clients"))
    context, endpoint = start(repo)
    with context as server:
        # Load version 1 too (the service starts with only the newest), then make 2 active again.
        for version in (1, 2):
            httpx.post(
                f"{server.url}/v1/models/reacher/activate", json={"version": version}, headers=server.admin()
            )
        yield RunningService(server, repo, endpoint, NAMESPACE)


@pytest.fixture(scope="module")
def zclient(service: RunningService) -> Iterator[Any]:
    from clients.zenoh_client import ZenohRewardClient

    client = ZenohRewardClient([service.endpoint], namespace=service.namespace, model="reacher")
    try:
        wait_until(client.ready, "the service's liveliness token")
        yield client
    finally:
        client.close()
