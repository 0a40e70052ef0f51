"""Reading ``.npz`` archives safely: no pickles, one-line errors that name the file and the problem.

Every reader of an ``.npz`` format (pose files, dataset params) opens it through :func:`open_npz`
and converts its numeric members through :func:`real_array`, so a folder, random bytes, a bare
``.npy`` or a complex-valued array gets the same clear message everywhere.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from gdna_cli.errors import GdnaError

# Every .npz is a zip archive: its first bytes are a zip local file header (PKWARE APPNOTE 4.3.7),
# or the end-of-central-directory record of an empty archive.
ZIP_MAGICS = (b"PK\x03\x04", b"PK\x05\x06")


def open_npz(path: Path | str, error: type[GdnaError] = GdnaError, what: str = ".npz file"):
    """``np.load(path, allow_pickle=False)`` after checking that ``path`` is a file holding a zip archive.

    Raises ``error`` with one line: no such file, a folder, unreadable, or not an .npz archive.
    """
    path = Path(path)
    if path.is_dir():
        raise error(f"{path}: is a folder, expected a {what}")
    try:
        with path.open("rb") as fh:
            head = fh.read(4)
    except FileNotFoundError:
        raise error(f"{path}: no such file") from None
    except OSError as exc:
        raise error(f"{path}: cannot read ({exc.strerror or type(exc).__name__})") from None
    if head not in ZIP_MAGICS:
        raise error(f"{path}: not a readable {what} (not an .npz archive)")
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, NotImplementedError) as exc:
        raise error(f"{path}: not a readable {what} ({type(exc).__name__})") from None


def real_array(value, key: str, name: str, error: type[GdnaError] = GdnaError) -> np.ndarray:
    """A member as float32, refusing complex, string, object and boolean arrays (no cast warnings)."""
    arr = np.asarray(value)
    if arr.dtype.kind not in "fiu":
        raise error(f"{name}: {key} must hold real numbers, got dtype {arr.dtype}")
    return arr.astype(np.float32)
