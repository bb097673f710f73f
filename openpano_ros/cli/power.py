"""Module-input power of a Jetson from its INA3221 monitor (sysfs), sampled in a background thread.

The INA3221 driver exposes, per channel N, ``inN_label`` (e.g. ``VDD_IN``, the module input on
Orin / Xavier NX carrier boards), ``inN_input`` (bus voltage, mV) and ``currN_input`` (mA), under
``/sys/bus/i2c/drivers/ina3221/<bus>-<addr>/hwmon/hwmon<k>/``. :func:`find_channel` searches a
directory (the hwmon folder itself, the I2C device folder or the driver folder) for the channel
with the wanted label; :class:`PowerSampler` reads it at ~10 Hz and integrates the energy.
"""
from __future__ import annotations

import glob
import threading
import time
from dataclasses import dataclass
from pathlib import Path

DEFAULT_SYSFS = '/sys/bus/i2c/drivers/ina3221'
DEFAULT_LABEL = 'VDD_IN'


@dataclass(frozen=True)
class PowerChannel:
    """One INA3221 channel: voltage (mV) and current (mA) files."""

    label: str
    voltage: Path
    current: Path

    def read_w(self) -> float:
        millivolts = float(self.voltage.read_text().strip())
        milliamps = float(self.current.read_text().strip())
        return millivolts * milliamps * 1e-6


def find_channel(root: str | Path = DEFAULT_SYSFS, label: str = DEFAULT_LABEL) -> PowerChannel | None:
    """The channel labelled ``label`` below ``root`` (at most 4 levels deep), or None."""
    root = Path(root)
    if not root.is_dir():
        return None
    patterns = ['in*_label', '*/in*_label', '*/*/in*_label', '*/*/*/in*_label']
    for pattern in patterns:
        for label_file in sorted(glob.glob(str(root / pattern))):
            path = Path(label_file)
            try:
                if path.read_text().strip() != label:
                    continue
            except OSError:
                continue
            index = path.name[2:-len('_label')]
            voltage, current = path.with_name(f'in{index}_input'), path.with_name(f'curr{index}_input')
            if voltage.is_file() and current.is_file():
                return PowerChannel(label, voltage, current)
    return None


class PowerSampler:
    """Samples a channel every ``period_s`` from ``start()`` to ``stop()``; energy by trapezoids."""

    def __init__(self, channel: PowerChannel, period_s: float = 0.1) -> None:
        self.channel, self.period_s = channel, float(period_s)
        self.samples: list[tuple[float, float]] = []  # (monotonic s, W)
        self.errors = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _sample(self) -> None:
        try:
            self.samples.append((time.monotonic(), self.channel.read_w()))
        except (OSError, ValueError):
            self.errors += 1

    def _loop(self) -> None:
        while True:
            self._sample()
            if self._stop.wait(self.period_s):
                break

    def start(self) -> PowerSampler:
        self._thread = threading.Thread(target=self._loop, name='openpano-power', daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
            self._sample()  # a last sample at the end of the measured interval

    def summary(self, outputs: int = 0) -> dict:
        """Mean power (W), energy (J) over the sampled interval and J per output."""
        t = [s[0] for s in self.samples]
        w = [s[1] for s in self.samples]
        energy = sum((t[k + 1] - t[k]) * (w[k] + w[k + 1]) / 2 for k in range(len(t) - 1))
        duration = t[-1] - t[0] if len(t) > 1 else 0.0
        mean = energy / duration if duration > 0 else (w[0] if w else None)
        return {'channel': self.channel.label, 'voltage_file': str(self.channel.voltage),
                'samples': len(w), 'read_errors': self.errors, 'duration_s': duration,
                'mean_w': mean, 'max_w': max(w) if w else None, 'energy_j': energy,
                'j_per_output': energy / outputs if outputs else None}
