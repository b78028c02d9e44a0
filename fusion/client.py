"""The Python client of ``fusion serve`` (``websockets`` for the stream, the standard library for HTTP).

    c = Client("ws://127.0.0.1:8765", token)
    sid = c.create_session("fixed-lag", setup=setup_json(prepared.setup()))
    stats = asyncio.run(c.stream(sid, frames_of(records), speed=1.0, on_message=print))
    c.close_session(sid); c.trajectory(sid, "smoothed")

:meth:`Client.stream` sends frames open-loop on their schedule (sensor time / speed), keeps every frame until
it is acknowledged, reconnects after a disconnect or a server restart and resends what was not acked (the
server drops duplicates by sequence number). ``fusion stream`` drives it over a dataset.
"""

from __future__ import annotations

import asyncio
import json
import math
import time
import urllib.error
import urllib.request
from dataclasses import dataclass, field

import msgpack
import numpy as np


def run_async(coro):
    """``asyncio.run`` on uvloop's event loop when it is installed (it is a dependency on Linux and macOS: a
    cheaper event loop lowers the client's share of the measured latencies), else on the standard one."""
    try:
        import uvloop
    except ImportError:
        return asyncio.run(coro)
    return uvloop.run(coro)


SPIN_S = 0.002
"""The last stretch before a scheduled send is waited by yielding to the loop, not by a timer: uvloop's
timers have a resolution of 1 ms (and the loop's clock is read once an iteration), which would make a frame
up to a millisecond or two late and count that in every latency measured from the schedule."""


async def _until(t: float) -> None:
    """Return at ``t`` (``time.perf_counter``) or just after it, other tasks running meanwhile."""
    wait = t - time.perf_counter()
    if wait > SPIN_S:
        await asyncio.sleep(wait - SPIN_S)
    while time.perf_counter() < t:
        await asyncio.sleep(0)


class ServiceError(RuntimeError):
    """A one-line reason (auth refused, session unknown, records left unacked, ...)."""


@dataclass
class StreamStats:
    session_id: str = ""
    sent: int = 0  # frames sent (first sends)
    resent: int = 0
    records_sent: int = 0
    acked: int = 0  # frames acknowledged
    estimates: int = 0
    smoothed: int = 0
    reconnects: int = 0
    errors: list = field(default_factory=list)
    ack_ms: list = field(default_factory=list)  # from the actual send of each frame to its ack
    ack_sched_ms: list = field(default_factory=list)  # from its scheduled send time (open loop)
    estimate_latency_ms: list = field(default_factory=list)  # from the actual send of the triggering frame
    estimate_latency_sched_ms: list = field(default_factory=list)  # from its scheduled send time
    health: list = field(default_factory=list)
    wall_s: float = 0.0

    def summary(self) -> dict:
        def pct(v, q):
            return float(np.percentile(v, q)) if len(v) else None

        return {"session_id": self.session_id, "sent": self.sent, "records_sent": self.records_sent,
                "resent": self.resent, "acked": self.acked, "estimates": self.estimates, "smoothed": self.smoothed,
                "reconnects": self.reconnects, "errors": len(self.errors),
                "ack_ms_p50": pct(self.ack_ms, 50), "ack_ms_p99": pct(self.ack_ms, 99),
                "estimate_latency_ms_p50": pct(self.estimate_latency_ms, 50),
                "estimate_latency_ms_p99": pct(self.estimate_latency_ms, 99),
                "health_changes": len(self.health), "wall_s": self.wall_s}


def frames_of(records, frame_s: float = 0.1, max_records: int = 500) -> list[tuple[float, list[dict]]]:
    """Records (time order) grouped in frames of ``frame_s`` sensor time: ``(t_due, [wire records])`` where
    ``t_due`` is the newest stamp in the frame (a live sensor sends it then)."""
    from fusion.service.records import encode

    out: list[tuple[float, list[dict]]] = []
    cur: list[dict] = []
    t_end = None
    t_last = None
    for r in records:
        t = float(r.stamp_s)
        if cur and (t >= t_end or len(cur) >= max_records):
            out.append((t_last, cur))
            cur = []
        if not cur:
            t_end = t + frame_s - 1e-9
        cur.append(encode(r))
        t_last = t
    if cur:
        out.append((t_last, cur))
    return out


