"""Fetch KITTI raw archives: resume partial downloads, verify zips, extract, skip what is there.

Archives are named by an archive list (one URL per line, the format of
``splits/kitti_archives_to_download.txt``) or by a split file (its drives and dates become
``DATE_drive_ID_sync.zip`` and ``DATE_calib.zip`` URLs under ``base_url``). Each archive goes
through four steps, each safe to interrupt:

1. skip it when its content is already under ``out_root`` (a marker ``.downloads/NAME.done``, or the
   drive folder / calibration files the name implies);
2. download to ``NAME.part``; an existing ``.part`` is resumed with an HTTP ``Range`` request (a
   server that ignores it answers 200 and the download restarts); ``file://`` URLs resume by seeking;
3. verify the zip (central directory and every member's CRC) before anything is extracted;
4. extract into a temporary folder beside the target, check member paths stay inside it, and move
   the tree into place; then write the marker and (unless ``keep_zips``) delete the zip.
"""
from __future__ import annotations

import http.client
import os
import shutil
import time
import urllib.error
import urllib.parse
import urllib.request
import zipfile
from pathlib import Path
from typing import Callable, Iterable

from ..errors import VdepthError
from .kitti import atomic_write_text, read_split

__all__ = ["KITTI_BASE_URL", "read_archive_list", "archives_for_split", "download_file", "verify_zip",
           "extract_zip", "archive_done", "download_kitti", "DownloadError"]

KITTI_BASE_URL = "https://s3.eu-central-1.amazonaws.com/avg-kitti/raw_data"
_CHUNK = 1 << 20


class DownloadError(VdepthError, RuntimeError):
    """A download failed or produced a file that is not a valid zip."""


def read_archive_list(path: str | os.PathLike) -> list[str]:
    """URLs of an archive list file (one per line; blank lines and ``#`` comments ignored)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: archive list not found")
    urls = []
    for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if "://" not in line or not line.endswith(".zip"):
            raise ValueError(f"{path}, line {lineno}: expected an archive URL ending in .zip, got {line!r}")
        urls.append(line)
    return urls


def archives_for_split(split_path: str | os.PathLike, base_url: str = KITTI_BASE_URL) -> list[str]:
    """Calibration and drive archive URLs for every date and drive a split file names."""
    dates, drives = [], []
    for drive_rel, _, _ in read_split(split_path):
        date, drive = drive_rel.split("/")[-2:]
        if date not in dates:
            dates.append(date)
        if drive not in drives:
            drives.append(drive)
    base = base_url.rstrip("/")
    urls = [f"{base}/{d}_calib.zip" for d in dates]
    for drive in drives:
        stem = drive[: -len("_sync")] if drive.endswith("_sync") else drive
        urls.append(f"{base}/{stem}/{stem}_sync.zip")
    return urls


def _remote_size(response) -> int | None:
    length = response.headers.get("Content-Length") if hasattr(response, "headers") else None
    return int(length) if length is not None and str(length).isdigit() else None


def download_file(url: str, dest: str | os.PathLike, retries: int = 3, progress: bool = True,
                  timeout: float = 60.0, backoff_s: float = 0.5) -> Path:
    """Download ``url`` to ``dest``, resuming ``dest + '.part'`` if present; returns ``dest``.

    ``dest`` appears only once the whole file has arrived (the ``.part`` is renamed). Network errors
    are retried ``retries`` times (waiting ``backoff_s``, doubling), each retry resuming where the last stopped.
    """
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    part = dest.with_name(dest.name + ".part")
    last_error: Exception | None = None
    for attempt in range(retries + 1):
        try:
            _download_once(url, part, progress, timeout)
            os.replace(part, dest)
            return dest
        except (urllib.error.URLError, http.client.HTTPException, OSError, DownloadError) as e:
            if isinstance(e, urllib.error.HTTPError) and e.code in (403, 404):
                raise DownloadError(f"{url}: HTTP {e.code} {e.reason}") from None
            last_error = e
            if attempt < retries:
                time.sleep(min(backoff_s * 2.0 ** attempt, 10.0))
    raise DownloadError(f"{url}: download failed after {retries + 1} attempts: {last_error}")


def _download_once(url: str, part: Path, progress: bool, timeout: float) -> None:
    have = part.stat().st_size if part.exists() else 0
    parsed = urllib.parse.urlparse(url)
    if parsed.scheme == "file":
        src = Path(urllib.request.url2pathname(parsed.path))
        total = src.stat().st_size
        if have > total:
            have = 0
        with open(src, "rb") as fin, open(part, "ab" if have else "wb") as fout:
            fin.seek(have)
            _copy(fin, fout, have, total, url, progress)
        return
    request = urllib.request.Request(url, headers={"Range": f"bytes={have}-"} if have else {})
    try:
        response = urllib.request.urlopen(request, timeout=timeout)
    except urllib.error.HTTPError as e:
        if e.code == 416 and have:  # asked for bytes past the end: the .part is already complete or bogus
            part.unlink()
            raise DownloadError(f"{url}: server refused the resume range (HTTP 416); restarting") from None
        raise
    with response:
        status = getattr(response, "status", 200)
        size = _remote_size(response)
        if have and status == 206:
            mode, start, total = "ab", have, (have + size if size is not None else None)
        else:  # 200: the server sends the whole file
            mode, start, total = "wb", 0, size
        with open(part, mode) as fout:
            _copy(response, fout, start, total, url, progress)
    if total is not None and part.stat().st_size != total:
        raise DownloadError(f"{url}: got {part.stat().st_size} bytes, expected {total}")


def _copy(fin, fout, start: int, total: int | None, url: str, progress: bool) -> None:
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=total, initial=start, unit="B", unit_scale=True, desc=url.rsplit("/", 1)[-1], leave=False)
    try:
        while True:
            chunk = fin.read(_CHUNK)
            if not chunk:
                break
            fout.write(chunk)
            if bar is not None:
                bar.update(len(chunk))
    finally:
        if bar is not None:
            bar.close()


def verify_zip(path: str | os.PathLike) -> list[str]:
    """Member names of a valid zip; ``DownloadError`` naming the file if it is truncated or a CRC fails."""
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as zf:
            bad = zf.testzip()
            names = zf.namelist()
    except (zipfile.BadZipFile, OSError, EOFError) as e:
        raise DownloadError(f"{path}: not a valid zip ({e})") from None
    if bad is not None:
        raise DownloadError(f"{path}: member {bad!r} fails its CRC check")
    return names


def _merge_tree(src: Path, dst: Path) -> None:
    """Move ``src``'s entries into ``dst``: whole folders where ``dst`` lacks them, else recursively."""
    dst.mkdir(parents=True, exist_ok=True)
    for entry in src.iterdir():
        target = dst / entry.name
        if entry.is_dir() and target.is_dir():
            _merge_tree(entry, target)
        else:
            if target.is_dir():
                shutil.rmtree(target)
            os.replace(entry, target)


