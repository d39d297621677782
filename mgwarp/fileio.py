"""Atomic file writes: a temporary file in the target's folder, then ``os.replace`` (readers see the old file or
the new one, never a part); file digests.

``tempfile.mkstemp``/``mkdtemp`` create their files 0600 and folders 0700 whatever the umask; the helpers here give
them the permissions of an ordinary ``open``/``mkdir`` (``0666``/``0777`` less the umask) before they are renamed.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO


def sha256_file(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes, read in 4 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


def current_umask() -> int:
    """The process's umask, read without changing it where the OS allows (``/proc/self/status`` on Linux)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)  # no read-only query elsewhere: set, then restore at once
    os.umask(mask)
    return mask


def default_mode(directory: bool = False) -> int:
    """Permissions an ordinary new file (``0o666``) or folder (``0o777``) gets under the current umask."""
    return (0o777 if directory else 0o666) & ~current_umask()


def apply_default_mode(path: str | Path | int, directory: bool = False) -> None:
    """Give a file or folder made by ``mkstemp``/``mkdtemp`` (a path, or an open file descriptor) the permissions
    of an ordinary new one."""
    mode = default_mode(directory)
    if isinstance(path, int):
        os.fchmod(path, mode)
    else:
        os.chmod(path, mode)


def make_temp_dir(parent: Path, prefix: str) -> Path:
    """``tempfile.mkdtemp`` in ``parent``, with the permissions of an ordinary new folder."""
    tmp = Path(tempfile.mkdtemp(dir=parent, prefix=prefix))
    apply_default_mode(tmp, directory=True)
    return tmp


def remove_stale_temp_files(folder: Path) -> list[Path]:
    """Delete the temporary files that :func:`atomic_write` leaves in ``folder`` when its process is killed
    (``.NAME.XXXXXXXX.tmp``, e.g. ``.loss.png.k3j2h1.tmp``); returns them. Call it only when no writer is running
    there (resuming a run)."""
    removed = []
    for tmp in Path(folder).glob(".*.tmp"):
        if tmp.is_file() and not tmp.is_symlink():
            tmp.unlink(missing_ok=True)
            removed.append(tmp)
    return removed


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """Writes ``path`` through ``write(tmp)`` into a temporary file of the same folder, then ``os.replace``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(Path(tmp))
        apply_default_mode(tmp)  # after write: a writer may have replaced the file
        with open(tmp, "rb") as f:  # on disk before the rename, so a crash leaves the old file or the new one
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_stream_atomic(path: Path, write: Callable[[BinaryIO], None]) -> None:
    """``write(f)`` into a binary file object, atomically (see :func:`atomic_write`)."""

    def to_file(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            write(f)

    atomic_write(path, to_file)


def write_text_atomic(path: Path, text: str) -> None:
    """``path.write_text(text)``, atomically."""
    atomic_write(path, lambda tmp: tmp.write_text(text))
