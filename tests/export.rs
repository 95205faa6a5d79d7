//! `arthrocut build` on the fixture: byte-identical rebuilds, a build killed at any point
//! leaves only complete files listed and a rerun completes it with the same bytes, and every
//! shard opens in pyarrow, polars and DuckDB with the rows and schema the manifest states.

mod common;

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

use arrow_array::Array as _;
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
    assert_eq!(m["shards"].as_array().unwrap().len(), 14);
    let schemas = Path::new(env!("CARGO_MANIFEST_DIR")).join("schemas/shards");
    let (ok, text) = run_python("check_dataset.py", &[ds.as_os_str(), schemas.as_os_str()]);
    eprintln!("{text}");
    assert!(ok, "{text}");
    assert!(text.contains("check_dataset: 14 shards"), "{text}");
    assert!(text.contains("3 readers, 0 problems"), "{text}");
    assert!(
        text.contains("check_stats: 4 fields against numpy, 0 problems"),
        "{text}"
    );
    assert!(
        text.contains("check_exports: ") && text.contains(" files, 0 problems"),
        "{text}"
    );
}

/// Rewrites shard `rel` of dataset `ds` through `edit` (keeping its file metadata) and updates
/// the manifest's size and checksum, so only the edit itself is wrong.
fn rewrite_shard(
    ds: &Path,
    rel: &str,
    edit: impl FnOnce(arrow_array::RecordBatch) -> arrow_array::RecordBatch,
) {
    use arthrocut::export::parquet::{ParquetOptions, ShardMeta, read_shard_schema, write_shard};
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
    let path = ds.join(rel);
    let footer = read_shard_schema(&path).unwrap();
    let reader = ParquetRecordBatchReaderBuilder::try_new(std::fs::File::open(&path).unwrap())
        .unwrap()
        .build()
        .unwrap();
    let batches: Vec<_> = reader.map(|b| b.unwrap()).collect();
    let schema = batches[0].schema();
    let batch = arrow_select_concat(&schema, &batches);
    let edited = edit(batch);
    let kv = &footer.metadata;
    let meta = ShardMeta {
        family: kv["arthrocut.shard"].clone(),
        schema_version: kv["arthrocut.schema_version"].parse().unwrap(),
        registry_hash: kv["arthrocut.registry_hash"].clone(),
        case_id: kv.get("arthrocut.case_id").cloned(),
        extra: kv
            .iter()
            .filter(|(k, _)| {
                k.starts_with("arthrocut.")
                    && ![
                        "arthrocut.shard",
                        "arthrocut.schema_version",
                        "arthrocut.registry_hash",
                        "arthrocut.case_id",
                        "arthrocut.version",
                    ]
                    .contains(&k.as_str())
            })
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect(),
    };
    let info = write_shard(
        &path,
        &edited.schema(),
        [Ok(edited)],
        &meta,
        &ParquetOptions::default(),
    )
    .unwrap();
    let mpath = ds.join("manifest.json");
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&mpath).unwrap()).unwrap();
    for s in m["shards"].as_array_mut().unwrap() {
        if s["path"] == rel {
            s["bytes"] = info.bytes.into();
            s["blake3"] = info.blake3.clone().into();
        }
    }
    std::fs::write(&mpath, serde_json::to_string_pretty(&m).unwrap()).unwrap();
}

fn arrow_select_concat(
    schema: &arrow_schema::SchemaRef,
    batches: &[arrow_array::RecordBatch],
) -> arrow_array::RecordBatch {
    // Row groups of the test shards are small: concatenate column by column.
    let columns = (0..schema.fields().len())
        .map(|i| {
            let parts: Vec<&dyn arrow_array::Array> =
                batches.iter().map(|b| b.column(i).as_ref()).collect();
            concat(&parts)
        })
        .collect();
    arrow_array::RecordBatch::try_new(schema.clone(), columns).unwrap()
}

fn concat(parts: &[&dyn arrow_array::Array]) -> arrow_array::ArrayRef {
    let data: Vec<arrow_data::ArrayData> = parts.iter().map(|a| a.to_data()).collect();
    let refs: Vec<&arrow_data::ArrayData> = data.iter().collect();
    let total = refs.iter().map(|d| d.len()).sum();
    let mut m = arrow_data::transform::MutableArrayData::new(refs.clone(), true, total);
    for (i, d) in refs.iter().enumerate() {
        m.try_extend(i, 0, d.len()).unwrap();
    }
    arrow_array::make_array(m.freeze())
}

fn validate(ds: &Path) -> Run {
    arthrocut(&["validate", ds.to_str().unwrap()])
}

