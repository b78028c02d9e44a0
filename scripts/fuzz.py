"""Fuzz harness for bad input (issue 21): every named case plus random corruptions of each dataset, through
``fusion validate``, ``fusion info`` and a short ``fusion run --estimator ekf``.

Counted per command: **tracebacks** (a ``Traceback`` in the output, an exit code other than 0 and 1 (2 only with
typer's usage message), or in-process an exception that escaped the CLI), **half-written output folders** (a
failed run that left its ``--out`` folder or a temporary sibling, a successful one whose folder lacks
``trajectory.tum``/``run.json``) and **inputs changed** (any byte of the dataset, or of a file handed to
``convert``, differs afterwards). All three must be 0. ``refused`` counts the commands that exited 1 with an ``error:`` line.

    .venv/bin/python scripts/bench.py fuzz      # real datasets converted first, subprocesses
    tests/test_hardening.py::test_fuzz_fast_subset   # the simulated drive, in-process
"""

from __future__ import annotations

import hashlib
import os
import random
import shutil
import subprocess
import sys
from collections import Counter
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# ------------------------------------------------------------------------------------------- helpers


def digest(path: Path) -> dict[str, str]:
    path = Path(path)
    if path.is_file():
        return {path.name: hashlib.sha256(path.read_bytes()).hexdigest()}
    return {str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(path.rglob("*")) if p.is_file()}


def _edit(path: Path, fn: Callable[[str], str]) -> None:
    path.write_text(fn(path.read_text(encoding="utf-8")), encoding="utf-8")


def _meta(ds: Path) -> dict:
    import yaml

    return yaml.safe_load((ds / "dataset.yaml").read_text(encoding="utf-8"))


def _stream(ds: Path, kind: str) -> Path | None:
    s = next((s for s in _meta(ds)["sensors"] if s["kind"] == kind), None)
    return ds / s["file"] if s else None


def _retime(path: Path, scale: float, offset: float = 0.0) -> None:
    lines = path.read_text().splitlines()
    j = lines[0].split(",").index("t")
    out = [lines[0]]
    for line in lines[1:]:
        cells = line.split(",")
        cells[j] = f"{float(cells[j]) * scale + offset:.0f}"
        out.append(",".join(cells))
    path.write_text("\n".join(out) + "\n")


def _cell(path: Path, row: int, col: int, value: str) -> None:
    lines = path.read_text().splitlines()
    row = min(row, len(lines) - 1)
    cells = lines[row].split(",")
    cells[min(col, len(cells) - 1)] = value
    lines[row] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")


# ------------------------------------------------------------------------ named cases (dataset edits)
def _header_only(kind):
    def f(ds):
        p = _stream(ds, kind)
        p.write_text(p.read_text().splitlines()[0] + "\n")
    return f


def _set_key(old_prefix: str, new_line: str, nth: int = 0):
    def f(ds):
        lines = (ds / "dataset.yaml").read_text().splitlines()
        hits = [i for i, line in enumerate(lines) if line.startswith(old_prefix)]
        lines[hits[min(nth, len(hits) - 1)]] = new_line
        (ds / "dataset.yaml").write_text("\n".join(lines) + "\n")
    return f


def _sensors_empty(ds):
    text = (ds / "dataset.yaml").read_text()
    i = text.index("sensors:")
    rest = text[i:].splitlines()
    j = next((k for k, line in enumerate(rest[1:], 1) if line and not line.startswith(("-", " "))), len(rest))
    (ds / "dataset.yaml").write_text(text[:i] + "sensors: []\n" + "\n".join(rest[j:]) + "\n")


def _labels_reversed(ds):
    text = (ds / "dataset.yaml").read_text()
    bad = "- {kind: gnss_outage, t0_s: 10.0, t1_s: 5.0}"
    if "labels: []" in text:
        text = text.replace("labels: []", "labels:\n" + bad)
    elif "\nlabels:\n" in text:
        text = text.replace("\nlabels:\n", "\nlabels:\n" + bad + "\n", 1)
    else:
        text += "labels:\n" + bad + "\n"
    (ds / "dataset.yaml").write_text(text)


def _stream_file(kind, fn):
    def f(ds):
        fn(_stream(ds, kind))
    return f


