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

/// A non-shard file of the dataset (images, trainer exports, the template).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FileEntry {
    /// Path relative to the dataset root.
    pub path: String,
    /// Case id (empty for dataset-wide files).
    pub case_id: String,
    /// File size.
    pub bytes: u64,
    /// BLAKE3 of the file, hex.
    pub blake3: String,
}

impl FileEntry {
    /// Size and BLAKE3 of `dataset/rel`.
    pub fn of(dataset: &Path, rel: &str, case_id: &str) -> Result<FileEntry> {
        let p = dataset.join(rel);
        let bytes = std::fs::read(&p).at(&p)?;
        Ok(FileEntry::from_bytes(rel, case_id, &bytes))
    }

    /// The entry of `rel` holding `bytes` (what was just written there).
    pub fn from_bytes(rel: &str, case_id: &str, bytes: &[u8]) -> FileEntry {
        FileEntry {
            path: rel.into(),
            case_id: case_id.into(),
            bytes: bytes.len() as u64,
            blake3: blake3::hash(bytes).to_hex().to_string(),
        }
    }
}

/// Per case: its split, the keyed hash of its subject, and its QA summary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CaseEntry {
    /// `train`, `val` or `test`.
    pub split: String,
    /// Keyed hash of the subject key (cases of one patient share it).
    pub subject_hash: String,
    /// Keyed hash of the case folder it was built from ([`source_id`]): another folder with
    /// the same case id is refused unless `--force`.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub source: String,
    /// Samples kept.
    pub samples: u64,
    /// Samples dropped by curation.
    pub samples_excluded: u64,
    /// QA summary (token QA, clock-fit residuals, latency, dropouts).
    pub qa: serde_json::Value,
}

/// What curation dropped: one flag of one case with the sample windows it removed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Exclusion {
    /// Case id.
    pub case_id: String,
    /// The rule, its scope, measured value and threshold.
    #[serde(flatten)]
    pub flag: super::curation::Flag,
    /// Window step ranges `[first, last]` of the dropped samples.
    pub windows: Vec<(usize, usize)>,
    /// First target action of each dropped sample (`agt.action_index`).
    pub actions: Vec<usize>,
}

/// Groups a case's dropped samples by the flag that dropped them.
fn exclusions_of(case_id: &str, excluded: &[super::samples::SampleExclusion]) -> Vec<Exclusion> {
    let mut out: Vec<Exclusion> = Vec::new();
    for e in excluded {
        for f in &e.flags {
            match out.iter_mut().find(|x| &x.flag == f) {
                Some(x) => {
                    x.windows.push(e.window);
                    x.actions.push(e.action_index);
                }
                None => out.push(Exclusion {
                    case_id: case_id.into(),
                    flag: f.clone(),
                    windows: vec![e.window],
                    actions: vec![e.action_index],
                }),
            }
        }
    }
    out
}

/// Settings every case of a dataset must share.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetSettings {
    /// Sample options.
    pub samples: super::samples::SampleOptions,
    /// BLAKE3 of the instruction template (`template.toml`).
    pub template_hash: String,
    /// Hash of the split configuration.
    pub split_config_hash: String,
    /// How tokens were counted (`estimate` or the tokenizer.json's hash).
    pub token_count: String,
    /// Hash of the curation thresholds.
    #[serde(default)]
    pub curation_hash: String,
    /// Whether flagged samples were dropped.
    #[serde(default)]
    pub exclude_failing: bool,
    /// Whether cases were built although a clock fit was over `clock.max_uncertainty_ms`
    /// (`--accept-uncertain-clocks`; each such case's flags name the fit).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub accept_uncertain_clocks: bool,
    /// What keys the subject pseudonyms: `public` or `secret <fingerprint>`
    /// ([`super::splits::SubjectKey::label`]).
    #[serde(default)]
    pub subject_key: String,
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
    /// Settings shared by every case (absent in an empty dataset).
    #[serde(default)]
    pub settings: Option<DatasetSettings>,
    /// Split, subject hash and QA per case.
    #[serde(default)]
    pub case_info: BTreeMap<String, CaseEntry>,
    /// Cases per split.
    #[serde(default)]
    pub split_sizes: BTreeMap<String, u64>,
    /// Every other file (images, trainer exports, template), sorted by path.
    #[serde(default)]
    pub files: Vec<FileEntry>,
    /// Samples curation dropped (`--exclude-failing`): per case and rule, the flag (rule,
    /// scope, measured value, threshold) and the windows and actions it dropped.
    #[serde(default)]
    pub exclusions: Vec<Exclusion>,
    /// Per family and numeric field over every case: count, min, max, mean, std, q01, q99.
    #[serde(default)]
    pub stats: BTreeMap<String, BTreeMap<String, super::stats::FieldStats>>,
    /// Per case, the BLAKE3 of its inputs and build options
    /// ([`super::build_all::input_hash`]) when its outputs were complete; a rebuild removes
    /// the entry until the new one is recorded.
    #[serde(default)]
    pub inputs: BTreeMap<String, String>,
}

