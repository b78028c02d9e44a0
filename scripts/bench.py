"""Benchmark harness: one entry point, one function per case. Prints figures and, where a peer exists, the
ratio measured side by side in the same run. Record results in docs/benchmarks.md with the machine.

    .venv/bin/python scripts/bench.py            # every case
    .venv/bin/python scripts/bench.py io         # cases whose name contains "io"
"""

from __future__ import annotations

import contextlib
import math
import os
import platform
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
# KITTI 00's config tuned against its ground truth: the accuracy upper bound, and the configuration the speed
# cases were measured with (docs/benchmarks.md); the default-config accuracy is in compare_real
ORACLE_KITTI00 = ROOT / "data" / "configs" / "oracle" / "kitti00.yaml"
sys.path.insert(0, str(ROOT))
CASES: dict[str, Callable[[], None]] = {}


def case(fn: Callable[[], None]) -> Callable[[], None]:
    CASES[fn.__name__] = fn
    return fn


def best_of(fn: Callable[[], object], repeat: int = 5) -> float:
    """Best wall time [s] of ``repeat`` runs (the least disturbed by the rest of the machine)."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


@case
def io_kitti00() -> None:
    """Convert, write, read+validate KITTI 00 (gtsam IMU + GPS + ground truth); peer: numpy/pandas parsing."""
    from fusion.config import ValidationConfig
    from fusion.tools.dataset import read_dataset, schema, write_dataset
    from fusion.tools.readers import kitti_gtsam
    from fusion.tools.table import read_table

    gt_dir = ROOT / "data" / "kitti00_groundtruth"
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "ds"
        t_convert = best_of(lambda: kitti_gtsam.convert("default", gt_dir), 3)
        ds = kitti_gtsam.convert("default", gt_dir)
        rows = sum(len(s) for s in ds.recording.streams.values()) + len(ds.recording.ground_truth)
        t_write = best_of(lambda: write_dataset(ds, out, overwrite=True), 3)
        t_read = best_of(lambda: read_dataset(out), 5)
        imu_csv = out / "imu.csv"
        n_imu = len(ds.recording.streams["imu0"])
        cols = schema("imu", ValidationConfig())
        t_ours = best_of(lambda: read_table(imu_csv, cols), 5)
        t_np = best_of(lambda: np.loadtxt(imu_csv, delimiter=",", skiprows=1), 5)
        print(f"  convert (parse gtsam files + fit ground truth): {t_convert * 1e3:8.1f} ms  {rows / t_convert:12,.0f} rows/s")
        print(f"  write dataset (atomic)                          : {t_write * 1e3:8.1f} ms  {rows / t_write:12,.0f} rows/s")
        print(f"  read + validate dataset                         : {t_read * 1e3:8.1f} ms  {rows / t_read:12,.0f} rows/s")
        print(f"  imu.csv {n_imu} rows, validated read_table      : {t_ours * 1e3:8.1f} ms  {n_imu / t_ours:12,.0f} rows/s")
        print(f"  imu.csv, numpy.loadtxt (no validation, peer)    : {t_np * 1e3:8.1f} ms  ratio ours/numpy {t_ours / t_np:5.2f}")
        try:
            import pandas as pd

            t_pd = best_of(lambda: pd.read_csv(imu_csv), 5)
            print(f"  imu.csv, pandas.read_csv (no validation, peer)  : {t_pd * 1e3:8.1f} ms  ratio ours/pandas {t_ours / t_pd:5.2f}")
        except ImportError:
            print("  pandas not installed: peer skipped")


def _kitti(tmp: str):
    from fusion.config import load_config
    from fusion.tools.dataset import read_dataset, write_dataset
    from fusion.tools.readers import kitti_gtsam

    out = Path(tmp) / "k00"
    write_dataset(kitti_gtsam.convert("default", ROOT / "data" / "kitti00_groundtruth"), out)
    return read_dataset(out), load_config(ORACLE_KITTI00)


class _NumpyEkf:
    """The same 7-state equations written the straightforward way: the analytic model of
    :func:`fusion.estimation.ekf.process`, ``np.linalg.inv`` for the gain, the short covariance update (no
    Joseph form, no symmetrisation, no gate). The peer of the EKF step cost."""

    def __init__(self, gyro_nd, accel_nd):
        self.x, self.P, self.g, self.a = np.zeros(7), np.eye(7), gyro_nd, accel_nd

    def predict(self, w, f, dt):
        from fusion.estimation.ekf import process, process_noise

        xn, A = process(self.x, w, f, dt)
        F = np.eye(7) + A * dt
        self.P = F @ self.P @ F.T + process_noise(self.x, dt, self.g, self.a)
        self.x = xn

    def update(self, z, sigma):
        H = np.zeros((2, 7))
        H[0, 0] = H[1, 1] = 1
        S = H @ self.P @ H.T + np.eye(2) * sigma**2
        K = self.P @ H.T @ np.linalg.inv(S)
        self.x = self.x + K @ (z - H @ self.x)
        self.P = (np.eye(7) - K @ H) @ self.P


@case
def ekf_step() -> None:
    """EKF predict/update cost (us) and steps/s; peers: straightforward numpy EKF, filterpy (if installed)."""
    from fusion.estimation.ekf import EkfSensorFusion

    rng = np.random.default_rng(0)
    n = 5000
    w, f = rng.normal(0, 0.1, (n, 3)), rng.normal(0, 1, (n, 3)) + np.array([0, 0, -9.81])
    ekf = EkfSensorFusion(1e-3, 1e-2)
    ekf.initialization(np.array([0, 0, 0.3, 0.01, 0.02, 5, 3.0]), np.ones(7))
    peer = _NumpyEkf(1e-3, 1e-2)
    peer.x = ekf.x.copy()

    def ours_predict():
        for k in range(n):
            ekf.predict(w[k], f[k], 0.01)

    def peer_predict():
        for k in range(n):
            peer.predict(w[k], f[k], 0.01)

    z = rng.normal(0, 1, (n, 2))

    def ours_update():
        for k in range(n):
            ekf.update_gnss(z[k], 1.0, np.zeros(3), np.inf)

    def peer_update():
        for k in range(n):
            peer.update(z[k], 1.0)

    tp, tq = best_of(ours_predict, 3) / n, best_of(peer_predict, 3) / n
    tu, tv = best_of(ours_update, 3) / n, best_of(peer_update, 3) / n
    print(f"  predict: ours {tp * 1e6:7.1f} us ({1 / tp:9,.0f}/s)   numpy peer {tq * 1e6:7.1f} us   ratio ours/peer {tp / tq:5.2f}")
    print(f"  update : ours {tu * 1e6:7.1f} us ({1 / tu:9,.0f}/s)   numpy peer {tv * 1e6:7.1f} us   ratio ours/peer {tu / tv:5.2f}"
          "  (ours: Joseph form + NIS gate)")
    try:
        from filterpy.kalman import ExtendedKalmanFilter
    except ImportError:
        print("  filterpy not installed: peer skipped (pip install filterpy to add it)")
        return
    from fusion.estimation.ekf import process, process_noise

    fp = ExtendedKalmanFilter(dim_x=7, dim_z=2)
    fp.x = ekf.x[:7].copy()
    fp.P = np.eye(7)
    H = np.zeros((2, 7))
    H[0, 0] = H[1, 1] = 1.0
    R = np.eye(2)

    def fp_predict():  # the same model: f and F from ours, filterpy propagates the covariance
        for k in range(n):
            xn, A = process(fp.x, w[k], f[k], 0.01)
            fp.F = np.eye(7) + A * 0.01
            fp.Q = process_noise(fp.x, 0.01, 1e-3, 1e-2)
            fp.predict()
            fp.x = xn

    def fp_update():
        for k in range(n):
            fp.update(z[k], lambda x: H, lambda x: H @ x, R=R)

    tf, tg = best_of(fp_predict, 3) / n, best_of(fp_update, 3) / n
    print(f"  filterpy ExtendedKalmanFilter: predict {tf * 1e6:7.1f} us (ratio ours/filterpy {tp / tf:5.2f}), "
          f"update {tg * 1e6:7.1f} us (ratio ours/filterpy {tu / tg:5.2f})")


def _runner_arrays(n: int, gnss_every_step: bool):
    """Synthetic input of the C++ batch runner: n IMU samples at 100 Hz, a GNSS fix at each or none."""
    from fusion.config import EkfConfig, WheelModelConfig
    from fusion.estimation.ekf_learn import EkfLearning

    rng = np.random.default_rng(0)
    t = np.arange(n) * 0.01
    f = rng.normal(0, 1, (n, 3)) + np.array([0, 0, -9.81])
    ng = n - 1 if gnss_every_step else 0
    e0 = np.zeros(0)
    a = {"imu_t": t, "gyro": rng.normal(0, 0.1, (n, 3)), "accel": f,
         "ev_t": t[1:ng + 1].copy(), "ev_kind": np.zeros(ng, np.int32), "ev_index": np.arange(ng, dtype=np.int32),
         "gnss_en": rng.normal(0, 1, (ng, 2)), "gnss_sigma": np.ones(ng), "gnss_reason": np.zeros(ng, np.int32),
         "wheel_speed": e0, "wheel_sigma": e0, "vopos_en": np.zeros((0, 2)), "vopos_sigma": np.zeros((0, 2)),
         "vo_dR": np.zeros((0, 9)), "vo_dir": np.zeros((0, 3)), "vo_has_dir": np.zeros(0, np.uint8),
         "vo_reason": np.zeros(0, np.int32), "vo_t0": e0, "vo_gate": e0, "disp_en": np.zeros((0, 2)),
         "disp_sigma": np.zeros((0, 2)), "disp_t0": e0}
    p = {"gyro_nd": 1e-3, "accel_nd": 1e-2, "x0": np.array([0, 0, 0.3, 0.01, 0.02, 5, 3.0]), "p0_diag": np.ones(7),
         "t_init": 0.0, "k0": 0, "max_dt": 0.1, "out_dt": 0.0, "max_consecutive_rejections": 10 ** 9,
         "gate_gnss": np.inf, "gate_wheel": np.inf, "gate_nhc": np.inf, "gate_vopos": np.inf, "lever": np.zeros(3),
         "sigma_lateral": 0.3, "sigma_rot": 0.01, "sigma_dir": 0.05, "min_baseline": 0.5,
         "reopen_consistent_fixes": 3, "reopen_sigma": 3.0, "reopen_velocity_error": 2.0, "reopen_accel_error": 0.5}
    a["gnss_speed"] = np.full(ng, np.nan)
    p.update(EkfLearning(EkfConfig(learn_wheel_scale=False, learn_gyro_bias=False), WheelModelConfig()).cpp_params())
    return a, p


@case
def ekf_cpp() -> None:
    """C++ EKF (fusion/rt): predict/GNSS update in ns from C++, per Python call and batched, vs numpy and plain
    C++; KITTI 00 real-time factor cpp vs python; float's accuracy cost; heap allocations in the hot loop."""
    import shutil
    import subprocess

    from fusion.estimation import ekf_cpp as C
    from fusion.estimation.ekf import EkfSensorFusion

    why = C.unavailable_reason()
    if why:
        print(f"  skipped: {why}")
        return
    from fusion.rt import _ekf_rt

    cpp = {}
    if shutil.which("g++"):
        with tempfile.TemporaryDirectory() as tmp:
            exe = Path(tmp) / "bench_ekf_rt"
            subprocess.run(["g++", "-std=c++17", "-O2", "-I", str(ROOT / "fusion" / "rt"), str(ROOT / "scripts" /
                            "bench_ekf_rt.cpp"), "-o", str(exe)], check=True)
            for line in subprocess.run([str(exe)], check=True, capture_output=True, text=True).stdout.splitlines():
                k, v = line.split()
                cpp[k] = float(v)
            alloc = Path(tmp) / "alloc"
            subprocess.run(["g++", "-std=c++17", "-O2", "-I", str(ROOT / "fusion" / "rt"), str(ROOT / "tests" / "cpp" /
                            "ekf_alloc_count.cpp"), "-o", str(alloc)], check=True)
            allocs = subprocess.run([str(alloc)], check=True, capture_output=True, text=True).stdout.split("\n")
    else:
        print("  g++ not found: the C++ timing loop and the allocation count are skipped")
    # per Python call: the C++ filter through nanobind, the numpy filter, the straightforward numpy peer
    rng = np.random.default_rng(0)
    n = 5000
    w, f = rng.normal(0, 0.1, (n, 3)), rng.normal(0, 1, (n, 3)) + np.array([0, 0, -9.81])
    z = rng.normal(0, 1, (n, 2))
    x0, lever = np.array([0, 0, 0.3, 0.01, 0.02, 5, 3.0]), np.zeros(3)
    per_call = {}
    for name, cls in (("cpp", C.EkfSensorFusionCpp), ("numpy", EkfSensorFusion)):
        e = cls(1e-3, 1e-2)
        e.initialization(x0, np.ones(7))
        per_call[name + "_predict"] = best_of(lambda: [e.predict(w[k], f[k], 0.01) for k in range(n)], 3) / n
        per_call[name + "_gnss"] = best_of(lambda: [e.update_gnss(z[k], 1.0, lever, np.inf) for k in range(n)], 3) / n
    peer = _NumpyEkf(1e-3, 1e-2)
    peer.x = x0.copy()
    per_call["peer_predict"] = best_of(lambda: [peer.predict(w[k], f[k], 0.01) for k in range(n)], 3) / n
    per_call["peer_gnss"] = best_of(lambda: [peer.update(z[k], 1.0) for k in range(n)], 3) / n
    # batch: the runner over n IMU samples without events, and with a GNSS fix at every sample
    nb = 50000
    batch = {}
    for key, with_gnss in (("none", False), ("gnss", True)):
        a, p = _runner_arrays(nb, with_gnss)
        batch[key] = best_of(lambda: _ekf_rt.Runner(a, p, []).run(nb), 3) / (nb - 1)
    b_pred, b_gnss = batch["none"], batch["gnss"] - batch["none"]

    def row(label, c_key, py_key, b):
        c = f"{cpp[c_key]:8.0f}" if c_key in cpp else "       -"
        print(f"  {label:<14} C++ {c} ns | batch {b * 1e9:7.0f} ns | Python call: cpp {per_call['cpp_' + py_key] * 1e9:7.0f} ns,"
              f" numpy EKF {per_call['numpy_' + py_key] * 1e9:7.0f} ns, numpy peer {per_call['peer_' + py_key] * 1e9:7.0f} ns"
              f" | numpy EKF / C++ {per_call['numpy_' + py_key] * 1e9 / cpp.get(c_key, np.nan):6.0f}x")

    row("predict", "double_predict", "predict", b_pred)
    row("GNSS update", "double_gnss", "gnss", b_gnss)
    if cpp:
        print(f"  C++ detail [ns]: predict {cpp['double_predict']:.0f} (with the VO clone {cpp['double_predict_clone']:.0f}),"
              f" GNSS {cpp['double_gnss']:.0f} (lever arm {cpp['double_gnss_lever']:.0f}, with clone"
              f" {cpp['double_gnss_clone']:.0f}); float: predict {cpp['float_predict']:.0f}, GNSS {cpp['float_gnss']:.0f}")
        print(f"  plain C++ peer (dense, 2x2 inverse, short update, no Joseph/gate): predict {cpp['plain_predict']:.0f} ns,"
              f" GNSS {cpp['plain_gnss']:.0f} ns; ratio ours/plain: predict {cpp['double_predict'] / cpp['plain_predict']:.2f},"
              f" GNSS {cpp['double_gnss'] / cpp['plain_gnss']:.1f}")
        print(f"  heap allocations after initialisation (counting malloc/new): {allocs[0]}; {allocs[1]} (calls, allocations)")
    # the whole KITTI 00 run, in process
    from fusion.config import EkfBackend
    from fusion.estimation.ekf_runner import run_ekf
    from fusion.estimation.inputs import prepare_inputs

    with tempfile.TemporaryDirectory() as tmp:
        ds, cfg = _kitti(tmp)
        inp = prepare_inputs(ds, cfg)
        cfgs = {b: cfg.ekf.model_copy(update={"backend": EkfBackend(b)}) for b in ("python", "cpp")}
        walls = {}
        res = {}
        for name, backend, kw, rep in (("python", "python", {}, 2), ("cpp batch", "cpp", {}, 5),
                                       ("cpp stepwise", "cpp", {"batch": False}, 3),
                                       ("cpp float", "cpp", {"dtype": np.float32}, 3)):
            best = None
            for _ in range(rep):
                r = run_ekf(inp, cfgs[backend], **kw)
                if best is None or r.timing["wall_s"] < best.timing["wall_s"]:
                    best = r
            res[name], walls[name] = best, best.timing["wall_s"]
        span = res["python"].timing["data_s"]
        py = res["python"].timing["realtime_factor"]
        print(f"  KITTI 00 EKF ({span:.0f} s, {res['python'].timing['imu_steps']} IMU steps, best of 2-5):"
              + "".join(f" {k} {walls[k]:.3f} s ({res[k].timing['realtime_factor']:,.0f}x real time)," for k in walls))
        print(f"    ratio of real-time factors: cpp batch / python {res['cpp batch'].timing['realtime_factor'] / py:.1f}x,"
              f" cpp stepwise / python {res['cpp stepwise'].timing['realtime_factor'] / py:.1f}x")
        gt = ds.recording.ground_truth
        d, fl, pyt = (res[k].trajectories["ekf"] for k in ("cpp batch", "cpp float", "python"))
        diff = np.hypot(*(fl.p_ned[:, :2] - d.p_ned[:, :2]).T)
        print(f"    cpp double vs python: max |dp| {np.abs(d.p_ned - pyt.p_ned).max():.1e} m;"
              f" float vs double: horizontal max {diff.max() * 1e3:.2f} mm, RMS {np.sqrt(np.mean(diff ** 2)) * 1e3:.2f} mm,"
              f" yaw max {1e3 * np.degrees(np.abs(np.angle(np.exp(1j * (fl.doc_state[:, 2] - d.doc_state[:, 2])))).max()):.2f} mdeg")
        for k, tr in (("double", d), ("float", fl)):
            g = np.column_stack([np.interp(tr.t, gt.stamp_s, gt.ned_p_body[:, i]) for i in range(2)])
            e = np.hypot(*(tr.p_ned[:, :2] - g).T)
            print(f"    horizontal error to the ground truth (unaligned), {k}: RMS {np.sqrt(np.mean(e ** 2)):.3f} m,"
                  f" max {e.max():.3f} m")


@case
def estimators_kitti00() -> None:
    """Real-time factor and update latency on KITTI 00 (10 Hz keyframes): EKF, isam2, fixed-lag, online, batch;
    peer: a straightforward iSAM2 loop (default params, full calculateEstimate() every keyframe)."""
    from fusion.core.metrics import evaluate
    from fusion.estimation.inputs import Ablation
    from fusion.tools.pipeline import prepare, run_prepared

    with tempfile.TemporaryDirectory() as tmp:
        ds, cfg = _kitti(tmp)
        gt = ds.recording.ground_truth
        for dec in (1, 10):
            p = prepare(ds, cfg, Ablation(gnss_decimate=dec))
            print(f"  --gnss-decimate {dec}")
            for name in ("ekf", "isam2", "fixed-lag", "online", "batch"):
                r = run_prepared(p, name)
                t = r.timing
                figs = []
                for key, tr in r.trajectories.items():
                    m = evaluate(tr.t, tr.p_ned, tr.q_wxyz, gt.stamp_s, gt.ned_p_body, gt.ned_q_body, align="se3")
                    figs.append(f"{key} ATE {m['ate']['rmse']:.2f} m (h {m['ate']['horizontal']['rmse']:.2f})")
                lat = (f", update p50 {t['update_ms_p50']:.2f} / p99 {t['update_ms_p99']:.2f} ms"
                       if "update_ms_p50" in t else "")
                print(f"    {name:9s}: {t['wall_s']:6.2f} s wall, {t['realtime_factor']:6.0f}x real time{lat}; " + "; ".join(figs))
        _naive_isam2(ds, cfg)


def _naive_isam2(ds, cfg) -> None:
    """The loop of GTSAM's own IMUKittiExampleGPS style: CombinedImuFactor + GPSFactor, default ISAM2Params,
    keyframes at 10 Hz, full calculateEstimate() after every update; same inputs and initial state."""
    import gtsam
    from gtsam.symbol_shorthand import B, V, X

    from fusion.estimation.graph import imu_params
    from fusion.estimation.init import initial_state
    from fusion.estimation.inputs import prepare_inputs

    inp = prepare_inputs(ds, cfg)
    init = initial_state(inp)
    params = imu_params(inp.models, cfg.graph.integration_sigma)
    isam = gtsam.ISAM2(gtsam.ISAM2Params())
    g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
    pose = gtsam.Pose3(gtsam.Rot3(init.ned_R_body), init.p_ned)
    g.add(gtsam.PriorFactorPose3(X(0), pose, gtsam.noiseModel.Isotropic.Sigma(6, 0.5)))
    g.add(gtsam.PriorFactorVector(V(0), init.v_ned, gtsam.noiseModel.Isotropic.Sigma(3, 0.5)))
    g.add(gtsam.PriorFactorConstantBias(B(0), gtsam.imuBias.ConstantBias(), gtsam.noiseModel.Isotropic.Sigma(6, 0.1)))
    v.insert(X(0), pose), v.insert(V(0), init.v_ned), v.insert(B(0), gtsam.imuBias.ConstantBias())
    isam.update(g, v)
    imu, gnss = inp.imu, inp.gnss
    ks = np.flatnonzero(imu.stamp_s > init.t)
    k_gps = 0
    nav, bias = gtsam.NavState(pose, init.v_ned), gtsam.imuBias.ConstantBias()
    pim = gtsam.PreintegratedCombinedMeasurements(params, bias)
    kf, t_kf, times = 0, init.t, []
    wall0 = time.perf_counter()
    for j in ks:
        dt = imu.stamp_s[j] - imu.stamp_s[j - 1]
        pim.integrateMeasurement(imu.accel_mps2[j - 1], imu.gyro_radps[j - 1], dt)
        if imu.stamp_s[j] - t_kf < 0.1 - 1e-9:
            continue
        t0 = time.perf_counter()
        kf += 1
        g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
        g.add(gtsam.CombinedImuFactor(X(kf - 1), V(kf - 1), X(kf), V(kf), B(kf - 1), B(kf), pim))
        pred = pim.predict(nav, bias)
        v.insert(X(kf), pred.pose()), v.insert(V(kf), pred.velocity()), v.insert(B(kf), bias)
        while k_gps < len(gnss) and gnss.t[k_gps] <= imu.stamp_s[j]:
            if gnss.t[k_gps] > t_kf:
                g.add(gtsam.GPSFactor(X(kf), gnss.ned[k_gps], gtsam.noiseModel.Isotropic.Sigma(3, 1.5)))
            k_gps += 1
        try:
            isam.update(g, v)
            est = isam.calculateEstimate()
        except RuntimeError as exc:
            print(f"    naive iSAM2 loop: stopped at keyframe {kf} ({str(exc).split()[0]} ...), like GTSAM's example")
            break
        nav = gtsam.NavState(est.atPose3(X(kf)), est.atVector(V(kf)))
        bias = est.atConstantBias(B(kf))
        pim = gtsam.PreintegratedCombinedMeasurements(params, bias)
        t_kf = imu.stamp_s[j]
        times.append(time.perf_counter() - t0)
    wall = time.perf_counter() - wall0
    span = t_kf - init.t
    ms = np.array(times) * 1e3
    print(f"    naive loop: {kf} keyframes, {span:.0f} s of data in {wall:.2f} s ({span / wall:.0f}x real time), "
          f"update p50 {np.percentile(ms, 50):.2f} / p99 {np.percentile(ms, 99):.2f} ms")


