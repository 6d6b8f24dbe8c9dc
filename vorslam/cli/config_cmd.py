"""``vorslam config``: print the configuration (every parameter, unit and meaning) as TOML."""

from __future__ import annotations

import argparse
import sys

from vorslam.cli.common import add_config_options, config_from_args


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "config", help="print every parameter with its default, unit and meaning",
        description="Print the configuration as TOML that --config accepts. With --config "
                    "and --set, prints the configuration they give.")
    parser.add_argument("--dump", action="store_true",
                        help="print every parameter with unit and meaning (the default action)")
    parser.add_argument("-o", "--output", metavar="FILE", help="write to FILE instead of stdout")
    add_config_options(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vorslam.config import dump_config

    text = dump_config(config_from_args(args))
    if args.output:
        with open(args.output, "w", encoding="utf-8") as out:
            out.write(text)
    else:
        sys.stdout.write(text)
    return 0
