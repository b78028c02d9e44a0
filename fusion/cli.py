"""The ``fusion`` command. Thin: each command parses options, calls a library function, prints the result.

Errors in the input (:class:`fusion.errors.FusionError`) are printed as ``path:line: field 'x': message``
lines on stderr with exit code 1, never as a traceback. Heavy imports happen inside the commands.
"""

from __future__ import annotations

import functools
import json
import sys
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Optional

import typer

from fusion.choices import Align, BatchBackend, Durability, EkfBackend, Estimator
from fusion.units import AccelUnit, GyroUnit

_HELP = """Trajectory of a vehicle from an IMU, a single-antenna GNSS and a front camera: a GTSAM factor-graph
smoother (isam2, fixed-lag, batch, online) and the design document's EKF as the baseline, monocular VO,
IMU and camera calibration, a simulator with exact ground truth, and comparison reports.

\b
The usual path:
  fusion convert FORMAT SRC DATASET     a recording (KITTI, comma2k19, EuRoC, NMEA, ...) as a dataset folder
  fusion assemble DATASET --gnss F ...  a dataset from separate files (NMEA, IMU CSV, camera folder, ...)
  fusion validate DATASET               every problem with file, line and field
  fusion info DATASET                   streams, rates, gaps, datum, clock offsets
  fusion vo DATASET --out DATASET-vo    monocular VO (run and compare reuse it)
  fusion tune DATASET --out T.yaml      the sensor noise estimated from the data (no ground truth)
  fusion run DATASET --out DIR          one estimator: trajectory.tum/.csv, health, metrics
  fusion compare DATASET --out DIR      every estimator: report.html with the verdict, metrics.json
  fusion plot DIR... --ref GT.tum       trajectories, errors and speeds of runs, like evo_traj
  fusion evaluate EST.tum REF.tum       ATE/RPE/KITTI drift, evo-compatible

Units: metres, seconds, degrees unless an option says otherwise. Docs: docs/commands.md."""

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False, rich_markup_mode=None,
                  context_settings={"max_content_width": 110},
                  help=_HELP)


def _examples(*lines: str) -> str:
    """An Examples section for a command's --help (kept as written: click's "\\b" marker)."""
    return "\b\nExamples:\n" + "\n".join(f"  {x}" for x in lines)


_DEBUG = False  # set by the global --debug option


def _version(value: bool) -> None:
    if value:
        from fusion import __version__

        typer.echo(f"fusion {__version__}")
        raise typer.Exit()


class _NoteHandler:
    """Prints the library's warnings (``fusion.*`` loggers: leftovers removed, ...) as ``note:`` lines."""

    @staticmethod
    def install() -> None:
        import logging

        class Handler(logging.Handler):
            def emit(self, record):
                typer.echo(f"note: {record.getMessage()}", err=True)

        root = logging.getLogger("fusion")
        if not any(type(h).__name__ == "Handler" and getattr(h, "_fusion_cli", False) for h in root.handlers):
            h = Handler(logging.WARNING)
            h._fusion_cli = True
            root.addHandler(h)
        root.setLevel(logging.WARNING)
        root.propagate = False


@app.callback()
def _main(
    debug: Annotated[bool, typer.Option("--debug", help="print the traceback of an error")] = False,
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                          help="print the version and exit")] = False,
) -> None:
    """IMU + GNSS + camera trajectory estimation: convert, validate and inspect datasets."""
    global _DEBUG
    _DEBUG = debug
    _NoteHandler.install()


def _os_message(exc: OSError) -> str:
    """``path: reason`` of an OS error (permission, a folder where a file was expected, disk full, ...)."""
    what = exc.strerror or type(exc).__name__
    if isinstance(exc, IsADirectoryError):
        what = "is a folder, expected a file"
    elif isinstance(exc, PermissionError):
        what = "permission denied"
    where = f"{exc.filename}: " if exc.filename else ""
    return f"{where}{what}" + (f" (and {exc.filename2})" if getattr(exc, "filename2", None) else "")


def _fail(message: str, code: int = 1) -> None:
    from rich.console import Console

    Console(stderr=True, highlight=False, soft_wrap=True).print(f"[red]error:[/red] {message}", markup=True)
    raise typer.Exit(code)


def _handle_errors(fn):
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        from fusion.errors import FusionError

        try:
            return fn(*args, **kwargs)
        except (typer.Exit, typer.Abort, typer.TyperException):  # typer's own exits and usage errors
            raise
        except BaseException as exc:
            if _DEBUG and not isinstance(exc, SystemExit):
                import traceback

                traceback.print_exc()
            if isinstance(exc, FusionError):
                _fail(str(exc).replace("[", r"\["))
            if isinstance(exc, FileExistsError):
                _fail(str(exc).replace("[", r"\["))
            if isinstance(exc, KeyboardInterrupt):
                _fail("interrupted; no partial output was left", 130)
            if isinstance(exc, OSError):
                _fail(_os_message(exc).replace("[", r"\["))
            if isinstance(exc, Exception):  # a bug: one line, the traceback with --debug
                msg = f"{type(exc).__name__}: {exc}".splitlines()[0][:300]
                _fail(msg.replace("[", r"\[") + ("" if _DEBUG else " (internal error; `fusion --debug ...` "
                                                  "shows the traceback)"))
            raise

    return wrapper


class SourceFormat(StrEnum):
    KITTI_GTSAM = "kitti-gtsam"
    COMMA2K19 = "comma2k19"
    EUROC = "euroc"
    KITTI_ODOMETRY = "kitti-odometry"
    PLANETARY_ROVER = "planetary-rover"
    NMEA = "nmea"
    IMU_RDA = "imu-rda"
    ROSBAG = "rosbag"


@app.command(epilog=_examples('fusion convert kitti-gtsam default out/kitti00 --ground-truth data/kitti00_groundtruth',
                   'fusion convert comma2k19 ../shared/data/comma2k19_example1 out/comma',
                   'fusion convert nmea ../shared/data/4seasons_nmea/septentrio.nmea out/4seasons',
                   'fusion convert imu-rda ../shared/data/imu_static_adis16405/adis_16405_imu1.rda out/adis --rate 100'))
@_handle_errors
def convert(
    fmt: Annotated[SourceFormat, typer.Argument(metavar="FORMAT", help="source format")],
    src: Annotated[str, typer.Argument(help="source file/folder ('default' for kitti-gtsam: the gtsam wheel's files)")],
    out_dir: Annotated[Path, typer.Argument(help="dataset folder to create")],
    ground_truth: Annotated[Optional[Path], typer.Option(help="ground-truth folder/file (kitti-gtsam, euroc; nmea: a 4Seasons GNSSPoses.txt, found next to the log by itself)")] = None,
    gnss_file: Annotated[str, typer.Option(help="planetary-rover: GNSS .mat file to use")] = "gnss_planetary.mat",
    strict: Annotated[bool, typer.Option(help="nmea: fail on the first malformed sentence instead of skipping it")] = False,
    rate: Annotated[float, typer.Option(help="imu-rda: sample rate [Hz] (the file has no times)")] = 100.0,
    gyro_unit: Annotated[str, typer.Option(help="imu-rda: rad/s or deg/s")] = "deg/s",
    accel_unit: Annotated[str, typer.Option(help="imu-rda: m/s^2 or g")] = "g",
    force: Annotated[bool, typer.Option(help="replace OUT_DIR if it exists")] = False,
    topic: Annotated[Optional[list[str]], typer.Option(help="rosbag: KIND=NAME (imu, gnss, odom, camera) overrides the "
                                                         "topic found by message type")] = None,
    stamp: Annotated[str, typer.Option(help="rosbag: header (the messages' header stamps) or record (receive time)")] = "header",
    imu_extrinsic: Annotated[Optional[str], typer.Option(help="rosbag: base_link_T_imu as static_transform_publisher's "
                                                              "'x y z yaw pitch roll' [m, rad] or 'x y z qx qy qz qw'; "
                                                              "default: /tf_static")] = None,
    gnss_lever_arm: Annotated[Optional[str], typer.Option(help="rosbag: antenna 'x y z' in base_link (FLU) [m]; "
                                                               "default: /tf_static")] = None,
    heading: Annotated[str, typer.Option(help="rosbag: the IMU orientation's yaw reference, true or magnetic")] = "true",
    declination_deg: Annotated[float, typer.Option(help="rosbag: magnetic declination, east positive [deg]")] = 0.0,
) -> None:
    """Convert a recorded dataset into the project's dataset format (written atomically)."""
    from fusion.tools import convert as conv
    from fusion.tools.dataset import check_dataset_target, write_dataset

    inputs = [p for p in (None if fmt == SourceFormat.KITTI_GTSAM and src == "default" else src, ground_truth) if p]
    check_dataset_target(out_dir, overwrite=force, protect=inputs)  # before the conversion starts
    if fmt == SourceFormat.ROSBAG:
        dataset, messages = conv.convert_rosbag(src, topic or [], stamp=stamp, imu_extrinsic=imu_extrinsic,
                                                gnss_lever_arm=gnss_lever_arm, heading=heading,
                                                declination_deg=declination_deg)
    else:
        dataset, messages = conv.convert(fmt.value, src, ground_truth=ground_truth, gnss_file=gnss_file, strict=strict,
                                         rate_hz=rate, gyro_unit=gyro_unit, accel_unit=accel_unit)
    write_dataset(dataset, out_dir, overwrite=force, protect=inputs)
    for m in messages:
        typer.echo(f"note: {m}")
    counts = ", ".join(f"{k} {len(s)}" for k, s in dataset.recording.streams.items())
    gt = dataset.recording.ground_truth
    typer.echo(f"wrote {out_dir}: {counts}" + (f", ground truth {len(gt)}" if gt is not None else ""))


