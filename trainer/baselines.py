"""The paper's three baselines (section 5): an inverse model, a VAE and pixel distance.

Each is a `Method` trained on the same segments as DPN, with the same encoder architecture
(`metric.encoder.build_encoder(cfg.encoder)`), and exports an encoder that is exactly a
`metric.encoder` module, so the service serves it with no trainer code.
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from metric.encoder import ConvSoftArgmaxEncoder, EncoderConfig, build_encoder, normalize_images
from trainer.methods import Batch, Method


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(itertools.pairwise(sizes)):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def _per_dim_mse(pred: Tensor, target: Tensor) -> dict[str, float]:
    """Action MSE per action dimension (over batch and steps), as `action_mse_d<i>` (trainer.methods' key)."""
    per_dim = (pred - target).pow(2).flatten(0, -2).mean(dim=0)
    return {f"action_mse_d{i}": float(v) for i, v in enumerate(per_dim)}


class InverseModel(Method):
    """Siamese inverse model with Pathak et al.'s (2018) forward-consistency regulariser.

    `f` embeds o_t and o_{t+H}. H = 1: an MLP maps [f(o_t), f(o_{t+1})] to a_t. H > 1: a GRU with
    `cfg.hidden` units, started from [f(o_t), f(o_{t+H})], emits a_t..a_{t+H-1} one per step
    (inputs: the two embeddings and the step's one-hot index; no teacher forcing, so training and
    use see the same inputs).

    Forward consistency (Pathak et al., "Zero-shot visual imitation", eq. 3): a forward model
    F(x_t, a_{t:t+H}) -> x_{t+H} is trained on the true actions, and the inverse model is asked for
    actions that F maps to the observed next latent: L = L_inv + w (L_fwd(a) + L_fwd(a_hat)).
    In Pathak's setting the forward target lives in pixel-derived state; here it is the latent itself,
    and a latent regression target can be met by collapsing the latent. So the target f(o_{t+H}) is
    always detached (stop-gradient), and the true-action term also detaches its input f(o_t): that term
    only fits F. The consistency term reaches the encoder through f(o_t) and the predicted actions,
    and the inverse loss, which needs distinct latents, keeps them from collapsing.
    """

    reward_reduction = "sum"
    trainable = True

    def __init__(self, cfg: Any, action_dim: int, horizon: int) -> None:
        super().__init__()
        self.encoder_config: EncoderConfig = cfg.encoder
        self.encoder = build_encoder(cfg.encoder)
        self.action_dim, self.horizon = action_dim, horizon
        self.forward_weight = float(getattr(cfg, "inverse_forward_weight", 0.1))
        hidden = int(getattr(cfg, "hidden", 128))
        latent = cfg.encoder.latent_dim
        if horizon == 1:
            self.inverse = _mlp([2 * latent, hidden, hidden, action_dim])
        else:
            self.init_hidden = nn.Linear(2 * latent, hidden)
            self.gru = nn.GRU(2 * latent + horizon, hidden, batch_first=True)
            self.action_head = nn.Linear(hidden, action_dim)
        self.forward_model = _mlp([latent + horizon * action_dim, hidden, hidden, latent])

    def predict_actions(self, x_start: Tensor, x_end: Tensor) -> Tensor:
        """Actions [B, H, A] that lead from latent x_start to x_end."""
        pair = torch.cat([x_start, x_end], dim=-1)
        if self.horizon == 1:
            return self.inverse(pair).unsqueeze(1)
        steps = torch.eye(self.horizon, device=pair.device, dtype=pair.dtype)
        inputs = torch.cat(
            [pair.unsqueeze(1).expand(-1, self.horizon, -1), steps.expand(len(pair), -1, -1)], -1
        )
        h0 = torch.tanh(self.init_hidden(pair)).unsqueeze(0)
        out, _ = self.gru(inputs, h0)
        return self.action_head(out)

    def _forward(self, x_start: Tensor, actions: Tensor) -> Tensor:
        return self.forward_model(torch.cat([x_start, actions.flatten(1)], dim=-1))

    def _terms(self, batch: Batch) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        x_start, x_end = self.encoder(batch.obs_start), self.encoder(batch.obs_end)
        pred = self.predict_actions(x_start, x_end)
        inverse = F.mse_loss(pred, batch.actions)
        target = x_end.detach()
        fwd_true = F.mse_loss(self._forward(x_start.detach(), batch.actions), target)
        fwd_consistency = F.mse_loss(self._forward(x_start, pred), target)
        return pred, inverse, fwd_true, fwd_consistency

    def loss(self, batch: Batch) -> tuple[Tensor, dict[str, float]]:
        pred, inverse, fwd_true, fwd_cons = self._terms(batch)
        total = inverse + self.forward_weight * (fwd_true + fwd_cons)
        logs = {
            "loss": total.item(),
            "action_mse": inverse.item(),
            "forward_loss": fwd_true.item(),
            "consistency_loss": fwd_cons.item(),
        }
        return total, logs | _per_dim_mse(pred.detach(), batch.actions)

    @torch.no_grad()
    def validate(self, batch: Batch) -> dict[str, float]:
        _, logs = self.loss(batch)
        return logs


class VAEDecoder(nn.Module):
    """Latent -> normalised image: a linear layer to a map of a quarter the image size, then the
    paper's "4 deconvolutional layers with 64 5x5 filters, the last with 3", with strides 1, 1, 2, 2.

    Those strides mirror the `cpu` encoder's 2, 2, 1, 1: the two full-width layers run at a quarter
    of the resolution, which kept a VAE step within ~2x a DPN step on CPU (doubling three times from
    S/8, as a first version did, cost 3x more for the same reconstruction target).
    """

    def __init__(self, latent_dim: int, image_size: int, channels: int, kernel_size: int = 5) -> None:
        super().__init__()
        self.image_size, self.channels = image_size, channels
        self.base = -(-image_size // 4)  # ceil: sizes that are no multiple of 4 are cropped at the end
        self.fc = nn.Linear(latent_dim, channels * self.base * self.base)
        pad = kernel_size // 2

        def up(c_in: int, c_out: int) -> nn.ConvTranspose2d:  # doubles the resolution exactly
            return nn.ConvTranspose2d(c_in, c_out, kernel_size, stride=2, padding=pad, output_padding=1)

        self.deconvs = nn.Sequential(
            nn.ConvTranspose2d(channels, channels, kernel_size, stride=1, padding=pad),
            nn.ReLU(),
            nn.ConvTranspose2d(channels, channels, kernel_size, stride=1, padding=pad),
            nn.ReLU(),
            up(channels, channels),
            nn.ReLU(),
            up(channels, 3),
        )

    def forward(self, z: Tensor) -> Tensor:
        h = F.relu(self.fc(z)).view(-1, self.channels, self.base, self.base)
        out = self.deconvs(h)
        return out[..., : self.image_size, : self.image_size]


class VAE(Method):
    """A VAE whose encoder mean is the paper's conv + soft-argmax encoder with a linear head.

    The exported encoder is the mean path only: `build_encoder(EncoderConfig(..., head_dim=latent))`.
    The log-variance head reads the same feature points but lives outside the exported encoder.
    Loss per image: sum over pixels of the squared reconstruction error of the normalised image
    (a unit-variance Gaussian likelihood up to a factor 2) + vae_beta * KL(q(z|o) || N(0, I)).
    Trained on both frames of each segment.
    """

    reward_reduction = "sum"
    trainable = True

    def __init__(self, cfg: Any, action_dim: int, horizon: int) -> None:
        super().__init__()
        base: EncoderConfig = cfg.encoder
        if base.kind != "conv_softargmax":
            raise ValueError(f"the VAE needs a conv_softargmax encoder, got kind {base.kind!r}")
        latent = base.head_dim or 2 * base.channels[-1]
        self.encoder_config = dataclasses.replace(base, head_dim=latent)
        encoder = build_encoder(self.encoder_config)
        assert isinstance(encoder, ConvSoftArgmaxEncoder)
        self.encoder: ConvSoftArgmaxEncoder = encoder
        self.beta = float(getattr(cfg, "vae_beta", 1.0))
        self.logvar_head = nn.Linear(2 * base.channels[-1], latent)
        self.decoder = VAEDecoder(latent, base.image_size, max(base.channels), base.kernel_size)

    def posterior(self, images: Tensor) -> tuple[Tensor, Tensor]:
        """Mean and log-variance of q(z | o); the mean equals `self.encoder(images)`."""
        points = self.encoder.softargmax(self.encoder.feature_maps(images))
        return self.encoder.head(points), self.logvar_head(points).clamp(-10.0, 5.0)

    def _terms(self, images: Tensor, sample: bool) -> tuple[Tensor, Tensor]:
        mean, logvar = self.posterior(images)
        z = mean + torch.randn_like(mean) * (0.5 * logvar).exp() if sample else mean
        target = normalize_images(images)
        recon = (self.decoder(z) - target).pow(2).flatten(1).sum(-1).mean()
        kl = 0.5 * (mean.pow(2) + logvar.exp() - 1.0 - logvar).sum(-1).mean()
        return recon, kl

    def loss(self, batch: Batch) -> tuple[Tensor, dict[str, float]]:
        images = torch.cat([batch.obs_start, batch.obs_end])
        recon, kl = self._terms(images, sample=True)
        total = recon + self.beta * kl
        pixels = images.shape[1] * images.shape[2] * 3
        return total, {"loss": total.item(), "recon_mse": recon.item() / pixels, "kl": kl.item()}

    @torch.no_grad()
    def validate(self, batch: Batch) -> dict[str, float]:
        images = torch.cat([batch.obs_start, batch.obs_end])
        recon, kl = self._terms(images, sample=False)
        pixels = images.shape[1] * images.shape[2] * 3
        return {"loss": (recon + self.beta * kl).item(), "recon_mse": recon.item() / pixels, "kl": kl.item()}


class PixelDistance(Method):
    """Pixel distance: raw pixels in [0, 1] as the latent; nothing to train.

    The reward reduces the Huber distance by its mean over the ~12k pixel values: their sum would
    saturate the reward's exp() for every frame.
    """

    reward_reduction = "mean"
    trainable = False

    def __init__(self, cfg: Any, action_dim: int, horizon: int) -> None:
        super().__init__()
        self.encoder_config = EncoderConfig(kind="pixel", image_size=cfg.encoder.image_size)
        self.encoder = build_encoder(self.encoder_config)

    def loss(self, batch: Batch) -> tuple[Tensor, dict[str, float]]:
        raise RuntimeError("the pixel baseline has nothing to train")

    @torch.no_grad()
    def validate(self, batch: Batch) -> dict[str, float]:
        return {}


# Looked up by trainer.methods.METHODS: name -> constructor(cfg, action_dim, horizon).
METHODS = {"inverse": InverseModel, "vae": VAE, "pixel": PixelDistance}
