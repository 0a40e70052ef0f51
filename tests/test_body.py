import socket

import numpy as np
import pytest
import torch
import trimesh

from gdna_cli.body import (
    BETA_NAMES,
    CACHE_ENV,
    anny_cache_dir,
    check_betas,
    forward_kinematics,
    linear_blend_skinning,
)
from gdna_cli.errors import BetasError
from gdna_cli.geometry import inside


def test_rig_and_topology(body):
    assert body.num_bones == 31
    assert body.bone_names[0] == "Hips" and "LeftUpLeg" in body.bone_names and "RightHand" in body.bone_names
    assert all(p < j for j, p in enumerate(body.parents))
    w = body.skinning_weights
    assert w.shape == (body.num_vertices, 31) and w.dtype == torch.float32
    assert torch.allclose(w.sum(1), torch.ones(body.num_vertices), atol=1e-5)
    rest = body.rest(body.neutral_betas())
    mesh = trimesh.Trimesh(rest.vertices[0].numpy(), body.faces.numpy(), process=False)
    assert mesh.is_watertight and len(mesh.split(only_watertight=False)) == 1
    assert rest.vertices.dtype == torch.float32


def test_conventions_z_up_facing_minus_y(body):
    rest = body.rest(body.neutral_betas())
    j = {n: i for i, n in enumerate(body.bone_names)}
    head, foot = rest.joints[0, j["Head"]], rest.joints[0, j["LeftFoot"]]
    assert head[2] - foot[2] > 1.0  # Z up
    assert rest.joints[0, j["LeftUpLeg"], 0] > 0  # the left side is +X
    toe = rest.tails[0, j["LeftToeBase"]]
    assert toe[1] < foot[1]  # toes point to -Y: the body faces -Y


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_our_lbs_reproduces_anny(body, seed):
    g = torch.Generator().manual_seed(seed)
    batch = 3
    betas = torch.rand(batch, 6, generator=g)
    rotvec = torch.randn(batch, body.num_bones, 3, generator=g) * 0.5
    transl = torch.randn(batch, 3, generator=g) * 0.5
    with torch.no_grad():
        ours = body.posed_vertices(betas, rotvec, transl)
        anny = body.anny_posed_vertices(betas, rotvec, transl)
    assert (ours - anny).norm(dim=-1).max() < 1e-5
    # And the pose actually moved the body (the check is not vacuous).
    rest = body.rest(betas)
    assert (ours - rest.vertices).norm(dim=-1).max() > 0.1


