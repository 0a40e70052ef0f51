"""Forward skinning inversion on an analytic two-bone field: roots, implicit gradients, normals."""

import math

import pytest
import torch

from gdna_cli.model.deformer import (
    BroydenConfig,
    attach_gradients,
    build_skinning_grid,
    field_blended_fn,
    grid_blended_fn,
    jacobian,
    normals_from_jacobian,
    search_roots,
    skin_normals,
    skin_points,
)
from gdna_cli.rotations import rotvec_to_matrix

TIGHT = BroydenConfig(max_iter=50, tol=1e-9, diverge=1.0)


@pytest.fixture(autouse=True)
def float64():
    """These tests compare against finite differences: run them in double precision, then restore."""
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(previous)


def two_bone_weights(sharpness):
    """An arm along x: bone 0 for x < 0, bone 1 for x > 0, blended smoothly over the elbow."""

    def fn(x, subject):
        w1 = torch.sigmoid(sharpness * x[:, 0])
        return torch.stack([1 - w1, w1], dim=-1)

    return fn


def two_bone_transforms(angle, batch=1):
    """Bone 0 fixed; bone 1 bends about z at the elbow (origin). angle: scalar tensor."""
    t = torch.eye(4).repeat(batch, 2, 1, 1)
    rv = torch.zeros(3, dtype=angle.dtype) + torch.stack([angle * 0, angle * 0, angle])
    t = t.clone()
    t[:, 1, :3, :3] = rotvec_to_matrix(rv)
    return t


def arm_points(n, seed=0):
    """Points inside a capsule of radius 0.15 along x in [-1, 1]."""
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, generator=g) * 2 - 1
    r = 0.15 * torch.rand(n, generator=g).sqrt()
    phi = torch.rand(n, generator=g) * 2 * math.pi
    return torch.stack([x, r * torch.cos(phi), r * torch.sin(phi)], -1)


def forward(x, weights_fn, transforms):
    subject = torch.zeros(len(x), dtype=torch.long)
    return skin_points(x[None], weights_fn(x, subject)[None], transforms)[0]


@pytest.mark.parametrize("use_grid", [False, True])
def test_roots_reproduce_the_posed_points(use_grid):
    weights_fn = two_bone_weights(torch.tensor(8.0))
    transforms = two_bone_transforms(torch.tensor(math.radians(70)))
    canon = arm_points(4000)
    posed = forward(canon, weights_fn, transforms)
    bones = torch.tensor([0, 1])
    if use_grid:
        grid = build_skinning_grid(weights_fn, transforms, torch.tensor([-1.2, -1.2, -0.3]), torch.tensor([1.2, 1.2, 0.3]),
                                   (16, 96, 96))
        blended_fn = grid_blended_fn(grid)
        config = BroydenConfig()  # Fast-SNARF settings
    else:
        blended_fn = field_blended_fn(weights_fn, transforms)
        config = BroydenConfig(max_iter=50, tol=1e-5, diverge=1.0)
    roots = search_roots(posed[None], transforms, bones, blended_fn, config)
    subject = torch.zeros(roots.x[0].reshape(-1, 3).shape[0], dtype=torch.long)
    d = ((blended_fn(roots.x[0].reshape(-1, 3), subject)[..., :3] @ roots.x[0].reshape(-1, 3, 1))[..., 0]
         + blended_fn(roots.x[0].reshape(-1, 3), subject)[..., 3])
    err = (d.reshape(-1, 2, 3) - posed[:, None]).norm(dim=-1)
    found = (roots.valid[0] & (err < 1e-4)).any(-1)
    assert found.float().mean() > 0.99
    if not use_grid:  # with the exact field, a valid root is the true canonical point
        best = torch.where(roots.valid[0], (roots.x[0] - canon[:, None]).norm(dim=-1), torch.inf).min(-1).values
        assert (best < 1e-4).float().mean() > 0.99


