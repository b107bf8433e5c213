"""data.synthetic_mix: the KITTI drives and the synthetic world read as one root (vdepth.data.linked_root)."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

from vdepth.config import config_from_dict
from vdepth.data.kitti import find_drives
from vdepth.data.linked_root import link_roots
from vdepth.errors import DataError


def _date_folder(root: Path, date: str) -> Path:
    d = root / date / f"{date}_drive_0000_sync"
    d.mkdir(parents=True)
    (root / date / "calib_cam_to_cam.txt").write_text("x\n")
    return d


def test_link_roots_links_each_date_folder_and_touches_no_root(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    _date_folder(a, "2011_09_26")
    _date_folder(b, "2000_01_01")
    (a / "README.md").write_text("not a date\n")
    before = sorted(str(p) for p in tmp_path.rglob("*"))
    out = Path(link_roots(tmp_path / "both", [a, b]))
    assert sorted(p.name for p in out.iterdir()) == ["2000_01_01", "2011_09_26"]
    assert all(p.is_symlink() for p in out.iterdir())
    assert (out / "2011_09_26").resolve() == (a / "2011_09_26").resolve()
    assert (out / "2000_01_01" / "2000_01_01_drive_0000_sync").is_dir()
    assert sorted(str(p) for p in tmp_path.rglob("*") if not str(p).startswith(str(out))) == before
    # made once: the same call keeps the folder (and its links) as they are
    inode = os.lstat(out / "2011_09_26").st_ino
    assert link_roots(tmp_path / "both", [a, b]) == str(out) and os.lstat(out / "2011_09_26").st_ino == inode
    # another set of roots replaces the links; the roots are untouched
    link_roots(tmp_path / "both", [a])
    assert [p.name for p in out.iterdir()] == ["2011_09_26"] and (b / "2000_01_01").is_dir()
    assert not list(tmp_path.glob(".both.tmp*"))


def test_link_roots_refuses_a_date_in_two_roots_and_roots_without_dates(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    _date_folder(a, "2011_09_26")
    _date_folder(b, "2011_09_26")
    with pytest.raises(DataError, match="2011_09_26 is in"):
        link_roots(tmp_path / "both", [a, b])
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="no date folder"):
        link_roots(tmp_path / "both", [tmp_path / "empty"])
    with pytest.raises(DataError, match="not a folder"):
        link_roots(tmp_path / "both", [tmp_path / "missing"])
    assert not (tmp_path / "both").exists()


def _kitti_like_root(tmp_path: Path) -> Path:
    """A one-drive 'KITTI' root of another date: a tiny synthetic drive renamed (its own calibration)."""
    from vdepth.synthetic import make_world

    make_world(tmp_path / "src", n_drives=1, n_frames=6, height=40, width=120, seed=3)
    root = tmp_path / "kitti"
    root.mkdir()
    (tmp_path / "src" / "2000_01_01").rename(root / "2011_01_02")
    (root / "2011_01_02" / "2000_01_01_drive_0000_sync").rename(root / "2011_01_02" / "2011_01_02_drive_0000_sync")
    calib = root / "2011_01_02" / "calib_cam_to_cam.txt"  # another camera: 1.5x the focal length, the same baseline
    lines = []
    for line in calib.read_text().splitlines():
        if line.startswith(("P_rect_02:", "P_rect_03:")):
            key, values = line.split(":")
            v = [float(x) for x in values.split()]
            v[0], v[3], v[5] = 1.5 * v[0], 1.5 * v[3], 1.5 * v[5]
            line = f"{key}: " + " ".join(f"{x:.6e}" for x in v)
        lines.append(line)
    calib.write_text("\n".join(lines) + "\n")
    return root


def test_synthetic_mix_trains_on_both_roots_with_their_own_calibration(tmp_path):
    from vdepth.runs import data_root
    from vdepth.training.datasets import build_datasets, snippet_info

    root = _kitti_like_root(tmp_path)
    cfg = config_from_dict({
        "data": {"root": str(root), "train_drives": ["2011_01_02_drive_0000_sync"], "val_fraction": 0.0, "height": 32,
                 "width": 96, "augment": False, "synthetic_mix": 2, "synthetic_frames": 5, "synthetic_height": 32,
                 "synthetic_width": 96},
        "runtime": {"out_dir": str(tmp_path / "run")}})
    train, val = build_datasets(cfg)
    drives = {snippet_info(train, i)[0].split("/")[-1] for i in range(len(train))}
    assert drives == {"2011_01_02_drive_0000_sync", "2000_01_01_drive_0000_sync", "2000_01_01_drive_0001_sync"}
    assert val is None
    linked = Path(data_root(cfg))
    assert linked == tmp_path / "run" / "synthetic_world_with_kitti"
    assert sorted(d.name for d in find_drives(linked)) == sorted(drives)
    # each drive keeps its own calibration: the 'KITTI' drive's focal length is 1.5x the world's, the baseline equal
    by_drive = {}
    for i in range(len(train)):
        by_drive.setdefault(snippet_info(train, i)[0].split("/")[-1], train[i])
    kitti, world = by_drive["2011_01_02_drive_0000_sync"], by_drive["2000_01_01_drive_0000_sync"]
    assert float(kitti["K"][0, 0]) == pytest.approx(1.5 * float(world["K"][0, 0]), rel=1e-5)
    assert float(kitti["baseline"]) == pytest.approx(float(world["baseline"]), rel=1e-5)
    # nothing was written into the KITTI root
    assert sorted(p.name for p in root.iterdir()) == ["2011_01_02"]


def test_synthetic_mix_is_refused_where_it_means_nothing():
    with pytest.raises(ValueError, match="synthetic_mix"):
        config_from_dict({"data": {"root": "synthetic", "synthetic_mix": 2}})
    with pytest.raises(ValueError, match="synthetic_mix"):
        config_from_dict({"data": {"root": "/data/kitti", "synthetic_mix": -1}})
    with pytest.raises(ValueError, match="synthetic_mix"):
        config_from_dict({"data": {"root": "/data/kitti", "synthetic_mix": 1, "train_split": "eigen.txt"}})
