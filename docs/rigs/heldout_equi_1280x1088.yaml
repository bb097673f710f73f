# Held-out benchmark rig: four equidistant fisheyes 1280x1088 with intrinsics unlike the
# built-in rig, counter-clockwise camera order (front-right first), cameras tilted by -5..4 deg,
# optical centres 17 cm from the centre, topics /rig/<position>/image_raw.
cam0:
  camera_model: pinhole
  intrinsics: [322.0, 321.5, 642.3, 540.1]
  distortion_model: equidistant
  distortion_coeffs: [-0.018, 0.0042, -0.0008, 5.0e-05]
  resolution: [1280, 1088]
  rostopic: /rig/front_right/image_raw
  fov_deg: 200.0
  T_cam_imu:
  - [-0.642787609687, -0.766044443119, 0.0, -0.0]
  - [0.053436559083, -0.044838597018, -0.99756405026, -0.011858600537]
  - [0.764178397357, -0.641221811376, 0.069756473744, -0.169585888544]
  - [0.0, 0.0, 0.0, 1.0]
cam1:
  camera_model: pinhole
  intrinsics: [323.0, 322.5, 640.3, 541.1]
  distortion_model: equidistant
  distortion_coeffs: [-0.018, 0.0042, -0.0008, 5.0e-05]
  resolution: [1280, 1088]
  rostopic: /rig/front_left/image_raw
  fov_deg: 200.0
  T_cam_imu:
  - [0.766044443119, -0.642787609687, 0.0, -0.0]
  - [-0.033640904214, -0.040091668455, -0.998629534755, 0.008897112561]
  - [0.641906691607, 0.764994605833, -0.052335956243, -0.169767020908]
  - [0.0, 0.0, 0.0, 1.0]
cam2:
  camera_model: pinhole
  intrinsics: [324.0, 323.5, 638.3, 542.1]
  distortion_model: equidistant
  distortion_coeffs: [-0.018, 0.0042, -0.0008, 5.0e-05]
  resolution: [1280, 1088]
  rostopic: /rig/rear_left/image_raw
  fov_deg: 200.0
  T_cam_imu:
  - [0.642787609687, 0.766044443119, 0.0, -0.0]
  - [-0.026734565517, 0.022432964065, -0.999390827019, -0.005932914439]
  - [-0.765577789542, 0.642396040842, 0.034899496703, -0.169896440593]
  - [0.0, 0.0, 0.0, 1.0]
cam3:
  camera_model: pinhole
  intrinsics: [325.0, 324.5, 636.3, 543.1]
  distortion_model: equidistant
  distortion_coeffs: [-0.018, 0.0042, -0.0008, 5.0e-05]
  resolution: [1280, 1088]
  rostopic: /rig/rear_right/image_raw
  fov_deg: 200.0
  T_cam_imu:
  - [-0.766044443119, 0.642787609687, 0.0, -0.0]
  - [0.056022631551, 0.066765172418, -0.996194698092, 0.014816476267]
  - [-0.640341608769, -0.763129412738, -0.087155742748, -0.169353098676]
  - [0.0, 0.0, 0.0, 1.0]
