//! The timeline against the generator's ground truth: with the true clocks, every valid
//! interpolated tool pose equals the analytic scenario pose at the grid time, no step inside
//! an injected dropout is valid, and every motion command lands on exactly one step.

mod common;

use std::path::Path;

use arthrocut::align::timeline::{AlignClocks, AlignOptions, build_timeline};
use arthrocut::ingest::case::read_json;
use arthrocut::ingest::case_streams::{Case, read_streams};
use arthrocut::ingest::preop::{read_plan, read_registration};
use arthrocut::synth::{self, tracking::Dropout};
use common::*;
use nalgebra::{Quaternion, UnitQuaternion};

fn true_clocks(truth: &synth::Truth) -> AlignClocks {
    AlignClocks {
        tracker: truth.tracker.clock,
        tracker_latency_ns: truth.tracker.latency_ns,
        robot: truth.robot.clock,
        robot_latency_ns: truth.robot.log_latency_ns,
        camera: truth.camera.clock,
    }
}

fn check_case(dir: &Path, max_mm: f64, max_deg: f64) {
    let case = Case::open(dir).unwrap();
    let streams = read_streams(&case).unwrap();
    let truth = synth::read_truth(dir).unwrap();
    let plan = read_plan(&case.path(&case.manifest.files.plan), &Default::default()).unwrap();
    let reg = read_registration(
        &case.path(&case.manifest.files.registration),
        &Default::default(),
    )
    .unwrap();
    let tl = build_timeline(
        &case,
        &streams,
        &plan,
        &reg,
        &true_clocks(&truth),
        &AlignOptions::default(),
    )
    .unwrap();
    assert!(tl.grid.len > 100, "{:?}", tl.grid);

    let dropouts: Vec<Dropout> = read_json(&dir.join("ground_truth/dropouts.json")).unwrap();
    for col in [&tl.end_effector, &tl.femur, &tl.tibia] {
        let spec = truth.tools.iter().find(|t| t.name == col.name).unwrap();
        let (mut worst_mm, mut worst_deg, mut valid) = (0f64, 0f64, 0usize);
        for k in 0..tl.grid.len {
            if !col.valid[k] {
                continue;
            }
            valid += 1;
            let want = truth
                .scenario
                .tracker_from_tool(spec.role, tl.grid.t(k) - truth.reference_start_ns);
            let p = col.translation_mm[k];
            let d = (want.translation.vector - nalgebra::Vector3::from(p)).norm();
            let q = col.rotation_wxyz[k];
            let got = UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]));
            worst_mm = worst_mm.max(d);
            worst_deg = worst_deg.max(got.angle_to(&want.rotation).to_degrees());
        }
        eprintln!(
            "{}: {valid}/{} valid steps, worst {worst_mm:.4} mm, {worst_deg:.4}°",
            col.name, tl.grid.len
        );
        assert!(
            worst_mm <= max_mm && worst_deg <= max_deg,
            "{}: {worst_mm} mm {worst_deg}°",
            col.name
        );
        // No step inside a dropout is valid.
        for d in dropouts.iter().filter(|d| d.tool == col.name) {
            let (a, b) = (
                truth.tracker.measured_ref_ns(d.first_frame),
                truth.tracker.measured_ref_ns(d.last_frame),
            );
            for k in 0..tl.grid.len {
                if (a..=b).contains(&tl.grid.t(k)) {
                    assert!(
                        !col.valid[k],
                        "{} step {k} inside dropout {d:?} is valid",
                        col.name
                    );
                }
            }
        }
    }
    // The blade against the active plane, against the same quantity from the true poses.
    let pose = |t: &arthrocut::ingest::case::RegisteredTransform| t.matrix.to_pose(1e-6).unwrap();
    let (mut worst_mm, mut worst_deg, mut steps) = (0f64, 0f64, 0usize);
    for (k, bp) in tl.blade_plane.iter().enumerate() {
        let Some(bp) = bp else { continue };
        let plane = plan.planes.iter().find(|p| p.id == bp.plane).unwrap();
        let (role, marker_from_ct) = match plane.bone {
            arthrocut::ingest::case::Bone::Femur => (
                synth::scenario::ToolRole::Femur,
                pose(&reg.femur_marker_from_ct),
            ),
            arthrocut::ingest::case::Bone::Tibia => (
                synth::scenario::ToolRole::Tibia,
                pose(&reg.tibia_marker_from_ct),
            ),
        };
        let t = tl.grid.t(k) - truth.reference_start_ns;
        let bone = truth.scenario.tracker_from_tool(role, t);
        let ee = truth
            .scenario
            .tracker_from_tool(synth::scenario::ToolRole::EndEffector, t);
        let ct_from_blade =
            (bone * marker_from_ct).inverse() * ee * pose(&reg.blade_from_ee_marker).inverse();
        let (d, a) = arthrocut::align::timeline::blade_against_plane(&ct_from_blade, plane);
        worst_mm = worst_mm.max((d - bp.distance_mm).abs());
        worst_deg = worst_deg.max((a - bp.angle_deg).abs());
        steps += 1;
    }
    eprintln!(
        "blade vs plane: {steps} steps, worst |Δd| {worst_mm:.4} mm, |Δangle| {worst_deg:.4}°"
    );
    assert!(steps > 50);
    assert!(
        worst_mm <= 2.0 * max_mm && worst_deg <= 2.5 * max_deg,
        "{worst_mm} mm {worst_deg}°"
    );

    // Robot rows cover the grid; each command inside the grid is on exactly one step.
    assert!(tl.robot_valid.iter().all(|&v| v));
    let inside = streams
        .console
        .commands()
        .filter(|(e, _)| {
            e.t_ns >= tl.grid.t(0) - tl.grid.step_ns / 2
                && e.t_ns < tl.grid.t(tl.grid.len - 1) + tl.grid.step_ns / 2
        })
        .count();
    assert_eq!(tl.command.iter().flatten().count(), inside);
    assert!(tl.phase_plane.iter().any(|p| p.is_some()));
}

