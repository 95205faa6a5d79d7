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
    let case = dir.path().join("small");
    let r = arthrocut(&[
        "synth",
        "--out",
        case.to_str().unwrap(),
        "--profile",
        "small",
        "--seed",
        "3",
    ]);
    assert!(r.ok, "{}", r.stderr);
    check(&case);
}

#[test]
fn independent_readers_accept_the_noise_free_variant() {
    check(noise_free_case());
}