def setup_json(setup) -> dict:
    """A :class:`fusion.estimation.session.setup.SensorSetup` as the ``setup`` of ``POST /v1/sessions``."""
    from fusion.core.frames import FRD_R_CAMOPT, rot_to_quat_wxyz

    d = setup.datum
    n = setup.imu_noise
    return {"name": setup.name, "imu_id": setup.imu_id,
            "imu_noise": None if n is None else {k: getattr(n, k) for k in (
                "accelerometer_noise_density", "accelerometer_random_walk", "gyroscope_noise_density",
                "gyroscope_random_walk")},
            "gnss_id": setup.gnss_id, "gnss_lever_arm_m": list(setup.gnss_lever_arm_m), "wheel_id": setup.wheel_id,
            "vo_position_id": setup.vo_position_id, "camera_id": setup.camera_id,
            "body_q_camera_wxyz": None if setup.camera_id is None or np.allclose(setup.body_R_cam, FRD_R_CAMOPT)
            else [float(x) for x in rot_to_quat_wxyz(setup.body_R_cam)],
            "orientation_id": setup.orientation_id,
            "orientation_heading_reference": "magnetic" if setup.orientation_magnetic else "true",
            "orientation_declination_deg": float(np.degrees(setup.declination_rad)),
            "body_velocity_id": setup.body_velocity_id,
            "datum": None if d is None else {"lat_deg": d.lat_deg, "lon_deg": d.lon_deg, "alt_m": d.alt_m}}


