"""Data: the KITTI raw reader (:mod:`.kitti`), training snippets (:mod:`.snippets`), the augmentation of
sec. IV-A (:mod:`.augment`, with the occluders of :mod:`.occluder`), the stereo depth hints of
:mod:`.hints` (OpenCV's SGBM matcher, :mod:`.sgbm`), ground-truth camera trajectories (:mod:`.poses`), several roots read
as one (:mod:`.linked_root`: ``data.synthetic_mix``), and the one-off preparation steps
behind ``vdepth prepare`` (:mod:`.prepare`, :mod:`.download`). Taught in ``00_data_tour``."""
from .augment import Augment, AugmentParams
from .kitti import (DEFAULT_GT_CONVENTION, GT_CONVENTIONS, CalibError, Drive, DriveCamera, ImageReadError, KittiCalib,
                    check_split, drive_camera, find_drives, frame_id, get_drive, left_path, load_gt_depth, load_image,
                    read_calib, read_split, read_velodyne, right_path, velodyne_to_depth, write_split)
from .poses import drive_poses, pose_source
from .snippets import SnippetDataset, SnippetError, read_static_frames, snippet_motion

__all__ = [
    "Augment", "AugmentParams",
    "DEFAULT_GT_CONVENTION", "GT_CONVENTIONS", "CalibError", "Drive", "DriveCamera", "ImageReadError", "KittiCalib",
    "check_split", "drive_camera", "find_drives", "frame_id", "get_drive", "left_path", "load_gt_depth", "load_image",
    "read_calib", "read_split", "read_velodyne", "right_path", "velodyne_to_depth", "write_split",
    "drive_poses", "pose_source",
    "SnippetDataset", "SnippetError", "read_static_frames", "snippet_motion",
]