impl Manifest {
    pub(crate) fn empty() -> Manifest {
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
            settings: None,
            case_info: BTreeMap::new(),
            split_sizes: BTreeMap::new(),
            files: Vec::new(),
            exclusions: Vec::new(),
            stats: BTreeMap::new(),
            inputs: BTreeMap::new(),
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
    /// Split of the case.
    pub split: String,
    /// Samples kept.
    pub samples: usize,
    /// Packs.
    pub packs: usize,
    /// Samples dropped by curation.
    pub samples_excluded: usize,
    /// Curation flags (default thresholds), also in the case record.
    pub flags: Vec<super::curation::Flag>,
    /// What the imaging readers noticed (`CT: …`, `MR: …`): printed by `build`, counted in
    /// the case record (the text may name files, so it is not written).
    pub imaging_warnings: Vec<String>,
}

/// One shard of a case for [`build_case_with`]: how to build its batch and write it.
struct ShardJob<'a> {
    family: &'static str,
    version: u32,
    meta: super::parquet::ShardMeta,
    opts: ParquetOptions,
    /// Summarize the numeric fields into the manifest statistics.
    sketch: bool,
    batch: Box<
        dyn FnOnce() -> Result<(arrow_schema::SchemaRef, arrow_array::RecordBatch)> + Send + 'a,
    >,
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
            // Never through a symbolic link (`file_type` does not follow one).
            let Ok(t) = e.file_type() else { continue };
            if t.is_dir() {
                if e.file_name() != super::commit::STAGING_DIR {
                    dirs.push(p);
                }
                continue;
            }
            if !t.is_file() {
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
///
/// Independent work overlaps: the imaging (volumes, then the PIT block) is read and
/// tokenized beside the streams, and the depth frames are decoded while the streams are
/// aligned. Stage times are wall-clock intervals that sum to the elapsed time: a stage runs
/// from the end of the one before to the end of its last task.
pub fn prepare_case(case_dir: &Path, times: &mut StageTimes) -> Result<PreparedCase> {
    prepare_case_with(case_dir, times, &Default::default(), &Default::default())
}

/// [`prepare_case`] with the align stage's and the imaging reader's options.
pub fn prepare_case_with(
    case_dir: &Path,
    times: &mut StageTimes,
    align: &crate::align::timeline::AlignOptions,
    preop_options: &crate::ingest::preop::PreopOptions,
) -> Result<PreparedCase> {
    use crate::tokenize::run::{case_depth, case_pit, tokenize_case_with};
    let t0 = Instant::now();
    let case = Case::open(case_dir)?;
    let token_options = crate::tokenize::run::TokenizeOptions::default();
    let (plan, registration) =
        crate::ingest::preop::read_plan_and_registration(&case, preop_options)?;
    let (imaging, intraop) = rayon::join(
        || -> Result<_> {
            let preop = crate::ingest::preop::read_preop_with(
                &case,
                preop_options,
                plan.clone(),
                registration.clone(),
            )?;
            let read = Instant::now();
            let pit = case_pit(&case, &preop, &token_options.pit)?;
            Ok((preop, pit, read))
        },
        || -> Result<_> {
            let streams = read_streams(&case)?;
            let read = Instant::now();
            let (aligned, depth) = rayon::join(
                || -> Result<_> {
                    let a = crate::align::run::align_case(
                        &case,
                        &streams,
                        &plan,
                        &registration,
                        align,
                    )?;
                    Ok((a, Instant::now()))
                },
                || case_depth(&streams),
            );
            Ok((streams, aligned?, depth?, read))
        },
    );
    let (preop, pit, imaging_read) = imaging?;
    let (streams, (aligned, aligned_done), depth, streams_read) = intraop?;
    let ingested = imaging_read.max(streams_read);
    let aligned_done = aligned_done.max(ingested);
    let tokens = tokenize_case_with(
        &case,
        &streams,
        &preop,
        &aligned,
        &token_options,
        pit,
        depth,
    )?;
    times.ingest_s = (ingested - t0).as_secs_f64();
    times.align_s = (aligned_done - ingested).as_secs_f64();
    times.tokenize_s = aligned_done.elapsed().as_secs_f64();
    Ok(PreparedCase {
        case,
        preop,
        streams,
        aligned,
        tokens,
    })
}

/// What a build produces beyond the defaults of each stage: how samples are cut, the
/// instruction template, the split file and whether curation drops what it flags.
#[derive(Debug, Clone)]
pub struct BuildOptions {
    /// Sample window, horizon, Δt, images and pack budget.
    pub samples: super::samples::SampleOptions,
    /// The template's text as written into the dataset (`template.toml`).
    pub template_text: String,
    /// The parsed template.
    pub template: super::samples::Template,
    /// Split assignment.
    pub splits: super::splits::SplitConfig,
    /// Drop (rather than flag) the samples curation rules fail.
    pub exclude_failing: bool,
    /// How sample and pack tokens are counted.
    pub tokens: super::samples::TokenCounter,
    /// QA thresholds of the curation rules.
    pub curation: super::curation::CurationConfig,
    /// Merge the dataset-wide statistics (`manifest.stats`) at this case's commit (`build`),
    /// or leave them to the caller, who merges once after a batch (`build-all`: merging after
    /// every case re-reads and re-merges every case, O(cases²)). A commit that does not merge
    /// clears them, so the manifest never holds statistics that leave out one of its cases.
    pub merge_stats: bool,
    /// Build although a clock fit is over `clock.max_uncertainty_ms` (recorded in the
    /// manifest's settings and flagged per case).
    pub accept_uncertain_clocks: bool,
    /// Largest CT or MR read (`--max-voxels`).
    pub volume_limits: crate::ingest::volume::VolumeLimits,
    /// Largest image copied into the dataset (`--max-image-file-bytes`,
    /// `--max-image-decoded-bytes`).
    pub image_limits: crate::ingest::png_clean::PngLimits,
}

impl Default for BuildOptions {
    fn default() -> Self {
        BuildOptions {
            samples: Default::default(),
            template_text: super::samples::DEFAULT_TEMPLATE.to_string(),
            template: super::samples::Template::default_template(),
            splits: Default::default(),
            exclude_failing: false,
            tokens: Default::default(),
            curation: Default::default(),
            merge_stats: true,
            accept_uncertain_clocks: false,
            volume_limits: Default::default(),
            image_limits: Default::default(),
        }
    }
}

impl BuildOptions {
    /// Options with the template read from `path`.
    pub fn with_template_file(mut self, path: &Path) -> Result<BuildOptions> {
        let text = std::fs::read_to_string(path).at(path)?;
        self.template = super::samples::Template::parse(&text, path)?;
        self.template_text = text;
        Ok(self)
    }

    /// The settings every case of a dataset must share.
    pub fn settings(&self) -> DatasetSettings {
        DatasetSettings {
            samples: self.samples.clone(),
            template_hash: blake3::hash(self.template_text.as_bytes())
                .to_hex()
                .to_string(),
            split_config_hash: self.splits.hash(),
            token_count: self.tokens.label(),
            curation_hash: blake3::hash(
                serde_json::to_string(&self.curation)
                    .unwrap_or_default()
                    .as_bytes(),
            )
            .to_hex()[..16]
                .to_string(),
            exclude_failing: self.exclude_failing,
            accept_uncertain_clocks: self.accept_uncertain_clocks,
            subject_key: self.splits.subject_key.label(),
        }
    }
}

/// Builds one case into `dataset` (created if missing) with default options.
pub fn build_case(case_dir: &Path, dataset: &Path) -> Result<BuildReport> {
    build_case_with(case_dir, dataset, &BuildOptions::default())
}

/// Builds one case into `dataset` (created if missing) and commits it: see [`stage_case`]
/// and [`StagedCase::commit`].
pub fn build_case_with(
    case_dir: &Path,
    dataset: &Path,
    options: &BuildOptions,
) -> Result<BuildReport> {
    if dataset.exists() {
        complete_interrupted(dataset)?;
    }
    stage_case(case_dir, dataset, options)?.commit(dataset, options, &CommitOptions::default())
}

/// How a staged case enters the dataset.
#[derive(Debug, Clone, Default)]
pub struct CommitOptions {
    /// The [`super::build_all::input_hash`] of the case's inputs, recorded with the commit
    /// (the skip check of `build-all`).
    pub inputs: Option<String>,
    /// Replace a case of the same id built from another case folder (`--force`).
    pub replace_other_source: bool,
}

/// A case built into a staging folder of the dataset ([`super::commit::Staging`]), not yet
/// part of it.
pub struct StagedCase {
    staging: super::commit::Staging,
    report: BuildReport,
    record: serde_json::Value,
    files: Vec<FileEntry>,
    case_entry: CaseEntry,
    exclusions: Vec<Exclusion>,
    settings: DatasetSettings,
}

impl StagedCase {
    /// Case id.
    pub fn case_id(&self) -> &str {
        &self.report.case_id
    }
}

/// Runs a case through every stage and writes all of its files (shards, images, trainer
/// exports, series) into a staging folder of `dataset`; the dataset itself is untouched.
pub fn stage_case(case_dir: &Path, dataset: &Path, options: &BuildOptions) -> Result<StagedCase> {
    let mut times = StageTimes::default();
    options.samples.check().map_err(Error::Config)?;
    let declared = crate::ingest::case::CaseManifest::read(case_dir)?.subject;
    options
        .splits
        .check_subject_key(declared.as_deref())
        .map_err(|m| Error::invalid(case_dir.join("case.toml"), m))?;
    let align = crate::align::timeline::AlignOptions {
        accept_uncertain_clocks: options.accept_uncertain_clocks,
        ..Default::default()
    };
    let mut preop = crate::ingest::preop::PreopOptions::default();
    preop.dicom.limits = options.volume_limits;
    let prepared = prepare_case_with(case_dir, &mut times, &align, &preop)?;
    // QA (issue 8): curation flags for the case record, series for the report.
    let flags = super::curation::evaluate(&prepared, &options.curation);
    let series = super::series::case_series(&prepared);
    let (case, aligned, tokens) = (&prepared.case, &prepared.aligned, &prepared.tokens);

    let t = Instant::now();
    let id = case.manifest.case_id.clone();
    std::fs::create_dir_all(dataset).at(dataset)?;
    let staging = super::commit::Staging::new(dataset, &id)?;
    let stage = staging.root.as_path();
    let opts = ParquetOptions::default();
    let hash = crate::tokenize::registry::registry_doc().hash;
    let dir = |family: &str| -> Result<PathBuf> {
        let d = stage.join("shards").join(family);
        std::fs::create_dir_all(&d).at(&d)?;
        Ok(d.join(format!("{id}.parquet")))
    };
    let tl = &aligned.timeline;
    use super::sample_shards as ss;
    use super::samples::{case_samples, pack_samples, write_sample_images};
    use super::token_shards as ts;
    let subject = case.manifest.subject.clone().unwrap_or_else(|| id.clone());
    let split = options.splits.assign(&id, &subject);
    let settings = options.settings();
    let cs = case_samples(
        &prepared,
        &options.samples,
        &options.template,
        &flags,
        options.exclude_failing,
        &options.tokens,
    )?;
    let packs = pack_samples(
        &cs.samples,
        &tokens.pit.text,
        options.samples.horizon,
        options.samples.context_tokens,
        &options.tokens,
    )?;
    let mut pack_of = vec![0; cs.samples.len()];
    for (k, p) in packs.iter().enumerate() {
        for &j in &p.samples {
            pack_of[j] = k;
        }
    }
    let frames = ss::sample_frames(&cs);

    // Every shard is built, summarized and written as its own job, in parallel: the
    // families are independent and each write is one thread's zstd work.
    let grouped = |rows_per_group: usize| ParquetOptions {
        rows_per_group,
        max_group_bytes: Some(64 << 20),
        ..opts
    };
    let (tast_spec, agt_spec, pit_spec) = (ts::tast_spec(), ts::agt_spec(), ts::pit_spec());
    let (samples_spec, packs_spec, frames_spec) =
        (ss::samples_spec(), ss::packs_spec(), ss::frames_spec());
    let sample_meta = |spec| ss::sample_meta(spec, &id, &options.samples, &settings);
    let jobs: Vec<ShardJob<'_>> = vec![
        ShardJob {
            family: "timeline",
            version: super::timeline_shard::TIMELINE_SCHEMA_VERSION,
            meta: super::timeline_shard::timeline_meta(tl, &id, &hash),
            opts,
            sketch: true,
            batch: Box::new(|| {
                let b = super::timeline_shard::timeline_batch(tl)?;
                Ok((b.schema(), b))
            }),
        },
        ShardJob {
            family: "tast",
            version: tast_spec.version,
            meta: ts::token_meta(&tast_spec, &id),
            opts,
            sketch: true,
            batch: Box::new(|| ts::tast_batch(tl, tokens)),
        },
        ShardJob {
            family: "agt",
            version: agt_spec.version,
            meta: ts::token_meta(&agt_spec, &id),
            opts,
            sketch: true,
            batch: Box::new(|| ts::agt_batch(tokens)),
        },
        ShardJob {
            family: "pit",
            version: pit_spec.version,
            meta: ts::token_meta(&pit_spec, &id),
            opts: ParquetOptions {
                rows_per_group: 8,
                ..opts
            },
            sketch: false,
            batch: Box::new(|| ts::pit_batch(&id, tokens)),
        },
        ShardJob {
            family: "samples",
            version: samples_spec.version,
            meta: sample_meta(&samples_spec),
            opts: grouped(1024),
            sketch: true,
            batch: Box::new(|| ss::samples_batch(&prepared, split, &cs, &pack_of)),
        },
        ShardJob {
            family: "packs",
            version: packs_spec.version,
            meta: sample_meta(&packs_spec),
            opts: grouped(256),
            sketch: true,
            batch: Box::new(|| ss::packs_batch(&prepared, split, &cs, &packs)),
        },
        ShardJob {
            family: "frames",
            version: frames_spec.version,
            meta: sample_meta(&frames_spec),
            opts: grouped(16),
            sketch: false,
            batch: Box::new(|| ss::frames_batch(&prepared, &frames, &options.image_limits)),
        },
    ];
    use rayon::prelude::*;
    let written: Vec<(ShardEntry, Option<_>)> = jobs
        .into_par_iter()
        .map(|job| -> Result<_> {
            let (schema, batch) = (job.batch)()?;
            let sketch = job.sketch.then(|| super::stats::batch_sketches(&batch));
            let info = write_shard(
                &dir(job.family)?,
                &schema,
                [Ok(batch)],
                &job.meta,
                &job.opts,
            )?;
            Ok((entry(stage, job.family, &id, job.version, info), sketch))
        })
        .collect::<Result<_>>()?;
    let mut sketches = super::stats::CaseSketches::new();
    let mut shards = Vec::with_capacity(written.len());
    for (e, sketch) in written {
        if let Some(sk) = sketch {
            sketches.insert(e.family.clone(), sk);
        }
        shards.push(e);
    }
    let mut files = Vec::new();
    files.extend(write_sample_images(
        stage,
        &id,
        &prepared,
        &cs.samples,
        &options.image_limits,
    )?);
    let exports =
        super::trainer::write_trainer_exports(stage, &prepared, split, &cs, &options.template)?;
    for rel in [&exports.qwen_vl, &exports.messages, &exports.llamafactory] {
        files.push(FileEntry::of(stage, rel, &id)?);
    }
    write_atomic(
        &stage.join(format!("cases/{id}.series.json")),
        (serde_json::to_string(&series).map_err(|e| Error::Config(e.to_string()))? + "\n")
            .as_bytes(),
    )?;

    // The case record: QA and provenance (its manifest entry is added at the commit).
    let record = serde_json::json!({
        "case_id": id,
        "knee_side": case.manifest.knee_side,
        "split": split,
        "grid": tl.grid,
        "provenance": aligned.provenance,
        "token_qa": tokens.qa,
        "samples": {
            "kept": cs.samples.len(),
            "skipped_out_of_range": cs.skipped_out_of_range,
            "excluded": cs.excluded,
            "packs": packs.len(),
            "frames": frames.len(),
        },
        "pit": {
            "femur": tokens.pit.femur,
            "tibia": tokens.pit.tibia,
            // Counted, never named: a landmark's name is free text (PHI may hide there).
            "unknown_landmarks": tokens.pit.unknown_landmarks.len(),
        },
        "stats": sketches,
        "curation": { "flags": flags },
        "inputs": { "allow_outside_links": case.manifest.files.allow_outside_links },
    });
    let case_entry = CaseEntry {
        split: split.into(),
        subject_hash: options.splits.subject_hash(&subject),
        source: source_id(case_dir, &options.splits),
        samples: cs.samples.len() as u64,
        samples_excluded: cs.excluded.len() as u64,
        qa: serde_json::json!({
            "token_qa": tokens.qa,
            "clock_residual_rms_ns": aligned.provenance.clocks.fits.iter()
                .map(|f| (f.stream.clone(), f.residual_rms_ns)).collect::<BTreeMap<_, _>>(),
            "latency": aligned.provenance.latency,
            "exclusions": cs.excluded,
        }),
    };
    times.export_s = t.elapsed().as_secs_f64();
    let imaging_warnings: Vec<String> = std::iter::once(("CT", &prepared.preop.ct))
        .chain(prepared.preop.mr.as_ref().map(|m| ("MR", m)))
        .flat_map(|(k, v)| {
            v.provenance
                .warnings
                .iter()
                .map(move |w| format!("{k}: {w}"))
        })
        .collect();
    let mut record = record;
    record["imaging"] = serde_json::json!({ "warnings": imaging_warnings.len() });
    Ok(StagedCase {
        report: BuildReport {
            case_id: id.clone(),
            shards,
            times,
            qa: tokens.qa.clone(),
            split: split.into(),
            samples: cs.samples.len(),
            packs: packs.len(),
            samples_excluded: cs.excluded.len(),
            flags,
            imaging_warnings,
        },
        exclusions: exclusions_of(&id, &cs.excluded),
        staging,
        record,
        files,
        case_entry,
        settings,
    })
}

/// The identity of a case's source: a keyed hash of its case folder's canonical path (the
/// path itself may name a patient). A second folder with the same case id is another source.
pub fn source_id(case_dir: &Path, splits: &super::splits::SplitConfig) -> String {
    let path = std::fs::canonicalize(case_dir).unwrap_or_else(|_| case_dir.to_path_buf());
    splits.keyed(
        "arthrocut 2026 case source",
        path.to_string_lossy().as_bytes(),
    )
}

/// What a case record holds so that a damaged manifest can be rebuilt from the records
/// ([`repair_manifest`]): everything the manifest lists for the case.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RecordedEntry {
    /// Split, subject hash, source and QA.
    pub case: CaseEntry,
    /// The case's shards.
    pub shards: Vec<ShardEntry>,
    /// The case's other files.
    pub files: Vec<FileEntry>,
    /// Samples curation dropped.
    pub exclusions: Vec<Exclusion>,
    /// The settings it was built with.
    pub settings: DatasetSettings,
    /// The input hash recorded with it, if any.
    #[serde(default)]
    pub inputs: Option<String>,
}

