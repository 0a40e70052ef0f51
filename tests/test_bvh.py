import numpy as np
import pytest
import torch

from gdna_cli.errors import PoseFormatError
from gdna_cli.formats.bvh import bvh_to_pose, parse_bvh, pose_to_bvh, read_bvh
from gdna_cli.formats.poses import PoseSequence, load_pose

CMU_DIR = "/usr/share/assimp/models/BVH"


def posed_joints(body, seq):
    with torch.no_grad():
        rest = body.rest(body.neutral_betas())
        a = body.bone_transforms(rest.joints.expand(seq.num_frames, -1, -1), torch.from_numpy(seq.rotvec),
                                 torch.from_numpy(seq.transl))
        return body.posed_joints(rest.joints, a)


def random_pose(body, frames=6, seed=0):
    rng = np.random.default_rng(seed)
    rotvec = (rng.normal(size=(frames, body.num_bones, 3)) * 0.5).astype(np.float32)
    transl = (rng.normal(size=(frames, 3)) * 0.3).astype(np.float32)
    return PoseSequence("cmu_mb", body.bone_names, rotvec, transl, 24.0, "random")


def test_round_trip_npz_bvh_npz_within_1mm(body, rig_skeleton, tmp_path):
    seq = random_pose(body)
    pose_to_bvh(seq, tmp_path / "m.bvh", rig=rig_skeleton)
    back = bvh_to_pose(tmp_path / "m.bvh", ground=False, rig=rig_skeleton)
    assert back.num_frames == seq.num_frames and back.fps == pytest.approx(24.0)
    err = (posed_joints(body, seq) - posed_joints(body, back)).norm(dim=-1)
    assert err.max() < 1e-3
    assert (posed_joints(body, seq) - posed_joints(body, random_pose(body, seed=1))).norm(dim=-1).max() > 0.1


def test_round_trip_of_library_motion_with_default_import(body, rig_skeleton, tmp_path):
    seq = load_pose("jump")
    pose_to_bvh(seq, tmp_path / "jump.bvh", rig=rig_skeleton)
    back = bvh_to_pose(tmp_path / "jump.bvh", rig=rig_skeleton)  # grounding is a no-op on a grounded clip
    assert (posed_joints(body, seq) - posed_joints(body, back)).norm(dim=-1).max() < 1e-3


def test_exported_bvh_is_a_valid_cmu_hierarchy(body, rig_skeleton, tmp_path):
    pose_to_bvh(load_pose("walk"), tmp_path / "w.bvh", rig=rig_skeleton)
    motion = read_bvh(tmp_path / "w.bvh")
    assert motion.skeleton.names == list(body.bone_names)
    assert motion.frames.shape == (32, 6 + 3 * 30)
    assert motion.frame_time == pytest.approx(1 / 30)


@pytest.fixture(scope="module")
def cmu_clip(rig_skeleton):
    import os

    path = f"{CMU_DIR}/01_01.bvh"
    if not os.path.exists(path):
        pytest.skip("Debian package assimp-testmodels is not installed")
    return bvh_to_pose(path, rig=rig_skeleton)


def test_cmu_import_retargets_the_t_pose(body, cmu_clip):
    """Frame 0 of CMU clips is the T-pose: the retargeted arms must be horizontal, legs vertical."""
    j = {n: i for i, n in enumerate(body.bone_names)}
    joints = posed_joints(body, cmu_clip.frames("0"))[0]
    for side in ("Left", "Right"):
        arm = joints[j[f"{side}Hand"]] - joints[j[f"{side}Arm"]]
        assert abs(float(arm[2])) < 0.12 * float(arm.norm())  # within ~7 degrees of horizontal
        leg = joints[j[f"{side}Foot"]] - joints[j[f"{side}UpLeg"]]
        assert float(-leg[2]) > 0.95 * float(leg.norm())
    head_up = joints[j["Head"]] - joints[j["Hips"]]
    assert float(head_up[2]) > 0.9 * float(head_up.norm())
    assert cmu_clip.fps == 120.0 and cmu_clip.num_frames == 2752


