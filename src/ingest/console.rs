//! The console event log (`docs/case-format.md` §9, `schemas/console-event.schema.json`):
//! one JSON object per line on the reference clock, read line by line into typed
//! [`ConsoleEvent`]s.
//!
//! Free text never leaves this module: a note keeps only its length, an event of an unknown
//! type keeps only its type name, and error messages do not quote note text or the payload
//! of unknown events.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};

use serde::Serialize;
use serde_json::{Map, Value};

use crate::error::{Error, IoContext, Result};
use crate::ingest::case::{Bone, PLANE_IDS};
use crate::ingest::stream::StreamReader;

/// Longest console line accepted, bytes.
pub const MAX_LINE_BYTES: u64 = 1 << 20;

/// Why a `MOVE` is made.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum MovePurpose {
    /// Backing the blade out of a finished cut.
    Retract,
}

/// The frame a command's `target_mm` is in.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TargetFrame {
    /// The bone's CT frame, LPS mm (the contract's default).
    #[default]
    Ct,
    /// The robot base frame, mm (what robot consoles log): put into the bone's CT frame at
    /// the command's grid step with the aligned bone pose and the registration.
    Base,
}

impl TargetFrame {
    fn is_ct(&self) -> bool {
        *self == TargetFrame::Ct
    }
}

/// A motion command sent to the robot (the action ground truth). Plane ids are one of
/// [`PLANE_IDS`]; `target_mm` is the blade target in the bone's CT frame, LPS mm, unless
/// `frame` says the robot base frame.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "command", rename_all = "SCREAMING_SNAKE_CASE")]
pub enum Command {
    /// `MOVE`: free motion (stand-off, retract, park).
    Move {
        /// Bone whose CT frame `target_mm` is in.
        bone: Bone,
        /// Blade target, CT LPS mm.
        target_mm: [f64; 3],
        /// Plane the motion belongs to; `None` outside any resection (parking).
        plane: Option<&'static str>,
        /// Why the move is made, when the console says.
        purpose: Option<MovePurpose>,
        /// Frame of `target_mm`.
        #[serde(skip_serializing_if = "TargetFrame::is_ct")]
        frame: TargetFrame,
    },
    /// `ALIGN`: bring the blade onto a plane.
    Align {
        /// Bone whose CT frame `target_mm` is in.
        bone: Bone,
        /// Plane aligned to.
        plane: &'static str,
        /// Blade target, CT LPS mm.
        target_mm: [f64; 3],
        /// Frame of `target_mm`.
        #[serde(skip_serializing_if = "TargetFrame::is_ct")]
        frame: TargetFrame,
    },
    /// `CUT`: feed the saw along a plane.
    Cut {
        /// Bone whose CT frame `target_mm` is in.
        bone: Bone,
        /// Plane cut.
        plane: &'static str,
        /// Planned saw travel, mm (> 0).
        depth_mm: f64,
        /// Blade target at the end of the cut, CT LPS mm.
        target_mm: [f64; 3],
        /// Frame of `target_mm`.
        #[serde(skip_serializing_if = "TargetFrame::is_ct")]
        frame: TargetFrame,
    },
}

impl Command {
    /// The verb as written in the log: `MOVE`, `ALIGN` or `CUT`.
    pub fn verb(&self) -> &'static str {
        match self {
            Command::Move { .. } => "MOVE",
            Command::Align { .. } => "ALIGN",
            Command::Cut { .. } => "CUT",
        }
    }

    /// The bone whose CT frame the target is in.
    pub fn bone(&self) -> Bone {
        match self {
            Command::Move { bone, .. }
            | Command::Align { bone, .. }
            | Command::Cut { bone, .. } => *bone,
        }
    }

    /// The plane the command works on, if any.
    pub fn plane(&self) -> Option<&'static str> {
        match self {
            Command::Move { plane, .. } => *plane,
            Command::Align { plane, .. } | Command::Cut { plane, .. } => Some(plane),
        }
    }

    /// The blade target, mm in [`Command::frame`].
    pub fn target_mm(&self) -> [f64; 3] {
        match self {
            Command::Move { target_mm, .. }
            | Command::Align { target_mm, .. }
            | Command::Cut { target_mm, .. } => *target_mm,
        }
    }

    /// The frame of the target.
    pub fn frame(&self) -> TargetFrame {
        match self {
            Command::Move { frame, .. }
            | Command::Align { frame, .. }
            | Command::Cut { frame, .. } => *frame,
        }
    }

    /// The same command with its target replaced by `target_mm` in the bone's CT frame.
    pub fn in_ct(&self, target_ct_mm: [f64; 3]) -> Command {
        let mut c = self.clone();
        match &mut c {
            Command::Move {
                target_mm, frame, ..
            }
            | Command::Align {
                target_mm, frame, ..
            }
            | Command::Cut {
                target_mm, frame, ..
            } => {
                *target_mm = target_ct_mm;
                *frame = TargetFrame::Ct;
            }
        }
        c
    }
}

