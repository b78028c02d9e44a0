"""Scenario configuration of the simulator: one pydantic model, loaded from YAML.

A scenario is a motion plan (a list of manoeuvres, repeated until the duration is reached), a sensor suite
with every error parameter, and optional faults. The built-in scenarios are YAML files in
``fusion/sim/scenarios/``; a user scenario is a YAML file with the same keys (``docs/simulation.md``).
Units are SI unless the key name says otherwise (``_deg``, ``_c`` for deg C).
"""

from __future__ import annotations

from enum import StrEnum
from importlib import resources
from pathlib import Path
from typing import Annotated, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from fusion.errors import ConfigError
from fusion.fileio.yamlfile import parse_mapping, read_mapping, read_text

Vec3 = tuple[float, float, float]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


# ----------------------------------------------------------------------------------------------- motion
class Accelerate(_Model):
    """Change speed to ``to_mps`` along a quintic S-curve limited by ``max_accel_mps2`` and ``max_jerk_mps3``."""

    kind: Literal["accelerate"] = "accelerate"
    to_mps: float = Field(ge=0, le=70)


class Cruise(_Model):
    """Hold the current speed (or standstill) for ``duration_s``."""

    kind: Literal["cruise"] = "cruise"
    duration_s: float = Field(gt=0)


class Turn(_Model):
    """Change heading by ``angle_deg`` (positive = right, towards east from north) at the current speed."""

    kind: Literal["turn"] = "turn"
    angle_deg: float = Field(ge=-360, le=360)


class Stop(_Model):
    """Brake to standstill, then wait ``hold_s`` (a traffic light)."""

    kind: Literal["stop"] = "stop"
    hold_s: float = Field(0.0, ge=0)


Manoeuvre = Annotated[Union[Accelerate, Cruise, Turn, Stop], Field(discriminator="kind")]


class MotionConfig(_Model):
    """Vehicle motion: a plan of manoeuvres and the dynamic limits that shape them."""

    initial_heading_deg: float = Field(0.0, description="yaw at t=0, from north towards east [deg]")
    plan: list[Manoeuvre] = Field(default_factory=lambda: [Cruise(duration_s=1.0)])
    repeat: bool = Field(True, description="repeat the plan until the duration is reached")
    max_accel_mps2: float = Field(2.0, gt=0, description="longitudinal acceleration bound [m/s^2]")
    max_jerk_mps3: float = Field(1.5, gt=0, description="longitudinal jerk bound [m/s^3]")
    max_lateral_accel_mps2: float = Field(3.0, gt=0, description="lateral (centripetal) acceleration bound [m/s^2]")
    min_turn_s: float = Field(3.0, gt=0, description="shortest turn [s]")
    grade_amplitude_deg: float = Field(1.5, ge=0, le=15, description="road grade amplitude (sinusoid over distance) [deg]")
    grade_wavelength_m: float = Field(400.0, gt=0, description="road grade wavelength [m]")
    pitch_per_accel_deg: float = Field(0.3, ge=0, description="body pitch per m/s^2 of longitudinal acceleration (squat/dive) [deg]")
    roll_per_lateral_accel_deg: float = Field(0.5, ge=0, description="body roll (outward) per m/s^2 of lateral acceleration [deg]")
    slip_per_lateral_accel_deg: float = Field(0.0, ge=0, description="side-slip angle per m/s^2 of lateral acceleration [deg]")
    max_slip_deg: float = Field(2.0, ge=0, description="bound on the side-slip angle [deg]")


# ----------------------------------------------------------------------------------------------- sensors
class TemperatureProfile(_Model):
    """``T(t) = start + (end - start) (1 - exp(-t / tau))``: an IMU warming up."""

    start_c: float = 20.0
    end_c: float = 35.0
    tau_s: float = Field(300.0, gt=0)


class TemperatureCoefficients(_Model):
    """Linear temperature offset ``L(T) = coeff (T - reference)``, per axis, sampled into the document's table."""

    reference_c: float = 25.0
    accel_per_c: Vec3 = (0.0, 0.0, 0.0)  # [m/s^2/degC]
    gyro_per_c: Vec3 = (0.0, 0.0, 0.0)  # [rad/s/degC]


