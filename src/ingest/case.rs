//! The case folder contract: `case.toml`, `plan.json` and `registration.json` as typed
//! values, with the checks that must pass before any bulk data is touched. The layout is
//! documented in `docs/case-format.md`; the JSON Schemas in `schemas/` say the same.

use std::collections::BTreeMap;
use std::path::{Component, Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{Error, IoContext, Result};
use crate::geom::RigidJson;

/// Version of the case contract this build reads and the generator writes.
pub const CASE_FORMAT_VERSION: u32 = 1;

/// `case.toml`: identity, file map, tool roles and clock hints of one case.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CaseManifest {
    /// Contract version; must equal [`CASE_FORMAT_VERSION`].
    pub format_version: u32,
    /// Pseudonymous case identifier (never a patient identifier): `[A-Za-z0-9_-]{1,64}`.
    pub case_id: String,
    /// Pseudonymous subject key grouping the cases of one patient (both knees, revisions), so
    /// dataset splits never put one patient in two splits. Never written to an output (only a
    /// keyed hash of it); default: the case id.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub subject: Option<String>,
    /// Operated knee.
    pub knee_side: KneeSide,
    /// Where each input lives, relative to the case folder.
    pub files: FileMap,
    /// NDI tool names (as in the `Port …` cells) for each role.
    pub tools: ToolRoles,
    /// Which clock is the reference, and the devices' nominal rates.
    pub clock: ClockHints,
    /// Robot description and log format.
    pub robot: RobotInfo,
    /// Topics of the ROS 2 recording.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mcap: Option<McapTopics>,
    /// Which DICOM series to read when a folder holds several.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub imaging: Option<ImagingChoice>,
}

/// `[imaging]`: the series to read from `files.ct_dicom` and `files.mr_dicom` (default:
/// chosen by rule — the modality, ORIGINAL, magnitude, then the most slices — and reported;
/// a tie is refused).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImagingChoice {
    /// SeriesInstanceUID of the CT series.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ct_series_uid: Option<String>,
    /// Which stack of that series (1-based, as the reader lists them), when it splits.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ct_stack: Option<usize>,
    /// SeriesInstanceUID of the MR series in `files.mr_dicom`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mr_series_uid: Option<String>,
    /// Which stack of the MR series (e.g. the magnitude of an enhanced field-map object).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mr_stack: Option<usize>,
}

/// Left or right knee.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum KneeSide {
    /// Left knee.
    Left,
    /// Right knee.
    Right,
}

/// Paths of the case's inputs, relative to the case folder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileMap {
    /// Folder holding the CT DICOM series (searched recursively).
    pub ct_dicom: Option<String>,
    /// The CT as NIfTI (`.nii` or `.nii.gz`).
    pub ct_nifti: Option<String>,
    /// The MR as NIfTI.
    pub mr_nifti: Option<String>,
    /// Folder holding the MR DICOM series (searched recursively; read by the CT's rules).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mr_dicom: Option<String>,
    /// Surgical plan.
    pub plan: String,
    /// Patient registration and tool calibration.
    pub registration: String,
    /// NDI Track CSV export.
    pub tracking: String,
    /// UR RTDE recorder CSV.
    pub robot_csv: Option<String>,
    /// ROS 2 MCAP recording of the robot.
    pub robot_mcap: Option<String>,
    /// RGB-D folder (`frames.csv`, `intrinsics.json`, images).
    pub rgbd: Option<String>,
    /// Console event log (JSON lines).
    pub console: String,
    /// Follow symbolic links that lead out of the case folder (default false: refused, since
    /// the contract says inputs stay inside the case). Recorded in the case record.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub allow_outside_links: bool,
}

/// NDI tool name for each role.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ToolRoles {
    /// Marker array on the saw end-effector.
    pub end_effector: String,
    /// Marker array pinned to the femur.
    pub femur: String,
    /// Marker array pinned to the tibia.
    pub tibia: String,
}

