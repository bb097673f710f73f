"""Affine map from the navigation clock to the image clock, ``t_img = a * t_nav + b`` (ROS-free).

Modes: ``direct`` (navigation stamps already are image-clock stamps, a = 1, b = 0), ``fixed``
(a and b given) and ``fit``: a and b anchored by shared changes of gyroscope magnitude between a
gyro on the image clock (e.g. a camera IMU) and the flight-controller gyro.

Fit method (:func:`fit_gyro_clock`):
  1. both |omega| streams are resampled on uniform grids of step ``grid_dt`` (same step, own
     origin), box-smoothed over ``smooth_s`` and differentiated: the change signals d|omega|/dt;
  2. a coarse offset is the peak of the full cross-correlation of the two change signals;
  3. the image-clock signal is cut into consecutive windows of ``window_s``; each window's lag is
     the peak of its normalised cross-correlation with the navigation signal within
     ``search_s`` of the coarse offset, refined to sub-sample by a parabola through the peak;
     windows with a peak below ``min_corr`` or on the search border give no anchor;
  4. each kept window is an anchor (t_nav, t_img) at its centre; ``t_img = a t_nav + b`` is fitted
     by least squares, dropping anchors further than max(3 robust sigma, ``min_reject_s``) and
     refitting until none is dropped.
The fit is refused (ValueError) with fewer than ``min_anchors`` anchors or |a - 1| above
``max_drift_ppm``. The result reports a, b, the RMS anchor residual and the anchor count.

Two fits map a log's boot stamps to the host clock (mode ``auto``, see ``time_source``):
  * :func:`fit_host_clock` (``host_envelope``) fits ``t_host = a t_boot + b`` through the lower
    envelope of the host-minus-boot differences: per window of boot time the record that arrived
    with the least latency is one anchor, so the link latency drops out but for its minimum; the
    same robust line gives a and b; a log too short for a line gets its offset only
    (``host_offset``, drift held at zero);
  * :func:`fit_system_time` (``system_time``) fits ``t_unix = a t_boot + b`` through the
    SYSTEM_TIME pairs of the flight controller.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import overload

import numpy as np

CLOCK_MODES = ('direct', 'fit', 'fixed')


@dataclass(frozen=True)
class ClockMap:
    """``t_img = a * t_nav + b`` with how it was obtained."""

    a: float = 1.0
    b: float = 0.0
    mode: str = 'direct'
    residual_s: float = 0.0
    anchors: int = 0
    records: int = 0  # records behind the anchors (host-envelope fit)

    @overload
    def apply(self, t_nav: np.ndarray) -> np.ndarray: ...

    @overload
    def apply(self, t_nav: float) -> float: ...

    def apply(self, t_nav: np.ndarray | float) -> np.ndarray | float:
        """Navigation stamps (s) -> image-clock stamps (s)."""
        return self.a * t_nav + self.b

    def describe(self) -> str:
        """One line for logs and CLI output."""
        text = (f'clock {self.mode}: a={self.a:.9f} ({(self.a - 1) * 1e6:+.1f} ppm) '
                f'b={self.b:.6f} s residual={self.residual_s * 1e3:.3f} ms '
                f'anchors={self.anchors}')
        return text + (f' records={self.records}' if self.records else '')

    @property
    def drift_ppm(self) -> float:
        """(a - 1) in parts per million."""
        return (self.a - 1.0) * 1e6


@dataclass(frozen=True)
class SessionClocks:
    """Clock maps per boot session (``None`` where none could be made); one map serves all."""

    maps: tuple[ClockMap | None, ...]
    notes: tuple[str, ...] = ()

    def map_for(self, session: int) -> ClockMap | None:
        """The map of boot session ``session``."""
        if len(self.maps) == 1:
            return self.maps[0]
        return self.maps[session] if session < len(self.maps) else None

    def describe(self) -> str:
        """One line per map (prefixed by its session when there are several), then the notes."""
        lines = [m.describe() if m is not None else 'no clock map' for m in self.maps]
        if len(lines) > 1:
            lines = [f'session {k}: {line}' for k, line in enumerate(lines)]
        return '\n'.join([*lines, *self.notes])


def _magnitude(w: np.ndarray) -> np.ndarray:
    w = np.asarray(w, float)
    return np.linalg.norm(w, axis=1) if w.ndim == 2 else w


def _change_signal(t: np.ndarray, mag: np.ndarray, dt: float, smooth_s: float) -> np.ndarray:
    """d|omega|/dt on the grid ``t[0] + k dt`` after a box smoothing of ``smooth_s``."""
    n = int((t[-1] - t[0]) / dt) + 1
    m = np.interp(t[0] + dt * np.arange(n), t, mag)
    k = max(1, int(round(smooth_s / dt)))
    m = np.convolve(m, np.ones(k) / k, mode='same')
    d = np.gradient(m, dt)
    return d - d.mean()


def _coarse_shift(d_nav: np.ndarray, d_img: np.ndarray) -> int:
    """Shift s (samples) maximising sum_i d_img[i] d_nav[i + s]."""
    n = 1 << int(np.ceil(np.log2(len(d_nav) + len(d_img))))
    c = np.fft.irfft(np.fft.rfft(d_nav, n) * np.conj(np.fft.rfft(d_img, n)), n)
    s = int(np.argmax(c))
    return s - n if s >= len(d_nav) else s


def _window_shift(d_nav: np.ndarray, win: np.ndarray, start: int, radius: int,
                  min_corr: float) -> float | None:
    """Sub-sample shift of ``win`` within ``d_nav[start - radius : start + len(win) + radius]``."""
    lo, hi = start - radius, start + len(win) + radius
    if lo < 0 or hi > len(d_nav):
        return None
    seg = d_nav[lo:hi]
    c = np.correlate(seg, win, mode='valid')
    energy = np.convolve(seg ** 2, np.ones(len(win)), mode='valid')
    c = c / np.sqrt(np.maximum(energy, 1e-300) * max(float(win @ win), 1e-300))
    r = int(np.argmax(c))
    if c[r] < min_corr or r == 0 or r == len(c) - 1:
        return None
    den = c[r - 1] - 2 * c[r] + c[r + 1]
    delta = 0.5 * (c[r - 1] - c[r + 1]) / den if den < 0 else 0.0
    return r + delta - radius


def _robust_line(x: np.ndarray, y: np.ndarray,
                 min_reject_s: float) -> tuple[float, float, np.ndarray]:
    """Least-squares ``y = a x + b`` with iterative outlier rejection; returns a, b, inlier mask.

    Clocks tick alike (a = 1 within 1000 ppm), so the first inliers are the anchors whose offset
    ``y - x`` lies within 3 robust sigma of the median offset."""
    offset = y - x
    spread = np.median(np.abs(offset - np.median(offset))) * 1.4826
    keep = np.abs(offset - np.median(offset)) <= max(3 * spread, min_reject_s)
    if keep.sum() < 2:
        keep = np.ones(len(x), bool)
    x0, y0 = x.mean(), y.mean()
    while True:
        a, c = np.polyfit(x[keep] - x0, y[keep] - y0, 1)  # keep has >= 2 anchors
        r = (y - y0) - (a * (x - x0) + c)
        centre = np.median(r[keep])  # outliers bias the least-squares intercept, not the median
        mad = np.median(np.abs(r[keep] - centre)) * 1.4826
        new = np.abs(r - centre) <= max(3 * mad, min_reject_s)
        if (new == keep).all() or new.sum() < 2:
            return float(a), float(y0 + c - a * x0), keep
        keep = new


def fit_gyro_clock(t_nav: np.ndarray, gyro_nav: np.ndarray, t_img: np.ndarray,
                   gyro_img: np.ndarray, *, grid_dt: float = 0.002, smooth_s: float = 0.02,
                   window_s: float = 5.0, search_s: float = 0.5, min_corr: float = 0.5,
                   min_anchors: int = 3, max_drift_ppm: float = 1000.0,
                   min_reject_s: float = 0.001) -> ClockMap:
    """Fit ``t_img = a t_nav + b`` from two gyro streams (rad/s, (N, 3) or magnitudes (N,)).

    Raises ValueError with the reason when the streams are too short, too few windows anchor, or
    the drift is implausible.
    """
    t_nav, t_img = np.asarray(t_nav, float), np.asarray(t_img, float)
    for name, t in (('navigation', t_nav), ('image-clock', t_img)):
        if len(t) < 2 or t[-1] - t[0] < window_s:
            raise ValueError(f'clock fit: the {name} gyro stream is shorter than one window '
                             f'({window_s:g} s)')
    d_nav = _change_signal(t_nav, _magnitude(gyro_nav), grid_dt, smooth_s)
    d_img = _change_signal(t_img, _magnitude(gyro_img), grid_dt, smooth_s)
    shift = _coarse_shift(d_nav, d_img)
    w, radius = int(round(window_s / grid_dt)), int(round(search_s / grid_dt))
    anchors_nav, anchors_img = [], []
    for i0 in range(0, len(d_img) - w + 1, w):
        s = _window_shift(d_nav, d_img[i0:i0 + w], i0 + shift, radius, min_corr)
        if s is None:
            continue
        centre = i0 + (w - 1) / 2
        anchors_img.append(t_img[0] + centre * grid_dt)
        anchors_nav.append(t_nav[0] + (centre + shift + s) * grid_dt)
    if len(anchors_nav) < max(min_anchors, 2):
        raise ValueError(f'clock fit: only {len(anchors_nav)} gyro anchors (need {min_anchors}); '
                         'the streams do not overlap or lack shared rotation changes')
    x, y = np.array(anchors_nav), np.array(anchors_img)
    a, b, keep = _robust_line(x, y, min_reject_s)
    if keep.sum() < min_anchors:
        raise ValueError(f'clock fit: only {int(keep.sum())} consistent gyro anchors '
                         f'(need {min_anchors})')
    if abs(a - 1.0) * 1e6 > max_drift_ppm:
        raise ValueError(f'clock fit: implausible drift a={a:.9f} ({(a - 1) * 1e6:+.0f} ppm, '
                         f'limit {max_drift_ppm:g} ppm)')
    residual = float(np.sqrt(np.mean((y[keep] - (a * x[keep] + b)) ** 2)))
    return ClockMap(a=a, b=b, mode='fit', residual_s=residual, anchors=int(keep.sum()))


def _checked_line(x: np.ndarray, y: np.ndarray, what: str, min_anchors: int,
                  max_drift_ppm: float, min_reject_s: float) -> tuple[float, float, np.ndarray]:
    """Robust line through anchors with the same refusals as the gyro fit."""
    if len(x) < max(min_anchors, 2):
        raise ValueError(f'clock fit: only {len(x)} {what} anchors (need {min_anchors})')
    a, b, keep = _robust_line(x, y, min_reject_s)
    if keep.sum() < min_anchors:
        raise ValueError(f'clock fit: only {int(keep.sum())} consistent {what} anchors '
                         f'(need {min_anchors})')
    if abs(a - 1.0) * 1e6 > max_drift_ppm:
        raise ValueError(f'clock fit: implausible {what} drift a={a:.9f} '
                         f'({(a - 1) * 1e6:+.0f} ppm, limit {max_drift_ppm:g} ppm)')
    return a, b, keep


def fit_host_clock(t_boot: np.ndarray, t_host: np.ndarray, counts: np.ndarray | None = None, *,
                   window_s: float = 1.0, min_anchors: int = 3, max_drift_ppm: float = 1000.0,
                   min_reject_s: float = 0.001) -> ClockMap:
    """Fit ``t_host = a t_boot + b`` through the lower envelope of ``t_host - t_boot``.

    ``t_boot``/``t_host`` are record stamps (s), or already one envelope point per window with
    ``counts`` the records each stands for. A log of fewer than ``min_anchors`` windows (a short
    log) gets an offset only (``host_offset``: a = 1, b = the least host-minus-boot difference;
    the drift is held at zero). Raises ValueError with the reason.
    """
    t_boot, t_host = np.asarray(t_boot, float), np.asarray(t_host, float)
    counts = np.ones(len(t_boot), np.int64) if counts is None else np.asarray(counts, np.int64)
    good = np.isfinite(t_boot) & np.isfinite(t_host)
    t_boot, diff, counts = t_boot[good], (t_host - t_boot)[good], counts[good]
    window = np.floor(t_boot / window_s).astype(np.int64)
    order = np.lexsort((diff, window))  # per window the least difference first
    first = order[np.append(True, np.diff(window[order]) != 0)]
    x, y = t_boot[first], t_boot[first] + diff[first]
    if 0 < len(x) < max(min_anchors, 2):
        b = float(np.min(diff[first]))
        residual = float(np.sqrt(np.mean((diff[first] - b) ** 2)))
        return ClockMap(a=1.0, b=b, mode='host_offset', residual_s=residual, anchors=len(x),
                        records=int(counts.sum()))
    a, b, keep = _checked_line(x, y, 'host-stamp', min_anchors, max_drift_ppm, min_reject_s)
    residual = float(np.sqrt(np.mean((y[keep] - (a * x[keep] + b)) ** 2)))
    return ClockMap(a=a, b=b, mode='host_envelope', residual_s=residual,
                    anchors=int(keep.sum()), records=int(counts.sum()))


def fit_system_time(t_boot: np.ndarray, t_unix: np.ndarray, *, min_anchors: int = 3,
                    max_drift_ppm: float = 1000.0, max_residual_s: float = 0.01,
                    min_reject_s: float = 0.001) -> ClockMap:
    """Fit ``t_unix = a t_boot + b`` from SYSTEM_TIME pairs; refused (ValueError) when fewer than
    ``min_anchors`` pairs agree or their RMS residual exceeds ``max_residual_s``."""
    x, y = np.asarray(t_boot, float), np.asarray(t_unix, float)
    a, b, keep = _checked_line(x, y, 'SYSTEM_TIME', min_anchors, max_drift_ppm, min_reject_s)
    residual = float(np.sqrt(np.mean((y[keep] - (a * x[keep] + b)) ** 2)))
    if residual > max_residual_s or keep.sum() < 0.8 * len(x):
        raise ValueError(f'clock fit: inconsistent SYSTEM_TIME ({int(keep.sum())} of {len(x)} '
                         f'pairs on one line, residual {residual * 1e3:.1f} ms)')
    return ClockMap(a=a, b=b, mode='system_time', residual_s=residual, anchors=int(keep.sum()),
                    records=len(x))


def make_clock_map(mode: str, a: float = 1.0, b: float = 0.0) -> ClockMap:
    """``direct`` or ``fixed`` map; ``fit`` maps come from :func:`fit_gyro_clock`."""
    if mode == 'direct':
        return ClockMap()
    if mode == 'fixed':
        if not (np.isfinite(a) and np.isfinite(b)) or a <= 0:
            raise ValueError(f'fixed clock map needs a finite a > 0 and b, got a={a}, b={b}')
        return ClockMap(a=float(a), b=float(b), mode='fixed')
    raise ValueError(f"clock mode must be one of {CLOCK_MODES} ('fit' needs gyro streams), "
                     f'got {mode!r}')
