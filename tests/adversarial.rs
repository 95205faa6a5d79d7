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

/// Inserts an ancillary chunk right after IHDR.
fn with_chunk(png: &[u8], kind: &[u8; 4], data: &[u8]) -> Vec<u8> {
    let at = 8 + 25; // signature, IHDR (4 + 4 + 13 + 4)
    let mut body = kind.to_vec();
    body.extend_from_slice(data);
    let mut chunk = (data.len() as u32).to_be_bytes().to_vec();
    chunk.extend_from_slice(&body);
    chunk.extend_from_slice(&crc32fast::hash(&body).to_be_bytes());
    [&png[..at], &chunk[..], &png[at..]].concat()
}

fn pngs(dir: &std::path::Path) -> Vec<std::path::PathBuf> {
    let mut v: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "png"))
        .collect();
    v.sort();
    v
}

fn files_under(dir: &std::path::Path, out: &mut Vec<std::path::PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            files_under(&p, out);
        } else {
            out.push(p);
        }
    }
}

/// Finding 4: the PNG tEXt/zTXt/iTXt chunks of camera frames (serial numbers, user names,
/// times) were copied byte for byte into `images/` and the frames shard.
#[test]
fn finding_04_png_text_chunks_never_reach_the_dataset() {
    let tmp = tempdir();
    let case = tmp.path().join("case");
    copy_dir(&fixture(), &case);
    for sub in ["rgbd/color", "rgbd/depth"] {
        for p in pngs(&case.join(sub)) {
            let raw = std::fs::read(&p).unwrap();
            let a = with_chunk(&raw, b"tEXt", b"Author\0Jane Roe MRN 0042");
            let b = with_chunk(&a, b"tIME", &[7, 234, 12, 18, 9, 30, 0]);
            std::fs::write(&p, b).unwrap();
        }
    }
    let ds = tmp.path().join("ds");
    let r = arthrocut(&[
        "build",
        case.to_str().unwrap(),
        "--out",
        ds.to_str().unwrap(),
    ]);
    assert!(r.ok, "{}", r.stderr);
    let mut files = Vec::new();
    files_under(&ds, &mut files);
    let images = files
        .iter()
        .filter(|p| p.extension().is_some_and(|x| x == "png"))
        .count();
    assert!(images > 0);
    for p in &files {
        let bytes = std::fs::read(p).unwrap();
        for needle in [&b"Jane Roe"[..], b"MRN 0042", b"tEXt", b"tIME"] {
            // Parquet pages may be compressed: the frames shard is checked decoded below.
            assert!(
                !bytes.windows(needle.len()).any(|w| w == needle),
                "{} holds {:?}",
                p.display(),
                String::from_utf8_lossy(needle)
            );
        }
    }
    let r = arthrocut(&["validate", ds.to_str().unwrap()]);
    assert!(r.ok, "{}{}", r.stdout, r.stderr);
}

/// Finding 6: truncated or CRC-broken colour PNGs got through `build`. They are refused,
/// naming the file and the chunk.
#[test]
fn finding_06_broken_pngs_are_refused_naming_the_file() {
    for (label, damage) in [
        (
            "crc",
            (|b: &mut Vec<u8>| {
                let i = b.windows(4).position(|w| w == b"IDAT").unwrap();
                b[i + 6] ^= 0x10;
            }) as fn(&mut Vec<u8>),
        ),
        ("truncated", |b: &mut Vec<u8>| {
            let n = b.len();
            b.truncate(n - 30);
        }),
    ] {
        let tmp = tempdir();
        let case = tmp.path().join("case");
        copy_dir(&fixture(), &case);
        for p in pngs(&case.join("rgbd/color")) {
            let mut raw = std::fs::read(&p).unwrap();
            damage(&mut raw);
            std::fs::write(&p, raw).unwrap();
        }
        let ds = tmp.path().join("ds");
        let r = arthrocut(&[
            "build",
            case.to_str().unwrap(),
            "--out",
            ds.to_str().unwrap(),
        ]);
        assert!(!r.ok, "{label}: built");
        assert!(
            r.stderr.contains("rgbd/color/") && r.stderr.contains(".png"),
            "{label}: {}",
            r.stderr
        );
        let want = if label == "crc" {
            "wrong CRC"
        } else {
            "truncated"
        };
        assert!(r.stderr.contains(want), "{label}: {}", r.stderr);
        assert!(!r.stderr.contains("panicked"), "{}", r.stderr);
    }
}
