//! Writes the optical tracker log in the NDI Track CSV export layout, with the tracker's
//! own clock, noise, marker states and occlusion bursts.

use std::fmt::Write as _;
use std::path::Path;

use nalgebra::{Point3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use super::scenario::{Scenario, ToolRole};
use crate::error::{IoContext, Result};
use crate::geom::Pose;
use crate::time::{ClockModel, NS_PER_S};

/// The sentinel NDI writes into pose fields it has no value for.
pub const NDI_SENTINEL: &str = "-3.697314E28";

/// One tracked tool as the tracker knows it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ToolSpec {
    /// Role in the surgery.
    pub role: ToolRole,
    /// Name in the `Port` cell.
    pub name: String,
    /// Port handle, e.g. 1 for `Port 0x01`.
    pub port: u8,
    /// Serial number.
    pub serial: String,
    /// Marker sphere centres in the tool frame, mm.
    pub markers_mm: Vec<[f64; 3]>,
}

/// The three tools of a case.
pub fn standard_tools() -> Vec<ToolSpec> {
    let t = |role, name: &str, port, serial: &str, markers: [[f64; 3]; 4]| ToolSpec {
        role,
        name: name.into(),
        port,
        serial: serial.into(),
        markers_mm: markers.to_vec(),
    };
    vec![
        t(
            ToolRole::EndEffector,
            "SawArray-8700449",
            1,
            "3A1C2F77",
            [
                [0.0, 0.0, 0.0],
                [0.0, 50.0, 0.0],
                [-25.0, 100.0, 0.0],
                [40.0, 65.0, 0.0],
            ],
        ),
        t(
            ToolRole::Femur,
            "FemurArray-8700339",
            2,
            "3A1C2F91",
            [
                [0.0, 0.0, 0.0],
                [0.0, 28.59, 41.02],
                [0.0, 0.0, 88.0],
                [0.0, -44.32, 40.45],
            ],
        ),
        t(
            ToolRole::Tibia,
            "TibiaArray-8700340",
            3,
            "3A1C2FA4",
            [
                [0.0, 0.0, 0.0],
                [0.0, 0.0, 50.0],
                [0.0, 25.0, 100.0],
                [0.0, -25.0, 135.0],
            ],
        ),
    ]
}

/// Why a tool has no pose for a run of frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum LossState {
    /// No marker seen.
    Missing,
    /// Some markers seen, not enough for a pose.
    #[serde(rename = "Too Few Markers")]
    TooFewMarkers,
}

impl LossState {
    fn text(self) -> &'static str {
        match self {
            LossState::Missing => "Missing",
            LossState::TooFewMarkers => "Too Few Markers",
        }
    }
}

/// A run of frames in which a tool had no pose (ground truth).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Dropout {
    /// Tool role.
    pub role: ToolRole,
    /// Tool name.
    pub tool: String,
    /// First frame number without a pose.
    pub first_frame: u64,
    /// Last frame number without a pose (inclusive).
    pub last_frame: u64,
    /// State written for those frames.
    pub state: LossState,
}

/// Tracker clock and sampling truth.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrackerTruth {
    /// Device clock (`Time [sec]`) → reference.
    pub clock: ClockModel,
    /// A pose stamped `t` was measured at reference time `clock(t) − latency_ns`.
    pub latency_ns: i64,
    /// Nominal frame period in device time.
    pub frame_period_ns: f64,
    /// Frame number at `clock.device_epoch_ns`.
    pub epoch_frame: u64,
    /// First and last frame written.
    pub frames: [u64; 2],
}

impl TrackerTruth {
    /// Device time of frame `f` (`Time [sec]` is locked to the frame counter).
    pub fn device_ns(&self, f: u64) -> i64 {
        self.clock.device_epoch_ns
            + ((f as f64 - self.epoch_frame as f64) * self.frame_period_ns).round() as i64
    }

    /// Reference time at which frame `f`'s poses were physically measured.
    pub fn measured_ref_ns(&self, f: u64) -> i64 {
        self.clock.to_reference(self.device_ns(f)) - self.latency_ns
    }
}

/// Tracking noise, 1 σ.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrackingNoise {
    /// Per-axis translation noise, mm.
    pub translation_mm: f64,
    /// Per-axis rotation noise, deg.
    pub rotation_deg: f64,
    /// Per-axis marker position noise, mm.
    pub marker_mm: f64,
}

