"""The ``limbscan`` command line: one sub-command per module in ``limbscan.commands``."""

from __future__ import annotations

import argparse
import logging
import sys
import traceback
from collections.abc import Sequence

from limbscan import __version__
from limbscan.commands import COMMANDS
from limbscan.errors import FileSystemError, LimbscanError
from limbscan.logs import setup_console

log = logging.getLogger(__name__)


def build_parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help="show debug logging and full tracebacks on errors")
    parser = argparse.ArgumentParser(
        prog="limbscan",
        description="Residual-limb photogrammetry: video/photos of a limb on an ArUco base "
                    "to a metric, smoothed mesh with volume and perimeters; and validation "
                    "of meshes against a reference.",
        parents=[common],
    )
    parser.add_argument("--version", action="version", version=f"limbscan {__version__}",
                        help="print the version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in COMMANDS:
        module.add_parser(sub, common)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    debug = bool(getattr(args, "debug", False))
    setup_console(debug)
    try:
        code: int = args.func(args)
        return code
    except LimbscanError as exc:
        return _fail(exc, debug)
    except OSError as exc:
        return _fail(FileSystemError.from_os_error(exc), debug)
    except MemoryError:
        return _fail(LimbscanError("out of memory",
                                   "close other programs, or lower the image sizes "
                                   "(frames.max_side, dense.max_image_size)"), debug)
    except KeyboardInterrupt:
        print("limbscan: interrupted; rerun the same command to resume", file=sys.stderr)
        return 130
    except Exception as exc:  # a bug: one line, the traceback with --debug
        err = LimbscanError(f"internal error: {type(exc).__name__}: {exc}",
                            "rerun with --debug for the traceback and report it")
        err.exit_code = 70
        return _fail(err, debug)


def _fail(exc: LimbscanError, debug: bool) -> int:
    if debug:
        traceback.print_exc()
    print(f"limbscan: error: {exc.one_line()}", file=sys.stderr)
    return exc.exit_code


if __name__ == "__main__":
    sys.exit(main())
