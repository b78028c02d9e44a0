# A slow skid-steer ground robot (0.2-1 m/s) on a yard: straight legs, turns on the spot-ish (slow), stops.
# Sensors: an AHRS-style IMU (orientation with a magnetic heading), wheel odometry's body velocity with 5 %
# scale noise per sample, a GPS. No road grade. The ROS test writes it with the IMU rotated 90 deg about two
# axes (tests/test_rosbag.py).
name: skid-steer
description: "Skid-steer robot: 0.2-1 m/s legs, turns, stops; AHRS (magnetic heading), odometry twist, GPS"
duration_s: 180
motion:
  initial_heading_deg: 60
  max_accel_mps2: 0.5
  max_jerk_mps3: 1.0
  max_lateral_accel_mps2: 0.3
  min_turn_s: 4.0
  grade_amplitude_deg: 0.0
  pitch_per_accel_deg: 0.0
  roll_per_lateral_accel_deg: 0.0
  plan:
    - {kind: cruise, duration_s: 5}
    - {kind: accelerate, to_mps: 1.0}
    - {kind: cruise, duration_s: 20}
    - {kind: turn, angle_deg: 90}
    - {kind: accelerate, to_mps: 0.6}
    - {kind: cruise, duration_s: 15}
    - {kind: turn, angle_deg: 90}
    - {kind: accelerate, to_mps: 0.8}
    - {kind: cruise, duration_s: 20}
    - {kind: stop, hold_s: 3}
    - {kind: accelerate, to_mps: 0.2}
    - {kind: cruise, duration_s: 10}
    - {kind: accelerate, to_mps: 0.7}
    - {kind: turn, angle_deg: -90}
    - {kind: accelerate, to_mps: 1.0}
    - {kind: cruise, duration_s: 15}
imu:
  # an industrial MEMS AHRS (Xsens MTi-class): small in-run gyro bias
  accelerometer_noise_density: 1.0e-3
  gyroscope_noise_density: 1.0e-4
  accelerometer_random_walk: 1.0e-4
  gyroscope_random_walk: 1.0e-6
  accel_static_bias: [0.01, -0.01, 0.01]
  gyro_static_bias: [2.0e-5, -2.0e-5, 2.0e-5]
gnss:
  rate_hz: 5
wheel:
  enabled: false
ahrs:
  enabled: true
odometry:
  enabled: true
  scale_noise: 0.05
