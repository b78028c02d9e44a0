"""ROS 1 bags, ROS 2 bag folders (sqlite3 or mcap) and plain ``.mcap`` files, through ``rosbags``' AnyReader.

Specification: ``docs/ros.md``. In short:

- Topics are found by message type (``sensor_msgs/msg/Imu``, ``sensor_msgs/msg/NavSatFix``,
  ``nav_msgs/msg/Odometry``, ``geometry_msgs/msg/TwistStamped``); ``topics`` (``--topic KIND=NAME``)
  overrides the choice. Every other topic is listed in the notes and skipped.
- Time: the header stamps (``stamp="header"``) or the bag's receive time (``stamp="record"``).
- Frames (REP-103/105): world ENU -> NED, ``base_link`` FLU -> FRD. The IMU's samples are rotated into
  the body frame through ``base_link_T_imu`` (``--imu-extrinsic``, else ``/tf_static``, else identity);
  the lever-arm terms of a translated IMU (centripetal, tangential) are not corrected.
- ``Imu.orientation`` (when its covariance's first element is not -1 and the quaternion is not zero)
  becomes an ``orientation`` stream: ``ned_R_body = NED_R_ENU enu_R_imu (base_R_imu)^T FRD_R_FLU``.
- ``NavSatFix``: status -> fix quality, ENU covariance -> north/east/down sigmas, antenna lever arm from
  ``--gnss-lever-arm`` or ``/tf_static``.
- ``Odometry.twist`` / ``TwistStamped``: the linear velocity in the child (base) frame, FLU -> FRD,
  with the twist covariance's diagonal as sigmas -> a ``body_velocity`` stream.
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fusion.core.frames import FRD_R_FLU, NED_R_ENU, euler_zyx_to_rot, quat_wxyz_to_rot, rot_to_quat_wxyz
from fusion.core.measurements import (BodyVelocityStream, FixQuality, GnssStream, ImuStream, OrientationStream,
                                      Recording)
from fusion.errors import DataError
from fusion.tools.dataset import Dataset, DatasetMeta, HeadingReference, Sensor

IMU_TYPES = ("sensor_msgs/msg/Imu",)
GNSS_TYPES = ("sensor_msgs/msg/NavSatFix", "gps_common/msg/GPSFix")  # the same field names for what is read
ODOM_TYPES = ("nav_msgs/msg/Odometry", "geometry_msgs/msg/TwistStamped")
CAMERA_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
INFO_TYPES = ("sensor_msgs/msg/CameraInfo",)
TF_TYPES = ("tf2_msgs/msg/TFMessage",)
KINDS = {"imu": IMU_TYPES, "gnss": GNSS_TYPES, "odom": ODOM_TYPES, "camera": CAMERA_TYPES}
ENCODINGS = {"mono8": (np.uint8, 1), "8UC1": (np.uint8, 1), "bgr8": (np.uint8, 3), "rgb8": (np.uint8, 3),
             "mono16": (np.uint16, 1), "16UC1": (np.uint16, 1), "bgra8": (np.uint8, 4), "rgba8": (np.uint8, 4)}
# NavSatStatus.status -> NMEA quality: NO_FIX -1 -> invalid, FIX 0 -> GPS, SBAS 1 -> DGPS, GBAS 2 -> RTK fixed
# (drivers such as ublox_gps report an RTK-fixed solution as GBAS_FIX)
NAVSAT_STATUS = {-1: FixQuality.INVALID, 0: FixQuality.GPS, 1: FixQuality.DGPS, 2: FixQuality.RTK_FIXED}


@dataclass
class RosbagOptions:
    topics: dict[str, str] = field(default_factory=dict)  # kind -> topic name
    stamp: str = "header"  # header | record
    imu_extrinsic: str | None = None  # "x y z yaw pitch roll" or "x y z qx qy qz qw" (static_transform_publisher)
    gnss_lever_arm: str | None = None  # "x y z" in base_link (FLU) [m]
    base_frame: str = "base_link"
    heading_reference: HeadingReference = HeadingReference.TRUE
    declination_deg: float = 0.0


def parse_transform(text: str, what: str) -> tuple[np.ndarray, np.ndarray]:
    """``x y z yaw pitch roll`` (radians, ``R = Rz(yaw) Ry(pitch) Rx(roll)``, static_transform_publisher's
    old form) or ``x y z qx qy qz qw``: the child frame's pose in the parent -> (t, parent_R_child)."""
    try:
        v = [float(x) for x in text.replace(",", " ").split()]
    except ValueError:
        raise DataError.at(what, None, None, f"not numbers: {text!r}") from None
    if len(v) == 6:
        return np.array(v[:3]), euler_zyx_to_rot(v[3], v[4], v[5])
    if len(v) == 7:
        q = np.array([v[6], v[3], v[4], v[5]])
        n = np.linalg.norm(q)
        if not n > 0:
            raise DataError.at(what, None, None, "zero quaternion")
        return np.array(v[:3]), quat_wxyz_to_rot(q / n)
    raise DataError.at(what, None, None, f"expected 'x y z yaw pitch roll' or 'x y z qx qy qz qw', got {len(v)} numbers")


