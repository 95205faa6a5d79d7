//! The synthetic case generator: writes a complete case folder, in the formats real
//! equipment writes, plus a `ground_truth/` folder that only tests read.
//!
//! Every random choice comes from ChaCha8 streams keyed by the seed and a label, so the
//! same seed and profile give byte-identical files on every machine and thread count.

pub mod anatomy;
pub mod console;
pub mod dicom_write;
pub mod imaging;
pub mod kinematics;
pub mod mcap_write;
/// The NIfTI-1 writer lives with the exporters; the generator uses it too.
pub use crate::export::nifti_write;
pub mod rgbd;
pub mod robot;
pub mod scenario;
pub mod tracking;

use std::path::{Path, PathBuf};

use nalgebra::{Point3, Translation3, UnitQuaternion};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use serde_json::json;

use self::anatomy::Anatomy;
use self::console::Event;
use self::rgbd::{CameraTruth, RgbdCalibration, Scene};
use self::robot::{DoSync, RobotTruth};
use self::scenario::{Motion, Pacing, Scenario};
use self::tracking::{TrackerTruth, TrackingNoise};
use crate::error::{Error, IoContext, Result};
use crate::geom::{Pose, RigidJson, VolumeGeometry};
use crate::ingest::case::{
    CASE_FORMAT_VERSION, CaseManifest, ClockHints, FileMap, KneeSide, McapTopics, Plan,
    RegisteredTransform, Registration, RobotInfo, ToolRoles,
};
use crate::time::{ClockModel, NS_PER_S};

/// Size presets of a synthetic case.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Profile {
    /// ~30 s, coarse CT, 125 Hz robot, thumbnail RGB-D: small enough to commit as a fixture.
    Tiny,
    /// ~2.5 min, knee-protocol CT (0.7 × 0.7 × 1 mm), 500 Hz robot: the demo case.
    Small,
    /// 20 min, CT 512×512×300, MR 256×256×120, ~1,100 RGB-D pairs at 640×480: benchmarks.
    Bench,
}

/// Everything a profile fixes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProfileParams {
    /// CT voxels (i, j, k).
    pub ct_dims: [usize; 3],
    /// CT spacing, mm.
    pub ct_spacing_mm: [f64; 3],
    /// MR voxels.
    pub mr_dims: [usize; 3],
    /// MR spacing, mm.
    pub mr_spacing_mm: [f64; 3],
    /// RGB-D image size.
    pub camera_size: [u32; 2],
    /// RGB-D capture period, ms.
    pub camera_period_ms: f64,
    /// Fraction of RGB-D frames the recorder drops.
    pub camera_drop_fraction: f64,
    /// Robot controller rate, Hz.
    pub robot_rate_hz: f64,
    /// Pace of the surgery.
    pub pacing: Pacing,
    /// Stretch pauses so the case lasts this long, s.
    pub target_duration_s: Option<f64>,
    /// Tracker occlusion bursts per tool per minute.
    pub occlusions_per_min: f64,
    /// Console ↔ tracker sync interval, s.
    pub tracker_sync_s: f64,
    /// Console → robot digital-output sync interval, s.
    pub robot_sync_s: f64,
}

impl Profile {
    /// The profile's parameters.
    pub fn params(self) -> ProfileParams {
        match self {
            Profile::Tiny => ProfileParams {
                ct_dims: [64, 64, 56],
                ct_spacing_mm: [2.2, 2.2, 2.8],
                mr_dims: [64, 64, 36],
                mr_spacing_mm: [2.4, 2.4, 4.0],
                camera_size: [160, 120],
                camera_period_ms: 1000.0,
                camera_drop_fraction: 0.06,
                robot_rate_hz: 125.0,
                pacing: Pacing {
                    idle_s: 1.0,
                    move_s: 0.9,
                    align_s: 0.6,
                    feed_mm_s: 40.0,
                    retract_s: 0.6,
                    pause_s: 0.3,
                },
                target_duration_s: None,
                occlusions_per_min: 3.0,
                tracker_sync_s: 1.0,
                robot_sync_s: 2.0,
            },
            Profile::Small => ProfileParams {
                ct_dims: [256, 256, 160],
                ct_spacing_mm: [0.7, 0.7, 1.0],
                mr_dims: [192, 192, 40],
                mr_spacing_mm: [0.8, 0.8, 3.5],
                camera_size: [320, 240],
                camera_period_ms: 500.0,
                camera_drop_fraction: 0.02,
                robot_rate_hz: 500.0,
                pacing: Pacing {
                    idle_s: 3.0,
                    move_s: 2.5,
                    align_s: 1.5,
                    feed_mm_s: 8.0,
                    retract_s: 1.5,
                    pause_s: 6.0,
                },
                target_duration_s: None,
                occlusions_per_min: 2.0,
                tracker_sync_s: 2.0,
                robot_sync_s: 5.0,
            },
            Profile::Bench => ProfileParams {
                ct_dims: [512, 512, 300],
                ct_spacing_mm: [0.7, 0.7, 1.0],
                mr_dims: [256, 256, 120],
                mr_spacing_mm: [0.6, 0.6, 1.2],
                camera_size: [640, 480],
                camera_period_ms: 1090.0,
                camera_drop_fraction: 0.01,
                robot_rate_hz: 500.0,
                pacing: Pacing {
                    idle_s: 10.0,
                    move_s: 5.0,
                    align_s: 3.0,
                    feed_mm_s: 3.0,
                    retract_s: 3.0,
                    pause_s: 20.0,
                },
                target_duration_s: Some(1200.0),
                occlusions_per_min: 1.5,
                tracker_sync_s: 5.0,
                robot_sync_s: 10.0,
            },
        }
    }
}

