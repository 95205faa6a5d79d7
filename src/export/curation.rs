//! Curation: QA thresholds (a TOML file with documented defaults, [`CurationConfig`]) and
//! [`evaluate`], a pure function from a prepared case to the [`Flag`]s it raises. A flag
//! names its rule, what it covers ([`Scope::Case`] or a range of grid steps), the measured
//! value, the threshold and the unit. `build` records every flag in the case record; with
//! `--exclude-failing` the exporter drops what a flag covers — a whole case, or every sample
//! window that intersects a flagged step range ([`window_flag`]) — and writes each
//! exclusion with its rule and value into `manifest.json`. Nothing is dropped silently.
//!
//! Rules (`docs/report.md` §Curation):
//!
//! | rule | scope | measured |
//! | --- | --- | --- |
//! | `cut_tracking_gap` | steps | a run of steps in one CUT where the blade cannot be measured against the plane (saw or bone marker invalid), ms |
//! | `cut_tracking_dropout` | case | steps of all CUTs with the saw or the cut bone's marker invalid, % |
//! | `clock_residual` | case | a stream's clock-fit residual RMS, ms |
//! | `latency_correlation` | case | peak of the angular-speed correlation seeding the tracker–robot calibration |
//! | `latency_uncertainty` | case | uncertainty of the tracker latency (measurement time without syncs), ms |
//! | `calibration_mm`, `calibration_deg` | case | correction the motion finds for a given `robot_base_from_tracker` or `blade_from_ee_marker` |
//! | `clock_uncertainty_accepted` | case | a clock fit's span uncertainty over `clock.max_uncertainty_ms`, built with `--accept-uncertain-clocks`, ms |
//! | `step_out_of_range` | steps | a run of steps whose TAST block has more `<OOR>` tokens than allowed (the run's largest count) |
//! | `action_out_of_range` | steps | an action with a parameter outside the registry (its step) |
//! | `case_out_of_range` | case | `<OOR>` values and unfit actions of the whole case |

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::build::PreparedCase;
use crate::error::{Error, IoContext, Result};
use crate::ingest::case::Bone;

/// QA thresholds. Every field has a default; a TOML file sets any subset
/// (`arthrocut build --curation FILE`); unknown keys are an error.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CurationConfig {
    /// Longest run of steps inside one CUT without the blade against the plane, ms.
    pub max_cut_tracking_gap_ms: f64,
    /// Largest share of CUT steps with the saw or the cut bone's marker invalid, %.
    pub max_cut_dropout_pct: f64,
    /// Largest clock-fit residual RMS of any stream, ms.
    pub max_clock_residual_rms_ms: f64,
    /// Smallest peak correlation of the tracker–robot latency estimate.
    pub min_latency_correlation: f64,
    /// Largest uncertainty of the latency estimate, ms.
    pub max_latency_uncertainty_ms: f64,
    /// Largest number of `<OOR>` tokens in one TAST block.
    pub max_oor_tokens_per_step: u32,
    /// Largest number of `<OOR>` values and unfit actions in one case.
    pub max_oor_per_case: u64,
    /// Largest correction of a given calibration (`robot_base_from_tracker`,
    /// `blade_from_ee_marker`) the motion-based calibration finds, mm.
    pub max_calibration_error_mm: f64,
    /// The same, degrees.
    pub max_calibration_error_deg: f64,
    /// Largest median shift of the knee joint between the CT and surgery, mm: the tibia
    /// landmark nearest the femur, carried through both markers and registrations into
    /// the femur's CT frame, moves only with flexion (tens of mm). Far more means the
    /// femur and tibia tool names are swapped or a registration belongs to the other bone.
    pub max_knee_joint_shift_mm: f64,
}

