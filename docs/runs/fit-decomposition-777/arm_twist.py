"""How the registration's arms differ from GT: per arm bone, the twist about the bone's own axis and the swing of
the axis, from the bones' world rotations (registration and GT, both in the registration's normalised frame).

Usage: python arm_twist.py SCAN.ply [...]: registers each synth scan (as gdna fit --body-only) and prints one line
per scan and arm bone, angles in degrees.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

from gdna_cli.body import load_body_model
from gdna_cli.fit.command import register_loaded
from gdna_cli.fit.config import RegistrationConfig
from gdna_cli.fit.full import torch_threads
from gdna_cli.fit.scan import load_scan
from gdna_cli.rotations import matrix_to_quaternion, matrix_to_rotvec, rotvec_to_matrix

BONES = ("LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand", "RightShoulder", "RightArm", "RightForeArm", "RightHand")


def gt_in_normalised(body, gt, M):
    """GT rotvec (J, 3) and transl (3,) in the frame x_n = M x (M rigid): the root takes R, t' = R h0 + R t - h0 + c."""
    R = M[:3, :3]
    with torch.no_grad():
        h0 = body.rest(torch.as_tensor(gt["betas"], dtype=torch.float32)[None]).joints[0, 0].numpy().astype(np.float64)
    rotvec = gt["rotvec"].astype(np.float64).copy()
    rotvec[0] = matrix_to_rotvec(torch.as_tensor(R @ rotvec_to_matrix(torch.as_tensor(rotvec[0])).numpy())).numpy()
    return rotvec, R @ h0 + R @ gt["transl"] - h0 + M[:3, 3]


def world_rotations(body, betas, rotvec, transl):
    with torch.no_grad():
        joints = body.rest(torch.as_tensor(betas, dtype=torch.float32)[None]).joints
        a = body.bone_transforms(joints, torch.as_tensor(rotvec, dtype=torch.float32)[None],
                                 torch.as_tensor(transl, dtype=torch.float32)[None])
    return a[0, :, :3, :3].double(), joints[0].double()


def main(paths: list[str]) -> None:
    body, rc = load_body_model("cpu"), RegistrationConfig()
    names = list(body.bone_names)
    children = {j: [k for k, p in enumerate(body.parents) if p == j] for j in range(len(names))}
    for path in paths:
        scan = load_scan(Path(path), rc)
        gt = np.load(str(path).replace(".ply", ".npz"))
        with torch_threads(1):
            reg = register_loaded(scan, config=rc, log=lambda m: None)
        gt_rotvec, gt_transl = gt_in_normalised(body, gt, reg.scan_to_normalised)
        w_reg, _ = world_rotations(body, reg.betas, reg.rotvec, reg.transl)
        w_gt, joints = world_rotations(body, gt["betas"], gt_rotvec, gt_transl)
        cells = []
        for name in BONES:
            j = names.index(name)
            axis = joints[children[j][0]] - joints[j]
            axis = axis / axis.norm()
            q = matrix_to_quaternion(w_gt[j].T @ w_reg[j])  # (w, x, y, z), the rest-frame difference
            twist = 2 * torch.atan2((q[1:] * axis).sum(), q[0])
            twist = (twist + np.pi) % (2 * np.pi) - np.pi
            swing = torch.arccos(torch.clamp(((w_gt[j] @ axis) * (w_reg[j] @ axis)).sum(), -1, 1))
            cells.append(f"{name} twist {np.degrees(float(twist)):+6.1f} swing {np.degrees(float(swing)):5.1f}")
        print(Path(path).stem, "|", " | ".join(cells), flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