/// What to generate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SynthOptions {
    /// Size preset.
    pub profile: Profile,
    /// Seed of every random choice.
    pub seed: u64,
    /// Add sensor noise (tracking, CT, MR, depth). Off gives the noise-free variant.
    pub noise: bool,
    /// Inject a deliberately bad stretch: the femur marker occluded for
    /// [`BAD_OCCLUSION_S`] from 30 % into the first femoral cut (recorded in
    /// `ground_truth/bad_occlusion.json` and `dropouts.json`), for the QA report and the
    /// curation rules to find.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub bad_occlusion: bool,
    /// The clock evidence and device timing the recording carries (default: today's polled
    /// tracker and robot sync line).
    #[serde(default, skip_serializing_if = "Timing::is_default")]
    pub timing: Timing,
    /// Write only the streams (tracking, robot, console, plan, registration): no CT, MR or
    /// RGB-D. For clock and alignment sweeps over many seeds; such a case cannot be built.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub streams_only: bool,
}

/// Which shared clock evidence a recording carries.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum EvidenceProfile {
    /// The console polls the tracker (`sync` events naming frames) and toggles the robot's
    /// digital output: shared events for both.
    #[default]
    Polled,
    /// NDI Track, the robot recorder and the camera driver log separately: no sync event at
    /// all. The robot's host arrivals (MCAP `log_time`) and the motion are the only evidence.
    Separate,
}

/// Pace of the saw's motion against the profile's.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum MotionPace {
    /// The profile's pacing.
    #[default]
    Normal,
    /// Everything twice as long, the feed half as fast.
    Slow,
    /// Everything 2.5 times as fast.
    Fast,
}

/// Device timing of a synthetic recording (all defaults: today's generator).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Timing {
    /// Shared clock evidence.
    pub evidence: EvidenceProfile,
    /// The robot log's own latency: a row stamped `t` holds the state of `t − latency`, ns.
    pub robot_log_latency_ns: i64,
    /// Largest |skew| of the tracker, robot and camera clocks, ppm (`None`: 40, 30, 60).
    pub max_skew_ppm: Option<f64>,
    /// Saw pace.
    pub pace: MotionPace,
    /// Tracker noise of a noisy case `[mm, degrees]` (`None`: 0.1 mm, 0.03°).
    pub tracker_noise: Option<[f64; 2]>,
    /// The console logs command targets in the robot base frame (`"frame": "base"`), as
    /// robot consoles do, instead of the bone's CT frame.
    pub commands_in_base_frame: bool,
}

impl Timing {
    /// True for today's generator (nothing to record in truth.json).
    pub fn is_default(&self) -> bool {
        *self == Timing::default()
    }
}

/// Length of the femur-marker occlusion [`SynthOptions::bad_occlusion`] injects, s.
pub const BAD_OCCLUSION_S: f64 = 1.5;

/// `ground_truth/bad_occlusion.json`: the injected bad stretch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BadOcclusion {
    /// The occluded tool (the femur marker).
    pub dropout: tracking::Dropout,
    /// Reference time at which the last frame before the occlusion was measured, ns.
    pub last_seen_ref_ns: i64,
    /// Reference time at which the first frame after the occlusion was measured, ns.
    pub seen_again_ref_ns: i64,
    /// Plane of the cut it falls into.
    pub plane: String,
    /// The CUT command's time (reference ns) and the end of the cut (the retract command).
    pub cut_ref_ns: [i64; 2],
}

impl SynthOptions {
    /// Noisy case of `profile` with `seed`.
    pub fn new(profile: Profile, seed: u64) -> Self {
        SynthOptions {
            profile,
            seed,
            noise: true,
            bad_occlusion: false,
            timing: Timing::default(),
            streams_only: false,
        }
    }
}

/// What was written.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SynthReport {
    /// The case folder.
    pub case_dir: PathBuf,
    /// Pseudonymous case id.
    pub case_id: String,
    /// Knee side.
    pub knee_side: KneeSide,
    /// Case length, s.
    pub duration_s: f64,
    /// CT DICOM slices.
    pub ct_slices: usize,
    /// NDI frames.
    pub tracker_frames: u64,
    /// Tracker dropouts (all tools).
    pub tracker_dropouts: usize,
    /// Robot samples.
    pub robot_samples: usize,
    /// RGB-D frames written.
    pub rgbd_frames: usize,
    /// RGB-D frames dropped.
    pub rgbd_dropped: usize,
    /// Console events.
    pub console_events: usize,
    /// Motion commands among them.
    pub commands: usize,
}

