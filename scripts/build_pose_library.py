"""Build the pose library in src/gdna_cli/assets/poses/ (procedural poses and CMU mocap clips).

Run from a checkout:  python scripts/build_pose_library.py [--cmu-dir /usr/share/assimp/models/BVH]
The CMU clips come from Debian's package assimp-testmodels. Output is deterministic.

Angles are radians, local rotations in world-aligned axes (X: the body's left, Y: back, Z: up):
a rotation about -X swings a thigh or an arm forward, about +X bends a knee or leans the torso forward.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import torch

from gdna_cli.body import forward_kinematics, load_body_model, transform_points
from gdna_cli.formats.bvh import bvh_to_pose
from gdna_cli.formats.poses import PoseSequence, library_dir, write_pose_npz
from gdna_cli.rotations import matrix_to_rotvec, rotation_between, rotvec_to_matrix

FPS = 30.0
CMU_CLIPS = {
    # name: (file, first frame, last frame, description) at the file's 120 fps, subsampled to 30 fps
    "cmu-01-01": ("01_01.bvh", 0, None, "CMU subject 01, trial 01 (playground)"),
    "cmu-01-03": ("01_03.bvh", 0, None, "CMU subject 01, trial 03 (playground)"),
}
CMU_SUBSAMPLE = 4
CMU_CREDIT = ("CMU Graphics Lab Motion Capture Database, mocap.cs.cmu.edu "
              "(BVH conversion by B. Hahne, via Debian assimp-testmodels)")


class Rig:
    def __init__(self):
        self.body = load_body_model()
        with torch.no_grad():
            rest = self.body.rest(self.body.neutral_betas())
        self.heads = rest.joints[0]
        self.tails = rest.tails[0]
        self.names = self.body.bone_names
        self.parents = self.body.parents
        self.j = {n: i for i, n in enumerate(self.names)}

    def zeros(self) -> torch.Tensor:
        return torch.zeros(len(self.names), 3)

    def globals(self, rotvec: torch.Tensor) -> torch.Tensor:
        local = rotvec_to_matrix(rotvec)
        out = [local[0]]
        for j in range(1, len(self.names)):
            out.append(out[self.parents[j]] @ local[j])
        return torch.stack(out)

    def aim(self, rotvec: torch.Tensor, bone: str, direction) -> torch.Tensor:
        """Set bone's local rotation so that it points along a world direction (its parents kept)."""
        j = self.j[bone]
        q_parent = self.globals(rotvec)[self.parents[j]]
        current = q_parent @ (self.tails[j] - self.heads[j])
        world = rotation_between(current, torch.tensor(direction, dtype=torch.float32))
        out = rotvec.clone()
        out[j] = matrix_to_rotvec(q_parent.T @ world @ q_parent)
        return out

    def rotate(self, rotvec: torch.Tensor, **angles) -> torch.Tensor:
        """Add rotations about world-aligned axes: rotate(r, LeftUpLeg=(-0.4, 0, 0)) (composed on the left)."""
        out = rotvec.clone()
        for name, rv in angles.items():
            j = self.j[name]
            r = rotvec_to_matrix(torch.tensor(rv, dtype=torch.float32)) @ rotvec_to_matrix(out[j])
            out[j] = matrix_to_rotvec(r)
        return out

    def lowest_point(self, rotvec: torch.Tensor, transl: torch.Tensor) -> torch.Tensor:
        """Per frame, the height of the lowest bone point. rotvec: (T, J, 3), transl: (T, 3) -> (T,)."""
        num_t = rotvec.shape[0]
        a = forward_kinematics(rotvec, transl, self.heads.expand(num_t, -1, -1), self.parents)
        pts = torch.cat([transform_points(a, self.heads), transform_points(a, self.tails)], dim=1)
        return pts[..., 2].min(dim=1).values

    def grounded(self, rotvec: torch.Tensor, lift: torch.Tensor | None = None) -> torch.Tensor:
        """Per-frame translation putting the lowest bone point at the rest pose's lowest, plus lift (T,)."""
        num_t = rotvec.shape[0]
        rest_low = torch.cat([self.heads, self.tails])[:, 2].min()
        transl = torch.zeros(num_t, 3)
        transl[:, 2] = rest_low - self.lowest_point(rotvec, transl)
        if lift is not None:
            transl[:, 2] += lift
        return transl


def mirror(side_angles: dict) -> dict:
    """Left-side rotations -> the same motion on the right side (mirror through the YZ plane)."""
    out = {}
    for name, (x, y, z) in side_angles.items():
        other = name.replace("Left", "Right") if "Left" in name else name.replace("Right", "Left")
        out[other] = (x, -y, -z)
    return out


