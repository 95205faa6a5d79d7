//! The command-line layer: parses arguments with clap, calls the library, prints results.
//! Errors are printed once, with their whole chain, and give a non-zero exit status.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::Context as _;
use clap::{Parser, Subcommand};

use crate::fsio::write_atomic;
use crate::ingest::case::CaseManifest;
use crate::ingest::case_streams::{Case, read_streams};
use crate::synth::{self, Profile, SynthOptions, SynthReport};

/// `println!` that treats a closed stdout (`arthrocut … | head -1`) as the reader's choice,
/// not an error: the command's work goes on to its end (a dataset is completed, its
/// statistics merged) and only the output is dropped. `println!` would panic there.
macro_rules! outln {
    ($($t:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stdout().lock(), $($t)*);
    }};
}

/// `eprintln!` that does not panic on a closed stderr (`… 2>&1 | head -1`).
macro_rules! errln {
    ($($t:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stderr().lock(), $($t)*);
    }};
}

/// `print!` with [`outln!`]'s handling of a closed stdout.
macro_rules! out {
    ($($t:tt)*) => {{
        use std::io::Write as _;
        let _ = write!(std::io::stdout().lock(), $($t)*);
    }};
}

mod build_all;

/// Seed of the embedded default case that `demo` generates.
pub const DEMO_SEED: u64 = 20_261_214;

