# Config for KITTI 00 as shipped in the gtsam wheel (`fusion convert kitti-gtsam default DIR`).
#
# The dataset's own IMU noise (KittiEquivBiasedImu_metadata.txt: accel 0.01 m/s^2/sqrt(Hz), gyro
# 1.75e-4 rad/s/sqrt(Hz)) is far too optimistic for this data: the smoother trusts the IMU, its GNSS
# residuals grow, and it ends 7 m (horizontal ATE) from the ground truth with every fix. Scaling every
# density by 30 gives 0.64 m. Measured with: fusion run DIR --estimator isam2 --config data/configs/kitti00.yaml
# (docs/accuracy.md). Both estimators read the same numbers.
sensors:
  imu:
    noise_scale: 30
  # The graph also uses the GNSS altitude (sigma from the fix): without it the unobserved vertical channel
  # drifts ~6 m over the drive. The document's EKF has no vertical state and holds down at its start value.
  gnss:
    use_altitude: true
