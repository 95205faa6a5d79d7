//! DICOM series → [`Volume`], as trustworthy as dcm2niix about geometry.
//!
//! 1. **Scan** a folder recursively and read headers only (parsing stops before Pixel Data).
//!    Files without the `DICM` preamble and DICOMDIRs are skipped and counted; a file that
//!    has the preamble but does not parse is an error (a corrupt slice is never dropped
//!    silently).
//!    Objects that are no slice of a volume are **classified and skipped**, counted and
//!    listed ([`SkipKind`]): no image (SR, presentation state), a storage class that is not
//!    cross-sectional (secondary capture such as a dose or exam summary), a localizer, a
//!    Siemens MOSAIC (refused by name if its series is asked for), and CT/MR/PET images that
//!    cannot be placed (refused if their series is the one read).
//! 2. **Group** by SeriesInstanceUID, then split where orientation, pixel spacing,
//!    rows/columns or image type differ, and into separate volumes where an enhanced frame's
//!    frame type, its dimension index values (all but the in-stack position) or the echo
//!    differ. With several candidates the reader picks by rule (the wanted modality, ORIGINAL
//!    before DERIVED, magnitude before phase/real/imaginary/maps, then the most slices) and
//!    says which; a **tie is refused** with the candidates listed, and the caller names the
//!    SeriesInstanceUID (and stack).
//! 3. **Geometry**: slices sorted by ImagePositionPatient projected on the slice normal
//!    (IOP row × column) — never by InstanceNumber. The slice step is the median of the
//!    position differences; missing slices, non-uniform spacing, duplicate positions, gantry
//!    tilt (a step not parallel to the normal) and mixed orientations are refused.
//! 4. **Pixels** are decoded in parallel (rayon) by `dicom-pixeldata` (native, deflate, RLE,
//!    JPEG baseline/lossless, JPEG 2000 via `openjp2`, JPEG-LS via CharLS with the `jpeg-ls`
//!    feature) with the modality LUT (RescaleSlope/Intercept, also per frame from functional
//!    groups) applied, into `f32`.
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

use super::volume::{Modality, Provenance, SkippedSummary, Volume, VolumeFormat, VolumeLimits};
use crate::error::{Error, IoContext, Result};
use crate::geom::VolumeGeometry;

/// How to choose and check a series.
#[derive(Debug, Clone, PartialEq)]
pub struct DicomSeriesReader {
    /// Read exactly this SeriesInstanceUID (e.g. from `case.toml`).
    pub series_uid: Option<String>,
    /// Of the chosen series' stacks (an enhanced object split by frame type or dimension
    /// index, or echoes), read this one: its 1-based number as [`describe`] lists it.
    pub stack: Option<usize>,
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
            stack: None,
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
    /// For a slice of a Siemens MOSAIC: which tile of the frame it is.
    pub tile: Option<MosaicTile>,
    /// SeriesInstanceUID (0020,000E).
    pub series_uid: String,
    /// SeriesNumber (0020,0011), when present (for messages: it tells series apart on a
    /// console without any free text).
    pub series_number: Option<i64>,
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
    /// What separates this plane's volume from other volumes of the same series at the same
    /// positions: the frame type and complex component of an enhanced frame, its dimension
    /// index values other than the in-stack position, or the echo number. Empty when nothing
    /// does.
    pub split: String,
    /// Whether the plane is a magnitude image (not phase, real, imaginary or a field map).
    pub magnitude: bool,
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
    /// SeriesNumber, when the slices carry one.
    pub series_number: Option<i64>,
    /// Modality of its slices.
    pub modality: String,
    /// What distinguishes it from other stacks of the same series (size, spacing, IOP, type).
    pub stack_key: String,
    /// What splits it from other volumes of its series (frame type, dimension index, echo;
    /// see [`SliceHeader::split`]).
    pub split: String,
    /// Its number among its series' stacks, from 1 (stacks sorted by key).
    pub stack: usize,
    /// How many stacks its series has.
    pub stacks_in_series: usize,
    /// Its slices, in scan order (not yet sorted).
    pub slices: Vec<SliceHeader>,
}

impl SeriesCandidate {
    /// ImageType value 1 is `ORIGINAL` (not `DERIVED`).
    fn original(&self) -> bool {
        let t = &self.slices[0].image_type;
        !t.starts_with("DERIVED")
    }

    fn magnitude(&self) -> bool {
        self.slices.iter().all(|s| s.magnitude)
    }
}

/// Why an object of a DICOM folder is not a slice of any volume.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SkipKind {
    /// No 128-byte preamble and `DICM` (a README, a thumbnail, a non-DICOM export).
    NotDicom,
    /// A DICOMDIR (a media index, no pixels).
    Dicomdir,
    /// A DICOM object without an image (a structured report, a presentation state, a raw
    /// data or a waveform object).
    NoImage,
    /// An image of a storage class that is not cross-sectional (secondary capture, screen
    /// save, ultrasound, X-ray, a vendor-private class): no volume geometry.
    NotCrossSectional,
    /// A CT localizer, scout or topogram (ImageType `LOCALIZER`).
    Localizer,
    /// A Siemens MOSAIC: the slices of a volume tiled in one frame (ImageType `MOSAIC`).
    Mosaic,
    /// A CT, MR or PET image that cannot be placed in patient space (missing or unreadable
    /// position, orientation or spacing). Refused if its series is the one read.
    NoGeometry,
}

impl SkipKind {
    /// A short label for notes and `inspect`.
    pub fn label(self) -> &'static str {
        match self {
            SkipKind::NotDicom => "not DICOM",
            SkipKind::Dicomdir => "DICOMDIR",
            SkipKind::NoImage => "no image (report, presentation state, raw data)",
            SkipKind::NotCrossSectional => {
                "not a CT, MR or PET image (secondary capture, ultrasound, X-ray, segmentation, …)"
            }
            SkipKind::Localizer => "localizer",
            SkipKind::Mosaic => "Siemens MOSAIC",
            SkipKind::NoGeometry => "no patient geometry",
        }
    }
}

/// An object of the folder that is no slice of a volume, and why.
#[derive(Debug, Clone, PartialEq)]
pub struct SkippedObject {
    /// The file.
    pub path: PathBuf,
    /// Why it is skipped.
    pub kind: SkipKind,
    /// Its SOP Class UID, when it is DICOM.
    pub sop_class: Option<String>,
    /// Its SeriesInstanceUID, when it has one.
    pub series_uid: Option<String>,
    /// For [`SkipKind::NoGeometry`]: the record and what is wrong, raised if the series is
    /// read.
    pub problem: Option<(String, String)>,
}

/// What a folder scan found.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DicomScan {
    /// Stacks, sorted by series UID then key.
    pub candidates: Vec<SeriesCandidate>,
    /// Objects that are no slice of a volume, with the reason.
    pub skipped: Vec<SkippedObject>,
}

