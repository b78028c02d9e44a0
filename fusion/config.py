"""Typed configuration: one pydantic model per subsystem, loaded from YAML.

Every field has a default and a unit in its description; unknown keys are rejected (``extra="forbid"``) with
the dotted path of the offending key. :func:`dump_config` writes the resolved config next to any output, so
a result can be reproduced from it. ``docs/configuration.md`` lists the fields.
"""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from fusion.errors import ConfigError
from fusion.choices import EkfBackend
from fusion.fileio.yamlfile import read_mapping
from vo.config import VoConfig


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


class ValidationConfig(_Model):
    """Bounds of physically possible values; a sample outside them is rejected as an impossible value."""

    max_abs_accel_mps2: float = Field(160.0, gt=0, description="per-axis absolute specific force bound [m/s^2] (16 g)")
    max_abs_gyro_radps: float = Field(35.0, gt=0, description="per-axis absolute angular rate bound [rad/s] (~2000 deg/s)")
    max_abs_speed_mps: float = Field(120.0, gt=0, description="absolute vehicle speed bound [m/s]")
    min_alt_m: float = Field(-1000.0, description="lowest plausible ellipsoidal height [m]")
    max_alt_m: float = Field(20000.0, description="highest plausible ellipsoidal height [m]")
    max_issues: int = Field(20, ge=1, description="stop listing problems in one file after this many [count]")
    plausibility: bool = Field(True, description="unit and plausibility checks at load (accelerometer unit from "
                               "gravity, gyro unit from the GNSS course rate, wheel speed against the GNSS speed; "
                               "fusion/tools/plausibility.py): a likely unit mistake is an error")


class SyncConfig(_Model):
    """Time synchronisation (seed: "Time-synchronization"). The master clock is declared by each dataset."""

    estimate_offsets: bool = Field(False, description="fusion info: estimate the IMU's and the position tracks' "
                                   "clock offsets onto the GNSS clock by yaw-rate correlation")
    max_offset_s: float = Field(1.0, gt=0, description="search range of the offset estimate [s]")
    min_speed_mps: float = Field(3.0, ge=0, description="course samples below this speed are not used [m/s]")
    course_smooth_s: float = Field(0.0, ge=0, description="average velocity and gyro over this window before "
                                   "the course rate (slow vehicles: a noisy course) [s]")
    min_correlation: float = Field(0.5, gt=0, le=1, description="an estimate below this correlation is reported "
                                   "as unreliable [-]")
    reorder_window_s: float = Field(0.0, ge=0, description="a session holds records this long to restore their "
                                    "time order (0 = apply on arrival; later ones are late: the graph inserts them "
                                    "at their time, the EKF refuses them) [s]")


class LowPassConfig(_Model):
    """First-order IIR ``y_k = a y_{k-1} + (1 - a) x_k`` (seed, IMU pre-processing)."""

    enabled: bool = Field(False, description="apply the low-pass filter to accel and gyro")
    alpha: float = Field(0.5, ge=0, lt=1, description="smoothing factor a [-]; DC group delay a/(1-a) samples")
    init_with_first_sample: bool = Field(True, description="start from y_0 = x_0 instead of 0 (no start-up transient)")


class ImuRedundancyConfig(_Model):
    """Several IMUs (``imu0`` + ``imu1``): one virtual IMU at the primary's position, their consistency test,
    the isolation of a faulty unit, and the wheel-speed fallback when no IMU is left
    (``docs/faults.md``, "Redundant IMU")."""

    use_all_imus: bool = Field(True, description="fuse every IMU of the dataset (false = the first IMU only)")
    window_s: float = Field(0.2, gt=0, description="consistency test window: the chi-square is on the window means "
                            "of the lever-arm compensated difference [s]")
    probability: float = Field(0.9999, gt=0, lt=1, description="chi-square quantile of the test (3 dof each for "
                               "accelerometer and gyroscope) [-]")
    accel_floor_mps2: float = Field(0.03, ge=0, description="1-sigma added to the difference's white-noise sigma: "
                                    "bias drift and lever-arm modelling between the units [m/s^2]")
    gyro_floor_radps: float = Field(0.003, ge=0, description="the same for the gyroscopes [rad/s]")
    learn_s: float = Field(2.0, ge=0, description="the mean difference (the units' bias difference) is learnt over "
                           "this long before the test is armed [s]")
    difference_tau_s: float = Field(60.0, gt=0, description="time constant of the mean difference's update while "
                                    "consistent [s]")
    stuck_samples: int = Field(10, ge=2, description="this many identical consecutive samples (all six channels): "
                               "the unit is stuck [count]")
    dropout_s: float = Field(0.1, gt=0, description="a unit without a sample for this long is lost [s]")
    fallback_after_s: float = Field(0.5, gt=0, description="no IMU sample for this long: the fallback starts "
                                    "(shorter gaps, and gaps before the IMU ran this long, hold the last sample) [s]")
    wait_s: float = Field(0.05, ge=0, description="the virtual IMU waits this long for the other unit's sample [s]")
    isolate_after_s: float = Field(0.4, gt=0, description="after a disagreement, the wheel-speed evidence collected "
                                   "this long decides which unit is faulty [s]")
    readmit_s: float = Field(5.0, gt=0, description="an excluded unit returns after this long consistent [s]")
    fallback: bool = Field(True, description="no IMU left: synthesise the IMU stream from wheel speed (per-wheel "
                           "speeds give the yaw rate) and the last gravity direction, so the estimate never stops")
    fallback_rate_hz: float = Field(100.0, gt=0, description="rate of the synthesised IMU samples [Hz]")
    fallback_accel_noise_density: float = Field(0.3, gt=0, description="graph: the synthesised specific force's "
                                                "white-noise density (grade changes, dv/dt from the wheel speed); "
                                                "the EKF keeps its process noise [m/s^2/sqrt(Hz)]")
    fallback_gyro_noise_density: float = Field(0.01, gt=0, description="graph: the same for the synthesised "
                                               "body rate (wheel yaw rate; roll and pitch rates taken as zero) "
                                               "[rad/s/sqrt(Hz)]")