/// Clock hints and device timing properties: which stream is the reference, the rates
/// devices claim, and the delays the clock fits assume. Every delay has a documented default
/// (docs/case-format.md §2), so a case states only what differs from it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClockHints {
    /// The reference clock: `console` (the host) unless configured otherwise.
    pub reference: String,
    /// What the console's `t_ns` counts: `unix` (default: the host's Unix time, as the
    /// RGB-D and MCAP arrival times) or `monotonic` (the host's monotonic clock; host
    /// arrival times then need the `case_start` event's `unix_ns`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub console_clock: Option<String>,
    /// NDI frame-counter rate (60 Hz for Polaris).
    pub tracker_frame_rate_hz: f64,
    /// Robot controller cycle rate (125 Hz CB3, 500 Hz e-Series).
    pub robot_rate_hz: f64,
    /// Nominal RGB-D capture period; needed only with `files.rgbd`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera_period_ms: Option<f64>,
    /// Least delay between a tracker frame's `Time [sec]` and the console logging its `sync`
    /// event, ms (default 0.4).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tracker_sync_min_delay_ms: Option<f64>,
    /// Delay range `[min, max]` between a console digital-output command and the controller
    /// applying it, ms (default `[0.6, 1.8]`); `[min]` alone when the maximum is unknown.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub robot_output_delay_ms: Option<Vec<f64>>,
    /// Least delay between a robot sample's controller stamp and its host arrival
    /// (`log_time` of an MCAP message), ms (default 0.3).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub robot_arrival_min_delay_ms: Option<f64>,
    /// The robot log's own latency: a row stamped `t` holds the state of `t − latency`, ms
    /// (default 0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub robot_log_latency_ms: Option<f64>,
    /// Least delay between an RGB-D capture and its host arrival, ms (default 4).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera_min_arrival_delay_ms: Option<f64>,
    /// The tracker's latency assumed when no shared event separates it from the tracker
    /// clock's offset (separately logged streams), ms (default 0: the fitted tracker clock
    /// then is the measurement time).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tracker_latency_ms: Option<f64>,
    /// Largest offset between the tracker's and the robot's clocks searched by the
    /// motion-based calibration, s (default 10).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub motion_search_s: Option<f64>,
    /// Tracker noise assumed by the motion-based calibration `[mm, degrees]` (default
    /// `[0.15, 0.05]`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tracker_noise: Option<[f64; 2]>,
    /// Largest clock uncertainty a build accepts without `--accept-uncertain-clocks`, ms
    /// (default 1): the offset's 1 σ plus the skew's over half the stream's span.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_uncertainty_ms: Option<f64>,
}

impl ClockHints {
    /// Hints with a reference and the two nominal rates; every delay at its default.
    pub fn new(reference: &str, tracker_frame_rate_hz: f64, robot_rate_hz: f64) -> Self {
        ClockHints {
            reference: reference.into(),
            console_clock: None,
            tracker_frame_rate_hz,
            robot_rate_hz,
            camera_period_ms: None,
            tracker_sync_min_delay_ms: None,
            robot_output_delay_ms: None,
            robot_arrival_min_delay_ms: None,
            robot_log_latency_ms: None,
            camera_min_arrival_delay_ms: None,
            tracker_latency_ms: None,
            motion_search_s: None,
            tracker_noise: None,
            max_uncertainty_ms: None,
        }
    }

