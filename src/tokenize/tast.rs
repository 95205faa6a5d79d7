//! TAST — time-aligned surgical tokens: one block per grid step of the [`Timeline`].
//!
//! Layout (`docs/tokens.md` §TAST), every group present in every block so positions in the
//! text are stable; an invalid input is `<NA>`, never a stale value:
//!
//! ```text
//! <TAST>
//!   <FEMUR> WS×3 U×6      blade origin and rotation (6D) in the femur's CT frame
//!   <TIBIA> WS×3 U×6      the same in the tibia's CT frame
//!   <JOINT> WS×3 U×6      tibia CT frame in the femur CT frame (knee-centre displacement, 6D)
//!   <BLADE> PLANE DIST TILT TILT   blade against the phase's planned plane (PLANE <FAR>
//!                                  beyond ±25.6 mm or ±12.8°)
//!   <ROBOT> Q×j QD×j TAU×j         joint state (a missing group is one <NA>)
//!   <RGBD> RNG RNG                 depth summary of the latest frame (causal, within a
//!                                  maximum age): median, 10th percentile
//!   <PREV> action                  the last action issued before this step
//! </TAST>
//! ```
//!
//! Positions are CT LPS mm relative to the knee centre; the 6D rotation is the first two
//! columns of the rotation matrix (continuous, unlike quaternions or Euler angles).

use std::path::Path;

use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;
use serde::Serialize;

use crate::align::query::latest_at;
use crate::align::timeline::Timeline;
use crate::error::{Error, Result};
use crate::geom::Pose;
use crate::ingest::case::{Bone, Plan, PlannedPlane, Registration};
use crate::ingest::rgbd::DepthBuffers;
use crate::ingest::stream::RgbdIndex;

use super::agt::Action;
use super::registry::{Quantizer, quantizer};
use super::text::{KneeAnchor, OutOfRangeCounts, TokenWriter};

/// Depth summary of one RGB-D frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct DepthSummary {
    /// Median of the valid depth pixels, mm.
    pub median_mm: f64,
    /// 10th percentile of the valid depth pixels, mm (the nearest surfaces: hands, saw).
    pub p10_mm: f64,
    /// Fraction of pixels with a depth return.
    pub valid_fraction: f64,
}

/// Decodes every depth image of `index` once (in parallel) and summarizes it from a histogram
/// of the stored values (exact order statistics in O(pixels)); a frame whose depth is
/// unreadable is an error naming the file and frame.
pub fn depth_summaries(index: &RgbdIndex, depth_scale_m: f64) -> Result<Vec<DepthSummary>> {
    if !(depth_scale_m.is_finite() && depth_scale_m > 0.0) {
        return Err(Error::invalid(
            &index.source,
            format!("depth scale {depth_scale_m} m per unit must be positive"),
        ));
    }
    let mm_per_unit = depth_scale_m * 1000.0;
    index
        .frames
        .par_iter()
        .map_init(
            || -> (DepthBuffers, Box<[u32; 1 << 16]>) {
                // An array indexed by a u16: the compiler drops the bounds checks.
                (DepthBuffers::default(), Box::new([0u32; 1 << 16]))
            },
            |(buffers, hist), f| {
                let be = buffers.decode_be(f)?;
                let pixels = be.len() / 2;
                // Counts straight from the big-endian pairs; only bins up to the largest
                // value are scanned and cleared afterwards (the histogram stays zeroed).
                let mut max = 0u16;
                for c in be.chunks_exact(2) {
                    let v = u16::from_be_bytes([c[0], c[1]]);
                    hist[usize::from(v)] += 1;
                    max = max.max(v);
                }
                let used = &mut hist[..=usize::from(max)];
                let valid = pixels - used[0] as usize;
                let valid_fraction = if pixels == 0 {
                    0.0
                } else {
                    valid as f64 / pixels as f64
                };
                // The values of ranks `lo` ≤ `hi` (0-based) among the valid pixels, in one scan.
                let ranks = |lo: usize, hi: usize| -> (f64, f64) {
                    let (mut seen, mut at_lo) = (0usize, f64::NAN);
                    for (v, &c) in used.iter().enumerate().skip(1) {
                        seen += c as usize;
                        if at_lo.is_nan() && seen > lo {
                            at_lo = v as f64 * mm_per_unit;
                        }
                        if seen > hi {
                            return (at_lo, v as f64 * mm_per_unit);
                        }
                    }
                    (at_lo, f64::NAN)
                };
                let summary = if valid == 0 {
                    DepthSummary {
                        median_mm: f64::NAN,
                        p10_mm: f64::NAN,
                        valid_fraction,
                    }
                } else {
                    let (p10_mm, median_mm) = ranks(valid / 10, valid / 2);
                    DepthSummary {
                        median_mm,
                        p10_mm,
                        valid_fraction,
                    }
                };
                used.fill(0);
                Ok(summary)
            },
        )
        .collect()
}

