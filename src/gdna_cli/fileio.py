"""Atomic file output, output folders, output sets (one run's files, all or none) and file digests."""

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


def load_torch_state(path: Path, what: str):
    """``torch.load`` of plain data only (``weights_only=True``, on the CPU); a one-line GdnaError naming ``what``
    ("checkpoint", "model file", ...) when the file is truncated, holds pickled objects or is not a torch file."""
    import torch

    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated zip, pickled objects, not a torch file
        raise GdnaError(f"{path}: not a readable gdna {what} ({type(exc).__name__})") from None


def file_sha256(path: Path | str) -> str:
    """SHA-256 (hex) of a file's bytes, read in chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(HASH_CHUNK):
            h.update(chunk)
    return h.hexdigest()


# --------------------------------------------------------------------------------------
# Output sets: one run's files in one folder, all or none
# --------------------------------------------------------------------------------------

LOCK_NAME = ".gdna.lock"
MANIFEST_NAME = "gdna-run.json"
STAGING_PREFIX = ".gdna-staging."
# Seconds a shard waits for another shard of the same run to finish moving its files in.
SHARD_LOCK_WAIT_S = 60.0


def _host() -> str:
    import socket

    return socket.gethostname()


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except (OverflowError, ValueError):  # not a pid at all
        return False
    return True


def _read_lock(path: Path) -> dict | None:
    """The lock's holder {'pid', 'host', 'run'} (JSON, or 'PID [HOST]' text); None when unreadable or gone."""
    import json

    try:
        text = path.read_text(encoding="utf-8", errors="replace").strip()
    except OSError:
        return None
    try:
        info = json.loads(text)
        if isinstance(info, dict) and isinstance(info.get("pid"), int):
            return info
    except ValueError:
        pass
    parts = text.split()
    if parts and parts[0].isdigit():
        return {"pid": int(parts[0]), "host": parts[1] if len(parts) > 1 else _host()}
    return None


