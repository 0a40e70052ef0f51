import os
import zipfile

import numpy as np
import pytest

from gdna_cli.errors import PoseFormatError
from gdna_cli.formats.poses import (
    PoseSequence,
    library_dir,
    library_names,
    load_library_pose,
    load_pose,
    parse_frame_slice,
    read_pose_npz,
    resolve_pose_path,
    write_pose_npz,
)

BONES = tuple(f"b{i}" for i in range(4))


def make_seq(frames=5, rig="cmu_mb", bones=BONES):
    rng = np.random.default_rng(0)
    return PoseSequence(rig, bones, rng.normal(size=(frames, len(bones), 3)).astype(np.float32) * 0.3,
                        rng.normal(size=(frames, 3)).astype(np.float32), 30.0, "test")


def test_npz_round_trip(tmp_path):
    seq = make_seq()
    path = write_pose_npz(tmp_path / "p.npz", seq)
    back = load_pose(path, bone_names=BONES)
    assert back.bone_names == BONES and back.fps == 30.0 and back.source == "test"
    np.testing.assert_array_equal(back.rotvec, seq.rotvec)
    np.testing.assert_array_equal(back.transl, seq.transl)
    assert [p.name for p in tmp_path.iterdir()] == ["p.npz"]  # no temp file left


def write_raw(path, **arrays):
    np.savez(path, **arrays)
    return path


def good_arrays(**over):
    seq = make_seq()
    d = dict(rig="cmu_mb", bone_names=np.array(BONES), rotvec=seq.rotvec, transl=seq.transl, fps=30.0)
    d.update(over)
    return {k: v for k, v in d.items() if v is not None}


@pytest.mark.parametrize("over, msg", [
    (dict(fps=None), "missing keys fps"),
    (dict(rotvec=np.zeros((5, 3, 3), np.float32)), r"rotvec must have shape \(T, 4, 3\)"),
    (dict(transl=np.zeros((4, 3), np.float32)), r"transl must have shape \(5, 3\)"),
    (dict(rig="smpl"), "made for rig 'smpl'"),
    (dict(rotvec=np.full((5, 4, 3), np.nan, np.float32)), "rotvec contains NaN"),
    (dict(transl=np.full((5, 3), np.inf, np.float32)), "transl contains NaN"),
    (dict(rotvec=np.full((5, 4, 3), 90.0, np.float32)), "expected radians"),
    (dict(fps=-1.0), "fps must be a positive"),
    (dict(bone_names=np.array(["x", "y", "z", "w"])), "bone_names do not match"),
    (dict(rotvec=np.zeros((0, 4, 3), np.float32), transl=np.zeros((0, 3), np.float32)), "has no frames"),
])
def test_validation_errors(tmp_path, over, msg):
    path = write_raw(tmp_path / "bad.npz", **good_arrays(**over))
    with pytest.raises(PoseFormatError, match=msg):
        load_pose(path, bone_names=BONES)


def test_unreadable_files(tmp_path):
    empty = tmp_path / "empty.npz"
    empty.write_bytes(b"")
    text = tmp_path / "text.npz"
    text.write_text("hello")
    trunc = tmp_path / "trunc.npz"
    write_raw(trunc, **good_arrays())
    trunc.write_bytes(trunc.read_bytes()[:200])
    for p in (empty, text, trunc):
        with pytest.raises(PoseFormatError, match="not a readable pose"):
            read_pose_npz(p)
    with pytest.raises(PoseFormatError, match="no such file"):
        load_pose(tmp_path / "missing.npz")


def test_pickled_objects_are_refused(tmp_path):
    path = tmp_path / "obj.npz"
    np.savez(path, **good_arrays(rotvec=np.array([object()] * 3, dtype=object)))
    with pytest.raises(PoseFormatError, match="not a readable pose"):
        read_pose_npz(path)


