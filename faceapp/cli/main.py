"""The ``faceapp`` command: one sub-command per module in :mod:`faceapp.cli.commands`.

Each command module defines ``NAME``, ``HELP``, ``ORDER`` (position in ``--help``),
``configure(parser)`` and ``run(args) -> int``. Modules import nothing heavy at import time
(numpy, scipy, trimesh, Qt and VTK are imported inside ``run``), so ``faceapp --help`` is fast.

Exit codes: 0 success, 2 usage error (argparse), 1 failure with a one-line reason on stderr.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

from faceapp import __version__

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2


def _command_modules():
    from faceapp.cli import commands

    modules = [importlib.import_module(f"{commands.__name__}.{info.name}")
               for info in pkgutil.iter_modules(commands.__path__) if not info.name.startswith("_")]
    return sorted(modules, key=lambda module: (getattr(module, "ORDER", 100), module.NAME))


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every sub-command configured."""
    parser = argparse.ArgumentParser(
        prog="faceapp",
        description="Map FACS Action Unit expressions onto any 3D face, animate and export them.",
    )
    parser.add_argument("--version", action="version", version=f"faceapp {__version__}")
    parser.add_argument("--debug", action="store_true", help="show full tracebacks on errors")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in _command_modules():
        sub = subparsers.add_parser(module.NAME, help=module.HELP, description=module.HELP)
        module.configure(sub)
        sub.set_defaults(_run=module.run)
    return parser


def one_line(text: str) -> str:
    """Collapse a message onto one line."""
    return " ".join(str(text).split())


def main(argv: list[str] | None = None) -> int:
    """Run the ``faceapp`` command line; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return EXIT_USAGE
    try:
        return int(args._run(args) or EXIT_OK)
    except KeyboardInterrupt:
        print("faceapp: interrupted", file=sys.stderr)
        return EXIT_FAILURE
    except Exception as error:  # noqa: BLE001 - the CLI's one place that turns errors into exit codes
        if args.debug:
            raise
        from faceapp.errors import FaceappError

        if isinstance(error, FaceappError):
            print(f"faceapp: error: {one_line(error)}", file=sys.stderr)
        elif isinstance(error, MemoryError):
            print("faceapp: error: out of memory", file=sys.stderr)
        elif isinstance(error, OSError):
            print(f"faceapp: error: {one_line(error)}", file=sys.stderr)
        else:
            print(f"faceapp: internal error: {type(error).__name__}: {one_line(error)} "
                  "(run with --debug for the traceback)", file=sys.stderr)
        return EXIT_FAILURE


if __name__ == "__main__":
    raise SystemExit(main())