def test_cmu_import_units_and_grounding(body, cmu_clip):
    joints = posed_joints(body, cmu_clip.frames("::50"))
    rest = body.rest(body.neutral_betas())
    floor = float(torch.cat([rest.joints, rest.tails], 1)[0, :, 2].min())
    # Feet on the floor at some frame, never far below it; the root stays within a playground.
    lowest = joints[..., 2].min(dim=1).values
    assert lowest.min() > floor - 0.05
    travel = (joints[:, 0, :2] - joints[0, 0, :2]).norm(dim=-1).max()
    assert 0.5 < travel < 20.0  # metres: 01_01 moves around a playground


@pytest.mark.parametrize("text, msg", [
    ("", "empty file"),
    ("garbage", "expected 'HIERARCHY'"),
    ("HIERARCHY\nROOT Hips\n{\nOFFSET 0 0 x\n", "expected a number"),
    ("HIERARCHY\nROOT Hips\n{\nOFFSET 0 0 0\nCHANNELS 3 Xrotation Yrotation Wrotation\n}\n", "unknown channel"),
    ("HIERARCHY\nROOT Hips\n{\nOFFSET 0 0 0\nCHANNELS 3 Zrotation Yrotation Xrotation\n}\n"
     "MOTION\nFrames: 2\nFrame Time: 0.1\n1 2 3\n", "promises 2 frames"),
    ("HIERARCHY\nROOT Hips\n{\nOFFSET 0 0 0\nCHANNELS 3 Zrotation Yrotation Xrotation\n}\n"
     "MOTION\nFrames: 1\nFrame Time: 0\n1 2 3\n", "bad frame time"),
    ("HIERARCHY\nROOT Hips\n{\nOFFSET 0 0 0\nCHANNELS 3 Zrotation Yrotation Xrotation\n}\n"
     "MOTION\nFrames: 1\nFrame Time: 0.1\n1 nan 3\n", "NaN"),
    ("HIERARCHY\nROOT Hips\n{\nOFFSET 0 0 0\nCHANNELS 3 Zrotation Yrotation Xrotation\n", "unexpected end of file"),
])
def test_parse_errors(text, msg):
    with pytest.raises(PoseFormatError, match=msg):
        parse_bvh(text, "t.bvh")


def test_extra_frames_are_ignored():
    text = ("HIERARCHY\nROOT Hips\n{\nOFFSET 0 0 0\nCHANNELS 3 Zrotation Yrotation Xrotation\n}\n"
            "MOTION\nFrames: 1\nFrame Time: 0.1\n1 2 3\n4 5 6\n")
    assert parse_bvh(text).frames.shape == (1, 3)


def test_wrong_skeleton_is_refused(tmp_path, rig_skeleton):
    text = ("HIERARCHY\nROOT Hips\n{\nOFFSET 0 0 0\nCHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation\n"
            "JOINT Chest\n{\nOFFSET 0 10 0\nCHANNELS 3 Zrotation Yrotation Xrotation\nEnd Site\n{\nOFFSET 0 5 0\n}\n}\n}\n"
            "MOTION\nFrames: 1\nFrame Time: 0.1\n0 0 0 0 0 0 0 0 0\n")
    (tmp_path / "other.bvh").write_text(text)
    with pytest.raises(PoseFormatError, match="not a CMU-skeleton BVH"):
        bvh_to_pose(tmp_path / "other.bvh", rig=rig_skeleton)


def test_binary_bvh_is_refused(tmp_path):
    (tmp_path / "bin.bvh").write_bytes(bytes(range(256)))
    with pytest.raises(PoseFormatError, match="not a text BVH"):
        read_bvh(tmp_path / "bin.bvh")
