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


def test_latent_action_size_follows_the_actions_unless_set() -> None:
    # A 7-joint arm's random torques need 7 latent dims to be decoded; 2 would leave 5 at the floor.
    arm = DPN(tiny(), action_dim=7, horizon=1)
    assert arm.config.latent_action_dim == 7
    assert arm.decoder[-1].out_features == 7 and arm.inference[-1].out_features == 14
    assert DPN(tiny(latent_action_dim=3), action_dim=7, horizon=1).config.latent_action_dim == 3
    with pytest.raises(ValueError, match="latent_action_dim >= 1"):
        DPN(tiny(latent_action_dim=-1), action_dim=7, horizon=1)


def test_fixed_alphas_keep_their_init_while_the_rest_learns(reacher: Path) -> None:
    torch.manual_seed(0)
    model = DPN(tiny(learn_alpha=False, alpha_init=0.05), action_dim=2, horizon=1)
    encoder = list(model.encoder.parameters())
    before = [p.detach().clone() for p in encoder]
    model.loss(batch_of(reacher))[0].backward()
    assert model.alphas.grad is None
    torch.optim.Adam(model.parameters(), lr=1e-3).step()
    assert torch.all(model.alphas.detach() == 0.05)
    assert any(not torch.equal(old, new.detach()) for old, new in zip(before, encoder, strict=True))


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


def test_plan_points_keep_k_whole_points_per_segment_and_ignore_the_rest() -> None:
    torch.manual_seed(0)
    model = DPN(tiny(plan_points=3), action_dim=2, horizon=1)
    n_points = model.encoder_config.latent_dim // 2
    weight = model.point_weights(64, torch.device("cpu"))
    assert weight is not None and weight.shape == (64, 2 * n_points)
    assert torch.equal(weight[:, 0::2], weight[:, 1::2])  # x and y of a point go together
    assert torch.equal((weight[:, 0::2] > 0).sum(dim=1), torch.full((64,), 3))
    assert weight.unique().tolist() == pytest.approx([0.0, n_points / 3])
    assert len({tuple(row.tolist()) for row in weight}) > 1  # drawn per segment, not once per batch
    # A dropped point's goal position cannot move the plan; a kept one's does.
    gen = torch.Generator().manual_seed(1)
    x_start, x_goal = (
        torch.randn(64, 2 * n_points, generator=gen),
        torch.randn(64, 2 * n_points, generator=gen),
    )
    state, z0 = torch.randn(64, 4, generator=gen), torch.zeros(64, 1, 2)
    plan = model.plan(x_start, x_goal, z0, create_graph=False, state=state, weight=weight).z
    moved = x_goal + (weight == 0) * 3.0
    assert torch.equal(model.plan(x_start, moved, z0, create_graph=False, state=state, weight=weight).z, plan)
    moved = x_goal + (weight > 0) * 3.0
    assert not torch.allclose(
        model.plan(x_start, moved, z0, create_graph=False, state=state, weight=weight).z, plan
    )
    for k in (0, n_points):
        assert DPN(tiny(plan_points=k), action_dim=2, horizon=1).point_weights(4, torch.device("cpu")) is None
    scheduled = DPN(tiny(plan_points=3, plan_points_from=5), action_dim=2, horizon=1)
    for step, on in ((0, False), (4, False), (5, True), (9, True)):
        scheduled.set_step(step)
        assert (scheduled.point_weights(4, torch.device("cpu")) is not None) == on, step


def test_plan_points_gate_opens_at_the_first_validation_that_learned_every_action() -> None:
    gated = DPN(tiny(plan_points=3, plan_points_from=10, plan_points_gate=0.1), action_dim=2, horizon=1)
    gated.set_step(50)
    assert gated.point_weights(4, torch.device("cpu")) is None and gated.schedule_state() == {}
    learned = {"action_mse_d0_over_floor": 0.05, "action_mse_d1_over_floor": 0.1}
    assert gated.after_validation(5, learned) is None  # before plan_points_from
    assert gated.after_validation(20, {**learned, "action_mse_d1_over_floor": 0.3}) is None  # elbow not yet
    assert gated.point_weights(4, torch.device("cpu")) is None
    assert "plan_points 3" in (gated.after_validation(30, learned) or "")
    assert gated.after_validation(40, learned) is None  # opens once
    gated.set_step(30)
    assert gated.point_weights(4, torch.device("cpu")) is not None
    assert gated.schedule_state() == {"plan_points_start": 30}
    resumed = DPN(tiny(plan_points=3, plan_points_from=10, plan_points_gate=0.1), action_dim=2, horizon=1)
    resumed.load_schedule_state(gated.schedule_state())
    resumed.set_step(29)
    assert resumed.point_weights(4, torch.device("cpu")) is None
    resumed.set_step(30)
    assert resumed.point_weights(4, torch.device("cpu")) is not None
    with pytest.raises(ValueError, match="plan_points"):
        DPN(
            tiny(plan_points=2, encoder=dataclasses.replace(tiny().encoder, head_dim=6)),
            action_dim=2,
            horizon=1,
        )