def relaxed_arms(rig: Rig, r: torch.Tensor, spread: float = 0.18, bend: float = 0.35) -> torch.Tensor:
    """Arms hanging at the sides with slightly bent elbows."""
    for side, sx in (("Left", 1.0), ("Right", -1.0)):
        r = rig.aim(r, f"{side}Arm", (sx * spread, 0.0, -1.0))
        r = rig.aim(r, f"{side}ForeArm", (sx * spread * 0.6, -math.sin(bend), -math.cos(bend)))
        r = rig.aim(r, f"{side}Hand", (sx * spread * 0.6, -math.sin(bend), -math.cos(bend)))
    return r


def one_frame(rig: Rig, r: torch.Tensor, source: str, ground: bool = True) -> PoseSequence:
    rotvec = r[None]
    transl = rig.grounded(rotvec) if ground else torch.zeros(1, 3)
    return PoseSequence("cmu_mb", rig.names, rotvec.numpy(), transl.numpy(), FPS, source)


def a_pose(rig: Rig) -> PoseSequence:
    return one_frame(rig, rig.zeros(), "procedural: the rig's rest A-pose (all rotations zero)", ground=False)


def t_pose(rig: Rig) -> PoseSequence:
    r = rig.zeros()
    for side, sx in (("Left", 1.0), ("Right", -1.0)):
        for bone in ("Arm", "ForeArm", "Hand"):
            r = rig.aim(r, f"{side}{bone}", (sx, 0.0, 0.0))
    return one_frame(rig, r, "procedural: arms straight out to the sides")


def arms_up(rig: Rig) -> PoseSequence:
    r = rig.zeros()
    for side, sx in (("Left", 1.0), ("Right", -1.0)):
        for bone in ("Arm", "ForeArm", "Hand"):
            r = rig.aim(r, f"{side}{bone}", (sx * 0.3, -0.05, 1.0))
    return one_frame(rig, r, "procedural: both arms raised overhead")


def gait(rig: Rig, frames: int, hip_amp: float, knee_base: float, knee_amp: float, arm_amp: float,
         elbow: float, lean: float, flight: float, source: str) -> PoseSequence:
    """A looping in-place gait cycle (treadmill style): the last frame leads back to the first."""
    poses, lifts = [], []
    for t in range(frames):
        phase = 2 * math.pi * t / frames
        r = relaxed_arms(rig, rig.zeros(), bend=elbow)
        r = rig.rotate(r, LowerBack=(lean, 0.0, 0.0), Hips=(0.0, 0.0, 0.08 * math.sin(phase)))
        for side, ph in (("Left", phase), ("Right", phase + math.pi)):
            hip = hip_amp * math.sin(ph)
            # The knee bends most in the swing, when the thigh moves forward.
            knee = knee_base + knee_amp * max(0.0, math.sin(ph + 0.9)) ** 1.5
            foot = -0.5 * (knee - knee_base) * max(0.0, math.cos(ph)) + 0.1 * math.sin(ph)
            arm = -arm_amp * math.sin(ph)  # arms swing against the leg on the same side
            r = rig.rotate(r, **{f"{side}UpLeg": (-hip, 0.0, 0.0)})
            r = rig.rotate(r, **{f"{side}Leg": (knee, 0.0, 0.0), f"{side}Foot": (foot, 0.0, 0.0)})
            r = rig.rotate(r, **{f"{side}Arm": (arm, 0.0, 0.0)})
        poses.append(r)
        lifts.append(flight * max(0.0, math.cos(2 * phase)))
    rotvec = torch.stack(poses)
    transl = rig.grounded(rotvec, torch.tensor(lifts))
    return PoseSequence("cmu_mb", rig.names, rotvec.numpy(), transl.numpy(), FPS, source)


def walk(rig: Rig) -> PoseSequence:
    return gait(rig, 32, hip_amp=0.42, knee_base=0.08, knee_amp=0.75, arm_amp=0.3, elbow=0.3, lean=0.03,
                flight=0.0, source="procedural: in-place walk cycle, 32 frames, loops")


def run(rig: Rig) -> PoseSequence:
    return gait(rig, 20, hip_amp=0.75, knee_base=0.35, knee_amp=1.4, arm_amp=0.6, elbow=1.45, lean=0.22,
                flight=0.06, source="procedural: in-place run cycle, 20 frames, loops")


def sit_pose(rig: Rig) -> torch.Tensor:
    r = relaxed_arms(rig, rig.zeros(), spread=0.1, bend=1.2)
    for side in ("Left", "Right"):
        r = rig.rotate(r, **{f"{side}UpLeg": (-1.5, 0.0, 0.0)})
        r = rig.rotate(r, **{f"{side}Leg": (1.5, 0.0, 0.0)})
    return rig.rotate(r, LowerBack=(0.08, 0.0, 0.0))


