"""The navigation command-line options of `associate` and `replay`, derived from the navigation
settings table (core.navigation.options, also nav_bridge's parameters)."""
from __future__ import annotations

import argparse

from openpano_ros.core.navigation.options import NAVIGATION_SETTINGS
from openpano_ros.core.pipeline.settings import Setting


def add_cli_options(parser, settings: tuple[Setting, ...] = NAVIGATION_SETTINGS) -> None:
    """One option per setting with a `cli` flag: its type, default, choices and description; a
    value outside the setting's range is an argparse error naming the flag."""
    for setting in settings:
        if setting.cli is None:
            continue

        def parse(text: str, setting: Setting = setting, cli: str = setting.cli):
            try:
                return setting.check(float(text) if setting.kind is float else setting.kind(text), cli)
            except ValueError as exc:  # argparse names the flag: 'argument --max-gap: max_gap_s: must be ...'
                raise argparse.ArgumentTypeError(str(exc).removeprefix(f'{cli}: ')) from None
        parser.add_argument(setting.cli, type=parse, default=setting.default, choices=setting.choices,
                            help=f'{setting.description} (default {setting.default})')
