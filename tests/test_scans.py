"""Tests for gdna_cli.data.scans: the dataset folder, sample caches and the training dataset."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from gdna_cli.data import scans
from gdna_cli.data.params import ScanParams, write_params
from gdna_cli.data.scans import (
    SamplingConfig,
    ScanDataset,
    cache_path,
    compute_scan_cache,
    list_scans,
    load_scan_mesh,
    make_loader,
    prepare_dataset,
    sample_surface,
    set_loader_epoch,
    survey_scans,
)
from gdna_cli.errors import GdnaError

# Small caches keep the suite fast: 5k points per set, no normal maps unless a test asks.
SMALL = SamplingConfig(scale=0.05, views=0)
KEY = "ab" * 32  # a syntactically valid cache key for direct compute_scan_cache calls
# Required agreement of cached labels with an independent inside test.
LABEL_AGREEMENT = 0.995


# --------------------------------------------------------------------------- helpers


def _pose(seed: int, num_bones: int) -> ScanParams:
    rng = np.random.default_rng(seed)
    return ScanParams(
        rig="cmu_mb",
        betas=rng.uniform(0.2, 0.8, 6).astype(np.float32),
        rotvec=rng.normal(0.0, 0.15, (num_bones, 3)).astype(np.float32),
        transl=rng.normal(0.0, 0.05, 3).astype(np.float32),
    )


def _posed(body, params: ScanParams) -> np.ndarray:
    v = body.posed_vertices(
        torch.from_numpy(params.betas)[None], torch.from_numpy(params.rotvec)[None], torch.from_numpy(params.transl)[None]
    )
    return v[0].numpy()


def _write_scan(scans_dir: Path, scan_id: str, body, seed: int, params: ScanParams | None = None) -> ScanParams:
    scans_dir.mkdir(parents=True, exist_ok=True)
    params = params or _pose(seed, body.num_bones)
    mesh = trimesh.Trimesh(_posed(body, params), body.faces.numpy(), process=False)
    mesh.export(scans_dir / f"{scan_id}.ply")
    write_params(scans_dir / f"{scan_id}.npz", params)
    return params


def _dataset(tmp_path: Path, body, n: int) -> Path:
    data = tmp_path / "data"
    for i in range(n):
        _write_scan(data / "scans", f"s{i}", body, seed=i)
    return data


@pytest.fixture(scope="module")
def small_data(tmp_path_factory, body) -> Path:
    """Three posed Anny scans, cached with SMALL (shared by the read-only tests)."""
    data = _dataset(tmp_path_factory.mktemp("scans"), body, 3)
    prepare_dataset(data, SMALL, workers=1, progress=False)
    return data


def _renderer_or_skip() -> None:
    from gdna_cli import render

    try:
        render.select_platform()
        render._get_renderer(8)
    except render.RendererUnavailable as exc:
        pytest.skip(str(exc))


# --------------------------------------------------------------------------- config and listing


def test_rig_bone_count_matches_body(body) -> None:
    assert scans.RIG_NUM_BONES == body.num_bones


def test_config_scale_and_validation() -> None:
    cfg = SamplingConfig(scale=0.01)
    assert (cfg.cached_near, cfg.cached_uniform, cfg.cached_surface) == (1000, 1000, 1000)
    assert SamplingConfig().points_per_step == 2250
    with pytest.raises(GdnaError):
        SamplingConfig(near_sigma=0.0)
    # per-step counts do not change the cache
    assert SamplingConfig(near_per_step=10).cache_fields() == SamplingConfig().cache_fields()


def test_list_scans_skips_bad_entries(tmp_path: Path, body, caplog) -> None:
    data = tmp_path / "data"
    sd = data / "scans"
    _write_scan(sd, "good1", body, 1)
    _write_scan(sd, "good2", body, 2)
    _write_scan(sd, "noparams", body, 3)
    (sd / "noparams.npz").unlink()
    wrong = _pose(4, body.num_bones)
    _write_scan(sd, "wrongrig", body, 4, ScanParams("smpl", wrong.betas, wrong.rotvec, wrong.transl))
    nan_params = _write_scan(sd, "nanmesh", body, 5)
    verts = _posed(body, nan_params)
    verts[10] = np.nan
    trimesh.Trimesh(verts, body.faces.numpy(), process=False).export(sd / "nanmesh.ply")
    _write_scan(sd, "empty", body, 6)
    (sd / "empty.ply").unlink()
    (sd / "empty.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")  # vertices, no faces
    _write_scan(sd, "corrupt", body, 7)
    (sd / "corrupt.ply").write_bytes(b"ply\nformat garbage\n\x00\x01\x02")
    _write_scan(sd, "meshless", body, 8)
    (sd / "meshless.ply").unlink()
    (sd / "badparams.ply").write_bytes((sd / "good1.ply").read_bytes())
    (sd / "badparams.npz").write_bytes(b"not a zip")

    with caplog.at_level(logging.WARNING, logger="gdna_cli.data.scans"):
        entries = list_scans(data)
    assert [e.id for e in entries] == ["good1", "good2"]
    assert all(e.split == "train" and e.subject == e.id for e in entries)
    survey = survey_scans(data)
    skipped = {s.id: s.reason for s in survey.skipped}
    assert set(skipped) == {"noparams", "wrongrig", "nanmesh", "empty", "corrupt", "meshless", "badparams"}
    for scan_id, reason in skipped.items():
        assert scan_id in reason and "\n" not in reason  # names the file, one line
    assert "NaN" in skipped["nanmesh"] and "no triangle faces" in skipped["empty"]
    assert "rig" in skipped["wrongrig"] and "unreadable mesh" in skipped["corrupt"]
    text = caplog.text
    assert "2 usable scans, 7 skipped" in text
    assert all(f"{scan_id}" in text for scan_id in skipped)


def test_nothing_usable_is_one_line_error(tmp_path: Path, body) -> None:
    with pytest.raises(GdnaError, match="no scans/ folder"):
        list_scans(tmp_path)
    sd = tmp_path / "scans"
    _write_scan(sd, "a", body, 0)
    (sd / "a.ply").write_bytes(b"junk")
    with pytest.raises(GdnaError) as info:
        list_scans(tmp_path)
    assert "no usable scans" in str(info.value) and "\n" not in str(info.value)


def test_dataset_json_subjects_and_splits(tmp_path: Path, body) -> None:
    import json

    data = _dataset(tmp_path, body, 4)
    doc = {
        "format_version": 1,
        "ids": ["s0", "s1", "s2", "s3", "missing"],
        "subjects": {"s0": "alice", "s1": "alice", "s2": "bob"},
        "splits": {"train": ["s0", "s1"], "val": ["s2"], "test": ["s3", "missing"]},
    }
    (data / "dataset.json").write_text(json.dumps(doc))
    train = list_scans(data, split="train")
    assert [(e.id, e.subject) for e in train] == [("s0", "alice"), ("s1", "alice")]
    assert [(e.id, e.subject, e.split) for e in list_scans(data, split="test")] == [("s3", "s3", "test")]
    assert [s.id for s in survey_scans(data).skipped] == ["missing"]
    doc["splits"]["val"].append("s0")
    (data / "dataset.json").write_text(json.dumps(doc))
    with pytest.raises(GdnaError, match="in splits"):
        list_scans(data)
    (data / "dataset.json").write_text("{not json")
    with pytest.raises(GdnaError, match="not valid JSON"):
        list_scans(data)


def test_glb_is_turned_z_up(tmp_path: Path) -> None:
    box = trimesh.creation.box(extents=(1.0, 2.0, 3.0))  # x, y (glTF up), z (glTF front)
    box.export(tmp_path / "b.glb")
    v, f = load_scan_mesh(tmp_path / "b.glb")
    np.testing.assert_allclose(np.ptp(v, axis=0), [1.0, 3.0, 2.0], atol=1e-6)  # glTF y is our z
    assert len(f) == 12


# --------------------------------------------------------------------------- the cache


def test_cache_reused_then_invalidated(tmp_path: Path, body, monkeypatch) -> None:
    data = _dataset(tmp_path, body, 2)
    calls = []
    real = scans.compute_scan_cache
    monkeypatch.setattr(scans, "compute_scan_cache", lambda *a, **k: calls.append(a[0]) or real(*a, **k))
    first = prepare_dataset(data, SMALL, workers=1, progress=False)
    assert first.computed == ["s0", "s1"] and len(calls) == 2
    stamps = {i: cache_path(data, i).stat().st_mtime_ns for i in ("s0", "s1")}

    second = prepare_dataset(data, SMALL, workers=1, progress=False)
    assert second.computed == [] and second.reused == ["s0", "s1"] and len(calls) == 2
    assert {i: cache_path(data, i).stat().st_mtime_ns for i in ("s0", "s1")} == stamps

    mesh = trimesh.load(data / "scans" / "s1.ply", process=False)
    mesh.vertices = mesh.vertices + [0.0, 0.0, 0.01]
    mesh.export(data / "scans" / "s1.ply")
    third = prepare_dataset(data, SMALL, workers=1, progress=False)
    assert third.computed == ["s1"] and third.reused == ["s0"]
    assert cache_path(data, "s0").stat().st_mtime_ns == stamps["s0"]

    fourth = prepare_dataset(data, SamplingConfig(scale=0.04, views=0), workers=1, progress=False)
    assert fourth.computed == ["s0", "s1"]  # a different sampling config recomputes all


def test_corrupt_cache_is_recomputed(small_data: Path, tmp_path: Path) -> None:
    import shutil

    data = tmp_path / "copy"
    shutil.copytree(small_data, data)
    cache_path(data, "s2").write_bytes(b"truncated")
    summary = prepare_dataset(data, SMALL, workers=1, progress=False)
    assert summary.computed == ["s2"]


def test_cache_contents(small_data: Path) -> None:
    with np.load(cache_path(small_data, "s0"), allow_pickle=False) as c:
        assert c["near_points"].shape == (SMALL.cached_near, 3) and c["near_points"].dtype == np.float32
        assert c["near_occupancy"].shape == (SMALL.cached_near,)
        assert set(np.unique(c["near_occupancy"])) == {0.0, 1.0}
        assert c["uniform_points"].shape == (SMALL.cached_uniform, 3)
        lo, hi = c["uniform_box"]
        assert (c["uniform_points"] >= lo).all() and (c["uniform_points"] <= hi).all()
        np.testing.assert_allclose(np.linalg.norm(c["surface_normals"], axis=1), 1.0, atol=1e-5)
        assert c["normal_maps"].shape == (0, SMALL.view_size, SMALL.view_size, 3)
        # near points: about half inside; uniform box points: mostly outside the body
        assert 0.3 < c["near_occupancy"].mean() < 0.7
        assert c["uniform_occupancy"].mean() < 0.2


def test_cache_is_deterministic_and_parallel_matches_serial(small_data: Path, tmp_path: Path) -> None:
    """Spawned workers (each with its own OpenGL context when views > 0) write the same bytes."""
    import shutil

    from gdna_cli import render

    try:
        render.select_platform()
        cfg = SamplingConfig(scale=0.05, views=2, view_size=32)
    except render.RendererUnavailable:
        cfg = SMALL
    serial, parallel = tmp_path / "serial", tmp_path / "parallel"
    for data in (serial, parallel):
        shutil.copytree(small_data / "scans", data / "scans")
    prepare_dataset(serial, cfg, workers=1, progress=False)
    summary = prepare_dataset(parallel, cfg, workers=2, progress=False)
    assert sorted(summary.computed) == ["s0", "s1", "s2"]
    for i in summary.computed:
        assert cache_path(parallel, i).read_bytes() == cache_path(serial, i).read_bytes()
    if cfg is SMALL:
        assert cache_path(parallel, "s0").read_bytes() == cache_path(small_data, "s0").read_bytes()


def _write_mesh(path: Path, vertices: np.ndarray, faces: np.ndarray) -> Path:
    trimesh.Trimesh(vertices, faces, process=False).export(path)
    return path


def test_labels_match_analytic_box(tmp_path: Path) -> None:
    half = np.array([0.3, 0.2, 0.5])
    box = trimesh.creation.box(extents=2 * half)
    cfg = SamplingConfig(scale=0.2, views=0)
    c = compute_scan_cache(_write_mesh(tmp_path / "box.ply", box.vertices, box.faces), cfg, KEY)
    for name in ("near", "uniform"):
        pts, occ = c[f"{name}_points"], c[f"{name}_occupancy"]
        truth = (np.abs(pts) < half).all(axis=1)
        assert (truth == (occ > 0.5)).mean() > LABEL_AGREEMENT, name


def test_labels_match_signed_distance_on_body(tmp_path: Path, body) -> None:
    import igl

    v = _posed(body, _pose(0, body.num_bones)).astype(np.float64)
    f = body.faces.numpy()
    c = compute_scan_cache(_write_mesh(tmp_path / "b.ply", v, f), SMALL, KEY)
    pts = np.concatenate([c["near_points"], c["uniform_points"]]).astype(np.float64)
    occ = np.concatenate([c["near_occupancy"], c["uniform_occupancy"]]) > 0.5
    sd = igl.signed_distance(pts, v, f, sign_type=igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL)[0]
    assert ((sd < 0) == occ).mean() > LABEL_AGREEMENT


def test_labels_robust_to_a_hole(tmp_path: Path, body) -> None:
    import igl

    v = _posed(body, _pose(1, body.num_bones)).astype(np.float64)
    f = body.faces.numpy()
    # Open a hole: drop the faces around one vertex of the torso and its neighbours.
    centre = int(np.argmin(np.linalg.norm(v - v.mean(axis=0), axis=1)))
    ring = np.isin(f, f[(f == centre).any(axis=1)].ravel()).any(axis=1)
    assert 5 < ring.sum() < 100
    holed = f[~ring]
    assert not trimesh.Trimesh(v, holed, process=False).is_watertight
    c = compute_scan_cache(_write_mesh(tmp_path / "h.ply", v, holed), SMALL, KEY)
    pts = np.concatenate([c["near_points"], c["uniform_points"]]).astype(np.float64)
    occ = np.concatenate([c["near_occupancy"], c["uniform_occupancy"]]) > 0.5
    truth = igl.signed_distance(pts, v, f, sign_type=igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL)[0] < 0
    assert (truth == occ).mean() > 0.99


def _uneven_plane() -> tuple[np.ndarray, np.ndarray]:
    """A 1 m square: its left half (x < 0) is a fine 60 x 120 grid, its right half 2 triangles."""
    nx, ny = 60, 120
    xs, ys = np.meshgrid(np.linspace(-0.5, 0.0, nx + 1), np.linspace(-0.5, 0.5, ny + 1), indexing="ij")
    grid = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], axis=1)
    idx = np.arange(xs.size).reshape(nx + 1, ny + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    fine = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    right = np.array([[0.0, -0.5, 0.0], [0.5, -0.5, 0.0], [0.5, 0.5, 0.0], [0.0, 0.5, 0.0]])
    k = len(grid)
    coarse = np.array([[k, k + 1, k + 2], [k, k + 2, k + 3]])
    return np.concatenate([grid, right]), np.concatenate([fine, coarse])


def test_surface_samples_are_area_uniform(tmp_path: Path) -> None:
    v, f = _uneven_plane()
    assert (v[:, 0] <= 0).mean() > 0.99  # vertex density is very uneven
    rng = np.random.default_rng(0)
    pts, _, _ = sample_surface(v, f, 20_000, rng)
    assert abs((pts[:, 0] < 0).mean() - 0.5) < 0.02
    c = compute_scan_cache(_write_mesh(tmp_path / "plane.ply", v, f), SamplingConfig(scale=0.2, views=0), KEY)
    for name in ("near_points", "surface_points"):
        left = (c[name][:, 0] < 0).mean()
        assert abs(left - 0.5) < 0.02, name
        # and even along y inside each half
        hist, _ = np.histogram(c[name][c[name][:, 0] > 0.05, 1], bins=4, range=(-0.5, 0.5))
        assert hist.min() > 0.8 * hist.mean()


def test_no_partial_file_after_interrupt(tmp_path: Path, body, monkeypatch) -> None:
    data = _dataset(tmp_path, body, 1)
    real = np.lib.format.write_array
    calls = {"n": 0}

    def failing(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 4:  # part of the archive is already written
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(np.lib.format, "write_array", failing)
    with pytest.raises(KeyboardInterrupt):
        prepare_dataset(data, SMALL, workers=1, progress=False)
    assert calls["n"] == 4
    assert list((data / "cache").iterdir()) == []  # no entry, no temp file
    monkeypatch.setattr(np.lib.format, "write_array", real)
    assert prepare_dataset(data, SMALL, workers=1, progress=False).computed == ["s0"]


def test_bad_mesh_found_while_caching_is_skipped(tmp_path: Path, body, caplog) -> None:
    data = _dataset(tmp_path, body, 2)
    (data / "scans" / "s1.ply").write_bytes(b"ply\ngarbage")
    with caplog.at_level(logging.WARNING, logger="gdna_cli.data.scans"):
        summary = prepare_dataset(data, SMALL, workers=1, progress=False)
    assert [e.id for e in summary.entries] == ["s0"] and [s.id for s in summary.skipped] == ["s1"]
    assert "s1.ply" in caplog.text
    assert not cache_path(data, "s1").exists()


# --------------------------------------------------------------------------- normal maps


def test_normal_maps_match_reference_renderer(tmp_path: Path, body) -> None:
    _renderer_or_skip()
    from gdna_cli import render

    v = _posed(body, _pose(2, body.num_bones)).astype(np.float64)
    f = body.faces.numpy()
    cfg = SamplingConfig(scale=0.02, views=4, view_size=64)
    c = compute_scan_cache(_write_mesh(tmp_path / "b.ply", v, f), cfg, KEY)
    assert c["normal_maps"].shape == (4, 64, 64, 3) and c["normal_maps"].dtype == np.uint8
    np.testing.assert_allclose(c["view_yaws_deg"], [0, 90, 180, 270])
    frame = (c["view_center"].astype(np.float64), float(c["view_half_extent"]))
    for i, yaw in enumerate(c["view_yaws_deg"]):
        ref = render.render_normal_map(v, f, yaw_deg=float(yaw), size=64, frame=frame)
        ours = c["normal_maps"][i]
        mask_ref, mask_ours = ref.any(axis=-1), ours.any(axis=-1)
        assert (mask_ref != mask_ours).mean() < 0.001
        diff = np.abs(ref.astype(int) - ours.astype(int)).max(axis=-1)[mask_ref | mask_ours]
        # Sub-pixel triangles: multisampled attributes are extrapolated and clamped, in both
        # renderers differently, so a few edge pixels differ by more than quantisation.
        assert diff.mean() < 1.0 and np.percentile(diff, 95) <= 2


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
def small_ds(small_data: Path, body) -> ScanDataset:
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


def test_bone_transforms_reproduce_scan(small_ds: ScanDataset, small_data: Path, body) -> None:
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
