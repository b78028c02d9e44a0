"""``fusion calibrate``: read logs or images, call the calibration core, write the result and a report.

IMU logs are either a dataset folder (its IMU stream) or a plain CSV with a header row holding ``t`` [s],
``gx, gy, gz``, ``ax, ay, az`` and optionally ``temp_c`` (the dataset's IMU columns), in the units given.
"""

from __future__ import annotations

import glob as globlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from calibration import allan, imu_bias
from calibration import camera_calibration as camcal
from calibration.camera_model import write_camera_yaml
from calibration.imu_model import ImuCalibration, load_imu_calibration
from calibration.imu_noise_file import format_kalibr_imu
from fusion.config import ValidationConfig
from fusion.core.measurements import ImuStream
from fusion.errors import DataError
from fusion.fileio.atomic import write_text_atomic
from fusion.tools.dataset import Sensor, SensorKind, imu_stream, read_dataset, schema
from fusion.tools.report import HtmlReport, figure
from fusion.tools.table import read_table
from fusion.units import AccelUnit, GyroUnit


def read_imu_log(path: str | Path, *, accel_unit: str = "m/s^2", gyro_unit: str = "rad/s",
                 sensor_id: str | None = None) -> ImuStream:
    path = Path(path)
    if path.is_dir():
        ds = read_dataset(path)
        imus = [s for s in ds.meta.sensors if s.kind == SensorKind.IMU and (sensor_id is None or s.id == sensor_id)]
        if not imus:
            raise DataError.at(path, None, "sensors", f"no IMU stream{f' {sensor_id}' if sensor_id else ''} in the dataset")
        return ds.recording.streams[imus[0].id]
    sensor = Sensor(id="imu", kind="imu", file=path.name, accel_unit=AccelUnit(accel_unit), gyro_unit=GyroUnit(gyro_unit))
    tab = read_table(path, schema(SensorKind.IMU, ValidationConfig(), sensor))
    if len(tab) < 10:
        raise DataError.at(path, None, "t", f"a static log needs at least 10 samples, has {len(tab)}")
    return imu_stream(tab, sensor, tab["t"])


def format_imu_csv(t: np.ndarray, accel: np.ndarray, gyro: np.ndarray, temp: np.ndarray | None = None) -> str:
    cols = [t, *gyro.T, *accel.T] + ([temp] if temp is not None else [])
    head = "t,gx,gy,gz,ax,ay,az" + (",temp_c" if temp is not None else "")
    body = np.column_stack(cols)
    fmt = ["%.6f"] + ["%.9e"] * 6 + (["%.3f"] if temp is not None else [])
    import io

    buf = io.StringIO()
    np.savetxt(buf, body, fmt=fmt, delimiter=",", header=head, comments="")
    return buf.getvalue()


def _stats(path: Path, **units) -> imu_bias.LogStats:
    s = read_imu_log(path, **units)
    return imu_bias.log_stats(str(path), s.stamp_s, s.accel_mps2, s.gyro_radps, s.temperature_c)


@dataclass(frozen=True)
class ImuBiasOutcome:
    calibration: ImuCalibration
    bias: imu_bias.BiasEstimate
    out: Path
    report: Path