/// Draws occlusion bursts for every tool: Poisson arrivals at `per_min`, 0.12–0.9 s long,
/// plus one forced burst of the end-effector in the middle of the third cut.
pub fn draw_dropouts(
    tools: &[ToolSpec],
    truth: &TrackerTruth,
    forced_ee_ref_ns: Option<i64>,
    per_min: f64,
    rng: &mut ChaCha8Rng,
) -> Vec<Dropout> {
    let [f0, f1] = truth.frames;
    let fps = NS_PER_S as f64 / truth.frame_period_ns;
    let mut out = Vec::new();
    for tool in tools {
        let mut f = f0 as f64 + fps * 2.0;
        loop {
            let gap_s: f64 = -(1.0 - rng.random_range(0.0..1.0f64)).ln() * 60.0 / per_min;
            f += gap_s * fps;
            let len = (rng.random_range(0.12..0.9) * fps).round().max(2.0);
            if f + len >= f1 as f64 - fps {
                break;
            }
            let state = if rng.random_range(0.0..1.0) < 0.65 {
                LossState::Missing
            } else {
                LossState::TooFewMarkers
            };
            out.push(Dropout {
                role: tool.role,
                tool: tool.name.clone(),
                first_frame: f as u64,
                last_frame: (f + len) as u64 - 1,
                state,
            });
            f += len + fps * 0.5;
        }
        if let (ToolRole::EndEffector, Some(t_ref)) = (tool.role, forced_ee_ref_ns) {
            // Frame measured nearest t_ref.
            let dev = truth.clock.to_device(t_ref + truth.latency_ns);
            let fc = truth.epoch_frame as f64
                + (dev - truth.clock.device_epoch_ns) as f64 / truth.frame_period_ns;
            let first = (fc - 0.2 * fps).round() as u64;
            let last = (fc + 0.2 * fps).round() as u64;
            out.retain(|d| {
                d.role != tool.role || d.last_frame + 2 < first || d.first_frame > last + 2
            });
            out.push(Dropout {
                role: tool.role,
                tool: tool.name.clone(),
                first_frame: first,
                last_frame: last,
                state: LossState::Missing,
            });
        }
    }
    out.sort_by_key(|d| (d.role as u8, d.first_frame));
    out
}

/// Replaces `role`'s dropouts that touch the frames measured between reference times
/// `from_ref_ns` and `to_ref_ns` by one `Missing` dropout over exactly those frames, and
/// returns it (`dropouts` stays sorted).
pub fn force_dropout(
    tools: &[ToolSpec],
    truth: &TrackerTruth,
    dropouts: &mut Vec<Dropout>,
    role: ToolRole,
    from_ref_ns: i64,
    to_ref_ns: i64,
) -> Dropout {
    let frame_at = |t_ref: i64| {
        let dev = truth.clock.to_device(t_ref + truth.latency_ns);
        truth.epoch_frame as f64
            + (dev - truth.clock.device_epoch_ns) as f64 / truth.frame_period_ns
    };
    let first = frame_at(from_ref_ns).ceil() as u64;
    let last = (frame_at(to_ref_ns).floor() as u64).clamp(first, truth.frames[1] - 1);
    dropouts.retain(|d| d.role != role || d.last_frame + 2 < first || d.first_frame > last + 2);
    let d = Dropout {
        role,
        tool: tools
            .iter()
            .find(|t| t.role == role)
            .map(|t| t.name.clone())
            .unwrap_or_default(),
        first_frame: first,
        last_frame: last,
        state: LossState::Missing,
    };
    dropouts.push(d.clone());
    dropouts.sort_by_key(|d| (d.role as u8, d.first_frame));
    d
}

fn fmt_time(ns: i64) -> String {
    format!("{}.{:09}", ns.div_euclid(NS_PER_S), ns.rem_euclid(NS_PER_S))
}

