//! The Parquet shard writer every shard family goes through: zstd, row groups sized for
//! streaming readers, `arthrocut.*` file key-value metadata next to the Arrow schema (whose
//! field metadata — units — parquet-rs keeps in the `ARROW:schema` entry), deterministic
//! bytes, and an atomic write (temp file in the same folder, fsync, rename). The reader side,
//! [`read_shard_schema`], reads only the footer so validation never touches bulk data.
//!
//! Determinism: parquet-rs writes no timestamps; `created_by` is parquet-rs's constant
//! `parquet-rs version <its version>`; the encoded Arrow schema sorts every metadata map; the
//! key-value list is written in the order [`ShardMeta::key_values`] gives (fixed keys, then
//! `extra` sorted by key). Same batches + same options ⇒ same bytes.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::RecordBatch;
use arrow_schema::SchemaRef;
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;

use crate::error::{Error, IoContext, Result};

/// File metadata key: the shard family's schema version (decimal integer).
pub const KEY_SCHEMA_VERSION: &str = "arthrocut.schema_version";
/// File metadata key: the shard family name, e.g. `timeline`.
pub const KEY_SHARD: &str = "arthrocut.shard";
/// File metadata key: hash of the token registry the dataset was built with.
pub const KEY_REGISTRY_HASH: &str = "arthrocut.registry_hash";
/// File metadata key: the arthrocut version that wrote the file.
pub const KEY_VERSION: &str = "arthrocut.version";
/// File metadata key: the case the shard was cut from (per-case shards only).
pub const KEY_CASE_ID: &str = "arthrocut.case_id";
/// Prefix of every arthrocut file metadata key.
pub const KEY_PREFIX: &str = "arthrocut.";

/// What a shard says about itself in the file's key-value metadata.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ShardMeta {
    /// Shard family, e.g. `timeline` ([`KEY_SHARD`]).
    pub family: String,
    /// Version of the family's schema ([`KEY_SCHEMA_VERSION`]).
    pub schema_version: u32,
    /// Token registry hash ([`KEY_REGISTRY_HASH`]).
    pub registry_hash: String,
    /// Case id for per-case shards ([`KEY_CASE_ID`]; omitted when `None`).
    pub case_id: Option<String>,
    /// Family-specific entries, full keys (e.g. `arthrocut.joints` → `6`).
    pub extra: BTreeMap<String, String>,
}

impl ShardMeta {
    /// The key-value pairs written to the file, in file order: schema version, family,
    /// registry hash, arthrocut version, case id (if any), then `extra` by key.
    pub fn key_values(&self) -> Vec<(String, String)> {
        let mut kv = vec![
            (KEY_SCHEMA_VERSION.into(), self.schema_version.to_string()),
            (KEY_SHARD.into(), self.family.clone()),
            (KEY_REGISTRY_HASH.into(), self.registry_hash.clone()),
            (KEY_VERSION.into(), env!("CARGO_PKG_VERSION").into()),
        ];
        if let Some(id) = &self.case_id {
            kv.push((KEY_CASE_ID.into(), id.clone()));
        }
        kv.extend(self.extra.iter().map(|(k, v)| (k.clone(), v.clone())));
        kv
    }
}

/// How shards are encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ParquetOptions {
    /// zstd level, 1..=22 (default 3).
    pub zstd_level: i32,
    /// Largest row group, rows (default 4096: a streaming reader holds one row group).
    pub rows_per_group: usize,
    /// Optional cap on a row group's estimated encoded size, bytes: for shards with big rows
    /// (images) set e.g. 64 MiB; a group closes at whichever limit comes first (default none).
    pub max_group_bytes: Option<usize>,
}

impl Default for ParquetOptions {
    fn default() -> Self {
        ParquetOptions {
            zstd_level: 3,
            rows_per_group: 4096,
            max_group_bytes: None,
        }
    }
}

impl ParquetOptions {
    /// The writer properties, or [`Error::Config`] for an unusable option.
    fn properties(&self, meta: &ShardMeta, schema: &SchemaRef) -> Result<WriterProperties> {
        let level = ZstdLevel::try_new(self.zstd_level)
            .map_err(|e| Error::Config(format!("parquet zstd level {}: {e}", self.zstd_level)))?;
        if self.rows_per_group == 0 {
            return Err(Error::Config(
                "parquet rows per row group must be at least 1".into(),
            ));
        }
        if self.max_group_bytes == Some(0) {
            return Err(Error::Config(
                "parquet row group byte cap must be at least 1".into(),
            ));
        }
        let kv = meta
            .key_values()
            .into_iter()
            .map(|(k, v)| KeyValue::new(k, v))
            .collect();
        let mut builder = WriterProperties::builder()
            .set_compression(Compression::ZSTD(level))
            .set_max_row_group_row_count(Some(self.rows_per_group))
            .set_max_row_group_bytes(self.max_group_bytes)
            .set_key_value_metadata(Some(kv));
        // Measured values rarely repeat: a dictionary attempt on a numeric column hashes every
        // value only to fall back to plain encoding. Text and flags keep their dictionaries.
        for f in schema.fields() {
            if f.data_type().is_numeric() {
                builder = builder.set_column_dictionary_enabled(
                    parquet::schema::types::ColumnPath::from(f.name().as_str()),
                    false,
                );
            }
        }
        Ok(builder.build())
    }
}

