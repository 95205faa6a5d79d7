//! The align stage end to end: clock fits from each stream's own evidence → motion-based
//! tracker–robot calibration (the tracker's measurement time, its latency, the hand–eye
//! check) → uncertainty gate → [`Timeline`], with every estimate kept for the provenance.

use serde::Serialize;

use super::clock::{ClockFit, ClockFitOptions, ClockFits, Evidence, FitMethod, fit_clocks_with};
use super::latency::LatencyEstimate;
use super::motion::{MotionCalibration, RobotPoses, TrackerPoses, calibrate};
use super::timeline::{AlignClocks, AlignOptions, Timeline, build_timeline};
use crate::error::{Error, Result};
use crate::ingest::case::{Plan, Registration};
use crate::ingest::case_streams::{Case, Streams};
use crate::time::ClockModel;

/// What the align stage estimated, for provenance.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AlignProvenance {
    /// Every stream's clock fit.
    pub clocks: ClockFits,
    /// The tracker latency: a pose stamped `T` was measured at `tracker(T) − latency_ns`.
    pub latency: LatencyEstimate,
    /// The motion-based calibration against the robot.
    pub motion: MotionCalibration,
    /// Fits over `clock.max_uncertainty_ms` that the build was told to accept
    /// (`--accept-uncertain-clocks`), as `stream: uncertainty`.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub accepted_uncertain: Vec<String>,
}

/// The aligned case.
#[derive(Debug, Clone, PartialEq)]
pub struct Aligned {
    /// How the clocks were found.
    pub provenance: AlignProvenance,
    /// The grid.
    pub timeline: Timeline,
}

/// A first guess of the tracker clock when no sync event places it: the identity when the
/// tracker's and the robot's times are within a day (both Unix time), else the first samples
/// aligned.
fn initial_tracker_guess(tracker_t: &[i64], robot_t: &[i64]) -> ClockModel {
    let (a, b) = (tracker_t[0], robot_t[0]);
    if (a - b).abs() < 86_400 * crate::time::NS_PER_S {
        ClockModel::IDENTITY
    } else {
        ClockModel {
            device_epoch_ns: a,
            reference_epoch_ns: b,
            skew_ppm: 0.0,
        }
    }
}

/// The latency `L` with `sync − min delay ≥ m(T) + L` for every sync pair: the least slack
/// after gating impossible low points, less the expected excess of a minimum of `n`
/// exponential delays (mean slack / n). Returns `(L, 1 σ, rms slack, inliers)`.
fn sync_offset_against(
    pairs: &[(i64, i64)],
    m: &ClockModel,
    gate_mads: f64,
) -> (f64, f64, f64, usize) {
    let r: Vec<f64> = pairs
        .iter()
        .map(|&(t, c)| (c - m.to_reference(t)) as f64)
        .collect();
    let mut sorted = r.clone();
    sorted.sort_by(f64::total_cmp);
    let med = sorted[sorted.len() / 2];
    let mut dev: Vec<f64> = sorted.iter().map(|x| (x - med).abs()).collect();
    dev.sort_by(f64::total_cmp);
    let sigma = 1.4826 * dev[dev.len() / 2];
    let kept: Vec<f64> = r
        .into_iter()
        .filter(|&x| sigma == 0.0 || x >= med - gate_mads * sigma)
        .collect();
    let n = kept.len().max(1) as f64;
    let min = kept.iter().copied().fold(f64::INFINITY, f64::min);
    let mean_slack = kept.iter().map(|x| x - min).sum::<f64>() / n;
    let rms = (kept.iter().map(|x| (x - min).powi(2)).sum::<f64>() / n).sqrt();
    (min - mean_slack / n, mean_slack / n, rms, kept.len())
}

