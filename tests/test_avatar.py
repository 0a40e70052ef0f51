"""The avatar file: round trip, strict reading, LBS reposing against the body model, posed mesh output."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from gdna_cli.formats.avatar import (
    AVATAR_FORMAT_VERSION,
    META_TAG,
    AvatarError,
    body_avatar,
    iter_reposed,
    pose_transforms,
    read_avatar,
    repose,
    write_avatar,
)
from gdna_cli.formats.meshes import read_mesh, write_mesh
from gdna_cli.formats.poses import load_pose


@pytest.fixture(scope="module")
def rest_avatar(body):
    return body_avatar(body, [0.3, 0.6, 0.5, 0.4, 0.7, 0.5])


@pytest.fixture(scope="module")
def avatar_file(rest_avatar, tmp_path_factory):
    return write_avatar(tmp_path_factory.mktemp("avatar") / "a.ply", rest_avatar)


def test_round_trip_is_exact(rest_avatar, avatar_file):
    back = read_avatar(avatar_file)
    np.testing.assert_array_equal(back.vertices, rest_avatar.vertices)
    np.testing.assert_array_equal(back.faces, rest_avatar.faces)
    np.testing.assert_array_equal(back.normals, rest_avatar.normals)
    np.testing.assert_array_equal(back.weights, rest_avatar.weights)
    np.testing.assert_array_equal(back.rest_joints, rest_avatar.rest_joints)
    np.testing.assert_array_equal(back.canonical_transforms, rest_avatar.canonical_transforms)
    np.testing.assert_array_equal(back.betas, rest_avatar.betas)
    assert back.bone_names == rest_avatar.bone_names and back.parents == rest_avatar.parents
    assert back.model_id == rest_avatar.model_id and back.rig == "cmu_mb"


def test_any_ply_reader_opens_it(rest_avatar, avatar_file):
    import trimesh

    mesh = trimesh.load(avatar_file, process=False)
    assert mesh.vertices.shape == rest_avatar.vertices.shape and len(mesh.faces) == len(rest_avatar.faces)
    header = avatar_file.read_bytes().split(b"end_header")[0].decode()
    assert max(len(ln) for ln in header.splitlines()) < 256  # short lines for readers with line buffers
    assert "property float weight_30" in header


def test_reposing_matches_the_body_model(body, rest_avatar):
    seq = load_pose("walk")
    rotvec, transl = seq.rotvec[::4], seq.transl[::4]
    verts, normals = repose(rest_avatar, rotvec, transl)
    with torch.no_grad():
        ref = body.posed_vertices(torch.from_numpy(rest_avatar.betas).float()[None].expand(len(rotvec), -1),
                                  torch.from_numpy(rotvec), torch.from_numpy(transl))
    assert verts.shape == (len(rotvec), body.num_vertices, 3)
    assert np.abs(verts - ref.numpy()).max() < 1e-5
    assert np.abs(np.linalg.norm(normals, axis=-1) - 1).max() < 1e-5


def test_reposing_needs_no_body_model(rest_avatar, monkeypatch):
    import gdna_cli.body as body_module

    monkeypatch.setattr(body_module, "_build_anny", lambda: (_ for _ in ()).throw(AssertionError("Anny was built")))
    seq = load_pose("walk", bone_names=rest_avatar.bone_names)
    verts, _ = repose(rest_avatar, seq.rotvec[:2], seq.transl[:2])
    assert np.isfinite(verts).all()


def test_normals_follow_the_posed_surface(body, rest_avatar):
    from gdna_cli.geometry import vertex_normals

    seq = load_pose("crouch")
    verts, normals = repose(rest_avatar, seq.rotvec[:1], seq.transl[:1])
    fresh = vertex_normals(verts[0], rest_avatar.faces)
    cos = (normals[0] * fresh).sum(-1)
    assert np.median(cos) > 0.99 and np.mean(cos > 0.9) > 0.97


def test_canonical_avatar_in_its_own_pose_stays_put_and_chunks_agree(body):
    canon = body_avatar(body, canonical=True)
    rotvec = body.canonical_rotvec()[None].numpy()
    transforms = pose_transforms(canon, rotvec, np.zeros((1, 3), np.float32))
    np.testing.assert_allclose(transforms[0], np.broadcast_to(np.eye(4), transforms[0].shape), atol=1e-6)
    seq = load_pose("walk")
    whole, _ = repose(canon, seq.rotvec[:5], seq.transl[:5])
    chunked = np.stack([v for v, _ in iter_reposed(canon, seq.rotvec[:5], seq.transl[:5], chunk=2)])
    np.testing.assert_allclose(whole, chunked, atol=1e-6)
    # The canonical mesh reposed to the rest pose is close to the rest mesh (LBS does not compose exactly).
    rest, _ = repose(canon, np.zeros((1, body.num_bones, 3), np.float32), np.zeros((1, 3), np.float32))
    ref = body.rest(body.neutral_betas()).vertices[0].numpy()
    err = np.linalg.norm(rest[0] - ref, axis=-1)
    assert np.median(err) < 1e-4 and err.max() < 0.03


def _rewrite_meta(data: bytes, change) -> bytes:
    head, body = data.split(b"end_header\n", 1)
    lines = head.decode().split("\n")
    meta = json.loads("".join(ln[len(META_TAG):] for ln in lines if ln.startswith(META_TAG)))
    change(meta)
    text = json.dumps(meta, separators=(",", ":"))
    keep = [ln for ln in lines if not ln.startswith(META_TAG)]
    keep.insert(2, META_TAG + text)
    return ("\n".join(keep) + "end_header\n").encode() + body


@pytest.mark.parametrize("case, needle", [
    ("missing", "no such avatar file"),
    ("folder", "is a folder"),
    ("empty", "not a PLY file"),
    ("truncated", "truncated"),
    ("trailing", "unexpected bytes"),
    ("plain-ply", "not a gdna avatar file"),
    ("version", f"this gdna-cli reads version 1 or {AVATAR_FORMAT_VERSION}"),
    ("kind", "not a gdna avatar file"),
    ("bad-json", "not valid JSON"),
    ("nan", "NaN"),
    ("betas", "outside [0, 1]"),
    ("ascii", "binary little-endian"),
    ("bones", "unexpected PLY layout"),
    ("count", "bad PLY element count"),
])
def test_bad_avatar_files_get_one_line(avatar_file, rest_avatar, tmp_path, case, needle):
    data = avatar_file.read_bytes()
    path = tmp_path / "bad.ply"
    if case == "missing":
        path = tmp_path / "nope.ply"
    elif case == "folder":
        path = tmp_path
    elif case == "empty":
        path.write_bytes(b"")
    elif case == "truncated":
        path.write_bytes(data[: len(data) - 100])
    elif case == "trailing":
        path.write_bytes(data + b"xx")
    elif case == "plain-ply":
        write_mesh(path, rest_avatar.vertices, rest_avatar.faces, rest_avatar.normals)
    elif case == "version":
        path.write_bytes(_rewrite_meta(data, lambda m: m.update(format_version=99)))
    elif case == "kind":
        path.write_bytes(_rewrite_meta(data, lambda m: m.update(kind="something")))
    elif case == "bad-json":
        path.write_bytes(data.replace(META_TAG.encode() + b"{", META_TAG.encode() + b"{{", 1))
    elif case == "nan":
        path.write_bytes(_rewrite_meta(data, lambda m: m["rest_joints"][3].__setitem__(0, "nan")))
        text = path.read_bytes().replace(b'"nan"', b"NaN")
        path.write_bytes(text)
    elif case == "betas":
        path.write_bytes(_rewrite_meta(data, lambda m: m.update(betas=[0.5, 0.5, 1.5, 0.5, 0.5, 0.5])))
    elif case == "ascii":
        path.write_bytes(data.replace(b"binary_little_endian", b"ascii", 1))
    elif case == "count":
        path.write_bytes(data.replace(b"element face ", b"element face -", 1))
    elif case == "bones":
        path.write_bytes(_rewrite_meta(data, lambda m: (m["bone_names"].pop(), m["parents"].pop())))
    with pytest.raises(AvatarError) as info:
        read_avatar(path)
    message = str(info.value)
    assert needle in message and "\n" not in message


def test_write_is_atomic_and_refuses_missing_folders(rest_avatar, tmp_path):
    with pytest.raises(AvatarError):
        write_avatar(tmp_path / "x.ply", rest_avatar.__class__(**{**rest_avatar.__dict__, "weights": rest_avatar.weights * 2}))
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(Exception, match="does not exist"):
        write_avatar(tmp_path / "no" / "x.ply", rest_avatar)


@pytest.mark.parametrize("suffix", ["ply", "obj"])
def test_posed_mesh_output_reads_back(rest_avatar, tmp_path, suffix):
    path = write_mesh(tmp_path / f"m.{suffix}", rest_avatar.vertices, rest_avatar.faces, rest_avatar.normals)
    v, f, _ = read_mesh(path)
    np.testing.assert_allclose(v, rest_avatar.vertices, atol=1e-5)
    np.testing.assert_array_equal(f, rest_avatar.faces)