/// A shard on disk.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ShardInfo {
    /// Where it is.
    pub path: PathBuf,
    /// Rows written.
    pub rows: u64,
    /// File size, bytes.
    pub bytes: u64,
    /// BLAKE3 of the file, lowercase hex.
    pub blake3: String,
}

/// Hashes and counts what passes through to the file.
struct Hashing<W> {
    inner: W,
    hasher: blake3::Hasher,
    bytes: u64,
}

impl<W: Write> Write for Hashing<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.hasher.update(&buf[..n]);
        self.bytes += n as u64;
        Ok(n)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

/// Writes `batches` (each with exactly `schema`'s fields) as one Parquet shard at `path`,
/// atomically: the bytes go to `.<name>.tmp-<pid>` in the same folder, are fsynced, and the
/// temp file is renamed over `path`; on any failure the temp file is removed and `path` is
/// untouched. An empty iterator writes a valid shard with zero rows.
pub fn write_shard<I>(
    path: &Path,
    schema: &SchemaRef,
    batches: I,
    meta: &ShardMeta,
    opts: &ParquetOptions,
) -> Result<ShardInfo>
where
    I: IntoIterator<Item = Result<RecordBatch>>,
{
    let props = opts.properties(meta, schema)?;
    let name = path
        .file_name()
        .ok_or_else(|| Error::invalid(path, "a shard path must end in a file name"))?;
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let tmp = dir.join(format!(
        ".{}.tmp-{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    let written = write_to(&tmp, path, schema, batches, props);
    let (rows, bytes, blake3) = match written {
        Ok(w) => w,
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            return Err(e);
        }
    };
    if let Err(e) = std::fs::rename(&tmp, path) {
        let _ = std::fs::remove_file(&tmp);
        return Err(Error::io(path, e));
    }
    // Make the rename itself durable (best effort where directories cannot be opened).
    if let Ok(d) = File::open(&dir) {
        d.sync_all().at(&dir)?;
    }
    Ok(ShardInfo {
        path: path.to_path_buf(),
        rows,
        bytes,
        blake3,
    })
}

/// Writes the whole file to `tmp` and fsyncs it; errors name `path` (the shard) except for
/// I/O on the temp file itself.
fn write_to<I>(
    tmp: &Path,
    path: &Path,
    schema: &SchemaRef,
    batches: I,
    props: WriterProperties,
) -> Result<(u64, u64, String)>
where
    I: IntoIterator<Item = Result<RecordBatch>>,
{
    let file = File::create(tmp).at(tmp)?;
    let sink = Hashing {
        inner: BufWriter::new(file),
        hasher: blake3::Hasher::new(),
        bytes: 0,
    };
    let parquet_err =
        |e: parquet::errors::ParquetError| Error::invalid(path, format!("writing Parquet: {e}"));
    let mut writer =
        ArrowWriter::try_new(sink, Arc::clone(schema), Some(props)).map_err(parquet_err)?;
    let mut rows = 0u64;
    for (i, batch) in batches.into_iter().enumerate() {
        let batch = batch?;
        if batch.schema().fields() != schema.fields() {
            return Err(Error::invalid(
                path,
                format!(
                    "batch {i} does not have the shard's schema: [{}] vs [{}]",
                    field_list(&batch.schema()),
                    field_list(schema)
                ),
            ));
        }
        rows += batch.num_rows() as u64;
        writer.write(&batch).map_err(parquet_err)?;
    }
    let sink = writer.into_inner().map_err(parquet_err)?;
    let Hashing {
        inner,
        hasher,
        bytes,
    } = sink;
    let file = inner
        .into_inner()
        .map_err(|e| Error::io(tmp, e.into_error()))?;
    file.sync_all().at(tmp)?;
    Ok((rows, bytes, hasher.finalize().to_hex().to_string()))
}

/// `name: type` of every field, for error messages.
fn field_list(schema: &arrow_schema::Schema) -> String {
    schema
        .fields()
        .iter()
        .map(|f| format!("{}: {}", f.name(), f.data_type()))
        .collect::<Vec<_>>()
        .join(", ")
}

/// What a shard's footer says.
#[derive(Debug, Clone, PartialEq)]
pub struct ShardFooter {
    /// The Arrow schema (from `ARROW:schema`, field metadata included), with the file's
    /// key-value metadata merged into the schema metadata as parquet-rs does.
    pub schema: SchemaRef,
    /// The file's key-value metadata without the `ARROW:schema` blob, by key.
    pub metadata: BTreeMap<String, String>,
    /// Rows in the file.
    pub rows: u64,
    /// Row groups in the file.
    pub row_groups: usize,
}

/// Reads only the footer of the shard at `path`. A missing, non-Parquet or truncated file
/// is an error naming it.
pub fn read_shard_schema(path: &Path) -> Result<ShardFooter> {
    let file = File::open(path).at(path)?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| {
        Error::invalid(
            path,
            format!("not a readable Parquet file (truncated or not Parquet?): {e}"),
        )
    })?;
    let md = builder.metadata().file_metadata();
    let rows = u64::try_from(md.num_rows())
        .map_err(|_| Error::invalid(path, format!("the footer claims {} rows", md.num_rows())))?;
    let metadata = md
        .key_value_metadata()
        .into_iter()
        .flatten()
        .filter(|kv| kv.key != parquet::arrow::ARROW_SCHEMA_META_KEY)
        .map(|kv| (kv.key.clone(), kv.value.clone().unwrap_or_default()))
        .collect();
    Ok(ShardFooter {
        schema: Arc::clone(builder.schema()),
        metadata,
        rows,
        row_groups: builder.metadata().num_row_groups(),
    })
}

