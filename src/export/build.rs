//! `arthrocut build`: one case through ingest → align → tokenize → export into a dataset
//! folder, with per-stage times. Layout (`docs/shards.md` §Dataset):
//!
//! ```text
//! DATASET/
//!   manifest.json                      dataset + schema versions, cases, shards (rows, bytes, BLAKE3)
//!   cases/<case_id>.json               per case: QA summary and provenance (clock fits, latency)
//!   shards/<family>/<case_id>.parquet  timeline, tast, agt, pit
//! ```
//!
//! Every file is written atomically (temporary file + rename) and the manifest last, so an
//! interrupted build leaves the previous manifest describing complete files; a rerun rewrites
//! the case's shards with identical bytes.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::parquet::{ParquetOptions, ShardInfo, write_shard};
use crate::error::{Error, IoContext, Result};
use crate::fsio::write_atomic;
use crate::ingest::case_streams::{Case, read_streams};

/// Version of the dataset layout and manifest format.
pub const DATASET_VERSION: u32 = 1;

/// Seconds spent in each stage of one case.
#[derive(Debug, Clone, Default, Serialize)]
pub struct StageTimes {
    /// Reading imaging, plan, registration and every stream.
    pub ingest_s: f64,
    /// Clock fits, latency and the timeline.
    pub align_s: f64,
    /// PIT, TAST and AGT.
    pub tokenize_s: f64,
    /// Writing shards and the manifest.
    pub export_s: f64,
}

/// A shard as the manifest lists it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShardEntry {
    /// Family (`timeline`, `tast`, `agt`, `pit`).
    pub family: String,
    /// Case id.
    pub case_id: String,
    /// Path relative to the dataset root.
    pub path: String,
    /// Rows.
    pub rows: u64,
    /// File size.
    pub bytes: u64,
    /// BLAKE3 of the file, hex.
    pub blake3: String,
    /// Schema version of the family.
    pub schema_version: u32,
}

/// `manifest.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// [`DATASET_VERSION`].
    pub dataset_version: u32,
    /// arthrocut version that wrote the dataset.
    pub tool_version: String,
    /// Token registry version and hash.
    pub registry_version: u32,
    /// Token registry hash.
    pub registry_hash: String,
    /// Schema version per shard family.
    pub schema_versions: BTreeMap<String, u32>,
    /// Case ids with the path of their case record.
    pub cases: BTreeMap<String, String>,
    /// Every shard, sorted by family then case.
    pub shards: Vec<ShardEntry>,
}

impl Manifest {
    fn empty() -> Manifest {
        let doc = crate::tokenize::registry::registry_doc();
        Manifest {
            dataset_version: DATASET_VERSION,
            tool_version: env!("CARGO_PKG_VERSION").into(),
            registry_version: doc.version,
            registry_hash: doc.hash,
            schema_versions: super::schema::shard_schemas()
                .into_iter()
                .map(|s| (s.family, s.version))
                .collect(),
            cases: BTreeMap::new(),
            shards: Vec::new(),
        }
    }

    /// Reads `DATASET/manifest.json`.
    pub fn read(dataset: &Path) -> Result<Manifest> {
        let p = dataset.join("manifest.json");
        let text = std::fs::read_to_string(&p).at(&p)?;
        serde_json::from_str(&text).map_err(|e| Error::at_line(&p, e.line() as u64, e.to_string()))
    }
}

/// What `build` did for one case.
#[derive(Debug, Clone, Serialize)]
pub struct BuildReport {
    /// Case id.
    pub case_id: String,
    /// The shards written.
    pub shards: Vec<ShardEntry>,
    /// Stage times.
    pub times: StageTimes,
    /// Token QA counts.
    pub qa: crate::tokenize::run::TokenQa,
    /// Curation flags (default thresholds), also in the case record.
    pub flags: Vec<super::curation::Flag>,
}

