//! Reader of the NDI Track CSV export (docs/case-format.md §6): one header line, then one
//! row per tracker frame with the tools side by side, each block introduced by a
//! `Port 0xNN: <name>  s/n:<serial>` cell.
//!
//! The file is read streaming through one reused 1 MiB buffer; cells are parsed from bytes
//! (no per-cell allocation). Every row is validated: column count, the Port cell of each
//! block, tool and marker states, numbers, pose validity in OK rows, quaternion norm and
//! strictly increasing frame counter and time per tool. `Time [sec]` is parsed exactly into
//! `i64` ns; exports without it get `frame × 1e9 / frame_rate_hz`.

use std::path::Path;

use crate::error::{Error, Result};
use crate::ingest::stream::{PoseStatus, StreamReader, TimeSource, TrackingLog};
use crate::ingest::tracking_csv::{
    DEFAULT_MAX_LINE, Flow, Sample, StreamBuilder, check_tolerance, for_each_line, is_value,
    lead_f64, lead_ns, lead_number_len, lead_u64, parse_decimal_ns, parse_value, show, strip_bom,
};

/// Reader of NDI Track CSV exports.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NdiCsvReader {
    /// Nominal frame-counter rate, Hz (60 for Polaris); used for exports without
    /// `Time [sec]`.
    pub frame_rate_hz: f64,
    /// In a row with a pose, | |q| − 1 | beyond this is an error.
    pub quaternion_tolerance: f64,
}

impl Default for NdiCsvReader {
    fn default() -> Self {
        NdiCsvReader {
            frame_rate_hz: 60.0,
            quaternion_tolerance: 1e-3,
        }
    }
}

impl StreamReader for NdiCsvReader {
    type Output = TrackingLog;

    fn read(&self, path: &Path) -> Result<TrackingLog> {
        read_ndi_csv(path, self)
    }
}

/// What a column holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    /// First cell of a row: number of tools.
    Count,
    /// The tool's `Port …` cell.
    Port,
    /// Frame counter.
    Frame,
    /// `Time [sec]`.
    Time,
    /// `State` of the tool.
    State,
    /// Q0, Qx, Qy, Qz, Tx, Ty, Tz, Error (index 0..8).
    Pose(u8),
    /// Number of markers.
    Markers,
    /// A marker's state.
    MarkerState,
    /// A marker coordinate.
    MarkerCoord,
    /// A column we do not interpret (`Face`, unknown names).
    Skip,
}

const POSE_NAMES: [&str; 8] = ["Q0", "Qx", "Qy", "Qz", "Tx", "Ty", "Tz", "Error"];

/// One column of the layout.
#[derive(Debug, Clone, Copy)]
struct Col {
    kind: Kind,
    tool: usize,
}

/// One tool block as the header describes it.
#[derive(Debug, Clone)]
struct Block {
    port_cell: Vec<u8>,
    marker_groups: usize,
}

/// The per-row values of one tool, overwritten row after row.
#[derive(Debug, Clone, Copy)]
struct RowTool {
    frame: u64,
    time: i64,
    status: PoseStatus,
    pose: [f64; 8],
}

/// The parsed header.
struct Layout {
    cols: Vec<Col>,
    blocks: Vec<Block>,
    has_time: bool,
}

