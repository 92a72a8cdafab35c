"""What every test session shares: the runtime and the ONNX cache of every service a test starts."""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest


@pytest.fixture(scope="session", autouse=True)
def service_runtime(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    # `dpn serve --runtime auto` (the default) exports, checks and times each version it loads, seconds
    # per version: every in-process service and `dpn serve` subprocess of the suite would pay it. The
    # tests of the runtimes (tests/service/test_runtime.py, the hot-swap and pinning suites) ask for
    # theirs by name; the rest serve torch, and no export lands in the user's ~/.cache.
    saved = {k: os.environ.get(k) for k in ("DPN_RUNTIME", "DPN_ONNX_CACHE")}
    os.environ.setdefault("DPN_RUNTIME", "torch")
    os.environ["DPN_ONNX_CACHE"] = str(tmp_path_factory.mktemp("onnx-cache"))
    yield
    for key, value in saved.items():
        if value is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = value
