//! PNG files on their way into a dataset: every chunk checked (length, CRC, order), the
//! image stream fully decoded (zlib, filters, size), and the file rewritten with only the
//! chunks that decide its pixels. Camera software writes serial numbers, user names and
//! times into text chunks (`tEXt`, `zTXt`, `iTXt`), `tIME` and `eXIf`; an ICC profile
//! (`iCCP`) carries a free-text name. None of them reaches an output.
//!
//! Colour frames may also be JPEG ([`clean_jpeg`]): their APP segments (Exif with the
//! camera's serial number and owner, XMP, maker notes) and comments are dropped the same way,
//! and the image is decoded in full.

use std::path::Path;

use crate::error::{Error, IoContext, Result};

/// The 8-byte PNG signature.
const SIGNATURE: [u8; 8] = [0x89, b'P', b'N', b'G', 0x0D, 0x0A, 0x1A, 0x0A];

/// Ancillary chunks kept because they change how the pixels are read: transparency, gamma,
/// chromaticities, the sRGB intent, significant bits. Every other ancillary chunk (text,
/// time, Exif, ICC profiles with their names, private chunks) is dropped.
const KEPT_ANCILLARY: [&[u8; 4]; 5] = [b"tRNS", b"gAMA", b"cHRM", b"sRGB", b"sBIT"];

/// Limits of a PNG read into a dataset.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PngLimits {
    /// Largest file, bytes (default 64 MiB).
    pub max_file_bytes: u64,
    /// Largest decoded image, bytes (default 256 MiB).
    pub max_decoded_bytes: usize,
}

impl Default for PngLimits {
    fn default() -> Self {
        PngLimits {
            max_file_bytes: 64 << 20,
            max_decoded_bytes: 256 << 20,
        }
    }
}

/// What a cleaned PNG dropped.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Cleaned {
    /// The PNG as it goes into the dataset.
    pub bytes: Vec<u8>,
    /// Chunk types dropped, in file order.
    pub dropped: Vec<String>,
}

fn chunk_name(t: &[u8]) -> String {
    t.iter()
        .map(|&b| {
            if b.is_ascii_alphabetic() {
                b as char
            } else {
                '?'
            }
        })
        .collect()
}

/// Reads `path` (within `limits`), checks it and returns it without identifying chunks.
pub fn read_clean_png(path: &Path, limits: &PngLimits) -> Result<Cleaned> {
    let bytes = read_bounded(path, limits)?;
    clean_png(&bytes, limits).map_err(|why| Error::invalid(path, why))
}

/// The file's bytes, refused unread when it is over `limits.max_file_bytes`.
fn read_bounded(path: &Path, limits: &PngLimits) -> Result<Vec<u8>> {
    let len = std::fs::metadata(path).at(path)?.len();
    if len > limits.max_file_bytes {
        return Err(Error::invalid(
            path,
            format!(
                "image of {len} bytes is over the {} byte limit",
                limits.max_file_bytes
            ),
        ));
    }
    std::fs::read(path).at(path)
}

/// [`read_clean_png`] for a PNG, [`clean_jpeg`] for a JPEG (by the file's first bytes): a
/// colour frame of either format, checked and without identifying data.
pub fn read_clean_image(path: &Path, limits: &PngLimits) -> Result<Cleaned> {
    let bytes = read_bounded(path, limits)?;
    if bytes.starts_with(&[0xFF, 0xD8]) {
        clean_jpeg(&bytes, limits)
    } else {
        clean_png(&bytes, limits)
    }
    .map_err(|why| Error::invalid(path, why))
}