class ImuScreenConfig(_Model):
    """IMU spike screening, per unit, before the units are fused (``docs/faults.md``, "IMU spike screening"):
    a sample whose jump from the last good sample is far outside what the recent sample-to-sample changes
    (robust: their median absolute deviation) and the unit's declared white noise allow is replaced by the
    last good sample, and the unit is SUSPECT for ``hold_s``."""

    enabled: bool = Field(True, description="screen every IMU unit's samples for spikes")
    window_s: float = Field(0.5, gt=0, description="the recent sample-to-sample changes the robust scale is taken "
                            "over [s]")
    k_sigma: float = Field(60.0, gt=0, description="a jump from the last good sample beyond this many robust "
                           "sigmas (on any axis) is a spike [-]")
    max_spike_s: float = Field(0.2, gt=0, description="a run of flagged samples longer than this is a level change, "
                               "not a spike: the samples are taken and the screening restarts from them [s]")
    hold_s: float = Field(1.0, ge=0, description="the unit stays SUSPECT this long after its last flagged sample [s]")


class ImuPreprocessConfig(_Model):
    lowpass: LowPassConfig = LowPassConfig()
    redundancy: ImuRedundancyConfig = ImuRedundancyConfig()
    screen: ImuScreenConfig = ImuScreenConfig()
    calibration_file: Path | None = Field(None, description="IMU calibration YAML (static bias, aging, L(T)); none = no correction")


class GnssPreprocessConfig(_Model):
    datum_lat_deg: float | None = Field(None, ge=-90, le=90, description="NED datum latitude [deg]; none = first valid fix")
    datum_lon_deg: float | None = Field(None, ge=-180, le=360, description="NED datum longitude [deg]")
    datum_alt_m: float | None = Field(None, description="NED datum ellipsoidal height [m]; none = that of the first valid fix")
    use_altitude: bool = Field(True, description="keep the down component of the fixes (`fusion info`'s summary; "
                               "the estimators follow sensors.gnss.use_altitude)")
    min_fix_quality: int = Field(1, ge=0, le=8, description="fixes below this NMEA quality are dropped [0-8]")


class CameraPreprocessConfig(_Model):
    grey: bool = Field(True, description="convert RGB/BGR images to grey")
    downsample: int = Field(1, ge=1, le=16, description="integer downsampling factor; intrinsics are scaled to match [-]")


class PreprocessConfig(_Model):
    imu: ImuPreprocessConfig = ImuPreprocessConfig()
    gnss: GnssPreprocessConfig = GnssPreprocessConfig()
    camera: CameraPreprocessConfig = CameraPreprocessConfig()


# --------------------------------------------------------------------------- sensor models (shared)
class ImuModelConfig(_Model):
    """IMU noise (Kalibr ``imu.yaml`` names, continuous-time densities). ``None`` = the dataset's value,
    else the default given here."""

    accelerometer_noise_density: float | None = Field(None, gt=0, description="[m/s^2/sqrt(Hz)]; fallback 2e-3")
    accelerometer_random_walk: float | None = Field(None, gt=0, description="[m/s^3/sqrt(Hz)]; fallback 3e-4")
    gyroscope_noise_density: float | None = Field(None, gt=0, description="[rad/s/sqrt(Hz)]; fallback 1.7e-4")
    gyroscope_random_walk: float | None = Field(None, gt=0, description="[rad/s^2/sqrt(Hz)]; fallback 2e-6")
    noise_scale: float = Field(1.0, gt=0, description="multiplies every density (tuning for real IMUs) [-]")
    noise_file: Path | None = Field(None, description="Kalibr imu.yaml (from `fusion calibrate imu-noise`); fills "
                                    "the densities not set here; a relative path is relative to the config file")


