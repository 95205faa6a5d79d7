//! Dataset writes as transactions (`docs/reliability.md`).
//!
//! A case is built into its own staging folder,
//! `DATASET/.staging/<host>-<pid>-<seq>-<case_id>/` ([`host_tag`]), laid out like the
//! dataset, while the dataset is untouched. The commit then runs under the manifest lock:
//!
//! 1. every check (settings, splits, the case's source, folders that are symbolic links)
//!    runs on the new manifest, before anything moves; a refusal removes the staging folder
//!    and leaves the dataset as it was;
//! 2. the staged files are flushed to disk, and a journal (`COMMIT.json`: the files to move
//!    in, the case's earlier files to remove, the new manifest) is written and flushed;
//! 3. the files are renamed into place, the earlier ones removed, the folders flushed, and the
//!    manifest written; then the staging folder goes.
//!
//! A kill before the journal leaves the dataset as it was (the staging folder of a dead
//! process is removed by the next command). A kill after it is completed by the next command
//! that takes the lock ([`recover`]): the journal is replayed forward, which is idempotent.
//! Nothing outside the dataset is ever written or removed through a symbolic link, and only
//! files the manifest lists for the case are removed.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use serde::{Deserialize, Serialize};

use super::build::Manifest;
use crate::error::{Error, IoContext, Result};
use crate::fsio::{sync_dir, sync_file, write_atomic};

/// Folder of the staging folders, inside the dataset (one file system: renames are atomic).
pub const STAGING_DIR: &str = ".staging";
/// The journal of a commit, inside its staging folder.
pub const JOURNAL: &str = "COMMIT.json";

static NEXT_STAGING: AtomicU64 = AtomicU64::new(0);

/// This machine's tag in staging folder names: 8 hex digits of a hash of its host name. On a
/// shared file system (`build-all --shard` tasks on several machines), a staging folder is
/// only ever taken for a dead process's by the machine that made it.
pub fn host_tag() -> &'static str {
    static TAG: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    TAG.get_or_init(|| {
        let name = std::fs::read_to_string("/proc/sys/kernel/hostname")
            .or_else(|_| std::fs::read_to_string("/etc/hostname"))
            .ok()
            .or_else(|| std::env::var("COMPUTERNAME").ok())
            .or_else(|| std::env::var("HOSTNAME").ok())
            .unwrap_or_default();
        blake3::hash(name.trim().as_bytes()).to_hex()[..8].to_string()
    })
}

/// A staging folder; removed when dropped unless committed.
#[derive(Debug)]
pub struct Staging {
    /// The folder, laid out like the dataset.
    pub root: PathBuf,
    committed: bool,
}

impl Staging {
    /// A new, empty staging folder for case `case_id` in `dataset`.
    pub fn new(dataset: &Path, case_id: &str) -> Result<Staging> {
        let parent = dataset.join(STAGING_DIR);
        check_real_dir(dataset, Path::new(STAGING_DIR))?;
        std::fs::create_dir_all(&parent).at(&parent)?;
        let seq = NEXT_STAGING.fetch_add(1, Ordering::Relaxed);
        let root = parent.join(format!(
            "{}-{}-{seq}-{case_id}",
            host_tag(),
            std::process::id()
        ));
        if root.exists() {
            std::fs::remove_dir_all(&root).at(&root)?;
        }
        std::fs::create_dir(&root).at(&root)?;
        Ok(Staging {
            root,
            committed: false,
        })
    }

    /// Every file under the staging folder, as dataset-relative paths (`/`), sorted.
    pub fn files(&self) -> Result<Vec<String>> {
        let mut out = Vec::new();
        let mut dirs = vec![self.root.clone()];
        while let Some(d) = dirs.pop() {
            for e in std::fs::read_dir(&d).at(&d)? {
                let e = e.at(&d)?;
                let t = e.file_type().at(e.path())?;
                if t.is_dir() {
                    dirs.push(e.path());
                } else if t.is_file() {
                    let rel = e.path();
                    let rel = rel.strip_prefix(&self.root).unwrap_or(&rel);
                    let rel = rel.to_string_lossy().replace('\\', "/");
                    if rel != JOURNAL {
                        out.push(rel);
                    }
                }
            }
        }
        out.sort();
        Ok(out)
    }

