"""``fusion info``: what a dataset holds, and what pre-processing makes of it."""

from __future__ import annotations

from typing import Any

import numpy as np

from fusion.config import Config
from fusion.core.geodesy import Datum
from calibration.imu_model import load_imu_calibration
from fusion.core.measurements import CameraStream, GnssStream, ImuStream, Stream
from fusion.core.preprocess import gnss_to_ned, preprocess_imu
from fusion.errors import DataError
from fusion.core.sync import estimate_stream_offsets
from fusion.tools.dataset import Dataset


def _gaps(stream: Stream, factor: float = 3.0) -> dict[str, Any]:
    if len(stream) < 3:
        return {"count": 0, "longest_s": 0.0}
    d = np.diff(stream.stamp_s)
    med = float(np.median(d))
    big = np.flatnonzero(d > factor * med)
    return {"count": int(len(big)), "longest_s": float(d.max()),
            "longest_at_s": float(stream.stamp_s[int(np.argmax(d))]) if len(big) else None}


def summarise(ds: Dataset, cfg: Config, *, estimate_offsets: bool = False) -> dict[str, Any]:
    rec = ds.recording
    t0, t1 = rec.time_span_s
    out: dict[str, Any] = {
        "name": ds.meta.name, "root": str(ds.root), "master_clock": ds.meta.master_clock,
        "start_s": t0, "end_s": t1, "duration_s": t1 - t0,
        "datum": ds.meta.datum.model_dump() if ds.meta.datum else None, "streams": [],
        "ground_truth": None, "labels": [lab.model_dump() for lab in ds.meta.labels],
    }
    for sensor in ds.meta.sensors:
        s = rec.streams[sensor.id]
        entry: dict[str, Any] = {
            "id": sensor.id, "kind": sensor.kind.value, "file": sensor.file, "samples": len(s),
            "rate_hz": s.rate_hz, "start_s": float(s.stamp_s[0]), "end_s": float(s.stamp_s[-1]),
            "duration_s": s.duration_s, "gaps": _gaps(s), "clock_offset_s": sensor.clock_offset_s,
        }
        if isinstance(s, ImuStream):
            entry["mean_accel_norm_mps2"] = float(np.linalg.norm(s.accel_mps2, axis=1).mean())
            entry["mean_gyro_radps"] = [float(x) for x in s.gyro_radps.mean(0)]
            icfg = cfg.preprocess.imu
            calib = load_imu_calibration(icfg.calibration_file) if icfg.calibration_file else None
            pre, rep = preprocess_imu(s, icfg.lowpass, calib)
            entry["lowpass_delay_s"] = rep.lowpass_delay_s
            entry["calibration_applied"] = rep.calibration_applied
            entry["mean_accel_correction_mps2"] = list(rep.mean_accel_correction_mps2)
            entry["mean_gyro_correction_radps"] = list(rep.mean_gyro_correction_radps)
            entry["preprocessed_mean_accel_norm_mps2"] = float(np.linalg.norm(pre.accel_mps2, axis=1).mean())
        if isinstance(s, CameraStream):
            entry["image"] = _camera_summary(ds, sensor, s, cfg)
        if isinstance(s, GnssStream):
            q, c = np.unique(s.fix_quality, return_counts=True)
            entry["fix_quality_counts"] = {int(k): int(v) for k, v in zip(q, c)}
            datum = Datum(**ds.meta.datum.model_dump()) if ds.meta.datum and cfg.preprocess.gnss.datum_lat_deg is None else None
            ned = gnss_to_ned(s, cfg.preprocess.gnss, datum)
            if len(ned.ned_p):
                ext = ned.ned_p[:, :2]
                entry["ned_extent_m"] = {"north": [float(ext[:, 0].min()), float(ext[:, 0].max())],
                                         "east": [float(ext[:, 1].min()), float(ext[:, 1].max())]}
                entry["path_length_m"] = float(np.sum(np.linalg.norm(np.diff(ext, axis=0), axis=1)))
            entry["used_fixes"] = int(len(ned.index))
            entry["datum_used"] = [ned.datum.lat_deg, ned.datum.lon_deg, ned.datum.alt_m]
        out["streams"].append(entry)
    gt = rec.ground_truth
    if gt is not None:
        out["ground_truth"] = {"poses": len(gt), "rate_hz": gt.rate_hz, "start_s": float(gt.stamp_s[0]),
                               "end_s": float(gt.stamp_s[-1]),
                               "path_length_m": float(np.sum(np.linalg.norm(np.diff(gt.ned_p_body, axis=0), axis=1)))}
    if estimate_offsets:
        out["clock_offset_estimate"] = _offset(ds, cfg)
    return out


def _camera_summary(ds: Dataset, sensor, stream: CameraStream, cfg: Config) -> dict[str, Any]:
    """Pre-process the first image as the VO will (grey, downsampling) and report the matching camera."""
    import cv2

    from calibration.camera_model import read_camera_yaml
    from vo.image import preprocess_image

    cam = read_camera_yaml(ds.root / sensor.calibration)
    img, tried = None, []
    for rel in stream.image_path[:10]:  # the first decodable image; a corrupt one is skipped with a note
        img = cv2.imread(str(ds.root / rel), cv2.IMREAD_UNCHANGED)
        if img is not None:
            break
        tried.append(str(rel))
    if img is None:
        raise DataError.at(ds.root / stream.image_path[0], None, None,
                           f"cannot decode image (nor the next {len(tried) - 1})")
    if tried:
        import logging

        logging.getLogger("fusion.tools").warning(f"{sensor.id}: skipped undecodable image(s) {', '.join(tried)}")
    try:
        out, cam2 = preprocess_image(img, cam, grey=cfg.preprocess.camera.grey, factor=cfg.preprocess.camera.downsample)
    except ValueError as exc:
        raise DataError.at(ds.root / stream.image_path[0], None, None, str(exc)) from None
    return {"input_size": [int(img.shape[1]), int(img.shape[0])], "channels": int(1 if img.ndim == 2 else img.shape[2]),
            "output_size": [int(out.shape[1]), int(out.shape[0])], "fx_fy_cx_cy": [cam2.fx, cam2.fy, cam2.cx, cam2.cy]}


