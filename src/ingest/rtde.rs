//! Robot controller CSV logs → [`RobotStream`]: the UR RTDE recorder CSV
//! ([`ColumnMap::ur_rtde`]), libfranka's `logToCSV` ([`ColumnMap::libfranka`]) and any other
//! vendor's log described by a [`ColumnMap`] (deserialisable from TOML).
//!
//! The reader streams the file through one reused, fixed-size buffer: `memchr` finds line ends,
//! one bitmask per 64 bytes the delimiters, and numbers are parsed in place from their known
//! bounds (the common `-1.2345678` shape in one SSSE3 register, `ingest::decimal`, or in SWAR
//! words; `fast_float2` for everything else), columns the map does not need are skipped
//! without being parsed, and nothing is allocated per cell. Timestamps are
//! parsed as integer + fraction into exact `i64` nanoseconds, never through `f64`.
//! [`RtdeCsvReader::read_parallel`] splits the file into byte ranges at line boundaries and
//! parses them on the rayon pool.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{Error, IoContext, Result};
use crate::ingest::stream::{Column, RobotStream, StreamReader, TimeSource};

/// Size of the reused read buffer; a single line longer than this is an error.
pub const CSV_BUFFER_BYTES: usize = 1 << 20;

/// Files at least this large are parsed in parallel by [`StreamReader::read`] when the rayon
/// pool has more than one thread.
pub const PARALLEL_THRESHOLD_BYTES: u64 = 32 << 20;

/// The cell separator of a CSV log: one ASCII byte other than a line end or a digit.
///
/// In TOML it is a one-character string: `" "`, `","`, `";"` or `"\t"`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct Delimiter(u8);

impl Delimiter {
    /// A space (UR RTDE recorder).
    pub const SPACE: Delimiter = Delimiter(b' ');
    /// A comma (libfranka, most CSV writers).
    pub const COMMA: Delimiter = Delimiter(b',');

    /// The delimiter `b`, if usable: ASCII, not a line end, digit, sign, `.`, `e` or `E`.
    pub fn new(b: u8) -> Option<Self> {
        let bad = !b.is_ascii()
            || b == b'\n'
            || b == b'\r'
            || b.is_ascii_digit()
            || matches!(b, b'-' | b'+' | b'.' | b'e' | b'E' | b'"');
        (!bad).then_some(Delimiter(b))
    }

    /// The byte.
    pub fn byte(self) -> u8 {
        self.0
    }
}

impl TryFrom<String> for Delimiter {
    type Error = String;
    fn try_from(s: String) -> std::result::Result<Self, String> {
        match s.as_bytes() {
            [b] => Delimiter::new(*b).ok_or_else(|| format!("{s:?} cannot be a CSV delimiter")),
            _ => Err(format!("a CSV delimiter is one ASCII character, got {s:?}")),
        }
    }
}

impl From<Delimiter> for String {
    fn from(d: Delimiter) -> String {
        char::from(d.0).to_string()
    }
}

/// Unit of a timestamp column: the text is a plain decimal number in this unit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TimeUnit {
    /// Seconds (UR RTDE `timestamp`).
    S,
    /// Milliseconds (libfranka `time`).
    Ms,
    /// Microseconds.
    Us,
    /// Nanoseconds.
    Ns,
}

impl TimeUnit {
    /// Decimal digits of a nanosecond count per unit (s → 9, ms → 6, µs → 3, ns → 0).
    fn ns_digits(self) -> u32 {
        match self {
            TimeUnit::S => 9,
            TimeUnit::Ms => 6,
            TimeUnit::Us => 3,
            TimeUnit::Ns => 0,
        }
    }
}

/// Unit of TCP positions in a CSV log.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LengthUnit {
    /// Metres (UR, libfranka, ROS).
    M,
    /// Millimetres.
    Mm,
}

impl LengthUnit {
    fn to_mm(self) -> f64 {
        match self {
            LengthUnit::M => 1000.0,
            LengthUnit::Mm => 1.0,
        }
    }
}

/// Names of a group of columns: a pattern in which `{i}` stands for the 0-based index
/// (`"actual_q_{i}"`, `"state.q[{i}]"`), or an explicit list of header names.
///
/// In TOML: `q = "actual_q_{i}"` or `q = ["j1", "j2", "j3"]`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Columns {
    /// `{i}` is replaced by 0, 1, 2, …
    Pattern(String),
    /// The names, in order.
    List(Vec<String>),
}

impl Columns {
    /// The name of column `i`, or `None` past the end of a list.
    pub fn name(&self, i: usize) -> Option<String> {
        match self {
            Columns::Pattern(p) => Some(p.replace("{i}", &i.to_string())),
            Columns::List(l) => l.get(i).cloned(),
        }
    }

    fn check(&self, what: &str, n: usize) -> Result<()> {
        match self {
            Columns::Pattern(p) if n > 1 && !p.contains("{i}") => Err(Error::Config(format!(
                "column map: the {what} pattern {p:?} has no `{{i}}` but names {n} columns"
            ))),
            Columns::List(l) if l.len() != n => Err(Error::Config(format!(
                "column map: {what} lists {} columns, {n} expected",
                l.len()
            ))),
            _ => Ok(()),
        }
    }
}

/// How a log encodes the TCP pose (position and orientation in the robot base frame).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TcpLayout {
    /// 6 cells: `x y z rx ry rz`, the orientation as a rotation vector (axis · angle, rad) —
    /// UR `actual_TCP_pose`.
    RotationVector,
    /// 16 cells: a homogeneous 4×4 in column-major order (translation in cells 12–14) —
    /// libfranka `O_T_EE`.
    MatrixColumnMajor,
    /// 16 cells: a homogeneous 4×4 in row-major order (translation in cells 3, 7, 11).
    MatrixRowMajor,
    /// 7 cells: `x y z qx qy qz qw`.
    PositionQuaternionXyzw,
    /// 7 cells: `x y z qw qx qy qz`.
    PositionQuaternionWxyz,
}

impl TcpLayout {
    /// Number of cells.
    pub fn cells(self) -> usize {
        match self {
            TcpLayout::RotationVector => 6,
            TcpLayout::MatrixColumnMajor | TcpLayout::MatrixRowMajor => 16,
            TcpLayout::PositionQuaternionXyzw | TcpLayout::PositionQuaternionWxyz => 7,
        }
    }
}

/// Where and how a log stores the TCP pose.
///
/// TOML: `tcp = { layout = "rotation_vector", columns = "actual_TCP_pose_{i}", unit = "m" }`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TcpColumns {
    /// Encoding of the cells.
    pub layout: TcpLayout,
    /// Column names ([`TcpLayout::cells`] of them; `{i}` counts from 0).
    pub columns: Columns,
    /// Unit of the position cells.
    pub unit: LengthUnit,
}

/// The timestamp column.
///
/// TOML: `time = { column = "timestamp", unit = "s" }`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TimeColumn {
    /// Header name.
    pub column: String,
    /// Unit of the decimal text.
    pub unit: TimeUnit,
}

/// Describes where a controller CSV keeps the time, joint positions / velocities / torques,
/// TCP pose and digital outputs. Columns are found **by header name**, never by position.
///
/// `time` and `q` are required: a missing column is an error naming it. `qd`, `tau`, `tcp`
/// and `digital_out` are optional: when *none* of a group's columns is in the header the
/// group is left empty in the [`RobotStream`]; when only some are, the first missing one is
/// named in an error. Every other column is skipped without being parsed.
///
/// Deserialises from TOML (e.g. a `[robot.columns]` table of `case.toml`; unknown keys are
/// errors). libfranka's layout, written out:
///
/// ```toml
/// delimiter = ","                      # one ASCII character: " ", ",", ";", "\t"
/// joints = 7                           # optional: else counted from the `q` pattern
/// q = "state.q[{i}]"                   # `{i}` = 0, 1, …; or a list of names
/// qd = "state.dq[{i}]"                 # optional
/// tau = "state.tau_J[{i}]"             # optional, N·m
/// # digital_out = "do_bits"            # optional, one unsigned-integer column
///
/// [time]
/// column = "time"
/// unit = "ms"                          # s | ms | us | ns; plain decimal text
///
/// [tcp]                                # optional
/// layout = "matrix_column_major"       # rotation_vector | matrix_column_major |
///                                      # matrix_row_major | position_quaternion_xyzw |
///                                      # position_quaternion_wxyz
/// columns = "cmd.O_T_EE_d[{i}]"
/// unit = "m"                           # m | mm
/// ```
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ColumnMap {
    /// Cell separator.
    pub delimiter: Delimiter,
    /// Timestamp column.
    pub time: TimeColumn,
    /// Number of joints; `None` counts `q` pattern columns present from index 0.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub joints: Option<usize>,
    /// Joint positions, rad.
    pub q: Columns,
    /// Joint velocities, rad/s.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub qd: Option<Columns>,
    /// Joint torques, N·m (a current in A is *not* a torque: leave it out).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tau: Option<Columns>,
    /// TCP pose in the base frame.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tcp: Option<TcpColumns>,
    /// Digital output bits, one unsigned-integer column.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub digital_out: Option<String>,
}

impl ColumnMap {
    /// The UR RTDE recorder CSV (space separated): `timestamp` (s), `actual_q_0..5`,
    /// `actual_qd_0..5`, torques from `target_moment_0..5` (the `actual_current_*` columns are
    /// amperes, not torques, and are ignored), `actual_TCP_pose_0..5` (m + rotation vector) and
    /// `actual_digital_output_bits`.
    pub fn ur_rtde() -> Self {
        ColumnMap {
            delimiter: Delimiter::SPACE,
            time: TimeColumn {
                column: "timestamp".into(),
                unit: TimeUnit::S,
            },
            joints: Some(6),
            q: Columns::Pattern("actual_q_{i}".into()),
            qd: Some(Columns::Pattern("actual_qd_{i}".into())),
            tau: Some(Columns::Pattern("target_moment_{i}".into())),
            tcp: Some(TcpColumns {
                layout: TcpLayout::RotationVector,
                columns: Columns::Pattern("actual_TCP_pose_{i}".into()),
                unit: LengthUnit::M,
            }),
            digital_out: Some("actual_digital_output_bits".into()),
        }
    }

    /// libfranka's `franka::logToCSV` (comma separated; header cells may be followed by a
    /// space in older versions): `time` (robot clock, integer ms), `state.q[0..6]`,
    /// `state.dq[0..6]`, `state.tau_J[0..6]` (measured link-side torques, N·m) and the TCP
    /// from `cmd.O_T_EE_d[0..15]` (column-major 4×4, m).
    ///
    /// libfranka logs no *measured* end-effector pose: `cmd.O_T_EE_d` is the commanded
    /// Cartesian pose, which is only meaningful under Cartesian control (libfranka logs the
    /// identity otherwise). Drop `tcp` from the map when the controller was joint-space.
    pub fn libfranka() -> Self {
        ColumnMap {
            delimiter: Delimiter::COMMA,
            time: TimeColumn {
                column: "time".into(),
                unit: TimeUnit::Ms,
            },
            joints: Some(7),
            q: Columns::Pattern("state.q[{i}]".into()),
            qd: Some(Columns::Pattern("state.dq[{i}]".into())),
            tau: Some(Columns::Pattern("state.tau_J[{i}]".into())),
            tcp: Some(TcpColumns {
                layout: TcpLayout::MatrixColumnMajor,
                columns: Columns::Pattern("cmd.O_T_EE_d[{i}]".into()),
                unit: LengthUnit::M,
            }),
            digital_out: None,
        }
    }

    /// The preset named by `case.toml`'s `robot.csv_format`: `ur_rtde` or `libfranka`.
    pub fn preset(csv_format: &str) -> Result<Self> {
        match csv_format {
            "ur_rtde" => Ok(ColumnMap::ur_rtde()),
            "libfranka" => Ok(ColumnMap::libfranka()),
            other => Err(Error::Config(format!(
                "robot.csv_format {other:?} is not known (known: \"ur_rtde\", \"libfranka\")"
            ))),
        }
    }
}

/// Reads a controller CSV log described by [`ColumnMap`] into a [`RobotStream`] with
/// [`TimeSource::Column`] timestamps. Joint names are `q0, q1, …` (CSV logs carry none).
///
/// TCP output: rotation `[w, x, y, z]`, normalised, with the first sample's `w ≥ 0` and each
/// later sample's sign chosen to be continuous with the previous one (a rotation vector flips
/// at π; the quaternion does not); translation in mm.
///
/// Every data line must have exactly as many cells as the header. Blank lines are skipped;
/// CRLF line ends are accepted; the last line may lack its line end when it is complete.
/// Timestamps must strictly increase.
#[derive(Debug, Clone, PartialEq)]
pub struct RtdeCsvReader {
    /// Where the fields are.
    pub column_map: ColumnMap,
}

impl RtdeCsvReader {
    /// A reader for `column_map`.
    pub fn new(column_map: ColumnMap) -> Self {
        RtdeCsvReader { column_map }
    }

    /// A reader of the UR RTDE recorder CSV.
    pub fn ur_rtde() -> Self {
        Self::new(ColumnMap::ur_rtde())
    }

    /// Reads `path` on the calling thread only.
    pub fn read_sequential(&self, path: &Path) -> Result<RobotStream> {
        let (plan, header_end, len) = self.open_plan(path)?;
        let part = parse_range(path, &plan, header_end, len, true, len - header_end)?;
        let part = part.map_err(|e| e.into_error(path, 2))?;
        assemble(path, &plan, vec![part]).map_err(|e| e.into_error(path, 2))
    }

