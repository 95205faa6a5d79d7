//! A planned plane's own 2-D frame, its resection window (explicit or the default rule), and
//! the deterministic uniform grid that samples a planar patch.

use nalgebra::{Point3, Vector3};

use super::EvalError;
use crate::ingest::case::{PlannedPlane, ResectionWindow};

/// Width (along `v`) of the default resection window, mm: the rule used when a plane has no
/// `window` is the rectangle `u ∈ [0, cut_depth_mm]`, `v ∈ [−10, 10]` — the planned saw
/// travel from the entry point, 20 mm wide about the line of travel.
pub const DEFAULT_WINDOW_WIDTH_MM: f64 = 20.0;

/// The right-handed orthonormal frame `(u, v, normal)` of a planned plane, origin at its
/// entry point: `u` = `cut_direction` made orthogonal to `normal` and normalised,
/// `v` = `normal × u`. Heights `h` are along `normal` (toward the resected side).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlaneFrame {
    /// `entry_mm`, CT LPS mm.
    pub origin: Point3<f64>,
    /// In-plane axis along the saw travel.
    pub u: Vector3<f64>,
    /// In-plane axis, `normal × u`.
    pub v: Vector3<f64>,
    /// Unit plane normal, toward the resected side.
    pub normal: Vector3<f64>,
}

impl PlaneFrame {
    /// The frame of `plane`; refuses a zero normal or a cut direction (nearly) along it.
    pub fn of_plane(plane: &PlannedPlane) -> Result<Self, EvalError> {
        let bad = |message: &str| EvalError::DegeneratePlane {
            plane: plane.id.clone(),
            message: message.into(),
        };
        let n = Vector3::from(plane.normal);
        if !n.iter().all(|c| c.is_finite()) || n.norm() < 1e-9 {
            return Err(bad("normal is zero or not finite"));
        }
        let n = n.normalize();
        let d = Vector3::from(plane.cut_direction);
        let d = d - n * d.dot(&n);
        if !d.iter().all(|c| c.is_finite()) || d.norm() < 1e-6 {
            return Err(bad("cut_direction is (nearly) along the normal"));
        }
        let u = d.normalize();
        Ok(PlaneFrame {
            origin: Point3::from(plane.entry_mm),
            u,
            v: n.cross(&u),
            normal: n,
        })
    }

    /// The CT point at frame coordinates `(u, v)` and height `h`, mm.
    pub fn point(&self, u: f64, v: f64, h: f64) -> Point3<f64> {
        self.origin + self.u * u + self.v * v + self.normal * h
    }

    /// Frame coordinates `[u, v, h]` of a CT point, mm.
    pub fn coords(&self, p: &Point3<f64>) -> [f64; 3] {
        let d = p - self.origin;
        [d.dot(&self.u), d.dot(&self.v), d.dot(&self.normal)]
    }

    /// The plane's resection window in this frame: its `window` if it has one (checked),
    /// else the default rectangle (see [`DEFAULT_WINDOW_WIDTH_MM`]).
    pub fn window_polygon(plane: &PlannedPlane) -> Result<Vec<[f64; 2]>, EvalError> {
        match &plane.window {
            Some(w) => {
                w.check().map_err(|message| EvalError::Window {
                    plane: plane.id.clone(),
                    message,
                })?;
                Ok(w.polygon_mm.clone())
            }
            None => Ok(default_window(plane).polygon_mm),
        }
    }

    /// The planned cut-surface patch: the grid of `sampling` over the window, on the plane.
    pub fn planned_patch(
        &self,
        plane: &PlannedPlane,
        sampling: &Sampling,
    ) -> Result<Vec<Point3<f64>>, EvalError> {
        let window = Self::window_polygon(plane)?;
        Ok(grid_in_polygon(&window, sampling.spacing_mm()?)
            .into_iter()
            .map(|[u, v]| self.point(u, v, 0.0))
            .collect())
    }
}

/// The default window of `plane` (the rule of [`DEFAULT_WINDOW_WIDTH_MM`]), counter-clockwise.
pub fn default_window(plane: &PlannedPlane) -> ResectionWindow {
    let (l, w) = (plane.cut_depth_mm, DEFAULT_WINDOW_WIDTH_MM / 2.0);
    ResectionWindow {
        polygon_mm: vec![[0.0, -w], [l, -w], [l, w], [0.0, w]],
    }
}

/// Sampling density of the planar patches.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sampling {
    /// Points per mm² of patch (default 4: a 0.5 mm square grid).
    pub density_per_mm2: f64,
}

impl Default for Sampling {
    fn default() -> Self {
        Sampling {
            density_per_mm2: 4.0,
        }
    }
}

impl Sampling {
    /// Grid spacing `s = 1/√density`, mm; refuses a density outside `[0.01, 400]` per mm².
    pub fn spacing_mm(&self) -> Result<f64, EvalError> {
        let d = self.density_per_mm2;
        if !(0.01..=400.0).contains(&d) {
            return Err(EvalError::Config(format!(
                "sampling density {d} points/mm² is outside [0.01, 400]"
            )));
        }
        Ok(1.0 / d.sqrt())
    }
}