class Client:
    def __init__(self, url: str, token: str | None, timeout_s: float = 600.0) -> None:
        self.ws_url = url.rstrip("/")
        if self.ws_url.startswith("wss://"):
            self.http_url = "https://" + self.ws_url[6:]
        elif self.ws_url.startswith("ws://"):
            self.http_url = "http://" + self.ws_url[5:]
        else:
            raise ServiceError(f"--url {url}: expected ws://HOST:PORT or wss://HOST:PORT")
        self.token, self.timeout_s = token, timeout_s

    # ---------------------------------------------------------------------------------------------- HTTP
    def _headers(self) -> dict:
        return {"Authorization": f"Bearer {self.token}"} if self.token else {}

    def request(self, method: str, path: str, body: dict | None = None, raw: bool = False):
        data = None if body is None else json.dumps(body).encode()
        headers = self._headers() | ({"Content-Type": "application/json"} if data else {})
        req = urllib.request.Request(self.http_url + path, data=data, method=method, headers=headers)
        try:
            with urllib.request.urlopen(req, timeout=self.timeout_s) as resp:
                text = resp.read().decode()
        except urllib.error.HTTPError as exc:
            detail = exc.read().decode(errors="replace")
            try:
                detail = json.loads(detail).get("detail", detail)
            except ValueError:
                pass
            if exc.code == 401:
                raise ServiceError(f"{self.http_url}: authentication refused (401): check --token") from None
            raise ServiceError(f"{method} {path}: HTTP {exc.code}: {detail}") from None
        except (urllib.error.URLError, OSError) as exc:
            raise ServiceError(f"{self.http_url}: cannot connect: {getattr(exc, 'reason', exc)}") from None
        return text if raw else json.loads(text)

    def create_session(self, estimator: str = "fixed-lag", config: dict | None = None, setup: dict | None = None,
                       options: dict | None = None) -> str:
        """``options``: further fields of the create request (``estimates_hz``)."""
        return self.request("POST", "/v1/sessions", {"estimator": estimator, "config": config or {},
                                                      "setup": setup or {}, **(options or {})})["session_id"]

    def status(self, sid: str) -> dict:
        return self.request("GET", f"/v1/sessions/{sid}")

    def trajectory(self, sid: str, kind: str = "filtered", fmt: str = "tum") -> str:
        return self.request("GET", f"/v1/sessions/{sid}/trajectory?kind={kind}&format={fmt}", raw=True)

    def close_session(self, sid: str, final: str = "isam2") -> dict:
        return self.request("POST", f"/v1/sessions/{sid}/close", {"final": final})

    # -------------------------------------------------------------------------------------------- stream
    async def stream(self, sid: str, frames: list[tuple[float, list[dict]]], *, speed: float | None = 1.0,
                     on_message=None, window: int = 64, reconnect_timeout_s: float = 60.0,
                     ack_timeout_s: float = 60.0, encoding: str = "msgpack",
                     wait_estimates: bool = True, start_delay_s: float = 0.0) -> StreamStats:
        """Send ``frames`` (from :func:`frames_of`) paced at ``speed`` x sensor time (None: as fast as the
        server acks, at most ``window`` frames in flight); returns when every frame is acked (and, with
        ``wait_estimates``, estimated: the server says so in ``estimated`` messages)."""
        from websockets.asyncio.client import connect
        from websockets.exceptions import ConnectionClosed, InvalidStatus

        st = StreamStats(session_id=sid)
        n = len(frames)
        if n == 0:
            return st
        t0 = frames[0][0]
        wall0 = time.perf_counter() + start_delay_s
        sched = [wall0 + (f[0] - t0) / speed if speed else 0.0 for f in frames]
        sent_at = [math.nan] * n  # the first send of each frame (seq = index + 1)
        durable = 0
        acked_upto = 0
        estimated = 0
        next_i = 0
        last_ok = time.perf_counter()
        url = f"{self.ws_url}/v1/sessions/{sid}/stream" + ("?encoding=json" if encoding == "json" else "")
        done = asyncio.Event()

        def pack(i: int):
            msg = {"seq": i + 1, "records": frames[i][1]}
            return msgpack.packb(msg, use_bin_type=True) if encoding != "json" else json.dumps(msg)

        def on_ack(d: int) -> None:
            nonlocal durable, acked_upto
            now = time.perf_counter()
            durable = max(durable, d)
            while acked_upto < min(durable, n):
                if not math.isnan(sent_at[acked_upto]):
                    st.ack_ms.append((now - sent_at[acked_upto]) * 1e3)
                    if speed:
                        st.ack_sched_ms.append((now - sched[acked_upto]) * 1e3)
                acked_upto += 1
            st.acked = acked_upto
            check_done()

        def check_done() -> None:
            if acked_upto >= n and (not wait_estimates or estimated >= n):
                done.set()

        while not done.is_set():
            try:
                async with connect(url, additional_headers=self._headers(), max_size=1 << 24, compression=None,
                                   open_timeout=10, ping_interval=20, close_timeout=2) as ws:
                    hello = self._decode(await asyncio.wait_for(ws.recv(), 10))
                    if hello.get("type") != "hello":
                        raise ServiceError(f"unexpected first message {hello.get('type')!r}")
                    last_ok = time.perf_counter()
                    estimated = max(estimated, int(hello.get("estimated_seq", 0)))
                    on_ack(int(hello["durable_seq"]))
                    next_i = acked_upto  # resend everything not acknowledged

                    async def sender():
                        nonlocal next_i
                        while next_i < n:
                            if next_i - acked_upto >= window:
                                await asyncio.sleep(0.0005)
                                continue
                            await _until(sched[next_i])
                            i = next_i
                            await ws.send(pack(i))
                            if math.isnan(sent_at[i]):
                                sent_at[i] = time.perf_counter()
                                st.sent += 1
                                st.records_sent += len(frames[i][1])
                            else:
                                st.resent += 1
                            next_i = i + 1

                    async def receiver():
                        nonlocal estimated, last_ok
                        async for raw in ws:
                            msg = self._decode(raw)
                            typ = msg.get("type")
                            now = last_ok = time.perf_counter()  # the reconnect timeout runs from here
                            if "estimated_seq" in msg:  # an "estimated" message, or the last of a batch
                                estimated = max(estimated, int(msg["estimated_seq"]))
                                check_done()
                            if typ == "ack":
                                on_ack(int(msg["durable_seq"]))
                            elif typ in ("estimate", "smoothed"):
                                if typ == "estimate":
                                    st.estimates += 1
                                    i = int(msg["seq"]) - 1
                                    if 0 <= i < n and not math.isnan(sent_at[i]):
                                        st.estimate_latency_ms.append((now - sent_at[i]) * 1e3)
                                        if speed:
                                            st.estimate_latency_sched_ms.append((now - sched[i]) * 1e3)
                                else:
                                    st.smoothed += 1
                            elif typ == "health":
                                st.health.append(msg)
                            elif typ == "error":
                                st.errors.append(msg)
                            if on_message is not None:
                                on_message(msg)
                            if done.is_set():
                                return

                    tasks = [asyncio.create_task(sender()), asyncio.create_task(receiver())]
                    try:  # until every frame is acked, the connection ends, or acks stop coming
                        progress, seen = time.perf_counter(), (acked_upto, estimated)
                        while not done.is_set():
                            fin, _ = await asyncio.wait(tasks, timeout=1.0, return_when=asyncio.FIRST_COMPLETED)
                            if tasks[1] in fin or (tasks[0] in fin and tasks[0].exception() is not None):
                                break
                            if (acked_upto, estimated) != seen:
                                progress, seen = time.perf_counter(), (acked_upto, estimated)
                            elif next_i >= n and time.perf_counter() - progress > ack_timeout_s:
                                raise ServiceError(f"{n - acked_upto} frames unacknowledged after "
                                                   f"{ack_timeout_s:.0f} s")
                    finally:
                        for t in tasks:
                            t.cancel()
                        await asyncio.gather(*tasks, return_exceptions=True)
                    if done.is_set():
                        break
                    exc = tasks[1].exception() if tasks[1].done() and not tasks[1].cancelled() else None
                    if isinstance(exc, ConnectionClosed):
                        raise exc
                    raise ConnectionError("the connection ended")
            except ServiceError:
                raise
            except InvalidStatus as exc:
                raise ServiceError(f"{url}: refused with HTTP {exc.response.status_code}") from None
            except ConnectionClosed as exc:
                code = exc.rcvd.code if exc.rcvd is not None else None
                if code == 1008:
                    raise ServiceError(f"{url}: refused (1008): {exc.rcvd.reason}") from None
            except (OSError, ConnectionError, asyncio.TimeoutError):
                pass
            if done.is_set():
                break
            if time.perf_counter() - last_ok > reconnect_timeout_s:
                raise ServiceError(f"{url}: no connection for {reconnect_timeout_s:.0f} s; "
                                   f"{n - acked_upto} frames unacknowledged")
            st.reconnects += 1
            await asyncio.sleep(0.2)
        st.wall_s = time.perf_counter() - wall0
        return st

    @staticmethod
    def _decode(raw) -> dict:
        return msgpack.unpackb(raw, raw=False) if isinstance(raw, (bytes, bytearray)) else json.loads(raw)


