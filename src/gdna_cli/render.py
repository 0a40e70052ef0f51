"""Offscreen normal-map rendering (pyrender) and contact sheets.

Conventions
-----------
* Meshes are in metres, Z up, and the body faces -Y (its front is toward -Y),
  so the person's left side is +X.
* Normal maps follow gDNA's convention: camera-space unit normals ``n`` with
  x to the right of the image, y up in the image and z toward the viewer,
  encoded as ``rgb = (n + 1) / 2 * 255``.  A surface facing the camera is
  (128, 128, 255); one facing image-right is reddish, one facing up greenish.
  Background pixels are a constant colour (black by default).
* The camera is orthographic and looks horizontally at the body.  ``yaw_deg=0``
  is the front view: camera on the -Y side looking toward +Y, image up = +Z,
  image right = +X (the person's left, as a viewer facing them sees it).
  Positive yaw turns the camera counter-clockwise about +Z seen from above:
  yaw 90 looks at the body's left (+X) side, yaw 180 is the back view.

Rendering is unlit: the mesh carries the encoded camera-space normals as
vertex colours and is drawn with ``RenderFlags.FLAT``, so the rasteriser
interpolates the per-vertex normals across each face (smooth shading; the
interpolated normals are not re-normalised).  :func:`render_normal_maps`
uploads a mesh once for many views instead: it carries world-space normals as
colours, which are turned into camera space per pixel.

OpenGL platform
---------------
pyrender reads ``PYOPENGL_PLATFORM`` when OpenGL is first imported, so the
platform is chosen once per process, before pyrender is imported:

1. an existing ``PYOPENGL_PLATFORM`` environment variable is honoured as is;
2. if OpenGL's platform layer was already loaded by someone else, it is used;
3. otherwise each of ``egl`` then ``osmesa`` is tried by a tiny offscreen
   render in a child Python process; the first that works is written to
   ``os.environ`` (child processes inherit it) and cached.

If none works, :class:`RendererUnavailable` is raised with a one-line message
naming the Debian packages to install.  pyrender is imported lazily, so
importing this module is cheap.
"""

from __future__ import annotations

import atexit
import math
import os
import subprocess
import sys
import tempfile
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gdna_cli.errors import GdnaError
from gdna_cli.geometry import check_mesh as _check_mesh
from gdna_cli.geometry import unit_rows as _normalise
from gdna_cli.geometry import vertex_normals

__all__ = [
    "RendererUnavailable",
    "DEFAULT_SIZE",
    "NORMAL_BACKGROUND",
    "SHEET_BACKGROUND",
    "select_platform",
    "camera_rotation",
    "vertex_normals",
    "encode_normals",
    "decode_normals",
    "fit_frame",
    "view_yaws",
    "render_normal_map",
    "render_views",
    "render_normal_maps",
    "contact_sheet",
    "save_png",
]

# ---------------------------------------------------------------------------
# Constants
# ---------------------------------------------------------------------------

# Default square image side in pixels for rendered normal maps.
DEFAULT_SIZE = 512
# Background colour of normal maps (gDNA uses black outside the body).
NORMAL_BACKGROUND: tuple[int, int, int] = (0, 0, 0)
# Background colour of contact sheets.
SHEET_BACKGROUND: tuple[int, int, int] = (255, 255, 255)
# Colour of label text on contact sheets.
LABEL_COLOUR: tuple[int, int, int] = (0, 0, 0)

# Fraction of the fitted half-extent added around the mesh by default framing.
FRAME_MARGIN = 0.05
# Smallest half-extent (metres) used for framing, so a degenerate (flat or
# single-point) mesh still yields a valid orthographic camera.
MIN_HALF_EXTENT = 1e-6
# Extra distance (metres, relative to the mesh's bounding radius) between the
# camera and the nearest possible surface point, and beyond the farthest one.
DEPTH_CLEARANCE = 0.1
# Near-plane distance for the orthographic camera, as a fraction of the
# clearance (must be > 0 for a valid projection).
NEAR_FRACTION = 0.5
# Degrees in a full turn, for evenly spaced view yaws.
FULL_TURN_DEG = 360.0
# Maximum 8-bit channel value; normal encoding is (n + 1) / 2 * 255.
CHANNEL_MAX = 255.0

