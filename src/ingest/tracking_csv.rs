//! The canonical long tracking CSV, one row per (sample, tool):
//!
//! ```text
//! t_ns,frame,tool,status,q0,qx,qy,qz,tx_mm,ty_mm,tz_mm,rms
//! ```
//!
//! `t_ns` is the device time in integer ns, `frame` the device counter (may be empty),
//! `status` one of `ok`, `missing`, `disabled`, `too_few_markers`, `out_of_volume`,
//! `partially_out_of_volume`, `invalid`; the quaternion is scalar first, translations in mm,
//! `rms` in mm. Empty, non-finite or sentinel (|x| > 1e20) numbers mean "no value". Tools
//! come out in order of first appearance.
//!
//! This module also holds the streaming helpers the NDI and PLUS readers share: a
//! fixed-buffer line splitter, exact decimal → ns parsing and the per-tool stream builder
//! that validates and normalises samples.

use std::fmt::Write as _;
use std::io::{ErrorKind, Read, Write as _};
use std::path::Path;

use crate::error::{Error, IoContext, Result};
use crate::ingest::stream::{PoseStatus, PoseStream, StreamReader, TimeSource, TrackingLog};

/// The canonical CSV's header line.
pub const TRACKING_CSV_HEADER: &str = "t_ns,frame,tool,status,q0,qx,qy,qz,tx_mm,ty_mm,tz_mm,rms";

/// Number of cells in a canonical row.
const NCOLS: usize = 12;

/// Reader of the canonical long tracking CSV.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackingCsvReader {
    /// A pose row whose | |q| − 1 | exceeds this is an error.
    pub quaternion_tolerance: f64,
}

impl Default for TrackingCsvReader {
    fn default() -> Self {
        TrackingCsvReader {
            quaternion_tolerance: 1e-3,
        }
    }
}

impl StreamReader for TrackingCsvReader {
    type Output = TrackingLog;

    fn read(&self, path: &Path) -> Result<TrackingLog> {
        read_tracking_csv(path, self)
    }
}

/// Reads a canonical tracking CSV completely, streaming, validating every row.
pub fn read_tracking_csv(path: &Path, reader: &TrackingCsvReader) -> Result<TrackingLog> {
    check_tolerance(reader.quaternion_tolerance)?;
    let tol = reader.quaternion_tolerance;
    let mut builders: Vec<StreamBuilder> = Vec::new();
    let mut commas: Vec<usize> = Vec::with_capacity(NCOLS);
    let mut saw_header = false;
    let lines = for_each_line(path, DEFAULT_MAX_LINE, |line_no, line, _terminated| {
        let line = if line_no == 1 { strip_bom(line) } else { line };
        if !saw_header {
            if line != TRACKING_CSV_HEADER.as_bytes() {
                return Err(Error::at_line(
                    path,
                    line_no,
                    format!(
                        "expected the header `{TRACKING_CSV_HEADER}`, found `{}`",
                        show(line)
                    ),
                ));
            }
            saw_header = true;
            return Ok(Flow::Continue);
        }
        if line.is_empty() {
            return Ok(Flow::Continue);
        }
        commas.clear();
        commas.extend(memchr::memchr_iter(b',', line));
        if commas.len() + 1 != NCOLS {
            return Err(Error::at_line(
                path,
                line_no,
                format!("expected {NCOLS} cells, found {}", commas.len() + 1),
            ));
        }
        let cell = |k: usize| -> &[u8] {
            let start = if k == 0 { 0 } else { commas[k - 1] + 1 };
            let end = commas.get(k).copied().unwrap_or(line.len());
            line.get(start..end).unwrap_or_default()
        };
        let err = |msg: String| Error::at_line(path, line_no, msg);
        let t_ns = parse_i64(cell(0))
            .ok_or_else(|| err(format!("t_ns `{}` is not an integer", show(cell(0)))))?;
        let frame =
            match cell(1) {
                b"" => None,
                c => Some(parse_u64(c).ok_or_else(|| {
                    err(format!("frame `{}` is not an unsigned integer", show(c)))
                })?),
            };
        let tool = std::str::from_utf8(cell(2))
            .map_err(|_| err("tool name is not UTF-8".into()))?
            .trim();
        if tool.is_empty() {
            return Err(err("empty tool name".into()));
        }
        let status = status_from_snake(cell(3)).ok_or_else(|| {
            err(format!(
                "unknown status `{}` (expected ok, missing, disabled, too_few_markers, \
                 out_of_volume, partially_out_of_volume or invalid)",
                show(cell(3))
            ))
        })?;
        let mut v = [0.0f64; 8];
        const NAMES: [&str; 8] = ["q0", "qx", "qy", "qz", "tx_mm", "ty_mm", "tz_mm", "rms"];
        for (i, slot) in v.iter_mut().enumerate() {
            let c = cell(4 + i);
            *slot = parse_value(c).ok_or_else(|| {
                err(format!(
                    "tool {tool}: {} `{}` is not a number",
                    NAMES[i],
                    show(c)
                ))
            })?;
        }
        let idx = match builders.iter().position(|b| b.stream.name == tool) {
            Some(i) => i,
            None => {
                builders.push(StreamBuilder::new(tool));
                builders.len() - 1
            }
        };
        let Some(builder) = builders.get_mut(idx) else {
            return Err(err("internal: tool index".into()));
        };
        builder.push(
            path,
            line_no,
            Sample {
                t_ns,
                counter: frame,
                status,
                q: [v[0], v[1], v[2], v[3]],
                t: [v[4], v[5], v[6]],
                rms: v[7] as f32,
            },
            tol,
        )?;
        Ok(Flow::Continue)
    })?;
    if !saw_header {
        return Err(Error::at_line(
            path,
            1,
            format!("empty file: expected the header `{TRACKING_CSV_HEADER}`"),
        ));
    }
    if builders.is_empty() {
        return Err(Error::at_line(
            path,
            lines + 1,
            "no data rows after the header",
        ));
    }
    Ok(TrackingLog {
        source: path.to_path_buf(),
        time_source: TimeSource::Column,
        tools: builders.into_iter().map(|b| b.stream).collect(),
    })
}