/// Reads an NDI Track CSV export completely, streaming, validating every row.
pub fn read_ndi_csv(path: &Path, reader: &NdiCsvReader) -> Result<TrackingLog> {
    check_tolerance(reader.quaternion_tolerance)?;
    let rate = reader.frame_rate_hz;
    if !(rate.is_finite() && rate > 0.0) {
        return Err(Error::Config(format!(
            "NDI frame rate must be a positive number of Hz, got {rate}"
        )));
    }
    let tol = reader.quaternion_tolerance;
    let file_len = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);

    let mut layout: Option<Layout> = None;
    let mut builders: Vec<StreamBuilder> = Vec::new();
    let mut row: Vec<RowTool> = Vec::new();
    let mut rows = 0u64;

    let lines = for_each_line(path, DEFAULT_MAX_LINE, |line_no, line, terminated| {
        let Some(lay) = layout.as_ref() else {
            let lay = parse_header(path, line_no, strip_bom(line))?;
            builders = lay
                .blocks
                .iter()
                .map(|b| StreamBuilder::new(&tool_name(&b.port_cell)))
                .collect();
            row = vec![
                RowTool {
                    frame: 0,
                    time: 0,
                    status: PoseStatus::Missing,
                    pose: [f64::NAN; 8],
                };
                lay.blocks.len()
            ];
            layout = Some(lay);
            return Ok(Flow::Continue);
        };
        if line.is_empty() {
            // Blank lines (e.g. a doubled final newline) carry no frame.
            return Ok(Flow::Continue);
        }
        parse_row(path, line_no, line, terminated, lay, &mut row)?;
        if rows == 0 && file_len > 0 {
            let est = (file_len / (line.len() as u64 + 1).max(lay.cols.len() as u64)) + 16;
            for b in &mut builders {
                b.reserve(usize::try_from(est).unwrap_or(0));
            }
        }
        rows += 1;
        for (b, r) in builders.iter_mut().zip(row.iter()) {
            let t_ns = if lay.has_time {
                r.time
            } else {
                counter_ns(r.frame, rate).ok_or_else(|| {
                    Error::at_line(
                        path,
                        line_no,
                        format!("frame {} is too large to convert into ns", r.frame),
                    )
                })?
            };
            let p = &r.pose;
            b.push(
                path,
                line_no,
                Sample {
                    t_ns,
                    counter: Some(r.frame),
                    status: r.status,
                    q: [p[0], p[1], p[2], p[3]],
                    t: [p[4], p[5], p[6]],
                    rms: p[7] as f32,
                },
                tol,
            )?;
        }
        Ok(Flow::Continue)
    })?;

    let Some(lay) = layout else {
        return Err(Error::at_line(
            path,
            1,
            "empty file: expected the NDI header line `Tools,Port 0x01: …`",
        ));
    };
    if rows == 0 {
        return Err(Error::at_line(
            path,
            lines + 1,
            "no data rows after the NDI header",
        ));
    }
    Ok(TrackingLog {
        source: path.to_path_buf(),
        time_source: if lay.has_time {
            TimeSource::Column
        } else {
            TimeSource::FrameCounter
        },
        tools: builders.into_iter().map(|b| b.stream).collect(),
    })
}

/// `frame × 1e9 / rate`, rounded, exactly for integer rates.
fn counter_ns(frame: u64, rate: f64) -> Option<i64> {
    if rate.fract() == 0.0 && rate <= 1e9 {
        let r = rate as u128;
        let num = u128::from(frame) * 1_000_000_000u128;
        i64::try_from((num + r / 2) / r).ok()
    } else {
        let v = (frame as f64 * 1e9 / rate).round();
        (v.is_finite() && v < 9.2e18).then_some(v as i64)
    }
}

/// The tool name inside `Port 0x01: <name>  s/n:<serial>`.
fn tool_name(port_cell: &[u8]) -> String {
    let s = String::from_utf8_lossy(port_cell);
    let rest = match s.find(':') {
        Some(i) => s.get(i + 1..).unwrap_or(""),
        None => s.strip_prefix("Port ").unwrap_or(&s),
    };
    let rest = match rest.find("s/n:") {
        Some(i) => rest.get(..i).unwrap_or(rest),
        None => rest,
    };
    rest.trim().to_string()
}