class GnssModelConfig(_Model):
    """GNSS position measurement on north/east and its condition evaluator (seed, "Error handling")."""

    sigma_horizontal_m: float | None = Field(None, gt=0, description="1-sigma per horizontal axis [m]; none = the "
                                             "fix's reported sigma, else by fix quality (1.5 m GPS, 0.7 DGPS, 0.3 float, 0.02 fixed RTK)")
    sigma_vertical_m: float | None = Field(None, gt=0, description="1-sigma of the down component (with "
                                           "use_altitude) [m]; none = the fix's reported vertical sigma, else "
                                           "vertical_sigma_ratio x the horizontal one (`fusion tune` estimates it)")
    sigma_floor_m: float = Field(0.05, gt=0, description="lower bound on the sigma used [m]")
    sigma_scale: float = Field(1.0, gt=0, description="multiplies the sigma (receivers are often optimistic) [-]")
    max_sigma_m: float = Field(1000.0, gt=0, description="refuse fixes whose sigma exceeds this: they carry no "
                               "position information and only make the graph ill-conditioned [m]")
    lever_arm_m: tuple[float, float, float] | None = Field(None, description="antenna in the body frame (FRD) [m]; none = dataset")
    min_fix_quality: int = Field(1, ge=0, le=8, description="reject fixes of lower NMEA quality [0-8]")
    max_hdop: float = Field(5.0, gt=0, description="reject fixes with a larger HDOP (when reported) [-]")
    min_satellites: int = Field(4, ge=0, description="reject fixes with fewer satellites (when reported) [count]")
    gate_probability: float = Field(0.9999, gt=0, lt=1, description="chi-square NIS gate, 2 dof [-]; 0.9999 = 18.4")
    robust: str = Field("huber", pattern="^(none|huber|cauchy)$", description="graph: robust kernel on GNSS factors")
    robust_k: float = Field(2.0, gt=0, description="graph: kernel width in sigmas [-]")
    use_altitude: bool = Field(True, description="use the down component when the fix carries an altitude (the "
                               "graph: a 3-D factor; the EKF, with no vertical state: it reports a 1-D filter of the "
                               "fixes' down, ekf.down_rate_sigma_mps); false = north/east only, as the document [-]")
    vertical_sigma_ratio: float = Field(2.0, gt=0, description="down 1-sigma = this x the horizontal one when the "
                                        "fix states no vertical sigma (NMEA: VDOP is about 2x HDOP) [-]")


class VoModelConfig(_Model):
    """Monocular VO between keyframes, used scale-free: relative rotation and translation direction."""

    enabled: bool = True
    sigma_rotation_deg: float = Field(0.2, gt=0, description="relative rotation 1-sigma per axis [deg]")
    sigma_direction_deg: float = Field(3.0, gt=0, description="translation direction 1-sigma [deg]")
    min_tracked: int = Field(30, ge=0, description="reject VO with fewer tracked features [count]")
    min_inlier_ratio: float = Field(0.3, ge=0, le=1, description="reject VO with a lower RANSAC inlier ratio [-]")
    min_baseline_m: float = Field(0.5, ge=0, description="skip the direction term when the vehicle moved less [m]")
    gate_probability: float = Field(0.9999, gt=0, lt=1, description="chi-square NIS gate [-]")
    robust: str = Field("huber", pattern="^(none|huber|cauchy)$", description="graph: robust kernel on VO factors")
    robust_k: float = Field(2.0, gt=0, description="graph: kernel width in sigmas [-]")


class VoPositionModelConfig(_Model):
    """Metric VO positions (geodetic), as in the planetary-rover data. VO drifts: its positions are
    odometry, so by default only their displacements are used (``relative``: north/east displacement between
    samples ``interval_s`` apart, sigma the two samples' sigmas combined). ``absolute`` uses each position as
    a fix, which is right only for a VO that does not drift."""

    enabled: bool = True
    mode: str = Field("relative", pattern="^(relative|absolute)$", description="relative (displacements) or "
                      "absolute (positions as fixes)")
    interval_s: float = Field(1.0, gt=0, description="relative: least time between the two samples of a "
                              "displacement [s]")
    max_interval_s: float = Field(3.0, gt=0, description="relative: a gap longer than this breaks the chain (the "
                                  "VO may have lost track) [s]")
    sigma_floor_m: float = Field(0.05, gt=0, description="lower bound on the sigma used [m]")
    sigma_default_m: float = Field(1.0, gt=0, description="sigma when the file has none [m]")
    sigma_scale: float = Field(1.0, gt=0, description="multiplies every sigma, the file's or the default "
                               "(`fusion tune` estimates it) [-]")
    gate_probability: float = Field(0.9999, gt=0, lt=1)
    robust: str = Field("huber", pattern="^(none|huber|cauchy)$", description="graph: robust kernel")
    robust_k: float = Field(2.0, gt=0, description="graph: kernel width in sigmas [-]")


