//! Reader of single-file NIfTI volumes (`.nii`, `.nii.gz`), NIfTI-1 (348-byte header) and
//! NIfTI-2 (540-byte header), either byte order, into a [`Volume`].
//!
//! Both header versions are parsed here, by one code path, rather than through the `nifti`
//! crate: nifti-rs 0.18 rejects NIfTI-2 and its `affine()` panics on a bad qfac. The format
//! is chosen from content: gzip by its magic bytes `1f 8b`, the version and byte order by
//! `sizeof_hdr` (348 or 540, read little- and big-endian), then the magic string.
//!
//! Validate first, then stream: the whole header is checked (dimensions, datatype, scaling,
//! `vox_offset`, the affine that will be used) and the voxel count is bounded by
//! [`VolumeLimits`] before any voxel is read. Exactly `vox_offset + nvox · bytes_per_voxel`
//! bytes are then read from the (decompressed) stream through [`Read::take`], in chunks
//! converted to `f32` as they arrive; a stream holding fewer bytes is an error saying how
//! many were expected and found.
//!
//! The affine follows nibabel's rule: sform when `sform_code > 0`, else qform when
//! `qform_code > 0`, else the pixdim diagonal (NIfTI "method 1", with a warning). NIfTI world
//! is RAS; the first two rows are negated to give [`VolumeGeometry::lps_from_index`]. All
//! arithmetic is `f64` (NIfTI-1 `float32` fields convert exactly).

use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::Path;

use flate2::read::MultiGzDecoder;
use nalgebra::{Matrix3, Matrix4};

use crate::error::{Error, IoContext, Result};
use crate::geom::VolumeGeometry;
use crate::ingest::stream::StreamReader;
use crate::ingest::volume::{Modality, Provenance, Volume, VolumeFormat, VolumeLimits};

/// Largest `vox_offset` accepted (bytes of header extensions skipped before the voxels).
pub const MAX_VOX_OFFSET_BYTES: u64 = 1 << 30;

/// Tolerance on `quatern_b² + quatern_c² + quatern_d²` above 1 (float32 rounding).
const QUATERN_NORM_TOL: f64 = 1e-6;

/// Bytes read past the voxel block (to reach the gzip trailer and verify its CRC) before
/// giving up with a warning.
const MAX_TRAILING_BYTES: u64 = 1 << 20;

/// Voxels converted per chunk while streaming.
const CHUNK_VOXELS: usize = 1 << 16;

/// NIfTI-1 magic of a single `.nii` file.
const MAGIC_N1: &[u8; 4] = b"n+1\0";
/// NIfTI-1 magic of a `.hdr`/`.img` pair.
const MAGIC_PAIR1: &[u8; 4] = b"ni1\0";
/// NIfTI-2 magic of a single `.nii` file.
const MAGIC_N2: &[u8; 8] = b"n+2\0\r\n\x1a\n";
/// NIfTI-2 magic of a `.hdr`/`.img` pair (first four bytes).
const MAGIC_PAIR2: &[u8; 4] = b"ni2\0";

/// Reader of NIfTI-1/2 single files (`.nii`, `.nii.gz`) behind the [`StreamReader`] trait.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct NiftiReader {
    /// Caps checked before any voxel is read.
    pub limits: VolumeLimits,
}

impl StreamReader for NiftiReader {
    type Output = Volume;

    fn read(&self, path: &Path) -> Result<Volume> {
        read_nifti(path, &self.limits)
    }
}

/// NIfTI header version.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NiftiVersion {
    /// NIfTI-1: 348-byte header, `float32` fields, `int16` dimensions.
    Nifti1,
    /// NIfTI-2: 540-byte header, `float64` fields, `int64` dimensions.
    Nifti2,
}

impl NiftiVersion {
    /// Header size in bytes (`sizeof_hdr`).
    pub fn header_len_bytes(self) -> u64 {
        match self {
            NiftiVersion::Nifti1 => 348,
            NiftiVersion::Nifti2 => 540,
        }
    }

    /// Smallest `vox_offset` of a single file: the header plus the 4-byte extension flag.
    pub fn min_vox_offset_bytes(self) -> u64 {
        self.header_len_bytes() + 4
    }

    /// The matching [`VolumeFormat`].
    pub fn format(self) -> VolumeFormat {
        match self {
            NiftiVersion::Nifti1 => VolumeFormat::Nifti1,
            NiftiVersion::Nifti2 => VolumeFormat::Nifti2,
        }
    }
}

/// The header fields arthrocut uses, converted to one representation for both versions
/// (NIfTI-1 `int16`/`float32` values widen exactly). Parsing checks only `sizeof_hdr` and
/// the magic; [`NiftiHeader::geometry`] and [`read_nifti`] validate the rest. The free-text
/// `descrip`/`aux_file` fields are deliberately not kept (they may hold patient data).
#[derive(Debug, Clone, PartialEq)]
pub struct NiftiHeader {
    /// NIfTI-1 or NIfTI-2.
    pub version: NiftiVersion,
    /// True when the header (and the voxels) are big-endian.
    pub big_endian: bool,
    /// True when the file is a gzip stream (detected from the magic bytes `1f 8b`).
    pub gzip: bool,
    /// `dim[0]` = number of dimensions, `dim[1..=7]` = sizes.
    pub dim: [i64; 8],
    /// `datatype` code (`NIFTI_TYPE_*`).
    pub datatype: i16,
    /// `bitpix`: bits per voxel as the file claims.
    pub bitpix: i16,
    /// `pixdim`: `[0]` is qfac, `[1..=3]` voxel sizes in `xyzt_units`.
    pub pixdim: [f64; 8],
    /// `vox_offset`: byte offset of the voxels in the (decompressed) file.
    pub vox_offset: f64,
    /// `scl_slope` (0 or NaN: no scaling).
    pub scl_slope: f64,
    /// `scl_inter`.
    pub scl_inter: f64,
    /// `xyzt_units`: spatial unit in bits 0–2 (1 m, 2 mm, 3 µm), time unit in bits 3–5.
    pub xyzt_units: i32,
    /// `intent_code`.
    pub intent_code: i32,
    /// `qform_code` (`NIFTI_XFORM_*`; > 0 means the qform is set).
    pub qform_code: i32,
    /// `sform_code` (`NIFTI_XFORM_*`; > 0 means the sform is set).
    pub sform_code: i32,
    /// `quatern_b`, `quatern_c`, `quatern_d`.
    pub quatern_bcd: [f64; 3],
    /// `qoffset_x`, `qoffset_y`, `qoffset_z` in `xyzt_units`.
    pub qoffset: [f64; 3],
    /// `srow_x`, `srow_y`, `srow_z`: rows of the index → RAS sform.
    pub srow: [[f64; 4]; 3],
}

/// A header field that fails validation (turned into [`Error::AtRecord`] with the path).
#[derive(Debug)]
struct FieldError {
    field: String,
    message: String,
}

impl FieldError {
    fn new(field: impl Into<String>, message: impl Into<String>) -> Self {
        FieldError {
            field: field.into(),
            message: message.into(),
        }
    }

    fn at(self, path: &Path) -> Error {
        Error::at_record(path, format!("header field {}", self.field), self.message)
    }
}

type FieldResult<T> = std::result::Result<T, FieldError>;

/// Storage type of the voxels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Storage {
    U8,
    I8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
}

impl Storage {
    fn bytes(self) -> u64 {
        match self {
            Storage::U8 | Storage::I8 => 1,
            Storage::I16 | Storage::U16 => 2,
            Storage::I32 | Storage::U32 | Storage::F32 => 4,
            Storage::I64 | Storage::U64 | Storage::F64 => 8,
        }
    }
}

/// Name of a NIfTI `datatype` code.
pub fn datatype_name(code: i16) -> &'static str {
    match code {
        0 => "unknown",
        1 => "binary",
        2 => "uint8",
        4 => "int16",
        8 => "int32",
        16 => "float32",
        32 => "complex64",
        64 => "float64",
        128 => "rgb24",
        256 => "int8",
        512 => "uint16",
        768 => "uint32",
        1024 => "int64",
        1280 => "uint64",
        1536 => "float128",
        1792 => "complex128",
        2048 => "complex256",
        2304 => "rgba32",
        _ => "undefined",
    }
}