/// arthrocut: robotic knee-arthroplasty cases → training datasets.
#[derive(Debug, Parser)]
#[command(name = "arthrocut", version, about, long_about = None)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// Subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Write a synthetic case folder with ground truth.
    Synth {
        /// Output case folder (must not exist or be empty).
        #[arg(long)]
        out: PathBuf,
        /// Seed of every random choice.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Size preset.
        #[arg(long, value_enum, default_value_t = Profile::Small)]
        profile: Profile,
        /// Write the noise-free variant (no tracking, image or depth noise).
        #[arg(long)]
        noise_free: bool,
        /// Inject a long femur-marker occlusion during the first femoral cut (a bad stretch
        /// for the QA report and curation; ground_truth/bad_occlusion.json).
        #[arg(long)]
        bad_occlusion: bool,
        /// Shared clock evidence: `polled` (console sync events for tracker and robot) or
        /// `separate` (separately logged streams, no sync event).
        #[arg(long, value_enum, default_value_t = synth::EvidenceProfile::Polled)]
        evidence: synth::EvidenceProfile,
        /// The robot log's own latency, ms (a row holds the state this long before its stamp).
        #[arg(long, default_value_t = 0.0)]
        robot_log_latency_ms: f64,
        /// Largest |skew| of every device clock, ppm (default: 40 tracker, 30 robot, 60 camera).
        #[arg(long)]
        max_skew_ppm: Option<f64>,
        /// Saw pace against the profile's.
        #[arg(long, value_enum, default_value_t = synth::MotionPace::Normal)]
        pace: synth::MotionPace,
        /// Tracker noise `MM,DEG` (default 0.1,0.03).
        #[arg(long, value_delimiter = ',')]
        tracker_noise: Option<Vec<f64>>,
        /// Write only the streams: no CT, MR or RGB-D (for clock sweeps; cannot be built).
        #[arg(long)]
        streams_only: bool,
        /// Log command targets in the robot base frame (`"frame": "base"`), as robot
        /// consoles do.
        #[arg(long)]
        commands_in_base_frame: bool,
        /// Replace the output folder if it exists.
        #[arg(long)]
        force: bool,
    },
    /// Read and check every stream of a case; print per-stream statistics.
    Inspect {
        /// Case folder.
        case: PathBuf,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Read a DICOM series folder or a NIfTI file as the pipeline does and write it as
    /// NIfTI-1 float32 (sform and qform set, RAS): check what arthrocut saw.
    Volume {
        /// DICOM folder (searched recursively) or `.nii` / `.nii.gz` file.
        src: PathBuf,
        /// Output `.nii` or `.nii.gz`.
        #[arg(long)]
        out: PathBuf,
        /// SeriesInstanceUID to read when the folder holds several series.
        #[arg(long)]
        series: Option<String>,
        /// Of that series' stacks (an enhanced object split by frame type or dimension
        /// index), read this one (1-based, as the listing numbers them).
        #[arg(long, requires = "series")]
        stack: Option<usize>,
        /// Prefer this modality when choosing a series by rule (e.g. CT or MR).
        #[arg(long)]
        modality: Option<String>,
        /// Read series with missing slices or non-uniform spacing (with the median step).
        #[arg(long)]
        allow_irregular_spacing: bool,
        /// Print the summary as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Write the token registry (`schemas/token-registry.json`) and optionally the Hugging
    /// Face `added_tokens` list for the trainer.
    Registry {
        /// Output registry JSON.
        #[arg(long)]
        out: PathBuf,
        /// Also write the added-tokens JSON here.
        #[arg(long)]
        added_tokens: Option<PathBuf>,
    },
    /// Tokenize a case: write its PIT, TAST and AGT texts, the PIT images and the token QA
    /// into a folder (replaced as a whole, atomically).
    Tokenize {
        /// Case folder.
        case: PathBuf,
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
    },
    /// Decode action tokens (`<AGT>…</AGT>` or bare actions) into millimetres; a malformed
    /// text is refused with the byte where it goes wrong.
    Decode {
        /// The action text.
        text: String,
        /// The case's `plan.json`, to print targets in CT LPS mm too.
        #[arg(long)]
        plan: Option<PathBuf>,
        /// Safety state the text starts in: `root` (no alignment) or `root_aligned_<plane>`.
        #[arg(long, default_value = "root")]
        start: String,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Write the AGT action grammar (XGrammar EBNF, llama.cpp GBNF, Lark) for constrained
    /// decoding, one start rule per alignment state (see docs/tokens.md).
    Grammar {
        /// Output folder (created if missing).
        #[arg(long)]
        out: PathBuf,
    },
    /// Write the shard schemas (`schemas/shards/<family>.schema.json`) the export stage and
    /// `validate` check shards against.
    Schemas {
        /// Output folder.
        #[arg(long, default_value = "schemas/shards")]
        out: PathBuf,
    },
    /// Build one case into a dataset folder: ingest → align → tokenize → Parquet shards and
    /// manifest (per-stage times printed).
    Build {
        /// Case folder.
        case: PathBuf,
        /// Dataset folder (created if missing; other cases in it are kept).
        #[arg(long)]
        out: PathBuf,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
        /// Rebuild even when the dataset holds the case's outputs for these inputs.
        #[arg(long)]
        force: bool,
        /// Sample, template and split options.
        #[command(flatten)]
        dataset: DatasetArgs,
    },
    /// Build many cases into one dataset: every case folder under ROOT (subfolders with a
    /// case.toml) or listed in a file, several at once; cases already up to date are
    /// skipped; a failed case is reported and the others go on (exit status 1 if any failed).
    BuildAll {
        /// Folder of case folders, or a text file of case folders (one per line, `#`
        /// comments; relative to the file).
        root_or_list: PathBuf,
        /// Dataset folder (shared by every shard).
        #[arg(long)]
        out: PathBuf,
        /// Cases built at once [default: available cores].
        #[arg(long)]
        jobs: Option<usize>,
        /// Build only part I of N (0-based): the cases whose index mod N is I, e.g. a Slurm
        /// array task's `$SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT`.
        #[arg(long, value_name = "I/N")]
        shard: Option<crate::export::build_all::Shard>,
        /// Rebuild cases that are up to date.
        #[arg(long)]
        force: bool,
        /// Print a JSON summary (per case: status, stage times, error) on stdout.
        #[arg(long)]
        json: bool,
        /// Sample, template and split options.
        #[command(flatten)]
        dataset: DatasetArgs,
    },
    /// Write a self-contained HTML QA report of a dataset (all cases or one): stream
    /// timeline, clock fits and latency, tracker quality, blade during each CUT, PIT key
    /// views, token statistics, and the dataset's QA table, splits and exclusions.
    Report {
        /// Dataset folder.
        dataset: PathBuf,
        /// Only this case.
        #[arg(long)]
        case: Option<String>,
        /// Output HTML file (default DATASET/report.html).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Check a dataset: checksums, shard schemas, file metadata, every action against the
    /// grammar, every PIT image, the manifest. Exit status 1 when anything is wrong.
    Validate {
        /// Dataset folder.
        dataset: PathBuf,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Rebuild a damaged manifest.json from the case records (each lists its shards and
    /// files with their BLAKE3); cases whose files are missing or changed are left out, to
    /// be rebuilt. The damaged manifest is kept as manifest.json.damaged.
    Repair {
        /// Dataset folder.
        dataset: PathBuf,
    },
    /// Measure reader throughput on a case (use a `bench` profile case).
    Bench {
        /// Case folder.
        case: PathBuf,
        /// Repetitions per reader (the best run is reported).
        #[arg(long, default_value_t = 3)]
        repeat: usize,
    },
    /// Run the pipeline on the embedded default case and summarize it.
    Demo {
        /// Working folder; the case goes to `<DIR>/case`.
        #[arg(long, default_value = "arthrocut-demo")]
        dir: PathBuf,
    },
    /// De-identify the DICOM files of a folder (PS3.15 Annex E Basic Profile) into another.
    Deid {
        /// Input folder, scanned recursively.
        in_dir: PathBuf,
        /// Output folder (created; must neither lie inside the input nor contain it).
        out_dir: PathBuf,
        /// File of at least 32 secret bytes keying the UID mapping; without it the key is
        /// read from the environment variable ARTHROCUT_DEID_KEY.
        #[arg(long)]
        key_file: Option<PathBuf>,
        /// Written into PatientName and PatientID (else both are left empty).
        #[arg(long)]
        pseudonym: Option<String>,
    },
}

/// Entry point of the `arthrocut` binary.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // The chain, without repeating a cause the message above it already ends with
            // (the library's errors quote their I/O source).
            let mut msg = e.to_string();
            for cause in e.chain().skip(1) {
                let c = cause.to_string();
                if !msg.ends_with(&c) {
                    msg.push_str(": ");
                    msg.push_str(&c);
                }
            }
            errln!("arthrocut: error: {msg}");
            ExitCode::FAILURE
        }
    }
}

/// Runs one parsed command.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Synth {
            out,
            seed,
            profile,
            noise_free,
            bad_occlusion,
            evidence,
            robot_log_latency_ms,
            max_skew_ppm,
            pace,
            tracker_noise,
            streams_only,
            commands_in_base_frame,
            force,
        } => {
            let tracker_noise = match tracker_noise.as_deref() {
                None => None,
                Some(&[mm, deg]) if mm >= 0.0 && deg >= 0.0 => Some([mm, deg]),
                Some(v) => anyhow::bail!("--tracker-noise {v:?}: give MM,DEG, both ≥ 0"),
            };
            if force && out.exists() {
                std::fs::remove_dir_all(&out)
                    .with_context(|| format!("removing {}", out.display()))?;
            }
            let opts = SynthOptions {
                profile,
                seed,
                noise: !noise_free,
                bad_occlusion,
                timing: synth::Timing {
                    evidence,
                    robot_log_latency_ns: (robot_log_latency_ms * 1e6).round() as i64,
                    max_skew_ppm,
                    pace,
                    tracker_noise,
                    commands_in_base_frame,
                },
                streams_only,
            };
            let start = Instant::now();
            let report = synth::generate(&out, &opts)?;
            print_summary(&report, start.elapsed().as_secs_f64());
            Ok(())
        }
        Command::Volume {
            src,
            out,
            series,
            stack,
            modality,
            allow_irregular_spacing,
            json,
        } => {
            let reader = crate::ingest::dicom::DicomSeriesReader {
                series_uid: series,
                stack,
                modality,
                allow_irregular_spacing,
                ..Default::default()
            };
            let v = crate::ingest::preop::read_volume(&src, &reader)?;
            v.write_nifti(&out)?;
            let summary = v.summary();
            if json {
                outln!("{}", serde_json::to_string_pretty(&summary)?);
            } else {
                out!("{summary}");
                outln!("wrote {}", out.display());
            }
            Ok(())
        }
        Command::Registry { out, added_tokens } => {
            let doc = crate::tokenize::registry::registry_doc();
            write_atomic(
                &out,
                (serde_json::to_string_pretty(&doc)? + "\n").as_bytes(),
            )?;
            outln!(
                "registry v{} ({} tokens, hash {}) → {}",
                doc.version,
                doc.token_count,
                doc.hash,
                out.display()
            );
            if let Some(p) = added_tokens {
                let j = crate::tokenize::registry::added_tokens_json();
                write_atomic(&p, (serde_json::to_string_pretty(&j)? + "\n").as_bytes())?;
                outln!("added tokens → {}", p.display());
            }
            Ok(())
        }
        Command::Grammar { out } => {
            let files = crate::tokenize::grammar::write_grammars(&out)?;
            let doc = crate::tokenize::registry::registry_doc();
            outln!(
                "AGT grammar for registry v{} (hash {}): {} files",
                doc.version,
                doc.hash,
                files.len()
            );
            for f in &files {
                outln!("  {}", f.display());
            }
            Ok(())
        }
        Command::Demo { dir } => demo(dir),
        Command::Tokenize { case, out } => tokenize(&case, &out),
        Command::Build {
            case,
            out,
            json,
            force,
            dataset,
        } => build(&case, &out, json, force, &dataset.options()?),
        Command::BuildAll {
            root_or_list,
            out,
            jobs,
            shard,
            force,
            json,
            dataset,
        } => build_all::build_all_command(
            &root_or_list,
            &out,
            jobs,
            shard,
            force,
            json,
            dataset.options()?,
        ),
        Command::Validate { dataset, json } => validate(&dataset, json),
        Command::Repair { dataset } => {
            let r = crate::export::build::repair_manifest(&dataset)?;
            if let Some(k) = &r.kept_damaged {
                outln!(
                    "the damaged manifest is kept as {}",
                    dataset.join(k).display()
                );
            }
            outln!(
                "{}: manifest rebuilt with {} case(s)",
                dataset.join("manifest.json").display(),
                r.cases.len()
            );
            for (id, why) in &r.dropped {
                outln!("  left out {id}: {why} (rebuild it)");
            }
            Ok(())
        }
        Command::Report { dataset, case, out } => report(&dataset, case.as_deref(), out.as_deref()),
        Command::Schemas { out } => {
            for p in crate::export::schema::write_shard_schemas(&out)? {
                outln!("{}", p.display());
            }
            Ok(())
        }
        Command::Decode {
            text,
            plan,
            start,
            json,
        } => decode(&text, plan.as_deref(), &start, json),
        Command::Inspect { case, json } => inspect(&case, json),
        Command::Bench { case, repeat } => bench(&case, repeat),
        Command::Deid {
            in_dir,
            out_dir,
            key_file,
            pseudonym,
        } => deid(&in_dir, &out_dir, key_file.as_deref(), pseudonym),
    }
}