impl Default for CurationConfig {
    fn default() -> Self {
        CurationConfig {
            max_cut_tracking_gap_ms: 200.0,
            max_cut_dropout_pct: 50.0,
            max_clock_residual_rms_ms: 10.0,
            min_latency_correlation: 0.5,
            max_latency_uncertainty_ms: 1.0,
            max_oor_tokens_per_step: 0,
            max_oor_per_case: 100,
            max_calibration_error_mm: 1.0,
            max_calibration_error_deg: 0.5,
            max_knee_joint_shift_mm: 100.0,
        }
    }
}

/// The default configuration as a commented TOML file (also in
/// `docs/report.md`). Parsing it gives [`CurationConfig::default`] (tested).
pub const DEFAULT_TOML: &str = r#"# arthrocut curation thresholds (docs/report.md §Curation). Every key is optional.

# Longest run of grid steps inside one CUT where the blade cannot be measured against
# the planned plane (saw or cut bone marker invalid), ms. Flags that step range.
max_cut_tracking_gap_ms = 200.0
# Largest share of all CUT steps with the saw or the cut bone's marker invalid, %.
# Flags the whole case.
max_cut_dropout_pct = 50.0
# Largest clock-fit residual RMS of any stream, ms. Flags the whole case. Robot
# output-edge residuals include the controller period (~5 ms RMS at 125 Hz).
max_clock_residual_rms_ms = 10.0
# Smallest peak of the angular-speed correlation that seeds the motion-based
# tracker-robot calibration. Flags the whole case.
min_latency_correlation = 0.5
# Largest uncertainty of the tracker latency (or, without sync events, of the tracker's
# measurement time), ms. Flags the whole case.
max_latency_uncertainty_ms = 1.0
# Largest number of <OOR> tokens in one TAST block. Flags runs of steps above it.
max_oor_tokens_per_step = 0
# Largest number of <OOR> values (PIT, TAST) and unfit actions in one case.
max_oor_per_case = 100
# Largest correction the motion-based calibration finds for a given calibration
# (robot_base_from_tracker, blade_from_ee_marker), mm at the workspace centre or the
# blade origin, and degrees. Flags the whole case with the measured residual.
max_calibration_error_mm = 1.0
max_calibration_error_deg = 0.5
# Largest median shift of the knee joint between the CT and surgery, mm (the tibia
# landmark nearest the femur, through both markers and registrations, in the femur's CT
# frame). Flexion moves it tens of mm; swapped femur/tibia tool names, hundreds. Flags the
# whole case.
max_knee_joint_shift_mm = 100.0
"#;

impl CurationConfig {
    /// Reads a TOML file of thresholds (missing keys keep their defaults).
    pub fn read(path: &Path) -> Result<CurationConfig> {
        let text = std::fs::read_to_string(path).at(path)?;
        toml::from_str(&text).map_err(|e| Error::invalid(path, format!("curation config: {e}")))
    }
}

/// The median, over the grid steps where both bone markers are valid, of how far the tibia
/// landmark nearest a femur landmark lies from where the CT has it, in the femur's CT frame:
/// `femur_from_ct⁻¹ · tracker_from_femur⁻¹ · tracker_from_tibia · tibia_from_ct`. `None`
/// without landmarks of both bones or without such steps.
pub fn knee_joint_shift_mm(p: &PreparedCase) -> Option<f64> {
    let plan = &p.preop.plan;
    let reg = &p.preop.registration;
    let femur: Vec<nalgebra::Point3<f64>> = plan
        .landmarks
        .values()
        .filter(|l| l.bone == Bone::Femur)
        .map(|l| l.position_mm.into())
        .collect();
    let joint = plan
        .landmarks
        .values()
        .filter(|l| l.bone == Bone::Tibia)
        .map(|l| nalgebra::Point3::from(l.position_mm))
        .min_by(|a, b| {
            let d = |q: &nalgebra::Point3<f64>| {
                femur
                    .iter()
                    .map(|f| (f - q).norm())
                    .fold(f64::INFINITY, f64::min)
            };
            d(a).total_cmp(&d(b))
        })?;
    femur.first()?;
    let femur_from_ct = reg.femur_marker_from_ct.matrix.to_pose(1e-3).ok()?;
    let tibia_from_ct = reg.tibia_marker_from_ct.matrix.to_pose(1e-3).ok()?;
    let tl = &p.aligned.timeline;
    let n = tl.femur.valid.len();
    let stride = (n / 2000).max(1);
    let mut shifts: Vec<f64> = (0..n)
        .step_by(stride)
        .filter_map(|k| {
            let a = tl.femur.pose(k)?;
            let b = tl.tibia.pose(k)?;
            let m = femur_from_ct.inverse() * a.inverse() * b * tibia_from_ct;
            Some((m * joint - joint).norm())
        })
        .filter(|d| d.is_finite())
        .collect();
    if shifts.is_empty() {
        return None;
    }
    let mid = shifts.len() / 2;
    shifts.select_nth_unstable_by(mid, f64::total_cmp);
    Some(shifts[mid])
}

