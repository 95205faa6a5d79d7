//! Preoperative imaging against ground truth and against itself: the fixture CT read from
//! its DICOM series and from its NIfTI export, the MR, the validated plan and registration,
//! and each refusal of a malformed plan or registration.

mod common;

use std::fs;
use std::path::Path;

use arthrocut::ingest::case_streams::Case;
use arthrocut::ingest::dicom::{DicomSeriesReader, read_dicom_series};
use arthrocut::ingest::nifti::read_nifti;
use arthrocut::ingest::preop::{MrStatus, PreopOptions, read_preop};
use arthrocut::ingest::volume::{Modality, VolumeFormat, VolumeLimits};
use arthrocut::synth;
use common::*;
use serde_json::Value;

fn worst_affine_difference(a: &nalgebra::Matrix4<f64>, b: &[[f64; 4]; 4]) -> f64 {
    (0..4)
        .flat_map(|r| (0..4).map(move |c| (r, c)))
        .map(|(r, c)| (a[(r, c)] - b[r][c]).abs())
        .fold(0.0, f64::max)
}

#[test]
fn dicom_and_nifti_give_the_same_ct_and_both_match_truth() {
    let truth = synth::read_truth(&fixture()).unwrap();
    let dicom = read_dicom_series(
        &fixture().join("imaging/ct_dicom"),
        &DicomSeriesReader::default(),
    )
    .unwrap();
    let nifti = read_nifti(
        &fixture().join("imaging/ct.nii.gz"),
        &VolumeLimits::default(),
    )
    .unwrap();
    assert_eq!(dicom.provenance.format, VolumeFormat::Dicom);
    assert!(matches!(nifti.provenance.format, VolumeFormat::Nifti1));
    assert_eq!(dicom.dims(), truth.ct.dims);
    assert_eq!(nifti.dims(), truth.ct.dims);
    let d_dicom = worst_affine_difference(dicom.lps_from_index(), &truth.ct.lps_from_index);
    let d_nifti = worst_affine_difference(nifti.lps_from_index(), &truth.ct.lps_from_index);
    eprintln!("CT affine vs truth: DICOM {d_dicom:.2e} mm, NIfTI {d_nifti:.2e} mm");
    assert!(d_dicom < 1e-4 && d_nifti < 1e-4, "{d_dicom} {d_nifti}");
    let differing = dicom
        .voxels
        .iter()
        .zip(&nifti.voxels)
        .filter(|(a, b)| a != b)
        .count();
    assert_eq!(
        differing, 0,
        "voxels differ between the DICOM and NIfTI reads"
    );
    let (lo, hi) = dicom.value_range().unwrap();
    eprintln!("CT: {:?} voxels, HU {lo}..{hi}", dicom.dims());
    assert!(
        lo >= -1024.0 && hi >= 1000.0,
        "bone should reach ≥ 1000 HU: {lo}..{hi}"
    );

    let mr = read_nifti(
        &fixture().join("imaging/mr.nii.gz"),
        &VolumeLimits::default(),
    )
    .unwrap();
    let d_mr = worst_affine_difference(mr.lps_from_index(), &truth.mr.lps_from_index);
    eprintln!("MR affine vs truth: {d_mr:.2e} mm");
    assert_eq!(mr.dims(), truth.mr.dims);
    assert!(d_mr < 1e-4, "{d_mr}");
}

#[test]
fn the_fixture_preop_validates_with_a_registered_mr() {
    let case = Case::open(&fixture()).unwrap();
    let p = read_preop(&case, &PreopOptions::default()).unwrap();
    assert_eq!(p.ct.modality, Modality::Ct);
    assert_eq!(p.mr.as_ref().unwrap().modality, Modality::Mr);
    assert_eq!(p.mr_status, MrStatus::Registered);
    assert_eq!(p.plan.planes.len(), 6);
}

fn edit_json(path: &Path, f: impl FnOnce(&mut Value)) {
    let mut v: Value = serde_json::from_slice(&fs::read(path).unwrap()).unwrap();
    f(&mut v);
    fs::write(path, serde_json::to_vec_pretty(&v).unwrap()).unwrap();
}