def calibrate_imu_bias(logs: list[Path], out: Path, *, temperature_logs: list[Path] = (),
                       history: list[Path] = (), gravity_mps2: float = 9.80665, latitude_deg: float | None = None,
                       accel_unit: str = "m/s^2", gyro_unit: str = "rad/s") -> ImuBiasOutcome:
    units = {"accel_unit": accel_unit, "gyro_unit": gyro_unit}
    stats = [_stats(p, **units) for p in logs]
    bias = imu_bias.static_bias(stats, gravity_mps2, latitude_deg)
    acc_tab = gyr_tab = None
    tstats = [_stats(p, **units) for p in temperature_logs]
    if tstats:
        t_cal = bias.temperature_c
        if not np.isfinite(t_cal):
            raise DataError.at(logs[0], None, "temp_c", "a temperature table needs the calibration logs' temperature")
        acc_tab, gyr_tab = imu_bias.temperature_tables(tstats, t_cal)
    aging = None
    previous = [load_imu_calibration(p) for p in history]
    if previous:
        times = [c.calibration_time_s for c in previous] + [bias.t_mean_s]
        sd = lambda m: m.static_bias_sd if m.static_bias_sd is not None else (1e-12,) * 3  # noqa: E731
        acc = imu_bias.aging_rate(times, [c.accelerometer.static_bias for c in previous] + [bias.accel],
                                  [sd(c.accelerometer) for c in previous] + [bias.accel_se])
        gyr = imu_bias.aging_rate(times, [c.gyroscope.static_bias for c in previous] + [bias.gyro],
                                  [sd(c.gyroscope) for c in previous] + [bias.gyro_se])
        aging = (acc, gyr)
    cal = imu_bias.calibration_model(bias, acc_tab, gyr_tab, aging)
    cal = cal.model_copy(update={
        "accelerometer": cal.accelerometer.model_copy(update={
            "static_bias_sd": tuple(map(float, bias.accel_se)),
            "aging_rate_sd": tuple(map(float, aging[0].rate_se)) if aging else None}),
        "gyroscope": cal.gyroscope.model_copy(update={
            "static_bias_sd": tuple(map(float, bias.gyro_se)),
            "aging_rate_sd": tuple(map(float, aging[1].rate_se)) if aging else None}),
        "calibration_temperature_c": bias.temperature_c if np.isfinite(bias.temperature_c) else None})
    header = ("# fusion calibrate imu-bias: static biases (document's 4-heading average), L(T) and aging.\n"
              f"# logs: {', '.join(map(str, logs))}\n")
    write_text_atomic(out, header + yaml.safe_dump(cal.model_dump(mode="json", exclude_none=True), sort_keys=False))
    report = out.with_suffix(".report.html")
    _imu_bias_report(stats, bias, cal, tstats).write(report)
    return ImuBiasOutcome(cal, bias, out, report)


def _imu_bias_report(stats, bias, cal: ImuCalibration, tstats) -> HtmlReport:
    rep = HtmlReport("IMU static calibration")
    for w in bias.warnings:
        rep.paragraph(f"warning: {w}", "warn")
    rep.heading("Biases (4-heading average)")
    rep.table(["sensor", "x", "y", "z", "sd x", "sd y", "sd z", "unit"],
              [["accelerometer", *bias.accel, *bias.accel_se, "m/s^2"],
               ["gyroscope", *bias.gyro, *bias.gyro_se, "rad/s"]])
    rep.heading("Per log")
    rep.table(["log", "samples", "duration s", "ax", "ay", "az", "gx", "gy", "gz", "temp C", "floor tilt deg"],
              [[Path(s.name).name, s.n, s.duration_s, *s.accel_mean, *s.gyro_mean, s.temperature_c, tilt]
               for s, tilt in zip(stats, bias.tilt_deg)])
    subplots = figure()
    fig, axes = subplots(1, 2, figsize=(11, 3.8))
    x = np.arange(len(stats))
    g = bias.accel[2] - np.mean([s.accel_mean[2] for s in stats]) if stats else 0.0  # ~ g cos(tilt)
    for k, c in enumerate("xyz"):
        # x, y: the raw means (floor tilt included: it cancels between opposite headings);
        # z: mean + g cos(tilt), each log's own z-bias estimate
        m = np.array([s.accel_mean[k] + (g if k == 2 else 0.0) for s in stats])
        se = np.array([s.accel_se[k] for s in stats])
        axes[0].errorbar(x + 0.1 * (k - 1), m, yerr=2 * se, fmt="o", label=f"a{c}" + (" + g cos(tilt)" if k == 2 else ""))
        axes[0].axhline(bias.accel[k], ls=":", color=f"C{k}")
        axes[1].errorbar(x + 0.1 * (k - 1), [s.gyro_mean[k] for s in stats], yerr=[2 * s.gyro_se[k] for s in stats],
                         fmt="o", label=f"g{c}")
        axes[1].axhline(bias.gyro[k], ls=":", color=f"C{k}")
    axes[0].set(title="accelerometer mean per log (2-sigma), dotted: bias", ylabel="m/s^2")
    axes[1].set(title="gyroscope mean per log (2-sigma), dotted: bias", ylabel="rad/s")
    for ax in axes:
        ax.set_xticks(x, [Path(s.name).stem for s in stats], rotation=30, fontsize=7)
        ax.legend(fontsize=7)
    rep.figure(fig, "bias per orientation")
    if tstats:
        T = cal.accelerometer.temperature_table.temperature_c
        fig, axes = subplots(1, 2, figsize=(11, 3.5))
        for ax, tab, unit in ((axes[0], cal.accelerometer.temperature_table, "m/s^2"),
                              (axes[1], cal.gyroscope.temperature_table, "rad/s")):
            off = np.array(tab.offset)
            for k, c in enumerate("xyz"):
                ax.plot(T, off[:, k], "o-", label=c)
            ax.set(xlabel="temperature [deg C]", ylabel=f"L(T) [{unit}]")
            ax.legend(fontsize=7)
        rep.figure(fig, "temperature table L(T), relative to the calibration temperature (held outside the range)")
    rep.heading("Result (YAML)")
    rep.code(yaml.safe_dump(cal.model_dump(mode="json", exclude_none=True), sort_keys=False))
    return rep


