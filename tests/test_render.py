"""Tests for gdna_cli.render: offscreen normal maps (single and multi-view), contact sheets, PNG output."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import trimesh
from test_cache import KEY, _write_mesh
from test_scans import _pose, _posed

from gdna_cli import render
from gdna_cli.data.cache import SamplingConfig, compute_scan_cache
from gdna_cli.render import (
    RendererUnavailable,
    contact_sheet,
    decode_normals,
    render_normal_map,
    render_views,
    save_png,
)

SIZE = 64  # small renders keep the suite fast
TOL = 0.08  # normal-component tolerance (8-bit quantisation + interpolation)


@pytest.fixture(scope="module")
def renderer_ok() -> None:
    """Skip render tests where no offscreen OpenGL platform works."""
    try:
        render.select_platform()
        render._get_renderer(SIZE)
    except RendererUnavailable as exc:
        pytest.skip(str(exc))


@pytest.fixture(scope="module")
def sphere() -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=3, radius=1.0)


def _rotz(deg: float) -> np.ndarray:
    return trimesh.transformations.rotation_matrix(math.radians(deg), [0, 0, 1])


# --------------------------------------------------------------------------- pure helpers


def test_import_is_lazy() -> None:
    import subprocess
    import sys

    code = "import sys, gdna_cli.render; print('pyrender' in sys.modules, 'OpenGL' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


def test_camera_rotation_front_and_back() -> None:
    front = render.camera_rotation(0.0)
    np.testing.assert_allclose(front[:, 0], [1, 0, 0], atol=1e-12)  # right = +X
    np.testing.assert_allclose(front[:, 1], [0, 0, 1], atol=1e-12)  # up = +Z
    np.testing.assert_allclose(front[:, 2], [0, -1, 0], atol=1e-12)  # viewer on -Y
    back = render.camera_rotation(180.0)
    np.testing.assert_allclose(back[:, 0], [-1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(back[:, 2], [0, 1, 0], atol=1e-12)
    side = render.camera_rotation(90.0)
    np.testing.assert_allclose(side[:, 2], [1, 0, 0], atol=1e-12)  # looks at the +X side
    np.testing.assert_allclose(np.linalg.det(front), 1.0)


def test_vertex_normals_sphere_point_outward(sphere: trimesh.Trimesh) -> None:
    n = render.vertex_normals(sphere.vertices, sphere.faces)
    radial = sphere.vertices / np.linalg.norm(sphere.vertices, axis=1, keepdims=True)
    assert np.min(np.sum(n * radial, axis=1)) > 0.99


def test_view_yaws_and_fit_frame() -> None:
    assert render.view_yaws(2) == [0.0, 180.0]
    assert render.view_yaws(4) == [0.0, 90.0, 180.0, 270.0]
    with pytest.raises(ValueError):
        render.view_yaws(0)
    box = trimesh.creation.box(extents=[0.4, 0.2, 1.8])
    center, half = render.fit_frame(box.vertices + [1.0, 2.0, 3.0])
    np.testing.assert_allclose(center, [1.0, 2.0, 3.0], atol=1e-12)
    assert half == pytest.approx(0.9 * (1 + render.FRAME_MARGIN))


def test_bad_inputs_raise_value_error() -> None:
    with pytest.raises(ValueError):
        render_normal_map(np.zeros((3, 2)), np.array([[0, 1, 2]]))
    with pytest.raises(ValueError):
        render_normal_map(np.zeros((3, 3)), np.array([[0, 1, 3]]))


# --------------------------------------------------------------------------- rendering


def test_sphere_front_view(renderer_ok: None, sphere: trimesh.Trimesh) -> None:
    img = render_normal_map(sphere.vertices, sphere.faces, size=SIZE)
    assert img.shape == (SIZE, SIZE, 3)
    assert img.dtype == np.uint8
    n = decode_normals(img)
    c = SIZE // 2
    centre = n[c, c]
    np.testing.assert_allclose(centre, [0, 0, 1], atol=TOL)
    # Right of centre: surface faces image-right (+x); above centre: faces up (+y).
    right = n[c, c + SIZE // 4]
    up = n[c - SIZE // 4, c]
    assert right[0] > 0.4 and abs(right[1]) < TOL
    assert up[1] > 0.4 and abs(up[0]) < TOL
    # Decoded normals on the body are (nearly) unit length.
    assert abs(np.linalg.norm(centre) - 1.0) < TOL
    for y, x in [(0, 0), (0, -1), (-1, 0), (-1, -1)]:
        assert tuple(img[y, x]) == (0, 0, 0)


def test_background_argument(renderer_ok: None, sphere: trimesh.Trimesh) -> None:
    img = render_normal_map(sphere.vertices, sphere.faces, size=SIZE, background=(255, 255, 255))
    for y, x in [(0, 0), (0, -1), (-1, 0), (-1, -1)]:
        assert tuple(img[y, x]) == (255, 255, 255)


def test_explicit_normals_are_used(renderer_ok: None, sphere: trimesh.Trimesh) -> None:
    up = np.tile([0.0, 0.0, 2.0], (len(sphere.vertices), 1))  # all +Z, not unit: normalised
    img = render_normal_map(sphere.vertices, sphere.faces, size=SIZE, normals=up)
    c = SIZE // 2
    np.testing.assert_allclose(decode_normals(img)[c, c], [0, 1, 0], atol=TOL)


def test_rotated_box_front_vs_side(renderer_ok: None) -> None:
    box = trimesh.creation.box(extents=[1.0, 1.0, 1.0])
    box.apply_transform(_rotz(30.0))
    # Faces of a box need per-face normals: split vertices so shading is flat.
    faces_v = box.vertices[box.faces].reshape(-1, 3)
    faces_f = np.arange(len(faces_v)).reshape(-1, 3)
    normals = np.repeat(box.face_normals, 3, axis=0)
    img = render_normal_map(faces_v, faces_f, size=SIZE, normals=normals)
    n = decode_normals(img)
    row = SIZE // 2
    left_px, right_px = n[row, SIZE // 3], n[row, 2 * SIZE // 3]
    # Rotated +30 deg about Z: the face toward the camera on the right of the
    # image and the one on the left of the image are different faces.
    assert np.abs(img[row, SIZE // 3].astype(int) - img[row, 2 * SIZE // 3]).max() > 40
    assert left_px[0] < 0 < right_px[0]
    assert left_px[2] > 0 and right_px[2] > 0
    expected_left = [-math.sin(math.radians(60)), 0, math.cos(math.radians(60))]
    np.testing.assert_allclose(left_px, expected_left, atol=TOL)
    # From yaw 45 the same faces are seen at other angles (yaw 90 would look
    # identical: a cube is symmetric under quarter turns).
    side = decode_normals(
        render_normal_map(faces_v, faces_f, size=SIZE, normals=normals, yaw_deg=45.0)
    )
    expected_side_left = [-math.sin(math.radians(15)), 0, math.cos(math.radians(15))]
    np.testing.assert_allclose(side[row, SIZE // 3], expected_side_left, atol=TOL)


def test_render_views_front_back_differ(renderer_ok: None) -> None:
    # Asymmetric: a sphere with a nose sticking out toward -Y (the front).
    body = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    nose = trimesh.creation.box(extents=[0.15, 0.4, 0.15])
    nose.apply_translation([0.2, -0.5, 0.1])
    mesh = trimesh.util.concatenate([body, nose])
    front, back = render_views(mesh.vertices, mesh.faces, views=2, size=SIZE)
    assert front.shape == back.shape == (SIZE, SIZE, 3)
    assert np.abs(front.astype(int) - back.astype(int)).max() > 40
    # The nose is on the viewer's right in the front view (+X is image-right),
    # and therefore on the viewer's left in the back view.
    single = render_normal_map(mesh.vertices, mesh.faces, size=SIZE, frame=render.fit_frame(mesh.vertices, [0.0, 180.0]))
    np.testing.assert_array_equal(single, front)
    diff = np.abs(front.astype(int) - np.fliplr(back).astype(int)).sum(axis=2)
    assert diff[:, SIZE // 2 :].sum() > diff[:, : SIZE // 2].sum()


def test_renderer_is_reused(renderer_ok: None, sphere: trimesh.Trimesh) -> None:
    render_normal_map(sphere.vertices, sphere.faces, size=SIZE)
    first = render._renderers[SIZE]
    render_normal_map(sphere.vertices, sphere.faces, size=SIZE, yaw_deg=45.0)
    assert render._renderers[SIZE] is first


# --------------------------------------------------------------------------- multi-view normal maps


def test_normal_maps_match_reference_renderer(renderer_ok: None, tmp_path: Path, body) -> None:
    v = _posed(body, _pose(2, body.num_bones)).astype(np.float64)
    f = body.faces.numpy()
    cfg = SamplingConfig(scale=0.02, views=4, view_size=64)
    c = compute_scan_cache(_write_mesh(tmp_path / "b.ply", v, f), cfg, KEY)
    assert c["normal_maps"].shape == (4, 64, 64, 3) and c["normal_maps"].dtype == np.uint8
    np.testing.assert_allclose(c["view_yaws_deg"], [0, 90, 180, 270])
    frame = (c["view_center"].astype(np.float64), float(c["view_half_extent"]))
    for i, yaw in enumerate(c["view_yaws_deg"]):
        ref = render.render_normal_map(v, f, yaw_deg=float(yaw), size=64, frame=frame)
        ours = c["normal_maps"][i]
        mask_ref, mask_ours = ref.any(axis=-1), ours.any(axis=-1)
        assert (mask_ref != mask_ours).mean() < 0.001
        diff = np.abs(ref.astype(int) - ours.astype(int)).max(axis=-1)[mask_ref | mask_ours]
        # Sub-pixel triangles: multisampled attributes are extrapolated and clamped, in both
        # renderers differently, so a few edge pixels differ by more than quantisation.
        assert diff.mean() < 1.0 and np.percentile(diff, 95) <= 2


# --------------------------------------------------------------------------- sheets and PNGs


def test_contact_sheet_dimensions() -> None:
    imgs = [np.full((40, 30, 3), i * 40, np.uint8) for i in range(5)]
    sheet = contact_sheet(imgs, columns=3)
    pad = render.SHEET_PADDING
    assert sheet.dtype == np.uint8
    assert sheet.shape == (2 * 40 + 3 * pad, 3 * 30 + 4 * pad, 3)
    assert tuple(sheet[0, 0]) == (255, 255, 255)
    assert tuple(sheet[pad, pad]) == (0, 0, 0)  # first image top-left
    # Empty sixth cell stays background.
    assert np.all(sheet[-pad - 1, -pad - 1] == 255)

    labelled = contact_sheet(imgs, labels=[f"v{i}" for i in range(5)], columns=3)
    assert labelled.shape[1] == sheet.shape[1]
    assert labelled.shape[0] > sheet.shape[0]
    label_band = labelled[pad + 40 : pad + 40 + 10, pad : pad + 30]
    assert (label_band < 128).any()  # some dark text pixels under image 0
    with pytest.raises(ValueError):
        contact_sheet(imgs, labels=["only one"])


def test_save_png_atomic(tmp_path) -> None:
    from PIL import Image

    img = np.zeros((10, 12, 3), np.uint8)
    img[2, 3] = (10, 200, 30)
    dest = save_png(tmp_path / "out.png", img)
    assert dest == tmp_path / "out.png"
    back = np.asarray(Image.open(dest))
    np.testing.assert_array_equal(back, img)
    save_png(dest, img[::-1])  # overwrite in place
    np.testing.assert_array_equal(np.asarray(Image.open(dest)), img[::-1])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.png"]
    with pytest.raises(ValueError):
        save_png(tmp_path / "bad.png", np.zeros((4, 4), np.float32))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.png"]


def test_unavailable_message_is_one_line() -> None:
    msg = render._unavailable_message("egl: boom\nosmesa: bang")
    assert "\n" not in msg
    assert "libegl1 libgl1-mesa-dri" in msg and "libosmesa6" in msg


def test_saved_pngs_are_world_readable(tmp_path):
    import stat

    import numpy as np

    from gdna_cli.render import save_png

    path = save_png(tmp_path / "x.png", np.zeros((4, 4, 3), np.uint8))
    assert stat.S_IMODE(path.stat().st_mode) == 0o644
