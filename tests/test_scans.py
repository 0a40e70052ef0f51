"""Tests for gdna_cli.data.scans: the dataset folder contract.

The dataset-writing helpers here (``_pose``, ``_posed``, ``_write_scan``, ``_dataset``) are
shared with test_cache.py, test_dataset.py and test_render.py.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from gdna_cli.data import scans
from gdna_cli.data.scans import list_scans, load_scan_mesh, survey_scans
from gdna_cli.errors import GdnaError
from gdna_cli.formats.params import ScanParams, write_params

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


# --------------------------------------------------------------------------- listing


def test_rig_bone_count_matches_body(body) -> None:
    assert scans.RIG_NUM_BONES == body.num_bones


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


# --------------------------------------------------------------------------- public names


def test_public_names_are_defined_here() -> None:
    """scans.py exports what it defines; names that moved to cache.py, dataset.py and render.py
    are imported from those modules (no forwarding from here)."""
    for name in scans.__all__:
        assert getattr(scans, name).__module__ == scans.__name__, name
    for moved in ("prepare_dataset", "ScanDataset", "render_normal_maps", "CACHE_FORMAT_VERSION"):
        assert not hasattr(scans, moved), moved
