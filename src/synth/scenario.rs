//! The surgery as a function of time: where the bones, markers and saw blade are at every
//! instant of the reference clock. Everything the device writers sample comes from here,
//! so the streams agree with each other and with `ground_truth/` exactly.
//!
//! Frames: `room` (z up, table top at z = 0), `tracker` (NDI camera: measurement volume
//! along −z), `ct` (one per bone registration; the CT was taken in extension, surgery is
//! in flexion), `blade` (saw: x = travel, z = blade normal, origin at the tooth line
//! centre), marker frames of the three tools, `base` (robot), `camera` (RGB-D, x right,
//! y down, z forward).

use nalgebra::{Point3, Translation3, UnitQuaternion, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::anatomy::{Anatomy, flexion, pose_json};
use crate::geom::Pose;
use crate::ingest::case::{Bone, KneeSide, PlannedPlane};

/// What the saw is doing during a segment.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Motion {
    /// Holding at the home pose.
    Idle,
    /// Moving to a stand-off pose next to a plane.
    Move,
    /// Bringing the blade onto the plane at the entry point.
    Align,
    /// Advancing in the plane to the cut depth.
    Cut,
    /// Backing out of the cut to the stand-off pose.
    Retract,
    /// Holding while the surgeon checks.
    Pause,
}

/// The frame a keyframe's pose is expressed in: the blade follows the bone it works on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Anchor {
    /// Fixed in the room.
    Room,
    /// The femur's CT frame.
    Femur,
    /// The tibia's CT frame.
    Tibia,
}

impl From<Bone> for Anchor {
    fn from(b: Bone) -> Self {
        match b {
            Bone::Femur => Anchor::Femur,
            Bone::Tibia => Anchor::Tibia,
        }
    }
}

/// A blade pose in an anchor frame (`anchor_from_blade`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Keyframe {
    /// Frame of `pose`.
    pub anchor: Anchor,
    /// `anchor_from_blade`, mm.
    #[serde(with = "pose_json")]
    pub pose: Pose,
}

/// One stretch of saw motion, interpolated from `from` to `to` with a minimum-jerk profile.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Segment {
    /// What the saw does.
    pub motion: Motion,
    /// Index into the plan's planes, when the segment works on one.
    pub plane: Option<usize>,
    /// Start, ns after the case start (reference clock).
    pub t0_ns: i64,
    /// End, ns after the case start.
    pub t1_ns: i64,
    /// Pose at `t0`.
    pub from: Keyframe,
    /// Pose at `t1`.
    pub to: Keyframe,
}

/// A smooth leg repositioning: the leg moves by `translation_mm` and `rotation_rad`
/// (rotation vector about the knee centre, room frame) over `[t0, t1]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Reposition {
    /// Start, ns after case start.
    pub t0_ns: i64,
    /// End, ns after case start.
    pub t1_ns: i64,
    /// Displacement, room mm.
    pub translation_mm: [f64; 3],
    /// Rotation vector, room, rad.
    pub rotation_rad: [f64; 3],
}

/// Small periodic leg motion (breathing, holding) plus repositionings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LegMotion {
    /// Knee centre in the room, mm: the pivot of leg rotations.
    pub pivot_room_mm: [f64; 3],
    /// Sway: per axis amplitude (mm), period (s) and phase (rad).
    pub sway_mm: [(f64, f64, f64); 3],
    /// Rotational sway: per axis amplitude (rad), period (s) and phase (rad).
    pub sway_rad: [(f64, f64, f64); 3],
    /// Extra tibial flexion wobble: amplitude (deg), period (s).
    pub flexion_wobble_deg: (f64, f64),
    /// Discrete repositionings.
    pub repositions: Vec<Reposition>,
}

/// Fixed geometry of the operating room.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct World {
    /// NDI camera pose.
    #[serde(with = "pose_json")]
    pub tracker_from_room: Pose,
    /// RGB-D camera pose.
    #[serde(with = "pose_json")]
    pub camera_from_room: Pose,
    /// Robot base pose.
    #[serde(with = "pose_json")]
    pub room_from_base: Pose,
    /// Femur CT frame in the room at rest.
    #[serde(with = "pose_json")]
    pub room_from_ct_femur: Pose,
    /// Tibia CT frame in the room at rest (the knee flexed).
    #[serde(with = "pose_json")]
    pub room_from_ct_tibia: Pose,
    /// Knee flexion during surgery, deg.
    pub flexion_deg: f64,
    /// A point on the knee's flexion axis, CT mm.
    pub flexion_centre_ct_mm: [f64; 3],
    /// The flexion axis (anatomical x), CT frame.
    pub flexion_axis_ct: [f64; 3],
    /// Saw calibration: blade from end-effector marker.
    #[serde(with = "pose_json")]
    pub blade_from_ee_marker: Pose,
    /// Femur marker pinned to the bone: femur marker from CT.
    #[serde(with = "pose_json")]
    pub femur_marker_from_ct: Pose,
    /// Tibia marker from CT.
    #[serde(with = "pose_json")]
    pub tibia_marker_from_ct: Pose,
    /// Robot flange → TCP (= blade) offset.
    #[serde(with = "pose_json")]
    pub flange_from_tcp: Pose,
}

