"""Dataset preparation: the dataset folder, per-scan sample caches, and the training ``Dataset``.

Dataset folder (``DATA``)::

    DATA/scans/<id>.<ply|obj|glb|off|stl>   posed scan mesh, metres, Z up (glTF files: Y up,
                                            converted on load), possibly open, several components
    DATA/scans/<id>.npz                     body params (gdna_cli.data.params: rig, betas, rotvec, transl)
    DATA/dataset.json                       optional: {"format_version": 1, "ids": [...],
                                            "subjects": {id: subject}, "splits": {"train": [...], ...}}
    DATA/gt/<id>.npz                        evaluation only: never read here
    DATA/cache/<id>.npz                     written here: the per-scan sample cache

Without ``dataset.json`` every scan file with a params file is one id, its own subject, in
``train``. Broken entries (missing or malformed params, wrong rig, unreadable mesh, NaN
vertices, no faces) are skipped with a one-line warning naming the file.

Cache (one uncompressed ``.npz`` per scan, written atomically, everything in the scan's posed
space, float32 unless noted)::

    format_version () int64, key () str          the cache key (see :func:`cache_key`)
    near_points (Nn, 3), near_occupancy (Nn,)    area-uniform surface samples + N(0, sigma^2 I), 0/1
    uniform_points (Nu, 3), uniform_occupancy (Nu,), uniform_box (2, 3)   uniform in the padded box
    surface_points (Ns, 3), surface_normals (Ns, 3)                       smooth unit normals
    normal_maps (V, S, S, 3) uint8, view_yaws_deg (V,), view_center (3,), view_half_extent ()
    num_vertices () int64, num_faces () int64

Inside/outside labels are generalised winding numbers > 1/2 (robust to holes), never ray parity.
Normal maps follow :mod:`gdna_cli.render`'s conventions (camera-space normals, orthographic,
yaw about +Z, ``rgb = (n + 1) / 2 * 255``, black background); the framing (``view_center``,
``view_half_extent``) is stored so that predicted maps can be rendered with the same camera.

The cache key is the SHA-256 of the cache format version, the SHA-256 of the mesh file bytes,
the SHA-256 of the params file bytes and the cache-relevant fields of :class:`SamplingConfig`;
it is stored inside the file and compared on use, so any change recomputes the entry. The
random draws of an entry are seeded from its key: the same inputs give the same cache.

The :class:`ScanDataset` draws each sample's random subset from
``np.random.default_rng([seed, epoch, index])`` only, so samples do not depend on the number of
loader workers or DDP ranks; call :func:`set_loader_epoch` at the start of every epoch.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import hashlib
import json
import logging
import collections
import mmap
import multiprocessing
import os
import time
import zipfile
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
import torch.utils.data

from gdna_cli.body import RIG
from gdna_cli.data.params import ScanParams, read_params, write_npz_deterministic
from gdna_cli.errors import GdnaError

__all__ = [
    "SamplingConfig",
    "ScanEntry",
    "SkippedScan",
    "ScanSurvey",
    "ScanMeshError",
    "PrepareSummary",
    "survey_scans",
    "list_scans",
    "load_scan_mesh",
    "sample_surface",
    "cache_key",
    "cache_path",
    "cache_is_current",
    "compute_scan_cache",
    "write_scan_cache",
    "read_cache_key",
    "render_normal_maps",
    "prepare_dataset",
    "ScanDataset",
    "make_loader",
    "set_loader_epoch",
]

logger = logging.getLogger(__name__)

# ---------------------------------------------------------------------------------------
# Constants
# ---------------------------------------------------------------------------------------

# Scan mesh file extensions of the dataset-folder contract (lower case, no dot).
MESH_EXTENSIONS: tuple[str, ...] = ("ply", "obj", "glb", "off", "stl")
# Extensions whose files are glTF, Y up by that format's specification; converted to Z up.
Y_UP_EXTENSIONS: tuple[str, ...] = ("glb",)
# glTF (Y up, front +Z) -> ours (Z up, front -Y): (x, y, z) -> (x, -z, y), a +90 deg turn about X.
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
PARAMS_EXTENSION = "npz"
SCANS_DIRNAME = "scans"
CACHE_DIRNAME = "cache"
DATASET_FILENAME = "dataset.json"
DATASET_FORMAT_VERSION = 1
# The split of every scan when dataset.json names none (the contract's splits: train/val/test).
DEFAULT_SPLIT = "train"
# Anny's cmu_mb rig has 31 bones (the CMU mocap skeleton); tests check it against the body model.
RIG_NUM_BONES = 31

# Bump when the cache contents or their computation change: every entry is then recomputed.
CACHE_FORMAT_VERSION = 1
# Bytes per read when hashing files.
HASH_CHUNK = 1 << 20
# Bytes of the key digest used to seed an entry's random draws (128 bits).
SEED_BYTES = 16
# Bodies per call of the body model when precomputing rest joints and bone transforms.
BODY_BATCH = 64
# Cache files a dataset keeps memory-mapped at once (one file descriptor each), per process.
MAX_OPEN_CACHES = 128
# Mesa llvmpipe's rasteriser thread count; each caching worker gets its share of the cores.
LLVMPIPE_THREADS_ENV = "LP_NUM_THREADS"
# Size in bytes of a zip local file header before its name and extra field (PKWARE APPNOTE 4.3.7).
ZIP_LOCAL_HEADER_SIZE = 30
ZIP_LOCAL_HEADER_SIGNATURE = b"PK\x03\x04"
# Offsets of the name and extra-field lengths (little-endian uint16) in that header.
ZIP_NAME_LEN_OFFSET = 26
ZIP_EXTRA_LEN_OFFSET = 28


# ---------------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SamplingConfig:
    """How scans are sampled and cached, and how many samples a training step draws.

    Defaults are the reference method's (gDNA; see docs/design reference.md, "Data and
    losses"). ``scale`` multiplies the three cached point counts, so a small configuration
    caches fewer points (per-step counts are not scaled).
    """

    # gDNA: 100k near-surface points per scan (surface samples plus Gaussian noise).
    near_count: int = 100_000
    # gDNA: the near-surface noise is N(0, 1 cm) per axis, in metres.
    near_sigma: float = 0.01
    # gDNA: 100k points uniform in a box around the scan.
    uniform_count: int = 100_000
    # Ours: the uniform box is the scan's bounding box grown by this much (metres) on every
    # side; gDNA samples its normalised box, about 10 cm wider than the body at our scale.
    uniform_padding: float = 0.1
    # gDNA: 100k surface points with normals per scan (fine-stage normal loss).
    surface_count: int = 100_000
    # gDNA: normal maps from 18 views, every 20 degrees about the up axis (Z). 0 renders none.
    views: int = 18
    # gDNA: 256 x 256 normal maps.
    view_size: int = 256
    # gdna_cli.render.FRAME_MARGIN: margin of the shared framing around the scan in all views.
    view_margin: float = 0.05
    # Ours: multiplies near_count, uniform_count and surface_count (1 = reference).
    scale: float = 1.0
    # gDNA: per step and scan, 2000 near-surface points ...
    near_per_step: int = 2000
    # ... and 250 uniform points.
    uniform_per_step: int = 250
    # gDNA fine stage: the cosine normal loss uses 2000 surface points per scan.
    surface_per_step: int = 2000

    def __post_init__(self) -> None:
        positive = ("near_count", "uniform_count", "surface_count", "view_size", "near_per_step",
                    "uniform_per_step", "surface_per_step")
        for name in positive:
            if int(getattr(self, name)) < 1:
                raise GdnaError(f"sampling config: {name} must be >= 1, got {getattr(self, name)}")
        for name in ("near_sigma", "scale"):
            if not float(getattr(self, name)) > 0:
                raise GdnaError(f"sampling config: {name} must be > 0, got {getattr(self, name)}")
        if self.views < 0:
            raise GdnaError(f"sampling config: views must be >= 0, got {self.views}")
        if self.uniform_padding < 0 or self.view_margin < 0:
            raise GdnaError("sampling config: uniform_padding and view_margin must be >= 0")

    def _scaled(self, count: int) -> int:
        return max(1, int(round(count * self.scale)))

    @property
    def cached_near(self) -> int:
        """Near-surface points cached per scan: round(near_count * scale)."""
        return self._scaled(self.near_count)

    @property
    def cached_uniform(self) -> int:
        return self._scaled(self.uniform_count)

    @property
    def cached_surface(self) -> int:
        return self._scaled(self.surface_count)

    @property
    def points_per_step(self) -> int:
        """near_per_step + uniform_per_step: the points of one sample."""
        return self.near_per_step + self.uniform_per_step

    def cache_fields(self) -> dict[str, Any]:
        """The values that determine a cache entry (per-step counts do not)."""
        return dict(
            near=self.cached_near,
            near_sigma=float(self.near_sigma),
            uniform=self.cached_uniform,
            uniform_padding=float(self.uniform_padding),
            surface=self.cached_surface,
            views=int(self.views),
            view_size=int(self.view_size),
            view_margin=float(self.view_margin),
        )


# ---------------------------------------------------------------------------------------
# The dataset folder
# ---------------------------------------------------------------------------------------


class ScanMeshError(GdnaError):
    """A scan mesh that cannot be used (unreadable, no faces, NaN coordinates)."""


@dataclasses.dataclass(frozen=True, eq=False)
class ScanEntry:
    """One usable scan: its files, subject, split and body params."""

    id: str
    subject: str
    split: str | None
    mesh_path: Path
    params_path: Path
    params: ScanParams


@dataclasses.dataclass(frozen=True)
class SkippedScan:
    """A scan left out, and why (a one-line message naming the file)."""

    id: str
    reason: str


@dataclasses.dataclass
class ScanSurvey:
    """What a dataset folder holds: usable entries (in id order) and the skipped ones."""

    data_dir: Path
    entries: list[ScanEntry]
    skipped: list[SkippedScan]

    def summary(self) -> str:
        """One line: how many scans are usable and how many were skipped."""
        line = f"{self.data_dir}: {len(self.entries)} usable scans"
        if self.skipped:
            line += f", {len(self.skipped)} skipped"
        return line


@dataclasses.dataclass(frozen=True)
class _Layout:
    """dataset.json resolved: ids in order, subject and split of each."""

    ids: list[str]
    subjects: dict[str, str]
    splits: dict[str, str | None]


def survey_scans(
    data_dir: Path | str, *, check_meshes: bool = True, num_bones: int = RIG_NUM_BONES
) -> ScanSurvey:
    """Resolve the dataset folder contract without logging or raising for broken scans.

    check_meshes: also load every mesh (skipping unreadable ones); otherwise only its file
    must exist. Raises :class:`GdnaError` only for a missing ``scans/`` folder or a malformed
    ``dataset.json``.
    """
    data_dir = Path(data_dir)
    scans_dir = data_dir / SCANS_DIRNAME
    if not scans_dir.is_dir():
        raise GdnaError(f"{data_dir}: no {SCANS_DIRNAME}/ folder (expected {SCANS_DIRNAME}/<id>.ply + <id>.npz)")
    meshes, params_files = _discover_files(scans_dir)
    layout = _read_layout(data_dir, sorted(set(meshes) | set(params_files)))
    entries, skipped = [], []
    for scan_id in layout.ids:
        try:
            entries.append(_resolve_entry(scan_id, scans_dir, meshes, layout, check_meshes, num_bones))
        except GdnaError as exc:
            skipped.append(SkippedScan(scan_id, _one_line(exc)))
    return ScanSurvey(data_dir, entries, skipped)


def list_scans(
    data_dir: Path | str,
    *,
    split: str | None = None,
    check_meshes: bool = True,
    num_bones: int = RIG_NUM_BONES,
) -> list[ScanEntry]:
    """The usable scans of a dataset folder (optionally of one split), in id order.

    Skipped scans are logged (one warning each, naming the file) with a summary line.
    Raises :class:`GdnaError` (one line) when nothing usable is left.
    """
    survey = survey_scans(data_dir, check_meshes=check_meshes, num_bones=num_bones)
    _log_survey(survey)
    entries = survey.entries if split is None else [e for e in survey.entries if e.split == split]
    if not entries:
        where = "" if split is None else f" in split {split!r}"
        raise GdnaError(f"{survey.data_dir}: no usable scans{where} ({len(survey.skipped)} skipped)")
    return entries


def _log_survey(survey: ScanSurvey) -> None:
    for skip in survey.skipped:
        logger.warning("skipped scan %s: %s", skip.id, skip.reason)
    (logger.warning if survey.skipped else logger.info)(survey.summary())


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _discover_files(scans_dir: Path) -> tuple[dict[str, list[Path]], dict[str, Path]]:
    """Mesh files by id (several when ambiguous) and params files by id."""
    meshes: dict[str, list[Path]] = {}
    params: dict[str, Path] = {}
    for path in sorted(scans_dir.iterdir()):
        if path.name.startswith(".") or not path.is_file():
            continue
        ext = path.suffix.lower().lstrip(".")
        if ext in MESH_EXTENSIONS:
            meshes.setdefault(path.stem, []).append(path)
        elif ext == PARAMS_EXTENSION:
            params[path.stem] = path
    return meshes, params


def _resolve_entry(
    scan_id: str,
    scans_dir: Path,
    meshes: dict[str, list[Path]],
    layout: _Layout,
    check_meshes: bool,
    num_bones: int,
) -> ScanEntry:
    candidates = meshes.get(scan_id, [])
    if not candidates:
        exts = "|".join(MESH_EXTENSIONS)
        raise ScanMeshError(f"{scans_dir / scan_id}.<{exts}>: no mesh file")
    if len(candidates) > 1:
        raise ScanMeshError(f"{', '.join(str(p) for p in candidates)}: several meshes for one id")
    mesh_path = candidates[0]
    params_path = scans_dir / f"{scan_id}.{PARAMS_EXTENSION}"
    params = read_params(params_path, rig=RIG, num_bones=num_bones)
    if check_meshes:
        load_scan_mesh(mesh_path)
    return ScanEntry(scan_id, layout.subjects[scan_id], layout.splits[scan_id], mesh_path, params_path, params)


def _read_layout(data_dir: Path, found_ids: list[str]) -> _Layout:
    """Ids, subjects and splits from dataset.json, or the defaults without it."""
    path = data_dir / DATASET_FILENAME
    if not path.exists():
        return _Layout(found_ids, {i: i for i in found_ids}, {i: DEFAULT_SPLIT for i in found_ids})
    doc = _load_dataset_json(path)
    ids = _string_list(doc.get("ids", found_ids), path, "ids")
    if len(set(ids)) != len(ids):
        raise GdnaError(f"{path}: 'ids' lists an id twice")
    for scan_id in ids:
        if not scan_id or Path(scan_id).name != scan_id or scan_id in (".", ".."):
            raise GdnaError(f"{path}: id {scan_id!r} is not a plain file name")
    subjects = doc.get("subjects", {})
    if not isinstance(subjects, dict) or not all(isinstance(v, str) for v in subjects.values()):
        raise GdnaError(f"{path}: 'subjects' must map ids to subject names")
    splits = _split_of_ids(doc, path, ids)
    return _Layout(ids, {i: subjects.get(i, i) for i in ids}, splits)


def _load_dataset_json(path: Path) -> dict:
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise GdnaError(f"{path}: not valid JSON (line {exc.lineno}: {exc.msg})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise GdnaError(f"{path}: unreadable ({type(exc).__name__})") from None
    if not isinstance(doc, dict):
        raise GdnaError(f"{path}: expected a JSON object")
    version = doc.get("format_version", DATASET_FORMAT_VERSION)
    if version != DATASET_FORMAT_VERSION:
        raise GdnaError(f"{path}: format_version {version!r} is not supported (expected {DATASET_FORMAT_VERSION})")
    return doc


def _string_list(value: Any, path: Path, name: str) -> list[str]:
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise GdnaError(f"{path}: {name!r} must be a list of strings")
    return list(value)


def _split_of_ids(doc: dict, path: Path, ids: list[str]) -> dict[str, str | None]:
    """Each id's split; ids in no split get None (used by no split), all train without 'splits'."""
    if "splits" not in doc:
        return {i: DEFAULT_SPLIT for i in ids}
    splits = doc["splits"]
    if not isinstance(splits, dict):
        raise GdnaError(f"{path}: 'splits' must map split names to lists of ids")
    out: dict[str, str | None] = {i: None for i in ids}
    for name, members in splits.items():
        for scan_id in _string_list(members, path, f"splits.{name}"):
            if scan_id not in out:
                continue  # listed in a split but not in 'ids': not part of the dataset
            if out[scan_id] is not None:
                raise GdnaError(f"{path}: id {scan_id!r} is in splits {out[scan_id]!r} and {name!r}")
            out[scan_id] = name
    return out