def test_rest_equals_annys_full_forward(body):
    """rest() builds Anny's rest model without its forward's skinning pass; the tensors must be Anny's own."""
    betas = torch.rand(4, 6, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        ours = body.rest(betas)
        full = body._anny(phenotype_kwargs=betas, return_bone_ends=True)
    assert torch.equal(ours.vertices, full["rest_vertices"])
    assert torch.equal(ours.joints, full["rest_bone_heads"]) and torch.equal(ours.tails, full["rest_bone_tails"])
    assert (ours.vertices[0] - ours.vertices[1]).norm(dim=-1).max() > 0.01  # the betas differ, so do the bodies


def test_betas_change_the_body(body):
    with torch.no_grad():
        short = body.rest(torch.tensor([[0.5, 0.5, 0.5, 0.5, 0.0, 0.5]]))
        tall = body.rest(torch.tensor([[0.5, 0.5, 0.5, 0.5, 1.0, 0.5]]))
    def height(r):
        return float(r.vertices[0, :, 2].max() - r.vertices[0, :, 2].min())
    assert height(tall) > height(short) + 0.1


def test_rest_is_differentiable_in_betas(body):
    betas = torch.full((1, 6), 0.5, requires_grad=True)
    body.rest(betas).vertices.sum().backward()
    assert betas.grad is not None and torch.isfinite(betas.grad).all() and betas.grad.abs().sum() > 0


def test_forward_kinematics_identity_and_rigid_child():
    joints = torch.tensor([[[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 2.0]]])
    parents = (-1, 0, 1)
    zero = torch.zeros(1, 3, 3)
    a = forward_kinematics(zero, torch.zeros(1, 3), joints, parents)
    assert torch.allclose(a, torch.eye(4).expand_as(a))
    rv = zero.clone()
    rv[0, 1] = torch.tensor([torch.pi / 2, 0.0, 0.0])  # bend at the middle joint about +X
    a = forward_kinematics(rv, torch.tensor([[1.0, 0.0, 0.0]]), joints, parents)
    tip = linear_blend_skinning(joints[:, 2:], torch.tensor([[0.0, 0.0, 1.0]]), a)
    assert torch.allclose(tip, torch.tensor([[[1.0, -1.0, 1.0]]]), atol=1e-6)


def test_canonical_pose_spreads_the_legs(body):
    j = {n: i for i, n in enumerate(body.bone_names)}
    with torch.no_grad():
        betas = body.neutral_betas()
        rest = body.rest(betas)
        a = body.canonical_transforms(rest.joints)
        ankles = body.posed_joints(rest.joints, a)[0, [j["LeftFoot"], j["RightFoot"]]]
    rest_gap = float(rest.joints[0, j["LeftFoot"], 0] - rest.joints[0, j["RightFoot"], 0])
    gap = float(ankles[0, 0] - ankles[1, 0])
    assert gap > rest_gap + 0.3  # 30 degrees on ~0.8 m legs moves each ankle out by ~0.4 m
    assert torch.allclose(ankles[0, 1:], ankles[1, 1:], atol=1e-4)  # symmetric


def test_auxiliary_samples(body):
    with torch.no_grad():
        pts, bone = body.canonical_bone_samples(body.neutral_betas(), per_bone=4)
        jp, jw = body.canonical_joint_targets(body.neutral_betas())
        canon = body.canonical_vertices(body.neutral_betas())[0].numpy()
    assert pts.shape == (1, 31 * 4, 3) and bone.shape == (31 * 4,)
    assert torch.allclose(jw.sum(1), torch.ones(len(jw)))
    assert ((jw == 0.5).sum(1) == 2).all()
    assert 20 <= jp.shape[1] < 31  # coincident hip/pelvis joints are skipped
    faces = body.faces.numpy()
    assert inside(canon, faces, pts[0].numpy()).mean() > 0.9  # bone points lie inside the canonical body
    assert inside(canon, faces, jp[0].numpy()).mean() > 0.9


@pytest.mark.parametrize("bad, msg", [
    ([0.5] * 5, "must have 6 values"),
    ([0.5, 0.5, 1.5, 0.5, 0.5, 0.5], "muscle = 1.5 is outside"),
    ([0.5, float("nan"), 0.5, 0.5, 0.5, 0.5], "NaN"),
])
def test_check_betas_errors(bad, msg):
    with pytest.raises(BetasError, match=msg):
        check_betas(bad)
    assert len(BETA_NAMES) == 6


def test_check_betas_accepts_batches():
    assert check_betas(np.full((4, 6), 0.25)).shape == (4, 6)


def test_cache_dir_is_configurable(monkeypatch, tmp_path):
    monkeypatch.setenv(CACHE_ENV, str(tmp_path))
    assert anny_cache_dir() == tmp_path / "anny"


def test_body_model_needs_no_network(monkeypatch):
    """Loading Anny from its cache and using it opens no socket."""
    from gdna_cli import body as body_module

    def refuse(*args, **kwargs):
        raise AssertionError("network access attempted")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)
    anny_model = body_module._build_anny.__wrapped__()  # bypass the in-process cache: read from disk
    with torch.no_grad():
        out = anny_model(phenotype_kwargs=torch.full((1, 6), 0.5))
    assert out["rest_vertices"].shape[-1] == 3