/// One console event, typed. Nothing here holds free text.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum ConsoleEvent {
    /// The console opened the case.
    CaseStart {
        /// Console software and version, e.g. `ArthroConsole 4.2.1`.
        software: String,
        /// Pseudonymous case id (`[A-Za-z0-9_-]{1,64}`).
        case_id: String,
        /// The host's Unix time at this event's `t_ns`, ns, when the console logs it: relates
        /// a console on a monotonic clock (`clock.console_clock = "monotonic"`) to host
        /// arrival times, which are Unix time.
        #[serde(skip_serializing_if = "Option::is_none")]
        unix_ns: Option<i64>,
    },
    /// The console closed the case.
    CaseEnd,
    /// Work on a plane begins.
    PhaseStart {
        /// Phase name, `<plane id>_resection`.
        phase: String,
        /// The plane of the phase (one of [`PLANE_IDS`]).
        plane: &'static str,
    },
    /// Work on a plane ends.
    PhaseEnd {
        /// Phase name, `<plane id>_resection`.
        phase: String,
        /// The plane of the phase (one of [`PLANE_IDS`]).
        plane: &'static str,
    },
    /// The console received NDI tracker frame `frame` (`sync` with `source: tracker`).
    SyncTracker {
        /// NDI frame counter.
        frame: u64,
    },
    /// The console set a robot digital output (`sync` with `source: robot`).
    SyncRobot {
        /// Output name, `digital_out_<0-7>`.
        signal: String,
        /// New value, 0 or 1.
        value: u8,
    },
    /// A motion command.
    Command(Command),
    /// A free-text note. The text may hold PHI, so only its length is kept.
    Note {
        /// Length of the text, in Unicode scalar values.
        chars: usize,
    },
    /// An event of a type this contract does not know; its payload is dropped.
    Unknown {
        /// The `type` value.
        kind: String,
    },
}

impl ConsoleEvent {
    /// The `type` value this event had in the log.
    pub fn kind(&self) -> &str {
        match self {
            ConsoleEvent::CaseStart { .. } => "case_start",
            ConsoleEvent::CaseEnd => "case_end",
            ConsoleEvent::PhaseStart { .. } => "phase_start",
            ConsoleEvent::PhaseEnd { .. } => "phase_end",
            ConsoleEvent::SyncTracker { .. } | ConsoleEvent::SyncRobot { .. } => "sync",
            ConsoleEvent::Command(_) => "command",
            ConsoleEvent::Note { .. } => "note",
            ConsoleEvent::Unknown { kind } => kind,
        }
    }
}

/// An event with its time, sequence number and line.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TimedEvent {
    /// Reference (console host) clock, Unix ns.
    pub t_ns: i64,
    /// `seq` of the line (0, 1, 2, … in file order).
    pub seq: u64,
    /// 1-based line number in the file.
    pub line: u64,
    /// The event.
    pub event: ConsoleEvent,
}

/// The whole console log.
#[derive(Debug, Clone, PartialEq)]
pub struct ConsoleLog {
    /// File it was read from.
    pub source: PathBuf,
    /// Events in file (= time) order.
    pub events: Vec<TimedEvent>,
    /// Events of unknown type: type name → count. They are also in `events` as
    /// [`ConsoleEvent::Unknown`].
    pub unknown_types: BTreeMap<String, usize>,
}

impl ConsoleLog {
    /// The motion commands, in order.
    pub fn commands(&self) -> impl Iterator<Item = (&TimedEvent, &Command)> {
        self.events.iter().filter_map(|e| match &e.event {
            ConsoleEvent::Command(c) => Some((e, c)),
            _ => None,
        })
    }

    /// Number of events of unknown type.
    pub fn unknown_count(&self) -> usize {
        self.unknown_types.values().sum()
    }
}

/// [`read_console`] as a [`StreamReader`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ConsoleReader;

impl StreamReader for ConsoleReader {
    type Output = ConsoleLog;

    fn read(&self, path: &Path) -> Result<ConsoleLog> {
        read_console(path)
    }
}

