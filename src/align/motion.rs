//! Motion-based temporal calibration of the tracker against the robot, with the hand–eye
//! calibration fitted jointly (as PLUS's temporal calibration and Kalibr do).
//!
//! The tracked end-effector marker and the robot TCP are one rigid body:
//!
//! ```text
//! robot_base_from_tracker · tracker_from_ee_marker(T) = base_from_blade(m(T)) · blade_from_ee_marker
//! ```
//!
//! where `T` is a tracker timestamp and `m(T) = reference_epoch + (T − device_epoch)·(1 + skew)`
//! the reference time at which that pose was *measured* (clock and latency in one map). The
//! robot's poses are known at their own measurement times (its clock fit minus the robot log's
//! latency). The calibration predicts the marker's pose from the robot
//! (`(robot_base_from_tracker)⁻¹ · base_from_blade(m(T)) · blade_from_ee_marker`) and
//! minimises the residuals against the tracked pose where the tracker's noise is (translation
//! in mm at the marker origin, rotation in rad, each whitened by its noise, so the rotation
//! noise is not amplified over the blade's lever arm) over `m`'s offset and skew and over
//! corrections of both transforms, by Gauss–Newton with Huber weights. A time shift `δ` moves
//! the prediction with the robot's velocity and angular velocity, so every moving sample
//! carries time information; the resolution is the tracker noise over the speed and √N,
//! sub-millisecond on slow motion.
//!
//! The search is seeded by the frame-invariant angular-speed correlation (coarse to fine over
//! `±search_ns`), then refined continuously. Per-window shifts over the whole case (the model
//! held fixed) show drift and give the honest uncertainty when the residuals are correlated.

use nalgebra::{
    Isometry3, Matrix3, Quaternion, SMatrix, SVector, Translation3, UnitQuaternion, Vector3,
};
use serde::Serialize;

use super::latency::{LatencyEstimate, LatencyOptions, RotationSignal, estimate_latency};
use crate::geom::{Pose, RigidJson};
use crate::time::ClockModel;

/// Options of the calibration; every one is a `case.toml [clock]` setting
/// (docs/case-format.md §2).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MotionOptions {
    /// Largest offset of the initial tracker time map searched, either sign, ns.
    pub search_ns: i64,
    /// Window over which drift is checked, ns.
    pub window_ns: i64,
    /// Tracker translation noise (1 σ per axis), mm.
    pub translation_sigma_mm: f64,
    /// Tracker rotation noise (1 σ per axis), degrees.
    pub rotation_sigma_deg: f64,
    /// Longest gap between the two robot samples a residual is interpolated between, ns.
    pub max_robot_gap_ns: i64,
    /// Most tracker samples used (evenly strided).
    pub max_samples: usize,
    /// Least path length of the blade over the overlap, mm.
    pub min_motion_mm: f64,
    /// Fit corrections of `robot_base_from_tracker` and `blade_from_ee_marker` jointly.
    pub fit_calibration: bool,
}

impl Default for MotionOptions {
    fn default() -> Self {
        MotionOptions {
            search_ns: 10_000_000_000,
            window_ns: 60_000_000_000,
            translation_sigma_mm: 0.15,
            rotation_sigma_deg: 0.05,
            max_robot_gap_ns: 50_000_000,
            max_samples: 24_000,
            min_motion_mm: 50.0,
            fit_calibration: true,
        }
    }
}

/// Tracker end-effector marker poses on the tracker's own clock.
#[derive(Debug, Clone, Copy)]
pub struct TrackerPoses<'a> {
    /// Tracker timestamps (`Time [sec]`), device ns, increasing.
    pub t_dev_ns: &'a [i64],
    /// Whether each sample has a pose.
    pub valid: &'a [bool],
    /// `tracker_from_ee_marker` translation, mm.
    pub translation_mm: &'a [[f64; 3]],
    /// `tracker_from_ee_marker` rotation `[w, x, y, z]`.
    pub rotation_wxyz: &'a [[f64; 4]],
}

