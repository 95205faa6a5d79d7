//! DICOM pixel decoding against encoders arthrocut shares no code with: the fixture CT
//! series re-encoded by pydicom (deflate, RLE), pydicom + OpenJPEG (JPEG 2000 lossless) and
//! Pillow/libjpeg (JPEG baseline), see `tests/python/write_compressed_series.py`.

mod common;

use std::path::Path;
use std::process::Command;

use arthrocut::ingest::dicom::{DicomSeriesReader, read_dicom_series};
use common::*;

#[test]
fn compressed_series_decode_to_the_uncompressed_values() {
    let tmp = tempdir();
    let script =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/write_compressed_series.py");
    let src = fixture().join("imaging/ct_dicom");
    let out = Command::new(python())
        .arg(script)
        .arg(&src)
        .arg(tmp.path())
        .output()
        .expect("python runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    let reader = DicomSeriesReader::default();
    let plain = read_dicom_series(&src, &reader).unwrap();
    for (variant, ts) in [
        ("deflate", "1.2.840.10008.1.2.1.99"),
        ("rle", "1.2.840.10008.1.2.5"),
        ("j2k", "1.2.840.10008.1.2.4.90"),
    ] {
        let v = read_dicom_series(&tmp.path().join(variant), &reader).unwrap();
        assert_eq!(
            v.provenance.transfer_syntax.as_deref(),
            Some(ts),
            "{variant}"
        );
        assert_eq!(v.geometry, plain.geometry, "{variant}");
        let differing = v
            .voxels
            .iter()
            .zip(&plain.voxels)
            .filter(|(a, b)| a != b)
            .count();
        eprintln!(
            "{variant:<8} {ts:<24} {} voxels, {differing} differ from the uncompressed series",
            v.voxels.len()
        );
        assert_eq!(differing, 0, "{variant}");
    }

    // JPEG baseline is lossy: compare with libjpeg's (Pillow's) decode of the same bytes.
    let dir = tmp.path().join("jpeg");
    let v = read_dicom_series(&dir, &reader).unwrap();
    assert_eq!(
        v.provenance.transfer_syntax.as_deref(),
        Some("1.2.840.10008.1.2.4.50")
    );
    let bytes = std::fs::read(dir.join("expected.f32")).unwrap();
    let expected: Vec<f32> = bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    let mut names: Vec<String> = v
        .provenance
        .sources
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    let slice_order = names.clone();
    names.sort();
    let plane = v.dims()[0] * v.dims()[1];
    let (mut worst, mut sum) = (0f32, 0f64);
    for (k, name) in slice_order.iter().enumerate() {
        let s = names.binary_search(name).unwrap();
        for (a, b) in v.voxels[k * plane..(k + 1) * plane]
            .iter()
            .zip(&expected[s * plane..(s + 1) * plane])
        {
            worst = worst.max((a - b).abs());
            sum += f64::from((a - b).abs());
        }
    }
    eprintln!(
        "jpeg     baseline: worst |Δ| vs libjpeg {worst}, mean {:.4}",
        sum / v.voxels.len() as f64
    );
    assert!(worst <= 1.0, "JPEG decode differs from libjpeg by {worst}");
}
