"""Reading a raw scan as a user has it, and the guesses made from its shape alone.

A scan is a mesh (ply, obj, glb, off, stl) or a point cloud (ply without faces, xyz) in any
units, up axis and facing. From it we keep surface samples (area-weighted on meshes), drop
stray points, and infer the units from the extent and candidate up axes from the principal
axes. All functions here are pure numpy except :func:`load_scan` (file reading).
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np

from gdna_cli.errors import GdnaError
from gdna_cli.fit.config import AXES, UNITS, RegistrationConfig
from gdna_cli.geometry import sample_surface

SCAN_EXTENSIONS = ("ply", "obj", "glb", "gltf", "off", "stl", "xyz")


class ScanError(GdnaError):
    """A scan file that cannot be registered (one line, naming the file)."""


@dataclasses.dataclass
class RawScan:
    """A scan in its file's own frame and units. vertices: (V, 3) float64; faces: (F, 3) int64 or None."""

    path: Path
    vertices: np.ndarray
    faces: np.ndarray | None
    notices: list[str] = dataclasses.field(default_factory=list)


def load_scan(path: Path | str, config: RegistrationConfig = RegistrationConfig()) -> RawScan:
    """Read a mesh or point cloud and check it; :class:`ScanError` with one line on bad input."""
    path = Path(path)
    if path.is_dir():
        raise ScanError(f"{path}: is a folder, expected a scan file")
    if not path.is_file():
        raise ScanError(f"{path}: no such scan file")
    ext = path.suffix.lower().lstrip(".")
    if ext not in SCAN_EXTENSIONS:
        raise ScanError(f"{path}: unsupported scan format .{ext} (use {', '.join(SCAN_EXTENSIONS)})")
    if path.stat().st_size == 0:
        raise ScanError(f"{path}: the file is empty")
    vertices, faces = _read_xyz(path) if ext == "xyz" else _read_trimesh(path)
    return _checked(RawScan(path, vertices, faces), config)


def scan_from_arrays(vertices, faces=None, config: RegistrationConfig = RegistrationConfig(), name: str = "scan") -> RawScan:
    """A scan held in memory: vertices (V, 3) and optional triangles (F, 3) (None or empty: a point cloud).

    Checked as :func:`load_scan` checks a file; ``name`` stands for the file name in messages.
    """
    v = np.asarray(vertices, np.float64)
    f = None if faces is None or len(faces) == 0 else np.asarray(faces, np.int64)
    return _checked(RawScan(Path(name), v, f), config)


def _checked(scan: RawScan, config: RegistrationConfig) -> RawScan:
    """Check a scan, and keep a random ``config.max_faces`` of its faces when it has more (with a notice).

    Vertices absurdly far from the rest (``config.far_outlier_factor``) are dropped first, with a notice.
    """
    scan = drop_far_vertices(scan, config.far_outlier_factor)
    check_scan(scan, config)
    faces = scan.faces
    if faces is not None and len(faces) > config.max_faces:
        keep = np.random.default_rng(config.seed).choice(len(faces), config.max_faces, replace=False)
        scan.faces = faces[np.sort(keep)]
        scan.notices.append(f"{scan.path.name}: {len(faces):,} faces; using a random {config.max_faces:,} of them")
    return scan


def _read_xyz(path: Path) -> tuple[np.ndarray, None]:
    try:
        data = np.loadtxt(path, dtype=np.float64, ndmin=2, comments="#")
    except Exception as exc:  # noqa: BLE001 - any parse failure of a user's file
        raise ScanError(f"{path}: not a readable point cloud ({type(exc).__name__})") from None
    if data.shape[1] < 3:
        raise ScanError(f"{path}: expected at least 3 columns (x y z) per line, got {data.shape[1]}")
    return data[:, :3], None