impl StagedCase {
    /// Commits the staged case into `dataset` as one transaction
    /// ([`super::commit`]): under the manifest lock, the checks run first (the dataset's
    /// settings, one subject in one split, the case's source), and a refusal leaves the
    /// dataset as it was; then the case's files replace its earlier ones and the manifest
    /// is written. Also refreshes the dataset-wide files (`template.toml`,
    /// `dataset_info.json`) and, with `options.merge_stats`, the statistics.
    pub fn commit(
        self,
        dataset: &Path,
        options: &BuildOptions,
        commit: &CommitOptions,
    ) -> Result<BuildReport> {
        let t = Instant::now();
        let StagedCase {
            staging,
            mut report,
            mut record,
            files,
            case_entry,
            exclusions,
            settings,
        } = self;
        let id = report.case_id.clone();
        let stage = staging.root.clone();
        let manifest_path = dataset.join("manifest.json");
        let record_rel = format!("cases/{id}.json");
        let _lock = lock_dataset(dataset)?;
        let old = read_manifest_for_update(dataset, commit.replace_other_source)?;
        let mut manifest = old.clone();
        let others = manifest.cases.keys().any(|c| c != &id);
        if let Some(have) = &manifest.settings
            && have != &settings
            && others
        {
            return Err(Error::invalid(
                &manifest_path,
                format!(
                    "the dataset's other cases were built with other settings (sample options, template, split file or subject key): {} vs {}; build into a new dataset",
                    serde_json::to_string(have).unwrap_or_default(),
                    serde_json::to_string(&settings).unwrap_or_default()
                ),
            ));
        }
        if let Some(have) = manifest.case_info.get(&id)
            && !have.source.is_empty()
            && have.source != case_entry.source
            && !commit.replace_other_source
        {
            return Err(Error::invalid(
                &manifest_path,
                format!(
                    "case id {id} is already in this dataset, built from another case folder: \
                     give this case its own case_id in case.toml, or pass --force to replace \
                     the other case"
                ),
            ));
        }
        manifest.settings = Some(settings.clone());
        manifest.cases.insert(id.clone(), record_rel.clone());
        match &commit.inputs {
            Some(h) => manifest.inputs.insert(id.clone(), h.clone()),
            None => manifest.inputs.remove(&id),
        };
        manifest.case_info.insert(id.clone(), case_entry.clone());
        super::splits::check_subjects(
            manifest
                .case_info
                .iter()
                .map(|(c, e)| (c.as_str(), e.split.as_str(), e.subject_hash.as_str())),
        )
        .map_err(|m| Error::invalid(&manifest_path, m))?;
        manifest.split_sizes = BTreeMap::new();
        for e in manifest.case_info.values() {
            *manifest.split_sizes.entry(e.split.clone()).or_insert(0) += 1;
        }
        manifest.shards.retain(|s| s.case_id != id);
        manifest.shards.extend(report.shards.iter().cloned());
        manifest.exclusions.retain(|x| x.case_id != id);
        manifest.exclusions.extend(exclusions.iter().cloned());
        manifest
            .shards
            .sort_by(|a, b| (&a.family, &a.case_id).cmp(&(&b.family, &b.case_id)));

        // Dataset-wide files, staged with the case.
        write_atomic(
            &stage.join("template.toml"),
            options.template_text.as_bytes(),
        )?;
        let splits: std::collections::BTreeSet<String> =
            manifest.split_sizes.keys().cloned().collect();
        let info = super::trainer::dataset_info(&splits);
        write_atomic(
            &stage.join("dataset_info.json"),
            (serde_json::to_string_pretty(&info).map_err(|e| Error::Config(e.to_string()))? + "\n")
                .as_bytes(),
        )?;
        manifest
            .files
            .retain(|f| f.case_id != id && !f.case_id.is_empty());
        manifest.files.extend(files.iter().cloned());
        for rel in ["template.toml", "dataset_info.json"] {
            manifest.files.push(FileEntry::of(&stage, rel, "")?);
        }
        manifest.files.sort_by(|a, b| a.path.cmp(&b.path));

        // The record, with what the manifest now lists for the case.
        record["manifest_entry"] = serde_json::to_value(RecordedEntry {
            case: case_entry,
            shards: report.shards.clone(),
            files,
            exclusions,
            settings,
            inputs: commit.inputs.clone(),
        })
        .map_err(|e| Error::Config(e.to_string()))?;
        write_atomic(
            &stage.join(&record_rel),
            (serde_json::to_string_pretty(&record).map_err(|e| Error::Config(e.to_string()))?
                + "\n")
                .as_bytes(),
        )?;
        manifest.stats = if options.merge_stats {
            let mut records = BTreeMap::new();
            records.insert(id.clone(), stage.join(&record_rel));
            dataset_stats(dataset, &manifest, &records)?
        } else {
            BTreeMap::new()
        };

        // The case's earlier files that it no longer has.
        let now: std::collections::BTreeSet<&str> = manifest
            .shards
            .iter()
            .map(|s| s.path.as_str())
            .chain(manifest.files.iter().map(|f| f.path.as_str()))
            .collect();
        let removals: Vec<String> = old
            .shards
            .iter()
            .filter(|s| s.case_id == id)
            .map(|s| s.path.clone())
            .chain(
                old.files
                    .iter()
                    .filter(|f| f.case_id == id)
                    .map(|f| f.path.clone()),
            )
            .filter(|p| !now.contains(p.as_str()))
            .collect();
        staging.commit(dataset, removals, &manifest)?;
        report.times.export_s += t.elapsed().as_secs_f64();
        Ok(report)
    }
}

