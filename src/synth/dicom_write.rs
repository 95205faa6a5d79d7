//! Writes a synthetic CT as a realistic DICOM series: one explicit-VR-little-endian CT Image
//! Storage file per slice, with the patient, study, institution and device attributes a
//! scanner fills (all synthetic), a UID inside a sequence and PHI hidden in a private block,
//! so that ingest and de-identification meet what real equipment writes.
//!
//! Output bytes depend only on the inputs: no clocks, no unseeded randomness.

use std::path::{Path, PathBuf};

use dicom_core::value::{C, DataSetSequence};
use dicom_core::{DataElement, PrimitiveValue, Tag, VR};
use dicom_dictionary_std::{tags, uids};
use dicom_object::InMemDicomObject;
use dicom_object::meta::FileMetaTableBuilder;
use nalgebra::Vector3;
use rand::{Rng, RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::error::{Error, IoContext, Result};
use crate::geom::VolumeGeometry;

/// Transfer syntax of every file written: explicit VR little endian.
pub const TRANSFER_SYNTAX_UID: &str = uids::EXPLICIT_VR_LITTLE_ENDIAN;
/// SOP class of every file written: CT Image Storage.
pub const SOP_CLASS_UID: &str = uids::CT_IMAGE_STORAGE;
/// Private creator of the private block in group 0x0009.
pub const PRIVATE_CREATOR: &str = "ACME_SYNTH";
// Retired attributes that scanners still write and Annex E still lists; the dictionary
// marks their constants deprecated, so they are spelled out here.
/// Detached Study Management SOP class, what scanners put in ReferencedStudySequence.
const DETACHED_STUDY_MANAGEMENT: &str = "1.2.840.10008.3.1.2.3.1";
/// (0010,1000) OtherPatientIDs.
const OTHER_PATIENT_IDS: Tag = Tag(0x0010, 0x1000);
/// (0010,1090) MedicalRecordLocator.
const MEDICAL_RECORD_LOCATOR: Tag = Tag(0x0010, 0x1090);

/// Series number of the written series (the scout it references is series 1).
pub const SERIES_NUMBER: i32 = 2;

/// PHI-bearing attributes, all synthetic but realistic.
///
/// Covers the attributes of the PS3.15 Annex E Basic Application Level Confidentiality
/// Profile that a CT scanner and a RIS fill. Names are DICOM PN (`FAMILY^GIVEN^^PREFIX`),
/// dates `YYYYMMDD`, times `HHMMSS`; all text is ASCII (a subset of ISO_IR 100).
#[derive(Debug, Clone, PartialEq)]
pub struct DicomIdentity {
    /// (0010,0010) PatientName.
    pub patient_name: String,
    /// (0010,0020) PatientID.
    pub patient_id: String,
    /// (0010,0021) IssuerOfPatientID.
    pub issuer_of_patient_id: String,
    /// (0010,0030) PatientBirthDate.
    pub patient_birth_date: String,
    /// (0010,0040) PatientSex, `F` or `M`.
    pub patient_sex: String,
    /// (0010,1010) PatientAge, e.g. `063Y`.
    pub patient_age: String,
    /// (0010,1030) PatientWeight in kg.
    pub patient_weight_kg: f64,
    /// (0010,1020) PatientSize in m.
    pub patient_size_m: f64,
    /// (0010,1040) PatientAddress.
    pub patient_address: String,
    /// (0010,2154) PatientTelephoneNumbers.
    pub patient_telephone_numbers: String,
    /// (0010,1060) PatientMotherBirthName.
    pub patient_mother_birth_name: String,
    /// (0010,1000) OtherPatientIDs.
    pub other_patient_ids: String,
    /// (0010,1001) OtherPatientNames.
    pub other_patient_names: String,
    /// (0010,4000) PatientComments.
    pub patient_comments: String,
    /// (0010,21B0) AdditionalPatientHistory.
    pub additional_patient_history: String,
    /// (0010,1090) MedicalRecordLocator.
    pub medical_record_locator: String,
    /// (0038,0010) AdmissionID.
    pub admission_id: String,
    /// (0008,0050) AccessionNumber.
    pub accession_number: String,
    /// (0020,0010) StudyID.
    pub study_id: String,
    /// (0008,0020) StudyDate; also SeriesDate, AcquisitionDate, ContentDate.
    pub study_date: String,
    /// (0008,0030) StudyTime.
    pub study_time: String,
    /// (0008,0031) SeriesTime.
    pub series_time: String,
    /// (0008,0032) AcquisitionTime; also ContentTime.
    pub acquisition_time: String,
    /// (0008,0080) InstitutionName.
    pub institution_name: String,
    /// (0008,0081) InstitutionAddress.
    pub institution_address: String,
    /// (0008,1040) InstitutionalDepartmentName.
    pub institutional_department_name: String,
    /// (0008,1010) StationName.
    pub station_name: String,
    /// (0018,1000) DeviceSerialNumber.
    pub device_serial_number: String,
    /// (0018,1020) SoftwareVersions.
    pub software_versions: String,
    /// (0008,0090) ReferringPhysicianName.
    pub referring_physician: String,
    /// (0008,0092) ReferringPhysicianAddress.
    pub referring_physician_address: String,
    /// (0008,0094) ReferringPhysicianTelephoneNumbers.
    pub referring_physician_telephone: String,
    /// (0032,1032) RequestingPhysician.
    pub requesting_physician: String,
    /// (0008,1050) PerformingPhysicianName.
    pub performing_physician: String,
    /// (0008,1048) PhysiciansOfRecord.
    pub physicians_of_record: String,
    /// (0008,1060) NameOfPhysiciansReadingStudy.
    pub reading_physician: String,
    /// (0008,1070) OperatorsName.
    pub operators_name: String,
    /// (0008,1030) StudyDescription.
    pub study_description: String,
    /// (0008,103E) SeriesDescription.
    pub series_description: String,
    /// (0020,4000) ImageComments.
    pub image_comments: String,
    /// (0018,1030) ProtocolName.
    pub protocol_name: String,
    /// (0040,1001) RequestedProcedureID.
    pub requested_procedure_id: String,
    /// (0032,1060) RequestedProcedureDescription.
    pub requested_procedure_description: String,
    /// (0040,1002) ReasonForTheRequestedProcedure.
    pub reason_for_requested_procedure: String,
    /// (0040,0253) PerformedProcedureStepID.
    pub performed_procedure_step_id: String,
    /// (0040,0254) PerformedProcedureStepDescription.
    pub performed_procedure_step_description: String,
}

const FAMILY: &[&str] = &[
    "MUSTERMANN",
    "SCHMIDT",
    "MUELLER",
    "WEBER",
    "WAGNER",
    "BECKER",
    "HOFFMANN",
    "KOCH",
    "RICHTER",
    "KLEIN",
    "SCHROEDER",
    "NEUMANN",
];
const GIVEN_F: &[&str] = &[
    "ERIKA", "ANNA", "PETRA", "SABINE", "MONIKA", "URSULA", "KARIN",
];
const GIVEN_M: &[&str] = &[
    "MAX", "HANS", "PETER", "KLAUS", "JUERGEN", "WOLFGANG", "DIETER",
];
const DOCTORS: &[&str] = &[
    "BRAUN^KLAUS^^DR",
    "ZIMMERMANN^EVA^^DR",
    "KRUEGER^THOMAS^^PROF DR",
    "HARTMANN^JULIA^^DR",
    "LANGE^STEFAN^^DR",
];
const TECHS: &[&str] = &["SCHULZ^LENA", "FISCHER^TIM", "MEYER^SARAH", "WOLF^JONAS"];
const CITIES: &[(&str, &str)] = &[
    ("Musterstadt", "12345"),
    ("Beispielheim", "54321"),
    ("Neudorf am See", "67890"),
];
const STREETS: &[&str] = &[
    "Hauptstrasse",
    "Bahnhofstrasse",
    "Lindenweg",
    "Gartenstrasse",
];

fn pick<'a>(rng: &mut ChaCha8Rng, list: &[&'a str]) -> &'a str {
    list[rng.random_range(0..list.len())]
}

