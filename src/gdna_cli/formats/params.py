"""Per-scan body parameters (``scans/<id>.npz``) and deterministic .npz writing.

Keys: ``rig`` (str), ``betas`` float32 (6,), ``rotvec`` float32 (J, 3), ``transl`` float32 (3,),
``format_version`` (int). The pose convention is that of pose files (docs/formats.md).
"""

from __future__ import annotations

import dataclasses
import io
import zipfile
from pathlib import Path

import numpy as np

from gdna_cli.errors import GdnaError
from gdna_cli.fileio import atomic_output
from gdna_cli.formats.npz import open_npz, real_array

PARAMS_FORMAT_VERSION = 1
PARAMS_KEYS = ("rig", "betas", "rotvec", "transl")
# A fixed timestamp for archive members, so that the same arrays give the same bytes.
ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)


class ScanParamsError(GdnaError):
    """A scan's parameter file is missing, unreadable or inconsistent."""


@dataclasses.dataclass
class ScanParams:
    """The body under one scan. betas: (6,); rotvec: (J, 3); transl: (3,)."""

    rig: str
    betas: np.ndarray
    rotvec: np.ndarray
    transl: np.ndarray


def write_npz_deterministic(path: Path | str, arrays: dict, compress: bool = False, compresslevel: int | None = None) -> Path:
    """Like ``np.savez`` but byte-for-byte reproducible (fixed member timestamps), written atomically.

    compresslevel: zlib level 1-9 when compress (None: zlib's default, 6).
    """
    path = Path(path)
    with atomic_output(path) as tmp:
        method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
        level = compresslevel if compress else None
        with zipfile.ZipFile(tmp, "w", compression=method) as zf:
            for name in sorted(arrays):
                buf = io.BytesIO()
                np.lib.format.write_array(buf, np.asanyarray(arrays[name]), allow_pickle=False)
                info = zipfile.ZipInfo(f"{name}.npy", date_time=ZIP_EPOCH)
                info.compress_type = method
                info.external_attr = 0o644 << 16
                zf.writestr(info, buf.getvalue(), compresslevel=level)
    return path


def write_params(path: Path | str, params: ScanParams) -> Path:
    return write_npz_deterministic(
        path,
        dict(
            format_version=np.int64(PARAMS_FORMAT_VERSION),
            rig=np.str_(params.rig),
            betas=np.asarray(params.betas, np.float32),
            rotvec=np.asarray(params.rotvec, np.float32),
            transl=np.asarray(params.transl, np.float32),
        ),
    )


def read_params(path: Path | str, *, rig: str, num_bones: int) -> ScanParams:
    """Read and validate a params file; :class:`ScanParamsError` (one line) on any problem."""
    path = Path(path)
    try:
        with open_npz(path, ScanParamsError, "params .npz") as data:
            missing = [k for k in PARAMS_KEYS if k not in data.files]
            if missing:
                raise ScanParamsError(f"{path}: missing keys {', '.join(missing)}")
            p = ScanParams(
                rig=str(data["rig"]),
                **{k: real_array(data[k], k, str(path), ScanParamsError) for k in ("betas", "rotvec", "transl")},
            )
    except ScanParamsError:
        raise
    except Exception as exc:  # corrupt archive, pickled objects, bad dtype
        raise ScanParamsError(f"{path}: unreadable params ({type(exc).__name__})") from None
    if p.rig != rig:
        raise ScanParamsError(f"{path}: rig {p.rig!r}, the model uses {rig!r}")
    shapes = {"betas": (6,), "rotvec": (num_bones, 3), "transl": (3,)}
    for key, shape in shapes.items():
        arr = getattr(p, key)
        if arr.shape != shape:
            raise ScanParamsError(f"{path}: {key} has shape {arr.shape}, expected {shape}")
        if not np.isfinite(arr).all():
            raise ScanParamsError(f"{path}: {key} contains NaN or infinite values")
    if (p.betas < 0).any() or (p.betas > 1).any():
        raise ScanParamsError(f"{path}: betas outside [0, 1]")
    return p
