"""``fusion serve``: live estimator sessions over WebSocket (FastAPI + uvicorn, one process, one event loop).

Per session: the WebSocket reader decodes and checks frames and queues them; the committer appends every
queued frame to the log in one write (group commit; fdatasync too with ``durability=power``) and only then
acks the cumulative ``durable_seq``; the estimator task hands committed frames to the session's worker
process and streams its estimates back. Protocol, promises and limits: ``docs/service.md``.
"""

from __future__ import annotations

import asyncio
import collections
import functools
import gc
import hashlib
import hmac
import json
import logging
import math
import os
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import msgpack
from fastapi import Depends, FastAPI, HTTPException, Request, WebSocket
from fastapi.responses import PlainTextResponse, Response
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from fusion.choices import Durability, Estimator
from fusion.service import log as slog
from fusion.tools.dataset import DatumMeta, HeadingReference, ImuNoise
from fusion.service.records import RecordError, decode_packed

log = logging.getLogger("fusion.serve")


@dataclass(frozen=True)
class Limits:
    max_frame_bytes: int = 1 << 20  # one WebSocket message [bytes]
    max_records_per_frame: int = 1000
    max_sessions_per_token: int = 64
    max_queued_records: int = 2000  # received, not yet estimated (a few seconds of 100 Hz IMU + GNSS)
    stall_close_s: float = 10.0  # a full queue with nothing estimated for this long closes the socket with 1013
    max_outbox: int = 2000  # messages waiting for a client that does not read; past it: 1013
    idle_timeout_s: float = 900.0  # no frame and no connection for this long: the session is closed


@dataclass
class ServerConfig:
    data_dir: Path
    tokens: tuple[str, ...] = ()
    durability: Durability = Durability.PROCESS
    limits: Limits = field(default_factory=Limits)
    # sessions whose estimators share one process (1: a process each, the default: the lowest latency under
    # load; more: less memory a session). A process that dies has its sessions replayed from their logs into
    # processes of their own (Session._rehome)
    sessions_per_process: int = 1


def token_id(token: str) -> str:
    """What the server stores about a token: a hash (the token itself is never written)."""
    return hashlib.sha256(token.encode()).hexdigest()[:32]


# ------------------------------------------------------------------------------------------------ metrics
class Metrics:
    def __init__(self) -> None:
        r = self.registry = CollectorRegistry()
        self.sessions = Gauge("fusion_sessions", "open sessions", registry=r)
        self.connections = Gauge("fusion_connections", "attached WebSocket connections", registry=r)
        self.records = Counter("fusion_records", "records received and logged", registry=r)
        self.records_rate = Gauge("fusion_records_per_second", "records logged per second (last 10 s)", registry=r)
        self.frames = Counter("fusion_frames", "frames received", ["outcome"], registry=r)
        self.ack = Histogram("fusion_ack_seconds", "frame received to its ack written to the socket", registry=r,
                             buckets=(.0001, .0002, .0003, .0005, .00075, .001, .0015, .002, .003, .005, .0075,
                                      .01, .02, .05, .1, .5, 1.0))
        self.commit_records = Histogram("fusion_commit_records", "records per log write (group commit)",
                                        registry=r, buckets=(1, 10, 20, 50, 100, 200, 500, 1000, 5000))
        self.writes = Counter("fusion_log_writes", "log writes", registry=r)
        self.fsyncs = Counter("fusion_fsyncs", "fdatasync calls", registry=r)
        self.queue = Gauge("fusion_queue_records", "records queued (not yet estimated), all sessions", registry=r)
        self.queue_max = Gauge("fusion_queue_records_max", "records queued in the fullest session", registry=r)
        self.estimates = Counter("fusion_estimates", "estimates sent", ["kind"], registry=r)
        self.estimates_of = {k: self.estimates.labels(k) for k in ("filtered", "smoothed")}
        self.frames_ok = self.frames.labels("ok")
        self.errors = Counter("fusion_record_errors", "records refused", registry=r)
        self.closed_1013 = Counter("fusion_closed_overload", "sockets closed with 1013", registry=r)
        self.processes = Gauge("fusion_estimator_processes", "estimator processes running", registry=r)
        self.rehomes = Counter("fusion_session_replays", "sessions replayed from their log into a process of "
                               "their own after their estimator process died", registry=r)
        self._hist: list[tuple[float, float]] = []

    def tick_rate(self) -> None:
        now = time.monotonic()
        total = self.records._value.get()
        self._hist.append((now, total))
        self._hist = [(t, v) for t, v in self._hist if now - t <= 10.0]
        t0, v0 = self._hist[0]
        self.records_rate.set((total - v0) / (now - t0) if now > t0 else 0.0)


# ----------------------------------------------------------------------------------------------- requests
class _In(BaseModel):
    model_config = ConfigDict(extra="forbid")


class SetupIn(_In):
    name: str = "session"
    imu_id: str = Field("imu0", pattern=r"^[A-Za-z0-9_.-]+$")
    imu_noise: ImuNoise | None = None  # the dataset.yaml model: the same names, units and bounds
    gnss_id: str | None = Field("gnss0", pattern=r"^[A-Za-z0-9_.-]+$")
    gnss_lever_arm_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    wheel_id: str | None = Field(None, pattern=r"^[A-Za-z0-9_.-]+$")
    vo_position_id: str | None = Field(None, pattern=r"^[A-Za-z0-9_.-]+$")
    camera_id: str | None = Field(None, pattern=r"^[A-Za-z0-9_.-]+$")  # relative VO (vo, vo_start records)
    # the camera's rotation to the body (FRD) frame, w x y z; None: a forward-looking optical camera
    body_q_camera_wxyz: tuple[float, float, float, float] | None = None
    orientation_id: str | None = Field(None, pattern=r"^[A-Za-z0-9_.-]+$")
    orientation_heading_reference: HeadingReference = HeadingReference.TRUE
    orientation_declination_deg: float = Field(0.0, ge=-180, le=180)  # east positive [deg]
    body_velocity_id: str | None = Field(None, pattern=r"^[A-Za-z0-9_.-]+$")
    datum: DatumMeta | None = None

    @field_validator("body_q_camera_wxyz")
    @classmethod
    def _unit(cls, q):
        if q is not None and abs(math.sqrt(sum(x * x for x in q)) - 1.0) > 1e-6:
            raise ValueError("body_q_camera_wxyz must be a unit quaternion")
        return q


