//! `arthrocut build-all`: many cases into one dataset (`docs/shards.md` §Many cases).
//!
//! The cases come from a root folder (every subfolder holding a `case.toml`, sorted by path)
//! or a list file ([`list_cases`]); [`Shard`] `I/N` keeps every case whose index mod N is I,
//! so the N tasks of a Slurm array or a Kubernetes indexed job split one list between them
//! and write into one shared dataset. Within a process, [`build_all`] runs `jobs` cases at
//! once on a rayon pool of `jobs` threads (each case's own parallel work runs in the same
//! pool); the manifest's read-modify-write is serialized across threads and processes by
//! the lock in [`super::build::with_manifest_locked`]. Each case is staged and committed as
//! one transaction ([`super::commit`]).
//!
//! A case is skipped when it is up to date ([`build_or_skip`]): the manifest records the
//! [`input_hash`] of the inputs its outputs were built from, and every shard listed for the
//! case is there with its size and BLAKE3. One failing case never stops the others; each
//! failure is reported with its case folder.

use std::fmt;
use std::io::{BufRead as _, BufReader};
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use rayon::prelude::*;
use serde::Serialize;

use super::build::{BuildOptions, BuildReport, CommitOptions, Manifest, StageTimes, stage_case};
use crate::error::{Error, IoContext, Result};
use crate::ingest::case::CaseManifest;

/// One of N parts of a case list: the cases whose 0-based index mod `count` is `index`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Shard {
    /// This part, `0..count`.
    pub index: usize,
    /// Number of parts.
    pub count: usize,
}

impl FromStr for Shard {
    type Err = Error;

    /// Parses `I/N` (0-based `I < N`).
    fn from_str(s: &str) -> Result<Shard> {
        let bad = |why: &str| Error::Config(format!("shard {s:?}: {why}"));
        let (i, n) = s
            .split_once('/')
            .ok_or_else(|| bad("expected I/N, e.g. 0/4 (0-based I < N)"))?;
        let index: usize = i
            .trim()
            .parse()
            .map_err(|_| bad("I is not a non-negative integer"))?;
        let count: usize = n
            .trim()
            .parse()
            .map_err(|_| bad("N is not a positive integer"))?;
        if count == 0 {
            return Err(bad("N must be at least 1"));
        }
        if index >= count {
            return Err(bad(&format!(
                "I must be below N (shards are 0-based: 0/{count} … {}/{count})",
                count - 1
            )));
        }
        Ok(Shard { index, count })
    }
}

