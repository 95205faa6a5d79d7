//! A walk over a DICOM file's element headers that refuses any declared length the file
//! cannot hold, before dicom-object reads it: dicom-object allocates an element's declared
//! 32-bit length before it finds the file too short, so one changed length in a 10 KB file
//! cost up to 4 GB (found by `tests/fuzz_parsers.rs`). With the walk, what dicom-object
//! allocates is bounded by the file's size.
//!
//! The walk follows the parser's own rules: the file meta group in explicit VR little
//! endian, then the data set in its transfer syntax (implicit or explicit VR, little or big
//! endian; a deflated data set is not walked). Sequences and items are walked into, other
//! values skipped with a seek; delimiters carry no length. The whole file is walked, also
//! for the header scan (which reads up to Pixel Data): elements nested in sequences may
//! carry any tag, so no tag order ends the walk early. An unknown VR is read as UN (32-bit length), as the parser
//! does, and a fixed-size binary value (US, SS, UL, SL, FL, FD, AT) whose length is not a
//! multiple of its size is refused: the parser loses the element boundaries there.

use std::io::{BufReader, Read};
use std::path::Path;

use dicom_core::Tag;
use dicom_core::dictionary::{DataDictionary, DataDictionaryEntry};
use dicom_dictionary_std::StandardDataDictionary;

use crate::error::{Error, IoContext, Result};

const UNDEFINED: u32 = u32::MAX;
const PIXEL_DATA: (u16, u16) = (0x7fe0, 0x0010);

/// VRs whose length field is 16 bits in explicit VR.
const SHORT_VRS: [&[u8; 2]; 21] = [
    b"AE", b"AS", b"AT", b"CS", b"DA", b"DS", b"DT", b"FL", b"FD", b"IS", b"LO", b"LT", b"PN",
    b"SH", b"SL", b"SS", b"ST", b"TM", b"UI", b"UL", b"US",
];

fn record(g: u16, e: u16) -> String {
    format!("tag ({g:04X},{e:04X})")
}

