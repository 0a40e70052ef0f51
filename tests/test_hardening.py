"""Hostile and careless input to the file readers: one line naming the problem, never a traceback (issue 20)."""

from __future__ import annotations

import sys
import warnings

import numpy as np
import pytest
from cli_helpers import assert_one_line_error, run

from gdna_cli.errors import GdnaError
from gdna_cli.formats.bvh import parse_bvh
from gdna_cli.formats.params import ScanParams, read_params, write_params
from gdna_cli.formats.poses import PoseSequence, read_pose_npz, write_pose_npz

J = 31


def nested_bvh(depth: int) -> str:
    """A chain of ``depth`` joints, each the child of the one before, one frame of zeros."""
    lines = ["HIERARCHY", "ROOT j0", "{", "OFFSET 0 0 0",
             "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"]
    for i in range(1, depth):
        lines += [f"JOINT j{i}", "{", "OFFSET 0 1 0", "CHANNELS 3 Zrotation Xrotation Yrotation"]
    lines += ["End Site", "{", "OFFSET 0 1 0", "}"] + ["}"] * depth
    width = 6 + 3 * (depth - 1)
    lines += ["MOTION", "Frames: 1", "Frame Time: 0.033", " ".join(["0"] * width)]
    return "\n".join(lines) + "\n"


def test_a_deeply_nested_bvh_parses_without_recursion():
    motion = parse_bvh(nested_bvh(1000), "deep.bvh")
    assert len(motion.skeleton.names) == 1000
    assert motion.skeleton.parents[:3] == [-1, 0, 1] and motion.skeleton.parents[-1] == 998
    assert motion.frames.shape == (1, 6 + 3 * 999)


def test_a_bvh_nesting_parses_the_same_as_before():
    motion = parse_bvh(nested_bvh(3), "small.bvh")
    assert motion.skeleton.names == ["j0", "j1", "j2"]
    assert motion.skeleton.parents == [-1, 0, 1]
    np.testing.assert_array_equal(motion.skeleton.offsets, [[0, 0, 0], [0, 1, 0], [0, 1, 0]])
    assert np.isnan(motion.skeleton.end_sites[:2]).all() and list(motion.skeleton.end_sites[2]) == [0, 1, 0]


def test_cli_refuses_a_deeply_nested_bvh_of_the_wrong_rig_in_one_line(tmp_path):
    path = tmp_path / "deep.bvh"
    path.write_text(nested_bvh(1000))
    code, out = run("poses", "info", path)
    assert_one_line_error(code, out, "deep.bvh")


def pose(**changes) -> PoseSequence:
    base = dict(rig="cmu_mb", bone_names=tuple(f"b{i}" for i in range(J)), rotvec=np.zeros((1, J, 3), np.float32),
                transl=np.zeros((1, 3), np.float32), fps=30.0)
    base.update(changes)
    return PoseSequence(**base)


def test_random_bytes_as_a_pose_file_name_the_format_not_pickles(tmp_path):
    path = tmp_path / "noise.npz"
    path.write_bytes(np.random.default_rng(0).bytes(512))
    with pytest.raises(GdnaError) as err:
        read_pose_npz(path)
    assert "pickle" not in str(err.value).lower() and "not an .npz archive" in str(err.value)


def test_random_bytes_as_params_name_the_format(tmp_path):
    path = tmp_path / "noise.npz"
    path.write_bytes(b"\x93NUMPY" + np.random.default_rng(1).bytes(300))
    with pytest.raises(GdnaError) as err:
        read_params(path, rig="cmu_mb", num_bones=J)
    assert "pickle" not in str(err.value).lower()


def test_a_folder_given_as_a_pose_file_says_so(tmp_path):
    (tmp_path / "poses.npz").mkdir()
    with pytest.raises(GdnaError, match="is a folder"):
        read_pose_npz(tmp_path / "poses.npz")
    with pytest.raises(GdnaError, match="is a folder"):
        read_params(tmp_path / "poses.npz", rig="cmu_mb", num_bones=J)


@pytest.mark.parametrize("key", ["rotvec", "transl"])
def test_complex_pose_arrays_are_refused_without_a_warning(tmp_path, key):
    path = tmp_path / "c.npz"
    good = pose()
    arrays = dict(rig=np.str_("cmu_mb"), bone_names=np.array(good.bone_names), rotvec=good.rotvec, transl=good.transl,
                  fps=np.float64(30.0))
    arrays[key] = arrays[key].astype(np.complex64) + 1j
    np.savez(path, **arrays)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(GdnaError, match=f"{key} must hold real numbers"):
            read_pose_npz(path)


def test_complex_params_are_refused(tmp_path):
    path = tmp_path / "p.npz"
    write_params(path, ScanParams("cmu_mb", np.full(6, 0.5, np.float32), np.zeros((J, 3), np.float32),
                                  np.zeros(3, np.float32)))
    with np.load(path) as data:
        arrays = dict(data)
    arrays["betas"] = arrays["betas"].astype(np.complex64)
    np.savez(path, **arrays)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(GdnaError, match="betas must hold real numbers"):
            read_params(path, rig="cmu_mb", num_bones=J)


