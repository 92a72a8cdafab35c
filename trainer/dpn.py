"""Distributional Planning Networks (Yu et al., 2019), Algorithm 1.

    x_t = f(o_t), x_g = f(o_{t+T})                         encoder (metric.encoder)
    z ~ q(z_t | a_t) = N(mu(a_t), sigma(a_t))              inference net, per step
    z'^(0) = z;  z'^(i+1) = z'^(i) - alpha_i dL_plan/dz'   gradient-descent planner, learned alpha_i
    L_plan = Huber(x_hat_{t+T}(z'), x_g),  x_hat_{j+1} = g(x_hat_j, z'_j)
    a_hat = h(z'^(n_p)),  p(a | o_t, o_{t+T}) = N(a_hat, s^2 I)
    L_DPN = -log p(a | o_t, o_{t+T}) + beta KL(q || N(0, I))

The outer loss differentiates through the planner's own gradient steps (create_graph=True), which is
what makes the encoder's latent distance a metric that planning can follow. See docs/method.md for
where the defaults depart from the paper and why.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor, nn

from metric.encoder import build_encoder
from metric.reward import huber
from sim.dataset import SegmentSampler
from trainer.dpn_planner import ExplicitPlanner, Plan
from trainer.dpn_steps import StepCountTerm, served_encoder_config
from trainer.dpn_validation import kl_to_prior, validation_metrics
from trainer.methods import Batch, Method
from trainer.temporal import GoalSampler

if TYPE_CHECKING:
    from trainer.config import TrainConfig

_ACTIVATIONS: dict[str, type[nn.Module]] = {"relu": nn.ReLU, "silu": nn.SiLU, "tanh": nn.Tanh}


def mlp(in_dim: int, hidden: int, out_dim: int, activation: str) -> nn.Sequential:
    """The paper's "2-layer fully-connected network": two linear layers around one nonlinearity."""
    return nn.Sequential(nn.Linear(in_dim, hidden), _ACTIVATIONS[activation](), nn.Linear(hidden, out_dim))