fn storage_of(code: i16) -> FieldResult<Storage> {
    Ok(match code {
        2 => Storage::U8,
        4 => Storage::I16,
        8 => Storage::I32,
        16 => Storage::F32,
        64 => Storage::F64,
        256 => Storage::I8,
        512 => Storage::U16,
        768 => Storage::U32,
        1024 => Storage::I64,
        1280 => Storage::U64,
        _ => {
            return Err(FieldError::new(
                "datatype",
                format!(
                    "datatype {code} ({}) is not supported; a scalar volume of uint8, int8, \
                     int16, uint16, int32, uint32, int64, uint64, float32 or float64 is needed",
                    datatype_name(code)
                ),
            ));
        }
    })
}

/// Little- or big-endian field access into a header buffer (offsets are constants below the
/// buffer length, checked by the caller).
struct Fields<'a> {
    b: &'a [u8],
    be: bool,
}

impl Fields<'_> {
    fn arr<const N: usize>(&self, off: usize) -> [u8; N] {
        let mut a = [0u8; N];
        a.copy_from_slice(&self.b[off..off + N]);
        a
    }
    fn i16(&self, off: usize) -> i16 {
        let a = self.arr(off);
        if self.be {
            i16::from_be_bytes(a)
        } else {
            i16::from_le_bytes(a)
        }
    }
    fn i32(&self, off: usize) -> i32 {
        let a = self.arr(off);
        if self.be {
            i32::from_be_bytes(a)
        } else {
            i32::from_le_bytes(a)
        }
    }
    fn i64(&self, off: usize) -> i64 {
        let a = self.arr(off);
        if self.be {
            i64::from_be_bytes(a)
        } else {
            i64::from_le_bytes(a)
        }
    }
    fn f32(&self, off: usize) -> f64 {
        let a = self.arr(off);
        f64::from(if self.be {
            f32::from_be_bytes(a)
        } else {
            f32::from_le_bytes(a)
        })
    }
    fn f64(&self, off: usize) -> f64 {
        let a = self.arr(off);
        if self.be {
            f64::from_be_bytes(a)
        } else {
            f64::from_le_bytes(a)
        }
    }
}

/// Shows header bytes readably in an error message.
fn show_bytes(b: &[u8]) -> String {
    b.iter()
        .flat_map(|&c| std::ascii::escape_default(c))
        .map(char::from)
        .collect()
}

/// Reads until `buf` is full or the stream ends; returns the bytes read.
fn fill(reader: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match reader.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

/// An opened NIfTI file: the (decompressed) byte stream and the parsed header.
struct Opened {
    reader: Box<dyn Read>,
    header: NiftiHeader,
    file_len_bytes: u64,
}

fn open(path: &Path) -> Result<Opened> {
    let mut file = File::open(path).at(path)?;
    let file_len_bytes = file.metadata().at(path)?.len();
    let mut magic = [0u8; 2];
    let n = fill(&mut file, &mut magic).at(path)?;
    file.seek(SeekFrom::Start(0)).at(path)?;
    let gzip = n == 2 && magic == [0x1f, 0x8b];
    let mut reader: Box<dyn Read> = if gzip {
        Box::new(MultiGzDecoder::new(BufReader::new(file)))
    } else {
        Box::new(BufReader::with_capacity(1 << 16, file))
    };
    let header = parse_header(path, &mut reader, gzip)?;
    Ok(Opened {
        reader,
        header,
        file_len_bytes,
    })
}

/// A read failure: for gzip a corrupt stream (a data error, named with the part being read),
/// otherwise the operating system's I/O error.
fn stream_error(path: &Path, gzip: bool, part: &str, e: std::io::Error) -> Error {
    if gzip {
        Error::at_record(
            path,
            part,
            format!("gzip stream: {e} (corrupt or truncated file)"),
        )
    } else {
        Error::io(path, e)
    }
}

fn stream_name(gzip: bool) -> &'static str {
    if gzip {
        "the decompressed gzip stream"
    } else {
        "the file"
    }
}

/// Reads and parses the header from the start of the (decompressed) stream.
fn parse_header(path: &Path, reader: &mut impl Read, gzip: bool) -> Result<NiftiHeader> {
    let mut buf = vec![0u8; 540];
    let n = fill(reader, &mut buf[..4]).map_err(|e| stream_error(path, gzip, "header", e))?;
    if n < 4 {
        return Err(Error::at_record(
            path,
            "header field sizeof_hdr",
            format!(
                "{} holds {n} bytes; a NIfTI header needs at least 348",
                stream_name(gzip)
            ),
        ));
    }
    let word = [buf[0], buf[1], buf[2], buf[3]];
    let (le, be) = (i32::from_le_bytes(word), i32::from_be_bytes(word));
    let (version, big_endian) = match (le, be) {
        (348, _) => (NiftiVersion::Nifti1, false),
        (540, _) => (NiftiVersion::Nifti2, false),
        (_, 348) => (NiftiVersion::Nifti1, true),
        (_, 540) => (NiftiVersion::Nifti2, true),
        _ => {
            return Err(Error::at_record(
                path,
                "header field sizeof_hdr",
                format!(
                    "{le} (little-endian) / {be} (big-endian); a NIfTI-1 header has 348, \
                     NIfTI-2 540: not a NIfTI file"
                ),
            ));
        }
    };
    let len = version.header_len_bytes() as usize;
    let got = fill(reader, &mut buf[4..len]).map_err(|e| stream_error(path, gzip, "header", e))?;
    if 4 + got < len {
        return Err(Error::at_record(
            path,
            "header",
            format!(
                "{} ends after {} bytes; the {version:?} header needs {len}",
                stream_name(gzip),
                4 + got
            ),
        ));
    }
    let f = Fields {
        b: &buf[..len],
        be: big_endian,
    };
    let pair_error = |magic: &[u8]| {
        Error::at_record(
            path,
            "header field magic",
            format!(
                "\"{}\" marks a two-file .hdr/.img pair, which is not supported; convert it \
                 to a single .nii or .nii.gz file",
                show_bytes(magic)
            ),
        )
    };
    let header = match version {
        NiftiVersion::Nifti1 => {
            let magic = &buf[344..348];
            if magic == MAGIC_PAIR1 {
                return Err(pair_error(magic));
            }
            if magic != MAGIC_N1 {
                return Err(Error::at_record(
                    path,
                    "header field magic",
                    format!(
                        "\"{}\" is not the NIfTI-1 magic \"n+1\\0\" (an Analyze 7.5 header?)",
                        show_bytes(magic)
                    ),
                ));
            }
            NiftiHeader {
                version,
                big_endian,
                gzip,
                dim: std::array::from_fn(|i| i64::from(f.i16(40 + 2 * i))),
                datatype: f.i16(70),
                bitpix: f.i16(72),
                pixdim: std::array::from_fn(|i| f.f32(76 + 4 * i)),
                vox_offset: f.f32(108),
                scl_slope: f.f32(112),
                scl_inter: f.f32(116),
                xyzt_units: i32::from(buf[123]),
                intent_code: i32::from(f.i16(68)),
                qform_code: i32::from(f.i16(252)),
                sform_code: i32::from(f.i16(254)),
                quatern_bcd: std::array::from_fn(|i| f.f32(256 + 4 * i)),
                qoffset: std::array::from_fn(|i| f.f32(268 + 4 * i)),
                srow: std::array::from_fn(|r| std::array::from_fn(|c| f.f32(280 + 16 * r + 4 * c))),
            }
        }
        NiftiVersion::Nifti2 => {
            let magic = &buf[4..12];
            if &magic[..4] == MAGIC_PAIR2 {
                return Err(pair_error(magic));
            }
            if magic != MAGIC_N2 {
                let hint = if &magic[..4] == b"n+2\0" {
                    " (its line-ending bytes are altered: was the file copied in text mode?)"
                } else {
                    ""
                };
                return Err(Error::at_record(
                    path,
                    "header field magic",
                    format!(
                        "\"{}\" is not the NIfTI-2 magic \"n+2\\0\\r\\n\\x1a\\n\"{hint}",
                        show_bytes(magic)
                    ),
                ));
            }
            let vox_offset = f.i64(168);
            NiftiHeader {
                version,
                big_endian,
                gzip,
                dim: std::array::from_fn(|i| f.i64(16 + 8 * i)),
                datatype: f.i16(12),
                bitpix: f.i16(14),
                pixdim: std::array::from_fn(|i| f.f64(104 + 8 * i)),
                // Exact below 2⁵³; anything larger fails the MAX_VOX_OFFSET_BYTES check.
                vox_offset: vox_offset as f64,
                scl_slope: f.f64(176),
                scl_inter: f.f64(184),
                xyzt_units: f.i32(500),
                intent_code: f.i32(504),
                qform_code: f.i32(344),
                sform_code: f.i32(348),
                quatern_bcd: std::array::from_fn(|i| f.f64(352 + 8 * i)),
                qoffset: std::array::from_fn(|i| f.f64(376 + 8 * i)),
                srow: std::array::from_fn(|r| std::array::from_fn(|c| f.f64(400 + 32 * r + 8 * c))),
            }
        }
    };
    Ok(header)
}

