"""ROS 2 topic-name rules for the image topics of a camchain, without importing rclpy.

The rules are those rcl and rmw apply when a node subscribes (rcl_validate_topic_name, then
rmw_validate_full_topic_name of the expanded name): letters, digits, '_' and '/'; no token starts
with a digit; no '//'; no trailing '/'; at most 247 characters once made absolute. Private
('~') and substitution ('{node}') names are refused as well: they expand to a different topic in
each node, so camera_group and the stitcher would not meet on them.
"""
from __future__ import annotations

import re

MAX_FULL_NAME_LENGTH = 247  # RMW_TOPIC_MAX_NAME_LENGTH (255 - 8)
_ALLOWED = re.compile(r'[A-Za-z0-9_/]')


def topic_name_problem(name: str) -> str | None:
    """None when `name` is a valid, node-independent ROS 2 topic name, else what is wrong with it."""
    if not name:
        return 'empty topic name'
    for index, char in enumerate(name):
        if not _ALLOWED.fullmatch(char):
            if char in '~{}':
                return (f'{name!r} is not a plain topic name: {char!r} (private or substitution names '
                        'expand differently in each node)')
            return (f'{name!r} is not a ROS topic name: character {char!r} at {index} '
                    "(letters, digits, '_' and '/' only)")
    if name.endswith('/'):
        return f'{name!r} is not a ROS topic name: it ends with /'
    if '//' in name:
        return f"{name!r} is not a ROS topic name: repeated '/'"
    if any(token[:1].isdigit() for token in name.split('/')):
        return f'{name!r} is not a ROS topic name: a token starts with a digit'
    if len(name.lstrip('/')) + 1 > MAX_FULL_NAME_LENGTH:
        return f'topic name of {len(name)} characters is longer than ROS allows ({MAX_FULL_NAME_LENGTH})'
    return None