/// Tracked tools.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ToolRole {
    /// Saw end-effector array.
    EndEffector,
    /// Femur array.
    Femur,
    /// Tibia array.
    Tibia,
}

impl ToolRole {
    /// All roles in port order.
    pub const ALL: [ToolRole; 3] = [ToolRole::EndEffector, ToolRole::Femur, ToolRole::Tibia];
}

/// Durations of one plane's work and the case around it, per profile.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pacing {
    /// Idle before the first move, s.
    pub idle_s: f64,
    /// Move to a stand-off pose, s.
    pub move_s: f64,
    /// Align onto the plane, s.
    pub align_s: f64,
    /// Saw feed while cutting, mm/s.
    pub feed_mm_s: f64,
    /// Retract, s.
    pub retract_s: f64,
    /// Pause after each plane, s.
    pub pause_s: f64,
}

/// The whole surgery.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Scenario {
    /// Room geometry.
    pub world: World,
    /// Leg motion.
    pub leg: LegMotion,
    /// Saw motion, contiguous and in time order.
    pub segments: Vec<Segment>,
    /// Case length, ns.
    pub duration_ns: i64,
}

fn minimum_jerk(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
}

fn lerp_pose(a: &Pose, b: &Pose, s: f64) -> Pose {
    let t = a.translation.vector.lerp(&b.translation.vector, s);
    let r = a.rotation.slerp(&b.rotation, s);
    Pose::from_parts(Translation3::from(t), r)
}

/// `anchor_from_blade` for a blade lying in `plane` at `point`, travelling along the cut.
/// `flipped` turns the blade over (z = −normal): the same cut, reached with less wrist
/// rotation from some poses.
pub fn blade_on_plane(plane: &PlannedPlane, point: Vector3<f64>, flipped: bool) -> Pose {
    let x = Vector3::from(plane.cut_direction).normalize();
    let sign = if flipped { -1.0 } else { 1.0 };
    let z = Vector3::from(plane.normal).normalize() * sign;
    let y = z.cross(&x);
    let r = nalgebra::Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_columns(&[x, y, z]));
    Pose::from_parts(
        Translation3::from(point),
        UnitQuaternion::from_rotation_matrix(&r),
    )
}

