"""Assemble a simulated dataset (in memory) from a scenario and a seed.

Determinism: every random draw comes from ``numpy.random.Generator(PCG64)`` children of one
``SeedSequence(seed)``, one child per sensor, so the same seed gives the same bytes and adding a sensor does
not change the noise of the others.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import yaml

from fusion.core.frames import rot_to_quat_wxyz
from fusion.core.geodesy import Datum
from calibration.camera_model import format_camera_yaml
from fusion.core.measurements import CameraStream, GnssStream, GroundTruth, ImuStream, Recording, WheelSpeedStream
from fusion.sim.config import FaultKind, ScenarioConfig
from fusion.sim.camera import body_T_cam, camera_model, camera_poses, render_frames
from fusion.sim.motion import Motion, simulate_motion
from fusion.sim.sensors import ImuOutput, apply_imu_faults, simulate_gnss, simulate_imu, simulate_wheel
from fusion.tools.dataset import (Dataset, DatasetMeta, DatumMeta, GroundTruthMeta, ImuNoise, Label, Sensor,
                                  Transform)
from fusion.tools.table import format_table
from fusion.tools.tum import format_tum

Progress = Callable[[str], None]
# fast lossless PNG: the image noise makes deflate's match search useless, Huffman coding alone is as small
_PNG = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY]


def _bias_table(t: np.ndarray, imu: ImuOutput) -> str:
    cols = {"t": t, **{f"ba{c}": imu.accel_bias[:, i] for i, c in enumerate("xyz")},
            **{f"bg{c}": imu.gyro_bias[:, i] for i, c in enumerate("xyz")}, "temp_c": imu.temperature_c}
    return format_table(cols, list(cols), {"t": ".9f"})


def _labels(scen: ScenarioConfig, t0: float) -> list[Label]:
    out = [Label(kind="gnss_outage", t0_s=t0 + o.t0_s, t1_s=t0 + o.t1_s, note="no GNSS fixes")
           for o in scen.gnss.outages]
    out += [Label(kind="multipath", t0_s=t0 + m.t0_s, t1_s=t0 + m.t1_s,
                  note=f"bias sigma {m.bias_sigma_m} m, outliers p={m.outlier_probability}") for m in scen.gnss.multipath]
    for f in scen.faults:
        note = {FaultKind.GNSS_JUMP: f"offset {list(f.offset_ned_m)} m", FaultKind.GNSS_FREEZE: "repeated fix",
                FaultKind.IMU_SPIKE: f"{f.magnitude} m/s^2 on x", FaultKind.CLOCK_JUMP: f"{f.sensor} +{f.clock_s} s",
                FaultKind.CLOCK_OFFSET: f"{f.sensor} {f.clock_s} s", FaultKind.CAMERA_BLANK: "black frames",
                FaultKind.CAMERA_BLUR: f"Gaussian blur sigma {f.blur_sigma_px} px",
                FaultKind.WHEEL_STUCK: "wheel speed 0", FaultKind.WHEEL_SLIP: f"wheel speed x{1 + f.slip_ratio:g}",
                FaultKind.VO_LOSS: "no camera frames",
                FaultKind.IMU_STUCK: f"{f.sensor} output frozen", FaultKind.IMU_DROPOUT: f"{f.sensor} no samples",
                FaultKind.IMU_BIAS_STEP: f"{f.sensor} accelerometer x bias +{f.magnitude} m/s^2"}.get(f.kind, f.kind.value)
        out.append(Label(kind=f"fault:{f.kind.value}", t0_s=t0 + f.t0_s, t1_s=t0 + f.t1_s, note=note))
    return out


def _clock_error(scen: ScenarioConfig, sensor_id: str, t: np.ndarray) -> np.ndarray:
    """Timestamp error of one sensor's clock (clock_offset / clock_jump faults)."""
    err = np.zeros_like(t)
    for f in scen.faults:
        if f.sensor != sensor_id:
            continue
        if f.kind == FaultKind.CLOCK_OFFSET:
            err += f.clock_s
        elif f.kind == FaultKind.CLOCK_JUMP:
            if f.clock_s <= 0:
                raise ValueError("clock_jump.clock_s must be > 0 (a backward jump makes the log invalid)")
            err += np.where(t >= f.t0_s, f.clock_s, 0.0)
    return err