def _bom(ds):
    for p in (ds / "dataset.yaml", _stream(ds, "imu") or _stream(ds, "gnss")):
        p.write_bytes(b"\xef\xbb\xbf" + p.read_bytes())


def _latin1_meta(ds):
    with open(ds / "dataset.yaml", "ab") as fh:
        fh.write("description2: caf\xe9\n".encode("latin-1"))


def _folder_for_file(kind):
    def f(ds):
        p = _stream(ds, kind)
        p.unlink()
        p.mkdir()
    return f


NAMED: dict[str, tuple[Callable[[Path], None], bool]] = {  # name: (edit, must be refused)
    "header-only IMU file": (_header_only("imu"), True),
    "header-only GNSS file": (_header_only("gnss"), True),
    "master_clock naming no sensor": (_set_key("master_clock:", "master_clock: gps-receiver-7"), True),
    "label with t0 > t1": (_labels_reversed, True),
    "duplicate YAML key": (lambda ds: _edit(ds / "dataset.yaml", lambda s: s.replace("name: ", "name: x\nname: ", 1)), True),
    "stream file outside the dataset": (_set_key("  file:", "  file: ../../other/gnss0.csv", 1), True),
    "sensors: []": (_sensors_empty, True),
    "clock_offset_s: 1e9": (_set_key("  clock_offset_s:", "  clock_offset_s: 1e9"), True),
    "IMU times in milliseconds": (_stream_file("imu", lambda p: _retime(p, 1e3)), True),
    "GNSS times in epoch nanoseconds": (_stream_file("gnss", lambda p: _retime(p, 1e9, 1.6e18)), True),
    "UTF-8 BOM": (_bom, False),
    "non-numeric cell": (_stream_file("imu", lambda p: _cell(p, 4, 1, "abc")), True),
    "duplicate timestamp": (_stream_file("imu", lambda p: _cell(p, 5, 0, p.read_text().splitlines()[4].split(",")[0])), True),
    "Latin-1 dataset.yaml": (_latin1_meta, True),
    "binary dataset.yaml": (lambda ds: (ds / "dataset.yaml").write_bytes(bytes(range(256)) * 4), True),
    "stream file is a folder": (_folder_for_file("gnss"), True),
    "stream file missing": (lambda ds: _stream(ds, "gnss").unlink(), True),
    "dataset.yaml missing": (lambda ds: (ds / "dataset.yaml").unlink(), True),
}


# ------------------------------------------------------------------------------------ random corruptions
def _random_corruption(rng: random.Random, ds: Path) -> str:
    files = [ds / "dataset.yaml"] + [ds / s["file"] for s in _meta(ds)["sensors"] if (ds / s["file"]).is_file()]
    gt = ds / "ground_truth.csv"
    if gt.is_file():
        files.append(gt)
    path = rng.choice(files)
    data = path.read_bytes()
    kind = rng.choice(["truncate", "flip", "delete-column", "duplicate-t", "reverse-t", "nan", "huge", "empty",
                       "garbage"] if path.suffix == ".csv" else ["truncate", "flip", "empty", "garbage"])
    lines = data.decode("utf-8", "replace").splitlines()
    if kind == "truncate":
        path.write_bytes(data[:rng.randrange(1, max(len(data), 2))])
    elif kind == "flip":
        b = bytearray(data)
        for _ in range(rng.randint(1, 8)):
            i = rng.randrange(len(b))
            b[i] ^= 1 << rng.randrange(8)
        path.write_bytes(bytes(b))
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "garbage":
        path.write_bytes(bytes(rng.randrange(256) for _ in range(rng.randint(1, 4096))))
    elif len(lines) < 3:
        path.write_bytes(b"")
        kind = "empty"
    elif kind == "delete-column":
        j = rng.randrange(len(lines[0].split(",")))
        path.write_text("\n".join(",".join(c for k, c in enumerate(line.split(",")) if k != j) for line in lines) + "\n")
    elif kind in ("duplicate-t", "reverse-t"):
        i = rng.randrange(2, len(lines))
        a, b = lines[i - 1].split(","), lines[i].split(",")
        if kind == "duplicate-t":
            b[0] = a[0]
        else:
            a[0], b[0] = b[0], a[0]
        lines[i - 1], lines[i] = ",".join(a), ",".join(b)
        path.write_text("\n".join(lines) + "\n")
    else:
        value = "nan" if kind == "nan" else rng.choice(["1e308", "-1e300", "9" * 40, "inf"])
        for _ in range(rng.randint(1, 5)):
            i = rng.randrange(1, len(lines))
            cells = lines[i].split(",")
            cells[rng.randrange(len(cells))] = value
            lines[i] = ",".join(cells)
        path.write_text("\n".join(lines) + "\n")
    return f"{kind} {path.name}"