impl DicomIdentity {
    /// A realistic synthetic identity, deterministic in `seed`.
    pub fn synthetic(seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x1d3e_7175_d1c0_u64);
        let female = rng.random_bool(0.5);
        let family = pick(&mut rng, FAMILY);
        let given = pick(&mut rng, if female { GIVEN_F } else { GIVEN_M });
        let mother = pick(&mut rng, FAMILY);
        let (birth_y, birth_m, birth_d) = (
            rng.random_range(1940..1976_u32),
            rng.random_range(1..13_u32),
            rng.random_range(1..29_u32),
        );
        let (study_y, study_m, study_d) = (
            rng.random_range(2022..2026_u32),
            rng.random_range(1..13_u32),
            rng.random_range(1..29_u32),
        );
        let age = study_y - birth_y - u32::from((study_m, study_d) < (birth_m, birth_d));
        let (hh, mm, ss) = (
            rng.random_range(7..17_u32),
            rng.random_range(0..50_u32),
            rng.random_range(0..60_u32),
        );
        let time = |extra_s: u32| {
            let t = hh * 3600 + mm * 60 + ss + extra_s;
            format!("{:02}{:02}{:02}", t / 3600, (t / 60) % 60, t % 60)
        };
        let (city, zip) = CITIES[rng.random_range(0..CITIES.len())];
        let street = pick(&mut rng, STREETS);
        let house = rng.random_range(1..120_u32);
        let pid = rng.random_range(10_000_000..100_000_000_u32);
        let accession = rng.random_range(10_000_000..100_000_000_u32);
        let study_no = rng.random_range(100_000..1_000_000_u32);
        let serial = rng.random_range(10_000..100_000_u32);
        let phone = rng.random_range(1_000_000..10_000_000_u32);
        let ref_phone = rng.random_range(100_000..1_000_000_u32);
        let weight = f64::from(rng.random_range(550..1100_u32)) / 10.0;
        let size = f64::from(rng.random_range(152..196_u32)) / 100.0;
        let side = if rng.random_bool(0.5) {
            "right"
        } else {
            "left"
        };
        let referring = pick(&mut rng, DOCTORS);
        let requesting = pick(&mut rng, DOCTORS);
        let reading = pick(&mut rng, DOCTORS);
        let operator = pick(&mut rng, TECHS);
        DicomIdentity {
            patient_name: format!("{family}^{given}"),
            patient_id: format!("PID-{pid:08}"),
            issuer_of_patient_id: format!("KLINIKUM {}", city.to_uppercase()),
            patient_birth_date: format!("{birth_y:04}{birth_m:02}{birth_d:02}"),
            patient_sex: if female { "F" } else { "M" }.to_string(),
            patient_age: format!("{age:03}Y"),
            patient_weight_kg: weight,
            patient_size_m: size,
            patient_address: format!("{street} {house}, {zip} {city}, DE"),
            patient_telephone_numbers: format!("+49 30 {phone}"),
            patient_mother_birth_name: format!("{mother}^{}", pick(&mut rng, GIVEN_F)),
            other_patient_ids: format!("KV-{:09}", rng.random_range(0..1_000_000_000_u32)),
            other_patient_names: format!("{mother}^{given}"),
            patient_comments: format!("{given} {family}, allergy: penicillin"),
            additional_patient_history: format!("Gonarthrosis {side} knee, planned TKA"),
            medical_record_locator: format!("MRL-{pid:08}"),
            admission_id: format!("ADM{:07}", rng.random_range(0..10_000_000_u32)),
            accession_number: format!("ACC{accession:08}"),
            study_id: format!("S{study_no:06}"),
            study_date: format!("{study_y:04}{study_m:02}{study_d:02}"),
            study_time: time(0),
            series_time: time(312),
            acquisition_time: time(347),
            institution_name: format!("Klinikum {city}"),
            institution_address: format!("Klinikstrasse 1, {zip} {city}, DE"),
            institutional_department_name: "Orthopaedic Radiology".to_string(),
            station_name: format!("CT-ORTHO-{:02}", rng.random_range(1..10_u32)),
            device_serial_number: format!("SN{serial:05}"),
            software_versions: "syngo CT VA40A".to_string(),
            referring_physician: referring.to_string(),
            referring_physician_address: format!("Praxisweg {house}, {zip} {city}, DE"),
            referring_physician_telephone: format!("+49 30 {ref_phone}"),
            requesting_physician: requesting.to_string(),
            performing_physician: reading.to_string(),
            physicians_of_record: referring.to_string(),
            reading_physician: reading.to_string(),
            operators_name: operator.to_string(),
            study_description: format!("CT KNEE {} PREOP PLANNING", side.to_uppercase()),
            series_description: "KNEE 0.6 BONE".to_string(),
            image_comments: format!("preop TKA planning, {given} {family}"),
            protocol_name: "ORTHO_KNEE_ROBOTIC".to_string(),
            requested_procedure_id: format!("RP{accession:08}"),
            requested_procedure_description: "CT Knee for robotic arthroplasty".to_string(),
            reason_for_requested_procedure: format!("Gonarthrosis {side}, patient {family}"),
            performed_procedure_step_id: format!("PPS{study_no:06}"),
            performed_procedure_step_description: "CT Knee native".to_string(),
        }
    }
}

