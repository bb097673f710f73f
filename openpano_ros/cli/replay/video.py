"""360-degree video of a replay (``openpano replay ... --video pano.mp4``): H.264 / H.265 in MP4 through
PyAV (FFmpeg's libraries, the ``av`` package), with the spherical metadata of spatial-media (V1 and
V2, see spherical_mp4) and the navigation per frame in a CSV beside it (and a GPX track of the fixes).

Frame times come from the group stamps:

- ``cfr`` (default): a constant rate (``--video-fps``, 20 Hz) on a grid anchored at the first
  group; a group lands on the slot nearest its stamp, a slot no group reached (a dropped or
  missing group) repeats the previous frame (counted: ``repeated``), a group on a slot already
  filled is left out (counted: ``collided``);
- ``stamps``: variable frame rate, each frame at its group's stamp (90 kHz time base: 11 us).

Frames are converted from the ERP's RGB with the BT.709 matrix (limited range) to yuv420p and
tagged so; the frame size is the ERP's (width and height even).
"""
from __future__ import annotations

import csv
import math
import time
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from openpano_ros.cli.replay.spherical_mp4 import SphericalInfo, inject_spherical

if TYPE_CHECKING:
    from av.video.stream import VideoStream

CODECS = {'h264': 'libx264', 'h265': 'libx265'}
TIMINGS = ('cfr', 'stamps')
DEFAULT_QUALITY = {'h264': 18, 'h265': 22}  # CRF: near-transparent at the ERP sizes of the project
PRESETS = ('ultrafast', 'superfast', 'veryfast', 'faster', 'fast', 'medium', 'slow', 'slower', 'veryslow')
VFR_TIME_BASE = Fraction(1, 90000)
FRAME_COLUMNS = ('frame', 'time_s', 'group_stamp_ns', 'repeated')
POSE_COLUMNS = ('status', 'px', 'py', 'pz', 'qx', 'qy', 'qz', 'qw', 'fix_status', 'lat', 'lon', 'alt')


def parse_bitrate(text: str | None) -> int | None:
    """'8M', '2500k', '4000000' -> bits per second (None: quality mode)."""
    if text in (None, ''):
        return None
    value = str(text).strip().lower()
    scale = {'k': 1e3, 'm': 1e6, 'g': 1e9}.get(value[-1:], 1.0)
    number = value[:-1] if value[-1:] in 'kmg' else value
    try:
        bits = float(number) * scale
    except ValueError:
        raise ValueError(f'--video-bitrate: not a bitrate: {text!r} (e.g. 8M, 2500k)') from None
    if not bits >= 10_000:
        raise ValueError(f'--video-bitrate: {text!r} is below 10 kbit/s')
    return int(bits)


@dataclass
class VideoOptions:
    path: Path
    codec: str = 'h264'
    quality: int | None = None  # CRF (None: the codec's default)
    bitrate: int | None = None  # bits/s: average-bitrate mode instead of CRF
    preset: str = 'medium'
    timing: str = 'cfr'
    fps: float = 20.0
    gpx: bool = False
    threads: int = 0  # encoder threads (0: FFmpeg's choice)

    def check(self, width: int, height: int) -> None:
        if self.codec not in CODECS:
            raise ValueError(f'--video-codec must be one of {", ".join(CODECS)}, got {self.codec!r}')
        if self.timing not in TIMINGS:
            raise ValueError(f'--video-timing must be one of {", ".join(TIMINGS)}, got {self.timing!r}')
        if not (self.fps > 0 and math.isfinite(self.fps)):
            raise ValueError(f'--video-fps must be > 0, got {self.fps}')
        if self.quality is not None and not 0 <= self.quality <= 51:
            raise ValueError(f'--video-quality (CRF) must be in 0..51, got {self.quality}')
        if self.preset not in PRESETS:
            raise ValueError(f'--video-preset must be one of {", ".join(PRESETS)}, got {self.preset!r}')
        if width % 2 or height % 2:
            raise ValueError(f'--video: the ERP size {width}x{height} must be even (yuv420p)')
        if self.path.suffix.lower() not in ('.mp4', '.m4v', '.mov'):
            raise ValueError(f'--video {self.path}: the spherical metadata needs an MP4 file (.mp4)')

    @property
    def crf(self) -> int:
        return DEFAULT_QUALITY[self.codec] if self.quality is None else int(self.quality)


def require_av():
    try:
        import av
    except ImportError:  # a colcon install: rosdep has no key for PyAV
        raise ValueError('--video needs PyAV: pip install av') from None
    return av


@dataclass
class FrameRecord:
    index: int
    time_s: float
    stamp_ns: int
    repeated: bool


@dataclass
class VideoStats:
    frames: int = 0
    groups: int = 0
    repeated: int = 0
    collided: int = 0
    out_of_order: int = 0
    records: list[FrameRecord] = field(default_factory=list)


