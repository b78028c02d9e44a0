"""fusion serve over loopback, against a real server process on a free port: auth, equality with the offline
run of the session's log, kill -9 and restart (zero acknowledged records lost, same result), bad clients.

The data is the first 30 s of the real KITTI 00 drive (gtsam wheel IMU 100 Hz + GPS 1 Hz, data/ ground truth).
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import msgpack
import numpy as np
import pytest

from tests.conftest import ROOT

TOKEN_A = "token-a-0123456789abcdef"
TOKEN_B = "token-b-0123456789abcdef"


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    """30 s of KITTI 00 as a dataset folder."""
    from fusion.core.measurements import Recording
    from fusion.tools.dataset import Dataset, write_dataset
    from fusion.tools.readers import kitti_gtsam

    ds = kitti_gtsam.convert("default", ROOT / "data" / "kitti00_groundtruth")
    t0 = float(ds.recording.first("imu").stamp_s[1])
    streams = {k: s.between(t0, t0 + 30.0) for k, s in ds.recording.streams.items()}
    out = tmp_path_factory.mktemp("clip") / "kitti00-30s"
    gt = ds.recording.ground_truth
    gt = gt.between(t0, t0 + 30.0) if gt is not None else None
    write_dataset(Dataset(ds.meta.model_copy(update={"name": "kitti00-30s"}), Recording(streams, gt)), out)
    return out


@pytest.fixture(scope="module")
def reference(clip, tmp_path_factory):
    """The uninterrupted offline run of the clip (fixed-lag), as fusion run writes it."""
    from fusion.tools.pipeline import run_dataset

    out = tmp_path_factory.mktemp("ref") / "run"
    run_dataset(clip, "fixed-lag").write(out)
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    def __init__(self, data_dir: Path, *extra: str, tokens: str = f"{TOKEN_A},{TOKEN_B}") -> None:
        self.data_dir, self.extra, self.tokens = data_dir, extra, tokens
        self.port = _free_port()
        self.proc = None
        self.start()

    def start(self) -> None:
        env = os.environ | {"FUSION_TOKENS": self.tokens}
        self.proc = subprocess.Popen([sys.executable, "-m", "fusion.cli", "serve", "--data-dir", str(self.data_dir),
                                      "--port", str(self.port), *self.extra], env=env, cwd=ROOT,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{self.port}/healthz", timeout=1) as r:
                    if r.status == 200:
                        return
            except OSError:
                time.sleep(0.1)
            assert self.proc.poll() is None, self.proc.stdout.read().decode()
        raise AssertionError("server did not start")

    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    def kill9(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    # (sessions share estimator processes here, 4 a process; the other servers of this file run one each)
    s = Server(tmp_path_factory.mktemp("srv") / "srv", "--max-outbox", "200", "--stall-close", "2",
               "--sessions-per-process", "4")
    yield s
    s.stop()


def _http(url: str, token: str | None, method: str = "GET", body: dict | None = None):
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    data = json.dumps(body).encode() if body is not None else None
    if data:
        headers["Content-Type"] = "application/json"
    req = urllib.request.Request(url, data=data, method=method, headers=headers)
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            return r.status, r.read().decode()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read().decode()


async def _ws_close_code(url: str, token: str | None) -> int:
    from websockets.asyncio.client import connect
    from websockets.exceptions import ConnectionClosed

    headers = {"Authorization": f"Bearer {token}"} if token else {}
    async with connect(url, additional_headers=headers) as ws:
        try:
            while True:
                await asyncio.wait_for(ws.recv(), 5)
        except ConnectionClosed as exc:
            return exc.rcvd.code


def _handshake(sid: str) -> bytes:
    return (f"GET /v1/sessions/{sid}/stream HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
            f"Authorization: Bearer {TOKEN_A}\r\n\r\n").encode()


def _ws_frame(payload: bytes) -> bytes:
    """A masked binary WebSocket frame (RFC 6455; the all-zero mask leaves the payload as it is)."""
    n = len(payload)
    head = bytes([0x82]) + (bytes([0x80 | n]) if n < 126 else bytes([0xFE]) + n.to_bytes(2, "big"))
    return head + b"\0\0\0\0" + payload


def _every(t: np.ndarray, period_s: float) -> np.ndarray:
    """The estimate times a session with ``estimates_hz = 1 / period_s`` sends: the first at or after each
    step of ``period_s`` from the previous one sent."""
    out, nxt = [], -np.inf
    for x in t:
        if x >= nxt:
            out.append(x)
            nxt = x + period_s - 1e-6
    return np.array(out)


def _imu(t: float) -> dict:
    return {"type": "imu", "stamp_s": t, "accel_mps2": [0.0, 0.0, -9.81], "gyro_radps": [0.0, 0.0, 0.0]}


# ------------------------------------------------------------------------------------------------- auth
def test_auth_refuses_missing_wrong_and_foreign_tokens(server, tmp_path):
    base = f"http://127.0.0.1:{server.port}"
    assert _http(f"{base}/v1/sessions", None, "POST", {})[0] == 401
    assert _http(f"{base}/v1/sessions", "wrong-token-0123456789", "POST", {})[0] == 401
    assert _http(f"{base}/metrics", None)[0] == 401
    code, body = _http(f"{base}/healthz", None)
    assert code == 200 and json.loads(body) == {"ok": True}  # reveals nothing
    code, body = _http(f"{base}/v1/sessions", TOKEN_A, "POST", {"estimator": "fixed-lag"})
    assert code == 200
    sid = json.loads(body)["session_id"]
    assert _http(f"{base}/v1/sessions/{sid}", TOKEN_A)[0] == 200
    assert _http(f"{base}/v1/sessions/{sid}", TOKEN_B)[0] == 404  # another token's session is invisible
    assert _http(f"{base}/v1/sessions/{sid}/close", TOKEN_B, "POST", {})[0] == 404
    ws = f"{server.url}/v1/sessions/{sid}/stream"
    assert asyncio.run(_ws_close_code(ws, None)) == 1008
    assert asyncio.run(_ws_close_code(ws, "wrong-token-0123456789")) == 1008
    assert asyncio.run(_ws_close_code(ws, TOKEN_B)) == 1008
    # fusion stream exits non-zero with a one-line reason on an auth failure
    r = subprocess.run([sys.executable, "-m", "fusion.cli", "stream", str(tmp_path), "--url", server.url,
                        "--token", "wrong-token-0123456789", "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode != 0
    # (the dataset folder is empty: the error is about it or about auth, never a traceback)
    assert "Traceback" not in r.stderr and r.stderr.strip().count("\n") == 0, r.stderr
    # a non-loopback host without tokens is refused
    r = subprocess.run([sys.executable, "-m", "fusion.cli", "serve", "--data-dir", str(tmp_path / "x"),
                        "--host", "0.0.0.0", "--port", str(_free_port())], capture_output=True, text=True, cwd=ROOT,
                       env={k: v for k, v in os.environ.items() if k != "FUSION_TOKENS"}, timeout=60)
    assert r.returncode == 1 and "refusing to serve without tokens" in r.stderr


def test_stream_auth_failure_is_one_line(server, clip, tmp_path):
    r = subprocess.run([sys.executable, "-m", "fusion.cli", "stream", str(clip), "--url", server.url,
                        "--token", "wrong-token-0123456789", "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert r.returncode == 1 and "authentication refused" in r.stderr and "Traceback" not in r.stderr


def test_stream_logs_the_estimates_live_to_rerun(server, clip, tmp_path):
    """`fusion stream --rerun FILE` (what --rerun-spawn shows in a viewer): each estimate message as it comes,
    one every 0.1 s of data (the filtered.tum the server returns has every estimate), then the paths."""
    from fusion.tools.rerun_log import count_rows, live_filter

    out = tmp_path / "o"
    r = subprocess.run([sys.executable, "-m", "fusion.cli", "stream", str(clip), "--url", server.url, "--token", TOKEN_A,
                        "--speed", "max", "--final", "none", "--out", str(out), "--rerun", str(out / "live.rrd")],
                       capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr
    rows = count_rows(out / "live.rrd")
    keep = live_filter()
    t = np.loadtxt(out / "filtered.tum")[:, 0]
    expected = sum(keep(x) for x in t)
    if json.loads((out / "stream.json").read_text())["reconnects"]:  # (a client that did not read for a second on
        assert 0 < rows["/world/fixed-lag/live"] <= expected       # a busy machine, closed with 1013: estimates
    else:                                                           # made while it reconnects are not sent)
        assert rows["/world/fixed-lag/live"] == expected and expected > 100
    assert rows["/world/fixed-lag-filtered/position"] == len(t) and rows["/world/ground_truth/position"] > 100


# --------------------------------------------------------------------------------------------- equality
def test_streamed_filtered_equals_offline_run_of_its_log(server, clip, reference, tmp_path):
    from fusion.client import stream_dataset
    from fusion.tools.pipeline import run_dataset

    live = []
    summary = stream_dataset(clip, server.url, TOKEN_A, tmp_path / "out", speed=None,
                             on_message=lambda m: live.append(m) if m["type"] == "estimate" else None)
    assert summary["acked"] == summary["frames"] and summary["errors"] == 0
    if summary["reconnects"]:  # only a backpressure close (a client not reading for a second on a busy machine)
        metrics = _http(f"http://127.0.0.1:{server.port}/metrics", TOKEN_A)[1]
        closed = [ln for ln in metrics.splitlines() if ln.startswith("fusion_closed_overload_total ")]
        assert closed and float(closed[0].split()[1]) >= summary["reconnects"], closed
    folder = server.data_dir / "sessions" / summary["session_id"]
    offline = run_dataset(folder, "fixed-lag")  # fusion run DATA_DIR/sessions/ID --estimator fixed-lag
    off = offline.trajectories["filtered"]
    # every estimate message the client received (10 per second of sensor time, the default estimates_hz)
    # equals the offline filtered estimate at its time
    t = np.array([m["t"] for m in live])
    assert len(live) == summary["estimates"] and np.all(np.diff(t) >= 0.1 - 1e-6)
    if not summary["reconnects"]:  # (estimates made while a reconnect is pending are not sent)
        np.testing.assert_array_equal(t, _every(off.t, 0.1))
    i = np.searchsorted(off.t, t)
    np.testing.assert_array_equal(off.t[i], t)
    np.testing.assert_allclose(np.array([m["p_ned"] for m in live]), off.p_ned[i], rtol=0, atol=1e-9)
    # filtered.tum from the server equals the offline run's, byte for byte, and the uninterrupted run's
    streamed = (tmp_path / "out" / "filtered.tum").read_text()
    offline.write(tmp_path / "offline")
    assert streamed == (tmp_path / "offline" / "filtered.tum").read_text()
    assert streamed == (reference / "filtered.tum").read_text()
    # the smoothed trajectory from close is the final isam2 over the log, close to the truth-free reference
    smoothed = np.loadtxt(tmp_path / "out" / "trajectory.tum")
    assert len(smoothed) > 0.9 * len(off.t)
    js = json.loads((tmp_path / "out" / "stream.json").read_text())
    for k in ("session_id", "sent", "acked", "estimates", "reconnects", "ack_ms_p50", "ack_ms_p99",
              "estimate_latency_ms_p50", "estimate_latency_ms_p99"):
        assert k in js
    code, text = _http(f"http://127.0.0.1:{server.port}/metrics", TOKEN_A)
    assert code == 200 and "fusion_fsyncs_total" in text and "fusion_ack_seconds_bucket" in text


def test_streamed_session_with_vo_orientation_and_odometry_equals_offline_run_of_its_log(server, tmp_path):
    """A simulated drive with AHRS orientation, odometry body velocity and relative VO (ideal measurements from
    the ground truth with a covariance), streamed at 10 estimates/s: the session folder holds vo/ and the two
    streams, and fusion run of it gives the streamed filtered output byte for byte."""
    from dataclasses import replace

    from fusion.client import stream_dataset
    from fusion.sim.config import load_scenario
    from fusion.sim.simulate import simulate
    from fusion.sim.vo import synthetic_vo
    from fusion.tools.dataset import write_dataset
    from fusion.tools.pipeline import run_dataset
    from fusion.tools.vo_run import measurements_table

    ds, _ = simulate(load_scenario("urban-loop", {"duration_s": 12.0, "ahrs": {"enabled": True},
                                                  "odometry": {"enabled": True}}), 5)
    root = write_dataset(ds, tmp_path / "sim")
    cov = tuple(np.diag([np.radians(0.2) ** 2] * 3 + [0.03**2] * 3).ravel())
    vo = [replace(m, covariance=cov) for m in synthetic_vo(ds.recording.ground_truth, 10.0, 0.1, 2.0,
                                                           np.random.default_rng(0))]
    (tmp_path / "vo").mkdir()
    (tmp_path / "vo" / "vo_measurements.csv").write_text(measurements_table(vo))
    live = []
    summary = stream_dataset(root, server.url, TOKEN_A, tmp_path / "out", speed=None, vo_path=tmp_path / "vo",
                             final="none", on_message=lambda m: live.append(m) if m["type"] == "estimate" else None)
    assert summary["acked"] == summary["frames"] and summary["errors"] == 0
    folder = server.data_dir / "sessions" / summary["session_id"]
    assert {"orientation.csv", "body_velocity.csv"} <= {p.name for p in folder.iterdir()}
    assert len((folder / "vo" / "vo_measurements.csv").read_text().splitlines()) == len(vo) + 1
    offline = run_dataset(folder, "fixed-lag")  # finds DIR/vo by itself
    assert offline.info["vo_measurements"] == len(vo)
    off = offline.trajectories["filtered"]
    offline.write(tmp_path / "offline")
    assert (tmp_path / "out" / "filtered.tum").read_text() == (tmp_path / "offline" / "filtered.tum").read_text()
    # 10 estimate messages per second of sensor time, each equal to the offline estimate at its time
    t = np.array([m["t"] for m in live])
    assert summary["reconnects"] or np.array_equal(t, _every(off.t, 0.1))
    i = np.searchsorted(off.t, t)
    np.testing.assert_array_equal(off.t[i], t)
    np.testing.assert_allclose(np.array([m["p_ned"] for m in live]), off.p_ned[i], rtol=0, atol=1e-9)
    # the VO was used: the same drive without it ends elsewhere
    no_vo = run_dataset(folder, "fixed-lag", vo=())
    assert np.abs(no_vo.trajectories["filtered"].p_ned[-1] - off.p_ned[-1]).max() > 1e-6


def test_bad_records_of_the_new_types_name_the_field():
    from fusion.config import ValidationConfig
    from fusion.service.records import RecordError, decode

    sensors = {"imu": "imu0", "camera": "cam0", "orientation": "ahrs0", "body_velocity": "odom0"}
    lim = ValidationConfig()
    vo = {"type": "vo", "stamp_from_s": 1.0, "stamp_s": 1.1, "c0_q_c1": [1, 0, 0, 0], "c0_t_c1": [0, 0, 1]}
    bad = [({**vo, "c0_q_c1": [1, 0, 0]}, "c0_q_c1"), ({**vo, "c0_q_c1": [0.5, 0, 0, 0]}, "c0_q_c1"),
           ({**vo, "stamp_from_s": 1.2}, "stamp_from_s"), ({**vo, "covariance": [1.0] * 35}, "covariance"),
           ({**vo, "status": "great"}, "status"), ({**vo, "inlier_ratio": 2.0}, "inlier_ratio"),
           ({**vo, "camera_id": "cam9"}, "camera_id"), ({"type": "vo_start"}, "stamp_s"),
           ({"type": "orientation", "stamp_s": 1.0, "ned_q_body": [1, 1, 0, 0]}, "ned_q_body"),
           ({"type": "orientation", "stamp_s": 1.0, "ned_q_body": [1, 0, 0, 0], "sigma_rpy_rad": [0, 0, -1]},
            "sigma_rpy_rad"),
           ({"type": "body_velocity", "stamp_s": 1.0, "body_v_mps": [1, "x", 0]}, "body_v_mps"),
           ({"type": "body_velocity", "stamp_s": 1.0, "body_v_mps": [1, 0, 0], "sensor_id": "odom7"}, "sensor_id")]
    for rec, field in bad:
        with pytest.raises(RecordError) as e:
            decode(rec, lim, sensors)
        assert e.value.field == field, (rec, str(e.value))
    with pytest.raises(RecordError, match="no orientation sensor"):
        decode({"type": "orientation", "stamp_s": 1.0, "ned_q_body": [1, 0, 0, 0]}, lim, {"imu": "imu0"})
    # a good one: the covariance is what vo_measurements.csv keeps (isotropic rotation and direction sigmas)
    m = decode({**vo, "covariance": list(np.diag([1e-4] * 3 + [4e-4] * 3).ravel())}, lim, sensors)
    assert np.allclose(np.diag(np.reshape(m.covariance, (6, 6))), [1e-4] * 3 + [4e-4] * 3, rtol=1e-8)


# ----------------------------------------------------------------------------------------------- kill -9
@pytest.mark.parametrize("trial", [0, 1])
def test_kill9_mid_stream_loses_no_acked_record(clip, reference, tmp_path, trial):
    from fusion.client import Client, frames_of, setup_json
    from fusion.config import Config
    from fusion.service import log as slog
    from fusion.tools.dataset import read_dataset
    from fusion.tools.pipeline import Prepared, dataset_datum

    srv = Server(tmp_path / "srv")
    try:
        ds = read_dataset(clip)
        p = Prepared(Config(), ds, (), None, datum=dataset_datum(ds, Config()))
        frames = frames_of(p.records())
        c = Client(srv.url, TOKEN_A)
        sid = c.create_session("fixed-lag", {}, setup_json(p.setup()))
        acked_before_kill = []
        killed = threading.Event()

        def on_message(m):
            if m["type"] == "ack" and not killed.is_set():
                acked_before_kill.append(m["durable_seq"])

        def killer():
            time.sleep(0.8 + 0.6 * trial)
            killed.set()
            srv.kill9()
            srv.start()  # same port, same data dir: recovery

        th = threading.Thread(target=killer)
        th.start()
        stats = asyncio.run(c.stream(sid, frames, speed=12.0, on_message=on_message, reconnect_timeout_s=60))
        th.join()
        assert stats.reconnects >= 1 and stats.acked == len(frames)
        acked = max(acked_before_kill)
        assert 0 < acked < len(frames)  # killed mid-stream
        # the log holds every frame once: nothing acknowledged was lost, no duplicate was logged
        entries = slog.read_log(srv.data_dir / "sessions" / sid / "log.bin").entries
        seqs = [e["seq"] for e in entries if e["k"] == "f"]
        assert seqs == list(range(1, len(frames) + 1))
        c.close_session(sid, "none")
        assert c.trajectory(sid, "filtered") == (reference / "filtered.tum").read_text()
    finally:
        srv.stop()


def test_torn_tail_is_cut_on_recovery(tmp_path):
    from fusion.core.measurements import ImuSample
    from fusion.service import log as slog

    path = tmp_path / "log.bin"
    lg = slog.Log(path, power=True)
    lg.append([slog.entry({"k": "f", "seq": i, "r": [slog.pack_record(ImuSample(i * 0.01, (0, 0, -9.8), (0, 0, 0)))]})
               for i in (1, 2, 3)])
    lg.close()
    good = path.stat().st_size
    with open(path, "ab") as f:  # a torn entry: a header promising more than was written
        f.write(slog.entry({"k": "f", "seq": 4, "r": []})[:-3])
    rec = slog.read_log(path, repair=True)
    assert [e["seq"] for e in rec.entries] == [1, 2, 3] and rec.reason == "torn entry"
    assert path.stat().st_size == good
    data = bytearray(path.read_bytes())  # a flipped byte in the last entry: the CRC catches it
    data[-2] ^= 0xFF
    path.write_bytes(bytes(data))
    rec = slog.read_log(path, repair=True)
    assert [e["seq"] for e in rec.entries] == [1, 2] and rec.reason == "CRC mismatch"


# ------------------------------------------------------------------------------------------- bad clients
def test_bad_clients_do_not_disturb_the_server(server, clip, tmp_path):
    from websockets.asyncio.client import connect
    from websockets.exceptions import ConnectionClosed

    from fusion.client import Client, frames_of, setup_json
    from fusion.config import Config
    from fusion.tools.dataset import read_dataset
    from fusion.tools.pipeline import Prepared, dataset_datum

    c = Client(server.url, TOKEN_A)
    hdr = {"Authorization": f"Bearer {TOKEN_A}"}

    async def garbage_then_good(sid):
        out = []
        async with connect(f"{server.url}/v1/sessions/{sid}/stream", additional_headers=hdr) as ws:
            assert msgpack.unpackb(await ws.recv())["type"] == "hello"
            await ws.send(b"\xc1\xff\x00 not msgpack")
            await ws.send("{not json")
            await ws.send(msgpack.packb({"seq": "x", "records": []}))
            bad = _imu(1.0) | {"accel_mps2": [0.0, "a", 1.0]}
            await ws.send(msgpack.packb({"seq": 1, "records": [_imu(0.99), bad, _imu(1.01)]}))
            while True:
                m = msgpack.unpackb(await asyncio.wait_for(ws.recv(), 10))
                out.append(m)
                if m["type"] == "ack" and m["durable_seq"] >= 1:
                    return out

    sid = c.create_session("fixed-lag")
    msgs = asyncio.run(garbage_then_good(sid))
    errs = [m for m in msgs if m["type"] == "error"]
    assert len(errs) == 4
    rec_err = [m for m in errs if m["record"] is not None]
    assert rec_err[0]["record"] == 1 and rec_err[0]["field"] == "accel_mps2" and rec_err[0]["seq"] == 1
    assert c.status(sid)["records"] == 2  # the two good records of the frame went on

    async def oversized(sid):
        async with connect(f"{server.url}/v1/sessions/{sid}/stream", additional_headers=hdr, max_size=None) as ws:
            await ws.recv()
            try:  # (the server may close with 1009 while the client still writes: the send raises then)
                await ws.send(b"\x00" * (2 << 20))
                while True:
                    await asyncio.wait_for(ws.recv(), 10)
            except ConnectionClosed as exc:
                return exc.rcvd.code if exc.rcvd else None

    assert asyncio.run(oversized(sid)) == 1009

    # a client that disconnects mid-frame: a WebSocket frame header promising 1000 bytes, 10 sent, then gone
    s = socket.create_connection(("127.0.0.1", server.port))
    s.sendall(_handshake(sid))
    assert b"101" in s.recv(4096).split(b"\r\n")[0]
    s.sendall(bytes([0x82, 0xFE, 0x03, 0xE8]) + b"\x01\x02\x03\x04" + b"x" * 10)
    s.close()

    # a client that never reads: many frames with a refused record each (an error message each), no reading
    sid2 = c.create_session("fixed-lag")

    def never_reads():
        """A raw client: WebSocket handshake, then masked frames sent and nothing ever read."""
        sock = socket.socket()
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        sock.connect(("127.0.0.1", server.port))
        sock.sendall(_handshake(sid2))
        sock.settimeout(5)
        assert b" 101 " in sock.recv(200)  # the handshake's answer; nothing is read after it
        try:
            for i in range(1, 200001):
                payload = msgpack.packb({"seq": i, "records": [{"type": "imu", "stamp_s": 1.0}] * 20})
                sock.sendall(_ws_frame(payload))
                if i % 1000 == 0 and c.status(sid2)["last_close_code"] == 1013:
                    return i
        except OSError:  # the server stopped reading us (a full queue, then the 1013 close)
            return -1
        finally:
            sock.close()
        return None

    # meanwhile another session streams normally and completes
    ds = read_dataset(clip)
    p = Prepared(Config(), ds, (), None, datum=dataset_datum(ds, Config()))
    frames = frames_of(p.records())[:100]
    sid3 = c.create_session("fixed-lag", {}, setup_json(p.setup()))
    result = {}
    th = threading.Thread(target=lambda: result.update(stats=asyncio.run(c.stream(sid3, frames, speed=None))))
    th.start()
    assert never_reads() is not None
    th.join(60)
    assert result["stats"].acked == len(frames)
    deadline = time.monotonic() + 20
    while c.status(sid2)["connected"] and time.monotonic() < deadline:
        time.sleep(0.2)
    st2 = c.status(sid2)
    assert not st2["connected"] and st2["last_close_code"] == 1013
    # the server is alive and every session still answers
    assert _http(f"http://127.0.0.1:{server.port}/healthz", None)[0] == 200
    assert c.status(sid)["state"] == "open" and c.status(sid3)["records"] == sum(len(f[1]) for f in frames)
    code, text = _http(f"http://127.0.0.1:{server.port}/metrics", TOKEN_A)
    assert 'fusion_frames_total{outcome="garbage"} 2.0' in text


def test_a_dead_estimator_process_loses_nothing_and_fails_only_the_session_that_dies_alone(clip, tmp_path):
    """Three sessions share an estimator process (--sessions-per-process): killing it mid-stream replays each
    from its log into a process of its own (the idle one when it is next asked), and the filtered output equals
    that of the uninterrupted one (zero acknowledged records lost, nothing estimated twice); killing one of
    those processes then fails that session alone, LOST, while its frames are still logged and acknowledged."""
    from fusion.client import frames_of
    from fusion.config import Config
    from fusion.tools.dataset import read_dataset
    from fusion.tools.pipeline import Prepared, dataset_datum

    ds = read_dataset(clip)
    p = Prepared(Config(), ds, (), None, datum=dataset_datum(ds, Config()))
    frames = frames_of(p.records())[:150]
    server = Server(tmp_path / "srv", "--sessions-per-process", "3")
    try:
        _dead_estimator_process(server, frames, p.setup())
    finally:
        server.stop()


def _dead_estimator_process(server, frames, setup) -> None:
    from fusion.client import Client, setup_json

    c = Client(server.url, TOKEN_A)
    p_setup = setup_json(setup)
    ref = c.create_session("fixed-lag", {}, p_setup)
    assert asyncio.run(c.stream(ref, frames, speed=None)).acked == len(frames)
    a = c.create_session("fixed-lag", {}, p_setup)
    b = c.create_session("fixed-lag", {}, p_setup)
    live = c.trajectory(ref, "filtered")
    shared = c.status(a)["worker_pid"]
    assert c.status(b)["worker_pid"] == c.status(ref)["worker_pid"] == shared  # one process hosts all three
    for sid in (a, b):
        asyncio.run(c.stream(sid, frames[:60], speed=None))
    os.kill(shared, signal.SIGKILL)  # as a crash inside GTSAM would
    for sid in (a, b):
        st = asyncio.run(c.stream(sid, frames[:110], speed=None))
        assert st.acked == 110 and st.estimates > 0  # the frames after the kill were estimated
    pa, pb = c.status(a)["worker_pid"], c.status(b)["worker_pid"]
    assert len({shared, pa, pb}) == 3  # each replayed into a process of its own
    os.kill(pa, signal.SIGKILL)  # a's own process: a fails, b goes on
    sa = asyncio.run(c.stream(a, frames, speed=None))
    sb = asyncio.run(c.stream(b, frames, speed=None))
    assert sa.acked == sb.acked == len(frames)  # still durable and acknowledged
    assert c.status(a)["failed"] and not c.status(b)["failed"]
    assert sb.estimates > 0 and sa.estimates == 0
    assert any(h.get("state") == "LOST" for h in sa.health)
    # bit for bit: nothing lost or repeated, mid-stream (b) or idle (ref)
    assert c.trajectory(b, "filtered") == c.trajectory(ref, "filtered") == live
    code, text = _http(f"http://127.0.0.1:{server.port}/metrics", TOKEN_A)
    assert "fusion_session_replays_total 3.0" in text


def test_reset_and_set_pose_are_logged_in_order(server, clip):
    from fusion.client import Client, frames_of, setup_json
    from fusion.config import Config
    from fusion.service import log as slog
    from fusion.tools.dataset import read_dataset
    from fusion.tools.pipeline import Prepared, dataset_datum

    ds = read_dataset(clip)
    p = Prepared(Config(), ds, (), None, datum=dataset_datum(ds, Config()))
    frames = frames_of(p.records())
    c = Client(server.url, TOKEN_A)
    sid = c.create_session("fixed-lag", {}, setup_json(p.setup()))
    base = f"/v1/sessions/{sid}"
    # seq numbers continue across the calls: the stream resumes after what is durable
    asyncio.run(c.stream(sid, frames[:100], speed=None))
    assert c.request("POST", f"{base}/reset", {})["segment"] == 1
    asyncio.run(c.stream(sid, frames[:200], speed=None))
    t_pose = frames[199][0]
    r = c.request("POST", f"{base}/set_pose", {"p_ned": [0.0, 0.0, 0.0], "q_wxyz": [1.0, 0.0, 0.0, 0.0]})
    assert r["segment"] == 2
    asyncio.run(c.stream(sid, frames[:260], speed=None))
    st = c.status(sid)
    assert st["segment"] == 2 and st["durable_seq"] == 260 and not st["failed"]
    filtered = np.loadtxt(c.trajectory(sid, "filtered").splitlines())
    assert len(filtered) > 0 and filtered[0, 0] > t_pose - 1e-6  # the new segment started at the given pose
    kinds = [e["k"] for e in slog.read_log(server.data_dir / "sessions" / sid / "log.bin").entries]
    assert kinds == ["f"] * 100 + ["reset"] + ["f"] * 100 + ["set_pose"] + ["f"] * 60
    c.close_session(sid, "none")
    imu = np.loadtxt(server.data_dir / "sessions" / sid / "imu.csv", delimiter=",", skiprows=1)
    assert len(imu) == sum(1 for f in frames[200:260] for r in f[1] if r["type"] == "imu")  # the last segment


def test_a_close_that_cannot_be_sent_still_ends_the_reader():
    """A client that reads nothing and sends nothing: the server's close cannot be sent (its send waits for
    the socket to drain), so the connection's reader, waiting in receive, is ended by Connection.close (the
    reader task cancelled and taking that as the end), not left waiting for a frame that never comes."""
    import types

    from fusion.config import Config
    from fusion.service.app import Limits, Metrics, _stream

    class StuckSocket:  # the Starlette WebSocket's surface _stream uses, on a peer that never reads
        query_params: dict = {}

        async def receive(self):
            await asyncio.Event().wait()

        async def send_bytes(self, data):
            await asyncio.Event().wait()

        async def close(self, code, reason):
            await asyncio.Event().wait()

    async def main():
        srv = types.SimpleNamespace(cfg=types.SimpleNamespace(limits=Limits()), metrics=Metrics())
        space = asyncio.Event()
        space.set()
        s = types.SimpleNamespace(conn=None, id="s", durable_seq=0, estimated_seq=0, last_seq=0, space=space,
                                  meta={"setup": {}, "config_json": Config().model_dump_json()}, last_activity=0.0)
        reader = asyncio.create_task(_stream(srv, s, StuckSocket()))
        for _ in range(100):
            await asyncio.sleep(0.01)
            if s.conn is not None and s.conn.reader is not None:
                break
        conn = s.conn
        t0 = time.monotonic()
        await conn.close(1013, "client is not reading; reconnect")
        await asyncio.wait_for(reader, 5.0)  # ends, and without an exception
        assert not reader.cancelled() and reader.exception() is None
        assert conn.interrupted and time.monotonic() - t0 < 4.0
        assert s.conn is None and s.meta["last_close_code"] == 1013 and conn.sender.done()

    asyncio.run(main())


def test_a_full_queue_closes_only_when_nothing_is_estimated():
    """Backpressure: with the session's queue full the socket is not read. A client faster than its
    estimator waits as long as frames are being estimated (``_space_or_progress`` is True once space comes,
    however long that takes); a queue full with nothing estimated for the stall time is refused (False)."""
    import types

    from fusion.service.app import _space_or_progress

    async def main():
        s = types.SimpleNamespace(space=asyncio.Event(), estimated_seq=0)

        async def slow_estimator():  # a frame estimated every 0.1 s; space after 2 s (four stall times)
            for _ in range(20):
                await asyncio.sleep(0.1)
                s.estimated_seq += 1
            s.space.set()

        task = asyncio.create_task(slow_estimator())
        t0 = time.monotonic()
        assert await _space_or_progress(s, 0.5) and s.space.is_set() and time.monotonic() - t0 >= 1.9
        await task
        stuck = types.SimpleNamespace(space=asyncio.Event(), estimated_seq=7)
        t0 = time.monotonic()
        assert not await _space_or_progress(stuck, 0.5)
        assert 0.5 <= time.monotonic() - t0 < 5.0

    asyncio.run(main())


def test_loadgen_stagger_spreads_the_sessions_over_the_drive():
    from fusion.service.loadgen import replay_offsets

    assert replay_offsets(60.0, 20.0, 4, False) == [0.0] * 4
    assert replay_offsets(60.0, 20.0, 4, True) == [0.0, 10.0, 20.0, 30.0]  # each ends within the drive
    assert replay_offsets(15.0, 20.0, 3, True) == [0.0] * 3  # a drive shorter than the replay: its start


def test_log_segments_are_split_at_resets_and_set_pose():
    from fusion.service import log as slog

    entries = [{"k": "f", "seq": 1}, {"k": "f", "seq": 2}, {"k": "reset", "pose": None}, {"k": "f", "seq": 3},
               {"k": "set_pose", "pose": {"t": 1.0}}, {"k": "f", "seq": 4}, {"k": "f", "seq": 5}]
    assert slog.segment(entries, 0) == entries[:2]
    assert slog.segment(entries, 1) == entries[2:4]  # (a segment starts with its reset)
    assert slog.segment(entries, 2) == entries[4:]
    assert slog.segment(entries, 3) == []
    assert slog.current_segment(entries) == (2, slog.segment(entries, 2))
    assert slog.segment([], 0) == [] and slog.current_segment([]) == (0, [])