class WheelModelConfig(_Model):
    """Vehicle speed (CAN) along body x."""

    enabled: bool = True
    sigma_mps: float = Field(0.1, gt=0, description="speed 1-sigma [m/s]")
    scale: float = Field(1.0, gt=0, description="true speed = scale * reported speed [-]")
    scale_sigma: float = Field(0.02, ge=0, le=0.5, description="1-sigma of the unknown remaining speed scale (tyre "
                               "radius): the graph estimates it (prior 1 +- this), the EKF adds scale_sigma x speed "
                               "to its speed sigma; 0 = trust `scale` [-]")
    scale_random_walk: float = Field(1e-4, gt=0, description="graph: the scale is a random walk, one value per "
                                     "keyframe (tyre pressure and wear change it slowly; a variable for the whole "
                                     "drive would make every iSAM2 update grow with the drive) [1/sqrt(s)]")
    gate_probability: float = Field(0.9999, gt=0, lt=1)


class NonholonomicConfig(_Model):
    """A car does not slide sideways or jump: body lateral and vertical velocity are ~0 (a pseudo-measurement)."""

    enabled: bool = Field(True, description="apply the constraint (ground vehicles)")
    sigma_lateral_mps: float = Field(0.3, gt=0, description="lateral body velocity 1-sigma (side-slip, lever arm) [m/s]")
    sigma_vertical_mps: float = Field(0.3, gt=0, description="vertical body velocity 1-sigma [m/s]")
    rate_hz: float = Field(10.0, gt=0, description="EKF: rate of the pseudo-measurement (the graph: every keyframe) [Hz]")
    mount_pitch_deg: float = Field(0.0, ge=-45, le=45, description="graph: the vehicle's pitch in the body (IMU) "
                                   "frame, the axes the rows hold in (an IMU mounted tilted in the car); the "
                                   "estimate's prior mean [deg]")
    mount_yaw_deg: float = Field(0.0, ge=-45, le=45, description="graph: the vehicle's yaw in the body frame (an IMU "
                                 "mounted turned); the estimate's prior mean [deg]")
    mount_sigma_deg: float = Field(5.0, ge=0, description="graph: prior 1-sigma of the estimated mount pitch around "
                                   "mount_pitch_deg; 0 = taken as given [deg]")
    mount_yaw_sigma_deg: float = Field(0.0, ge=0, description="graph: prior 1-sigma of the estimated mount yaw around "
                                       "mount_yaw_deg; 0 = taken as given (the default: with GNSS the yaw is "
                                       "hardly told from a heading error, docs/graph.md) [deg]")
    mount_random_walk_deg: float = Field(0.005, gt=0, description="graph: the mount is a random walk, one value per "
                                         "keyframe (a bracket does not move: this only keeps each variable local in "
                                         "time, like the wheel-speed scale's) [deg/sqrt(s)]")


class InitConfig(_Model):
    """Initial state: roll/pitch from gravity, yaw from config or the GNSS course (wait for motion)."""

    heading_deg: float | None = Field(None, description="known initial heading [deg from north]; none = GNSS course")
    min_speed_mps: float = Field(3.0, gt=0, description="start once GNSS speed exceeds this (course is then reliable) [m/s]")
    gravity_window_s: float = Field(1.0, gt=0, description="IMU averaging window for roll/pitch [s]")
    max_course_change_deg: float = Field(5.0, gt=0, description="start only when the gyro shows less heading change "
                                         "over the window before a receiver's course (driving straight) [deg]")
    max_chord_turn_deg: float = Field(60.0, gt=0, description="a course from two fixes (no receiver course) is "
                                      "corrected by the gyro's heading profile between them; start from it only "
                                      "when the turn over the interval is below this [deg]")
    sigma_position_m: float = Field(2.0, gt=0, description="initial position 1-sigma per axis [m]")
    sigma_velocity_mps: float = Field(0.5, gt=0, description="initial velocity 1-sigma per axis [m/s]")
    sigma_yaw_deg: float = Field(5.0, gt=0, description="initial yaw 1-sigma [deg]")
    sigma_tilt_deg: float = Field(1.0, gt=0, description="initial roll/pitch 1-sigma [deg]")
    sigma_accel_bias_mps2: float = Field(0.1, gt=0, description="graph: prior on the accelerometer bias [m/s^2]")
    sigma_gyro_bias_radps: float = Field(1e-3, gt=0, description="graph: prior on the gyroscope bias [rad/s]")
    standstill_bias: bool = Field(True, description="graph: take the gyro bias prior from a standstill before the "
                                  "start (speed sensors at rest) instead of sigma_gyro_bias_radps")
    standstill_speed_mps: float = Field(0.05, gt=0, description="at most this speed (wheel, odometry, GNSS) counts "
                                        "as standing still [m/s]")
    standstill_min_s: float = Field(1.0, gt=0, description="shortest standstill to average the gyro over [s]")
    standstill_max_rate_dps: float = Field(0.5, gt=0, description="a standstill whose mean gyro rate exceeds this on "
                                           "an axis is a turn on the spot, not a bias [deg/s]")
    standstill_wait_s: float = Field(10.0, ge=0, description="without GNSS, wait up to this long for a standstill at "
                                     "the start to end before starting, so its whole length gives the bias [s]")
    standstill_bias_in_run: bool = Field(True, description="graph: each standstill after the start (wheel speed or "
                                         "odometry at rest for at least standstill_min_s; a long one every "
                                         "standstill_wait_s) adds a gyro bias prior from its mean rate, a zero "
                                         "angular rate update")


