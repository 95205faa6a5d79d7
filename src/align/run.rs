//! The align stage end to end: clock fits → tracker–robot latency → [`Timeline`], with every
//! estimate kept for the case's provenance.

use serde::Serialize;

use super::clock::{ClockFits, fit_clocks};
use super::latency::{LatencyEstimate, LatencyOptions, RotationSignal, estimate_latency};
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
    /// The tracker–robot latency estimate.
    pub latency: LatencyEstimate,
}

/// The aligned case.
#[derive(Debug, Clone, PartialEq)]
pub struct Aligned {
    /// How the clocks were found.
    pub provenance: AlignProvenance,
    /// The grid.
    pub timeline: Timeline,
}

/// Fits the clocks, estimates the tracker latency against the robot, and builds the timeline.
pub fn align_case(
    case: &Case,
    streams: &Streams,
    plan: &Plan,
    registration: &Registration,
    options: &AlignOptions,
) -> Result<Aligned> {
    let clocks = fit_clocks(streams, case)?;
    let model = |name: &str| -> Result<ClockModel> {
        clocks.get(name).map(|f| f.model).ok_or_else(|| {
            Error::invalid(
                case.path("case.toml"),
                format!("no clock fit for the {name} stream"),
            )
        })
    };
    let tracker = model("tracker")?;
    let (robot_name, robot) = match (&streams.robot, &streams.robot_mcap) {
        (Some(r), _) => ("robot", r),
        (None, Some(r)) => ("robot_mcap", r),
        (None, None) => {
            return Err(Error::invalid(
                case.path("case.toml"),
                "the align stage needs a robot log",
            ));
        }
    };
    let robot_clock = model(robot_name)?;
    let camera = if streams.rgbd.is_some() {
        model("camera")?
    } else {
        ClockModel::IDENTITY
    };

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
    let ta: Vec<i64> = ee
        .t_dev_ns
        .iter()
        .map(|&t| tracker.to_reference(t))
        .collect();
    let va: Vec<bool> = ee.status.iter().map(|s| s.has_pose()).collect();
    let tb: Vec<i64> = robot
        .t_dev_ns
        .iter()
        .map(|&t| robot_clock.to_reference(t))
        .collect();
    let vb = vec![true; tb.len()];
    if robot.tcp_rotation_wxyz.len() != tb.len() {
        return Err(Error::invalid(
            &robot.source,
            "the robot log has no TCP pose: the tracker latency cannot be estimated",
        ));
    }
    let latency = estimate_latency(
        &RotationSignal {
            t_ns: &ta,
            valid: &va,
            rotation_wxyz: &ee.rotation_wxyz,
        },
        &RotationSignal {
            t_ns: &tb,
            valid: &vb,
            rotation_wxyz: &robot.tcp_rotation_wxyz,
        },
        &LatencyOptions::default(),
    )
    .map_err(|why| {
        Error::invalid(
            &streams.tracking.source,
            format!("tracker–robot latency: {why}"),
        )
    })?;
    let align_clocks = AlignClocks {
        tracker,
        tracker_latency_ns: latency.latency_ns,
        robot: robot_clock,
        camera,
    };
    let timeline = build_timeline(case, streams, plan, registration, &align_clocks, options)?;
    Ok(Aligned {
        provenance: AlignProvenance { clocks, latency },
        timeline,
    })
}
