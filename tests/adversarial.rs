//! Datasets that survive bad input (issue "Datasets that survive bad input"): one test per
//! numbered finding, named after it. Findings not yet covered are listed in the session
//! notes.

mod common;

use common::*;

/// Finding 1: one extreme value (1e308 in one RTDE cell) overflowed a per-field std to inf,
/// written as `null`, after which every build into the dataset failed.
#[test]
fn finding_01_one_extreme_value_does_not_poison_the_dataset() {
    let tmp = tempdir();
    let case = tmp.path().join("case");
    copy_dir(&fixture(), &case);
    let csv = case.join("robot/rtde.csv");
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    // target_moment_0 (the joint torque the timeline and TAST carry) of one row.
    let header: Vec<&str> = lines[0].split(' ').collect();
    let col = header.iter().position(|h| *h == "target_moment_0").unwrap();
    let mut cells: Vec<String> = lines[50].split(' ').map(String::from).collect();
    cells[col] = "1e308".into();
    lines[50] = cells.join(" ");
    std::fs::write(&csv, lines.join("\n") + "\n").unwrap();

    let ds = tmp.path().join("ds");
    let (c, d) = (case.to_str().unwrap(), ds.to_str().unwrap());
    for round in 0..2 {
        let r = arthrocut(&["build", c, "--out", d, "--force"]);
        assert!(r.ok, "build {round}: {}", r.stderr);
    }
    let manifest = std::fs::read_to_string(ds.join("manifest.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&manifest).unwrap();
    let stats = &v["stats"];
    assert!(
        stats.is_object() && !stats.as_object().unwrap().is_empty(),
        "{manifest}"
    );
    assert!(!manifest.contains("null"), "a null in manifest.json");
    for entry in std::fs::read_dir(ds.join("cases")).unwrap() {
        let p = entry.unwrap().path();
        let t = std::fs::read_to_string(&p).unwrap();
        // A field's statistics never hold a non-finite number (JSON null).
        assert!(
            !t.contains("\"std\": null") && !t.contains("\"mean\": null"),
            "{}",
            p.display()
        );
    }
    let r = arthrocut(&["validate", d]);
    assert!(r.ok, "{}{}", r.stdout, r.stderr);
}

/// Finding 13: a closed stdout (`inspect CASE | head -1`, `build-all … | head -1`) panicked,
/// and `build-all` then left the dataset's statistics empty. Now it is a normal end: the
/// work completes, only the output is dropped.
#[test]
fn finding_13_a_closed_stdout_is_a_normal_end() {
    use std::process::{Command, Stdio};
    let tmp = tempdir();
    let cases = tmp.path().join("cases");
    copy_dir(&fixture(), &cases.join("a"));
    let ds = tmp.path().join("ds");
    let fixture_dir = fixture();
    let runs: [Vec<&std::ffi::OsStr>; 2] = [
        vec!["inspect".as_ref(), fixture_dir.as_os_str()],
        vec![
            "build-all".as_ref(),
            cases.as_os_str(),
            "--out".as_ref(),
            ds.as_os_str(),
        ],
    ];
    for args in runs {
        let mut child = Command::new(env!("CARGO_BIN_EXE_arthrocut"))
            .args(&args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        // Close the reading end before the command writes anything: every write is EPIPE.
        drop(child.stdout.take());
        let out = child.wait_with_output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{args:?}: {:?} {stderr}", out.status);
        assert!(!stderr.contains("panicked"), "{args:?}: {stderr}");
    }
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ds.join("manifest.json")).unwrap()).unwrap();
    assert!(
        manifest["stats"].as_object().is_some_and(|m| !m.is_empty()),
        "{manifest}"
    );
}