#[test]
fn validate_detects_corruption_drift_bad_images_and_grammar_invalid_targets() {
    use std::sync::Arc;
    let dir = tempdir();
    let clean = dir.path().join("clean");
    assert!(build(&fixture(), &clean).ok);
    let ok = validate(&clean);
    assert!(ok.ok, "{}{}", ok.stdout, ok.stderr);
    assert!(
        ok.stdout.contains(
            "25 actions and 25 sample targets through the grammar, 107 images decoded, 0 problems"
        ),
        "{}",
        ok.stdout
    );
    let id = "AC-B3B6369F";
    let fresh = |name: &str| {
        let d = dir.path().join(name);
        copy_dir(&clean, &d);
        d
    };

    // A corrupted shard: one byte flipped in the middle.
    let ds = fresh("corrupt");
    let p = ds.join(format!("shards/timeline/{id}.parquet"));
    let mut bytes = std::fs::read(&p).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x5a;
    std::fs::write(&p, &bytes).unwrap();
    let r = validate(&ds);
    assert!(!r.ok);
    assert!(
        r.stdout
            .contains(&format!("shards/timeline/{id}.parquet: BLAKE3")),
        "{}",
        r.stdout
    );

    // A missing shard file.
    let ds = fresh("missing");
    std::fs::remove_file(ds.join(format!("shards/tast/{id}.parquet"))).unwrap();
    let r = validate(&ds);
    assert!(!r.ok);
    assert!(
        r.stdout.contains("listed in manifest.json but unreadable"),
        "{}",
        r.stdout
    );

    // Schema drift: the tast shard loses its `tokens` column.
    let ds = fresh("drift");
    rewrite_shard(&ds, &format!("shards/tast/{id}.parquet"), |b| {
        let keep: Vec<usize> = (0..b.num_columns())
            .filter(|&i| b.schema().field(i).name() != "tokens")
            .collect();
        b.project(&keep).unwrap()
    });
    let r = validate(&ds);
    assert!(!r.ok);
    assert!(
        r.stdout.contains("schema drift") && r.stdout.contains("tokens"),
        "{}",
        r.stdout
    );

    // A PIT image that no longer decodes.
    let ds = fresh("image");
    rewrite_shard(&ds, &format!("shards/pit/{id}.parquet"), |b| {
        let i = b.schema().index_of("png").unwrap();
        let png = b
            .column(i)
            .as_any()
            .downcast_ref::<arrow_array::BinaryArray>()
            .unwrap();
        let cut: Vec<&[u8]> = (0..png.len())
            .map(|k| {
                if k == 3 {
                    &png.value(k)[..20]
                } else {
                    png.value(k)
                }
            })
            .collect();
        let mut cols = b.columns().to_vec();
        cols[i] = Arc::new(arrow_array::BinaryArray::from(cut));
        arrow_array::RecordBatch::try_new(b.schema(), cols).unwrap()
    });
    let r = validate(&ds);
    assert!(!r.ok);
    assert!(
        r.stdout.contains("row 3: PNG does not decode"),
        "{}",
        r.stdout
    );

    // A grammar-invalid target: a CUT whose block starts with no alignment.
    let ds = fresh("grammar");
    rewrite_shard(&ds, &format!("shards/agt/{id}.parquet"), |b| {
        let i = b.schema().index_of("grammar_root").unwrap();
        let t = b.schema().index_of("text").unwrap();
        let text = b
            .column(t)
            .as_any()
            .downcast_ref::<arrow_array::StringArray>()
            .unwrap();
        let roots = b
            .column(i)
            .as_any()
            .downcast_ref::<arrow_array::StringArray>()
            .unwrap();
        let edited: Vec<String> = (0..roots.len())
            .map(|k| {
                if text.value(k).starts_with("<CUT>") {
                    "root".to_string()
                } else {
                    roots.value(k).to_string()
                }
            })
            .collect();
        let mut cols = b.columns().to_vec();
        cols[i] = Arc::new(arrow_array::StringArray::from(edited));
        arrow_array::RecordBatch::try_new(b.schema(), cols).unwrap()
    });
    let r = validate(&ds);
    assert!(!r.ok);
    assert!(
        r.stdout
            .contains("is not accepted by the AGT grammar from root"),
        "{}",
        r.stdout
    );
    assert!(r.stderr.contains("problems"), "{}", r.stderr);

    // A missing image a sample names (the file and the manifest both say it should be there).
    let ds = fresh("no-image");
    let gone = format!("images/{id}/rgb_00023473.png");
    std::fs::remove_file(ds.join(&gone)).unwrap();
    let r = validate(&ds);
    assert!(!r.ok);
    assert!(
        r.stdout.contains(&format!(
            "shards/samples/{id}.parquet: row 1: image {gone} is missing"
        )),
        "{}",
        r.stdout
    );
    assert!(
        r.stdout
            .contains(&format!("{gone}: listed in manifest.json but unreadable")),
        "{}",
        r.stdout
    );
}

