//! The synthetic case generator against its own ground truth: determinism, the committed
//! fixture, and the physics every later stage relies on (kinematics, planes, clocks,
//! dropouts, dropped frames).

mod common;

use std::collections::{BTreeMap, BTreeSet};

use arthrocut::geom::Pose;
use arthrocut::ingest::case::{CaseManifest, PLANE_IDS, Plan, Registration, read_json};
use arthrocut::synth::kinematics::{rotation_from_rotvec, ur5e};
use arthrocut::synth::{self, TrueAction};
use common::*;
use nalgebra::{Point3, Vector3};

#[test]
fn regenerating_the_fixture_gives_identical_bytes() {
    let dir = tempdir();
    let out = dir.path().join("tiny");
    synth_tiny(&out, &[]);
    let (want, got) = (tree(&fixture()), tree(&out));
    assert_eq!(want, got, "file lists differ");
    for rel in &want {
        let a = std::fs::read(fixture().join(rel)).unwrap();
        let b = std::fs::read(out.join(rel)).unwrap();
        assert!(
            a == b,
            "{} differs from the committed fixture",
            rel.display()
        );
    }
}

#[test]
fn the_fixture_satisfies_the_case_contract() {
    let m = CaseManifest::read(&fixture()).expect("case.toml validates");
    for (key, rel) in m.files.entries() {
        assert!(fixture().join(rel).exists(), "files.{key} = {rel} exists");
    }
    let plan: Plan = read_json(&fixture().join(&m.files.plan)).unwrap();
    let ids: Vec<&str> = plan.planes.iter().map(|p| p.id.as_str()).collect();
    assert_eq!(ids, PLANE_IDS, "six planes in clinical order");
    let _: Registration = read_json(&fixture().join(&m.files.registration)).unwrap();
}

#[test]
fn synth_refuses_a_non_empty_output_folder() {
    let dir = tempdir();
    std::fs::write(dir.path().join("keep.txt"), "x").unwrap();
    let r = arthrocut(&[
        "synth",
        "--out",
        dir.path().to_str().unwrap(),
        "--profile",
        "tiny",
    ]);
    assert!(!r.ok);
    assert!(
        r.stderr.contains(dir.path().to_str().unwrap()) && r.stderr.contains("not empty"),
        "{}",
        r.stderr
    );
    assert!(dir.path().join("keep.txt").exists(), "nothing was removed");
    let bad = arthrocut(&["synth", "--out", "/tmp/x", "--profile", "huge"]);
    assert!(!bad.ok && bad.stderr.contains("huge"), "{}", bad.stderr);
}

#[test]
fn robot_tcp_columns_equal_forward_kinematics_of_the_joints() {
    let truth = synth::read_truth(&fixture()).unwrap();
    let ur = ur5e(truth.scenario.world.flange_from_tcp);
    let rows = read_rtde(&fixture().join("robot/rtde.csv"));
    assert_eq!(rows.len(), truth.robot.samples);
    let (mut worst_mm, mut worst_rad) = (0.0f64, 0.0f64);
    for r in &rows {
        let fk = ur.base_from_tcp(&r.q);
        let logged_t = Vector3::new(r.tcp[0], r.tcp[1], r.tcp[2]);
        let logged_r = rotation_from_rotvec(&Vector3::new(r.tcp[3], r.tcp[4], r.tcp[5]));
        worst_mm = worst_mm.max((fk.translation.vector - logged_t).norm());
        worst_rad = worst_rad.max(fk.rotation.angle_to(&logged_r));
    }
    eprintln!("TCP columns vs FK(q): worst {worst_mm:.2e} mm, {worst_rad:.2e} rad");
    // The CSV keeps 7 decimals (0.1 µm, 1e-7 rad); a 1 m arm amplifies joint rounding.
    assert!(
        worst_mm < 2e-3,
        "TCP position differs from FK(q) by {worst_mm} mm"
    );
    assert!(
        worst_rad < 1e-5,
        "TCP rotation differs from FK(q) by {worst_rad} rad"
    );
}