def test_implicit_gradient_matches_finite_differences():
    canon = arm_points(50, seed=1)
    canon = canon[canon[:, 0].abs() < 0.4]  # the blend region, where the gradient is interesting
    bones = torch.tensor([0, 1])
    weights_target = two_bone_weights(torch.tensor(6.0))
    posed = forward(canon, weights_target, two_bone_transforms(torch.tensor(0.9)))
    direction = torch.randn(len(canon), 3, generator=torch.Generator().manual_seed(2))

    def loss_of(sharpness, angle, grad=False):
        weights_fn = two_bone_weights(sharpness)
        transforms = two_bone_transforms(angle)
        roots = search_roots(posed[None], transforms, bones, field_blended_fn(weights_fn, transforms), TIGHT)
        x = attach_gradients(roots, weights_fn, transforms, exact_jacobian=True) if grad else roots.x
        # The root from bone 1's init for every point (converged for these points).
        assert roots.valid[0, :, 1].all()
        return (x[0, :, 1] * direction).sum()

    sharp = torch.tensor(6.0, requires_grad=True)
    angle = torch.tensor(0.9, requires_grad=True)
    loss_of(sharp, angle, grad=True).backward()
    h = 1e-5
    for param, grad in ((sharp, sharp.grad), (angle, angle.grad)):
        with torch.no_grad():
            base = param.detach().clone()
            plus = loss_of(base + h if param is sharp else sharp.detach(), base + h if param is angle else angle.detach())
            minus = loss_of(base - h if param is sharp else sharp.detach(), base - h if param is angle else angle.detach())
        fd = (plus - minus) / (2 * h)
        assert abs(float(grad) - float(fd)) <= 1e-3 * abs(float(fd)) + 1e-9, (float(grad), float(fd))
        assert abs(float(fd)) > 1e-3  # not a vacuous comparison


def test_broyden_jacobian_gives_gradients_within_a_few_percent():
    """Fast-SNARF reuses Broyden's inverse Jacobian in the backward pass: close to the exact gradient."""
    canon = arm_points(100, seed=5)
    posed = forward(canon, two_bone_weights(torch.tensor(6.0)), two_bone_transforms(torch.tensor(0.9)))
    grads = []
    for exact in (True, False):
        sharp = torch.tensor(6.0, requires_grad=True)
        weights_fn, transforms = two_bone_weights(sharp), two_bone_transforms(torch.tensor(0.9))
        roots = search_roots(posed[None], transforms, torch.tensor([0, 1]), field_blended_fn(weights_fn, transforms), TIGHT)
        attach_gradients(roots, weights_fn, transforms, exact_jacobian=exact)[0, :, 1].sum().backward()
        grads.append(float(sharp.grad))
    assert abs(grads[1] - grads[0]) < 0.1 * abs(grads[0])



def test_exact_implicit_gradient_skips_roots_with_a_singular_jacobian():
    """A root where d is singular (a bone flattening x) gets no gradient; the others keep theirs."""
    from gdna_cli.model.deformer import implicit_correction

    rate = torch.tensor(2.0, requires_grad=True)
    transforms = torch.eye(4).repeat(1, 2, 1, 1)
    transforms[0, 0, 0, 0] = 0.0  # bone 0 flattens x: a point on it alone has a singular Jacobian

    def weights_fn(p, subject):
        t = (p[:, 0] * rate).clamp(0.0, 1.0)
        return torch.stack([1 - t, t], -1)

    x = torch.tensor([[-0.3, 0.1, 0.0], [0.2, 0.0, 0.1], [0.3, -0.1, 0.0]])
    out = implicit_correction(x, None, torch.zeros(3, dtype=torch.long), weights_fn, transforms)
    torch.testing.assert_close(out.detach(), x)
    grads = [torch.autograd.grad(out[i].sum(), rate, retain_graph=True)[0] for i in range(3)]
    assert float(grads[0]) == 0.0
    assert all(math.isfinite(float(g)) and abs(float(g)) > 1e-3 for g in grads[1:])

def test_broyden_inverse_jacobian_matches_the_exact_one():
    weights_fn = two_bone_weights(torch.tensor(6.0))
    transforms = two_bone_transforms(torch.tensor(0.7))
    canon = arm_points(200, seed=3)
    posed = forward(canon, weights_fn, transforms)
    roots = search_roots(posed[None], transforms, torch.tensor([0, 1]), field_blended_fn(weights_fn, transforms), TIGHT)
    ok = roots.valid[0, :, 1]
    x = roots.x[0, ok, 1]
    exact = torch.linalg.inv(jacobian(weights_fn, transforms, x, torch.zeros(len(x), dtype=torch.long)))
    rel = (roots.jac_inv[0, ok, 1] - exact).norm(dim=(-1, -2)) / exact.norm(dim=(-1, -2))
    assert rel.median() < 0.05


