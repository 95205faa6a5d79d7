//! De-identification of DICOM files by the DICOM PS3.15 Annex E Basic Application Level
//! Confidentiality Profile: what `arthrocut deid IN_DIR OUT_DIR` runs.
//!
//! Every data set, and every item of every kept sequence in it (at any depth), goes through
//! the same rules:
//!
//! 1. private attributes (odd group) and group lengths are removed, and so are overlay
//!    (60xx) and curve (50xx) groups, whose bitmaps can carry burned-in text; attributes of
//!    unknown VR (UN) are removed;
//! 2. an attribute listed in [`BASIC_PROFILE`] (the rows of PS3.15 Table E.1-1) gets its
//!    [`Action`]: D dummy value, Z zero length, X removed, U UIDs replaced. Where the
//!    standard allows several actions the table keeps the strictest that leaves a CT or MR
//!    file valid: X for optional (Type 3) attributes, Z for Type 2 ones. A D sequence (e.g.
//!    PersonIdentificationCodeSequence, whose code items name a person) keeps its items
//!    with a dummy for every value in them; a U sequence keeps its items, cleaned by these
//!    rules. Three attributes outside the table that describe the equipment and the body
//!    part are never copied verbatim ([`equipment_rule`]): Manufacturer is written only as
//!    one of [`KNOWN_MANUFACTURERS`], BodyPartExamined only as one of [`KNOWN_BODY_PARTS`],
//!    ManufacturerModelName is emptied, and any other value of them is emptied;
//! 3. any other UID is replaced too, unless it names a class ([`CLASS_UID_ATTRIBUTES`]) or
//!    lies under the standard's root `1.2.840.10008.`;
//! 4. any other Code String (CS) attribute is emptied unless it is one of
//!    [`TECHNICAL_CS_ATTRIBUTES`] (Modality, ImageType, PhotometricInterpretation,
//!    PatientPosition, Laterality, …) and every value is a well-formed CS value: a CS value
//!    can hold a name as easily as a defined term;
//! 5. any other free-text, name, date or time attribute (VR AE, AS, DA, DT, LO, LT, PN, SH,
//!    ST, TM, UC, UR, UT) is emptied unless it is a technical attribute of
//!    [`SAFE_TEXT_ATTRIBUTES`]: every free-text field may hold PHI;
//! 6. the attributes of a code item ([`CODE_ITEM_ATTRIBUTES`]: CodeValue, CodingScheme…,
//!    CodeMeaning, …) are kept only in a technical code item: an item of one of
//!    [`TECHNICAL_CODE_SEQUENCES`] (anatomy, views, units, derivation, purpose of reference,
//!    CT phantom, segmented property) whose scheme is one of [`STANDARD_CODING_SCHEMES`] and
//!    whose code value and meaning are well formed. Everywhere else (codes of procedures,
//!    protocols, reasons, places, languages, or any sequence not listed, and any local
//!    coding scheme) they are emptied, since CodeValue (SH) and CodeMeaning (LO) are free
//!    text. Code sequences that the table lists (InstitutionCodeSequence,
//!    AdmittingDiagnosesCodeSequence, …) get their action first.
//!
//! What is kept as is: numbers (DS, IS, US, FL, …), pixel data and other binary values, the
//! technical CS and text attributes above, and the CodeMeaning of a technical code item
//! (the meaning of a standard code; a site could still type a name there, which the syntax
//! checks cannot see).
//!
//! A replaced UID is `2.25.` followed by the decimal value of the first 16 bytes of a
//! BLAKE3 keyed hash of the original ([`remap_uid`]): the same UID maps to the same
//! replacement in every file and every run with the same [`DeidKey`], so a series stays a
//! series, and without the key the mapping can be neither reversed nor recomputed. The file
//! meta group gets the new SOP Instance UID, arthrocut's implementation class and no
//! application entity titles; the preamble is written as zeros.
//!
//! Files whose BurnedInAnnotation (0028,0301) is anything but exactly one value `NO`
//! (`YES`, `yes`, `YES\NO`, an empty value, …; CS padding ignored) are refused: their
//! pixels may show the patient's identity, which no header rule removes. A file without
//! the attribute (Type 3 in most image IODs) is accepted.
//!
//! [`deid_folder`] applies [`deid_object`] to every DICOM file of a folder tree (found by
//! the `DICM` magic, not by name), writes each as `<new SeriesInstanceUID>/<new SOP Instance UID>.dcm` (input folder
//! and file names can hold PHI, so neither is copied) through a temporary file and a rename, and reports skipped and refused files without stopping.

use crate::fsio::write_atomic;
use std::collections::HashMap;
use std::ffi::OsString;
use std::fmt;
use std::io::Read as _;
use std::path::{Component, Path, PathBuf};
use std::sync::Mutex;

use dicom_core::header::Header as _;
use dicom_core::value::{C, DataSetSequence, Value};
use dicom_core::{DataElement, PrimitiveValue, Tag, VR};
use dicom_dictionary_std::tags;
use dicom_object::mem::InMemElement;
use dicom_object::{DefaultDicomObject, InMemDicomObject, OpenFileOptions};
use rayon::prelude::*;

use crate::error::{Error, IoContext, Result};

/// Environment variable read for the key when no key file is given.
pub const KEY_ENV_VAR: &str = "ARTHROCUT_DEID_KEY";
/// Fewest secret bytes a key file or [`KEY_ENV_VAR`] must hold.
pub const MIN_SECRET_BYTES: usize = 32;
/// BLAKE3 key-derivation context turning the secret into the UID key.
pub const KEY_CONTEXT: &str = "arthrocut deid uid v1";
/// Root of the standard's own UIDs (SOP classes, transfer syntaxes, …): never replaced.
pub const STANDARD_UID_ROOT: &str = "1.2.840.10008.";
/// Media Storage Directory Storage (DICOMDIR), a file-set index that is not de-identified.
pub const MEDIA_STORAGE_DIRECTORY_STORAGE: &str = "1.2.840.10008.1.3.10";
/// Value of DeidentificationMethod (0012,0063): the profile, then the tool (LO ≤ 64 each).
pub const DEIDENTIFICATION_METHOD: [&str; 2] = [
    "PS3.15 Annex E Basic Application Level Confidentiality Profile",
    concat!("arthrocut ", env!("CARGO_PKG_VERSION")),
];
/// Implementation Version Name written in the file meta of every output file.
pub const IMPLEMENTATION_VERSION_NAME: &str = "ARTHROCUT_DEID";

/// What the profile does to one attribute (PS3.15 E.1.1 action codes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Action {
    /// Replace with a dummy value valid for the VR; a sequence keeps its items, cleaned.
    D,
    /// Replace with a zero-length value (an empty sequence for SQ).
    Z,
    /// Remove.
    X,
    /// Replace every UID by its keyed `2.25.` replacement; a sequence keeps its items,
    /// cleaned, with the UIDs inside replaced (the standard's U*).
    U,
}

/// One row of [`BASIC_PROFILE`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ProfileRow {
    /// The attribute.
    pub tag: Tag,
    /// Its DICOM keyword.
    pub keyword: &'static str,
    /// The Basic Profile column of PS3.15 Table E.1-1, e.g. `X/Z/D`.
    pub standard: &'static str,
    /// The action arthrocut applies (one of those the standard allows).
    pub action: Action,
}

const fn row(
    group: u16,
    element: u16,
    keyword: &'static str,
    standard: &'static str,
    action: Action,
) -> ProfileRow {
    ProfileRow {
        tag: Tag(group, element),
        keyword,
        standard,
        action,
    }
}

use Action::{D, U, X, Z};

