"""Atomic local writes and fsspec-aware path handling."""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import re
import socket
from pathlib import Path
from typing import Self

import fsspec

from common.exitcodes import BadInput, OutputLockError
from pipeline.schema import FormatError

TMP_SUFFIX = ".tmp"
LOCK_FILE = ".lock"  # a run directory's own lock (training, evaluation, collection); see OutputLock


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write `data` to `path` through a temporary sibling + fsync + rename (never a partial file)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}{TMP_SUFFIX}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)  # a full disk or an interrupt leaves no temporary behind
        raise


def open_fs(root: str | os.PathLike) -> tuple[fsspec.AbstractFileSystem | None, str]:
    """A local path -> (None, path); an fsspec URL ("memory://x", "s3://b/x", "file:///x") -> (fs, path)."""
    root = str(root)
    if "://" not in root:
        return None, root.rstrip("/") or "/"
    fs, path = fsspec.core.url_to_fs(root)
    return fs, path.rstrip("/")


def join(root: str, *parts: str) -> str:
    return "/".join([root.rstrip("/"), *parts])


def sha256_file(path: Path | str, fs=None, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    opener = fs.open if fs is not None else open
    with opener(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def read_sidecar(path: Path) -> dict | None:
    """A resume sidecar (ingest's `<task>.task.json`, the cache's `<shard>.tokens.json`), or None when it is
    absent or unreadable: the work it would record is redone."""
    try:
        out = json.loads(Path(path).read_text())
    except (FileNotFoundError, json.JSONDecodeError, UnicodeDecodeError):
        return None
    return out if isinstance(out, dict) else None


def recorded_file_intact(
    root: str,
    name: object,
    pattern: re.Pattern,
    where: str,
    sha256: str,
    size: int | None = None,
    verify: bool = True,
) -> bool:
    """The file a sidecar records (`name`, a writer's name inside `root`, see `member`) exists with the
    recorded size and (`verify`) sha256: the one resume check of ingest and cache-vggt."""
    path = Path(member(root, name, pattern, where))
    if not path.exists() or (size is not None and path.stat().st_size != size):
        return False
    return not verify or sha256_file(path) == sha256


class OutputLock:
    """An exclusive `flock` held for the life of a run: one writer per output directory. The lock file names
    the holder (pid, host); the kernel releases the lock when the holder exits, also after kill -9, so a lock
    file left behind never blocks a rerun.

    `path` is the lock file. With `remove=True` it is deleted on release (a sibling `.<dir>.lock` beside an
    ingest or cache output leaves nothing behind); acquiring re-checks that the file it locked is still the
    one at `path`, so a holder that unlinks as it releases cannot let two later writers in."""

    def __init__(self, path: Path, what: str, hint: str, remove: bool = False) -> None:
        self.path, self.remove = Path(path), remove
        self.path.parent.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.pread(fd, 512, 0).decode(errors="replace").strip() or "an unknown process"
                os.close(fd)
                raise OutputLockError(
                    f"{what} is being written by {holder} (lock {self.path}); wait for that "
                    f"run to finish or stop it, or {hint}"
                ) from None
            try:
                current = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                current = False
            if current:
                break
            os.close(fd)  # locked a file its holder unlinked while releasing: take the new one
        self._fd: int | None = fd
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()} on host {socket.gethostname()}\n".encode(), 0)

    @classmethod
    def beside(cls, out: Path, what: str, hint: str, rank: int = 0, world: int = 1) -> OutputLock:
        """The lock of output directory `out`: `.<name>.lock` in its parent (ranks of one distributed run
        share `out`, so each takes `.<name>.rank<R>-of-<W>.lock`: two runs of the same rank cannot overlap)."""
        out = Path(out)
        tag = "" if world == 1 else f".rank{rank}-of-{world}"
        return cls(out.parent / f".{out.name}{tag}.lock", what, hint, remove=True)

    def release(self) -> None:
        if self._fd is not None:
            if self.remove:
                try:
                    os.unlink(self.path)
                except FileNotFoundError:
                    pass
            os.close(self._fd)  # closing the descriptor drops the flock
            self._fd = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


# The names this project's writers put into dataset and cache files (pipeline.ingest, pipeline.cache).
SHARD_NAME = re.compile(r"shards/[^/\\\x00]+-\d{3,}\.gwms")
TOKEN_FILE_NAME = re.compile(r"[^/\\\x00]+\.tokens")


NAME_FORMS = {SHARD_NAME.pattern: "shards/<task>-NNN.gwms", TOKEN_FILE_NAME.pattern: "<shard>-NNN.tokens"}


def member(root: str, name: object, pattern: re.Pattern, where: str, fs=None) -> str:
    """`root/name` for a file name read from a dataset or cache file, refused (FormatError naming `where`)
    unless it is a name the writer makes: `pattern`, no absolute path, no `..` or hidden component, no fsspec
    protocol, and (local paths) no symlink that resolves outside `root`."""
    ok = (
        isinstance(name, str)
        and pattern.fullmatch(name) is not None
        and not name.startswith("/")
        and "://" not in name
        and "::" not in name
        and all(part not in ("", ".", "..") and not part.startswith(".") for part in name.split("/"))
    )
    if not ok:
        form = NAME_FORMS.get(pattern.pattern, pattern.pattern)
        raise FormatError(
            f"{where}: file name {name!r} is not one this project writes (expected {form} inside "
            f"{root}); refusing a path that could leave the directory"
        )
    path = join(root, name)
    if fs is None and os.path.lexists(path):
        real_root = os.path.realpath(root)
        if os.path.commonpath([real_root, os.path.realpath(path)]) != real_root:
            raise FormatError(
                f"{where}: {name} resolves to {os.path.realpath(path)}, outside {root} "
                "(a symlink out of the directory); refusing it"
            )
    return path


class RangedFile:
    """A read-only file (local path or fsspec) opened lazily and once per process, read by (offset, size).

    Picklable without its handle, so readers holding one can be sent into DataLoader workers.
    """

    def __init__(self, path: str, fs: fsspec.AbstractFileSystem | None = None):
        self.path, self.fs = path, fs
        self._f, self._pid = None, None

    def __getstate__(self):
        return {"path": self.path, "fs": self.fs}

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._f, self._pid = None, None

    def _handle(self):
        if self._f is None or self._pid != os.getpid():
            self._f = (
                self.fs.open(self.path, "rb") if self.fs is not None else open(self.path, "rb", buffering=0)
            )
            self._pid = os.getpid()
        return self._f

    def size(self) -> int:
        return self._handle().seek(0, os.SEEK_END)

    def read(self, offset: int, size: int) -> bytes:
        """Exactly `size` bytes at `offset`; a short read raises FormatError (truncated file)."""
        f = self._handle()
        f.seek(offset)
        data = f.read(size)
        if len(data) != size:
            raise FormatError(f"{self.path}: truncated (wanted {size} bytes at offset {offset})")
        return data

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None


def check_run_settings(path: Path, settings: dict, keys: tuple[str, ...], earlier: str) -> None:
    """A resumable run's settings file: refuse to go on in a folder whose `earlier` work (results, attempts)
    came from other values of `keys`, else (re)write `path` with `settings`."""
    if path.exists():
        old = json.loads(path.read_text())
        diff = {k: (old.get(k), settings.get(k)) for k in keys if old.get(k) != settings.get(k)}
        if diff:
            raise BadInput(f"{path}: {earlier} used other settings {diff} (old, new); use another --out")
    path.write_text(json.dumps(settings, indent=1, sort_keys=True) + "\n")