class VideoWriter:
    """Encodes the ERPs of one replay into an MP4 (call `write` in stamp order, then `close`)."""

    def __init__(self, options: VideoOptions, width: int, height: int, info: SphericalInfo) -> None:
        av = require_av()
        options.check(width, height)
        self.options, self.width, self.height, self.info = options, width, height, info
        self.stats = VideoStats()
        self.first_stamp: int | None = None
        self._last_slot = -1
        self._last_frame: np.ndarray | None = None
        self._last_stamp = -1
        self._closed = False
        self.encode_s = 0.0
        options.path.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = options.path.with_name(f'.{options.path.name}.part{options.path.suffix}')
        self.container = av.open(str(self.tmp), 'w', format='mp4')
        try:
            self.stream = self._add_stream(av)
        except Exception:
            self.container.close()
            self.tmp.unlink(missing_ok=True)
            raise

    def _add_stream(self, av) -> VideoStream:
        from av.video.stream import VideoStream  # av is optional: imported once it is known to be there

        o = self.options
        cfr = o.timing == 'cfr'
        rate = Fraction(o.fps).limit_denominator(1001)
        stream = self.container.add_stream(CODECS[o.codec], rate=rate)
        if not isinstance(stream, VideoStream):  # a video codec of CODECS
            raise TypeError(f'{CODECS[o.codec]} made a {type(stream).__name__}, not a video stream')
        stream.width, stream.height, stream.pix_fmt = self.width, self.height, 'yuv420p'
        ctx = stream.codec_context
        ctx.time_base = (1 / rate) if cfr else VFR_TIME_BASE
        stream.time_base = ctx.time_base
        if o.threads:
            ctx.thread_count = o.threads
        ctx.colorspace = ctx.color_primaries = ctx.color_trc = 1  # BT.709
        ctx.color_range = 1  # limited ("tv", "mpeg")
        opts: dict[str, object] = {'preset': o.preset}
        if o.bitrate:
            ctx.bit_rate = o.bitrate
            opts['maxrate'] = str(int(o.bitrate * 1.5))
            opts['bufsize'] = str(int(o.bitrate * 2))
        else:
            opts['crf'] = str(o.crf)
        if o.codec == 'h265':
            opts['x265-params'] = 'log-level=error'
            ctx.codec_tag = 'hvc1'  # the tag Apple's players require for HEVC in MP4
        stream.options = opts
        return stream

    # -- frames
    def _encode(self, image: np.ndarray, pts: int) -> None:
        av = require_av()
        start = time.perf_counter()
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format='rgb24')
        frame = frame.reformat(format='yuv420p', dst_colorspace='itu709', dst_color_range='MPEG',
                               interpolation='AREA')  # area: the chroma planes averaged, not point-sampled
        frame.colorspace, frame.color_range = 1, 1
        frame.pts = pts
        frame.time_base = self.stream.codec_context.time_base
        for packet in self.stream.encode(frame):
            self.container.mux(packet)
        self.encode_s += time.perf_counter() - start

    def write(self, stamp_ns: int, erp: np.ndarray) -> None:
        if erp.shape[:2] != (self.height, self.width):
            raise ValueError(f'--video: ERP {erp.shape[1]}x{erp.shape[0]} differs from the video\'s '
                             f'{self.width}x{self.height}')
        if erp.ndim == 2:
            erp = np.repeat(erp[:, :, None], 3, axis=2)
        stats, stamp_ns = self.stats, int(stamp_ns)
        if stamp_ns <= self._last_stamp:
            stats.out_of_order += 1
            return
        if self.first_stamp is None:
            self.first_stamp = stamp_ns
        offset_ns = stamp_ns - self.first_stamp
        if self.options.timing == 'stamps':
            pts = int(round(offset_ns * VFR_TIME_BASE.denominator / 1e9))
            if pts <= self._last_slot:  # closer than one tick of the time base
                stats.collided += 1
                return
            self._emit(erp, pts, pts * float(VFR_TIME_BASE), stamp_ns, False)
        else:
            slot = int(round(offset_ns * self.options.fps / 1e9))
            if slot <= self._last_slot:
                stats.collided += 1
                return
            for missing in range(self._last_slot + 1, slot):  # dropped / missing groups: the previous frame again
                if self._last_frame is None:  # the first group is at slot 0
                    raise RuntimeError('no previous frame to repeat')
                self._emit(self._last_frame, missing, missing / self.options.fps, self._last_stamp, True)
                stats.repeated += 1
            self._emit(erp, slot, slot / self.options.fps, stamp_ns, False)
        self._last_stamp = stamp_ns
        self._last_frame = erp
        stats.groups += 1

    def _emit(self, image: np.ndarray, pts: int, time_s: float, stamp_ns: int, repeated: bool) -> None:
        self._encode(image, pts)
        self._last_slot = pts
        self.stats.frames += 1
        self.stats.records.append(FrameRecord(len(self.stats.records), time_s, stamp_ns, repeated))

    def close(self) -> None:
        """Flush the encoder, close the file, write the spherical metadata, move it into place."""
        if self._closed:
            return
        self._closed = True
        try:
            for packet in self.stream.encode():
                self.container.mux(packet)
        finally:
            self.container.close()
        if not self.stats.frames:
            self.tmp.unlink(missing_ok=True)
            return
        if self.first_stamp is not None:
            self.info.first_stamp_s = self.first_stamp // 10**9
        inject_spherical(self.tmp, self.info)
        self.tmp.replace(self.options.path)

    def abort(self) -> None:
        if not self._closed:
            self._closed = True
            try:
                self.container.close()
            except Exception:
                pass
        self.tmp.unlink(missing_ok=True)

    def summary(self) -> dict:
        o, s = self.options, self.stats
        duration = (s.records[-1].time_s + (1 / o.fps if o.timing == 'cfr' else 0.0)) if s.records else 0.0
        path = o.path if o.path.exists() else None
        return {'path': str(o.path), 'codec': o.codec, 'encoder': CODECS[o.codec], 'timing': o.timing,
                'fps': o.fps if o.timing == 'cfr' else None, 'crf': None if o.bitrate else o.crf,
                'bitrate': o.bitrate, 'preset': o.preset, 'size': [self.width, self.height],
                'frames': s.frames, 'groups': s.groups, 'repeated': s.repeated, 'collided': s.collided,
                'out_of_order': s.out_of_order, 'duration_s': duration,
                'first_stamp_ns': self.first_stamp, 'encode_s': self.encode_s,
                'size_bytes': path.stat().st_size if path is not None else None,
                'frames_csv': str(frames_csv_path(o.path)), 'gpx': str(gpx_path(o.path)) if o.gpx else None}


