"""Pieces of the detail stage's caches (train/correspondences.py) that need no dataset."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from gdna_cli.config import DetailConfig
from gdna_cli.devmodels import TINY
from gdna_cli.model import deformer
from gdna_cli.model.fields import GDNAModel
from gdna_cli.render import CHANNEL_MAX, decode_normals, encode_normals
from gdna_cli.train.correspondences import (
    PosedSubject,
    block_average,
    correspond,
    correspondence_key,
    posed_query,
    ray_masks,
    real_normal_maps,
    skinning_grid,
)

BONES = ("Hips", "LeftUpLeg", "RightUpLeg", "LeftLeg", "RightLeg", "LeftArm", "RightArm", "LeftForeArm", "RightForeArm")


def subject_of(seed: int = 0):
    torch.manual_seed(seed)
    model = GDNAModel(TINY.model, len(BONES), 6, 1, BONES).eval()
    transforms = torch.eye(4).repeat(1, len(BONES), 1, 1)
    angle = torch.rand(len(BONES)) * 0.6
    transforms[0, :, 0, 0], transforms[0, :, 0, 1] = torch.cos(angle), -torch.sin(angle)
    transforms[0, :, 1, 0], transforms[0, :, 1, 1] = torch.sin(angle), torch.cos(angle)
    transforms[0, :, :3, 3] = 0.05 * torch.randn(len(BONES), 3)
    z = torch.randn(1, TINY.model.z_shape_dim) * 0.3
    with torch.no_grad():
        volume = model.features(z)
    return model, PosedSubject(transforms, torch.rand(1, 6), z, volume)


def test_posed_query_on_a_prebuilt_grid_is_the_models_posed_occupancy():
    model, subject = subject_of()
    x = torch.rand(3000, 3) * 0.8 - 0.4
    logits, roots, candidates = posed_query(model, subject, skinning_grid(model, subject), x)
    with torch.no_grad():
        reference = model.posed_occupancy(x[None], subject.transforms, subject.betas, subject.z_shape, subject.volume,
                                          with_gradients=False)
    assert torch.equal(roots.x, reference.roots.x)
    assert torch.allclose(logits, reference.logits[0], atol=1e-5)
    assert torch.allclose(candidates, reference.candidate_logits[0], atol=1e-5)


def test_correspond_picks_the_root_of_largest_occupancy_and_its_inverse_transpose():
    model, subject = subject_of(1)
    x = torch.rand(500, 3) * 0.8 - 0.4
    grid = skinning_grid(model, subject)
    canonical, valid, matrix, coarse = correspond(model, subject, x, grid)
    _, roots, logits = posed_query(model, subject, grid, x)
    best = logits.argmax(-1)
    expect = roots.x[0, torch.arange(500), best]
    assert valid.float().mean() > 0.5
    # the grid's root of largest occupancy, refined on the skinning field: near it (this random tiny model's 16 x 4 x 16
    # grid is coarse: up to 5.4 cm), and a root of the field itself where the grid's root is not
    assert float((canonical[valid] - expect[valid]).norm(dim=-1).max()) < 0.1
    with torch.no_grad():
        weights = model.skinning_weights(canonical[None], subject.betas, subject.z_shape)
        skinned = deformer.skin_points(canonical[None], weights, subject.transforms)[0]
        grid_skinned = deformer.skin_points(expect[None], model.skinning_weights(expect[None], subject.betas,
                                                                                 subject.z_shape), subject.transforms)[0]
    residual, grid_residual = (skinned - x).norm(dim=-1)[valid], (grid_skinned - x).norm(dim=-1)[valid]
    assert float((residual < model.broyden.tol).float().mean()) > 0.99 > float((grid_residual < model.broyden.tol).float().mean())
    # M = R^-T: M^T R = I for the blended rotation R at the root
    w = model.skinning_weights(canonical[None], subject.betas, subject.z_shape).detach()
    rot = (w[0] @ subject.transforms[0, :, :3, :3].reshape(len(BONES), 9)).reshape(-1, 3, 3)
    eye = matrix.transpose(-1, -2) @ rot
    assert torch.allclose(eye[valid], torch.eye(3).expand(int(valid.sum()), 3, 3), atol=1e-4)
    assert torch.allclose(coarse[valid].norm(dim=-1), torch.ones(int(valid.sum())), atol=1e-5)


def test_real_maps_keep_fully_covered_pixels_and_average_blocks():
    n = np.zeros((1, 8, 8, 3))
    n[0, :, :4] = (0.0, 0.0, 1.0)  # left half faces the camera
    n[0, :, 4:] = (0.6, 0.0, 0.8)
    image = np.rint(encode_normals(n) * CHANNEL_MAX).astype(np.uint8)
    image[0, :, 6:] = 0  # background on the right
    image[0, 0, 0] = (image[0, 0, 0] * 0.5).astype(np.uint8)  # a multisampled edge pixel: half covered, darker
    normals, mask = real_normal_maps(image, 4, None, "length")
    assert mask[0].tolist() == [[True, True, True, False]] * 4
    assert torch.allclose(normals[0, 1, 0], torch.tensor([0.0, 0.0, 1.0]), atol=0.01)
    assert torch.allclose(normals[0, 1, 2], torch.tensor([0.6, 0.0, 0.8]), atol=0.01)
    assert torch.allclose(normals[0, 0, 0], torch.tensor([0.0, 0.0, 1.0]), atol=0.01)  # the dark pixel left out
    assert float(normals[0, :, 3].abs().sum()) == 0.0


def test_block_average_keeps_half_covered_blocks_with_their_mean_direction():
    n = torch.zeros(1, 4, 4, 3)
    n[0, :, :, 2] = 1.0
    n[0, 0, 1] = torch.tensor([0.6, 0.0, 0.8])
    m = torch.zeros(1, 4, 4, dtype=torch.bool)
    m[0, :2, :2] = True  # a full block
    m[0, 2, 2:] = True  # half a block: kept
    m[0, 0, 2] = True  # a quarter: background
    out, mask = block_average(n, m, 2)
    assert mask[0].tolist() == [[True, False], [False, True]]
    expected = torch.nn.functional.normalize(torch.tensor([0.6, 0.0, 3.8]), dim=0)
    assert torch.allclose(out[0, 0, 0], expected, atol=1e-6)
    assert torch.allclose(out[0, 1, 1], torch.tensor([0.0, 0.0, 1.0]))
    assert float(out[0, 0, 1].abs().sum()) == 0.0 and float(out[0, 1, 0].abs().sum()) == 0.0
    # one pixel per block: the map itself
    same, same_mask = block_average(n, m, 1)
    assert torch.equal(same_mask, m) and torch.allclose(same[m], torch.nn.functional.normalize(n[m], dim=-1))


def test_interior_coverage_keeps_short_interior_normals_and_drops_pixels_touching_the_background():
    n = np.zeros((1, 8, 8, 3))
    n[0, :, :6] = (0.0, 0.0, 1.0)
    image = np.rint(encode_normals(n) * CHANNEL_MAX).astype(np.uint8)
    image[0, :, 6:] = 0  # background on the right
    image[0, 3, 2] = (image[0, 3, 2] * 0.8).astype(np.uint8)  # an interior crease: interpolated, shorter normal
    _, length = real_normal_maps(image, 8, 1, "length")
    normals, interior = real_normal_maps(image, 8, 1)
    assert not bool(length[0, 3, 2]) and bool(interior[0, 3, 2])
    assert torch.allclose(normals[0, 3, 2].norm(), torch.tensor(1.0))
    assert bool(length[0, :, 5].all()) and not bool(interior[0, :, 5].any())  # next to the background
    assert bool(interior[0, :, :5].all())


def test_real_maps_sampled_one_pixel_per_ray_or_as_blocks():
    rng = np.random.default_rng(0)
    n = rng.normal(size=(1, 8, 8, 3))
    n[..., 2] = np.abs(n[..., 2]) + 1.0
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    image = np.rint(encode_normals(n) * CHANNEL_MAX).astype(np.uint8)
    point, point_mask = real_normal_maps(image, 4, 1)
    decoded = torch.nn.functional.normalize(torch.from_numpy(decode_normals(image)), dim=-1)
    assert bool(point_mask.all()) and torch.allclose(point[0], decoded[0, 1::2, 1::2], atol=1e-6)
    box, _ = real_normal_maps(image, 4)
    two, _ = real_normal_maps(image, 4, 2)
    assert torch.allclose(box, two) and not torch.allclose(box, point, atol=1e-3)
    assert float((point[0] - box[0]).norm(dim=-1).mean()) > 0.05  # one pixel of each block, not their mean
    with pytest.raises(ValueError, match="samples per pixel side"):
        real_normal_maps(image, 4, 3)


def test_ray_masks_grow_the_silhouette_by_a_pixel():
    m = torch.zeros(1, 5, 5, dtype=torch.bool)
    m[0, 2, 2] = True
    grown = ray_masks(m, shared_mask=True)
    assert int(grown.sum()) == 9 and bool(grown[0, 1:4, 1:4].all())
    assert ray_masks(m, shared_mask=False) is None


def test_the_key_follows_what_shapes_an_entry():
    d = DetailConfig()
    key = correspondence_key("m", "s", d, 0)
    assert key == correspondence_key("m", "s", dataclasses.replace(d, lr=1.0), 0)  # training settings do not matter
    for other in (correspondence_key("m2", "s", d, 0), correspondence_key("m", "s2", d, 0), correspondence_key("m", "s", d, 1),
                  correspondence_key("m", "s", dataclasses.replace(d, march_steps=64), 0)):
        assert other != key