/// Robot TCP (= blade) poses in the base frame at their reference measurement times.
#[derive(Debug, Clone, Copy)]
pub struct RobotPoses<'a> {
    /// Reference time at which each state held, ns, increasing.
    pub t_ns: &'a [i64],
    /// `base_from_blade` translation, mm.
    pub translation_mm: &'a [[f64; 3]],
    /// `base_from_blade` rotation `[w, x, y, z]`.
    pub rotation_wxyz: &'a [[f64; 4]],
}

/// One window's time shift against the fitted model (drift shows here).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct WindowShift {
    /// Middle of the window, reference ns.
    pub t_ref_ns: i64,
    /// Shift of the window's best fit against the model, ns.
    pub shift_ns: f64,
    /// Its formal 1 σ, ns.
    pub sigma_ns: f64,
    /// Samples in the window.
    pub samples: usize,
}

/// The given calibration against the data.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CalibrationCheck {
    /// Residual rms of the marker position (tracked against predicted from the robot) with
    /// the given transforms (time fitted), mm.
    pub given_residual_rms_mm: f64,
    /// The same with the fitted transforms, mm.
    pub fitted_residual_rms_mm: f64,
    /// How far the fitted `robot_base_from_tracker` moves the tracked workspace's centre, mm.
    pub base_correction_mm: f64,
    /// Rotation between the given and the fitted `robot_base_from_tracker`, degrees.
    pub base_correction_deg: f64,
    /// How far the fitted `blade_from_ee_marker` moves the blade origin, mm.
    pub tool_correction_mm: f64,
    /// Rotation between the given and the fitted `blade_from_ee_marker`, degrees.
    pub tool_correction_deg: f64,
}

impl CalibrationCheck {
    /// One line for notes and `inspect`: the corrections and the residuals.
    pub fn summary(&self) -> String {
        format!(
            "robot_base_from_tracker off by {:.2} mm / {:.3}°, blade_from_ee_marker by {:.2} mm / {:.3}° (marker residual {:.3} mm as given, {:.3} mm fitted)",
            self.base_correction_mm,
            self.base_correction_deg,
            self.tool_correction_mm,
            self.tool_correction_deg,
            self.given_residual_rms_mm,
            self.fitted_residual_rms_mm
        )
    }
}

/// The normal matrix with the weak damping of the calibration corrections (1 rad, 1 m):
/// only directions the motion cannot see stay put.
fn damped(mut h: SMatrix<f64, 14, 14>) -> SMatrix<f64, 14, 14> {
    for k in 2..14 {
        let sigma = if (2..5).contains(&k) || (8..11).contains(&k) {
            1.0
        } else {
            1000.0
        };
        h[(k, k)] += 1.0 / (sigma * sigma);
    }
    h
}

/// The result of the calibration.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MotionCalibration {
    /// Tracker timestamp → reference time at which the pose was measured.
    pub measured_from_device: ClockModel,
    /// 1 σ of the map at its device epoch (the middle of the evidence), ns.
    pub offset_uncertainty_ns: f64,
    /// 1 σ of its skew, ppm.
    pub skew_uncertainty_ppm: f64,
    /// Tracker samples used.
    pub samples: usize,
    /// Device-time range of those samples.
    pub device_span_ns: [i64; 2],
    /// Blade path length in the overlap, mm.
    pub motion_mm: f64,
    /// Residual rms of the marker position (tracked against predicted from the robot), mm.
    pub residual_rms_mm: f64,
    /// Residual rms of the marker rotation, degrees.
    pub residual_rms_deg: f64,
    /// The angular-speed correlation that seeded the search: lag (ns) and peak.
    pub seed_lag_ns: i64,
    /// Peak normalised correlation of the seed.
    pub seed_correlation: f64,
    /// Per-window shifts against the model.
    pub windows: Vec<WindowShift>,
    /// Spread of the window shifts about the model (rms, ns).
    pub window_rms_ns: f64,
    /// Reduced χ² of the window shifts against their formal σ: about 1 when the affine clock
    /// model and white noise hold; drift or an unmodelled clock shows as a large value (the
    /// uncertainties are inflated by its root when it is over 1).
    pub window_chi2: f64,
    /// The fitted `robot_base_from_tracker`.
    pub robot_base_from_tracker: RigidJson,
    /// The fitted `blade_from_ee_marker`.
    pub blade_from_ee_marker: RigidJson,
    /// The given transforms against the data (`None` when no `robot_base_from_tracker` was
    /// given and it was estimated from scratch).
    pub check: Option<CalibrationCheck>,
}