def crouch_pose(rig: Rig, depth: float = 1.0) -> torch.Tensor:
    hip, knee = 1.85 * depth, 2.1 * depth
    r = rig.zeros()
    for side, sx in (("Left", 1.0), ("Right", -1.0)):
        r = rig.rotate(r, **{f"{side}UpLeg": (-hip, 0.0, -sx * 0.12 * depth)})
        r = rig.rotate(r, **{f"{side}Leg": (knee, 0.0, 0.0), f"{side}Foot": (hip - knee, 0.0, 0.0)})
    r = rig.rotate(r, LowerBack=(0.55 * depth, 0.0, 0.0), Spine=(0.15 * depth, 0.0, 0.0))
    for side, sx in (("Left", 1.0), ("Right", -1.0)):
        for bone in ("Arm", "ForeArm"):
            r = rig.aim(r, f"{side}{bone}", (sx * 0.25, -1.0, -0.35 * depth))
    return r


def sit(rig: Rig) -> PoseSequence:
    return one_frame(rig, sit_pose(rig), "procedural: seated (on an invisible chair), hands on the thighs")


def crouch(rig: Rig) -> PoseSequence:
    return one_frame(rig, crouch_pose(rig), "procedural: deep crouch, feet flat, arms forward for balance")


def jump(rig: Rig) -> PoseSequence:
    """Crouch, take off with the arms swinging up, fly, land and recover: 30 frames."""
    stand = relaxed_arms(rig, rig.zeros())
    low = crouch_pose(rig, 0.55)
    up = rig.zeros()
    for side, sx in (("Left", 1.0), ("Right", -1.0)):
        for bone in ("Arm", "ForeArm", "Hand"):
            up = rig.aim(up, f"{side}{bone}", (sx * 0.35, -0.2, 1.0))
        up = rig.rotate(up, **{f"{side}Foot": (-0.5, 0.0, 0.0)})
    tuck = rig.rotate(up, LeftUpLeg=(-0.6, 0.0, 0.0), RightUpLeg=(-0.6, 0.0, 0.0))
    tuck = rig.rotate(tuck, LeftLeg=(1.0, 0.0, 0.0), RightLeg=(1.0, 0.0, 0.0))
    keys = [(0, stand), (7, low), (11, up), (16, tuck), (21, up), (25, low), (29, stand)]
    air_start, air_end, height = 11, 21, 0.35
    frames, lifts = [], []
    for t in range(30):
        for (t0, p0), (t1, p1) in zip(keys[:-1], keys[1:]):
            if t0 <= t <= t1:
                s = (t - t0) / (t1 - t0)
                s = s * s * (3 - 2 * s)
                frames.append((1 - s) * p0 + s * p1)
                break
        u = (t - air_start) / (air_end - air_start)
        lifts.append(4 * height * u * (1 - u) if 0 < u < 1 else 0.0)
    rotvec = torch.stack(frames)
    transl = rig.grounded(rotvec, torch.tensor(lifts))
    return PoseSequence("cmu_mb", rig.names, rotvec.numpy(), transl.numpy(), FPS,
                        "procedural: standing jump with arm swing, 30 frames")


def cmu_clip(rig: Rig, cmu_dir: Path, name: str) -> PoseSequence:
    file, first, last, desc = CMU_CLIPS[name]
    seq = bvh_to_pose(cmu_dir / file, center=True, source=f"{desc}; {CMU_CREDIT}")
    seq = seq.frames(f"{first}:{'' if last is None else last}:{CMU_SUBSAMPLE}")
    return seq


PROCEDURAL = {"a-pose": a_pose, "t-pose": t_pose, "arms-up": arms_up, "walk": walk, "run": run,
              "sit": sit, "crouch": crouch, "jump": jump}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--cmu-dir", type=Path, default=Path("/usr/share/assimp/models/BVH"))
    ap.add_argument("--out", type=Path, default=library_dir())
    args = ap.parse_args()
    rig = Rig()
    with torch.no_grad():
        for name, make in PROCEDURAL.items():
            seq = make(rig)
            write_pose_npz(args.out / f"{name}.npz", seq)
            print(f"{name:10s} {seq.num_frames:4d} frames  {seq.source}")
        for name in CMU_CLIPS:
            seq = cmu_clip(rig, args.cmu_dir, name)
            write_pose_npz(args.out / f"{name}.npz", seq)
            print(f"{name:10s} {seq.num_frames:4d} frames  {seq.source}")


if __name__ == "__main__":
    main()