    /// Reads `path` as `parts` byte ranges split at line ends, parsed on the rayon pool and
    /// concatenated. Gives the same stream and the same errors as [`Self::read_sequential`].
    pub fn read_parallel(&self, path: &Path, parts: usize) -> Result<RobotStream> {
        use rayon::prelude::*;
        let (plan, header_end, len) = self.open_plan(path)?;
        let bounds = split_points(path, header_end, len, parts.max(1))?;
        let ranges: Vec<(u64, u64)> = bounds.windows(2).map(|w| (w[0], w[1])).collect();
        let n = ranges.len();
        let results: Vec<Result<Result<Part, PartError>>> = ranges
            .par_iter()
            .enumerate()
            .map(|(k, &(a, b))| {
                // The first part's columns become the stream's (`assemble`): room for the
                // whole file (and an eighth more, for rows shorter than its first) means the
                // others are copied in without moving it. Only touched pages cost memory.
                let body = len - header_end;
                let estimate = if k == 0 {
                    body + body / 8
                } else {
                    body / n as u64
                };
                parse_range(path, &plan, a, b, k + 1 == n, estimate)
            })
            .collect();
        // Errors in file order; a part's relative line numbers become absolute by adding
        // the lines of the parts before it.
        let mut first_line = 2u64;
        let mut done = Vec::with_capacity(n);
        for r in results {
            match r? {
                Ok(p) => {
                    first_line += p.lines;
                    done.push(p);
                }
                Err(e) => return Err(e.into_error(path, first_line)),
            }
        }
        assemble(path, &plan, done).map_err(|e| e.into_error(path, 2))
    }

    fn open_plan(&self, path: &Path) -> Result<(Plan, u64, u64)> {
        let mut file = File::open(path).at(path)?;
        let len = file.metadata().at(path)?.len();
        let mut buf = vec![0u8; CSV_BUFFER_BYTES.min(len as usize + 1).max(1)];
        let mut filled = 0;
        let header_len = loop {
            if let Some(i) = memchr::memchr(b'\n', &buf[..filled]) {
                break i;
            }
            if filled == buf.len() {
                return Err(Error::at_line(
                    path,
                    1,
                    format!("header line is longer than {CSV_BUFFER_BYTES} bytes"),
                ));
            }
            let n = read_some(&mut file, &mut buf[filled..]).at(path)?;
            if n == 0 {
                if filled == 0 {
                    return Err(Error::invalid(path, "the file is empty (no header line)"));
                }
                break filled;
            }
            filled += n;
        };
        let plan = Plan::new(&self.column_map, &buf[..header_len])
            .map_err(|m| Error::at_line(path, 1, m))?;
        let header_end = (header_len as u64 + 1).min(len);
        Ok((plan, header_end, len))
    }
}

impl StreamReader for RtdeCsvReader {
    type Output = RobotStream;

    /// Parallel for files of at least [`PARALLEL_THRESHOLD_BYTES`] when the rayon pool has
    /// more than one thread, sequential otherwise.
    fn read(&self, path: &Path) -> Result<RobotStream> {
        let threads = rayon::current_num_threads();
        let big = std::fs::metadata(path)
            .map(|m| m.len() >= PARALLEL_THRESHOLD_BYTES)
            .unwrap_or(false);
        if big && threads > 1 {
            self.read_parallel(path, threads * 2)
        } else {
            self.read_sequential(path)
        }
    }
}

fn read_some(file: &mut File, buf: &mut [u8]) -> std::io::Result<usize> {
    loop {
        match file.read(buf) {
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            r => return r,
        }
    }
}

// ---------------------------------------------------------------------------------------
// Plan: what to do with each header column.

#[derive(Debug, Clone, Copy, PartialEq)]
enum Op {
    /// The timestamp cell.
    Time,
    /// A float cell stored at `scratch[k]`.
    Val(u32),
    /// The digital-output integer cell.
    Do,
    /// Skip this many cells.
    Skip(u32),
}

/// `n` adjacent float columns from `col`, stored at `scratch[slot..slot + n]`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct ValRun {
    col: u32,
    slot: u32,
    n: u32,
}

/// The runs of `vals` (`vals[k]`: the column stored at `scratch[k]`).
fn val_runs(vals: &[usize]) -> Vec<ValRun> {
    let mut runs: Vec<ValRun> = Vec::new();
    for (k, &c) in vals.iter().enumerate() {
        match runs.last_mut() {
            Some(r) if (r.col + r.n) as usize == c => r.n += 1,
            _ => runs.push(ValRun {
                col: c as u32,
                slot: k as u32,
                n: 1,
            }),
        }
    }
    runs
}

#[derive(Debug, Clone)]
struct Plan {
    delim: u8,
    ops: Vec<Op>,
    /// Header cell names, for messages.
    names: Vec<String>,
    /// Column index of each op (first column for `Skip`).
    op_col: Vec<u32>,
    columns: usize,
    joints: usize,
    has_qd: bool,
    has_tau: bool,
    tcp: Option<(TcpLayout, f64)>,
    has_do: bool,
    time_digits: u32,
    /// Scratch width: q, qd, tau, tcp cells.
    width: usize,
    /// First scratch index of the TCP cells, and header names of the TCP group for messages.
    tcp_at: usize,
    tcp_names: String,
    /// The fast path's columns: the timestamp's, the float cells' as runs of adjacent
    /// columns ([`ValRun`]) and the digital outputs'.
    time_col: u32,
    val_runs: Vec<ValRun>,
    do_col: Option<u32>,
}

fn header_cells(header: &[u8], delim: u8) -> Vec<String> {
    let header = header.strip_suffix(b"\r").unwrap_or(header);
    let header = header.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(header);
    header
        .split(|&b| b == delim)
        .map(|c| {
            let s = String::from_utf8_lossy(c);
            let s = s.trim_matches(|ch: char| ch == ' ' || ch == '\t');
            s.strip_prefix('"')
                .and_then(|s| s.strip_suffix('"'))
                .unwrap_or(s)
                .to_string()
        })
        .collect()
}

impl Plan {
    fn new(map: &ColumnMap, header: &[u8]) -> std::result::Result<Plan, String> {
        let delim = map.delimiter.byte();
        let names = header_cells(header, delim);
        let find = |name: &str| -> std::result::Result<Option<usize>, String> {
            let mut it = names.iter().enumerate().filter(|(_, n)| *n == name);
            match (it.next(), it.next()) {
                (Some((i, _)), None) => Ok(Some(i)),
                (None, _) => Ok(None),
                (Some(_), Some(_)) => Err(format!("column `{name}` appears twice in the header")),
            }
        };
        // A header that stays one cell but holds another delimiter: say so, since "missing
        // column" alone hides that the file is, say, comma-separated under the space preset.
        let other_delimiter = match names.as_slice() {
            [one] => [b',', b';', b'\t', b' ']
                .into_iter()
                .find(|&d| d != delim && one.as_bytes().contains(&d)),
            _ => None,
        };
        let required = |name: &str| -> std::result::Result<usize, String> {
            find(name)?.ok_or_else(|| match other_delimiter {
                Some(d) => format!(
                    "missing required column `{name}`: the header is one cell holding {:?}, so \
                     the file is delimited by {:?}, not by {:?}; set `csv_delimiter = {:?}` \
                     under [robot] in case.toml (or `delimiter` in the column map)",
                    d as char,
                    d as char,
                    delim as char,
                    (d as char).to_string()
                ),
                None => format!("missing required column `{name}`"),
            })
        };
        // Columns of an optional group: all present, none present (→ None), or an error.
        let group = |what: &str,
                     cols: &Columns,
                     n: usize|
         -> std::result::Result<Option<Vec<usize>>, String> {
            let mut found = Vec::with_capacity(n);
            let mut missing = None;
            for i in 0..n {
                let name = cols.name(i).unwrap_or_default();
                match find(&name)? {
                    Some(c) => found.push(c),
                    None => {
                        missing.get_or_insert(name);
                    }
                }
            }
            match (found.len(), missing) {
                (_, None) => Ok(Some(found)),
                (0, Some(_)) => Ok(None),
                (_, Some(m)) => Err(format!("missing column `{m}` ({what})")),
            }
        };

        let time_col = required(&map.time.column)?;
        let joints = match (map.joints, &map.q) {
            (Some(n), _) => n,
            (None, Columns::List(l)) => l.len(),
            (None, Columns::Pattern(p)) if !p.contains("{i}") => 1,
            (None, q) => {
                let mut n = 0;
                while let Some(name) = q.name(n) {
                    if find(&name)?.is_none() {
                        break;
                    }
                    n += 1;
                }
                n
            }
        };
        if joints == 0 {
            return Err(format!(
                "missing required column `{}`",
                map.q.name(0).unwrap_or_default()
            ));
        }
        let check = |what: &str, c: &Columns, n: usize| c.check(what, n).map_err(|e| e.to_string());
        check("q", &map.q, joints)?;
        let mut q_cols = Vec::with_capacity(joints);
        for i in 0..joints {
            q_cols.push(required(&map.q.name(i).unwrap_or_default())?);
        }
        let qd_cols = match &map.qd {
            Some(c) => {
                check("qd", c, joints)?;
                group("joint velocities", c, joints)?
            }
            None => None,
        };
        let tau_cols = match &map.tau {
            Some(c) => {
                check("tau", c, joints)?;
                group("joint torques", c, joints)?
            }
            None => None,
        };
        let tcp_cols = match &map.tcp {
            Some(t) => {
                let n = t.layout.cells();
                check("tcp", &t.columns, n)?;
                group("TCP pose", &t.columns, n)?.map(|c| (t, c))
            }
            None => None,
        };
        let do_col = match &map.digital_out {
            Some(name) => find(name)?,
            None => None,
        };

        // Column → role.
        let mut assign: Vec<(usize, Op)> = vec![(time_col, Op::Time)];
        let mut vals: Vec<usize> = q_cols;
        vals.extend(qd_cols.iter().flatten());
        vals.extend(tau_cols.iter().flatten());
        let tcp_at = vals.len();
        if let Some((_, c)) = &tcp_cols {
            vals.extend(c);
        }
        let width = vals.len();
        assign.extend(
            vals.iter()
                .enumerate()
                .map(|(k, &c)| (c, Op::Val(k as u32))),
        );
        if let Some(c) = do_col {
            assign.push((c, Op::Do));
        }
        let mut role: Vec<Option<Op>> = vec![None; names.len()];
        for (c, op) in assign {
            if role[c].is_some() {
                return Err(format!("column `{}` is mapped twice", names[c]));
            }
            role[c] = Some(op);
        }

        let mut ops = Vec::new();
        let mut op_col = Vec::new();
        for (c, r) in role.iter().enumerate() {
            match (r, ops.last_mut()) {
                (None, Some(Op::Skip(n))) => *n += 1,
                (None, _) => {
                    ops.push(Op::Skip(1));
                    op_col.push(c as u32);
                }
                (Some(op), _) => {
                    ops.push(*op);
                    op_col.push(c as u32);
                }
            }
        }
        let tcp_names = tcp_cols
            .as_ref()
            .map(|(t, c)| {
                let first = &names[c[0]];
                let last = &names[c[c.len() - 1]];
                format!("`{first}`..`{last}` ({:?})", t.layout)
            })
            .unwrap_or_default();
        Ok(Plan {
            time_col: time_col as u32,
            val_runs: val_runs(&vals),
            do_col: do_col.map(|c| c as u32),
            delim,
            ops,
            op_col,
            columns: names.len(),
            names,
            joints,
            has_qd: qd_cols.is_some(),
            has_tau: tau_cols.is_some(),
            tcp: tcp_cols.map(|(t, _)| (t.layout, t.unit.to_mm())),
            has_do: do_col.is_some(),
            time_digits: map.time.unit.ns_digits(),
            width,
            tcp_at,
            tcp_names,
        })
    }
}

// ---------------------------------------------------------------------------------------
// Parsing one byte range.

/// An error inside a part: line relative to the part's first line (0-based).
#[derive(Debug)]
struct PartError {
    rel_line: u64,
    message: String,
}

impl PartError {
    fn into_error(self, path: &Path, first_line: u64) -> Error {
        Error::at_line(path, first_line + self.rel_line, self.message)
    }
}

/// Parsed columns of one byte range.
#[derive(Debug, Default)]
struct Part {
    /// Lines in the range (blank ones included).
    lines: u64,
    /// Relative line of each sample's first and last row, for the cross-part time check.
    first_row_line: u64,
    last_row_line: u64,
    t: Column<i64>,
    q: Column<f64>,
    qd: Column<f64>,
    tau: Column<f64>,
    rot: Column<[f64; 4]>,
    pos: Column<[f64; 3]>,
    dout: Column<u32>,
}

/// Rows parsed since the last [`RowParser::flush`]: `Vec`s that keep their capacity, so
/// appending a row is a few stores (a [`Column`] append checks its storage kind first).
#[derive(Debug, Default)]
struct Batch {
    t: Vec<i64>,
    q: Vec<f64>,
    qd: Vec<f64>,
    tau: Vec<f64>,
    rot: Vec<[f64; 4]>,
    pos: Vec<[f64; 3]>,
    dout: Vec<u32>,
}

/// Rows per [`Batch`] (about 100 KB for a UR row: stays in L2).
const BATCH_ROWS: usize = 512;

struct RowParser<'p> {
    plan: &'p Plan,
    batch: Batch,
    scratch: Vec<f64>,
    /// The fast path's cell starts of the current line ([`cell_starts`]).
    starts: Vec<u32>,
    part: Part,
    prev_t: Option<i64>,
    prev_line: u64,
}