fn uq(q: [f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]))
}

fn pose(t: [f64; 3], q: [f64; 4]) -> Pose {
    Isometry3::from_parts(Translation3::new(t[0], t[1], t[2]), uq(q))
}

fn skew3(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Small rigid motion `(rotation vector, translation)`.
fn exp_se3(phi: Vector3<f64>, rho: Vector3<f64>) -> Pose {
    Isometry3::from_parts(
        Translation3::from(rho),
        UnitQuaternion::from_scaled_axis(phi),
    )
}

/// The robot's interpolated pose and velocities at one reference time.
struct RobotAt {
    p: Vector3<f64>,
    r: UnitQuaternion<f64>,
    v: Vector3<f64>,
    w: Vector3<f64>,
}

/// Interpolates the robot at increasing times with a moving cursor.
struct RobotCursor<'a> {
    robot: &'a RobotPoses<'a>,
    j: usize,
    max_gap_ns: i64,
}

impl RobotCursor<'_> {
    fn at(&mut self, t: i64) -> Option<RobotAt> {
        let ts = self.robot.t_ns;
        if ts.len() < 2 || t < ts[0] || t >= ts[ts.len() - 1] {
            return None;
        }
        if ts[self.j] > t {
            self.j = ts.partition_point(|&x| x <= t) - 1;
        }
        while self.j + 1 < ts.len() && ts[self.j + 1] <= t {
            self.j += 1;
        }
        let j = self.j;
        let dt = ts[j + 1] - ts[j];
        if dt <= 0 || dt > self.max_gap_ns {
            return None;
        }
        let f = (t - ts[j]) as f64 / dt as f64;
        let dts = dt as f64 * 1e-9;
        let (p0, p1) = (
            Vector3::from(self.robot.translation_mm[j]),
            Vector3::from(self.robot.translation_mm[j + 1]),
        );
        let finite = |k: usize| {
            self.robot.translation_mm[k].iter().all(|v| v.is_finite())
                && self.robot.rotation_wxyz[k].iter().all(|v| v.is_finite())
        };
        if !(finite(j) && finite(j + 1)) {
            // A row without a TCP pose (e.g. an MCAP joint state with no pose message).
            return None;
        }
        let (r0, r1) = (
            uq(self.robot.rotation_wxyz[j]),
            uq(self.robot.rotation_wxyz[j + 1]),
        );
        let d = r1 * r0.inverse();
        let w = d.scaled_axis() / dts;
        Some(RobotAt {
            p: p0 + (p1 - p0) * f,
            r: UnitQuaternion::from_scaled_axis(d.scaled_axis() * f) * r0,
            v: (p1 - p0) / dts,
            w,
        })
    }
}

type Jac = SMatrix<f64, 6, 14>;

/// The unknowns' current values.
#[derive(Clone, Copy)]
struct State {
    map: ClockModel,
    base_from_tracker: Pose,
    blade_from_marker: Pose,
}

struct Accum {
    h: SMatrix<f64, 14, 14>,
    g: SVector<f64, 14>,
    n: usize,
    chi2: f64,
    sum_t2: f64,
    sum_r2: f64,
}

/// One tracker sample: its timestamp and `tracker_from_ee_marker`.
#[derive(Clone)]
struct Sample {
    t_dev: i64,
    e: Pose,
}

struct Problem<'a> {
    samples: Vec<Sample>,
    robot: RobotPoses<'a>,
    sigma_t: f64,
    sigma_r: f64,
    max_gap_ns: i64,
}