class ImuSimConfig(_Model):
    """``a_IMU = a + beta(t) + eps(t)``, ``beta = beta_0 + lambda t + L(T) + random walk`` (seed model)."""

    rate_hz: float = Field(100.0, gt=0, le=2000)
    accelerometer_noise_density: float = Field(2.0e-3, ge=0, description="[m/s^2/sqrt(Hz)]")
    gyroscope_noise_density: float = Field(1.7e-4, ge=0, description="[rad/s/sqrt(Hz)]")
    accelerometer_random_walk: float = Field(3.0e-4, ge=0, description="[m/s^3/sqrt(Hz)]")
    gyroscope_random_walk: float = Field(2.0e-6, ge=0, description="[rad/s^2/sqrt(Hz)]")
    accel_static_bias: Vec3 = Field((0.05, -0.03, 0.02), description="beta_0,a [m/s^2]")
    gyro_static_bias: Vec3 = Field((2.0e-4, -1.0e-4, 3.0e-4), description="beta_0,w [rad/s]")
    accel_aging_rate: Vec3 = Field((0.0, 0.0, 0.0), description="lambda_a [m/s^2/s]")
    gyro_aging_rate: Vec3 = Field((0.0, 0.0, 0.0), description="lambda_w [rad/s/s]")
    temperature: TemperatureProfile = TemperatureProfile()
    temperature_coefficients: TemperatureCoefficients = TemperatureCoefficients()
    accel_saturation_mps2: float | None = Field(None, gt=0, description="clip specific force at this bound [m/s^2]")
    gyro_saturation_radps: float | None = Field(None, gt=0, description="clip angular rate at this bound [rad/s]")
    second_imu: bool = Field(False, description="also simulate imu1 with independent errors (biases scaled by 1.5)")
    second_imu_position_m: Vec3 = Field((0.6, -0.4, 0.2), description="imu1's position in the body frame (FRD); "
                                        "it measures the specific force there [m]")


class GnssQualityNoise(_Model):
    sigma_horizontal_m: float = Field(gt=0)
    sigma_vertical_m: float = Field(gt=0)
    hdop: float = Field(gt=0)
    num_sats: int = Field(ge=0)


def _default_quality() -> dict[int, GnssQualityNoise]:
    return {1: GnssQualityNoise(sigma_horizontal_m=1.5, sigma_vertical_m=3.0, hdop=1.0, num_sats=10),
            2: GnssQualityNoise(sigma_horizontal_m=0.7, sigma_vertical_m=1.4, hdop=0.9, num_sats=12),
            5: GnssQualityNoise(sigma_horizontal_m=0.3, sigma_vertical_m=0.6, hdop=0.8, num_sats=14),
            4: GnssQualityNoise(sigma_horizontal_m=0.02, sigma_vertical_m=0.04, hdop=0.7, num_sats=16)}


class Interval(_Model):
    t0_s: float = Field(ge=0)
    t1_s: float = Field(gt=0)

    @model_validator(mode="after")
    def _order(self):
        if self.t1_s <= self.t0_s:
            raise ValueError("t1_s must be after t0_s")
        return self


class Multipath(Interval):
    """Urban canyon: degraded status, a slowly varying bias and occasional outliers."""

    bias_sigma_m: float = Field(3.0, ge=0, description="stationary std of the horizontal bias (first-order Gauss-Markov) [m]")
    bias_tau_s: float = Field(20.0, gt=0, description="correlation time of the bias [s]")
    outlier_probability: float = Field(0.05, ge=0, le=1)
    outlier_min_m: float = Field(10.0, ge=0)
    outlier_max_m: float = Field(40.0, ge=0)
    fix_quality: int = Field(1, ge=1, le=8, description="reported quality inside the interval")
    hdop: float = Field(4.0, gt=0)
    num_sats: int = Field(5, ge=0)


