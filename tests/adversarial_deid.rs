//! De-identification gaps found by the adversarial review (issue 18, finding 12): one test
//! per part of the finding, each building DICOM inputs from the fixture's CT slices, running
//! `arthrocut deid IN OUT` and reading the output files back.

mod common;

use std::path::{Path, PathBuf};

use common::*;
use dicom_core::value::{C, DataSetSequence};
use dicom_core::{DataElement, PrimitiveValue, Tag, VR};
use dicom_dictionary_std::tags;
use dicom_object::{DefaultDicomObject, InMemDicomObject, OpenFileOptions};

/// Slice `n` (1-based) of the fixture's CT series, opened.
fn fixture_slice(n: usize) -> DefaultDicomObject {
    let p = fixture().join(format!("imaging/ct_dicom/IM{n:05}.dcm"));
    OpenFileOptions::new().open_file(&p).unwrap()
}

fn text(tag: Tag, vr: VR, v: &str) -> DataElement<InMemDicomObject> {
    DataElement::new(tag, vr, PrimitiveValue::from(v))
}

fn seq(tag: Tag, items: Vec<InMemDicomObject>) -> DataElement<InMemDicomObject> {
    DataElement::new(tag, VR::SQ, DataSetSequence::from(items))
}

/// A code item (Code Sequence Macro).
fn code(value: &str, scheme: &str, meaning: &str) -> InMemDicomObject {
    InMemDicomObject::from_element_iter([
        text(tags::CODE_VALUE, VR::SH, value),
        text(tags::CODING_SCHEME_DESIGNATOR, VR::SH, scheme),
        text(tags::CODE_MEANING, VR::LO, meaning),
    ])
}

/// Runs `arthrocut deid` on `in_dir` into `out_dir` with a fixed key.
fn run_deid(tmp: &Path, in_dir: &Path, out_dir: &Path) -> Run {
    let key = tmp.join("key");
    std::fs::write(&key, [0x42u8; 48]).unwrap();
    arthrocut(&[
        "deid",
        in_dir.to_str().unwrap(),
        out_dir.to_str().unwrap(),
        "--key-file",
        key.to_str().unwrap(),
    ])
}

/// Every `.dcm` file below `dir`.
fn outputs(dir: &Path) -> Vec<PathBuf> {
    if !dir.exists() {
        return Vec::new();
    }
    tree(dir)
        .into_iter()
        .map(|p| dir.join(p))
        .filter(|p| p.extension().is_some_and(|e| e == "dcm"))
        .collect()
}

/// De-identifies `obj` alone through the CLI; the output object and its bytes.
fn deid_one(obj: &DefaultDicomObject) -> (DefaultDicomObject, Vec<u8>) {
    let tmp = tempdir();
    let (in_dir, out_dir) = (tmp.path().join("in"), tmp.path().join("out"));
    std::fs::create_dir_all(&in_dir).unwrap();
    obj.write_to_file(in_dir.join("case.dcm")).unwrap();
    let r = run_deid(tmp.path(), &in_dir, &out_dir);
    assert!(r.ok, "{}{}", r.stdout, r.stderr);
    let files = outputs(&out_dir);
    assert_eq!(files.len(), 1, "{files:?}");
    let bytes = std::fs::read(&files[0]).unwrap();
    (OpenFileOptions::new().open_file(&files[0]).unwrap(), bytes)
}

/// The value of `tag` in `obj`, padding removed; panics when it is absent.
fn value(obj: &InMemDicomObject, tag: Tag) -> String {
    obj.element(tag)
        .unwrap_or_else(|_| panic!("{tag} missing"))
        .to_str()
        .unwrap()
        .trim_end_matches(['\0', ' '])
        .to_string()
}

/// Item `i` of the sequence `tag` in `obj`.
fn item(obj: &InMemDicomObject, tag: Tag, i: usize) -> &InMemDicomObject {
    let items = obj
        .element(tag)
        .unwrap_or_else(|_| panic!("{tag} missing"))
        .items()
        .unwrap_or_else(|| panic!("{tag} is no sequence"));
    &items[i]
}

fn contains(hay: &[u8], needle: &str) -> bool {
    hay.windows(needle.len()).any(|w| w == needle.as_bytes())
}