impl Problem<'_> {
    /// Residuals and Jacobians at `s` over `samples`, Huber-weighted at `huber` whitened
    /// units. `full`: all 14 unknowns; else only the time map's two columns are computed (the
    /// rest of `h` and `g` stays zero), several times cheaper.
    fn accumulate(&self, s: &State, samples: &[Sample], huber: f64, full: bool) -> Accum {
        let mut a = Accum {
            h: SMatrix::zeros(),
            g: SVector::zeros(),
            n: 0,
            chi2: 0.0,
            sum_t2: 0.0,
            sum_r2: 0.0,
        };
        let mut cur = RobotCursor {
            robot: &self.robot,
            j: 0,
            max_gap_ns: self.max_gap_ns,
        };
        let epoch = s.map.device_epoch_ns;
        // The marker predicted from the robot, in the tracker frame.
        let tracker_from_base = s.base_from_tracker.inverse();
        let rx_t = tracker_from_base.rotation.to_rotation_matrix().into_inner();
        let y_t = s.blade_from_marker.translation.vector;
        let (wt, wr) = (1.0 / self.sigma_t, 1.0 / self.sigma_r);
        for smp in samples {
            let t = s.map.to_reference(smp.t_dev);
            let Some(r) = cur.at(t) else {
                continue;
            };
            let arm = r.r * y_t;
            let q = r.p + arm; // marker origin in the base frame
            let pred_t = tracker_from_base * nalgebra::Point3::from(q);
            let pred_r = tracker_from_base.rotation * r.r * s.blade_from_marker.rotation;
            let rt = smp.e.translation.vector - pred_t.coords;
            let rr = (smp.e.rotation * pred_r.inverse()).scaled_axis();
            let tau = (smp.t_dev - epoch) as f64 * 1e-9;
            let dt_t = -(rx_t * (r.v + r.w.cross(&arm))) * wt;
            let dt_r = -(rx_t * r.w) * wr;
            let mut res = SVector::<f64, 6>::zeros();
            res.fixed_rows_mut::<3>(0).copy_from(&(rt * wt));
            res.fixed_rows_mut::<3>(3).copy_from(&(rr * wr));
            let e2 = res.norm_squared();
            let e = e2.sqrt();
            let w = if e <= huber { 1.0 } else { huber / e };
            if full {
                let mut j = Jac::zeros();
                j.fixed_view_mut::<3, 1>(0, 0).copy_from(&dt_t);
                j.fixed_view_mut::<3, 1>(0, 1).copy_from(&(dt_t * tau));
                j.fixed_view_mut::<3, 1>(3, 0).copy_from(&dt_r);
                j.fixed_view_mut::<3, 1>(3, 1).copy_from(&(dt_r * tau));
                // robot_base_from_tracker ← exp(φ, ρ) · it (base frame).
                j.fixed_view_mut::<3, 3>(0, 2)
                    .copy_from(&(-(rx_t * skew3(&q)) * wt));
                j.fixed_view_mut::<3, 3>(0, 5).copy_from(&(rx_t * wt));
                j.fixed_view_mut::<3, 3>(3, 2).copy_from(&(rx_t * wr));
                // blade_from_ee_marker ← exp(α, β) · it (blade frame).
                let rxb = rx_t * r.r.to_rotation_matrix().into_inner();
                j.fixed_view_mut::<3, 3>(0, 8)
                    .copy_from(&(rxb * skew3(&y_t) * wt));
                j.fixed_view_mut::<3, 3>(0, 11).copy_from(&(-rxb * wt));
                j.fixed_view_mut::<3, 3>(3, 8).copy_from(&(-rxb * wr));
                a.h += j.tr_mul(&j) * w;
                a.g += j.tr_mul(&res) * w;
            } else {
                let mut j = SMatrix::<f64, 6, 2>::zeros();
                j.fixed_view_mut::<3, 1>(0, 0).copy_from(&dt_t);
                j.fixed_view_mut::<3, 1>(0, 1).copy_from(&(dt_t * tau));
                j.fixed_view_mut::<3, 1>(3, 0).copy_from(&dt_r);
                j.fixed_view_mut::<3, 1>(3, 1).copy_from(&(dt_r * tau));
                let h2 = j.tr_mul(&j) * w;
                let g2 = j.tr_mul(&res) * w;
                for r in 0..2 {
                    a.g[r] += g2[r];
                    for c in 0..2 {
                        a.h[(r, c)] += h2[(r, c)];
                    }
                }
            }
            a.chi2 += e2;
            a.sum_t2 += rt.norm_squared();
            a.sum_r2 += rr.norm_squared();
            a.n += 1;
        }
        a
    }

    /// Gauss–Newton over `samples` on the time map only (`full = false`) or on all 14
    /// unknowns, until a step moves the map by less than 0.2 µs over the samples' span.
    fn solve(
        &self,
        s: &mut State,
        samples: &[Sample],
        full: bool,
        iterations: usize,
    ) -> Option<Accum> {
        let mut huber = 1e9;
        let half_span_s = samples
            .first()
            .zip(samples.last())
            .map_or(0.0, |(a, b)| (b.t_dev - a.t_dev) as f64 * 0.5e-9);
        for it in 0..iterations {
            let a = self.accumulate(s, samples, huber, full);
            if a.n < 50 {
                return None;
            }
            // Robust scale: after the first pass, Huber at 3 rms of the whitened norms.
            let rms = (a.chi2 / a.n as f64).sqrt();
            huber = 3.0 * rms.max(1e-9);
            let delta = if full {
                damped(a.h).cholesky()?.solve(&-a.g)
            } else {
                let hh = a.h.fixed_view::<2, 2>(0, 0).into_owned();
                let gg = a.g.fixed_rows::<2>(0).into_owned();
                let d = hh.try_inverse()? * -gg;
                let mut all = SVector::<f64, 14>::zeros();
                all[0] = d[0];
                all[1] = d[1];
                all
            };
            if !delta.iter().all(|d| d.is_finite()) {
                return None;
            }
            apply(s, &delta);
            let moved_s = delta[0].abs() + delta[1].abs() * half_span_s;
            let small = moved_s < 2e-7 && (!full || delta.fixed_rows::<12>(2).norm() < 1e-6);
            if small && it >= 1 {
                break;
            }
        }
        // The accumulation at the final state, for statistics.
        let a = self.accumulate(s, samples, huber, full);
        (a.n >= 50).then_some(a)
    }
}