#[cfg(test)]
mod tests {
    use arrow_array::{Float64Array, Int64Array};
    use arrow_schema::{DataType, Field, Schema};

    use super::*;

    fn meta() -> ShardMeta {
        ShardMeta {
            family: "test".into(),
            schema_version: 7,
            registry_hash: "abc".into(),
            case_id: Some("case-1".into()),
            extra: BTreeMap::from([("arthrocut.zz".into(), "1".into())]),
        }
    }

    /// A schema built afresh each call: its metadata maps get new hash seeds, so byte
    /// equality across calls also covers metadata ordering.
    fn batch(n: i64) -> (SchemaRef, RecordBatch) {
        let unit = |u: &str| {
            std::collections::HashMap::from([
                ("unit".to_string(), u.to_string()),
                ("a".to_string(), "1".to_string()),
                ("b".to_string(), "2".to_string()),
                ("c".to_string(), "3".to_string()),
            ])
        };
        let schema = Arc::new(Schema::new(vec![
            Field::new("t_ns", DataType::Int64, false).with_metadata(unit("ns")),
            Field::new("x_mm", DataType::Float64, true).with_metadata(unit("mm")),
        ]));
        let b = RecordBatch::try_new(
            Arc::clone(&schema),
            vec![
                Arc::new(Int64Array::from_iter_values(0..n)),
                Arc::new(Float64Array::from_iter(
                    (0..n).map(|i| (i % 3 != 0).then_some(i as f64 * 0.5)),
                )),
            ],
        )
        .unwrap();
        (schema, b)
    }

    #[test]
    fn writes_are_deterministic_atomic_and_keep_metadata() {
        let dir = tempfile::tempdir().unwrap();
        let opts = ParquetOptions {
            rows_per_group: 100,
            ..Default::default()
        };
        let mut hashes = Vec::new();
        for name in ["a.parquet", "b.parquet"] {
            let (schema, b) = batch(1000);
            let info =
                write_shard(&dir.path().join(name), &schema, [Ok(b)], &meta(), &opts).unwrap();
            assert_eq!(info.rows, 1000);
            let bytes = std::fs::read(&info.path).unwrap();
            assert_eq!(info.bytes, bytes.len() as u64);
            assert_eq!(info.blake3, blake3::hash(&bytes).to_hex().to_string());
            hashes.push(bytes);
        }
        assert!(hashes[0] == hashes[1], "two writes differ");
        let left: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.contains(".tmp-"))
            .collect();
        assert!(left.is_empty(), "temp files left: {left:?}");