    /// Commits the staged files: `removals` (dataset-relative) are the case's earlier files,
    /// `manifest` the manifest once they are in. The caller holds the manifest lock.
    pub fn commit(
        mut self,
        dataset: &Path,
        removals: Vec<String>,
        manifest: &Manifest,
    ) -> Result<()> {
        let moves = self.files()?;
        for rel in moves.iter().chain(&removals) {
            check_real_dir(dataset, Path::new(rel).parent().unwrap_or(Path::new("")))?;
        }
        {
            use rayon::prelude::*;
            moves
                .par_iter()
                .try_for_each(|rel| sync_file(&self.root.join(rel)))?;
        }
        let journal = Journal {
            moves,
            removals,
            manifest: manifest.clone(),
        };
        write_atomic(
            &self.root.join(JOURNAL),
            serde_json::to_string(&journal)
                .map_err(|e| Error::Config(e.to_string()))?
                .as_bytes(),
        )?;
        // From here on the commit is decided: a failure is completed by `recover`.
        self.committed = true;
        roll_forward(dataset, &self.root, &journal)
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_dir_all(&self.root);
        }
    }
}

/// What a commit does, written before it does it.
#[derive(Debug, Serialize, Deserialize)]
pub struct Journal {
    /// Staged files to rename into the dataset (dataset-relative).
    pub moves: Vec<String>,
    /// The case's earlier files that the new manifest no longer lists.
    pub removals: Vec<String>,
    /// The manifest once the moves and removals are done.
    pub manifest: Manifest,
}

/// The manifest as written: pretty JSON and a final newline.
pub fn manifest_bytes(m: &Manifest) -> Result<Vec<u8>> {
    Ok(
        (serde_json::to_string_pretty(m).map_err(|e| Error::Config(e.to_string()))? + "\n")
            .into_bytes(),
    )
}

/// Refuses when a folder on the way from `dataset` to `dataset/rel` is a symbolic link or
/// not a folder: a write or a removal through it would reach outside the dataset.
pub fn check_real_dir(dataset: &Path, rel: &Path) -> Result<()> {
    let mut p = dataset.to_path_buf();
    for c in rel.components() {
        p.push(c);
        match std::fs::symlink_metadata(&p) {
            Ok(m) if m.file_type().is_symlink() => {
                return Err(Error::invalid(
                    &p,
                    "is a symbolic link inside the dataset: arthrocut writes and removes only \
                     in the dataset's own folders (replace the link by a folder, or remove it)",
                ));
            }
            Ok(m) if !m.is_dir() => {
                return Err(Error::invalid(
                    &p,
                    "is a file where the dataset needs a folder",
                ));
            }
            Ok(_) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
            Err(e) => return Err(Error::io(&p, e)),
        }
    }
    Ok(())
}

/// Carries out `journal` (again): idempotent, so a replay after a kill completes it.
fn roll_forward(dataset: &Path, staging: &Path, journal: &Journal) -> Result<()> {
    let mut dirs = BTreeSet::new();
    for rel in &journal.moves {
        let (src, dst) = (staging.join(rel), dataset.join(rel));
        if std::fs::symlink_metadata(&src).is_err() {
            continue; // moved before the kill
        }
        let parent = Path::new(rel).parent().unwrap_or(Path::new(""));
        check_real_dir(dataset, parent)?;
        let dir = dataset.join(parent);
        std::fs::create_dir_all(&dir).at(&dir)?;
        std::fs::rename(&src, &dst).at(&dst)?;
        dirs.insert(dir);
    }
    for rel in &journal.removals {
        let parent = Path::new(rel).parent().unwrap_or(Path::new(""));
        if check_real_dir(dataset, parent).is_err() {
            continue; // never through a link
        }
        let p = dataset.join(rel);
        if std::fs::symlink_metadata(&p).is_ok_and(|m| m.is_file()) {
            std::fs::remove_file(&p).at(&p)?;
            dirs.insert(dataset.join(parent));
        }
    }
    for d in &dirs {
        sync_dir(d)?;
    }
    write_atomic(
        &dataset.join("manifest.json"),
        &manifest_bytes(&journal.manifest)?,
    )?;
    std::fs::remove_dir_all(staging).at(staging)?;
    sync_dir(&dataset.join(STAGING_DIR))
}

/// Whether process `pid` runs (Linux `/proc`; elsewhere every process is taken to run).
fn process_runs(pid: u32) -> bool {
    !Path::new("/proc/self").exists() || Path::new("/proc").join(pid.to_string()).exists()
}