impl DicomScan {
    /// The skipped objects counted by kind, e.g. `2 not a CT, MR or PET image (…), 1 no
    /// image (…)`; `None` when nothing was skipped.
    pub fn skipped_note(&self) -> Option<String> {
        if self.skipped.is_empty() {
            return None;
        }
        let mut counts: BTreeMap<SkipKind, usize> = BTreeMap::new();
        for s in &self.skipped {
            *counts.entry(s.kind).or_default() += 1;
        }
        // The storage classes of the images skipped by class, named (up to five).
        let mut classes: Vec<String> = self
            .skipped
            .iter()
            .filter(|s| s.kind == SkipKind::NotCrossSectional)
            .filter_map(|s| s.sop_class.as_deref().map(sop_class_name))
            .collect();
        classes.sort();
        classes.dedup();
        let named = match classes.len() {
            0 => String::new(),
            n if n <= 5 => format!(" [{}]", classes.join(", ")),
            n => format!(" [{}, and {} more classes]", classes[..5].join(", "), n - 5),
        };
        let n = self.skipped.len();
        Some(format!(
            "{n} {} skipped as no volume slice: {}{named}",
            if n == 1 { "file" } else { "files" },
            counts
                .iter()
                .map(|(k, n)| format!("{n} {}", k.label()))
                .collect::<Vec<_>>()
                .join(", ")
        ))
    }
}

/// The standard name of a SOP Class UID (`Secondary Capture Image Storage`), else the UID.
pub fn sop_class_name(uid: &str) -> String {
    use dicom_core::dictionary::UidDictionary;
    dicom_dictionary_std::StandardSopClassDictionary
        .by_uid(uid)
        .map(|e| e.name.to_string())
        .unwrap_or_else(|| format!("SOP class {uid}"))
}

/// Storage classes whose images are slices of a volume with patient geometry: CT, MR and PET,
/// single-frame, enhanced and legacy-converted.
const CROSS_SECTIONAL_SOP_CLASSES: [&str; 10] = [
    "1.2.840.10008.5.1.4.1.1.2",     // CT Image Storage
    "1.2.840.10008.5.1.4.1.1.2.1",   // Enhanced CT Image Storage
    "1.2.840.10008.5.1.4.1.1.2.2",   // Legacy Converted Enhanced CT Image Storage
    "1.2.840.10008.5.1.4.1.1.4",     // MR Image Storage
    "1.2.840.10008.5.1.4.1.1.4.1",   // Enhanced MR Image Storage
    "1.2.840.10008.5.1.4.1.1.4.3",   // Enhanced MR Color Image Storage
    "1.2.840.10008.5.1.4.1.1.4.4",   // Legacy Converted Enhanced MR Image Storage
    "1.2.840.10008.5.1.4.1.1.128",   // Positron Emission Tomography Image Storage
    "1.2.840.10008.5.1.4.1.1.130",   // Enhanced PET Image Storage
    "1.2.840.10008.5.1.4.1.1.128.1", // Legacy Converted Enhanced PET Image Storage
];