/// Name of the lock file that serializes manifest updates (`docs/shards.md` §Concurrency).
pub const MANIFEST_LOCK: &str = ".manifest.lock";

/// Takes the dataset's exclusive lock (released when the file is dropped), after creating
/// the dataset folder, then completes what a killed build left ([`super::commit::recover`]).
fn lock_dataset(dataset: &Path) -> Result<std::fs::File> {
    std::fs::create_dir_all(dataset).at(dataset)?;
    let lock_path = dataset.join(MANIFEST_LOCK);
    let lock = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&lock_path)
        .at(&lock_path)?;
    lock.lock().at(&lock_path)?;
    super::commit::recover(dataset)?;
    Ok(lock)
}

/// Completes, under the lock, what a killed build left in `dataset`: commits whose journal
/// was written, staging folders of dead processes ([`super::commit::recover`]) and their
/// temporary files ([`sweep_temporaries`]; under the lock no commit is writing one).
pub fn complete_interrupted(dataset: &Path) -> Result<()> {
    let _lock = lock_dataset(dataset)?;
    sweep_temporaries(dataset).map(drop)
}

/// The manifest to update: an empty one when there is none; a damaged one is refused, or
/// rebuilt from the case records with `repair` ([`repair_manifest`]). A dataset built with
/// another token registry is refused.
fn read_manifest_for_update(dataset: &Path, repair: bool) -> Result<Manifest> {
    let manifest_path = dataset.join("manifest.json");
    let manifest = match Manifest::read(dataset) {
        Ok(m) => m,
        Err(Error::Io { source, .. }) if source.kind() == std::io::ErrorKind::NotFound => {
            Manifest::empty()
        }
        Err(_) if repair => rebuild_manifest(dataset)?.0,
        Err(e) => {
            let hint = format!(
                "the manifest is damaged; `arthrocut repair {}` rebuilds it from the case \
                 records (or rebuild with --force)",
                dataset.display()
            );
            return Err(match e {
                Error::AtLine {
                    path,
                    line,
                    message,
                } => Error::at_line(path, line, format!("{message}: {hint}")),
                other => Error::invalid(&manifest_path, format!("{other}: {hint}")),
            });
        }
    };
    let mut manifest = manifest;
    let fresh = Manifest::empty();
    if manifest.registry_hash != fresh.registry_hash {
        return Err(Error::invalid(
            &manifest_path,
            format!(
                "the dataset was built with token registry {}, this arthrocut has {}: build into a new dataset",
                manifest.registry_hash, fresh.registry_hash
            ),
        ));
    }
    manifest.schema_versions = fresh.schema_versions;
    manifest.tool_version = fresh.tool_version;
    Ok(manifest)
}