/// The attributes of PS3.15 Table E.1-1 (Basic Profile column), sorted by tag.
///
/// MediaStorageSOPInstanceUID (0002,0003) is listed for completeness; the file meta group
/// is handled by [`deid_object`] itself.
#[rustfmt::skip]
pub const BASIC_PROFILE: &[ProfileRow] = &[
    row(0x0002, 0x0003, "MediaStorageSOPInstanceUID", "U", U),
    row(0x0004, 0x1511, "ReferencedSOPInstanceUIDInFile", "U", U),
    row(0x0008, 0x0012, "InstanceCreationDate", "X/D", X),
    row(0x0008, 0x0013, "InstanceCreationTime", "X/Z/D", X),
    row(0x0008, 0x0014, "InstanceCreatorUID", "U", U),
    row(0x0008, 0x0015, "InstanceCoercionDateTime", "X", X),
    row(0x0008, 0x0018, "SOPInstanceUID", "U", U),
    row(0x0008, 0x0020, "StudyDate", "Z", Z),
    row(0x0008, 0x0021, "SeriesDate", "X/D", X),
    row(0x0008, 0x0022, "AcquisitionDate", "X/Z", X),
    row(0x0008, 0x0023, "ContentDate", "Z/D", Z),
    row(0x0008, 0x0024, "OverlayDate", "X", X),
    row(0x0008, 0x0025, "CurveDate", "X", X),
    row(0x0008, 0x002A, "AcquisitionDateTime", "X/D", X),
    row(0x0008, 0x0030, "StudyTime", "Z", Z),
    row(0x0008, 0x0031, "SeriesTime", "X/D", X),
    row(0x0008, 0x0032, "AcquisitionTime", "X/Z", X),
    row(0x0008, 0x0033, "ContentTime", "Z/D", Z),
    row(0x0008, 0x0034, "OverlayTime", "X", X),
    row(0x0008, 0x0035, "CurveTime", "X", X),
    row(0x0008, 0x0050, "AccessionNumber", "Z", Z),
    row(0x0008, 0x0058, "FailedSOPInstanceUIDList", "U", U),
    row(0x0008, 0x0080, "InstitutionName", "X/Z/D", X),
    row(0x0008, 0x0081, "InstitutionAddress", "X", X),
    row(0x0008, 0x0082, "InstitutionCodeSequence", "X/Z/D", X),
    row(0x0008, 0x0090, "ReferringPhysicianName", "Z", Z),
    row(0x0008, 0x0092, "ReferringPhysicianAddress", "X", X),
    row(0x0008, 0x0094, "ReferringPhysicianTelephoneNumbers", "X", X),
    row(0x0008, 0x0096, "ReferringPhysicianIdentificationSequence", "X", X),
    row(0x0008, 0x0201, "TimezoneOffsetFromUTC", "X", X),
    row(0x0008, 0x1010, "StationName", "X/Z/D", X),
    row(0x0008, 0x1030, "StudyDescription", "X", X),
    row(0x0008, 0x103E, "SeriesDescription", "X", X),
    row(0x0008, 0x1040, "InstitutionalDepartmentName", "X", X),
    row(0x0008, 0x1041, "InstitutionalDepartmentTypeCodeSequence", "X", X),
    row(0x0008, 0x1048, "PhysiciansOfRecord", "X", X),
    row(0x0008, 0x1049, "PhysiciansOfRecordIdentificationSequence", "X", X),
    row(0x0008, 0x1050, "PerformingPhysicianName", "X", X),
    row(0x0008, 0x1052, "PerformingPhysicianIdentificationSequence", "X", X),
    row(0x0008, 0x1060, "NameOfPhysiciansReadingStudy", "X", X),
    row(0x0008, 0x1062, "PhysiciansReadingStudyIdentificationSequence", "X", X),
    row(0x0008, 0x1070, "OperatorsName", "X/Z/D", X),
    row(0x0008, 0x1072, "OperatorIdentificationSequence", "X", X),
    row(0x0008, 0x1080, "AdmittingDiagnosesDescription", "X", X),
    row(0x0008, 0x1084, "AdmittingDiagnosesCodeSequence", "X", X),
    row(0x0008, 0x1110, "ReferencedStudySequence", "X/Z", X),
    row(0x0008, 0x1111, "ReferencedPerformedProcedureStepSequence", "X/Z/D", X),
    row(0x0008, 0x1120, "ReferencedPatientSequence", "X", X),
    row(0x0008, 0x1140, "ReferencedImageSequence", "X/Z/U*", U),
    row(0x0008, 0x1155, "ReferencedSOPInstanceUID", "U", U),
    row(0x0008, 0x1195, "TransactionUID", "U", U),
    row(0x0008, 0x2111, "DerivationDescription", "X", X),
    row(0x0008, 0x2112, "SourceImageSequence", "X/Z/U*", U),
    row(0x0008, 0x3010, "IrradiationEventUID", "U", U),
    row(0x0008, 0x4000, "IdentifyingComments", "X", X),
    row(0x0010, 0x0010, "PatientName", "Z", Z),
    row(0x0010, 0x0020, "PatientID", "Z", Z),
    row(0x0010, 0x0021, "IssuerOfPatientID", "X", X),
    row(0x0010, 0x0024, "IssuerOfPatientIDQualifiersSequence", "X", X),
    row(0x0010, 0x0030, "PatientBirthDate", "Z", Z),
    row(0x0010, 0x0032, "PatientBirthTime", "X", X),
    row(0x0010, 0x0033, "PatientBirthDateInAlternativeCalendar", "X", X),
    row(0x0010, 0x0034, "PatientDeathDateInAlternativeCalendar", "X", X),
    row(0x0010, 0x0035, "PatientAlternativeCalendar", "X", X),
    row(0x0010, 0x0040, "PatientSex", "Z", Z),
    row(0x0010, 0x0050, "PatientInsurancePlanCodeSequence", "X", X),
    row(0x0010, 0x0101, "PatientPrimaryLanguageCodeSequence", "X", X),
    row(0x0010, 0x0102, "PatientPrimaryLanguageModifierCodeSequence", "X", X),
    row(0x0010, 0x1000, "OtherPatientIDs", "X", X),
    row(0x0010, 0x1001, "OtherPatientNames", "X", X),
    row(0x0010, 0x1002, "OtherPatientIDsSequence", "X", X),
    row(0x0010, 0x1005, "PatientBirthName", "X", X),
    row(0x0010, 0x1010, "PatientAge", "X", X),
    row(0x0010, 0x1020, "PatientSize", "X", X),
    row(0x0010, 0x1030, "PatientWeight", "X", X),
    row(0x0010, 0x1040, "PatientAddress", "X", X),
    row(0x0010, 0x1050, "InsurancePlanIdentification", "X", X),
    row(0x0010, 0x1060, "PatientMotherBirthName", "X", X),
    row(0x0010, 0x1080, "MilitaryRank", "X", X),
    row(0x0010, 0x1081, "BranchOfService", "X", X),
    row(0x0010, 0x1090, "MedicalRecordLocator", "X", X),
    row(0x0010, 0x1100, "ReferencedPatientPhotoSequence", "X", X),
    row(0x0010, 0x2000, "MedicalAlerts", "X", X),
    row(0x0010, 0x2110, "Allergies", "X", X),
    row(0x0010, 0x2150, "CountryOfResidence", "X", X),
    row(0x0010, 0x2152, "RegionOfResidence", "X", X),
    row(0x0010, 0x2154, "PatientTelephoneNumbers", "X", X),
    row(0x0010, 0x2155, "PatientTelecomInformation", "X", X),
    row(0x0010, 0x2160, "EthnicGroup", "X", X),
    row(0x0010, 0x2180, "Occupation", "X", X),
    row(0x0010, 0x21A0, "SmokingStatus", "X", X),
    row(0x0010, 0x21B0, "AdditionalPatientHistory", "X", X),
    row(0x0010, 0x21C0, "PregnancyStatus", "X", X),
    row(0x0010, 0x21D0, "LastMenstrualDate", "X", X),
    row(0x0010, 0x21F0, "PatientReligiousPreference", "X", X),
    row(0x0010, 0x2203, "PatientSexNeutered", "X/Z", X),
    row(0x0010, 0x2297, "ResponsiblePerson", "X", X),
    row(0x0010, 0x2299, "ResponsibleOrganization", "X", X),
    row(0x0010, 0x4000, "PatientComments", "X", X),
    row(0x0018, 0x1000, "DeviceSerialNumber", "X/Z/D", X),
    row(0x0018, 0x1002, "DeviceUID", "U", U),
    row(0x0018, 0x1004, "PlateID", "X", X),
    row(0x0018, 0x1005, "GeneratorID", "X", X),
    row(0x0018, 0x1007, "CassetteID", "X", X),
    row(0x0018, 0x1008, "GantryID", "X", X),
    row(0x0018, 0x1009, "UniqueDeviceIdentifier", "X", X),
    row(0x0018, 0x100A, "UDISequence", "X", X),
    row(0x0018, 0x1010, "SecondaryCaptureDeviceID", "X", X),
    row(0x0018, 0x1012, "DateOfSecondaryCapture", "X", X),
    row(0x0018, 0x1014, "TimeOfSecondaryCapture", "X", X),
    row(0x0018, 0x1030, "ProtocolName", "X/D", X),
    row(0x0018, 0x1200, "DateOfLastCalibration", "X", X),
    row(0x0018, 0x1201, "TimeOfLastCalibration", "X", X),
    row(0x0018, 0x1400, "AcquisitionDeviceProcessingDescription", "X/D", X),
    row(0x0018, 0x4000, "AcquisitionComments", "X", X),
    row(0x0018, 0x700A, "DetectorID", "X/D", X),
    row(0x0018, 0x700C, "DateOfLastDetectorCalibration", "X", X),
    row(0x0018, 0x700E, "TimeOfLastDetectorCalibration", "X", X),
    row(0x0018, 0x9424, "AcquisitionProtocolDescription", "X", X),
    row(0x0018, 0xA003, "ContributionDescription", "X", X),
    row(0x0020, 0x000D, "StudyInstanceUID", "U", U),
    row(0x0020, 0x000E, "SeriesInstanceUID", "U", U),
    row(0x0020, 0x0010, "StudyID", "Z", Z),
    row(0x0020, 0x0052, "FrameOfReferenceUID", "U", U),
    row(0x0020, 0x0200, "SynchronizationFrameOfReferenceUID", "U", U),
    row(0x0020, 0x3401, "ModifyingDeviceID", "X", X),
    row(0x0020, 0x3404, "ModifyingDeviceManufacturer", "X", X),
    row(0x0020, 0x3406, "ModifiedImageDescription", "X", X),
    row(0x0020, 0x4000, "ImageComments", "X", X),
    row(0x0020, 0x9158, "FrameComments", "X", X),
    row(0x0020, 0x9161, "ConcatenationUID", "U", U),
    row(0x0020, 0x9164, "DimensionOrganizationUID", "U", U),
    row(0x0028, 0x1199, "PaletteColorLookupTableUID", "U", U),
    row(0x0028, 0x1214, "LargePaletteColorLookupTableUID", "U", U),
    row(0x0028, 0x4000, "ImagePresentationComments", "X", X),
    row(0x0032, 0x0012, "StudyIDIssuer", "X", X),
    row(0x0032, 0x1020, "ScheduledStudyLocation", "X", X),
    row(0x0032, 0x1021, "ScheduledStudyLocationAETitle", "X", X),
    row(0x0032, 0x1030, "ReasonForStudy", "X", X),
    row(0x0032, 0x1032, "RequestingPhysician", "X", X),
    row(0x0032, 0x1033, "RequestingService", "X", X),
    row(0x0032, 0x1060, "RequestedProcedureDescription", "X/Z", X),
    row(0x0032, 0x1070, "RequestedContrastAgent", "X", X),
    row(0x0032, 0x4000, "StudyComments", "X", X),
    row(0x0038, 0x0004, "ReferencedPatientAliasSequence", "X", X),
    row(0x0038, 0x0010, "AdmissionID", "X", X),
    row(0x0038, 0x0011, "IssuerOfAdmissionID", "X", X),
    row(0x0038, 0x0014, "IssuerOfAdmissionIDSequence", "X", X),
    row(0x0038, 0x001E, "ScheduledPatientInstitutionResidence", "X", X),
    row(0x0038, 0x0020, "AdmittingDate", "X", X),
    row(0x0038, 0x0021, "AdmittingTime", "X", X),
    row(0x0038, 0x0040, "DischargeDiagnosisDescription", "X", X),
    row(0x0038, 0x0050, "SpecialNeeds", "X", X),
    row(0x0038, 0x0060, "ServiceEpisodeID", "X", X),
    row(0x0038, 0x0061, "IssuerOfServiceEpisodeID", "X", X),
    row(0x0038, 0x0062, "ServiceEpisodeDescription", "X", X),
    row(0x0038, 0x0064, "IssuerOfServiceEpisodeIDSequence", "X", X),
    row(0x0038, 0x0300, "CurrentPatientLocation", "X", X),
    row(0x0038, 0x0500, "PatientState", "X", X),
    row(0x0038, 0x4000, "VisitComments", "X", X),
    row(0x0040, 0x0001, "ScheduledStationAETitle", "X", X),
    row(0x0040, 0x0002, "ScheduledProcedureStepStartDate", "X", X),
    row(0x0040, 0x0003, "ScheduledProcedureStepStartTime", "X", X),
    row(0x0040, 0x0004, "ScheduledProcedureStepEndDate", "X", X),
    row(0x0040, 0x0005, "ScheduledProcedureStepEndTime", "X", X),
    row(0x0040, 0x0006, "ScheduledPerformingPhysicianName", "X", X),
    row(0x0040, 0x0007, "ScheduledProcedureStepDescription", "X", X),
    row(0x0040, 0x000B, "ScheduledPerformingPhysicianIdentificationSequence", "X", X),
    row(0x0040, 0x0010, "ScheduledStationName", "X", X),
    row(0x0040, 0x0011, "ScheduledProcedureStepLocation", "X", X),
    row(0x0040, 0x0012, "PreMedication", "X", X),
    row(0x0040, 0x0241, "PerformedStationAETitle", "X", X),
    row(0x0040, 0x0242, "PerformedStationName", "X", X),
    row(0x0040, 0x0243, "PerformedLocation", "X", X),
    row(0x0040, 0x0244, "PerformedProcedureStepStartDate", "X", X),
    row(0x0040, 0x0245, "PerformedProcedureStepStartTime", "X", X),
    row(0x0040, 0x0250, "PerformedProcedureStepEndDate", "X", X),
    row(0x0040, 0x0251, "PerformedProcedureStepEndTime", "X", X),
    row(0x0040, 0x0253, "PerformedProcedureStepID", "X", X),
    row(0x0040, 0x0254, "PerformedProcedureStepDescription", "X", X),
    row(0x0040, 0x0275, "RequestAttributesSequence", "X", X),
    row(0x0040, 0x0280, "CommentsOnThePerformedProcedureStep", "X", X),
    row(0x0040, 0x0555, "AcquisitionContextSequence", "X", X),
    row(0x0040, 0x1001, "RequestedProcedureID", "X", X),
    row(0x0040, 0x1002, "ReasonForTheRequestedProcedure", "X", X),
    row(0x0040, 0x1004, "PatientTransportArrangements", "X", X),
    row(0x0040, 0x1005, "RequestedProcedureLocation", "X", X),
    row(0x0040, 0x1010, "NamesOfIntendedRecipientsOfResults", "X", X),
    row(0x0040, 0x1011, "IntendedRecipientsOfResultsIdentificationSequence", "X", X),
    row(0x0040, 0x1101, "PersonIdentificationCodeSequence", "D", D),
    row(0x0040, 0x1102, "PersonAddress", "X", X),
    row(0x0040, 0x1103, "PersonTelephoneNumbers", "X", X),
    row(0x0040, 0x1104, "PersonTelecomInformation", "X", X),
    row(0x0040, 0x1400, "RequestedProcedureComments", "X", X),
    row(0x0040, 0x2001, "ReasonForTheImagingServiceRequest", "X", X),
    row(0x0040, 0x2008, "OrderEnteredBy", "X", X),
    row(0x0040, 0x2009, "OrderEntererLocation", "X", X),
    row(0x0040, 0x2010, "OrderCallbackPhoneNumber", "X", X),
    row(0x0040, 0x2011, "OrderCallbackTelecomInformation", "X", X),
    row(0x0040, 0x2016, "PlacerOrderNumberImagingServiceRequest", "Z", Z),
    row(0x0040, 0x2017, "FillerOrderNumberImagingServiceRequest", "Z", Z),
    row(0x0040, 0x2400, "ImagingServiceRequestComments", "X", X),
    row(0x0040, 0x3001, "ConfidentialityConstraintOnPatientDataDescription", "X", X),
    row(0x0040, 0x4023, "ReferencedGeneralPurposeScheduledProcedureStepTransactionUID", "U", U),
    row(0x0040, 0x4025, "ScheduledStationNameCodeSequence", "X", X),
    row(0x0040, 0x4027, "ScheduledStationGeographicLocationCodeSequence", "X", X),
    row(0x0040, 0x4028, "PerformedStationNameCodeSequence", "X", X),
    row(0x0040, 0x4030, "PerformedStationGeographicLocationCodeSequence", "X", X),
    row(0x0040, 0x4034, "ScheduledHumanPerformersSequence", "X", X),
    row(0x0040, 0x4035, "ActualHumanPerformersSequence", "X", X),
    row(0x0040, 0x4036, "HumanPerformerOrganization", "X", X),
    row(0x0040, 0x4037, "HumanPerformerName", "X", X),
    row(0x0040, 0x4050, "PerformedProcedureStepStartDateTime", "X", X),
    row(0x0040, 0x4051, "PerformedProcedureStepEndDateTime", "X", X),
    row(0x0040, 0xA027, "VerifyingOrganization", "X", X),
    row(0x0040, 0xA030, "VerificationDateTime", "D", D),
    row(0x0040, 0xA073, "VerifyingObserverSequence", "D", D),
    row(0x0040, 0xA075, "VerifyingObserverName", "D", D),
    row(0x0040, 0xA078, "AuthorObserverSequence", "X", X),
    row(0x0040, 0xA07A, "ParticipantSequence", "X", X),
    row(0x0040, 0xA07C, "CustodialOrganizationSequence", "X", X),
    row(0x0040, 0xA088, "VerifyingObserverIdentificationCodeSequence", "Z", Z),
    row(0x0040, 0xA120, "DateTime", "D", D),
    row(0x0040, 0xA121, "Date", "D", D),
    row(0x0040, 0xA122, "Time", "D", D),
    row(0x0040, 0xA123, "PersonName", "D", D),
    row(0x0040, 0xA124, "UID", "U", U),
    row(0x0040, 0xA160, "TextValue", "X", X),
    row(0x0040, 0xA730, "ContentSequence", "X", X),
    row(0x0040, 0xDB0C, "TemplateExtensionOrganizationUID", "U", U),
    row(0x0040, 0xDB0D, "TemplateExtensionCreatorUID", "U", U),
    row(0x0050, 0x0020, "DeviceDescription", "X", X),
    row(0x0070, 0x0001, "GraphicAnnotationSequence", "D", D),
    row(0x0070, 0x0084, "ContentCreatorName", "Z", Z),
    row(0x0070, 0x0086, "ContentCreatorIdentificationCodeSequence", "X", X),
    row(0x0070, 0x031A, "FiducialUID", "U", U),
    row(0x0088, 0x0140, "StorageMediaFileSetUID", "U", U),
    row(0x0088, 0x0200, "IconImageSequence", "X", X),
    row(0x0088, 0x0904, "TopicTitle", "X", X),
    row(0x0088, 0x0906, "TopicSubject", "X", X),
    row(0x0088, 0x0910, "TopicAuthor", "X", X),
    row(0x0088, 0x0912, "TopicKeywords", "X", X),
    row(0x0400, 0x0100, "DigitalSignatureUID", "X", X),
    row(0x0400, 0x0402, "ReferencedDigitalSignatureSequence", "X", X),
    row(0x0400, 0x0403, "ReferencedSOPInstanceMACSequence", "X", X),
    row(0x0400, 0x0404, "MAC", "X", X),
    row(0x0400, 0x0550, "ModifiedAttributesSequence", "X", X),
    row(0x0400, 0x0561, "OriginalAttributesSequence", "X", X),
    row(0x2030, 0x0020, "TextString", "X", X),
    row(0x3006, 0x0024, "ReferencedFrameOfReferenceUID", "U", U),
    row(0x3006, 0x00C2, "RelatedFrameOfReferenceUID", "U", U),
    row(0x300A, 0x0013, "DoseReferenceUID", "U", U),
    row(0x300E, 0x0008, "ReviewerName", "X/Z", X),
    row(0x4000, 0x0010, "Arbitrary", "X", X),
    row(0x4000, 0x4000, "TextComments", "X", X),
    row(0x4008, 0x0042, "ResultsIDIssuer", "X", X),
    row(0x4008, 0x0102, "InterpretationRecorder", "X", X),
    row(0x4008, 0x010A, "InterpretationTranscriber", "X", X),
    row(0x4008, 0x010B, "InterpretationText", "X", X),
    row(0x4008, 0x010C, "InterpretationAuthor", "X", X),
    row(0x4008, 0x0111, "InterpretationApproverSequence", "X", X),
    row(0x4008, 0x0114, "PhysicianApprovingInterpretation", "X", X),
    row(0x4008, 0x0115, "InterpretationDiagnosisDescription", "X", X),
    row(0x4008, 0x0118, "ResultsDistributionListSequence", "X", X),
    row(0x4008, 0x0119, "DistributionName", "X", X),
    row(0x4008, 0x011A, "DistributionAddress", "X", X),
    row(0x4008, 0x0202, "InterpretationIDIssuer", "X", X),
    row(0x4008, 0x0300, "Impressions", "X", X),
    row(0x4008, 0x4000, "ResultsComments", "X", X),
    row(0xFFFA, 0xFFFA, "DigitalSignaturesSequence", "X", X),
    row(0xFFFC, 0xFFFC, "DataSetTrailingPadding", "X", X),
];

