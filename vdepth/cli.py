"""The ``vdepth`` command: ``vdepth prepare | train | evaluate | predict | export | ablate | demo``.

Each sub-command lives in the module that owns the work; that module exposes
``add_cli_arguments(parser)`` and ``run_cli(args) -> int``. This file only dispatches, and imports
a module only when its command is run (so ``vdepth --help`` stays fast).
"""
from __future__ import annotations

import argparse
import importlib
import sys

COMMANDS = {
    "prepare": ("vdepth.data.prepare", "prepare data: resize KITTI drives into snippets, export LiDAR ground truth, write the synthetic world"),
    "train": ("vdepth.train", "train depth + pose networks from a TOML config"),
    "evaluate": ("vdepth.evaluate", "evaluate a checkpoint against LiDAR or exact ground truth"),
    "predict": ("vdepth.predict", "image, folder or video -> disparity images and metric depth"),
    "export": ("vdepth.export", "a checkpoint's depth network -> ONNX (for predict --backend onnxruntime)"),
    "ablate": ("vdepth.ablate", "train and evaluate the ablations with one budget and seed"),
    "demo": ("vdepth.demo", "the main job: prepare, train, evaluate, write a report"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vdepth", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    argv = sys.argv[1:]
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        # Only the module of the command being run is imported to add its arguments.
        if name in argv[:1]:
            importlib.import_module(module).add_cli_arguments(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    if argv is not None:
        sys.argv = [sys.argv[0], *argv]
    args = build_parser().parse_args()
    module = importlib.import_module(COMMANDS[args.command][0])
    return int(module.run_cli(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
