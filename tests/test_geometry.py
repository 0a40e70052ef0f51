import numpy as np
import pytest
import trimesh

from gdna_cli.geometry import face_cross_products, inside, sample_surface, top_k_weights, vertex_normals, winding_numbers


def test_inside_sphere_and_robust_to_a_hole():
    sphere = trimesh.creation.icosphere(subdivisions=3)
    pts = np.array([[0, 0, 0], [0.5, 0.2, -0.1], [1.5, 0, 0], [0, 0, -2.0]])
    assert inside(sphere.vertices, sphere.faces, pts).tolist() == [True, True, False, False]
    # Remove a few faces: ray parity would break, winding numbers stay close to 1 inside.
    holed = sphere.faces[10:]
    w = winding_numbers(sphere.vertices, holed, pts)
    assert w[0] > 0.9 and w[1] > 0.8 and abs(w[2]) < 0.1


def test_sample_surface_is_area_uniform_on_two_unequal_triangles():
    """A unit right triangle (area 1/2) and one three times larger (area 3/2): a quarter and three
    quarters of the samples, spread evenly inside each triangle; same seed, same samples."""
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0], [5, 0, 0], [2, 1, 0]])
    f = np.array([[0, 1, 2], [3, 4, 5]])
    n = 40_000
    pts, face, bary = sample_surface(v, f, n, np.random.default_rng(0))
    assert pts.shape == (n, 3) and face.shape == (n,) and bary.shape == (n, 3)
    assert abs((face == 1).mean() - 0.75) < 0.01
    np.testing.assert_allclose(bary.sum(1), 1.0)
    assert (bary >= 0).all()
    np.testing.assert_allclose(pts, np.einsum("nk,nkd->nd", bary, v[f[face]]))
    assert ((pts[:, 0] >= 2) == (face == 1)).all()  # each point lies in its own triangle
    # Uniform inside a triangle: the sub-triangle at corner 0 with half the edge lengths
    # (a quarter of the area) holds a quarter of that triangle's samples.
    for k in (0, 1):
        corner = bary[face == k, 0] > 0.5
        assert abs(corner.mean() - 0.25) < 0.015
    again = sample_surface(v, f, n, np.random.default_rng(0), face_cross=face_cross_products(v, f))
    np.testing.assert_array_equal(again[0], pts)
    with pytest.raises(ValueError, match="zero surface area"):
        sample_surface(v, np.array([[0, 1, 1]]), 10, np.random.default_rng(0))


def test_top_k_weights_keeps_the_largest_and_renormalises():
    w = np.array([
        [0.1, 0.4, 0.0, 0.3, 0.2],
        [0.0, 0.0, 1.0, 0.0, 0.0],  # ties at zero: lower bone index first
        [0.25, 0.25, 0.25, 0.25, 0.0],
    ], np.float32)
    idx, top = top_k_weights(w, 3)
    assert idx.dtype == np.int64 and top.dtype == np.float64
    assert idx.tolist() == [[1, 3, 4], [2, 0, 1], [0, 1, 2]]
    np.testing.assert_allclose(top[0], np.array([0.4, 0.3, 0.2]) / 0.9, rtol=1e-6)
    np.testing.assert_allclose(top[1], [1.0, 0.0, 0.0])
    np.testing.assert_allclose(top.sum(1), 1.0)
    # The same helper behind glTF's influences: exact float32 unit sums, joint 0 for unused slots.
    from gdna_cli.formats.gltf import top_weights

    gidx, gw = top_weights(w, 3)
    assert gidx.tolist() == [[1, 3, 4], [2, 0, 0], [0, 1, 2]]
    assert (gw.sum(1, dtype=np.float32) == np.float32(1.0)).all()
    np.testing.assert_allclose(gw, top, atol=1e-7)


def test_angle_weighted_vertex_normals_match_trimesh():
    sphere = trimesh.creation.icosphere(subdivisions=2)
    rng = np.random.default_rng(1)
    v = sphere.vertices + rng.normal(0.0, 0.05, sphere.vertices.shape)
    f = sphere.faces.copy()
    f[:3, 1] = f[:3, 0]  # degenerate faces
    expected = np.asarray(trimesh.Trimesh(v, f, process=False).vertex_normals)
    np.testing.assert_array_equal(vertex_normals(v, f, weighting="angle"), expected)
    area = vertex_normals(v, f)
    np.testing.assert_array_equal(vertex_normals(v, f, face_cross=face_cross_products(v, f)), area)
    assert ((area * expected).sum(1) > 0.9).all()  # the two weightings agree roughly
