//! A resolved case and its intraoperative streams: `case.toml` + files → [`Case`] →
//! [`Streams`], each stream read by the reader its content calls for, in its own clock.

use std::io::Read;
use std::path::{Path, PathBuf};

use serde::Serialize;

use super::case::CaseManifest;
use super::console::{ConsoleEvent, ConsoleLog, read_console};
use super::mcap_robot::McapRobotReader;
use super::ndi::{NdiCsvReader, read_ndi_csv};
use super::rgbd::{RgbdReader, RgbdReport};
use super::rtde::RtdeCsvReader;
use super::stats::StreamStats;
use super::stream::{RgbdIndex, RobotStream, StreamReader, TrackingLog};
use super::tracking_csv::{TrackingCsvReader, read_tracking_csv};
use crate::error::{Error, IoContext, Result};

/// A case folder whose `case.toml` has been read and validated.
#[derive(Debug, Clone)]
pub struct Case {
    /// The case folder.
    pub dir: PathBuf,
    /// Its validated manifest.
    pub manifest: CaseManifest,
}

impl Case {
    /// Opens a case folder: reads and validates `case.toml` and checks that every file it
    /// names exists, before any bulk data is read.
    pub fn open(dir: &Path) -> Result<Case> {
        let manifest = CaseManifest::read(dir)?;
        for (key, rel) in manifest.files.entries() {
            let p = dir.join(rel);
            if std::fs::symlink_metadata(&p).is_err() {
                return Err(Error::invalid(
                    dir.join("case.toml"),
                    format!("files.{key} = {rel:?}: {} does not exist", p.display()),
                ));
            }
        }
        // Containment and file types, before any reader opens a file.
        crate::ingest::case::input_files(dir, &manifest)?;
        Ok(Case {
            dir: dir.to_path_buf(),
            manifest,
        })
    }

    /// Absolute path of a file-map entry.
    pub fn path(&self, rel: &str) -> PathBuf {
        self.dir.join(rel)
    }
}

/// Formats a tracking log can be in, detected from content.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TrackingFormat {
    /// NDI Track CSV export.
    NdiTrackCsv,
    /// The canonical long CSV (`t_ns,frame,tool,status,…`).
    CanonicalCsv,
    /// PLUS toolkit sequence metadata (`.mha`, `.seq.nrrd`).
    PlusSequence,
}

/// Chooses the tracking reader from the first bytes of the file (not from its name).
pub fn detect_tracking_format(path: &Path) -> Result<TrackingFormat> {
    let mut head = [0u8; 64];
    let mut f = std::fs::File::open(path).at(path)?;
    let n = f.read(&mut head).at(path)?;
    let head = &head[..n];
    let head = head.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(head);
    if head.starts_with(b"Tools,") {
        Ok(TrackingFormat::NdiTrackCsv)
    } else if head.starts_with(b"t_ns,") {
        Ok(TrackingFormat::CanonicalCsv)
    } else if head.starts_with(b"ObjectType") || head.starts_with(b"NRRD") {
        Ok(TrackingFormat::PlusSequence)
    } else {
        Err(Error::at_line(
            path,
            1,
            "not a tracking log arthrocut reads: expected an NDI Track CSV header (`Tools,Port …`), \
             the canonical CSV (`t_ns,frame,tool,…`) or a PLUS sequence (`ObjectType = …` / `NRRD…`)",
        ))
    }
}

/// Every intraoperative stream of a case, each in its own device clock.
#[derive(Debug, Clone)]
pub struct Streams {
    /// Optical tracking.
    pub tracking: TrackingLog,
    /// Which reader read it.
    pub tracking_format: TrackingFormat,
    /// Robot controller log (CSV), when the case has one.
    pub robot: Option<RobotStream>,
    /// Robot stream from the ROS 2 recording, when the case has one.
    pub robot_mcap: Option<RobotStream>,
    /// RGB-D index and what reading it found.
    pub rgbd: Option<(RgbdIndex, RgbdReport)>,
    /// Console events.
    pub console: ConsoleLog,
}