# ---------------------------------------------------------------------------------------
# Meshes and sampling
# ---------------------------------------------------------------------------------------


def load_scan_mesh(path: Path | str) -> tuple[np.ndarray, np.ndarray]:
    """Load a scan mesh as vertices (V, 3) float64 (metres, Z up) and faces (F, 3) int64.

    All geometry of a multi-part file is concatenated; glTF files are turned from Y up to Z up.
    Raises :class:`ScanMeshError` (one line naming the file) for anything unusable.
    """
    import trimesh

    path = Path(path)
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
        vertices = np.asarray(mesh.vertices, dtype=np.float64)
        faces = np.asarray(mesh.faces, dtype=np.int64)
    except Exception as exc:  # any parser failure on a user's file
        raise ScanMeshError(f"{path}: unreadable mesh ({type(exc).__name__}: {_one_line(exc)[:120]})") from None
    if path.suffix.lower().lstrip(".") in Y_UP_EXTENSIONS:
        vertices = vertices @ Y_UP_TO_Z_UP.T
    _check_scan_mesh(path, vertices, faces)
    return vertices, faces


def _check_scan_mesh(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    if faces.ndim != 2 or faces.shape[0] == 0 or faces.shape[1] != 3:
        raise ScanMeshError(f"{path}: the mesh has no triangle faces")
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) == 0:
        raise ScanMeshError(f"{path}: the mesh has no vertices")
    if not np.isfinite(vertices).all():
        raise ScanMeshError(f"{path}: the mesh has NaN or infinite vertex coordinates")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ScanMeshError(f"{path}: faces index vertices that do not exist")
    if not _face_cross(vertices, faces).any():
        raise ScanMeshError(f"{path}: the mesh has zero surface area")


