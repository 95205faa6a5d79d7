//! DICOM series → [`Volume`], as trustworthy as dcm2niix about geometry.
//!
//! 1. **Scan** a folder recursively and read headers only (parsing stops before Pixel Data).
//!    Files without the `DICM` preamble and DICOMDIRs are skipped and counted; a file that
//!    has the preamble but does not parse is an error (a corrupt slice is never dropped
//!    silently).
//! 2. **Group** by SeriesInstanceUID, then split where orientation, pixel spacing,
//!    rows/columns or image type differ. With several candidates the reader picks by rule
//!    (the wanted modality, then the most slices, then the UID) and says which, or the caller
//!    names the SeriesInstanceUID.
//! 3. **Geometry**: slices sorted by ImagePositionPatient projected on the slice normal
//!    (IOP row × column) — never by InstanceNumber. The slice step is the median of the
//!    position differences; missing slices, non-uniform spacing, duplicate positions, gantry
//!    tilt (a step not parallel to the normal) and mixed orientations are refused.
//! 4. **Pixels** are decoded in parallel (rayon) by `dicom-pixeldata` (native, deflate, RLE,
//!    JPEG baseline/lossless, JPEG 2000 via `openjp2`) with the modality LUT
//!    (RescaleSlope/Intercept, also from functional groups) applied, into `f32`.
//!
//! Enhanced multi-frame objects are read frame by frame: each frame is a slice whose
//! position, orientation and spacing come from the per-frame and shared functional groups.
//!
//! Only geometry and the series UID leave this module; no other attribute is kept.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use dicom_core::Tag;
use dicom_dictionary_std::tags;
use dicom_object::mem::InMemElement;
use dicom_object::{InMemDicomObject, OpenFileOptions};
use dicom_pixeldata::{ConvertOptions, ModalityLutOption, PixelDecoder};
use dicom_transfer_syntax_registry::TransferSyntaxIndex;
use nalgebra::{Matrix4, Vector3};
use rayon::prelude::*;
use serde::Serialize;

use super::volume::{Modality, Provenance, Volume, VolumeFormat, VolumeLimits};
use crate::error::{Error, IoContext, Result};
use crate::geom::VolumeGeometry;

/// How to choose and check a series.
#[derive(Debug, Clone, PartialEq)]
pub struct DicomSeriesReader {
    /// Read exactly this SeriesInstanceUID (e.g. from `case.toml`).
    pub series_uid: Option<String>,
    /// Prefer series of this modality when choosing by rule (e.g. `CT`).
    pub modality: Option<String>,
    /// Relative deviation of a slice step from the median above which spacing is called
    /// non-uniform (ITK warns at 1e-4; positions are DS strings, so the default is 1e-3).
    pub spacing_tolerance: f64,
    /// Accept missing slices and non-uniform spacing (the median step is used; the volume is
    /// then only approximately right, and a warning says so). Default: refuse.
    pub allow_irregular_spacing: bool,
    /// Largest tilt of the slice step against the normal, degrees, still read as untilted.
    pub max_tilt_deg: f64,
    /// Memory limits checked before any pixel is decoded.
    pub limits: VolumeLimits,
}

impl Default for DicomSeriesReader {
    fn default() -> Self {
        DicomSeriesReader {
            series_uid: None,
            modality: None,
            spacing_tolerance: 1e-3,
            allow_irregular_spacing: false,
            max_tilt_deg: 0.01,
            limits: VolumeLimits::default(),
        }
    }
}

/// One image plane found in a header: a single-frame file, or one frame of a multi-frame one.
#[derive(Debug, Clone, PartialEq)]
pub struct SliceHeader {
    /// The file.
    pub path: PathBuf,
    /// Frame index within the file (0 for single-frame objects).
    pub frame: u32,
    /// SeriesInstanceUID (0020,000E).
    pub series_uid: String,
    /// Modality (0008,0060).
    pub modality: String,
    /// Rows (0028,0010).
    pub rows: u32,
    /// Columns (0028,0011).
    pub columns: u32,
    /// PixelSpacing (0028,0030): `[row spacing, column spacing]`, mm.
    pub pixel_spacing_mm: [f64; 2],
    /// ImageOrientationPatient (0020,0037): row direction cosines, then column.
    pub orientation: [f64; 6],
    /// ImagePositionPatient (0020,0032): centre of the first voxel, LPS mm.
    pub position_mm: [f64; 3],
    /// ImageType (0008,0008), joined with `\`.
    pub image_type: String,
    /// Transfer syntax UID of the file.
    pub transfer_syntax: String,
    /// SamplesPerPixel (0028,0002).
    pub samples_per_pixel: u16,
}

impl SliceHeader {
    fn normal(&self) -> Vector3<f64> {
        let o = &self.orientation;
        Vector3::new(o[0], o[1], o[2]).cross(&Vector3::new(o[3], o[4], o[5]))
    }

    /// Key that must be equal for slices to stack into one volume.
    fn stack_key(&self) -> String {
        let r = |v: f64| format!("{:.4}", v + 0.0);
        format!(
            "{}x{} spacing {}\\{} iop {} type {}",
            self.rows,
            self.columns,
            r(self.pixel_spacing_mm[0]),
            r(self.pixel_spacing_mm[1]),
            self.orientation.map(r).join("\\"),
            self.image_type
        )
    }
}

/// A stack of slices that could form one volume.
#[derive(Debug, Clone, PartialEq)]
pub struct SeriesCandidate {
    /// SeriesInstanceUID.
    pub series_uid: String,
    /// Modality of its slices.
    pub modality: String,
    /// What distinguishes it from other stacks of the same series (size, spacing, IOP, type).
    pub stack_key: String,
    /// Its slices, in scan order (not yet sorted).
    pub slices: Vec<SliceHeader>,
}

/// What a folder scan found.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DicomScan {
    /// Stacks, sorted by series UID then key.
    pub candidates: Vec<SeriesCandidate>,
    /// Files that are not DICOM images (no `DICM` preamble, DICOMDIR, no pixel data).
    pub skipped: Vec<PathBuf>,
}

/// A one-line description of a candidate, for messages (UID, modality, slices, key).
pub fn describe(c: &SeriesCandidate) -> String {
    format!(
        "series {} ({}, {} slices, {})",
        c.series_uid,
        c.modality,
        c.slices.len(),
        c.stack_key
    )
}

/// Every file under `dir`, sorted (deterministic regardless of directory order).
fn walk(dir: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
    let mut entries: Vec<_> = std::fs::read_dir(dir)
        .at(dir)?
        .collect::<std::io::Result<_>>()
        .at(dir)?;
    entries.sort_by_key(|e| e.file_name());
    for e in entries {
        let p = e.path();
        let ft = e.file_type().at(&p)?;
        if ft.is_dir() {
            walk(&p, out)?;
        } else if ft.is_file() || (ft.is_symlink() && p.is_file()) {
            out.push(p);
        }
    }
    Ok(())
}