/// Checks every element length of the DICOM file at `path` (with its 128-byte preamble and
/// `DICM`) against the bytes left in the file, at every depth. Values are skipped with a
/// seek, so walking past Pixel Data costs no read.
pub fn check_element_lengths(path: &Path) -> Result<()> {
    let file = std::fs::File::open(path).at(path)?;
    let size = file.metadata().at(path)?.len();
    let mut r = BufReader::with_capacity(1 << 14, file);
    let mut pos: u64 = 132;
    r.seek_relative(132).at(path)?;
    let mut big_endian = false;
    let mut explicit = true;
    let mut in_meta = true;
    // Encapsulated Pixel Data: its items are fragments, skipped rather than walked into.
    let mut fragments = false;
    let mut head = [0u8; 8];
    loop {
        if pos + 8 > size {
            return Ok(()); // what is left is the parser's to judge (truncation)
        }
        r.read_exact(&mut head).at(path)?;
        pos += 8;
        if in_meta && u16::from_le_bytes([head[0], head[1]]) != 0x0002 {
            in_meta = false;
        }
        let le = in_meta || !big_endian;
        let u16_at = |b: &[u8], i: usize| {
            if le {
                u16::from_le_bytes([b[i], b[i + 1]])
            } else {
                u16::from_be_bytes([b[i], b[i + 1]])
            }
        };
        let u32_of = |b: [u8; 4]| {
            if le {
                u32::from_le_bytes(b)
            } else {
                u32::from_be_bytes(b)
            }
        };
        let (g, e) = (u16_at(&head, 0), u16_at(&head, 2));
        let left = |pos: u64| size - pos;
        let too_long = |len: u64, pos: u64| {
            Error::at_record(
                path,
                record(g, e),
                format!(
                    "declares {len} value bytes, but only {} are left in the file",
                    left(pos)
                ),
            )
        };
        if g == 0xfffe {
            let len = u32_of([head[4], head[5], head[6], head[7]]);
            match e {
                0xe00d => continue,
                0xe0dd => {
                    fragments = false;
                    continue;
                }
                _ => {}
            }
            if len == UNDEFINED {
                continue; // an item of undefined length: walked into
            }
            if u64::from(len) > left(pos) {
                return Err(too_long(len.into(), pos));
            }
            if fragments {
                r.seek_relative(len.into()).at(path)?;
                pos += u64::from(len);
            }
            continue; // an item of a sequence: walked into
        }
        let (vr, len) = if in_meta || explicit {
            let vr = [head[4], head[5]];
            if SHORT_VRS.contains(&&vr) {
                (Some(vr), u32::from(u16_at(&head, 6)))
            } else {
                if pos + 4 > size {
                    return Ok(());
                }
                let mut l = [0u8; 4];
                r.read_exact(&mut l).at(path)?;
                pos += 4;
                (Some(vr), u32_of(l))
            }
        } else {
            (None, u32_of([head[4], head[5], head[6], head[7]]))
        };
        let is_sq = match vr {
            Some(v) => &v == b"SQ",
            None => StandardDataDictionary
                .by_tag(Tag(g, e))
                .is_some_and(|d| d.vr().relaxed() == dicom_core::VR::SQ),
        };
        if len == UNDEFINED && vr.is_some_and(|v| &v == b"UN") {
            // An implicit-VR sequence inside explicit VR: not walked further (the parser
            // switches encodings there).
            return Ok(());
        }
        if len == UNDEFINED {
            // A sequence, or encapsulated Pixel Data (its items are fragments).
            fragments = (g, e) == PIXEL_DATA;
            continue;
        }
        if u64::from(len) > left(pos) {
            return Err(too_long(len.into(), pos));
        }
        if let Some(v) = vr {
            let unit = match &v {
                b"SS" | b"US" => 2,
                b"SL" | b"UL" | b"FL" | b"AT" => 4,
                b"FD" => 8,
                _ => 1,
            };
            if len % unit != 0 {
                return Err(Error::at_record(
                    path,
                    record(g, e),
                    format!(
                        "{} value of {len} bytes is not a multiple of {unit}",
                        String::from_utf8_lossy(&v)
                    ),
                ));
            }
        }
        if is_sq {
            continue; // a defined-length sequence: its items are walked into
        }
        if in_meta && (g, e) == (0x0002, 0x0010) {
            let mut uid = vec![0u8; len as usize];
            r.read_exact(&mut uid).at(path)?;
            pos += u64::from(len);
            let uid = String::from_utf8_lossy(&uid);
            match uid.trim_end_matches(['\0', ' ']) {
                "1.2.840.10008.1.2" => explicit = false,
                "1.2.840.10008.1.2.2" => big_endian = true,
                // Deflated: the data set is compressed, nothing to walk.
                "1.2.840.10008.1.2.1.99" | "1.2.840.10008.1.2.8.1" => return Ok(()),
                _ => {}
            }
            continue;
        }
        r.seek_relative(len.into()).at(path)?;
        pos += u64::from(len);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fixture_slice() -> std::path::PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/tiny/imaging/ct_dicom/IM00001.dcm")
    }

    #[test]
    fn a_valid_file_passes_and_an_impossible_length_is_refused() {
        check_element_lengths(&fixture_slice()).unwrap();
        let mut b = std::fs::read(fixture_slice()).unwrap();
        // The first 32-bit length after the meta group: (0008,0005)'s data set sibling with
        // a long VR, or Pixel Data; make Pixel Data's length huge.
        let at = b
            .windows(4)
            .rposition(|w| w == [0xe0, 0x7f, 0x10, 0x00])
            .unwrap();
        b[at + 8..at + 12].copy_from_slice(&0x7fff_fff0u32.to_le_bytes());
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("x.dcm");
        std::fs::write(&p, &b).unwrap();
        let e = check_element_lengths(&p).unwrap_err().to_string();
        assert!(e.contains("(7FE0,0010)") && e.contains("only"), "{e}");
        // Inside a sequence item, a tag after Pixel Data's is checked too.
        let slow = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fuzz_corpus/dicom/slow-nested-tag--IM00002.dcm");
        let e = check_element_lengths(&slow).unwrap_err().to_string();
        assert!(e.contains("(FF00,FFFF)"), "{e}");
    }
}
