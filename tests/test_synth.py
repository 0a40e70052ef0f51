"""Synthetic scans: determinism, resume, watertightness, GT consistency. Coarse voxels keep it fast."""

import dataclasses
import hashlib
import json

import numpy as np
import pytest
import torch
import trimesh

from gdna_cli.data.garments import LABEL
from gdna_cli.data.synth import SynthConfig, synthesize
from gdna_cli.errors import GdnaError
from gdna_cli.formats.params import read_params

FAST = SynthConfig(voxel=0.007)


def digest(folder):
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, body):
    out = tmp_path_factory.mktemp("synth") / "d"
    synthesize(out, subjects=3, poses_per_subject=2, seed=7, workers=1, config=FAST, progress=False)
    return out


def test_layout_and_splits(dataset):
    doc = json.loads((dataset / "dataset.json").read_text())
    assert len(doc["ids"]) == 6 and doc["seed"] == 7 and doc["generator"].startswith("gdna-synth")
    for sid in doc["ids"]:
        for path in (dataset / "scans" / f"{sid}.ply", dataset / "scans" / f"{sid}.npz", dataset / "gt" / f"{sid}.npz"):
            assert path.exists()
    splits = doc["splits"]
    assert sorted(sum(splits.values(), [])) == sorted(doc["ids"])
    # Split by subject: both poses of a subject are in the same split.
    for _name, ids in splits.items():
        for sid in ids:
            assert all(other in ids for other in doc["ids"] if doc["subjects"][other] == doc["subjects"][sid])
    assert all(len(splits[s]) > 0 for s in ("train", "val", "test"))


def test_split_fractions_of_zero_put_every_subject_in_train(dataset, tmp_path):
    """A re-run with other split fractions skips the made subjects and rewrites only the splits."""
    import dataclasses
    import shutil

    from gdna_cli.data.synth import assign_splits

    assert set(assign_splits(10, 0, (0.0, 0.0)).values()) == {"train"}
    assert sorted(assign_splits(10, 0, (0.1, 0.2)).values()).count("test") == 2
    assert sorted(assign_splits(3, 0, (0.01, 0.0)).values()) == ["train", "train", "val"]
    copy = tmp_path / "d"
    shutil.copytree(dataset, copy)
    result = synthesize(copy, subjects=3, poses_per_subject=2, seed=7, workers=1, progress=False,
                        config=dataclasses.replace(FAST, split_fractions=(0.0, 0.0)))
    assert result["done"] == 0 and result["skipped"] == 3
    doc = json.loads((copy / "dataset.json").read_text())
    assert doc["splits"] == {"train": doc["ids"], "val": [], "test": []}
    assert digest(copy / "scans") == digest(dataset / "scans")


def test_cli_split_fractions_that_leave_no_training_subject_are_refused(tmp_path):
    from cli_helpers import assert_one_line_error, run

    assert_one_line_error(*run("synth", "--out", str(tmp_path / "d"), "--val-fraction", "0.5", "--test-fraction", "0.5"),
                          "leave no subject for training")
    assert not (tmp_path / "d").exists()


def test_scans_are_watertight_single_components(dataset):
    for ply in sorted((dataset / "scans").glob("*.ply")):
        mesh = trimesh.load(ply, process=False)
        assert mesh.is_watertight, ply.name
        assert len(mesh.split(only_watertight=False)) == 1, ply.name
        assert np.isfinite(mesh.vertices).all()
        extent = mesh.vertices.max(0) - mesh.vertices.min(0)
        assert 1.0 < extent.max() < 2.6  # metres
        assert abs(mesh.vertices[:, 2].min()) < 1e-6  # standing on z = 0, Z up


def test_canonical_mesh_is_watertight_and_clothes_contain_the_body(body):
    """At the production voxel size (4 mm), every part of the naked body is inside the clothes."""
    from gdna_cli.data.synth import build_canonical
    from gdna_cli.geometry import signed_distance

    subj = build_canonical(0, 7, body, SynthConfig())
    mesh = trimesh.Trimesh(subj.vertices, subj.faces, process=False)
    assert mesh.is_watertight and mesh.volume > 0 and len(mesh.split(only_watertight=False)) == 1
    d, _, _ = signed_distance(subj.vertices, subj.faces, subj.frame.vertices)
    # Bare skin is meshed within a voxel of the body; clothes only add outside it.
    assert (d < SynthConfig().voxel).mean() > 0.999 and np.median(d) < 0
    assert mesh.volume > 1.02 * trimesh.Trimesh(subj.frame.vertices, subj.frame.faces, process=False).volume


def test_gt_weights_and_labels(dataset):
    for path in sorted((dataset / "gt").glob("*.npz")):
        gt = np.load(path)
        w, idx = gt["weight_value"], gt["weight_index"]
        assert w.shape == idx.shape == (len(gt["canonical_vertices"]), 4)
        np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-5)
        assert (w >= 0).all() and idx.max() < 31
        labels = gt["labels"]
        names = list(gt["label_names"])
        assert names[0] == "skin" and labels.max() < len(names)
        assert (labels != LABEL["skin"]).mean() > 0.5  # mostly dressed