# Candidate PyOpenGL platforms, tried in order when none is configured.
PLATFORM_CANDIDATES: tuple[str, ...] = ("egl", "osmesa")
# Environment variable read by PyOpenGL when its platform layer is imported.
PLATFORM_ENV = "PYOPENGL_PLATFORM"
# Seconds allowed for one child-process platform probe (import + tiny render).
PROBE_TIMEOUT_S = 60.0
# Side in pixels of the probe render.
PROBE_SIZE = 8
# Debian packages that provide each platform, for the error message.
PLATFORM_PACKAGES: dict[str, str] = {
    "egl": "libegl1 libgl1-mesa-dri",
    "osmesa": "libosmesa6",
}
# Human-readable platform names, for the error message.
PLATFORM_LABELS: dict[str, str] = {"egl": "EGL", "osmesa": "OSMesa"}

# numpy attributes removed in numpy 2 that pyrender 0.1.45 still uses.
_NUMPY2_ALIASES: dict[str, Any] = {"infty": np.inf}

# Padding in pixels around and between cells of a contact sheet.
SHEET_PADDING = 8
# Vertical padding in pixels above and below a label line.
LABEL_PADDING = 4

# Self-contained probe run in a child interpreter: selects the platform from
# the environment, applies the numpy-2 shim, imports pyrender and renders one
# triangle offscreen.  Exit status 0 means the platform works.
_PROBE_SOURCE = f"""
import numpy as np
for _name, _value in {{"infty": np.inf}}.items():
    if _name not in np.__dict__:
        setattr(np, _name, _value)
import pyrender
r = pyrender.OffscreenRenderer({PROBE_SIZE}, {PROBE_SIZE})
try:
    s = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 1.0])
    p = pyrender.Primitive(
        positions=np.array([[-1, -1, 0], [1, -1, 0], [0, 1, 0]], np.float32),
        indices=np.array([[0, 1, 2]], np.uint32),
        material=pyrender.MetallicRoughnessMaterial(
            baseColorFactor=[1.0, 1.0, 1.0, 1.0]),
    )
    s.add(pyrender.Mesh([p]))
    pose = np.eye(4)
    pose[2, 3] = 1.0
    s.add(pyrender.OrthographicCamera(1.0, 1.0, znear=0.1, zfar=10.0), pose=pose)
    c, _ = r.render(s, flags=pyrender.RenderFlags.FLAT)
    assert c.shape == ({PROBE_SIZE}, {PROBE_SIZE}, 3) and c.max() > 0
finally:
    r.delete()
"""


class RendererUnavailable(GdnaError, RuntimeError):
    """No working offscreen OpenGL platform (EGL or OSMesa) in this process."""


# ---------------------------------------------------------------------------
# Platform selection and lazy pyrender import (process-wide state)
# ---------------------------------------------------------------------------

_lock = threading.RLock()
_platform: str | None = None
_platform_error: str | None = None
_pyrender: Any = None
_renderers: dict[int, Any] = {}
_atexit_registered = False


def _unavailable_message(detail: str = "") -> str:
    pkgs = " or ".join(
        f"{packages} for {PLATFORM_LABELS.get(name, name)}"
        for name, packages in PLATFORM_PACKAGES.items()
    )
    msg = f"no offscreen OpenGL renderer works; install Debian packages {pkgs}"
    if detail:
        msg += f" ({detail})"
    return " ".join(msg.split())  # always one line


def _probe_platform(name: str) -> tuple[bool, str]:
    """Try ``name`` in a child interpreter; return (works, last error line)."""
    env = dict(os.environ)
    env[PLATFORM_ENV] = name
    try:
        proc = subprocess.run(
            [sys.executable, "-c", _PROBE_SOURCE],
            env=env,
            capture_output=True,
            text=True,
            timeout=PROBE_TIMEOUT_S,
            stdin=subprocess.DEVNULL,
        )
    except (OSError, subprocess.TimeoutExpired) as exc:
        return False, f"{type(exc).__name__}: {exc}"
    if proc.returncode == 0:
        return True, ""
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
    return False, lines[-1] if lines else f"exit status {proc.returncode}"


