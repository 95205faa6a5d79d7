//! The one volume type every imaging reader yields (DICOM series, NIfTI-1/2): `f32` voxels
//! in physical units, i-fastest, with the index → patient (LPS, mm) affine in `f64`, so the
//! same scan read from either source gives the same world point for the same voxel.

use std::path::PathBuf;

use nalgebra::Matrix4;
use serde::Serialize;

use crate::geom::VolumeGeometry;

/// Imaging modality, from DICOM `Modality` (0008,0060) or the case's file map for NIfTI.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Modality {
    /// Computed tomography; voxels are Hounsfield units after rescale.
    Ct,
    /// Magnetic resonance; voxels are scanner units after rescale.
    Mr,
    /// Anything else, with its DICOM code (e.g. `PT`).
    Other(String),
    /// Not recorded by the source (a NIfTI file read on its own).
    Unknown,
}

impl Modality {
    /// From a DICOM `Modality` code.
    pub fn from_dicom(code: &str) -> Modality {
        match code.trim() {
            "CT" => Modality::Ct,
            "MR" => Modality::Mr,
            "" => Modality::Unknown,
            other => Modality::Other(other.to_string()),
        }
    }
}

/// The file format a volume was read from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum VolumeFormat {
    /// A DICOM series (one file per slice, or an enhanced multi-frame object).
    Dicom,
    /// NIfTI-1 (348-byte header).
    Nifti1,
    /// NIfTI-2 (540-byte header).
    Nifti2,
}

/// Where a volume came from. Holds no DICOM attribute except the series UID (needed to name
/// the series a user chose) and the transfer syntax; never patient data.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Provenance {
    /// Source format.
    pub format: VolumeFormat,
    /// Files read, in slice order for DICOM.
    pub sources: Vec<PathBuf>,
    /// DICOM SeriesInstanceUID (0020,000E), when the source is DICOM.
    pub series_uid: Option<String>,
    /// DICOM transfer syntax UID of the slices, when the source is DICOM.
    pub transfer_syntax: Option<String>,
    /// What the reader noticed and accepted (e.g. "sform_code 0: qform used").
    pub warnings: Vec<String>,
    /// Objects of the DICOM folder that are no slice of the volume, and why.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub skipped: Vec<SkippedSummary>,
}

/// An object of a DICOM folder that was not read as a slice (for `inspect` and `volume`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SkippedSummary {
    /// The file, relative to the folder.
    pub file: String,
    /// Why it was skipped.
    pub kind: super::dicom::SkipKind,
    /// Its SOP class name (standard name, else the UID), when it is DICOM.
    pub sop_class: Option<String>,
}

/// A scalar volume: `f32` voxels in physical units, i fastest, then j, then k.
#[derive(Debug, Clone, PartialEq)]
pub struct Volume {
    /// Grid size and the index → LPS (mm) affine.
    pub geometry: VolumeGeometry,
    /// `dims[0] · dims[1] · dims[2]` values, index `i + dims[0]·(j + dims[1]·k)`.
    pub voxels: Vec<f32>,
    /// Imaging modality.
    pub modality: Modality,
    /// Source files and what the reader noticed.
    pub provenance: Provenance,
}

impl Volume {
    /// Grid size `[i, j, k]`.
    pub fn dims(&self) -> [usize; 3] {
        self.geometry.dims
    }

    /// The index → LPS (mm) affine.
    pub fn lps_from_index(&self) -> &Matrix4<f64> {
        &self.geometry.lps_from_index
    }

    /// Value at integer index `(i, j, k)`.
    pub fn at(&self, i: usize, j: usize, k: usize) -> f32 {
        self.voxels[self.geometry.linear(i, j, k)]
    }

    /// Smallest and largest finite voxel value (`None` for an empty or all-NaN volume).
    pub fn value_range(&self) -> Option<(f32, f32)> {
        let mut it = self.voxels.iter().copied().filter(|v| v.is_finite());
        let first = it.next()?;
        Some(it.fold((first, first), |(lo, hi), v| (lo.min(v), hi.max(v))))
    }
}

/// Limits applied before any bulk read, so a hostile header cannot exhaust memory.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct VolumeLimits {
    /// Largest number of voxels accepted (default 2²⁸ = 268 M: 1 GiB of `f32`, a
    /// 512 × 512 × 1024 CT). With it `build` stays under 2 GiB of memory
    /// (`docs/reliability.md`); a larger scan needs a larger limit (`--max-voxels`).
    pub max_voxels: u64,
}

impl Default for VolumeLimits {
    fn default() -> Self {
        VolumeLimits {
            max_voxels: 1 << 28,
        }
    }
}

