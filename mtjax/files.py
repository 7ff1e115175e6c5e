"""Atomic file writes that keep the user's umask, and cleanup of their leftovers.

Every file the project writes goes through :func:`atomic_write` (or one of its
wrappers): the bytes go to a hidden temp file beside the target, named
``.<name>.part-<pid>-<random><suffix>``, which is renamed over the target in
one ``os.replace``. A reader never sees half a file, and an interrupted write
(an exception, Ctrl-C, SIGTERM) removes its temp file on the way out. A process
killed outright (SIGKILL, a timeout) cannot clean up after itself; its parent,
or the next run, calls :func:`remove_stale_parts`, which removes exactly the
temp files of processes that no longer run, and nothing else.

Files come out with mode ``0o666 & ~umask`` like any file a program creates
(``tempfile.mkstemp`` alone gives 0600).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import secrets
import shutil
from pathlib import Path
from typing import Any, Callable

__all__ = ["atomic_write", "write_text_atomic", "write_bytes_atomic", "write_json_atomic", "part_path",
           "remove_stale_parts", "file_sha256", "umask"]  # fmt: skip

_PART = re.compile(r"^\..+\.part-(\d+)-[0-9a-f]{8}")


def umask() -> int:
    """The process's umask (read without changing it for longer than one call)."""
    m = os.umask(0o022)
    os.umask(m)
    return m


def part_path(path: str | os.PathLike, suffix: str = "") -> Path:
    """A fresh hidden temp path beside ``path``; ``suffix`` keeps an extension numpy insists on (``.npz``)."""
    p = Path(path)
    return p.with_name(f".{p.name}.part-{os.getpid()}-{secrets.token_hex(4)}{suffix}")


def atomic_write(path: str | os.PathLike, write: Callable[[Path], None], *, suffix: str = "") -> Path:
    """Calls ``write(tmp)`` to fill a temp file, then renames it onto ``path``.

    Args:
      path: the target file; its folder is created if missing.
      write: fills the given path (e.g. ``lambda p: np.savez(p, ...)``).
      suffix: an extension the writer needs on its file name.

    Returns:
      ``path`` as a ``Path``.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = part_path(target, suffix)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~umask())
        os.replace(tmp, target)
    finally:
        if tmp.exists():
            tmp.unlink()
    return target


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> Path:
    """Writes ``data`` to ``path`` atomically (flushed to disk before the rename)."""

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())

    return atomic_write(path, write)


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Writes ``text`` (UTF-8) to ``path`` atomically."""
    return write_bytes_atomic(path, text.encode())


def write_json_atomic(path: str | os.PathLike, payload: Any) -> Path:
    """Writes ``payload`` as indented, key-sorted JSON to ``path`` atomically."""
    return write_text_atomic(path, json.dumps(payload, indent=2, sort_keys=True, default=str) + "\n")


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def remove_stale_parts(folder: str | os.PathLike, *, recursive: bool = False) -> list[Path]:
    """Removes the temp files (and temp folders) of writers that no longer run; returns what went.

    Only names made by :func:`part_path` whose process id is not alive are
    touched; anything else in ``folder`` is left as it is.
    """
    root = Path(folder)
    if not root.is_dir():
        return []
    gone = []
    for p in root.rglob(".*.part-*") if recursive else root.glob(".*.part-*"):
        m = _PART.match(p.name)
        if m is None or _alive(int(m.group(1))):
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
        gone.append(p)
    return gone


_SHA_CACHE: dict[tuple[str, int, int], str] = {}


def file_sha256(path: str | os.PathLike) -> str:
    """SHA-256 of a file's bytes, cached by (path, size, mtime) within the process."""
    p = Path(path)
    st = p.stat()
    key = (str(p.resolve()), st.st_size, st.st_mtime_ns)
    if key not in _SHA_CACHE:
        h = hashlib.sha256()
        with open(p, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
        _SHA_CACHE[key] = h.hexdigest()
    return _SHA_CACHE[key]