/// Runs `edit` on `DATASET/manifest.json` (an empty manifest when there is none) and writes
/// the result atomically, holding an exclusive lock on `DATASET/.manifest.lock` throughout,
/// so builds in other threads or processes never lose each other's entries. A dataset built
/// with another token registry is refused; an error from `edit` leaves the manifest as it was.
pub fn with_manifest_locked(
    dataset: &Path,
    edit: impl FnOnce(&mut Manifest) -> Result<()>,
) -> Result<()> {
    let _lock = lock_dataset(dataset)?;
    let mut manifest = read_manifest_for_update(dataset, false)?;
    edit(&mut manifest)?;
    write_atomic(
        &dataset.join("manifest.json"),
        &super::commit::manifest_bytes(&manifest)?,
    )
}

/// What [`repair_manifest`] found.
#[derive(Debug, Clone, Default, Serialize)]
pub struct RepairReport {
    /// Cases whose record and files are intact, now in the manifest.
    pub cases: Vec<String>,
    /// Cases left out, with why (their record or one of their files is missing or changed,
    /// or they were built with other settings); rebuild them.
    pub dropped: Vec<(String, String)>,
    /// Where the damaged manifest was kept, if there was one.
    pub kept_damaged: Option<String>,
}

/// Rebuilds the manifest from the case records (`cases/<id>.json`, each holding its
/// manifest entry): a case is listed only when every file its record names is there with
/// its size and BLAKE3. Settings come from the first intact case (by id); a case built with
/// other settings is left out. The statistics are merged from the records.
fn rebuild_manifest(dataset: &Path) -> Result<(Manifest, RepairReport)> {
    let mut m = Manifest::empty();
    let mut report = RepairReport::default();
    let dir = dataset.join("cases");
    let mut records: Vec<PathBuf> = match std::fs::read_dir(&dir) {
        Ok(entries) => entries
            .flatten()
            .filter(|e| e.file_type().is_ok_and(|t| t.is_file()))
            .map(|e| e.path())
            .filter(|p| {
                let n = p.file_name().unwrap_or_default().to_string_lossy();
                n.ends_with(".json") && !n.ends_with(".series.json") && !n.starts_with('.')
            })
            .collect(),
        Err(_) => Vec::new(),
    };
    records.sort();
    let intact = |e: &str, rel: &str, bytes: u64, hash: &str| -> std::result::Result<(), String> {
        let p = dataset.join(rel);
        let data = std::fs::read(&p).map_err(|err| format!("{rel}: {err}"))?;
        if data.len() as u64 != bytes || blake3::hash(&data).to_hex().as_str() != hash {
            return Err(format!("{rel} differs from what case {e}'s record lists"));
        }
        Ok(())
    };
    for p in records {
        let stem = p
            .file_stem()
            .unwrap_or_default()
            .to_string_lossy()
            .into_owned();
        let rel = format!("cases/{stem}.json");
        let entry = std::fs::read_to_string(&p)
            .map_err(|e| e.to_string())
            .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).map_err(|e| e.to_string()))
            .and_then(|v| {
                serde_json::from_value::<RecordedEntry>(
                    v.get("manifest_entry").cloned().unwrap_or_default(),
                )
                .map_err(|e| format!("no manifest entry ({e})"))
            });
        let entry = match entry {
            Ok(e) => e,
            Err(why) => {
                report.dropped.push((stem, why));
                continue;
            }
        };
        let check = entry
            .shards
            .iter()
            .map(|s| (s.path.as_str(), s.bytes, s.blake3.as_str()))
            .chain(
                entry
                    .files
                    .iter()
                    .map(|f| (f.path.as_str(), f.bytes, f.blake3.as_str())),
            )
            .try_for_each(|(r, b, h)| intact(&stem, r, b, h));
        if let Err(why) = check {
            report.dropped.push((stem, why));
            continue;
        }
        match &m.settings {
            Some(s) if s != &entry.settings => {
                report
                    .dropped
                    .push((stem, "built with other settings than the first case".into()));
                continue;
            }
            _ => m.settings = Some(entry.settings.clone()),
        }
        m.cases.insert(stem.clone(), rel);
        if let Some(h) = &entry.inputs {
            m.inputs.insert(stem.clone(), h.clone());
        }
        *m.split_sizes.entry(entry.case.split.clone()).or_insert(0) += 1;
        m.case_info.insert(stem.clone(), entry.case);
        m.shards.extend(entry.shards);
        m.files.extend(entry.files);
        m.exclusions.extend(entry.exclusions);
        report.cases.push(stem);
    }
    for rel in ["template.toml", "dataset_info.json"] {
        if dataset.join(rel).is_file() {
            m.files.push(FileEntry::of(dataset, rel, "")?);
        }
    }
    m.shards
        .sort_by(|a, b| (&a.family, &a.case_id).cmp(&(&b.family, &b.case_id)));
    m.files.sort_by(|a, b| a.path.cmp(&b.path));
    m.stats = dataset_stats(dataset, &m, &BTreeMap::new())?;
    Ok((m, report))
}