    /// Checks every rate and delay: finite, in its physical range.
    fn validate(&self, path: &Path, has_camera: bool) -> Result<()> {
        let bad = |key: &str, v: f64, want: &str| {
            Err(Error::invalid(
                path,
                format!("clock.{key} = {v} must be {want}"),
            ))
        };
        for (key, v, max) in [
            (
                "tracker_frame_rate_hz",
                self.tracker_frame_rate_hz,
                10_000.0,
            ),
            ("robot_rate_hz", self.robot_rate_hz, 100_000.0),
        ] {
            if !(v.is_finite() && v > 0.0 && v <= max) {
                return bad(key, v, &format!("positive and at most {max}"));
            }
        }
        if let Some(c) = &self.console_clock
            && c != "unix"
            && c != "monotonic"
        {
            return Err(Error::invalid(
                path,
                format!("clock.console_clock = {c:?} must be \"unix\" or \"monotonic\""),
            ));
        }
        match self.camera_period_ms {
            Some(v) if !(v.is_finite() && v > 0.0 && v <= 60_000.0) => {
                return bad("camera_period_ms", v, "positive and at most 60000");
            }
            None if has_camera => {
                return Err(Error::invalid(
                    path,
                    "clock.camera_period_ms is missing: a case with files.rgbd needs the nominal \
                     RGB-D capture period",
                ));
            }
            _ => {}
        }
        let delays = [
            ("tracker_sync_min_delay_ms", self.tracker_sync_min_delay_ms),
            (
                "robot_arrival_min_delay_ms",
                self.robot_arrival_min_delay_ms,
            ),
            ("robot_log_latency_ms", self.robot_log_latency_ms),
            (
                "camera_min_arrival_delay_ms",
                self.camera_min_arrival_delay_ms,
            ),
            ("tracker_latency_ms", self.tracker_latency_ms),
        ];
        for (key, v) in delays {
            if let Some(v) = v
                && !(v.is_finite() && (-1000.0..=1000.0).contains(&v))
            {
                return bad(key, v, "a delay within ±1000 ms");
            }
        }
        if let Some(d) = &self.robot_output_delay_ms {
            let ok = matches!(d.len(), 1 | 2)
                && d.iter()
                    .all(|v| v.is_finite() && (0.0..=1000.0).contains(v))
                && (d.len() == 1 || d[0] <= d[1]);
            if !ok {
                return Err(Error::invalid(
                    path,
                    format!(
                        "clock.robot_output_delay_ms = {d:?} must be [min] or [min, max] in ms, \
                         0 ≤ min ≤ max ≤ 1000"
                    ),
                ));
            }
        }
        for (key, v, lo, hi) in [
            ("motion_search_s", self.motion_search_s, 0.2, 3600.0),
            ("max_uncertainty_ms", self.max_uncertainty_ms, 0.0, 1e6),
        ] {
            if let Some(v) = v
                && !(v.is_finite() && v > lo && v <= hi)
            {
                return bad(key, v, &format!("in ({lo}, {hi}]"));
            }
        }
        if let Some([mm, deg]) = self.tracker_noise
            && !(mm.is_finite()
                && deg.is_finite()
                && mm > 0.0
                && deg > 0.0
                && mm < 100.0
                && deg < 45.0)
        {
            return Err(Error::invalid(
                path,
                format!("clock.tracker_noise = [{mm}, {deg}] must be [mm, degrees], both positive"),
            ));
        }
        Ok(())
    }

    /// Nominal RGB-D capture period, ns (`None` without `camera_period_ms`).
    pub fn camera_period_ns(&self) -> Option<i64> {
        self.camera_period_ms.map(|ms| (ms * 1e6).round() as i64)
    }
}

/// The robot and its log format.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotInfo {
    /// Robot model, e.g. `UR5e`.
    pub model: String,
    /// Layout of `files.robot_csv`: `ur_rtde` or `libfranka`.
    pub csv_format: String,
    /// The CSV's delimiter when it is not the preset's (`ur_rtde`: a space, `libfranka`: a
    /// comma), e.g. `","` for a UR recorder CSV written comma-separated.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub csv_delimiter: Option<String>,
    /// Number of joints.
    pub joints: usize,
}

