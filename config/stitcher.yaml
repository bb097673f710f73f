# stitcher: fisheye streams -> pano/erp (paper Sec. IV-E: queue of 2 groups, radius job every 5 groups,
# exposure every 10, 1280x640 ERP). Every parameter of the settings table (core/pipeline/settings.py)
# at its default (an empty list cannot be written in a params file: commented out); a key not in that
# table is refused.
# ros2 run openpano_ros stitcher --ros-args --params-file config/stitcher.yaml
/**/stitcher:                                 # any namespace (one rig per drone)
  ros__parameters:
    managed: false                            # a lifecycle node driven by lifecycle_msgs transitions (false: active at start)
    calib: ""                                 # Kalibr camchain YAML; empty = the installed default rig (calib/openpano_rig.yaml)
    method: "depth"                           # formation method (the name -> factory table core.formation.methods) (runtime)
    erp_width: 1280                           # ERP width (px)
    erp_height: 640                           # ERP height (px)
    vertical_span_deg: 180.0                  # vertical field of view of the ERP (deg)
    body_frame: "auto"                        # ERP body frame: 'auto', 'imu' or 'cam0' (see core.geometry.rig)
    body_rpy_deg: [0.0, 0.0, 0.0]             # roll, pitch, yaw (deg) applied to the ERP body frame
    input_mode: "separate"                    # 'separate' (one topic per camera) or 'fourup' (one concatenated image)
    # image_topics: []                        # camera image topics in camera order; empty = the camchain rostopic entries (else /pano/cam{i}/image_raw)
    fourup_topic: "pano/fourup/image_raw"     # the 4-up image topic ('fourup' input)
    fourup_layout: "1x4"                      # '1x4' ([cam0|cam1|cam2|cam3]) or '2x2' ([[cam0, cam1], [cam2, cam3]])
    compressed_input: false                   # subscribe sensor_msgs/CompressedImage on <topic>/compressed
    input_reliability: "best_effort"          # image subscriptions: 'best_effort' (sensor-data QoS) or 'reliable'
    input_depth: 2                            # image subscription history depth per camera
    sync_tolerance_s: 0.0                     # stamp tolerance of the synchronizer (s); 0 = exact stamps
    sync_buffer: 10                           # pending stamps kept by the synchronizer
    max_future_s: 1.0                         # stamps further than this from the newest complete group (ahead or behind) are rejected unless most cameras agree on the jump (s); 0 = off; more than sync_tolerance_s
    camera_timeout_s: 0.5                     # a camera silent this long is absent: render from the others (0 = wait forever)
    erp_topic: "pano/erp"                     # ERP output topic (relative: in the node namespace)
    erp_frame_id: "pano_body"                 # frame_id of the ERP (the body frame B)
    erp_depth: 2                              # ERP publisher history depth (reliable)
    publish_compressed: false                 # also publish JPEG <erp_topic>/compressed (runtime)
    jpeg_quality: 80                          # JPEG quality of <erp_topic>/compressed (runtime)
    sectors: 0                                # number of perspective sectors pano/sector{k}/image_raw (0 = off)
    sector_fov_deg: 90.0                      # horizontal field of view of a sector (deg)
    sector_size: [640, 480]                   # sector width, height (px)
    sector_frame_prefix: "pano_sector"        # sector frame ids are <prefix>{k}
    coverage_topic: ""                        # coverage mask topic (published once, transient-local); empty = <erp_topic>/coverage
    pose_topic: pano/nav/pose                 # rig pose (PoseStamped, FLU body); method depth carries its depth with it
    rig_mounting: [0.0, 0.0, 0.0]             # ERP body on the FLU body: roll, pitch, yaw deg [, x, y, z m]
    queue_size: 2                             # input queue of groups (drop-oldest)
    radius_every: 5                           # radius/seam state job every N processed groups
    exposure_every: 10                        # exposure job every N processed groups
    depth_every: 5                            # method 'depth': band depth estimated at least N groups apart, on the radius job turns (so at most as often as radius_every)
    depth_measure_every: 4                    # method 'depth': measure afresh (DIS flow, triangulation, calibration check) at least every N-th estimate; in between, with the rig within 0.1 m of the accepted map's pose, refine that map (1 = always measure)
    depth_flow_width: 640                     # method 'depth': ERP width of the grid the band correspondence and depth maps are computed on (cost grows with its square)
    depth_flow_preset: "fine"                 # method 'depth': DIS optical flow preset (OpenCV's; 'fine': medium refined to full resolution; 'fine_fast': fine without variational refinement, patches every 4 px)
    depth_refine_steps: 4                     # method 'depth': photometric refinement of each estimate, hypotheses on each side within +-10 % inverse depth (0 = none)
    depth_smoothing: 0.5                      # method 'depth': weight of a new depth estimate in the temporal blend (1 = no smoothing; a scene change is taken at once)
    job_runner: "process"                     # where state jobs compute: 'process' (a SCHED_IDLE helper process the worker thread waits on; keeps rendering on time on small CPUs) or 'thread' (the worker thread itself)
    job_priority: "idle"                      # how the state jobs share the CPU: 'idle' (nice 19, SCHED_IDLE) or a nice level 0..19 at normal scheduling
    job_cpu_cores: 0.25                       # CPU the state jobs may use on average (cores); 0 = no limit
    vignetting: "off"                         # the lenses' radial fall-off: 'off' (reported in /diagnostics only) or 'correct' (divided out of the layers in the gains' pass)
    render_threads: 2                         # threads one render may use (seams, low bands and fusion rows in parallel; the output does not depend on it)
    layer_builds: background                  # where an accepted state change's layers and warp plans are built: 'background' (a nice'd thread; installed at a later render, so the render keeps its time) or 'render' (on the render thread before the accepting group's render: the paper's order, used by evaluate)
    deadline_ms: 45.0                         # render budget (ms): after a render over it the next renders drop optional work in order (the 120 px seam try, then seam searches where the last path still fits, then margin strips; core.formation.render_budget); 0 = never degrade
    seam_every: 4                             # seams searched on every N-th render, kept between while they still fit; 1 = every render
    seam_reuse_difference: 0.02               # degraded renders keep a seam path while the colour difference along it (mean |RGB difference| / 255) is at most this much above its value when the path was found
    late_after_s: 0.1                         # an output later than this after its group was complete counts as late (s)
    bank_cache_dir: ""                        # on-disk cache of the projection bank; empty = memory only
    memory_limit_mb: 0                        # refuse to start when the memory model needs more (MiB); 0 = 80 % of the memory available
    diagnostics_period_s: 1.0                 # period of /diagnostics (s)
    hardware_id: ""                           # hardware_id of the diagnostics; empty = the camchain file name
    warn_rate_fraction: 0.95                  # diagnostics WARN when the output rate falls below this fraction of the input
    warn_drop_percent: 1.0                    # diagnostics WARN above this share of dropped groups (%, last 5 s)
    error_no_output_s: 1.0                    # diagnostics ERROR when images arrive but no ERP was published for this long (s), with the reason
    state_stale_s: 10.0                       # diagnostics WARN when a state job waits and none finished for this long (s), with each kind's age
