"""Body registration (`gdna fit --body-only`): units and axes inference, outliers, the fit
itself on a naked body with known parameters, output frames, and the bad-input paths."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from gdna_cli.cli import app
from gdna_cli.fit.config import DEFAULT_STAGES, RegistrationConfig
from gdna_cli.fit.scan import RawScan, ScanError, infer_units, inlier_mask, load_scan, nearest_axis, principal_axes, robust_extent
from gdna_cli.rotations import rotvec_to_matrix

runner = CliRunner()


def one_line_error(result, fragment: str) -> None:
    assert result.exit_code == 2, result.output
    lines = [ln for ln in result.output.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[-1].startswith("gdna: error:"), result.output
    assert fragment in lines[-1], result.output


@pytest.fixture(scope="module")
def body():
    from gdna_cli.body import load_body_model

    return load_body_model()


@pytest.fixture(scope="module")
def naked(body):
    """A posed naked body (V, 3), its faces, betas, rotvec and transl (metres, Z up)."""
    betas = torch.tensor([[0.3, 0.7, 0.5, 0.6, 0.6, 0.5]])
    rotvec = torch.zeros(1, body.num_bones, 3)
    rotvec[0, 0, 2] = 0.4  # turned 23 deg
    rotvec[0, body.bone_index("LeftArm"), 1] = 0.5  # left arm lowered
    rotvec[0, body.bone_index("RightUpLeg"), 0] = -0.4  # right thigh forward
    rotvec[0, body.bone_index("RightLeg"), 0] = 0.5  # right knee bent
    transl = torch.tensor([[0.1, -0.2, 0.0]])
    verts = body.posed_vertices(betas, rotvec, transl)[0].numpy()
    return verts, body.faces.numpy(), betas[0].numpy(), rotvec[0].numpy(), transl[0].numpy()


def fast_config(**kw) -> RegistrationConfig:
    """Fewer steps and starts than the defaults (the benchmark measures those)."""
    stages = tuple(dataclasses.replace(s, steps=s.steps // 2) for s in DEFAULT_STAGES)
    return dataclasses.replace(RegistrationConfig(), stages=stages, start_poses=("a-pose",), library_starts=0, **kw)


def with_debris(v: np.ndarray, f: np.ndarray, fraction: float, rng) -> tuple[np.ndarray, np.ndarray]:
    """Append `fraction` x F debris triangles of the mean edge size in the box grown by 20%."""
    edge = np.linalg.norm(v[f[:, 1]] - v[f[:, 0]], axis=1).mean()
    n = int(fraction * len(f))
    lo, hi = v.min(0), v.max(0)
    centres = rng.uniform(lo - 0.2 * (hi - lo), hi + 0.2 * (hi - lo), size=(n, 3))
    tris = centres[:, None] + rng.normal(scale=edge, size=(n, 3, 3))
    return np.concatenate([v, tris.reshape(-1, 3)]), np.concatenate([f, len(v) + np.arange(3 * n).reshape(-1, 3)])


def write_ply(path, v, f=None):
    import trimesh

    if f is None:
        trimesh.PointCloud(v).export(path)
    else:
        trimesh.Trimesh(v, f, process=False).export(path)
    return path


# --------------------------------------------------------------------------------------
# Units and axes
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("height,unit", [(1.72, "m"), (0.9, "m"), (172.0, "cm"), (1720.0, "mm"), (67.7, "in"),
                                         (2.3, "m"), (150.0, "cm"), (95.0, "in")])
def test_units_from_extent(height, unit):
    # 95 is 0.95 m in cm or 2.41 m in inches: both fit; the one nearer 1.7 m (log scale) wins.
    assert infer_units(height, RegistrationConfig())[0] == unit


@pytest.mark.parametrize("height", [0.017, 17.0, 17000.0, 1.0e6])
def test_no_unit_fits_gives_a_free_scale_to_a_typical_height(height):
    name, scale = infer_units(height, RegistrationConfig())
    assert name == "free" and height * scale == pytest.approx(RegistrationConfig().typical_height_m)


@pytest.mark.parametrize("up", ["x", "-x", "y", "-y", "z", "-z"])
def test_principal_axis_of_a_standing_body_is_its_up_axis(naked, up):
    from gdna_cli.fit.command import normalising_rotation

    v = naked[0]
    # P maps (the axis `up`) -> +Z; its transpose puts the body's +Z onto `up`.
    p = normalising_rotation(up, "y" if up[-1] != "y" else "x")
    moved = v @ p  # rows: P^T x
    axis = principal_axes(moved)[0]
    assert nearest_axis(axis).lstrip("-") == up.lstrip("-")
    # the axis tilts with the posed leg
    assert robust_extent(moved, axis, 0.0) == pytest.approx(v[:, 2].max() - v[:, 2].min(), rel=0.02)


def test_normalising_rotation_is_a_proper_signed_permutation():
    from gdna_cli.fit.command import normalising_rotation

    for up in ("x", "-y", "z"):
        for front in ("x", "-x", "y", "-y", "z", "-z"):
            if front.lstrip("-") == up.lstrip("-"):
                continue
            p = normalising_rotation(up, front)
            assert np.linalg.det(p) == pytest.approx(1.0)
            from gdna_cli.fit.scan import axis_vector

            assert np.allclose(p @ axis_vector(up), [0, 0, 1]) and np.allclose(p @ axis_vector(front), [0, -1, 0])


def test_stray_points_are_set_aside(naked):
    rng = np.random.default_rng(1)
    from gdna_cli.fit.scan import surface_samples

    pts = surface_samples(RawScan(None, naked[0].astype(np.float64), naked[1]), 10000, rng)
    lo, hi = pts.min(0), pts.max(0)
    out = rng.uniform(lo - 0.2 * (hi - lo), hi + 0.2 * (hi - lo), size=(500, 3))  # 5%
    config = RegistrationConfig()
    keep = inlier_mask(np.concatenate([pts, out]), config.outlier_neighbours, config.outlier_factor)
    assert keep[:10000].mean() > 0.99
    assert keep[10000:].mean() < 0.2


def test_distance_grid_matches_nearest_sample_distances_inside_and_beyond_its_box(naked, body):
    from scipy.spatial import cKDTree

    from gdna_cli.fit import register as reg

    config = fast_config()
    scan = RawScan(None, naked[0].astype(np.float64), naked[1])
    problem = reg.prepare(scan, body, config, units="m")
    pts = problem.points.numpy()
    rng = np.random.default_rng(3)
    near = pts[rng.choice(len(pts), 2000)] + rng.normal(scale=0.05, size=(2000, 3))
    far = pts[rng.choice(len(pts), 200)] + rng.normal(scale=0.6, size=(200, 3))
    query = torch.tensor(np.concatenate([near, far]), dtype=torch.float32, requires_grad=True)
    got_t = reg.grid_distance(problem, query[None])[0]
    got_t.sum().backward()
    exact = cKDTree(pts).query(query.detach().numpy())[0]
    got = got_t.detach().numpy()
    beyond = ((query.detach() < problem.grid_lo) | (query.detach() > problem.grid_hi)).any(-1).numpy()
    assert beyond.sum() > 20
    # in the box, trilinear between nodes grid_spacing apart: off by at most about half a cell's diagonal
    err = np.abs(got - exact)[~beyond]
    assert err.max() < config.grid_spacing * 0.9, err.max()
    assert np.median(err) < config.grid_spacing / 4
    # beyond it, the box's border value plus the way to the box: never short of the distance
    assert (got[beyond] > exact[beyond] - config.grid_spacing).all()
    boxed = torch.maximum(torch.minimum(query.detach(), problem.grid_hi), problem.grid_lo)
    outward = ((query.grad * (query.detach() - boxed)).sum(-1) > 0).numpy()
    assert outward[beyond].all()  # descending the distance leads back toward the box
    assert torch.isfinite(query.grad).all() and query.grad.norm(dim=-1).median() > 0.7  # a distance: slope ~1


# --------------------------------------------------------------------------------------
# The fit
# --------------------------------------------------------------------------------------


def test_survivors_keep_the_best_of_every_up_hypothesis():
    """A coarse stage's loss may rank every inverted start first (a long dress): the keep best go on,
    and with each_up also the best of every up not among them, lowest loss first."""
    from gdna_cli.fit.register import survivors

    losses = torch.tensor([0.7, 0.2, 0.9, 0.1, 0.3, 0.8])
    up = torch.tensor([0, 1, 0, 1, 1, 0])
    assert survivors(losses, up, 2) == [3, 1]
    assert survivors(losses, up, 2, each_up=2) == [3, 1, 0, 5]
    assert survivors(losses, up, 1, each_up=1) == [3, 0]
    assert survivors(losses, up, 3, each_up=1) == [3, 1, 4, 0]
    assert survivors(losses, up, 4, each_up=1) == [3, 1, 4, 0]  # up 0 is already among the best 4
    assert survivors(losses, None, 1, each_up=1) == [3]


def test_starts_are_labelled_with_their_up_hypothesis(naked, body):
    from gdna_cli.fit import register as reg

    v, f = naked[:2]
    problem = reg.prepare(RawScan(None, v, f), body, RegistrationConfig(),
                          start_poses=reg.start_poses(body, RegistrationConfig()))
    assert len(problem.hyp_up) == len(problem.hyp_labels)
    for i, label in zip(problem.hyp_up.tolist(), problem.hyp_labels):
        assert ("-pc1" in label) == (i == 1) and ("+pc1" in label) == (i == 0), (i, label)


def test_library_poses_are_within_the_limits_and_hinges_but_a_backward_knee_is_not(body):
    from gdna_cli.fit import register as reg
    from gdna_cli.formats.poses import load_pose

    config = RegistrationConfig()
    priors = reg.make_priors(body, config)
    frames = torch.cat([torch.as_tensor(np.asarray(load_pose(n, bone_names=body.bone_names).rotvec))
                        for n in ("walk", "cmu-01-03", "arms-up")]).float()

    def penalty(pose):  # limits and hinges only (pose and betas priors off)
        b = pose.shape[0]
        state = reg.State(torch.eye(3).expand(b, 3, 3), torch.zeros(b, 3), torch.zeros(b, 3), pose,
                          torch.full((b, 6), 0.5), torch.zeros(b), [""] * b)
        return reg.pose_prior(state, dataclasses.replace(config, weight_pose=0.0, weight_betas=0.0), priors)

    assert penalty(frames).abs().max() < 1e-9  # true poses of this rig are not fought
    knee = priors.hinge_index[0]
    bad = torch.zeros(1, body.num_bones, 3)
    bad[0, knee] = priors.hinge_flex[0] * (priors.flex_min[0] - 0.5)  # bent 0.5 rad the wrong way
    assert penalty(bad)[0] >= 0.25 * (1 - 1e-4)  # the hinge's share; the axis range adds more
    thumb = body.bone_index("RThumb")
    over = torch.zeros(1, body.num_bones, 3)
    over[0, thumb, 0] = priors.limits[thumb] + 0.3
    assert penalty(over)[0] >= 0.09 * (1 - 1e-4)
    # A twist about the spine within the bone's angle limit but beyond the library's twist range.
    back = body.bone_index("LowerBack")
    twist = torch.zeros(1, body.num_bones, 3)
    twist[0, back, 2] = priors.limits[back] - 0.05
    excess = float(twist[0, back, 2] - priors.axis_hi[back, 2])
    assert excess > 0.3 and penalty(twist)[0] == pytest.approx(excess ** 2, rel=1e-4)


def test_torso_clearance_is_zero_for_library_poses_and_positive_for_elbows_in_the_torso(body):
    from gdna_cli.fit import register as reg
    from gdna_cli.formats.poses import load_pose

    config = RegistrationConfig()
    frames = torch.cat([torch.as_tensor(np.asarray(load_pose(n, bone_names=body.bone_names).rotvec))
                        for n in ("walk", "cmu-01-03", "arms-up", "crouch", "sit")]).float()

    def clearance(pose):
        b = pose.shape[0]
        betas = torch.full((b, 6), 0.5)
        state = reg.State(torch.eye(3).expand(b, 3, 3), torch.zeros(b, 3), torch.zeros(b, 3), pose, betas,
                          torch.zeros(b), [""] * b)
        movable = torch.ones(body.num_bones)
        movable[0] = 0.0
        return reg.torso_clearance(body, reg.linearise(body, betas[:1], config.betas_fd_step), state, movable,
                                   config.clearance_radius)

    assert clearance(frames).abs().max() == 0.0
    # Both upper arms swung in and down through the chest: the elbows end at the spine.
    crossed = torch.zeros(1, body.num_bones, 3)
    crossed[0, body.bone_index("LeftArm")] = torch.tensor([0.0, 1.2, 1.6])
    crossed[0, body.bone_index("RightArm")] = torch.tensor([0.0, -1.2, -1.6])
    assert float(clearance(crossed)[0]) > 1e-3

def test_library_starts_are_distinct_library_frames_far_from_the_given_starts(body):
    from gdna_cli.fit import register as reg

    config = dataclasses.replace(RegistrationConfig(), start_poses=("a-pose",), library_starts=3)
    starts = reg.start_poses(body, config)
    names = list(starts)
    assert names[0] == "a-pose" and len(names) == 4 and all(n.startswith("library:") for n in names[1:])
    poses = np.stack(list(starts.values()))
    assert np.all(poses[:, 0] == 0.0)  # the root's rotation is the global rotation's job
    flat = poses[:, 1:].reshape(len(poses), -1)
    gaps = np.linalg.norm(flat[:, None] - flat[None], axis=-1)[np.triu_indices(len(poses), 1)]
    assert gaps.min() > 0.5  # far apart, not near copies
    assert list(reg.start_poses(body, config)) == names  # deterministic


def test_bent_start_poses_bend_the_way_their_names_say_and_stay_plausible(body):
    from gdna_cli.fit import register as reg

    config = RegistrationConfig()
    names = [n for n, _ in config.start_bends]
    starts = reg.start_poses(body, dataclasses.replace(config, start_poses=tuple(names)))
    assert list(starts) == names
    rest = body.rest(body.neutral_betas())
    poses = torch.tensor(np.stack([np.zeros_like(starts[names[0]])] + [starts[n] for n in names]))
    joints = body.posed_joints(rest.joints, body.bone_transforms(rest.joints, poses))  # (1 + S, J, 3)
    at = dict(zip(["rest"] + names, joints))
    j = body.bone_index
    # The body faces -Y with +Z up: "forward" is a smaller y.
    for hand in ("LeftHand", "RightHand"):
        assert at["arms-forward"][j(hand), 1] < at["rest"][j(hand), 1] - 0.1
        assert at["arms-down"][j(hand), 2] < at["rest"][j(hand), 2] - 0.1
    for knee in ("LeftLeg", "RightLeg"):
        assert at["crouch"][j(knee), 1] < at["rest"][j(knee), 1] - 0.2
    feet = lambda name: (at[name][j("LeftFoot"), 1], at[name][j("RightFoot"), 1])  # noqa: E731
    left, right = feet("stride-left")
    assert left < right - 0.2
    left, right = feet("stride-right")
    assert right < left - 0.2
    for hand, elbow, shoulder in (("LeftHand", "LeftForeArm", "LeftArm"), ("RightHand", "RightForeArm", "RightArm")):
        pose = at["forearms-forward"]  # upper arms down, elbows bent: the forearms point forward
        assert pose[j(elbow), 2] < pose[j(shoulder), 2] - 0.2
        assert pose[j(hand), 1] < pose[j(elbow), 1] - 0.2 and abs(pose[j(hand), 2] - pose[j(elbow), 2]) < 0.1
    for side, other in (("Left", "Right"), ("Right", "Left")):  # one hand at the face, the other arm down
        pose = at[f"{side.lower()}-hand-up"]
        assert (pose[j(f"{side}Hand")] - pose[j("Head")]).norm() < 0.2
        assert pose[j(f"{other}Hand"), 2] < at["rest"][j(f"{other}Hand"), 2] - 0.05
    for hand in ("LeftHand", "RightHand"):  # both hands at the face
        assert (at["both-hands-up"][j(hand)] - at["both-hands-up"][j("Head")]).norm() < 0.2
    priors = reg.make_priors(body, config)
    b = len(names)
    state = reg.State(torch.eye(3).expand(b, 3, 3), torch.zeros(b, 3), torch.zeros(b, 3), poses[1:],
                      torch.full((b, 6), 0.5), torch.zeros(b), [""] * b)
    assert torch.all(reg.pose_prior(state, config, priors) < 0.05)  # within the joint limits and hinges


def naked_state(naked, body, problem, rotvec=None, betas=None):
    """The naked fixture's own parameters as a one-hypothesis registration State in the problem's working frame."""
    from gdna_cli.fit import register as reg

    rotvec = torch.tensor(naked[3]) if rotvec is None else rotvec
    betas = torch.tensor(naked[2])[None] if betas is None else betas
    h0 = body.rest(betas).joints[0, 0]
    transl = torch.tensor(h0.numpy() + naked[4] - problem.centre, dtype=torch.float32) * problem.scale
    return reg.State(rotvec_to_matrix(rotvec[0])[None], torch.zeros(1, 3), transl[None], rotvec[None].clone(),
                     betas.clone(), torch.zeros(1), ["start"])


def test_a_stage_that_relinearises_ranks_by_the_exact_body(naked, body):
    """Betas enter linearised; a stage that re-takes the linearisation as the betas move returns the loss of the
    exact body at its final betas (what the survivors are ranked by), and the stale one does not."""
    from scipy.spatial import cKDTree

    from gdna_cli.fit import register as reg

    config = fast_config()
    scan = RawScan(None, naked[0].astype(np.float64), naked[1])
    problem = reg.prepare(scan, body, config, units="m")
    movable = torch.ones(body.num_bones)
    movable[0] = 0.0
    priors = reg.make_priors(body, config)
    # the naked body's own pose, with betas far from its own (0.5 each) so the stage moves them
    betas = torch.full((1, 6), 0.5)

    def exact_loss(state, stage, seed):
        rng = np.random.default_rng(seed)
        sub = problem.points[torch.from_numpy(rng.choice(len(problem.points), stage.scan_points, replace=False))]
        lin = reg.linearise(body, state.betas, config.betas_fd_step)
        with torch.no_grad():
            pts = reg.world_points(body, lin, state, None, movable)
            total = reg.stage_losses(problem, config, stage, pts, sub, cKDTree(problem.points.numpy()), state, priors)
            return float(total[0] + config.weight_clearance * reg.torso_clearance(body, lin, state, movable,
                                                                                    config.clearance_radius)[0])

    got = {}
    for every in (0, 10):
        stage = dataclasses.replace(DEFAULT_STAGES[-1], steps=40, lr_betas=0.03, relinearise_every=every)
        state = naked_state(naked, body, problem, betas=betas)
        rng = np.random.default_rng(0)
        state, losses = reg.run_stage(body, problem, config, stage, state, False, rng)
        assert (state.betas - betas).abs().max() > 0.1  # the betas did move
        # the stage's own scan subset: the stage draws body points (none: all), then the scan subset, from rng
        got[every] = (float(losses[0]), exact_loss(state, stage, 0))
    stage_loss, exact = got[10]
    assert stage_loss == pytest.approx(exact, rel=1e-4)
    stale, exact0 = got[0]
    assert abs(stale - exact0) > 10 * abs(stage_loss - exact)


def test_refine_within_moves_the_betas_into_a_range_and_the_body_back_onto_the_scan(naked, body):
    """A registration whose betas lie outside a model's training range is refitted within it: every beta ends
    inside, and the refine stage run again brings the body closer to the scan than the betas merely clamped."""
    from scipy.spatial import cKDTree

    from gdna_cli.fit import register as reg

    config = fast_config()
    scan = RawScan(None, naked[0].astype(np.float64), naked[1])
    problem = reg.prepare(scan, body, config, units="m")
    fit = reg.fit_of_state(body, naked_state(naked, body, problem), 0.0, {})
    # the naked body's age (0.7) and height (0.6) lie above this range
    low = torch.tensor([0.0, 0.3, 0.2, 0.2, 0.2, 0.2])
    high = torch.tensor([1.0, 0.55, 0.8, 0.8, 0.45, 0.8])
    scan_w = cKDTree((naked[0] - problem.centre) * problem.scale)

    def distance(f) -> float:
        return float(scan_w.query(reg.fitted_vertices(body, f).numpy())[0].mean())

    clamped = dataclasses.replace(fit, betas=fit.betas.clamp(low, high))
    moved = reg.refine_within(body, problem, config, fit, low, high)
    assert torch.all(moved.betas >= low - 1e-6) and torch.all(moved.betas <= high + 1e-6)
    assert distance(fit) < 1e-4  # the naked body's own parameters
    assert distance(moved) < 0.7 * distance(clamped), (distance(moved), distance(clamped))
    assert list(moved.stage_seconds) == [DEFAULT_STAGES[-1].name + " (within)"]


def test_limb_variants_re_place_one_limb_each_with_every_distinct_start_configuration(naked, body):
    from gdna_cli.fit import register as reg

    config = RegistrationConfig()
    problem = reg.prepare(RawScan(None, naked[0].astype(np.float64), naked[1]), body, fast_config(), units="m")
    state = naked_state(naked, body, problem)
    starts = reg.start_poses(body, config)
    variants = reg.limb_variants(body, state, starts)
    assert variants.labels[0] == "start" and torch.equal(variants.pose[0], state.pose[0])
    changed_limbs = []
    for row in range(1, len(variants.labels)):
        diff = (variants.pose[row] - state.pose[0]).abs().amax(1) > 0
        limb = [name for name, bones in reg.LIMB_CHAINS if diff[[body.bone_index(b) for b in bones]].any()]
        assert len(limb) == 1  # one limb re-placed, nothing else
        assert set(diff.nonzero().flatten().tolist()) <= {body.bone_index(b) for b in dict(reg.LIMB_CHAINS)[limb[0]]}
        assert limb[0] in variants.labels[row]
        changed_limbs.append(limb[0])
    for name, bones in reg.LIMB_CHAINS:
        idx = [body.bone_index(b) for b in bones]
        distinct = {tuple(np.round(np.asarray(p)[idx], 3).ravel()) for p in starts.values()}
        distinct.discard(tuple(np.round(state.pose[0, idx].numpy(), 3).ravel()))  # its own configuration
        assert changed_limbs.count(name) == len(distinct) >= 3
    assert torch.equal(variants.betas, state.betas.expand_as(variants.betas))


def test_the_limb_search_puts_a_misplaced_arm_back(naked, body):
    """The naked body's own pose with the left arm raised and bent: one of the start poses' arms (arms-down) is
    near the true one, and the search ends with the arm where the scan has it."""
    from gdna_cli.fit import register as reg

    config = fast_config()
    problem = reg.prepare(RawScan(None, naked[0].astype(np.float64), naked[1]), body, config, units="m")
    wrong = torch.tensor(naked[3])
    starts = reg.start_poses(body, RegistrationConfig())
    for bone in ("LeftArm", "LeftForeArm"):
        wrong[body.bone_index(bone)] = torch.as_tensor(starts["left-hand-up"][body.bone_index(bone)])
    state = naked_state(naked, body, problem, rotvec=wrong)
    movable = torch.ones(body.num_bones)
    movable[0] = 0.0  # the root's rotation is the global one
    truth = torch.tensor(naked[0]) - torch.tensor(problem.centre, dtype=torch.float32)

    def v2v(st):
        return float((reg.world_points(body, reg.linearise(body, st.betas, 0.05), st, None, movable)[0] - truth)
                     .norm(dim=1).mean())

    assert v2v(naked_state(naked, body, problem)) < 1e-3

    assert v2v(state) > 0.05
    every_start = dataclasses.replace(config, start_poses=RegistrationConfig().start_poses)
    found, changed, loss = reg.search_limbs(body, problem, every_start, state, False, np.random.default_rng(0))
    assert changed and "left arm" in found.labels[0] and np.isfinite(loss)
    assert v2v(found.select([0])) < 0.02


@pytest.fixture(scope="module")
def fitted(naked, tmp_path_factory):
    """The naked body in centimetres, Y up, with 5% debris, registered with the fast config."""
    from gdna_cli.fit.command import normalising_rotation, register_scan

    v, f = naked[0].astype(np.float64), naked[1]
    p = normalising_rotation("y", "z")  # scan frame: +Y up, the body (which faces -Y) faces... +Z? see below
    scan_v = 100.0 * v @ p  # x_scan = 100 P^T x  (P^T maps +Z to +Y)
    scan_v, scan_f = with_debris(scan_v, f, 0.05, np.random.default_rng(2))
    path = write_ply(tmp_path_factory.mktemp("fit") / "person.ply", scan_v, scan_f)
    reg = register_scan(path, config=fast_config(), log=lambda m: None)
    return reg, p, naked


def test_fit_finds_units_up_and_the_body_despite_5_percent_outliers(fitted):
    reg, p, (v, *_rest) = fitted
    assert reg.metrics["units"] == "cm" and reg.metrics["metres_per_unit"] == pytest.approx(0.01)
    assert reg.metrics["up"] == "y"
    back = (reg.body_scan / 100.0) @ p.T  # to the body's own frame, metres
    v2v = np.linalg.norm(back - v, axis=1).mean()
    assert v2v < 0.03, f"mean vertex error {v2v * 1000:.1f} mm"
    assert reg.metrics["body_to_scan_mean_m"] < 0.02


def test_params_reproduce_the_body_in_the_normalised_frame(fitted, body):
    reg, *_ = fitted
    verts = body.posed_vertices(torch.tensor(reg.betas)[None], torch.tensor(reg.rotvec)[None],
                                torch.tensor(reg.transl)[None])[0].numpy()
    assert np.abs(verts - reg.body_norm).max() < 1e-4
    m = reg.scan_to_normalised
    assert np.abs(reg.body_scan @ m[:3, :3].T + m[:3, 3] - reg.body_norm).max() < 1e-4


def test_outputs_are_written_and_readable(fitted, tmp_path, body):
    from gdna_cli.fit.command import write_registration
    from gdna_cli.formats.params import read_params

    reg, *_ = fitted
    written = write_registration(reg, tmp_path / "out", overlay=False)
    assert sorted(p.name for p in written) == ["body.npz", "body.ply", "metrics.json"]
    params = read_params(tmp_path / "out" / "body.npz", rig="cmu_mb", num_bones=body.num_bones)
    assert np.allclose(params.betas, reg.betas)
    with np.load(tmp_path / "out" / "body.npz") as data:
        assert data["scan_to_normalised"].shape == (4, 4) and str(data["units"]) == "cm"
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    for key in ("scan_to_body_mean_m", "body_to_scan_mean_m", "seconds", "units", "up"):
        assert key in metrics


def test_scan_frame_params_describe_a_metre_scan_as_it_is(fitted, body):
    from gdna_cli.fit.command import Registration, scan_frame_params

    reg, *_ = fitted
    # The same registration as if the scan were in metres: only the scale of the frame changes.
    m = reg.scan_to_normalised.copy()
    m[:3, :3] /= 0.01
    as_metres = dataclasses.replace(reg, scan_to_normalised=m, body_scan=reg.body_scan * 0.01)
    rotvec, transl = scan_frame_params(as_metres)
    verts = body.posed_vertices(torch.tensor(reg.betas)[None], torch.tensor(rotvec)[None], torch.tensor(transl)[None])
    assert np.abs(verts[0].numpy() - as_metres.body_scan).max() < 1e-4
    assert isinstance(as_metres, Registration)


# --------------------------------------------------------------------------------------
# Bad input: one line, exit 2, nothing written
# --------------------------------------------------------------------------------------


def fit_cli(*args):
    return runner.invoke(app, ["fit", "--body-only", *map(str, args)])


def test_empty_file(tmp_path):
    (tmp_path / "e.ply").write_bytes(b"")
    one_line_error(fit_cli(tmp_path / "e.ply", "--out", tmp_path / "o"), "empty")
    assert not (tmp_path / "o").exists()


def test_not_a_mesh(tmp_path):
    (tmp_path / "n.ply").write_text("hello, this is not a mesh\n" * 10)
    one_line_error(fit_cli(tmp_path / "n.ply", "--out", tmp_path / "o"), "not a readable mesh")
    assert not (tmp_path / "o").exists()


def test_nan_mesh(tmp_path):
    (tmp_path / "nan.obj").write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\n")
    one_line_error(fit_cli(tmp_path / "nan.obj", "--out", tmp_path / "o"), "NaN")
    assert not (tmp_path / "o").exists()


def test_too_few_points(tmp_path):
    np.savetxt(tmp_path / "few.xyz", np.random.default_rng(0).normal(size=(50, 3)))
    one_line_error(fit_cli(tmp_path / "few.xyz", "--out", tmp_path / "o"), "at least 100")


@pytest.mark.parametrize("shape,word", [("line", "line"), ("plane", "plane")])
def test_degenerate_scans(tmp_path, shape, word):
    t = np.random.default_rng(0).uniform(size=(500, 2))
    pts = np.stack([t[:, 0], 2 * t[:, 0] + 1, -t[:, 0]], 1) if shape == "line" else np.stack(
        [t[:, 0], t[:, 1], t[:, 0] + t[:, 1]], 1)
    np.savetxt(tmp_path / "d.xyz", pts)
    one_line_error(fit_cli(tmp_path / "d.xyz", "--out", tmp_path / "o"), word)


def test_unwritable_output(tmp_path, naked):
    path = write_ply(tmp_path / "s.ply", naked[0], naked[1])
    (tmp_path / "file").write_text("x")
    one_line_error(fit_cli(path, "--out", tmp_path / "file" / "o"), "writable")
    one_line_error(fit_cli(path, "--out", tmp_path / "file"), "not a folder")


def test_bad_flags(tmp_path, naked):
    path = write_ply(tmp_path / "s.ply", naked[0], naked[1])
    one_line_error(fit_cli(path, "--out", tmp_path / "o", "--units", "furlong"), "--units")
    one_line_error(fit_cli(path, "--out", tmp_path / "o", "--up", "w"), "--up")
    one_line_error(fit_cli(path, "--out", tmp_path / "o", "--up", "z", "--front", "-z"), "perpendicular")
    assert not (tmp_path / "o").exists()


def test_many_faces_are_subsampled_with_a_notice(tmp_path, naked):
    path = write_ply(tmp_path / "s.ply", naked[0], naked[1])
    scan = load_scan(path, dataclasses.replace(RegistrationConfig(), max_faces=5000))
    assert len(scan.faces) == 5000 and "using a random 5,000" in scan.notices[0]


def test_point_cloud_reads(tmp_path, naked):
    path = write_ply(tmp_path / "pc.ply", naked[0])
    scan = load_scan(path)
    assert scan.faces is None and len(scan.vertices) == len(naked[0])
    with pytest.raises(ScanError, match="no such"):
        load_scan(tmp_path / "missing.ply")


# --------------------------------------------------------------------------------------
# Slow: the command end to end, folders
# --------------------------------------------------------------------------------------


@pytest.mark.slow
def test_cli_writes_all_outputs(tmp_path, naked):
    path = write_ply(tmp_path / "s.ply", naked[0], naked[1])
    result = fit_cli(path, "--out", tmp_path / "o")
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in (tmp_path / "o").iterdir()) == ["body.npz", "body.ply", "metrics.json", "overlay.png"]


@pytest.mark.slow
def test_folder_writes_params_next_to_each_scan_and_caches_them(tmp_path, naked, body):
    from gdna_cli.formats.params import read_params

    (tmp_path / "scans").mkdir()
    write_ply(tmp_path / "scans" / "a.ply", naked[0], naked[1])
    result = fit_cli(tmp_path)
    assert result.exit_code == 0 and "registered 1 of 1" in result.output, result.output
    params = read_params(tmp_path / "scans" / "a.npz", rig="cmu_mb", num_bones=body.num_bones)
    verts = body.posed_vertices(torch.tensor(params.betas)[None], torch.tensor(params.rotvec)[None],
                                torch.tensor(params.transl)[None])[0].numpy()
    assert np.linalg.norm(verts - naked[0], axis=1).mean() < 0.03
    again = fit_cli(tmp_path)
    assert again.exit_code == 0 and "1 already had params" in again.output