/// Checks `bytes` as a baseline or progressive JPEG and rewrites it without APP1–APP15
/// segments and comments (APP0 keeps its JFIF header without a thumbnail, APP14 `Adobe` is
/// kept: it says how the colours are coded); anything after the end marker is dropped. The
/// result is decoded in full within `limits.max_decoded_bytes`.
pub fn clean_jpeg(bytes: &[u8], limits: &PngLimits) -> std::result::Result<Cleaned, String> {
    if !bytes.starts_with(&[0xFF, 0xD8]) {
        return Err("not a JPEG (no start-of-image marker)".into());
    }
    let mut out = Vec::with_capacity(bytes.len());
    out.extend_from_slice(&[0xFF, 0xD8]);
    let mut dropped = Vec::new();
    let mut pos = 2usize;
    let mut ended = false;
    while pos < bytes.len() {
        if bytes[pos] != 0xFF || pos + 1 >= bytes.len() {
            return Err(format!("byte {pos}: expected a marker"));
        }
        let marker = bytes[pos + 1];
        match marker {
            0xFF => {
                pos += 1; // fill byte
                continue;
            }
            0xD9 => {
                out.extend_from_slice(&[0xFF, 0xD9]);
                ended = true;
                break;
            }
            0xD0..=0xD7 | 0x01 => {
                out.extend_from_slice(&bytes[pos..pos + 2]);
                pos += 2;
                continue;
            }
            _ => {}
        }
        if pos + 4 > bytes.len() {
            return Err(format!(
                "byte {pos}: marker FF{marker:02X} without its length (truncated file)"
            ));
        }
        let n = u16::from_be_bytes([bytes[pos + 2], bytes[pos + 3]]) as usize;
        if n < 2 || pos + 2 + n > bytes.len() {
            return Err(format!(
                "byte {pos}: segment FF{marker:02X} declares {n} bytes, {} are left (truncated file)",
                bytes.len() - pos - 2
            ));
        }
        let seg = &bytes[pos..pos + 2 + n];
        let body = &seg[4..];
        match marker {
            0xE0 if body.starts_with(b"JFIF\0") && body.len() >= 14 => {
                // JFIF header without its thumbnail.
                out.extend_from_slice(&[0xFF, 0xE0, 0x00, 0x10]);
                out.extend_from_slice(&body[..12]);
                out.extend_from_slice(&[0, 0]);
                if body.len() > 14 {
                    dropped.push("APP0 thumbnail".to_string());
                }
            }
            0xEE if body.starts_with(b"Adobe") => out.extend_from_slice(seg),
            0xE0..=0xEF => dropped.push(format!("APP{}", marker - 0xE0)),
            0xFE => dropped.push("COM".into()),
            _ => out.extend_from_slice(seg),
        }
        pos += 2 + n;
        if marker == 0xDA {
            // Entropy-coded data up to the next marker that is not a stuffed byte or a
            // restart marker.
            let start = pos;
            while pos + 1 < bytes.len()
                && (bytes[pos] != 0xFF || matches!(bytes[pos + 1], 0x00 | 0xD0..=0xD7))
            {
                pos += 1;
            }
            if pos + 1 >= bytes.len() {
                return Err(
                    "scan data runs to the end of the file without an end marker (truncated file)"
                        .into(),
                );
            }
            out.extend_from_slice(&bytes[start..pos]);
        }
    }
    if !ended {
        return Err("no end-of-image marker (truncated file)".into());
    }
    let mut reader =
        image::ImageReader::with_format(std::io::Cursor::new(&out), image::ImageFormat::Jpeg);
    let mut lim = image::Limits::default();
    lim.max_alloc = Some(limits.max_decoded_bytes as u64);
    reader.limits(lim);
    reader
        .decode()
        .map_err(|e| format!("JPEG does not decode: {e}"))?;
    Ok(Cleaned {
        bytes: out,
        dropped,
    })
}

