"""Write the procedural synthetic world (exact depth, poses, moving-object masks) in KITTI raw layout.

    python data_prep/make_synthetic.py data/synthetic --drives 2 --frames 100 --height 128 --width 416

A thin wrapper around :func:`vdepth.synthetic.make_world` (idempotent: complete drives are skipped).
"""
from __future__ import annotations

import argparse
import sys

from vdepth.synthetic import add_cli_arguments, run_cli


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_cli_arguments(parser)
    return run_cli(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
