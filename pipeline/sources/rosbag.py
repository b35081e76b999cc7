"""ROS bags (kind `rosbag`): ROS1 `.bag` files and ROS2 bag folders (sqlite3 or mcap), read with
`rosbags.highlevel.AnyReader`. `sensor_msgs/msg/PointCloud2` messages are moved into the map
frame with the pose at their header stamp and accumulated into one map.

Options (SourceConfig.options):
- `topic` (str, default "/points"): the PointCloud2 topic.
- `pose_topic` (str or null, default null): `nav_msgs/msg/Odometry` or
  `geometry_msgs/msg/PoseStamped` topic giving the sensor pose in the map frame. When null, `/tf`
  is used: the transforms whose child_frame_id is the cloud's frame_id (one hop, no tree walk).
- `registered` (bool, default false): clouds are already in the map frame (e.g. a SLAM
  `cloud_registered` topic); no poses are read.
- `interpolate` (bool, default true): linear/slerp interpolation between the two poses around the
  cloud stamp; false takes the nearest pose.
- `max_time_gap` (float, default 0.5 s): clouds farther than this from the nearest pose (or outside
  the pose time range when interpolating) are skipped (logged with the count).
- `stride` (int, default 1): use every stride-th cloud.
- `max_range` (float or null, default null): drop points farther than this from the sensor [m].
- `voxel`, `scale`, `up_axis`: shared, see `pipeline.sources` (applied to the map-frame points).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from allocgen.pipeline.sources import SourceError, display_path

log = logging.getLogger("allocgen.sources")

CLOUD_TYPE = "sensor_msgs/msg/PointCloud2"
POSE_TYPES = ("nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped")
TF_TYPE = "tf2_msgs/msg/TFMessage"
_PF_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def _stamp(header: Any, fallback_ns: int) -> float:
    t = header.stamp.sec + header.stamp.nanosec * 1e-9
    return t if t > 0 else fallback_ns * 1e-9


def cloud_xyz(msg: Any) -> np.ndarray:
    """(N,3) float64 x y z of a PointCloud2 (any field layout, endianness, row padding)."""
    fields = {f.name: f for f in msg.fields}
    missing = [a for a in "xyz" if a not in fields]
    if missing:
        raise ValueError(f"PointCloud2 lacks fields {missing}")
    end = ">" if msg.is_bigendian else "<"
    for a in "xyz":
        if fields[a].datatype not in _PF_DTYPES:
            raise ValueError(f"PointCloud2 field {a} has unknown datatype {fields[a].datatype}")
    dtype = np.dtype({
        "names": list("xyz"),
        "formats": [end + _PF_DTYPES[fields[a].datatype] for a in "xyz"],
        "offsets": [fields[a].offset for a in "xyz"],
        "itemsize": msg.point_step,
    })
    data = np.asarray(msg.data, dtype=np.uint8)
    width, height = int(msg.width), int(msg.height)
    if len(data) < height * msg.row_step or msg.row_step < width * msg.point_step:
        raise ValueError(f"PointCloud2 data holds {len(data)} bytes, expected {height} rows of {msg.row_step}")
    rows = data[: height * msg.row_step].reshape(height, msg.row_step)[:, : width * msg.point_step]
    rec = np.frombuffer(np.ascontiguousarray(rows).tobytes(), dtype=dtype, count=width * height)
    return np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float64)


def check_poses(times: list[float], pos: list[np.ndarray], quat: list[np.ndarray], where: str, topic: str) -> None:
    """SourceError naming the file, topic and message for a pose that is not a pose: a NaN/inf stamp or
    position, or an orientation quaternion that is zero or NaN (scipy would raise 'zero norm quaternions')."""
    t = np.asarray(times, dtype=float)
    p = np.asarray(pos, dtype=float).reshape(-1, 3)
    q = np.asarray(quat, dtype=float).reshape(-1, 4)
    norm = np.linalg.norm(q, axis=1)
    bad_q = ~np.isfinite(q).all(axis=1) | ~(norm > 1e-9)
    bad_p = ~np.isfinite(p).all(axis=1) | ~np.isfinite(t)
    for what, bad in (("orientation quaternion", bad_q), ("position or stamp", bad_p)):
        idx = np.nonzero(bad)[0]
        if len(idx):
            i = int(idx[0])
            value = q[i] if what.startswith("orientation") else np.append(p[i], t[i])
            shown = "(" + ", ".join(f"{v:g}" for v in value) + ")"
            raise SourceError(f"{where}: pose topic {topic} message {i}: invalid {what} {shown} "
                              f"({len(idx)} of {len(t)} poses)")


class _Poses:
    """Sensor poses over time: position (T,3) and orientation, queried nearest or interpolated."""

    def __init__(self, times: list[float], pos: list[np.ndarray], quat: list[np.ndarray], where: str = "",
                 topic: str = ""):
        check_poses(times, pos, quat, where, topic)
        order = np.argsort(times, kind="stable")
        t = np.asarray(times, dtype=float)[order]
        keep = np.concatenate([[True], np.diff(t) > 0])  # Slerp needs strictly increasing times
        self.t = t[keep]
        self.pos = np.asarray(pos, dtype=float)[order][keep]
        self.rot = Rotation.from_quat(np.asarray(quat, dtype=float)[order][keep])  # (x, y, z, w)
        self.slerp = Slerp(self.t, self.rot) if len(self.t) >= 2 else None

    def at(self, t: float, interpolate: bool, max_gap: float) -> tuple[np.ndarray, Rotation] | None:
        if interpolate and self.slerp is not None:
            if self.t[0] - max_gap <= t <= self.t[-1] + max_gap:
                tc = min(max(t, self.t[0]), self.t[-1])
                j = int(np.clip(np.searchsorted(self.t, tc) - 1, 0, len(self.t) - 2))
                w = (tc - self.t[j]) / (self.t[j + 1] - self.t[j])
                return (1 - w) * self.pos[j] + w * self.pos[j + 1], self.slerp([tc])[0]
            return None
        j = int(np.argmin(np.abs(self.t - t)))
        if abs(self.t[j] - t) > max_gap:
            return None
        return self.pos[j], self.rot[j]


def _bag_paths(path: str) -> list[Path]:
    p = Path(path)
    if p.is_file() and p.suffix in (".db3", ".mcap") and (p.parent / "metadata.yaml").exists():
        return [p.parent]
    return [p]


def read_bag(path: str, options: dict[str, Any]) -> np.ndarray:
    """(P,3) float64 map-frame points accumulated from a bag's PointCloud2 topic."""
    return read_bag_with_poses(path, options)[0]


