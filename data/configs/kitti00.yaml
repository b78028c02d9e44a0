# Config for KITTI 00 as shipped in the gtsam wheel (`fusion convert kitti-gtsam default DIR`).
# Both estimators read these numbers (docs/accuracy.md has the figures and commands).
sensors:
  imu:
    # The dataset's metadata IMU noise (accel 0.01 m/s^2/sqrt(Hz), gyro 1.75e-4 rad/s/sqrt(Hz)) is far too
    # optimistic for this data: the gyro-integrated heading differs from the ground truth by 2.8 deg RMS per
    # 10 s (gyro scale 1.0013, so not a scale error). With it the smoother ends 7 m from the truth. Scaling
    # every density by 60 was the best of 1-500 for the smoother (measured with --gnss-decimate 1 and 10).
    noise_scale: 60
  gnss:
    # The fixes carry no sigma; they lie 0.35 m RMS from the ground truth (fit in `fusion convert`), so
    # 0.5 m per horizontal axis instead of the 1.5 m default for an NMEA quality-1 fix.
    sigma_horizontal_m: 0.5
    # The graph also uses the GNSS altitude: without it the unobserved vertical channel drifts ~6 m over
    # the drive. The document's EKF has no vertical state and holds down at its start value.
    use_altitude: true