class OrientationModelConfig(_Model):
    """Absolute attitude from an IMU/AHRS (``sensor_msgs/Imu.orientation``; ``orientation`` streams)."""

    enabled: bool = True
    sigma_tilt_deg: float = Field(1.0, gt=0, description="roll/pitch 1-sigma when the source gives none [deg]")
    sigma_yaw_deg: float = Field(3.0, gt=0, description="yaw 1-sigma when the source gives none [deg]")
    sigma_floor_deg: float = Field(0.2, gt=0, description="no sigma below this (reported sigmas are often "
                                   "optimistic, and the samples are correlated) [deg]")
    magnetic_sigma_yaw_deg: float = Field(5.0, gt=0, description="yaw 1-sigma floor of a magnetic heading "
                                          "(local disturbances, declination error) [deg]")
    use_tilt: bool = Field(True, description="use roll/pitch too (else the yaw only)")
    rate_hz: float = Field(10.0, gt=0, description="EKF: at most this rate (the samples' errors are correlated) [Hz]")
    gate_probability: float = Field(0.9999, gt=0, lt=1)
    robust: str = Field("huber", pattern="^(none|huber|cauchy)$", description="graph: robust kernel")
    robust_k: float = Field(1.345, gt=0)


class BodyVelocityModelConfig(_Model):
    """Velocity in body axes from wheel odometry (``nav_msgs/Odometry.twist``; ``body_velocity`` streams)."""

    enabled: bool = True
    sigma_mps: float = Field(0.05, gt=0, description="per-axis 1-sigma when the source gives none [m/s]")
    sigma_floor_mps: float = Field(0.02, gt=0, description="no sigma below this [m/s]")
    scale_sigma: float = Field(0.05, ge=0, description="relative 1-sigma of the odometry's speed scale, added "
                               "(x speed) in quadrature to the forward sigma [-]")
    rate_hz: float = Field(5.0, gt=0, description="EKF: at most this rate [Hz]")
    gate_probability: float = Field(0.9999, gt=0, lt=1)
    graph_mode: str = Field("displacement", pattern="^(displacement|keyframe)$",
                            description="graph: `displacement` integrates every twist sample between two keyframes "
                            "into one body-frame displacement factor; `keyframe` uses the sample nearest each "
                            "keyframe as a velocity factor (the others unused)")
    use_pose: bool = Field(False, description="use the odometry's pose (nav_msgs/Odometry.pose, when the stream has "
                           "it) as body-frame displacements instead of its twist (one or the other: both carry the "
                           "same motion); graph: between keyframes, EKF: through its clone at rate_hz")
    pose_sigma_sqrt_m: float = Field(0.02, gt=0, description="1-sigma per axis of a pose displacement per square root "
                                     "of the distance it spans (a random walk in the distance driven) [m/sqrt(m)]")
    pose_sigma_floor_m: float = Field(0.002, gt=0, description="no pose-displacement sigma below this per axis [m]")


class SensorsConfig(_Model):
    """The one sensor-model definition shared by the EKF and the factor graph."""

    imu: ImuModelConfig = ImuModelConfig()
    gnss: GnssModelConfig = GnssModelConfig()
    vo: VoModelConfig = VoModelConfig()
    vo_position: VoPositionModelConfig = VoPositionModelConfig()
    wheel: WheelModelConfig = WheelModelConfig()
    nonholonomic: NonholonomicConfig = NonholonomicConfig()
    orientation: OrientationModelConfig = OrientationModelConfig()
    body_velocity: BodyVelocityModelConfig = BodyVelocityModelConfig()
    init: InitConfig = InitConfig()


