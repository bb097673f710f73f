"""The navigation options, one table for nav_bridge's parameters and the `associate` / `replay`
command lines (core.pipeline.settings.Setting: name, default, description, range or choices, and
the CLI flag, from which cli.navigation derives the command-line options), so the three read
navigation the same way with the same defaults."""
from __future__ import annotations

from openpano_ros.core.navigation.clock_map import CLOCK_MODES
from openpano_ros.core.navigation.mavlink_records import TIME_SOURCES
from openpano_ros.core.pipeline.settings import Setting

S = Setting
NAVIGATION_SETTINGS: tuple[Setting, ...] = (
    S('time_source', 'auto', "navigation stamps: 'auto' (boot time fields mapped by SYSTEM_TIME or the host "
      "stamps), 'boot' (message time fields) or 'host' (tlog stamp / receive time)", choices=TIME_SOURCES,
      cli='--time-source'),
    S('clock_mode', 'direct', "navigation -> image clock: 'direct' (with time_source auto: from the log), 'fit' "
      "(gyro against an image-clock IMU) or 'fixed' (clock_a, clock_b)", choices=CLOCK_MODES, cli='--clock'),
    S('clock_a', 1.0, "drift a of t_img = a t_nav + b ('fixed' clock)", low=0.5, high=2.0, cli='--clock-a'),
    S('clock_b', 0.0, "offset b (s) of t_img = a t_nav + b ('fixed' clock)", low=-1e10, high=1e10, cli='--clock-b'),
    S('max_gap_s', 0.2, 'longest accepted gap between bracketing navigation records (s)', low=0.0, high=60.0,
      cli='--max-gap'),
    S('gnss_max_gap_s', 1.0, 'longest accepted gap between bracketing GNSS records (s)', low=0.0, high=600.0,
      cli='--gnss-max-gap'),
    S('max_speed_m_s', 30.0, 'positions implying more speed are rejected (m/s; a multicopter)', low=0.01,
      high=1e5, cli='--max-speed'),
    S('max_accel_m_s2', 20.0, 'a position jump becomes the new track only once held as long as reaching it at '
      'this acceleration takes (m/s^2)', low=0.01, high=1e5, cli='--max-accel'),
)
del S
