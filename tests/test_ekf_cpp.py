"""The C++ EKF (fusion/rt) against the numpy EKF (fusion/estimation/ekf.py), the independent implementation:
same trajectory to 1e-9, same update records, no heap allocation after initialisation (docs/realtime-ekf.md)."""

from __future__ import annotations

import dataclasses
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from fusion.config import Config, EkfBackend
from fusion.errors import ConfigError
from fusion.estimation import ekf_cpp
from fusion.estimation.ekf import EkfSensorFusion
from fusion.estimation.ekf_runner import run_ekf
from fusion.estimation.inputs import VoPositionObs, prepare_inputs, vo_displacements

ROOT = Path(__file__).resolve().parent.parent
WHY = ekf_cpp.unavailable_reason()
needs_cpp = pytest.mark.skipif(bool(WHY), reason=WHY or "C++ EKF available")
needs_gxx = pytest.mark.skipif(shutil.which("g++") is None, reason="g++ is not installed: the C++ test programs "
                               "cannot be built")
TOL = 1e-9


def _runs(inputs, cfg: Config):
    """The same run on the python backend, the C++ batch runner and the Python loop driving the C++ filter."""
    out = {}
    for name, backend, batch in (("python", "python", True), ("cpp", "cpp", True), ("cpp-stepwise", "cpp", False)):
        out[name] = run_ekf(inputs, cfg.ekf.model_copy(update={"backend": EkfBackend(backend)}), batch=batch)
    return out


def _assert_equal(runs) -> None:
    ref = runs["python"]
    a = ref.trajectories["ekf"]
    for name in ("cpp", "cpp-stepwise"):
        r = runs[name]
        b = r.trajectories["ekf"]
        assert len(a) == len(b) > 100
        np.testing.assert_array_equal(a.t, b.t)
        np.testing.assert_allclose(b.doc_state[:, :2], a.doc_state[:, :2], rtol=0, atol=TOL, err_msg=name)
        np.testing.assert_allclose(b.p_ned, a.p_ned, rtol=0, atol=TOL, err_msg=name)
        np.testing.assert_allclose(b.v_ned, a.v_ned, rtol=0, atol=TOL, err_msg=name)
        np.testing.assert_allclose(b.q_wxyz, a.q_wxyz, rtol=0, atol=TOL, err_msg=name)
        np.testing.assert_allclose(b.doc_cov, a.doc_cov, rtol=1e-9, atol=1e-12, err_msg=name)
        assert len(r.updates) == len(ref.updates)
        for u, v in zip(ref.updates, r.updates):
            assert (u.t, u.sensor, u.dof, u.accepted, u.reason, len(u.innovation)) == \
                   (v.t, v.sensor, v.dof, v.accepted, v.reason, len(v.innovation)), (name, u, v)
            np.testing.assert_allclose(v.innovation, u.innovation, rtol=0, atol=TOL)
            assert np.isnan(u.nis) == np.isnan(v.nis)
            if np.isfinite(u.nis):
                assert abs(u.nis - v.nis) <= TOL * max(1.0, abs(u.nis)), (name, u, v)
        assert r.notes == ref.notes


# ------------------------------------------------------------------------------------------ whole runs
@pytest.fixture(scope="module")
def kitti00_runs(kitti00_dataset):
    from fusion.tools.dataset import read_dataset

    cfg = Config()  # the default config: C++ against Python
    inputs = prepare_inputs(read_dataset(kitti00_dataset, cfg.validation), cfg)
    if WHY:
        return {"python": run_ekf(inputs, cfg.ekf.model_copy(update={"backend": EkfBackend.PYTHON}))}
    return _runs(inputs, cfg)


@needs_cpp
@pytest.mark.realdata
def test_kitti00_every_fix_cpp_equals_python(kitti00_runs):
    """KITTI 00, every GNSS fix and the non-holonomic constraint at 10 Hz (46,767 IMU steps): batch and
    stepwise C++ equal the numpy EKF to 1e-9 m / rad / m/s (measured 2e-13), every record equal."""
    runs = kitti00_runs
    _assert_equal(runs)
    kinds = {(u.sensor, u.accepted) for u in runs["python"].updates}
    assert {("gnss", True), ("nonholonomic", True)} <= kinds
    assert runs["cpp"].timing["imu_steps"] == runs["python"].timing["imu_steps"] > 40000


@pytest.fixture(scope="module")
def simulated():
    """A 90 s urban loop: wheel speed, GNSS with an outage (gate lock-out recovery after it), synthetic camera
    VO (clone, rotation + direction, some refused by their quality status)."""
    from fusion.sim.config import load_scenario
    from fusion.sim.simulate import simulate
    from fusion.sim.vo import synthetic_vo

    ds, _ = simulate(load_scenario("urban-loop", {"duration_s": 90.0, "gnss": {"outages": [{"t0_s": 30.0, "t1_s": 50.0}]}}), 3)
    gt = ds.recording.ground_truth
    vo = synthetic_vo(gt, 5.0, 0.1, 2.0, np.random.default_rng(1))
    vo = tuple(dataclasses.replace(m, status="lost") if k % 17 == 5 else m for k, m in enumerate(vo))
    cfg = Config()
    return ds, cfg, prepare_inputs(ds, cfg, vo=vo)