class EkfConfig(_Model):
    """The document's EKF baseline (``docs/ekf-baseline.md``)."""

    backend: EkfBackend = Field(EkfBackend.AUTO, description="auto (C++ when built, else Python), cpp (the C++ core "
                                "of fusion/rt; an error when it is not built) or python (numpy)")
    output_rate_hz: float | None = Field(None, gt=0, description="record the state at this rate; none = every IMU step")
    max_dt_s: float = Field(0.1, gt=0, description="an IMU gap longer than this is bridged in steps of this size [s]")
    residual_gyro_bias_radps: float = Field(1e-3, ge=0, description="1-sigma of the gyro bias left after pre-processing "
                                            "(no bias state: modelled as Gauss-Markov-equivalent white noise) [rad/s]")
    residual_accel_bias_mps2: float = Field(0.05, ge=0, description="same for the accelerometer [m/s^2]")
    residual_bias_tau_s: float = Field(100.0, gt=0, description="correlation time of the residual biases [s]")
    down_rate_sigma_mps: float = Field(1.0, gt=0, description="the reported down (no vertical state): a 1-D filter of "
                                       "the accepted fixes' down, a random walk of this 1-sigma vertical speed (a 10 "
                                       "% grade at 36 km/h) [m/s]")
    max_consecutive_rejections: int = Field(10, ge=1, description="after this many GNSS fixes refused in a row by "
                                            "the NIS gate, the gate may re-open (inflate the covariance and accept a "
                                            "fix) when the re-open rule below holds [count]")
    reopen_consistent_fixes: int = Field(3, ge=1, description="re-open only on a fix consistent with the previous "
                                         "N-1 refused ones (their innovations agree) [count]")
    reopen_sigma: float = Field(3.0, gt=0, description="consistency and plausibility bounds in sigmas of the fixes "
                                "(and of the filter's position) [-]")
    reopen_velocity_error_mps: float = Field(2.0, ge=0, description="the dead-reckoned track's worst plausible "
                                             "velocity error: the innovation may grow this fast since the last "
                                             "accepted fix, and differ this fast between the refused ones [m/s]")
    reopen_accel_error_mps2: float = Field(0.5, ge=0, description="... and its worst plausible acceleration error "
                                           "(a fix further from the track than sigma, velocity and acceleration "
                                           "errors allow is a jump, never re-opened to) [m/s^2]")
    wheel_rate_hz: float = Field(2.0, gt=0, description="use wheel speed at most this often: its errors (scale, "
                                 "slip) are correlated, and at the CAN rate the EKF would count them as independent "
                                 "[Hz]")
    learn_wheel_scale: bool = Field(True, description="learn the wheel-speed scale against the speed of the accepted "
                                    "GNSS fixes (a scalar filter, prior 1 +- sensors.wheel.scale_sigma, random walk "
                                    "sensors.wheel.scale_random_walk) and use it, with the speed sigma unchanged "
                                    "(fusion/estimation/ekf_learn.py) [-]")
    wheel_scale_gnss_speed_sigma_mps: float = Field(0.1, gt=0, description="1-sigma of a GNSS speed paired with a "
                                                    "wheel speed for the scale [m/s]")
    wheel_scale_max_accel_mps2: float = Field(0.5, gt=0, description="pair only GNSS speeds that changed at most "
                                              "this fast since the previous fix (the sensors' latencies are unknown: "
                                              "a pair taken while accelerating is biased) [m/s^2]")
    learn_gyro_bias: bool = Field(True, description="learn the gyro z bias from the heading corrections of the "
                                  "updates while GNSS fixes are accepted (driving straight, above 2 m/s) and remove "
                                  "it from the body z rate; kept within 3 x residual_gyro_bias_radps "
                                  "(fusion/estimation/ekf_learn.py) [-]")
    gyro_bias_tau_s: float = Field(10.0, gt=0, description="the gyro z bias learns once the fixes have held the "
                                   "heading this long (the heading converges first); then each heading correction "
                                   "moves it by -correction / (the time held, at most residual_bias_tau_s) [s]")
    gyro_bias_aided_s: float = Field(2.0, gt=0, description="the heading corrections count for the bias until this "
                                     "long after an accepted GNSS fix that came within this long of the one before "
                                     "(sparser fixes teach nothing) [s]")