@case
def fixed_lag_latency() -> None:
    """fixed-lag update latency against drive length (simulated urban-loop, 1 / 5 / 20 min): flat is the goal."""
    from fusion.config import Config
    from fusion.sim.config import load_scenario
    from fusion.sim.simulate import simulate
    from fusion.tools.pipeline import run_dataset

    cfg = Config()
    for minutes in (1, 5, 20):
        ds, _ = simulate(load_scenario("urban-loop", {"duration_s": 60.0 * minutes}), 0)
        for mode in ("fixed-lag", "isam2"):
            r = run_dataset(ds, mode, cfg)
            t = r.timing
            print(f"  {minutes:3d} min {mode:9s}: update p50 {t['update_ms_p50']:6.2f} ms, p99 {t['update_ms_p99']:7.2f} ms, "
                  f"{t['realtime_factor']:5.0f}x real time")


@case
def simulate_urban_loop() -> None:
    """Simulator: 60 s urban-loop at IMU 100 Hz, GNSS 10 Hz, wheel 50 Hz, camera 30 fps 640x480; goal <= 60 s, one core."""
    import cv2

    from fusion.sim.config import load_scenario
    from fusion.sim.simulate import simulate
    from fusion.tools.dataset import write_dataset

    cv2.setNumThreads(1)
    scen = load_scenario("urban-loop", {"duration_s": 60.0})
    with tempfile.TemporaryDirectory() as tmp:
        t = best_of(lambda: write_dataset(simulate(scen, 0)[0], Path(tmp) / "s", overwrite=True), 3)
        print(f"  without images: {t:.2f} s for 60 s of data ({60 / t:.0f}x real time)")
        cam = load_scenario("urban-loop", {"duration_s": 60.0, "camera": {"enabled": True}})
        t0 = time.perf_counter()
        write_dataset(simulate(cam, 0)[0], Path(tmp) / "c", overwrite=True)
        t = time.perf_counter() - t0
        n = len(list((Path(tmp) / "c" / "cam0").glob("*.png")))
    print(f"  with images: {t:.1f} s for 60 s of data, {n} frames, {1000 * t / n:.1f} ms/frame "
          f"(goal <= 60 s: {'met' if t <= 60 else 'missed'})")


@case
def calibration() -> None:
    """Camera calibration on OpenCV's 13 views vs plain OpenCV (goal within 2x, report included); Allan deviation
    of 1e6 x 6 samples vs a plain numpy OADEV (goal <= 1 s)."""
    import glob

    import cv2

    from calibration.allan import cluster_sizes, overlapping_adev
    from calibration.camera_calibration import board_object_points
    from fusion.tools.calibrate import calibrate_camera

    cv2.setNumThreads(1)
    files = sorted(glob.glob(str(ROOT.parent / "shared" / "data" / "opencv_chessboard" / "left*.jpg")))
    if files:
        def plain():
            obj, img = [], []
            for f in files:
                g = cv2.imread(f, 0)
                ok, c = cv2.findChessboardCorners(g, (9, 6))
                if ok:
                    img.append(cv2.cornerSubPix(g, c, (11, 11), (-1, -1), (3, 30, 1e-3)))
                    obj.append(board_object_points((9, 6), 0.025))
            return cv2.calibrateCamera(obj, img, (640, 480), None, None)

        with tempfile.TemporaryDirectory() as tmp:
            t_ours = best_of(lambda: calibrate_camera(str(Path(files[0]).parent / "left*.jpg"), (9, 6), 0.025,
                                                      Path(tmp) / "c.yml"), 3)
        t_cv = best_of(plain, 3)
        print(f"  camera: ours {t_ours:.3f} s (with YAML + HTML report), plain OpenCV {t_cv:.3f} s, "
              f"ratio {t_ours / t_cv:.2f}x (goal <= 2x)")
    else:
        print("  camera: ../shared/data/opencv_chessboard not present, skipped")
    rng = np.random.default_rng(0)
    x = rng.standard_normal((1_000_000, 6))

    def numpy_oadev():  # the textbook version: per tau, theta differences on fresh arrays, one axis at a time
        out = []
        for k in range(6):
            theta = np.concatenate([[0.0], np.cumsum(x[:, k])]) * 0.01
            for m in cluster_sizes(len(x)):
                d = theta[2 * m:] - 2 * theta[m:-m] + theta[:-2 * m]
                out.append(np.sqrt(np.mean(d**2) / (2 * (m * 0.01) ** 2)))
        return out

    t_ours = best_of(lambda: overlapping_adev(x, 100.0), 3)
    t_np = best_of(numpy_oadev, 3)
    print(f"  Allan deviation 1e6 x 6: ours {t_ours:.2f} s, plain numpy {t_np:.2f} s, ratio {t_ours / t_np:.2f}x "
          f"(goal <= 1 s: {'met' if t_ours <= 1 else 'missed'})")


def _textbook_vo(images, K, gt_p, method=None, fb_px=None, criteria=(30, 0.01)):
    """The textbook recipe: FAST + KLT frame to frame, findEssentialMat (RANSAC 0.999, 1 px) + recoverPose,
    re-detect under 2000 tracks, each step's length taken from the ground truth. ``method``, ``fb_px`` (a
    forward-backward check) and ``criteria`` (KLT iterations, epsilon) give its variants. Returns the camera
    positions and orientations (world = the first camera frame)."""
    import cv2

    method = cv2.RANSAC if method is None else method
    lk = dict(winSize=(21, 21), maxLevel=3, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, *criteria))
    fast = cv2.FastFeatureDetector_create(threshold=25, nonmaxSuppression=True)
    R, p = np.eye(3), np.zeros(3)
    poses, rots = [p.copy()], [R.copy()]
    prev = images[0]
    pts = np.array([k.pt for k in fast.detect(prev)], np.float32).reshape(-1, 1, 2)
    for i in range(1, len(images)):
        img = images[i]
        nxt, st, _ = cv2.calcOpticalFlowPyrLK(prev, img, pts, None, **lk)
        good = st.ravel() == 1
        if fb_px is not None:
            back, st2, _ = cv2.calcOpticalFlowPyrLK(img, prev, nxt, None, **lk)
            good &= (st2.ravel() == 1) & (np.linalg.norm((back - pts).reshape(-1, 2), axis=1) < fb_px)
        a, b = pts[good].reshape(-1, 2), nxt[good].reshape(-1, 2)
        E, mask = cv2.findEssentialMat(b, a, K, method, 0.999, 1.0)
        _, Rr, tr, _ = cv2.recoverPose(E, b, a, K, mask=mask)
        scale = np.linalg.norm(gt_p[i] - gt_p[i - 1])
        p = p + scale * (R @ tr.ravel())
        R = R @ Rr
        poses.append(p.copy())
        rots.append(R.copy())
        if len(b) < 2000:
            b = np.array([k.pt for k in fast.detect(img)], np.float32)
        pts, prev = b.reshape(-1, 1, 2), img
    return np.array(poses), np.array(rots)


def _vo_figures(t, p_body, q_body, gt) -> str:
    """A VO trajectory against the truth. Its world is its first camera frame, which the camera's mounting and
    calibration tilt against the truth's frame, so the Sim(3) alignment fits the full rotation (as evo does,
    whose figure is computed alongside as a check). On a straight path that rotation's roll about the path is
    loosely determined, so also: the step-to-step error of the step lengths' ratio and the net scale drift
    (first 10 steps against the last 10), the RMS error of the step directions after the alignment (the precision of
    the direction estimates), and the yaw-only Sim(3) that a level estimate on this straight path would get
    (it cannot remove a constant tilt of the VO's frame against the truth's)."""
    from evo.core import metrics as em
    from evo.core.trajectory import PoseTrajectory3D

    from fusion.core.metrics import Align, evaluate

    full = evaluate(t, p_body, q_body, gt.stamp_s, gt.ned_p_body, gt.ned_q_body, align=Align.SIM3, level=False)
    yaw = evaluate(t, p_body, q_body, gt.stamp_s, gt.ned_p_body, gt.ned_q_body, align=Align.SIM3)
    j = np.searchsorted(gt.stamp_s, t)
    ref = PoseTrajectory3D(positions_xyz=gt.ned_p_body[j], orientations_quat_wxyz=gt.ned_q_body[j], timestamps=t)
    est = PoseTrajectory3D(positions_xyz=p_body, orientations_quat_wxyz=q_body, timestamps=t)
    est.align(ref, correct_scale=True)
    ape = em.APE(em.PoseRelation.translation_part)
    ape.process_data((ref, est))
    Rs = np.array(full["alignment"]["R"])
    steps = np.diff(full["alignment"]["scale"] * p_body @ Rs.T, axis=0)
    truth = np.diff(gt.ned_p_body[j], axis=0)
    cosang = np.einsum("ij,ij->i", steps, truth) / np.linalg.norm(steps, axis=1) / np.linalg.norm(truth, axis=1)
    step_dir = np.degrees(np.sqrt(np.mean(np.arccos(np.clip(cosang, -1, 1)) ** 2)))
    lr = np.log(np.linalg.norm(np.diff(p_body, axis=0), axis=1) / np.linalg.norm(truth, axis=1))
    return (f"Sim(3) ATE {full['ate']['rmse']:.3f} m (evo {ape.get_statistic(em.StatisticsType.rmse):.3f}), "
            f"step-length ratio error {100 * np.std(np.diff(lr)):.2f} % (sd), net scale drift "
            f"{100 * (np.median(lr[-10:]) - np.median(lr[:10])):+.1f} %, "
            f"step direction {step_dir:.2f} deg RMS, rotation from the start "
            f"{full['rotation_from_start_deg']['rmse']:.2f} deg RMS; yaw-only Sim(3) {yaw['ate']['rmse']:.3f} m")


@case
def vo_kitti06() -> None:
    """Mono VO on the real KITTI 06 clip (51 frames, 1226x370), one core: ms/frame per stage and Sim(3) ATE, both
    backends and the ORB matcher, side by side with the textbook recipe (which takes its scale from the truth)."""
    import cv2

    from calibration.camera_model import read_camera_yaml
    from fusion.core.frames import FRD_R_CAMOPT, rot_to_quat_wxyz
    from fusion.tools.dataset import read_dataset, write_dataset
    from fusion.tools.readers import kitti_odometry
    from fusion.tools.vo_run import body_R_cam, body_trajectory, run_vo
    from vo.config import VoConfig
    from vo.odometry import MonoVO

    cv2.setNumThreads(1)
    src = _shared() / "kitti06_clip"
    if not src.is_dir():
        print("  ../shared/data/kitti06_clip not present, skipped")
        return
    with tempfile.TemporaryDirectory() as tmp:
        write_dataset(kitti_odometry.convert(src), Path(tmp) / "k")
        ds = read_dataset(Path(tmp) / "k")
        gt = ds.recording.ground_truth
        cam = ds.recording.streams["cam0"]
        images = [cv2.imread(str(ds.root / r), cv2.IMREAD_GRAYSCALE) for r in cam.image_path]
        cam_model = read_camera_yaml(ds.root / "cam0_calibration.yaml")
        K = cam_model.K
        idx = np.searchsorted(gt.stamp_s, cam.stamp_s)

        def body(P, R):  # camera poses in the first camera's frame -> body poses in the first body frame
            return P @ FRD_R_CAMOPT.T, rot_to_quat_wxyz(FRD_R_CAMOPT @ R @ FRD_R_CAMOPT.T)

        t0 = time.perf_counter()
        tb = _textbook_vo(images, K, gt.ned_p_body[idx])
        t_tb = (time.perf_counter() - t0) / len(images)
        print(f"  textbook (truth scale): {1000 * t_tb:.1f} ms/frame (images in memory); "
              + _vo_figures(cam.stamp_s, *body(*tb), gt))
        for label, kw in (("+ forward-backward check 1 px", {"fb_px": 1.0}), ("MAGSAC instead of RANSAC",
                          {"method": cv2.USAC_MAGSAC}), ("KLT criteria (20, 0.03)", {"criteria": (20, 0.03)})):
            tv = _textbook_vo(images, K, gt.ned_p_body[idx], **kw)
            print(f"    textbook variant, {label} (truth scale): " + _vo_figures(cam.stamp_s, *body(*tv), gt))
        for name, kw in (("ours klt + opencv", {}), ("ours klt + pycolmap", {"backend": "pycolmap"}),
                         ("ours orb + opencv", {"matcher": "orb"})):
            def once():
                vo = MonoVO(cam_model, VoConfig(**kw))
                for i, im in enumerate(images):
                    vo.process(float(cam.stamp_s[i]), im)
                return vo

            el = best_of(once, 3) / len(images)  # images in memory, like the textbook's figure
            t0 = time.perf_counter()
            res, sensor = run_vo(ds, VoConfig(**kw))  # through the files: PNG decoding included
            el_read = (time.perf_counter() - t0) / len(images)
            tb, pb, Rb = body_trajectory(res, body_R_cam(sensor))
            q = res.quality
            st = {k: np.mean([getattr(x, k) for x in q]) for k in ("ms_track", "ms_geometry", "ms_detect")}
            print(f"  {name}: {1000 * el:.1f} ms/frame, images in memory ({1 / el:.0f} fps; track {st['ms_track']:.1f}, "
                  f"geometry {st['ms_geometry']:.1f}, detect {st['ms_detect']:.1f}), ratio {el / t_tb:.2f}x textbook; "
                  f"{1000 * el_read:.1f} ms/frame reading the PNGs")
            print("    own scale: " + _vo_figures(tb, pb, rot_to_quat_wxyz(Rb), gt))
        # one figure is one draw of the scale's random walk: the spread over neighbouring settings
        from fusion.core.metrics import Align, evaluate

        ates = []
        for kw in ({"max_features": 200}, {"max_features": 500}, {"max_features": 1000}, {"detector": "fast"},
                   {"klt_window": 15}, {"fb_threshold_px": 0.5}, {"ransac_threshold_px": 0.5},
                   {"ransac_threshold_px": 2.0}, {"min_triangulation_deg": 1.0}, {"min_triangulation_deg": 4.0},
                   {"grid": (12, 4)}, {"refine_pose": True}, {"keyframe_parallax_px": 20.0}):
            res, sensor = run_vo(ds, VoConfig(**kw))
            tb, pb, Rb = body_trajectory(res, body_R_cam(sensor))
            m = evaluate(tb, pb, rot_to_quat_wxyz(Rb), gt.stamp_s, gt.ned_p_body, gt.ned_q_body, align=Align.SIM3,
                         level=False)
            ates.append(m["ate"]["rmse"])
        print(f"  ours klt + opencv, 13 neighbouring settings (features 200-1000, FAST, KLT window 15, fb 0.5 px, "
              f"RANSAC 0.5/2 px, triangulation 1/4 deg, grid 12x4, refinement, keyframe flow 20 px): Sim(3) ATE "
              f"min {min(ates):.3f}, median {np.median(ates):.3f}, max {max(ates):.3f} m (own scale)")


def _ate_line(name, result, gt, align="se3") -> str:
    from fusion.core.metrics import evaluate

    parts = []
    for key, tr in result.trajectories.items():
        m = evaluate(tr.t, tr.p_ned, tr.q_wxyz, gt.stamp_s, gt.ned_p_body, gt.ned_q_body, align=align)
        parts.append(f"{key} {m['ate']['rmse']:.3f} m (h {m['ate']['horizontal']['rmse']:.3f}, {m['align']})")
    return f"    {name:9s}: " + "; ".join(parts) + f"; {result.timing['wall_s']:.1f} s wall"


@case
def accuracy() -> None:
    """Accuracy figures of docs/accuracy.md not in estimators_kitti00: simulated 10-min urban loop, tunnel
    drift with/without (synthetic) VO, comma2k19 and the planetary rover (when ../shared/data is present)."""
    from fusion.config import Config, load_config
    from fusion.estimation.inputs import Ablation
    from fusion.sim.config import load_scenario
    from fusion.sim.simulate import simulate
    from fusion.sim.vo import synthetic_vo
    from fusion.tools.pipeline import run_dataset

    cfg = Config()
    ds, _ = simulate(load_scenario("urban-loop"), 1)
    print("  simulated urban-loop, 600 s, seed 1, no wheel speed")
    for name in ("ekf", "isam2", "batch"):
        print(_ate_line(name, run_dataset(ds, name, cfg, ablation=Ablation(no_wheel=True)), ds.recording.ground_truth))

    ds, m = simulate(load_scenario("tunnel", {"wheel": {"enabled": False}}), 0)
    gt = ds.recording.ground_truth
    vo = tuple(synthetic_vo(gt, 10.0, 0.1, 2.0, np.random.default_rng(0)))
    driven = float(np.diff(np.interp([60.0, 120.0], m.t, m.distance))[0])
    for label, v in (("without VO", ()), ("with VO", vo)):
        for name in ("ekf", "isam2"):
            r = run_dataset(ds, name, cfg, vo=v)
            tr = r.trajectories["ekf" if name == "ekf" else "filtered"]
            k = np.searchsorted(tr.t, 119.9)
            e = np.linalg.norm(tr.p_ned[k, :2] - gt.ned_p_body[np.searchsorted(gt.stamp_s, tr.t[k]), :2])
            print(f"  tunnel 60 s outage ({driven:.0f} m), {label:10s} {name:5s} filtered drift {e:6.2f} m = "
                  f"{100 * e / driven:.2f} %")

    shared = Path(os.environ.get("FUSION_SHARED_DATA", ROOT.parent / "shared" / "data"))
    from fusion.tools import convert as conv
    from fusion.tools.dataset import read_dataset, write_dataset

    for fmt, src, config in (("comma2k19", "comma2k19_example1", None),
                             ("planetary-rover", "planetary_rover", ROOT / "data" / "configs" / "planetary-rover.yaml")):
        if not (shared / src).exists():
            print(f"  {fmt}: {shared / src} absent, skipped")
            continue
        with tempfile.TemporaryDirectory() as tmp:  # through the files, as `fusion convert` + `fusion run`
            ds = read_dataset(write_dataset(conv.convert(fmt, str(shared / src))[0], Path(tmp) / "ds"))
        c = load_config(config)
        print(f"  {fmt}")
        for name in ("ekf", "isam2"):
            print(_ate_line(name, run_dataset(ds, name, c), ds.recording.ground_truth))
        if fmt == "planetary-rover":  # what the two corrections do, EKF: VO positions as fixes, no VO, raw clocks
            _rover_ablation(ds, c)


def _rover_ablation(ds, c) -> None:
    from dataclasses import replace

    from fusion.estimation.inputs import Ablation
    from fusion.tools.compare import run_comparison
    from fusion.tools.pipeline import prepare

    fixes = c.model_copy(update={"sensors": c.sensors.model_copy(update={
        "vo_position": c.sensors.vo_position.model_copy(update={"mode": "absolute"})})})
    offsets = {s.id: s.clock_offset_s for s in ds.meta.sensors}
    raw = replace(ds, recording=replace(ds.recording, streams={
        k: v.shifted(-offsets.get(k, 0.0)) for k, v in ds.recording.streams.items()}))
    for label, d, cfg, abl in (("VO displacements (default)", ds, c, Ablation()),
                               ("VO positions as fixes", ds, fixes, Ablation()),
                               ("no VO", ds, c, Ablation(no_vo=True)),
                               ("raw clocks, VO positions as fixes (before)", raw, fixes, Ablation())):
        m = run_comparison(prepare(d, cfg, abl), ["ekf"], []).metrics["ekf"]  # as fusion compare
        print(f"    ekf, {label:42s}: horizontal {m['ate']['horizontal']['rmse']:.2f} m, rotation "
              f"{m['ate']['rotation_deg']['rmse']:.1f} deg, NEES {m['consistency']['position_horizontal']['mean']:.1f}")


