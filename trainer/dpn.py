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

import math
from typing import TYPE_CHECKING, NamedTuple

import torch
from torch import Tensor, nn

from metric.encoder import build_encoder
from metric.reward import huber
from trainer.methods import Batch, Method

if TYPE_CHECKING:
    from trainer.config import TrainConfig

_ACTIVATIONS: dict[str, type[nn.Module]] = {"relu": nn.ReLU, "silu": nn.SiLU, "tanh": nn.Tanh}


def mlp(in_dim: int, hidden: int, out_dim: int, activation: str) -> nn.Sequential:
    """The paper's "2-layer fully-connected network": two linear layers around one nonlinearity."""
    return nn.Sequential(nn.Linear(in_dim, hidden), _ACTIVATIONS[activation](), nn.Linear(hidden, out_dim))


class Plan(NamedTuple):
    z: Tensor  # [B,H,Z] the planner's final latent actions z'^(n_p)
    loss_before: Tensor  # scalar, mean L_plan at z'^(0) (detached)
    loss_after: Tensor  # scalar, mean L_plan at z'^(n_p) (detached)


class DPN(Method):
    """Encoder f, latent dynamics g, inference net q(z|a), action decoder h and step sizes alpha_i."""

    def __init__(self, config: TrainConfig, action_dim: int, horizon: int) -> None:
        super().__init__()
        if config.latent_action_dim < 1 or config.n_plan_steps < 0 or config.decoder_std <= 0:
            raise ValueError("latent_action_dim >= 1, n_plan_steps >= 0 and decoder_std > 0 are required")
        self.config = config
        self.encoder_config = config.encoder
        self.encoder = build_encoder(config.encoder)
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
        self.alphas = nn.Parameter(torch.full((config.n_plan_steps,), float(config.alpha_init)))

    # -- the model ---------------------------------------------------------------------------------

    def encode_pair(self, batch: Batch) -> tuple[Tensor, Tensor]:
        x = self.encoder(torch.cat((batch.obs_start, batch.obs_end)))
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

    def plan_loss(self, x_start: Tensor, x_goal: Tensor, z: Tensor, state: Tensor | None = None) -> Tensor:
        """L_plan per segment [B]: Huber over the latent dimensions, summed as the reward sums it."""
        return huber(self.rollout(x_start, z, state) - x_goal, self.config.huber_delta).sum(dim=-1)

    def plan(
        self, x_start: Tensor, x_goal: Tensor, z0: Tensor, create_graph: bool, state: Tensor | None = None
    ) -> Plan:
        """n_p gradient steps on z'; with create_graph the steps stay differentiable (second order)."""
        clip = self.config.planner_grad_clip
        z = z0 if z0.requires_grad else z0.detach().requires_grad_(True)
        loss_before: Tensor | None = None
        for i in range(self.config.n_plan_steps):
            per_segment = self.plan_loss(x_start, x_goal, z, state)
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
            loss_after = self.plan_loss(x_start, x_goal, z, state).mean()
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
        mean, log_std = self.posterior(batch.actions)
        kl = (0.5 * (mean**2 + (2 * log_std).exp() - 1.0) - log_std).sum(dim=(1, 2)).mean()
        if self.config.plan_init == "posterior":
            z0 = mean + log_std.exp() * torch.randn_like(mean)
        elif self.config.plan_init == "prior":
            z0 = torch.randn_like(mean)
        else:
            z0 = torch.zeros_like(mean)
        plan = self.plan(x_start, x_goal, z0, create_graph=True, state=batch.state_start)
        predicted = self.decoder(plan.z)
        nll = self.action_nll(batch.actions, predicted).mean()
        loss = nll + self.config.beta * kl
        metrics = {
            "loss": float(loss.detach()),
            "nll": float(nll.detach()),
            "kl": float(kl.detach()),
            "action_mse": float((predicted.detach() - batch.actions).pow(2).mean()),
            "plan_before": float(plan.loss_before),
            "plan_after": float(plan.loss_after),
        }
        return loss, metrics

    def validate(self, batch: Batch) -> dict[str, float]:
        """Plans from the prior mean z' = 0: at test time q(z|a) has no actions to look at."""
        with torch.no_grad():  # also when a caller forgets: only the planner below needs grads
            x_start, x_goal = self.encode_pair(batch)
        z0 = torch.zeros(*batch.actions.shape[:2], self.config.latent_action_dim, device=batch.actions.device)
        with torch.enable_grad():
            plan = self.plan(x_start, x_goal, z0, create_graph=False, state=batch.state_start)
        with torch.no_grad():
            return self._validation_metrics(batch, x_start, plan, z0)

    def _validation_metrics(self, batch: Batch, x_start: Tensor, plan: Plan, z0: Tensor) -> dict[str, float]:
        predicted = self.decoder(plan.z.detach())
        unplanned = self.decoder(z0)
        mean, log_std = self.posterior(batch.actions)
        kl = (0.5 * (mean**2 + (2 * log_std).exp() - 1.0) - log_std).sum(dim=(1, 2)).mean()
        err = (predicted - batch.actions).pow(2).mean(dim=(0, 1))
        err_unplanned = (unplanned - batch.actions).pow(2).mean(dim=(0, 1))
        err_summed = (predicted.sum(1) - batch.actions.sum(1)).pow(2).mean(dim=0)
        metrics = {
            "action_mse": float(err.mean()),
            "kl": float(kl),
            "plan_before": float(plan.loss_before),
            "plan_after": float(plan.loss_after),
            # Spread of the feature points across images: ~0 means a degenerate encoder (all points alike).
            "feature_std": float(x_start.std(dim=0).mean()),
        }
        for i in range(self.action_dim):
            metrics[f"action_mse_d{i}"] = float(err[i])
            metrics[f"action_mse_noplan_d{i}"] = float(err_unplanned[i])
            metrics[f"summed_action_mse_d{i}"] = float(err_summed[i])
        return metrics

    def alpha_values(self) -> list[float]:
        return [float(a) for a in self.alphas.detach().cpu()]