def test_multi_subject_batch_matches_single_subjects():
    weights_fn = two_bone_weights(torch.tensor(8.0))
    angles = torch.tensor([0.3, 1.1])
    transforms = torch.cat([two_bone_transforms(a) for a in angles])
    canon = arm_points(300, seed=4)
    posed = torch.stack([forward(canon, weights_fn, transforms[i : i + 1]) for i in range(2)])
    both = search_roots(posed, transforms, torch.tensor([0, 1]), field_blended_fn(weights_fn, transforms), TIGHT)
    for i in range(2):
        one = search_roots(posed[i : i + 1], transforms[i : i + 1], torch.tensor([0, 1]),
                           field_blended_fn(weights_fn, transforms[i : i + 1]), TIGHT)
        assert torch.equal(one.valid[0], both.valid[i])
        assert torch.allclose(torch.where(one.valid[0, ..., None], one.x[0], 0),
                              torch.where(both.valid[i, ..., None], both.x[i], 0), atol=1e-8)


def test_posed_normals_match_finite_differences_of_a_posed_surface():
    """A cylinder surface around the arm, posed; normals by the inverse-transpose vs by finite differences."""
    def weights_fn(x, subject):  # a blend confined to |x| < 0.3: rigid outside
        t = ((x[:, 0] + 0.3) / 0.6).clamp(0, 1)
        w1 = t * t * (3 - 2 * t)
        return torch.stack([1 - w1, w1], dim=-1)

    transforms = two_bone_transforms(torch.tensor(0.8))
    u = torch.linspace(-0.9, 0.9, 25)
    v = torch.linspace(0, 2 * math.pi, 24)[:-1]
    uu, vv = torch.meshgrid(u, v, indexing="ij")
    r = 0.1

    def surface(uu, vv):
        return torch.stack([uu, r * torch.cos(vv), r * torch.sin(vv)], -1).reshape(-1, 3)

    x = surface(uu, vv)
    normal = torch.stack([torch.zeros_like(uu), torch.cos(vv), torch.sin(vv)], -1).reshape(-1, 3)
    h = 1e-6
    pu = (forward(surface(uu + h, vv), weights_fn, transforms) - forward(surface(uu - h, vv), weights_fn, transforms)) / (2 * h)
    pv = (forward(surface(uu, vv + h), weights_fn, transforms) - forward(surface(uu, vv - h), weights_fn, transforms)) / (2 * h)
    fd = torch.nn.functional.normalize(torch.linalg.cross(pv, pu), dim=-1)  # outward
    subject = torch.zeros(len(x), dtype=torch.long)
    ours = skin_normals(normal[None], weights_fn(x, subject)[None], transforms)[0]
    angle = torch.rad2deg(torch.acos((ours * fd).sum(-1).clamp(-1, 1)))
    rigid = uu.reshape(-1).abs() > 0.35  # weights constant: the formula is exact there
    assert angle[rigid].max() < 1e-3
    assert angle.max() < 20.0  # in the blend, the formula ignores dw/dx (as SNARF/gDNA do) ...
    exact = normals_from_jacobian(normal, jacobian(weights_fn, transforms, x, subject))
    assert torch.rad2deg(torch.acos((exact * fd).sum(-1).clamp(-1, 1))).max() < 0.01  # ... the Jacobian does not


def test_refined_grid_roots_match_the_field_roots():
    """A coarse grid's roots are off the field's; Broyden continued on the field brings them back."""
    from gdna_cli.model.deformer import refine_roots

    weights_fn = two_bone_weights(torch.tensor(8.0))
    transforms = two_bone_transforms(torch.tensor(math.radians(70)))
    canon = arm_points(3000, seed=1)
    posed = forward(canon, weights_fn, transforms)[None]
    grid = build_skinning_grid(weights_fn, transforms, torch.tensor([-1.2, -1.2, -0.3]), torch.tensor([1.2, 1.2, 0.3]),
                               (4, 12, 12))
    roots = search_roots(posed, transforms, torch.tensor([0, 1]), grid_blended_fn(grid), BroydenConfig())

    def field_error(r):
        x = r.x[0][r.valid[0]]
        rows = r.valid[0].nonzero()[:, 0]
        return (forward(x, weights_fn, transforms) - posed[0][rows]).norm(dim=-1)

    before = field_error(roots)
    refined = refine_roots(roots, posed, weights_fn, transforms, BroydenConfig())
    after = field_error(refined)
    assert before.median() > 1e-3  # the coarse grid really is off
    assert bool((after < 1e-4).all())  # every root still valid is one of the field's, to the search tolerance
    assert refined.valid.sum() > 0.99 * roots.valid.sum()  # and almost all converged on the field


