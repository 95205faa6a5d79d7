//! Reader of the tracking metadata in PLUS toolkit sequence files (`.mha`, `.mhd`,
//! `.seq.nrrd`). Only the text header is read; the pixel payload is never touched.
//!
//! MetaImage (`.mha`/`.mhd`): `Key = Value` lines until `ElementDataFile = …` (the last
//! header field; with `LOCAL` the binary data follows). NRRD (`.seq.nrrd`): a `NRRD000x`
//! magic line, `key:=value` pairs and `field: value` lines, `#` comments, until the first
//! blank line (the data follows). Per-frame keys:
//!
//! ```text
//! Seq_Frame0000_StylusToTrackerTransform = r00 r01 r02 tx  r10 … tz  0 0 0 1   (row-major)
//! Seq_Frame0000_StylusToTrackerTransformStatus = OK | INVALID
//! Seq_Frame0000_Timestamp = 14.300000                                            (seconds)
//! Seq_Frame0000_FrameNumber = 12
//! ```
//!
//! One [`PoseStream`](crate::ingest::stream::PoseStream) per `<A>To<B>` name, samples in
//! frame-index order; the rotation block must be orthonormal with determinant +1 within
//! the tolerance; translations are taken as mm.

use std::collections::BTreeMap;
use std::path::Path;

use nalgebra::{Matrix3, Rotation3, UnitQuaternion};

use crate::error::{Error, Result};
use crate::ingest::stream::{PoseStatus, StreamReader, TimeSource, TrackingLog};
use crate::ingest::tracking_csv::{
    Flow, Sample, StreamBuilder, check_tolerance, for_each_line, parse_decimal_ns, parse_u64, show,
    strip_bom,
};

/// Longest header line accepted.
const MAX_HEADER_LINE: usize = 4 << 20;

/// Reader of PLUS sequence-file tracking metadata.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlusSequenceReader {
    /// Largest accepted deviation of `RᵀR` from the identity (per element), of `det R`
    /// from 1 and of the bottom row from `0 0 0 1`.
    pub orthonormal_tolerance: f64,
}

impl Default for PlusSequenceReader {
    fn default() -> Self {
        PlusSequenceReader {
            orthonormal_tolerance: 1e-3,
        }
    }
}

impl StreamReader for PlusSequenceReader {
    type Output = TrackingLog;

    fn read(&self, path: &Path) -> Result<TrackingLog> {
        read_plus_sequence(path, self)
    }
}

/// Per-frame metadata.
#[derive(Debug, Default)]
struct FrameMeta {
    timestamp: Option<(i64, u64)>,
    number: Option<(u64, u64)>,
}

/// One transform of one frame.
#[derive(Debug, Default)]
struct TransformRec {
    matrix: Option<([f64; 16], u64)>,
    status: Option<(PoseStatus, u64)>,
}

/// Header syntax.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Syntax {
    MetaImage,
    Nrrd,
}

