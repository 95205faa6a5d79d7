//! The RGB-D recording (`docs/case-format.md` §8): `frames.csv` and `intrinsics.json` of an
//! RGB-D folder into an [`RgbdIndex`] in the camera's own clock. Dropped frames are found
//! from frame-counter gaps, and wrapped 32-bit counters are unwrapped. Every referenced image
//! is checked from its header only (size, bit depth, channels); pixels are decoded later, on
//! demand, by [`decode_depth_mm`] and [`decode_color_rgb8`].

use std::fs::File;
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Error, IoContext, Result};
use crate::ingest::case::{check_relative, read_json};
use crate::ingest::stream::{CounterGap, RgbdFrame, RgbdIndex, StreamReader};

/// Fixed name of the frame table inside the RGB-D folder.
pub const FRAMES_CSV: &str = "frames.csv";
/// Fixed name of the calibration inside the RGB-D folder.
pub const INTRINSICS_JSON: &str = "intrinsics.json";
/// Distortion model names accepted in `intrinsics.json` (librealsense `rs2_distortion`).
pub const DISTORTION_MODELS: [&str; 6] = [
    "none",
    "modified_brown_conrady",
    "inverse_brown_conrady",
    "ftheta",
    "brown_conrady",
    "kannala_brandt4",
];
/// The columns `frames.csv` must have (in any order; further columns are ignored).
pub const FRAMES_COLUMNS: [&str; 5] = [
    "frame_counter",
    "hw_timestamp_ms",
    "arrival_unix_ns",
    "color",
    "depth",
];
/// A counter that falls from at least `2^32 − WRAP_WINDOW` to below `WRAP_WINDOW` has
/// wrapped around 32 bits; any other decrease is an error.
pub const WRAP_WINDOW: u64 = 1 << 20;
/// Largest image (width × height) that [`decode_depth_mm`] and [`decode_color_rgb8`] decode.
pub const MAX_DECODE_PIXELS: u64 = 1 << 26;

const COUNTER_WRAP: u64 = 1 << 32;
const MAX_LINE_BYTES: u64 = 64 * 1024;

/// Intrinsics of one stream (`rs2_intrinsics`), as in `intrinsics.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Intrinsics {
    /// Image width, px.
    pub width: u32,
    /// Image height, px.
    pub height: u32,
    /// Principal point x, px.
    pub ppx: f64,
    /// Principal point y, px.
    pub ppy: f64,
    /// Focal length x, px.
    pub fx: f64,
    /// Focal length y, px.
    pub fy: f64,
    /// Distortion model, one of [`DISTORTION_MODELS`].
    pub model: String,
    /// Distortion coefficients (Brown–Conrady k1, k2, p1, p2, k3).
    pub coeffs: [f64; 5],
}

/// `intrinsics.json` as a whole: both streams, the depth unit and the device.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RgbdCalibration {
    /// Colour stream (depth is aligned to it).
    pub color: Intrinsics,
    /// Depth stream (aligned to colour: same size).
    pub depth: Intrinsics,
    /// Metres per depth unit.
    pub depth_scale: f64,
    /// Camera model string.
    pub device: String,
}

impl RgbdCalibration {
    /// Checks what serde cannot: positive sizes and focal lengths, finite numbers, a known
    /// distortion model, a positive depth scale and depth aligned to colour (same size).
    pub fn validate(&self, path: &Path) -> Result<()> {
        for (name, k) in [("color", &self.color), ("depth", &self.depth)] {
            let bad = |m: String| Error::invalid(path, format!("{name}: {m}"));
            if k.width == 0 || k.height == 0 {
                return Err(bad(format!(
                    "image size {}×{} must be at least 1×1",
                    k.width, k.height
                )));
            }
            if !(k.fx.is_finite() && k.fx > 0.0 && k.fy.is_finite() && k.fy > 0.0) {
                return Err(bad(format!(
                    "focal lengths fx = {}, fy = {} must be positive",
                    k.fx, k.fy
                )));
            }
            if !(k.ppx.is_finite() && k.ppy.is_finite()) {
                return Err(bad("principal point must be finite".into()));
            }
            if !k.coeffs.iter().all(|c| c.is_finite()) {
                return Err(bad("distortion coefficients must be finite".into()));
            }
            if !DISTORTION_MODELS.contains(&k.model.as_str()) {
                return Err(bad(format!(
                    "unknown distortion model {} (expected one of {})",
                    short(&k.model),
                    DISTORTION_MODELS.join(", ")
                )));
            }
        }
        if !(self.depth_scale.is_finite() && (1e-7..=0.1).contains(&self.depth_scale)) {
            return Err(Error::invalid(
                path,
                format!(
                    "depth_scale = {} must lie in [1e-7, 0.1] metres per depth unit (RealSense \
                     writes 0.001 or 0.00025, Azure Kinect 0.001)",
                    self.depth_scale
                ),
            ));
        }
        if (self.color.width, self.color.height) != (self.depth.width, self.depth.height) {
            return Err(Error::invalid(
                path,
                format!(
                    "depth must be aligned to colour: depth is {}×{}, colour {}×{}",
                    self.depth.width, self.depth.height, self.color.width, self.color.height
                ),
            ));
        }
        Ok(())
    }
}

/// Reads and validates `intrinsics.json` (parse errors carry line and column).
pub fn read_intrinsics(path: &Path) -> Result<RgbdCalibration> {
    let calib: RgbdCalibration = read_json(path)?;
    calib.validate(path)?;
    Ok(calib)
}