/// Writes `log` as a canonical tracking CSV (LF line ends), rows ordered by time and, at
/// equal times, by tool order. Numbers use the shortest text that reads back exactly; a
/// missing value is an empty cell.
pub fn write_tracking_csv(log: &TrackingLog, path: &Path) -> Result<()> {
    if let Some(t) = log
        .tools
        .iter()
        .find(|t| t.name.is_empty() || t.name.contains([',', '\n', '\r']))
    {
        return Err(Error::invalid(
            path,
            format!("tool name `{}` cannot be written to a CSV cell", t.name),
        ));
    }
    let file = std::fs::File::create(path).at(path)?;
    let mut out = std::io::BufWriter::with_capacity(1 << 20, file);
    let mut line = String::with_capacity(256);
    line.push_str(TRACKING_CSV_HEADER);
    line.push('\n');
    // k-way merge by time over the tools (each stream is increasing in time).
    let mut next = vec![0usize; log.tools.len()];
    loop {
        let mut best: Option<(i64, usize)> = None;
        for (ti, tool) in log.tools.iter().enumerate() {
            if let Some(&t) = next.get(ti).and_then(|&k| tool.t_dev_ns.get(k))
                && best.is_none_or(|(bt, _)| t < bt)
            {
                best = Some((t, ti));
            }
        }
        let Some((t, ti)) = best else { break };
        let (Some(tool), Some(k)) = (log.tools.get(ti), next.get(ti).copied()) else {
            break;
        };
        if let Some(n) = next.get_mut(ti) {
            *n += 1;
        }
        let _ = write!(line, "{t},");
        if let Some(c) = tool.counter.get(k) {
            let _ = write!(line, "{c}");
        }
        let status = tool.status.get(k).copied().unwrap_or(PoseStatus::Invalid);
        let _ = write!(line, ",{},{}", tool.name, status_snake(status));
        let q = tool.rotation_wxyz.get(k).copied().unwrap_or([f64::NAN; 4]);
        let tr = tool.translation_mm.get(k).copied().unwrap_or([f64::NAN; 3]);
        let rms = tool.rms_mm.get(k).copied().unwrap_or(f32::NAN);
        for x in q.iter().chain(tr.iter()) {
            line.push(',');
            if x.is_finite() {
                let _ = write!(line, "{x}");
            }
        }
        line.push(',');
        if rms.is_finite() {
            let _ = write!(line, "{rms}");
        }
        line.push('\n');
        if line.len() > 1 << 16 {
            out.write_all(line.as_bytes()).at(path)?;
            line.clear();
        }
    }
    out.write_all(line.as_bytes()).at(path)?;
    out.flush().at(path)?;
    Ok(())
}

/// Snake-case name of a status, as the canonical CSV writes it.
pub fn status_snake(s: PoseStatus) -> &'static str {
    match s {
        PoseStatus::Ok => "ok",
        PoseStatus::Missing => "missing",
        PoseStatus::Disabled => "disabled",
        PoseStatus::TooFewMarkers => "too_few_markers",
        PoseStatus::OutOfVolume => "out_of_volume",
        PoseStatus::PartiallyOutOfVolume => "partially_out_of_volume",
        PoseStatus::Invalid => "invalid",
    }
}