def test_valid_files_still_read(tmp_path):
    path = write_pose_npz(tmp_path / "ok.npz", pose())
    assert read_pose_npz(path).rotvec.shape == (1, J, 3)


def test_an_avatar_of_another_rig_is_blamed_not_the_valid_pose(tmp_path, body):
    from gdna_cli.formats.avatar import body_avatar, write_avatar

    avatar = body_avatar(body)
    avatar.rig = "smpl"
    path = write_avatar(tmp_path / "smpl_avatar.ply", avatar)
    code, out = run("repose", path, "--pose", "walk", "--out", tmp_path / "out")
    assert_one_line_error(code, out, "smpl_avatar.ply: made for rig 'smpl'")
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------------------
# Options a user gets wrong: one line, exit 2, nothing created
# --------------------------------------------------------------------------------------


def test_typer_range_errors_are_one_line(tmp_path):
    code, out = run("synth", "--out", tmp_path / "d", "--subjects", 0)
    assert_one_line_error(code, out, "--subjects")
    code, out = run("sample", "--count", 2)  # a missing required option
    assert_one_line_error(code, out, "--out")
    assert not (tmp_path / "d").exists()


@pytest.mark.parametrize("device", ["tpu", "cuda:7"])
def test_an_unusable_device_is_one_line(tmp_path, device):
    import torch

    if device.startswith("cuda") and torch.cuda.device_count() > 7:
        pytest.skip("this machine has that GPU")
    code, out = run("sample", "--count", 1, "--out", tmp_path / "s", "--device", device)
    assert_one_line_error(code, out, f"--device {device}")
    assert not (tmp_path / "s").exists()
    code, out = run("train", tmp_path, "--out", tmp_path / "r", "--device", device)
    assert_one_line_error(code, out, f"--device {device}")
    assert not (tmp_path / "r").exists()
    code, out = run("eval", "generation", tmp_path, "--count", 2, "--out", tmp_path / "e", "--device", device)
    assert_one_line_error(code, out, f"--device {device}")


def test_a_negative_seed_is_one_line_and_synth_creates_nothing(tmp_path):
    code, out = run("sample", "--count", 1, "--out", tmp_path / "s", "--seed", -5)
    assert_one_line_error(code, out, "--seed")
    code, out = run("synth", "--out", tmp_path / "d", "--seed", -5)
    assert_one_line_error(code, out, "--seed")
    assert not (tmp_path / "d").exists() and not (tmp_path / "s").exists()


@pytest.mark.parametrize("value", ["inf", "nan", "-1"])
def test_a_non_finite_truncation_is_one_line(tmp_path, value):
    code, out = run("sample", "--count", 1, "--out", tmp_path / "s", "--truncation", value)
    assert_one_line_error(code, out, "--truncation")
    assert not (tmp_path / "s").exists()
    code, out = run("eval", "generation", tmp_path, "--count", 2, "--out", tmp_path / "e", "--truncation", value)
    assert_one_line_error(code, out, "--truncation")
    assert not (tmp_path / "e").exists()


@pytest.mark.parametrize("args,needle", [(("--size", 100000), "--size"), (("--views", 100000), "--views"),
                                         (("--size", 0), "--size")])
def test_render_bounds_its_size_and_views(tmp_path, args, needle):
    from gdna_cli.formats.meshes import write_mesh

    mesh = write_mesh(tmp_path / "tri.ply", np.eye(3), np.array([[0, 1, 2]]))
    code, out = run("render", mesh, "--out", tmp_path / "r", *args)
    assert_one_line_error(code, out, needle)
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_render_refuses_a_mesh_with_a_non_finite_vertex(tmp_path, bad):
    from gdna_cli.formats.meshes import write_mesh

    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32)
    v[2, 1] = bad
    mesh = write_mesh(tmp_path / "nan.ply", v, np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1], [1, 3, 2]]))
    code, out = run("render", mesh, "--out", tmp_path / "r")
    assert_one_line_error(code, out, "nan.ply")
    assert not (tmp_path / "r").exists()


def test_library_warnings_do_not_print_before_a_clean_error(tmp_path, monkeypatch):
    import warnings

    import gdna_cli.commands as commands

    def warn_then_fail(*args, **kwargs):
        warnings.warn("a numpy-style warning", RuntimeWarning, stacklevel=2)
        raise GdnaError("the real problem")

    def to_stderr(message, category, filename, lineno, file=None, line=None):
        sys.stderr.write(f"{filename}:{lineno}: {category.__name__}: {message}\n")

    monkeypatch.setattr(commands, "run_render", warn_then_fail)
    monkeypatch.setattr(warnings, "showwarning", to_stderr)  # as outside pytest, which records warnings itself
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        code, out = run("render", tmp_path / "x.ply", "--out", tmp_path / "r")
    assert_one_line_error(code, out, "the real problem")


# --------------------------------------------------------------------------------------
# Checkpoints: every field checked before anything of the run is touched
# --------------------------------------------------------------------------------------