@needs_cpp
def test_simulated_drive_cpp_equals_python(simulated):
    ds, cfg, inputs = simulated
    runs = _runs(inputs, cfg)
    _assert_equal(runs)
    seen = {(u.sensor, u.reason) for u in runs["python"].updates}
    assert {("gnss", ""), ("wheel", ""), ("nonholonomic", ""), ("vo", ""), ("vo", "status:lost")} <= seen


@needs_cpp
def test_simulated_vo_displacements_cpp_equals_python(simulated):
    """Metric VO displacements through the clone (the rover's path), with a lagged-out position stream."""
    ds, cfg, inputs = simulated
    gt = ds.recording.ground_truth
    rng = np.random.default_rng(2)
    k = np.arange(0, len(gt), 20)
    obs = VoPositionObs(gt.stamp_s[k], gt.ned_p_body[k] + rng.normal(0, 0.05, (len(k), 3)), np.full((len(k), 3), 0.1))
    inp = dataclasses.replace(inputs, vo=(), vo_displacement=vo_displacements(obs, 1.0, 3.0))
    runs = _runs(inp, cfg)
    _assert_equal(runs)
    assert sum(u.sensor == "vo_position" and u.accepted for u in runs["python"].updates) > 50


# ------------------------------------------------------------------------------------------- stepwise
@needs_cpp
def test_every_method_matches_python_step_by_step():
    """Random states and measurements through every method of both classes, records compared one by one."""
    rng = np.random.default_rng(0)
    py, cp = EkfSensorFusion(0.02, 0.9), ekf_cpp.EkfSensorFusionCpp(0.02, 0.9)
    x0 = np.array([3.0, -2.0, 3.1, 0.02, -0.03, 4.0, 7.0])
    p0 = np.array([4.0, 4.0, 0.01, 1e-3, 1e-3, 0.25, 0.25])
    for f in (py, cp):
        f.initialization(x0, p0)
    lever = np.array([0.6, -0.3, -1.2])
    recs = []
    for k in range(3000):
        g, a = rng.normal(0, 0.05, 3), rng.normal(0, 0.5, 3) + [0, 0, -9.81]
        for f in (py, cp):
            f.predict(g, a, 0.01)
        calls = []
        if k % 10 == 0:
            calls.append(("update_lateral", (0.3, 15.1, k * 0.01)))
        if k % 37 == 0:
            calls.append(("update_speed", (float(np.hypot(*py.state()[5:7])) + rng.normal(0, 0.3), 0.2, 6.6)))
        if k % 100 == 0:
            z = py.state()[:2] + rng.normal(0, 1.0, 2)
            calls += [("update_gnss", (z, 0.5, lever, 18.4, k * 0.01)), ("update_gnss", (z, 0.7, np.zeros(3), np.inf)),
                      ("update_position", (z + 5.0, np.array([0.3, 0.4]), 18.4, 0.0, "vo_position"))]
        if k % 50 == 10:
            calls.append(("clone", ()))
        if k % 50 == 30:
            dR = np.linalg.qr(np.eye(3) + rng.normal(0, 0.01, (3, 3)))[0]
            dR *= np.sign(np.diag(dR))
            d = rng.normal(0, 1, 3) + [5, 0, 0]
            calls += [("update_vo", (dR, d / np.linalg.norm(d), 0.002, 0.05, 0.5, 1e6, k * 0.01)),
                      ("update_vo", (dR, None, 0.002, 0.05, 0.5, 9.0)),
                      ("update_displacement", (py.state()[:2] - py.x[7:9] + 0.1, np.array([0.2, 0.2]), 18.4))]
        if k == 1500:
            calls.append(("inflate", (slice(0, 2), np.array([9.0, 16.0]))))
            calls.append(("inflate", (slice(5, 7), np.array([4.0, 4.0]))))
        for name, args in calls:
            ra, rb = getattr(py, name)(*args), getattr(cp, name)(*args)
            if ra is not None:
                recs.append((ra, rb))
        np.testing.assert_allclose(cp.x, py.x, rtol=0, atol=TOL)
        assert cp.n == py.n
    np.testing.assert_allclose(cp.P, py.P, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(cp.covariance(), py.covariance(), rtol=1e-9, atol=1e-12)
    for ra, rb in recs:
        assert (ra.t, ra.sensor, ra.dof, ra.accepted, ra.reason) == (rb.t, rb.sensor, rb.dof, rb.accepted, rb.reason)
        np.testing.assert_allclose(rb.innovation, ra.innovation, rtol=0, atol=TOL)
    assert {r.reason for r, _ in recs} >= {"", "nis"} and any(r.sensor == "vo" and r.dof == 4 for r, _ in recs)


@needs_cpp
def test_no_clone_and_wrap_angle_match_python():
    from fusion.core.frames import wrap_angle
    from fusion.rt import _ekf_rt

    py, cp = EkfSensorFusion(0.02, 0.9), ekf_cpp.EkfSensorFusionCpp(0.02, 0.9)
    for name, args in (("update_vo", (np.eye(3), None, 0.1, 0.1, 0.5, 9.0)),
                       ("update_displacement", (np.zeros(2), np.ones(2), 9.0))):
        ra, rb = getattr(py, name)(*args), getattr(cp, name)(*args)
        assert (ra.sensor, ra.reason, ra.dof, ra.innovation, ra.accepted) == \
               (rb.sensor, rb.reason, rb.dof, rb.innovation, rb.accepted) == (ra.sensor, "no_clone", 0, (), False)
        assert np.isnan(ra.nis) and np.isnan(rb.nis)
    for a in [*np.linspace(-50, 50, 20001), np.pi, -np.pi, 3 * np.pi, -3 * np.pi, 0.0, -0.0, 1e-300, 2 * np.pi]:
        assert _ekf_rt.wrap_angle(float(a)) == wrap_angle(float(a)), a


# --------------------------------------------------------------------------------- backend selection
def test_backend_resolution():
    assert ekf_cpp.resolve_backend("python") == "python"
    assert ekf_cpp.resolve_backend("auto") == ("cpp" if not WHY else "python")
    with pytest.raises(ConfigError):
        ekf_cpp.resolve_backend("fortran")
    if WHY:
        with pytest.raises(ConfigError, match="not built|stale"):
            ekf_cpp.resolve_backend("cpp")
    else:
        assert ekf_cpp.resolve_backend("cpp") == "cpp"


@needs_cpp
def test_extension_is_built_from_these_sources():
    from fusion.rt import _ekf_rt

    assert ekf_cpp.source_hash() == _ekf_rt.SOURCE_HASH


# ------------------------------------------------------------------------------------ C++ programs
@needs_gxx
def test_no_heap_allocation_after_initialisation(tmp_path):
    """A C++ program replaces malloc/calloc/realloc/aligned allocation and operator new with counting ones,
    checks the counter sees a std::vector, then runs every filter method (28,806 calls) and the batch runner
    (5,000 IMU steps): zero allocations in both hot loops."""
    exe = tmp_path / "ekf_alloc_count"
    subprocess.run(["g++", "-std=c++17", "-O2", "-I", str(ROOT / "fusion" / "rt"), str(ROOT / "tests" / "cpp" /
                    "ekf_alloc_count.cpp"), "-o", str(exe)], check=True, capture_output=True, text=True)
    out = subprocess.run([str(exe)], check=True, capture_output=True, text=True).stdout.split("\n")
    step, batch = out[0].split(), out[1].split()
    assert step[0] == "stepwise" and int(step[1]) > 20000 and int(step[2]) == 0, out
    assert batch[0] == "batch" and int(batch[1]) > 5000 and int(batch[2]) == 0, out


@needs_gxx
@pytest.mark.realdata
def test_example_replay_equals_python_on_kitti00(kitti00_dataset, kitti00_runs, tmp_path):
    """fusion/rt/example/replay.cpp (the C ABI, IMU + GNSS + non-holonomic, parameters from
    python -m fusion.tools.rt_params) gives the Python EKF's KITTI 00 trajectory (printed to 12 digits)."""
    from fusion.tools.rt_params import main

    exe = tmp_path / "replay"
    rt = ROOT / "fusion" / "rt"
    subprocess.run(["g++", "-std=c++17", "-O2", str(rt / "example" / "replay.cpp"), str(rt / "ekf_c.cpp"), "-o", str(exe)],
                   check=True, capture_output=True, text=True)
    params = tmp_path / "params.txt"
    assert main([str(kitti00_dataset), str(params)]) == 0  # the default config, as kitti00_runs
    res = subprocess.run([str(exe), str(params)], check=True, capture_output=True, text=True)
    got = np.loadtxt(res.stdout.splitlines()[1:], delimiter=",")
    ref = kitti00_runs["python"].trajectories["ekf"]
    assert got.shape == (len(ref), 8)
    np.testing.assert_allclose(got[:, 0], ref.t, rtol=0, atol=1e-8)
    np.testing.assert_allclose(got[:, 1:8], ref.doc_state, rtol=0, atol=1e-6)
    # bad input: one line naming file, line and field; exit code 1
    bad = tmp_path / "imu.csv"
    bad.write_text("t,ax,ay,az,gx,gy,gz\n0.0,1,2,3,4,5,6\n0.01,1,x,3,4,5,6\n")
    params.write_text(params.read_text().replace(f"imu_csv = {(kitti00_dataset / 'imu.csv').resolve()}",
                                                 f"imu_csv = {bad}"))
    res = subprocess.run([str(exe), str(params)], capture_output=True, text=True)
    assert res.returncode == 1 and res.stderr.strip() == f"error: {bad}:3: field ay: not a number 'x'", res.stderr