/// A one-line description of a candidate, for messages (UID, number, stack, modality,
/// slices, key). No free-text attribute is used (descriptions may hold patient data).
pub fn describe(c: &SeriesCandidate) -> String {
    let number = c
        .series_number
        .map(|n| format!(" (series number {n})"))
        .unwrap_or_default();
    let stack = if c.stacks_in_series > 1 {
        format!(" stack {} of {}", c.stack, c.stacks_in_series)
    } else {
        String::new()
    };
    let split = if c.split.is_empty() {
        String::new()
    } else {
        format!(", {}", c.split)
    };
    format!(
        "series {}{number}{stack} ({}, {} slices, {}{split})",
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

/// Reads top-level elements stored with VR UN (explicit-VR files from tools that did not know
/// the tag) as their dictionary VR: text VRs from their bytes, binary numbers little-endian.
/// Without it a UN PixelSpacing reads as the ASCII codes of its digits.
fn reinterpret_un(obj: &mut InMemDicomObject, transfer_syntax: &str) {
    use dicom_core::dictionary::{DataDictionary, DataDictionaryEntry, VirtualVr};
    use dicom_core::header::Header;
    use dicom_core::{DataElement, PrimitiveValue, VR};
    if transfer_syntax == "1.2.840.10008.1.2.2" {
        return; // explicit big endian: binary UN values would need swapping; left as they are
    }
    let un: Vec<Tag> = obj
        .iter()
        .filter(|e| e.vr() == VR::UN)
        .map(|e| e.tag())
        .collect();
    for tag in un {
        let Some(vr) = dicom_dictionary_std::StandardDataDictionary
            .by_tag(tag)
            .and_then(|entry| match entry.vr() {
                VirtualVr::Exact(vr) => Some(vr),
                VirtualVr::Xs => Some(VR::US),
                _ => None,
            })
        else {
            continue;
        };
        let Some(bytes) = elem(obj, tag)
            .and_then(|e| e.to_bytes().ok())
            .map(|b| b.into_owned())
        else {
            continue;
        };
        let numbers = |size: usize| bytes.len() % size == 0;
        let value = match vr {
            VR::AE
            | VR::AS
            | VR::CS
            | VR::DA
            | VR::DS
            | VR::DT
            | VR::IS
            | VR::LO
            | VR::PN
            | VR::SH
            | VR::TM
            | VR::UC
            | VR::UI => {
                let t = String::from_utf8_lossy(&bytes);
                let t = t.trim_end_matches(['\0', ' ']);
                PrimitiveValue::Strs(t.split('\\').map(|v| v.trim().to_string()).collect())
            }
            VR::LT | VR::ST | VR::UT | VR::UR => PrimitiveValue::from(
                String::from_utf8_lossy(&bytes)
                    .trim_end_matches(['\0', ' '])
                    .to_string(),
            ),
            VR::US if numbers(2) => PrimitiveValue::U16(
                bytes
                    .chunks_exact(2)
                    .map(|c| u16::from_le_bytes([c[0], c[1]]))
                    .collect(),
            ),
            VR::SS if numbers(2) => PrimitiveValue::I16(
                bytes
                    .chunks_exact(2)
                    .map(|c| i16::from_le_bytes([c[0], c[1]]))
                    .collect(),
            ),
            VR::UL if numbers(4) => PrimitiveValue::U32(
                bytes
                    .chunks_exact(4)
                    .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect(),
            ),
            VR::SL if numbers(4) => PrimitiveValue::I32(
                bytes
                    .chunks_exact(4)
                    .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect(),
            ),
            VR::FL if numbers(4) => PrimitiveValue::F32(
                bytes
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect(),
            ),
            VR::FD if numbers(8) => PrimitiveValue::F64(
                bytes
                    .chunks_exact(8)
                    .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
                    .collect(),
            ),
            _ => continue,
        };
        obj.put(DataElement::new(tag, vr, value));
    }
}

/// One slice of a Siemens MOSAIC frame: tile `index` (row-major, `per_row` tiles a row) of a
/// `frame_rows` × `frame_columns` frame; the slice's own Rows × Columns are the tile's.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MosaicTile {
    /// Tile number = slice number in acquisition order, from 0.
    pub index: u32,
    /// Tiles per mosaic row (and column): ⌈√NumberOfImagesInMosaic⌉.
    pub per_row: u32,
    /// Rows of the whole frame.
    pub frame_rows: u32,
    /// Columns of the whole frame.
    pub frame_columns: u32,
}

/// Values of the Siemens CSA image header (0029,xx10 under the `SIEMENS CSA HEADER` creator,
/// format `SV10`): the item strings of tag `name`, or `None` (no header, another format, or
/// no such tag). Bounds are checked at every step: a damaged header reads as absent.
fn csa_values(obj: &InMemDicomObject, name: &str) -> Option<Vec<String>> {
    let block = (0x10u16..=0xFF)
        .find(|&b| text(obj, Tag(0x0029, b)).is_some_and(|c| c == "SIEMENS CSA HEADER"))?;
    let bytes = elem(obj, Tag(0x0029, (block << 8) | 0x10))?
        .to_bytes()
        .ok()?;
    let b: &[u8] = &bytes;
    let u32_at =
        |p: usize| -> Option<u32> { Some(u32::from_le_bytes(b.get(p..p + 4)?.try_into().ok()?)) };
    if b.get(..4)? != b"SV10" {
        return None;
    }
    let tags_n = u32_at(8)? as usize;
    let mut pos = 16usize;
    for _ in 0..tags_n.min(1024) {
        let raw_name = b.get(pos..pos + 64)?;
        let tag_name = String::from_utf8_lossy(raw_name.split(|&c| c == 0).next()?).into_owned();
        let items = u32_at(pos + 76)? as usize;
        pos += 84;
        let mut values = Vec::new();
        for _ in 0..items.min(4096) {
            let len = u32_at(pos + 4)? as usize;
            pos += 16;
            let v = b.get(pos..pos.checked_add(len)?)?;
            values.push(
                String::from_utf8_lossy(v.split(|&c| c == 0).next().unwrap_or_default())
                    .trim()
                    .to_string(),
            );
            pos = pos.checked_add((len + 3) & !3)?;
        }
        if tag_name == name {
            return Some(values.into_iter().filter(|v| !v.is_empty()).collect());
        }
    }
    None
}

/// How a Siemens MOSAIC frame unpacks: the number of slices (the private `SIEMENS MR HEADER`
/// NumberOfImagesInMosaic, else the CSA header's) and the direction of increasing slice
/// number (the CSA SliceNormalVector, else row × column cosines).
fn mosaic_layout(obj: &InMemDicomObject) -> Option<(u32, Option<[f64; 3]>)> {
    let private = (0x10u16..=0xFF)
        .find(|&b| text(obj, Tag(0x0019, b)).is_some_and(|c| c == "SIEMENS MR HEADER"))
        .and_then(|b| elem(obj, Tag(0x0019, (b << 8) | 0x0A)))
        .and_then(|e| e.to_int::<u32>().ok());
    let n = private.or_else(|| {
        csa_values(obj, "NumberOfImagesInMosaic")?
            .first()?
            .parse::<f64>()
            .ok()
            .filter(|v| v.fract() == 0.0 && *v >= 1.0)
            .map(|v| v as u32)
    })?;
    let normal = csa_values(obj, "SliceNormalVector").and_then(|v| {
        let x: Vec<f64> = v.iter().filter_map(|s| s.parse().ok()).collect();
        (x.len() == 3 && x.iter().all(|c| c.is_finite())).then(|| [x[0], x[1], x[2]])
    });
    Some((n, normal))
}

/// What one file holds.
#[derive(Debug)]
enum Object {
    /// Image planes that may be slices of a volume.
    Planes(Vec<SliceHeader>),
    /// No slice of any volume.
    Skipped(SkippedObject),
}

/// ImageType or FrameType values naming a non-magnitude image.
fn names_non_magnitude(values: &str) -> bool {
    values.split('\\').any(|v| {
        matches!(
            v.trim(),
            "P" | "PHASE" | "R" | "REAL" | "I" | "IMAGINARY" | "FIELD_MAP" | "B0 MAP" | "B0MAP"
        )
    })
}

/// Reads the headers of one file into its image planes (several for a multi-frame object), or
/// says why it holds none.
fn read_header(path: &Path) -> Result<Object> {
    let skip = |kind, sop_class: Option<String>, series_uid: Option<String>| {
        Ok(Object::Skipped(SkippedObject {
            path: path.to_path_buf(),
            kind,
            sop_class,
            series_uid,
            problem: None,
        }))
    };
    if !has_dicm_preamble(path)? {
        return skip(SkipKind::NotDicom, None, None);
    }
    super::dicom_lengths::check_element_lengths(path)?;
    let mut obj = OpenFileOptions::new()
        .read_until(tags::PIXEL_DATA)
        .open_file(path)
        .map_err(|e| Error::invalid(path, format!("not a readable DICOM file: {e}")))?;
    let ts = obj
        .meta()
        .transfer_syntax()
        .trim_end_matches('\0')
        .to_string();
    reinterpret_un(&mut obj, &ts);
    let meta = obj.meta();
    let o: &InMemDicomObject = &obj;
    let sop_class = text(o, tags::SOP_CLASS_UID)
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| {
            meta.media_storage_sop_class_uid()
                .trim_end_matches('\0')
                .to_string()
        });
    if sop_class == "1.2.840.10008.1.3.10" {
        return skip(SkipKind::Dicomdir, Some(sop_class), None);
    }
    let transfer_syntax = meta.transfer_syntax().trim_end_matches('\0').to_string();
    let series = text(o, tags::SERIES_INSTANCE_UID).filter(|s| !s.is_empty());
    let Some(rows) = elem(o, tags::ROWS) else {
        return skip(SkipKind::NoImage, Some(sop_class), series);
    };
    if !CROSS_SECTIONAL_SOP_CLASSES.contains(&sop_class.as_str()) {
        return skip(SkipKind::NotCrossSectional, Some(sop_class), series);
    }
    let image_type = text(o, tags::IMAGE_TYPE).unwrap_or_default();
    let type_values: Vec<&str> = image_type.split('\\').map(str::trim).collect();
    if type_values.contains(&"LOCALIZER") {
        return skip(SkipKind::Localizer, Some(sop_class), series);
    }
    let mosaic = type_values.contains(&"MOSAIC");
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
    let series_uid = series.ok_or_else(|| Error::AtRecord {
        path: path.into(),
        record: tag_name(tags::SERIES_INSTANCE_UID),
        message: "SeriesInstanceUID is missing or empty".into(),
    })?;
    let modality = text(o, tags::MODALITY).unwrap_or_default();
    let series_number = elem(o, tags::SERIES_NUMBER).and_then(|e| e.to_int::<i64>().ok());
    let echo = elem(o, tags::ECHO_NUMBERS).and_then(|e| e.to_int::<i64>().ok());

    let shared = first_item(o, tags::SHARED_FUNCTIONAL_GROUPS_SEQUENCE);
    let per_frame: Vec<&InMemDicomObject> = elem(o, tags::PER_FRAME_FUNCTIONAL_GROUPS_SEQUENCE)
        .and_then(|e| e.items())
        .map(|items| items.iter().collect())
        .unwrap_or_default();
    if frames > 1 && per_frame.len() != frames as usize {
        // Frames without their own positions: refused if the series is read, else skipped.
        return Ok(Object::Skipped(SkippedObject {
            path: path.to_path_buf(),
            kind: SkipKind::NoGeometry,
            sop_class: Some(sop_class),
            series_uid: Some(series_uid),
            problem: Some((
                tag_name(tags::PER_FRAME_FUNCTIONAL_GROUPS_SEQUENCE),
                format!(
                    "{frames} frames but {} per-frame functional group items: cannot place \
                     the frames",
                    per_frame.len()
                ),
            )),
        }));
    }
    // Which dimension index values leave the volume (all but the in-stack position).
    let dimension_pointers: Vec<Option<Tag>> = elem(o, tags::DIMENSION_INDEX_SEQUENCE)
        .and_then(|e| e.items())
        .map(|items| {
            items
                .iter()
                .map(|i| {
                    elem(i, tags::DIMENSION_INDEX_POINTER).and_then(|e| e.value().to_tag().ok())
                })
                .collect()
        })
        .unwrap_or_default();
    let in_stack = |k: usize| {
        matches!(
            dimension_pointers.get(k).copied().flatten(),
            Some(t) if t == tags::IN_STACK_POSITION_NUMBER || t == tags::IMAGE_POSITION_PATIENT
        )
    };
    let frame_type_seqs = [
        tags::MR_IMAGE_FRAME_TYPE_SEQUENCE,
        tags::CT_IMAGE_FRAME_TYPE_SEQUENCE,
        tags::PET_FRAME_TYPE_SEQUENCE,
    ];
    // What splits frame `f` from other volumes of the series, and whether it is a magnitude.
    let split_of = |f: usize| -> (String, bool) {
        let mut parts = Vec::new();
        let mut magnitude = !names_non_magnitude(&image_type);
        let group = per_frame.get(f).copied();
        let frame_type = [group, shared]
            .into_iter()
            .find_map(|g| frame_type_seqs.iter().find_map(|&seq| in_group(g, seq)));
        if let Some(ft) = frame_type {
            let t = text(ft, tags::FRAME_TYPE).unwrap_or_default();
            let c = text(ft, tags::COMPLEX_IMAGE_COMPONENT).unwrap_or_default();
            magnitude =
                !names_non_magnitude(&t) && !matches!(c.as_str(), "PHASE" | "REAL" | "IMAGINARY");
            parts.push(format!(
                "frame type {t}{}",
                if c.is_empty() {
                    String::new()
                } else {
                    format!(" {c}")
                }
            ));
        }
        if let Some(values) = in_group(group, tags::FRAME_CONTENT_SEQUENCE)
            .and_then(|fc| elem(fc, tags::DIMENSION_INDEX_VALUES))
            .and_then(|e| e.to_multi_int::<i64>().ok())
        {
            let kept: Vec<String> = values
                .iter()
                .enumerate()
                .filter(|&(k, _)| !in_stack(k))
                .map(|(_, v)| v.to_string())
                .collect();
            if !kept.is_empty() && kept.len() < values.len() {
                parts.push(format!("dimension index {}", kept.join("\\")));
            }
        }
        if per_frame.is_empty()
            && let Some(e) = echo
        {
            parts.push(format!("echo {e}"));
        }
        (parts.join(", "), magnitude)
    };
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
    let geometry = |f: usize| -> Result<([f64; 2], [f64; 6], [f64; 3])> {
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
        Ok((
            [spacing[0], spacing[1]],
            std::array::from_fn(|k| iop[k]),
            [ipp[0], ipp[1], ipp[2]],
        ))
    };
    let mut out = Vec::with_capacity(frames as usize);
    for f in 0..frames as usize {
        let (pixel_spacing_mm, orientation, position_mm) = match geometry(f) {
            Ok(g) => g,
            // A slice that cannot be placed: refused if its series is read, else skipped.
            Err(Error::AtRecord {
                record, message, ..
            }) => {
                return Ok(Object::Skipped(SkippedObject {
                    path: path.to_path_buf(),
                    kind: SkipKind::NoGeometry,
                    sop_class: Some(sop_class),
                    series_uid: Some(series_uid),
                    problem: Some((record, message)),
                }));
            }
            Err(e) => return Err(e),
        };
        let (split, magnitude) = split_of(f);
        if mosaic {
            return mosaic_slices(
                path,
                o,
                MosaicFrame {
                    rows,
                    columns,
                    pixel_spacing_mm,
                    orientation,
                    position_mm,
                },
                SliceHeader {
                    path: path.to_path_buf(),
                    frame: 0,
                    tile: None,
                    series_uid,
                    series_number,
                    modality,
                    rows,
                    columns,
                    pixel_spacing_mm,
                    orientation,
                    position_mm,
                    image_type,
                    split,
                    magnitude,
                    transfer_syntax,
                    samples_per_pixel,
                },
                sop_class,
            );
        }
        out.push(SliceHeader {
            path: path.to_path_buf(),
            frame: f as u32,
            tile: None,
            series_uid: series_uid.clone(),
            series_number,
            modality: modality.clone(),
            rows,
            columns,
            pixel_spacing_mm,
            orientation,
            position_mm,
            image_type: image_type.clone(),
            split,
            magnitude,
            transfer_syntax: transfer_syntax.clone(),
            samples_per_pixel,
        });
    }
    Ok(Object::Planes(out))
}

