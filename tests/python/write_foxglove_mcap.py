"""Writes an MCAP with the official Foxglove SDK (`foxglove-sdk`), its TCP channels in the
SDK's default protobuf encoding, and the values it wrote as JSON, so that arthrocut's MCAP
reader can be checked against a Foxglove writer it shares no code with.

usage: write_foxglove_mcap.py OUT_DIR [SAMPLES [plain]]

`plain` writes no chunks and no CRCs (a fuzzing seed whose mutations reach the messages).

OUT_DIR/foxglove.mcap holds, for each of SAMPLES (default 600) samples at 500 Hz:
  /joint_states   sensor_msgs/msg/JointState, CDR serialized by `rosbags`, logged on a raw
                  SDK channel (Foxglove has no joint-state schema)
  /tcp_pose       foxglove.PoseInFrame      (PoseInFrameChannel, protobuf)
  /tcp_transform  foxglove.FrameTransform   (FrameTransformChannel, protobuf): base→tool0
  /tf             foxglove.FrameTransforms  (FrameTransformsChannel, protobuf): world→base
                  and base→tool0 in each message
OUT_DIR/expected.json what a correct reader yields: per joint-state sample the stamp in ns,
q/qd/tau, the TCP position in mm and the TCP rotation as [w, x, y, z].
"""

import json
import math
import sys
from pathlib import Path

import foxglove
import numpy as np
from foxglove import Channel, Schema
from foxglove.channels import (FrameTransformChannel, FrameTransformsChannel,
                               PoseInFrameChannel)
from foxglove.messages import (FrameTransform, FrameTransforms, Pose, PoseInFrame,
                               Quaternion, Timestamp, Vector3)
from rosbags.typesys import Stores, get_typestore

JOINTS = ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint",
          "wrist_1_joint", "wrist_2_joint", "wrist_3_joint"]
SAMPLES = 600
PERIOD_NS = 2_000_000  # 500 Hz
FIRST_STAMP_NS = 1_733_000_123_456_789  # a wall-clock stamp, deliberately not round


def main() -> None:
    out = Path(sys.argv[1])
    samples = int(sys.argv[2]) if len(sys.argv) > 2 else SAMPLES
    options = None
    if sys.argv[3:] == ["plain"]:
        options = foxglove.mcap.MCAPWriteOptions(
            compression=None, use_chunks=False, calculate_chunk_crcs=False,
            calculate_data_section_crc=False, calculate_summary_section_crc=False)
    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    Time = T["builtin_interfaces/msg/Time"]
    Header = T["std_msgs/msg/Header"]
    JointState = T["sensor_msgs/msg/JointState"]
    js_schema = ts.generate_msgdef(JointState.__msgtype__)[0]

    ctx = foxglove.Context()
    rng = np.random.default_rng(20261217)
    expected = {"t_ns": [], "joint_names": JOINTS, "q": [], "qd": [], "tau": [],
                "tcp_mm": [], "tcp_wxyz": []}
    with foxglove.open_mcap(out / "foxglove.mcap", context=ctx, writer_options=options):
        js = Channel("/joint_states", message_encoding="cdr", context=ctx,
                     schema=Schema(name=JointState.__msgtype__, encoding="ros2msg",
                                   data=js_schema.encode()))
        pose_ch = PoseInFrameChannel("/tcp_pose", context=ctx)
        tr_ch = FrameTransformChannel("/tcp_transform", context=ctx)
        tf_ch = FrameTransformsChannel("/tf", context=ctx)
        for k in range(samples):
            t = FIRST_STAMP_NS + k * PERIOD_NS
            sec, nsec = divmod(t, 1_000_000_000)
            s = k / 500.0
            q = np.array([0.6 + 0.3 * math.sin(0.9 * s + j) for j in range(6)])
            qd = np.array([0.27 * math.cos(0.9 * s + j) for j in range(6)])
            tau = rng.normal(0.0, 2.0, 6)
            msg = JointState(header=Header(stamp=Time(sec=sec, nanosec=nsec), frame_id="base"),
                             name=JOINTS, position=q, velocity=qd, effort=tau)
            log = t + int(rng.integers(200_000, 900_000))
            js.log(bytes(ts.serialize_cdr(msg, JointState.__msgtype__)), log_time=log)

            pos_m = [0.40 + 0.05 * math.sin(s), -0.10 + 0.02 * s, 0.30]
            half = 0.5 * (0.4 + 0.2 * math.sin(0.5 * s))
            axis = np.array([0.2, -0.5, 0.84])
            axis /= np.linalg.norm(axis)
            wxyz = [math.cos(half), *(math.sin(half) * axis).tolist()]
            stamp = Timestamp(sec=sec, nsec=nsec)
            rot = Quaternion(x=wxyz[1], y=wxyz[2], z=wxyz[3], w=wxyz[0])
            pos = Vector3(x=pos_m[0], y=pos_m[1], z=pos_m[2])
            pose_ch.log(PoseInFrame(timestamp=stamp, frame_id="base",
                                    pose=Pose(position=pos, orientation=rot)),
                        log_time=log + 50_000)
            tool = FrameTransform(timestamp=stamp, parent_frame_id="base",
                                  child_frame_id="tool0", translation=pos, rotation=rot)
            tr_ch.log(tool, log_time=log + 60_000)
            world = FrameTransform(timestamp=stamp, parent_frame_id="world",
                                   child_frame_id="base",
                                   translation=Vector3(x=1.0, y=2.0, z=0.0),
                                   rotation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
            tf_ch.log(FrameTransforms(transforms=[world, tool]), log_time=log + 70_000)

            expected["t_ns"].append(t)
            expected["q"].append(q.tolist())
            expected["qd"].append(qd.tolist())
            expected["tau"].append(tau.tolist())
            expected["tcp_mm"].append([p * 1000.0 for p in pos_m])
            expected["tcp_wxyz"].append(wxyz)
    (out / "expected.json").write_text(json.dumps(expected))


if __name__ == "__main__":
    main()
