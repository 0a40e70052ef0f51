"""Tests for gdna_cli.data.cache: sampling configuration, surface sampling and sample caches.

``SMALL``, ``KEY``, ``_write_mesh`` and the ``small_data`` fixture are shared with
test_dataset.py and test_render.py.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
import trimesh
from test_scans import _dataset, _pose, _posed

from gdna_cli.data import cache
from gdna_cli.data.cache import SamplingConfig, cache_path, compute_scan_cache, prepare_dataset
from gdna_cli.errors import GdnaError
from gdna_cli.geometry import sample_surface

# Small caches keep the suite fast: 5k points per set, no normal maps unless a test asks.
SMALL = SamplingConfig(scale=0.05, views=0)
KEY = "ab" * 32  # a syntactically valid cache key for direct compute_scan_cache calls
# Required agreement of cached labels with an independent inside test.
LABEL_AGREEMENT = 0.995


# --------------------------------------------------------------------------- helpers


@pytest.fixture(scope="module")
def small_data(tmp_path_factory, body) -> Path:
    """Three posed Anny scans, cached with SMALL (shared by the read-only tests)."""
    data = _dataset(tmp_path_factory.mktemp("scans"), body, 3)
    prepare_dataset(data, SMALL, workers=1, progress=False)
    return data


def _write_mesh(path: Path, vertices: np.ndarray, faces: np.ndarray) -> Path:
    trimesh.Trimesh(vertices, faces, process=False).export(path)
    return path


# --------------------------------------------------------------------------- configuration


def test_config_scale_and_validation() -> None:
    cfg = SamplingConfig(scale=0.01)
    assert (cfg.cached_near, cfg.cached_uniform, cfg.cached_surface) == (1000, 1000, 1000)
    assert SamplingConfig().points_per_step == 2250
    with pytest.raises(GdnaError):
        SamplingConfig(near_sigma=0.0)
    # per-step counts do not change the cache
    assert SamplingConfig(near_per_step=10).cache_fields() == SamplingConfig().cache_fields()


# --------------------------------------------------------------------------- the cache


def test_cache_reused_then_invalidated(tmp_path: Path, body, monkeypatch) -> None:
    data = _dataset(tmp_path, body, 2)
    calls = []
    real = cache.compute_scan_cache
    monkeypatch.setattr(cache, "compute_scan_cache", lambda *a, **k: calls.append(a[0]) or real(*a, **k))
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
    with caplog.at_level(logging.WARNING, logger="gdna_cli.data.cache"):
        summary = prepare_dataset(data, SMALL, workers=1, progress=False)
    assert [e.id for e in summary.entries] == ["s0"] and [s.id for s in summary.skipped] == ["s1"]
    assert "s1.ply" in caplog.text
    assert not cache_path(data, "s1").exists()
