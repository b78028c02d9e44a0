# ORACLE config for KITTI 00 (`fusion convert kitti-gtsam default DIR`): its values were chosen against the
# ground truth this project reports against. It gives an upper bound only (the "oracle" rows of
# docs/accuracy.md); a user without ground truth cannot reach these values this way. The default config
# (no --config) is what the other figures use; `fusion tune` estimates the noise from the data alone.
sensors:
  imu:
    # The dataset's metadata IMU noise (accel 0.01 m/s^2/sqrt(Hz), gyro 1.75e-4 rad/s/sqrt(Hz)) is far too
    # optimistic for this data: the gyro-integrated heading differs from the ground truth by 2.8 deg RMS per
    # 10 s (gyro scale 1.0013, so not a scale error). Scaling every density by 60 was the best of 1-500 for
    # the smoother, measured against the ground truth with --gnss-decimate 1 and 10: tuning on the test.
    noise_scale: 60
  gnss:
    # The fixes carry no sigma; they lie 0.35 m RMS from the ground truth (the converter's fit against the
    # truth), so 0.5 m per horizontal axis instead of the 1.5 m default for an NMEA quality-1 fix.
    sigma_horizontal_m: 0.5
    # (the GNSS altitude is used by default now: sensors.gnss.use_altitude)
