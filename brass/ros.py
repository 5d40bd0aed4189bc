"""ROS 2 messages (CDR) as Brass values, through ``rosbags``' type store (no ROS install; the
``ros`` extra).

| message | Brass value |
|---|---|
| ``geometry_msgs/msg/Pose``, ``geometry_msgs/msg/PoseStamped`` | ``Pose`` (4x4) |
| ``sensor_msgs/msg/JointState`` | float64 array (N,): the positions |
| ``sensor_msgs/msg/PointCloud2`` | ``PointCloud`` (Nx3): x, y, z; points with a NaN dropped |
| ``trajectory_msgs/msg/JointTrajectory`` | float64 array (T, N): each point's positions |

Answers go the other way: a ``Pose`` output as ``Pose``, a ``PointCloud`` as ``PointCloud2``
(float64 x, y, z), a 1-D array as ``JointState``, a 2-D one as ``JointTrajectory``.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from brass.errors import InputError, UnsupportedFormat

__all__ = ["ROS_CDR", "TYPES", "decode", "encode", "message_type", "output_type"]

ROS_CDR = "application/x-ros2-cdr"


@functools.cache
def _store() -> Any:
    """rosbags' ROS 2 type store (the ``ros`` extra: the rest of Brass works without it)."""
    try:
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise UnsupportedFormat(
            f"{ROS_CDR} needs rosbags on the gateway: pip install 'brass[ros]'",
            supported=["application/json", "application/msgpack", "application/bson"],
        ) from None
    return get_typestore(Stores.ROS2_HUMBLE)


#: Each message type, and the kind of Brass input it fills.
TYPES = {
    "geometry_msgs/msg/Pose": "pose",
    "geometry_msgs/msg/PoseStamped": "pose",
    "sensor_msgs/msg/JointState": "array",
    "sensor_msgs/msg/PointCloud2": "pointcloud",
    "trajectory_msgs/msg/JointTrajectory": "array",
}
_FLOAT32, _FLOAT64 = 7, 8  # sensor_msgs/msg/PointField datatypes
_TRAJECTORY = "trajectory_msgs/msg/JointTrajectory"


def message_type(name: str, field: str) -> str:
    """``name`` as a known message type (``geometry_msgs/Pose`` may leave out ``msg/``)."""
    parts = name.strip().split("/")
    full = "/".join([parts[0], "msg", parts[1]]) if len(parts) == 2 else name.strip()
    if full not in TYPES:
        raise InputError(
            field, f"unknown ROS message type {name!r}; Brass reads {', '.join(TYPES)}"
        )
    return full


def decode(raw: bytes, type_name: str, field: str) -> np.ndarray:
    """A CDR message of ``type_name`` as the Brass value it maps to (see the module docstring)."""
    message: Any
    store = _store()
    try:
        message = store.deserialize_cdr(raw, type_name)
    except Exception as exc:  # rosbags raises several kinds on a short or garbled message
        raise InputError(field, f"not a valid {type_name} message: {exc}") from None
    if type_name == "geometry_msgs/msg/PoseStamped":
        message = message.pose
    if type_name.endswith("/Pose") or type_name.endswith("/PoseStamped"):
        return _pose_matrix(message)
    if type_name == "sensor_msgs/msg/JointState":
        return np.asarray(message.position, dtype=np.float64)
    if type_name == "trajectory_msgs/msg/JointTrajectory":
        rows = [np.asarray(point.positions, dtype=np.float64) for point in message.points]
        if len({len(r) for r in rows}) > 1:
            raise InputError(field, "the trajectory's points have different numbers of positions")
        return np.stack(rows) if rows else np.zeros((0, len(message.joint_names)), np.float64)
    return _cloud(message, field)