/// What reading the RGB-D folder found besides the index itself.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbdReport {
    /// The full calibration (`intrinsics.json`).
    pub calibration: RgbdCalibration,
    /// How many times the 32-bit frame counter wrapped (and was unwrapped).
    pub wraps: usize,
    /// Frames missing from the counter sequence (sum over the gaps).
    pub dropped_frames: u64,
    /// Rows whose hardware timestamp is not after the previous row's (left as they are).
    pub non_increasing_timestamps: usize,
    /// Image files whose headers were checked (0 when `check_images` is off).
    pub images_checked: usize,
}

/// Reads an RGB-D folder (`frames.csv`, `intrinsics.json`) into an [`RgbdIndex`].
///
/// Counters must increase; a gap is a run of dropped frames, and a fall from near `2^32`
/// to a small value is a 32-bit wrap that is unwrapped (counters in the index keep
/// increasing past `2^32`). Image paths must be relative to the folder, without `..`;
/// every image must exist. With `check_images`, each image's header is read as well
/// (in parallel): depth must be a 16-bit single-channel PNG and colour an 8-bit RGB/RGBA
/// PNG or an RGB JPEG, both of the size in `intrinsics.json`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RgbdReader {
    /// Read every image's header (size, bit depth, channels), not only check it exists.
    pub check_images: bool,
}

impl Default for RgbdReader {
    fn default() -> Self {
        RgbdReader { check_images: true }
    }
}

impl StreamReader for RgbdReader {
    type Output = RgbdIndex;

    fn read(&self, path: &Path) -> Result<RgbdIndex> {
        self.read_with_report(path).map(|(index, _)| index)
    }
}

struct Columns {
    counter: usize,
    hw: usize,
    arrival: usize,
    color: usize,
    depth: usize,
    count: usize,
}

impl RgbdReader {
    /// Reads the RGB-D folder `path` (or its `frames.csv`) and returns the index together
    /// with what [`RgbdIndex`] has no field for (wraps, calibration, counts).
    pub fn read_with_report(&self, path: &Path) -> Result<(RgbdIndex, RgbdReport)> {
        let dir = if path.file_name().is_some_and(|n| n == FRAMES_CSV) && path.is_file() {
            path.parent().unwrap_or(Path::new("."))
        } else {
            path
        };
        let dir = std::path::absolute(dir).at(dir)?;
        let intrinsics_path = dir.join(INTRINSICS_JSON);
        let calibration = read_intrinsics(&intrinsics_path)?;
        let csv_path = dir.join(FRAMES_CSV);
        let file = File::open(&csv_path).at(&csv_path)?;
        let (frames, lines, dropped, wraps, non_increasing) =
            parse_frames(BufReader::new(file), &csv_path, &dir)?;

        let images_checked = check_files(&frames, &lines, &csv_path, &calibration, self)?;
        let dropped_frames = dropped.iter().map(|g| g.last - g.first + 1).sum();
        let index = RgbdIndex {
            source: csv_path,
            frames,
            dropped,
            width: calibration.color.width,
            height: calibration.color.height,
            depth_scale_m: calibration.depth_scale,
        };
        let report = RgbdReport {
            calibration,
            wraps,
            dropped_frames,
            non_increasing_timestamps: non_increasing,
            images_checked,
        };
        Ok((index, report))
    }
}

type Parsed = (Vec<RgbdFrame>, Vec<u64>, Vec<CounterGap>, usize, usize);

