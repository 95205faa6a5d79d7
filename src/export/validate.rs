//! `arthrocut validate`: checks a dataset folder against its manifest and the shard schemas
//! (`schemas/shards/`, compiled in): every listed file exists with its size and BLAKE3, every
//! shard's columns, types, nullability, units and file metadata match its family's schema,
//! every action text parses and is accepted by the AGT grammar from its start rule, every PIT
//! image decodes to its stated size, and no shard file is left out of the manifest.

use std::collections::{BTreeMap, BTreeSet};
use std::fs::File;
use std::path::Path;

use arrow_array::{Array, BinaryArray, Int32Array, RecordBatch, StringArray};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde::Serialize;

use super::build::{DATASET_VERSION, Manifest, ShardEntry};
use super::parquet::{KEY_CASE_ID, KEY_SHARD, read_shard_schema};
use super::schema::{ShardSchema, check, shard_schemas};
use crate::error::Result;
use crate::tokenize::grammar::{StartState, accepts};

/// One problem found, with the file it is in.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Problem {
    /// Path relative to the dataset root.
    pub path: String,
    /// What is wrong (names the column, row or key).
    pub message: String,
}

/// What `validate` checked and found.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ValidateReport {
    /// Shards checked.
    pub shards: usize,
    /// Rows over all shards.
    pub rows: u64,
    /// Action texts checked against the grammar.
    pub actions: usize,
    /// Sample targets checked against the grammar.
    pub targets: usize,
    /// Images decoded in full: PIT rows, frames-shard rows and every listed PNG file.
    pub images: usize,
    /// Everything wrong; empty for a valid dataset.
    pub problems: Vec<Problem>,
}

fn read_all(path: &Path) -> std::result::Result<Vec<RecordBatch>, String> {
    let file = File::open(path).map_err(|e| e.to_string())?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .and_then(|b| b.build())
        .map_err(|e| e.to_string())?;
    reader
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|e| e.to_string())
}

