//! Per-plane and per-episode scores: deviation, success at δ, and SPL.

use nalgebra::{Point3, Vector3};
use serde::Serialize;

use super::EvalError;
use super::blade::{BladeGeometry, executed_surface};
use super::chamfer::{Chamfer, chamfer};
use super::frame::{PlaneFrame, Sampling};
use crate::geom::Pose;
use crate::ingest::case::{PLANE_IDS, PlannedPlane};

/// The success tolerance: an episode succeeds when all six planes are executed and their
/// mean deviation is ≤ `delta_mm` (the paper's δ = 1.5 mm).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SuccessCriterion {
    /// δ, mm.
    pub delta_mm: f64,
}

impl Default for SuccessCriterion {
    fn default() -> Self {
        SuccessCriterion { delta_mm: 1.5 }
    }
}

/// The required stand-off of the protocol: `back_mm` before the entry point along the cut
/// and `off_plane_mm` off the plane on the resected side (the generator's 30 mm and 20 mm).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StandOff {
    /// Distance before the entry, against `cut_direction`, mm.
    pub back_mm: f64,
    /// Distance off the plane along its normal, mm.
    pub off_plane_mm: f64,
}

impl Default for StandOff {
    fn default() -> Self {
        StandOff {
            back_mm: 30.0,
            off_plane_mm: 20.0,
        }
    }
}

/// The shortest feasible path of one plane's phase, as waypoints: the end-effector at the
/// phase start → the stand-off → the entry point → the end of the planned cut
/// (`entry + cut_depth_mm · cut_direction`). Its length is `ℓ` of SPL.
pub fn plane_reference_path(
    plane: &PlannedPlane,
    start: Point3<f64>,
    standoff: &StandOff,
) -> [Point3<f64>; 4] {
    let entry = Point3::from(plane.entry_mm);
    let d = Vector3::from(plane.cut_direction);
    let n = Vector3::from(plane.normal);
    [
        start,
        entry - d * standoff.back_mm + n * standoff.off_plane_mm,
        entry,
        entry + d * plane.cut_depth_mm,
    ]
}

/// Length of the polyline through `points`, mm (0 for fewer than two).
pub fn polyline_length_mm(points: &[Point3<f64>]) -> f64 {
    points.windows(2).map(|w| (w[1] - w[0]).norm()).sum()
}

/// One SPL term, `S · ℓ / max(p, ℓ)`: 0 on failure, 1 for a successful episode that took the
/// shortest path, and `ℓ / p` for a successful detour. `ℓ = p = 0` with success gives 1.
pub fn spl_term(success: bool, shortest_mm: f64, path_mm: f64) -> f64 {
    if !success {
        return 0.0;
    }
    let longest = path_mm.max(shortest_mm);
    if longest > 0.0 {
        shortest_mm / longest
    } else {
        1.0
    }
}

/// What was recorded of one plane: the blade poses of its CUT actions and the end-effector
/// (blade origin) positions from the start of its phase to the end of its CUT, both in the
/// CT frame of the plane's bone.
#[derive(Debug, Clone, PartialEq)]
pub struct PlaneExecution {
    /// Plane id.
    pub plane_id: String,
    /// `ct_from_blade` during the plane's CUT actions.
    pub cut_poses: Vec<Pose>,
    /// Blade-origin positions, phase start → end of CUT, CT LPS mm.
    pub path_mm: Vec<Point3<f64>>,
}

/// Everything the scores depend on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EvalConfig {
    /// δ.
    pub criterion: SuccessCriterion,
    /// Blade.
    pub blade: BladeGeometry,
    /// Patch sampling.
    pub sampling: Sampling,
    /// Stand-off of the reference path.
    pub standoff: StandOff,
    /// Blade poses tilted more than this from the planned plane cut nothing of it, degrees.
    pub max_tilt_deg: f64,
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig {
            criterion: SuccessCriterion::default(),
            blade: BladeGeometry::default(),
            sampling: Sampling::default(),
            standoff: StandOff::default(),
            max_tilt_deg: 75.0,
        }
    }
}

