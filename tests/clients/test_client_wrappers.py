"""The reward wrappers against the real service: one request per vector step, terminal frames,
pinning, follow-active relabelling of SAC's replay buffer, and riding out a service restart."""

from __future__ import annotations

import re
import threading
import time
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import SAC

from clients.envs import make_vec_env, register_goal
from clients.http_client import RetryPolicy, RewardClient
from clients.relabel import ReplayRelabeler
from clients.wrappers import ServiceReward, ServiceRewardVecEnv
from metric.reward import RewardTransform
from tests.utils.clients import TOKEN, ActivateAt, CountingTransport, RunningService, start
from tests.utils.service import MODEL, free_port, make_repo

TASK = 5


def served_rewards(metrics: str) -> int:
    """dpn_requests_total over HTTP /reward answered 200, from the service's /metrics."""
    pattern = re.compile(
        r'^dpn_requests_total\{(?=[^}]*transport="http")(?=[^}]*reward)(?=[^}]*status="200")[^}]*\} (\S+)$'
    )
    return int(sum(float(m.group(1)) for line in metrics.splitlines() if (m := pattern.match(line))))


def test_one_batched_request_per_vector_step_with_terminal_frames(service: RunningService) -> None:
    transport = CountingTransport()
    client = RewardClient(service.url, model=MODEL, transport=transport)
    goal_id = register_goal(client, "reacher", TASK, 32)
    venv = ServiceRewardVecEnv(make_vec_env("reacher", TASK, 32, 3), client, goal_id)
    venv.seed(11)
    venv.reset()
    before, served_before = dict(transport.counts), served_rewards(client.metrics_text())
    actions = np.random.default_rng(1).uniform(-1, 1, (52, 3, 2)).astype(np.float32)
    steps = [venv.step(a) for a in actions]
    assert transport.counts["/v1/reward"] - before.get("/v1/reward", 0) == 52
    assert served_rewards(client.metrics_text()) - served_before == 52  # the service saw the same
    for _, rewards, _, infos in steps:
        assert rewards.shape == (3,) and rewards.dtype == np.float32
        for info in infos:
            assert {"env_reward", "goal_distance", "model_version", "dpn_distance"} <= set(info)
            assert "image" not in info
            assert info["env_reward"] == pytest.approx(-info["goal_distance"])

    # Step 50 ends every episode (time limit); its reward must be that of the terminal frame,
    # not of the reset state: replay env 0 without autoreset and render its 50th state.
    _, rewards, dones, infos = steps[49]
    assert dones.all() and all("terminal_observation" in i for i in infos)
    env = gym.make("dpn/Reacher-v0", task=TASK, image_size=32, max_episode_steps=100)
    env.reset(seed=11)
    for a in actions[:50, 0]:
        obs, *_ = env.step(a)
    np.testing.assert_allclose(obs, infos[0]["terminal_observation"], atol=1e-6)
    terminal_reward = client.reward(np.asarray(env.render())[None], goal_id=goal_id).rewards[0]
    assert rewards[0] == pytest.approx(terminal_reward, rel=1e-5)
    venv.close()


def test_gymnasium_wrapper_rewards_its_frame(service: RunningService) -> None:
    client = RewardClient(service.url, model=MODEL)
    goal_id = register_goal(client, "reacher", TASK, 32)
    env = ServiceReward(gym.make("dpn/Reacher-v0", task=TASK, image_size=32), client, goal_id)
    env.reset(seed=3)
    _, reward, _, _, info = env.step(np.array([0.5, -0.5], np.float32))
    assert reward == pytest.approx(
        client.reward(np.asarray(env.render())[None], goal_id=goal_id).rewards[0], rel=1e-5
    )
    assert info["model_version"] == 2 and info["env_reward"] == pytest.approx(-info["goal_distance"])
    assert info["service_reward"] == reward
    env.close()

    # The models here are exported with the default transform: the wrapper's reward is -distance as
    # served; transform="paper" asks the service for -exp(distance) instead.
    paper = ServiceReward(
        gym.make("dpn/Reacher-v0", task=TASK, image_size=32), client, goal_id, transform="paper"
    )
    paper.reset(seed=3)
    _, reward, _, _, info = paper.step(np.array([0.5, -0.5], np.float32))
    served = client.reward(np.asarray(paper.render())[None], goal_id=goal_id)
    assert served.transform == "neg-distance" and served.rewards[0] == -served.distances[0]
    assert reward == pytest.approx(-np.exp(served.distances[0]), rel=1e-5)
    assert info["service_reward"] == reward and info["dpn_distance"] == pytest.approx(served.distances[0])
    paper.close()
    with pytest.raises(ValueError, match="reward transform must be one of neg-distance, paper or None"):
        ServiceReward(paper.env, client, goal_id, transform="exp")  # type: ignore[arg-type]