/// Frames whose poses were measured during a CUT, with the plane being cut.
fn cut_frames(case: &std::path::Path) -> Vec<(u64, String)> {
    let truth = synth::read_truth(case).unwrap();
    let actions: Vec<TrueAction> = read_json(&case.join("ground_truth/actions.json")).unwrap();
    let cuts: Vec<&TrueAction> = actions.iter().filter(|a| a.command == "CUT").collect();
    assert_eq!(cuts.len(), 6, "one CUT per plane");
    let mut out = Vec::new();
    for f in truth.tracker.frames[0]..=truth.tracker.frames[1] {
        let t = truth.tracker.measured_ref_ns(f);
        if let Some(c) = cuts.iter().find(|c| (c.t_ns..c.end_ns).contains(&t)) {
            out.push((f, c.plane.clone().unwrap()));
        }
    }
    out
}

/// Signed blade-origin distance (mm) to the plane and blade-normal angle (deg) for every
/// frame in which the saw and the cut bone are both tracked.
fn blade_to_plane(case: &std::path::Path) -> Vec<(f64, f64)> {
    let m = CaseManifest::read(case).unwrap();
    let plan: Plan = read_json(&case.join(&m.files.plan)).unwrap();
    let reg: Registration = read_json(&case.join(&m.files.registration)).unwrap();
    let pose = |t: &arthrocut::ingest::case::RegisteredTransform| t.matrix.to_pose(1e-6).unwrap();
    let blade_from_marker = pose(&reg.blade_from_ee_marker);
    let femur_marker_from_ct = pose(&reg.femur_marker_from_ct);
    let tibia_marker_from_ct = pose(&reg.tibia_marker_from_ct);
    let ndi = read_ndi(&case.join(&m.files.tracking));
    let mut by_frame: BTreeMap<u64, BTreeMap<String, Option<Pose>>> = BTreeMap::new();
    for s in ndi {
        by_frame.entry(s.frame).or_default().insert(s.tool, s.pose);
    }
    let mut out = Vec::new();
    for (f, plane_id) in cut_frames(case) {
        let plane = plan.planes.iter().find(|p| p.id == plane_id).unwrap();
        let tools = &by_frame[&f];
        let (bone_tool, marker_from_ct) = match plane.bone {
            arthrocut::ingest::case::Bone::Femur => (&m.tools.femur, femur_marker_from_ct),
            arthrocut::ingest::case::Bone::Tibia => (&m.tools.tibia, tibia_marker_from_ct),
        };
        let (Some(ee), Some(bone)) = (tools[&m.tools.end_effector], tools[bone_tool]) else {
            continue;
        };
        let ct_from_blade = (bone * marker_from_ct).inverse() * ee * blade_from_marker.inverse();
        let n = Vector3::from(plane.normal);
        let o = ct_from_blade * Point3::origin();
        let dist = n.dot(&o.coords) - plane.offset_mm;
        let z = ct_from_blade.rotation * Vector3::z();
        out.push((dist, z.dot(&n).abs().min(1.0).acos().to_degrees()));
    }
    out
}

#[test]
fn blade_lies_in_the_planned_plane_during_every_cut() {
    // Noise-free: only the CSV's printed precision separates the blade from the plane.
    let exact = blade_to_plane(noise_free_case());
    assert!(exact.len() > 100, "{} tracked cut frames", exact.len());
    let worst_mm = exact.iter().map(|d| d.0.abs()).fold(0.0, f64::max);
    let worst_deg = exact.iter().map(|d| d.1).fold(0.0, f64::max);
    eprintln!(
        "blade to plane, noise-free: worst {worst_mm:.2e} mm, {worst_deg:.2e}° over {} frames",
        exact.len()
    );
    assert!(
        worst_mm < 0.01 && worst_deg < 0.005,
        "noise-free: {worst_mm} mm, {worst_deg}°"
    );
    // With tracker noise (0.1 mm, 0.03° per axis on each of two tools) the error is noise.
    let noisy = blade_to_plane(&fixture());
    let rms = (noisy.iter().map(|d| d.0 * d.0).sum::<f64>() / noisy.len() as f64).sqrt();
    let worst = noisy.iter().map(|d| d.0.abs()).fold(0.0, f64::max);
    eprintln!(
        "blade to plane, noisy: RMS {rms:.3} mm, worst {worst:.3} mm over {} frames",
        noisy.len()
    );
    assert!(rms > 0.02 && rms < 0.6, "noisy RMS {rms} mm");
    assert!(worst < 2.0, "noisy worst {worst} mm");
}