#[test]
fn malformed_plans_and_registrations_are_refused_with_file_and_reason() {
    type Edit = fn(&mut Value);
    let plan_cases: &[(&str, Edit, &[&str])] = &[
        (
            "non-unit normal",
            |v| v["planes"][0]["normal"][0] = Value::from(0.9),
            &["normal", "not 1"],
        ),
        (
            "a plane missing",
            |v| {
                v["planes"].as_array_mut().unwrap().pop();
            },
            &["exactly once"],
        ),
        (
            "landmark outside the CT",
            |v| {
                let (_, l) = v["landmarks"]
                    .as_object_mut()
                    .unwrap()
                    .iter_mut()
                    .next()
                    .unwrap();
                l["position_mm"][0] = Value::from(5000.0);
            },
            &["lies outside the CT volume"],
        ),
        (
            "entry point off the plane",
            |v| {
                let x = v["planes"][1]["entry_mm"][2].as_f64().unwrap();
                v["planes"][1]["entry_mm"][2] = Value::from(x + 2.0);
            },
            &["off the plane"],
        ),
        (
            "self-crossing resection window",
            |v| {
                v["planes"][2]["window"] = serde_json::json!({
                    "polygon_mm": [[0.0, 0.0], [10.0, 10.0], [10.0, 0.0], [0.0, 12.0]]
                });
            },
            &["posterior_condyle", "not a simple polygon"],
        ),
    ];
    let reg_cases: &[(&str, Edit, &[&str])] = &[
        (
            "reflection",
            |v| {
                for c in 0..4 {
                    let x = v["femur_marker_from_ct"]["matrix"][0][c].as_f64().unwrap();
                    v["femur_marker_from_ct"]["matrix"][0][c] = Value::from(-x);
                }
            },
            &["femur_marker_from_ct", "determinant"],
        ),
        (
            "scaled rotation",
            |v| {
                let x = v["ct_from_mr"]["matrix"][1][1].as_f64().unwrap();
                v["ct_from_mr"]["matrix"][1][1] = Value::from(x * 1.01);
            },
            &["ct_from_mr", "orthonormal"],
        ),
    ];
    let tmp = tempdir();
    for (k, (file, cases)) in [("plan.json", plan_cases), ("registration.json", reg_cases)]
        .iter()
        .enumerate()
    {
        for (j, (name, edit, expect)) in cases.iter().enumerate() {
            let dir = tmp.path().join(format!("c{k}{j}"));
            copy_dir(&fixture(), &dir);
            edit_json(&dir.join(file), *edit);
            let e = read_preop(&Case::open(&dir).unwrap(), &PreopOptions::default())
                .unwrap_err()
                .to_string();
            eprintln!("{name:<28} → {e}");
            assert!(e.contains(file), "{name}: {e}");
            for s in *expect {
                assert!(e.contains(s), "{name}: {e}");
            }
        }
    }
}

