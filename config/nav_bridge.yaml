# nav_bridge: MAVLink / GNSS records associated with every panorama group (paper Sec. Synchronization).
/**/nav_bridge:                        # any namespace (one rig per drone)
  ros__parameters:
    mavlink_url: "udpin:0.0.0.0:14550"   # udpin:/udpout:/tcp: URL, serial device, or .tlog/.bin log
    baud: 115200                         # serial baud rate
    time_source: "auto"                  # auto: boot time mapped by SYSTEM_TIME or the host stamps; boot; host
    clock_mode: "direct"                 # direct (auto: from the log) | fit (gyro anchors) | fixed (clock_a, clock_b)
    clock_a: 1.0                         # t_img = clock_a * t_nav + clock_b (fixed mode)
    clock_b: 0.0                         # seconds
    imu_topic: "imu/data"                # sensor_msgs/Imu on the image clock (fit mode)
    fit_window_s: 60.0                   # gyro history used by the fit (s)
    fit_interval_s: 10.0                 # refit period (s)
    max_gap_s: 0.2                       # paper: associations across gaps > 0.2 s are rejected
    gnss_max_gap_s: 1.0                  # GNSS records are slower (5-10 Hz)
    max_speed_m_s: 30.0                  # positions implying more are rejected (a multicopter)
    max_accel_m_s2: 20.0                 # a jump is the new track once held as long as reaching it takes
    wait_s: 1.0                          # longest wait for records after a group stamp (s)
    buffer_s: 60.0                       # live record history (s)
    poll_rate_hz: 50.0                   # live polling / association rate
    diagnostics_period_s: 1.0            # /diagnostics period (s)
    group_topic: "pano/group"            # std_msgs/Header per image group
    frame_id: "map"                      # local ENU frame of the published poses
