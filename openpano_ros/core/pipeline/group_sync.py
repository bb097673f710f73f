"""Exact-stamp synchronizer of N camera streams with bounded buffers and camera timeouts (ROS-free).

Each camera delivers (stamp, item) in stamp order (as one DDS topic does). A *slot* collects the
items of one stamp (with `tolerance_ns` > 0, of stamps within the tolerance of the slot's first
stamp). A slot is emitted as a group as soon as it holds every camera that is not absent; older
slots can then never complete (each camera has moved past them) and are dropped as incomplete.
At most `max_pending` slots are kept; a new slot beyond that evicts the oldest (incomplete).

Camera timeout: a camera from which nothing arrived for `camera_timeout_s` (counted from start-up,
or from when input resumed after all cameras were silent, for a camera not seen since) is *absent*;
groups are then emitted from the cameras present with the absent camera's image None
(`SyncedGroup.present`), until it delivers again. `poll()` emits the slots
that became complete because a camera timed out (call it from a timer); `add()` does the same.

`reject(camera, stamp)` marks a stamp as unusable (bad image): its slot is dropped and later items
of that stamp are discarded, counted in `skipped`.

Plausibility (`max_future_s` > 0): a stamp further than `max_future_s` from the *reference* (the
newest emitted group's stamp; before the first group, the lower median of the other present
cameras' latest stamps) is rejected and counted per camera (`implausible`), and the camera is not
seen by it (it becomes absent, like a camera that only delivers late images). It is accepted after
all when most of the other present cameras delivered stamps within `max_future_s` of it too (a
clock jump of the whole rig: the reference moves there, `reanchored`), or, with no other camera
present, when no group was emitted for `max_future_s`. A full buffer evicts the slot farthest
outside the window first, the oldest otherwise; slots left beyond the window by an emitted group
are dropped. Items at or before the newest emitted group are `late` (their stamps, when no group
of theirs was emitted or dropped, count once in `late_groups`); a stamp older than the same
camera's previous one counts in `out_of_order`.
"""
from __future__ import annotations

import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class SyncedGroup:
    """A synchronized group: stamp (ns), one item per camera (None = absent), timing."""

    stamp_ns: int
    items: list[Any]
    stamps_ns: list[int | None]
    arrivals: list[float | None]  # monotonic receive time per camera
    completed: float  # monotonic time when emitted

    @property
    def present(self) -> tuple[bool, ...]:
        return tuple(item is not None for item in self.items)

    @property
    def degraded(self) -> bool:
        return not all(self.present)

    @property
    def stamp_spread_ns(self) -> int:
        stamps = [s for s in self.stamps_ns if s is not None]
        return max(stamps) - min(stamps) if stamps else 0

    @property
    def arrival_spread_s(self) -> float:
        times = [t for t in self.arrivals if t is not None]
        return max(times) - min(times) if times else 0.0


@dataclass
class SyncCounters:
    groups: int = 0  # emitted groups (complete + degraded)
    degraded: int = 0  # emitted with at least one camera absent
    incomplete: int = 0  # slots dropped without being emitted
    late: int = 0  # items at or before the newest emitted group
    late_groups: int = 0  # stamps that only came late (no group of theirs emitted or dropped before)
    duplicates: int = 0  # a second item of one camera for one slot (the newer one is kept)
    skipped: int = 0  # groups dropped because one of their images was rejected
    reanchored: int = 0  # stamp jumps the cameras agreed on: the reference moved to them
    received: list[int] = field(default_factory=list)  # items per camera
    implausible: list[int] = field(default_factory=list)  # per camera: rejected, outside the window
    out_of_order: list[int] = field(default_factory=list)  # per camera: older than its previous stamp


@dataclass
class _Slot:
    stamp_ns: int
    items: dict[int, tuple[int, Any, float]] = field(default_factory=dict)  # cam -> (stamp, item, arrival)