fn status_from_snake(s: &[u8]) -> Option<PoseStatus> {
    Some(match s {
        b"ok" => PoseStatus::Ok,
        b"missing" => PoseStatus::Missing,
        b"disabled" => PoseStatus::Disabled,
        b"too_few_markers" => PoseStatus::TooFewMarkers,
        b"out_of_volume" => PoseStatus::OutOfVolume,
        b"partially_out_of_volume" => PoseStatus::PartiallyOutOfVolume,
        b"invalid" => PoseStatus::Invalid,
        _ => return None,
    })
}

// ---------------------------------------------------------------------------------------
// Shared streaming helpers (NDI, canonical CSV, PLUS).
// ---------------------------------------------------------------------------------------

/// Size of the reused read buffer.
pub(crate) const READ_BUF: usize = 1 << 20;

/// Longest line accepted before giving up (a binary file or a missing newline).
pub(crate) const DEFAULT_MAX_LINE: usize = 64 << 20;

/// Pose values beyond this magnitude are NDI's "no value" sentinel (`-3.697314E28`).
pub(crate) const SENTINEL_ABS: f64 = 1e20;

/// What the line callback wants next.
pub(crate) enum Flow {
    /// Keep reading.
    Continue,
    /// Stop reading (the rest of the file is not text, or not needed).
    Stop,
}

/// Calls `f(line_no, line, terminated)` for each line of `path`, reading through one reused
/// buffer. `line_no` is 1-based; the line excludes `\n` and a trailing `\r`; `terminated`
/// is false only for a last line without a newline. Returns the number of lines seen.
pub(crate) fn for_each_line<F>(path: &Path, max_line: usize, mut f: F) -> Result<u64>
where
    F: FnMut(u64, &[u8], bool) -> Result<Flow>,
{
    let mut file = std::fs::File::open(path).at(path)?;
    let mut buf = vec![0u8; READ_BUF.min(max_line.max(1))];
    let (mut start, mut end) = (0usize, 0usize);
    let mut line_no = 0u64;
    loop {
        while let Some(i) = buf
            .get(start..end)
            .and_then(|pending| memchr::memchr(b'\n', pending))
        {
            let line = buf.get(start..start + i).unwrap_or_default();
            let line = line.strip_suffix(b"\r").unwrap_or(line);
            line_no += 1;
            start += i + 1;
            if let Flow::Stop = f(line_no, line, true)? {
                return Ok(line_no);
            }
        }
        if start > 0 {
            buf.copy_within(start..end, 0);
            end -= start;
            start = 0;
        }
        if end == buf.len() {
            if buf.len() >= max_line {
                return Err(Error::at_line(
                    path,
                    line_no + 1,
                    format!("line longer than {max_line} bytes (not a text file?)"),
                ));
            }
            let new_len = buf.len().saturating_mul(2).min(max_line);
            buf.resize(new_len, 0);
        }
        let n = loop {
            match file.read(buf.get_mut(end..).unwrap_or_default()) {
                Ok(n) => break n,
                Err(e) if e.kind() == ErrorKind::Interrupted => continue,
                Err(e) => return Err(Error::io(path, e)),
            }
        };
        if n == 0 {
            if end > 0 {
                line_no += 1;
                let line = buf.get(..end).unwrap_or_default();
                let line = line.strip_suffix(b"\r").unwrap_or(line);
                f(line_no, line, false)?;
            }
            return Ok(line_no);
        }
        end += n;
    }
}

/// Drops a UTF-8 byte-order mark.
pub(crate) fn strip_bom(line: &[u8]) -> &[u8] {
    line.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(line)
}

/// A cell for an error message: lossy UTF-8, cut to 60 characters.
pub(crate) fn show(cell: &[u8]) -> String {
    let s = String::from_utf8_lossy(cell);
    if s.chars().count() > 60 {
        let mut t: String = s.chars().take(60).collect();
        t.push('…');
        t
    } else {
        s.into_owned()
    }
}

/// Rejects unusable tolerances before reading.
pub(crate) fn check_tolerance(tol: f64) -> Result<()> {
    if tol.is_finite() && tol > 0.0 {
        Ok(())
    } else {
        Err(Error::Config(format!(
            "quaternion/rotation tolerance must be a positive number, got {tol}"
        )))
    }
}

/// An unsigned decimal integer (digits only).
pub(crate) fn parse_u64(s: &[u8]) -> Option<u64> {
    if s.is_empty() {
        return None;
    }
    let mut v: u64 = 0;
    for &c in s {
        let d = c.wrapping_sub(b'0');
        if d > 9 {
            return None;
        }
        v = v.checked_mul(10)?.checked_add(u64::from(d))?;
    }
    Some(v)
}