/// Parses the lines of `[start, end)` of `path`; `last` says the range ends at EOF (so an
/// unterminated final line is allowed). `estimate` is a byte count used to pre-size vectors.
fn parse_range(
    path: &Path,
    plan: &Plan,
    start: u64,
    end: u64,
    last: bool,
    estimate: u64,
) -> Result<std::result::Result<Part, PartError>> {
    let mut file = File::open(path).at(path)?;
    file.seek(SeekFrom::Start(start)).at(path)?;
    let mut remaining = end.saturating_sub(start);
    let mut buf = vec![0u8; CSV_BUFFER_BYTES.min(remaining as usize + 1).max(64)];
    let (mut lo, mut hi) = (0usize, 0usize);
    let mut rp = RowParser::new(plan);
    let mut line = 0u64;
    let mut sized = false;
    loop {
        if lo > 0 {
            buf.copy_within(lo..hi, 0);
            hi -= lo;
            lo = 0;
        }
        let want = (buf.len() - hi).min(remaining.min(usize::MAX as u64) as usize);
        let n = if want == 0 {
            0
        } else {
            read_some(&mut file, &mut buf[hi..hi + want]).at(path)?
        };
        hi += n;
        remaining -= n as u64;
        let at_end = n == 0 || remaining == 0;
        let data = &buf[..hi];
        if !sized {
            // Pre-size the columns from the first line's length.
            sized = true;
            if let Some(i) = memchr::memchr(b'\n', data) {
                // A row has at least a byte and a delimiter per cell: a short (say blank)
                // first line cannot make the estimate absurd.
                let row_bytes = (i as u64 + 1).max(2 * plan.columns as u64);
                rp.reserve((estimate / row_bytes) as usize + 16);
            }
        }
        while let Some(i) = memchr::memchr(b'\n', &data[lo..]) {
            if let Err(message) = rp.line_at(&data[lo..], i, line) {
                return Ok(Err(PartError {
                    rel_line: line,
                    message,
                }));
            }
            line += 1;
            lo += i + 1;
        }
        if at_end {
            if lo < hi {
                let unterminated = last;
                if let Err(message) = rp.row(&data[lo..hi], line, unterminated) {
                    return Ok(Err(PartError {
                        rel_line: line,
                        message,
                    }));
                }
                line += 1;
            }
            break;
        }
        if lo == 0 && hi == buf.len() {
            return Ok(Err(PartError {
                rel_line: line,
                message: format!("line is longer than {CSV_BUFFER_BYTES} bytes"),
            }));
        }
    }
    rp.flush();
    rp.part.lines = line;
    Ok(Ok(rp.part))
}

/// 10^k for k ≤ 22: exactly representable, so `m / 10^k` is correctly rounded for m ≤ 2^53.
const POW10: [f64; 23] = [
    1e0, 1e1, 1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8, 1e9, 1e10, 1e11, 1e12, 1e13, 1e14, 1e15, 1e16,
    1e17, 1e18, 1e19, 1e20, 1e21, 1e22,
];

/// `copysign` sources for a positive and a negative cell.
const SIGNS: [f64; 2] = [1.0, -1.0];

/// 10^k as integers, k ≤ 8.
const POW10_U64: [u64; 9] = [
    1,
    10,
    100,
    1_000,
    10_000,
    100_000,
    1_000_000,
    10_000_000,
    100_000_000,
];

const ONES: u64 = 0x0101_0101_0101_0101;
const HIGHS: u64 = 0x8080_8080_8080_8080;
const ZEROS: u64 = 0x3030_3030_3030_3030;

/// Eight ASCII digits (first digit in the lowest byte) as a number (SWAR, 3 multiplies).
#[inline(always)]
fn swar8(v: u64) -> u64 {
    const MASK: u64 = 0x0000_00FF_0000_00FF;
    const MUL1: u64 = 0x000F_4240_0000_0064;
    const MUL2: u64 = 0x0000_2710_0000_0001;
    let v = v.wrapping_sub(ZEROS);
    let v = v.wrapping_mul(10).wrapping_add(v >> 8);
    (v & MASK)
        .wrapping_mul(MUL1)
        .wrapping_add(((v >> 16) & MASK).wrapping_mul(MUL2))
        >> 32
}

/// Appends the decimal digits starting at `line[i]` to `m` (wrapping: the caller bounds the
/// digit count) and returns the new `m` and the end of the digits. Eight bytes at a time.
#[inline(always)]
fn take_digits(line: &[u8], mut i: usize, mut m: u64) -> (u64, usize) {
    while let Some(Ok(chunk)) = line.get(i..i + 8).map(<[u8; 8]>::try_from) {
        let v = u64::from_le_bytes(chunk);
        let n = first_non_digit(v);
        if n == 0 {
            return (m, i);
        }
        let w = if n == 8 {
            v
        } else {
            (v << (8 * (8 - n))) | (ZEROS >> (8 * n))
        };
        m = m.wrapping_mul(POW10_U64[n]).wrapping_add(swar8(w));
        i += n;
        if n < 8 {
            return (m, i);
        }
    }
    while let Some(&b) = line.get(i) {
        let d = b.wrapping_sub(b'0');
        if d >= 10 {
            break;
        }
        m = m.wrapping_mul(10).wrapping_add(d as u64);
        i += 1;
    }
    (m, i)
}

/// Offset of the first `d` in `line[i..]` (SWAR for short distances), or `None`.
#[inline(always)]
fn find_byte(line: &[u8], mut i: usize, d: u8) -> Option<usize> {
    let splat = ONES.wrapping_mul(d as u64);
    let start = i;
    while let Some(Ok(chunk)) = line.get(i..i + 8).map(<[u8; 8]>::try_from) {
        let x = u64::from_le_bytes(chunk) ^ splat;
        let zero = x.wrapping_sub(ONES) & !x & HIGHS;
        if zero != 0 {
            return Some(i - start + (zero.trailing_zeros() / 8) as usize);
        }
        i += 8;
    }
    line.get(i..)?
        .iter()
        .position(|&b| b == d)
        .map(|p| i - start + p)
}

/// Parses a float starting at `line[i]`. Returns the value and the end of the number, or
/// `None` when the fast path does not apply (exponent, too many digits, not a number).
#[inline(always)]
fn fast_f64(line: &[u8], i: usize) -> Option<(f64, usize)> {
    // Branch-free sign: a random sign per cell would mispredict half the time.
    let first = line.get(i).copied().unwrap_or(0);
    let neg = first == b'-';
    let i = i + (neg | (first == b'+')) as usize;
    // The sign stays in the FP domain (`copysign`): moving the quotient to an integer
    // register would wait for the division.
    let sign = SIGNS[neg as usize];
    // Loop-free path for `D{1,7}.D{0,7}` with 16 bytes readable: the common shape.
    if let Some(Ok(w)) = line.get(i..i + 8).map(<[u8; 8]>::try_from) {
        let w = u64::from_le_bytes(w);
        let p = first_non_digit(w);
        if p > 0 && p < 8 && (w >> (8 * p)) as u8 == b'.' {
            let fs = i + p + 1;
            if let Some(Ok(f)) = line.get(fs..fs + 8).map(<[u8; 8]>::try_from) {
                let f = u64::from_le_bytes(f);
                let n = first_non_digit(f);
                let after = line.get(fs + n).copied().unwrap_or(b' ');
                if n < 8 && after | 0x20 != b'e' {
                    let int = swar8((w << (8 * (8 - p))) | (ZEROS >> (8 * p)));
                    let frac = if n == 0 {
                        0
                    } else {
                        swar8((f << (8 * (8 - n))) | (ZEROS >> (8 * n)))
                    };
                    let m = int * POW10_U64[n] + frac;
                    // m < 10^15 < 2^53: exact as i64 → f64, and the quotient correctly rounded.
                    let v = (m as i64) as f64 / POW10[n];
                    return Some((v.copysign(sign), fs + n));
                }
            }
        }
    }
    fast_f64_general(line, i, sign)
}

/// Index (0..=8) of the first byte of `w` (lowest first) that is not an ASCII digit.
#[inline(always)]
fn first_non_digit(w: u64) -> usize {
    (non_digits(w).trailing_zeros() / 8) as usize
}

/// 10^k as `i64`, k ≤ 9 (nanosecond scales).
const POW10_I64: [i64; 10] = [
    1,
    10,
    100,
    1_000,
    10_000,
    100_000,
    1_000_000,
    10_000_000,
    100_000_000,
    1_000_000_000,
];

/// The eight bytes at `b[i..]` (lowest first), if there are eight.
#[inline(always)]
fn load8(b: &[u8], i: usize) -> Option<u64> {
    let w: [u8; 8] = b.get(i..i.checked_add(8)?)?.try_into().ok()?;
    Some(u64::from_le_bytes(w))
}

/// Eight ASCII digits (first digit in the lowest byte; zero bytes count as `0`) as a number:
/// three multiply-shift steps (2, then 4, then 8 digits per lane).
#[inline(always)]
fn eight_digits(v: u64) -> u64 {
    let v = ((v & 0x0F0F_0F0F_0F0F_0F0F).wrapping_mul(2561)) >> 8;
    let v = ((v & 0x00FF_00FF_00FF_00FF).wrapping_mul(6_553_601)) >> 16;
    ((v & 0x0000_FFFF_0000_FFFF).wrapping_mul(42_949_672_960_001)) >> 32
}

/// The value of the `k` (1..=8) low bytes of `w`, which the caller knows are digits.
#[inline(always)]
fn low_digits(w: u64, k: usize) -> u64 {
    eight_digits(w << (8 * (8 - k)))
}

/// Non-digit flags of `w`: bit 7 of each byte that is not an ASCII digit. Byte-wise
/// x = b − '0' (as xor) ≥ 10; carries only leave bytes that are already non-digits, so the
/// lowest flagged byte is exact (a flag above a non-digit may be spurious).
#[inline(always)]
fn non_digits(w: u64) -> u64 {
    let x = w ^ ZEROS;
    (x.wrapping_add(0x7676_7676_7676_7676) | x) & HIGHS
}

/// The eight bytes that end at `b[e]` (exclusive), lowest first; bytes before the start of
/// `b` read as zero.
#[inline(always)]
fn load8_ending_at(b: &[u8], e: usize) -> Option<u64> {
    match e.checked_sub(8) {
        Some(i) => load8(b, i),
        None => load8(b, 0)?.checked_shl(8 * (8 - e as u32)),
    }
}

/// Fast path of the float cell `b[s..e]` (`e`: its delimiter or the line end) of the shape
/// `(D{1,7}|-D{0,6}).D{1,8}` (the sign takes one of the seven integer places); `None` for
/// any other shape, or when `b` ends within 8 bytes of `s`.
///
/// Both words are loaded from the known bounds, the integer digits from the start and the
/// fraction from the end, so neither waits for the other to be scanned: the cells of a row
/// overlap in the CPU. A `-` is read as a leading `0` digit and applied with `copysign`.
/// The value is `m / 10^n` with `m < 10^15 < 2^53` exact, so the division is correctly
/// rounded: bit-identical to `str::parse::<f64>`.
#[inline(always)]
pub(super) fn float_cell(b: &[u8], s: usize, e: usize) -> Option<f64> {
    let w0 = load8(b, s)?;
    let f = load8_ending_at(b, e)?;
    let neg = w0 as u8 == b'-';
    // '-' ^ 0x1D = '0'.
    let w = w0 ^ (neg as u64 * 0x1D);
    // q: digits before the point (the sign counted as a digit); n: digits after it.
    let q = first_non_digit(w);
    // Leading zeros without `lzcnt` (not in the x86-64 baseline): reverse the bytes.
    let n = (non_digits(f).swap_bytes().trailing_zeros() / 8) as usize;
    if q.wrapping_sub(1) >= 7 || (w >> (8 * q)) as u8 != b'.' || n == 0 || s + q + 1 + n != e {
        return None;
    }
    let frac = f & (!0u64 << (8 * (8 - n)));
    let m = if q + n <= 8 {
        // One conversion: the integer digits moved down next to the fraction's, at the top
        // of a word (measured faster per core on the bench case than converting apart).
        eight_digits(((w << (8 * (8 - q))) >> (8 * n)) | frac)
    } else {
        low_digits(w, q) * POW10_U64[n] + eight_digits(frac)
    };
    let v = (m as i64) as f64 / POW10[n];
    Some(v.copysign(SIGNS[neg as usize]))
}

/// The float cells of a line (`b`, cell starts `starts` as from [`cell_starts`], one more
/// for the line end), run by run into `out`, or `None` when one is not of [`float_cell`]'s
/// shape. Out of line: the loop keeps its constants in registers.
#[inline(never)]
fn float_cells(b: &[u8], starts: &[u32], runs: &[ValRun], out: &mut [f64]) -> Option<()> {
    for r in runs {
        let (c, k, n) = (r.col as usize, r.slot as usize, r.n as usize);
        let bounds = starts.get(c..=c + n)?;
        let slots = out.get_mut(k..k + n)?;
        for (slot, w) in slots.iter_mut().zip(bounds.windows(2)) {
            // `w[1] - 1`: the cell's delimiter or the line end (a start is at least 1 past
            // the line's beginning, so this does not wrap).
            let (s, e) = (w[0] as usize, (w[1] as usize).wrapping_sub(1));
            // The SWAR path takes no cell the SSSE3 one refuses, except when fewer than 16
            // bytes of the buffer follow the cell's start (its last line).
            #[cfg(all(target_arch = "x86_64", target_feature = "ssse3"))]
            let v = super::decimal::float_cell(b, s, e).or_else(|| float_cell(b, s, e))?;
            #[cfg(not(all(target_arch = "x86_64", target_feature = "ssse3")))]
            let v = float_cell(b, s, e)?;
            *slot = v;
        }
    }
    Some(())
}

/// Fast path of a timestamp cell `D{1,7}.D{1,digits}` at `b[i]` (`digits` ≤ 9: decimals of
/// ns per unit): exact integer ns, the end and the byte there. Same value as
/// [`parse_time_ns`] (no rounding is needed when the fraction has at most `digits` digits).
#[inline(always)]
fn time_cell(b: &[u8], i: usize, digits: u32) -> Option<(i64, usize, u8)> {
    let w = load8(b, i)?;
    let p = first_non_digit(w);
    if p.wrapping_sub(1) >= 7 || (w >> (8 * p)) as u8 != b'.' {
        return None;
    }
    let fs = i + p + 1;
    let f = load8(b, fs)?;
    let n = first_non_digit(f);
    let digits = digits as usize;
    if n.wrapping_sub(1) >= 7 || n > digits || digits > 9 {
        return None;
    }
    let whole = low_digits(w, p) as i64;
    let frac = low_digits(f, n) as i64;
    // whole < 10^7, so whole · 10^9 < 2^63.
    let ns = whole * POW10_I64[digits] + frac * POW10_I64[digits - n];
    Some((ns, fs + n, (f >> (8 * n)) as u8))
}

