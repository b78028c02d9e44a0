"""An open-loop load generator for ``fusion serve`` (its own process; ``scripts/bench.py serve_load`` runs it).

    python -m fusion.service.loadgen --url ws://127.0.0.1:8765 --token T --dataset DIR --sessions 16 \
        --speed 1 --seconds 20 --json out.json

Each session replays the same dataset's IMU and GNSS (no wheel, no VO) in frames of ``--frame-s`` sensor
time (0.1 s: 10 IMU records and, at 10 Hz, one fix), every frame sent at its scheduled time: the latencies
are measured from that scheduled time, so a stall of the server or of the generator is not hidden. By
default every session replays the drive's start and they all start together, so their costly updates (the
window's first marginalisation, a relinearisation) coincide: the worst case. With ``--stagger`` each session
replays its own stretch of the drive and the starts spread over ``--ramp-s``, as vehicles of a fleet would.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time

import numpy as np


def _pct(v, q):
    return float(np.percentile(v, q)) if len(v) else None


def replay_offsets(span_s: float, seconds: float, sessions: int, stagger: bool) -> list[float]:
    """Where in the drive (``span_s`` long) each session's ``seconds`` of replay start: all at 0, or with
    ``stagger`` session i at i/N of what the drive has beyond ``seconds`` (vehicles are not at the same moment
    of the same drive; a drive no longer than ``seconds`` is replayed from its start by every session)."""
    room = span_s - seconds
    return [room * i / sessions if stagger and room > 0 else 0.0 for i in range(sessions)]


async def _run(a) -> dict:
    from dataclasses import replace

    from fusion.client import Client, frames_of, setup_json
    from fusion.config import Config
    from fusion.tools.dataset import read_dataset
    from fusion.tools.pipeline import Prepared, dataset_datum

    ds = read_dataset(a.dataset)
    p = Prepared(Config(), ds, (), None, datum=dataset_datum(ds, Config()))
    setup = replace(p.setup(), wheel_id=None, vo_position_id=None, camera_id=None)
    t0 = p.t_start
    recs_all = [r for r in p.records() if type(r).__name__ in ("ImuSample", "GnssFix")]
    offsets = replay_offsets(recs_all[-1].stamp_s - t0 if recs_all else 0.0, a.seconds, a.sessions, a.stagger)
    by_offset = {off: frames_of([r for r in recs_all if off <= r.stamp_s - t0 <= off + a.seconds], a.frame_s)
                 for off in set(offsets)}  # (once per stretch: without --stagger one for every session)
    if not all(by_offset.values()):
        from fusion.errors import DataError

        raise DataError.at(a.dataset, None, "imu", f"no IMU or GNSS record in {a.seconds:g} s of the drive to replay")
    session_frames = [by_offset[off] for off in offsets]
    frames = session_frames[0]
    c = Client(a.url, a.token)
    loop = asyncio.get_running_loop()
    extra = {} if a.estimates_hz is None else {"estimates_hz": a.estimates_hz}
    overlay = a.overlay or {}
    sids = [await loop.run_in_executor(None, c.create_session, a.estimator, overlay, setup_json(setup), *([extra] if extra else []))
            for _ in range(a.sessions)]
    await asyncio.sleep(0.5)
    print("loadgen: streaming", flush=True)  # (scripts/bench.py serve_cpu takes its CPU snapshots at these lines)
    wall0 = time.perf_counter()
    # the sessions' frames are spread over one frame period (vehicles do not share a clock phase); with
    # --stagger their starts also over --ramp-s (vehicles do not all start their drive at the same moment)
    ramp = a.ramp_s if a.stagger else 0.0
    stats = await asyncio.gather(*[c.stream(s, session_frames[i], speed=a.speed, window=10**9, ack_timeout_s=120.0,
                                            start_delay_s=(a.frame_s + ramp) / a.speed * i / max(a.sessions, 1))
                                   for i, s in enumerate(sids)])
    wall = time.perf_counter() - wall0
    print("loadgen: streamed", flush=True)
    data_s = max(f[-1][0] - f[0][0] for f in session_frames) / a.speed
    ack = np.concatenate([st.ack_sched_ms for st in stats]) if stats else np.array([])
    est = np.concatenate([st.estimate_latency_sched_ms for st in stats]) if stats else np.array([])
    ack_sent = np.concatenate([st.ack_ms for st in stats]) if stats else np.array([])
    per = [{"wall_s": st.wall_s, "estimates": st.estimates, "est_p99_ms": _pct(st.estimate_latency_sched_ms, 99),
            "ack_p99_ms": _pct(st.ack_sched_ms, 99), "reconnects": st.reconnects} for st in stats]
    status = [await loop.run_in_executor(None, c.status, s) for s in sids]
    for s in sids:
        await loop.run_in_executor(None, c.close_session, s, "none")
    return {"sessions": a.sessions, "speed": a.speed, "frames_per_session": len(frames),
            "records_per_session": round(float(np.mean([sum(len(x[1]) for x in f) for f in session_frames])), 1),
            "offsets_s": offsets, "data_wall_s": data_s, "wall_s": wall,
            "ack_ms_p50": _pct(ack, 50), "ack_ms_p99": _pct(ack, 99),
            "ack_from_send_ms_p50": _pct(ack_sent, 50), "ack_from_send_ms_p99": _pct(ack_sent, 99), "est_ms_p50": _pct(est, 50),
            "est_ms_p99": _pct(est, 99), "worst_session_est_p99_ms": max((x["est_p99_ms"] or 0) for x in per),
            "estimates": int(sum(x["estimates"] for x in per)), "failed": sum(1 for s in status if s["failed"]),
            "per_session": per}


def _json_object(text: str) -> dict:
    """--overlay: a JSON object (argparse turns the ValueError into a one-line usage error, exit 2)."""
    try:
        v = json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"not JSON: {exc}") from None
    if not isinstance(v, dict):
        raise argparse.ArgumentTypeError(f"expected a JSON object, got {type(v).__name__}")
    return v


def _number(kind, low: float, strict: bool):
    """An argparse type: ``kind`` (int or float) above ``low`` (``strict``) or at least ``low``."""
    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not (v > low if strict else v >= low) or v != v:
            raise argparse.ArgumentTypeError(f"{text}: must be {'above' if strict else 'at least'} {low:g}")
        return v
    return parse


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", required=True)
    ap.add_argument("--token", default=None)
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--sessions", type=_number(int, 1, False), default=1)
    ap.add_argument("--speed", type=_number(float, 0.0, True), default=1.0)
    ap.add_argument("--seconds", type=_number(float, 0.0, True), default=20.0, help="sensor time replayed per session [s]")
    ap.add_argument("--frame-s", type=_number(float, 0.0, True), default=0.1)
    ap.add_argument("--estimator", default="fixed-lag")
    ap.add_argument("--estimates-hz", type=float, default=None,
                    help="the sessions' estimates_hz (default: the server's default; 0: every filtered estimate)")
    ap.add_argument("--overlay", default=None, type=_json_object,
                    help='the sessions\' config overlay, JSON (e.g. \'{"graph": {"fixed_lag_solver": "ordered"}}\')')
    ap.add_argument("--stagger", action="store_true",
                    help="each session replays a different stretch of the drive, and the sessions start over --ramp-s "
                         "(default: all replay the drive's start, starting together)")
    ap.add_argument("--ramp-s", type=_number(float, 0.0, False), default=5.0, help="with --stagger: the sessions' starts spread over this [s]")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    from fusion.client import ServiceError, run_async

    from fusion.errors import FusionError

    try:
        res = run_async(_run(a))
    except (FusionError, ServiceError, OSError) as exc:  # a bad dataset, auth, the server unreachable: one line, exit 1
        print(f"loadgen: {exc}", file=sys.stderr)
        return 1
    text = json.dumps(res, indent=1)
    if a.json:
        with open(a.json, "w") as f:
            f.write(text)
    else:
        print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