def test_frame_slicing():
    seq = make_seq(frames=10)
    assert seq.frames("2:8:2").num_frames == 3 and seq.frames("2:8:2").fps == 15.0
    assert seq.frames("3").num_frames == 1
    assert seq.frames("-1").num_frames == 1
    assert seq.frames(None) is seq
    np.testing.assert_array_equal(seq.frames("::3").rotvec, seq.rotvec[::3])
    for bad in ("a:b", "1:2:0", "1:2:3:4"):
        with pytest.raises(PoseFormatError):
            parse_frame_slice(bad)
    with pytest.raises(PoseFormatError, match="selects no frame"):
        seq.frames("20:30")


def test_library_contents():
    names = library_names()
    required = {"a-pose", "t-pose", "walk", "run", "sit", "crouch", "arms-up", "jump", "cmu-01-01", "cmu-01-03"}
    assert required <= set(names) and len(names) >= 10
    for name in names:
        seq = load_pose(name)
        assert seq.rig == "cmu_mb" and len(seq.bone_names) == 31
        assert seq.source
    assert load_pose("walk").num_frames >= 30
    assert "CMU" in load_pose("cmu-01-01").source


def test_walk_cycle_loops():
    seq = load_pose("walk")
    step = np.abs(np.diff(seq.rotvec, axis=0)).max()
    wrap = np.abs(seq.rotvec[0] - seq.rotvec[-1]).max()
    assert wrap <= 1.5 * step  # the last frame leads back to the first as smoothly as any other step


def test_library_names_resolve(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert resolve_pose_path("walk") == library_dir() / "walk.npz"
    assert resolve_pose_path("walk.npz") == library_dir() / "walk.npz"
    # A file in the working directory wins over the library.
    write_pose_npz(tmp_path / "walk.npz", make_seq())
    assert resolve_pose_path("walk.npz").resolve() == tmp_path / "walk.npz"
    with pytest.raises(PoseFormatError, match="unknown pose 'nosuch'"):
        resolve_pose_path("nosuch")
    with pytest.raises(PoseFormatError, match="no such file"):
        resolve_pose_path("dir/nosuch.npz")
    os.mkdir("folder")
    with pytest.raises(PoseFormatError, match="is a folder"):
        resolve_pose_path("folder")
    # A folder named like a library pose cannot be a pose: the name means the library's.
    os.mkdir("sit")
    assert resolve_pose_path("sit") == library_dir() / "sit.npz"


def test_library_pose_ignores_the_working_directory(tmp_path, monkeypatch):
    """The tool's own library loads (synth's pose sources, the registration's priors) never read the user's files."""
    monkeypatch.chdir(tmp_path)
    other = make_seq()
    write_pose_npz(tmp_path / "walk.npz", other)
    (tmp_path / "walk").write_bytes(b"not a pose")
    os.mkdir("sit")
    walk = load_library_pose("walk")
    assert walk.num_frames == load_pose(library_dir() / "walk.npz").num_frames != other.num_frames
    assert load_library_pose("sit").num_frames >= 1
    with pytest.raises(PoseFormatError, match="unknown library pose 'nosuch'"):
        load_library_pose("nosuch")


def test_unwritable_output_leaves_nothing(tmp_path):
    with pytest.raises(Exception, match="does not exist"):
        write_pose_npz(tmp_path / "no" / "p.npz", make_seq())
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if os.access(ro, os.W_OK):
            pytest.skip("running as a user who can write anywhere")
        with pytest.raises(Exception, match="cannot write"):
            write_pose_npz(ro / "p.npz", make_seq())
    finally:
        ro.chmod(0o700)


def test_library_files_ship_in_the_wheel(tmp_path):
    """The pose files are package data, so an installed wheel finds them too."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp_path),
                          str(root)], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    (wheel,) = tmp_path.glob("gdna_cli-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    shipped = {Path(n).stem for n in names if n.startswith("gdna_cli/assets/poses/") and n.endswith(".npz")}
    assert shipped == set(library_names())
    assert "gdna_cli/assets/poses/README.md" in names
    # the default model and its provenance ship too (gdna sample works without --model)
    assert {"gdna_cli/assets/models/default.pt", "gdna_cli/assets/models/README.md",
            "gdna_cli/assets/models/default.metrics.json"} <= set(names)
