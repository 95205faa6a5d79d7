//! `arthrocut build` on the fixture: byte-identical rebuilds, a build killed at any point
//! leaves only complete files listed and a rerun completes it with the same bytes, and every
//! shard opens in pyarrow, polars and DuckDB with the rows and schema the manifest states.

mod common;

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

use common::*;

fn build(case: &Path, out: &Path) -> Run {
    arthrocut(&[
        "build",
        case.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ])
}

fn assert_same_tree(a: &Path, b: &Path) {
    let files = tree(a);
    assert_eq!(files, tree(b), "{} vs {}", a.display(), b.display());
    for f in &files {
        assert!(
            std::fs::read(a.join(f)).unwrap() == std::fs::read(b.join(f)).unwrap(),
            "{} differs",
            f.display()
        );
    }
}

/// Every shard the manifest lists exists with its size and BLAKE3; no temporary file is left.
fn assert_consistent(ds: &Path) {
    for f in tree(ds) {
        let name = f.file_name().unwrap().to_string_lossy().into_owned();
        assert!(
            !name.contains(".tmp-"),
            "temporary file {} visible",
            f.display()
        );
    }
    let Ok(text) = std::fs::read_to_string(ds.join("manifest.json")) else {
        return;
    };
    let m: serde_json::Value = serde_json::from_str(&text).unwrap();
    for s in m["shards"].as_array().unwrap() {
        let p = ds.join(s["path"].as_str().unwrap());
        let bytes = std::fs::read(&p).unwrap();
        assert_eq!(
            bytes.len() as u64,
            s["bytes"].as_u64().unwrap(),
            "{}",
            p.display()
        );
        assert_eq!(
            blake3::hash(&bytes).to_hex().as_str(),
            s["blake3"].as_str().unwrap(),
            "{}",
            p.display()
        );
    }
}

#[test]
fn rebuilding_the_fixture_gives_byte_identical_shards() {
    let dir = tempdir();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    let r = build(&fixture(), &a);
    assert!(r.ok, "{}", r.stderr);
    for family in ["timeline", "tast", "agt", "pit"] {
        assert!(r.stdout.contains(family), "{}", r.stdout);
    }
    assert!(r.stdout.contains("stages: ingest"), "{}", r.stdout);
    assert!(build(&fixture(), &b).ok);
    assert_same_tree(&a, &b);
    // Building again into the same folder changes nothing.
    assert!(build(&fixture(), &a).ok);
    assert_same_tree(&a, &b);
    assert_consistent(&a);
}

#[test]
fn a_build_killed_at_any_point_is_completed_by_a_rerun() {
    let dir = tempdir();
    let clean = dir.path().join("clean");
    assert!(build(&fixture(), &clean).ok);
    for (i, after_ms) in [5u64, 60, 120, 170, 190, 205, 220, 240, 270]
        .into_iter()
        .enumerate()
    {
        let ds = dir.path().join(format!("killed{i}"));
        let mut child = Command::new(env!("CARGO_BIN_EXE_arthrocut"))
            .args([
                "build",
                fixture().to_str().unwrap(),
                "--out",
                ds.to_str().unwrap(),
            ])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(Duration::from_millis(after_ms));
        let _ = child.kill(); // SIGKILL
        let _ = child.wait();
        if ds.exists() {
            // Whatever the manifest lists is complete; temporary files may remain only
            // under their hidden names, which readers never see through the manifest.
            let m = ds.join("manifest.json");
            if m.exists() {
                let text = std::fs::read_to_string(&m).unwrap();
                let v: serde_json::Value = serde_json::from_str(&text).unwrap();
                for s in v["shards"].as_array().unwrap() {
                    let bytes = std::fs::read(ds.join(s["path"].as_str().unwrap())).unwrap();
                    assert_eq!(
                        blake3::hash(&bytes).to_hex().as_str(),
                        s["blake3"].as_str().unwrap()
                    );
                }
            }
        }
        let r = build(&fixture(), &ds);
        assert!(r.ok, "rerun after kill at {after_ms} ms: {}", r.stderr);
        // Leftover temporary files of the killed process are swept by the rerun.
        assert_same_tree(&clean, &ds);
        assert_consistent(&ds);
    }
}

#[test]
fn every_shard_opens_in_pyarrow_polars_and_duckdb_as_the_manifest_says() {
    let dir = tempdir();
    let ds = dir.path().join("ds");
    assert!(build(&fixture(), &ds).ok);
    // A second case in the same dataset keeps the first.
    let second = synth_case(dir.path(), "second", "tiny", "9", false);
    let r = build(&second, &ds);
    assert!(r.ok, "{}", r.stderr);
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ds.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(m["cases"].as_object().unwrap().len(), 2, "{m}");
    assert_eq!(m["shards"].as_array().unwrap().len(), 8);
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let out = Command::new(python())
        .arg(root.join("tests/python/check_dataset.py"))
        .arg(&ds)
        .arg(root.join("schemas/shards"))
        .output()
        .expect("python runs");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    eprintln!("{text}");
    assert!(out.status.success(), "{text}");
    assert!(text.contains("check_dataset: 8 shards"), "{text}");
    assert!(text.contains(", 0 problems"), "{text}");
}
