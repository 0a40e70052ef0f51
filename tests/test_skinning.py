"""The reposing kernel (gdna_cli.skinning) and its thread split (gdna_cli.threads)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gdna_cli.body import linear_blend_skinning
from gdna_cli.rotations import rotvec_to_matrix
from gdna_cli.skinning import SkinningConfig, blend_rows, frames_per_chunk, skin_frames
from gdna_cli.threads import run_ranges, split_ranges


def _case(v: int = 2500, j: int = 7, t: int = 5, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(v, 3, generator=g, dtype=torch.float64) - 0.5
    n = torch.nn.functional.normalize(torch.randn(v, 3, generator=g, dtype=torch.float64), dim=1)
    w = torch.softmax(3 * torch.randn(v, j, generator=g, dtype=torch.float64), 1)  # dense, as a network gives
    a = torch.eye(4, dtype=torch.float64).repeat(t, j, 1, 1)
    a[..., :3, :3] = rotvec_to_matrix(torch.randn(t, j, 3, generator=g, dtype=torch.float64))
    a[..., :3, 3] = torch.randn(t, j, 3, generator=g, dtype=torch.float64)
    return x, n, w, a


def test_blend_rows_layout():
    a = torch.arange(2 * 3 * 16, dtype=torch.float32).view(2, 3, 4, 4)
    rows = blend_rows(a).view(3, 4, 3, 2)  # (j, k, c, t)
    for t, j, c, k in [(0, 0, 0, 0), (1, 2, 2, 3), (0, 1, 1, 2)]:
        assert rows[j, k, c, t] == a[t, j, c, k]


def test_kernel_matches_float64_lbs_and_tiles_and_workers_agree():
    x, n, w, a = _case()
    ref = linear_blend_skinning(x[None].expand(len(a), -1, -1), w, a)
    rot = a.clone()
    rot[..., :3, 3] = 0
    ref_n = torch.nn.functional.normalize(linear_blend_skinning(n[None].expand(len(a), -1, -1), w, rot), dim=-1)
    f32 = [t.float() for t in (x, n, w, a)]
    small = SkinningConfig(tile=300)  # 2500 vertices: 9 tiles, the last one short
    pos, nrm = skin_frames(*f32, config=small, workers=1)
    assert pos.shape == nrm.shape == (5, 2500, 3)
    assert (pos.double() - ref).abs().max() < 2e-6
    assert (nrm.double() - ref_n).abs().max() < 2e-6
    assert (nrm.norm(dim=-1) - 1).abs().max() < 1e-6
    pos3, nrm3 = skin_frames(*f32, config=small, workers=3)  # tile boundaries fixed: bit-identical
    assert torch.equal(pos3, pos) and torch.equal(nrm3, nrm)
    into = (torch.full_like(pos, float("nan")), torch.full_like(nrm, float("nan")))
    skin_frames(*f32, config=small, workers=2, out=into)
    assert torch.equal(into[0], pos) and torch.equal(into[1], nrm)


def test_zero_normal_stays_finite():
    x, n, w, a = _case(v=10, t=2)
    n[3] = 0.0
    _, nrm = skin_frames(*(t.float() for t in (x, n, w, a)), workers=1)
    assert torch.isfinite(nrm).all() and (nrm[:, 3] == 0).all()


def test_frames_per_chunk_bounds_memory():
    config = SkinningConfig(frames=32, max_chunk_floats=6_000_000)
    assert frames_per_chunk(10_000, config) == 32
    assert frames_per_chunk(100_000, config) == 10  # 10 x 100k x 6 floats <= 6M
    assert frames_per_chunk(10_000_000, config) == 1


@pytest.mark.parametrize("total, parts, multiple", [(0, 2, 1), (1, 4, 1), (10, 3, 1), (2500, 2, 1024), (2500, 8, 1024)])
def test_split_ranges_cover_in_order(total, parts, multiple):
    ranges = split_ranges(total, parts, multiple)
    assert len(ranges) <= parts
    assert [i for a, b in ranges for i in range(a, b)] == list(range(total))
    assert all(a % multiple == 0 for a, _ in ranges)


def test_run_ranges_restores_threads_and_raises():
    before = torch.get_num_threads()
    seen = np.zeros(100, int)

    def fill(a, b):
        seen[a:b] += 1
        assert torch.get_num_threads() == 1

    run_ranges(fill, 100, 2)
    assert (seen == 1).all() and torch.get_num_threads() == before

    def boom(a, b):
        raise ValueError("stop")

    with pytest.raises(ValueError, match="stop"):
        run_ranges(boom, 100, 2)
    assert torch.get_num_threads() == before


@pytest.mark.parametrize("mode", ["no_grad", "enable_grad", "inference_mode"])
def test_run_ranges_workers_take_the_callers_autograd_mode(mode):
    weight = torch.ones(3, requires_grad=True)
    out = {}

    def record(a, b):
        out[a] = (weight * 2.0, torch.is_inference_mode_enabled())

    with getattr(torch, mode)():
        run_ranges(record, 100, 4, multiple=25)
    assert len(out) == 4  # four ranges, three of them on worker threads
    for y, inference in out.values():
        assert y.requires_grad == (mode == "enable_grad")  # a graph only where the caller records one
        assert inference == (mode == "inference_mode")


def test_iter_reposed_reuse_gives_the_same_frames(body):
    from gdna_cli.formats.avatar import body_avatar, iter_reposed, repose
    from gdna_cli.formats.poses import load_pose

    avatar = body_avatar(body)
    seq = load_pose("walk")
    whole, normals = repose(avatar, seq.rotvec[:7], seq.transl[:7])
    reused = [(v.copy(), n.copy()) for v, n in iter_reposed(avatar, seq.rotvec[:7], seq.transl[:7], chunk=3, reuse=True)]
    np.testing.assert_allclose(np.stack([v for v, _ in reused]), whole, atol=1e-6)
    np.testing.assert_allclose(np.stack([n for _, n in reused]), normals, atol=1e-6)


def test_run_chunks_keeps_its_chunks_for_any_worker_count():
    from gdna_cli.threads import run_chunks

    for workers in (1, 2, 3):
        seen: list[tuple[int, int]] = []
        run_chunks(lambda a, b, seen=seen: seen.append((a, b)), 10_000, 4096, workers)
        assert sorted(seen) == [(0, 4096), (4096, 8192), (8192, 10_000)]


@pytest.mark.parametrize("total", [1, 700, 1023, 1024, 4096, 4097, 8192, 17763, 74682])
def test_paired_chunk_gives_an_even_count_of_equal_chunks(total):
    from gdna_cli.threads import paired_chunk

    size = paired_chunk(total, 4096, 512)
    pieces = -(-total // size)
    assert size <= max(4096, total if total < 1024 else 0)
    if total < 1024:
        assert pieces == 1
    else:
        assert pieces % 2 == 0 and pieces >= 2
        assert total - (pieces - 1) * size >= size - pieces  # the last chunk is not a remnant
    assert paired_chunk(4097, 4096, 512) == 2049