/// Whether `path` starts with a 128-byte preamble and `DICM`.
fn has_dicm_preamble(path: &Path) -> Result<bool> {
    use std::io::Read;
    let mut head = [0u8; 132];
    let mut f = std::fs::File::open(path).at(path)?;
    let mut n = 0;
    while n < head.len() {
        let k = f.read(&mut head[n..]).at(path)?;
        if k == 0 {
            return Ok(false);
        }
        n += k;
    }
    Ok(&head[128..132] == b"DICM")
}

fn tag_name(tag: Tag) -> String {
    format!("tag ({:04X},{:04X})", tag.group(), tag.element())
}

fn elem(obj: &InMemDicomObject, tag: Tag) -> Option<&InMemElement> {
    obj.element_opt(tag).ok().flatten()
}

fn text(obj: &InMemDicomObject, tag: Tag) -> Option<String> {
    elem(obj, tag).and_then(|e| e.to_str().ok()).map(|s| {
        s.trim_matches(|c: char| c == '\0' || c.is_whitespace())
            .to_string()
    })
}

fn floats(path: &Path, obj: &InMemDicomObject, tag: Tag, n: usize) -> Result<Option<Vec<f64>>> {
    let Some(e) = elem(obj, tag) else {
        return Ok(None);
    };
    let v = e.to_multi_float64().map_err(|err| Error::AtRecord {
        path: path.into(),
        record: tag_name(tag),
        message: format!("not a list of numbers: {err}"),
    })?;
    if v.len() != n || v.iter().any(|x| !x.is_finite()) {
        return Err(Error::AtRecord {
            path: path.into(),
            record: tag_name(tag),
            message: format!("expected {n} finite numbers, found {v:?}"),
        });
    }
    Ok(Some(v))
}

/// First item of sequence `seq` in `obj`.
fn first_item(obj: &InMemDicomObject, seq: Tag) -> Option<&InMemDicomObject> {
    elem(obj, seq)
        .and_then(|e| e.items())
        .and_then(|items| items.first())
}

/// The first item of sequence `seq` (e.g. PlanePositionSequence) in a functional group item.
fn in_group(group: Option<&InMemDicomObject>, seq: Tag) -> Option<&InMemDicomObject> {
    group.and_then(|g| first_item(g, seq))
}

/// Reads the headers of one file into its image planes (several for a multi-frame object).
fn read_header(path: &Path) -> Result<Option<Vec<SliceHeader>>> {
    if !has_dicm_preamble(path)? {
        return Ok(None);
    }
    super::dicom_lengths::check_element_lengths(path)?;
    let obj = OpenFileOptions::new()
        .read_until(tags::PIXEL_DATA)
        .open_file(path)
        .map_err(|e| Error::invalid(path, format!("not a readable DICOM file: {e}")))?;
    let meta = obj.meta();
    let sop_class = meta
        .media_storage_sop_class_uid()
        .trim_end_matches('\0')
        .to_string();
    if sop_class == "1.2.840.10008.1.3.10" {
        return Ok(None); // DICOMDIR
    }
    let transfer_syntax = meta.transfer_syntax().trim_end_matches('\0').to_string();
    let o: &InMemDicomObject = &obj;
    let Some(rows) = elem(o, tags::ROWS) else {
        return Ok(None); // not an image (e.g. a structured report, a presentation state)
    };
    let int = |e: &InMemElement, tag: Tag| -> Result<u32> {
        e.to_int::<u32>().map_err(|err| Error::AtRecord {
            path: path.into(),
            record: tag_name(tag),
            message: format!("not an unsigned integer: {err}"),
        })
    };
    let rows = int(rows, tags::ROWS)?;
    let columns = int(
        elem(o, tags::COLUMNS).ok_or_else(|| Error::AtRecord {
            path: path.into(),
            record: tag_name(tags::COLUMNS),
            message: "missing".into(),
        })?,
        tags::COLUMNS,
    )?;
    if rows == 0 || columns == 0 {
        return Err(Error::AtRecord {
            path: path.into(),
            record: tag_name(if rows == 0 { tags::ROWS } else { tags::COLUMNS }),
            message: format!("an image of {rows} rows × {columns} columns holds no pixel"),
        });
    }
    let samples_per_pixel = match elem(o, tags::SAMPLES_PER_PIXEL) {
        Some(e) => int(e, tags::SAMPLES_PER_PIXEL)? as u16,
        None => 1,
    };
    let frames = match elem(o, tags::NUMBER_OF_FRAMES) {
        Some(e) => int(e, tags::NUMBER_OF_FRAMES)?.max(1),
        None => 1,
    };
    let series_uid = text(o, tags::SERIES_INSTANCE_UID)
        .filter(|s| !s.is_empty())
        .ok_or_else(|| Error::AtRecord {
            path: path.into(),
            record: tag_name(tags::SERIES_INSTANCE_UID),
            message: "SeriesInstanceUID is missing or empty".into(),
        })?;
    let modality = text(o, tags::MODALITY).unwrap_or_default();
    let image_type = text(o, tags::IMAGE_TYPE).unwrap_or_default();

    let shared = first_item(o, tags::SHARED_FUNCTIONAL_GROUPS_SEQUENCE);
    let per_frame: Vec<&InMemDicomObject> = elem(o, tags::PER_FRAME_FUNCTIONAL_GROUPS_SEQUENCE)
        .and_then(|e| e.items())
        .map(|items| items.iter().collect())
        .unwrap_or_default();
    if frames > 1 && per_frame.len() != frames as usize {
        return Err(Error::AtRecord {
            path: path.into(),
            record: tag_name(tags::PER_FRAME_FUNCTIONAL_GROUPS_SEQUENCE),
            message: format!(
                "{frames} frames but {} per-frame functional group items: cannot place the frames",
                per_frame.len()
            ),
        });
    }
    // A value: top level, else the per-frame group, else the shared group.
    let lookup = |tag: Tag, seq: Tag, n: usize, frame: usize| -> Result<Option<Vec<f64>>> {
        if let Some(v) = floats(path, o, tag, n)? {
            return Ok(Some(v));
        }
        for group in [per_frame.get(frame).copied(), shared] {
            if let Some(item) = in_group(group, seq)
                && let Some(v) = floats(path, item, tag, n)?
            {
                return Ok(Some(v));
            }
        }
        Ok(None)
    };
    let missing = |tag: Tag, frame: usize| Error::AtRecord {
        path: path.into(),
        record: if frames > 1 {
            format!("frame {}: {}", frame + 1, tag_name(tag))
        } else {
            tag_name(tag)
        },
        message: "missing: the slice cannot be placed in patient space".into(),
    };
    let mut out = Vec::with_capacity(frames as usize);
    for f in 0..frames as usize {
        let spacing = lookup(tags::PIXEL_SPACING, tags::PIXEL_MEASURES_SEQUENCE, 2, f)?
            .ok_or_else(|| missing(tags::PIXEL_SPACING, f))?;
        let iop = lookup(
            tags::IMAGE_ORIENTATION_PATIENT,
            tags::PLANE_ORIENTATION_SEQUENCE,
            6,
            f,
        )?
        .ok_or_else(|| missing(tags::IMAGE_ORIENTATION_PATIENT, f))?;
        let ipp = lookup(
            tags::IMAGE_POSITION_PATIENT,
            tags::PLANE_POSITION_SEQUENCE,
            3,
            f,
        )?
        .ok_or_else(|| missing(tags::IMAGE_POSITION_PATIENT, f))?;
        if spacing.iter().any(|&s| s <= 0.0) {
            return Err(Error::AtRecord {
                path: path.into(),
                record: tag_name(tags::PIXEL_SPACING),
                message: format!("spacing must be positive, found {spacing:?}"),
            });
        }
        let r = Vector3::new(iop[0], iop[1], iop[2]);
        let c = Vector3::new(iop[3], iop[4], iop[5]);
        if (r.norm() - 1.0).abs() > 1e-3 || (c.norm() - 1.0).abs() > 1e-3 || r.dot(&c).abs() > 1e-3
        {
            return Err(Error::AtRecord {
                path: path.into(),
                record: tag_name(tags::IMAGE_ORIENTATION_PATIENT),
                message: format!(
                    "row and column cosines {iop:?} are not two orthogonal unit vectors"
                ),
            });
        }
        out.push(SliceHeader {
            path: path.to_path_buf(),
            frame: f as u32,
            series_uid: series_uid.clone(),
            modality: modality.clone(),
            rows,
            columns,
            pixel_spacing_mm: [spacing[0], spacing[1]],
            orientation: std::array::from_fn(|k| iop[k]),
            position_mm: [ipp[0], ipp[1], ipp[2]],
            image_type: image_type.clone(),
            transfer_syntax: transfer_syntax.clone(),
            samples_per_pixel,
        });
    }
    Ok(Some(out))
}