fn entry(root: &Path, family: &str, case_id: &str, version: u32, info: ShardInfo) -> ShardEntry {
    ShardEntry {
        family: family.into(),
        case_id: case_id.into(),
        path: info
            .path
            .strip_prefix(root)
            .unwrap_or(&info.path)
            .to_string_lossy()
            .replace('\\', "/"),
        rows: info.rows,
        bytes: info.bytes,
        blake3: info.blake3,
        schema_version: version,
    }
}

/// Removes temporary files (`.<name>.tmp-<pid>`) that a killed build left in `dataset`: only
/// those whose writing process no longer runs (Linux `/proc`; elsewhere none are removed).
pub fn sweep_temporaries(dataset: &Path) -> Result<usize> {
    if !Path::new("/proc/self").exists() {
        return Ok(0);
    }
    let mut removed = 0;
    let mut dirs = vec![dataset.to_path_buf()];
    while let Some(d) = dirs.pop() {
        let Ok(entries) = std::fs::read_dir(&d) else {
            continue;
        };
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                dirs.push(p);
                continue;
            }
            let name = e.file_name().to_string_lossy().into_owned();
            let Some(pid) = name
                .starts_with('.')
                .then(|| name.rsplit_once(".tmp-"))
                .flatten()
                .and_then(|(_, pid)| pid.parse::<u32>().ok())
            else {
                continue;
            };
            if !Path::new("/proc").join(pid.to_string()).exists() {
                std::fs::remove_file(&p).at(&p)?;
                removed += 1;
            }
        }
    }
    Ok(removed)
}

/// A case through ingest, align and tokenize: what `build` exports and `tokenize` writes.
pub struct PreparedCase {
    /// The opened case.
    pub case: Case,
    /// Imaging, plan and registration.
    pub preop: crate::ingest::preop::Preop,
    /// Every stream.
    pub streams: crate::ingest::case_streams::Streams,
    /// Clocks, latency and the timeline.
    pub aligned: crate::align::run::Aligned,
    /// PIT, TAST and AGT.
    pub tokens: crate::tokenize::run::CaseTokens,
}

/// Runs ingest → align → tokenize on `case_dir` with default options, timing each stage
/// into `times`.
pub fn prepare_case(case_dir: &Path, times: &mut StageTimes) -> Result<PreparedCase> {
    let t = Instant::now();
    let case = Case::open(case_dir)?;
    let (preop, streams) = rayon::join(
        || crate::ingest::preop::read_preop(&case, &Default::default()),
        || read_streams(&case),
    );
    let (preop, streams) = (preop?, streams?);
    times.ingest_s = t.elapsed().as_secs_f64();

    let t = Instant::now();
    let aligned = crate::align::run::align_case(
        &case,
        &streams,
        &preop.plan,
        &preop.registration,
        &Default::default(),
    )?;
    times.align_s = t.elapsed().as_secs_f64();

    let t = Instant::now();
    let tokens = crate::tokenize::run::tokenize_case(
        &case,
        &streams,
        &preop,
        &aligned,
        &Default::default(),
    )?;
    times.tokenize_s = t.elapsed().as_secs_f64();
    Ok(PreparedCase {
        case,
        preop,
        streams,
        aligned,
        tokens,
    })
}