/// Free-text attributes kept by rule 5: technical descriptions of the acquisition and the
/// image. Coded concepts are kept only in technical code items (rule 6), and Manufacturer,
/// ManufacturerModelName and BodyPartExamined follow rule 2 ([`equipment_rule`]).
pub const SAFE_TEXT_ATTRIBUTES: &[Tag] = &[
    tags::SEQUENCE_NAME,
    tags::CONVOLUTION_KERNEL,
    tags::FILTER_TYPE,
    tags::RECEIVE_COIL_NAME,
    tags::TRANSMIT_COIL_NAME,
    tags::PULSE_SEQUENCE_NAME,
    tags::POSITION_REFERENCE_INDICATOR,
    tags::WINDOW_CENTER_WIDTH_EXPLANATION,
    tags::RESCALE_TYPE,
    tags::LUT_EXPLANATION,
];

/// Code String (CS) attributes kept by rule 4, when every value is a well-formed CS value
/// (at most 16 of `A`–`Z`, `0`–`9`, space and `_`): flags and enumerated or defined terms
/// describing the acquisition, the pixels and the de-identification. Any other CS attribute
/// is emptied, since nothing stops a writer from putting a name or a note into a CS value.
pub const TECHNICAL_CS_ATTRIBUTES: &[Tag] = &[
    tags::SPECIFIC_CHARACTER_SET,
    tags::IMAGE_TYPE,
    tags::MODALITY,
    tags::CONVERSION_TYPE,
    tags::PRESENTATION_INTENT_TYPE,
    tags::FRAME_TYPE,
    tags::PIXEL_PRESENTATION,
    tags::VOLUMETRIC_PROPERTIES,
    tags::VOLUME_BASED_CALCULATION_TECHNIQUE,
    tags::COMPLEX_IMAGE_COMPONENT,
    tags::ACQUISITION_CONTRAST,
    tags::SCANNING_SEQUENCE,
    tags::SEQUENCE_VARIANT,
    tags::SCAN_OPTIONS,
    tags::MR_ACQUISITION_TYPE,
    tags::ROTATION_DIRECTION,
    tags::PATIENT_POSITION,
    tags::CONTENT_QUALIFICATION,
    tags::ACQUISITION_TYPE,
    tags::EXPOSURE_MODULATION_TYPE,
    tags::PATIENT_ORIENTATION,
    tags::LATERALITY,
    tags::IMAGE_LATERALITY,
    tags::FRAME_LATERALITY,
    tags::ANATOMICAL_ORIENTATION_TYPE,
    tags::PHOTOMETRIC_INTERPRETATION,
    tags::PIXEL_INTENSITY_RELATIONSHIP,
    tags::VOILUT_FUNCTION,
    tags::QUALITY_CONTROL_IMAGE,
    tags::BURNED_IN_ANNOTATION,
    tags::RECOGNIZABLE_VISUAL_FEATURES,
    tags::LOSSY_IMAGE_COMPRESSION,
    tags::LOSSY_IMAGE_COMPRESSION_METHOD,
    tags::SPATIAL_LOCATIONS_PRESERVED,
    tags::PIXEL_SPACING_CALIBRATION_TYPE,
    tags::PRESENTATION_LUT_SHAPE,
    tags::SEGMENTATION_TYPE,
    tags::PATIENT_IDENTITY_REMOVED,
    tags::LONGITUDINAL_TEMPORAL_INFORMATION_MODIFIED,
];

/// Sequences whose items are technical code items (rule 6): anatomy, views and
/// orientations, units, derivation and reference purposes, CT phantoms and segmented
/// properties. Codes that name people, places, organizations, languages, procedures,
/// diagnoses or reasons are not among them: their items are cleaned like any other item.
pub const TECHNICAL_CODE_SEQUENCES: &[Tag] = &[
    tags::ANATOMIC_REGION_SEQUENCE,
    tags::ANATOMIC_REGION_MODIFIER_SEQUENCE,
    tags::PRIMARY_ANATOMIC_STRUCTURE_SEQUENCE,
    tags::PRIMARY_ANATOMIC_STRUCTURE_MODIFIER_SEQUENCE,
    tags::PURPOSE_OF_REFERENCE_CODE_SEQUENCE,
    tags::DERIVATION_CODE_SEQUENCE,
    tags::MEASUREMENT_UNITS_CODE_SEQUENCE,
    tags::CTDI_PHANTOM_TYPE_CODE_SEQUENCE,
    tags::VIEW_CODE_SEQUENCE,
    tags::VIEW_MODIFIER_CODE_SEQUENCE,
    tags::PATIENT_ORIENTATION_CODE_SEQUENCE,
    tags::PATIENT_ORIENTATION_MODIFIER_CODE_SEQUENCE,
    tags::PATIENT_GANTRY_RELATIONSHIP_CODE_SEQUENCE,
    tags::SEGMENTED_PROPERTY_CATEGORY_CODE_SEQUENCE,
    tags::SEGMENTED_PROPERTY_TYPE_CODE_SEQUENCE,
    tags::SEGMENTED_PROPERTY_TYPE_MODIFIER_CODE_SEQUENCE,
];

/// Coding schemes of a technical code item (rule 6): DICOM, SNOMED CT (and its SRT
/// predecessor), LOINC, UCUM, FMA, RadLex, NCI Thesaurus. Local schemes (`99…`, `L`) can
/// define any code, so their items are cleaned.
pub const STANDARD_CODING_SCHEMES: &[&str] =
    &["DCM", "SCT", "SRT", "LN", "UCUM", "FMA", "RADLEX", "NCIt"];

/// The attributes of a code item (Code Sequence Macro, PS3.3 Table 8.8-1) kept in a
/// technical code item and emptied in any other item (rule 6). LongCodeValue,
/// URNCodeValue, MappingResourceName and the context group versions are not kept anywhere.
pub const CODE_ITEM_ATTRIBUTES: &[Tag] = &[
    tags::CODE_VALUE,
    tags::CODING_SCHEME_DESIGNATOR,
    tags::CODING_SCHEME_VERSION,
    tags::CODE_MEANING,
    tags::MAPPING_RESOURCE,
    tags::CONTEXT_IDENTIFIER,
    tags::CONTEXT_GROUP_EXTENSION_FLAG,
];

/// Manufacturer (0008,0070) values written out by rule 2, in this spelling, when the input
/// names one of them (ignoring case and padding): makers of imaging equipment. Any other
/// value is emptied (the attribute is Type 2): a free-text field is not copied.
pub const KNOWN_MANUFACTURERS: &[&str] = &[
    "SIEMENS",
    "Siemens Healthineers",
    "GE MEDICAL SYSTEMS",
    "GE Healthcare",
    "Philips",
    "Philips Medical Systems",
    "Philips Healthcare",
    "TOSHIBA",
    "Canon Medical Systems",
    "FUJIFILM Corporation",
    "Hitachi Medical Corporation",
    "Hologic",
    "Carestream Health",
    "Agfa",
    "United Imaging Healthcare",
    "Planmeca",
    "Stryker",
    "Brainlab",
];