# ------------------------------------------------------------------------------------------------ runner
class Runner:
    """Runs ``fusion ARGS`` as a subprocess (the bench) or in-process through CliRunner (the test)."""

    def __init__(self, subprocess_mode: bool):
        self.subprocess_mode = subprocess_mode
        self.counts: Counter = Counter()
        self.failures: list[str] = []

    def __call__(self, label: str, *args, expect_refusal: bool | None = None) -> tuple[int, str]:
        args = [str(a) for a in args]
        if self.subprocess_mode:
            p = subprocess.run([sys.executable, "-m", "fusion.cli", *args], capture_output=True, text=True, cwd=ROOT,
                               env={**os.environ, "COLUMNS": "200"}, timeout=600)
            code, out, escaped = p.returncode, p.stdout + p.stderr, False
        else:
            from typer.testing import CliRunner

            from fusion.cli import app

            r = CliRunner().invoke(app, args)
            code, out = r.exit_code, r.output
            escaped = r.exception is not None and not isinstance(r.exception, SystemExit)
        self.counts["commands"] += 1
        usage_error = code == 2 and "Usage:" in out  # typer's own option parsing: one message, no traceback
        if "Traceback" in out or escaped or not (code in (0, 1) or usage_error):
            self.counts["tracebacks"] += 1
            self.failures.append(f"traceback: {label}: fusion {' '.join(args)}\n{out[-2000:]}")
        if code == 1 and "error:" in out:
            self.counts["refused"] += 1
        elif code == 0 and expect_refusal:
            self.counts["accepted_bad"] += 1
            self.failures.append(f"accepted: {label}: fusion {' '.join(args)}")
        return code, out


def _check_output(run: Runner, label: str, out: Path, code: int) -> None:
    leftovers = [p.name for p in out.parent.glob(f".{out.name}.*")]
    complete = out.is_dir() and (out / "trajectory.tum").is_file() and (out / "run.json").is_file()
    if leftovers or (code != 0 and out.exists()) or (code == 0 and not complete):
        run.counts["half_written"] += 1
        run.failures.append(f"half-written: {label}: {out} (exit {code}, leftovers {leftovers})")


def _commands(run: Runner, label: str, ds: Path, work: Path, *, do_run: bool, expect_refusal: bool | None) -> None:
    """validate, info, and a short EKF run on ``ds``; the dataset must not change."""
    before = digest(ds)
    code, _ = run(label, "validate", ds, expect_refusal=expect_refusal)
    if expect_refusal is None:
        run.counts["random"] += 1
        run.counts["random_valid"] += code == 0  # still a valid dataset (a flipped digit, a huge value in range)
    run(label, "info", ds, expect_refusal=expect_refusal)
    if do_run:
        out = work / f"run-{run.counts['commands']}"
        code, _ = run(label, "run", ds, "--estimator", "ekf", "--no-vo", "--out", out, expect_refusal=expect_refusal)
        _check_output(run, label, out, code)
        shutil.rmtree(out, ignore_errors=True)
    if digest(ds) != before:
        run.counts["inputs_changed"] += 1
        run.failures.append(f"input changed: {label}: {ds}")
    run.counts["cases"] += 1


