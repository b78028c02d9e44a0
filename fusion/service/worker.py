"""The estimators of the service's sessions, in processes of their own (the event loop is never blocked by an
estimator step, and a crash, even inside GTSAM, never takes the server down).

A process hosts up to ``--sessions-per-process`` sessions (:class:`Host`; one by default). A session whose
process dies is replayed from its log into a process of its own (the server's ``Session._rehome``), so a
crash delays the sessions of that process and loses nothing; if the session's own process dies too, that
session alone fails.

The parent sends ``(session, command, args)`` over a pipe and gets one reply per command, in order. Processes
are forked from a forkserver that has already imported the estimators, so a new one starts in milliseconds
and shares their code pages.

**Garbage collection.** CPython's full collection walks every object the process tracks, and a session's
grow with its length (a live session's record of each measurement, for its result; before sessions were
live, its state for each keyframe): 16 sessions' took 57-104 ms to walk after a minute, growing with their
length, and every session of the process waits for it. So the
automatic full collection is off in these processes (the young generations are still collected as
usual), and :class:`_Collector` runs it between frames, about once a second, then freezes what survived
(``gc.freeze``): each run walks only what was made since the last one (a few milliseconds for 16 sessions,
however long they run: ``scripts/bench.py worker_gc``). What is frozen is never collected again, so it must not become cyclic
garbage later: a session let go is freed by reference counting (the session cores hold no reference cycle;
``tests/test_service_gc.py``), and when one is not, its release unfreezes and collects everything once.
The forkserver freezes its imports (``fusion.service._frozen``, preloaded last), so that the processes
forked from it share those pages instead of copying them on the first collection.
"""

from __future__ import annotations

import asyncio
import collections
import gc
import math
import multiprocessing as mp
import os
import pickle
import struct
import time
import traceback
import weakref
from pathlib import Path

import numpy as np

from fusion.core.rows import GrowingRows

_CTX = None
_TRACK = (1, 3, 4, 3)  # a trajectory row: t, position, quaternion w x y z, velocity
_NICE = 15  # the workers' niceness above the server's (weight 36 against 1024: the event loop wins)


def context():
    global _CTX
    if _CTX is None:
        _CTX = mp.get_context("forkserver")
        _CTX.set_forkserver_preload(["fusion.service.worker", "fusion.estimation.session",
                                     "fusion.estimation.session.graph", "fusion.estimation.session.ekf",
                                     "fusion.tools.pipeline", "gtsam", "fusion.service._frozen"])
    return _CTX


def estimate_msg(e, seq: int) -> dict:
    h = e.health
    # (tolist: the same floats as float() of each element, without a numpy scalar per number)
    return {"type": str(e.kind), "seq": seq, "t": e.t, "p_ned": _floats(e.ned_p_body),
            "v_ned": _floats(e.ned_v_body), "q_wxyz": _floats(e.ned_q_body), "doc_state": _floats(e.doc_state),
            "doc_cov": None if e.doc_cov is None else _floats(np.asarray(e.doc_cov).ravel()),
            "health": health_msg(h)}


def _floats(v) -> list[float]:
    return np.asarray(v, dtype=float).ravel().tolist()


def _f(x: float) -> float | None:
    return None if not math.isfinite(x) else float(x)


def health_msg(h) -> dict:
    return {"state": str(h.state), "reasons": list(h.reasons), "t": _f(h.t),
            "since_gnss_s": _f(h.since_gnss_s), "sigma_h_m": _f(h.sigma_h_m)}