/// Reads `console.jsonl` line by line. Blank lines are skipped. Every other line must be a
/// JSON object with integer `t_ns`, `seq` (0, 1, 2, … consecutive) and a string `type`; a
/// known type must have exactly its fields; `t_ns` must not decrease. Unknown types are kept
/// as [`ConsoleEvent::Unknown`] and counted. Errors name the file, the line and the problem.
pub fn read_console(path: &Path) -> Result<ConsoleLog> {
    let file = File::open(path).at(path)?;
    read_console_from(BufReader::new(file), path)
}

/// [`read_console`] from any buffered reader; `path` is used in messages and as `source`.
pub fn read_console_from(mut reader: impl BufRead, path: &Path) -> Result<ConsoleLog> {
    let mut log = ConsoleLog {
        source: path.to_path_buf(),
        events: Vec::new(),
        unknown_types: BTreeMap::new(),
    };
    let mut buf = Vec::new();
    let mut line = 0u64;
    loop {
        buf.clear();
        let n = (&mut reader)
            .take(MAX_LINE_BYTES + 1)
            .read_until(b'\n', &mut buf)
            .at(path)?;
        if n == 0 {
            break;
        }
        line += 1;
        let bad = |m: String| Error::at_line(path, line, m);
        if buf.len() as u64 > MAX_LINE_BYTES {
            return Err(bad(format!("line is longer than {MAX_LINE_BYTES} bytes")));
        }
        let text = std::str::from_utf8(&buf).map_err(|_| bad("line is not UTF-8".into()))?;
        let text = if line == 1 {
            text.strip_prefix('\u{feff}').unwrap_or(text)
        } else {
            text
        };
        if text.trim().is_empty() {
            continue;
        }
        let (t_ns, seq, event) = parse_line(text).map_err(bad)?;
        if let Some(prev) = log.events.last()
            && t_ns < prev.t_ns
        {
            return Err(bad(format!(
                "t_ns {t_ns} is before t_ns {} of line {}: events must be in time order",
                prev.t_ns, prev.line
            )));
        }
        let expected = log.events.last().map_or(0, |p| p.seq.saturating_add(1));
        if seq != expected {
            return Err(bad(format!(
                "seq {seq} where {expected} was expected (seq counts 0, 1, 2, … in file order)"
            )));
        }
        if let ConsoleEvent::Unknown { kind } = &event {
            *log.unknown_types.entry(kind.clone()).or_insert(0) += 1;
        }
        log.events.push(TimedEvent {
            t_ns,
            seq,
            line,
            event,
        });
    }
    Ok(log)
}

const COMMON: [&str; 3] = ["t_ns", "seq", "type"];

