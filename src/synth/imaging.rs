//! Voxelizes the analytic knee into the preoperative CT (DICOM series + NIfTI) and a
//! separately acquired, sagittal T1-weighted MR (NIfTI, its own patient frame).

use std::path::Path;

use nalgebra::{Matrix4, Point3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;

use super::anatomy::Anatomy;
use super::dicom_write::{DicomIdentity, SeriesSpec, write_series};
use super::nifti_write::{NiftiData, write_nifti};
use crate::error::Result;
use crate::geom::{Pose, VolumeGeometry};

/// CT noise, HU (1 σ).
pub const CT_NOISE_HU: f64 = 18.0;
/// MR noise, intensity units (1 σ).
pub const MR_NOISE: f64 = 14.0;
/// Stored CT value = HU − this intercept.
pub const CT_RESCALE_INTERCEPT: f64 = -1024.0;

/// Samples the CT: stored values (`HU + 1024`, 12 bits) in i-fastest order.
pub fn ct_stored(anatomy: &Anatomy, geom: &VolumeGeometry, seed: u64, noise: bool) -> Vec<u16> {
    let [nx, ny, _] = geom.dims;
    let anat_from_ct = anatomy.ct_from_anat.inverse();
    let ramp = geom.spacing_mm()[0].max(0.5);
    let mut out = vec![0u16; geom.len()];
    out.par_chunks_mut(nx * ny)
        .enumerate()
        .for_each(|(k, slice)| {
            let mut rng =
                ChaCha8Rng::seed_from_u64(seed ^ (k as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
            let n = Normal::new(0.0, CT_NOISE_HU).expect("valid sigma");
            for j in 0..ny {
                for i in 0..nx {
                    let p = anat_from_ct * geom.index_to_lps([i as f64, j as f64, k as f64]);
                    let mut hu = anatomy.hu_at(&p.coords, ramp);
                    if noise {
                        hu += n.sample(&mut rng);
                    }
                    slice[i + nx * j] =
                        (hu - CT_RESCALE_INTERCEPT).round().clamp(0.0, 4095.0) as u16;
                }
            }
        });
    out
}

/// Samples the MR (in its own frame; `ct_from_mr` places it on the anatomy).
pub fn mr_values(
    anatomy: &Anatomy,
    geom: &VolumeGeometry,
    ct_from_mr: &Pose,
    seed: u64,
    noise: bool,
) -> Vec<i16> {
    let [nx, ny, _] = geom.dims;
    let anat_from_mr = anatomy.ct_from_anat.inverse() * ct_from_mr;
    let mut out = vec![0i16; geom.len()];
    out.par_chunks_mut(nx * ny)
        .enumerate()
        .for_each(|(k, slice)| {
            let mut rng =
                ChaCha8Rng::seed_from_u64(seed ^ (k as u64).wrapping_mul(0xD1B5_4A32_D192_ED03));
            let n = Normal::new(0.0, MR_NOISE).expect("valid sigma");
            for j in 0..ny {
                for i in 0..nx {
                    let p = anat_from_mr * geom.index_to_lps([i as f64, j as f64, k as f64]);
                    let mut v = anatomy.mr_at(&p.coords);
                    if noise {
                        v = (v + n.sample(&mut rng)).abs(); // magnitude images are non-negative
                    }
                    slice[i + nx * j] = v.round().clamp(0.0, 4095.0) as i16;
                }
            }
        });
    out
}

/// An axial CT geometry centred near `knee_ct`.
pub fn ct_geometry(dims: [usize; 3], spacing_mm: [f64; 3], knee_ct: Point3<f64>) -> VolumeGeometry {
    let origin = [0, 1, 2].map(|a| knee_ct[a] - (dims[a] as f64 - 1.0) * spacing_mm[a] / 2.0);
    // Snap the origin to 0.01 mm, as scanners report it.
    let origin = origin.map(|o| (o * 100.0).round() / 100.0);
    VolumeGeometry::axis_aligned(dims, spacing_mm, origin)
}

/// A sagittal MR geometry (i → posterior, j → inferior, k → left) centred on `centre_mr`.
pub fn mr_geometry(
    dims: [usize; 3],
    spacing_mm: [f64; 3],
    centre_mr: Point3<f64>,
) -> VolumeGeometry {
    let dirs = [[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]];
    let mut m = Matrix4::identity();
    for (c, d) in dirs.iter().enumerate() {
        for r in 0..3 {
            m[(r, c)] = d[r] * spacing_mm[c];
        }
    }
    let half = nalgebra::Vector4::new(
        (dims[0] as f64 - 1.0) / 2.0,
        (dims[1] as f64 - 1.0) / 2.0,
        (dims[2] as f64 - 1.0) / 2.0,
        0.0,
    );
    let offset = m * half;
    for r in 0..3 {
        m[(r, 3)] = ((centre_mr[r] - offset[r]) * 100.0).round() / 100.0;
    }
    VolumeGeometry {
        dims,
        lps_from_index: m,
    }
}

/// Writes the CT as a DICOM series and as NIfTI, both from the same stored values.
pub fn write_ct(
    dicom_dir: &Path,
    nifti_path: &Path,
    geom: &VolumeGeometry,
    stored: &[u16],
    identity: &DicomIdentity,
    seed: u64,
) -> Result<usize> {
    let spec = SeriesSpec {
        geometry: geom,
        stored,
        bits_stored: 12,
        rescale_slope: 1.0,
        rescale_intercept: CT_RESCALE_INTERCEPT,
        window_center: 400.0,
        window_width: 1800.0,
        modality: "CT",
        identity,
        seed,
        kvp: 120.0,
        manufacturer: "ACME Medical",
        model: "Synthia CT 128",
    };
    let files = write_series(dicom_dir, &spec)?;
    let raw: Vec<i16> = stored.iter().map(|&v| v as i16).collect();
    write_nifti(
        nifti_path,
        geom,
        NiftiData::I16 {
            raw: &raw,
            scl_slope: 1.0,
            scl_inter: CT_RESCALE_INTERCEPT as f32,
        },
        "arthrocut synth CT (HU = raw - 1024)",
    )?;
    Ok(files.len())
}

/// Writes the MR as NIfTI.
pub fn write_mr(path: &Path, geom: &VolumeGeometry, values: &[i16]) -> Result<()> {
    write_nifti(
        path,
        geom,
        NiftiData::I16 {
            raw: values,
            scl_slope: 1.0,
            scl_inter: 0.0,
        },
        "arthrocut synth MR T1 sagittal",
    )
}
