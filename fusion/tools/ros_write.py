"""ROS messages and bags through ``rosbags``' typestores and writers: the MCAP export of a run
(``fusion export --format mcap``) and the test bags. Frames follow REP-103 (ENU world, FLU body).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

ZERO9 = np.zeros(9)


def typestore(ros1: bool):
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)


class Msgs:
    """Message builders for one typestore."""

    def __init__(self, store) -> None:
        self.store = store
        T = store.types
        self.Header, self.Time = T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
        self.Vector3, self.Quaternion = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
        self.Point, self.Pose = T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Pose"]
        self.Twist = T["geometry_msgs/msg/Twist"]
        self.PoseCov, self.TwistCov = T["geometry_msgs/msg/PoseWithCovariance"], T["geometry_msgs/msg/TwistWithCovariance"]
        self.Imu, self.NavSatFix, self.NavSatStatus = (T["sensor_msgs/msg/Imu"], T["sensor_msgs/msg/NavSatFix"],
                                                       T["sensor_msgs/msg/NavSatStatus"])
        self.Odometry, self.TwistStamped = T["nav_msgs/msg/Odometry"], T["geometry_msgs/msg/TwistStamped"]
        self.TF, self.TransformStamped = T.get("tf2_msgs/msg/TFMessage"), T["geometry_msgs/msg/TransformStamped"]  # noetic store: no tf2_msgs
        self.Transform = T["geometry_msgs/msg/Transform"]
        self._ros1 = "seq" in self.Header.__dataclass_fields__

    def header(self, t_s: float, frame: str):
        ns = int(round(t_s * 1e9))
        stamp = self.Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
        return self.Header(seq=0, stamp=stamp, frame_id=frame) if self._ros1 else self.Header(stamp=stamp, frame_id=frame)

    def vec(self, v):
        return self.Vector3(x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def quat(self, q_wxyz):
        return self.Quaternion(x=float(q_wxyz[1]), y=float(q_wxyz[2]), z=float(q_wxyz[3]), w=float(q_wxyz[0]))

    def imu(self, t, frame, accel, gyro, q_wxyz=None, q_cov=None):
        ocov = np.asarray(q_cov, float).ravel() if q_cov is not None else np.r_[-1.0, np.zeros(8)]
        return self.Imu(header=self.header(t, frame), orientation=self.quat(q_wxyz if q_wxyz is not None else (0, 0, 0, 0)),
                        orientation_covariance=ocov, angular_velocity=self.vec(gyro), angular_velocity_covariance=ZERO9.copy(),
                        linear_acceleration=self.vec(accel), linear_acceleration_covariance=ZERO9.copy())

    def navsatfix(self, t, frame, lat, lon, alt, status: int, enu_var=None):
        cov = np.diag(enu_var).ravel() if enu_var is not None else ZERO9.copy()
        st = self.NavSatStatus(status=np.int8(status), service=np.uint16(1))
        return self.NavSatFix(header=self.header(t, frame), status=st, latitude=float(lat), longitude=float(lon),
                              altitude=float(alt), position_covariance=np.asarray(cov, float),
                              position_covariance_type=np.uint8(2 if enu_var is not None else 0))

    def odometry(self, t, frame, child, p, q_wxyz, v_body, pose_cov=None, twist_cov=None):
        pc = np.zeros(36) if pose_cov is None else np.asarray(pose_cov, float).ravel()
        tc = np.zeros(36) if twist_cov is None else np.asarray(twist_cov, float).ravel()
        pose = self.PoseCov(pose=self.Pose(position=self.Point(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                                           orientation=self.quat(q_wxyz)), covariance=pc)
        twist = self.TwistCov(twist=self.Twist(linear=self.vec(v_body), angular=self.vec((0, 0, 0))), covariance=tc)
        return self.Odometry(header=self.header(t, frame), child_frame_id=child, pose=pose, twist=twist)

    def tf_static(self, t, parent, child, trans, q_wxyz):
        ts = self.TransformStamped(header=self.header(t, parent), child_frame_id=child,
                                   transform=self.Transform(translation=self.vec(trans), rotation=self.quat(q_wxyz)))
        return self.TF(transforms=[ts])


def write_bag(path: Path, ros1: bool, messages) -> Path:
    """Write ``messages`` ((topic, msgtype, receive time [s], message) in time order) as a ROS 1 bag
    (``ros1``) or a ROS 2 bag folder with MCAP storage. The caller provides an atomic destination."""
    store = typestore(ros1)
    conns = {}
    if ros1:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
        ser = store.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        writer = Writer(path, version=8, storage_plugin=StoragePlugin.MCAP)
        ser = store.serialize_cdr
    with writer:
        for topic, typ, t, msg in messages:
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, typ, typestore=store)
            writer.write(conns[topic], int(round(t * 1e9)), ser(msg, typ))
    return path