#[test]
fn noise_free_timeline_matches_the_true_poses() {
    // 0.05 mm / 0.02° beyond the tracker's own noise (issue "Align"), on the `small` profile's
    // surgical pace. Linear translation between 60 Hz frames errs by a·Δt²/8: the `tiny`
    // profile compresses the surgery into 30 s (accelerations near 2 m/s²), so it gets a
    // bound that says so.
    let tmp = tempdir();
    let case = synth_case(tmp.path(), "small", "small", "3", true);
    check_case(&case, 0.05, 0.02);
    check_case(noise_free_case(), 0.1, 0.03);
}

#[test]
fn fixture_timeline_stays_within_the_tracker_noise() {
    check_case(&fixture(), 1.0, 0.5);
}

fn timeline_err(dir: &Path, clocks: AlignClocks) -> String {
    let case = Case::open(dir).unwrap();
    let streams = read_streams(&case).unwrap();
    let plan = read_plan(&case.path(&case.manifest.files.plan), &Default::default()).unwrap();
    let reg = read_registration(
        &case.path(&case.manifest.files.registration),
        &Default::default(),
    )
    .unwrap();
    build_timeline(
        &case,
        &streams,
        &plan,
        &reg,
        &clocks,
        &AlignOptions::default(),
    )
    .unwrap_err()
    .to_string()
}

#[test]
fn a_stream_that_starts_after_another_ends_is_refused() {
    let truth = synth::read_truth(&fixture()).unwrap();
    let mut clocks = true_clocks(&truth);
    // Put the robot an hour later on the reference clock.
    clocks.robot.reference_epoch_ns += 3_600_000_000_000;
    let e = timeline_err(&fixture(), clocks);
    assert!(
        e.contains("do not overlap") && e.contains("robot starts at"),
        "{e}"
    );
}

#[test]
fn a_clock_that_jumps_backwards_is_refused_with_file_and_sample() {
    // An RTDE log whose timestamps jump back is refused by the reader already; here the
    // device times are fine but the fitted model would map them backwards (negative rate).
    let truth = synth::read_truth(&fixture()).unwrap();
    let mut clocks = true_clocks(&truth);
    clocks.robot.skew_ppm = -2_000_000.0;
    let e = timeline_err(&fixture(), clocks);
    assert!(
        e.contains("rtde.csv") && e.contains("is not after sample"),
        "{e}"
    );
}

fn latency_of(dir: &Path) -> (i64, arthrocut::align::latency::LatencyEstimate) {
    use arthrocut::align::latency::{LatencyOptions, RotationSignal, estimate_latency};
    let case = Case::open(dir).unwrap();
    let s = read_streams(&case).unwrap();
    let truth = synth::read_truth(dir).unwrap();
    let ee = s.tracking.tool(&case.manifest.tools.end_effector).unwrap();
    let ta: Vec<i64> = ee
        .t_dev_ns
        .iter()
        .map(|&t| truth.tracker.clock.to_reference(t))
        .collect();
    let va: Vec<bool> = ee.status.iter().map(|st| st.has_pose()).collect();
    let robot = s.robot.as_ref().unwrap();
    let tb: Vec<i64> = robot
        .t_dev_ns
        .iter()
        .map(|&t| truth.robot.clock.to_reference(t))
        .collect();
    let vb = vec![true; tb.len()];
    let a = RotationSignal {
        t_ns: &ta,
        valid: &va,
        rotation_wxyz: &ee.rotation_wxyz,
    };
    let b = RotationSignal {
        t_ns: &tb,
        valid: &vb,
        rotation_wxyz: &robot.tcp_rotation_wxyz,
    };
    (
        truth.tracker.latency_ns,
        estimate_latency(&a, &b, &LatencyOptions::default()).unwrap(),
    )
}

