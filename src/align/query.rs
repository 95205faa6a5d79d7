//! Named time queries on sorted sample times (reference-clock `i64` ns): latest-at,
//! nearest-within, and interpolation of poses and vectors between two valid bracketing
//! samples — never extrapolation. Every answer carries the age of the nearest real sample.

use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use serde::Serialize;

use crate::geom::Pose;

/// Index of the last sample at or before `at` (`None` before the first sample).
pub fn latest_at(t_ns: &[i64], at: i64) -> Option<usize> {
    t_ns.partition_point(|&t| t <= at).checked_sub(1)
}

/// The sample nearest to `at` if it is within `tolerance_ns`, with its signed age
/// `at − t` (positive: the sample is older than `at`). Ties go to the earlier sample.
pub fn nearest_within(t_ns: &[i64], at: i64, tolerance_ns: i64) -> Option<(usize, i64)> {
    let after = t_ns.partition_point(|&t| t < at);
    let mut best: Option<(usize, i64)> = None;
    for i in [after.checked_sub(1), Some(after)].into_iter().flatten() {
        if let Some(&t) = t_ns.get(i) {
            let age = at - t;
            if age.abs() <= tolerance_ns && best.is_none_or(|(_, a)| age.abs() < a.abs()) {
                best = Some((i, age));
            }
        }
    }
    best
}

/// The two samples around `at`: `t[i] ≤ at ≤ t[i + 1]` (`i == i + 1` style exact hits are
/// returned as `(i, i)`); `None` outside the samples' span.
pub fn bracket(t_ns: &[i64], at: i64) -> Option<(usize, usize)> {
    let after = t_ns.partition_point(|&t| t < at);
    match t_ns.get(after) {
        Some(&t) if t == at => Some((after, after)),
        Some(_) if after > 0 => Some((after - 1, after)),
        _ => None,
    }
}

/// Why a cell has no value.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "snake_case", tag = "reason")]
pub enum Invalid {
    /// `at` lies before the stream's first sample or after its last (no extrapolation).
    OutsideSpan,
    /// A bracketing sample has no valid value (dropout, missing tool).
    NeighbourInvalid,
    /// The bracketing samples are further apart than the allowed gap.
    GapTooLong {
        /// Distance between the bracketing samples, ns.
        gap_ns: i64,
    },
    /// The rotation between the bracketing samples is larger than allowed: the shortest arc
    /// is ambiguous or the data is wrong.
    RotationJump {
        /// Rotation between the two samples, degrees.
        angle_deg: f64,
    },
}

/// Limits of an interpolation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InterpolationLimits {
    /// Largest distance between the two bracketing samples, ns (default 50 ms: three frames
    /// of a 60 Hz tracker).
    pub max_gap_ns: i64,
    /// Largest rotation between the bracketing samples, degrees (default 30°; PLUS warns
    /// at 10°). A 180° step never interpolates: its shortest arc is undefined.
    pub max_rotation_step_deg: f64,
}

impl Default for InterpolationLimits {
    fn default() -> Self {
        InterpolationLimits {
            max_gap_ns: 50_000_000,
            max_rotation_step_deg: 30.0,
        }
    }
}

/// A pose stream in the reference clock: sorted times, validity, rotation `[w, x, y, z]`
/// and translation (mm) per sample.
#[derive(Debug, Clone, Copy)]
pub struct PoseSeries<'a> {
    /// Sample times, reference clock, strictly increasing.
    pub t_ns: &'a [i64],
    /// Whether each sample carries a pose.
    pub valid: &'a [bool],
    /// Unit quaternions `[w, x, y, z]`.
    pub rotation_wxyz: &'a [[f64; 4]],
    /// Translations, mm.
    pub translation_mm: &'a [[f64; 3]],
}

/// An interpolated pose and the age of the nearest real sample (`at − t_nearest`, ns).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseAt {
    /// The pose.
    pub pose: Pose,
    /// Signed age of the nearest sample used.
    pub age_ns: i64,
}

fn unit(q: [f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]))
}

