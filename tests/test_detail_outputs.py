"""Detail in the outputs: model files of version 3 (a stage-one model with a detail network), sampling detailed
normals, their avatar files, renders, GLB and reposing, --same-shape / --same-detail.

The detail network here is random (devmodels.write_random_detail), so the tests are fast; test_detail_train.py
checks the same plumbing on a detail network trained a few steps.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from cli_helpers import assert_one_line_error, run

from gdna_cli import api
from gdna_cli.devmodels import write_random_detail
from gdna_cli.errors import GdnaError
from gdna_cli.formats.avatar import NORMALS_COARSE, NORMALS_DETAIL, read_avatar, repose, write_avatar
from gdna_cli.formats.detailfile import load_detail_file, merge_detail
from gdna_cli.formats.modelfile import MODEL_FORMAT_VERSION, load_model_file

RES = 32  # MISE resolution of the samples: small meshes, fast tests


def mean_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((a * b).sum(-1), -1, 1))).mean())


@pytest.fixture(scope="module")
def detail_model(dev_model_file, tmp_path_factory):
    """(the v3 model file, its detail file): the dev model with a random detail network."""
    folder = tmp_path_factory.mktemp("detail-model")
    detail = write_random_detail(dev_model_file, folder / "detail.pt")
    return merge_detail(dev_model_file, detail, folder / "model.pt"), detail


@pytest.fixture(scope="module")
def model(detail_model):
    return api.load_model(detail_model[0], device="cpu")


@pytest.fixture(scope="module")
def pair(model):
    """The same sample with and without detail: (detailed avatar, coarse avatar)."""
    return (api.sample(model, count=1, seed=3, resolution=RES)[0],
            api.sample(model, count=1, seed=3, resolution=RES, detail=False)[0])


def test_version_3_round_trip(detail_model, dev_model_file):
    path, detail_path = detail_model
    state = torch.load(path, weights_only=True)
    assert state["format_version"] == MODEL_FORMAT_VERSION == 3
    mf, detail, coarse = load_model_file(path), load_detail_file(detail_path), load_model_file(dev_model_file)
    assert mf.has_detail and not coarse.has_detail
    for k, v in detail.normal_net.state_dict().items():
        assert torch.equal(mf.detail.normal_net.state_dict()[k], v), k
    assert mf.detail.config == detail.config.detail and mf.config.detail == detail.config.detail
    rows = [mf.train_ids.index(i) for i in detail.train_ids]
    assert torch.equal(mf.train_latents["z_detail"][rows], detail.z_detail)
    assert torch.equal(mf.model.z_detail.weight[rows], detail.z_detail)
    for key in ("mean", "basis", "scale"):
        assert torch.equal(mf.latent_prior["z_detail"][key], detail.latent_prior[key])
    assert torch.equal(mf.latent_gaussian["z_detail"]["std"], detail.latent_gaussian["std"])
    # the coarse networks and their codes are the stage-one model's
    for k, v in coarse.model.state_dict().items():
        if k != "z_detail.weight":
            assert torch.equal(mf.model.state_dict()[k], v), k
    assert torch.equal(mf.train_latents["z_shape"], coarse.train_latents["z_shape"])
    assert mf.detail.coarse_model_sha256 == detail.coarse_model_sha256


def test_version_2_files_still_load_without_detail(dev_model_file, tmp_path):
    state = torch.load(dev_model_file, weights_only=True)
    state["format_version"] = 2
    torch.save(state, tmp_path / "v2.pt")
    mf = load_model_file(tmp_path / "v2.pt")
    assert not mf.has_detail and mf.detail is None
    # a version 2 file with a detail entry is not read as one with detail
    state["detail"] = {"config": {}, "state_dict": {}}
    torch.save(state, tmp_path / "v2d.pt")
    assert load_model_file(tmp_path / "v2d.pt").detail is None


def test_merging_checks_the_stage_one_model(detail_model, dev_model_file, tmp_path):
    path, detail_path = detail_model
    other = torch.load(dev_model_file, weights_only=True)
    other["train_betas"] = other["train_betas"] * 0.99  # another model file
    torch.save(other, tmp_path / "other.pt")
    with pytest.raises(GdnaError, match="was trained on another stage-one model") as info:
        merge_detail(tmp_path / "other.pt", detail_path, tmp_path / "out.pt")
    assert "\n" not in str(info.value)
    with pytest.raises(GdnaError, match="has a detail network already"):
        merge_detail(path, detail_path, tmp_path / "out.pt")
    assert not (tmp_path / "out.pt").exists()
    # a damaged detail entry is one line too
    state = torch.load(path, weights_only=True)
    del state["detail"]["state_dict"]
    torch.save(state, tmp_path / "damaged.pt")
    with pytest.raises(GdnaError, match="a damaged gdna model file"):
        load_model_file(tmp_path / "damaged.pt")


def test_sampled_detail_normals_are_unit_and_differ_from_the_coarse_ones(pair, tmp_path):
    detailed, coarse = pair
    assert detailed.normals_source == NORMALS_DETAIL and coarse.normals_source == NORMALS_COARSE
    np.testing.assert_array_equal(detailed.vertices, coarse.vertices)
    np.testing.assert_array_equal(detailed.faces, coarse.faces)
    np.testing.assert_allclose(np.linalg.norm(detailed.normals, axis=1), 1.0, atol=1e-5)
    angle = mean_angle_deg(detailed.normals, coarse.normals)
    assert 2.0 < angle < 60.0, angle  # a random residual network: offsets of ~0.5 to the coarse normals
    assert detailed.z_detail.shape == (64,) and coarse.z_detail.shape == (0,)
    assert detailed.provenance["normals"] == "detail network"
    # the avatar file keeps them
    back = read_avatar(write_avatar(tmp_path / "a.ply", detailed))
    assert back.normals_source == NORMALS_DETAIL
    np.testing.assert_array_equal(back.normals, detailed.normals)
    np.testing.assert_array_equal(back.z_detail, detailed.z_detail)


def test_truncation_and_seed_reach_the_detail_code(model):
    from gdna_cli.inference import draw_latents

    mf = model.modelfile
    a = draw_latents(mf, 0, 0, 0)
    assert np.array_equal(a.z_detail, draw_latents(mf, 0, 0, 0).z_detail)
    assert not np.array_equal(a.z_detail, draw_latents(mf, 1, 0, 0).z_detail)
    prior = mf.prior()["z_detail"]
    for seed in range(20):
        z = draw_latents(mf, seed, 0, 0, truncation=0.5).z_detail
        eps = ((z - prior["mean"].numpy()) @ prior["basis"].numpy().T) / prior["scale"].numpy()
        assert np.abs(eps).max() <= 0.5 + 1e-4
    # the shape draws do not depend on the detail code's stream
    b = draw_latents(mf, 0, 0, 5)
    assert np.array_equal(a.z_shape, b.z_shape) and np.array_equal(a.betas, b.betas)


def test_version_1_avatar_files_load_as_coarse(pair, tmp_path):
    from test_avatar import _rewrite_meta

    path = write_avatar(tmp_path / "a.ply", pair[0])
    data = path.read_bytes()
    old = _rewrite_meta(data, lambda m: (m.update(format_version=1), m.pop("normals")))
    (tmp_path / "old.ply").write_bytes(old)
    avatar = read_avatar(tmp_path / "old.ply")
    assert avatar.normals_source == NORMALS_COARSE
    np.testing.assert_array_equal(avatar.normals, pair[0].normals)


def test_repose_turns_the_detailed_normals_with_the_skinning(pair):
    """A rest-pose avatar (identity canonical transforms) under a rotation of the root only: every bone's transform
    is that rotation, so the posed normals are the stored (detailed) ones rotated."""
    import dataclasses

    from gdna_cli.rotations import rotvec_to_matrix

    detailed, coarse = pair
    j = detailed.num_bones
    rotvec = np.zeros((1, j, 3), np.float32)
    rotvec[0, 0] = [0.3, -0.5, 1.1]
    rot = rotvec_to_matrix(torch.tensor(rotvec[0, 0], dtype=torch.float64)).numpy()
    posed = {}
    for name, avatar in (("detail", detailed), ("coarse", coarse)):
        rest = dataclasses.replace(avatar, canonical_transforms=np.tile(np.eye(4), (j, 1, 1)))
        _, normals = repose(rest, rotvec, np.zeros((1, 3), np.float32))
        np.testing.assert_allclose(normals[0], avatar.normals @ rot.T, atol=2e-5)
        posed[name] = normals[0]
    assert mean_angle_deg(posed["detail"], posed["coarse"]) > 2.0  # the detail is kept, not recomputed
    # a real pose of the canonical avatar: unit normals, still apart from the coarse ones
    from gdna_cli.formats.poses import load_pose

    seq = load_pose("walk", rig=detailed.rig, bone_names=detailed.bone_names)
    _, nd = repose(detailed, seq.rotvec[:2], seq.transl[:2])
    _, nc = repose(coarse, seq.rotvec[:2], seq.transl[:2])
    np.testing.assert_allclose(np.linalg.norm(nd, axis=-1), 1.0, atol=1e-5)
    assert mean_angle_deg(nd[1], nc[1]) == pytest.approx(mean_angle_deg(detailed.normals, coarse.normals), abs=1.5)


def test_the_glb_carries_the_detailed_normals(pair, tmp_path):
    from test_gltf import khronos_validate

    from gdna_cli.formats.gltf import TO_GLTF, accessor_array, read_glb, write_glb

    detailed, _ = pair
    path = write_glb(tmp_path / "a.glb", detailed, None, None, 30.0)
    doc, binary = read_glb(path)
    attributes = doc["meshes"][0]["primitives"][0]["attributes"]
    normals = accessor_array(doc, binary, attributes["NORMAL"])
    np.testing.assert_allclose(normals, detailed.normals @ TO_GLTF.T, atol=1e-6)
    issues = khronos_validate(path)
    assert issues["numErrors"] == 0, issues


def test_same_shape_keeps_the_geometry_and_varies_the_detail(model):
    same = api.sample(model, count=3, seed=1, resolution=RES, same="shape")
    plain = api.sample(model, count=1, seed=1, resolution=RES)[0]
    np.testing.assert_array_equal(same[0].vertices, plain.vertices)
    np.testing.assert_array_equal(same[0].normals, plain.normals)
    for a in same[1:]:
        np.testing.assert_array_equal(a.vertices, same[0].vertices)
        np.testing.assert_array_equal(a.z_shape, same[0].z_shape)
        assert not np.array_equal(a.z_detail, same[0].z_detail)
        assert mean_angle_deg(a.normals, same[0].normals) > 0.01
    # the dev detail prior has one direction (two codes): the two draws furthest apart on it differ most
    assert max(mean_angle_deg(a.normals, b.normals) for a in same for b in same) > 0.5
    assert same[1].provenance["shape_index"] == 0 and same[1].provenance["detail_index"] == 1
    other = api.sample(model, count=2, seed=1, resolution=RES, same="detail")
    np.testing.assert_array_equal(other[1].z_detail, other[0].z_detail)
    assert not np.array_equal(other[1].z_shape, other[0].z_shape)
    np.testing.assert_array_equal(other[1].z_detail, same[0].z_detail)  # sample 0's detail code


def test_detail_options_need_a_detail_network(dev_model_file, tmp_path):
    for option in ("--same-shape", "--same-detail", "--no-detail"):
        code, out = run("sample", "--model", dev_model_file, "-n", "2", "--out", tmp_path / "o", "--resolution", RES,
                        "--no-render", option)
        assert_one_line_error(code, out, "has no detail network")
        assert not (tmp_path / "o").exists()
    code, out = run("sample", "--model", dev_model_file, "-n", "2", "--out", tmp_path / "o", "--same-shape",
                    "--same-detail")
    assert_one_line_error(code, out, "give one")


def test_sample_command_with_same_shape(detail_model, tmp_path):
    code, out = run("sample", "--model", detail_model[0], "-n", "2", "--out", tmp_path / "o", "--resolution", RES,
                    "--no-render", "--same-shape", "--no-bf16")
    assert code == 0, out
    a, b = (read_avatar(tmp_path / "o" / f"avatar_00{k}.ply") for k in range(2))
    np.testing.assert_array_equal(a.vertices, b.vertices)
    assert a.normals_source == b.normals_source == NORMALS_DETAIL
    assert mean_angle_deg(a.normals, b.normals) > 0.5


def test_renders_show_the_detailed_normals(pair):
    from gdna_cli import render

    try:
        render.select_platform()
    except render.RendererUnavailable as exc:
        pytest.skip(str(exc))
    detailed, coarse = pair
    (a,), (b,) = api.render(detailed, views=1, size=64), api.render(coarse, views=1, size=64)
    fg = (a.astype(int).sum(-1) > 0) & (b.astype(int).sum(-1) > 0)
    assert fg.sum() > 100
    assert np.abs(a.astype(int) - b.astype(int))[fg].mean() > 3  # 8-bit channels


def test_fitting_z_detail_recovers_the_code_of_the_models_own_normals(model):
    """Scan samples = a detailed sample's canonical vertices and normals (the canonical pose: identity transforms);
    from the prior's mean the fit moves the code towards the sample's, and the cosine loss falls."""
    from gdna_cli.fit.detail import DetailFitConfig, fit_detail_code
    from gdna_cli.inference import draw_latents

    mf, body = model.modelfile, model.body
    prior = mf.prior()["z_detail"]

    def eps_of(z: np.ndarray) -> float:  # the dev prior has one direction
        return float(((z - prior["mean"].numpy()) @ prior["basis"].numpy().T / prior["scale"].numpy())[0])

    k = next(k for k in range(50) if abs(eps_of(draw_latents(mf, 4, k, k).z_detail)) > 1.5)  # a code far from the mean
    avatar = next(a for _, a in api.iter_samples(model, [k], 4, config=api.inference_config(RES, False, model.device)))
    rotvec = body.canonical_rotvec().numpy()
    args = (mf, body, avatar.z_shape.astype(np.float32), avatar.betas.astype(np.float32), rotvec, np.zeros(3, np.float32),
            avatar.vertices.astype(np.float64), avatar.normals.astype(np.float64))
    # the random dev network barely depends on its code (a fraction of a degree per standard deviation), so the
    # prior term would hold the code at the mean: without it the fit must find the code
    fit = fit_detail_code(*args, DetailFitConfig(weight_prior=0.0, steps=150, lr=0.1))
    assert fit.points > 0.8 * len(avatar.vertices)
    assert fit.loss < fit.loss_start
    assert abs(eps_of(fit.z_detail) - eps_of(avatar.z_detail)) < 0.3 * abs(eps_of(avatar.z_detail)), (
        eps_of(fit.z_detail), eps_of(avatar.z_detail))
    assert fit_detail_code(*args).loss <= fit.loss_start + 1e-7  # the default settings never make it worse


@pytest.mark.slow
def test_gdna_fit_with_a_detail_model_fits_z_detail(detail_model, body):
    """The full fit of a naked body with the detail model: metrics.json's detail entry, detailed avatar normals."""
    from test_fit_latent import FAST_LATENT, fast_registration

    betas = torch.tensor([[0.45, 0.6, 0.5, 0.55, 0.5, 0.5]])
    verts = body.posed_vertices(betas, torch.zeros(1, body.num_bones, 3))[0].numpy().astype(np.float64)
    result = api.fit((verts, body.faces.numpy()), body_only=False, model=api.load_model(detail_model[0], device="cpu"),
                     config=fast_registration(), latent_config=FAST_LATENT, verbose=False)
    d = result.metrics["detail"]
    assert d["points"] > 1000 and d["loss"] <= d["loss_start"] + 1e-7
    assert result.avatar.normals_source == NORMALS_DETAIL and result.avatar.z_detail.shape == (64,)
    assert result.avatar.provenance["normals"] == "detail network at the fitted z_detail"


def test_the_code_mixture_of_z_detail_mixes_only_the_detail_runs_codes(model):
    """Rows of scans a detail run did not see hold the mean (formats.detailfile): the mixture leaves them out, as
    the stored PCA prior does."""
    import dataclasses

    from gdna_cli.model.prior import latent_prior_from_codes

    mf = model.modelfile
    assert len(mf.train_ids) >= 2
    seen = list(mf.train_ids[1:])  # all but the first scan
    codes = mf.train_latents["z_detail"][1:]
    part = dataclasses.replace(mf, detail=dataclasses.replace(mf.detail, train_ids=seen),
                               latent_prior={**mf.latent_prior, "z_detail": latent_prior_from_codes(codes)})
    mixture = part.prior("mixture")["z_detail"]
    assert mixture["whitened"].shape[0] == len(seen) and part.prior("mixture") is part.prior("mixture")  # built once
    back = mixture["mean"].double() + (mixture["whitened"].double() * mixture["scale"].double()) @ mixture["basis"].double()
    torch.testing.assert_close(back, codes.double(), atol=1e-4, rtol=0)
    assert mf.prior("mixture")["z_detail"]["whitened"].shape[0] == len(mf.detail.train_ids)
