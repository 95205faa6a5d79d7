//! Dataset splits by patient: a case's split is a keyed hash of its subject key (`case.toml`
//! `subject`, default the case id) against the split fractions, unless the split file
//! overrides it. Each case is assigned on its own (no dataset-wide state), so builds of
//! different cases in different processes agree, and the cases of one subject always share a
//! split.
//!
//! ```toml
//! # splits.toml
//! key = "arthrocut-splits-v1"   # hash key: change it to draw a different split
//! train = 0.8
//! val = 0.1
//! test = 0.1
//! [overrides]                   # by case id or subject key
//! "AC-B3B6369F" = "test"
//! ```

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{Error, IoContext, Result};

/// The split names, in order.
pub const SPLITS: [&str; 3] = ["train", "val", "test"];

/// How cases are assigned to splits.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SplitConfig {
    /// Key of the hash; a different key draws a different (equally deterministic) split.
    #[serde(default = "default_key")]
    pub key: String,
    /// Fraction of subjects in `train`.
    #[serde(default = "default_train")]
    pub train: f64,
    /// Fraction in `val`.
    #[serde(default = "default_val")]
    pub val: f64,
    /// Fraction in `test`.
    #[serde(default = "default_val")]
    pub test: f64,
    /// Case id or subject key → split.
    #[serde(default)]
    pub overrides: BTreeMap<String, String>,
    /// The secret of the subject pseudonyms (not part of the split file: `--subject-key`).
    #[serde(skip)]
    pub subject_key: SubjectKey,
}

/// Environment variable read for the subject-pseudonym secret when no `--subject-key` file
/// is given.
pub const SUBJECT_KEY_ENV_VAR: &str = "ARTHROCUT_SUBJECT_KEY";

/// What keys the subject pseudonyms (`subject_hash`) and case sources.
///
/// The split key is public (its default is in this file), so a hash under it can be
/// recomputed, and a short subject id (a 7-digit hospital number) recovered by trying every
/// value. A case that names a `subject` therefore needs a secret, or the explicit
/// `--public-subject-hash` opt-in that says the pseudonyms are reversible.
#[derive(Clone, Default, PartialEq, Eq)]
pub enum SubjectKey {
    /// No key given: cases that name a `subject` are refused.
    #[default]
    Missing,
    /// The public split key, knowingly (`--public-subject-hash`).
    Public,
    /// 32 bytes derived from a secret of at least 32 bytes.
    Secret([u8; 32]),
}

impl std::fmt::Debug for SubjectKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            SubjectKey::Missing => "SubjectKey::Missing",
            SubjectKey::Public => "SubjectKey::Public",
            SubjectKey::Secret(_) => "SubjectKey::Secret(<secret>)",
        })
    }
}

impl SubjectKey {
    /// The key from `file` (its whole content), else from [`SUBJECT_KEY_ENV_VAR`], else
    /// [`SubjectKey::Public`] when `public` (the opt-in), else [`SubjectKey::Missing`].
    pub fn resolve(file: Option<&Path>, public: bool) -> Result<SubjectKey> {
        let secret = match file {
            Some(p) => Some((
                std::fs::read(p).map_err(|e| crate::error::Error::io(p, e))?,
                p.display().to_string(),
            )),
            None => std::env::var_os(SUBJECT_KEY_ENV_VAR)
                .map(|v| (v.into_encoded_bytes(), SUBJECT_KEY_ENV_VAR.to_string())),
        };
        match secret {
            Some((bytes, from)) => {
                if bytes.len() < 32 {
                    return Err(crate::error::Error::Config(format!(
                        "{from}: a subject key needs at least 32 secret bytes, got {} (e.g. `head -c 32 /dev/urandom > subject.key`)",
                        bytes.len()
                    )));
                }
                Ok(SubjectKey::Secret(blake3::derive_key(
                    "arthrocut 2026 subject key",
                    &bytes,
                )))
            }
            None if public => Ok(SubjectKey::Public),
            None => Ok(SubjectKey::Missing),
        }
    }