@case
def tunnel_rendered_vo() -> None:
    """Tunnel (60 s GNSS outage) with rendered 10 fps images and the real VO: filtered drift at the end of the
    outage, EKF and isam2, with and without VO (wheel speed off). About 2 minutes."""
    from fusion.config import Config
    from fusion.estimation.inputs import Ablation
    from fusion.sim.config import load_scenario
    from fusion.sim.simulate import simulate
    from fusion.tools.dataset import read_dataset, write_dataset
    from fusion.tools.pipeline import run_dataset
    from fusion.tools.vo_run import run_vo

    cfg = Config()
    scen = load_scenario("tunnel", {"camera": {"enabled": True, "rate_hz": 10.0}})
    with tempfile.TemporaryDirectory() as tmp:
        ds = read_dataset(write_dataset(simulate(scen, 1)[0], Path(tmp) / "t"))
        t0 = time.perf_counter()
        res, cam = run_vo(ds, cfg.vo)
        print(f"  VO: {len(res.quality)} frames in {time.perf_counter() - t0:.1f} s, {len(res.measurements)} measurements")
        gt = ds.recording.ground_truth
        d = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(gt.ned_p_body, axis=0), axis=1))])
        driven = float(np.interp(120.0, gt.stamp_s, d) - np.interp(60.0, gt.stamp_s, d))
        for label, v in (("without VO", ()), ("with VO", tuple(res.measurements))):
            for name in ("ekf", "isam2"):
                r = run_dataset(ds, name, cfg, ablation=Ablation(no_wheel=True), vo=v)
                tr = r.trajectories["ekf" if name == "ekf" else "filtered"]
                k = np.searchsorted(tr.t, 119.9)
                e = np.linalg.norm(tr.p_ned[k, :2] - gt.ned_p_body[np.searchsorted(gt.stamp_s, tr.t[k]), :2])
                print(f"  tunnel ({driven:.0f} m in the outage), {label:10s} {name:5s} filtered drift {e:6.2f} m = "
                      f"{100 * e / driven:.2f} %")


def _shared() -> Path:
    return Path(os.environ.get("FUSION_SHARED_DATA", ROOT.parent / "shared" / "data"))


@case
def render_checks() -> None:
    """Renderer geometry: chessboard views rendered through the distorted camera, corners found by OpenCV
    against the true projections, and OpenCV's calibrateCamera on them against the true intrinsics."""
    import cv2

    from fusion.sim.camera import board_points, camera_model, render_chessboards
    from fusion.sim.config import CameraSimConfig, ChessboardCaptureConfig

    cfg, board = CameraSimConfig(), ChessboardCaptureConfig()
    views = render_chessboards(cfg, board, np.random.default_rng(1))
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-4)
    img = [cv2.cornerSubPix(v.image, cv2.findChessboardCorners(v.image, board.inner_corners)[1], (5, 5), (-1, -1), crit)
           for v in views]
    err = np.concatenate([np.linalg.norm(c.reshape(-1, 2) - v.corners_px, axis=1) for c, v in zip(img, views)])
    rms, K, _, _, _ = cv2.calibrateCamera([board_points(board).astype(np.float32)] * len(views), img,
                                          (cfg.width, cfg.height), None, None)
    true = camera_model(cfg).K
    worst = max(abs(K[i, j] / true[i, j] - 1) for i, j in ((0, 0), (1, 1), (0, 2), (1, 2)))
    print(f"  corners vs true projection over {len(views)} views: max {err.max():.3f} px, mean {err.mean():.3f} px; "
          f"OpenCV calibrateCamera: worst intrinsic error {100 * worst:.3f} %, RMS {rms:.3f} px")


@case
def calibration_accuracy() -> None:
    """Calibration against truth: simulated 4-heading biases and floor tilt, Allan read-offs on synthetic noise
    (1e6 samples, 3 seeds x 3 axes), the ADIS16405 gyro, OpenCV's chessboard sample with both refinement windows."""
    import glob

    import cv2

    from calibration.allan import fit_noise, overlapping_adev
    from calibration.camera_calibration import calibrate, detect_corners
    from calibration.imu_bias import log_stats, static_bias
    from fusion.sim.captures import static_imu_logs
    from fusion.sim.config import load_scenario

    scen = load_scenario("urban-loop")
    logs = {x.name: x for x in static_imu_logs(scen, np.random.default_rng(0))}
    names = [f"heading_{h:03d}" for h in (0, 90, 180, 270)]
    est = static_bias([log_stats(n, logs[n].t, logs[n].accel, logs[n].gyro, logs[n].temperature_c) for n in names])
    true_a = np.mean([logs[n].accel_bias.mean(0) for n in names], axis=0)
    print(f"  4-heading accel bias error {np.abs(est.accel - true_a).max():.2e} m/s^2 (sd {est.accel_se.max():.1e}), "
          f"floor tilt {est.tilt_deg.mean():.3f} deg (true {np.hypot(*scen.static_imu.floor_tilt_deg):.3f})")
    N, K = np.array([1e-3, 2e-3, 1.7e-4]), np.array([1.5e-3, 3e-3, 2e-4])
    wn = wk = 0.0
    for seed in range(3):
        rng = np.random.default_rng(seed)
        x = rng.standard_normal((1_000_000, 3)) * N * 10 + np.cumsum(rng.standard_normal((1_000_000, 3)) * K / 10, 0)
        tau, adev = overlapping_adev(x, 100.0)
        for k in range(3):
            f = fit_noise(tau, adev[:, k])
            wn, wk = max(wn, abs(f.white / N[k] - 1)), max(wk, abs(f.random_walk / K[k] - 1))
    print(f"  Allan on synthetic white noise + random walk: worst error N {100 * wn:.1f} %, K {100 * wk:.1f} %")
    rda = _shared() / "imu_static_adis16405" / "adis_16405_imu1.rda"
    if rda.is_file():
        from fusion.tools.readers.imu_rda import convert

        imu = convert(rda).recording.streams["imu0"]
        tau, adev = overlapping_adev(imu.gyro_radps, 100.0)
        fits = [fit_noise(tau, adev[:, k]) for k in range(3)]
        print("  ADIS16405 gyro: N " + ", ".join(f"{np.degrees(f.white):.4f}" for f in fits) + " deg/s/sqrt(Hz); "
              "bias instability " + ", ".join(f"{np.degrees(f.bias_instability):.4f}" for f in fits) + " deg/s")
    files = sorted(glob.glob(str(_shared() / "opencv_chessboard" / "left*.jpg")))
    if files:
        for label, win in (("OpenCV's 11 px window", 11), ("adaptive window (default)", None)):
            dets = [detect_corners(f, cv2.imread(f, 0), (9, 6), win) for f in files]
            r = calibrate(dets, (9, 6), 0.025, (640, 480))
            c = r.camera
            print(f"  OpenCV sample, {label}: fx {c.fx:.2f} fy {c.fy:.2f} cx {c.cx:.2f} cy {c.cy:.2f} RMS {r.rms_px:.3f} px "
                  f"(reference file fx 535.92: {100 * (c.fx / 535.92 - 1):+.2f} %)")


@case
def vo_accuracy() -> None:
    """VO against exact truth on a rendered 20 s urban drive (15 fps): rotation and direction error per
    keyframe, Sim(3) ATE, standstill detection; and EuRoC V1_01 micro (a drone at rest)."""
    from fusion.core.alignment import umeyama
    from fusion.core.frames import quat_wxyz_to_rot, rotation_angle
    from fusion.sim.config import load_scenario
    from fusion.sim.simulate import simulate
    from fusion.tools.dataset import read_dataset, write_dataset
    from fusion.tools.tum import read_tum
    from fusion.tools.vo_run import body_R_cam, run_vo
    from vo.config import VoConfig

    scen = load_scenario("urban-loop", {"duration_s": 20.0, "camera": {"enabled": True, "rate_hz": 15.0}})
    with tempfile.TemporaryDirectory() as tmp:
        ds = read_dataset(write_dataset(simulate(scen, seed=11)[0], Path(tmp) / "s"))
        res, _ = run_vo(ds, VoConfig())
        t, p, q = read_tum(Path(tmp) / "s" / "ground_truth_cam0.tum")
    R = quat_wxyz_to_rot(q)
    rot, dirs = [], []
    for m in res.measurements:
        if m.status != "ok":
            continue
        i, j = np.searchsorted(t, [m.stamp_from_s, m.stamp_s])
        rot.append(np.degrees(rotation_angle((R[i].T @ R[j]).T @ quat_wxyz_to_rot(np.asarray(m.c0_q_c1)))))
        tt = R[i].T @ (p[j] - p[i])
        u = np.asarray(m.c0_t_c1)
        dirs.append(np.degrees(np.arccos(np.clip(u @ tt / np.linalg.norm(u) / np.linalg.norm(tt), -1, 1))))
    P = np.array(res.poses_p)
    G = p[np.searchsorted(t, res.poses_t)]
    ate = np.sqrt(np.mean(np.sum((umeyama(P, G, with_scale=True).apply(P) - G) ** 2, 1)))
    still = [x.status for x in res.quality if x.keyframe and 0.5 < x.t < 4.5]
    print(f"  rendered drive: {len(rot)} keyframes, rotation error p95 {np.percentile(rot, 95):.3f} deg, direction "
          f"error p95 {np.percentile(dirs, 95):.2f} deg, Sim(3) ATE {ate:.3f} m over "
          f"{np.linalg.norm(np.diff(G, axis=0), axis=1).sum():.0f} m; first 5 s: {still.count('standstill')} of "
          f"{len(still)} keyframes standstill")
    # the scale over a 40 s loop with three turns: rendered images (KLT), then ideal tracks of the same drive
    from fusion.sim.tracks import ideal_vo

    def scale_figures(P, G):
        half = len(P) // 2
        s1, s2 = (umeyama(P[sl], G[sl], with_scale=True).scale for sl in (slice(0, half), slice(half, None)))
        ate = np.sqrt(np.mean(np.sum((umeyama(P, G, with_scale=True).apply(P) - G) ** 2, 1)))
        return (f"Sim(3) ATE {ate:.2f} m over {np.linalg.norm(np.diff(G, axis=0), axis=1).sum():.0f} m; fitted scale, "
                f"second half / first half {s2 / s1:.3f}")

    scen = load_scenario("urban-loop", {"duration_s": 40.0, "camera": {"enabled": True, "rate_hz": 15.0}})
    tracks: dict[int, list] = {}

    def keep_tracks(i, img, q, vo):
        for k, uv in zip(vo.klt.tracks.ids, vo.klt.tracks.pts):
            tracks.setdefault(int(k), []).append((i, uv.astype(float)))

    with tempfile.TemporaryDirectory() as tmp:
        ds = read_dataset(write_dataset(simulate(scen, seed=11)[0], Path(tmp) / "s"))
        res, _ = run_vo(ds, VoConfig(), on_frame=keep_tracks)
        t, p, q = read_tum(Path(tmp) / "s" / "ground_truth_cam0.tum")
        from calibration.camera_model import read_camera_yaml

        cam = read_camera_yaml(Path(tmp) / "s" / "cam0_calibration.yaml")
    print("  rendered 40 s loop, KLT on the images: " + scale_figures(np.array(res.poses_p), p[np.searchsorted(t, res.poses_t)]))
    # how noisy the KLT tracks are: each track of 12+ frames triangulated with the true poses (linear, all its
    # frames), the RMS reprojection residual of its observations
    from vo.geometry import undistort_px

    j = np.searchsorted(t, ds.recording.streams["cam0"].stamp_s)
    Rw = quat_wxyz_to_rot(q[j])
    proj = [cam.K @ np.hstack([R.T, (-R.T @ c)[:, None]]) for R, c in zip(Rw, p[j])]
    resid = []
    for ob in tracks.values():
        if len(ob) < 12:
            continue
        ks = [o[0] for o in ob]
        uv = undistort_px(np.array([o[1] for o in ob]), cam)
        A = np.vstack([np.vstack([u[0] * proj[k][2] - proj[k][0], u[1] * proj[k][2] - proj[k][1]]) for k, u in zip(ks, uv)])
        X = np.linalg.svd(A)[2][-1]
        X = np.append(X[:3] / X[3], 1.0)
        h = np.array([proj[k] @ X for k in ks])
        resid.append(np.sqrt(np.mean(np.sum((h[:, :2] / h[:, 2:] - uv) ** 2, 1))))
    print(f"    its KLT tracks (12+ frames, {len(resid)}) against the true poses: RMS reprojection residual, median "
          f"{np.median(resid):.2f} px, mean {np.mean(resid):.2f} px")
    for noise in (0.0, 0.3, 1.0):
        res, poses = ideal_vo(scen, VoConfig(), noise, seed=0)
        P = np.array(res.poses_p)
        G = poses.world_p_cam[np.searchsorted(poses.t, np.array(res.poses_t) - 1e-9)]
        print(f"  same drive, ideal tracks with {noise} px noise: " + scale_figures(P, G))
    src = _shared() / "euroc_v1_01_micro"
    if src.is_dir():
        from fusion.tools.readers import euroc

        with tempfile.TemporaryDirectory() as tmp:
            ds = read_dataset(write_dataset(euroc.convert(src), Path(tmp) / "e"))
            res, sensor = run_vo(ds, VoConfig())
        gt = ds.recording.ground_truth
        i0, i1 = np.searchsorted(gt.stamp_s, [res.poses_t[0], res.poses_t[-1]])
        Rg = quat_wxyz_to_rot(gt.ned_q_body[[i0, i1]])
        b = body_R_cam(sensor)
        err = np.degrees(rotation_angle((Rg[0].T @ Rg[1]).T @ (b @ res.poses_R[0].T @ res.poses_R[-1] @ b.T)))
        kf = [x.status for x in res.quality if x.keyframe and x.status != "first"]
        print(f"  EuRoC micro: {kf.count('standstill')} of {len(kf)} keyframes standstill, net rotation error {err:.3f} deg")


@case
def wheel_scale() -> None:
    """Wheel speed with a scale error: the graph's estimated scale (3 % error) and accuracy with/without wheel;
    the EKF's position NEES with a 1 % error, naive (50 Hz, no scale in the sigma) and as configured (2 Hz)."""
    from fusion.config import Config
    from fusion.core.metrics import nees
    from fusion.estimation.inputs import Ablation
    from fusion.tools.pipeline import run_dataset
    from fusion.sim.config import load_scenario
    from fusion.sim.simulate import simulate

    cfg = Config()
    ds, _ = simulate(load_scenario("urban-loop", {"duration_s": 180.0, "wheel": {"scale_error": 0.03}}), 5)
    gt = ds.recording.ground_truth

    def h_err(tr):
        j = np.searchsorted(gt.stamp_s, tr.t)
        e = np.column_stack([tr.p_ned[:, 1] - gt.ned_p_body[j, 1], tr.p_ned[:, 0] - gt.ned_p_body[j, 0]])
        return e, float(np.sqrt(np.mean(np.sum(e**2, 1))))

    r = run_dataset(ds, "isam2", cfg)
    note = next(n for n in r.notes if n.startswith("wheel-speed scale estimated"))
    r_nw = run_dataset(ds, "isam2", cfg, ablation=Ablation(no_wheel=True))
    print(f"  graph, 3 % scale error: {note.split(' (')[0]} (true {1 / 1.03:.4f}); smoothed horizontal error "
          f"{h_err(r.trajectories['smoothed'])[1]:.3f} m with wheel, {h_err(r_nw.trajectories['smoothed'])[1]:.3f} m without")
    ds, _ = simulate(load_scenario("urban-loop", {"duration_s": 180.0, "wheel": {"scale_error": 0.01}}), 2)
    gt = ds.recording.ground_truth
    naive = cfg.model_copy(update={
        "ekf": cfg.ekf.model_copy(update={"wheel_rate_hz": 1000.0}),
        "sensors": cfg.sensors.model_copy(update={"wheel": cfg.sensors.wheel.model_copy(update={"scale_sigma": 0.0})})})
    for label, c, ab in (("naive", naive, Ablation()), ("as configured", cfg, Ablation()),
                         ("without wheel", cfg, Ablation(no_wheel=True))):
        tr = run_dataset(ds, "ekf", c, ablation=ab).trajectories["ekf"]
        e, rmse = h_err(tr)
        print(f"  EKF, 1 % scale error, {label:13s}: horizontal error {rmse:.3f} m, mean NEES "
              f"{float(nees(e, tr.doc_cov[:, :2, :2]).mean()):.2f}")


@case
def compare_real() -> None:
    """`fusion compare` on every real dataset with ground truth (KITTI 00 every fix and 1 in 10, default and
    oracle config, EKF and iSAM2; comma2k19, the rover): the tables of docs/accuracy.md. About an hour on the
    loaded 2-core machine (the default config's graph is slow on KITTI 00: its metadata IMU noise is far too
    small for the data)."""
    import json
    import subprocess

    def fusion(*args):
        subprocess.run([sys.executable, "-m", "fusion.cli", *map(str, args)], check=True, cwd=ROOT,
                       stdout=subprocess.DEVNULL)

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        oracle = ["--config", ORACLE_KITTI00]  # the upper-bound rows only (tuned on this truth)
        two = ["--estimators", "ekf,isam2"]  # the default config's graph is slow on KITTI 00
        runs = [("KITTI 00, every fix, default config", "k00", two),
                ("KITTI 00, 1 fix in 10, default config", "k00", [*two, "--gnss-decimate", "10"]),
                ("KITTI 00, every fix, ORACLE config (upper bound)", "k00", [*two, *oracle]),
                ("KITTI 00, 1 fix in 10, ORACLE config (upper bound)", "k00", [*two, *oracle, "--gnss-decimate", "10"])]
        fusion("convert", "kitti-gtsam", "default", tmp / "k00", "--ground-truth", ROOT / "data" / "kitti00_groundtruth")
        for fmt, src, name, extra in (("comma2k19", "comma2k19_example1", "comma", ["--align", "posyaw"]),
                                      ("planetary-rover", "planetary_rover", "rover",
                                       ["--config", ROOT / "data" / "configs" / "planetary-rover.yaml"])):
            if (_shared() / src).exists():
                fusion("convert", fmt, _shared() / src, tmp / name)
                runs.append((name, name, extra))
        for k, (title, ds, extra) in enumerate(runs):
            out = tmp / f"c{k}"
            fusion("compare", tmp / ds, "--out", out, *extra)
            print(f"  {title}:")
            for name, m in json.loads((out / "metrics.json").read_text()).items():
                if name == "summary":
                    continue
                c = m.get("consistency", {}).get("position_horizontal", {})
                print(f"    {name:20s} ATE {m['ate']['rmse']:6.2f} ({m['ate']['horizontal']['rmse']:.2f}) m, rotation "
                      f"{m['ate']['rotation_deg']['rmse']:5.2f} deg, t_rel {m['t_rel_percent']:.2f} %, NEES "
                      f"{c.get('mean', float('nan')):.2f}, above bound {c.get('share_above_bound', float('nan')):.2f}")


@case
def rosbag_convert() -> None:
    """ROS bag conversion speed (messages/s), beside rosbags' bare iteration + deserialisation; GNSS-free drift."""
    sys.path.insert(0, str(ROOT / "tests"))
    from test_rosbag import MOUNT, _bag_messages

    from fusion.config import Config
    from fusion.estimation.inputs import Ablation
    from fusion.sim.config import load_scenario
    from fusion.sim.simulate import simulate
    from fusion.tools.readers import rosbag
    from fusion.tools.pipeline import run_dataset
    from fusion.tools.ros_write import write_bag

    ds0, _ = simulate(load_scenario("urban-loop", {"duration_s": 60.0}), seed=4)
    with tempfile.TemporaryDirectory() as tmp:
        for ros1 in (True, False):
            path = Path(tmp) / ("d.bag" if ros1 else "d_mcap")
            msgs = _bag_messages(ds0, ros1, False)
            write_bag(path, ros1, msgs)
            n = len(msgs)

            def bare():
                with rosbag.open_bag(path) as r:
                    for c, _, raw in r.messages():
                        r.deserialize(raw, c.msgtype)

            t_bare = best_of(bare, 3)
            opts = rosbag.RosbagOptions(imu_extrinsic=MOUNT)
            t_conv = best_of(lambda: rosbag.convert(path, opts), 3)
            print(f"  {'ROS 1 bag' if ros1 else 'ROS 2 MCAP'}: {n} messages, convert {n / t_conv:,.0f} msg/s, "
                  f"rosbags iterate+deserialise {n / t_bare:,.0f} msg/s (ratio {t_conv / t_bare:.2f}x the time)")
        ds, _ = rosbag.convert(path, opts)
        gt = ds0.recording.ground_truth
        for est in ("ekf", "isam2"):
            res = run_dataset(ds, est, Config(), ablation=Ablation(no_gnss=True))
            tr = res.trajectories["ekf" if est == "ekf" else "smoothed"]
            i0, i1 = np.minimum(np.searchsorted(gt.stamp_s, [res.init_t, tr.t[-1]]), len(gt) - 1)
            dist = float(np.linalg.norm(np.diff(gt.ned_p_body[i0:i1 + 1, :2], axis=0), axis=1).sum())
            err = float(np.linalg.norm(tr.p_ned[-1, :2] - (gt.ned_p_body[i1, :2] - gt.ned_p_body[i0, :2])))
            print(f"  GNSS-free {est} (IMU + odometry + orientation, simulated urban-loop 60 s from the bag): "
                  f"final error {err:.2f} m over {dist:.0f} m = {100 * err / dist:.2f} % of distance")


