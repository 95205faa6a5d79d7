//! Renders the RGB-D recording: ray-cast depth of the bones and the table, Lambert-shaded
//! colour, RealSense-style intrinsics, the camera's own clock and dropped frames.

use std::fmt::Write as _;
use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use nalgebra::{Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::anatomy::{Anatomy, Structure};
use super::scenario::Scenario;
use crate::error::{Error, IoContext, Result};
use crate::geom::Pose;
use crate::time::ClockModel;

/// The camera calibration the generator writes: the contract's own types, so that the
/// written `intrinsics.json` is exactly what `ingest::rgbd` reads.
pub use crate::ingest::rgbd::{Intrinsics, RgbdCalibration};

/// Camera clock and sampling truth.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraTruth {
    /// Hardware clock → reference.
    pub clock: ClockModel,
    /// Capture period, device ns.
    pub period_ns: i64,
    /// Counter of the first captured frame.
    pub first_counter: u64,
    /// Device time of the first captured frame.
    pub first_device_ns: i64,
    /// Frames captured (written or dropped).
    pub captured: u64,
    /// Counters of frames the recorder dropped.
    pub dropped: Vec<u64>,
    /// Minimum hardware-to-host delivery delay, ns (arrival = capture + this + jitter).
    pub min_arrival_delay_ns: i64,
}

/// Pose of the RGB-D camera and what it looks at.
pub struct Scene<'a> {
    /// The knee.
    pub anatomy: &'a Anatomy,
    /// The surgery.
    pub scenario: &'a Scenario,
    /// Intrinsics.
    pub intrinsics: &'a Intrinsics,
}

const BONE_RGB: [f64; 3] = [226.0, 214.0, 188.0];
const DRAPE_RGB: [f64; 3] = [52.0, 104.0, 132.0];

impl Scene<'_> {
    /// Renders colour (RGB8) and depth (mm, 0 = no return) at `t_rel_ns`.
    pub fn render(&self, t_rel_ns: i64, rng: &mut ChaCha8Rng, noise: bool) -> (Vec<u8>, Vec<u16>) {
        let k = self.intrinsics;
        let (w, h) = (k.width as usize, k.height as usize);
        let w2 = &self.scenario.world;
        let room_from_camera = w2.camera_from_room.inverse();
        // Each bone as (anat_from_camera, parts).
        let mut bodies = Vec::new();
        for s in [Structure::Femur, Structure::Tibia, Structure::Fibula] {
            let Some(bone) = s.carried_by() else { continue };
            let room_from_anat =
                self.scenario.room_from_ct(bone, t_rel_ns) * self.anatomy.ct_from_anat;
            let anat_from_camera = room_from_anat.inverse() * room_from_camera;
            bodies.push((anat_from_camera, s));
        }
        let origin_room = room_from_camera.translation.vector;
        let unit = Normal::new(0.0, 1.0).expect("unit normal");
        let mut color = vec![0u8; w * h * 3];
        let mut depth = vec![0u16; w * h];
        for y in 0..h {
            for x in 0..w {
                let d_cam = Vector3::new((x as f64 - k.ppx) / k.fx, (y as f64 - k.ppy) / k.fy, 1.0);
                let dir_cam = d_cam.normalize();
                let mut best: Option<(f64, Vector3<f64>, [f64; 3])> = None;
                for (anat_from_camera, s) in &bodies {
                    let o = anat_from_camera.translation.vector;
                    let d = anat_from_camera.rotation * dir_cam;
                    for part in self.anatomy.parts.iter().filter(|p| p.structure == *s) {
                        if let Some((t, n)) = part.shape.intersect(&o, &d)
                            && best.is_none_or(|b| t < b.0)
                        {
                            let n_cam = anat_from_camera.rotation.inverse() * n;
                            best = Some((t, n_cam, BONE_RGB));
                        }
                    }
                }
                // Table top: room z = 0.
                let d_room = room_from_camera.rotation * dir_cam;
                if d_room.z < -1e-6 {
                    let t = -origin_room.z / d_room.z;
                    if best.is_none_or(|b| t < b.0) {
                        let hit = origin_room + d_room * t;
                        let check = ((hit.x / 40.0).floor() + (hit.y / 40.0).floor()) as i64 & 1;
                        let shade = if check == 0 { 1.0 } else { 0.86 };
                        let n_cam = room_from_camera.rotation.inverse() * Vector3::z();
                        best = Some((t, n_cam, DRAPE_RGB.map(|c| c * shade)));
                    }
                }
                let i = y * w + x;
                if let Some((t, n, rgb)) = best {
                    let lambert = (-n.dot(&dir_cam)).max(0.0);
                    let light = 0.25 + 0.75 * lambert;
                    for c in 0..3 {
                        color[3 * i + c] = (rgb[c] * light).round().clamp(0.0, 255.0) as u8;
                    }
                    let z_mm = t * dir_cam.z;
                    // Grazing surfaces return nothing, as on a real stereo depth camera.
                    if lambert > 0.12 && z_mm < 65_000.0 {
                        let noisy = if noise {
                            z_mm * (1.0 + 0.0015 * unit.sample(rng))
                        } else {
                            z_mm
                        };
                        depth[i] = noisy.round().clamp(1.0, 65_535.0) as u16;
                    }
                } else {
                    color[3 * i..3 * i + 3].copy_from_slice(&[18, 18, 22]);
                }
            }
        }
        (color, depth)
    }
}