class GnssSimConfig(_Model):
    rate_hz: float = Field(10.0, gt=0, le=100)
    fix_quality: int = Field(1, ge=1, le=8, description="NMEA quality of a normal fix")
    quality_noise: dict[int, GnssQualityNoise] = Field(default_factory=_default_quality,
                                                        description="noise and status per fix quality")
    lever_arm_m: Vec3 = Field((0.0, 0.0, -1.5), description="antenna in the body frame (FRD) [m]")
    latency_s: float = Field(0.0, ge=0, le=1, description="uncompensated latency: a fix stamped t is the position at t - latency [s]")
    dropout_probability: float = Field(0.0, ge=0, le=1, description="probability that a fix is missing")
    velocity_sigma_mps: float = Field(0.05, ge=0, description="Doppler speed noise [m/s]; course noise = this / speed")
    outages: list[Interval] = Field(default_factory=list, description="no fixes inside (tunnels) [s from start]")
    multipath: list[Multipath] = Field(default_factory=list)
    report_sigma: bool = Field(True, description="write the nominal 1-sigma of each fix (sigma_n/e/d columns)")


class WheelSimConfig(_Model):
    enabled: bool = True
    rate_hz: float = Field(50.0, gt=0)
    scale_error: float = Field(0.01, ge=-0.2, le=0.2, description="relative speed scale error (tyre radius) [-]")
    sigma_mps: float = Field(0.02, ge=0)
    resolution_mps: float = Field(0.01, ge=0, description="CAN quantisation step; 0 = none [m/s]")
    track_width_m: float = Field(1.6, gt=0)


class AhrsSimConfig(_Model):
    """An AHRS-style orientation output (``sensor_msgs/Imu.orientation``): the true attitude with tilt noise
    and a magnetic heading (declination removed, a constant disturbance and white noise added)."""

    enabled: bool = False
    rate_hz: float = Field(50.0, gt=0)
    sigma_tilt_deg: float = Field(0.2, ge=0, description="roll/pitch white noise [deg]")
    sigma_heading_deg: float = Field(1.0, ge=0, description="heading white noise [deg]")
    heading_bias_deg: float = Field(0.5, description="constant magnetic disturbance [deg]")
    declination_deg: float = Field(3.0, description="magnetic declination the sensor reports against (east +) [deg]")


class OdometrySimConfig(_Model):
    """Wheel odometry's body velocity (``nav_msgs/Odometry.twist``) of a skid-steer robot."""

    enabled: bool = False
    rate_hz: float = Field(20.0, gt=0)
    scale_noise: float = Field(0.05, ge=0, le=0.5, description="relative 1-sigma of each sample's speed scale [-]")
    scale_error: float = Field(0.0, ge=-0.2, le=0.2, description="constant speed scale error [-]")
    sigma_mps: float = Field(0.01, ge=0, description="white noise per axis [m/s]")


class CameraSimConfig(_Model):
    """A front camera rendered from a textured world (ground plane and building facades along the road).

    Intrinsics at the written image size; distortion is OpenCV's (k1, k2, p1, p2). The mount is the camera's
    position in the body frame and its attitude relative to a camera looking straight ahead."""

    enabled: bool = Field(False, description="render images (cost: about 15-25 ms a frame)")
    rate_hz: float = Field(30.0, gt=0, le=120)
    width: int = Field(640, ge=64, le=4096)
    height: int = Field(480, ge=48, le=4096)
    fx: float = Field(500.0, gt=0, description="[px]")
    fy: float = Field(500.0, gt=0, description="[px]")
    cx: float = Field(319.5, description="[px]")
    cy: float = Field(239.5, description="[px]")
    distortion: tuple[float, float, float, float] = Field((-0.12, 0.03, 0.0, 0.0), description="k1, k2, p1, p2 [-]")
    position_m: Vec3 = Field((1.5, 0.0, -1.2), description="camera centre in the body frame (FRD) [m]")
    mount_ypr_deg: Vec3 = Field((0.0, -4.0, 0.0), description="yaw, pitch (negative = down), roll of the "
                                "optical axis relative to the body x axis [deg]")
    noise_sigma: float = Field(2.0, ge=0, description="additive Gaussian image noise [grey levels]")
    color: bool = Field(False, description="write RGB (surfaces get a tint) instead of grey")
    ground_below_m: float = Field(1.5, gt=0, description="ground plane below the lowest body position [m]")
    facade_spacing_m: float = Field(14.0, gt=1, description="distance along the road between facades [m]")
    facade_offset_m: tuple[float, float] = Field((7.0, 14.0), description="lateral distance range of facades [m]")
    facade_height_m: tuple[float, float] = Field((5.0, 18.0), description="facade height range [m]")
    min_clearance_m: float = Field(4.0, gt=0, description="no facade point closer to the road than this [m]")
    texel_m: float = Field(0.04, gt=0, description="size of a texture texel on surfaces [m]")
    fog_m: float = Field(150.0, ge=0, description="distance fading towards the sky grey (0 = none) [m]")


