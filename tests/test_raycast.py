"""The implicit surface renderer (model/raycast.py): analytic posed sphere and capsule, culling, the camera of gdna render."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gdna_cli.model.raycast import OrthoCamera, ProximityGrid, march, orthographic_rays, pixel_coordinates

STEPS, SECANT = 128, 8  # the reference's march
SLOPE = 50.0  # logit per metre of the analytic fields


def rigid(yaw_deg: float, axis_tilt_deg: float, translation) -> torch.Tensor:
    """A (4, 4) canonical -> posed bone transform: a rotation about z then x, and a translation."""
    a, b = math.radians(yaw_deg), math.radians(axis_tilt_deg)
    rz = torch.tensor([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1.0]], dtype=torch.float64)
    rx = torch.tensor([[1.0, 0, 0], [0, math.cos(b), -math.sin(b)], [0, math.sin(b), math.cos(b)]], dtype=torch.float64)
    t = torch.eye(4, dtype=torch.float64)
    t[:3, :3] = rx @ rz
    t[:3, 3] = torch.tensor(translation, dtype=torch.float64)
    return t


def to_canonical(transform: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    inv = torch.linalg.inv(transform)
    return x @ inv[:3, :3].T + inv[:3, 3]


def sphere_field(transform, radius):
    """Posed occupancy of a canonical sphere at the origin, posed by ``transform``: logits SLOPE * (r - |x|)."""
    return lambda x: SLOPE * (radius - to_canonical(transform, x).norm(dim=-1))


def capsule_sdf(x: torch.Tensor, half_length: float, radius: float) -> torch.Tensor:
    """Signed distance to a canonical capsule along z (segment from -h to +h)."""
    z = x[:, 2].clamp(-half_length, half_length)
    closest = torch.stack([torch.zeros_like(z), torch.zeros_like(z), z], -1)
    return (x - closest).norm(dim=-1) - radius


def front_camera(size: int, half: float, yaw: float = 0.0, center=(0.0, 0.0, 0.0)) -> OrthoCamera:
    from gdna_cli.render import camera_rotation

    return OrthoCamera(torch.tensor(camera_rotation(yaw), dtype=torch.float64), torch.tensor(center, dtype=torch.float64),
                       half, size)


def analytic_sphere_hits(origins, directions, center, radius):
    """Ray parameters of the first intersections with a sphere (nan where none)."""
    oc = origins - center
    b = (oc * directions).sum(-1)
    c = (oc * oc).sum(-1) - radius**2
    disc = b * b - c
    return torch.where(disc >= 0, -b - disc.clamp_min(0).sqrt(), torch.full_like(b, math.nan))


def analytic_capsule_hits(origins, directions, half_length, radius):
    """First ray parameters into a capsule along z in its own frame (nan where none): the cylinder and the caps."""
    best = torch.full((len(origins),), math.inf, dtype=origins.dtype)
    # infinite cylinder x^2 + y^2 = r^2, kept where |z| <= h
    a = directions[:, 0] ** 2 + directions[:, 1] ** 2
    b = origins[:, 0] * directions[:, 0] + origins[:, 1] * directions[:, 1]
    c = origins[:, 0] ** 2 + origins[:, 1] ** 2 - radius**2
    disc = b * b - a * c
    ok = (disc >= 0) & (a > 1e-12)
    t = (-b - disc.clamp_min(0).sqrt()) / a.clamp_min(1e-12)
    z = origins[:, 2] + t * directions[:, 2]
    best = torch.where(ok & (z.abs() <= half_length), torch.minimum(best, t), best)
    for end in (-half_length, half_length):
        center = torch.tensor([0.0, 0.0, end], dtype=origins.dtype)
        ts = analytic_sphere_hits(origins, directions, center, radius)
        best = torch.where(torch.isfinite(ts), torch.minimum(best, ts), best)
    return torch.where(torch.isfinite(best), best, torch.full_like(best, math.nan))


def test_pixel_centres_follow_the_opengl_raster():
    x, y = pixel_coordinates(4, dtype=torch.float64)
    assert torch.allclose(x[0], torch.tensor([-0.75, -0.25, 0.25, 0.75], dtype=torch.float64))
    assert torch.allclose(y[:, 0], torch.tensor([0.75, 0.25, -0.25, -0.75], dtype=torch.float64))  # row 0 on top


def test_rays_start_on_the_viewer_side_and_look_along_the_view():
    cam = front_camera(8, 1.0)  # yaw 0: camera on -Y looking toward +Y, image right +X, up +Z
    origins, dirs = orthographic_rays(cam, 2.0)
    assert torch.allclose(dirs[0], torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))
    assert torch.allclose(origins[:, 1], torch.full((64,), -2.0, dtype=torch.float64))
    assert origins[0, 0] < 0 and origins[0, 2] > 0  # the top-left pixel is left (-X) and up (+Z)


@pytest.mark.parametrize("yaw, tilt", [(0.0, 0.0), (35.0, 20.0), (160.0, -50.0)])
def test_posed_sphere_hits_depth_and_normals(yaw, tilt):
    radius = 0.3
    transform = rigid(yaw, tilt, (0.1, -0.05, 0.2))
    center = transform[:3, 3]
    cam = front_camera(48, 0.5, yaw=25.0, center=(0.1, 0.0, 0.2))
    origins, dirs = orthographic_rays(cam, 1.0)
    hits = march(sphere_field(transform, radius), origins, dirs, 0.0, 2.0, STEPS, SECANT)
    expected = analytic_sphere_hits(origins, dirs, center, radius)
    grazing = torch.isfinite(expected) & ((origins - center).cross(dirs, dim=-1).norm(dim=-1) > radius - 0.03)
    assert hits.hit.sum() > 500
    # every clear hit is found, nothing is hit outside the sphere's silhouette
    assert bool((hits.hit | ~torch.isfinite(expected) | grazing).all())
    assert not bool((hits.hit & ~torch.isfinite(expected)).any())
    h = hits.hit
    on_surface = ((hits.points[h] - center).norm(dim=-1) - radius).abs()
    assert float(on_surface.max()) < 1e-3
    assert float((hits.depth[h] - expected[h]).abs().max()) < 1e-3
    normals = (hits.points[h] - center) / radius
    cos = (hits.normals[h] * normals).sum(-1)
    assert float(cos.min()) > 1 - 1e-6


def test_posed_capsule_hits_depth_and_normals():
    half_length, radius = 0.25, 0.12
    transform = rigid(40.0, 65.0, (0.05, 0.1, -0.1))
    field = lambda x: -SLOPE * capsule_sdf(to_canonical(transform, x), half_length, radius)  # noqa: E731
    cam = front_camera(64, 0.5, yaw=-30.0, center=(0.05, 0.1, -0.1))
    origins, dirs = orthographic_rays(cam, 1.0)
    hits = march(field, origins, dirs, 0.0, 2.0, STEPS, SECANT)
    inv = torch.linalg.inv(transform)
    o_c = origins @ inv[:3, :3].T + inv[:3, 3]
    d_c = dirs @ inv[:3, :3].T
    expected = analytic_capsule_hits(o_c, d_c, half_length, radius)
    h = hits.hit
    assert h.sum() > 300
    assert not bool((h & ~torch.isfinite(expected)).any())
    assert float(h.float().sum() / torch.isfinite(expected).float().sum()) > 0.97  # all but grazing rays
    local = to_canonical(transform, hits.points[h])
    assert float(capsule_sdf(local, half_length, radius).abs().max()) < 1e-3
    assert float((hits.depth[h] - expected[h]).abs().max()) < 1e-3
    # the analytic normal: from the closest axis point, posed by the rotation
    z = local[:, 2].clamp(-half_length, half_length)
    n_local = local - torch.stack([torch.zeros_like(z), torch.zeros_like(z), z], -1)
    n_posed = torch.nn.functional.normalize(n_local, dim=-1) @ transform[:3, :3].T
    assert float((hits.normals[h] * n_posed).sum(-1).min()) > 1 - 1e-5


def test_saturating_logits_still_converge():
    """The secant works on logits that are far from linear in the distance (an occupancy-like tanh)."""
    radius = 0.3
    field = lambda x: 8.0 * torch.tanh(200.0 * (radius - x.norm(dim=-1)))  # noqa: E731
    cam = front_camera(32, 0.5)
    origins, dirs = orthographic_rays(cam, 1.0)
    hits = march(field, origins, dirs, 0.0, 2.0, STEPS, SECANT)
    assert hits.hit.sum() > 100
    assert float((hits.points[hits.hit].norm(dim=-1) - radius).abs().max()) < 1e-3


def test_rays_with_no_crossing_miss():
    cam = front_camera(16, 0.5)
    origins, dirs = orthographic_rays(cam, 1.0)
    empty = march(lambda x: torch.full((len(x),), -3.0, dtype=x.dtype), origins, dirs, 0.0, 2.0, 32, 4)
    assert not empty.hit.any() and torch.equal(empty.depth, torch.full((256,), 2.0, dtype=torch.float64))
    full = march(lambda x: torch.full((len(x),), 3.0, dtype=x.dtype), origins, dirs, 0.0, 2.0, 32, 4)
    assert not full.hit.any()  # already inside at the first sample: no outside-to-inside crossing


def test_proximity_culling_queries_fewer_points_and_keeps_the_hits():
    radius = 0.3
    transform = rigid(10.0, 0.0, (0.0, 0.0, 0.0))
    field = sphere_field(transform, radius)
    calls = []

    def counted(x):
        calls.append(len(x))
        return field(x)

    cam = front_camera(32, 0.5)
    origins, dirs = orthographic_rays(cam, 1.0)
    full = march(counted, origins, dirs, 0.0, 2.0, STEPS, SECANT)
    all_points = sum(calls)
    calls.clear()
    surface = torch.nn.functional.normalize(torch.randn(4000, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0)),
                                            dim=-1) * radius
    near = ProximityGrid.around(surface, margin=0.05, cell=0.02)
    culled = march(counted, origins, dirs, 0.0, 2.0, STEPS, SECANT, may_query=near)
    assert sum(calls) < 0.5 * all_points
    assert torch.equal(culled.hit, full.hit)
    assert float((culled.depth - full.depth).abs().max()) < 1e-6


def test_proximity_grid_marks_the_margin():
    pts = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    grid = ProximityGrid.around(pts, margin=0.1, cell=0.02)
    probe = torch.tensor([[0.0, 0.0, 0.09], [1.05, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.3, 0.0], [5.0, 5.0, 5.0],
                          [0.1, 0.1, 0.1], [-0.06, 0.06, -0.06]])
    assert grid(probe).tolist() == [True, True, False, False, False, False, True]  # a ball, not a cube
    # every point within the margin of a point of the set is marked
    cloud = torch.rand(300, 3, generator=torch.Generator().manual_seed(0))
    grid = ProximityGrid.around(cloud, margin=0.05, cell=0.02)
    offsets = torch.nn.functional.normalize(torch.randn(5000, 3), dim=-1) * torch.rand(5000, 1)
    near = cloud[torch.randint(300, (5000,))] + 0.05 * offsets
    assert bool(grid(near).all())


def test_a_ray_that_enters_the_queried_region_inside_the_shape_has_no_hit():
    """Where culling hides the front of a shape, the first queried sample is inside: no hit (not the back surface)."""
    radius = 0.3
    field = lambda x: SLOPE * (radius - x.norm(dim=-1))  # noqa: E731
    cam = front_camera(32, 0.5)  # looking along +Y: the front is at y = -0.3
    origins, dirs = orthographic_rays(cam, 1.0)
    back = torch.nn.functional.normalize(torch.randn(4000, 3, dtype=torch.float64), dim=-1) * radius
    back = back[back[:, 1] > 0.1]  # only the far cap is near
    hits = march(field, origins, dirs, 0.0, 2.0, STEPS, SECANT, may_query=ProximityGrid.around(back, 0.05, 0.02))
    assert not hits.hit.any()


def test_the_camera_matches_gdna_render():
    """The rays of a camera see a sphere where pyrender's render of a sphere mesh with the same frame does."""
    import trimesh

    from gdna_cli import render

    try:
        render.select_platform()
        render._get_renderer(64)
    except render.RendererUnavailable as exc:
        pytest.skip(str(exc))
    radius, center, half, yaw = 0.3, np.array([0.2, -0.1, 0.05]), 0.45, 70.0
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    image = render.render_normal_map(np.asarray(mesh.vertices) + center, np.asarray(mesh.faces), yaw_deg=yaw, size=64,
                                     frame=(np.array([0.0, 0.0, 0.1]), half))
    mask = image.sum(-1) > 0
    cam = front_camera(64, half, yaw=yaw, center=(0.0, 0.0, 0.1))
    origins, dirs = orthographic_rays(cam, 1.0)
    c = torch.tensor(center, dtype=torch.float64)
    hits = march(lambda x: SLOPE * (radius - (x - c).norm(dim=-1)), origins, dirs, 0.0, 2.0, STEPS, SECANT)
    ours = hits.hit.reshape(64, 64).numpy()
    assert (ours != mask).mean() < 0.02  # silhouette edges only
    both = ours & mask
    rendered = render.decode_normals(image)[both]
    n_cam = (hits.normals.reshape(64, 64, 3).numpy() @ cam.rotation.numpy())[both]  # world -> camera
    cos = (rendered * n_cam).sum(-1) / np.linalg.norm(rendered, axis=-1)
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).mean() < 2.0