class CreateIn(_In):
    estimator: Estimator = Estimator.FIXED_LAG
    config: dict = {}
    setup: SetupIn = SetupIn()
    # filtered estimate messages per second of sensor time (each with a 7x7 covariance); 0: every one (an EKF
    # or fixed-lag session makes one per IMU sample). GET .../trajectory has every estimate either way.
    estimates_hz: float = Field(10.0, ge=0, le=1000)


class CloseIn(_In):
    final: Literal["isam2", "batch", "none"] = "isam2"


class PoseIn(_In):
    t: float | None = None  # default: the newest record's time
    p_ned: tuple[float, float, float]
    q_wxyz: tuple[float, float, float, float]
    v_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
    sigma_p_m: float = Field(1.0, gt=0)
    sigma_v_mps: float = Field(0.5, gt=0)
    sigma_att_deg: float = Field(2.0, gt=0)


# ------------------------------------------------------------------------------------------------ session
_ESTIMATED_S = 0.25  # a standalone `estimated` message waits this long for an ack to carry its news


@dataclass
class Frame:
    seq: int
    packed: list  # the good records, decoded and checked, in the log's list form (what the estimator gets)
    received: float
    errors: list
    body: bytes = b""  # its log entry's msgpack payload, once committed


@dataclass
class Control:
    kind: str  # reset | set_pose
    pose: dict | None
    done: asyncio.Future