class GroupSynchronizer:
    """Thread-safe; `add` from subscription callbacks, `poll` from a timer."""

    def __init__(self, n_cameras: int, max_pending: int = 10, tolerance_ns: int = 0,
                 camera_timeout_s: float = 0.5, min_cameras: int = 1,
                 clock: Callable[[], float] = time.monotonic, max_future_s: float = 1.0) -> None:
        if n_cameras < 1:
            raise ValueError(f'need at least one camera, got {n_cameras}')
        if max_pending < 1:
            raise ValueError(f'max_pending must be >= 1, got {max_pending}')
        if tolerance_ns < 0:
            raise ValueError(f'tolerance_ns must be >= 0, got {tolerance_ns}')
        if not max_future_s >= 0 or 0 < max_future_s * 1e9 <= tolerance_ns:
            raise ValueError(f'max_future_s must be 0 (off) or beyond the stamp tolerance, got {max_future_s}')
        self.n = n_cameras
        self.max_pending = max_pending
        self.tolerance_ns = int(tolerance_ns)
        self.camera_timeout_s = float(camera_timeout_s)
        self.min_cameras = max(1, min(int(min_cameras), n_cameras))
        self.clock = clock
        self.max_future_s = float(max_future_s)
        self._window_ns = round(self.max_future_s * 1e9)
        self.counters = SyncCounters(received=[0] * n_cameras, implausible=[0] * n_cameras,
                                     out_of_order=[0] * n_cameras)
        self.last_implausible = [''] * n_cameras  # per camera: why its last implausible stamp was rejected
        self._slots: OrderedDict[int, _Slot] = OrderedDict()  # by stamp, ascending
        self._rejected: deque[int] = deque(maxlen=4 * max_pending)
        self._settled: deque[int] = deque(maxlen=4 * max_pending)  # stamps emitted, dropped or counted late
        self._last_emitted: int | None = None
        self._epoch = clock()  # start, or when input resumed after all cameras were silent
        self._last_emit_time = self._epoch
        self._last_seen: list[float | None] = [None] * n_cameras
        self._latest_stamp: list[int | None] = [None] * n_cameras  # the last stamp each camera delivered
        self._lock = threading.Lock()

    # ------------------------------------------------------------ state
    def absent(self, now: float | None = None) -> list[int]:
        """Cameras silent for longer than the timeout (0 disables the timeout)."""
        if self.camera_timeout_s <= 0:
            return []
        now = self.clock() if now is None else now
        return [i for i, seen in enumerate(self._last_seen)
                if now - max(self._epoch, -np.inf if seen is None else seen) > self.camera_timeout_s]

    def pending(self) -> int:
        return len(self._slots)

    # ------------------------------------------------------------ input
    def add(self, camera: int, stamp_ns: int, item: Any, now: float | None = None) -> list[SyncedGroup]:
        """Offer one camera's item; returns the groups that became ready (oldest first)."""
        if not 0 <= camera < self.n:
            raise IndexError(f'camera index {camera} out of range 0..{self.n - 1}')
        with self._lock:
            now = self.clock() if now is None else now
            self.counters.received[camera] += 1
            stamp_ns = int(stamp_ns)
            previous = self._latest_stamp[camera]
            if previous is not None and stamp_ns < previous:
                self.counters.out_of_order[camera] += 1
            self._latest_stamp[camera] = stamp_ns
            if not self._plausible(camera, stamp_ns, now):
                self.counters.implausible[camera] += 1
                return []
            if self._last_emitted is not None and stamp_ns <= self._last_emitted + self.tolerance_ns:
                # a camera that only delivers stale images stays absent
                self.counters.late += 1
                if not self._is_settled(stamp_ns):
                    self.counters.late_groups += 1
                    self._settled.append(stamp_ns)
                return []
            self._see(camera, now)
            if self._is_rejected(stamp_ns):
                return []
            slot = self._slot_for(camera, stamp_ns, now)
            if camera in slot.items:
                self.counters.duplicates += 1
            slot.items[camera] = (stamp_ns, item, now)
            return self._emit_ready(now)

    def reject(self, camera: int, stamp_ns: int, now: float | None = None) -> None:
        """The camera delivered an unusable image for this stamp: drop the group (counted once)."""
        with self._lock:
            now = self.clock() if now is None else now
            self._see(camera, now)
            self.counters.received[camera] += 1
            stamp_ns = int(stamp_ns)
            if self._is_rejected(stamp_ns):
                return
            self._rejected.append(stamp_ns)
            self.counters.skipped += 1
            for key in [k for k in self._slots if self._matches(k, stamp_ns)]:
                del self._slots[key]

    def poll(self, now: float | None = None) -> list[SyncedGroup]:
        """Groups that are ready because cameras timed out."""
        with self._lock:
            return self._emit_ready(self.clock() if now is None else now)

    # ------------------------------------------------------------ internals
    def _see(self, camera: int, now: float) -> None:
        if self.camera_timeout_s > 0 and len(self.absent(now)) == self.n:
            # input resumes after a total silence: every camera gets a fresh timeout, so the
            # first camera to deliver does not make degraded groups on its own
            self._epoch = now
        self._last_seen[camera] = now

    def _matches(self, slot_stamp: int, stamp_ns: int) -> bool:
        return abs(slot_stamp - stamp_ns) <= self.tolerance_ns

    def _is_rejected(self, stamp_ns: int) -> bool:
        return any(self._matches(r, stamp_ns) for r in self._rejected)

    def _is_settled(self, stamp_ns: int) -> bool:
        return any(self._matches(s, stamp_ns) for s in self._settled)

    def _drop(self, key: int) -> None:
        """Drop a slot that was not emitted (counted incomplete)."""
        del self._slots[key]
        self._settled.append(key)
        self.counters.incomplete += 1

    def _reference(self, exclude: int | None, absent: set[int]) -> int | None:
        """The newest emitted stamp; before any, the lower median of the present cameras' latest stamps."""
        if self._last_emitted is not None:
            return self._last_emitted
        latest = sorted(s for j, s in enumerate(self._latest_stamp) if j != exclude and j not in absent
                        and s is not None)
        return latest[(len(latest) - 1) // 2] if latest else None

    def _plausible(self, camera: int, stamp_ns: int, now: float) -> bool:
        """Whether the stamp is within the window of the reference, or the rig agrees on a jump there."""
        if self._window_ns <= 0:
            return True
        absent = set(self.absent(now))
        reference = self._reference(camera, absent)
        if reference is None or abs(stamp_ns - reference) <= self._window_ns:
            return True
        others = [s for j, s in enumerate(self._latest_stamp) if j != camera and j not in absent and s is not None]
        if others:
            agreed = 2 * sum(abs(s - stamp_ns) <= self._window_ns for s in others) > len(others)
        else:  # no other camera to judge by: a lone camera's jump stands once no group came for the window
            agreed = now - self._last_emit_time > self.max_future_s
        if not agreed:
            basis = 'the newest group' if self._last_emitted is not None else "the other cameras' stamps"
            self.last_implausible[camera] = (f'stamp {stamp_ns * 1e-9:.6f} s is {(stamp_ns - reference) * 1e-9:+.3f} s '
                                             f'from {basis} (max_future_s {self.max_future_s:g}); rejected')
            return False
        self.counters.reanchored += 1
        self._last_emitted = None  # the stamps that agree on the jump define the reference again
        for key in [k for k in self._slots if abs(k - stamp_ns) > self._window_ns]:
            self._drop(key)
        return True

    def _slot_for(self, camera: int, stamp_ns: int, now: float) -> _Slot:
        slot = self._slots.get(stamp_ns)
        if slot is None and self.tolerance_ns:
            best = None
            for key, candidate in self._slots.items():
                if (camera not in candidate.items and self._matches(key, stamp_ns)
                        and (best is None or abs(key - stamp_ns) < abs(best.stamp_ns - stamp_ns))):
                    best = candidate
            slot = best
        if slot is None:
            slot = _Slot(stamp_ns)
            out_of_order = bool(self._slots) and stamp_ns < next(reversed(self._slots))
            self._slots[stamp_ns] = slot
            if out_of_order:  # keep the slots sorted by stamp
                self._slots = OrderedDict(sorted(self._slots.items()))
            while len(self._slots) > self.max_pending:
                self._drop(self._least_plausible(now))
        return slot

    def _least_plausible(self, now: float) -> int:
        """The slot farthest outside the plausibility window, else the oldest."""
        oldest = next(iter(self._slots))
        reference = self._reference(None, set(self.absent(now)))
        if self._window_ns <= 0 or reference is None:
            return oldest
        farthest = max(self._slots, key=lambda key: abs(key - reference))
        return farthest if abs(farthest - reference) > self._window_ns else oldest

    def _emit_ready(self, now: float) -> list[SyncedGroup]:
        absent = set(self.absent(now))
        needed = [i for i in range(self.n) if i not in absent]
        if len(needed) < self.min_cameras:
            return []
        ready = []
        for key, slot in list(self._slots.items()):
            if all(i in slot.items for i in needed):
                ready.append(key)
        if not ready:
            return []
        groups = []
        newest = ready[-1]
        for key in list(self._slots):
            if key > newest:
                break
            if key not in ready:
                self._drop(key)
                continue
            groups.append(self._group(self._slots.pop(key), now))
        last = self._last_emitted  # set by the groups just emitted
        if self._window_ns > 0 and last is not None:  # slots beyond the new reference's window will not complete
            for key in [k for k in self._slots if k - last > self._window_ns]:
                self._drop(key)
        return groups

    def _group(self, slot: _Slot, now: float) -> SyncedGroup:
        items: list[Any] = [None] * self.n
        stamps: list[int | None] = [None] * self.n
        arrivals: list[float | None] = [None] * self.n
        for cam, (stamp, item, arrival) in slot.items.items():
            items[cam], stamps[cam], arrivals[cam] = item, stamp, arrival
        present_stamps = [s for s in stamps if s is not None]
        stamp = stamps[0] if stamps[0] is not None else min(present_stamps)
        self._last_emitted = max(present_stamps)
        self._last_emit_time = now
        self._settled.append(stamp)
        group = SyncedGroup(stamp, items, stamps, arrivals, now)
        self.counters.groups += 1
        self.counters.degraded += group.degraded
        return group