/// The geometry of a whole MOSAIC frame as its header gives it.
struct MosaicFrame {
    rows: u32,
    columns: u32,
    pixel_spacing_mm: [f64; 2],
    orientation: [f64; 6],
    position_mm: [f64; 3],
}

/// Unpacks a Siemens MOSAIC frame into its slices (as nibabel's and dcm2niix's readers do):
/// ⌈√n⌉ tiles a row; ImagePositionPatient is the corner of the whole frame, so the first
/// slice's corner moves by half the frame less one tile along rows and columns; slice k lies
/// k · SpacingBetweenSlices (else SliceThickness) along the CSA SliceNormalVector (else
/// row × column). Each file is its own volume (one time point): its InstanceNumber splits it.
/// Without the slice count the file is skipped as [`SkipKind::Mosaic`], and refused by name
/// if asked for.
fn mosaic_slices(
    path: &Path,
    o: &InMemDicomObject,
    frame: MosaicFrame,
    template: SliceHeader,
    sop_class: String,
) -> Result<Object> {
    let skip = || {
        Ok(Object::Skipped(SkippedObject {
            path: path.to_path_buf(),
            kind: SkipKind::Mosaic,
            sop_class: Some(sop_class.clone()),
            series_uid: Some(template.series_uid.clone()),
            problem: None,
        }))
    };
    let Some((n, csa_normal)) = mosaic_layout(o) else {
        return skip();
    };
    let per_row = (f64::from(n).sqrt().ceil()) as u32;
    if n == 0
        || per_row == 0
        || !frame.rows.is_multiple_of(per_row)
        || !frame.columns.is_multiple_of(per_row)
    {
        return skip();
    }
    let (tile_rows, tile_columns) = (frame.rows / per_row, frame.columns / per_row);
    let spacing = [tags::SPACING_BETWEEN_SLICES, tags::SLICE_THICKNESS]
        .iter()
        .find_map(|&t| {
            elem(o, t)
                .and_then(|e| e.to_float64().ok())
                .filter(|v| v.is_finite() && *v > 0.0)
        });
    let Some(spacing) = spacing else {
        return Err(Error::AtRecord {
            path: path.into(),
            record: tag_name(tags::SPACING_BETWEEN_SLICES),
            message: "a MOSAIC needs SpacingBetweenSlices or SliceThickness to place its slices"
                .into(),
        });
    };
    let iop = frame.orientation;
    let row_dir = Vector3::new(iop[0], iop[1], iop[2]);
    let col_dir = Vector3::new(iop[3], iop[4], iop[5]);
    let normal = match csa_normal {
        Some(v) => {
            let v = Vector3::from(v);
            if (v.norm() - 1.0).abs() > 1e-3 {
                return skip();
            }
            v
        }
        None => row_dir.cross(&col_dir),
    };
    let corner = Vector3::from(frame.position_mm)
        + row_dir * (frame.pixel_spacing_mm[1] * f64::from(frame.columns - tile_columns) / 2.0)
        + col_dir * (frame.pixel_spacing_mm[0] * f64::from(frame.rows - tile_rows) / 2.0);
    let instance = elem(o, tags::INSTANCE_NUMBER).and_then(|e| e.to_int::<i64>().ok());
    let split = [
        template.split.clone(),
        instance
            .map(|i| format!("mosaic instance {i}"))
            .unwrap_or_default(),
    ]
    .into_iter()
    .filter(|p| !p.is_empty())
    .collect::<Vec<_>>()
    .join(", ");
    let slices = (0..n)
        .map(|k| {
            let p = corner + normal * (spacing * f64::from(k));
            SliceHeader {
                tile: Some(MosaicTile {
                    index: k,
                    per_row,
                    frame_rows: frame.rows,
                    frame_columns: frame.columns,
                }),
                rows: tile_rows,
                columns: tile_columns,
                position_mm: [p.x, p.y, p.z],
                split: split.clone(),
                ..template.clone()
            }
        })
        .collect();
    Ok(Object::Planes(slices))
}