/// BodyPartExamined (0018,0015) values kept by rule 2: the PS3.16 Annex L defined terms
/// for the lower limb. Any other value is emptied.
pub const KNOWN_BODY_PARTS: &[&str] = &[
    "KNEE",
    "LEG",
    "LOWER LIMB",
    "EXTREMITY",
    "HIP",
    "FEMUR",
    "TIBIA",
    "FIBULA",
    "PATELLA",
    "ANKLE",
    "FOOT",
];

/// UID attributes naming a class or a transfer syntax rather than an instance: kept as they
/// are (rule 3), even when the class is a private one outside [`STANDARD_UID_ROOT`].
pub const CLASS_UID_ATTRIBUTES: &[Tag] = &[
    tags::AFFECTED_SOP_CLASS_UID,
    tags::REQUESTED_SOP_CLASS_UID,
    tags::REFERENCED_SOP_CLASS_UID_IN_FILE,
    tags::REFERENCED_TRANSFER_SYNTAX_UID_IN_FILE,
    tags::SOP_CLASS_UID,
    tags::RELATED_GENERAL_SOP_CLASS_UID,
    tags::ORIGINAL_SPECIALIZED_SOP_CLASS_UID,
    tags::SOP_CLASSES_IN_STUDY,
    tags::CODING_SCHEME_UID,
    tags::MAPPING_RESOURCE_UID,
    tags::REFERENCED_SOP_CLASS_UID,
];

/// VRs whose values are names, free text, dates or times (rule 4).
const FREE_TEXT_VRS: &[VR] = &[
    VR::AE,
    VR::AS,
    VR::DA,
    VR::DT,
    VR::LO,
    VR::LT,
    VR::PN,
    VR::SH,
    VR::ST,
    VR::TM,
    VR::UC,
    VR::UR,
    VR::UT,
];

/// The profile's action for `tag`, if Table E.1-1 lists it.
pub fn profile_action(tag: Tag) -> Option<Action> {
    BASIC_PROFILE
        .binary_search_by_key(&tag, |r| r.tag)
        .ok()
        .map(|i| BASIC_PROFILE[i].action)
}

/// The secret that keys the UID mapping: 32 bytes derived with BLAKE3 from at least
/// [`MIN_SECRET_BYTES`] secret bytes. `Debug` does not show it.
#[derive(Clone, PartialEq, Eq)]
pub struct DeidKey([u8; 32]);

impl fmt::Debug for DeidKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("DeidKey(<secret>)")
    }
}

impl DeidKey {
    /// The key for `secret` (at least [`MIN_SECRET_BYTES`] bytes), derived with
    /// `blake3::derive_key(`[`KEY_CONTEXT`]`, secret)`.
    pub fn from_secret(secret: &[u8]) -> Result<Self> {
        if secret.len() < MIN_SECRET_BYTES {
            return Err(Error::Config(format!(
                "a de-identification secret needs at least {MIN_SECRET_BYTES} bytes, got {}",
                secret.len()
            )));
        }
        Ok(DeidKey(blake3::derive_key(KEY_CONTEXT, secret)))
    }

    /// The key from the whole content of `path` (at least [`MIN_SECRET_BYTES`] bytes).
    pub fn from_key_file(path: &Path) -> Result<Self> {
        let secret = std::fs::read(path).at(path)?;
        if secret.len() < MIN_SECRET_BYTES {
            return Err(Error::invalid(
                path,
                format!(
                    "key file holds {} bytes; it needs at least {MIN_SECRET_BYTES} secret bytes \
                     (e.g. `head -c 32 /dev/urandom > {}`)",
                    secret.len(),
                    path.display()
                ),
            ));
        }
        Self::from_secret(&secret)
    }

    /// The key from `key_file` if given, else from the environment variable
    /// [`KEY_ENV_VAR`]; with neither, an error: a built-in default key would let anyone
    /// with arthrocut recompute the UID mapping.
    pub fn resolve(key_file: Option<&Path>) -> Result<Self> {
        Self::resolve_from(key_file, std::env::var_os(KEY_ENV_VAR))
    }

    /// [`DeidKey::resolve`] with the environment variable's value passed in.
    pub fn resolve_from(key_file: Option<&Path>, env_value: Option<OsString>) -> Result<Self> {
        if let Some(path) = key_file {
            return Self::from_key_file(path);
        }
        let Some(value) = env_value else {
            return Err(Error::Config(format!(
                "no de-identification key: pass --key-file PATH (a file of at least \
                 {MIN_SECRET_BYTES} secret bytes) or set {KEY_ENV_VAR}; arthrocut has no \
                 default key because anyone holding it could recompute the UID mapping"
            )));
        };
        let value = value
            .into_string()
            .map_err(|_| Error::Config(format!("{KEY_ENV_VAR} is not valid UTF-8")))?;
        Self::from_secret(value.as_bytes())
            .map_err(|e| Error::Config(format!("{KEY_ENV_VAR}: {e}")))
    }
}

/// What [`deid_object`] and [`deid_folder`] need.
#[derive(Debug, Clone)]
pub struct DeidOptions {
    /// Key of the UID mapping.
    pub key: DeidKey,
    /// Written into PatientName and PatientID (at any depth) instead of an empty value:
    /// 1–64 ASCII letters, digits, `-`, `_` or `.`.
    pub patient_pseudonym: Option<String>,
}

impl DeidOptions {
    /// Options with `key` and no pseudonym.
    pub fn new(key: DeidKey) -> Self {
        DeidOptions {
            key,
            patient_pseudonym: None,
        }
    }

    /// Checks the pseudonym.
    pub fn validate(&self) -> Result<()> {
        if let Some(p) = &self.patient_pseudonym {
            let ok = (1..=64).contains(&p.len())
                && p.bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b"-_.".contains(&b));
            if !ok {
                return Err(Error::Config(format!(
                    "pseudonym {p:?}: use 1 to 64 ASCII letters, digits, '-', '_' or '.'"
                )));
            }
        }
        Ok(())
    }
}

/// How many attributes each rule touched, summed over data sets and sequence items.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DeidCounts {
    /// Removed by an X action, or as a group length, overlay or curve attribute.
    pub removed: usize,
    /// Emptied by a Z action.
    pub emptied: usize,
    /// Given a dummy value (or the pseudonym) by a D action.
    pub dummied: usize,
    /// UID values replaced (a multi-valued attribute counts once per value).
    pub uids_replaced: usize,
    /// Private attributes removed.
    pub private_removed: usize,
    /// Free-text, name, date and time attributes outside the table emptied by rule 4.
    pub free_text_emptied: usize,
    /// Attributes of unknown VR (UN) removed.
    pub unknown_removed: usize,
}

impl DeidCounts {
    /// Adds `other` to `self`.
    pub fn add(&mut self, other: &DeidCounts) {
        self.removed += other.removed;
        self.emptied += other.emptied;
        self.dummied += other.dummied;
        self.uids_replaced += other.uids_replaced;
        self.private_removed += other.private_removed;
        self.free_text_emptied += other.free_text_emptied;
        self.unknown_removed += other.unknown_removed;
    }
}

/// The outcome of de-identifying one object.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DeidReport {
    /// The new SOP Instance UID (also in the file meta).
    pub sop_instance_uid: String,
    /// What was changed.
    pub counts: DeidCounts,
}

/// The outcome of [`deid_folder`].
#[derive(Debug, Default)]
pub struct DeidSummary {
    /// Output files written, in input order.
    pub written: Vec<PathBuf>,
    /// Files without the DICOM magic, not copied.
    pub skipped_non_dicom: usize,
    /// DICOMDIR files (file-set indexes), not copied: make a new one from the output.
    pub skipped_dicomdir: usize,
    /// Files refused, one error each naming the file (and the tag where there is one).
    pub refused: Vec<Error>,
    /// Changes summed over the written files.
    pub counts: DeidCounts,
}

/// The keyed replacement of `uid`: `2.25.` and the decimal value of the first 16 bytes
/// (big-endian) of `blake3::keyed_hash(key, uid)`, at most 44 characters. Trailing NUL and
/// space padding is ignored; an empty value and UIDs under [`STANDARD_UID_ROOT`] are
/// returned unchanged.
pub fn remap_uid(key: &DeidKey, uid: &str) -> String {
    let uid = uid.trim_end_matches(['\0', ' ']).trim_start();
    if uid.is_empty() || uid.starts_with(STANDARD_UID_ROOT) {
        return uid.to_string();
    }
    let hash = blake3::keyed_hash(&key.0, uid.as_bytes());
    let mut first = [0u8; 16];
    first.copy_from_slice(&hash.as_bytes()[..16]);
    format!("2.25.{}", u128::from_be_bytes(first))
}

/// arthrocut's Implementation Class UID, written into the file meta of every output.
pub fn implementation_class_uid() -> String {
    let hash = blake3::hash(b"arthrocut deid implementation class");
    let mut first = [0u8; 16];
    first.copy_from_slice(&hash.as_bytes()[..16]);
    format!("2.25.{}", u128::from_be_bytes(first))
}

fn tag_record(tag: Tag) -> String {
    format!("tag {tag}")
}

/// `Ok` when BurnedInAnnotation holds exactly one value, `NO` (CS padding, leading or
/// trailing spaces and trailing NULs, ignored); otherwise a description of what it holds.
/// `YES`, `yes`, `no`, an empty value, several values (`YES\NO`, `NO\NO`) and a value
/// that is not text all fail: only an explicit NO says the pixels carry no text.
fn burned_in_annotation_is_no(e: &InMemElement) -> std::result::Result<(), String> {
    if e.vr() != VR::CS {
        return Err(format!("of VR {:?} instead of CS", e.vr()));
    }
    let values = match e.value() {
        Value::Primitive(PrimitiveValue::Empty) => return Err("empty".to_string()),
        Value::Primitive(p @ (PrimitiveValue::Str(_) | PrimitiveValue::Strs(_))) => {
            p.to_multi_str()
        }
        _ => return Err("not a text value".to_string()),
    };
    let shown: Vec<String> = values
        .iter()
        .map(|v| {
            v.chars()
                .take(16)
                .collect::<String>()
                .escape_debug()
                .to_string()
        })
        .collect();
    match values.as_ref() {
        [v] if v.trim_end_matches(['\0', ' ']).trim_start_matches(' ') == "NO" => Ok(()),
        [] => Err("empty".to_string()),
        [_] => Err(format!("\"{}\"", shown[0])),
        _ => Err(format!(
            "{} values (\"{}\")",
            values.len(),
            shown.join("\\")
        )),
    }
}

