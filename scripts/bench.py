"""Benchmark harness: one entry point, one function per case. Prints figures and, where a peer exists, the
ratio measured side by side in the same run. Record results in docs/benchmarks.md with the machine.

    .venv/bin/python scripts/bench.py            # every case
    .venv/bin/python scripts/bench.py io         # cases whose name contains "io"
"""

from __future__ import annotations

import platform
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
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
