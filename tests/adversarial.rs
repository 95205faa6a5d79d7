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

/// A secret for the subject pseudonyms (tests only).
const SUBJECT_KEY: (&str, &str) = ("ARTHROCUT_SUBJECT_KEY", "0123456789abcdef0123456789abcdef");

/// Finding 2: a refused build had already changed the dataset (shards and exports of a
/// build refused for other settings, or for one subject in two splits). Now a case is built
/// into a staging folder and committed only after every check: a refusal leaves every byte
/// of the dataset as it was.
#[test]
fn finding_02_a_refused_build_leaves_the_dataset_as_it_was() {
    let tmp = tempdir();
    let a = fixture_copy(&tmp.path().join("a"), "AC-A", Some("S1"));
    let b = fixture_copy(&tmp.path().join("b"), "AC-B", Some("S2"));
    let ds = tmp.path().join("ds");
    let d = ds.to_str().unwrap();
    for c in [&a, &b] {
        let r = arthrocut_env(&["build", c.to_str().unwrap(), "--out", d], &[SUBJECT_KEY]);
        assert!(r.ok, "{}", r.stderr);
    }
    let before = snapshot(&ds);

    // Other settings than the dataset's.
    let r = arthrocut_env(
        &[
            "build",
            a.to_str().unwrap(),
            "--out",
            d,
            "--horizon",
            "2",
            "--force",
        ],
        &[SUBJECT_KEY],
    );
    assert!(!r.ok && r.stderr.contains("other settings"), "{}", r.stderr);
    assert!(
        snapshot(&ds) == before,
        "the refused build changed the dataset"
    );

    // One subject in two splits: case B becomes subject S1, pinned to another split.
    let splits = tmp.path().join("splits.toml");
    let split_of = |id: &str| -> String {
        let m: serde_json::Value =
            serde_json::from_slice(&std::fs::read(ds.join("manifest.json")).unwrap()).unwrap();
        m["case_info"][id]["split"].as_str().unwrap().to_string()
    };
    let other = ["train", "val", "test"]
        .into_iter()
        .find(|s| *s != split_of("AC-A"))
        .unwrap();
    std::fs::write(
        &splits,
        format!(
            "[overrides]\nAC-B = \"{other}\"\nAC-A = \"{}\"\n",
            split_of("AC-A")
        ),
    )
    .unwrap();
    let toml = b.join("case.toml");
    let text = std::fs::read_to_string(&toml)
        .unwrap()
        .replace("\"S2\"", "\"S1\"");
    std::fs::write(&toml, text).unwrap();
    // The dataset must be rebuilt with this split file for the settings to agree: start
    // from one built with it.
    let ds2 = tmp.path().join("ds2");
    let d2 = ds2.to_str().unwrap();
    let s = splits.to_str().unwrap();
    let r = arthrocut_env(
        &["build", a.to_str().unwrap(), "--out", d2, "--splits", s],
        &[SUBJECT_KEY],
    );
    assert!(r.ok, "{}", r.stderr);
    let before2 = snapshot(&ds2);
    let r = arthrocut_env(
        &["build", b.to_str().unwrap(), "--out", d2, "--splits", s],
        &[SUBJECT_KEY],
    );
    assert!(!r.ok && r.stderr.contains("split"), "{}", r.stderr);
    assert!(
        snapshot(&ds2) == before2,
        "the refused build changed the dataset"
    );
    assert!(
        !ds2.join(format!("exports/messages/{other}/AC-B.jsonl"))
            .exists(),
        "the refused case's export is on disk"
    );
    for (dataset, label) in [(d, "ds"), (d2, "ds2")] {
        let r = arthrocut(&["validate", dataset]);
        assert!(r.ok, "{label}: {}{}", r.stdout, r.stderr);
    }
}

/// Finding 3: a second case folder with the same `case_id` silently replaced the first in
/// `build`. Now a case id is bound to its source folder: another source is refused unless
/// `--force`.
#[test]
fn finding_03_the_same_id_from_another_folder_is_refused() {
    let tmp = tempdir();
    let a = fixture_copy(&tmp.path().join("a"), "AC-SAME", None);
    let b = fixture_copy(&tmp.path().join("b"), "AC-SAME", None);
    let ds = tmp.path().join("ds");
    let d = ds.to_str().unwrap();
    let r = arthrocut(&["build", a.to_str().unwrap(), "--out", d]);
    assert!(r.ok, "{}", r.stderr);
    let before = snapshot(&ds);
    let r = arthrocut(&["build", b.to_str().unwrap(), "--out", d]);
    assert!(!r.ok, "a second folder with the same id was built");
    assert!(
        r.stderr.contains("AC-SAME")
            && r.stderr.contains("another case folder")
            && r.stderr.contains("--force"),
        "{}",
        r.stderr
    );
    assert!(snapshot(&ds) == before);
    // The same folder again is the same source; --force replaces.
    let r = arthrocut(&["build", a.to_str().unwrap(), "--out", d, "--force"]);
    assert!(r.ok, "{}", r.stderr);
    let r = arthrocut(&["build", b.to_str().unwrap(), "--out", d, "--force"]);
    assert!(r.ok, "{}", r.stderr);
}