fn write_png(
    path: &Path,
    w: u32,
    h: u32,
    color: png::ColorType,
    depth: png::BitDepth,
    data: &[u8],
) -> Result<()> {
    let file = File::create(path).at(path)?;
    let mut enc = png::Encoder::new(BufWriter::new(file), w, h);
    enc.set_color(color);
    enc.set_depth(depth);
    enc.set_compression(png::Compression::Fast);
    let mut writer = enc
        .write_header()
        .map_err(|e| Error::invalid(path, e.to_string()))?;
    writer
        .write_image_data(data)
        .map_err(|e| Error::invalid(path, e.to_string()))?;
    writer
        .finish()
        .map_err(|e| Error::invalid(path, e.to_string()))
}

/// Renders and writes every non-dropped frame plus `frames.csv`.
pub fn write_rgbd(
    dir: &Path,
    scene: &Scene,
    truth: &CameraTruth,
    reference_start_ns: i64,
    seed: u64,
    noise: bool,
) -> Result<usize> {
    let k = scene.intrinsics;
    std::fs::create_dir_all(dir.join("color")).at(dir.join("color"))?;
    std::fs::create_dir_all(dir.join("depth")).at(dir.join("depth"))?;
    let mut arrival_rng = ChaCha8Rng::seed_from_u64(seed ^ 0xA5A5);
    let mut rows = Vec::new();
    for n in 0..truth.captured {
        let counter = truth.first_counter + n;
        let t_dev = truth.first_device_ns + n as i64 * truth.period_ns;
        // Transport jitter: exponential with a 2.5 ms mean over the minimum.
        let jitter = (-(1.0 - arrival_rng.random_range(0.0..1.0f64)).ln() * 2.5e6) as i64;
        if truth.dropped.contains(&counter) {
            continue;
        }
        let arrival = truth.clock.to_reference(t_dev) + truth.min_arrival_delay_ns + jitter;
        rows.push((counter, t_dev, arrival));
    }
    rows.par_iter()
        .try_for_each(|&(counter, t_dev, _)| -> Result<()> {
            let t_rel = truth.clock.to_reference(t_dev) - reference_start_ns;
            let mut rng =
                ChaCha8Rng::seed_from_u64(seed ^ counter.wrapping_mul(0x9E37_79B9_7F4A_7C15));
            let (color, depth) = scene.render(t_rel, &mut rng, noise);
            let cp = dir.join(format!("color/{counter:06}.png"));
            write_png(
                &cp,
                k.width,
                k.height,
                png::ColorType::Rgb,
                png::BitDepth::Eight,
                &color,
            )?;
            let bytes: Vec<u8> = depth.iter().flat_map(|v| v.to_be_bytes()).collect();
            let dp = dir.join(format!("depth/{counter:06}.png"));
            write_png(
                &dp,
                k.width,
                k.height,
                png::ColorType::Grayscale,
                png::BitDepth::Sixteen,
                &bytes,
            )
        })?;
    let mut csv = String::from("frame_counter,hw_timestamp_ms,arrival_unix_ns,color,depth\n");
    for (counter, t_dev, arrival) in &rows {
        let _ = writeln!(
            csv,
            "{counter},{}.{:06},{arrival},color/{counter:06}.png,depth/{counter:06}.png",
            t_dev / 1_000_000,
            t_dev % 1_000_000,
        );
    }
    let p = dir.join("frames.csv");
    std::fs::write(&p, csv).at(&p)?;
    Ok(rows.len())
}

/// Intrinsics of an aligned 640×480-class stream scaled to `width`×`height`.
pub fn intrinsics(width: u32, height: u32) -> Intrinsics {
    let s = width as f64 / 640.0;
    Intrinsics {
        width,
        height,
        ppx: (319.62 * s * 1000.0).round() / 1000.0,
        ppy: (241.18 * s * 1000.0).round() / 1000.0,
        fx: (615.43 * s * 1000.0).round() / 1000.0,
        fy: (615.61 * s * 1000.0).round() / 1000.0,
        model: "brown_conrady".into(),
        coeffs: [0.0; 5],
    }
}

/// Projects a camera-frame point to pixel coordinates (for tests).
pub fn project(k: &Intrinsics, p_cam: &Point3<f64>) -> (f64, f64) {
    (
        k.fx * p_cam.x / p_cam.z + k.ppx,
        k.fy * p_cam.y / p_cam.z + k.ppy,
    )
}

/// The camera pose in the tracker frame (truth).
pub fn camera_from_tracker(scenario: &Scenario) -> Pose {
    scenario.world.camera_from_room * scenario.world.tracker_from_room.inverse()
}