/// ROS 2 topics chosen for the robot stream.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct McapTopics {
    /// `sensor_msgs/msg/JointState` topic.
    pub joint_states: String,
    /// TCP pose topic: `geometry_msgs/msg/PoseStamped`, `TransformStamped`,
    /// `tf2_msgs/msg/TFMessage`, or Foxglove `foxglove.PoseInFrame`, `FrameTransform`,
    /// `FrameTransforms` (JSON or protobuf).
    pub tcp_pose: String,
    /// `child_frame_id` of the TCP on a TF or Foxglove transform topic (e.g. `tool0`); not
    /// needed for pose topics.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tcp_frame: Option<String>,
}

impl CaseManifest {
    /// Parses `case.toml` text; `path` is used in messages only.
    pub fn from_toml(text: &str, path: &Path) -> Result<Self> {
        let m: CaseManifest = toml::from_str(text).map_err(|e| {
            let line = e
                .span()
                .map(|s| text[..s.start.min(text.len())].matches('\n').count() as u64 + 1);
            match line {
                Some(line) => Error::at_line(path, line, e.message().to_string()),
                None => Error::invalid(path, e.to_string()),
            }
        })?;
        m.validate(path)?;
        Ok(m)
    }

    /// Reads and validates `case.toml` from a case folder.
    pub fn read(case_dir: &Path) -> Result<Self> {
        let path = case_dir.join("case.toml");
        let text = std::fs::read_to_string(&path).at(&path)?;
        Self::from_toml(&text, &path)
    }

    /// Serialises as `case.toml` text.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("case manifest serialises")
    }

    /// Checks the contract beyond what parsing does: version, id, paths, tool names, rates.
    pub fn validate(&self, path: &Path) -> Result<()> {
        if self.format_version != CASE_FORMAT_VERSION {
            return Err(Error::invalid(
                path,
                format!(
                    "format_version = {} is not supported (this build reads {CASE_FORMAT_VERSION})",
                    self.format_version
                ),
            ));
        }
        if let Some(i) = &self.imaging {
            for (what, uid, stack) in [
                ("ct", &i.ct_series_uid, i.ct_stack),
                ("mr", &i.mr_series_uid, i.mr_stack),
            ] {
                match (uid, stack) {
                    (None, Some(_)) => {
                        return Err(Error::invalid(
                            path,
                            format!(
                                "imaging.{what}_stack needs imaging.{what}_series_uid: a stack \
                                 number counts within one series"
                            ),
                        ));
                    }
                    (_, Some(0)) => {
                        return Err(Error::invalid(
                            path,
                            format!("imaging.{what}_stack counts from 1"),
                        ));
                    }
                    _ => {}
                }
            }
        }
        if let Some(s) = &self.subject
            && (s.is_empty() || s.len() > 128 || s.chars().any(char::is_control))
        {
            return Err(Error::invalid(
                path,
                "subject must be 1–128 characters without control characters".to_string(),
            ));
        }
        let id_ok = !self.case_id.is_empty()
            && self.case_id.len() <= 64
            && self
                .case_id
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_');
        if !id_ok {
            return Err(Error::invalid(
                path,
                format!(
                    "case_id {:?} must be 1–64 characters of [A-Za-z0-9_-]",
                    self.case_id
                ),
            ));
        }
        for (key, rel) in self.files.entries() {
            check_relative(rel).map_err(|m| Error::invalid(path, format!("files.{key}: {m}")))?;
        }
        let t = &self.tools;
        for (role, name) in [
            ("end_effector", &t.end_effector),
            ("femur", &t.femur),
            ("tibia", &t.tibia),
        ] {
            if name.trim().is_empty() {
                return Err(Error::invalid(path, format!("tools.{role} is empty")));
            }
        }
        if t.end_effector == t.femur || t.end_effector == t.tibia || t.femur == t.tibia {
            return Err(Error::invalid(
                path,
                "tools: each role needs a different tool name",
            ));
        }
        self.clock.validate(path, self.files.rgbd.is_some())
    }

    /// Absolute path of a file-map entry.
    pub fn resolve(&self, case_dir: &Path, rel: &str) -> PathBuf {
        case_dir.join(rel)
    }
}

