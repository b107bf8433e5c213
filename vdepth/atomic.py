"""Atomic file writes: a temporary file in the same folder, then ``os.replace``.

A killed process leaves either the old file or the new one, never half of one (the house rule for
every file vdepth writes: images, arrays, JSON, reports, checkpoints).
"""
from __future__ import annotations

import contextlib
import json
import os
import secrets
from pathlib import Path
from typing import Iterator

__all__ = ["atomic_path", "atomic_write_bytes", "atomic_write_text", "write_json_atomic"]


def _remove(path: str) -> None:
    """Remove ``path`` if it is there, finishing even when an interrupt lands meanwhile; that
    interrupt is raised once the file is gone (stopping wins over the error being cleaned up)."""
    interrupt = None
    while True:
        try:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(path)
            break
        except KeyboardInterrupt as e:  # SIGINT, or SIGTERM as vdepth.errors.Terminated
            interrupt = e
    if interrupt is not None:
        raise interrupt


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = ".tmp") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path``, on error or interruption
    it is removed.

    For writers that need a file name (``torch.save``, ``cv2.imwrite``, ``savefig``): give ``suffix``
    the real extension when the writer picks the format from it. The file gets the permissions the
    umask allows, as any file ``open`` makes.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    while True:
        # the name is chosen before the file exists, so that the ``try`` that removes it owns it from
        # the moment it is made: an interruption can land anywhere (``mkstemp`` would make the file
        # before returning its name, and a signal landing in between would leave it behind)
        tmp = str(path.parent / f".{path.name}.{secrets.token_hex(4)}{suffix}")
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        except FileExistsError:
            continue
        except BaseException:
            _remove(tmp)
            raise
        break
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    except BaseException:
        _remove(tmp)
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def write_json_atomic(obj, path: str | os.PathLike, default=None) -> None:
    """Write ``obj`` as indented JSON to ``path`` atomically (``default``: as ``json.dumps``'s, e.g. ``str``
    to write paths and other non-JSON values as strings; by default they are an error)."""
    atomic_write_text(path, json.dumps(obj, indent=1, default=default) + "\n")