        let f = read_shard_schema(&dir.path().join("a.parquet")).unwrap();
        assert_eq!((f.rows, f.row_groups), (1000, 10));
        assert_eq!(f.metadata[KEY_SCHEMA_VERSION], "7");
        assert_eq!(f.metadata[KEY_SHARD], "test");
        assert_eq!(f.metadata[KEY_REGISTRY_HASH], "abc");
        assert_eq!(f.metadata[KEY_CASE_ID], "case-1");
        assert_eq!(f.metadata[KEY_VERSION], env!("CARGO_PKG_VERSION"));
        assert_eq!(f.metadata["arthrocut.zz"], "1");
        let x = f.schema.field_with_name("x_mm").unwrap();
        assert_eq!(x.metadata()["unit"], "mm");
        // No timestamp, and created_by is parquet-rs's constant.
        let file = File::open(dir.path().join("a.parquet")).unwrap();
        let b = ParquetRecordBatchReaderBuilder::try_new(file).unwrap();
        assert_eq!(
            b.metadata().file_metadata().created_by(),
            Some(parquet::file::properties::DEFAULT_CREATED_BY)
        );
    }

    #[test]
    fn a_zero_row_shard_is_valid() {
        let dir = tempfile::tempdir().unwrap();
        let (schema, _) = batch(1);
        let p = dir.path().join("empty.parquet");
        let info = write_shard(&p, &schema, [], &meta(), &Default::default()).unwrap();
        assert_eq!(info.rows, 0);
        assert_eq!(read_shard_schema(&p).unwrap().rows, 0);
    }

    #[test]
    fn failed_writes_name_the_path_and_leave_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let (schema, b) = batch(10);
        // A folder that does not exist, and a "folder" that is a file (fails even as root).
        let missing = dir.path().join("nope/x.parquet");
        let e = write_shard(
            &missing,
            &schema,
            [Ok(b.clone())],
            &meta(),
            &Default::default(),
        )
        .unwrap_err();
        assert!(e.to_string().contains("nope"), "{e}");
        std::fs::write(dir.path().join("file"), b"x").unwrap();
        let under_file = dir.path().join("file/x.parquet");
        let e = write_shard(
            &under_file,
            &schema,
            [Ok(b.clone())],
            &meta(),
            &Default::default(),
        )
        .unwrap_err();
        assert!(e.to_string().contains("file"), "{e}");
        // A failing batch source: the error passes through, no temp file, no shard.
        let p = dir.path().join("bad.parquet");
        let e = write_shard(
            &p,
            &schema,
            [
                Ok(b.clone()),
                Err(Error::invalid("frames/0001.png", "broken")),
            ],
            &meta(),
            &Default::default(),
        )
        .unwrap_err();
        assert!(e.to_string().contains("frames/0001.png"), "{e}");
        // A batch with another schema.
        let other = RecordBatch::try_new(
            Arc::new(Schema::new(vec![Field::new("y", DataType::Int64, false)])),
            vec![Arc::new(Int64Array::from(vec![1]))],
        )
        .unwrap();
        let e = write_shard(&p, &schema, [Ok(other)], &meta(), &Default::default()).unwrap_err();
        assert!(e.to_string().contains("bad.parquet") && e.to_string().contains("batch 0"));
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names, ["file"]);
    }

    #[test]
    fn bad_options_are_config_errors() {
        let dir = tempfile::tempdir().unwrap();
        let (schema, b) = batch(3);
        for opts in [
            ParquetOptions {
                zstd_level: 99,
                ..Default::default()
            },
            ParquetOptions {
                rows_per_group: 0,
                ..Default::default()
            },
            ParquetOptions {
                max_group_bytes: Some(0),
                ..Default::default()
            },
        ] {
            let e = write_shard(
                &dir.path().join("x.parquet"),
                &schema,
                [Ok(b.clone())],
                &meta(),
                &opts,
            )
            .unwrap_err();
            assert!(matches!(e, Error::Config(_)), "{e}");
        }
    }

    #[test]
    fn truncated_and_foreign_files_are_clean_errors() {
        let dir = tempfile::tempdir().unwrap();
        let (schema, b) = batch(500);
        let p = dir.path().join("whole.parquet");
        write_shard(&p, &schema, [Ok(b)], &meta(), &Default::default()).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        let n = bytes.len();
        for cut in [0, 3, 4, 8, 100, n / 2, n - 100, n - 9, n - 8, n - 4, n - 1] {
            let q = dir.path().join(format!("cut-{cut}.parquet"));
            std::fs::write(&q, &bytes[..cut]).unwrap();
            let e = read_shard_schema(&q).unwrap_err();
            assert!(
                e.to_string().contains(&format!("cut-{cut}.parquet")),
                "cut at {cut}: {e}"
            );
        }
        let q = dir.path().join("text.parquet");
        std::fs::write(&q, b"t_ns,x\n1,2\n").unwrap();
        let e = read_shard_schema(&q).unwrap_err();
        assert!(e.to_string().contains("text.parquet"), "{e}");
        let e = read_shard_schema(&dir.path().join("absent.parquet")).unwrap_err();
        assert!(matches!(e, Error::Io { .. }), "{e}");
    }
}
