//! Writes a volume as a NIfTI-1 single file (`.nii` or `.nii.gz`) whose sform and qform both
//! hold the geometry's RAS affine.
//!
//! The 348-byte header is written here rather than through `nifti::writer::WriterOptions`:
//! that writer always overwrites `scl_slope`/`scl_inter` with 1/0 (so an `i16` volume with
//! intercept −1024 cannot be written), and it only writes to a path it rewrites itself. The
//! gzip stream is made with `flate2::GzBuilder` with mtime 0, no file name and OS 255, so
//! the bytes depend only on the inputs.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

use flate2::{Compression, GzBuilder};
use nalgebra::{Matrix3, Matrix4, Rotation3, UnitQuaternion};

use crate::error::{Error, IoContext, Result};
use crate::geom::VolumeGeometry;

/// How voxels are stored in the NIfTI file.
#[derive(Debug, Clone, Copy)]
pub enum NiftiData<'a> {
    /// Signed 16-bit values; the real value is `raw * scl_slope + scl_inter`.
    I16 {
        /// Values, `i` fastest then `j` then `k`.
        raw: &'a [i16],
        /// Scale factor (must be finite and non-zero).
        scl_slope: f32,
        /// Offset, e.g. −1024 for CT numbers.
        scl_inter: f32,
    },
    /// 32-bit floats stored as they are, `i` fastest then `j` then `k`.
    F32(&'a [f32]),
}

impl NiftiData<'_> {
    fn len(&self) -> usize {
        match self {
            NiftiData::I16 { raw, .. } => raw.len(),
            NiftiData::F32(v) => v.len(),
        }
    }
}

/// The qform parameters of an affine whose 3×3 part is orthogonal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Qform {
    /// Quaternion `b`, `c`, `d` (the `a` component is `sqrt(1 − b² − c² − d²)` ≥ 0).
    pub bcd: [f64; 3],
    /// `qoffset_x`, `qoffset_y`, `qoffset_z` in mm.
    pub offset: [f64; 3],
    /// Voxel sizes `pixdim[1..=3]` in mm.
    pub pixdim: [f64; 3],
    /// `pixdim[0]`: +1, or −1 when the affine is left-handed.
    pub qfac: f64,
}

/// Tolerance on the cosine between two affine axes for the qform to be written.
const ORTHO_TOL: f64 = 1e-6;

/// The NIfTI qform of `affine`, or `None` when its axes are not orthogonal (sheared) or
/// degenerate. A determinant −1 gives `qfac = −1` with the third column flipped, as the
/// NIfTI-1 standard prescribes.
pub fn qform_from_affine(affine: &Matrix4<f64>) -> Option<Qform> {
    let m: Matrix3<f64> = affine.fixed_view::<3, 3>(0, 0).into_owned();
    let pixdim = [0, 1, 2].map(|c| m.column(c).norm());
    if pixdim.iter().any(|&p| !(p.is_finite() && p > 0.0)) {
        return None;
    }
    let mut r = m;
    for (c, p) in pixdim.iter().enumerate() {
        r.column_mut(c).unscale_mut(*p);
    }
    for (a, b) in [(0, 1), (0, 2), (1, 2)] {
        if r.column(a).dot(&r.column(b)).abs() > ORTHO_TOL {
            return None;
        }
    }
    let qfac = if r.determinant() < 0.0 {
        r.column_mut(2).neg_mut();
        -1.0
    } else {
        1.0
    };
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    let sign = if q.w < 0.0 { -1.0 } else { 1.0 };
    Some(Qform {
        bcd: [q.i * sign, q.j * sign, q.k * sign],
        offset: [affine[(0, 3)], affine[(1, 3)], affine[(2, 3)]],
        pixdim,
        qfac,
    })
}

