"""gdna sample / repose / render end to end on a small model file; bad input gets one line and exit code 2."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from cli_helpers import assert_one_line_error, run

from gdna_cli.formats.avatar import body_avatar, read_avatar, write_avatar
from gdna_cli.formats.gltf import read_glb
from gdna_cli.formats.meshes import write_mesh


@pytest.fixture(scope="module")
def samples(dev_model_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("samples")
    code, text = run("sample", "--model", dev_model_file, "--count", 3, "--out", out, "--seed", 5, "--resolution", 64,
                     "--pose", "walk", "--format", "glb")
    assert code == 0, text
    assert "3 avatars" in text
    return out


@pytest.fixture(scope="module")
def avatar_file(body, tmp_path_factory):
    return write_avatar(tmp_path_factory.mktemp("avatar") / "body.ply", body_avatar(body, canonical=True))


def test_sample_writes_avatars_renders_and_rigged_glbs(samples):
    names = sorted(p.name for p in samples.iterdir())
    assert names == sorted([f"avatar_{k:03d}.{e}" for k in range(3) for e in ("ply", "png", "glb")]
                           + ["contact_sheet.png", "gdna-run.json"])
    avatars = [read_avatar(samples / f"avatar_{k:03d}.ply") for k in range(3)]
    assert len({a.vertices.shape[0] for a in avatars}) == 3  # distinct people
    assert all(a.provenance["seed"] == 5 and a.provenance["index"] == k for k, a in enumerate(avatars))
    assert avatars[0].model_id.startswith("model.pt sha256:")
    doc, _ = read_glb(samples / "avatar_000.glb")
    assert len(doc["animations"]) == 1 and len(doc["skins"][0]["joints"]) == 31
    from PIL import Image

    png = np.asarray(Image.open(samples / "avatar_000.png"))
    assert png.shape[1] > 2 * 512 and (png[..., 2] > 200).mean() > 0.05  # two views with a body in them


def test_sample_is_reproducible_and_shards_partition_the_run(dev_model_file, samples, tmp_path):
    for shard in ("0/2", "1/2"):
        code, text = run("sample", "--model", dev_model_file, "--count", 3, "--out", tmp_path, "--seed", 5,
                         "--resolution", 64, "--no-render", "--shard", shard)
        assert code == 0, text
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"avatar_{k:03d}.ply" for k in range(3)] + ["gdna-run.json"]
    for k in range(3):
        assert (tmp_path / f"avatar_{k:03d}.ply").read_bytes() == (samples / f"avatar_{k:03d}.ply").read_bytes()


def test_sample_with_betas_and_posed_frames(dev_model_file, tmp_path):
    code, text = run("sample", "--model", dev_model_file, "--count", 1, "--out", tmp_path, "--resolution", 32,
                     "--no-render", "--pose", "walk", "--betas", "0.5,0.5,0.5,0.5,0.9,0.5", "--format", "obj")
    assert code == 0, text
    assert read_avatar(tmp_path / "avatar_000.ply").betas[4] == pytest.approx(0.9)
    assert len(list((tmp_path / "avatar_000_walk").glob("frame_*.obj"))) == 32


def test_sample_bad_input(dev_model_file, tmp_path, monkeypatch):
    out = tmp_path / "out"
    base = ["sample", "--model", dev_model_file, "--out", out, "--resolution", 32, "--no-render"]
    assert_one_line_error(*run(*base, "--count", 0), "--count 0")
    assert_one_line_error(*run(*base, "--count", -2), "--count -2")
    import gdna_cli.formats.modelfile

    monkeypatch.setattr(gdna_cli.formats.modelfile, "default_model_path", lambda: None)  # an install without the shipped model
    assert_one_line_error(*run("sample", "--count", 1, "--out", out), "--model is required")
    monkeypatch.undo()
    assert_one_line_error(*run("sample", "--model", tmp_path / "none.pt", "--count", 1, "--out", out), "no such model file")
    old = tmp_path / "old.pt"
    torch.save({"kind": "gdna-model", "format_version": 99}, old)
    assert_one_line_error(*run("sample", "--model", old, "--count", 1, "--out", out), "model format version 99")
    assert_one_line_error(*run(*base, "--count", 1, "--format", "fbx"), "--format")
    assert_one_line_error(*run(*base[:-3], "--resolution", 100, "--count", 1), "power of two")
    assert_one_line_error(*run(*base, "--count", 1, "--pose", "moonwalk"), "unknown pose")
    assert_one_line_error(*run(*base, "--count", 1, "--betas", "0.5,2,0.5,0.5,0.5,0.5"), "outside [0, 1]")
    assert_one_line_error(*run(*base, "--count", 1, "--shard", "3/2"), "--shard")
    assert_one_line_error(*run(*base, "--count", 1, "--truncation", 0), "--truncation")
    assert_one_line_error(*run(*base, "--count", 1, "--prior", "flat"), "--prior 'flat'")
    assert not out.exists()  # nothing written for any of them
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert_one_line_error(*run(*base[:4], blocker / "sub", "--count", 1), "cannot create")


def test_sample_from_the_code_mixture(dev_model_file, tmp_path):
    """--prior mixture draws other codes than the default PCA Gaussian, says so in every avatar and in the run's
    settings, and a folder sampled with one prior is not silently mixed with another's avatars."""
    import json

    base = ["sample", "--model", dev_model_file, "--count", 2, "--seed", 3, "--resolution", 32, "--no-render"]
    code, text = run(*base, "--out", tmp_path / "pca")
    assert code == 0, text
    code, text = run(*base, "--out", tmp_path / "mix", "--prior", "mixture", "--truncation", 2.0)
    assert code == 0, text
    pca = [read_avatar(tmp_path / "pca" / f"avatar_{k:03d}.ply") for k in range(2)]
    mix = [read_avatar(tmp_path / "mix" / f"avatar_{k:03d}.ply") for k in range(2)]
    assert [a.provenance["latent_prior"] for a in pca + mix] == ["pca"] * 2 + ["mixture"] * 2
    assert all(not np.allclose(p.z_shape, m.z_shape) for p, m in zip(pca, mix))
    assert not np.allclose(mix[0].z_shape, mix[1].z_shape)
    assert json.loads((tmp_path / "mix" / "gdna-run.json").read_text())["settings"]["prior"] == "mixture"
    code, text = run(*base, "--out", tmp_path / "mix")  # the same folder, the default prior
    assert code == 2 and "--overwrite" in text