/// `arthrocut repair`: rebuilds `DATASET/manifest.json` from the case records under the
/// lock, keeping a damaged manifest beside it as `manifest.json.damaged`.
pub fn repair_manifest(dataset: &Path) -> Result<RepairReport> {
    let _lock = lock_dataset(dataset)?;
    let (m, mut report) = rebuild_manifest(dataset)?;
    let path = dataset.join("manifest.json");
    if path.is_file() && Manifest::read(dataset).is_err() {
        let kept = dataset.join("manifest.json.damaged");
        std::fs::rename(&path, &kept).at(&kept)?;
        report.kept_damaged = Some("manifest.json.damaged".into());
    }
    write_atomic(&path, &super::commit::manifest_bytes(&m)?)?;
    Ok(report)
}

/// Merges the dataset-wide statistics of every case in `DATASET/manifest.json` into it,
/// under the manifest lock: what a batch built with `merge_stats: false` runs once at its end.
pub fn merge_dataset_stats(dataset: &Path) -> Result<()> {
    with_manifest_locked(dataset, |manifest| {
        manifest.stats = dataset_stats(dataset, manifest, &BTreeMap::new())?;
        Ok(())
    })
}

/// Merges the per-case sketches (`cases/<id>.json` `stats`) of every case in the manifest;
/// `records` gives another path for some cases' records (a staged one).
fn dataset_stats(
    dataset: &Path,
    manifest: &Manifest,
    records: &BTreeMap<String, PathBuf>,
) -> Result<BTreeMap<String, BTreeMap<String, super::stats::FieldStats>>> {
    #[derive(Deserialize)]
    struct Record {
        #[serde(default)]
        stats: super::stats::CaseSketches,
    }
    let records: Vec<super::stats::CaseSketches> = manifest
        .cases
        .iter()
        .map(|(id, rel)| {
            let p = records
                .get(id)
                .cloned()
                .unwrap_or_else(|| dataset.join(rel));
            let text = std::fs::read_to_string(&p).at(&p)?;
            let r: Record = serde_json::from_str(&text)
                .map_err(|e| Error::at_line(&p, e.line() as u64, e.to_string()))?;
            Ok(r.stats)
        })
        .collect::<Result<_>>()?;
    Ok(super::stats::merge_cases(&records))
}
