"""Spherical metadata of an MP4 file: a small ISOBMFF box reader/writer of the project.

Google's spatial-media specifications describe two generations, both written here:

- Spherical Video V2: in the video sample entry (``avc1`` / ``hvc1`` ...), after the codec
  configuration box, a ``st3d`` FullBox (stereo_mode 0, monoscopic) and a ``sv3d`` box holding
  ``svhd`` (metadata source, a null-terminated UTF-8 string) and ``proj`` with ``prhd`` (pose
  yaw / pitch / roll, 16.16 fixed point degrees) and ``equi`` (projection bounds top / bottom /
  left / right, 0.32 fixed point fractions cropped from each edge);
- V1: a ``uuid`` box with UUID ``ffcc8263-f855-4a93-8814-587a02521fdd`` in the track (``trak``)
  whose payload is the GSpherical RDF/XML (Spherical, Stitched, StitchingSoftware,
  ProjectionType equirectangular, ...).

`inject_spherical` rewrites the ``moov`` box of a finished file. When ``moov`` is the last box
(FFmpeg's default layout, ``mdat`` first) it is rewritten in place and the media data is not
touched. When it comes before an ``mdat`` (a "fast start" file), the file is copied with the new
``moov`` and every chunk offset (``stco`` / ``co64``) moved by the size difference (``stco``
becomes ``co64`` where an offset would no longer fit 32 bits).

The ERP convention of the project (core.geometry.erp: the centre column looks forward, the top
row up, longitude increasing to the right) is the default pose of the specification's ``equi``
projection, so the pose is zero; a vertical span below 180 degrees is written as equal crops at
the top and bottom.
"""
from __future__ import annotations

import os
import struct
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from xml.sax.saxutils import escape

SPHERICAL_V1_UUID = bytes.fromhex('ffcc8263f8554a938814587a02521fdd')
# boxes that hold only boxes
CONTAINERS = {b'moov', b'trak', b'mdia', b'minf', b'stbl', b'edts', b'dinf', b'udta', b'mvex', b'sv3d',
              b'proj', b'moof', b'traf'}
# visual sample entries: 78 bytes of fields (SampleEntry 8 + VisualSampleEntry 70), then boxes
VISUAL_ENTRIES = {b'avc1', b'avc2', b'avc3', b'avc4', b'hvc1', b'hev1', b'mp4v', b'av01', b'vp09'}
VISUAL_ENTRY_FIELDS = 78
CODEC_CONFIGS = {b'avcC', b'hvcC', b'esds', b'av1C', b'vpcC'}
V2_BOXES = {b'st3d', b'sv3d'}


@dataclass
class Box:
    """One box: a leaf keeps its payload; a container its leading fields (`head`) and children."""

    type: bytes
    payload: bytes = b''
    head: bytes = b''
    children: list[Box] | None = None

    def find(self, kind: bytes) -> list[Box]:
        return [c for c in self.children or () if c.type == kind]

    def walk(self):
        yield self
        for child in self.children or ():
            yield from child.walk()

    def body(self) -> bytes:
        if self.children is None:
            return self.payload
        return self.head + b''.join(c.serialize() for c in self.children)

    def serialize(self) -> bytes:
        body = self.body()
        if len(body) + 8 <= 0xFFFFFFFF:
            return struct.pack('>I4s', len(body) + 8, self.type) + body
        return struct.pack('>I4sQ', 1, self.type, len(body) + 16) + body


def full_box(kind: bytes, payload: bytes, version: int = 0, flags: int = 0) -> Box:
    return Box(kind, struct.pack('>I', (version << 24) | flags) + payload)


def parse_boxes(data: bytes, offset: int = 0, end: int | None = None) -> list[Box]:
    """The boxes of data[offset:end] (nested where the type is known to hold boxes)."""
    end = len(data) if end is None else end
    boxes = []
    while offset + 8 <= end:
        size, kind = struct.unpack_from('>I4s', data, offset)
        header = 8
        if size == 1:
            if offset + 16 > end:
                raise ValueError(f'truncated 64-bit size of box {kind!r}')
            size = struct.unpack_from('>Q', data, offset + 8)[0]
            header = 16
        elif size == 0:
            size = end - offset
        if size < header or offset + size > end:
            raise ValueError(f'box {kind!r} at {offset}: size {size} outside its parent')
        start, stop = offset + header, offset + size
        if kind in CONTAINERS:
            box = Box(kind, children=parse_boxes(data, start, stop))
        elif kind == b'stsd':
            box = Box(kind, head=data[start:start + 8], children=parse_boxes(data, start + 8, stop))
        elif kind in VISUAL_ENTRIES and stop - start >= VISUAL_ENTRY_FIELDS:
            fields = start + VISUAL_ENTRY_FIELDS
            box = Box(kind, head=data[start:fields], children=parse_boxes(data, fields, stop))
        else:
            box = Box(kind, payload=data[start:stop])
        boxes.append(box)
        offset = stop
    if offset != end and end - offset >= 8:
        raise ValueError(f'trailing bytes at {offset}')
    return boxes