def select_platform() -> str:
    """Choose (once per process) and return the PyOpenGL platform name.

    Honours an existing ``PYOPENGL_PLATFORM``; else keeps an already loaded
    OpenGL platform layer; else probes :data:`PLATFORM_CANDIDATES` in child
    processes and sets ``PYOPENGL_PLATFORM`` to the first that works.

    Raises:
        RendererUnavailable: no candidate works.
    """
    global _platform, _platform_error
    with _lock:
        if _platform is not None:
            return _platform
        if _platform_error is not None:
            raise RendererUnavailable(_platform_error)
        configured = os.environ.get(PLATFORM_ENV)
        if configured:
            _platform = configured
            return _platform
        if "OpenGL.platform" in sys.modules:
            # Too late to choose: OpenGL has already picked its platform.
            _platform = "preloaded"
            return _platform
        failures = []
        for name in PLATFORM_CANDIDATES:
            ok, err = _probe_platform(name)
            if ok:
                os.environ[PLATFORM_ENV] = name
                _platform = name
                return _platform
            failures.append(f"{name}: {err}")
        _platform_error = _unavailable_message("; ".join(failures))
        raise RendererUnavailable(_platform_error)


def _import_pyrender() -> Any:
    """Select the platform, apply the numpy-2 shim and import pyrender."""
    global _pyrender
    with _lock:
        if _pyrender is not None:
            return _pyrender
        select_platform()
        for name, value in _NUMPY2_ALIASES.items():
            if name not in np.__dict__:
                setattr(np, name, value)
        try:
            import pyrender as _pr
        except Exception as exc:  # ImportError, OpenGL platform errors
            raise RendererUnavailable(
                _unavailable_message(f"import pyrender failed: {type(exc).__name__}: {exc}")
            ) from exc
        _pyrender = _pr
        return _pyrender


def _delete_renderers() -> None:
    """Release every cached OffscreenRenderer (registered with atexit)."""
    with _lock:
        while _renderers:
            _, renderer = _renderers.popitem()
            try:
                renderer.delete()
            except Exception:  # noqa: BLE001 - best effort at shutdown
                pass


def _get_renderer(size: int) -> Any:
    """Return the process-wide OffscreenRenderer for a ``size`` x ``size`` view."""
    global _atexit_registered
    pr = _import_pyrender()
    with _lock:
        renderer = _renderers.get(size)
        if renderer is None:
            try:
                renderer = pr.OffscreenRenderer(size, size)
            except Exception as exc:
                raise RendererUnavailable(
                    _unavailable_message(
                        f"{os.environ.get(PLATFORM_ENV, 'default')} context failed: "
                        f"{type(exc).__name__}: {exc}"
                    )
                ) from exc
            _renderers[size] = renderer
            if not _atexit_registered:
                atexit.register(_delete_renderers)
                _atexit_registered = True
        return renderer


# ---------------------------------------------------------------------------
# Geometry helpers (pure numpy)
# ---------------------------------------------------------------------------


def camera_rotation(yaw_deg: float) -> np.ndarray:
    """Camera-to-world rotation for a horizontal view at ``yaw_deg``.

    Returns:
        (3, 3) matrix whose columns are the camera's image-right, image-up and
        toward-viewer axes in world coordinates.  Yaw 0: right = +X, up = +Z,
        toward viewer = -Y (camera on the -Y side, looking at the front).
    """
    # Columns: image right = +X, image up = +Z, toward viewer = -Y.
    front = np.array(
        [[1.0, 0.0, 0.0],
         [0.0, 0.0, -1.0],
         [0.0, 1.0, 0.0]],
    )
    a = math.radians(yaw_deg)
    c, s = math.cos(a), math.sin(a)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return rz @ front


def encode_normals(normals_cam: np.ndarray) -> np.ndarray:
    """Camera-space normals (..., 3) in [-1, 1] -> colours (..., 3) in [0, 1]."""
    return np.clip((np.asarray(normals_cam, dtype=np.float64) + 1.0) / 2.0, 0.0, 1.0)