/// Checks `bytes` as a PNG and rewrites it with only the critical chunks and
/// [`KEPT_ANCILLARY`]; anything after `IEND` is dropped. `Err` names the chunk and what is
/// wrong with it.
pub fn clean_png(bytes: &[u8], limits: &PngLimits) -> std::result::Result<Cleaned, String> {
    if bytes.len() < 8 || bytes[..8] != SIGNATURE {
        return Err("not a PNG (no PNG signature)".into());
    }
    let mut out = Vec::with_capacity(bytes.len());
    out.extend_from_slice(&SIGNATURE);
    let mut dropped = Vec::new();
    let mut pos = 8usize;
    let mut index = 0usize;
    let mut ended = false;
    // Order (PNG spec §5.6): IHDR once and first; PLTE at most once, before the image data;
    // the IDAT chunks consecutive; the kept ancillary chunks before the image data.
    let (mut plte, mut idat_seen, mut idat_done) = (false, false, false);
    while pos < bytes.len() {
        let at = |what: &str| format!("chunk {index} at byte {pos}: {what}");
        if bytes.len() - pos < 12 {
            return Err(at("truncated chunk header"));
        }
        let n = u32::from_be_bytes(bytes[pos..pos + 4].try_into().expect("4 bytes")) as usize;
        let kind = &bytes[pos + 4..pos + 8];
        if n > 0x7fff_ffff || bytes.len() - pos - 12 < n {
            return Err(at(&format!(
                "{} declares {n} data bytes, {} are left (truncated file)",
                chunk_name(kind),
                bytes.len() - pos - 12
            )));
        }
        let body = &bytes[pos + 4..pos + 8 + n];
        let crc = u32::from_be_bytes(bytes[pos + 8 + n..pos + 12 + n].try_into().expect("4"));
        if crc32fast::hash(body) != crc {
            return Err(at(&format!("{} has a wrong CRC", chunk_name(kind))));
        }
        if !kind.iter().all(u8::is_ascii_alphabetic) {
            return Err(at("chunk type is not four letters"));
        }
        if index == 0 && kind != b"IHDR" {
            return Err(at(&format!(
                "the first chunk is {}, not IHDR",
                chunk_name(kind)
            )));
        }
        if index > 0 && kind == b"IHDR" {
            return Err(at("a second IHDR"));
        }
        if kind == b"IDAT" {
            if idat_done {
                return Err(at("IDAT chunks are not consecutive"));
            }
            idat_seen = true;
        } else if idat_seen {
            idat_done = true;
        }
        if kind == b"PLTE" {
            if plte || idat_seen {
                return Err(at("PLTE repeated or after the image data"));
            }
            plte = true;
        }
        if idat_seen && KEPT_ANCILLARY.iter().any(|k| *k == kind) {
            return Err(at(&format!("{} after the image data", chunk_name(kind))));
        }
        if kind == b"IEND" && n != 0 {
            return Err(at("IEND carries data"));
        }
        let critical = kind[0].is_ascii_uppercase();
        if critical || KEPT_ANCILLARY.iter().any(|k| *k == kind) {
            if critical && !matches!(kind, b"IHDR" | b"PLTE" | b"IDAT" | b"IEND") {
                return Err(at(&format!("unknown critical chunk {}", chunk_name(kind))));
            }
            out.extend_from_slice(&bytes[pos..pos + 12 + n]);
        } else {
            dropped.push(chunk_name(kind));
        }
        pos += 12 + n;
        index += 1;
        if kind == b"IEND" {
            ended = true;
            break;
        }
    }
    if !ended {
        return Err(format!(
            "no IEND chunk after {index} chunks (truncated file)"
        ));
    }
    if !idat_seen {
        return Err("no IDAT chunk: no image data".into());
    }
    // The image stream: zlib, filters and size, decoded in full.
    let mut decoder = png::Decoder::new_with_limits(
        std::io::Cursor::new(&out),
        png::Limits {
            bytes: limits.max_decoded_bytes,
        },
    );
    decoder.ignore_checksums(false);
    let mut reader = decoder
        .read_info()
        .map_err(|e| format!("PNG header: {e}"))?;
    let size = reader
        .output_buffer_size()
        .ok_or("the decoded image does not fit in memory")?;
    if size > limits.max_decoded_bytes {
        return Err(format!(
            "the decoded image is {size} bytes, over the {} byte limit",
            limits.max_decoded_bytes
        ));
    }
    let mut buf = vec![0u8; size];
    reader
        .next_frame(&mut buf)
        .map_err(|e| format!("image data: {e}"))?;
    // The rest of the stream up to IEND (trailing data in the zlib stream, late chunks).
    reader
        .finish()
        .map_err(|e| format!("after the image data: {e}"))?;
    Ok(Cleaned {
        bytes: out,
        dropped,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png_with_text() -> Vec<u8> {
        let mut v = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut v, 3, 2);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            enc.add_text_chunk("Author".into(), "Dr. Jane Doe, serial 4711".into())
                .unwrap();
            enc.add_ztxt_chunk("Comment".into(), "patient John Smith".into())
                .unwrap();
            enc.add_itxt_chunk("Software".into(), "RealSense Viewer on host OR-3".into())
                .unwrap();
            let mut w = enc.write_header().unwrap();
            w.write_image_data(&[7u8; 18]).unwrap();
        }
        v
    }

    #[test]
    fn jpeg_app_segments_and_comments_are_dropped_and_damage_is_refused() {
        let img =
            image::RgbImage::from_fn(32, 16, |x, y| image::Rgb([x as u8 * 8, y as u8 * 16, 99]));
        let mut jpg = Vec::new();
        img.write_to(
            &mut std::io::Cursor::new(&mut jpg),
            image::ImageFormat::Jpeg,
        )
        .unwrap();
        // Insert an Exif APP1 and a comment after SOI.
        let mut tagged = vec![0xFF, 0xD8];
        let exif = b"Exif\0\0serial 8700449 owner Dr Who";
        tagged.extend_from_slice(&[0xFF, 0xE1, 0, (exif.len() + 2) as u8]);
        tagged.extend_from_slice(exif);
        let com = b"operator jdoe";
        tagged.extend_from_slice(&[0xFF, 0xFE, 0, (com.len() + 2) as u8]);
        tagged.extend_from_slice(com);
        tagged.extend_from_slice(&jpg[2..]);
        tagged.extend_from_slice(b"trailing");
        let c = clean_jpeg(&tagged, &PngLimits::default()).unwrap();
        assert!(c.dropped.contains(&"APP1".to_string()) && c.dropped.contains(&"COM".to_string()));
        assert!(!c.bytes.windows(6).any(|w| w == b"serial" || w == b"operat"));
        assert!(c.bytes.ends_with(&[0xFF, 0xD9]));
        let a = image::load_from_memory(&c.bytes).unwrap().to_rgb8();
        let b = image::load_from_memory(&jpg).unwrap().to_rgb8();
        assert_eq!(a, b, "the pixels are unchanged");
        assert_eq!(
            clean_jpeg(&c.bytes, &PngLimits::default()).unwrap().bytes,
            c.bytes
        );
        let cut = &c.bytes[..c.bytes.len() / 2];
        assert!(
            clean_jpeg(cut, &PngLimits::default())
                .unwrap_err()
                .contains("truncated")
        );
    }

    #[test]
    fn text_chunks_are_dropped_and_pixels_kept() {
        let raw = png_with_text();
        let c = clean_png(&raw, &PngLimits::default()).unwrap();
        assert_eq!(c.dropped, ["tEXt", "zTXt", "iTXt"]);
        for word in ["Jane", "Smith", "OR-3", "tEXt", "zTXt", "iTXt"] {
            assert!(
                !c.bytes.windows(word.len()).any(|w| w == word.as_bytes()),
                "{word}"
            );
        }
        let a = image::load_from_memory(&raw).unwrap().to_rgb8();
        let b = image::load_from_memory(&c.bytes).unwrap().to_rgb8();
        assert_eq!(a, b);
        // Cleaning is idempotent.
        let again = clean_png(&c.bytes, &PngLimits::default()).unwrap();
        assert_eq!(again.bytes, c.bytes);
        assert!(again.dropped.is_empty());
    }

    #[test]
    fn broken_pngs_are_refused_with_the_chunk() {
        let raw = png_with_text();
        let lim = PngLimits::default();
        // Truncated in the middle.
        let e = clean_png(&raw[..raw.len() - 20], &lim).unwrap_err();
        assert!(e.contains("truncated"), "{e}");
        // A flipped bit in the image data: the CRC does not match.
        let mut bad = raw.clone();
        let idat = bad.windows(4).position(|w| w == b"IDAT").unwrap();
        bad[idat + 6] ^= 0x40;
        let e = clean_png(&bad, &lim).unwrap_err();
        assert!(e.contains("IDAT has a wrong CRC"), "{e}");
        // A valid CRC over broken zlib data.
        let mut z = raw.clone();
        let n = u32::from_be_bytes(z[idat - 4..idat].try_into().unwrap()) as usize;
        for b in &mut z[idat + 4..idat + 4 + n] {
            *b = 0xAA;
        }
        let crc = crc32fast::hash(&z[idat..idat + 4 + n]);
        z[idat + 4 + n..idat + 8 + n].copy_from_slice(&crc.to_be_bytes());
        let e = clean_png(&z, &lim).unwrap_err();
        assert!(e.contains("image data") || e.contains("PNG header"), "{e}");
        // Not a PNG; a tail after IEND is dropped.
        assert!(
            clean_png(b"GIF89a....", &lim)
                .unwrap_err()
                .contains("signature")
        );
        let mut tail = raw.clone();
        tail.extend_from_slice(&[0u8; 1000]);
        assert_eq!(
            clean_png(&tail, &lim).unwrap().bytes,
            clean_png(&raw, &lim).unwrap().bytes
        );
        // A second IHDR; a kept chunk after the image data.
        let ihdr = raw[8..33].to_vec();
        let twice = [&raw[..33], &ihdr[..], &raw[33..]].concat();
        assert!(clean_png(&twice, &lim).unwrap_err().contains("second IHDR"));
        let iend = raw.len() - 12;
        let mut body = b"gAMA".to_vec();
        body.extend_from_slice(&45455u32.to_be_bytes());
        let mut chunk = 4u32.to_be_bytes().to_vec();
        chunk.extend_from_slice(&body);
        chunk.extend_from_slice(&crc32fast::hash(&body).to_be_bytes());
        let late = [&raw[..iend], &chunk[..], &raw[iend..]].concat();
        assert!(
            clean_png(&late, &lim)
                .unwrap_err()
                .contains("gAMA after the image data")
        );
        // Limits.
        let tiny = PngLimits {
            max_file_bytes: 64,
            max_decoded_bytes: 8,
        };
        assert!(clean_png(&raw, &tiny).unwrap_err().contains("limit"));
    }
}