fn deid(
    in_dir: &std::path::Path,
    out_dir: &std::path::Path,
    key_file: Option<&std::path::Path>,
    pseudonym: Option<String>,
) -> anyhow::Result<()> {
    use crate::ingest::deid::{DeidKey, DeidOptions, deid_folder};
    let opts = DeidOptions {
        key: DeidKey::resolve(key_file)?,
        patient_pseudonym: pseudonym,
    };
    let start = Instant::now();
    let s = deid_folder(in_dir, out_dir, &opts)?;
    for e in &s.refused {
        errln!("arthrocut: refused: {e}");
    }
    let c = &s.counts;
    outln!(
        "de-identified {} DICOM files into {} in {:.1} s; skipped {} non-DICOM and {} DICOMDIR; \
         refused {}",
        s.written.len(),
        out_dir.display(),
        start.elapsed().as_secs_f64(),
        s.skipped_non_dicom,
        s.skipped_dicomdir,
        s.refused.len()
    );
    outln!(
        "  attributes: {} removed, {} emptied, {} dummy, {} private removed, {} free-text \
         emptied, {} unknown-VR removed; {} UIDs replaced",
        c.removed,
        c.emptied,
        c.dummied,
        c.private_removed,
        c.free_text_emptied,
        c.unknown_removed,
        c.uids_replaced
    );
    if !s.refused.is_empty() {
        anyhow::bail!("{} file(s) refused; see above", s.refused.len());
    }
    Ok(())
}

