//! The executed cut surface of one plane: the union of the saw blade's cutting rectangles over
//! a sequence of blade poses, sampled on the plane's window grid.

use nalgebra::{Point3, Vector3};

use super::EvalError;
use super::frame::{PlaneFrame, Sampling, grid_in_polygon};
use crate::geom::Pose;
use crate::ingest::case::PlannedPlane;

/// Saw-blade geometry in the blade frame (`docs/case-format.md`: origin at the centre of the
/// tooth line, x = direction of travel, z = blade normal, y = z × x).
///
/// The cutting rectangle is `x ∈ [tip_offset_mm − length_mm, tip_offset_mm]`,
/// `y ∈ [−width_mm/2, width_mm/2]` on the face chosen by [`CutFace`]. The defaults are a
/// common sagittal TKA blade: 90 × 25 mm, 1.27 mm thick, teeth at the frame origin.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BladeGeometry {
    /// Across the blade (y), mm.
    pub width_mm: f64,
    /// From the tooth line back along −x, mm.
    pub length_mm: f64,
    /// Kerf (z), mm.
    pub thickness_mm: f64,
    /// x of the tooth line in the blade frame, mm (0 when the calibration puts the frame on
    /// the teeth).
    pub tip_offset_mm: f64,
    /// Which face of the blade leaves the cut surface.
    pub face: CutFace,
}

impl Default for BladeGeometry {
    fn default() -> Self {
        BladeGeometry {
            width_mm: 25.0,
            length_mm: 90.0,
            thickness_mm: 1.27,
            tip_offset_mm: 0.0,
            face: CutFace::Mid,
        }
    }
}

/// The blade surface that is compared with the planned plane.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum CutFace {
    /// The blade's mid-plane (z = 0): the planner's plane is where the blade centre runs,
    /// as the synthetic generator drives it.
    #[default]
    Mid,
    /// The face toward the retained bone (z = ∓thickness/2, opposite the planned normal):
    /// the bone surface left when the plan names the final surface.
    Retained,
}

impl BladeGeometry {
    fn check(&self) -> Result<(), EvalError> {
        let ok = self.width_mm > 0.0
            && self.length_mm > 0.0
            && self.thickness_mm >= 0.0
            && self.tip_offset_mm.is_finite()
            && self.width_mm.is_finite()
            && self.length_mm.is_finite()
            && self.thickness_mm.is_finite();
        if ok {
            Ok(())
        } else {
            Err(EvalError::Config(format!(
                "unusable blade geometry {self:?}"
            )))
        }
    }

    /// The four corners of the cutting rectangle under `ct_from_blade`, in order around it,
    /// for a plane with normal `plane_normal` (which decides the retained face).
    pub fn rectangle(&self, ct_from_blade: &Pose, plane_normal: &Vector3<f64>) -> [Point3<f64>; 4] {
        let z_blade = ct_from_blade.rotation * Vector3::z();
        let z = match self.face {
            CutFace::Mid => 0.0,
            CutFace::Retained => -z_blade.dot(plane_normal).signum() * self.thickness_mm / 2.0,
        };
        let (x0, x1) = (self.tip_offset_mm - self.length_mm, self.tip_offset_mm);
        let w = self.width_mm / 2.0;
        [[x0, -w], [x1, -w], [x1, w], [x0, w]].map(|[x, y]| ct_from_blade * Point3::new(x, y, z))
    }
}

/// One plane's executed surface.
#[derive(Debug, Clone, PartialEq)]
pub struct ExecutedSurface {
    /// Sampled points of the surface inside the window, CT LPS mm.
    pub points: Vec<Point3<f64>>,
    /// Fraction of the window's grid points the blade covered, 0–1.
    pub coverage: f64,
    /// Poses skipped for a blade tilted beyond `max_tilt_deg` from the planned plane.
    pub skipped_poses: usize,
}