@case
def skid_steer() -> None:
    """GNSS-free drift of the simulated skid-steer robot (180 s, seeds 0-7): IMU + odometry twist (EKF; the graph
    with and without the gyro bias prior of the standstill in the run); with SKID_STEER_ALL=1, on seeds 1-3 also
    the graph with the sample nearest each keyframe, the odometry pose as displacements, + orientation; and what
    the standstills' gyro bias implies for the heading."""
    from dataclasses import replace

    from fusion.config import Config
    from fusion.core.frames import euler_zyx_to_rot, quat_wxyz_to_rot, rot_to_quat_wxyz
    from fusion.core.measurements import Recording
    from fusion.estimation.inputs import Ablation
    from fusion.sim.config import load_scenario
    from fusion.sim.simulate import simulate
    from fusion.tools.pipeline import run_dataset

    def with_pose(ds):  # the noisy twist integrated with the true attitude, in a turned and moved odom frame
        rec = ds.recording
        od, gt = rec.streams["odom0"], rec.ground_truth
        j = np.minimum(np.searchsorted(gt.stamp_s, od.stamp_s), len(gt) - 1)
        R = np.stack([quat_wxyz_to_rot(q) for q in gt.ned_q_body[j]])
        M = euler_zyx_to_rot(1.0, 0.0, 0.0)
        vw = np.einsum("nij,nj->ni", R, od.body_v_mps)
        p = np.cumsum(np.r_[[np.zeros(3)], 0.5 * (vw[1:] + vw[:-1]) * np.diff(od.stamp_s)[:, None]], axis=0) @ M.T
        streams = dict(rec.streams)
        streams["odom0"] = replace(od, odom_p_m=p + [5.0, -3.0, 0.2],
                                   odom_q_wxyz=np.stack([rot_to_quat_wxyz(M @ r) for r in R]))
        return replace(ds, recording=Recording(streams, gt))

    from fusion.estimation.init import standstill_gyro_bias

    for seed in range(8):
        ds0, _ = simulate(load_scenario("skid-steer"), seed=seed)
        gt = ds0.recording.ground_truth
        # the heading's floor: the standstills' mean yaw rate against the simulated bias (2e-5 rad/s), and
        # the position error a yaw-rate error e makes over this drive: |int e (t - t0) (v rotated 90 deg) dt|
        imu, od = ds0.recording.streams["imu0"], ds0.recording.streams["odom0"]
        sp = np.linalg.norm(od.body_v_mps, axis=1)
        ic = Config().sensors.init
        stills = [standstill_gyro_bias(imu.stamp_s, imu.gyro_radps, od.stamp_s, sp, t_end, 1e-4, 0.0, ic)
                  for t_end in (10.0, 180.0)]  # the start's, and the one in the run (at 85 s)
        t_still = stills[0].t1 - stills[0].t0
        b_err = float(stills[0].mean[2] - 2e-5)
        w = np.array([s.sigma[2] ** -2 for s in stills])
        b_pool = float(np.sum(w * [s.mean[2] for s in stills]) / w.sum() - 2e-5)  # (both: the graph's default)
        t, vv = gt.stamp_s, gt.ned_v_body[:, :2]
        lever = float(np.linalg.norm(np.sum((t[1:, None] - t[0]) * np.c_[-vv[1:, 1], vv[1:, 0]] * np.diff(t)[:, None],
                                            axis=0)))
        cases = [("IMU + odometry twist", ds0, {}, ("ekf", "isam2")),
                 ("IMU + odometry twist, graph without the standstill in the run", ds0,
                  {"init": {"heading_deg": 60.0, "standstill_bias_in_run": False}}, ("isam2",))]
        cases += [] if seed not in (1, 2, 3) or not os.environ.get("SKID_STEER_ALL") else [
                 ("IMU + odometry twist, graph nearest sample per keyframe", ds0, {"body_velocity": {"graph_mode": "keyframe"}},
                  ("isam2",)),
                 ("IMU + odometry pose (displacements)", with_pose(ds0), {"body_velocity": {"use_pose": True}},
                  ("ekf", "isam2")),
                 ("IMU + odometry twist + orientation", ds0, None, ("ekf", "isam2"))]
        for title, ds, extra, ests in cases:
            ori = extra is None
            # without the orientation stream the start heading is given (the true 60 deg)
            cfg = Config.model_validate({"sensors": {"orientation": {"enabled": ori},
                                                     "init": {"heading_deg": None if ori else 60.0},
                                                     **(extra or {})}})
            line = []
            for est in ests:
                res = run_dataset(ds, est, cfg, ablation=Ablation(no_gnss=True))
                tr = res.trajectories["ekf" if est == "ekf" else "smoothed"]
                i0, i1 = np.minimum(np.searchsorted(gt.stamp_s, [res.init_t, tr.t[-1]]), len(gt) - 1)
                dist = float(np.linalg.norm(np.diff(gt.ned_p_body[i0:i1 + 1, :2], axis=0), axis=1).sum())
                err = float(np.linalg.norm(tr.p_ned[-1, :2] - (gt.ned_p_body[i1, :2] - gt.ned_p_body[i0, :2])))
                line.append(f"{est} {err:.2f} m = {100 * err / dist:.2f} %")
            print(f"  seed {seed}, {title} over {dist:.0f} m: " + ", ".join(line))
        print(f"  seed {seed}: start standstill {t_still:.1f} s, its mean yaw rate - true bias = {b_err:+.1e} rad/s "
              f"(1-sigma {1e-4 / np.sqrt(max(t_still, 1e-9)):.1e}): {lever * abs(b_err):.2f} m = "
              f"{100 * lever * abs(b_err) / dist:.2f} % from the heading alone; with the standstill in the run "
              f"({stills[1].t1 - stills[1].t0:.1f} s) weighted in: {b_pool:+.1e} rad/s -> "
              f"{100 * lever * abs(b_pool) / dist:.2f} %", flush=True)


@case
def euroc_gnss_free() -> None:
    """EuRoC V1_01 micro without GNSS: isam2 on IMU + VO (95 frames, 4.75 s) and the EKF, Sim(3)-aligned."""
    from dataclasses import replace

    from fusion.config import Config
    from fusion.core.measurements import Recording
    from fusion.estimation.inputs import Ablation
    from fusion.tools.dataset import read_dataset, write_dataset
    from fusion.tools.pipeline import run_dataset
    from fusion.tools.readers import euroc

    src = _shared() / "euroc_v1_01_micro"
    if not src.is_dir():
        print("  skipped: no shared EuRoC data (FUSION_SHARED_DATA)")
        return
    cfg = Config.model_validate({"sensors": {"init": {"heading_deg": 0.0}}})  # any: the alignment takes it out
    with tempfile.TemporaryDirectory() as tmp:
        ds = read_dataset(write_dataset(euroc.convert(src), Path(tmp) / "e"))
        cam = ds.recording.first("camera")
        t0, t1 = float(cam.stamp_s[0]) - 1.0, float(cam.stamp_s[-1])
        rec = ds.recording
        short = replace(ds, recording=Recording({k: v.between(t0, t1) for k, v in rec.streams.items()},
                                                rec.ground_truth.between(t0, t1)))
        for title, d in ((f"camera window ({t1 - t0:.1f} s)", short), ("whole run (145 s, VO for the first 5 s)", ds)):
            for est in ("isam2", "ekf"):
                res = run_dataset(d, est, cfg, ablation=Ablation(no_gnss=True), align="sim3")
                key = "smoothed" if est != "ekf" else "ekf"
                m = res.metrics.get(est if est == "ekf" else f"{est}-smoothed") or next(iter(res.metrics.values()))
                tr = res.trajectories[key]
                gt = d.recording.ground_truth
                j = np.minimum(np.searchsorted(gt.stamp_s, tr.t), len(gt) - 1)
                dist = float(np.linalg.norm(np.diff(gt.ned_p_body[j], axis=0), axis=1).sum())
                p_est = tr.p_ned - tr.p_ned[0]
                p_gt = gt.ned_p_body[j] - gt.ned_p_body[j[0]]
                end = float(np.linalg.norm(p_est[-1] - p_gt[-1]))  # unaligned: from the same start, heading 0
                print(f"  {title}, {est}: ATE {m['ate']['rmse']:.3f} m ({m['align']}-aligned, scale "
                      f"{m['alignment']['scale']:.3g}) over {dist:.1f} m driven; unaligned end error {end:.1f} m "
                      f"= {100 * end / max(dist, 1e-9):.0f} % of distance")
        # without a heading the run cannot start: how long it takes to say so (the wait before the start was
        # quadratic in it, 42 s for these 145 s, before the session kept its newest speed sample as it came)
        from fusion.errors import EstimatorError

        t_wait = time.perf_counter()
        try:
            run_dataset(ds, "fixed-lag", Config(), ablation=Ablation(no_gnss=True))
            why = "it started"
        except EstimatorError as exc:
            why = str(exc).split(": ", 2)[-1][:60]
        print(f"  whole run, fixed-lag, no heading: {time.perf_counter() - t_wait:.1f} s to the end ({why})")
_CHILD_CPU = [0.0]  # CPU time [s] of the last _fusion_cli command and every process it waited for


def _fusion_cli(*args, check: bool = True) -> float:
    """Wall time [s] of one `fusion ...` command in its own interpreter (as a user runs it); its CPU time
    (with its reaped descendants: the batch's workers, not Ray's daemons) goes to _CHILD_CPU[0]."""
    import resource
    import subprocess

    def child_cpu() -> float:
        ru = resource.getrusage(resource.RUSAGE_CHILDREN)
        return ru.ru_utime + ru.ru_stime

    t0, c0 = time.perf_counter(), child_cpu()
    r = subprocess.run([sys.executable, "-m", "fusion.cli", *map(str, args)], cwd=ROOT, stdout=subprocess.DEVNULL,
                       stderr=subprocess.PIPE, text=True)
    if check and r.returncode != 0:
        raise RuntimeError(f"fusion {' '.join(map(str, args))}: {r.stderr.strip()}")
    _CHILD_CPU[0] = child_cpu() - c0
    return time.perf_counter() - t0


def _markers(out: Path) -> list[dict]:
    import json

    return [json.loads(p.read_text()) for p in sorted(out.glob("*/batch.json"))]


@case
def batch_fleet() -> None:
    """fusion batch on 8 simulated 2-minute drives: local pool and Ray (2 workers) against one-by-one `fusion run`; Ray's start-up."""
    from fusion.sim.config import load_scenario
    from fusion.sim.simulate import simulate
    from fusion.tools.batch import process_recording, resolve_inputs
    from fusion.tools.dataset import write_dataset

    print(f"  load average before: {' '.join(f'{v:.2f}' for v in os.getloadavg())} ({os.cpu_count()} cores)")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        scen = load_scenario("urban-loop", {"duration_s": 120.0})
        for k in range(8):
            write_dataset(simulate(scen, k)[0], tmp / "fleet" / f"drive{k}")
        recs, _ = resolve_inputs([str(tmp / "fleet" / "*")])
        t_one = t_inproc = t_local = t_ray = float("inf")
        cpu_one = cpu_local = 0.0
        for k in range(2):  # best of 2 rounds, the four ways interleaved (the machine may be shared)
            t, c = 0.0, 0.0
            for r in recs:
                t += _fusion_cli("run", r.path, "--out", tmp / f"one{k}" / r.name)
                c += _CHILD_CPU[0]
            t_one, cpu_one = min(t_one, t), c
            t0 = time.perf_counter()
            for r in recs:  # the same work in one process, one after the other: no interpreter start-ups
                process_recording(r.path, tmp / f"inproc{k}" / r.name, ["isam2"], None)
            t_inproc = min(t_inproc, time.perf_counter() - t0)
            t_local = min(t_local, _fusion_cli("batch", tmp / "fleet" / "*", "--out", tmp / f"local{k}", "--workers", 2))
            cpu_local = _CHILD_CPU[0]
            t_ray = min(t_ray, _fusion_cli("batch", tmp / "fleet" / "*", "--out", tmp / f"ray{k}", "--backend", "ray",
                                           "--workers", 2, check=False))
        ray_ok = len(_markers(tmp / "ray0")) == 8
        import importlib.util

        if ray_ok and importlib.util.find_spec("ray"):
            import ray

            from fusion.tools.batch import start_ray

            t0 = time.perf_counter()
            start_ray(None, 2)
            ray.get(ray.remote(lambda: 0).remote())
            t_init = time.perf_counter() - t0
            ray.shutdown()
        marks = _markers(tmp / "local0")
        cpu = float(np.mean([m["cpu_s"] for m in marks]))
        wall = float(np.mean([m["wall_s"] for m in marks]))
        print(f"  one-by-one fusion run (8 processes in turn): {t_one:6.2f} s")
        print(f"  in one process, in turn (no start-ups)     : {t_inproc:6.2f} s")
        print(f"  fusion batch --backend local --workers 2   : {t_local:6.2f} s   {t_one / t_local:4.2f}x one-by-one "
              f"(goal >= 1.6x: {'met' if t_one / t_local >= 1.6 else 'missed'}), {t_inproc / t_local:4.2f}x in-process")
        if ray_ok:
            print(f"  fusion batch --backend ray --workers 2     : {t_ray:6.2f} s   {t_one / t_ray:4.2f}x one-by-one "
                  f"(goal >= 1.5x: {'met' if t_one / t_ray >= 1.5 else 'missed'}), {t_inproc / t_ray:4.2f}x in-process")
            print(f"  Ray start-up (ray.init of 2 CPUs + a first task), alone: {t_init:.2f} s")
        else:
            print("  ray: not installed or failed (pip install '.[ray]')")
        rss = max(m.get("worker_max_rss_mb", float("nan")) for m in marks)
        jobs = sum(m["cpu_s"] for m in marks)
        idle = cpu_local + jobs / 2  # the driver's work is serial (start, summary), the jobs split over 2 cores
        print(f"  CPU time: one-by-one {cpu_one:.1f} core-s; fusion batch local: driver {cpu_local:.1f} core-s + jobs "
              f"{jobs:.1f} core-s. On 2 idle cores that is about {idle:.1f} s against {cpu_one:.1f} s, "
              f"{cpu_one / idle:.2f}x (an estimate from CPU times, not a measurement; worker start-up not counted)")
        print(f"  per recording (local): {wall:.2f} s wall, {cpu:.2f} core-s for 120 s of data "
              f"({cpu / 120 * 3600:.0f} core-s per drive-hour), worker peak resident memory {rss:.0f} MB")
    print(f"  load average after : {' '.join(f'{v:.2f}' for v in os.getloadavg())}")


@case
def cost_per_recording() -> None:
    """Core-seconds per recording through fusion batch (local, 1 worker) on real drives and a simulated camera drive."""
    from fusion.sim.config import load_scenario
    from fusion.sim.simulate import simulate
    from fusion.tools.dataset import write_dataset

    print(f"  load average before: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        runs = [("KITTI 00 (car, IMU 100 Hz + GPS 1 Hz; oracle config)", "k00", ["--config", ORACLE_KITTI00])]
        _fusion_cli("convert", "kitti-gtsam", "default", tmp / "src" / "k00", "--ground-truth",
                    ROOT / "data" / "kitti00_groundtruth")
        for title, fmt, src, name, extra in (
                ("comma2k19 (car, IMU + GNSS 10 Hz + CAN speed)", "comma2k19", "comma2k19_example1", "comma", []),
                ("planetary rover (IMU + GNSS + VO positions)", "planetary-rover", "planetary_rover", "rover",
                 ["--config", ROOT / "data" / "configs" / "planetary-rover.yaml"])):
            if (_shared() / src).exists():
                _fusion_cli("convert", fmt, _shared() / src, tmp / "src" / name)
                runs.append((title, name, extra))
        write_dataset(simulate(load_scenario("urban-loop", {"duration_s": 20.0, "camera": {"enabled": True}}), 3)[0],
                      tmp / "src" / "cam")
        runs.append(("simulated urban loop with the front camera (VO runs), 20 s", "cam", []))
        for title, name, extra in runs:
            out = tmp / f"out-{name}"
            _fusion_cli("batch", tmp / "src" / name, "--out", out, "--workers", 1, *extra)
            m = _markers(out)[0]
            print(f"  {title}: {m['duration_s']:.0f} s of data, {m['cpu_s']:.2f} core-s "
                  f"({m['cpu_s'] / m['duration_s'] * 3600:.0f} core-s per drive-hour), wall {m['wall_s']:.2f} s, "
                  f"peak resident {m.get('worker_max_rss_mb', float('nan')):.0f} MB")
    print(f"  load average after : {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
BEFORE_SESSION_CORE = "130d638"  # the last commit before the streaming session core (issue 14)
# `fusion` from a given source tree: the editable install's import redirector (scikit-build-core puts it first
# on sys.meta_path, ahead of PYTHONPATH) is removed, so the tree's own packages are imported
_RUN_FROM = ("import runpy, sys; sys.meta_path = [f for f in sys.meta_path if 'Redirecting' not in type(f).__name__]; "
             "sys.path.insert(0, {root!r}); sys.argv = ['fusion'] + sys.argv[1:]; "
             "import fusion; assert fusion.__file__.startswith({root!r}), fusion.__file__; "
             "runpy.run_module('fusion.cli', run_name='__main__')")


class _NullFilter:
    """The EKF interface doing nothing: a session driving it costs exactly the session core's own work."""

    def __init__(self, *a) -> None:
        self._x, self._P = np.zeros(7), np.eye(7)

    def initialization(self, x0, p0) -> None:
        self._x = np.asarray(x0, float).copy()

    def predict(self, *a) -> None:
        pass

    def state(self):
        return self._x.copy()

    def covariance(self):
        return self._P.copy()

    def __getattr__(self, name):  # every update: an accepted record
        from fusion.estimation.result import UpdateRecord

        return lambda *a, **k: UpdateRecord(0.0, name, (), 0.0, 1, True, "")


@case
def session_core() -> None:
    """The streaming session core against the design before it (commit BEFORE_SESSION_CORE, run side by side
    from a git worktree): KITTI 00 every fix and 1 in 10, in-process real-time factor (run.json) and the whole
    `fusion run` process, accuracy; the session core's own cost per pushed IMU record."""
    import json
    import subprocess

    from fusion.estimation.session import open_session
    from fusion.tools.pipeline import prepare, replay

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        ds, cfg = _kitti(str(tmp))
        conf = str(ORACLE_KITTI00)
        with _worktree(BEFORE_SESSION_CORE, tmp / "before", "the previous design is not measured") as old:
            for dec in (1, 10):
                print(f"  KITTI 00 --gnss-decimate {dec}")
                for est in ("ekf", "isam2", "fixed-lag"):
                    row = {}
                    for label, root in (("now", ROOT), ("before", old)):
                        if root is None:
                            continue
                        out = tmp / f"{label}-{est}-{dec}"
                        t0 = time.perf_counter()
                        subprocess.run([sys.executable, "-c", _RUN_FROM.format(root=str(root)), "run", str(tmp / "k00"),
                                        "--estimator", est, "--config", conf, "--gnss-decimate", str(dec), "--out",
                                        str(out)], check=True, capture_output=True, cwd=root)
                        wall = time.perf_counter() - t0
                        run = json.loads((out / "run.json").read_text())
                        met = json.loads((out / "metrics.json").read_text())[est]
                        row[label] = (run["timing"]["realtime_factor"], run["timing"]["data_s"] / wall,
                                      met["ate"]["rmse"], met["ate"]["horizontal"]["rmse"])
                    now = row["now"]
                    line = (f"    {est:9s} now: {now[0]:6.0f}x in process, {now[1]:5.0f}x whole process, ATE {now[2]:.4f} m"
                            f" (h {now[3]:.4f})")
                    if "before" in row:
                        b = row["before"]
                        line += (f" | before: {b[0]:6.0f}x, {b[1]:5.0f}x, ATE {b[2]:.4f} m | ratio now/before:"
                                 f" {now[0] / b[0]:.2f} in process, {now[1] / b[1]:.2f} whole, ATE {now[2] / b[2]:.4f}")
                    print(line)
        # the core's own cost per record: a session whose filter does nothing, and the real ones
        p = prepare(ds, cfg)
        records = list(p.records())
        n_imu = sum(1 for r in records if type(r).__name__ == "ImuSample")
        for label, est, kw in (("session core alone (no-op filter)", "ekf", {"backend": _NullFilter}),
                               ("EKF, numpy filter", "ekf", {"backend": None, "cfg": "python"}),
                               ("EKF, C++ filter", "ekf", {"backend": None, "cfg": "cpp"}),
                               ("isam2", "isam2", {})):
            c = cfg
            if kw.get("cfg"):
                c = cfg.model_copy(update={"ekf": cfg.ekf.model_copy(update={"backend": kw["cfg"]})})

            def once():
                replay(records, open_session(est, c, setup=p.setup(), datum=p.datum, backend=kw.get("backend")))

            try:
                w = best_of(once, 3)
            except Exception as exc:  # the C++ backend not built
                print(f"  {label}: skipped ({exc})")
                continue
            print(f"  {label:34s}: {w / len(records) * 1e6:6.2f} us per pushed record ({len(records)} records,"
                  f" {n_imu} IMU), {w / n_imu * 1e6:6.2f} us per IMU record")


GRAPH_SPEED_BEFORE = "be50bdc"  # main before the graph speed work (issues 15 and 17)


def _child_cpu_s() -> float:
    import resource

    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


@contextlib.contextmanager
def _worktree(rev: str | None, path: Path, missing: str = "only today's tree is measured"):
    """A git worktree of commit ``rev`` at ``path`` for a side-by-side run, removed on exit; yields None (and
    says so, with ``missing``) when ``rev`` is empty or the worktree cannot be made."""
    import subprocess

    made = bool(rev) and subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(path), rev],
                                        capture_output=True).returncode == 0
    if rev and not made:
        print(f"  (no git worktree of {rev}: {missing})")
    try:
        yield path if made else None
    finally:
        if made:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(path)], capture_output=True)


def _timed_run(cmd: list[str], out: Path, cwd: Path) -> tuple[float, dict, dict]:
    """Run a `fusion run ... --out OUT` command: its CPU (user + system of the child, start-up included),
    run.json's timing and each trajectory's ATE RMSE from metrics.json."""
    import json
    import subprocess

    c0 = _child_cpu_s()
    subprocess.run(cmd, check=True, capture_output=True, cwd=cwd)
    cpu = _child_cpu_s() - c0
    timing = json.loads((out / "run.json").read_text())["timing"]
    met = json.loads((out / "metrics.json").read_text())
    return cpu, timing, {k: v["ate"]["rmse"] for k, v in met.items() if isinstance(v, dict) and "ate" in v}