fn demo(dir: PathBuf) -> anyhow::Result<()> {
    let case = dir.join("case");
    if case.exists() {
        std::fs::remove_dir_all(&case)
            .with_context(|| format!("removing the previous demo case {}", case.display()))?;
    }
    outln!("arthrocut demo: synthesizing the default case (profile small, seed {DEMO_SEED})");
    let start = Instant::now();
    let synth_report = synth::generate(&case, &SynthOptions::new(Profile::Small, DEMO_SEED))?;
    print_summary(&synth_report, start.elapsed().as_secs_f64());
    let manifest = CaseManifest::read(&case)?;
    outln!(
        "case contract: {} validated (case {}, {:?} knee)",
        case.join("case.toml").display(),
        manifest.case_id,
        manifest.knee_side
    );
    outln!("\nfiles:");
    for (key, rel) in manifest.files.entries() {
        let path = case.join(rel);
        outln!("  {key:<13} {rel:<26} {:>10}", human_bytes(du(&path)));
    }
    outln!(
        "  {:<13} {:<26} {:>10}",
        "ground truth",
        "ground_truth/",
        human_bytes(du(&case.join("ground_truth")))
    );
    outln!("\ningest + align (what `arthrocut inspect` reports):");
    let t = Instant::now();
    inspect(&case, false)?;
    outln!("ingest + align took {:.2} s", t.elapsed().as_secs_f64());
    let dataset = dir.join("dataset");
    if dataset.exists() {
        std::fs::remove_dir_all(&dataset)
            .with_context(|| format!("removing the previous demo dataset {}", dataset.display()))?;
    }
    outln!("\nbuild (ingest → align → tokenize → export):");
    build(&case, &dataset, false, true, &Default::default())?;
    outln!("\nvalidate:");
    validate(&dataset, false)?;
    outln!("\nQA report:");
    report(&dataset, None, None)?;
    outln!(
        "\nthe case is at {}, its dataset at {}:\n  \
         manifest.json (every shard and file with BLAKE3), template.toml, dataset_info.json\n  \
         shards/{{timeline,tast,agt,pit,samples,packs,frames}}/ (Parquet: pyarrow, polars, DuckDB, datasets)\n  \
         exports/qwen_vl, exports/messages (ms-swift, LLaMA-Factory), exports/llamafactory (Parquet)\n  \
         images/ (the key views and RGB-D frames the samples name), report.html (QA report)",
        case.display(),
        dataset.display()
    );
    Ok(())
}

fn validate(dataset: &std::path::Path, json: bool) -> anyhow::Result<()> {
    let r = crate::export::validate::validate_dataset(dataset)?;
    if json {
        outln!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        for p in &r.problems {
            outln!("  {}: {}", p.path, p.message);
        }
        outln!(
            "  {}: {} shards, {} rows, {} actions and {} sample targets through the grammar, {} images decoded, {} problems",
            dataset.display(),
            r.shards,
            r.rows,
            r.actions,
            r.targets,
            r.images,
            r.problems.len()
        );
    }
    if !r.problems.is_empty() {
        anyhow::bail!(
            "{}: {} problems (first: {}: {})",
            dataset.display(),
            r.problems.len(),
            r.problems[0].path,
            r.problems[0].message
        );
    }
    Ok(())
}

fn report(
    dataset: &std::path::Path,
    case: Option<&str>,
    out: Option<&std::path::Path>,
) -> anyhow::Result<()> {
    let r = crate::report::write_report(dataset, case, out)?;
    outln!(
        "report of {} case(s), {} curation flag(s) → {} ({})",
        r.cases.len(),
        r.flags,
        r.path.display(),
        human_bytes(r.bytes as u64)
    );
    Ok(())
}

/// How samples are cut and assigned: the options every case of a dataset shares.
#[derive(Debug, Clone, clap::Args)]
pub struct DatasetArgs {
    /// TAST blocks in a sample's observation window (W).
    #[arg(long, default_value_t = 8)]
    window_blocks: usize,
    /// Grid steps between the window's blocks.
    #[arg(long, default_value_t = 4)]
    stride_steps: usize,
    /// Actions in a sample's target (H).
    #[arg(long, default_value_t = 3)]
    horizon: usize,
    /// Δt: end the window this many ms before the action (latency compensation).
    #[arg(long, default_value_t = 0.0)]
    shift_ms: f64,
    /// RGB-D frames per sample at most.
    #[arg(long, default_value_t = 2)]
    max_frames: usize,
    /// Token budget of a pack.
    #[arg(long, default_value_t = 8192)]
    context_tokens: usize,
    /// Instruction template (default: schemas/sft-template.toml, built in).
    #[arg(long)]
    template: Option<PathBuf>,
    /// Split file (TOML: key, train/val/test fractions, overrides; default 0.8/0.1/0.1).
    #[arg(long)]
    splits: Option<PathBuf>,
    /// Drop the samples that curation rules flag (default: keep them, flagged); each
    /// exclusion is written to manifest.json with its rule and measured value.
    #[arg(long)]
    exclude_failing: bool,
    /// QA thresholds of the curation rules (TOML; docs/report.md §Curation).
    #[arg(long)]
    curation: Option<PathBuf>,
    /// Build a case although a clock fit is more uncertain than its case.toml
    /// `clock.max_uncertainty_ms` (default 1 ms); recorded in manifest.json and flagged.
    #[arg(long)]
    accept_uncertain_clocks: bool,
    /// Count sample and pack tokens with this Hugging Face tokenizer.json (default: the
    /// documented estimate, docs/tokens.md §Samples).
    #[arg(long)]
    tokenizer: Option<PathBuf>,
    /// Secret keying the subject pseudonyms (a file of ≥ 32 random bytes; else the
    /// ARTHROCUT_SUBJECT_KEY environment variable). Needed when a case names a `subject`.
    #[arg(long)]
    subject_key: Option<PathBuf>,
    /// Hash subjects with the public split key instead of a secret: the pseudonyms can then be
    /// reversed for short ids by trying every value.
    #[arg(long)]
    public_subject_hash: bool,
    /// Largest CT or MR read, in voxels (default 2^28 = 268,435,456, 1 GiB as f32): a
    /// header declaring more is refused before any voxel is read.
    #[arg(long, default_value_t = 1 << 28)]
    max_voxels: u64,
    /// Largest image file copied into the dataset (colour and depth frames), bytes
    /// (default 64 MiB): a larger one is refused before it is read.
    #[arg(long, default_value_t = 64 << 20)]
    max_image_file_bytes: u64,
    /// Largest decoded image copied into the dataset, bytes (default 256 MiB).
    #[arg(long, default_value_t = 256 << 20)]
    max_image_decoded_bytes: usize,
}