@app.command(epilog=_examples(
    "fusion assemble out/mydrive --gnss drive.nmea --imu imu.csv --imu-columns t,ax,ay,az,gx,gy,gz "
    "--imu-units g,deg/s --imu-time-unit ns",
    "fusion assemble out/mydrive --gnss drive.nmea --imu imu.csv --camera frames/ --camera-calib out/cam.yml "
    "--camera-times frames.txt --wheel speed.csv --wheel-speed-unit km/h --clock-offset imu=0.012",
    "fusion assemble out/4s --gnss ../shared/data/4seasons_nmea/septentrio.nmea "
    "--ground-truth ../shared/data/4seasons_nmea/GNSSPoses.txt"))
@_handle_errors
def assemble(
    out_dir: Annotated[Path, typer.Argument(help="dataset folder to create")],
    imu: Annotated[Optional[Path], typer.Option(help="IMU text file: comma- or whitespace-separated, header "
                                                "line optional")] = None,
    imu_columns: Annotated[Optional[str], typer.Option(help="IMU column names by position: t,ax,ay,az,gx,gy,gz "
                                                       "in any order, '-' skips a column (default: the header, "
                                                       "else t,ax,ay,az,gx,gy,gz)")] = None,
    imu_units: Annotated[str, typer.Option(help="ACCEL,GYRO units: m/s^2 or g, rad/s or deg/s")] = "m/s^2,rad/s",
    imu_time_unit: Annotated[str, typer.Option(help="unit of the IMU times: s, ms, us or ns")] = "s",
    imu_extrinsic: Annotated[Optional[str], typer.Option(help="body_T_imu in the FRD body: 'x y z yaw pitch roll' "
                                                         "[m, rad] or 'x y z qx qy qz qw'; the samples are rotated "
                                                         "into body axes (an FLU IMU: '0 0 0 0 0 3.141592653589793')"
                                                         )] = None,
    gnss: Annotated[Optional[Path], typer.Option(help="GNSS: an NMEA 0183 log (GGA, RMC, GST)")] = None,
    gnss_lever_arm: Annotated[Optional[str], typer.Option(help="antenna 'x y z' in the FRD body [m]")] = None,
    camera: Annotated[Optional[Path], typer.Option(help="folder of camera images (sorted by name)")] = None,
    camera_calib: Annotated[Optional[Path], typer.Option(help="camera calibration, OpenCV FileStorage YAML "
                                                         "(fusion calibrate camera writes one)")] = None,
    camera_times: Annotated[Optional[Path], typer.Option(help="image times, one a line in the images' name order "
                                                         "(first column; default: the file names are the times)")] = None,
    camera_time_unit: Annotated[str, typer.Option(help="unit of the camera times: s, ms, us or ns")] = "s",
    camera_extrinsic: Annotated[Optional[str], typer.Option(help="body_T_cam (optical axes) as for --imu-extrinsic "
                                                            "(default: at the origin, looking along body x)")] = None,
    wheel: Annotated[Optional[Path], typer.Option(help="wheel-speed text file (columns t,speed by default)")] = None,
    wheel_columns: Annotated[Optional[str], typer.Option(help="wheel column names by position: t,speed; '-' skips "
                                                         "a column")] = None,
    wheel_time_unit: Annotated[str, typer.Option(help="unit of the wheel times: s, ms, us or ns")] = "s",
    wheel_speed_unit: Annotated[str, typer.Option(help="unit of the speed: m/s, km/h or mph")] = "m/s",
    ground_truth: Annotated[Optional[Path], typer.Option(help="TUM file (t x y z qx qy qz qw about the datum) or "
                                                         "a 4Seasons GNSSPoses.txt")] = None,
    ground_truth_frame: Annotated[str, typer.Option(help="the TUM ground truth's frame: ned (body FRD) or enu "
                                                        "(body FLU)")] = "ned",
    ground_truth_time_unit: Annotated[str, typer.Option(help="unit of the ground-truth times: s, ms, us or ns")] = "s",
    datum: Annotated[Optional[str], typer.Option(help="the NED origin 'lat lon alt' [deg, deg, m ellipsoidal] "
                                                 "(default: the first GNSS fix of non-zero quality)")] = None,
    clock_offset: Annotated[Optional[list[str]], typer.Option(metavar="SOURCE=S", help="t_master = t_file + S for "
                                                              "SOURCE imu, gnss, camera, wheel or ground_truth [s]; "
                                                              "repeatable")] = None,
    name: Annotated[Optional[str], typer.Option(help="dataset name (default: the GNSS or IMU file's name)")] = None,
    config: _CONFIG = None,
    force: Annotated[bool, typer.Option(help="replace OUT_DIR if it exists")] = False,
) -> None:
    """Build a dataset from separate sensor files (NMEA, IMU CSV, camera folder, wheel speed, ground truth):
    validated as `fusion validate` does, written atomically; no dataset.yaml by hand."""
    from fusion.config import load_config
    from fusion.tools.assemble import AssembleOptions, assemble as build, parse_clock_offsets, write_assembled
    from fusion.tools.dataset import check_dataset_target

    opts = AssembleOptions(imu=imu, imu_columns=imu_columns, imu_units=imu_units, imu_time_unit=imu_time_unit,
                           imu_extrinsic=imu_extrinsic, gnss=gnss, gnss_lever_arm=gnss_lever_arm, camera=camera,
                           camera_calib=camera_calib, camera_times=camera_times, camera_time_unit=camera_time_unit,
                           camera_extrinsic=camera_extrinsic, wheel=wheel, wheel_columns=wheel_columns,
                           wheel_time_unit=wheel_time_unit, wheel_speed_unit=wheel_speed_unit,
                           ground_truth=ground_truth, ground_truth_frame=ground_truth_frame,
                           ground_truth_time_unit=ground_truth_time_unit, datum=datum,
                           clock_offsets=parse_clock_offsets(clock_offset or []), name=name)
    cfg = load_config(config)
    check_dataset_target(out_dir, overwrite=force, protect=opts.inputs())  # before any parsing
    dataset, messages = build(opts)
    ds = write_assembled(dataset, out_dir, cfg.validation, overwrite=force, protect=opts.inputs())
    for m in messages:
        typer.echo(f"note: {m}")
    counts = ", ".join(f"{k} {len(s)}" for k, s in ds.recording.streams.items())
    gt = ds.recording.ground_truth
    typer.echo(f"wrote {out_dir} (valid): {counts}" + (f", ground truth {len(gt)}" if gt is not None else ""))
    notes, steps = _dataset_next_steps(out_dir, ds, cfg)
    for m in notes:
        typer.echo(f"note: {m}")
    _next_steps(steps)


@app.command(epilog=_examples('fusion validate out/comma',
                   'fusion validate out/comma --config my.yaml'))
@_handle_errors
def validate(
    dataset: Annotated[Path, typer.Argument(help="dataset folder")],
    config: Annotated[Optional[Path], typer.Option(help="YAML config (validation bounds)")] = None,
) -> None:
    """Check a dataset: exit 0 when valid, 1 with every problem listed (file, line, field)."""
    from fusion.config import load_config
    from fusion.tools.dataset import read_dataset

    cfg = load_config(config)
    ds = read_dataset(dataset, cfg.validation)
    n = sum(len(s) for s in ds.recording.streams.values())
    typer.echo(f"{dataset}: valid ({len(ds.recording.streams)} streams, {n} samples"
               + (", ground truth" if ds.recording.ground_truth is not None else "") + ")")
    for w in ds.warnings:
        typer.echo(f"warning: {w}")
    notes, steps = _dataset_next_steps(dataset, ds, cfg)
    for m in notes:
        typer.echo(f"note: {m}")
    _next_steps(steps)


def _dataset_next_steps(path: Path, ds, cfg) -> tuple[list[str], list[str]]:
    """What ``fusion run`` will need that the dataset lacks, and the commands to run next."""
    import shlex

    from fusion.tools.vo_run import default_vo_dir

    d = shlex.quote(str(path))
    kinds = {s.kind for s in ds.recording.streams.values()}
    imu = ds.recording.first("imu")
    has_imu = imu is not None and len(imu) >= 10
    gt = ds.recording.ground_truth is not None
    notes, steps = [], []
    if not has_imu:
        notes.append("no IMU stream: fusion run and fusion compare need one (10 samples or more); build the dataset "
                     "with it by fusion assemble OUT --gnss LOG.nmea --imu IMU.csv ..., or add its CSV and its entry "
                     "in dataset.yaml (docs/dataset-format.md)")
        if "gnss" in kinds:
            steps.append(f"fusion info {d}  # the GNSS track: fix quality, rate, gaps, extent")
            if gt:
                steps.append(f"fusion evaluate EST.tum {shlex.quote(str(path / 'ground_truth.tum'))}  # score another tool's estimate")
        if "camera" in kinds:
            steps.append(f"fusion vo {d} --out {shlex.quote(str(default_vo_dir(path)))}")
        return notes, steps
    if "gnss" not in kinds and cfg.sensors.init.heading_deg is None:
        notes.append("no GNSS stream: fusion run needs --no-gnss and the initial heading (sensors.init.heading_deg "
                     "in a --config YAML): dead reckoning")
    steps.append(f"fusion info {d} --estimate-clock-offset")
    if "camera" in kinds:
        vo_dir = shlex.quote(str(default_vo_dir(path)))
        steps.append(f"fusion vo {d} --out {vo_dir}  # run and compare reuse it")
    no_gnss = " --no-gnss --config HEADING.yaml" if "gnss" not in kinds and cfg.sensors.init.heading_deg is None else ""
    steps.append(f"fusion run {d} --out {shlex.quote(str(path) + '-isam2')}{no_gnss}")
    if gt:
        steps.append(f"fusion compare {d} --out {shlex.quote(str(path) + '-compare')}{no_gnss}")
    return notes, steps