/// Finding 12, part 1: code items inside sequences survived — the CodeValue and
/// CodeMeaning of a PersonIdentificationCodeSequence (D in Table E.1-1), of unlisted code
/// sequences and of local coding schemes, and free text in the items of kept sequences.
#[test]
fn finding_12_code_items_inside_sequences_are_cleaned() {
    let mut obj = fixture_slice(1);
    // D in Table E.1-1: the items stay, every value in them is a dummy.
    obj.put(seq(
        tags::PERSON_IDENTIFICATION_CODE_SEQUENCE,
        vec![code("EMP4711", "99HOSPSTAFF", "Dr. Hans Mueller, Ortho")],
    ));
    // Not in the table: a procedure code of a local scheme.
    obj.put(seq(
        tags::PROCEDURE_CODE_SEQUENCE,
        vec![code("TKA-SMITHJ", "99LOCAL", "TKA left for John Smith")],
    ));
    // A technical code sequence: the standard code stays, the local one is cleaned.
    obj.put(seq(
        tags::ANATOMIC_REGION_SEQUENCE,
        vec![
            code("72696002", "SCT", "Knee"),
            code("K1", "99LOCAL", "Knee of Erika Musterfrau"),
        ],
    ));
    // A kept (U) sequence: its item is cleaned like the top level, at every depth.
    let mut source = InMemDicomObject::from_element_iter([
        text(
            tags::REFERENCED_SOP_CLASS_UID,
            VR::UI,
            "1.2.840.10008.5.1.4.1.1.2",
        ),
        text(tags::REFERENCED_SOP_INSTANCE_UID, VR::UI, "1.2.3.4.5.6.7.8"),
        text(tags::CONTRAST_BOLUS_AGENT, VR::LO, "Erika Musterfrau"),
        text(tags::VIEW_POSITION, VR::CS, "MUSTERFRAU ERIKA"),
        text(tags::MANUFACTURER, VR::LO, "Clinic of Dr Mueller"),
        seq(
            tags::PURPOSE_OF_REFERENCE_CODE_SEQUENCE,
            vec![code("121320", "DCM", "Uncompressed predecessor")],
        ),
    ]);
    source.put(seq(
        tags::PERSON_IDENTIFICATION_CODE_SEQUENCE,
        vec![code("EMP0815", "99HOSPSTAFF", "Nurse Gisela Mueller")],
    ));
    // An unlisted sequence holding a code item with a standard scheme: not technical.
    source.put(seq(
        tags::PERFORMED_PROTOCOL_CODE_SEQUENCE,
        vec![code("123", "DCM", "Protocol of Hans Mueller")],
    ));
    obj.put(seq(tags::SOURCE_IMAGE_SEQUENCE, vec![source]));

    let (out, bytes) = deid_one(&obj);

    let person = item(&out, tags::PERSON_IDENTIFICATION_CODE_SEQUENCE, 0);
    assert_eq!(value(person, tags::CODE_VALUE), "REMOVED");
    assert_eq!(value(person, tags::CODING_SCHEME_DESIGNATOR), "REMOVED");
    assert_eq!(value(person, tags::CODE_MEANING), "REMOVED");

    let procedure = item(&out, tags::PROCEDURE_CODE_SEQUENCE, 0);
    assert_eq!(value(procedure, tags::CODE_VALUE), "");
    assert_eq!(value(procedure, tags::CODING_SCHEME_DESIGNATOR), "");
    assert_eq!(value(procedure, tags::CODE_MEANING), "");

    let knee = item(&out, tags::ANATOMIC_REGION_SEQUENCE, 0);
    assert_eq!(value(knee, tags::CODE_VALUE), "72696002");
    assert_eq!(value(knee, tags::CODING_SCHEME_DESIGNATOR), "SCT");
    assert_eq!(value(knee, tags::CODE_MEANING), "Knee");
    let local = item(&out, tags::ANATOMIC_REGION_SEQUENCE, 1);
    assert_eq!(value(local, tags::CODE_VALUE), "");
    assert_eq!(value(local, tags::CODE_MEANING), "");

    let source = item(&out, tags::SOURCE_IMAGE_SEQUENCE, 0);
    assert_eq!(value(source, tags::CONTRAST_BOLUS_AGENT), "");
    assert_eq!(value(source, tags::VIEW_POSITION), "");
    assert_eq!(value(source, tags::MANUFACTURER), "");
    assert!(value(source, tags::REFERENCED_SOP_INSTANCE_UID).starts_with("2.25."));
    let purpose = item(source, tags::PURPOSE_OF_REFERENCE_CODE_SEQUENCE, 0);
    assert_eq!(value(purpose, tags::CODE_VALUE), "121320");
    assert_eq!(
        value(purpose, tags::CODE_MEANING),
        "Uncompressed predecessor"
    );
    let nested = item(source, tags::PERSON_IDENTIFICATION_CODE_SEQUENCE, 0);
    assert_eq!(value(nested, tags::CODE_VALUE), "REMOVED");
    assert_eq!(value(nested, tags::CODE_MEANING), "REMOVED");
    let protocol = item(source, tags::PERFORMED_PROTOCOL_CODE_SEQUENCE, 0);
    assert_eq!(value(protocol, tags::CODE_VALUE), "");
    assert_eq!(value(protocol, tags::CODE_MEANING), "");

    for needle in [
        "EMP4711",
        "EMP0815",
        "99HOSPSTAFF",
        "Mueller",
        "SMITH",
        "Smith",
        "Musterfrau",
        "MUSTERFRAU",
        "Erika",
        "Gisela",
        "1.2.3.4.5.6.7.8",
    ] {
        assert!(!contains(&bytes, needle), "{needle:?} survived");
    }
}

