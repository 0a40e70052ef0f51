"""Generation metrics and the PCA latent prior on toy inputs with known answers."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gdna_cli.evaluate.generation import (
    chamfer,
    generation_metrics,
    mesh_point_set,
    mmd_cov,
    normalize_bbox,
    one_nna,
    pairwise_chamfer,
    spread,
)


def points_on_x(xs):
    """One-point shapes at (x, 0, 0): (n, 1, 3). Their CD is 2 (x - x')^2."""
    return torch.tensor([[[x, 0.0, 0.0]] for x in xs])


def test_chamfer_of_two_point_sets_by_hand():
    x = [[0.0, 0, 0], [1, 0, 0]]
    y = [[0.0, 0, 0], [0, 2, 0]]
    # x -> y: 0 and min(1, 5) = 1, mean 0.5; y -> x: 0 and min(4, 5) = 4, mean 2.
    assert chamfer(x, y) == pytest.approx(2.5)
    assert chamfer(y, x) == pytest.approx(2.5)
    assert chamfer(x, x) == pytest.approx(0.0, abs=1e-6)


def test_normalize_bbox_per_shape():
    a = np.array([[1.0, 2, 3], [3, 6, 4], [2, 4, 3.5]])
    out = normalize_bbox(np.stack([a, 10 * a]))  # (2, 3, 3): each shape on its own
    expected = np.array([[-0.5, -1, -0.25], [0.5, 1, 0.25], [0, 0, 0]])
    np.testing.assert_allclose(out[0], expected, atol=1e-12)
    np.testing.assert_allclose(out[1], expected, atol=1e-12)
    t = normalize_bbox(torch.from_numpy(a))
    assert isinstance(t, torch.Tensor) and t.abs().max() == pytest.approx(1.0)
    np.testing.assert_allclose(normalize_bbox(np.zeros((1, 3))), 0.0)  # a point stays at the origin


def test_pairwise_chamfer_matches_the_pair_function_in_any_chunking():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(5, 40, 3)), rng.normal(size=(3, 30, 3))
    d = pairwise_chamfer(a, b, chunk_entries=1)  # one pair per chunk
    np.testing.assert_allclose(d, pairwise_chamfer(a, b), rtol=1e-5)
    for i in range(5):
        for j in range(3):
            assert d[i, j] == pytest.approx(chamfer(a[i], b[j]), rel=1e-5)
    s = pairwise_chamfer(a, chunk_entries=2000)
    assert torch.equal(s, s.T) and torch.all(s.diagonal() == 0)
    assert s[1, 3] == pytest.approx(chamfer(a[1], a[3]), rel=1e-5)


def test_spread_of_one_point_shapes():
    # pairs (0, 1), (0, 3), (1, 3): CD 2, 18, 8 -> mean 28 / 3, x 1e3
    assert spread(points_on_x([0.0, 1.0, 3.0])) == pytest.approx(28 / 3 * 1e3, rel=1e-6)
    assert spread(points_on_x([0.5, 0.5])) == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(ValueError):
        spread(points_on_x([0.0]))


def test_identical_sets_cover_everything_and_are_flagged_as_copies():
    rng = np.random.default_rng(1)
    shapes = normalize_bbox(rng.normal(size=(6, 64, 3)))
    m = generation_metrics(shapes, shapes)
    assert m["cov_cd_percent"] == 100.0
    assert m["mmd_cd_x1e3"] == pytest.approx(0.0, abs=1e-3)
    assert m["one_nna_cd_percent"] == 0.0  # every shape's nearest other is its copy in the other set


def test_separated_distributions():
    refs, samples = points_on_x([0.0, 1.0, 2.0]), points_on_x([100.0, 101.0, 102.0])
    m = generation_metrics(samples, refs)
    assert m["one_nna_cd_percent"] == 100.0
    assert m["cov_cd_percent"] == pytest.approx(100 / 3)  # every sample's nearest reference is x = 2
    # nearest sample of each reference is x = 100: CD 2 * 100^2, 2 * 99^2, 2 * 98^2
    assert m["mmd_cd_x1e3"] == pytest.approx(2 * (100**2 + 99**2 + 98**2) / 3 * 1e3, rel=1e-5)


def test_half_mixed_clusters_give_exactly_fifty_percent():
    # clusters far apart: {R 0, R 0.1} and {S 19, S 19.1} are told apart, {R 10, S 10.1} and {R 30, S 30.1} are not
    refs, samples = points_on_x([0.0, 0.1, 10.0, 30.0]), points_on_x([10.1, 19.0, 19.1, 30.1])
    d_sr, d_ss, d_rr = pairwise_chamfer(samples, refs), pairwise_chamfer(samples), pairwise_chamfer(refs)
    assert one_nna(d_ss, d_sr, d_rr) == 0.5
    mmd, cov = mmd_cov(d_sr)
    assert cov == 0.5  # 10.1, 19 and 19.1 pick the reference at 10; 30.1 the one at 30
    assert mmd == pytest.approx(2 * (10.1**2 + 10.0**2 + 0.1**2 + 0.1**2) / 4, rel=1e-4)