class GraphConfig(_Model):
    """The factor-graph smoother (``docs/graph.md``): keyframes, iSAM2, fixed-lag, batch."""

    keyframe_rate_hz: float = Field(10.0, ge=0, description="keyframes on a fixed grid (0 = only at measurements) [Hz]")
    keyframe_at_gnss: bool = Field(True, description="a keyframe at each GNSS fix (else attached by preintegration)")
    keyframe_merge_s: float = Field(0.02, ge=0, description="drop a grid keyframe this close to a measurement keyframe [s]")
    keyframe_max_interval_s: float = Field(0.0, ge=0, description="skip a grid keyframe (no measurement at it) "
                                           "while the vehicle has turned less since the last keyframe than the "
                                           "non-holonomic constraint resolves (turn x speed < "
                                           "sensors.nonholonomic.sigma_lateral_mps), up to this interval between "
                                           "keyframes; 0 = every grid point (docs/graph.md) [s]")
    gnss_gate: bool = Field(True, description="gate each GNSS fix against the newest filtered estimate (predicted "
                            "to the fix, its covariance plus the fix's) at sensors.gnss.gate_probability, with the "
                            "EKF's re-open rule (ekf.max_consecutive_rejections, ekf.reopen_*): a jump is refused "
                            "before the robust kernel has to weigh it")
    gnss_gate_max_lockout_s: float = Field(10.0, gt=0, description="a fix this long after the last one taken passes "
                                           "the gate whatever its NIS, and the robust kernel weighs it: after sparse "
                                           "fixes, an outage or a drift the prediction, not the fix, is in doubt (a "
                                           "GNSS jump lasting longer is indistinguishable from that drift) [s]")
    lag_s: float = Field(5.0, gt=0, description="fixed-lag: window length [s]")
    fixed_lag_solver: str = Field("ordered", pattern="^(gtsam|ordered)$", description="fixed-lag: iSAM2 with the "
                                  "window eliminated in time order (fusion/estimation/graph/fixedlag.py; docs/graph.md), "
                                  "or GTSAM's IncrementalFixedLagSmoother")
    relinearize_rotation_rad: float = Field(0.1, gt=0, description="iSAM2: relinearise a pose whose rotation moved more [rad]")
    relinearize_position_m: float = Field(3.0, gt=0, description="... or whose position moved more [m]")
    relinearize_velocity_mps: float = Field(1.0, gt=0, description="... a velocity that moved more [m/s]")
    relinearize_accel_bias_mps2: float = Field(0.1, gt=0, description="... an accelerometer bias [m/s^2]")
    relinearize_gyro_bias_radps: float = Field(0.01, gt=0, description="... a gyroscope bias [rad/s]")
    wildfire_threshold: float = Field(0.01, gt=0, description="iSAM2: back-substitution stops where the update is "
                                      "smaller than this (larger = faster, less exact; fixed-lag: no effect on its "
                                      "outputs: a full back-substitution runs before every update) [-]")
    relinearize_skip: int = Field(10, ge=1, description="iSAM2: check relinearisation every N updates [count]")
    factorization: str = Field("CHOLESKY", pattern="^(CHOLESKY|QR)$", description="iSAM2 factorisation")
    integration_sigma: float = Field(1e-2, gt=0, description="preintegration integration noise (decorrelates position "
                                     "from velocity; < 3e-3 makes Cholesky fail) [m/s/sqrt(Hz)]")
    filtered_covariance: bool = Field(True, description="marginal covariance of each filtered estimate")
    smoothed_covariance: bool = Field(True, description="marginal covariance of every smoothed keyframe")
    fixed_lag_covariance_interval_s: float = Field(1.0, ge=0, description="fixed-lag: the smoothed covariance "
                                                   "of at most one keyframe per this interval, taken as it leaves "
                                                   "the window (each costs a marginal; 0 = every keyframe) [s]")
    imu_history_s: float = Field(3.0, gt=0, description="IMU kept to attach late measurements by preintegration [s]")
    batch_max_iterations: int = Field(100, ge=1, description="batch: Levenberg-Marquardt iterations")
    smooth_before_start: bool = Field(True, description="isam2 and batch: smooth back over the IMU and GNSS "
                                      "before the start, so the smoothed trajectory begins at the first IMU sample "
                                      "(fusion/estimation/graph/backfill.py)")
    before_start_unaided_s: float = Field(1.0, ge=0, description="... but IMU alone (no fix) at most this far back "
                                          "beyond the earliest fix before the start [s]")
    export_imu_rate: bool = Field(False, description="export both estimates at every IMU sample (each keyframe's "
                                  "state propagated with the IMU and its bias) instead of at keyframes")
    online_speed: float = Field(0.0, ge=0, description="online: replay speed x real time (0 = as fast as possible)")