class ChessboardCaptureConfig(_Model):
    """Calibration images of a chessboard, seen by the scenario camera from random poses."""

    views: int = Field(20, ge=3, le=200)
    inner_corners: tuple[int, int] = Field((9, 6), description="inner corners (columns, rows)")
    square_m: float = Field(0.025, gt=0)
    distance_m: tuple[float, float] = Field((0.35, 0.7), description="board distance range [m]")
    max_tilt_deg: float = Field(40.0, ge=0, le=70, description="board tilt range [deg]")


class StaticImuCaptureConfig(_Model):
    """Static IMU logs for ``fusion calibrate imu-bias``: the document's 4 headings on a slightly tilted floor,
    a temperature sweep, and repeated calibrations (aging)."""

    log_s: float = Field(60.0, gt=1, description="length of each static log [s]")
    floor_tilt_deg: tuple[float, float] = Field((0.4, -0.25), description="floor slope about north, east [deg]")
    temperatures_c: list[float] = Field([-10.0, 5.0, 20.0, 35.0, 50.0], description="temperature sweep points [deg C]")
    calibration_temperature_c: float = Field(20.0, description="temperature of the 4-heading sessions [deg C]")
    session_days: list[float] = Field([0.0, 30.0, 60.0, 90.0], description="repeated calibrations (aging) [days]")
    gyro_log_s: float = Field(600.0, gt=1, description="stationary gyro log [s]")
    # the error terms the captures exist to measure (they replace the scenario's imu values, which are zero
    # in the driving scenarios)
    accel_aging_rate: Vec3 = Field((2.0e-9, -1.5e-9, 1.0e-9), description="lambda_a [m/s^2/s]")
    gyro_aging_rate: Vec3 = Field((1.0e-11, -8.0e-12, 5.0e-12), description="lambda_w [rad/s/s]")
    accel_per_c: Vec3 = Field((3.0e-4, -2.0e-4, 4.0e-4), description="accelerometer temperature coefficient [m/s^2/degC]")
    gyro_per_c: Vec3 = Field((2.0e-6, -1.0e-6, 1.5e-6), description="gyroscope temperature coefficient [rad/s/degC]")


# ------------------------------------------------------------------------------------------------- faults
class FaultKind(StrEnum):
    GNSS_JUMP = "gnss_jump"
    GNSS_FREEZE = "gnss_freeze"
    IMU_SPIKE = "imu_spike"
    CLOCK_JUMP = "clock_jump"
    CLOCK_OFFSET = "clock_offset"
    CAMERA_BLANK = "camera_blank"
    CAMERA_BLUR = "camera_blur"
    # wheel and VO faults (issue 18)
    WHEEL_STUCK = "wheel_stuck"
    WHEEL_SLIP = "wheel_slip"
    VO_LOSS = "vo_loss"
    # IMU faults (on the IMU named in ``sensor``: imu0 or imu1)
    IMU_STUCK = "imu_stuck"
    IMU_DROPOUT = "imu_dropout"
    IMU_BIAS_STEP = "imu_bias_step"


IMU_FAULTS = frozenset({FaultKind.IMU_STUCK, FaultKind.IMU_DROPOUT, FaultKind.IMU_BIAS_STEP})


