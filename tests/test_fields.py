"""The model's fields: conditioned MLP layers, multi-subject occupancy rows, and the posed occupancy's
winner-only gradients against differentiating through every candidate."""

import dataclasses
import math

import pytest
import torch
import torch.nn.functional as F

from gdna_cli.config import CPU_SMALL
from gdna_cli.model import deformer
from gdna_cli.model.fields import GDNAModel
from gdna_cli.model.nets.mlp import SizeWarp, SkinningField, positional_encoding

BONES = ("b0", "b1", "b2", "b3")
SMALL = dataclasses.replace(
    CPU_SMALL.model, generator_channels=(16, 8, 8), generator_base=(4, 2, 4), occupancy_width=32, occupancy_depth=3,
    skinning_width=32, skinning_depth=3, warp_width=16, warp_depth=2, skinning_grid=(16, 8, 16), shared_grid_channels=4,
    shared_grid_shape=(8, 4, 8), init_bones=BONES,
)


def _transforms(subjects: int, seed: int) -> torch.Tensor:
    """Rigid canonical -> posed transforms of the four bones: rotations about z and y and a shift. -> (S, 4, 4, 4)."""
    g = torch.Generator().manual_seed(seed)
    out = torch.eye(4).repeat(subjects, len(BONES), 1, 1)
    angles = (torch.rand(subjects, len(BONES), 2, generator=g) - 0.5) * 1.6
    cz, sz, cy, sy = angles[..., 0].cos(), angles[..., 0].sin(), angles[..., 1].cos(), angles[..., 1].sin()
    rz = torch.stack([cz, -sz, 0 * cz, sz, cz, 0 * cz, 0 * cz, 0 * cz, 1 + 0 * cz], -1).reshape(subjects, len(BONES), 3, 3)
    ry = torch.stack([cy, 0 * cy, sy, 0 * cy, 1 + 0 * cy, 0 * cy, -sy, 0 * cy, cy], -1).reshape(subjects, len(BONES), 3, 3)
    out[..., :3, :3] = rz @ ry
    out[..., :3, 3] = (torch.rand(subjects, len(BONES), 3, generator=g) - 0.5) * 0.2
    return out


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    core = GDNAModel(SMALL, len(BONES), 6, 3, BONES)
    with torch.no_grad():  # codes, grid and warp away from their zero start, so that every input matters
        core.z_shape.weight.normal_()
        core.shared_grid.normal_()
        core.warp.mlp.out.weight.normal_(std=0.05)
    return core


def test_conditioned_layers_equal_the_concatenated_inputs():
    torch.manual_seed(1)
    skin = SkinningField(5, 8, 16, 3, 20.0, frequencies=2)
    warp = SizeWarp(6, 16, 2, 0.1)
    torch.nn.init.normal_(warp.mlp.out.weight, std=0.1)
    x, z, betas = torch.rand(40, 3), torch.randn(3, 8), torch.randn(3, 6)
    subject = torch.randint(0, 3, (40,))
    logits, _ = skin.mlp(torch.cat([positional_encoding(x, 2), z[subject]], -1))
    expected = F.softmax(20.0 * logits, -1)
    assert torch.allclose(skin.forward_conditioned(x, skin.condition(z), subject), expected, atol=1e-6)
    assert torch.allclose(skin(x, z[subject]), expected, atol=1e-6)
    disp, _ = warp.mlp(torch.cat([x, betas[subject] * 0.1], -1))
    assert torch.allclose(warp.forward_conditioned(x, warp.condition(betas), subject), x + disp, atol=1e-6)
    # leading dimensions and a condition broadcast over them
    x3 = x.reshape(2, 20, 3)
    b3 = betas[:2, None].expand(-1, 20, -1)
    assert torch.allclose(warp(x3, b3), warp.forward_conditioned(x3, warp.condition(betas[:2])[:, None]), atol=1e-6)
    assert not torch.allclose(disp, torch.zeros_like(disp))


def test_occupancy_rows_equal_each_subjects_own_lookup(model):
    torch.manual_seed(2)
    z = model.z_shape(torch.arange(3))
    volume = model.features(z)
    betas = torch.rand(3, 6)
    x = (torch.rand(3, 30, 3) - 0.5) * 1.5
    subject = torch.arange(3).repeat_interleave(30)
    rows, _ = model.occupancy_rows(x.reshape(-1, 3), subject, betas, volume)
    alone = torch.cat([model.occupancy_logits(x[i : i + 1], betas[i : i + 1], volume[i : i + 1])[0][0] for i in range(3)])
    assert torch.allclose(rows, alone, atol=1e-5)
    assert float(alone.detach().std()) > 1e-3


