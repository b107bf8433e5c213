"""The project's error types: every error a user can cause is one of these, and ``vdepth`` (``cli.main``)
turns each into one line, ``vdepth <command>: <message>``, and exit status 2 (``--debug`` shows the traceback).

Anything else that escapes a command is a bug and keeps its traceback. The classes stay ``ValueError``
(or ``RuntimeError``) subclasses so that code catching those keeps working.
"""
from __future__ import annotations

import math
import os
import signal
import sys
import traceback
from typing import Callable

__all__ = ["VdepthError", "ConfigError", "InputError", "DataError", "CheckpointError", "DeviceError",
           "OutputError", "CheckpointNotFound", "check_finite", "check_positive",
           "writable_folder", "Terminated", "run_command", "sigterm_as_interrupt", "EXIT_USER_ERROR", "EXIT_SIGINT", "EXIT_SIGTERM"]

EXIT_USER_ERROR = 2
EXIT_SIGINT = 130   # 128 + SIGINT
EXIT_SIGTERM = 143  # 128 + SIGTERM


class VdepthError(Exception):
    """Base of every error a user can cause (a bad file, value, folder or device)."""


class ConfigError(VdepthError, ValueError):
    """A config file or override names an unknown field or gives a value of the wrong type or range."""


class InputError(VdepthError, ValueError):
    """An input path or option value is missing, empty, out of range or cannot be decoded."""


class DataError(VdepthError, ValueError):
    """A dataset (KITTI drive, calibration, scan, split, snippet) is missing a part or is malformed."""


class CheckpointError(VdepthError, ValueError):
    """A checkpoint is missing, unreadable, of another architecture, or holds non-finite weights."""


class CheckpointNotFound(CheckpointError, FileNotFoundError):
    """A checkpoint path that is not a file."""


class DeviceError(VdepthError, RuntimeError):
    """A torch device that is malformed or not available on this machine."""


class OutputError(VdepthError, ValueError):
    """An output folder that holds a run, is a file, or cannot be written."""


def check_finite(name: str, value, error=InputError) -> float:
    """``value`` as a float; ``error`` naming ``name`` when it is not a finite number."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise error(f"{name}: expected a finite number, got {value!r}") from None
    if not math.isfinite(v):
        raise error(f"{name}: expected a finite number, got {value!r}")
    return v


def check_positive(name: str, value, error=InputError, unit: str = "") -> float:
    """``value`` as a float; ``error`` naming ``name`` unless it is finite and > 0."""
    v = check_finite(name, value, error)
    if not v > 0:
        raise error(f"{name}: expected a finite number > 0{unit}, got {value!r}")
    return v


def writable_folder(path, name: str = "--out") -> str:
    """A one-line reason ``path`` cannot be an output folder, or "" when it can (nothing is created)."""
    path = os.fspath(path)
    if not path:
        return f"{name}: empty path; name an output folder"
    p = os.path.abspath(path)
    if os.path.exists(p) and not os.path.isdir(p):
        return f"{name}: {path} is a file, not a folder"
    head = p
    while not os.path.exists(head):
        parent = os.path.dirname(head)
        if parent == head:
            break
        head = parent
    if not os.path.isdir(head):
        return f"{name}: {path} lies under {head}, which is a file"
    if not os.access(head, os.W_OK | os.X_OK):
        return f"{name}: {head} is not writable"
    for part in p.split(os.sep):
        if len(part.encode()) > 255:
            return f"{name}: {path} has a name longer than 255 bytes"
    return ""


class Terminated(KeyboardInterrupt):
    """Raised in the main thread by SIGTERM under :func:`run_command`, so that it unwinds (``finally``
    blocks remove temporary files) exactly as SIGINT does."""


def _raise_terminated(signum, frame):
    raise Terminated("SIGTERM")


def sigterm_as_interrupt() -> None:
    """Make SIGTERM raise :class:`Terminated` in this process: the initializer of worker processes, so
    that a SIGTERM to the whole process group (``timeout``, ``docker stop``) unwinds them and their
    ``finally`` blocks remove temporary files, as SIGINT's ``KeyboardInterrupt`` does."""
    signal.signal(signal.SIGTERM, _raise_terminated)


def _one_line(exc: BaseException) -> str:
    """The message of a user error on one line (an ``OSError`` as ``filename: strerror``)."""
    if isinstance(exc, OSError) and not isinstance(exc, VdepthError) and exc.strerror:
        text = f"{exc.filename}: {exc.strerror}" if exc.filename else exc.strerror
    else:
        text = str(exc) or type(exc).__name__
    return "; ".join(line.strip() for line in text.splitlines() if line.strip())


def run_command(command: str, run: Callable[[], int], debug: bool = False) -> int:
    """The one error path of every command: ``run()``'s exit status, or ``vdepth COMMAND: message`` on
    stderr and 2 for a :class:`VdepthError` or an ``OSError`` (with the traceback when ``debug``);
    130 on SIGINT, 143 on SIGTERM (handled like SIGINT while ``run`` runs). Other exceptions are bugs
    and propagate with their traceback."""
    got = {"term": False}

    def on_term(signum, frame):
        got["term"] = True
        raise Terminated("SIGTERM")

    try:
        previous = signal.signal(signal.SIGTERM, on_term)
    except ValueError:  # not the main thread
        previous = None
    try:
        rc = int(run() or 0)
        # a command that caught the interrupt itself (demo, ablate) reports 130; SIGTERM's is 143
        return EXIT_SIGTERM if got["term"] and rc == EXIT_SIGINT else rc
    except Terminated:
        print(f"vdepth {command}: stopped by SIGTERM", file=sys.stderr)
        return EXIT_SIGTERM
    except KeyboardInterrupt:
        print(f"vdepth {command}: interrupted", file=sys.stderr)
        return EXIT_SIGINT
    except (VdepthError, OSError) as exc:
        if debug:
            traceback.print_exc()
        print(f"vdepth {command}: {_one_line(exc)}", file=sys.stderr)
        return EXIT_USER_ERROR
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