@app.command(epilog=_examples('fusion info out/comma',
                   'fusion info out/comma --estimate-clock-offset --json out/comma-info.json'))
@_handle_errors
def info(
    dataset: Annotated[Path, typer.Argument(help="dataset folder")],
    config: Annotated[Optional[Path], typer.Option(help="YAML config")] = None,
    json_out: Annotated[Optional[Path], typer.Option("--json", help="also write the summary as JSON")] = None,
    estimate_clock_offset: Annotated[bool, typer.Option(help="estimate the IMU's and the position tracks' clock "
                                                        "offsets onto the GNSS clock (yaw-rate correlation; "
                                                        "config sync.*)")] = False,
) -> None:
    """Summarise a dataset: streams, rates, duration, gaps, datum, ground truth, pre-processing."""
    from fusion.config import load_config
    from fusion.tools.dataset import read_dataset
    from fusion.tools.summary import render_summary, summarise

    cfg = load_config(config)
    ds = read_dataset(dataset, cfg.validation)
    summary = summarise(ds, cfg, estimate_offsets=estimate_clock_offset or cfg.sync.estimate_offsets)
    render_summary(summary)
    if json_out is not None:
        from fusion.fileio.atomic import write_text_atomic

        write_text_atomic(json_out, json.dumps(summary, indent=2) + "\n")


@app.command(epilog=_examples('fusion simulate urban-loop out/sim --seed 1',
                   'fusion simulate urban-loop out/simcam --duration 30 --camera',
                   'fusion simulate tunnel out/tunnel --noiseless'))
@_handle_errors
def simulate(
    scenario: Annotated[str, typer.Argument(help="built-in scenario (urban-loop, highway, tunnel, urban-canyon, "
                                                 "standstill, skid-steer) or a scenario YAML file")],
    out_dir: Annotated[Path, typer.Argument(help="dataset folder to create")],
    seed: Annotated[int, typer.Option(help="random seed; the same seed gives the same bytes")] = 0,
    duration: Annotated[Optional[float], typer.Option(help="override the scenario duration [s]")] = None,
    config: Annotated[Optional[Path], typer.Option(help="YAML merged into the scenario (any scenario key)")] = None,
    noiseless: Annotated[bool, typer.Option(help="zero every random error")] = False,
    camera: Annotated[bool, typer.Option(help="also render camera images (camera.enabled; ~32 ms a frame)")] = False,
    force: Annotated[bool, typer.Option(help="replace OUT_DIR if it exists")] = False,
) -> None:
    """Simulate a drive with exact ground truth and write it as a dataset (docs/simulation.md)."""
    from rich.console import Console

    from fusion.sim.config import load_scenario
    from fusion.sim.simulate import simulate as run_simulation
    from fusion.tools.dataset import check_dataset_target, write_dataset

    inputs = [p for p in (scenario if Path(scenario).is_file() else None, config) if p]
    check_dataset_target(out_dir, overwrite=force, protect=inputs)  # before the simulation starts

    overrides = {}
    if duration is not None:
        overrides["duration_s"] = duration
    if noiseless:
        overrides["noiseless"] = True
    if camera:
        overrides["camera"] = {"enabled": True}
    scen = load_scenario(scenario, overrides, config)
    console = Console(stderr=True)
    with console.status("simulating") as status:
        try:
            dataset, _ = run_simulation(scen, seed, progress=lambda msg: status.update(f"simulating: {msg}"))
        except ValueError as exc:
            from fusion.errors import ConfigError

            raise ConfigError(f"scenario {scen.name}: {exc}") from None
        status.update("writing")
        write_dataset(dataset, out_dir, overwrite=force, protect=inputs)
    counts = ", ".join(f"{k} {len(s)}" for k, s in dataset.recording.streams.items())
    typer.echo(f"wrote {out_dir}: {scen.name}, {scen.duration_s:g} s, seed {seed}: {counts}")


_CONFIG = Annotated[Optional[Path], typer.Option(help="YAML config")]
_GNSS_DECIMATE = Annotated[int, typer.Option(min=1, metavar="N", help="keep 1 GNSS fix in N [count]")]
_GNSS_OUTAGE = Annotated[Optional[list[str]], typer.Option(metavar="T0:T1", help="drop GNSS in T0:T1 [s from start]; repeatable")]
_NO_VO = Annotated[bool, typer.Option("--no-vo", help="do not use VO (relative or absolute)")]
_VO = Annotated[Optional[Path], typer.Option(help="vo_measurements.csv (or the folder of `fusion vo`) to use; "
                                            "default: run the VO when the dataset has a camera")]
_NO_WHEEL = Annotated[bool, typer.Option("--no-wheel", help="do not use wheel speed")]
_NO_GNSS = Annotated[bool, typer.Option("--no-gnss", help="do not use GNSS (dead reckoning; needs "
                                        "sensors.init.heading_deg)")]
_ALIGN = Annotated[Align, typer.Option(help="metrics (ATE/RPE) alignment")]
_DELAY = Annotated[Optional[list[str]], typer.Option(metavar="SENSOR=S", help="simulate transport delay: SENSOR=SECONDS (sensor id "
                                                     "or kind, e.g. gnss=0.3); repeatable")]
_JITTER = Annotated[float, typer.Option(min=0.0, metavar="S", help="simulate transport jitter: each record delayed by "
                                        "U[0, JITTER) more [s]")]
_FORCE = Annotated[bool, typer.Option("--force", help="replace the output folder if it exists and is not empty")]
_RERUN = Annotated[Optional[Path], typer.Option("--rerun", help="also write a Rerun recording (.rrd)")]
_RERUN_SPAWN = Annotated[bool, typer.Option("--rerun-spawn", help="stream to a Rerun viewer started here, live "
                                            "as the estimates come")]
_RERUN_IMAGE_SCALE = Annotated[float, typer.Option("--rerun-image-scale", min=0.01, max=1.0,
                                                   help="size of the camera frames in the Rerun recording, a "
                                                        "fraction of the original [-]")]


def _rerun_logger(stack, path, spawn, image_scale, out: Path | None = None):
    """The Rerun logger of ``--rerun``/``--rerun-spawn`` (None without them), opened before any work (a
    missing display is an error before the run) and closed with ``stack`` (the file renamed into place)."""
    if path is None and not spawn:
        return None
    from fusion.tools.rerun_log import RerunLogger

    return stack.enter_context(RerunLogger(path, spawn, image_scale=image_scale, outside=out))


def _log_rerun(log, p, inputs, comp) -> None:
    """The finished run(s) into the recording: ground truth, trajectories, errors, GNSS, VO quality; the
    camera frames (without tracks) when the VO was reused rather than computed while the logger listened."""
    from fusion.tools.compare import error_series
    from fusion.tools.rerun_log import camera_frames

    ds = p.ds
    gt = ds.recording.ground_truth
    if gt is not None:
        log.ground_truth(gt)
    for k, (name, tr) in enumerate(comp.trajectories().items()):
        log.trajectory(name, tr, k)
        m = comp.metrics.get(name)
        s = error_series(tr, gt, m["alignment"] if m else None) if gt is not None else None
        if s is not None:
            log.errors(name, s)
    if inputs is not None and inputs.gnss is not None and len(inputs.gnss):
        log.gnss(inputs.gnss)
    if p.vo_quality:
        log.vo_quality(p.vo_quality)
    if p.vo and not p.vo_how.startswith("VO: computed"):
        n = camera_frames(log, ds)
        if n:
            typer.echo(f"note: rerun: {n} camera frames without tracks (the VO was reused; `fusion vo --rerun` "
                       "records its tracks)")


def _options(config, gnss_decimate, gnss_outage, no_vo, vo, no_wheel, no_gnss, delay=None, jitter=0.0):
    """Check every option before any work: ``(cfg, ablation, transport)``."""
    from fusion.config import load_config
    from fusion.errors import ConfigError
    from fusion.estimation.inputs import Ablation
    from fusion.tools.pipeline import Transport, parse_delays

    if no_vo and vo is not None:
        raise ConfigError("--no-vo and --vo: choose one")
    if vo is not None and not vo.exists():
        raise ConfigError(f"--vo {vo}: not found")
    cfg = load_config(config)
    ablation = Ablation(gnss_decimate, _parse_outages(gnss_outage or []), no_vo, no_wheel, no_gnss)
    return cfg, ablation, Transport(parse_delays(delay or []), jitter)


def _prepare_dataset(dataset: Path, cfg, ablation, vo: Path | None, log=None):
    """Read the dataset and get its VO (with a progress bar when it runs; its frames and tracks into the
    Rerun logger ``log`` when there is one)."""
    from fusion.tools.pipeline import prepare
    from fusion.tools.term import progress as progress_display

    with progress_display() as bar:
        task = bar.add_task("vo", total=1.0, visible=False)

        def progress(f):
            bar.update(task, completed=f, visible=True)

        on_frame = None
        if log is not None:
            from fusion.tools.rerun_log import vo_frame_logger

            on_frame = vo_frame_logger(log)
        p = prepare(dataset, cfg, ablation, vo, progress=progress, on_frame=on_frame)
    if p.vo_how:
        typer.echo(p.vo_how)
    return p


