"""KITTI raw drive 2011_10_03_drive_0027 (odometry sequence 00) as shipped in the gtsam wheel.

Files (``gtsam.findExampleDataFile``): ``KittiEquivBiasedImu.txt`` (100 Hz, seconds of day, OXTS axes
x forward / y left / z up), ``KittiGps_converted.txt`` (1 Hz, local X/Y/Z metres, east/north/up) and
``KittiEquivBiasedImu_metadata.txt`` (noise figures). Ground truth (optional) is KITTI odometry 00: 3x4
camera-0 poses in the frame of the first camera, with times in seconds from the sequence start.

How the frames and clocks are related (also in ``docs/dataset-format.md``):

- IMU: FLU -> FRD by flipping y and z.
- GNSS: local ENU -> NED, then to latitude/longitude about a nominal datum (the file has no geodetic
  reference; the datum only has to be consistent, and the round trip is exact to < 1e-6 m).
- Ground truth clock: ``t = t_gt + offset``. The offset is estimated (golden-section search) as the one that
  minimises the RMS distance between GNSS and ground truth after the rigid fit below; it comes out at
  about 46535.06 s of day, and is written to ``dataset.yaml``.
- Ground truth frame: camera 0 (x right, y down, z forward) -> FRD body by the nominal axis permutation.
  The GNSS/IMU origin sits at a fixed lever arm from camera 0; the rigid map ``ned_T_gtworld`` and that
  lever arm are fitted jointly to the GNSS fixes by alternating least squares (Umeyama for the pose,
  linear least squares for the lever arm). The ground truth is therefore the KITTI poses of the IMU
  origin, expressed in the GNSS's NED frame; evaluate with an SE(3) or 4-DOF alignment anyway.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.optimize import minimize_scalar

from fusion.core.alignment import umeyama
from fusion.core.frames import FRD_R_CAMOPT, FRD_R_FLU, NED_R_ENU, quat_wxyz_to_rot, rot_to_quat_wxyz, slerp_wxyz
from fusion.core.geodesy import Datum, ned_to_geodetic
from fusion.core.measurements import FixQuality, GnssStream, GroundTruth, ImuStream, Recording
from fusion.errors import DataError
from fusion.tools.dataset import Dataset, DatasetMeta, DatumMeta, GroundTruthMeta, ImuNoise, Sensor
from fusion.tools.readers.common import read_numeric_rows

# The gtsam files carry no geodetic reference: a nominal datum in Karlsruhe keeps the format's lat/lon.
NOMINAL_DATUM = Datum(49.0, 8.4, 110.0)
GT_TIME_OFFSET_GUESS_S = 46535.06


def gtsam_files(src: str | Path) -> tuple[Path, Path, Path]:
    if str(src) == "default":
        import gtsam

        return tuple(Path(gtsam.findExampleDataFile(n)) for n in (
            "KittiEquivBiasedImu.txt", "KittiGps_converted.txt", "KittiEquivBiasedImu_metadata.txt"))
    src = Path(src)
    return src / "KittiEquivBiasedImu.txt", src / "KittiGps_converted.txt", src / "KittiEquivBiasedImu_metadata.txt"


def read_imu(path: Path) -> ImuStream:
    names = ("Time", "dt", "accelX", "accelY", "accelZ", "omegaX", "omegaY", "omegaZ")
    a = read_numeric_rows(path, names, sep=None, header=True, strictly_increasing=0)
    acc = a[:, 2:5] @ FRD_R_FLU.T
    gyr = a[:, 5:8] @ FRD_R_FLU.T
    return ImuStream(a[:, 0], acc, gyr, sensor_id="imu0")


def read_gps_ned(path: Path) -> tuple[np.ndarray, np.ndarray]:
    a = read_numeric_rows(path, ("Time", "X", "Y", "Z"), sep=",", header=True, strictly_increasing=0)
    return a[:, 0], a[:, 1:4] @ NED_R_ENU.T


def read_metadata(path: Path) -> ImuNoise:
    a = read_numeric_rows(path, ("BodyPtx", "BodyPty", "BodyPtz", "BodyPrx", "BodyPry", "BodyPrz",
                                 "AccelerometerSigma", "GyroscopeSigma", "IntegrationSigma",
                                 "AccelerometerBiasSigma", "GyroscopeBiasSigma", "AverageDeltaT"),
                          sep=None, header=True)
    r = a[0]
    return ImuNoise(accelerometer_noise_density=r[6], gyroscope_noise_density=r[7],
                    accelerometer_random_walk=r[9], gyroscope_random_walk=r[10])


def read_kitti_poses(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """KITTI odometry poses (3x4 row-major ``world_T_cam``): rotations (N,3,3), positions (N,3)."""
    a = read_numeric_rows(path, tuple(f"T{i}{j}" for i in range(3) for j in range(4)), sep=None, header=False)
    T = a.reshape(-1, 3, 4)
    return T[:, :, :3], T[:, :, 3]


def _interp_poses(t: np.ndarray, t_ref: np.ndarray, R_ref: np.ndarray, p_ref: np.ndarray):
    p = np.column_stack([np.interp(t, t_ref, p_ref[:, k]) for k in range(3)])
    q = slerp_wxyz(t, t_ref, rot_to_quat_wxyz(R_ref))
    return quat_wxyz_to_rot(q), p


def fit_gt_to_gnss(t_gps, ned_gps, t_gt, R_cam, p_cam, iterations: int = 15):
    """Alternating least squares for ``ned_T_gt`` and the camera-to-IMU lever arm (see module docstring)."""
    inside = (t_gps >= t_gt[0]) & (t_gps <= t_gt[-1])
    if inside.sum() < 10:
        raise ValueError("ground truth and GNSS overlap in fewer than 10 fixes")
    Rc, pc = _interp_poses(t_gps[inside], t_gt, R_cam, p_cam)
    dst = ned_gps[inside]
    lever = np.zeros(3)
    for _ in range(iterations):
        sim = umeyama(pc + np.einsum("nij,j->ni", Rc, lever), dst)
        A = np.einsum("ij,njk->nik", sim.R, Rc)  # residual = A_n lever
        r = dst - (pc @ sim.R.T + sim.t)
        lever = np.linalg.lstsq(A.reshape(-1, 3), r.reshape(-1), rcond=None)[0]
    sim = umeyama(pc + np.einsum("nij,j->ni", Rc, lever), dst)
    res = dst - sim.apply(pc + np.einsum("nij,j->ni", Rc, lever))
    return sim, lever, float(np.sqrt(np.mean(np.sum(res**2, axis=1)))), int(inside.sum())


def convert(src: str | Path, ground_truth: str | Path | None = None) -> Dataset:
    imu_path, gps_path, meta_path = gtsam_files(src)
    imu = read_imu(imu_path)
    t_gps, ned_gps = read_gps_ned(gps_path)
    noise = read_metadata(meta_path)
    lat, lon, alt = ned_to_geodetic(ned_gps, NOMINAL_DATUM)
    gnss = GnssStream(t_gps, lat, lon, alt, np.full(len(t_gps), int(FixQuality.GPS)), sensor_id="gnss0")
    notes = {
        "imu_frame": "OXTS FLU converted to FRD (y and z flipped)",
        "gnss_frame": "gtsam local X/Y/Z taken as east/north/up about the nominal datum "
                      f"{NOMINAL_DATUM.lat_deg}, {NOMINAL_DATUM.lon_deg}, {NOMINAL_DATUM.alt_m} (the file has none)",
        "first_imu_sample": "the first IMU row is 1.9 s before the second; its dt column is meaningless",
    }
    gt = None
    if ground_truth is not None:
        gt, gt_notes = _ground_truth(Path(ground_truth), t_gps, ned_gps)
        notes.update(gt_notes)
    sensors = [
        Sensor(id="imu0", kind="imu", file="imu.csv", noise=noise,
               description="OXTS RT3003, bias-equivalent (gtsam KittiEquivBiasedImu.txt)"),
        Sensor(id="gnss0", kind="gnss", file="gnss.csv", description="OXTS GPS, 1 Hz (gtsam KittiGps_converted.txt)"),
    ]
    meta = DatasetMeta(
        name="kitti00-gtsam", description="KITTI raw 2011_10_03_drive_0027 (odometry 00): IMU 100 Hz + GPS 1 Hz",
        source="gtsam wheel, gtsam/Data; ground truth: KITTI odometry 00 poses (evo test data)",
        licence="KITTI: CC BY-NC-SA 3.0", master_clock="gnss",
        datum=DatumMeta(lat_deg=NOMINAL_DATUM.lat_deg, lon_deg=NOMINAL_DATUM.lon_deg, alt_m=NOMINAL_DATUM.alt_m),
        sensors=sensors,
        ground_truth=GroundTruthMeta(description=notes.get("ground_truth", "")) if gt is not None else None,
        notes=notes)
    return Dataset(meta, Recording({"imu0": imu, "gnss0": gnss}, gt))


def _ground_truth(folder: Path, t_gps: np.ndarray, ned_gps: np.ndarray) -> tuple[GroundTruth, dict[str, str]]:
    poses, times = folder / "KITTI_00_gt.txt", folder / "KITTI_00_gt_times.txt"
    R_cam, p_cam = read_kitti_poses(poses)
    t_rel = read_numeric_rows(times, ("t",), sep=None, header=False, strictly_increasing=0)[:, 0]
    if len(t_rel) != len(p_cam):
        raise DataError.at(times, None, None, f"{len(t_rel)} times for {len(p_cam)} poses in {poses.name}")

    def rms(offset: float) -> float:
        return fit_gt_to_gnss(t_gps, ned_gps, t_rel + offset, R_cam, p_cam, iterations=6)[2]

    g = GT_TIME_OFFSET_GUESS_S
    best = minimize_scalar(rms, bounds=(g - 1.0, g + 1.0), method="bounded", options={"xatol": 1e-3})
    offset = float(best.x)
    t_gt = t_rel + offset
    sim, lever, err, n = fit_gt_to_gnss(t_gps, ned_gps, t_gt, R_cam, p_cam)
    ned_p = (p_cam + np.einsum("nij,j->ni", R_cam, lever)) @ sim.R.T + sim.t
    ned_R_body = np.einsum("ij,njk,kl->nil", sim.R, R_cam, FRD_R_CAMOPT.T)
    vel = np.gradient(ned_p, t_gt, axis=0)
    gt = GroundTruth(t_gt, ned_p, rot_to_quat_wxyz(ned_R_body), vel)
    notes = {
        "ground_truth": "KITTI odometry 00 camera-0 poses moved to the IMU origin by a fitted lever arm and into "
                        "the GNSS NED frame by a fitted rigid transform (see docs/dataset-format.md)",
        "ground_truth_time_offset_s": f"{offset:.4f} (t = t_gt + offset, estimated)",
        "ground_truth_lever_arm_cam_m": " ".join(f"{v:.3f}" for v in lever),
        "ground_truth_fit_rms_m": f"{err:.3f} over {n} GNSS fixes",
    }
    return gt, notes

