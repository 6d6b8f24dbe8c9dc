"""Entry point of the ``vorslam`` command: builds the parser from the command modules."""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import sys
from collections.abc import Sequence

import vorslam.cli
from vorslam._version import __version__
from vorslam.errors import VorSLAMError
from vorslam.threads import BLAS_THREAD_VARIABLES

# Every module of this package that defines ``register(subparsers)`` adds one sub-command
# and sets ``func`` (called with the parsed arguments, returns the exit code). Modules
# import their heavy dependencies inside ``func``, so ``vorslam --help`` stays fast.
# Commands are listed in this order in ``--help``; others follow alphabetically.
COMMAND_ORDER = (
    "demo", "info", "simulate", "corners", "plot_scan", "run", "eval", "plot", "bench",
    "perturb", "batch", "config_cmd",
)


def _command_modules() -> list[str]:
    found = sorted(
        info.name for info in pkgutil.iter_modules(vorslam.cli.__path__)
        if not info.name.startswith("_") and info.name not in ("main", "common")
    )
    rank = {name: k for k, name in enumerate(COMMAND_ORDER)}
    return sorted(found, key=lambda name: (rank.get(name, len(rank)), name))


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``vorslam`` command with every sub-command registered."""
    parser = argparse.ArgumentParser(
        prog="vorslam",
        description="2D laser SLAM with a Voronoi-partitioned map of corner features and "
        "dense local maps (Guo et al. 2011).",
    )
    parser.add_argument("--version", action="version", version=f"vorslam {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _command_modules():
        module = importlib.import_module(f"vorslam.cli.{name}")
        register = getattr(module, "register", None)
        if register is not None:
            register(subparsers)
    return parser



def single_threaded_blas() -> None:
    """Ask BLAS for one thread unless the user chose otherwise (must run before numpy loads).

    The matrices of a 2D SLAM step are small: a multi-threaded BLAS was measured 5-10x
    slower on them (thread start-up and contention), worse on a shared machine
    (:mod:`vorslam.threads`). One run uses one core; batch runs parallelise across runs.
    """
    for variable in BLAS_THREAD_VARIABLES:
        os.environ.setdefault(variable, "1")


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``vorslam`` command; returns the process exit code."""
    single_threaded_blas()
    parser = build_parser()
    args, unknown = parser.parse_known_args(argv)
    if unknown:
        _unrecognized(parser, args, unknown)
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    try:
        return int(args.func(args) or 0)
    except VorSLAMError as error:
        print(f"vorslam {args.command}: error: {error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"vorslam {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
    except OSError as error:
        # The file system said no (a folder that is missing, read-only, full): its own
        # words and the file are the whole story, a traceback adds nothing.
        from vorslam.io.rundir import describe_os_error

        print(f"vorslam {args.command}: error: {describe_os_error(error, '.')}",
              file=sys.stderr)
        return 1


def _subparser(parser: argparse.ArgumentParser, command: str | None
               ) -> argparse.ArgumentParser:
    """The parser of sub-command ``command`` (the top-level parser if there is none)."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction) and command in action.choices:
            return action.choices[command]
    return parser


def _unrecognized(parser: argparse.ArgumentParser, args: argparse.Namespace,
                  unknown: list[str]) -> None:
    """Exit with the sub-command's usage and, for a mistyped option, the nearest one."""
    import difflib

    command = getattr(args, "command", None)
    sub = _subparser(parser, command)
    options = [o for action in sub._actions for o in action.option_strings
               if o.startswith("--")]
    hints = []
    for token in unknown:
        if token.startswith("-"):
            close = difflib.get_close_matches(token.split("=", 1)[0], options, n=1,
                                              cutoff=0.6)
            if close:
                hints.append(f"{token.split('=', 1)[0]}: did you mean {close[0]}?")
    sub.error(f"unrecognized arguments: {' '.join(unknown)}"
              + (f" ({'; '.join(hints)})" if hints else ""))


if __name__ == "__main__":
    sys.exit(main())