// ---- build-all (issue 7): many cases, shards of a list, locking, skipping, failures ----

/// Three tiny cases with distinct ids (seeds 11, 12, 13) under one root, made once per test
/// binary; tests that change a case copy the root first.
fn three_cases() -> &'static Path {
    static ROOT: std::sync::OnceLock<(tempfile::TempDir, std::path::PathBuf)> =
        std::sync::OnceLock::new();
    let (_, root) = ROOT.get_or_init(|| {
        let dir = tempdir();
        let root = dir.path().join("cases");
        std::fs::create_dir_all(&root).unwrap();
        for seed in ["11", "12", "13"] {
            synth_case(&root, &format!("case-{seed}"), "tiny", seed, false);
        }
        (dir, root)
    });
    root
}

fn build_all(root: &Path, out: &Path, extra: &[&str]) -> Run {
    let mut args = vec![
        "build-all",
        root.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    arthrocut(&args)
}

fn manifest(ds: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(ds.join("manifest.json")).unwrap()).unwrap()
}

/// `status` of every case in a `build-all --json` summary, by case folder name.
fn statuses(stdout: &str) -> Vec<(String, String)> {
    let v: serde_json::Value = serde_json::from_str(stdout).unwrap();
    v["cases"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| {
            let dir = Path::new(c["case_dir"].as_str().unwrap());
            (
                dir.file_name().unwrap().to_string_lossy().into_owned(),
                c["status"].as_str().unwrap().to_string(),
            )
        })
        .collect()
}

#[test]
fn build_all_with_two_jobs_gives_the_bytes_of_building_each_case_alone() {
    let root = three_cases();
    let dir = tempdir();
    let all = dir.path().join("all");
    let r = build_all(root, &all, &["--jobs", "2", "--json"]);
    assert!(r.ok, "{}{}", r.stdout, r.stderr);
    let st = statuses(&r.stdout);
    assert_eq!(st.len(), 3);
    assert!(st.iter().all(|(_, s)| s == "built"), "{st:?}");
    let m = manifest(&all);
    let ids: Vec<&String> = m["cases"].as_object().unwrap().keys().collect();
    assert_eq!(ids.len(), 3, "distinct case ids: {m}");
    assert_eq!(m["inputs"].as_object().unwrap().len(), 3, "{m}");
    // Each case alone into its own dataset: the same shard and record bytes.
    for case in tree_dirs(root) {
        let alone = dir
            .path()
            .join(format!("alone-{}", case.file_name().unwrap().display()));
        assert!(build(&case, &alone).ok);
        for f in tree(&alone) {
            if f.starts_with("shards") || f.starts_with("cases") {
                assert!(
                    std::fs::read(alone.join(&f)).unwrap() == std::fs::read(all.join(&f)).unwrap(),
                    "{} differs",
                    f.display()
                );
            }
        }
    }
    // One after the other into one dataset: the same tree, manifest included.
    let seq = dir.path().join("seq");
    for case in tree_dirs(root) {
        assert!(build(&case, &seq).ok);
    }
    assert_same_tree(&all, &seq);
    assert_consistent(&all);
    // The human summary ends with the stage table and the wall time.
    let again = build_all(root, &all, &["--jobs", "2", "--force"]);
    assert!(again.ok, "{}", again.stderr);
    for want in [
        "built 3, skipped 0, failed 0",
        "stage",
        "ingest",
        "export",
        "wall",
    ] {
        assert!(again.stdout.contains(want), "{want}: {}", again.stdout);
    }
    assert_same_tree(&all, &seq);
}