def simulate(scen: ScenarioConfig, seed: int = 0, progress: Progress | None = None) -> tuple[Dataset, Motion]:
    """The dataset (streams on the master clock, ground truth at IMU rate) and the true motion."""
    say = progress or (lambda _msg: None)
    ss = np.random.SeedSequence(seed)
    rng_imu, rng_gnss, rng_wheel, rng_imu1 = (np.random.Generator(np.random.PCG64(s)) for s in ss.spawn(4))
    t0 = scen.start_time_s
    say("motion")
    motion = simulate_motion(scen.motion, scen.duration_s, scen.imu.rate_hz)
    datum = Datum(scen.datum_lat_deg, scen.datum_lon_deg, scen.datum_alt_m)

    say("imu")
    imu = simulate_imu(motion, scen.imu, rng_imu, noiseless=scen.noiseless)
    for f in scen.faults:
        if f.kind == FaultKind.IMU_SPIKE:
            m = (imu.t >= f.t0_s) & (imu.t < f.t1_s)
            imu.accel[m, 0] += f.magnitude
    ic = scen.imu
    noise = None
    if min(ic.accelerometer_noise_density, ic.accelerometer_random_walk, ic.gyroscope_noise_density,
           ic.gyroscope_random_walk) > 0:
        noise = ImuNoise(accelerometer_noise_density=ic.accelerometer_noise_density,
                         accelerometer_random_walk=ic.accelerometer_random_walk,
                         gyroscope_noise_density=ic.gyroscope_noise_density,
                         gyroscope_random_walk=ic.gyroscope_random_walk)
    streams = {}
    sensors = []

    def add(sensor: Sensor, stream):
        sensors.append(sensor)
        streams[sensor.id] = stream

    def imu_stream(out: ImuOutput, sid: str) -> ImuStream:
        out = apply_imu_faults(out, scen.faults, sid)
        t = t0 + out.t
        return ImuStream(t + _clock_error(scen, sid, out.t), out.accel, out.gyro, out.temperature_c, sensor_id=sid)

    add(Sensor(id="imu0", kind="imu", file="imu0.csv", noise=noise, description="simulated IMU at the body origin"),
        imu_stream(imu, "imu0"))
    if ic.second_imu:
        imu1 = simulate_imu(motion, ic, rng_imu1, noiseless=scen.noiseless, bias_scale=1.5,
                            position_m=ic.second_imu_position_m)
        add(Sensor(id="imu1", kind="imu", file="imu1.csv", noise=noise,
                   body_T_sensor=Transform(translation_m=tuple(ic.second_imu_position_m)),
                   description=f"second IMU at {list(ic.second_imu_position_m)} m in the body frame, biases x1.5"),
            imu_stream(imu1, "imu1"))

    say("gnss")
    g = simulate_gnss(motion, scen, datum, rng_gnss)
    add(Sensor(id="gnss0", kind="gnss", file="gnss0.csv", lever_arm_m=scen.gnss.lever_arm_m,
               description="simulated single-antenna receiver"),
        GnssStream(t0 + g.t + _clock_error(scen, "gnss0", g.t), g.lat_deg, g.lon_deg, g.alt_m, g.fix_quality,
                   g.num_sats, g.hdop, g.sigma_ned_m, g.speed_mps, g.course_rad))
    if scen.wheel.enabled:
        say("wheel speed")
        w = simulate_wheel(motion, scen.wheel, rng_wheel, noiseless=scen.noiseless)
        for f in scen.faults:
            m = (w.t >= f.t0_s) & (w.t < f.t1_s)
            if f.kind == FaultKind.WHEEL_STUCK:
                w.speed_mps[m] = 0.0
                w.wheels_mps[m] = 0.0
            elif f.kind == FaultKind.WHEEL_SLIP:
                w.speed_mps[m] *= 1.0 + f.slip_ratio
                w.wheels_mps[m] *= 1.0 + f.slip_ratio
        add(Sensor(id="wheel0", kind="wheel_speed", file="wheel0.csv", description="CAN vehicle speed"),
            WheelSpeedStream(t0 + w.t + _clock_error(scen, "wheel0", w.t), w.speed_mps, w.wheels_mps))

    if scen.ahrs.enabled:
        from fusion.core.measurements import OrientationStream
        from fusion.sim.sensors import simulate_ahrs

        say("ahrs")
        ta, qa, sa = simulate_ahrs(motion, scen.ahrs, np.random.Generator(np.random.PCG64(ss.spawn(1)[0])),
                                   noiseless=scen.noiseless)
        add(Sensor(id="ahrs0", kind="orientation", file="ahrs0.csv", heading_reference="magnetic",
                   declination_deg=scen.ahrs.declination_deg, description="simulated AHRS orientation (magnetic heading)"),
            OrientationStream(t0 + ta, qa, sa, sensor_id="ahrs0"))
    if scen.odometry.enabled:
        from fusion.core.measurements import BodyVelocityStream
        from fusion.sim.sensors import simulate_odometry

        say("odometry")
        to, vo_, so = simulate_odometry(motion, scen.odometry, np.random.Generator(np.random.PCG64(ss.spawn(1)[0])),
                                        noiseless=scen.noiseless)
        add(Sensor(id="odom0", kind="body_velocity", file="odom0.csv", description="simulated wheel odometry twist"),
            BodyVelocityStream(t0 + to, vo_, so, sensor_id="odom0"))
    texts = {"ground_truth_imu_bias.csv": _bias_table(t0 + imu.t, imu),
             "scenario.yaml": yaml.safe_dump(scen.model_dump(mode="json"), sort_keys=False)}
    producers = []
    if scen.camera.enabled:
        rng_cam = np.random.Generator(np.random.PCG64(ss.spawn(1)[0]))
        producers.append(_add_camera(scen, motion, t0, rng_cam, add, texts, say))

    gt = GroundTruth(t0 + motion.t, motion.position, rot_to_quat_wxyz(motion.ned_R_body), motion.velocity)
    meta = DatasetMeta(
        name=f"sim-{scen.name}", description=scen.description or f"simulated scenario {scen.name}",
        source=f"fusion simulate {scen.name} --seed {seed} --duration {scen.duration_s:g}", licence="CC0-1.0",
        master_clock="gnss0", datum=DatumMeta(lat_deg=datum.lat_deg, lon_deg=datum.lon_deg, alt_m=datum.alt_m),
        sensors=sensors, ground_truth=GroundTruthMeta(description="exact simulated body pose and velocity at IMU rate"),
        labels=_labels(scen, t0),
        notes={"seed": str(seed), "imu_bias_truth": "ground_truth_imu_bias.csv", "scenario": "scenario.yaml",
               **({"camera_truth": "ground_truth_cam0.tum (camera optical frame in NED)"}
                  if scen.camera.enabled else {})})
    return Dataset(meta, Recording(streams, gt), texts=texts, producers=producers), motion