/// Reads the tracking metadata of a PLUS sequence file (header only).
pub fn read_plus_sequence(path: &Path, reader: &PlusSequenceReader) -> Result<TrackingLog> {
    let tol = reader.orthonormal_tolerance;
    check_tolerance(tol)?;
    let mut syntax: Option<Syntax> = None;
    let mut frames: BTreeMap<u64, FrameMeta> = BTreeMap::new();
    let mut names: Vec<String> = Vec::new();
    let mut transforms: Vec<BTreeMap<u64, TransformRec>> = Vec::new();
    let mut last_line = 0u64;

    for_each_line(path, MAX_HEADER_LINE, |line_no, line, _terminated| {
        last_line = line_no;
        let err = |msg: String| Error::at_line(path, line_no, msg);
        let line = if line_no == 1 { strip_bom(line) } else { line };
        let syn = match syntax {
            Some(s) => s,
            None => {
                let s = if line.starts_with(b"NRRD") {
                    Syntax::Nrrd
                } else {
                    Syntax::MetaImage
                };
                syntax = Some(s);
                if s == Syntax::Nrrd {
                    return Ok(Flow::Continue); // the magic line
                }
                s
            }
        };
        let trimmed = line.trim_ascii();
        if trimmed.is_empty() {
            return Ok(match syn {
                Syntax::Nrrd => Flow::Stop, // the data begins
                Syntax::MetaImage => Flow::Continue,
            });
        }
        if syn == Syntax::Nrrd && trimmed.starts_with(b"#") {
            return Ok(Flow::Continue);
        }
        let text = std::str::from_utf8(trimmed).map_err(|_| {
            err("header line is not text (binary data without a header end?)".into())
        })?;
        let (key, value) = split_key_value(text, syn).ok_or_else(|| {
            err(format!(
                "expected a `{}` header line, found `{}`",
                match syn {
                    Syntax::MetaImage => "Key = Value",
                    Syntax::Nrrd => "key:=value",
                },
                show(trimmed)
            ))
        })?;
        if syn == Syntax::MetaImage && key.eq_ignore_ascii_case("ElementDataFile") {
            return Ok(Flow::Stop);
        }
        let Some(rest) = key.strip_prefix("Seq_Frame") else {
            return Ok(Flow::Continue);
        };
        let digits = rest.bytes().take_while(u8::is_ascii_digit).count();
        let (num, field) = rest.split_at(digits);
        let (Some(idx), Some(field)) = (parse_u64(num.as_bytes()), field.strip_prefix('_')) else {
            return Err(err(format!(
                "key `{key}`: expected `Seq_Frame<number>_<field>`"
            )));
        };
        match field {
            "Timestamp" => {
                let ns = parse_decimal_ns(value.as_bytes()).ok_or_else(|| {
                    err(format!(
                        "{key}: `{}` is not a number of seconds",
                        show(value.as_bytes())
                    ))
                })?;
                let slot = &mut frames.entry(idx).or_default().timestamp;
                if slot.is_some() {
                    return Err(err(format!("{key} appears twice")));
                }
                *slot = Some((ns, line_no));
            }
            "FrameNumber" => {
                let n = parse_u64(value.as_bytes()).ok_or_else(|| {
                    err(format!(
                        "{key}: `{}` is not an unsigned integer",
                        show(value.as_bytes())
                    ))
                })?;
                let slot = &mut frames.entry(idx).or_default().number;
                if slot.is_some() {
                    return Err(err(format!("{key} appears twice")));
                }
                *slot = Some((n, line_no));
            }
            f => {
                let (name, is_status) = if let Some(n) = f.strip_suffix("TransformStatus") {
                    (n, true)
                } else if let Some(n) = f.strip_suffix("Transform") {
                    (n, false)
                } else {
                    return Ok(Flow::Continue); // ImageStatus, UnfilteredTimestamp, …
                };
                if name.is_empty() {
                    return Err(err(format!("{key}: no transform name")));
                }
                let ti = match names.iter().position(|n| n == name) {
                    Some(i) => i,
                    None => {
                        names.push(name.to_string());
                        transforms.push(BTreeMap::new());
                        names.len() - 1
                    }
                };
                let Some(map) = transforms.get_mut(ti) else {
                    return Err(err("internal: transform index".into()));
                };
                let rec = map.entry(idx).or_default();
                if is_status {
                    let st = plus_status(value).ok_or_else(|| {
                        err(format!(
                            "{key}: unknown status `{}` (expected OK or INVALID)",
                            show(value.as_bytes())
                        ))
                    })?;
                    if rec.status.is_some() {
                        return Err(err(format!("{key} appears twice")));
                    }
                    rec.status = Some((st, line_no));
                } else {
                    let m = parse_matrix(value).map_err(|m| err(format!("{key}: {m}")))?;
                    if rec.matrix.is_some() {
                        return Err(err(format!("{key} appears twice")));
                    }
                    rec.matrix = Some((m, line_no));
                }
            }
        }
        Ok(Flow::Continue)
    })?;

    if syntax.is_none() {
        return Err(Error::at_line(
            path,
            1,
            "empty file: expected a PLUS sequence header",
        ));
    }
    if names.is_empty() {
        return Err(Error::at_line(
            path,
            last_line,
            "no `Seq_Frame<N>_<A>To<B>Transform` keys in the header",
        ));
    }

    let mut tools = Vec::with_capacity(names.len());
    for (name, map) in names.iter().zip(transforms.iter()) {
        let mut b = StreamBuilder::new(name);
        b.reserve(map.len());
        for (&idx, rec) in map {
            let line = rec
                .matrix
                .map(|(_, l)| l)
                .or(rec.status.map(|(_, l)| l))
                .unwrap_or(last_line);
            let err = |msg: String| Error::at_line(path, line, msg);
            let status = rec.status.map_or(PoseStatus::Ok, |(s, _)| s);
            let meta = frames.get(&idx);
            let Some((t_ns, _)) = meta.and_then(|m| m.timestamp) else {
                return Err(err(format!(
                    "{name}: frame {idx} has no Seq_Frame{idx:04}_Timestamp"
                )));
            };
            let counter = meta.and_then(|m| m.number).map(|(n, _)| n);
            let (q, t) = if status.has_pose() {
                let Some((m, _)) = rec.matrix else {
                    return Err(err(format!(
                        "{name}: frame {idx} has status OK but no {name}Transform"
                    )));
                };
                rigid_from_matrix(&m, tol)
                    .map_err(|msg| err(format!("{name}, frame {idx}: {msg}")))?
            } else {
                ([f64::NAN; 4], [f64::NAN; 3])
            };
            b.push(
                path,
                line,
                Sample {
                    t_ns,
                    counter,
                    status,
                    q,
                    t,
                    rms: f32::NAN,
                },
                tol,
            )?;
        }
        tools.push(b.stream);
    }
    Ok(TrackingLog {
        source: path.to_path_buf(),
        time_source: TimeSource::Column,
        tools,
    })
}

