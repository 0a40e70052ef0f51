"""Per-scan sample caches: surface sampling, cache keys and files, and preparing a dataset.

Cache (one uncompressed ``.npz`` per scan, ``DATA/cache/<id>.npz`` unless another cache folder
is given, written atomically, everything in the scan's posed space, float32 unless noted)::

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

Entries are computed in spawned worker processes with a progress bar
(:func:`prepare_dataset`), and read back through memory maps (:func:`npz_views`).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import hashlib
import json
import logging
import mmap
import multiprocessing
import os
import time
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from gdna_cli.config import SamplingConfig
from gdna_cli.data.scans import ScanEntry, ScanMeshError, SkippedScan, list_scans, load_scan_mesh, one_line
from gdna_cli.errors import GdnaError
from gdna_cli.fileio import ensure_output_dir, file_sha256
from gdna_cli.formats.params import write_npz_deterministic
from gdna_cli.geometry import face_cross_products, sample_surface, vertex_normals
from gdna_cli.progress import advance, progress_bar

__all__ = [
    "SamplingConfig",
    "PrepareSummary",
    "cache_key",
    "cache_path",
    "cache_is_current",
    "compute_scan_cache",
    "write_scan_cache",
    "read_cache_key",
    "prepare_dataset",
    "npz_views",
]

logger = logging.getLogger(__name__)

# ---------------------------------------------------------------------------------------
# Constants
# ---------------------------------------------------------------------------------------

# The cache folder inside the dataset folder (DATA/cache/<id>.npz).
CACHE_DIRNAME = "cache"
# Bump when the cache contents or their computation change: every entry is then recomputed.
CACHE_FORMAT_VERSION = 1
# Bytes of the key digest used to seed an entry's random draws (128 bits).
SEED_BYTES = 16
# Mesa llvmpipe's rasteriser thread count; each caching worker gets its share of the cores.
LLVMPIPE_THREADS_ENV = "LP_NUM_THREADS"
# Size in bytes of a zip local file header before its name and extra field (PKWARE APPNOTE 4.3.7).
ZIP_LOCAL_HEADER_SIZE = 30
ZIP_LOCAL_HEADER_SIGNATURE = b"PK\x03\x04"
# Offsets of the name and extra-field lengths (little-endian uint16) in that header.
ZIP_NAME_LEN_OFFSET = 26
ZIP_EXTRA_LEN_OFFSET = 28


# ---------------------------------------------------------------------------------------
# Sampling
# ---------------------------------------------------------------------------------------


def _unit(vectors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalise rows (N, 3); returns (unit rows, bool mask of rows that had a length)."""
    norm = np.linalg.norm(vectors, axis=-1, keepdims=True)
    ok = norm[..., 0] > 0
    return np.divide(vectors, norm, out=np.zeros_like(vectors), where=norm > 0), ok


def _surface_normals(
    faces: np.ndarray, face_cross: np.ndarray, vnormals: np.ndarray, face: np.ndarray, bary: np.ndarray
) -> np.ndarray:
    """Smooth unit normals (N, 3) at surface samples; the face normal where the smooth one vanishes."""
    smooth, ok = _unit(np.einsum("nk,nkd->nd", bary, vnormals[faces[face]]))
    flat, _ = _unit(face_cross[face])
    return np.where(ok[:, None], smooth, flat)


# ---------------------------------------------------------------------------------------
# The cache
# ---------------------------------------------------------------------------------------


def cache_key(entry: ScanEntry, config: SamplingConfig) -> str:
    """SHA-256 (hex) of the cache format, the mesh and params file bytes and the cache config."""
    doc = dict(
        format_version=CACHE_FORMAT_VERSION,
        mesh=file_sha256(entry.mesh_path),
        mesh_ext=entry.mesh_path.suffix.lower(),
        params=file_sha256(entry.params_path),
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
    from gdna_cli.render import render_normal_maps, view_yaws

    vertices, faces = load_scan_mesh(mesh_path)
    rng = np.random.default_rng(_seed_from_key(key))
    cross = face_cross_products(vertices, faces)
    vnormals = vertex_normals(vertices, faces, face_cross=cross)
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
        return task.scan_id, time.perf_counter() - start, one_line(exc)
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
        ensure_output_dir(paths[tasks[0].scan_id].parent, "the cache folder")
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


def _run_tasks(tasks: list[_CacheTask], workers: int, progress: bool) -> list[tuple[str, float, str | None]]:
    """Run cache tasks inline (1 worker) or in spawned processes, with a progress bar."""
    if not tasks:
        return []
    workers = max(1, min(workers, len(tasks)))
    with progress_bar(progress, transient=False) as bar:
        job = bar.add_task("caching scans", total=len(tasks)) if bar is not None else None
        if workers == 1:
            results = []
            for task in tasks:
                results.append(_run_cache_task(task))
                advance(bar, job)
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
            advance(bar, job)
    except concurrent.futures.process.BrokenProcessPool:
        raise GdnaError("a scan-caching worker process died; rerun with one worker") from None
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    order = {t.scan_id: i for i, t in enumerate(tasks)}
    return sorted(results, key=lambda r: order[r[0]])


# ---------------------------------------------------------------------------------------
# Lazy access to cache members
# ---------------------------------------------------------------------------------------


# .npy header readers by format version (numpy's public API).
_NPY_HEADER_READERS = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}


def npz_views(path: Path) -> dict[str, np.ndarray]:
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