def _add_camera(scen: ScenarioConfig, motion: Motion, t0: float, rng: np.random.Generator, add,
                texts: dict[str, str], say: Progress) -> Callable[[Path], None]:
    """Register the camera stream, its calibration and true poses; return the image writer."""
    cfg = scen.camera
    poses = camera_poses(motion, cfg)
    b_R_c, b_p_c = body_T_cam(cfg)
    names = np.array([f"cam0/{i:06d}.png" for i in range(len(poses.t))], dtype=object)
    keep = np.ones(len(poses.t), bool)  # vo_loss: no frames inside (the images are rendered all the same)
    for f in scen.faults:
        if f.kind == FaultKind.VO_LOSS:
            keep &= ~((poses.t >= f.t0_s) & (poses.t < f.t1_s))
    add(Sensor(id="cam0", kind="camera", file="cam0.csv", calibration="cam0_calibration.yaml", image_dir="cam0",
               body_T_sensor=Transform(translation_m=tuple(b_p_c), quat_wxyz=tuple(rot_to_quat_wxyz(b_R_c))),
               description=f"rendered front camera, {cfg.width}x{cfg.height} at {cfg.rate_hz:g} Hz"),
        CameraStream((t0 + poses.t + _clock_error(scen, "cam0", poses.t))[keep], names[keep], camera_id="cam0"))
    texts["cam0_calibration.yaml"] = format_camera_yaml(camera_model(cfg))
    texts["ground_truth_cam0.tum"] = format_tum(t0 + poses.t, poses.world_p_cam, rot_to_quat_wxyz(poses.world_R_cam))

    def write_images(root: Path) -> None:
        (root / "cam0").mkdir(parents=True, exist_ok=True)
        n = len(names)
        for i, img in enumerate(render_frames(motion, scen, poses, rng)):
            if not cv2.imwrite(str(root / names[i]), img, _PNG):
                raise OSError(f"{root / names[i]}: could not write the image")
            if i % 30 == 0:
                say(f"camera frame {i + 1}/{n}")

    return write_images