def test_params_reproduce_the_gt_naked_body_and_the_scan(dataset, body):
    from gdna_cli.body import linear_blend_skinning

    sid = "s0001_p01"
    params = read_params(dataset / "scans" / f"{sid}.npz", rig="cmu_mb", num_bones=31)
    gt = np.load(dataset / "gt" / f"{sid}.npz")
    betas = torch.from_numpy(params.betas)[None]
    with torch.no_grad():
        naked = body.posed_vertices(betas, torch.from_numpy(params.rotvec)[None], torch.from_numpy(params.transl)[None])[0]
        assert (naked - torch.from_numpy(gt["posed_body_vertices"])).abs().max() < 1e-5
        # The scan is the canonical clothed mesh skinned with the GT weights (top-4) to the params' pose.
        rest = body.rest(betas)
        a_t = body.bone_transforms(rest.joints, torch.from_numpy(params.rotvec)[None], torch.from_numpy(params.transl)[None])
        rel = a_t[0] @ torch.linalg.inv(body.canonical_transforms(rest.joints)[0])
        dense = np.zeros((len(gt["weight_value"]), 31), np.float32)
        np.put_along_axis(dense, gt["weight_index"].astype(np.int64), gt["weight_value"], 1)
        posed = linear_blend_skinning(torch.from_numpy(gt["canonical_vertices"])[None], torch.from_numpy(dense), rel[None])[0]
    scan = trimesh.load(dataset / "scans" / f"{sid}.ply", process=False)
    err = np.linalg.norm(posed.numpy() - scan.vertices, axis=1)
    assert np.median(err) < 1e-3 and np.quantile(err, 0.99) < 0.01  # top-4 truncation only


def test_same_seed_same_bytes_any_worker_count_and_resume(dataset, tmp_path):
    again = tmp_path / "again"
    synthesize(again, subjects=3, poses_per_subject=2, seed=7, workers=2, config=FAST, progress=False)
    assert digest(again) == digest(dataset)
    # Resume: remove one subject's scan; only that subject is rebuilt, to the same bytes.
    (again / "scans" / "s0002_p01.ply").unlink()
    result = synthesize(again, subjects=3, poses_per_subject=2, seed=7, workers=1, config=FAST, progress=False)
    assert result["done"] == 1 and result["skipped"] == 2
    assert digest(again) == digest(dataset)


def test_other_seed_differs_and_subjects_vary(tmp_path, dataset):
    other = tmp_path / "other"
    synthesize(other, subjects=1, poses_per_subject=1, seed=8, workers=1, config=FAST, progress=False)
    a = np.load(dataset / "gt" / "s0000_p00.npz")["canonical_vertices"]
    b = np.load(other / "gt" / "s0000_p00.npz")["canonical_vertices"]
    assert a.shape != b.shape or np.abs(a - b).max() > 1e-3
    doc = json.loads((dataset / "dataset.json").read_text())
    betas = np.array([info["betas"] for info in doc["subject_info"].values()])
    assert betas.std(0).max() > 0.05


def test_refuses_a_folder_made_with_other_settings(dataset):
    with pytest.raises(GdnaError, match="other settings"):
        synthesize(dataset, subjects=3, poses_per_subject=2, seed=99, workers=1, config=FAST, progress=False)
    # nor with loose shells as cloth walls when they were filled: the two kinds of scans would mix
    assert FAST.outfit.solid_loose
    hollow = dataclasses.replace(FAST, outfit=dataclasses.replace(FAST.outfit, solid_loose=False))
    with pytest.raises(GdnaError, match="made with --solid-loose"):
        synthesize(dataset, subjects=3, poses_per_subject=2, seed=7, workers=1, config=hollow, progress=False)


def test_a_dataset_from_before_solid_loose_counts_as_hollow(dataset, tmp_path):
    """dataset.json files written before OutfitConfig.solid_loose existed hold hollow shells: the new default
    refuses to resume them, --hollow-loose would."""
    doc = json.loads((dataset / "dataset.json").read_text())
    del doc["config"]["outfit"]["solid_loose"]
    old = tmp_path / "old"
    old.mkdir()
    (old / "dataset.json").write_text(json.dumps(doc))
    with pytest.raises(GdnaError, match="made with --hollow-loose"):
        synthesize(old, subjects=3, poses_per_subject=2, seed=7, workers=1, config=FAST, progress=False)


def test_synth_cli_has_a_solid_loose_switch():
    from typer.testing import CliRunner

    from gdna_cli.cli import app

    result = CliRunner().invoke(app, ["synth", "--help"], terminal_width=200)
    assert result.exit_code == 0 and "--solid-loose" in result.output and "--hollow-loose" in result.output