/// De-identifies `obj` in place; `source` names the file in errors.
///
/// Refuses (without changing `obj`) a BurnedInAnnotation other than exactly `NO` (see
/// [`burned_in_annotation_is_no`]; an absent one is accepted), DICOMDIR file-set indexes
/// and objects without a SOPInstanceUID. Afterwards PatientIdentityRemoved is `YES`,
/// DeidentificationMethod and its code sequence (113100, DCM) are set,
/// LongitudinalTemporalInformationModified is `REMOVED`, and the file meta carries the new
/// SOP Instance UID.
pub fn deid_object(
    obj: &mut DefaultDicomObject,
    source: &Path,
    opts: &DeidOptions,
) -> Result<DeidReport> {
    opts.validate()?;
    if let Some(e) = obj.get(tags::BURNED_IN_ANNOTATION)
        && let Err(found) = burned_in_annotation_is_no(e)
    {
        return Err(Error::at_record(
            source,
            tag_record(tags::BURNED_IN_ANNOTATION),
            format!(
                "BurnedInAnnotation is {found}, not NO: the pixels may show the patient's \
                 identity, which header de-identification cannot remove; refused"
            ),
        ));
    }
    if obj.meta().media_storage_sop_class_uid() == MEDIA_STORAGE_DIRECTORY_STORAGE {
        return Err(Error::at_record(
            source,
            "tag (0002,0002)",
            "a DICOMDIR file-set index is not de-identified; build a new one from the output",
        ));
    }
    let has_sop = obj
        .get(tags::SOP_INSTANCE_UID)
        .and_then(|e| e.to_str().ok())
        .is_some_and(|s| !s.trim_end_matches(['\0', ' ']).is_empty());
    if !has_sop {
        return Err(Error::at_record(
            source,
            tag_record(tags::SOP_INSTANCE_UID),
            "SOPInstanceUID is missing or empty",
        ));
    }

    let mut cleaner = Cleaner {
        opts,
        counts: DeidCounts::default(),
    };
    let dataset: &mut InMemDicomObject = obj;
    let original = std::mem::replace(dataset, InMemDicomObject::new_empty());
    *dataset = cleaner.dataset(original, None);

    let put_cs = |o: &mut InMemDicomObject, tag: Tag, v: &str| {
        o.put(DataElement::new(tag, VR::CS, PrimitiveValue::from(v)));
    };
    put_cs(dataset, tags::PATIENT_IDENTITY_REMOVED, "YES");
    put_cs(
        dataset,
        tags::LONGITUDINAL_TEMPORAL_INFORMATION_MODIFIED,
        "REMOVED",
    );
    dataset.put(DataElement::new(
        tags::DEIDENTIFICATION_METHOD,
        VR::LO,
        PrimitiveValue::Strs(
            DEIDENTIFICATION_METHOD
                .map(String::from)
                .into_iter()
                .collect(),
        ),
    ));
    let code = InMemDicomObject::from_element_iter([
        DataElement::new(tags::CODE_VALUE, VR::SH, PrimitiveValue::from("113100")),
        DataElement::new(
            tags::CODING_SCHEME_DESIGNATOR,
            VR::SH,
            PrimitiveValue::from("DCM"),
        ),
        DataElement::new(
            tags::CODE_MEANING,
            VR::LO,
            PrimitiveValue::from("Basic Application Confidentiality Profile"),
        ),
    ]);
    dataset.put(DataElement::new(
        tags::DEIDENTIFICATION_METHOD_CODE_SEQUENCE,
        VR::SQ,
        DataSetSequence::from([code]),
    ));

    let sop = dataset
        .get(tags::SOP_INSTANCE_UID)
        .and_then(|e| e.to_str().ok())
        .map(|s| s.trim_end_matches(['\0', ' ']).to_string())
        .unwrap_or_default();
    obj.update_meta(|meta| {
        meta.media_storage_sop_instance_uid = sop.clone();
        meta.implementation_class_uid = implementation_class_uid();
        meta.implementation_version_name = Some(IMPLEMENTATION_VERSION_NAME.to_string());
        meta.source_application_entity_title = None;
        meta.sending_application_entity_title = None;
        meta.receiving_application_entity_title = None;
        meta.private_information_creator_uid = None;
        meta.private_information = None;
    });
    Ok(DeidReport {
        sop_instance_uid: sop,
        counts: cleaner.counts,
    })
}

/// Applies the rules of the module documentation to data sets and sequence items.
struct Cleaner<'a> {
    opts: &'a DeidOptions,
    counts: DeidCounts,
}

impl Cleaner<'_> {
    /// Cleans a data set: the top level (`parent` `None`) or an item of the sequence
    /// `parent`.
    fn dataset(&mut self, ds: InMemDicomObject, parent: Option<Tag>) -> InMemDicomObject {
        let code_ok = technical_code_item(parent, &ds);
        let kept: Vec<InMemElement> = ds
            .into_iter()
            .filter_map(|e| self.element(e, code_ok))
            .collect();
        InMemDicomObject::from_element_iter(kept)
    }

    /// Rule 1 and unknown VRs: true (and counted) when `e` is removed whatever its value.
    fn structurally_removed(&mut self, e: &InMemElement) -> bool {
        let tag = e.tag();
        let (group, element) = (tag.group(), tag.element());
        if group % 2 == 1 {
            self.counts.private_removed += 1;
            return true;
        }
        if element == 0
            || group == 0x0002
            || (0x5000..=0x50FF).contains(&group)
            || (0x6000..=0x60FF).contains(&group)
        {
            self.counts.removed += 1;
            return true;
        }
        if e.vr() == VR::UN {
            self.counts.unknown_removed += 1;
            return true;
        }
        false
    }

    /// One attribute of a data set; `code_ok` says the data set is a technical code item.
    fn element(&mut self, e: InMemElement, code_ok: bool) -> Option<InMemElement> {
        if self.structurally_removed(&e) {
            return None;
        }
        let (tag, vr) = (e.tag(), e.vr());
        if let Some(action) = profile_action(tag) {
            return self.apply(e, action);
        }
        if let Some(rule) = equipment_rule(tag) {
            return Some(self.equipment(e, rule));
        }
        if CODE_ITEM_ATTRIBUTES.contains(&tag) {
            let keep = code_ok && (vr != VR::CS || well_formed_cs(&e));
            return Some(if keep { e } else { self.emptied(e) });
        }
        match vr {
            VR::SQ => self.sequence(e),
            VR::UI if CLASS_UID_ATTRIBUTES.contains(&tag) => Some(e),
            VR::UI => self.uids(e),
            VR::CS if TECHNICAL_CS_ATTRIBUTES.contains(&tag) && well_formed_cs(&e) => Some(e),
            VR::CS => Some(self.emptied(e)),
            vr if FREE_TEXT_VRS.contains(&vr) && !SAFE_TEXT_ATTRIBUTES.contains(&tag) => {
                Some(self.emptied(e))
            }
            _ => Some(e),
        }
    }

    /// `e` with a zero-length value, counted as free text emptied (rules 2, 4, 5 and 6).
    fn emptied(&mut self, e: InMemElement) -> InMemElement {
        if !matches!(e.value(), Value::Primitive(PrimitiveValue::Empty)) {
            self.counts.free_text_emptied += 1;
        }
        DataElement::new(e.tag(), e.vr(), PrimitiveValue::Empty)
    }

    /// Rule 2: Manufacturer, ManufacturerModelName and BodyPartExamined.
    fn equipment(&mut self, e: InMemElement, rule: EquipmentRule) -> InMemElement {
        let allowed: &[&str] = match rule {
            EquipmentRule::Empty => &[],
            EquipmentRule::OneOf(list) => list,
        };
        let value = match e.value() {
            Value::Primitive(p @ (PrimitiveValue::Str(_) | PrimitiveValue::Strs(_))) => {
                let v = p.to_multi_str();
                match v.as_ref() {
                    [one] => Some(one.trim_end_matches(['\0', ' ']).trim_start().to_string()),
                    _ => None,
                }
            }
            _ => None,
        };
        let known =
            value.and_then(|v| allowed.iter().find(|a| a.eq_ignore_ascii_case(&v)).copied());
        match known {
            // Written from the list, not copied from the input.
            Some(name) => DataElement::new(e.tag(), e.vr(), PrimitiveValue::from(name)),
            None => self.emptied(e),
        }
    }

    fn apply(&mut self, e: InMemElement, action: Action) -> Option<InMemElement> {
        let (tag, vr) = (e.tag(), e.vr());
        if let Some(p) = &self.opts.patient_pseudonym
            && (tag == tags::PATIENT_NAME || tag == tags::PATIENT_ID)
        {
            self.counts.dummied += 1;
            return Some(DataElement::new(tag, vr, PrimitiveValue::from(p.as_str())));
        }
        match (action, vr) {
            (Action::X, _) => {
                self.counts.removed += 1;
                None
            }
            (Action::Z, VR::SQ) => {
                self.counts.emptied += 1;
                Some(DataElement::new(
                    tag,
                    VR::SQ,
                    DataSetSequence::<InMemDicomObject>::empty(),
                ))
            }
            (Action::Z, _) => {
                self.counts.emptied += 1;
                Some(DataElement::new(tag, vr, PrimitiveValue::Empty))
            }
            (Action::D, VR::SQ) => {
                self.counts.dummied += 1;
                self.dummy_sequence(e)
            }
            (Action::U, VR::SQ) => self.sequence(e),
            (_, VR::UI) => self.uids(e),
            (Action::D, _) => {
                self.counts.dummied += 1;
                Some(DataElement::new(tag, vr, dummy_value(vr)))
            }
            (Action::U, _) => {
                self.counts.removed += 1;
                None
            }
        }
    }

    /// A kept sequence: every item cleaned by the same rules as the top level.
    fn sequence(&mut self, e: InMemElement) -> Option<InMemElement> {
        let tag = e.tag();
        match e.into_value() {
            Value::Sequence(seq) => {
                let items: Vec<InMemDicomObject> = seq
                    .into_items()
                    .into_iter()
                    .map(|item| self.dataset(item, Some(tag)))
                    .collect();
                Some(DataElement::new(tag, VR::SQ, DataSetSequence::from(items)))
            }
            _ => {
                self.counts.removed += 1;
                None
            }
        }
    }

    /// Action D on a sequence: the items stay (so a Type 1 sequence keeps its structure),
    /// but every value in them, at any depth, is a dummy ([`dummy_value`]); UIDs get their
    /// keyed replacement, class UIDs stay, private and unknown-VR attributes go. Nothing of
    /// the original values is kept, not even the code values and meanings of a
    /// PersonIdentificationCodeSequence.
    fn dummy_sequence(&mut self, e: InMemElement) -> Option<InMemElement> {
        let tag = e.tag();
        match e.into_value() {
            Value::Sequence(seq) => {
                let items: Vec<InMemDicomObject> = seq
                    .into_items()
                    .into_iter()
                    .map(|item| self.dummy_dataset(item))
                    .collect();
                Some(DataElement::new(tag, VR::SQ, DataSetSequence::from(items)))
            }
            _ => {
                self.counts.removed += 1;
                None
            }
        }
    }

    fn dummy_dataset(&mut self, ds: InMemDicomObject) -> InMemDicomObject {
        let mut kept = Vec::new();
        for e in ds {
            if self.structurally_removed(&e) {
                continue;
            }
            let (tag, vr) = (e.tag(), e.vr());
            let out = match vr {
                VR::SQ => self.dummy_sequence(e),
                VR::UI if CLASS_UID_ATTRIBUTES.contains(&tag) => Some(e),
                VR::UI => self.uids(e),
                _ => {
                    self.counts.dummied += 1;
                    Some(DataElement::new(tag, vr, dummy_value(vr)))
                }
            };
            kept.extend(out);
        }
        InMemDicomObject::from_element_iter(kept)
    }

    fn uids(&mut self, e: InMemElement) -> Option<InMemElement> {
        let (tag, vr) = (e.tag(), e.vr());
        let Ok(values) = e.value().to_multi_str() else {
            self.counts.removed += 1;
            return None;
        };
        if values.is_empty() {
            return Some(DataElement::new(tag, vr, PrimitiveValue::Empty));
        }
        let new: C<String> = values
            .iter()
            .map(|v| {
                let out = remap_uid(&self.opts.key, v);
                if out != v.trim_end_matches(['\0', ' ']).trim_start() {
                    self.counts.uids_replaced += 1;
                }
                out
            })
            .collect();
        Some(DataElement::new(tag, vr, PrimitiveValue::Strs(new)))
    }
}

/// A dummy value valid for `vr` (D action); empty where no dummy is meaningful.
fn dummy_value(vr: VR) -> PrimitiveValue {
    match vr {
        VR::DA => PrimitiveValue::from("19000101"),
        VR::TM => PrimitiveValue::from("000000"),
        VR::DT => PrimitiveValue::from("19000101000000"),
        VR::AS => PrimitiveValue::from("000Y"),
        VR::DS | VR::IS => PrimitiveValue::from("0"),
        VR::AE | VR::CS | VR::LO | VR::LT | VR::PN | VR::SH | VR::ST | VR::UC | VR::UT => {
            PrimitiveValue::from("REMOVED")
        }
        VR::US => PrimitiveValue::U16(C::from_elem(0, 1)),
        VR::SS => PrimitiveValue::I16(C::from_elem(0, 1)),
        VR::UL => PrimitiveValue::U32(C::from_elem(0, 1)),
        VR::SL => PrimitiveValue::I32(C::from_elem(0, 1)),
        VR::UV => PrimitiveValue::U64(C::from_elem(0, 1)),
        VR::SV => PrimitiveValue::I64(C::from_elem(0, 1)),
        VR::FL => PrimitiveValue::F32(C::from_elem(0.0, 1)),
        VR::FD => PrimitiveValue::F64(C::from_elem(0.0, 1)),
        _ => PrimitiveValue::Empty,
    }
}