impl Volume {
    /// Writes the volume as NIfTI-1 float32 (`.nii` or `.nii.gz`), sform and qform set from
    /// the RAS affine, atomically (a temporary file in the same folder, then a rename).
    pub fn write_nifti(&self, path: &std::path::Path) -> crate::error::Result<()> {
        use crate::error::{Error, IoContext};
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
        let ext = if name.ends_with(".nii.gz") {
            ".nii.gz"
        } else if name.ends_with(".nii") {
            ".nii"
        } else {
            return Err(Error::invalid(
                path,
                "NIfTI output must end in .nii or .nii.gz",
            ));
        };
        let tmp = path.with_file_name(format!(
            ".{}.partial-{}{ext}",
            &name[..name.len() - ext.len()],
            std::process::id()
        ));
        let data = crate::export::nifti_write::NiftiData::F32(&self.voxels);
        let written =
            crate::export::nifti_write::write_nifti(&tmp, &self.geometry, data, "arthrocut volume");
        if let Err(e) = written {
            let _ = std::fs::remove_file(&tmp);
            return Err(e);
        }
        std::fs::rename(&tmp, path).at(path)
    }

    /// What `inspect` and `volume` report: source, shape, spacing, affine, value range and
    /// every warning (no patient attribute).
    pub fn summary(&self) -> VolumeSummary {
        let m = self.lps_from_index();
        VolumeSummary {
            source: self
                .provenance
                .sources
                .first()
                .and_then(|p| {
                    if self.provenance.format == VolumeFormat::Dicom {
                        p.parent()
                    } else {
                        Some(p.as_path())
                    }
                })
                .map(|p| p.display().to_string())
                .unwrap_or_default(),
            format: self.provenance.format,
            modality: self.modality.clone(),
            dims: self.dims(),
            spacing_mm: self.geometry.spacing_mm(),
            lps_from_index: std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)])),
            value_range: self.value_range(),
            series_uid: self.provenance.series_uid.clone(),
            transfer_syntax: self.provenance.transfer_syntax.clone(),
            warnings: self.provenance.warnings.clone(),
            skipped: self.provenance.skipped.clone(),
        }
    }
}

/// A volume's description for reports (see [`Volume::summary`]).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct VolumeSummary {
    /// DICOM folder or NIfTI file.
    pub source: String,
    /// Source format.
    pub format: VolumeFormat,
    /// Modality.
    pub modality: Modality,
    /// Grid size.
    pub dims: [usize; 3],
    /// Voxel spacing along i, j, k, mm.
    pub spacing_mm: [f64; 3],
    /// Index → LPS (mm), row-major.
    pub lps_from_index: [[f64; 4]; 4],
    /// Smallest and largest voxel value.
    pub value_range: Option<(f32, f32)>,
    /// DICOM series UID.
    pub series_uid: Option<String>,
    /// DICOM transfer syntax(es).
    pub transfer_syntax: Option<String>,
    /// What the reader noticed.
    pub warnings: Vec<String>,
    /// Objects of the DICOM folder that were not read as slices, and why.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub skipped: Vec<SkippedSummary>,
}

impl std::fmt::Display for VolumeSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "{:?} {:?} from {}",
            self.modality, self.format, self.source
        )?;
        let s = self.spacing_mm;
        writeln!(
            f,
            "  shape {:?}, spacing {:.4} × {:.4} × {:.4} mm",
            self.dims, s[0], s[1], s[2]
        )?;
        if let Some((lo, hi)) = self.value_range {
            writeln!(f, "  values {lo} .. {hi}")?;
        }
        if let Some(uid) = &self.series_uid {
            writeln!(
                f,
                "  series {uid}, transfer syntax {}",
                self.transfer_syntax.as_deref().unwrap_or("?")
            )?;
        }
        writeln!(f, "  index → LPS (mm):")?;
        for row in &self.lps_from_index[..3] {
            writeln!(
                f,
                "    [{:>10.4} {:>10.4} {:>10.4} {:>10.4}]",
                row[0], row[1], row[2], row[3]
            )?;
        }
        for w in &self.warnings {
            writeln!(f, "  warning: {w}")?;
        }
        const LISTED: usize = 50;
        for s in self.skipped.iter().take(LISTED) {
            writeln!(
                f,
                "  skipped {}: {}{}",
                s.file,
                s.kind.label(),
                s.sop_class
                    .as_deref()
                    .map(|c| format!(" ({c})"))
                    .unwrap_or_default()
            )?;
        }
        if self.skipped.len() > LISTED {
            writeln!(
                f,
                "  … and {} more skipped (--json lists all)",
                self.skipped.len() - LISTED
            )?;
        }
        Ok(())
    }
}