def _stamp(msg) -> float:
    s = msg.header.stamp
    return float(s.sec) + float(s.nanosec) * 1e-9


def _q_wxyz(q) -> np.ndarray:
    return np.array([q.w, q.x, q.y, q.z], float)


@contextmanager
def open_bag(path: Path) -> Iterator:
    """An open AnyReader on a ROS 1 bag, a ROS 2 folder or a plain ``.mcap`` file (wrapped in a temporary
    ROS 2 folder: rosbags reads MCAP through a folder's ``metadata.yaml``)."""
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    if not path.exists():
        raise DataError.at(path, None, None, "bag not found")
    with tempfile.TemporaryDirectory(prefix="fusion-mcap-") as tmp:
        target = path
        if path.is_file() and path.suffix == ".mcap":
            target = _wrap_mcap(path, Path(tmp))
        elif path.is_file() and path.suffix != ".bag":
            raise DataError.at(path, None, None, "not a ROS bag (expected a .bag file, a ROS 2 bag folder or a .mcap file)")
        try:
            # ROS 2 bags without embedded definitions (old sqlite3 ones) fall back to Humble's types; ROS 1
            # bags always carry theirs (Stores.LATEST is a ROS 2 store, not a fallback for ROS 1).
            store = get_typestore(Stores.ROS2_HUMBLE) if target.is_dir() else None
            reader = AnyReader([target], default_typestore=store)
            reader.open()
        except (AnyReaderError, FileNotFoundError, OSError, ValueError, KeyError, AssertionError) as exc:
            msg = " ".join(str(a) for a in exc.args) or type(exc).__name__
            raise DataError.at(path, None, None, f"not a readable ROS bag: {msg}") from None
        try:
            yield reader
        finally:
            reader.close()


def _wrap_mcap(path: Path, tmp: Path) -> Path:
    import yaml
    from rosbags.rosbag2.errors import ReaderError
    from rosbags.rosbag2.storage_mcap import McapReader

    folder = tmp / path.stem
    folder.mkdir()
    (folder / path.name).symlink_to(path.resolve())
    r = McapReader(folder / path.name)
    try:
        r.open()
    except (ReaderError, OSError, ValueError, AssertionError) as exc:
        raise DataError.at(path, None, None, f"not a readable MCAP file: {' '.join(map(str, exc.args))}") from None
    try:
        m = r.metadata
        topics = [{"topic_metadata": {"name": c.topic, "type": c.msgtype, "serialization_format": "cdr",
                                      "offered_qos_profiles": ""}, "message_count": c.msgcount}
                  for c in r.connections]
        meta = {"rosbag2_bagfile_information": {
            "version": 8, "storage_identifier": "mcap", "relative_file_paths": [path.name],
            "duration": {"nanoseconds": max(m.duration, 0)}, "starting_time": {"nanoseconds_since_epoch": m.start_time},
            "message_count": m.message_count, "topics_with_message_count": topics,
            "compression_format": "", "compression_mode": "", "files": [], "custom_data": {}, "ros_distro": ""}}
    finally:
        r.close()
    (folder / "metadata.yaml").write_text(yaml.safe_dump(meta))
    return folder


