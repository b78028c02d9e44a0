"""The main job on embedded data: accuracy comparison reports.

1. KITTI 00 (real IMU + GPS from the gtsam wheel, ground truth in data/): converted, validated, its noise
   estimated from the data (`fusion tune`), then every estimator compared with 1 GNSS fix in 10 kept, so that
   they differ.
2. A simulated urban drive with rendered camera images (urban-loop + data/scenarios/demo-drive.yaml): the whole chain,
   images -> monocular VO -> fusion, compared against exact ground truth, with a GNSS outage.

Each step is the `fusion` command a user would type; the commands are printed. `--quick` runs reduced
settings (two estimators, a 25 s drive) for the test suite.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def run(*args: str) -> None:
    print("\n$ fusion " + " ".join(args), flush=True)
    subprocess.run([sys.executable, "-m", "fusion.cli", *args], check=True, cwd=ROOT)


def table(title: str, metrics: Path) -> None:
    print(f"\n{title}")
    print(f"  {'trajectory':20s} {'ATE horiz m':>12s} {'ATE 3-D m':>10s} {'rot deg':>8s} {'NEES':>7s}")
    doc = json.loads(metrics.read_text())
    for name, m in doc.items():
        if name == "summary":
            continue
        c = m.get("consistency", {}).get("position_horizontal", {})
        print(f"  {name:20s} {m['ate']['horizontal']['rmse']:12.3f} {m['ate']['rmse']:10.3f} "
              f"{m['ate']['rotation_deg']['rmse']:8.2f} {c.get('mean', float('nan')):7.2f}")


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="reduced settings (for the tests)")
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "demo")
    a = ap.parse_args(argv)
    out = a.out
    estimators = "ekf,isam2" if a.quick else "ekf,isam2,fixed-lag,batch"
    # KITTI 00 on the default config: its graph runs take minutes (the metadata IMU noise is far too small for
    # this data, docs/accuracy.md), so the reduced demo runs only the EKF there
    kitti_estimators = "ekf" if a.quick else estimators

    kitti = out / "kitti00"
    run("convert", "kitti-gtsam", "default", str(kitti), "--ground-truth", str(ROOT / "data" / "kitti00_groundtruth"),
        "--force")
    run("validate", str(kitti))
    # The dataset's metadata IMU noise is ~60x too small for this IMU (the default config alone: EKF 4.7 m, the
    # graph 19 m; docs/accuracy.md), so the full demo first has `fusion tune` find the noise from the data
    # alone (the graph's likelihood of its own GNSS predictions over the first 120 s; the ground truth is not
    # read: docs/tuning.md) and compares on the tuned config. The reduced demo keeps the default config.
    tuned = []
    if not a.quick:
        run("tune", str(kitti), "--out", str(out / "kitti00-tuned.yaml"), "--gnss-decimate", "10",
            "--imu-noise", "graph", "--graph-span", "120", "--force")
        tuned = ["--config", str(out / "kitti00-tuned.yaml")]
    run("compare", str(kitti), "--gnss-decimate", "10", *tuned,
        "--estimators", kitti_estimators, "--out", str(out / "kitti00-compare"), "--rerun", str(out / "kitti00.rrd"),
        "--force")

    sim = out / "sim-drive"
    run("simulate", "urban-loop", str(sim), "--seed", "1", "--force",
        "--duration", "25" if a.quick else "90", "--config", str(ROOT / "data" / "scenarios" / "demo-drive.yaml"))
    run("vo", str(sim), "--out", str(out / "sim-drive-vo"))
    run("compare", str(sim), "--vo", str(out / "sim-drive-vo"), "--estimators", estimators,
        "--out", str(out / "sim-drive-compare"), "--rerun", str(out / "sim-drive.rrd"), "--force")

    table("KITTI 00, 1 GNSS fix in 10, " + ("the default config" if a.quick else "noise from `fusion tune`")
          + ", SE(3)-aligned against the ground truth:", out / "kitti00-compare" / "metrics.json")
    table("Simulated drive with camera (VO in the fusion), 15 s GNSS outage:", out / "sim-drive-compare" / "metrics.json")
    print(f"\nreports:\n  {out / 'kitti00-compare' / 'report.html'}\n  {out / 'sim-drive-compare' / 'report.html'}")
    print(f"Rerun recordings: {out / 'kitti00.rrd'}, {out / 'sim-drive.rrd'} (open with `rerun FILE.rrd`)")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main(sys.argv[1:]))
    except subprocess.CalledProcessError as exc:
        sys.exit(exc.returncode)