/// Fast path of an unsigned integer cell `D{1,7}` at `b[i]`: value, end, byte there.
#[inline(always)]
fn uint_cell(b: &[u8], i: usize) -> Option<(u32, usize, u8)> {
    let w = load8(b, i)?;
    let n = first_non_digit(w);
    if n.wrapping_sub(1) >= 7 {
        return None;
    }
    // < 10^7 < 2^32.
    Some((low_digits(w, n) as u32, i + n, (w >> (8 * n)) as u8))
}

/// Room after the header's cell count in [`RowParser::starts`]: [`cell_starts`] writes up
/// to 72 entries past the last it has checked against the limit.
const STARTS_SLACK: usize = 72;

/// Bit `i` set where byte `i` of `block` is the delimiter (`splat`: it in every lane): a
/// 16-byte compare and movemask per quarter (SSE2 on x86-64, NEON on aarch64, scalar
/// elsewhere, through `wide`).
#[inline(always)]
fn delimiter_mask(block: &[u8; 64], splat: wide::u8x16) -> u64 {
    let (lanes, _) = block.as_chunks::<16>();
    let mut m = 0u64;
    for (k, lane) in lanes.iter().enumerate() {
        m |= u64::from(wide::u8x16::new(*lane).simd_eq(splat).to_bitmask()) << (16 * k);
    }
    m
}

/// The cell starts of the line `b[..len]` into `starts`: `starts[0] = 0`, `starts[c]` one
/// past the c-th delimiter. Returns the cell count, or `None` when it is over
/// `starts.len() - STARTS_SLACK` (not the header's shape: the caller takes the slow path).
#[inline(always)]
fn cell_starts(b: &[u8], len: usize, d: u8, starts: &mut [u32]) -> Option<usize> {
    let limit = starts.len().checked_sub(STARTS_SLACK)?;
    let line = b.get(..len)?;
    let splat = wide::u8x16::splat(d);
    *starts.first_mut()? = 0;
    let mut n = 1usize;
    let mut base = 0usize;
    while base < len {
        let m = match b.get(base..base + 64) {
            Some(block) => {
                let block: &[u8; 64] = block.try_into().ok()?;
                let m = delimiter_mask(block, splat);
                if len - base < 64 {
                    m & ((1u64 << (len - base)) - 1)
                } else {
                    m
                }
            }
            None => {
                // The buffer ends within 64 bytes: a padded copy (the pad is masked off).
                let mut block = [0u8; 64];
                let rest = &line[base..];
                block[..rest.len()].copy_from_slice(rest);
                delimiter_mask(&block, splat) & ((1u64 << rest.len()) - 1)
            }
        };
        let count = m.count_ones() as usize;
        // Eight positions unconditionally (a row's cells are rarely shorter than 8 bytes),
        // then any others: no branch per delimiter.
        let mut bits = m;
        let first = (base + 1) as u32;
        for slot in starts.get_mut(n..n + 8)? {
            *slot = first + bits.trailing_zeros();
            bits &= bits.wrapping_sub(1);
        }
        if count > 8 {
            for slot in starts.get_mut(n + 8..n + count)? {
                *slot = first + bits.trailing_zeros();
                bits &= bits.wrapping_sub(1);
            }
        }
        n += count;
        if n > limit {
            return None;
        }
        base += 64;
    }
    Some(n)
}

/// Appends a row's cells to a column: a fixed-size copy for the common widths.
#[inline(always)]
fn push_cells(v: &mut Vec<f64>, s: &[f64]) {
    match *s {
        [a, b, c, d, e, f] => v.extend_from_slice(&[a, b, c, d, e, f]),
        [a, b, c, d, e, f, g] => v.extend_from_slice(&[a, b, c, d, e, f, g]),
        _ => v.extend_from_slice(s),
    }
}

#[inline(always)]
fn fast_f64_general(line: &[u8], mut i: usize, sign: f64) -> Option<(f64, usize)> {
    let int_start = i;
    let (mut m, end) = take_digits(line, i, 0);
    i = end;
    let mut digits = i - int_start;
    let mut frac = 0usize;
    if line.get(i) == Some(&b'.') {
        i += 1;
        let fs = i;
        let (m2, end) = take_digits(line, i, m);
        m = m2;
        i = end;
        frac = i - fs;
        digits += frac;
    }
    if digits == 0 || digits > 19 || frac > 22 || m > (1u64 << 53) {
        return None;
    }
    if matches!(line.get(i), Some(b'e' | b'E')) {
        return None;
    }
    let v = (m as i64) as f64 / POW10[frac];
    Some((v.copysign(sign), i))
}

/// Parses a decimal timestamp into integer ns (`digits` = decimals of ns per unit); the
/// fraction is rounded half away from zero at 1 ns.
fn parse_time_ns(cell: &[u8], digits: u32) -> std::result::Result<i64, &'static str> {
    let (neg, body) = match cell.first() {
        Some(b'-') => (true, &cell[1..]),
        Some(b'+') => (false, &cell[1..]),
        _ => (false, cell),
    };
    let (int, frac) = match memchr::memchr(b'.', body) {
        Some(p) => (&body[..p], &body[p + 1..]),
        None => (body, &body[body.len()..]),
    };
    if int.is_empty() && frac.is_empty() {
        return Err("empty timestamp");
    }
    let scale = 10i64.pow(digits);
    let mut whole: i64 = 0;
    for &b in int {
        let d = b.wrapping_sub(b'0');
        if d >= 10 {
            return Err("not a plain decimal number");
        }
        whole = whole
            .checked_mul(10)
            .and_then(|w| w.checked_add(d as i64))
            .ok_or("out of range")?;
    }
    let mut f: i64 = 0;
    let mut round_up = false;
    for (k, &b) in frac.iter().enumerate() {
        let d = b.wrapping_sub(b'0');
        if d >= 10 {
            return Err("not a plain decimal number");
        }
        if (k as u32) < digits {
            f = f * 10 + d as i64;
        } else if k as u32 == digits {
            round_up = d >= 5;
        }
    }
    let kept = (frac.len() as u32).min(digits);
    f *= 10i64.pow(digits - kept);
    let ns = whole
        .checked_mul(scale)
        .and_then(|w| w.checked_add(f + round_up as i64))
        .ok_or("out of range")?;
    Ok(if neg { -ns } else { ns })
}

impl<'p> RowParser<'p> {
    /// A parser of `plan`'s rows with nothing parsed yet.
    fn new(plan: &'p Plan) -> Self {
        RowParser {
            plan,
            // Its vectors grow during the first batch and keep their capacity after that.
            batch: Batch::default(),
            scratch: vec![0.0; plan.width],
            starts: vec![0; plan.columns + STARTS_SLACK],
            part: Part::default(),
            prev_t: None,
            prev_line: 0,
        }
    }

    fn reserve(&mut self, rows: usize) {
        let rows = rows.min(1 << 28);
        let p = self.plan;
        let j = p.joints;
        self.part.t.reserve(rows);
        self.part.q.reserve(rows * j);
        if p.has_qd {
            self.part.qd.reserve(rows * j);
        }
        if p.has_tau {
            self.part.tau.reserve(rows * j);
        }
        if p.tcp.is_some() {
            self.part.rot.reserve(rows);
            self.part.pos.reserve(rows);
        }
        if p.has_do {
            self.part.dout.reserve(rows);
        }
    }

    /// The cell starting at `at` (up to the next delimiter), for messages.
    fn cell(&self, line: &[u8], at: usize) -> String {
        let rest = &line[at.min(line.len())..];
        let end = memchr::memchr(self.plan.delim, rest).unwrap_or(rest.len());
        let s = String::from_utf8_lossy(&rest[..end.min(64)]).into_owned();
        if s.is_empty() {
            "(empty)".into()
        } else {
            format!("`{s}`")
        }
    }

    fn column_count(&self, line: &[u8]) -> usize {
        memchr::memchr_iter(self.plan.delim, line).count() + 1
    }

    fn count_error(&self, line: &[u8], unterminated: bool) -> String {
        let n = self.column_count(line);
        let m = self.plan.columns;
        if unterminated && n < m {
            format!("truncated line: the file ends in the middle of a row ({n} of {m} columns)")
        } else {
            format!("wrong column count: {n} columns, the header has {m}")
        }
    }

    /// Slow path for a float cell: trims spaces (when they are not the delimiter) and hands
    /// the cell to `fast_float2`. Returns the value and the end of the cell.
    #[cold]
    fn slow_f64(
        &self,
        line: &[u8],
        at: usize,
        col: u32,
    ) -> std::result::Result<(f64, usize), String> {
        let rest = &line[at..];
        let end = memchr::memchr(self.plan.delim, rest).unwrap_or(rest.len());
        let mut cell = &rest[..end];
        if self.plan.delim != b' ' && self.plan.delim != b'\t' {
            cell = cell.trim_ascii();
        }
        match fast_float2::parse::<f64, _>(cell) {
            Ok(v) if v.is_finite() => Ok((v, at + end)),
            Ok(_) => Err(format!(
                "column `{}`: non-finite value {}",
                self.plan.names[col as usize],
                self.cell(line, at)
            )),
            Err(_) => Err(format!(
                "column `{}`: cannot parse {} as a number",
                self.plan.names[col as usize],
                self.cell(line, at)
            )),
        }
    }

    /// Parses the line `tail[..len]` (without its `\n`; `tail` runs on to the end of the
    /// buffered data and may be read past the line). Tries [`Self::fast_row`] first; any
    /// line it does not take (other number shapes, wrong cell counts, bad cells) goes
    /// through [`Self::row`], which gives the same values and the messages.
    #[inline(always)]
    fn line_at(
        &mut self,
        tail: &[u8],
        len: usize,
        rel_line: u64,
    ) -> std::result::Result<(), String> {
        let l = match len.checked_sub(1).and_then(|k| tail.get(k)) {
            Some(b'\r') => len - 1,
            _ => len,
        };
        if l > 0
            && let Some((t, dout)) = self.fast_row(tail, l)
        {
            return self.commit(t, dout, rel_line);
        }
        self.row(tail.get(..len).unwrap_or(tail), rel_line, false)
    }

    /// All-or-nothing fast path for one line `b[..len]` (bytes after `len` may be read but
    /// never belong to a cell): every cell must have a fast shape and the cell count must be
    /// the header's. Fills `scratch` and returns the timestamp and digital outputs; `None`
    /// leaves the line to [`Self::row`] (nothing is appended here).
    ///
    /// The cell boundaries come first, from the line's delimiter bitmask; each number is then
    /// parsed from its cell's known bounds and must fill the cell exactly. No cell waits for
    /// the one before it to be parsed, so the CPU overlaps them, and skipped cells cost nothing.
    #[inline(always)]
    fn fast_row(&mut self, b: &[u8], len: usize) -> Option<(i64, u32)> {
        let plan = self.plan;
        let cells = cell_starts(b, len, plan.delim, &mut self.starts)?;
        if cells != plan.columns {
            return None;
        }
        // starts[c + 1] - 1 is the end of cell c: its delimiter, or the line end.
        *self.starts.get_mut(cells)? = len as u32 + 1;
        let starts = self.starts.get(..=cells)?;
        let tc = plan.time_col as usize;
        let (t, e, _) = time_cell(b, *starts.get(tc)? as usize, plan.time_digits)?;
        if e + 1 != *starts.get(tc + 1)? as usize {
            return None;
        }
        let dout = match plan.do_col {
            Some(c) => {
                let c = c as usize;
                let (v, e, _) = uint_cell(b, *starts.get(c)? as usize)?;
                if e + 1 != *starts.get(c + 1)? as usize {
                    return None;
                }
                v
            }
            None => 0,
        };
        float_cells(b, starts, &plan.val_runs, &mut self.scratch)?;
        Some((t, dout))
    }

    /// Parses one line (without its `\n`). `unterminated`: the last line of the file, with no
    /// line end.
    #[inline]
    fn row(
        &mut self,
        line: &[u8],
        rel_line: u64,
        unterminated: bool,
    ) -> std::result::Result<(), String> {
        let line = line.strip_suffix(b"\r").unwrap_or(line);
        if line.is_empty() {
            return Ok(());
        }
        self.row_inner(line, rel_line, unterminated)
            .map_err(|message| {
                // A wrong cell count explains any cell error (a cut-off row ends in a partial cell).
                if self.column_count(line) != self.plan.columns {
                    self.count_error(line, unterminated)
                } else {
                    message
                }
            })
    }