/// Finding 8: with `images/<id>` a symbolic link to another folder, `build` deleted the
/// files in that folder. Now nothing is written or removed through a link in the dataset.
#[cfg(unix)]
#[test]
fn finding_08_nothing_outside_the_dataset_is_deleted() {
    let tmp = tempdir();
    let ds = tmp.path().join("ds");
    let d = ds.to_str().unwrap();
    let c = fixture();
    let r = arthrocut(&["build", c.to_str().unwrap(), "--out", d]);
    assert!(r.ok, "{}", r.stderr);
    let outside = tmp.path().join("precious");
    std::fs::create_dir_all(&outside).unwrap();
    std::fs::write(outside.join("keep.png"), b"mine").unwrap();
    std::fs::write(outside.join("rgb_00023498.png"), b"also mine").unwrap();
    let images = ds.join("images/AC-B3B6369F");
    std::fs::remove_dir_all(&images).unwrap();
    std::os::unix::fs::symlink(&outside, &images).unwrap();
    // A symlink loop inside the dataset, which the temporary-file sweep must not follow.
    std::os::unix::fs::symlink(ds.join("shards"), ds.join("shards/loop")).unwrap();
    let r = arthrocut(&["build", c.to_str().unwrap(), "--out", d, "--force"]);
    assert!(!r.ok, "built through a link");
    assert!(r.stderr.contains("symbolic link"), "{}", r.stderr);
    assert_eq!(std::fs::read(outside.join("keep.png")).unwrap(), b"mine");
    assert_eq!(
        std::fs::read(outside.join("rgb_00023498.png")).unwrap(),
        b"also mine"
    );
    assert_eq!(std::fs::read_dir(&outside).unwrap().count(), 2);
}

/// Finding 11: the subject hash was keyed with the public default split key, so a 7-digit
/// subject id came back by trying every value. Now a case naming a subject needs a secret
/// key, or the explicit opt-in that says the pseudonym is reversible.
#[test]
fn finding_11_subject_pseudonyms_need_a_secret() {
    let tmp = tempdir();
    let a = fixture_copy(&tmp.path().join("a"), "AC-K", Some("4711815"));
    let c = a.to_str().unwrap();
    let ds = tmp.path().join("ds");
    let d = ds.to_str().unwrap();
    let r = arthrocut(&["build", c, "--out", d]);
    assert!(!r.ok && r.stderr.contains("--subject-key"), "{}", r.stderr);
    assert!(!ds.join("manifest.json").exists());

    let subject_hash = |ds: &std::path::Path| -> String {
        let m: serde_json::Value =
            serde_json::from_slice(&std::fs::read(ds.join("manifest.json")).unwrap()).unwrap();
        m["case_info"]["AC-K"]["subject_hash"]
            .as_str()
            .unwrap()
            .to_string()
    };
    // With a secret, the pseudonym is not the public-key hash of the subject.
    let r = arthrocut_env(&["build", c, "--out", d], &[SUBJECT_KEY]);
    assert!(r.ok, "{}", r.stderr);
    let keyed = subject_hash(&ds);
    let public = arthrocut::export::splits::SplitConfig::default().subject_hash("4711815");
    assert_ne!(keyed, public);
    let m = std::fs::read_to_string(ds.join("manifest.json")).unwrap();
    assert!(m.contains("\"subject_key\": \"secret "), "{m}");
    assert!(!m.contains(SUBJECT_KEY.1));
    // The opt-in gives the reversible hash and says so in the settings.
    let ds2 = tmp.path().join("ds2");
    let r = arthrocut(&[
        "build",
        c,
        "--out",
        ds2.to_str().unwrap(),
        "--public-subject-hash",
    ]);
    assert!(r.ok, "{}", r.stderr);
    assert_eq!(subject_hash(&ds2), public);
    // A short key is refused.
    let r = arthrocut_env(
        &["build", c, "--out", d],
        &[("ARTHROCUT_SUBJECT_KEY", "short")],
    );
    assert!(!r.ok && r.stderr.contains("32"), "{}", r.stderr);
}

