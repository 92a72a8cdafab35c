"""Fixtures of the service tests: a small model repository and the real server running on it."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from tests.utils.service import Server, make_repo, running, settings_for


@pytest.fixture(scope="module")
def repo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_repo(tmp_path_factory.mktemp("service"))


@pytest.fixture(scope="module")
def server(repo: Path) -> Iterator[Server]:
    with running(settings_for(repo)) as handle:
        yield handle


@pytest.fixture()
def client(server: Server) -> Iterator[httpx.Client]:
    with server.client() as c:
        yield c
