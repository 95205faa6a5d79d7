//! `Streams` + clock models → [`Timeline`]: one row per grid step (25 ms by default) over
//! the span where the required streams overlap, every cell with its validity and the age
//! of the nearest real sample. Poses interpolate only between two valid bracketing samples
//! ([`super::query`]); robot rows linearly; RGB-D frames by nearest-within half a period;
//! phases by hold; each motion command lands on exactly one step.

use rayon::prelude::*;
use serde::Serialize;

use super::query::{
    InterpolationLimits, Invalid, PoseSeries, interpolate_rows, latest_at, nearest_within,
};
use crate::error::{Error, Result};
use crate::geom::Pose;
use crate::ingest::case::{Bone, Plan, Registration};
use crate::ingest::case_streams::{Case, Streams};
use crate::ingest::console::ConsoleEvent;
use crate::ingest::stream::PoseStream;
use crate::time::ClockModel;

/// How each stream's device clock maps onto the reference (console) clock.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct AlignClocks {
    /// Tracker `Time [sec]` → reference.
    pub tracker: ClockModel,
    /// A tracker pose stamped `t` was measured at `tracker(t) − tracker_latency_ns`.
    pub tracker_latency_ns: i64,
    /// Robot controller clock → reference.
    pub robot: ClockModel,
    /// A robot row stamped `t` holds the state of `robot(t) − robot_latency_ns` (the log's
    /// own latency, `clock.robot_log_latency_ms`).
    pub robot_latency_ns: i64,
    /// Camera hardware clock → reference.
    pub camera: ClockModel,
}

/// Options of the grid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AlignOptions {
    /// Grid step, ns (default 25 ms).
    pub step_ns: i64,
    /// Tracker pose interpolation limits (default: 50 ms gap, 30° step).
    pub tracker: InterpolationLimits,
    /// Largest gap between two robot samples that is interpolated, ns (default 50 ms).
    pub robot_max_gap_ns: i64,
    /// Build although a clock fit's uncertainty exceeds `clock.max_uncertainty_ms`; the
    /// opt-in is recorded in the provenance and flagged by the QA report.
    pub accept_uncertain_clocks: bool,
}

impl Default for AlignOptions {
    fn default() -> Self {
        AlignOptions {
            step_ns: 25_000_000,
            tracker: InterpolationLimits::default(),
            robot_max_gap_ns: 50_000_000,
            accept_uncertain_clocks: false,
        }
    }
}

/// The grid: `start_ns + k · step_ns` for `k < len`, reference clock.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Grid {
    /// First step, ns (a multiple of `step_ns`).
    pub start_ns: i64,
    /// Step, ns.
    pub step_ns: i64,
    /// Number of steps.
    pub len: usize,
}

impl Grid {
    /// Time of step `k`.
    pub fn t(&self, k: usize) -> i64 {
        self.start_ns + k as i64 * self.step_ns
    }

    /// The grid over the intersection of `spans` (`name, first, last` in reference ns),
    /// aligned to multiples of `step_ns`. Streams that do not overlap are an error naming them.
    pub fn over(spans: &[(&str, i64, i64)], step_ns: i64) -> std::result::Result<Grid, String> {
        if step_ns <= 0 {
            return Err(format!("grid step must be positive, got {step_ns} ns"));
        }
        let (start_name, start) = spans
            .iter()
            .map(|s| (s.0, s.1))
            .max_by_key(|s| s.1)
            .ok_or("no streams")?;
        let (end_name, end) = spans
            .iter()
            .map(|s| (s.0, s.2))
            .min_by_key(|s| s.1)
            .ok_or("no streams")?;
        let first = start.div_euclid(step_ns) * step_ns
            + if start.rem_euclid(step_ns) == 0 {
                0
            } else {
                step_ns
            };
        if first > end {
            return Err(format!(
                "the required streams do not overlap: {start_name} starts at {start} ns, after {end_name} ends at {end} ns (reference clock)"
            ));
        }
        Ok(Grid {
            start_ns: first,
            step_ns,
            len: ((end - first) / step_ns) as usize + 1,
        })
    }
}

