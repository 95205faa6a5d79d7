//! Forward and inverse kinematics of a Universal Robots arm (UR5e by default), so that the
//! synthetic robot stream is self-consistent: every logged TCP pose is `FK(logged joints)`.
//!
//! # Convention
//!
//! Standard (distal) Denavit–Hartenberg parameters exactly as Universal Robots publishes
//! them, with lengths in millimetres. Link `i` (1-based) is
//! `T_i = Rz(q_i) · Tz(d_i) · Tx(a_i) · Rx(alpha_i)` and
//! `base_from_flange = T_1 · T_2 · … · T_6`. The base frame is the controller's `base`
//! frame (the one RTDE `actual_TCP_pose` is expressed in; ROS `base_link` is this frame
//! turned 180° about z). At `q = 0` the arm is stretched along −x: the flange sits at
//! `(a2 + a3, −(d4 + d6), d1 − d5) = (−817.2, −232.9, 62.8)` mm with
//! `base_from_flange.rotation = Rx(+90°)` (flange x = base x, flange y = base z,
//! flange z = −base y).
//!
//! The TCP (the saw blade) is `base_from_tcp = base_from_flange · flange_from_tcp`.

use nalgebra::{
    Matrix3, Matrix6, Quaternion, Rotation3, Translation3, UnitQuaternion, Vector3, Vector6,
};

use crate::geom::Pose;

use std::f64::consts::{FRAC_PI_2, PI, TAU};

/// UR5e joint limits in radians, `(min, max)` per joint: ±2π, except the elbow at ±π.
pub const UR5E_JOINT_LIMITS_RAD: [(f64, f64); 6] = [
    (-TAU, TAU),
    (-TAU, TAU),
    (-PI, PI),
    (-TAU, TAU),
    (-TAU, TAU),
    (-TAU, TAU),
];

/// IK stops when the TCP position error is below this (mm).
pub const IK_POSITION_TOL_MM: f64 = 1e-6;
/// IK stops when the TCP orientation error is below this (rad).
pub const IK_ORIENTATION_TOL_RAD: f64 = 1e-9;
/// Most forward-kinematics evaluations (accepted plus rejected LM steps) one IK solve may use.
pub const IK_MAX_EVALUATIONS: u32 = 100;

/// Length that turns an orientation error (rad) into an equivalent position error (mm) in
/// the IK's cost: 1e-9 rad × 1000 mm = 1e-6 mm, so both tolerances weigh the same.
const ORIENTATION_WEIGHT_MM: f64 = 1000.0;
/// Initial Levenberg–Marquardt factor; the damping is `mu · |weighted error|²` (mm²).
const MU_START: f64 = 1e-3;
const MU_MIN: f64 = 1e-9;
const MU_MAX: f64 = 1e9;

/// A serial 6-axis arm in standard DH form (millimetres, radians) with a tool on its flange.
#[derive(Debug, Clone, PartialEq)]
pub struct Ur {
    /// DH link offsets `d_i` along the previous z, mm.
    pub d: [f64; 6],
    /// DH link lengths `a_i` along the new x, mm.
    pub a: [f64; 6],
    /// DH link twists `alpha_i` about the new x, rad.
    pub alpha: [f64; 6],
    /// The TCP (saw blade) frame in the flange (`tool0`) frame, mm.
    pub flange_from_tcp: Pose,
}

