//! What the report reads from a dataset: the manifest and case records as JSON, and the
//! columns it plots from the `timeline`, `tast`, `agt` and `pit` shards (parquet-rs's arrow
//! reader, whole shards: one case at a time).

use std::path::{Path, PathBuf};

use arrow_array::cast::AsArray;
use arrow_array::types::{Float64Type, Int32Type, Int64Type};
use arrow_array::{Array, RecordBatch};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

use super::series::CaseSeries;
use crate::error::{Error, IoContext, Result};
use crate::export::curation::Flag;

/// A whole shard's batches.
fn read_batches(path: &Path) -> Result<Vec<RecordBatch>> {
    let file = std::fs::File::open(path).at(path)?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .and_then(|b| b.build())
        .map_err(|e| Error::invalid(path, format!("not a readable Parquet file: {e}")))?;
    reader
        .map(|b| b.map_err(|e| Error::invalid(path, format!("reading a row group: {e}"))))
        .collect()
}

/// One column of every batch, through `get` (row → value).
fn column<T>(
    path: &Path,
    batches: &[RecordBatch],
    name: &str,
    get: impl Fn(&dyn Array, usize) -> Option<T>,
) -> Result<Vec<T>> {
    let mut out = Vec::new();
    for b in batches {
        let c = b
            .column_by_name(name)
            .ok_or_else(|| Error::invalid(path, format!("no column {name:?}")))?;
        for i in 0..c.len() {
            out.push(get(c.as_ref(), i).ok_or_else(|| {
                Error::invalid(path, format!("column {name:?}: unexpected type or null"))
            })?);
        }
    }
    Ok(out)
}

fn bool_at(a: &dyn Array, i: usize) -> Option<bool> {
    a.as_boolean_opt().map(|b| b.is_valid(i) && b.value(i))
}
fn i64_at(a: &dyn Array, i: usize) -> Option<i64> {
    a.as_primitive_opt::<Int64Type>().map(|b| b.value(i))
}
fn i32_at(a: &dyn Array, i: usize) -> Option<i32> {
    a.as_primitive_opt::<Int32Type>().map(|b| b.value(i))
}
fn opt_i32_at(a: &dyn Array, i: usize) -> Option<Option<i32>> {
    a.as_primitive_opt::<Int32Type>()
        .map(|b| b.is_valid(i).then(|| b.value(i)))
}
fn opt_f64_at(a: &dyn Array, i: usize) -> Option<Option<f64>> {
    a.as_primitive_opt::<Float64Type>()
        .map(|b| b.is_valid(i).then(|| b.value(i)))
}
fn opt_str_at(a: &dyn Array, i: usize) -> Option<Option<String>> {
    a.as_string_opt::<i32>()
        .map(|b| b.is_valid(i).then(|| b.value(i).to_string()))
}
fn str_at(a: &dyn Array, i: usize) -> Option<String> {
    opt_str_at(a, i).flatten()
}
fn vec3_at(a: &dyn Array, i: usize) -> Option<Option<[f64; 3]>> {
    let l = a.as_fixed_size_list_opt()?;
    if !l.is_valid(i) {
        return Some(None);
    }
    let v = l.value(i);
    let v = v.as_primitive_opt::<Float64Type>()?;
    (v.len() == 3).then(|| Some([v.value(0), v.value(1), v.value(2)]))
}

/// The timeline columns the report plots.
#[derive(Debug, Clone, Default)]
pub struct TimelineCols {
    /// Step index per row.
    pub step: Vec<i64>,
    /// Step time, reference ns.
    pub t_ns: Vec<i64>,
    /// `ee_valid`, `femur_valid`, `tibia_valid`, `robot_valid`.
    pub valid: [Vec<bool>; 4],
    /// An RGB-D frame within half a period.
    pub rgbd: Vec<bool>,
    /// Plane of the phase in progress.
    pub phase: Vec<Option<String>>,
    /// Blade distance to the active plane, mm.
    pub blade_distance_mm: Vec<Option<f64>>,
    /// Blade angle to the active plane, deg.
    pub blade_angle_deg: Vec<Option<f64>>,
}