/// One pose per grid step (tracker frame `tracker_from_<tool>`).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct PoseColumn {
    /// Tool name.
    pub name: String,
    /// Whether the cell has a pose.
    pub valid: Vec<bool>,
    /// Why not, where not.
    pub invalid: Vec<Option<Invalid>>,
    /// Signed age of the nearest sample used, ns (0 where invalid).
    pub age_ns: Vec<i64>,
    /// Rotation `[w, x, y, z]` (NaN where invalid).
    pub rotation_wxyz: Vec<[f64; 4]>,
    /// Translation, mm (NaN where invalid).
    pub translation_mm: Vec<[f64; 3]>,
}

/// The aligned case: one row per grid step, column-oriented.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Timeline {
    /// The grid.
    pub grid: Grid,
    /// The clocks used.
    pub clocks: AlignClocks,
    /// End-effector marker, femur marker, tibia marker.
    pub end_effector: PoseColumn,
    /// Femur marker.
    pub femur: PoseColumn,
    /// Tibia marker.
    pub tibia: PoseColumn,
    /// Joint count of the robot rows.
    pub joints: usize,
    /// Robot cell valid.
    pub robot_valid: Vec<bool>,
    /// Robot age, ns.
    pub robot_age_ns: Vec<i64>,
    /// Joint positions, rad, `joints` per step (NaN where invalid).
    pub q_rad: Vec<f64>,
    /// Joint velocities, rad/s (empty when the log has none).
    pub qd_rad_s: Vec<f64>,
    /// Joint torques, N·m (empty when the log has none).
    pub tau_nm: Vec<f64>,
    /// Index of the RGB-D frame within half a frame period (`None`: no frame).
    pub rgbd_frame: Vec<Option<u32>>,
    /// Signed age of that frame, ns.
    pub rgbd_age_ns: Vec<i64>,
    /// Plane of the phase in progress (latest phase start not yet ended).
    pub phase_plane: Vec<Option<&'static str>>,
    /// Index into `Streams::console.events` of the motion command landing on this step.
    pub command: Vec<Option<u32>>,
    /// `femur_marker_from_ee_marker` (valid where both tools are).
    pub femur_from_ee: RelativeColumn,
    /// `tibia_marker_from_ee_marker`.
    pub tibia_from_ee: RelativeColumn,
    /// `femur_marker_from_tibia_marker`.
    pub femur_from_tibia: RelativeColumn,
    /// The blade against the active phase's planned plane, in that bone's CT frame.
    pub blade_plane: Vec<Option<BladePlane>>,
}

/// A relative transform per step between two tracked tools.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct RelativeColumn {
    /// Both tools valid at the step.
    pub valid: Vec<bool>,
    /// Rotation `[w, x, y, z]` (NaN where invalid).
    pub rotation_wxyz: Vec<[f64; 4]>,
    /// Translation, mm (NaN where invalid).
    pub translation_mm: Vec<[f64; 3]>,
}

/// The saw blade relative to a planned plane.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct BladePlane {
    /// Plane id.
    pub plane: &'static str,
    /// Signed distance of the blade origin from the plane along its normal, mm (positive on
    /// the resected side).
    pub distance_mm: f64,
    /// Angle between the blade normal (its z axis) and the plane normal, degrees, 0..90
    /// (the blade may be flipped).
    pub angle_deg: f64,
}

impl PoseColumn {
    /// The pose at step `k`, if valid.
    pub fn pose(&self, k: usize) -> Option<Pose> {
        self.valid[k].then(|| pose_of(self.rotation_wxyz[k], self.translation_mm[k]))
    }
}

fn pose_of(q: [f64; 4], t: [f64; 3]) -> Pose {
    Pose::from_parts(
        nalgebra::Translation3::new(t[0], t[1], t[2]),
        nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            q[0], q[1], q[2], q[3],
        )),
    )
}