/// Parses one non-blank line into `(t_ns, seq, event)`; the error is a message without the
/// line number.
fn parse_line(text: &str) -> Result<(i64, u64, ConsoleEvent), String> {
    let value: Value = serde_json::from_str(text).map_err(|e| {
        let mut m = e.to_string();
        if let Some(i) = m.rfind(" at line ") {
            m.truncate(i);
        }
        if e.is_eof() {
            format!("not valid JSON: the line ends early ({m})")
        } else {
            format!("not valid JSON at column {}: {m}", e.column())
        }
    })?;
    let Value::Object(obj) = value else {
        return Err("not a JSON object".into());
    };
    let t_ns = match obj.get("t_ns") {
        None => return Err("missing field `t_ns`".into()),
        Some(v) => v
            .as_i64()
            .ok_or("`t_ns` must be an integer (signed 64-bit ns)")?,
    };
    let seq = match obj.get("seq") {
        None => return Err("missing field `seq`".into()),
        Some(v) => v.as_u64().ok_or("`seq` must be a non-negative integer")?,
    };
    let kind = match obj.get("type") {
        None => return Err("missing field `type`".into()),
        Some(Value::String(s)) if !s.is_empty() => s.as_str(),
        Some(_) => return Err("`type` must be a non-empty string".into()),
    };
    let event = match kind {
        "case_start" => {
            only(&obj, kind, &["software", "case_id", "unix_ns"])?;
            let unix_ns = match obj.get("unix_ns") {
                None => None,
                Some(v) => Some(
                    v.as_i64()
                        .ok_or("case_start: `unix_ns` must be an integer (ns)".to_string())?,
                ),
            };
            let software = string(&obj, kind, "software")?.to_string();
            let case_id = string(&obj, kind, "case_id")?;
            let id_ok = !case_id.is_empty()
                && case_id.len() <= 64
                && case_id
                    .bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_');
            if !id_ok {
                // Not quoted: a malformed id might be a patient identifier.
                return Err(
                    "case_start: `case_id` must be 1–64 characters of [A-Za-z0-9_-]".into(),
                );
            }
            ConsoleEvent::CaseStart {
                software,
                case_id: case_id.to_string(),
                unix_ns,
            }
        }
        "case_end" => {
            only(&obj, kind, &[])?;
            ConsoleEvent::CaseEnd
        }
        "note" => {
            only(&obj, kind, &["text"])?;
            let chars = string(&obj, kind, "text")?.chars().count();
            ConsoleEvent::Note { chars }
        }
        "phase_start" | "phase_end" => {
            only(&obj, kind, &["phase"])?;
            let phase = string(&obj, kind, "phase")?;
            let plane = phase
                .strip_suffix("_resection")
                .and_then(plane_id)
                .ok_or_else(|| {
                    format!(
                        "{kind}: unknown phase {} (expected <plane id>_resection with a plane of {})",
                        short(phase),
                        PLANE_IDS.join(", ")
                    )
                })?;
            let phase = phase.to_string();
            if kind == "phase_start" {
                ConsoleEvent::PhaseStart { phase, plane }
            } else {
                ConsoleEvent::PhaseEnd { phase, plane }
            }
        }
        "sync" => match string(&obj, kind, "source")? {
            "tracker" => {
                only(&obj, "sync (tracker)", &["source", "frame"])?;
                let frame = required(&obj, "sync (tracker)", "frame")?
                    .as_u64()
                    .ok_or("sync (tracker): `frame` must be a non-negative integer")?;
                ConsoleEvent::SyncTracker { frame }
            }
            "robot" => {
                only(&obj, "sync (robot)", &["source", "signal", "value"])?;
                let signal = string(&obj, "sync (robot)", "signal")?;
                let ok = signal
                    .strip_prefix("digital_out_")
                    .is_some_and(|b| b.len() == 1 && (b'0'..=b'7').contains(&b.as_bytes()[0]));
                if !ok {
                    return Err(format!(
                        "sync (robot): `signal` {} must be digital_out_0 … digital_out_7",
                        short(signal)
                    ));
                }
                let value = match required(&obj, "sync (robot)", "value")?.as_u64() {
                    Some(0) => 0,
                    Some(1) => 1,
                    _ => return Err("sync (robot): `value` must be 0 or 1".into()),
                };
                ConsoleEvent::SyncRobot {
                    signal: signal.to_string(),
                    value,
                }
            }
            other => {
                return Err(format!(
                    "sync: unknown `source` {} (expected tracker or robot)",
                    short(other)
                ));
            }
        },
        "command" => ConsoleEvent::Command(command(&obj)?),
        other => ConsoleEvent::Unknown {
            kind: other.to_string(),
        },
    };
    Ok((t_ns, seq, event))
}