#[test]
fn build_all_merges_the_dataset_statistics_once_and_a_rerun_completes_them() {
    let root = three_cases();
    let dir = tempdir();
    let ds = dir.path().join("ds");
    assert!(build_all(root, &ds, &["--jobs", "2"]).ok);
    let done = std::fs::read(ds.join("manifest.json")).unwrap();
    let m = manifest(&ds);
    // Every case's samples are counted: the merged count is the sum of the case records'.
    let (family, fields) = m["stats"]
        .as_object()
        .unwrap()
        .iter()
        .next()
        .expect("statistics");
    let (field, stats) = fields
        .as_object()
        .unwrap()
        .iter()
        .next()
        .expect("a numeric field");
    let per_case: u64 = m["cases"]
        .as_object()
        .unwrap()
        .values()
        .map(|rel| {
            let rec: serde_json::Value = serde_json::from_str(
                &std::fs::read_to_string(ds.join(rel.as_str().unwrap())).unwrap(),
            )
            .unwrap();
            rec["stats"][family][field]["stats"]["count"]
                .as_u64()
                .unwrap_or(0)
        })
        .sum();
    assert_eq!(stats["count"].as_u64(), Some(per_case), "{family}.{field}");
    // A batch stopped after its last case commit but before the merge leaves `stats` empty;
    // a rerun that skips every case merges them again, to the same bytes.
    let mut cut = m.clone();
    cut["stats"] = serde_json::json!({});
    std::fs::write(
        ds.join("manifest.json"),
        serde_json::to_string_pretty(&cut).unwrap() + "\n",
    )
    .unwrap();
    // `validate` completes the merge first, as the next build would (docs/reliability.md).
    let v = validate(&ds);
    assert!(v.ok, "{}{}", v.stdout, v.stderr);
    assert!(std::fs::read(ds.join("manifest.json")).unwrap() == done);
    std::fs::write(
        ds.join("manifest.json"),
        serde_json::to_string_pretty(&cut).unwrap() + "\n",
    )
    .unwrap();
    let again = build_all(root, &ds, &["--json"]);
    assert!(again.ok, "{}", again.stderr);
    assert!(statuses(&again.stdout).iter().all(|(_, s)| s == "skipped"));
    assert!(std::fs::read(ds.join("manifest.json")).unwrap() == done);
    assert!(validate(&ds).ok);
}

/// The case folders directly under `root`, sorted.
fn tree_dirs(root: &Path) -> Vec<std::path::PathBuf> {
    let mut v: Vec<_> = std::fs::read_dir(root)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.join("case.toml").is_file())
        .collect();
    v.sort();
    v
}

#[test]
fn two_shard_processes_building_into_one_dataset_keep_every_case() {
    let root = three_cases();
    let dir = tempdir();
    for attempt in 0..4 {
        let ds = dir.path().join(format!("ds{attempt}"));
        let children: Vec<_> = ["0/2", "1/2"]
            .into_iter()
            .map(|shard| {
                Command::new(env!("CARGO_BIN_EXE_arthrocut"))
                    .args([
                        "build-all",
                        root.to_str().unwrap(),
                        "--out",
                        ds.to_str().unwrap(),
                        "--shard",
                        shard,
                        "--jobs",
                        "1",
                        "--json",
                    ])
                    .stdout(Stdio::piped())
                    .stderr(Stdio::piped())
                    .spawn()
                    .unwrap()
            })
            .collect();
        let mut built = 0;
        for child in children {
            let out = child.wait_with_output().unwrap();
            let stdout = String::from_utf8_lossy(&out.stdout);
            assert!(
                out.status.success(),
                "{stdout}{}",
                String::from_utf8_lossy(&out.stderr)
            );
            built += statuses(&stdout).len();
        }
        assert_eq!(built, 3, "shards 0/2 and 1/2 split the three cases");
        let m = manifest(&ds);
        assert_eq!(
            m["cases"].as_object().unwrap().len(),
            3,
            "attempt {attempt}: {m}"
        );
        assert_eq!(
            m["inputs"].as_object().unwrap().len(),
            3,
            "attempt {attempt}: {m}"
        );
        assert_eq!(
            m["shards"].as_array().unwrap().len(),
            21,
            "attempt {attempt}: seven families × three cases"
        );
        assert_consistent(&ds);
    }
    let bad = build_all(root, &dir.path().join("bad"), &["--shard", "2/2"]);
    assert!(!bad.ok);
    assert!(bad.stderr.contains("I must be below N"), "{}", bad.stderr);
}