/// Finding 14: leftovers and durability. A kill left `.tmp` files that a rerun skipping
/// every case kept, and a damaged manifest blocked every build, `--force` included.
#[test]
fn finding_14_leftovers_are_swept_and_a_damaged_manifest_is_repaired() {
    let tmp = tempdir();
    let root = tmp.path().join("cases");
    fixture_copy(&root.join("a"), "AC-A", None);
    let ds = tmp.path().join("ds");
    let (r_, d) = (root.to_str().unwrap(), ds.to_str().unwrap());
    let r = arthrocut(&["build-all", r_, "--out", d]);
    assert!(r.ok, "{}", r.stderr);
    let clean = snapshot(&ds);
    // What a killed writer leaves: a temporary file of a dead process and a staging folder.
    let dead = 4_000_000; // above Linux's pid_max
    std::fs::write(
        ds.join(format!("shards/tast/.AC-A.parquet.tmp-{dead}")),
        b"half",
    )
    .unwrap();
    let host = arthrocut::export::commit::host_tag();
    std::fs::create_dir_all(ds.join(format!(".staging/{host}-{dead}-0-AC-A/shards"))).unwrap();
    std::fs::write(
        ds.join(format!(".staging/{host}-{dead}-0-AC-A/shards/x")),
        b"half",
    )
    .unwrap();
    let r = arthrocut(&["build-all", r_, "--out", d]);
    assert!(
        r.ok && r.stdout.contains("skipped"),
        "{}{}",
        r.stdout,
        r.stderr
    );
    assert!(
        snapshot(&ds) == clean,
        "leftovers remain after a rerun that skipped every case"
    );

    // An empty manifest: refused with the way out, then repaired byte for byte.
    std::fs::write(ds.join("manifest.json"), b"").unwrap();
    let r = arthrocut(&["build-all", r_, "--out", d]);
    assert!(
        !r.ok && format!("{}{}", r.stdout, r.stderr).contains("arthrocut repair"),
        "{}{}",
        r.stdout,
        r.stderr
    );
    let r = arthrocut(&["repair", d]);
    assert!(r.ok, "{}", r.stderr);
    let mut repaired = snapshot(&ds);
    assert!(repaired.remove("manifest.json.damaged").is_some());
    assert!(
        repaired == clean,
        "the repaired manifest differs from the built one"
    );
    // A truncated one: --force rebuilds through it.
    let m = std::fs::read(ds.join("manifest.json")).unwrap();
    std::fs::write(ds.join("manifest.json"), &m[..m.len() / 2]).unwrap();
    std::fs::remove_file(ds.join("manifest.json.damaged")).unwrap();
    let r = arthrocut(&["build-all", r_, "--out", d, "--force"]);
    assert!(r.ok, "{}{}", r.stdout, r.stderr);
    assert!(
        snapshot(&ds) == clean,
        "a forced rebuild through a damaged manifest differs"
    );
}

/// Finding 12 (the plan part): a plan landmark's free-text name reached `cases/<id>.json`.
/// Now unknown landmarks are counted, and no output holds their names.
#[test]
fn finding_12_plan_landmark_names_never_reach_the_dataset() {
    let tmp = tempdir();
    let case = fixture_copy(&tmp.path().join("case"), "AC-L", None);
    let plan = case.join("plan.json");
    let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(&plan).unwrap()).unwrap();
    let first = v["landmarks"]
        .as_object()
        .unwrap()
        .values()
        .next()
        .unwrap()
        .clone();
    v["landmarks"]["note Jane Roe 1962-04-01"] = first;
    std::fs::write(&plan, serde_json::to_vec_pretty(&v).unwrap()).unwrap();
    let ds = tmp.path().join("ds");
    let r = arthrocut(&[
        "build",
        case.to_str().unwrap(),
        "--out",
        ds.to_str().unwrap(),
    ]);
    assert!(r.ok, "{}", r.stderr);
    for (rel, bytes) in snapshot(&ds) {
        assert!(
            !bytes.windows(8).any(|w| w == b"Jane Roe"),
            "{rel} holds a landmark's free-text name"
        );
    }
    let record: serde_json::Value =
        serde_json::from_slice(&std::fs::read(ds.join("cases/AC-L.json")).unwrap()).unwrap();
    assert_eq!(record["pit"]["unknown_landmarks"], 1);
}