def extract_zip(path: str | os.PathLike, out_root: str | os.PathLike) -> list[str]:
    """Verify ``path`` and extract it under ``out_root`` through a temporary folder; returns member names."""
    path, out_root = Path(path), Path(out_root)
    names = verify_zip(path)
    out_root.mkdir(parents=True, exist_ok=True)
    tmp = out_root / f".extract-{path.stem}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    try:
        with zipfile.ZipFile(path) as zf:
            for name in names:
                target = (tmp / name).resolve()
                if not str(target).startswith(str(tmp.resolve()) + os.sep) and target != tmp.resolve():
                    raise DownloadError(f"{path}: member {name!r} would extract outside {out_root}")
            zf.extractall(tmp)
        _merge_tree(tmp, out_root)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return names


def _marker(out_root: Path, url: str) -> Path:
    return out_root / ".downloads" / (url.rsplit("/", 1)[-1] + ".done")


def archive_done(url: str, out_root: str | os.PathLike) -> bool:
    """True when the archive's content is already under ``out_root`` (marker, drive folder or calibration)."""
    out_root = Path(out_root)
    if _marker(out_root, url).exists():
        return True
    name = url.rsplit("/", 1)[-1][: -len(".zip")]
    if name.endswith("_calib"):
        date = name[: -len("_calib")]
        return all((out_root / date / f).is_file() for f in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt"))
    if name.endswith("_sync") and len(name) > 10:
        return (out_root / name[:10] / name / "image_02" / "data").is_dir()
    return False


def download_kitti(urls: Iterable[str], out_root: str | os.PathLike, keep_zips: bool = False,
                   progress: bool = True, retries: int = 3,
                   log: Callable[[str], None] | None = print) -> dict[str, list[str]]:
    """Download, verify and extract each archive into ``out_root``; returns ``{"skipped", "extracted"}`` URLs.

    Zips are kept in ``out_root/.downloads/`` while in flight (and after, with ``keep_zips``). A zip
    that fails verification is deleted and raises :class:`DownloadError`; nothing of it is extracted.
    """
    out_root = Path(out_root)
    out_root.mkdir(parents=True, exist_ok=True)
    result: dict[str, list[str]] = {"skipped": [], "extracted": []}
    log = log or (lambda s: None)
    for url in urls:
        if archive_done(url, out_root):
            result["skipped"].append(url)
            log(f"skip {url} (already in {out_root})")
            continue
        zpath = out_root / ".downloads" / url.rsplit("/", 1)[-1]
        if not zpath.exists():
            download_file(url, zpath, retries=retries, progress=progress)
        try:
            extract_zip(zpath, out_root)
        except DownloadError:
            zpath.unlink(missing_ok=True)
            raise
        atomic_write_text(_marker(out_root, url), url + "\n")
        if not keep_zips:
            zpath.unlink(missing_ok=True)
        result["extracted"].append(url)
        log(f"done {url}")
    return result
