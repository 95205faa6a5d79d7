//! [`CaseSeries`]: what the QA report (`crate::report`) plots that the dataset's shards do
//! not hold — stream coverage in raw sample times, clock-fit residuals, the tracker's own RMS
//! error, the plan's planes and the CUT spans. `build` writes it as
//! `cases/<id>.series.json`; long series are thinned to at most [`MAX_POINTS`] points. It
//! lives in `export` (it reads a prepared case) and is re-exported as
//! `report::case_series`, so the layers still point one way.

use serde::{Deserialize, Serialize};

use super::build::PreparedCase;
use super::curation::{CutSpan, cut_spans};
use crate::ingest::console::ConsoleEvent;
use crate::time::ClockModel;

/// Most points kept per plotted series.
pub const MAX_POINTS: usize = 2000;

/// The grid of the case's timeline (reference clock).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct GridSpan {
    /// Time of step 0, ns.
    pub start_ns: i64,
    /// Step, ns.
    pub step_ns: i64,
    /// Steps.
    pub len: usize,
}

/// One stream's samples on the reference clock.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StreamCoverage {
    /// `console`, a tracker tool name, `robot`, `robot_mcap`, `camera`.
    pub name: String,
    /// First sample, ns.
    pub first_ns: i64,
    /// Last sample, ns.
    pub last_ns: i64,
    /// Samples.
    pub samples: usize,
    /// Stretches without data `[from, to]`, ns: tracker samples without a pose, robot gaps
    /// longer than three periods.
    pub gaps_ns: Vec<[i64; 2]>,
    /// Dropped frames (camera counter gaps), estimated times, ns.
    pub dropped_ns: Vec<i64>,
}

/// A stream's clock-fit residuals: the evidence against the fitted model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClockResiduals {
    /// Stream.
    pub stream: String,
    /// What a residual is (e.g. `console time − model(frame time)`).
    pub meaning: String,
    /// Reference time of each evidence pair, ns.
    pub t_ns: Vec<i64>,
    /// Residual, ns.
    pub residual_ns: Vec<f64>,
}

/// The tracker's own fit error of one tool over time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ToolRms {
    /// Tool name.
    pub tool: String,
    /// Reference time, ns (the largest error of each thinned bucket).
    pub t_ns: Vec<i64>,
    /// RMS marker error, mm.
    pub rms_mm: Vec<f32>,
}

/// A planned plane, for drawing it on the key views.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanePlot {
    /// Plane id.
    pub id: String,
    /// Bone.
    pub bone: crate::ingest::case::Bone,
    /// Unit normal, LPS.
    pub normal: [f64; 3],
    /// Entry point, LPS mm.
    pub entry_mm: [f64; 3],
    /// Unit direction of saw travel.
    pub cut_direction: [f64; 3],
    /// Planned travel, mm.
    pub cut_depth_mm: f64,
}

/// Everything the report needs beyond the shards and the case record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CaseSeries {
    /// Case id.
    pub case_id: String,
    /// The timeline's grid.
    pub grid: GridSpan,
    /// Tracker tool roles: end effector, femur, tibia (names as in the streams).
    pub tools: [String; 3],
    /// Every stream's coverage.
    pub streams: Vec<StreamCoverage>,
    /// Clock-fit residuals per fitted stream.
    pub clock_residuals: Vec<ClockResiduals>,
    /// Tracker RMS error per tool.
    pub tracker_rms: Vec<ToolRms>,
    /// The plan's planes.
    pub planes: Vec<PlanePlot>,
    /// The CUTs on the grid.
    pub cuts: Vec<CutSpan>,
}

fn thin<T: Copy>(v: &[T]) -> Vec<T> {
    let stride = v.len().div_ceil(MAX_POINTS).max(1);
    v.iter().step_by(stride).copied().collect()
}

fn model(p: &PreparedCase, stream: &str) -> ClockModel {
    p.aligned
        .provenance
        .clocks
        .get(stream)
        .map_or(ClockModel::IDENTITY, |f| f.model)
}