/// Reads only the header of a NIfTI-1/2 file (`.nii` or `.nii.gz`), e.g. for `inspect`.
/// Checks `sizeof_hdr` and the magic; call [`NiftiHeader::geometry`] to validate the rest.
pub fn read_nifti_header(path: &Path) -> Result<NiftiHeader> {
    Ok(open(path)?.header)
}

fn check_spacing(pixdim: &[f64; 8]) -> FieldResult<[f64; 3]> {
    let mut out = [0.0; 3];
    for (a, o) in out.iter_mut().enumerate() {
        let p = pixdim[a + 1];
        if !(p.is_finite() && p > 0.0) {
            return Err(FieldError::new(
                format!("pixdim[{}]", a + 1),
                format!("{p} is not a voxel size (must be finite and > 0)"),
            ));
        }
        *o = p;
    }
    Ok(out)
}

impl NiftiHeader {
    /// The [`VolumeFormat`] of this header.
    pub fn format(&self) -> VolumeFormat {
        self.version.format()
    }

    /// Grid size `[i, j, k]`, checking that the file holds one 3-D volume: `dim[0]` 3, or 4
    /// with `dim[4] = 1`, and `dim[1..=3]` ≥ 1.
    pub fn volume_dims(&self, path: &Path) -> Result<[usize; 3]> {
        self.dims_checked().map_err(|e| e.at(path))
    }

    fn dims_checked(&self) -> FieldResult<[usize; 3]> {
        let d = &self.dim;
        if !(3..=4).contains(&d[0]) {
            return Err(FieldError::new(
                "dim[0]",
                format!(
                    "{}-dimensional data; only a 3-D volume (dim[0] 3, or 4 with dim[4] = 1) \
                     is read",
                    d[0]
                ),
            ));
        }
        if d[0] == 4 && d[4] != 1 {
            return Err(FieldError::new(
                "dim[4]",
                format!(
                    "{}: a 4-D series of {} volumes; only a single 3-D volume is read \
                     (extract one volume first)",
                    d[4], d[4]
                ),
            ));
        }
        let mut out = [0usize; 3];
        for (a, o) in out.iter_mut().enumerate() {
            let n = d[a + 1];
            *o = usize::try_from(n).ok().filter(|&n| n >= 1).ok_or_else(|| {
                FieldError::new(
                    format!("dim[{}]", a + 1),
                    format!("{n} is not a grid size (must be ≥ 1)"),
                )
            })?;
        }
        Ok(out)
    }

    /// `sform` rows as a 4×4 index → RAS matrix, checked finite and non-singular.
    fn sform_ras(&self) -> FieldResult<Matrix4<f64>> {
        let names = ["srow_x", "srow_y", "srow_z"];
        let mut m = Matrix4::identity();
        for (r, row) in self.srow.iter().enumerate() {
            if let Some(v) = row.iter().find(|v| !v.is_finite()) {
                return Err(FieldError::new(names[r], format!("holds {v}")));
            }
            for (c, v) in row.iter().enumerate() {
                m[(r, c)] = *v;
            }
        }
        let m3: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
        let scale: f64 = (0..3).map(|c| m3.column(c).norm()).product();
        let det = m3.determinant();
        if scale == 0.0 || det.abs() <= 1e-9 * scale {
            return Err(FieldError::new(
                "srow_x/srow_y/srow_z",
                format!("the sform's 3×3 part is singular (determinant {det:e})"),
            ));
        }
        Ok(m)
    }

    /// qform (quaternion + pixdim + qfac) as a 4×4 index → RAS matrix.
    fn qform_ras(&self, warnings: &mut Vec<String>) -> FieldResult<Matrix4<f64>> {
        let qfac = match self.pixdim[0] {
            1.0 => 1.0,
            -1.0 => -1.0,
            0.0 => {
                warnings.push("pixdim[0] (qfac) is 0: treated as 1, as nibabel does".into());
                1.0
            }
            q => {
                return Err(FieldError::new(
                    "pixdim[0] (qfac)",
                    format!("{q}; the qform needs qfac = 1 or -1"),
                ));
            }
        };
        let spacing = check_spacing(&self.pixdim)?;
        let names = ["quatern_b", "quatern_c", "quatern_d"];
        for (v, name) in self.quatern_bcd.iter().zip(names) {
            if !v.is_finite() {
                return Err(FieldError::new(name, format!("holds {v}")));
            }
        }
        for (v, name) in self
            .qoffset
            .iter()
            .zip(["qoffset_x", "qoffset_y", "qoffset_z"])
        {
            if !v.is_finite() {
                return Err(FieldError::new(name, format!("holds {v}")));
            }
        }
        let [mut b, mut c, mut d] = self.quatern_bcd;
        let norm2 = b * b + c * c + d * d;
        if norm2 > 1.0 + QUATERN_NORM_TOL {
            return Err(FieldError::new(
                "quatern_b/quatern_c/quatern_d",
                format!("b² + c² + d² = {norm2} exceeds 1: not a rotation quaternion"),
            ));
        }
        let a = if norm2 >= 1.0 {
            // A half turn stored with rounding: renormalize (b, c, d), a = 0 (as nifti_io).
            let s = norm2.sqrt();
            (b, c, d) = (b / s, c / s, d / s);
            0.0
        } else {
            (1.0 - norm2).sqrt()
        };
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
        let s = Matrix3::from_diagonal(&nalgebra::Vector3::new(
            spacing[0],
            spacing[1],
            qfac * spacing[2],
        ));
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&(r * s));
        for (row, o) in self.qoffset.iter().enumerate() {
            m[(row, 3)] = *o;
        }
        Ok(m)
    }

    /// Millimetres per spatial unit of `xyzt_units`.
    fn mm_per_unit(&self, warnings: &mut Vec<String>) -> FieldResult<f64> {
        Ok(match self.xyzt_units & 7 {
            0 => {
                warnings.push("xyzt_units: spatial unit unknown (0), millimetres assumed".into());
                1.0
            }
            1 => {
                warnings.push("xyzt_units: metres, converted to millimetres".into());
                1000.0
            }
            2 => 1.0,
            3 => {
                warnings.push("xyzt_units: micrometres, converted to millimetres".into());
                1e-3
            }
            u => {
                return Err(FieldError::new(
                    "xyzt_units",
                    format!("spatial unit code {u} is not defined by NIfTI (1 m, 2 mm, 3 µm)"),
                ));
            }
        })
    }

    fn geometry_checked(&self) -> FieldResult<(VolumeGeometry, Vec<String>)> {
        let dims = self.dims_checked()?;
        let mut warnings = Vec::new();
        let mut ras = if self.sform_code > 0 {
            let m = self.sform_ras()?;
            if self.qform_code > 0
                && let Err(e) = self.qform_ras(&mut Vec::new())
            {
                warnings.push(format!(
                    "qform ignored (sform used); it is invalid: header field {}: {}",
                    e.field, e.message
                ));
            }
            m
        } else if self.qform_code > 0 {
            let m = self.qform_ras(&mut warnings)?;
            warnings.push("sform_code 0: qform used".into());
            m
        } else {
            let spacing = check_spacing(&self.pixdim)?;
            warnings.push(
                "sform_code and qform_code are 0: affine from pixdim only (no orientation or \
                 origin)"
                    .into(),
            );
            let mut m = Matrix4::identity();
            for (a, s) in spacing.iter().enumerate() {
                m[(a, a)] = *s;
            }
            m
        };
        let mm = self.mm_per_unit(&mut warnings)?;
        if mm != 1.0 {
            for r in 0..3 {
                for c in 0..4 {
                    ras[(r, c)] *= mm;
                }
            }
        }
        let mut lps = ras;
        for c in 0..4 {
            lps[(0, c)] = -lps[(0, c)];
            lps[(1, c)] = -lps[(1, c)];
        }
        Ok((
            VolumeGeometry {
                dims,
                lps_from_index: lps,
            },
            warnings,
        ))
    }

    /// The validated grid and index → LPS (mm) affine, with what was noticed and accepted
    /// (qform or pixdim fallback used, qfac 0, units converted). Errors name the header field.
    pub fn geometry(&self, path: &Path) -> Result<(VolumeGeometry, Vec<String>)> {
        self.geometry_checked().map_err(|e| e.at(path))
    }

    /// `(slope, intercept)` to apply, or `None` for no scaling (slope 0 or non-finite, as
    /// nibabel; or slope 1 with intercept 0).
    fn scaling(&self) -> FieldResult<Option<(f64, f64)>> {
        let (s, i) = (self.scl_slope, self.scl_inter);
        if s == 0.0 || !s.is_finite() {
            return Ok(None);
        }
        if !i.is_finite() {
            return Err(FieldError::new(
                "scl_inter",
                format!("{i} with scl_slope {s}: the intercept must be finite"),
            ));
        }
        Ok(if s == 1.0 && i == 0.0 {
            None
        } else {
            Some((s, i))
        })
    }

    fn vox_offset_checked(&self) -> FieldResult<u64> {
        let v = self.vox_offset;
        let min = self.version.min_vox_offset_bytes();
        if !(v.is_finite() && v.fract() == 0.0) {
            return Err(FieldError::new(
                "vox_offset",
                format!("{v} is not a whole number of bytes"),
            ));
        }
        if v < min as f64 || v > MAX_VOX_OFFSET_BYTES as f64 {
            return Err(FieldError::new(
                "vox_offset",
                format!(
                    "{v}: the voxels of a single-file {:?} must start at byte {min} or later \
                     (and at most {MAX_VOX_OFFSET_BYTES})",
                    self.version
                ),
            ));
        }
        Ok(v as u64)
    }
}