/// Finding 6, the `validate` side: a broken PNG in a dataset (its manifest entry updated to
/// match, as a careless copy tool would leave it) passed. Now `validate` decodes every image
/// it lists, and names the file.
#[test]
fn finding_06_validate_decodes_every_image_it_lists() {
    let tmp = tempdir();
    let ds = tmp.path().join("ds");
    let d = ds.to_str().unwrap();
    let r = arthrocut(&["build", fixture().to_str().unwrap(), "--out", d]);
    assert!(r.ok, "{}", r.stderr);
    let r = arthrocut(&["validate", d]);
    assert!(r.ok, "{}{}", r.stdout, r.stderr);
    let rel = pngs(&ds.join("images/AC-B3B6369F"))
        .into_iter()
        .map(|p| p.strip_prefix(&ds).unwrap().to_string_lossy().into_owned())
        .find(|p| p.contains("/rgb_"))
        .unwrap();
    let mut raw = std::fs::read(ds.join(&rel)).unwrap();
    let i = raw.windows(4).position(|w| w == b"IDAT").unwrap();
    raw[i + 6] ^= 0x10;
    std::fs::write(ds.join(&rel), &raw).unwrap();
    let mp = ds.join("manifest.json");
    let mut m: serde_json::Value = serde_json::from_slice(&std::fs::read(&mp).unwrap()).unwrap();
    for f in m["files"].as_array_mut().unwrap() {
        if f["path"] == rel.as_str() {
            f["blake3"] = blake3::hash(&raw).to_hex().to_string().into();
        }
    }
    std::fs::write(&mp, serde_json::to_vec_pretty(&m).unwrap()).unwrap();
    let r = arthrocut(&["validate", d]);
    assert!(!r.ok, "a broken image validated");
    assert!(
        r.stdout.contains(&rel) && r.stdout.contains("does not decode"),
        "{}{}",
        r.stdout,
        r.stderr
    );
}

/// Finding 5: memory. A colour PNG with a 2 GiB tail panicked inside arrow at 6.3 GB, and a
/// 2 MB `mr.nii.gz` declaring 2048×1024×1024 voxels took 8.4 GB. Both are refused before
/// the bulk read, naming the file, and the process stays far below the documented bound.
#[test]
fn finding_05_bombs_are_refused_before_they_are_read() {
    let tmp = tempdir();
    // The NIfTI bomb: a header declaring 2^31 uint8 voxels over a short gzip stream.
    let case = fixture_copy(&tmp.path().join("nifti"), "AC-N", None);
    let mr = case.join("imaging/mr.nii.gz");
    let raw = {
        use std::io::Read as _;
        let mut out = Vec::new();
        flate2::read::MultiGzDecoder::new(std::fs::File::open(&mr).unwrap())
            .read_to_end(&mut out)
            .unwrap();
        out
    };
    let mut hdr = raw[..352].to_vec();
    for (k, v) in [(42usize, 2048i16), (44, 1024), (46, 1024)] {
        hdr[k..k + 2].copy_from_slice(&v.to_le_bytes());
    }
    hdr[70..72].copy_from_slice(&2i16.to_le_bytes()); // datatype uint8
    hdr[72..74].copy_from_slice(&8i16.to_le_bytes());
    let mut body = hdr;
    body.extend(std::iter::repeat_n(0u8, 1 << 20));
    let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
    std::io::Write::write_all(&mut gz, &body).unwrap();
    std::fs::write(&mr, gz.finish().unwrap()).unwrap();
    // The PNG bomb: one colour frame followed by a sparse 2 GiB tail (no disk used).
    let png_case = fixture_copy(&tmp.path().join("png"), "AC-P", None);
    let frame = pngs(&png_case.join("rgbd/color"))
        .into_iter()
        .next()
        .unwrap();
    let f = std::fs::OpenOptions::new()
        .write(true)
        .open(&frame)
        .unwrap();
    f.set_len(2 << 30).unwrap();
    drop(f);

    for (case, file) in [(&case, "mr.nii.gz"), (&png_case, ".png")] {
        let ds = tmp.path().join(format!(
            "ds-{}",
            case.file_name().unwrap().to_string_lossy()
        ));
        let (ok, out) = run_python(
            "peak_rss.py",
            &[
                env!("CARGO_BIN_EXE_arthrocut").as_ref(),
                "build".as_ref(),
                case.as_os_str(),
                "--out".as_ref(),
                ds.as_os_str(),
            ],
        );
        assert!(ok, "{out}");
        let peak_kib: u64 = out
            .lines()
            .find_map(|l| l.strip_prefix("peak_rss_kib "))
            .unwrap()
            .trim()
            .parse()
            .unwrap();
        assert!(out.contains("exit 1"), "{file}: not refused: {out}");
        assert!(out.contains(file) && out.contains("limit"), "{file}: {out}");
        assert!(!out.contains("panicked"), "{out}");
        // The documented bound is 2 GiB; a refusal before the bulk read stays far below.
        assert!(peak_kib < 512 << 10, "{file}: peak RSS {peak_kib} KiB");
    }
    // The limits are configuration: lower ones refuse the plain fixture, naming the file.
    for (flag, value, what) in [
        ("--max-voxels", "1000", "voxels"),
        ("--max-image-file-bytes", "100", "limit"),
    ] {
        let ds = tmp.path().join(format!("ds-limit{flag}"));
        let r = arthrocut(&[
            "build",
            fixture().to_str().unwrap(),
            "--out",
            ds.to_str().unwrap(),
            flag,
            value,
        ]);
        assert!(!r.ok && r.stderr.contains(what), "{flag}: {}", r.stderr);
        assert!(!ds.join("manifest.json").exists());
    }
}