def test_unique_roots_keeps_one_of_each_distinct_root():
    from gdna_cli.model.deformer import unique_roots

    x = torch.tensor([[[[0.0, 0, 0], [0.0, 0, 0.0005], [0.5, 0, 0], [0.0, 0, 0]]]])  # (1, 1, 4, 3)
    valid = torch.tensor([[[False, True, True, True]]])
    keep = unique_roots(x, valid, tol=1e-3)
    # candidate 0 is invalid so it cannot shadow candidate 3; candidate 3 repeats candidate 1
    assert keep.tolist() == [[[False, True, True, False]]]


def test_row_lookup_equals_grid_sample_with_gradients():
    """The gather lookup (voxel_rows + sample_rows) == grid_sample per subject, border clamping included, with
    the same gradients for the points and the volume; a volume with a side of 1 sample is refused."""
    from gdna_cli.model.grids import sample_rows, sample_volume, voxel_rows

    gen = torch.Generator().manual_seed(1)
    volume = torch.randn(3, 5, 6, 4, 7, generator=gen, dtype=torch.float64, requires_grad=True)
    lo = torch.tensor([-1.0, -0.5, -2.0], dtype=torch.float64)
    hi = torch.tensor([1.0, 0.5, 2.0], dtype=torch.float64)
    x = ((torch.rand(600, 3, generator=gen, dtype=torch.float64) * 2.6 - 1.3) * hi).requires_grad_(True)
    subject = torch.randint(3, (600,), generator=gen)
    got = sample_rows(voxel_rows(volume), (6, 4, 7), x, subject, lo, hi)
    assert got.shape == (600, 5)
    want = torch.zeros_like(got)
    for s in range(3):
        rows = (subject == s).nonzero(as_tuple=True)[0]
        want = want.index_put((rows,), sample_volume(volume[s : s + 1], x[rows][None], lo, hi)[0])
    torch.testing.assert_close(got, want, atol=1e-12, rtol=1e-12)
    weight = torch.randn(600, 5, generator=gen, dtype=torch.float64)
    g_x, g_v = torch.autograd.grad((got * weight).sum(), (x, volume))
    w_x, w_v = torch.autograd.grad((want * weight).sum(), (x, volume))
    torch.testing.assert_close(g_x, w_x, atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(g_v, w_v, atol=1e-10, rtol=1e-10)
    one = sample_rows(voxel_rows(volume[:1]), (6, 4, 7), x, None, lo, hi)  # one subject: no subject index
    torch.testing.assert_close(one, sample_volume(volume[:1], x[None], lo, hi)[0], atol=1e-12, rtol=1e-12)
    with pytest.raises(ValueError, match="at least 2"):
        voxel_rows(torch.zeros(1, 2, 3, 1, 3))



def test_smoothstep_lookup_keeps_node_values_and_has_no_kinks_at_cell_faces():
    """Smoothstep blending: the grid's node values unchanged, the slope continuous across a cell face
    (trilinear lookups jump there), border clamping as trilinear, gradients reach the points."""
    from gdna_cli.model.grids import grid_points, sample_volume, smoothstep_in_cells

    gen = torch.Generator().manual_seed(2)
    shape = (5, 4, 6)
    volume = torch.randn(1, 3, *shape, generator=gen, dtype=torch.float64)
    lo, hi = torch.tensor([-1.0, -0.5, -2.0], dtype=torch.float64), torch.tensor([1.0, 0.4, 1.0], dtype=torch.float64)
    nodes = grid_points(lo, hi, shape).double()[None]

    def smooth(x):
        return sample_volume(volume, smoothstep_in_cells(x, lo, hi, shape), lo, hi)

    def trilinear(x):
        return sample_volume(volume, x, lo, hi)

    torch.testing.assert_close(smooth(nodes), trilinear(nodes), atol=1e-6, rtol=0)
    face = nodes[:, 57:58].clone()  # an inner node (z 2, y 1, x 3); move off it in y and z, so the x-face is crossed inside cells
    face[..., 1] += 0.013
    face[..., 2] += 0.021
    step = torch.tensor([1e-6, 0.0, 0.0], dtype=torch.float64)

    def slope_jump(fn):
        left = (fn(face - step) - fn(face - 2 * step)) / 1e-6
        right = (fn(face + 2 * step) - fn(face + step)) / 1e-6
        return float((left - right).abs().max())

    assert slope_jump(trilinear) > 0.1
    assert slope_jump(smooth) < 1e-3
    outside = (hi + torch.tensor([0.3, -1.5, 0.2], dtype=torch.float64))[None, None]
    torch.testing.assert_close(smooth(outside), trilinear(outside))
    x = (torch.rand(1, 40, 3, generator=gen, dtype=torch.float64) * (hi - lo) + lo).requires_grad_()
    smooth(x).sum().backward()
    assert bool(torch.isfinite(x.grad).all()) and float(x.grad.abs().sum()) > 0

def test_lookups_split_over_threads_equal_one_lookup(monkeypatch):
    from gdna_cli.model import grids

    gen = torch.Generator().manual_seed(1)
    volume = torch.randn(1, 12, 8, 5, 9, generator=gen)
    u = torch.rand(1001, 3, generator=gen) * 2.2 - 1.1
    monkeypatch.setattr(grids, "ROWS_PER_THREAD", 100)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = grids._lookup_rows(volume, u)
        torch.set_num_threads(3)  # 3 parts of 334 rows, the last one padded
        split = grids._lookup_rows(volume, u)
    finally:
        torch.set_num_threads(threads)
    assert split.shape == (1001, 12)
    torch.testing.assert_close(split, one, atol=0, rtol=0)


def test_refinement_with_duplicates_gives_each_repeat_its_representatives_root():
    from gdna_cli.model.deformer import Roots, refine_roots, root_representatives

    x = torch.tensor([[[[0.0, 0, 0], [0.0002, 0, 0], [0.5, 0, 0]]]])  # candidates 0 and 1 repeat one root
    valid = torch.tensor([[[True, True, True]]])
    rep = root_representatives(x, valid, 1e-3)
    assert rep.tolist() == [[[0, 0, 2]]]
    transforms = torch.eye(4)[None, None].repeat(1, 2, 1, 1)
    transforms[0, 1, 0, 3] = 0.1  # bone 1 moves +x
    weights_fn = lambda p, s: torch.stack([1 - p[:, 0].clamp(0, 1), p[:, 0].clamp(0, 1)], -1)  # noqa: E731
    posed = torch.tensor([[[0.25, 0.0, 0.0]]])
    roots = Roots(x, valid, torch.eye(3).expand(1, 1, 3, 3, 3).clone(), 0)
    out = refine_roots(roots, posed, weights_fn, transforms, BroydenConfig(), duplicate_tol=1e-3)
    assert torch.equal(out.x[0, 0, 0], out.x[0, 0, 1]) and bool(out.valid[0, 0, 0] == out.valid[0, 0, 1])
    full = refine_roots(roots, posed, weights_fn, transforms, BroydenConfig())
    torch.testing.assert_close(out.x[0, 0, [0, 2]], full.x[0, 0, [0, 2]])
    assert bool(out.valid.all())
    # the root of 0.25 = x + 0.1 x (w_1 = x): x = 0.25 / 1.1
    torch.testing.assert_close(out.x[0, 0, :, 0], torch.full((3,), 0.25 / 1.1), atol=1e-4, rtol=0)


def test_closed_form_inverse_matches_linalg_inv():
    from gdna_cli.model.deformer import inverse3x3

    torch.manual_seed(0)
    q, _ = torch.linalg.qr(torch.randn(1000, 3, 3))
    m = q * torch.rand(1000, 1, 3).add(0.5) + 0.05 * torch.randn(1000, 3, 3)  # blended-rotation-like
    assert torch.allclose(inverse3x3(m), torch.linalg.inv(m), atol=1e-4, rtol=1e-4)
    assert torch.allclose(inverse3x3(m) @ m, torch.eye(3).expand(1000, 3, 3), atol=1e-4)
    assert not torch.isfinite(inverse3x3(torch.zeros(1, 3, 3))).any()  # singular: no error, no finite result


def test_broyden_in_chunks_on_threads_gives_the_roots_of_one_run():
    import dataclasses

    from gdna_cli.model.deformer import broyden, broyden_rows

    torch.manual_seed(3)
    m = 5000
    rot = torch.linalg.matrix_exp(0.3 * torch.randn(2, 3, 3).triu(1) - 0.3 * torch.randn(2, 3, 3).triu(1).transpose(1, 2))

    def blended_fn(x, subject):  # a smooth two-subject field: rotation plus a position-dependent shift
        out = torch.zeros(len(x), 3, 4)
        out[:, :, :3] = rot[subject]
        out[:, :, 3] = 0.1 * torch.sin(3.0 * x)
        return out

    x_true = torch.randn(m, 3) * 0.3
    subject = torch.arange(m) % 2
    target = (rot[subject] @ x_true[..., None])[..., 0] + 0.1 * torch.sin(3.0 * x_true)
    x0 = x_true + 0.05 * torch.randn(m, 3)
    config = BroydenConfig(max_iter=20, tol=1e-6, diverge=1.0)
    whole = broyden(x0, None, target, subject, blended_fn, config)
    for chunk in (512, 1000):
        parts = broyden_rows(x0, None, target, subject, blended_fn, dataclasses.replace(config, chunk=chunk))
        for a, b in zip(parts[:3], whole[:3]):
            assert torch.equal(a, b)
        assert parts[3] == whole[3]
    assert whole[1].float().mean() > 0.99  # the toy problem converges: the comparison is of real roots


def test_banded_skinning_grid_matches_the_whole_grid_in_the_band():
    import numpy as np

    from gdna_cli.model.deformer import build_skinning_grid, stack_bands, voxel_band
    from gdna_cli.model.grids import grid_points

    torch.manual_seed(0)
    box_min, box_max, shape = torch.tensor([-1.0, -1.0, -1.0]), torch.tensor([1.0, 1.0, 1.0]), (6, 5, 4)
    lin = torch.nn.Linear(3, 4)

    def weights_fn(x, subject):
        return torch.softmax(lin(x) + subject[:, None].float(), -1)

    transforms = torch.eye(4).repeat(2, 4, 1, 1)
    transforms[1, :, :3, 3] = torch.randn(4, 3)
    grid = grid_points(box_min, box_max, shape).numpy()
    bodies = [np.array([[0.5, 0.2, -0.3]]), np.array([[-0.6, 0.0, 0.4], [-0.2, 0.1, 0.5]])]
    bands = [voxel_band(grid, v, 0.8) for v in bodies]
    with torch.no_grad():
        whole = build_skinning_grid(weights_fn, transforms, box_min, box_max, shape)
        banded = build_skinning_grid(weights_fn, transforms, box_min, box_max, shape,
                                     stack_bands(bands, len(grid), torch.device("cpu")))
        everything = build_skinning_grid(weights_fn, transforms, box_min, box_max, shape,
                                         stack_bands([voxel_band(grid, v, 10.0) for v in bodies], len(grid),
                                                     torch.device("cpu")))
    torch.testing.assert_close(everything.blended, whole.blended)
    for i, (rows, source) in enumerate(bands):
        assert 0 < len(rows) < len(grid)
        flat_w, flat_banded = whole.weights[i].reshape(4, -1), banded.weights[i].reshape(4, -1)
        torch.testing.assert_close(flat_banded[:, rows], flat_w[:, rows])  # in the band: the field's own weights
        torch.testing.assert_close(flat_banded, flat_w[:, source])  # elsewhere: the nearest band voxel's
        assert (source[rows] == rows).all()


def test_threaded_rows_equal_one_call_for_any_thread_count():
    """The grid's field evaluated in chunks over Python threads == the field on all rows at once, and the same
    for 1 and 2 threads (the chunks do not depend on the thread count)."""
    from gdna_cli.model.deformer import threaded_rows

    gen = torch.Generator().manual_seed(4)
    lin = torch.nn.Linear(3, 5)
    x, subject = torch.randn(5000, 3, generator=gen), torch.randint(3, (5000,), generator=gen)

    def fn(rows, who):
        return torch.softmax(lin(rows) + who[:, None].float(), -1)

    previous = torch.get_num_threads()
    try:
        with torch.no_grad():
            whole = fn(x, subject)
            results = []
            for threads in (1, 2):
                torch.set_num_threads(threads)
                results.append(threaded_rows(fn, x, subject, chunk=512))
    finally:
        torch.set_num_threads(previous)
    assert torch.get_num_threads() == previous
    torch.testing.assert_close(results[0], whole)
    assert torch.equal(results[0], results[1])
