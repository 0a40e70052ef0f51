"""The volumetric skinning prior: closest body point, or diffused into space between the legs."""

from __future__ import annotations

import numpy as np
import pytest

from gdna_cli.config import PriorSampling
from gdna_cli.geometry import vertex_areas, vertex_normals
from gdna_cli.model.targets import diffused_weights, prior_weights


@pytest.fixture(scope="module")
def canonical(body):
    betas = body.neutral_betas()
    verts = body.canonical_vertices(betas)[0].double().numpy()
    rest = body.rest(betas)
    joints = body.posed_joints(rest.joints, body.canonical_transforms(rest.joints))[0].numpy()
    names = list(body.bone_names)
    return verts, body.faces.numpy(), body.skinning_weights.double().numpy(), joints, names


def between_the_thighs(joints, names, xs):
    """Points (N, 3) on a lateral line half way from the hips to the knees, through the legs' midplane."""
    hip = 0.5 * (joints[names.index("LeftUpLeg")] + joints[names.index("RightUpLeg")])
    knee = 0.5 * (joints[names.index("LeftLeg")] + joints[names.index("RightLeg")])
    c = hip + 0.6 * (knee - hip)
    return np.stack([xs, np.full_like(xs, c[1]), np.full_like(xs, c[2])], 1)


def test_vertex_areas_add_up_to_the_surface_area():
    verts = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]])
    faces = np.array([[0, 1, 2], [1, 3, 2]])
    np.testing.assert_allclose(vertex_areas(verts, faces), [1 / 6, 1 / 3, 1 / 3, 1 / 6])


def test_diffused_weights_follow_the_nearest_vertex_when_sigma_is_small_and_blend_when_wide():
    verts = np.array([[-1.0, 0, 0], [1.0, 0, 0]])
    weights = np.eye(2)
    pts = np.array([[-0.5, 0, 0], [0.0, 0, 0], [0.5, 0, 0]])
    sharp = diffused_weights(verts, weights, pts, np.full(3, 0.5), spread=0.0, spread_min=0.05)
    np.testing.assert_allclose(sharp, [[1, 0], [0.5, 0.5], [0, 1]], atol=1e-6)
    wide = diffused_weights(verts, weights, pts, np.full(3, 0.5), spread=2.0, spread_min=0.0)
    assert 0.5 < wide[0, 0] < 0.9 and abs(wide[1, 0] - 0.5) < 1e-6 and 0.5 < wide[2, 1] < 0.9


def test_diffused_prior_blends_both_legs_between_them_and_keeps_the_body_weights_on_it(canonical):
    verts, faces, weights, joints, names = canonical
    left, right = names.index("LeftUpLeg"), names.index("RightUpLeg")
    xs = np.linspace(-0.06, 0.06, 7)
    line = between_the_thighs(joints, names, xs)
    closest = prior_weights(verts, faces, weights, line, PriorSampling(), np.random.default_rng(0))
    diffused = prior_weights(verts, faces, weights, line, PriorSampling(spread=1.0), np.random.default_rng(0))
    np.testing.assert_allclose(diffused.sum(1), 1.0, atol=1e-5)
    # The closest point puts the midplane on one leg; diffused, both legs share it about equally.
    mid = len(xs) // 2
    assert abs(closest[mid, left] - closest[mid, right]) > 0.3
    assert abs(diffused[mid, left] - diffused[mid, right]) < 0.1 and diffused[mid, left] > 0.2
    # Across the midplane the left thigh's share changes in smaller steps than the closest point's.
    assert np.abs(np.diff(diffused[:, left])).max() < np.abs(np.diff(closest[:, left])).max()
    # On and just off the body (within spread_blend) the weights are the closest point's, exactly.
    rng = np.random.default_rng(1)
    pick = rng.integers(0, len(verts), 500)
    normals = vertex_normals(verts, faces)
    on_body = verts[pick] + 0.005 * normals[pick]
    np.testing.assert_allclose(
        prior_weights(verts, faces, weights, on_body, PriorSampling(spread=1.0), rng),
        prior_weights(verts, faces, weights, on_body, PriorSampling(), rng),
    )