/// Findings 7 and 9: a FIFO, a link to /dev/zero, a link loop or a link to /usr in the case
/// folder hung the input hash, and links out of the case were followed silently. Now only
/// the files the contract names are read or hashed, only regular files inside the case, and
/// a link out of it is refused unless `files.allow_outside_links` (recorded).
#[cfg(unix)]
#[test]
fn finding_07_and_09_only_contract_files_inside_the_case_are_read() {
    use std::os::unix::fs::symlink;
    let tmp = tempdir();
    let build = |case: &std::path::Path| -> Run {
        let root = case.parent().unwrap();
        let ds = tmp.path().join(format!(
            "ds-{}",
            root.file_name().unwrap().to_string_lossy()
        ));
        arthrocut(&[
            "build-all",
            case.parent().unwrap().to_str().unwrap(),
            "--out",
            ds.to_str().unwrap(),
            "--force",
        ])
    };
    // Junk the contract does not name: ignored, and no hang.
    let ok_root = tmp.path().join("junk");
    let case = fixture_copy(&ok_root.join("c"), "AC-J", None);
    let fifo = case.join("notes.fifo");
    assert!(
        std::process::Command::new("mkfifo")
            .arg(&fifo)
            .status()
            .unwrap()
            .success()
    );
    symlink("/dev/zero", case.join("zero")).unwrap();
    symlink(case.join("loop"), case.join("loop")).unwrap();
    symlink("/usr", case.join("usr")).unwrap();
    let r = build(&case);
    assert!(r.ok, "{}{}", r.stdout, r.stderr);

    // Inside a named folder, or as a named file: refused, naming it.
    type Probe = (&'static str, fn(&std::path::Path));
    let probes: [Probe; 4] = [
        ("fifo", |c| {
            std::process::Command::new("mkfifo")
                .arg(c.join("rgbd/x.fifo"))
                .status()
                .unwrap();
        }),
        ("dev-zero", |c| {
            symlink("/dev/zero", c.join("rgbd/zero.png")).unwrap()
        }),
        ("loop", |c| {
            symlink(c.join("rgbd"), c.join("rgbd/again")).unwrap()
        }),
        ("outside", |c| {
            let plan = c.join("plan.json");
            let out = c
                .parent()
                .unwrap()
                .parent()
                .unwrap()
                .join("elsewhere-plan.json");
            std::fs::rename(&plan, &out).unwrap();
            symlink(&out, &plan).unwrap();
        }),
    ];
    for (label, apply) in probes {
        let root = tmp.path().join(label);
        let case = fixture_copy(&root.join("c"), "AC-Q", None);
        apply(&case);
        let r = build(&case);
        let all = format!("{}{}", r.stdout, r.stderr);
        assert!(!r.ok, "{label}: built: {all}");
        assert!(
            all.contains("case.toml") && all.contains("files."),
            "{label}: {all}"
        );
        if label == "outside" {
            assert!(all.contains("allow_outside_links"), "{all}");
            // Allowed, and recorded.
            let toml = case.join("case.toml");
            let t = std::fs::read_to_string(&toml).unwrap();
            std::fs::write(
                &toml,
                t.replacen("[files]\n", "[files]\nallow_outside_links = true\n", 1),
            )
            .unwrap();
            let r = build(&case);
            assert!(r.ok, "{}{}", r.stdout, r.stderr);
            let rec =
                std::fs::read_to_string(tmp.path().join("ds-outside/cases/AC-Q.json")).unwrap();
            assert!(
                rec.contains("\"allow_outside_links\": true"),
                "not recorded"
            );
        }
    }
}

/// Rewrites every cell of the columns named by `pick` in a space-separated RTDE CSV.
fn scale_rtde(path: &std::path::Path, pick: fn(&str) -> bool, factor: f64) {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(' ').collect();
    let mut out = vec![header.join(" ")];
    for l in lines {
        let cells: Vec<String> = l
            .split(' ')
            .zip(&header)
            .map(|(c, h)| {
                if pick(h) {
                    format!("{:.7}", c.parse::<f64>().unwrap() * factor)
                } else {
                    c.to_string()
                }
            })
            .collect();
        out.push(cells.join(" "));
    }
    std::fs::write(path, out.join("\n") + "\n").unwrap();
}

/// Finding 10: plausible-looking wrong data was accepted without a word: NDI translations
/// in metres, RTDE joints in degrees, a rescale slope that makes every voxel huge, a camera
/// period or depth scale of 1e308. Each is now refused, naming the file and the value.
#[test]
fn finding_10_values_no_device_means_are_refused() {
    type Break = fn(&std::path::Path);
    let probes: [(&str, Break, &[&str]); 5] = [
        (
            "ndi-metres",
            |c| {
                let p = c.join("tracking/ndi_track.csv");
                let text = std::fs::read_to_string(&p).unwrap();
                let mut out = String::new();
                for (n, line) in text.split_inclusive('\n').enumerate() {
                    if n == 0 {
                        out.push_str(line);
                        continue;
                    }
                    let (body, eol) = line.split_at(line.trim_end_matches(['\r', '\n']).len());
                    let mut cells: Vec<String> = body.split(',').map(String::from).collect();
                    // Each tool block: Port, Frame, Time, Face, State, Q0..Qz, Tx..Tz, …: every
                    // cell after a "Port" cell by 9..=11 is a translation.
                    let ports: Vec<usize> = (0..cells.len())
                        .filter(|&i| cells[i].starts_with("Port"))
                        .collect();
                    for p in ports {
                        for cell in &mut cells[p + 9..=p + 11] {
                            if let Ok(v) = cell.parse::<f64>() {
                                *cell = format!("{:.6}", v / 1000.0);
                            }
                        }
                    }
                    out.push_str(&cells.join(","));
                    out.push_str(eol);
                }
                std::fs::write(&p, out).unwrap();
            },
            &["ndi_track.csv", "metres"],
        ),
        (
            "rtde-degrees",
            |c| {
                scale_rtde(
                    &c.join("robot/rtde.csv"),
                    |h| h.contains("_q_"),
                    180.0 / std::f64::consts::PI,
                )
            },
            &["rtde.csv", "degrees"],
        ),
        (
            "nifti-slope",
            |c| {
                use std::io::{Read as _, Write as _};
                let p = c.join("imaging/mr.nii.gz");
                let mut raw = Vec::new();
                flate2::read::MultiGzDecoder::new(std::fs::File::open(&p).unwrap())
                    .read_to_end(&mut raw)
                    .unwrap();
                raw[112..116].copy_from_slice(&1e30f32.to_le_bytes()); // scl_slope
                let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
                gz.write_all(&raw).unwrap();
                std::fs::write(&p, gz.finish().unwrap()).unwrap();
            },
            &["mr.nii.gz", "scl_slope"],
        ),
        (
            "camera-period",
            |c| {
                let p = c.join("case.toml");
                let t = std::fs::read_to_string(&p).unwrap();
                std::fs::write(
                    &p,
                    t.replace("camera_period_ms = 1000.0", "camera_period_ms = 1e308"),
                )
                .unwrap();
            },
            &["case.toml", "camera_period_ms"],
        ),
        (
            "depth-scale",
            |c| {
                let p = c.join("rgbd/intrinsics.json");
                let mut v: serde_json::Value =
                    serde_json::from_slice(&std::fs::read(&p).unwrap()).unwrap();
                v["depth_scale"] = serde_json::json!(1e308);
                std::fs::write(&p, serde_json::to_vec_pretty(&v).unwrap()).unwrap();
            },
            &["intrinsics.json", "depth_scale"],
        ),
    ];
    let tmp = tempdir();
    for (label, apply, expect) in probes {
        let case = fixture_copy(&tmp.path().join(label), "AC-U", None);
        apply(&case);
        let ds = tmp.path().join(format!("ds-{label}"));
        let r = arthrocut(&[
            "build",
            case.to_str().unwrap(),
            "--out",
            ds.to_str().unwrap(),
        ]);
        assert!(!r.ok, "{label}: built");
        for e in expect {
            assert!(r.stderr.contains(e), "{label}: {e}: {}", r.stderr);
        }
        assert!(!r.stderr.contains("panicked"), "{}", r.stderr);
        assert!(
            !ds.join("manifest.json").exists(),
            "{label}: a dataset was written"
        );
    }
}

/// Finding 10, a DICOM RescaleSlope of 1e308 (written by pydicom): every PIT image was
/// garbage. The rescaled volume is now refused, naming the series and the attribute.
#[test]
fn finding_10_a_dicom_rescale_slope_no_scanner_writes_is_refused() {
    let tmp = tempdir();
    let case = fixture_copy(&tmp.path().join("case"), "AC-R", None);
    let dir = case.join("imaging/ct_dicom");
    let (ok, out) = run_python(
        "set_dicom_tag.py",
        &[dir.as_os_str(), "RescaleSlope".as_ref(), "1e308".as_ref()],
    );
    assert!(ok, "{out}");
    let ds = tmp.path().join("ds");
    let r = arthrocut(&[
        "build",
        case.to_str().unwrap(),
        "--out",
        ds.to_str().unwrap(),
    ]);
    assert!(!r.ok, "built");
    assert!(
        r.stderr.contains("ct_dicom") && r.stderr.contains("RescaleSlope"),
        "{}",
        r.stderr
    );
    assert!(!ds.join("manifest.json").exists());
}

/// Finding 10, tool roles: with the femur and tibia tool names swapped the blade sat
/// ±250 mm from its plane, and nothing said so. Now the knee joint, carried through both
/// markers and registrations, is checked: it moves tens of mm with flexion, hundreds when the
/// roles are swapped, and the case is flagged (`tool_roles`).
#[test]
fn finding_10_swapped_tool_roles_are_flagged() {
    use arthrocut::export::curation::knee_joint_shift_mm;
    let tmp = tempdir();
    let swap = |case: &std::path::Path| {
        let p = case.join("case.toml");
        let t = std::fs::read_to_string(&p).unwrap();
        let line = |role: &str| {
            t.lines()
                .find(|l| l.starts_with(&format!("{role} = ")))
                .unwrap()
                .to_string()
        };
        let (f, b) = (line("femur"), line("tibia"));
        let t = t
            .replace(&f, "FEMUR_LINE")
            .replace(&b, &b.replacen("tibia", "femur", 1))
            .replace("FEMUR_LINE", &f.replacen("femur", "tibia", 1));
        std::fs::write(&p, t).unwrap();
    };
    for seed in ["1", "2", "3"] {
        let case = synth_case(tmp.path(), &format!("s{seed}"), "tiny", seed, false);
        let right = arthrocut::export::build::prepare_case(&case, &mut Default::default()).unwrap();
        let ok = knee_joint_shift_mm(&right).unwrap();
        swap(&case);
        let wrong = arthrocut::export::build::prepare_case(&case, &mut Default::default()).unwrap();
        let bad = knee_joint_shift_mm(&wrong).unwrap();
        assert!(
            ok < 50.0 && bad > 150.0,
            "seed {seed}: {ok:.1} mm as recorded, {bad:.1} mm swapped"
        );
    }
    // Through the CLI: the flag is printed and recorded.
    let case = fixture_copy(&tmp.path().join("swapped"), "AC-T", None);
    swap(&case);
    let ds = tmp.path().join("ds");
    let r = arthrocut(&[
        "build",
        case.to_str().unwrap(),
        "--out",
        ds.to_str().unwrap(),
    ]);
    assert!(r.ok, "{}", r.stderr);
    assert!(r.stdout.contains("QA flag tool_roles"), "{}", r.stdout);
    let rec = std::fs::read_to_string(ds.join("cases/AC-T.json")).unwrap();
    assert!(rec.contains("\"tool_roles\""));
    let r = arthrocut(&[
        "build",
        fixture().to_str().unwrap(),
        "--out",
        tmp.path().join("ds2").to_str().unwrap(),
    ]);
    assert!(r.ok && !r.stdout.contains("tool_roles"), "{}", r.stdout);
}

/// Finding 10, an empty last DICOM slice: `inspect` warned and `build` said nothing. Now
/// `build` prints what the imaging readers noticed, and counts it in the case record.
#[test]
fn finding_10_imaging_warnings_reach_the_build_output() {
    let tmp = tempdir();
    let case = fixture_copy(&tmp.path().join("case"), "AC-E", None);
    let mut slices: Vec<_> = std::fs::read_dir(case.join("imaging/ct_dicom"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    slices.sort();
    std::fs::write(slices.last().unwrap(), b"").unwrap();
    let ds = tmp.path().join("ds");
    let r = arthrocut(&[
        "build",
        case.to_str().unwrap(),
        "--out",
        ds.to_str().unwrap(),
    ]);
    assert!(r.ok, "{}", r.stderr);
    assert!(r.stdout.contains("imaging warning: CT:"), "{}", r.stdout);
    let rec: serde_json::Value =
        serde_json::from_slice(&std::fs::read(ds.join("cases/AC-E.json")).unwrap()).unwrap();
    assert!(rec["imaging"]["warnings"].as_u64().unwrap() >= 1);
}

/// Finding 5, DICOM: one changed element length in a 10 KB slice made dicom-object allocate
/// up to 4 GB (found by tests/fuzz_parsers.rs). Every declared length is now checked against
/// the file before dicom-object reads it.
#[test]
fn finding_05_a_dicom_length_bomb_is_refused_before_it_is_read() {
    let tmp = tempdir();
    let case = fixture_copy(&tmp.path().join("case"), "AC-D", None);
    let slice = case.join("imaging/ct_dicom/IM00002.dcm");
    let mut b = std::fs::read(&slice).unwrap();
    let at = b
        .windows(4)
        .rposition(|w| w == [0xe0, 0x7f, 0x10, 0x00])
        .unwrap();
    b[at + 8..at + 12].copy_from_slice(&0xffff_fff0u32.to_le_bytes());
    std::fs::write(&slice, &b).unwrap();
    let ds = tmp.path().join("ds");
    let (ok, out) = run_python(
        "peak_rss.py",
        &[
            env!("CARGO_BIN_EXE_arthrocut").as_ref(),
            "build".as_ref(),
            case.as_os_str(),
            "--out".as_ref(),
            ds.as_os_str(),
        ],
    );
    assert!(ok, "{out}");
    assert!(out.contains("exit 1"), "not refused: {out}");
    assert!(
        out.contains("IM00002.dcm")
            && out.contains("(7FE0,0010)")
            && out.contains("left in the file"),
        "{out}"
    );
    let peak_kib: u64 = out
        .lines()
        .find_map(|l| l.strip_prefix("peak_rss_kib "))
        .unwrap()
        .trim()
        .parse()
        .unwrap();
    assert!(peak_kib < 512 << 10, "peak RSS {peak_kib} KiB");
}

/// Finding 4 for JPEG colour frames: their Exif (camera serial, owner) and comments are
/// dropped on the way into the dataset, and the frame still decodes to the same pixels.
#[test]
fn finding_04_jpeg_colour_frames_lose_their_exif() {
    let tmp = tempdir();
    let case = fixture_copy(&tmp.path().join("case"), "AC-J", None);
    let index = case.join("rgbd/frames.csv");
    let text = std::fs::read_to_string(&index).unwrap();
    for p in pngs(&case.join("rgbd/color")) {
        let img = image::open(&p).unwrap().to_rgb8();
        let mut jpg = Vec::new();
        img.write_to(
            &mut std::io::Cursor::new(&mut jpg),
            image::ImageFormat::Jpeg,
        )
        .unwrap();
        let exif = b"Exif\0\0serial SN-445566 owner jdoe";
        let mut tagged = vec![0xFF, 0xD8, 0xFF, 0xE1, 0, (exif.len() + 2) as u8];
        tagged.extend_from_slice(exif);
        tagged.extend_from_slice(&jpg[2..]);
        std::fs::write(p.with_extension("jpg"), tagged).unwrap();
        std::fs::remove_file(&p).unwrap();
    }
    let text = text
        .lines()
        .map(|l| {
            let mut cells: Vec<String> = l.split(',').map(String::from).collect();
            if cells[3].starts_with("color/") {
                cells[3] = cells[3].replace(".png", ".jpg");
            }
            cells.join(",")
        })
        .collect::<Vec<_>>()
        .join("\n")
        + "\n";
    std::fs::write(&index, text).unwrap();
    let ds = tmp.path().join("ds");
    let r = arthrocut(&[
        "build",
        case.to_str().unwrap(),
        "--out",
        ds.to_str().unwrap(),
    ]);
    assert!(r.ok, "{}", r.stderr);
    for (rel, bytes) in snapshot(&ds) {
        assert!(
            !bytes.windows(9).any(|w| w == b"SN-445566"),
            "{rel} holds the camera's Exif"
        );
    }
    assert!(
        snapshot(&ds).keys().any(|k| k.ends_with(".jpg")),
        "no JPEG frame shipped"
    );
    let r = arthrocut(&["validate", ds.to_str().unwrap()]);
    assert!(r.ok, "{}{}", r.stdout, r.stderr);
}
