"""ROS 2 messages (CDR) on the wire: the mapping itself, and calls through a real gateway
and the kinematics service."""

from __future__ import annotations

import json

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from brass import ros
from brass.errors import InputError
from tests.conftest import KINEMATICS, Cluster

STORE = get_typestore(Stores.ROS2_HUMBLE)
JOINTS = [0.1, 0.2, -0.3, -0.5, 0.4, -0.2, 0.3]


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def test_each_message_round_trips():
    rng = np.random.default_rng(3)
    for _ in range(20):
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = _rotation(rng), rng.normal(size=3)
        back = ros.decode(ros.encode(pose, "geometry_msgs/msg/Pose"), "geometry_msgs/msg/Pose", "p")
        assert np.allclose(back, pose, atol=1e-12)
    cloud = rng.normal(size=(50, 3))
    typ = "sensor_msgs/msg/PointCloud2"
    assert np.array_equal(ros.decode(ros.encode(cloud, typ), typ, "c"), cloud)
    joints = rng.normal(size=7)
    typ = "sensor_msgs/msg/JointState"
    assert np.array_equal(ros.decode(ros.encode(joints, typ), typ, "j"), joints)
    path = rng.normal(size=(6, 7))
    typ = "trajectory_msgs/msg/JointTrajectory"
    assert np.array_equal(ros.decode(ros.encode(path, typ), typ, "t"), path)
    assert ros.message_type("geometry_msgs/Pose", "f") == "geometry_msgs/msg/Pose"


def test_a_float32_big_endian_cloud_drops_points_with_nan_and_stamped_poses_read():
    t = STORE.types
    points = np.array([[1, 2, 3], [np.nan, 0, 0], [4, 5, 6]], dtype=">f4")
    padded = np.zeros((3, 4), dtype=">f4")
    padded[:, :3] = points  # 16-byte points: x y z and one unused float
    cloud = t["sensor_msgs/msg/PointCloud2"](
        header=t["std_msgs/msg/Header"](
            stamp=t["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id="base"
        ),
        height=1,
        width=3,
        fields=[
            t["sensor_msgs/msg/PointField"](name=n, offset=4 * i, datatype=7, count=1)
            for i, n in enumerate("xyz")
        ],
        is_bigendian=True,
        point_step=16,
        row_step=48,
        data=padded.view(np.uint8).reshape(-1),
        is_dense=False,
    )
    raw = bytes(STORE.serialize_cdr(cloud, "sensor_msgs/msg/PointCloud2"))
    got = ros.decode(raw, "sensor_msgs/msg/PointCloud2", "cloud")
    assert np.array_equal(got, [[1, 2, 3], [4, 5, 6]])
    stamped = t["geometry_msgs/msg/PoseStamped"](
        header=cloud.header,
        pose=t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](x=1.0, y=2.0, z=3.0),
            orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=1.0, w=0.0),
        ),
    )
    raw = bytes(STORE.serialize_cdr(stamped, "geometry_msgs/msg/PoseStamped"))
    pose = ros.decode(raw, "geometry_msgs/msg/PoseStamped", "pose")
    assert np.allclose(pose[:3, 3], [1, 2, 3]) and np.allclose(pose[:3, :3], np.diag([-1, -1, 1]))


def test_bad_messages_name_their_field():
    with pytest.raises(InputError, match=r"goal.*not a valid"):
        ros.decode(b"\x00\x01\x00\x00garbage", "geometry_msgs/msg/Pose", "goal")
    with pytest.raises(InputError, match="unknown ROS message type"):
        ros.message_type("nav_msgs/Odometry", "Content-Type")


@pytest.fixture(scope="module")
def kinematics(cluster: Cluster, robot_datasets: None) -> str:
    service = cluster.load(KINEMATICS)
    cluster.worker(service, "robot=robots/PR2@1")
    return service


