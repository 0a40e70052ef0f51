"""The full fit (`gdna fit` without --body-only): labelled points, surface metrics, correspondence tracking,
the latent fit on the tiny dev model end to end, its files, the poor-fit flag, `gdna eval fit`, bad input."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from cli_helpers import assert_one_line_error, run

from gdna_cli.fit.config import DEFAULT_STAGES, RegistrationConfig
from gdna_cli.fit.latent import LatentFitConfig


def write_ply(path, v, f):
    import trimesh

    trimesh.Trimesh(np.asarray(v), np.asarray(f), process=False).export(path)
    return path


def fast_registration() -> RegistrationConfig:
    """Half the steps and one start pose (the benchmark measures the defaults)."""
    stages = tuple(dataclasses.replace(s, steps=s.steps // 2) for s in DEFAULT_STAGES)
    return dataclasses.replace(RegistrationConfig(), stages=stages, start_poses=("a-pose",), library_starts=0,
                               yaws_deg=(0.0, 90.0, 180.0, 270.0))


FAST_LATENT = LatentFitConfig(surface_samples=6000, box_samples=1000, score_points=1000, rounds=3, steps_per_round=5,
                              points_per_round=1500, resolution=64, metric_samples=5000)


@pytest.fixture(scope="module")
def naked(body):
    """A posed naked body (V, 3) in metres and its faces."""
    betas = torch.tensor([[0.45, 0.6, 0.5, 0.55, 0.5, 0.5]])
    rotvec = torch.zeros(1, body.num_bones, 3)
    rotvec[0, 0, 2] = 0.3
    rotvec[0, body.bone_index("LeftArm"), 1] = 0.4
    verts = body.posed_vertices(betas, rotvec, torch.tensor([[0.05, -0.1, 0.0]]))[0].numpy()
    return verts.astype(np.float64), body.faces.numpy()


@pytest.fixture(scope="module")
def model(dev_model_file):
    from gdna_cli import api

    return api.load_model(dev_model_file, device="cpu")


@pytest.fixture(scope="module")
def full(naked, model, tmp_path_factory):
    """The naked body in centimetres, fitted through the API with fast settings, and its files."""
    from gdna_cli import api
    from gdna_cli.fit.full import FittedScan, write_fit

    v, f = naked
    result = api.fit((100.0 * v, f), body_only=False, model=model, config=fast_registration(), latent_config=FAST_LATENT,
                     verbose=False)
    assert isinstance(result, FittedScan)
    out = tmp_path_factory.mktemp("fit") / "out"
    return result, write_fit(result, out), out


# --------------------------------------------------------------------------------------
# Labelled points
# --------------------------------------------------------------------------------------


def test_closed_targets_label_inside_and_outside_by_winding_numbers(naked):
    from gdna_cli.fit.targets import open_edge_fraction, scan_targets

    v, f = naked
    assert open_edge_fraction(f) == 0.0
    lp, surface = scan_targets(v, f, v, f, FAST_LATENT, np.random.default_rng(0))
    assert lp.kind == "closed" and len(lp.points) == FAST_LATENT.surface_samples + FAST_LATENT.box_samples
    assert set(np.unique(lp.labels)) == {0.0, 1.0}
    near = lp.labels[: len(surface)]
    assert 0.3 < near.mean() < 0.7  # offsets on both sides of the surface
    assert lp.labels[len(surface):].mean() < 0.2  # most of the box is outside a body
    # a point 2 cm inside along the inward normal of the belly is inside, 2 cm out is not
    from gdna_cli.geometry import inside

    belly = v[np.argmin(v[:, 1] + 10 * np.abs(v[:, 2] - np.median(v[:, 2])))]
    assert inside(v, f, belly[None] + [[0, 0.02, 0]])[0] and not inside(v, f, belly[None] - [[0, 0.02, 0]])[0]


def test_open_scans_get_surface_free_space_and_inside_labels(naked):
    from gdna_cli.fit.targets import open_edge_fraction, scan_targets

    v, f = naked
    holed = f[np.random.default_rng(1).random(len(f)) > 0.02]  # 2% of the faces gone
    assert open_edge_fraction(holed) > FAST_LATENT.max_open_edges
    lp, surface = scan_targets(v, holed, v, f, FAST_LATENT, np.random.default_rng(0))
    assert lp.kind == "open"
    assert set(np.unique(lp.labels)) == {0.0, 0.5, 1.0}
    assert (lp.labels == 0.5).sum() == len(surface)
    from gdna_cli.geometry import inside

    outside_pts = lp.points[lp.labels == 0.0]
    inside_pts = lp.points[lp.labels == 1.0]
    assert inside(v, f, outside_pts).mean() < 0.05  # free space along the outward normal is outside
    assert inside(v, f, inside_pts).mean() > 0.9


def test_point_cloud_normals_are_turned_the_way_the_body_faces():
    from gdna_cli.fit.targets import orient_outward, point_cloud_normals

    rng = np.random.default_rng(0)
    d = rng.normal(size=(3000, 3))
    radial = d / np.linalg.norm(d, axis=1, keepdims=True)
    sphere = 0.3 * radial
    n = orient_outward(sphere, point_cloud_normals(sphere, 12), 0.29 * radial, radial)  # a "body" just inside
    assert ((n * radial).sum(1) > 0.9).mean() > 0.98


# --------------------------------------------------------------------------------------
# Surface metrics
# --------------------------------------------------------------------------------------


def test_surface_metrics_of_a_mesh_against_itself_and_a_shifted_copy(naked):
    from gdna_cli.evaluate.surface import compare_surfaces, mesh_samples

    v, f = naked
    rng = np.random.default_rng(0)
    scan = mesh_samples(v, f, 4000, rng)
    same = compare_surfaces(scan, (v, f), v, f, 4000, rng, metres_per_unit=0.01)
    assert same["scan_to_fit_mean_m"] < 1e-6 and same["fit_to_scan_mean_m"] < 1e-6
    assert same["fscore"] == 1.0 and same["normal_consistency"] > 0.999
    shifted = compare_surfaces(scan, (v, f), v + [0.0, 0.0, 0.005], f, 4000, rng, metres_per_unit=0.01)
    assert 0.001 < shifted["scan_to_fit_mean_m"] < 0.005  # at most the shift, less where the surface is not flat
    assert shifted["scan_to_fit_mean_units"] == pytest.approx(shifted["scan_to_fit_mean_m"] / 0.01, rel=1e-3)
    far = compare_surfaces(scan, (v, f), v + [0.05, 0.05, 0.05], f, 4000, rng)
    assert far["fscore"] < 0.3 < 0.5 < shifted["fscore"]


def test_poor_fit_reasons_name_each_failed_check():
    from gdna_cli.fit.full import poor_fit_reasons
    from gdna_cli.fit.latent import LatentFit

    config = LatentFitConfig()
    good = {"scan_to_fit_mean_m": 0.008, "fit_to_scan_mean_m": 0.009, "fscore": 0.7}
    latent = LatentFit(np.zeros(4), np.zeros(6), np.zeros((31, 3)), np.zeros(3), 0.1, "prior mean", 1.0,
                       [{"found": [0.99]}], 1.0)
    assert poor_fit_reasons(good, latent, config, 15) == []
    bad = {"scan_to_fit_mean_m": 0.1, "fit_to_scan_mean_m": 0.009, "fscore": 0.1}
    far = dataclasses.replace(latent, code_sd=5.0, history=[{"found": [0.5]}])
    unbounded = dataclasses.replace(config, max_code_sd=0.0)
    reasons = poor_fit_reasons(bad, far, unbounded, 15)
    assert len(reasons) == 4 and "scan-to-fit distance 100.0 mm" in reasons[0] and "F-score" in reasons[1]
    assert "50%" in reasons[2] and "5.0 prior sd" in reasons[3]
    # with the bound (1.5) below poor_code_sd (3.0) no code gets that far; one that ends at the bound is poor
    assert config.max_code_sd < config.poor_code_sd
    at_bound = poor_fit_reasons(good, dataclasses.replace(latent, code_sd=config.max_code_sd), config, 15)
    assert len(at_bound) == 1 and "ran to its bound (1.5 prior sd" in at_bound[0]
    assert poor_fit_reasons(good, dataclasses.replace(latent, code_sd=1.45), config, 15) == []
    assert poor_fit_reasons(good, dataclasses.replace(latent, code_sd=1.45), unbounded, 15) == []
    assert poor_fit_reasons(good, dataclasses.replace(latent, code_sd=1.5), config, 0) == []  # no prior dims
    body = {"scan_to_fit_mean_m": 0.006, "fit_to_scan_mean_m": 0.005, "fscore": 0.8}
    worse = poor_fit_reasons(good, latent, config, 15, body)  # 2 and 4 mm farther than the body both ways
    assert len(worse) == 1 and "8.0 against 6.0 mm" in worse[0] and "9.0 against 5.0 mm" in worse[0]
    mixed = {**body, "fit_to_scan_mean_m": 0.0095}  # the body is farther one way: the fit is not poor for it
    assert poor_fit_reasons(good, latent, config, 15, mixed) == []


# --------------------------------------------------------------------------------------
# Correspondences and the code
# --------------------------------------------------------------------------------------


def test_code_coordinates_round_trip_and_off_span_part_is_orthogonal(model):
    from gdna_cli.fit.latent import code_from_eps, eps_from_code, off_span, tensor_prior

    prior = tensor_prior(model.modelfile, "cpu")
    codes = model.modelfile.train_latents["z_shape"]
    eps = eps_from_code(prior, codes)
    assert torch.allclose(code_from_eps(prior, eps), codes, atol=1e-5)  # training codes lie in the span
    off = off_span(prior, torch.randn(3, codes.shape[1]))
    assert torch.allclose(off @ prior["basis"].T, torch.zeros(3, len(prior["scale"])), atol=1e-5)


def test_a_step_with_a_non_finite_gradient_leaves_the_parameters_finite():
    from gdna_cli.fit.latent import drop_nonfinite_grads

    x = torch.tensor([[0.0, 1.0], [2.0, 3.0]], requires_grad=True)
    y = torch.tensor([1.0, 1.0], requires_grad=True)
    # finite loss, NaN gradient: d sqrt(u) / du at u = 0 times d u / d x = 0 gives 0 * inf
    (x[0, 0] ** 2).sqrt().mul(0.0).add(x[1].sum() + (y * y).sum()).backward()
    assert not torch.isfinite(x.grad).all()
    drop_nonfinite_grads([x, y])
    assert torch.isfinite(x.grad).all() and x.grad[0, 0] == 0
    assert x.grad[1].tolist() == [1.0, 1.0] and y.grad.tolist() == [2.0, 2.0]  # the finite entries are kept
    opt = torch.optim.Adam([x, y], lr=0.1)
    opt.step()
    assert torch.isfinite(x).all() and torch.isfinite(y).all()


def test_code_bound_pulls_far_codes_back_to_the_ball_and_leaves_near_ones():
    from gdna_cli.fit.latent import bound_code

    eps = torch.tensor([[3.0, 4.0, 0.0, 0.0], [0.5, -0.5, 0.5, 0.5], [0.0, 0.0, 0.0, 0.0]])
    out = bound_code(eps.clone(), 1.5)
    assert torch.allclose(out.norm(dim=1)[0], torch.tensor(3.0))  # 1.5 sd x sqrt(4): the ball's radius
    assert torch.allclose(out[0] / out[0].norm(), eps[0] / eps[0].norm())  # same direction
    assert torch.equal(out[1:], eps[1:])  # inside the ball, and the mean, stay put
    assert torch.equal(bound_code(eps.clone(), 0.0), eps)  # 0: no bound


@pytest.mark.parametrize("betas", [[0.5] * 6, [0.0] * 6, [1.0] * 6, [0.3, 0.7, 0.1, 0.9, 0.2, 0.8]])
def test_body_core_lies_inside_the_naked_canonical_body(body, betas):
    """The core points the fit holds inside: on the bones, below the skin by the configured depth,
    and inside by the winding number of the canonical naked body (so inside any clothed person)."""
    from gdna_cli.fit.latent import LatentFitConfig, body_core
    from gdna_cli.fit.register import winding_grid

    c = LatentFitConfig()
    b = torch.tensor([betas])
    core = body_core(body, b, c.core_per_bone, c.core_min_depth)[0]
    skin = body.canonical_vertices(b)[0]
    assert len(core) >= 30
    assert torch.cdist(core, skin).min() >= c.core_min_depth
    winding = winding_grid(skin.double().numpy(), body.faces.numpy(), core.double().numpy())
    assert (winding > 0.5).all()


def test_canonical_to_posed_is_the_training_transform(body):
    from gdna_cli.fit.latent import canonical_to_posed, canonical_to_posed_root
    from gdna_cli.rotations import rotvec_to_matrix

    betas = torch.tensor([[0.3, 0.6, 0.5, 0.5, 0.7, 0.4]])
    rotvec = 0.2 * torch.randn(1, body.num_bones, 3, generator=torch.Generator().manual_seed(0))
    transl = torch.tensor([[0.1, 0.2, -0.3]])
    rest = body.rest(betas)
    expected = body.bone_transforms(rest.joints, rotvec, transl) @ torch.linalg.inv(body.canonical_transforms(rest.joints))
    assert torch.allclose(canonical_to_posed(body, rest.joints, rotvec, transl), expected, atol=1e-5)
    root = rotvec_to_matrix(rotvec[:, 0])
    assert torch.allclose(canonical_to_posed_root(body, rest.joints, root, rotvec, transl), expected, atol=1e-5)
    # the root rotation's gradient is finite at any angle, the identity and a half turn included
    for angle in (0.0, 3.14159):
        delta = torch.zeros(1, 3, requires_grad=True)
        r0 = rotvec_to_matrix(torch.tensor([[0.0, 0.0, angle]]))
        canonical_to_posed_root(body, rest.joints, rotvec_to_matrix(delta) @ r0, rotvec, transl).sum().backward()
        assert torch.isfinite(delta.grad).all()


def test_tracked_roots_follow_a_pose_change_to_the_new_search(model, body):
    """Newton steps from the roots of one pose converge to the roots a fresh search finds at a nearby pose."""
    from gdna_cli.fit.latent import canonical_to_posed, search, track

    m = model.modelfile.model
    betas = torch.full((1, 6), 0.5)
    z = model.modelfile.train_latents["z_shape"][:1]
    rest = body.rest(betas)
    rotvec = torch.zeros(1, body.num_bones, 3)
    verts = body.posed_vertices(betas, rotvec)[0]
    x = verts[torch.randperm(len(verts), generator=torch.Generator().manual_seed(0))[:300]][None]
    t0 = canonical_to_posed(body, rest.joints, rotvec, torch.zeros(1, 3))
    roots = search(m, x, t0, betas, z)
    moved = rotvec.clone()
    moved[0, body.bone_index("LeftArm"), 1] = 0.05
    moved[0, 0, 2] = 0.03
    t1 = canonical_to_posed(body, rest.joints, moved, torch.tensor([[0.01, 0.0, 0.0]]))
    with torch.no_grad():
        first_residual = track(m, roots, t1, betas, z)[1]
        for _ in range(4):
            roots.x = track(m, roots, t1, betas, z)[0]
        residual = track(m, roots, t1, betas, z)[1]
    assert first_residual.median() > 5e-3  # the pose change moved the points ~1 cm
    # most rows converge; the few that run off (a second candidate near a bone boundary) are dropped by the fit
    assert residual.median() < 1e-4 and (residual < 1e-3).float().mean() > 0.9


def test_start_candidates_pre_rank_many_codes_on_a_few_points_then_all_points(model, body, naked, monkeypatch):
    """With more training codes than pre_score_keep, all codes are ranked on the first pre_score_points, and only the
    best pre_score_keep of them on all points; with that many or fewer, one ranking on all points. The starts are
    the prior mean and the codes of lowest loss in the last ranking."""
    import gdna_cli.fit.latent as latent
    from gdna_cli.fit.targets import closed_targets

    mf, m = model.modelfile, model.modelfile.model
    codes = mf.train_latents["z_shape"]
    betas = torch.tensor([[0.45, 0.6, 0.5, 0.55, 0.5, 0.5]])
    v, f = naked
    rng = np.random.default_rng(0)
    targets = closed_targets(v, f, v[rng.choice(len(v), 800)], (0.005, 0.02), 0, 0.1, rng)
    x = torch.as_tensor(targets.points, dtype=torch.float32)[None]
    y = torch.as_tensor(targets.labels, dtype=torch.float32)
    t0 = latent.canonical_to_posed(body, body.rest(betas).joints, torch.zeros(1, body.num_bones, 3), torch.zeros(1, 3))
    calls, rank = [], latent.rank_codes

    def spy(model_, codes_, x_, labels_, *args):
        losses = rank(model_, codes_, x_, labels_, *args)
        calls.append((codes_, x_.shape[1], losses))
        return losses

    monkeypatch.setattr(latent, "rank_codes", spy)
    one = dataclasses.replace(LatentFitConfig(), nearest_codes=1)
    _, names = latent.start_candidates(mf, m, x, y, t0, betas, one)  # 2 codes, pre_score_keep 16: one ranking
    assert len(calls) == 1 and calls[0][1] == 800 and torch.equal(calls[0][0], codes)
    assert names[0] == "prior mean" and names[1].startswith(f"training code {int(calls[0][2].argmin())} ")
    calls.clear()
    _, names = latent.start_candidates(mf, m, x, y, t0, betas, dataclasses.replace(one, pre_score_keep=1,
                                                                                    pre_score_points=40))
    (pre_codes, pre_points, pre_losses), (kept_codes, points, _) = calls
    assert torch.equal(pre_codes, codes) and pre_points == 40 and points == 800
    best = int(pre_losses.argmin())
    assert torch.equal(kept_codes, codes[best:best + 1]) and names[1].startswith(f"training code {best} ")


# --------------------------------------------------------------------------------------
# End to end on the dev model
# --------------------------------------------------------------------------------------


def test_full_fit_writes_every_output_with_sane_metrics(full):
    from gdna_cli.formats.avatar import read_avatar
    from gdna_cli.formats.meshes import read_mesh

    result, written, out = full
    assert [p.name for p in written] == ["fitted.ply", "avatar.ply", "body.ply", "body.npz", "overlay.png",
                                         "metrics.json"]
    m = json.loads((out / "metrics.json").read_text())
    assert m["units"] == "cm" and m["metres_per_unit"] == pytest.approx(0.01) and m["targets"] == "closed"
    for side in ("fit", "body_only"):
        s = m[side]
        assert all(np.isfinite(v) for v in s.values())
        assert 0 <= s["fscore"] <= 1 and 0 <= s["normal_consistency"] <= 1
        assert s["scan_to_fit_mean_units"] == pytest.approx(s["scan_to_fit_mean_m"] * 100, rel=1e-3)
    assert m["body_only"]["scan_to_fit_mean_m"] < 0.02  # the registration of a naked body
    assert m["fit"]["scan_to_fit_mean_m"] < 0.15  # the dev model is coarse, but a person
    for stage in ("register", "targets", "latent", "mesh", "metrics", "overlay", "total"):
        assert m["seconds"][stage] >= 0
    assert isinstance(m["poor_fit"], bool) and isinstance(m["poor_fit_reasons"], list)
    # fitted.ply is in the scan's frame and units (centimetres): it overlaps the scan
    v, _, _ = read_mesh(out / "fitted.ply")
    scan_v = result.registration.scan.vertices
    from scipy.spatial import cKDTree

    # the dev model is a coarse blob (its bounding box may carry a shard), but its surface lies on the scan's:
    # half the scan's vertices within 8 cm of a fitted vertex (in metres, or unplaced, they would be ~1 m off)
    assert np.median(cKDTree(v).query(scan_v)[0]) < 8.0
    assert 120 < np.ptp(v[:, 2]) < 220
    avatar = read_avatar(out / "avatar.ply")
    assert avatar.weights.shape == (len(avatar.vertices), 31) and np.allclose(avatar.z_shape, result.latent.z_shape)


def test_fitted_ply_is_the_posed_occupancy_and_both_surfaces_are_measured(full, model, body):
    """fitted.ply is MISE of the posed occupancy through the deformer (LatentFitConfig.fitted_surface "posed"); the
    canonical avatar reposed by its vertex weights is measured on the same samples, and lies on the same surface."""
    from gdna_cli.evaluate.chamfer import chamfer
    from gdna_cli.fit.full import posed_fitted_surface
    from gdna_cli.formats.avatar import repose

    result, _, out = full
    m = json.loads((out / "metrics.json").read_text())
    assert m["fitted_surface"] == "posed" and set(m["fit_other_surface"]) == set(m["fit"])
    reposed, _ = repose(result.avatar, result.latent.rotvec[None], result.latent.transl[None])
    assert len(result.faces) != len(result.avatar.faces) or not np.array_equal(result.faces, result.avatar.faces)
    # the dev model is coarse: the two surfaces agree to a few centimetres, far closer than the ~1 m of a misplacement
    assert chamfer(result.fitted_norm.astype(np.float64), result.faces, reposed[0].astype(np.float64),
                   result.avatar.faces) < 0.03
    again, normals, faces = posed_fitted_surface(model.modelfile, body, result.latent, reposed[0].astype(np.float64),
                                                 FAST_LATENT)
    np.testing.assert_allclose(again, result.fitted_norm, atol=1e-5)
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-4)


def test_the_fit_starts_and_stays_within_the_models_training_betas(full, model):
    """The dev model was trained on two bodies of ages 0.4 and 0.5; the naked scan's registered age lies above
    that, so the fit starts from the body refitted within the range and its betas never leave it, while the
    registration (body.ply, body.npz, the body-only metrics) keeps its own."""
    from gdna_cli.fit.full import training_betas_range

    result, _, out = full
    low, high = training_betas_range(model.modelfile, 0.0)
    assert low[1] == pytest.approx(0.4) and high[1] == pytest.approx(0.5)
    latent = result.metrics["latent"]
    assert latent["betas_moved_within"]
    for key in ("start_betas", "betas"):
        betas = np.array(latent[key])
        assert np.all(betas >= low - 1e-5) and np.all(betas <= high + 1e-5), (key, betas)
    registered = np.load(out / "body.npz")["betas"]
    assert np.any(registered < low - 1e-3) or np.any(registered > high + 1e-3)
    assert np.allclose(registered, result.registration.betas)
    wide = training_betas_range(model.modelfile, 0.6)
    assert np.all(wide[0] == 0.0) and np.all(wide[1] == 1.0)
    assert training_betas_range(model.modelfile, None) is None


def test_latent_loss_decreases(full):
    result, *_ = full
    history = result.latent.history
    winner = history[0]["labels"].index(result.latent.label)
    assert result.latent.loss < history[0]["loss_start"][winner]
    # no round raises the objective it optimises, on its own points (a round whose Adam steps all overshoot
    # puts back its start: with 5 steps a round this happened to round 3 of 3 after the skinning grid's lookup
    # changed in the 7th decimal), and the first one lowers it (the data term alone may rise a little while the
    # prior and the probes pull: on the dev model 1.28 -> 1.35 in one round)
    rounds = [(r["loss_start"][r["labels"].index(result.latent.label)], r["loss"][r["labels"].index(result.latent.label)])
              for r in history]
    assert all(end <= start for start, end in rounds), rounds
    assert rounds[0][1] < rounds[0][0], rounds


def test_fitted_avatar_reposes_to_a_library_pose_as_a_valid_glb(full, tmp_path):
    result, _, out = full
    code, text = run("repose", out / "avatar.ply", "--pose", "walk", "--format", "glb", "--out", tmp_path / "walk")
    assert code == 0, text
    glb = tmp_path / "walk" / "avatar_walk.glb"
    assert glb.is_file() and glb.stat().st_size > 1000
    from test_gltf import khronos_validate

    issues = khronos_validate(glb)
    assert issues["numErrors"] == 0, issues["messages"][:5]


def test_a_cube_is_fitted_but_said_to_be_poor(model, capsys):
    import trimesh

    from gdna_cli.fit.full import fit_loaded
    from gdna_cli.fit.scan import notice, scan_from_arrays

    cube = trimesh.creation.box((0.8, 0.8, 1.7)).subdivide().subdivide().subdivide()
    scan = scan_from_arrays(cube.vertices, cube.faces, fast_registration(), name="cube.ply")
    result = fit_loaded(scan, model.modelfile, model.model_id, registration_config=fast_registration(),
                        config=FAST_LATENT, log=notice)
    assert result.poor and result.metrics["poor_fit"]
    assert any("distance" in r for r in result.metrics["poor_fit_reasons"])
    err = capsys.readouterr().err
    assert "poor fit:" in err
    # fitted again only when the first start was a training code (the dev model's codes and its mean are close here)
    retry = result.metrics["latent"]["retry"]
    assert (retry is None) == (result.metrics["latent"]["start"] == "prior mean" and "fitting again" not in err)


def test_a_poor_fit_from_a_training_code_is_fitted_again_from_the_mean(model, capsys, monkeypatch):
    import trimesh

    import gdna_cli.fit.latent as latent
    from gdna_cli.fit.full import fit_loaded
    from gdna_cli.fit.scan import notice, scan_from_arrays

    real, configs = latent.fit_latent, []

    def from_a_code_first(*args, **kwargs):  # the first fit as if a training code had won the start
        configs.append(args[7])
        fit = real(*args, **kwargs)
        return fit if len(configs) > 1 else dataclasses.replace(fit, label="training code 0 (s0000_p00)")

    monkeypatch.setattr(latent, "fit_latent", from_a_code_first)
    cube = trimesh.creation.box((0.8, 0.8, 1.7)).subdivide().subdivide().subdivide()
    scan = scan_from_arrays(cube.vertices, cube.faces, fast_registration(), name="cube.ply")
    result = fit_loaded(scan, model.modelfile, model.model_id, registration_config=fast_registration(),
                        config=FAST_LATENT, log=notice)
    assert "fitting again from the prior mean" in capsys.readouterr().err
    assert len(configs) == 2 and configs[0].nearest_codes == FAST_LATENT.nearest_codes and configs[1].nearest_codes == 0
    retry = result.metrics["latent"]["retry"]
    assert retry["first_start"].startswith("training code") and retry["start"] == "prior mean"
    kept, other = (retry["fit"], retry["first_fit"]) if retry["kept"] == "again" else (retry["first_fit"], retry["fit"])
    assert kept == result.metrics["fit"] and kept["chamfer_m"] <= other["chamfer_m"]
    assert "latent (again)" in result.metrics["seconds"] and result.poor  # a cube stays a poor fit
    monkeypatch.setattr(latent, "fit_latent", real)
    off = fit_loaded(scan, model.modelfile, model.model_id, registration_config=fast_registration(),
                     config=dataclasses.replace(FAST_LATENT, retry_poor_from_mean=False), log=notice)
    assert off.metrics["latent"]["retry"] is None


# --------------------------------------------------------------------------------------
# Bad input and the CLI
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("content, needle", [
    (b"", "the file is empty"),
    (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
     b"element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n",
     "only 3 points"),
    (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
     b"element face 1\nproperty list uchar int vertex_indices\nend_header\nnan 0 0\n1 0 0\n0 1 0\n3 0 1 2\n",
     "NaN"),
])
def test_bad_scans_are_one_line_and_exit_2_before_any_work(tmp_path, content, needle, dev_model_file):
    path = tmp_path / "scan.ply"
    path.write_bytes(content)
    code, out = run("fit", path, "--out", tmp_path / "o", "--model", dev_model_file)
    assert_one_line_error(code, out, needle)
    assert not (tmp_path / "o").exists()


def test_fit_needs_out_and_a_valid_model(tmp_path, naked):
    path = write_ply(tmp_path / "s.ply", *naked)
    assert_one_line_error(*run("fit", path), "--out DIR is required")
    assert_one_line_error(*run("fit", path, "--out", tmp_path / "o", "--model", tmp_path / "none.pt"),
                          "no such model file")
    assert_one_line_error(*run("fit", path, "--out", tmp_path / "o", "--units", "furlong"), "--units")


def test_eval_fit_refuses_a_folder_without_scans(tmp_path, dev_model_file):
    assert_one_line_error(*run("eval", "fit", tmp_path / "nothing", "--model", dev_model_file), "no such dataset folder")
    assert_one_line_error(*run("eval", "fit", tmp_path, "--model", dev_model_file), "no scans/ folder")


def test_summary_gives_mean_and_median_per_metric():
    from gdna_cli.evaluate.fit_command import METRICS, summarise

    def doc(d):
        side = {key: d for key, _, _ in METRICS}
        return {"fit": side, "body_only": {k: 2 * v for k, v in side.items()}, "seconds": {"total": 10 * d}}

    s = summarise({"a": doc(1.0), "b": doc(2.0), "c": doc(6.0)})
    assert s["fit"]["chamfer_m"] == {"mean": 3.0, "median": 2.0} and "fit_other_surface" not in s
    both = {k: {**doc(d), "fit_other_surface": doc(3 * d)["fit"]} for k, d in (("a", 1.0), ("b", 2.0))}
    assert summarise(both)["fit_other_surface"]["chamfer_m"] == {"mean": 4.5, "median": 4.5}
    assert s["body_only"]["fscore"] == {"mean": 6.0, "median": 4.0}
    assert s["seconds"]["total"] == {"mean": 30.0, "median": 20.0, "max": 60.0}


@pytest.mark.slow
def test_cli_fit_and_eval_fit_on_a_dataset_folder(tmp_path, naked, dev_model_file):
    """The defaults, end to end: gdna eval fit fits the folder (resumable) and writes fit_eval.json."""
    (tmp_path / "data" / "scans").mkdir(parents=True)
    write_ply(tmp_path / "data" / "scans" / "a.ply", *naked)
    code, out = run("eval", "fit", tmp_path / "data", "--model", dev_model_file, "--out", tmp_path / "e")
    assert code == 0, out
    doc = json.loads((tmp_path / "e" / "fit_eval.json").read_text())
    assert doc["scans"] == 1 and set(doc["summary"]) == {"fit", "body_only", "fit_other_surface", "seconds", "cpu_seconds"}
    metrics = json.loads((tmp_path / "e" / "a" / "metrics.json").read_text())
    retried = metrics["latent"]["retry"] is not None
    assert doc["fitted_again"] == ({"a": metrics["latent"]["retry"]["kept"]} if retried else {})
    assert doc["per_scan"]["a"]["start"] == metrics["latent"]["start"]
    assert (tmp_path / "e" / "a" / "fitted.ply").is_file()
    again = run("eval", "fit", tmp_path / "data", "--model", dev_model_file, "--out", tmp_path / "e")
    assert again[0] == 0 and "body only" in again[1]