class _State:
    def __init__(self, estimator: str, cfg_json: str, setup: dict, estimates_hz: float = 0.0) -> None:
        from fusion.config import Config

        self.estimator = estimator
        self.period_s = 1.0 / estimates_hz if estimates_hz and estimates_hz > 0 else 0.0
        self.cfg = Config.model_validate_json(cfg_json)
        self.setup_d = setup
        self.segment = 0
        self.new_session()

    def setup(self):
        from fusion.core.geodesy import Datum
        from fusion.estimation.session.setup import ImuNoiseMeta, SensorSetup

        s = self.setup_d
        d = s.get("datum")
        # the camera's VO arrives in the axes of a forward optical camera (records.decode rotates it): the
        # default extrinsic, as for the session folder's dataset (which has no camera sensor)
        return SensorSetup(s.get("name") or "session", s.get("imu_id") or "imu0",
                           ImuNoiseMeta(**s["imu_noise"]) if s.get("imu_noise") else None, s.get("gnss_id"),
                           tuple(s.get("gnss_lever_arm_m") or (0.0, 0.0, 0.0)), s.get("wheel_id"),
                           s.get("vo_position_id"), s.get("camera_id"), datum=Datum(**d) if d else None,
                           orientation_id=s.get("orientation_id"),
                           orientation_magnetic=s.get("orientation_heading_reference") == "magnetic",
                           declination_rad=float(np.radians(s.get("orientation_declination_deg") or 0.0)),
                           body_velocity_id=s.get("body_velocity_id"))

    def new_session(self, pose: dict | None = None) -> None:
        from fusion.estimation.session import open_session

        self.session = open_session(self.estimator, self.cfg, setup=self.setup(), datum=self._datum(), live=True)
        # the trajectories GET .../trajectory serves, as rows (88 bytes an estimate, not the estimate object)
        self.filtered = GrowingRows(_TRACK)
        self.smoothed = GrowingRows(_TRACK)
        self.failed = ""
        self.health = None
        self.records = 0
        self.t_min = -math.inf
        self.next_msg_t = -math.inf  # the next filtered estimate sent is the first at or after this time
        if pose is not None:
            self._set_pose(pose)

    def _datum(self):
        from fusion.core.geodesy import Datum

        d = getattr(self, "datum_d", None) or self.setup_d.get("datum")
        return Datum(**d) if d else None

    @property
    def datum_d(self) -> dict | None:
        s = getattr(self, "session", None)
        d = getattr(getattr(s, "pre", None), "datum", None)
        return None if d is None else {"lat_deg": d.lat_deg, "lon_deg": d.lon_deg, "alt_m": d.alt_m}

    def _set_pose(self, pose: dict) -> None:
        """Start the new segment at a given state instead of initialising from the data."""
        from fusion.core.frames import quat_wxyz_to_rot
        from fusion.estimation.init import InitialState

        t = float(pose["t"])
        init = InitialState(t, np.asarray(pose["p_ned"], float), np.asarray(pose.get("v_ned") or (0, 0, 0), float),
                            quat_wxyz_to_rot(np.asarray(pose["q_wxyz"], float)),
                            np.full(3, float(pose.get("sigma_p_m", 1.0))),
                            np.full(3, float(pose.get("sigma_v_mps", 0.5))),
                            np.full(3, math.radians(float(pose.get("sigma_att_deg", 2.0)))), "set_pose")
        self.session.start_at(init)
        self.t_min = t

    # ------------------------------------------------------------------------------------------ commands
    def push(self, frames: list[tuple[int, list]]) -> dict:
        """Frames of records in the log's list form (:func:`fusion.service.log.pack_record`); the estimate
        messages they produced, and health changes."""
        from fusion.service.log import unpack_record

        out: list[dict] = []
        for seq, packed in frames:
            for a in packed:
                r = unpack_record(a)
                self.records += 1
                if self.failed or r.stamp_s < self.t_min:
                    continue
                try:
                    est = self.session.push(r)
                except Exception as exc:  # noqa: BLE001 - the session degrades, the server goes on
                    self.failed = f"{type(exc).__name__}: {exc}"
                    out.append({"type": "health", "state": "LOST", "reasons": [f"estimator failed: {self.failed}"]})
                    break
                for e in est:
                    if str(e.kind) != "filtered":
                        self.smoothed.append(e.t, e.ned_p_body, e.ned_q_body, e.ned_v_body)
                        out.append(estimate_msg(e, seq))
                        continue
                    self.filtered.append(e.t, e.ned_p_body, e.ned_q_body, e.ned_v_body)
                    if e.t >= self.next_msg_t:  # at most estimates_hz messages per second of sensor time
                        out.append(estimate_msg(e, seq))
                        self.next_msg_t = e.t + self.period_s - 1e-6 if self.period_s else -math.inf
                    if self.health is None or e.health.state != self.health.state \
                            or e.health.reasons != self.health.reasons:
                        self.health = e.health
                        out.append({"type": "health", "seq": seq, **health_msg(e.health)})
        return {"messages": out, "failed": self.failed}

    def work_ahead(self) -> bool:
        """The session's work ahead (:meth:`SessionBase.work_ahead`), between commands: an exception here is
        dropped, since the same work is done again in the next push, which reports it."""
        if self.failed:
            return False
        try:
            return self.session.work_ahead()
        except Exception:  # noqa: BLE001
            return False

    def push_wire(self, bodies: list[bytes]) -> dict:
        """:meth:`push` of frames given as their log entries' msgpack payloads (``{k: f, seq, r}``, what the
        server wrote to the log), its messages as the server sends them: each msgpack-encoded here (the
        server writes the bytes as they are), ``filtered`` named ``estimate``, the last carrying
        ``estimated_seq`` (the last frame's); with the counts the server's metrics need."""
        import msgpack

        frames = []
        for b in bodies:
            e = msgpack.unpackb(b, raw=False)
            frames.append((e["seq"], e["r"]))
        res = self.push(frames)
        msgs, nf, ns = res["messages"], 0, 0
        for msg in msgs:
            t = msg["type"]
            if t == "filtered":
                msg["type"] = "estimate"
                nf += 1
            elif t == "smoothed":
                ns += 1
        if msgs:
            msgs[-1]["estimated_seq"] = frames[-1][0]
        return {"wire": [msgpack.packb(m, use_bin_type=True) for m in msgs], "failed": res["failed"],
                "filtered": nf, "smoothed": ns}

    def trajectory(self, kind: str, fmt: str) -> str:
        from fusion.estimation.result import Trajectory
        from fusion.tools.outputs import trajectory_table
        from fusion.tools.tum import format_tum

        t, p, q, v = (self.filtered if kind == "filtered" else self.smoothed).columns()
        if fmt == "tum":
            return format_tum(t, p, q)
        return trajectory_table(Trajectory(kind, t, p, q, v, None, kind == "filtered"))

    def status(self) -> dict:
        h = self.session.health()
        return {"records": self.records, "filtered": len(self.filtered), "smoothed": len(self.smoothed),
                "failed": self.failed, "health": health_msg(h), "datum": self.datum_d, "segment": self.segment}

    def finish(self, folder: str, final: str) -> dict:
        """The session's result into ``folder/result`` (``final`` names the final smoothing: when it is the
        session's own estimator, the result is also the final one; otherwise the caller runs
        :func:`final_smoothing`, in a process of its own, so the other sessions of this one wait for nothing)."""
        from fusion.errors import FusionError

        folder_p = Path(folder)
        out = {"notes": [], "result": None, "final": None}
        try:
            res = self.session.finish()
            res.info.update({"dataset": folder_p.name, "service": True})
            res.write(folder_p / "result", force=True)
            out["result"] = "result"
            out["notes"] += res.notes
        except FusionError as exc:
            out["notes"].append(f"{self.estimator}: {exc}")
        except Exception as exc:  # noqa: BLE001
            out["notes"].append(f"{self.estimator}: failed at finish: {type(exc).__name__}: {exc}")
        if final == self.estimator and out["result"]:
            out["final"] = "result"
        return out


