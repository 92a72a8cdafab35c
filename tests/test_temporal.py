"""The temporal distance: its goals, that it learns step counts past an episode's length, and that the
service serves what it trained.

One `dpn train --method temporal` run on a toy chain (a dot on a line of N cells, moved one cell
left or right per step, in episodes shorter than the line) is shared by the tests. The cells are
spaced unevenly, so a metric of the dot's position ranks step counts imperfectly.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from scipy.stats import spearmanr

from metric.checkpoint import load_version, read_manifest, version_path
from metric.reward import distance
from metric.wire import encode_png
from sim.dataset import Dataset, DatasetWriter, write_shard
from tests.utils.service import running, settings_for
from trainer.config import PRESETS
from trainer.methods import MethodUnavailable, to_batch
from trainer.run_state import STATE_TENSORS
from trainer.temporal import GoalSampler, TemporalDistance
from trainer.train import main, parse_config

SIZE, CELLS, LENGTH = 16, 12, 5
# Cell k sits at 0.3 u + 0.7 u^2 (u = k / (CELLS - 1)): steps widen along the line.
_U = np.arange(CELLS) / (CELLS - 1)
POS = -0.8 + 1.6 * (0.3 * _U + 0.7 * _U**2)


def frames(cells: np.ndarray) -> np.ndarray:
    grid = np.linspace(-1, 1, SIZE)
    gx = np.exp(-((grid - POS[cells][..., None]) ** 2) / 0.02)[..., None, :]
    gy = np.exp(-(grid**2) / 0.02)[:, None]
    blob = (255 * gx * gy).astype(np.uint8)
    return np.stack([blob, blob // 2, 255 - blob], axis=-1)


def chain(episodes: int = 200, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    cells = np.empty((episodes, LENGTH + 1), np.int64)
    cells[:, 0] = rng.integers(CELLS, size=episodes)
    actions = rng.choice([-1.0, 1.0], (episodes, LENGTH, 1)).astype(np.float32)
    for t in range(LENGTH):
        cells[:, t + 1] = np.clip(cells[:, t] + actions[:, t, 0].astype(np.int64), 0, CELLS - 1)
    states = cells[..., None].astype(np.float32)
    return {
        "images": frames(cells),
        "actions": actions,
        "states": states,
        "true_pos": states[..., None].repeat(2, -1),
    }


def step_rank(encoder: torch.nn.Module, delta: float, far_only: bool = False) -> float:
    """Spearman between d(cell i, cell j) and the steps |i - j| over all pairs (or those beyond an episode)."""
    i, j = np.triu_indices(CELLS, 1)
    keep = (j - i > LENGTH) if far_only else np.ones(len(i), bool)
    with torch.no_grad():
        emb = encoder(torch.from_numpy(frames(np.arange(CELLS))))
    d = distance(emb[i[keep]], emb[j[keep]], delta).numpy()
    return float(spearmanr(d, (j - i)[keep])[0])


FLAGS = [
    "--method",
    "temporal",
    "--preset",
    "tiny",
    "--encoder.channels",
    "8",
    "8",
    "--encoder.strides",
    "2",
    "1",
]


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    before = torch.get_num_threads()
    torch.set_num_threads(1)  # two threads oversubscribe the shared cores
    root = tmp_path_factory.mktemp("temporal")
    with DatasetWriter(root / "chain") as writer:
        writer.add(write_shard(writer.staging, 0, chain()))
        writer.commit({"env": "toy-chain", "length": LENGTH, "image_size": SIZE})
    argv = [*FLAGS, "--data", str(root / "chain"), "--repo", str(root / "models"), "--out", str(root / "run")]
    assert main(argv) == 0
    yield {"root": root, "argv": argv, "version": version_path(root / "models", "temporal", 1)}
    torch.set_num_threads(before)


def test_goals_are_later_frames_of_the_episode_or_random_frames() -> None:
    n = 50
    episodes = chain(episodes=n)
    # Stamp each frame with its (episode, step), so every sampled frame says where it came from.
    episodes["images"][:, :, 0, 0, 0] = np.arange(n)[:, None]
    episodes["images"][:, :, 0, 0, 1] = np.arange(LENGTH + 1)[None, :]
    seg = GoalSampler(episodes, np.arange(10, n), future_fraction=0.5).sample(400, np.random.default_rng(0))
    where = {k: getattr(seg, k)[:, 0, 0, :2].astype(np.int64) for k in ("obs_start", "obs_end", "goal")}
    ep, t = where["obs_start"].T
    assert np.array_equal(where["obs_end"], np.stack([ep, t + 1], 1)) and ep.min() >= 10
    future = seg.goal_steps > 0
    assert 0.35 < future.mean() < 0.65 and set(np.unique(seg.goal_steps[~future])) == {-1}
    goal_ep, goal_t = where["goal"].T
    assert np.array_equal(goal_ep[future], ep[future])
    assert np.array_equal(goal_t[future] - t[future], seg.goal_steps[future])
    assert goal_t[future].max() <= LENGTH and goal_ep.min() >= 10  # random goals: training episodes only
    assert len(np.unique(goal_ep[~future])) > 20 and seg.actions.shape == (400, 1, 1)


def test_training_fits_held_out_td_targets(trained: dict[str, Any]) -> None:
    """The validation TD loss under one fixed set of targets falls from the untrained encoder's to the trained one's.

    The logged TD loss itself need not fall: its targets -1 + gamma V_bar grow with the distances.
    """
    config = parse_config(trained["argv"])
    episodes = Dataset.open(config.data or "").load()
    config = dataclasses.replace(config, encoder=dataclasses.replace(config.encoder, image_size=SIZE))
    torch.manual_seed(config.seed)
    untrained = TemporalDistance(config, 1, 1)
    fitted = TemporalDistance(config, 1, 1)
    state = load_file(str(trained["root"] / "run" / STATE_TENSORS))
    fitted.load_state_dict({k[len("model.") :]: v for k, v in state.items() if k.startswith("model.")})
    untrained.target.load_state_dict(fitted.target.state_dict())  # the same targets for both
    held_out = chain(episodes=100, seed=1)
    batch = to_batch(
        GoalSampler(held_out, np.arange(100), 0.625).sample(512, np.random.default_rng(0)), "cpu"
    )
    before, after = untrained.validate(batch)["loss"], fitted.validate(batch)["loss"]
    assert after < 0.5 * before, (before, after)
    assert len(episodes["actions"]) == 200


def test_distances_rank_by_step_count_past_the_episode_length(trained: dict[str, Any]) -> None:
    model = load_version(trained["version"])
    delta = read_manifest(trained["version"]).huber_delta
    torch.manual_seed(0)
    config = parse_config(trained["argv"])
    untrained = TemporalDistance(
        dataclasses.replace(config, encoder=dataclasses.replace(config.encoder, image_size=SIZE)), 1, 1
    )
    trained_all, trained_far = step_rank(model.encoder, delta), step_rank(model.encoder, delta, far_only=True)
    untrained_all = step_rank(untrained.encoder, delta)
    assert trained_all > 0.9 and trained_all > untrained_all + 0.1, (trained_all, untrained_all)
    assert trained_far > 0.5, trained_far  # pairs no episode spans: learned by TD stitching alone


def test_export_round_trips_through_the_service(trained: dict[str, Any]) -> None:
    repo = trained["root"] / "models"
    manifest = read_manifest(trained["version"])
    assert manifest.method == "temporal" and manifest.training_config["method"] == "temporal"
    assert manifest.dataset_fingerprint == Dataset.open(trained["root"] / "chain").fingerprint
    obs, goal = frames(np.arange(CELLS)), frames(np.array([0]))[0]
    encoder = load_version(trained["version"]).encoder
    with torch.no_grad():
        emb = encoder(torch.from_numpy(frames(np.arange(CELLS))))
    want = distance(emb, emb[0], manifest.huber_delta, manifest.reward_reduction).numpy()
    with running(settings_for(repo)) as server, server.client() as client:
        r = client.post(
            "/v1/reward",
            json={
                "model": "temporal",
                "images": [encode_png(o) for o in obs],
                "goal_image": encode_png(goal),
            },
        )
        assert r.status_code == 200, r.text
        body = r.json()
    np.testing.assert_allclose(body["distances"], want, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(body["rewards"], -want, rtol=1e-4, atol=1e-5)
    assert spearmanr(body["distances"], np.arange(CELLS))[0] > 0.9


def test_tiny_and_cpu_presets_build_it() -> None:
    for preset, steps in (("tiny", 1500), ("cpu", 4000)):
        config = parse_config(["--method", "temporal", "--preset", preset])
        assert config.steps == steps and config.grad_clip == 0.0 and config.point_motion_power == 0.0
        method = TemporalDistance(config, 2, 1)
        assert method.encoder_config.head_dim == config.temporal_head_dim
        assert not any(p.requires_grad for p in method.target.parameters())
    assert PRESETS["tiny"].horizon == 1
    for bad in (["--temporal-expectile", "1.0"], ["--temporal-future-goals", "1.5"], ["--horizon", "2"]):
        config = parse_config(["--method", "temporal", *bad])
        with pytest.raises(MethodUnavailable):
            TemporalDistance(config, 2, config.horizon)
