"""Pose files (.npz), the built-in pose library, and BVH motion import/export.

A pose file holds T frames for one rig (format in docs/formats.md):
``rig`` (str), ``bone_names`` (J,), ``rotvec`` float32 (T, J, 3), ``transl`` float32 (T, 3),
``fps`` (float), and optionally ``source`` (str) and ``format_version`` (int).

Wherever a pose is taken, a library name works too: ``walk`` or ``walk.npz`` resolve to the
library file when no such file exists in the working directory.
"""

from __future__ import annotations

import zipfile
from importlib import resources
from pathlib import Path

import numpy as np

from gdna_cli.errors import PoseFormatError
from gdna_cli.fileio import atomic_output
from gdna_cli.formats.npz import open_npz, real_array
from gdna_cli.formats.sequence import PoseSequence, parse_frame_slice

__all__ = ["PoseSequence", "parse_frame_slice"]

POSE_FORMAT_VERSION = 1
REQUIRED_KEYS = ("rig", "bone_names", "rotvec", "transl", "fps")
LIBRARY_PACKAGE = "gdna_cli"
LIBRARY_DIR = ("assets", "poses")
# Angles beyond this (radians) are not rotations anyone meant: more than two full turns.
MAX_ROTVEC_NORM = 4 * np.pi


# --------------------------------------------------------------------------------------
# .npz files
# --------------------------------------------------------------------------------------


def validate_pose(seq: PoseSequence, *, rig: str, bone_names: tuple[str, ...] | None = None, name: str = "pose") -> PoseSequence:
    """Check a pose against a rig; raise :class:`PoseFormatError` with one line naming the problem."""
    if seq.rig != rig:
        raise PoseFormatError(f"{name}: made for rig {seq.rig!r}, but gdna-cli uses rig {rig!r}")
    if bone_names is not None and tuple(seq.bone_names) != tuple(bone_names):
        missing = [b for b in bone_names if b not in seq.bone_names]
        detail = f"missing {', '.join(missing[:5])}" if missing else "bones in a different order"
        raise PoseFormatError(f"{name}: bone_names do not match rig {rig!r} ({detail})")
    j = len(seq.bone_names)
    if seq.rotvec.ndim != 3 or seq.rotvec.shape[1:] != (j, 3):
        raise PoseFormatError(f"{name}: rotvec must have shape (T, {j}, 3), got {seq.rotvec.shape}")
    t = seq.rotvec.shape[0]
    if t == 0:
        raise PoseFormatError(f"{name}: has no frames")
    if seq.transl.shape != (t, 3):
        raise PoseFormatError(f"{name}: transl must have shape ({t}, 3), got {seq.transl.shape}")
    for key, arr in (("rotvec", seq.rotvec), ("transl", seq.transl)):
        if not np.isfinite(arr).all():
            raise PoseFormatError(f"{name}: {key} contains NaN or infinite values")
    if np.linalg.norm(seq.rotvec, axis=-1).max() > MAX_ROTVEC_NORM:
        raise PoseFormatError(f"{name}: rotvec has angles above {MAX_ROTVEC_NORM:.1f} rad; expected radians")
    if not (np.isfinite(seq.fps) and seq.fps > 0):
        raise PoseFormatError(f"{name}: fps must be a positive number, got {seq.fps}")
    return seq


def read_pose_npz(path: Path) -> PoseSequence:
    """Read a pose .npz without pickles. Structural checks only; see :func:`validate_pose`."""
    name = str(path)
    try:
        with open_npz(path, PoseFormatError, "pose .npz") as data:
            missing = [k for k in REQUIRED_KEYS if k not in data.files]
            if missing:
                raise PoseFormatError(f"{name}: not a pose file, missing keys {', '.join(missing)}")
            version = int(data["format_version"]) if "format_version" in data.files else POSE_FORMAT_VERSION
            if version > POSE_FORMAT_VERSION:
                raise PoseFormatError(f"{name}: pose format version {version} is newer than this gdna-cli supports "
                                      f"({POSE_FORMAT_VERSION})")
            rotvec = real_array(data["rotvec"], "rotvec", name, PoseFormatError)
            transl = real_array(data["transl"], "transl", name, PoseFormatError)
            if rotvec.ndim == 2:  # one frame stored without its frame axis
                rotvec = rotvec[None]
            if transl.ndim == 1:
                transl = transl[None]
            return PoseSequence(
                rig=str(data["rig"]),
                bone_names=tuple(str(b) for b in np.atleast_1d(data["bone_names"])),
                rotvec=rotvec,
                transl=transl,
                fps=float(data["fps"]),
                source=str(data["source"]) if "source" in data.files else "",
            )
    except PoseFormatError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, TypeError, KeyError, NotImplementedError) as exc:
        raise PoseFormatError(f"{name}: not a readable pose .npz ({_first_line(exc)})") from None


