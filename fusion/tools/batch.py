"""``fusion batch``: many recordings at once, on a local process pool or on a Ray cluster.

One job per recording. A job gets paths only (GTSAM objects do not pickle) and returns a small dict. It
writes what ``fusion run`` (one estimator) or ``fusion compare`` (several) writes into ``OUT/<name>/``,
built in a temporary sibling and renamed into place, with the completion marker ``batch.json`` written last
inside it, so a folder ``OUT/<name>/`` with a ``batch.json`` is a finished recording and a rerun skips it.

Failures: an error in the recording itself (:class:`fusion.errors.FusionError`: bad data, bad config, an
estimator that cannot start) is deterministic, so it is reported with its one-line message and not
retried. Anything else (an unexpected exception, a worker process that died or was killed, a lost Ray node)
is retried once, then reported. Neither stops the batch.

The local backend runs ``workers`` single-process :class:`concurrent.futures.ProcessPoolExecutor` s
(forkserver, or spawn where there is none), each with one recording in flight, so a worker that dies takes
only its own recording with it and is replaced. BLAS/OpenMP threads are capped to 1 per worker (environment
variables, set before the workers start) and OpenCV's to 1 (``cv2.setNumThreads``): one recording per core.
"""

from __future__ import annotations

import contextlib
import csv
import glob
import hashlib
import io
import json
import math
import os
import socket
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from fusion.choices import BatchBackend
from fusion.errors import ConfigError, DataError, FusionError

MARKER = "batch.json"  # the completion marker, written last inside each recording's folder
STATE_DIR = ".batch"  # OUT/.batch: the lock and the in-flight markers (<name>.running)
MARKER_FORMAT = "fusion-batch/1"
ATTEMPTS = 2  # a job lost to a crash or an unexpected exception is retried once
THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
              "VECLIB_MAXIMUM_THREADS": "1", "NUMEXPR_NUM_THREADS": "1"}
BAG_SUFFIXES = (".bag", ".mcap", ".db3")


class JobError(Exception):
    """An unexpected failure inside a job, as one picklable line (retried once)."""


@dataclass(frozen=True)
class Recording:
    name: str  # the folder name under OUT
    path: Path  # the dataset folder (absolute)


@dataclass
class Outcome:
    name: str
    path: str
    status: str  # done | failed | skipped
    error: str = ""
    record: dict = field(default_factory=dict)  # the completion marker's content (done, skipped)
    attempts: int = 0


@dataclass
class BatchResult:
    outcomes: list[Outcome]
    wall_s: float
    startup_s: float  # backend start-up (Ray: init until the first task could run; local: 0)
    summary_files: list[Path] = field(default_factory=list)

    def count(self, status: str) -> int:
        return sum(o.status == status for o in self.outcomes)


# ------------------------------------------------------------------------------------------------ inputs
def resolve_inputs(inputs: list[str]) -> tuple[list[Recording], list[str]]:
    """Recordings from globs, dataset folders, or text files listing dataset folders (one a line, ``#``
    comments; relative lines are relative to the list file). Returns ``(recordings, notes)``.

    A path given explicitly that is not a dataset folder is an error; glob matches that are not dataset
    folders are skipped with a note. Bag files are refused for now (convert them first)."""
    paths: list[Path] = []
    notes: list[str] = []
    for arg in inputs:
        p = Path(arg)
        if p.is_dir():
            paths.append(_dataset_dir(p, arg))
        elif p.is_file():
            if p.suffix.lower() in BAG_SUFFIXES:
                raise ConfigError(_bag_message(arg))
            paths += _read_list(p)
        else:
            matches = sorted(glob.glob(arg, recursive=True))
            if not matches:
                raise ConfigError(f"input '{arg}': no such dataset folder, list file or matching glob")
            skipped = 0
            for m in map(Path, matches):
                if m.is_file() and m.suffix.lower() in BAG_SUFFIXES:
                    raise ConfigError(_bag_message(str(m)))
                if m.is_dir() and (m / "dataset.yaml").is_file():
                    paths.append(m)
                else:
                    skipped += 1
            if skipped:
                notes.append(f"{skipped} match(es) of '{arg}' are not dataset folders (no dataset.yaml): skipped")
    seen: dict[Path, None] = {}
    for p in paths:
        seen.setdefault(p.resolve(), None)
    if not seen:
        raise ConfigError("no recordings in the inputs")
    return _name(list(seen)), notes