/// Scans `dir` recursively, reading headers only (in parallel), and groups the image planes
/// into candidate stacks: one per series, geometry and split (frame type, dimension index,
/// echo).
pub fn scan_dicom_folder(dir: &Path) -> Result<DicomScan> {
    if !dir.is_dir() {
        return Err(Error::invalid(
            dir,
            "not a folder (a DICOM series is read from its folder)",
        ));
    }
    let mut files = Vec::new();
    walk(dir, &mut files)?;
    let objects: Vec<Object> = files
        .into_par_iter()
        .map(|p| read_header(&p))
        .collect::<Result<_>>()?;
    let mut groups: BTreeMap<(String, String, String), SeriesCandidate> = BTreeMap::new();
    let mut scan = DicomScan::default();
    for object in objects {
        let planes = match object {
            Object::Skipped(s) => {
                scan.skipped.push(s);
                continue;
            }
            Object::Planes(p) => p,
        };
        for s in planes {
            let key = (s.series_uid.clone(), s.split.clone(), s.stack_key());
            groups
                .entry(key.clone())
                .or_insert_with(|| SeriesCandidate {
                    series_uid: key.0.clone(),
                    series_number: s.series_number,
                    modality: s.modality.clone(),
                    stack_key: key.2.clone(),
                    split: key.1.clone(),
                    stack: 0,
                    stacks_in_series: 0,
                    slices: Vec::new(),
                })
                .slices
                .push(s);
        }
    }
    scan.candidates = groups.into_values().collect();
    let mut per_series: BTreeMap<String, usize> = BTreeMap::new();
    for c in &mut scan.candidates {
        let n = per_series.entry(c.series_uid.clone()).or_default();
        *n += 1;
        c.stack = *n;
    }
    for c in &mut scan.candidates {
        c.stacks_in_series = per_series[&c.series_uid];
    }
    Ok(scan)
}

/// The rule [`choose`] applies, in order, as a sentence.
fn rule_text(reader: &DicomSeriesReader) -> String {
    format!(
        "{}ORIGINAL before DERIVED, then magnitude before phase, real, imaginary and field \
         maps, then the most slices",
        reader
            .modality
            .as_deref()
            .map(|m| format!("modality {m}, then "))
            .unwrap_or_default()
    )
}

/// Chooses the stack to read: the named series (and stack), else by rule, which a tie refuses.
/// Returns the candidate and, when there was a choice, a sentence saying what was chosen.
fn choose<'a>(
    dir: &Path,
    scan: &'a DicomScan,
    reader: &DicomSeriesReader,
) -> Result<(&'a SeriesCandidate, Option<String>)> {
    let c = &scan.candidates;
    let skipped_note = || {
        scan.skipped_note()
            .map(|n| format!(" ({n})"))
            .unwrap_or_default()
    };
    let mosaic_hint = || {
        if scan.skipped.iter().any(|s| s.kind == SkipKind::Mosaic) {
            " A Siemens MOSAIC tiles a volume's slices in one frame and is not unpacked here: \
             convert it with dcm2niix and give the NIfTI (files.mr_nifti or files.ct_nifti)."
        } else {
            ""
        }
    };
    if c.is_empty() {
        // Only images that cannot be placed: the first one's problem is the answer.
        if let Some(bad) = scan.skipped.iter().find(|s| s.kind == SkipKind::NoGeometry)
            && let Some((record, message)) = bad.problem.clone()
        {
            return Err(Error::AtRecord {
                path: bad.path.clone(),
                record,
                message: format!(
                    "{message}; the folder holds no other volume ({})",
                    scan.skipped_note().unwrap_or_default()
                ),
            });
        }
        return Err(Error::invalid(
            dir,
            format!("no DICOM volume found{}.{}", skipped_note(), mosaic_hint()),
        ));
    }
    let mut pool: Vec<&SeriesCandidate> = match &reader.series_uid {
        Some(uid) => {
            let matching: Vec<&SeriesCandidate> =
                c.iter().filter(|s| &s.series_uid == uid).collect();
            if matching.is_empty() {
                let kinds: Vec<&str> = scan
                    .skipped
                    .iter()
                    .filter(|s| s.series_uid.as_deref() == Some(uid))
                    .map(|s| s.kind.label())
                    .collect();
                if !kinds.is_empty() {
                    return Err(Error::invalid(
                        dir,
                        format!(
                            "series {uid} holds no volume: its {} objects are skipped ({}).{}",
                            kinds.len(),
                            kinds[0],
                            mosaic_hint()
                        ),
                    ));
                }
                return Err(Error::invalid(
                    dir,
                    format!(
                        "series {uid} not found; the folder holds: {}",
                        c.iter().map(describe).collect::<Vec<_>>().join("; ")
                    ),
                ));
            }
            matching
        }
        None => {
            let wanted =
                |s: &SeriesCandidate| reader.modality.as_deref().is_none_or(|m| s.modality == m);
            if c.iter().any(wanted) {
                c.iter().filter(|s| wanted(s)).collect()
            } else {
                c.iter().collect()
            }
        }
    };
    if let Some(k) = reader.stack {
        let uid = pool[0].series_uid.clone();
        if reader.series_uid.is_none() || k == 0 {
            return Err(Error::invalid(
                dir,
                format!("a stack number ({k}) needs the series it belongs to, and counts from 1"),
            ));
        }
        pool.retain(|s| s.stack == k);
        if pool.is_empty() {
            return Err(Error::invalid(
                dir,
                format!(
                    "series {uid} has no stack {k}; its stacks: {}",
                    c.iter()
                        .filter(|s| s.series_uid == uid)
                        .map(describe)
                        .collect::<Vec<_>>()
                        .join("; ")
                ),
            ));
        }
    }
    let rank = |s: &SeriesCandidate| (s.original(), s.magnitude(), s.slices.len());
    let top = pool
        .iter()
        .map(|s| rank(s))
        .max()
        .expect("pool is not empty");
    let best: Vec<&SeriesCandidate> = pool.iter().copied().filter(|s| rank(s) == top).collect();
    // Two stacks of one series with the same split but different geometry: a series with
    // mixed geometry, not a choice to make.
    for b in &best {
        let same: Vec<&SeriesCandidate> = c
            .iter()
            .filter(|s| s.series_uid == b.series_uid && s.split == b.split)
            .collect();
        if same.len() > 1 {
            return Err(mixed(dir, &same));
        }
    }
    if best.len() > 1 {
        let one_series = best.iter().all(|s| s.series_uid == best[0].series_uid);
        let why = if one_series {
            "the stacks of one series: time points or another dimension of a 4-D \
             acquisition, or echoes"
        } else {
            "two reconstructions of one scan, say, which differ in kernel and range"
        };
        return Err(Error::invalid(
            dir,
            format!(
                "{} stacks tie under the series rule ({}), and arthrocut does not pick one \
                 silently ({why}): {}. Name the one to read: [imaging] ct_series_uid / \
                 mr_series_uid (and ct_stack / mr_stack) in case.toml, or --series (and \
                 --stack) on the command line.",
                best.len(),
                rule_text(reader),
                best.iter()
                    .map(|s| describe(s))
                    .collect::<Vec<_>>()
                    .join("; ")
            ),
        ));
    }
    let chosen = best[0];
    // A slice of the chosen series that cannot be placed makes the volume incomplete.
    if let Some(bad) = scan.skipped.iter().find(|s| {
        s.kind == SkipKind::NoGeometry && s.series_uid.as_deref() == Some(&chosen.series_uid)
    }) {
        let (record, message) = bad.problem.clone().unwrap_or_default();
        return Err(Error::AtRecord {
            path: bad.path.clone(),
            record,
            message: format!(
                "{message} (a slice of the series read, {})",
                chosen.series_uid
            ),
        });
    }
    let note = (c.len() > 1).then(|| {
        format!(
            "{} candidate stacks; read {} (rule: {}); others: {}",
            c.len(),
            describe(chosen),
            if reader.series_uid.is_some() {
                "the series named".to_string()
            } else {
                rule_text(reader)
            },
            c.iter()
                .filter(|s| !std::ptr::eq(*s, chosen))
                .map(describe)
                .collect::<Vec<_>>()
                .join("; ")
        )
    });
    Ok((chosen, note))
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
    let (slices, geometry, mut warnings) =
        stack_geometry(dir, stack, reader).map_err(|e| match e {
            // A series chosen by rule among others: say which others could be named instead.
            Error::Invalid { path, message }
                if reader.series_uid.is_none() && scan.candidates.len() > 1 =>
            {
                Error::Invalid {
                    path,
                    message: format!(
                        "{message}. This series was chosen by rule ({}); the folder also holds: \
                         {}; name another with [imaging] ct_series_uid / mr_series_uid, or \
                         --series",
                        rule_text(reader),
                        scan.candidates
                            .iter()
                            .filter(|c| !std::ptr::eq(*c, stack))
                            .map(describe)
                            .collect::<Vec<_>>()
                            .join("; ")
                    ),
                }
            }
            other => other,
        })?;
    warnings.extend(note);
    warnings.extend(scan.skipped_note());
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
    let mut by_file: BTreeMap<&Path, Vec<Slot>> = BTreeMap::new();
    for (k, s) in slices.iter().enumerate() {
        if let Some(out) = slots.get_mut(k).and_then(Option::take) {
            by_file.entry(s.path.as_path()).or_default().push(Slot {
                frame: s.frame,
                tile: s.tile,
                out,
            });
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
            skipped: scan
                .skipped
                .iter()
                .map(|s| SkippedSummary {
                    file: s
                        .path
                        .strip_prefix(dir)
                        .unwrap_or(&s.path)
                        .display()
                        .to_string(),
                    kind: s.kind,
                    sop_class: s.sop_class.as_deref().map(sop_class_name),
                })
                .collect(),
        },
    })
}

