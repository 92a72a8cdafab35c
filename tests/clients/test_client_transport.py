"""RewardClient (HTTP, npy and JSON) and ZenohRewardClient against the real service."""

from __future__ import annotations

import json
import shutil
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from PIL import Image

from clients.core import ClientCore, RewardSource
from clients.http_client import RetryPolicy, RewardClient
from clients.results import BadRequest, Conflict, NotFound, Unauthorized, Unavailable
from metric.reward import EXPORT_TRANSFORM, HUBER_DELTA, distance, reward_from_distance
from tests.utils.clients import TOKEN, CountingTransport, RunningService, start
from tests.utils.service import MODEL, direct_embeddings, free_port, images, make_repo


def reference(repo: Any, version: int, batch: np.ndarray, goal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    emb = torch.from_numpy(direct_embeddings(repo, version, batch))
    goal_emb = torch.from_numpy(direct_embeddings(repo, version, goal[None]))[0]
    dist = distance(emb, goal_emb, HUBER_DELTA, "sum")
    # The test models are exported with the default transform.
    return reward_from_distance(dist, EXPORT_TRANSFORM).numpy(), dist.numpy()


def clients(service: RunningService, zclient: Any) -> dict[str, Any]:
    return {
        "npy": RewardClient(service.url, model=MODEL),
        "json": RewardClient(service.url, model=MODEL, encoding="json"),
        "zenoh": zclient,
    }


@pytest.mark.parametrize("transport", ["npy", "json", "zenoh"])
def test_both_transports_are_reward_sources_on_one_core(
    service: RunningService, zclient: Any, transport: str
) -> None:
    from clients.zenoh_client import ZenohRewardClient

    client = clients(service, zclient)[transport]
    assert isinstance(client, RewardSource) and isinstance(client, ClientCore)
    # One implementation of the logic both share: only the requests differ by transport.
    for shared in ("embed", "reward", "models", "model_info", "active_version", "pin", "unpin"):
        assert (
            getattr(RewardClient, shared) is getattr(ZenohRewardClient, shared) is getattr(ClientCore, shared)
        )
    active = client.active_version()
    assert client.pin() == active and client.version == active
    client.pin(1)
    assert client.embed(images(1)).version == 1
    client.unpin()
    assert client.version is None and client.embed(images(1)).version == active


@pytest.mark.parametrize("transport", ["npy", "json", "zenoh"])
def test_embed_and_reward_match_a_local_computation(
    service: RunningService, zclient: Any, transport: str
) -> None:
    client = clients(service, zclient)[transport]
    batch, goal = images(5, seed=1), images(1, seed=2)[0]
    active = client.active_version()

    embedded = client.embed(batch)
    assert (embedded.model, embedded.version) == (MODEL, active)
    np.testing.assert_allclose(embedded.embeddings, direct_embeddings(service.repo, active, batch), atol=1e-5)

    want_rewards, want_dist = reference(service.repo, active, batch, goal)
    by_image = client.reward(batch, goal_image=goal)
    np.testing.assert_allclose(by_image.rewards, want_rewards, rtol=1e-4)
    np.testing.assert_allclose(by_image.distances, want_dist, rtol=1e-4, atol=1e-6)
    # The paper's reward, asked for over the same transport, from the same distances.
    paper = client.reward(batch, goal_image=goal, reward_transform="paper")
    assert (by_image.transform, paper.transform) == ("neg-distance", "paper")
    np.testing.assert_allclose(paper.rewards, -np.exp(want_dist), rtol=1e-4)

    client.put_goal(f"goal-{transport}", goal)
    by_id = client.reward(batch, goal_id=f"goal-{transport}")
    np.testing.assert_allclose(by_id.rewards, want_rewards, rtol=1e-4)
    assert by_id.version == active

    # A pinned older version computes with that version's weights.
    pinned = client.reward(batch, goal_image=goal, version=1)
    assert pinned.version == 1
    np.testing.assert_allclose(pinned.rewards, reference(service.repo, 1, batch, goal)[0], rtol=1e-4)


@pytest.mark.parametrize("transport", ["npy", "json", "zenoh"])
def test_errors_are_typed_and_carry_the_service_message(
    service: RunningService, zclient: Any, transport: str
) -> None:
    client = clients(service, zclient)[transport]
    with pytest.raises(NotFound, match="unknown goal_id 'no-such-goal'"):
        client.reward(images(2), goal_id="no-such-goal")
    with pytest.raises(BadRequest, match=r"64x64 but model 'reacher'.*takes 32x32"):
        client.embed(images(2, size=64))
    with pytest.raises((Conflict, NotFound), match="99"):
        client.embed(images(1), version=99)
    # Checked before sending: the same words the service would use.
    with pytest.raises(BadRequest, match="must be uint8"):
        client.embed(np.zeros((1, 32, 32, 3), np.float32))


def test_goals_are_shared_between_zenoh_and_http(service: RunningService, zclient: Any) -> None:
    http = RewardClient(service.url, model=MODEL)
    batch, goal, other = images(3, seed=5), images(1, seed=6)[0], images(1, seed=7)[0]
    active = zclient.active_version()
    info = zclient.put_goal("from-zenoh", goal)
    assert (info.goal_id, info.height, info.width) == ("from-zenoh", 32, 32)
    np.testing.assert_allclose(
        http.reward(batch, goal_id="from-zenoh").rewards,
        reference(service.repo, active, batch, goal)[0],
        rtol=1e-4,
    )
    np.testing.assert_array_equal(http.goal_image("from-zenoh"), goal)
    http.put_goal("from-http", other)
    np.testing.assert_array_equal(zclient.goal_image("from-http"), other)
    assert {"from-zenoh", "from-http"} <= {g.goal_id for g in zclient.goals()}
    np.testing.assert_allclose(
        zclient.reward(batch, goal_id="from-http").rewards,
        reference(service.repo, active, batch, other)[0],
        rtol=1e-4,
    )
    assert zclient.delete_goal("from-zenoh").goal_id == "from-zenoh"
    with pytest.raises(NotFound, match="from-zenoh"):
        http.reward(batch, goal_id="from-zenoh")
    with pytest.raises(NotFound, match="unknown goal_id"):
        zclient.delete_goal("from-zenoh")
    with pytest.raises(BadRequest, match="invalid"):
        zclient.put_goal("bad id!", goal)
    # Ids are one path segment: "?" or "#" in one must not write, read or delete another goal.
    for bad in ("from-http?v=2", "from-http#1", "a/b"):
        with pytest.raises(BadRequest if "/" not in bad else NotFound):
            http.put_goal(bad, goal)
        with pytest.raises((BadRequest, NotFound)):
            http.delete_goal(bad)
    np.testing.assert_array_equal(http.goal_image("from-http"), other)
    http.close()


def test_admin_calls_need_the_token(service: RunningService) -> None:
    with RewardClient(service.url, model=MODEL) as anonymous, pytest.raises(Unauthorized, match="Bearer"):
        anonymous.activate(1)
    with RewardClient(service.url, model=MODEL, token=TOKEN) as admin:
        active = admin.active_version()
        assert admin.activate(active).active == active


def test_models_list_versions_with_manifests(service: RunningService, zclient: Any) -> None:
    for client in (RewardClient(service.url), zclient):
        (info,) = client.models()
        assert info.name == MODEL
        assert {v.version for v in info.versions} == {1, 2}
        assert info.active is not None
        active = info.version(info.active)
        assert active is not None and active.manifest is not None
        assert active.manifest["input"]["image_size"] == 32


def test_pinning_keeps_the_version_across_an_activation(tmp_path: Any) -> None:
    context, _ = start(make_repo(tmp_path), zenoh=False)
    with context as server, RewardClient(server.url, model=MODEL, token=TOKEN) as client:
        assert client.pin() == 2
        client.activate(1)
        assert client.embed(images(1)).version == 2  # pinned
        client.unpin()
        assert client.embed(images(1)).version == 1  # follows the active one


def test_retries_until_the_server_comes_up(tmp_path: Any, caplog: pytest.LogCaptureFixture) -> None:
    repo = make_repo(tmp_path)
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    # Bounded: with few attempts a dead port fails fast, as Unavailable.
    started = time.monotonic()
    with pytest.raises(Unavailable, match="unreachable"):
        RewardClient(url, retry=RetryPolicy(attempts=3, backoff_s=0.05)).embed(images(1))
    assert time.monotonic() - started < 5

    up, done = threading.Event(), threading.Event()

    def serve_later() -> None:
        time.sleep(1.0)
        context, _ = start(repo, zenoh=False, port=port)
        with context:
            up.set()
            done.wait(timeout=30)

    thread = threading.Thread(target=serve_later, daemon=True)
    thread.start()
    transport = CountingTransport()
    client = RewardClient(
        url, model=MODEL, retry=RetryPolicy(deadline_s=20, max_backoff_s=0.5), transport=transport
    )
    with caplog.at_level("WARNING", logger="clients.http"):
        result = client.embed(images(2))
    assert up.is_set() and result.embeddings.shape == (2, 16)
    assert transport.counts["/v1/embed"] >= 2  # it failed at least once before succeeding
    assert any("is back after" in r.getMessage() for r in caplog.records)
    done.set()
    thread.join(timeout=15)


@pytest.mark.skipif(shutil.which("node") is None, reason="node is not installed")
def test_node_example_registers_a_goal_and_gets_rewards(service: RunningService, tmp_path: Any) -> None:
    batch = images(3, seed=4)
    paths = []
    for i, image in enumerate(batch):
        paths.append(tmp_path / f"{i}.png")
        Image.fromarray(image).save(paths[-1])
    script = Path(__file__).parents[2] / "clients" / "js" / "reward_client.mjs"
    done = subprocess.run(
        ["node", str(script), service.url, MODEL, *map(str, paths)],
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    reply = json.loads(done.stdout)
    want, _ = reference(service.repo, reply["version"], batch[1:], batch[0])
    np.testing.assert_allclose(reply["rewards"], want, rtol=1e-4)