#[test]
fn tracker_robot_latency_is_recovered_within_2_ms() {
    let tmp = tempdir();
    for seed in ["3", "11"] {
        let case = synth_case(tmp.path(), seed, "small", seed, false);
        let (want, got) = latency_of(&case);
        eprintln!(
            "small seed {seed}: latency truth {:.3} ms, estimate {:.3} ms (±{:.1} ms, r = {:.4}, {:.0}° of motion)",
            want as f64 * 1e-6,
            got.latency_ns as f64 * 1e-6,
            got.uncertainty_ns as f64 * 1e-6,
            got.peak_correlation,
            got.motion_deg
        );
        assert!(
            got.uncertainty_ns <= 3_000_000,
            "seed {seed}: uncertainty {}",
            got.uncertainty_ns
        );
        assert!(
            (got.latency_ns - want).abs() <= 2_000_000,
            "seed {seed}: {} vs {want}",
            got.latency_ns
        );
    }
}

#[test]
fn the_align_stage_with_fitted_clocks_matches_truth() {
    use arthrocut::align::run::align_case;
    let tmp = tempdir();
    let case_dir = synth_case(tmp.path(), "small", "small", "5", true);
    let case = Case::open(&case_dir).unwrap();
    let streams = read_streams(&case).unwrap();
    let truth = synth::read_truth(&case_dir).unwrap();
    let plan = read_plan(&case.path(&case.manifest.files.plan), &Default::default()).unwrap();
    let reg = read_registration(
        &case.path(&case.manifest.files.registration),
        &Default::default(),
    )
    .unwrap();
    let a = align_case(&case, &streams, &plan, &reg, &AlignOptions::default()).unwrap();
    let c = &a.timeline.clocks;
    let mid = |m: &arthrocut::time::ClockModel, t: &arthrocut::time::ClockModel, at: i64| {
        m.to_reference(at) - t.to_reference(at)
    };
    let tr_mid = streams.tracking.tools[0].t_dev_ns[streams.tracking.tools[0].len() / 2];
    let rb = streams.robot.as_ref().unwrap();
    let rb_mid = rb.t_dev_ns[rb.len() / 2];
    let d_tracker = mid(&c.tracker, &truth.tracker.clock, tr_mid);
    let d_robot = mid(&c.robot, &truth.robot.clock, rb_mid);
    let d_latency = c.tracker_latency_ns - truth.tracker.latency_ns;
    eprintln!(
        "fitted vs truth at mid-recording: tracker {:.3} ms, robot {:.3} ms, latency {:.3} ms; skew tracker {:.2} ppm, robot {:.2} ppm",
        d_tracker as f64 * 1e-6,
        d_robot as f64 * 1e-6,
        d_latency as f64 * 1e-6,
        c.tracker.skew_ppm - truth.tracker.clock.skew_ppm,
        c.robot.skew_ppm - truth.robot.clock.skew_ppm
    );
    assert!(
        d_tracker.abs() <= 1_000_000 && d_robot.abs() <= 1_000_000,
        "{d_tracker} {d_robot}"
    );
    assert!((c.tracker.skew_ppm - truth.tracker.clock.skew_ppm).abs() <= 5.0);
    assert!((c.robot.skew_ppm - truth.robot.clock.skew_ppm).abs() <= 5.0);
    assert!(d_latency.abs() <= 2_000_000, "{d_latency}");
    // What the tracker pose errs by when the measured time is off by the residual clock error.
    let ee = &a.timeline.end_effector;
    let spec = truth.tools.iter().find(|t| t.name == ee.name).unwrap();
    let worst = (0..a.timeline.grid.len)
        .filter(|&k| ee.valid[k])
        .map(|k| {
            let want = truth
                .scenario
                .tracker_from_tool(spec.role, a.timeline.grid.t(k) - truth.reference_start_ns);
            (want.translation.vector - nalgebra::Vector3::from(ee.translation_mm[k])).norm()
        })
        .fold(0.0, f64::max);
    eprintln!("end-effector with fitted clocks: worst {worst:.4} mm");
    assert!(worst <= 0.05, "{worst}");
}
