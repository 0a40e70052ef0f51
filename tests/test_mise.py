import numpy as np
import pytest
import trimesh

from gdna_cli.model.mise import extract_isosurface, largest_component


def sphere(p):
    return 0.3 - np.linalg.norm(p, axis=1)


def test_mise_equals_dense_and_saves_queries():
    lo, hi = [-0.5] * 3, [0.5] * 3
    v, f, _, stats = extract_isosurface(sphere, lo, hi, base_spacing=1 / 16, steps=3)
    vd, fd, _, dense = extract_isosurface(sphere, lo, hi, base_spacing=1 / 128, steps=0)
    assert stats.shape == dense.shape == (129, 129, 129)
    assert dense.queries == dense.dense_queries == 129**3
    assert stats.queries < dense.queries / 10
    np.testing.assert_array_equal(f, fd)
    np.testing.assert_allclose(v, vd, atol=1e-7)  # marching cubes interpolates in float32 (cropped vs whole grid)
    mesh = trimesh.Trimesh(v, f, process=False)
    assert mesh.is_watertight and mesh.volume > 0  # outward orientation
    assert abs(mesh.volume - 4 / 3 * np.pi * 0.3**3) < 0.01 * 4 / 3 * np.pi * 0.3**3


def test_distance_band_finds_a_shell_thinner_than_the_coarse_grid():
    def shell(p):  # a 12 mm spherical shell, far thinner than the 100 mm coarse cells
        return 0.006 - np.abs(np.linalg.norm(p, axis=1) - 0.3)

    lo, hi = [-0.45] * 3, [0.45] * 3
    v0, f0, _, _ = extract_isosurface(shell, lo, hi, base_spacing=0.1, steps=4)
    v1, f1, _, _ = extract_isosurface(shell, lo, hi, base_spacing=0.1, steps=4, distance_band=0.6)
    banded = trimesh.Trimesh(v1, f1, process=False)
    assert banded.is_watertight
    assert abs(banded.area - 2 * 4 * np.pi * 0.3**2) < 0.05 * 2 * 4 * np.pi * 0.3**2  # inner and outer faces
    signs_only = trimesh.Trimesh(v0, f0, process=False)
    assert signs_only.area < 0.95 * banded.area  # sign changes alone miss parts of it


def test_band_on_the_coarse_levels_only_finds_the_same_shell_with_fewer_queries():
    def shell(p):  # 12 mm thick: two final steps of 6.25 mm, so the last split needs no band
        return 0.006 - np.abs(np.linalg.norm(p, axis=1) - 0.3)

    lo, hi = [-0.45] * 3, [0.45] * 3
    va, fa, _, every = extract_isosurface(shell, lo, hi, base_spacing=0.1, steps=4, distance_band=0.6)
    vc, fc, _, coarse = extract_isosurface(shell, lo, hi, base_spacing=0.1, steps=4, distance_band=0.6, band_levels=3)
    assert coarse.queries < 0.8 * every.queries
    a, c = trimesh.Trimesh(va, fa, process=False), trimesh.Trimesh(vc, fc, process=False)
    assert c.is_watertight and abs(c.area - a.area) < 1e-6 * a.area


def test_largest_component():
    a = trimesh.creation.icosphere(subdivisions=2)
    b = trimesh.creation.box(extents=[0.1, 0.1, 0.1])
    b.apply_translation([3, 0, 0])
    both = trimesh.util.concatenate([b, a])
    v, f = largest_component(both.vertices, both.faces)
    assert len(f) == len(a.faces) and len(v) == len(a.vertices)
    assert np.linalg.norm(v, axis=1).max() < 1.01