def write_pose_npz(path: Path | str, seq: PoseSequence) -> Path:
    """Write a pose file atomically (temp file + rename)."""
    path = Path(path)
    arrays = dict(
        format_version=np.int64(POSE_FORMAT_VERSION),
        rig=np.str_(seq.rig),
        bone_names=np.array(seq.bone_names, dtype=np.str_),
        rotvec=np.asarray(seq.rotvec, dtype=np.float32),
        transl=np.asarray(seq.transl, dtype=np.float32),
        fps=np.float64(seq.fps),
        source=np.str_(seq.source),
    )
    with atomic_output(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
    return path


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


# --------------------------------------------------------------------------------------
# The library and name resolution
# --------------------------------------------------------------------------------------


def library_dir() -> Path:
    """The folder of the built-in pose library, inside the installed package."""
    root = resources.files(LIBRARY_PACKAGE)
    return Path(str(root.joinpath(*LIBRARY_DIR)))


def library_names() -> list[str]:
    return sorted(p.stem for p in library_dir().glob("*.npz"))


def resolve_pose_path(spec: str | Path) -> Path:
    """A pose argument to a file: an existing path, else a library name (with or without .npz/.bvh)."""
    path = Path(spec)
    stem = path.name[: -len(path.suffix)] if path.suffix.lower() in (".npz", ".bvh") else path.name
    in_library = path.parent == Path(".") and (library_dir() / f"{stem}.npz").exists()
    if path.exists() and not path.is_dir():
        return path
    if in_library:  # (a folder of the same name in the working directory cannot be a pose: the library's)
        return library_dir() / f"{stem}.npz"
    if path.is_dir():
        raise PoseFormatError(f"{spec}: is a folder, expected a pose file (.npz or .bvh)")
    names = library_names()
    if path.suffix.lower() in (".npz", ".bvh") or path.parent != Path("."):
        raise PoseFormatError(f"{spec}: no such file, and no library pose {stem!r} (library: {', '.join(names)})")
    raise PoseFormatError(f"unknown pose {str(spec)!r}: not a file and not in the library ({', '.join(names)})")


def load_library_pose(name: str, *, bone_names: tuple[str, ...] | None = None) -> PoseSequence:
    """A built-in library pose by name, whatever files the working directory holds (for the tool's own use:
    synth's pose sources, the registration's priors and start poses)."""
    from gdna_cli.body import RIG

    path = library_dir() / f"{name}.npz"
    if not path.is_file():
        raise PoseFormatError(f"unknown library pose {name!r} (library: {', '.join(library_names())})")
    return validate_pose(read_pose_npz(path), rig=RIG, bone_names=bone_names, name=name)


def load_pose(spec: str | Path, *, rig: str | None = None, bone_names: tuple[str, ...] | None = None) -> PoseSequence:
    """Load and validate a pose file, BVH file or library name for the body model's rig.

    ``rig``/``bone_names`` default to the Anny rig; passing them avoids loading the body model
    for .npz files. BVH files are retargeted onto the body model (see :func:`gdna_cli.formats.bvh.bvh_to_pose`).
    """
    from gdna_cli.body import RIG

    path = resolve_pose_path(spec)
    if path.suffix.lower() == ".bvh":
        from gdna_cli.formats.bvh import bvh_to_pose

        return bvh_to_pose(path)
    seq = read_pose_npz(path)
    return validate_pose(seq, rig=rig or RIG, bone_names=bone_names, name=str(spec))