/// The fixed transforms TAST needs, validated once.
#[derive(Debug, Clone)]
pub struct TastFrames {
    /// Knee centre anchor.
    pub anchor: KneeAnchor,
    femur_marker_from_ct: Pose,
    tibia_marker_from_ct: Pose,
    ee_from_blade: Pose,
}

impl TastFrames {
    /// From the registration (read from `registration_path`, named in errors).
    pub fn new(
        registration: &Registration,
        registration_path: &Path,
        anchor: KneeAnchor,
    ) -> Result<TastFrames> {
        let rigid = |t: &crate::ingest::case::RegisteredTransform, name: &str| {
            t.matrix
                .to_pose(1e-6)
                .map_err(|why| Error::invalid(registration_path, format!("{name}: {why}")))
        };
        Ok(TastFrames {
            anchor,
            femur_marker_from_ct: rigid(
                &registration.femur_marker_from_ct,
                "femur_marker_from_ct",
            )?,
            tibia_marker_from_ct: rigid(
                &registration.tibia_marker_from_ct,
                "tibia_marker_from_ct",
            )?,
            ee_from_blade: rigid(&registration.blade_from_ee_marker, "blade_from_ee_marker")?
                .inverse(),
        })
    }

    /// `tracker_from_ct` of `bone` at step `k`.
    fn tracker_from_ct(&self, t: &Timeline, bone: Bone, k: usize) -> Option<Pose> {
        Some(match bone {
            Bone::Femur => t.femur.pose(k)? * self.femur_marker_from_ct,
            Bone::Tibia => t.tibia.pose(k)? * self.tibia_marker_from_ct,
        })
    }

    /// `bone`'s CT frame from the tracker frame at step `k` (`None` when it is untracked).
    pub fn ct_from_tracker(&self, t: &Timeline, bone: Bone, k: usize) -> Option<Pose> {
        Some(self.tracker_from_ct(t, bone, k)?.inverse())
    }

    /// The blade in `bone`'s CT frame at step `k` (`None` when either is untracked).
    pub fn ct_from_blade(&self, t: &Timeline, bone: Bone, k: usize) -> Option<Pose> {
        self.ct_from_blade_at(t, bone, k, k)
    }

    /// The blade in `bone`'s CT frame from the bone's pose at step `k_bone` and the end
    /// effector's at step `k_ee`.
    pub fn ct_from_blade_at(
        &self,
        t: &Timeline,
        bone: Bone,
        k_bone: usize,
        k_ee: usize,
    ) -> Option<Pose> {
        Some(
            self.tracker_from_ct(t, bone, k_bone)?.inverse()
                * t.end_effector.pose(k_ee)?
                * self.ee_from_blade,
        )
    }

    /// The tibia's CT frame in the femur's CT frame at step `k`.
    pub fn femur_ct_from_tibia_ct(&self, t: &Timeline, k: usize) -> Option<Pose> {
        Some(
            self.tracker_from_ct(t, Bone::Femur, k)?.inverse()
                * self.tracker_from_ct(t, Bone::Tibia, k)?,
        )
    }
}

/// The blade against a plane: signed distance and the two tilts of its normal.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct BladeTilt {
    /// Signed distance of the blade origin from the plane, mm (positive on the resected side).
    pub distance_mm: f64,
    /// Tilt about the plane's cut direction `u`, degrees: `atan2(−z·v, z·n)`.
    pub tilt_u_deg: f64,
    /// Tilt about `v = n × u`, degrees: `atan2(z·u, z·n)`.
    pub tilt_v_deg: f64,
}