def test_repose_frames_and_glb(avatar_file, tmp_path):
    code, text = run("repose", avatar_file, "--pose", "walk", "--out", tmp_path / "w", "--frames", "0:8:2")
    assert code == 0, text
    frames = sorted((tmp_path / "w").glob("frame_*.ply"))
    assert [p.name for p in frames] == [f"frame_{t:04d}.ply" for t in range(4)]
    code, text = run("repose", avatar_file, "--pose", "jump", "--out", tmp_path / "g", "--format", "glb")
    assert code == 0 and "body_jump.glb" in text, text
    doc, _ = read_glb(tmp_path / "g" / "body_jump.glb")
    assert doc["animations"][0]["channels"]


def test_repose_bad_input(avatar_file, body, tmp_path):
    from gdna_cli.formats.poses import load_pose, write_pose_npz

    out = tmp_path / "out"
    assert_one_line_error(*run("repose", tmp_path / "none.ply", "--pose", "walk", "--out", out), "no such avatar file")
    plain = write_mesh(tmp_path / "plain.ply", np.eye(3), np.array([[0, 1, 2]]))
    assert_one_line_error(*run("repose", plain, "--pose", "walk", "--out", out), "not a gdna avatar file")
    cut = tmp_path / "cut.ply"
    cut.write_bytes(avatar_file.read_bytes()[:-5000])
    assert_one_line_error(*run("repose", cut, "--pose", "walk", "--out", out), "truncated")
    seq = load_pose("walk")
    seq.rig = "smpl"
    other = write_pose_npz(tmp_path / "smpl.npz", seq)
    assert_one_line_error(*run("repose", avatar_file, "--pose", other, "--out", out), "rig")
    assert_one_line_error(*run("repose", avatar_file, "--pose", "walk", "--out", out, "--frames", "100:"), "selects no frame")
    assert_one_line_error(*run("repose", avatar_file, "--pose", "walk", "--out", out, "--format", "fbx"), "--format")
    assert not out.exists()


