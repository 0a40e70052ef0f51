"""The normal-map discriminator (model/nets/discriminator.py) and the detail stage's losses (train/adversarial.py)."""

from __future__ import annotations

import math

import pytest
import torch

from gdna_cli.config import CPU_SMALL, PAPER, DetailConfig
from gdna_cli.errors import GdnaError
from gdna_cli.model.nets.discriminator import NormalMapDiscriminator, make_discriminator, minibatch_stddev
from gdna_cli.train.adversarial import (
    cosine_loss,
    discriminator_loss,
    generator_loss,
    latent_l2,
    lazy_r1_weight,
    r1_penalty,
)


@pytest.mark.parametrize("preset", [CPU_SMALL, PAPER])
def test_discriminator_of_each_preset_maps_its_resolution_to_one_logit(preset):
    d = make_discriminator(preset.detail)
    assert len(d.blocks) == (5 if preset is CPU_SMALL else 6)  # reference: 6 down blocks from 256 to 4
    if preset is PAPER:
        assert d.head_conv.weight.shape[1] == 513 and d.head_fc.weight.shape == (512, 8192)  # reference head
        return  # (a 256^2 forward of the reference width is slow on the CPU)
    s = preset.detail.resolution
    out = d(torch.randn(4, 3, s, s))
    assert out.shape == (4,) and torch.isfinite(out).all()


def test_resolution_and_blocks_must_agree():
    with pytest.raises(GdnaError, match="head"):
        DetailConfig(resolution=128)  # the reference's 6 blocks take 256 to 4
    assert DetailConfig(resolution=64, disc_channels=(8, 16, 16, 16, 16)).resolution == 64


def test_minibatch_stddev_is_zero_for_identical_samples_and_grouped():
    x = torch.randn(1, 8, 4, 4).repeat(8, 1, 1, 1)
    y = minibatch_stddev(x, 4)
    assert y.shape == (8, 9, 4, 4) and float(y[:, 8].abs().max()) < 1e-3
    x = torch.randn(6, 8, 4, 4)  # 6 samples: groups of 3 (the largest divisor <= 4)
    y = minibatch_stddev(x, 4)
    expected = x.reshape(3, 2, 8, 4, 4).var(0, unbiased=False).add(1e-8).sqrt().mean((1, 2, 3))
    assert torch.allclose(y[:2, 8, 0, 0], expected) and torch.allclose(y[2:4, 8, 0, 0], expected)


def test_gan_losses_at_known_logits():
    zero = torch.zeros(4)
    assert math.isclose(float(discriminator_loss(zero, zero)), 2 * math.log(2), rel_tol=1e-6)
    assert math.isclose(float(generator_loss(zero)), math.log(2), rel_tol=1e-6)
    assert float(discriminator_loss(torch.full((4,), 10.0), torch.full((4,), -10.0))) < 1e-3
    assert float(generator_loss(torch.full((4,), -10.0))) > 9.9  # non-saturating: strong gradient when D wins


def test_r1_penalty_of_a_linear_discriminator_is_its_squared_weight_norm():
    w = torch.randn(3, 8, 8)

    class Linear(torch.nn.Module):
        def forward(self, x):
            return (x * w).sum(dim=(1, 2, 3))

    penalty, logits = r1_penalty(Linear(), torch.randn(5, 3, 8, 8))
    assert math.isclose(float(penalty), float(w.square().sum()), rel_tol=1e-5) and logits.shape == (5,)
    assert lazy_r1_weight(10.0, 16) == 80.0  # reference: gamma / 2 x 16


def test_r1_penalty_reaches_the_discriminators_weights():
    torch.manual_seed(0)
    d = NormalMapDiscriminator((8, 16, 16), mbstd_group=2)
    penalty, _ = r1_penalty(d, torch.randn(4, 3, 16, 16))
    penalty.backward()
    assert float(d.from_maps.weight.grad.abs().sum()) > 0


def test_cosine_and_latent_losses():
    n = torch.nn.functional.normalize(torch.randn(10, 3), dim=-1)
    assert float(cosine_loss(n, n)) < 1e-6 and math.isclose(float(cosine_loss(n, -n)), 2.0, rel_tol=1e-6)
    valid = torch.tensor([True] * 5 + [False] * 5)
    mixed = torch.cat([n[:5], -n[5:]])
    assert float(cosine_loss(mixed, n, valid)) < 1e-6
    assert float(cosine_loss(n, n, torch.zeros(10, dtype=torch.bool))) == 0.0
    assert math.isclose(float(latent_l2(torch.ones(4, 64))), 64.0)


def test_a_few_steps_teach_the_discriminator_flat_from_noisy_maps():
    """Real: smooth normal maps; fake: the same with noise. The logistic loss falls and the logits separate."""
    torch.manual_seed(0)
    d = NormalMapDiscriminator((8, 16, 16), mbstd_group=4)
    opt = torch.optim.Adam(d.parameters(), lr=2e-3, betas=(0.0, 0.99))
    base = torch.nn.functional.normalize(torch.randn(8, 3, 1, 1) * 0.2 + torch.tensor([0, 0, 1.0])[:, None, None], dim=1)
    real = base.expand(8, 3, 16, 16)
    fake = torch.nn.functional.normalize(real + 0.3 * torch.randn(8, 3, 16, 16), dim=1)
    with torch.no_grad():
        first = float(discriminator_loss(d(real), d(fake)))
    for _ in range(60):
        loss = discriminator_loss(d(real), d(fake))
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss.detach()) < 0.5 * first
    with torch.no_grad():
        assert float(d(real).mean()) > float(d(fake).mean()) + 1.0