impl Scenario {
    /// Builds the room, the leg motion and the six-plane surgery for `plan`.
    pub fn build(
        anatomy: &Anatomy,
        plan: &[PlannedPlane],
        pacing: &Pacing,
        target_duration_s: Option<f64>,
        rng: &mut ChaCha8Rng,
    ) -> Scenario {
        let world = World::build(anatomy, rng);
        let mut segments = Vec::new();
        let ns = |s: f64| (s * 1e9).round() as i64;
        let mut t = 0i64;
        let mut pause_s = pacing.pause_s;
        if let Some(total) = target_duration_s {
            // Stretch the pauses so the case lasts `total` seconds.
            let busy: f64 = plan
                .iter()
                .map(|p| {
                    pacing.move_s
                        + 2.0 * pacing.align_s
                        + 2.0 * p.cut_depth_mm / pacing.feed_mm_s
                        + pacing.retract_s
                })
                .sum::<f64>()
                + pacing.idle_s
                + pacing.move_s;
            pause_s = ((total - busy) / plan.len() as f64).max(pacing.pause_s);
        }
        // Home: the first stand-off pulled 120 mm back toward the robot and 60 mm up.
        let first = &plan[0];
        let first_standoff = standoff(first, false);
        let room_from_first = world.room_from_anchor(first.bone.into()) * first_standoff;
        let to_base = world.room_from_base.translation.vector - room_from_first.translation.vector;
        let back =
            Vector3::new(to_base.x, to_base.y, 0.0).normalize() * 120.0 + Vector3::z() * 60.0;
        let home = Keyframe {
            anchor: Anchor::Room,
            pose: Pose::from_parts(Translation3::from(back), UnitQuaternion::identity())
                * room_from_first,
        };
        let mut push = |motion, plane, dur_s: f64, from: Keyframe, to: Keyframe, t: &mut i64| {
            let d = ns(dur_s);
            segments.push(Segment {
                motion,
                plane,
                t0_ns: *t,
                t1_ns: *t + d,
                from,
                to,
            });
            *t += d;
        };
        push(Motion::Idle, None, pacing.idle_s, home, home, &mut t);
        let mut at = home;
        for (i, p) in plan.iter().enumerate() {
            let anchor: Anchor = p.bone.into();
            let key = |pose| Keyframe { anchor, pose };
            let entry = Vector3::from(p.entry_mm);
            let dir = Vector3::from(p.cut_direction);
            // Turn the blade over when that is the smaller rotation from where it is now.
            let room_from = |k: &Keyframe| world.room_from_anchor(k.anchor) * k.pose;
            let now = room_from(&at).rotation;
            let turn = |flip| now.angle_to(&room_from(&key(standoff(p, flip))).rotation);
            let flip = turn(true) < turn(false);
            let stand = key(standoff(p, flip));
            let aligned = key(blade_on_plane(p, entry - dir * 5.0, flip));
            let deep = key(blade_on_plane(p, entry + dir * p.cut_depth_mm, flip));
            push(Motion::Move, Some(i), pacing.move_s, at, stand, &mut t);
            push(
                Motion::Align,
                Some(i),
                pacing.align_s,
                stand,
                aligned,
                &mut t,
            );
            let cut_s = (p.cut_depth_mm + 5.0) / pacing.feed_mm_s;
            push(Motion::Cut, Some(i), cut_s, aligned, deep, &mut t);
            push(
                Motion::Retract,
                Some(i),
                pacing.retract_s + cut_s * 0.3,
                deep,
                stand,
                &mut t,
            );
            let jitter = rng.random_range(0.8..1.2);
            push(
                Motion::Pause,
                Some(i),
                pause_s * jitter,
                stand,
                stand,
                &mut t,
            );
            at = stand;
        }
        // Park: back to home, turned over if that is the smaller rotation.
        let now = (world.room_from_anchor(at.anchor) * at.pose).rotation;
        let over = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
        let park = Keyframe {
            anchor: Anchor::Room,
            pose: home.pose * over,
        };
        let park = if now.angle_to(&park.pose.rotation) < now.angle_to(&home.pose.rotation) {
            park
        } else {
            home
        };
        push(Motion::Move, None, pacing.move_s, at, park, &mut t);
        push(Motion::Idle, None, pacing.idle_s, park, park, &mut t);
        let duration_ns = t;
        let leg = LegMotion::random(&world, &segments, rng);
        Scenario {
            world,
            leg,
            segments,
            duration_ns,
        }
    }

    /// The segment active at `t_ns` (clamped to the case).
    pub fn segment_at(&self, t_ns: i64) -> &Segment {
        let i = self.segments.partition_point(|s| s.t1_ns <= t_ns);
        &self.segments[i.min(self.segments.len() - 1)]
    }

    /// The leg's rigid motion at `t_ns` (room frame, about the knee centre).
    pub fn leg_motion(&self, t_ns: i64) -> Pose {
        let l = &self.leg;
        let ts = t_ns as f64 * 1e-9;
        let wave = |(a, period, phase): (f64, f64, f64)| {
            a * (std::f64::consts::TAU * ts / period + phase).sin()
        };
        let mut tr = Vector3::new(wave(l.sway_mm[0]), wave(l.sway_mm[1]), wave(l.sway_mm[2]));
        let mut rv = Vector3::new(
            wave(l.sway_rad[0]),
            wave(l.sway_rad[1]),
            wave(l.sway_rad[2]),
        );
        for r in &l.repositions {
            let s = minimum_jerk((t_ns - r.t0_ns) as f64 / (r.t1_ns - r.t0_ns) as f64);
            tr += Vector3::from(r.translation_mm) * s;
            rv += Vector3::from(r.rotation_rad) * s;
        }
        let pivot = Vector3::from(l.pivot_room_mm);
        let rot = UnitQuaternion::from_scaled_axis(rv);
        // x ↦ pivot + tr + R (x − pivot)
        Pose::from_parts(Translation3::from(pivot + tr - rot * pivot), rot)
    }

