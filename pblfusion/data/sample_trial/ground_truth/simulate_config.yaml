out: /tmp/samp
seed: 3
n_trials: 1
first_index: 0
id_prefix: sample
trials_per_subject: 1
duration_s: 4.0
noise_scale: 1.0
overwrite: false
sim:
  population:
    name: typical
    label: control
    cadence_steps_per_min:
    - 110.0
    - 7.0
    stride_time_cv: 0.02
    amplitude_cv: 0.04
    offset_sd_deg: 0.7
    lateral_wander_m: 0.04
    subject_offset_sd_deg: 2.0
    subject_scale_sd: 0.07
    severity_sd: 0.0
    step_phase_asymmetry: 0.0
    impaired_side: imu
    impaired:
      stance_fraction: 0.6
      hip_flexion_scale: 1.0
      hip_flexion_offset_deg: 0.0
      knee_scale: 1.0
      knee_offset_deg: 0.0
      ankle_scale: 1.0
      ankle_swing_offset_deg: 0.0
      circumduction_deg: 0.0
      hip_rotation_offset_deg: 0.0
      pelvis_hike_deg: 0.0
      trunk_lean_deg: 0.0
      vault_deg: 0.0
      arm_swing_scale: 1.0
      elbow_offset_deg: 0.0
    sound:
      stance_fraction: 0.6
      hip_flexion_scale: 1.0
      hip_flexion_offset_deg: 0.0
      knee_scale: 1.0
      knee_offset_deg: 0.0
      ankle_scale: 1.0
      ankle_swing_offset_deg: 0.0
      circumduction_deg: 0.0
      hip_rotation_offset_deg: 0.0
      pelvis_hike_deg: 0.0
      trunk_lean_deg: 0.0
      vault_deg: 0.0
      arm_swing_scale: 1.0
      elbow_offset_deg: 0.0
  gait:
    walk_distance_m: 10.0
    heading_deg:
    - -30.0
    - 30.0
    speed_m_s: null
    ground_keypoint_height_m: 0.0
  camera:
    mode: follow
    side: random
    intrinsics:
      width: 1080
      height: 1920
      fx: 1400.0
      fy: 1400.0
      cx: 539.5
      cy: 959.5
      distortion:
      - 0.0
      - 0.0
      - 0.0
      - 0.0
      - 0.0
    height_m:
    - 1.5
    - 0.07
    follow_distance_m:
    - 2.5
    - 3.5
    lateral_offset_m:
    - 0.3
    - 1.0
    pan_distance_m:
    - 3.5
    - 5.0
    track_smoothing_s: 2.0
    aim_height_m: 1.0
    aim_error_deg: 2.0
    roll_deg: 3.0
    roll_wander_deg: 1.0
    hand_bob_hz:
    - 1.4
    - 2.0
    bob_vertical_m: 0.012
    bob_lateral_m: 0.01
    bob_rotation_deg: 0.6
    wander_m: 0.15
    tremor_hz:
    - 8.0
    - 12.0
    tremor_deg: 0.03
  video:
    fps: 30.0
    start_s: 1.0
    frame_jitter_s: 0.001
    dropped_frame_fraction: 0.01
  detector:
    base_std_mm: 18.0
    confidence_half_max_mm: 30.0
    confidence_width_mm: 10.0
    far_gain: 1.0
    far_scale_m: 0.15
    outside_factor: 2.0
    quality_sd: 0.2
    difficulty_slow_sd: 0.25
    difficulty_tau_s: 0.5
    difficulty_white_sd: 0.15
    tau_s: 0.2
    depth_factor: 2.0
    keypoint_sd_m: 0.0025
    white_sd_m: 0.0015
    segment_sd_m: 0.004
    body_sd_m: 0.01
    depth_scale_sd: 0.03
    depth_scale_wander: 0.01
    depth_scale_tau_s: 1.0
    swap_rate_per_s: 0.1
    swap_frames:
    - 2
    - 8
    pixel_sd_px: 2.5
    pixel_corr_sd_px: 1.5
    missed_frame_fraction: 0.01
    missed_burst_s: 0.07
    missed_keypoint_prob: 0.0
  phone:
    gyro_rate_hz: 100.0
    time_jitter_s: 0.0005
    margin_s: 0.2
    gyro_noise_rad_s: 0.005
    gyro_bias_rad_s: 0.005
    attitude: true
    attitude_noise_deg: 0.2
    attitude_slow_deg: 0.5
    camera_misalignment_deg: 0.5
  imu:
    side: r
    kinds:
    - thigh
    - shank
    clock: imu
    accel: true
    orientation_rate_hz: 55.0
    gyro_rate_hz: 562.5
    time_jitter_s: 0.0002
    margin_s: 0.5
    placement_sd_m: 0.02
    gyro_noise_rad_s: 0.01
    gyro_bias_rad_s: 0.01
    accel_noise_m_s2: 0.05
    accel_bias_m_s2: 0.05
    orientation_noise_deg: 0.3
    orientation_slow_deg: 0.4
    wobble_deg: 1.0
    wobble_mm: 0.5
    wobble_band_hz:
    - 3.0
    - 10.0
    heading_offset_deg:
    - -60.0
    - 60.0
    heading_spread_deg: 5.0
    heading_drift_deg: 3.0
    heading_wander_deg: 0.3
    packet_loss_fraction: 0.02
    packet_burst_s: 0.03
    clock_offset_s:
    - -0.3
    - 0.3
    clock_drift_ppm: 20.0
    offset_initial_s: 0.0
    offset_bound_s: 0.5
  body:
    overall_scale_sd: 0.05
    group_scale_sd: 0.03
    marker_offset_sd_m: 0.01
  reference:
    enabled: true
    rate_hz: 100.0
    noise_deg: 1.0
    noise_band_hz:
    - 0.1
    - 3.0
    coordinates:
    - hip_flexion_r
    - hip_flexion_l
    - knee_angle_r
    - knee_angle_l
    - hip_adduction_r
    - hip_adduction_l
    - hip_rotation_r
    - hip_rotation_l
    - ankle_angle_r
    - ankle_angle_l
motion:
  mot_file: null
  time_shift_s: 0.0
