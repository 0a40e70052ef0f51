import subprocess
import sys

import numpy as np
import pytest
from cli_helpers import assert_one_line_error, run

from gdna_cli.formats.poses import library_dir, library_names, read_pose_npz

COMMANDS = ("synth", "train", "sample", "repose", "fit", "render", "poses")


def test_help_lists_every_command_without_heavy_imports():
    code = ("import sys; from gdna_cli.cli import app; from typer.testing import CliRunner;"
            "r = CliRunner().invoke(app, ['--help']); print(r.output);"
            "print('HEAVY', [m for m in ('torch', 'anny', 'pyrender', 'trimesh') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    for cmd in COMMANDS:
        assert cmd in out
    assert "HEAVY []" in out


def test_console_script_help():
    out = subprocess.run(["gdna", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "repose" in out.stdout


def test_fit_of_a_missing_scan_is_one_line_and_writes_nothing(tmp_path):
    code, out = run("fit", str(tmp_path / "scan.ply"), "--out", str(tmp_path / "o"))
    assert_one_line_error(code, out, "no such scan file")
    assert not (tmp_path / "o").exists()


def test_poses_lists_the_library():
    code, out = run("poses")
    assert code == 0
    for name in library_names():
        assert name in out
    assert len(library_names()) >= 10 and "cmu-01-01" in out and "cmu-01-03" in out


def test_poses_info():
    code, out = run("poses", "info", "walk.npz")
    assert code == 0 and "32 frames" in out


def test_convert_round_trip_through_bvh(tmp_path):
    bvh = tmp_path / "walk.bvh"
    code, out = run("poses", "convert", "walk", str(bvh), "--frames", "0:16")
    assert code == 0, out
    assert bvh.read_text().startswith("HIERARCHY")
    npz = tmp_path / "walk.npz"
    code, out = run("poses", "convert", str(bvh), str(npz))
    assert code == 0, out
    seq = read_pose_npz(npz)
    assert seq.num_frames == 16 and seq.fps == 30.0


@pytest.mark.parametrize("args, needle", [
    (("poses", "info", "nosuchpose"), "unknown pose 'nosuchpose'"),
    (("poses", "info", "missing/file.npz"), "no such file"),
    (("poses", "convert", "walk", "out.txt"), "must end in .npz or .bvh"),
    (("poses", "convert", "walk", "nodir/out.bvh"), "does not exist"),
    (("poses", "convert", "walk", "out.bvh", "--betas", "0.5,0.5"), "must have 6 values"),
    (("poses", "convert", "walk", "out.bvh", "--betas", "0.5,0.5,0.5,0.5,1.2,0.5"), "height = 1.2 is outside [0, 1]"),
    (("poses", "convert", "walk", "out.bvh", "--betas", "a,b"), "expected comma-separated numbers"),
    (("poses", "convert", "walk", "out.npz", "--frames", "100:200"), "selects no frame"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, monkeypatch, args, needle):
    monkeypatch.chdir(tmp_path)
    code, out = run(*args)
    assert_one_line_error(code, out, needle)
    assert not any(tmp_path.iterdir())  # nothing half-written


def test_synth_bad_output_folders(tmp_path):
    assert_one_line_error(*run("synth", "--out", "/proc/no/such", "--subjects", "1"), "cannot create output folder")
    (tmp_path / "dataset.json").write_text("{not json")
    assert_one_line_error(*run("synth", "--out", str(tmp_path), "--subjects", "1"), "not a readable dataset.json")
    code, out = run("synth", "--out", str(tmp_path / "x"), "--subjects", "0")
    assert code == 2 and "Traceback" not in out


def test_train_bad_input(tmp_path):
    assert_one_line_error(*run("train", str(tmp_path / "nope"), "--out", str(tmp_path / "r")), "no such dataset folder")
    assert_one_line_error(*run("train", str(tmp_path), "--out", str(tmp_path / "r"), "--stage", "fine"),
                          "choose coarse, detail or all")
    assert_one_line_error(*run("train", str(tmp_path), "--out", str(tmp_path / "r"), "--stage", "detail"),
                          "--stage detail needs --model")
    bad = tmp_path / "bad.toml"
    bad.write_text("[train]\nwhat = 1\n")
    assert_one_line_error(*run("train", str(tmp_path), "--out", str(tmp_path / "r"), "--config", str(bad)), "unknown key 'what'")
    empty = tmp_path / "empty"
    (empty / "scans").mkdir(parents=True)
    assert_one_line_error(*run("train", str(empty), "--out", str(tmp_path / "r2")), "no usable scans")
    raw = tmp_path / "raw"
    (raw / "scans").mkdir(parents=True)
    (raw / "scans" / "me.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    code, out = run("train", str(raw), "--out", str(tmp_path / "r3"))
    assert_one_line_error(code, out, "1 have no body params: register them with `gdna fit --body-only")


def test_corrupt_pose_and_bvh_files(tmp_path):
    bad_npz = tmp_path / "bad.npz"
    bad_npz.write_bytes(b"PK\x03\x04 not really a zip")
    assert_one_line_error(*run("poses", "info", str(bad_npz)), "not a readable pose")
    nan = tmp_path / "nan.npz"
    seq = read_pose_npz(library_dir() / "a-pose.npz")
    np.savez(nan, rig="cmu_mb", bone_names=np.array(seq.bone_names), rotvec=np.full_like(seq.rotvec, np.nan),
             transl=seq.transl, fps=30.0)
    assert_one_line_error(*run("poses", "info", str(nan)), "NaN")
    wrong_rig = tmp_path / "smpl.npz"
    np.savez(wrong_rig, rig="smpl", bone_names=np.array(seq.bone_names), rotvec=seq.rotvec, transl=seq.transl, fps=30.0)
    assert_one_line_error(*run("poses", "info", str(wrong_rig)), "made for rig 'smpl'")
    bvh = tmp_path / "bad.bvh"
    bvh.write_text("HIERARCHY\nROOT Hips\n{\n")
    assert_one_line_error(*run("poses", "info", str(bvh)), "unexpected end of file")
    empty = tmp_path / "empty.bvh"
    empty.write_text("")
    assert_one_line_error(*run("poses", "convert", str(empty), str(tmp_path / "x.npz")), "empty file")
    assert not (tmp_path / "x.npz").exists()