def read_bag_with_poses(path: str, options: dict[str, Any]) -> tuple[np.ndarray, np.ndarray | None]:
    """(map-frame points (P,3) float64, sensor position of each cloud used (C,3) in time order, or None
    for registered clouds): the positions are where the observed-space rays start (pipeline.observed)."""
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.typesys import Stores, get_typestore

    where = display_path(path)
    topic = str(options.get("topic", "/points"))
    pose_topic = options.get("pose_topic")
    registered = bool(options.get("registered", False))
    interpolate = bool(options.get("interpolate", True))
    max_gap = float(options.get("max_time_gap", 0.5))
    stride = max(int(options.get("stride", 1)), 1)
    max_range = options.get("max_range")
    if os.path.isfile(path) and os.path.getsize(path) == 0:
        raise SourceError(f"{where}: empty file")
    clouds: list[tuple[float, str, np.ndarray]] = []
    times: list[float] = []
    pos: list[np.ndarray] = []
    quat: list[np.ndarray] = []
    try:
        with AnyReader(_bag_paths(path), default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
            topics = sorted({c.topic for c in reader.connections})
            conns = [c for c in reader.connections if c.topic == topic]
            if not conns:
                raise SourceError(f"{where}: topic {topic} not in bag (topics: {', '.join(topics) or 'none'})")
            bad = {c.msgtype for c in conns} - {CLOUD_TYPE}
            if bad:
                raise SourceError(f"{where}: topic {topic} has type {', '.join(sorted(bad))}, expected {CLOUD_TYPE}")
            pose_conns = []
            if not registered:
                ptopic = pose_topic or "/tf"
                pose_conns = [c for c in reader.connections if c.topic == ptopic]
                if not pose_conns:
                    raise SourceError(
                        f"{where}: pose topic {ptopic} not in bag (topics: {', '.join(topics)}); "
                        "set options.pose_topic, or options.registered: true for map-frame clouds"
                    )
                want = (TF_TYPE,) if ptopic == "/tf" and not pose_topic else POSE_TYPES + (TF_TYPE,)
                bad = {c.msgtype for c in pose_conns} - set(want)
                if bad:
                    raise SourceError(
                        f"{where}: pose topic {ptopic} has type {', '.join(sorted(bad))}, expected one of {', '.join(want)}"
                    )
            k = 0
            tf_msgs: list[tuple[float, str, np.ndarray, np.ndarray]] = []
            for conn, ts_ns, raw in reader.messages(connections=conns + pose_conns):
                msg = reader.deserialize(raw, conn.msgtype)
                if conn.msgtype == CLOUD_TYPE:
                    if k % stride == 0:
                        try:
                            xyz = cloud_xyz(msg)
                        except ValueError as err:
                            raise SourceError(f"{where}: {topic} message {k}: {err}") from None
                        if max_range is not None:
                            xyz = xyz[np.linalg.norm(xyz, axis=1) <= float(max_range)]
                        clouds.append((_stamp(msg.header, ts_ns), msg.header.frame_id, xyz))
                    k += 1
                elif conn.msgtype == TF_TYPE:
                    for tr in msg.transforms:
                        t, r = tr.transform.translation, tr.transform.rotation
                        tf_msgs.append((_stamp(tr.header, ts_ns), tr.child_frame_id,
                                        np.array([t.x, t.y, t.z]), np.array([r.x, r.y, r.z, r.w])))
                else:
                    pose = msg.pose.pose if conn.msgtype == POSE_TYPES[0] else msg.pose
                    times.append(_stamp(msg.header, ts_ns))
                    pos.append(np.array([pose.position.x, pose.position.y, pose.position.z]))
                    o = pose.orientation
                    quat.append(np.array([o.x, o.y, o.z, o.w]))
    except SourceError:
        raise
    except (AnyReaderError, OSError, ValueError, KeyError) as err:
        msg_ = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise SourceError(f"{where}: unreadable bag: {msg_}") from None
    if not clouds:
        raise SourceError(f"{where}: topic {topic} has no messages")
    if registered:
        return np.concatenate([c[2] for c in clouds]), None
    frames = {c[1] for c in clouds}
    if tf_msgs:
        tf_msgs = [m for m in tf_msgs if m[1] in frames]
        times, pos, quat = [m[0] for m in tf_msgs], [m[2] for m in tf_msgs], [m[3] for m in tf_msgs]
    if not times:
        raise SourceError(f"{where}: no poses for cloud frame(s) {', '.join(sorted(frames))}")
    poses = _Poses(times, pos, quat, where, pose_topic or "/tf")
    out, sensor, skipped = [], [], 0
    for t, _, xyz in sorted(clouds, key=lambda c: c[0]):
        pose = poses.at(t, interpolate, max_gap)
        if pose is None:
            skipped += 1
            continue
        out.append(pose[1].apply(xyz) + pose[0])
        sensor.append(np.asarray(pose[0], np.float64))
    if skipped:
        log.warning("%s: skipped %d of %d clouds without a pose within %.3f s", where, skipped, len(clouds), max_gap)
    if not out:
        raise SourceError(f"{where}: no cloud on {topic} has a pose within {max_gap} s")
    return np.concatenate(out), np.stack(sensor)