/// What a flag covers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Scope {
    /// The whole case.
    Case,
    /// Grid steps `first..=last`.
    Steps {
        /// First step.
        first: usize,
        /// Last step (inclusive).
        last: usize,
    },
}

impl Scope {
    /// Whether the scope covers any of the steps `first..=last`.
    pub fn intersects(&self, first: usize, last: usize) -> bool {
        match *self {
            Scope::Case => true,
            Scope::Steps { first: a, last: b } => a <= last && first <= b,
        }
    }
}

/// One failed QA rule.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Flag {
    /// Rule name (see the module table).
    pub rule: String,
    /// What it covers.
    pub scope: Scope,
    /// The measured value.
    pub measured: f64,
    /// The threshold it breaks.
    pub threshold: f64,
    /// Unit of both (`ms`, `%`, `count`, empty for a correlation).
    pub unit: String,
    /// Which stream, plane or field (e.g. `tracker`, `distal_femur`, `femur marker`).
    pub subject: String,
}

fn flag(
    rule: &str,
    scope: Scope,
    measured: f64,
    threshold: f64,
    unit: &str,
    subject: &str,
) -> Flag {
    Flag {
        rule: rule.into(),
        scope,
        measured,
        threshold,
        unit: unit.into(),
        subject: subject.into(),
    }
}

/// The first flag whose scope intersects the window of steps `first..=last`: why a sample
/// window is excluded (`None`: keep it).
pub fn window_flag(flags: &[Flag], first: usize, last: usize) -> Option<&Flag> {
    flags.iter().find(|f| f.scope.intersects(first, last))
}

/// A CUT of the case on the grid: from the CUT command's step to the step before the next
/// command (or the grid's end).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CutSpan {
    /// Plane of the phase the CUT is in.
    pub plane: String,
    /// Bone of that plane.
    pub bone: Bone,
    /// First step.
    pub first: usize,
    /// Last step (inclusive).
    pub last: usize,
}

/// The CUTs of a prepared case, in order.
pub fn cut_spans(p: &PreparedCase) -> Vec<CutSpan> {
    let tl = &p.aligned.timeline;
    let actions = &p.tokens.actions;
    let mut out = Vec::new();
    for (i, a) in actions.iter().enumerate() {
        if a.primitive != "CUT" {
            continue;
        }
        let Some(plane) = tl.phase_plane[a.step] else {
            continue;
        };
        let Some(bone) = p
            .preop
            .plan
            .planes
            .iter()
            .find(|q| q.id == plane)
            .map(|q| q.bone)
        else {
            continue;
        };
        let last = actions
            .get(i + 1)
            .map_or(tl.grid.len - 1, |n| n.step.saturating_sub(1).max(a.step));
        out.push(CutSpan {
            plane: plane.into(),
            bone,
            first: a.step,
            last,
        });
    }
    out
}

/// Runs of consecutive `true` in `bad[first..=last]`, as `(first, last)` step pairs.
fn runs(first: usize, last: usize, bad: impl Fn(usize) -> bool) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut start = None;
    for k in first..=last {
        match (bad(k), start) {
            (true, None) => start = Some(k),
            (false, Some(s)) => {
                out.push((s, k - 1));
                start = None;
            }
            _ => {}
        }
    }
    if let Some(s) = start {
        out.push((s, last));
    }
    out
}