def test_lipschitz_band_finds_a_steep_thin_shell_the_fixed_band_misses():
    def shell(p):  # a 12 mm shell of a steep logit field (1000 per m, as an occupancy net's near the surface)
        return 1000.0 * (0.006 - np.abs(np.linalg.norm(p, axis=1) - 0.3))

    lo, hi = [-0.45] * 3, [0.45] * 3
    vd, fd, _, _ = extract_isosurface(shell, lo, hi, base_spacing=0.1 / 16, steps=0)
    v0, f0, _, _ = extract_isosurface(shell, lo, hi, base_spacing=0.1, steps=4, distance_band=1.0)
    v1, f1, _, stats = extract_isosurface(shell, lo, hi, base_spacing=0.1, steps=4, lipschitz_band=0.87)
    assert len(f0) < 0.9 * len(fd)  # a band of 1 logit per m misses most of the shell
    # The cell's edges underestimate the slope where a shell's crest falls between two corners: most, not all.
    assert len(f1) > 0.97 * len(fd)
    assert stats.queries < stats.dense_queries


def _fin(p):
    """A ball of radius 0.3 with a 10 mm fin sticking out 0.14 m along +x (steep, as occupancy logits are).

    The fin lies between the planes of every grid coarser than the finest (7.8 mm) one, which cuts it.
    """
    ball = 0.3 - np.linalg.norm(p, axis=1)
    fin = np.minimum(0.005 - np.abs(p[:, 2] - 0.039), np.minimum(0.07 - np.abs(p[:, 0] - 0.37), 0.1 - np.abs(p[:, 1])))
    return 1000.0 * np.maximum(ball, fin)


def test_tracking_gives_the_dense_largest_component_with_a_thin_fin():
    lo, hi = [-0.5] * 3, [0.5] * 3
    vd, fd, _, dense = extract_isosurface(_fin, lo, hi, base_spacing=1 / 128, steps=0)
    vs, fs, _, _ = extract_isosurface(_fin, lo, hi, base_spacing=1 / 8, steps=4)  # sign changes only
    vt, ft, _, tracked = extract_isosurface(_fin, lo, hi, base_spacing=1 / 8, steps=4, track=True)
    vd, fd = largest_component(vd, fd)
    vs, fs = largest_component(vs, fs)
    vt, ft = largest_component(vt, ft)
    _, ball_faces, _, _ = extract_isosurface(sphere, lo, hi, base_spacing=1 / 128, steps=0)
    fin_faces = len(fd) - len(ball_faces)
    assert fin_faces > 1000 and len(fs) < len(fd) - 0.5 * fin_faces  # the reference's MISE loses most of the fin
    assert len(ft) == len(fd)
    np.testing.assert_allclose(np.sort(vt, axis=0), np.sort(vd, axis=0), atol=1e-6)
    assert tracked.queries < dense.queries / 8


def test_tracking_splits_a_level_whole_when_the_coarse_grid_misses_the_surface():
    def small(p):  # a 4 cm ball between the corners of 25 cm cells
        return 0.04 - np.linalg.norm(p - 0.11, axis=1)

    lo, hi = [-0.5] * 3, [0.5] * 3
    vd, fd, _, _ = extract_isosurface(small, lo, hi, base_spacing=1 / 128, steps=0)
    vt, ft, _, tracked = extract_isosurface(small, lo, hi, base_spacing=1 / 4, steps=5, track=True)
    assert len(fd) > 0 and len(ft) == len(fd)
    assert tracked.queries < 129**3 / 20


def test_scikit_image_meshes_the_cell_below_each_mask_point():
    """_marching_cubes relies on it: mask[c + 1] selects the cell whose lower corner is c."""
    from skimage import measure

    g = np.stack(np.meshgrid(*[np.arange(12)] * 3, indexing="ij"), -1)
    vol = (4.3 - np.linalg.norm(g - 6.0, axis=-1)).astype(np.float32)
    cell = np.argwhere((vol[:-1, :-1, :-1] > 0) != (vol[1:, 1:, 1:] > 0))[0]
    mask = np.zeros(vol.shape, bool)
    mask[tuple(cell + 1)] = True
    v, _, _, _ = measure.marching_cubes(vol, 0, mask=mask)
    assert len(v) and (v.min(0) >= cell).all() and (v.max(0) <= cell + 1).all()