/// Names of [`TimelineCols::valid`].
pub const VALID_NAMES: [&str; 4] = ["ee", "femur", "tibia", "robot"];

/// The TAST columns.
#[derive(Debug, Clone, Default)]
pub struct TastCols {
    /// Tokens per step.
    pub tokens: Vec<i32>,
    /// `<OOR>` tokens per step.
    pub oor: Vec<u32>,
}

/// One AGT action.
#[derive(Debug, Clone)]
pub struct ActionMark {
    /// Grid step.
    pub step: i64,
    /// `MOVE`, `ALIGN`, `CUT`.
    pub primitive: String,
    /// Plane, when there is one.
    pub plane: Option<String>,
    /// Broken safety rule.
    pub violation: Option<String>,
}

/// One PIT image.
#[derive(Debug, Clone)]
pub struct PitImage {
    /// `mip` or `key_view`.
    pub kind: String,
    /// MIP view.
    pub view: Option<String>,
    /// Key view plane.
    pub plane: Option<String>,
    /// Key view offset along the normal, mm.
    pub offset_mm: Option<f64>,
    /// Columns.
    pub width: i32,
    /// Rows.
    pub height: i32,
    /// Pixel pitch, mm.
    pub spacing_mm: f64,
    /// Centre of pixel (0, 0), LPS (key views).
    pub origin_lps_mm: Option<[f64; 3]>,
    /// Column direction.
    pub u_lps: [f64; 3],
    /// Row direction.
    pub v_lps: [f64; 3],
    /// PNG bytes.
    pub png: Vec<u8>,
}

/// Everything the report knows about one case.
#[derive(Debug, Clone)]
pub struct CaseData {
    /// Case id.
    pub id: String,
    /// The case record (`cases/<id>.json`).
    pub record: serde_json::Value,
    /// Curation flags from the record (`curation.flags`).
    pub flags: Vec<Flag>,
    /// `cases/<id>.series.json`, when the build wrote it.
    pub series: Option<CaseSeries>,
    /// Timeline columns.
    pub timeline: TimelineCols,
    /// TAST columns.
    pub tast: TastCols,
    /// AGT actions.
    pub actions: Vec<ActionMark>,
    /// PIT images.
    pub pit: Vec<PitImage>,
}

/// The path of `family`'s shard of `case` from the manifest.
fn shard_path(dataset: &Path, manifest: &serde_json::Value, family: &str, case: &str) -> PathBuf {
    manifest["shards"]
        .as_array()
        .into_iter()
        .flatten()
        .find(|s| s["family"] == family && s["case_id"] == case)
        .and_then(|s| s["path"].as_str())
        .map_or_else(
            || dataset.join(format!("shards/{family}/{case}.parquet")),
            |p| dataset.join(p),
        )
}

fn read_json(path: &Path) -> Result<serde_json::Value> {
    let text = std::fs::read_to_string(path).at(path)?;
    serde_json::from_str(&text).map_err(|e| Error::at_line(path, e.line() as u64, e.to_string()))
}

/// Reads `DATASET/manifest.json` as JSON (the report shows fields it does not know, such as
/// splits and exclusions, as they are).
pub fn read_manifest(dataset: &Path) -> Result<serde_json::Value> {
    read_json(&dataset.join("manifest.json"))
}