def _disk_error(exc: BaseException) -> OSError | None:
    """The OSError behind exc (itself, its cause or context), if any."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, OSError):
            return exc
        exc = exc.__cause__ or exc.__context__
    return None


class output_set:
    """A run's output folder, written all or none. Use as ``with output_set(out, "sample", settings) as outs:``.

    - Locks ``OUT/.gdna.lock`` (O_CREAT|O_EXCL; pid and host): a live holder is a one-line GdnaError; the lock of
      a dead pid on this host is stale and taken over. Leftovers of dead runs (``.gdna-staging.*`` folders,
      ``.*.tmp`` files) are removed then.
    - Refuses a folder holding another run's outputs: a manifest (``OUT/gdna-run.json``) of another command or
      other settings, or files this run would overwrite (``planned`` names, and again what was written) that no
      manifest of the same settings lists; ``overwrite=True`` replaces the old set as a whole instead.
    - The run writes every file under ``outs.dir`` (a hidden staging folder in OUT); only when the block ends
      without error are they moved into place and the manifest (command, settings, version, files) written.
      On any error the staging folder, and OUT when this run created it, are removed; an OSError becomes one
      line naming the disk problem ("no space left on the device" for ENOSPC).
    - ``shard`` ('i/n'): shards of one run share the folder; a manifest of the same settings is merged, and
      the lock is held only while checking and while moving files in, so shards may run at the same time.

    ``info``: more manifest fields, not compared (e.g. the model's path). After the block, :meth:`final`
    maps paths under ``outs.dir`` to their place in OUT.
    """

    def __init__(self, out: Path | str, command: str, settings: dict, *, overwrite: bool = False,
                 planned: list[str] | None = None, shard: str | None = None, info: dict | None = None):
        import json

        from gdna_cli import __version__

        self.out = Path(out)
        self.command = command
        self.settings = json.loads(json.dumps(settings))  # as a manifest holds them (lists, not tuples)
        self.version = __version__
        self.overwrite = overwrite
        self.planned = list(planned or [])
        self.shard = shard
        self.lock = self.out / LOCK_NAME
        self.key = {"command": command, "settings": self.settings, "gdna_cli_version": __version__}
        self.info = dict(info or {})
        self.dir: Path | None = None
        self.files: list[str] = []
        self._created: Path | None = None
        self._locked = False
        self._moved: list[Path] = []

    # ----- the lock

    def _acquire(self) -> None:
        import json
        import time

        me = json.dumps({"pid": os.getpid(), "host": _host(), "run": self._key_digest(), "shard": self.shard})
        deadline = time.monotonic() + SHARD_LOCK_WAIT_S
        while True:
            try:
                fd = os.open(self.lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                holder = _read_lock(self.lock)
                if holder is None:  # removed meanwhile, being written, or left empty by a crash
                    try:
                        stale = time.time() - self.lock.stat().st_mtime > 5.0
                    except FileNotFoundError:
                        continue
                    if stale:
                        self.lock.unlink(missing_ok=True)
                    else:
                        time.sleep(0.05)
                    continue
                here = holder.get("host") == _host()
                if here and isinstance(holder["pid"], int) and not _pid_alive(holder["pid"]):
                    if _read_lock(self.lock) == holder:  # still the dead run's (not a new taker's)
                        self.lock.unlink(missing_ok=True)  # stale: its run was killed
                    continue
                if (self.shard is not None and holder.get("run") == self._key_digest()
                        and holder.get("shard") is not None and time.monotonic() < deadline):
                    time.sleep(0.2)  # another shard of this run, moving its files in
                    continue
                where = "" if here else f" on {holder.get('host')}"
                raise GdnaError(f"{self.out}: another gdna run (pid {holder['pid']}{where}) is writing here") from None
            except OSError as exc:
                raise GdnaError(f"{self.out}: cannot write ({exc.strerror})") from None
            with os.fdopen(fd, "w") as fh:
                fh.write(me + "\n")
            self._locked = True
            return

    def _release(self) -> None:
        if self._locked:
            self.lock.unlink(missing_ok=True)
            self._locked = False

    def _key_digest(self) -> str:
        import json

        return hashlib.sha256(json.dumps(self.key, sort_keys=True).encode()).hexdigest()[:16]

    # ----- leftovers, the manifest and what would be overwritten

    def _remove_leftovers(self) -> None:
        import shutil

        for entry in self.out.iterdir():
            if entry.name.startswith(STAGING_PREFIX) and entry.is_dir():
                parts = entry.name[len(STAGING_PREFIX):].split(".", 2)  # pid.random.host
                pid = int(parts[0]) if parts[0].isdigit() else None
                if len(parts) == 3 and parts[2] == _host() and pid is not None and not _pid_alive(pid):
                    shutil.rmtree(entry, ignore_errors=True)
        for root, dirs, names in os.walk(self.out):  # OUT and its folders one level down (avatar_000_walk/)
            dirs[:] = [d for d in dirs if not d.startswith(".")] if Path(root) == self.out else []
            for name in names:
                if name.startswith(".") and name.endswith(".tmp"):
                    Path(root, name).unlink(missing_ok=True)

    def _manifest(self) -> dict | None:
        import json

        path = self.out / MANIFEST_NAME
        if not path.is_file():
            return None
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            doc = None
        if not isinstance(doc, dict) or not isinstance(doc.get("files"), list):
            raise GdnaError(f"{path}: not a gdna run manifest; remove it or use another --out")
        return doc

    def _same_run(self, doc: dict | None) -> bool:
        return doc is not None and all(doc.get(k) == v for k, v in self.key.items())

    def _check(self, names: list[str]) -> dict | None:
        """The old manifest when this run may join it; raise when the folder holds another run's outputs."""
        doc = self._manifest()
        if self._same_run(doc):
            return doc
        if self.overwrite:
            return None
        if doc is not None:
            raise GdnaError(f"{self.out}: holds the outputs of another run ({_describe(doc)}); "
                            f"use --overwrite to replace them, or another --out")
        clash = next((n for n in names if (self.out / n).exists()), None)
        if clash is not None:
            raise GdnaError(f"{self.out}: {clash} is already there (not from a gdna run with these settings); "
                            f"use --overwrite to replace it, or another --out")
        return None

    # ----- the context manager

    def __enter__(self) -> output_set:
        import secrets

        missing = self.out
        while not missing.parent.exists() and missing.parent != missing:
            missing = missing.parent
        self._created = None if self.out.exists() else missing
        ensure_output_dir(self.out)
        try:
            self._acquire()
            self._remove_leftovers()
            self._check(self.planned)
            self.dir = self.out / f"{STAGING_PREFIX}{os.getpid()}.{secrets.token_hex(4)}.{_host()}"
            self.dir.mkdir()
        except BaseException as exc:  # noqa: BLE001 - cleaned up, then re-raised
            self._abort(exc)
        if self.shard is not None:
            self._release()  # other shards may start; taken again to move the files in
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc is not None:
            self._abort(exc)
        try:
            self._commit()
        except BaseException as err:  # noqa: BLE001 - cleaned up, then re-raised
            self._abort(err)
        return False

    def _commit(self) -> None:
        import json
        import shutil

        staged = sorted(p.relative_to(self.dir).as_posix() for p in self.dir.rglob("*") if p.is_file())
        if not self._locked:
            self._acquire()
        old = self._check(sorted({n.split("/")[0] for n in staged}))
        kept = [n for n in (old["files"] if old else []) if (self.out / n).is_file()]
        files = sorted(set(staged) | set(kept))
        doc = {**self.key, **self.info, "files": files}
        if self.shard is not None:
            doc["shards"] = sorted(set((old or {}).get("shards", [])) | {self.shard})
        with atomic_output(self.dir / MANIFEST_NAME) as tmp:  # in the staging folder: a full disk fails here
            tmp.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
        if old is None:  # --overwrite (or a fresh folder): the old set goes as a whole
            previous = self._manifest()
            for name in (previous or {}).get("files", []):
                path = self.out / name
                if path.is_file() and self.out.resolve() in path.resolve().parents:
                    path.unlink()
                    parent = path.parent
                    while parent != self.out and not any(parent.iterdir()):
                        parent.rmdir()
                        parent = parent.parent
        for name in staged + [MANIFEST_NAME]:
            dest = self.out / name
            dest.parent.mkdir(parents=True, exist_ok=True)
            if dest.is_dir() and not dest.is_symlink():
                shutil.rmtree(dest)  # --overwrite of a folder where a file goes
            if not dest.exists():
                self._moved.append(dest)
            os.replace(self.dir / name, dest)
        self.files = staged
        shutil.rmtree(self.dir, ignore_errors=True)
        self._release()

    def _abort(self, exc: BaseException):
        import shutil

        if self.dir is not None:
            shutil.rmtree(self.dir, ignore_errors=True)
        for path in self._moved:  # moved in before a failure: new files of this run
            path.unlink(missing_ok=True)
        self._release()
        if self._created is not None:
            for folder in [self.out, *self.out.parents]:
                try:
                    folder.rmdir()  # only while empty
                except OSError:
                    break
                if folder == self._created:
                    break
        if isinstance(exc, GdnaError) or not isinstance(exc, Exception):
            raise exc
        err = _disk_error(exc)
        if err is None:
            raise exc
        import errno

        if err.errno in (errno.ENOSPC, errno.EDQUOT):
            why = "no space left on the device" if err.errno == errno.ENOSPC else "disk quota exceeded"
        else:
            why = f"cannot write ({err.strerror or err})"
        raise GdnaError(f"{self.out}: {why}; nothing was written") from None

    def final(self, paths) -> list[Path]:
        """Paths written under ``dir`` as they lie in OUT now."""
        return [self.out / Path(p).relative_to(self.dir) for p in paths]


def _describe(doc: dict) -> str:
    settings = doc.get("settings") or {}
    shown = ", ".join(f"{k} {v}" for k, v in settings.items()
                      if k in ("seed", "count", "pose", "format", "resolution", "views", "size"))
    return f"gdna {doc.get('command', '?')}" + (f", {shown}" if shown else "")