def test_one_distribution_gives_about_fifty_percent():
    rng = np.random.default_rng(2)
    a, b = rng.normal(size=(80, 1, 3)), rng.normal(size=(80, 1, 3))
    m = generation_metrics(a, b)
    assert 35.0 < m["one_nna_cd_percent"] < 65.0
    assert m["cov_cd_percent"] > 40.0


def test_mesh_point_set_is_area_uniform_and_normalised():
    # two triangles of a 2 x 1 rectangle, one four times the area of the other
    v = np.array([[0.0, 0, 0], [2, 0, 0], [2, 1, 0], [0, 1, 0], [0.5, 1, 0]])
    f = np.array([[0, 1, 2], [0, 4, 3]])
    pts = mesh_point_set(v, f, 20000, seed=3)
    assert pts.shape == (20000, 3) and pts.dtype == np.float32
    assert np.abs(pts).max() <= 1.0 + 1e-6 and pts[:, 0].min() == pytest.approx(-1, abs=1e-3)
    # the small triangle (x < 0.5, y > 2x) holds 0.25 of the 1.25 area
    raw = pts[:, :2] + [1, 0.5]  # back to the rectangle (centre (1, 0.5), half extent 1)
    small = (raw[:, 0] < 0.5) & (raw[:, 1] > 2 * raw[:, 0])
    assert small.mean() == pytest.approx(0.2, abs=0.02)
    np.testing.assert_array_equal(pts, mesh_point_set(v, f, 20000, seed=3))


# --------------------------------------------------------------------------------------
# The latent prior
# --------------------------------------------------------------------------------------


def test_pca_prior_spans_the_codes_with_their_covariance():
    from gdna_cli.model.prior import latent_prior_from_codes, prior_covariance

    gen = torch.Generator().manual_seed(0)
    codes = torch.randn(6, 16, generator=gen) @ torch.randn(16, 16, generator=gen)
    prior = latent_prior_from_codes(codes)
    assert prior["basis"].shape == (5, 16) and prior["scale"].shape == (5,)  # rank S - 1
    np.testing.assert_allclose(prior["basis"] @ prior["basis"].T, np.eye(5), atol=1e-5)
    assert torch.all(prior["scale"][:-1] >= prior["scale"][1:])
    np.testing.assert_allclose(prior_covariance(prior), np.cov(codes.double().numpy(), rowvar=False), atol=1e-4)
    np.testing.assert_allclose(prior["mean"], codes.mean(0), atol=1e-6)
    # flipping the codes' signs of an SVD does not flip the stored basis: a largest entry is positive
    pivot = prior["basis"].abs().argmax(1)
    assert torch.all(prior["basis"].gather(1, pivot[:, None]) > 0)
    one = latent_prior_from_codes(codes[:1])
    assert one["basis"].shape == (0, 16) and torch.equal(one["mean"], codes[0])
    same = latent_prior_from_codes(torch.ones(4, 16))
    assert same["scale"].shape == (0,)  # identical codes: no direction


def test_pca_draws_stay_in_the_span_and_respect_the_truncation():
    from gdna_cli.inference import draw_latent, sample_rng
    from gdna_cli.model.prior import latent_prior_from_codes

    codes = torch.randn(4, 32, generator=torch.Generator().manual_seed(1))
    prior = latent_prior_from_codes(codes)
    draws = np.stack([draw_latent(prior, sample_rng(0, k), None) for k in range(2000)])
    centred = draws - prior["mean"].numpy()
    basis = prior["basis"].numpy().astype(np.float64)
    residual = centred - (centred @ basis.T) @ basis
    assert np.abs(residual).max() < 1e-5  # in the affine span of the codes
    # the codes' standard deviation along each principal direction, within sampling error (~2 % for 2000 draws)
    np.testing.assert_allclose((centred @ basis.T).std(0), prior["scale"].numpy(), rtol=0.06)
    eps = np.stack([(draw_latent(prior, sample_rng(0, k), 0.5) - prior["mean"].numpy()) @ basis.T / prior["scale"].numpy()
                    for k in range(100)])
    assert np.abs(eps).max() <= 0.5 + 1e-4
    np.testing.assert_array_equal(draw_latent(prior, sample_rng(3, 4), 1.0), draw_latent(prior, sample_rng(3, 4), 1.0))