class HealthConfig(_Model):
    """The health state of each estimate (``docs/architecture.md``, "Health")."""

    gnss_stale_factor: float = Field(3.0, gt=0, description="GNSS is stale after this many of its median fix "
                                     "intervals without an accepted fix [-]")
    gnss_stale_min_s: float = Field(0.5, ge=0, description="... and at least this long [s]")
    sensor_stale_factor: float = Field(5.0, gt=0, description="another sensor (wheel, VO) is stale after this many "
                                       "of its median intervals without a sample [-]")
    sensor_stale_min_s: float = Field(0.5, ge=0, description="... and at least this long [s]")
    gnss_refused_window: int = Field(10, ge=1, description="the last N GNSS fixes counted for the refused share [count]")
    gnss_refused_share: float = Field(0.5, gt=0, le=1, description="DEGRADED when more than this share of them was "
                                      "refused [-]")
    lost_sigma_m: float = Field(50.0, gt=0, description="LOST when the horizontal position sigma exceeds this [m]")
    row_interval_s: float = Field(1.0, gt=0, description="health.csv: a row at every change and at least this often [s]")
    sensor_window: int = Field(20, ge=3, description="per sensor: the last N updates counted for its refused share "
                               "and its NIS trend [count]")
    sensor_refused_share: float = Field(0.5, gt=0, le=1, description="a sensor is SUSPECT when more than this share "
                                        "of its last sensor_window updates was refused [-]")
    sensor_nis_ratio: float = Field(3.0, gt=0, description="... or when the mean NIS per degree of freedom of its "
                                    "accepted ones exceeds this [-]")
    gap_hold_s: float = Field(5.0, ge=0, description="a sensor stays SUSPECT this long after a gap (an interval over "
                              "the stale limit) [s]")
    rate_drop_factor: float = Field(2.0, gt=1, description="SUSPECT when the median of a sensor's last 10 intervals "
                                    "exceeds this many times its long median (50) [-]")
    moving_speed_mps: float = Field(2.0, gt=0, description="the vehicle counts as moving above this reference speed "
                                    "(GNSS speed, else the estimate's) [m/s]")
    gnss_frozen_s: float = Field(1.0, gt=0, description="EXCLUDE the GNSS after repeating the same position this "
                                 "long while moving (the repeats are never applied) [s]")
    gnss_hold_distance_m: float = Field(0.2, gt=0, description="a repeated GNSS position is frozen (as at "
                                        "moving_speed_mps) once the wheel speeds integrate more than this since "
                                        "it was first reported: a receiver's static hold repeats a position at a "
                                        "standstill, not after the wheels have turned [m]")
    gnss_hold_sigmas: float = Field(5.0, gt=0, description="... and more than this many 1-sigma of that distance's "
                                    "noise (the wheel's white noise from the data, integrated) [-]")
    wheel_stuck_mps: float = Field(0.05, ge=0, description="a wheel speed at most this counts as zero [m/s]")
    wheel_stuck_gnss_mps: float = Field(0.5, gt=0, description="... or while the GNSS's own reported speed "
                                        "(Doppler, within 1 s) is above this: 10 x a Doppler speed's noise "
                                        "(about 0.05 m/s), so a wheel stuck at a stop is seen as the car pulls "
                                        "away [m/s]")
    wheel_inconsistent_mps: float = Field(1.5, gt=0, description="a wheel speed differing from the reference speed by "
                                          "more than this (and 20 % of it) is inconsistent [m/s]")
    wheel_exclude_s: float = Field(1.0, gt=0, description="EXCLUDE the wheel speed after being stuck at zero or "
                                   "inconsistent this long while moving (those samples are not applied) [s]")
    readmit_s: float = Field(1.0, gt=0, description="re-admit an excluded wheel speed after this long consistent [s]")
    accel_saturation_mps2: float = Field(156.0, gt=0, description="an accelerometer axis at or above this is "
                                         "saturated (16 g) [m/s^2]")
    gyro_saturation_radps: float = Field(34.0, gt=0, description="a gyro axis at or above this is saturated "
                                         "(about 2000 deg/s) [rad/s]")
    clip_repeats: int = Field(5, ge=2, description="or an axis above 2 g / 3 rad/s repeating the same value this many "
                              "samples in a row (clipping) [count]")


class Config(_Model):
    """Root of the configuration. Each subsystem has its own section."""

    validation: ValidationConfig = ValidationConfig()
    sync: SyncConfig = SyncConfig()
    preprocess: PreprocessConfig = PreprocessConfig()
    sensors: SensorsConfig = SensorsConfig()
    ekf: EkfConfig = EkfConfig()
    graph: GraphConfig = GraphConfig()
    health: HealthConfig = HealthConfig()
    vo: VoConfig = VoConfig()

    @field_validator("*", mode="before")
    @classmethod
    def _none_is_default(cls, v):  # an empty YAML section ("sync:") means "all defaults"
        return {} if v is None else v


def load_config(path: str | Path | None) -> Config:
    """Load a YAML config; ``None`` gives the defaults. Errors name the file and the dotted key."""
    if path is None:
        return Config()
    path = Path(path)
    raw = read_mapping(path, "config file")
    try:
        cfg = Config.model_validate(raw)
    except ValidationError as exc:
        raise ConfigError(_format_validation(path, exc)) from None
    return _with_noise_file(cfg, path.parent)


def _with_noise_file(cfg: Config, base: Path) -> Config:
    """Fill the IMU densities that the config leaves unset from ``sensors.imu.noise_file`` (Kalibr)."""
    imu = cfg.sensors.imu
    if imu.noise_file is None:
        return cfg
    from calibration.imu_noise_file import read_kalibr_imu

    path = imu.noise_file if imu.noise_file.is_absolute() else base / imu.noise_file
    noise = read_kalibr_imu(path)
    update = {k: v for k, v in noise.items() if getattr(imu, k) is None}
    new_imu = imu.model_copy(update={**update, "noise_file": path})
    return cfg.model_copy(update={"sensors": cfg.sensors.model_copy(update={"imu": new_imu})})


def _format_validation(path: Path, exc: ValidationError) -> str:
    lines = []
    for err in exc.errors():
        key = ".".join(str(p) for p in err["loc"])
        msg = "unknown key" if err["type"] == "extra_forbidden" else err["msg"]
        lines.append(f"{path}: key '{key}': {msg}")
    return "\n".join(lines)


def dump_config(config: Config) -> str:
    """The resolved config as YAML (enums and paths as plain strings)."""
    return yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False)
