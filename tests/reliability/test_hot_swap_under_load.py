"""Hot-swap under load: 8 clients (HTTP npy, HTTP JSON, Zenoh) while 20 activations and rollbacks run.

Promise: no request fails because of a swap, and each reply names a version that was active at some
moment of its request, and holds exactly that version's rewards (so the label cannot lie).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

from metric.wire import (
    NPY_MEDIA_TYPE,
    decode_attachment,
    decode_frames,
    decode_npy,
    encode_attachment,
    encode_frames,
    encode_npy,
    encode_png,
)
from tests.utils.service import (
    cycle_versions,
    direct_rewards,
    free_port,
    images,
    make_repo,
    possible_versions,
    running,
    settings_for,
    zenoh_peer,
)

CLIENTS = 8
SWAPS = 20


# Either runtime (docs/service.md, "Runtime"): a swap also swaps the ONNX Runtime session, and a
# reload from disk checks its cached export again.
@pytest.mark.parametrize("runtime", ["torch", "onnx"])
def test_swaps_under_load_fail_no_request_and_label_every_reply(tmp_path: Path, runtime: str) -> None:
    repo = make_repo(tmp_path, versions=3)
    zport = free_port()
    settings = settings_for(
        repo,
        keep_versions=2,
        max_delay_ms=1.0,
        zenoh=True,
        zenoh_listen=[f"tcp/127.0.0.1:{zport}"],
        runtime=runtime,
    )
    obs, goal = images(2, seed=30), images(1, seed=31)[0]
    want = {v: direct_rewards(repo, v, obs, goal)[0] for v in (1, 2, 3)}

    with running(settings) as server:
        with server.client() as admin:
            (loaded,) = [v for v in admin.get("/v1/models/reacher").json()["versions"] if v["loaded"]]
            assert loaded["runtime"] == runtime, loaded["runtime_reason"]
            assert admin.put("/v1/goals/target", json={"image": encode_png(goal)}).status_code == 200
        activations: list[tuple[float, float, int]] = [(-1.0, -1.0, 3)]
        replies: list[tuple[float, float, int, np.ndarray]] = []
        failures: list[str] = []
        stop = threading.Event()
        lock = threading.Lock()

        def record(start: float, version: int, rewards: np.ndarray) -> None:
            with lock:
                replies.append((start, time.monotonic(), version, rewards))

        def http_client(json_body: bool) -> None:
            with server.client() as client:
                while not stop.is_set():
                    start = time.monotonic()
                    if json_body:
                        r = client.post(
                            "/v1/reward", json={"images": [encode_png(x) for x in obs], "goal_id": "target"}
                        )
                    else:
                        r = client.post(
                            "/v1/reward",
                            content=encode_npy(np.concatenate([obs, goal[None]])),
                            params={"goal_in_batch": "true"},
                            headers={"Content-Type": NPY_MEDIA_TYPE, "Accept": NPY_MEDIA_TYPE},
                        )
                    if r.status_code != 200:
                        failures.append(f"http {r.status_code} {r.text[:200]}")
                        continue
                    rewards = np.array(r.json()["rewards"]) if json_body else decode_npy(r.content)[:, 0]
                    record(start, int(r.headers["X-Model-Version"]), rewards)

        def zenoh_client() -> None:
            session = zenoh_peer(f"tcp/127.0.0.1:{zport}")
            try:
                payload = encode_frames(obs, goal)
                while not stop.is_set():
                    start = time.monotonic()
                    got = list(
                        session.get(
                            "dpn/reward", payload=payload, attachment=encode_attachment({}), timeout=20
                        )
                    )
                    if len(got) != 1 or got[0].ok is None:
                        failures.append(f"zenoh {[g.err.payload.to_bytes() if g.err else None for g in got]}")
                        continue
                    sample = got[0].ok
                    meta = decode_attachment(sample.attachment.to_bytes())
                    record(start, int(meta["version"]), np.array(decode_frames(sample.payload.to_bytes())[0]))
            finally:
                session.close()

        kinds = [lambda: http_client(False), lambda: http_client(True), zenoh_client]
        threads = [threading.Thread(target=kinds[i % 3]) for i in range(CLIENTS)]
        for t in threads:
            t.start()
        try:
            time.sleep(0.5)  # every client is in its loop (Zenoh routes are up) before the first swap
            # forward and back: every third one reloads from disk
            cycle_versions(server, SWAPS, activations)
        finally:
            stop.set()
            for t in threads:
                t.join(timeout=30)

    assert not failures, failures[:5]
    assert len(replies) >= 4 * CLIENTS, (
        f"only {len(replies)} replies: the load was too light to mean anything"
    )
    seen = {version for _, _, version, _ in replies}
    assert len(seen) >= 2, f"every reply came from {seen}: no swap happened under load"
    for start, end, version, rewards in replies:
        assert version in possible_versions(activations, start, end), (start, end, version, activations)
        np.testing.assert_allclose(rewards, want[version], rtol=1e-4, atol=1e-5)