/// Everything about the voxel block, validated before reading it.
struct Layout {
    storage: Storage,
    nvox: u64,
    vox_offset_bytes: u64,
    data_bytes: u64,
    total_bytes: u64,
    scaling: Option<(f64, f64)>,
}

fn layout(h: &NiftiHeader, dims: [usize; 3], limits: &VolumeLimits) -> FieldResult<Layout> {
    let nvox = dims
        .iter()
        .try_fold(1u64, |acc, &n| acc.checked_mul(n as u64))
        .ok_or_else(|| {
            FieldError::new(
                "dim[1..=3]",
                format!("{dims:?}: the voxel count overflows 64 bits"),
            )
        })?;
    if nvox > limits.max_voxels {
        return Err(FieldError::new(
            "dim[1..=3]",
            format!(
                "{} × {} × {} = {nvox} voxels exceeds the limit of {} (VolumeLimits::max_voxels)",
                dims[0], dims[1], dims[2], limits.max_voxels
            ),
        ));
    }
    if usize::try_from(nvox).is_err() {
        return Err(FieldError::new(
            "dim[1..=3]",
            format!("{nvox} voxels do not fit this platform's address space"),
        ));
    }
    let storage = storage_of(h.datatype)?;
    let scaling = h.scaling()?;
    let vox_offset_bytes = h.vox_offset_checked()?;
    let overflow = || {
        FieldError::new(
            "vox_offset/dim/datatype",
            "the byte size of the voxel block overflows 64 bits",
        )
    };
    let data_bytes = nvox.checked_mul(storage.bytes()).ok_or_else(overflow)?;
    let total_bytes = vox_offset_bytes
        .checked_add(data_bytes)
        .ok_or_else(overflow)?;
    Ok(Layout {
        storage,
        nvox,
        vox_offset_bytes,
        data_bytes,
        total_bytes,
        scaling,
    })
}

/// Converts `bytes` (whole voxels) to `f32`, applying `scaling`, onto `out`.
fn decode_into(
    storage: Storage,
    be: bool,
    bytes: &[u8],
    scaling: Option<(f64, f64)>,
    out: &mut Vec<f32>,
) {
    fn run<const N: usize>(
        bytes: &[u8],
        scaling: Option<(f64, f64)>,
        out: &mut Vec<f32>,
        raw: impl Fn([u8; N]) -> f64,
    ) {
        let values = bytes.chunks_exact(N).map(|c| {
            let mut a = [0u8; N];
            a.copy_from_slice(c);
            raw(a)
        });
        match scaling {
            None => out.extend(values.map(|v| v as f32)),
            Some((s, i)) => out.extend(values.map(|v| (v * s + i) as f32)),
        }
    }
    macro_rules! int {
        ($t:ty, $n:literal) => {
            run::<$n>(bytes, scaling, out, |a| {
                (if be {
                    <$t>::from_be_bytes(a)
                } else {
                    <$t>::from_le_bytes(a)
                }) as f64
            })
        };
    }
    match storage {
        Storage::U8 => run::<1>(bytes, scaling, out, |a| f64::from(a[0])),
        Storage::I8 => run::<1>(bytes, scaling, out, |a| f64::from(a[0] as i8)),
        Storage::I16 => int!(i16, 2),
        Storage::U16 => int!(u16, 2),
        Storage::I32 => int!(i32, 4),
        Storage::U32 => int!(u32, 4),
        Storage::I64 => int!(i64, 8),
        Storage::U64 => int!(u64, 8),
        Storage::F32 => int!(f32, 4),
        Storage::F64 => int!(f64, 8),
    }
}

fn short_stream(path: &Path, h: &NiftiHeader, l: &Layout, found: u64) -> Error {
    Error::at_record(
        path,
        "voxel data (header fields vox_offset, dim, datatype)",
        format!(
            "the header needs {} bytes (vox_offset {} + {} voxels × {} bytes of {}), {} holds \
             only {found}",
            l.total_bytes,
            l.vox_offset_bytes,
            l.nvox,
            l.storage.bytes(),
            datatype_name(h.datatype),
            stream_name(h.gzip),
        ),
    )
}