fn fnv1a64(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325_u64, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

/// Study/series/frame-of-reference UIDs under the 2.25 root, deterministic.
///
/// The value is a 128-bit number from ChaCha8 keyed by `seed` and an FNV-1a hash of `label`,
/// with the RFC 4122 version-4 and variant bits set (a valid UUID as integer, as PS3.5 B.2
/// describes); at most 44 characters.
pub fn uid_2_25(seed: u64, label: &str) -> String {
    let mut key = [0u8; 32];
    key[..8].copy_from_slice(&seed.to_le_bytes());
    key[8..16].copy_from_slice(&fnv1a64(label).to_le_bytes());
    key[16..24].copy_from_slice(b"2.25 uid");
    let mut rng = ChaCha8Rng::from_seed(key);
    let mut v = (u128::from(rng.next_u64()) << 64) | u128::from(rng.next_u64());
    v = (v & !(0xF_u128 << 76)) | (0x4_u128 << 76);
    v = (v & !(0x3_u128 << 62)) | (0x2_u128 << 62);
    format!("2.25.{v}")
}

/// The UIDs a series written by [`write_series`] carries (besides per-slice SOP instances).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SeriesUids {
    /// StudyInstanceUID (label `study`, independent of modality).
    pub study: String,
    /// SeriesInstanceUID (label `series/<modality>`).
    pub series: String,
    /// FrameOfReferenceUID (label `frame-of-reference`).
    pub frame_of_reference: String,
    /// SOP instance of the scout the slices reference in ReferencedImageSequence.
    pub scout: String,
}

impl SeriesUids {
    /// The UIDs for `seed` and `modality`, as [`write_series`] writes them.
    pub fn new(seed: u64, modality: &str) -> Self {
        SeriesUids {
            study: uid_2_25(seed, "study"),
            series: uid_2_25(seed, &format!("series/{modality}")),
            frame_of_reference: uid_2_25(seed, "frame-of-reference"),
            scout: uid_2_25(seed, &format!("scout/{modality}")),
        }
    }
}

/// SOPInstanceUID of slice `k` (0-based) of the series for `seed` and `modality`.
pub fn sop_instance_uid(seed: u64, modality: &str, k: usize) -> String {
    uid_2_25(seed, &format!("sop/{modality}/{k}"))
}

/// Implementation Class UID written in every file meta group.
pub fn implementation_class_uid() -> String {
    uid_2_25(0, "arthrocut implementation class")
}

/// Everything [`write_series`] needs to write a CT series.
#[derive(Debug, Clone, Copy)]
pub struct SeriesSpec<'a> {
    /// Dims `[i = columns, j = rows, k = slices]` and the index → LPS affine.
    pub geometry: &'a VolumeGeometry,
    /// Stored pixel values, `i` fastest then `j` then `k`; `len == geometry.len()`.
    pub stored: &'a [u16],
    /// BitsStored (1..=16); BitsAllocated is 16, HighBit `bits_stored - 1`, unsigned.
    pub bits_stored: u16,
    /// RescaleSlope (HU per stored unit).
    pub rescale_slope: f64,
    /// RescaleIntercept (HU).
    pub rescale_intercept: f64,
    /// WindowCenter (HU).
    pub window_center: f64,
    /// WindowWidth (HU).
    pub window_width: f64,
    /// Modality, e.g. `CT` (the SOP class is CT Image Storage regardless).
    pub modality: &'a str,
    /// Patient, study and institution attributes.
    pub identity: &'a DicomIdentity,
    /// Seed of all UIDs.
    pub seed: u64,
    /// KVP.
    pub kvp: f64,
    /// Manufacturer.
    pub manufacturer: &'a str,
    /// ManufacturerModelName.
    pub model: &'a str,
}

/// Formats `v` as a DICOM DS of at most 16 characters with as much precision as fits
/// (fixed or exponent notation, whichever is closer). `v` must be finite.
pub fn format_ds(v: f64) -> String {
    fn trim(s: String) -> String {
        let s = if s.contains('.') {
            s.trim_end_matches('0').trim_end_matches('.').to_string()
        } else {
            s
        };
        if s == "-0" { "0".to_string() } else { s }
    }
    let fixed = (0..=16)
        .rev()
        .map(|p| trim(format!("{v:.p$}")))
        .find(|s| s.len() <= 16);
    let expo = (0..=16)
        .rev()
        .map(|p| {
            let s = format!("{v:.p$e}");
            match s.split_once('e') {
                Some((mant, exp)) => format!("{}e{exp}", trim(mant.to_string())),
                None => s,
            }
        })
        .find(|s| s.len() <= 16);
    let err = |s: &Option<String>| {
        s.as_deref()
            .and_then(|s| s.parse::<f64>().ok())
            .map_or(f64::INFINITY, |x| (x - v).abs())
    };
    // Near f64::MAX every short rounding overflows to infinity; then keep any candidate.
    if err(&expo) < err(&fixed) || fixed.is_none() {
        expo.or(fixed).unwrap_or_else(|| "0".to_string())
    } else {
        fixed.unwrap_or_else(|| "0".to_string())
    }
}