def _face_cross(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3): cross product of each face's edges; its norm is twice the face area."""
    tri = vertices[faces]
    return np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])


def _unit(vectors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalise rows (N, 3); returns (unit rows, bool mask of rows that had a length)."""
    norm = np.linalg.norm(vectors, axis=-1, keepdims=True)
    ok = norm[..., 0] > 0
    return np.divide(vectors, norm, out=np.zeros_like(vectors), where=norm > 0), ok


def _vertex_normals(faces: np.ndarray, face_cross: np.ndarray, num_vertices: int) -> np.ndarray:
    """Area-weighted smooth vertex normals (V, 3) float64 (zero where undefined)."""
    acc = np.zeros((num_vertices, 3))
    for corner in range(3):
        for axis in range(3):
            acc[:, axis] += np.bincount(faces[:, corner], weights=face_cross[:, axis], minlength=num_vertices)
    return _unit(acc)[0]


def sample_surface(
    vertices: np.ndarray, faces: np.ndarray, count: int, rng: np.random.Generator, *,
    face_cross: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Area-uniform random points on a triangle mesh (independent of vertex density).

    vertices: (V, 3); faces: (F, 3). Returns points (N, 3) float64, the face of each point
    (N,) and barycentric coordinates (N, 3).
    """
    cross = _face_cross(vertices, faces) if face_cross is None else face_cross
    cdf = np.cumsum(np.linalg.norm(cross, axis=1))
    face = np.searchsorted(cdf, rng.random(count) * cdf[-1], side="right")
    face = np.minimum(face, len(faces) - 1)
    # Uniform on a triangle: (1 - sqrt(r1), sqrt(r1)(1 - r2), sqrt(r1) r2) (Osada et al. 2002).
    r1, r2 = rng.random((2, count))
    s = np.sqrt(r1)
    bary = np.stack([1.0 - s, s * (1.0 - r2), s * r2], axis=1)
    points = np.einsum("nk,nkd->nd", bary, vertices[faces[face]])
    return points, face, bary


def _surface_normals(
    faces: np.ndarray, face_cross: np.ndarray, vertex_normals: np.ndarray, face: np.ndarray, bary: np.ndarray
) -> np.ndarray:
    """Smooth unit normals (N, 3) at surface samples; the face normal where the smooth one vanishes."""
    smooth, ok = _unit(np.einsum("nk,nkd->nd", bary, vertex_normals[faces[face]]))
    flat, _ = _unit(face_cross[face])
    return np.where(ok[:, None], smooth, flat)


# ---------------------------------------------------------------------------------------
# Normal maps
# ---------------------------------------------------------------------------------------


def render_normal_maps(
    vertices: np.ndarray,
    faces: np.ndarray,
    normals: np.ndarray,
    yaws_deg: Sequence[float],
    size: int,
    margin: float,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Normal maps of one mesh from several yaws, all with one shared framing.

    vertices: (V, 3); faces: (F, 3); normals: (V, 3) unit world-space vertex normals.
    Returns maps (len(yaws), size, size, 3) uint8, the frame centre (3,) and half extent.

    Same conventions and camera as :func:`gdna_cli.render.render_normal_map` (which the tests
    compare against), but the mesh is uploaded once per scan: it carries its *world* normals
    as colours, every view only moves the camera, and the decoded world normals are turned
    into camera space per pixel (edge pixels keep their multisampled coverage). Maps agree
    with the direct render to within a level on average; where triangles are smaller than a
    pixel, multisampling extrapolates and clamps colours differently in the two colour spaces,
    so ~1-2% of pixels differ by more (both are equally far from a supersampled render).
    """
    from gdna_cli import render

    center, half = render.fit_frame(vertices, yaws_deg, margin)
    maps = np.empty((len(yaws_deg), size, size, 3), dtype=np.uint8)
    if len(yaws_deg) == 0:
        return maps, center, half
    renderer = render._get_renderer(size)  # the process-wide renderer of this size
    pr = render._pyrender
    colours = np.ones((len(vertices), 4), dtype=np.float32)
    colours[:, :3] = render.encode_normals(normals)
    primitive = pr.Primitive(
        positions=vertices.astype(np.float32),
        normals=normals.astype(np.float32),
        color_0=colours,
        indices=faces.astype(np.uint32),
        material=pr.MetallicRoughnessMaterial(baseColorFactor=[1.0, 1.0, 1.0, 1.0]),
    )
    # Transparent background: the alpha channel is each pixel's (multisampled) coverage.
    scene = pr.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[0.0, 0.0, 0.0])
    scene.add(pr.Mesh([primitive]))
    # Camera outside the bounding sphere around the frame centre, as render_normal_map places it.
    radius = float(np.linalg.norm(vertices - center, axis=1).max())
    clearance = render.DEPTH_CLEARANCE * max(radius, half)
    distance = radius + clearance
    camera = pr.OrthographicCamera(
        xmag=half, ymag=half, znear=clearance * render.NEAR_FRACTION, zfar=distance + radius + clearance
    )
    camera_node = scene.add(camera, pose=np.eye(4))
    for i, yaw in enumerate(yaws_deg):
        rot = render.camera_rotation(yaw)
        pose = np.eye(4)
        pose[:3, :3] = rot
        pose[:3, 3] = center + rot[:, 2] * distance
        scene.set_pose(camera_node, pose)
        with render._lock:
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
    from gdna_cli import render

    alpha = rgba[..., 3:].astype(np.float32) / render.CHANNEL_MAX  # (H, W, 1) coverage
    straight = np.zeros((*rgba.shape[:2], 3), np.float32)  # un-premultiplied colours, 0..255
    np.divide(rgba[..., :3].astype(np.float32), alpha, out=straight, where=alpha > 0)
    n_cam = render.decode_normals(straight) @ rot.astype(np.float32)  # world -> camera (row form)
    background = np.asarray(render.NORMAL_BACKGROUND, dtype=np.float32)
    colour = alpha * render.encode_normals(n_cam) * render.CHANNEL_MAX + (1.0 - alpha) * background
    return np.clip(np.rint(colour), 0, render.CHANNEL_MAX).astype(np.uint8)


# ---------------------------------------------------------------------------------------
# The cache
# ---------------------------------------------------------------------------------------


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(HASH_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def cache_key(entry: ScanEntry, config: SamplingConfig) -> str:
    """SHA-256 (hex) of the cache format, the mesh and params file bytes and the cache config."""
    doc = dict(
        format_version=CACHE_FORMAT_VERSION,
        mesh=_file_digest(entry.mesh_path),
        mesh_ext=entry.mesh_path.suffix.lower(),
        params=_file_digest(entry.params_path),
        config=config.cache_fields(),
    )
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def cache_path(data_dir: Path | str, scan_id: str, cache_dir: Path | str | None = None) -> Path:
    """Where the cache of one scan lives: ``DATA/cache/<id>.npz`` unless cache_dir is given."""
    base = Path(data_dir) / CACHE_DIRNAME if cache_dir is None else Path(cache_dir)
    return base / f"{scan_id}.npz"


def read_cache_key(path: Path | str) -> str | None:
    """The key stored in a cache file; None when the file is missing, unreadable or not a cache."""
    try:
        with np.load(path, allow_pickle=False) as data:
            if int(data["format_version"]) != CACHE_FORMAT_VERSION:
                return None
            return str(data["key"])
    except Exception:  # missing, truncated, foreign: all mean "recompute"
        return None


def cache_is_current(path: Path | str, key: str) -> bool:
    return read_cache_key(path) == key


def _seed_from_key(key: str) -> int:
    return int.from_bytes(bytes.fromhex(key)[:SEED_BYTES], "little")


def compute_scan_cache(mesh_path: Path | str, config: SamplingConfig, key: str) -> dict[str, np.ndarray]:
    """Sample one scan: the arrays of its cache entry (see the module docstring).

    Random draws are seeded from ``key``. Raises :class:`ScanMeshError` for an unusable mesh.
    """
    from gdna_cli.geometry import INSIDE_WINDING, winding_numbers
    from gdna_cli.render import view_yaws

    vertices, faces = load_scan_mesh(mesh_path)
    rng = np.random.default_rng(_seed_from_key(key))
    cross = _face_cross(vertices, faces)
    vnormals = _vertex_normals(faces, cross, len(vertices))
    n_near, n_uniform, n_surface = config.cached_near, config.cached_uniform, config.cached_surface

    # One area-uniform draw: the first n_near rows seed the near-surface points, the rest are
    # the surface samples with normals.
    points, face, bary = sample_surface(vertices, faces, n_near + n_surface, rng, face_cross=cross)
    near = points[:n_near] + rng.normal(0.0, config.near_sigma, (n_near, 3))
    surface_normals = _surface_normals(faces, cross, vnormals, face[n_near:], bary[n_near:])
    lo = vertices.min(axis=0) - config.uniform_padding
    hi = vertices.max(axis=0) + config.uniform_padding
    uniform = rng.uniform(lo, hi, (n_uniform, 3))
    # One winding-number query for both sets (the hierarchy is built once).
    occupancy = winding_numbers(vertices, faces, np.concatenate([near, uniform])) > INSIDE_WINDING

    yaws = view_yaws(config.views) if config.views else []
    maps, center, half = render_normal_maps(vertices, faces, vnormals, yaws, config.view_size, config.view_margin)
    f32 = np.float32
    return dict(
        format_version=np.int64(CACHE_FORMAT_VERSION),
        key=np.str_(key),
        near_points=near.astype(f32),
        near_occupancy=occupancy[:n_near].astype(f32),
        uniform_points=uniform.astype(f32),
        uniform_occupancy=occupancy[n_near:].astype(f32),
        uniform_box=np.stack([lo, hi]).astype(f32),
        surface_points=points[n_near:].astype(f32),
        surface_normals=surface_normals.astype(f32),
        normal_maps=maps,
        view_yaws_deg=np.asarray(yaws, dtype=f32),
        view_center=np.asarray(center, dtype=f32),
        view_half_extent=f32(half),
        num_vertices=np.int64(len(vertices)),
        num_faces=np.int64(len(faces)),
    )


def write_scan_cache(path: Path | str, arrays: dict[str, np.ndarray]) -> Path:
    """Write a cache entry atomically (temp file + rename; no partial file even on Ctrl-C)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_npz_deterministic(path, arrays)


# ---------------------------------------------------------------------------------------
# Preparing a dataset (in parallel)
# ---------------------------------------------------------------------------------------


@dataclasses.dataclass
class PrepareSummary:
    """The outcome of :func:`prepare_dataset`: usable entries and what happened to each cache."""

    entries: list[ScanEntry]
    cache_paths: dict[str, Path]
    computed: list[str]
    reused: list[str]
    skipped: list[SkippedScan]
    seconds: float

    def summary(self) -> str:
        line = f"cached {len(self.computed)} scans, reused {len(self.reused)}"
        if self.skipped:
            line += f", skipped {len(self.skipped)}"
        return line + f" ({self.seconds:.1f} s)"


@dataclasses.dataclass(frozen=True)
class _CacheTask:
    scan_id: str
    mesh_path: str
    cache_path: str
    key: str
    config: SamplingConfig


def _run_cache_task(task: _CacheTask) -> tuple[str, float, str | None]:
    """Compute and write one entry; returns (id, seconds, skip reason or None). Runs in workers."""
    start = time.perf_counter()
    try:
        arrays = compute_scan_cache(task.mesh_path, task.config, task.key)
    except ScanMeshError as exc:
        return task.scan_id, time.perf_counter() - start, _one_line(exc)
    write_scan_cache(task.cache_path, arrays)
    return task.scan_id, time.perf_counter() - start, None


def default_workers() -> int:
    """Cache workers by default: one per CPU core."""
    return max(1, os.cpu_count() or 1)


def _init_worker(rasteriser_threads: int) -> None:
    """Runs first in every caching worker: share the cores between the workers' rasterisers
    (measured: ~10-25% faster than every worker's llvmpipe using all cores), unless set."""
    os.environ.setdefault(LLVMPIPE_THREADS_ENV, str(rasteriser_threads))


def prepare_dataset(
    data_dir: Path | str,
    config: SamplingConfig | None = None,
    *,
    workers: int | None = None,
    split: str | None = None,
    cache_dir: Path | str | None = None,
    progress: bool = True,
) -> PrepareSummary:
    """Cache every usable scan of a dataset folder (of one split if given), computing only
    missing or stale entries, with a progress bar.

    workers: processes for computing entries (spawned, each with its own OpenGL context);
    1 computes in this process. Raises :class:`GdnaError` when no scan is usable.
    """
    config = config or SamplingConfig()
    entries = list_scans(data_dir, split=split, check_meshes=False)
    return _prepare_entries(Path(data_dir), entries, config, workers, cache_dir, progress)


def _prepare_entries(
    data_dir: Path,
    entries: list[ScanEntry],
    config: SamplingConfig,
    workers: int | None,
    cache_dir: Path | str | None,
    progress: bool,
) -> PrepareSummary:
    start = time.perf_counter()
    paths = {e.id: cache_path(data_dir, e.id, cache_dir) for e in entries}
    tasks, reused = [], []
    for e in entries:
        key = cache_key(e, config)
        if cache_is_current(paths[e.id], key):
            reused.append(e.id)
        else:
            tasks.append(_CacheTask(e.id, str(e.mesh_path), str(paths[e.id]), key, config))
    if tasks:
        _check_cache_dir(paths[tasks[0].scan_id].parent)
        if config.views:
            from gdna_cli.render import select_platform

            try:
                select_platform()  # probe once here; spawned workers inherit PYOPENGL_PLATFORM
            except GdnaError as exc:
                raise GdnaError(f"{exc}; or cache without normal maps (sampling views = 0)") from None
    results = _run_tasks(tasks, workers or default_workers(), progress)
    skipped = [SkippedScan(i, reason) for i, _, reason in results if reason is not None]
    for skip in skipped:
        logger.warning("skipped scan %s: %s", skip.id, skip.reason)
    bad = {s.id for s in skipped}
    if len(bad) == len(entries):
        raise GdnaError(f"{data_dir}: no usable scans ({len(bad)} skipped)")
    summary = PrepareSummary(
        entries=[e for e in entries if e.id not in bad],
        cache_paths={i: p for i, p in paths.items() if i not in bad},
        computed=[i for i, _, reason in results if reason is None],
        reused=reused,
        skipped=skipped,
        seconds=time.perf_counter() - start,
    )
    logger.info(summary.summary())
    return summary


def _check_cache_dir(folder: Path) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise GdnaError(f"{folder}: cannot create the cache folder ({exc.strerror})") from None
    if not os.access(folder, os.W_OK):
        raise GdnaError(f"{folder}: the cache folder is not writable")


def _run_tasks(tasks: list[_CacheTask], workers: int, progress: bool) -> list[tuple[str, float, str | None]]:
    """Run cache tasks inline (1 worker) or in spawned processes, with a rich progress bar."""
    if not tasks:
        return []
    workers = max(1, min(workers, len(tasks)))
    with _progress_bar(progress) as bar:
        job = bar.add_task("caching scans", total=len(tasks))
        if workers == 1:
            results = []
            for task in tasks:
                results.append(_run_cache_task(task))
                bar.advance(job)
            return results
        return _run_pool(tasks, workers, bar, job)


def _run_pool(tasks: list[_CacheTask], workers: int, bar: Any, job: Any) -> list[tuple[str, float, str | None]]:
    # Spawned (not forked) workers: OpenGL contexts and llvmpipe threads do not survive fork.
    # Callers' scripts need the usual `if __name__ == "__main__":` guard of spawned processes.
    context = multiprocessing.get_context("spawn")
    threads = max(1, (os.cpu_count() or 1) // workers)
    pool = concurrent.futures.ProcessPoolExecutor(
        max_workers=workers, mp_context=context, initializer=_init_worker, initargs=(threads,)
    )
    results = []
    try:
        futures = [pool.submit(_run_cache_task, t) for t in tasks]
        for future in concurrent.futures.as_completed(futures):
            results.append(future.result())
            bar.advance(job)
    except concurrent.futures.process.BrokenProcessPool:
        raise GdnaError("a scan-caching worker process died; rerun with one worker") from None
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    order = {t.scan_id: i for i, t in enumerate(tasks)}
    return sorted(results, key=lambda r: order[r[0]])


def _progress_bar(enabled: bool) -> Any:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    return Progress(
        TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
        TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn(),
        console=Console(stderr=True), disable=not enabled,
    )


# ---------------------------------------------------------------------------------------
# Lazy access to cache members
# ---------------------------------------------------------------------------------------


# .npy header readers by format version (numpy's public API).
_NPY_HEADER_READERS = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}


def _npz_views(path: Path) -> dict[str, np.ndarray]:
    """Read-only arrays over one memory map of an uncompressed .npz (zero-copy random access).

    One map (one file descriptor) per file; compressed members or unknown .npy versions are
    read into memory instead. Keys are member names without ``.npy``.
    """
    out: dict[str, np.ndarray] = {}
    with zipfile.ZipFile(path) as zf, open(path, "rb") as fh:
        mapped = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        for info in zf.infolist():
            name = info.filename.removesuffix(".npy")
            offset = _stored_member_offset(fh, info)
            if offset is not None:
                fh.seek(offset)
                version = np.lib.format.read_magic(fh)
                if version in _NPY_HEADER_READERS:
                    shape, fortran, dtype = _NPY_HEADER_READERS[version](fh)
                    if dtype.hasobject:
                        raise ValueError(f"{path}: object arrays are not allowed")
                    out[name] = np.ndarray(shape, dtype, buffer=mapped, offset=fh.tell(), order="F" if fortran else "C")
                    continue
            with zf.open(info) as member:
                out[name] = np.lib.format.read_array(member, allow_pickle=False)
    return out


def _stored_member_offset(fh: Any, info: zipfile.ZipInfo) -> int | None:
    """File offset of an uncompressed member's bytes (after its local header); None if compressed."""
    if info.compress_type != zipfile.ZIP_STORED:
        return None
    fh.seek(info.header_offset)
    header = fh.read(ZIP_LOCAL_HEADER_SIZE)
    if header[:4] != ZIP_LOCAL_HEADER_SIGNATURE:
        raise ValueError("bad zip member header")
    name_len = int.from_bytes(header[ZIP_NAME_LEN_OFFSET:ZIP_NAME_LEN_OFFSET + 2], "little")
    extra_len = int.from_bytes(header[ZIP_EXTRA_LEN_OFFSET:ZIP_EXTRA_LEN_OFFSET + 2], "little")
    return info.header_offset + ZIP_LOCAL_HEADER_SIZE + name_len + extra_len


# ---------------------------------------------------------------------------------------
# The training dataset
# ---------------------------------------------------------------------------------------


class ScanDataset(torch.utils.data.Dataset):
    """Per-step random subsamples of the cached scans of one split.

    Item ``i`` (``len = num_scans * repeats``) is scan ``i % num_scans``; its random draws come
    from ``np.random.default_rng([seed, epoch, i])`` only. A sample is a dict of tensors:

    - ``points`` (P, 3) float32, P = near_per_step + uniform_per_step (near first), posed space;
    - ``occupancy`` (P,) float32, 1 inside;
    - ``betas`` (6,), ``rotvec`` (J, 3), ``transl`` (3,): the scan's body params;
    - ``bone_transforms`` (J, 4, 4): rest -> posed, for the rest joints of the scan's betas;
    - ``rest_joints`` (J, 3); ``index`` () int64: the scan's index (row of the latent table);
    - with ``include_normals`` (fine stage): ``surface_points`` / ``surface_normals``
      (surface_per_step, 3), one ``normal_map`` (S, S, 3) uint8, its ``view_yaw_deg`` (),
      ``view_index`` () int64, and the framing ``view_center`` (3,), ``view_half_extent`` ().

    prepare: compute missing or stale caches first (else raise :class:`GdnaError` for them).
    Under DDP, prepare on one rank before the others build their datasets.
    """

    def __init__(
        self,
        data_dir: Path | str,
        split: str | None = DEFAULT_SPLIT,
        config: SamplingConfig | None = None,
        *,
        seed: int = 0,
        include_normals: bool = False,
        repeats: int = 1,
        body: Any = None,
        prepare: bool = True,
        workers: int | None = None,
        cache_dir: Path | str | None = None,
        progress: bool = True,
    ):
        self.data_dir = Path(data_dir)
        self.config = config or SamplingConfig()
        self.seed = int(seed)
        self.epoch = 0
        self.include_normals = include_normals
        self.repeats = int(repeats)
        if self.repeats < 1:
            raise GdnaError(f"repeats must be >= 1, got {repeats}")
        if self.seed < 0:
            raise GdnaError(f"seed must be >= 0, got {seed}")
        if include_normals and self.config.views < 1:
            raise GdnaError("the fine stage needs normal maps: sampling config views must be >= 1")
        entries = list_scans(self.data_dir, split=split, check_meshes=False)
        if prepare:
            prepared = _prepare_entries(self.data_dir, entries, self.config, workers, cache_dir, progress)
            self.entries, self.cache_paths = prepared.entries, prepared.cache_paths
        else:
            self.entries, self.cache_paths = entries, self._existing_caches(entries, cache_dir)
        self._load_params(body)
        self._open: collections.OrderedDict[int, dict[str, np.ndarray]] = collections.OrderedDict()

    def _existing_caches(self, entries: list[ScanEntry], cache_dir: Path | str | None) -> dict[str, Path]:
        paths = {e.id: cache_path(self.data_dir, e.id, cache_dir) for e in entries}
        stale = [e.id for e in entries if not cache_is_current(paths[e.id], cache_key(e, self.config))]
        if stale:
            raise GdnaError(f"{self.data_dir}: {len(stale)} scans have no up-to-date cache (first: {stale[0]}); "
                            "prepare the dataset first")
        return paths

    def _load_params(self, body: Any) -> None:
        """Stack the body params and precompute rest joints and bone transforms, batched."""
        if body is None:
            from gdna_cli.body import load_body_model

            body = load_body_model()
        self.betas = torch.from_numpy(np.stack([e.params.betas for e in self.entries]))
        self.rotvec = torch.from_numpy(np.stack([e.params.rotvec for e in self.entries]))
        self.transl = torch.from_numpy(np.stack([e.params.transl for e in self.entries]))
        joints, transforms = [], []
        with torch.no_grad():
            for start in range(0, len(self.entries), BODY_BATCH):
                rows = slice(start, start + BODY_BATCH)
                rest = body.rest(self.betas[rows].to(body.device)).joints
                transforms.append(body.bone_transforms(rest, self.rotvec[rows].to(body.device),
                                                       self.transl[rows].to(body.device)).cpu())
                joints.append(rest.cpu())
        self.rest_joints = torch.cat(joints)  # (N, J, 3)
        self.bone_transforms = torch.cat(transforms)  # (N, J, 4, 4)

    # -- sizes and epochs ----------------------------------------------------------------
    @property
    def num_scans(self) -> int:
        return len(self.entries)

    @property
    def ids(self) -> list[str]:
        return [e.id for e in self.entries]

    def __len__(self) -> int:
        return self.num_scans * self.repeats

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch whose random draws the next iteration uses (epoch >= 0)."""
        if int(epoch) < 0:
            raise ValueError(f"epoch must be >= 0, got {epoch}")
        self.epoch = int(epoch)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_open"] = collections.OrderedDict()  # memory maps are reopened in each worker process
        return state

    # -- sampling ------------------------------------------------------------------------
    def _arrays(self, scan: int) -> dict[str, np.ndarray]:
        """The cache arrays of one scan, memory-mapped; at most MAX_OPEN_CACHES files stay open."""
        arrays = self._open.pop(scan, None)
        if arrays is None:
            arrays = _npz_views(self.cache_paths[self.entries[scan].id])
        self._open[scan] = arrays
        while len(self._open) > MAX_OPEN_CACHES:
            self._open.popitem(last=False)
        return arrays

    def sample_rng(self, index: int) -> np.random.Generator:
        """The generator of item ``index`` in the current epoch."""
        return np.random.default_rng([self.seed, self.epoch, int(index)])

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        if not 0 <= index < len(self):
            raise IndexError(index)
        scan = index % self.num_scans
        rng = self.sample_rng(index)
        arrays = self._arrays(scan)
        cfg = self.config
        near = _pick(rng, len(arrays["near_points"]), cfg.near_per_step)
        uniform = _pick(rng, len(arrays["uniform_points"]), cfg.uniform_per_step)
        points = np.concatenate([arrays["near_points"][near], arrays["uniform_points"][uniform]])
        occupancy = np.concatenate([arrays["near_occupancy"][near], arrays["uniform_occupancy"][uniform]])
        sample = dict(
            points=torch.from_numpy(points),
            occupancy=torch.from_numpy(occupancy),
            betas=self.betas[scan].clone(),
            rotvec=self.rotvec[scan].clone(),
            transl=self.transl[scan].clone(),
            bone_transforms=self.bone_transforms[scan].clone(),
            rest_joints=self.rest_joints[scan].clone(),
            index=torch.tensor(scan, dtype=torch.int64),
        )
        if self.include_normals:
            sample.update(self._normal_sample(arrays, rng))
        return sample

    def _normal_sample(self, arrays: dict[str, np.ndarray], rng: np.random.Generator) -> dict[str, torch.Tensor]:
        rows = _pick(rng, len(arrays["surface_points"]), self.config.surface_per_step)
        view = int(rng.integers(len(arrays["view_yaws_deg"])))
        return dict(
            surface_points=torch.from_numpy(np.ascontiguousarray(arrays["surface_points"][rows])),
            surface_normals=torch.from_numpy(np.ascontiguousarray(arrays["surface_normals"][rows])),
            normal_map=torch.from_numpy(np.array(arrays["normal_maps"][view])),
            view_yaw_deg=torch.tensor(float(arrays["view_yaws_deg"][view])),
            view_index=torch.tensor(view, dtype=torch.int64),
            view_center=torch.from_numpy(np.array(arrays["view_center"])),
            view_half_extent=torch.tensor(float(arrays["view_half_extent"])),
        )


def _pick(rng: np.random.Generator, available: int, count: int) -> np.ndarray:
    """Sorted random row indices (count,): without replacement when enough rows exist.

    Sorted rows read a memory-mapped array front to back.
    """
    if count <= available:
        rows = rng.choice(available, size=count, replace=False)
    else:
        rows = rng.integers(available, size=count)
    return np.sort(rows)


# ---------------------------------------------------------------------------------------
# Loaders
# ---------------------------------------------------------------------------------------


def make_loader(
    dataset: ScanDataset,
    batch_size: int,
    shuffle: bool = True,
    seed: int = 0,
    num_workers: int = 0,
    distributed: bool = False,
    drop_last: bool = False,
) -> torch.utils.data.DataLoader:
    """A DataLoader whose batches depend only on (seed, epoch), never on workers or ranks.

    The order comes from a DistributedSampler (one replica unless ``distributed``: then the
    process group's world size and rank), seeded with ``seed``; call :func:`set_loader_epoch`
    before each epoch. Workers are not persistent, so every epoch's workers see the epoch.
    """
    if distributed:
        sampler = torch.utils.data.DistributedSampler(dataset, shuffle=shuffle, seed=seed, drop_last=drop_last)
    else:
        sampler = torch.utils.data.DistributedSampler(
            dataset, num_replicas=1, rank=0, shuffle=shuffle, seed=seed, drop_last=drop_last
        )
    return torch.utils.data.DataLoader(
        dataset, batch_size=batch_size, sampler=sampler, num_workers=num_workers,
        drop_last=drop_last, persistent_workers=False,
    )


def set_loader_epoch(loader: torch.utils.data.DataLoader, epoch: int) -> None:
    """Set the epoch of a loader's sampler (order) and dataset (random draws)."""
    sampler = loader.sampler
    if hasattr(sampler, "set_epoch"):
        sampler.set_epoch(epoch)
    if hasattr(loader.dataset, "set_epoch"):
        loader.dataset.set_epoch(epoch)