#[test]
fn a_second_build_all_skips_up_to_date_cases_and_rebuilds_a_changed_one() {
    let dir = tempdir();
    let root = dir.path().join("cases");
    copy_dir(three_cases(), &root);
    let ds = dir.path().join("ds");
    let first = build_all(&root, &ds, &["--json"]);
    assert!(first.ok, "{}", first.stderr);
    let before = manifest(&ds);
    let second = build_all(&root, &ds, &["--json"]);
    assert!(second.ok, "{}", second.stderr);
    assert!(
        statuses(&second.stdout).iter().all(|(_, s)| s == "skipped"),
        "{}",
        second.stdout
    );
    assert_eq!(manifest(&ds), before);
    // A single build skips too, unless --force.
    let one = root.join("case-12");
    let r = build(&one, &ds);
    assert!(r.ok && r.stdout.contains("up to date"), "{}", r.stdout);
    let r = arthrocut(&[
        "build",
        one.to_str().unwrap(),
        "--out",
        ds.to_str().unwrap(),
        "--force",
    ]);
    assert!(r.ok && r.stdout.contains("stages: ingest"), "{}", r.stdout);
    assert_eq!(
        manifest(&ds),
        before,
        "a forced rebuild gives the same manifest"
    );

    // Changing an input (a comment in case.toml) rebuilds that case only.
    let toml = one.join("case.toml");
    let mut text = std::fs::read_to_string(&toml).unwrap();
    text.push_str("# touched\n");
    std::fs::write(&toml, text).unwrap();
    let third = build_all(&root, &ds, &["--json"]);
    assert!(third.ok, "{}", third.stderr);
    let st = statuses(&third.stdout);
    assert_eq!(
        st,
        [
            ("case-11".to_string(), "skipped".to_string()),
            ("case-12".into(), "built".into()),
            ("case-13".into(), "skipped".into()),
        ]
    );
    // A listed shard that no longer matches its checksum makes the case stale too;
    // ground_truth/ is not an input.
    let m = manifest(&ds);
    let tl = m["shards"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| {
            s["family"] == "timeline"
                && s["path"].as_str().unwrap().contains(
                    m["cases"]
                        .as_object()
                        .unwrap()
                        .keys()
                        .next()
                        .unwrap()
                        .as_str(),
                )
        })
        .unwrap()["path"]
        .as_str()
        .unwrap()
        .to_string();
    std::fs::write(ds.join(&tl), b"not parquet").unwrap();
    for c in tree_dirs(&root) {
        std::fs::write(c.join("ground_truth/extra.txt"), b"x").unwrap();
    }
    let fourth = build_all(&root, &ds, &["--json"]);
    assert!(fourth.ok, "{}", fourth.stderr);
    let built: Vec<_> = statuses(&fourth.stdout)
        .into_iter()
        .filter(|(_, s)| s == "built")
        .collect();
    assert_eq!(built.len(), 1, "{}", fourth.stdout);
    assert_consistent(&ds);
}

#[test]
fn a_bad_case_among_good_ones_is_reported_and_the_good_ones_are_built() {
    let dir = tempdir();
    let root = dir.path().join("cases");
    std::fs::create_dir_all(&root).unwrap();
    let src = three_cases();
    copy_dir(&src.join("case-11"), &root.join("a-good"));
    copy_dir(&src.join("case-12"), &root.join("c-good"));
    // A case whose tracking file is gone (another id, so it is not a duplicate).
    let missing = root.join("b-missing");
    copy_dir(&src.join("case-13"), &missing);
    std::fs::remove_file(missing.join("tracking/ndi_track.csv")).unwrap();
    // A case.toml that does not parse, and a second folder with an id already listed.
    std::fs::create_dir_all(root.join("d-garbage")).unwrap();
    std::fs::write(root.join("d-garbage/case.toml"), "format_version = [").unwrap();
    copy_dir(&src.join("case-11"), &root.join("e-duplicate"));
    let ds = dir.path().join("ds");
    let r = build_all(&root, &ds, &["--jobs", "2", "--json"]);
    assert!(!r.ok, "{}", r.stdout);
    assert!(r.stderr.contains("3 of 5 cases failed"), "{}", r.stderr);
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    let st = statuses(&r.stdout);
    assert_eq!(
        st.iter().map(|(_, s)| s.as_str()).collect::<Vec<_>>(),
        ["built", "failed", "built", "failed", "failed"],
        "{st:?}"
    );
    let errors: Vec<&str> = v["cases"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|c| c["error"].as_str())
        .collect();
    assert!(errors[0].contains("ndi_track.csv"), "{errors:?}");
    assert!(errors[1].contains("case.toml"), "{errors:?}");
    assert!(
        errors[2].contains("a-good") && errors[2].contains("also the id"),
        "{errors:?}"
    );
    assert_eq!(manifest(&ds)["cases"].as_object().unwrap().len(), 2);
    assert_consistent(&ds);
    // The human summary lists the failures.
    let h = build_all(&root, &ds, &[]);
    assert!(!h.ok);
    assert!(
        h.stdout.contains("FAILED") && h.stdout.contains("b-missing"),
        "{}",
        h.stdout
    );
    assert!(
        h.stdout.contains("built 0, skipped 2, failed 3"),
        "{}",
        h.stdout
    );
}