fn ds(v: f64) -> PrimitiveValue {
    PrimitiveValue::from(format_ds(v))
}

fn ds_multi(vs: &[f64]) -> PrimitiveValue {
    PrimitiveValue::Strs(vs.iter().map(|&v| format_ds(v)).collect::<C<String>>())
}

fn put(obj: &mut InMemDicomObject, tag: Tag, vr: VR, value: PrimitiveValue) {
    let _ = obj.put(DataElement::new(tag, vr, value));
}

fn put_str(obj: &mut InMemDicomObject, tag: Tag, vr: VR, value: &str) {
    put(obj, tag, vr, PrimitiveValue::from(value));
}

fn put_u16(obj: &mut InMemDicomObject, tag: Tag, value: u16) {
    put(
        obj,
        tag,
        VR::US,
        PrimitiveValue::U16(C::from_elem(value, 1)),
    );
}

/// Checks a spec and returns (column unit, row unit, slice normal, slice step).
fn validate(dir: &Path, spec: &SeriesSpec) -> Result<[Vector3<f64>; 4]> {
    let g = spec.geometry;
    let bad = |m: String| Err(Error::invalid(dir, m));
    if g.is_empty() {
        return bad(format!("volume has a zero dimension {:?}", g.dims));
    }
    if g.dims[0] > usize::from(u16::MAX) || g.dims[1] > usize::from(u16::MAX) {
        return bad(format!(
            "slice size {}x{} exceeds DICOM's 65535",
            g.dims[0], g.dims[1]
        ));
    }
    if spec.stored.len() != g.len() {
        return bad(format!(
            "{} stored values for {} voxels",
            spec.stored.len(),
            g.len()
        ));
    }
    if !(1..=16).contains(&spec.bits_stored) {
        return bad(format!(
            "bits_stored {} is outside 1..=16",
            spec.bits_stored
        ));
    }
    let max = ((1u32 << spec.bits_stored) - 1) as u16;
    if let Some(v) = spec.stored.iter().find(|&&v| v > max) {
        return bad(format!(
            "stored value {v} exceeds {} bits",
            spec.bits_stored
        ));
    }
    let scalars = [
        spec.rescale_slope,
        spec.rescale_intercept,
        spec.window_center,
        spec.window_width,
        spec.kvp,
        spec.identity.patient_weight_kg,
        spec.identity.patient_size_m,
    ];
    if scalars
        .iter()
        .chain(g.lps_from_index.iter())
        .any(|v| !v.is_finite())
    {
        return bad("a numeric attribute or the affine is not finite".to_string());
    }
    let m = &g.lps_from_index;
    let col = |c: usize| Vector3::new(m[(0, c)], m[(1, c)], m[(2, c)]);
    let (c0, c1, c2) = (col(0), col(1), col(2));
    if c0.norm() == 0.0 || c1.norm() == 0.0 || c2.norm() == 0.0 {
        return bad("an affine axis has zero length".to_string());
    }
    let (u0, u1) = (c0.normalize(), c1.normalize());
    if u0.dot(&u1).abs() > 1e-6 {
        return bad(format!(
            "in-plane axes are not orthogonal (cos = {:.3e}); ImageOrientationPatient cannot \
             represent shear",
            u0.dot(&u1)
        ));
    }
    Ok([u0, u1, u0.cross(&u1), c2])
}