impl FileMap {
    /// `(key, relative path)` of every present entry, in a fixed order.
    pub fn entries(&self) -> Vec<(&'static str, &str)> {
        let opt = [
            ("ct_dicom", &self.ct_dicom),
            ("ct_nifti", &self.ct_nifti),
            ("mr_nifti", &self.mr_nifti),
            ("mr_dicom", &self.mr_dicom),
            ("robot_csv", &self.robot_csv),
            ("robot_mcap", &self.robot_mcap),
            ("rgbd", &self.rgbd),
        ];
        let mut v: Vec<(&'static str, &str)> = vec![
            ("plan", self.plan.as_str()),
            ("registration", self.registration.as_str()),
            ("tracking", self.tracking.as_str()),
            ("console", self.console.as_str()),
        ];
        v.extend(
            opt.iter()
                .filter_map(|(k, p)| p.as_deref().map(|p| (*k, p))),
        );
        v
    }
}

/// Every input file the case's contract names, as `(relative path, path)` sorted by the
/// relative path: `case.toml` and each `[files]` entry, and for a folder entry every file
/// below it. Only what the contract names is an input: nothing else in the case folder is
/// read or hashed.
///
/// Each must be a regular file (or folder) inside the case folder: a path through a
/// symbolic link that leads outside it is refused unless `files.allow_outside_links`, a
/// link loop is refused, and FIFOs, devices and sockets are always refused (reading one can
/// block forever or never end).
pub fn input_files(case_dir: &Path, manifest: &CaseManifest) -> Result<Vec<(String, PathBuf)>> {
    let toml = case_dir.join("case.toml");
    let root = std::fs::canonicalize(case_dir).at(case_dir)?;
    let allow = manifest.files.allow_outside_links;
    let inside = |p: &Path, key: &str| -> Result<PathBuf> {
        let real = std::fs::canonicalize(p).at(p)?;
        if !allow && !real.starts_with(&root) {
            return Err(Error::invalid(
                &toml,
                format!(
                    "files.{key}: {} leads out of the case folder (to {}) through a symbolic \
                     link; inputs stay inside the case (or set files.allow_outside_links = true)",
                    p.display(),
                    real.display()
                ),
            ));
        }
        Ok(real)
    };
    let not_regular = |p: &Path, t: std::fs::FileType, key: &str| -> Error {
        let what = if t.is_symlink() {
            "a symbolic link"
        } else {
            "a FIFO, device or socket"
        };
        Error::invalid(
            &toml,
            format!("files.{key}: {} is {what}, not a regular file", p.display()),
        )
    };
    let mut out = vec![("case.toml".to_string(), toml.clone())];
    for (key, rel) in manifest.files.entries() {
        let p = case_dir.join(rel);
        // The entry itself: any link on its way is resolved and checked.
        let real = inside(&p, key)?;
        let meta = std::fs::metadata(&real).at(&p)?;
        if meta.is_file() {
            out.push((rel.trim_start_matches("./").to_string(), p));
            continue;
        }
        if !meta.is_dir() {
            return Err(not_regular(&p, meta.file_type(), key));
        }
        // A folder: every file below it; links inside are checked one by one, and a folder
        // reached twice (a loop) is refused.
        let mut seen = std::collections::BTreeSet::from([real]);
        let mut dirs = vec![(
            p.clone(),
            rel.trim_end_matches('/')
                .trim_start_matches("./")
                .to_string(),
        )];
        while let Some((d, drel)) = dirs.pop() {
            for e in std::fs::read_dir(&d).at(&d)? {
                let e = e.at(&d)?;
                let path = e.path();
                let erel = format!("{drel}/{}", e.file_name().to_string_lossy());
                let mut t = e.file_type().at(&path)?;
                if t.is_symlink() {
                    let real = inside(&path, key)?;
                    t = std::fs::metadata(&real).at(&path)?.file_type();
                    if t.is_dir() && !seen.insert(real) {
                        return Err(Error::invalid(
                            &toml,
                            format!(
                                "files.{key}: {} links back into a folder above it (a loop)",
                                path.display()
                            ),
                        ));
                    }
                }
                if t.is_dir() {
                    dirs.push((path, erel));
                } else if t.is_file() {
                    out.push((erel, path));
                } else {
                    return Err(not_regular(&path, t, key));
                }
            }
        }
    }
    out.sort();
    out.dedup_by(|a, b| a.0 == b.0);
    Ok(out)
}