def _bag_message(path: str) -> str:
    return (f"{path}: bag files are not supported by fusion batch yet; convert the recording to a dataset "
            "folder first (fusion convert) and pass the folder")


def _dataset_dir(p: Path, where: str) -> Path:
    if not (p / "dataset.yaml").is_file():
        hint = (f"; for the dataset folders in it, give the glob '{p / '*'}'"
                if any((c / "dataset.yaml").is_file() for c in p.iterdir() if c.is_dir()) else "")
        raise ConfigError(f"{where}: not a dataset folder (no dataset.yaml){hint}")
    return p


def _read_list(path: Path) -> list[Path]:
    out = []
    for k, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), start=1):
        entry = line.split("#", 1)[0].strip()
        if not entry:
            continue
        if Path(entry).suffix.lower() in BAG_SUFFIXES:
            raise ConfigError(_bag_message(f"{path}:{k}: '{entry}'"))
        p = Path(entry) if Path(entry).is_absolute() else path.parent / entry
        if not p.is_dir():
            raise DataError.at(path, k, None, f"'{entry}': no such dataset folder")
        out.append(_dataset_dir(p, f"{path}:{k}: '{entry}'"))
    return out


def _name(paths: list[Path]) -> list[Recording]:
    """Folder names; where two recordings share one, parent folders are prefixed (``day1__drive``)."""
    depth = {p: 1 for p in paths}

    def label(p: Path) -> str:
        return "__".join(p.parts[-depth[p]:]).lstrip("/") or "root"

    while True:
        groups: dict[str, list[Path]] = {}
        for p in paths:
            groups.setdefault(label(p), []).append(p)
        clashes = [g for g in groups.values() if len(g) > 1]
        if not clashes:
            return [Recording(label(p), p) for p in paths]
        for g in clashes:
            for p in g:
                depth[p] = min(depth[p] + 1, len(p.parts))


# ------------------------------------------------------------------------------------------------ one job
def process_recording(dataset_dir: str | Path, out_dir: str | Path, estimators: list[str],
                      config: str | Path | None, command: str = "") -> dict:
    """What ``fusion run`` (one estimator) or ``fusion compare`` (several) does to one recording, writing the
    same files into ``out_dir``; returns small facts for the fleet summary (duration, distance, ATE, health).

    The adapter between the batch and the single-recording path: the pipeline the two commands run
    (:mod:`fusion.tools.pipeline`), with their default options (no ablation, VO when the dataset has a
    camera, se3 alignment)."""
    import numpy as np

    from fusion.config import load_config
    from fusion.tools.compare import run_comparison, write_comparison
    from fusion.tools.outputs import health_share
    from fusion.tools.pipeline import prepare, run_prepared

    out_dir = Path(out_dir)
    cfg = load_config(Path(config) if config else None)
    p = prepare(Path(dataset_dir), cfg)
    gt = p.ds.recording.ground_truth
    if len(estimators) == 1:
        result = run_prepared(p, estimators[0], align="se3")
        result.write(out_dir, force=True)  # out_dir: the batch's own (empty) temporary folder
        metrics, trajectories, main_run = result.metrics or {}, result.named_trajectories(), result
    else:
        labelled = [(lab.t0_s, lab.t1_s) for lab in p.ds.meta.labels if lab.kind == "gnss_outage"]
        comp = run_comparison(p, list(estimators), labelled, "se3")
        write_comparison(out_dir, comp, p.inputs(), cfg, gt, f"fusion compare: {p.ds.meta.name}", p.vo_quality,
                         command, force=True)
        metrics, trajectories, main_run = comp.metrics, comp.trajectories(), comp.runs[estimators[0]]
    t0, t1 = p.ds.recording.time_span_s
    main = trajectories[estimators[0]]
    distance = float(np.sum(np.linalg.norm(np.diff(main.p_ned[:, :2], axis=0), axis=1))) if len(main) > 1 else 0.0
    facts = {"duration_s": t1 - t0, "distance_m": distance,
             "ate_m": {e: metrics[e]["ate"]["rmse"] for e in estimators if e in metrics}}
    share = health_share(main_run)
    if share:
        facts["health"] = share
    return facts