    /// `room_from_ct` of a bone at `t_ns`.
    pub fn room_from_ct(&self, bone: Bone, t_ns: i64) -> Pose {
        let m = self.leg_motion(t_ns);
        match bone {
            Bone::Femur => m * self.world.room_from_ct_femur,
            Bone::Tibia => {
                let (amp, period) = self.leg.flexion_wobble_deg;
                let wobble = amp * (std::f64::consts::TAU * t_ns as f64 * 1e-9 / period).sin();
                m * self.world.room_from_ct_tibia * self.world.tibia_wobble(wobble)
            }
        }
    }

    fn room_from_anchor_at(&self, a: Anchor, t_ns: i64) -> Pose {
        match a {
            Anchor::Room => Pose::identity(),
            Anchor::Femur => self.room_from_ct(Bone::Femur, t_ns),
            Anchor::Tibia => self.room_from_ct(Bone::Tibia, t_ns),
        }
    }

    /// The saw blade in the room at `t_ns`.
    pub fn room_from_blade(&self, t_ns: i64) -> Pose {
        let s = self.segment_at(t_ns);
        let a = self.room_from_anchor_at(s.from.anchor, t_ns) * s.from.pose;
        if s.from == s.to {
            return a;
        }
        let b = self.room_from_anchor_at(s.to.anchor, t_ns) * s.to.pose;
        let u = minimum_jerk((t_ns - s.t0_ns) as f64 / (s.t1_ns - s.t0_ns).max(1) as f64);
        lerp_pose(&a, &b, u)
    }

    /// A tool's marker pose in the tracker frame at `t_ns` (noise-free truth).
    pub fn tracker_from_tool(&self, role: ToolRole, t_ns: i64) -> Pose {
        let w = &self.world;
        let room_from_marker = match role {
            ToolRole::EndEffector => self.room_from_blade(t_ns) * w.blade_from_ee_marker,
            ToolRole::Femur => {
                self.room_from_ct(Bone::Femur, t_ns) * w.femur_marker_from_ct.inverse()
            }
            ToolRole::Tibia => {
                self.room_from_ct(Bone::Tibia, t_ns) * w.tibia_marker_from_ct.inverse()
            }
        };
        w.tracker_from_room * room_from_marker
    }

    /// The blade (= robot TCP) in the robot base frame at `t_ns`.
    pub fn base_from_blade(&self, t_ns: i64) -> Pose {
        self.world.room_from_base.inverse() * self.room_from_blade(t_ns)
    }
}

/// Stand-off pose for a plane: 30 mm before the entry and 20 mm off the plane on the
/// resected side, blade already parallel to the plane.
fn standoff(p: &PlannedPlane, flipped: bool) -> Pose {
    let entry = Vector3::from(p.entry_mm);
    let point = entry - Vector3::from(p.cut_direction) * 30.0 + Vector3::from(p.normal) * 20.0;
    blade_on_plane(p, point, flipped)
}

fn look_at(
    eye: Vector3<f64>,
    target: Vector3<f64>,
    up: Vector3<f64>,
    forward_is_minus_z: bool,
) -> Pose {
    // Returns room_from_frame for a frame at `eye` whose ±z looks at `target`.
    let f = (target - eye).normalize();
    let z = if forward_is_minus_z { -f } else { f };
    let x = up.cross(&z).normalize();
    let y = z.cross(&x);
    let r = nalgebra::Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_columns(&[x, y, z]));
    Pose::from_parts(
        Translation3::from(eye),
        UnitQuaternion::from_rotation_matrix(&r),
    )
}