def _tf_static(reader) -> dict[str, tuple[str, np.ndarray, np.ndarray]]:
    """child frame -> (parent, translation, parent_R_child) from ``/tf_static``."""
    out: dict[str, tuple[str, np.ndarray, np.ndarray]] = {}
    conns = [c for c in reader.connections if c.msgtype in TF_TYPES and c.topic == "/tf_static"]
    if not conns:  # an empty selection would mean "every connection"
        return out
    for conn, _, raw in reader.messages(connections=conns):
        msg = reader.deserialize(raw, conn.msgtype)
        for tr in msg.transforms:
            t = tr.transform.translation
            out[tr.child_frame_id.lstrip("/")] = (tr.header.frame_id.lstrip("/"), np.array([t.x, t.y, t.z]),
                                                  quat_wxyz_to_rot(_q_wxyz(tr.transform.rotation)))
    return out


def _chain(tf: dict, base: str, frame: str) -> tuple[np.ndarray, np.ndarray] | None:
    """base_T_frame by walking ``frame`` up to ``base`` through the static transforms (None if not linked)."""
    t, R = np.zeros(3), np.eye(3)
    f, seen = frame.lstrip("/"), set()
    while f != base:
        if f not in tf or f in seen:
            return None
        seen.add(f)
        parent, tp, Rp = tf[f]
        t, R = tp + Rp @ t, Rp @ R
        f = parent
    return t, R


def _pick(reader, kind: str, opts: RosbagOptions, path: Path):
    """The connections of the topic used for ``kind`` (the override, else the first topic of a matching type
    with the most messages)."""
    types = KINDS[kind]
    by_topic: dict[str, list] = {}
    for c in reader.connections:
        by_topic.setdefault(c.topic, []).append(c)
    if kind in opts.topics:
        name = opts.topics[kind]
        if name not in by_topic:
            raise DataError.at(path, None, f"--topic {kind}", f"topic {name} is not in the bag "
                               f"(topics: {', '.join(sorted(by_topic))})")
        typ = by_topic[name][0].msgtype
        if typ not in types:
            raise DataError.at(path, None, f"--topic {kind}", f"topic {name} has type {typ}; {kind} needs "
                               + " or ".join(types))
        return name, by_topic[name]
    cands = [(sum(c.msgcount for c in cs), name) for name, cs in by_topic.items() if cs[0].msgtype in types]
    if not cands:
        return None, []
    _, name = max(cands)
    return name, by_topic[name]


