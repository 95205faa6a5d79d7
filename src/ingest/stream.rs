//! The stream model every intraoperative reader yields: column-oriented samples in the
//! device's own clock (`i64` ns), the device counter where it has one, values and a
//! per-sample status. No resampling and no clock correction here — that is the aligner's.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::Result;
pub use crate::ingest::column::Column;

/// Status of one pose sample (NDI tool states, PLUS `TransformStatus`, canonical CSV).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PoseStatus {
    /// A valid pose.
    Ok,
    /// The tool was not seen.
    Missing,
    /// The port is disabled.
    Disabled,
    /// Some markers seen, not enough for a pose.
    TooFewMarkers,
    /// Tool outside the measurement volume.
    OutOfVolume,
    /// Tool partly outside the measurement volume (the pose is reported, with less trust).
    PartiallyOutOfVolume,
    /// The source marked the pose invalid without saying why (PLUS `INVALID`).
    Invalid,
}

impl PoseStatus {
    /// Parses an NDI Track `State` cell (case-sensitive, as NDI writes it).
    pub fn from_ndi(s: &str) -> Option<Self> {
        Some(match s {
            "OK" => PoseStatus::Ok,
            "Missing" => PoseStatus::Missing,
            "Disabled" => PoseStatus::Disabled,
            "Too Few Markers" => PoseStatus::TooFewMarkers,
            "Out of Volume" => PoseStatus::OutOfVolume,
            "Partially Out of Volume" => PoseStatus::PartiallyOutOfVolume,
            _ => return None,
        })
    }

    /// Whether the sample carries a usable pose.
    pub fn has_pose(self) -> bool {
        matches!(self, PoseStatus::Ok | PoseStatus::PartiallyOutOfVolume)
    }
}

/// How a stream's device timestamps were obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TimeSource {
    /// A timestamp column written by the device software.
    Column,
    /// Derived from the frame counter at the nominal rate (old NDI exports).
    FrameCounter,
    /// ROS `header.stamp`.
    HeaderStamp,
    /// MCAP `log_time` (used only when a message has no header).
    LogTime,
}

/// The one quaternion sign convention of every reader, timeline and shard: `w ≥ 0`, and at
/// `w = 0` the first non-zero of `x, y, z` positive. `q` and `−q` are the same rotation;
/// choosing per sample (not by continuity from a stream's first sample) gives the same
/// rotation the same four numbers whatever the reader, the source's own sign or the samples
/// before it. Interpolation takes the short arc itself ([`crate::align::query`]). NaN passes
/// through.
pub fn canonical_wxyz(q: [f64; 4]) -> [f64; 4] {
    let lead = q.iter().copied().find(|&v| v != 0.0).unwrap_or(0.0);
    if lead < 0.0 { q.map(|v| -v) } else { q }
}

/// One tracked tool: column-oriented pose samples in the tracker's clock.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PoseStream {
    /// Tool name (NDI `Port` cell name, PLUS `<A>To<B>`, canonical CSV `tool`).
    pub name: String,
    /// Device timestamps, ns.
    pub t_dev_ns: Vec<i64>,
    /// Device frame counter, when the source has one.
    pub counter: Vec<u64>,
    /// Per-sample status.
    pub status: Vec<PoseStatus>,
    /// Rotation `tracker_from_tool` as a unit quaternion `[w, x, y, z]`, normalised, in the
    /// one sign convention of [`canonical_wxyz`]; NaN where the status has no pose.
    pub rotation_wxyz: Vec<[f64; 4]>,
    /// Translation `tracker_from_tool`, mm; NaN where the status has no pose.
    pub translation_mm: Vec<[f64; 3]>,
    /// Fit residual reported by the tracker, mm (NaN when not reported).
    pub rms_mm: Vec<f32>,
}

impl PoseStream {
    /// A named, empty stream.
    pub fn new(name: impl Into<String>) -> Self {
        PoseStream {
            name: name.into(),
            ..Default::default()
        }
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.t_dev_ns.len()
    }

    /// True when there are no samples.
    pub fn is_empty(&self) -> bool {
        self.t_dev_ns.is_empty()
    }
}

/// A tracking log: one [`PoseStream`] per tool, all in the tracker's clock.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackingLog {
    /// File it was read from.
    pub source: PathBuf,
    /// Where the timestamps came from.
    pub time_source: TimeSource,
    /// Tools in file order.
    pub tools: Vec<PoseStream>,
}

