"""The `openpano` user command: one subcommand per module, each exposing `register(subparsers)`."""
from __future__ import annotations

import argparse
import importlib
import os
import sys

SUBCOMMANDS = {
    # name: module providing register(subparsers) which sets `func` on its parser
    'calib-check': 'openpano_ros.cli.calib_check',
    'associate': 'openpano_ros.cli.associate',
    'replay': 'openpano_ros.cli.replay',
    'reindex': 'openpano_ros.cli.reindex',
    'bench': 'openpano_ros.cli.bench',
    'evaluate': 'openpano_ros.cli.evaluate',
    'bench-nodes': 'openpano_ros.cli.bench_nodes',
    'demo': 'openpano_ros.cli.demo',
    'synthetic-bag': 'openpano_ros.cli.synthetic_bag',
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='openpano', description=__doc__)
    sub = parser.add_subparsers(dest='command', required=True)
    for module_name in SUBCOMMANDS.values():
        importlib.import_module(module_name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    try:  # importing the subcommands takes a second or more: a Ctrl-C then is one line too
        args = build_parser().parse_args(argv)
    except KeyboardInterrupt:
        print('openpano: interrupted', file=sys.stderr)
        return 130
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f'openpano {args.command}: interrupted', file=sys.stderr)
        return 130
    except Exception as exc:  # user-facing: a message, no traceback (OPENPANO_DEBUG=1 shows it)
        if os.environ.get('OPENPANO_DEBUG'):
            raise
        message = str(exc) if isinstance(exc, (ValueError, OSError, KeyError)) else f'{type(exc).__name__}: {exc}'
        print(f'openpano {args.command}: error: {message}', file=sys.stderr)
        return 2


def replay_main() -> int:
    """`ros2 run openpano_ros replay ...` is `openpano replay ...`."""
    return main(['replay', *sys.argv[1:]])


if __name__ == '__main__':
    sys.exit(main())
