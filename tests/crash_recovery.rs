//! Transactional dataset writes (issue "Datasets that survive bad input", `docs/reliability.md`):
//! `kill -9` at random points of `build` and `build-all`, and a refusal at every stage.
//! After each, the dataset validates; after a rerun it equals a clean build byte for byte.

mod common;

use std::path::Path;
use std::time::{Duration, Instant};

use common::*;
use rand::{Rng as _, SeedableRng as _};

/// Two cases in one root folder.
fn two_cases(root: &Path) {
    fixture_copy(&root.join("a"), "AC-A", None);
    fixture_copy(&root.join("b"), "AC-B", None);
}

fn validate_ok(ds: &Path, what: &str) {
    let r = arthrocut(&["validate", ds.to_str().unwrap()]);
    assert!(
        r.ok,
        "{what}: the dataset does not validate:\n{}{}",
        r.stdout, r.stderr
    );
}

fn diff(
    a: &std::collections::BTreeMap<String, Vec<u8>>,
    b: &std::collections::BTreeMap<String, Vec<u8>>,
) -> Vec<String> {
    let mut out = Vec::new();
    for k in a.keys().chain(b.keys()) {
        if a.get(k) != b.get(k) && !out.contains(k) {
            out.push(k.clone());
        }
    }
    out
}

#[test]
fn kill_9_at_random_points_then_validate_and_rerun() {
    let tmp = tempdir();
    let root = tmp.path().join("cases");
    two_cases(&root);
    let (rs, reference) = (root.to_str().unwrap(), tmp.path().join("reference"));
    let r = arthrocut(&["build-all", rs, "--out", reference.to_str().unwrap()]);
    assert!(r.ok, "{}", r.stderr);
    let clean = snapshot(&reference);

    let ds = tmp.path().join("ds");
    let d = ds.to_str().unwrap();
    let r = arthrocut(&["build-all", rs, "--out", d]);
    assert!(r.ok, "{}", r.stderr);
    let case_a = root.join("a");
    // The shortest run killed below, timed warm: every kill point is drawn inside it.
    let t = Instant::now();
    let r = arthrocut(&["build", case_a.to_str().unwrap(), "--out", d, "--force"]);
    assert!(r.ok, "{}", r.stderr);
    let shortest = t.elapsed();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(18);
    let (mut killed, mut trials) = (0, 0);
    // Until 20 runs were killed mid-way (a run that ends first is checked all the same).
    while killed < 20 {
        assert!(
            trials < 80,
            "only {killed} of {trials} runs were killed before they ended"
        );
        let trial = trials;
        trials += 1;
        let args: Vec<&str> = if trial % 2 == 0 {
            vec!["build-all", rs, "--out", d, "--force", "--jobs", "2"]
        } else {
            vec!["build", case_a.to_str().unwrap(), "--out", d, "--force"]
        };
        let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_arthrocut"))
            .args(&args)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        let at = Duration::from_secs_f64(rng.random_range(0.0..0.9) * shortest.as_secs_f64());
        std::thread::sleep(at);
        if child.try_wait().unwrap().is_none() {
            child.kill().unwrap(); // SIGKILL
            killed += 1;
        }
        child.wait().unwrap();
        validate_ok(&ds, &format!("trial {trial} ({} after {at:?})", args[0]));
    }
    eprintln!("{killed} of {trials} runs killed mid-way");
    let r = arthrocut(&["build-all", rs, "--out", d]);
    assert!(r.ok, "{}", r.stderr);
    let after = snapshot(&ds);
    assert!(
        after == clean,
        "after the rerun these differ from a clean build: {:?}",
        diff(&after, &clean)
    );
}

/// A refusal at each stage (ingest, align, tokenize, export, commit) leaves every byte as it
/// was.
#[test]
fn a_refusal_at_every_stage_leaves_the_dataset_as_it_was() {
    let tmp = tempdir();
    let root = tmp.path().join("cases");
    two_cases(&root);
    let ds = tmp.path().join("ds");
    let (rs, d) = (root.to_str().unwrap(), ds.to_str().unwrap());
    let r = arthrocut(&["build-all", rs, "--out", d]);
    assert!(r.ok, "{}", r.stderr);
    let before = snapshot(&ds);
    type Breaker = fn(&Path);
    let stages: [(&str, Breaker, &[&str], &str); 5] = [
        (
            "ingest",
            |c| std::fs::write(c.join("plan.json"), b"{\"format_version\": 1,").unwrap(),
            &[],
            "plan.json",
        ),
        (
            "align",
            |c| {
                let p = c.join("case.toml");
                let t = std::fs::read_to_string(&p).unwrap();
                std::fs::write(
                    &p,
                    t.replacen("[clock]\n", "[clock]\nmax_uncertainty_ms = 0.000001\n", 1),
                )
                .unwrap();
            },
            &[],
            "max_uncertainty_ms",
        ),
        (
            "tokenize",
            |c| {
                // The PIT's reference point: without it no position can be tokenized.
                let p = c.join("plan.json");
                let mut v: serde_json::Value =
                    serde_json::from_slice(&std::fs::read(&p).unwrap()).unwrap();
                v["landmarks"]
                    .as_object_mut()
                    .unwrap()
                    .remove("knee_centre");
                std::fs::write(&p, serde_json::to_vec_pretty(&v).unwrap()).unwrap();
            },
            &[],
            "knee_centre",
        ),
        (
            "export",
            |c| {
                let mut names: Vec<_> = std::fs::read_dir(c.join("rgbd/color"))
                    .unwrap()
                    .map(|e| e.unwrap().path())
                    .collect();
                names.sort();
                for p in names {
                    let mut b = std::fs::read(&p).unwrap();
                    let n = b.len();
                    b.truncate(n - 20);
                    std::fs::write(&p, b).unwrap();
                }
            },
            &[],
            "truncated",
        ),
        ("commit", |_| {}, &["--horizon", "2"], "other settings"),
    ];
    for (stage, apply, extra, expect) in stages {
        let case = tmp.path().join(format!("broken-{stage}"));
        if case.exists() {
            std::fs::remove_dir_all(&case).unwrap();
        }
        copy_dir(&root.join("a"), &case);
        apply(&case);
        let mut args = vec!["build", case.to_str().unwrap(), "--out", d, "--force"];
        args.extend_from_slice(extra);
        let r = arthrocut(&args);
        assert!(!r.ok, "{stage}: not refused");
        assert!(r.stderr.contains(expect), "{stage}: {}", r.stderr);
        let now = snapshot(&ds);
        assert!(
            now == before,
            "{stage}: the refusal changed {:?}",
            diff(&now, &before)
        );
        validate_ok(&ds, stage);
    }
}
