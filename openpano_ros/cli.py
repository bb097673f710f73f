"""The `openpano` user command: one subcommand per module, each exposing `register(subparsers)`."""
from __future__ import annotations

import argparse
import importlib
import sys

SUBCOMMANDS = {
    # name: module providing register(subparsers) which sets `func` on its parser
    'calib-check': 'openpano_ros.calib_check',
    'associate': 'openpano_ros.associate',
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='openpano', description=__doc__)
    sub = parser.add_subparsers(dest='command', required=True)
    for module_name in SUBCOMMANDS.values():
        importlib.import_module(module_name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError, KeyError) as exc:
        print(f'openpano {args.command}: error: {exc}', file=sys.stderr)
        return 2


def replay_main() -> int:
    """`ros2 run openpano_ros replay ...` is `openpano replay ...`."""
    return main(['replay', *sys.argv[1:]])


if __name__ == '__main__':
    sys.exit(main())
