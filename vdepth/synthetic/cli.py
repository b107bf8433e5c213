"""Command line of the synthetic world (``data_prep/make_synthetic.py``; ``vdepth prepare synthetic``)."""
from __future__ import annotations

import argparse

from ..errors import InputError, check_finite
from .world import make_world


def add_cli_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of the synthetic-world command."""
    parser.add_argument("out_root", help="folder that receives DATE/DATE_drive_XXXX_sync (KITTI raw layout)")
    parser.add_argument("--drives", type=int, default=2, help="number of drives (default 2)")
    parser.add_argument("--frames", type=int, default=100, help="frames per drive (default 100)")
    parser.add_argument("--height", type=int, default=128, help="image height in pixels (default 128)")
    parser.add_argument("--width", type=int, default=416, help="image width in pixels (default 416)")
    parser.add_argument("--seed", type=int, default=0, help="world seed (default 0)")
    parser.add_argument("--moving", type=int, default=3, help="independently moving cars per drive (default 3)")
    parser.add_argument("--blur-px", type=float, default=1.5, help="texture filter width in pixels (default 1.5)")
    parser.add_argument("--workers", type=int, default=1, help="drives written in parallel processes (default 1)")


def check_cli_values(args: argparse.Namespace) -> None:
    """An :class:`~vdepth.errors.InputError` naming the option of an impossible value (before anything is written)."""
    for option, value, minimum in (("--drives", args.drives, 1), ("--frames", args.frames, 1), ("--height", args.height, 2),
                                   ("--width", args.width, 2), ("--moving", args.moving, 0), ("--workers", args.workers, 1)):
        if value < minimum:
            raise InputError(f"{option}: expected an integer >= {minimum}, got {value}")
    if check_finite("--blur-px", args.blur_px) < 0:
        raise InputError(f"--blur-px: expected a width in pixels >= 0, got {args.blur_px}")


def run_cli(args: argparse.Namespace) -> int:
    """Write the world described by ``args``; print one line per drive."""
    check_cli_values(args)
    make_world(args.out_root, n_drives=args.drives, n_frames=args.frames, height=args.height, width=args.width,
               seed=args.seed, n_moving=args.moving, blur_px=args.blur_px, progress=True,
               workers=args.workers)
    return 0