def _pose_matrix(pose: Any) -> np.ndarray:
    q = pose.orientation
    x, y, z, w = q.x, q.y, q.z, q.w
    norm = (x * x + y * y + z * z + w * w) ** 0.5 or 1.0
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    matrix = np.eye(4)
    matrix[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    matrix[:3, 3] = [pose.position.x, pose.position.y, pose.position.z]
    return matrix


def _cloud(message: Any, field: str) -> np.ndarray:
    fields = {f.name: f for f in message.fields}
    if not {"x", "y", "z"} <= fields.keys():
        raise InputError(field, "the PointCloud2 has no x, y and z fields")
    order = ">" if message.is_bigendian else "<"
    kinds = {_FLOAT32: "f4", _FLOAT64: "f8"}
    columns = []
    count = message.width * message.height
    data = np.asarray(message.data, dtype=np.uint8)
    if count * message.point_step > data.size:
        raise InputError(field, "the PointCloud2's data is shorter than its points")
    for name in "xyz":
        f = fields[name]
        if f.datatype not in kinds:
            raise InputError(field, f"the PointCloud2's {name} is not float32 or float64")
        dtype = np.dtype(
            {
                "names": [name],
                "formats": [order + kinds[f.datatype]],
                "offsets": [f.offset],
                "itemsize": message.point_step,
            }
        )
        columns.append(data[: count * message.point_step].view(dtype)[name].astype(np.float64))
    points = np.stack(columns, axis=1) if count else np.zeros((0, 3))
    return points[np.isfinite(points).all(axis=1)]


def output_type(kind: str, shape: tuple[int | None, ...] | None) -> str | None:
    """The message an output of this kind (and array shape) is answered as, if any."""
    if kind == "pose":
        return "geometry_msgs/msg/Pose"
    if kind == "pointcloud":
        return "sensor_msgs/msg/PointCloud2"
    if kind == "array" and shape is not None and len(shape) in (1, 2):
        return "sensor_msgs/msg/JointState" if len(shape) == 1 else _TRAJECTORY
    return None


def encode(value: Any, type_name: str) -> bytes:
    """A Brass value as a CDR message of ``type_name`` (from ``output_type``)."""
    t: Any = _store().types
    array = np.asarray(value, dtype=np.float64)
    message: Any
    if type_name == "geometry_msgs/msg/Pose":
        message = t[type_name](
            position=t["geometry_msgs/msg/Point"](*array[:3, 3]),
            orientation=t["geometry_msgs/msg/Quaternion"](*_quaternion(array)),
        )
    elif type_name == "sensor_msgs/msg/PointCloud2":
        message = t[type_name](
            header=_header(),
            height=1,
            width=len(array),
            fields=[
                t["sensor_msgs/msg/PointField"](name=n, offset=8 * i, datatype=_FLOAT64, count=1)
                for i, n in enumerate("xyz")
            ],
            is_bigendian=False,
            point_step=24,
            row_step=24 * len(array),
            data=np.ascontiguousarray(array.astype("<f8")).view(np.uint8).reshape(-1),
            is_dense=True,
        )
    elif type_name == "sensor_msgs/msg/JointState":
        empty = np.zeros(0)
        message = t[type_name](
            header=_header(), name=[], position=array, velocity=empty, effort=empty
        )
    else:
        point, duration = (
            t["trajectory_msgs/msg/JointTrajectoryPoint"],
            t["builtin_interfaces/msg/Duration"],
        )
        empty = np.zeros(0)
        message = t[type_name](
            header=_header(),
            joint_names=[],
            points=[
                point(
                    positions=row,
                    velocities=empty,
                    accelerations=empty,
                    effort=empty,
                    time_from_start=duration(sec=0, nanosec=0),
                )
                for row in array
            ],
        )
    return bytes(_store().serialize_cdr(message, type_name))


def _header() -> Any:
    t: Any = _store().types
    return t["std_msgs/msg/Header"](
        stamp=t["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id=""
    )


def _quaternion(matrix: np.ndarray) -> tuple[float, float, float, float]:
    r = matrix[:3, :3]
    trace = r[0, 0] + r[1, 1] + r[2, 2]
    if trace > 0:
        s = 2.0 * (trace + 1.0) ** 0.5
        w, x, y, z = (
            0.25 * s,
            (r[2, 1] - r[1, 2]) / s,
            (r[0, 2] - r[2, 0]) / s,
            (r[1, 0] - r[0, 1]) / s,
        )
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * (1.0 + r[0, 0] - r[1, 1] - r[2, 2]) ** 0.5
        w, x, y, z = (
            (r[2, 1] - r[1, 2]) / s,
            0.25 * s,
            (r[0, 1] + r[1, 0]) / s,
            (r[0, 2] + r[2, 0]) / s,
        )
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * (1.0 + r[1, 1] - r[0, 0] - r[2, 2]) ** 0.5
        w, x, y, z = (
            (r[0, 2] - r[2, 0]) / s,
            (r[0, 1] + r[1, 0]) / s,
            0.25 * s,
            (r[1, 2] + r[2, 1]) / s,
        )
    else:
        s = 2.0 * (1.0 + r[2, 2] - r[0, 0] - r[1, 1]) ** 0.5
        w, x, y, z = (
            (r[1, 0] - r[0, 1]) / s,
            (r[0, 2] + r[2, 0]) / s,
            (r[1, 2] + r[2, 1]) / s,
            0.25 * s,
        )
    return float(x), float(y), float(z), float(w)