impl TrackingLog {
    /// The tool called `name`.
    pub fn tool(&self, name: &str) -> Option<&PoseStream> {
        self.tools.iter().find(|t| t.name == name)
    }
}

/// The robot controller stream, column-oriented, in the controller's clock.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RobotStream {
    /// File it was read from.
    pub source: PathBuf,
    /// Where the timestamps came from.
    pub time_source: Option<TimeSource>,
    /// Joint names (from the log, or `q0..` when it has none).
    pub joint_names: Vec<String>,
    /// Device timestamps, ns.
    pub t_dev_ns: Column<i64>,
    /// Joint positions, rad; `joints` values per sample, sample-major.
    pub q_rad: Column<f64>,
    /// Joint velocities, rad/s (same layout; empty when the log has none).
    pub qd_rad_s: Column<f64>,
    /// Joint torques, N·m (same layout; empty when the log has none).
    pub tau_nm: Column<f64>,
    /// TCP pose in the base frame: `[w, x, y, z]` (empty when the log has none).
    pub tcp_rotation_wxyz: Column<[f64; 4]>,
    /// TCP position in the base frame, mm (empty when the log has none).
    pub tcp_translation_mm: Column<[f64; 3]>,
    /// Digital output bits (empty when the log has none).
    pub digital_out: Column<u32>,
    /// Host arrival time of each sample (an MCAP message's `log_time`, on the recorder's
    /// clock), a second clock evidence beside the device stamp; empty when the log has none
    /// or its device stamps already are arrival times.
    pub arrival_ns: Column<i64>,
}

impl RobotStream {
    /// Number of joints per sample.
    pub fn joints(&self) -> usize {
        self.joint_names.len()
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.t_dev_ns.len()
    }

    /// True when there are no samples.
    pub fn is_empty(&self) -> bool {
        self.t_dev_ns.is_empty()
    }

    /// Joint positions of sample `k`.
    pub fn q(&self, k: usize) -> &[f64] {
        let n = self.joints();
        &self.q_rad[k * n..(k + 1) * n]
    }
}

/// One RGB-D frame pair, indexed (pixels are decoded later, by the stage that needs them).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RgbdFrame {
    /// Camera frame counter.
    pub counter: u64,
    /// Hardware timestamp, camera clock, ns.
    pub t_dev_ns: i64,
    /// Host arrival time, host clock, ns.
    pub arrival_ns: i64,
    /// Colour image, absolute path.
    pub color: PathBuf,
    /// Depth image, absolute path.
    pub depth: PathBuf,
}

/// A run of camera counters with no frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct CounterGap {
    /// First missing counter.
    pub first: u64,
    /// Last missing counter (inclusive).
    pub last: u64,
}

/// The RGB-D recording's index.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbdIndex {
    /// `frames.csv` it was read from.
    pub source: PathBuf,
    /// Frames in file order.
    pub frames: Vec<RgbdFrame>,
    /// Counter gaps: dropped frames.
    pub dropped: Vec<CounterGap>,
    /// Colour image size.
    pub width: u32,
    /// Colour image height.
    pub height: u32,
    /// Metres per depth unit.
    pub depth_scale_m: f64,
}

/// A reader of one input format into one stream kind.
pub trait StreamReader {
    /// What the reader yields.
    type Output;
    /// Reads `path` completely, streaming, and validates every record.
    fn read(&self, path: &Path) -> Result<Self::Output>;
}

#[cfg(test)]
mod tests {
    use super::canonical_wxyz;

    #[test]
    fn one_sign_per_rotation() {
        let q = [0.5, -0.5, 0.5, 0.5];
        assert_eq!(canonical_wxyz(q), q);
        assert_eq!(canonical_wxyz(q.map(|v: f64| -v)), q);
        // w = 0 (a half turn): the first non-zero of x, y, z decides.
        assert_eq!(canonical_wxyz([0.0, 0.0, -1.0, 0.0]), [0.0, 0.0, 1.0, 0.0]);
        assert_eq!(
            canonical_wxyz([-0.0, 0.6, -0.8, 0.0]),
            [-0.0, 0.6, -0.8, 0.0]
        );
        assert!(canonical_wxyz([f64::NAN; 4])[0].is_nan());
    }
}