/// The series of a prepared case.
pub fn case_series(p: &PreparedCase) -> CaseSeries {
    let tl = &p.aligned.timeline;
    let s = &p.streams;
    let tracker = tl.clocks.tracker;
    let lat = tl.clocks.tracker_latency_ns;
    let mut streams = Vec::new();

    let ev: Vec<i64> = s.console.events.iter().map(|e| e.t_ns).collect();
    streams.push(StreamCoverage {
        name: "console".into(),
        first_ns: ev.first().copied().unwrap_or(0),
        last_ns: ev.last().copied().unwrap_or(0),
        samples: ev.len(),
        gaps_ns: Vec::new(),
        dropped_ns: Vec::new(),
    });
    let roles = &p.case.manifest.tools;
    let tools = [
        roles.end_effector.clone(),
        roles.femur.clone(),
        roles.tibia.clone(),
    ];
    let mut tracker_rms = Vec::new();
    for name in &tools {
        let Some(t) = s.tracking.tool(name) else {
            continue;
        };
        let ts: Vec<i64> = t
            .t_dev_ns
            .iter()
            .map(|&d| tracker.to_reference(d) - lat)
            .collect();
        let mut gaps = Vec::new();
        let mut start = None;
        for (i, st) in t.status.iter().enumerate() {
            match (st.has_pose(), start) {
                (false, None) => start = Some(i),
                (true, Some(a)) => {
                    gaps.push([ts[a], ts[i - 1]]);
                    start = None;
                }
                _ => {}
            }
        }
        if let Some(a) = start {
            gaps.push([ts[a], ts[ts.len() - 1]]);
        }
        streams.push(StreamCoverage {
            name: name.clone(),
            first_ns: ts.first().copied().unwrap_or(0),
            last_ns: ts.last().copied().unwrap_or(0),
            samples: ts.len(),
            gaps_ns: gaps,
            dropped_ns: Vec::new(),
        });
        // The largest error of each bucket, so spikes survive thinning.
        let pts: Vec<(i64, f32)> = ts
            .iter()
            .zip(&t.rms_mm)
            .filter(|(_, r)| r.is_finite())
            .map(|(&a, &b)| (a, b))
            .collect();
        let bucket = pts.len().div_ceil(MAX_POINTS).max(1);
        let (mut tt, mut rr) = (Vec::new(), Vec::new());
        for c in pts.chunks(bucket) {
            if let Some(m) = c.iter().max_by(|a, b| a.1.total_cmp(&b.1)) {
                tt.push(m.0);
                rr.push(m.1);
            }
        }
        tracker_rms.push(ToolRms {
            tool: name.clone(),
            t_ns: tt,
            rms_mm: rr,
        });
    }
    for (name, r) in [("robot", &s.robot), ("robot_mcap", &s.robot_mcap)] {
        let Some(r) = r else { continue };
        let m = model(p, name);
        let ts: Vec<i64> = r.t_dev_ns.iter().map(|&d| m.to_reference(d)).collect();
        let mut dts: Vec<i64> = ts.windows(2).map(|w| w[1] - w[0]).collect();
        dts.sort_unstable();
        let period = dts.get(dts.len() / 2).copied().unwrap_or(0);
        let gaps = ts
            .windows(2)
            .filter(|w| period > 0 && w[1] - w[0] > 3 * period)
            .map(|w| [w[0], w[1]])
            .collect();
        streams.push(StreamCoverage {
            name: name.into(),
            first_ns: ts.first().copied().unwrap_or(0),
            last_ns: ts.last().copied().unwrap_or(0),
            samples: ts.len(),
            gaps_ns: gaps,
            dropped_ns: Vec::new(),
        });
    }
    let camera = model(p, "camera");
    if let Some((index, _)) = &s.rgbd {
        let ts: Vec<i64> = index
            .frames
            .iter()
            .map(|f| camera.to_reference(f.t_dev_ns))
            .collect();
        let period = p.case.manifest.clock.camera_period_ns().unwrap_or(0);
        let mut dropped = Vec::new();
        for g in &index.dropped {
            // The frame before the gap, then one period per missing counter.
            let before = index.frames.partition_point(|f| f.counter < g.first);
            if let Some(i) = before.checked_sub(1) {
                for c in g.first..=g.last {
                    dropped.push(ts[i] + (c - index.frames[i].counter) as i64 * period);
                }
            }
        }
        streams.push(StreamCoverage {
            name: "camera".into(),
            first_ns: ts.first().copied().unwrap_or(0),
            last_ns: ts.last().copied().unwrap_or(0),
            samples: ts.len(),
            gaps_ns: Vec::new(),
            dropped_ns: dropped,
        });
    }

    CaseSeries {
        case_id: p.case.manifest.case_id.clone(),
        grid: GridSpan {
            start_ns: tl.grid.start_ns,
            step_ns: tl.grid.step_ns,
            len: tl.grid.len,
        },
        tools,
        streams,
        clock_residuals: clock_residuals(p),
        tracker_rms,
        planes: p
            .preop
            .plan
            .planes
            .iter()
            .map(|q| PlanePlot {
                id: q.id.clone(),
                bone: q.bone,
                normal: q.normal,
                entry_mm: q.entry_mm,
                cut_direction: q.cut_direction,
                cut_depth_mm: q.cut_depth_mm,
            })
            .collect(),
        cuts: cut_spans(p),
    }
}

