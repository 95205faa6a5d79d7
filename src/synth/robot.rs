//! Drives the robot through the scenario: inverse kinematics at every controller cycle,
//! then the UR RTDE recorder CSV and the same stream as a ROS 2 MCAP recording.

use std::fmt::Write as _;
use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::kinematics::{IkError, Ur, rotvec_from_rotation};
use super::mcap_write::{McapTopicNames, RobotMsg, write_robot_mcap};
use super::scenario::{Motion, Scenario};
use crate::error::{Error, IoContext, Result};
use crate::geom::Pose;
use crate::time::ClockModel;

fn is_zero(v: &i64) -> bool {
    *v == 0
}

/// Robot clock and sampling truth.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobotTruth {
    /// Controller clock (`timestamp`, s since boot) → reference.
    pub clock: ClockModel,
    /// The log's own latency: the row stamped `t` holds the state of reference time
    /// `clock(t) − log_latency_ns`.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub log_latency_ns: i64,
    /// Controller cycle in device time.
    pub period_ns: i64,
    /// Device time of the first sample.
    pub first_device_ns: i64,
    /// Number of samples.
    pub samples: usize,
}

/// One controller cycle.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotSample {
    /// Controller timestamp, ns since boot.
    pub t_dev_ns: i64,
    /// Reference time of the controller stamp (the state held `log_latency_ns` earlier).
    pub t_ref_ns: i64,
    /// Joint angles, rad.
    pub q: [f64; 6],
    /// Joint velocities, rad/s.
    pub qd: [f64; 6],
    /// Joint torques, N·m.
    pub tau: [f64; 6],
    /// TCP (blade) in the base frame, mm.
    pub base_from_tcp: Pose,
    /// Digital output bits.
    pub digital_out: u32,
}

/// A console-commanded digital-output toggle (the robot half of a sync event).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DoSync {
    /// Console command time, reference ns.
    pub command_ref_ns: i64,
    /// New value of output 0.
    pub value: u8,
    /// Command → output latency, ns.
    pub delay_ns: i64,
}

/// A start configuration for the first IK solve: tries a grid of seeds far from each other.
fn initial_solution(ur: &Ur, target: &Pose) -> Result<[f64; 6], IkError> {
    use std::f64::consts::{FRAC_PI_2, FRAC_PI_4, PI};
    let mut last = Err(IkError::NonFinite);
    let mut best: Option<(f64, [f64; 6])> = None;
    for q1 in [
        0.0,
        FRAC_PI_2,
        -FRAC_PI_2,
        PI,
        -PI + 0.01,
        FRAC_PI_4,
        -FRAC_PI_4,
        3.0 * FRAC_PI_4,
        -3.0 * FRAC_PI_4,
    ] {
        for q2 in [-FRAC_PI_2, -FRAC_PI_4, -3.0 * FRAC_PI_4] {
            for q3 in [FRAC_PI_2, -FRAC_PI_2, FRAC_PI_4, -FRAC_PI_4] {
                for q5 in [FRAC_PI_2, -FRAC_PI_2] {
                    for q4 in [-FRAC_PI_2, 0.0, FRAC_PI_2] {
                        let seed = [q1, q2, q3, q4, q5, 0.0];
                        match ur.solve_ik(target, &seed) {
                            // Start with every joint in (−π, π]: the most room either way.
                            Ok(q) => {
                                let q = q.map(|a| {
                                    a - std::f64::consts::TAU * (a / std::f64::consts::TAU).round()
                                });
                                let cost: f64 = q.iter().map(|a| a.abs()).fold(0.0, f64::max);
                                if best.as_ref().is_none_or(|(c, _)| cost < *c) {
                                    best = Some((cost, q));
                                }
                            }
                            Err(e) => last = Err(e),
                        }
                    }
                }
            }
        }
    }
    best.map(|(_, q)| Ok(q)).unwrap_or(last)
}

fn torques(q: &[f64; 6], cutting: bool, t_s: f64) -> [f64; 6] {
    // Gravity load of a UR5e-sized arm with a 1.8 kg saw, plus the cutting reaction.
    let (s2, s23) = (q[1], q[1] + q[2]);
    let mut tau = [
        0.08 * q[0].sin(),
        -41.0 * s2.cos() - 14.0 * s23.cos(),
        -14.0 * s23.cos(),
        -1.6 * (s23 + q[3]).cos(),
        0.35 * q[4].sin(),
        0.02,
    ];
    if cutting {
        let vib = (std::f64::consts::TAU * 38.0 * t_s).sin();
        for (i, t) in tau.iter_mut().enumerate().take(4) {
            *t += (3.0 + 0.8 * vib) / (1.0 + i as f64);
        }
    }
    tau
}

/// Follows the scenario's blade with inverse kinematics at the given case times (ns after
/// the case start), warm-starting every solve from the previous joints.
pub fn follow(
    ur: &Ur,
    scenario: &Scenario,
    times_rel_ns: impl Iterator<Item = i64>,
) -> Result<Vec<[f64; 6]>> {
    let mut out: Vec<[f64; 6]> = Vec::with_capacity(times_rel_ns.size_hint().0);
    for t_rel in times_rel_ns {
        let target = scenario.base_from_blade(t_rel);
        let q_prev = out.last().copied();
        let solved = match q_prev {
            None => initial_solution(ur, &target),
            Some(seed) => {
                // Near a wrist singularity the damped steps are short: continue from the best
                // joints found a few times before giving up.
                let mut r = ur.solve_ik(&target, &seed);
                for _ in 0..8 {
                    match r {
                        Err(IkError::NoConvergence { q, .. }) => r = ur.solve_ik(&target, &q),
                        _ => break,
                    }
                }
                r
            }
        };
        let q = solved.map_err(|e| {
            let seg = scenario.segment_at(t_rel);
            let p = target.translation.vector;
            Error::Config(format!(
                "synth: the robot cannot follow the scenario at {:.3} s ({:?} of plane {:?}, TCP target {:.1} {:.1} {:.1} mm in base): {e}",
                t_rel as f64 * 1e-9,
                seg.motion,
                seg.plane,
                p.x,
                p.y,
                p.z,
            ))
        })?;
        out.push(q);
    }
    Ok(out)
}