fn relative(a: &PoseColumn, b: &PoseColumn) -> RelativeColumn {
    // a_from_b = (tracker_from_a)⁻¹ · tracker_from_b
    let mut c = RelativeColumn::default();
    for k in 0..a.valid.len() {
        match (a.pose(k), b.pose(k)) {
            (Some(pa), Some(pb)) => {
                let r = pa.inverse() * pb;
                let q = r.rotation;
                let v = r.translation.vector;
                c.valid.push(true);
                c.rotation_wxyz
                    .push(crate::ingest::stream::canonical_wxyz([q.w, q.i, q.j, q.k]));
                c.translation_mm.push([v.x, v.y, v.z]);
            }
            _ => {
                c.valid.push(false);
                c.rotation_wxyz.push([f64::NAN; 4]);
                c.translation_mm.push([f64::NAN; 3]);
            }
        }
    }
    c
}

/// Blade origin distance and normal angle to `plane` for `ct_from_blade`.
pub fn blade_against_plane(
    ct_from_blade: &Pose,
    plane: &crate::ingest::case::PlannedPlane,
) -> (f64, f64) {
    let n = nalgebra::Vector3::from(plane.normal);
    let o = ct_from_blade.translation.vector;
    let z = ct_from_blade.rotation * nalgebra::Vector3::z();
    (
        n.dot(&o) - plane.offset_mm,
        z.dot(&n).abs().min(1.0).acos().to_degrees(),
    )
}

fn tool_times(tool: &PoseStream, clock: &ClockModel, latency_ns: i64) -> Vec<i64> {
    tool.t_dev_ns
        .iter()
        .map(|&t| clock.to_reference(t) - latency_ns)
        .collect()
}

fn pose_column(
    tool: &PoseStream,
    clocks: &AlignClocks,
    grid: &Grid,
    limits: &InterpolationLimits,
) -> PoseColumn {
    let t = tool_times(tool, &clocks.tracker, clocks.tracker_latency_ns);
    let valid: Vec<bool> = tool.status.iter().map(|s| s.has_pose()).collect();
    let series = PoseSeries {
        t_ns: &t,
        valid: &valid,
        rotation_wxyz: &tool.rotation_wxyz,
        translation_mm: &tool.translation_mm,
    };
    let cells: Vec<_> = (0..grid.len)
        .into_par_iter()
        .map(|k| series.at(grid.t(k), limits))
        .collect();
    let mut c = PoseColumn {
        name: tool.name.clone(),
        ..Default::default()
    };
    for cell in cells {
        match cell {
            Ok(p) => {
                let q = p.pose.rotation;
                let v = p.pose.translation.vector;
                c.valid.push(true);
                c.invalid.push(None);
                c.age_ns.push(p.age_ns);
                c.rotation_wxyz
                    .push(crate::ingest::stream::canonical_wxyz([q.w, q.i, q.j, q.k]));
                c.translation_mm.push([v.x, v.y, v.z]);
            }
            Err(why) => {
                c.valid.push(false);
                c.invalid.push(Some(why));
                c.age_ns.push(0);
                c.rotation_wxyz.push([f64::NAN; 4]);
                c.translation_mm.push([f64::NAN; 3]);
            }
        }
    }
    c
}

/// Checks strictly increasing reference times; a clock that jumps backwards is an error.
fn check_monotonic(name: &str, source: &std::path::Path, t: &[i64]) -> Result<()> {
    if let Some(k) = t.windows(2).position(|w| w[1] <= w[0]) {
        return Err(Error::invalid(
            source,
            format!(
                "{name}: sample {} at {} ns is not after sample {} at {} ns on the reference clock",
                k + 1,
                t[k + 1],
                k,
                t[k]
            ),
        ));
    }
    Ok(())
}

