"""Bounded, strict YAML for calibration files.

A camchain is a few kilobytes of plain mappings and lists. Before the file is built into Python
objects its event stream is checked, so hostile or broken files fail fast with one line naming
the file and the key path (``cam0.rostopic``, ``cam2.intrinsics[0]``):
- at most `MAX_FILE_BYTES`, UTF-8 text without NUL bytes;
- nesting at most `MAX_DEPTH` levels (the YAML composer recurses per level);
- aliases allowed, but the document expanded through them weighs at most `MAX_EXPANDED`
  (a scalar weighs 1 + its length, a collection 1), so an alias bomb stops at its first levels;
- no key twice in one mapping (YAML would keep the last silently), plain scalar keys only.
"""
from __future__ import annotations

import reprlib
from pathlib import Path

import yaml

MAX_FILE_BYTES = 1 << 20
MAX_DEPTH = 32
MAX_EXPANDED = 1 << 20
_LOADER = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)
_SHOW = reprlib.Repr()
_SHOW.maxstring = _SHOW.maxother = 40


class CalibrationError(ValueError):
    """A calibration that cannot be used; the message is one line naming the file, camera and key."""


def show(value: object) -> str:
    """A short, bounded repr of a YAML value for error messages."""
    return _SHOW.repr(value)


def key_path(parts: list[str | int]) -> str:
    """``cam2.intrinsics[0]`` from ['cam2', 'intrinsics', 0]."""
    text = ''
    for part in parts:
        text += f'[{part}]' if isinstance(part, int) else (f'.{part}' if text else str(part))
    return text


def _yaml_problem(exc: yaml.YAMLError) -> str:
    mark = getattr(exc, 'problem_mark', None)
    problem = getattr(exc, 'problem', None) or ' '.join(str(exc).split())
    where = f'line {mark.line + 1}, column {mark.column + 1}: ' if mark is not None else ''
    return f'{where}{problem}'


class _Frame:
    """An open mapping or sequence while the event stream is checked."""

    def __init__(self, mapping: bool, path: list[str | int], anchor: str | None, weight_at_start: int) -> None:
        self.mapping, self.path, self.anchor, self.weight_at_start = mapping, path, anchor, weight_at_start
        self.expect_key, self.key, self.index = True, '', 0
        self.key_lines: dict[str, int] = {}


class _EventCheck:
    """Depth, alias expansion, duplicate and non-scalar keys, from the parser's event stream."""

    def __init__(self, where: str) -> None:
        self.where = where
        self.frames: list[_Frame] = []
        self.anchors: dict[str, int] = {}
        self.weight = 0

    def run(self, text: str) -> None:
        try:
            for event in yaml.parse(text, Loader=_LOADER):
                self.event(event)
        except yaml.YAMLError as exc:
            if 'nesting depth' not in str(exc):
                raise
            # libyaml stops at its own depth limit, scanning ahead of the events it has delivered
            top = self.frames[-1] if self.frames else None
            path = [] if top is None else top.path + ([top.key] if top.mapping and not top.expect_key else [])
            raise self.error(path, f'nested deeper than {MAX_DEPTH} levels') from None

    def error(self, path: list[str | int], message: str) -> CalibrationError:
        located = key_path(path) if len(path) <= 6 else key_path(path[:6]) + '...'
        return CalibrationError(f'{self.where}: {located + ": " if located else ""}{message}')

    def event(self, event: yaml.Event) -> None:
        if isinstance(event, (yaml.MappingEndEvent, yaml.SequenceEndEvent)):
            frame = self.frames.pop()
            if frame.anchor is not None:
                self.anchors[frame.anchor] = self.weight - frame.weight_at_start
            return
        if not isinstance(event, yaml.NodeEvent):
            return
        path = self.node_path(event)
        if isinstance(event, yaml.AliasEvent):
            if event.anchor not in self.anchors:
                raise self.error(path, f'alias *{event.anchor} refers to no complete anchor before it')
            self.weight += self.anchors[event.anchor]
        elif isinstance(event, yaml.ScalarEvent):
            self.weight += 1 + len(event.value)
            if event.anchor is not None:
                self.anchors[event.anchor] = 1 + len(event.value)
        else:
            self.weight += 1
            self.frames.append(_Frame(isinstance(event, yaml.MappingStartEvent), path, event.anchor,
                                      self.weight - 1))
            if len(self.frames) > MAX_DEPTH:
                raise self.error(path, f'nested deeper than {MAX_DEPTH} levels')
        if self.weight > MAX_EXPANDED:
            raise self.error(path, f'the aliases expand the document beyond {MAX_EXPANDED} values '
                                   '(an alias bomb?); refused')

    def node_path(self, event: yaml.NodeEvent) -> list[str | int]:
        """Path of the node `event` starts; a mapping key is checked and registered."""
        if not self.frames:
            return []
        parent = self.frames[-1]
        if not parent.mapping:
            parent.index += 1
            return [*parent.path, parent.index - 1]
        if not parent.expect_key:
            parent.expect_key = True
            return [*parent.path, parent.key]
        if not isinstance(event, yaml.ScalarEvent):
            raise self.error(parent.path, f'mapping keys must be plain values (line {event.start_mark.line + 1})')
        key, line = event.value, event.start_mark.line + 1
        if key in parent.key_lines:
            raise self.error([*parent.path, key], f'duplicate key (lines {parent.key_lines[key]} and {line}); '
                                                  'each key may appear once')
        parent.key_lines[key], parent.key, parent.expect_key = line, key, False
        return [*parent.path, key]


def load_yaml_file(path: str | Path, what: str = 'calibration') -> tuple[object, bytes]:
    """Parsed content and raw bytes of a small YAML file; CalibrationError (one line) otherwise."""
    path = Path(path)
    try:
        with open(path, 'rb') as f:
            raw = f.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise CalibrationError(f'{path}: cannot read {what} ({exc.strerror})') from None
    if len(raw) > MAX_FILE_BYTES:
        raise CalibrationError(f'{path}: larger than {MAX_FILE_BYTES >> 20} MiB; not a {what} file')
    try:
        text = raw.decode('utf-8-sig')
    except UnicodeDecodeError as exc:
        raise CalibrationError(f'{path}: not a text file (byte 0x{raw[exc.start]:02x} at offset {exc.start} '
                               f'is not UTF-8); expected a YAML {what}') from None
    if '\0' in text:
        raise CalibrationError(f'{path}: not a text file (NUL byte at offset {raw.index(0)}); '
                               f'expected a YAML {what}')
    try:
        _EventCheck(str(path)).run(text)
        return yaml.load(text, Loader=_LOADER), raw
    except yaml.YAMLError as exc:
        raise CalibrationError(f'{path}: not valid YAML ({_yaml_problem(exc)})') from None
    except CalibrationError:
        raise
    except (ValueError, TypeError, OverflowError) as exc:  # constructors of tagged scalars (!!timestamp ...)
        raise CalibrationError(f'{path}: not valid YAML ({" ".join(str(exc).split())})') from None