/// Where one slice's values go: its frame (and MOSAIC tile) and its plane of the volume.
struct Slot<'a> {
    frame: u32,
    tile: Option<MosaicTile>,
    out: &'a mut [f32],
}

/// Decodes the slots of one file into modality values: whole frames straight into their
/// plane; MOSAIC tiles cut from their frame, decoded once.
fn decode_frames(path: &Path, slots: Vec<Slot>) -> Result<()> {
    let mut frames: Vec<(u32, &mut [f32])> = Vec::new();
    let mut tiles: BTreeMap<u32, Vec<(MosaicTile, &mut [f32])>> = BTreeMap::new();
    for s in slots {
        match s.tile {
            None => frames.push((s.frame, s.out)),
            Some(t) => tiles.entry(s.frame).or_default().push((t, s.out)),
        }
    }
    let mut whole: Vec<(u32, Vec<f32>)> = tiles
        .iter()
        .map(|(&f, t)| {
            (
                f,
                vec![0f32; (t[0].0.frame_rows * t[0].0.frame_columns) as usize],
            )
        })
        .collect();
    {
        let mut targets: Vec<(u32, &mut [f32])> = frames;
        targets.extend(whole.iter_mut().map(|(f, v)| (*f, v.as_mut_slice())));
        decode_whole_frames(path, targets)?;
    }
    for (f, frame) in &whole {
        for (t, out) in tiles.remove(f).unwrap_or_default() {
            let (tile_rows, tile_columns) = (t.frame_rows / t.per_row, t.frame_columns / t.per_row);
            let (r0, c0) = (
                t.index / t.per_row * tile_rows,
                t.index % t.per_row * tile_columns,
            );
            for (y, row) in out.chunks_exact_mut(tile_columns as usize).enumerate() {
                let start = ((r0 + y as u32) * t.frame_columns + c0) as usize;
                row.copy_from_slice(&frame[start..start + tile_columns as usize]);
            }
        }
    }
    Ok(())
}