#[test]
fn ndi_end_effector_equals_robot_tcp_after_undoing_the_clocks() {
    let case = noise_free_case();
    let truth = synth::read_truth(case).unwrap();
    let m = CaseManifest::read(case).unwrap();
    let reg: Registration = read_json(&case.join(&m.files.registration)).unwrap();
    let tracker_from_base = reg
        .robot_base_from_tracker
        .unwrap()
        .matrix
        .to_pose(1e-6)
        .unwrap()
        .inverse();
    let blade_from_marker = reg.blade_from_ee_marker.matrix.to_pose(1e-6).unwrap();
    let robot = read_rtde(&case.join(m.files.robot_csv.as_ref().unwrap()));
    let robot_t: Vec<i64> = robot
        .iter()
        .map(|r| truth.robot.clock.to_reference(r.t_dev_ns))
        .collect();
    let tcp = |r: &RtdeRow| {
        Pose::from_parts(
            nalgebra::Translation3::new(r.tcp[0], r.tcp[1], r.tcp[2]),
            rotation_from_rotvec(&Vector3::new(r.tcp[3], r.tcp[4], r.tcp[5])),
        )
    };
    let mut checked = 0;
    let (mut worst_mm, mut worst_deg) = (0.0f64, 0.0f64);
    for s in read_ndi(&case.join(&m.files.tracking)) {
        let (true, Some(ndi)) = (s.tool == m.tools.end_effector, s.pose) else {
            continue;
        };
        // Undo the tracker clock and its latency: when was this pose physically measured?
        let t_dev = truth.tracker.device_ns(s.frame);
        assert_eq!(
            t_dev, s.t_dev_ns,
            "Time [sec] is locked to the frame counter"
        );
        let t = truth.tracker.clock.to_reference(t_dev) - truth.tracker.latency_ns;
        let k = robot_t.partition_point(|&x| x <= t);
        if k == 0 || k >= robot.len() {
            continue;
        }
        let u = (t - robot_t[k - 1]) as f64 / (robot_t[k] - robot_t[k - 1]) as f64;
        let base_from_tcp = tcp(&robot[k - 1]).lerp_slerp(&tcp(&robot[k]), u);
        let predicted = tracker_from_base * base_from_tcp * blade_from_marker;
        worst_mm = worst_mm.max((predicted.translation.vector - ndi.translation.vector).norm());
        worst_deg = worst_deg.max(predicted.rotation.angle_to(&ndi.rotation).to_degrees());
        checked += 1;
    }
    eprintln!(
        "NDI vs robot TCP∘calibration: worst {worst_mm:.2e} mm, {worst_deg:.2e}° over {checked} frames"
    );
    assert!(checked > 1000, "{checked} frames compared");
    // Linear interpolation between 8 ms robot samples of a smooth trajectory, plus printing.
    assert!(worst_mm < 0.05, "NDI vs robot: {worst_mm} mm");
    assert!(worst_deg < 0.01, "NDI vs robot: {worst_deg}°");
}