/// Fits the clocks, calibrates the tracker against the robot, and builds the timeline.
pub fn align_case(
    case: &Case,
    streams: &Streams,
    plan: &Plan,
    registration: &Registration,
    options: &AlignOptions,
) -> Result<Aligned> {
    let opts = ClockFitOptions::from_hints(&case.manifest.clock);
    let (clocks, latency, motion) = fit_case_clocks(case, streams, registration, &opts)?;
    let model = |name: &str| -> Result<&ClockFit> {
        clocks.get(name).ok_or_else(|| {
            Error::invalid(
                case.path("case.toml"),
                format!("no clock fit for the {name} stream"),
            )
        })
    };
    // The uncertainty gate: every fit, and the latency.
    let mut over: Vec<String> = clocks
        .over_limit(case.manifest.clock.camera_period_ns())
        .into_iter()
        .map(|(stream, u, limit)| {
            format!(
                "{stream} clock ±{:.3} ms (limit {:.3} ms)",
                u * 1e-6,
                limit * 1e-6
            )
        })
        .collect();
    // The latency is measured only when sync events separate it from the clock; without them
    // it is the assumed `clock.tracker_latency_ms` and the tracker fit above carries the error.
    let latency_measured = clocks
        .get("tracker")
        .is_some_and(|f| f.evidence == Evidence::TrackerSyncsAndMotion);
    if latency_measured && latency.uncertainty_ns > opts.max_uncertainty_ns {
        over.push(format!(
            "tracker latency ±{:.3} ms",
            latency.uncertainty_ns as f64 * 1e-6
        ));
    }
    if !over.is_empty() && !options.accept_uncertain_clocks {
        return Err(Error::invalid(
            &streams.tracking.source,
            format!(
                "the clocks are too uncertain to build: {} (clock.max_uncertainty_ms = {:.3}); \
                 record more evidence, or build anyway with --accept-uncertain-clocks (recorded \
                 in the manifest and flagged by the QA report)",
                over.join(", "),
                opts.max_uncertainty_ns as f64 * 1e-6
            ),
        ));
    }
    let robot_name = if streams.robot.is_some() {
        "robot"
    } else {
        "robot_mcap"
    };
    let align_clocks = AlignClocks {
        tracker: model("tracker")?.model,
        tracker_latency_ns: latency.latency_ns,
        robot: model(robot_name)?.model,
        robot_latency_ns: opts.robot_log_latency_ns,
        camera: if streams.rgbd.is_some() {
            model("camera")?.model
        } else {
            ClockModel::IDENTITY
        },
    };
    let timeline = build_timeline(case, streams, plan, registration, &align_clocks, options)?;
    Ok(Aligned {
        provenance: AlignProvenance {
            clocks,
            latency,
            motion,
            accepted_uncertain: over,
        },
        timeline,
    })
}