/// A signed decimal integer.
pub(crate) fn parse_i64(s: &[u8]) -> Option<i64> {
    match s.split_first() {
        Some((b'-', rest)) => {
            let v = parse_u64(rest)?;
            if v == 1u64 << 63 {
                Some(i64::MIN)
            } else {
                i64::try_from(v).ok().map(|v| -v)
            }
        }
        Some((b'+', rest)) => i64::try_from(parse_u64(rest)?).ok(),
        _ => i64::try_from(parse_u64(s)?).ok(),
    }
}

/// Decimal seconds text (`1772441225.780585231`, `-0.5`, `1.4e3`) → integer ns, exactly,
/// rounding half away from zero beyond the ninth decimal. Never goes through `f64`.
pub(crate) fn parse_decimal_ns(s: &[u8]) -> Option<i64> {
    // Fast path: `digits[.d{0,9}]` (the NDI `Time [sec]` shape).
    if let Some((v, n)) = lead_ns(s)
        && n == s.len()
    {
        return Some(v);
    }
    let (neg, s) = match s.split_first() {
        Some((b'-', rest)) => (true, rest),
        Some((b'+', rest)) => (false, rest),
        _ => (false, s),
    };
    let mut mant: i128 = 0;
    let mut sig = 0u32; // significant digits accumulated
    let mut digits = 0u32;
    let mut frac: i32 = 0;
    let mut seen_dot = false;
    let mut i = 0usize;
    while let Some(&c) = s.get(i) {
        match c {
            b'0'..=b'9' => {
                digits += 1;
                if sig < 36 {
                    mant = mant * 10 + i128::from(c - b'0');
                    if mant != 0 {
                        sig += 1;
                    }
                    if seen_dot {
                        frac += 1;
                    }
                } else if !seen_dot {
                    return None; // integer part too large for any i64 ns
                }
            }
            b'.' if !seen_dot => seen_dot = true,
            b'e' | b'E' => break,
            _ => return None,
        }
        i += 1;
    }
    if digits == 0 {
        return None;
    }
    let mut exp: i32 = 0;
    if i < s.len() {
        let e = s.get(i + 1..)?;
        let (eneg, e) = match e.split_first() {
            Some((b'-', rest)) => (true, rest),
            Some((b'+', rest)) => (false, rest),
            _ => (false, e),
        };
        let ev = parse_u64(e)?;
        if ev > 400 {
            return if eneg || mant == 0 { Some(0) } else { None };
        }
        exp = if eneg { -(ev as i32) } else { ev as i32 };
    }
    let scale = exp - frac + 9;
    let v: i128 = if scale >= 0 {
        if mant == 0 {
            0
        } else {
            mant.checked_mul(10i128.checked_pow(scale as u32)?)?
        }
    } else {
        let d = (-scale) as u32;
        if d > 38 {
            0
        } else {
            let div = 10i128.pow(d);
            let (q, r) = (mant / div, mant % div);
            if r * 2 >= div { q + 1 } else { q }
        }
    };
    i64::try_from(if neg { -v } else { v }).ok()
}

/// A pose number: empty → NaN, non-finite or |x| > 1e20 → NaN, garbage → `None`.
#[inline]
pub(crate) fn parse_value(s: &[u8]) -> Option<f64> {
    if s.is_empty() {
        return Some(f64::NAN);
    }
    let x = parse_f64(s)?;
    Some(if x.is_finite() && x.abs() <= SENTINEL_ABS {
        x
    } else {
        f64::NAN
    })
}

/// Exact powers of ten representable in `f64`.
const POW10: [f64; 16] = [
    1e0, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8, 1e9, 1e10, 1e11, 1e12, 1e13, 1e14, 1e15,
];

/// A decimal number. Plain `[-+]digits[.digits]` with at most 15 digits takes Clinger's
/// fast path ([`lead_f64`]); anything else goes to `fast_float2`.
#[inline]
pub(crate) fn parse_f64(s: &[u8]) -> Option<f64> {
    match lead_f64(s) {
        Some((v, n)) if n == s.len() => Some(v),
        _ => fast_float2::parse(s).ok(),
    }
}

/// Whether a cell that starts at `rest[..len]` ends there (at a `,` or the line end).
#[inline]
fn ends_cell(rest: &[u8], len: usize) -> bool {
    matches!(rest.get(len), None | Some(b','))
}

/// Fast path for a plain decimal `[-+]digits[.digits]` (≤ 15 digits) at the start of
/// `rest`, ended by `,` or the end: `(value, length)`. The value is an exact integer divided
/// by an exact power of ten, hence correctly rounded, the same as a full parser's. `None`
/// for any other shape (the caller falls back to the full parser).
#[inline]
pub(crate) fn lead_f64(rest: &[u8]) -> Option<(f64, usize)> {
    let (neg, mut i) = match rest.first() {
        Some(b'-') => (true, 1),
        Some(b'+') => (false, 1),
        _ => (false, 0),
    };
    let mut mant: u64 = 0;
    let mut ndig = 0usize;
    let mut frac = 0usize;
    let mut dot = false;
    while let Some(&c) = rest.get(i) {
        let d = c.wrapping_sub(b'0');
        if d < 10 {
            if ndig == 15 {
                return None;
            }
            mant = mant * 10 + u64::from(d);
            ndig += 1;
            frac += usize::from(dot);
        } else if c == b'.' && !dot {
            dot = true;
        } else {
            break;
        }
        i += 1;
    }
    if ndig == 0 || !ends_cell(rest, i) {
        return None;
    }
    let v = mant as f64 / *POW10.get(frac)?;
    Some((if neg { -v } else { v }, i))
}

