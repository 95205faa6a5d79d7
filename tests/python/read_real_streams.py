"""Independent readers for the real stream files of tests/real_files.rs (no code shared with
the crate): PLUS sequence-file headers, UR RTDE recorder CSVs and MCAP topic listings.

    python read_real_streams.py plus FILE      # per transform: frame indices, timestamp text,
                                               # status, 4x4 matrix (row-major, 16 numbers)
    python read_real_streams.py rtde FILE      # timestamp text, q, qd, tau, tcp (m), dout
    python read_real_streams.py mcap FILE      # topics with message encoding, schema, count

Prints one JSON document on stdout.
"""

import csv
import json
import re
import sys
from collections import Counter

import numpy as np


def plus(path):
    """MetaImage `Key = Value` or NRRD `key:=value` header, up to the data."""
    with open(path, "rb") as fh:
        raw = fh.read()
    nrrd = raw.startswith(b"NRRD")
    fields = {}
    for i, line in enumerate(raw.split(b"\n")):
        if nrrd and i == 0:
            continue
        text = line.decode("latin-1").strip()
        if nrrd and text == "":
            break
        if nrrd and text.startswith("#"):
            continue
        sep = ":=" if nrrd else "="
        if sep not in text:
            if nrrd and ":" in text:
                continue  # an NRRD field (`type: float`), not a key/value pair
            continue
        key, value = (t.strip() for t in text.split(sep, 1))
        if not nrrd and key.lower() == "elementdatafile":
            break
        fields[key] = value
    frame_re = re.compile(r"^Seq_Frame(\d+)_(.+)$")
    frames = {}
    for key, value in fields.items():
        m = frame_re.match(key)
        if m:
            frames.setdefault(int(m.group(1)), {})[m.group(2)] = value
    tools = {}
    for idx in sorted(frames):
        f = frames[idx]
        for k, v in f.items():
            if not k.endswith("Transform"):
                continue
            name = k[: -len("Transform")]
            m = np.array([float(x) for x in v.split()], dtype=np.float64)
            t = tools.setdefault(name, {"frame": [], "timestamp": [], "status": [], "matrix": []})
            t["frame"].append(idx)
            t["timestamp"].append(f.get("Timestamp"))
            t["status"].append(f.get(k + "Status", "OK"))
            t["matrix"].append(m.tolist())
    return {"frames": len(frames), "tools": tools}


def rtde(path):
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh, delimiter=" "))
    header, body = rows[0], [r for r in rows[1:] if r]
    col = {h: i for i, h in enumerate(header)}

    def group(pattern, n):
        names = [pattern.format(i) for i in range(n)]
        if not all(nm in col for nm in names):
            return None
        return np.array([[float(r[col[nm]]) for nm in names] for r in body]).tolist()

    return {
        "header": header,
        "rows": len(body),
        "timestamp": [r[col["timestamp"]] for r in body] if "timestamp" in col else None,
        "q": group("actual_q_{}", 6),
        "qd": group("actual_qd_{}", 6),
        "tau": group("target_moment_{}", 6),
        "tcp": group("actual_TCP_pose_{}", 6),
        "digital_out": [int(r[col["actual_digital_output_bits"]]) for r in body]
        if "actual_digital_output_bits" in col
        else None,
    }


def mcap_topics(path):
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        reader = make_reader(fh)
        counts = Counter()
        channels = {}
        for schema, channel, _message in reader.iter_messages():
            channels[channel.topic] = (
                channel.message_encoding,
                schema.name if schema is not None else None,
            )
            counts[channel.topic] += 1
        summary = reader.get_summary()
        if summary is not None:
            for ch in summary.channels.values():
                sch = summary.schemas.get(ch.schema_id)
                channels.setdefault(ch.topic, (ch.message_encoding, sch.name if sch else None))
    return {
        "topics": {
            t: {"encoding": e, "schema": s, "messages": counts.get(t, 0)}
            for t, (e, s) in sorted(channels.items())
        }
    }


def main():
    kind, path = sys.argv[1], sys.argv[2]
    out = {"plus": plus, "rtde": rtde, "mcap": mcap_topics}[kind](path)
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main()