/// Every stream's clock: the fits from each stream's own evidence, then the tracker's from
/// the motion-based calibration against the robot (with its sync events when there are
/// some). A stream nothing can align is an error naming it and the missing evidence.
pub fn fit_case_clocks(
    case: &Case,
    streams: &Streams,
    registration: &Registration,
    opts: &ClockFitOptions,
) -> Result<(ClockFits, LatencyEstimate, MotionCalibration)> {
    let mut clocks = fit_clocks_with(streams, case, opts)?;
    let (robot_name, robot) = match (&streams.robot, &streams.robot_mcap) {
        (Some(r), _) => ("robot", r),
        (None, Some(r)) => ("robot_mcap", r),
        (None, None) => {
            return Err(Error::invalid(
                case.path("case.toml"),
                "the align stage needs a robot log (files.robot_csv or files.robot_mcap)",
            ));
        }
    };
    let robot_fit = clocks.get(robot_name).cloned().ok_or_else(|| {
        Error::invalid(
            case.path("case.toml"),
            format!("no clock fit for the {robot_name} stream"),
        )
    })?;
    let ee = streams
        .tracking
        .tool(&case.manifest.tools.end_effector)
        .ok_or_else(|| {
            Error::invalid(
                case.path("case.toml"),
                format!(
                    "tools.end_effector {:?} is not in the tracking log",
                    case.manifest.tools.end_effector
                ),
            )
        })?;
    if robot.tcp_rotation_wxyz.len() != robot.len() || robot.tcp_translation_mm.len() != robot.len()
    {
        return Err(Error::invalid(
            &robot.source,
            "the robot log has no TCP pose: the tracker cannot be calibrated against the robot",
        ));
    }
    if ee.t_dev_ns.len() < 2 || robot.len() < 2 {
        return Err(Error::invalid(
            &streams.tracking.source,
            "tracker clock: the end-effector or the robot has fewer than two samples",
        ));
    }
    let robot_t: Vec<i64> = robot
        .t_dev_ns
        .iter()
        .map(|&t| robot_fit.model.to_reference(t) - opts.robot_log_latency_ns)
        .collect();
    let valid: Vec<bool> = ee.status.iter().map(|s| s.has_pose()).collect();
    let sync_fit = clocks.get("tracker").cloned();
    let initial = match &sync_fit {
        Some(f) => f.model,
        None => initial_tracker_guess(&ee.t_dev_ns, &robot_t),
    };
    let pose_of = |name: &str, t: &crate::ingest::case::RegisteredTransform| {
        t.matrix.to_pose(1e-3).map_err(|why| {
            Error::invalid(
                case.path(&case.manifest.files.registration),
                format!("{name}.matrix: {why}"),
            )
        })
    };
    let base_from_tracker = registration
        .robot_base_from_tracker
        .as_ref()
        .map(|t| pose_of("robot_base_from_tracker", t))
        .transpose()?;
    let blade_from_marker = pose_of("blade_from_ee_marker", &registration.blade_from_ee_marker)?;
    let pending = clocks
        .pending
        .iter()
        .find(|(s, _)| s == "tracker")
        .map(|(_, why)| why.clone());
    let (motion, seed) = calibrate(
        &TrackerPoses {
            t_dev_ns: &ee.t_dev_ns,
            valid: &valid,
            translation_mm: &ee.translation_mm,
            rotation_wxyz: &ee.rotation_wxyz,
        },
        &RobotPoses {
            t_ns: &robot_t,
            translation_mm: &robot.tcp_translation_mm,
            rotation_wxyz: &robot.tcp_rotation_wxyz,
        },
        &initial,
        base_from_tracker.as_ref(),
        &blade_from_marker,
        &opts.motion,
    )
    .map_err(|why| {
        let msg = match &pending {
            Some(p) => format!(
                "tracker clock: no evidence to align it: no sync events place it ({p}), and the motion-based calibration against the robot failed: {why}"
            ),
            None => format!(
                "tracker clock: the sync events place it, but the motion-based calibration against the robot failed, so its latency cannot be separated: {why}"
            ),
        };
        Error::invalid(&streams.tracking.source, msg)
    })?;
    let m = motion.measured_from_device;
    // The robot clock's own error moves the measurement map with it.
    let robot_sigma = robot_fit.span_uncertainty_ns();
    let m_sigma = (motion.offset_uncertainty_ns.powi(2) + robot_sigma.powi(2)).sqrt();
    let skew_sigma =
        (motion.skew_uncertainty_ppm.powi(2) + robot_fit.skew_uncertainty_ppm.powi(2)).sqrt();
    let mut fit = ClockFit {
        stream: "tracker".into(),
        evidence: Evidence::Motion,
        method: FitMethod::PoseResiduals,
        model: m,
        pairs: motion.samples,
        inliers: motion.samples,
        residual_rms_ns: 0.0,
        residual_max_ns: 0,
        offset_uncertainty_ns: m_sigma,
        skew_uncertainty_ppm: skew_sigma,
        assumed_min_delay_ns: 0,
        assumed_max_delay_ns: None,
        device_span_ns: motion.device_span_ns,
        notes: Vec::new(),
        evidence_pairs: Vec::new(),
    };
    fit.notes.push(format!(
        "measurement time from pose residuals against the {robot_name} TCP: {} samples, marker residual {:.3} mm / {:.4}° rms, skew {:+.3} ± {:.3} ppm, {} windows with {:.1} µs rms shift (reduced χ² {:.2})",
        motion.samples,
        motion.residual_rms_mm,
        motion.residual_rms_deg,
        m.skew_ppm,
        skew_sigma,
        motion.windows.len(),
        motion.window_rms_ns * 1e-3,
        motion.window_chi2
    ));
    let (latency_ns, latency_sigma) = match &sync_fit {
        Some(sf) => {
            let (l, l_sigma, rms, inliers) =
                sync_offset_against(&sf.evidence_pairs, &m, opts.gate_mads);
            fit.evidence = Evidence::TrackerSyncsAndMotion;
            fit.model.reference_epoch_ns += l.round() as i64;
            fit.pairs = sf.pairs;
            fit.inliers = inliers;
            fit.residual_rms_ns = rms;
            fit.residual_max_ns = sf.residual_max_ns;
            fit.assumed_min_delay_ns = sf.assumed_min_delay_ns;
            // An offset error of the measurement time cancels in `m + L`; its skew error stays.
            fit.offset_uncertainty_ns = l_sigma.max(1.0);
            fit.device_span_ns = [
                sf.device_span_ns[0].min(motion.device_span_ns[0]),
                sf.device_span_ns[1].max(motion.device_span_ns[1]),
            ];
            let d = sf.model.skew_ppm - m.skew_ppm;
            let tol = 3.0 * (sf.skew_uncertainty_ppm.powi(2) + skew_sigma.powi(2)).sqrt() + 0.5;
            fit.notes.push(format!(
                "offset from the lower envelope of {inliers}/{} sync events against the measurement time (latency {:.3} ± {:.3} ms); the syncs alone give skew {:+.3} ± {:.3} ppm{}",
                sf.pairs,
                l * 1e-6,
                (l_sigma.powi(2) + m_sigma.powi(2)).sqrt() * 1e-6,
                sf.model.skew_ppm,
                sf.skew_uncertainty_ppm,
                if d.abs() > tol {
                    format!(", {d:+.3} ppm from the motion's: the latency drifts or a clock model is wrong")
                } else {
                    String::new()
                }
            ));
            fit.notes.extend(sf.notes.iter().cloned());
            (l.round() as i64, (l_sigma.powi(2) + m_sigma.powi(2)).sqrt())
        }
        None => {
            let l = opts.tracker_latency_ns;
            fit.model.reference_epoch_ns += l;
            fit.notes.push(format!(
                "no shared event separates the latency from the clock ({}): the fit is the measurement time plus the assumed latency {:.3} ms (clock.tracker_latency_ms)",
                pending.as_deref().unwrap_or("no tracker syncs"),
                l as f64 * 1e-6
            ));
            // Assumed, not measured: its σ is the measurement time's (not gated).
            (l, m_sigma)
        }
    };
    if motion.check.is_none() {
        fit.notes.push(format!(
            "no robot_base_from_tracker in the registration: estimated from the motion (marker residual {:.3} mm rms), in provenance.motion",
            motion.residual_rms_mm
        ));
    }
    if let Some(c) = &motion.check {
        fit.notes
            .push(format!("registration against the motion: {}", c.summary()));
    }
    clocks.pending.retain(|(s, _)| s != "tracker");
    match clocks.fits.iter_mut().find(|f| f.stream == "tracker") {
        Some(slot) => *slot = fit,
        None => clocks.fits.insert(1.min(clocks.fits.len()), fit),
    }
    let latency = LatencyEstimate {
        latency_ns,
        peak_correlation: seed.peak_correlation,
        uncertainty_ns: latency_sigma.round() as i64,
        motion_deg: seed.motion_deg,
        coarse_curve: seed.coarse_curve,
    };
    Ok((clocks, latency, motion))
}