fn apply(s: &mut State, d: &SVector<f64, 14>) {
    // Offset: shift the reference epoch; skew: change the rate about the device epoch.
    s.map.reference_epoch_ns += (d[0] * 1e9).round() as i64;
    s.map.skew_ppm += d[1] * 1e6;
    let phi = Vector3::new(d[2], d[3], d[4]);
    let rho = Vector3::new(d[5], d[6], d[7]);
    let psi = Vector3::new(d[8], d[9], d[10]);
    let tau = Vector3::new(d[11], d[12], d[13]);
    s.base_from_tracker = exp_se3(phi, rho) * s.base_from_tracker;
    s.blade_from_marker = exp_se3(psi, tau) * s.blade_from_marker;
}

/// Rigid transform (Kabsch) taking the points `a` onto `b`.
fn kabsch(a: &[Vector3<f64>], b: &[Vector3<f64>]) -> Option<Pose> {
    if a.len() < 3 {
        return None;
    }
    let n = a.len() as f64;
    let ca = a.iter().sum::<Vector3<f64>>() / n;
    let cb = b.iter().sum::<Vector3<f64>>() / n;
    let mut h = Matrix3::zeros();
    for (x, y) in a.iter().zip(b) {
        h += (x - ca) * (y - cb).transpose();
    }
    let svd = h.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let mut d = Matrix3::identity();
    if (vt.transpose() * u.transpose()).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let r = vt.transpose() * d * u.transpose();
    let rot = UnitQuaternion::from_matrix(&r);
    let t = cb - rot * ca;
    Some(Isometry3::from_parts(Translation3::from(t), rot))
}