/// Reads every stream of `case` (validating each completely) in parallel.
pub fn read_streams(case: &Case) -> Result<Streams> {
    let m = &case.manifest;
    let tracking_path = case.path(&m.files.tracking);
    let ((tracking, robot), (rgbd, console)) = rayon::join(
        || {
            rayon::join(
                || -> Result<(TrackingLog, TrackingFormat)> {
                    let format = detect_tracking_format(&tracking_path)?;
                    let reader = NdiCsvReader {
                        frame_rate_hz: m.clock.tracker_frame_rate_hz,
                        ..Default::default()
                    };
                    let log = match format {
                        TrackingFormat::NdiTrackCsv => read_ndi_csv(&tracking_path, &reader)?,
                        TrackingFormat::CanonicalCsv => {
                            read_tracking_csv(&tracking_path, &TrackingCsvReader::default())?
                        }
                        TrackingFormat::PlusSequence => {
                            super::plus::read_plus_sequence(&tracking_path, &Default::default())?
                        }
                    };
                    Ok((log, format))
                },
                || -> Result<Option<RobotStream>> {
                    let Some(rel) = &m.files.robot_csv else {
                        return Ok(None);
                    };
                    let mut reader = match m.robot.csv_format.as_str() {
                        "ur_rtde" => RtdeCsvReader::ur_rtde(),
                        "libfranka" => RtdeCsvReader::new(super::rtde::ColumnMap::libfranka()),
                        other => {
                            return Err(Error::invalid(
                                case.path("case.toml"),
                                format!(
                                    "robot.csv_format = {other:?}: expected \"ur_rtde\" or \"libfranka\""
                                ),
                            ));
                        }
                    };
                    if let Some(d) = &m.robot.csv_delimiter {
                        reader.column_map.delimiter = super::rtde::Delimiter::try_from(d.clone())
                            .map_err(|e| {
                            Error::invalid(
                                case.path("case.toml"),
                                format!("robot.csv_delimiter: {e}"),
                            )
                        })?;
                    }
                    reader.read(&case.path(rel)).map(Some)
                },
            )
        },
        || {
            rayon::join(
                || -> Result<Option<(RgbdIndex, RgbdReport)>> {
                    let Some(rel) = &m.files.rgbd else {
                        return Ok(None);
                    };
                    RgbdReader::default()
                        .read_with_report(&case.path(rel))
                        .map(Some)
                },
                || -> Result<(ConsoleLog, Option<RobotStream>)> {
                    let console = read_console(&case.path(&m.files.console))?;
                    let robot_mcap = match (&m.files.robot_mcap, &m.mcap) {
                        (Some(rel), Some(topics)) => {
                            Some(McapRobotReader::new(topics.clone()).read(&case.path(rel))?)
                        }
                        (Some(_), None) => {
                            return Err(Error::invalid(
                                case.path("case.toml"),
                                "files.robot_mcap is set but the [mcap] table (joint_states, tcp_pose topics) is missing",
                            ));
                        }
                        (None, _) => None,
                    };
                    Ok((console, robot_mcap))
                },
            )
        },
    );
    let (tracking, tracking_format) = tracking?;
    let (console, robot_mcap) = console?;
    let streams = Streams {
        tracking,
        tracking_format,
        robot: robot?,
        robot_mcap,
        rgbd: rgbd?,
        console,
    };
    check_units(&streams)?;
    Ok(streams)
}

/// Nearest a tracked marker can be to an optical tracker, mm: NDI Polaris and Vega measure
/// from about 0.5 m, so a median distance under this is not millimetres (it is metres).
pub const MIN_MARKER_DISTANCE_MM: f64 = 50.0;
/// Largest joint angle a revolute arm reports, rad: UR and Franka joints turn at most ±2π
/// (±360°); more is a log in degrees.
pub const MAX_JOINT_RAD: f64 = std::f64::consts::TAU + 0.1;