/// Length of a plain decimal `[-+]digits[.digits]` at the start of `rest`, ended by `,` or
/// the end, without converting it (for cells that are validated but not stored); `None`
/// for any other shape.
#[inline]
pub(crate) fn lead_number_len(rest: &[u8]) -> Option<usize> {
    let mut i = usize::from(matches!(rest.first(), Some(b'-' | b'+')));
    let start = i;
    while rest.get(i).is_some_and(u8::is_ascii_digit) {
        i += 1;
    }
    let mut digits = i - start;
    if rest.get(i) == Some(&b'.') {
        i += 1;
        let f0 = i;
        while rest.get(i).is_some_and(u8::is_ascii_digit) {
            i += 1;
        }
        digits += i - f0;
    }
    (digits > 0 && ends_cell(rest, i)).then_some(i)
}

/// An unsigned integer at the start of `rest`, ended by `,` or the end.
#[inline]
pub(crate) fn lead_u64(rest: &[u8]) -> Option<(u64, usize)> {
    let n = rest.iter().take_while(|c| c.is_ascii_digit()).count();
    if n == 0 || !ends_cell(rest, n) {
        return None;
    }
    Some((parse_u64(rest.get(..n)?)?, n))
}

/// `digits[.d{0,9}]` (≤ 10 integer digits) at the start of `rest`, ended by `,` or the
/// end, as ns: `(ns, length)`; `None` for any other shape.
#[inline]
pub(crate) fn lead_ns(rest: &[u8]) -> Option<(i64, usize)> {
    let ni = rest.iter().take_while(|c| c.is_ascii_digit()).count();
    if ni == 0 || ni > 10 {
        return None;
    }
    let int = parse_u64(rest.get(..ni)?)?;
    let (frac, nf, len) = if rest.get(ni) == Some(&b'.') {
        let tail = rest.get(ni + 1..)?;
        let nf = tail.iter().take_while(|c| c.is_ascii_digit()).count();
        if nf > 9 {
            return None;
        }
        let f = if nf == 0 {
            0
        } else {
            parse_u64(tail.get(..nf)?)?
        };
        (f, nf, ni + 1 + nf)
    } else {
        (0, 0, ni)
    };
    if !ends_cell(rest, len) {
        return None;
    }
    let mut f = frac;
    for _ in nf..9 {
        f *= 10;
    }
    Some((i64::try_from(int * 1_000_000_000 + f).ok()?, len))
}

/// Whether `s` is a number [`parse_value`] accepts (empty included), without converting it:
/// plain decimals are checked by a byte scan, other shapes by `fast_float2`.
#[inline]
pub(crate) fn is_value(s: &[u8]) -> bool {
    let body = match s.split_first() {
        Some((b'-' | b'+', rest)) => rest,
        None => return true,
        _ => s,
    };
    let mut digits = false;
    let mut dot = false;
    for &c in body {
        if c.is_ascii_digit() {
            digits = true;
        } else if c == b'.' && !dot {
            dot = true;
        } else {
            return fast_float2::parse::<f64, _>(s).is_ok();
        }
    }
    digits
}

/// One sample before validation.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Sample {
    /// Device time, ns.
    pub t_ns: i64,
    /// Device counter, if the source has one.
    pub counter: Option<u64>,
    /// Status.
    pub status: PoseStatus,
    /// Quaternion `[w, x, y, z]` as read (NaN: no value).
    pub q: [f64; 4],
    /// Translation, mm (NaN: no value).
    pub t: [f64; 3],
    /// Fit residual, mm (NaN: not reported).
    pub rms: f32,
}

/// Accumulates one tool's stream, validating order and poses, with quaternions in the one
/// sign convention (`stream::canonical_wxyz`).
pub(crate) struct StreamBuilder {
    /// The stream so far.
    pub stream: PoseStream,
    last_counter: Option<u64>,
    last_t: Option<i64>,
}

impl StreamBuilder {
    /// An empty stream for `name`.
    pub fn new(name: &str) -> Self {
        StreamBuilder {
            stream: PoseStream::new(name),
            last_counter: None,
            last_t: None,
        }
    }

