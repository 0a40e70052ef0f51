import math

import torch

from gdna_cli.rotations import (
    euler_to_matrix,
    kabsch,
    matrix_to_euler_zyx,
    matrix_to_quaternion,
    matrix_to_rotvec,
    rotation_between,
    rotvec_to_matrix,
)


def random_rotvec(n, max_angle=math.pi, seed=0):
    g = torch.Generator().manual_seed(seed)
    axis = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=torch.float64), dim=-1)
    angle = torch.rand(n, 1, generator=g, dtype=torch.float64) * max_angle
    return axis * angle


def test_rotvec_matrix_round_trip_including_near_pi_and_zero():
    rv = torch.cat([random_rotvec(500), torch.zeros(1, 3, dtype=torch.float64),
                    torch.tensor([[0.0, 0.0, math.pi - 1e-9], [1e-9, 0.0, 0.0]], dtype=torch.float64)])
    r = rotvec_to_matrix(rv)
    assert torch.allclose(r @ r.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand_as(r), atol=1e-12)
    assert torch.allclose(torch.linalg.det(r), torch.ones(len(rv), dtype=torch.float64), atol=1e-12)
    back = rotvec_to_matrix(matrix_to_rotvec(r))
    assert (back - r).abs().max() < 1e-9


def test_rotvec_to_matrix_matches_axis_rotation():
    r = rotvec_to_matrix(torch.tensor([0.0, 0.0, math.pi / 2]))
    assert torch.allclose(r @ torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 1.0, 0.0]), atol=1e-6)


def test_quaternion_has_nonnegative_w_and_unit_norm():
    q = matrix_to_quaternion(rotvec_to_matrix(random_rotvec(200, seed=1)))
    assert (q[:, 0] >= 0).all()
    assert torch.allclose(q.norm(dim=-1), torch.ones(200, dtype=torch.float64), atol=1e-12)


def test_euler_zyx_round_trip_and_order():
    g = torch.Generator().manual_seed(2)
    angles = ((torch.rand(300, 3, generator=g, dtype=torch.float64) - 0.5)
              * torch.tensor([2 * math.pi, math.pi * 0.98, 2 * math.pi]))
    r = euler_to_matrix(angles, "ZYX")
    assert torch.allclose(matrix_to_euler_zyx(r), angles, atol=1e-9)
    # Channel order means R = Rz @ Ry @ Rx.
    z, y, x = (rotvec_to_matrix(torch.tensor(v, dtype=torch.float64)) for v in ([0, 0, 0.3], [0, 0.2, 0], [0.1, 0, 0]))
    assert torch.allclose(euler_to_matrix(torch.tensor([0.3, 0.2, 0.1], dtype=torch.float64), "ZYX"), z @ y @ x)


def test_euler_gimbal_lock_still_reconstructs_the_matrix():
    r = euler_to_matrix(torch.tensor([[0.4, math.pi / 2, 0.3]], dtype=torch.float64), "ZYX")
    assert torch.allclose(euler_to_matrix(matrix_to_euler_zyx(r), "ZYX"), r, atol=1e-6)


def test_rotation_between_including_opposite_directions():
    g = torch.Generator().manual_seed(3)
    a = torch.randn(100, 3, generator=g, dtype=torch.float64)
    b = torch.randn(100, 3, generator=g, dtype=torch.float64)
    b[0] = -a[0]
    b[1] = 2 * a[1]
    r = rotation_between(a, b)
    got = (r @ a[..., None])[..., 0]
    assert torch.allclose(torch.nn.functional.normalize(got, dim=-1), torch.nn.functional.normalize(b, dim=-1), atol=1e-9)


def test_kabsch_recovers_a_rotation():
    r = rotvec_to_matrix(torch.tensor([0.3, -1.2, 0.7], dtype=torch.float64))
    src = torch.randn(10, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    assert torch.allclose(kabsch(src, src @ r.T), r, atol=1e-10)