@dataclass(frozen=True)
class ImuNoiseOutcome:
    fits: dict[str, allan.NoiseFit]  # "ax".. "gz"
    noise: dict[str, float]
    rate_hz: float
    out: Path
    report: Path


def imu_noise(stream: ImuStream, rate_hz: float | None = None):
    """Allan deviation and fits of the 6 axes; the rate from the time stamps unless given."""
    t = stream.stamp_s
    if rate_hz is None:
        rate_hz = float(1.0 / np.median(np.diff(t)))
    x = np.hstack([stream.accel_mps2, stream.gyro_radps])
    tau, adev = allan.overlapping_adev(x, rate_hz)
    names = ["ax", "ay", "az", "gx", "gy", "gz"]
    fits = {n: allan.fit_noise(tau, adev[:, k]) for k, n in enumerate(names)}
    return rate_hz, tau, adev, fits


def kalibr_noise(fits: dict[str, allan.NoiseFit]) -> dict[str, float]:
    """Kalibr's single value per sensor: the largest axis (conservative)."""
    worst = lambda keys, attr: float(max(getattr(fits[k], attr) for k in keys))  # noqa: E731
    return {"accelerometer_noise_density": worst(("ax", "ay", "az"), "white"),
            "accelerometer_random_walk": worst(("ax", "ay", "az"), "random_walk"),
            "gyroscope_noise_density": worst(("gx", "gy", "gz"), "white"),
            "gyroscope_random_walk": worst(("gx", "gy", "gz"), "random_walk")}


