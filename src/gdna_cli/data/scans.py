"""The dataset folder contract: which scans a dataset folder holds, and their meshes.

Dataset folder (``DATA``)::

    DATA/scans/<id>.<ply|obj|glb|off|stl>   posed scan mesh, metres, Z up (glTF files: Y up,
                                            converted on load), possibly open, several components
    DATA/scans/<id>.npz                     body params (gdna_cli.formats.params: rig, betas, rotvec, transl)
    DATA/dataset.json                       optional: {"format_version": 1, "ids": [...],
                                            "subjects": {id: subject}, "splits": {"train": [...], ...}}
    DATA/gt/<id>.npz                        evaluation only: never read here
    DATA/cache/<id>.npz                     the per-scan sample cache (:mod:`gdna_cli.data.cache`)

Without ``dataset.json`` every scan file with a params file is one id, its own subject, in
``train``. Broken entries (missing or malformed params, wrong rig, unreadable mesh, NaN
vertices, no faces) are skipped with a one-line warning naming the file.

The per-scan sample caches live in :mod:`gdna_cli.data.cache`, the training ``Dataset`` in
:mod:`gdna_cli.data.dataset` and the multi-view normal maps in :mod:`gdna_cli.render`.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from gdna_cli.body import RIG
from gdna_cli.errors import GdnaError
from gdna_cli.formats.params import ScanParams, read_params
from gdna_cli.geometry import face_cross_products

__all__ = [
    "ScanEntry",
    "SkippedScan",
    "ScanSurvey",
    "ScanMeshError",
    "survey_scans",
    "list_scans",
    "load_scan_mesh",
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
DATASET_FILENAME = "dataset.json"
DATASET_FORMAT_VERSION = 1
# The split of every scan when dataset.json names none (the contract's splits: train/val/test).
DEFAULT_SPLIT = "train"
# Anny's cmu_mb rig has 31 bones (the CMU mocap skeleton); tests check it against the body model.
RIG_NUM_BONES = 31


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
        raise GdnaError(f"{data_dir}: no {SCANS_DIRNAME}/ folder (expected {SCANS_DIRNAME}/<id>.ply + <id>.npz; for raw "
                        f"scans, put them in {data_dir / SCANS_DIRNAME}/ and register them with "
                        f"`gdna fit --body-only {data_dir / SCANS_DIRNAME}`)")
    meshes, params_files = _discover_files(scans_dir)
    layout = _read_layout(data_dir, sorted(set(meshes) | set(params_files)))
    entries, skipped = [], []
    for scan_id in layout.ids:
        try:
            entries.append(_resolve_entry(scan_id, scans_dir, meshes, layout, check_meshes, num_bones))
        except GdnaError as exc:
            skipped.append(SkippedScan(scan_id, one_line(exc)))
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
        scans_dir = survey.data_dir / SCANS_DIRNAME
        unregistered = [k.id for k in survey.skipped if not (scans_dir / f"{k.id}.{PARAMS_EXTENSION}").exists()]
        hint = (f"; {len(unregistered)} have no body params: register them with `gdna fit --body-only {scans_dir}`"
                if unregistered else "")
        raise GdnaError(f"{survey.data_dir}: no usable scans{where} ({len(survey.skipped)} skipped{hint})")
    return entries


def _log_survey(survey: ScanSurvey) -> None:
    for skip in survey.skipped:
        logger.warning("skipped scan %s: %s", skip.id, skip.reason)
    (logger.warning if survey.skipped else logger.info)(survey.summary())


def one_line(exc: BaseException) -> str:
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
# Meshes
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
        raise ScanMeshError(f"{path}: unreadable mesh ({type(exc).__name__}: {one_line(exc)[:120]})") from None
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
    if not face_cross_products(vertices, faces).any():
        raise ScanMeshError(f"{path}: the mesh has zero surface area")