class Session:
    """One live session: its log, its worker process, its queue and at most one attached connection."""

    def __init__(self, server: "Server", sid: str, meta: dict, worker, log_: slog.Log) -> None:
        self.server, self.id, self.meta = server, sid, meta
        self.folder = server.cfg.data_dir / "sessions" / sid
        self.worker, self.log = worker, log_
        worker.attach(asyncio.get_running_loop())
        self.inbox: list = []  # Frames and Controls, not yet logged
        self.pending: list = []  # logged, not yet estimated
        self.queued = 0  # records received, not yet estimated
        self.last_seq = meta.get("durable_seq", 0)  # newest sequence number received
        self.durable_seq = self.last_seq
        self.estimated_seq = 0  # the newest frame the estimator has processed
        self.segment = 0
        self.t_newest = -math.inf
        self.wake_commit = asyncio.Event()
        self._busy = False  # a command of _pump's is in flight
        self.space = asyncio.Event()
        self.space.set()
        self.conn: Connection | None = None
        self.state = "open"
        self.failed = ""
        self.status_cache: dict = {}
        self.last_activity = time.monotonic()
        self.estimates_sent = 0
        self.errors = 0
        self.closing = False
        self._estimated_timer = None
        self._rehoming: asyncio.Task | None = None  # the replay into a process of its own (_rehome), running
        self.tasks = [asyncio.create_task(self._committer())]

    @property
    def owner(self) -> str:
        return self.meta["owner"]

    async def call(self, cmd: str, args=None):
        """One command to the estimator process and its reply. The command is written to the pipe at once
        and its reply read by the event loop (``Host.request``: a reader registered once on the pipe, no
        thread hand-over); the process runs commands in order, so replies come in order, and a caller
        cancelled meanwhile leaves no reply behind for the next command (its reply is read and dropped). When
        the process died, the session is replayed into one of its own first (:meth:`_lost_host`)."""
        from fusion.service.worker import HostDied

        try:
            return await self.worker.request(cmd, args)
        except HostDied as exc:
            if not self._lost_host(exc):
                raise
        if self._rehoming is not None:  # (the session is replayed into a process of its own: then the command)
            await asyncio.shield(self._rehoming)
        if self.failed:
            raise RuntimeError(self.failed)
        return await self.worker.request(cmd, args)

    async def replay(self, worker, entries: list[dict], upto_seq: float = math.inf) -> int:
        """Replay a log segment's ``entries`` (its first may be a reset or set_pose) into ``worker``, the
        frames up to ``upto_seq``; their messages are dropped (they were sent when the frames were live).
        Returns the number of frames replayed."""
        frames = []
        for e in entries:
            if e.get("k") == "f":
                if e["seq"] <= upto_seq:
                    frames.append((e["seq"], e["r"]))
            else:
                await worker.request("reset", e.get("pose"))
        for i in range(0, len(frames), 200):
            await worker.request("push", frames[i: i + 200])
        return len(frames)

    def _lost_host(self, exc: Exception) -> bool:
        """``exc`` says the estimator process died: unless it was this session's own process, the session is
        replayed from its log into one of its own (:meth:`_rehome`) and True is returned; the caller keeps
        what it was handing over for after the replay."""
        from fusion.service.worker import HostDied

        host = self.worker.host
        if not isinstance(exc, HostDied) or host.stopped or self.state != "open" or self.failed:
            return False
        if host.dedicated and self._rehoming is None:
            return False  # its own process died: this session fails
        self._busy = True
        if self._rehoming is None:
            self._rehoming = asyncio.create_task(self._rehome(str(exc)))
        return True

    async def _rehome(self, why: str) -> None:
        """The session's estimator process died (with other sessions in it, or killed): a process of its own,
        the log's current segment replayed into it up to the last frame estimated (its messages were sent),
        then what was pending goes on as before. If that process dies too, this session alone fails."""
        m = self.server.metrics
        m.rehomes.inc()
        log.warning("session %s: %s; replaying its log into a process of its own", self.id, why)
        old = self.worker
        try:
            rec = slog.read_log(self.folder / "log.bin")
            worker = await self.server.open_worker(self.id, self.meta["estimator"], self.meta["config_json"],
                                                   self.meta["setup"], self.meta.get("estimates_hz", 0.0),
                                                   dedicated=True)
            try:
                n = await self.replay(worker, slog.segment(rec.entries, self.segment), self.estimated_seq)
            except Exception:
                worker.stop()
                raise
            self.worker = worker
            old.stop()  # (off the dead process: the last session to leave it closes its pipe)
            log.warning("session %s: %d frames replayed; estimating again", self.id, n)
        except Exception as exc:  # noqa: BLE001 - the replay died too: this session fails, the others go on
            self.failed = f"{why}; its replay failed: {' '.join(str(exc).split())[:200]}"
            log.warning("session %s: %s", self.id, self.failed)
            c = self.conn
            if c is not None:
                c.send({"type": "health", "state": "LOST", "reasons": [f"estimator failed: {self.failed}"]})
        finally:
            self._rehoming = None
            self._busy = False
        self._pump()

    # ------------------------------------------------------------------------------------------ input
    def enqueue(self, item) -> None:
        self.inbox.append(item)
        if isinstance(item, Frame):
            self.queued += len(item.packed)
            self.last_seq = item.seq
            if self.queued >= self.server.cfg.limits.max_queued_records:
                self.space.clear()
        if self.log.power:
            self.wake_commit.set()
        else:  # process durability: the write is synchronous, so the inbox is committed here (no task hand-over)
            batch, self.inbox = self.inbox, []
            chunks, n = self._chunks(batch)
            self.log.append(chunks)
            self._committed(batch, n)

    async def _committer(self) -> None:
        """Power durability: the write and its fdatasync run in a thread; what arrives meanwhile is the next
        batch (group commit)."""
        while True:
            await self.wake_commit.wait()
            self.wake_commit.clear()
            if not self.inbox:
                continue
            batch, self.inbox = self.inbox, []
            chunks, n = self._chunks(batch)
            await asyncio.get_running_loop().run_in_executor(self.server.io, self.log.append, chunks)
            self.server.metrics.fsyncs.inc()
            self._committed(batch, n)

    @staticmethod
    def _chunks(batch: list) -> tuple[list[bytes], int]:
        chunks, n = [], 0
        for item in batch:
            if isinstance(item, Frame):  # (the estimator process gets the same msgpack payload)
                item.body = msgpack.packb({"k": "f", "seq": item.seq, "r": item.packed}, use_bin_type=True)
                chunks.append(slog.entry_of(item.body))
                n += len(item.packed)
            else:
                chunks.append(slog.entry({"k": item.kind, "pose": item.pose}))
        return chunks, n

    def _committed(self, batch: list, n: int) -> None:
        """``batch`` is durable: the metrics, the ack, and the batch on to the estimator."""
        m = self.server.metrics
        m.writes.inc()
        m.commit_records.observe(n)
        m.records.inc(n)
        seqs = [i.seq for i in batch if isinstance(i, Frame)]
        if seqs:
            self.durable_seq = max(self.durable_seq, max(seqs))
            c = self.conn
            if c is not None:  # the ack latency is observed once the ack is on the socket
                c.send({"type": "ack", "durable_seq": self.durable_seq, "estimated_seq": self.estimated_seq},
                       received=[i.received for i in batch if isinstance(i, Frame)])
                c.told_estimated, c.last_ack = self.estimated_seq, time.monotonic()
        self.pending += batch
        self._pump()

    def _pump(self) -> None:
        """Hand what is pending (durable, not yet estimated) to the estimator process in order: a run of frames
        as one push, a reset or set_pose as its own command; one command in flight, so what arrives meanwhile
        goes as one push after it. Driven by callbacks (commit, reply), no task."""
        while self.pending and not self._busy:
            item = self.pending[0]
            if isinstance(item, Control):
                del self.pending[0]
                self._busy = True
                self.worker.request("reset", item.pose).add_done_callback(functools.partial(self._reset_done, item))
                return
            k, n = 1, len(item.packed)  # a push is at most an eighth of the queue bound: the estimator's progress
            cap = max(1, self.server.cfg.limits.max_queued_records // 8)  # shows (and frees space) as it goes
            while k < len(self.pending) and isinstance(self.pending[k], Frame) and n < cap:
                n += len(self.pending[k].packed)
                k += 1
            frames, self.pending = self.pending[:k], self.pending[k:]
            if self.failed:  # the estimator failed: the frames are logged and acked, not estimated
                self._pushed(frames, None)
                continue
            self._busy = True
            self.worker.request("push_wire", [f.body for f in frames]).add_done_callback(
                functools.partial(self._push_done, frames))

    def _reset_done(self, item: Control, fut) -> None:
        self._busy = False
        if not fut.cancelled() and fut.exception() is not None and self._lost_host(fut.exception()):
            self.pending.insert(0, item)  # (logged: applied after the replay, its caller still waiting)
            return
        try:
            st = fut.result()
            self.segment += 1
            st["segment"] = self.segment
            self.status_cache = st
            if not item.done.done():
                item.done.set_result(st)
        except Exception as exc:  # noqa: BLE001
            if not item.done.done():
                item.done.set_exception(exc)
        self._pump()

    def _push_done(self, frames: list[Frame], fut) -> None:
        self._busy = False
        try:  # the frames went as their log payloads; the messages come back encoded (worker.py: push_wire)
            res = fut.result()
        except Exception as exc:  # noqa: BLE001 - the worker process died: this session only
            if self._lost_host(exc):
                self.pending[:0] = frames  # (estimated after the replay)
                return
            self.failed = str(exc)
            res = {"wire": [msgpack.packb({"type": "health", "state": "LOST", "reasons": [f"estimator failed: {exc}"],
                                           "estimated_seq": max(self.estimated_seq, frames[-1].seq)},
                                          use_bin_type=True)],
                   "failed": self.failed, "filtered": 0, "smoothed": 0}
            log.warning("session %s: %s", self.id, exc)
        self._pushed(frames, res)
        self._pump()

    def _pushed(self, frames: list[Frame], res: dict | None) -> None:
        """``frames`` are estimated (``res``: the estimator's reply; None: not estimated, the session failed)."""
        m = self.server.metrics
        wire: list = []
        if res is not None:
            if res["failed"]:
                self.failed = res["failed"]
            wire = res["wire"]
            for kind in ("filtered", "smoothed"):
                if res[kind]:
                    m.estimates_of[kind].inc(res[kind])
                    self.estimates_sent += res[kind]
        self.estimated_seq = max(self.estimated_seq, frames[-1].seq)
        c = self.conn
        if c is not None:
            if wire:  # the last message carries estimated_seq
                c.send_encoded(wire)
                c.told_estimated = self.estimated_seq
            elif self._estimated_timer is None and c.told_estimated < self.estimated_seq:
                self._estimated_timer = asyncio.get_running_loop().call_later(_ESTIMATED_S, self._estimated_due)
        self.queued -= sum(len(f.packed) for f in frames)
        if self.queued < self.server.cfg.limits.max_queued_records:
            self.space.set()

    def _estimated_due(self) -> None:
        """An ``estimated`` message for frames the estimator finished without a message, unless an ack told
        the client meanwhile (acks carry ``estimated_seq``): sent once no ack went out for _ESTIMATED_S."""
        self._estimated_timer = None
        c = self.conn
        if c is None or c.closed.is_set() or c.told_estimated >= self.estimated_seq:
            return
        wait = c.last_ack + _ESTIMATED_S - time.monotonic()
        if wait > 0.002:  # acks are flowing: the next one tells it
            self._estimated_timer = asyncio.get_running_loop().call_later(wait, self._estimated_due)
            return
        c.send({"type": "estimated", "estimated_seq": self.estimated_seq})
        c.told_estimated = self.estimated_seq

    async def drain(self) -> None:
        """Until everything received is logged and estimated."""
        while self.inbox or self.pending or self.queued > 0:
            await asyncio.sleep(0.005)

    async def control(self, kind: str, pose: dict | None) -> dict:
        fut = asyncio.get_running_loop().create_future()
        self.enqueue(Control(kind, pose, fut))
        return await fut

    async def status(self) -> dict:
        if self.state == "open" and not self.failed and self._rehoming is None:
            try:
                self.status_cache = await self.call("status")
            except Exception as exc:  # noqa: BLE001
                if not self._lost_host(exc):
                    self.failed = str(exc)
        st = self.status_cache
        return {"session_id": self.id, "state": self.state, "estimator": self.meta["estimator"],
                "created": self.meta["created"], "durable_seq": self.durable_seq, "received_seq": self.last_seq,
                "connected": self.conn is not None, "queued_records": self.queued,
                "outbox": len(self.conn.outbox) if self.conn is not None else 0, "segment": self.segment,
                "records": st.get("records"), "filtered": st.get("filtered"), "smoothed": st.get("smoothed"),
                "health": st.get("health"), "failed": self.failed or st.get("failed") or "",
                "record_errors": self.errors, "log_writes": self.log.writes, "fsyncs": self.log.fsyncs,
                "closed_reason": self.meta.get("closed_reason", ""), "datum": st.get("datum"),
                "last_close_code": self.meta.get("last_close_code"), "worker_pid": self.worker.proc.pid}

    async def close(self, final: str, reason: str = "closed by the client") -> dict:
        self.closing = True
        if self.conn is not None:
            await self.conn.close(1000, "session closed")
        await self.drain()
        st = await self.status()
        self.server.write_meta(self, state="closing")
        segment = _current_segment(self.folder)
        datum = st.get("datum") or (self.meta["setup"].get("datum"))
        slog.materialise(self.folder, segment, self.meta["setup"], datum, self.meta["config_yaml"], self.id)
        try:
            out = await self.call("finish", (str(self.folder), final)) if not self.failed else \
                {"notes": [f"the estimator failed: {self.failed}"], "result": None, "final": None}
        except Exception as exc:  # noqa: BLE001
            out = {"notes": [f"finish failed: {exc}"], "result": None, "final": None}
        if final != "none" and out["final"] is None and not self.failed:
            try:
                fin = await self.server.run_final(str(self.folder), final, self.meta["config_json"])
            except Exception as exc:  # noqa: BLE001 - its process died: the session closes without it
                fin = {"final": None, "notes": [f"final {final}: {exc}"]}
            out["final"], out["notes"] = fin["final"], out["notes"] + fin["notes"]
        self.state = "closed"
        for t in self.tasks:
            t.cancel()
        self.log.close()
        self.worker.stop()
        self.meta.update({"closed_reason": reason, "result": out["result"], "final": out["final"],
                          "notes": out["notes"]})
        self.server.write_meta(self, state="closed")
        return {"session_id": self.id, "state": "closed", "result": out["result"], "final": out["final"],
                "notes": out["notes"], "durable_seq": self.durable_seq}


def vo_rotation(body_q_camera_wxyz) -> "np.ndarray | None":
    """Camera axes to the axes of a forward-looking optical camera (the extrinsic a session folder's VO is in),
    or None when the camera is one."""
    if body_q_camera_wxyz is None:
        return None
    import numpy as np

    from fusion.core.frames import FRD_R_CAMOPT, quat_wxyz_to_rot

    R = FRD_R_CAMOPT.T @ quat_wxyz_to_rot(np.asarray(body_q_camera_wxyz, float))
    return None if np.allclose(R, np.eye(3), rtol=0, atol=1e-12) else R


def _current_segment(folder: Path) -> list[dict]:
    rec = slog.read_log(folder / "log.bin")
    return slog.current_segment(rec.entries)[1]


# ---------------------------------------------------------------------------------------------- connection
class Connection:
    """One attached WebSocket: messages are encoded when queued (``send``, ``send_encoded``) and sent by one
    sender task per connection that drains the outbox through Starlette's ``send_bytes``/``send_text``
    (every message waiting goes out in one turn of that task: the sends complete without a suspension while
    the transport takes them). A client that does not read fills the transport's buffer, the server's send
    waits, the messages wait in the outbox, and past ``max_outbox`` or ``stall_close_s`` its socket is closed
    with 1013; the session is not held up."""

    def __init__(self, ws: WebSocket, binary: bool, limits: Limits, metrics: Metrics) -> None:
        self.ws, self.binary, self.limits, self.metrics = ws, binary, limits, metrics
        self.outbox: collections.deque = collections.deque()  # (encoded message, receive times it acks)
        self.closed = asyncio.Event()
        self.close_code: int | None = None
        self.last_sent = time.monotonic()
        self.told_estimated = 0  # the newest estimated_seq this client was sent
        self.last_ack = 0.0
        self.loop = asyncio.get_running_loop()
        self.reader: asyncio.Task | None = None  # the task reading this socket (_stream), while it reads
        self.interrupted = False  # close() cancelled the reader's receive
        self._wake = asyncio.Event()  # the sender task: the outbox has messages
        self.sender = asyncio.create_task(self._send_loop())
        self.watchdog = asyncio.create_task(self._watch())

    async def _watch(self) -> None:
        """A client that does not read: messages wait and no send completes for ``stall_close_s``."""
        tick = min(1.0, max(self.limits.stall_close_s / 10.0, 0.05))  # (a wake-up a second, not four)
        while not self.closed.is_set():
            await asyncio.sleep(tick)
            if self.outbox and time.monotonic() - self.last_sent > self.limits.stall_close_s:
                self.metrics.closed_1013.inc()
                log.warning("a client did not read for %.0f s: closing with 1013", self.limits.stall_close_s)
                await self.close(1013, "client is not reading; reconnect")

    def send(self, msg: dict, received: list[float] | None = None) -> None:
        """Queue ``msg``; ``received``: the receive times of the frames it acknowledges (the ack histogram)."""
        if self._room():
            self._queue(msgpack.packb(msg, use_bin_type=True) if self.binary else json.dumps(msg, allow_nan=True),
                        received)

    def send_encoded(self, wire: list[bytes]) -> None:
        """Queue messages already msgpack-encoded (the estimator process's), as they are or, on a JSON
        connection, as JSON."""
        for data in wire:
            if not self._room():
                return
            self._queue(data if self.binary else json.dumps(msgpack.unpackb(data, raw=False), allow_nan=True), None)

    def _room(self) -> bool:
        if self.closed.is_set():
            return False
        q = len(self.outbox)
        if not q:
            self.last_sent = time.monotonic()  # the stall clock runs from the first waiting message
        elif q >= self.limits.max_outbox and (time.monotonic() - self.last_sent > 1.0 or q >= 20 * self.limits.max_outbox):
            # a burst (the start replays the buffered data) is fine while the client reads; a full outbox with
            # no send completed for a second is a client that does not read
            self.metrics.closed_1013.inc()
            self.loop.create_task(self.close(1013, "client is not reading; reconnect"))
            return False
        return True

    def _queue(self, data, received) -> None:
        self.outbox.append((data, received))
        self._wake.set()

    async def _send_loop(self) -> None:
        """Drain the outbox, a message at a time, in order; the ack latency is observed once its send is done
        (the ack is in the transport)."""
        out, ws, ack = self.outbox, self.ws, self.metrics.ack
        send = ws.send_bytes if self.binary else ws.send_text
        try:
            while True:
                await self._wake.wait()
                self._wake.clear()
                while out and not self.closed.is_set():
                    data, received = out[0]
                    await send(data)
                    out.popleft()
                    self.last_sent = time.monotonic()
                    if received:
                        now = time.perf_counter()
                        for r in received:
                            ack.observe(now - r)
        except asyncio.CancelledError:
            raise
        except Exception:  # noqa: BLE001 - the peer went away
            self.closed.set()

    async def close(self, code: int, reason: str) -> None:
        if self.closed.is_set():
            return
        self.closed.set()
        self.close_code = code
        self.sender.cancel()
        if asyncio.current_task() is not self.watchdog:
            self.watchdog.cancel()
        sent = False
        try:
            await asyncio.wait_for(self.ws.close(code, reason), 2.0)
            sent = True  # (the server's receive returns a disconnect now: the reader stops by itself)
        except Exception:  # noqa: BLE001
            pass
        r = self.reader
        if not sent and r is not None and r is not asyncio.current_task() and not r.done():
            # the close could not be sent (a client that does not read): the reader's receive may wait for a
            # frame that never comes, so it is cancelled (_stream takes that cancellation as the end)
            self.interrupted = True
            r.cancel()


def clean(o):
    """JSON-safe: NaN and infinities become null."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [clean(v) for v in o]
    return o


# -------------------------------------------------------------------------------------------------- server
class Server:
    def __init__(self, cfg: ServerConfig) -> None:
        self.cfg = cfg
        self.metrics = Metrics()
        self.sessions: dict[str, Session] = {}
        self.io = ThreadPoolExecutor(4, thread_name_prefix="fsync")
        self.lock = asyncio.Lock()
        (cfg.data_dir / "sessions").mkdir(parents=True, exist_ok=True)
        self._token_ids = {token_id(t): t for t in cfg.tokens}
        m, ss = self.metrics, self.sessions
        m.queue.set_function(lambda: sum(s.queued for s in ss.values()))
        m.queue_max.set_function(lambda: max((s.queued for s in ss.values()), default=0))
        m.sessions.set_function(lambda: sum(1 for s in ss.values() if s.state == "open"))
        self.hosts: list = []  # the estimator processes (fusion.service.worker.Host)
        m.processes.set_function(lambda: sum(1 for h in self.hosts if not (h.dead or h.stopped)))

    # --------------------------------------------------------------------------------------- estimators
    async def open_worker(self, sid: str, estimator: str, cfg_json: str, setup: dict, estimates_hz: float,
                          dedicated: bool = False):
        """Session ``sid``'s estimator: its state in the least-loaded process with room (up to
        ``sessions_per_process``), or in a new one; ``dedicated``: in a process of its own."""
        from fusion.service.worker import Host, SessionWorker

        loop = asyncio.get_running_loop()
        self.hosts = [h for h in self.hosts if not (h.dead or h.stopped)]
        room = [h for h in self.hosts if not h.dedicated and len(h.sessions) < self.cfg.sessions_per_process]
        if room and not dedicated:
            host = min(room, key=lambda h: len(h.sessions))
        else:
            host = await loop.run_in_executor(self.io, Host, dedicated)
            host.attach(loop)
            self.hosts.append(host)
        host.sessions.add(sid)
        try:
            await host.request(sid, "open", (estimator, cfg_json, setup, estimates_hz))
        except Exception:
            host.release(sid)
            raise
        return SessionWorker(host, sid)

    async def run_final(self, folder: str, final: str, cfg_json: str) -> dict:
        """The final smoothing of a closed session, in a process of its own (the hosts' sessions go on)."""
        from fusion.service.worker import Host

        loop = asyncio.get_running_loop()
        host = await loop.run_in_executor(self.io, Host, True)
        host.attach(loop)
        try:
            return await host.request(None, "final", (folder, final, cfg_json))
        finally:
            host.stop()

    # ------------------------------------------------------------------------------------------- auth
    def authenticate(self, header: str | None) -> str | None:
        """The token's id, or None. Every configured token is compared, in constant time."""
        if not self.cfg.tokens:
            return token_id("")
        if not header or not header.startswith("Bearer "):
            return None
        given = header[7:].strip().encode()
        found = None
        for t in self.cfg.tokens:
            if hmac.compare_digest(given, t.encode()):
                found = t
        return token_id(found) if found is not None else None

    def session_of(self, sid: str, owner: str) -> Session:
        s = self.sessions.get(sid)
        if s is None or not hmac.compare_digest(s.owner, owner):
            raise HTTPException(404, "no such session")
        return s

    # ------------------------------------------------------------------------------------------- state
    def write_meta(self, s: Session, **update) -> None:
        from fusion.fileio.atomic import write_text_atomic

        s.meta.update(update)
        write_text_atomic(s.folder / "session.json", json.dumps(s.meta, indent=1) + "\n")

    async def create(self, req: CreateIn, owner: str) -> Session:
        from fusion.config import Config, dump_config

        mine = sum(1 for s in self.sessions.values() if s.owner == owner and s.state == "open")
        if mine >= self.cfg.limits.max_sessions_per_token:
            raise HTTPException(429, f"this token has {mine} open sessions (limit "
                                f"{self.cfg.limits.max_sessions_per_token}); close one")
        try:
            cfg = Config.model_validate(req.config)
        except ValidationError as exc:
            e = exc.errors()[0]
            raise HTTPException(422, f"config: {'.'.join(map(str, e['loc']))}: {e['msg']}") from None
        sid = uuid.uuid4().hex
        folder = self.cfg.data_dir / "sessions" / sid
        folder.mkdir(parents=True)
        meta = {"session_id": sid, "owner": owner, "estimator": req.estimator, "created": time.time(),
                "setup": req.setup.model_dump(mode="json"), "config_json": cfg.model_dump_json(),
                "config_yaml": dump_config(cfg), "state": "open", "durable_seq": 0, "estimates_hz": req.estimates_hz}
        worker = await self.open_worker(sid, req.estimator, meta["config_json"], meta["setup"], req.estimates_hz)
        s = Session(self, sid, meta, worker, slog.Log(folder / "log.bin", self.cfg.durability == "power"))
        self.sessions[sid] = s
        self.write_meta(s)
        return s

    async def recover(self) -> None:
        """Every session left open by a previous run: cut the torn tail, replay the log, accept frames."""
        for folder in sorted((self.cfg.data_dir / "sessions").iterdir()):
            meta_p = folder / "session.json"
            if not meta_p.is_file():
                continue
            meta = json.loads(meta_p.read_text())
            if meta.get("state") == "closed":
                s = _ClosedSession(self, meta)
                self.sessions[meta["session_id"]] = s
                continue
            try:
                rec = slog.read_log(folder / "log.bin", repair=True)
                worker = await self.open_worker(meta["session_id"], meta["estimator"], meta["config_json"],
                                                meta["setup"], meta.get("estimates_hz", 0.0))
                seg_i, seg = slog.current_segment(rec.entries)
                durable = max((e["seq"] for e in rec.entries if e.get("k") == "f"), default=0)
                meta["durable_seq"] = durable
                s = Session(self, meta["session_id"], meta, worker,
                            slog.Log(folder / "log.bin", self.cfg.durability == "power"))
                n = await s.replay(worker, seg)
                s.status_cache = await s.call("status")
                s.segment = seg_i
                st = s.status_cache
                slog.materialise(folder, seg, meta["setup"], st.get("datum") or meta["setup"].get("datum"),
                                 meta["config_yaml"], meta["session_id"])
                self.sessions[s.id] = s
                self.write_meta(s, recovered=time.time(), truncated_bytes=rec.truncated_bytes,
                                truncated_reason=rec.reason)
                log.warning("recovered session %s: %d frames, durable_seq %d%s", s.id, n, durable,
                            f", cut {rec.truncated_bytes} bytes ({rec.reason})" if rec.truncated_bytes else "")
            except Exception as exc:  # noqa: BLE001 - one bad session folder must not stop the server
                log.error("could not recover session %s: %s", folder.name, exc)

    async def housekeeping(self) -> None:
        while True:
            await asyncio.sleep(1.0)
            self.metrics.tick_rate()
            now = time.monotonic()
            for s in list(self.sessions.values()):
                if s.state == "open" and s.conn is None and not s.closing and \
                        now - s.last_activity > self.cfg.limits.idle_timeout_s:
                    log.warning("session %s idle: closing it", s.id)
                    asyncio.create_task(s.close("isam2", "idle timeout"))

    async def shutdown(self) -> None:
        for s in self.sessions.values():
            if isinstance(s, Session) and s.state == "open":
                for t in s.tasks:
                    t.cancel()
                s.log.close()
                s.worker.stop()
        for h in self.hosts:
            h.stop()


class _ClosedSession:
    """A closed session after a restart: status and trajectories only."""

    def __init__(self, server: Server, meta: dict) -> None:
        self.server, self.meta, self.id = server, meta, meta["session_id"]
        self.folder = server.cfg.data_dir / "sessions" / self.id
        self.state = "closed"
        self.conn = None
        self.queued = 0

    @property
    def owner(self) -> str:
        return self.meta["owner"]

    async def status(self) -> dict:
        return {"session_id": self.id, "state": "closed", "estimator": self.meta["estimator"],
                "durable_seq": self.meta.get("durable_seq"), "closed_reason": self.meta.get("closed_reason", ""),
                "notes": self.meta.get("notes", [])}


# ------------------------------------------------------------------------------------------------- the app
def create_app(cfg: ServerConfig) -> FastAPI:
    from contextlib import asynccontextmanager

    server_box: dict = {}

    @asynccontextmanager
    async def lifespan(app):
        # the objects of the imports and of the app live as long as the server: out of the collector's reach,
        # so that a full collection in the event loop (every session's acks wait for it) walks only what the
        # server makes from here on (the app's 94,000 objects took 47 ms to walk on this project's machine).
        # Before the sessions are recovered: theirs are collected as usual once they close.
        gc.collect()
        gc.freeze()
        server = Server(cfg)
        server_box["s"] = server
        app.state.server = server
        await server.recover()
        hk = asyncio.create_task(server.housekeeping())
        yield
        hk.cancel()
        await server.shutdown()

    app = FastAPI(title="fusion serve", lifespan=lifespan, docs_url=None, redoc_url=None, openapi_url=None)

    def server() -> Server:
        return server_box["s"]

    def owner(request: Request) -> str:
        o = server().authenticate(request.headers.get("authorization"))
        if o is None:
            raise HTTPException(401, "missing or invalid bearer token", headers={"WWW-Authenticate": "Bearer"})
        return o

    @app.get("/healthz")
    async def healthz():
        return {"ok": True}

    @app.get("/metrics")
    async def metrics(_: str = Depends(owner)):
        server().metrics.tick_rate()
        return Response(generate_latest(server().metrics.registry), media_type="text/plain; version=0.0.4")

    @app.post("/v1/sessions")
    async def create_session(req: CreateIn, who: str = Depends(owner)):
        s = await server().create(req, who)
        return {"session_id": s.id}

    @app.get("/v1/sessions/{sid}")
    async def get_session(sid: str, who: str = Depends(owner)):
        return clean(await server().session_of(sid, who).status())

    @app.get("/v1/sessions/{sid}/trajectory")
    async def trajectory(sid: str, kind: Literal["filtered", "smoothed"] = "filtered",
                         format: Literal["tum", "csv"] = "tum", who: str = Depends(owner)):
        s = server().session_of(sid, who)
        if s.state == "closed":
            sub = s.meta.get("result") if kind == "filtered" else (s.meta.get("final") or s.meta.get("result"))
            stem = "filtered" if kind == "filtered" and s.meta["estimator"] not in ("ekf",) else "trajectory"
            path = s.folder / (sub or "result") / f"{stem}.{format}"
            if not sub or not path.is_file():
                raise HTTPException(404, f"the closed session has no {kind} trajectory")
            return PlainTextResponse(path.read_text())
        try:
            return PlainTextResponse(await s.call("trajectory", (kind, format)))
        except Exception as exc:  # noqa: BLE001
            raise HTTPException(409, f"the estimator failed: {exc}") from None

    @app.post("/v1/sessions/{sid}/close")
    async def close(sid: str, req: CloseIn | None = None, who: str = Depends(owner)):
        s = server().session_of(sid, who)
        if s.state == "closed" or getattr(s, "closing", False):
            raise HTTPException(409, "the session is closed (or closing)")
        return clean(await s.close((req or CloseIn()).final))

    @app.post("/v1/sessions/{sid}/reset")
    async def reset(sid: str, who: str = Depends(owner)):
        s = server().session_of(sid, who)
        if s.state != "open" or s.closing:
            raise HTTPException(409, "the session is not open")
        st = await s.control("reset", None)
        return {"session_id": sid, "segment": st["segment"], "durable_seq": s.durable_seq}

    @app.post("/v1/sessions/{sid}/set_pose")
    async def set_pose(sid: str, req: PoseIn, who: str = Depends(owner)):
        s = server().session_of(sid, who)
        if s.state != "open" or s.closing:
            raise HTTPException(409, "the session is not open")
        pose = req.model_dump()
        if pose["t"] is None:
            if not math.isfinite(s.t_newest):
                raise HTTPException(409, "no record yet: give t")
            pose["t"] = s.t_newest
        st = await s.control("set_pose", pose)
        return {"session_id": sid, "segment": st["segment"], "durable_seq": s.durable_seq}

    @app.websocket("/v1/sessions/{sid}/stream")
    async def stream(ws: WebSocket, sid: str):
        srv = server()
        who = srv.authenticate(ws.headers.get("authorization"))
        await ws.accept()
        if who is None:
            await ws.close(1008, "missing or invalid bearer token")
            return
        s = srv.sessions.get(sid)
        if s is None or not hmac.compare_digest(s.owner, who) or s.state != "open" or getattr(s, "closing", False):
            await ws.close(1008, "no such open session")
            return
        await _stream(srv, s, ws)

    return app


async def _space_or_progress(s: Session, stall_s: float) -> bool:
    """The queue is full: stop reading (TCP backpressure) until it has space. False when the estimator
    estimated nothing for ``stall_s`` meanwhile (a stuck session, closed with 1013); a client merely faster
    than its estimator waits as long as frames are being estimated."""
    while not s.space.is_set():
        seen = s.estimated_seq
        try:
            await asyncio.wait_for(s.space.wait(), stall_s)
        except asyncio.TimeoutError:
            if s.estimated_seq == seen:
                return False
    return True


async def _stream(srv: Server, s: Session, ws: WebSocket) -> None:
    lim, m = srv.cfg.limits, srv.metrics
    binary = ws.query_params.get("encoding", "msgpack") != "json"
    if s.conn is not None:  # the newest connection wins (the old one is a half-open leftover)
        await s.conn.close(1000, "replaced by a new connection")
    conn = s.conn = Connection(ws, binary, lim, m)
    conn.told_estimated = s.estimated_seq
    m.connections.inc()
    conn.send({"type": "hello", "session_id": s.id, "durable_seq": s.durable_seq, "estimated_seq": s.estimated_seq,
               "max_records_per_frame": lim.max_records_per_frame, "max_frame_bytes": lim.max_frame_bytes})
    su = s.meta["setup"]
    sensors = {"imu": su.get("imu_id") or "imu0", "gnss": su.get("gnss_id"), "wheel_speed": su.get("wheel_id"),
               "vo_position": su.get("vo_position_id"), "camera": su.get("camera_id"),
               "orientation": su.get("orientation_id"), "body_velocity": su.get("body_velocity_id")}
    vo_R = vo_rotation(su.get("body_q_camera_wxyz"))
    from fusion.config import Config

    limits_v = Config.model_validate_json(s.meta["config_json"]).validation
    conn.reader = asyncio.current_task()
    try:
        while not conn.closed.is_set():
            if not s.space.is_set() and not await _space_or_progress(s, lim.stall_close_s):
                m.closed_1013.inc()  # the queue is full and the estimator made no progress
                log.warning("session %s: queue full, nothing estimated for %.0f s: closing with 1013", s.id,
                            lim.stall_close_s)
                await conn.close(1013, "session overloaded; retry later")
                break
            msg = await ws.receive()  # (no task and race per frame: see Connection.close)
            if msg["type"] == "websocket.disconnect":
                break
            raw = msg.get("bytes")
            text = msg.get("text")
            t_recv = time.perf_counter()
            s.last_activity = time.monotonic()
            size = len(raw) if raw is not None else len(text.encode()) if text is not None else 0
            if size > lim.max_frame_bytes:
                m.frames.labels("oversized").inc()
                conn.send({"type": "error", "seq": None, "record": None, "field": None,
                           "message": f"frame of {size} bytes is over the limit of {lim.max_frame_bytes}"})
                continue
            try:
                frame = msgpack.unpackb(raw, raw=False, strict_map_key=True) if raw is not None else json.loads(text)
            except Exception as exc:  # noqa: BLE001
                m.frames.labels("garbage").inc()
                conn.send({"type": "error", "seq": None, "record": None, "field": None,
                           "message": f"frame is not {'msgpack' if raw is not None else 'JSON'}: "
                                      f"{type(exc).__name__}"})
                continue
            seq = frame.get("seq") if isinstance(frame, dict) else None
            recs = frame.get("records") if isinstance(frame, dict) else None
            if isinstance(seq, bool) or not isinstance(seq, int) or seq < 1 or seq > 2**62 \
                    or not isinstance(recs, list):
                m.frames.labels("malformed").inc()
                conn.send({"type": "error", "seq": seq if isinstance(seq, int) else None, "record": None,
                           "field": "seq" if not isinstance(seq, int) or isinstance(seq, bool) else "records",
                           "message": "a frame is {seq: integer >= 1, records: [record, ...]}"})
                continue
            if seq <= s.last_seq:  # a resend of what was received already: drop it, ack what is durable
                m.frames.labels("duplicate").inc()
                conn.send({"type": "ack", "durable_seq": s.durable_seq})
                continue
            if len(recs) > lim.max_records_per_frame:
                m.frames.labels("too_many_records").inc()
                conn.send({"type": "error", "seq": seq, "record": None, "field": "records",
                           "message": f"{len(recs)} records in one frame (limit {lim.max_records_per_frame})"})
                continue
            good, errors = [], []
            for i, r in enumerate(recs):
                try:
                    good.append(decode_packed(r, limits_v, sensors, vo_R))
                except RecordError as exc:
                    errors.append((i, exc))
            for i, exc in errors[:20]:
                typ = recs[i].get("type") if isinstance(recs[i], dict) else None
                conn.send({"type": "error", "seq": seq, "record": i, "record_type": typ, "field": exc.field,
                           "message": f"frame {seq} record {i} ({typ}): {exc}"})
            if errors:
                s.errors += len(errors)
                m.errors.inc(len(errors))
            if good:
                s.t_newest = max(s.t_newest, max(a[2] if a[0] == "vo" else a[1] for a in good))  # (stamp_s)
            m.frames_ok.inc()
            s.enqueue(Frame(seq, good, t_recv, errors))
    except asyncio.CancelledError:  # Connection.close ended a receive that its close could not end
        if not conn.interrupted or asyncio.current_task().uncancel() > 0:
            raise
    except Exception as exc:  # noqa: BLE001 - a broken connection ends this connection only
        log.info("session %s: connection ended: %s", s.id, exc)
    finally:
        m.connections.dec()
        if s.conn is conn:
            s.conn = None
            s.meta["last_close_code"] = conn.close_code
        conn.reader = None
        conn.closed.set()
        conn.sender.cancel()
        conn.watchdog.cancel()
        s.last_activity = time.monotonic()


# --------------------------------------------------------------------------------------------------- serve
LOOPBACK = ("127.0.0.1", "localhost", "::1")


def load_tokens(token_file: Path | None) -> tuple[str, ...]:
    from fusion.errors import ConfigError

    tokens: list[str] = []
    if token_file is not None:
        try:
            text = token_file.read_text()
        except OSError as exc:
            raise ConfigError(f"--token-file {token_file}: {exc.strerror}") from None
        tokens += [line.strip() for line in text.splitlines() if line.strip() and not line.startswith("#")]
    env = os.environ.get("FUSION_TOKENS", "")
    tokens += [t.strip() for t in env.split(",") if t.strip()]
    for t in tokens:
        if len(t) < 16:
            raise ConfigError("a token must have 16 characters or more (e.g. python -c 'import secrets; "
                              "print(secrets.token_urlsafe(24))')")
    return tuple(dict.fromkeys(tokens))


def run_server(data_dir: Path, host: str, port: int, durability: str, tokens: tuple[str, ...],
               limits: Limits = Limits(), sessions_per_process: int = 1, **uvicorn_kw) -> None:
    import uvicorn

    from fusion.errors import ConfigError

    if host not in LOOPBACK and not tokens:
        raise ConfigError(f"--host {host} is not loopback: refusing to serve without tokens "
                          "(--token-file or FUSION_TOKENS)")
    cfg = ServerConfig(Path(data_dir), tokens, durability, limits, sessions_per_process)
    app = create_app(cfg)
    uvicorn.run(app, host=host, port=port, ws_max_size=limits.max_frame_bytes, ws_per_message_deflate=False,
                ws_ping_interval=20.0,
                ws_ping_timeout=20.0, log_level="warning", lifespan="on", **uvicorn_kw)