def _ellipsoid(p):  # larger inside; steeper along z, so the normal is not the radial direction
    return 1.0 - np.sqrt((p[:, 0] / 0.3) ** 2 + (p[:, 1] / 0.25) ** 2 + (p[:, 2] / 0.15) ** 2)


def _ellipsoid_normals(v):
    g = np.stack([v[:, 0] / 0.3**2, v[:, 1] / 0.25**2, v[:, 2] / 0.15**2], 1)
    return g / np.linalg.norm(g, axis=1, keepdims=True)


def test_grid_normals_of_tracked_mise_match_the_analytic_normals():
    from gdna_cli.model.mise import grid_normals

    lo, spacing = np.full(3, -0.4), 0.8 / 64
    v, f, values, _ = extract_isosurface(_ellipsoid, lo, -lo, base_spacing=0.1, steps=3, track=True)
    assert np.isnan(values).mean() > 0.5  # most of the finest grid was never evaluated
    idx = (v - lo) / spacing
    n = grid_normals(values, idx)
    assert n.dtype == np.float32 and n.shape == v.shape
    length = np.linalg.norm(n, axis=1)
    # Every vertex has its differences, also one that falls on a grid point (the field exactly at the level
    # there: here (0.3, 0, 0)), which takes that point's differences alone.
    on_point = (np.abs(idx - np.rint(idx)) < 1e-6).all(1)
    assert on_point.any()
    np.testing.assert_allclose(length, 1.0, atol=1e-5)
    angle = np.degrees(np.arccos(np.clip((n * _ellipsoid_normals(v)).sum(1), -1, 1)))
    assert angle.mean() < 1.0 and angle.max() < 5.0, (angle.mean(), angle.max())


def test_grid_normals_fall_back_to_one_sided_differences_and_say_when_there_are_none():
    from gdna_cli.model.mise import grid_normals

    values = np.full((5, 5, 5), np.nan, np.float32)
    values[2, 2, 2], values[3, 2, 2] = 1.0, -1.0  # one edge along x
    values[2, 3, 2], values[3, 3, 2] = 1.0, -1.0  # one neighbour of each end along +y: no change along y
    values[2, 2, 3], values[3, 2, 3] = -1.0, -3.0  # and along +z: a drop of 2
    # one-sided differences at both ends: -2 along x, 0 along y, -2 along z -> the normal (1, 0, 1) / sqrt(2)
    np.testing.assert_allclose(grid_normals(values, np.array([[2.5, 2.0, 2.0]])), [[0.5**0.5, 0.0, 0.5**0.5]], atol=1e-6)
    # a point without a known neighbour along some axis gets a zero row (the caller falls back to the mesh normal)
    np.testing.assert_array_equal(grid_normals(values, np.array([[3.0, 3.0, 2.0], [0.0, 0.0, 0.0]])), np.zeros((2, 3)))
    values[:] = np.arange(5, dtype=np.float32)[None, None, :] * -1.0  # a linear field decreasing along z
    np.testing.assert_allclose(grid_normals(values, np.array([[1.0, 3.0, 2.5], [4.0, 4.0, 4.0]])),
                               [[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]], atol=1e-6)  # also at the grid's far corner


def test_flat_grid_unique_and_coords_match_numpy():
    from gdna_cli.model.mise import _FlatGrid

    grid = _FlatGrid((5, 7, 9))
    rng = np.random.default_rng(0)
    flat = rng.integers(0, grid.size, 1000)  # many repeats
    np.testing.assert_array_equal(grid.unique(flat), np.unique(flat))
    np.testing.assert_array_equal(grid.unique(flat[:1]), flat[:1])
    idx = grid.coords(flat)
    np.testing.assert_array_equal(idx, np.stack(np.unravel_index(flat, grid.shape), -1))
    np.testing.assert_array_equal(grid.offsets(idx), flat)
    np.testing.assert_array_equal(grid.axis_coord(flat, 1), idx[:, 1])