def decode_normals(image: np.ndarray) -> np.ndarray:
    """Normal map (H, W, 3) uint8 -> camera-space normals (H, W, 3) float32.

    Inverse of the encoding ``rgb = (n + 1) / 2 * 255``; not re-normalised and
    meaningless on background pixels.
    """
    return (np.asarray(image, dtype=np.float32)[..., :3] / CHANNEL_MAX) * 2.0 - 1.0


def fit_frame(
    vertices: np.ndarray,
    yaws_deg: Sequence[float] = (0.0,),
    margin: float = FRAME_MARGIN,
) -> tuple[np.ndarray, float]:
    """Framing that shows the whole mesh from every yaw in ``yaws_deg``.

    Args:
        vertices: (V, 3) positions (may be several meshes stacked, so they
            share one scale).
        yaws_deg: view yaws that must all fit.
        margin: fraction of the half-extent added around the mesh.

    Returns:
        (center (3,) = bounding-box centre, half_extent) where half_extent is
        the half side, in metres, of the square the image shows.
    """
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise ValueError(f"vertices must have shape (V, 3) with V > 0, got {v.shape}")
    center = (v.min(axis=0) + v.max(axis=0)) / 2.0
    rel = v - center
    half = 0.0
    for yaw in yaws_deg:
        rot = camera_rotation(yaw)
        proj = rel @ rot[:, :2]  # (V, 2) image right / up coordinates
        half = max(half, float(np.abs(proj).max()))
    return center, max(half * (1.0 + margin), MIN_HALF_EXTENT)


def view_yaws(views: int) -> list[float]:
    """``views`` evenly spaced yaws in degrees starting at 0 (2 -> front, back)."""
    if views < 1:
        raise ValueError(f"views must be >= 1, got {views}")
    return [i * FULL_TURN_DEG / views for i in range(views)]


def _rgb01(colour: Sequence[int]) -> list[float]:
    c = [float(x) for x in colour]
    if len(c) != 3 or min(c) < 0 or max(c) > CHANNEL_MAX:
        raise ValueError(f"colour must be three values in 0..255, got {colour!r}")
    return [x / CHANNEL_MAX for x in c]


# ---------------------------------------------------------------------------
# Rendering
# ---------------------------------------------------------------------------


def _normal_scene(
    pr: Any,
    vertices: np.ndarray,
    faces: np.ndarray,
    normals: np.ndarray,
    colour_normals: np.ndarray,
    bg_color: list[float],
) -> Any:
    """An unlit pyrender scene of one mesh coloured by encoded normals.

    Args:
        pr: the pyrender module.
        vertices: (V, 3) positions; faces: (F, 3) vertex indices.
        normals: (V, 3) world-space vertex normals of the primitive.
        colour_normals: (V, 3) normals in [-1, 1] encoded as the vertex colours.
        bg_color: RGBA 0..1 background.
    """
    colours = np.ones((len(vertices), 4), dtype=np.float32)
    colours[:, :3] = encode_normals(colour_normals)
    primitive = pr.Primitive(
        positions=vertices.astype(np.float32),
        normals=normals.astype(np.float32),
        color_0=colours,
        indices=faces.astype(np.uint32),
        material=pr.MetallicRoughnessMaterial(baseColorFactor=[1.0, 1.0, 1.0, 1.0]),
    )
    scene = pr.Scene(bg_color=bg_color, ambient_light=[0.0, 0.0, 0.0])
    scene.add(pr.Mesh([primitive]))
    return scene


def _orthographic_camera(
    pr: Any, vertices: np.ndarray, center: np.ndarray, half_extent: float
) -> tuple[Any, float]:
    """The orthographic camera of a frame, and its distance from the frame centre.

    The camera sits outside the mesh's bounding sphere around the frame centre (so it sees
    the whole mesh from any yaw), with depth clearance in front of and behind the mesh.

    Args:
        pr: the pyrender module.
        vertices: (V, 3) positions.
        center: (3,) frame centre; half_extent: half side of the square the image shows.

    Returns:
        (pyrender OrthographicCamera, distance): place it with :func:`_camera_pose`.
    """
    radius = float(np.linalg.norm(vertices - center, axis=1).max())
    clearance = DEPTH_CLEARANCE * max(radius, half_extent)
    distance = radius + clearance
    camera = pr.OrthographicCamera(
        xmag=half_extent,
        ymag=half_extent,
        znear=clearance * NEAR_FRACTION,
        zfar=distance + radius + clearance,
    )
    return camera, distance