/// Parses `frames.csv` text; returns frames, their 1-based line numbers, gaps, wraps and
/// the count of non-increasing hardware timestamps.
fn parse_frames(mut reader: impl BufRead, csv: &Path, dir: &Path) -> Result<Parsed> {
    let mut buf = Vec::new();
    let mut line_no = 0u64;
    let mut columns: Option<Columns> = None;
    let mut frames: Vec<RgbdFrame> = Vec::new();
    let mut lines = Vec::new();
    let mut dropped = Vec::new();
    let mut wraps = 0usize;
    let mut non_increasing = 0usize;
    // (raw counter, unwrapped counter, line) of the previous row.
    let mut prev: Option<(u64, u64, u64)> = None;
    let mut offset = 0u64;
    loop {
        buf.clear();
        let n = (&mut reader)
            .take(MAX_LINE_BYTES + 1)
            .read_until(b'\n', &mut buf)
            .at(csv)?;
        if n == 0 {
            break;
        }
        line_no += 1;
        let bad = |m: String| Error::at_line(csv, line_no, m);
        if buf.len() as u64 > MAX_LINE_BYTES {
            return Err(bad(format!("line is longer than {MAX_LINE_BYTES} bytes")));
        }
        let text = std::str::from_utf8(&buf).map_err(|_| bad("line is not UTF-8".into()))?;
        let text = text.strip_suffix('\n').unwrap_or(text);
        let text = text.strip_suffix('\r').unwrap_or(text);
        let text = if line_no == 1 {
            text.strip_prefix('\u{feff}').unwrap_or(text)
        } else {
            text
        };
        if text.trim().is_empty() {
            continue;
        }
        let fields: Vec<&str> = text.split(',').collect();
        let Some(c) = &columns else {
            columns = Some(header(&fields).map_err(bad)?);
            continue;
        };
        if fields.len() != c.count {
            return Err(bad(format!(
                "expected {} comma-separated fields, found {} (truncated or malformed row)",
                c.count,
                fields.len()
            )));
        }
        let raw = parse_u64(fields[c.counter]).ok_or_else(|| {
            bad(format!(
                "frame_counter {} is not a non-negative integer",
                short(fields[c.counter])
            ))
        })?;
        let t_dev_ns = parse_ms_as_ns(fields[c.hw])
            .map_err(|m| bad(format!("hw_timestamp_ms {}: {m}", short(fields[c.hw]))))?;
        let arrival_ns = parse_i64(fields[c.arrival]).ok_or_else(|| {
            bad(format!(
                "arrival_unix_ns {} is not a 64-bit integer",
                short(fields[c.arrival])
            ))
        })?;
        let color = image_path(dir, "color", fields[c.color]).map_err(&bad)?;
        let depth = image_path(dir, "depth", fields[c.depth]).map_err(&bad)?;

        let counter = match prev {
            None => raw,
            Some((prev_raw, prev_counter, prev_line)) => {
                if raw < prev_raw && is_wrap(prev_raw, raw) {
                    offset = offset
                        .checked_add(COUNTER_WRAP)
                        .ok_or_else(|| bad("too many counter wraps".into()))?;
                    wraps += 1;
                }
                let counter = raw.checked_add(offset).ok_or_else(|| {
                    bad(format!("frame_counter {raw} overflows after unwrapping"))
                })?;
                if counter == prev_counter {
                    return Err(bad(format!(
                        "frame_counter {raw} repeats the counter of line {prev_line}"
                    )));
                }
                if counter < prev_counter {
                    return Err(bad(format!(
                        "frame_counter goes backwards from {prev_raw} (line {prev_line}) to {raw}"
                    )));
                }
                if counter > prev_counter + 1 {
                    dropped.push(CounterGap {
                        first: prev_counter + 1,
                        last: counter - 1,
                    });
                }
                counter
            }
        };
        if frames.last().is_some_and(|f| t_dev_ns <= f.t_dev_ns) {
            non_increasing += 1;
        }
        prev = Some((raw, counter, line_no));
        frames.push(RgbdFrame {
            counter,
            t_dev_ns,
            arrival_ns,
            color,
            depth,
        });
        lines.push(line_no);
    }
    if columns.is_none() {
        return Err(Error::invalid(
            csv,
            format!(
                "empty file: expected the header {}",
                FRAMES_COLUMNS.join(",")
            ),
        ));
    }
    Ok((frames, lines, dropped, wraps, non_increasing))
}

fn header(fields: &[&str]) -> Result<Columns, String> {
    let find = |name: &str| -> Result<usize, String> {
        let mut hits = fields
            .iter()
            .enumerate()
            .filter(|(_, f)| f.trim() == name)
            .map(|(i, _)| i);
        match (hits.next(), hits.next()) {
            (Some(i), None) => Ok(i),
            (None, _) => Err(format!(
                "header lacks the column `{name}` (expected {})",
                FRAMES_COLUMNS.join(",")
            )),
            (Some(_), Some(_)) => Err(format!("header has the column `{name}` twice")),
        }
    };
    Ok(Columns {
        counter: find(FRAMES_COLUMNS[0])?,
        hw: find(FRAMES_COLUMNS[1])?,
        arrival: find(FRAMES_COLUMNS[2])?,
        color: find(FRAMES_COLUMNS[3])?,
        depth: find(FRAMES_COLUMNS[4])?,
        count: fields.len(),
    })
}

fn is_wrap(prev_raw: u64, raw: u64) -> bool {
    (COUNTER_WRAP - WRAP_WINDOW..COUNTER_WRAP).contains(&prev_raw) && raw < WRAP_WINDOW
}

fn image_path(dir: &Path, column: &str, rel: &str) -> Result<PathBuf, String> {
    check_relative(rel).map_err(|m| format!("{column}: {m}"))?;
    Ok(dir.join(rel))
}

fn parse_u64(s: &str) -> Option<u64> {
    if s.is_empty() || !s.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    s.parse().ok()
}

fn parse_i64(s: &str) -> Option<i64> {
    let digits = s.strip_prefix('-').unwrap_or(s);
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    s.parse().ok()
}

/// Parses non-negative decimal milliseconds with up to 6 decimals into exact ns (integer
/// and fraction parsed separately, never through `f64`).
pub fn parse_ms_as_ns(s: &str) -> Result<i64, String> {
    let (int, frac) = match s.split_once('.') {
        Some((i, f)) => {
            if f.is_empty() {
                return Err("no digits after the decimal point".into());
            }
            (i, f)
        }
        None => (s, ""),
    };
    if int.is_empty() || !int.bytes().all(|b| b.is_ascii_digit()) {
        return Err("expected non-negative decimal milliseconds like 1234.567890".into());
    }
    if !frac.bytes().all(|b| b.is_ascii_digit()) {
        return Err("the fraction has a non-digit".into());
    }
    if frac.len() > 6 {
        return Err("more than 6 decimals (finer than 1 ns)".into());
    }
    let ms: i64 = int.parse().map_err(|_| "out of range".to_string())?;
    let mut sub = 0i64;
    for b in frac.bytes() {
        sub = sub * 10 + i64::from(b - b'0');
    }
    for _ in frac.len()..6 {
        sub *= 10;
    }
    ms.checked_mul(1_000_000)
        .and_then(|v| v.checked_add(sub))
        .ok_or_else(|| "out of range for i64 nanoseconds".to_string())
}

