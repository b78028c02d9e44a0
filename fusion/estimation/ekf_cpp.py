"""The C++ backend of the document's EKF (``fusion/rt``, ``docs/realtime-ekf.md``; no IO).

- :class:`EkfSensorFusionCpp` (``fusion.rt._ekf_rt.EkfSensorFusion``): the stepwise filter, the methods and
  records of :class:`fusion.estimation.ekf.EkfSensorFusion`, so a driver can swap one object for the other.
- :func:`run_events`: ``ekf_runner``'s whole loop (IMU samples and the sorted event list of
  ``ekf_runner._events``) in one C++ call per progress step: no per-sample Python.
- :func:`resolve_backend`: ``ekf.backend`` (auto | cpp | python) to the backend that runs, with the reason when
  the C++ one cannot.

The extension is optional: a machine without a C++ compiler installs the package without it, and every
caller falls back to the numpy filter (``auto``) or says why it cannot (``cpp``).
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from pathlib import Path

import numpy as np

from fusion.errors import ConfigError
from fusion.estimation.ekf import UpdateRecord

SENSOR_NAMES = ("gnss", "vo_position", "wheel", "nonholonomic", "vo")  # fusion_rt::Sensor codes
REASON_NAMES = ("", "nis", "no_clone")  # fusion_rt::Reason codes below REASON_EXTERNAL
RT_DIR = Path(__file__).resolve().parent.parent / "rt"
RT_SOURCES = ("ekf.hpp", "runner.hpp", "_ekf_rt.cpp")  # hashed by fusion/rt/CMakeLists.txt in this order

try:
    from fusion.rt import _ekf_rt
except ImportError as exc:  # not built: no C++ compiler at install time, or a pure-Python install
    _ekf_rt = None
    _IMPORT_ERROR = str(exc)
else:
    _IMPORT_ERROR = ""
    _ekf_rt.set_record_type(UpdateRecord, list(SENSOR_NAMES), list(REASON_NAMES))


def source_hash() -> str | None:
    """SHA-256 of the C++ sources as CMake computes it (``None`` when the sources are not installed)."""
    parts = []
    for name in RT_SOURCES:
        f = RT_DIR / name
        if not f.is_file():
            return None
        parts.append(hashlib.sha256(f.read_bytes()).hexdigest())
    return hashlib.sha256("".join(parts).encode()).hexdigest()


def unavailable_reason() -> str:
    """Why the C++ backend cannot run (``""`` when it can)."""
    if _ekf_rt is None:
        return (f"the C++ EKF extension fusion.rt._ekf_rt is not built ({_IMPORT_ERROR}); it is built by "
                "`pip install -e .` when a C++17 compiler and CMake are present")
    src = source_hash()
    if src is not None and src != _ekf_rt.SOURCE_HASH:
        return ("the C++ EKF extension is stale: fusion/rt sources changed since it was built; "
                "rebuild with `pip install -e .` (make .venv/.installed)")
    return ""


def available() -> bool:
    return not unavailable_reason()


def resolve_backend(name: str) -> str:
    """``auto`` -> ``cpp`` when built and current, else ``python``; ``cpp`` when it cannot run is an error."""
    name = str(name)
    if name == "python":
        return "python"
    why = unavailable_reason()
    if name == "cpp" and why:
        raise ConfigError(f"ekf.backend cpp: {why}")
    if name not in ("auto", "cpp"):
        raise ConfigError(f"ekf.backend: unknown '{name}' (choose from auto, cpp, python)")
    return "python" if why else "cpp"


def backend_line(name: str) -> str:
    """``ekf backend: cpp`` or ``ekf backend: python`` and, when ``auto`` fell back, why."""
    chosen = resolve_backend(name)
    why = unavailable_reason() if chosen == "python" and str(name) == "auto" else ""
    return f"ekf backend: {chosen}" + (f" ({why})" if why else "")


def filter_class(backend: str, dtype=np.float64):
    """The stepwise filter class of a resolved backend (``float32``: the C++ filter in float)."""
    if backend == "python":
        from fusion.estimation.ekf import EkfSensorFusion

        return EkfSensorFusion
    if _ekf_rt is None:
        raise ConfigError(f"ekf.backend cpp: {unavailable_reason()}")
    return _ekf_rt.EkfSensorFusionF if np.dtype(dtype) == np.float32 else _ekf_rt.EkfSensorFusion


EkfSensorFusionCpp = _ekf_rt.EkfSensorFusion if _ekf_rt is not None else None


def _codes(reasons, names: list[str]) -> np.ndarray:
    """Condition strings ("" = usable) to the runner's codes: 0, else REASON_EXTERNAL + index into names."""
    out = np.zeros(len(reasons), np.int32)
    for k, r in enumerate(reasons):
        if r:
            if r not in names:
                names.append(str(r))
            out[k] = _ekf_rt.REASON_EXTERNAL + names.index(r)
    return out