def _camera_pose(rot: np.ndarray, center: np.ndarray, distance: float) -> np.ndarray:
    """(4, 4) camera-to-world pose: rotation ``rot`` (from :func:`camera_rotation`), placed
    ``distance`` from ``center`` toward the viewer."""
    pose = np.eye(4)
    pose[:3, :3] = rot
    pose[:3, 3] = center + rot[:, 2] * distance
    return pose


def render_normal_map(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    yaw_deg: float = 0.0,
    size: int = DEFAULT_SIZE,
    normals: np.ndarray | None = None,
    background: Sequence[int] = NORMAL_BACKGROUND,
    frame: tuple[np.ndarray, float] | None = None,
) -> np.ndarray:
    """Render a camera-space normal map of a mesh with an orthographic camera.

    Args:
        vertices: (V, 3) positions in metres, Z up, body facing -Y.
        faces: (F, 3) integer vertex indices (counter-clockwise from outside;
            back faces are culled).
        yaw_deg: camera yaw about +Z; 0 = front view, 180 = back view.
        size: image side in pixels.
        normals: optional (V, 3) per-vertex world-space normals (normalised
            here); default: smooth area-weighted normals of the mesh.
        background: RGB 0..255 colour of pixels not covered by the mesh.
        frame: optional (center (3,), half_extent) from :func:`fit_frame`, to
            share framing between meshes; default fits this mesh at this yaw.

    Returns:
        (size, size, 3) uint8 image, rgb = (n_cam + 1) / 2 * 255.

    Raises:
        RendererUnavailable: no offscreen OpenGL platform works.
        ValueError: malformed inputs.
    """
    v, f = _check_mesh(vertices, faces)
    size = int(size)
    if size < 1:
        raise ValueError(f"size must be >= 1, got {size}")
    if normals is None:
        n_world = vertex_normals(v, f)
    else:
        n_world = np.asarray(normals, dtype=np.float64)
        if n_world.shape != v.shape:
            raise ValueError(f"normals must have shape {v.shape}, got {n_world.shape}")
        n_world = _normalise(n_world)
    bg = _rgb01(background)

    if frame is None:
        center, half_extent = fit_frame(v, (yaw_deg,))
    else:
        center = np.asarray(frame[0], dtype=np.float64).reshape(3)
        half_extent = float(frame[1])
        if not half_extent > 0:
            raise ValueError(f"frame half_extent must be > 0, got {half_extent}")

    rot = camera_rotation(yaw_deg)
    n_cam = n_world @ rot  # world -> camera: R^T n, row-vector form

    renderer = _get_renderer(size)
    pr = _pyrender
    scene = _normal_scene(pr, v, f, n_world, n_cam, bg + [1.0])
    camera, distance = _orthographic_camera(pr, v, center, half_extent)
    scene.add(camera, pose=_camera_pose(rot, center, distance))
    with _lock:
        colour, _depth = renderer.render(scene, flags=pr.RenderFlags.FLAT)
    return np.ascontiguousarray(colour[..., :3], dtype=np.uint8)


def render_views(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    views: int = 2,
    size: int = DEFAULT_SIZE,
    normals: np.ndarray | None = None,
    background: Sequence[int] = NORMAL_BACKGROUND,
    frame: tuple[np.ndarray, float] | None = None,
) -> list[np.ndarray]:
    """Normal maps from ``views`` evenly spaced yaws starting at 0.

    All views share one framing (the mesh fits every view) unless ``frame``
    is given.  views=2 gives [front, back].

    Returns:
        list of ``views`` (size, size, 3) uint8 images.
    """
    yaws = view_yaws(views)
    if frame is None:
        frame = fit_frame(vertices, yaws)
    return [
        render_normal_map(
            vertices, faces, yaw_deg=yaw, size=size, normals=normals,
            background=background, frame=frame,
        )
        for yaw in yaws
    ]