impl PoseSeries<'_> {
    /// The pose at `at`: slerp on the shortest arc and linear translation between two valid
    /// bracketing samples no further apart than `limits.max_gap_ns`.
    pub fn at(&self, at: i64, limits: &InterpolationLimits) -> Result<PoseAt, Invalid> {
        let (i, j) = bracket(self.t_ns, at).ok_or(Invalid::OutsideSpan)?;
        if !(self.valid[i] && self.valid[j]) {
            return Err(Invalid::NeighbourInvalid);
        }
        let (ti, tj) = (self.t_ns[i], self.t_ns[j]);
        let pose_of = |k: usize| {
            let p = self.translation_mm[k];
            Pose::from_parts(
                Vector3::new(p[0], p[1], p[2]).into(),
                unit(self.rotation_wxyz[k]),
            )
        };
        if i == j {
            return Ok(PoseAt {
                pose: pose_of(i),
                age_ns: 0,
            });
        }
        if tj - ti > limits.max_gap_ns {
            return Err(Invalid::GapTooLong { gap_ns: tj - ti });
        }
        let (qi, mut qj) = (unit(self.rotation_wxyz[i]), unit(self.rotation_wxyz[j]));
        // Shortest arc: q and −q are the same rotation.
        if qi.coords.dot(&qj.coords) < 0.0 {
            qj = UnitQuaternion::new_unchecked(-qj.into_inner());
        }
        let angle_deg = qi.angle_to(&qj).to_degrees();
        if angle_deg > limits.max_rotation_step_deg || angle_deg > 179.0 {
            return Err(Invalid::RotationJump { angle_deg });
        }
        let s = (at - ti) as f64 / (tj - ti) as f64;
        let rot = qi.slerp(&qj, s);
        let (pi, pj) = (
            Vector3::from(self.translation_mm[i]),
            Vector3::from(self.translation_mm[j]),
        );
        let pose = Pose::from_parts((pi + (pj - pi) * s).into(), rot);
        let age_ns = if at - ti <= tj - at { at - ti } else { at - tj };
        Ok(PoseAt { pose, age_ns })
    }
}