fn parse_header(path: &Path, line_no: u64, line: &[u8]) -> Result<Layout> {
    let err = |msg: String| Error::at_line(path, line_no, msg);
    let cells: Vec<&[u8]> = line.split(|&c| c == b',').collect();
    if cells.first().copied() != Some(&b"Tools"[..]) {
        return Err(err(format!(
            "not an NDI Track header: the first cell should be `Tools`, found `{}`",
            show(cells.first().copied().unwrap_or_default())
        )));
    }
    let ports: Vec<usize> = cells
        .iter()
        .enumerate()
        .filter(|(_, c)| c.starts_with(b"Port "))
        .map(|(i, _)| i)
        .collect();
    let Some(&first) = ports.first() else {
        return Err(err(
            "NDI header has no tool block (no cell starting with `Port `)".into(),
        ));
    };
    if first != 1 {
        return Err(err(format!(
            "NDI header: unexpected column `{}` between `Tools` and the first `Port` cell",
            show(cells.get(1).copied().unwrap_or_default())
        )));
    }
    let mut cols = vec![
        Col {
            kind: Kind::Skip,
            tool: 0
        };
        cells.len()
    ];
    if let Some(c) = cols.first_mut() {
        c.kind = Kind::Count;
    }
    let mut blocks = Vec::with_capacity(ports.len());
    let mut time_flags = Vec::with_capacity(ports.len());
    for (ti, &p) in ports.iter().enumerate() {
        let end = ports.get(ti + 1).copied().unwrap_or(cells.len());
        let port_cell = cells.get(p).copied().unwrap_or_default().to_vec();
        let name = tool_name(&port_cell);
        if name.is_empty() {
            return Err(err(format!(
                "NDI header: no tool name in `{}`",
                show(&port_cell)
            )));
        }
        if blocks
            .iter()
            .any(|b: &Block| tool_name(&b.port_cell) == name)
        {
            return Err(err(format!(
                "NDI header: tool {name} appears in two Port blocks"
            )));
        }
        if let Some(c) = cols.get_mut(p) {
            *c = Col {
                kind: Kind::Port,
                tool: ti,
            };
        }
        let mut seen: Vec<Kind> = Vec::new();
        let mut markers_from: Option<usize> = None;
        for j in p + 1..end {
            let h = cells.get(j).copied().unwrap_or_default();
            let kind = if let Some(m0) = markers_from {
                const GROUP: [&str; 4] = ["State", "Tx", "Ty", "Tz"];
                let k = (j - m0) % 4;
                let want = GROUP.get(k).copied().unwrap_or("");
                if h != want.as_bytes() {
                    return Err(err(format!(
                        "NDI header, tool {name}: marker column {} should be `{want}`, found `{}`",
                        j + 1,
                        show(h)
                    )));
                }
                if k == 0 {
                    Kind::MarkerState
                } else {
                    Kind::MarkerCoord
                }
            } else {
                let k = match h {
                    b"Frame" => Kind::Frame,
                    b"Time [sec]" => Kind::Time,
                    b"State" if seen.contains(&Kind::State) => {
                        markers_from = Some(j);
                        Kind::MarkerState
                    }
                    b"State" => Kind::State,
                    b"Q0" => Kind::Pose(0),
                    b"Qx" => Kind::Pose(1),
                    b"Qy" => Kind::Pose(2),
                    b"Qz" => Kind::Pose(3),
                    b"Tx" => Kind::Pose(4),
                    b"Ty" => Kind::Pose(5),
                    b"Tz" => Kind::Pose(6),
                    b"Error" => Kind::Pose(7),
                    b"Markers" => {
                        markers_from = Some(j + 1);
                        Kind::Markers
                    }
                    _ => Kind::Skip, // Face and columns we do not use
                };
                if k != Kind::Skip && k != Kind::MarkerState {
                    if seen.contains(&k) {
                        return Err(err(format!(
                            "NDI header, tool {name}: column `{}` appears twice",
                            show(h)
                        )));
                    }
                    seen.push(k);
                }
                k
            };
            if let Some(c) = cols.get_mut(j) {
                *c = Col { kind, tool: ti };
            }
        }
        let mut missing: Vec<&str> = Vec::new();
        if !seen.contains(&Kind::Frame) {
            missing.push("Frame");
        }
        if !seen.contains(&Kind::State) {
            missing.push("State");
        }
        for (i, n) in POSE_NAMES.iter().enumerate().take(7) {
            if !seen.contains(&Kind::Pose(i as u8)) {
                missing.push(n);
            }
        }
        if !missing.is_empty() {
            return Err(err(format!(
                "NDI header, tool {name}: missing column(s) {}",
                missing.join(", ")
            )));
        }
        let marker_cols = markers_from.map_or(0, |m0| end.saturating_sub(m0));
        if !marker_cols.is_multiple_of(4) {
            return Err(err(format!(
                "NDI header, tool {name}: the last marker group is incomplete \
                 ({marker_cols} marker columns, not a multiple of 4)"
            )));
        }
        time_flags.push(seen.contains(&Kind::Time));
        blocks.push(Block {
            port_cell,
            marker_groups: marker_cols / 4,
        });
    }
    let has_time = time_flags.first().copied().unwrap_or(false);
    if time_flags.iter().any(|&t| t != has_time) {
        return Err(err(
            "NDI header: `Time [sec]` is present for some tools and not for others".into(),
        ));
    }
    Ok(Layout {
        cols,
        blocks,
        has_time,
    })
}

#[inline]
fn tool_state(cell: &[u8]) -> Option<PoseStatus> {
    Some(match cell {
        b"OK" => PoseStatus::Ok,
        b"Missing" => PoseStatus::Missing,
        b"Disabled" => PoseStatus::Disabled,
        b"Too Few Markers" => PoseStatus::TooFewMarkers,
        b"Out of Volume" => PoseStatus::OutOfVolume,
        b"Partially Out of Volume" => PoseStatus::PartiallyOutOfVolume,
        _ => return None,
    })
}

#[inline]
fn marker_state_ok(cell: &[u8]) -> bool {
    matches!(
        cell,
        b"OK"
            | b"Missing"
            | b"Off Angle"
            | b"Disabled"
            | b"Out of Volume"
            | b"Partially Out of Volume"
            | b"Too Few Markers"
            | b"Bad Fit"
            | b"Unused"
            | b"Processing Exception"
            | b"Exceeded Max 3D Error"
            | b"Exceeded Max Marker Angle"
    )
}