/// Splits `Key = Value`, `key:=value` or `field: value`.
fn split_key_value(text: &str, syn: Syntax) -> Option<(&str, &str)> {
    let (k, v) = match syn {
        Syntax::MetaImage => text.split_once('=')?,
        Syntax::Nrrd => match text.split_once(":=") {
            Some(kv) => kv,
            None => text.split_once(':')?,
        },
    };
    let k = k.trim();
    (!k.is_empty()).then_some((k, v.trim()))
}

/// PLUS `ToolStatus` strings.
fn plus_status(s: &str) -> Option<PoseStatus> {
    Some(match s {
        "OK" => PoseStatus::Ok,
        "INVALID" => PoseStatus::Invalid,
        "MISSING" | "OUT_OF_VIEW" => PoseStatus::Missing,
        "OUT_OF_VOLUME" => PoseStatus::OutOfVolume,
        "REQ_TIMEOUT" | "UNKNOWN" | "PATH_NOT_FOUND" => PoseStatus::Invalid,
        _ => return None,
    })
}

/// Sixteen whitespace-separated numbers.
fn parse_matrix(value: &str) -> std::result::Result<[f64; 16], String> {
    let mut m = [0.0f64; 16];
    let mut n = 0usize;
    for tok in value.split_ascii_whitespace() {
        let x: f64 = fast_float2::parse(tok).map_err(|_| format!("`{tok}` is not a number"))?;
        if let Some(slot) = m.get_mut(n) {
            *slot = x;
        }
        n += 1;
    }
    if n != 16 {
        return Err(format!(
            "expected 16 numbers (a row-major 4×4 matrix), found {n}"
        ));
    }
    Ok(m)
}

/// Rotation quaternion `[w,x,y,z]` and translation of a row-major rigid 4×4 matrix.
fn rigid_from_matrix(m: &[f64; 16], tol: f64) -> std::result::Result<([f64; 4], [f64; 3]), String> {
    if m.iter().any(|x| !x.is_finite()) {
        return Err("the matrix has a non-finite entry".into());
    }
    let bottom = [m[12], m[13], m[14], m[15]];
    if bottom
        .iter()
        .zip([0.0, 0.0, 0.0, 1.0])
        .any(|(a, b)| (a - b).abs() > tol)
    {
        return Err(format!("bottom row {bottom:?} is not 0 0 0 1"));
    }
    let r = Matrix3::new(m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]);
    let dev = (r.transpose() * r - Matrix3::identity()).abs().max();
    let det = r.determinant();
    if dev > tol || (det - 1.0).abs() > tol {
        return Err(format!(
            "rotation block is not orthonormal with det +1 (max |RᵀR − I| = {dev:.3e}, \
             det = {det:.6}, tolerance {tol})"
        ));
    }
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    Ok((
        crate::ingest::stream::canonical_wxyz([q.w, q.i, q.j, q.k]),
        [m[3], m[7], m[11]],
    ))
}

#[cfg(test)]
mod tests {
    use std::fmt::Write as _;
    use std::path::PathBuf;

    use nalgebra::Vector3;

    use super::*;