/// A file-map path must be relative, non-empty and stay inside the case folder.
pub fn check_relative(rel: &str) -> Result<(), String> {
    if rel.is_empty() {
        return Err("path is empty".into());
    }
    if rel.contains('\\') {
        return Err(format!("{rel:?} uses '\\'; write paths with '/'"));
    }
    let p = Path::new(rel);
    for c in p.components() {
        match c {
            Component::Normal(_) | Component::CurDir => {}
            Component::ParentDir => return Err(format!("{rel:?} contains '..'")),
            Component::RootDir | Component::Prefix(_) => {
                return Err(format!(
                    "{rel:?} is absolute; paths are relative to the case folder"
                ));
            }
        }
    }
    Ok(())
}

/// The six planned resections, in the order the generator cuts them (femur first).
pub const PLANE_IDS: [&str; 6] = [
    "distal_femur",
    "anterior_condyle",
    "posterior_condyle",
    "anterior_chamfer",
    "posterior_chamfer",
    "tibial",
];

/// Bone a plane or landmark belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Bone {
    /// Distal femur.
    Femur,
    /// Proximal tibia.
    Tibia,
}

/// `plan.json`: the planned resection planes and landmarks in the CT frame (LPS, mm).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Plan {
    /// Contract version.
    pub format_version: u32,
    /// Frame of every coordinate: always `"CT_LPS_mm"`.
    pub frame: String,
    /// The six planes.
    pub planes: Vec<PlannedPlane>,
    /// Named anatomical landmarks, e.g. `femur_medial_epicondyle`.
    pub landmarks: BTreeMap<String, Landmark>,
}

/// One planned resection plane `{x : normal·x = offset_mm}`; the normal points toward the
/// bone that is removed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlannedPlane {
    /// One of [`PLANE_IDS`].
    pub id: String,
    /// Bone the plane cuts.
    pub bone: Bone,
    /// Unit normal (LPS), toward the resected side.
    pub normal: [f64; 3],
    /// Signed offset: `normal · x` for every point `x` on the plane, mm.
    pub offset_mm: f64,
    /// Planned bone thickness removed, measured along the normal, mm.
    pub resection_mm: f64,
    /// Planned saw travel from the entry point along `cut_direction`, mm.
    pub cut_depth_mm: f64,
    /// Where the blade enters the bone (on the plane), LPS mm.
    pub entry_mm: [f64; 3],
    /// Unit direction of saw travel, in the plane.
    pub cut_direction: [f64; 3],
    /// The resection window: the part of the plane over which the executed cut is scored
    /// (`eval`). Absent in older plans; `eval::PlaneFrame::window_polygon` then derives the
    /// default rectangle (see `docs/case-format.md`, "Resection window").
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub window: Option<ResectionWindow>,
}

/// A resection window: a simple polygon in the plane's own 2-D frame `(u, v)`, mm.
///
/// The frame is right-handed `(u, v, normal)` with its origin at `entry_mm`:
/// `u` = `cut_direction` made orthogonal to `normal` and normalised, `v` = `normal × u`.
/// A point `(u, v)` of the window is `entry_mm + u·û + v·v̂` in CT LPS mm.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResectionWindow {
    /// At least three vertices `[u, v]` (mm) of a simple polygon, in either winding, not
    /// repeating the first vertex at the end.
    pub polygon_mm: Vec<[f64; 2]>,
}