/// Checks every referenced file (existence, or the full header check); returns how many
/// headers were read. The error reported is that of the earliest line.
fn check_files(
    frames: &[RgbdFrame],
    lines: &[u64],
    csv: &Path,
    calib: &RgbdCalibration,
    reader: &RgbdReader,
) -> Result<usize> {
    let size = (calib.color.width, calib.color.height);
    let first_error = frames
        .par_iter()
        .zip(lines.par_iter())
        .filter_map(|(f, &line)| {
            let result = if reader.check_images {
                check_color(&f.color, size)
                    .map_err(|m| format!("color image {}: {m}", f.color.display()))
                    .and_then(|()| {
                        check_depth(&f.depth, size)
                            .map_err(|m| format!("depth image {}: {m}", f.depth.display()))
                    })
            } else {
                exists(&f.color)
                    .map_err(|m| format!("color image {}: {m}", f.color.display()))
                    .and_then(|()| {
                        exists(&f.depth)
                            .map_err(|m| format!("depth image {}: {m}", f.depth.display()))
                    })
            };
            result.err().map(|m| (line, m))
        })
        .min_by_key(|(line, _)| *line);
    match first_error {
        Some((line, m)) => Err(Error::at_line(csv, line, m)),
        None => Ok(if reader.check_images {
            2 * frames.len()
        } else {
            0
        }),
    }
}

fn io_message(e: &std::io::Error) -> String {
    if e.kind() == std::io::ErrorKind::NotFound {
        "file does not exist".into()
    } else {
        e.to_string()
    }
}

fn exists(path: &Path) -> Result<(), String> {
    match std::fs::metadata(path) {
        Ok(m) if m.is_file() => Ok(()),
        Ok(_) => Err("is not a file".into()),
        Err(e) => Err(io_message(&e)),
    }
}

fn open_guessed(path: &Path) -> Result<image::ImageReader<BufReader<File>>, String> {
    // The format comes from the content only, never from the file name.
    image::ImageReader::open(path)
        .and_then(|mut r| {
            r.clear_format();
            r.with_guessed_format()
        })
        .map_err(|e| io_message(&e))
}

/// IHDR of a PNG (no pixel data read).
fn png_header(r: BufReader<File>) -> Result<(u32, u32, png::BitDepth, png::ColorType), String> {
    let mut dec = png::Decoder::new(r);
    let info = dec
        .read_header_info()
        .map_err(|e| format!("unreadable PNG header: {e}"))?;
    Ok((info.width, info.height, info.bit_depth, info.color_type))
}

fn bits(d: png::BitDepth) -> u8 {
    match d {
        png::BitDepth::One => 1,
        png::BitDepth::Two => 2,
        png::BitDepth::Four => 4,
        png::BitDepth::Eight => 8,
        png::BitDepth::Sixteen => 16,
    }
}

fn size_check(found: (u32, u32), want: (u32, u32)) -> Result<(), String> {
    if found == want {
        Ok(())
    } else {
        Err(format!(
            "image is {}×{}, intrinsics.json says {}×{}",
            found.0, found.1, want.0, want.1
        ))
    }
}

fn check_color(path: &Path, want: (u32, u32)) -> Result<(), String> {
    let reader = open_guessed(path)?;
    match reader.format() {
        Some(image::ImageFormat::Png) => {
            let (w, h, depth, color) = png_header(reader.into_inner())?;
            if depth != png::BitDepth::Eight
                || !matches!(color, png::ColorType::Rgb | png::ColorType::Rgba)
            {
                return Err(format!(
                    "{}-bit {color:?} PNG; colour must be 8-bit RGB or RGBA",
                    bits(depth)
                ));
            }
            size_check((w, h), want)
        }
        Some(image::ImageFormat::Jpeg) => {
            use image::ImageDecoder as _;
            let dec = reader
                .into_decoder()
                .map_err(|e| format!("unreadable JPEG header: {e}"))?;
            let ct = dec.color_type();
            if ct != image::ColorType::Rgb8 {
                return Err(format!("JPEG with {ct:?} pixels; colour must be 8-bit RGB"));
            }
            size_check(dec.dimensions(), want)
        }
        Some(other) => Err(format!("{other:?} file; colour must be PNG or JPEG")),
        None => Err("not a PNG or JPEG file".into()),
    }
}

fn check_depth(path: &Path, want: (u32, u32)) -> Result<(), String> {
    let reader = open_guessed(path)?;
    if reader.format() != Some(image::ImageFormat::Png) {
        return Err("not a PNG file; depth must be a 16-bit single-channel PNG".into());
    }
    let (w, h, depth, color) = png_header(reader.into_inner())?;
    if depth != png::BitDepth::Sixteen || color != png::ColorType::Grayscale {
        return Err(format!(
            "{}-bit {color:?} PNG; depth must be 16-bit single-channel (grayscale)",
            bits(depth)
        ));
    }
    size_check((w, h), want)
}

fn frame_record(frame: &RgbdFrame) -> String {
    format!("frame {}", frame.counter)
}

/// Reusable buffers for decoding many depth frames: the file bytes and the decoded image
/// (kept between frames so a run over a thousand frames allocates twice, not 2,000 times).
#[derive(Debug, Default)]
pub struct DepthBuffers {
    file: Vec<u8>,
    image: Vec<u8>,
}