/// `<OOR>` tokens in one TAST block.
pub fn oor_tokens(text: &str) -> u32 {
    text.matches("<OOR>").count() as u32
}

/// Evaluates every rule of `config` on a prepared case: the flags, case-wide ones first,
/// then step ranges in step order per rule.
pub fn evaluate(p: &PreparedCase, config: &CurationConfig) -> Vec<Flag> {
    let tl = &p.aligned.timeline;
    let step_ms = tl.grid.step_ns as f64 * 1e-6;
    let mut case_flags = Vec::new();
    let mut step_flags = Vec::new();

    // Clocks and latency.
    for f in &p.aligned.provenance.clocks.fits {
        let rms_ms = f.residual_rms_ns * 1e-6;
        if rms_ms > config.max_clock_residual_rms_ms {
            case_flags.push(flag(
                "clock_residual",
                Scope::Case,
                rms_ms,
                config.max_clock_residual_rms_ms,
                "ms",
                &f.stream,
            ));
        }
    }
    let lat = &p.aligned.provenance.latency;
    if lat.peak_correlation < config.min_latency_correlation {
        case_flags.push(flag(
            "latency_correlation",
            Scope::Case,
            lat.peak_correlation,
            config.min_latency_correlation,
            "",
            "tracker",
        ));
    }
    let unc_ms = lat.uncertainty_ns as f64 * 1e-6;
    if unc_ms > config.max_latency_uncertainty_ms {
        case_flags.push(flag(
            "latency_uncertainty",
            Scope::Case,
            unc_ms,
            config.max_latency_uncertainty_ms,
            "ms",
            "tracker",
        ));
    }

    // The given calibrations against the motion, and clocks accepted although uncertain.
    if let Some(c) = &p.aligned.provenance.motion.check {
        for (subject, mm, deg) in [
            (
                "robot_base_from_tracker",
                c.base_correction_mm,
                c.base_correction_deg,
            ),
            (
                "blade_from_ee_marker",
                c.tool_correction_mm,
                c.tool_correction_deg,
            ),
        ] {
            if mm > config.max_calibration_error_mm {
                case_flags.push(flag(
                    "calibration_mm",
                    Scope::Case,
                    mm,
                    config.max_calibration_error_mm,
                    "mm",
                    subject,
                ));
            }
            if deg > config.max_calibration_error_deg {
                case_flags.push(flag(
                    "calibration_deg",
                    Scope::Case,
                    deg,
                    config.max_calibration_error_deg,
                    "°",
                    subject,
                ));
            }
        }
    }
    let clocks = &p.aligned.provenance.clocks;
    for (stream, u, limit) in clocks.over_limit(p.case.manifest.clock.camera_period_ns()) {
        case_flags.push(flag(
            "clock_uncertainty_accepted",
            Scope::Case,
            u * 1e-6,
            limit * 1e-6,
            "ms",
            &stream,
        ));
    }

    // Tool roles: the knee joint through both markers stays a knee joint.
    if let Some(shift) = knee_joint_shift_mm(p)
        && shift > config.max_knee_joint_shift_mm
    {
        case_flags.push(flag(
            "tool_roles",
            Scope::Case,
            shift,
            config.max_knee_joint_shift_mm,
            "mm",
            "tools.femur / tools.tibia",
        ));
    }

    // Tracking during the cuts.
    let mut cut_steps = 0usize;
    let mut cut_bad = 0usize;
    for c in cut_spans(p) {
        let bone = match c.bone {
            Bone::Femur => &tl.femur,
            Bone::Tibia => &tl.tibia,
        };
        let bad = |k: usize| !(tl.end_effector.valid[k] && bone.valid[k]);
        cut_steps += c.last - c.first + 1;
        cut_bad += (c.first..=c.last).filter(|&k| bad(k)).count();
        for (a, b) in runs(c.first, c.last, bad) {
            let ms = (b - a + 1) as f64 * step_ms;
            if ms > config.max_cut_tracking_gap_ms {
                let who: Vec<&str> = [(&tl.end_effector, "saw"), (bone, "bone")]
                    .iter()
                    .filter(|(col, _)| (a..=b).any(|k| !col.valid[k]))
                    .map(|(col, _)| col.name.as_str())
                    .collect();
                step_flags.push(flag(
                    "cut_tracking_gap",
                    Scope::Steps { first: a, last: b },
                    ms,
                    config.max_cut_tracking_gap_ms,
                    "ms",
                    &format!("{}: {}", c.plane, who.join(", ")),
                ));
            }
        }
    }
    if cut_steps > 0 {
        let pct = 100.0 * cut_bad as f64 / cut_steps as f64;
        if pct > config.max_cut_dropout_pct {
            case_flags.push(flag(
                "cut_tracking_dropout",
                Scope::Case,
                pct,
                config.max_cut_dropout_pct,
                "%",
                "saw and bone markers",
            ));
        }
    }

    // Tokens.
    let tast = &p.tokens.tast.text;
    let max = config.max_oor_tokens_per_step;
    if !tast.is_empty() {
        let counts: Vec<u32> = tast.iter().map(|t| oor_tokens(t)).collect();
        for (a, b) in runs(0, counts.len() - 1, |k| counts[k] > max) {
            let worst = counts[a..=b].iter().copied().max().unwrap_or(0);
            step_flags.push(flag(
                "step_out_of_range",
                Scope::Steps { first: a, last: b },
                f64::from(worst),
                f64::from(max),
                "count",
                "TAST",
            ));
        }
    }
    for a in &p.tokens.actions {
        if let Some(e) = &a.out_of_range {
            step_flags.push(flag(
                "action_out_of_range",
                Scope::Steps {
                    first: a.step,
                    last: a.step,
                },
                e.value,
                0.0,
                "count",
                &format!("{} {}", a.primitive, e.field),
            ));
        }
    }
    let total = p.tokens.qa.out_of_range.total();
    if total > config.max_oor_per_case {
        case_flags.push(flag(
            "case_out_of_range",
            Scope::Case,
            total as f64,
            config.max_oor_per_case as f64,
            "count",
            "PIT, TAST and AGT",
        ));
    }
    case_flags.extend(step_flags);
    case_flags
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_file_parses_to_the_defaults_and_unknown_keys_are_refused() {
        let c: CurationConfig = toml::from_str(DEFAULT_TOML).unwrap();
        assert_eq!(c, CurationConfig::default());
        let c: CurationConfig = toml::from_str("max_cut_tracking_gap_ms = 75.0").unwrap();
        assert_eq!(c.max_cut_tracking_gap_ms, 75.0);
        assert_eq!(c.max_oor_per_case, 100);
        assert!(toml::from_str::<CurationConfig>("max_gap = 1").is_err());
    }

    #[test]
    fn runs_and_scopes() {
        let bad = [false, true, true, false, true];
        assert_eq!(runs(0, 4, |k| bad[k]), vec![(1, 2), (4, 4)]);
        assert_eq!(runs(2, 3, |k| bad[k]), vec![(2, 2)]);
        let s = Scope::Steps {
            first: 10,
            last: 20,
        };
        assert!(s.intersects(20, 30) && s.intersects(0, 10) && !s.intersects(21, 40));
        assert!(Scope::Case.intersects(0, 0));
        let flags = vec![flag("r", s, 1.0, 0.5, "ms", "x")];
        assert!(window_flag(&flags, 15, 16).is_some());
        assert!(window_flag(&flags, 0, 9).is_none());
        let json = serde_json::to_string(&flags[0]).unwrap();
        assert!(
            json.contains(r#""scope":{"kind":"steps","first":10,"last":20}"#),
            "{json}"
        );
        assert_eq!(serde_json::from_str::<Flag>(&json).unwrap(), flags[0]);
    }
}