def test_code_mixture_keeps_the_codes_covariance_and_draws_near_them():
    from gdna_cli.inference import draw_latent, sample_rng
    from gdna_cli.model.prior import code_mixture_from_codes, latent_prior_from_codes, prior_covariance

    codes = torch.randn(12, 8, generator=torch.Generator().manual_seed(2)) * torch.linspace(0.5, 2.0, 8)
    wide = code_mixture_from_codes(codes, bandwidth=0.5)
    pca = latent_prior_from_codes(codes)
    assert wide["kind"] == "code-mixture" and all(torch.equal(wide[k], pca[k]) for k in ("mean", "basis", "scale"))
    # the whitened codes map back onto the codes
    back = wide["mean"].double() + (wide["whitened"].double() * wide["scale"].double()) @ wide["basis"].double()
    np.testing.assert_allclose(back, codes.double(), atol=1e-4)
    draws = np.stack([draw_latent(wide, sample_rng(0, k), None) for k in range(6000)])
    # the shrinkage keeps the mean and covariance of the codes (the PCA Gaussian's), within sampling error
    cov = prior_covariance(pca).numpy()
    np.testing.assert_allclose(np.cov(draws, rowvar=False), cov, atol=0.08 * np.abs(cov).max())
    np.testing.assert_allclose(draws.mean(0), codes.mean(0).numpy(), atol=0.1)
    # a narrow kernel draws about a training code: each draw's nearest code is far nearer than the codes' spacing
    narrow = code_mixture_from_codes(codes, bandwidth=0.05)
    near = np.stack([draw_latent(narrow, sample_rng(1, k), None) for k in range(200)])
    to_code = np.linalg.norm(near[:, None] - codes.numpy()[None], axis=2)
    spacing = np.linalg.norm(codes.numpy()[:, None] - codes.numpy()[None], axis=2)
    assert to_code.min(1).max() < 0.2 * spacing[spacing > 0].min()
    # the truncation bounds every whitened coordinate of the draw, also for codes beyond it
    assert wide["whitened"].abs().max() > 1.0
    basis, scale, mean = (wide[k].numpy().astype(np.float64) for k in ("basis", "scale", "mean"))
    u = np.stack([(draw_latent(wide, sample_rng(2, k), 0.7) - mean) @ basis.T / scale for k in range(300)])
    assert np.abs(u).max() <= 0.7 + 1e-4
    np.testing.assert_array_equal(draw_latent(wide, sample_rng(3, 4), 1.0), draw_latent(wide, sample_rng(3, 4), 1.0))
    with pytest.raises(ValueError, match="bandwidth"):
        code_mixture_from_codes(codes, bandwidth=0.0)
    # identical codes (stage one's z_detail, all zero): the mean, and the stream is left untouched
    flat = code_mixture_from_codes(torch.zeros(5, 8))
    assert flat["whitened"].shape == (5, 0)
    rng = sample_rng(0, 0)
    assert np.array_equal(draw_latent(flat, rng, None), np.zeros(8, np.float32))
    assert rng.random() == sample_rng(0, 0).random()


def test_model_files_store_the_prior_and_version_1_files_compute_it(dev_model_file, tmp_path):
    from gdna_cli.errors import GdnaError
    from gdna_cli.formats.modelfile import MODEL_FORMAT_VERSION, default_model_path, load_model_file
    from gdna_cli.model.prior import latent_prior_from_codes

    state = torch.load(dev_model_file, weights_only=True)
    assert state["format_version"] == MODEL_FORMAT_VERSION == 3 and "detail" not in state
    stored = state["latent_prior"]["z_shape"]
    expected = latent_prior_from_codes(state["train_latents"]["z_shape"])
    assert stored["kind"] == "pca-gaussian" and all(torch.equal(stored[k], expected[k]) for k in ("mean", "basis", "scale"))
    # the same file as version 1 (no latent_prior): the prior is computed from the codes, identically
    old = {k: v for k, v in state.items() if k != "latent_prior"}
    old["format_version"] = 1
    torch.save(old, tmp_path / "v1.pt")
    mf = load_model_file(tmp_path / "v1.pt")
    assert all(torch.equal(mf.latent_prior["z_shape"][k], stored[k]) for k in ("mean", "basis", "scale"))
    assert mf.prior("diagonal") is mf.latent_gaussian and mf.prior("pca") is mf.latent_prior
    mixture = mf.prior("mixture")["z_shape"]
    assert mixture["kind"] == "code-mixture" and mixture["whitened"].shape == (len(old["train_latents"]["z_shape"]),
                                                                               stored["scale"].shape[0])
    with pytest.raises(GdnaError, match="--prior"):
        mf.prior("flat")
    # the shipped default model: its stored prior is the PCA Gaussian of its own training codes
    default = load_model_file(default_model_path())
    own = latent_prior_from_codes(default.train_latents["z_shape"])
    assert default.latent_prior["z_shape"]["basis"].shape == own["basis"].shape
    assert 1 < own["basis"].shape[0] <= min(len(default.train_latents["z_shape"]) - 1, 64)
    np.testing.assert_allclose(default.latent_prior["z_shape"]["scale"], own["scale"], rtol=1e-5)
    bad = dict(state, latent_prior={"z_shape": dict(stored, basis=stored["basis"][:, :3]), "z_detail": stored})
    torch.save(bad, tmp_path / "bad.pt")
    with pytest.raises(GdnaError, match="damaged"):
        load_model_file(tmp_path / "bad.pt")