/// The blade (`ct_from_blade`) against `plane`; the blade normal `z` is flipped to the
/// plane's side first (a saw blade has no front face).
pub fn blade_tilt(ct_from_blade: &Pose, plane: &PlannedPlane) -> BladeTilt {
    let n = Vector3::from(plane.normal).normalize();
    let c = Vector3::from(plane.cut_direction);
    let u = (c - n * n.dot(&c)).normalize();
    let v = n.cross(&u);
    let mut z = ct_from_blade.rotation * Vector3::z();
    if z.dot(&n) < 0.0 {
        z = -z;
    }
    let o = ct_from_blade.translation.vector;
    BladeTilt {
        distance_mm: n.dot(&o) - plane.offset_mm,
        tilt_u_deg: (-z.dot(&v)).atan2(z.dot(&n)).to_degrees(),
        tilt_v_deg: z.dot(&u).atan2(z.dot(&n)).to_degrees(),
    }
}

/// The 6D rotation representation: the first two columns of `r`, column-major.
pub fn rotation_6d(r: &Matrix3<f64>) -> [f64; 6] {
    [
        r[(0, 0)],
        r[(1, 0)],
        r[(2, 0)],
        r[(0, 1)],
        r[(1, 1)],
        r[(2, 1)],
    ]
}

/// How TAST blocks are tokenized.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct TastOptions {
    /// Largest age of the latest RGB-D frame still referenced, ns (else `<RGBD><NA>`);
    /// `None`: 1.5 camera periods of the case (`clock.camera_period_ms`).
    pub max_rgbd_age_ns: Option<i64>,
}

/// The TAST blocks of a timeline.
#[derive(Debug, Clone, Default, Serialize)]
pub struct TastBlocks {
    /// One text per grid step.
    pub text: Vec<String>,
    /// Tokens per step.
    pub tokens: Vec<u32>,
    /// RGB-D frame (index into the case's frame index) each step's `<RGBD>` group refers to.
    pub rgbd_frame: Vec<Option<u32>>,
    /// Values written as `<OOR>`.
    pub out_of_range: OutOfRangeCounts,
    /// Groups written as `<NA>`, by group keyword.
    pub missing: std::collections::BTreeMap<&'static str, u64>,
    /// Steps whose blade was beyond the plane-relative ranges (`<FAR>`).
    pub blade_far: u64,
}

struct Fields {
    ws: &'static Quantizer,
    unit: &'static Quantizer,
    dist: &'static Quantizer,
    tilt: &'static Quantizer,
    q: &'static Quantizer,
    qd: &'static Quantizer,
    tau: &'static Quantizer,
    rng: &'static Quantizer,
}

fn fields() -> Fields {
    let f = |n| quantizer(n).expect("registry field");
    Fields {
        ws: f("workspace_mm"),
        unit: f("unit_component"),
        dist: f("plane_distance_mm"),
        tilt: f("tilt_deg"),
        q: f("joint_rad"),
        qd: f("joint_velocity_rad_s"),
        tau: f("joint_torque_nm"),
        rng: f("camera_range_mm"),
    }
}

fn pose_group(w: &mut TokenWriter, f: &Fields, pos_rel: [f64; 3], rot: &Matrix3<f64>) {
    w.values(f.ws, &pos_rel);
    w.values(f.unit, &rotation_6d(rot));
}