/// Why [`Ur::solve_ik`] gave up; every variant carries what a caller needs to diagnose it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IkError {
    /// The target pose or the seed holds a NaN or an infinity.
    #[error("IK target or seed is not finite")]
    NonFinite,
    /// The iterations stalled or ran out before the tolerances were met.
    #[error(
        "IK did not converge after {evaluations} evaluations: residual {position_mm:.3e} mm, \
         {orientation_rad:.3e} rad"
    )]
    NoConvergence {
        /// Forward-kinematics evaluations used.
        evaluations: u32,
        /// Remaining TCP position error, mm.
        position_mm: f64,
        /// Remaining TCP orientation error, rad.
        orientation_rad: f64,
        /// The best joint vector found.
        q: [f64; 6],
    },
    /// The pose was reached, but only with a joint outside its limits.
    #[error(
        "IK solution puts q[{joint}] at {value_rad:.6} rad, outside [{min_rad:.6}, {max_rad:.6}] \
         (residual {position_mm:.3e} mm, {orientation_rad:.3e} rad)"
    )]
    JointLimit {
        /// 0-based joint index.
        joint: usize,
        /// The offending joint angle, rad.
        value_rad: f64,
        /// Lower limit, rad.
        min_rad: f64,
        /// Upper limit, rad.
        max_rad: f64,
        /// Remaining TCP position error, mm.
        position_mm: f64,
        /// Remaining TCP orientation error, rad.
        orientation_rad: f64,
        /// The joint vector that reached the pose.
        q: [f64; 6],
    },
}

/// Every joint axis and origin of one configuration, plus the TCP frame.
struct Chain {
    /// `z_{i}`: axis of joint `i` (0-based) in the base frame.
    axis: [Vector3<f64>; 6],
    /// Origin of the frame joint `i` (0-based) turns about, base frame, mm.
    origin: [Vector3<f64>; 6],
    /// Flange rotation and position.
    flange_r: Matrix3<f64>,
    flange_p: Vector3<f64>,
    /// TCP rotation and position.
    tcp_r: Matrix3<f64>,
    tcp_p: Vector3<f64>,
}

/// The UR5e with the given tool; DH values from Universal Robots, converted to millimetres.
pub fn ur5e(flange_from_tcp: Pose) -> Ur {
    Ur {
        d: [162.5, 0.0, 0.0, 133.3, 99.7, 99.6],
        a: [0.0, -425.0, -392.2, 0.0, 0.0, 0.0],
        alpha: [FRAC_PI_2, 0.0, 0.0, FRAC_PI_2, -FRAC_PI_2, 0.0],
        flange_from_tcp,
    }
}

fn pose_from_parts(r: &Matrix3<f64>, p: &Vector3<f64>) -> Pose {
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*r));
    Pose::from_parts(Translation3::from(*p), rot)
}

impl Ur {
    fn chain(&self, q: &[f64; 6]) -> Chain {
        let mut r = Matrix3::identity();
        let mut p = Vector3::zeros();
        let mut axis = [Vector3::zeros(); 6];
        let mut origin = [Vector3::zeros(); 6];
        for i in 0..6 {
            axis[i] = r.column(2).into_owned();
            origin[i] = p;
            let (st, ct) = q[i].sin_cos();
            let (sa, ca) = self.alpha[i].sin_cos();
            #[rustfmt::skip]
            let link = Matrix3::new(
                ct, -st * ca, st * sa,
                st, ct * ca, -ct * sa,
                0.0, sa, ca,
            );
            p += r * Vector3::new(self.a[i] * ct, self.a[i] * st, self.d[i]);
            r *= link;
        }
        let tool_r = self
            .flange_from_tcp
            .rotation
            .to_rotation_matrix()
            .into_inner();
        let tool_p = self.flange_from_tcp.translation.vector;
        Chain {
            axis,
            origin,
            flange_r: r,
            flange_p: p,
            tcp_r: r * tool_r,
            tcp_p: p + r * tool_p,
        }
    }

    /// Forward kinematics to the flange (`tool0`), mm.
    pub fn base_from_flange(&self, q: &[f64; 6]) -> Pose {
        let c = self.chain(q);
        pose_from_parts(&c.flange_r, &c.flange_p)
    }

    /// Forward kinematics to the TCP: `base_from_flange(q) · flange_from_tcp`, mm.
    pub fn base_from_tcp(&self, q: &[f64; 6]) -> Pose {
        self.base_from_flange(q) * self.flange_from_tcp
    }

    /// Geometric Jacobian of the TCP in the base frame, computed analytically:
    /// rows 0–2 are the TCP's linear velocity (mm/rad), rows 3–5 its angular velocity
    /// (rad/rad); column `i` is `[z_i × (p_tcp − o_i); z_i]`.
    pub fn jacobian(&self, q: &[f64; 6]) -> Matrix6<f64> {
        jacobian_of(&self.chain(q), 1.0)
    }