/// Linear interpolation of `width` values per sample (row-major `values`) between the two
/// samples around `at`, at most `max_gap_ns` apart. Writes into `out`; returns the signed
/// age of the nearest sample.
pub fn interpolate_rows(
    t_ns: &[i64],
    values: &[f64],
    width: usize,
    at: i64,
    max_gap_ns: i64,
    out: &mut [f64],
) -> Result<i64, Invalid> {
    let (i, j) = bracket(t_ns, at).ok_or(Invalid::OutsideSpan)?;
    let row = |k: usize| &values[k * width..(k + 1) * width];
    if i == j {
        out.copy_from_slice(row(i));
        return Ok(0);
    }
    let (ti, tj) = (t_ns[i], t_ns[j]);
    if tj - ti > max_gap_ns {
        return Err(Invalid::GapTooLong { gap_ns: tj - ti });
    }
    let s = (at - ti) as f64 / (tj - ti) as f64;
    for ((o, a), b) in out.iter_mut().zip(row(i)).zip(row(j)) {
        *o = a + (b - a) * s;
    }
    Ok(if at - ti <= tj - at { at - ti } else { at - tj })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn latest_at_nearest_within_and_bracket() {
        let t = [10, 20, 30, 40];
        assert_eq!(latest_at(&t, 5), None);
        assert_eq!(latest_at(&t, 10), Some(0));
        assert_eq!(latest_at(&t, 29), Some(1));
        assert_eq!(latest_at(&t, 99), Some(3));
        assert_eq!(nearest_within(&t, 24, 5), Some((1, 4)));
        assert_eq!(nearest_within(&t, 26, 5), Some((2, -4)));
        assert_eq!(
            nearest_within(&t, 25, 5),
            Some((1, 5)),
            "ties go to the earlier sample"
        );
        assert_eq!(nearest_within(&t, 25, 4), None);
        assert_eq!(nearest_within(&t, 46, 5), None);
        assert_eq!(nearest_within(&[], 0, 5), None);
        assert_eq!(bracket(&t, 20), Some((1, 1)));
        assert_eq!(bracket(&t, 21), Some((1, 2)));
        assert_eq!(bracket(&t, 9), None);
        assert_eq!(bracket(&t, 41), None);
        assert_eq!(bracket(&t, 40), Some((3, 3)));
    }

    type Columns = (Vec<i64>, Vec<bool>, Vec<[f64; 4]>, Vec<[f64; 3]>);

    fn series(angles_deg: &[f64], flip_sign_of: Option<usize>) -> Columns {
        let t: Vec<i64> = (0..angles_deg.len() as i64)
            .map(|k| k * 16_666_667)
            .collect();
        let axis = Vector3::new(0.3, -0.4, 0.866).normalize();
        let rot: Vec<[f64; 4]> = angles_deg
            .iter()
            .enumerate()
            .map(|(k, a)| {
                let q = UnitQuaternion::from_axis_angle(
                    &nalgebra::Unit::new_normalize(axis),
                    a.to_radians(),
                );
                let s = if flip_sign_of == Some(k) { -1.0 } else { 1.0 };
                [s * q.w, s * q.i, s * q.j, s * q.k]
            })
            .collect();
        let tr: Vec<[f64; 3]> = (0..angles_deg.len())
            .map(|k| [k as f64 * 3.0, 1.0, -2.0])
            .collect();
        (t, vec![true; angles_deg.len()], rot, tr)
    }

    #[test]
    fn poses_interpolate_on_the_shortest_arc_even_across_a_sign_flip() {
        let (t, v, r, p) = series(&[0.0, 4.0, 8.0], Some(1));
        let s = PoseSeries {
            t_ns: &t,
            valid: &v,
            rotation_wxyz: &r,
            translation_mm: &p,
        };
        let lim = InterpolationLimits::default();
        let mid = s.at(t[0] + (t[1] - t[0]) / 4, &lim).unwrap();
        let angle = mid.pose.rotation.angle().to_degrees();
        assert!(
            (angle - 1.0).abs() < 1e-6,
            "{angle}° (the long way round would be ≈ 179°)"
        );
        assert!((mid.pose.translation.vector.x - 0.75).abs() < 1e-6);
        assert_eq!(mid.age_ns, (t[1] - t[0]) / 4);
        // An exact sample is returned as it is, age 0.
        let at1 = s.at(t[1], &lim).unwrap();
        assert_eq!(at1.age_ns, 0);
        assert!((at1.pose.rotation.angle().to_degrees() - 4.0).abs() < 1e-9);
        // No extrapolation.
        assert_eq!(s.at(t[2] + 1, &lim), Err(Invalid::OutsideSpan));
        assert_eq!(s.at(-1, &lim), Err(Invalid::OutsideSpan));
    }

    #[test]
    fn gaps_invalid_neighbours_and_large_rotation_steps_give_invalid_cells() {
        let (mut t, mut v, r, p) = series(&[0.0, 2.0, 4.0, 6.0], None);
        t[3] = t[2] + 60_000_000;
        v[1] = false;
        let s = PoseSeries {
            t_ns: &t,
            valid: &v,
            rotation_wxyz: &r,
            translation_mm: &p,
        };
        let lim = InterpolationLimits::default();
        assert_eq!(s.at(t[0] + 5, &lim), Err(Invalid::NeighbourInvalid));
        assert_eq!(
            s.at(t[2] + 5, &lim),
            Err(Invalid::GapTooLong { gap_ns: 60_000_000 })
        );
        // 180° between neighbours: never interpolated, whatever the limit.
        let (t, v, r, p) = series(&[0.0, 180.0], None);
        let s = PoseSeries {
            t_ns: &t,
            valid: &v,
            rotation_wxyz: &r,
            translation_mm: &p,
        };
        let wide = InterpolationLimits {
            max_rotation_step_deg: 360.0,
            ..lim
        };
        match s.at(t[0] + 1000, &wide) {
            Err(Invalid::RotationJump { angle_deg }) => assert!((angle_deg - 180.0).abs() < 1e-6),
            other => panic!("{other:?}"),
        }
        let (t, v, r, p) = series(&[0.0, 45.0], None);
        let s = PoseSeries {
            t_ns: &t,
            valid: &v,
            rotation_wxyz: &r,
            translation_mm: &p,
        };
        assert!(matches!(
            s.at(t[0] + 1000, &lim),
            Err(Invalid::RotationJump { .. })
        ));
        assert!(s.at(t[0] + 1000, &wide).is_ok());
    }

    #[test]
    fn rows_interpolate_linearly_within_the_gap() {
        let t = [0, 10, 20, 100];
        let v = [0.0, 1.0, 10.0, 11.0, 20.0, 21.0, 30.0, 31.0];
        let mut out = [0.0; 2];
        assert_eq!(interpolate_rows(&t, &v, 2, 15, 50, &mut out), Ok(5));
        assert_eq!(out, [15.0, 16.0]);
        assert_eq!(interpolate_rows(&t, &v, 2, 10, 50, &mut out), Ok(0));
        assert_eq!(out, [10.0, 11.0]);
        assert_eq!(
            interpolate_rows(&t, &v, 2, 50, 50, &mut out),
            Err(Invalid::GapTooLong { gap_ns: 80 })
        );
        assert_eq!(
            interpolate_rows(&t, &v, 2, 101, 50, &mut out),
            Err(Invalid::OutsideSpan)
        );
    }
}
