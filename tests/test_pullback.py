"""Canonical points labelled by the scan at their forward-skinned images (gdna_cli.train.pullback)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from gdna_cli.config import CPU_SMALL, CanonicalSampling, load_config
from gdna_cli.train.pullback import SurfaceVote, canonical_samples, pullback_loss


def sphere_surface(n: int, radius: float, center=(0.0, 0.0, 0.0), seed: int = 0):
    rng = np.random.default_rng(seed)
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return np.asarray(center) + radius * normals, normals


def test_surface_vote_tells_inside_from_outside_of_a_sphere():
    config = CanonicalSampling(surface_points=4000)
    vote = SurfaceVote([lambda: sphere_surface(5000, 0.3), lambda: sphere_surface(5000, 0.3, (1.0, 0.0, 0.0))], config)
    rng = np.random.default_rng(1)
    points = rng.uniform(-0.6, 0.6, (2, 3000, 3))
    points[1, :, 0] += 1.0
    got = vote.inside([0, 1], points)
    truth = np.stack([np.linalg.norm(points[0], axis=1) < 0.3, np.linalg.norm(points[1] - [1.0, 0, 0], axis=1) < 0.3])
    # away from the surface the vote is exact; within a few mm of it, samples are too sparse to say
    clear = np.abs(np.stack([np.linalg.norm(points[0], axis=1), np.linalg.norm(points[1] - [1.0, 0, 0], axis=1)]) - 0.3) > 0.01
    assert truth[clear].any() and (~truth[clear]).any()
    assert (got[clear] == truth[clear]).all()
    # scans are told apart: scan 0's points against scan 1's sphere are all outside
    assert not vote.inside([1], points[:1]).any()


def test_canonical_samples_lie_around_the_body_and_in_the_box():
    config = CanonicalSampling(count=400, body_sigma=0.05, uniform_fraction=0.25)
    body = torch.rand(2, 100, 3) * 0.2
    box_min, box_max = torch.tensor([-0.5, -0.5, -0.5]), torch.tensor([0.5, 0.5, 0.5])
    g = torch.Generator().manual_seed(0)
    x, distance = canonical_samples(body, box_min, box_max, config, g)
    assert x.shape == (2, 400, 3) and distance.shape == (2, 400)
    assert bool((x >= box_min).all() and (x <= box_max).all())
    near = distance[:, :300]
    assert bool(torch.isfinite(near).all()) and bool(torch.isinf(distance[:, 300:]).all())
    # each near point is within its offset of some body vertex
    closest = torch.cdist(x[:, :300], body).min(-1).values
    assert bool((closest <= near + 1e-6).all())
    assert 0.05 < float(near.mean()) < 0.1  # the mean norm of a 3-d Gaussian of sigma 0.05 is 0.08
    x2, _ = canonical_samples(body, box_min, box_max, config, torch.Generator().manual_seed(0))
    assert torch.equal(x, x2)


def _tiny_core():
    from gdna_cli.model.fields import GDNAModel

    names = ("Hips", "LeftUpLeg", "RightUpLeg", "LeftArm", "RightArm")
    model = dataclasses.replace(CPU_SMALL.model, generator_channels=(8, 8, 8), generator_base=(4, 1, 4), occupancy_width=32,
                                occupancy_depth=3, skinning_width=16, skinning_depth=2, warp_width=16, warp_depth=2,
                                shared_grid_channels=0, init_bones=names)
    torch.manual_seed(0)
    return GDNAModel(model, len(names), 6, 2, names)


@pytest.mark.parametrize("reach", [0.2, 0.0])
def test_pullback_loss_trains_the_occupancy_only_and_honours_the_reach(reach):
    """Identity bone transforms: a canonical point's posed image is itself, so the labels are the sphere's."""
    core = _tiny_core()
    config = CanonicalSampling(count=512, body_sigma=0.15, inside_reach=reach, surface_points=4000)
    vote = SurfaceVote([lambda: sphere_surface(5000, 0.25)] * 2, config)
    index = torch.tensor([0, 1])
    betas = torch.zeros(2, 6)
    z = core.z_shape(index)
    volume = core.features(z)
    transforms = torch.eye(4).expand(2, 5, 4, 4).clone()
    body = sphere_surface(200, 0.2, seed=3)[0]
    body = torch.from_numpy(np.stack([body, body])).float()
    loss, inside = pullback_loss(core, index, betas, z, volume, transforms, body, vote, config,
                                 torch.Generator().manual_seed(0))
    assert torch.isfinite(loss) and float(loss.detach()) > 0
    if reach == 0.0:
        assert float(inside) == 0.0  # outside labels only
    else:
        assert 0.1 < float(inside) < 0.9
    loss.backward()
    assert float(sum(p.grad.abs().sum() for p in core.occupancy.parameters() if p.grad is not None)) > 0
    assert all(p.grad is None for p in core.skinning.parameters())  # the labels' posing carries no gradient


def test_canonical_sampling_is_off_by_default_and_reads_from_toml(tmp_path):
    assert CPU_SMALL.train.canonical_sampling.count == 0
    path = tmp_path / "c.toml"
    path.write_text('preset = "cpu-small"\n[train.canonical_sampling]\ncount = 256\ninside_reach = 0.1\n')
    cfg = load_config(str(path))
    assert cfg.train.canonical_sampling == CanonicalSampling(count=256, inside_reach=0.1)