impl World {
    fn build(anatomy: &Anatomy, rng: &mut ChaCha8Rng) -> World {
        let mut j = |a: f64| rng.random_range(-a..a);
        let knee = Vector3::new(j(20.0), j(20.0), 300.0 + j(15.0));
        // Knee flexed ~90°, patient supine, thigh toward −x (head end of the table).
        let flex = 90.0 + j(4.0);
        let thigh = 25.0 + j(3.0); // femoral mechanical axis elevation, deg
        let th = thigh.to_radians();
        let z_anat = Vector3::new(-th.cos(), 0.0, -th.sin()); // toward the hip
        let y_anat = Vector3::new(th.sin(), 0.0, -th.cos()); // posterior: down and distal
        let x_anat = y_anat.cross(&z_anat);
        let r = nalgebra::Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_columns(&[
            x_anat, y_anat, z_anat,
        ]));
        let room_from_anat = Pose::from_parts(
            Translation3::from(knee),
            UnitQuaternion::from_rotation_matrix(&r),
        );
        let anat_from_ct = anatomy.ct_from_anat.inverse();
        let room_from_ct_femur = room_from_anat * anat_from_ct;
        let room_from_ct_tibia =
            room_from_anat * flexion(anatomy.flexion_centre, flex) * anat_from_ct;
        // Medial/lateral in the room: anatomical +x is the patient's left.
        let left = x_anat;
        let lateral = match anatomy.side {
            KneeSide::Right => -left,
            KneeSide::Left => left,
        };
        // The robot stands on the lateral side, the NDI camera across the table, the RGB-D
        // camera on a boom above the knee.
        let base_pos =
            knee + lateral * (520.0 + j(30.0)) + Vector3::new(120.0 + j(30.0), 0.0, -250.0);
        let toward_knee = Vector3::new(knee.x - base_pos.x, knee.y - base_pos.y, 0.0).normalize();
        let bx = toward_knee;
        let bz = Vector3::z();
        let by = bz.cross(&bx);
        let rb = nalgebra::Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_columns(&[
            bx, by, bz,
        ]));
        let room_from_base = Pose::from_parts(
            Translation3::from(base_pos),
            UnitQuaternion::from_rotation_matrix(&rb),
        );
        let cam = knee + Vector3::new(-700.0 + j(80.0), 0.0, 1100.0 + j(80.0))
            - lateral * (1100.0 + j(100.0));
        let tracker_from_room = look_at(cam, knee, Vector3::z(), true).inverse();
        let rgbd_eye = knee + Vector3::new(80.0 + j(20.0), 0.0, 620.0 + j(30.0)) - lateral * 120.0;
        let camera_from_room = look_at(rgbd_eye, knee, Vector3::x(), false).inverse();
        // Markers: pinned to the anterior shafts, facing the NDI camera at rest.
        let marker_on = |room_from_ct: &Pose, anat_point: [f64; 3]| {
            let p_room = room_from_anat * Point3::from(Vector3::from(anat_point));
            let room_from_marker = look_at(p_room.coords, cam, Vector3::z(), true);
            // marker +z faces the camera
            let room_from_marker = Pose::from_parts(
                room_from_marker.translation,
                room_from_marker.rotation
                    * UnitQuaternion::from_euler_angles(0.0, std::f64::consts::PI, 0.0),
            );
            (room_from_ct.inverse() * room_from_marker).inverse()
        };
        let femur_marker_from_ct = marker_on(&room_from_ct_femur, [0.0, -45.0, 115.0]);
        let tibia_anat = flexion(anatomy.flexion_centre, flex) * Point3::new(0.0, -40.0, -110.0);
        let tibia_marker_from_ct = marker_on(&room_from_ct_tibia, tibia_anat.coords.into());
        let blade_from_ee_marker = Pose::from_parts(
            Translation3::new(-165.0, 12.0, 48.0),
            UnitQuaternion::from_euler_angles(0.35, -0.2, 0.9),
        )
        .inverse();
        // The saw blade sticks out 185 mm along the flange z axis; blade x = flange z,
        // blade z = flange x.
        let flange_from_tcp = Pose::from_parts(
            Translation3::new(0.0, 0.0, 185.0),
            UnitQuaternion::from_rotation_matrix(&nalgebra::Rotation3::from_matrix_unchecked(
                nalgebra::Matrix3::new(
                    0.0, 0.0, 1.0, //
                    0.0, -1.0, 0.0, //
                    1.0, 0.0, 0.0,
                ),
            )),
        );
        World {
            tracker_from_room,
            camera_from_room,
            room_from_base,
            room_from_ct_femur,
            room_from_ct_tibia,
            flexion_deg: flex,
            flexion_centre_ct_mm: (anatomy.ct_from_anat
                * Point3::from(Vector3::from(anatomy.flexion_centre)))
            .coords
            .into(),
            flexion_axis_ct: (anatomy.ct_from_anat.rotation * Vector3::x()).into(),
            blade_from_ee_marker,
            femur_marker_from_ct,
            tibia_marker_from_ct,
            flange_from_tcp,
        }
    }

    /// `room_from_anchor` at rest.
    pub fn room_from_anchor(&self, a: Anchor) -> Pose {
        match a {
            Anchor::Room => Pose::identity(),
            Anchor::Femur => self.room_from_ct_femur,
            Anchor::Tibia => self.room_from_ct_tibia,
        }
    }

    /// A small extra tibial flexion about the knee's medial–lateral axis (CT frame).
    fn tibia_wobble(&self, deg: f64) -> Pose {
        if deg == 0.0 {
            return Pose::identity();
        }
        let c = Vector3::from(self.flexion_centre_ct_mm);
        let axis = Vector3::from(self.flexion_axis_ct);
        let to = Pose::from_parts(Translation3::from(c), UnitQuaternion::identity());
        to * crate::geom::rotation_deg(axis, deg) * to.inverse()
    }

    /// The robot base relative to the tracker, as the robot's registration reports it.
    pub fn base_from_tracker(&self) -> Pose {
        self.room_from_base.inverse() * self.tracker_from_room.inverse()
    }
}

