"""UTIAS Canadian Planetary Emulation Terrain run 3, as packaged by NaveGo (MATLAB v5 ``.mat`` files).

- ``imu_planetary.mat``: ``t`` [s from start], ``fb`` specific force [m/s^2] and ``wb`` rate [rad/s] in the
  body frame (NaveGo's body is FRD), 200 Hz; noise figures ``arw``/``vrw`` and static biases.
- ``gnss_planetary.mat`` (or a degraded variant, ``--gnss-file``): ``lat``/``lon`` [rad], ``h`` [m],
  ``vel`` NED [m/s], ``std`` = 1-sigma of (lat [rad], lon [rad], h [m]), ``larm`` antenna lever arm [m]:
  not used, the lever arm is zero (NaveGo's ``gnss_structure.m`` made these fixes from the reference track
  itself, so they carry none; the note ``gnss_lever_arm`` in ``dataset.yaml`` says so).
- ``visual_planetary.mat``: VO positions ``lat``/``lon``/``h``, NED velocities, and ``covvm`` (6x6 per row).
  The position sigmas are taken from the lower-right 3x3 block of ``covvm`` (its upper-left block equals the
  velocity covariance ``covv``), in N, E, D order.
- ``posecov_gt_data.csv``: ``world;base_link;i;sec;nsec;easting;northing;up;qx;qy;qz;qw``, UTM zone 18N
  (EPSG:32618), ROS ``base_link`` (FLU) in the UTM grid frame (ENU). Converted to geodetic with pyproj and
  to NED about the datum; orientations are corrected by the UTM meridian convergence (grid north is not
  true north) and turned FLU -> FRD. Clock: NaveGo's t = 0 is the first ground-truth pose (their first VO
  position coincides with it to 2 cm), so ``t = sec + nsec 1e-9 - t_gt[0]``; the GNSS (synthesised from
  the ground truth, 5 m white noise) is on that clock.
- The IMU's and the VO's clocks are seconds off the GNSS's: their offsets are estimated from the data
  (yaw-rate correlation, :func:`fusion.core.sync.estimate_stream_offsets`) and written as each sensor's
  ``clock_offset_s``; the note ``clock_offsets`` in ``dataset.yaml`` gives the values and correlations.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fusion.core.frames import FRD_R_FLU, NED_R_ENU, quat_wxyz_to_rot, rot_to_quat_wxyz, rot_z
from fusion.core.geodesy import Datum, geodetic_to_ned
from fusion.core.measurements import FixQuality, GnssStream, GroundTruth, ImuStream, Recording, VoPositionStream
from fusion.config import SyncConfig
from fusion.core.sync import estimate_stream_offsets
from fusion.errors import DataError
from fusion.tools.dataset import Dataset, DatasetMeta, DatumMeta, GroundTruthMeta, ImuNoise, Sensor
from fusion.tools.readers.common import check_times

UTM_EPSG = "EPSG:32618"
# the rover is slow and its GNSS course noisy: 4 s averaging, courses above 0.2 m/s, a +-20 s search
# (the same settings as data/configs/planetary-rover.yaml gives `fusion info --estimate-clock-offset`)
ROVER_SYNC = SyncConfig(max_offset_s=20.0, min_speed_mps=0.2, course_smooth_s=4.0)
WGS84_A, WGS84_E2 = 6378137.0, 6.69437999014e-3


def _load_struct(path: Path):
    import scipy.io as sio

    try:
        m = sio.loadmat(path, squeeze_me=True, struct_as_record=False)
    except FileNotFoundError:
        raise DataError.at(path, None, None, "file not found") from None
    except Exception as exc:  # scipy raises several types for corrupt files
        raise DataError.at(path, None, None, f"not a readable MATLAB file ({exc})") from None
    structs = [v for k, v in m.items() if not k.startswith("__")]
    if len(structs) != 1 or not hasattr(structs[0], "_fieldnames"):
        raise DataError.at(path, None, None, "expected one MATLAB struct")
    return structs[0]


def _field(path: Path, s, name: str, cols: int | None = None) -> np.ndarray:
    if name not in s._fieldnames:
        raise DataError.at(path, None, name, "missing field")
    a = np.asarray(getattr(s, name), float)
    if cols is not None and (a.ndim != 2 or a.shape[1] != cols):
        raise DataError.at(path, None, name, f"expected {cols} columns, found shape {a.shape}")
    bad = np.flatnonzero(~np.all(np.isfinite(a.reshape(len(a), -1) if a.ndim else a.reshape(1, 1)), axis=1))
    if len(bad):
        raise DataError.at(path, int(bad[0]) + 1, name, f"non-finite value in row {bad[0] + 1}")
    return a


def _meridian_radii(lat_rad: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    s2 = np.sin(lat_rad) ** 2
    N = WGS84_A / np.sqrt(1 - WGS84_E2 * s2)
    M = WGS84_A * (1 - WGS84_E2) / (1 - WGS84_E2 * s2) ** 1.5
    return M + h, (N + h) * np.cos(lat_rad)


def convert(src: str | Path, gnss_file: str = "gnss_planetary.mat") -> Dataset:
    root = Path(src)
    p_imu, p_gnss, p_vo = root / "imu_planetary.mat", root / gnss_file, root / "visual_planetary.mat"
    si = _load_struct(p_imu)
    t = _field(p_imu, si, "t")
    check_times(p_imu, t, "t")
    imu = ImuStream(t, _field(p_imu, si, "fb", 3), _field(p_imu, si, "wb", 3), sensor_id="imu0")
    arw, vrw = _field(p_imu, si, "arw"), _field(p_imu, si, "vrw")
    gb, ab = _field(p_imu, si, "gb_dyn"), _field(p_imu, si, "ab_dyn")
    noise = ImuNoise(gyroscope_noise_density=float(arw.mean()), accelerometer_noise_density=float(vrw.mean()),
                     gyroscope_random_walk=float(gb.mean()), accelerometer_random_walk=float(ab.mean()))

    sg = _load_struct(p_gnss)
    tg = _field(p_gnss, sg, "t")
    check_times(p_gnss, tg, "t")
    lat, lon, h = _field(p_gnss, sg, "lat"), _field(p_gnss, sg, "lon"), _field(p_gnss, sg, "h")
    std = _field(p_gnss, sg, "std")
    rm, rn = _meridian_radii(lat, h)
    sigma = np.column_stack([std[0] * rm, std[1] * rn, np.full(len(tg), std[2])])
    vel = _field(p_gnss, sg, "vel", 3)
    gnss = GnssStream(tg, np.degrees(lat), np.degrees(lon), h, np.full(len(tg), int(FixQuality.GPS)),
                      sigma_ned_m=sigma, speed_mps=np.hypot(vel[:, 0], vel[:, 1]),
                      course_rad=np.arctan2(vel[:, 1], vel[:, 0]) % (2 * np.pi), sensor_id="gnss0")
    larm = tuple(float(x) for x in _field(p_gnss, sg, "larm"))
    # NaveGo made these fixes from the reference track itself: gnss_structure.m interpolates UTIAS's
    # global-pose-utm.txt (the ground truth's base_link positions) to 20 Hz and adds 5 m of white noise
    # (gnss_gen); the `larm` it sets is its filter's setting, not where these positions are. They carry no
    # lever arm: applied, the 0.54 m arm moves every estimate 0.54 m off the track the fixes measure, turning
    # with the heading (an error no covariance holds).
    lever_note = (f"the fixes are NaveGo's reference track plus 5 m white noise (gnss_structure.m): no lever arm "
                  f"(the file's larm {list(larm)} m is NaveGo's filter setting, not used)")

    sv = _load_struct(p_vo)
    tv = _field(p_vo, sv, "t")
    check_times(p_vo, tv, "t")
    cov = _field(p_vo, sv, "covvm", 36).reshape(-1, 6, 6)
    vo = VoPositionStream(tv, np.degrees(_field(p_vo, sv, "lat")), np.degrees(_field(p_vo, sv, "lon")),
                          _field(p_vo, sv, "h"), np.sqrt(np.abs(np.diagonal(cov[:, 3:, 3:], axis1=1, axis2=2))),
                          _field(p_vo, sv, "vel", 3), sensor_id="vo0")

    datum = Datum(float(np.degrees(lat[0])), float(np.degrees(lon[0])), float(h[0]))
    offsets, clock_note = _clock_offsets(imu, gnss, vo, datum)
    imu, vo = imu.shifted(offsets["imu0"]), vo.shifted(offsets["vo0"])
    gt_path = root / "posecov_gt_data.csv"
    gt = _ground_truth(gt_path, datum) if gt_path.is_file() else None
    sensors = [
        Sensor(id="imu0", kind="imu", file="imu.csv", noise=noise, clock_offset_s=offsets["imu0"],
               description="rover IMU, 200 Hz (NaveGo imu_planetary)"),
        Sensor(id="gnss0", kind="gnss", file="gnss.csv", lever_arm_m=(0.0, 0.0, 0.0),
               description=f"GNSS 20 Hz (NaveGo {gnss_file})"),
        Sensor(id="vo0", kind="vo_position", file="vo_position.csv", clock_offset_s=offsets["vo0"],
               description="visual odometry positions, 5 Hz"),
    ]
    meta = DatasetMeta(
        name="planetary-rover-run3", description="UTIAS planetary emulation terrain run 3 (NaveGo): IMU + GNSS + VO",
        source="rodralez/NaveGo examples/visual-data", licence="NaveGo LGPL-3; dataset UTIAS STARS",
        master_clock="gnss", datum=DatumMeta(lat_deg=datum.lat_deg, lon_deg=datum.lon_deg, alt_m=datum.alt_m),
        sensors=sensors,
        ground_truth=GroundTruthMeta(description="UTIAS ground truth (UTM 18N) converted to NED/FRD") if gt else None,
        notes={"clock": "NaveGo time; ground truth shifted so that its first pose is t = 0", "clock_offsets": clock_note,
               "vo_sigma": "VO position sigmas from the lower-right 3x3 block of covvm (assumed N, E, D)",
               "gnss_lever_arm": lever_note})
    return Dataset(meta, Recording({"imu0": imu, "gnss0": gnss, "vo0": vo}, gt))


def _clock_offsets(imu: ImuStream, gnss: GnssStream, vo: VoPositionStream, datum: Datum) -> tuple[dict[str, float], str]:
    """NaveGo's three streams are on clocks seconds apart (the IMU's yaw rate leads the GNSS course's by ~4 s,
    the VO track's lags by ~8 s). Estimated here from the data alone by yaw-rate correlation (``ROVER_SYNC``);
    an estimate under its ``min_correlation`` is not applied."""
    sc = ROVER_SYNC
    est = estimate_stream_offsets(imu.stamp_s, imu.gyro_radps[:, 2], gnss.stamp_s, gnss.course_rad, gnss.speed_mps,
                                  {"vo0": (vo.stamp_s, geodetic_to_ned(vo.lat_deg, vo.lon_deg, vo.alt_m, datum))},
                                  max_offset_s=sc.max_offset_s, min_speed_mps=sc.min_speed_mps,
                                  smooth_s=sc.course_smooth_s)
    offsets, parts = {}, []
    for key, sid in (("imu", "imu0"), ("vo0", "vo0")):
        e = est.get(key, "not estimated")
        ok = not isinstance(e, str) and e.correlation >= sc.min_correlation
        offsets[sid] = float(e.offset_s) if ok else 0.0
        parts.append(f"{sid} {e.offset_s:+.3f} s (correlation {e.correlation:.2f}{'' if ok else ', not applied'})"
                     if not isinstance(e, str) else f"{sid}: {e}")
    return offsets, "estimated by yaw-rate correlation onto the GNSS clock: " + "; ".join(parts)


def _ground_truth(path: Path, datum: Datum) -> GroundTruth:
    import pyproj

    lines = path.read_text(encoding="utf-8").splitlines()
    rows = []
    for i, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        parts = line.split(";")
        if len(parts) != 12:
            raise DataError.at(path, i, None, f"expected 12 ';'-separated fields, found {len(parts)}")
        try:
            rows.append([float(p) for p in parts[3:]])
        except ValueError:
            raise DataError.at(path, i, None, "non-numeric pose field") from None
    a = np.array(rows)
    if not np.all(np.isfinite(a)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(a), axis=1))[0])
        raise DataError.at(path, bad + 1, None, "non-finite value")
    t_abs = a[:, 0] + a[:, 1] * 1e-9
    check_times(path, t_abs, "sec")
    t = t_abs - t_abs[0]
    proj = pyproj.Proj(UTM_EPSG)
    lon, lat = proj(a[:, 2], a[:, 3], inverse=True)
    ned_p = geodetic_to_ned(lat, lon, a[:, 4], datum)
    conv = np.radians(proj.get_factors(lon, lat).meridian_convergence)  # grid north, clockwise from true north
    q_xyzw = a[:, 5:9]
    utm_R_flu = quat_wxyz_to_rot(np.column_stack([q_xyzw[:, 3], q_xyzw[:, :3]]))
    # Grid north lies gamma east of true north, so a true azimuth is the grid azimuth + gamma; angles in ENU
    # run counter-clockwise from east, hence true ENU = Rz(-gamma) grid ENU. Then ENU -> NED, FLU -> FRD.
    enu_R_flu = np.einsum("nij,njk->nik", rot_z(-conv), utm_R_flu)
    ned_R_frd = np.einsum("ij,njk,kl->nil", NED_R_ENU, enu_R_flu, FRD_R_FLU.T)
    return GroundTruth(t, ned_p, rot_to_quat_wxyz(ned_R_frd), np.gradient(ned_p, t, axis=0))
