#!/usr/bin/env python
"""Download and extract KITTI raw archives named by an archive list or a split file.

    python data_prep/download_kitti.py --archives splits/kitti_archives_to_download.txt --out ~/kitti_raw
    python data_prep/download_kitti.py --split splits/eigen_test_files.txt --out ~/kitti_raw

Resumes partial downloads (HTTP Range), verifies each zip before extracting, skips archives already
extracted. Same as ``vdepth prepare download``; the work is :mod:`vdepth.data.download`.
"""
import sys

from vdepth.data.prepare import main

if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:], action="download"))