/// The cell at the start of `rest` (up to the next `,`).
#[inline]
fn cell_of(rest: &[u8]) -> &[u8] {
    // Scalar: the cells looked up this way (states, Face) are a few bytes long.
    let n = rest.iter().position(|&c| c == b',').unwrap_or(rest.len());
    rest.get(..n).unwrap_or_default()
}

/// Parses one data row into `row`, in one pass: each cell is parsed where it starts and the
/// parser's stop is the cell's end, so the line is not split beforehand. Plain numbers take
/// fast paths; anything unusual (sentinels, exponents, garbage) goes to the full parsers.
fn parse_row(
    path: &Path,
    line_no: u64,
    line: &[u8],
    terminated: bool,
    lay: &Layout,
    row: &mut [RowTool],
) -> Result<()> {
    let expected = lay.cols.len();
    // A wrong column count takes precedence over whatever cell looked wrong first (a cut
    // line's last cell is usually malformed too); cells are only counted on the error path.
    let count_error = || -> Option<Error> {
        let found = memchr::memchr_iter(b',', line).count() + 1;
        let hint = if !terminated && found < expected {
            " (the last line is truncated)"
        } else {
            ""
        };
        (found != expected).then(|| {
            Error::at_line(
                path,
                line_no,
                format!(
                    "wrong column count: expected {expected} cells as in the header, \
                     found {found}{hint}"
                ),
            )
        })
    };
    let err = |msg: String| count_error().unwrap_or_else(|| Error::at_line(path, line_no, msg));
    let name = |ti: usize| -> String {
        lay.blocks
            .get(ti)
            .map(|b| tool_name(&b.port_cell))
            .unwrap_or_default()
    };
    let last = expected.saturating_sub(1);
    let mut pos = 0usize;
    let mut at_end = false;
    for (k, col) in lay.cols.iter().enumerate() {
        let rest = line.get(pos..).unwrap_or_default();
        let ti = col.tool;
        let Some(r) = row.get_mut(ti) else {
            return Err(err("internal: tool index out of range".into()));
        };
        let len = match col.kind {
            Kind::Pose(i) => {
                let (v, len) = match lead_f64(rest) {
                    Some(x) => x,
                    None => {
                        let cell = cell_of(rest);
                        let v = parse_value(cell).ok_or_else(|| {
                            err(format!(
                                "tool {}: {} `{}` is not a number",
                                name(ti),
                                POSE_NAMES.get(usize::from(i)).copied().unwrap_or("?"),
                                show(cell)
                            ))
                        })?;
                        (v, cell.len())
                    }
                };
                if let Some(slot) = r.pose.get_mut(usize::from(i)) {
                    *slot = v;
                }
                len
            }
            Kind::MarkerCoord => match lead_number_len(rest) {
                Some(len) => len,
                None => {
                    let cell = cell_of(rest);
                    if !is_value(cell) {
                        return Err(err(format!(
                            "tool {}: marker coordinate `{}` (column {}) is not a number",
                            name(ti),
                            show(cell),
                            k + 1
                        )));
                    }
                    cell.len()
                }
            },
            Kind::MarkerState => {
                let cell = cell_of(rest);
                if !marker_state_ok(cell) {
                    return Err(err(format!(
                        "tool {}: unknown marker state `{}` (column {})",
                        name(ti),
                        show(cell),
                        k + 1
                    )));
                }
                cell.len()
            }
            Kind::Port => {
                let want = lay
                    .blocks
                    .get(ti)
                    .map_or(&[][..], |b| b.port_cell.as_slice());
                if rest.starts_with(want) && matches!(rest.get(want.len()), None | Some(b',')) {
                    want.len()
                } else {
                    return Err(err(format!(
                        "tool block {} (column {}): Port cell `{}` does not match the header's `{}`",
                        ti + 1,
                        k + 1,
                        show(cell_of(rest)),
                        show(want)
                    )));
                }
            }
            Kind::Frame => {
                let (v, len) = match lead_u64(rest) {
                    Some(x) => x,
                    None => {
                        return Err(err(format!(
                            "tool {}: Frame `{}` is not an unsigned integer",
                            name(ti),
                            show(cell_of(rest))
                        )));
                    }
                };
                r.frame = v;
                len
            }
            Kind::Time => {
                let (v, len) = match lead_ns(rest) {
                    Some(x) => x,
                    None => {
                        let cell = cell_of(rest);
                        let v = parse_decimal_ns(cell).ok_or_else(|| {
                            err(format!(
                                "tool {}: Time [sec] `{}` is not a decimal number of seconds",
                                name(ti),
                                show(cell)
                            ))
                        })?;
                        (v, cell.len())
                    }
                };
                r.time = v;
                len
            }
            Kind::State => {
                let cell = cell_of(rest);
                r.status = tool_state(cell).ok_or_else(|| {
                    err(format!(
                        "tool {}: unknown State `{}` (expected OK, Missing, Disabled, \
                         Too Few Markers, Out of Volume or Partially Out of Volume)",
                        name(ti),
                        show(cell)
                    ))
                })?;
                cell.len()
            }
            Kind::Markers => {
                let groups = lay.blocks.get(ti).map_or(0, |b| b.marker_groups);
                match lead_u64(rest) {
                    Some((n, len)) if n <= groups as u64 => len,
                    _ => {
                        return Err(err(format!(
                            "tool {}: Markers `{}` is not a count ≤ the header's {groups} \
                             marker groups",
                            name(ti),
                            show(cell_of(rest))
                        )));
                    }
                }
            }
            Kind::Count => match lead_u64(rest) {
                Some((n, len)) if n == lay.blocks.len() as u64 => len,
                _ => {
                    return Err(err(format!(
                        "first cell should be the tool count {}, found `{}`",
                        lay.blocks.len(),
                        show(cell_of(rest))
                    )));
                }
            },
            Kind::Skip => cell_of(rest).len(),
        };
        pos += len;
        match line.get(pos) {
            Some(b',') => pos += 1,
            None if k == last => at_end = true,
            _ => return Err(err("wrong column count (too few cells)".into())),
        }
    }
    if !at_end {
        return Err(err("wrong column count (too many cells)".into()));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeSet;
    use std::fmt::Write as _;
    use std::path::PathBuf;

    use super::*;

    fn tiny() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/tiny")
    }

    #[test]
    fn reads_the_tiny_fixture() {
        let dir = tiny();
        let path = dir.join("tracking/ndi_track.csv");
        let log = read_ndi_csv(&path, &NdiCsvReader::default()).expect("read fixture");
        assert_eq!(log.time_source, TimeSource::Column);
        let manifest = crate::ingest::case::CaseManifest::read(&dir).expect("case.toml");
        let names: Vec<&str> = log.tools.iter().map(|t| t.name.as_str()).collect();
        assert_eq!(
            names,
            [
                manifest.tools.end_effector.as_str(),
                manifest.tools.femur.as_str(),
                manifest.tools.tibia.as_str()
            ]
        );
        let text = std::fs::read_to_string(&path).expect("fixture text");
        let data_rows = text.lines().count() - 1;
        let truth = crate::synth::read_truth(&dir).expect("truth");
        let [f0, f1] = truth.tracker.frames;
        assert_eq!(data_rows as u64, f1 - f0 + 1);
        for t in &log.tools {
            assert_eq!(t.len(), data_rows);
            assert_eq!(t.counter.len(), data_rows);
            for (k, (&f, &ns)) in t.counter.iter().zip(t.t_dev_ns.iter()).enumerate() {
                assert_eq!(f, f0 + k as u64);
                assert_eq!(ns, truth.tracker.device_ns(f), "tool {} frame {f}", t.name);
            }
        }

        // Dropouts: the set of non-OK frames per tool equals the ground truth.
        #[derive(serde::Deserialize)]
        struct Drop {
            tool: String,
            first_frame: u64,
            last_frame: u64,
            state: String,
        }
        let drops: Vec<Drop> =
            crate::ingest::case::read_json(&dir.join("ground_truth/dropouts.json"))
                .expect("dropouts.json");
        for t in &log.tools {
            let mut want = BTreeSet::new();
            for d in drops.iter().filter(|d| d.tool == t.name) {
                let st = match d.state.as_str() {
                    "Missing" => PoseStatus::Missing,
                    "Too Few Markers" => PoseStatus::TooFewMarkers,
                    s => panic!("unexpected state {s}"),
                };
                for f in d.first_frame..=d.last_frame {
                    want.insert((f, st));
                }
            }
            let got: BTreeSet<(u64, PoseStatus)> = t
                .counter
                .iter()
                .zip(t.status.iter())
                .filter(|(_, s)| **s != PoseStatus::Ok)
                .map(|(&f, &s)| (f, s))
                .collect();
            assert_eq!(got, want, "tool {}", t.name);
            for (k, s) in t.status.iter().enumerate() {
                let finite = t.rotation_wxyz[k].iter().all(|x| x.is_finite())
                    && t.translation_mm[k].iter().all(|x| x.is_finite());
                assert_eq!(finite, s.has_pose());
                if s.has_pose() {
                    let n: f64 = t.rotation_wxyz[k].iter().map(|x| x * x).sum();
                    assert!((n - 1.0).abs() < 1e-12);
                    assert!(t.rms_mm[k].is_finite());
                } else {
                    assert!(t.rms_mm[k].is_nan());
                }
            }
        }

        // Poses of OK rows match the noise-free truth within the noise.
        let poses = std::fs::read_to_string(dir.join("ground_truth/tracker_poses.csv"))
            .expect("tracker_poses.csv");
        let mut checked = 0;
        let (mut max_mm, mut max_deg) = (0.0f64, 0.0f64);
        for l in poses.lines().skip(1) {
            let c: Vec<&str> = l.split(',').collect();
            let f: u64 = c[0].parse().expect("frame");
            let t = log.tool(c[2]).expect("tool in truth");
            let k = (f - f0) as usize;
            if t.status[k] != PoseStatus::Ok {
                continue;
            }
            let v: Vec<f64> = c[3..10].iter().map(|x| x.parse().expect("num")).collect();
            let q = t.rotation_wxyz[k];
            let dot = (q[0] * v[0] + q[1] * v[1] + q[2] * v[2] + q[3] * v[3]).abs();
            let deg = 2.0 * dot.min(1.0).acos().to_degrees();
            let tr = t.translation_mm[k];
            let mm =
                ((tr[0] - v[4]).powi(2) + (tr[1] - v[5]).powi(2) + (tr[2] - v[6]).powi(2)).sqrt();
            max_mm = max_mm.max(mm);
            max_deg = max_deg.max(deg);
            checked += 1;
        }
        assert!(checked > 1000, "{checked}");
        assert!(max_mm < 0.7, "max translation error {max_mm} mm");
        assert!(max_deg < 0.2, "max rotation error {max_deg}°");
    }

    /// A header for tools `(port, name, markers)`, with or without `Time [sec]`.
    fn header(tools: &[(u8, &str, usize)], time: bool) -> String {
        let mut s = String::from("Tools");
        for (port, name, m) in tools {
            let _ = write!(s, ",Port 0x{port:02X}: {name}  s/n:S{port}");
            s.push_str(if time {
                ",Frame,Time [sec],Face,State"
            } else {
                ",Frame,Face,State"
            });
            s.push_str(",Q0,Qx,Qy,Qz,Tx,Ty,Tz,Error,Markers");
            for _ in 0..*m {
                s.push_str(",State,Tx,Ty,Tz");
            }
        }
        s
    }

    /// A row cell block for one tool.
    fn block(
        port: u8,
        name: &str,
        frame: u64,
        time: Option<&str>,
        state: &str,
        pose: &str,
        markers: usize,
    ) -> String {
        let mut s = format!(",Port 0x{port:02X}: {name}  s/n:S{port},{frame}");
        if let Some(t) = time {
            let _ = write!(s, ",{t}");
        }
        let _ = write!(s, ",1,{state},{pose},0.1,{markers}");
        for _ in 0..markers {
            s.push_str(",OK,1.00,2.00,3.00");
        }
        s
    }

    const POSE: &str = "1.000000,0.000000,0.000000,0.000000,10.000,20.000,30.000";
    const SENT: &str = "-3.697314E28,-3.697314E28,-3.697314E28,-3.697314E28,\
                        -3.697314E28,-3.697314E28,-3.697314E28";

    /// A two-tool file (A: 2 markers, B: 3 markers) with `n` good frames, LF ends.
    fn good(n: u64) -> String {
        let mut s = header(&[(1, "A", 2), (2, "B", 3)], true);
        s.push('\n');
        for f in 0..n {
            let t = format!("1772441225.{:09}", f * 16_666_667);
            let _ = write!(s, "2{}", block(1, "A", 100 + f, Some(&t), "OK", POSE, 2));
            let _ = writeln!(s, "{}", block(2, "B", 100 + f, Some(&t), "OK", POSE, 3));
        }
        s
    }

    fn write_tmp(content: &str) -> (tempfile::TempDir, PathBuf) {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("ndi_track.csv");
        std::fs::write(&p, content).expect("write");
        (dir, p)
    }

    fn read_err(content: &str) -> String {
        let (_d, p) = write_tmp(content);
        let e = read_ndi_csv(&p, &NdiCsvReader::default())
            .expect_err("must fail")
            .to_string();
        assert!(e.contains("ndi_track.csv:"), "names the file: {e}");
        e
    }

    #[test]
    fn crafted_good_file_lf_crlf_and_no_trailing_newline() {
        let s = good(4);
        for variant in [
            s.clone(),
            s.replace('\n', "\r\n"),
            s.trim_end().to_string(),
            s.replace('\n', "\r\n").trim_end().to_string(),
        ] {
            let (_d, p) = write_tmp(&variant);
            let log = read_ndi_csv(&p, &NdiCsvReader::default()).expect("read");
            assert_eq!(log.tools.len(), 2);
            assert_eq!(log.tools[0].name, "A");
            assert_eq!(log.tools[1].name, "B");
            assert_eq!(log.tools[1].counter, [100, 101, 102, 103]);
            assert_eq!(log.tools[1].t_dev_ns[3], 1_772_441_225_050_000_001);
            assert_eq!(log.tools[0].translation_mm[2], [10.0, 20.0, 30.0]);
            assert_eq!(log.tools[0].rms_mm[0], 0.1);
        }
    }

    #[test]
    fn crafted_bad_inputs() {
        let g = good(3);
        let lines: Vec<&str> = g.lines().collect();
        let hdr = lines[0];
        let row = |f: u64, t: &str, st_a: &str, pose_a: &str| {
            format!(
                "2{}{}",
                block(1, "A", f, Some(t), st_a, pose_a, 2),
                block(2, "B", f, Some(t), "OK", POSE, 3)
            )
        };
        let t1 = "1772441225.000000000";
        let t2 = "1772441225.016666667";

        // Empty file and header only.
        let e = read_err("");
        assert!(e.contains(":1:") && e.contains("empty file"), "{e}");
        let e = read_err(&format!("{hdr}\r\n"));
        assert!(e.contains(":2:") && e.contains("no data rows"), "{e}");
        // Truncated last line.
        let full = row(1, t1, "OK", POSE);
        let ncols = hdr.split(',').count();
        let cut = &full[..full.len() - 9]; // drops `2.00,3.00`: one cell fewer
        let e = read_err(&format!("{hdr}\n{full}\n{cut}"));
        // The cut row repeats frame 1; the column count is checked first.
        assert!(e.contains(":3:") && e.contains("truncated"), "{e}");
        let want = format!(
            "expected {ncols} cells as in the header, found {}",
            ncols - 1
        );
        assert!(e.contains(&want), "{e}");
        // Wrong column count on a terminated line.
        let e = read_err(&format!("{hdr}\n{full},extra\n"));
        let want = format!(
            "expected {ncols} cells as in the header, found {}",
            ncols + 1
        );
        assert!(e.contains(":2:") && e.contains(&want), "{e}");
        assert!(!e.contains("truncated"), "{e}");
        // NaN / sentinel pose in an OK row.
        let e = read_err(&format!("{hdr}\n{}\n", row(1, t1, "OK", SENT)));
        assert!(
            e.contains(":2:") && e.contains("tool A") && e.contains("sentinel"),
            "{e}"
        );
        let nan_pose = POSE.replacen("10.000", "NaN", 1);
        let e = read_err(&format!("{hdr}\n{}\n", row(1, t1, "OK", &nan_pose)));
        assert!(
            e.contains(":2:") && e.contains("tool A") && e.contains("missing"),
            "{e}"
        );
        // A sentinel pose in a Missing row is fine.
        let (_d, p) = write_tmp(&format!("{hdr}\n{}\n", row(1, t1, "Missing", SENT)));
        let log = read_ndi_csv(&p, &NdiCsvReader::default()).expect("missing row is fine");
        assert_eq!(log.tools[0].status, [PoseStatus::Missing]);
        assert!(log.tools[0].translation_mm[0][0].is_nan());
        // Non-unit quaternion.
        let bad_q = POSE.replacen("1.000000", "0.900000", 1);
        let e = read_err(&format!("{hdr}\n{}\n", row(1, t1, "OK", &bad_q)));
        assert!(
            e.contains(":2:") && e.contains("tool A") && e.contains("norm 0.9"),
            "{e}"
        );
        // Unknown state.
        let e = read_err(&format!("{hdr}\n{}\n", row(1, t1, "Lost", POSE)));
        assert!(
            e.contains(":2:") && e.contains("unknown State `Lost`"),
            "{e}"
        );
        // Unknown marker state.
        let bad_m = row(1, t1, "OK", POSE).replacen(",OK,1.00,2.00", ",Dazzled,1.00,2.00", 1);
        let e = read_err(&format!("{hdr}\n{bad_m}\n"));
        assert!(
            e.contains(":2:") && e.contains("marker state `Dazzled`"),
            "{e}"
        );
        // Duplicate and backwards frame counter; backwards time.
        let e = read_err(&format!(
            "{hdr}\n{}\n{}\n",
            row(5, t1, "OK", POSE),
            row(5, t2, "OK", POSE)
        ));
        assert!(
            e.contains(":3:") && e.contains("frame counter 5 is repeated"),
            "{e}"
        );
        let e = read_err(&format!(
            "{hdr}\n{}\n{}\n",
            row(5, t1, "OK", POSE),
            row(4, t2, "OK", POSE)
        ));
        assert!(
            e.contains(":3:") && e.contains("frame counter 4 goes backwards"),
            "{e}"
        );
        assert!(e.contains("previous frame 5"), "{e}");
        let e = read_err(&format!(
            "{hdr}\n{}\n{}\n",
            row(5, t2, "OK", POSE),
            row(6, t1, "OK", POSE)
        ));
        assert!(e.contains(":3:") && e.contains("time 1772441225000000000 ns goes backwards"));
        // Mismatching Port cell.
        let wrong = row(1, t1, "OK", POSE).replace("Port 0x02: B  s/n:S2", "Port 0x02: C  s/n:S2");
        let e = read_err(&format!("{hdr}\n{wrong}\n"));
        assert!(
            e.contains(":2:") && e.contains("Port cell `Port 0x02: C"),
            "{e}"
        );
        assert!(e.contains("does not match"), "{e}");
        // Bad numbers, bad count cell, bad header.
        let e = read_err(&format!("{hdr}\n{}\n", row(1, "17724x", "OK", POSE)));
        assert!(
            e.contains(":2:") && e.contains("Time [sec] `17724x`"),
            "{e}"
        );
        let e = read_err(&format!(
            "{hdr}\n{}\n",
            row(1, t1, "OK", POSE).replacen('2', "3", 1)
        ));
        assert!(e.contains(":2:") && e.contains("tool count 2"), "{e}");
        let e = read_err("Frame,State\n1,OK\n");
        assert!(e.contains(":1:") && e.contains("`Tools`"), "{e}");
        let e = read_err("Tools,Port 0x01: A  s/n:1,Frame,State,Q0\n");
        assert!(
            e.contains(":1:") && e.contains("missing column(s) Qx"),
            "{e}"
        );
        // Binary garbage does not panic.
        let garbage: String = (0..5000u32)
            .map(|i| char::from_u32((i * 7919) % 0x7F).unwrap_or('x'))
            .collect();
        let _ = read_err(&garbage);
    }

    #[test]
    fn quaternion_sign_follows_the_one_convention() {
        // The export's first sample has w < 0: every sample comes out with w ≥ 0, as the
        // same rotation does from every other reader (`stream::canonical_wxyz`).
        let mut s = header(&[(1, "A", 0)], false);
        s.push('\n');
        let q = [0.5f64, 0.5, 0.5, 0.5];
        for f in 0..6u64 {
            let sign = if f == 0 || (2..5).contains(&f) {
                -1.0
            } else {
                1.0
            };
            let pose = format!(
                "{:.6},{:.6},{:.6},{:.6},1,2,3",
                sign * q[0],
                sign * q[1],
                sign * q[2],
                sign * q[3]
            );
            let state = if f == 3 { "Missing" } else { "OK" };
            let pose = if f == 3 { SENT.to_string() } else { pose };
            let _ = writeln!(s, "1{}", block(1, "A", f, None, state, &pose, 0));
        }
        let (_d, p) = write_tmp(&s);
        let log = read_ndi_csv(&p, &NdiCsvReader::default()).expect("read");
        let a = &log.tools[0];
        for (k, r) in a.rotation_wxyz.iter().enumerate() {
            if k == 3 {
                assert!(r[0].is_nan());
            } else {
                assert_eq!(*r, q, "sample {k}");
            }
        }
    }

    #[test]
    fn export_without_time_uses_the_counter() {
        let mut s = header(&[(1, "A", 1), (0x0A, "B", 0)], false);
        s.push_str("\r\n");
        for f in [600u64, 603, 606] {
            let _ = write!(
                s,
                "2{}{}\r\n",
                block(1, "A", f, None, "OK", POSE, 1),
                block(0x0A, "B", f, None, "Too Few Markers", SENT, 0)
            );
        }
        let (_d, p) = write_tmp(&s);
        let log = read_ndi_csv(&p, &NdiCsvReader::default()).expect("read");
        assert_eq!(log.time_source, TimeSource::FrameCounter);
        assert_eq!(
            log.tools[0].t_dev_ns,
            [10_000_000_000, 10_050_000_000, 10_100_000_000]
        );
        assert_eq!(log.tools[1].status, [PoseStatus::TooFewMarkers; 3]);
        assert_eq!(counter_ns(1, 60.0), Some(16_666_667));
        assert_eq!(counter_ns(1, 59.94), Some(16_683_350));
        let bad = NdiCsvReader {
            frame_rate_hz: 0.0,
            ..NdiCsvReader::default()
        };
        assert!(read_ndi_csv(&p, &bad).is_err());
    }
}