    struct Frame {
        ts: &'static str,
        number: u64,
        q: UnitQuaternion<f64>,
        t: [f64; 3],
        ok: bool,
    }

    fn frames() -> Vec<Frame> {
        let q = |ax: [f64; 3], a: f64| UnitQuaternion::from_scaled_axis(Vector3::from(ax) * a);
        vec![
            Frame {
                ts: "14.300000",
                number: 7,
                q: q([0.0, 0.0, 1.0], 0.3),
                t: [1.5, 2.0, -3.0],
                ok: true,
            },
            Frame {
                ts: "14.333333",
                number: 8,
                q: q([1.0, 0.0, 0.0], 2.0),
                t: [4.0, 5.0, 6.0],
                ok: true,
            },
            Frame {
                ts: "14.366667",
                number: 9,
                q: q([0.0, 1.0, 0.0], 1.0),
                t: [0.0; 3],
                ok: false,
            },
            Frame {
                ts: "14.4",
                number: 10,
                q: q([0.6, 0.0, 0.8], 3.0),
                t: [-7.0, 8.5, 9.25],
                ok: true,
            },
        ]
    }

    fn matrix_text(q: &UnitQuaternion<f64>, t: [f64; 3]) -> String {
        let r = q.to_rotation_matrix();
        let m = r.matrix();
        let mut s = String::new();
        for i in 0..3 {
            for j in 0..3 {
                let _ = write!(s, "{} ", m[(i, j)]);
            }
            let _ = write!(s, "{} ", t[i]);
        }
        s.push_str("0 0 0 1");
        s
    }

    /// A PLUS header in MetaImage (`sep = " = "`) or NRRD (`sep = ":="`) syntax.
    fn header(nrrd: bool) -> Vec<u8> {
        let sep = if nrrd { ":=" } else { " = " };
        let mut s = String::new();
        if nrrd {
            s.push_str("NRRD0004\n# Complete NRRD file format specification at:\n");
            s.push_str("type: unsigned char\ndimension: 3\nsizes: 2 2 4\nencoding: raw\n");
        } else {
            s.push_str("ObjectType = Image\r\nNDims = 3\r\nDimSize = 2 2 4\r\n");
            s.push_str("ElementType = MET_UCHAR\r\n");
        }
        let eol = if nrrd { "\n" } else { "\r\n" };
        for (i, f) in frames().iter().enumerate() {
            let _ = write!(s, "Seq_Frame{i:04}_FrameNumber{sep}{}{eol}", f.number);
            let _ = write!(s, "Seq_Frame{i:04}_ImageStatus{sep}OK{eol}");
            let _ = write!(
                s,
                "Seq_Frame{i:04}_StylusToTrackerTransform{sep}{}{eol}",
                if f.ok {
                    matrix_text(&f.q, f.t)
                } else {
                    "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1".into()
                }
            );
            let _ = write!(
                s,
                "Seq_Frame{i:04}_StylusToTrackerTransformStatus{sep}{}{eol}",
                if f.ok { "OK" } else { "INVALID" }
            );
            let _ = write!(
                s,
                "Seq_Frame{i:04}_ProbeToTrackerTransform{sep}1 0 0 {i} 0 1 0 0 0 0 1 0 0 0 0 1{eol}"
            );
            let _ = write!(s, "Seq_Frame{i:04}_Timestamp{sep}{}{eol}", f.ts);
        }
        if nrrd {
            s.push('\n');
        } else {
            s.push_str("ElementDataFile = LOCAL\r\n");
        }
        let mut bytes = s.into_bytes();
        // The pixel payload: binary, with newlines and invalid UTF-8.
        bytes.extend((0..=255u8).cycle().take(16 * 1024));
        bytes
    }

    fn write_tmp(name: &str, content: &[u8]) -> (tempfile::TempDir, PathBuf) {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join(name);
        std::fs::write(&p, content).expect("write");
        (dir, p)
    }

