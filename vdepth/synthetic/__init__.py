"""A procedural stereo-video driving world rendered exactly, written in the KITTI raw layout.

Every pixel is one ray (through the pixel centre, ``geometry`` conventions) cast against analytic
primitives, so depth, poses and moving-object masks are exact, and eq. 1-7 can be checked against
truth (tests/test_synthetic.py does). Taught in ``00_data_tour``. All lengths in metres.

Modules, one job each:

* ``road``: the road's cross-section and its centreline (straights and circular arcs);
* ``scene``: the camera rig (KITTI's intrinsics, height and baseline), the trajectory and the
  objects of one drive (:func:`build_drive`), none of which depends on the image size;
* ``raycast``: the first hit and exact depth of every pixel's ray;
* ``textures`` and ``shading``: band-limited procedural albedo, box-filtered over each pixel's
  footprint, and Lambertian shading (one sun, ambient, no shadows);
* ``render``: one view (:func:`render_view`) or a whole drive (:func:`render_sequence`) in memory;
* ``kitti_layout``: one drive's files (:func:`write_drive`, :func:`write_calib`, pose files);
* ``world``: a whole world of drives on disk (:func:`make_world`), idempotent and parallel;
* ``cli``: the command line (``data_prep/make_synthetic.py``, ``vdepth prepare synthetic``).

Frames: the world frame is camera 02 (left) at frame 0, x right, y down, z forward; the ground
is the plane ``y = CAMERA_HEIGHT_M``. Camera 03 (right) is camera 02 moved by ``+baseline`` along
its x axis: ``T_cam02_cam03 = [I | (b, 0, 0)]``. Poses are ``T_world_cam02`` (maps camera points
into the world), the KITTI odometry convention; relative motion is ``T_src_tgt = inv(T_world_src)
@ T_world_tgt``. Depth is ``z`` along the optical axis of the camera that sees it.
"""
from __future__ import annotations

from .cli import add_cli_arguments, run_cli
from .kitti_layout import (DATE, FORMAT_VERSION, drive_is_complete, drive_name, read_poses, write_calib,
                           write_drive, write_poses)
from .render import RenderedView, SyntheticSequence, render_sequence, render_view
from .scene import BASELINE_M, CAMERA_HEIGHT_M, DriveScene, build_drive, intrinsics_for_size
from .world import make_world

__all__ = [
    "DATE",
    "CAMERA_HEIGHT_M",
    "BASELINE_M",
    "FORMAT_VERSION",
    "intrinsics_for_size",
    "DriveScene",
    "RenderedView",
    "SyntheticSequence",
    "build_drive",
    "render_view",
    "render_sequence",
    "drive_name",
    "write_calib",
    "write_poses",
    "read_poses",
    "write_drive",
    "drive_is_complete",
    "make_world",
    "add_cli_arguments",
    "run_cli",
]
