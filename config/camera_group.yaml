# camera_group: synchronized four-camera groups (synthetic rig by default, folder, V4L2, bag).
# ros2 run openpano_ros camera_group --ros-args --params-file config/camera_group.yaml
# Lists left commented out are unset (empty lists cannot be typed in a params file).
/**/camera_group:                             # any namespace (one rig per drone)
  ros__parameters:
    managed: false                            # a lifecycle node driven by lifecycle_msgs transitions (false: active at start)
    source: "synthetic"                       # image source: 'synthetic' (built-in synthetic rig), 'folder', 'v4l2' or 'bag'
    rate_hz: 20.0                             # group rate (Hz); 0 publishes as fast as possible (unpaced)
    calib: ""                                 # Kalibr camchain YAML; empty = the installed default rig (calib/openpano_rig.yaml)
    hardware_id: ""                           # hardware_id of the diagnostics; empty = the camchain file name
    folder: ""                                # image folder ('folder' source): cam0..cam3 subfolders or <key>_cam<i>.png files
    devices: ["/dev/video0", "/dev/video1", "/dev/video2", "/dev/video3"]  # V4L2 devices in camera order ('v4l2' source)
    v4l2_fourcc: ""                           # V4L2 pixel format to request, e.g. 'MJPG'; empty = driver default
    max_group_spread_s: 0.005                 # 'v4l2': longest capture-time spread of one trigger's frames (s)
    bag: ""                                   # bag path ('bag' source)
    # bag_topics: []                          # image topics in the bag in camera order; unset = the camchain's rostopic entries
    encoding: "rgb8"                          # published encoding: rgb8, bgr8, mono8 or bayer_rggb8/bggr8/gbrg8/grbg8
    publish_separate: true                    # publish the per-camera image_raw and camera_info topics
    publish_compressed: false                 # also publish JPEG <image topic>/compressed per camera
    jpeg_quality: 90                          # JPEG quality of the compressed topics (1-100)
    fourup_layout: ""                         # also publish the four images as one: '' (off), '1x4' (side by side) or '2x2'
    fourup_topic: "pano/fourup/image_raw"     # topic of the 4-up image
    synthetic_scene: "near"                   # synthetic scene: 'near' (obstacles in the overlaps) or 'far'
    synthetic_groups: 8                       # length of the cached synthetic sequence (groups, played in a loop)
    synthetic_photometric: "field"            # synthetic camera gains/vignetting/noise: 'field' or 'none'
    synthetic_cache_dir: ""                   # cache of rendered synthetic sequences; empty = $OPENPANO_CACHE/synthetic or ~/.cache/openpano_ros/synthetic
    loop: true                                # replay folder/bag/synthetic sequences in a loop
    max_groups: 0                             # stop publishing after this many groups (0 = unlimited)
    wait_for_subscribers: 0                   # before the first group, wait up to wait_for_subscribers_s for this many subscribers on the first image topic
    wait_for_subscribers_s: 10.0              # the longest wait for wait_for_subscribers (s), then publish anyway
    topic_prefix: "pano"                      # camera topics are <topic_prefix>/cam{i}/image_raw and .../camera_info (relative: in the namespace)
    frame_id_prefix: "pano_cam"               # camera frame ids are <frame_id_prefix>{i}
    group_topic: "pano/group"                 # per-group std_msgs/Header topic (empty = off)
    group_frame_id: "pano_body"               # frame_id of the per-group header
    pose_topic: ""                            # per-group PoseStamped of the FLU body where the source knows the pose (synthetic; bag: its own on this topic); empty = off
    reliability: "reliable"                   # publisher reliability: 'reliable' (serves reliable and best-effort subscribers) or 'best_effort'
    depth: 2                                  # publisher history depth