def calibrate_imu_noise(log: Path, out: Path, *, rate_hz: float | None = None, accel_unit: str = "m/s^2",
                        gyro_unit: str = "rad/s", sensor_id: str | None = None) -> ImuNoiseOutcome:
    stream = read_imu_log(log, accel_unit=accel_unit, gyro_unit=gyro_unit, sensor_id=sensor_id)
    rate_hz, tau, adev, fits = imu_noise(stream, rate_hz)
    noise = kalibr_noise(fits)
    duration = len(stream.stamp_s) / rate_hz
    bounds = [k for k, f in fits.items() if f.random_walk_is_bound]
    note = (f"\nrandom walk of {', '.join(bounds)}: no +1/2 slope in {duration:.0f} s of data, the value is an "
            "upper bound" if bounds else "")
    write_text_atomic(out, format_kalibr_imu(noise, rate_hz, comment=(
        f"fusion calibrate imu-noise {log}: overlapping Allan deviation, {len(stream.stamp_s)} samples, "
        f"{duration:.0f} s; largest axis of each sensor{note}")))
    report = out.with_suffix(".report.html")
    rep = HtmlReport("IMU noise (Allan deviation)")
    rep.paragraph(f"{log}: {len(stream.stamp_s)} samples at {rate_hz:.6g} Hz ({duration:.0f} s). Read-offs (IEEE "
                  "Std 952): white noise N at tau = 1 s on the slope -1/2 line, bias instability B = sigma_min / "
                  "0.664 at the slope-0 minimum, rate random walk K at tau = 3 s on the slope +1/2 line.")
    if bounds:
        rep.paragraph(note.strip(), "warn")
    rep.table(["axis", "white N (u/sqrt(Hz))", "-1/2 fit taus s", "slope", "bias instab. B (u)", "at tau s",
               "random walk K (u/s/sqrt(Hz))", "+1/2 fit taus s", "slope", "unit u"],
              [[k, f.white, "%.3g-%.3g" % f.white_taus_s, f.slope_white, f.bias_instability, f.tau_min_s,
                f.random_walk if not f.random_walk_is_bound else f"< {f.random_walk:.3g}",
                "%.3g-%.3g" % f.random_walk_taus_s, f.slope_random_walk, "m/s^2" if k[0] == "a" else "rad/s"]
               for k, f in fits.items()])
    subplots = figure()
    fig, axes = subplots(1, 2, figsize=(11, 4.2))
    for j, (ax, keys) in enumerate(((axes[0], ("ax", "ay", "az")), (axes[1], ("gx", "gy", "gz")))):
        for i, k in enumerate(keys):
            ax.loglog(tau, adev[:, 3 * j + i], "o", ms=3, color=f"C{i}", label=k)
            parts = allan.model_adev(fits[k], tau)
            for name, ls in (("white (slope -1/2)", "--"), ("bias instability (slope 0)", "-"),
                             ("rate random walk (slope +1/2)", ":")):
                ax.loglog(tau, parts[name], ls, color=f"C{i}", lw=0.7)
        ax.set(xlabel="tau [s]", ylabel="Allan deviation [" + ("m/s^2" if j == 0 else "rad/s") + "]")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    rep.figure(fig, "overlapping Allan deviation with the read-off lines (dashed: white, solid: bias "
                    "instability level, dotted: rate random walk)")
    rep.code(format_kalibr_imu(noise, rate_hz))
    rep.write(report)
    return ImuNoiseOutcome(fits, noise, rate_hz, out, report)


