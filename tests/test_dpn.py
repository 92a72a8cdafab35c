"""DPN as in Algorithm 1: learned step sizes, the second-order path through the planner, and learning."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

import sim.collect
from sim.dataset import Dataset, SegmentSampler
from trainer.config import PRESETS, TrainConfig
from trainer.dpn import DPN
from trainer.methods import Batch, build_method, to_batch

SIZE = 32


@pytest.fixture(scope="module")
def reacher(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("data") / "reacher"
    assert (
        sim.collect.main(["--env", "reacher", "--episodes", "40", "--size", str(SIZE), "--out", str(out)])
        == 0
    )
    return out


def tiny(**changes: object) -> TrainConfig:
    """The tiny preset, narrower still: these tests check mechanics, not learning speed."""
    base = PRESETS["tiny"]
    encoder = dataclasses.replace(base.encoder, image_size=SIZE, channels=(8, 8, 8, 8))
    config = dataclasses.replace(base, encoder=encoder, n_plan_steps=5, state_dim=4)
    return dataclasses.replace(config, **changes)  # type: ignore[arg-type]


def batch_of(data: Path, n: int = 16, horizon: int = 1, seed: int = 0) -> Batch:
    episodes = Dataset.open(data).load()
    sampler = SegmentSampler(episodes, np.arange(len(episodes["actions"])), horizon)
    return to_batch(sampler.sample(n, np.random.default_rng(seed)), "cpu")


def test_alphas_receive_gradients_and_change(reacher: Path) -> None:
    torch.manual_seed(0)
    model = DPN(tiny(), action_dim=2, horizon=1)
    before = model.alphas.detach().clone()
    loss, _ = model.loss(batch_of(reacher))
    loss.backward()
    assert model.alphas.grad is not None
    assert torch.all(model.alphas.grad != 0), model.alphas.grad
    torch.optim.Adam(model.parameters(), lr=1e-3).step()
    assert torch.all(model.alphas.detach() != before)


def test_encoder_learns_only_through_the_second_order_path(reacher: Path) -> None:
    # With z'(0) = 0 the images reach the actions only through the planner's gradient steps, so the
    # encoder gets a gradient exactly when those steps are differentiated (create_graph=True).
    torch.manual_seed(0)
    model = DPN(tiny(plan_init="zero"), action_dim=2, horizon=1)
    batch = batch_of(reacher)
    model.loss(batch)[0].backward()
    grads = [p.grad for p in model.encoder.parameters() if p.requires_grad]
    assert all(g is not None for g in grads)
    assert sum(float(g.abs().sum()) for g in grads if g is not None) > 0

    model.zero_grad(set_to_none=True)
    x_start, x_goal = model.encode_pair(batch)
    z0 = torch.zeros(batch.actions.shape[0], 1, model.config.latent_action_dim)
    plan = model.plan(x_start, x_goal, z0, create_graph=False, state=batch.state_start)
    model.action_nll(batch.actions, model.decoder(plan.z)).mean().backward()
    assert all(p.grad is None for p in model.encoder.parameters())


def test_planner_lowers_the_plan_loss(reacher: Path) -> None:
    torch.manual_seed(0)
    model = DPN(tiny(n_plan_steps=10), action_dim=2, horizon=3)
    batch = batch_of(reacher, horizon=3)
    x_start, x_goal = model.encode_pair(batch)
    plan = model.plan(
        x_start.detach(), x_goal.detach(), torch.zeros(16, 3, 2), create_graph=False, state=batch.state_start
    )
    assert plan.z.shape == (16, 3, 2)
    assert float(plan.loss_after) < float(plan.loss_before)


def test_posterior_start_and_kl(reacher: Path) -> None:
    torch.manual_seed(0)
    model = DPN(tiny(plan_init="posterior", log_std_min=-1.0), action_dim=2, horizon=2)
    batch = batch_of(reacher, horizon=2)
    loss, terms = model.loss(batch)
    assert terms["kl"] > 0 and np.isfinite(float(loss.detach()))
    _, log_std = model.posterior(batch.actions)
    assert float(log_std.min().detach()) >= -1.0
    metrics = model.validate(batch)
    assert {"action_mse_d0", "action_mse_d1", "action_mse_noplan_d0", "plan_before", "feature_std"} <= set(
        metrics
    )


def test_loss_falls_on_a_tiny_dataset(reacher: Path) -> None:
    torch.manual_seed(0)
    config = tiny()
    model = build_method("dpn", config, 2, 1)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    batch = batch_of(reacher, n=16)
    first = float(model.loss(batch)[0].detach())
    for _ in range(80):
        loss, _ = model.loss(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    assert float(model.loss(batch)[0].detach()) < first - 0.05


def test_join_state_feeds_the_start_state_to_the_dynamics(reacher: Path) -> None:
    torch.manual_seed(0)
    model = DPN(tiny(join_state=True, state_dim=4), action_dim=2, horizon=1)
    batch = batch_of(reacher)
    x_start, _ = model.encode_pair(batch)
    z = torch.zeros(16, 1, 2)
    moved = batch.state_start + 1.0
    assert not torch.allclose(model.rollout(x_start, z, batch.state_start), model.rollout(x_start, z, moved))
    loss, _ = model.loss(batch)
    loss.backward()
    assert model.dynamics[0].weight.shape[1] == model.encoder_config.latent_dim + 2 + 4