/// One plane of one episode.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PlaneScore {
    /// Plane id.
    pub plane: String,
    /// Whether the blade covered any of the window.
    pub executed: bool,
    /// Fraction of the window's samples the blade covered.
    pub coverage: f64,
    /// Deviation, when executed.
    pub deviation: Option<Chamfer>,
    /// Executed and `deviation.mean_mm ≤ δ`.
    pub success: bool,
    /// `p`: the recorded path length, mm.
    pub path_mm: f64,
    /// `ℓ`: the reference path length, mm.
    pub shortest_mm: f64,
    /// `S · ℓ / max(p, ℓ)` for this plane.
    pub spl: f64,
}

/// One episode.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeScore {
    /// The plan's planes, in plan order.
    pub planes: Vec<PlaneScore>,
    /// Mean of the six planes' `deviation.mean_mm`; `None` when a plane is unexecuted.
    pub mean_deviation_mm: Option<f64>,
    /// `S_i`: all six planes executed and `mean_deviation_mm ≤ δ`.
    pub success: bool,
    /// `S_i · ℓ_i / max(p_i, ℓ_i)` with `p_i`, `ℓ_i` summed over the six planes.
    pub spl: f64,
}

/// Scores one episode of `plan` from what was recorded per plane. A plane with no
/// execution, or whose blade never covered its window, is unexecuted and fails the episode.
pub fn score_episode(
    plan: &[PlannedPlane],
    executions: &[PlaneExecution],
    cfg: &EvalConfig,
) -> Result<EpisodeScore, EvalError> {
    let delta = cfg.criterion.delta_mm;
    if !(delta.is_finite() && delta >= 0.0) {
        return Err(EvalError::Config(format!(
            "δ = {delta} mm is not a distance"
        )));
    }
    let mut planes = Vec::with_capacity(plan.len());
    for plane in plan {
        let exec = executions.iter().find(|e| e.plane_id == plane.id);
        let frame = PlaneFrame::of_plane(plane)?;
        let (executed, coverage, deviation, path_mm, shortest_mm) = match exec {
            None => (false, 0.0, None, 0.0, 0.0),
            Some(e) => {
                let start = *e.path_mm.first().ok_or_else(|| {
                    EvalError::Config(format!(
                        "plane {}: an execution without an end-effector path",
                        plane.id
                    ))
                })?;
                let surface = executed_surface(
                    plane,
                    &e.cut_poses,
                    &cfg.blade,
                    &cfg.sampling,
                    cfg.max_tilt_deg,
                )?;
                let planned = frame.planned_patch(plane, &cfg.sampling)?;
                let deviation = chamfer(&planned, &surface.points);
                let reference = plane_reference_path(plane, start, &cfg.standoff);
                (
                    deviation.is_some(),
                    surface.coverage,
                    deviation,
                    polyline_length_mm(&e.path_mm),
                    polyline_length_mm(&reference),
                )
            }
        };
        let success = deviation.is_some_and(|d| d.mean_mm <= delta);
        planes.push(PlaneScore {
            plane: plane.id.clone(),
            executed,
            coverage,
            deviation,
            success,
            path_mm,
            shortest_mm,
            spl: spl_term(success, shortest_mm, path_mm),
        });
    }
    let all_six = PLANE_IDS
        .iter()
        .all(|id| planes.iter().any(|p| p.plane == *id && p.executed));
    let mean_deviation_mm = (all_six && planes.len() == PLANE_IDS.len()).then(|| {
        planes
            .iter()
            .filter_map(|p| p.deviation.map(|d| d.mean_mm))
            .sum::<f64>()
            / planes.len() as f64
    });
    let success = mean_deviation_mm.is_some_and(|m| m <= delta);
    let path: f64 = planes.iter().map(|p| p.path_mm).sum();
    let shortest: f64 = planes.iter().map(|p| p.shortest_mm).sum();
    Ok(EpisodeScore {
        spl: spl_term(success, shortest, path),
        planes,
        mean_deviation_mm,
        success,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spl_terms() {
        assert_eq!(spl_term(true, 100.0, 100.0), 1.0);
        assert_eq!(spl_term(true, 100.0, 200.0), 0.5);
        assert_eq!(
            spl_term(true, 100.0, 80.0),
            1.0,
            "a path shorter than ℓ counts as ℓ"
        );
        assert_eq!(spl_term(false, 100.0, 100.0), 0.0);
        let l = polyline_length_mm(&[
            Point3::new(0.0, 0.0, 0.0),
            Point3::new(3.0, 4.0, 0.0),
            Point3::new(3.0, 4.0, 12.0),
        ]);
        assert_eq!(l, 17.0);
    }
}
