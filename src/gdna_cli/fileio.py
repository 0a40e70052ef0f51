"""Atomic file output (nothing half-written is ever left behind), output folders and file digests."""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path

from gdna_cli.errors import GdnaError

# Bytes per read when hashing files.
HASH_CHUNK = 1 << 20


class atomic_output:
    """Context manager yielding a temp path next to ``path``; renamed onto it on success, removed on failure.

    Raises :class:`GdnaError` with one line when the folder is missing or not writable.
    """

    def __init__(self, path: Path | str):
        self.path = Path(path)

    def __enter__(self) -> Path:
        parent = self.path.parent
        if not parent.is_dir():
            raise GdnaError(f"{self.path}: folder {parent} does not exist")
        try:
            fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=parent)
        except OSError as exc:
            raise GdnaError(f"{self.path}: cannot write ({exc.strerror})") from None
        os.close(fd)
        self.tmp = Path(tmp)
        return self.tmp

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            os.chmod(self.tmp, 0o644)
            os.replace(self.tmp, self.path)
        else:
            self.tmp.unlink(missing_ok=True)
        return False


def ensure_output_dir(path: Path | str, what: str = "output folder") -> Path:
    """Create a folder (and parents) to write to; one-line GdnaError naming ``what`` if impossible."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise GdnaError(f"{path}: cannot create {what} ({exc.strerror})") from None
    if not os.access(path, os.W_OK):
        raise GdnaError(f"{path}: {what} is not writable")
    return path


def file_sha256(path: Path | str) -> str:
    """SHA-256 (hex) of a file's bytes, read in chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(HASH_CHUNK):
            h.update(chunk)
    return h.hexdigest()