impl LegMotion {
    fn random(world: &World, segments: &[Segment], rng: &mut ChaCha8Rng) -> LegMotion {
        let pivot = world.room_from_ct_femur * Point3::origin();
        let mut sway = |amp: f64| {
            (
                rng.random_range(0.5 * amp..amp),
                rng.random_range(3.0..7.0),
                rng.random_range(0.0..std::f64::consts::TAU),
            )
        };
        let sway_mm = [sway(0.35), sway(0.35), sway(0.25)];
        let sway_rad = [sway(0.0025), sway(0.0025), sway(0.0015)];
        let flexion_wobble_deg = (rng.random_range(0.05..0.15), rng.random_range(5.0..9.0));
        // Reposition the leg during ~40 % of the pauses (never during a cut).
        let mut repositions = Vec::new();
        for s in segments.iter().filter(|s| s.motion == Motion::Pause) {
            if rng.random_range(0.0..1.0) < 0.4 {
                let span = s.t1_ns - s.t0_ns;
                let t0 = s.t0_ns + span / 5;
                let t1 = t0 + (span * 3 / 5).min(1_500_000_000);
                let mut v = |a: f64| rng.random_range(-a..a);
                repositions.push(Reposition {
                    t0_ns: t0,
                    t1_ns: t1,
                    translation_mm: [v(4.0), v(4.0), v(2.0)],
                    rotation_rad: [v(0.03), v(0.03), v(0.02)],
                });
            }
        }
        LegMotion {
            pivot_room_mm: pivot.coords.into(),
            sway_mm,
            sway_rad,
            flexion_wobble_deg,
            repositions,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn scenario() -> (Anatomy, Vec<PlannedPlane>, Scenario) {
        let anatomy =
            Anatomy::standard(KneeSide::Right, Pose::translation(-90.0, 10.0, -420.0), 1.0);
        let (plan, _) = anatomy.plan(9.0, 8.0, 3.0);
        let pacing = Pacing {
            idle_s: 1.0,
            move_s: 1.2,
            align_s: 0.8,
            feed_mm_s: 25.0,
            retract_s: 0.8,
            pause_s: 0.3,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let s = Scenario::build(&anatomy, &plan, &pacing, None, &mut rng);
        (anatomy, plan, s)
    }

    #[test]
    fn blade_is_in_plane_through_every_cut_and_motion_is_continuous() {
        let (_, plan, s) = scenario();
        for seg in s.segments.iter().filter(|g| g.motion == Motion::Cut) {
            let p = &plan[seg.plane.unwrap()];
            for k in 0..=20 {
                let t = seg.t0_ns + (seg.t1_ns - seg.t0_ns) * k / 20;
                let ct_from_blade = s.room_from_ct(p.bone, t).inverse() * s.room_from_blade(t);
                let o = ct_from_blade.translation.vector;
                let dist = Vector3::from(p.normal).dot(&o) - p.offset_mm;
                let z = ct_from_blade.rotation * Vector3::z();
                assert!(dist.abs() < 1e-9, "{} distance {dist}", p.id);
                assert!(z.dot(&Vector3::from(p.normal)).abs() > 1.0 - 1e-12);
            }
        }
        let mut prev = s.room_from_blade(0);
        for t in (0..s.duration_ns).step_by(1_000_000) {
            let p = s.room_from_blade(t);
            let step = (p.translation.vector - prev.translation.vector).norm();
            assert!(step < 1.0, "blade jumps {step} mm at {t}");
            let turn = p.rotation.angle_to(&prev.rotation);
            assert!(
                turn < 0.01,
                "blade turns {turn} rad at {t} in {:?}",
                s.segment_at(t)
            );
            prev = p;
        }
    }
}