fn command(obj: &Map<String, Value>) -> Result<Command, String> {
    only(
        obj,
        "command",
        &[
            "command",
            "bone",
            "target_mm",
            "plane",
            "depth_mm",
            "purpose",
            "frame",
        ],
    )?;
    let verb = string(obj, "command", "command")?;
    let ctx = match verb {
        "MOVE" => "command MOVE",
        "ALIGN" => "command ALIGN",
        "CUT" => "command CUT",
        other => {
            return Err(format!(
                "unknown command verb {} (expected MOVE, ALIGN or CUT)",
                short(other)
            ));
        }
    };
    let bone = match string(obj, ctx, "bone")? {
        "femur" => Bone::Femur,
        "tibia" => Bone::Tibia,
        other => {
            return Err(format!(
                "{ctx}: `bone` {} must be femur or tibia",
                short(other)
            ));
        }
    };
    let target_mm = match required(obj, ctx, "target_mm")? {
        Value::Array(a) if a.len() == 3 => {
            let mut t = [0.0; 3];
            for (slot, v) in t.iter_mut().zip(a) {
                *slot = v
                    .as_f64()
                    .filter(|x| x.is_finite())
                    .ok_or(format!("{ctx}: `target_mm` must hold 3 finite numbers"))?;
            }
            t
        }
        _ => return Err(format!("{ctx}: `target_mm` must be an array of 3 numbers")),
    };
    let frame = match obj.get("frame") {
        None => TargetFrame::Ct,
        Some(Value::String(f)) if f == "ct" => TargetFrame::Ct,
        Some(Value::String(f)) if f == "base" => TargetFrame::Base,
        Some(_) => return Err(format!("{ctx}: `frame` must be \"ct\" or \"base\"")),
    };
    let plane = match obj.get("plane") {
        None => None,
        Some(Value::String(p)) => Some(plane_id(p).ok_or_else(|| {
            format!(
                "{ctx}: unknown plane {} (expected one of {})",
                short(p),
                PLANE_IDS.join(", ")
            )
        })?),
        Some(_) => return Err(format!("{ctx}: `plane` must be a string")),
    };
    let depth_mm = match obj.get("depth_mm") {
        None => None,
        Some(v) => Some(
            v.as_f64()
                .filter(|d| d.is_finite() && *d > 0.0)
                .ok_or(format!("{ctx}: `depth_mm` must be a positive number"))?,
        ),
    };
    let purpose = match obj.get("purpose") {
        None => None,
        Some(Value::String(p)) if p == "retract" => Some(MovePurpose::Retract),
        Some(_) => return Err(format!("{ctx}: `purpose` must be \"retract\"")),
    };
    if verb != "CUT" && depth_mm.is_some() {
        return Err(format!("{ctx}: only CUT carries `depth_mm`"));
    }
    if verb != "MOVE" && purpose.is_some() {
        return Err(format!("{ctx}: only MOVE carries `purpose`"));
    }
    let need_plane = || format!("{ctx}: missing field `plane`");
    Ok(match verb {
        "MOVE" => Command::Move {
            bone,
            target_mm,
            plane,
            purpose,
            frame,
        },
        "ALIGN" => Command::Align {
            bone,
            plane: plane.ok_or_else(need_plane)?,
            target_mm,
            frame,
        },
        _ => Command::Cut {
            bone,
            plane: plane.ok_or_else(need_plane)?,
            depth_mm: depth_mm.ok_or(format!("{ctx}: missing field `depth_mm`"))?,
            target_mm,
            frame,
        },
    })
}

fn plane_id(s: &str) -> Option<&'static str> {
    PLANE_IDS.iter().copied().find(|p| *p == s)
}

/// Rejects any field besides the common ones and `allowed`.
fn only(obj: &Map<String, Value>, ctx: &str, allowed: &[&str]) -> Result<(), String> {
    match obj
        .keys()
        .find(|k| !COMMON.contains(&k.as_str()) && !allowed.contains(&k.as_str()))
    {
        Some(k) => Err(format!("{ctx}: unexpected field {}", short(k))),
        None => Ok(()),
    }
}

fn required<'a>(obj: &'a Map<String, Value>, ctx: &str, key: &str) -> Result<&'a Value, String> {
    obj.get(key)
        .ok_or_else(|| format!("{ctx}: missing field `{key}`"))
}

