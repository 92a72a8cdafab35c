"""Every forward pass runs on the batcher's thread once torch has more than one intra-op thread.

OpenMP gives each thread that starts a parallel region a team of its own; past one team per core,
libgomp stops spinning between regions and every pass waits for its workers to wake (Batcher.run).
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from metric.wire import FRAME_MEDIA_TYPE, encode_frames
from service.batcher import Batcher
from service.telemetry import Metrics
from tests.utils.service import MODEL, add_version, images, make_repo, pngs, wait_until, zenoh_service


@pytest.fixture()
def forward_threads() -> Iterator[list[str]]:
    """The name of the thread each encoder forward ran on (a global module hook: nothing replaced).

    The ONNX export's trace (service/runtime.py, in the loading thread) is not counted: it runs the
    forward on fake tensors, which compute nothing and start no OpenMP team."""
    names: list[str] = []

    def record(module: torch.nn.Module, args: object) -> None:
        if type(module).__name__ == "ConvSoftArgmaxEncoder" and not torch.compiler.is_exporting():
            names.append(threading.current_thread().name)

    handle = torch.nn.modules.module.register_module_forward_pre_hook(record)
    threads = torch.get_num_threads()
    try:
        yield names
    finally:
        handle.remove()
        torch.set_num_threads(threads)  # the service's setting is process-wide


def test_loads_goals_and_every_transport_run_on_the_batcher_thread(
    tmp_path: Path, forward_threads: list[str]
) -> None:
    repo = make_repo(tmp_path, versions=1)
    service = zenoh_service(repo, "test/thread", torch_threads=2, poll_interval_s=0.05)
    with service as (server, session, _), server.client() as client:
        assert client.put("/v1/goals/g", json={"image": pngs(images(1))[0]}).status_code == 200
        assert client.post("/v1/embed", json={"images": pngs(images(2))}).status_code == 200
        body = {"images": pngs(images(2)), "goal_id": "g"}
        assert client.post("/v1/reward", json=body).status_code == 200
        # A lone Zenoh query: with one torch thread its worker would run the pass inline.
        (reply,) = list(
            session.get("test/thread/embed", payload=encode_frames(images(1)), encoding=FRAME_MEDIA_TYPE)
        )
        assert reply.ok is not None
        add_version(repo, seed=3)  # the poller loads it: warm-up, goal embedding
        wait_until(lambda: client.get("/readyz").json()["active"] == {MODEL: 2}, "version 2")
        r = client.post(f"/v1/models/{MODEL}/activate", json={"version": 1}, headers=server.admin())
        assert r.status_code == 200
    assert forward_threads and set(forward_threads) == {"dpn-batcher"}, sorted(set(forward_threads))


def test_run_executes_on_the_worker_and_hands_back_results_and_errors() -> None:
    batcher = Batcher(max_batch=4, max_delay_ms=1.0, metrics=Metrics())
    assert (
        batcher.run(lambda: threading.current_thread().name) == threading.current_thread().name
    )  # not started
    batcher.start()
    try:
        assert batcher.run(lambda: threading.current_thread().name) == "dpn-batcher"
        with pytest.raises(ZeroDivisionError):
            batcher.run(lambda: 1 // 0)
        assert batcher.run(lambda: 7) == 7  # the worker survived the error
    finally:
        batcher.stop()