@case
def graph_speed() -> None:
    """The factor graph's cost per keyframe (issues 15, 17): `fusion run` of today's tree and of GRAPH_SPEED_BEFORE
    side by side on KITTI 00 (1 fix in 10, oracle and default config, keyframe rates), comma2k19 and the simulator:
    CPU of the whole process, in-process real-time factor, update p50/p99, ATE."""
    import subprocess

    import yaml

    before = os.environ.get("BENCH_GRAPH_BEFORE", GRAPH_SPEED_BEFORE)
    pick = os.environ.get("BENCH_GRAPH_POINTS")  # comma-separated labels (below) to run only those
    pick_before = os.environ.get("BENCH_GRAPH_BEFORE_POINTS")  # ... and those the earlier tree runs too
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        _kitti(str(tmp))
        data = {"k00": tmp / "k00"}
        comma_src = _shared() / "comma2k19_example1"
        if comma_src.exists():
            data["comma"] = _convert_comma(comma_src, tmp)
        subprocess.run([sys.executable, "-m", "fusion.cli", "simulate", "urban-loop", str(tmp / "sim"), "--duration", "120"],
                       check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
        data["sim"] = tmp / "sim"

        def conf(name: str, base: Path | None, graph: dict) -> str | None:
            if base is None and not graph:
                return None
            d = yaml.safe_load(base.read_text()) if base is not None else {}
            if graph:
                d.setdefault("graph", {}).update(graph)
            out = tmp / f"{name}.yaml"
            out.write_text(yaml.safe_dump(d))
            return str(out)

        points = [  # label, dataset, estimator, config, --gnss-decimate
            ("comma-fixed-lag", "comma", "fixed-lag", None, 1),
            ("comma-isam2", "comma", "isam2", None, 1),
            ("sim-fixed-lag", "sim", "fixed-lag", None, 1),
            ("sim-isam2", "sim", "isam2", None, 1),
            ("kitti-oracle-isam2", "k00", "isam2", conf("o", ORACLE_KITTI00, {}), 10),
            ("kitti-oracle-isam2-kf5", "k00", "isam2", conf("o5", ORACLE_KITTI00, {"keyframe_rate_hz": 5.0}), 10),
            ("kitti-oracle-isam2-kf2", "k00", "isam2", conf("o2", ORACLE_KITTI00, {"keyframe_rate_hz": 2.0}), 10),
            ("kitti-default-isam2", "k00", "isam2", None, 10),
            ("kitti-default-isam2-kf2", "k00", "isam2", conf("d2", None, {"keyframe_rate_hz": 2.0}), 10),
            ("kitti-oracle-fixed-lag", "k00", "fixed-lag", conf("o", ORACLE_KITTI00, {}), 10),
        ]
        print(f"  before = {before}; CPU = user + system of the whole `fusion run` process (start-up included, about"
              f" 3 s); x rt = data seconds / in-process wall (run.json)")
        with _worktree(before, tmp / "before") as old:
            for label, ds, est, cfg_path, dec in points:
                if pick and label not in pick.split(",") or ds not in data:
                    continue
                for tree, root in (("now", ROOT), ("before", old)):
                    if root is None or tree == "before" and pick_before is not None and label not in pick_before.split(","):
                        continue
                    out = tmp / f"{tree}-{label}"
                    cmd = [sys.executable, "-c", _RUN_FROM.format(root=str(root)), "run", str(data[ds]), "--estimator", est,
                           "--gnss-decimate", str(dec), "--out", str(out)] + (["--config", cfg_path] if cfg_path else [])
                    cpu, t, ate = _timed_run(cmd, out, root)
                    print(f"  {label:24s} {tree:6s}: CPU {cpu:6.1f} s for {t['data_s']:5.0f} s of data "
                          f"({t['data_s'] / cpu:5.1f}x), {t['realtime_factor']:5.1f}x rt in process, update p50 "
                          f"{t['update_ms_p50']:6.2f} / p99 {t['update_ms_p99']:7.1f} ms, {t['keyframes']} keyframes, ATE "
                          + ", ".join(f"{k} {v:.4f}" for k, v in ate.items()), flush=True)


@case
def fuzz() -> None:
    """Bad input (issue 21): the named cases + random corruptions of each real dataset through validate, info
    and a short EKF run, as subprocesses: tracebacks, half-written outputs and changed inputs must all be 0."""
    import fuzz as fz

    n = int(os.environ.get("FUZZ_N", "25"))
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        datasets = [("sim", fz.simulated(tmp))] + fz.convert_real(_shared(), tmp)
        counts = fz.run_all(datasets, tmp / "work", n_random=n, seed=0, subprocess_mode=True,
                            run_on={"sim", "comma2k19", "euroc"})
        print(f"  datasets: {', '.join(name for name, _ in datasets)}; {n} random corruptions each; "
              f"{time.perf_counter() - t0:.0f} s")
        print(f"  cases {counts['cases']}, commands {counts['commands']}, refused (exit 1, one line) "
              f"{counts['refused']}, accepted bad named inputs {counts['accepted_bad']}, random corruptions still "
              f"valid {counts['random_valid']} of {counts['random']}")
        print(f"  runs killed (SIGKILL at a random moment) {counts['killed']}: folder absent {counts['killed_before_swap']}, "
              f"complete {counts['killed_after_swap']}; each re-run cleaned up and succeeded unless counted below")
        print(f"  tracebacks {counts['tracebacks']}, half-written output folders {counts['half_written']}, "
              f"inputs deleted/changed {counts['inputs_changed']}")
# ------------------------------------------------------------------------------------------ fusion serve
_SERVE_TOKEN = "bench-token-0123456789abcdef"


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _comma_source(skip: str = "skipped: {} not found") -> Path | None:
    """comma2k19 Example_1 in the shared data (the drive the service cases replay), or None after printing
    ``skip`` (its path in the braces) when it is not there."""
    src = _shared() / "comma2k19_example1"
    if not src.exists():
        print("  " + skip.format(src))
        return None
    return src


def _convert_comma(src: Path, tmp: Path) -> Path:
    """``fusion convert comma2k19`` of ``src`` into ``tmp/comma`` (the dataset the service cases replay)."""
    import subprocess

    subprocess.run([sys.executable, "-m", "fusion.cli", "convert", "comma2k19", str(src), str(tmp / "comma")],
                   check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
    return tmp / "comma"


def _start_server(data_dir: Path, port: int, durability: str = "process", core: int | None = None,
                  root: Path | None = None, sessions_per_process: int | None = None):
    """``fusion serve`` in its own process (pinned to ``core`` with taskset when given); waits for /healthz.
    ``root``: another tree's sources (a git worktree of an earlier commit), for a side-by-side."""
    import shutil
    import subprocess
    import urllib.request

    head = [sys.executable, "-m", "fusion.cli"] if root is None else [sys.executable, "-c", _RUN_FROM.format(root=str(root))]
    cmd = head + ["serve", "--data-dir", str(data_dir), "--port", str(port), "--durability", durability,
                  "--max-queued-records", "5000"]
    if sessions_per_process is not None:
        cmd += ["--sessions-per-process", str(sessions_per_process)]
    if core is not None and shutil.which("taskset"):
        cmd = ["taskset", "-c", str(core), *cmd]
    env = os.environ | {"FUSION_TOKENS": _SERVE_TOKEN}
    if root is not None:  # the editable install's import redirection off, in the estimator processes too
        env = _unredirected_env() | {"FUSION_TOKENS": _SERVE_TOKEN}
    proc = subprocess.Popen(cmd, env=env, cwd=root or ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < 60:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=1):
                return proc, time.perf_counter() - t0
        except OSError:
            time.sleep(0.05)
    raise RuntimeError("server did not start")


def _stop_server(proc) -> None:
    import subprocess

    proc.terminate()
    try:
        proc.wait(15)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)


def _pss_tree_mb(pid: int) -> float:
    """Proportional set size of a process and all its descendants [MB] (shared pages split among them)."""
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        try:
            for line in open(f"/proc/{p}/smaps_rollup"):
                if line.startswith("Pss:"):
                    total += int(line.split()[1])
            for task in os.listdir(f"/proc/{p}/task"):
                todo += [int(c) for c in open(f"/proc/{p}/task/{task}/children").read().split()]
        except (FileNotFoundError, ProcessLookupError, PermissionError):
            continue
    return total / 1024.0


def _metric(text: str, name: str) -> float:
    for line in text.splitlines():
        if line.startswith(name + " "):
            return float(line.split()[1])
    return float("nan")


def _hist_quantile(text: str, name: str, q: float) -> float:
    """The ``q`` quantile of a Prometheus histogram in ``text``, linear inside its bucket (as PromQL's
    ``histogram_quantile``)."""
    import re

    buckets = []
    for line in text.splitlines():
        m = re.match(rf'{name}_bucket{{le="([^"]+)"}} (\S+)', line)
        if m:
            buckets.append((float(m.group(1)), float(m.group(2))))
    if not buckets or buckets[-1][1] == 0:
        return float("nan")
    rank = q * buckets[-1][1]
    lo_le, lo_n = 0.0, 0.0
    for le, n in buckets:
        if n >= rank:
            if math.isinf(le):
                return lo_le
            return lo_le + (le - lo_le) * (rank - lo_n) / max(n - lo_n, 1e-12)
        lo_le, lo_n = le, n
    return float("nan")


def _server_pid(proc) -> int:
    """The Python server under taskset (taskset execs, so it is the same pid)."""
    return proc.pid


@case
def serve_load() -> None:
    """fusion serve under open-loop load: sessions x rate, knee, ack p50/p99 (process, power), records per fsync, memory per session."""
    import json
    import subprocess
    import urllib.request

    src = _comma_source("skipped: {} not found (real IMU 100 Hz + GNSS 10 Hz drive needed)")
    if src is None:
        return
    seconds = float(os.environ.get("BENCH_SERVE_SECONDS", "20"))
    ncpu = os.cpu_count() or 1
    server_core, gen_core = (1, 0) if ncpu > 1 else (None, None)
    print(f"  data: comma2k19 Example_1 (real; IMU 104 Hz in frames of 0.1 s = ~10 records, GNSS 10 Hz), "
          f"{seconds:.0f} s per session; fixed-lag; server pinned to core {server_core}, load generator on core "
          f"{gen_core} (its own process); machine: {ncpu} cores shared with other jobs")
    fl, ekf = "fixed-lag", "ekf"  # an EKF session sends an estimate at every IMU sample: 100 messages/s
    # (durability, speed, sessions, estimator, mode, sessions per estimator process); mode "sync": every session
    # replays the drive's start and all start together (their costly updates coincide: the worst case);
    # "stagger": each replays its own stretch of the drive and they start over 5 s (loadgen --stagger)
    points = [("process", 1.0, n, fl, "sync", 1) for n in (1, 2, 4, 8, 12, 16)] + \
             [("process", 1.0, n, fl, "stagger", spp) for n in (8, 12, 16) for spp in (1, 8)] + \
             [("process", 2.0, n, fl, "sync", 1) for n in (1, 4)] + [("power", 1.0, n, fl, "sync", 1) for n in (1, 4)] + \
             [("process", 1.0, n, ekf, "sync", 1) for n in (16, 32)] + [("power", 1.0, 16, ekf, "sync", 1)]
    only = os.environ.get("BENCH_SERVE_POINTS")  # e.g. "process:1:8:fixed-lag:stagger:1,power:1:16:ekf:sync:1"
    # every session's config overlay, e.g. '{"graph": {"fixed_lag_solver": "ordered"}}'
    overlay = os.environ.get("BENCH_SERVE_OVERLAY", "")
    if overlay:
        print(f"  sessions' config overlay: {overlay}")
    if only:
        fields = [x.split(":") for x in only.split(",")]  # (mode and sessions per process may be left off)
        points = [(f[0], float(f[1]), int(f[2]), f[3], f[4] if len(f) > 4 else "sync", int(f[5]) if len(f) > 5 else 1)
                  for f in fields]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        _convert_comma(src, tmp)
        rows = []
        print(f"  {'estim.':9s} {'durab.':7s} {'mode':7s} {'s/pr':>4s} {'rate':>4s} {'sess':>4s} {'ack p50':>8s} {'ack p99':>8s} {'est p50':>8s} "
              f"{'est p99':>8s} {'worst p99':>9s} {'rec/write':>9s} {'MB/sess':>7s} {'real time':>9s} "
              f"{'srv ack p50':>11s} {'srv ack p99':>11s} {'srv cpu':>7s} {'est cpu':>7s}")
        for durability, speed, n, est, mode, spp in points:
            port = _free_port()
            proc, _ = _start_server(tmp / f"srv-{durability}-{speed}-{n}-{mode}-{spp}", port, durability, server_core,
                                    sessions_per_process=spp)
            try:
                idle = _pss_tree_mb(_server_pid(proc))
                cmd = [sys.executable, "-m", "fusion.service.loadgen", "--url", f"ws://127.0.0.1:{port}", "--token",
                       _SERVE_TOKEN, "--dataset", str(tmp / "comma"), "--sessions", str(n), "--speed", str(speed),
                       "--seconds", str(seconds), "--estimator", est, "--json", str(tmp / "load.json")]
                if overlay:
                    cmd += ["--overlay", overlay]
                if mode == "stagger":
                    cmd += ["--stagger"]
                if gen_core is not None:
                    cmd = ["taskset", "-c", str(gen_core), *cmd]
                gen = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL)
                spid, span = _server_pid(proc), seconds / speed
                time.sleep(3.0 + span / 4)  # (about 3 s for the generator to read the dataset and connect)
                cpu0, w0 = _cpu_tree_s(spid), time.perf_counter()
                time.sleep(span / 4)
                mid = _pss_tree_mb(spid)
                time.sleep(span / 4)
                cpu1, wall = _cpu_tree_s(spid), time.perf_counter() - w0
                gen.wait(600)
                # the core's share of the server (its event loop) and of its estimator processes, mid-run
                srv_cpu = (cpu1.get(spid, 0.0) - cpu0.get(spid, 0.0)) / wall
                est_cpu = sum(c - cpu0.get(p, 0.0) for p, c in cpu1.items() if p != spid) / wall
                req = urllib.request.Request(f"http://127.0.0.1:{port}/metrics",
                                             headers={"Authorization": f"Bearer {_SERVE_TOKEN}"})
                text = urllib.request.urlopen(req).read().decode()
            finally:
                _stop_server(proc)
            res = json.loads((tmp / "load.json").read_text())
            recs = _metric(text, "fusion_records_total")
            per_write = recs / max(_metric(text, "fusion_log_writes_total"), 1)
            per_fsync = recs / _metric(text, "fusion_fsyncs_total") if durability == "power" else float("nan")
            rt = res["failed"] == 0 and (res["worst_session_est_p99_ms"] or 1e9) <= 50.0
            rows.append((durability, speed, n, est, mode, spp, res, rt))
            print(f"  {est:9s} {durability:7s} {mode:7s} {spp:4d} {speed:4.0f} {n:4d} {res['ack_ms_p50']:8.2f} {res['ack_ms_p99']:8.2f} "
                  f"{res['est_ms_p50']:8.1f} {res['est_ms_p99']:8.1f} {res['worst_session_est_p99_ms']:9.1f} "
                  f"{per_write:9.1f} {(mid - idle) / n:7.1f} {'yes' if rt else 'NO':>9s} "
                  f"{_hist_quantile(text, 'fusion_ack_seconds', 0.5) * 1e3:11.2f} "
                  f"{_hist_quantile(text, 'fusion_ack_seconds', 0.99) * 1e3:11.2f} {srv_cpu:7.2f} {est_cpu:7.2f}"
                  + (f"  (records per fsync {per_fsync:.1f})" if durability == "power" else ""))
        def knee(e, mode, spp=None):
            ok = [n for d, s, n, e_, m, k, r, rt in rows
                  if d == "process" and s == 1.0 and e_ == e and m == mode and (spp is None or k == spp) and rt]
            return max(ok) if ok else 0

        print(f"  knee (process, 1x): fixed-lag {knee(fl, 'sync')} (sync), {knee(fl, 'stagger', 1)} (stagger, a process "
              f"each), {knee(fl, 'stagger', 8)} (stagger, 8 a process); ekf {knee(ekf, 'sync')} sessions all real time with filtered-estimate p99 <= 50 ms"
              f" (goal >= 16); latencies from the scheduled send time [ms]; srv ack = the server's own part, frame "
              f"received to its ack written to the socket (its /metrics histogram, interpolated in the bucket); MB/sess = (PSS of server + workers "
              f"mid-run - idle) / sessions; srv cpu / est cpu = the core's share of the server and of its estimator "
              f"processes over the middle half of the stream")


def _cpu_tree_s(pid: int) -> dict[int, float]:
    """CPU time (user + system) [s] of a process and each of its descendants, by pid."""
    tick = os.sysconf("SC_CLK_TCK")
    out, todo = {}, [pid]
    while todo:
        p = todo.pop()
        try:
            fields = open(f"/proc/{p}/stat").read().rsplit(")", 1)[1].split()
            out[p] = (int(fields[11]) + int(fields[12])) / tick
            for task in os.listdir(f"/proc/{p}/task"):
                todo += [int(c) for c in open(f"/proc/{p}/task/{task}/children").read().split()]
        except (FileNotFoundError, ProcessLookupError, PermissionError):
            continue
    return out


@case
def serve_cpu() -> None:
    """fusion serve: CPU-seconds per session-second of the server and of the estimator processes (fixed-lag, real time)."""
    import json
    import subprocess

    src = _comma_source("skipped: {} not found (real IMU 100 Hz + GNSS 10 Hz drive needed)")
    if src is None:
        return
    seconds = float(os.environ.get("BENCH_SERVE_SECONDS", "20"))
    # ESTIMATOR:SESSIONS:ESTIMATES_HZ (0: every filtered estimate; "default": the server's, no option sent)
    points = os.environ.get("BENCH_SERVE_CPU_POINTS", "fixed-lag:1:0,fixed-lag:1:10,fixed-lag:4:0,fixed-lag:4:10,"
                                                      "ekf:1:0,ekf:1:10").split(",")
    before = os.environ.get("BENCH_SERVE_CPU_BEFORE")  # a commit: its server and estimators side by side
    repeat = int(os.environ.get("BENCH_SERVE_CPU_REPEAT", "1"))  # each point this many times (alternating trees)
    print(f"  data: comma2k19 Example_1 (IMU 104 Hz in 0.1 s frames + GNSS 10 Hz), {seconds:.0f} s per session at "
          f"1x, durability process; CPU = user + system time from /proc (meaningful on a loaded machine) between "
          f"the load generator's first send and its last estimate; the load generator is today's in every row")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        _convert_comma(src, tmp)
        print(f"  {'tree':10s} {'estimator':9s} {'sessions':>8s} {'estimates_hz':>12s} {'server cpu-s/s':>14s} "
              f"{'worker cpu-s/s':>14s} {'total':>7s} {'msgs/s':>7s} {'est p99 ms':>10s}  (per session-second of data)")
        with _worktree(before, tmp / "before") as old:
            trees: list[tuple[str, Path | None]] = [("now", None)] + ([(before[:10], old)] if old is not None else [])
            for point in points:
                est, n, hz = point.split(":")
                n = int(n)
                for _ in range(repeat):
                    for label, root in trees:
                        port = _free_port()
                        proc, _ = _start_server(tmp / f"srv-{label}-{est}-{n}-{hz}-{port}", port, root=root)
                        try:
                            cmd = [sys.executable, "-m", "fusion.service.loadgen", "--url", f"ws://127.0.0.1:{port}",
                                   "--token", _SERVE_TOKEN, "--dataset", str(tmp / "comma"), "--sessions", str(n),
                                   "--seconds", str(seconds), "--estimator", est, "--json", str(tmp / "load.json")]
                            if hz != "default":
                                cmd += ["--estimates-hz", hz]
                            gen = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, text=True)
                            snaps = []
                            for line in gen.stdout:
                                if line.startswith("loadgen: stream"):
                                    snaps.append(_cpu_tree_s(proc.pid))
                            gen.wait(600)
                        finally:
                            _stop_server(proc)
                        res = json.loads((tmp / "load.json").read_text())
                        a, b = snaps[0], snaps[-1]
                        server = b[proc.pid] - a[proc.pid]
                        workers = sum(v - a.get(p, 0.0) for p, v in b.items() if p != proc.pid)
                        sess_s = n * res["data_wall_s"]
                        print(f"  {label:10s} {est:9s} {n:8d} {hz:>12s} {server / sess_s:14.4f} {workers / sess_s:14.4f} "
                              f"{(server + workers) / sess_s:7.4f} {res['estimates'] / sess_s:7.1f} "
                              f"{res['est_ms_p99']:10.1f}", flush=True)


