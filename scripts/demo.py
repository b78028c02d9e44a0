"""The main job on embedded data: KITTI 00 (IMU + GPS from the gtsam wheel, ground truth from data/).

Runs the pipeline: convert -> validate -> summary -> the EKF baseline and the iSAM2 smoother (filtered and
smoothed) on the same inputs and sensor models -> a table of their accuracy against the ground truth. Each
step is the `fusion` command a user would type; the commands are printed.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "out" / "demo"


def run(*args: str) -> None:
    cmd = [sys.executable, "-m", "fusion.cli", *args]
    print("$ fusion " + " ".join(args), flush=True)
    subprocess.run(cmd, check=True, cwd=ROOT)


def main() -> int:
    dataset = OUT / "kitti00"
    run("convert", "kitti-gtsam", "default", str(dataset), "--ground-truth", str(ROOT / "data" / "kitti00_groundtruth"),
        "--force")
    run("validate", str(dataset))
    run("info", str(dataset), "--json", str(OUT / "kitti00_summary.json"))
    config = ROOT / "data" / "configs" / "kitti00.yaml"
    rows = []
    for est in ("ekf", "isam2"):
        out = OUT / est
        run("run", str(dataset), "--estimator", est, "--config", str(config), "--out", str(out))
        for name, m in json.loads((out / "metrics.json").read_text()).items():
            rows.append((name, m["ate"]["horizontal"]["rmse"], m["ate"]["rmse"], m["ate"]["rotation_deg"]["rmse"],
                         m["t_rel_percent"]))
    print("\nKITTI 00, every GNSS fix, SE(3)-aligned against the ground truth:")
    print(f"  {'estimator':16s} {'ATE horiz m':>12s} {'ATE 3-D m':>10s} {'rot deg':>8s} {'t_rel %':>8s}")
    for r in rows:
        print(f"  {r[0]:16s} {r[1]:12.3f} {r[2]:10.3f} {r[3]:8.2f} {r[4]:8.2f}")
    print(f"\ndataset: {dataset}\nresults: {OUT}/ekf, {OUT}/isam2 (trajectory.tum, *.csv, metrics.json)")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except subprocess.CalledProcessError as exc:
        sys.exit(exc.returncode)