@pytest.mark.parametrize("transform", [None, "paper"])
def test_pinned_by_default_and_follow_active_relabels_the_replay_buffer(
    service: RunningService, transform: RewardTransform | None
) -> None:
    admin = RewardClient(service.url, model=MODEL, token=TOKEN)
    goal_id = register_goal(admin, "reacher", TASK, 32)
    assert admin.active_version() == 2
    pinned = ServiceRewardVecEnv(make_vec_env("reacher", TASK, 32, 2), admin, goal_id)
    following = ServiceRewardVecEnv(
        make_vec_env("reacher", TASK, 32, 2), admin, goal_id, follow_active=True, transform=transform
    )
    try:
        # Collect only (no updates): the test is about what lands in the buffer.
        sac = SAC("MlpPolicy", following, learning_starts=10_000, buffer_size=200, seed=0)
        relabeler = ReplayRelabeler(following, chunk=16)  # the test server's max_batch
        pinned.reset()
        sac.learn(40, callback=[ActivateAt(admin, 20, 1), relabeler])  # 20 vector steps of 2 envs
        for _ in range(3):
            pinned.step(np.zeros((2, 2), np.float32))
        assert pinned.version_log == [2, 2, 2]  # the pin held although version 1 is active now

        log = following.version_log
        assert log[:10] == [2] * 10 and log[10:] == [1] * 10
        assert [(r.old_version, r.new_version, r.transitions) for r in relabeler.relabels] == [(2, 1, 20)]
        # Every stored reward is version 1's reward of the stored frame: the buffer holds one metric,
        # and relabelling applied the wrapper's transform (None: as served, -distance; paper: -exp).
        buffer, frames = sac.replay_buffer, relabeler.frames
        assert buffer is not None and frames is not None and buffer.pos == 20
        flat = frames[:20].reshape(-1, 32, 32, 3)
        v1, v2 = (
            [admin.reward(flat[i : i + 16], goal_id=goal_id, version=v) for i in (0, 16, 32)] for v in (1, 2)
        )
        distances1, distances2 = (np.concatenate([r.distances for r in v]) for v in (v1, v2))
        paper1 = -np.exp(distances1)
        want, other = (paper1, -distances1) if transform == "paper" else (-distances1, paper1)
        np.testing.assert_allclose(buffer.rewards[:20], want.reshape(20, 2), rtol=1e-5)
        assert not np.allclose(buffer.rewards[:20], other.reshape(20, 2), rtol=1e-3)
        assert not np.allclose(distances1, distances2, rtol=1e-3)
    finally:
        admin.activate(2)
        pinned.close()
        following.close()


def test_wrapper_rides_out_a_service_restart(tmp_path: Any, caplog: pytest.LogCaptureFixture) -> None:
    repo, port = make_repo(tmp_path), free_port()
    context, _ = start(repo, zenoh=False, port=port)
    client = RewardClient(
        f"http://127.0.0.1:{port}", model=MODEL, retry=RetryPolicy(deadline_s=30, max_backoff_s=0.3)
    )
    with context:
        goal_id = register_goal(client, "reacher", TASK, 32)
        venv = ServiceRewardVecEnv(make_vec_env("reacher", TASK, 32, 2), client, goal_id)
        venv.reset()
        venv.step(np.zeros((2, 2), np.float32))
    restarted, done = threading.Event(), threading.Event()

    def restart() -> None:
        time.sleep(1.0)
        again, _ = start(repo, zenoh=False, port=port)  # same repository and goal database
        with again:
            restarted.set()
            done.wait(30)

    thread = threading.Thread(target=restart, daemon=True)
    thread.start()
    with caplog.at_level("WARNING", logger="clients.http"):
        _, rewards, _, infos = venv.step(np.zeros((2, 2), np.float32))
    # The step could only return from the new server; the thread notes it up once its readiness
    # poll sees it, which can come a moment after this step's retry got through.
    assert restarted.wait(10) and rewards.shape == (2,) and infos[0]["model_version"] == 2
    messages = [r.getMessage() for r in caplog.records]
    assert any("retry" in m for m in messages) and any("is back after" in m for m in messages)
    done.set()
    thread.join(15)
    venv.close()