/// The 352 bytes before the voxels: header plus an empty extension block.
fn header_bytes(
    path: &Path,
    geometry: &VolumeGeometry,
    data: &NiftiData,
    description: &str,
) -> Result<Vec<u8>> {
    let affine = geometry.ras_from_index();
    if affine.iter().any(|v| !v.is_finite()) {
        return Err(Error::invalid(path, "the volume affine is not finite"));
    }
    if !description.is_ascii() || description.len() > 79 {
        return Err(Error::invalid(
            path,
            format!("description must be ASCII of at most 79 bytes: {description:?}"),
        ));
    }
    let mut dims = [0i16; 3];
    for (d, &n) in dims.iter_mut().zip(&geometry.dims) {
        *d = i16::try_from(n)
            .map_err(|_| Error::invalid(path, format!("dimension {n} exceeds NIfTI-1's 32767")))?;
    }
    let (datatype, bitpix, slope, inter) = match *data {
        NiftiData::I16 {
            scl_slope,
            scl_inter,
            ..
        } => {
            if !(scl_slope.is_finite() && scl_slope != 0.0 && scl_inter.is_finite()) {
                return Err(Error::invalid(
                    path,
                    format!("scl_slope {scl_slope} / scl_inter {scl_inter} unusable"),
                ));
            }
            (4i16, 16i16, scl_slope, scl_inter)
        }
        NiftiData::F32(_) => (16, 32, 1.0, 0.0),
    };
    let qform = qform_from_affine(&affine);
    let spacing = geometry.spacing_mm();

    let mut h = Vec::with_capacity(352);
    let i32_ = |h: &mut Vec<u8>, v: i32| h.extend_from_slice(&v.to_le_bytes());
    let i16_ = |h: &mut Vec<u8>, v: i16| h.extend_from_slice(&v.to_le_bytes());
    let f32_ = |h: &mut Vec<u8>, v: f64| h.extend_from_slice(&(v as f32).to_le_bytes());
    i32_(&mut h, 348); // sizeof_hdr
    h.extend_from_slice(&[0; 10 + 18]); // data_type, db_name
    i32_(&mut h, 0); // extents
    i16_(&mut h, 0); // session_error
    h.push(b'r'); // regular
    h.push(0); // dim_info
    for v in [3, dims[0], dims[1], dims[2], 1, 1, 1, 1] {
        i16_(&mut h, v);
    }
    for _ in 0..3 {
        f32_(&mut h, 0.0); // intent_p1..3
    }
    i16_(&mut h, 0); // intent_code
    i16_(&mut h, datatype);
    i16_(&mut h, bitpix);
    i16_(&mut h, 0); // slice_start
    let qfac = qform.map_or(
        if affine.determinant() < 0.0 {
            -1.0
        } else {
            1.0
        },
        |q| q.qfac,
    );
    let pixdim = qform.map_or(spacing, |q| q.pixdim);
    for v in [qfac, pixdim[0], pixdim[1], pixdim[2], 1.0, 1.0, 1.0, 1.0] {
        f32_(&mut h, v);
    }
    f32_(&mut h, 352.0); // vox_offset
    h.extend_from_slice(&slope.to_le_bytes());
    h.extend_from_slice(&inter.to_le_bytes());
    i16_(&mut h, 0); // slice_end
    h.push(0); // slice_code
    h.push(2); // xyzt_units: NIFTI_UNITS_MM, time unknown
    for _ in 0..4 {
        f32_(&mut h, 0.0); // cal_max, cal_min, slice_duration, toffset
    }
    i32_(&mut h, 0); // glmax
    i32_(&mut h, 0); // glmin
    let mut descrip = [0u8; 80];
    descrip[..description.len()].copy_from_slice(description.as_bytes());
    h.extend_from_slice(&descrip);
    h.extend_from_slice(&[0; 24]); // aux_file
    i16_(&mut h, if qform.is_some() { 1 } else { 0 }); // qform_code: scanner
    i16_(&mut h, 1); // sform_code: scanner
    let (bcd, offset) = qform.map_or(([0.0; 3], [0.0; 3]), |q| (q.bcd, q.offset));
    for v in bcd.into_iter().chain(offset) {
        f32_(&mut h, v);
    }
    for r in 0..3 {
        for c in 0..4 {
            f32_(&mut h, affine[(r, c)]);
        }
    }
    h.extend_from_slice(&[0; 16]); // intent_name
    h.extend_from_slice(b"n+1\0");
    debug_assert_eq!(h.len(), 348);
    h.extend_from_slice(&[0; 4]); // no extensions
    Ok(h)
}