    /// What the manifest records: `public` or `secret <fingerprint>` (a hash of the derived
    /// key, from which the key cannot be recovered), so every case of a dataset uses one key.
    pub fn label(&self) -> String {
        match self {
            SubjectKey::Missing | SubjectKey::Public => "public".into(),
            SubjectKey::Secret(k) => format!(
                "secret {}",
                &blake3::keyed_hash(k, b"fingerprint").to_hex()[..16]
            ),
        }
    }
}

fn default_key() -> String {
    "arthrocut-splits-v1".into()
}
fn default_train() -> f64 {
    0.8
}
fn default_val() -> f64 {
    0.1
}

impl Default for SplitConfig {
    fn default() -> Self {
        SplitConfig {
            key: default_key(),
            train: default_train(),
            val: default_val(),
            test: default_val(),
            overrides: BTreeMap::new(),
            subject_key: SubjectKey::Missing,
        }
    }
}

impl SplitConfig {
    /// Reads and checks a split file.
    pub fn read(path: &Path) -> Result<SplitConfig> {
        let text = std::fs::read_to_string(path).at(path)?;
        let c: SplitConfig =
            toml::from_str(&text).map_err(|e| Error::invalid(path, e.to_string()))?;
        c.check().map_err(|m| Error::invalid(path, m))?;
        Ok(c)
    }

    /// Fractions in [0, 1] summing to 1 (±1e-9), override targets among [`SPLITS`].
    pub fn check(&self) -> std::result::Result<(), String> {
        for (name, f) in [
            ("train", self.train),
            ("val", self.val),
            ("test", self.test),
        ] {
            if !(0.0..=1.0).contains(&f) {
                return Err(format!("{name} = {f} is not a fraction in [0, 1]"));
            }
        }
        let sum = self.train + self.val + self.test;
        if (sum - 1.0).abs() > 1e-9 {
            return Err(format!(
                "train + val + test = {sum}, must be 1 (e.g. 0.8, 0.1, 0.1)"
            ));
        }
        if self.key.is_empty() {
            return Err("key must not be empty".into());
        }
        for (k, v) in &self.overrides {
            if !SPLITS.contains(&v.as_str()) {
                return Err(format!(
                    "overrides.{k:?} = {v:?} is not a split (train, val, test)"
                ));
            }
        }
        Ok(())
    }

    /// A short hash of the whole configuration, recorded in the manifest so that cases built
    /// under different split files are caught.
    pub fn hash(&self) -> String {
        let text = serde_json::to_string(self).unwrap_or_default();
        blake3::hash(text.as_bytes()).to_hex()[..16].to_string()
    }

    /// A 16-hex keyed hash of `bytes` under `context` and the subject secret, or the split
    /// key when there is no secret.
    pub fn keyed(&self, context: &str, bytes: &[u8]) -> String {
        let key = match &self.subject_key {
            SubjectKey::Secret(k) => blake3::derive_key(context, k),
            _ => blake3::derive_key(context, self.key.as_bytes()),
        };
        blake3::keyed_hash(&key, bytes).to_hex()[..16].to_string()
    }

    /// The keyed hash of a subject key, written to the manifest so `validate` can prove
    /// that no subject is in two splits: pseudonymous under a secret [`SubjectKey`].
    pub fn subject_hash(&self, subject: &str) -> String {
        self.keyed("arthrocut 2026 split subject", subject.as_bytes())
    }

    /// Refuses a case that names a subject (`declared`) when no secret keys the pseudonyms
    /// and the public key was not chosen.
    pub fn check_subject_key(&self, declared: Option<&str>) -> std::result::Result<(), String> {
        if declared.is_some() && self.subject_key == SubjectKey::Missing {
            return Err(format!(
                "the case names a subject, and its pseudonym would be a hash under the public                  split key, which anyone can reverse for a short id by trying every value:                  pass --subject-key FILE (≥ 32 secret bytes) or set {SUBJECT_KEY_ENV_VAR}, or                  accept reversible pseudonyms with --public-subject-hash"
            ));
        }
        Ok(())
    }