/// Rule 2 for one attribute outside Table E.1-1 (see [`equipment_rule`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EquipmentRule {
    /// Always emptied.
    Empty,
    /// Written in the list's spelling when the input holds one of these values (ignoring
    /// case and padding), else emptied.
    OneOf(&'static [&'static str]),
}

/// Rule 2: the attributes outside Table E.1-1 that a review found copied verbatim.
/// Manufacturer (Type 2) keeps only a [`KNOWN_MANUFACTURERS`] name, ManufacturerModelName
/// is emptied (a model name is free text and, with the maker, narrows down the site), and
/// BodyPartExamined keeps only a [`KNOWN_BODY_PARTS`] term.
pub fn equipment_rule(tag: Tag) -> Option<EquipmentRule> {
    match tag {
        tags::MANUFACTURER => Some(EquipmentRule::OneOf(KNOWN_MANUFACTURERS)),
        tags::MANUFACTURER_MODEL_NAME => Some(EquipmentRule::Empty),
        tags::BODY_PART_EXAMINED => Some(EquipmentRule::OneOf(KNOWN_BODY_PARTS)),
        _ => None,
    }
}

/// True when every value of `e` is a well-formed Code String: 1 to 16 characters of
/// `A`–`Z`, `0`–`9`, space and `_` (padding ignored). An empty value is well formed.
fn well_formed_cs(e: &InMemElement) -> bool {
    match e.value() {
        Value::Primitive(PrimitiveValue::Empty) => true,
        Value::Primitive(p @ (PrimitiveValue::Str(_) | PrimitiveValue::Strs(_))) => {
            p.to_multi_str().iter().all(|v| {
                let v = v.trim_end_matches(['\0', ' ']);
                v.len() <= 16
                    && v.bytes()
                        .all(|b| b.is_ascii_uppercase() || b.is_ascii_digit() || b" _".contains(&b))
            })
        }
        _ => false,
    }
}

/// Rule 6: true when `item`, an item of the sequence `parent`, is a technical code item:
/// `parent` is one of [`TECHNICAL_CODE_SEQUENCES`], CodingSchemeDesignator is one of
/// [`STANDARD_CODING_SCHEMES`], CodeValue is one value of at most 16 characters without
/// spaces (letters, digits and `-._:/[]{}%*'^+` for UCUM units), CodeMeaning is one value of at most
/// 64 printable ASCII characters, and CodingSchemeVersion, if present, is one short
/// version string. Only then are the code attributes ([`CODE_ITEM_ATTRIBUTES`]) kept.
fn technical_code_item(parent: Option<Tag>, item: &InMemDicomObject) -> bool {
    if !parent.is_some_and(|p| TECHNICAL_CODE_SEQUENCES.contains(&p)) {
        return false;
    }
    let single = |tag: Tag| -> Option<String> {
        let e = item.get(tag)?;
        match e.value() {
            Value::Primitive(p @ (PrimitiveValue::Str(_) | PrimitiveValue::Strs(_))) => {
                let v = p.to_multi_str();
                match v.as_ref() {
                    [one] => Some(one.trim_end_matches(['\0', ' ']).trim_start().to_string()),
                    _ => None,
                }
            }
            _ => None,
        }
    };
    let scheme_ok = single(tags::CODING_SCHEME_DESIGNATOR)
        .is_some_and(|s| STANDARD_CODING_SCHEMES.contains(&s.as_str()));
    let value_ok = single(tags::CODE_VALUE).is_some_and(|v| {
        (1..=16).contains(&v.len())
            && v.bytes()
                .all(|b| b.is_ascii_alphanumeric() || b"-._:/[]{}%*'^+".contains(&b))
    });
    let meaning_ok = single(tags::CODE_MEANING).is_some_and(|m| {
        (1..=64).contains(&m.len()) && m.bytes().all(|b| (0x20..0x7F).contains(&b) && b != b'\\')
    });
    let version_ok = item.get(tags::CODING_SCHEME_VERSION).is_none()
        || single(tags::CODING_SCHEME_VERSION).is_some_and(|v| {
            v.len() <= 16
                && v.bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b"-._".contains(&b))
        });
    scheme_ok && value_ok && meaning_ok && version_ok
}

/// What happened to one input file.
enum Outcome {
    Written(PathBuf, DeidCounts),
    NonDicom,
    Dicomdir,
    Refused(Error),
}

/// De-identifies every DICOM file under `in_dir` (recursively) into `out_dir`.
///
/// Each output goes to `out_dir/<new SeriesInstanceUID>/<new SOP Instance UID>.dcm` (input
/// folder and file names can hold PHI, so neither is copied), written to a temporary file in
/// that folder and renamed.
/// Files are processed in parallel. A file that cannot be read or is refused (see
/// [`deid_object`], and two inputs with the same SOP Instance UID) is reported in
/// [`DeidSummary::refused`] and the others go on. Fails before writing anything when the
/// options are invalid, `in_dir` is not a folder, or one folder contains the other.
pub fn deid_folder(in_dir: &Path, out_dir: &Path, opts: &DeidOptions) -> Result<DeidSummary> {
    opts.validate()?;
    let meta = std::fs::metadata(in_dir).at(in_dir)?;
    if !meta.is_dir() {
        return Err(Error::invalid(in_dir, "input is not a folder"));
    }
    let abs_in = resolved(in_dir).at(in_dir)?;
    let abs_out = resolved(out_dir).at(out_dir)?;
    if abs_out.starts_with(&abs_in) || abs_in.starts_with(&abs_out) {
        return Err(Error::invalid(
            out_dir,
            format!(
                "output folder must lie outside the input folder {} (and not contain it)",
                in_dir.display()
            ),
        ));
    }
    let mut files = Vec::new();
    scan(in_dir, &mut files)?;
    std::fs::create_dir_all(out_dir).at(out_dir)?;

    let claimed: Mutex<HashMap<PathBuf, PathBuf>> = Mutex::new(HashMap::new());
    let outcomes: Vec<Outcome> = files
        .par_iter()
        .map(|path| deid_file(path, out_dir, opts, &claimed))
        .collect();
    let mut summary = DeidSummary::default();
    for o in outcomes {
        match o {
            Outcome::Written(p, c) => {
                summary.written.push(p);
                summary.counts.add(&c);
            }
            Outcome::NonDicom => summary.skipped_non_dicom += 1,
            Outcome::Dicomdir => summary.skipped_dicomdir += 1,
            Outcome::Refused(e) => summary.refused.push(e),
        }
    }
    Ok(summary)
}

fn deid_file(
    path: &Path,
    out_dir: &Path,
    opts: &DeidOptions,
    claimed: &Mutex<HashMap<PathBuf, PathBuf>>,
) -> Outcome {
    match is_dicom_file(path) {
        Ok(true) => {}
        Ok(false) => return Outcome::NonDicom,
        Err(e) => return Outcome::Refused(e),
    }
    let mut obj = match OpenFileOptions::new().open_file(path) {
        Ok(o) => o,
        Err(e) => return Outcome::Refused(Error::invalid(path, format!("reading DICOM: {e}"))),
    };
    if obj.meta().media_storage_sop_class_uid() == MEDIA_STORAGE_DIRECTORY_STORAGE {
        return Outcome::Dicomdir;
    }
    let report = match deid_object(&mut obj, path, opts) {
        Ok(r) => r,
        Err(e) => return Outcome::Refused(e),
    };
    // Folder names are as likely to hold PHI as file names (`MUSTERMANN_ERIKA/CT/`): the
    // output is grouped by the new SeriesInstanceUID instead of mirroring the input folders.
    let series = obj
        .element_opt(tags::SERIES_INSTANCE_UID)
        .ok()
        .flatten()
        .and_then(|e| {
            e.to_str()
                .ok()
                .map(|s| s.trim_end_matches('\0').trim().to_string())
        })
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| "no-series".to_string());
    let out = out_dir
        .join(series)
        .join(format!("{}.dcm", report.sop_instance_uid));
    {
        let mut claimed = claimed.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(first) = claimed.get(&out) {
            return Outcome::Refused(Error::at_record(
                path,
                tag_record(tags::SOP_INSTANCE_UID),
                format!(
                    "same SOPInstanceUID as {} in the same folder; not written",
                    first.display()
                ),
            ));
        }
        claimed.insert(out.clone(), path.to_path_buf());
    }
    let mut bytes = Vec::new();
    if let Err(e) = obj.write_all(&mut bytes) {
        return Outcome::Refused(Error::invalid(path, format!("encoding DICOM: {e}")));
    }
    match write_atomic(&out, &bytes) {
        Ok(()) => Outcome::Written(out, report.counts),
        Err(e) => Outcome::Refused(e),
    }
}

/// True when `path` holds the Part 10 magic `DICM` at byte 128.
fn is_dicom_file(path: &Path) -> Result<bool> {
    let mut head = [0u8; 132];
    let mut f = std::fs::File::open(path).at(path)?;
    let mut n = 0;
    while n < head.len() {
        match f.read(&mut head[n..]).at(path)? {
            0 => break,
            k => n += k,
        }
    }
    Ok(n == head.len() && &head[128..] == b"DICM")
}

/// Every regular file under `dir`, sorted; symbolic links to folders are not followed.
fn scan(dir: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
    let mut entries: Vec<_> = std::fs::read_dir(dir)
        .at(dir)?
        .map(|e| e.map(|e| e.path()))
        .collect::<std::io::Result<_>>()
        .at(dir)?;
    entries.sort();
    for path in entries {
        let link = std::fs::symlink_metadata(&path).at(&path)?;
        if link.is_dir() {
            scan(&path, out)?;
        } else if link.is_file() || std::fs::metadata(&path).is_ok_and(|m| m.is_file()) {
            out.push(path);
        }
    }
    Ok(())
}