/// The evidence of each fit against its model: tracker syncs (console time − model(frame
/// time)), robot output edges (model(edge row) − console command), MCAP and camera arrivals
/// (arrival − model(stamp)).
fn clock_residuals(p: &PreparedCase) -> Vec<ClockResiduals> {
    let s = &p.streams;
    let mut out = Vec::new();
    let push =
        |out: &mut Vec<ClockResiduals>, stream: &str, meaning: &str, pts: Vec<(i64, f64)>| {
            if pts.is_empty() {
                return;
            }
            let pts = thin(&pts);
            out.push(ClockResiduals {
                stream: stream.into(),
                meaning: meaning.into(),
                t_ns: pts.iter().map(|p| p.0).collect(),
                residual_ns: pts.iter().map(|p| p.1).collect(),
            });
        };
    // Tracker: each sync names a frame; its device time from any tool's frame counter.
    let m = model(p, "tracker");
    if let Some(tool) = s.tracking.tools.iter().find(|t| !t.counter.is_empty()) {
        let pts = s
            .console
            .events
            .iter()
            .filter_map(|e| match e.event {
                ConsoleEvent::SyncTracker { frame } => {
                    let i = tool.counter.binary_search(&frame).ok()?;
                    Some((e.t_ns, (e.t_ns - m.to_reference(tool.t_dev_ns[i])) as f64))
                }
                _ => None,
            })
            .collect();
        push(&mut out, "tracker", "console sync − model(frame time)", pts);
    }
    // Robot CSV: output edges against the preceding console command.
    if let Some(r) = &s.robot {
        let m = model(p, "robot");
        let cmds: Vec<i64> = s
            .console
            .events
            .iter()
            .filter(|e| matches!(e.event, ConsoleEvent::SyncRobot { .. }))
            .map(|e| e.t_ns)
            .collect();
        let pts = r
            .digital_out
            .windows(2)
            .enumerate()
            .filter(|(_, w)| w[0] != w[1])
            .filter_map(|(i, _)| {
                let t = m.to_reference(r.t_dev_ns[i + 1]);
                let j = cmds.partition_point(|&c| c <= t).checked_sub(1)?;
                Some((t, (t - cmds[j]) as f64))
            })
            .collect();
        push(
            &mut out,
            "robot",
            "model(output edge) − console command",
            pts,
        );
    }
    if let Some(r) = &s.robot_mcap {
        let m = model(p, "robot_mcap");
        let pts = r
            .t_dev_ns
            .iter()
            .zip(&r.arrival_ns)
            .filter(|(d, _)| **d != 0)
            .map(|(&d, &a)| (a, (a - m.to_reference(d)) as f64))
            .collect();
        push(
            &mut out,
            "robot_mcap",
            "log_time − model(header.stamp)",
            pts,
        );
    }
    if let Some((index, _)) = &s.rgbd {
        let m = model(p, "camera");
        let pts = index
            .frames
            .iter()
            .map(|f| {
                (
                    f.arrival_ns,
                    (f.arrival_ns - m.to_reference(f.t_dev_ns)) as f64,
                )
            })
            .collect();
        push(&mut out, "camera", "arrival − model(frame time)", pts);
    }
    out
}