def _offset(ds: Dataset, cfg: Config) -> dict[str, Any]:
    """Residual clock offsets (to add to each sensor's ``clock_offset_s``) of the IMU and of the position
    tracks (``vo_position``) onto the GNSS clock."""
    from fusion.core.geodesy import geodetic_to_ned

    imu, gnss = ds.recording.first("imu"), ds.recording.first("gnss")
    if imu is None or gnss is None:
        return {"status": "needs an IMU and a GNSS stream"}
    datum = ds.meta.datum
    tracks = {sid: (s.stamp_s, geodetic_to_ned(s.lat_deg, s.lon_deg, s.alt_m, datum))
              for sid, s in ds.recording.streams.items() if s.kind == "vo_position" and datum is not None}
    sc = cfg.sync
    est = estimate_stream_offsets(imu.stamp_s, imu.gyro_radps[:, 2], gnss.stamp_s, gnss.course_rad, gnss.speed_mps,
                                  tracks, max_offset_s=sc.max_offset_s, min_speed_mps=sc.min_speed_mps,
                                  smooth_s=sc.course_smooth_s)
    out: dict[str, Any] = {}
    for key, e in est.items():
        sid = imu.sensor_id if key == "imu" else key
        if isinstance(e, str):
            out[sid] = {"status": e}
            continue
        reliable = e.correlation >= sc.min_correlation
        out[sid] = {"status": "ok" if reliable else f"unreliable (correlation below {sc.min_correlation}: too "
                    "little turning, or the offset is outside the search range)",
                    "offset_s": e.offset_s, "correlation": e.correlation}
    return out


def render_summary(summary: dict[str, Any]) -> None:
    from rich.table import Table

    from fusion.tools.term import console

    con = console(highlight=False)
    con.print(f"[bold]{summary['name']}[/bold]  {summary['root']}")
    con.print(f"master clock {summary['master_clock']}, {summary['start_s']:.3f} .. {summary['end_s']:.3f} s "
              f"({summary['duration_s']:.1f} s)")
    d = summary["datum"]
    con.print(f"datum: {d['lat_deg']:.7f} deg, {d['lon_deg']:.7f} deg, {d['alt_m']:.2f} m" if d else "datum: none (no GNSS)")
    tab = Table("id", "kind", "samples", "rate Hz", "start s", "duration s", "gaps (>3x)", "longest gap s", "offset s")
    for s in summary["streams"]:
        tab.add_row(s["id"], s["kind"], str(s["samples"]), f"{s['rate_hz']:.2f}", f"{s['start_s']:.3f}",
                    f"{s['duration_s']:.2f}", str(s["gaps"]["count"]), f"{s['gaps']['longest_s']:.3f}",
                    f"{s['clock_offset_s']:.4f}")
    con.print(tab)
    for s in summary["streams"]:
        if s["kind"] == "imu":
            con.print(f"{s['id']}: mean |accel| {s['mean_accel_norm_mps2']:.4f} m/s^2 raw, "
                      f"{s['preprocessed_mean_accel_norm_mps2']:.4f} pre-processed; low-pass delay "
                      f"{s['lowpass_delay_s'] * 1e3:.1f} ms; calibration {'applied' if s['calibration_applied'] else 'none'}")
        if s["kind"] == "camera":
            im = s["image"]
            con.print(f"{s['id']}: images {im['input_size'][0]}x{im['input_size'][1]}x{im['channels']} -> "
                      f"{im['output_size'][0]}x{im['output_size'][1]}, fx fy cx cy "
                      + " ".join(f"{v:.2f}" for v in im["fx_fy_cx_cy"]))
        if s["kind"] == "gnss":
            ext = s.get("ned_extent_m")
            con.print(f"{s['id']}: fix quality counts {s['fix_quality_counts']}, {s['used_fixes']} used"
                      + (f", NED extent N {ext['north'][0]:.1f}..{ext['north'][1]:.1f} m, E {ext['east'][0]:.1f}.."
                         f"{ext['east'][1]:.1f} m, path {s['path_length_m']:.1f} m" if ext else ""))
    gt = summary["ground_truth"]
    con.print(f"ground truth: {gt['poses']} poses at {gt['rate_hz']:.2f} Hz, path {gt['path_length_m']:.1f} m"
              if gt else "ground truth: none")
    if "clock_offset_estimate" in summary:
        for sid, e in summary["clock_offset_estimate"].items():
            if sid == "status" or "offset_s" not in e:
                con.print(f"clock offset estimate {sid}: {e if sid == 'status' else e['status']}")
            else:
                con.print(f"clock offset estimate {sid}: add {e['offset_s']:+.3f} s to its clock_offset_s "
                          f"(correlation {e['correlation']:.2f}, {e['status']})")
