"""Parameters of the C++ example replay (``fusion/rt/example/replay.cpp``) from the Python tool.

    python -m fusion.tools.rt_params DATASET OUT.txt [--config CONFIG.yaml]

writes ``key = value`` lines: the dataset's IMU and GNSS files and units, the datum, the shared initial state
(fusion.estimation.init) and every filter number from the shared sensor models and the EKF config, so the
embedded program duplicates no tuned literal. The example uses the IMU, the GNSS fixes and the
non-holonomic constraint (the events KITTI 00 has); wheel speed and VO stay in the Python tool.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from fusion.errors import ConfigError, FusionError


def params_text(dataset_dir: Path, config: Path | None = None) -> str:
    from fusion.config import load_config
    from fusion.estimation.ekf_learn import EkfLearning
    from fusion.estimation.ekf_runner import NHC_GATE_PROBABILITY, initial_doc_state, noise_densities
    from fusion.estimation.init import initial_state
    from fusion.estimation.inputs import prepare_inputs
    from fusion.estimation.models import chi2_gate
    from fusion.tools.dataset import SensorKind, read_dataset

    cfg = load_config(config)
    ds = read_dataset(dataset_dir, cfg.validation)
    inputs = prepare_inputs(ds, cfg)
    if inputs.gnss is None:
        raise ConfigError(f"{dataset_dir}: the example replay needs a GNSS stream")
    sig = inputs.gnss.sigma_h
    if not np.all(sig == sig[0]):
        raise ConfigError(f"{dataset_dir}: the example replay needs one GNSS sigma for every fix "
                          "(set sensors.gnss.sigma_horizontal_m)")
    if cfg.preprocess.imu.lowpass.enabled or cfg.preprocess.imu.calibration_file is not None:
        raise ConfigError("the example replay reads the raw IMU: preprocess.imu (low-pass, calibration) must be off")
    imu = next(s for s in ds.meta.sensors if s.id == ds.recording.first("imu").sensor_id)
    gnss = next(s for s in ds.meta.sensors if s.kind == SensorKind.GNSS)
    init = initial_state(inputs)
    x0, p0 = initial_doc_state(init)
    gyro_nd, accel_nd = noise_densities(inputs.models, cfg.ekf)
    sc = inputs.models.cfg
    d = inputs.datum
    vals = {
        "imu_csv": ds.root / imu.file, "gnss_csv": ds.root / gnss.file,
        "accel_scale": imu.accel_unit.si, "gyro_scale": imu.gyro_unit.si,
        "datum_lat_deg": d.lat_deg, "datum_lon_deg": d.lon_deg, "datum_alt_m": d.alt_m,
        "t_init": init.t, "x0": x0, "p0_diag": p0, "gyro_nd": gyro_nd, "accel_nd": accel_nd,
        "max_dt_s": cfg.ekf.max_dt_s, "max_consecutive_rejections": cfg.ekf.max_consecutive_rejections,
        "reopen_consistent_fixes": cfg.ekf.reopen_consistent_fixes, "reopen_sigma": cfg.ekf.reopen_sigma,
        "reopen_velocity_error": cfg.ekf.reopen_velocity_error_mps,
        "reopen_accel_error": cfg.ekf.reopen_accel_error_mps2,
        "gnss_sigma_h": sig[0], "gnss_gate": chi2_gate(sc.gnss.gate_probability, 2), "lever": inputs.models.lever_arm_m,
        "nhc_enabled": int(sc.nonholonomic.enabled), "nhc_rate_hz": sc.nonholonomic.rate_hz,
        "nhc_sigma": sc.nonholonomic.sigma_lateral_mps, "nhc_gate": chi2_gate(NHC_GATE_PROBABILITY, 1),
    }
    learn = EkfLearning(cfg.ekf, sc.wheel).cpp_params()  # the gyro z bias (the example has no wheel speed)
    vals.update({k: learn[k] for k in ("learn_bias_on", "learn_tau", "learn_tau_max", "learn_aided_s", "learn_bias_max")})

    def fmt(v) -> str:
        if isinstance(v, Path):
            return str(v.resolve())
        if isinstance(v, np.ndarray):
            return " ".join(repr(float(a)) for a in v)
        return repr(float(v)) if isinstance(v, (float, np.floating)) else str(v)

    return "".join(f"{k} = {fmt(v)}\n" for k, v in vals.items())


def main(argv: list[str]) -> int:
    import argparse

    from fusion.fileio.atomic import write_text_atomic

    ap = argparse.ArgumentParser(prog="python -m fusion.tools.rt_params", description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--config", type=Path, default=None)
    a = ap.parse_args(argv)
    try:
        write_text_atomic(a.out, params_text(a.dataset, a.config))
    except FusionError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