/// Finding 12, part 2: Manufacturer, ManufacturerModelName and BodyPartExamined were
/// copied verbatim, and so was any CS attribute. Now Manufacturer is written only as a
/// known maker's name, the model name is emptied, BodyPartExamined keeps only a known
/// term, and CS attributes outside the technical list are emptied.
#[test]
fn finding_12_manufacturer_and_body_part_are_not_copied_verbatim() {
    // Free text in all three, and a name in a CS attribute that is not technical.
    let mut obj = fixture_slice(2);
    obj.put(text(tags::MANUFACTURER, VR::LO, "St Mary Hospital Biomed"));
    obj.put(text(
        tags::MANUFACTURER_MODEL_NAME,
        VR::LO,
        "CT3 basement Dr Mueller",
    ));
    obj.put(text(tags::BODY_PART_EXAMINED, VR::CS, "MUELLER HANS"));
    obj.put(text(tags::VIEW_POSITION, VR::CS, "JOHN DOE"));
    obj.put(text(tags::PATIENT_ORIENTATION, VR::CS, "lower case note"));
    let (out, bytes) = deid_one(&obj);
    assert_eq!(value(&out, tags::MANUFACTURER), "");
    assert_eq!(value(&out, tags::MANUFACTURER_MODEL_NAME), "");
    assert_eq!(value(&out, tags::BODY_PART_EXAMINED), "");
    assert_eq!(value(&out, tags::VIEW_POSITION), "");
    // Technical, but not a well-formed CS value.
    assert_eq!(value(&out, tags::PATIENT_ORIENTATION), "");
    // Technical CS attributes stay.
    assert_eq!(value(&out, tags::MODALITY), "CT");
    assert_eq!(value(&out, tags::PATIENT_POSITION), "FFS");
    assert!(value(&out, tags::IMAGE_TYPE).starts_with("ORIGINAL"));
    for needle in [
        "St Mary", "basement", "Mueller", "MUELLER", "JOHN DOE", "note",
    ] {
        assert!(!contains(&bytes, needle), "{needle:?} survived");
    }

    // Known values are written in the list's spelling, not copied.
    let mut obj = fixture_slice(3);
    obj.put(text(tags::MANUFACTURER, VR::LO, "siemens "));
    obj.put(text(tags::MANUFACTURER_MODEL_NAME, VR::LO, "SOMATOM Force"));
    obj.put(text(tags::BODY_PART_EXAMINED, VR::CS, "KNEE"));
    let (out, bytes) = deid_one(&obj);
    assert_eq!(value(&out, tags::MANUFACTURER), "SIEMENS");
    assert_eq!(value(&out, tags::MANUFACTURER_MODEL_NAME), "");
    assert_eq!(value(&out, tags::BODY_PART_EXAMINED), "KNEE");
    assert!(!contains(&bytes, "siemens") && !contains(&bytes, "SOMATOM"));

    // The fixture's own values: an unknown maker and its model are emptied.
    let (out, _) = deid_one(&fixture_slice(4));
    assert_eq!(value(&out, tags::MANUFACTURER), "");
    assert_eq!(value(&out, tags::MANUFACTURER_MODEL_NAME), "");
    assert_eq!(value(&out, tags::BODY_PART_EXAMINED), "KNEE");
}

