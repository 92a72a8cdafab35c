"""DPN's gradient-descent planner with dL_plan/dz' written out instead of asked of autograd.

The planner takes n_p steps z'^(i+1) = z'^(i) - alpha_i dL_plan/dz' through the latent dynamics g,
a two-layer MLP (trainer/dpn.py). The chain rule through Huber and g's two layers is spelled out
here: the same numbers as `DPN.plan_autograd` (tests/test_dpn.py checks them), but what no planner
step changes (g's first layer on x_t and the state, the goal) is computed once per plan, each step
is a handful of fused ops, and the outer loss's backward walks those instead of autograd's
double-backward nodes (bench/train.py measures both).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import torch
from torch import Tensor, nn

from metric.reward import huber

if TYPE_CHECKING:
    from trainer.config import TrainConfig


class Plan(NamedTuple):
    z: Tensor  # [B,H,Z] the planner's final latent actions z'^(n_p)
    loss_before: Tensor  # scalar, mean L_plan at z'^(0) (detached)
    loss_after: Tensor  # scalar, mean L_plan at z'^(n_p) (detached)


class _Fixed(NamedTuple):
    """What a plan's steps share: g's weights split around z, and its biases with the fixed inputs folded in."""

    hidden: Tensor  # [B,hidden] W_s s + b1 (rollout steps j > 0 add W_x x_j)
    hidden0: Tensor  # [B,hidden] W_x x_t + W_s s + b1 (rollout step 0)
    out_bias: Tensor  # [X] b2 (middle rollout steps)
    out_last: Tensor  # [B,X] b2 - x_g (the last rollout step)
    out0: Tensor  # [B,X] rollout step 0's output bias: the above, plus x_t with residual dynamics
    w_x: Tensor  # [hidden,X]
    w_z: Tensor  # [hidden,Z]
    w_out: Tensor  # [X,hidden]
    w_x_t: Tensor
    w_z_t: Tensor
    w_out_t: Tensor


class ExplicitPlanner:
    """The planner over one DPN's g and step sizes; `state` is given only when g sees it (join_state)."""

    def __init__(self, dynamics: nn.Sequential, alphas: Tensor, config: TrainConfig) -> None:
        self.dynamics, self.alphas, self.config = dynamics, alphas, config

    def plan(
        self, x_start: Tensor, x_goal: Tensor, z0: Tensor, state: Tensor | None, weight: Tensor | None
    ) -> Plan:
        cfg, clip = self.config, self.config.planner_grad_clip

        def loss_of(diff: Tensor) -> Tensor:
            per_dim = huber(diff, cfg.huber_delta)
            return (per_dim if weight is None else per_dim * weight).sum(dim=-1).mean()

        g = self._fixed_parts(x_start, x_goal, state, z0.shape[1])
        b, h, z_dim = z0.shape
        z = z0.reshape(b, h * z_dim)  # [B, H*Z]: step j's latent action is columns j*Z..(j+1)*Z
        loss_before: Tensor | None = None
        for alpha in self.alphas.unbind():
            diff, pres = self._goal_residual(z, g, z_dim)
            if loss_before is None:
                with torch.no_grad():
                    loss_before = loss_of(diff)
            grad = self._plan_grad(diff, pres, g, weight)
            if clip > 0:
                # alpha * min(1, clip / |grad|) per segment: clamping the norm at clip is the same min.
                step = (alpha * clip) / grad.norm(dim=1).clamp_min(clip)
                z = torch.addcmul(z, grad, step[:, None], value=-1.0)
            else:
                z = z - alpha * grad
        with torch.no_grad():
            diff, _ = self._goal_residual(z, g, z_dim)
            loss_after = loss_of(diff)
        before = loss_after if loss_before is None else loss_before
        return Plan(z=z.reshape(b, h, z_dim), loss_before=before, loss_after=loss_after)

    def _fixed_parts(self, x_start: Tensor, x_goal: Tensor, state: Tensor | None, horizon: int) -> _Fixed:
        """g split around the latent action: its first layer is W_x x + W_z z + W_s s + b1, and the
        terms without z are the same at every planner step (at rollout step 0, W_x x_t too)."""
        first, last = self.dynamics[0], self.dynamics[2]
        assert isinstance(first, nn.Linear) and isinstance(last, nn.Linear)
        x_dim, z_dim = x_start.shape[-1], self.config.latent_action_dim
        w_x, w_z = first.weight[:, :x_dim], first.weight[:, x_dim : x_dim + z_dim]
        hidden: Tensor = first.bias
        if state is not None:
            hidden = torch.addmm(hidden, state, first.weight[:, x_dim + z_dim :].t())
        # The last rollout step's output bias also takes off the goal, so it yields x_hat - x_g directly.
        out_last = last.bias - x_goal
        out0 = out_last if horizon == 1 else last.bias
        if self.config.residual_dynamics:
            out0 = x_start + out0
        return _Fixed(
            hidden=hidden,
            hidden0=torch.addmm(hidden, x_start, w_x.t()),
            out_bias=last.bias,
            out_last=out_last,
            out0=out0,
            w_x=w_x,
            w_z=w_z,
            w_out=last.weight,
            w_x_t=w_x.t(),
            w_z_t=w_z.t(),
            w_out_t=last.weight.t(),
        )

    def _goal_residual(self, z: Tensor, g: _Fixed, z_dim: int) -> tuple[Tensor, list[Tensor]]:
        """x_hat_{t+H} - x_g for flat latent actions z [B, H*Z], and g's pre-activation at each step."""
        horizon, act = z.shape[1] // z_dim, self.dynamics[1]
        pre = torch.addmm(g.hidden0, z if horizon == 1 else z[:, :z_dim], g.w_z_t)
        pres = [pre]
        x = torch.addmm(g.out0, act(pre), g.w_out_t)
        for j in range(1, horizon):
            pre = torch.addmm(torch.addmm(g.hidden, x, g.w_x_t), z[:, j * z_dim : (j + 1) * z_dim], g.w_z_t)
            pres.append(pre)
            base = g.out_last if j == horizon - 1 else g.out_bias
            x = torch.addmm(x + base if self.config.residual_dynamics else base, act(pre), g.w_out_t)
        return x, pres

    def _plan_grad(self, diff: Tensor, pres: list[Tensor], g: _Fixed, weight: Tensor | None) -> Tensor:
        """dL_plan/dz [B, H*Z], L_plan summed over the batch: each segment's gradient stays its own."""
        grad_x = diff.clamp(-self.config.huber_delta, self.config.huber_delta)  # Huber'(x_hat - x_g)
        if weight is not None:
            grad_x = grad_x * weight
        grads: list[Tensor] = []
        for j in reversed(range(len(pres))):
            grad_pre = (grad_x @ g.w_out) * self._activation_slope(pres[j])
            grads.append(grad_pre @ g.w_z)
            if j:
                back = grad_pre @ g.w_x
                grad_x = grad_x + back if self.config.residual_dynamics else back
        return grads[0] if len(grads) == 1 else torch.cat(grads[::-1], dim=1)

    def _activation_slope(self, pre: Tensor) -> Tensor:
        """sigma'(pre) of g's nonlinearity, itself differentiable: the outer loss needs sigma''."""
        activation = self.config.mlp_activation
        if activation == "relu":
            return pre > 0
        if activation == "silu":
            s = torch.sigmoid(pre)
            return s * (1 + pre * (1 - s))
        return 1 - torch.tanh(pre) ** 2