/// Tokenizes every step of `timeline`. `actions` are the issued actions with their steps (in
/// step order); `rgbd_t_ns` the reference times of the RGB-D frames and `depth` their depth
/// summaries (both empty without a camera).
pub fn tast_blocks(
    timeline: &Timeline,
    frames: &TastFrames,
    plan: &Plan,
    actions: &[(usize, Action)],
    rgbd_t_ns: &[i64],
    depth: &[DepthSummary],
    max_rgbd_age_ns: i64,
) -> TastBlocks {
    let f = fields();
    let j = timeline.joints;
    let c = frames.anchor.knee_centre_mm;
    let knee = Vector3::from(c);
    let per_step: Vec<(String, u32, OutOfRangeCounts, u8, bool, Option<u32>)> =
        (0..timeline.grid.len)
            .into_par_iter()
            .map(|k| {
                let mut w = TokenWriter::with_capacity(48 + 3 * j);
                let mut missing = 0u8;
                let mut far = false;
                w.keyword("<TAST>");
                for (bit, (kw, bone)) in [("<FEMUR>", Bone::Femur), ("<TIBIA>", Bone::Tibia)]
                    .into_iter()
                    .enumerate()
                {
                    w.keyword(kw);
                    match frames.ct_from_blade(timeline, bone, k) {
                        Some(p) => pose_group(
                            &mut w,
                            &f,
                            frames.anchor.relative(p.translation.vector.into()),
                            p.rotation.to_rotation_matrix().matrix(),
                        ),
                        None => {
                            w.keyword("<NA>");
                            missing |= 1 << bit;
                        }
                    }
                }
                w.keyword("<JOINT>");
                match frames.femur_ct_from_tibia_ct(timeline, k) {
                    Some(p) => {
                        let moved = p * nalgebra::Point3::from(knee);
                        pose_group(
                            &mut w,
                            &f,
                            (moved.coords - knee).into(),
                            p.rotation.to_rotation_matrix().matrix(),
                        )
                    }
                    None => {
                        w.keyword("<NA>");
                        missing |= 1 << 2;
                    }
                }
                w.keyword("<BLADE>");
                let blade = timeline.phase_plane[k].and_then(|id| {
                    let plane = plan.planes.iter().find(|p| p.id == id)?;
                    let ct_from_blade = frames.ct_from_blade(timeline, plane.bone, k)?;
                    Some((id, blade_tilt(&ct_from_blade, plane)))
                });
                match blade {
                    Some((id, b)) => {
                        w.keyword(&format!("<PLANE_{id}>"));
                        let near = f.dist.quantize(b.distance_mm).is_ok()
                            && f.tilt.quantize(b.tilt_u_deg).is_ok()
                            && f.tilt.quantize(b.tilt_v_deg).is_ok();
                        if near {
                            w.value(f.dist, b.distance_mm);
                            w.value(f.tilt, b.tilt_u_deg);
                            w.value(f.tilt, b.tilt_v_deg);
                        } else {
                            w.keyword("<FAR>");
                            far = true;
                        }
                    }
                    None => {
                        w.keyword("<NA>");
                        missing |= 1 << 3;
                    }
                }
                w.keyword("<ROBOT>");
                if timeline.robot_valid[k] {
                    w.values(f.q, &timeline.q_rad[k * j..(k + 1) * j]);
                    for (q, col) in [(f.qd, &timeline.qd_rad_s), (f.tau, &timeline.tau_nm)] {
                        let row = col.get(k * j..(k + 1) * j);
                        match row.filter(|r| r.iter().all(|v| v.is_finite())) {
                            Some(r) => w.values(q, r),
                            None => w.keyword("<NA>"),
                        }
                    }
                } else {
                    w.keyword("<NA>");
                    missing |= 1 << 4;
                }
                w.keyword("<RGBD>");
                let at = timeline.grid.t(k);
                let frame = latest_at(rgbd_t_ns, at)
                    .filter(|&i| at - rgbd_t_ns[i] <= max_rgbd_age_ns)
                    .filter(|&i| depth.get(i).is_some_and(|d| d.median_mm.is_finite()));
                let summary = frame.map(|i| depth[i]);
                match summary {
                    Some(d) => {
                        w.value(f.rng, d.median_mm);
                        w.value(f.rng, d.p10_mm);
                    }
                    None => {
                        w.keyword("<NA>");
                        missing |= 1 << 5;
                    }
                }
                w.keyword("<PREV>");
                let prev = actions.partition_point(|(s, _)| *s < k);
                match prev.checked_sub(1).map(|i| &actions[i].1) {
                    Some(a) => a.write(&mut w),
                    None => w.keyword("<NA>"),
                }
                w.keyword("</TAST>");
                (
                    w.text,
                    w.tokens as u32,
                    w.out_of_range,
                    missing,
                    far,
                    frame.map(|i| i as u32),
                )
            })
            .collect();
    let mut out = TastBlocks::default();
    const GROUPS: [&str; 6] = ["FEMUR", "TIBIA", "JOINT", "BLADE", "ROBOT", "RGBD"];
    for (text, n, oor, missing, far, frame) in per_step {
        out.rgbd_frame.push(frame);
        out.blade_far += far as u64;
        out.text.push(text);
        out.tokens.push(n);
        out.out_of_range.merge(&oor);
        for (bit, g) in GROUPS.iter().enumerate() {
            if missing & (1 << bit) != 0 {
                *out.missing.entry(g).or_default() += 1;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    #[test]
    fn depth_summaries_are_exact_order_statistics_of_the_valid_pixels() {
        use crate::ingest::stream::{RgbdFrame, RgbdIndex};
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("d.png");
        // 40 × 25 pixels: values 0 (no return) on every 7th, else a scrambled ramp.
        let values: Vec<u16> = (0..1000u32)
            .map(|i| {
                if i % 7 == 0 {
                    0
                } else {
                    ((i * 379) % 1000 + 300) as u16
                }
            })
            .collect();
        let mut bytes = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut bytes, 40, 25);
            enc.set_color(png::ColorType::Grayscale);
            enc.set_depth(png::BitDepth::Sixteen);
            let mut w = enc.write_header().unwrap();
            let be: Vec<u8> = values.iter().flat_map(|v| v.to_be_bytes()).collect();
            w.write_image_data(&be).unwrap();
        }
        std::fs::write(&path, &bytes).unwrap();
        let frame = RgbdFrame {
            counter: 1,
            t_dev_ns: 0,
            arrival_ns: 0,
            color: path.clone(),
            depth: path.clone(),
        };
        let index = RgbdIndex {
            source: dir.path().join("frames.csv"),
            frames: vec![frame],
            dropped: Vec::new(),
            width: 40,
            height: 25,
            depth_scale_m: 0.001,
        };
        let s = depth_summaries(&index, 0.001).unwrap()[0];
        let mut valid: Vec<u16> = values.iter().copied().filter(|&v| v > 0).collect();
        valid.sort_unstable();
        assert_eq!(s.median_mm, f64::from(valid[valid.len() / 2]));
        assert_eq!(s.p10_mm, f64::from(valid[valid.len() / 10]));
        assert!((s.valid_fraction - valid.len() as f64 / 1000.0).abs() < 1e-12);
        assert!(depth_summaries(&index, 0.0).is_err());
    }

    #[test]
    fn tilts_are_signed_rotations_about_the_plane_axes() {
        let plane = PlannedPlane {
            id: "tibial".into(),
            bone: Bone::Tibia,
            normal: [0.0, 0.0, 1.0],
            offset_mm: 10.0,
            resection_mm: 9.0,
            cut_depth_mm: 40.0,
            entry_mm: [0.0, 0.0, 10.0],
            cut_direction: [1.0, 0.0, 0.0],
            window: None,
        };
        // u = x, v = n × u = y. Rotating the blade by +3° about u and flipping it keeps the tilt.
        for flip in [false, true] {
            let mut r = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 3f64.to_radians());
            if flip {
                r *= UnitQuaternion::from_axis_angle(&Vector3::y_axis(), std::f64::consts::PI);
            }
            let p = Pose::from_parts(Translation3::new(5.0, 1.0, 12.5), r);
            let b = blade_tilt(&p, &plane);
            assert!((b.distance_mm - 2.5).abs() < 1e-12);
            assert!((b.tilt_u_deg - 3.0).abs() < 1e-9, "{b:?}");
            assert!(b.tilt_v_deg.abs() < 1e-9, "{b:?}");
        }
        let r = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), (-2f64).to_radians());
        let b = blade_tilt(&Pose::from_parts(Translation3::identity(), r), &plane);
        assert!((b.tilt_v_deg + 2.0).abs() < 1e-9, "{b:?}");
        assert!(b.tilt_u_deg.abs() < 1e-9);
        let six = rotation_6d(&Matrix3::identity());
        assert_eq!(six, [1.0, 0.0, 0.0, 0.0, 1.0, 0.0]);
    }
}
