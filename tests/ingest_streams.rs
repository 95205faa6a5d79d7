//! Ingest of the intraoperative streams against the generator's ground truth, driven
//! through the library and the `inspect` command on the committed fixture.

mod common;

use std::collections::BTreeSet;

use arthrocut::ingest::case_streams::{Case, read_streams};
use arthrocut::ingest::stream::PoseStatus;
use arthrocut::synth::{self, tracking::Dropout};
use common::*;

#[test]
fn every_stream_matches_ground_truth_exactly() {
    let case = Case::open(&fixture()).unwrap();
    let truth = synth::read_truth(&fixture()).unwrap();
    let s = read_streams(&case).unwrap();

    // Tracker: every frame of every tool, device times locked to the counter, statuses
    // exactly where the dropouts are.
    let dropouts: Vec<Dropout> =
        arthrocut::ingest::case::read_json(&fixture().join("ground_truth/dropouts.json")).unwrap();
    let frames = truth.tracker.frames[1] - truth.tracker.frames[0] + 1;
    assert_eq!(s.tracking.tools.len(), 3);
    for tool in &s.tracking.tools {
        assert_eq!(tool.len() as u64, frames, "{}", tool.name);
        for (k, &f) in tool.counter.iter().enumerate() {
            assert_eq!(tool.t_dev_ns[k], truth.tracker.device_ns(f));
        }
        let lost: BTreeSet<u64> = tool
            .counter
            .iter()
            .zip(&tool.status)
            .filter(|(_, st)| **st != PoseStatus::Ok)
            .map(|(f, _)| *f)
            .collect();
        let want: BTreeSet<u64> = dropouts
            .iter()
            .filter(|d| d.tool == tool.name)
            .flat_map(|d| d.first_frame..=d.last_frame)
            .collect();
        assert_eq!(lost, want, "{}", tool.name);
        for (k, st) in tool.status.iter().enumerate() {
            assert_eq!(st.has_pose(), tool.translation_mm[k][0].is_finite());
        }
    }

    // Robot: every controller cycle, in the controller's clock.
    let robot = s.robot.as_ref().unwrap();
    assert_eq!(robot.len(), truth.robot.samples);
    for (k, &t) in robot.t_dev_ns.iter().enumerate() {
        assert_eq!(
            t,
            truth.robot.first_device_ns + k as i64 * truth.robot.period_ns
        );
    }

    // RGB-D: dropped frames are exactly the counter gaps.
    let (index, report) = s.rgbd.as_ref().unwrap();
    let gaps: Vec<u64> = index
        .dropped
        .iter()
        .flat_map(|g| g.first..=g.last)
        .collect();
    assert_eq!(gaps, truth.camera.dropped);
    assert_eq!(report.dropped_frames as usize, truth.camera.dropped.len());
    assert_eq!(
        index.frames.len() as u64,
        truth.camera.captured - truth.camera.dropped.len() as u64
    );

    // Console: the commands of ground truth, in order.
    let actions: Vec<synth::TrueAction> =
        arthrocut::ingest::case::read_json(&fixture().join("ground_truth/actions.json")).unwrap();
    let times: Vec<i64> = s.console.commands().map(|(e, _)| e.t_ns).collect();
    assert_eq!(times, actions.iter().map(|a| a.t_ns).collect::<Vec<_>>());
    assert!(s.console.unknown_types.is_empty());
}

#[test]
fn inspect_reports_rates_gaps_and_statuses() {
    let r = arthrocut(&["inspect", fixture().to_str().unwrap(), "--json"]);
    assert!(r.ok, "{}", r.stderr);
    let v: serde_json::Value = serde_json::from_str(&r.stdout).unwrap();
    let streams = v["streams"].as_array().unwrap();
    let find = |name: &str| {
        streams
            .iter()
            .find(|s| s["name"].as_str().unwrap().starts_with(name))
            .unwrap()
    };
    let ee = find("tracker/SawArray");
    assert!((ee["median_rate_hz"].as_f64().unwrap() - 60.0).abs() < 0.01);
    assert!(ee["status_counts"]["missing"].as_u64().unwrap() > 0);
    let robot = find("robot/csv");
    assert!((robot["median_rate_hz"].as_f64().unwrap() - 125.0).abs() < 0.01);
    assert_eq!(robot["gaps"].as_array().unwrap().len(), 0);
    let rgbd = find("rgbd");
    let notes = rgbd["notes"].as_array().unwrap();
    assert!(
        notes
            .iter()
            .any(|n| n.as_str().unwrap().contains("dropped frames")),
        "{notes:?}"
    );
    assert_eq!(
        rgbd["jitter_p95_ns"].as_i64(),
        Some(0),
        "drops are gaps, not jitter"
    );
    let text = arthrocut(&["inspect", fixture().to_str().unwrap()]);
    assert!(
        text.ok && text.stdout.contains("tracker/FemurArray"),
        "{}",
        text.stdout
    );
}

#[test]
fn inspect_names_the_file_and_line_of_a_broken_stream() {
    let dir = tempdir();
    let case = dir.path().join("case");
    copy_tree(&fixture(), &case);
    let ndi = case.join("tracking/ndi_track.csv");
    let text = std::fs::read_to_string(&ndi).unwrap();
    let mut lines: Vec<String> = text.split("\r\n").map(String::from).collect();
    lines[10] = lines[10].replacen(",OK,", ",Sideways,", 1);
    std::fs::write(&ndi, lines.join("\r\n")).unwrap();
    let r = arthrocut(&["inspect", case.to_str().unwrap()]);
    assert!(!r.ok);
    assert!(
        r.stderr.contains("ndi_track.csv")
            && r.stderr.contains(":11")
            && r.stderr.contains("Sideways"),
        "{}",
        r.stderr
    );

    std::fs::remove_file(
        case.join("rgbd/depth")
            .read_dir()
            .unwrap()
            .next()
            .unwrap()
            .unwrap()
            .path(),
    )
    .unwrap();
    std::fs::write(&ndi, text).unwrap();
    let r = arthrocut(&["inspect", case.to_str().unwrap()]);
    assert!(
        !r.ok && r.stderr.contains("frames.csv") && r.stderr.contains("depth"),
        "{}",
        r.stderr
    );
}

fn copy_tree(from: &std::path::Path, to: &std::path::Path) {
    for rel in tree(from) {
        let dst = to.join(&rel);
        std::fs::create_dir_all(dst.parent().unwrap()).unwrap();
        std::fs::copy(from.join(&rel), dst).unwrap();
    }
}