def _every_candidate(core, x_posed, transforms, betas, z, volume):
    """The reference formulation: every distinct valid root corrected and evaluated with gradients, then the max."""
    weights_fn = core.weights_fn(betas, z)
    with torch.no_grad():
        grid = deformer.build_skinning_grid(weights_fn, transforms, core.box_min, core.box_max, core.config.skinning_grid)
        roots = deformer.search_roots(x_posed, transforms, core.init_bones, deformer.grid_blended_fn(grid), core.broyden)
    b, n, k, _ = roots.x.shape
    unique = deformer.unique_roots(roots.x, roots.valid, core.config.duplicate_root_tol)
    rows = unique.reshape(-1).nonzero(as_tuple=True)[0]
    subject = torch.arange(b).repeat_interleave(n * k)[rows]
    x = deformer.implicit_correction(roots.x.reshape(-1, 3)[rows], roots.jac_inv.reshape(-1, 3, 3)[rows], subject,
                                     weights_fn, transforms)
    logits = torch.full((b * n * k,), core.config.invalid_logit).index_put((rows,), core.occupancy_rows(x, subject, betas,
                                                                                                        volume)[0])
    return logits.reshape(b, n, k).max(-1).values, unique


def _spread_roots(search):
    """search_roots, with half of the points given distinct, valid candidates (a random skinning field rarely
    yields several roots, and the winner logic must be tested on both kinds of point)."""

    def several(*args, **kwargs):
        roots = search(*args, **kwargs)
        g = torch.Generator().manual_seed(7)
        b, n, k, _ = roots.x.shape
        spread = torch.rand(b, n, generator=g) < 0.5
        shift = (torch.rand(b, n, k, 3, generator=g) - 0.5) * 0.2
        x = torch.where(spread[..., None, None], roots.x + shift, roots.x)
        return deformer.Roots(x, roots.valid | spread[..., None], roots.jac_inv, roots.iterations)

    return several


def test_winner_only_gradients_equal_differentiating_every_candidate(model, monkeypatch):
    """posed_occupancy differentiates only the root that wins each point's max: the same logits and
    the same gradients for every parameter as the formulation that differentiates them all."""
    monkeypatch.setattr(deformer, "search_roots", _spread_roots(deformer.search_roots))
    torch.manual_seed(3)
    transforms = _transforms(2, seed=4)
    index = torch.tensor([0, 2])
    betas = torch.rand(2, 6)
    canon = (torch.rand(2, 400, 3) - 0.5) * torch.tensor([1.2, 0.5, 1.6])
    x_posed = torch.einsum("bij,bnj->bni", transforms[:, 1, :3, :3], canon) + transforms[:, None, 1, :3, 3]
    labels = (canon.norm(dim=-1) < 0.45).float()

    def loss_and_grads(fn):
        model.zero_grad(set_to_none=True)
        z = model.z_shape(index)
        logits, found = fn(z, model.features(z))
        loss = F.binary_cross_entropy_with_logits(logits[found], labels[found])
        loss.backward()
        return logits.detach(), {name: p.grad.clone() for name, p in model.named_parameters() if p.grad is not None}

    def ours(z, volume):
        query = model.posed_occupancy(x_posed, transforms, betas, z, volume)
        return query.logits, query.roots.valid.any(-1)

    def reference(z, volume):
        logits, unique = _every_candidate(model, x_posed, transforms, betas, z, volume)
        counts.append(unique.sum(-1))
        return logits, unique.any(-1)

    counts = []
    got, got_grads = loss_and_grads(ours)
    want, want_grads = loss_and_grads(reference)
    roots_per_point = counts[0]
    assert int((roots_per_point > 1).sum()) > 20 and int((roots_per_point == 1).sum()) > 20  # both kinds are tested
    assert torch.allclose(got, want, atol=1e-5)
    assert set(got_grads) == set(want_grads)
    for name, grad in want_grads.items():
        scale = float(grad.abs().max())
        assert float((got_grads[name] - grad).abs().max()) <= 1e-4 * scale + 1e-9, name
    assert float(want_grads["skinning.mlp.layers.0.weight"].abs().max()) > 0  # the correction reaches the skinning


