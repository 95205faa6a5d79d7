"""Opens every shard of an arthrocut dataset with pyarrow, polars and DuckDB (none of which
knows arthrocut) and checks it against the manifest and the committed shard schemas.

Usage: check_dataset.py DATASET SCHEMAS_DIR

For each shard the manifest lists: the file's size equals `bytes`; pyarrow, polars and DuckDB
each count `rows` rows; the column names and order equal the schema file's fields; the
non-nullable columns hold no nulls; the file metadata carries the family, schema version and
registry hash the manifest gives, and every field with a unit carries it in its metadata.
Prints one line per shard and a summary `check_dataset: N shards, R rows, 3 readers, K
problems`; exits 1 on any problem.
"""

import json
import sys
from pathlib import Path

import duckdb
import polars as pl
import pyarrow.parquet as pq


def main() -> int:
    root = Path(sys.argv[1])
    schemas = Path(sys.argv[2])
    manifest = json.loads((root / "manifest.json").read_text())
    problems = []
    total = 0
    con = duckdb.connect()
    for s in manifest["shards"]:
        path = root / s["path"]
        spec = json.loads((schemas / f"{s['family']}.schema.json").read_text())

        def bad(msg):
            problems.append(f"{s['path']}: {msg}")

        if path.stat().st_size != s["bytes"]:
            bad(f"{path.stat().st_size} bytes, manifest says {s['bytes']}")
        table = pq.read_table(path)
        file_meta = pq.read_metadata(path).metadata or {}
        meta = {k.decode(): v.decode() for k, v in file_meta.items()}
        names = [f["name"] for f in spec["fields"]]
        if table.column_names != names:
            bad(f"columns {table.column_names} differ from the schema's {names}")
        for f in spec["fields"]:
            if f["name"] not in table.column_names:
                continue
            col = table.column(f["name"])
            if not f["nullable"] and col.null_count:
                bad(f"{f['name']} is not nullable but holds {col.null_count} nulls")
            if f.get("unit"):
                fm = table.schema.field(f["name"]).metadata or {}
                if fm.get(b"unit", b"").decode() != f["unit"]:
                    bad(f"{f['name']}: unit {fm.get(b'unit')} != {f['unit']}")
        for key, want in [
            ("arthrocut.shard", s["family"]),
            ("arthrocut.schema_version", str(s["schema_version"])),
            ("arthrocut.registry_hash", manifest["registry_hash"]),
            ("arthrocut.case_id", s["case_id"]),
        ]:
            if meta.get(key) != want:
                bad(f"metadata {key} = {meta.get(key)!r}, expected {want!r}")
        counts = {
            "pyarrow": table.num_rows,
            "polars": pl.read_parquet(path).height,
            "duckdb": con.execute("SELECT count(*) FROM read_parquet(?)", [str(path)]).fetchone()[0],
        }
        for reader, n in counts.items():
            if n != s["rows"]:
                bad(f"{reader} reads {n} rows, manifest says {s['rows']}")
        total += s["rows"]
        print(f"{s['path']}: {s['rows']} rows, {len(names)} columns, readers {counts}")
    for p in problems:
        print("PROBLEM", p)
    print(
        f"check_dataset: {len(manifest['shards'])} shards, {total} rows, 3 readers, {len(problems)} problems"
    )
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