/// A 64-bit sub-seed for one component, so components do not shift each other's streams.
pub fn sub_seed(seed: u64, label: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in label.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h ^ seed.wrapping_mul(0x9E37_79B9_7F4A_7C15)
}

fn rng_for(seed: u64, label: &str) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(sub_seed(seed, label))
}

/// Relative paths of the case layout the generator writes.
pub mod layout {
    /// CT DICOM folder.
    pub const CT_DICOM: &str = "imaging/ct_dicom";
    /// CT NIfTI.
    pub const CT_NIFTI: &str = "imaging/ct.nii.gz";
    /// MR NIfTI.
    pub const MR_NIFTI: &str = "imaging/mr.nii.gz";
    /// Plan.
    pub const PLAN: &str = "plan.json";
    /// Registration.
    pub const REGISTRATION: &str = "registration.json";
    /// NDI CSV.
    pub const TRACKING: &str = "tracking/ndi_track.csv";
    /// RTDE CSV.
    pub const ROBOT_CSV: &str = "robot/rtde.csv";
    /// MCAP.
    pub const ROBOT_MCAP: &str = "robot/robot.mcap";
    /// RGB-D folder.
    pub const RGBD: &str = "rgbd";
    /// Console log.
    pub const CONSOLE: &str = "console/console.jsonl";
}

/// `ground_truth/truth.json`: everything the generator knows.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Truth {
    /// Truth format version.
    pub format_version: u32,
    /// Options the case was made with.
    pub options: SynthOptions,
    /// Profile parameters.
    pub params: ProfileParams,
    /// Case start on the reference (console) clock, Unix ns.
    pub reference_start_ns: i64,
    /// Case length, ns.
    pub duration_ns: i64,
    /// Tracker clock, latency and frames.
    pub tracker: TrackerTruth,
    /// Robot clock and samples.
    pub robot: RobotTruth,
    /// Camera clock, frames and drops.
    pub camera: CameraTruth,
    /// Minimum console-side delay of a tracker sync event after the frame's timestamp, ns.
    pub tracker_sync_min_delay_ns: i64,
    /// Robot digital-output syncs.
    pub robot_syncs: Vec<DoSync>,
    /// Tool definitions.
    pub tools: Vec<tracking::ToolSpec>,
    /// Tracking noise (None: noise-free case).
    pub tracking_noise: Option<TrackingNoise>,
    /// The anatomy.
    pub anatomy: Anatomy,
    /// The plan (identical to `plan.json`).
    pub plan: Plan,
    /// CT geometry: dims and row-major index → LPS affine.
    pub ct: GeometryJson,
    /// MR geometry in the MR's own LPS frame.
    pub mr: GeometryJson,
    /// MR → CT.
    pub ct_from_mr: RigidJson,
    /// The RGB-D camera in the tracker frame.
    pub camera_from_tracker: RigidJson,
    /// The surgery: room, leg motion, saw segments (exact analytic form of every pose).
    pub scenario: Scenario,
}

/// A volume geometry in JSON.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GeometryJson {
    /// Voxels along i, j, k.
    pub dims: [usize; 3],
    /// Row-major index → LPS (mm).
    pub lps_from_index: [[f64; 4]; 4],
}

impl From<&VolumeGeometry> for GeometryJson {
    fn from(g: &VolumeGeometry) -> Self {
        let m = g.lps_from_index;
        GeometryJson {
            dims: g.dims,
            lps_from_index: std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)])),
        }
    }
}

/// `ground_truth/actions.json` rows: the commands as issued.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrueAction {
    /// Command time, reference ns.
    pub t_ns: i64,
    /// `MOVE`, `ALIGN` or `CUT`.
    pub command: String,
    /// Segment motion this command starts.
    pub motion: Motion,
    /// Plane id, when the command works on one.
    pub plane: Option<String>,
    /// Bone frame of `target_mm`.
    pub bone: String,
    /// Blade target in that bone's CT frame, mm.
    pub target_mm: [f64; 3],
    /// Cut depth, mm (CUT only).
    pub depth_mm: Option<f64>,
    /// When the commanded motion ends, reference ns.
    pub end_ns: i64,
}

fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let mut s =
        serde_json::to_string_pretty(value).map_err(|e| Error::invalid(path, e.to_string()))?;
    s.push('\n');
    std::fs::write(path, s).at(path)
}

fn mkdirs(root: &Path, dirs: &[&str]) -> Result<()> {
    for d in dirs {
        let p = root.join(d);
        std::fs::create_dir_all(&p).at(&p)?;
    }
    Ok(())
}