    /// Inverse kinematics by Levenberg–Marquardt (damped least squares with damping
    /// `mu·|e|²`, `mu` adapted on step acceptance), warm-started from `q_seed`.
    ///
    /// Converges to the solution nearest the seed (for smooth trajectories: the previous
    /// sample's solution) with TCP position error below [`IK_POSITION_TOL_MM`] and
    /// orientation error below [`IK_ORIENTATION_TOL_RAD`]. No allocation: each iteration is
    /// one forward-kinematics pass and one 6×6 Cholesky solve. Fails with the residual when
    /// the tolerances are not met within [`IK_MAX_EVALUATIONS`] evaluations, or when the
    /// solution leaves [`UR5E_JOINT_LIMITS_RAD`] (angles are never wrapped by 2π, so joint
    /// trajectories stay continuous).
    pub fn solve_ik(
        &self,
        target_base_from_tcp: &Pose,
        q_seed: &[f64; 6],
    ) -> Result<[f64; 6], IkError> {
        let target_p = target_base_from_tcp.translation.vector;
        let target_q = target_base_from_tcp.rotation;
        let finite = target_p.iter().all(|v| v.is_finite())
            && target_q.coords.iter().all(|v| v.is_finite())
            && q_seed.iter().all(|v| v.is_finite());
        if !finite {
            return Err(IkError::NonFinite);
        }
        let target_r = target_q.to_rotation_matrix().into_inner();

        let mut q = *q_seed;
        let mut chain = self.chain(&q);
        let mut e = weighted_error(&chain, &target_r, &target_p);
        let mut cost = e.norm_squared();
        let mut mu = MU_START;
        let mut evaluations = 1;
        loop {
            let (pos, ori) = residuals(&e);
            if pos < IK_POSITION_TOL_MM && ori < IK_ORIENTATION_TOL_RAD {
                return check_limits(q, pos, ori);
            }
            if evaluations >= IK_MAX_EVALUATIONS || mu > MU_MAX {
                return Err(IkError::NoConvergence {
                    evaluations,
                    position_mm: pos,
                    orientation_rad: ori,
                    q,
                });
            }
            let j = jacobian_of(&chain, ORIENTATION_WEIGHT_MM);
            let jtj = j.tr_mul(&j);
            let g = j.tr_mul(&e);
            // Try damped steps until one lowers the cost (or the budget runs out).
            while evaluations < IK_MAX_EVALUATIONS && mu <= MU_MAX {
                let lambda = mu * cost;
                let mut a = jtj;
                for k in 0..6 {
                    a[(k, k)] += lambda;
                }
                let Some(chol) = a.cholesky() else {
                    mu *= 10.0;
                    continue;
                };
                let dq = chol.solve(&g);
                let mut q_new = q;
                for k in 0..6 {
                    q_new[k] += dq[k];
                }
                let chain_new = self.chain(&q_new);
                let e_new = weighted_error(&chain_new, &target_r, &target_p);
                let cost_new = e_new.norm_squared();
                evaluations += 1;
                if cost_new < cost {
                    q = q_new;
                    chain = chain_new;
                    e = e_new;
                    cost = cost_new;
                    mu = (mu * 0.1).max(MU_MIN);
                    break;
                }
                mu *= 10.0;
            }
        }
    }
}

/// Jacobian with the angular rows scaled by `w` (mm per rad; 1 for the geometric one).
fn jacobian_of(c: &Chain, w: f64) -> Matrix6<f64> {
    let mut j = Matrix6::zeros();
    for i in 0..6 {
        let z = c.axis[i];
        let v = z.cross(&(c.tcp_p - c.origin[i]));
        for k in 0..3 {
            j[(k, i)] = v[k];
            j[(k + 3, i)] = w * z[k];
        }
    }
    j
}