/// Scans `dir` recursively, reading headers only (in parallel), and groups the image planes
/// into candidate stacks.
pub fn scan_dicom_folder(dir: &Path) -> Result<DicomScan> {
    if !dir.is_dir() {
        return Err(Error::invalid(
            dir,
            "not a folder (a DICOM series is read from its folder)",
        ));
    }
    let mut files = Vec::new();
    walk(dir, &mut files)?;
    let headers: Vec<(PathBuf, Option<Vec<SliceHeader>>)> = files
        .into_par_iter()
        .map(|p| read_header(&p).map(|h| (p, h)))
        .collect::<Result<_>>()?;
    let mut groups: BTreeMap<(String, String), SeriesCandidate> = BTreeMap::new();
    let mut scan = DicomScan::default();
    for (path, h) in headers {
        let Some(planes) = h else {
            scan.skipped.push(path);
            continue;
        };
        for s in planes {
            let key = (s.series_uid.clone(), s.stack_key());
            groups
                .entry(key.clone())
                .or_insert_with(|| SeriesCandidate {
                    series_uid: key.0.clone(),
                    modality: s.modality.clone(),
                    stack_key: key.1.clone(),
                    slices: Vec::new(),
                })
                .slices
                .push(s);
        }
    }
    scan.candidates = groups.into_values().collect();
    Ok(scan)
}

/// Chooses the stack to read: the named series (which must be one stack), else by rule.
/// Returns the candidate and, when there was a choice, a sentence saying what was chosen.
fn choose<'a>(
    dir: &Path,
    scan: &'a DicomScan,
    reader: &DicomSeriesReader,
) -> Result<(&'a SeriesCandidate, Option<String>)> {
    let c = &scan.candidates;
    if c.is_empty() {
        return Err(Error::invalid(
            dir,
            format!(
                "no DICOM image found ({} files skipped as not DICOM images)",
                scan.skipped.len()
            ),
        ));
    }
    if let Some(uid) = &reader.series_uid {
        let matching: Vec<&SeriesCandidate> = c.iter().filter(|s| &s.series_uid == uid).collect();
        return match matching.as_slice() {
            [] => Err(Error::invalid(
                dir,
                format!(
                    "series {uid} not found; the folder holds: {}",
                    c.iter().map(describe).collect::<Vec<_>>().join("; ")
                ),
            )),
            [one] => Ok((one, None)),
            many => Err(mixed(dir, many)),
        };
    }
    let wanted = |s: &SeriesCandidate| reader.modality.as_deref().is_none_or(|m| s.modality == m);
    let pool: Vec<&SeriesCandidate> = if c.iter().any(wanted) {
        c.iter().filter(|s| wanted(s)).collect()
    } else {
        c.iter().collect()
    };
    let best = pool
        .iter()
        .copied()
        .max_by(|a, b| {
            a.slices
                .len()
                .cmp(&b.slices.len())
                .then_with(|| b.series_uid.cmp(&a.series_uid))
        })
        .expect("pool is not empty");
    // Two stacks of the chosen series: a series with mixed geometry, not a choice to make.
    let same_uid: Vec<&SeriesCandidate> = c
        .iter()
        .filter(|s| s.series_uid == best.series_uid)
        .collect();
    if same_uid.len() > 1 {
        return Err(mixed(dir, &same_uid));
    }
    let note = (c.len() > 1).then(|| {
        format!(
            "{} candidate stacks; read {} (rule: {}most slices); others: {}",
            c.len(),
            describe(best),
            reader
                .modality
                .as_deref()
                .map(|m| format!("modality {m}, then "))
                .unwrap_or_default(),
            c.iter()
                .filter(|s| !std::ptr::eq(*s, best))
                .map(describe)
                .collect::<Vec<_>>()
                .join("; ")
        )
    });
    Ok((best, note))
}

fn mixed(dir: &Path, stacks: &[&SeriesCandidate]) -> Error {
    Error::invalid(
        dir,
        format!(
            "series {} mixes {} geometries (orientation, spacing, size or image type differ), \
             so it is not one volume: {}",
            stacks[0].series_uid,
            stacks.len(),
            stacks
                .iter()
                .map(|s| format!("{} slices with {}", s.slices.len(), s.stack_key))
                .collect::<Vec<_>>()
                .join("; ")
        ),
    )
}

fn slice_name(s: &SliceHeader) -> String {
    if s.frame > 0 || s.path.as_os_str().is_empty() {
        format!("{} frame {}", s.path.display(), s.frame + 1)
    } else {
        s.path.display().to_string()
    }
}

