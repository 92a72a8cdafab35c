"""DPN's validation numbers from one planned batch: the KL of q(z|a) to the prior and the action errors."""

from __future__ import annotations

from torch import Tensor


def kl_to_prior(mean: Tensor, log_std: Tensor) -> Tensor:
    """KL(q(z|a) || N(0, I)), summed over steps and latent dims [B,H,Z], averaged over the batch."""
    return (0.5 * (mean**2 + (2 * log_std).exp() - 1.0) - log_std).sum(dim=(1, 2)).mean()


def validation_metrics(
    predicted: Tensor,
    unplanned: Tensor,
    actions: Tensor,
    kl: Tensor,
    plan_before: Tensor,
    plan_after: Tensor,
    x_start: Tensor,
) -> dict[str, float]:
    """Action MSE overall and per dim (planned, unplanned from z' = 0, summed over the segment), KL, plan losses."""
    err = (predicted - actions).pow(2).mean(dim=(0, 1))
    err_unplanned = (unplanned - actions).pow(2).mean(dim=(0, 1))
    err_summed = (predicted.sum(1) - actions.sum(1)).pow(2).mean(dim=0)
    metrics = {
        "action_mse": float(err.mean()),
        "kl": float(kl),
        "plan_before": float(plan_before),
        "plan_after": float(plan_after),
        # Spread of the feature points across images: ~0 means a degenerate encoder (all points alike).
        "feature_std": float(x_start.std(dim=0).mean()),
    }
    for i in range(actions.shape[-1]):
        metrics[f"action_mse_d{i}"] = float(err[i])
        metrics[f"action_mse_noplan_d{i}"] = float(err_unplanned[i])
        metrics[f"summed_action_mse_d{i}"] = float(err_summed[i])
    return metrics