def convert(src: str | Path, opts: RosbagOptions | None = None) -> tuple[Dataset, list[str]]:
    opts = opts or RosbagOptions()
    path = Path(src)
    if opts.stamp not in ("header", "record"):
        raise DataError.at(path, None, "--stamp", f"expected header or record, got {opts.stamp!r}")
    notes: list[str] = []
    with open_bag(path) as reader:
        chosen = {k: _pick(reader, k, opts, path) for k in KINDS}
        imu_topic, imu_conns = chosen["imu"]
        if imu_topic is None:
            raise DataError.at(path, None, None, "no sensor_msgs/Imu topic in the bag (topics: "
                               + ", ".join(sorted({f"{c.topic} [{c.msgtype}]" for c in reader.connections})) + ")")
        info_conns = []
        cam_topic = chosen["camera"][0]
        if cam_topic:  # its CameraInfo: <namespace>/camera_info, else the only CameraInfo topic
            infos = [c for c in reader.connections if c.msgtype in INFO_TYPES]
            ns = cam_topic.rsplit("/", 1)[0]
            same = [c for c in infos if c.topic.rsplit("/", 1)[0] == ns]
            info_conns = same or (infos if len({c.topic for c in infos}) == 1 else [])
        used = {name for name, _ in chosen.values() if name} | {"/tf_static"} | {c.topic for c in info_conns}
        skipped = sorted({f"{c.topic} [{c.msgtype}]" for c in reader.connections if c.topic not in used})
        if skipped:
            notes.append("skipped topics: " + ", ".join(skipped))
        tf = _tf_static(reader)
        info = None
        if info_conns:
            for conn, _, raw in reader.messages(connections=info_conns):
                info = reader.deserialize(raw, conn.msgtype)
                break
        rows: dict[str, list] = {k: [] for k in KINDS}
        frames: dict[str, str] = {}
        kind_of = {c.id: k for k, (_, cs) in chosen.items() for c in cs}
        conns = [c for _, cs in chosen.values() for c in cs]
        try:
            for conn, t_rec, raw in reader.messages(connections=conns):
                kind = kind_of[conn.id]
                msg = reader.deserialize(raw, conn.msgtype)
                t = _stamp(msg) if opts.stamp == "header" else t_rec * 1e-9
                frames.setdefault(kind, msg.header.frame_id.lstrip("/"))
                if kind == "camera":  # keep the bytes only (decoded when the dataset is written)
                    msg = (msg.format if conn.msgtype.endswith("CompressedImage") else
                           (msg.encoding, int(msg.height), int(msg.width), int(msg.step)), bytes(msg.data))
                rows[kind].append((t, conn.msgtype, msg))
        except Exception as exc:  # rosbags raises several unrelated types on damaged chunks
            if isinstance(exc, DataError):
                raise
            raise DataError.at(path, None, None, f"cannot read the bag's messages: {type(exc).__name__}: {exc}") from None

    def extrinsic(kind: str, option: str | None, flag: str) -> tuple[np.ndarray, np.ndarray, str]:
        if option:
            t, R = parse_transform(option, flag)
            return t, R, f"{flag} {option!r}"
        frame = frames.get(kind, "")
        if frame and frame != opts.base_frame:
            found = _chain(tf, opts.base_frame, frame)
            if found is not None:
                return found[0], found[1], f"/tf_static {opts.base_frame} -> {frame}"
            notes.append(f"{kind}: frame {frame!r} is not linked to {opts.base_frame!r} in /tf_static; identity used")
        return np.zeros(3), np.eye(3), "identity"

    sensors: list[Sensor] = []
    streams = {}
    # ------------------------------------------------------------------------------------------------- IMU
    t_imu, base_R_imu, how = extrinsic("imu", opts.imu_extrinsic, "--imu-extrinsic")
    frd_R_imu = FRD_R_FLU @ base_R_imu
    t, keep = _times([r[0] for r in rows["imu"]], "imu", notes)
    imu_msgs = [rows["imu"][i][2] for i in keep]
    acc = np.array([[m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z] for m in imu_msgs])
    gyr = np.array([[m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z] for m in imu_msgs])
    streams["imu0"] = ImuStream(t, acc @ frd_R_imu.T, gyr @ frd_R_imu.T, sensor_id="imu0")
    sensors.append(Sensor(id="imu0", kind="imu", file="imu.csv",
                          description=f"{imu_topic}; base_link_T_imu from {how}, rotated into FRD body axes"))
    notes.append(f"imu: {imu_topic}, base_link_T_imu from {how} (translation {np.round(t_imu, 4).tolist()} m: "
                 "lever-arm terms not corrected)")
    has_q = np.array([m.orientation_covariance[0] != -1.0 and abs(_q_wxyz(m.orientation)).sum() > 0 for m in imu_msgs])
    if has_q.any():
        sel = np.flatnonzero(has_q)
        enu_R_imu = np.stack([quat_wxyz_to_rot(_q_wxyz(imu_msgs[i].orientation) / np.linalg.norm(_q_wxyz(imu_msgs[i].orientation)))
                              for i in sel])
        imu_R_frd = base_R_imu.T @ FRD_R_FLU  # FRD_R_FLU is its own inverse
        ned_R_body = NED_R_ENU @ enu_R_imu @ imu_R_frd
        q = np.stack([rot_to_quat_wxyz(R) for R in ned_R_body])
        q *= np.where(q[:, :1] < 0, -1.0, 1.0)
        cov = np.array([imu_msgs[i].orientation_covariance for i in sel], float).reshape(-1, 3, 3)
        var = np.diagonal(cov, axis1=1, axis2=2)
        sig = np.where(var > 0, np.sqrt(np.abs(var)), np.nan)
        streams["ahrs0"] = OrientationStream(t[sel], q, sig, sensor_id="ahrs0")
        sensors.append(Sensor(id="ahrs0", kind="orientation", file="orientation.csv",
                              heading_reference=opts.heading_reference, declination_deg=opts.declination_deg,
                              description=f"{imu_topic} orientation, in FRD body axes"))
    # ------------------------------------------------------------------------------------------------ GNSS
    gnss_topic = chosen["gnss"][0]
    if rows["gnss"]:
        arm_opt = None
        if opts.gnss_lever_arm:
            try:
                arm_opt = np.array([float(x) for x in opts.gnss_lever_arm.replace(",", " ").split()])
            except ValueError:
                arm_opt = np.zeros(0)
            if arm_opt.shape != (3,):
                raise DataError.at("--gnss-lever-arm", None, None, f"expected 'x y z' [m], got {opts.gnss_lever_arm!r}")
            arm_flu, how = arm_opt, "--gnss-lever-arm"
        else:
            arm_flu, _, how = extrinsic("gnss", None, "--gnss-lever-arm")
        finite = [r for r in rows["gnss"] if np.isfinite([r[2].latitude, r[2].longitude, r[2].altitude]).all()]
        if len(finite) < len(rows["gnss"]):  # NO_FIX messages often carry NaN positions
            notes.append(f"gnss: {len(rows['gnss']) - len(finite)} fixes without a finite position dropped")
        rows["gnss"] = finite
    if rows["gnss"]:
        t, keep = _times([r[0] for r in rows["gnss"]], "gnss", notes)
        g = [rows["gnss"][i][2] for i in keep]
        fq = np.array([int(NAVSAT_STATUS.get(int(m.status.status), FixQuality.GPS)) for m in g])
        cov = np.array([m.position_covariance for m in g], float).reshape(-1, 9)
        known = np.array([int(m.position_covariance_type) > 0 for m in g])
        sig = np.sqrt(np.abs(cov[:, [4, 0, 8]]))  # ENU covariance: north = y, east = x, down = z
        sig[~known] = np.nan
        streams["gnss0"] = GnssStream(t, np.array([m.latitude for m in g]), np.array([m.longitude for m in g]),
                                      np.array([m.altitude for m in g]), fq, sigma_ned_m=sig, sensor_id="gnss0")
        sensors.append(Sensor(id="gnss0", kind="gnss", file="gnss.csv", lever_arm_m=tuple((FRD_R_FLU @ arm_flu).tolist()),
                              description=f"{gnss_topic}; lever arm from {how}"))
    # ------------------------------------------------------------------------------------------ odometry
    odom_topic = chosen["odom"][0]
    if rows["odom"]:
        t, keep = _times([r[0] for r in rows["odom"]], "odom", notes)
        v, s, op, oq = [], [], [], []
        for i in keep:
            _, typ, m = rows["odom"][i]
            tw = m.twist.twist if typ == "nav_msgs/msg/Odometry" else m.twist
            v.append([tw.linear.x, tw.linear.y, tw.linear.z])
            op.append(np.full(3, np.nan))
            oq.append(np.full(4, np.nan))
            if typ == "nav_msgs/msg/Odometry":
                d = np.asarray(m.twist.covariance, float).reshape(6, 6).diagonal()[:3]
                s.append(np.where(d > 0, np.sqrt(np.abs(d)), np.nan))
                # the pose in the odom frame (REP-105: ENU-like, arbitrary origin and yaw) -> NED / FRD
                pp, qq = m.pose.pose.position, m.pose.pose.orientation
                q = np.array([qq.w, qq.x, qq.y, qq.z], float)
                if np.linalg.norm(q) > 0.5:
                    op[-1] = NED_R_ENU @ np.array([pp.x, pp.y, pp.z], float)
                    oq[-1] = rot_to_quat_wxyz(NED_R_ENU @ quat_wxyz_to_rot(q / np.linalg.norm(q)) @ FRD_R_FLU)
            else:
                s.append(np.full(3, np.nan))
        streams["odom0"] = BodyVelocityStream(t, np.array(v) @ FRD_R_FLU.T, np.array(s), sensor_id="odom0",
                                              odom_p_m=np.array(op), odom_q_wxyz=np.array(oq))
        sensors.append(Sensor(id="odom0", kind="body_velocity", file="body_velocity.csv",
                              description=f"{odom_topic} twist (child frame = {opts.base_frame}), FLU -> FRD; "
                              "pose (odom frame) ENU/FLU -> NED/FRD"))
    texts, producers = {}, []
    if rows["camera"]:
        if info is None:
            notes.append(f"camera: {cam_topic} has no sensor_msgs/CameraInfo topic: its images are skipped "
                         "(a camera needs a calibration)")
        else:
            _camera(rows["camera"], info, cam_topic, extrinsic, notes, sensors, streams, texts, producers)
    meta = DatasetMeta(name=path.stem or path.name, source=f"rosbag {path.name}",
                       master_clock="gnss" if "gnss0" in streams else "imu", sensors=sensors,
                       notes={"rosbag_stamp": opts.stamp, "rosbag_notes": "; ".join(notes)})
    return Dataset(meta, Recording(streams), texts=texts, producers=producers), notes


