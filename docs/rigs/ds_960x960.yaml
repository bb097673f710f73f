# Double-sphere rig: four 960x960 fisheyes, cameras from rear-left clockwise,
# 12 cm from the centre, topics /ds_rig/<position>/image.
cam0:
  camera_model: ds
  intrinsics: [-0.19, 0.59, 255.0, 255.0, 479.5, 480.5]
  distortion_model: none
  distortion_coeffs: []
  resolution: [960, 960]
  rostopic: /ds_rig/rear_left/image
  fov_deg: 195.0
  T_cam_imu:
  - [0.707106781187, 0.707106781187, 0.0, -0.0]
  - [0.0, 0.0, -1.0, 0.0]
  - [-0.707106781187, 0.707106781187, 0.0, -0.12]
  - [0.0, 0.0, 0.0, 1.0]
cam1:
  camera_model: ds
  intrinsics: [-0.19, 0.59, 255.0, 255.0, 480.5, 479.5]
  distortion_model: none
  distortion_coeffs: []
  resolution: [960, 960]
  rostopic: /ds_rig/front_left/image
  fov_deg: 195.0
  T_cam_imu:
  - [0.707106781187, -0.707106781187, 0.0, -0.0]
  - [0.0, 0.0, -1.0, 0.0]
  - [0.707106781187, 0.707106781187, 0.0, -0.12]
  - [0.0, 0.0, 0.0, 1.0]
cam2:
  camera_model: ds
  intrinsics: [-0.19, 0.59, 255.0, 255.0, 481.5, 478.5]
  distortion_model: none
  distortion_coeffs: []
  resolution: [960, 960]
  rostopic: /ds_rig/front_right/image
  fov_deg: 195.0
  T_cam_imu:
  - [-0.707106781187, -0.707106781187, 0.0, 0.0]
  - [0.0, -0.0, -1.0, 0.0]
  - [0.707106781187, -0.707106781187, 0.0, -0.12]
  - [0.0, 0.0, 0.0, 1.0]
cam3:
  camera_model: ds
  intrinsics: [-0.19, 0.59, 255.0, 255.0, 482.5, 477.5]
  distortion_model: none
  distortion_coeffs: []
  resolution: [960, 960]
  rostopic: /ds_rig/rear_right/image
  fov_deg: 195.0
  T_cam_imu:
  - [-0.707106781187, 0.707106781187, 0.0, 0.0]
  - [-0.0, 0.0, -1.0, 0.0]
  - [-0.707106781187, -0.707106781187, 0.0, -0.12]
  - [0.0, 0.0, 0.0, 1.0]