fn string<'a>(obj: &'a Map<String, Value>, ctx: &str, key: &str) -> Result<&'a str, String> {
    required(obj, ctx, key)?
        .as_str()
        .ok_or_else(|| format!("{ctx}: `{key}` must be a string"))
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

    fn read_str(text: &str) -> Result<ConsoleLog> {
        read_console_from(text.as_bytes(), Path::new("console.jsonl"))
    }

    fn err(text: &str) -> String {
        read_str(text).unwrap_err().to_string()
    }

    #[test]
    fn tiny_fixture_matches_ground_truth() {
        let path = tiny().join("console/console.jsonl");
        let log = read_console(&path).unwrap();
        let actions: Vec<Value> =
            crate::ingest::case::read_json(&tiny().join("ground_truth/actions.json")).unwrap();
        let commands: Vec<_> = log.commands().collect();
        assert_eq!(commands.len(), 25);
        assert_eq!(commands.len(), actions.len());
        for ((e, c), a) in commands.iter().zip(&actions) {
            assert_eq!(c.verb(), a["command"].as_str().unwrap());
            assert_eq!(e.t_ns, a["t_ns"].as_i64().unwrap());
            assert_eq!(c.plane(), a["plane"].as_str());
            let bone = if c.bone() == Bone::Tibia {
                "tibia"
            } else {
                "femur"
            };
            assert_eq!(bone, a["bone"].as_str().unwrap());
            let t: Vec<f64> = a["target_mm"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            assert_eq!(c.target_mm().to_vec(), t);
            match c {
                Command::Cut { depth_mm, .. } => {
                    let d = a["depth_mm"].as_f64().unwrap();
                    assert!((depth_mm - d).abs() <= 0.0005 + 1e-9);
                }
                Command::Move { purpose, .. } => {
                    let retract = a["motion"] == "retract";
                    assert_eq!(purpose.is_some(), retract);
                }
                Command::Align { .. } => {}
            }
        }
        let cut_planes: Vec<&str> = commands
            .iter()
            .filter(|(_, c)| matches!(c, Command::Cut { .. }))
            .map(|(_, c)| c.plane().unwrap())
            .collect();
        let truth_cuts: Vec<&str> = actions
            .iter()
            .filter(|a| a["command"] == "CUT")
            .map(|a| a["plane"].as_str().unwrap())
            .collect();
        assert_eq!(cut_planes, truth_cuts);
        assert_eq!(cut_planes, PLANE_IDS.to_vec());

        // Sync counts: against the raw lines and against the truth's robot syncs.
        let raw: Vec<Value> = std::fs::read_to_string(&path)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert_eq!(raw.len(), log.events.len());
        let raw_count = |src: &str| {
            raw.iter()
                .filter(|v| v["type"] == "sync" && v["source"] == src)
                .count()
        };
        let tracker = log
            .events
            .iter()
            .filter(|e| matches!(e.event, ConsoleEvent::SyncTracker { .. }))
            .count();
        let robot: Vec<u8> = log
            .events
            .iter()
            .filter_map(|e| match e.event {
                ConsoleEvent::SyncRobot { value, .. } => Some(value),
                _ => None,
            })
            .collect();
        assert_eq!(tracker, raw_count("tracker"));
        assert!(tracker > 0);
        assert_eq!(robot.len(), raw_count("robot"));
        let truth = crate::synth::read_truth(&tiny()).unwrap();
        assert_eq!(robot.len(), truth.robot_syncs.len());
        assert!(
            robot
                .iter()
                .zip(&truth.robot_syncs)
                .all(|(v, s)| *v == s.value)
        );

        // Phases: six starts and six ends, in plane order.
        let starts: Vec<&str> = log
            .events
            .iter()
            .filter_map(|e| match &e.event {
                ConsoleEvent::PhaseStart { plane, .. } => Some(*plane),
                _ => None,
            })
            .collect();
        assert_eq!(starts, PLANE_IDS.to_vec());
        assert!(matches!(
            log.events[0].event,
            ConsoleEvent::CaseStart { .. }
        ));
        assert!(matches!(
            log.events.last().unwrap().event,
            ConsoleEvent::CaseEnd
        ));
        assert!(log.unknown_types.is_empty());

        // Notes carry no text: the names in the fixture's note appear nowhere.
        let note = raw.iter().find(|v| v["type"] == "note").unwrap();
        let text = note["text"].as_str().unwrap();
        let notes: Vec<usize> = log
            .events
            .iter()
            .filter_map(|e| match e.event {
                ConsoleEvent::Note { chars } => Some(chars),
                _ => None,
            })
            .collect();
        assert_eq!(notes, vec![text.chars().count()]);
        let dump = format!("{log:?}") + &serde_json::to_string(&log.events).unwrap();
        // The names (DICOM PN style, upper case) and the sentence words must not appear.
        let names: Vec<&str> = text
            .split(|c: char| !c.is_alphanumeric())
            .filter(|w| w.len() > 2 && w.chars().all(|c| c.is_ascii_uppercase()))
            .collect();
        assert!(!names.is_empty());
        for word in names.iter().chain(&["Surgeon", "patient", "confirmed"]) {
            assert!(!dump.contains(word), "note text {word:?} leaked");
        }
    }

    const CUT: &str = r#"{"t_ns":10,"seq":0,"type":"command","command":"CUT","bone":"femur","plane":"tibial","depth_mm":4.5,"target_mm":[1,2,3]}"#;

    #[test]
    fn reads_each_event_kind() {
        let text = [
            r#"{"t_ns":1,"seq":0,"type":"case_start","software":"X 1","case_id":"AC-1"}"#,
            "",
            "   ",
            r#"{"t_ns":2,"seq":1,"type":"note","text":"héllo"}"#,
            r#"{"t_ns":2,"seq":2,"type":"sync","source":"tracker","frame":7}"#,
            r#"{"t_ns":3,"seq":3,"type":"sync","source":"robot","signal":"digital_out_3","value":1}"#,
            r#"{"t_ns":4,"seq":4,"type":"phase_start","phase":"tibial_resection"}"#,
            r#"{"t_ns":5,"seq":5,"type":"command","command":"MOVE","bone":"tibia","target_mm":[1,2,3]}"#,
            r#"{"t_ns":6,"seq":6,"type":"command","command":"ALIGN","bone":"tibia","plane":"tibial","target_mm":[1,2,3.5]}"#,
            r#"{"t_ns":7,"seq":7,"type":"command","command":"MOVE","bone":"tibia","plane":"tibial","purpose":"retract","target_mm":[1,2,3]}"#,
            r#"{"t_ns":8,"seq":8,"type":"phase_end","phase":"tibial_resection"}"#,
            r#"{"t_ns":9,"seq":9,"type":"camera_fault","code":3,"msg":"secret"}"#,
            r#"{"t_ns":9,"seq":10,"type":"camera_fault"}"#,
            r#"{"t_ns":9,"seq":11,"type":"x"}"#,
            r#"{"t_ns":10,"seq":12,"type":"case_end"}"#,
        ]
        .join("\r\n");
        let log = read_str(&text).unwrap();
        assert_eq!(log.events.len(), 13);
        assert_eq!(log.events[1].line, 4);
        assert_eq!(log.events[1].event, ConsoleEvent::Note { chars: 5 });
        assert_eq!(log.events[2].event, ConsoleEvent::SyncTracker { frame: 7 });
        assert_eq!(
            log.events[3].event,
            ConsoleEvent::SyncRobot {
                signal: "digital_out_3".into(),
                value: 1
            }
        );
        assert_eq!(
            log.events[7].event,
            ConsoleEvent::Command(Command::Move {
                bone: Bone::Tibia,
                target_mm: [1.0, 2.0, 3.0],
                plane: Some("tibial"),
                purpose: Some(MovePurpose::Retract),
                frame: TargetFrame::Ct,
            })
        );
        assert_eq!(log.unknown_count(), 3);
        assert_eq!(log.unknown_types["camera_fault"], 2);
        assert_eq!(log.unknown_types["x"], 1);
        assert_eq!(log.events[9].event.kind(), "camera_fault");
        assert_eq!(log.events[8].event.kind(), "phase_end");
        assert!(!format!("{log:?}").contains("secret"));
    }

    #[test]
    fn command_targets_may_be_in_the_robot_base_frame() {
        let text = [
            r#"{"t_ns":1,"seq":0,"type":"command","command":"MOVE","bone":"femur","target_mm":[1,2,3],"frame":"base"}"#,
            r#"{"t_ns":2,"seq":1,"type":"command","command":"CUT","bone":"tibia","plane":"tibial","depth_mm":4,"target_mm":[1,2,3],"frame":"ct"}"#,
        ]
        .join("\n");
        let log = read_str(&text).unwrap();
        let frames: Vec<TargetFrame> = log.commands().map(|(_, c)| c.frame()).collect();
        assert_eq!(frames, [TargetFrame::Base, TargetFrame::Ct]);
        let ConsoleEvent::Command(c) = &log.events[0].event else {
            panic!()
        };
        let ct = c.in_ct([4.0, 5.0, 6.0]);
        assert_eq!(
            (ct.frame(), ct.target_mm()),
            (TargetFrame::Ct, [4.0, 5.0, 6.0])
        );
        assert_eq!((ct.verb(), ct.bone()), ("MOVE", Bone::Femur));
    }

    #[test]
    fn malformed_lines_name_line_and_problem() {
        let ok0 = r#"{"t_ns":5,"seq":0,"type":"case_end"}"#;
        let cases: &[(&str, &str)] = &[
            ("{not json", "not valid JSON"),
            ("[1,2]", "not a JSON object"),
            (r#"{"seq":1,"type":"case_end"}"#, "missing field `t_ns`"),
            (r#"{"t_ns":6,"type":"case_end"}"#, "missing field `seq`"),
            (r#"{"t_ns":6,"seq":1}"#, "missing field `type`"),
            (
                r#"{"t_ns":6.5,"seq":1,"type":"case_end"}"#,
                "`t_ns` must be an integer",
            ),
            (r#"{"t_ns":6,"seq":1,"type":""}"#, "non-empty string"),
            (r#"{"t_ns":6,"seq":2,"type":"case_end"}"#, "seq 2 where 1"),
            (
                r#"{"t_ns":6,"seq":1,"type":"command","command":"CUT","bone":"femur","plane":"tibial","target_mm":[1,2,3]}"#,
                "command CUT: missing field `depth_mm`",
            ),
            (
                r#"{"t_ns":6,"seq":1,"type":"command","command":"SAW","bone":"femur","target_mm":[1,2,3]}"#,
                "unknown command verb \"SAW\"",
            ),
            (
                r#"{"t_ns":6,"seq":1,"type":"command","command":"ALIGN","bone":"femur","plane":"patella","target_mm":[1,2,3]}"#,
                "unknown plane \"patella\"",
            ),
            (
                r#"{"t_ns":6,"seq":1,"type":"command","command":"MOVE","bone":"fibula","target_mm":[1,2,3]}"#,
                "`bone` \"fibula\" must be femur or tibia",
            ),
            (
                r#"{"t_ns":6,"seq":1,"type":"command","command":"MOVE","bone":"femur","target_mm":[1,2,3],"frame":"world"}"#,
                "`frame` must be \"ct\" or \"base\"",
            ),
            (
                r#"{"t_ns":6,"seq":1,"type":"command","command":"MOVE","bone":"femur","target_mm":[1,2]}"#,
                "`target_mm` must be an array of 3",
            ),
            (
                r#"{"t_ns":6,"seq":1,"type":"command","command":"MOVE","bone":"femur","depth_mm":3,"target_mm":[1,2,3]}"#,
                "only CUT carries `depth_mm`",
            ),
            (
                r#"{"t_ns":6,"seq":1,"type":"command","command":"ALIGN","bone":"femur","target_mm":[1,2,3]}"#,
                "command ALIGN: missing field `plane`",
            ),
            (
                r#"{"t_ns":6,"seq":1,"type":"command","command":"CUT","bone":"femur","plane":"tibial","depth_mm":-1,"target_mm":[1,2,3]}"#,
                "`depth_mm` must be a positive number",
            ),
            (
                r#"{"t_ns":6,"seq":1,"type":"note"}"#,
                "note: missing field `text`",
            ),
            (
                r#"{"t_ns":6,"seq":1,"type":"note","text":5}"#,
                "`text` must be a string",
            ),
            (
                r#"{"t_ns":6,"seq":1,"type":"case_end","extra":1}"#,
                "unexpected field \"extra\"",
            ),
            (
                r#"{"t_ns":6,"seq":1,"type":"phase_start","phase":"lunch"}"#,
                "unknown phase",
            ),
            (
                r#"{"t_ns":6,"seq":1,"type":"sync","source":"camera"}"#,
                "unknown `source`",
            ),
            (
                r#"{"t_ns":6,"seq":1,"type":"sync","source":"tracker"}"#,
                "missing field `frame`",
            ),
            (
                r#"{"t_ns":6,"seq":1,"type":"sync","source":"robot","signal":"digital_out_0","value":2}"#,
                "`value` must be 0 or 1",
            ),
            (
                r#"{"t_ns":6,"seq":1,"type":"case_start","software":"X","case_id":"Jane Doe"}"#,
                "`case_id` must be",
            ),
            (
                r#"{"t_ns":4,"seq":1,"type":"case_end"}"#,
                "t_ns 4 is before t_ns 5 of line 1",
            ),
        ];
        for (bad, what) in cases {
            let e = err(&format!("{ok0}\n{bad}\n"));
            assert!(e.starts_with("console.jsonl:2: "), "{bad}: {e}");
            assert!(e.contains(what), "{bad}: {e}");
        }
        // The case id and note text are never quoted back.
        let e =
            err(r#"{"t_ns":6,"seq":0,"type":"case_start","software":"X","case_id":"Jane Doe"}"#);
        assert!(!e.contains("Jane"), "{e}");
        assert!(err("\u{0}\u{ff}").contains("not valid JSON"));
        let invalid_utf8 = read_console_from(&[0xffu8, b'\n'][..], Path::new("c.jsonl"));
        assert!(
            invalid_utf8
                .unwrap_err()
                .to_string()
                .contains("c.jsonl:1: line is not UTF-8")
        );
        assert!(read_str(CUT).is_ok());
    }

    #[test]
    fn reads_a_file_and_reports_missing_ones() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("console.jsonl");
        std::fs::write(
            &p,
            format!("{CUT}\n{{\"t_ns\":9,\"seq\":1,\"type\":\"case_end\"}}\n"),
        )
        .unwrap();
        let e = ConsoleReader.read(&p).unwrap_err().to_string();
        assert!(e.contains("console.jsonl:2: t_ns 9 is before"), "{e}");
        std::fs::write(&p, format!("{CUT}\n")).unwrap();
        let log = ConsoleReader.read(&p).unwrap();
        assert_eq!(log.source, p);
        assert!(read_console(&dir.path().join("none.jsonl")).is_err());
        std::fs::write(&p, "").unwrap();
        assert!(read_console(&p).unwrap().events.is_empty());
    }
}