def _read_trimesh(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    import trimesh

    try:
        loaded = trimesh.load(path, process=False)
    except Exception as exc:  # noqa: BLE001 - trimesh raises many types for unreadable files
        raise ScanError(f"{path}: not a readable mesh or point cloud ({type(exc).__name__})") from None
    if isinstance(loaded, trimesh.Scene):
        geoms = list(loaded.dump()) if loaded.geometry else []
        meshes = [g for g in geoms if isinstance(g, trimesh.Trimesh) and len(g.faces)]
        if meshes:
            loaded = trimesh.util.concatenate(meshes)
        elif geoms:
            loaded = trimesh.PointCloud(np.concatenate([np.asarray(g.vertices) for g in geoms]))
        else:
            raise ScanError(f"{path}: no geometry in this file")
    if isinstance(loaded, trimesh.Trimesh):
        faces = np.asarray(loaded.faces, np.int64)
        return np.asarray(loaded.vertices, np.float64), faces if len(faces) else None
    if isinstance(loaded, trimesh.PointCloud):
        return np.asarray(loaded.vertices, np.float64), None
    raise ScanError(f"{path}: not a mesh or point cloud ({type(loaded).__name__})")


def drop_far_vertices(scan: RawScan, factor: float) -> RawScan:
    """The scan without vertices farther than ``factor`` x the median distance from the median point.

    Faces touching a dropped vertex go with it; the other faces are re-indexed. Non-finite or empty
    scans are left to :func:`check_scan`.
    """
    v, f = scan.vertices, scan.faces
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0 or not np.isfinite(v).all():
        return scan
    if f is not None and (f.ndim != 2 or f.shape[1] != 3 or len(f) == 0 or f.min() < 0 or f.max() >= len(v)):
        return scan
    dist = np.linalg.norm(v - np.median(v, 0), axis=1)
    scale = np.median(dist)
    far = dist > factor * scale if scale > 0 else np.zeros(len(v), bool)
    if not far.any() or far.all():
        return scan
    keep = np.flatnonzero(~far)
    faces = scan.faces
    if faces is not None:
        remap = np.full(len(v), -1, np.int64)
        remap[keep] = np.arange(len(keep))
        faces = remap[faces[(~far[faces]).all(1)]]
        faces = faces if len(faces) else None
    n = int(far.sum())
    notice = (f"{scan.path.name}: dropped {n} vertex{'es' * (n > 1)} far from the rest "
              f"(up to {dist.max():.3g} from the median point, {factor:g} x the median distance)")
    return dataclasses.replace(scan, vertices=v[keep], faces=faces, notices=[*scan.notices, notice])


def check_scan(scan: RawScan, config: RegistrationConfig) -> None:
    """Refuse NaN, too few points, bad face indices, and lines or planes (one line each)."""
    v, f, name = scan.vertices, scan.faces, scan.path
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise ScanError(f"{name}: no points in this file")
    if not np.isfinite(v).all():
        raise ScanError(f"{name}: the scan has NaN or infinite coordinates")
    if f is not None and (f.ndim != 2 or f.shape[1] != 3 or f.min() < 0 or f.max() >= len(v)):
        raise ScanError(f"{name}: faces index points that do not exist")
    used = v if f is None else v[np.unique(f)]
    if len(used) < config.min_points:
        raise ScanError(f"{name}: only {len(used)} points; a scan needs at least {config.min_points}")
    sv = principal_extents(used)
    if sv[1] < config.degenerate_ratio * sv[0]:
        raise ScanError(f"{name}: degenerate scan: all points lie on a line")
    if sv[2] < config.degenerate_ratio * sv[0]:
        raise ScanError(f"{name}: degenerate scan: all points lie on a plane")


def principal_extents(points: np.ndarray) -> np.ndarray:
    """(3,) standard deviations along the principal axes, largest first. points: (N, 3)."""
    centred = points - points.mean(0)
    return np.sqrt(np.maximum(np.linalg.eigvalsh(centred.T @ centred / len(points))[::-1], 0.0))


def surface_samples(scan: RawScan, count: int, rng: np.random.Generator) -> np.ndarray:
    """(count, 3) points: area-weighted on the faces of a mesh, a random subset of a point cloud."""
    if scan.faces is None:
        pts = scan.vertices
        return pts[rng.choice(len(pts), count, replace=len(pts) < count)]
    try:
        return sample_surface(scan.vertices, scan.faces, count, rng)[0]
    except ValueError:
        raise ScanError(f"{scan.path}: the mesh has zero surface area") from None


def inlier_mask(points: np.ndarray, neighbours: int, factor: float) -> np.ndarray:
    """(N,) bool: points whose k-th neighbour is within factor x the median k-th-neighbour distance."""
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(points).query(points, k=neighbours + 1, workers=1)
    kth = dist[:, -1]
    return kth <= factor * max(np.median(kth), np.finfo(float).tiny)


def principal_axes(points: np.ndarray) -> np.ndarray:
    """(3, 3) rows: unit principal directions, largest spread first (right-handed). points: (N, 3)."""
    centred = points - points.mean(0)
    _, vecs = np.linalg.eigh(centred.T @ centred)
    axes = vecs[:, ::-1].T.copy()
    axes[2] = np.cross(axes[0], axes[1])
    return axes


def robust_extent(points: np.ndarray, axis: np.ndarray, quantile: float) -> float:
    """Extent of points (N, 3) along a unit axis (3,) between the quantile and 1 - quantile."""
    proj = points @ axis
    lo, hi = np.quantile(proj, [quantile, 1.0 - quantile])
    return float(hi - lo)


def infer_units(height: float, config: RegistrationConfig) -> tuple[str, float]:
    """(unit name, metres per unit) for a person's extent in scan units; ("free", guess) when none fits.

    Among the units that make the person 0.5-2.5 m tall, the one nearest 1.7 m (log scale).
    With no fitting unit the scale that makes the extent 1.7 m is the start of a fitted free scale.
    """
    fits = [(abs(np.log(height * s / config.typical_height_m)), name, s) for name, s in UNITS.items()
            if config.min_height_m <= height * s <= config.max_height_m]
    if fits:
        _, name, s = min(fits)
        return name, s
    return "free", config.typical_height_m / height


def axis_vector(axis: str) -> np.ndarray:
    """'x', '-y', ... -> (3,) unit vector."""
    if axis not in AXES:
        raise GdnaError(f"axis {axis!r}: choose one of {', '.join(AXES)}")
    v = np.zeros(3)
    v["xyz".index(axis[-1])] = -1.0 if axis.startswith("-") else 1.0
    return v


def nearest_axis(direction: np.ndarray) -> str:
    """The signed coordinate axis closest to a direction (3,): 'x', '-z', ..."""
    i = int(np.argmax(np.abs(direction)))
    return ("-" if direction[i] < 0 else "") + "xyz"[i]


def notice(message: str) -> None:
    print(f"gdna fit: {message}", file=sys.stderr)