def final_smoothing(folder: str, final: str, cfg_json: str) -> dict:
    """The final smoothing (``final``: isam2 or batch) over the session folder's dataset into ``folder/final``."""
    from fusion.config import Config
    from fusion.tools.pipeline import run_dataset

    out = {"notes": [], "final": None}
    try:
        fin = run_dataset(Path(folder), final, Config.model_validate_json(cfg_json))
        fin.write(Path(folder) / "final", force=True)
        out["final"] = "final"
        out["notes"] += [f"final {final}: {n}" for n in fin.notes]
    except Exception as exc:  # noqa: BLE001
        out["notes"].append(f"final {final}: {type(exc).__name__}: {exc}")
    return out


class _Collector:
    """The estimator process's full garbage collections, between frames (module docstring)."""

    INTERVAL_S = 1.0  # between two runs while the process has time between frames
    BUSY_S = 5.0  # and at most this long between two when it has none (what one run walks stays bounded)

    def __init__(self) -> None:
        self.last = time.monotonic()
        self.full = 0  # the fallbacks: everything unfrozen and collected, for a session not freed at release
        self.released: list[weakref.ref] = []

    def install(self) -> None:
        """Automatic full collections off; the young generations as CPython sets them."""
        g0, g1, _ = gc.get_threshold()
        gc.set_threshold(g0, g1, 2**31 - 1)  # (a full collection after 2^31 young ones: never)

    def due(self, idle: bool) -> bool:
        return time.monotonic() - self.last >= (self.INTERVAL_S if idle else self.BUSY_S)

    def run(self) -> None:
        """A full collection of what is not frozen, then its survivors frozen."""
        gc.collect()
        gc.freeze()
        self.last = time.monotonic()

    def release(self, obj) -> None:
        """``obj`` (a session core) is let go by its owner now: checked at the next :meth:`check`."""
        self.released.append(weakref.ref(obj))

    def check(self) -> None:
        """The sessions let go since the last check must be gone by reference counting. One that is not (a
        reference cycle in it, possibly frozen: never collected) is collected with everything else: the
        frozen objects unfrozen, a full collection, frozen again."""
        alive = [w for w in self.released if w() is not None]
        self.released = []
        if alive:
            gc.unfreeze()
            self.run()
            self.full += 1


