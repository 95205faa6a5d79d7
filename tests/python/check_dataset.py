"""Opens every shard of an arthrocut dataset with pyarrow, polars and DuckDB (none of which
knows arthrocut) and checks it against the manifest and the committed shard schemas.

Usage: check_dataset.py DATASET SCHEMAS_DIR

For each shard the manifest lists: the file's size equals `bytes`; pyarrow, polars and DuckDB
each count `rows` rows; the column names and order equal the schema file's fields; the
non-nullable columns hold no nulls; the file metadata carries the family, schema version and
registry hash the manifest gives, and every field with a unit carries it in its metadata.
Then loads the trainer exports with Hugging Face `datasets` (the ms-swift / LLaMA-Factory
JSONL and the LLaMA-Factory Parquet of every split, as `dataset_info.json` names them) and the
Qwen-VL JSON with `json`: row counts equal the manifest's samples per split, every image exists
under the dataset root, and each row holds one `<image>` per listed image.
Prints one line per shard and a summary `check_dataset: N shards, R rows, 3 readers, K
problems` and `check_exports: S samples, F files, K problems`; exits 1 on any problem.
"""

import json
import os
import sys
import tempfile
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
    stat_problems = check_stats(root, manifest)
    export_problems = check_exports(root, manifest)
    return 1 if problems or export_problems or stat_problems else 0


def check_stats(root: Path, manifest: dict) -> list:
    """The manifest's per-field statistics against numpy over the pooled shard columns."""
    import numpy as np

    problems = []
    checked = 0
    for family, field, index in [
        ("timeline", "q_rad[0]", 0),
        ("timeline", "blade_distance_mm", None),
        ("timeline", "ee_translation_mm[2]", 2),
        ("samples", "prompt_tokens", None),
    ]:
        col = field.split("[")[0]
        values = []
        for s in manifest["shards"]:
            if s["family"] != family:
                continue
            c = pq.read_table(root / s["path"], columns=[col]).column(col).to_pylist()
            for v in c:
                if v is None:
                    continue
                values.append(v[index] if index is not None else v)
        got = manifest["stats"][family][field]
        v = np.array(values, dtype=float)
        span = float(v.max() - v.min()) or 1.0
        want = {
            "count": len(v), "min": v.min(), "max": v.max(), "mean": v.mean(), "std": v.std(),
        }
        for k, w in want.items():
            if abs(got[k] - w) > 1e-9 * max(1.0, abs(w)):
                problems.append(f"stats {family}.{field}.{k} = {got[k]}, numpy {w}")
        # Merged from 101-point sketches: within one percentile of rank of the pooled value.
        for k, q in [("q01", 0.01), ("q99", 0.99)]:
            lo, hi = np.quantile(v, [max(0.0, q - 0.01), min(1.0, q + 0.01)])
            if not (lo - 1e-9 * span <= got[k] <= hi + 1e-9 * span):
                problems.append(
                    f"stats {family}.{field}.{k} = {got[k]}, numpy [{lo}, {hi}] at q ± 0.01"
                )
        checked += 1
    for p in problems:
        print("PROBLEM", p)
    print(f"check_stats: {checked} fields against numpy, {len(problems)} problems")
    return problems


def check_exports(root: Path, manifest: dict) -> list:
    """The trainer exports through `datasets` (offline, cache in a temporary folder)."""
    os.environ["HF_HUB_OFFLINE"] = "1"
    os.environ["HF_DATASETS_CACHE"] = tempfile.mkdtemp(prefix="hf-cache-")
    import datasets

    datasets.disable_progress_bars()
    problems = []
    info = json.loads((root / "dataset_info.json").read_text())
    per_split = {}
    for case, e in manifest["case_info"].items():
        per_split[e["split"]] = per_split.get(e["split"], 0) + e["samples"]
    samples = files = 0
    for split, want in sorted(per_split.items()):
        for name, kind, ext in [
            (f"arthrocut_{split}", "json", "jsonl"),
            (f"arthrocut_{split}_parquet", "parquet", "parquet"),
        ]:
            entry = info.get(name)
            if entry is None:
                problems.append(f"dataset_info.json lacks {name}")
                continue
            folder = root / entry["file_name"]
            paths = sorted(str(p) for p in folder.glob(f"*.{ext}"))
            files += len(paths)
            ds = datasets.load_dataset(kind, data_files={split: paths}, split=split)
            if ds.num_rows != want:
                problems.append(f"{name}: datasets reads {ds.num_rows} rows, manifest says {want}")
            if set(ds.column_names) < {"messages", "images"}:
                problems.append(f"{name}: columns {ds.column_names}")
                continue
            for i, row in enumerate(ds):
                tags = sum(m["content"].count("<image>") for m in row["messages"])
                if tags != len(row["images"]):
                    problems.append(f"{name} row {i}: {tags} <image> tags, {len(row['images'])} images")
                roles = [m["role"] for m in row["messages"]]
                if roles != ["system", "user", "assistant"]:
                    problems.append(f"{name} row {i}: roles {roles}")
                for im in row["images"]:
                    if not (root / im).is_file():
                        problems.append(f"{name} row {i}: image {im} missing")
            samples += ds.num_rows if kind == "json" else 0
            print(f"{name}: datasets loaded {ds.num_rows} rows from {len(paths)} files")
        n = 0
        for p in sorted((root / "exports" / "qwen_vl" / split).glob("*.json")):
            files += 1
            for i, row in enumerate(json.loads(p.read_text())):
                n += 1
                images = row.get("images") or ([row["image"]] if "image" in row else [])
                tags = sum(c["value"].count("<image>") for c in row["conversations"])
                if tags != len(images):
                    problems.append(f"{p.name} row {i}: {tags} <image> tags, {len(images)} images")
                if [c["from"] for c in row["conversations"]] != ["human", "gpt"]:
                    problems.append(f"{p.name} row {i}: turns are not human, gpt")
                for im in images:
                    if not (root / im).is_file():
                        problems.append(f"{p.name} row {i}: image {im} missing")
        if n != want:
            problems.append(f"qwen_vl/{split}: {n} rows, manifest says {want}")
    for p in problems:
        print("PROBLEM", p)
    print(f"check_exports: {samples} samples, {files} files, {len(problems)} problems")
    return problems


if __name__ == "__main__":
    sys.exit(main())