/// The attributes shared by every slice.
fn base_object(spec: &SeriesSpec, uids: &SeriesUids, axes: &[Vector3<f64>; 4]) -> InMemDicomObject {
    let id = spec.identity;
    let g = spec.geometry;
    let spacing = g.spacing_mm();
    let [u0, u1, normal, step] = axes;
    let mut o = InMemDicomObject::new_empty();
    let s = |o: &mut InMemDicomObject, tag, vr, v: &str| put_str(o, tag, vr, v);

    s(&mut o, tags::SPECIFIC_CHARACTER_SET, VR::CS, "ISO_IR 100");
    put(
        &mut o,
        tags::IMAGE_TYPE,
        VR::CS,
        PrimitiveValue::Strs(
            ["ORIGINAL", "PRIMARY", "AXIAL"]
                .map(String::from)
                .into_iter()
                .collect(),
        ),
    );
    s(&mut o, tags::INSTANCE_CREATION_DATE, VR::DA, &id.study_date);
    s(
        &mut o,
        tags::INSTANCE_CREATION_TIME,
        VR::TM,
        &id.series_time,
    );
    s(&mut o, tags::SOP_CLASS_UID, VR::UI, SOP_CLASS_UID);
    for tag in [
        tags::STUDY_DATE,
        tags::SERIES_DATE,
        tags::ACQUISITION_DATE,
        tags::CONTENT_DATE,
    ] {
        s(&mut o, tag, VR::DA, &id.study_date);
    }
    s(&mut o, tags::STUDY_TIME, VR::TM, &id.study_time);
    s(&mut o, tags::SERIES_TIME, VR::TM, &id.series_time);
    s(&mut o, tags::ACQUISITION_TIME, VR::TM, &id.acquisition_time);
    s(&mut o, tags::CONTENT_TIME, VR::TM, &id.acquisition_time);
    s(&mut o, tags::ACCESSION_NUMBER, VR::SH, &id.accession_number);
    s(&mut o, tags::MODALITY, VR::CS, spec.modality);
    s(&mut o, tags::MANUFACTURER, VR::LO, spec.manufacturer);
    s(&mut o, tags::INSTITUTION_NAME, VR::LO, &id.institution_name);
    s(
        &mut o,
        tags::INSTITUTION_ADDRESS,
        VR::ST,
        &id.institution_address,
    );
    s(
        &mut o,
        tags::REFERRING_PHYSICIAN_NAME,
        VR::PN,
        &id.referring_physician,
    );
    s(
        &mut o,
        tags::REFERRING_PHYSICIAN_ADDRESS,
        VR::ST,
        &id.referring_physician_address,
    );
    s(
        &mut o,
        tags::REFERRING_PHYSICIAN_TELEPHONE_NUMBERS,
        VR::SH,
        &id.referring_physician_telephone,
    );
    s(&mut o, tags::STATION_NAME, VR::SH, &id.station_name);
    s(
        &mut o,
        tags::STUDY_DESCRIPTION,
        VR::LO,
        &id.study_description,
    );
    s(
        &mut o,
        tags::SERIES_DESCRIPTION,
        VR::LO,
        &id.series_description,
    );
    s(
        &mut o,
        tags::INSTITUTIONAL_DEPARTMENT_NAME,
        VR::LO,
        &id.institutional_department_name,
    );
    s(
        &mut o,
        tags::PHYSICIANS_OF_RECORD,
        VR::PN,
        &id.physicians_of_record,
    );
    s(
        &mut o,
        tags::PERFORMING_PHYSICIAN_NAME,
        VR::PN,
        &id.performing_physician,
    );
    s(
        &mut o,
        tags::NAME_OF_PHYSICIANS_READING_STUDY,
        VR::PN,
        &id.reading_physician,
    );
    s(&mut o, tags::OPERATORS_NAME, VR::PN, &id.operators_name);
    s(&mut o, tags::MANUFACTURER_MODEL_NAME, VR::LO, spec.model);

    let mut study_ref = InMemDicomObject::new_empty();
    s(
        &mut study_ref,
        tags::REFERENCED_SOP_CLASS_UID,
        VR::UI,
        DETACHED_STUDY_MANAGEMENT,
    );
    s(
        &mut study_ref,
        tags::REFERENCED_SOP_INSTANCE_UID,
        VR::UI,
        &uids.study,
    );
    put_seq(&mut o, tags::REFERENCED_STUDY_SEQUENCE, study_ref);
    let mut scout_ref = InMemDicomObject::new_empty();
    s(
        &mut scout_ref,
        tags::REFERENCED_SOP_CLASS_UID,
        VR::UI,
        SOP_CLASS_UID,
    );
    s(
        &mut scout_ref,
        tags::REFERENCED_SOP_INSTANCE_UID,
        VR::UI,
        &uids.scout,
    );
    put_seq(&mut o, tags::REFERENCED_IMAGE_SEQUENCE, scout_ref);

    // Private block: the scanner's own copy of who was scanned.
    s(&mut o, Tag(0x0009, 0x0010), VR::LO, PRIVATE_CREATOR);
    s(&mut o, Tag(0x0009, 0x1001), VR::LO, &id.patient_name);
    s(
        &mut o,
        Tag(0x0009, 0x1002),
        VR::LO,
        &format!("{} {}", id.patient_id, id.patient_birth_date),
    );

    s(&mut o, tags::PATIENT_NAME, VR::PN, &id.patient_name);
    s(&mut o, tags::PATIENT_ID, VR::LO, &id.patient_id);
    s(
        &mut o,
        tags::ISSUER_OF_PATIENT_ID,
        VR::LO,
        &id.issuer_of_patient_id,
    );
    s(
        &mut o,
        tags::PATIENT_BIRTH_DATE,
        VR::DA,
        &id.patient_birth_date,
    );
    s(&mut o, tags::PATIENT_SEX, VR::CS, &id.patient_sex);
    s(&mut o, OTHER_PATIENT_IDS, VR::LO, &id.other_patient_ids);
    s(
        &mut o,
        tags::OTHER_PATIENT_NAMES,
        VR::PN,
        &id.other_patient_names,
    );
    s(&mut o, tags::PATIENT_AGE, VR::AS, &id.patient_age);
    put(&mut o, tags::PATIENT_SIZE, VR::DS, ds(id.patient_size_m));
    put(
        &mut o,
        tags::PATIENT_WEIGHT,
        VR::DS,
        ds(id.patient_weight_kg),
    );
    s(&mut o, tags::PATIENT_ADDRESS, VR::LO, &id.patient_address);
    s(
        &mut o,
        tags::PATIENT_MOTHER_BIRTH_NAME,
        VR::PN,
        &id.patient_mother_birth_name,
    );
    s(
        &mut o,
        MEDICAL_RECORD_LOCATOR,
        VR::LO,
        &id.medical_record_locator,
    );
    s(
        &mut o,
        tags::PATIENT_TELEPHONE_NUMBERS,
        VR::SH,
        &id.patient_telephone_numbers,
    );
    s(
        &mut o,
        tags::ADDITIONAL_PATIENT_HISTORY,
        VR::LT,
        &id.additional_patient_history,
    );
    s(&mut o, tags::PATIENT_COMMENTS, VR::LT, &id.patient_comments);

    s(&mut o, tags::BODY_PART_EXAMINED, VR::CS, "KNEE");
    s(
        &mut o,
        tags::SLICE_THICKNESS,
        VR::DS,
        &format_ds(spacing[2]),
    );
    put(&mut o, tags::KVP, VR::DS, ds(spec.kvp));
    put(
        &mut o,
        tags::SPACING_BETWEEN_SLICES,
        VR::DS,
        ds(normal.dot(step).abs()),
    );
    put(&mut o, tags::DATA_COLLECTION_DIAMETER, VR::DS, ds(500.0));
    s(
        &mut o,
        tags::DEVICE_SERIAL_NUMBER,
        VR::LO,
        &id.device_serial_number,
    );
    s(
        &mut o,
        tags::SOFTWARE_VERSIONS,
        VR::LO,
        &id.software_versions,
    );
    s(&mut o, tags::PROTOCOL_NAME, VR::LO, &id.protocol_name);
    let fov = spacing[0].max(spacing[1]) * g.dims[0].max(g.dims[1]) as f64;
    put(&mut o, tags::RECONSTRUCTION_DIAMETER, VR::DS, ds(fov));
    put(&mut o, tags::GANTRY_DETECTOR_TILT, VR::DS, ds(0.0));
    s(&mut o, tags::CONVOLUTION_KERNEL, VR::SH, "BONE");
    s(&mut o, tags::PATIENT_POSITION, VR::CS, "FFS");

    s(&mut o, tags::STUDY_INSTANCE_UID, VR::UI, &uids.study);
    s(&mut o, tags::SERIES_INSTANCE_UID, VR::UI, &uids.series);
    s(&mut o, tags::STUDY_ID, VR::SH, &id.study_id);
    s(
        &mut o,
        tags::SERIES_NUMBER,
        VR::IS,
        &SERIES_NUMBER.to_string(),
    );
    s(&mut o, tags::ACQUISITION_NUMBER, VR::IS, "1");
    put(
        &mut o,
        tags::IMAGE_ORIENTATION_PATIENT,
        VR::DS,
        ds_multi(&[u0.x, u0.y, u0.z, u1.x, u1.y, u1.z]),
    );
    s(
        &mut o,
        tags::FRAME_OF_REFERENCE_UID,
        VR::UI,
        &uids.frame_of_reference,
    );
    put(
        &mut o,
        tags::POSITION_REFERENCE_INDICATOR,
        VR::LO,
        PrimitiveValue::Empty,
    );
    s(&mut o, tags::IMAGE_COMMENTS, VR::LT, &id.image_comments);

    put_u16(&mut o, tags::SAMPLES_PER_PIXEL, 1);
    s(
        &mut o,
        tags::PHOTOMETRIC_INTERPRETATION,
        VR::CS,
        "MONOCHROME2",
    );
    put_u16(&mut o, tags::ROWS, g.dims[1] as u16);
    put_u16(&mut o, tags::COLUMNS, g.dims[0] as u16);
    put(
        &mut o,
        tags::PIXEL_SPACING,
        VR::DS,
        ds_multi(&[spacing[1], spacing[0]]),
    );
    put_u16(&mut o, tags::BITS_ALLOCATED, 16);
    put_u16(&mut o, tags::BITS_STORED, spec.bits_stored);
    put_u16(&mut o, tags::HIGH_BIT, spec.bits_stored - 1);
    put_u16(&mut o, tags::PIXEL_REPRESENTATION, 0);
    s(&mut o, tags::BURNED_IN_ANNOTATION, VR::CS, "NO");
    put(&mut o, tags::WINDOW_CENTER, VR::DS, ds(spec.window_center));
    put(&mut o, tags::WINDOW_WIDTH, VR::DS, ds(spec.window_width));
    put(
        &mut o,
        tags::RESCALE_INTERCEPT,
        VR::DS,
        ds(spec.rescale_intercept),
    );
    put(&mut o, tags::RESCALE_SLOPE, VR::DS, ds(spec.rescale_slope));
    s(&mut o, tags::RESCALE_TYPE, VR::LO, "HU");

    s(
        &mut o,
        tags::REQUESTING_PHYSICIAN,
        VR::PN,
        &id.requesting_physician,
    );
    s(
        &mut o,
        tags::REQUESTED_PROCEDURE_DESCRIPTION,
        VR::LO,
        &id.requested_procedure_description,
    );
    s(&mut o, tags::ADMISSION_ID, VR::LO, &id.admission_id);
    s(
        &mut o,
        tags::PERFORMED_PROCEDURE_STEP_START_DATE,
        VR::DA,
        &id.study_date,
    );
    s(
        &mut o,
        tags::PERFORMED_PROCEDURE_STEP_START_TIME,
        VR::TM,
        &id.study_time,
    );
    s(
        &mut o,
        tags::PERFORMED_PROCEDURE_STEP_ID,
        VR::SH,
        &id.performed_procedure_step_id,
    );
    s(
        &mut o,
        tags::PERFORMED_PROCEDURE_STEP_DESCRIPTION,
        VR::LO,
        &id.performed_procedure_step_description,
    );
    s(
        &mut o,
        tags::REQUESTED_PROCEDURE_ID,
        VR::SH,
        &id.requested_procedure_id,
    );
    s(
        &mut o,
        tags::REASON_FOR_THE_REQUESTED_PROCEDURE,
        VR::LO,
        &id.reason_for_requested_procedure,
    );
    o
}