impl ResectionWindow {
    /// Smallest window area accepted, mm².
    pub const MIN_AREA_MM2: f64 = 1.0;

    /// Checks the polygon: at least three finite vertices, area ≥ [`Self::MIN_AREA_MM2`],
    /// and no two non-adjacent edges touching (a simple polygon).
    pub fn check(&self) -> std::result::Result<(), String> {
        let p = &self.polygon_mm;
        if p.len() < 3 {
            return Err(format!(
                "window has {} vertices; at least 3 needed",
                p.len()
            ));
        }
        if !p.iter().flatten().all(|v| v.is_finite()) {
            return Err("window has a vertex that is not a finite number".into());
        }
        let area = polygon_area_mm2(p).abs();
        if area < Self::MIN_AREA_MM2 {
            return Err(format!(
                "window area is {area:.3} mm²; at least {} mm² needed",
                Self::MIN_AREA_MM2
            ));
        }
        let n = p.len();
        for i in 0..n {
            for j in i + 1..n {
                let adjacent = j == i + 1 || (i == 0 && j == n - 1);
                if !adjacent && segments_touch(p[i], p[(i + 1) % n], p[j], p[(j + 1) % n]) {
                    return Err(format!(
                        "window edges {i} and {j} cross: not a simple polygon"
                    ));
                }
            }
        }
        Ok(())
    }
}

/// Signed shoelace area of a polygon (positive when counter-clockwise), mm².
pub fn polygon_area_mm2(p: &[[f64; 2]]) -> f64 {
    let n = p.len();
    (0..n)
        .map(|i| {
            let (a, b) = (p[i], p[(i + 1) % n]);
            a[0] * b[1] - b[0] * a[1]
        })
        .sum::<f64>()
        / 2.0
}

/// Whether the closed segments `a–b` and `c–d` share a point.
fn segments_touch(a: [f64; 2], b: [f64; 2], c: [f64; 2], d: [f64; 2]) -> bool {
    let orient = |p: [f64; 2], q: [f64; 2], r: [f64; 2]| {
        let v = (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0]);
        if v > 0.0 {
            1
        } else if v < 0.0 {
            -1
        } else {
            0
        }
    };
    let on = |p: [f64; 2], q: [f64; 2], r: [f64; 2]| {
        r[0] >= p[0].min(q[0])
            && r[0] <= p[0].max(q[0])
            && r[1] >= p[1].min(q[1])
            && r[1] <= p[1].max(q[1])
    };
    let (o1, o2, o3, o4) = (
        orient(a, b, c),
        orient(a, b, d),
        orient(c, d, a),
        orient(c, d, b),
    );
    (o1 != o2 && o3 != o4)
        || (o1 == 0 && on(a, b, c))
        || (o2 == 0 && on(a, b, d))
        || (o3 == 0 && on(c, d, a))
        || (o4 == 0 && on(c, d, b))
}

/// An anatomical landmark.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Landmark {
    /// Bone the landmark is on.
    pub bone: Bone,
    /// Position, LPS mm.
    pub position_mm: [f64; 3],
}

/// `registration.json`: intraoperative registration and calibrations.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Registration {
    /// Contract version.
    pub format_version: u32,
    /// CT (LPS mm) → femur marker frame.
    pub femur_marker_from_ct: RegisteredTransform,
    /// CT (LPS mm) → tibia marker frame.
    pub tibia_marker_from_ct: RegisteredTransform,
    /// End-effector marker frame → saw blade frame (tool calibration).
    pub blade_from_ee_marker: RegisteredTransform,
    /// Tracker (camera) frame → robot base frame, from the robot's hand–eye registration;
    /// absent when there is none: the motion-based calibration then estimates it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub robot_base_from_tracker: Option<RegisteredTransform>,
    /// MR (its own LPS frame) → CT (LPS); absent when the MR is not registered.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ct_from_mr: Option<RegisteredTransform>,
    /// Tracker frame → RGB-D camera frame (x right, y down, z forward), from the camera's
    /// extrinsic calibration; absent when the camera is not calibrated to the tracker.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera_from_tracker: Option<RegisteredTransform>,
}