def _option_cases(run: Runner, ds: Path, work: Path) -> None:
    """Bad options and bad config files (each must be one line and exit 1), and the data-loss cases."""
    gt = ds / "ground_truth.tum"
    cfg_dir = work / "cfgdir"
    cfg_dir.mkdir(exist_ok=True)
    latin = work / "latin1.yaml"
    latin.write_bytes("validation:\n  max_issues: 3  # caf\xe9\n".encode("latin-1"))
    binary = work / "binary.yaml"
    binary.write_bytes(bytes(range(256)) * 4)
    dup = work / "dup.yaml"
    dup.write_text("validation:\n  max_issues: 3\n  max_issues: 4\n")
    ro = Path("/sys/fusion-fuzz") if os.geteuid() == 0 else work / "readonly" / "x"
    if os.geteuid() != 0:
        ro.parent.mkdir(exist_ok=True)
        ro.parent.chmod(0o555)
    before = digest(ds)
    cases = [
        ("--config DIR", ["validate", ds, "--config", cfg_dir]),
        ("Latin-1 config", ["validate", ds, "--config", latin]),
        ("binary config", ["info", ds, "--config", binary]),
        ("duplicate key in a config", ["validate", ds, "--config", dup]),
        ("--gnss-outage -10:-5", ["run", ds, "--estimator", "ekf", "--out", work / "o1", "--gnss-outage=-10:-5"]),
        ("--gnss-outage malformed", ["run", ds, "--estimator", "ekf", "--out", work / "o2", "--gnss-outage", "5-9"]),
        ("--gnss-outage nan", ["run", ds, "--estimator", "ekf", "--out", work / "o3", "--gnss-outage", "nan:4"]),
        ("evaluate --rpe-delta 0", ["evaluate", gt, gt, "--rpe-delta", "0"]),
        ("evaluate --json read-only", ["evaluate", gt, gt, "--json", ro / "m.json"]),
        ("simulate into read-only", ["simulate", "standstill", ro / "sim", "--duration", "2"]),
        ("run into read-only", ["run", ds, "--estimator", "ekf", "--no-vo", "--out", ro / "run"]),
        ("convert nmea FOLDER", ["convert", "nmea", cfg_dir, work / "o4"]),
    ]
    for label, args in cases:
        run(label, *args, expect_refusal=True)
        run.counts["cases"] += 1
    for o in ("o1", "o2", "o3", "o4"):
        if (work / o).exists():
            run.counts["half_written"] += 1
            run.failures.append(f"half-written: option case left {work / o}")
    if os.geteuid() != 0:
        ro.parent.chmod(0o755)
    # data loss: the reported case (the log and a README in the output folder), an unmarked folder, a dataset
    # written over itself
    nmea = ROOT.parent / "shared" / "data" / "4seasons_nmea" / "septentrio.nmea"
    nmea = Path(os.environ.get("FUSION_SHARED_DATA", nmea.parent.parent)) / "4seasons_nmea" / "septentrio.nmea"
    logs = work / "logs"
    logs.mkdir(exist_ok=True)
    if nmea.is_file():
        shutil.copyfile(nmea, logs / "drive.nmea")
    else:  # a two-fix log is enough to show the refusal
        (logs / "drive.nmea").write_text("$GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*47\n")
    (logs / "README").write_text("notes\n")
    mine = work / "mine"
    mine.mkdir(exist_ok=True)
    (mine / "results.txt").write_text("keep\n")
    for label, args, folder in (("convert into the source folder --force", ["convert", "nmea", logs / "drive.nmea", logs,
                                                                          "--force"], logs),
                                ("convert into an unmarked folder --force", ["convert", "nmea", logs / "drive.nmea", mine,
                                                                          "--force"], mine),
                                ("simulate over a dataset being read --force", ["simulate", "standstill", ds, "--duration",
                                                                             "2", "--force", "--config", ds / "dataset.yaml"],
                                 ds)):
        snap = digest(folder)
        run(label, *args, expect_refusal=True)
        run.counts["cases"] += 1
        if digest(folder) != snap:
            run.counts["inputs_changed"] += 1
            run.failures.append(f"input changed: {label}: {folder}")
    if digest(ds) != before:
        run.counts["inputs_changed"] += 1
        run.failures.append(f"input changed: option cases: {ds}")