def test_a_coarse_grid_that_meets_only_a_stray_blob_is_refined_until_the_body_is_found():
    """MISE tracks the surface from the cells its coarse grid finds. Here the 8^3 base grid's points miss the body
    (a sphere of radius 0.11 at the rest root, between grid points) and hit a small blob, so one pass meshes the
    blob alone; the canonical extraction sees that the surface leaves out the root and starts again from 16."""
    from gdna_cli.inference import InferenceConfig, isosurface_spanning_root, misses_root

    body, blob = np.full(3, -0.025), np.full(3, 0.6)

    def field(p):
        return np.maximum(0.11 - np.linalg.norm(p - body, axis=1), 0.06 - np.linalg.norm(p - blob, axis=1))

    lo, hi = np.full(3, -0.9), np.full(3, 1.1)  # base 8: points at -0.9 + 0.25 k, none within 0.11 of the body
    config = InferenceConfig(resolution=64, base_resolution=8)
    once = largest_component(*extract_isosurface(field, lo, hi, base_spacing=0.25, steps=3, track=True)[:2])[0]
    assert len(once) and np.linalg.norm(once - blob, axis=1).max() < 0.08  # the blob alone
    assert misses_root(once, lo, hi)
    verts, faces, _, stats, spacing = isosurface_spanning_root(field, lo, hi, config)
    assert not misses_root(verts, lo, hi)
    assert np.abs(np.linalg.norm(verts - body, axis=1) - 0.11).max() < spacing  # the body's sphere
    assert spacing == pytest.approx(2.0 / 64)
    assert stats.queries > 0 and len(faces) > 0
    # a surface that spans the root, and bounds that do not hold it, are never retried
    assert not misses_root(verts, np.full(3, 0.2), np.full(3, 1.0))
    assert misses_root(np.zeros((0, 3)), lo, hi)


def test_the_grid_goes_on_above_the_box_top_by_whole_base_cells():
    """A head above the canonical box's top was cut flat (an open mesh); ``top_padding`` adds base cells above it,
    so it closes, and the grid points inside the box stay where they were (the same vertices below the top)."""
    import trimesh

    from gdna_cli.inference import InferenceConfig, isosurface_spanning_root

    def field(p):  # a capsule from the root up to 0.06 above the box's top
        axis = np.clip(p[:, 2], 0.0, 0.9)
        return 0.16 - np.linalg.norm(p - np.stack([np.zeros_like(axis), np.zeros_like(axis), axis], 1), axis=1)

    lo, hi = np.array([-0.5, -0.5, -0.5]), np.array([0.5, 0.5, 1.0])  # the capsule's top at 1.06
    config = InferenceConfig(resolution=64, base_resolution=8)
    cut, cut_faces, _, _, spacing = isosurface_spanning_root(field, lo, hi, config)
    whole, whole_faces, _, _, spacing_whole = isosurface_spanning_root(field, lo, hi, config, top_padding=0.1)
    open_edges = lambda v, f: len(trimesh.grouping.group_rows(trimesh.Trimesh(v, f, process=False).edges_sorted,  # noqa: E731
                                                              require_count=1))
    assert open_edges(cut, cut_faces) > 0 and cut[:, 2].max() < hi[2] + spacing
    assert open_edges(whole, whole_faces) == 0 and whole[:, 2].max() == pytest.approx(1.06, abs=spacing)
    assert spacing_whole == spacing == pytest.approx(1.5 / 64)  # the box's cells
    from scipy.spatial import cKDTree

    a, b = cut[cut[:, 2] < 0.8], whole[whole[:, 2] < 0.8]
    assert len(a) == len(b) and cKDTree(a).query(b)[0].max() < 1e-6