/// The sorted slices and the volume geometry of one stack, with warnings; refuses what would
/// make a wrong volume.
pub fn stack_geometry(
    dir: &Path,
    stack: &SeriesCandidate,
    reader: &DicomSeriesReader,
) -> Result<(Vec<SliceHeader>, VolumeGeometry, Vec<String>)> {
    let mut warnings = Vec::new();
    let first = &stack.slices[0];
    let n = first.normal();
    let mut slices = stack.slices.clone();
    let pos = |s: &SliceHeader| Vector3::from(s.position_mm).dot(&n);
    slices.sort_by(|a, b| {
        pos(a)
            .total_cmp(&pos(b))
            .then_with(|| a.path.cmp(&b.path))
            .then(a.frame.cmp(&b.frame))
    });
    let o = &first.orientation;
    let col_dir = Vector3::new(o[0], o[1], o[2]) * first.pixel_spacing_mm[1];
    let row_dir = Vector3::new(o[3], o[4], o[5]) * first.pixel_spacing_mm[0];
    let k = slices.len();
    let step = if k == 1 {
        warnings.push("single slice: the slice step is taken as 1 mm along the normal".into());
        n
    } else {
        let d: Vec<f64> = slices.windows(2).map(|w| pos(&w[1]) - pos(&w[0])).collect();
        for (w, &dk) in slices.windows(2).zip(&d) {
            if dk.abs() < 1e-3 {
                return Err(Error::invalid(
                    dir,
                    format!(
                        "series {}: duplicate slice position {:?} in {} and {}",
                        stack.series_uid,
                        w[1].position_mm,
                        slice_name(&w[0]),
                        slice_name(&w[1])
                    ),
                ));
            }
        }
        let mut sorted = d.clone();
        sorted.sort_by(f64::total_cmp);
        let median = sorted[sorted.len() / 2];
        let mut gaps = Vec::new();
        let mut irregular = Vec::new();
        for (w, &dk) in slices.windows(2).zip(&d) {
            let rel = (dk - median).abs() / median;
            if rel > reader.spacing_tolerance {
                let ratio = dk / median;
                if ratio > 1.5 && (ratio - ratio.round()).abs() < 0.1 {
                    gaps.push(format!(
                        "{} slice(s) missing between {} and {} (step {dk:.4} mm, {ratio:.0}× the median)",
                        ratio.round() as u64 - 1,
                        slice_name(&w[0]),
                        slice_name(&w[1])
                    ));
                } else {
                    irregular.push(format!(
                        "{dk:.4} mm between {} and {}",
                        slice_name(&w[0]),
                        slice_name(&w[1])
                    ));
                }
            }
        }
        if !gaps.is_empty() || !irregular.is_empty() {
            let mut what = Vec::new();
            if !gaps.is_empty() {
                what.push(format!("missing slices: {}", gaps.join("; ")));
            }
            if !irregular.is_empty() {
                what.push(format!(
                    "non-uniform spacing (median step {median:.4} mm): {}",
                    irregular.join("; ")
                ));
            }
            let msg = format!("series {}: {}", stack.series_uid, what.join("; "));
            if reader.allow_irregular_spacing {
                warnings.push(format!("{msg} — read anyway with the median step"));
            } else {
                return Err(Error::invalid(
                    dir,
                    format!("{msg} (refused: the volume would be geometrically wrong)"),
                ));
            }
        }
        // Mean step vector from the ends; with uniform spacing this is exact.
        let span = Vector3::from(slices[k - 1].position_mm) - Vector3::from(slices[0].position_mm);
        let step = if gaps.is_empty() && irregular.is_empty() {
            span / (k - 1) as f64
        } else {
            n * median
        };
        let tilt_deg = step
            .normalize()
            .dot(&n)
            .clamp(-1.0, 1.0)
            .acos()
            .to_degrees();
        if tilt_deg > reader.max_tilt_deg {
            return Err(Error::invalid(
                dir,
                format!(
                    "series {}: the slice step is tilted {tilt_deg:.3}° from the slice normal (gantry tilt \
                     or sheared acquisition); arthrocut does not resample tilted series",
                    stack.series_uid
                ),
            ));
        }
        step
    };
    let mut m = Matrix4::identity();
    for r in 0..3 {
        m[(r, 0)] = col_dir[r];
        m[(r, 1)] = row_dir[r];
        m[(r, 2)] = step[r];
        m[(r, 3)] = slices[0].position_mm[r];
    }
    let geometry = VolumeGeometry {
        dims: [first.columns as usize, first.rows as usize, k],
        lps_from_index: m,
    };
    Ok((slices, geometry, warnings))
}

/// Reads the series in `dir` (chosen by `reader`) into a [`Volume`].
pub fn read_dicom_series(dir: &Path, reader: &DicomSeriesReader) -> Result<Volume> {
    let scan = scan_dicom_folder(dir)?;
    let (stack, note) = choose(dir, &scan, reader)?;
    let (slices, geometry, mut warnings) = stack_geometry(dir, stack, reader)?;
    warnings.extend(note);
    if !scan.skipped.is_empty() {
        warnings.push(format!(
            "{} files skipped (not DICOM images)",
            scan.skipped.len()
        ));
    }
    let first = &slices[0];
    if first.samples_per_pixel != 1 {
        return Err(Error::AtRecord {
            path: first.path.clone(),
            record: tag_name(tags::SAMPLES_PER_PIXEL),
            message: format!(
                "{} samples per pixel: only grayscale volumes are read",
                first.samples_per_pixel
            ),
        });
    }
    let voxels = geometry
        .dims
        .iter()
        .try_fold(1u64, |a, &d| a.checked_mul(d as u64));
    match voxels {
        Some(v) if v <= reader.limits.max_voxels => {}
        _ => {
            return Err(Error::invalid(
                dir,
                format!(
                    "{:?} voxels exceed the limit of {} voxels",
                    geometry.dims, reader.limits.max_voxels
                ),
            ));
        }
    }
    let plane = geometry.dims[0] * geometry.dims[1];
    // Decode each file once (a multi-frame file holds several slices), in parallel, each
    // frame straight into its slice of the volume.
    let mut voxels = vec![0f32; geometry.len()];
    let mut slots: Vec<Option<&mut [f32]>> = voxels.chunks_mut(plane).map(Some).collect();
    let mut by_file: BTreeMap<&Path, Vec<(u32, &mut [f32])>> = BTreeMap::new();
    for (k, s) in slices.iter().enumerate() {
        if let Some(slot) = slots.get_mut(k).and_then(Option::take) {
            by_file
                .entry(s.path.as_path())
                .or_default()
                .push((s.frame, slot));
        }
    }
    by_file
        .into_par_iter()
        .try_for_each(|(path, frames)| decode_frames(path, frames))?;
    let mut transfer_syntaxes: Vec<&str> =
        slices.iter().map(|s| s.transfer_syntax.as_str()).collect();
    transfer_syntaxes.sort_unstable();
    transfer_syntaxes.dedup();
    let mut sources: Vec<PathBuf> = slices.iter().map(|s| s.path.clone()).collect();
    sources.dedup();
    Ok(Volume {
        geometry,
        voxels,
        modality: Modality::from_dicom(&first.modality),
        provenance: Provenance {
            format: VolumeFormat::Dicom,
            sources,
            series_uid: Some(first.series_uid.clone()),
            transfer_syntax: Some(transfer_syntaxes.join(", ")),
            warnings,
        },
    })
}