def _camera(rows, info, topic, extrinsic, notes, sensors, streams, texts, producers) -> None:
    """``cam0``: the frames as PNG files (written by a producer), the calibration from CameraInfo (plumb_bob
    / rational_polynomial's first five), ``body_T_sensor`` from the camera (optical) frame's transform."""
    from calibration.camera_model import CameraModel, format_camera_yaml
    from fusion.core.measurements import CameraStream
    from fusion.tools.dataset import Transform

    t, keep = _times([r[0] for r in rows], "camera", notes)
    K = np.asarray(info.k if hasattr(info, "k") else info.K, float).reshape(3, 3)
    D = np.asarray(info.d if hasattr(info, "d") else info.D, float)
    dist = np.zeros(5)
    dist[:min(len(D), 5)] = D[:5]
    texts["cam0_calibration.yaml"] = format_camera_yaml(CameraModel(K, dist, int(info.width), int(info.height)))
    trans, base_R_cam, how = extrinsic("camera", None, "/tf_static")
    q = rot_to_quat_wxyz(FRD_R_FLU @ base_R_cam) if how != "identity" else np.array([1.0, 0, 0, 0])
    paths = np.array([f"cam0/{i:06d}.png" for i in range(len(keep))], dtype=object)
    frames = [rows[i][2] for i in keep]

    def produce(folder: Path) -> None:
        import cv2

        (folder / "cam0").mkdir(parents=True, exist_ok=True)
        for rel, (fmt, data) in zip(paths, frames):
            if isinstance(fmt, str):  # CompressedImage
                img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
                if img is None:
                    raise DataError.at(topic, None, "data", f"cannot decode a {fmt!r} image")
            else:
                enc, h, w, step = fmt
                if enc not in ENCODINGS:
                    raise DataError.at(topic, None, "encoding", f"unsupported image encoding {enc!r}")
                dtype, ch = ENCODINGS[enc]
                row = np.frombuffer(data, np.uint8).reshape(h, step)[:, : w * ch * np.dtype(dtype).itemsize]
                img = row.view(dtype).reshape(h, w, ch) if ch > 1 else row.view(dtype).reshape(h, w)
                if enc.startswith("rgb"):
                    img = img[..., [2, 1, 0, 3][:ch]]
            cv2.imwrite(str(folder / rel), img)

    producers.append(produce)
    sensors.append(Sensor(id="cam0", kind="camera", file="cam0.csv", calibration="cam0_calibration.yaml",
                          body_T_sensor=Transform(translation_m=tuple((FRD_R_FLU @ trans).tolist()),
                                                  quat_wxyz=tuple((q / np.linalg.norm(q)).tolist())),
                          description=f"{topic}; extrinsic from {how}"))
    streams["cam0"] = CameraStream(t, paths, camera_id="cam0")


def _times(t: list[float], kind: str, notes: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Times sorted, duplicates dropped (the format needs strictly increasing times): (times, kept rows)."""
    a = np.asarray(t, float)
    order = np.argsort(a, kind="stable")
    a_sorted = a[order]
    keep = np.concatenate([[True], np.diff(a_sorted) > 0]) if len(a) else np.zeros(0, bool)
    dropped = int((~keep).sum())
    if (np.diff(a) < 0).any():
        notes.append(f"{kind}: messages out of stamp order were sorted")
    if dropped:
        notes.append(f"{kind}: {dropped} messages with a repeated stamp dropped")
    if len(a) and not math.isfinite(float(a_sorted[-1])):
        raise DataError.at(kind, None, "stamp", "non-finite stamp")
    return a_sorted[keep], order[keep]