# the estimator process's code path (fusion.service.worker._State.push) driven in-process over the records as
# the server hands them over (decoded, quantised, in the log's list form, in 0.1 s frames); run in a child
# process from a given tree's sources. Prints CPU per second of data and a hash of every message.
_WORKER_CPU = r"""
import hashlib, json, os, sys, time
from dataclasses import replace
sys.path.insert(0, os.getcwd())
sys.meta_path = [f for f in sys.meta_path if 'Redirecting' not in type(f).__name__]
import fusion
assert fusion.__file__.startswith(os.getcwd()), fusion.__file__
from fusion.client import frames_of, setup_json
from fusion.config import Config
from fusion.service.log import pack_record
from fusion.service.records import decode
from fusion.service.worker import _State
from fusion.tools.dataset import read_dataset
from fusion.tools.pipeline import Prepared, dataset_datum

ds = read_dataset(sys.argv[1])
seconds, wheel = float(sys.argv[2]), sys.argv[3] == "1"
p = Prepared(Config(), ds, (), None, datum=dataset_datum(ds, Config()))
setup = p.setup() if wheel else replace(p.setup(), wheel_id=None, vo_position_id=None, camera_id=None)
kinds = ("ImuSample", "GnssFix") + (("WheelSpeed",) if wheel else ())
recs = [r for r in p.records() if type(r).__name__ in kinds and r.stamp_s - p.t_start <= seconds]
frames = frames_of(recs, 0.1)
su = setup_json(setup)
sensors = {"imu": su.get("imu_id") or "imu0", "gnss": su.get("gnss_id"), "wheel_speed": su.get("wheel_id"),
           "vo_position": None, "camera": None, "orientation": None, "body_velocity": None}
packed = [(i + 1, [pack_record(decode(r, Config().validation, sensors)) for r in f[1]]) for i, f in enumerate(frames)]
cfg_json = Config().model_dump_json()
if len(sys.argv) > 4:  # a config overlay (JSON), e.g. {"graph": {"fixed_lag_solver": "ordered"}}: as the service
    cfg_json = Config.model_validate(json.loads(sys.argv[4])).model_dump_json()  # takes a session's config
st = _State("fixed-lag", cfg_json, su, 10.0)
msgs = []
pace = float(os.environ.get("WORKER_PACE_S", "0"))  # a sleep after each frame (0.1: as a live session's frames)
walls = []  # each push's wall time [ms]
ahead = hasattr(st, "work_ahead")  # (as the service's estimator process between frames; a tree before it: none)
taken = 0  # smoothed covariances work_ahead took
c0 = time.process_time()
for fr in packed:
    w0 = time.perf_counter()
    msgs.extend(st.push([fr])["messages"])
    walls.append((time.perf_counter() - w0) * 1e3)
    if ahead:
        taken += st.work_ahead()
    if pace:
        time.sleep(pace)
cpu = time.process_time() - c0
print(json.dumps({"cpu_s": cpu, "data_s": frames[-1][0] - frames[0][0], "records": len(recs), "messages": len(msgs),
                  "frames": len(packed), "push_ms_median": sorted(walls)[len(walls) // 2],
                  "costliest": sorted(((round(w, 1), i) for i, w in enumerate(walls)), reverse=True)[:8],
                  "hash": hashlib.sha256(json.dumps(msgs, default=str).encode()).hexdigest()[:16],
                  "filtered_hash": hashlib.sha256(json.dumps([m for m in msgs if m["type"] == "filtered"],
                                                             default=str).encode()).hexdigest()[:16],
                  "smoothed_with_cov": sum(m["type"] == "smoothed" and m["doc_cov"] is not None for m in msgs),
                  "taken_ahead": taken,
                  # the ordered fixed-lag solver's whole-window passes (docs/graph.md)
                  "ordered_passes": getattr(st.session.smoother.solver, "ordered_passes", None)}))
"""


def _positive(case: str, name: str, text: str, kind: type = float) -> float:
    """``kind(text)``, ``text`` the value of the environment variable ``name`` (or one item of its comma-separated
    list), which must be a finite positive number; else a one-line error naming the case and the variable, exit 1."""
    try:
        v = kind(text)
    except ValueError:
        raise SystemExit(f"{case}: {name}: not {'an integer' if kind is int else 'a number'}: {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise SystemExit(f"{case}: {name}: must be positive, not {text!r}")
    return v


def _unredirected_env() -> dict:
    """This environment with the editable install's import redirection off, for a child that imports the
    tree it runs in (its cwd) instead of the installed one."""
    skip = [f.path for f in sys.meta_path if type(f).__name__ == "ScikitBuildRedirectingFinder" and f.path]
    return os.environ | {"SKBUILD_EDITABLE_SKIP": os.pathsep.join([os.environ.get("SKBUILD_EDITABLE_SKIP", ""), *skip])}


def _worker_cpu_runs(dataset: Path, seconds: str, wheel: str, runs: int, variants, env_of=None) -> dict[str, list]:
    """``_WORKER_CPU`` over ``dataset``, ``runs`` times for each variant ``(label, tree, overlay or None)``,
    the variants alternating (so the machine's load falls on each alike); each run's result by label.
    ``env_of``: label -> extra environment of that variant's runs."""
    import json
    import subprocess

    env = _unredirected_env()
    res: dict[str, list] = {label: [] for label, _, _ in variants}
    for _ in range(runs):
        for label, tree, overlay in variants:
            args = [str(dataset), seconds, wheel] + ([json.dumps(overlay)] if overlay is not None else [])
            out = subprocess.run([sys.executable, "-c", _WORKER_CPU, *args], capture_output=True, text=True,
                                 cwd=tree, env=env | (env_of or {}).get(label, {}), check=True)
            res[label].append(json.loads(out.stdout.strip().splitlines()[-1]))
    return res


@case
def serve_worker_cpu() -> None:
    """The estimator process of a fixed-lag service session in-process (its push path, comma2k19, work_ahead between frames as the service does): CPU per second of data and the costliest pushes, today's tree against BENCH_WORKER_BEFORE side by side (and with BENCH_WORKER_OVERLAY, a session config overlay)."""
    import statistics

    src = _comma_source()
    if src is None:
        return
    import json

    from fusion.config import Config

    before = os.environ.get("BENCH_WORKER_BEFORE", "24e41cd")  # main before the per-sample cuts (issue 15)
    seconds = os.environ.get("BENCH_WORKER_SECONDS", "60")
    # BENCH_WORKER_OVERLAY: a session config overlay (JSON), today's tree run with it too, e.g.
    # '{"graph": {"fixed_lag_covariance_interval_s": 5}}'
    runs = _positive("serve_worker_cpu", "BENCH_WORKER_RUNS", os.environ.get("BENCH_WORKER_RUNS", "4"), int)
    _positive("serve_worker_cpu", "BENCH_WORKER_SECONDS", seconds)
    overlay_text = os.environ.get("BENCH_WORKER_OVERLAY")
    try:  # (json's and pydantic's errors are ValueErrors)
        overlay = json.loads(overlay_text) if overlay_text else None
        if overlay is not None:
            Config.model_validate(overlay)  # (a bad key or value named here, not in each child run)
    except ValueError as exc:
        raise SystemExit(f"serve_worker_cpu: BENCH_WORKER_OVERLAY: {' '.join(str(exc).split())[:300]}") from None
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        _convert_comma(src, tmp)
        print(f"  comma2k19 Example_1, first {seconds} s, IMU 104 Hz + GNSS 10 Hz (as the load generator sends), then "
              f"with wheel speed; {runs} runs per tree, alternating; CPU = process time of the push loop")
        with _worktree(before, tmp / "before") as old:
            variants = [("now", ROOT, None)] + ([("now+overlay", ROOT, overlay)] if overlay is not None else []) \
                + ([(before[:10], old, None)] if old is not None else [])
            if overlay is not None:
                print(f"  now+overlay: today's tree with the sessions' overlay {overlay_text}")
            for wheel in ("0", "1"):
                res = _worker_cpu_runs(tmp / "comma", seconds, wheel, runs, variants)
                for label, rs in res.items():
                    per = [r["cpu_s"] / r["data_s"] for r in rs]
                    print(f"  {'imu+gnss+wheel' if wheel == '1' else 'imu+gnss':15s} {label:11s}: cpu-s per data-s min "
                          f"{min(per):.4f} median {statistics.median(per):.4f}; {rs[0]['messages']} messages, hash "
                          f"{', '.join(sorted(set(r['hash'] for r in rs)))} (filtered only "
                          f"{', '.join(sorted(set(r['filtered_hash'] for r in rs)))}), "
                          f"{rs[0]['smoothed_with_cov']} smoothed with a covariance ({rs[0].get('taken_ahead', 0)} taken "
                          f"ahead), {rs[0].get('ordered_passes')} ordered passes", flush=True)
                    # the j-th costliest push of a run, the median over the runs (a run's own outliers are the machine's)
                    cost = [statistics.median(r["costliest"][j][0] for r in rs) for j in range(8)]
                    print(f"  {'':15s} {label:11s}  push median {statistics.median(r['push_ms_median'] for r in rs):.2f} "
                          f"ms; the 8 costliest (each the median of the runs') {', '.join(f'{w:.1f}' for w in cost)} ms",
                          flush=True)


_WORKER_GC = r"""
import gc, json, os, sys, time
sys.path.insert(0, os.getcwd())
sys.meta_path = [f for f in sys.meta_path if 'Redirecting' not in type(f).__name__]
from dataclasses import replace
from fusion.client import frames_of, setup_json
from fusion.config import Config
from fusion.service.log import pack_record
from fusion.service.records import decode
from fusion.service.worker import _Collector, _State
from fusion.tools.dataset import read_dataset
from fusion.tools.pipeline import Prepared, dataset_datum

ds = read_dataset(sys.argv[1])
n, policy = int(sys.argv[2]), sys.argv[3]
p = Prepared(Config(), ds, (), None, datum=dataset_datum(ds, Config()))
setup = replace(p.setup(), wheel_id=None, vo_position_id=None, camera_id=None)
recs = [r for r in p.records() if type(r).__name__ in ("ImuSample", "GnssFix")]
frames = frames_of(recs, 0.1)
su = setup_json(setup)
sensors = {"imu": su.get("imu_id") or "imu0", "gnss": su.get("gnss_id"), "wheel_speed": None, "vo_position": None,
           "camera": None, "orientation": None, "body_velocity": None}
packed = [(i + 1, [pack_record(decode(r, Config().validation, sensors)) for r in f[1]]) for i, f in enumerate(frames)]
del recs, frames, p
cfg_json = Config().model_dump_json()
col = None
if policy != "automatic":  # the imports frozen, as the service's forkserver does
    gc.collect()
    gc.freeze()
if policy.startswith("collector"):  # as the service's estimator process: full collections between frames
    col = _Collector()
    col.install()
idle = policy == "collector"  # (collector-busy: the interval of a process that never waits for a frame)
pauses = {0: [], 1: [], 2: []}
t0 = [0.0]
def cb(phase, info):
    if phase == "start":
        t0[0] = time.perf_counter()
    else:
        pauses[info["generation"]].append((time.perf_counter() - t0[0]) * 1e3)
sts = [_State("fixed-lag", cfg_json, su, 10.0) for _ in range(n)]
off = [k * len(packed) // (4 * n) for k in range(n)]  # (each session a little further into the drive)
for k, st in enumerate(sts):
    for fr in packed[:off[k]]:
        st.push([fr])
gc.callbacks.append(cb)
rounds = len(packed) - max(off)
def rss_mb():
    return int(open("/proc/self/statm").read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
kept0, rss0 = sum(len(st.filtered) + len(st.smoothed) for st in sts), rss_mb()
c0 = time.process_time()
for j in range(rounds):  # a frame of each session in turn, as one estimator process gets them
    for k, st in enumerate(sts):
        st.push([packed[off[k] + j]])
        st.work_ahead()
    if col is not None and col.due(idle=idle):
        col.run()
cpu = time.process_time() - c0
gc.callbacks.remove(cb)
gc.collect()
kept = sum(len(st.filtered) + len(st.smoothed) for st in sts) - kept0
print(json.dumps({"cpu_per_session_s": cpu / n / (rounds * 0.1), "rounds": rounds, "pauses": pauses,
                  "kb_per_estimate": (rss_mb() - rss0) * 1024 / max(kept, 1),
                  "tracked": len(gc.get_objects()), "frozen": gc.get_freeze_count()}))
"""


@case
def worker_gc() -> None:
    """Garbage collection in a shared estimator process: N fixed-lag sessions' frames in turn (comma2k19), CPython's automatic collections (with and without the imports frozen) against the service's (worker._Collector: full collections between frames of what is not frozen yet, at its idle and its busy interval), side by side: pauses by generation, CPU, memory per estimate."""
    import json
    import statistics
    import subprocess

    src = _comma_source()
    if src is None:
        return
    n = int(_positive("worker_gc", "BENCH_GC_SESSIONS", os.environ.get("BENCH_GC_SESSIONS", "16"), int))
    runs = int(_positive("worker_gc", "BENCH_GC_RUNS", os.environ.get("BENCH_GC_RUNS", "2"), int))
    env = _unredirected_env()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        _convert_comma(src, tmp)
        print(f"  comma2k19 Example_1 (60 s, IMU + GNSS), {n} fixed-lag sessions in one process, a frame of each in "
              f"turn with work_ahead (back to back, no idle); {runs} runs per policy, alternating; pauses = the "
              f"collector's callbacks, wall ms")
        # automatic: CPython's; frozen: the same after a gc.freeze of the imports; collector: the service's,
        # a run every second (a process that has time between frames); collector-busy: every 5 s (one that has none)
        res: dict[str, list] = {"automatic": [], "frozen": [], "collector": [], "collector-busy": []}
        for _ in range(runs):
            for policy in res:
                out = subprocess.run([sys.executable, "-c", _WORKER_GC, str(tmp / "comma"), str(n), policy],
                                     capture_output=True, text=True, cwd=ROOT, env=env, check=True)
                res[policy].append(json.loads(out.stdout.strip().splitlines()[-1]))
        for policy, rs in res.items():
            full = [x for r in rs for x in r["pauses"]["2"]]
            young = [x for r in rs for g in ("0", "1") for x in r["pauses"][g]]
            total = [sum(sum(v) for v in r["pauses"].values()) for r in rs]
            print(f"  {policy:14s}: full collections {len(full) / runs:.0f} a run, pause median "
                  f"{statistics.median(full) if full else float('nan'):.1f} max {max(full, default=float('nan')):.1f} ms; "
                  f"young ones max {max(young, default=float('nan')):.1f} ms; all collections {statistics.median(total):.0f} ms "
                  f"a run; CPU {statistics.median(r['cpu_per_session_s'] for r in rs):.4f} cpu-s per session-second; "
                  f"objects tracked at the end {rs[-1]['tracked']} (frozen {rs[-1]['frozen']}); the process's "
                  f"memory grew {statistics.median(r['kb_per_estimate'] for r in rs):.1f} KB for each estimate its "
                  f"sessions keep (filtered and smoothed)", flush=True)


_SESSION_MEMORY = r"""
import gc, json, os, sys
sys.path.insert(0, os.getcwd())
sys.meta_path = [f for f in sys.meta_path if 'Redirecting' not in type(f).__name__]
from fusion.config import Config
from fusion.estimation.session import open_session
from fusion.tools.dataset import read_dataset
from fusion.tools.pipeline import dataset_datum, dataset_records

ds = read_dataset(sys.argv[1])
estimator, how = sys.argv[2], sys.argv[3]
cfg = Config()
recs = list(dataset_records(ds))
if how == "service":  # the service's estimator process: its _State (a live session, the trajectories it serves)
    from fusion.client import frames_of, setup_json
    from fusion.service.log import pack_record
    from fusion.service.records import decode
    from fusion.service.worker import _State
    from fusion.tools.pipeline import Prepared
    p = Prepared(cfg, ds, (), None, datum=dataset_datum(ds, cfg))
    su = setup_json(p.setup())
    sensors = {"imu": su.get("imu_id") or "imu0", "gnss": su.get("gnss_id"), "wheel_speed": su.get("wheel_id"),
               "vo_position": None, "camera": None, "orientation": None, "body_velocity": None}
    items = [[pack_record(decode(r, cfg.validation, sensors)) for r in f[1]] for f in frames_of(list(p.records()), 0.1)]
    st = _State(estimator, cfg.model_dump_json(), su, 10.0)  # (frames of 0.1 s, as the service gets them)
    push = lambda i, x: st.push([(i + 1, x)])
else:
    items = recs
    s = open_session(estimator, cfg, ds, datum=dataset_datum(ds, cfg), live=how == "live")
    push = lambda i, x: s.push(x)
del recs
def rss_mb():
    return int(open("/proc/self/statm").read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
n = len(items)
marks = {}
for i, x in enumerate(items):
    push(i, x)
    if i + 1 in (n // 4, n):
        gc.collect()
        marks[i + 1] = rss_mb()
print(json.dumps({"rss_quarter_mb": marks[n // 4], "rss_end_mb": marks[n]}))
"""


@case
def session_memory() -> None:
    """Memory a session holds as its drive goes on: a 600 s simulated highway drive (IMU 100 Hz, GNSS 10 Hz, wheel speed 50 Hz), fixed-lag and EKF, the offline session (the service's before live sessions) against the live one and the service's estimator (live session and the trajectories it serves), side by side: RSS growth over the last three quarters per estimate and per session-hour."""
    import json
    import subprocess

    from fusion.sim.config import load_scenario
    from fusion.sim.simulate import simulate
    from fusion.tools.dataset import write_dataset

    seconds = _positive("session_memory", "BENCH_MEMORY_SECONDS", os.environ.get("BENCH_MEMORY_SECONDS", "600"))
    env = _unredirected_env()
    with tempfile.TemporaryDirectory() as tmp:
        ds, _ = simulate(load_scenario("highway", {"duration_s": seconds}), 3)
        folder = write_dataset(ds, Path(tmp) / "highway")
        span = 0.75 * seconds
        print(f"  simulated highway, {seconds:.0f} s, seed 3 (IMU 100 Hz, GNSS 10 Hz, wheel 50 Hz); each run its own "
              f"process; growth = RSS at the end minus at a quarter (after a full collection), over {span:.0f} s of data")
        for est, rate in (("fixed-lag", 10.0), ("ekf", 100.0)):
            base = None
            for how in ("offline", "live", "service"):
                out = subprocess.run([sys.executable, "-c", _SESSION_MEMORY, str(folder), est, how], capture_output=True,
                                     text=True, cwd=ROOT, env=env, check=True)
                r = json.loads(out.stdout.strip().splitlines()[-1])
                mb = r["rss_end_mb"] - r["rss_quarter_mb"]
                per_hour = mb * 3600.0 / span
                base = per_hour if base is None else base
                per = "a keyframe (filtered and smoothed)" if est != "ekf" else "an estimate"
                print(f"  {est:9s} {how:8s}: +{mb:6.1f} MB, {mb * 1024 / (span * rate):5.2f} KB {per} at "
                      f"{rate:.0f} Hz, {per_hour:6.0f} MB a session-hour ("
                      + (f"{per_hour / base:.2f} x offline)" if base > 0 else "offline grew by nothing: no ratio)"),
                      flush=True)


@case
def idle_penalty() -> None:
    """CPU of the same work after an idle gap (this machine runs it slower): a pure-Python unit, then the service estimator's push path paced as live (0.1 s a frame) against back to back."""
    import statistics

    def unit(n: int = 20000) -> int:
        acc = 0
        for i in range(n):
            acc += i * i % 7
        return acc

    import subprocess

    def units(label: str) -> None:
        for gap_ms in (0, 1, 5, 20, 100):
            c0 = time.process_time()
            for _ in range(200):
                unit()
                if gap_ms:
                    time.sleep(gap_ms / 1e3)
            print(f"  {label}, gap {gap_ms:4d} ms: {(time.process_time() - c0) / 200 * 1e3:6.3f} ms CPU a unit", flush=True)

    print("  a pure-Python unit of work (~1 ms) 200 times, each after a sleep of the gap; CPU = process time; this "
          "process pinned to one core")
    core = min(os.sched_getaffinity(0))
    mask = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {core})
    try:
        units("idle core")
        # the same with the core kept from idling: a spinner at the lowest priority (nice 19) on it, which runs only
        # while this process sleeps: the penalty, if it is the core's idle state (the VM's halted vCPU), goes
        spin = subprocess.Popen([sys.executable, "-c", f"import os, time\nos.sched_setaffinity(0, {{{core}}})\n"
                                 "os.nice(19)\nt = time.time()\nwhile time.time() - t < 120: pass"])
        try:
            time.sleep(0.2)
            units("busy core (a nice-19 spinner on it)")
        finally:
            spin.kill()
            spin.wait()
    finally:
        os.sched_setaffinity(0, mask)
    src = _comma_source("(the push-path half skipped: {} not found)")
    if src is None:
        return
    runs = int(os.environ.get("BENCH_IDLE_RUNS", "3"))
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        _convert_comma(src, tmp)
        res = _worker_cpu_runs(tmp / "comma", "30", "0", runs, [("back to back", ROOT, None), ("paced 0.1 s", ROOT, None)],
                               env_of={"paced 0.1 s": {"WORKER_PACE_S": "0.1"}})
        print(f"  the fixed-lag estimator's push path (fusion.service.worker._State), comma2k19 first 30 s, IMU + GNSS, "
              f"in 0.1 s frames, {runs} runs each, alternating:")
        for label, rs in res.items():
            per = [r["cpu_s"] / r["data_s"] for r in rs]
            print(f"  {label:13s}: cpu-s per data-s median {statistics.median(per):.4f} (min {min(per):.4f}); hash "
                  f"{', '.join(sorted(set(r['hash'] for r in rs)))}", flush=True)
        r = res["back to back"][0]
        print(f"  back to back, first run: median push {r['push_ms_median']:.2f} ms of {r['frames']} frames; the 8 "
              f"costliest: " + ", ".join(f"#{i} {ms} ms" for ms, i in r["costliest"]), flush=True)


