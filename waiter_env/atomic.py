"""Atomic file output: write to a temporary file in the same folder, then rename.

An interrupted run therefore never leaves a half-written file that looks whole: on an exception
or Ctrl-C the temporary file is removed, and the temporary files a killed run (SIGKILL, power
loss) left behind are removed by the next write of the same target once they are
``STALE_PART_S`` old. The file is fsynced before the rename and its folder after it, so after a
crash the target is either the old file or the new one.
"""
from __future__ import annotations

import contextlib
import glob
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from .errors import OutputPathError

STALE_PART_S = 60.0  # a temporary file this old has no live writer: writers finish within seconds


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it onto ``path`` only on success.

    Raises:
        OutputPathError: the folder cannot be made (a file stands where a folder must be) or
            written, or ``path`` is a folder.
    """
    target = Path(path)
    _make_folder(target.parent)
    if target.is_dir():
        raise OutputPathError(f"cannot write {target}: it is a folder")
    _remove_stale_parts(target)
    tmp_path = None
    try:
        try:
            fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".part" + target.suffix,
                                       dir=target.parent)
        except OSError as exc:
            raise OutputPathError(f"cannot write into {target.parent}: {exc.strerror or exc}") from None
        os.close(fd)
        tmp_path = Path(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp_path, 0o666 & ~umask)  # mkstemp makes 0600; a finished file gets the usual mode
        yield tmp_path
        _fsync(tmp_path)
        os.replace(tmp_path, target)
        _fsync(target.parent)
    finally:  # also on KeyboardInterrupt
        if tmp_path is not None and tmp_path.exists():
            tmp_path.unlink()


def check_output_folder(folder: str | os.PathLike) -> None:
    """OutputPathError (one line) if a file stands at ``folder`` or above it, so that it can be
    neither used nor made. CLIs call it on ``--out`` before any work; it creates nothing."""
    folder = Path(folder)
    existing = next((p for p in (folder, *folder.parents) if p.exists()), None)
    if existing is not None and not existing.is_dir():
        raise OutputPathError(f"cannot write into {folder}: {existing} is a file, not a folder")


def _make_folder(folder: Path) -> None:
    check_output_folder(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:  # permissions, a read-only disk, or a file made since the check
        raise OutputPathError(f"cannot create the folder {folder}: {exc.strerror or exc}") from None


def _remove_stale_parts(target: Path) -> None:
    """Remove ``target``'s temporary files older than STALE_PART_S (a younger one may be a live writer's)."""
    pattern = f".{glob.escape(target.name)}.*.part{glob.escape(target.suffix)}"
    now = time.time()
    for part in target.parent.glob(pattern):
        with contextlib.suppress(OSError):  # gone already, or not ours to remove
            if now - part.lstat().st_mtime > STALE_PART_S:
                part.unlink()


def _fsync(path: Path) -> None:
    """Flush a file's (or a folder's) data to the disk; folders cannot be opened everywhere (Windows)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_json(path: str | os.PathLike, obj: Any) -> None:
    """Write ``obj`` as indented JSON, atomically. numpy scalars and arrays are converted."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, default=_to_builtin) + "\n")


def write_npz(path: str | os.PathLike, **arrays: np.ndarray) -> None:
    """Write arrays to an ``.npz`` file, atomically."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)


def _to_builtin(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"cannot serialise {type(value).__name__} to JSON")