def existing_vo(ds, cfg, vo_path=None) -> tuple:
    """The VO measurements ``fusion stream`` sends: from ``vo_path``, else the dataset's ``fusion vo`` output
    (:func:`fusion.tools.vo_run.find_vo_output`, the rule of ``fusion run``), else its own ``vo/`` folder (a
    session folder); never computed (the service takes no images)."""
    from fusion.tools.dataset import SensorKind
    from fusion.tools.pipeline import own_vo_dir

    if not cfg.sensors.vo.enabled:
        return ()
    cams = [s for s in ds.meta.sensors if s.kind == SensorKind.CAMERA]
    src = vo_path
    if src is None and cams and ds.root is not None:
        from fusion.tools.vo_run import find_vo_output

        src = find_vo_output(ds, cfg.vo)[0]
    if src is None and not cams:
        src = own_vo_dir(ds)
    if src is None:
        return ()
    from fusion.tools.vo_run import read_vo_measurements

    return tuple(read_vo_measurements(src, cams[0].id if cams else "cam0"))


def stream_dataset(dataset, url: str, token: str | None, out, *, speed: float | None = 1.0,
                   estimator: str = "fixed-lag", final: str = "isam2", config: dict | None = None,
                   reconnect_timeout_s: float = 60.0, frame_s: float = 0.1, on_message=None, vo_path=None,
                   estimates_hz: float = 10.0) -> dict:
    """``fusion stream``: replay ``dataset`` (and its VO measurements: :func:`existing_vo`) as live sensors,
    then close the session and write ``filtered.tum``, ``trajectory.tum`` (the final smoothing) and
    ``stream.json`` into ``out``."""
    from pathlib import Path

    from fusion.config import Config
    from fusion.estimation.inputs import Ablation
    from fusion.fileio.atomic import write_text_atomic
    from fusion.tools.dataset import read_dataset
    from fusion.tools.pipeline import Prepared, dataset_datum

    cfg = Config.model_validate(config or {})
    ds = read_dataset(dataset, cfg.validation)
    p = Prepared(cfg, ds, existing_vo(ds, cfg, vo_path), None, Ablation(), dataset_datum(ds, cfg))
    setup = p.setup()
    frames = frames_of((r for r in p.records() if type(r).__name__ != "CameraFrame"), frame_s)  # (no images)
    c = Client(url, token)
    sid = c.create_session(estimator, config, setup_json(setup), {"estimates_hz": estimates_hz})
    stats = run_async(c.stream(sid, frames, speed=speed, reconnect_timeout_s=reconnect_timeout_s,
                               on_message=on_message))
    closed = c.close_session(sid, final)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "filtered.tum", c.trajectory(sid, "filtered"))
    try:
        write_text_atomic(out / "trajectory.tum", c.trajectory(sid, "smoothed"))
    except ServiceError as exc:
        closed.setdefault("notes", []).append(str(exc))
    summary = stats.summary() | {"frames": len(frames), "close_notes": closed.get("notes", [])}
    write_text_atomic(out / "stream.json", json.dumps(summary, indent=2) + "\n")
    return summary

