"""What a session needs to know about the sensors before the first record (no IO): which sensors exist,
the IMU noise the dataset declares, the GNSS lever arm, the camera extrinsic, the datum.

A dataset supplies it (:meth:`SensorSetup.from_dataset`); the service takes the same fields from the client.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fusion.core.frames import FRD_R_CAMOPT, quat_wxyz_to_rot
from fusion.core.geodesy import Datum


@dataclass(frozen=True)
class ImuNoiseMeta:
    """Kalibr-style IMU noise (``dataset.yaml`` ``noise:``); the config's values win over these."""

    accelerometer_noise_density: float  # [m/s^2/sqrt(Hz)]
    accelerometer_random_walk: float  # [m/s^3/sqrt(Hz)]
    gyroscope_noise_density: float  # [rad/s/sqrt(Hz)]
    gyroscope_random_walk: float  # [rad/s^2/sqrt(Hz)]


@dataclass(frozen=True)
class ImuMeta:
    """One IMU of the dataset: its pose in the body frame (``body_T_sensor``) and its declared noise."""

    sensor_id: str
    position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    noise: ImuNoiseMeta | None = None


@dataclass(frozen=True)
class SensorSetup:
    name: str = "session"
    imu_id: str = "imu0"
    imu_noise: ImuNoiseMeta | None = None
    gnss_id: str | None = "gnss0"  # None: the run has no GNSS (dead reckoning from the start)
    gnss_lever_arm_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # antenna in the body frame (FRD)
    wheel_id: str | None = None
    vo_position_id: str | None = None
    camera_id: str | None = None
    body_R_cam: np.ndarray = field(default_factory=lambda: FRD_R_CAMOPT.copy())  # camera optical -> body
    datum: Datum | None = None  # None: the first fix of sufficient quality
    orientation_id: str | None = None  # an absolute attitude stream (AHRS)
    orientation_magnetic: bool = False  # its yaw is magnetic (declination_rad turns it into true)
    declination_rad: float = 0.0
    body_velocity_id: str | None = None  # wheel odometry's body velocity
    imus: tuple[ImuMeta, ...] = ()  # every IMU, the primary (imu_id) first; empty = the primary alone

    @classmethod
    def from_dataset(cls, ds, *, no_gnss: bool = False, no_wheel: bool = False, no_vo: bool = False,
                     datum: Datum | None = None) -> "SensorSetup":
        """From a :class:`fusion.tools.dataset.Dataset`; the ablations drop sensors. ``datum`` overrides the
        dataset's (the pipeline takes the first usable fix of the whole stream, as the batch path did)."""
        meta = ds.meta
        by_kind: dict[str, list] = {}
        for s in meta.sensors:
            by_kind.setdefault(str(s.kind), []).append(s)

        def first(kind):
            return by_kind.get(kind, [None])[0]

        imu, gnss, wheel = first("imu"), first("gnss"), first("wheel_speed")
        vop, cam = first("vo_position"), first("camera")
        ori, bvel = first("orientation"), first("body_velocity")
        def noise_of(sensor):
            if sensor is None or sensor.noise is None:
                return None
            n = sensor.noise
            return ImuNoiseMeta(n.accelerometer_noise_density, n.accelerometer_random_walk,
                                n.gyroscope_noise_density, n.gyroscope_random_walk)

        noise = noise_of(imu)
        imus = tuple(ImuMeta(s.id, tuple(s.body_T_sensor.translation_m), tuple(s.body_T_sensor.quat_wxyz), noise_of(s))
                     for s in by_kind.get("imu", []))
        if datum is None and meta.datum is not None:
            datum = Datum(meta.datum.lat_deg, meta.datum.lon_deg, meta.datum.alt_m)
        body_R_cam = FRD_R_CAMOPT.copy()  # an identity extrinsic means "not given": a forward optical camera
        if cam is not None and tuple(cam.body_T_sensor.quat_wxyz) != (1.0, 0.0, 0.0, 0.0):
            body_R_cam = quat_wxyz_to_rot(np.asarray(cam.body_T_sensor.quat_wxyz, float))
        has_gnss = gnss is not None and not no_gnss and len(ds.recording.streams.get(gnss.id, ())) > 0
        return cls(meta.name, imu.id if imu is not None else "imu0", noise,
                   gnss.id if has_gnss else None,
                   tuple(gnss.lever_arm_m) if gnss is not None else (0.0, 0.0, 0.0),
                   wheel.id if wheel is not None and not no_wheel else None,
                   vop.id if vop is not None and not no_vo else None,
                   cam.id if cam is not None and not no_vo else None, body_R_cam, datum,
                   ori.id if ori is not None else None,
                   ori is not None and str(ori.heading_reference) == "magnetic",
                   float(np.radians(ori.declination_deg)) if ori is not None else 0.0,
                   bvel.id if bvel is not None and not no_wheel else None, imus)