/// Refuses values no device means: tracker translations in metres (every tool's median
/// distance to the camera under [`MIN_MARKER_DISTANCE_MM`]) and joint angles in degrees
/// (any |q| over [`MAX_JOINT_RAD`]). Either would give plausible-looking, wrong samples.
pub fn check_units(streams: &Streams) -> Result<()> {
    let mut medians = Vec::new();
    for tool in &streams.tracking.tools {
        let mut d: Vec<f64> = tool
            .translation_mm
            .iter()
            .zip(&tool.status)
            .filter(|(_, s)| **s == super::stream::PoseStatus::Ok)
            .map(|(t, _)| (t[0] * t[0] + t[1] * t[1] + t[2] * t[2]).sqrt())
            .filter(|v| v.is_finite())
            .collect();
        if d.is_empty() {
            continue;
        }
        let mid = d.len() / 2;
        d.select_nth_unstable_by(mid, f64::total_cmp);
        medians.push((tool.name.as_str(), d[mid]));
    }
    if !medians.is_empty() && medians.iter().all(|(_, m)| *m < MIN_MARKER_DISTANCE_MM) {
        let list: Vec<String> = medians.iter().map(|(n, m)| format!("{n} {m:.3}")).collect();
        return Err(Error::invalid(
            &streams.tracking.source,
            format!(
                "tracked markers lie a median {} from the camera: under {MIN_MARKER_DISTANCE_MM} mm, \
                 which no optical tracker measures; the translations look like metres, and \
                 arthrocut reads millimetres (convert the export)",
                list.join(", ")
            ),
        ));
    }
    for robot in [&streams.robot, &streams.robot_mcap].into_iter().flatten() {
        let j = robot.joints().max(1);
        if let Some((k, q)) = robot
            .q_rad
            .iter()
            .enumerate()
            .find(|(_, q)| q.abs() > MAX_JOINT_RAD)
        {
            let joint = robot
                .joint_names
                .get(k % j)
                .cloned()
                .unwrap_or_else(|| format!("joint {}", k % j));
            return Err(Error::at_record(
                &robot.source,
                format!("sample {}", k / j),
                format!(
                    "{joint} = {q}: beyond ±2π rad, which no revolute arm joint reaches; the log \
                     looks like degrees, and arthrocut reads radians"
                ),
            ));
        }
    }
    Ok(())
}

impl Streams {
    /// Per-stream statistics, in a fixed order.
    pub fn stats(&self) -> Vec<StreamStats> {
        let mut out = Vec::new();
        for tool in &self.tracking.tools {
            let mut s = StreamStats::from_times(format!("tracker/{}", tool.name), &tool.t_dev_ns)
                .with_statuses(tool.status.iter().copied());
            let counter_gaps = tool.counter.windows(2).filter(|w| w[1] > w[0] + 1).count();
            if counter_gaps > 0 {
                s.notes.push(format!("{counter_gaps} frame-counter gaps"));
            }
            s.notes.push(format!(
                "{:.2} % of samples without a pose",
                s.percent_not_ok()
            ));
            out.push(s);
        }
        for (name, robot) in [("robot/csv", &self.robot), ("robot/mcap", &self.robot_mcap)] {
            if let Some(r) = robot {
                let mut s = StreamStats::from_times(name, &r.t_dev_ns);
                s.notes.push(format!("{} joints", r.joints()));
                out.push(s);
            }
        }
        if let Some((index, report)) = &self.rgbd {
            let t: Vec<i64> = index.frames.iter().map(|f| f.t_dev_ns).collect();
            let mut s = StreamStats::from_times("rgbd", &t);
            s.notes.push(format!(
                "{} dropped frames in {} gaps",
                report.dropped_frames,
                index.dropped.len()
            ));
            if report.wraps > 0 {
                s.notes
                    .push(format!("frame counter wrapped {} times", report.wraps));
            }
            out.push(s);
        }
        let t: Vec<i64> = self.console.events.iter().map(|e| e.t_ns).collect();
        let mut s = StreamStats::from_times("console", &t);
        let commands = self
            .console
            .events
            .iter()
            .filter(|e| matches!(e.event, ConsoleEvent::Command(_)))
            .count();
        s.notes.push(format!("{commands} motion commands"));
        for (kind, n) in &self.console.unknown_types {
            s.notes.push(format!(
                "{n} events of unknown type {kind:?} (kept, not interpreted)"
            ));
        }
        out.push(s);
        out
    }
}
