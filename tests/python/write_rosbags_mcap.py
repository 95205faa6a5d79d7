"""Writes a ROS 2 bag in MCAP storage with the independent `rosbags` package, and the values
it wrote as JSON, so that arthrocut's MCAP reader can be checked against a writer it shares
no code with.

usage: write_rosbags_mcap.py OUT_DIR VARIANT
  VARIANT  tf    — /joint_states (sensor_msgs/msg/JointState) + /tf (tf2_msgs/msg/TFMessage,
                   two transforms per message: world→base and base→tool0)
           tf-split — the same transforms, one per TFMessage (as tf broadcasters publish
                   them): /tf then carries two child frames, message by message
           pose  — /joint_states + /tcp_pose (geometry_msgs/msg/PoseStamped)

OUT_DIR/bag/bag.mcap is the recording (rosbags writes the rosbag2 folder with metadata.yaml),
OUT_DIR/expected.json what a correct reader yields: per joint-state sample the header stamp
in ns, q/qd/tau in the joint order of the first message, the TCP position in mm and the TCP
rotation as [w, x, y, z].
"""

import json
import math
import sys
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

JOINTS = ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint",
          "wrist_1_joint", "wrist_2_joint", "wrist_3_joint"]
SAMPLES = 600
PERIOD_NS = 2_000_000  # 500 Hz
FIRST_STAMP_NS = 1_733_000_123_456_789  # a ROS wall-clock stamp, deliberately not round


def main() -> None:
    out = Path(sys.argv[1])
    variant = sys.argv[2]
    if variant not in ("tf", "tf-split", "pose"):
        sys.exit(f"unknown variant {variant!r}")
    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    Time = T["builtin_interfaces/msg/Time"]
    Header = T["std_msgs/msg/Header"]
    JointState = T["sensor_msgs/msg/JointState"]
    Vector3 = T["geometry_msgs/msg/Vector3"]
    Point = T["geometry_msgs/msg/Point"]
    Quaternion = T["geometry_msgs/msg/Quaternion"]
    Transform = T["geometry_msgs/msg/Transform"]
    TransformStamped = T["geometry_msgs/msg/TransformStamped"]
    TFMessage = T["tf2_msgs/msg/TFMessage"]
    Pose = T["geometry_msgs/msg/Pose"]
    PoseStamped = T["geometry_msgs/msg/PoseStamped"]

    rng = np.random.default_rng(20261216)
    expected = {"t_ns": [], "joint_names": JOINTS, "q": [], "qd": [], "tau": [],
                "tcp_mm": [], "tcp_wxyz": []}
    bag = out / "bag"
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        js = w.add_connection("/joint_states", JointState.__msgtype__, typestore=ts)
        tf = variant.startswith("tf")
        tcp_topic = "/tf" if tf else "/tcp_pose"
        tcp_type = TFMessage.__msgtype__ if tf else PoseStamped.__msgtype__
        tcp = w.add_connection(tcp_topic, tcp_type, typestore=ts)
        for k in range(SAMPLES):
            t = FIRST_STAMP_NS + k * PERIOD_NS
            stamp = Time(sec=t // 1_000_000_000, nanosec=t % 1_000_000_000)
            s = k / 500.0
            q = np.array([0.6 + 0.3 * math.sin(0.9 * s + j) for j in range(6)])
            qd = np.array([0.27 * math.cos(0.9 * s + j) for j in range(6)])
            tau = rng.normal(0.0, 2.0, 6)
            # Every other message lists the joints in another order, as a driver may.
            order = list(range(6)) if k % 2 == 0 else [3, 0, 5, 1, 4, 2]
            msg = JointState(
                header=Header(stamp=stamp, frame_id="base"),
                name=[JOINTS[i] for i in order],
                position=q[order], velocity=qd[order], effort=tau[order])
            log = t + int(rng.integers(200_000, 900_000))
            w.write(js, log, ts.serialize_cdr(msg, JointState.__msgtype__))

            pos_m = np.array([0.40 + 0.05 * math.sin(s), -0.10 + 0.02 * s, 0.30])
            half = 0.5 * (0.4 + 0.2 * math.sin(0.5 * s))
            axis = np.array([0.2, -0.5, 0.84])
            axis /= np.linalg.norm(axis)
            wxyz = [math.cos(half), *(math.sin(half) * axis)]
            rot = Quaternion(x=wxyz[1], y=wxyz[2], z=wxyz[3], w=wxyz[0])
            if tf:
                world = TransformStamped(
                    header=Header(stamp=stamp, frame_id="world"), child_frame_id="base",
                    transform=Transform(translation=Vector3(x=1.0, y=2.0, z=0.0),
                                        rotation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)))
                tool = TransformStamped(
                    header=Header(stamp=stamp, frame_id="base"), child_frame_id="tool0",
                    transform=Transform(translation=Vector3(x=pos_m[0], y=pos_m[1], z=pos_m[2]),
                                        rotation=rot))
                if variant == "tf-split":
                    w.write(tcp, log + 40_000,
                            ts.serialize_cdr(TFMessage(transforms=[world]), tcp_type))
                    tcp_msg = TFMessage(transforms=[tool])
                else:
                    tcp_msg = TFMessage(transforms=[world, tool])
            else:
                tcp_msg = PoseStamped(
                    header=Header(stamp=stamp, frame_id="base"),
                    pose=Pose(position=Point(x=pos_m[0], y=pos_m[1], z=pos_m[2]), orientation=rot))
            w.write(tcp, log + 50_000, ts.serialize_cdr(tcp_msg, tcp_type))

            expected["t_ns"].append(t)
            expected["q"].append(q.tolist())
            expected["qd"].append(qd.tolist())
            expected["tau"].append(tau.tolist())
            expected["tcp_mm"].append((pos_m * 1000.0).tolist())
            expected["tcp_wxyz"].append(wxyz)
    (out / "expected.json").write_text(json.dumps(expected))


if __name__ == "__main__":
    main()