/// Decodes `frames` of one file into modality values, each into its output slice.
fn decode_frames(path: &Path, frames: Vec<(u32, &mut [f32])>) -> Result<()> {
    super::dicom_lengths::check_element_lengths(path)?;
    let obj = OpenFileOptions::new()
        .open_file(path)
        .map_err(|e| Error::invalid(path, format!("not a readable DICOM file: {e}")))?;
    if let Some(native) = NativePixels::of(&obj) {
        for (f, out) in frames {
            native.frame(path, f, out)?;
        }
        return Ok(());
    }
    let ts = obj
        .meta()
        .transfer_syntax()
        .trim_end_matches('\0')
        .to_string();
    let ts_name = dicom_transfer_syntax_registry::TransferSyntaxRegistry
        .get(&ts)
        .map(|t| t.name().to_string())
        .unwrap_or_else(|| "unknown transfer syntax".into());
    let cannot = |e: &dyn std::fmt::Display| Error::AtRecord {
        path: path.into(),
        record: format!("transfer syntax {ts} ({ts_name})"),
        message: format!("cannot decode the pixel data: {e}"),
    };
    // dicom-pixeldata builds a 2^BitsStored lookup table and asserts 1 ≤ BitsStored ≤ 32:
    // a damaged header must be an error, not a panic or a table of gigabytes.
    let bits = |t: Tag| elem(&obj, t).and_then(|e| e.to_int::<u16>().ok());
    if let (Some(stored), Some(allocated)) = (bits(tags::BITS_STORED), bits(tags::BITS_ALLOCATED))
        && (stored == 0 || stored > allocated)
    {
        return Err(cannot(&format!(
            "Bits Stored {stored} is not in 1..=Bits Allocated ({allocated})"
        )));
    }
    let data = obj.decode_pixel_data().map_err(|e| cannot(&e))?;
    let opts = ConvertOptions::new().with_modality_lut(ModalityLutOption::Default);
    for (f, out) in frames {
        let v: Vec<f32> = data
            .to_vec_frame_with_options(f, &opts)
            .map_err(|e| cannot(&e))?;
        check_frame_len(path, f, v.len(), out.len())?;
        out.copy_from_slice(&v);
    }
    Ok(())
}

fn check_frame_len(path: &Path, frame: u32, got: usize, plane: usize) -> Result<()> {
    if got == plane {
        return Ok(());
    }
    Err(Error::AtRecord {
        path: path.into(),
        record: format!("frame {}", frame + 1),
        message: format!("decoded {got} values, expected rows × columns = {plane}"),
    })
}

/// Uncompressed little-endian transfer syntaxes (implicit and explicit VR).
const NATIVE_LITTLE_ENDIAN: [&str; 2] = ["1.2.840.10008.1.2", "1.2.840.10008.1.2.1"];

/// The common CT case read without the general decoder's copies: one uncompressed
/// little-endian 16-bit grayscale frame with a plain rescale. The values are the
/// decoder's to the bit (PS3.3 C.7.6.3.1 and C.11.1.1.2, as `dicom-pixeldata` applies them:
/// the low Bits Stored bits, sign-extended when Pixel Representation is 1, times Rescale
/// Slope plus Rescale Intercept in `f64`, then rounded to `f32`). Anything else (compressed
/// syntaxes, 8 or 32 bits, multi-frame functional groups, a Modality LUT Sequence, values the
/// fast path does not parse) goes to the general decoder.
struct NativePixels<'a> {
    /// Stored samples, as `u16` bit patterns.
    samples: NativeSamples<'a>,
    bits_stored: u32,
    signed: bool,
    slope: f64,
    intercept: f64,
}