fn put_seq(obj: &mut InMemDicomObject, tag: Tag, item: InMemDicomObject) {
    let _ = obj.put(DataElement::new(tag, VR::SQ, DataSetSequence::from([item])));
}

/// Encodes slice `k` as a complete Part 10 file in memory.
fn encode_slice(
    path: &Path,
    spec: &SeriesSpec,
    base: &InMemDicomObject,
    normal: &Vector3<f64>,
    k: usize,
) -> Result<Vec<u8>> {
    let g = spec.geometry;
    let sop = sop_instance_uid(spec.seed, spec.modality, k);
    let ipp = g.index_to_lps([0.0, 0.0, k as f64]).coords;
    let mut o = base.clone();
    put_str(&mut o, tags::SOP_INSTANCE_UID, VR::UI, &sop);
    put_str(&mut o, tags::INSTANCE_NUMBER, VR::IS, &(k + 1).to_string());
    put(
        &mut o,
        tags::IMAGE_POSITION_PATIENT,
        VR::DS,
        ds_multi(&[ipp.x, ipp.y, ipp.z]),
    );
    put(&mut o, tags::SLICE_LOCATION, VR::DS, ds(normal.dot(&ipp)));
    let n = g.dims[0] * g.dims[1];
    let pixels = &spec.stored[k * n..(k + 1) * n];
    let bytes: Vec<u8> = pixels.iter().flat_map(|v| v.to_le_bytes()).collect();
    put(
        &mut o,
        tags::PIXEL_DATA,
        VR::OW,
        PrimitiveValue::U8(bytes.into()),
    );

    let meta = FileMetaTableBuilder::new()
        .media_storage_sop_class_uid(SOP_CLASS_UID)
        .media_storage_sop_instance_uid(sop.as_str())
        .transfer_syntax(TRANSFER_SYNTAX_UID)
        .implementation_class_uid(implementation_class_uid())
        .implementation_version_name("ARTHROCUT_SYNTH")
        .build()
        .map_err(|e| Error::invalid(path, format!("building DICOM file meta: {e}")))?;
    let file = o.with_exact_meta(meta);
    let mut out = Vec::with_capacity(2 * n + 4096);
    file.write_all(&mut out)
        .map_err(|e| Error::invalid(path, format!("encoding DICOM: {e}")))?;
    Ok(out)
}