#[test]
fn deid_command_leaves_no_identifier_and_the_same_volume() {
    use dicom_dictionary_std::tags;
    let tmp = tempdir();
    let key = tmp.path().join("key");
    fs::write(&key, [0x5au8; 48]).unwrap();
    let src = fixture().join("imaging/ct_dicom");
    let out = tmp.path().join("deid");
    let r = arthrocut(&[
        "deid",
        src.to_str().unwrap(),
        out.to_str().unwrap(),
        "--key-file",
        key.to_str().unwrap(),
    ]);
    assert!(r.ok, "{}", r.stderr);

    // Identifying values of the input, read with dicom-object.
    let first = fs::read_dir(&src).unwrap().next().unwrap().unwrap().path();
    let obj = dicom_object::open_file(&first).unwrap();
    let mut secrets = Vec::new();
    for tag in [
        tags::PATIENT_NAME,
        tags::PATIENT_ID,
        tags::PATIENT_BIRTH_DATE,
        tags::ACCESSION_NUMBER,
        tags::INSTITUTION_NAME,
        tags::REFERRING_PHYSICIAN_NAME,
        tags::STUDY_INSTANCE_UID,
        tags::SERIES_INSTANCE_UID,
        tags::FRAME_OF_REFERENCE_UID,
        tags::STUDY_DATE,
    ] {
        if let Ok(e) = obj.element(tag) {
            let v = e
                .to_str()
                .unwrap()
                .trim_end_matches('\0')
                .trim()
                .to_string();
            if v.len() >= 4 {
                secrets.push(v.clone());
                secrets.extend(v.split('^').filter(|p| p.len() >= 4).map(str::to_string));
            }
        }
    }
    assert!(
        secrets.len() >= 8,
        "the fixture should carry a synthetic identity: {secrets:?}"
    );
    let mut files = Vec::new();
    let mut stack = vec![out.clone()];
    while let Some(d) = stack.pop() {
        for e in fs::read_dir(d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p)
            } else {
                files.push(p)
            }
        }
    }
    assert_eq!(files.len(), 56);
    for f in &files {
        let bytes = fs::read(f).unwrap();
        let path_text = f.to_string_lossy();
        for s in &secrets {
            let found =
                bytes.windows(s.len()).any(|w| w == s.as_bytes()) || path_text.contains(s.as_str());
            assert!(!found, "{s:?} survives in {}", f.display());
        }
    }
    let a = read_dicom_series(&src, &DicomSeriesReader::default()).unwrap();
    let b = read_dicom_series(&out, &DicomSeriesReader::default()).unwrap();
    assert_eq!(a.geometry, b.geometry);
    assert!(a.voxels == b.voxels, "pixels changed");
    assert_ne!(a.provenance.series_uid, b.provenance.series_uid);
    eprintln!(
        "deid: {} files, {} identifying values checked absent, volume unchanged",
        files.len(),
        secrets.len()
    );
}

#[test]
fn nifti2_written_by_nibabel_reads_like_the_nifti1_source() {
    let tmp = tempdir();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/write_nifti2.py");
    for (src, out, extra) in [
        ("ct.nii.gz", "ct2.nii.gz", None),
        ("mr.nii.gz", "mr2_be.nii", Some("--big-endian")),
    ] {
        let src = fixture().join("imaging").join(src);
        let out = tmp.path().join(out);
        let mut cmd = std::process::Command::new(python());
        cmd.arg(&script).arg(&src).arg(&out).args(extra);
        let r = cmd.output().expect("python runs");
        assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
        let a = read_nifti(&src, &VolumeLimits::default()).unwrap();
        let b = read_nifti(&out, &VolumeLimits::default()).unwrap();
        assert_eq!(b.provenance.format, VolumeFormat::Nifti2);
        assert_eq!(a.dims(), b.dims());
        let d = (a.lps_from_index() - b.lps_from_index()).abs().max();
        assert!(d < 1e-4, "{}: affine differs by {d}", out.display());
        assert!(a.voxels == b.voxels, "{}: voxels differ", out.display());
        eprintln!(
            "{}: NIfTI-2 by nibabel, affine Δ {d:.1e} mm, voxels identical",
            out.display()
        );
    }
}

#[test]
fn an_mr_without_ct_from_mr_is_reported_unregistered() {
    let tmp = tempdir();
    copy_dir(&fixture(), tmp.path());
    edit_json(&tmp.path().join("registration.json"), |v| {
        v.as_object_mut().unwrap().remove("ct_from_mr");
    });
    let p = read_preop(&Case::open(tmp.path()).unwrap(), &PreopOptions::default()).unwrap();
    assert_eq!(p.mr_status, MrStatus::Unregistered);
    let r = arthrocut(&["inspect", tmp.path().to_str().unwrap()]);
    assert!(
        r.ok && r.stdout.contains("MR: Unregistered"),
        "{}{}",
        r.stdout,
        r.stderr
    );
}

