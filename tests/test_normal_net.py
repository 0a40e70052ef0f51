"""The detail stage's normal network and the occupancy feature it reads (model/nets/normals.py, GDNAModel.canonical_query)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from gdna_cli.config import CPU_SMALL, PAPER
from gdna_cli.devmodels import TINY
from gdna_cli.model import deformer
from gdna_cli.model.fields import GDNAModel
from gdna_cli.model.grids import sample_volume
from gdna_cli.model.nets.mlp import positional_encoding
from gdna_cli.model.nets.normals import NormalNet, make_normal_net, posed_normals

BONES = 5


def tiny_model(seed: int = 0) -> GDNAModel:
    torch.manual_seed(seed)
    model = GDNAModel(TINY.model, BONES, 6, 3, tuple(f"b{i}" for i in range(BONES)) + TINY.model.init_bones)
    with torch.no_grad():
        model.z_shape.weight.normal_(0, 0.3)
    return model.eval()


def test_canonical_query_exposes_the_feature_without_changing_the_logits():
    model = tiny_model()
    x = torch.rand(2, 500, 3) - 0.5
    betas = torch.rand(2, 6)
    volume = model.features(model.z_shape(torch.tensor([0, 2])))
    query = model.canonical_query(x, betas, volume)
    logits, hidden = model.occupancy_logits(x, betas, volume)
    # the occupancy network computed by hand, as before the feature was exposed: bit for bit
    xn = model.warp(x, betas[:, None].expand(-1, 500, -1))
    feat = sample_volume(volume, xn, model.box_min, model.box_max)
    out, h = model.occupancy(torch.cat([positional_encoding(xn, TINY.model.encoding_frequencies), feat], -1))
    assert torch.equal(logits, out[..., 0]) and torch.equal(hidden, h)
    assert torch.equal(query.logits, logits) and torch.equal(query.features, hidden) and torch.equal(query.neutral, xn)
    assert query.features.shape == (2, 500, TINY.model.occupancy_width)


@pytest.mark.parametrize("preset", [CPU_SMALL, PAPER])
def test_normal_net_gives_unit_normals_of_the_configured_size(preset):
    net = make_normal_net(preset.model, preset.detail)
    first = net.mlp.layers[0]
    in_features = first.parametrizations.weight.original1.shape[1] if preset.detail.normal_weight_norm else first.in_features
    assert in_features == 3 + 6 * preset.detail.normal_encoding_frequencies + preset.model.occupancy_width + 64
    if preset is PAPER:
        assert in_features == 27 + 256 + 64  # reference: encoded point (27), f and z_detail (64)
    base = None
    if preset.detail.normal_mode == "residual":  # an offset on the coarse normal, which it then needs
        base = torch.nn.functional.normalize(torch.randn(4, 10, 3), dim=-1)
    n = net(torch.randn(4, 10, 3), torch.randn(4, 10, preset.model.occupancy_width), torch.randn(4, 10, 64), base)
    assert n.shape == (4, 10, 3)
    assert torch.allclose(n.norm(dim=-1), torch.ones(4, 10), atol=1e-5)


def test_the_detail_code_changes_the_normals_and_gets_a_gradient():
    torch.manual_seed(0)
    net = NormalNet(16, 8, 32, 4, 2, 4, activation="softplus")
    x, f = torch.randn(100, 3), torch.randn(100, 16)
    z = torch.zeros(100, 8, requires_grad=True)
    n0 = net(x, f, z)
    n1 = net(x, f, torch.ones(100, 8))
    assert float((n0 - n1).detach().norm(dim=-1).mean()) > 1e-3
    (1 - n0[:, 2]).mean().backward()
    assert float(z.grad.abs().sum()) > 0


@pytest.mark.parametrize("weight_norm", [True, False])
def test_a_residual_network_starts_at_the_coarse_normals_and_learns(weight_norm):
    torch.manual_seed(0)
    net = NormalNet(16, 8, 32, 4, None, 2, activation="relu", weight_norm=weight_norm, mode="residual")
    x, f, z = torch.randn(50, 3), torch.randn(50, 16), torch.randn(50, 8)
    base = torch.nn.functional.normalize(torch.randn(50, 3), dim=-1)
    assert torch.allclose(net(x, f, z, base), base, atol=1e-6)
    with pytest.raises(ValueError):
        net(x, f, z)
    loss = (1 - net(x, f, z, base)[:, 0]).mean()
    loss.backward()
    assert any(float(p.grad.abs().sum()) > 0 for p in net.parameters() if p.grad is not None)


def test_posed_normals_are_the_inverse_transpose_of_the_blended_transform():
    torch.manual_seed(1)
    weights = torch.softmax(torch.randn(1, 40, BONES), -1)
    transforms = torch.eye(4).repeat(1, BONES, 1, 1)
    transforms[:, :, :3, :3] += 0.3 * torch.randn(1, BONES, 3, 3)  # not rotations: the inverse-transpose matters
    n = torch.nn.functional.normalize(torch.randn(1, 40, 3), dim=-1)
    rot = deformer.blend_transforms(weights, transforms)[..., :3]
    m = torch.linalg.inv(rot).transpose(-1, -2)
    assert torch.allclose(posed_normals(n, m), deformer.skin_normals(n, weights, transforms), atol=1e-5)
    # a tangent of the canonical surface stays perpendicular to the posed normal once skinned
    tangent = torch.linalg.cross(n, torch.randn(1, 40, 3))
    posed_tangent = (rot @ tangent[..., None])[..., 0]
    assert float((posed_tangent * posed_normals(n, m)).sum(-1).abs().max()) < 1e-4


def test_cpu_small_detail_network_is_much_cheaper_than_the_reference():
    small = make_normal_net(CPU_SMALL.model, CPU_SMALL.detail)
    paper = make_normal_net(dataclasses.replace(CPU_SMALL.model), PAPER.detail)
    count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    assert count(small) < count(paper) / 3.5  # multiply-adds per point