@dataclass
class TopBox:
    """A top-level box of a file, by position (the media data is never read)."""

    type: bytes
    offset: int
    size: int
    header: int


def top_level_boxes(path: Path) -> list[TopBox]:
    size = path.stat().st_size
    boxes, offset = [], 0
    with open(path, 'rb') as f:
        while offset + 8 <= size:
            f.seek(offset)
            raw = f.read(16)
            box_size, kind = struct.unpack_from('>I4s', raw)
            header = 8
            if box_size == 1:
                box_size, header = struct.unpack_from('>Q', raw, 8)[0], 16
            elif box_size == 0:
                box_size = size - offset
            if box_size < header or offset + box_size > size:
                raise ValueError(f'{path}: box {kind!r} at {offset} (size {box_size}) runs past the end of the file')
            boxes.append(TopBox(kind, offset, box_size, header))
            offset += box_size
    return boxes


# -- the spherical boxes
def fixed_16_16(degrees: float) -> int:
    return int(round(degrees * 65536))


def crop_fraction(fraction: float) -> int:
    """0.32 fixed point of a fraction in [0, 1)."""
    return max(0, min(0xFFFFFFFE, int(round(fraction * 2**32))))


@dataclass
class SphericalInfo:
    """What the boxes say: software, the ERP's vertical span and pose, the number of cameras."""

    software: str = 'openpano_ros'
    vertical_span_deg: float = 180.0
    source_count: int | None = None
    yaw_deg: float = 0.0
    pitch_deg: float = 0.0
    roll_deg: float = 0.0
    first_stamp_s: int | None = None  # V1 Timestamp (epoch seconds of the first frame)
    width: int = 0
    height: int = 0
    extra: dict = field(default_factory=dict)

    @property
    def crop(self) -> float:
        """Fraction cropped at the top (and at the bottom) of the full sphere."""
        span = min(max(float(self.vertical_span_deg), 1e-6), 180.0)
        return (180.0 - span) / 360.0


def st3d_box(stereo_mode: int = 0) -> Box:
    return full_box(b'st3d', struct.pack('>B', stereo_mode))


def sv3d_box(info: SphericalInfo) -> Box:
    svhd = full_box(b'svhd', info.software.encode('utf-8') + b'\0')
    prhd = full_box(b'prhd', struct.pack('>iii', fixed_16_16(info.yaw_deg), fixed_16_16(info.pitch_deg),
                                         fixed_16_16(info.roll_deg)))
    crop = crop_fraction(info.crop)
    equi = full_box(b'equi', struct.pack('>IIII', crop, crop, 0, 0))
    return Box(b'sv3d', children=[svhd, Box(b'proj', children=[prhd, equi])])