fn write_body(out: &mut impl Write, header: &[u8], data: &NiftiData) -> std::io::Result<()> {
    out.write_all(header)?;
    const CHUNK: usize = 1 << 16;
    let mut buf = Vec::with_capacity(CHUNK * 4);
    match data {
        NiftiData::I16 { raw, .. } => {
            for chunk in raw.chunks(CHUNK) {
                buf.clear();
                buf.extend(chunk.iter().flat_map(|v| v.to_le_bytes()));
                out.write_all(&buf)?;
            }
        }
        NiftiData::F32(values) => {
            for chunk in values.chunks(CHUNK) {
                buf.clear();
                buf.extend(chunk.iter().flat_map(|v| v.to_le_bytes()));
                out.write_all(&buf)?;
            }
        }
    }
    Ok(())
}

/// Writes a NIfTI-1 single-file (.nii or .nii.gz by extension) volume with sform and qform both set (codes 1 = scanner) from the geometry's RAS affine (VolumeGeometry::ras_from_index), xyzt_units mm, pixdim = spacing, qfac correct for the affine's handedness, descrip with no PHI ("arthrocut synth").
///
/// A sheared affine, which a qform cannot represent, is written with sform only
/// (qform_code 0). Values are little endian, `i` fastest; `description` must be ASCII of at
/// most 79 bytes and should carry no PHI.
pub fn write_nifti(
    path: &Path,
    geometry: &VolumeGeometry,
    data: NiftiData,
    description: &str,
) -> Result<()> {
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
    let gz = if name.ends_with(".nii.gz") {
        true
    } else if name.ends_with(".nii") {
        false
    } else {
        return Err(Error::invalid(
            path,
            "NIfTI output must end in .nii or .nii.gz",
        ));
    };
    if data.len() != geometry.len() || geometry.is_empty() {
        return Err(Error::invalid(
            path,
            format!("{} values for dims {:?}", data.len(), geometry.dims),
        ));
    }
    let header = header_bytes(path, geometry, &data, description)?;
    let file = BufWriter::new(File::create(path).at(path)?);
    if gz {
        let mut enc = GzBuilder::new()
            .mtime(0)
            .operating_system(255)
            .write(file, Compression::fast());
        write_body(&mut enc, &header, &data).at(path)?;
        enc.finish().at(path)?.flush().at(path)?;
    } else {
        let mut file = file;
        write_body(&mut file, &header, &data).at(path)?;
        file.flush().at(path)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;
    use nifti::{IntoNdArray, NiftiObject, ReaderOptions};

    fn temp_path(name: &str) -> std::path::PathBuf {
        std::env::temp_dir().join(format!("arthrocut-test-{}-{name}", std::process::id()))
    }

    /// Sagittal-like MR: i runs anterior→posterior, j superior→inferior, k right→left, then
    /// tilted 12° — a permuted, oblique, left-handed (in RAS) geometry.
    fn sagittal_geometry() -> VolumeGeometry {
        let mut m = Matrix4::zeros();
        let spacing = [0.6, 0.9, 3.0];
        let axes = [
            Vector3::new(0.0, 1.0, 0.0),
            Vector3::new(0.0, 0.0, -1.0),
            Vector3::new(1.0, 0.0, 0.0),
        ];
        let tilt = crate::geom::rotation_deg(Vector3::new(0.3, 0.1, 1.0), 12.0).rotation;
        for (c, (a, s)) in axes.iter().zip(spacing).enumerate() {
            let v = tilt * a * s;
            for r in 0..3 {
                m[(r, c)] = v[r];
            }
        }
        m[(0, 3)] = 31.25;
        m[(1, 3)] = -118.5;
        m[(2, 3)] = 74.125;
        m[(3, 3)] = 1.0;
        VolumeGeometry {
            dims: [6, 5, 4],
            lps_from_index: m,
        }
    }

    fn qform_matrix(h: &nifti::NiftiHeader) -> Matrix4<f64> {
        let (b, c, d) = (h.quatern_b as f64, h.quatern_c as f64, h.quatern_d as f64);
        let a = (1.0 - (b * b + c * c + d * d)).max(0.0).sqrt();
        let r = Matrix3::new(
            a * a + b * b - c * c - d * d,
            2.0 * (b * c - a * d),
            2.0 * (b * d + a * c),
            2.0 * (b * c + a * d),
            a * a + c * c - b * b - d * d,
            2.0 * (c * d - a * b),
            2.0 * (b * d - a * c),
            2.0 * (c * d + a * b),
            a * a + d * d - c * c - b * b,
        );
        let qfac = if h.pixdim[0] < 0.0 { -1.0 } else { 1.0 };
        let s = Matrix3::from_diagonal(&Vector3::new(
            h.pixdim[1] as f64,
            h.pixdim[2] as f64,
            qfac * h.pixdim[3] as f64,
        ));
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&(r * s));
        m[(0, 3)] = h.quatern_x as f64;
        m[(1, 3)] = h.quatern_y as f64;
        m[(2, 3)] = h.quatern_z as f64;
        m
    }

    fn sform_matrix(h: &nifti::NiftiHeader) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        for (r, row) in [h.srow_x, h.srow_y, h.srow_z].iter().enumerate() {
            for c in 0..4 {
                m[(r, c)] = row[c] as f64;
            }
        }
        m
    }

    #[test]
    fn i16_gz_round_trip_with_oblique_permuted_geometry() {
        let g = sagittal_geometry();
        let ras = g.ras_from_index();
        assert!(ras.determinant() < 0.0, "test wants a left-handed affine");
        let raw: Vec<i16> = (0..g.len()).map(|v| (v as i16) * 37 - 900).collect();
        let data = NiftiData::I16 {
            raw: &raw,
            scl_slope: 1.0,
            scl_inter: -1024.0,
        };
        let path = temp_path("mr.nii.gz");
        write_nifti(&path, &g, data, "arthrocut synth").unwrap();

        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(&bytes[..10], &[0x1f, 0x8b, 8, 0, 0, 0, 0, 0, 4, 255]);
        let obj = ReaderOptions::new().read_file(&path).unwrap();
        let h = obj.header().clone();
        assert_eq!((h.sform_code, h.qform_code, h.xyzt_units), (1, 1, 2));
        assert_eq!((h.scl_slope, h.scl_inter), (1.0, -1024.0));
        assert_eq!(&h.dim[..4], &[3, 6, 5, 4]);
        assert_eq!(h.pixdim[0], -1.0);
        assert!((h.pixdim[1] - 0.6).abs() < 1e-6 && (h.pixdim[3] - 3.0).abs() < 1e-6);
        assert!(h.descrip.starts_with(b"arthrocut synth\0"));
        assert!(
            (sform_matrix(&h) - ras).abs().max() < 1e-5,
            "sform {}",
            sform_matrix(&h)
        );
        assert!(
            (qform_matrix(&h) - ras).abs().max() < 1e-5,
            "qform {} vs {ras}",
            qform_matrix(&h)
        );

        let vol = obj.into_volume().into_ndarray::<f32>().unwrap();
        assert_eq!(vol.shape(), &[6, 5, 4]);
        for (i, j, k) in [(0, 0, 0), (5, 0, 0), (1, 4, 0), (2, 3, 3), (5, 4, 3)] {
            let want = raw[g.linear(i, j, k)] as f32 - 1024.0;
            assert_eq!(vol[[i, j, k]], want, "voxel {i},{j},{k}");
        }

        write_nifti(&path, &g, data, "arthrocut synth").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), bytes);
        let _ = std::fs::remove_file(&path);
    }

    #[test]
    fn f32_plain_right_handed_and_sheared() {
        let g = VolumeGeometry::axis_aligned([3, 2, 2], [0.5, 0.5, 1.0], [-10.0, 20.0, -30.0]);
        let vals: Vec<f32> = (0..g.len()).map(|v| v as f32 * 0.25 - 1.0).collect();
        let path = temp_path("ct.nii");
        write_nifti(&path, &g, NiftiData::F32(&vals), "arthrocut synth").unwrap();
        let obj = ReaderOptions::new().read_file(&path).unwrap();
        let h = obj.header().clone();
        assert_eq!(
            (h.pixdim[0], h.qform_code, h.datatype, h.vox_offset),
            (1.0, 1, 16, 352.0)
        );
        let ras = g.ras_from_index();
        assert!((qform_matrix(&h) - ras).abs().max() < 1e-6);
        assert!((sform_matrix(&h) - ras).abs().max() < 1e-6);
        let vol = obj.into_volume().into_ndarray::<f32>().unwrap();
        assert_eq!(vol[[2, 1, 0]], vals[g.linear(2, 1, 0)]);
        assert_eq!(vol[[1, 0, 1]], vals[g.linear(1, 0, 1)]);

        let mut sheared = g.clone();
        sheared.lps_from_index[(0, 2)] = 0.2;
        write_nifti(&path, &sheared, NiftiData::F32(&vals), "arthrocut synth").unwrap();
        let h = ReaderOptions::new()
            .read_file(&path)
            .unwrap()
            .header()
            .clone();
        assert_eq!((h.qform_code, h.sform_code), (0, 1));
        assert!((sform_matrix(&h) - sheared.ras_from_index()).abs().max() < 1e-6);
        let _ = std::fs::remove_file(&path);
    }

    #[test]
    fn qform_handles_half_turns_and_refusals() {
        // 180° about x (quaternion a = 0) and a pure axis permutation.
        for r in [
            Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0),
            Matrix3::new(0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0),
            Matrix3::new(0.0, 0.0, -1.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0),
        ] {
            let mut a = Matrix4::identity();
            a.fixed_view_mut::<3, 3>(0, 0).copy_from(&(r * 2.0));
            let q = qform_from_affine(&a).unwrap();
            let [b, c, d] = q.bcd;
            let w = (1.0 - (b * b + c * c + d * d)).max(0.0).sqrt();
            let rot = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, b, c, d));
            let mut back = rot.to_rotation_matrix().into_inner();
            back.column_mut(2).scale_mut(q.qfac);
            assert!((back - r).abs().max() < 1e-12, "{r} -> {back}");
            assert_eq!(q.pixdim, [2.0; 3]);
        }
        let g = VolumeGeometry::axis_aligned([2, 2, 2], [1.0; 3], [0.0; 3]);
        let path = temp_path("bad.nii.gz");
        let err = write_nifti(&path, &g, NiftiData::F32(&[0.0; 7]), "x").unwrap_err();
        assert!(err.to_string().contains("7 values"), "{err}");
        assert!(write_nifti(&temp_path("bad.img"), &g, NiftiData::F32(&[0.0; 8]), "x").is_err());
        let err = write_nifti(&path, &g, NiftiData::F32(&[0.0; 8]), &"d".repeat(80)).unwrap_err();
        assert!(err.to_string().contains("79 bytes"), "{err}");
        assert!(!path.exists());
    }
}