/// Finding 12, part 3: only BurnedInAnnotation = YES was refused; `YES\NO`, `yes`, an
/// empty value or several values went through. Now anything but exactly one `NO` (padding
/// ignored) is refused, naming the file and the tag; an absent attribute is accepted.
#[test]
fn finding_12_burned_in_annotation_other_than_no_is_refused() {
    let strs =
        |v: &[&str]| PrimitiveValue::Strs(v.iter().map(|s| s.to_string()).collect::<C<String>>());
    let bad: Vec<(&str, PrimitiveValue)> = vec![
        ("yes-no", strs(&["YES", "NO"])),
        ("no-no", strs(&["NO", "NO"])),
        ("lower-yes", PrimitiveValue::from("yes")),
        ("lower-no", PrimitiveValue::from("no")),
        ("empty", PrimitiveValue::Empty),
        ("yes", PrimitiveValue::from("YES")),
        ("nope", PrimitiveValue::from("NOPE")),
        ("backslash", PrimitiveValue::from("YES\\NO")),
    ];
    let good: Vec<(&str, Option<PrimitiveValue>)> = vec![
        ("no", Some(PrimitiveValue::from("NO"))),
        ("no-padded", Some(PrimitiveValue::from("NO  "))),
        ("no-leading-space", Some(PrimitiveValue::from(" NO"))),
        ("no-nul", Some(PrimitiveValue::from("NO\0"))),
        ("absent", None),
    ];
    let tmp = tempdir();
    let (in_dir, out_dir) = (tmp.path().join("in"), tmp.path().join("out"));
    std::fs::create_dir_all(&in_dir).unwrap();
    let mut slice = 10;
    for (name, v) in &bad {
        let mut obj = fixture_slice(slice);
        slice += 1;
        obj.put(DataElement::new(
            tags::BURNED_IN_ANNOTATION,
            VR::CS,
            v.clone(),
        ));
        obj.write_to_file(in_dir.join(format!("bad-{name}.dcm")))
            .unwrap();
    }
    for (name, v) in &good {
        let mut obj = fixture_slice(slice);
        slice += 1;
        match v {
            Some(v) => {
                obj.put(DataElement::new(
                    tags::BURNED_IN_ANNOTATION,
                    VR::CS,
                    v.clone(),
                ));
            }
            None => {
                obj.remove_element(tags::BURNED_IN_ANNOTATION);
            }
        }
        obj.write_to_file(in_dir.join(format!("good-{name}.dcm")))
            .unwrap();
    }

    let r = run_deid(tmp.path(), &in_dir, &out_dir);
    assert!(!r.ok, "refused files make the run fail: {}", r.stdout);
    let refused: Vec<&str> = r
        .stderr
        .lines()
        .filter(|l| l.contains("refused:"))
        .collect();
    assert_eq!(refused.len(), bad.len(), "{}", r.stderr);
    for (name, _) in &bad {
        let file = format!("bad-{name}.dcm");
        let line = refused
            .iter()
            .find(|l| l.contains(&file))
            .unwrap_or_else(|| panic!("{file} not refused: {}", r.stderr));
        assert!(
            line.contains("(0028,0301)") && line.contains("not NO"),
            "{line}"
        );
    }
    assert!(
        refused
            .iter()
            .any(|l| l.contains("bad-yes-no.dcm") && l.contains("2 values")),
        "{}",
        r.stderr
    );
    assert!(!r.stderr.contains("good-"), "{}", r.stderr);

    let written = outputs(&out_dir);
    assert_eq!(written.len(), good.len(), "{written:?}");
    let mut with_flag = 0;
    for p in &written {
        let o = OpenFileOptions::new().open_file(p).unwrap();
        if o.get(tags::BURNED_IN_ANNOTATION).is_some() {
            assert_eq!(value(&o, tags::BURNED_IN_ANNOTATION).trim(), "NO");
            with_flag += 1;
        }
    }
    assert_eq!(with_flag, good.len() - 1);

    // The library names the same in its error.
    let mut obj = fixture_slice(30);
    obj.put(DataElement::new(
        tags::BURNED_IN_ANNOTATION,
        VR::CS,
        strs(&["YES", "NO"]),
    ));
    let key = arthrocut::ingest::deid::DeidKey::from_secret(&[7u8; 32]).unwrap();
    let opts = arthrocut::ingest::deid::DeidOptions::new(key);
    let src = Path::new("in/slice-30.dcm");
    let err = arthrocut::ingest::deid::deid_object(&mut obj, src, &opts)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("slice-30.dcm") && err.contains("(0028,0301)") && err.contains("YES"),
        "{err}"
    );
}