def v1_xml(info: SphericalInfo) -> str:
    tags = [('Spherical', 'true'), ('Stitched', 'true'), ('StitchingSoftware', info.software),
            ('ProjectionType', 'equirectangular')]
    if info.source_count:
        tags.append(('SourceCount', str(int(info.source_count))))
    tags += [('InitialViewHeadingDegrees', str(int(round(info.yaw_deg)))),
             ('InitialViewPitchDegrees', str(int(round(info.pitch_deg)))),
             ('InitialViewRollDegrees', str(int(round(info.roll_deg))))]
    if info.first_stamp_s is not None:
        tags.append(('Timestamp', str(int(info.first_stamp_s))))
    if info.width and info.height:
        full_h = int(round(info.height / (1.0 - 2.0 * info.crop)))
        tags += [('CroppedAreaImageWidthPixels', str(info.width)),
                 ('CroppedAreaImageHeightPixels', str(info.height)),
                 ('FullPanoWidthPixels', str(info.width)), ('FullPanoHeightPixels', str(full_h)),
                 ('CroppedAreaLeftPixels', '0'), ('CroppedAreaTopPixels', str((full_h - info.height) // 2))]
    body = ''.join(f'<GSpherical:{k}>{escape(v)}</GSpherical:{k}>' for k, v in tags)
    return ('<?xml version="1.0"?><rdf:SphericalVideo\n'
            'xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#"\n'
            'xmlns:GSpherical="http://ns.google.com/videos/1.0/spherical/">' + body + '</rdf:SphericalVideo>')


def v1_uuid_box(info: SphericalInfo) -> Box:
    return Box(b'uuid', SPHERICAL_V1_UUID + v1_xml(info).encode('utf-8'))


# -- the moov rewrite
def _handler(trak: Box) -> bytes:
    for mdia in trak.find(b'mdia'):
        for hdlr in mdia.find(b'hdlr'):
            return hdlr.payload[8:12]  # version/flags, pre_defined, handler_type
    return b''


def add_spherical(moov: Box, info: SphericalInfo) -> int:
    """Put the V2 boxes into every video sample entry and the V1 uuid box into every video
    track (replacing earlier ones); returns the number of sample entries changed."""
    changed = 0
    for trak in moov.find(b'trak'):
        if _handler(trak) != b'vide':
            continue
        for box in trak.walk():
            if box.type != b'stsd':
                continue
            for entry in box.children or ():
                if entry.type not in VISUAL_ENTRIES or entry.children is None:
                    continue
                kids = [c for c in entry.children if c.type not in V2_BOXES]
                at = next((i + 1 for i, c in enumerate(kids) if c.type in CODEC_CONFIGS), len(kids))
                entry.children = kids[:at] + [st3d_box(0), sv3d_box(info)] + kids[at:]
                changed += 1
        if trak.children is None:  # a video trak holds its handler box
            raise ValueError('trak box without children')
        trak.children = [c for c in trak.children if not (c.type == b'uuid' and c.payload[:16] == SPHERICAL_V1_UUID)]
        trak.children.append(v1_uuid_box(info))
    return changed


def shift_chunk_offsets(moov: Box, delta: int) -> None:
    """Move every chunk offset by delta; a 32-bit table that would overflow becomes co64."""
    for box in moov.walk():
        children = box.children or []
        for i, child in enumerate(children):
            if child.type not in (b'stco', b'co64'):
                continue
            wide = child.type == b'co64'
            count = struct.unpack_from('>I', child.payload, 4)[0]
            offsets = struct.unpack_from(f'>{count}{"Q" if wide else "I"}', child.payload, 8)
            moved = [o + delta for o in offsets]
            if min(moved, default=0) < 0:
                raise ValueError('chunk offset below zero after the move')
            wide = wide or max(moved, default=0) > 0xFFFFFFFF
            children[i] = Box(b'co64' if wide else b'stco', child.payload[:8] + struct.pack(
                f'>{count}{"Q" if wide else "I"}', *moved))


def inject_spherical(path: str | Path, info: SphericalInfo) -> None:
    """Write the V1 and V2 spherical metadata into an MP4 file (see the module doc)."""
    path = Path(path)
    boxes = top_level_boxes(path)
    moovs = [b for b in boxes if b.type == b'moov']
    if len(moovs) != 1:
        raise ValueError(f'{path}: expected one moov box, found {len(moovs)}')
    top = moovs[0]
    with open(path, 'rb') as f:
        f.seek(top.offset)
        raw = f.read(top.size)
    moov = parse_boxes(raw)[0]
    if add_spherical(moov, info) == 0:
        raise ValueError(f'{path}: no video sample entry to describe')
    media_after = any(b.type == b'mdat' and b.offset > top.offset for b in boxes)
    new = moov.serialize()
    if media_after:  # the offsets of what follows move by the size difference (fixed point: stco -> co64)
        unshifted = new
        for _ in range(4):
            delta = len(new) - top.size
            shifted = parse_boxes(unshifted)[0]
            shift_chunk_offsets(shifted, delta)
            candidate = shifted.serialize()
            if len(candidate) == len(new):
                new = candidate
                break
            new = candidate
        else:  # pragma: no cover - the size settles after one co64 conversion
            raise ValueError(f'{path}: chunk offsets do not settle')
        _rewrite_copy(path, boxes, top, new)
    elif top.offset + top.size == path.stat().st_size:  # moov last: in place
        with open(path, 'r+b') as f:
            f.seek(top.offset)
            f.write(new)
            f.truncate()
    else:  # moov followed by boxes that are not media data (e.g. free): copy
        _rewrite_copy(path, boxes, top, new)


def _rewrite_copy(path: Path, boxes: list[TopBox], moov: TopBox, new: bytes) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f'.{path.name}.', suffix='.tmp', dir=path.parent)
    try:
        with open(path, 'rb') as src, os.fdopen(fd, 'wb') as dst:
            for box in boxes:
                if box is moov:
                    dst.write(new)
                    continue
                src.seek(box.offset)
                _copy_range(src, dst, box.size)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _copy_range(src, dst, size: int) -> None:
    left = size
    while left > 0:
        chunk = src.read(min(left, 1 << 22))
        if not chunk:
            raise OSError('file shrank while copying')
        dst.write(chunk)
        left -= len(chunk)


def read_moov(path: str | Path) -> Box:
    """The parsed moov box of a file (for checks and tools)."""
    path = Path(path)
    top = next(b for b in top_level_boxes(path) if b.type == b'moov')
    with open(path, 'rb') as f:
        f.seek(top.offset)
        return parse_boxes(f.read(top.size))[0]