    /// The split of a case.
    pub fn assign(&self, case_id: &str, subject: &str) -> &'static str {
        let over = self
            .overrides
            .get(case_id)
            .or_else(|| self.overrides.get(subject));
        if let Some(s) = over {
            return SPLITS.iter().find(|&&x| x == s).copied().unwrap_or("train");
        }
        let key = blake3::derive_key("arthrocut 2026 split draw", self.key.as_bytes());
        let h = blake3::keyed_hash(&key, subject.as_bytes());
        let bytes: [u8; 8] = h.as_bytes()[..8].try_into().expect("8 bytes");
        // 53 bits → a uniform double in [0, 1).
        let u = (u64::from_le_bytes(bytes) >> 11) as f64 / (1u64 << 53) as f64;
        if u < self.train {
            "train"
        } else if u < self.train + self.val {
            "val"
        } else {
            "test"
        }
    }
}

/// The split and subject hash of each case, refusing a subject found in two splits (an
/// override that separates the cases of one patient).
pub fn check_subjects<'a>(
    cases: impl IntoIterator<Item = (&'a str, &'a str, &'a str)>,
) -> std::result::Result<(), String> {
    let mut seen: BTreeMap<&str, (&str, &str)> = BTreeMap::new();
    for (case, split, subject_hash) in cases {
        if let Some((other, other_split)) = seen.get(subject_hash)
            && *other_split != split
        {
            return Err(format!(
                "cases {other} ({other_split}) and {case} ({split}) are one subject in two splits"
            ));
        }
        seen.insert(subject_hash, (case, split));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fractions_are_met_and_assignment_is_stable() {
        let c = SplitConfig::default();
        let mut n: BTreeMap<&str, i32> = BTreeMap::new();
        for i in 0..10_000 {
            *n.entry(c.assign(&format!("case-{i}"), &format!("subject-{i}")))
                .or_insert(0) += 1;
        }
        // Binomial σ at p = 0.1, n = 10⁴ is 30.
        assert!((n["train"] - 8000).abs() < 150, "{n:?}");
        assert!((n["val"] - 1000).abs() < 120, "{n:?}");
        assert!((n["test"] - 1000).abs() < 120, "{n:?}");
        assert_eq!(
            c.assign("a", "s1"),
            c.assign("b", "s1"),
            "one subject, one split"
        );
        let other = SplitConfig {
            key: "other".into(),
            ..c.clone()
        };
        let moved = (0..1000)
            .filter(|i| c.assign("x", &i.to_string()) != other.assign("x", &i.to_string()))
            .count();
        assert!(moved > 200, "a new key draws a new split ({moved} moved)");
    }

    #[test]
    fn overrides_and_checks() {
        let mut c = SplitConfig::default();
        c.overrides.insert("AC-1".into(), "test".into());
        c.overrides.insert("subject-9".into(), "val".into());
        assert_eq!(c.assign("AC-1", "anything"), "test");
        assert_eq!(c.assign("AC-2", "subject-9"), "val");
        c.overrides.insert("AC-3".into(), "holdout".into());
        assert!(c.check().unwrap_err().contains("holdout"));
        let bad = SplitConfig {
            train: 0.9,
            ..SplitConfig::default()
        };
        assert!(bad.check().unwrap_err().contains("must be 1"));
        assert!(check_subjects([("a", "train", "h1"), ("b", "train", "h1")]).is_ok());
        let e = check_subjects([("a", "train", "h1"), ("b", "test", "h1")]).unwrap_err();
        assert!(e.contains("two splits"), "{e}");
        assert_ne!(
            c.subject_hash("s"),
            SplitConfig::default().subject_hash("t")
        );
    }
}