/// `[p_target − p; W · log(R_target · Rᵀ)]`: the error in the base frame, orientation
/// weighted by [`ORIENTATION_WEIGHT_MM`].
fn weighted_error(c: &Chain, target_r: &Matrix3<f64>, target_p: &Vector3<f64>) -> Vector6<f64> {
    let dp = target_p - c.tcp_p;
    let dr = target_r * c.tcp_r.transpose();
    let dq = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(dr));
    let w = rotvec_from_rotation(&dq) * ORIENTATION_WEIGHT_MM;
    Vector6::new(dp.x, dp.y, dp.z, w.x, w.y, w.z)
}

/// Unweighted (mm, rad) norms of a weighted error.
fn residuals(e: &Vector6<f64>) -> (f64, f64) {
    let pos = e.fixed_rows::<3>(0).norm();
    let ori = e.fixed_rows::<3>(3).norm() / ORIENTATION_WEIGHT_MM;
    (pos, ori)
}

fn check_limits(q: [f64; 6], pos: f64, ori: f64) -> Result<[f64; 6], IkError> {
    for (joint, (&v, &(lo, hi))) in q.iter().zip(UR5E_JOINT_LIMITS_RAD.iter()).enumerate() {
        if !(lo..=hi).contains(&v) {
            return Err(IkError::JointLimit {
                joint,
                value_rad: v,
                min_rad: lo,
                max_rad: hi,
                position_mm: pos,
                orientation_rad: ori,
                q,
            });
        }
    }
    Ok(q)
}

/// UR rotation vector (unit axis · angle, angle in [0, π]) of a rotation; accurate near 0
/// (series) and near π (half-angle `atan2`, no `acos`).
pub fn rotvec_from_rotation(r: &UnitQuaternion<f64>) -> Vector3<f64> {
    let q = r.quaternion();
    // q and −q are the same rotation; w ≥ 0 puts the angle in [0, π].
    let (w, v) = if q.w < 0.0 {
        (-q.w, -q.imag())
    } else {
        (q.w, q.imag())
    };
    let s = v.norm();
    // angle = 2·atan2(s, w); scale = angle / s.
    let scale = if s < 1e-6 {
        // atan(x) = x − x³/3 + …, with x = s/w and w ≈ 1: error O(s⁴) ≈ 1e-24.
        let x2 = s * s / (w * w);
        2.0 / w * (1.0 - x2 / 3.0)
    } else {
        2.0 * s.atan2(w) / s
    };
    v * scale
}