/// Reads one case of the dataset.
pub fn read_case(dataset: &Path, manifest: &serde_json::Value, id: &str) -> Result<CaseData> {
    let rel = manifest["cases"][id]
        .as_str()
        .map_or_else(|| format!("cases/{id}.json"), str::to_string);
    let record_path = dataset.join(&rel);
    let record = read_json(&record_path)?;
    let flags = match record.pointer("/curation/flags") {
        Some(f) => serde_json::from_value(f.clone())
            .map_err(|e| Error::invalid(&record_path, format!("curation.flags: {e}")))?,
        None => Vec::new(),
    };
    let series_path = dataset.join(format!("cases/{id}.series.json"));
    let series = if series_path.exists() {
        let text = std::fs::read_to_string(&series_path).at(&series_path)?;
        Some(
            serde_json::from_str(&text)
                .map_err(|e| Error::at_line(&series_path, e.line() as u64, e.to_string()))?,
        )
    } else {
        None
    };

    let p = shard_path(dataset, manifest, "timeline", id);
    let b = read_batches(&p)?;
    let timeline = TimelineCols {
        step: column(&p, &b, "step", i64_at)?,
        t_ns: column(&p, &b, "t_ns", i64_at)?,
        valid: [
            column(&p, &b, "ee_valid", bool_at)?,
            column(&p, &b, "femur_valid", bool_at)?,
            column(&p, &b, "tibia_valid", bool_at)?,
            column(&p, &b, "robot_valid", bool_at)?,
        ],
        rgbd: column(&p, &b, "rgbd_frame", opt_i32_at)?
            .into_iter()
            .map(|f| f.is_some())
            .collect(),
        phase: column(&p, &b, "phase_plane", opt_str_at)?,
        blade_distance_mm: column(&p, &b, "blade_distance_mm", opt_f64_at)?,
        blade_angle_deg: column(&p, &b, "blade_angle_deg", opt_f64_at)?,
    };

    let p = shard_path(dataset, manifest, "tast", id);
    let b = read_batches(&p)?;
    let tast = TastCols {
        tokens: column(&p, &b, "tokens", i32_at)?,
        oor: column(&p, &b, "text", str_at)?
            .iter()
            .map(|t| crate::export::curation::oor_tokens(t))
            .collect(),
    };

    let p = shard_path(dataset, manifest, "agt", id);
    let b = read_batches(&p)?;
    let steps = column(&p, &b, "step", i64_at)?;
    let prims = column(&p, &b, "primitive", str_at)?;
    let planes = column(&p, &b, "plane", opt_str_at)?;
    let viol = column(&p, &b, "violation", opt_str_at)?;
    let actions = steps
        .into_iter()
        .zip(prims)
        .zip(planes)
        .zip(viol)
        .map(|(((step, primitive), plane), violation)| ActionMark {
            step,
            primitive,
            plane,
            violation,
        })
        .collect();

    let p = shard_path(dataset, manifest, "pit", id);
    let b = read_batches(&p)?;
    let kind = column(&p, &b, "kind", str_at)?;
    let view = column(&p, &b, "view", opt_str_at)?;
    let plane = column(&p, &b, "plane", opt_str_at)?;
    let offset = column(&p, &b, "offset_mm", opt_f64_at)?;
    let width = column(&p, &b, "width", i32_at)?;
    let height = column(&p, &b, "height", i32_at)?;
    let spacing = column(&p, &b, "spacing_mm", |a, i| opt_f64_at(a, i).flatten())?;
    let origin = column(&p, &b, "origin_lps_mm", vec3_at)?;
    let u = column(&p, &b, "u_lps", |a, i| vec3_at(a, i).flatten())?;
    let v = column(&p, &b, "v_lps", |a, i| vec3_at(a, i).flatten())?;
    let png = column(&p, &b, "png", |a, i| {
        a.as_binary_opt::<i32>().map(|x| x.value(i).to_vec())
    })?;
    let pit = (0..kind.len())
        .map(|i| PitImage {
            kind: kind[i].clone(),
            view: view[i].clone(),
            plane: plane[i].clone(),
            offset_mm: offset[i],
            width: width[i],
            height: height[i],
            spacing_mm: spacing[i],
            origin_lps_mm: origin[i],
            u_lps: u[i],
            v_lps: v[i],
            png: png[i].clone(),
        })
        .collect();

    Ok(CaseData {
        id: id.into(),
        record,
        flags,
        series,
        timeline,
        tast,
        actions,
        pit,
    })
}