    #[test]
    fn round_trip_mha_and_nrrd() {
        for nrrd in [false, true] {
            let name = if nrrd { "seq.seq.nrrd" } else { "seq.mha" };
            let (_d, p) = write_tmp(name, &header(nrrd));
            let log = read_plus_sequence(&p, &PlusSequenceReader::default()).expect("read");
            assert_eq!(log.time_source, TimeSource::Column);
            let names: Vec<&str> = log.tools.iter().map(|t| t.name.as_str()).collect();
            assert_eq!(names, ["StylusToTracker", "ProbeToTracker"]);
            let s = log.tool("StylusToTracker").expect("stylus");
            assert_eq!(
                s.t_dev_ns,
                [
                    14_300_000_000,
                    14_333_333_000,
                    14_366_667_000,
                    14_400_000_000
                ]
            );
            assert_eq!(s.counter, [7, 8, 9, 10]);
            assert_eq!(
                s.status,
                [
                    PoseStatus::Ok,
                    PoseStatus::Ok,
                    PoseStatus::Invalid,
                    PoseStatus::Ok
                ]
            );
            for (k, f) in frames().iter().enumerate() {
                if !f.ok {
                    assert!(s.rotation_wxyz[k][0].is_nan() && s.translation_mm[k][0].is_nan());
                    continue;
                }
                let q = s.rotation_wxyz[k];
                let got = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                    q[0], q[1], q[2], q[3],
                ));
                assert!(got.angle_to(&f.q) < 1e-9, "frame {k}");
                assert_eq!(s.translation_mm[k], f.t);
                assert!(q[0] >= 0.0, "sign convention w ≥ 0 at {k}");
            }
            let probe = log.tool("ProbeToTracker").expect("probe");
            assert_eq!(probe.translation_mm[3], [3.0, 0.0, 0.0]);
            assert_eq!(probe.status, [PoseStatus::Ok; 4]);
        }
    }

    fn read_err(content: &[u8]) -> String {
        let (_d, p) = write_tmp("bad.mha", content);
        let e = read_plus_sequence(&p, &PlusSequenceReader::default())
            .expect_err("must fail")
            .to_string();
        assert!(e.contains("bad.mha:"), "{e}");
        e
    }

    #[test]
    fn bad_inputs() {
        let good = String::from_utf8_lossy(&header(false)).into_owned();
        let good = good
            .split("ElementDataFile")
            .next()
            .unwrap_or_default()
            .to_string();
        // Line numbers: 4 preamble lines, then 6 lines per frame.
        let e = read_err(
            good.replacen(
                &matrix_text(&frames()[0].q, frames()[0].t),
                "2 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1",
                1,
            )
            .as_bytes(),
        );
        assert!(e.contains(":7:") && e.contains("not orthonormal"), "{e}");
        let e = read_err(
            good.replacen(
                "0 0 0 1\r\nSeq_Frame0000_StylusToTrackerTransformStatus",
                "0 0 1\r\nSeq_Frame0000_StylusToTrackerTransformStatus",
                1,
            )
            .as_bytes(),
        );
        assert!(
            e.contains(":7:") && e.contains("expected 16 numbers") && e.contains("found 15"),
            "{e}"
        );
        let e = read_err(
            good.replacen("Transform = 1 0 0 0 0 1", "Transform = 1 0 0 0 0 x", 1)
                .as_bytes(),
        );
        assert!(e.contains("`x` is not a number"), "{e}");
        let e = read_err(
            good.replacen("TransformStatus = INVALID", "TransformStatus = BROKEN", 1)
                .as_bytes(),
        );
        assert!(
            e.contains(":20:") && e.contains("unknown status `BROKEN`"),
            "{e}"
        );
        let e = read_err(
            good.replacen("Timestamp = 14.4", "Timestamp = 14.2", 1)
                .as_bytes(),
        );
        assert!(e.contains(":25:") && e.contains("goes backwards"), "{e}");
        let e = read_err(
            good.replacen("Seq_Frame0001_Timestamp = 14.333333", "X = 1", 1)
                .as_bytes(),
        );
        assert!(
            e.contains(":13:") && e.contains("no Seq_Frame0001_Timestamp"),
            "{e}"
        );
        let e = read_err(b"");
        assert!(e.contains(":1:") && e.contains("empty file"), "{e}");
        let e = read_err(b"ObjectType = Image\nNDims = 3\nElementDataFile = LOCAL\n\x00\x01");
        assert!(e.contains(":3:") && e.contains("no `Seq_Frame"), "{e}");
        let e = read_err(b"ObjectType = Image\nthis is no header\n");
        assert!(e.contains(":2:") && e.contains("Key = Value"), "{e}");
        let e = read_err(b"ObjectType = Image\n\xff\xfe\x00garbage\n");
        assert!(e.contains(":2:") && e.contains("not text"), "{e}");
    }
}
