# Stacked omni-radtan rig (a test rig): the four 1280x720 fisheyes of omni_radtan_1280x720.yaml, front and
# back 4 cm above, right and left 4 cm below (like two stacked 360 cameras): baselines with a vertical part.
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
  - [0.0, 0.0, -1.0, 0.04]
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
  - [0.0, -0.0, -1.0, -0.04]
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
  - [0.0, 0.0, -1.0, 0.04]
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
  - [0.0, 0.0, -1.0, -0.04]
  - [0.0, 1.0, 0.0, -0.1]
  - [0.0, 0.0, 0.0, 1.0]