def test_posed_occupancy_without_gradients_gives_every_candidate(model, monkeypatch):
    monkeypatch.setattr(deformer, "search_roots", _spread_roots(deformer.search_roots))
    torch.manual_seed(5)
    transforms = _transforms(1, seed=6)
    x_posed = (torch.rand(1, 200, 3) - 0.5) * 0.8
    z = model.z_shape(torch.tensor([1]))
    with torch.no_grad():
        volume = model.features(z)
        query = model.posed_occupancy(x_posed, transforms, torch.rand(1, 6), z, volume, with_gradients=False)
    valid = query.candidate_logits > model.config.invalid_logit
    assert int(valid.sum(-1).max()) >= 2
    assert torch.equal(query.logits, query.candidate_logits.max(-1).values)
    assert not math.isnan(float(query.logits.sum()))


@pytest.mark.parametrize("batch", [1, 2])  # one volume: shifted products; more: oneDNN
@pytest.mark.parametrize("channels_last", [False, True])
def test_conv3x3_gradients_equal_conv3d(channels_last, batch):
    from gdna_cli.model.nets.conv import conv3x3

    g = torch.Generator().manual_seed(7)
    x = torch.randn(batch, 5, 6, 4, 7, generator=g)
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last_3d)
    weight, bias = torch.randn(3, 5, 3, 3, 3, generator=g), torch.randn(3, generator=g)
    out_grad = torch.randn(batch, 3, 6, 4, 7, generator=g)
    grads = []
    for fn in (conv3x3, lambda a, w, b: F.conv3d(a, w, b, padding=1)):
        leaves = [t.detach().clone().requires_grad_(True) for t in (x, weight, bias)]
        y = fn(*leaves)
        y.backward(out_grad)
        grads.append([y.detach()] + [t.grad for t in leaves])
    for ours, ref in zip(*grads):
        assert torch.allclose(ours, ref, atol=1e-4, rtol=1e-5)
    with torch.no_grad():  # the inference path (no autograd function)
        torch.testing.assert_close(conv3x3(x, weight, bias), F.conv3d(x, weight, bias, padding=1), atol=1e-4, rtol=1e-5)
        torch.testing.assert_close(conv3x3(x, weight, None), F.conv3d(x, weight, None, padding=1), atol=1e-4, rtol=1e-5)


@pytest.mark.parametrize("block", [1, 7, 64, 100_000])  # one row per block, blocks that do not divide, one block
def test_conv3x3_weight_gradient_by_blocks_equals_conv3d(block):
    from gdna_cli.model.nets.conv import weight_gradient

    g = torch.Generator().manual_seed(3)
    x = torch.randn(2, 4, 5, 3, 6, generator=g).contiguous(memory_format=torch.channels_last_3d)
    weight = torch.randn(3, 4, 3, 3, 3, generator=g, requires_grad=True)
    out_grad = torch.randn(2, 3, 5, 3, 6, generator=g)
    F.conv3d(x, weight, None, padding=1).backward(out_grad)
    torch.testing.assert_close(weight_gradient(x, out_grad, block=block), weight.grad, atol=1e-4, rtol=1e-5)


def test_softplus_without_a_graph_matches_torch():
    from gdna_cli.model.nets.mlp import Softplus

    act = Softplus(beta=100.0)
    from gdna_cli.model.nets.mlp import SOFTPLUS_PIECE

    x = torch.cat([torch.linspace(-2, 2, SOFTPLUS_PIECE + 20001),  # two pieces
                   torch.tensor([0.0, 0.2, -0.2, 1e-8, -1e-8, 50.0, -50.0])]).reshape(2, -1)
    ref = torch.nn.functional.softplus(x.double(), 100.0)
    with torch.no_grad():
        fast = act(x)
    assert fast.dtype == torch.float32 and fast.shape == x.shape
    assert float((fast.double() - ref).abs().max()) < 2e-8  # torch's own float32 softplus is within 1.6e-8
    xg = x.clone().requires_grad_(True)  # with a graph: torch's (its gradient is sigmoid(beta x))
    act(xg).sum().backward()
    torch.testing.assert_close(xg.grad, torch.sigmoid(100.0 * x))
    assert act(x.bfloat16()).dtype == torch.bfloat16