impl fmt::Display for Shard {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

/// The case folders of `root_or_list`: for a folder, its subfolders holding a `case.toml`,
/// sorted by path; for a file, one case folder per line (`#` starts a comment, blank lines
/// are ignored, relative paths are relative to the list file's folder), in file order.
pub fn list_cases(root_or_list: &Path) -> Result<Vec<PathBuf>> {
    let meta = std::fs::metadata(root_or_list).at(root_or_list)?;
    if meta.is_dir() {
        if root_or_list.join("case.toml").is_file() {
            return Err(Error::invalid(
                root_or_list,
                "is a case folder, not a folder of cases: use `arthrocut build`, or give its parent",
            ));
        }
        let mut cases = Vec::new();
        for e in std::fs::read_dir(root_or_list).at(root_or_list)? {
            let p = e.at(root_or_list)?.path();
            if p.join("case.toml").is_file() {
                cases.push(p);
            }
        }
        cases.sort();
        if cases.is_empty() {
            return Err(Error::invalid(
                root_or_list,
                "no subfolder holds a case.toml",
            ));
        }
        return Ok(cases);
    }
    let base = root_or_list.parent().unwrap_or(Path::new(""));
    let file = std::fs::File::open(root_or_list).at(root_or_list)?;
    let mut cases = Vec::new();
    for line in BufReader::new(file).lines() {
        let line = line.at(root_or_list)?;
        let entry = line
            .split_once('#')
            .map_or(line.as_str(), |(a, _)| a)
            .trim();
        if entry.is_empty() {
            continue;
        }
        let p = Path::new(entry);
        cases.push(if p.is_absolute() {
            p.to_path_buf()
        } else {
            base.join(p)
        });
    }
    if cases.is_empty() {
        return Err(Error::invalid(root_or_list, "lists no case folder"));
    }
    Ok(cases)
}

/// The cases of `shard` (all of them when `None`), keeping their order.
pub fn select_shard(cases: Vec<PathBuf>, shard: Option<Shard>) -> Vec<PathBuf> {
    match shard {
        None => cases,
        Some(s) => cases
            .into_iter()
            .enumerate()
            .filter(|(i, _)| i % s.count == s.index)
            .map(|(_, c)| c)
            .collect(),
    }
}

/// Everything besides the case files that decides a build's outputs: the arthrocut version,
/// the schema version of every family, the options of every stage (the defaults for
/// ingest, align and tokenize) and the build options (sample options, template, split file,
/// token counting, curation).
pub fn options_fingerprint(options: &BuildOptions) -> String {
    let schemas: Vec<(String, u32)> = super::schema::shard_schemas()
        .into_iter()
        .map(|s| (s.family, s.version))
        .collect();
    format!(
        "arthrocut {}; dataset {}; schemas {schemas:?}; json floats correctly rounded; preop {:?}; align {:?}; tokenize {:?}; parquet {:?}; build {}; exclude_failing {}",
        env!("CARGO_PKG_VERSION"),
        super::build::DATASET_VERSION,
        crate::ingest::preop::PreopOptions::default(),
        crate::align::timeline::AlignOptions::default(),
        crate::tokenize::run::TokenizeOptions::default(),
        super::parquet::ParquetOptions::default(),
        serde_json::to_string(&options.settings()).unwrap_or_default(),
        options.exclude_failing,
    )
}

/// BLAKE3 (hex) over the case's input files ([`crate::ingest::case::input_files`]: only
/// what the contract names, only regular files, none through a link out of the case unless
/// allowed) — relative path, size and content, sorted by path — then the token registry hash
/// and [`options_fingerprint`]. Files are hashed in parallel. `dataset` is not an input even
/// inside the case folder.
pub fn input_hash(case_dir: &Path, options: &BuildOptions, dataset: &Path) -> Result<String> {
    let _ = dataset;
    let manifest = CaseManifest::read(case_dir)?;
    let mut files = crate::ingest::case::input_files(case_dir, &manifest)?;
    files.sort();
    let digests: Vec<(u64, blake3::Hash)> = files
        .par_iter()
        .map(|(_, p)| {
            let f = std::fs::File::open(p).at(p)?;
            let mut h = blake3::Hasher::new();
            let n = h.update_reader(f).at(p)?.count();
            Ok((n, h.finalize()))
        })
        .collect::<Result<_>>()?;
    let mut h = blake3::Hasher::new();
    let mut field = |bytes: &[u8]| {
        h.update(&(bytes.len() as u64).to_le_bytes());
        h.update(bytes);
    };
    field(b"arthrocut case inputs v1");
    for ((rel, _), (size, digest)) in files.iter().zip(&digests) {
        field(rel.as_bytes());
        field(&size.to_le_bytes());
        field(digest.as_bytes());
    }
    field(crate::tokenize::registry::registry_doc().hash.as_bytes());
    field(options_fingerprint(options).as_bytes());
    Ok(h.finalize().to_hex().to_string())
}

/// Whether `manifest` lists case `id` with its record and at least one shard, and every
/// shard listed for it exists with the listed size and BLAKE3.
pub fn outputs_complete(dataset: &Path, manifest: &Manifest, id: &str) -> bool {
    let Some(record) = manifest.cases.get(id) else {
        return false;
    };
    let shards: Vec<_> = manifest.shards.iter().filter(|s| s.case_id == id).collect();
    !shards.is_empty()
        && dataset.join(record).is_file()
        && shards.par_iter().all(|s| {
            let p = dataset.join(&s.path);
            let Ok(m) = std::fs::metadata(&p) else {
                return false;
            };
            if m.len() != s.bytes {
                return false;
            }
            let mut h = blake3::Hasher::new();
            std::fs::File::open(&p)
                .and_then(|f| h.update_reader(f).map(|_| ()))
                .is_ok()
                && h.finalize().to_hex().as_str() == s.blake3
        })
}

/// What happened to one case.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Status {
    /// Built (or rebuilt) into the dataset.
    Built,
    /// Up to date: nothing written.
    Skipped,
    /// Refused or failed; see the error.
    Failed,
}