/// Builds one case into `dataset` (created if missing) and updates its manifest.
pub fn build_case(case_dir: &Path, dataset: &Path) -> Result<BuildReport> {
    let mut times = StageTimes::default();
    if dataset.exists() {
        sweep_temporaries(dataset)?;
    }
    let prepared = prepare_case(case_dir, &mut times)?;
    // QA (issue 8): curation flags for the case record, series for the report.
    let flags = super::curation::evaluate(&prepared, &super::curation::CurationConfig::default());
    let series = super::series::case_series(&prepared);
    let PreparedCase {
        case,
        aligned,
        tokens,
        ..
    } = prepared;

    let t = Instant::now();
    let id = case.manifest.case_id.clone();
    let opts = ParquetOptions::default();
    let hash = crate::tokenize::registry::registry_doc().hash;
    let dir = |family: &str| -> Result<PathBuf> {
        let d = dataset.join("shards").join(family);
        std::fs::create_dir_all(&d).at(&d)?;
        Ok(d.join(format!("{id}.parquet")))
    };
    let tl = &aligned.timeline;
    let tl_batch = super::timeline_shard::timeline_batch(tl)?;
    let tl_meta = super::timeline_shard::timeline_meta(tl, &id, &hash);
    let tl_info = write_shard(
        &dir("timeline")?,
        &tl_batch.schema(),
        [Ok(tl_batch.clone())],
        &tl_meta,
        &opts,
    )?;
    let mut shards = vec![entry(
        dataset,
        "timeline",
        &id,
        super::timeline_shard::TIMELINE_SCHEMA_VERSION,
        tl_info,
    )];
    use super::token_shards as ts;
    let families = [
        (ts::tast_spec(), ts::tast_batch(tl, &tokens)?),
        (ts::agt_spec(), ts::agt_batch(&tokens)?),
        (ts::pit_spec(), ts::pit_batch(&id, &tokens)?),
    ];
    for (spec, (schema, batch)) in families {
        let image_opts = ParquetOptions {
            rows_per_group: if spec.family == "pit" {
                8
            } else {
                opts.rows_per_group
            },
            ..opts
        };
        let info = write_shard(
            &dir(&spec.family)?,
            &schema,
            [Ok(batch)],
            &ts::token_meta(&spec, &id),
            &image_opts,
        )?;
        shards.push(entry(dataset, &spec.family, &id, spec.version, info));
    }

    // The case record: QA and provenance.
    let cases_dir = dataset.join("cases");
    std::fs::create_dir_all(&cases_dir).at(&cases_dir)?;
    let record = serde_json::json!({
        "case_id": id,
        "knee_side": case.manifest.knee_side,
        "grid": tl.grid,
        "provenance": aligned.provenance,
        "token_qa": tokens.qa,
        "pit": {
            "femur": tokens.pit.femur,
            "tibia": tokens.pit.tibia,
            "unknown_landmarks": tokens.pit.unknown_landmarks,
        },
        "curation": { "flags": flags },
    });
    let rel = format!("cases/{id}.json");
    write_atomic(
        &dataset.join(&rel),
        (serde_json::to_string_pretty(&record).map_err(|e| Error::Config(e.to_string()))? + "\n")
            .as_bytes(),
    )?;
    write_atomic(
        &dataset.join(format!("cases/{id}.series.json")),
        (serde_json::to_string(&series).map_err(|e| Error::Config(e.to_string()))? + "\n")
            .as_bytes(),
    )?;

    // The manifest, last: replace this case's entries, keep the others.
    let mut manifest = match Manifest::read(dataset) {
        Ok(m) => m,
        Err(Error::Io { .. }) => Manifest::empty(),
        Err(e) => return Err(e),
    };
    let fresh = Manifest::empty();
    if manifest.registry_hash != fresh.registry_hash {
        return Err(Error::invalid(
            dataset.join("manifest.json"),
            format!(
                "the dataset was built with token registry {}, this arthrocut has {}: build into a new dataset",
                manifest.registry_hash, fresh.registry_hash
            ),
        ));
    }
    manifest.schema_versions = fresh.schema_versions;
    manifest.tool_version = fresh.tool_version;
    manifest.cases.insert(id.clone(), rel);
    manifest.shards.retain(|s| s.case_id != id);
    manifest.shards.extend(shards.iter().cloned());
    manifest
        .shards
        .sort_by(|a, b| (&a.family, &a.case_id).cmp(&(&b.family, &b.case_id)));
    write_atomic(
        &dataset.join("manifest.json"),
        (serde_json::to_string_pretty(&manifest).map_err(|e| Error::Config(e.to_string()))? + "\n")
            .as_bytes(),
    )?;
    times.export_s = t.elapsed().as_secs_f64();
    Ok(BuildReport {
        case_id: id,
        shards,
        times,
        qa: tokens.qa,
        flags,
    })
}