def frames_csv_path(video: Path) -> Path:
    return video.with_suffix('.csv')


def gpx_path(video: Path) -> Path:
    return video.with_suffix('.gpx')


def _cell(value) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return ''
    return repr(float(value)) if isinstance(value, (float, np.floating)) else str(value)


def write_frames_csv(path: Path, records: list[FrameRecord], nav=None, pose_at=None) -> int:
    """One row per video frame: frame index, time (s), the group stamp shown, repeated (0/1), and its
    navigation: `nav` (GroupNav of --mavlink: ENU pose of the FLU body, GNSS fix) where given, else
    `pose_at(stamp) -> (position, quaternion xyzw) | None` (the FLU body of the bag's pose topic).
    Returns the rows with a pose."""
    by_stamp = {g.stamp_ns: g for g in nav} if nav is not None else {}
    posed = 0
    tmp = path.with_name(f'.{path.name}.tmp')
    with open(tmp, 'w', newline='', encoding='utf-8') as f:
        out = csv.writer(f)
        out.writerow(FRAME_COLUMNS + POSE_COLUMNS)
        for r in records:
            row = [r.index, f'{r.time_s:.6f}', r.stamp_ns, int(r.repeated)]
            g = by_stamp.get(r.stamp_ns)
            if g is not None:
                fix = g.fix_status == 'ok'
                row += [g.status, *map(_cell, g.position), *map(_cell, g.orientation), g.fix_status,
                        *(_cell(g.gnss[k]) if fix else '' for k in ('lat', 'lon', 'alt'))]
                posed += g.status == 'ok'
            elif pose_at is not None and (pose := pose_at(r.stamp_ns)) is not None:
                position, quaternion = pose
                row += ['ok', *(_cell(float(v)) for v in position), *(_cell(float(v)) for v in quaternion),
                        '', '', '', '']
                posed += 1
            else:
                row += ['none'] + [''] * (len(POSE_COLUMNS) - 1)
            out.writerow(row)
    tmp.replace(path)
    return posed


def write_gpx(path: Path, nav, name: str) -> int:
    """A GPX 1.1 track of the groups' GNSS fixes (time from the group stamps); returns the points."""
    from xml.sax.saxutils import escape
    points = []
    for g in nav or ():
        if g.fix_status != 'ok':
            continue
        lat, lon, alt = (float(g.gnss[k]) for k in ('lat', 'lon', 'alt'))
        if not (math.isfinite(lat) and math.isfinite(lon)):
            continue
        seconds, nanos = divmod(int(g.stamp_ns), 10**9)
        t = time.strftime('%Y-%m-%dT%H:%M:%S', time.gmtime(seconds)) + f'.{nanos // 10**6:03d}Z'
        ele = f'<ele>{alt:.3f}</ele>' if math.isfinite(alt) else ''
        points.append(f'      <trkpt lat="{lat:.8f}" lon="{lon:.8f}">{ele}<time>{t}</time></trkpt>\n')
    tmp = path.with_name(f'.{path.name}.tmp')
    tmp.write_text('<?xml version="1.0" encoding="UTF-8"?>\n'
                   '<gpx version="1.1" creator="openpano_ros" xmlns="http://www.topografix.com/GPX/1/1">\n'
                   f'  <trk><name>{escape(name)}</name>\n    <trkseg>\n' + ''.join(points) +
                   '    </trkseg>\n  </trk>\n</gpx>\n', encoding='utf-8')
    tmp.replace(path)
    return len(points)
