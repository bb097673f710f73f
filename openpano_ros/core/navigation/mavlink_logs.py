"""Where MAVLink records come from: tlog files (an 8-byte big-endian microsecond host stamp before
each packet; garbage, truncated frames and CRC errors skipped and counted), ArduPilot DataFlash
logs through pymavlink's DFReader, and live links (UDP, TCP, serial); each feeds a
core.navigation.mavlink_records.NavCollector."""
from __future__ import annotations

import os
import struct
from collections.abc import Callable, Iterator
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from openpano_ros.core.navigation.mavlink_records import NavCollector, NavRecords, Plausibility, ReadStats

_MAGIC_V1, _MAGIC_V2 = 0xFE, 0xFD

_HOST_JUMP_MAX_S = 86400.0  # a tlog stamp further than this from the last good one is not a stamp

_LIVE_PREFIXES = ('udpin:', 'udpout:', 'udp:', 'tcp:', 'tcpin:')


def _frame_length(data: bytes, i: int) -> int:
    """Length of the MAVLink frame starting with the magic byte at ``data[i]``."""
    if data[i] == _MAGIC_V1:
        return 8 + data[i + 1]
    signed = i + 2 < len(data) and data[i + 2] & 0x01
    return 12 + data[i + 1] + (13 if signed else 0)


def _msg_id(data: bytes, i: int) -> int:
    if data[i] == _MAGIC_V1:
        return data[i + 5]
    return data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16


def iter_tlog(data: bytes, stats: ReadStats) -> Iterator[tuple[float, Any]]:
    """Yield ``(host_time_s, message)`` from tlog bytes, resynchronising over bad bytes.

    A record is accepted where 8 bytes of a plausible host stamp are followed by a MAVLink magic
    byte and a frame whose CRC checks; anything else advances one byte (counted as garbage or as a
    CRC error), and a frame running past the end of the data counts as truncated.
    """
    parser = mavlink.MAVLink(None)
    last_host: float | None = None
    i, n = 0, len(data)
    while i + 9 < n:
        j = i + 8
        host = struct.unpack_from('>Q', data, i)[0] * 1e-6
        plausible = last_host is None or abs(host - last_host) <= _HOST_JUMP_MAX_S
        if data[j] not in (_MAGIC_V1, _MAGIC_V2) or not plausible or j + 10 > n:
            stats.garbage_bytes += 1
            i += 1
            continue
        length = _frame_length(data, j)
        if j + length > n:
            stats.truncated += 1
            stats.garbage_bytes += n - i
            return
        if _msg_id(data, j) not in mavlink.mavlink_map:
            stats.unknown += 1  # skipped whole; only a decoded frame vouches for its stamp
            i = j + length
            continue
        try:
            msg = parser.decode(bytearray(data[j:j + length]))
        except (mavlink.MAVError, struct.error, ValueError):
            stats.crc_errors += 1
            i += 1
            continue
        last_host, i = host, j + length
        yield host, msg
    stats.garbage_bytes += max(0, n - i)


def read_tlog(path: str, time_source: str = 'auto', plausibility: Plausibility = Plausibility()) -> NavRecords:
    """Read a telemetry log; raises FileNotFoundError naming the file when it is missing."""
    with open(path, 'rb') as f:
        data = f.read()
    collector = NavCollector(time_source, plausibility)
    for host, msg in iter_tlog(data, collector.stats):
        collector.add(msg, host)
    return collector.records()


def read_dataflash(path: str, plausibility: Plausibility = Plausibility()) -> NavRecords:
    """Read an ArduPilot DataFlash ``.bin`` log (stamps are TimeUS boot time)."""
    from pymavlink import DFReader

    if not os.path.isfile(path):
        raise FileNotFoundError(f'DataFlash log not found: {path}')
    collector = NavCollector('boot', plausibility)
    try:
        log = DFReader.DFReader_binary(path, zero_time_base=False)
        while (m := log.recv_msg()) is not None:
            collector.add_dataflash(m)
    except Exception as exc:  # DFReader raises anything on a corrupt log; keep what was read
        collector.stats.truncated += 1
        if not collector.stats.messages:
            raise ValueError(f'unreadable DataFlash log {path}: {exc}') from exc
    return collector.records()


def read_log(path: str, time_source: str = 'auto', plausibility: Plausibility = Plausibility()) -> NavRecords:
    """Read a ``.bin`` DataFlash log or (any other name) a tlog."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f'MAVLink log not found: {path}')
    if path.lower().endswith('.bin'):
        return read_dataflash(path, plausibility)
    return read_tlog(path, time_source, plausibility)


def is_live_url(url: str) -> bool:
    """True for a network link or a character device; False for a log file path."""
    if url.startswith(_LIVE_PREFIXES) or url.startswith('/dev/'):
        return True
    return os.path.exists(url) and not os.path.isfile(url)


class LiveReader:
    """Non-blocking reader of a live MAVLink link feeding a :class:`NavCollector`."""

    def __init__(self, url: str, baud: int = 115200, time_source: str = 'auto',
                 clock: Callable[[], float] | None = None, plausibility: Plausibility = Plausibility()) -> None:
        import time

        from pymavlink import mavutil

        self.url = url
        self.collector = NavCollector(time_source, plausibility)
        self._clock = clock or time.time
        try:
            self._link = mavutil.mavlink_connection(url, baud=baud, robust_parsing=True)
        except Exception as exc:  # pymavlink raises bare OSError/SerialException/...
            raise OSError(f'cannot open MAVLink link {url}: {exc}') from exc

    def poll(self, max_messages: int = 2000) -> int:
        """Read what is waiting (at most ``max_messages``); return how many messages were read."""
        stats = self.collector.stats
        count = 0
        for count in range(1, max_messages + 1):
            try:
                msg = self._link.recv_match(blocking=False)
            except Exception:  # a corrupt stream must not stop the reader
                stats.garbage_bytes += 1
                continue
            if msg is None:
                return count - 1
            if msg.get_type() == 'BAD_DATA':
                if 'crc' in str(getattr(msg, 'reason', '')).lower():
                    stats.crc_errors += 1
                else:
                    stats.garbage_bytes += len(getattr(msg, 'data', b'')) or 1
                continue
            self.collector.add(msg, self._clock())
        return count

    def close(self) -> None:
        """Close the link."""
        self._link.close()