impl DepthBuffers {
    /// Decodes the depth PNG of `frame` and returns its stored values as big-endian byte
    /// pairs, row-major (`width × height` pairs; PNG's own sample order, so no conversion
    /// pass). The PNG must be 16-bit single-channel. The file is read whole and decoded from
    /// memory (about a third faster than a buffered file reader for 640×480 frames).
    pub fn decode_be<'a>(&'a mut self, frame: &RgbdFrame) -> Result<&'a [u8]> {
        use std::io::Read;
        let path = &frame.depth;
        let bad = |m: String| Error::at_record(path, frame_record(frame), m);
        // A 16-bit PNG of the largest decodable size, stored uncompressed, is about
        // 2 bytes per pixel; twice that bounds what is read before the header is checked.
        const MAX_FILE_BYTES: u64 = 4 * MAX_DECODE_PIXELS;
        self.file.clear();
        let mut f = File::open(path).at(path)?;
        let len = f.metadata().at(path)?.len();
        if len > MAX_FILE_BYTES {
            return Err(bad(format!(
                "{len} bytes: larger than a {MAX_DECODE_PIXELS}-pixel depth PNG can be"
            )));
        }
        f.read_to_end(&mut self.file).at(path)?;
        let mut dec = png::Decoder::new(std::io::Cursor::new(&self.file[..]));
        dec.set_transformations(png::Transformations::IDENTITY);
        let mut reader = dec
            .read_info()
            .map_err(|e| bad(format!("unreadable PNG: {e}")))?;
        let info = reader.info();
        let (w, h, depth, color) = (info.width, info.height, info.bit_depth, info.color_type);
        if depth != png::BitDepth::Sixteen || color != png::ColorType::Grayscale {
            return Err(bad(format!(
                "{}-bit {color:?} PNG; depth must be 16-bit single-channel (grayscale)",
                bits(depth)
            )));
        }
        if u64::from(w) * u64::from(h) > MAX_DECODE_PIXELS {
            return Err(bad(format!(
                "{w}×{h} is larger than {MAX_DECODE_PIXELS} pixels"
            )));
        }
        let size = reader
            .output_buffer_size()
            .ok_or_else(|| bad("image too large".into()))?;
        self.image.resize(size, 0);
        let out = reader
            .next_frame(&mut self.image)
            .map_err(|e| bad(format!("cannot decode PNG: {e}")))?;
        let n = (out.line_size * out.height as usize).min(self.image.len());
        Ok(&self.image[..n])
    }
}

/// Decodes the depth image of `frame` into its stored 16-bit values, row-major (`width ×
/// height`; 0 = no return). The PNG must be 16-bit single-channel.
pub fn decode_depth_raw(frame: &RgbdFrame) -> Result<Vec<u16>> {
    let mut buffers = DepthBuffers::default();
    Ok(buffers
        .decode_be(frame)?
        .chunks_exact(2)
        .map(|c| u16::from_be_bytes([c[0], c[1]]))
        .collect())
}

/// Decodes the depth image of `frame` into millimetres along the optical axis, row-major
/// (`width × height` values). A stored 0 (no return) becomes `NaN`; any other value `v`
/// becomes `v × depth_scale_m × 1000`. The PNG must be 16-bit single-channel.
pub fn decode_depth_mm(frame: &RgbdFrame, depth_scale_m: f64) -> Result<Vec<f32>> {
    if !(depth_scale_m.is_finite() && depth_scale_m > 0.0) {
        return Err(Error::at_record(
            &frame.depth,
            frame_record(frame),
            format!("depth scale {depth_scale_m} m per unit must be positive"),
        ));
    }
    let mm_per_unit = depth_scale_m * 1000.0;
    Ok(decode_depth_raw(frame)?
        .into_iter()
        .map(|v| match v {
            0 => f32::NAN,
            v => (f64::from(v) * mm_per_unit) as f32,
        })
        .collect())
}

/// Decodes the colour image of `frame` (PNG or JPEG, detected from its content) into 8-bit
/// RGB; an alpha channel is dropped.
pub fn decode_color_rgb8(frame: &RgbdFrame) -> Result<image::RgbImage> {
    let path = &frame.color;
    let bad = |m: String| Error::at_record(path, frame_record(frame), m);
    let reader = image::ImageReader::open(path)
        .at(path)?
        .with_guessed_format()
        .at(path)?;
    if !matches!(
        reader.format(),
        Some(image::ImageFormat::Png | image::ImageFormat::Jpeg)
    ) {
        return Err(bad("not a PNG or JPEG file".into()));
    }
    let (w, h) = reader
        .into_dimensions()
        .map_err(|e| bad(format!("unreadable image header: {e}")))?;
    if u64::from(w) * u64::from(h) > MAX_DECODE_PIXELS {
        return Err(bad(format!(
            "{w}×{h} is larger than {MAX_DECODE_PIXELS} pixels"
        )));
    }
    let img = image::ImageReader::open(path)
        .at(path)?
        .with_guessed_format()
        .at(path)?
        .decode()
        .map_err(|e| bad(format!("cannot decode image: {e}")))?;
    Ok(img.to_rgb8())
}