def _parse_outages(values: list[str]) -> tuple[tuple[float, float], ...]:
    from fusion.errors import ConfigError

    out = []
    import math

    for v in values:
        try:
            a, b = (float(x) for x in v.split(":"))
        except ValueError:
            raise ConfigError(f"--gnss-outage '{v}': expected T0:T1 in seconds from the start") from None
        if not (math.isfinite(a) and math.isfinite(b)):
            raise ConfigError(f"--gnss-outage '{v}': T0 and T1 must be finite numbers of seconds")
        if a < 0:
            raise ConfigError(f"--gnss-outage '{v}': T0 must be >= 0 (seconds from the start of the data)")
        if not b > a:
            raise ConfigError(f"--gnss-outage '{v}': T1 must be after T0")
        out.append((a, b))
    return tuple(out)


@app.command(epilog=_examples('fusion run out/comma --out out/comma-isam2',
                   'fusion run out/comma --estimator ekf --out out/comma-ekf --align posyaw',
                   'fusion run out/kitti00 --gnss-decimate 10 --out out/k-isam2',
                   'fusion run out/simcam --vo out/simcam-vo --out out/simcam-isam2',
                   'fusion run out/sim --estimator ekf --gnss-outage 20:40 --delay gnss=0.3 --out out/sim-ekf',
                   'fusion run out/simcam --out out/simcam-isam2 --rerun out/simcam.rrd --rerun-image-scale 0.5',
                   'fusion run out/kitti00 --estimator ekf --out out/k-ekf --rerun-spawn  # live view'))
@_handle_errors
def run(
    dataset: Annotated[Path, typer.Argument(help="dataset folder")],
    out: Annotated[Path, typer.Option(help="output folder (built aside and swapped in whole; see --force)")],
    estimator: Annotated[Estimator, typer.Option(help="estimator")] = Estimator.ISAM2,
    config: _CONFIG = None,
    gnss_decimate: _GNSS_DECIMATE = 1,
    gnss_outage: _GNSS_OUTAGE = None,
    no_vo: _NO_VO = False,
    vo: _VO = None,
    no_wheel: _NO_WHEEL = False,
    no_gnss: _NO_GNSS = False,
    align: _ALIGN = Align.SE3,
    delay: _DELAY = None,
    jitter: _JITTER = 0.0,
    force: _FORCE = False,
    rerun: _RERUN = None,
    rerun_spawn: _RERUN_SPAWN = False,
    rerun_image_scale: _RERUN_IMAGE_SCALE = 0.25,
    backend: Annotated[Optional[EkfBackend], typer.Option(
        help="EKF implementation: auto (C++ when built, else Python), cpp, python (overrides ekf.backend)")] = None,
    auto_tune: Annotated[bool, typer.Option("--auto-tune", help="first estimate the noise from the data "
                                            "(fusion tune) and run with it; the run folder gets tuned.yaml and "
                                            "tune_report.json")] = False,
) -> None:
    """Estimate the trajectory of a dataset: trajectory, filtered, updates, health, config, run and metrics files."""
    from fusion.tools.term import progress as progress_display

    from fusion.fileio.atomic import check_replaceable
    from fusion.tools.pipeline import run_prepared

    cfg, ablation, transport = _options(config, gnss_decimate, gnss_outage, no_vo, vo, no_wheel, no_gnss, delay, jitter)
    if backend is not None:
        cfg = cfg.model_copy(update={"ekf": cfg.ekf.model_copy(update={"backend": backend})})
    if estimator == Estimator.EKF:
        from fusion.estimation.ekf_cpp import backend_line

        typer.echo(backend_line(cfg.ekf.backend))  # (an unbuilt cpp backend is a one-line error here)
    check_replaceable(out, force, protect=[dataset, config, vo])
    import contextlib

    with contextlib.ExitStack() as stack:
        log = _rerun_logger(stack, rerun, rerun_spawn, rerun_image_scale, out)
        p = _prepare_dataset(dataset, cfg, ablation, vo, log)
        extra = {}
        if auto_tune:
            from dataclasses import replace

            from fusion.config import dump_config
            from fusion.tools.tune import header, report_json, table

            tuned = _tune_with_progress(p)
            typer.echo(table(tuned))
            p = replace(p, cfg=tuned.config)
            extra = {"tuned.yaml": header(tuned) + dump_config(tuned.config), "tune_report.json": report_json(tuned)}
        with progress_display() as bar:
            task = bar.add_task(f"{estimator.value}", total=1.0)
            result = run_prepared(p, estimator, transport=transport, align=align,
                                  progress=lambda f: bar.update(task, completed=f),
                                  on_estimates=log.live(estimator.value) if log is not None else None)
        written = result.write(out, force=force, extra=extra)
        for name, m in (result.metrics or {}).items():
            typer.echo(f"{name}: ATE {m['ate']['rmse']:.3f} m (horizontal {m['ate']['horizontal']['rmse']:.3f} m, "
                       f"{m['align']}-aligned), rotation {m['ate']['rotation_deg']['rmse']:.2f} deg")
        if log is not None:
            from fusion.tools.compare import Comparison

            _log_rerun(log, p, p.inputs(), Comparison(runs={estimator.value: result}, metrics=result.metrics or {}))
    if rerun is not None:
        typer.echo(f"wrote {rerun}")
    for n in result.notes:
        typer.echo(f"note: {n}")
    from fusion.tools.outputs import unaided_s

    unaided = unaided_s(result)
    if unaided > 0:
        typer.echo(f"unaided (DEAD_RECKONING, no absolute position): {unaided:.1f} s of "
                   f"{result.timing['data_s']:.1f} s")
    rt = result.timing
    typer.echo(f"{estimator.value}: {rt['data_s']:.1f} s of data in {rt['wall_s']:.2f} s "
               f"({rt['realtime_factor']:.0f}x real time); wrote {len(written)} files to {out}")


class ImuNoiseSource(StrEnum):
    SAMPLES = "samples"
    LIKELIHOOD = "likelihood"
    GRAPH = "graph"


def _tune_with_progress(p, imu_noise: str = "samples", graph_span_s: float | None = None,
                        per_sensor: bool = False, graph_refine: bool = True,
                        graph_refine_budget_s: float | None = None, graph_keyframes: bool = True):
    from fusion.tools.term import progress as progress_display
    from fusion.tools.tune import tune_prepared

    budget = {} if graph_refine_budget_s is None else {"graph_refine_budget_s": graph_refine_budget_s}
    with progress_display() as bar:
        task = bar.add_task("tune", total=1.0)
        return tune_prepared(p, progress=lambda f: bar.update(task, completed=f), imu_noise=imu_noise,
                             graph_span_s=graph_span_s, per_sensor=per_sensor, graph_refine=graph_refine,
                             graph_keyframes=graph_keyframes, **budget)


@app.command(epilog=_examples('fusion tune out/kitti00 --gnss-decimate 10 --out out/kitti00-tuned.yaml',
                   'fusion run out/kitti00 --config out/kitti00-tuned.yaml --gnss-decimate 10 --out out/k-isam2',
                   'fusion tune out/comma --config my.yaml --out out/comma-tuned.yaml',
                   'fusion run out/sim --auto-tune --out out/sim-isam2'))
@_handle_errors
def tune(
    dataset: Annotated[Path, typer.Argument(help="dataset folder")],
    out: Annotated[Path, typer.Option(help="tuned config to write (YAML; tune_report.json is written beside it)")],
    config: Annotated[Optional[Path], typer.Option(help="base YAML config: the values not tuned come from it")] = None,
    gnss_decimate: _GNSS_DECIMATE = 1,
    gnss_outage: _GNSS_OUTAGE = None,
    no_vo: _NO_VO = False,
    vo: _VO = None,
    no_wheel: _NO_WHEEL = False,
    no_gnss: _NO_GNSS = False,
    imu_noise: Annotated[ImuNoiseSource, typer.Option(
        help="IMU densities: the sensor's white noise from its samples, the EKF's maximum-likelihood process "
             "noise (it also carries the model errors), or the samples' values scaled by the graph's own maximum "
             "likelihood of its filtered GNSS predictions (a graph run per evaluation; docs/tuning.md)")
    ] = ImuNoiseSource.SAMPLES,
    graph_span: Annotated[Optional[float], typer.Option(
        help="--imu-noise graph: run the graph over the first this many seconds of the drive only (cost) [s]",
        min=1.0)] = None,
    per_sensor_imu: Annotated[bool, typer.Option(
        help="--imu-noise graph: after the one IMU scale, search the gyroscope's and the accelerometer's scale "
             "each on top of it (about twice the graph runs; docs/tuning.md)")] = False,
    graph_refine: Annotated[bool, typer.Option(
        help="--imu-noise graph --graph-span: then refine the IMU scale over the whole drive about the span's "
             "optimum (3-10 graph runs of the whole drive; docs/tuning.md)")] = True,
    graph_refine_budget: Annotated[float, typer.Option(
        help="--graph-refine: skip it (keeping the span's optimum, with a note) when its CPU, projected from the "
             "span's runs, is over this [min]", min=0.0)] = 30.0,
    graph_keyframes: Annotated[bool, typer.Option(
        help="--imu-noise graph: then choose the keyframe grid's rate (the configured, a half, a fifth) by the "
             "same likelihood, the lowest the data cannot tell from the most likely (3 graph runs)")] = True,
    force: _FORCE = False,
) -> None:
    """Estimate the sensor noise from the data alone (no ground truth): IMU densities, GNSS, wheel, VO sigmas,
    the EKF's process noise; writes a complete config for `fusion run --config` (docs/tuning.md)."""
    from fusion.errors import ConfigError
    from fusion.tools.tune import table, write_tuned

    if out.exists() and not force:
        raise ConfigError(f"--out {out}: exists (use --force to replace it)")
    if out.exists() and out.is_dir():
        raise ConfigError(f"--out {out}: is a folder; give the YAML file to write")
    cfg, ablation, _ = _options(config, gnss_decimate, gnss_outage, no_vo, vo, no_wheel, no_gnss)
    p = _prepare_dataset(dataset, cfg, ablation, vo)
    result = _tune_with_progress(p, imu_noise.value, graph_span, per_sensor_imu, graph_refine, 60.0 * graph_refine_budget,
                                 graph_keyframes)
    typer.echo(table(result))
    written = write_tuned(out, result)
    typer.echo(f"wrote {', '.join(str(w) for w in written)}")
    opts = (f" --gnss-decimate {gnss_decimate}" if gnss_decimate > 1 else "") + (" --no-vo" if no_vo else "") + \
        (f" --vo {vo}" if vo else "") + (" --no-wheel" if no_wheel else "") + (" --no-gnss" if no_gnss else "")
    _next_steps([f"fusion run {dataset} --config {out}{opts} --out OUT"])