def serve(conn) -> None:
    """The host process's loop: ``(session, command, args)`` in, ``("ok", value)`` or ``("error", text)`` out.
    ``open`` makes a session's state, ``drop`` forgets it, ``final`` runs :func:`final_smoothing`; every other
    command goes to the session's :class:`_State`. An exception answers its own command only."""
    import os

    try:  # estimation yields to the event loop: a durable ack never waits behind an estimator step
        os.nice(_NICE)
    except OSError:
        pass
    states: dict[str, _State] = {}
    ahead: dict[str, None] = {}  # sessions that pushed since their last work_ahead, oldest first
    collector = _Collector()
    collector.install()
    conn.send(("ok", None))
    while True:
        while ahead and not conn.poll(0):  # (nothing waits: the next pushes' work, session by session)
            first = next(iter(ahead))
            del ahead[first]
            if first in states:
                states[first].work_ahead()
        if collector.released:
            collector.check()
        if collector.due(idle=not conn.poll(0)):
            collector.run()
        try:
            sid, cmd, args = conn.recv()
        except (EOFError, OSError):
            return
        try:
            if cmd == "stop":
                conn.send(("ok", None))
                return
            val = _command(states, ahead, collector, sid, cmd, args)
            conn.send(("ok", val))
        except Exception as exc:  # noqa: BLE001
            conn.send(("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=3)}"))
        val = None