/// Decodes `frames` of one file into modality values, each into its output slice.
fn decode_whole_frames(path: &Path, frames: Vec<(u32, &mut [f32])>) -> Result<()> {
    super::dicom_lengths::check_element_lengths(path)?;
    let mut obj = OpenFileOptions::new()
        .open_file(path)
        .map_err(|e| Error::invalid(path, format!("not a readable DICOM file: {e}")))?;
    let ts = obj
        .meta()
        .transfer_syntax()
        .trim_end_matches('\0')
        .to_string();
    reinterpret_un(&mut obj, &ts);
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
    if JPEG_LS.contains(&ts.as_str()) && !cfg!(feature = "jpeg-ls") {
        return Err(cannot(
            &"this build has no JPEG-LS decoder: build arthrocut with `--features jpeg-ls` \
              (CharLS, compiled from source; needs cmake)",
        ));
    }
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

/// JPEG-LS lossless and near-lossless, decoded by CharLS with the `jpeg-ls` feature.
const JPEG_LS: [&str; 2] = ["1.2.840.10008.1.2.4.80", "1.2.840.10008.1.2.4.81"];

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

    fn planes(path: &Path) -> Vec<SliceHeader> {
        match read_header(path).unwrap() {
            Object::Planes(p) => p,
            Object::Skipped(s) => panic!("{} skipped: {:?}", path.display(), s.kind),
        }
    }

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
        let mut h: Vec<SliceHeader> = files.iter().map(|f| planes(f).remove(0)).collect();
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

    /// A numeric attribute of one file.
    fn number(path: &Path, tag: Tag) -> f64 {
        open_file(path)
            .unwrap()
            .element(tag)
            .unwrap()
            .to_float64()
            .unwrap()
    }

    fn ipp(path: &Path) -> [f64; 3] {
        planes(path)[0].position_mm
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
        let iop = planes(&s[0])[0].orientation;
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
        let main_uid = planes(&files[0])[0].series_uid.clone();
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
                .any(|w| w.contains("1 file skipped as no volume slice: 1 not DICOM"))
        );
        // The rule's pick refused for its geometry: the message names the other candidate.
        let sorted = by_position(&files);
        set_ipp(&sorted[5], {
            let (a, b) = (ipp(&sorted[4]), ipp(&sorted[5]));
            std::array::from_fn(|r| b[r] + 0.3 * (b[r] - a[r]))
        });
        let e = err(tmp.path());
        assert!(
            e.contains("non-uniform spacing")
                && e.contains("chosen by rule")
                && e.contains("the folder also holds: series 2.25.1234"),
            "{e}"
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
        let intercept = number(&files[0], tags::RESCALE_INTERCEPT);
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
        assert!(err(tmp.path()).contains("no DICOM volume found"));
    }

    /// One frame stack of a synthetic enhanced object: its frame type, complex component and
    /// rescale slope (the pixels are the fixture's).
    struct FrameStack {
        frame_type: &'static str,
        complex: &'static str,
        slope: &'static str,
    }

    /// The fixture series as one enhanced multi-frame object in a new folder, frames stored
    /// in reverse order, one copy of the slices per stack (dimension index: stack id,
    /// in-stack position, then the stack's number as a third index).
    fn enhanced(sorted: &[PathBuf], stacks: &[FrameStack]) -> tempfile::TempDir {
        use dicom_core::value::DataSetSequence;
        let seq = |tag: Tag, items: Vec<InMemDicomObject>| {
            DataElement::new(tag, VR::SQ, DataSetSequence::from(items))
        };
        let item =
            |elems: Vec<DataElement<InMemDicomObject>>| InMemDicomObject::from_element_iter(elems);
        let get = |o: &InMemDicomObject, tag: Tag| o.element(tag).unwrap().clone();
        let mut mf = open_file(&sorted[0]).unwrap();
        let mut pixels = Vec::new();
        let mut per_frame = Vec::new();
        for (k, st) in stacks.iter().enumerate() {
            for (pos, f) in sorted.iter().enumerate().rev() {
                let o = open_file(f).unwrap();
                pixels.extend_from_slice(&o.element(tags::PIXEL_DATA).unwrap().to_bytes().unwrap());
                let mut groups = vec![
                    seq(
                        tags::PLANE_POSITION_SEQUENCE,
                        vec![item(vec![get(&o, tags::IMAGE_POSITION_PATIENT)])],
                    ),
                    seq(
                        tags::FRAME_CONTENT_SEQUENCE,
                        vec![item(vec![DataElement::new(
                            tags::DIMENSION_INDEX_VALUES,
                            VR::UL,
                            PrimitiveValue::U32(
                                [1u32, pos as u32 + 1, k as u32 + 1].into_iter().collect(),
                            ),
                        )])],
                    ),
                    seq(
                        tags::PIXEL_VALUE_TRANSFORMATION_SEQUENCE,
                        vec![item(vec![
                            get(&mf, tags::RESCALE_INTERCEPT),
                            DataElement::new(
                                tags::RESCALE_SLOPE,
                                VR::DS,
                                PrimitiveValue::from(st.slope),
                            ),
                            get(&mf, tags::RESCALE_TYPE),
                        ])],
                    ),
                ];
                if !st.frame_type.is_empty() {
                    groups.push(seq(
                        tags::MR_IMAGE_FRAME_TYPE_SEQUENCE,
                        vec![item(vec![
                            DataElement::new(
                                tags::FRAME_TYPE,
                                VR::CS,
                                PrimitiveValue::from(st.frame_type),
                            ),
                            DataElement::new(
                                tags::COMPLEX_IMAGE_COMPONENT,
                                VR::CS,
                                PrimitiveValue::from(st.complex),
                            ),
                        ])],
                    ));
                }
                per_frame.push(item(groups));
            }
        }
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
        ]);
        let pointer = |t: Tag| {
            item(vec![
                DataElement::new(
                    tags::DIMENSION_INDEX_POINTER,
                    VR::AT,
                    PrimitiveValue::from(t),
                ),
                DataElement::new(
                    tags::FUNCTIONAL_GROUP_POINTER,
                    VR::AT,
                    PrimitiveValue::from(tags::FRAME_CONTENT_SEQUENCE),
                ),
            ])
        };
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
            PrimitiveValue::from((sorted.len() * stacks.len()).to_string()),
        ));
        mf.put(seq(
            tags::DIMENSION_INDEX_SEQUENCE,
            vec![
                pointer(tags::STACK_ID),
                pointer(tags::IN_STACK_POSITION_NUMBER),
                pointer(tags::TEMPORAL_POSITION_INDEX),
            ],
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
        dir
    }

    #[test]
    fn an_enhanced_multiframe_object_reads_like_the_single_frame_series() {
        let (tmp, files) = series_copy();
        let want = read_dicom_series(tmp.path(), &DicomSeriesReader::default()).unwrap();
        let sorted = by_position(&files);
        let slope = open_file(&files[0])
            .unwrap()
            .element(tags::RESCALE_SLOPE)
            .unwrap()
            .to_str()
            .unwrap()
            .to_string();
        let slope: &'static str = Box::leak(slope.into_boxed_str());
        let dir = enhanced(
            &sorted,
            &[FrameStack {
                frame_type: "",
                complex: "",
                slope,
            }],
        );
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
            "voxels (rescale from the per-frame functional groups)"
        );
    }

    /// Finding 3 of issue 19, reproduced: an enhanced MR holding a magnitude and a field map
    /// at the same positions (Philips' B0 map object) splits into two stacks by frame type
    /// and dimension index; the rule reads the magnitude, and the map is read when named.
    #[test]
    fn an_enhanced_object_with_two_stacks_splits_and_each_reads() {
        let (tmp, files) = series_copy();
        let want = read_dicom_series(tmp.path(), &DicomSeriesReader::default()).unwrap();
        let intercept = number(&files[0], tags::RESCALE_INTERCEPT);
        let slope = number(&files[0], tags::RESCALE_SLOPE);
        let sorted = by_position(&files);
        let dir = enhanced(
            &sorted,
            &[
                FrameStack {
                    frame_type: "ORIGINAL\\PRIMARY\\FIELD_MAP\\NONE",
                    complex: "REAL",
                    slope: "2",
                },
                FrameStack {
                    frame_type: "ORIGINAL\\PRIMARY\\M\\NONE",
                    complex: "MAGNITUDE",
                    slope: "1",
                },
            ],
        );
        let scan = scan_dicom_folder(dir.path()).unwrap();
        assert_eq!(
            scan.candidates.len(),
            2,
            "{:?}",
            scan.candidates.iter().map(describe).collect::<Vec<_>>()
        );
        let magnitude = read_dicom_series(dir.path(), &DicomSeriesReader::default()).unwrap();
        assert_eq!(magnitude.geometry.dims, want.geometry.dims);
        let d = (magnitude.lps_from_index() - want.lps_from_index())
            .abs()
            .max();
        assert!(d < 1e-9, "affine differs by {d}");
        let note = magnitude.provenance.warnings.join("\n");
        assert!(
            note.contains("magnitude before phase") && note.contains("MAGNITUDE"),
            "{note}"
        );
        // Slope 1 against the fixture's own rescale: raw·1 + b from raw·s + b.
        let raw = |v: f32| (f64::from(v) - intercept) / slope;
        let worst = magnitude
            .voxels
            .iter()
            .zip(&want.voxels)
            .map(|(&m, &w)| (f64::from(m) - (raw(w) + intercept)).abs())
            .fold(0.0, f64::max);
        assert!(worst < 1e-3, "magnitude voxels differ by {worst}");
        let uid = magnitude.provenance.series_uid.clone();
        let map_stack = scan
            .candidates
            .iter()
            .find(|c| c.split.contains("FIELD_MAP"))
            .unwrap()
            .stack;
        let map = read_dicom_series(
            dir.path(),
            &DicomSeriesReader {
                series_uid: uid,
                stack: Some(map_stack),
                ..Default::default()
            },
        )
        .unwrap();
        let worst = map
            .voxels
            .iter()
            .zip(&want.voxels)
            .map(|(&m, &w)| (f64::from(m) - (raw(w) * 2.0 + intercept)).abs())
            .fold(0.0, f64::max);
        assert!(worst < 1e-3, "field map voxels differ by {worst}");
        // Without a frame type the two stacks are told apart by the dimension index alone,
        // and neither is preferred: a tie, refused with both listed.
        let plain = FrameStack {
            frame_type: "",
            complex: "",
            slope: "1",
        };
        let dir = enhanced(
            &sorted,
            &[
                plain,
                FrameStack {
                    frame_type: "",
                    complex: "",
                    slope: "3",
                },
            ],
        );
        let e = err(dir.path());
        assert!(
            e.contains("2 stacks tie") && e.contains("stack 1 of 2") && e.contains("stack 2 of 2"),
            "{e}"
        );
    }

    /// Finding 1 of issue 19, reproduced: a study folder holding a secondary capture without
    /// geometry (Philips' "Exam Summary"), a localizer, a structured report, a MOSAIC and an
    /// image of another series that cannot be placed reads its volume; each is skipped with
    /// its reason, counted, and listed.
    #[test]
    fn non_volume_objects_are_skipped_counted_and_listed() {
        let (tmp, files) = series_copy();
        let want = read_dicom_series(tmp.path(), &DicomSeriesReader::default()).unwrap();
        let extra = |name: &str, f: &dyn Fn(&mut dicom_object::DefaultDicomObject)| {
            let dst = tmp.path().join(name);
            fs::copy(&files[0], &dst).unwrap();
            edit(&dst, |o| {
                o.put(DataElement::new(
                    tags::SERIES_INSTANCE_UID,
                    VR::UI,
                    PrimitiveValue::from(format!("2.25.{}", name.len() * 7919)),
                ));
                f(o)
            });
            dst
        };
        let sc = dicom_dictionary_std::uids::SECONDARY_CAPTURE_IMAGE_STORAGE;
        extra("summary.dcm", &|o| {
            o.put(DataElement::new(
                tags::SOP_CLASS_UID,
                VR::UI,
                PrimitiveValue::from(sc),
            ));
            o.meta_mut().media_storage_sop_class_uid = sc.into();
            o.remove_element(tags::PIXEL_SPACING);
            o.remove_element(tags::IMAGE_POSITION_PATIENT);
        });
        extra("scout.dcm", &|o| {
            o.put(DataElement::new(
                tags::IMAGE_TYPE,
                VR::CS,
                PrimitiveValue::from("ORIGINAL\\PRIMARY\\LOCALIZER"),
            ));
        });
        extra("report.dcm", &|o| {
            o.remove_element(tags::ROWS);
        });
        extra("mosaic.dcm", &|o| {
            o.put(DataElement::new(
                tags::IMAGE_TYPE,
                VR::CS,
                PrimitiveValue::from("ORIGINAL\\PRIMARY\\M\\ND\\MOSAIC"),
            ));
        });
        extra("unplaced.dcm", &|o| {
            o.remove_element(tags::IMAGE_ORIENTATION_PATIENT);
        });
        let got = read_dicom_series(tmp.path(), &DicomSeriesReader::default()).unwrap();
        assert_eq!(got.geometry, want.geometry);
        assert!(got.voxels == want.voxels);
        let note = got.provenance.warnings.join("\n");
        assert!(
            note.contains("5 files skipped as no volume slice"),
            "{note}"
        );
        let kinds: Vec<(&str, SkipKind)> = got
            .provenance
            .skipped
            .iter()
            .map(|s| (s.file.as_str(), s.kind))
            .collect();
        assert_eq!(
            kinds,
            [
                ("mosaic.dcm", SkipKind::Mosaic),
                ("report.dcm", SkipKind::NoImage),
                ("scout.dcm", SkipKind::Localizer),
                ("summary.dcm", SkipKind::NotCrossSectional),
                ("unplaced.dcm", SkipKind::NoGeometry),
            ]
        );
        let summary = got.summary().to_string();
        assert!(
            summary.contains("skipped summary.dcm: not a CT, MR or PET image")
                && summary.contains("(Secondary Capture Image Storage)"),
            "{summary}"
        );
        // Naming the unplaceable image's series refuses with its problem.
        let e = read_dicom_series(
            tmp.path(),
            &DicomSeriesReader {
                series_uid: Some(format!("2.25.{}", "unplaced.dcm".len() * 7919)),
                ..Default::default()
            },
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("holds no volume") && e.contains("no patient geometry"),
            "{e}"
        );
        // A folder holding only the MOSAIC says so.
        let only = tempfile::tempdir().unwrap();
        fs::copy(tmp.path().join("mosaic.dcm"), only.path().join("m.dcm")).unwrap();
        let e = err(only.path());
        assert!(e.contains("MOSAIC") && e.contains("dcm2niix"), "{e}");
    }

    /// Finding 2 of issue 19, reproduced: two series of the same size (two reconstructions of
    /// one scan) tie under the rule; the tie is refused with both listed and the settings to
    /// choose with, and naming either reads it.
    #[test]
    fn a_tie_between_series_is_refused_and_naming_one_reads_it() {
        let (tmp, files) = series_copy();
        let sub = tmp.path().join("bone");
        fs::create_dir(&sub).unwrap();
        for f in &files {
            let dst = sub.join(f.file_name().unwrap());
            fs::copy(f, &dst).unwrap();
            edit(&dst, |o| {
                o.put(DataElement::new(
                    tags::SERIES_INSTANCE_UID,
                    VR::UI,
                    PrimitiveValue::from("2.25.777"),
                ));
                o.put(DataElement::new(
                    tags::SERIES_NUMBER,
                    VR::IS,
                    PrimitiveValue::from("3"),
                ));
            });
        }
        let e = err(tmp.path());
        assert!(
            e.contains("2 stacks tie")
                && e.contains("2.25.777 (series number 3)")
                && e.contains("ct_series_uid")
                && e.contains("--series"),
            "{e}"
        );
        let v = read_dicom_series(
            tmp.path(),
            &DicomSeriesReader {
                series_uid: Some("2.25.777".into()),
                ..Default::default()
            },
        )
        .unwrap();
        assert_eq!(v.provenance.series_uid.as_deref(), Some("2.25.777"));
        // A DERIVED copy loses to the ORIGINAL: no tie.
        for f in fs::read_dir(&sub).unwrap() {
            edit(&f.unwrap().path(), |o| {
                o.put(DataElement::new(
                    tags::IMAGE_TYPE,
                    VR::CS,
                    PrimitiveValue::from("DERIVED\\SECONDARY\\AXIAL"),
                ));
            });
        }
        let v = read_dicom_series(tmp.path(), &DicomSeriesReader::default()).unwrap();
        assert_ne!(v.provenance.series_uid.as_deref(), Some("2.25.777"));
        assert!(
            v.provenance
                .warnings
                .iter()
                .any(|w| w.contains("ORIGINAL before DERIVED")),
            "{:?}",
            v.provenance.warnings
        );
    }
}