@app.command(epilog=_examples('fusion compare out/comma --align posyaw --out out/comma-compare',
                   'fusion compare out/kitti00 --gnss-decimate 10 --out out/k-cmp',
                   'fusion compare out/simcam --vo out/simcam-vo --estimators ekf,isam2 --plot isam2 --out out/simcam-cmp'))
@_handle_errors
def compare(
    dataset: Annotated[Path, typer.Argument(help="dataset folder")],
    out: Annotated[Path, typer.Option(help="output folder: report.html, metrics.json, each estimate")],
    estimators: Annotated[str, typer.Option(help="comma-separated: ekf, isam2, fixed-lag, batch, online")] = "ekf,isam2,fixed-lag,batch",
    config: _CONFIG = None,
    gnss_decimate: _GNSS_DECIMATE = 1,
    gnss_outage: _GNSS_OUTAGE = None,
    no_vo: _NO_VO = False,
    vo: _VO = None,
    no_wheel: _NO_WHEEL = False,
    no_gnss: _NO_GNSS = False,
    align: _ALIGN = Align.SE3,
    force: _FORCE = False,
    rerun: _RERUN = None,
    rerun_spawn: _RERUN_SPAWN = False,
    rerun_image_scale: _RERUN_IMAGE_SCALE = 0.25,
    plot: Annotated[Optional[str], typer.Option(help="comma-separated trajectories or estimators the report's "
                                                "figures draw (e.g. ekf,isam2; an estimator draws its filtered "
                                                "estimate too); default: all")] = None,
) -> None:
    """Every estimator on the same records: report.html, metrics.json, each estimate (docs/compare.md)."""
    from fusion.tools.term import progress as progress_display

    from fusion.errors import ConfigError
    from fusion.fileio.atomic import check_replaceable
    from fusion.tools.compare import run_comparison, write_comparison

    names = [e.strip() for e in estimators.split(",") if e.strip()]
    bad = [e for e in names if e not in {x.value for x in Estimator}]
    if bad or not names:
        raise ConfigError(f"--estimators: unknown {', '.join(bad) or '(empty)'} (choose from "
                          f"{', '.join(x.value for x in Estimator)})")
    cfg, ablation, _ = _options(config, gnss_decimate, gnss_outage, no_vo, vo, no_wheel, no_gnss)
    shown = [x.strip() for x in plot.split(",") if x.strip()] if plot else None
    if shown:
        known = set(names) | {f"{e}-filtered" for e in names}
        if any(x not in known for x in shown):
            raise ConfigError(f"--plot: unknown {', '.join(x for x in shown if x not in known)} (choose from "
                              f"{', '.join(sorted(known))})")
    check_replaceable(out, force, protect=[dataset, config, vo])
    import contextlib

    with contextlib.ExitStack() as stack:
        log = _rerun_logger(stack, rerun, rerun_spawn, rerun_image_scale, out)
        p = _prepare_dataset(dataset, cfg, ablation, vo, log)
        labelled = [(lab.t0_s, lab.t1_s) for lab in p.ds.meta.labels if lab.kind == "gnss_outage"]
        windows = labelled + [(p.t_start + a, p.t_start + b) for a, b in ablation.gnss_outages]
        with progress_display() as bar:
            tasks = {e: bar.add_task(e, total=1.0) for e in names}
            comp = run_comparison(p, names, windows, align, progress=lambda e, f: bar.update(tasks[e], completed=f))
        command = "fusion compare " + " ".join(sys.argv[2:]) if len(sys.argv) > 2 else ""
        inputs = p.inputs()
        files = write_comparison(out, comp, inputs, cfg, p.ds.recording.ground_truth,
                                 f"fusion compare: {p.ds.meta.name}", p.vo_quality, command, force=force, plot=shown)
        if log is not None:
            _log_rerun(log, p, inputs, comp)
    if comp.metrics:
        typer.echo(f"{'trajectory':22s} {'ATE m':>8s} {'horiz m':>8s} {'rot deg':>8s} {'NEES':>7s} {'wall s':>7s}")
        for name, m in comp.metrics.items():
            c = m.get("consistency", {}).get("position_horizontal", {})
            typer.echo(f"{name:22s} {m['ate']['rmse']:8.3f} {m['ate']['horizontal']['rmse']:8.3f} "
                       f"{m['ate']['rotation_deg']['rmse']:8.2f} {c.get('mean', float('nan')):7.2f} "
                       f"{m['timing']['wall_s']:7.2f}")
    typer.echo(f"report: {out / 'report.html'} ({len(files)} files in {out})")


@app.command("export", epilog=_examples('fusion export out/sim-isam2 out/sim-isam2-enu --format tum --frame enu',
                                       'fusion export out/sim-isam2 out/sim-isam2.mcap --format mcap --dataset out/sim'))
@_handle_errors
def export(
    run_dir: Annotated[Path, typer.Argument(help="a `fusion run` output folder")],
    out: Annotated[Path, typer.Argument(help="output folder (tum, kitti) or ROS 2 bag folder to create (mcap)")],
    fmt: Annotated[str, typer.Option("--format", help="tum | kitti | mcap (nav_msgs/Odometry, sensor_msgs/NavSatFix)")] = "tum",
    frame: Annotated[str, typer.Option(help="enu (REP-103: ENU world, FLU base_link) or ned (NED world, FRD body)")] = "enu",
    dataset: Annotated[Optional[Path], typer.Option(help="mcap: the run's dataset, for its GNSS fixes as NavSatFix")] = None,
    force: Annotated[bool, typer.Option(help="mcap: replace OUT if it exists")] = False,
) -> None:
    """Export a run's trajectories (smoothed and filtered) in ENU/FLU for ROS and evo, or NED/FRD."""
    from fusion.tools.export import export_run

    for p in export_run(run_dir, out, fmt, frame, dataset, force=force):
        typer.echo(f"wrote {p}")


@app.command(epilog=_examples("fusion batch 'fleet/*' --out out/fleet",
                             "fusion batch drives.txt --out out/fleet --estimator ekf,isam2 --backend ray --workers 2"))
@_handle_errors
def batch(
    inputs: Annotated[list[str], typer.Argument(help="dataset folders, globs (quoted) or text files listing dataset "
                                                     "folders, one a line (bag files: convert them first)")],
    out: Annotated[Path, typer.Option(help="output folder: OUT/<name>/ per recording, summary.csv, summary.html")],
    estimator: Annotated[Optional[list[str]], typer.Option(help="estimator (repeatable or comma list); one: what "
                                                           "`fusion run` writes, several: what `fusion compare` "
                                                           "writes")] = None,
    config: _CONFIG = None,
    backend: Annotated[BatchBackend, typer.Option(help="local: a process pool; ray: one Ray task per "
                                                  "recording")] = BatchBackend.LOCAL,
    address: Annotated[Optional[str], typer.Option(help="ray: 'auto' (a running cluster) or ray://HOST:PORT; "
                                                   "default: start a local Ray instance")] = None,
    workers: Annotated[Optional[int], typer.Option(help="recordings at once (local, or a local Ray instance's CPUs); "
                                                   "default: the cores here")] = None,
) -> None:
    """Many recordings at once, resumable: done ones are skipped, a broken one is reported (docs/scale.md)."""
    from rich.console import Console

    from fusion.tools.batch import resolve_inputs, run_batch

    names = [e.strip() for v in (estimator or ["isam2"]) for e in v.split(",") if e.strip()]
    if address is not None and backend != BatchBackend.RAY:
        from fusion.errors import ConfigError

        raise ConfigError("--address needs --backend ray")
    recordings, notes = resolve_inputs(inputs)
    for n in notes:
        typer.echo(f"note: {n}", err=True)
    console = Console(stderr=True, highlight=False, soft_wrap=True)
    state = {"k": 0, "n": len(recordings), "bar": None}

    def on_start(n_todo: int) -> None:
        if console.is_terminal and n_todo:
            from rich.progress import Progress

            state["bar"] = Progress(console=console, transient=True)
            state["bar"].start()
            state["task"] = state["bar"].add_task(f"{backend.value}", total=n_todo)

    def on_outcome(o) -> None:
        state["k"] += 1
        what = {"done": f"{o.record.get('wall_s', float('nan')):.1f} s", "skipped": "finished earlier",
                "failed": o.error}[o.status]
        (state["bar"].console if state["bar"] else console).print(
            f"[{state['k']}/{state['n']}] {o.status} {o.name}: {what}", markup=False)
        if state["bar"] is not None and o.status != "skipped":
            state["bar"].advance(state["task"])

    try:
        res = run_batch(recordings, out, names, config, backend.value, address, workers, on_outcome, on_start)
    finally:
        if state["bar"] is not None:
            state["bar"].stop()
    if res.startup_s:
        typer.echo(f"ray start-up {res.startup_s:.1f} s")
    typer.echo(f"summary: {out / 'summary.csv'}, {out / 'summary.html'} ({res.wall_s:.1f} s)")
    typer.echo(f"done {res.count('done')} / failed {res.count('failed')} / skipped {res.count('skipped')}")
    if res.count("failed"):
        raise typer.Exit(1)


