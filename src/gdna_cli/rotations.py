"""Rotation conversions over batched tensors: axis-angle, matrices, Euler angles.

All functions broadcast over leading dimensions and keep dtype and device.
Matrices act on column vectors: ``y = R @ x``.
"""

from __future__ import annotations

import torch

# Below this angle (radians) the series expansions of sin(t)/t and (1 - cos(t))/t^2 are used.
_SMALL_ANGLE = 1e-6

_AXIS_INDEX = {"X": 0, "Y": 1, "Z": 2}


def skew(v: torch.Tensor) -> torch.Tensor:
    """Cross-product matrices.

    v: (..., 3) -> (..., 3, 3) with skew(v) @ x == cross(v, x).
    """
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(v.shape[:-1] + (3, 3))


def rotvec_to_matrix(rotvec: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula, smooth at zero.

    rotvec: (..., 3) axis * angle in radians -> (..., 3, 3).
    """
    theta2 = (rotvec * rotvec).sum(-1, keepdim=True)[..., None]  # (..., 1, 1)
    small = theta2 < _SMALL_ANGLE**2
    safe2 = torch.where(small, torch.ones_like(theta2), theta2)
    theta = safe2.sqrt()
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / safe2)
    k = skew(rotvec)
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device)
    return eye + a * k + b * (k @ k)


def matrix_to_rotvec(matrix: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`rotvec_to_matrix`, angle in [0, pi], via the unit quaternion.

    matrix: (..., 3, 3) rotation -> (..., 3).
    """
    q = matrix_to_quaternion(matrix)  # (w, x, y, z) with w >= 0
    w, xyz = q[..., :1], q[..., 1:]
    sin_half = xyz.norm(dim=-1, keepdim=True)
    angle = 2.0 * torch.atan2(sin_half, w)
    small = sin_half < _SMALL_ANGLE
    scale = torch.where(small, 2.0 / w.clamp_min(_SMALL_ANGLE), angle / sin_half.clamp_min(_SMALL_ANGLE))
    return xyz * scale


def matrix_to_quaternion(matrix: torch.Tensor) -> torch.Tensor:
    """Rotation matrices to unit quaternions (w, x, y, z) with w >= 0.

    matrix: (..., 3, 3) -> (..., 4). Uses the numerically best of the four standard branches.
    """
    m = matrix
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    # 4 * q_i^2 for each component, from the trace identities.
    q_abs = torch.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], dim=-1
    ).clamp_min(0.0).sqrt()
    # Candidate quaternions, each computed from the branch whose component is largest.
    c0 = torch.stack(
        [q_abs[..., 0] ** 2, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1
    )
    c1 = torch.stack(
        [m[..., 2, 1] - m[..., 1, 2], q_abs[..., 1] ** 2, m[..., 1, 0] + m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0]], -1
    )
    c2 = torch.stack(
        [m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] + m[..., 0, 1], q_abs[..., 2] ** 2, m[..., 2, 1] + m[..., 1, 2]], -1
    )
    c3 = torch.stack(
        [m[..., 1, 0] - m[..., 0, 1], m[..., 2, 0] + m[..., 0, 2], m[..., 2, 1] + m[..., 1, 2], q_abs[..., 3] ** 2], -1
    )
    cands = torch.stack([c0, c1, c2, c3], dim=-2)  # (..., 4, 4)
    cands = cands / (2.0 * q_abs[..., :, None].clamp_min(0.1))
    best = q_abs.argmax(dim=-1)
    q = torch.gather(cands, -2, best[..., None, None].expand(best.shape + (1, 4))).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def axis_rotation(axis: str, angle: torch.Tensor) -> torch.Tensor:
    """Rotation about a coordinate axis.

    axis: "X", "Y" or "Z"; angle: (...) radians -> (..., 3, 3).
    """
    i = _AXIS_INDEX[axis]
    rotvec = torch.zeros(angle.shape + (3,), dtype=angle.dtype, device=angle.device)
    rotvec[..., i] = angle
    return rotvec_to_matrix(rotvec)


def euler_to_matrix(angles: torch.Tensor, order: str) -> torch.Tensor:
    """Euler angles in the BVH sense: R = R_order[0](a0) @ R_order[1](a1) @ R_order[2](a2).

    angles: (..., 3) radians, in the order given; order: e.g. "ZYX" -> (..., 3, 3).
    """
    r = axis_rotation(order[0], angles[..., 0])
    for k in (1, 2):
        r = r @ axis_rotation(order[k], angles[..., k])
    return r


def matrix_to_euler_zyx(matrix: torch.Tensor) -> torch.Tensor:
    """Inverse of ``euler_to_matrix(., "ZYX")``: angles (z, y, x) in radians.

    matrix: (..., 3, 3) -> (..., 3). At gimbal lock (|y| = 90 deg) x is set to 0.
    """
    m = matrix
    sy = (-m[..., 2, 0]).clamp(-1.0, 1.0)
    y = torch.asin(sy)
    cos_y = torch.sqrt(m[..., 0, 0] ** 2 + m[..., 1, 0] ** 2)
    locked = cos_y < _SMALL_ANGLE
    z = torch.where(locked, torch.atan2(-m[..., 0, 1], m[..., 1, 1]), torch.atan2(m[..., 1, 0], m[..., 0, 0]))
    x = torch.where(locked, torch.zeros_like(y), torch.atan2(m[..., 2, 1], m[..., 2, 2]))
    return torch.stack([z, y, x], dim=-1)


def rotation_between(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """The smallest rotation taking direction a to direction b.

    a, b: (..., 3), any non-zero length -> (..., 3, 3) with R @ a/|a| == b/|b|.
    For opposite directions a half turn about an axis orthogonal to a is returned.
    """
    a = a / a.norm(dim=-1, keepdim=True)
    b = b / b.norm(dim=-1, keepdim=True)
    axis = torch.linalg.cross(a, b)
    sin = axis.norm(dim=-1, keepdim=True)
    cos = (a * b).sum(-1, keepdim=True)
    # A fallback axis orthogonal to a, for the opposite-direction case.
    helper = torch.zeros_like(a)
    helper[..., 0] = 1.0
    ortho = torch.linalg.cross(a, helper)
    use_y = ortho.norm(dim=-1, keepdim=True) < 1e-3
    helper_y = torch.zeros_like(a)
    helper_y[..., 1] = 1.0
    ortho = torch.where(use_y, torch.linalg.cross(a, helper_y), ortho)
    ortho = ortho / ortho.norm(dim=-1, keepdim=True)
    degenerate = sin < _SMALL_ANGLE
    unit_axis = torch.where(degenerate, ortho, axis / sin.clamp_min(_SMALL_ANGLE))
    angle = torch.atan2(sin, cos)
    return rotvec_to_matrix(unit_axis * angle)


def kabsch(source: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The rotation R minimising sum |R @ source_i - target_i|^2 (no translation).

    source, target: (N, 3) -> (3, 3), a proper rotation (det +1).
    """
    h = source.T @ target
    u, _, vt = torch.linalg.svd(h)
    d = torch.sign(torch.linalg.det(vt.T @ u.T))
    fix = torch.diag(torch.stack([torch.ones_like(d), torch.ones_like(d), d]))
    return vt.T @ fix @ u.T