class DPN(Method):
    """Encoder f, latent dynamics g, inference net q(z|a), action decoder h and step sizes alpha_i."""

    autograd_planner: bool = False
    """Plan with `plan_autograd` (slower, the definition) instead of the explicit gradient."""

    def __init__(self, config: TrainConfig, action_dim: int, horizon: int) -> None:
        super().__init__()
        if config.latent_action_dim == 0:  # the presets: one latent dim per action dim
            config = dataclasses.replace(config, latent_action_dim=action_dim)
        if config.latent_action_dim < 1 or config.n_plan_steps < 0 or config.decoder_std <= 0:
            raise ValueError("latent_action_dim >= 1, n_plan_steps >= 0 and decoder_std > 0 are required")
        if (config.plan_points or config.point_noise) and not config.encoder.feature_points:
            raise ValueError("plan_points and point_noise need feature points (conv_softargmax, head_dim 0)")
        if config.point_noise < 0:
            raise ValueError("point_noise must be >= 0")
        self.config = config
        self.encoder_config = served_encoder_config(config, horizon)
        self.encoder = build_encoder(self.encoder_config)
        # The planner plans on the feature points; with the step-count term a head over them is served.
        self.steps = StepCountTerm(config, self.encoder) if config.temporal_weight > 0 else None
        self.action_dim, self.horizon = action_dim, horizon
        x_dim, z_dim, act = config.encoder.latent_dim, config.latent_action_dim, config.mlp_activation
        if config.join_state and config.state_dim < 1:
            raise ValueError("join_state needs state_dim >= 1 (dpn train sets it from the dataset)")
        self.state_dim = config.state_dim if config.join_state else 0
        self.dynamics = mlp(x_dim + z_dim + self.state_dim, config.hidden, x_dim, act)
        if config.residual_dynamics:
            # Start near x_hat = x: the planner's first gradients then follow the goal's displacement
            # x_g - x_t instead of the error of an untrained g, which at init is far larger.
            last = self.dynamics[-1]
            assert isinstance(last, nn.Linear)
            with torch.no_grad():
                last.weight.mul_(config.dynamics_init_scale)
                last.bias.zero_()
        # One linear layer for both heads is the same map as two heads on a shared hidden layer.
        self.inference = mlp(action_dim, config.small_hidden, 2 * z_dim, act)
        self.decoder = mlp(z_dim, config.small_hidden, action_dim, act)
        self.alphas = nn.Parameter(
            torch.full((config.n_plan_steps,), float(config.alpha_init)), requires_grad=config.learn_alpha
        )
        self.step = 0  # the training step about to run (`set_step`)
        # The step plan_points starts at; with a gate, unknown (None) until a validation opens it.
        self.plan_points_start = None if config.plan_points_gate > 0 else config.plan_points_from

    def segment_sampler(
        self, episodes: Mapping[str, np.ndarray], indices: np.ndarray, horizon: int
    ) -> SegmentSampler | GoalSampler:
        """trainer.train's hook: with the step-count term, single steps with hindsight goals."""
        if self.steps is None:
            return SegmentSampler(episodes, indices, horizon)
        return GoalSampler(episodes, indices, self.steps.future_fraction)

    # -- the model ---------------------------------------------------------------------------------

    def encode_pair(self, batch: Batch) -> tuple[Tensor, Tensor]:
        images = torch.cat((batch.obs_start, batch.obs_end))
        x = self.encoder(images) if self.steps is None else self.encoder.points(images)  # type: ignore[operator]
        x_start, x_goal = x.chunk(2)
        return x_start, x_goal

    def rollout(self, x_start: Tensor, z: Tensor, state: Tensor | None = None) -> Tensor:
        """x_hat_{t+H} from x_t and latent actions z [B,H,Z] (and, with join_state, the start state)."""
        x = x_start
        context = [state] if self.state_dim and state is not None else []
        for j in range(z.shape[1]):
            step = self.dynamics(torch.cat((x, z[:, j], *context), dim=-1))
            x = x + step if self.config.residual_dynamics else step
        return x

    def plan_loss(
        self,
        x_start: Tensor,
        x_goal: Tensor,
        z: Tensor,
        state: Tensor | None = None,
        weight: Tensor | None = None,
    ) -> Tensor:
        """L_plan per segment [B]: Huber over the latent dimensions, summed as the reward sums it
        (with `weight` [B, X], each dimension's Huber term times its weight: see `point_weights`)."""
        per_dim = huber(self.rollout(x_start, z, state) - x_goal, self.config.huber_delta)
        return (per_dim if weight is None else per_dim * weight).sum(dim=-1)

    def point_weights(self, batch_size: int, device: torch.device) -> Tensor | None:
        """Per segment, `plan_points` feature points drawn at random, weighted P / k, the others 0.

        The planner then has to recover the actions from the goal's position of those few points
        alone, so every point is pushed to where one point says most about both joints (with
        join_state: the forearm, and most of all the fingertip); the P / k keeps L_plan's expectation
        the full sum. None (all points, weight 1) when plan_points is 0 or covers every point, and
        before step `plan_points_from` or, with `plan_points_gate`, before a validation opened it.
        """
        # The points the planner plans on (config.encoder), not a served head over them.
        n_points, k = self.config.encoder.latent_dim // 2, self.config.plan_points
        if k <= 0 or k >= n_points or self.plan_points_start is None or self.step < self.plan_points_start:
            return None
        kept = torch.rand(batch_size, n_points, device=device).argsort(dim=1)[:, :k]
        weight = torch.zeros(batch_size, n_points, device=device).scatter_(1, kept, n_points / k)
        return weight.repeat_interleave(2, dim=1)  # the latent is x0, y0, x1, y1, ...

    def plan(
        self,
        x_start: Tensor,
        x_goal: Tensor,
        z0: Tensor,
        create_graph: bool,
        state: Tensor | None = None,
        weight: Tensor | None = None,
    ) -> Plan:
        """n_p gradient steps on z'; with create_graph the steps stay differentiable (second order).

        The gradient is written out (trainer/dpn_planner.py), the same numbers as `plan_autograd`'s;
        without create_graph nothing is differentiated, so the whole plan runs without a graph.
        """
        if self.state_dim and state is None:
            raise ValueError("join_state: plan needs the start state")
        if self.autograd_planner:
            return self.plan_autograd(x_start, x_goal, z0, create_graph, state, weight)
        planner = ExplicitPlanner(self.dynamics, self.alphas, self.config)
        state = state if self.state_dim else None
        if not create_graph:
            with torch.no_grad():
                return planner.plan(x_start, x_goal, z0, state, weight)
        return planner.plan(x_start, x_goal, z0, state, weight)

    def plan_autograd(
        self,
        x_start: Tensor,
        x_goal: Tensor,
        z0: Tensor,
        create_graph: bool,
        state: Tensor | None = None,
        weight: Tensor | None = None,
    ) -> Plan:
        """The planner as Algorithm 1 writes it, gradients from autograd: the definition `plan` follows."""
        clip = self.config.planner_grad_clip
        z = z0 if z0.requires_grad else z0.detach().requires_grad_(True)
        loss_before: Tensor | None = None
        for i in range(self.config.n_plan_steps):
            per_segment = self.plan_loss(x_start, x_goal, z, state, weight)
            if loss_before is None:
                loss_before = per_segment.detach().mean()
            # Summing over the batch keeps each segment's gradient its own: segments do not interact.
            (grad,) = torch.autograd.grad(per_segment.sum(), z, create_graph=create_graph)
            if clip > 0:
                norm = grad.flatten(1).norm(dim=1).clamp_min(1e-12)
                grad = grad * (clip / norm).clamp(max=1.0)[:, None, None]
            z = z - self.alphas[i] * grad
            if not create_graph:
                z = z.detach().requires_grad_(True)
        with torch.no_grad():
            loss_after = self.plan_loss(x_start, x_goal, z, state, weight).mean()
        if loss_before is None:
            loss_before = loss_after
        return Plan(z=z, loss_before=loss_before, loss_after=loss_after)

    def posterior(self, actions: Tensor) -> tuple[Tensor, Tensor]:
        """q(z|a) per step: mean and log-std [B,H,Z], log-std clamped as the authors' code does."""
        mean, log_std = self.inference(actions).chunk(2, dim=-1)
        return mean, log_std.clamp(self.config.log_std_min, self.config.log_std_max)

    def action_nll(self, actions: Tensor, predicted: Tensor) -> Tensor:
        """-log N(a; a_hat, s^2 I) per segment [B], summed over steps and action dimensions."""
        s = self.config.decoder_std
        per_dim = 0.5 * ((actions - predicted) / s) ** 2 + math.log(s) + 0.5 * math.log(2 * math.pi)
        return per_dim.sum(dim=(1, 2))

    # -- the Method interface ----------------------------------------------------------------------

    def loss(self, batch: Batch) -> tuple[Tensor, dict[str, float]]:
        x_start, x_goal = self.encode_pair(batch)
        if self.config.point_noise:
            # Feature points are image positions, which the encoder cannot rescale past this noise: it
            # rewards the points that move most per action (docs/ablations/point_noise.md: it lost).
            noise = self.config.point_noise
            x_start, x_goal = (x + noise * torch.randn_like(x) for x in (x_start, x_goal))
        mean, log_std = self.posterior(batch.actions)
        kl = kl_to_prior(mean, log_std)
        if self.config.plan_init == "posterior":
            z0 = mean + log_std.exp() * torch.randn_like(mean)
        elif self.config.plan_init == "prior":
            z0 = torch.randn_like(mean)
        else:
            z0 = torch.zeros_like(mean)
        weight = self.point_weights(z0.shape[0], z0.device)
        plan = self.plan(x_start, x_goal, z0, create_graph=True, state=batch.state_start, weight=weight)
        predicted = self.decoder(plan.z)
        nll = self.action_nll(batch.actions, predicted).mean()
        loss = nll + self.config.beta * kl
        with torch.no_grad():  # one device-to-host copy for all the logged terms, not one per term
            mse = (predicted - batch.actions).pow(2).mean()
            terms = torch.stack((loss, nll, kl, mse, plan.loss_before, plan.loss_after)).tolist()
        metrics = dict(
            zip(("loss", "nll", "kl", "action_mse", "plan_before", "plan_after"), terms, strict=True)
        )
        if self.steps is not None:
            steps_loss, steps_logs = self.steps.loss(self.encoder, batch)
            loss = loss + self.config.temporal_weight * steps_loss
            metrics.update(
                steps_logs, loss=metrics["loss"] + self.config.temporal_weight * steps_logs["steps_loss"]
            )
        return loss, metrics

    def validate(self, batch: Batch) -> dict[str, float]:
        """Plans from the prior mean z' = 0: at test time q(z|a) has no actions to look at."""
        with torch.no_grad():  # also when a caller forgets: only the planner below needs grads
            x_start, x_goal = self.encode_pair(batch)
        z0 = torch.zeros(*batch.actions.shape[:2], self.config.latent_action_dim, device=batch.actions.device)
        with torch.enable_grad():
            plan = self.plan(x_start, x_goal, z0, create_graph=False, state=batch.state_start)
        with torch.no_grad():
            metrics = self._validation_metrics(batch, x_start, plan, z0)
            if self.steps is not None:
                metrics.update(self.steps.validate(self.encoder, batch))
            return metrics

    def _validation_metrics(self, batch: Batch, x_start: Tensor, plan: Plan, z0: Tensor) -> dict[str, float]:
        mean, log_std = self.posterior(batch.actions)
        predicted, unplanned = self.decoder(plan.z.detach()), self.decoder(z0)
        kl = kl_to_prior(mean, log_std)
        return validation_metrics(
            predicted, unplanned, batch.actions, kl, plan.loss_before, plan.loss_after, x_start
        )

    def set_step(self, step: int) -> None:
        self.step = step
        if self.steps is not None and step > 0:  # as --method temporal: Polyak before each step but the first
            self.steps.update_target(self.encoder)

    def after_validation(self, step: int, metrics: dict[str, float]) -> str | None:
        # From scratch, few points push every point to the upper arm before the elbow is learned
        # (docs/ablations/plan_points.md, "Few points help once both joints are learned"): the gate
        # waits until the planner recovers every action.
        gate = self.config.plan_points_gate
        if gate <= 0 or not self.config.plan_points or self.plan_points_start is not None:
            return None
        ratios = [metrics[f"action_mse_d{i}_over_floor"] for i in range(self.action_dim)]
        if step < self.config.plan_points_from or max(ratios) > gate:
            return None
        self.plan_points_start = step
        return f"step {step}: action MSE / floor {max(ratios):.3f} <= {gate} in every dim: plan_points {self.config.plan_points} from here on"

    def schedule_state(self) -> dict[str, int]:
        if self.config.plan_points_gate > 0 and self.plan_points_start is not None:
            return {"plan_points_start": self.plan_points_start}
        return {}

    def load_schedule_state(self, state: dict[str, int]) -> None:
        if "plan_points_start" in state:
            self.plan_points_start = int(state["plan_points_start"])

    def alpha_values(self) -> list[float]:
        return [float(a) for a in self.alphas.detach().cpu()]