def _command(states: dict, ahead: dict, collector: _Collector, sid: str | None, cmd: str, args):
    """One command of :func:`serve`, its reply's value. (A function of its own: its locals are gone when it
    returns, so nothing of the loop's keeps a session that ``drop`` or ``reset`` let go, and the collector's
    check finds it freed.)"""
    if cmd == "open":
        old = states.get(sid)
        states[sid] = _State(*args)
        if old is not None:
            collector.release(old.session)
        return None
    if cmd == "drop":
        gone = states.pop(sid, None)
        if gone is not None:
            collector.release(gone.session)
        return gone is not None
    if cmd == "final":
        return final_smoothing(*args)
    if cmd == "stats":  # (the process's own figures: how often a released session was not freed)
        return {"gc_full": collector.full}
    state = states.get(sid)
    if state is None:
        raise KeyError(f"session {sid} is not in this estimator process")
    if cmd == "push_wire":
        ahead[sid] = None
        return state.push_wire(args)
    if cmd == "push":
        ahead[sid] = None
        return state.push(args)
    if cmd == "reset":
        old = state.session
        state.segment += 1
        state.new_session(args)
        collector.release(old)  # (only once the new one is up: on a failure the old one goes on)
        return state.status()
    if cmd == "status":
        return state.status()
    if cmd == "trajectory":
        return state.trajectory(*args)
    if cmd == "finish":
        return state.finish(*args)
    raise ValueError(f"unknown command {cmd}")


