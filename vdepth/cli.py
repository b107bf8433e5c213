"""The ``vdepth`` command: ``vdepth prepare | train | evaluate | adapt | predict | export | ablate | crossval | demo``.

Each sub-command lives in the module that owns the work; that module exposes
``add_cli_arguments(parser)`` and ``run_cli(args) -> int``. This file only dispatches, and imports
a module only when its command is run (so ``vdepth --help`` stays fast).

One error path (:func:`vdepth.errors.run_command`): an error a user can cause
(:class:`vdepth.errors.VdepthError` -- a config, input, data, checkpoint, device or output error -- or
an ``OSError`` of the file system) becomes the line ``vdepth <command>: <message>`` on stderr and exit
status 2; ``vdepth --debug <command>`` shows its traceback. Any other exception is a bug and keeps its
traceback. SIGTERM is handled like SIGINT (the same clean-up: ``finally`` blocks remove temporary
files) and exits 143 (128 + 15); SIGINT exits 130.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from .errors import run_command

COMMANDS = {
    "prepare": ("vdepth.data.prepare", "prepare data: resize KITTI drives into snippets, export LiDAR ground truth, write the synthetic world"),
    "train": ("vdepth.train", "train depth + pose networks from a TOML config"),
    "evaluate": ("vdepth.evaluate", "evaluate a checkpoint against LiDAR or exact ground truth"),
    "adapt": ("vdepth.adapt", "adapt checkpoints on a drive's own left video before predicting it (test-time, beyond the paper)"),
    "predict": ("vdepth.predict", "image, folder or video -> disparity images and metric depth"),
    "export": ("vdepth.export", "a checkpoint's depth network -> ONNX (for predict --backend onnxruntime)"),
    "ablate": ("vdepth.ablate", "train and evaluate the ablations with one budget and seed"),
    "crossval": ("vdepth.crossval", "leave one stereo drive out: train on the others, score it and the extra drives"),
    "demo": ("vdepth.demo", "the main job: prepare, train, evaluate, write a report"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vdepth", description=__doc__.splitlines()[0])
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error instead of one line")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    argv = [a for a in sys.argv[1:] if a != "--debug"]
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
    return run_command(args.command, lambda: module.run_cli(args), debug=args.debug)


if __name__ == "__main__":
    raise SystemExit(main())