def test_a_ros_node_calls_kinematics_and_matches_json(cluster: Cluster, kinematics: str):
    fk = f"/services/{kinematics}/forwardKinematics?robot=robots/PR2"
    typ = "sensor_msgs/msg/JointState"
    # A JointState fills the one array input; the other inputs ride in X-Brass-Inputs.
    answer = cluster.http.post(
        fk,
        content=ros.encode(np.array(JOINTS), typ),
        headers={
            "Content-Type": f"{ros.ROS_CDR}; type={typ}",
            "Accept": ros.ROS_CDR,
            "X-Brass-Inputs": json.dumps({"manipulator": "rightarm"}),
        },
    )
    assert answer.status_code == 200, answer.text
    assert answer.headers["Content-Type"] == f"{ros.ROS_CDR}; type=geometry_msgs/msg/Pose"
    pose = ros.decode(answer.content, "geometry_msgs/msg/Pose", "pose")
    plain = cluster.post(kinematics, "forwardKinematics", {"manipulator": "rightarm",
                         "joints": JOINTS}, params={"robot": "robots/PR2"})  # fmt: skip
    assert np.allclose(pose, np.array(plain.json()["pose"]), atol=1e-9)
    # That Pose back as the body of an IK call (it fills the Optional[Pose] input), in
    # multipart as one part per input, and in JSON: the same joints.
    ik = f"/services/{kinematics}/inverseKinematics?robot=robots/PR2"
    seeded = {"manipulator": "rightarm", "seed": JOINTS}
    by_body = cluster.http.post(
        ik,
        content=answer.content,
        headers={
            "Content-Type": f"{ros.ROS_CDR}; type=geometry_msgs/msg/Pose",
            "X-Brass-Inputs": json.dumps(seeded),
        },
    )
    by_parts = cluster.http.post(
        ik,
        files={"pose": ("pose.cdr", answer.content, f"{ros.ROS_CDR}; type=geometry_msgs/Pose")},
        data={"manipulator": "rightarm", "seed": json.dumps(JOINTS)},
    )
    by_json = cluster.post(kinematics, "inverseKinematics", {**seeded, "pose": pose.tolist()},
                           params={"robot": "robots/PR2"})  # fmt: skip
    assert by_body.status_code == by_parts.status_code == by_json.status_code == 200, by_body.text
    for other in (by_body, by_parts):
        assert np.allclose(other.json()["joints"], by_json.json()["joints"], atol=1e-9)


def test_ros_errors_are_clear(cluster: Cluster, kinematics: str):
    fk = f"/services/{kinematics}/forwardKinematics?robot=robots/PR2"
    untyped = cluster.http.post(fk, content=b"x", headers={"Content-Type": ros.ROS_CDR})
    assert untyped.status_code == 400 and untyped.json()["error"]["field"] == "Content-Type"
    no_fit = cluster.http.post(
        fk,
        content=ros.encode(np.eye(4), "geometry_msgs/msg/Pose"),
        headers={"Content-Type": f"{ros.ROS_CDR}; type=geometry_msgs/msg/Pose"},
    )
    assert no_fit.status_code == 400 and "input=NAME" in no_fit.json()["error"]["message"]
    # An output that is no pose, cloud or array: no message to answer with, said at once.
    ik = cluster.http.post(
        f"/services/{kinematics}/describeRobot?robot=robots/PR2",
        json={},
        headers={"Accept": ros.ROS_CDR},
    )
    assert ik.status_code == 406 and "ROS message" in ik.json()["error"]["message"]
    bad_header = cluster.http.post(
        fk,
        content=ros.encode(np.array(JOINTS), "sensor_msgs/msg/JointState"),
        headers={
            "Content-Type": f"{ros.ROS_CDR}; type=sensor_msgs/msg/JointState",
            "X-Brass-Inputs": "[1, 2]",
        },
    )
    assert bad_header.status_code == 400 and bad_header.json()["error"]["field"] == "X-Brass-Inputs"