def _checkpoint(tmp_path, **changes):
    import torch

    from gdna_cli.config import CPU_SMALL
    from gdna_cli.train.checkpoints import CHECKPOINT_VERSION

    net = torch.nn.Linear(3, 2)
    opt = torch.optim.Adam(net.parameters())
    state = {"kind": "gdna-checkpoint", "version": CHECKPOINT_VERSION, "config": CPU_SMALL.to_dict(),
             "model": net.state_dict(), "optimizer": opt.state_dict(), "step": 4, "epoch": 1, "position": 2,
             "seconds": 1.5, "ids": ["a", "b"], "rng": {"torch": torch.get_rng_state(), "warp": torch.get_rng_state()}}
    for key, value in changes.items():
        if value is None:
            del state[key]
        else:
            state[key] = value
    path = tmp_path / "checkpoint.pt"
    torch.save(state, path)
    return path, net, opt


@pytest.mark.parametrize("changes,needle", [
    ({"step": -5}, "step"), ({"epoch": -1}, "epoch"), ({"position": "x"}, "position"), ({"seconds": float("nan")}, "seconds"),
    ({"ids": [1, 2]}, "ids"), ({"optimizer": None}, "optimizer"), ({"model": {"weight": "no tensor"}}, "model"),
    ({"rng": {"torch": 3}}, "rng"), ({"config": None}, "config"),
])
def test_a_tampered_checkpoint_is_refused_by_field(tmp_path, changes, needle):
    from gdna_cli.train.checkpoints import load_checkpoint

    path, _, _ = _checkpoint(tmp_path, **changes)
    with pytest.raises(GdnaError, match=needle):
        load_checkpoint(path)


def test_a_valid_checkpoint_loads(tmp_path):
    from gdna_cli.train.checkpoints import load_checkpoint

    path, _, _ = _checkpoint(tmp_path)
    assert load_checkpoint(path)["step"] == 4


@pytest.mark.parametrize("what", ["shape", "optimizer"])
def test_a_checkpoint_of_another_model_is_one_line_on_restore(tmp_path, what):
    import torch

    from gdna_cli.train.checkpoints import load_checkpoint, restore

    other = torch.nn.Linear(3, 2)
    if what == "shape":
        path, _, _ = _checkpoint(tmp_path, model=torch.nn.Linear(4, 2).state_dict())
    else:
        path, _, _ = _checkpoint(tmp_path, optimizer=torch.optim.Adam(torch.nn.Linear(3, 2).parameters()).state_dict()
                                 | {"param_groups": []})
    with pytest.raises(GdnaError, match="checkpoint.pt"):
        restore(load_checkpoint(path), other, torch.optim.Adam(other.parameters()))


def test_a_scan_with_one_absurd_vertex_drops_it_with_a_notice(body):
    from gdna_cli.fit.scan import scan_from_arrays

    v = body.rest(body.neutral_betas()).vertices[0].numpy().astype(np.float64)
    f = body.faces.numpy()
    v[10] = 1e30
    scan = scan_from_arrays(v, f, name="far.ply")
    assert len(scan.vertices) == len(v) - 1 and np.abs(scan.vertices).max() < 10
    assert scan.faces.max() < len(scan.vertices) and len(scan.faces) < len(f)
    assert any("1 vertex" in n and "far" in n for n in scan.notices)


def test_a_scan_that_is_all_far_points_is_still_refused_clearly():
    from gdna_cli.fit.scan import scan_from_arrays

    rng = np.random.default_rng(0)
    with pytest.raises(GdnaError, match="line"):
        scan_from_arrays(np.outer(rng.random(500), [1.0, 2.0, 3.0]))


@pytest.mark.parametrize("drop", ["latent_gaussian", "train_ids", "rig", "body_model"])
def test_a_model_file_missing_a_key_is_one_line(tmp_path, dev_model_file, drop):
    import torch

    from gdna_cli.formats.modelfile import load_model_file

    state = torch.load(dev_model_file, weights_only=True)
    del state[drop]
    torch.save(state, tmp_path / "model.pt")
    with pytest.raises(GdnaError, match="damaged gdna model file"):
        load_model_file(tmp_path / "model.pt")
    code, out = run("sample", "--model", tmp_path / "model.pt", "--count", 1, "--out", tmp_path / "s")
    assert_one_line_error(code, out, "model.pt")
    assert not (tmp_path / "s").exists()


def test_folders_given_as_files_say_so(tmp_path):
    from gdna_cli.config import load_config
    from gdna_cli.fit.scan import load_scan
    from gdna_cli.formats.bvh import read_bvh
    from gdna_cli.formats.meshes import read_mesh
    from gdna_cli.formats.modelfile import load_model_file

    folder = tmp_path / "thing.ply"
    folder.mkdir()
    for reader in (read_mesh, load_scan, load_model_file, read_bvh, load_config):
        with pytest.raises(GdnaError, match="is a folder"):
            reader(folder)


def test_train_on_unusable_data_leaves_no_run_folder(tmp_path):
    (tmp_path / "data" / "scans").mkdir(parents=True)
    code, out = run("train", tmp_path / "data", "--out", tmp_path / "run")
    assert code == 2 and "Traceback" not in out
    assert not (tmp_path / "run").exists()