def run_events(inputs, events: list[tuple[float, int, int]], params: dict, progress: Callable[[float], None] | None = None,
               dtype=np.float64):
    """Run ``ekf_runner``'s loop in C++ over ``inputs`` and the sorted ``events`` (``ekf_runner._events``).

    ``params``: ``gyro_nd, accel_nd, x0, p0_diag, t_init, k0, max_dt, out_dt, max_consecutive_rejections,
    gate_gnss, gate_wheel, gate_nhc, gate_vopos, lever, sigma_lateral, sigma_rot, sigma_dir, min_baseline`` and
    ``vo_gate`` (a function of the VO measurement's degrees of freedom), and the ``learn_*`` parameters
    (``EkfLearning.cpp_params``). Returns ``(t, X, P, updates, lockouts, learnt)``: recorded times, states
    (N x 7), covariances (N x 7 x 7), the update records, the ``(t, count)`` of each gate lock-out recovery and
    what was learnt (``(scale, its variance, pairs used, gyro z bias)``, fusion/rt/learn.hpp).
    """
    if _ekf_rt is None:
        raise ConfigError(f"ekf.backend cpp: {unavailable_reason()}")
    f = np.dtype(dtype).type
    models = inputs.models
    ext: list[str] = []
    imu = inputs.imu
    ev = np.asarray(events, dtype=float).reshape(-1, 3)
    kinds = ev[:, 1].astype(np.int32)
    idx = ev[:, 2].astype(np.int32)
    a: dict[str, np.ndarray] = {
        "imu_t": np.ascontiguousarray(imu.stamp_s, float), "gyro": np.ascontiguousarray(imu.gyro_radps, f),
        "accel": np.ascontiguousarray(imu.accel_mps2, f), "ev_t": np.ascontiguousarray(ev[:, 0]),
        "ev_kind": kinds, "ev_index": idx}
    g = inputs.gnss
    if g is not None:
        a["gnss_en"] = np.ascontiguousarray(g.ned[:, [1, 0]], f)
        a["gnss_sigma"] = np.ascontiguousarray(g.sigma_h, f)
        a["gnss_reason"] = _codes(g.reason, ext)
        a["gnss_speed"] = np.ascontiguousarray(g.speed_mps, f)
    else:
        a["gnss_en"], a["gnss_sigma"], a["gnss_reason"] = np.zeros((0, 2), f), np.zeros(0, f), np.zeros(0, np.int32)
        a["gnss_speed"] = np.zeros(0, f)
    w = inputs.wheel
    if w is not None:
        a["wheel_speed"] = np.ascontiguousarray(w.speed_mps, f)
        sig = np.full(len(w.speed_mps), np.nan)
        for i in np.unique(idx[kinds == 1]):  # only the samples used (ekf.wheel_rate_hz), one model call each
            sig[i] = models.wheel_sigma(float(w.speed_mps[i]))
        a["wheel_sigma"] = sig.astype(f)
    else:
        a["wheel_speed"], a["wheel_sigma"] = np.zeros(0, f), np.zeros(0, f)
    v = inputs.vo_position
    a["vopos_en"] = np.ascontiguousarray(v.ned[:, [1, 0]], f) if v is not None else np.zeros((0, 2), f)
    a["vopos_sigma"] = np.ascontiguousarray(v.sigma[:, [1, 0]], f) if v is not None else np.zeros((0, 2), f)
    vo = inputs.vo
    a["vo_dR"] = np.array([m.dR for m in vo], f).reshape(-1, 9)
    a["vo_dir"] = np.array([m.direction if m.direction is not None else np.zeros(3) for m in vo], f).reshape(-1, 3)
    a["vo_has_dir"] = np.array([m.direction is not None for m in vo], np.uint8)
    a["vo_reason"] = _codes([m.reason for m in vo], ext)
    a["vo_t0"] = np.array([m.t0 for m in vo], float)
    a["vo_gate"] = np.array([params["vo_gate"](4 if m.direction is not None else 3) for m in vo], f)
    d = inputs.vo_displacement
    a["disp_en"] = np.array([x.d_ne[[1, 0]] for x in d], f).reshape(-1, 2)
    a["disp_sigma"] = np.array([x.sigma_ne[[1, 0]] for x in d], f).reshape(-1, 2)
    a["disp_t0"] = np.array([x.t0 for x in d], float)
    p = {k: (np.ascontiguousarray(val, f) if k in ("x0", "p0_diag", "lever") else val)
         for k, val in params.items() if k != "vo_gate"}
    runner = (_ekf_rt.RunnerF if f is np.float32 else _ekf_rt.Runner)(a, p, ext)
    n_imu = len(imu.stamp_s)
    k_begin = runner.k_begin
    step = max(1, (n_imu - k_begin) // 200)
    k = k_begin
    while not runner.run(k + step):  # chunks: the progress bar moves; each chunk is one C++ call
        k += step
        if progress is not None:
            progress((k - k_begin) / max(n_imu - 1 - k_begin, 1))
    t, X, P = runner.outputs()
    return t, X.astype(float), P.astype(float), runner.records(), runner.lockouts(), runner.learning()
