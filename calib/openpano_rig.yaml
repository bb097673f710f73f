# openpano_ros default rig: the paper's four 200 degree equidistant fisheyes (Kalibr camchain).
# cam0 front-left, cam1 front-right, cam2 rear-right, cam3 rear-left; optical centres on the
# 28 cm frame (0.14 m from the frame centre on the diagonals), mid-plane between plates 30 mm apart.
# The IMU frame is the flight controller's FLU body frame at the frame centre.
# Topics are relative (pano/camN/image_raw): they follow a node's namespace (one rig per drone).
cam0:
  # front-left
  camera_model: pinhole
  intrinsics: [300.0, 300.0, 639.5, 543.5]
  distortion_model: equidistant
  distortion_coeffs: [-0.012, 0.003, -0.0005, 0.00002]
  resolution: [1280, 1088]
  rostopic: pano/cam0/image_raw
  fov_deg: 200.0
  cam_overlaps: [1, 3]
  T_cam_imu:
  - [ 0.707106781187, -0.707106781187,  0.0,  0.0]
  - [ 0.0,  0.0, -1.000000000000,  0.0]
  - [ 0.707106781187,  0.707106781187,  0.0, -0.140000000000]
  - [ 0.0,  0.0,  0.0,  1.000000000000]
cam1:
  # front-right
  camera_model: pinhole
  intrinsics: [300.0, 300.0, 639.5, 543.5]
  distortion_model: equidistant
  distortion_coeffs: [-0.012, 0.003, -0.0005, 0.00002]
  resolution: [1280, 1088]
  rostopic: pano/cam1/image_raw
  fov_deg: 200.0
  cam_overlaps: [0, 2]
  T_cn_cnm1:
  - [ 0.0,  0.0, -1.000000000000, -0.140000000000]
  - [ 0.0,  1.000000000000,  0.0,  0.0]
  - [ 1.000000000000,  0.0,  0.0, -0.140000000000]
  - [ 0.0,  0.0,  0.0,  1.000000000000]
  T_cam_imu:
  - [-0.707106781187, -0.707106781187,  0.0,  0.0]
  - [ 0.0,  0.0, -1.000000000000,  0.0]
  - [ 0.707106781187, -0.707106781187,  0.0, -0.140000000000]
  - [ 0.0,  0.0,  0.0,  1.000000000000]
cam2:
  # rear-right
  camera_model: pinhole
  intrinsics: [300.0, 300.0, 639.5, 543.5]
  distortion_model: equidistant
  distortion_coeffs: [-0.012, 0.003, -0.0005, 0.00002]
  resolution: [1280, 1088]
  rostopic: pano/cam2/image_raw
  fov_deg: 200.0
  cam_overlaps: [1, 3]
  T_cn_cnm1:
  - [ 0.0,  0.0, -1.000000000000, -0.140000000000]
  - [ 0.0,  1.000000000000,  0.0,  0.0]
  - [ 1.000000000000,  0.0,  0.0, -0.140000000000]
  - [ 0.0,  0.0,  0.0,  1.000000000000]
  T_cam_imu:
  - [-0.707106781187,  0.707106781187,  0.0,  0.0]
  - [ 0.0,  0.0, -1.000000000000,  0.0]
  - [-0.707106781187, -0.707106781187,  0.0, -0.140000000000]
  - [ 0.0,  0.0,  0.0,  1.000000000000]
cam3:
  # rear-left
  camera_model: pinhole
  intrinsics: [300.0, 300.0, 639.5, 543.5]
  distortion_model: equidistant
  distortion_coeffs: [-0.012, 0.003, -0.0005, 0.00002]
  resolution: [1280, 1088]
  rostopic: pano/cam3/image_raw
  fov_deg: 200.0
  cam_overlaps: [2, 0]
  T_cn_cnm1:
  - [ 0.0,  0.0, -1.000000000000, -0.140000000000]
  - [ 0.0,  1.000000000000,  0.0,  0.0]
  - [ 1.000000000000,  0.0,  0.0, -0.140000000000]
  - [ 0.0,  0.0,  0.0,  1.000000000000]
  T_cam_imu:
  - [ 0.707106781187,  0.707106781187,  0.0,  0.0]
  - [ 0.0,  0.0, -1.000000000000,  0.0]
  - [-0.707106781187,  0.707106781187,  0.0, -0.140000000000]
  - [ 0.0,  0.0,  0.0,  1.000000000000]
