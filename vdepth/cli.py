"""The ``vdepth`` command: ``vdepth prepare | train | evaluate | predict | ablate | demo``.

Each sub-command lives in the module that owns the work; that module exposes
``add_cli_arguments(parser)`` and ``run_cli(args) -> int``. This file only dispatches, and imports
a module only when its command is run (so ``vdepth --help`` stays fast).

One error path: an error a user can cause (:class:`vdepth.errors.VdepthError` -- a config, input,
data, checkpoint, device or output error -- or an ``OSError`` of the file system) becomes the line
``vdepth <command>: <message>`` on stderr and exit status 2; ``--debug`` shows its traceback. Any other
exception is a bug and keeps its traceback. SIGTERM is handled like SIGINT (the same clean-up: ``finally``
blocks remove temporary files) and exits 143 (128 + 15); SIGINT exits 130.
"""
from __future__ import annotations

import argparse
import importlib
import signal
import sys
import traceback

from .errors import VdepthError

COMMANDS = {
    "prepare": ("vdepth.data.prepare", "prepare data: resize KITTI drives into snippets, export LiDAR ground truth, write the synthetic world"),
    "train": ("vdepth.train", "train depth + pose networks from a TOML config"),
    "evaluate": ("vdepth.evaluate", "evaluate a checkpoint against LiDAR or exact ground truth"),
    "predict": ("vdepth.predict", "image, folder or video -> disparity images and metric depth"),
    "ablate": ("vdepth.ablate", "train and evaluate the ablations with one budget and seed"),
    "demo": ("vdepth.demo", "the main job: prepare, train, evaluate, write a report"),
}

EXIT_USER_ERROR = 2
EXIT_SIGINT = 130
EXIT_SIGTERM = 143


class Terminated(KeyboardInterrupt):
    """Raised in the main thread by SIGTERM, so that it unwinds (and cleans up) as SIGINT does."""


_got_sigterm = False


def _on_sigterm(signum, frame):
    global _got_sigterm
    _got_sigterm = True
    raise Terminated("SIGTERM")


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


def _one_line(exc: BaseException) -> str:
    """The message of a user error on one line (an ``OSError`` as ``strerror: filename``)."""
    if isinstance(exc, OSError) and not isinstance(exc, VdepthError) and exc.strerror:
        text = f"{exc.filename}: {exc.strerror}" if exc.filename else exc.strerror
    else:
        text = str(exc) or type(exc).__name__
    return "; ".join(line.strip() for line in text.splitlines() if line.strip())


def main(argv: list[str] | None = None) -> int:
    if argv is not None:
        sys.argv = [sys.argv[0], *argv]
    args = build_parser().parse_args()
    previous = None
    try:
        previous = signal.signal(signal.SIGTERM, _on_sigterm)
    except ValueError:  # not the main thread
        pass
    try:
        module = importlib.import_module(COMMANDS[args.command][0])
        rc = int(module.run_cli(args) or 0)
        # a command that caught the interrupt itself (demo, ablate) reports 130; SIGTERM's is 143
        return EXIT_SIGTERM if _got_sigterm and rc == EXIT_SIGINT else rc
    except Terminated:
        print(f"vdepth {args.command}: stopped by SIGTERM", file=sys.stderr)
        return EXIT_SIGTERM
    except KeyboardInterrupt:
        print(f"vdepth {args.command}: interrupted", file=sys.stderr)
        return EXIT_SIGINT
    except (VdepthError, OSError) as exc:
        if args.debug:
            traceback.print_exc()
        print(f"vdepth {args.command}: {_one_line(exc)}", file=sys.stderr)
        return EXIT_USER_ERROR
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    raise SystemExit(main())