class Fault(Interval):
    """One injected fault; recorded in ``dataset.yaml`` labels as ``fault:<kind>`` over [t0, t1]."""

    kind: FaultKind
    sensor: str = Field("gnss0", description="clock faults: the sensor whose clock is wrong; imu_stuck, imu_dropout, "
                        "imu_bias_step: the IMU (imu0 or imu1)")
    offset_ned_m: Vec3 = Field((15.0, -10.0, 0.0), description="gnss_jump: position offset [m]")
    magnitude: float = Field(50.0, description="imu_spike: specific force spike; imu_bias_step: the accelerometer "
                             "bias step on x [m/s^2]")
    clock_s: float = Field(0.05, description="clock_jump (forward, > 0) / clock_offset: time error [s]")
    blur_sigma_px: float = Field(6.0, gt=0, description="camera_blur: Gaussian blur sigma [px]")
    slip_ratio: float = Field(0.3, gt=-1, description="wheel_slip: the wheel speed reads (1 + slip_ratio) times "
                              "the true one (spinning wheels) [-]")


class ScenarioConfig(_Model):
    name: str
    description: str = ""
    duration_s: float = Field(60.0, gt=0, le=36000)
    start_time_s: float = Field(0.0, ge=0, description="master-clock time of the first sample [s]")
    datum_lat_deg: float = Field(48.1372, ge=-89, le=89)
    datum_lon_deg: float = Field(11.5756, ge=-180, le=180)
    datum_alt_m: float = 520.0
    motion: MotionConfig = MotionConfig()
    imu: ImuSimConfig = ImuSimConfig()
    gnss: GnssSimConfig = GnssSimConfig()
    wheel: WheelSimConfig = WheelSimConfig()
    ahrs: AhrsSimConfig = AhrsSimConfig()
    odometry: OdometrySimConfig = OdometrySimConfig()
    camera: CameraSimConfig = CameraSimConfig()
    chessboard: ChessboardCaptureConfig = ChessboardCaptureConfig()
    static_imu: StaticImuCaptureConfig = StaticImuCaptureConfig()
    faults: list[Fault] = Field(default_factory=list)
    noiseless: bool = Field(False, description="all random errors zero (deterministic errors stay)")

    @model_validator(mode="after")
    def _imu_fault_sensors(self):
        for i, f in enumerate(self.faults):
            if f.kind in IMU_FAULTS and f.sensor not in ("imu0", "imu1"):
                raise ValueError(f"faults[{i}] ({f.kind.value}): sensor must be imu0 or imu1, not {f.sensor!r}")
            if f.kind in IMU_FAULTS and f.sensor == "imu1" and not self.imu.second_imu:
                raise ValueError(f"faults[{i}] ({f.kind.value}) on imu1: the scenario has no second IMU "
                                 "(imu.second_imu: true)")
        return self


# ------------------------------------------------------------------------------------------------ loading
BUILTIN = ("urban-loop", "highway", "tunnel", "urban-canyon", "standstill", "skid-steer")


def scenario_text(name: str) -> str:
    return resources.files("fusion.sim").joinpath(f"scenarios/{name}.yaml").read_text(encoding="utf-8")


def _deep_merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_scenario(name_or_path: str | Path, overrides: dict | None = None,
                  override_file: Path | None = None) -> ScenarioConfig:
    """A built-in scenario by name, or a YAML file. ``override_file`` (YAML) and then ``overrides`` are
    merged into it key by key (nested mappings merge, lists replace)."""
    path = Path(name_or_path)
    if str(name_or_path) in BUILTIN:
        text, where = scenario_text(str(name_or_path)), f"scenario {name_or_path}"
    elif path.is_file():
        text, where = read_text(path, "scenario file"), str(path)
    else:
        raise ConfigError(f"{name_or_path}: not a built-in scenario ({', '.join(BUILTIN)}) nor a YAML file")
    raw = parse_mapping(text, where)
    if override_file is not None:
        raw = _deep_merge(raw, read_mapping(override_file))
    raw = _deep_merge(raw, overrides or {})
    try:
        return ScenarioConfig.model_validate(raw)
    except ValidationError as exc:
        lines = [f"{where}: key '{'.'.join(map(str, e['loc']))}': "
                 f"{'unknown key' if e['type'] == 'extra_forbidden' else e['msg']}" for e in exc.errors()]
        raise ConfigError("\n".join(lines)) from None