def health_facts(out_dir: Path, estimator: str) -> dict:
    """Time share of each health state and the sensors named in ``health.csv`` (``<estimator>-health.csv``
    after a comparison), when the run wrote one: columns ``t`` and ``state``, optionally ``sensor``. Each row's
    state lasts until the next row; the last row gets the median interval."""
    path = next((p for p in (out_dir / "health.csv", out_dir / f"{estimator}-health.csv") if p.is_file()), None)
    if path is None:
        return {}
    with path.open(newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    if not rows or not {"t", "state"} <= set(rows[0]):
        return {}
    t = []
    for k, r in enumerate(rows, start=2):
        try:
            t.append(float(r["t"]))
        except (TypeError, ValueError):
            raise DataError.at(path, k, "t", f"not a number: {r['t']!r}") from None
    import numpy as np

    t = np.asarray(t)
    order = np.argsort(t, kind="stable")
    dt = np.diff(t[order])
    dt = np.append(dt, np.median(dt) if len(dt) else 1.0)
    share: dict[str, float] = {}
    for i, d in zip(order, dt):
        share[rows[i]["state"]] = share.get(rows[i]["state"], 0.0) + float(d)
    total = sum(share.values()) or 1.0
    sensors = sorted({r["sensor"] for r in rows if r.get("sensor")}) if "sensor" in rows[0] else []
    return {"health": {s: v / total for s, v in sorted(share.items())}, "sensors_excluded": sensors}


def _one_line(exc: BaseException) -> str:
    lines = [s for s in str(exc).splitlines() if s.strip()] or [type(exc).__name__]
    more = f" (and {len(lines) - 1} more)" if len(lines) > 1 else ""
    return lines[0] + more


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _worker_init() -> None:
    """Once per worker process: one OpenCV thread (BLAS/OpenMP are capped by the environment)."""
    with contextlib.suppress(ImportError):
        import cv2

        cv2.setNumThreads(1)


def run_job(spec: dict) -> dict:
    """One recording, in a worker: build ``OUT/<name>/`` atomically, completion marker last. ``spec`` holds
    paths and names only; the result is a small dict (see :class:`Outcome`)."""
    from fusion.fileio.atomic import atomic_directory, write_text_atomic
    from fusion.tools.outputs import write_json

    _worker_init()
    out_root, name = Path(spec["out"]), spec["name"]
    running = out_root / STATE_DIR / f"{name}.running"
    write_text_atomic(running, json.dumps({"host": socket.gethostname(), "pid": os.getpid(),
                                           "attempt": spec.get("attempt", 1), "started": time.time()}) + "\n")
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        done = read_marker(out_root / name)
        if done is not None:  # an earlier attempt finished, then its worker was lost before it could say so
            return {"status": "done", "record": done}
        with atomic_directory(out_root / name) as tmp:
            tmp.chmod(0o777 & ~_umask())  # mkdtemp makes it 0700; a result folder is as readable as `fusion run`'s
            facts = process_recording(spec["dataset"], tmp, spec["estimators"], spec["config"], spec.get("command", ""))
            facts = {**health_facts(tmp, spec["estimators"][0]), **facts}  # the run's own health share first
            record = {"format": MARKER_FORMAT, "dataset": spec["dataset"], "estimators": spec["estimators"],
                      "config": spec["config"], "config_sha256": spec["config_sha256"],
                      "wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0,
                      "host": socket.gethostname(), "pid": os.getpid(),
                      "backend": spec.get("backend", ""), "attempt": spec.get("attempt"), "finished": time.time(),
                      **facts}
            with contextlib.suppress(ImportError):  # the worker's peak so far (Linux: kB), for sizing
                import resource

                record["worker_max_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
            write_json(tmp / MARKER, record)
        return {"status": "done", "record": record}
    except FusionError as exc:
        return {"status": "failed", "error": _one_line(exc), "wall_s": time.perf_counter() - t0}
    except Exception as exc:  # unexpected: one picklable line, retried once by the backend
        raise JobError(f"{type(exc).__name__}: {_one_line(exc)}") from None
    finally:
        with contextlib.suppress(OSError):
            running.unlink()


# ------------------------------------------------------------------------------------------------ batch
def config_digest(config: Path | None) -> str:
    """sha256 of the resolved config: a rerun skips only recordings made with the same one."""
    from fusion.config import dump_config, load_config

    return hashlib.sha256(dump_config(load_config(config)).encode()).hexdigest()


def read_marker(folder: Path) -> dict | None:
    p = folder / MARKER
    if not p.is_file():
        return None
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise DataError.at(p, None, None, f"unreadable completion marker: {exc}") from None
    return data if isinstance(data, dict) and data.get("format") == MARKER_FORMAT else None


@contextlib.contextmanager
def _lock(out: Path) -> Iterator[None]:
    """One batch at a time writes into OUT (an advisory lock on OUT/.batch/lock)."""
    state = out / STATE_DIR
    state.mkdir(parents=True, exist_ok=True)
    try:
        import fcntl
    except ImportError:  # no flock (Windows): no lock
        yield
        return
    with open(state / "lock", "a+") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise ConfigError(f"{out}: another fusion batch is writing into it ({state / 'lock'})") from None
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _clean_leftovers(out: Path, name: str) -> None:
    """Remove what a killed job of ``name`` left: its in-flight marker and the temporary build folder of its
    dead process (:func:`fusion.fileio.atomic.clean_stale`, the one rule for every atomic writer)."""
    from fusion.fileio.atomic import clean_stale

    with contextlib.suppress(OSError):
        (out / STATE_DIR / f"{name}.running").unlink()
    clean_stale(out / name)


def run_batch(recordings: list[Recording], out: Path, estimators: list[str], config: Path | None = None,
              backend: BatchBackend | str = BatchBackend.LOCAL, address: str | None = None, workers: int | None = None,
              on_outcome: Callable[[Outcome], None] | None = None, on_start: Callable[[int], None] | None = None,
              write_summaries: bool = True) -> BatchResult:
    """Process every recording not done yet; skip the done ones; write ``summary.csv`` and ``summary.html``.

    ``on_start(n_to_run)`` is called once the skipped ones are known, ``on_outcome`` after each recording."""
    from fusion.choices import Estimator

    t_start = time.perf_counter()
    backend = BatchBackend(backend)
    bad = [e for e in estimators if e not in {x.value for x in Estimator}]
    if bad or not estimators:
        raise ConfigError(f"--estimator: unknown {', '.join(bad) or '(none given)'} (choose from "
                          f"{', '.join(x.value for x in Estimator)})")
    estimators = list(dict.fromkeys(estimators))
    if workers is not None and workers < 1:
        raise ConfigError("--workers must be at least 1")
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    config = Path(config).resolve() if config is not None else None
    digest = config_digest(config)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    outcomes: dict[str, Outcome] = {}
    todo: list[dict] = []
    startup_s = 0.0
    with _lock(out):
        for rec in recordings:
            folder = out / rec.name
            marker = read_marker(folder)
            if marker is not None:
                if marker.get("estimators") != estimators:
                    made = ",".join(marker.get("estimators") or [])
                    raise ConfigError(f"{folder / MARKER}: made with --estimator {made}, not {','.join(estimators)}; "
                                      "use another --out")
                if marker.get("config_sha256") != digest:
                    made = marker.get("config") or "the defaults"
                    raise ConfigError(f"{folder / MARKER}: made with another resolved config ({made}); "
                                      "use another --out")
                outcomes[rec.name] = Outcome(rec.name, str(rec.path), "skipped", record=marker)
                continue
            if folder.exists() and (not folder.is_dir() or any(folder.iterdir())):
                raise ConfigError(f"{folder}: exists and is not a finished batch result (no {MARKER}); "
                                  "use another --out")
            _clean_leftovers(out, rec.name)
            command = (f"fusion compare {rec.path} --out {folder} --estimators {','.join(estimators)}"
                       + (f" --config {config}" if config else "")) if len(estimators) > 1 else ""
            todo.append({"dataset": str(rec.path), "out": str(out.resolve()), "name": rec.name,
                         "estimators": estimators, "config": str(config) if config else None,
                         "config_sha256": digest, "backend": backend.value, "command": command, "attempt": 1})
        for o in outcomes.values():
            if on_outcome:
                on_outcome(o)
        if on_start:
            on_start(len(todo))

        def report(o: Outcome) -> None:
            outcomes[o.name] = o
            if on_outcome:
                on_outcome(o)

        if todo:
            if backend == BatchBackend.LOCAL:
                _run_local(todo, out, workers or cores, report)
            else:  # a local Ray instance gets `workers` CPUs (default: this machine's); a cluster runs what fits
                startup_s = _run_ray(todo, out, address, workers or (cores if address is None else None), report)
        ordered = [outcomes[r.name] for r in recordings]
        result = BatchResult(ordered, time.perf_counter() - t_start, startup_s)
        if write_summaries:
            result.summary_files = write_summary(out, ordered, estimators)
    return result


def _outcome(spec: dict, res: dict, attempts: int) -> Outcome:
    if res["status"] == "done":
        return Outcome(spec["name"], spec["dataset"], "done", record=res["record"], attempts=attempts)
    return Outcome(spec["name"], spec["dataset"], "failed", error=res["error"], attempts=attempts,
                   record={"wall_s": res.get("wall_s", float("nan"))})


@contextlib.contextmanager
def _capped_threads() -> Iterator[None]:
    """THREAD_ENV in the environment while the workers start (they inherit it), then restored."""
    old = {k: os.environ.get(k) for k in THREAD_ENV}
    os.environ.update(THREAD_ENV)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _run_local(todo: list[dict], out: Path, workers: int, report: Callable[[Outcome], None]) -> None:
    import multiprocessing as mp
    from collections import deque
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
    ctx = mp.get_context(method)
    if method == "forkserver":  # workers fork from a server that has the estimation code imported already
        ctx.set_forkserver_preload(["fusion.tools.batch", "fusion.tools.pipeline", "fusion.estimation.session",
                                    "fusion.estimation.graph", "fusion.tools.compare"])
    pending = deque(todo)
    slots: list[ProcessPoolExecutor | None] = [None] * min(workers, len(todo))
    running: dict = {}  # future -> (slot index, spec)

    def new_pool() -> ProcessPoolExecutor:
        return ProcessPoolExecutor(max_workers=1, mp_context=ctx, initializer=_worker_init)

    with _capped_threads():
        try:
            while pending or running:
                for i in range(len(slots)):
                    if pending and not any(s == i for s, _ in running.values()):
                        slots[i] = slots[i] or new_pool()
                        spec = pending.popleft()
                        running[slots[i].submit(run_job, spec)] = (i, spec)
                done, _ = wait(list(running), return_when=FIRST_COMPLETED)
                for fut in done:
                    i, spec = running.pop(fut)
                    try:
                        report(_outcome(spec, fut.result(), spec["attempt"]))
                        continue
                    except BrokenProcessPool:
                        slots[i].shutdown(wait=False, cancel_futures=True)
                        slots[i] = None
                        _clean_leftovers(out, spec["name"])
                        done = read_marker(out / spec["name"])
                        if done is not None:  # lost after its folder was in place: it is finished
                            report(_outcome(spec, {"status": "done", "record": done}, spec["attempt"]))
                            continue
                        why = "the worker process died (killed, out of memory or crashed)"
                    except JobError as exc:
                        why = str(exc)
                    if spec["attempt"] < ATTEMPTS:
                        pending.appendleft({**spec, "attempt": spec["attempt"] + 1})
                    else:
                        report(Outcome(spec["name"], spec["dataset"], "failed", attempts=spec["attempt"],
                                       error=f"{why} (attempt {spec['attempt']} of {ATTEMPTS})",
                                       record={"wall_s": float("nan")}))
        finally:
            for s in slots:
                if s is not None:
                    s.shutdown(wait=True, cancel_futures=True)


def _ray():
    try:
        import ray
    except ImportError:
        raise ConfigError("--backend ray needs Ray: pip install 'fusion-nav[ray]'") from None
    return ray


def start_ray(address: str | None = None, cpus: int | None = None) -> None:
    """``ray.init`` as the batch does it: a local instance of ``cpus`` CPUs when ``address`` is None, else a
    connection (``auto``, ``ray://HOST:PORT``); workers get THREAD_ENV (one BLAS/OpenMP thread each)."""
    ray = _ray()
    kwargs = {"runtime_env": {"env_vars": THREAD_ENV}, "include_dashboard": False, "log_to_driver": False,
              "configure_logging": False}
    try:
        if address is None:
            ray.init(num_cpus=cpus, **kwargs)
        else:
            ray.init(address=address, **kwargs)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        raise ConfigError(f"--address {address}: cannot start or reach Ray: {_one_line(exc)}") from None


def _run_ray(todo: list[dict], out: Path, address: str | None, workers: int | None,
             report: Callable[[Outcome], None]) -> float:
    """One Ray task per recording (1 CPU each), retried once on a crash or an unexpected exception. Starts a
    local Ray instance of ``workers`` CPUs when ``address`` is None, else connects (``auto``, ``ray://...``).
    Returns the start-up time [s]: init until the first task has run."""
    t0 = time.perf_counter()
    ray = _ray()
    started_here = not ray.is_initialized()
    if started_here:
        start_ray(address, workers)
    task = ray.remote(num_cpus=1, max_retries=ATTEMPTS - 1, retry_exceptions=[JobError])(run_job)
    ray.get(ray.remote(num_cpus=1)(_worker_init).remote())  # the first task: a worker is up
    startup = time.perf_counter() - t0
    try:
        limit = workers if address is not None and workers else len(todo)  # --workers caps a cluster's share
        pending = list(todo)
        refs: dict = {}
        while pending or refs:
            while pending and len(refs) < limit:
                spec = pending.pop(0)
                refs[task.remote({**spec, "attempt": None})] = spec  # Ray counts the attempts itself
            ready, _ = ray.wait(list(refs), num_returns=1)
            for ref in ready:
                spec = refs.pop(ref)
                try:
                    report(_outcome(spec, ray.get(ref), 0))
                except Exception as exc:  # retries exhausted: RayTaskError(JobError), WorkerCrashedError, ...
                    _clean_leftovers(out, spec["name"])
                    cause = getattr(exc, "cause", None) or exc
                    report(Outcome(spec["name"], spec["dataset"], "failed", attempts=ATTEMPTS,
                                   error=f"{_one_line(cause)} (after {ATTEMPTS} attempts)",
                                   record={"wall_s": float("nan")}))
    finally:
        if started_here:
            ray.shutdown()
    return startup


# ------------------------------------------------------------------------------------------------ summary
def summary_rows(outcomes: list[Outcome], estimators: list[str]) -> tuple[list[str], list[dict]]:
    """One row per recording, the worst first: failures, then the largest ATE of the first estimator, then
    those without ground truth (largest share of time not in the most common health state first)."""
    states = sorted({s for o in outcomes for s in o.record.get("health", {})})
    header = (["name", "status", "duration_s", "distance_m"] + [f"ate_{e}_m" for e in estimators]
              + [f"health_{s}" for s in states] + ["sensors_excluded", "wall_s", "cpu_s", "error", "dataset"])
    rows = []
    for o in outcomes:
        r = o.record
        row = {"name": o.name, "status": o.status, "duration_s": r.get("duration_s"), "distance_m": r.get("distance_m"),
               "sensors_excluded": ";".join(r.get("sensors_excluded", [])), "wall_s": r.get("wall_s"),
               "cpu_s": r.get("cpu_s"),
               "error": o.error, "dataset": o.path}
        for e in estimators:
            row[f"ate_{e}_m"] = r.get("ate_m", {}).get(e)
        for s in states:
            row[f"health_{s}"] = r.get("health", {}).get(s, 0.0) if r.get("health") else None
        rows.append(row)

    def badness(row: dict) -> tuple:
        ate = row[f"ate_{estimators[0]}_m"]
        shares = [row[f"health_{s}"] or 0.0 for s in states]
        return (row["status"] != "failed", ate is None or not math.isfinite(ate), -(ate or 0.0),
                -(1.0 - max(shares)) if shares else 0.0, row["name"])

    return header, sorted(rows, key=badness)


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return "" if math.isnan(v) else f"{v:.6g}"
    return str(v)


def write_summary(out: Path, outcomes: list[Outcome], estimators: list[str]) -> list[Path]:
    """``summary.csv`` and a self-contained ``summary.html`` (table, error against distance)."""
    from fusion.fileio.atomic import write_text_atomic
    from fusion.tools.report import HtmlReport, figure

    header, rows = summary_rows(outcomes, estimators)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for r in rows:
        w.writerow([_cell(r[h]) for h in header])
    files = [write_text_atomic(out / "summary.csv", buf.getvalue())]

    n = {s: sum(o.status == s for o in outcomes) for s in ("done", "failed", "skipped")}
    rep = HtmlReport(f"fusion batch: {len(outcomes)} recordings")
    rep.paragraph(f"done {n['done']} / failed {n['failed']} / skipped {n['skipped']} (skipped: finished by an "
                  f"earlier run); estimators {', '.join(estimators)}. Worst first.")
    ate_key = f"ate_{estimators[0]}_m"
    pts = [(r["distance_m"], r[ate_key], r["name"]) for r in rows
           if r[ate_key] is not None and r["distance_m"] is not None]
    rep.heading("Error against distance")
    if pts:
        subplots = figure()
        fig, ax = subplots(figsize=(8, 4.5))
        ax.plot([p[0] for p in pts], [p[1] for p in pts], "o", color="C0")
        for d, e, name in sorted(pts, key=lambda p: -p[1])[:10]:
            ax.annotate(name, (d, e), fontsize=7, xytext=(3, 3), textcoords="offset points")
        ax.set(xlabel="distance [m] (estimated path)", ylabel=f"ATE rmse [m] ({estimators[0]})",
               title="error against distance")
        ax.grid(alpha=0.3)
        rep.figure(fig, f"ATE of {estimators[0]} against the distance driven, one point per recording (fusion run's "
                        "alignment: se3, or position + yaw on a nearly straight path)")
    else:
        rep.paragraph("No recording has ground truth (or none finished): no error plot.")
    rep.heading("Recordings, the worst first")
    rep.table(header, [[_cell(r[h]) for h in header] for r in rows])
    files.append(rep.write(out / "summary.html"))
    return files