@case
def isam2_growth() -> None:
    """iSAM2's update cost against the graph's size on a synthetic chain (pose and velocity per keyframe, a position fix every 10): unbounded iSAM2 grows linearly, the time-ordered fixed-lag window stays flat."""
    import gtsam
    from gtsam.symbol_shorthand import V, X

    from fusion.estimation.graph.fixedlag import OrderedFixedLag

    n = int(os.environ.get("BENCH_ISAM2_KEYFRAMES", "6000"))
    nm6, nm3 = gtsam.noiseModel.Isotropic.Sigma(6, 0.1), gtsam.noiseModel.Isotropic.Sigma(3, 0.1)
    step = gtsam.Pose3(gtsam.Rot3.Yaw(0.01), np.array([1.0, 0.0, 0.0]))
    from importlib.metadata import version

    print(f"  {n} keyframes at 10 Hz; gtsam {version('gtsam')}; mean update time [ms] by block of {n // 6} keyframes")
    for label in ("isam2", "fixed-lag 5 s"):
        solver = gtsam.ISAM2(gtsam.ISAM2Params()) if label == "isam2" else OrderedFixedLag(5.0, gtsam.ISAM2Params())
        pose, times = gtsam.Pose3(), []
        for k in range(n):
            g, v, stamps = gtsam.NonlinearFactorGraph(), gtsam.Values(), {X(k): 0.1 * k, V(k): 0.1 * k}
            if k == 0:
                g.add(gtsam.PriorFactorPose3(X(0), pose, nm6))
                g.add(gtsam.PriorFactorPoint3(V(0), np.zeros(3), nm3))
            else:
                pose = pose.compose(step)
                g.add(gtsam.BetweenFactorPose3(X(k - 1), X(k), step, nm6))
                g.add(gtsam.BetweenFactorPoint3(V(k - 1), V(k), np.zeros(3), nm3))
            if k % 10 == 0:
                g.add(gtsam.GPSFactor(X(k), pose.translation(), nm3))
            v.insert(X(k), pose)
            v.insert(V(k), np.zeros(3))
            t0 = time.perf_counter()
            if label == "isam2":
                solver.update(g, v)
            else:
                solver.update(g, v, stamps)
            times.append(time.perf_counter() - t0)
        blocks = [np.mean(times[i:i + n // 6]) * 1e3 for i in range(0, n, n // 6)]
        print(f"  {label:14s}: " + " ".join(f"{b:6.3f}" for b in blocks), flush=True)


@case
def fixed_lag_solver() -> None:
    """graph.fixed_lag_solver (fusion/estimation/graph/fixedlag.py): GTSAM's IncrementalFixedLagSmoother against
    iSAM2 with the window eliminated in time order, side by side in one run: the worker's push path on comma2k19
    (as serve_worker_cpu, CPU per data second, runs alternating), then `fusion run --estimator fixed-lag` (CPU of
    the whole process, start-up included) with ATE on comma2k19, the simulator (120 s) and KITTI 00 (1 fix in 10,
    oracle and default config). BENCH_FLS_RUNS (worker runs per solver, 3), BENCH_FLS_POINTS (run labels)."""
    import json
    import statistics
    import subprocess

    import yaml

    runs = int(os.environ.get("BENCH_FLS_RUNS", "3"))
    pick = os.environ.get("BENCH_FLS_POINTS")
    solvers = ("gtsam", "ordered")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        src = _shared() / "comma2k19_example1"
        data = {}
        if src.exists():
            data["comma"] = _convert_comma(src, tmp)
            for wheel in ("0", "1"):
                res = _worker_cpu_runs(tmp / "comma", "60", wheel, runs,
                                       [(s_, ROOT, {"graph": {"fixed_lag_solver": s_}}) for s_ in solvers])
                for s_, rs in res.items():
                    per = [r["cpu_s"] / r["data_s"] for r in rs]
                    print(f"  worker push, comma2k19 60 s {'IMU+GNSS+wheel' if wheel == '1' else 'IMU+GNSS':14s} {s_:8s}: "
                          f"cpu-s per data-s min {min(per):.4f} median {statistics.median(per):.4f}; "
                          f"{rs[0]['messages']} messages", flush=True)
        subprocess.run([sys.executable, "-m", "fusion.cli", "simulate", "urban-loop", str(tmp / "sim"), "--duration", "120"],
                       check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
        data["sim"] = tmp / "sim"
        _kitti(str(tmp))
        data["k00"] = tmp / "k00"
        oracle = yaml.safe_load(ORACLE_KITTI00.read_text())
        points = [("comma", "comma", {}, 1), ("sim", "sim", {}, 1), ("kitti-oracle", "k00", oracle, 10),
                  ("kitti-default", "k00", {}, 10)]
        rover = _shared() / "planetary_rover"
        if rover.exists() and (not pick or "rover" in pick.split(",")):  # (VO displacements; long: ~5 min)
            subprocess.run([sys.executable, "-m", "fusion.cli", "convert", "planetary-rover", str(rover), str(tmp / "rover")],
                           check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
            data["rover"] = tmp / "rover"
            points.append(("rover", "rover", yaml.safe_load((ROOT / "data" / "configs" / "planetary-rover.yaml")
                                                            .read_text()), 1))
        for label, ds, base, dec in points:
            if pick and label not in pick.split(",") or ds not in data:
                continue
            for s_ in solvers:
                d = json.loads(json.dumps(base))
                d.setdefault("graph", {})["fixed_lag_solver"] = s_
                cfg_path = tmp / f"{label}-{s_}.yaml"
                cfg_path.write_text(yaml.safe_dump(d))
                out = tmp / f"{label}-{s_}"
                cpu, t, ate = _timed_run([sys.executable, "-m", "fusion.cli", "run", str(data[ds]), "--estimator",
                                          "fixed-lag", "--gnss-decimate", str(dec), "--config", str(cfg_path), "--out",
                                          str(out)], out, ROOT)
                print(f"  fusion run {label:14s} {s_:8s}: CPU {cpu:6.1f} s for {t['data_s']:5.0f} s of data, update p50 "
                      f"{t['update_ms_p50']:6.2f} / p99 {t['update_ms_p99']:7.1f} ms, {t['keyframes']} keyframes, "
                      f"{t['recoveries']} recoveries, {t.get('ordered_passes', '-')} ordered passes, ATE "
                      + ", ".join(f"{k} {v:.4f}" for k, v in ate.items()), flush=True)


@case
def serve_kill9() -> None:
    """fusion serve: kill -9 mid-stream and restart, 20 trials: acked records lost, result equal to an uninterrupted run, recovery time."""
    import asyncio
    import random
    import threading

    from fusion.client import Client, frames_of, setup_json
    from fusion.config import Config
    from fusion.core.measurements import Recording
    from fusion.service import log as slog
    from fusion.tools.dataset import Dataset, read_dataset, write_dataset
    from fusion.tools.pipeline import Prepared, dataset_datum, run_dataset
    from fusion.tools.readers import kitti_gtsam

    trials = int(os.environ.get("BENCH_KILL9_TRIALS", "20"))
    rng = random.Random(7)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        ds = kitti_gtsam.convert("default", ROOT / "data" / "kitti00_groundtruth")
        t0 = float(ds.recording.first("imu").stamp_s[1])
        streams = {k: s_.between(t0, t0 + 30.0) for k, s_ in ds.recording.streams.items()}
        write_dataset(Dataset(ds.meta.model_copy(update={"name": "clip", "ground_truth": None}), Recording(streams)),
                      tmp / "clip")
        ref = run_dataset(tmp / "clip", "fixed-lag")
        ref.write(tmp / "ref")
        ref_text = (tmp / "ref" / "filtered.tum").read_text()
        d = read_dataset(tmp / "clip")
        p = Prepared(Config(), d, (), None, datum=dataset_datum(d, Config()))
        frames = frames_of(p.records())
        passed, lost_total, recov, acked_at_kill = 0, 0, [], []
        for k in range(trials):
            port = _free_port()
            data = tmp / f"srv{k}"
            proc, _ = _start_server(data, port)
            c = Client(f"ws://127.0.0.1:{port}", _SERVE_TOKEN)
            sid = c.create_session("fixed-lag", {}, setup_json(p.setup()))
            acks: list[int] = []
            killed = threading.Event()
            box = {}

            def on_message(m):
                if m["type"] == "ack" and not killed.is_set():
                    acks.append(m["durable_seq"])

            def killer(delay=rng.uniform(0.3, 2.2)):
                time.sleep(delay)
                killed.set()
                proc.kill()
                proc.wait()
                box["proc"], box["recovery_s"] = _start_server(data, port)

            th = threading.Thread(target=killer)
            th.start()
            st = asyncio.run(c.stream(sid, frames, speed=12.0, on_message=on_message, reconnect_timeout_s=60))
            th.join()
            entries = slog.read_log(data / "sessions" / sid / "log.bin").entries
            seqs = [e["seq"] for e in entries if e["k"] == "f"]
            acked = max(acks, default=0)
            lost = sum(1 for q in range(1, acked + 1) if q not in set(seqs))
            c.close_session(sid, "none")
            equal = c.trajectory(sid, "filtered") == ref_text
            _stop_server(box["proc"])
            ok = lost == 0 and seqs == list(range(1, len(frames) + 1)) and equal and st.acked == len(frames)
            passed += ok
            lost_total += lost
            recov.append(box["recovery_s"])
            acked_at_kill.append(acked)
        print(f"  {passed}/{trials} trials: every frame logged once, result equal to the uninterrupted run")
        print(f"  acknowledged frames lost: {lost_total}; acked before the kill: {min(acked_at_kill)}..{max(acked_at_kill)}"
              f" of {len(frames)} frames")
        print(f"  restart to /healthz (recovery replays the log): median {np.median(recov):.2f} s, max {max(recov):.2f} s")


def _truth_errors(r, gt):
    """Per trajectory: (t, horizontal error vector (N, 2) against the truth, horizontal 1-sigma or None)."""
    out = {}
    for k, tr in r.trajectories.items():
        e = np.column_stack([tr.p_ned[:, i] - np.interp(tr.t, gt.stamp_s, gt.ned_p_body[:, i]) for i in (0, 1)])
        s = None
        if tr.doc_cov is not None and np.isfinite(tr.doc_cov[:, 0, 0]).all():
            s = np.sqrt(np.maximum(tr.doc_cov[:, 0, 0], tr.doc_cov[:, 1, 1]))
        out[k] = (tr.t, e, s)
    return out


def _fault_cases(t0: float, dur: float) -> dict:
    """name -> (faults, the sensor the health monitor should name or None, ablation); every fault at ``t0``."""
    return {k: ([{**f, "t0_s": f["t0_s"] - 200 + t0, "t1_s": min(f["t1_s"] - 200 + t0, dur)}
                 if f["t0_s"] else {**f, "t1_s": dur} for f in fs], s, ab) for k, (fs, s, ab) in FAULT_CASES.items()}


FAULT_CASES = {  # name -> (faults, the sensor the health monitor should name or None, ablation); at 200 s
    "clean": ([], None, {}),
    "no wheel": ([], None, {"no_wheel": True}),
    "gnss_jump 1 km 5 s": ([{"kind": "gnss_jump", "t0_s": 200, "t1_s": 205, "offset_ned_m": [1000, 0, 0]}], None, {}),
    "gnss_freeze 30 s": ([{"kind": "gnss_freeze", "t0_s": 200, "t1_s": 230}], "gnss0", {}),
    "wheel_stuck 60 s": ([{"kind": "wheel_stuck", "t0_s": 200, "t1_s": 260}], "wheel0", {}),
    "wheel_slip +30 % 30 s": ([{"kind": "wheel_slip", "t0_s": 200, "t1_s": 230, "slip_ratio": 0.3}], "wheel0", {}),
    "imu_spike 50 m/s^2 0.05 s": ([{"kind": "imu_spike", "t0_s": 200, "t1_s": 200.05, "magnitude": 50}], None, {}),
    "clock_jump gnss0 +0.2 s": ([{"kind": "clock_jump", "t0_s": 200, "t1_s": 600, "sensor": "gnss0", "clock_s": 0.2}],
                                None, {}),
    "clock_offset wheel0 0.1 s": ([{"kind": "clock_offset", "t0_s": 0, "t1_s": 600, "sensor": "wheel0",
                                    "clock_s": 0.1}], None, {}),
}


@case
def faults() -> None:
    """Fault table (docs/faults.md): each fault at mid-drive on a simulated urban loop (FAULTS_DURATION_S, default 600 s),
    EKF and isam2: ATE against the clean run, the largest horizontal error in sigmas, when health.csv named the
    sensor; comma2k19 with GNSS cut for 20 s: the wheel + IMU drift at the end of the cut."""
    from fusion.config import Config
    from fusion.estimation.inputs import Ablation
    from fusion.sim.config import load_scenario
    from fusion.sim.simulate import simulate
    from fusion.tools.pipeline import run_dataset

    dur = float(os.environ.get("FAULTS_DURATION_S", "600"))
    t0 = 0.5 * dur
    only = [x for x in os.environ.get("FAULTS_ONLY", "").split(",") if x]  # substrings of the rows' names
    estimators = os.environ.get("FAULTS_ESTIMATORS", "ekf,isam2").split(",")  # e.g. ekf: the EKF rows only
    cfg = Config()
    ref: dict[str, float] = {}
    print(f"  urban loop {dur:g} s, seed 3, faults at {t0:g} s; ATE = SE(3)-aligned RMSE; max z = largest horizontal "
          f"error / 1-sigma (larger axis) from {t0 - 5:g} s on")
    for name, (faults, sensor, ab) in _fault_cases(t0, dur).items():
        if only and name not in ("clean", "no wheel") and not any(o in name for o in only):
            continue
        if name == "no wheel" and only and not any(o in "wheel_stuck" for o in only):
            continue  # the wheel-stuck row's reference only
        if name == "clean" and os.environ.get("FAULTS_NO_CLEAN"):
            continue  # FAULTS_NO_CLEAN=1: e.g. the wheel-stuck row alone (its reference is the run without wheel)
        ds, _ = simulate(load_scenario("urban-loop", {"duration_s": dur, "faults": faults}), 3)
        gt = ds.recording.ground_truth
        for est in estimators:
            r = run_dataset(ds, est, cfg, ablation=Ablation(**ab))
            ates = {k: v["ate"]["rmse"] for k, v in r.metrics.items()}
            errs = _truth_errors(r, gt)
            parts = []
            for k, a in ates.items():
                tkey = "ekf" if k == "ekf" else ("filtered" if k.endswith("filtered") else "smoothed")
                t, e, sg = errs[tkey]
                m = t >= t0 - 5.0
                z = float(np.max(np.hypot(e[m, 0], e[m, 1]) / sg[m])) if sg is not None and m.any() else float("nan")
                if name == "clean":
                    ref[k] = a
                if name == "no wheel":
                    ref[k + " no wheel"] = a
                base = ref.get(k + " no wheel" if name.startswith("wheel_stuck") else k, float("nan"))
                parts.append(f"{k} ATE {a:.3f} m ({a / base:.2f}x {'no-wheel' if name.startswith('wheel_stuck') else 'clean'})"
                             f", max z {z:.2f}")
            det = ""
            if sensor is not None:
                ev = [h.t for h in r.health if any(x.startswith(f"{sensor} EXCLUDED") for x in h.events) and h.t >= t0]
                det = f"; {sensor} EXCLUDED after {ev[0] - t0:.2f} s" if ev else f"; {sensor} never EXCLUDED"
                if name.startswith("gnss_freeze"):  # detectable once the truth has left where the position froze
                    k0 = int(np.searchsorted(gt.stamp_s, t0))
                    moved = np.hypot(*(gt.ned_p_body[k0:, :2] - gt.ned_p_body[k0, :2]).T) > 0.1
                    t_mv = float(gt.stamp_s[k0 + int(np.argmax(moved))]) if moved.any() else float("nan")
                    ref_ = [u.t for u in r.updates if u.sensor == "gnss" and u.reason == "frozen" and u.t >= t0]
                    det += (f" (detectable, the truth 0.1 m from where it froze, at +{t_mv - t0:.2f} s: EXCLUDED "
                            f"{ev[0] - t_mv if ev else float('nan'):.2f} s after that, the first repeat refused "
                            f"{ref_[0] - t_mv if ref_ else float('nan'):.2f} s after it)")
            print(f"  {name:28s} {est:5s}: " + "; ".join(parts) + det, flush=True)
    comma = _shared() / "comma2k19_example1"
    if os.environ.get("FAULTS_COMMA", "1") == "0":
        return  # FAULTS_COMMA=0: the simulated rows only
    if not comma.is_dir():
        print("  comma2k19: not found")
        return
    from fusion.tools.convert import convert

    ds, _ = convert("comma2k19", comma)
    if True:
        gt = ds.recording.ground_truth
        imu0 = float(ds.recording.first("imu").stamp_s[0])
        for a in (20.0, 30.0):
            for est in estimators:
                r = run_dataset(ds, est, cfg, ablation=Ablation(gnss_outages=((a, a + 20.0),)))
                for key, (t, e, _) in _truth_errors(r, gt).items():
                    if key == "smoothed":
                        continue  # the smoother uses the fixes after the cut
                    i0, i1 = np.searchsorted(t, imu0 + a), np.searchsorted(t, imu0 + a + 20.0) - 1
                    d = e[i1] - e[i0]
                    print(f"  comma2k19 GNSS cut {a:g}-{a + 20:g} s, {est} {key}: horizontal drift at the end of the "
                          f"cut {float(np.hypot(*d)):.2f} m (error {float(np.hypot(*e[i0])):.2f} m at its start, "
                          f"{float(np.hypot(*e[i1])):.2f} m at its end)", flush=True)


@case
def tune_real() -> None:
    """`fusion tune` (noise from the data alone) + `fusion compare` with the tuned config, default config and NO
    data/configs, on KITTI 00 (1 fix in 10, every fix), comma2k19 and the rover: docs/tuning.md's table and cost."""
    _tune_real([])


@case
def tune_real_graph() -> None:
    """`tune_real` with `fusion tune --imu-noise graph` (the IMU noise scale by the graph's own likelihood;
    KITTI 00's graph runs over its first 120 s, `--graph-span 120`, the rover's over 30 s); the rover with its data/configs file
    (its speed, not tuned on the truth). docs/tuning.md."""
    _tune_real(["--imu-noise", "graph"], {"k00": ["--graph-span", "120"], "rover": ["--graph-span", "30"]},
               {"rover": ROOT / "data" / "configs" / "planetary-rover.yaml"})


@case
def tune_kitti_keyframes() -> None:
    """KITTI 00, 1 fix in 10, default config + `fusion tune --imu-noise graph --graph-span 120` (issue 17), then
    `fusion run --estimator isam2` with the tuned config at the keyframe grid of 10 Hz (the default), 2 Hz and
    10 Hz with grid keyframes skipped on straights (`graph.keyframe_max_interval_s` 0.5 and 1 s): CPU of the
    whole `fusion run` process (user + system, start-up included) and of the start-up alone (`fusion run
    --help`), keyframes, update p99, ATE 3-D (horizontal). `BENCH_TUNE_ARGS` replaces the tune options
    (e.g. "--imu-noise graph --graph-span 120")."""
    import json
    import shlex
    import subprocess

    import yaml

    def fusion(*args) -> float:
        c0 = _child_cpu_s()
        subprocess.run([sys.executable, "-m", "fusion.cli", *map(str, args)], check=True, cwd=ROOT,
                       stdout=subprocess.DEVNULL)
        return _child_cpu_s() - c0

    tune_args = shlex.split(os.environ.get("BENCH_TUNE_ARGS", "--imu-noise graph --graph-span 120"))
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        _kitti(str(tmp))
        tuned = tmp / "tuned.yaml"
        cpu = fusion("tune", tmp / "k00", "--out", tuned, "--gnss-decimate", "10", *tune_args)
        rep = json.loads((tmp / "tune_report.json").read_text())
        print(f"  tune {' '.join(tune_args)}: {cpu:.0f} s CPU, {rep.get('graph_runs', 0)} graph runs")
        for e in rep["estimates"]:
            print(f"    {e['key']:40s} {e['before']:10.4g} -> {e['value']:10.4g} (+-{100 * e['rel_sigma']:.0f} %)")
        start = fusion("run", "--help")
        print(f"  start-up (fusion run --help): {start:.1f} s CPU")
        for label, graph in (("10 Hz grid (default)", {}), ("2 Hz grid", {"keyframe_rate_hz": 2.0}),
                             ("10 Hz, skipped on straights up to 0.5 s", {"keyframe_max_interval_s": 0.5}),
                             ("10 Hz, skipped on straights up to 1 s", {"keyframe_max_interval_s": 1.0})):
            d = yaml.safe_load(tuned.read_text())
            d["graph"].update(graph)
            cfg = tmp / "run.yaml"
            cfg.write_text(yaml.safe_dump(d))
            out = tmp / "run"
            cpu = fusion("run", tmp / "k00", "--config", cfg, "--gnss-decimate", "10", "--out", out, "--force")
            run = json.loads((out / "run.json").read_text())["timing"]
            m = json.loads((out / "metrics.json").read_text())
            sm, fi = m["isam2"], m["isam2-filtered"]
            print(f"  {label:40s}: {cpu:5.1f} s CPU ({run['data_s'] / cpu:5.1f}x real time; without start-up "
                  f"{run['data_s'] / max(cpu - start, 1e-9):5.1f}x), {run['keyframes']} keyframes, update p99 "
                  f"{run['update_ms_p99']:.0f} ms (wall); smoothed {sm['ate']['rmse']:.3f} "
                  f"({sm['ate']['horizontal']['rmse']:.3f}) m, filtered {fi['ate']['rmse']:.3f} "
                  f"({fi['ate']['horizontal']['rmse']:.3f}) m")


@case
def kitti_realtime() -> None:
    """KITTI 00, 1 fix in 10 (issue 17's >= 100x real time): `fusion tune --imu-noise graph --graph-span 120` once
    from the default config (or the config BENCH_TUNED names), then `fusion run --estimator isam2` with it,
    today's tree and BENCH_REALTIME_BEFORE's (a commit, default the main before the per-sample and per-keyframe
    cuts) side by side, interleaved BENCH_REPEAT times (default 5): the run's own real-time factor (data seconds
    over the session's wall time, run.json: reading and start-up excluded), the process's CPU, keyframes and the
    ATE. The best round (the shortest wall) is the least disturbed figure on a shared machine; the ratio is of those.
    `BENCH_REALTIME_RATES` (Hz, comma-separated) also runs the tuned config at those grid rates."""
    import subprocess

    import yaml

    from fusion.config import load_config
    from fusion.errors import FusionError

    before = os.environ.get("BENCH_REALTIME_BEFORE", "2ac39c5")
    repeat = _positive("kitti_realtime", "BENCH_REPEAT", os.environ.get("BENCH_REPEAT", "5"), int)
    rates = [_positive("kitti_realtime", "BENCH_REALTIME_RATES", r)
             for r in filter(None, os.environ.get("BENCH_REALTIME_RATES", "").split(","))]
    given = os.environ.get("BENCH_TUNED")
    if given:
        try:
            load_config(given)
        except FusionError as exc:
            raise SystemExit(f"kitti_realtime: BENCH_TUNED: {exc}") from None
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        _kitti(str(tmp))
        tuned = Path(given) if given else tmp / "tuned.yaml"
        if not given:
            c0 = _child_cpu_s()
            subprocess.run([sys.executable, "-m", "fusion.cli", "tune", str(tmp / "k00"), "--out", str(tuned),
                            "--gnss-decimate", "10", "--imu-noise", "graph", "--graph-span", "120"],
                           check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
            print(f"  tune: {_child_cpu_s() - c0:.0f} s CPU")
        rate = load_config(tuned).graph.keyframe_rate_hz
        configs = [(f"tuned ({rate:.3g} Hz grid)", tuned)]
        for r in rates:
            d = yaml.safe_load(tuned.read_text()) or {}
            d.setdefault("graph", {})["keyframe_rate_hz"] = r
            path = tmp / f"rate-{r:g}.yaml"
            path.write_text(yaml.safe_dump(d))
            configs.append((f"tuned, {r:.3g} Hz grid", path))
        print(f"  {repeat} rounds, the trees interleaved; x rt = data seconds / session wall (run.json)")
        with _worktree(before, tmp / "before") as old:
            trees = [("now", ROOT)] + ([(before, old)] if old is not None else [])
            for label, cfg in configs:
                res: dict[str, list] = {name: [] for name, _ in trees}
                for _ in range(repeat):
                    for name, root in trees:
                        out = tmp / "run"
                        cmd = [sys.executable, "-c", _RUN_FROM.format(root=str(root)), "run", str(tmp / "k00"),
                               "--estimator", "isam2", "--gnss-decimate", "10", "--config", str(cfg), "--out",
                               str(out), "--force"]
                        cpu, t, ate = _timed_run(cmd, out, root)
                        res[name].append((t["realtime_factor"], t["wall_s"], cpu, t["keyframes"], ate))
                best = {}
                for name, rows in res.items():
                    rt = sorted(r[0] for r in rows)
                    best[name] = rt[-1]
                    kf, ate = rows[0][3], rows[0][4]
                    print(f"  {label:24s} {name:8s}: {rt[-1]:6.1f}x real time at best (median {rt[len(rt) // 2]:5.1f}x; "
                          f"session wall {min(r[1] for r in rows):.2f} s), process CPU {min(r[2] for r in rows):.1f} s, "
                          f"{kf} keyframes, ATE isam2 {ate.get('isam2', float('nan')):.3f} m, filtered "
                          f"{ate.get('isam2-filtered', float('nan')):.3f} m", flush=True)
                if len(best) == 2:
                    print(f"  {label:24s} now / {before}: {best['now'] / best[before]:.2f}x")


@case
def kitti_segments() -> None:
    """KITTI 00, 1 fix in 10 (issue 17): where along the drive the smoothed (isam2) error is, for the default
    config + `fusion tune --imu-noise graph --graph-span 120` and for the ORACLE config (upper bound): the ATE
    (3-D, horizontal, vertical) over the whole drive, its first 92 s (from the first IMU sample: what a start
    92 s in left out) and the rest, the rest aligned on its own, and per 60 s window, all under the whole
    trajectory's SE(3) alignment. `BENCH_TUNE_ARGS` replaces the tune options; `BENCH_TUNED=FILE` uses a tuned
    config already written (its `fusion tune` is then skipped)."""
    import shlex
    import subprocess

    from fusion.core import metrics as M
    from fusion.tools.tum import read_tum

    def fusion(*args) -> float:
        c0 = _child_cpu_s()
        subprocess.run([sys.executable, "-m", "fusion.cli", *map(str, args)], check=True, cwd=ROOT,
                       stdout=subprocess.DEVNULL)
        return _child_cpu_s() - c0

    def rms(e):
        return (float(np.sqrt(np.mean(np.sum(e**2, 1)))), float(np.sqrt(np.mean(np.sum(e[:, :2] ** 2, 1)))),
                float(np.sqrt(np.mean(e[:, 2] ** 2))))

    tune_args = shlex.split(os.environ.get("BENCH_TUNE_ARGS", "--imu-noise graph --graph-span 120"))
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        _kitti(str(tmp))
        ds = tmp / "k00"
        tuned = Path(os.environ["BENCH_TUNED"]) if os.environ.get("BENCH_TUNED") else tmp / "tuned.yaml"
        if not os.environ.get("BENCH_TUNED"):
            cpu = fusion("tune", ds, "--out", tuned, "--gnss-decimate", "10", *tune_args)
            print(f"  fusion tune {' '.join(tune_args)}: {cpu:.0f} s CPU")
        imu_t0 = float(np.loadtxt(ds / "imu.csv", delimiter=",", skiprows=1, max_rows=1, usecols=0))
        tr, pr, qr = read_tum(ds / "ground_truth.tum")
        for label, cfg in (("default + fusion tune", tuned), ("ORACLE (upper bound)", ORACLE_KITTI00)):
            out = tmp / "run"
            cpu = fusion("run", ds, "--config", cfg, "--gnss-decimate", "10", "--estimator", "isam2", "--out", out,
                         "--force")
            for stem in ("trajectory", "filtered"):
                te, pe, qe = read_tum(out / f"{stem}.tum")
                a = M.associate(te, pe, qe, tr, pr, qr, 0.15)
                e = a.ref_p - M.alignment(a, "se3").apply(a.est_p)
                rel = a.t - imu_t0
                late = te - imu_t0 >= 92.0
                b = M.associate(te[late], pe[late], qe[late], tr, pr, qr, 0.15)
                own = M.ate(b, M.alignment(b, "se3"))
                name = "smoothed" if stem == "trajectory" else "filtered"
                print(f"  {label}, {name} ({cpu:.0f} s CPU; first pose {rel[0]:.1f} s after the first IMU sample): "
                      "ATE 3-D / horizontal / vertical [m]")
                print("    whole drive      %6.3f %6.3f %6.3f" % rms(e))
                print("    first 92 s       %6.3f %6.3f %6.3f" % rms(e[rel < 92.0]))
                print("    after 92 s       %6.3f %6.3f %6.3f" % rms(e[rel >= 92.0]))
                print(f"    after 92 s, aligned on its own: {own['rmse']:.3f} {own['horizontal']['rmse']:.3f} "
                      f"{own['vertical']['rmse']:.3f}")
                for w0 in range(0, int(rel[-1]) + 1, 60):
                    m = (rel >= w0) & (rel < w0 + 60)
                    if m.any():
                        print(f"    {w0:3d}-{w0 + 60:3d} s       %6.3f %6.3f %6.3f" % rms(e[m]))


@case
def kitti_graph_likelihood() -> None:
    """KITTI 00, 1 fix in 10: the graph's -ln L of its filtered GNSS predictions (the `--imu-noise graph`
    likelihood, no ground truth) over the WHOLE drive, for the IMU noise of a tuned config (`BENCH_TUNED`,
    required: e.g. the `fusion tune --imu-noise graph --graph-span 120` output) times each scale of
    `BENCH_SCALES` (default 1,2.73,5,10,20,40); then `fusion run --estimator isam2` at the most likely scale
    and its ATE (the truth read only there, to measure)."""
    import json
    import subprocess

    import yaml

    from fusion.config import load_config
    from fusion.estimation.inputs import Ablation
    from fusion.estimation.tune import graph_nll, scale_imu
    from fusion.tools.pipeline import prepare
    from fusion.tools.tune import graph_runner

    tuned = Path(os.environ["BENCH_TUNED"])
    scales = [float(x) for x in os.environ.get("BENCH_SCALES", "1,2.73,5,10,20,40").split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        _kitti(str(tmp))
        p = prepare(tmp / "k00", load_config(tuned), Ablation(gnss_decimate=10))
        run = graph_runner(p, None)
        best = (math.inf, 1.0)
        for k in scales:
            t0 = time.process_time()
            pred = run(scale_imu(p.cfg, k))
            v, n = graph_nll(pred) if pred is not None else (math.inf, 0)
            print(f"  IMU noise x {k:g} the tuned config's: -ln L {v:.1f} over {n} fixes ({time.process_time() - t0:.0f} s CPU)")
            best = min(best, (v, k))
        d = yaml.safe_load(tuned.read_text())
        for key in ("accelerometer_noise_density", "accelerometer_random_walk", "gyroscope_noise_density",
                    "gyroscope_random_walk"):
            d["sensors"]["imu"][key] *= best[1]
        cfg = tmp / "best.yaml"
        cfg.write_text(yaml.safe_dump(d))
        out = tmp / "run"
        subprocess.run([sys.executable, "-m", "fusion.cli", "run", tmp / "k00", "--config", cfg, "--gnss-decimate",
                        "10", "--estimator", "isam2", "--out", out], check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
        m = json.loads((out / "metrics.json").read_text())
        for name in ("isam2", "isam2-filtered"):
            a = m[name]["ate"]
            print(f"  x {best[1]:g}: {name} ATE {a['rmse']:.3f} ({a['horizontal']['rmse']:.3f}) m, vertical "
                  f"{a['vertical']['rmse']:.3f} m")


@case
def kitti_tune_refine() -> None:
    """KITTI 00, 1 fix in 10 (BENCH_TUNE_DECIMATE), default config: `fusion tune --imu-noise graph --graph-span 120`.

    `BENCH_TUNE_DECIMATE` 1: every fix; `BENCH_TUNE_ARGS` appended to the tune, e.g. `--no-graph-refine`. It
    prints the tune's wall and CPU (user+sys of the child), the tuned values and the graph's -ln L curve; then
    `fusion compare --estimators ekf,isam2` (the truth read only there)."""
    import json
    import resource
    import subprocess

    def fusion(*args) -> tuple[float, float]:
        r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "fusion.cli", *map(str, args)], check=True, cwd=ROOT,
                       stdout=subprocess.DEVNULL)
        r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        return time.perf_counter() - t0, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)

    extra = os.environ.get("BENCH_TUNE_ARGS", "").split()
    decimate = os.environ.get("BENCH_TUNE_DECIMATE", "10")  # 1: every fix
    print(f"  KITTI 00, 1 fix in {decimate}")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        fusion("convert", "kitti-gtsam", "default", tmp / "k00", "--ground-truth", ROOT / "data" / "kitti00_groundtruth")
        tuned = tmp / "T.yaml"
        wall, cpu = fusion("tune", tmp / "k00", "--out", tuned, "--gnss-decimate", decimate, "--imu-noise", "graph",
                           "--graph-span", "120", *extra)
        rep = json.loads(tuned.with_name("tune_report.json").read_text())
        print(f"  tune {wall:.0f} s wall, {cpu:.0f} s CPU ({rep.get('graph_runs', 0)} graph runs)")
        for n in rep["notes"]:
            if n.startswith("graph tune") and "-ln L by scale" in n:
                print(f"    {n.split(':')[0]}: {n.rsplit(';', 1)[-1].strip()}")
        for c in rep.get("graph_curve", []):
            print(f"    graph -ln L, {c['parameter']} x {c['scale']:8.3g}: {c['neg_log_likelihood']:.1f} ({c['fixes']} fixes)")
        for e in rep["estimates"]:
            if e["key"].startswith(("sensors.imu.", "sensors.gnss.", "graph.")):
                print(f"    {e['key']:40s} {e['before']:10.4g} -> {e['value']:10.4g} (+-{100 * e['rel_sigma']:.0f} %)")
        out = tmp / "cmp"
        wall, cpu = fusion("compare", tmp / "k00", "--config", tuned, "--out", out, "--gnss-decimate", decimate,
                           "--estimators", "ekf,isam2")
        print(f"  compare {wall:.0f} s wall, {cpu:.0f} s CPU")
        metrics = json.loads((out / "metrics.json").read_text())
        truth_s = metrics.get("summary", {}).get("truth_s", math.nan)
        for name, m in metrics.items():
            if name == "summary":
                continue
            c = m.get("consistency", {}).get("position_horizontal", {})
            print(f"    {name:20s} ATE {m['ate']['rmse']:6.3f} ({m['ate']['horizontal']['rmse']:.3f}) m, NEES "
                  f"{c.get('mean', float('nan')):.2f}, covered {m.get('duration_s', math.nan):.0f} s of {truth_s:.0f} s")


def _tune_real(tune_args: list, per_dataset: dict | None = None, base: dict | None = None) -> None:
    import json
    import subprocess

    def fusion(*args) -> float:
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "fusion.cli", *map(str, args)], check=True, cwd=ROOT,
                       stdout=subprocess.DEVNULL)
        return time.perf_counter() - t0

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        fusion("convert", "kitti-gtsam", "default", tmp / "k00", "--ground-truth", ROOT / "data" / "kitti00_groundtruth")
        runs = [("KITTI 00, 1 fix in 10", "k00", ["--gnss-decimate", "10"], []),
                ("KITTI 00, every fix", "k00", [], [])]
        for fmt, src, name, align in (("comma2k19", "comma2k19_example1", "comma", ["--align", "posyaw"]),
                                      ("planetary-rover", "planetary_rover", "rover", [])):
            if (_shared() / src).exists():
                fusion("convert", fmt, _shared() / src, tmp / name)
                runs.append((name, name, [], align))
        for k, (title, ds, inputs, align) in enumerate(runs):
            tuned = tmp / f"t{k}.yaml"
            cfg = ["--config", base[ds]] if base and ds in base else []
            wall = fusion("tune", tmp / ds, "--out", tuned, *inputs, *cfg, *tune_args,
                          *(per_dataset or {}).get(ds, []))
            rep = json.loads(tuned.with_name("tune_report.json").read_text())
            out = tmp / f"c{k}"
            fusion("compare", tmp / ds, "--config", tuned, "--out", out, *inputs, *align)
            print(f"  {title}: tune {wall:.1f} s wall ({rep['likelihood_evaluations']} EKF runs, "
                  f"{rep.get('graph_runs', 0)} graph runs, {rep['wall_s']:.1f} s in the tuner)")
            for c in rep.get("graph_curve", []):
                print(f"    graph -ln L, {c['parameter']} x {c['scale']:8.3g}: {c['neg_log_likelihood']:.1f} "
                      f"({c['fixes']} fixes)")
            for e in rep["estimates"]:
                print(f"    {e['key']:40s} {e['before']:10.4g} -> {e['value']:10.4g} (+-{100 * e['rel_sigma']:.0f} %)")
            for s_, b in rep["nis_before"].items():
                a = rep["nis_after"].get(s_, {})
                print(f"    NIS {s_:14s} {b['mean_nis']:.3f} -> {a.get('mean_nis', float('nan')):.3f} (dof {b['dof']:.0f})")
            metrics = json.loads((out / "metrics.json").read_text())
            for name, m in metrics.items():
                if name == "summary":
                    continue
                c = m.get("consistency", {}).get("position_horizontal", {})
                print(f"    {name:20s} ATE {m['ate']['rmse']:6.2f} ({m['ate']['horizontal']['rmse']:.2f}) m, NEES "
                      f"{c.get('mean', float('nan')):.2f}, covered {m.get('coverage', {}).get('share', float('nan'))}, "
                      f"{m['timing']['wall_s']:.1f} s wall")



@case
def imu_faults() -> None:
    """Redundant IMU (docs/faults.md): simulated 10-min urban loop with imu0 + imu1, seed 1: imu0 stuck 100 s,
    a 0.5 m/s^2 accelerometer bias step on imu0, both IMUs lost 10 s (with and without a GNSS outage then);
    ATE against the clean run and the time until health.csv names the unit."""
    from fusion.config import Config
    from fusion.core.metrics import evaluate
    from fusion.sim.config import load_scenario
    from fusion.sim.simulate import simulate
    from fusion.tools.pipeline import run_dataset

    def ate_h(tr, gt):
        return evaluate(tr.t, tr.p_ned, tr.q_wxyz, gt.stamp_s, gt.ned_p_body, gt.ned_q_body,
                        align="se3")["ate"]["horizontal"]["rmse"]

    def named_after(r, unit: str, t0: float) -> float:
        rows = [h.t for h in r.health if h.t >= t0 - 1e-6 and any(x.startswith(unit + " ") for x in h.reasons)]
        return rows[0] - t0 if rows else math.nan

    def err_at(tr, gt, t):
        i = int(np.argmin(np.abs(tr.t - t)))
        j = int(np.argmin(np.abs(gt.stamp_s - tr.t[i])))
        return float(np.linalg.norm(tr.p_ned[i, :2] - gt.ned_p_body[j, :2]))

    import math

    base = {"imu": {"second_imu": True}}
    gap = (324.0, 334.0)  # driving into a turn
    cases = [("clean", {}, None),
             ("imu0 stuck 100 s", {"faults": [{"kind": "imu_stuck", "sensor": "imu0", "t0_s": 200, "t1_s": 300}]}, 200.0),
             ("imu0 accel bias step 0.5 m/s^2", {"faults": [{"kind": "imu_bias_step", "sensor": "imu0", "t0_s": 200,
                                                              "t1_s": 600, "magnitude": 0.5}]}, 200.0),
             ("both IMUs lost 10 s + GNSS outage", {"faults": [{"kind": "imu_dropout", "sensor": u, "t0_s": gap[0],
                                                                "t1_s": gap[1]} for u in ("imu0", "imu1")],
                                                    "gnss": {"outages": [{"t0_s": gap[0], "t1_s": gap[1]}]}}, None),
             ("both IMUs lost 10 s", {"faults": [{"kind": "imu_dropout", "sensor": u, "t0_s": gap[0], "t1_s": gap[1]}
                                                  for u in ("imu0", "imu1")]}, None)]
    # IMU_FAULTS_CASES=0,1 runs only those cases (two processes on a loaded machine)
    pick = os.environ.get("IMU_FAULTS_CASES")
    if pick:
        cases = [c for i, c in enumerate(cases) if str(i) in pick.split(",")]
    clean: dict[str, float] = {}
    for label, over, t_fault in cases:
        ds, m = simulate(load_scenario("urban-loop", {**base, **over}), 1)
        gt = ds.recording.ground_truth
        t0 = float(gt.stamp_s[0])
        print(f"  {label}")
        runs = [("ekf", "ekf", True), ("isam2", "smoothed", True)]
        if label == "clean" and os.environ.get("IMU_FAULTS_SINGLE"):
            runs += [("ekf", "ekf", False), ("isam2", "smoothed", False)]
        for est, key, use_all in runs:
            cfg = Config.model_validate({"preprocess": {"imu": {"redundancy": {"use_all_imus": use_all}}}})
            r = run_dataset(ds, est, cfg)
            a = ate_h(r.trajectories[key], gt)
            line = f"    {est:5s} {key:8s} {'imu0+imu1' if use_all else 'imu0 only'}: ATE h {a:.3f} m"
            if label == "clean" and use_all:
                clean[est] = a
            elif use_all and est in clean:
                line += f" ({100 * (a / clean[est] - 1):+.1f} % against clean)"
            if t_fault is not None:
                line += f"; health.csv names imu0 after {named_after(r, 'imu0', t0 + t_fault):.2f} s"
            if "lost" in label:
                driven = float(np.diff(np.interp(gap, m.t, m.distance))[0])
                tr = r.trajectories["ekf" if est == "ekf" else "filtered"]
                e0, e1 = err_at(tr, gt, t0 + gap[0]), err_at(tr, gt, t0 + gap[1])
                dr = [h for h in r.health if t0 + gap[0] <= h.t <= t0 + gap[1] and h.state == "DEAD_RECKONING"]
                line += (f"; causal error {e0:.2f} -> {e1:.2f} m over {driven:.0f} m = {100 * (e1 - e0) / driven:.2f} % "
                         f"of the distance; ends at {tr.t[-1] - t0:.0f} s; DEAD_RECKONING rows in the gap: {len(dr)}")
            print(line + f"; {r.timing['wall_s']:.0f} s wall", flush=True)


@case
def before_start() -> None:
    """The smoothed stretch before the start (graph.smooth_before_start): isam2 smoothed ATE without it and
    with several graph.before_start_unaided_s, on the 60 s simulated loop and on KITTI 00 (1 fix in 10, the
    oracle config's noise); the horizontal error before the start and after it, no alignment."""
    from fusion.config import Config
    from fusion.core.metrics import evaluate
    from fusion.estimation.inputs import Ablation
    from fusion.sim.config import load_scenario
    from fusion.sim.simulate import simulate
    from fusion.tools.pipeline import run_dataset

    def row(name, ds, cfg, ab, settings):
        gt = ds.recording.ground_truth
        for label, over in settings:
            c = cfg.model_copy(update={"graph": cfg.graph.model_copy(update=over)})
            r = run_dataset(ds, "isam2", c, ablation=ab)
            tr = r.trajectories["smoothed"]
            m = evaluate(tr.t, tr.p_ned, tr.q_wxyz, gt.stamp_s, gt.ned_p_body, gt.ned_q_body, align="se3")
            p = np.column_stack([np.interp(tr.t, gt.stamp_s, gt.ned_p_body[:, i]) for i in range(2)])
            e = np.linalg.norm(tr.p_ned[:, :2] - p, axis=1)
            b = tr.t < r.init_t - 1e-9
            rms = lambda x: float(np.sqrt(np.mean(x ** 2))) if len(x) else float("nan")  # noqa: E731
            print(f"  {name:24s} {label:22s} ATE {m['ate']['rmse']:7.3f} m, covered {m['duration_s']:6.1f} s, "
                  f"{int(b.sum()):4d} estimates before the start; horizontal error (no alignment) before "
                  f"{rms(e[b]):6.3f} m, after {rms(e[~b]):6.3f} m")

    settings = [("off", {"smooth_before_start": False}), ("unaided 1 s (default)", {}),
                ("unaided 2 s", {"before_start_unaided_s": 2.0}), ("unaided unlimited", {"before_start_unaided_s": 1e9})]
    ds, _ = simulate(load_scenario("urban-loop", {"duration_s": 60.0, "wheel": {"enabled": False}}), 2)
    row("simulation 60 s, seed 2", ds, Config(), Ablation(), settings[:2])
    with tempfile.TemporaryDirectory() as tmp:
        kds, kcfg = _kitti(tmp)
        row("KITTI 00 1 in 10, oracle", kds, kcfg, Ablation(gnss_decimate=10), settings)


def main(argv: list[str]) -> int:
    selected = [n for n in CASES if not argv or any(a in n for a in argv)]
    print(f"machine: {platform.machine()} {platform.processor() or ''}, {platform.python_implementation()} "
          f"{platform.python_version()}, numpy {np.__version__}")
    for name in selected:
        print(f"[{name}] {CASES[name].__doc__.strip().splitlines()[0]}")
        CASES[name]()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