    #[inline(always)]
    fn row_inner(
        &mut self,
        line: &[u8],
        rel_line: u64,
        unterminated: bool,
    ) -> std::result::Result<(), String> {
        let plan = self.plan;
        let d = plan.delim;
        let len = line.len();
        let mut pos = 0usize;
        let mut at_end = false;
        let mut t = 0i64;
        let mut dout = 0u32;
        for (oi, &op) in plan.ops.iter().enumerate() {
            if at_end {
                return Err(self.count_error(line, unterminated));
            }
            match op {
                Op::Val(k) => {
                    let (v, end) = match fast_f64(line, pos) {
                        Some((v, e)) if e == len || line[e] == d => (v, e),
                        _ => self.slow_f64(line, pos, plan.op_col[oi])?,
                    };
                    // `k < width` by construction of the plan.
                    if let Some(s) = self.scratch.get_mut(k as usize) {
                        *s = v;
                    }
                    if end == len {
                        at_end = true;
                    } else {
                        pos = end + 1;
                    }
                }
                Op::Skip(n) => {
                    if oi + 1 == plan.ops.len() {
                        // Trailing columns: only their count matters.
                        if memchr::memchr_iter(d, &line[pos..]).count() + 1 != n as usize {
                            return Err(self.count_error(line, unterminated));
                        }
                        at_end = true;
                    } else {
                        for _ in 0..n {
                            if at_end {
                                return Err(self.count_error(line, unterminated));
                            }
                            match find_byte(line, pos, d) {
                                Some(i) => pos += i + 1,
                                None => at_end = true,
                            }
                        }
                    }
                }
                Op::Time => {
                    let rest = &line[pos..];
                    let end = find_byte(line, pos, d).unwrap_or(rest.len());
                    let cell = rest[..end].trim_ascii();
                    t = parse_time_ns(cell, plan.time_digits).map_err(|why| {
                        format!(
                            "column `{}`: cannot parse {} as a timestamp ({why})",
                            plan.names[plan.op_col[oi] as usize],
                            self.cell(line, pos)
                        )
                    })?;
                    if pos + end == len {
                        at_end = true;
                    } else {
                        pos += end + 1;
                    }
                }
                Op::Do => {
                    let rest = &line[pos..];
                    let end = find_byte(line, pos, d).unwrap_or(rest.len());
                    let cell = rest[..end].trim_ascii();
                    let parsed = std::str::from_utf8(cell)
                        .ok()
                        .and_then(|s| s.parse::<u64>().ok())
                        .and_then(|v| u32::try_from(v).ok());
                    dout = parsed.ok_or_else(|| {
                        format!(
                            "column `{}`: {} is not an unsigned 32-bit integer",
                            plan.names[plan.op_col[oi] as usize],
                            self.cell(line, pos)
                        )
                    })?;
                    if pos + end == len {
                        at_end = true;
                    } else {
                        pos += end + 1;
                    }
                }
            }
        }
        if !at_end {
            return Err(self.count_error(line, unterminated));
        }
        self.commit(t, dout, rel_line)
    }

    /// Checks the row's timestamp against the previous row's and appends the row (the cells
    /// are in `scratch`).
    #[inline(always)]
    fn commit(&mut self, t: i64, dout: u32, rel_line: u64) -> std::result::Result<(), String> {
        let plan = self.plan;
        if let Some(prev) = self.prev_t {
            if t <= prev {
                let what = if t == prev {
                    "duplicate timestamp"
                } else {
                    "timestamp goes backwards"
                };
                return Err(format!(
                    "{what}: {t} ns is not after {prev} ns (the row {} line(s) before)",
                    rel_line - self.prev_line
                ));
            }
        } else {
            self.part.first_row_line = rel_line;
        }
        self.prev_t = Some(t);
        self.prev_line = rel_line;
        self.part.last_row_line = rel_line;

        let j = plan.joints;
        let s = &self.scratch;
        let rows = &mut self.batch;
        rows.t.push(t);
        push_cells(&mut rows.q, &s[..j]);
        let mut k = j;
        if plan.has_qd {
            push_cells(&mut rows.qd, &s[k..k + j]);
            k += j;
        }
        if plan.has_tau {
            push_cells(&mut rows.tau, &s[k..k + j]);
        }
        if let Some((layout, to_mm)) = plan.tcp {
            let cells = &s[plan.tcp_at..plan.tcp_at + layout.cells()];
            let (rot, pos) = tcp_pose(layout, cells)
                .map_err(|why| format!("TCP columns {}: {why}", plan.tcp_names))?;
            rows.rot.push(rot);
            rows.pos
                .push([pos[0] * to_mm, pos[1] * to_mm, pos[2] * to_mm]);
        }
        if plan.has_do {
            rows.dout.push(dout);
        }
        if rows.t.len() >= BATCH_ROWS {
            self.flush();
        }
        Ok(())
    }

    /// Moves the batch's rows into the part's columns.
    #[inline(never)]
    fn flush(&mut self) {
        let (b, p) = (&mut self.batch, &mut self.part);
        p.t.extend_from_slice(&b.t);
        p.q.extend_from_slice(&b.q);
        p.qd.extend_from_slice(&b.qd);
        p.tau.extend_from_slice(&b.tau);
        p.rot.extend_from_slice(&b.rot);
        p.pos.extend_from_slice(&b.pos);
        p.dout.extend_from_slice(&b.dout);
        b.t.clear();
        b.q.clear();
        b.qd.clear();
        b.tau.clear();
        b.rot.clear();
        b.pos.clear();
        b.dout.clear();
    }
}

/// Series coefficients in `t = (θ/2)²`: `cos(θ/2) = Σ COS_SERIES[k]·t^k` and
/// `sin(θ/2)/θ = Σ SINC_SERIES[k]·t^k`, k ≤ 11.
const COS_SERIES: [f64; 12] = half_angle_series(0);
const SINC_SERIES: [f64; 12] = half_angle_series(1);

/// `(-1)^k / (2k + odd)!`, halved for the sine (`sin(θ/2)/θ = ½·sin(θ/2)/(θ/2)`).
const fn half_angle_series(odd: usize) -> [f64; 12] {
    let mut c = [0.0; 12];
    let mut term = if odd == 1 { 0.5 } else { 1.0 };
    let mut k = 0;
    while k < 12 {
        c[k] = term;
        let n = (2 * k + odd + 1) as f64;
        term = -term / (n * (n + 1.0));
        k += 1;
    }
    c
}

/// `Σ c[k]·t^k` in pairs (`c[2j] + c[2j+1]·t`, then Horner in `t²`): half the dependent
/// steps of plain Horner.
#[inline(always)]
fn series(c: &[f64; 12], t: f64) -> f64 {
    let t2 = t * t;
    let mut acc = c[10] + c[11] * t;
    for j in (0..5).rev() {
        acc = acc * t2 + (c[2 * j] + c[2 * j + 1] * t);
    }
    acc
}

/// Unit quaternion `[w, x, y, z]` of a rotation vector (axis · angle, rad); exact at 0 and
/// well conditioned up to and beyond π.
///
/// Up to θ = √10 (> π, so every rotation in its shortest form) the half-angle cosine and
/// `sin(θ/2)/θ` come from their Taylor series in θ² (truncation below 2·10⁻¹⁹): no square
/// root, no `sin`/`cos` call and no branch near 0. Longer vectors use `sin_cos`.
pub fn quaternion_from_rotvec(r: [f64; 3]) -> [f64; 4] {
    let th2 = r[0] * r[0] + r[1] * r[1] + r[2] * r[2];
    if th2 <= 10.0 {
        let t = 0.25 * th2;
        let (w, s) = (series(&COS_SERIES, t), series(&SINC_SERIES, t));
        let q = [w, s * r[0], s * r[1], s * r[2]];
        // |q|² = 1 + ε with ε a few ulps: 1/|q| = 1 − ε/2 + O(ε²), exact to rounding.
        let n2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3];
        let inv = 1.5 - 0.5 * n2;
        [q[0] * inv, q[1] * inv, q[2] * inv, q[3] * inv]
    } else {
        let th = th2.sqrt();
        let (sn, cs) = (0.5 * th).sin_cos();
        let s = sn / th;
        normalize4([cs, s * r[0], s * r[1], s * r[2]])
    }
}

fn normalize4(q: [f64; 4]) -> [f64; 4] {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    [q[0] / n, q[1] / n, q[2] / n, q[3] / n]
}

/// Unit quaternion `[w, x, y, z]` of a row-major 3×3 rotation (Shepperd's method), after
/// checking that it is a proper rotation within `tol`.
pub fn quaternion_from_matrix(r: [[f64; 3]; 3], tol: f64) -> std::result::Result<[f64; 4], String> {
    for i in 0..3 {
        for j in 0..3 {
            let dot: f64 = (0..3).map(|k| r[k][i] * r[k][j]).sum();
            let want = if i == j { 1.0 } else { 0.0 };
            if (dot - want).abs() > tol || dot.is_nan() {
                return Err(format!(
                    "the rotation is not orthonormal (column {i}·column {j} = {dot})"
                ));
            }
        }
    }
    let det = r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
        - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
        + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]);
    if det <= 0.0 {
        return Err(format!("the rotation has determinant {det} (a reflection)"));
    }
    let tr = r[0][0] + r[1][1] + r[2][2];
    let q = if tr >= r[0][0] && tr >= r[1][1] && tr >= r[2][2] {
        let s = 2.0 * (1.0 + tr).sqrt();
        [
            0.25 * s,
            (r[2][1] - r[1][2]) / s,
            (r[0][2] - r[2][0]) / s,
            (r[1][0] - r[0][1]) / s,
        ]
    } else if r[0][0] >= r[1][1] && r[0][0] >= r[2][2] {
        let s = 2.0 * (1.0 + r[0][0] - r[1][1] - r[2][2]).sqrt();
        [
            (r[2][1] - r[1][2]) / s,
            0.25 * s,
            (r[0][1] + r[1][0]) / s,
            (r[0][2] + r[2][0]) / s,
        ]
    } else if r[1][1] >= r[2][2] {
        let s = 2.0 * (1.0 + r[1][1] - r[0][0] - r[2][2]).sqrt();
        [
            (r[0][2] - r[2][0]) / s,
            (r[0][1] + r[1][0]) / s,
            0.25 * s,
            (r[1][2] + r[2][1]) / s,
        ]
    } else {
        let s = 2.0 * (1.0 + r[2][2] - r[0][0] - r[1][1]).sqrt();
        [
            (r[1][0] - r[0][1]) / s,
            (r[0][2] + r[2][0]) / s,
            (r[1][2] + r[2][1]) / s,
            0.25 * s,
        ]
    };
    Ok(normalize4(q))
}

/// Normalises a quaternion `[w, x, y, z]` whose norm must be within 1e-3 of 1.
pub(crate) fn unit_quaternion(q: [f64; 4]) -> std::result::Result<[f64; 4], String> {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    if (n - 1.0).abs() > 1e-3 || n.is_nan() {
        return Err(format!("the quaternion has norm {n}, not 1"));
    }
    Ok([q[0] / n, q[1] / n, q[2] / n, q[3] / n])
}

fn tcp_pose(layout: TcpLayout, c: &[f64]) -> std::result::Result<([f64; 4], [f64; 3]), String> {
    Ok(match layout {
        TcpLayout::RotationVector => (
            quaternion_from_rotvec([c[3], c[4], c[5]]),
            [c[0], c[1], c[2]],
        ),
        TcpLayout::MatrixColumnMajor | TcpLayout::MatrixRowMajor => {
            let at = |r: usize, col: usize| {
                if layout == TcpLayout::MatrixColumnMajor {
                    c[col * 4 + r]
                } else {
                    c[r * 4 + col]
                }
            };
            let bottom = [at(3, 0), at(3, 1), at(3, 2), at(3, 3)];
            if bottom != [0.0, 0.0, 0.0, 1.0] {
                return Err(format!(
                    "the last row of the 4×4 is {bottom:?}, not [0, 0, 0, 1]"
                ));
            }
            let r = [
                [at(0, 0), at(0, 1), at(0, 2)],
                [at(1, 0), at(1, 1), at(1, 2)],
                [at(2, 0), at(2, 1), at(2, 2)],
            ];
            (
                quaternion_from_matrix(r, 1e-4)?,
                [at(0, 3), at(1, 3), at(2, 3)],
            )
        }
        TcpLayout::PositionQuaternionXyzw => (
            unit_quaternion([c[6], c[3], c[4], c[5]])?,
            [c[0], c[1], c[2]],
        ),
        TcpLayout::PositionQuaternionWxyz => (
            unit_quaternion([c[3], c[4], c[5], c[6]])?,
            [c[0], c[1], c[2]],
        ),
    })
}

/// Puts a quaternion column in the one sign convention ([`crate::ingest::stream::canonical_wxyz`]:
/// `w ≥ 0` per sample). NaN entries (missing poses) pass through.
pub(crate) fn canonicalize_rotations(q: &mut [[f64; 4]]) {
    for x in q.iter_mut() {
        *x = crate::ingest::stream::canonical_wxyz(*x);
    }
}

/// Byte offsets splitting `[header_end, len)` into about `parts` ranges at line starts.
fn split_points(path: &Path, header_end: u64, len: u64, parts: usize) -> Result<Vec<u64>> {
    let mut points = vec![header_end];
    let span = len.saturating_sub(header_end);
    let mut file = File::open(path).at(path)?;
    let mut window = vec![0u8; 64 << 10];
    for k in 1..parts as u64 {
        let target = header_end + span * k / parts as u64;
        if target <= *points.last().unwrap_or(&header_end) {
            continue;
        }
        // The first line start at or after `target`: one past the first `\n` at ≥ target − 1.
        let mut at = target - 1;
        file.seek(SeekFrom::Start(at)).at(path)?;
        let found = loop {
            let n = read_some(&mut file, &mut window).at(path)?;
            if n == 0 {
                break None;
            }
            if let Some(i) = memchr::memchr(b'\n', &window[..n]) {
                break Some(at + i as u64 + 1);
            }
            at += n as u64;
        };
        match found {
            Some(p) if p < len && p > *points.last().unwrap_or(&header_end) => points.push(p),
            Some(_) => {}
            None => break,
        }
    }
    points.push(len);
    points.dedup();
    if points.len() < 2 {
        points.push(len);
    }
    Ok(points)
}

/// Reserves `more` in a column the plan fills (left empty otherwise).
fn reserve_if_used<T: bytemuck::Pod>(v: &mut Column<T>, more: usize) {
    if !v.is_empty() {
        v.reserve_exact(more);
    }
}