/// Samples the robot at every controller cycle of `truth`.
pub fn sample_robot(
    ur: &Ur,
    scenario: &Scenario,
    reference_start_ns: i64,
    truth: &RobotTruth,
    syncs: &[DoSync],
) -> Result<Vec<RobotSample>> {
    let t_dev = |k: usize| truth.first_device_ns + k as i64 * truth.period_ns;
    let times = (0..truth.samples)
        .map(|k| truth.clock.to_reference(t_dev(k)) - truth.log_latency_ns - reference_start_ns);
    let joints = follow(ur, scenario, times)?;
    let mut out: Vec<RobotSample> = Vec::with_capacity(truth.samples);
    let mut next_sync = 0;
    let mut digital_out = 0u32;
    for (k, q) in joints.into_iter().enumerate() {
        let t_ref = truth.clock.to_reference(t_dev(k));
        let t_rel = t_ref - reference_start_ns;
        while next_sync < syncs.len()
            && syncs[next_sync].command_ref_ns + syncs[next_sync].delay_ns <= t_ref
        {
            digital_out = syncs[next_sync].value as u32;
            next_sync += 1;
        }
        let cutting = scenario.segment_at(t_rel - truth.log_latency_ns).motion == Motion::Cut;
        out.push(RobotSample {
            t_dev_ns: t_dev(k),
            t_ref_ns: t_ref,
            q,
            qd: [0.0; 6],
            tau: torques(&q, cutting, (t_rel - truth.log_latency_ns) as f64 * 1e-9),
            base_from_tcp: ur.base_from_tcp(&q),
            digital_out,
        });
    }
    // Joint velocities by central differences (one-sided at the ends).
    let n = out.len();
    let dt = truth.period_ns as f64 * 1e-9;
    for k in 0..n {
        let (a, b, h) = match (k.checked_sub(1), (k + 1 < n).then_some(k + 1)) {
            (Some(a), Some(b)) => (a, b, 2.0 * dt),
            (None, Some(b)) => (k, b, dt),
            (Some(a), None) => (a, k, dt),
            (None, None) => (k, k, 1.0),
        };
        let (qa, qb) = (out[a].q, out[b].q);
        out[k].qd = std::array::from_fn(|i| (qb[i] - qa[i]) / h);
    }
    Ok(out)
}

fn push6(line: &mut String, v: &[f64; 6]) {
    for x in v {
        let _ = write!(line, " {x:.7}");
    }
}

/// Writes the UR RTDE recorder CSV (space separated, one header line).
pub fn write_rtde_csv(path: &Path, samples: &[RobotSample]) -> Result<()> {
    let mut s = String::with_capacity(samples.len() * 420 + 1024);
    s.push_str("timestamp");
    for name in [
        "target_q",
        "actual_q",
        "actual_qd",
        "actual_current",
        "target_moment",
        "actual_TCP_pose",
    ] {
        for i in 0..6 {
            let _ = write!(s, " {name}_{i}");
        }
    }
    s.push_str(" actual_digital_output_bits robot_mode safety_status\n");
    for (k, r) in samples.iter().enumerate() {
        let next = samples.get(k + 1).unwrap_or(r);
        let _ = write!(
            s,
            "{}.{:06}",
            r.t_dev_ns / 1_000_000_000,
            (r.t_dev_ns % 1_000_000_000) / 1000
        );
        push6(&mut s, &next.q);
        push6(&mut s, &r.q);
        push6(&mut s, &r.qd);
        let current: [f64; 6] = std::array::from_fn(|i| r.tau[i] * 0.105);
        push6(&mut s, &current);
        push6(&mut s, &r.tau);
        let p = r.base_from_tcp.translation.vector / 1000.0;
        let rv = rotvec_from_rotation(&r.base_from_tcp.rotation);
        push6(&mut s, &[p.x, p.y, p.z, rv.x, rv.y, rv.z]);
        let _ = writeln!(s, " {} 7 1", r.digital_out);
    }
    std::fs::write(path, s).at(path)
}

/// Writes the ROS 2 recording of the same samples; `log_time` is the host receive time.
pub fn write_mcap(
    path: &Path,
    samples: &[RobotSample],
    topics: &McapTopicNames,
    seed: u64,
) -> Result<()> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let msgs: Vec<RobotMsg> = samples
        .iter()
        .map(|r| RobotMsg {
            stamp_ns: r.t_dev_ns,
            log_time_ns: (r.t_ref_ns + rng.random_range(300_000..1_500_000)) as u64,
            position_rad: r.q,
            velocity_rad_s: r.qd,
            effort_nm: r.tau,
            base_from_tcp: r.base_from_tcp,
        })
        .collect();
    write_robot_mcap(path, topics, &msgs)
}
