//! Independent readers accept what the generator writes: pydicom, nibabel, the Python
//! `mcap` + `mcap-ros2-support` and `rosbags` CDR decoders, Pillow and `jsonschema` (the
//! script is `tests/python/check_case.py`; `tests/run.sh` installs its packages).

mod common;

use std::path::Path;
use std::process::Command;

use common::*;

fn check(case: &Path) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let out = Command::new(python())
        .arg(root.join("tests/python/check_case.py"))
        .arg(case)
        .arg("--schemas")
        .arg(root.join("schemas"))
        .output()
        .expect("python runs");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        out.status.success(),
        "independent readers rejected {}:\n{text}",
        case.display()
    );
}

#[test]
fn independent_readers_accept_the_fixture() {
    check(&fixture());
}

#[test]
fn independent_readers_accept_a_small_case() {
    let dir = tempdir();
    let case = synth_case(dir.path(), "small", "small", "3", false);
    check(&case);
}

#[test]
fn independent_readers_accept_the_noise_free_variant() {
    check(noise_free_case());
}

/// `arthrocut volume` output read by nibabel equals pydicom's own read of the DICOM series,
/// and nibabel's read of the NIfTI source (`tests/python/check_volume.py`).
fn check_volume(src: &Path, flag: &str, out_name: &str) {
    let dir = tempdir();
    let out = dir.path().join(out_name);
    let r = arthrocut(&[
        "volume",
        src.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(r.ok, "{}", r.stderr);
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let res = Command::new(python())
        .arg(root.join("tests/python/check_volume.py"))
        .arg(&out)
        .arg(flag)
        .arg(src)
        .output()
        .expect("python runs");
    let text = String::from_utf8_lossy(&res.stdout);
    eprintln!("{text}");
    assert!(
        res.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&res.stderr)
    );
}

#[test]
fn pydicom_and_nibabel_agree_with_the_volume_command() {
    check_volume(&fixture().join("imaging/ct_dicom"), "--dicom", "ct.nii.gz");
    check_volume(
        &fixture().join("imaging/ct.nii.gz"),
        "--nifti",
        "ct_from_nifti.nii",
    );
    check_volume(&fixture().join("imaging/mr.nii.gz"), "--nifti", "mr.nii.gz");
}