@app.command("vo", epilog=_examples('fusion vo out/simcam --out out/simcam-vo',
                   'fusion vo out/kitti06 --out out/kitti06-vo --matcher orb',
                   'fusion evaluate out/simcam-vo/vo_body.tum out/simcam/ground_truth.tum --align sim3 --free-frame'))
@_handle_errors
def visual_odometry(
    dataset: Annotated[Path, typer.Argument(help="dataset folder with a camera stream")],
    out: Annotated[Path, typer.Option(help="output folder")],
    config: Annotated[Optional[Path], typer.Option(help="YAML config (its vo section)")] = None,
    camera: Annotated[Optional[str], typer.Option(help="camera id when there are several")] = None,
    backend: Annotated[Optional[str], typer.Option(help="relative pose: opencv or pycolmap (overrides the config)")] = None,
    matcher: Annotated[Optional[str], typer.Option(help="klt or orb (overrides the config)")] = None,
    rerun: _RERUN = None,
    rerun_spawn: _RERUN_SPAWN = False,
    rerun_image_scale: _RERUN_IMAGE_SCALE = 0.25,
) -> None:
    """Monocular VO: vo_trajectory.tum/.csv, vo_measurements.csv, vo_quality.csv (docs/vo.md)."""
    from collections import Counter

    from fusion.tools.term import progress as progress_display

    from fusion.config import load_config
    from fusion.errors import ConfigError
    from fusion.tools.dataset import read_dataset
    from fusion.tools.vo_run import body_R_cam, run_vo, vo_fingerprint, write_vo_outputs

    cfg = load_config(config)
    vo_cfg = cfg.vo
    try:
        vo_cfg = vo_cfg.model_copy(update={k: type(getattr(vo_cfg, k))(v) for k, v in
                                           (("backend", backend), ("matcher", matcher)) if v is not None})
    except ValueError as exc:
        raise ConfigError(f"--backend/--matcher: {exc}") from None
    ds = read_dataset(dataset, cfg.validation)
    import contextlib

    from fusion.tools.rerun_log import vo_frame_logger

    with contextlib.ExitStack() as stack:
        log = _rerun_logger(stack, rerun, rerun_spawn, rerun_image_scale, out)
        with progress_display() as bar:
            task = bar.add_task("vo", total=1.0)
            res, sensor = run_vo(ds, vo_cfg, camera, progress=lambda f: bar.update(task, completed=f),
                                 on_frame=vo_frame_logger(log) if log else None)
        if log is not None:
            log.vo_quality(res.quality)
    files = write_vo_outputs(out, res, body_R_cam(sensor), source=vo_fingerprint(ds, vo_cfg, camera))
    n = len(res.quality)
    ms = sum(q.ms_track + q.ms_geometry + q.ms_detect for q in res.quality) / max(n, 1)
    counts = ", ".join(f"{k} {v}" for k, v in Counter(q.status for q in res.quality).most_common())
    typer.echo(f"{n} frames ({counts}); {len(res.measurements)} measurements; {ms:.1f} ms/frame in the VO; "
               f"wrote {len(files)} files to {out}")


@app.command(epilog=_examples('fusion evaluate out/comma-isam2/trajectory.tum out/comma/ground_truth.tum --align posyaw',
                   'fusion evaluate est.tum ref.tum --rpe-delta 50 --json metrics.json'))
@_handle_errors
def evaluate(
    estimate: Annotated[Path, typer.Argument(help="estimated trajectory, TUM (t x y z qx qy qz qw)")],
    reference: Annotated[Path, typer.Argument(help="reference trajectory, TUM (e.g. a dataset's ground_truth.tum)")],
    align: Annotated[Align, typer.Option(help="none, se3, posyaw (translation + yaw) or sim3")] = Align.SE3,
    max_gap: Annotated[Optional[float], typer.Option(help="largest reference gap to interpolate over [s]")] = None,
    rpe_delta: Annotated[float, typer.Option(help="RPE segment length [m]")] = 100.0,
    window: Annotated[float, typer.Option(help="also print the ATE per window of this many seconds from the "
                                          "first pose matched to the reference, under the one alignment "
                                          "(0: no table) [s]")] = 0.0,
    free_frame: Annotated[bool, typer.Option(
        "--free-frame", help="the estimate's world frame is not level (e.g. a VO trajectory, in its first camera's "
        "frame): fit the full rotation even on a straight path, as evo does")] = False,
    json_out: Annotated[Optional[Path], typer.Option("--json", help="write the metrics as JSON")] = None,
) -> None:
    """ATE, RPE and KITTI drift of a trajectory against a reference (metres, degrees; evo-compatible).

    On a nearly straight path the roll about the path is undetermined; se3 and sim3 then fit the yaw only
    (reported as posyaw / sim3-yaw), which is right for a level (NED) estimate. --free-frame turns that off."""
    from fusion.core.metrics import Align, evaluate as run_metrics
    from fusion.errors import ConfigError, EstimatorError
    from fusion.tools.tum import read_tum

    import math

    if not (math.isfinite(rpe_delta) and rpe_delta > 0):
        raise ConfigError(f"--rpe-delta {rpe_delta:g}: must be a positive length [m]")
    if max_gap is not None and not (math.isfinite(max_gap) and max_gap > 0):
        raise ConfigError(f"--max-gap {max_gap:g}: must be a positive time [s]")
    if not (math.isfinite(window) and window >= 0):
        raise ConfigError(f"--window {window:g}: must be 0 (none) or a positive time [s]")
    te, pe, qe = read_tum(estimate)
    tr, pr, qr = read_tum(reference)
    try:
        m = run_metrics(te, pe, qe, tr, pr, qr, align=align, max_gap_s=max_gap, rpe_delta_m=rpe_delta,
                        level=not free_frame, window_s=window or 60.0)
    except ValueError as exc:
        raise EstimatorError(f"{estimate} vs {reference}: {exc}") from None
    a = m["ate"]
    typer.echo(f"aligned: {m['align']}, {a['n']} poses over {m['duration_s']:.1f} s")
    typer.echo(f"ATE  rmse {a['rmse']:.4f}  mean {a['mean']:.4f}  median {a['median']:.4f}  max {a['max']:.4f} m")
    typer.echo(f"     horizontal rmse {a['horizontal']['rmse']:.4f} m, vertical rmse {a['vertical']['rmse']:.4f} m, "
               f"rotation rmse {a['rotation_deg']['rmse']:.3f} deg")
    typer.echo(f"     rotation from the start (no alignment) rmse {m['rotation_from_start_deg']['rmse']:.3f} deg")
    r = m["rpe"]
    typer.echo(f"RPE  per {r['delta']:g} {r['unit']}: translation rmse {r['translation']['rmse']:.4f} m, "
               f"rotation rmse {r['rotation_deg']['rmse']:.3f} deg ({r['n']} pairs)")
    typer.echo(f"KITTI drift: t_rel {m['t_rel_percent']:.3f} %, r_rel {m['r_rel_deg_per_100m']:.4f} deg/100 m")
    if window:
        t_first = float(te[0]) if len(te) else 0.0
        typer.echo(f"ATE per {window:g} s (s from the first pose matched to the reference; the whole "
                   "trajectory's alignment):")
        typer.echo("   from     to      n    3-D rmse  horizontal  vertical [m]")
        for w in m["ate_windows"]:
            typer.echo(f"  {w['t0_s'] - t_first:5.0f}  {w['t1_s'] - t_first:5.0f}  {w['n']:5d}  {w['rmse']:10.3f}  "
                       f"{w['horizontal']:10.3f}  {w['vertical']:8.3f}")
    if json_out is not None:
        from fusion.tools.outputs import write_json

        write_json(json_out, m)


@app.command("plot", epilog=_examples("fusion plot out/comma-ekf out/comma-isam2 --ref out/comma/ground_truth.tum",
                                     "fusion plot out/comma-compare --ref out/comma/ground_truth.tum --save out/comma.png",
                                     "fusion plot out/comma-isam2/trajectory.tum other_tool.tum --align posyaw --ref gt.tum"))