/// Writes a complete case into `out` (which must not exist, or be empty). The case is built
/// in a sibling `.partial` folder and renamed into place, so an interrupted run leaves no
/// half-written case behind.
pub fn generate(out: &Path, opts: &SynthOptions) -> Result<SynthReport> {
    if out.exists() {
        let empty = std::fs::read_dir(out).at(out)?.next().is_none();
        if !empty {
            return Err(Error::invalid(
                out,
                "output folder exists and is not empty; choose another or remove it",
            ));
        }
        std::fs::remove_dir(out).at(out)?;
    }
    let name = out.file_name().and_then(|n| n.to_str()).unwrap_or("case");
    let partial = out.with_file_name(format!(".{name}.partial"));
    if partial.exists() {
        std::fs::remove_dir_all(&partial).at(&partial)?;
    }
    if let Some(parent) = partial.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).at(parent)?;
    }
    let mut report = write_case(&partial, opts)?;
    std::fs::rename(&partial, out).at(out)?;
    report.case_dir = out.to_path_buf();
    Ok(report)
}

fn write_case(dir: &Path, opts: &SynthOptions) -> Result<SynthReport> {
    let seed = opts.seed;
    let mut params = opts.profile.params();
    let pace = |p: &mut Pacing, k: f64| {
        p.move_s *= k;
        p.align_s *= k;
        p.retract_s *= k;
        p.feed_mm_s /= k;
    };
    match opts.timing.pace {
        MotionPace::Normal => {}
        MotionPace::Slow => pace(&mut params.pacing, 2.0),
        MotionPace::Fast => pace(&mut params.pacing, 0.4),
    }
    let skew_of = |default: f64| opts.timing.max_skew_ppm.unwrap_or(default);
    mkdirs(
        dir,
        &[
            "imaging",
            "tracking",
            "robot",
            "rgbd",
            "console",
            "ground_truth",
        ],
    )?;
    let mut rng = rng_for(seed, "case");

    // --- Patient, anatomy, plan -------------------------------------------------------
    let side = if rng.random_range(0.0..1.0) < 0.6 {
        KneeSide::Right
    } else {
        KneeSide::Left
    };
    let lateral_x = if side == KneeSide::Right { -1.0 } else { 1.0 };
    let knee_ct = Point3::new(
        lateral_x * (95.0 + rng.random_range(-10.0..10.0)),
        12.0 + rng.random_range(-8.0..8.0),
        -415.0 + rng.random_range(-20.0..20.0),
    );
    let rot = UnitQuaternion::from_euler_angles(
        rng.random_range(-1.0f64..1.0).to_radians(),
        rng.random_range(1.0f64..3.0).to_radians() * -lateral_x,
        rng.random_range(1.0f64..7.0).to_radians() * -lateral_x,
    );
    let ct_from_anat = Pose::from_parts(Translation3::from(knee_ct.coords), rot);
    let scale = rng.random_range(0.92..1.08);
    let anatomy = Anatomy::standard(side, ct_from_anat, scale);
    let (planes, landmarks) = anatomy.plan(
        rng.random_range(8.5..10.0),
        rng.random_range(7.0..9.5),
        rng.random_range(2.0..5.0),
    );
    let plan = Plan {
        format_version: CASE_FORMAT_VERSION,
        frame: "CT_LPS_mm".into(),
        planes: planes.clone(),
        landmarks: landmarks.into_iter().collect(),
    };
    let case_id = format!("AC-{:08X}", (sub_seed(seed, "case-id") >> 32) as u32);

    // --- Surgery ------------------------------------------------------------------------
    // The team places the robot cart where it reaches every plane: redraw the room until
    // the arm can follow the whole surgery at its controller rate.
    let ur_probe = |sc: &Scenario| kinematics::ur5e(sc.world.flange_from_tcp);
    let mut attempt = 0;
    let scenario = loop {
        let label = if attempt == 0 {
            "scenario".to_string()
        } else {
            format!("scenario/{attempt}")
        };
        let sc = Scenario::build(
            &anatomy,
            &planes,
            &params.pacing,
            params.target_duration_s,
            &mut rng_for(seed, &label),
        );
        let period = (1e9 / params.robot_rate_hz) as i64;
        let times =
            (-400_000_000 / period..(sc.duration_ns + 400_000_000) / period).map(|k| k * period);
        match robot::follow(&ur_probe(&sc), &sc, times) {
            Ok(_) => break sc,
            Err(_) if attempt < 16 => attempt += 1,
            Err(e) => return Err(e),
        }
    };
    let duration_ns = scenario.duration_ns;
    let reference_start_ns = 1_772_440_000 * NS_PER_S + rng.random_range(0..3_600_000) * 1_000_000;

    // --- Clocks -------------------------------------------------------------------------
    let mut crng = rng_for(seed, "clocks");
    let frame_period_ns = NS_PER_S as f64 / 60.0;
    let tracker_offset_ns = crng.random_range(-2_500_000_000i64..2_500_000_000);
    let tracker_clock = ClockModel {
        device_epoch_ns: reference_start_ns - tracker_offset_ns,
        reference_epoch_ns: reference_start_ns,
        skew_ppm: crng.random_range(-skew_of(40.0)..skew_of(40.0)),
    };
    let epoch_frame = crng.random_range(100_000u64..900_000);
    let pre_frames = 48u64;
    let frames_total = ((duration_ns as f64 * 1e-9 + 0.6) * 60.0).ceil() as u64;
    let tracker = TrackerTruth {
        clock: tracker_clock,
        latency_ns: crng.random_range(8_000_000..22_000_000),
        frame_period_ns,
        epoch_frame,
        frames: [epoch_frame - pre_frames, epoch_frame + frames_total],
    };
    let robot_period_ns = (NS_PER_S as f64 / params.robot_rate_hz).round() as i64;
    let robot_epoch = crng.random_range(20_000_000i64..90_000_000) * 1_000_000; // whole ms since boot
    let robot_clock = ClockModel {
        device_epoch_ns: robot_epoch,
        reference_epoch_ns: reference_start_ns,
        skew_ppm: crng.random_range(-skew_of(30.0)..skew_of(30.0)),
    };
    let robot_pre_ns = 400_000_000;
    let robot_truth = RobotTruth {
        log_latency_ns: opts.timing.robot_log_latency_ns,
        clock: robot_clock,
        period_ns: robot_period_ns,
        first_device_ns: robot_epoch - robot_pre_ns,
        samples: ((duration_ns + 2 * robot_pre_ns) / robot_period_ns) as usize,
    };
    let cam_period_ns = (params.camera_period_ms * 1e6).round() as i64;
    let cam_epoch = crng.random_range(1_000_000i64..5_000_000) * 1_000_000; // whole ms
    let camera_clock = ClockModel {
        device_epoch_ns: cam_epoch,
        reference_epoch_ns: reference_start_ns,
        skew_ppm: crng.random_range(-skew_of(60.0)..skew_of(60.0)),
    };
    let captured = ((duration_ns - 200_000_000) / cam_period_ns).max(1) as u64;
    let first_counter = crng.random_range(1_000u64..50_000);
    let mut dropped: Vec<u64> = (1..captured.saturating_sub(1))
        .filter(|_| crng.random_range(0.0..1.0) < params.camera_drop_fraction)
        .map(|n| first_counter + n)
        .collect();
    if dropped.is_empty() && captured > 4 {
        dropped.push(first_counter + captured / 2);
    }
    let camera = CameraTruth {
        clock: camera_clock,
        period_ns: cam_period_ns,
        first_counter,
        first_device_ns: cam_epoch + 100_000_000,
        captured,
        dropped,
        min_arrival_delay_ns: 4_000_000,
    };

    // --- Registration and case.toml ------------------------------------------------------
    let w = &scenario.world;
    let ct_from_mr = Pose::from_parts(
        Translation3::new(
            rng.random_range(-15.0..15.0),
            rng.random_range(-30.0..-10.0),
            rng.random_range(40.0..80.0),
        ),
        UnitQuaternion::from_euler_angles(
            rng.random_range(-6.0f64..6.0).to_radians(),
            rng.random_range(-4.0f64..4.0).to_radians(),
            rng.random_range(-8.0f64..8.0).to_radians(),
        ),
    );
    let reg = |pose: &Pose, rms: f64, method: &str| RegisteredTransform {
        matrix: RigidJson::from_pose(pose),
        rms_mm: rms,
        method: method.into(),
    };
    let registration = Registration {
        format_version: CASE_FORMAT_VERSION,
        femur_marker_from_ct: reg(&w.femur_marker_from_ct, 0.38, "paired-point + surface ICP"),
        tibia_marker_from_ct: reg(&w.tibia_marker_from_ct, 0.42, "paired-point + surface ICP"),
        blade_from_ee_marker: reg(&w.blade_from_ee_marker, 0.12, "pivot + plane calibration"),
        robot_base_from_tracker: Some(reg(&w.base_from_tracker(), 0.25, "hand-eye (AX = XB)")),
        ct_from_mr: Some(reg(&ct_from_mr, 0.9, "rigid mutual information")),
        camera_from_tracker: Some(reg(
            &rgbd::camera_from_tracker(&scenario),
            0.6,
            "checkerboard + tracked pointer",
        )),
    };
    let tools = tracking::standard_tools();
    let tool_name = |role| {
        tools
            .iter()
            .find(|t| t.role == role)
            .map(|t| t.name.clone())
            .unwrap_or_default()
    };
    let images = !opts.streams_only;
    let manifest = CaseManifest {
        format_version: CASE_FORMAT_VERSION,
        case_id: case_id.clone(),
        subject: None,
        knee_side: side,
        files: FileMap {
            ct_dicom: images.then(|| layout::CT_DICOM.into()),
            ct_nifti: images.then(|| layout::CT_NIFTI.into()),
            mr_nifti: images.then(|| layout::MR_NIFTI.into()),
            mr_dicom: None,
            plan: layout::PLAN.into(),
            registration: layout::REGISTRATION.into(),
            tracking: layout::TRACKING.into(),
            robot_csv: Some(layout::ROBOT_CSV.into()),
            robot_mcap: Some(layout::ROBOT_MCAP.into()),
            rgbd: images.then(|| layout::RGBD.into()),
            console: layout::CONSOLE.into(),
            allow_outside_links: false,
        },
        tools: ToolRoles {
            end_effector: tool_name(scenario::ToolRole::EndEffector),
            femur: tool_name(scenario::ToolRole::Femur),
            tibia: tool_name(scenario::ToolRole::Tibia),
        },
        clock: ClockHints {
            camera_period_ms: (!opts.streams_only).then_some(params.camera_period_ms),
            robot_log_latency_ms: (opts.timing.robot_log_latency_ns != 0)
                .then_some(opts.timing.robot_log_latency_ns as f64 * 1e-6),
            ..ClockHints::new("console", 60.0, params.robot_rate_hz)
        },
        robot: RobotInfo {
            model: "UR5e".into(),
            csv_delimiter: None,
            csv_format: "ur_rtde".into(),
            joints: 6,
        },
        mcap: Some(McapTopics {
            joint_states: "/joint_states".into(),
            tcp_pose: "/tcp_pose".into(),
            tcp_frame: None,
        }),
        imaging: None,
    };
    let p = dir.join("case.toml");
    std::fs::write(&p, manifest.to_toml()).at(&p)?;
    write_json(&dir.join(layout::PLAN), &plan)?;
    write_json(&dir.join(layout::REGISTRATION), &registration)?;

    // --- Imaging ------------------------------------------------------------------------
    let ct_geom = imaging::ct_geometry(params.ct_dims, params.ct_spacing_mm, knee_ct);
    let identity = dicom_write::DicomIdentity::synthetic(sub_seed(seed, "identity"));
    let mr_centre = ct_from_mr.inverse() * knee_ct;
    let mr_geom = imaging::mr_geometry(params.mr_dims, params.mr_spacing_mm, mr_centre);
    let mut ct_slices = 0;
    if !opts.streams_only {
        let stored = imaging::ct_stored(&anatomy, &ct_geom, sub_seed(seed, "ct-noise"), opts.noise);
        ct_slices = imaging::write_ct(
            &dir.join(layout::CT_DICOM),
            &dir.join(layout::CT_NIFTI),
            &ct_geom,
            &stored,
            &identity,
            sub_seed(seed, "dicom"),
        )?;
        drop(stored);
        let mr = imaging::mr_values(
            &anatomy,
            &mr_geom,
            &ct_from_mr,
            sub_seed(seed, "mr-noise"),
            opts.noise,
        );
        imaging::write_mr(&dir.join(layout::MR_NIFTI), &mr_geom, &mr)?;
        drop(mr);
    }

    // --- Tracking -----------------------------------------------------------------------
    let third_cut = scenario
        .segments
        .iter()
        .filter(|s| s.motion == Motion::Cut)
        .nth(2);
    let forced = third_cut.map(|s| reference_start_ns + (s.t0_ns + s.t1_ns) / 2);
    let mut dropouts = tracking::draw_dropouts(
        &tools,
        &tracker,
        forced,
        params.occlusions_per_min,
        &mut rng_for(seed, "dropouts"),
    );
    let bad_occlusion = if opts.bad_occlusion {
        let cut = scenario
            .segments
            .iter()
            .find(|s| {
                s.motion == Motion::Cut
                    && s.plane
                        .is_some_and(|p| planes[p].bone == crate::ingest::case::Bone::Femur)
            })
            .ok_or_else(|| Error::Config("the plan has no femoral cut".into()))?;
        let start = reference_start_ns + cut.t0_ns + (cut.t1_ns - cut.t0_ns) * 3 / 10;
        let d = tracking::force_dropout(
            &tools,
            &tracker,
            &mut dropouts,
            scenario::ToolRole::Femur,
            start,
            start + (BAD_OCCLUSION_S * 1e9) as i64,
        );
        Some(BadOcclusion {
            last_seen_ref_ns: tracker.measured_ref_ns(d.first_frame - 1),
            seen_again_ref_ns: tracker.measured_ref_ns(d.last_frame + 1),
            dropout: d,
            plane: planes[cut.plane.unwrap_or(0)].id.clone(),
            cut_ref_ns: [
                reference_start_ns + cut.t0_ns,
                reference_start_ns + cut.t1_ns,
            ],
        })
    } else {
        None
    };
    let [noise_mm, noise_deg] = opts.timing.tracker_noise.unwrap_or([0.1, 0.03]);
    let noise = opts.noise.then_some(TrackingNoise {
        translation_mm: noise_mm,
        rotation_deg: noise_deg,
        marker_mm: 0.08,
    });
    let truth_csv = tracking::write_ndi_csv(
        &dir.join(layout::TRACKING),
        &scenario,
        reference_start_ns,
        &tools,
        &tracker,
        &dropouts,
        noise,
        sub_seed(seed, "tracking-noise"),
    )?;
    let p = dir.join("ground_truth/tracker_poses.csv");
    std::fs::write(&p, truth_csv).at(&p)?;

    // --- Console events and syncs --------------------------------------------------------
    let mut events = Vec::new();
    let mut srng = rng_for(seed, "sync");
    let sync_min_delay_ns = 400_000;
    let mut t = tracker
        .clock
        .to_reference(tracker.device_ns(tracker.frames[0]))
        + NS_PER_S / 2;
    let tracker_end = tracker
        .clock
        .to_reference(tracker.device_ns(tracker.frames[1]));
    let polled = opts.timing.evidence == EvidenceProfile::Polled;
    while polled && t < tracker_end - NS_PER_S / 2 {
        // The frame whose timestamp is just before t, announced when it arrives.
        let dev = tracker.clock.to_device(t);
        let f = tracker.epoch_frame as i64
            + ((dev - tracker.clock.device_epoch_ns) as f64 / frame_period_ns).floor() as i64;
        let stamp_ref = tracker.clock.to_reference(tracker.device_ns(f as u64));
        let delay =
            sync_min_delay_ns + (-(1.0 - srng.random_range(0.0..1.0f64)).ln() * 1.2e6) as i64;
        events.push(Event::new(
            stamp_ref + delay,
            "sync",
            json!({"source": "tracker", "frame": f}),
        ));
        t += (params.tracker_sync_s * 1e9) as i64;
    }
    let mut robot_syncs = Vec::new();
    let mut value = 0u8;
    let mut t = reference_start_ns + NS_PER_S / 4;
    while polled && t < reference_start_ns + duration_ns {
        value ^= 1;
        let s = DoSync {
            command_ref_ns: t,
            value,
            delay_ns: srng.random_range(600_000..1_800_000),
        };
        robot_syncs.push(s);
        events.push(Event::new(
            t,
            "sync",
            json!({"source": "robot", "signal": "digital_out_0", "value": value}),
        ));
        t += (params.robot_sync_s * 1e9) as i64 + srng.random_range(-50_000_000..50_000_000);
    }
    let mut actions = Vec::new();
    events.push(Event::new(
        reference_start_ns - NS_PER_S,
        "case_start",
        json!({"software": "ArthroConsole 4.2.1", "case_id": case_id}),
    ));
    events.push(Event::new(
        reference_start_ns - NS_PER_S / 2,
        "note",
        json!({"text": format!("Time-out done. Surgeon {}; patient {} confirmed.", identity.performing_physician, identity.patient_name)}),
    ));
    for seg in &scenario.segments {
        let t0 = reference_start_ns + seg.t0_ns;
        let t1 = reference_start_ns + seg.t1_ns;
        let plane = seg.plane.map(|p| &planes[p]);
        let starts_plane = seg.motion == Motion::Move && plane.is_some();
        if starts_plane {
            events.push(Event::new(
                t0,
                "phase_start",
                json!({"phase": format!("{}_resection", plane.map_or("", |p| p.id.as_str()))}),
            ));
        }
        let bone_of = |k: &scenario::Keyframe| match k.anchor {
            scenario::Anchor::Tibia => crate::ingest::case::Bone::Tibia,
            _ => crate::ingest::case::Bone::Femur,
        };
        let command = match seg.motion {
            Motion::Move | Motion::Retract => Some("MOVE"),
            Motion::Align => Some("ALIGN"),
            Motion::Cut => Some("CUT"),
            Motion::Idle | Motion::Pause => None,
        };
        if let Some(command) = command {
            let bone = bone_of(&seg.to);
            // Target in the bone's CT frame at the time of the command.
            let room_from_target = match seg.to.anchor {
                scenario::Anchor::Room => seg.to.pose,
                _ => scenario.room_from_ct(bone, seg.t0_ns) * seg.to.pose,
            };
            let target = scenario.room_from_ct(bone, seg.t0_ns).inverse() * room_from_target;
            let in_base = scenario.world.room_from_base.inverse() * room_from_target;
            let logged = if opts.timing.commands_in_base_frame {
                in_base
            } else {
                target
            };
            let logged_mm: [f64; 3] = logged
                .translation
                .vector
                .map(|v| (v * 1000.0).round() / 1000.0)
                .into();
            let target_mm: [f64; 3] = target
                .translation
                .vector
                .map(|v| (v * 1000.0).round() / 1000.0)
                .into();
            let bone_name = if bone == crate::ingest::case::Bone::Tibia {
                "tibia"
            } else {
                "femur"
            };
            let depth = (seg.motion == Motion::Cut).then(|| plane.map_or(0.0, |p| p.cut_depth_mm));
            let mut fields = json!({"command": command, "bone": bone_name, "target_mm": logged_mm});
            if opts.timing.commands_in_base_frame {
                fields["frame"] = json!("base");
            }
            if let Some(p) = plane {
                fields["plane"] = json!(p.id);
            }
            if let Some(d) = depth {
                fields["depth_mm"] = json!((d * 1000.0).round() / 1000.0);
            }
            if seg.motion == Motion::Retract {
                fields["purpose"] = json!("retract");
            }
            events.push(Event::new(t0, "command", fields));
            actions.push(TrueAction {
                t_ns: t0,
                command: command.into(),
                motion: seg.motion,
                plane: plane.map(|p| p.id.clone()),
                bone: bone_name.into(),
                target_mm,
                depth_mm: depth,
                end_ns: t1,
            });
        }
        let ends_plane = seg.motion == Motion::Pause;
        if ends_plane {
            events.push(Event::new(
                t1,
                "phase_end",
                json!({"phase": format!("{}_resection", plane.map_or("", |p| p.id.as_str()))}),
            ));
        }
    }
    events.push(Event::new(
        reference_start_ns + duration_ns + NS_PER_S / 2,
        "case_end",
        json!({}),
    ));
    let console_events = console::write_console(&dir.join(layout::CONSOLE), events)?;

    // --- Robot --------------------------------------------------------------------------
    let ur = kinematics::ur5e(w.flange_from_tcp);
    let samples = robot::sample_robot(
        &ur,
        &scenario,
        reference_start_ns,
        &robot_truth,
        &robot_syncs,
    )?;
    robot::write_rtde_csv(&dir.join(layout::ROBOT_CSV), &samples)?;
    let topics = mcap_write::McapTopicNames {
        joint_states: "/joint_states".into(),
        tcp_pose: "/tcp_pose".into(),
        joint_names: [
            "shoulder_pan_joint",
            "shoulder_lift_joint",
            "elbow_joint",
            "wrist_1_joint",
            "wrist_2_joint",
            "wrist_3_joint",
        ]
        .map(String::from),
        base_frame: "base".into(),
    };
    robot::write_mcap(
        &dir.join(layout::ROBOT_MCAP),
        &samples,
        &topics,
        sub_seed(seed, "mcap"),
    )?;
    let robot_samples = samples.len();
    drop(samples);

    // --- RGB-D --------------------------------------------------------------------------
    let [cw, chh] = params.camera_size;
    let k = rgbd::intrinsics(cw, chh);
    let calib = RgbdCalibration {
        color: k.clone(),
        depth: k.clone(),
        depth_scale: 0.001,
        device: "Intel RealSense D435 (depth aligned to color)".into(),
    };
    let scene = Scene {
        anatomy: &anatomy,
        scenario: &scenario,
        intrinsics: &k,
    };
    let rgbd_frames = if opts.streams_only {
        0
    } else {
        write_json(&dir.join(layout::RGBD).join("intrinsics.json"), &calib)?;
        rgbd::write_rgbd(
            &dir.join(layout::RGBD),
            &scene,
            &camera,
            reference_start_ns,
            sub_seed(seed, "rgbd"),
            opts.noise,
        )?
    };

    // --- Ground truth -------------------------------------------------------------------
    let gt = dir.join("ground_truth");
    write_json(&gt.join("actions.json"), &actions)?;
    write_json(&gt.join("dropouts.json"), &dropouts)?;
    if let Some(b) = &bad_occlusion {
        write_json(&gt.join("bad_occlusion.json"), b)?;
    }
    write_json(
        &gt.join("frame_drops.json"),
        &json!({"dropped_counters": camera.dropped}),
    )?;
    let truth = Truth {
        format_version: 1,
        options: opts.clone(),
        params: params.clone(),
        reference_start_ns,
        duration_ns,
        tracker: tracker.clone(),
        robot: robot_truth,
        camera: camera.clone(),
        tracker_sync_min_delay_ns: sync_min_delay_ns,
        robot_syncs,
        tools: tools.clone(),
        tracking_noise: noise,
        anatomy: anatomy.clone(),
        plan,
        ct: (&ct_geom).into(),
        mr: (&mr_geom).into(),
        ct_from_mr: RigidJson::from_pose(&ct_from_mr),
        camera_from_tracker: RigidJson::from_pose(&rgbd::camera_from_tracker(&scenario)),
        scenario,
    };
    write_json(&gt.join("truth.json"), &truth)?;
    Ok(SynthReport {
        case_dir: dir.to_path_buf(),
        case_id,
        knee_side: side,
        duration_s: duration_ns as f64 * 1e-9,
        ct_slices,
        tracker_frames: tracker.frames[1] - tracker.frames[0] + 1,
        tracker_dropouts: dropouts.len(),
        robot_samples,
        rgbd_frames,
        rgbd_dropped: camera.dropped.len(),
        console_events,
        commands: actions.len(),
    })
}

/// Reads `ground_truth/truth.json` of a synthetic case.
pub fn read_truth(case_dir: &Path) -> Result<Truth> {
    crate::ingest::case::read_json(&case_dir.join("ground_truth/truth.json"))
}