#[test]
fn tracker_dropouts_occur_exactly_where_ground_truth_says() {
    let dropouts: Vec<synth::tracking::Dropout> =
        read_json(&fixture().join("ground_truth/dropouts.json")).unwrap();
    assert!(!dropouts.is_empty());
    let mut want: BTreeSet<(String, u64, String)> = BTreeSet::new();
    for d in &dropouts {
        let state = serde_json::to_value(d.state)
            .unwrap()
            .as_str()
            .unwrap()
            .to_string();
        for f in d.first_frame..=d.last_frame {
            want.insert((d.tool.clone(), f, state.clone()));
        }
    }
    let got: BTreeSet<(String, u64, String)> = read_ndi(&fixture().join("tracking/ndi_track.csv"))
        .into_iter()
        .filter(|s| s.state != "OK")
        .map(|s| (s.tool, s.frame, s.state))
        .collect();
    assert_eq!(want, got);
    // The end-effector loses tracking in the middle of the third cut, as truth says.
    let third = &cut_frames(&fixture())
        .iter()
        .filter(|c| c.1 == PLANE_IDS[2])
        .map(|c| c.0)
        .collect::<Vec<_>>();
    let ee = dropouts
        .iter()
        .filter(|d| d.role == synth::scenario::ToolRole::EndEffector);
    assert!(
        ee.clone()
            .any(|d| third.contains(&d.first_frame) && third.contains(&d.last_frame))
    );
}

#[test]
fn camera_frames_and_drops_match_ground_truth() {
    let truth = synth::read_truth(&fixture()).unwrap();
    let csv = std::fs::read_to_string(fixture().join("rgbd/frames.csv")).unwrap();
    let counters: Vec<u64> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap().parse().unwrap())
        .collect();
    let all: Vec<u64> = (0..truth.camera.captured)
        .map(|n| truth.camera.first_counter + n)
        .collect();
    let kept: Vec<u64> = all
        .iter()
        .copied()
        .filter(|c| !truth.camera.dropped.contains(c))
        .collect();
    assert_eq!(counters, kept);
    assert!(!truth.camera.dropped.is_empty());
    for line in csv.lines().skip(1) {
        let c: Vec<&str> = line.split(',').collect();
        let counter: u64 = c[0].parse().unwrap();
        let hw_ns = (c[1].parse::<f64>().unwrap() * 1e6).round() as i64;
        let arrival: i64 = c[2].parse().unwrap();
        let capture_ref = truth.camera.clock.to_reference(hw_ns);
        assert_eq!(
            hw_ns,
            truth.camera.first_device_ns
                + (counter - truth.camera.first_counter) as i64 * truth.camera.period_ns
        );
        assert!(
            arrival - capture_ref >= truth.camera.min_arrival_delay_ns,
            "arrival after capture"
        );
        assert!(
            fixture().join("rgbd").join(c[3]).exists()
                && fixture().join("rgbd").join(c[4]).exists()
        );
    }
}

#[test]
fn sync_events_pair_console_and_device_clocks() {
    let truth = synth::read_truth(&fixture()).unwrap();
    let console = std::fs::read_to_string(fixture().join("console/console.jsonl")).unwrap();
    let events: Vec<serde_json::Value> = console
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let mut tracker_syncs = 0;
    for e in events
        .iter()
        .filter(|e| e["type"] == "sync" && e["source"] == "tracker")
    {
        let f = e["frame"].as_u64().unwrap();
        let delay = e["t_ns"].as_i64().unwrap()
            - truth.tracker.clock.to_reference(truth.tracker.device_ns(f));
        assert!(
            delay >= truth.tracker_sync_min_delay_ns && delay < 20_000_000,
            "sync delay {delay} ns"
        );
        tracker_syncs += 1;
    }
    assert!(tracker_syncs >= 20);
    // Robot: the logged digital output follows each console toggle after its delay.
    let rows = read_rtde(&fixture().join("robot/rtde.csv"));
    for s in &truth.robot_syncs {
        let at = s.command_ref_ns + s.delay_ns;
        let first = rows
            .iter()
            .find(|r| truth.robot.clock.to_reference(r.t_dev_ns) >= at)
            .unwrap();
        assert_eq!(first.digital_out, s.value as u32);
    }
    // Console times never decrease; seq numbers count up.
    for (i, w) in events.windows(2).enumerate() {
        assert!(w[0]["t_ns"].as_i64() <= w[1]["t_ns"].as_i64());
        assert_eq!(w[1]["seq"].as_u64(), Some(i as u64 + 1));
    }
}
