"""The main job on embedded data: KITTI 00 (IMU + GPS from the gtsam wheel, ground truth from data/).

Runs the most complete pipeline that exists today: convert -> validate -> summary (with GNSS in NED and the
pre-processing report). Each step is the `fusion` command a user would type; the commands are printed.
Later issues extend this script with the estimators and the comparison report.
"""

from __future__ import annotations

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
    print(f"\ndataset: {dataset}\nsummary: {OUT / 'kitti00_summary.json'}")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except subprocess.CalledProcessError as exc:
        sys.exit(exc.returncode)