/// Reads a NIfTI-1 or NIfTI-2 single file (`.nii` or `.nii.gz`, either byte order) into a
/// [`Volume`] with `Modality::Unknown` (the caller knows the modality). The header is
/// validated and the voxel count checked against `limits` before any voxel is read; errors
/// name the file and the header field.
pub fn read_nifti(path: &Path, limits: &VolumeLimits) -> Result<Volume> {
    let Opened {
        mut reader,
        header: h,
        file_len_bytes,
    } = open(path)?;
    let (geometry, mut warnings) = h.geometry(path)?;
    let l = layout(&h, geometry.dims, limits).map_err(|e| e.at(path))?;
    let expected_bits = (l.storage.bytes() * 8) as i16;
    if h.bitpix != expected_bits {
        warnings.push(format!(
            "bitpix {} does not match datatype {} ({expected_bits} bits); datatype used",
            h.bitpix,
            datatype_name(h.datatype)
        ));
    }
    if !h.gzip && file_len_bytes < l.total_bytes {
        return Err(short_stream(path, &h, &l, file_len_bytes));
    }

    let header_len = h.version.header_len_bytes();
    let skip = l.vox_offset_bytes - header_len;
    let skipped = std::io::copy(&mut (&mut reader).take(skip), &mut std::io::sink())
        .map_err(|e| stream_error(path, h.gzip, "header extensions", e))?;
    if skipped < skip {
        return Err(short_stream(path, &h, &l, header_len + skipped));
    }

    let nvox = l.nvox as usize; // fits: checked in `layout`
    let bpv = l.storage.bytes() as usize;
    // An uncompressed file was measured above; a gzip stream may hold less than its header
    // claims, so its buffer grows with the data actually decompressed (never beyond nvox).
    let mut voxels: Vec<f32> =
        Vec::with_capacity(if h.gzip { nvox.min(CHUNK_VOXELS) } else { nvox });
    let mut data = (&mut reader).take(l.data_bytes);
    let mut buf = vec![0u8; CHUNK_VOXELS.min(nvox) * bpv];
    while voxels.len() < nvox {
        let want = (nvox - voxels.len()).min(CHUNK_VOXELS);
        let got = fill(&mut data, &mut buf[..want * bpv])
            .map_err(|e| stream_error(path, h.gzip, "voxel data", e))?;
        if got < want * bpv {
            let found = l.vox_offset_bytes + (voxels.len() * bpv + got) as u64;
            return Err(short_stream(path, &h, &l, found));
        }
        if voxels.capacity() - voxels.len() < want {
            let target = nvox.min((voxels.capacity() * 2).max(voxels.len() + want));
            voxels.reserve_exact(target - voxels.len());
        }
        decode_into(
            l.storage,
            h.big_endian,
            &buf[..want * bpv],
            l.scaling,
            &mut voxels,
        );
    }

    // Bytes after the voxel block are not part of the volume. For gzip, reading a bounded
    // amount further reaches the end of the stream, where the decoder verifies the CRC-32.
    let mut trailing = (&mut reader).take(MAX_TRAILING_BYTES + 1);
    let extra = std::io::copy(&mut trailing, &mut std::io::sink())
        .map_err(|e| stream_error(path, h.gzip, "data after the voxels", e))?;
    if extra > MAX_TRAILING_BYTES {
        warnings.push(format!(
            "more than {MAX_TRAILING_BYTES} bytes follow the voxel data: ignored{}",
            if h.gzip {
                ", and the gzip CRC was not verified"
            } else {
                ""
            }
        ));
    } else if extra > 0 {
        warnings.push(format!("{extra} bytes follow the voxel data: ignored"));
    }

    Ok(Volume {
        geometry,
        voxels,
        modality: Modality::Unknown,
        provenance: Provenance {
            format: h.format(),
            sources: vec![path.to_path_buf()],
            series_uid: None,
            transfer_syntax: None,
            warnings,
            skipped: Vec::new(),
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;
    use std::path::PathBuf;

    use flate2::Compression;
    use flate2::write::GzEncoder;
    use nifti::{IntoNdArray, NiftiObject, ReaderOptions};

    fn fixture() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/tiny")
    }

    fn read(path: &Path) -> Result<Volume> {
        read_nifti(path, &VolumeLimits::default())
    }

    /// The inverse of `parse_header`: `h` at its version and byte order, zero-padded to
    /// `vox_offset` (test files only, written independently of the parser's offsets table
    /// for NIfTI-2, which follows nifti2.h).
    fn encode_header(h: &NiftiHeader) -> Vec<u8> {
        let mut b = vec![0u8; h.version.header_len_bytes() as usize];
        let be = h.big_endian;
        macro_rules! w {
            ($off:expr, $v:expr) => {{
                let v = $v;
                let bytes = if be { v.to_be_bytes() } else { v.to_le_bytes() };
                b[$off..$off + bytes.len()].copy_from_slice(&bytes);
            }};
        }
        match h.version {
            NiftiVersion::Nifti1 => {
                w!(0, 348i32);
                for i in 0..8 {
                    w!(40 + 2 * i, h.dim[i] as i16);
                    w!(76 + 4 * i, h.pixdim[i] as f32);
                }
                w!(68, h.intent_code as i16);
                w!(70, h.datatype);
                w!(72, h.bitpix);
                w!(108, h.vox_offset as f32);
                w!(112, h.scl_slope as f32);
                w!(116, h.scl_inter as f32);
                b[123] = h.xyzt_units as u8;
                w!(252, h.qform_code as i16);
                w!(254, h.sform_code as i16);
                for i in 0..3 {
                    w!(256 + 4 * i, h.quatern_bcd[i] as f32);
                    w!(268 + 4 * i, h.qoffset[i] as f32);
                }
                for r in 0..3 {
                    for c in 0..4 {
                        w!(280 + 16 * r + 4 * c, h.srow[r][c] as f32);
                    }
                }
                b[344..348].copy_from_slice(MAGIC_N1);
            }
            NiftiVersion::Nifti2 => {
                w!(0, 540i32);
                b[4..12].copy_from_slice(MAGIC_N2);
                w!(12, h.datatype);
                w!(14, h.bitpix);
                for i in 0..8 {
                    w!(16 + 8 * i, h.dim[i]);
                    w!(104 + 8 * i, h.pixdim[i]);
                }
                w!(168, h.vox_offset as i64);
                w!(176, h.scl_slope);
                w!(184, h.scl_inter);
                w!(344, h.qform_code);
                w!(348, h.sform_code);
                for i in 0..3 {
                    w!(352 + 8 * i, h.quatern_bcd[i]);
                    w!(376 + 8 * i, h.qoffset[i]);
                }
                for r in 0..3 {
                    for c in 0..4 {
                        w!(400 + 32 * r + 8 * c, h.srow[r][c]);
                    }
                }
                w!(500, h.xyzt_units);
                w!(504, h.intent_code);
            }
        }
        let pad = (h.vox_offset.max(0.0) as usize).min(1 << 20);
        if b.len() < pad {
            b.resize(pad, 0);
        }
        b
    }

    /// `values` stored as `datatype` in the given byte order.
    fn encode_values(datatype: i16, be: bool, values: &[f64]) -> Vec<u8> {
        macro_rules! enc {
            ($t:ty) => {
                values
                    .iter()
                    .flat_map(|&v| {
                        let v = v as $t;
                        if be { v.to_be_bytes() } else { v.to_le_bytes() }.to_vec()
                    })
                    .collect()
            };
        }
        match datatype {
            2 => enc!(u8),
            256 => enc!(i8),
            4 => enc!(i16),
            512 => enc!(u16),
            8 => enc!(i32),
            768 => enc!(u32),
            1024 => enc!(i64),
            1280 => enc!(u64),
            16 => enc!(f32),
            64 => enc!(f64),
            _ => vec![0; values.len() * 8],
        }
    }

    /// A little-endian, axis-aligned 1 mm header with sform only (code 1).
    fn base(version: NiftiVersion, dims: [i64; 3], datatype: i16) -> NiftiHeader {
        let bits = storage_of(datatype).map_or(64, |s| s.bytes() * 8) as i16;
        NiftiHeader {
            version,
            big_endian: false,
            gzip: false,
            dim: [3, dims[0], dims[1], dims[2], 1, 1, 1, 1],
            datatype,
            bitpix: bits,
            pixdim: [1.0; 8],
            vox_offset: version.min_vox_offset_bytes() as f64,
            scl_slope: 1.0,
            scl_inter: 0.0,
            xyzt_units: 2,
            intent_code: 0,
            qform_code: 0,
            sform_code: 1,
            quatern_bcd: [0.0; 3],
            qoffset: [0.0; 3],
            srow: [
                [1.0, 0.0, 0.0, 0.0],
                [0.0, 1.0, 0.0, 0.0],
                [0.0, 0.0, 1.0, 0.0],
            ],
        }
    }

    fn write_bytes(path: &Path, bytes: &[u8], gz: bool) {
        if gz {
            let mut e = GzEncoder::new(Vec::new(), Compression::fast());
            e.write_all(bytes).unwrap();
            std::fs::write(path, e.finish().unwrap()).unwrap();
        } else {
            std::fs::write(path, bytes).unwrap();
        }
    }

    fn write_file(dir: &Path, name: &str, h: &NiftiHeader, data: &[u8], gz: bool) -> PathBuf {
        let mut bytes = encode_header(h);
        bytes.extend_from_slice(data);
        let path = dir.join(name);
        write_bytes(&path, &bytes, gz);
        path
    }

    /// A header plus `nvox` zero-filled voxels.
    fn write_zeros(dir: &Path, name: &str, h: &NiftiHeader) -> PathBuf {
        let n: i64 = h.dim[1..4].iter().map(|&d| d.max(0)).product();
        let bpv = storage_of(h.datatype).map_or(1, |s| s.bytes()) as i64;
        write_file(dir, name, h, &vec![0u8; (n * bpv) as usize], false)
    }

    /// Asserts the read fails, naming the file and containing every one of `parts`.
    fn refused(path: &Path, parts: &[&str]) -> String {
        let msg = read(path).unwrap_err().to_string();
        assert!(
            msg.contains(&path.display().to_string()),
            "no path in: {msg}"
        );
        for p in parts {
            assert!(msg.contains(p), "want {p:?} in: {msg}");
        }
        msg
    }

    fn gunzip(path: &Path) -> Vec<u8> {
        let mut out = Vec::new();
        MultiGzDecoder::new(File::open(path).unwrap())
            .read_to_end(&mut out)
            .unwrap();
        out
    }

    fn lps_of_ras_rows(rows: &[[f64; 4]; 3]) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        for (r, row) in rows.iter().enumerate() {
            let sign = if r < 2 { -1.0 } else { 1.0 };
            for c in 0..4 {
                m[(r, c)] = sign * row[c];
            }
        }
        m
    }

    #[test]
    fn fixture_ct_and_mr_match_truth_and_the_nifti_crate() {
        let dir = fixture();
        let truth = crate::synth::read_truth(&dir).unwrap();
        for (file, g) in [
            ("imaging/ct.nii.gz", &truth.ct),
            ("imaging/mr.nii.gz", &truth.mr),
        ] {
            let path = dir.join(file);
            let vol = read(&path).unwrap();
            assert_eq!(vol.dims(), g.dims, "{file}");
            let want = Matrix4::from_fn(|r, c| g.lps_from_index[r][c]);
            let d_truth = (vol.lps_from_index() - want).abs().max();
            assert!(d_truth < 1e-4, "{file}: |affine − truth| = {d_truth:e}");
            assert_eq!(vol.modality, Modality::Unknown);
            assert_eq!(vol.provenance.format, VolumeFormat::Nifti1);
            assert_eq!(vol.provenance.sources, vec![path.clone()]);
            assert!(
                vol.provenance.warnings.is_empty(),
                "{:?}",
                vol.provenance.warnings
            );

            let ours = read_nifti_header(&path).unwrap();
            assert!(ours.gzip && !ours.big_endian && ours.version == NiftiVersion::Nifti1);
            let obj = ReaderOptions::new().read_file(&path).unwrap();
            let nh = obj.header().clone();
            assert_eq!(ours.dim, nh.dim.map(i64::from), "{file}");
            assert_eq!(ours.pixdim, nh.pixdim.map(f64::from), "{file}");
            assert_eq!((ours.datatype, ours.bitpix), (nh.datatype, nh.bitpix));
            assert_eq!(
                (ours.scl_slope, ours.scl_inter),
                (f64::from(nh.scl_slope), f64::from(nh.scl_inter))
            );
            assert_eq!(
                (ours.qform_code, ours.sform_code),
                (i32::from(nh.qform_code), i32::from(nh.sform_code))
            );
            let q = [nh.quatern_b, nh.quatern_c, nh.quatern_d].map(f64::from);
            assert_eq!(ours.quatern_bcd, q);
            let srow = [nh.srow_x, nh.srow_y, nh.srow_z].map(|r| r.map(f64::from));
            let d_crate = (vol.lps_from_index() - lps_of_ras_rows(&srow)).abs().max();
            assert_eq!(d_crate, 0.0, "{file}: affine vs nifti crate srow");
            eprintln!("{file}: |affine − truth| = {d_truth:e}, vs nifti crate = {d_crate:e}");

            let arr = obj.into_volume().into_ndarray::<f32>().unwrap();
            assert_eq!(arr.shape(), &g.dims[..]);
            let [nx, ny, nz] = g.dims;
            let mut differ = 0;
            for k in 0..nz {
                for j in 0..ny {
                    for i in 0..nx {
                        differ += usize::from(arr[[i, j, k]] != vol.at(i, j, k));
                    }
                }
            }
            assert_eq!(differ, 0, "{file}: voxels differing from the nifti crate");
            let (lo, hi) = vol.value_range().unwrap();
            assert!(lo < hi, "{file}: constant volume {lo}");
        }
        // The CT stores HU + 1024 with scl_inter −1024: air is near −1000 HU.
        let ct = read(&dir.join("imaging/ct.nii.gz")).unwrap();
        let (lo, _) = ct.value_range().unwrap();
        assert!((-1100.0..-900.0).contains(&lo), "CT minimum {lo} HU");
    }

    #[test]
    fn qform_only_fixture_matches_truth() {
        let dir = fixture();
        let truth = crate::synth::read_truth(&dir).unwrap();
        let tmp = tempfile::tempdir().unwrap();
        for (file, g) in [("ct", &truth.ct), ("mr", &truth.mr)] {
            let src = dir.join(format!("imaging/{file}.nii.gz"));
            let raw = gunzip(&src);
            let mut h = parse_header(&src, &mut &raw[..], false).unwrap();
            h.sform_code = 0;
            let data = &raw[h.vox_offset as usize..];
            let path = write_file(tmp.path(), &format!("{file}_q.nii"), &h, data, false);
            let vol = read(&path).unwrap();
            let want = Matrix4::from_fn(|r, c| g.lps_from_index[r][c]);
            let d = (vol.lps_from_index() - want).abs().max();
            eprintln!("{file} qform only: |affine − truth| = {d:e}");
            assert!(
                d < 1e-4,
                "{file}: qform affine off by {d:e}: {}",
                vol.lps_from_index()
            );
            assert_eq!(vol.provenance.warnings, vec!["sform_code 0: qform used"]);
        }
    }

    #[test]
    fn nifti2_and_big_endian_copies_read_identically() {
        let dir = fixture();
        let tmp = tempfile::tempdir().unwrap();
        for file in ["ct", "mr"] {
            let src = dir.join(format!("imaging/{file}.nii.gz"));
            let reference = read(&src).unwrap();
            let raw = gunzip(&src);
            let h1 = parse_header(&src, &mut &raw[..], false).unwrap();
            let data_le = &raw[h1.vox_offset as usize..];
            assert_eq!(data_le.len(), reference.voxels.len() * 2);
            let data_be: Vec<u8> = data_le.chunks_exact(2).flat_map(|c| [c[1], c[0]]).collect();
            for (version, be, gz) in [
                (NiftiVersion::Nifti2, false, false),
                (NiftiVersion::Nifti2, true, true),
                (NiftiVersion::Nifti1, true, false),
                (NiftiVersion::Nifti1, true, true),
            ] {
                let mut h = h1.clone();
                h.version = version;
                h.big_endian = be;
                h.vox_offset = version.min_vox_offset_bytes() as f64;
                let name = format!("{file}_{version:?}_{be}_{gz}.nii");
                let data = if be { &data_be[..] } else { data_le };
                let path = write_file(tmp.path(), &name, &h, data, gz);
                let back = read_nifti_header(&path).unwrap();
                assert_eq!(
                    (back.version, back.big_endian, back.gzip),
                    (version, be, gz)
                );
                let vol = read(&path).unwrap();
                assert_eq!(vol.geometry, reference.geometry, "{name}");
                assert!(vol.voxels == reference.voxels, "{name}: voxels differ");
                assert_eq!(vol.provenance.format, version.format());
                assert_eq!(vol.provenance.warnings, reference.provenance.warnings);
            }
        }
    }

    #[test]
    fn every_datatype_in_both_byte_orders_and_versions() {
        let tmp = tempfile::tempdir().unwrap();
        let signed = [-3.0, 0.0, 1.0, 2.0, 7.0, 100.0, 127.0, -128.0];
        let unsigned = [3.0, 0.0, 1.0, 2.0, 7.0, 100.0, 127.0, 255.0];
        let float = [-3.25, 0.0, 1.5, 2.0, 7.0, 1e-3, 127.0, -1e6];
        for code in [2i16, 256, 4, 512, 8, 768, 1024, 1280, 16, 64] {
            let values: &[f64] = match code {
                2 | 512 | 768 | 1280 => &unsigned,
                16 | 64 => &float,
                _ => &signed,
            };
            for version in [NiftiVersion::Nifti1, NiftiVersion::Nifti2] {
                for be in [false, true] {
                    let mut h = base(version, [2, 2, 2], code);
                    h.big_endian = be;
                    let name = format!("t{code}_{version:?}_{be}.nii");
                    let path = write_file(
                        tmp.path(),
                        &name,
                        &h,
                        &encode_values(code, be, values),
                        false,
                    );
                    let vol = read(&path).unwrap();
                    let want: Vec<f32> = values.iter().map(|&v| v as f32).collect();
                    assert_eq!(vol.voxels, want, "{name}");
                }
            }
        }
    }

    #[test]
    fn sform_only_pixdim_only_and_units() {
        let tmp = tempfile::tempdir().unwrap();
        let values: Vec<f64> = (0..24).map(f64::from).collect();
        let data = encode_values(4, false, &values);
        let srow = [
            [0.0, 0.0, 3.0, 10.5],
            [-1.5, 0.0, 0.0, 20.25],
            [0.0, 2.0, 0.5, -5.0],
        ];
        for version in [NiftiVersion::Nifti1, NiftiVersion::Nifti2] {
            let mut h = base(version, [2, 3, 4], 4);
            h.sform_code = 2;
            h.srow = srow;
            let path = write_file(tmp.path(), "s.nii", &h, &data, false);
            let vol = read(&path).unwrap();
            assert_eq!(*vol.lps_from_index(), lps_of_ras_rows(&srow));
            assert!(vol.provenance.warnings.is_empty());
            assert_eq!(vol.at(1, 2, 3), 23.0);
            assert_eq!(vol.at(1, 0, 1), 7.0);

            // An invalid qform beside a valid sform: the sform is used, the qform noted.
            h.qform_code = 1;
            h.pixdim[0] = 0.5;
            let path = write_file(tmp.path(), "sq.nii", &h, &data, false);
            let vol = read(&path).unwrap();
            assert_eq!(*vol.lps_from_index(), lps_of_ras_rows(&srow));
            assert_eq!(vol.provenance.warnings.len(), 1);
            assert!(vol.provenance.warnings[0].contains("qform ignored"));
            assert!(vol.provenance.warnings[0].contains("pixdim[0]"));

            // Neither: the pixdim diagonal, no origin, with a warning.
            let mut h = base(version, [2, 3, 4], 4);
            h.sform_code = 0;
            h.pixdim = [1.0, 0.5, 0.75, 2.0, 1.0, 1.0, 1.0, 1.0];
            let path = write_file(tmp.path(), "p.nii", &h, &data, false);
            let vol = read(&path).unwrap();
            let want = Matrix4::from_diagonal(&nalgebra::Vector4::new(-0.5, -0.75, 2.0, 1.0));
            assert_eq!(*vol.lps_from_index(), want);
            assert_eq!(vol.provenance.warnings.len(), 1);
            assert!(vol.provenance.warnings[0].contains("pixdim"));

            // Metres are converted to millimetres.
            let mut h = base(version, [2, 3, 4], 4);
            h.xyzt_units = 1 | 8;
            h.srow = [
                [0.5, 0.0, 0.0, 0.25],
                [0.0, 0.5, 0.0, 0.0],
                [0.0, 0.0, 0.5, 0.0],
            ];
            let path = write_file(tmp.path(), "m.nii", &h, &data, false);
            let vol = read(&path).unwrap();
            assert_eq!(vol.geometry.spacing_mm(), [500.0; 3]);
            assert_eq!(vol.lps_from_index()[(0, 3)], -250.0);
            assert!(vol.provenance.warnings[0].contains("metres"));

            // dim[0] = 4 with dim[4] = 1 is one volume.
            let mut h = base(version, [2, 3, 4], 4);
            h.dim[0] = 4;
            let path = write_file(tmp.path(), "d4.nii", &h, &data, false);
            assert_eq!(read(&path).unwrap().dims(), [2, 3, 4]);
        }
    }

    #[test]
    fn qform_quaternion_and_qfac() {
        let tmp = tempfile::tempdir().unwrap();
        let data = encode_values(2, false, &[0.0; 8]);
        let mut ks = Vec::new();
        for (qfac, warn) in [(1.0, false), (-1.0, false), (0.0, true)] {
            let mut h = base(NiftiVersion::Nifti2, [2, 2, 2], 2);
            h.sform_code = 0;
            h.qform_code = 1;
            // 90° about z.
            h.quatern_bcd = [0.0, 0.0, 0.5f64.sqrt()];
            h.qoffset = [1.0, 2.0, 3.0];
            h.pixdim[..4].copy_from_slice(&[qfac, 2.0, 3.0, 4.0]);
            let path = write_file(tmp.path(), "q.nii", &h, &data, false);
            let vol = read(&path).unwrap();
            let kz = if qfac < 0.0 { -4.0 } else { 4.0 };
            #[rustfmt::skip]
            let want = Matrix4::new(
                0.0, 3.0, 0.0, -1.0,
                -2.0, 0.0, 0.0, -2.0,
                0.0, 0.0, kz, 3.0,
                0.0, 0.0, 0.0, 1.0,
            );
            let d = (vol.lps_from_index() - want).abs().max();
            assert!(d < 1e-12, "qfac {qfac}: {}", vol.lps_from_index());
            let w = &vol.provenance.warnings;
            assert_eq!(w.iter().any(|w| w.contains("qfac")), warn, "{w:?}");
            ks.push(vol.geometry.index_to_lps([0.0, 0.0, 1.0]).z);
        }
        assert_eq!(ks, [7.0, -1.0, 7.0], "k axis must flip with qfac −1");

        // Half turn about x stored as float32 with b slightly above 1: renormalized, a = 0.
        let mut h = base(NiftiVersion::Nifti1, [2, 2, 2], 2);
        h.sform_code = 0;
        h.qform_code = 1;
        h.quatern_bcd = [1.000_000_4, 0.0, 0.0];
        let path = write_file(tmp.path(), "h.nii", &h, &data, false);
        let vol = read(&path).unwrap();
        let want = Matrix4::from_diagonal(&nalgebra::Vector4::new(-1.0, 1.0, -1.0, 1.0));
        assert!((vol.lps_from_index() - want).abs().max() < 1e-12);
    }

    #[test]
    fn scaling_slope_zero_nan_two_and_intercept() {
        let tmp = tempfile::tempdir().unwrap();
        let raw: Vec<f64> = (0..8).map(f64::from).collect();
        let data = encode_values(2, false, &raw);
        for (slope, inter, want) in [
            (0.0, 5.0, raw.clone()),
            (f64::NAN, 5.0, raw.clone()),
            (f64::INFINITY, 5.0, raw.clone()),
            (1.0, 0.0, raw.clone()),
            (2.0, -3.0, raw.iter().map(|v| 2.0 * v - 3.0).collect()),
            (1.0, -1024.0, raw.iter().map(|v| v - 1024.0).collect()),
        ] {
            for version in [NiftiVersion::Nifti1, NiftiVersion::Nifti2] {
                let mut h = base(version, [2, 2, 2], 2);
                h.scl_slope = slope;
                h.scl_inter = inter;
                let path = write_file(tmp.path(), "sc.nii", &h, &data, false);
                let vol = read(&path).unwrap();
                let want: Vec<f32> = want.iter().map(|&v| v as f32).collect();
                assert_eq!(vol.voxels, want, "slope {slope} inter {inter} {version:?}");
            }
        }
        let mut h = base(NiftiVersion::Nifti1, [2, 2, 2], 2);
        h.scl_slope = 2.0;
        h.scl_inter = f64::NAN;
        let path = write_file(tmp.path(), "bad_inter.nii", &h, &data, false);
        refused(&path, &["header field scl_inter", "NaN"]);
    }

    #[test]
    fn refuses_bad_headers_naming_file_and_field() {
        let tmp = tempfile::tempdir().unwrap();
        let t = tmp.path();
        let v1 = NiftiVersion::Nifti1;
        let v2 = NiftiVersion::Nifti2;
        let patched = |name: &str, h: &NiftiHeader, at: usize, bytes: &[u8]| {
            let path = write_zeros(t, name, h);
            let mut b = std::fs::read(&path).unwrap();
            b[at..at + bytes.len()].copy_from_slice(bytes);
            std::fs::write(&path, b).unwrap();
            path
        };

        let h = base(v1, [2, 2, 2], 4);
        refused(
            &patched("magic.nii", &h, 344, b"n+9\0"),
            &["header field magic", "n+9"],
        );
        refused(
            &patched("pair.nii", &h, 344, b"ni1\0"),
            &["header field magic", "not supported"],
        );
        refused(
            &patched("size.nii", &h, 0, &100i32.to_le_bytes()),
            &["header field sizeof_hdr"],
        );
        let h2 = base(v2, [2, 2, 2], 4);
        refused(
            &patched("pair2.nii", &h2, 4, b"ni2\0"),
            &["header field magic", "not supported"],
        );
        refused(
            &patched("crlf.nii", &h2, 8, b"\n\x1a\n\0"),
            &["header field magic", "text mode"],
        );

        // A header cut short, and an empty file.
        let path = t.join("short_header.nii");
        std::fs::write(&path, &encode_header(&h)[..100]).unwrap();
        refused(&path, &["header", "100 bytes", "348"]);
        let path = t.join("empty.nii");
        std::fs::write(&path, b"").unwrap();
        refused(&path, &["header field sizeof_hdr"]);

        let mut h = base(v1, [2, 2, 2], 4);
        h.sform_code = 0;
        h.qform_code = 1;
        h.pixdim[0] = 0.5;
        refused(
            &write_zeros(t, "qfac.nii", &h),
            &["header field pixdim[0] (qfac)", "0.5"],
        );
        h.pixdim[0] = 1.0;
        h.pixdim[2] = -1.5;
        refused(
            &write_zeros(t, "pixdim.nii", &h),
            &["header field pixdim[2]", "-1.5"],
        );
        h.qform_code = 0;
        h.pixdim[2] = 1.0;
        h.pixdim[1] = f64::NAN;
        refused(
            &write_zeros(t, "pixdim_nan.nii", &h),
            &["header field pixdim[1]", "NaN"],
        );
        let mut h = base(v2, [2, 2, 2], 4);
        h.sform_code = 0;
        h.qform_code = 1;
        h.quatern_bcd = [0.8, 0.8, 0.8];
        refused(
            &write_zeros(t, "quat.nii", &h),
            &["header field quatern_b", "1.92"],
        );
        let mut h = base(v1, [2, 2, 2], 4);
        h.srow[1] = [0.0; 4];
        refused(
            &write_zeros(t, "sing.nii", &h),
            &["header field srow", "singular"],
        );
        h.srow[1] = [0.0, f64::INFINITY, 0.0, 0.0];
        refused(
            &write_zeros(t, "inf.nii", &h),
            &["header field srow_y", "inf"],
        );

        let mut h = base(v1, [2, 2, 2], 4);
        h.dim[0] = 4;
        h.dim[4] = 3;
        refused(
            &write_zeros(t, "4d.nii", &h),
            &["header field dim[4]", "4-D series"],
        );
        h.dim[0] = 2;
        refused(&write_zeros(t, "2d.nii", &h), &["header field dim[0]"]);
        let mut h = base(v1, [2, 0, 2], 4);
        refused(&write_zeros(t, "zero.nii", &h), &["header field dim[2]"]);
        h.dim[2] = -2;
        refused(
            &write_zeros(t, "neg.nii", &h),
            &["header field dim[2]", "-2"],
        );

        for (code, name) in [
            (32, "complex64"),
            (128, "rgb24"),
            (1792, "complex128"),
            (7, "undefined"),
        ] {
            let h = base(v1, [2, 2, 2], code);
            refused(
                &write_zeros(t, "type.nii", &h),
                &["header field datatype", &format!("{code} ({name})")],
            );
        }
        let mut h = base(v1, [2, 2, 2], 4);
        h.vox_offset = 0.0;
        refused(
            &write_zeros(t, "off0.nii", &h),
            &["header field vox_offset", "352"],
        );
        h.vox_offset = 360.5;
        refused(
            &write_zeros(t, "offf.nii", &h),
            &["header field vox_offset", "360.5"],
        );
        let mut h = base(v2, [2, 2, 2], 4);
        h.vox_offset = 352.0;
        refused(
            &write_zeros(t, "off2.nii", &h),
            &["header field vox_offset", "544"],
        );
        let mut h = base(v2, [2, 2, 2], 4);
        h.xyzt_units = 5;
        refused(
            &write_zeros(t, "units.nii", &h),
            &["header field xyzt_units", "5"],
        );
    }

    #[test]
    fn refuses_short_data_and_huge_headers_fast() {
        let tmp = tempfile::tempdir().unwrap();
        let t = tmp.path();
        // Plain file cut 10 bytes short: 352 + 4·4·4·2 = 480 needed.
        let h = base(NiftiVersion::Nifti1, [4, 4, 4], 4);
        let path = write_zeros(t, "trunc.nii", &h);
        let b = std::fs::read(&path).unwrap();
        std::fs::write(&path, &b[..b.len() - 10]).unwrap();
        refused(
            &path,
            &["vox_offset", "480 bytes", "the file holds only 470"],
        );

        // A gzip stream claiming 64³ int16 voxels but holding 100 bytes of them.
        let h = base(NiftiVersion::Nifti1, [64, 64, 64], 4);
        let path = write_file(t, "bomb.nii.gz", &h, &[7u8; 100], true);
        refused(
            &path,
            &["vox_offset", "524640 bytes", "gzip stream holds only 452"],
        );

        // 100000³ voxels: refused from the header alone, without reading or allocating.
        let h = base(NiftiVersion::Nifti2, [100_000; 3], 16);
        let path = write_file(t, "huge.nii", &h, &[], false);
        let started = std::time::Instant::now();
        refused(
            &path,
            &["header field dim[1..=3]", "1000000000000000", "max_voxels"],
        );
        assert!(started.elapsed() < std::time::Duration::from_secs(1));
        let h = base(NiftiVersion::Nifti2, [1 << 40; 3], 16);
        let path = write_file(t, "overflow.nii.gz", &h, &[], true);
        refused(&path, &["header field dim[1..=3]", "overflows"]);

        // A caller's tighter limit applies too.
        let fixture_ct = fixture().join("imaging/ct.nii.gz");
        let limits = VolumeLimits { max_voxels: 1000 };
        let msg = read_nifti(&fixture_ct, &limits).unwrap_err().to_string();
        assert!(
            msg.contains("229376 voxels exceeds the limit of 1000"),
            "{msg}"
        );
    }

    #[test]
    fn truncation_at_any_byte_is_an_error_never_a_panic() {
        let tmp = tempfile::tempdir().unwrap();
        let values: Vec<f64> = (0..24).map(f64::from).collect();
        for version in [NiftiVersion::Nifti1, NiftiVersion::Nifti2] {
            let h = base(version, [2, 3, 4], 4);
            let mut bytes = encode_header(&h);
            bytes.extend(encode_values(4, false, &values));
            let path = tmp.path().join("cut.nii");
            for n in 0..bytes.len() {
                std::fs::write(&path, &bytes[..n]).unwrap();
                let msg = read(&path).expect_err("cut file accepted").to_string();
                assert!(msg.contains(&path.display().to_string()), "{msg}");
            }
            let mut e = GzEncoder::new(Vec::new(), Compression::fast());
            e.write_all(&bytes).unwrap();
            let gz = e.finish().unwrap();
            for n in 0..gz.len() {
                std::fs::write(&path, &gz[..n]).unwrap();
                let msg = read(&path).expect_err("gzip cut accepted").to_string();
                assert!(msg.contains(&path.display().to_string()), "{msg}");
                if n == gz.len() / 2 {
                    eprintln!("{version:?} gzip cut at {n}/{}: {msg}", gz.len());
                }
            }
            std::fs::write(&path, &gz).unwrap();
            assert_eq!(read(&path).unwrap().at(1, 2, 3), 23.0);
            // A flipped byte in the gzip trailer (CRC-32) is detected.
            let mut bad = gz.clone();
            let crc_at = bad.len() - 8;
            bad[crc_at] ^= 0xff;
            std::fs::write(&path, &bad).unwrap();
            let msg = read(&path).unwrap_err().to_string();
            assert!(msg.contains("data after the voxels: gzip stream"), "{msg}");
        }
    }

    #[test]
    fn trailing_bytes_are_ignored_with_a_warning() {
        let tmp = tempfile::tempdir().unwrap();
        let h = base(NiftiVersion::Nifti1, [2, 2, 2], 2);
        let mut data = encode_values(2, false, &[1.0; 8]);
        data.extend(vec![0u8; 5]);
        let path = write_file(tmp.path(), "tail.nii", &h, &data, false);
        let vol = NiftiReader::default().read(&path).unwrap();
        assert_eq!(vol.voxels, vec![1.0; 8]);
        assert_eq!(
            vol.provenance.warnings,
            vec!["5 bytes follow the voxel data: ignored"]
        );
        // 8 MiB of trailing zeros in a gzip stream: the voxels are read, the rest is not.
        data.extend(vec![0u8; 8 << 20]);
        let path = write_file(tmp.path(), "tail.nii.gz", &h, &data, true);
        let vol = read(&path).unwrap();
        assert_eq!(vol.voxels, vec![1.0; 8]);
        assert!(vol.provenance.warnings[0].contains("CRC was not verified"));
    }
}