/// A rigid transform with the residual its registration reported.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RegisteredTransform {
    /// Row-major 4×4, millimetres.
    pub matrix: RigidJson,
    /// Fiducial/surface residual RMS, mm.
    pub rms_mm: f64,
    /// How it was obtained, e.g. `"paired-point + ICP"`.
    pub method: String,
}

/// Reads a JSON file into `T`, with the line and column of a parse error.
pub fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).at(path)?;
    serde_json::from_str(&text)
        .map_err(|e| Error::at_line(path, e.line() as u64, format!("column {}: {e}", e.column())))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn window_is_optional_in_plan_json() {
        let plane = r#"{"id": "tibial", "bone": "tibia", "normal": [0, 0, 1], "offset_mm": 0,
            "resection_mm": 9, "cut_depth_mm": 40, "entry_mm": [0, 0, 0],
            "cut_direction": [1, 0, 0]"#;
        let old: PlannedPlane = serde_json::from_str(&format!("{plane}}}")).unwrap();
        assert_eq!(old.window, None);
        assert!(
            !serde_json::to_string(&old).unwrap().contains("window"),
            "unchanged output"
        );
        let new: PlannedPlane = serde_json::from_str(&format!(
            r#"{plane}, "window": {{"polygon_mm": [[0, -8], [40, -8], [40, 8], [0, 8]]}}}}"#
        ))
        .unwrap();
        assert_eq!(new.window.as_ref().unwrap().polygon_mm[2], [40.0, 8.0]);
        let back: PlannedPlane =
            serde_json::from_str(&serde_json::to_string(&new).unwrap()).unwrap();
        assert_eq!(back, new);
        assert!(
            serde_json::from_str::<PlannedPlane>(&format!(
                r#"{plane}, "window": {{"polygon_mm": [], "extra": 1}}}}"#
            ))
            .is_err(),
            "deny_unknown_fields"
        );
    }

    #[test]
    fn window_polygons_are_checked() {
        let w = |p: &[[f64; 2]]| ResectionWindow {
            polygon_mm: p.to_vec(),
        };
        let square = [[0.0, -5.0], [10.0, -5.0], [10.0, 5.0], [0.0, 5.0]];
        assert!(w(&square).check().is_ok());
        assert!((polygon_area_mm2(&square) - 100.0).abs() < 1e-12);
        let mut cw = square;
        cw.reverse();
        assert!(w(&cw).check().is_ok(), "either winding");
        assert!(w(&square[..2]).check().unwrap_err().contains("3 needed"));
        let bowtie = [[0.0, 0.0], [10.0, 10.0], [10.0, 0.0], [0.0, 12.0]];
        assert!(w(&bowtie).check().unwrap_err().contains("simple"));
        let sliver = [[0.0, 0.0], [10.0, 0.0], [10.0, 0.05]];
        assert!(w(&sliver).check().unwrap_err().contains("area"));
        assert!(
            w(&[[0.0, 0.0], [f64::NAN, 0.0], [0.0, 3.0]])
                .check()
                .is_err()
        );
    }

    #[test]
    fn relative_paths_are_enforced() {
        assert!(check_relative("imaging/ct.nii.gz").is_ok());
        assert!(check_relative("./plan.json").is_ok());
        assert!(
            check_relative("/etc/passwd")
                .unwrap_err()
                .contains("absolute")
        );
        assert!(check_relative("a/../../b").unwrap_err().contains(".."));
        assert!(check_relative("").is_err());
        assert!(check_relative("a\\b").is_err());
    }
}