/// Completes the commits that killed builds left (their journals: a commit runs under the
/// lock the caller now holds, so a journal is always a dead committer's, from any machine)
/// and removes the staging folders of this machine's dead processes (another machine's are
/// never touched). Returns how many commits were completed.
pub fn recover(dataset: &Path) -> Result<usize> {
    let parent = dataset.join(STAGING_DIR);
    let Ok(entries) = std::fs::read_dir(&parent) else {
        return Ok(0);
    };
    let mut completed = 0;
    let mut folders: Vec<(PathBuf, bool)> = Vec::new();
    for e in entries.flatten() {
        if !e.file_type().is_ok_and(|t| t.is_dir()) {
            continue;
        }
        let name = e.file_name().to_string_lossy().into_owned();
        let mut parts = name.split('-');
        let ours = parts.next() == Some(host_tag());
        let pid = parts.next().and_then(|p| p.parse::<u32>().ok());
        let dead = ours && pid.is_some_and(|p| !process_runs(p));
        folders.push((e.path(), dead));
    }
    folders.sort();
    for (dir, dead) in folders {
        let journal_path = dir.join(JOURNAL);
        if journal_path.is_file() {
            let text = std::fs::read_to_string(&journal_path).at(&journal_path)?;
            let journal: Journal = serde_json::from_str(&text)
                .map_err(|e| Error::at_line(&journal_path, e.line() as u64, e.to_string()))?;
            roll_forward(dataset, &dir, &journal)?;
            completed += 1;
        } else if dead {
            std::fs::remove_dir_all(&dir).at(&dir)?;
        }
    }
    Ok(completed)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A kill between the journal and the manifest: `recover` completes the commit.
    #[test]
    fn a_journal_left_by_a_killed_commit_is_replayed() {
        let d = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(d.path().join("shards/t")).unwrap();
        std::fs::write(d.path().join("shards/t/old.parquet"), b"old").unwrap();
        let dead = d
            .path()
            .join(STAGING_DIR)
            .join(format!("{}-4000000-0-C1", host_tag()));
        std::fs::create_dir_all(dead.join("shards/t")).unwrap();
        std::fs::write(dead.join("shards/t/new.parquet"), b"new").unwrap();
        let mut m = Manifest::empty();
        m.cases.insert("C1".into(), "cases/C1.json".into());
        let journal = Journal {
            moves: vec!["shards/t/new.parquet".into()],
            removals: vec!["shards/t/old.parquet".into()],
            manifest: m.clone(),
        };
        std::fs::write(dead.join(JOURNAL), serde_json::to_vec(&journal).unwrap()).unwrap();
        // A staging folder of a dead process without a journal is only removed; one made on
        // another machine is left alone.
        let unfinished = d
            .path()
            .join(STAGING_DIR)
            .join(format!("{}-4000001-0-C2", host_tag()));
        std::fs::create_dir_all(&unfinished).unwrap();
        let elsewhere = d.path().join(STAGING_DIR).join("0badc0de-4000002-0-C3");
        std::fs::create_dir_all(&elsewhere).unwrap();
        assert_eq!(recover(d.path()).unwrap(), 1);
        assert_eq!(
            std::fs::read(d.path().join("shards/t/new.parquet")).unwrap(),
            b"new"
        );
        assert!(!d.path().join("shards/t/old.parquet").exists());
        assert!(!dead.exists() && !unfinished.exists());
        assert!(
            elsewhere.exists(),
            "another machine's staging folder was removed"
        );
        assert_eq!(Manifest::read(d.path()).unwrap(), m);
        assert_eq!(recover(d.path()).unwrap(), 0);
    }

    #[cfg(unix)]
    #[test]
    fn a_dropped_staging_folder_is_removed_and_links_are_refused() {
        let d = tempfile::tempdir().unwrap();
        let s = Staging::new(d.path(), "C1").unwrap();
        std::fs::write(s.root.join("x"), b"1").unwrap();
        let root = s.root.clone();
        drop(s);
        assert!(!root.exists());
        let outside = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(d.path().join("images")).unwrap();
        std::os::unix::fs::symlink(outside.path(), d.path().join("images/C1")).unwrap();
        let e = check_real_dir(d.path(), Path::new("images/C1")).unwrap_err();
        assert!(e.to_string().contains("symbolic link"), "{e}");
        check_real_dir(d.path(), Path::new("images/C2/x")).unwrap();
    }
}
