"""Tests for gdna_cli.data.dataset: the training dataset and its loaders."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from test_cache import SMALL, small_data  # noqa: F401  (small_data: a module-scoped fixture)
from test_scans import _dataset

from gdna_cli.data.cache import SamplingConfig
from gdna_cli.data.dataset import ScanDataset, make_loader, set_loader_epoch
from gdna_cli.data.scans import load_scan_mesh
from gdna_cli.errors import GdnaError

# --------------------------------------------------------------------------- helpers


def _renderer_or_skip() -> None:
    from gdna_cli import render

    try:
        render.select_platform()
        render._get_renderer(8)
    except render.RendererUnavailable as exc:
        pytest.skip(str(exc))


# --------------------------------------------------------------------------- the fine stage


def test_fine_stage_sample(tmp_path: Path, body) -> None:
    _renderer_or_skip()
    data = _dataset(tmp_path, body, 1)
    cfg = SamplingConfig(scale=0.02, views=3, view_size=32, surface_per_step=500)
    ds = ScanDataset(data, config=cfg, include_normals=True, body=body, progress=False)
    s = ds[0]
    assert s["surface_points"].shape == (500, 3) and s["surface_normals"].shape == (500, 3)
    assert s["normal_map"].shape == (32, 32, 3) and s["normal_map"].dtype == torch.uint8
    assert float(s["view_yaw_deg"]) in (0.0, 120.0, 240.0)
    assert s["view_center"].shape == (3,) and float(s["view_half_extent"]) > 0


# --------------------------------------------------------------------------- the dataset


@pytest.fixture(scope="module")
def small_ds(small_data: Path, body) -> ScanDataset:  # noqa: F811  (small_data: the fixture imported above)
    return ScanDataset(small_data, config=SMALL, body=body, seed=7, repeats=2, prepare=False)


def _equal(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_sample_shapes(small_ds: ScanDataset, body) -> None:
    s = small_ds[4]
    j = body.num_bones
    assert len(small_ds) == 6 and int(s["index"]) == 1  # item 4 is scan 1 (3 scans x 2 repeats)
    assert s["points"].shape == (2250, 3) and s["points"].dtype == torch.float32
    assert s["occupancy"].shape == (2250,)
    assert s["betas"].shape == (6,) and s["rotvec"].shape == (j, 3) and s["transl"].shape == (3,)
    assert s["bone_transforms"].shape == (j, 4, 4) and s["rest_joints"].shape == (j, 3)
    assert 0.2 < float(s["occupancy"][:2000].mean()) < 0.8


def test_sampling_determinism(small_ds: ScanDataset) -> None:
    small_ds.set_epoch(0)
    a, b, other = small_ds[1], small_ds[1], small_ds[4]
    assert _equal(a, b)
    assert not torch.equal(a["points"], small_ds[2]["points"])  # other index
    assert not torch.equal(small_ds[0]["points"], small_ds[3]["points"])  # same scan, other repeat
    small_ds.set_epoch(1)
    assert not torch.equal(small_ds[1]["points"], a["points"])  # other epoch
    small_ds.set_epoch(0)
    assert _equal(small_ds[4], other)


def _batches(loader, epoch: int) -> list[dict]:
    set_loader_epoch(loader, epoch)
    return list(loader)


def test_loader_workers_do_not_change_samples(small_ds: ScanDataset) -> None:
    serial = _batches(make_loader(small_ds, batch_size=2, shuffle=True, seed=3, num_workers=0), 1)
    parallel = _batches(make_loader(small_ds, batch_size=2, shuffle=True, seed=3, num_workers=2), 1)
    assert len(serial) == 3 and all(_equal(x, y) for x, y in zip(serial, parallel))
    again = _batches(make_loader(small_ds, batch_size=2, shuffle=True, seed=3, num_workers=0), 2)
    assert not torch.equal(serial[0]["points"], again[0]["points"])


def test_ranks_see_the_same_samples(small_ds: ScanDataset) -> None:
    """Each item depends on (seed, epoch, index) only: two ranks together give the one-rank items."""
    from torch.utils.data import DistributedSampler

    small_ds.set_epoch(5)
    for rank in range(2):
        sampler = DistributedSampler(small_ds, num_replicas=2, rank=rank, shuffle=True, seed=3)
        sampler.set_epoch(5)
        order = list(sampler)
        loader = torch.utils.data.DataLoader(small_ds, batch_size=len(order), sampler=sampler)
        batch = next(iter(loader))
        expected = torch.stack([small_ds[i]["points"] for i in order])
        assert torch.equal(batch["points"], expected)
    small_ds.set_epoch(0)


def test_bone_transforms_reproduce_scan(small_ds: ScanDataset, small_data: Path, body) -> None:  # noqa: F811
    from gdna_cli.body import linear_blend_skinning

    rest = body.rest(small_ds.betas).vertices  # (N, V, 3)
    posed = linear_blend_skinning(rest, body.skinning_weights, small_ds.bone_transforms)
    for i, entry in enumerate(small_ds.entries):
        scan, _ = load_scan_mesh(small_data / "scans" / f"{entry.id}.ply")
        np.testing.assert_allclose(posed[i].numpy(), scan, atol=1e-5)
    np.testing.assert_allclose(small_ds.rest_joints.numpy(), body.rest(small_ds.betas).joints.numpy(), atol=1e-6)


def test_dataset_without_cache_refuses_when_not_preparing(tmp_path: Path, body) -> None:
    data = _dataset(tmp_path, body, 1)
    with pytest.raises(GdnaError, match="no up-to-date cache"):
        ScanDataset(data, config=SMALL, body=body, prepare=False)


def test_subset_keeps_the_chosen_scans_with_their_params_and_caches(small_ds: ScanDataset) -> None:
    import numpy as np

    assert small_ds.num_scans >= 2
    pick = [small_ds.num_scans - 1, 0]
    part = small_ds.subset(pick)
    assert part.ids == [small_ds.ids[i] for i in pick] and part.num_scans == 2 and small_ds.num_scans > 1
    for name in ("betas", "rotvec", "transl", "rest_joints", "bone_transforms"):
        assert torch.equal(getattr(part, name), getattr(small_ds, name)[pick])
    assert part.cache_paths == {i: small_ds.cache_paths[i] for i in part.ids}
    for j, i in enumerate(pick):  # the cached arrays of each position are its own scan's
        assert np.array_equal(part._arrays(j)["near_points"], small_ds._arrays(i)["near_points"])