/// Seconds per stage of one case: hashing its inputs and checking its outputs, then the
/// build's own stages (zero when skipped or failed).
#[derive(Debug, Clone, Default, Serialize)]
pub struct CaseTimes {
    /// Hashing the inputs and checking the dataset's outputs for the case.
    pub inputs_s: f64,
    /// The build's stages.
    #[serde(flatten)]
    pub stages: StageTimes,
}

/// A case built or skipped by [`build_or_skip`].
#[derive(Debug, Clone)]
pub enum CaseBuild {
    /// The dataset already held the case's outputs for these inputs.
    UpToDate {
        /// Case id.
        case_id: String,
    },
    /// Built; the report of its commit.
    Built(Box<BuildReport>),
}

/// Builds case `case_dir` into `dataset` unless it is up to date there (same
/// [`input_hash`], [`outputs_complete`]) or `force`; records the input hash with the
/// case's commit. `force` also replaces a case of the same id from another folder. `stage` is told what runs next (`hashing inputs`, `building`).
pub fn build_or_skip(
    case_dir: &Path,
    dataset: &Path,
    force: bool,
    options: &BuildOptions,
    stage: &(dyn Fn(&'static str) + Sync),
) -> Result<(CaseBuild, f64)> {
    let t = Instant::now();
    let id = CaseManifest::read(case_dir)?.case_id;
    // Inputs are hashed before building only when the dataset already holds complete
    // outputs of this case from some inputs (the skip check); a new or forced case is hashed
    // beside its build.
    let manifest = Manifest::read(dataset).ok();
    // Another folder with this case id is another case, never "up to date".
    if let Some(have) = manifest.as_ref().and_then(|m| m.case_info.get(&id))
        && !force
        && !have.source.is_empty()
        && have.source != super::build::source_id(case_dir, &options.splits)
    {
        return Err(Error::invalid(
            dataset.join("manifest.json"),
            format!(
                "case id {id} is already in this dataset, built from another case folder: \
                 give {} its own case_id in case.toml, or pass --force to replace the other case",
                case_dir.display()
            ),
        ));
    }
    let recorded = (!force).then_some(manifest).flatten().and_then(|m| {
        let h = m.inputs.get(&id).cloned()?;
        outputs_complete(dataset, &m, &id).then_some(h)
    });
    let commit = |hash: String, staged: super::build::StagedCase| {
        staged.commit(
            dataset,
            options,
            &CommitOptions {
                inputs: Some(hash),
                replace_other_source: force,
            },
        )
    };
    let (report, inputs_s) = match recorded {
        Some(recorded) => {
            stage("hashing inputs");
            let hash = input_hash(case_dir, options, dataset)?;
            if hash == recorded {
                return Ok((
                    CaseBuild::UpToDate { case_id: id },
                    t.elapsed().as_secs_f64(),
                ));
            }
            let inputs_s = t.elapsed().as_secs_f64();
            stage("building");
            (
                commit(hash, stage_case(case_dir, dataset, options)?)?,
                inputs_s,
            )
        }
        None => {
            stage("building");
            let (hash, staged) = rayon::join(
                || input_hash(case_dir, options, dataset),
                || stage_case(case_dir, dataset, options),
            );
            let staged = staged?;
            (commit(hash?, staged)?, 0.0)
        }
    };
    Ok((CaseBuild::Built(Box::new(report)), inputs_s))
}

/// How [`build_all`] runs.
#[derive(Debug, Clone)]
pub struct BuildAllOptions {
    /// Cases built at once (also the rayon pool's thread count); at least 1.
    pub jobs: usize,
    /// Rebuild up-to-date cases too.
    pub force: bool,
    /// What every case is built with.
    pub build: BuildOptions,
}

/// One case's outcome.
#[derive(Debug, Clone, Serialize)]
pub struct CaseOutcome {
    /// Case folder as listed.
    pub case_dir: PathBuf,
    /// Case id, when `case.toml` could be read.
    pub case_id: Option<String>,
    /// Built, skipped or failed.
    pub status: Status,
    /// Stage times.
    pub times: CaseTimes,
    /// Why it failed (the error with its file).
    pub error: Option<String>,
}

/// What [`build_all`] reports as it goes.
#[derive(Debug, Clone, Copy)]
pub enum Event<'a> {
    /// A case started.
    Started(&'a Path),
    /// A case is done.
    Finished(&'a CaseOutcome),
}

/// What [`build_all`] did.
#[derive(Debug, Clone, Serialize)]
pub struct BuildAllReport {
    /// Dataset folder.
    pub dataset: PathBuf,
    /// Cases built at once.
    pub jobs: usize,
    /// Every case, in list order.
    pub cases: Vec<CaseOutcome>,
    /// Cases built.
    pub built: usize,
    /// Cases skipped as up to date.
    pub skipped: usize,
    /// Cases failed.
    pub failed: usize,
    /// Wall time, s.
    pub wall_s: f64,
    /// CPU time (user + system) of this process over the run, s (Linux; else null).
    pub cpu_s: Option<f64>,
}

/// Builds `cases` into `dataset`, `options.jobs` at a time, telling `on_event` as cases start
/// and finish. A case that fails (or panics) is reported in its outcome and the others go on;
/// then the dataset-wide statistics are merged once. `Err` only when the thread pool cannot
/// start or those statistics cannot be merged (an unreadable case record).
pub fn build_all(
    cases: &[PathBuf],
    dataset: &Path,
    options: &BuildAllOptions,
    on_event: &(dyn Fn(Event<'_>) + Sync),
) -> Result<BuildAllReport> {
    if options.jobs == 0 {
        return Err(Error::Config("--jobs must be at least 1".into()));
    }
    let wall = Instant::now();
    let cpu0 = process_cpu_seconds();
    // What a killed run left: its temporary files and staging folders (also when every
    // case turns out up to date).
    if dataset.exists() {
        super::build::complete_interrupted(dataset)?;
    }
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(options.jobs)
        .thread_name(|i| format!("build-all-{i}"))
        .build()
        .map_err(|e| Error::Config(format!("cannot start {} build threads: {e}", options.jobs)))?;

    // Case ids first (case.toml only): two folders with one id would write the same files.
    let mut first_of: std::collections::HashMap<String, &PathBuf> =
        std::collections::HashMap::new();
    let ids: Vec<std::result::Result<String, String>> = cases
        .iter()
        .map(|c| {
            let id = CaseManifest::read(c).map_err(|e| e.to_string())?.case_id;
            match first_of.entry(id.clone()) {
                std::collections::hash_map::Entry::Occupied(first) => Err(format!(
                    "case id {id} is also the id of {} (listed earlier): not built twice",
                    first.get().display()
                )),
                std::collections::hash_map::Entry::Vacant(v) => {
                    v.insert(c);
                    Ok(id)
                }
            }
        })
        .collect();

    // `jobs` workers take the next case; each case runs inside the pool, so at most `jobs`
    // cases are in flight and their inner rayon work shares the pool's threads.
    let mut case_options = options.clone();
    case_options.build.merge_stats = false;
    let options = &case_options;
    let next = AtomicUsize::new(0);
    let slots: Vec<std::sync::Mutex<Option<CaseOutcome>>> =
        cases.iter().map(|_| std::sync::Mutex::new(None)).collect();
    std::thread::scope(|scope| {
        for _ in 0..options.jobs.min(cases.len()) {
            scope.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    let Some(case_dir) = cases.get(i) else {
                        break;
                    };
                    on_event(Event::Started(case_dir));
                    let outcome = match &ids[i] {
                        Err(e) => CaseOutcome {
                            case_dir: case_dir.clone(),
                            case_id: None,
                            status: Status::Failed,
                            times: CaseTimes::default(),
                            error: Some(e.clone()),
                        },
                        Ok(id) => pool.install(|| one_case(case_dir, id, dataset, options)),
                    };
                    on_event(Event::Finished(&outcome));
                    *slots[i].lock().unwrap_or_else(|p| p.into_inner()) = Some(outcome);
                }
            });
        }
    });
    let outcomes: Vec<CaseOutcome> = slots
        .into_iter()
        .map(|s| {
            s.into_inner()
                .unwrap_or_else(|p| p.into_inner())
                .expect("every case has an outcome")
        })
        .collect();
    let count = |st: Status| outcomes.iter().filter(|o| o.status == st).count();
    // The dataset-wide statistics, once for the batch (each case's commit cleared them);
    // also after a batch of skipped cases, which completes an interrupted one. Not when no
    // case got through: the manifest may be why, and the report of the failures comes first.
    if count(Status::Built) + count(Status::Skipped) > 0 {
        super::build::merge_dataset_stats(dataset)?;
    }
    Ok(BuildAllReport {
        dataset: dataset.to_path_buf(),
        jobs: options.jobs,
        built: count(Status::Built),
        skipped: count(Status::Skipped),
        failed: count(Status::Failed),
        cases: outcomes,
        wall_s: wall.elapsed().as_secs_f64(),
        cpu_s: cpu0.and_then(|c0| Some(process_cpu_seconds()? - c0)),
    })
}

fn one_case(case_dir: &Path, id: &str, dataset: &Path, options: &BuildAllOptions) -> CaseOutcome {
    let run = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        build_or_skip(case_dir, dataset, options.force, &options.build, &|_| {})
    }));
    let mut outcome = CaseOutcome {
        case_dir: case_dir.to_path_buf(),
        case_id: Some(id.to_string()),
        status: Status::Failed,
        times: CaseTimes::default(),
        error: None,
    };
    match run {
        Ok(Ok((CaseBuild::UpToDate { .. }, inputs_s))) => {
            outcome.status = Status::Skipped;
            outcome.times.inputs_s = inputs_s;
        }
        Ok(Ok((CaseBuild::Built(r), inputs_s))) => {
            outcome.status = Status::Built;
            outcome.times = CaseTimes {
                inputs_s,
                stages: r.times,
            };
        }
        Ok(Err(e)) => outcome.error = Some(e.to_string()),
        Err(panic) => {
            let msg = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into());
            outcome.error = Some(format!("internal error (panic): {msg}"));
        }
    }
    outcome
}