/// A value for a message: quoted, at most 40 characters.
fn short(s: &str) -> String {
    let cut: String = s.chars().take(40).collect();
    if cut.len() < s.len() {
        format!("{cut:?}…")
    } else {
        format!("{cut:?}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/tiny")
    }

    #[test]
    fn tiny_fixture_index_matches_truth() {
        let (index, report) = RgbdReader::default()
            .read_with_report(&tiny().join("rgbd"))
            .unwrap();
        let truth = crate::synth::read_truth(&tiny()).unwrap().camera;
        let drops: serde_json::Value =
            read_json(&tiny().join("ground_truth/frame_drops.json")).unwrap();
        let dropped_truth: Vec<u64> = drops["dropped_counters"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap())
            .collect();
        assert_eq!(dropped_truth, truth.dropped);
        let expected: Vec<u64> = (truth.first_counter..truth.first_counter + truth.captured)
            .filter(|c| !dropped_truth.contains(c))
            .collect();
        let counters: Vec<u64> = index.frames.iter().map(|f| f.counter).collect();
        assert_eq!(counters, expected);
        let gaps: Vec<u64> = index
            .dropped
            .iter()
            .flat_map(|g| g.first..=g.last)
            .collect();
        assert_eq!(gaps, dropped_truth);
        assert_eq!(report.dropped_frames, dropped_truth.len() as u64);
        for f in &index.frames {
            let n = (f.counter - truth.first_counter) as i64;
            assert_eq!(f.t_dev_ns, truth.first_device_ns + n * truth.period_ns);
            assert!(f.arrival_ns > 0);
            assert!(f.color.is_absolute() && f.depth.is_absolute());
        }
        assert_eq!(report.wraps, 0);
        assert_eq!(report.non_increasing_timestamps, 0);
        assert_eq!(report.images_checked, 2 * index.frames.len());
        assert_eq!((index.width, index.height), (160, 120));
        assert_eq!(index.depth_scale_m, 0.001);
        assert_eq!(report.calibration.color.model, "brown_conrady");
        // The trait path and the csv path give the same index.
        let via_trait = RgbdReader {
            check_images: false,
        }
        .read(&tiny().join("rgbd/frames.csv"))
        .unwrap();
        assert_eq!(via_trait, index);
    }

    #[test]
    fn decodes_pixels() {
        let index = RgbdReader::default().read(&tiny().join("rgbd")).unwrap();
        let f = &index.frames[index.frames.len() / 2];
        let depth = decode_depth_mm(f, index.depth_scale_m).unwrap();
        assert_eq!(depth.len(), 160 * 120);
        let valid: Vec<f32> = depth.iter().copied().filter(|v| v.is_finite()).collect();
        assert!(!valid.is_empty());
        assert!(valid.iter().all(|&v| v > 0.0 && v < 65_536.0));
        let rgb = decode_color_rgb8(f).unwrap();
        assert_eq!(rgb.dimensions(), (160, 120));
        assert!(decode_depth_mm(f, 0.0).is_err());
        // Colour is not a depth image.
        let swapped = RgbdFrame {
            depth: f.color.clone(),
            ..f.clone()
        };
        let e = decode_depth_mm(&swapped, 0.001).unwrap_err().to_string();
        assert!(e.contains("8-bit"), "{e}");
    }

    #[test]
    fn ms_parsing_is_exact() {
        assert_eq!(parse_ms_as_ns("4881568.000000"), Ok(4_881_568_000_000));
        assert_eq!(parse_ms_as_ns("1.000001"), Ok(1_000_001));
        assert_eq!(parse_ms_as_ns("12.5"), Ok(12_500_000));
        assert_eq!(parse_ms_as_ns("7"), Ok(7_000_000));
        assert_eq!(
            parse_ms_as_ns("9223372036854.775807"),
            Ok(9_223_372_036_854_775_807)
        );
        for bad in [
            "",
            ".5",
            "5.",
            "-1.0",
            "1.0000001",
            "1e3",
            "abc",
            "1.2.3",
            "9223372036855.0",
        ] {
            assert!(parse_ms_as_ns(bad).is_err(), "{bad}");
        }
    }

    /// A scratch RGB-D folder with the fixture's intrinsics and one real colour/depth pair.
    struct Scratch {
        dir: tempfile::TempDir,
    }

    const HEADER: &str = "frame_counter,hw_timestamp_ms,arrival_unix_ns,color,depth\n";

    impl Scratch {
        fn new() -> Self {
            let dir = tempfile::tempdir().unwrap();
            let src = tiny().join("rgbd");
            std::fs::copy(src.join(INTRINSICS_JSON), dir.path().join(INTRINSICS_JSON)).unwrap();
            for sub in ["color", "depth"] {
                std::fs::create_dir(dir.path().join(sub)).unwrap();
                std::fs::copy(
                    src.join(format!("{sub}/023472.png")),
                    dir.path().join(format!("{sub}/a.png")),
                )
                .unwrap();
            }
            Scratch { dir }
        }

        fn path(&self) -> &Path {
            self.dir.path()
        }

        fn frames(&self, rows: &[&str]) {
            let mut s = HEADER.to_string();
            for r in rows {
                s.push_str(r);
                s.push('\n');
            }
            std::fs::write(self.path().join(FRAMES_CSV), s).unwrap();
        }

        fn read(&self) -> Result<(RgbdIndex, RgbdReport)> {
            RgbdReader::default().read_with_report(self.path())
        }

        fn err(&self) -> String {
            self.read().unwrap_err().to_string()
        }

        fn write_png(&self, rel: &str, w: u32, h: u32, ct: png::ColorType, bd: png::BitDepth) {
            let samples = match ct {
                png::ColorType::Rgb => 3,
                png::ColorType::Rgba => 4,
                _ => 1,
            };
            let bytes = if bd == png::BitDepth::Sixteen { 2 } else { 1 };
            let data = vec![7u8; (w * h) as usize * samples * bytes];
            let file = File::create(self.path().join(rel)).unwrap();
            let mut enc = png::Encoder::new(std::io::BufWriter::new(file), w, h);
            enc.set_color(ct);
            enc.set_depth(bd);
            let mut writer = enc.write_header().unwrap();
            writer.write_image_data(&data).unwrap();
            writer.finish().unwrap();
        }
    }

    fn row(counter: u64, ms: u64, color: &str, depth: &str) -> String {
        format!("{counter},{ms}.000000,{},{color},{depth}", 1_000_000 + ms)
    }

    fn ok_row(counter: u64, ms: u64) -> String {
        row(counter, ms, "color/a.png", "depth/a.png")
    }

    #[test]
    fn scratch_baseline_reads() {
        let s = Scratch::new();
        s.frames(&[&ok_row(10, 100), &ok_row(11, 200), &ok_row(14, 300)]);
        let (index, report) = s.read().unwrap();
        assert_eq!(index.frames.len(), 3);
        assert_eq!(
            index.dropped,
            vec![CounterGap {
                first: 12,
                last: 13
            }]
        );
        assert_eq!(report.dropped_frames, 2);
    }

    #[test]
    fn missing_image_names_line_and_path() {
        let s = Scratch::new();
        s.frames(&[
            &ok_row(1, 100),
            &row(2, 200, "color/a.png", "depth/missing.png"),
        ]);
        let e = s.err();
        assert!(e.contains("frames.csv:3:"), "{e}");
        assert!(
            e.contains("depth/missing.png") && e.contains("does not exist"),
            "{e}"
        );
        // Existence is checked even without header checks.
        let e = RgbdReader {
            check_images: false,
        }
        .read(s.path())
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("frames.csv:3:") && e.contains("missing.png"),
            "{e}"
        );
    }

    #[test]
    fn eight_bit_depth_is_rejected() {
        let s = Scratch::new();
        s.write_png(
            "depth/d8.png",
            160,
            120,
            png::ColorType::Grayscale,
            png::BitDepth::Eight,
        );
        s.frames(&[&ok_row(1, 100), &row(2, 200, "color/a.png", "depth/d8.png")]);
        let e = s.err();
        assert!(e.contains("frames.csv:3:") && e.contains("d8.png"), "{e}");
        assert!(e.contains("8-bit") && e.contains("16-bit"), "{e}");
        // An RGB depth image is wrong too.
        s.write_png(
            "depth/rgb.png",
            160,
            120,
            png::ColorType::Rgb,
            png::BitDepth::Sixteen,
        );
        s.frames(&[&row(1, 100, "color/a.png", "depth/rgb.png")]);
        let e = s.err();
        assert!(e.contains("Rgb") && e.contains("rgb.png"), "{e}");
    }

    #[test]
    fn wrong_image_size_is_rejected() {
        let s = Scratch::new();
        s.write_png(
            "color/small.png",
            16,
            12,
            png::ColorType::Rgb,
            png::BitDepth::Eight,
        );
        s.frames(&[&row(1, 100, "color/small.png", "depth/a.png")]);
        let e = s.err();
        assert!(
            e.contains("frames.csv:2:") && e.contains("small.png"),
            "{e}"
        );
        assert!(e.contains("16×12") && e.contains("160×120"), "{e}");
        // Depth of the wrong size as well.
        s.write_png(
            "depth/small.png",
            16,
            12,
            png::ColorType::Grayscale,
            png::BitDepth::Sixteen,
        );
        s.frames(&[&row(1, 100, "color/a.png", "depth/small.png")]);
        assert!(s.err().contains("depth image"));
    }

    #[test]
    fn colour_formats() {
        let s = Scratch::new();
        s.write_png(
            "color/rgba.png",
            160,
            120,
            png::ColorType::Rgba,
            png::BitDepth::Eight,
        );
        s.write_png(
            "color/gray.png",
            160,
            120,
            png::ColorType::Grayscale,
            png::BitDepth::Eight,
        );
        s.write_png(
            "color/rgb16.png",
            160,
            120,
            png::ColorType::Rgb,
            png::BitDepth::Sixteen,
        );
        let jpeg = image::RgbImage::from_pixel(160, 120, image::Rgb([10, 200, 30]));
        jpeg.save_with_format(s.path().join("color/c.jpg"), image::ImageFormat::Jpeg)
            .unwrap();
        // A JPEG under a .png name is still recognised by its content.
        std::fs::copy(
            s.path().join("color/c.jpg"),
            s.path().join("color/jpeg.png"),
        )
        .unwrap();
        s.frames(&[
            &row(1, 100, "color/rgba.png", "depth/a.png"),
            &row(2, 200, "color/c.jpg", "depth/a.png"),
            &row(3, 300, "color/jpeg.png", "depth/a.png"),
        ]);
        let (index, _) = s.read().unwrap();
        let rgb = decode_color_rgb8(&index.frames[1]).unwrap();
        assert_eq!(rgb.dimensions(), (160, 120));
        assert_eq!(
            decode_color_rgb8(&index.frames[0]).unwrap().dimensions(),
            (160, 120)
        );
        for bad in ["color/gray.png", "color/rgb16.png"] {
            s.frames(&[&row(1, 100, bad, "depth/a.png")]);
            let e = s.err();
            assert!(e.contains(bad) && e.contains("8-bit RGB"), "{e}");
        }
        // Garbage and JPEG depth.
        std::fs::write(s.path().join("color/junk.png"), b"not an image").unwrap();
        s.frames(&[&row(1, 100, "color/junk.png", "depth/a.png")]);
        assert!(s.err().contains("not a PNG or JPEG"));
        std::fs::write(s.path().join("color/trunc.png"), b"\x89PNG\r\n\x1a\n\0\0").unwrap();
        s.frames(&[&row(1, 100, "color/trunc.png", "depth/a.png")]);
        assert!(s.err().contains("PNG header"), "{}", s.err());
        s.frames(&[&row(1, 100, "color/a.png", "color/c.jpg")]);
        assert!(s.err().contains("depth must be a 16-bit"));
    }

    #[test]
    fn bad_csv_lines() {
        let s = Scratch::new();
        let cases: &[(&str, &str)] = &[
            (
                "1,100.000000,5,color/a.png",
                "expected 5 comma-separated fields, found 4",
            ),
            (
                "x1,100.000000,5,color/a.png,depth/a.png",
                "frame_counter \"x1\"",
            ),
            (
                "1,100.0000001,5,color/a.png,depth/a.png",
                "more than 6 decimals",
            ),
            ("1,1.5e3,5,color/a.png,depth/a.png", "hw_timestamp_ms"),
            ("1,100.0,5.5,color/a.png,depth/a.png", "arrival_unix_ns"),
            ("1,100.0,5,/etc/passwd,depth/a.png", "absolute"),
            ("1,100.0,5,color/a.png,../depth/a.png", "'..'"),
            ("1,100.0,5,color\\a.png,depth/a.png", "'/'"),
            ("1,100.0,5,,depth/a.png", "empty"),
        ];
        for (bad, what) in cases {
            s.frames(&[&ok_row(0, 50), bad]);
            let e = s.err();
            assert!(
                e.contains("frames.csv:3:") && e.contains(what),
                "{bad}: {e}"
            );
        }
        std::fs::write(s.path().join(FRAMES_CSV), "frame_counter,color\n").unwrap();
        assert!(s.err().contains("frames.csv:1:") && s.err().contains("hw_timestamp_ms"));
        std::fs::write(s.path().join(FRAMES_CSV), "").unwrap();
        assert!(s.err().contains("empty file"));
        std::fs::write(s.path().join(FRAMES_CSV), [0xffu8, 0xfe, b'\n']).unwrap();
        assert!(s.err().contains("not UTF-8"));
        // CRLF line ends and blank lines are fine.
        let text = format!(
            "{}\r\n{}\r\n\r\n{}\r\n",
            HEADER.trim_end(),
            ok_row(1, 100),
            ok_row(2, 200)
        );
        std::fs::write(s.path().join(FRAMES_CSV), text).unwrap();
        assert_eq!(s.read().unwrap().0.frames.len(), 2);
    }

    #[test]
    fn counters_backwards_or_repeating() {
        let s = Scratch::new();
        s.frames(&[&ok_row(5, 100), &ok_row(6, 200), &ok_row(4, 300)]);
        let e = s.err();
        assert!(
            e.contains("frames.csv:4:") && e.contains("backwards from 6 (line 3) to 4"),
            "{e}"
        );
        s.frames(&[&ok_row(5, 100), &ok_row(5, 200)]);
        let e = s.err();
        assert!(e.contains("frames.csv:3:") && e.contains("repeats"), "{e}");
        // A large fall that is not near the 32-bit boundary is not a wrap.
        s.frames(&[&ok_row(4_000_000_000, 100), &ok_row(3, 200)]);
        assert!(s.err().contains("backwards"));
    }

    #[test]
    fn counter_wrap_is_unwrapped_and_reported() {
        let s = Scratch::new();
        let top = u64::from(u32::MAX);
        s.frames(&[
            &ok_row(top - 1, 100),
            &ok_row(top, 200),
            &ok_row(1, 400),
            &ok_row(2, 500),
        ]);
        let (index, report) = s.read().unwrap();
        assert_eq!(report.wraps, 1);
        let counters: Vec<u64> = index.frames.iter().map(|f| f.counter).collect();
        assert_eq!(counters, vec![top - 1, top, top + 2, top + 3]);
        assert_eq!(
            index.dropped,
            vec![CounterGap {
                first: 1 << 32,
                last: 1 << 32
            }]
        );
        assert_eq!(report.dropped_frames, 1);
    }

    #[test]
    fn bad_intrinsics() {
        let s = Scratch::new();
        s.frames(&[&ok_row(1, 100)]);
        let p = s.path().join(INTRINSICS_JSON);
        let good = std::fs::read_to_string(&p).unwrap();
        let mut v: serde_json::Value = serde_json::from_str(&good).unwrap();
        v["depth_scale"] = serde_json::json!(0.0);
        std::fs::write(&p, v.to_string()).unwrap();
        assert!(s.err().contains("depth_scale"));
        v["depth_scale"] = serde_json::json!(0.001);
        v["color"]["extra"] = serde_json::json!(1);
        std::fs::write(&p, v.to_string()).unwrap();
        assert!(s.err().contains("extra"), "{}", s.err());
        std::fs::write(&p, "{ not json").unwrap();
        assert!(s.err().contains("intrinsics.json:1:"), "{}", s.err());
        std::fs::remove_file(&p).unwrap();
        assert!(s.err().contains("intrinsics.json"));
    }
}
