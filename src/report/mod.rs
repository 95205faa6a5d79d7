//! `arthrocut report DATASET [--case ID]`: a self-contained HTML QA report of a dataset —
//! per case the stream timeline, clock fits and latency, tracker quality, the blade against
//! the plane during each CUT, the PIT key views and token statistics; a dataset page with
//! the cases × QA metrics, split sizes, exclusions and flags (`docs/report.md`).
//!
//! The report reads only the dataset: `manifest.json`, `cases/<id>.json` (provenance, token
//! QA, curation flags), the `timeline`, `tast`, `agt` and `pit` shards, and
//! `cases/<id>.series.json` ([`case_series`], written by `build`) for what the
//! shards do not hold. It sits above `export` and below `cli`.

pub mod data;
pub mod page;
pub mod plots;

use std::path::{Path, PathBuf};

pub use crate::export::series::{self as series, CaseSeries, case_series};

use crate::error::{Error, Result};
use crate::fsio::write_atomic;

/// What `report` wrote.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ReportSummary {
    /// The HTML file.
    pub path: PathBuf,
    /// Cases in it.
    pub cases: Vec<String>,
    /// Curation flags shown, over all cases.
    pub flags: usize,
    /// Bytes written.
    pub bytes: usize,
}

/// Writes the report of `dataset` (all cases, or only `case`) to `out` (default
/// `DATASET/report.html`).
pub fn write_report(
    dataset: &Path,
    case: Option<&str>,
    out: Option<&Path>,
) -> Result<ReportSummary> {
    let manifest = data::read_manifest(dataset)?;
    let ids: Vec<String> = manifest["cases"]
        .as_object()
        .map(|m| m.keys().cloned().collect())
        .unwrap_or_default();
    let ids = match case {
        Some(c) if ids.iter().any(|i| i == c) => vec![c.to_string()],
        Some(c) => {
            return Err(Error::invalid(
                dataset.join("manifest.json"),
                format!("no case {c:?} in the dataset (cases: {})", ids.join(", ")),
            ));
        }
        None => ids,
    };
    let cases = ids
        .iter()
        .map(|id| data::read_case(dataset, &manifest, id))
        .collect::<Result<Vec<_>>>()?;
    let html = page::page(&manifest, &cases);
    let path = out.map_or_else(|| dataset.join("report.html"), Path::to_path_buf);
    write_atomic(&path, html.as_bytes())?;
    Ok(ReportSummary {
        path,
        flags: cases.iter().map(|c| c.flags.len()).sum(),
        cases: ids,
        bytes: html.len(),
    })
}