/// The cell centres `((i + ½)·s, (j + ½)·s)`, for integers `i, j`, that lie inside `polygon`
/// (even–odd rule), in row order (`j`, then `i`): a deterministic grid anchored at the frame
/// origin, so two patches of the same plane share their sample positions.
pub fn grid_in_polygon(polygon: &[[f64; 2]], spacing_mm: f64) -> Vec<[f64; 2]> {
    let s = spacing_mm;
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in polygon {
        for k in 0..2 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    if polygon.len() < 3 || !(lo[0].is_finite() && hi[0].is_finite()) {
        return Vec::new();
    }
    let first = |x: f64| (x / s - 0.5).floor() as i64;
    let last = |x: f64| (x / s - 0.5).ceil() as i64;
    let mut out = Vec::new();
    for j in first(lo[1])..=last(hi[1]) {
        let v = (j as f64 + 0.5) * s;
        for i in first(lo[0])..=last(hi[0]) {
            let u = (i as f64 + 0.5) * s;
            if point_in_polygon(polygon, [u, v]) {
                out.push([u, v]);
            }
        }
    }
    out
}

/// Even–odd point-in-polygon test (a point exactly on an edge may fall either way).
pub fn point_in_polygon(polygon: &[[f64; 2]], p: [f64; 2]) -> bool {
    let n = polygon.len();
    let mut inside = false;
    let mut j = n.wrapping_sub(1);
    for i in 0..n {
        let (a, b) = (polygon[i], polygon[j]);
        if (a[1] > p[1]) != (b[1] > p[1]) {
            let x = a[0] + (p[1] - a[1]) / (b[1] - a[1]) * (b[0] - a[0]);
            if p[0] < x {
                inside = !inside;
            }
        }
        j = i;
    }
    inside
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::ingest::case::Bone;

    /// A tibial-like plane through `entry` with the given normal and cut direction.
    pub(crate) fn plane(normal: [f64; 3], cut: [f64; 3], entry: [f64; 3]) -> PlannedPlane {
        let n = Vector3::from(normal).normalize();
        PlannedPlane {
            id: "tibial".into(),
            bone: Bone::Tibia,
            normal: n.into(),
            offset_mm: n.dot(&Vector3::from(entry)),
            resection_mm: 9.0,
            cut_depth_mm: 40.0,
            entry_mm: entry,
            cut_direction: cut,
            window: None,
        }
    }

    #[test]
    fn frame_is_right_handed_orthonormal_and_round_trips() {
        let p = plane([0.2, -0.3, 0.9], [1.0, 0.4, 0.0], [10.0, -20.0, 30.0]);
        let f = PlaneFrame::of_plane(&p).unwrap();
        for (a, b, want) in [
            (f.u, f.u, 1.0),
            (f.v, f.v, 1.0),
            (f.u, f.v, 0.0),
            (f.u, f.normal, 0.0),
            (f.v, f.normal, 0.0),
        ] {
            assert!((a.dot(&b) - want).abs() < 1e-12);
        }
        assert!((f.u.cross(&f.v) - f.normal).norm() < 1e-12, "u × v = n");
        let q = f.point(3.0, -4.0, 1.5);
        let c = f.coords(&q);
        assert!(
            (c[0] - 3.0).abs() < 1e-12 && (c[1] + 4.0).abs() < 1e-12 && (c[2] - 1.5).abs() < 1e-12
        );
        let along = plane([0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0; 3]);
        assert!(PlaneFrame::of_plane(&along).is_err());
    }

    #[test]
    fn grid_density_and_default_window() {
        let p = plane([0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0; 3]);
        let w = PlaneFrame::window_polygon(&p).unwrap();
        assert_eq!(
            w,
            vec![[0.0, -10.0], [40.0, -10.0], [40.0, 10.0], [0.0, 10.0]]
        );
        let s = Sampling::default().spacing_mm().unwrap();
        assert_eq!(s, 0.5);
        // 40 × 20 mm at 4 points/mm²: exactly 80 × 40 cell centres.
        assert_eq!(grid_in_polygon(&w, s).len(), 3200);
        // A right triangle with legs 30.1 mm (no centre on its edges): the centres with
        // (i + j + 1)·s < 30.1, i.e. i + j ≤ 59: 60·61/2 = 1830, against density × area = 1812
        // (the difference is boundary cells: at most 2 · perimeter / s ≈ 410).
        let tri = [[0.0, 0.0], [30.1, 0.0], [0.0, 30.1]];
        assert_eq!(grid_in_polygon(&tri, s).len(), 1830);
        assert!(
            Sampling {
                density_per_mm2: 0.0
            }
            .spacing_mm()
            .is_err()
        );
    }

    #[test]
    fn explicit_window_is_checked() {
        let mut p = plane([0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0; 3]);
        p.window = Some(ResectionWindow {
            polygon_mm: vec![[0.0, 0.0], [1.0, 1.0]],
        });
        assert!(matches!(
            PlaneFrame::window_polygon(&p),
            Err(EvalError::Window { .. })
        ));
    }
}