impl DatasetArgs {
    /// The build options these flags give.
    pub fn options(&self) -> anyhow::Result<crate::export::build::BuildOptions> {
        use crate::export::build::BuildOptions;
        if !(self.shift_ms.is_finite() && self.shift_ms >= 0.0) {
            anyhow::bail!("--shift-ms {} must be a finite number ≥ 0", self.shift_ms);
        }
        let mut o = BuildOptions::default();
        o.samples = crate::export::samples::SampleOptions {
            window_blocks: self.window_blocks,
            stride_steps: self.stride_steps,
            horizon: self.horizon,
            shift_ns: (self.shift_ms * 1e6).round() as i64,
            max_frames: self.max_frames,
            context_tokens: self.context_tokens,
            ..o.samples
        };
        o.samples
            .check()
            .map_err(|m| anyhow::anyhow!("sample options: {m}"))?;
        if let Some(t) = &self.template {
            o = o.with_template_file(t)?;
        }
        if let Some(s) = &self.splits {
            o.splits = crate::export::splits::SplitConfig::read(s)?;
        }
        o.splits.subject_key = crate::export::splits::SubjectKey::resolve(
            self.subject_key.as_deref(),
            self.public_subject_hash,
        )?;
        o.volume_limits.max_voxels = self.max_voxels;
        o.image_limits = crate::ingest::png_clean::PngLimits {
            max_file_bytes: self.max_image_file_bytes,
            max_decoded_bytes: self.max_image_decoded_bytes,
        };
        o.exclude_failing = self.exclude_failing;
        o.accept_uncertain_clocks = self.accept_uncertain_clocks;
        if let Some(c) = &self.curation {
            o.curation = crate::export::curation::CurationConfig::read(c)?;
        }
        if let Some(t) = &self.tokenizer {
            o.tokens = crate::export::samples::TokenCounter::from_file(t)?;
        }
        Ok(o)
    }
}

fn build(
    case: &std::path::Path,
    dataset: &std::path::Path,
    json: bool,
    force: bool,
    options: &crate::export::build::BuildOptions,
) -> anyhow::Result<()> {
    use crate::export::build_all::{CaseBuild, build_or_skip};
    let t = Instant::now();
    if dataset.exists() {
        crate::export::build::complete_interrupted(dataset)?;
    }
    let spinner = build_all::progress(None);
    let stage = |s: &'static str| spinner.set_message(format!("{}: {s}", case.display()));
    let built = build_or_skip(case, dataset, force, options, &stage);
    spinner.finish_and_clear();
    let r = match built? {
        (CaseBuild::Built(r), _) => *r,
        (CaseBuild::UpToDate { case_id }, _) => {
            if json {
                let v = serde_json::json!({ "case_id": case_id, "status": "skipped" });
                outln!("{}", serde_json::to_string_pretty(&v)?);
            } else {
                outln!(
                    "case {case_id} → {}: up to date (use --force to rebuild)",
                    dataset.display()
                );
            }
            return Ok(());
        }
    };
    if json {
        outln!("{}", serde_json::to_string_pretty(&r)?);
        return Ok(());
    }
    outln!("case {} → {}", r.case_id, dataset.display());
    for s in &r.shards {
        outln!(
            "  {:<9} {:>7} rows {:>10}  {}  blake3 {}",
            s.family,
            s.rows,
            human_bytes(s.bytes),
            s.path,
            &s.blake3[..16]
        );
    }
    outln!(
        "  samples: {} ({} split), {} packs, {} excluded by curation",
        r.samples,
        r.split,
        r.packs,
        r.samples_excluded
    );
    let q = &r.qa;
    outln!(
        "  tokens: PIT {}, TAST mean {:.1} per step; {} values out of range, {} safety violations, {} commands outside the grid, {} robot-base targets not converted",
        q.pit_tokens,
        q.tast_tokens_mean,
        q.out_of_range.total(),
        q.safety_violations,
        q.commands_outside_grid,
        q.commands_unconverted
    );
    for w in &r.imaging_warnings {
        outln!("  imaging warning: {w}");
    }
    for f in &r.flags {
        let scope = match f.scope {
            crate::export::curation::Scope::Case => "whole case".to_string(),
            crate::export::curation::Scope::Steps { first, last } => {
                format!("steps {first}–{last}")
            }
        };
        outln!(
            "  QA flag {} ({}): {scope}: {:.3} {} (threshold {} {})",
            f.rule,
            f.subject,
            f.measured,
            f.unit,
            f.threshold,
            f.unit
        );
    }
    let s = &r.times;
    outln!(
        "  stages: ingest {:.3} s, align {:.3} s, tokenize {:.3} s, export {:.3} s; total {:.3} s",
        s.ingest_s,
        s.align_s,
        s.tokenize_s,
        s.export_s,
        t.elapsed().as_secs_f64()
    );
    Ok(())
}