/// Writes the NDI Track CSV (CRLF line ends, as the Windows application writes them) and
/// returns the noise-free truth rows `frame,t_measured_ref_ns,tool,q0,qx,qy,qz,tx,ty,tz`.
#[allow(clippy::too_many_arguments)]
pub fn write_ndi_csv(
    path: &Path,
    scenario: &Scenario,
    reference_start_ns: i64,
    tools: &[ToolSpec],
    truth: &TrackerTruth,
    dropouts: &[Dropout],
    noise: Option<TrackingNoise>,
    seed: u64,
) -> Result<String> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let unit = Normal::new(0.0, 1.0).expect("unit normal");
    let mut out = String::with_capacity(
        ((truth.frames[1] - truth.frames[0]) as usize + 1) * 260 * tools.len(),
    );
    let mut truth_csv =
        String::from("frame,t_measured_ref_ns,tool,q0,qx,qy,qz,tx_mm,ty_mm,tz_mm\n");
    out.push_str("Tools");
    for t in tools {
        let _ = write!(out, ",Port 0x{:02X}: {}  s/n:{}", t.port, t.name, t.serial);
        out.push_str(",Frame,Time [sec],Face,State,Q0,Qx,Qy,Qz,Tx,Ty,Tz,Error,Markers");
        for _ in &t.markers_mm {
            out.push_str(",State,Tx,Ty,Tz");
        }
    }
    out.push_str("\r\n");
    for f in truth.frames[0]..=truth.frames[1] {
        let t_dev = truth.device_ns(f);
        let t_meas = truth.measured_ref_ns(f);
        let t_rel = t_meas - reference_start_ns;
        let _ = write!(out, "{}", tools.len());
        for tool in tools {
            let _ = write!(
                out,
                ",Port 0x{:02X}: {}  s/n:{},{},{},1",
                tool.port,
                tool.name,
                tool.serial,
                f,
                fmt_time(t_dev)
            );
            let pose = scenario.tracker_from_tool(tool.role, t_rel);
            let q = canonical(pose.rotation);
            let tv = pose.translation.vector;
            let _ = writeln!(
                truth_csv,
                "{f},{t_meas},{},{:.8},{:.8},{:.8},{:.8},{:.5},{:.5},{:.5}",
                tool.name, q.w, q.i, q.j, q.k, tv.x, tv.y, tv.z
            );
            let lost = dropouts
                .iter()
                .find(|d| d.role == tool.role && (d.first_frame..=d.last_frame).contains(&f));
            let (measured, marker_noise) = match noise {
                Some(n) => {
                    let mut g = || unit.sample(&mut rng);
                    let dt = Vector3::new(g(), g(), g()) * n.translation_mm;
                    let dr = Vector3::new(g(), g(), g()) * n.rotation_deg.to_radians();
                    let m = Pose::from_parts(
                        (tv + dt).into(),
                        UnitQuaternion::from_scaled_axis(dr) * pose.rotation,
                    );
                    (m, n.marker_mm)
                }
                None => (pose, 0.0),
            };
            match lost {
                Some(d) => {
                    let _ = write!(out, ",{}", d.state.text());
                    for _ in 0..8 {
                        let _ = write!(out, ",{NDI_SENTINEL}");
                    }
                    let _ = write!(out, ",{}", tool.markers_mm.len());
                    for (mi, m) in tool.markers_mm.iter().enumerate() {
                        // With too few markers, the first two are still seen.
                        if d.state == LossState::TooFewMarkers && mi < 2 {
                            let p = measured * Point3::from(Vector3::from(*m));
                            let _ = write!(out, ",OK,{:.2},{:.2},{:.2}", p.x, p.y, p.z);
                        } else {
                            let _ = write!(
                                out,
                                ",Missing,{NDI_SENTINEL},{NDI_SENTINEL},{NDI_SENTINEL}"
                            );
                        }
                    }
                }
                None => {
                    let q = canonical(measured.rotation);
                    let t = measured.translation.vector;
                    let mut sq = 0.0;
                    let mut markers = String::new();
                    for m in &tool.markers_mm {
                        let p = measured * Point3::from(Vector3::from(*m));
                        let e = if marker_noise > 0.0 {
                            Vector3::new(
                                unit.sample(&mut rng),
                                unit.sample(&mut rng),
                                unit.sample(&mut rng),
                            ) * marker_noise
                        } else {
                            Vector3::zeros()
                        };
                        sq += e.norm_squared();
                        let state = if tool.role == ToolRole::Femur && f % 97 < 3 {
                            "Off Angle"
                        } else {
                            "OK"
                        };
                        let _ = write!(
                            markers,
                            ",{state},{:.2},{:.2},{:.2}",
                            p.x + e.x,
                            p.y + e.y,
                            p.z + e.z
                        );
                    }
                    let rms = (sq / tool.markers_mm.len() as f64).sqrt();
                    let _ = write!(
                        out,
                        ",OK,{:.6},{:.6},{:.6},{:.6},{:.3},{:.3},{:.3},{:.4},{}{}",
                        q.w,
                        q.i,
                        q.j,
                        q.k,
                        t.x,
                        t.y,
                        t.z,
                        rms,
                        tool.markers_mm.len(),
                        markers
                    );
                }
            }
        }
        out.push_str("\r\n");
    }
    std::fs::write(path, out).at(path)?;
    Ok(truth_csv)
}

/// NDI reports quaternions with a non-negative scalar part.
fn canonical(q: UnitQuaternion<f64>) -> nalgebra::Quaternion<f64> {
    let q = *q.quaternion();
    if q.w < 0.0 { -q } else { q }
}