@_handle_errors
def plot_runs(
    runs: Annotated[list[Path], typer.Argument(metavar="RUN...", help="fusion run folders, fusion compare folders "
                                               "or TUM files")],
    ref: Annotated[Optional[Path], typer.Option(help="reference trajectory, TUM (e.g. a dataset's ground_truth.tum): "
                                                "adds the horizontal error against time")] = None,
    align: Annotated[Align, typer.Option(help="alignment of each trajectory onto --ref for its error")] = Align.SE3,
    save: Annotated[Optional[Path], typer.Option(metavar="F.png", help="write the figure to this PNG instead of "
                                                 "showing it")] = None,
) -> None:
    """Trajectories, horizontal errors and speeds of runs, on screen or to a PNG (like evo_traj)."""
    import os

    from fusion.errors import ConfigError
    from fusion.tools.plot_runs import collect, plot

    if save is None and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise ConfigError("no display to show the figure on: give --save F.png")
    curves = collect(runs)
    reference = None
    if ref is not None:
        from fusion.tools.tum import read_tum

        reference = read_tum(ref)
    import matplotlib

    if save is not None:
        matplotlib.use("Agg", force=True)
    fig = plot(curves, reference, align.value, ref.name if ref is not None else "reference")
    if save is not None:
        import io

        from fusion.fileio.atomic import write_bytes_atomic

        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=110)
        write_bytes_atomic(save, buf.getvalue())
        typer.echo(f"wrote {save}: {len(curves)} trajectories" + (f" against {ref}" if ref is not None else ""))
    else:
        import matplotlib.pyplot as plt

        plt.show()


@app.command("config", epilog=_examples('fusion config',
                   'fusion config data/configs/planetary-rover.yaml'))
@_handle_errors
def show_config(config: Annotated[Optional[Path], typer.Argument(help="YAML config to resolve")] = None) -> None:
    """Print the resolved configuration (defaults filled in) as YAML."""
    from fusion.config import dump_config, load_config

    sys.stdout.write(dump_config(load_config(config)))


def _next_steps(commands: list[str]) -> None:
    if commands:
        typer.echo("next:")
        for c in commands:
            typer.echo(f"  {c}")


def _calibration_next_steps(out_dir: Path, scen) -> list[str]:
    """The commands that calibrate from what ``simulate-calibration`` wrote (docs/simulation.md)."""
    import shlex

    q = lambda p: shlex.quote(str(p))  # noqa: E731
    cols, rows = scen.chessboard.inner_corners
    imu = out_dir / "imu"
    heading = sorted(imu.glob("heading_[0-9][0-9][0-9].csv"))
    temps = sorted(imu.glob("temp_*c.csv"))
    cmds = [f"fusion calibrate camera {q(out_dir / 'camera' / '*.png')} --pattern {cols}x{rows} "
            f"--square {scen.chessboard.square_m:g} --out {q(out_dir / 'camera.yml')}"]
    if heading:
        cmds.append("fusion calibrate imu-bias " + " ".join(map(q, heading))
                    + "".join(f" --temperature-log {q(t)}" for t in temps) + f" --out {q(out_dir / 'imu_calibration.yaml')}")
    if (imu / "gyro_static.csv").is_file():
        cmds.append(f"fusion calibrate imu-noise {q(imu / 'gyro_static.csv')} --out {q(out_dir / 'imu.yaml')}")
    cmds.append(f"# the truth to compare with: {q(out_dir / 'camera_truth.yaml')}, {q(out_dir / 'imu_truth.yaml')}")
    return cmds


# ------------------------------------------------------------------------------------------ calibrate
calibrate_app = typer.Typer(no_args_is_help=True, help="IMU biases, IMU noise (Allan deviation), camera intrinsics.")
app.add_typer(calibrate_app, name="calibrate")


_ACCEL_UNIT = Annotated[AccelUnit, typer.Option("--accel-unit", help="unit of ax, ay, az in a plain CSV")]
_GYRO_UNIT = Annotated[GyroUnit, typer.Option("--gyro-unit", help="unit of gx, gy, gz in a plain CSV")]


@calibrate_app.command("imu-bias", epilog=_examples('fusion calibrate imu-bias out/calib/static_imu/heading_*.csv --out out/imu_calibration.yaml'))
@_handle_errors
def calibrate_imu_bias(
    logs: Annotated[list[Path], typer.Argument(help="static logs, one per heading (the document's 4 directions); "
                                                    "dataset folders or plain CSV (t, gx, gy, gz, ax, ay, az[, temp_c])")],
    out: Annotated[Path, typer.Option(help="IMU calibration YAML to write (pre-processing reads it)")],
    temperature_logs: Annotated[Optional[list[Path]], typer.Option("--temperature-log", help="static log at another "
                                                                   "temperature (repeat): fits L(T)")] = None,
    history: Annotated[Optional[list[Path]], typer.Option(help="an earlier calibration YAML (repeat): fits the aging rate")] = None,
    gravity: Annotated[float, typer.Option(help="local gravity [m/s^2]")] = 9.80665,
    latitude: Annotated[Optional[float], typer.Option(help="latitude [deg]: remove the vertical Earth rate from the gyro bias")] = None,
    accel_unit: _ACCEL_UNIT = AccelUnit.MPS2,
    gyro_unit: _GYRO_UNIT = GyroUnit.RADPS,
) -> None:
    """Accelerometer and gyro biases from standstill logs (docs/calibration.md), with L(T) and aging."""
    from fusion.tools.calibrate import calibrate_imu_bias as run

    r = run(logs, out, temperature_logs=temperature_logs or [], history=history or [], gravity_mps2=gravity,
            latitude_deg=latitude, accel_unit=accel_unit.value, gyro_unit=gyro_unit.value)
    b = r.bias
    for w in b.warnings:
        typer.echo(f"warning: {w}", err=True)
    typer.echo("accel bias [m/s^2]: " + "  ".join(f"{v:+.5f} +- {s:.5f}" for v, s in zip(b.accel, b.accel_se)))
    typer.echo("gyro bias [rad/s]:  " + "  ".join(f"{v:+.3e} +- {s:.1e}" for v, s in zip(b.gyro, b.gyro_se)))
    typer.echo(f"wrote {r.out} and {r.report}")


@calibrate_app.command("imu-noise", epilog=_examples('fusion convert imu-rda ../shared/data/imu_static_adis16405/adis_16405_imu1.rda out/adis',
                   'fusion calibrate imu-noise out/adis --out out/imu.yaml'))
@_handle_errors
def calibrate_imu_noise(
    log: Annotated[Path, typer.Argument(help="a long static log: dataset folder or plain CSV")],
    out: Annotated[Path, typer.Option(help="Kalibr imu.yaml to write")],
    rate: Annotated[Optional[float], typer.Option(help="sample rate [Hz]; default: from t")] = None,
    sensor: Annotated[Optional[str], typer.Option(help="IMU id in a dataset with several")] = None,
    accel_unit: _ACCEL_UNIT = AccelUnit.MPS2,
    gyro_unit: _GYRO_UNIT = GyroUnit.RADPS,
) -> None:
    """Overlapping Allan deviation, noise read-offs per axis, Kalibr imu.yaml (docs/calibration.md)."""
    from fusion.tools.calibrate import calibrate_imu_noise as run

    r = run(log, out, rate_hz=rate, accel_unit=accel_unit.value, gyro_unit=gyro_unit.value, sensor_id=sensor)
    units = {"gyro": ("rad/s/sqrt(Hz)", "rad/s", "rad/s^2/sqrt(Hz)"), "accel": ("m/s^2/sqrt(Hz)", "m/s^2", "m/s^3/sqrt(Hz)")}
    typer.echo(f"{'axis':5} {'white N':>11} {'bias instab. B':>14} {'random walk K':>13}  units (N, B, K)")
    for k, f in r.fits.items():
        bound = " (K: upper bound, no +1/2 slope in the log)" if f.random_walk_is_bound else ""
        u = units["gyro" if k.lower().startswith("g") else "accel"]
        typer.echo(f"{k:5} {f.white:11.3e} {f.bias_instability:14.3e} {f.random_walk:13.3e}  {', '.join(u)}{bound}")
    typer.echo(f"wrote {r.out} and {r.report}")


@calibrate_app.command("camera", epilog=_examples("fusion calibrate camera '../shared/data/opencv_chessboard/*.jpg' --pattern 9x6 --square 0.025 --out out/cam.yml",
                   "fusion calibrate camera 'out/calib/chessboard/*.png' --pattern 9x6 --square 0.03 --out out/cam.yml --model auto"))
@_handle_errors
def calibrate_camera(
    images: Annotated[str, typer.Argument(help="image glob, quoted (e.g. 'calib/*.png')")],
    pattern: Annotated[str, typer.Option(help="inner corners COLSxROWS, e.g. 9x6")],
    square: Annotated[float, typer.Option(help="square size [m]")],
    out: Annotated[Path, typer.Option(help="OpenCV FileStorage YAML to write")],
    model: Annotated[str, typer.Option(help="distortion model: k1k2, k1k2p1p2, full (k1 k2 p1 p2 k3), or auto "
                                            "(smallest leave-one-view-out error)")] = "full",
    subpix_window: Annotated[Optional[int], typer.Option(min=1, help="corner refinement half-window [px]; default: "
                                                         "0.4 x corner spacing, at most 11 (11 = OpenCV's sample)")] = None,
) -> None:
    """Chessboard calibration: intrinsics, distortion, per-view errors (docs/calibration.md)."""
    from fusion.errors import ConfigError
    from fusion.tools.calibrate import calibrate_camera as run

    try:
        cols, rows = (int(v) for v in pattern.lower().split("x"))
    except ValueError:
        raise ConfigError(f"--pattern {pattern!r}: expected COLSxROWS, e.g. 9x6") from None
    if square <= 0:
        raise ConfigError("--square must be positive")
    res = run(images, (cols, rows), square, out, model, subpix_window)
    c = res.camera
    typer.echo(f"{len(res.views)} views ({len(res.rejected)} rejected), model {res.model}: fx {c.fx:.3f} fy {c.fy:.3f} "
               f"cx {c.cx:.3f} cy {c.cy:.3f} dist [{' '.join(f'{v:.5g}' for v in c.dist)}] RMS {res.rms_px:.4f} px")
    for name, reason in res.rejected:
        typer.echo(f"rejected {name}: {reason}", err=True)
    not_found = [n for n, reason in res.rejected if "chessboard found" in reason]
    total = len(res.views) + len(res.rejected)
    if 2 * len(not_found) >= total:
        typer.echo(f"warning: the {cols}x{rows} pattern was not found in {len(not_found)} of {total} views: check "
                   f"--pattern (inner corners, COLSxROWS: a board of {cols + 1}x{rows + 1} squares has {cols}x{rows}); "
                   "the calibration uses the remaining views only", err=True)
    typer.echo(f"wrote {out} and {out.with_suffix('.report.html')}")