def calibrate_camera(pattern_glob: str, pattern: tuple[int, int], square_m: float, out: Path,
                     model: str = "full", subpix_half_window: int | None = None) -> camcal.CalibrationResult:
    files = sorted(globlib.glob(pattern_glob))
    if not files:
        raise DataError.at(Path(pattern_glob), None, None, "no image matches this pattern")
    dets, size = [], None
    for f in files:
        img = cv2.imread(f, cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise DataError.at(Path(f), None, None, "not a readable image")
        if size is None:
            size = (img.shape[1], img.shape[0])
        elif (img.shape[1], img.shape[0]) != size:
            raise DataError.at(Path(f), None, None, f"image is {img.shape[1]}x{img.shape[0]}, the first was "
                                                    f"{size[0]}x{size[1]}")
        dets.append(camcal.detect_corners(f, img, pattern, subpix_half_window))
    try:
        res = camcal.calibrate(dets, pattern, square_m, size, model)
    except ValueError as exc:
        raise DataError.at(Path(pattern_glob), None, None, str(exc)) from None
    extra = {"per_view_reprojection_errors": np.asarray(res.per_view_rms_px, float).reshape(-1, 1),
             "distortion_model": res.model,
             "std_intrinsics": np.array([res.std_intrinsics[k] for k in ("fx", "fy", "cx", "cy")]).reshape(1, -1)}
    write_camera_yaml(out, res.camera, extra)
    _camera_report(res, size, out.with_suffix(".report.html"))
    return res


def _camera_report(res: camcal.CalibrationResult, size, path: Path) -> None:
    cam = res.camera
    rep = HtmlReport("Camera calibration")
    rep.paragraph(f"{len(res.views)} views used, {len(res.rejected)} rejected; model {res.model}; "
                  f"RMS reprojection error {res.rms_px:.4f} px over every corner.")
    s = res.std_intrinsics
    rep.table(["parameter", "value", "1-sigma"],
              [["fx", cam.fx, s["fx"]], ["fy", cam.fy, s["fy"]], ["cx", cam.cx, s["cx"]], ["cy", cam.cy, s["cy"]]]
              + [[n, float(v), s[n]] for n, v in zip(("k1", "k2", "p1", "p2", "k3"), cam.dist)])
    if res.heldout_rms_px:
        rep.heading("Model selection (leave-one-view-out RMS, px)")
        rep.table(["model", "held-out RMS px"], [[m, v] for m, v in res.heldout_rms_px.items()])
    if res.rejected:
        rep.heading("Rejected views")
        rep.table(["view", "reason"], [[Path(n).name, r] for n, r in res.rejected])
    rep.heading("RMS reprojection error per view")
    rep.bars([Path(v).name for v in res.views], list(map(float, res.per_view_rms_px)), "px", res.rms_px)
    canvas = np.full((size[1], size[0], 3), 255, np.uint8)  # corner coverage, drawn at image scale
    for i, c in enumerate(res.corners):
        colour = tuple(int(v) for v in cv2.applyColorMap(np.array([[int(255 * i / max(len(res.corners) - 1, 1))]],
                                                                  np.uint8), cv2.COLORMAP_VIRIDIS)[0, 0])
        for u, v in c:
            cv2.circle(canvas, (int(round(u)), int(round(v))), 2, colour, -1, cv2.LINE_AA)
    cv2.rectangle(canvas, (0, 0), (size[0] - 1, size[1] - 1), (0, 0, 0), 1)
    rep.image(cv2.imencode(".png", canvas)[1].tobytes(), "corner coverage over the image (one colour per view)")
    rep.write(path)


def write_calibration_captures(scen, seed: int, out_dir: Path, *, overwrite: bool = False) -> Path:
    """Simulated captures with their truth: ``camera/board_XX.png`` + ``camera_truth.yaml``, ``imu/*.csv``
    (plain IMU CSV, SI units, with ``temp_c``) + ``imu_truth.yaml``."""
    from fusion.sim.camera import camera_model, render_chessboards
    from fusion.sim.captures import imu_truth, static_imu_logs
    from fusion.fileio.atomic import atomic_directory

    ss = np.random.SeedSequence(seed)
    rng_cam, rng_imu = (np.random.Generator(np.random.PCG64(s)) for s in ss.spawn(2))
    views = render_chessboards(scen.camera, scen.chessboard, rng_cam)
    logs = static_imu_logs(scen, rng_imu)
    with atomic_directory(out_dir, overwrite=overwrite, kind="calibration-captures") as tmp:
        (tmp / "camera").mkdir()
        for i, v in enumerate(views):
            if not cv2.imwrite(str(tmp / "camera" / f"board_{i:02d}.png"), v.image):
                raise OSError(f"{tmp}: could not write an image")
        write_camera_yaml(tmp / "camera_truth.yaml", camera_model(scen.camera),
                          {"pattern": f"{scen.chessboard.inner_corners[0]}x{scen.chessboard.inner_corners[1]}",
                           "square_m": scen.chessboard.square_m})
        for log in logs:
            write_text_atomic(tmp / "imu" / f"{log.name}.csv",
                              format_imu_csv(log.t, log.accel, log.gyro, log.temperature_c))
        truth = imu_truth(scen)
        truth["logs"] = {log.name: {"heading_deg": log.heading_deg, "session_day": log.session_day,
                                    "temperature_c": float(log.temperature_c[0]),
                                    "mean_accel_bias": log.accel_bias.mean(0).tolist(),
                                    "mean_gyro_bias": log.gyro_bias.mean(0).tolist()} for log in logs}
        write_text_atomic(tmp / "imu_truth.yaml", yaml.safe_dump(truth, sort_keys=False))
    return out_dir
