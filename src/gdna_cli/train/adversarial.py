"""The detail stage's losses: the non-saturating logistic GAN, the lazy R1 penalty, the cosine normal loss, the code L2.

Reference (gDNA's fine stage, ../shared/design/reference.md): generator = GAN + (1 - cos) normal loss + 1e-3
||z_detail||^2; discriminator = logistic loss + R1 on real maps every 16 steps, gamma 10, weighted gamma / 2 x 16.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def discriminator_loss(real_logits: torch.Tensor, fake_logits: torch.Tensor) -> torch.Tensor:
    """softplus(D(fake)) + softplus(-D(real)), averaged. (B,), (B,) -> ()."""
    return F.softplus(fake_logits).mean() + F.softplus(-real_logits).mean()


def generator_loss(fake_logits: torch.Tensor) -> torch.Tensor:
    """The non-saturating generator loss softplus(-D(fake)), averaged. (B,) -> ()."""
    return F.softplus(-fake_logits).mean()


def r1_penalty(discriminator: torch.nn.Module, real: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The squared gradient norm of D at real maps, mean over the batch, and D's logits there.

    real: (B, C, S, S) -> ((), (B,)). Differentiable (create_graph), for the discriminator's step.
    """
    real = real.detach().requires_grad_(True)
    logits = discriminator(real)
    (grad,) = torch.autograd.grad(logits.sum(), real, create_graph=True)
    return grad.square().sum(dim=(1, 2, 3)).mean(), logits


def lazy_r1_weight(gamma: float, interval: int) -> float:
    """The weight of a lazy R1 term applied every ``interval`` steps: gamma / 2 x interval (StyleGAN2)."""
    return gamma / 2.0 * interval


def cosine_loss(predicted: torch.Tensor, target: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Mean of 1 - cos between unit normals. predicted, target: (..., 3); valid: (...) bool or None -> ()."""
    cos = (predicted * F.normalize(target, dim=-1)).sum(-1)
    if valid is not None:
        cos = cos[valid]
    return (1.0 - cos).mean() if cos.numel() else predicted.sum() * 0.0


def latent_l2(codes: torch.Tensor) -> torch.Tensor:
    """Mean squared norm of the codes. (B, Z) -> ()."""
    return codes.square().sum(-1).mean()