fn inspect(dir: &std::path::Path, json: bool) -> anyhow::Result<()> {
    let case = Case::open(dir)?;
    let files = &case.manifest.files;
    // The imaging when there is a CT; the streams and clocks need only plan and registration.
    let preop = if files.ct_dicom.is_some() || files.ct_nifti.is_some() {
        Some(crate::ingest::preop::read_preop(
            &case,
            &Default::default(),
        )?)
    } else {
        None
    };
    let (plan, registration) = match &preop {
        Some(p) => (p.plan.clone(), p.registration.clone()),
        None => crate::ingest::preop::read_plan_and_registration(&case, &Default::default())?,
    };
    let streams = read_streams(&case)?;
    let stats = streams.stats();
    // The align stage's estimates (clock fits, latency, grid); a failure is reported, since
    // inspect's job is to show what is wrong.
    let aligned =
        crate::align::run::align_case(&case, &streams, &plan, &registration, &Default::default());
    let align_json = match &aligned {
        Ok(a) => serde_json::json!({
            "clocks": a.provenance.clocks,
            "latency": a.provenance.latency,
            "motion": a.provenance.motion,
            "grid": a.timeline.grid,
        }),
        Err(e) => serde_json::json!({ "error": e.to_string() }),
    };
    let volumes: Vec<_> = preop
        .iter()
        .flat_map(|p| std::iter::once(&p.ct).chain(p.mr.as_ref()))
        .map(|v| v.summary())
        .collect();
    let mr_status = preop
        .as_ref()
        .map_or(crate::ingest::preop::MrStatus::Absent, |p| p.mr_status);
    if json {
        let v = serde_json::json!({
            "case_id": case.manifest.case_id,
            "knee_side": case.manifest.knee_side,
            "volumes": volumes,
            "mr": mr_status,
            "tracking_format": streams.tracking_format,
            "streams": stats,
            "align": align_json,
        });
        outln!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    outln!(
        "case {} ({:?} knee) at {}",
        case.manifest.case_id,
        case.manifest.knee_side,
        dir.display()
    );
    for v in &volumes {
        out!("{v}");
    }
    if preop.is_none() {
        outln!("no CT (files.ct_dicom / ct_nifti): streams and clocks only; build needs the CT");
    }
    outln!(
        "MR: {}; plan: {} planes, {} landmarks{}",
        match mr_status {
            crate::ingest::preop::MrStatus::Absent => "none",
            crate::ingest::preop::MrStatus::Registered =>
                "Registered (ct_from_mr in registration.json)",
            crate::ingest::preop::MrStatus::Unregistered =>
                "Unregistered (no ct_from_mr in registration.json: reported, not fused)",
        },
        plan.planes.len(),
        plan.landmarks.len(),
        if preop.is_some() {
            " inside the CT"
        } else {
            ""
        }
    );
    outln!(
        "{:<32} {:>8} {:>9} {:>9} {:>11} {:>5} {:>5}  statuses / notes",
        "stream",
        "samples",
        "span s",
        "rate Hz",
        "jitter p95",
        "gaps",
        "dup/back"
    );
    for s in &stats {
        let jitter = s
            .jitter_p95_ns
            .map_or("-".to_string(), |j| format!("{:.3} ms", j as f64 * 1e-6));
        let rate = s
            .median_rate_hz
            .map_or("-".to_string(), |r| format!("{r:.3}"));
        let statuses: Vec<String> = s
            .status_counts
            .iter()
            .map(|(k, v)| format!("{k}={v}"))
            .collect();
        outln!(
            "{:<32} {:>8} {:>9.3} {:>9} {:>11} {:>5} {:>2}/{:<2}  {}",
            s.name,
            s.samples,
            s.span_s,
            rate,
            jitter,
            s.gaps.len(),
            s.duplicate_timestamps,
            s.backwards_timestamps,
            statuses
                .into_iter()
                .chain(s.notes.iter().cloned())
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    match &aligned {
        Ok(a) => {
            for f in &a.provenance.clocks.fits {
                outln!(
                    "clock {:<10} {:?} from {} of {} pairs: skew {:+.2} ppm, residual rms {:.3} ms, offset ± {:.3} ms",
                    f.stream,
                    f.method,
                    f.inliers,
                    f.pairs,
                    f.model.skew_ppm,
                    f.residual_rms_ns * 1e-6,
                    f.offset_uncertainty_ns * 1e-6
                );
            }
            let l = &a.provenance.latency;
            let m = &a.provenance.motion;
            outln!(
                "tracker latency: {:.3} ± {:.3} ms (motion calibration: {} samples, marker residual {:.3} mm / {:.3}°, {} windows, {:.1} µs rms shift; seed correlation {:.3}); grid: {} steps of {} ms",
                l.latency_ns as f64 * 1e-6,
                l.uncertainty_ns as f64 * 1e-6,
                m.samples,
                m.residual_rms_mm,
                m.residual_rms_deg,
                m.windows.len(),
                m.window_rms_ns * 1e-3,
                l.peak_correlation,
                a.timeline.grid.len,
                a.timeline.grid.step_ns / 1_000_000
            );
            if let Some(c) = &m.check {
                outln!("registration against the motion: {}", c.summary());
            }
        }
        Err(e) => outln!("align: {e}"),
    }
    Ok(())
}

fn bench(dir: &std::path::Path, repeat: usize) -> anyhow::Result<()> {
    use crate::ingest::stream::StreamReader as _;
    let case = Case::open(dir)?;
    let m = &case.manifest;
    let measure = |label: &str,
                   path: &std::path::Path,
                   f: &dyn Fn() -> crate::Result<usize>|
     -> anyhow::Result<()> {
        let bytes = std::fs::metadata(path)
            .with_context(|| path.display().to_string())?
            .len() as f64;
        let mut best = f64::INFINITY;
        let mut rows = 0;
        for _ in 0..repeat.max(1) {
            let t = Instant::now();
            rows = f()?;
            best = best.min(t.elapsed().as_secs_f64());
        }
        outln!(
            "{label:<28} {:>8.1} MB in {:>7.3} s = {:>7.0} MB/s ({rows} rows)",
            bytes / 1e6,
            best,
            bytes / 1e6 / best
        );
        Ok(())
    };
    let ndi = case.path(&m.files.tracking);
    let reader = crate::ingest::ndi::NdiCsvReader::default();
    measure("NDI Track CSV (1 thread)", &ndi, &|| {
        Ok(crate::ingest::ndi::read_ndi_csv(&ndi, &reader)?
            .tools
            .first()
            .map_or(0, |t| t.len()))
    })?;
    if let Some(rel) = &m.files.robot_csv {
        let p = case.path(rel);
        let r = crate::ingest::rtde::RtdeCsvReader::ur_rtde();
        measure("RTDE CSV (1 thread)", &p, &|| {
            Ok(r.read_sequential(&p)?.len())
        })?;
        let threads = rayon::current_num_threads();
        measure(&format!("RTDE CSV ({threads} threads)"), &p, &|| {
            Ok(r.read_parallel(&p, threads)?.len())
        })?;
        let _ = r.read(&p)?;
    }

    // Align: clock fits, latency search and the grid, on streams already in memory.
    let streams = read_streams(&case)?;
    let plan = crate::ingest::preop::read_plan(&case.path(&m.files.plan), &Default::default())?;
    let reg = crate::ingest::preop::read_registration(
        &case.path(&m.files.registration),
        &Default::default(),
    )?;
    let options = crate::align::timeline::AlignOptions::default();
    let clock_options = crate::align::clock::ClockFitOptions::from_hints(&m.clock);
    let mut best_clocks = f64::INFINITY;
    let mut motion_samples = 0;
    for _ in 0..repeat.max(1) {
        let t = Instant::now();
        let (_, _, motion) =
            crate::align::run::fit_case_clocks(&case, &streams, &reg, &clock_options)?;
        best_clocks = best_clocks.min(t.elapsed().as_secs_f64());
        motion_samples = motion.samples;
    }
    outln!(
        "{:<28} {motion_samples:>8} pose residuals, {:>7.3} s (clock fits + motion calibration + latency)",
        "align: clocks",
        best_clocks
    );
    let (mut best_fit, mut best_all) = (f64::INFINITY, f64::INFINITY);
    let mut rows = 0;
    for _ in 0..repeat.max(1) {
        let t = Instant::now();
        let aligned = crate::align::run::align_case(&case, &streams, &plan, &reg, &options)?;
        best_all = best_all.min(t.elapsed().as_secs_f64());
        let t = Instant::now();
        let _ = crate::align::timeline::build_timeline(
            &case,
            &streams,
            &plan,
            &reg,
            &aligned.timeline.clocks,
            &options,
        )?;
        best_fit = best_fit.min(t.elapsed().as_secs_f64());
        rows = aligned.timeline.grid.len;
    }
    outln!(
        "{:<28} {rows:>8} rows in {:>7.3} s = {:>7.0} rows/s (interpolation only)",
        "align: timeline",
        best_fit,
        rows as f64 / best_fit
    );
    outln!(
        "{:<28} {rows:>8} rows in {:>7.3} s = {:>7.0} rows/s (clock fits + latency + timeline)",
        "align: whole stage",
        best_all,
        rows as f64 / best_all
    );
    outln!("{}", crate::tokenize::mpr::bench_reslice());

    // Tokenize: PIT (segmentation, ROI, views), RGB-D depth summaries, TAST and AGT.
    let preop = crate::ingest::preop::read_preop(&case, &Default::default())?;
    let aligned = crate::align::run::align_case(&case, &streams, &plan, &reg, &options)?;
    let mut best = f64::INFINITY;
    let mut tokens = None;
    for _ in 0..repeat.max(1) {
        let t = Instant::now();
        let out = crate::tokenize::run::tokenize_case(
            &case,
            &streams,
            &preop,
            &aligned,
            &Default::default(),
        )?;
        best = best.min(t.elapsed().as_secs_f64());
        tokens = Some(out);
    }
    if let Some(tk) = tokens {
        let n: u64 = tk.tast.tokens.iter().map(|&n| u64::from(n)).sum::<u64>()
            + tk.pit.tokens as u64
            + tk.actions.len() as u64 * 5;
        outln!(
            "{:<28} {n:>8} tokens in {:>7.3} s = {:>7.0} tokens/s ({} TAST blocks, {} depth frames decoded, PIT with {} key views)",
            "tokenize: whole stage",
            best,
            n as f64 / best,
            tk.tast.text.len(),
            tk.depth.len(),
            tk.pit.images.key_views.len()
        );
    }

    // End to end: `build` (ingest → align → tokenize → every shard, images, exports and the
    // manifest) into a fresh temporary dataset per run.
    let scratch = std::env::temp_dir().join(format!("arthrocut-bench-{}", std::process::id()));
    let mut best: Option<(f64, crate::export::build::StageTimes)> = None;
    let mut first = None;
    for _ in 0..repeat.max(1) {
        if scratch.exists() {
            std::fs::remove_dir_all(&scratch)
                .with_context(|| format!("removing {}", scratch.display()))?;
        }
        let t = Instant::now();
        let r = crate::export::build::build_case(dir, &scratch)?;
        let wall = t.elapsed().as_secs_f64();
        first.get_or_insert(wall);
        if best.as_ref().is_none_or(|(b, _)| wall < *b) {
            best = Some((wall, r.times));
        }
    }
    std::fs::remove_dir_all(&scratch).ok();
    if let Some((wall, s)) = best {
        // The first build of the process also pays the first touch of the heap (page
        // faults), as a fresh `arthrocut build` does.
        outln!(
            "{:<28} {wall:>8.3} s end to end, best of {} (first {:.3} s; ingest {:.3}, align {:.3}, tokenize {:.3}, export {:.3} s)",
            "build: one case",
            repeat.max(1),
            first.unwrap_or(wall),
            s.ingest_s,
            s.align_s,
            s.tokenize_s,
            s.export_s
        );
    }
    Ok(())
}

fn print_summary(r: &SynthReport, seconds: f64) {
    outln!(
        "wrote case {} ({:?} knee, {:.1} s of surgery) to {} in {seconds:.1} s",
        r.case_id,
        r.knee_side,
        r.duration_s,
        r.case_dir.display()
    );
    outln!("  CT: {} DICOM slices + NIfTI; MR: NIfTI", r.ct_slices);
    outln!(
        "  tracker: {} frames × 3 tools, {} dropouts",
        r.tracker_frames,
        r.tracker_dropouts
    );
    outln!(
        "  robot: {} controller samples (RTDE CSV + ROS 2 MCAP)",
        r.robot_samples
    );
    outln!(
        "  RGB-D: {} frame pairs written, {} dropped",
        r.rgbd_frames,
        r.rgbd_dropped
    );
    outln!(
        "  console: {} events, {} motion commands",
        r.console_events,
        r.commands
    );
}

fn du(path: &std::path::Path) -> u64 {
    match std::fs::metadata(path) {
        Ok(m) if m.is_file() => m.len(),
        Ok(m) if m.is_dir() => std::fs::read_dir(path)
            .map(|it| it.filter_map(|e| e.ok()).map(|e| du(&e.path())).sum())
            .unwrap_or(0),
        _ => 0,
    }
}

fn human_bytes(b: u64) -> String {
    match b {
        b if b >= 1 << 20 => format!("{:.1} MiB", b as f64 / (1u64 << 20) as f64),
        b if b >= 1 << 10 => format!("{:.1} KiB", b as f64 / 1024.0),
        b => format!("{b} B"),
    }
}

fn tokenize(dir: &std::path::Path, out: &std::path::Path) -> anyhow::Result<()> {
    let t0 = Instant::now();
    let crate::export::build::PreparedCase {
        case,
        aligned,
        tokens,
        ..
    } = crate::export::build::prepare_case(dir, &mut Default::default())?;
    let files = crate::tokenize::run::write_token_dir(&tokens, &aligned.timeline, out)?;
    let q = &tokens.qa;
    outln!(
        "{}: {} TAST blocks (mean {:.1} tokens), PIT {} tokens, {} actions ({} safety violations), {} values out of range → {} ({} files) in {:.2} s",
        case.manifest.case_id,
        tokens.tast.text.len(),
        q.tast_tokens_mean,
        q.pit_tokens,
        tokens.actions.len(),
        q.safety_violations,
        q.out_of_range.total(),
        out.display(),
        files,
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

fn decode(
    text: &str,
    plan: Option<&std::path::Path>,
    start: &str,
    json: bool,
) -> anyhow::Result<()> {
    use crate::tokenize::{agt, safety::SafetyState};
    let anchor = match plan {
        Some(p) => {
            let plan = crate::ingest::preop::read_plan(p, &Default::default())?;
            Some(crate::tokenize::text::KneeAnchor::from_plan(&plan, p)?)
        }
        None => None,
    };
    let state = match start.strip_prefix("root_aligned_") {
        None if start == "root" => SafetyState::Free,
        Some(p) => SafetyState::Aligned(
            agt::plane_id(p)
                .with_context(|| format!("--start {start}: {p:?} is not a plane id"))?,
        ),
        None => anyhow::bail!("--start {start}: expected root or root_aligned_<plane>"),
    };
    let actions = agt::parse_any(text).map_err(|e| {
        let shown: String = text.chars().take(200).collect();
        let caret = " ".repeat(text[..e.offset.min(text.len())].chars().count());
        anyhow::anyhow!(
            "action text, byte {}: {}\n  {shown}\n  {caret}^",
            e.offset,
            e.message
        )
    })?;
    if let Err((i, v)) = crate::tokenize::safety::check_order(state, &actions) {
        anyhow::bail!("action {} ({}): {v}", i + 1, actions[i].text());
    }
    let decoded: Vec<_> = actions.iter().map(|a| a.decode(anchor.as_ref())).collect();
    if json {
        outln!("{}", serde_json::to_string_pretty(&decoded)?);
        return Ok(());
    }
    let xyz = |v: [f64; 3]| format!("({:.3}, {:.3}, {:.3})", v[0], v[1], v[2]);
    for d in decoded {
        let mut line = d.primitive.to_string();
        if let Some(b) = d.bone {
            line += &format!(" {}", serde_json::to_value(b)?.as_str().unwrap_or("?"));
        }
        if let Some(p) = d.plane {
            line += &format!(" {p}");
        }
        if let Some(t) = d.target_rel_mm {
            line += &format!(" target {} mm from the knee centre", xyz(t));
        }
        if let Some(t) = d.target_ct_mm {
            line += &format!(" = {} mm CT LPS", xyz(t));
        }
        if let Some(depth) = d.depth_mm {
            line += &format!(" depth {depth:.2} mm");
        }
        outln!("{line}");
    }
    Ok(())
}