/// Calibrates the tracker's measurement time (and the transforms) against the robot.
///
/// `initial` maps tracker timestamps to a first guess of the reference time (a sync-based
/// clock, or the identity when both are Unix time). `base_from_tracker` is the given
/// hand–eye calibration (`None`: estimated from scratch by Kabsch at the seeded times);
/// `blade_from_ee_marker` the tool calibration. `Err` says why it cannot be done.
pub fn calibrate(
    tracker: &TrackerPoses,
    robot: &RobotPoses,
    initial: &ClockModel,
    base_from_tracker: Option<&Pose>,
    blade_from_ee_marker: &Pose,
    options: &MotionOptions,
) -> Result<(MotionCalibration, LatencyEstimate), String> {
    let n = tracker.t_dev_ns.len();
    if n < 2 || robot.t_ns.len() < 2 {
        return Err("a stream has fewer than two samples".into());
    }
    // --- Seed: frame-invariant angular-speed correlation over ±search -----------------
    let t_guess: Vec<i64> = tracker
        .t_dev_ns
        .iter()
        .map(|&t| initial.to_reference(t))
        .collect();
    // The seed needs a 10 ms grid at most: the robot thinned to samples ≥ 8 ms apart.
    let thin = {
        let n = robot.t_ns.len() as i64;
        let period = (robot.t_ns[robot.t_ns.len() - 1] - robot.t_ns[0]) / (n - 1).max(1);
        (8_000_000 / period.max(1)).max(1) as usize
    };
    let robot_t_thin: Vec<i64> = robot.t_ns.iter().step_by(thin).copied().collect();
    let robot_r_thin: Vec<[f64; 4]> = robot.rotation_wxyz.iter().step_by(thin).copied().collect();
    let robot_valid = vec![true; robot_t_thin.len()];
    let overlap_guess = (t_guess[n - 1].min(robot.t_ns[robot.t_ns.len() - 1])
        - t_guess[0].max(robot.t_ns[0]))
    .max(0);
    // The search cannot exceed a quarter of the overlap (the correlation needs most of it).
    let search_ns = options.search_ns.min(overlap_guess / 4).max(200_000_000);
    let seed = estimate_latency(
        &RotationSignal {
            t_ns: &t_guess,
            valid: tracker.valid,
            rotation_wxyz: tracker.rotation_wxyz,
        },
        &RotationSignal {
            t_ns: &robot_t_thin,
            valid: &robot_valid,
            rotation_wxyz: &robot_r_thin,
        },
        &LatencyOptions {
            search_ns,
            min_motion_deg: 20.0,
            min_correlation: 0.5,
            fine: false,
        },
    )
    .map_err(|why| {
        format!(
            "the angular-speed correlation found no start (overlap at the initial guess {:.1} s, searched ±{:.1} s): {why}",
            overlap_guess as f64 * 1e-9,
            search_ns as f64 * 1e-9
        )
    })?;

    // --- Samples -----------------------------------------------------------------------
    let valid: Vec<usize> = (0..n)
        .filter(|&i| {
            tracker.valid[i]
                && tracker.translation_mm[i].iter().all(|v| v.is_finite())
                && tracker.rotation_wxyz[i].iter().all(|v| v.is_finite())
        })
        .collect();
    let stride = valid.len().div_ceil(options.max_samples.max(1)).max(1);
    let samples: Vec<Sample> = valid
        .iter()
        .step_by(stride)
        .map(|&i| Sample {
            t_dev: tracker.t_dev_ns[i],
            e: pose(tracker.translation_mm[i], tracker.rotation_wxyz[i]),
        })
        .collect();
    if samples.len() < 100 {
        return Err(format!(
            "only {} tracker samples of the end-effector have a pose",
            samples.len()
        ));
    }
    let device_epoch_ns = samples[samples.len() / 2].t_dev;
    let mut map = *initial;
    // Re-centre the map at the middle sample, then apply the seed lag.
    map.reference_epoch_ns = initial.to_reference(device_epoch_ns) - seed.latency_ns;
    map.device_epoch_ns = device_epoch_ns;

    let sigma_r = options.rotation_sigma_deg.to_radians().max(1e-6);
    let sigma_t = options.translation_sigma_mm.max(1e-4);
    let problem = Problem {
        samples,
        robot: *robot,
        sigma_t,
        sigma_r,
        max_gap_ns: options.max_robot_gap_ns,
    };

    // Motion in the overlap: the blade's path length in the robot log.
    let motion_mm = {
        let (a, b) = (map.to_reference(problem.samples[0].t_dev), {
            map.to_reference(problem.samples[problem.samples.len() - 1].t_dev)
        });
        let lo = robot.t_ns.partition_point(|&t| t < a);
        let hi = robot.t_ns.partition_point(|&t| t <= b);
        (lo + 1..hi)
            .map(|k| {
                (Vector3::from(robot.translation_mm[k])
                    - Vector3::from(robot.translation_mm[k - 1]))
                .norm()
            })
            .filter(|d| d.is_finite())
            .sum::<f64>()
    };
    if motion_mm.is_nan() || motion_mm < options.min_motion_mm {
        return Err(format!(
            "too little motion: the blade moves {motion_mm:.1} mm while both streams record (at least {} mm needed)",
            options.min_motion_mm
        ));
    }

    // --- Initial hand–eye calibration ------------------------------------------------
    let given = base_from_tracker.copied();
    let base0 = match given {
        Some(x) => x,
        None => {
            let mut cur = RobotCursor {
                robot,
                j: 0,
                max_gap_ns: options.max_robot_gap_ns,
            };
            let (mut a, mut b) = (Vec::new(), Vec::new());
            for s in &problem.samples {
                if let Some(r) = cur.at(map.to_reference(s.t_dev)) {
                    a.push(s.e.translation.vector);
                    b.push(r.p + r.r * blade_from_ee_marker.translation.vector);
                }
            }
            kabsch(&a, &b).ok_or("too few paired samples to estimate robot_base_from_tracker")?
        }
    };
    let mut state = State {
        map,
        base_from_tracker: base0,
        blade_from_marker: *blade_from_ee_marker,
    };
    // Time only, with the transforms as given (or as first estimated).
    let all = &problem.samples[..];
    let a_given = problem
        .solve(&mut state, all, false, 30)
        .ok_or("too few tracker samples overlap the robot log at the seeded time")?;
    let given_rms = (a_given.sum_t2 / a_given.n as f64).sqrt();
    let mut a_final = a_given;
    // The time block of the inverse normal matrix: from the 14-unknown matrix of the strided
    // solve when the transforms are fitted (their correlation with the time is counted),
    // scaled to all samples; else the 2×2 time matrix.
    let mut time_cov: Option<SMatrix<f64, 2, 2>> = None;
    if options.fit_calibration {
        // Time and both transforms on at most 4,000 strided samples (the 12 transform
        // unknowns need far fewer than the time), then the time again on all of them; on a
        // copy, kept only when both succeed.
        let k = all.len().div_ceil(4_000).max(1);
        let strided: Vec<Sample> = all.iter().step_by(k).cloned().collect();
        let mut trial = state;
        if let Some(full) = problem.solve(&mut trial, &strided, true, 30)
            && let Some(a) = problem.solve(&mut trial, all, false, 30)
        {
            time_cov = damped(full.h).try_inverse().map(|c| {
                c.fixed_view::<2, 2>(0, 0).into_owned() * (full.n as f64 / a.n.max(1) as f64)
            });
            state = trial;
            a_final = a;
        }
    }
    let n_used = a_final.n;
    let dof = (6 * n_used).saturating_sub(14).max(1) as f64;
    let scale2 = a_final.chi2 / dof;
    let cov = time_cov.or_else(|| {
        a_final
            .h
            .fixed_view::<2, 2>(0, 0)
            .into_owned()
            .try_inverse()
    });
    let (formal_offset_ns, formal_skew_ppm) = match cov {
        Some(c) if scale2.is_finite() && c[(0, 0)] > 0.0 && c[(1, 1)] > 0.0 => (
            (c[(0, 0)] * scale2.max(1e-12)).sqrt() * 1e9,
            (c[(1, 1)] * scale2.max(1e-12)).sqrt() * 1e6,
        ),
        _ => {
            return Err(
                "the motion does not determine the tracker's time (singular normal matrix)".into(),
            );
        }
    };
    if !(formal_offset_ns.is_finite()
        && formal_skew_ppm.is_finite()
        && state.map.skew_ppm.is_finite())
    {
        return Err("the calibration did not converge to finite values".into());
    }

    // --- Windows: the model held, one shift per window -----------------------------------
    let (d0, d1) = (
        problem.samples[0].t_dev,
        problem.samples[problem.samples.len() - 1].t_dev,
    );
    let mut windows = Vec::new();
    let mut lo = d0;
    // At least 8 windows over the span, so the χ² check has something to count.
    let win = options.window_ns.min((d1 - d0) / 8).max(1_000_000_000);
    let huber = 3.0 * (a_final.chi2 / n_used.max(1) as f64).sqrt().max(1e-9);
    while lo < d1 {
        let hi = (lo + win).min(d1 + 1);
        let (i0, i1) = (
            all.partition_point(|s| s.t_dev < lo),
            all.partition_point(|s| s.t_dev < hi),
        );
        let mut shift = 0.0f64;
        let mut probe = state;
        let mut info = 0.0;
        let mut cnt = 0;
        for _ in 0..2 {
            let a = problem.accumulate(&probe, &all[i0..i1], huber, false);
            if a.n < 20 || a.h[(0, 0)] <= 0.0 {
                cnt = 0;
                break;
            }
            let d = -a.g[0] / a.h[(0, 0)];
            shift += d * 1e9;
            probe.map.reference_epoch_ns += (d * 1e9).round() as i64;
            info = a.h[(0, 0)];
            cnt = a.n;
        }
        if cnt > 0 && info > 0.0 {
            windows.push(WindowShift {
                t_ref_ns: state.map.to_reference(lo / 2 + hi / 2),
                shift_ns: shift,
                sigma_ns: (scale2.max(1e-12) / info).sqrt() * 1e9,
                samples: cnt,
            });
        }
        lo = hi;
    }
    // Honest uncertainty: the windows' shifts against their own formal σ. White residuals
    // give a reduced χ² near 1; correlated residuals, drift or an unmodelled clock give more,
    // and the formal uncertainties are inflated by its root.
    let informative: Vec<&WindowShift> = windows.iter().filter(|w| w.sigma_ns > 0.0).collect();
    let window_rms_ns = if informative.is_empty() {
        0.0
    } else {
        (informative.iter().map(|w| w.shift_ns.powi(2)).sum::<f64>() / informative.len() as f64)
            .sqrt()
    };
    let window_chi2 = if informative.len() >= 3 {
        informative
            .iter()
            .map(|w| (w.shift_ns / w.sigma_ns).powi(2))
            .sum::<f64>()
            / (informative.len() - 2) as f64
    } else {
        1.0
    };
    let inflate = window_chi2.sqrt().max(1.0);
    let (offset_unc, skew_unc) = (formal_offset_ns * inflate, formal_skew_ppm * inflate);

    let fitted_rms_mm = (a_final.sum_t2 / n_used as f64).sqrt();
    let residual_rms_deg = (a_final.sum_r2 / n_used as f64).sqrt().to_degrees();
    let check = given.map(|g| {
        // The corrections, measured where they matter: at the tracked workspace's centre
        // and at the blade origin.
        let centre = problem
            .samples
            .iter()
            .map(|s| s.e.translation.vector)
            .sum::<Vector3<f64>>()
            / problem.samples.len() as f64;
        let c = nalgebra::Point3::from(centre);
        let base_mm = (state.base_from_tracker * c - g * c).norm();
        let base_deg = state
            .base_from_tracker
            .rotation
            .angle_to(&g.rotation)
            .to_degrees();
        // The blade origin in the marker frame, fitted and given.
        let origin = nalgebra::Point3::origin();
        let tool_mm = (state.blade_from_marker.inverse() * origin
            - blade_from_ee_marker.inverse() * origin)
            .norm();
        let tool_deg = state
            .blade_from_marker
            .rotation
            .angle_to(&blade_from_ee_marker.rotation)
            .to_degrees();
        CalibrationCheck {
            given_residual_rms_mm: given_rms,
            fitted_residual_rms_mm: fitted_rms_mm,
            base_correction_mm: base_mm,
            base_correction_deg: base_deg,
            tool_correction_mm: tool_mm,
            tool_correction_deg: tool_deg,
        }
    });
    let cal = MotionCalibration {
        measured_from_device: state.map,
        offset_uncertainty_ns: offset_unc,
        skew_uncertainty_ppm: skew_unc,
        samples: n_used,
        device_span_ns: [d0, d1],
        motion_mm,
        residual_rms_mm: fitted_rms_mm,
        residual_rms_deg,
        seed_lag_ns: seed.latency_ns,
        seed_correlation: seed.peak_correlation,
        windows,
        window_rms_ns,
        window_chi2,
        robot_base_from_tracker: RigidJson::from_pose(&state.base_from_tracker),
        blade_from_ee_marker: RigidJson::from_pose(&state.blade_from_marker),
        check,
    };
    Ok((cal, seed))
}