    /// Reserves room for `n` more samples.
    pub fn reserve(&mut self, n: usize) {
        let s = &mut self.stream;
        s.t_dev_ns.reserve(n);
        s.counter.reserve(n);
        s.status.reserve(n);
        s.rotation_wxyz.reserve(n);
        s.translation_mm.reserve(n);
        s.rms_mm.reserve(n);
    }

    /// Validates and appends one sample read at `line` of `path`.
    pub fn push(&mut self, path: &Path, line: u64, s: Sample, tol: f64) -> Result<()> {
        let name = &self.stream.name;
        if let Some(prev) = self.last_counter
            && let Some(c) = s.counter
            && c <= prev
        {
            let what = if c == prev {
                "is repeated"
            } else {
                "goes backwards"
            };
            return Err(Error::at_line(
                path,
                line,
                format!("tool {name}: frame counter {c} {what} (previous frame {prev})"),
            ));
        }
        if !self.stream.is_empty() && s.counter.is_some() == self.stream.counter.is_empty() {
            return Err(Error::at_line(
                path,
                line,
                format!("tool {name}: frame counter present in some rows and empty in others"),
            ));
        }
        if let Some(prev) = self.last_t
            && s.t_ns <= prev
        {
            let what = if s.t_ns == prev {
                "is repeated"
            } else {
                "goes backwards"
            };
            return Err(Error::at_line(
                path,
                line,
                format!(
                    "tool {name}: time {} ns {what} (previous {prev} ns)",
                    s.t_ns
                ),
            ));
        }
        let (q, t) = if s.status.has_pose() {
            if s.q.iter().chain(s.t.iter()).any(|x| !x.is_finite()) {
                return Err(Error::at_line(
                    path,
                    line,
                    format!(
                        "tool {name}: status {} but the pose has a missing or sentinel value \
                         (q = {:?}, t = {:?})",
                        status_snake(s.status),
                        s.q,
                        s.t
                    ),
                ));
            }
            let n = s.q.iter().map(|x| x * x).sum::<f64>().sqrt();
            if (n - 1.0).abs() > tol || n == 0.0 {
                return Err(Error::at_line(
                    path,
                    line,
                    format!(
                        "tool {name}: quaternion {:?} has norm {n:.6}, not 1 (tolerance {tol})",
                        s.q
                    ),
                ));
            }
            (
                crate::ingest::stream::canonical_wxyz(s.q.map(|x| x / n)),
                s.t,
            )
        } else {
            ([f64::NAN; 4], [f64::NAN; 3])
        };
        let st = &mut self.stream;
        st.t_dev_ns.push(s.t_ns);
        if let Some(c) = s.counter {
            st.counter.push(c);
            self.last_counter = Some(c);
        }
        st.status.push(s.status);
        st.rotation_wxyz.push(q);
        st.translation_mm.push(t);
        st.rms_mm.push(s.rms);
        self.last_t = Some(s.t_ns);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(content: &str) -> (tempfile::TempDir, std::path::PathBuf) {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("tracking.csv");
        std::fs::write(&p, content).expect("write");
        (dir, p)
    }

    fn read_err(content: &str) -> String {
        let (_d, p) = tmp(content);
        let e = read_tracking_csv(&p, &TrackingCsvReader::default())
            .expect_err("should fail")
            .to_string();
        assert!(e.contains("tracking.csv"), "{e}");
        e
    }

    #[test]
    fn decimal_ns_is_exact() {
        assert_eq!(
            parse_decimal_ns(b"1772441225.780585231"),
            Some(1_772_441_225_780_585_231)
        );
        assert_eq!(parse_decimal_ns(b"14.3"), Some(14_300_000_000));
        assert_eq!(parse_decimal_ns(b"-0.5"), Some(-500_000_000));
        assert_eq!(parse_decimal_ns(b"1.5e3"), Some(1_500_000_000_000));
        assert_eq!(parse_decimal_ns(b"12e-9"), Some(12));
        assert_eq!(parse_decimal_ns(b"0.0000000015"), Some(2));
        assert_eq!(parse_decimal_ns(b"7"), Some(7_000_000_000));
        assert_eq!(parse_decimal_ns(b"7."), Some(7_000_000_000));
        assert_eq!(parse_decimal_ns(b".25"), Some(250_000_000));
        for bad in [
            &b""[..],
            b"-",
            b".",
            b"1.2.3",
            b"abc",
            b"1e",
            b"1e+",
            b"99999999999",
        ] {
            assert_eq!(parse_decimal_ns(bad), None, "{}", show(bad));
        }
    }

    #[test]
    fn fast_float_path_matches_full_parser() {
        for t in [
            "0",
            "-0",
            "1",
            "-1846.799",
            "0.998943",
            "114.09",
            "0.1",
            "0.3",
            "123456789012345",
            "1234567890123456",
            "1.234567890123456",
            "-3.697314E28",
            "1e5",
            ".5",
            "5.",
            "+2.5",
            "0.000000000000001",
            "9007199254740993",
        ] {
            let want: f64 = fast_float2::parse(t).expect(t);
            assert_eq!(
                parse_f64(t.as_bytes()).map(f64::to_bits),
                Some(want.to_bits()),
                "{t}"
            );
        }
        for bad in ["", "-", ".", "1.2.3", "1-2", "abc", "1,5"] {
            assert_eq!(parse_f64(bad.as_bytes()), None, "{bad}");
            assert_eq!(is_value(bad.as_bytes()), bad.is_empty(), "{bad}");
        }
        for good in ["1", "-1846.69", "-3.697314E28", "NaN", ".5", "+3"] {
            assert!(is_value(good.as_bytes()), "{good}");
        }
    }

    #[test]
    fn lead_parsers_stop_at_the_cell_end() {
        assert_eq!(lead_f64(b"-12.5,7"), Some((-12.5, 5)));
        assert_eq!(lead_f64(b"3"), Some((3.0, 1)));
        assert_eq!(lead_f64(b"-3.697314E28,1"), None);
        assert_eq!(lead_f64(b",1"), None);
        assert_eq!(lead_f64(b"1.2.3,"), None);
        assert_eq!(lead_number_len(b"-1846.69,OK"), Some(8));
        assert_eq!(lead_number_len(b"7"), Some(1));
        assert_eq!(lead_number_len(b".5,"), Some(2));
        assert_eq!(lead_number_len(b"-,"), None);
        assert_eq!(lead_number_len(b"1.2.3"), None);
        assert_eq!(lead_number_len(b"-3.697314E28"), None);
        assert_eq!(lead_u64(b"580921,x"), Some((580921, 6)));
        assert_eq!(lead_u64(b"58a,"), None);
        assert_eq!(lead_u64(b"99999999999999999999,"), None);
        assert_eq!(
            lead_ns(b"1772441225.780585231,1"),
            Some((1_772_441_225_780_585_231, 20))
        );
        assert_eq!(lead_ns(b"12.5"), Some((12_500_000_000, 4)));
        assert_eq!(lead_ns(b"12."), Some((12_000_000_000, 3)));
        assert_eq!(lead_ns(b"1.0000000001"), None);
        assert_eq!(lead_ns(b"1e3"), None);
        assert_eq!(lead_ns(b"-1.5"), None);
    }

    fn sample_log() -> TrackingLog {
        let mut a = PoseStream::new("Femur");
        a.t_dev_ns = vec![100, 200, 300];
        a.counter = vec![1, 2, 3];
        a.status = vec![PoseStatus::Ok, PoseStatus::Missing, PoseStatus::Ok];
        a.rotation_wxyz = vec![[1.0, 0.0, 0.0, 0.0], [f64::NAN; 4], [0.5, 0.5, 0.5, 0.5]];
        a.translation_mm = vec![[1.5, -2.25, 1e3], [f64::NAN; 3], [0.1, 0.2, 0.3]];
        a.rms_mm = vec![0.125, f32::NAN, 0.1];
        let mut b = PoseStream::new("Tibia");
        b.t_dev_ns = vec![150, 300];
        b.status = vec![PoseStatus::PartiallyOutOfVolume, PoseStatus::Invalid];
        b.rotation_wxyz = vec![[0.0, 0.0, 1.0, 0.0], [f64::NAN; 4]];
        b.translation_mm = vec![[-7.0, 8.0, 9.0], [f64::NAN; 3]];
        b.rms_mm = vec![f32::NAN, f32::NAN];
        TrackingLog {
            source: "x".into(),
            time_source: TimeSource::Column,
            tools: vec![a, b],
        }
    }

    fn same(a: &PoseStream, b: &PoseStream) {
        assert_eq!(a.name, b.name);
        assert_eq!(a.t_dev_ns, b.t_dev_ns);
        assert_eq!(a.counter, b.counter);
        assert_eq!(a.status, b.status);
        let bits = |v: &[[f64; 4]]| v.iter().map(|q| q.map(f64::to_bits)).collect::<Vec<_>>();
        let bits3 = |v: &[[f64; 3]]| v.iter().map(|q| q.map(f64::to_bits)).collect::<Vec<_>>();
        assert_eq!(bits(&a.rotation_wxyz), bits(&b.rotation_wxyz));
        assert_eq!(bits3(&a.translation_mm), bits3(&b.translation_mm));
        let r = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(r(&a.rms_mm), r(&b.rms_mm));
    }

    #[test]
    fn round_trip() {
        let log = sample_log();
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("t.csv");
        write_tracking_csv(&log, &p).expect("write");
        let text = std::fs::read_to_string(&p).expect("read");
        let mut lines = text.lines();
        assert_eq!(lines.next(), Some(TRACKING_CSV_HEADER));
        assert_eq!(
            lines.next(),
            Some("100,1,Femur,ok,1,0,0,0,1.5,-2.25,1000,0.125")
        );
        assert_eq!(
            lines.next(),
            Some("150,,Tibia,partially_out_of_volume,0,0,1,0,-7,8,9,")
        );
        let back = read_tracking_csv(&p, &TrackingCsvReader::default()).expect("read back");
        assert_eq!(back.time_source, TimeSource::Column);
        assert_eq!(back.tools.len(), 2);
        for (a, b) in log.tools.iter().zip(back.tools.iter()) {
            same(a, b);
        }
        assert_eq!(back.source, p);
    }

    #[test]
    fn crlf_no_trailing_newline_and_sign_flip() {
        let (_d, p) = tmp(&format!(
            "{TRACKING_CSV_HEADER}\r\n\
             1,,A,ok,0.6,0.8,0,0,1,2,3,\r\n\
             2,,A,ok,-0.6,-0.8,0,0,1,2,3,\r\n\
             3,,A,missing,,,,,,,,"
        ));
        let log = read_tracking_csv(&p, &TrackingCsvReader::default()).expect("read");
        let a = log.tool("A").expect("tool A");
        assert_eq!(a.len(), 3);
        assert!(a.counter.is_empty());
        let q = a.rotation_wxyz[1];
        let want = [0.6, 0.8, 0.0, 0.0];
        assert!(
            q.iter().zip(want).all(|(x, y)| (x - y).abs() < 1e-15),
            "{q:?}"
        );
        assert!(a.rotation_wxyz[2][0].is_nan());
    }

    #[test]
    fn bad_inputs() {
        let h = TRACKING_CSV_HEADER;
        let e = read_err("");
        assert!(e.contains(":1:") && e.contains("empty file"), "{e}");
        let e = read_err(&format!("{h}\n"));
        assert!(e.contains(":2:") && e.contains("no data rows"), "{e}");
        let e = read_err("t_ns,frame,tool\n");
        assert!(
            e.contains(":1:") && e.contains("expected the header"),
            "{e}"
        );
        let e = read_err(&format!("{h}\n1,1,A,ok,1,0,0,0,1,2,3,0.1\n2,2,A,ok,1,0,0"));
        assert!(
            e.contains(":3:") && e.contains("expected 12 cells, found 7"),
            "{e}"
        );
        let e = read_err(&format!("{h}\n1,1,A,lost,1,0,0,0,1,2,3,0.1\n"));
        assert!(
            e.contains(":2:") && e.contains("unknown status `lost`"),
            "{e}"
        );
        let e = read_err(&format!("{h}\n1,1,A,ok,1,0,0,0,,2,3,0.1\n"));
        assert!(
            e.contains(":2:") && e.contains("tool A") && e.contains("missing"),
            "{e}"
        );
        let e = read_err(&format!("{h}\n1,1,A,ok,1.1,0,0,0,1,2,3,0.1\n"));
        assert!(e.contains(":2:") && e.contains("norm 1.1"), "{e}");
        let e = read_err(&format!(
            "{h}\n5,1,A,ok,1,0,0,0,1,2,3,0.1\n5,2,A,ok,1,0,0,0,1,2,3,0.1\n"
        ));
        assert!(
            e.contains(":3:") && e.contains("time 5 ns is repeated"),
            "{e}"
        );
        let e = read_err(&format!(
            "{h}\n5,3,A,ok,1,0,0,0,1,2,3,0.1\n6,2,A,ok,1,0,0,0,1,2,3,0.1\n"
        ));
        assert!(
            e.contains(":3:") && e.contains("frame counter 2 goes backwards"),
            "{e}"
        );
        let e = read_err(&format!("{h}\nx,3,A,ok,1,0,0,0,1,2,3,0.1\n"));
        assert!(e.contains(":2:") && e.contains("t_ns `x`"), "{e}");
    }

    #[test]
    fn long_lines_cross_buffer_boundaries() {
        // Lines straddle the 1 MiB buffer: many rows, each parsed once and only once.
        let mut s = String::from(TRACKING_CSV_HEADER);
        s.push('\n');
        let n = 40_000;
        for i in 0..n {
            let _ = writeln!(
                s,
                "{},{i},ToolWithAVeryLongNameToMakeRowsLonger_{},ok,1,0,0,0,1,2,3,0.1",
                i * 10,
                "x".repeat(5)
            );
        }
        let (_d, p) = tmp(&s);
        let log = read_tracking_csv(&p, &TrackingCsvReader::default()).expect("read");
        assert_eq!(log.tools[0].len(), n);
        assert_eq!(log.tools[0].counter.last().copied(), Some(n as u64 - 1));
    }
}
