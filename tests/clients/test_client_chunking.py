"""Batches over the server's max_batch are split by the clients (HTTP and Zenoh) and joined."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from clients.http_client import RewardClient
from clients.results import BadRequest
from clients.zenoh_client import ZenohRewardClient
from tests.utils.clients import TOKEN, ActivateAt, CountingTransport, RunningService, start
from tests.utils.service import MODEL, direct_embeddings, images, make_repo, wait_until

MAX_BATCH = 4


@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RunningService]:
    repo = make_repo(tmp_path_factory.mktemp("chunks"))
    context, endpoint = start(repo, max_batch=MAX_BATCH)
    with context as server:
        yield RunningService(server, repo, endpoint, "test/clients")


@pytest.fixture(scope="module")
def zsmall(small: RunningService) -> Iterator[ZenohRewardClient]:
    client = ZenohRewardClient([small.endpoint], namespace=small.namespace, model=MODEL)
    wait_until(client.ready, "the service's liveliness token")
    yield client
    client.close()


def make_client(small: RunningService, zsmall: ZenohRewardClient, kind: str, **kwargs: Any) -> Any:
    if kind == "zenoh":
        zsmall.limit.max_batch = kwargs.get("max_batch")  # one session for the module: reset what it learned
        return zsmall
    return RewardClient(small.url, model=MODEL, encoding=kind, **kwargs)  # type: ignore[arg-type]


@pytest.mark.parametrize("kind", ["npy", "json", "zenoh"])
def test_a_big_batch_is_split_learning_max_batch_from_the_413(
    small: RunningService, zsmall: ZenohRewardClient, kind: str
) -> None:
    client = make_client(small, zsmall, kind)
    batch, goal = images(11, seed=1), images(1, seed=2)[0]
    result = client.embed(batch)
    assert client.limit.max_batch == MAX_BATCH and result.embeddings.shape == (11, 16)
    np.testing.assert_allclose(result.embeddings, direct_embeddings(small.repo, 2, batch), atol=1e-5)
    whole = client.reward(batch, goal_image=goal)
    one_by_one = np.concatenate([client.reward(batch[i : i + 1], goal_image=goal).rewards for i in range(11)])
    np.testing.assert_allclose(whole.rewards, one_by_one, rtol=1e-5)
    client.put_goal(f"chunk-{kind}", goal)
    by_id = client.reward(batch, goal_id=f"chunk-{kind}")
    np.testing.assert_allclose(by_id.rewards, one_by_one, rtol=1e-5)
    assert len(by_id.distances) == 11 and by_id.version == 2


def test_requests_sent_per_batch(small: RunningService) -> None:
    learned = CountingTransport()
    client = RewardClient(small.url, model=MODEL, transport=learned)
    client.embed(images(10))
    assert learned.counts["/v1/embed"] == 1 + 3  # the refused whole batch, then 4 + 4 + 2
    client.embed(images(10))
    assert learned.counts["/v1/embed"] == 4 + 3  # learned: split at once
    given = CountingTransport()
    RewardClient(small.url, model=MODEL, transport=given, max_batch=3).embed(images(7))
    assert given.counts["/v1/embed"] == 3
    # A 413 that is not about the image count (body over max_body_bytes) is not split.
    huge = images(1, size=320)
    with pytest.raises(BadRequest, match=r"max_body_bytes|takes 32x32"):
        client.embed(huge)


def test_chunks_stay_on_the_version_of_the_first(small: RunningService) -> None:
    transport = CountingTransport()
    client = RewardClient(small.url, model=MODEL, transport=transport, max_batch=MAX_BATCH)
    pinned_later: list[str | None] = []

    def on_request(request: Any) -> None:
        pinned_later.append(request.url.params.get("version"))

    transport.on_request = on_request
    result = client.embed(images(9))
    assert result.version == 2
    assert pinned_later == [None, "2", "2"]  # the first chunk follows the active version; the rest pin it


def test_relabel_default_chunk_against_a_small_max_batch(small: RunningService) -> None:
    from stable_baselines3 import SAC

    from clients.envs import make_vec_env, register_goal
    from clients.relabel import ReplayRelabeler
    from clients.wrappers import ServiceRewardVecEnv

    admin = RewardClient(small.url, model=MODEL, token=TOKEN)
    goal_id = register_goal(admin, "reacher", 5, 32)
    following = ServiceRewardVecEnv(make_vec_env("reacher", 5, 32, 2), admin, goal_id, follow_active=True)
    try:
        sac = SAC("MlpPolicy", following, learning_starts=10_000, buffer_size=100, seed=0)
        relabeler = ReplayRelabeler(following)  # default chunk (256) > the server's max_batch (4)
        sac.learn(16, callback=[ActivateAt(admin, 8, 1), relabeler])
        assert [(r.old_version, r.new_version, r.transitions) for r in relabeler.relabels] == [(2, 1, 8)]
        assert relabeler.frames is not None and sac.replay_buffer is not None
        flat = relabeler.frames[:8].reshape(-1, 32, 32, 3)
        v1 = np.concatenate([admin.reward(f[None], goal_id=goal_id, version=1).rewards for f in flat])
        np.testing.assert_allclose(sac.replay_buffer.rewards[:8], v1.reshape(8, 2), rtol=1e-5)
    finally:
        admin.activate(2)
        following.close()