/// User + system CPU seconds of this process so far (Linux `/proc/self/stat`, in USER_HZ =
/// 100 ticks per second); `None` elsewhere.
pub fn process_cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the parenthesised command name start at field 3 (state); utime and stime
    // are fields 14 and 15.
    let rest = &stat[stat.rfind(')')? + 1..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?;
    Some(ticks as f64 / 100.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn copy(from: &Path, to: &Path) {
        std::fs::create_dir_all(to).unwrap();
        for e in std::fs::read_dir(from).unwrap() {
            let e = e.unwrap();
            if e.file_type().unwrap().is_dir() {
                copy(&e.path(), &to.join(e.file_name()));
            } else {
                std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
            }
        }
    }

    #[test]
    fn only_the_files_the_contract_names_are_inputs() {
        let tmp = tempfile::tempdir().unwrap();
        let case = tmp.path().join("case");
        copy(
            &Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/tiny"),
            &case,
        );
        let dataset = case.join("dataset");
        let opts = BuildOptions::default();
        let before = input_hash(&case, &opts, &dataset).unwrap();
        // Outputs, ground truth and notes beside the inputs are not inputs.
        std::fs::create_dir_all(dataset.join("shards")).unwrap();
        std::fs::write(dataset.join("shards/a.parquet"), "out").unwrap();
        std::fs::write(case.join("ground_truth/truth.json"), "{}").unwrap();
        std::fs::write(case.join("notes.txt"), "seen by nobody").unwrap();
        assert_eq!(input_hash(&case, &opts, &dataset).unwrap(), before);
        // A named file and a file inside a named folder are.
        let plan = std::fs::read(case.join("plan.json")).unwrap();
        std::fs::write(case.join("plan.json"), [&plan[..], b" "].concat()).unwrap();
        let after_plan = input_hash(&case, &opts, &dataset).unwrap();
        assert_ne!(after_plan, before);
        std::fs::write(case.join("rgbd/extra.txt"), "x").unwrap();
        assert_ne!(input_hash(&case, &opts, &dataset).unwrap(), after_plan);
    }

    #[test]
    fn shards_parse_and_split_a_list() {
        let s: Shard = "1/3".parse().unwrap();
        assert_eq!(s, Shard { index: 1, count: 3 });
        assert_eq!(s.to_string(), "1/3");
        for (bad, why) in [
            ("3/3", "below N"),
            ("0/0", "at least 1"),
            ("1", "expected I/N"),
            ("-1/2", "non-negative"),
            ("a/2", "non-negative"),
            ("0/x", "positive"),
        ] {
            let e = bad.parse::<Shard>().unwrap_err().to_string();
            assert!(e.contains(why), "{bad}: {e}");
        }
        let cases: Vec<PathBuf> = (0..7).map(|i| PathBuf::from(format!("c{i}"))).collect();
        let parts: Vec<Vec<PathBuf>> = (0..3)
            .map(|i| select_shard(cases.clone(), Some(Shard { index: i, count: 3 })))
            .collect();
        assert_eq!(parts[0], [PathBuf::from("c0"), "c3".into(), "c6".into()]);
        assert_eq!(parts[2], [PathBuf::from("c2"), "c5".into()]);
        assert_eq!(parts.iter().map(Vec::len).sum::<usize>(), 7);
    }

    #[test]
    fn lists_resolve_relative_to_the_list_file_and_skip_comments() {
        let dir = tempfile::tempdir().unwrap();
        for c in ["b", "a", "not-a-case"] {
            std::fs::create_dir_all(dir.path().join(c)).unwrap();
        }
        std::fs::write(dir.path().join("a/case.toml"), "").unwrap();
        std::fs::write(dir.path().join("b/case.toml"), "").unwrap();
        assert_eq!(
            list_cases(dir.path()).unwrap(),
            [dir.path().join("a"), dir.path().join("b")]
        );
        let list = dir.path().join("cases.txt");
        std::fs::write(&list, "# cases\nb\n\n  a  # the first\n/abs/c\n").unwrap();
        assert_eq!(
            list_cases(&list).unwrap(),
            [dir.path().join("b"), dir.path().join("a"), "/abs/c".into()]
        );
        let e = list_cases(&dir.path().join("a")).unwrap_err().to_string();
        assert!(e.contains("use `arthrocut build`"), "{e}");
        std::fs::write(&list, "# nothing yet\n\n").unwrap();
        let e = list_cases(&list).unwrap_err().to_string();
        assert!(e.contains("lists no case folder"), "{e}");
        let e = list_cases(&dir.path().join("not-a-case"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("no subfolder holds a case.toml"), "{e}");
    }

    #[test]
    fn manifest_updates_from_many_threads_are_never_lost() {
        use crate::export::build::with_manifest_locked;
        let dir = tempfile::tempdir().unwrap();
        std::thread::scope(|scope| {
            for t in 0..8 {
                let ds = dir.path();
                scope.spawn(move || {
                    for k in 0..25 {
                        with_manifest_locked(ds, |m| {
                            m.cases.insert(format!("C{t}-{k}"), String::new());
                            Ok(())
                        })
                        .unwrap();
                    }
                });
            }
        });
        assert_eq!(Manifest::read(dir.path()).unwrap().cases.len(), 200);
    }

    #[test]
    fn process_cpu_time_is_readable_on_linux() {
        if Path::new("/proc/self/stat").exists() {
            assert!(process_cpu_seconds().unwrap() >= 0.0);
        }
    }
}