/// Writes one explicit-VR-little-endian CT Image Storage file per slice into `dir` (created), names IM00001.dcm…; returns the paths in slice order.
///
/// ImagePositionPatient is the centre of voxel `(0, 0, k)`, ImageOrientationPatient the
/// unit `i` then `j` directions, PixelSpacing `[|j step|, |i step|]` (row spacing first, as
/// DICOM orders it). Fails without writing when the spec is inconsistent (wrong length,
/// values above `bits_stored`, non-finite numbers, sheared in-plane axes).
pub fn write_series(dir: &Path, spec: &SeriesSpec) -> Result<Vec<PathBuf>> {
    let axes = validate(dir, spec)?;
    std::fs::create_dir_all(dir).at(dir)?;
    let uids = SeriesUids::new(spec.seed, spec.modality);
    let base = base_object(spec, &uids, &axes);
    let normal = axes[2];
    (0..spec.geometry.dims[2])
        .into_par_iter()
        .map(|k| {
            let path = dir.join(format!("IM{:05}.dcm", k + 1));
            let bytes = encode_slice(&path, spec, &base, &normal, k)?;
            std::fs::write(&path, bytes).at(&path)?;
            Ok(path)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix4;

    fn temp_dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("arthrocut-test-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    fn test_geometry() -> VolumeGeometry {
        VolumeGeometry::axis_aligned(
            [5, 4, 3],
            [0.7, 0.8, 1.25],
            [-123.456789, 45.678901, -987.654321],
        )
    }

    fn test_pixels(n: usize) -> Vec<u16> {
        (0..n).map(|v| ((v * 197) % 4096) as u16).collect()
    }

    fn spec<'a>(g: &'a VolumeGeometry, px: &'a [u16], id: &'a DicomIdentity) -> SeriesSpec<'a> {
        SeriesSpec {
            geometry: g,
            stored: px,
            bits_stored: 12,
            rescale_slope: 1.0,
            rescale_intercept: -1024.0,
            window_center: 500.0,
            window_width: 2000.0,
            modality: "CT",
            identity: id,
            seed: 42,
            kvp: 120.0,
            manufacturer: "ACME",
            model: "Synth CT 64",
        }
    }

    #[test]
    fn format_ds_fits_and_keeps_precision() {
        for v in [
            0.0,
            -0.0,
            1.0,
            -1024.0,
            0.7,
            -123.456789012345,
            987654.3210987654,
            1e-9,
            1.234567e-12,
            -3.0e20,
            0.1 + 0.2,
            1.5e300,
        ] {
            let s = format_ds(v);
            assert!(s.len() <= 16, "{v} -> {s}");
            assert!(s.bytes().all(|b| b"0123456789+-.eE".contains(&b)), "{s}");
            let back: f64 = s.parse().unwrap();
            assert!((back - v).abs() <= v.abs() * 1e-9 + 1e-12, "{v} -> {s}");
        }
        assert_eq!(format_ds(-0.0), "0");
        assert_eq!(format_ds(0.7), "0.7");
        assert_eq!(format_ds(-1024.0), "-1024");
    }

    #[test]
    fn uids_are_valid_and_deterministic() {
        for (seed, label) in [
            (0, "study"),
            (42, "series/CT"),
            (u64::MAX, ""),
            (7, "sop/CT/0"),
        ] {
            let u = uid_2_25(seed, label);
            assert_eq!(u, uid_2_25(seed, label));
            assert!(u.len() <= 64 && u.starts_with("2.25."), "{u}");
            for comp in u.split('.') {
                assert!(
                    !comp.is_empty() && comp.bytes().all(|b| b.is_ascii_digit()),
                    "{u}"
                );
                assert!(comp == "0" || !comp.starts_with('0'), "{u}");
            }
        }
        assert_ne!(uid_2_25(1, "study"), uid_2_25(2, "study"));
        assert_ne!(uid_2_25(1, "study"), uid_2_25(1, "series/CT"));
        assert_eq!(DicomIdentity::synthetic(5), DicomIdentity::synthetic(5));
        assert_ne!(DicomIdentity::synthetic(5), DicomIdentity::synthetic(6));
    }

    #[test]
    fn identity_fits_vr_limits() {
        for seed in 0..50 {
            let id = DicomIdentity::synthetic(seed);
            assert!(id.patient_name.contains('^'));
            assert_eq!(id.patient_birth_date.len(), 8);
            assert_eq!(id.study_date.len(), 8);
            assert!(id.study_date > id.patient_birth_date);
            assert_eq!(id.patient_age.len(), 4);
            assert!(id.patient_id.starts_with("PID-") && id.patient_id.len() == 12);
            for sh in [
                &id.accession_number,
                &id.study_id,
                &id.station_name,
                &id.patient_telephone_numbers,
                &id.referring_physician_telephone,
                &id.requested_procedure_id,
                &id.performed_procedure_step_id,
            ] {
                assert!(sh.len() <= 16, "{sh}");
            }
            for t in [&id.study_time, &id.series_time, &id.acquisition_time] {
                assert_eq!(t.len(), 6);
                assert!(t.as_str() < "240000");
            }
            assert!(id.patient_address.len() <= 64 && id.is_ascii());
        }
    }

    impl DicomIdentity {
        fn is_ascii(&self) -> bool {
            format!("{self:?}").is_ascii()
        }
    }

    #[test]
    fn series_round_trips_through_dicom_object() {
        let g = test_geometry();
        let px = test_pixels(g.len());
        let id = DicomIdentity::synthetic(42);
        let sp = spec(&g, &px, &id);
        let dir = temp_dir("dicom-series");
        let paths = write_series(&dir, &sp).unwrap();
        assert_eq!(paths.len(), 3);
        assert!(paths[0].ends_with("IM00001.dcm") && paths[2].ends_with("IM00003.dcm"));
        let uids = SeriesUids::new(42, "CT");

        for (k, p) in paths.iter().enumerate() {
            let obj = dicom_object::open_file(p).unwrap();
            assert_eq!(obj.meta().transfer_syntax(), TRANSFER_SYNTAX_UID);
            assert_eq!(obj.meta().media_storage_sop_class_uid(), SOP_CLASS_UID);
            let sop = obj
                .element(tags::SOP_INSTANCE_UID)
                .unwrap()
                .to_str()
                .unwrap();
            assert_eq!(sop, sop_instance_uid(42, "CT", k));
            assert_eq!(obj.meta().media_storage_sop_instance_uid(), sop);
            let f = |tag| obj.element(tag).unwrap().to_multi_float64().unwrap();
            let int = |tag| obj.element(tag).unwrap().to_int::<i64>().unwrap();
            let st = |tag| obj.element(tag).unwrap().to_str().unwrap().to_string();
            assert_eq!(int(tags::ROWS), 4);
            assert_eq!(int(tags::COLUMNS), 5);
            assert_eq!(int(tags::INSTANCE_NUMBER), k as i64 + 1);
            let ipp = f(tags::IMAGE_POSITION_PATIENT);
            let want = [-123.456789, 45.678901, -987.654321 + 1.25 * k as f64];
            for a in 0..3 {
                assert!((ipp[a] - want[a]).abs() < 1e-6, "{ipp:?} vs {want:?}");
            }
            assert_eq!(
                f(tags::IMAGE_ORIENTATION_PATIENT),
                vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0]
            );
            assert_eq!(f(tags::PIXEL_SPACING), vec![0.8, 0.7]);
            assert_eq!(f(tags::SLICE_THICKNESS), vec![1.25]);
            assert_eq!(f(tags::SPACING_BETWEEN_SLICES), vec![1.25]);
            assert!((f(tags::SLICE_LOCATION)[0] - want[2]).abs() < 1e-6);
            assert_eq!(f(tags::RESCALE_INTERCEPT), vec![-1024.0]);
            assert_eq!(f(tags::RESCALE_SLOPE), vec![1.0]);
            assert_eq!(st(tags::RESCALE_TYPE), "HU");
            assert_eq!(int(tags::BITS_STORED), 12);
            assert_eq!(int(tags::HIGH_BIT), 11);
            assert_eq!(st(tags::STUDY_INSTANCE_UID), uids.study);
            assert_eq!(st(tags::SERIES_INSTANCE_UID), uids.series);
            assert_eq!(st(tags::FRAME_OF_REFERENCE_UID), uids.frame_of_reference);
            assert_eq!(st(tags::PATIENT_NAME), id.patient_name);
            assert_eq!(st(Tag(0x0009, 0x0010)), PRIVATE_CREATOR);
            assert_eq!(st(Tag(0x0009, 0x1001)), id.patient_name);
            let seq = obj.element(tags::REFERENCED_IMAGE_SEQUENCE).unwrap();
            let item = &seq.items().unwrap()[0];
            let r = item
                .element(tags::REFERENCED_SOP_INSTANCE_UID)
                .unwrap()
                .to_str()
                .unwrap();
            assert_eq!(r, uids.scout);
            let n = 20;
            let want_px: Vec<u8> = px[k * n..(k + 1) * n]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect();
            assert_eq!(
                obj.element(tags::PIXEL_DATA)
                    .unwrap()
                    .to_bytes()
                    .unwrap()
                    .as_ref(),
                &want_px[..]
            );
        }

        let first: Vec<Vec<u8>> = paths.iter().map(|p| std::fs::read(p).unwrap()).collect();
        let dir2 = temp_dir("dicom-series-again");
        let paths2 = write_series(&dir2, &sp).unwrap();
        let second: Vec<Vec<u8>> = paths2.iter().map(|p| std::fs::read(p).unwrap()).collect();
        assert_eq!(first, second);
        let _ = std::fs::remove_dir_all(&dir);
        let _ = std::fs::remove_dir_all(&dir2);
    }

    #[test]
    fn oblique_geometry_and_refusals() {
        let rot = crate::geom::rotation_deg(Vector3::new(0.2, 1.0, 0.1), 17.0).to_homogeneous();
        let mut m: Matrix4<f64> =
            rot * Matrix4::from_diagonal(&nalgebra::Vector4::new(0.7, 0.8, 1.25, 1.0));
        m[(0, 3)] = 10.0;
        m[(1, 3)] = -20.0;
        m[(2, 3)] = 30.0;
        let g = VolumeGeometry {
            dims: [5, 4, 3],
            lps_from_index: m,
        };
        let px = test_pixels(g.len());
        let id = DicomIdentity::synthetic(1);
        let dir = temp_dir("dicom-oblique");
        let paths = write_series(&dir, &spec(&g, &px, &id)).unwrap();
        let obj = dicom_object::open_file(&paths[2]).unwrap();
        let ipp = obj
            .element(tags::IMAGE_POSITION_PATIENT)
            .unwrap()
            .to_multi_float64()
            .unwrap();
        let want = g.index_to_lps([0.0, 0.0, 2.0]);
        for a in 0..3 {
            assert!((ipp[a] - want[a]).abs() < 1e-6);
        }
        let iop = obj
            .element(tags::IMAGE_ORIENTATION_PATIENT)
            .unwrap()
            .to_multi_float64()
            .unwrap();
        let (u0, u1) = (g.direction(0), g.direction(1));
        for a in 0..3 {
            assert!((iop[a] - u0[a]).abs() < 1e-9 && (iop[3 + a] - u1[a]).abs() < 1e-9);
        }
        let _ = std::fs::remove_dir_all(&dir);

        let mut bad_px = px.clone();
        bad_px[3] = 5000;
        let err = write_series(&dir, &spec(&g, &bad_px, &id)).unwrap_err();
        assert!(err.to_string().contains("12 bits"), "{err}");
        assert!(write_series(&dir, &spec(&g, &px[1..], &id)).is_err());
        let mut sheared = g.clone();
        sheared.lps_from_index[(0, 1)] += 0.3;
        let err = write_series(&dir, &spec(&sheared, &px, &id)).unwrap_err();
        assert!(err.to_string().contains("orthogonal"), "{err}");
        assert!(!dir.exists());
    }
}