@app.command("simulate-calibration", epilog=_examples('fusion simulate-calibration out/calib --seed 1'))
@_handle_errors
def simulate_calibration(
    out_dir: Annotated[Path, typer.Argument(help="folder to create")],
    scenario: Annotated[str, typer.Option(help="scenario whose camera, chessboard and static_imu keys are used")] = "urban-loop",
    seed: Annotated[int, typer.Option(help="random seed")] = 0,
    config: Annotated[Optional[Path], typer.Option(help="YAML merged into the scenario")] = None,
    force: Annotated[bool, typer.Option(help="replace OUT_DIR if it exists")] = False,
) -> None:
    """Simulated calibration captures with known truth: chessboard images and static IMU logs."""
    from fusion.sim.config import load_scenario
    from fusion.tools.calibrate import write_calibration_captures

    scen = load_scenario(scenario, None, config)
    write_calibration_captures(scen, seed, out_dir, overwrite=force)
    typer.echo(f"wrote {out_dir}: {scen.chessboard.views} chessboard views, static IMU logs, truth files")
    _next_steps(_calibration_next_steps(out_dir, scen))


@app.command(epilog=_examples("FUSION_TOKENS=$(openssl rand -hex 16) fusion serve --data-dir out/service",
                             "fusion serve --data-dir out/service --durability power --token-file tokens.txt"))
@_handle_errors
def serve(
    data_dir: Annotated[Path, typer.Option(help="where the sessions live (DATA_DIR/sessions/ID/)")],
    host: Annotated[str, typer.Option(help="interface to listen on (non-loopback needs tokens)")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="TCP port")] = 8765,
    durability: Annotated[Durability, typer.Option(help="process: an ack survives kill -9 (bytes in the kernel); "
                                                   "power: survives power loss (fdatasync before the ack)")] = Durability.PROCESS,
    token_file: Annotated[Optional[Path], typer.Option(help="bearer tokens, one a line (also: env FUSION_TOKENS, "
                                                       "comma-separated)")] = None,
    max_sessions_per_token: Annotated[int, typer.Option(help="open sessions per token")] = 64,
    max_queued_records: Annotated[int, typer.Option(help="records received but not yet estimated, per session; "
                                                    "past it the socket is not read")] = 2000,
    idle_timeout: Annotated[float, typer.Option(help="close a session with no connection and no frame for this "
                                                "long [s]")] = 900.0,
    stall_close: Annotated[float, typer.Option(help="a full queue with nothing estimated, or a client not "
                                               "reading, for this long closes the socket with 1013 [s]")] = 10.0,
    max_outbox: Annotated[int, typer.Option(help="messages waiting for a client that does not read; past it the "
                                            "socket is closed with 1013")] = 2000,
    sessions_per_process: Annotated[int, typer.Option(min=1, help="sessions whose estimators share one process "
                                                      "(1: a process each; a crash replays the others from their "
                                                      "logs into processes of their own)")] = 1,
    ssl_certfile: Annotated[Optional[Path], typer.Option(help="TLS certificate (PEM), passed to uvicorn")] = None,
    ssl_keyfile: Annotated[Optional[Path], typer.Option(help="TLS private key (PEM), passed to uvicorn")] = None,
) -> None:
    """Serve live estimator sessions over WebSocket (docs/service.md): acknowledged means durable."""
    from fusion.service.app import Limits, load_tokens, run_server

    tokens = load_tokens(token_file)
    limits = Limits(max_sessions_per_token=max_sessions_per_token, max_queued_records=max_queued_records,
                    idle_timeout_s=idle_timeout, max_outbox=max_outbox,
                    stall_close_s=stall_close)
    tls = {"ssl_certfile": str(ssl_certfile), "ssl_keyfile": str(ssl_keyfile)} if ssl_certfile else {}
    scheme = "wss" if tls else "ws"
    typer.echo(f"fusion serve: {scheme}://{host}:{port}, data in {data_dir}, durability {durability.value}, "
               f"{len(tokens)} token(s)" + ("" if tokens else " (no auth: loopback only)"))
    run_server(data_dir, host, port, durability.value, tokens, limits, sessions_per_process, **tls)


@app.command(epilog=_examples("fusion stream out/kitti00 --url ws://127.0.0.1:8765 --token $TOKEN --speed 10 --out out/live",
                             "fusion stream out/kitti00 --url ws://127.0.0.1:8765 --speed 10 --out out/live --rerun-spawn",
                             "fusion stream out/sim --url ws://127.0.0.1:8765 --speed max --estimator isam2 --out out/live-sim"))
@_handle_errors
def stream(
    dataset: Annotated[Path, typer.Argument(help="dataset folder to replay as live sensors")],
    url: Annotated[str, typer.Option(help="server, ws://HOST:PORT (wss:// with TLS)")],
    out: Annotated[Path, typer.Option(help="output folder: filtered.tum, trajectory.tum, stream.json")],
    token: Annotated[Optional[str], typer.Option(help="bearer token (default: env FUSION_TOKEN)")] = None,
    speed: Annotated[str, typer.Option(help="1 (real time), N (N x real time) or max")] = "1",
    estimator: Annotated[Estimator, typer.Option(help="the session's estimator")] = Estimator.FIXED_LAG,
    final: Annotated[str, typer.Option(help="final smoothing at close: isam2, batch or none")] = "isam2",
    config: _CONFIG = None,
    reconnect_timeout: Annotated[float, typer.Option(help="give up after this long without a connection [s]")] = 60.0,
    rerun: _RERUN = None,
    rerun_spawn: _RERUN_SPAWN = False,
    vo: Annotated[Optional[Path], typer.Option(help="send these VO measurements (a fusion vo output folder or its "
                                                    "vo_measurements.csv); default: the dataset's fusion vo output "
                                                    "when it has one, as fusion run finds it")] = None,
    estimates_hz: Annotated[float, typer.Option(help="filtered estimates the server sends per second of sensor time [Hz] "
                                                     "(0: every one)")] = 10.0,
) -> None:
    """Stream a dataset to `fusion serve`, paced by sensor time; reconnects and resumes; writes the results."""
    import os

    import yaml

    from fusion.client import ServiceError, stream_dataset
    from fusion.config import load_config

    if speed == "max":
        pace = None
    else:
        try:
            pace = float(speed)
        except ValueError:
            pace = -1.0
        if not pace > 0:
            _fail(f"--speed {speed}: expected a positive number or 'max'")
    if final not in ("isam2", "batch", "none"):
        _fail(f"--final {final}: expected isam2, batch or none")
    if not 0 <= estimates_hz <= 1000:
        _fail(f"--estimates-hz {estimates_hz:g}: expected 0 .. 1000")
    overlay = yaml.safe_load(config.read_text()) if config is not None else {}
    load_config(config)  # the same checks as fusion run (one-line errors)
    tok = token or os.environ.get("FUSION_TOKEN")
    import contextlib

    with contextlib.ExitStack() as stack:
        log = _rerun_logger(stack, rerun, rerun_spawn, 0.25, out)
        try:
            summary = stream_dataset(dataset, url, tok, out, speed=pace, estimator=estimator.value, final=final,
                                     config=overlay, reconnect_timeout_s=reconnect_timeout, vo_path=vo,
                                     estimates_hz=estimates_hz,
                                     on_message=log.live_messages(estimator.value) if log is not None else None)
        except ServiceError as exc:
            _fail(str(exc))
        if log is not None:  # the finished trajectories: the filtered one, the final smoothing, the truth
            from fusion.tools.dataset import read_dataset

            gt = read_dataset(dataset).recording.ground_truth
            if gt is not None:
                log.ground_truth(gt)
            for k, (name, f) in enumerate(((f"{estimator.value}-filtered", "filtered.tum"), (final, "trajectory.tum"))):
                if name != "none" and (out / f).is_file() and (out / f).stat().st_size:
                    log.tum_path(name, out / f, k)
    if rerun is not None:
        typer.echo(f"wrote {rerun}")
    p50, p99 = summary["ack_ms_p50"], summary["ack_ms_p99"]
    e99 = summary["estimate_latency_ms_p99"]
    typer.echo(f"session {summary['session_id']}: {summary['acked']}/{summary['frames']} frames acked, "
               f"{summary['estimates']} estimates, {summary['reconnects']} reconnects, ack p50/p99 "
               f"{p50:.2f}/{p99:.2f} ms, estimate p99 {e99 if e99 is not None else float('nan'):.1f} ms; wrote {out}")
    if summary["acked"] < summary["frames"]:
        _fail(f"{summary['frames'] - summary['acked']} frames were not acknowledged")


if __name__ == "__main__":  # pragma: no cover
    app()
