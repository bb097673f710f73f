# Omni-radtan (Mei) rig: four 1280x720 fisheyes facing front, right, back and left,
# 10 cm from the centre, topics /omni/<a..d>/image_raw.
cam0:
  camera_model: omni
  intrinsics: [1.8, 760.0, 762.0, 641.2, 358.7]
  distortion_model: radtan
  distortion_coeffs: [-0.06, 0.09, 0.0003, -0.0002]
  resolution: [1280, 720]
  rostopic: /omni/a/image_raw
  fov_deg: 200.0
  T_cam_imu:
  - [0.0, -1.0, 0.0, 0.0]
  - [0.0, 0.0, -1.0, 0.0]
  - [1.0, 0.0, 0.0, -0.1]
  - [0.0, 0.0, 0.0, 1.0]
cam1:
  camera_model: omni
  intrinsics: [1.8, 760.0, 762.0, 641.2, 358.7]
  distortion_model: radtan
  distortion_coeffs: [-0.06, 0.09, 0.0003, -0.0002]
  resolution: [1280, 720]
  rostopic: /omni/b/image_raw
  fov_deg: 200.0
  T_cam_imu:
  - [-1.0, -0.0, 0.0, 0.0]
  - [0.0, -0.0, -1.0, 0.0]
  - [0.0, -1.0, 0.0, -0.1]
  - [0.0, 0.0, 0.0, 1.0]
cam2:
  camera_model: omni
  intrinsics: [1.8, 760.0, 762.0, 641.2, 358.7]
  distortion_model: radtan
  distortion_coeffs: [-0.06, 0.09, 0.0003, -0.0002]
  resolution: [1280, 720]
  rostopic: /omni/c/image_raw
  fov_deg: 200.0
  T_cam_imu:
  - [0.0, 1.0, 0.0, 0.0]
  - [0.0, 0.0, -1.0, 0.0]
  - [-1.0, 0.0, 0.0, -0.1]
  - [0.0, 0.0, 0.0, 1.0]
cam3:
  camera_model: omni
  intrinsics: [1.8, 760.0, 762.0, 641.2, 358.7]
  distortion_model: radtan
  distortion_coeffs: [-0.06, 0.09, 0.0003, -0.0002]
  resolution: [1280, 720]
  rostopic: /omni/d/image_raw
  fov_deg: 200.0
  T_cam_imu:
  - [1.0, -0.0, 0.0, 0.0]
  - [0.0, 0.0, -1.0, 0.0]
  - [0.0, 1.0, 0.0, -0.1]
  - [0.0, 0.0, 0.0, 1.0]
