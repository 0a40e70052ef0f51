"""Sampling: latent and betas draws, MISE meshing of a model's canonical occupancy, vertex queries, avatars."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import trimesh

from gdna_cli.errors import GdnaError
from gdna_cli.formats.modelfile import load_model_file
from gdna_cli.inference import (
    InferenceConfig,
    draw_betas,
    draw_latent,
    extract_canonical_mesh,
    mise_steps,
    parse_shard,
    sample_avatar,
    sample_rng,
    shard_indices,
)

LOW = InferenceConfig(resolution=64)


@pytest.fixture(scope="module")
def modelfile(dev_model_file):
    return load_model_file(dev_model_file)


@pytest.fixture(scope="module")
def avatar(modelfile, body):
    return sample_avatar(modelfile, body, 0, 7, config=LOW)


def test_resolution_must_be_a_power_of_two_multiple_of_the_base():
    assert mise_steps(InferenceConfig(resolution=256)) == 5
    assert mise_steps(InferenceConfig(resolution=8)) == 0
    for bad in (100, 4, 0, 48):
        with pytest.raises(GdnaError, match="power of two"):
            mise_steps(InferenceConfig(resolution=bad))


def test_latent_draws_follow_the_gaussian_and_the_truncation():
    g = {"mean": torch.full((64,), 0.3), "std": torch.full((64,), 2.0)}
    draws = np.stack([draw_latent(g, sample_rng(1, k), None) for k in range(400)])
    assert abs(draws.mean() - 0.3) < 0.05 and abs(draws.std() - 2.0) < 0.05
    trunc = np.stack([draw_latent(g, sample_rng(1, k), 0.5) for k in range(50)])
    assert np.abs((trunc - 0.3) / 2.0).max() <= 0.5 + 1e-6
    np.testing.assert_array_equal(draw_latent(g, sample_rng(3, 4), None), draw_latent(g, sample_rng(3, 4), None))
    assert not np.array_equal(draw_latent(g, sample_rng(3, 4), None), draw_latent(g, sample_rng(3, 5), None))


def test_betas_draws():
    one = np.array([[0.2, 0.3, 0.4, 0.5, 0.6, 0.7]])
    np.testing.assert_allclose(draw_betas(one, sample_rng(0, 0), LOW), one[0], atol=1e-6)
    rng = np.random.default_rng(0)
    many = np.clip(rng.normal(0.5, 0.15, (200, 6)), 0, 1)
    draws = np.stack([draw_betas(many, sample_rng(0, k), LOW) for k in range(300)])
    assert draws.min() >= 0 and draws.max() <= 1
    assert np.abs(draws.mean(0) - many.mean(0)).max() < 0.03


def test_sampled_avatar_is_a_closed_rigged_body(avatar, modelfile, body):
    from gdna_cli.geometry import vertex_normals

    mesh = trimesh.Trimesh(avatar.vertices, avatar.faces, process=False)
    assert mesh.is_watertight and mesh.volume > 0.02  # one closed component, outward (a body is ~0.07 m^3)
    assert len(trimesh.graph.connected_components(mesh.edges)) == 1
    lo, hi = modelfile.model.box_min.numpy(), modelfile.model.box_max.numpy()
    assert (avatar.vertices >= lo - 0.05).all() and (avatar.vertices <= hi + 0.05).all()
    assert np.abs(avatar.weights.sum(1) - 1).max() < 1e-5
    cos = (avatar.normals * vertex_normals(avatar.vertices, avatar.faces)).sum(1)
    assert np.median(cos) > 0.95
    # Weights follow the fitted body: vertices low on the left leg (+X, low Z) belong to left-leg bones.
    left_foot = (avatar.vertices[:, 0] > 0.2) & (avatar.vertices[:, 2] < avatar.vertices[:, 2].min() + 0.2)
    leg_bones = [body.bone_index(n) for n in ("LeftLeg", "LeftFoot", "LeftToeBase", "LeftUpLeg")]
    assert left_foot.sum() > 10 and np.isin(avatar.weights[left_foot].argmax(1), leg_bones).mean() > 0.8
    with torch.no_grad():
        rest = body.rest(torch.from_numpy(avatar.betas).float()[None])
    np.testing.assert_allclose(avatar.rest_joints, rest.joints[0].numpy(), atol=1e-6)
    assert avatar.z_shape.shape == (modelfile.config.model.z_shape_dim,)


def test_samples_are_reproducible_and_distinct(avatar, modelfile, body):
    again = sample_avatar(modelfile, body, 0, 7, config=LOW)
    np.testing.assert_array_equal(again.vertices, avatar.vertices)
    other = sample_avatar(modelfile, body, 1, 7, config=LOW)
    assert not np.array_equal(other.z_shape, avatar.z_shape)
    assert len(other.vertices) != len(avatar.vertices) or not np.allclose(other.vertices, avatar.vertices)


def test_given_betas_are_used(modelfile, body):
    betas = np.array([0.9, 0.5, 0.5, 0.5, 0.9, 0.5], np.float32)
    a = sample_avatar(modelfile, body, 0, 0, betas=betas, config=LOW)
    np.testing.assert_array_equal(a.betas.astype(np.float32), betas)


def test_mise_gives_the_dense_mesh(modelfile):
    m = modelfile.model
    betas, z = modelfile.train_betas[:1], modelfile.train_latents["z_shape"][:1]
    v_mise, f_mise, stats = extract_canonical_mesh(m, betas, z, LOW)
    v_dense, f_dense, dense = extract_canonical_mesh(m, betas, z, dataclasses.replace(LOW, base_resolution=64))
    # Three steps from 8^3 with surface tracking (issue 21): the dense grid's largest component, cell for cell.
    assert dense.queries == dense.dense_queries and stats.queries < dense.queries / 3
    from gdna_cli.evaluate.chamfer import chamfer

    assert len(f_mise) == len(f_dense) and chamfer(v_mise, f_mise, v_dense, f_dense) < 1e-6


def test_the_posed_surface_in_the_canonical_pose_is_the_canonical_mesh(modelfile, body):
    """MISE of the posed occupancy through the deformer, with every bone's transform the identity (the canonical
    pose), meshes the canonical surface; a translation moves it rigidly."""
    from gdna_cli.evaluate.chamfer import chamfer
    from gdna_cli.inference import posed_surface

    m = modelfile.model
    betas, z = modelfile.train_betas[:1], modelfile.train_latents["z_shape"][:1]
    canon, canon_f, _ = extract_canonical_mesh(m, betas, z, LOW)
    lo, hi = canon.min(0) - 0.1, canon.max(0) + 0.1
    identity = torch.eye(4).repeat(1, body.num_bones, 1, 1)
    posed, posed_f, stats = posed_surface(m, betas, z, identity, lo, hi, LOW)
    spacing = float((hi - lo).max()) / LOW.resolution
    assert stats.queries > 0 and len(posed_f) > 0
    assert chamfer(posed, posed_f, canon, canon_f) < spacing
    shift = torch.eye(4).repeat(1, body.num_bones, 1, 1)
    shift[..., :3, 3] = torch.tensor([0.3, -0.2, 0.1])
    moved, moved_f, _ = posed_surface(m, betas, z, shift, lo + [0.3, -0.2, 0.1], hi + [0.3, -0.2, 0.1], LOW)
    assert chamfer(moved - [0.3, -0.2, 0.1], moved_f, posed, posed_f) < 1e-3


def test_queries_do_not_depend_on_the_thread_count(modelfile):
    from gdna_cli.inference import feature_volume, occupancy_field

    m = modelfile.model
    betas, z = modelfile.train_betas[:1], modelfile.train_latents["z_shape"][:1]
    field = occupancy_field(m, betas, feature_volume(m, z), dataclasses.replace(LOW, chunk=1000))
    lo, hi = m.box_min.numpy(), m.box_max.numpy()
    points = lo + (hi - lo) * np.random.default_rng(0).random((5500, 3))
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = field(points)
        torch.set_num_threads(3)  # three Python threads over the six chunks
        three = field(points)
    finally:
        torch.set_num_threads(threads)
    np.testing.assert_array_equal(one, three)


def test_bf16_changes_the_mesh_by_under_a_millimetre(modelfile):
    from gdna_cli.evaluate.chamfer import chamfer

    m = modelfile.model
    betas, z = modelfile.train_betas[:1], modelfile.train_latents["z_shape"][:1]
    v32, f32, _ = extract_canonical_mesh(m, betas, z, LOW)
    v16, f16, _ = extract_canonical_mesh(m, betas, z, dataclasses.replace(LOW, bf16=True))
    assert chamfer(v32, f32, v16, f16) < 1e-3


def test_shards_partition_the_run():
    parts = [shard_indices(10, (i, 3)) for i in range(3)]
    assert sorted(sum(parts, [])) == list(range(10)) and parts[1] == [1, 4, 7]
    assert parse_shard(None) == (0, 1) and parse_shard("2/5") == (2, 5)
    for bad in ("5/5", "1", "a/b", "0/0", "-1/2"):
        with pytest.raises(GdnaError):
            parse_shard(bad)


def test_native_bf16_follows_the_cpu_flags(tmp_path):
    from gdna_cli.inference import native_bf16

    amx, plain = tmp_path / "amx", tmp_path / "plain"
    amx.write_text("flags\t\t: fpu avx512f amx_bf16 amx_tile\n")
    plain.write_text("flags\t\t: fpu sse2 avx2\n")
    cpu = torch.device("cpu")
    assert native_bf16(cpu, amx) and not native_bf16(cpu, plain)
    assert not native_bf16(cpu, tmp_path / "missing")  # not Linux: float32