/// Builds the timeline of `case` from its streams and clock models. The tracker and the
/// robot log are required; the grid spans where both (all tools) have samples.
pub fn build_timeline(
    case: &Case,
    streams: &Streams,
    plan: &Plan,
    registration: &Registration,
    clocks: &AlignClocks,
    options: &AlignOptions,
) -> Result<Timeline> {
    let roles = &case.manifest.tools;
    let tool = |name: &str| {
        streams.tracking.tool(name).ok_or_else(|| {
            Error::invalid(
                case.path("case.toml"),
                format!(
                    "tools: {name:?} is not a tool of {}",
                    streams.tracking.source.display()
                ),
            )
        })
    };
    let (ee, femur, tibia) = (
        tool(&roles.end_effector)?,
        tool(&roles.femur)?,
        tool(&roles.tibia)?,
    );
    let robot = streams
        .robot
        .as_ref()
        .or(streams.robot_mcap.as_ref())
        .ok_or_else(|| {
            Error::invalid(
                case.path("case.toml"),
                "the timeline needs a robot log (files.robot_csv or files.robot_mcap)",
            )
        })?;
    let robot_t: Vec<i64> = robot
        .t_dev_ns
        .iter()
        .map(|&t| clocks.robot.to_reference(t) - clocks.robot_latency_ns)
        .collect();
    check_monotonic("robot", &robot.source, &robot_t)?;
    let mut spans = Vec::new();
    for t in [ee, femur, tibia] {
        let rt = tool_times(t, &clocks.tracker, clocks.tracker_latency_ns);
        check_monotonic(
            &format!("tracker tool {}", t.name),
            &streams.tracking.source,
            &rt,
        )?;
        if let (Some(&a), Some(&b)) = (rt.first(), rt.last()) {
            spans.push((t.name.as_str(), a, b));
        }
    }
    if let (Some(&a), Some(&b)) = (robot_t.first(), robot_t.last()) {
        spans.push(("robot", a, b));
    }
    let grid = Grid::over(&spans, options.step_ns).map_err(|m| Error::invalid(&case.dir, m))?;

    let ((end_effector, femur_col), tibia_col) = rayon::join(
        || {
            rayon::join(
                || pose_column(ee, clocks, &grid, &options.tracker),
                || pose_column(femur, clocks, &grid, &options.tracker),
            )
        },
        || pose_column(tibia, clocks, &grid, &options.tracker),
    );

    // Robot rows.
    let j = robot.joints();
    let mut tl_q = vec![f64::NAN; grid.len * j];
    let has_qd = !robot.qd_rad_s.is_empty();
    let has_tau = !robot.tau_nm.is_empty();
    let mut tl_qd = if has_qd {
        vec![f64::NAN; grid.len * j]
    } else {
        Vec::new()
    };
    let mut tl_tau = if has_tau {
        vec![f64::NAN; grid.len * j]
    } else {
        Vec::new()
    };
    let mut robot_valid = vec![false; grid.len];
    let mut robot_age = vec![0i64; grid.len];
    for k in 0..grid.len {
        let at = grid.t(k);
        if let Ok(age) = interpolate_rows(
            &robot_t,
            &robot.q_rad,
            j,
            at,
            options.robot_max_gap_ns,
            &mut tl_q[k * j..(k + 1) * j],
        ) {
            robot_valid[k] = true;
            robot_age[k] = age;
            if has_qd {
                let _ = interpolate_rows(
                    &robot_t,
                    &robot.qd_rad_s,
                    j,
                    at,
                    options.robot_max_gap_ns,
                    &mut tl_qd[k * j..(k + 1) * j],
                );
            }
            if has_tau {
                let _ = interpolate_rows(
                    &robot_t,
                    &robot.tau_nm,
                    j,
                    at,
                    options.robot_max_gap_ns,
                    &mut tl_tau[k * j..(k + 1) * j],
                );
            }
        }
    }

    // RGB-D: nearest frame within half a period.
    let mut rgbd_frame = vec![None; grid.len];
    let mut rgbd_age = vec![0i64; grid.len];
    if let Some((index, _)) = &streams.rgbd {
        let t: Vec<i64> = index
            .frames
            .iter()
            .map(|f| clocks.camera.to_reference(f.t_dev_ns))
            .collect();
        check_monotonic("rgbd", &index.source, &t)?;
        let half = case.manifest.clock.camera_period_ns().unwrap_or(0) / 2;
        for k in 0..grid.len {
            if let Some((i, age)) = nearest_within(&t, grid.t(k), half) {
                rgbd_frame[k] = Some(i as u32);
                rgbd_age[k] = age;
            }
        }
    }

    // Console: phases by hold, each command on the step nearest to it (ties to the later step).
    let events = &streams.console.events;
    let mut phase_at: Vec<(i64, Option<&'static str>)> = Vec::new();
    let mut command = vec![None; grid.len];
    let half_step = grid.step_ns / 2;
    for (i, e) in events.iter().enumerate() {
        match &e.event {
            ConsoleEvent::PhaseStart { plane, .. } => phase_at.push((e.t_ns, Some(*plane))),
            ConsoleEvent::PhaseEnd { .. } => phase_at.push((e.t_ns, None)),
            ConsoleEvent::Command(_) => {
                let k = (e.t_ns - grid.start_ns + half_step).div_euclid(grid.step_ns);
                if k < 0 || k >= grid.len as i64 {
                    continue; // outside the grid: reported by the QA stage, not placed
                }
                let k = k as usize;
                if let Some(prev) = command[k] {
                    return Err(Error::at_line(
                        case.path(&case.manifest.files.console),
                        e.line,
                        format!(
                            "two motion commands on one {} ms grid step (this and line {}): use a finer grid step",
                            grid.step_ns / 1_000_000,
                            events[prev as usize].line
                        ),
                    ));
                }
                command[k] = Some(i as u32);
            }
            _ => {}
        }
    }
    let phase_t: Vec<i64> = phase_at.iter().map(|p| p.0).collect();
    let phase_plane: Vec<Option<&'static str>> = (0..grid.len)
        .map(|k| latest_at(&phase_t, grid.t(k)).and_then(|i| phase_at[i].1))
        .collect();

    // The SE(3) graph and the blade against the active plane.
    let femur_from_ee = relative(&femur_col, &end_effector);
    let tibia_from_ee = relative(&tibia_col, &end_effector);
    let femur_from_tibia = relative(&femur_col, &tibia_col);
    let rigid = |t: &crate::ingest::case::RegisteredTransform, name: &str| {
        t.matrix.to_pose(1e-6).map_err(|why| {
            Error::invalid(
                case.path(&case.manifest.files.registration),
                format!("{name}: {why}"),
            )
        })
    };
    let ee_from_blade =
        rigid(&registration.blade_from_ee_marker, "blade_from_ee_marker")?.inverse();
    let femur_marker_from_ct = rigid(&registration.femur_marker_from_ct, "femur_marker_from_ct")?;
    let tibia_marker_from_ct = rigid(&registration.tibia_marker_from_ct, "tibia_marker_from_ct")?;
    let blade_plane = (0..grid.len)
        .map(|k| {
            let id = phase_plane[k]?;
            let plane = plan.planes.iter().find(|p| p.id == id)?;
            let (bone, marker_from_ct) = match plane.bone {
                Bone::Femur => (&femur_col, &femur_marker_from_ct),
                Bone::Tibia => (&tibia_col, &tibia_marker_from_ct),
            };
            let ct_from_blade =
                (bone.pose(k)? * marker_from_ct).inverse() * end_effector.pose(k)? * ee_from_blade;
            let (distance_mm, angle_deg) = blade_against_plane(&ct_from_blade, plane);
            Some(BladePlane {
                plane: id,
                distance_mm,
                angle_deg,
            })
        })
        .collect();

    Ok(Timeline {
        grid,
        clocks: *clocks,
        end_effector,
        femur: femur_col,
        tibia: tibia_col,
        joints: j,
        robot_valid,
        robot_age_ns: robot_age,
        q_rad: tl_q,
        qd_rad_s: tl_qd,
        tau_nm: tl_tau,
        rgbd_frame,
        rgbd_age_ns: rgbd_age,
        phase_plane,
        command,
        femur_from_ee,
        tibia_from_ee,
        femur_from_tibia,
        blade_plane,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_spans_the_overlap_on_step_multiples() {
        let g = Grid::over(&[("a", 10, 1_000), ("b", 130, 2_000)], 25).unwrap();
        assert_eq!((g.start_ns, g.len), (150, 35));
        assert_eq!(g.t(g.len - 1), 1_000);
        let g = Grid::over(&[("a", -60, 60)], 25).unwrap();
        assert_eq!((g.start_ns, g.len), (-50, 5));
        let e = Grid::over(&[("tracker", 0, 100), ("robot", 200, 300)], 25).unwrap_err();
        assert!(
            e.contains("robot starts at 200 ns, after tracker ends at 100 ns"),
            "{e}"
        );
    }
}