class Host:
    """The parent's handle on one estimator process and the sessions it hosts. The constructor blocks until
    the process is up (run it in a thread); after :meth:`attach` the event loop owns the pipe: :meth:`request`
    writes a command at once and returns a future of its reply, read by a reader registered once on the pipe
    (no thread, no per-call registration). The pipe's framing is
    :class:`multiprocessing.connection.Connection`'s (a 4-byte length, a pickle), so the process's side is a
    plain ``conn.recv`` / ``conn.send``; replies come in the order of the commands."""

    def __init__(self, dedicated: bool = False) -> None:
        ctx = context()
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=serve, args=(child,), daemon=True)
        self.proc.start()
        child.close()
        self.loop = None
        self._dead = False
        self.dedicated = dedicated  # hosts one session only (a replayed one, or the final smoothing)
        self.sessions: set[str] = set()
        self.stopped = False  # by :meth:`stop` (a process that ended otherwise died)
        self.call_reply()

    @property
    def dead(self) -> bool:
        return self._dead

    def release(self, sid: str) -> None:
        """Session ``sid`` is done here: its state is dropped, and the process stops with its last session."""
        self.sessions.discard(sid)
        if self.sessions:
            if not self._dead and self.loop is not None:
                self.request(sid, "drop")
            return
        self.stop()

    def _ended(self) -> "HostDied":
        return HostDied(f"the estimator process ended (exit code {self.proc.exitcode})")

    def call_reply(self):
        try:
            status, val = self.conn.recv()
        except (EOFError, OSError):
            raise self._ended() from None
        return _reply(status, val)

    # ---------------------------------------------------------------------------------- on the event loop
    def attach(self, loop) -> None:
        if self.loop is not None:
            return
        self.loop = loop
        self.fd = self.conn.fileno()
        os.set_blocking(self.fd, False)
        self._in = bytearray()  # a reply read in part
        self._out = bytearray()  # command bytes the pipe did not take yet
        self._waiters: collections.deque = collections.deque()
        loop.add_reader(self.fd, self._readable)

    def request(self, sid: str | None, cmd: str, args=None):
        """Send session ``sid``'s command now; a future of its reply (``RuntimeError`` when the command failed,
        :class:`HostDied` when the process ended)."""
        fut = (self.loop or asyncio.get_running_loop()).create_future()  # (no loop: detached, dead or stopped)
        fut.add_done_callback(_retrieved)
        if self._dead or self.loop is None:
            fut.set_exception(self._ended())
            return fut
        body = pickle.dumps((sid, cmd, args), protocol=pickle.HIGHEST_PROTOCOL)
        n = len(body)
        self._waiters.append(fut)
        self._write((_LEN.pack(n) if n <= 0x7FFFFFFF else _LEN.pack(-1) + _BIG.pack(n)) + body)
        return fut

    def _write(self, data: bytes) -> None:
        if self._out:
            self._out += data
            return
        try:
            k = os.write(self.fd, data)
        except BlockingIOError:
            k = 0
        except OSError:  # the process is gone
            self._die()
            return
        if k < len(data):
            self._out += data[k:]
            self.loop.add_writer(self.fd, self._writable)

    def _writable(self) -> None:
        try:
            k = os.write(self.fd, self._out)
        except BlockingIOError:
            return
        except OSError:
            self._die()
            return
        del self._out[:k]
        if not self._out:
            self.loop.remove_writer(self.fd)

    def _readable(self) -> None:
        try:
            data = os.read(self.fd, 65536)  # (a larger buffer costs a page-mapped allocation per read)
        except BlockingIOError:
            return
        except OSError:
            data = b""
        if not data:
            self._die()
            return
        buf = self._in
        if not buf and len(data) >= 4:  # the common case: one whole reply in one read
            n = _LEN.unpack_from(data)[0]
            if n >= 0 and len(data) == 4 + n:
                self._deliver(pickle.loads(memoryview(data)[4:]))
                return
        buf += data
        while len(buf) >= 4:
            n, h = _LEN.unpack_from(buf)[0], 4
            if n == -1:
                if len(buf) < 12:
                    return
                n, h = _BIG.unpack_from(buf, 4)[0], 12
            if len(buf) < h + n:
                return
            obj = pickle.loads(bytes(buf[h:h + n]))
            del buf[:h + n]
            self._deliver(obj)

    def _deliver(self, reply) -> None:
        if not self._waiters:  # (nothing asked: a protocol error; the reply is dropped)
            return
        fut = self._waiters.popleft()
        if fut.done():
            return
        try:
            fut.set_result(_reply(*reply))
        except RuntimeError as exc:
            fut.set_exception(exc)

    def _die(self) -> None:
        if self._dead:
            return
        self._dead = True
        self.detach()

    def detach(self) -> None:
        """Off the event loop for good (the process ended, or :meth:`stop`): a waiting caller gets the error."""
        if self.loop is not None and not self.loop.is_closed() and not self.conn.closed:
            self.loop.remove_reader(self.fd)
            self.loop.remove_writer(self.fd)
            os.set_blocking(self.fd, True)
        self.loop = None
        for fut in getattr(self, "_waiters", ()):
            if not fut.done():
                fut.set_exception(self._ended())
        if hasattr(self, "_waiters"):
            self._waiters.clear()

    def stop(self) -> None:
        self.stopped = True
        try:
            if not self.conn.closed:
                self.detach()
            if self.proc.is_alive():
                self.conn.send((None, "stop", None))
                self.proc.join(2.0)
        except Exception:  # noqa: BLE001
            pass
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(1.0)
        self.conn.close()


class HostDied(RuntimeError):
    """The estimator process of a command ended (killed, or a crash in native code)."""


class SessionWorker:
    """A session's handle on its estimator: its state in a :class:`Host` (the interface ``Session`` uses)."""

    def __init__(self, host: Host, sid: str) -> None:
        self.host, self.sid = host, sid

    @property
    def proc(self):
        return self.host.proc

    def attach(self, loop) -> None:
        self.host.attach(loop)

    def request(self, cmd: str, args=None):
        return self.host.request(self.sid, cmd, args)

    def stop(self) -> None:
        self.host.release(self.sid)


_LEN = struct.Struct("!i")
_BIG = struct.Struct("!Q")


def _retrieved(fut) -> None:
    if not fut.cancelled():
        fut.exception()  # (a caller cancelled meanwhile does not leave it unlogged-noisy)


def _reply(status: str, val):
    if status != "ok":
        raise RuntimeError(val.splitlines()[0] if isinstance(val, str) else str(val))
    return val