def test_render_views_and_turntable(avatar_file, tmp_path):
    from PIL import Image

    code, text = run("render", avatar_file, "--out", tmp_path, "--views", 4, "--size", 64)
    assert code == 0, text
    im = Image.open(tmp_path / "body.png")
    assert im.size[0] > 4 * 64 and im.size[1] >= 64
    code, text = run("render", avatar_file, "--out", tmp_path / "gif", "--turntable", "--views", 6, "--size", 48)
    assert code == 0, text  # its own folder: tmp_path holds the outputs of another render (test_outputs.py)
    gif = Image.open(tmp_path / "gif" / "body.gif")
    assert gif.n_frames == 6
    code, _ = run("render", avatar_file, "--out", tmp_path / "one", "--views", 1, "--size", 32)
    assert code == 0 and Image.open(tmp_path / "one" / "body.png").size == (32, 32)


def test_render_bad_input(avatar_file, tmp_path):
    assert_one_line_error(*run("render", tmp_path / "none.obj", "--out", tmp_path), "no such mesh file")
    junk = tmp_path / "junk.obj"
    junk.write_text("this is not a mesh\n")
    assert_one_line_error(*run("render", junk, "--out", tmp_path), "junk.obj")
    assert_one_line_error(*run("render", avatar_file, "--out", tmp_path, "--views", 0), "--views 0")
    assert_one_line_error(*run("render", avatar_file, avatar_file, "--out", tmp_path), "named 'body'")


def test_sample_from_a_model_without_a_surface_says_so(body, tmp_path):
    from gdna_cli.devmodels import TINY
    from gdna_cli.formats.modelfile import write_model_file
    from gdna_cli.model.fields import GDNAModel

    model = GDNAModel(TINY.model, body.num_bones, 6, 1, body.bone_names)
    with torch.no_grad():
        model.occupancy.out.bias.fill_(-100.0)  # empty everywhere
    path = tmp_path / "empty.pt"
    write_model_file(path, model, TINY, body.bone_names, body.neutral_betas(), ["a"])
    out = tmp_path / "out"
    assert_one_line_error(*run("sample", "--model", path, "--count", 2, "--out", out, "--resolution", 32), "no surface")
    assert not out.exists()  # the folder this run created goes too


def test_the_shipped_default_model_loads_and_is_the_sample_default():
    from gdna_cli.formats.modelfile import default_model_path, load_model_file

    path = default_model_path()
    assert path is not None and path.name == "default.pt"
    mf = load_model_file(path)
    assert mf.rig == "cmu_mb" and len(mf.bone_names) == 31
    assert mf.train_betas.shape == (len(mf.train_ids), 6) and len(mf.train_ids) >= 16
    assert float(mf.latent_gaussian["z_shape"]["std"].mean()) > 0  # codes were learned, not left at zero


def test_sample_normals_from_the_grid_or_the_field(dev_model_file, tmp_path):
    from gdna_cli.geometry import vertex_normals

    avatars = {}
    for source in ("grid", "field"):
        out = tmp_path / source
        code, text = run("sample", "--model", dev_model_file, "--count", 1, "--out", out, "--resolution", 64,
                         "--no-render", "--normals", source)
        assert code == 0, text
        avatars[source] = read_avatar(out / "avatar_000.ply")
    grid, field = avatars["grid"], avatars["field"]
    np.testing.assert_array_equal(grid.vertices, field.vertices)  # the same mesh, other normals
    assert "MISE grid" in grid.provenance["normals"] and "autograd" in field.provenance["normals"]
    mesh_n = vertex_normals(grid.vertices.astype(np.float64), grid.faces)
    for avatar in (grid, field):  # both near the mesh's own normals, and not the same numbers
        assert np.median((avatar.normals * mesh_n).sum(1)) > 0.95
    assert not np.array_equal(grid.normals, field.normals)
    assert_one_line_error(*run("sample", "--model", dev_model_file, "--count", 1, "--out", tmp_path / "bad",
                               "--resolution", 32, "--normals", "mesh"), "--normals 'mesh'")
