format: pblfusion-trial/1
id: sample_typical_s3_000
subject: sample_typical_subj000_s3
population: control
camera:
  width: 1080
  height: 1920
  fx: 1400.0
  fy: 1400.0
  cx: 539.5
  cy: 959.5
  distortion: [0.0, 0.0, 0.0, 0.0, 0.0]
video: {keypoint_set: bml_movi_87, keypoints: video_keypoints.npz}
phone:
  camera_in_device_wxyz: [0.0, 1.0, 0.0, 0.0]
  gyro: phone_gyro.csv
  attitude: phone_attitude.csv
imus:
- {name: thigh_r, segment: femur_r, clock: imu, orientation: imu/thigh_r_orientation.csv,
  gyro: imu/thigh_r_gyro.csv, accel: imu/thigh_r_accel.csv}
- {name: shank_r, segment: tibia_r, clock: imu, orientation: imu/shank_r_orientation.csv,
  gyro: imu/shank_r_gyro.csv, accel: imu/shank_r_accel.csv}
time_offsets:
  imu: {initial_s: 0.0, bound_s: 0.5}
reference: reference_angles.csv