/// Issue 19, finding 9: the MR as a DICOM series (`files.mr_dicom`), read by the CT's rules
/// (with modality MR preferred), gives the MR NIfTI's volume: the same grid and affine, and
/// values within half a stored step. A folder that also holds a CT series reads the MR.
#[test]
fn an_mr_dicom_series_reads_like_the_mr_nifti() {
    let tmp = tempdir();
    copy_dir(&fixture(), tmp.path());
    let nii = read_nifti(
        &tmp.path().join("imaging/mr.nii.gz"),
        &VolumeLimits::default(),
    )
    .unwrap();
    let (lo, hi) = nii.value_range().unwrap();
    let slope = f64::from(hi - lo) / 4095.0;
    let stored: Vec<u16> = nii
        .voxels
        .iter()
        .map(|&v| ((f64::from(v) - f64::from(lo)) / slope).round() as u16)
        .collect();
    let identity = synth::dicom_write::DicomIdentity::synthetic(7);
    let dir = tmp.path().join("imaging/mr_dicom");
    synth::dicom_write::write_series(
        &dir.join("mr"),
        &synth::dicom_write::SeriesSpec {
            geometry: &nii.geometry,
            stored: &stored,
            bits_stored: 12,
            rescale_slope: slope,
            rescale_intercept: f64::from(lo),
            window_center: 0.0,
            window_width: 1000.0,
            modality: "MR",
            identity: &identity,
            seed: 7,
            kvp: 0.0,
            manufacturer: "ACME Medical",
            model: "Synthia MR",
        },
    )
    .unwrap();
    // The CT series beside it: the rule prefers modality MR for the MR.
    copy_dir(&tmp.path().join("imaging/ct_dicom"), &dir.join("ct"));
    let toml = tmp.path().join("case.toml");
    let text = fs::read_to_string(&toml).unwrap();
    assert!(text.contains("mr_nifti = \"imaging/mr.nii.gz\""));
    fs::write(
        &toml,
        text.replace(
            "mr_nifti = \"imaging/mr.nii.gz\"",
            "mr_dicom = \"imaging/mr_dicom\"",
        ),
    )
    .unwrap();
    let p = read_preop(&Case::open(tmp.path()).unwrap(), &PreopOptions::default()).unwrap();
    let mr = p.mr.unwrap();
    assert_eq!(mr.modality, Modality::Mr);
    assert_eq!(mr.provenance.format, VolumeFormat::Dicom);
    assert_eq!(p.mr_status, MrStatus::Registered);
    assert_eq!(mr.geometry.dims, nii.geometry.dims);
    // The same grid, perhaps re-indexed (the series is sorted along the slice normal, and
    // a NIfTI may step the other way): nii⁻¹ · mr is a signed permutation with an integer
    // shift, and each voxel is compared with the NIfTI's at the same position.
    let nii_here = values_on_grid(
        "MR",
        mr.lps_from_index(),
        mr.dims(),
        nii.lps_from_index(),
        nii.dims(),
        &nii.voxels,
    );
    let worst = mr
        .voxels
        .iter()
        .zip(&nii_here)
        .map(|(&a, &b)| f64::from(a - b).abs())
        .fold(0.0, f64::max);
    assert!(
        worst <= slope / 2.0 + 1e-3,
        "values off by {worst} (step {slope})"
    );
    assert!(
        mr.provenance
            .warnings
            .iter()
            .any(|w| w.contains("modality MR")),
        "{:?}",
        mr.provenance.warnings
    );
    // inspect shows it.
    let r = arthrocut(&["inspect", tmp.path().to_str().unwrap(), "--json"]);
    assert!(r.ok, "{}", r.stderr);
    let v: Value = serde_json::from_str(&r.stdout).unwrap();
    assert_eq!(v["volumes"][1]["format"], "dicom");
    assert_eq!(v["volumes"][1]["modality"], "mr");
    // Naming a stack without its series is refused by the contract.
    fs::write(
        &toml,
        fs::read_to_string(&toml).unwrap() + "\n[imaging]\nmr_stack = 1\n",
    )
    .unwrap();
    let e = Case::open(tmp.path()).unwrap_err().to_string();
    assert!(
        e.contains("imaging.mr_stack needs imaging.mr_series_uid"),
        "{e}"
    );
}