/// The executed surface of `plane` from the blade poses `ct_from_blade` (CT of the plane's
/// bone ← blade), sampled as the planned patch is.
///
/// Each grid point `(u, v)` of the window (see [`grid_in_polygon`]) takes the height `h`
/// along the planned normal at which its normal line meets a pose's cutting rectangle; where
/// several poses cover it, the lowest `h` (deepest toward the retained bone: the saw removes
/// all it passes through) is kept. Uncovered grid points have no executed point. Poses whose
/// blade normal is more than `max_tilt_deg` from the planned normal (a blade on edge to the
/// plane) are skipped and counted.
pub fn executed_surface(
    plane: &PlannedPlane,
    ct_from_blade: &[Pose],
    blade: &BladeGeometry,
    sampling: &Sampling,
    max_tilt_deg: f64,
) -> Result<ExecutedSurface, EvalError> {
    blade.check()?;
    if !(0.0..90.0).contains(&max_tilt_deg) {
        return Err(EvalError::Config(format!(
            "max_tilt_deg {max_tilt_deg} is outside [0, 90)"
        )));
    }
    let frame = PlaneFrame::of_plane(plane)?;
    let window = PlaneFrame::window_polygon(plane)?;
    let s = sampling.spacing_mm()?;
    let grid = grid_in_polygon(&window, s);
    if grid.is_empty() {
        // A window narrower than the grid spacing holds no sample: nothing to cover.
        return Ok(ExecutedSurface {
            points: Vec::new(),
            coverage: 0.0,
            skipped_poses: 0,
        });
    }
    // Dense index of the grid by cell (i, j), with the cell of (u, v) at floor(u / s).
    let cell = |x: f64| (x / s).floor() as i64;
    let (i0, j0) = grid.iter().fold((i64::MAX, i64::MAX), |(a, b), p| {
        (a.min(cell(p[0])), b.min(cell(p[1])))
    });
    let (i1, j1) = grid.iter().fold((i64::MIN, i64::MIN), |(a, b), p| {
        (a.max(cell(p[0])), b.max(cell(p[1])))
    });
    let mut heights: Vec<Option<f64>> = vec![None; grid.len()];
    let cols = (i1 - i0 + 1) as usize;
    let mut index = vec![usize::MAX; cols * (j1 - j0 + 1) as usize];
    for (k, p) in grid.iter().enumerate() {
        index[(cell(p[1]) - j0) as usize * cols + (cell(p[0]) - i0) as usize] = k;
    }
    let min_cos = max_tilt_deg.to_radians().cos();
    let mut skipped = 0;
    for pose in ct_from_blade {
        let n_blade = pose.rotation * Vector3::z();
        let cos = n_blade.dot(&frame.normal);
        if cos.abs() < min_cos.max(1e-9) {
            skipped += 1;
            continue;
        }
        let corners = blade.rectangle(pose, &frame.normal);
        let uv = corners.map(|c| {
            let [u, v, _] = frame.coords(&c);
            [u, v]
        });
        // The projected rectangle is a parallelogram: corner 0 + a·e1 + b·e2, a, b ∈ [0, 1].
        let e1 = [uv[1][0] - uv[0][0], uv[1][1] - uv[0][1]];
        let e2 = [uv[3][0] - uv[0][0], uv[3][1] - uv[0][1]];
        let det = e1[0] * e2[1] - e1[1] * e2[0];
        if det.abs() < 1e-12 {
            skipped += 1;
            continue;
        }
        let (lo_u, hi_u) = uv
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
                (a.min(p[0]), b.max(p[0]))
            });
        let (lo_v, hi_v) = uv
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
                (a.min(p[1]), b.max(p[1]))
            });
        let c0 = corners[0];
        for j in cell(lo_v).max(j0)..=cell(hi_v).min(j1) {
            for i in cell(lo_u).max(i0)..=cell(hi_u).min(i1) {
                let k = index[(j - j0) as usize * cols + (i - i0) as usize];
                if k == usize::MAX {
                    continue;
                }
                let [u, v] = grid[k];
                let (du, dv) = (u - uv[0][0], v - uv[0][1]);
                let a = (du * e2[1] - dv * e2[0]) / det;
                let b = (e1[0] * dv - e1[1] * du) / det;
                if !(0.0..=1.0).contains(&a) || !(0.0..=1.0).contains(&b) {
                    continue;
                }
                let foot = frame.point(u, v, 0.0);
                let h = n_blade.dot(&(c0 - foot)) / cos;
                let slot = &mut heights[k];
                *slot = Some(slot.map_or(h, |old: f64| old.min(h)));
            }
        }
    }
    let points: Vec<Point3<f64>> = grid
        .iter()
        .zip(&heights)
        .filter_map(|([u, v], h)| h.map(|h| frame.point(*u, *v, h)))
        .collect();
    Ok(ExecutedSurface {
        coverage: points.len() as f64 / grid.len() as f64,
        points,
        skipped_poses: skipped,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::frame::tests::plane;
    use nalgebra::{Translation3, UnitQuaternion};

    /// The blade lying in `plane` (x along the cut, z along the normal) with its teeth at
    /// frame coordinates `(u, v, h)`.
    /// The executed surface with the default blade, sampling and tilt limit.
    fn default_surface(p: &PlannedPlane, poses: &[Pose]) -> ExecutedSurface {
        executed_surface(
            p,
            poses,
            &BladeGeometry::default(),
            &Sampling::default(),
            75.0,
        )
        .unwrap()
    }

    fn on_plane(frame: &PlaneFrame, u: f64, v: f64, h: f64) -> Pose {
        let r = nalgebra::Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_columns(&[
            frame.u,
            frame.v,
            frame.normal,
        ]));
        Pose::from_parts(
            Translation3::from(frame.point(u, v, h).coords),
            UnitQuaternion::from_rotation_matrix(&r),
        )
    }

    #[test]
    fn a_full_stroke_covers_the_default_window_at_the_blade_height() {
        let p = plane([0.0, 0.3, 0.95], [1.0, 0.0, 0.0], [5.0, 6.0, 7.0]);
        let f = PlaneFrame::of_plane(&p).unwrap();
        // Teeth from u = −5 to u = 40 in 1 mm steps, 0.7 mm above the plane.
        let poses: Vec<Pose> = (-5..=40)
            .map(|u| on_plane(&f, u as f64, 0.0, 0.7))
            .collect();
        let e = default_surface(&p, &poses);
        assert_eq!(e.coverage, 1.0);
        assert_eq!(e.points.len(), 3200);
        assert!(e.points.iter().all(|q| (f.coords(q)[2] - 0.7).abs() < 1e-9));
        // The retained face sits half a kerf lower.
        let retained = BladeGeometry {
            face: CutFace::Retained,
            ..BladeGeometry::default()
        };
        let e = executed_surface(&p, &poses, &retained, &Sampling::default(), 75.0).unwrap();
        assert!(
            e.points
                .iter()
                .all(|q| (f.coords(q)[2] - (0.7 - 0.635)).abs() < 1e-9)
        );
    }

    #[test]
    fn a_half_stroke_covers_half_and_the_deepest_pass_wins() {
        let p = plane([0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0; 3]);
        let f = PlaneFrame::of_plane(&p).unwrap();
        // A 25 mm wide blade travelling to u = 20 covers u ∈ [0, 20] of the 40 × 20 window.
        let mut poses: Vec<Pose> = (0..=20).map(|u| on_plane(&f, u as f64, 0.0, 0.0)).collect();
        let e = default_surface(&p, &poses);
        assert_eq!(e.coverage, 0.5);
        // A second, deeper pass over the same ground lowers it; a higher one does not.
        poses.push(on_plane(&f, 20.0, 0.0, -0.4));
        poses.push(on_plane(&f, 20.0, 0.0, 0.9));
        let e = default_surface(&p, &poses);
        assert!(e.points.iter().all(|q| (f.coords(q)[2] + 0.4).abs() < 1e-9));
        // A blade on edge to the plane cuts nothing of it.
        let edge = on_plane(&f, 20.0, 0.0, 0.0)
            * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 80f64.to_radians());
        let e = executed_surface(
            &p,
            &[edge],
            &BladeGeometry::default(),
            &Sampling::default(),
            75.0,
        )
        .unwrap();
        assert_eq!((e.coverage, e.skipped_poses), (0.0, 1));
    }
}