fn column<'a, T: 'static>(b: &'a RecordBatch, name: &str) -> Option<&'a T> {
    b.column_by_name(name)?.as_any().downcast_ref::<T>()
}

/// Checks the dataset at `dataset`, after completing what a killed build left there (a
/// commit whose journal was written, statistics a killed `build-all` had not merged), as the
/// next build would: a dataset is judged in the state its writers guarantee.
pub fn validate_dataset(dataset: &Path) -> Result<ValidateReport> {
    let journals = std::fs::read_dir(dataset.join(super::commit::STAGING_DIR))
        .into_iter()
        .flatten()
        .flatten()
        .any(|e| e.path().join(super::commit::JOURNAL).is_file());
    if journals {
        super::build::complete_interrupted(dataset)?;
    }
    if let Ok(m) = Manifest::read(dataset)
        && !m.cases.is_empty()
        && m.stats.is_empty()
    {
        super::build::merge_dataset_stats(dataset)?;
    }
    let manifest = Manifest::read(dataset)?;
    let mut r = ValidateReport::default();
    let mut bad = |path: &str, message: String| {
        r.problems.push(Problem {
            path: path.into(),
            message,
        })
    };
    if manifest.dataset_version != DATASET_VERSION {
        bad(
            "manifest.json",
            format!(
                "dataset_version {} is not {DATASET_VERSION}",
                manifest.dataset_version
            ),
        );
    }
    let registry = crate::tokenize::registry::registry_doc();
    if manifest.registry_hash != registry.hash {
        bad(
            "manifest.json",
            format!(
                "registry_hash {} is not this arthrocut's {} (grammar checks use the current registry)",
                manifest.registry_hash, registry.hash
            ),
        );
    }
    if !manifest.cases.is_empty() && manifest.stats.is_empty() {
        bad(
            "manifest.json",
            "`stats` is empty though the dataset has cases (a build-all stopped before its \
             final merge): rerun build-all, which merges them"
                .into(),
        );
    }
    for (id, rel) in &manifest.cases {
        let p = dataset.join(rel);
        match std::fs::read_to_string(&p) {
            Ok(t) => {
                if serde_json::from_str::<serde_json::Value>(&t).is_err() {
                    bad(rel, format!("the case record of {id} is not JSON"));
                }
            }
            Err(e) => bad(rel, format!("the case record of {id} is unreadable: {e}")),
        }
    }
    let specs: BTreeMap<String, ShardSchema> = shard_schemas()
        .into_iter()
        .map(|s| (s.family.clone(), s))
        .collect();
    let listed: BTreeSet<&str> = manifest.shards.iter().map(|s| s.path.as_str()).collect();
    let mut problems = Vec::new();
    for s in &manifest.shards {
        let counter = if s.family == "samples" {
            &mut r.targets
        } else {
            &mut r.actions
        };
        let mut found = check_shard(dataset, s, &specs, counter, &mut r.images);
        problems.append(&mut found);
        r.shards += 1;
        r.rows += s.rows;
    }
    r.problems.append(&mut problems);
    check_files(dataset, &manifest, &mut r);
    // Shard files the manifest does not list.
    if let Ok(families) = std::fs::read_dir(dataset.join("shards")) {
        for fam in families.flatten() {
            for f in std::fs::read_dir(fam.path())
                .into_iter()
                .flatten()
                .flatten()
            {
                let name = f.file_name().to_string_lossy().into_owned();
                let rel = format!("shards/{}/{name}", fam.file_name().to_string_lossy());
                if name.ends_with(".parquet") && !listed.contains(rel.as_str()) {
                    r.problems.push(Problem {
                        path: rel,
                        message: "shard file not listed in manifest.json".into(),
                    });
                }
            }
        }
    }
    Ok(r)
}

fn check_shard(
    dataset: &Path,
    s: &ShardEntry,
    specs: &BTreeMap<String, ShardSchema>,
    actions: &mut usize,
    images: &mut usize,
) -> Vec<Problem> {
    let mut out = Vec::new();
    macro_rules! bad {
        ($m:expr) => {
            out.push(Problem {
                path: s.path.clone(),
                message: $m,
            })
        };
    }
    let path = dataset.join(&s.path);
    let bytes = match std::fs::read(&path) {
        Ok(b) => b,
        Err(e) => {
            bad!(format!("listed in manifest.json but unreadable: {e}"));
            return out;
        }
    };
    if bytes.len() as u64 != s.bytes {
        bad!(format!(
            "{} bytes, manifest.json says {}",
            bytes.len(),
            s.bytes
        ));
    }
    let hash = blake3::hash(&bytes).to_hex().to_string();
    if hash != s.blake3 {
        bad!(format!(
            "BLAKE3 {hash} differs from manifest.json's {} (corrupted or replaced)",
            s.blake3
        ));
    }
    let Some(spec) = specs.get(&s.family) else {
        bad!(format!("unknown shard family {:?}", s.family));
        return out;
    };
    let footer = match read_shard_schema(&path) {
        Ok(f) => f,
        Err(e) => {
            bad!(e.to_string());
            return out;
        }
    };
    for p in check(&footer.schema, &footer.metadata, spec) {
        bad!(format!("schema drift: {p}"));
    }
    if footer.rows != s.rows {
        bad!(format!(
            "{} rows, manifest.json says {}",
            footer.rows, s.rows
        ));
    }
    for (key, want) in [(KEY_SHARD, &s.family), (KEY_CASE_ID, &s.case_id)] {
        if footer.metadata.get(key) != Some(want) {
            bad!(format!(
                "file metadata {key} = {:?}, manifest.json says {want:?}",
                footer.metadata.get(key)
            ));
        }
    }
    if s.family == "samples" && out.is_empty() {
        check_samples(dataset, s, &path, actions, &mut out);
        return out;
    }
    if !matches!(s.family.as_str(), "agt" | "pit" | "frames") || !out.is_empty() {
        return out;
    }
    let batches = match read_all(&path) {
        Ok(b) => b,
        Err(e) => {
            bad!(format!("unreadable rows: {e}"));
            return out;
        }
    };
    let mut row = 0usize;
    for b in &batches {
        if s.family == "agt" {
            let (Some(text), Some(root)) = (
                column::<StringArray>(b, "text"),
                column::<StringArray>(b, "grammar_root"),
            ) else {
                bad!("agt shard without text/grammar_root columns".into());
                return out;
            };
            for i in 0..b.num_rows() {
                if text.is_null(i) {
                    continue;
                }
                *actions += 1;
                let Some(start) = StartState::from_rule_name(root.value(i)) else {
                    bad!(format!(
                        "row {}: unknown grammar root {:?}",
                        row + i,
                        root.value(i)
                    ));
                    continue;
                };
                let block = format!("<AGT>{}</AGT>", text.value(i));
                if let Err(e) = accepts(start, &block) {
                    bad!(format!(
                        "row {}: action {} is not accepted by the AGT grammar from {}: {e}",
                        row + i,
                        text.value(i),
                        root.value(i)
                    ));
                }
            }
        } else if s.family == "frames" {
            for name in ["color", "depth_png"] {
                let Some(png) = column::<BinaryArray>(b, name) else {
                    bad!(format!("frames shard without a {name} column"));
                    return out;
                };
                for i in 0..b.num_rows() {
                    *images += 1;
                    if let Some(m) = image_problem(png.value(i)) {
                        bad!(format!("row {}: {name}: {m}", row + i));
                    }
                }
            }
        } else {
            let (Some(png), Some(w), Some(h)) = (
                column::<BinaryArray>(b, "png"),
                column::<Int32Array>(b, "width"),
                column::<Int32Array>(b, "height"),
            ) else {
                bad!("pit shard without png/width/height columns".into());
                return out;
            };
            for i in 0..b.num_rows() {
                *images += 1;
                if let Some(m) = image_problem(png.value(i)) {
                    bad!(format!("row {}: {m}", row + i));
                    continue;
                }
                let dec = png::Decoder::new(std::io::Cursor::new(png.value(i)));
                match dec.read_info() {
                    Ok(reader) => {
                        let info = reader.info();
                        if (info.width as i32, info.height as i32) != (w.value(i), h.value(i)) {
                            bad!(format!(
                                "row {}: PNG is {}×{}, the row says {}×{}",
                                row + i,
                                info.width,
                                info.height,
                                w.value(i),
                                h.value(i)
                            ));
                        }
                    }
                    Err(e) => bad!(format!("row {}: image does not decode: {e}", row + i)),
                }
            }
        }
        row += b.num_rows();
    }
    out
}

/// What is wrong with an image the dataset ships, if anything: it must decode in full
/// (PNG: chunk lengths, CRCs, zlib; JPEG: segments and scans; [`crate::ingest::png_clean`])
/// and hold nothing the dataset never writes (text chunks, APP segments and comments may
/// carry identifying data).
fn image_problem(bytes: &[u8]) -> Option<String> {
    use crate::ingest::png_clean::{PngLimits, clean_jpeg, clean_png};
    let (kind, cleaned) = if bytes.starts_with(&[0xFF, 0xD8]) {
        ("JPEG", clean_jpeg(bytes, &PngLimits::default()))
    } else {
        ("PNG", clean_png(bytes, &PngLimits::default()))
    };
    match cleaned {
        Err(why) => Some(format!("{kind} does not decode: {why}")),
        Ok(c) if c.bytes != bytes => Some(format!(
            "{kind} holds data the dataset never writes ({})",
            c.dropped.join(", ")
        )),
        Ok(_) => None,
    }
}

/// The image tag of the dataset's template (`template.toml`), `<image>` if unreadable.
fn image_tag(dataset: &Path) -> String {
    std::fs::read_to_string(dataset.join("template.toml"))
        .ok()
        .and_then(|t| super::samples::Template::parse(&t, &dataset.join("template.toml")).ok())
        .map_or_else(|| "<image>".to_string(), |t| t.image)
}

/// Every sample's target through the grammar from its root, every image it names present,
/// and as many image tags in its prompt as images.
fn check_samples(
    dataset: &Path,
    s: &ShardEntry,
    path: &Path,
    actions: &mut usize,
    out: &mut Vec<Problem>,
) {
    use arrow_array::ListArray;
    let mut bad = |m: String| {
        out.push(Problem {
            path: s.path.clone(),
            message: m,
        })
    };
    let batches = match read_all(path) {
        Ok(b) => b,
        Err(e) => return bad(format!("unreadable rows: {e}")),
    };
    let tag = image_tag(dataset);
    let mut row = 0usize;
    for b in &batches {
        let (Some(target), Some(root), Some(prompt), Some(images)) = (
            column::<StringArray>(b, "target"),
            column::<StringArray>(b, "grammar_root"),
            column::<StringArray>(b, "prompt"),
            column::<ListArray>(b, "images"),
        ) else {
            return bad("samples shard without target/grammar_root/prompt/images".into());
        };
        for i in 0..b.num_rows() {
            *actions += 1;
            match StartState::from_rule_name(root.value(i)) {
                None => bad(format!(
                    "row {}: unknown grammar root {:?}",
                    row + i,
                    root.value(i)
                )),
                Some(start) => {
                    if let Err(e) = accepts(start, target.value(i)) {
                        bad(format!(
                            "row {}: target {} is not accepted by the AGT grammar from {}: {e}",
                            row + i,
                            target.value(i),
                            root.value(i)
                        ));
                    }
                }
            }
            let list = images.value(i);
            let Some(names) = list.as_any().downcast_ref::<StringArray>() else {
                return bad("samples.images is not a list of strings".into());
            };
            let tags = prompt.value(i).matches(tag.as_str()).count();
            if tags != names.len() {
                bad(format!(
                    "row {}: the prompt holds {tags} {tag} tags for {} images",
                    row + i,
                    names.len()
                ));
            }
            for k in 0..names.len() {
                let name = names.value(k);
                if !dataset.join(name).is_file() {
                    bad(format!("row {}: image {name} is missing", row + i));
                }
            }
        }
        row += b.num_rows();
    }
}

/// Listed non-shard files with their size and BLAKE3; trainer exports parse with as many
/// image tags as images; no image or export file left out of the manifest; no subject in
/// two splits.
fn check_files(dataset: &Path, manifest: &Manifest, r: &mut ValidateReport) {
    let mut bad = |path: &str, message: String| {
        r.problems.push(Problem {
            path: path.into(),
            message,
        })
    };
    let tag = image_tag(dataset);
    for f in &manifest.files {
        let bytes = match std::fs::read(dataset.join(&f.path)) {
            Ok(b) => b,
            Err(e) => {
                bad(
                    &f.path,
                    format!("listed in manifest.json but unreadable: {e}"),
                );
                continue;
            }
        };
        if bytes.len() as u64 != f.bytes {
            bad(
                &f.path,
                format!("{} bytes, manifest.json says {}", bytes.len(), f.bytes),
            );
        }
        let hash = blake3::hash(&bytes).to_hex().to_string();
        if hash != f.blake3 {
            bad(
                &f.path,
                format!(
                    "BLAKE3 {hash} differs from manifest.json's {} (corrupted or replaced)",
                    f.blake3
                ),
            );
        }
        if [".png", ".jpg", ".jpeg"]
            .iter()
            .any(|x| f.path.ends_with(x))
        {
            r.images += 1;
            if let Some(m) = image_problem(&bytes) {
                bad(&f.path, m);
            }
        }
        if f.path.ends_with(".jsonl") {
            for (n, line) in String::from_utf8_lossy(&bytes).lines().enumerate() {
                let v: serde_json::Value = match serde_json::from_str(line) {
                    Ok(v) => v,
                    Err(e) => {
                        bad(&f.path, format!("line {}: not JSON: {e}", n + 1));
                        continue;
                    }
                };
                let images = v["images"].as_array().map_or(0, Vec::len);
                let tags: usize = v["messages"]
                    .as_array()
                    .into_iter()
                    .flatten()
                    .filter_map(|m| m["content"].as_str())
                    .map(|c| c.matches(tag.as_str()).count())
                    .sum();
                if tags != images {
                    bad(
                        &f.path,
                        format!("line {}: {tags} {tag} tags for {images} images", n + 1),
                    );
                }
                for im in v["images"].as_array().into_iter().flatten() {
                    let name = im.as_str().unwrap_or_default();
                    if !dataset.join(name).is_file() {
                        bad(&f.path, format!("line {}: image {name} is missing", n + 1));
                    }
                }
            }
        }
    }
    let listed: BTreeSet<&str> = manifest.files.iter().map(|f| f.path.as_str()).collect();
    let mut dirs = vec![dataset.join("images"), dataset.join("exports")];
    while let Some(d) = dirs.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            let p = e.path();
            if e.file_type().is_ok_and(|t| t.is_dir()) {
                dirs.push(p);
                continue;
            }
            let rel = p
                .strip_prefix(dataset)
                .unwrap_or(&p)
                .to_string_lossy()
                .replace('\\', "/");
            let name = e.file_name().to_string_lossy().into_owned();
            if !name.starts_with('.') && !listed.contains(rel.as_str()) {
                bad(&rel, "file not listed in manifest.json".into());
            }
        }
    }
    if let Err(m) = super::splits::check_subjects(
        manifest
            .case_info
            .iter()
            .map(|(c, e)| (c.as_str(), e.split.as_str(), e.subject_hash.as_str())),
    ) {
        bad("manifest.json", m);
    }
}