def test_point_noise_perturbs_training_only(reacher: Path) -> None:
    batch = batch_of(reacher)
    torch.manual_seed(0)
    clean = DPN(tiny(), action_dim=2, horizon=1)
    noisy = DPN(tiny(point_noise=0.1), action_dim=2, horizon=1)
    noisy.load_state_dict(clean.state_dict())
    clean_loss = [float(clean.loss(batch)[0].detach()) for _ in range(2)]
    noisy_loss = [float(noisy.loss(batch)[0].detach()) for _ in range(2)]
    assert clean_loss[0] == clean_loss[1]  # zero start, no plan_points: nothing random without noise
    assert noisy_loss[0] != noisy_loss[1] and clean_loss[0] not in noisy_loss
    assert clean.validate(batch) == noisy.validate(batch)  # validation plans on the clean points
    with pytest.raises(ValueError, match="point_noise"):
        DPN(tiny(point_noise=-0.1), action_dim=2, horizon=1)
    with pytest.raises(ValueError, match="point_noise"):
        DPN(
            tiny(point_noise=0.1, encoder=dataclasses.replace(tiny().encoder, head_dim=6)),
            action_dim=2,
            horizon=1,
        )


PLANNER_CASES = [
    {},  # the tiny preset: relu, residual g, join_state, clipped planner gradients, zero start
    {"mlp_activation": "silu", "plan_init": "posterior", "horizon": 3},
    {"mlp_activation": "tanh", "residual_dynamics": False, "horizon": 2, "planner_grad_clip": 0.0},
    {"join_state": False, "plan_init": "prior", "n_plan_steps": 20},
    # A clip this small binds for some segments and not others (planner gradients start near 0.01).
    {"planner_grad_clip": 0.012, "mlp_activation": "silu", "horizon": 2},
    {"n_plan_steps": 0, "plan_init": "posterior"},
    {"plan_points": 3, "horizon": 2},  # the planner's loss on 3 random points of the goal
]


def two_planners(config: TrainConfig) -> tuple[DPN, DPN]:
    """The same weights twice: `plan`'s explicit gradient, and `plan_autograd` (the definition)."""
    torch.manual_seed(0)
    fast = DPN(config, action_dim=2, horizon=config.horizon)
    reference = DPN(config, action_dim=2, horizon=config.horizon)
    reference.load_state_dict(fast.state_dict())
    reference.autograd_planner = True
    return fast, reference


@pytest.mark.parametrize("changes", PLANNER_CASES)
def test_explicit_planner_gives_the_autograd_planners_loss_and_gradients(
    reacher: Path, changes: dict[str, object]
) -> None:
    config = tiny(**changes)
    batch = batch_of(reacher, horizon=config.horizon)
    results = []
    for model in two_planners(config):
        torch.manual_seed(1)  # the same posterior sample z'(0) for both
        loss, metrics = model.loss(batch)
        loss.backward()
        grads = {name: p.grad for name, p in model.named_parameters()}
        results.append((loss.detach(), metrics, grads, model.validate(batch)))
    (loss, metrics, grads, val), (ref_loss, ref_metrics, ref_grads, ref_val) = results
    torch.testing.assert_close(loss, ref_loss, rtol=1e-5, atol=1e-6)
    assert metrics == pytest.approx(ref_metrics, rel=1e-5, abs=1e-6)
    assert val == pytest.approx(ref_val, rel=1e-5, abs=1e-6)
    assert grads.keys() == ref_grads.keys()
    for name, ref_grad in ref_grads.items():
        grad = grads[name]
        if ref_grad is None:  # e.g. nothing reaches the encoder with n_p = 0
            assert grad is None, name
            continue
        assert grad is not None, name
        torch.testing.assert_close(grad, ref_grad, rtol=1e-5, atol=1e-6, msg=name)


@pytest.mark.parametrize("changes", PLANNER_CASES)
def test_explicit_planner_matches_autograd_in_float64(changes: dict[str, object]) -> None:
    # In float64 rounding is out of the way: every first- and second-order term must agree.
    config = tiny(**changes)
    fast, reference = (m.double() for m in two_planners(config))
    gen = torch.Generator().manual_seed(2)
    b, h, z_dim, x_dim = 8, config.horizon, fast.config.latent_action_dim, config.encoder.latent_dim
    inputs = [torch.randn(*shape, generator=gen, dtype=torch.float64) for shape in ((b, x_dim),) * 2]
    inputs += [
        torch.randn(b, h, z_dim, generator=gen, dtype=torch.float64),
        torch.randn(b, 4, generator=gen, dtype=torch.float64),
    ]
    weights = torch.randn(b, h, z_dim, generator=gen, dtype=torch.float64)
    results = []
    for model in (fast, reference):
        x_start, x_goal, z0, state = (t.clone().requires_grad_(True) for t in inputs)
        torch.manual_seed(3)  # the same points for both when plan_points is set
        weight = model.point_weights(b, x_start.device)
        weight = None if weight is None else weight.double()
        plan = model.plan(x_start, x_goal, z0, create_graph=True, state=state, weight=weight)
        wrt = [x_start, x_goal, z0, state, *model.dynamics.parameters(), model.alphas]
        grads = torch.autograd.grad((plan.z * weights).sum(), wrt, allow_unused=True)
        results.append((plan, grads))
    (plan, grads), (ref_plan, ref_grads) = results
    for got, want in zip((*plan, *grads), (*ref_plan, *ref_grads), strict=True):
        if want is None:
            assert got is None or not got.any()
            continue
        torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-12)