/// `path` made absolute, with every existing prefix canonicalized (symbolic links
/// resolved) and the rest normalized lexically, so that containment can be checked before
/// `path` exists.
fn resolved(path: &Path) -> std::io::Result<PathBuf> {
    let mut out = PathBuf::new();
    for c in std::path::absolute(path)?.components() {
        match c {
            Component::Prefix(_) | Component::RootDir => out.push(c.as_os_str()),
            Component::CurDir => {}
            Component::ParentDir => {
                out.pop();
            }
            Component::Normal(name) => {
                out.push(name);
                if let Ok(real) = out.canonicalize() {
                    out = real;
                }
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::VolumeGeometry;
    use crate::synth::dicom_write::{DicomIdentity, SeriesSpec, write_series};
    use dicom_core::dictionary::{DataDictionary as _, DataDictionaryEntry as _};
    use dicom_object::StandardDataDictionary;

    fn key(byte: u8) -> DeidKey {
        DeidKey::from_secret(&[byte; 32]).unwrap()
    }

    fn fixture_dir() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/tiny/imaging/ct_dicom")
    }

    fn strs(obj: &InMemDicomObject, tag: Tag) -> String {
        obj.element(tag)
            .unwrap_or_else(|_| panic!("{tag} missing"))
            .to_str()
            .unwrap()
            .trim_end_matches(['\0', ' '])
            .to_string()
    }

    fn contains(hay: &[u8], needle: &str) -> bool {
        let n = needle.as_bytes();
        !n.is_empty() && hay.windows(n.len()).any(|w| w == n)
    }

    /// Every non-standard UID in `obj` and its sequences.
    fn collect_uids(obj: &InMemDicomObject, out: &mut Vec<String>) {
        for e in obj.iter() {
            if let Some(items) = e.items() {
                for item in items {
                    collect_uids(item, out);
                }
            } else if e.vr() == VR::UI {
                for v in e.value().to_multi_str().unwrap().iter() {
                    let v = v.trim_end_matches(['\0', ' ']);
                    if !v.is_empty() && !v.starts_with(STANDARD_UID_ROOT) {
                        out.push(v.to_string());
                    }
                }
            }
        }
    }

    /// A unique marker value valid for `vr`; `None` for VRs the test does not fill.
    fn marker(idx: usize, tag: Tag, vr: VR) -> Option<PrimitiveValue> {
        let s = match vr {
            VR::AE | VR::CS | VR::SH | VR::LO | VR::LT | VR::ST | VR::UT | VR::UC | VR::PN => {
                format!("PHI{:04X}{:04X}Q", tag.0, tag.1)
            }
            VR::DA => format!("{:04}0315", 1600 + idx),
            VR::TM => format!("{:02}{:02}37.{:06}", idx / 60 % 24, idx % 60, 424_242 + idx),
            VR::DT => format!("{:04}0315101112.{:06}", 1600 + idx, 515_151 + idx),
            VR::AS => "087Y".to_string(),
            VR::DS => format!("9{idx:03}.13579"),
            VR::UI => format!("1.2.3.999.{idx}"),
            VR::US => return Some(PrimitiveValue::U16(C::from_elem(7, 1))),
            VR::OB => return Some(PrimitiveValue::U8(b"PHI-OB-MARKER!".to_vec().into())),
            _ => return None,
        };
        Some(PrimitiveValue::from(s))
    }

    fn dict_vr(tag: Tag) -> VR {
        StandardDataDictionary
            .by_tag(tag)
            .and_then(|e| e.vr().exact())
            .unwrap_or_else(|| panic!("{tag} has no exact VR in the dictionary"))
    }

    /// An item holding PHI: a nested PatientName, a UID, a private attribute.
    fn phi_item(label: &str, uid: &str) -> InMemDicomObject {
        InMemDicomObject::from_element_iter([
            DataElement::new(
                tags::PATIENT_NAME,
                VR::PN,
                PrimitiveValue::from(format!("PHISEQ^{label}")),
            ),
            DataElement::new(
                tags::REFERENCED_SOP_CLASS_UID,
                VR::UI,
                PrimitiveValue::from("1.2.840.10008.5.1.4.1.1.2"),
            ),
            DataElement::new(
                tags::REFERENCED_SOP_INSTANCE_UID,
                VR::UI,
                PrimitiveValue::from(uid),
            ),
            DataElement::new(
                Tag(0x0029, 0x1001),
                VR::LO,
                PrimitiveValue::from(format!("PHIPRIV{label}")),
            ),
        ])
    }

    /// Fills every attribute of the table (outside the file meta) with a marker and adds
    /// private, free-text and nested PHI; returns the marker strings.
    fn add_markers(obj: &mut DefaultDicomObject) -> Vec<String> {
        let mut needles = Vec::new();
        for (idx, r) in BASIC_PROFILE.iter().enumerate() {
            // The file meta is not a data set attribute; the instance UIDs that tie the
            // series together keep their originals (checked as original UIDs).
            if r.tag.group() == 0x0002
                || [
                    tags::STUDY_INSTANCE_UID,
                    tags::SERIES_INSTANCE_UID,
                    tags::FRAME_OF_REFERENCE_UID,
                    tags::SOP_INSTANCE_UID,
                ]
                .contains(&r.tag)
            {
                continue;
            }
            let vr = dict_vr(r.tag);
            if vr == VR::SQ {
                let label = format!("{:04X}{:04X}", r.tag.0, r.tag.1);
                let uid = format!("1.2.3.888.{idx}");
                needles.push(format!("PHISEQ^{label}"));
                needles.push(format!("PHIPRIV{label}"));
                needles.push(uid.clone());
                obj.put(DataElement::new(
                    r.tag,
                    VR::SQ,
                    DataSetSequence::from([phi_item(&label, &uid)]),
                ));
                continue;
            }
            let value = marker(idx, r.tag, vr).unwrap_or_else(|| panic!("no marker for {vr:?}"));
            if vr != VR::US {
                needles.push(match &value {
                    PrimitiveValue::U8(b) => String::from_utf8(b.to_vec()).unwrap(),
                    v => v.to_str().into_owned(),
                });
            }
            obj.put(DataElement::new(r.tag, vr, value));
        }
        // Rule 4 (free text outside the table), rule 1 (private), default recursion.
        obj.put(DataElement::new(
            tags::CONTRAST_BOLUS_AGENT,
            VR::LO,
            PrimitiveValue::from("PHI-NET-AGENT"),
        ));
        obj.put(DataElement::new(
            Tag(0x0019, 0x0010),
            VR::LO,
            PrimitiveValue::from("PHIPRIVCREATOR"),
        ));
        obj.put(DataElement::new(
            Tag(0x0019, 0x1001),
            VR::LO,
            PrimitiveValue::from("PHI-PRIVATE-VALUE"),
        ));
        let series = strs(obj, tags::SERIES_INSTANCE_UID);
        let mut item = phi_item("REFSERIES", "1.2.3.777.1");
        item.put(DataElement::new(
            tags::SERIES_INSTANCE_UID,
            VR::UI,
            PrimitiveValue::from(series.as_str()),
        ));
        obj.put(DataElement::new(
            tags::REFERENCED_SERIES_SEQUENCE,
            VR::SQ,
            DataSetSequence::from([item]),
        ));
        needles.extend(
            [
                "PHI-NET-AGENT",
                "PHIPRIVCREATOR",
                "PHI-PRIVATE-VALUE",
                "PHISEQ^REFSERIES",
                "PHIPRIVREFSERIES",
                "PHISRCAE",
                "PHISENDAE",
            ]
            .map(String::from),
        );
        obj.update_meta(|m| {
            m.source_application_entity_title = Some("PHISRCAE".to_string());
            m.sending_application_entity_title = Some("PHISENDAE".to_string());
        });
        needles
    }

    fn identity_needles(id: &DicomIdentity) -> Vec<String> {
        let mut v = vec![
            id.patient_name.clone(),
            id.patient_id.clone(),
            id.issuer_of_patient_id.clone(),
            id.patient_birth_date.clone(),
            id.patient_age.clone(),
            id.patient_address.clone(),
            id.patient_telephone_numbers.clone(),
            id.patient_mother_birth_name.clone(),
            id.other_patient_ids.clone(),
            id.other_patient_names.clone(),
            id.patient_comments.clone(),
            id.additional_patient_history.clone(),
            id.medical_record_locator.clone(),
            id.admission_id.clone(),
            id.accession_number.clone(),
            id.study_id.clone(),
            id.study_date.clone(),
            id.study_time.clone(),
            id.series_time.clone(),
            id.acquisition_time.clone(),
            id.institution_name.clone(),
            id.institution_address.clone(),
            id.institutional_department_name.clone(),
            id.station_name.clone(),
            id.device_serial_number.clone(),
            id.software_versions.clone(),
            id.referring_physician.clone(),
            id.referring_physician_address.clone(),
            id.referring_physician_telephone.clone(),
            id.requesting_physician.clone(),
            id.performing_physician.clone(),
            id.physicians_of_record.clone(),
            id.reading_physician.clone(),
            id.operators_name.clone(),
            id.study_description.clone(),
            id.series_description.clone(),
            id.image_comments.clone(),
            id.protocol_name.clone(),
            id.requested_procedure_id.clone(),
            id.requested_procedure_description.clone(),
            id.reason_for_requested_procedure.clone(),
            id.performed_procedure_step_id.clone(),
            id.performed_procedure_step_description.clone(),
        ];
        // Name parts on their own too: a family name must not survive in any form.
        let parts: Vec<String> = v
            .iter()
            .filter(|s| s.contains('^'))
            .flat_map(|s| s.split('^').map(String::from).collect::<Vec<_>>())
            .filter(|p| p.len() >= 3 && p != "DR" && p != "PROF DR")
            .collect();
        v.extend(parts);
        v
    }

    /// Attributes that must come out byte-identical.
    const PRESERVED: &[Tag] = &[
        tags::SOP_CLASS_UID,
        tags::IMAGE_TYPE,
        tags::MODALITY,
        tags::BODY_PART_EXAMINED,
        tags::SLICE_THICKNESS,
        tags::KVP,
        tags::SPACING_BETWEEN_SLICES,
        tags::CONVOLUTION_KERNEL,
        tags::PATIENT_POSITION,
        tags::IMAGE_POSITION_PATIENT,
        tags::IMAGE_ORIENTATION_PATIENT,
        tags::SLICE_LOCATION,
        tags::INSTANCE_NUMBER,
        tags::SAMPLES_PER_PIXEL,
        tags::PHOTOMETRIC_INTERPRETATION,
        tags::ROWS,
        tags::COLUMNS,
        tags::PIXEL_SPACING,
        tags::BITS_ALLOCATED,
        tags::BITS_STORED,
        tags::HIGH_BIT,
        tags::PIXEL_REPRESENTATION,
        tags::WINDOW_CENTER,
        tags::WINDOW_WIDTH,
        tags::RESCALE_INTERCEPT,
        tags::RESCALE_SLOPE,
        tags::RESCALE_TYPE,
        tags::PIXEL_DATA,
    ];

    #[test]
    fn table_rows_match_the_dictionary() {
        assert!(BASIC_PROFILE.len() >= 100, "{}", BASIC_PROFILE.len());
        for w in BASIC_PROFILE.windows(2) {
            assert!(w[0].tag < w[1].tag, "not sorted: {} {}", w[0].tag, w[1].tag);
        }
        for r in BASIC_PROFILE {
            let entry = StandardDataDictionary
                .by_tag(r.tag)
                .unwrap_or_else(|| panic!("{} unknown", r.tag));
            assert_eq!(entry.alias(), r.keyword, "{}", r.tag);
            let allowed: Vec<&str> = r.standard.trim_end_matches('*').split('/').collect();
            let code = format!("{:?}", r.action);
            assert!(allowed.contains(&code.as_str()), "{} {:?}", r.keyword, r);
            if r.action == Action::U {
                assert!(matches!(dict_vr(r.tag), VR::UI | VR::SQ), "{}", r.keyword);
            }
        }
        for t in [
            tags::PATIENT_NAME,
            tags::PATIENT_ID,
            tags::PATIENT_BIRTH_DATE,
            tags::STUDY_INSTANCE_UID,
            tags::SOP_INSTANCE_UID,
            tags::FRAME_OF_REFERENCE_UID,
            tags::MEDIA_STORAGE_SOP_INSTANCE_UID,
            tags::REQUEST_ATTRIBUTES_SEQUENCE,
            tags::REFERENCED_PATIENT_SEQUENCE,
            tags::OTHER_PATIENT_I_DS_SEQUENCE,
            tags::IRRADIATION_EVENT_UID,
        ] {
            assert!(profile_action(t).is_some(), "{t}");
        }
        assert_eq!(profile_action(tags::PIXEL_DATA), None);
        for m in DEIDENTIFICATION_METHOD {
            assert!(m.len() <= 64, "{m}");
        }
    }

    #[test]
    fn uid_remapping_is_keyed_and_keeps_standard_uids() {
        let (a, b) = (key(1), key(2));
        let u = "1.3.12.2.1107.5.1.4.12345.30000023010112345678900000007";
        let r = remap_uid(&a, u);
        assert_eq!(r, remap_uid(&a, &format!("{u}\0")));
        assert_ne!(r, remap_uid(&b, u));
        assert!(r.starts_with("2.25.") && r.len() <= 44, "{r}");
        assert!(r[5..].bytes().all(|c| c.is_ascii_digit()) && !r[5..].starts_with('0'));
        for std_uid in [
            "1.2.840.10008.1.2.1",
            "1.2.840.10008.5.1.4.1.1.2",
            "1.2.840.10008.1.2.4.50",
        ] {
            assert_eq!(remap_uid(&a, std_uid), std_uid);
        }
        assert!(format!("{a:?}").contains("secret") && !format!("{a:?}").contains("1, 1"));
    }

    #[test]
    fn no_original_value_survives_and_uids_stay_consistent() {
        let tmp = tempfile::tempdir().unwrap();
        let (in_dir, out_dir) = (tmp.path().join("in"), tmp.path().join("out"));
        let series_dir = in_dir.join("ct");
        let g = VolumeGeometry::axis_aligned([6, 5, 4], [0.7, 0.8, 1.25], [-61.5, 22.25, -310.0]);
        let px: Vec<u16> = (0..g.len()).map(|v| ((v * 197) % 4096) as u16).collect();
        let id = DicomIdentity::synthetic(77);
        let spec = SeriesSpec {
            geometry: &g,
            stored: &px,
            bits_stored: 12,
            rescale_slope: 1.0,
            rescale_intercept: -1024.0,
            window_center: 400.0,
            window_width: 1800.0,
            modality: "CT",
            identity: &id,
            seed: 77,
            kvp: 120.0,
            manufacturer: "ACME Medical",
            model: "Synthia CT 128",
        };
        let paths = write_series(&series_dir, &spec).unwrap();
        // Slice 0 keeps the scanner's identity alone; the others carry every marker.
        let mut needles = identity_needles(&id);
        for p in &paths[1..] {
            let mut obj = OpenFileOptions::new().open_file(p).unwrap();
            needles.extend(add_markers(&mut obj));
            obj.write_to_file(p).unwrap();
        }
        std::fs::write(in_dir.join("notes.txt"), id.patient_name.as_bytes()).unwrap();
        let inputs: Vec<DefaultDicomObject> = paths
            .iter()
            .map(|p| OpenFileOptions::new().open_file(p).unwrap())
            .collect();
        let mut original_uids = Vec::new();
        for o in &inputs {
            collect_uids(o, &mut original_uids);
            original_uids.push(o.meta().media_storage_sop_instance_uid().to_string());
            original_uids.push(o.meta().implementation_class_uid().to_string());
        }
        original_uids.sort();
        original_uids.dedup();
        assert!(original_uids.len() > 10, "{original_uids:?}");

        let opts = DeidOptions::new(key(7));
        let summary = deid_folder(&in_dir, &out_dir, &opts).unwrap();
        assert!(summary.refused.is_empty(), "{:?}", summary.refused);
        assert_eq!(summary.written.len(), paths.len());
        assert_eq!(summary.skipped_non_dicom, 1);
        assert!(summary.counts.private_removed >= 3 * paths.len());
        assert!(summary.counts.uids_replaced >= 4 * paths.len());

        let mut seen_sops = std::collections::HashSet::new();
        let (mut study, mut series, mut frame) = (None, None, None);
        for (input, written) in inputs.iter().zip(&summary.written) {
            // Grouped by the new series UID; the input folder name ("ct") is not copied.
            assert!(
                written.parent().unwrap().parent() == Some(out_dir.as_path()),
                "{}",
                written.display()
            );
            let bytes = std::fs::read(written).unwrap();
            for n in needles.iter().chain(&original_uids) {
                assert!(
                    !contains(&bytes, n),
                    "{n:?} survived in {}",
                    written.display()
                );
            }
            let out = OpenFileOptions::new().open_file(written).unwrap();
            let sop = strs(&out, tags::SOP_INSTANCE_UID);
            assert_eq!(
                sop,
                remap_uid(&opts.key, &strs(input, tags::SOP_INSTANCE_UID))
            );
            assert!(sop.starts_with("2.25.") && sop.len() <= 64);
            assert!(seen_sops.insert(sop.clone()), "duplicate {sop}");
            assert_eq!(out.meta().media_storage_sop_instance_uid(), sop);
            assert_eq!(written.file_name().unwrap(), format!("{sop}.dcm").as_str());
            assert_eq!(out.meta().transfer_syntax(), input.meta().transfer_syntax());
            assert_eq!(
                out.meta().media_storage_sop_class_uid(),
                input.meta().media_storage_sop_class_uid()
            );
            for (slot, tag) in [
                (&mut study, tags::STUDY_INSTANCE_UID),
                (&mut series, tags::SERIES_INSTANCE_UID),
                (&mut frame, tags::FRAME_OF_REFERENCE_UID),
            ] {
                let v = strs(&out, tag);
                assert!(v.starts_with("2.25."));
                assert_eq!(slot.get_or_insert_with(|| v.clone()), &v, "{tag}");
            }
            assert_eq!(strs(&out, tags::PATIENT_IDENTITY_REMOVED), "YES");
            assert!(strs(&out, tags::DEIDENTIFICATION_METHOD).contains("PS3.15 Annex E"));
            let code = &out
                .element(tags::DEIDENTIFICATION_METHOD_CODE_SEQUENCE)
                .unwrap()
                .items()
                .unwrap()[0];
            assert_eq!(strs(code, tags::CODE_VALUE), "113100");
            assert_eq!(strs(&out, tags::PATIENT_NAME), "");
            assert_eq!(strs(&out, tags::PATIENT_ID), "");
            assert!(out.get(tags::INSTITUTION_NAME).is_none());
            // Rule 2: "ACME Medical" is no known maker, and model names are never kept.
            assert_eq!(strs(&out, tags::MANUFACTURER), "");
            assert_eq!(strs(&out, tags::MANUFACTURER_MODEL_NAME), "");
            assert!(out.get(Tag(0x0009, 0x0010)).is_none());
            for tag in PRESERVED {
                assert_eq!(
                    out.element(*tag).unwrap().value(),
                    input.element(*tag).unwrap().value(),
                    "{tag} changed"
                );
            }
            // UIDs inside sequences follow the same mapping.
            let refd = &out
                .element(tags::REFERENCED_IMAGE_SEQUENCE)
                .unwrap()
                .items()
                .unwrap()[0];
            let refd_in = &input
                .element(tags::REFERENCED_IMAGE_SEQUENCE)
                .unwrap()
                .items()
                .unwrap()[0];
            assert_eq!(
                strs(refd, tags::REFERENCED_SOP_INSTANCE_UID),
                remap_uid(&opts.key, &strs(refd_in, tags::REFERENCED_SOP_INSTANCE_UID))
            );
            assert_eq!(
                strs(refd, tags::REFERENCED_SOP_CLASS_UID),
                strs(refd_in, tags::REFERENCED_SOP_CLASS_UID)
            );
            if let Some(e) = out.get(tags::REFERENCED_SERIES_SEQUENCE) {
                let item = &e.items().unwrap()[0];
                assert_eq!(Some(strs(item, tags::SERIES_INSTANCE_UID)), series.clone());
            }
        }
        assert!(
            inputs[1..]
                .iter()
                .all(|i| i.get(tags::REFERENCED_SERIES_SEQUENCE).is_some())
        );
    }

    #[test]
    fn same_key_same_output_different_key_different_uids() {
        let tmp = tempfile::tempdir().unwrap();
        let run = |name: &str, k: u8| {
            let out = tmp.path().join(name);
            let s = deid_folder(&fixture_dir(), &out, &DeidOptions::new(key(k))).unwrap();
            assert!(s.refused.is_empty(), "{:?}", s.refused);
            let mut files: Vec<(String, Vec<u8>)> = s
                .written
                .iter()
                .map(|p| {
                    let name = p.file_name().unwrap().to_string_lossy().into_owned();
                    (name, std::fs::read(p).unwrap())
                })
                .collect();
            files.sort();
            (files, s.counts)
        };
        let (a, counts) = run("a", 3);
        let (b, _) = run("b", 3);
        let (c, _) = run("c", 4);
        assert_eq!(a.len(), 56);
        assert_eq!(a, b, "same key, same bytes");
        let names_a: std::collections::HashSet<_> = a.iter().map(|f| &f.0).collect();
        assert!(c.iter().all(|f| !names_a.contains(&f.0)));
        let series = |files: &[(String, Vec<u8>)]| {
            let o = dicom_object::from_reader(&files[0].1[128..]).unwrap();
            strs(&o, tags::SERIES_INSTANCE_UID)
        };
        assert_ne!(series(&a), series(&c));
        eprintln!("fixture series (56 files): {counts:?}");
    }

    #[test]
    fn burned_in_annotation_is_refused_naming_file_and_tag() {
        let tmp = tempfile::tempdir().unwrap();
        let (in_dir, out_dir) = (tmp.path().join("in"), tmp.path().join("out"));
        std::fs::create_dir_all(&in_dir).unwrap();
        for name in ["IM00001.dcm", "IM00002.dcm"] {
            std::fs::copy(fixture_dir().join(name), in_dir.join(name)).unwrap();
        }
        let bad = in_dir.join("IM00002.dcm");
        let mut obj = OpenFileOptions::new().open_file(&bad).unwrap();
        obj.put(DataElement::new(
            tags::BURNED_IN_ANNOTATION,
            VR::CS,
            PrimitiveValue::from("YES"),
        ));
        obj.write_to_file(&bad).unwrap();

        let opts = DeidOptions::new(key(9));
        let err = deid_object(&mut obj, &bad, &opts).unwrap_err().to_string();
        assert!(
            err.contains("IM00002.dcm") && err.contains("(0028,0301)"),
            "{err}"
        );
        assert_eq!(strs(&obj, tags::BURNED_IN_ANNOTATION), "YES");

        let s = deid_folder(&in_dir, &out_dir, &opts).unwrap();
        assert_eq!(s.written.len(), 1);
        assert_eq!(s.refused.len(), 1);
        let msg = s.refused[0].to_string();
        assert!(
            msg.contains("IM00002.dcm") && msg.contains("(0028,0301)"),
            "{msg}"
        );
        let n = std::fs::read_dir(&out_dir).unwrap().count();
        assert_eq!(
            n, 1,
            "only the clean file is written, no temporary file is left"
        );
    }

    #[test]
    fn missing_or_short_key_is_refused() {
        let err = DeidKey::resolve_from(None, None).unwrap_err().to_string();
        assert!(
            err.contains("--key-file") && err.contains(KEY_ENV_VAR),
            "{err}"
        );
        let err = DeidKey::resolve_from(None, Some("short".into()))
            .unwrap_err()
            .to_string();
        assert!(err.contains(KEY_ENV_VAR) && err.contains("32"), "{err}");
        let from_env = DeidKey::resolve_from(None, Some("k".repeat(40).into())).unwrap();
        assert_eq!(
            from_env,
            DeidKey::from_secret("k".repeat(40).as_bytes()).unwrap()
        );

        let tmp = tempfile::tempdir().unwrap();
        let short = tmp.path().join("short.key");
        std::fs::write(&short, b"0123456789").unwrap();
        let err = DeidKey::resolve_from(Some(&short), Some("k".repeat(40).into()))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("short.key") && err.contains("10 bytes"),
            "{err}"
        );
        let good = tmp.path().join("good.key");
        std::fs::write(&good, [5u8; 48]).unwrap();
        let k = DeidKey::resolve_from(Some(&good), None).unwrap();
        assert_eq!(k, DeidKey::from_secret(&[5u8; 48]).unwrap());
        assert_ne!(k, DeidKey::from_secret(&[5u8; 49]).unwrap());
    }

    #[test]
    fn output_inside_input_or_equal_is_refused() {
        let tmp = tempfile::tempdir().unwrap();
        let in_dir = tmp.path().join("in");
        std::fs::create_dir_all(&in_dir).unwrap();
        std::fs::copy(fixture_dir().join("IM00001.dcm"), in_dir.join("a.dcm")).unwrap();
        let opts = DeidOptions::new(key(1));
        for out in [
            in_dir.join("deid"),
            in_dir.clone(),
            in_dir.join("x/../y"),
            tmp.path().join("in/./z"),
            tmp.path().to_path_buf(),
        ] {
            let err = deid_folder(&in_dir, &out, &opts).unwrap_err().to_string();
            assert!(
                err.contains("outside the input"),
                "{}: {err}",
                out.display()
            );
        }
        assert_eq!(
            std::fs::read_dir(&in_dir).unwrap().count(),
            1,
            "nothing created"
        );
        let sibling = tmp.path().join("in-deid");
        assert_eq!(
            deid_folder(&in_dir, &sibling, &opts).unwrap().written.len(),
            1
        );
    }

    #[test]
    fn pseudonym_goes_into_patient_name_and_id() {
        let src = fixture_dir().join("IM00003.dcm");
        let mut obj = OpenFileOptions::new().open_file(&src).unwrap();
        let mut opts = DeidOptions::new(key(2));
        opts.patient_pseudonym = Some("TKA-0042".to_string());
        let report = deid_object(&mut obj, &src, &opts).unwrap();
        assert_eq!(strs(&obj, tags::PATIENT_NAME), "TKA-0042");
        assert_eq!(strs(&obj, tags::PATIENT_ID), "TKA-0042");
        assert!(report.counts.dummied >= 2);
        opts.patient_pseudonym = Some("MUSTERMANN^ERIKA".to_string());
        assert!(deid_object(&mut obj, &src, &opts).is_err());
    }
}
