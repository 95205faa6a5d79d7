"""Rewrites an MCAP file with the independent `mcap` writer: every schema, channel and message
as they are, with another chunk compression, so that arthrocut's reader is checked on files
its own writer never makes.

usage: recompress_mcap.py IN OUT MODE
  MODE  lz4            — LZ4 (frame format) chunks, as `mcap` and the Foxglove SDK write them
        zstd-payloads  — uncompressed chunks, each message payload compressed on its own
                         with zstd (what some recorders do): a reader must say so, not guess
"""

import sys

import zstandard
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

src, dst, mode = sys.argv[1], sys.argv[2], sys.argv[3]
compression = CompressionType.LZ4 if mode == "lz4" else CompressionType.NONE
with open(src, "rb") as f, open(dst, "wb") as out:
    reader = make_reader(f)
    header = reader.get_header()
    w = Writer(out, compression=compression, chunk_size=64 * 1024)
    w.start(profile=header.profile, library="recompress_mcap.py")
    schema_ids, channel_ids = {}, {}
    messages = 0
    for schema, channel, message in reader.iter_messages(log_time_order=False):
        if schema is not None and schema.id not in schema_ids:
            schema_ids[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
        if channel.id not in channel_ids:
            channel_ids[channel.id] = w.register_channel(
                channel.topic, channel.message_encoding,
                schema_ids.get(channel.schema_id, 0), channel.metadata)
        data = message.data
        if mode == "zstd-payloads":
            data = zstandard.ZstdCompressor().compress(data)
        w.add_message(channel_ids[channel.id], message.log_time, data,
                      message.publish_time, message.sequence)
        messages += 1
    w.finish()
print(f"{messages} messages")