enum NativeSamples<'a> {
    LittleEndianBytes(&'a [u8]),
    Words(&'a [u16]),
    SignedWords(&'a [i16]),
}

impl<'a> NativePixels<'a> {
    fn of(obj: &'a dicom_object::DefaultDicomObject) -> Option<NativePixels<'a>> {
        use dicom_core::PrimitiveValue as P;
        let ts = obj.meta().transfer_syntax().trim_end_matches('\0');
        if !NATIVE_LITTLE_ENDIAN.contains(&ts) {
            return None;
        }
        let o: &InMemDicomObject = obj;
        let uint = |tag: Tag| elem(o, tag).and_then(|e| e.to_int::<u32>().ok());
        let one_frame = match elem(o, tags::NUMBER_OF_FRAMES) {
            None => true,
            Some(_) => uint(tags::NUMBER_OF_FRAMES) == Some(1),
        };
        let plain = [
            tags::PER_FRAME_FUNCTIONAL_GROUPS_SEQUENCE,
            tags::SHARED_FUNCTIONAL_GROUPS_SEQUENCE,
            tags::MODALITY_LUT_SEQUENCE,
        ]
        .iter()
        .all(|&t| elem(o, t).is_none());
        let monochrome = text(o, tags::PHOTOMETRIC_INTERPRETATION)
            .is_some_and(|p| p == "MONOCHROME1" || p == "MONOCHROME2");
        let bits_stored = uint(tags::BITS_STORED)?;
        if !(one_frame
            && plain
            && monochrome
            && uint(tags::SAMPLES_PER_PIXEL) == Some(1)
            && uint(tags::BITS_ALLOCATED)? == 16
            && (1..=16).contains(&bits_stored))
        {
            return None;
        }
        let signed = match uint(tags::PIXEL_REPRESENTATION)? {
            0 => false,
            1 => true,
            _ => return None,
        };
        // Both rescale values or neither (the general decoder refuses one without the other).
        let float = |tag: Tag| elem(o, tag).map(|e| e.to_float64().ok().filter(|v| v.is_finite()));
        let (slope, intercept) = match (float(tags::RESCALE_SLOPE), float(tags::RESCALE_INTERCEPT))
        {
            (None, None) => (1.0, 0.0),
            (Some(s), Some(i)) => (s?, i?),
            _ => return None,
        };
        let samples = match elem(o, tags::PIXEL_DATA)?.value().primitive()? {
            P::U8(b) => NativeSamples::LittleEndianBytes(b),
            P::U16(w) => NativeSamples::Words(w),
            P::I16(w) => NativeSamples::SignedWords(w),
            _ => return None,
        };
        // Exactly one frame of this file's Rows × Columns (anything else, e.g. trailing bytes,
        // is the general decoder's to judge).
        let count = match samples {
            NativeSamples::LittleEndianBytes(b) => b.len() / 2 + b.len() % 2,
            NativeSamples::Words(w) => w.len(),
            NativeSamples::SignedWords(w) => w.len(),
        };
        let pixels = u64::from(uint(tags::ROWS)?) * u64::from(uint(tags::COLUMNS)?);
        if count as u64 != pixels {
            return None;
        }
        Some(NativePixels {
            samples,
            bits_stored,
            signed,
            slope,
            intercept,
        })
    }

    /// Writes frame `frame` (0 only) into `out`.
    fn frame(&self, path: &Path, frame: u32, out: &mut [f32]) -> Result<()> {
        let n = out.len();
        let have = match self.samples {
            NativeSamples::LittleEndianBytes(b) => b.len() / 2,
            NativeSamples::Words(w) => w.len(),
            NativeSamples::SignedWords(w) => w.len(),
        };
        if frame != 0 || have != n {
            return Err(Error::AtRecord {
                path: path.into(),
                record: format!("frame {}", frame + 1),
                message: format!(
                    "the pixel data holds {have} samples, expected rows × columns = {n}"
                ),
            });
        }
        let mask = ((1u32 << self.bits_stored) - 1) as u16;
        let sign = 1u32 << (self.bits_stored - 1);
        let (signed, slope, intercept) = (self.signed, self.slope, self.intercept);
        let value = move |raw: u16| -> f32 {
            let v = u32::from(raw & mask);
            let x = if signed && v >= sign {
                f64::from(v) - f64::from(sign << 1)
            } else {
                f64::from(v)
            };
            (slope * x + intercept) as f32
        };
        match self.samples {
            NativeSamples::LittleEndianBytes(b) => {
                for (o, c) in out.iter_mut().zip(b.chunks_exact(2)) {
                    *o = value(u16::from_le_bytes([c[0], c[1]]));
                }
            }
            NativeSamples::Words(w) => {
                for (o, &v) in out.iter_mut().zip(w) {
                    *o = value(v);
                }
            }
            NativeSamples::SignedWords(w) => {
                for (o, &v) in out.iter_mut().zip(w) {
                    *o = value(v as u16);
                }
            }
        }
        Ok(())
    }
}

/// A summary of a candidate stack for `inspect` (no patient data: UID, modality, counts, key).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CandidateSummary {
    /// SeriesInstanceUID.
    pub series_uid: String,
    /// Modality code.
    pub modality: String,
    /// Number of image planes.
    pub slices: usize,
    /// Size, spacing, orientation and image type.
    pub stack_key: String,
}

impl From<&SeriesCandidate> for CandidateSummary {
    fn from(c: &SeriesCandidate) -> Self {
        CandidateSummary {
            series_uid: c.series_uid.clone(),
            modality: c.modality.clone(),
            slices: c.slices.len(),
            stack_key: c.stack_key.clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use std::fs;

    use dicom_core::{DataElement, PrimitiveValue, VR};
    use dicom_object::open_file;

    use super::*;

    fn fixture() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/tiny")
    }

    /// A copy of the fixture's CT series in a temp folder, files in scan order.
    fn series_copy() -> (tempfile::TempDir, Vec<PathBuf>) {
        let tmp = tempfile::tempdir().unwrap();
        let mut files = Vec::new();
        walk(&fixture().join("imaging/ct_dicom"), &mut files).unwrap();
        let out: Vec<PathBuf> = files
            .iter()
            .map(|f| {
                let dst = tmp.path().join(f.file_name().unwrap());
                fs::copy(f, &dst).unwrap();
                dst
            })
            .collect();
        (tmp, out)
    }

    /// Files sorted by position along the normal (the order the reader must find).
    fn by_position(files: &[PathBuf]) -> Vec<PathBuf> {
        let mut h: Vec<SliceHeader> = files
            .iter()
            .map(|f| read_header(f).unwrap().unwrap().remove(0))
            .collect();
        let n = h[0].normal();
        h.sort_by(|a, b| {
            Vector3::from(a.position_mm)
                .dot(&n)
                .total_cmp(&Vector3::from(b.position_mm).dot(&n))
        });
        h.into_iter().map(|s| s.path).collect()
    }

    fn edit(path: &Path, f: impl FnOnce(&mut dicom_object::DefaultDicomObject)) {
        let mut obj = open_file(path).unwrap();
        f(&mut obj);
        obj.write_to_file(path).unwrap();
    }

    fn ds(v: &[f64]) -> PrimitiveValue {
        PrimitiveValue::from(
            v.iter()
                .map(|x| format!("{x:.6}"))
                .collect::<Vec<_>>()
                .join("\\"),
        )
    }

    fn ipp(path: &Path) -> [f64; 3] {
        read_header(path).unwrap().unwrap()[0].position_mm
    }

    fn set_ipp(path: &Path, p: [f64; 3]) {
        edit(path, |o| {
            o.put(DataElement::new(
                tags::IMAGE_POSITION_PATIENT,
                VR::DS,
                ds(&p),
            ));
        });
    }

    fn err(dir: &Path) -> String {
        let e = read_dicom_series(dir, &DicomSeriesReader::default())
            .unwrap_err()
            .to_string();
        eprintln!("{e}");
        e
    }

    #[test]
    fn reads_the_fixture_series_with_the_true_geometry_and_the_nifti_values() {
        let dir = fixture().join("imaging/ct_dicom");
        let v = read_dicom_series(&dir, &DicomSeriesReader::default()).unwrap();
        let truth = crate::synth::read_truth(&fixture()).unwrap();
        assert_eq!(v.dims(), truth.ct.dims);
        let mut worst = 0f64;
        for r in 0..4 {
            for c in 0..4 {
                worst =
                    worst.max((v.lps_from_index()[(r, c)] - truth.ct.lps_from_index[r][c]).abs());
            }
        }
        assert!(worst < 1e-4, "affine differs from truth by {worst}");
        assert_eq!(v.modality, Modality::Ct);
        assert_eq!(v.provenance.format, VolumeFormat::Dicom);
        assert_eq!(v.provenance.sources.len(), truth.ct.dims[2]);
        // Independent reader: nifti-rs on the NIfTI export of the same scan, voxel for voxel.
        use nifti::{IntoNdArray, NiftiObject};
        let nii = nifti::ReaderOptions::new()
            .read_file(fixture().join("imaging/ct.nii.gz"))
            .unwrap();
        let arr = nii.into_volume().into_ndarray::<f32>().unwrap();
        let [ni, nj, nk] = v.dims();
        let mut differ = 0usize;
        for k in 0..nk {
            for j in 0..nj {
                for i in 0..ni {
                    if arr[[i, j, k]] != v.at(i, j, k) {
                        differ += 1;
                    }
                }
            }
        }
        assert_eq!(differ, 0, "voxels differing from the NIfTI");
        let (lo, hi) = v.value_range().unwrap();
        assert!(lo >= -1024.0 && hi > 300.0, "HU range {lo}..{hi}");
    }

    #[test]
    fn order_comes_from_positions_not_names_or_instance_numbers() {
        let (tmp, files) = series_copy();
        let want = read_dicom_series(tmp.path(), &DicomSeriesReader::default()).unwrap();
        // Reverse the file names and scramble InstanceNumber.
        let sorted = by_position(&files);
        let n = sorted.len();
        for (k, f) in sorted.iter().enumerate() {
            edit(f, |o| {
                o.put(DataElement::new(
                    tags::INSTANCE_NUMBER,
                    VR::IS,
                    PrimitiveValue::from(((k * 7) % n + 1).to_string()),
                ));
            });
            fs::rename(f, tmp.path().join(format!("tmp{:03}", n - k))).unwrap();
        }
        let got = read_dicom_series(tmp.path(), &DicomSeriesReader::default()).unwrap();
        assert_eq!(got.geometry, want.geometry);
        assert!(got.voxels == want.voxels);
    }

    #[test]
    fn a_missing_slice_is_refused_or_reported() {
        let (tmp, files) = series_copy();
        let sorted = by_position(&files);
        fs::remove_file(&sorted[10]).unwrap();
        let e = err(tmp.path());
        assert!(
            e.contains("1 slice(s) missing") && e.contains("refused"),
            "{e}"
        );
        let lenient = DicomSeriesReader {
            allow_irregular_spacing: true,
            ..Default::default()
        };
        let v = read_dicom_series(tmp.path(), &lenient).unwrap();
        assert!(
            v.provenance.warnings.iter().any(|w| w.contains("missing")),
            "{:?}",
            v.provenance.warnings
        );
    }

    #[test]
    fn non_uniform_spacing_duplicates_tilt_and_mixed_orientation_are_refused() {
        // Non-uniform: one slice moved by 30 % of a step.
        let (tmp, files) = series_copy();
        let s = by_position(&files);
        let (a, b) = (ipp(&s[4]), ipp(&s[5]));
        set_ipp(&s[5], std::array::from_fn(|r| b[r] + 0.3 * (b[r] - a[r])));
        let e = err(tmp.path());
        assert!(
            e.contains("non-uniform spacing") && e.contains(&s[5].display().to_string()),
            "{e}"
        );

        // Duplicate position.
        let (tmp, files) = series_copy();
        let s = by_position(&files);
        set_ipp(&s[8], ipp(&s[7]));
        let e = err(tmp.path());
        assert!(e.contains("duplicate slice position"), "{e}");

        // Gantry tilt: each slice shifted sideways in proportion to its index.
        let (tmp, files) = series_copy();
        let s = by_position(&files);
        let iop = read_header(&s[0]).unwrap().unwrap()[0].orientation;
        for (k, f) in s.iter().enumerate() {
            let p = ipp(f);
            set_ipp(
                f,
                std::array::from_fn(|r| p[r] + 0.2 * k as f64 * iop[3 + r]),
            );
        }
        let e = err(tmp.path());
        assert!(e.contains("tilted") && e.contains("gantry"), "{e}");

        // Mixed orientation within one series.
        let (tmp, files) = series_copy();
        edit(&files[3], |o| {
            o.put(DataElement::new(
                tags::IMAGE_ORIENTATION_PATIENT,
                VR::DS,
                ds(&[0.0, 1.0, 0.0, 0.0, 0.0, -1.0]),
            ));
        });
        let e = err(tmp.path());
        assert!(e.contains("mixes 2 geometries"), "{e}");
    }

    #[test]
    fn several_series_are_chosen_by_rule_or_by_uid_and_other_files_are_skipped() {
        let (tmp, files) = series_copy();
        // A second, shorter series: the first 10 slices under another UID, in a subfolder.
        let sub = tmp.path().join("scout");
        fs::create_dir(&sub).unwrap();
        for f in by_position(&files).iter().take(10) {
            let dst = sub.join(f.file_name().unwrap());
            fs::copy(f, &dst).unwrap();
            edit(&dst, |o| {
                o.put(DataElement::new(
                    tags::SERIES_INSTANCE_UID,
                    VR::UI,
                    PrimitiveValue::from("2.25.1234"),
                ));
            });
        }
        fs::write(tmp.path().join("README.txt"), "not dicom").unwrap();
        let main_uid = read_header(&files[0]).unwrap().unwrap()[0]
            .series_uid
            .clone();
        let v = read_dicom_series(tmp.path(), &DicomSeriesReader::default()).unwrap();
        assert_eq!(v.provenance.series_uid.as_deref(), Some(main_uid.as_str()));
        assert!(
            v.provenance
                .warnings
                .iter()
                .any(|w| w.contains("2 candidate stacks") && w.contains("2.25.1234"))
        );
        assert!(
            v.provenance
                .warnings
                .iter()
                .any(|w| w.contains("1 files skipped"))
        );
        let pick = DicomSeriesReader {
            series_uid: Some("2.25.1234".into()),
            ..Default::default()
        };
        assert_eq!(read_dicom_series(tmp.path(), &pick).unwrap().dims()[2], 10);
        let none = DicomSeriesReader {
            series_uid: Some("1.2.3".into()),
            ..Default::default()
        };
        let e = read_dicom_series(tmp.path(), &none)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("series 1.2.3 not found") && e.contains("2.25.1234"),
            "{e}"
        );
    }

    /// The fast path's values and the general decoder's, of one single-frame file.
    fn both_decoders(path: &Path) -> Option<(Vec<f32>, Vec<f32>)> {
        let obj = open_file(path).unwrap();
        let native = NativePixels::of(&obj)?;
        let slow: Vec<f32> = obj
            .decode_pixel_data()
            .unwrap()
            .to_vec_frame_with_options(
                0,
                &ConvertOptions::new().with_modality_lut(ModalityLutOption::Default),
            )
            .unwrap();
        let mut fast = vec![f32::NAN; slow.len()];
        native.frame(path, 0, &mut fast).unwrap();
        Some((fast, slow))
    }

    #[test]
    fn native_fast_path_equals_the_general_decoder_to_the_bit() {
        let (_tmp, files) = series_copy();
        let f = &files[0];
        let same = |f: &Path| {
            let (fast, slow) = both_decoders(f).expect("the fast path applies");
            assert!(
                fast.iter()
                    .zip(&slow)
                    .all(|(a, b)| a.to_bits() == b.to_bits())
            );
            fast
        };
        let base = same(f);
        let put = |tag, vr, v: PrimitiveValue| {
            edit(f, |o| {
                o.put(DataElement::new(tag, vr, v));
            })
        };
        // 12 bits stored, signed, with a fractional rescale: the high bits are ignored and
        // bit 11 is the sign, as the standard and the decoder have it.
        put(tags::BITS_STORED, VR::US, PrimitiveValue::from(12u16));
        put(tags::HIGH_BIT, VR::US, PrimitiveValue::from(11u16));
        put(
            tags::PIXEL_REPRESENTATION,
            VR::US,
            PrimitiveValue::from(1u16),
        );
        put(tags::RESCALE_SLOPE, VR::DS, PrimitiveValue::from("0.37"));
        put(
            tags::RESCALE_INTERCEPT,
            VR::DS,
            PrimitiveValue::from("-1000.25"),
        );
        let signed = same(f);
        assert!(signed.iter().zip(&base).any(|(a, b)| a != b));
        put(
            tags::PIXEL_REPRESENTATION,
            VR::US,
            PrimitiveValue::from(0u16),
        );
        same(f);
        // Not the fast path's: colour, or a modality LUT sequence.
        put(
            tags::PHOTOMETRIC_INTERPRETATION,
            VR::CS,
            PrimitiveValue::from("RGB"),
        );
        assert!(both_decoders(f).is_none());
    }

    #[test]
    fn rescale_is_applied() {
        let (tmp, files) = series_copy();
        let want = read_dicom_series(tmp.path(), &DicomSeriesReader::default()).unwrap();
        let intercept = open_file(&files[0])
            .unwrap()
            .element(tags::RESCALE_INTERCEPT)
            .unwrap()
            .to_float64()
            .unwrap();
        for f in &files {
            edit(f, |o| {
                o.put(DataElement::new(
                    tags::RESCALE_SLOPE,
                    VR::DS,
                    PrimitiveValue::from("2"),
                ));
            });
        }
        let got = read_dicom_series(tmp.path(), &DicomSeriesReader::default()).unwrap();
        let worst = want
            .voxels
            .iter()
            .zip(&got.voxels)
            .map(|(&a, &b)| ((a as f64 - intercept) * 2.0 + intercept - b as f64).abs())
            .fold(0.0, f64::max);
        assert!(worst < 1e-3, "{worst}");
    }

    #[test]
    fn broken_files_and_undecodable_pixels_name_the_file() {
        // A DICM file cut in half.
        let (tmp, files) = series_copy();
        let b = fs::read(&files[2]).unwrap();
        fs::write(&files[2], &b[..400]).unwrap();
        let e = err(tmp.path());
        assert!(e.contains(&files[2].display().to_string()), "{e}");

        // Missing ImagePositionPatient.
        let (tmp, files) = series_copy();
        edit(&files[1], |o| {
            o.remove_element(tags::IMAGE_POSITION_PATIENT);
        });
        let e = err(tmp.path());
        assert!(
            e.contains("(0020,0032)") && e.contains(&files[1].display().to_string()),
            "{e}"
        );

        // Pixel data declared in a transfer syntax without a decoder here (JPEG-LS).
        let (tmp, files) = series_copy();
        edit(&files[0], |o| {
            o.meta_mut().set_transfer_syntax(
                &dicom_transfer_syntax_registry::entries::JPEG_LS_LOSSLESS_IMAGE_COMPRESSION,
            );
        });
        let e = err(tmp.path());
        assert!(
            e.contains("1.2.840.10008.1.2.4.80") && e.contains(&files[0].display().to_string()),
            "{e}"
        );

        // Empty folder.
        let tmp = tempfile::tempdir().unwrap();
        assert!(err(tmp.path()).contains("no DICOM image found"));
    }

    #[test]
    fn an_enhanced_multiframe_object_reads_like_the_single_frame_series() {
        use dicom_core::value::DataSetSequence;
        let (tmp, files) = series_copy();
        let want = read_dicom_series(tmp.path(), &DicomSeriesReader::default()).unwrap();
        let sorted = by_position(&files);
        let seq = |tag: Tag, items: Vec<InMemDicomObject>| {
            DataElement::new(tag, VR::SQ, DataSetSequence::from(items))
        };
        let item =
            |elems: Vec<DataElement<InMemDicomObject>>| InMemDicomObject::from_element_iter(elems);
        let get = |o: &InMemDicomObject, tag: Tag| o.element(tag).unwrap().clone();
        // Frames stored in reverse order: the reader must place them by their positions.
        let mut pixels = Vec::new();
        let mut per_frame = Vec::new();
        for f in sorted.iter().rev() {
            let o = open_file(f).unwrap();
            pixels.extend_from_slice(&o.element(tags::PIXEL_DATA).unwrap().to_bytes().unwrap());
            per_frame.push(item(vec![seq(
                tags::PLANE_POSITION_SEQUENCE,
                vec![item(vec![get(&o, tags::IMAGE_POSITION_PATIENT)])],
            )]));
        }
        let mut mf = open_file(&sorted[0]).unwrap();
        let shared = item(vec![
            seq(
                tags::PIXEL_MEASURES_SEQUENCE,
                vec![item(vec![
                    get(&mf, tags::PIXEL_SPACING),
                    get(&mf, tags::SLICE_THICKNESS),
                ])],
            ),
            seq(
                tags::PLANE_ORIENTATION_SEQUENCE,
                vec![item(vec![get(&mf, tags::IMAGE_ORIENTATION_PATIENT)])],
            ),
            seq(
                tags::PIXEL_VALUE_TRANSFORMATION_SEQUENCE,
                vec![item(vec![
                    get(&mf, tags::RESCALE_INTERCEPT),
                    get(&mf, tags::RESCALE_SLOPE),
                    get(&mf, tags::RESCALE_TYPE),
                ])],
            ),
        ]);
        for tag in [
            tags::IMAGE_POSITION_PATIENT,
            tags::IMAGE_ORIENTATION_PATIENT,
            tags::PIXEL_SPACING,
            tags::RESCALE_INTERCEPT,
            tags::RESCALE_SLOPE,
            tags::RESCALE_TYPE,
        ] {
            mf.remove_element(tag);
        }
        mf.put(DataElement::new(
            tags::NUMBER_OF_FRAMES,
            VR::IS,
            PrimitiveValue::from(sorted.len().to_string()),
        ));
        mf.put(seq(tags::SHARED_FUNCTIONAL_GROUPS_SEQUENCE, vec![shared]));
        mf.put(seq(tags::PER_FRAME_FUNCTIONAL_GROUPS_SEQUENCE, per_frame));
        mf.put(DataElement::new(
            tags::PIXEL_DATA,
            VR::OW,
            PrimitiveValue::from(pixels),
        ));
        let dir = tempfile::tempdir().unwrap();
        mf.write_to_file(dir.path().join("enhanced.dcm")).unwrap();
        drop(tmp);

        let got = read_dicom_series(dir.path(), &DicomSeriesReader::default()).unwrap();
        assert_eq!(got.provenance.sources.len(), 1);
        assert_eq!(got.geometry.dims, want.geometry.dims);
        let d = (got.lps_from_index() - want.lps_from_index()).abs().max();
        assert!(d < 1e-9, "affine differs by {d}");
        let differing = got
            .voxels
            .iter()
            .zip(&want.voxels)
            .filter(|(a, b)| a != b)
            .count();
        assert_eq!(
            differing, 0,
            "voxels (rescale from the shared functional group)"
        );
    }
}