def _kill_cases(run: Runner, ds: Path, work: Path, rng: random.Random, n: int = 6) -> None:
    """SIGKILL a ``fusion run`` at a random moment: its folder is absent or complete, never half-written, and the
    next run into the same place cleans the leftovers and succeeds."""
    import signal
    import time

    for i in range(n):
        out = work / f"killed-{i}"
        p = subprocess.Popen([sys.executable, "-m", "fusion.cli", "run", str(ds), "--estimator", "ekf", "--no-vo",
                              "--out", str(out)], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(rng.uniform(0.5, 4.0))
        p.send_signal(signal.SIGKILL)
        p.wait()
        complete = out.is_dir() and (out / "trajectory.tum").is_file() and (out / "run.json").is_file()
        run.counts["killed_before_swap"] += not out.exists()
        run.counts["killed_after_swap"] += complete
        if out.exists() and not complete:
            run.counts["half_written"] += 1
            run.failures.append(f"half-written: killed run left {out}")
        code, text = run("re-run after SIGKILL", "run", ds, "--estimator", "ekf", "--no-vo", "--out", out, "--force")
        leftovers = [q.name for q in out.parent.glob(f".{out.name}.*")]
        if code != 0 or leftovers:
            run.counts["half_written"] += 1
            run.failures.append(f"half-written: re-run after SIGKILL: exit {code}, leftovers {leftovers}: {text[-500:]}")
        run.counts["killed"] += 1
        run.counts["cases"] += 1
        shutil.rmtree(out, ignore_errors=True)


def run_all(datasets: list[tuple[str, Path]], work: Path, *, n_random: int = 20, seed: int = 0,
            subprocess_mode: bool = True, run_every: int = 1, run_on: set[str] | None = None,
            verbose: bool = False) -> Counter:
    """Every named case on the first dataset, the option cases, then ``n_random`` random corruptions of each
    dataset. ``run`` is tried on the datasets in ``run_on`` (default: all), every ``run_every``-th case."""
    run = Runner(subprocess_mode)
    rng = random.Random(seed)
    work.mkdir(parents=True, exist_ok=True)
    name0, ds0 = datasets[0]
    k = 0
    for label, (edit, refuse) in NAMED.items():
        ds = work / f"named-{k}"
        shutil.copytree(ds0, ds)
        edit(ds)
        _commands(run, f"{name0}: {label}", ds, work, do_run=k % run_every == 0, expect_refusal=refuse)
        shutil.rmtree(ds)
        k += 1
    ds = work / "clean"
    shutil.copytree(ds0, ds)
    _option_cases(run, ds, work)
    if subprocess_mode:
        _kill_cases(run, ds, work, rng)
    shutil.rmtree(ds)
    for name, src in datasets:
        for i in range(n_random):
            ds = work / f"{name}-{i}"
            shutil.copytree(src, ds)
            what = _random_corruption(rng, ds)
            do_run = (run_on is None or name in run_on) and k % run_every == 0
            _commands(run, f"{name}: {what}", ds, work, do_run=do_run, expect_refusal=None)
            shutil.rmtree(ds)
            k += 1
    if verbose or run.failures:
        for f in run.failures:
            print("  " + f.replace("\n", "\n    "))
    return run.counts


def convert_real(shared: Path, work: Path) -> list[tuple[str, Path]]:
    """The real recordings converted as tests/test_readers_real.py does (skipping those absent)."""
    from fusion.tools.convert import convert
    from fusion.tools.dataset import write_dataset

    out = []
    for name, fmt, src, gt in (("kitti00", "kitti-gtsam", "default", ROOT / "data" / "kitti00_groundtruth"),
                               ("comma2k19", "comma2k19", shared / "comma2k19_example1", None),
                               ("euroc", "euroc", shared / "euroc_v1_01_micro", None),
                               ("kitti06", "kitti-odometry", shared / "kitti06_clip", None),
                               ("rover", "planetary-rover", shared / "planetary_rover", None),
                               ("nmea", "nmea", shared / "4seasons_nmea" / "septentrio.nmea", None)):
        if src != "default" and not Path(src).exists():
            continue
        ds, _ = convert(fmt, src, ground_truth=gt)
        out.append((name, write_dataset(ds, work / f"real-{name}")))
    return out


def simulated(work: Path, duration_s: float = 20.0) -> Path:
    from fusion.sim.config import load_scenario
    from fusion.sim.simulate import simulate
    from fusion.tools.dataset import write_dataset

    return write_dataset(simulate(load_scenario("urban-loop", {"duration_s": duration_s}), 3)[0], work / "sim")

