"""Typed configuration: one pydantic model per subsystem, loaded from YAML.

Every field has a default and a unit in its description; unknown keys are rejected (``extra="forbid"``) with
the dotted path of the offending key. :func:`dump_config` writes the resolved config next to any output, so
a result can be reproduced from it. ``docs/configuration.md`` lists the fields.
"""

from __future__ import annotations

from pathlib import Path

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from fusion.errors import ConfigError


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


class SyncConfig(_Model):
    """Time synchronisation (seed: "Time-synchronization"). The master clock is declared by each dataset."""

    estimate_offsets: bool = Field(False, description="estimate IMU-to-GNSS clock offset by yaw-rate correlation")
    max_offset_s: float = Field(1.0, gt=0, description="search range of the offset estimate [s]")


class LowPassConfig(_Model):
    """First-order IIR ``y_k = a y_{k-1} + (1 - a) x_k`` (seed, IMU pre-processing)."""

    enabled: bool = Field(False, description="apply the low-pass filter to accel and gyro")
    alpha: float = Field(0.5, ge=0, lt=1, description="smoothing factor a [-]; DC group delay a/(1-a) samples")
    init_with_first_sample: bool = Field(True, description="start from y_0 = x_0 instead of 0 (no start-up transient)")


class ImuPreprocessConfig(_Model):
    lowpass: LowPassConfig = LowPassConfig()
    calibration_file: Path | None = Field(None, description="IMU calibration YAML (static bias, aging, L(T)); none = no correction")


class GnssPreprocessConfig(_Model):
    datum_lat_deg: float | None = Field(None, ge=-90, le=90, description="NED datum latitude [deg]; none = first valid fix")
    datum_lon_deg: float | None = Field(None, ge=-180, le=360, description="NED datum longitude [deg]")
    datum_alt_m: float | None = Field(None, description="NED datum ellipsoidal height [m]; none = that of the first valid fix")
    use_altitude: bool = Field(False, description="keep the down component (the document ignores altitude)")
    min_fix_quality: int = Field(1, ge=0, le=8, description="fixes below this NMEA quality are dropped [0-8]")


class CameraPreprocessConfig(_Model):
    grey: bool = Field(True, description="convert RGB/BGR images to grey")
    downsample: int = Field(1, ge=1, le=16, description="integer downsampling factor; intrinsics are scaled to match [-]")


class PreprocessConfig(_Model):
    imu: ImuPreprocessConfig = ImuPreprocessConfig()
    gnss: GnssPreprocessConfig = GnssPreprocessConfig()
    camera: CameraPreprocessConfig = CameraPreprocessConfig()


class Config(_Model):
    """Root of the configuration. Each subsystem has its own section."""

    validation: ValidationConfig = ValidationConfig()
    sync: SyncConfig = SyncConfig()
    preprocess: PreprocessConfig = PreprocessConfig()

    @field_validator("*", mode="before")
    @classmethod
    def _none_is_default(cls, v):  # an empty YAML section ("sync:") means "all defaults"
        return {} if v is None else v


def load_config(path: str | Path | None) -> Config:
    """Load a YAML config; ``None`` gives the defaults. Errors name the file and the dotted key."""
    if path is None:
        return Config()
    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"{path}:{mark.line + 1}" if mark else str(path)
        raise ConfigError(f"{where}: not valid YAML ({getattr(exc, 'problem', exc)})") from None
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    try:
        return Config.model_validate(raw)
    except ValidationError as exc:
        raise ConfigError(_format_validation(path, exc)) from None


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