/// Concatenates parts into the stream, checking time order across part boundaries.
fn assemble(
    path: &Path,
    plan: &Plan,
    parts: Vec<Part>,
) -> std::result::Result<RobotStream, PartError> {
    let mut out = RobotStream {
        source: path.to_path_buf(),
        time_source: Some(TimeSource::Column),
        joint_names: (0..plan.joints).map(|i| format!("q{i}")).collect(),
        ..Default::default()
    };
    let rows: usize = parts.iter().map(|p| p.t.len()).sum();
    let mut first = true;
    let mut line_base = 0u64;
    let mut prev: Option<(i64, u64)> = None;
    for mut p in parts {
        if let (Some((pt, pl)), Some(&t0)) = (prev, p.t.first())
            && t0 <= pt
        {
            let what = if t0 == pt {
                "duplicate timestamp"
            } else {
                "timestamp goes backwards"
            };
            let line = line_base + p.first_row_line;
            return Err(PartError {
                rel_line: line,
                message: format!(
                    "{what}: {t0} ns is not after {pt} ns (the row {} line(s) before)",
                    line - pl
                ),
            });
        }
        if let Some(&tl) = p.t.last() {
            prev = Some((tl, line_base + p.last_row_line));
        }
        line_base += p.lines;
        if first {
            // The first part's columns become the stream's. `read_parallel` sized them for
            // the whole file, so only the later parts are copied in (a short estimate costs
            // one more copy of the first part here).
            first = false;
            let rest = rows - p.t.len();
            let j = plan.joints;
            out.t_dev_ns = std::mem::take(&mut p.t);
            out.q_rad = std::mem::take(&mut p.q);
            out.qd_rad_s = std::mem::take(&mut p.qd);
            out.tau_nm = std::mem::take(&mut p.tau);
            out.tcp_rotation_wxyz = std::mem::take(&mut p.rot);
            out.tcp_translation_mm = std::mem::take(&mut p.pos);
            out.digital_out = std::mem::take(&mut p.dout);
            if rest > 0 {
                out.t_dev_ns.reserve_exact(rest);
                out.q_rad.reserve_exact(rest * j);
                reserve_if_used(&mut out.qd_rad_s, rest * j);
                reserve_if_used(&mut out.tau_nm, rest * j);
                reserve_if_used(&mut out.tcp_rotation_wxyz, rest);
                reserve_if_used(&mut out.tcp_translation_mm, rest);
                reserve_if_used(&mut out.digital_out, rest);
            }
        } else {
            out.t_dev_ns.extend_from_slice(&p.t);
            out.q_rad.extend_from_slice(&p.q);
            out.qd_rad_s.extend_from_slice(&p.qd);
            out.tau_nm.extend_from_slice(&p.tau);
            out.tcp_rotation_wxyz.extend_from_slice(&p.rot);
            out.tcp_translation_mm.extend_from_slice(&p.pos);
            out.digital_out.extend_from_slice(&p.dout);
        }
    }
    canonicalize_rotations(&mut out.tcp_rotation_wxyz);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    fn fixture() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/tiny")
    }

    fn write(dir: &tempfile::TempDir, name: &str, text: &str) -> PathBuf {
        let p = dir.path().join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    const UR_HEADER: &str = "timestamp actual_q_0 actual_q_1 actual_q_2 actual_q_3 actual_q_4 actual_q_5 actual_qd_0 actual_qd_1 actual_qd_2 actual_qd_3 actual_qd_4 actual_qd_5 target_moment_0 target_moment_1 target_moment_2 target_moment_3 target_moment_4 target_moment_5 actual_TCP_pose_0 actual_TCP_pose_1 actual_TCP_pose_2 actual_TCP_pose_3 actual_TCP_pose_4 actual_TCP_pose_5 actual_digital_output_bits robot_mode";

    fn ur_row(t: &str, x: f64) -> String {
        let mut s = t.to_string();
        for i in 0..24 {
            s.push_str(&format!(" {:.7}", x + i as f64 * 0.01));
        }
        s.push_str(" 1 7");
        s
    }

    #[test]
    fn fixture_reads_with_truth_sample_count() {
        let case = fixture();
        let truth = crate::synth::read_truth(&case).unwrap();
        let s = RtdeCsvReader::ur_rtde()
            .read(&case.join("robot/rtde.csv"))
            .unwrap();
        assert_eq!(s.len(), truth.robot.samples);
        assert_eq!(s.joints(), 6);
        assert_eq!(s.time_source, Some(TimeSource::Column));
        assert_eq!(s.t_dev_ns[0], truth.robot.first_device_ns);
        for (k, t) in s.t_dev_ns.iter().enumerate() {
            assert_eq!(
                *t,
                truth.robot.first_device_ns + k as i64 * truth.robot.period_ns
            );
        }
        assert_eq!(s.q_rad.len(), 6 * s.len());
        assert_eq!(s.qd_rad_s.len(), 6 * s.len());
        assert_eq!(s.tau_nm.len(), 6 * s.len());
        assert_eq!(s.tcp_rotation_wxyz.len(), s.len());
        assert_eq!(s.digital_out.len(), s.len());
        // First row of the fixture.
        assert!((s.q(0)[0] - 0.5855601).abs() < 1e-15);
        assert!((s.tau_nm[0] - 0.0442133).abs() < 1e-15);
        assert!((s.tcp_translation_mm[0][0] - 421.3178).abs() < 1e-9);
        assert!(s.digital_out.contains(&1));
        // Sequential and parallel agree exactly.
        let r = RtdeCsvReader::ur_rtde();
        let p = r.read_parallel(&case.join("robot/rtde.csv"), 7).unwrap();
        assert_eq!(p, s);
        // Unit tests map columns from 64 KiB: both reads filled huge-page maps.
        #[cfg(target_os = "linux")]
        assert!(s.q_rad.is_mapped() && p.q_rad.is_mapped() && p.tcp_rotation_wxyz.is_mapped());
    }

    #[test]
    fn a_blank_first_row_does_not_inflate_the_column_estimate() {
        // Columns are sized from the first data line; a blank one is a valid line and must
        // not make the estimate one row per byte.
        let dir = tempfile::tempdir().unwrap();
        let mut text = format!("{UR_HEADER}\n\r\n");
        for k in 0..3000 {
            text.push_str(&ur_row(&format!("{}.{:03}", 10 + k / 1000, k % 1000), 0.25));
            text.push('\n');
        }
        let p = write(&dir, "rtde.csv", &text);
        let r = RtdeCsvReader::ur_rtde();
        for s in [
            r.read_sequential(&p).unwrap(),
            r.read_parallel(&p, 3).unwrap(),
        ] {
            assert_eq!(s.len(), 3000);
            let bytes = s.q_rad.capacity() * 8;
            assert!(
                bytes < 2 * text.len(),
                "{bytes} bytes of q for a {} B file",
                text.len()
            );
        }
    }

    #[test]
    fn timestamps_are_exact_integers() {
        assert_eq!(parse_time_ns(b"48212.281000", 9), Ok(48_212_281_000_000));
        assert_eq!(
            parse_time_ns(b"1772441227.123456789", 9),
            Ok(1_772_441_227_123_456_789)
        );
        assert_eq!(parse_time_ns(b"0.0000000015", 9), Ok(2));
        assert_eq!(parse_time_ns(b"-1.5", 9), Ok(-1_500_000_000));
        assert_eq!(parse_time_ns(b"12", 9), Ok(12_000_000_000));
        assert_eq!(parse_time_ns(b"12.", 9), Ok(12_000_000_000));
        assert_eq!(parse_time_ns(b"1234", 6), Ok(1_234_000_000));
        assert_eq!(parse_time_ns(b"1.5", 0), Ok(2));
        assert!(parse_time_ns(b"1e3", 9).is_err());
        assert!(parse_time_ns(b"", 9).is_err());
        assert!(parse_time_ns(b"99999999999999999999", 9).is_err());
        assert!(parse_time_ns(b"9999999999.5", 9).is_err());
    }

    #[test]
    fn fast_float_path_matches_std() {
        for s in [
            "0.5855601",
            "-1.5011202",
            "0",
            "-0.0000000",
            "123456789.1234567",
            "1.5e-3",
            "1e5",
            "12345678901234567890.5",
            "0.1",
            "3.14159265358979",
            "-7",
            ".5",
            "5.",
        ] {
            let want: f64 = s.parse().unwrap();
            let got = match fast_f64(s.as_bytes(), 0) {
                Some((v, e)) if e == s.len() => v,
                _ => fast_float2::parse(s).unwrap(),
            };
            assert_eq!(got.to_bits(), want.to_bits(), "{s}");
        }
    }

    /// A random number cell: sign (none, `-`, `+`), 0–19 integer digits, optional `.` and
    /// 0–19 fraction digits, optional exponent.
    fn random_cell(rng: &mut u64) -> String {
        let mut next = || {
            *rng ^= *rng << 13;
            *rng ^= *rng >> 7;
            *rng ^= *rng << 17;
            *rng
        };
        let mut c = String::new();
        match next() % 4 {
            0 => c.push('-'),
            1 if next() % 4 == 0 => c.push('+'),
            _ => {}
        }
        // Favour the common shapes but cover 0–19 digits on both sides.
        let int_digits = if next() % 2 == 0 {
            1 + next() % 2
        } else {
            next() % 20
        };
        for _ in 0..int_digits {
            c.push((b'0' + (next() % 10) as u8) as char);
        }
        if next() % 8 != 0 {
            c.push('.');
            let frac_digits = if next() % 2 == 0 {
                6 + next() % 3
            } else {
                next() % 20
            };
            for _ in 0..frac_digits {
                c.push((b'0' + (next() % 10) as u8) as char);
            }
        }
        if next() % 10 == 0 {
            c.push(if next() % 2 == 0 { 'e' } else { 'E' });
            if next() % 2 == 0 {
                c.push('-');
            }
            c.push_str(&(next() % 30).to_string());
        }
        c
    }

    #[test]
    fn fast_cells_match_std() {
        let mut rng = 0x2545_F491_4F6C_DD1Du64;
        let mut taken = 0;
        for _ in 0..200_000 {
            let cell = random_cell(&mut rng);
            let want = cell.parse::<f64>().ok();
            for tail in [" 1.0 2.0 3.0 4.0 5.0 6.0 7.0 8.0", "\r\n", "\n"] {
                let text = format!("{cell}{tail}{}", " ".repeat(40));
                if let Some(v) = float_cell(text.as_bytes(), 0, cell.len()) {
                    taken += 1;
                    let want = want.unwrap_or_else(|| panic!("{cell:?} taken but not std"));
                    assert_eq!(v.to_bits(), want.to_bits(), "{cell:?}");
                }
                // The cell with the next byte (a delimiter, `\r` or `\n`) inside it: refused.
                assert_eq!(
                    float_cell(text.as_bytes(), 0, cell.len() + 1),
                    None,
                    "{cell:?}"
                );
            }
            // Timestamps and integers.
            let text = format!("{cell} {}", " ".repeat(40));
            if let Some((ns, e, _)) = time_cell(text.as_bytes(), 0, 9)
                && e == cell.len()
            {
                assert_eq!(Ok(ns), parse_time_ns(cell.as_bytes(), 9), "{cell:?}");
            }
            if let Some((v, e, _)) = uint_cell(text.as_bytes(), 0)
                && e == cell.len()
            {
                assert_eq!(Ok(v as u64), cell.parse::<u64>(), "{cell:?}");
            }
        }
        assert!(taken > 50_000, "{taken}");
    }

    #[test]
    fn random_shapes_through_the_reader_match_std() {
        // Rows of random cells (many shapes, some CRLF, some trailing empty cells are *not*
        // used: every cell is a number) through both paths of the reader.
        let mut map = ColumnMap::ur_rtde();
        map.q = Columns::Pattern("q_{i}".into());
        map.qd = None;
        map.tau = None;
        map.tcp = None;
        map.digital_out = None;
        let mut rng = 0x9E37_79B9_7F4A_7C15u64;
        let mut text = String::from("timestamp skip q_0 q_1 q_2 q_3 q_4 q_5 last\n");
        let mut want = Vec::new();
        let mut row = 0;
        while row < 3000 {
            let cells: Vec<String> = (0..6).map(|_| random_cell(&mut rng)).collect();
            let vals: Vec<f64> = match cells.iter().map(|c| c.parse::<f64>()).collect() {
                Ok(v) => v,
                Err(_) => continue,
            };
            if vals.iter().any(|v| !v.is_finite()) {
                continue;
            }
            let skip = random_cell(&mut rng);
            let end = if row % 7 == 0 { "\r\n" } else { "\n" };
            text += &format!(
                "{}.{:06} {skip} {} {}{end}",
                100 + row,
                row % 1000,
                cells.join(" "),
                row % 3
            );
            want.extend(vals);
            row += 1;
        }
        let dir = tempfile::tempdir().unwrap();
        let p = write(&dir, "shapes.csv", &text);
        let r = RtdeCsvReader::new(map);
        for s in [
            r.read_sequential(&p).unwrap(),
            r.read_parallel(&p, 5).unwrap(),
        ] {
            assert_eq!(s.len(), 3000);
            let got: Vec<u64> = s.q_rad.iter().map(|v| v.to_bits()).collect();
            let exp: Vec<u64> = want.iter().map(|v| v.to_bits()).collect();
            assert_eq!(got, exp);
            assert_eq!(s.t_dev_ns[1], 101_000_001_000);
        }
    }

    #[test]
    fn swar_helpers_match_scalar() {
        let mut rng = 0x9E37_79B9_7F4A_7C15u64;
        let alphabet = b"0123456789.-, e/:";
        for _ in 0..20_000 {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            let len = (rng % 24) as usize;
            let s: Vec<u8> = (0..len)
                .map(|k| {
                    let r = rng.rotate_left(k as u32 * 5);
                    if r.is_multiple_of(3) {
                        alphabet[(r >> 8) as usize % alphabet.len()]
                    } else {
                        b'0' + (r >> 16) as u8 % 10
                    }
                })
                .collect();
            for i in 0..=s.len() {
                let end = i + s[i..].iter().take_while(|b| b.is_ascii_digit()).count();
                let want = s[i..end].iter().fold(7u64, |m, &b| {
                    m.wrapping_mul(10).wrapping_add((b - b'0') as u64)
                });
                assert_eq!(
                    take_digits(&s, i, 7),
                    (want, end),
                    "{:?} at {i}",
                    String::from_utf8_lossy(&s)
                );
                for d in [b',', b' ', b'.'] {
                    let want = s[i..].iter().position(|&b| b == d);
                    assert_eq!(find_byte(&s, i, d), want);
                }
            }
        }
    }

    #[test]
    fn cell_starts_match_a_scan() {
        // Lines of 0..300 bytes with sparse to dense delimiters, parsed with and without
        // bytes after the line (the padded last block), against a byte-by-byte scan.
        let mut rng = 0x2545_F491_4F6C_DD1Du64;
        for round in 0..4000 {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            let len = (rng % 300) as usize;
            let density = 1 + (rng >> 20) % 12;
            let d = [b' ', b',', b'\t', 0u8][round % 4];
            let mut b: Vec<u8> = (0..len + 80)
                .map(|k| {
                    let r = rng.rotate_left(k as u32 % 64).wrapping_mul(k as u64 + 1);
                    if r.is_multiple_of(density) {
                        d
                    } else {
                        b'0' + (r >> 7) as u8 % 10
                    }
                })
                .collect();
            let want: Vec<u32> = std::iter::once(0)
                .chain((0..len).filter(|&i| b[i] == d).map(|i| i as u32 + 1))
                .collect();
            let columns = want.len();
            for tail in [true, false] {
                if !tail {
                    b.truncate(len);
                }
                let mut starts = vec![u32::MAX; columns + STARTS_SLACK];
                assert_eq!(cell_starts(&b, len, d, &mut starts), Some(columns));
                assert_eq!(&starts[..columns], &want[..]);
                if columns > 1 {
                    // One cell more than the limit allows: refused, never out of bounds.
                    let mut short = vec![0u32; columns - 1 + STARTS_SLACK];
                    assert_eq!(cell_starts(&b, len, d, &mut short), None);
                }
            }
        }
    }

    #[test]
    fn fast_path_agrees_with_the_slow_path_on_mutated_lines() {
        // Real rows of the fixture, each mutated (a byte dropped, inserted or replaced, a
        // delimiter doubled, the line cut), through `line_at` (fast path, then slow) and
        // through `row` (slow only): the same values to the bit, or the same error.
        let text = std::fs::read_to_string(fixture().join("robot/rtde.csv")).unwrap();
        let mut lines = text.lines();
        let header = lines.next().unwrap();
        let plan = Plan::new(&ColumnMap::ur_rtde(), header.as_bytes()).unwrap();
        let rows: Vec<&str> = lines.take(300).collect();
        let parser = || RowParser::new(&plan);
        let columns = |p: &Part| -> Vec<u64> {
            let mut v: Vec<u64> = p.t.iter().map(|&t| t as u64).collect();
            for c in [&p.q, &p.qd, &p.tau] {
                v.extend(c.iter().map(|x| x.to_bits()));
            }
            v.extend(p.rot.iter().flatten().map(|x| x.to_bits()));
            v.extend(p.pos.iter().flatten().map(|x| x.to_bits()));
            v.extend(p.dout.iter().map(|&d| d as u64));
            v
        };
        let alphabet = b"0123456789.- e\rx";
        let mut rng = 0x1234_5678_9ABC_DEF1u64;
        let (mut fast_ok, mut errors) = (0, 0);
        for (k, row) in rows.iter().enumerate() {
            for m in 0..12 {
                rng ^= rng << 13;
                rng ^= rng >> 7;
                rng ^= rng << 17;
                let mut line = row.as_bytes().to_vec();
                let at = (rng >> 8) as usize % line.len();
                let c = alphabet[(rng >> 40) as usize % alphabet.len()];
                match m % 6 {
                    0 => {}
                    1 => {
                        line.remove(at);
                    }
                    2 => line.insert(at, c),
                    3 => line[at] = c,
                    4 => {
                        if let Some(d) = line[at..].iter().position(|&b| b == b' ') {
                            line.insert(at + d, b' ');
                        }
                    }
                    _ => line.truncate(at),
                }
                // The buffer runs on into the next row, as in `parse_range`.
                let next = rows[(k + 1) % rows.len()];
                let mut buf = line.clone();
                buf.push(b'\n');
                buf.extend_from_slice(next.as_bytes());
                let (mut a, mut b) = (parser(), parser());
                let ra = a.line_at(&buf, line.len(), 7);
                let rb = b.row(&line, 7, false);
                a.flush();
                b.flush();
                assert_eq!(
                    ra,
                    rb,
                    "line {k} mutation {m}: {:?}",
                    String::from_utf8_lossy(&line)
                );
                assert_eq!(columns(&a.part), columns(&b.part), "line {k} mutation {m}");
                if rb.is_ok() && !line.is_empty() {
                    fast_ok += 1;
                } else {
                    errors += 1;
                }
            }
        }
        assert!(
            fast_ok > 300 && errors > 300,
            "{fast_ok} parsed, {errors} refused"
        );
    }

    #[test]
    fn rotation_vectors_near_zero_and_pi() {
        let q = quaternion_from_rotvec([0.0, 0.0, 0.0]);
        assert_eq!(q, [1.0, 0.0, 0.0, 0.0]);
        let q = quaternion_from_rotvec([1e-9, 0.0, 0.0]);
        assert!((q[1] - 5e-10).abs() < 1e-20 && (q[0] - 1.0).abs() < 1e-15);
        let pi = std::f64::consts::PI;
        let q = quaternion_from_rotvec([0.0, 0.0, pi]);
        assert!(q[0].abs() < 1e-15 && (q[3] - 1.0).abs() < 1e-15);
        // Crossing π: the rotation vector flips; both quaternions are put in the one sign
        // convention (w ≥ 0) and stay the same rotation, 2·10⁻³ rad apart.
        let mut col = vec![
            quaternion_from_rotvec([0.0, 0.0, pi - 1e-3]),
            quaternion_from_rotvec([0.0, 0.0, -(pi - 1e-3)]),
        ];
        canonicalize_rotations(&mut col);
        assert!(col.iter().all(|q| q[0] >= 0.0));
        let dot: f64 = (0..4).map(|i| col[0][i] * col[1][i]).sum();
        assert!(dot.abs() > 0.999);
        // The series agrees with `sin_cos` to a few ulps over the whole series range, and
        // meets it at the √10 switch.
        let mut worst = 0.0f64;
        for i in 0..=20_000 {
            let th = 10f64.sqrt() * i as f64 / 20_000.0 * if i % 2 == 0 { 1.0 } else { -1.0 };
            let axis = [0.48, -0.6, 0.64]; // unit
            let r = [axis[0] * th, axis[1] * th, axis[2] * th];
            let (sn, cs) = (0.5 * th).sin_cos();
            let want = [cs, sn * axis[0], sn * axis[1], sn * axis[2]];
            let got = quaternion_from_rotvec(r);
            for k in 0..4 {
                worst = worst.max((got[k] - want[k]).abs());
            }
        }
        assert!(worst < 1e-15, "series vs sin_cos: {worst:e}");
        // θ² = 10 exactly takes the series; the next vector up takes `sin_cos`.
        let below = quaternion_from_rotvec([1.0, 3.0, 0.0]);
        let above = quaternion_from_rotvec([1.0, f64::from_bits(3f64.to_bits() + 1), 0.0]);
        for k in 0..4 {
            assert!(
                (below[k] - above[k]).abs() < 2e-15,
                "{below:?} vs {above:?}"
            );
        }
        // Matrix path agrees with the rotation vector path.
        let v = [0.3, -0.2, 2.9];
        let r = crate::synth::kinematics::rotation_from_rotvec(&nalgebra::Vector3::from(v));
        let m = r.to_rotation_matrix();
        let mm = [
            [m[(0, 0)], m[(0, 1)], m[(0, 2)]],
            [m[(1, 0)], m[(1, 1)], m[(1, 2)]],
            [m[(2, 0)], m[(2, 1)], m[(2, 2)]],
        ];
        let a = quaternion_from_matrix(mm, 1e-9).unwrap();
        let b = quaternion_from_rotvec(v);
        let dot: f64 = (0..4).map(|i| a[i] * b[i]).sum();
        assert!((dot.abs() - 1.0).abs() < 1e-12);
        assert!(
            quaternion_from_matrix([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]], 1e-6)
                .is_err()
        );
    }

    fn err_of(text: &str) -> String {
        let dir = tempfile::tempdir().unwrap();
        let p = write(&dir, "bad.csv", text);
        let seq = RtdeCsvReader::ur_rtde()
            .read_sequential(&p)
            .unwrap_err()
            .to_string();
        let par = RtdeCsvReader::ur_rtde()
            .read_parallel(&p, 3)
            .unwrap_err()
            .to_string();
        assert_eq!(seq, par, "sequential and parallel report the same error");
        assert!(seq.contains("bad.csv"), "{seq}");
        seq
    }

    #[test]
    fn bad_csvs_name_file_line_and_problem() {
        let good = vec![
            UR_HEADER.to_string(),
            ur_row("10.000000", 0.1),
            ur_row("10.002000", 0.2),
            ur_row("10.004000", 0.3),
        ];
        let join = |rows: &[String]| rows.join("\n") + "\n";
        let dir = tempfile::tempdir().unwrap();
        let ok = RtdeCsvReader::ur_rtde()
            .read(&write(&dir, "ok.csv", &join(&good)))
            .unwrap();
        assert_eq!(ok.len(), 3);
        assert_eq!(
            ok.t_dev_ns,
            [10_000_000_000, 10_002_000_000, 10_004_000_000]
        );
        assert_eq!(ok.digital_out, [1, 1, 1]);
        // No final newline is fine when the row is complete.
        let ok2 = RtdeCsvReader::ur_rtde()
            .read(&write(&dir, "ok2.csv", join(&good).trim_end()))
            .unwrap();
        assert_eq!(
            ok2,
            RobotStream {
                source: ok2.source.clone(),
                ..ok.clone()
            }
        );
        // CRLF is fine too.
        let crlf = good.join("\r\n") + "\r\n";
        assert_eq!(
            RtdeCsvReader::ur_rtde()
                .read(&write(&dir, "crlf.csv", &crlf))
                .unwrap()
                .len(),
            3
        );

        // Truncated last line (the file ends mid-row).
        let mut rows = good.clone();
        rows.push(ur_row("10.006000", 0.4)[..60].to_string());
        let e = err_of(&rows.join("\n"));
        assert!(e.contains(":5:") && e.contains("truncated line"), "{e}");

        // Wrong column count in the middle.
        let mut rows = good.clone();
        rows[2] = format!("{} 9", rows[2]);
        let e = err_of(&join(&rows));
        assert!(
            e.contains(":3:") && e.contains("wrong column count: 28 columns, the header has 27"),
            "{e}"
        );
        let mut rows = good.clone();
        rows[2] = rows[2][..50].to_string();
        let e = err_of(&join(&rows));
        assert!(e.contains(":3:") && e.contains("wrong column count"), "{e}");

        // Unparsable number, named by column.
        let mut rows = good.clone();
        rows[3] = rows[3].replacen("0.3100000", "0.31x0000", 1);
        let e = err_of(&join(&rows));
        assert!(
            e.contains(":4:") && e.contains("actual_q_1") && e.contains("`0.31x0000`"),
            "{e}"
        );
        let mut rows = good.clone();
        rows[1] = rows[1].replacen(" 0.1000000", " nan", 1);
        let e = err_of(&join(&rows));
        assert!(
            e.contains(":2:") && e.contains("actual_q_0") && e.contains("non-finite"),
            "{e}"
        );
        let mut rows = good.clone();
        rows[1] = rows[1].replacen("10.000000", "10:00", 1);
        let e = err_of(&join(&rows));
        assert!(e.contains(":2:") && e.contains("timestamp"), "{e}");
        let mut rows = good.clone();
        rows[1] = rows[1].replace(" 1 7", " -1 7");
        let e = err_of(&join(&rows));
        assert!(
            e.contains(":2:") && e.contains("actual_digital_output_bits"),
            "{e}"
        );

        // Missing required column.
        let mut rows = good.clone();
        rows[0] = rows[0].replace("actual_q_3", "actual_qX_3");
        let e = err_of(&join(&rows));
        assert!(
            e.contains(":1:") && e.contains("missing required column `actual_q_3`"),
            "{e}"
        );
        let mut rows = good.clone();
        rows[0] = rows[0].replace("timestamp", "time");
        let e = err_of(&join(&rows));
        assert!(e.contains("missing required column `timestamp`"), "{e}");
        // A comma-separated file under the space-separated preset: the delimiter is named.
        let mut rows = good.clone();
        rows[0] = rows[0].replace(' ', ",");
        let e = err_of(&join(&rows));
        assert!(
            e.contains("missing required column `timestamp`")
                && e.contains("delimited by ','")
                && e.contains("csv_delimiter = \",\""),
            "{e}"
        );
        // An optional group that is partly there.
        let mut rows = good.clone();
        rows[0] = rows[0].replace("actual_TCP_pose_4", "actual_TCP_speed_4");
        let e = err_of(&join(&rows));
        assert!(e.contains("missing column `actual_TCP_pose_4`"), "{e}");

        // Non-monotonic and duplicate timestamps.
        let mut rows = good.clone();
        rows[3] = ur_row("10.001000", 0.3);
        let e = err_of(&join(&rows));
        assert!(e.contains(":4:") && e.contains("goes backwards"), "{e}");
        let mut rows = good.clone();
        rows[3] = ur_row("10.002000", 0.3);
        let e = err_of(&join(&rows));
        assert!(
            e.contains(":4:") && e.contains("duplicate timestamp"),
            "{e}"
        );

        // Empty file, header only.
        let e = err_of("");
        assert!(e.contains("empty"), "{e}");
        let hdr = RtdeCsvReader::ur_rtde()
            .read(&write(&dir, "h.csv", UR_HEADER))
            .unwrap();
        assert!(hdr.is_empty());
        // Garbage bytes never panic.
        for junk in [
            &b"\xff\xfe\n\x00\x01"[..],
            b"\n\n\n",
            b"timestamp\n1\n",
            b" \n \n",
        ] {
            let p = dir.path().join("junk.csv");
            std::fs::write(&p, junk).unwrap();
            let _ = RtdeCsvReader::ur_rtde().read_sequential(&p);
            let _ = RtdeCsvReader::ur_rtde().read_parallel(&p, 4);
        }
    }

    #[test]
    fn cross_part_time_error_has_the_right_line() {
        // Many rows so that the parallel split puts the bad row at a part start.
        let mut rows = vec![UR_HEADER.to_string()];
        for k in 0..400 {
            rows.push(ur_row(&format!("{}.000000", 100 + k), 0.1));
        }
        rows[201] = ur_row("100.000000", 0.1);
        let e = err_of(&(rows.join("\n") + "\n"));
        assert!(e.contains(":202:") && e.contains("goes backwards"), "{e}");
    }

    #[test]
    fn libfranka_round_trip() {
        // A libfranka logToCSV sample: header with ", " (older versions), values with ostream's
        // 6 significant digits, integer ms time.
        let mut header = vec!["time".to_string(), "success_rate".to_string()];
        for g in [
            "state.q",
            "state.q_d",
            "state.dq",
            "state.dq_d",
            "state.tau_J",
            "state.tau_ext_hat_filtered",
            "cmd.q_d",
            "cmd.dq_d",
        ] {
            header.extend((0..7).map(|i| format!("{g}[{i}]")));
        }
        header.extend((0..16).map(|i| format!("cmd.O_T_EE_d[{i}]")));
        header.extend((0..6).map(|i| format!("cmd.O_dP_EE_d[{i}]")));
        header.extend((0..7).map(|i| format!("cmd.tau_J_d[{i}]")));
        let rot =
            crate::synth::kinematics::rotation_from_rotvec(&nalgebra::Vector3::new(2.5, 1.0, -0.4));
        let m = rot.to_rotation_matrix();
        let trans = [0.30712, -0.0123, 0.48695];
        let mut text = header.join(", ") + "\n";
        let mut truth = Vec::new();
        for k in 0..5u64 {
            let q: Vec<f64> = (0..7)
                .map(|i| 0.1 * i as f64 + 0.001 * k as f64 - 0.25)
                .collect();
            let dq: Vec<f64> = (0..7).map(|i| -0.01 * i as f64).collect();
            let tau: Vec<f64> = (0..7).map(|i| 1.5 + i as f64 + k as f64).collect();
            let mut cells = vec![format!("{}", 1_000 + k), "1".to_string()];
            let g = |v: &[f64]| {
                v.iter()
                    .map(|x| format!("{}", (x * 1e6).round() / 1e6))
                    .collect::<Vec<_>>()
            };
            cells.extend(g(&q));
            cells.extend(g(&q));
            cells.extend(g(&dq));
            cells.extend(g(&dq));
            cells.extend(g(&tau));
            cells.extend(g(&[0.0; 7]));
            cells.extend(g(&q));
            cells.extend(g(&dq));
            let mut o = [0.0; 16];
            for c in 0..3 {
                for r in 0..3 {
                    o[c * 4 + r] = m[(r, c)];
                }
                o[12 + c] = trans[c];
            }
            o[15] = 1.0;
            cells.extend(o.iter().map(|x| format!("{x:.6e}")));
            cells.extend(g(&[0.0; 6]));
            cells.extend(g(&[0.0; 7]));
            text += &(cells.join(",") + "\n");
            truth.push((q, dq, tau));
        }
        let dir = tempfile::tempdir().unwrap();
        let p = write(&dir, "franka.csv", &text);
        let s = RtdeCsvReader::new(ColumnMap::libfranka()).read(&p).unwrap();
        assert_eq!(s.joints(), 7);
        assert_eq!(
            s.t_dev_ns,
            [
                1_000_000_000,
                1_001_000_000,
                1_002_000_000,
                1_003_000_000,
                1_004_000_000
            ]
        );
        for (k, (q, dq, tau)) in truth.iter().enumerate() {
            for i in 0..7 {
                assert!((s.q(k)[i] - q[i]).abs() < 1e-6);
                assert!((s.qd_rad_s[k * 7 + i] - dq[i]).abs() < 1e-6);
                assert!((s.tau_nm[k * 7 + i] - tau[i]).abs() < 1e-6);
            }
            let want = rot.quaternion();
            let got = s.tcp_rotation_wxyz[k];
            let dot = got[0] * want.w + got[1] * want.i + got[2] * want.j + got[3] * want.k;
            assert!((dot.abs() - 1.0).abs() < 1e-9, "{got:?}");
            for (got_mm, want_m) in s.tcp_translation_mm[k].iter().zip(trans.iter()) {
                assert!((got_mm - want_m * 1000.0).abs() < 1e-3);
            }
        }
        assert!(s.digital_out.is_empty());
    }

    #[test]
    fn column_map_from_toml() {
        let text = r#"
            delimiter = ";"
            q = ["j1", "j2"]
            tau = "tau_{i}"
            digital_out = "io"
            [time]
            column = "t_us"
            unit = "us"
            [tcp]
            layout = "position_quaternion_xyzw"
            columns = ["x", "y", "z", "qx", "qy", "qz", "qw"]
            unit = "mm"
        "#;
        let map: ColumnMap = toml::from_str(text).unwrap();
        assert_eq!(map.delimiter.byte(), b';');
        assert_eq!(map.time.unit, TimeUnit::Us);
        // Round trip through TOML, and the presets too.
        for m in [map.clone(), ColumnMap::ur_rtde(), ColumnMap::libfranka()] {
            let back: ColumnMap = toml::from_str(&toml::to_string(&m).unwrap()).unwrap();
            assert_eq!(back, m);
        }
        assert!(toml::from_str::<ColumnMap>(&text.replace("\";\"", "\";;\"")).is_err());
        assert!(toml::from_str::<ColumnMap>(&format!("{text}\nextra = 1")).is_err());
        assert!(ColumnMap::preset("kuka").is_err());

        let csv = "t_us;j1;j2;tau_0;tau_1;x;y;z;qx;qy;qz;qw;io\n\
                   1000001;0.5;-0.5;1;2;10;20;30;0;0;0.7071068;0.7071068;3\n\
                   1000002.5;0.6;-0.4;1;2;11;20;30;0;0;0;-1;2\n";
        let dir = tempfile::tempdir().unwrap();
        let s = RtdeCsvReader::new(map)
            .read(&write(&dir, "v.csv", csv))
            .unwrap();
        assert_eq!(s.t_dev_ns, [1_000_001_000, 1_000_002_500]);
        assert_eq!(s.q_rad, [0.5, -0.5, 0.6, -0.4]);
        assert!(s.qd_rad_s.is_empty());
        assert_eq!(s.tau_nm, [1.0, 2.0, 1.0, 2.0]);
        assert_eq!(s.tcp_translation_mm[1], [11.0, 20.0, 30.0]);
        // The one sign convention, per sample: w ≥ 0 (qw = −1 becomes the identity's +1).
        assert!(s.tcp_rotation_wxyz[0][0] > 0.0);
        assert_eq!(s.tcp_rotation_wxyz[1], [1.0, 0.0, 0.0, 0.0]);
        assert_eq!(s.digital_out, [3, 2]);
    }

    #[test]
    fn missing_optional_groups_leave_columns_empty() {
        let csv = "timestamp actual_q_0 actual_q_1 actual_q_2 actual_q_3 actual_q_4 actual_q_5 actual_current_0 actual_current_1 actual_current_2 actual_current_3 actual_current_4 actual_current_5\n\
                   1.0 0 0 0 0 0 0 1 1 1 1 1 1\n";
        let dir = tempfile::tempdir().unwrap();
        let s = RtdeCsvReader::ur_rtde()
            .read(&write(&dir, "q.csv", csv))
            .unwrap();
        assert_eq!(s.len(), 1);
        assert!(s.tau_nm.is_empty() && s.qd_rad_s.is_empty() && s.tcp_rotation_wxyz.is_empty());
        assert!(s.digital_out.is_empty());
    }

    /// CPU time of the calling thread, ns (Linux `schedstat`), to measure per-core speed on a
    /// loaded machine.
    fn thread_cpu_ns() -> Option<u64> {
        let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
        s.split_whitespace().next()?.parse().ok()
    }

    /// `ARTHROCUT_RTDE_BENCH=/path/to/rtde.csv cargo test --release --lib rtde::tests::bench -- --nocapture`
    #[test]
    fn bench_throughput() {
        let Some(p) = std::env::var_os("ARTHROCUT_RTDE_BENCH") else {
            return;
        };
        let p = PathBuf::from(p);
        let size = std::fs::metadata(&p).unwrap().len() as f64;
        let r = RtdeCsvReader::ur_rtde();
        let _ = r.read_sequential(&p).unwrap(); // warm the page cache
        // Machine reference: newline count of the file in memory (memchr), thread CPU time.
        let bytes = std::fs::read(&p).unwrap();
        let mut ref_cpu = f64::INFINITY;
        for _ in 0..5 {
            let c0 = thread_cpu_ns();
            let n = memchr::memchr_iter(b'\n', &bytes).count();
            std::hint::black_box(n);
            if let (Some(a), Some(b)) = (c0, thread_cpu_ns()) {
                ref_cpu = ref_cpu.min((b - a) as f64 * 1e-9);
            }
        }
        println!(
            "machine reference: memchr newline count {:.0} MB/s per core",
            size / 1e6 / ref_cpu
        );
        drop(bytes);
        let mut best = f64::INFINITY;
        let mut best_cpu = f64::INFINITY;
        let mut rows = 0;
        for _ in 0..5 {
            let c0 = thread_cpu_ns();
            let t0 = std::time::Instant::now();
            rows = r.read_sequential(&p).unwrap().len();
            best = best.min(t0.elapsed().as_secs_f64());
            if let (Some(a), Some(b)) = (c0, thread_cpu_ns()) {
                best_cpu = best_cpu.min((b - a) as f64 * 1e-9);
            }
        }
        println!(
            "rtde sequential: {} ({:.1} MB, {rows} rows): wall {best:.3} s = {:.0} MB/s; \
             thread CPU {best_cpu:.3} s = {:.0} MB/s per core",
            p.display(),
            size / 1e6,
            size / 1e6 / best,
            size / 1e6 / best_cpu,
        );
        let parts = rayon::current_num_threads() * 2;
        let mut best = f64::INFINITY;
        for _ in 0..5 {
            let t0 = std::time::Instant::now();
            rows = r.read_parallel(&p, parts).unwrap().len();
            best = best.min(t0.elapsed().as_secs_f64());
        }
        println!(
            "rtde parallel ({} threads, {parts} parts): {rows} rows, wall {best:.3} s = {:.0} MB/s",
            rayon::current_num_threads(),
            size / 1e6 / best
        );
    }
}
#[cfg(test)]
mod exp {
    use super::*;
    #[test]
    fn exp_maps() {
        let Some(p) = std::env::var_os("ARTHROCUT_RTDE_BENCH") else {
            return;
        };
        let p = std::path::PathBuf::from(p);
        let size = std::fs::metadata(&p).unwrap().len() as f64;
        let cpu = || -> u64 {
            std::fs::read_to_string("/proc/thread-self/schedstat")
                .unwrap()
                .split_whitespace()
                .next()
                .unwrap()
                .parse()
                .unwrap()
        };
        let mut maps = vec![];
        let mut m = ColumnMap::ur_rtde();
        m.joints = Some(1);
        m.qd = None;
        m.tau = None;
        m.tcp = None;
        m.digital_out = None;
        maps.push(("t+q0", m.clone()));
        m.joints = Some(6);
        maps.push(("t+q", m.clone()));
        m.qd = ColumnMap::ur_rtde().qd;
        m.tau = ColumnMap::ur_rtde().tau;
        maps.push(("t+q+qd+tau", m.clone()));
        m.tcp = ColumnMap::ur_rtde().tcp;
        maps.push(("+tcp", m.clone()));
        maps.push(("full", ColumnMap::ur_rtde()));
        for (name, m) in maps {
            let r = RtdeCsvReader::new(m);
            let mut best = f64::INFINITY;
            for _ in 0..4 {
                let c0 = cpu();
                let _ = r.read_sequential(&p).unwrap();
                best = best.min((cpu() - c0) as f64 * 1e-9);
            }
            println!("exp {name}: {:.0} MB/s", size / 1e6 / best);
        }
        // Number parsing alone: every numeric cell of the first 50 MB.
        let bytes = std::fs::read(&p).unwrap();
        let body = &bytes[memchr::memchr(b'\n', &bytes).unwrap() + 1
            ..memchr::memrchr(b'\n', &bytes[..50_000_000]).unwrap()];
        let mut cells: Vec<&[u8]> = Vec::new();
        for line in body.split(|&b| b == b'\n') {
            for (k, c) in line.split(|&b| b == b' ').enumerate() {
                if k > 0 && k < 37 {
                    cells.push(c);
                }
            }
        }
        let total: usize = cells.iter().map(|c| c.len() + 1).sum();
        let mut best = f64::INFINITY;
        let mut best2 = f64::INFINITY;
        for _ in 0..4 {
            let c0 = cpu();
            let mut acc = 0.0;
            for c in &cells {
                acc += fast_float2::parse::<f64, _>(c).unwrap();
            }
            std::hint::black_box(acc);
            best = best.min((cpu() - c0) as f64 * 1e-9);
            let c0 = cpu();
            let mut acc = 0.0;
            for c in &cells {
                acc += fast_f64(c, 0).unwrap().0;
            }
            std::hint::black_box(acc);
            best2 = best2.min((cpu() - c0) as f64 * 1e-9);
        }
        println!(
            "exp numbers: {} cells, {:.1} MB: fast_float2 {:.0} MB/s ({:.1} ns/cell), fast_f64 {:.0} MB/s ({:.1} ns/cell)",
            cells.len(),
            total as f64 / 1e6,
            total as f64 / 1e6 / best,
            best * 1e9 / cells.len() as f64,
            total as f64 / 1e6 / best2,
            best2 * 1e9 / cells.len() as f64
        );
    }
}