def render_normal_maps(
    vertices: np.ndarray,
    faces: np.ndarray,
    normals: np.ndarray,
    yaws_deg: Sequence[float],
    size: int,
    margin: float,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Normal maps of one mesh from several yaws, all with one shared framing.

    Args:
        vertices: (V, 3) positions in metres, Z up, body facing -Y.
        faces: (F, 3) integer vertex indices (counter-clockwise from outside).
        normals: (V, 3) unit world-space vertex normals (used as given).
        yaws_deg: the view yaws (may be empty: no maps).
        size: image side in pixels.
        margin: fraction of the half-extent added around the mesh (:func:`fit_frame`).

    Returns:
        (maps (len(yaws_deg), size, size, 3) uint8, frame center (3,), half_extent): the
        framing of :func:`fit_frame` over all yaws, for rendering other meshes alike.

    Same conventions and camera as :func:`render_normal_map` (which the tests compare
    against), but the mesh is uploaded once per call: it carries its *world* normals as
    colours, every view only moves the camera, and the decoded world normals are turned into
    camera space per pixel (edge pixels keep their multisampled coverage). Maps agree with
    the direct render to within a level on average; where triangles are smaller than a
    pixel, multisampling extrapolates and clamps colours differently in the two colour spaces,
    so ~1-2% of pixels differ by more (both are equally far from a supersampled render).

    Raises:
        RendererUnavailable: no offscreen OpenGL platform works (and ``yaws_deg`` is not empty).
    """
    center, half = fit_frame(vertices, yaws_deg, margin)
    maps = np.empty((len(yaws_deg), size, size, 3), dtype=np.uint8)
    if len(yaws_deg) == 0:
        return maps, center, half
    renderer = _get_renderer(size)  # the process-wide renderer of this size
    pr = _pyrender
    # Transparent background: the alpha channel is each pixel's (multisampled) coverage.
    scene = _normal_scene(pr, vertices, faces, normals, normals, [0.0, 0.0, 0.0, 0.0])
    camera, distance = _orthographic_camera(pr, vertices, center, half)
    camera_node = scene.add(camera, pose=np.eye(4))
    for i, yaw in enumerate(yaws_deg):
        rot = camera_rotation(yaw)
        scene.set_pose(camera_node, _camera_pose(rot, center, distance))
        with _lock:
            rgba, _depth = renderer.render(scene, flags=pr.RenderFlags.FLAT | pr.RenderFlags.RGBA)
        maps[i] = _world_to_camera_colours(rgba, rot)
    scene.remove_node(camera_node)
    return maps, center, half


def _world_to_camera_colours(rgba: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """A render of encoded world normals (H, W, 4) uint8 -> the camera-space normal map (H, W, 3).

    Edge pixels are partly covered (alpha < 1, premultiplied over a transparent background):
    their normal is recovered from colour / alpha, turned into camera space and blended over
    the normal-map background with the same coverage, as a direct render would blend it.
    """
    alpha = rgba[..., 3:].astype(np.float32) / CHANNEL_MAX  # (H, W, 1) coverage
    straight = np.zeros((*rgba.shape[:2], 3), np.float32)  # un-premultiplied colours, 0..255
    np.divide(rgba[..., :3].astype(np.float32), alpha, out=straight, where=alpha > 0)
    n_cam = decode_normals(straight) @ rot.astype(np.float32)  # world -> camera (row form)
    background = np.asarray(NORMAL_BACKGROUND, dtype=np.float32)
    colour = alpha * encode_normals(n_cam) * CHANNEL_MAX + (1.0 - alpha) * background
    return np.clip(np.rint(colour), 0, CHANNEL_MAX).astype(np.uint8)


# ---------------------------------------------------------------------------
# Contact sheets and PNG output
# ---------------------------------------------------------------------------


def _as_rgb_uint8(image: np.ndarray) -> np.ndarray:
    """(H, W), (H, W, 3) or (H, W, 4) uint8 -> (H, W, 3) uint8."""
    a = np.asarray(image)
    if a.dtype != np.uint8:
        raise ValueError(f"image must be uint8, got {a.dtype}")
    if a.ndim == 2:
        return np.repeat(a[..., None], 3, axis=2)
    if a.ndim == 3 and a.shape[2] in (3, 4):
        return a[..., :3]
    raise ValueError(f"image must be HxW, HxWx3 or HxWx4, got shape {a.shape}")


def contact_sheet(
    images: Sequence[np.ndarray],
    labels: Sequence[str] | None = None,
    columns: int | None = None,
    background: Sequence[int] = SHEET_BACKGROUND,
) -> np.ndarray:
    """Tile images in a grid, each with an optional one-line label under it.

    Cells are the size of the largest image; smaller images are centred.
    Layout: width = columns * cell_w + (columns + 1) * SHEET_PADDING, height =
    rows * (cell_h + label_h) + (rows + 1) * SHEET_PADDING, where label_h is 0
    without labels.

    Args:
        images: list of (H, W, 3) uint8 images (HxW or HxWx4 also accepted).
        labels: optional list of strings, one per image.
        columns: grid columns; default ceil(sqrt(len(images))).
        background: RGB 0..255 sheet colour.

    Returns:
        (sheet_h, sheet_w, 3) uint8 array.
    """
    from PIL import Image, ImageDraw, ImageFont

    if len(images) == 0:
        raise ValueError("contact_sheet needs at least one image")
    if labels is not None and len(labels) != len(images):
        raise ValueError(f"got {len(labels)} labels for {len(images)} images")
    rgb = [_as_rgb_uint8(im) for im in images]
    n = len(rgb)
    cols = math.ceil(math.sqrt(n)) if columns is None else int(columns)
    if cols < 1:
        raise ValueError(f"columns must be >= 1, got {columns}")
    cols = min(cols, n)
    rows = math.ceil(n / cols)
    cell_h = max(im.shape[0] for im in rgb)
    cell_w = max(im.shape[1] for im in rgb)
    bg = tuple(int(round(c * CHANNEL_MAX)) for c in _rgb01(background))

    font = ImageFont.load_default()
    measure = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    label_h = 0
    if labels is not None:
        text_h = max(
            (measure.textbbox((0, 0), str(t) or " ", font=font)[3] for t in labels),
            default=0,
        )
        label_h = text_h + 2 * LABEL_PADDING

    width = cols * cell_w + (cols + 1) * SHEET_PADDING
    height = rows * (cell_h + label_h) + (rows + 1) * SHEET_PADDING
    sheet = Image.new("RGB", (width, height), bg)
    draw = ImageDraw.Draw(sheet)
    for i, im in enumerate(rgb):
        r, c = divmod(i, cols)
        x0 = SHEET_PADDING + c * (cell_w + SHEET_PADDING)
        y0 = SHEET_PADDING + r * (cell_h + label_h + SHEET_PADDING)
        ox = x0 + (cell_w - im.shape[1]) // 2
        oy = y0 + (cell_h - im.shape[0]) // 2
        sheet.paste(Image.fromarray(im, "RGB"), (ox, oy))
        if labels is not None:
            text = " ".join(str(labels[i]).split())  # single line
            left, _, right, _ = draw.textbbox((0, 0), text, font=font)
            tx = x0 + max((cell_w - (right - left)) // 2, 0)
            draw.text((tx, y0 + cell_h + LABEL_PADDING), text, fill=LABEL_COLOUR, font=font)
    return np.asarray(sheet, dtype=np.uint8).copy()


def save_png(path: str | os.PathLike[str], image: np.ndarray) -> Path:
    """Write ``image`` (H, W[, 3|4]) uint8 as PNG atomically.

    Writes a temporary file in the destination directory (created if needed),
    fsyncs it and ``os.replace``-s it onto ``path``; on error the temporary
    file is removed and ``path`` is untouched.

    Returns:
        The destination path.
    """
    from PIL import Image

    a = np.asarray(image)
    if a.dtype != np.uint8 or a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] not in (3, 4)):
        raise ValueError(f"image must be uint8 HxW, HxWx3 or HxWx4, got {a.dtype} {a.shape}")
    dest = Path(path)
    dest.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".tmp", dir=dest.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            Image.fromarray(np.ascontiguousarray(a)).save(fh, format="PNG")
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; a PNG is for everyone to read
        os.replace(tmp, dest)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return dest
