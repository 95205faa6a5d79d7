"""Decodes the Foxglove protobuf channels of an MCAP with the `mcap` package and its
protobuf decoder (`mcap-protobuf-support`, which builds the message classes from the
schema's FileDescriptorSet with Google's `protobuf`), and prints what it read as JSON, so
that arthrocut's own dynamic decoding can be compared with an independent one.

usage: decode_protobuf_mcap.py IN.mcap OUT.json

OUT.json: {topic: [{"log_time", "t_ns", "child", "p": [x, y, z], "q": [x, y, z, w]}, …]} for
every foxglove.PoseInFrame, foxglove.FrameTransform and foxglove.FrameTransforms message in
file order (one entry per transform).
"""

import json
import sys

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def entry(log_time, stamp, child, p, q):
    return {"log_time": log_time, "t_ns": stamp.seconds * 1_000_000_000 + stamp.nanos,
            "child": child, "p": [p.x, p.y, p.z], "q": [q.x, q.y, q.z, q.w]}


def main() -> None:
    out = {}
    with open(sys.argv[1], "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        topics = [c.topic for c in reader.get_summary().channels.values()
                  if c.message_encoding == "protobuf"]
        for schema, channel, message, m in reader.iter_decoded_messages(topics=topics):
            rows = out.setdefault(channel.topic, [])
            if schema.name == "foxglove.PoseInFrame":
                rows.append(entry(message.log_time, m.timestamp, None, m.pose.position,
                                  m.pose.orientation))
            elif schema.name == "foxglove.FrameTransform":
                rows.append(entry(message.log_time, m.timestamp, m.child_frame_id,
                                  m.translation, m.rotation))
            elif schema.name == "foxglove.FrameTransforms":
                for t in m.transforms:
                    rows.append(entry(message.log_time, t.timestamp, t.child_frame_id,
                                      t.translation, t.rotation))
    with open(sys.argv[2], "w") as f:
        json.dump(out, f)


if __name__ == "__main__":
    main()
