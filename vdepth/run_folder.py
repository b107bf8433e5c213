"""A job's output folder under ``--overwrite``: which folders hold a run, and deleting the previous
run without ever leaving half of it (renamed aside first, then deleted; what an interruption left
aside goes at the next start)."""
from __future__ import annotations

import os
import shutil
from glob import escape as glob_escape
from pathlib import Path

from .errors import OutputError, writable_folder

__all__ = ["FIT_RECORD", "RUN_MARKERS", "clear_run_folder", "remove_overwritten_leftovers"]

FIT_RECORD = "fit_record.json"  # written beside last.pt when a run has finished (its config and budget)

# A folder holding one of these (or a sub-folder that does) holds a run: only such a folder goes with --overwrite
RUN_MARKERS = ("state.json", "results.json", "ablation.json", "crossval.json", FIT_RECORD, "last.pt", "best.pt",
               "train_log.jsonl", "ablation_result.json", "fold_result.json")


def _holds_a_run(folder: Path) -> bool:
    return any((folder / m).is_file() for m in RUN_MARKERS) or any(
        (sub / m).is_file() for sub in folder.iterdir() if sub.is_dir() for m in RUN_MARKERS)


def _pid_is_running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process: running
        return True
    return True


def remove_overwritten_leftovers(out: str | os.PathLike) -> list[Path]:
    """Delete what an interrupted ``--overwrite`` left beside ``out``: the old run it had renamed to
    ``.<name>.overwritten.<pid>`` and not finished deleting (skipped while that process still runs).
    Returns the folders removed."""
    target = Path(out).resolve()
    removed = []
    if not target.parent.is_dir():
        return removed
    for aside in target.parent.glob(f".{glob_escape(target.name)}.overwritten.*"):
        pid = aside.name.rsplit(".", 1)[-1]
        mine_or_gone = pid.isdigit() and (int(pid) == os.getpid() or not _pid_is_running(int(pid)))
        if aside.is_dir() and not aside.is_symlink() and mine_or_gone:
            shutil.rmtree(aside, ignore_errors=True)
            removed.append(aside)
    return removed


def clear_run_folder(out: str | os.PathLike) -> None:
    """``--overwrite``: the previous run in ``out`` is renamed aside (atomic: ``out`` never holds half of it),
    an empty ``out`` made and the old one deleted; a missing or empty ``out`` stays. An
    :class:`~vdepth.errors.OutputError` refuses a folder without :data:`RUN_MARKERS` (a user's folder,
    not a run), the current folder, one above it and the home folder."""
    out = Path(out)
    problem = writable_folder(out)
    if problem:
        raise OutputError(problem)
    if not out.is_dir() or not any(out.iterdir()):
        return
    here, target = Path.cwd().resolve(), out.resolve()
    if target == here or target in here.parents or target == Path.home().resolve():
        raise OutputError(f"--overwrite: {out} is the current folder, one above it or the home folder; "
                          f"not deleting it: choose another --out")
    if not _holds_a_run(out):
        raise OutputError(f"--overwrite: {out} holds no vdepth run (none of {', '.join(RUN_MARKERS[:4])}, ... in it "
                          f"or its sub-folders); not deleting it: choose another --out")
    aside = target.with_name(f".{target.name}.overwritten.{os.getpid()}")
    os.replace(target, aside)
    target.mkdir()
    shutil.rmtree(aside)