/// Rotation of a UR rotation vector (unit axis · angle); exact inverse of
/// [`rotvec_from_rotation`] for angles in [0, π] (longer vectors give the same rotation as
/// their equivalent in [0, π]).
pub fn rotation_from_rotvec(v: &Vector3<f64>) -> UnitQuaternion<f64> {
    let theta = v.norm();
    let half = 0.5 * theta;
    // sin(θ/2)/θ, with its series near 0.
    let k = if theta < 1e-4 {
        let t2 = theta * theta;
        0.5 - t2 / 48.0 + t2 * t2 / 3840.0
    } else {
        half.sin() / theta
    };
    UnitQuaternion::new_normalize(Quaternion::new(half.cos(), v.x * k, v.y * k, v.z * k))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, Unit};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn saw_tool() -> Pose {
        // A saw blade 180 mm out along the flange z, offset 25 mm, blade plane turned 90°.
        Isometry3::from_parts(
            Translation3::new(0.0, 25.0, 180.0),
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), FRAC_PI_2),
        )
    }

    fn pose_err(a: &Pose, b: &Pose) -> (f64, f64) {
        let dp = (a.translation.vector - b.translation.vector).norm();
        let dr = rotvec_from_rotation(&(a.rotation * b.rotation.inverse())).norm();
        (dp, dr)
    }

    #[test]
    fn home_pose_matches_ur5e_zero_configuration() {
        let ur = ur5e(Pose::identity());
        let f = ur.base_from_flange(&[0.0; 6]);
        let t = f.translation.vector;
        assert!(
            (t - Vector3::new(-817.2, -232.9, 62.8)).norm() < 1e-9,
            "{t}"
        );
        assert!((t.x - (ur.a[1] + ur.a[2])).abs() < 1e-9);
        assert!((t.y + ur.d[3] + ur.d[5]).abs() < 1e-9);
        assert!((t.z - (ur.d[0] - ur.d[4])).abs() < 1e-9);
        let expect = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), FRAC_PI_2);
        assert!(f.rotation.angle_to(&expect) < 1e-12);
        // A TCP offset along the flange z points along −y of the base at home.
        let ur = ur5e(Isometry3::translation(0.0, 0.0, 100.0));
        let t = ur.base_from_tcp(&[0.0; 6]).translation.vector;
        assert!(
            (t - Vector3::new(-817.2, -332.9, 62.8)).norm() < 1e-9,
            "{t}"
        );
    }

    #[test]
    fn jacobian_matches_central_differences() {
        let ur = ur5e(saw_tool());
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let h = 1e-6;
        for _ in 0..20 {
            let q: [f64; 6] = std::array::from_fn(|_| rng.random_range(-PI..PI));
            let j = ur.jacobian(&q);
            for i in 0..6 {
                let (mut qp, mut qm) = (q, q);
                qp[i] += h;
                qm[i] -= h;
                let (tp, tm) = (ur.base_from_tcp(&qp), ur.base_from_tcp(&qm));
                let dv = (tp.translation.vector - tm.translation.vector) / (2.0 * h);
                let dw = rotvec_from_rotation(&(tp.rotation * tm.rotation.inverse())) / (2.0 * h);
                for k in 0..3 {
                    assert!((j[(k, i)] - dv[k]).abs() < 1e-5, "linear {k},{i}");
                    assert!((j[(k + 3, i)] - dw[k]).abs() < 1e-8, "angular {k},{i}");
                }
            }
        }
    }

    #[test]
    fn ik_round_trips_random_configurations_from_nearby_seeds() {
        let ur = ur5e(saw_tool());
        let mut rng = ChaCha8Rng::seed_from_u64(42);
        let mut tested = 0;
        while tested < 200 {
            let q: [f64; 6] = std::array::from_fn(|_| rng.random_range(-PI..PI));
            // Skip configurations close to a singularity (there the "nearby" solution is
            // ill-defined); weighted exactly as the solver weighs them.
            let mut j = ur.jacobian(&q);
            for r in 3..6 {
                for c in 0..6 {
                    j[(r, c)] *= ORIENTATION_WEIGHT_MM;
                }
            }
            if j.singular_values().min() < 50.0 {
                continue;
            }
            let seed: [f64; 6] = std::array::from_fn(|i| q[i] + rng.random_range(-0.02..0.02));
            let target = ur.base_from_tcp(&q);
            let sol = ur
                .solve_ik(&target, &seed)
                .unwrap_or_else(|e| panic!("{q:?}: {e}"));
            let (dp, dr) = pose_err(&ur.base_from_tcp(&sol), &target);
            assert!(dp < 1e-6 && dr < 1e-9, "{dp:e} mm {dr:e} rad");
            for i in 0..6 {
                assert!(
                    (sol[i] - q[i]).abs() < 1e-6,
                    "joint {i}: {} vs {}",
                    sol[i],
                    q[i]
                );
            }
            tested += 1;
        }
    }

    #[test]
    fn ik_follows_a_smooth_path_with_warm_starts() {
        let ur = ur5e(saw_tool());
        let q0 = [0.3, -1.6, 1.9, -1.9, -1.57, 0.4];
        let start = ur.base_from_tcp(&q0);
        let axis = Unit::new_normalize(Vector3::new(0.3, -0.5, 0.8));
        let n = 1000;
        let targets: Vec<Pose> = (0..n)
            .map(|k| {
                let t = k as f64 / n as f64 * TAU;
                let dp = Vector3::new(
                    60.0 * t.sin(),
                    40.0 * (1.0 - t.cos()),
                    20.0 * (2.0 * t).sin(),
                );
                let dr = UnitQuaternion::from_axis_angle(&axis, 10f64.to_radians() * t.sin());
                Isometry3::from_parts(
                    Translation3::from(start.translation.vector + dp),
                    start.rotation * dr,
                )
            })
            .collect();
        let mut q = q0;
        let (mut max_dp, mut max_dr, mut max_step) = (0.0f64, 0.0f64, 0.0f64);
        let t0 = std::time::Instant::now();
        let mut sols = Vec::with_capacity(n);
        for target in &targets {
            let next = ur.solve_ik(target, &q).unwrap_or_else(|e| panic!("{e}"));
            for i in 0..6 {
                max_step = max_step.max((next[i] - q[i]).abs());
            }
            q = next;
            sols.push(q);
        }
        let elapsed = t0.elapsed();
        for (target, q) in targets.iter().zip(&sols) {
            let (dp, dr) = pose_err(&ur.base_from_tcp(q), target);
            max_dp = max_dp.max(dp);
            max_dr = max_dr.max(dr);
        }
        eprintln!(
            "smooth path: {:.2} µs per IK solve, max error {max_dp:.2e} mm {max_dr:.2e} rad, \
             max joint step {max_step:.2e} rad",
            elapsed.as_secs_f64() * 1e6 / n as f64
        );
        assert!(max_dp < 1e-6 && max_dr < 1e-9);
        assert!(max_step < 0.02, "joint trajectory jumped by {max_step} rad");
    }

    #[test]
    fn ik_reports_unreachable_targets_and_joint_limits() {
        let ur = ur5e(saw_tool());
        let far = Isometry3::translation(3000.0, 0.0, 0.0);
        match ur.solve_ik(&far, &[0.0, -1.5, 1.5, -1.5, -1.5, 0.0]) {
            Err(IkError::NoConvergence { position_mm, .. }) => assert!(position_mm > 100.0),
            other => panic!("{other:?}"),
        }
        let q = [0.3, -1.6, 1.9, -1.9, -1.57, TAU + 0.01];
        let target = ur.base_from_tcp(&q);
        let mut seed = q;
        seed[5] -= 0.005;
        match ur.solve_ik(&target, &seed) {
            Err(IkError::JointLimit {
                joint: 5,
                value_rad,
                ..
            }) => {
                assert!((value_rad - q[5]).abs() < 1e-6)
            }
            other => panic!("{other:?}"),
        }
        let nan = Isometry3::translation(f64::NAN, 0.0, 0.0);
        assert_eq!(ur.solve_ik(&nan, &q), Err(IkError::NonFinite));
    }

    #[test]
    fn rotvec_round_trips_near_zero_and_near_pi() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut angles = vec![
            0.0, 1e-300, 1e-15, 1e-9, 1e-7, 1e-6, 1e-5, 1e-4, 0.3, 1.0, 2.0,
        ];
        angles.extend([PI - 1e-4, PI - 1e-6, PI - 1e-9, PI - 1e-12, PI]);
        for &angle in &angles {
            for _ in 0..20 {
                let axis = Unit::new_normalize(Vector3::new(
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                ));
                let v = axis.into_inner() * angle;
                let r = rotation_from_rotvec(&v);
                let reference = UnitQuaternion::from_axis_angle(&axis, angle);
                assert!(r.angle_to(&reference) < 1e-15 || angle == 0.0, "{angle}");
                let back = rotvec_from_rotation(&r);
                if angle < PI - 1e-9 {
                    assert!(
                        (back - v).norm() <= 4e-16 * angle.max(1e-300) + 1e-300,
                        "{angle}"
                    );
                } else {
                    // At π, v and −v are the same rotation.
                    assert!((back - v).norm().min((back + v).norm()) < 1e-12, "{angle}");
                    assert!((back.norm() - angle).abs() < 1e-12);
                }
                // And rotation → rotvec → rotation.
                assert!(rotation_from_rotvec(&back).angle_to(&r) < 1e-15);
                assert!(back.norm() <= PI + 1e-15);
            }
        }
        // A quaternion with w < 0 still maps to an angle in [0, π].
        let q = UnitQuaternion::new_normalize(Quaternion::new(-0.9, 0.1, 0.2, 0.3));
        let v = rotvec_from_rotation(&q);
        assert!(v.norm() <= PI);
        assert!(rotation_from_rotvec(&v).angle_to(&q) < 1e-15);
    }
}
